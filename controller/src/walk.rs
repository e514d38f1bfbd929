//! Walking on command: the `[controller.walking]` section (gaits and the command timeout), the
//! command filter (timeout, per-gait limits, acceleration) and the divergent-component (DCM)
//! footstep arithmetic the balance controller steps by.
//!
//! **The step model.** During single support the CoP stays at the stance ankle `p_i` (plus the
//! DCM feedback of the balance law), so the capture point `ξ = c + ċ/ω` runs away from it as
//! `ξ(t) − p_i = (ξ₀ − p_i)·e^{ωt}`. In double support the CoP moves linearly from `p_i` to the
//! new ankle `p_{i+1}` in `T_ds`; with `Δ = p_{i+1} − p_i`, `E = e^{ωT_ds}` and
//! `c = (E − 1)/(ωT_ds)` the capture point ends at
//! `ξ − p_{i+1} = (ξ_td − p_i)·E − c·Δ`. Walking at a steady velocity repeats two steps `Δ_A`,
//! `Δ_B` (left and right); the offset `o = ξ − p` at the start of a single support then solves
//! `o_A = K·o_B − cΔ_B`, `o_B = K·o_A − cΔ_A` with `K = e^{ωT}` (`T` the whole step), i.e.
//! `o_A = c·(KΔ_A + Δ_B)/(K² − 1)` ([`steady_offset`]). [`foothold_for`] inverts the double
//! support: the ankle `p_{i+1} = p_i + ((ξ_td − p_i)·E − o_next)/c` makes the next single support
//! start at the steady offset, whatever the present one did (a push included): a deadbeat
//! footstep controller, bounded only by the leg's reach.
//!
//! Everything on the tick path here is arithmetic on `Copy` values: allocates: no, blocks: no.

use ipc_types::{GAIT_NAME_LEN, VelocityCommand, gait_name};
use keel_robot::ConfigError;
use keel_robot::check::Fields;
use serde::Deserialize;

/// Most gaits a config may name.
pub const MAX_GAITS: usize = 8;

/// One named gait (`[[controller.walking.gait]]`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Gait {
    /// Name (≤ 16 bytes), as commands and scenarios give it.
    pub name: String,
    /// Steps per second (each foot steps at half this), Hz.
    pub step_frequency_hz: f64,
    /// Fraction of each step spent in double support.
    pub double_support_ratio: f64,
    /// Apex of the swing sole, m.
    pub step_height_m: f64,
    /// How far the CoM rises above its standing height at mid-stance, m: over each single
    /// support the stance leg lifts it by `com_bob_m·sin²(π·u)` (`u` the fraction of the
    /// single support; negative: it dips), level through double support
    /// ([`crate::vertical::step_bob`]). At most 0.04 m either way: a straighter stance leg
    /// reaches less far. Default 0 (a constant-height walk).
    #[serde(default)]
    pub com_bob_m: f64,
    /// Lateral distance of the ankles while walking straight, m.
    pub step_width_m: f64,
    /// Largest forward speed, m/s.
    pub max_forward_m_s: f64,
    /// Largest backward speed, m/s (a positive number).
    pub max_backward_m_s: f64,
    /// Largest sideways speed, m/s. Walking sideways, every other step is `v·T` narrower than
    /// `step_width_m`, and it may not come closer than `stepping.min_foot_separation_m`: at
    /// most `(step_width_m − min_foot_separation_m)·step_frequency_hz`.
    pub max_sideways_m_s: f64,
    /// Largest yaw rate, rad/s. A stance hip turns the pelvis over its foot by about
    /// `yaw rate × (period + double support)` while it stands, half each side of straight,
    /// within the hip-yaw joint's limits: at most 0.6 rad per step (`yaw rate / step
    /// frequency`), and at most 1 rad/s. Default 0 (a gait listed without it does not turn).
    #[serde(default)]
    pub max_yaw_rate_rad_s: f64,
    /// Largest change of the commanded velocity, m/s².
    pub max_acceleration_m_s2: f64,
    /// Largest change of the commanded yaw rate, rad/s². Default 1.
    #[serde(default = "default_yaw_acceleration")]
    pub max_yaw_acceleration_rad_s2: f64,
}

fn default_yaw_acceleration() -> f64 {
    1.0
}

/// Largest `com_bob_m` either way, m.
pub const MAX_COM_BOB_M: f64 = 0.04;

/// Most a gait may turn per step, rad.
pub const MAX_TURN_PER_STEP_RAD: f64 = 0.6;

impl Gait {
    #[allow(clippy::too_many_arguments)]
    fn new(
        name: &str,
        hz: f64,
        ds: f64,
        height: f64,
        fwd: f64,
        back: f64,
        side: f64,
        yaw: f64,
    ) -> Self {
        Self {
            name: name.into(),
            step_frequency_hz: hz,
            double_support_ratio: ds,
            step_height_m: height,
            com_bob_m: 0.0,
            step_width_m: 0.2,
            max_forward_m_s: fwd,
            max_backward_m_s: back,
            max_sideways_m_s: side,
            max_yaw_rate_rad_s: yaw,
            max_acceleration_m_s2: 0.5,
            max_yaw_acceleration_rad_s2: default_yaw_acceleration(),
        }
    }

    /// The whole step, s.
    pub fn step_period_s(&self) -> f64 {
        1.0 / self.step_frequency_hz
    }
}

/// The `[controller.walking]` section.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WalkParams {
    /// Walk on velocity commands. Default true.
    pub enabled: bool,
    /// A command older than this (controller time) counts as zero: the robot stops and stands,
    /// s. Default 0.5.
    pub command_timeout_s: f64,
    /// The gait used when a command names none. Default `walk`.
    pub default_gait: String,
    /// Steps over which a gait change blends the step parameters. Default 3.
    pub transition_steps: u32,
    /// Below this speed (m/s) a zero command ends the walk at the next touchdown with the feet
    /// side by side (faster, when the capture point lies at least 3 cm inside both feet's
    /// polygon: the ankles can stop what is left). Default 0.05.
    pub stop_speed_m_s: f64,
    /// Gain of the single-support capture-point feedback, 1/s. Default 3.
    pub dcm_gain_per_s: f64,
    /// Fastest a commanded joint position (of a joint under position control) may move, rad/s:
    /// a faster change is limited to it and counted. Default 60 (a step of 60 mrad per tick at
    /// 1 kHz: it spreads the lift-off's switch from the stance posture to the swing path over a
    /// few ticks and stops any larger jump).
    pub max_command_rate_rad_s: f64,
    /// The gaits. Default `slow`, `walk` (0.30 m steps at 1.25 Hz, 0.10 m high: 0.375 m/s) and
    /// `fast`; a config's list replaces them.
    #[serde(rename = "gait")]
    pub gaits: Vec<Gait>,
    /// What plans the CoM while walking (docs/walking.md, *Planners*). Default
    /// `capture-point`.
    pub planner: WalkPlanner,
    /// Kajita's preview control (`planner = "preview"`).
    pub preview: crate::preview::PreviewParams,
    /// The walking MPC's weights (`planner = "mpc"`; the rest of its settings are
    /// `[controller.mpc]`'s).
    pub mpc: WalkMpcWeights,
}

/// What plans the CoM while walking (`[controller.walking] planner`); the footholds come from
/// the capture-point rule in every case.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum WalkPlanner {
    /// The CoP at the stance ankle plus capture-point feedback in single support, gliding to
    /// the landed ankle in double support (default).
    #[default]
    CapturePoint,
    /// Kajita's preview control of the ZMP along the planned supports ([`crate::preview`]).
    Preview,
    /// The ZMP MPC with each knot's support polygon from the planned footsteps.
    Mpc,
}

impl WalkPlanner {
    /// The config spelling.
    pub fn name(self) -> &'static str {
        match self {
            WalkPlanner::CapturePoint => "capture-point",
            WalkPlanner::Preview => "preview",
            WalkPlanner::Mpc => "mpc",
        }
    }
}

/// The walking MPC's weights, `[controller.walking.mpc]` (Wieber-style: jerk, velocity error,
/// ZMP-centre error; the CoM position is free by default).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WalkMpcWeights {
    /// Weight of the squared jerk, 1/(m/s³)². Must be > 0. Default 1e-5.
    pub weight_jerk: f64,
    /// Weight of the squared error from the commanded velocity, 1/(m/s)². Default 1.
    pub weight_velocity: f64,
    /// Weight of the squared distance of the ZMP from the centre of the planned support,
    /// 1/m². Default 100.
    pub weight_zmp: f64,
    /// Weight of the squared CoM position error from the ZMP reference, 1/m². Default 0.
    pub weight_position: f64,
}

impl Default for WalkMpcWeights {
    fn default() -> Self {
        Self {
            weight_jerk: 1e-5,
            weight_velocity: 1.0,
            weight_zmp: 100.0,
            weight_position: 0.0,
        }
    }
}

impl WalkMpcWeights {
    /// `mpc` with these weights. allocates: yes (start-up).
    pub fn apply(&self, mpc: &crate::mpc::MpcParams) -> crate::mpc::MpcParams {
        crate::mpc::MpcParams {
            weight_jerk: self.weight_jerk,
            weight_velocity: self.weight_velocity,
            weight_zmp: self.weight_zmp,
            weight_position: self.weight_position,
            ..mpc.clone()
        }
    }

    fn validate(&self, f: &Fields) -> Result<(), ConfigError> {
        f.positive("weight_jerk", self.weight_jerk)?;
        f.non_negative("weight_velocity", self.weight_velocity)?;
        f.non_negative("weight_zmp", self.weight_zmp)?;
        f.non_negative("weight_position", self.weight_position)?;
        Ok(())
    }
}

impl Default for WalkParams {
    fn default() -> Self {
        Self {
            enabled: true,
            command_timeout_s: 0.5,
            default_gait: "walk".into(),
            transition_steps: 3,
            stop_speed_m_s: 0.05,
            dcm_gain_per_s: 3.0,
            max_command_rate_rad_s: 60.0,
            gaits: vec![
                Gait::new("slow", 1.0, 0.25, 0.05, 0.2, 0.1, 0.05, 0.3),
                Gait::new("walk", 1.25, 0.2, 0.10, 0.375, 0.15, 0.075, 0.4),
                Gait::new("fast", 1.5, 0.2, 0.08, 0.45, 0.15, 0.09, 0.4),
            ],
            planner: WalkPlanner::default(),
            preview: crate::preview::PreviewParams::default(),
            mpc: WalkMpcWeights::default(),
        }
    }
}

impl WalkParams {
    /// Checks the ranges; errors name the field within `f`'s section. `min_width_m` is the
    /// smallest ankle separation the stepping allows.
    pub fn validate(&self, f: &Fields, min_width_m: f64) -> Result<(), ConfigError> {
        f.positive("command_timeout_s", self.command_timeout_s)?;
        f.positive("stop_speed_m_s", self.stop_speed_m_s)?;
        f.non_negative("dcm_gain_per_s", self.dcm_gain_per_s)?;
        f.positive("max_command_rate_rad_s", self.max_command_rate_rad_s)?;
        self.preview.validate(&f.sub("preview"))?;
        self.mpc.validate(&f.sub("mpc"))?;
        if self.gaits.is_empty() || self.gaits.len() > MAX_GAITS {
            return Err(f.error(
                "gait",
                format!("must list 1 to {MAX_GAITS} gaits, got {}", self.gaits.len()),
            ));
        }
        for (i, g) in self.gaits.iter().enumerate() {
            let gf = f.sub(&format!("gait[{i}]"));
            if gait_name(&g.name).is_none() || g.name.is_empty() {
                return Err(gf.error(
                    "name",
                    format!("must be 1 to {GAIT_NAME_LEN} bytes, got `{}`", g.name),
                ));
            }
            if self.gaits[..i].iter().any(|o| o.name == g.name) {
                return Err(gf.error("name", format!("`{}` is listed twice", g.name)));
            }
            gf.within("step_frequency_hz", g.step_frequency_hz, 0.5, 3.0, "Hz")?;
            gf.within(
                "double_support_ratio",
                g.double_support_ratio,
                0.05,
                0.5,
                "",
            )?;
            gf.within("step_height_m", g.step_height_m, 0.02, 0.15, "m")?;
            gf.within("com_bob_m", g.com_bob_m, -MAX_COM_BOB_M, MAX_COM_BOB_M, "m")?;
            gf.within("step_width_m", g.step_width_m, min_width_m, 0.4, "m")?;
            gf.non_negative("max_forward_m_s", g.max_forward_m_s)?;
            gf.non_negative("max_backward_m_s", g.max_backward_m_s)?;
            let side_max = (g.step_width_m - min_width_m) * g.step_frequency_hz;
            gf.within(
                "max_sideways_m_s",
                g.max_sideways_m_s,
                0.0,
                side_max + 1e-12,
                "m/s (the narrow step of a sideways walk must keep the feet apart)",
            )?;
            gf.within(
                "max_yaw_rate_rad_s",
                g.max_yaw_rate_rad_s,
                0.0,
                (MAX_TURN_PER_STEP_RAD * g.step_frequency_hz).min(1.0),
                "rad/s (at most 0.6 rad per step and 1 rad/s: the stance hip turns the pelvis)",
            )?;
            gf.positive("max_acceleration_m_s2", g.max_acceleration_m_s2)?;
            gf.positive("max_yaw_acceleration_rad_s2", g.max_yaw_acceleration_rad_s2)?;
        }
        if self.gait_index(&self.default_gait).is_none() {
            return Err(f.error(
                "default_gait",
                format!("`{}` is not one of the gaits", self.default_gait),
            ));
        }
        Ok(())
    }

    /// The index of gait `name`.
    pub fn gait_index(&self, name: &str) -> Option<usize> {
        self.gaits.iter().position(|g| g.name == name)
    }
}

/// The gaits as the tick uses them: wire names and numbers, no heap.
#[derive(Debug, Clone, Copy)]
pub struct GaitTable {
    names: [[u8; GAIT_NAME_LEN]; MAX_GAITS],
    gaits: [GaitNumbers; MAX_GAITS],
    count: usize,
    default: usize,
}

/// A gait's numbers (see [`Gait`]).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct GaitNumbers {
    /// s.
    pub period_s: f64,
    /// Fraction.
    pub double_support_ratio: f64,
    /// m.
    pub step_height_m: f64,
    /// m.
    pub com_bob_m: f64,
    /// m.
    pub step_width_m: f64,
    /// Limits: forward, backward, sideways (m/s), yaw rate (rad/s), acceleration (m/s²), yaw
    /// acceleration (rad/s²).
    pub limits: [f64; 6],
}

impl GaitNumbers {
    /// Linear blend `self·(1 − s) + other·s` of the step parameters (limits from `other`).
    pub fn blend(&self, other: &GaitNumbers, s: f64) -> GaitNumbers {
        let s = s.clamp(0.0, 1.0);
        let mix = |a: f64, b: f64| a + (b - a) * s;
        GaitNumbers {
            period_s: mix(self.period_s, other.period_s),
            double_support_ratio: mix(self.double_support_ratio, other.double_support_ratio),
            step_height_m: mix(self.step_height_m, other.step_height_m),
            com_bob_m: mix(self.com_bob_m, other.com_bob_m),
            step_width_m: mix(self.step_width_m, other.step_width_m),
            limits: other.limits,
        }
    }

    /// Single-support duration, s.
    pub fn single_s(&self) -> f64 {
        self.period_s * (1.0 - self.double_support_ratio)
    }

    /// Double-support duration, s.
    pub fn double_s(&self) -> f64 {
        self.period_s * self.double_support_ratio
    }
}

impl GaitTable {
    /// From validated params.
    pub fn new(p: &WalkParams) -> Self {
        let mut t = GaitTable {
            names: [[0; GAIT_NAME_LEN]; MAX_GAITS],
            gaits: [GaitNumbers::default(); MAX_GAITS],
            count: p.gaits.len().min(MAX_GAITS),
            default: p.gait_index(&p.default_gait).unwrap_or(0),
        };
        for (i, g) in p.gaits.iter().take(MAX_GAITS).enumerate() {
            t.names[i] = gait_name(&g.name).unwrap_or([0; GAIT_NAME_LEN]);
            t.gaits[i] = GaitNumbers {
                period_s: g.step_period_s(),
                double_support_ratio: g.double_support_ratio,
                step_height_m: g.step_height_m,
                com_bob_m: g.com_bob_m,
                step_width_m: g.step_width_m,
                limits: [
                    g.max_forward_m_s,
                    g.max_backward_m_s,
                    g.max_sideways_m_s,
                    g.max_yaw_rate_rad_s,
                    g.max_acceleration_m_s2,
                    g.max_yaw_acceleration_rad_s2,
                ],
            };
        }
        t
    }

    /// The gait with wire name `name`, if any. allocates: no.
    pub fn find(&self, name: &[u8; GAIT_NAME_LEN]) -> Option<usize> {
        self.names[..self.count].iter().position(|n| n == name)
    }

    /// Gait `i`'s numbers.
    pub fn get(&self, i: usize) -> GaitNumbers {
        self.gaits[i.min(self.count - 1)]
    }

    /// Gait `i`'s wire name.
    pub fn name(&self, i: usize) -> [u8; GAIT_NAME_LEN] {
        self.names[i.min(self.count - 1)]
    }

    /// The default gait's index.
    pub fn default_index(&self) -> usize {
        self.default
    }
}

/// The command filter: the newest command, its age, the limits and the acceleration bound.
#[derive(Debug, Clone, Copy)]
pub struct CommandFilter {
    timeout_s: f64,
    newest: Option<(VelocityCommand, f64)>,
    /// The velocity being followed: vx, vy (m/s), yaw rate (rad/s).
    pub applied: [f64; 3],
    /// The gait asked for.
    pub gait: usize,
    /// The newest command was clamped.
    pub clamped: bool,
    /// Commands clamped since start.
    pub clamped_count: u64,
}

impl CommandFilter {
    /// A filter with no command yet, in the default gait.
    pub fn new(timeout_s: f64, gait: usize) -> Self {
        Self {
            timeout_s,
            newest: None,
            applied: [0.0; 3],
            gait,
            clamped: false,
            clamped_count: 0,
        }
    }

    /// Takes `cmd` if it differs from the one held (a new sequence or sender), stamped with
    /// controller time `now_s`; an unknown gait name keeps the gait. allocates: no.
    pub fn offer(&mut self, cmd: &VelocityCommand, now_s: f64, gaits: &GaitTable) {
        let same = self
            .newest
            .is_some_and(|(c, _)| c.header.seq == cmd.header.seq && c.source_id == cmd.source_id);
        if cmd.header.seq == 0 || same {
            return;
        }
        if let Some(g) = gaits.find(&cmd.gait) {
            self.gait = g;
        }
        let l = gaits.get(self.gait).limits;
        let target = clamp_command(cmd, &l);
        let clamped = target != [cmd.vx_m_s, cmd.vy_m_s, cmd.yaw_rate_rad_s];
        self.clamped = clamped;
        self.clamped_count += u64::from(clamped);
        self.newest = Some((*cmd, now_s));
    }

    /// Age of the newest command at `now_s`, s (infinite before the first).
    pub fn age_s(&self, now_s: f64) -> f64 {
        self.newest.map_or(f64::INFINITY, |(_, t)| now_s - t)
    }

    /// The target at `now_s`: the newest command within the limits, or zero once it is older
    /// than the timeout.
    pub fn target(&self, now_s: f64, gaits: &GaitTable) -> [f64; 3] {
        match self.newest {
            Some((c, t)) if now_s - t <= self.timeout_s => {
                clamp_command(&c, &gaits.get(self.gait).limits)
            }
            _ => [0.0; 3],
        }
    }

    /// Moves the applied velocity towards the target by at most the gait's acceleration over
    /// `dt_s`; returns it. allocates: no.
    pub fn advance(&mut self, now_s: f64, dt_s: f64, gaits: &GaitTable) -> [f64; 3] {
        let target = self.target(now_s, gaits);
        let a = gaits.get(self.gait).limits[4];
        let d = [target[0] - self.applied[0], target[1] - self.applied[1]];
        let n = d[0].hypot(d[1]);
        let max = a * dt_s;
        let k = if n > max { max / n } else { 1.0 };
        self.applied[0] += d[0] * k;
        self.applied[1] += d[1] * k;
        let max_yaw = gaits.get(self.gait).limits[5] * dt_s;
        self.applied[2] += (target[2] - self.applied[2]).clamp(-max_yaw, max_yaw);
        self.applied
    }

    /// Whether anything asks to move: the target or the applied velocity is not zero.
    pub fn wants_motion(&self, now_s: f64, gaits: &GaitTable) -> bool {
        let t = self.target(now_s, gaits);
        t.iter().chain(self.applied.iter()).any(|v| v.abs() > 1e-9)
    }
}

/// `cmd` within limits `[fwd, back, side, yaw, ..]`; non-finite values count as zero.
fn clamp_command(cmd: &VelocityCommand, l: &[f64; 6]) -> [f64; 3] {
    let f = |v: f64| if v.is_finite() { v } else { 0.0 };
    [
        f(cmd.vx_m_s).clamp(-l[1], l[0]),
        f(cmd.vy_m_s).clamp(-l[2], l[2]),
        f(cmd.yaw_rate_rad_s).clamp(-l[3], l[3]),
    ]
}

/// The two-step steady offset `o = ξ − p` at the start of a single support whose step is `da`
/// and whose next is `db` (world vectors, m): `c·(K·Δ_A + Δ_B)/(K² − 1)`. allocates: no.
pub fn steady_offset(da: [f64; 2], db: [f64; 2], g: &GaitNumbers, omega_per_s: f64) -> [f64; 2] {
    let k = (omega_per_s * g.period_s).exp();
    let c = ds_gain(g, omega_per_s);
    [0, 1].map(|i| c * (k * da[i] + db[i]) / (k * k - 1.0))
}

/// `c = (E − 1)/(ωT_ds)`, the double support's weight on the step in the capture point's end
/// value (1 for an instantaneous double support).
pub fn ds_gain(g: &GaitNumbers, omega_per_s: f64) -> f64 {
    let x = omega_per_s * g.double_s();
    if x < 1e-9 { 1.0 } else { x.exp_m1() / x }
}

/// The nominal step from a foot on `side` (+1 left, −1 right) to the other foot, walking at
/// `v` (m/s, robot frame = world here): forward `vx·T`, sideways `−side·W + vy·T`. allocates: no.
pub fn nominal_step(side: f64, v: [f64; 3], g: &GaitNumbers) -> [f64; 2] {
    let t = g.period_s;
    [v[0] * t, -side * g.step_width_m + v[1] * t]
}

/// The ankle that makes the next single support start at offset `o_next` when the capture
/// point is `xi_td` at touchdown and the CoP leaves `p_i` (world, m). allocates: no.
pub fn foothold_for(
    xi_td: [f64; 2],
    p_i: [f64; 2],
    o_next: [f64; 2],
    g: &GaitNumbers,
    omega_per_s: f64,
) -> [f64; 2] {
    let e = (omega_per_s * g.double_s()).exp();
    let c = ds_gain(g, omega_per_s);
    [0, 1].map(|i| p_i[i] + ((xi_td[i] - p_i[i]) * e - o_next[i]) / c)
}

/// The capture point after a double support that moves the CoP linearly from `p_i` to
/// `p_next` in `t_ds` (the forward map `foothold_for` inverts). allocates: no.
pub fn after_double_support(
    xi_td: [f64; 2],
    p_i: [f64; 2],
    p_next: [f64; 2],
    g: &GaitNumbers,
    omega_per_s: f64,
) -> [f64; 2] {
    let e = (omega_per_s * g.double_s()).exp();
    let c = ds_gain(g, omega_per_s);
    [0, 1].map(|i| p_next[i] + (xi_td[i] - p_i[i]) * e - c * (p_next[i] - p_i[i]))
}

#[cfg(test)]
mod tests {
    use super::*;

    const W: f64 = 3.5;

    fn walk() -> GaitNumbers {
        GaitTable::new(&WalkParams::default()).get(1)
    }

    /// The capture point integrated through a double support with a linearly moving CoP
    /// (RK4 on ξ̇ = ω(ξ − p)): an independent check of the closed form.
    fn integrate_ds(xi: [f64; 2], p0: [f64; 2], p1: [f64; 2], t_ds: f64) -> [f64; 2] {
        let n = 10_000;
        let h = t_ds / n as f64;
        let mut x = xi;
        let p = |t: f64, i: usize| p0[i] + (p1[i] - p0[i]) * t / t_ds;
        for k in 0..n {
            let t = k as f64 * h;
            for i in 0..2 {
                let f = |t: f64, x: f64| W * (x - p(t, i));
                let k1 = f(t, x[i]);
                let k2 = f(t + h / 2.0, x[i] + h / 2.0 * k1);
                let k3 = f(t + h / 2.0, x[i] + h / 2.0 * k2);
                let k4 = f(t + h, x[i] + h * k3);
                x[i] += h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4);
            }
        }
        x
    }

    #[test]
    fn the_double_support_closed_form_matches_integration_and_the_foothold_inverts_it() {
        let g = walk();
        let (xi, p0, p1) = ([0.31, -0.02], [0.1, 0.1], [0.42, -0.1]);
        let a = after_double_support(xi, p0, p1, &g, W);
        let b = integrate_ds(xi, p0, p1, g.double_s());
        assert!(
            (a[0] - b[0]).abs() < 1e-9 && (a[1] - b[1]).abs() < 1e-9,
            "{a:?} {b:?}"
        );
        let o = [a[0] - p1[0], a[1] - p1[1]];
        let f = foothold_for(xi, p0, o, &g, W);
        assert!((f[0] - p1[0]).abs() < 1e-12 && (f[1] - p1[1]).abs() < 1e-12);
    }

    #[test]
    fn walking_from_the_steady_offset_repeats_itself_step_after_step() {
        // Simulate the step map: single support at the ankle (closed form), double support
        // integrated; each step placed by `foothold_for`. From the steady offset the offsets
        // repeat and each step is the nominal one.
        let g = walk();
        let v = [0.3, 0.05, 0.0];
        let mut side = 1.0; // stance left
        let mut p = [0.0, 0.1];
        let da = nominal_step(side, v, &g);
        let db = nominal_step(-side, v, &g);
        let mut o = steady_offset(da, db, &g, W);
        for _ in 0..8 {
            let xi_td = [0, 1].map(|i| p[i] + o[i] * (W * g.single_s()).exp());
            let d_now = nominal_step(side, v, &g);
            let d_next = nominal_step(-side, v, &g);
            let o_next = steady_offset(d_next, d_now, &g, W);
            let f = foothold_for(xi_td, p, o_next, &g, W);
            assert!(
                (f[0] - p[0] - d_now[0]).abs() < 1e-9,
                "{f:?} {p:?} {d_now:?}"
            );
            assert!(
                (f[1] - p[1] - d_now[1]).abs() < 1e-9,
                "{f:?} {p:?} {d_now:?}"
            );
            let xi = integrate_ds(xi_td, p, f, g.double_s());
            o = [xi[0] - f[0], xi[1] - f[1]];
            assert!((o[0] - o_next[0]).abs() < 1e-6 && (o[1] - o_next[1]).abs() < 1e-6);
            p = f;
            side = -side;
        }
        // Two steps forward per stride at 0.3 m/s and 1.25 Hz: 0.24 m each.
        assert!((p[0] - 8.0 * 0.3 * 0.8).abs() < 1e-9, "{p:?}");
    }

    #[test]
    fn a_push_is_absorbed_by_the_next_foothold() {
        // The capture point 5 cm further ahead at touchdown than steady walking: the foothold
        // moves ahead by E/c · 5 cm and the next single support starts at the steady offset.
        let g = walk();
        let v = [0.3, 0.0, 0.0];
        let p = [0.0, 0.1];
        let o = steady_offset(nominal_step(1.0, v, &g), nominal_step(-1.0, v, &g), &g, W);
        let o_next = steady_offset(nominal_step(-1.0, v, &g), nominal_step(1.0, v, &g), &g, W);
        let xi_td = [0, 1].map(|i| p[i] + o[i] * (W * g.single_s()).exp());
        let nominal = foothold_for(xi_td, p, o_next, &g, W);
        let pushed = foothold_for([xi_td[0] + 0.05, xi_td[1]], p, o_next, &g, W);
        let e = (W * g.double_s()).exp();
        let gain = e / ds_gain(&g, W);
        assert!((pushed[0] - nominal[0] - 0.05 * gain).abs() < 1e-12);
        let xi = integrate_ds([xi_td[0] + 0.05, xi_td[1]], p, pushed, g.double_s());
        assert!((xi[0] - pushed[0] - o_next[0]).abs() < 1e-6);
    }

    fn cmd(seq: u64, vx: f64, gait: &str) -> VelocityCommand {
        VelocityCommand {
            header: ipc_types::Header { seq, stamp_ns: 0 },
            vx_m_s: vx,
            gait: gait_name(gait).unwrap(),
            source_id: 7,
            ..Default::default()
        }
    }

    #[test]
    fn the_filter_clamps_limits_bounds_acceleration_and_times_out() {
        let p = WalkParams::default();
        let t = GaitTable::new(&p);
        let mut f = CommandFilter::new(p.command_timeout_s, t.default_index());
        assert!(!f.wants_motion(0.0, &t));
        f.offer(&cmd(1, 1.0, "walk"), 0.0, &t);
        assert!(f.clamped && f.clamped_count == 1);
        assert_eq!(f.target(0.1, &t)[0], 0.375);
        // 0.5 m/s² from rest: 0.05 m/s after 0.1 s.
        for k in 1..=100 {
            f.advance(k as f64 * 1e-3, 1e-3, &t);
        }
        assert!((f.applied[0] - 0.05).abs() < 1e-9, "{:?}", f.applied);
        // The same command again is not counted twice; a new one within limits is not clamped.
        f.offer(&cmd(1, 1.0, "walk"), 0.2, &t);
        assert_eq!(f.clamped_count, 1);
        f.offer(&cmd(2, 0.2, "slow"), 0.2, &t);
        assert!(!f.clamped && f.gait == 0);
        // Past the timeout the target is zero.
        assert_eq!(f.target(0.2 + p.command_timeout_s + 1e-3, &t), [0.0; 3]);
        assert!(f.target(0.2 + p.command_timeout_s - 1e-3, &t)[0] > 0.0);
        // A yaw rate beyond the slow gait's 0.3 rad/s is clamped and counted.
        let mut c = cmd(3, 0.1, "");
        c.yaw_rate_rad_s = 0.5;
        f.offer(&c, 0.3, &t);
        assert!(f.clamped && f.gait == 0, "an empty gait keeps the gait");
        assert_eq!(f.target(0.3, &t)[2], 0.3);
        // The yaw rate follows at 1 rad/s²: 0.1 rad/s after 0.1 s.
        let before = f.applied[2];
        for k in 1..=100 {
            f.advance(0.3 + k as f64 * 1e-3, 1e-3, &t);
        }
        assert!(
            (f.applied[2] - before - 0.1).abs() < 1e-9,
            "{:?}",
            f.applied
        );
        let mut c = cmd(4, f64::NAN, "walk");
        c.vy_m_s = 0.05;
        f.offer(&c, 0.4, &t);
        assert_eq!(f.target(0.4, &t), [0.0, 0.05, 0.0]);
    }

    #[test]
    fn a_bad_gait_is_named_in_the_error() {
        let mut p = WalkParams::default();
        p.gaits[1].step_frequency_hz = 9.0;
        let e = p.validate(&Fields::new("robot.toml", "controller.walking"), 0.14);
        let msg = e.unwrap_err().to_string();
        assert!(
            msg.contains("controller.walking.gait[1].step_frequency_hz"),
            "{msg}"
        );
        let p = WalkParams {
            default_gait: "run".into(),
            ..Default::default()
        };
        let msg = p
            .validate(&Fields::new("robot.toml", "controller.walking"), 0.14)
            .unwrap_err()
            .to_string();
        assert!(msg.contains("default_gait"), "{msg}");
    }
}
