//! The `[controller]` section: which balance law runs, its gains, the stance gains, the
//! feature subsections (stepping, observer, sliding mode, MPC) and a scripted foot lift, with
//! the checks that name the field at fault.

use crate::gains::{StanceGains, kind_field};
use crate::mpc::MpcParams;
use crate::observer::ObserverParams;
use crate::robust::RobustParams;
use crate::stepping::SteppingParams;
use crate::vertical::VerticalModel;
use crate::walk::WalkParams;
use keel_daemon::RealtimeConfig;
use keel_robot::check::Fields;
use keel_robot::{ConfigError, JointKind, Leg, RobotConfig, parse_section};
use serde::Deserialize;

/// Where the CoM velocity comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum VelocitySource {
    /// The [`crate::estimator::VelocityFilter`] on the FK CoM position (default).
    Filter,
    /// The measured joint velocities through the FK Jacobian (no filter lag, but the encoder
    /// velocity noise passes through unfiltered).
    JointVelocities,
}

/// Which balance law runs in double support.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ControllerKind {
    /// LQR about the rest point (default).
    #[default]
    Lqr,
    /// LQR tracking of the MPC plan (solved on its own thread), LQR fallback.
    Mpc,
}

impl ControllerKind {
    /// The config spelling.
    pub fn name(self) -> &'static str {
        match self {
            ControllerKind::Lqr => "lqr",
            ControllerKind::Mpc => "mpc",
        }
    }
}

/// A scripted foot lift (`[controller.foot_lift]`): weight shift, single support, put back.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FootLift {
    /// The foot to lift.
    pub leg: Leg,
    /// Controller time at which the weight shift starts, s.
    pub at_s: f64,
    /// How long the foot stays up, s.
    pub hold_s: f64,
    /// Sole height while lifted, m. Default 0.05.
    #[serde(default = "default_lift_height")]
    pub height_m: f64,
    /// The CoM is shifted to this far inside the stance ankle (towards the lifted foot), m:
    /// still over the stance sole, and less to travel back. Default 0.02.
    #[serde(default = "default_lift_inset")]
    pub com_inset_m: f64,
}

fn default_lift_inset() -> f64 {
    0.02
}

fn default_lift_height() -> f64 {
    0.05
}

/// The `[controller]` section of the robot description.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BalanceParams {
    /// Balance law: `lqr` (default) or `mpc`.
    pub kind: ControllerKind,
    /// Control rate, Hz; the LQR gain is designed for this period. Default 1000.
    pub rate_hz: f64,
    /// LQR weight on the CoM position error, 1/m². Default 15: a compliant stance whose
    /// steady-state error under a sustained push (20 N: about 1.4 cm) the disturbance observer
    /// removes (a stiffer 100 leaves about 7 mm without it). K ≈ [−2.57, −0.72 s]: closed-loop
    /// poles near a critically damped pair at −4.4 rad/s per axis.
    pub q_position: f64,
    /// LQR weight on the CoM velocity, s²/m². Default 1.
    pub q_velocity: f64,
    /// LQR weight on the ZMP offset from rest, 1/m². Default 10.
    pub r_zmp: f64,
    /// Consecutive stale joint-state ticks after which the loop holds instead of balancing.
    /// Default 3. (Read by the loop; the controller itself does not count.)
    pub stale_ticks: u32,
    /// Consecutive ticks without any new joint state after which the loop declares the hal
    /// lost: it stops commanding, reports `HalLost`, and starts afresh from the measured joints
    /// when a hal answers again. Default 50 (50 ms at 1 kHz; a restarted hal takes longer
    /// than that to re-enter motor mode). (Read by the loop.)
    pub hal_lost_ticks: u32,
    /// Cutoff of the CoM velocity filter, Hz. Default 15.
    pub velocity_cutoff_hz: f64,
    /// CoM velocity source. Default `filter`.
    pub velocity_source: VelocitySource,
    /// How the CoM's vertical motion enters the horizontal model (`crate::vertical`):
    /// `measured` (default) uses the height the stance legs measure and its filtered
    /// acceleration; `constant` the nominal height and no vertical acceleration (the
    /// constant-height LIPM, kept as a baseline).
    pub vertical_model: VerticalModel,
    /// Cutoff of the height filter, Hz. It filters the measured height's deviation from the
    /// commanded one (whose rates are known), so its lag (about `3f/cutoff` rad at `f` Hz)
    /// applies to the legs' lag behind their commands only. Default 8 (docs/walking.md, *CoM
    /// height*: at 10 and 12 Hz two of the walking scenarios came to their limits).
    pub height_filter_hz: f64,
    /// Distance the commanded per-foot CoP keeps from its sole's edges, m. Default 0.01 (a
    /// tenth of the reference sole's width; 2 cm cost the push sweep about 3 N·s sideways).
    pub cop_margin_m: f64,
    /// Rest point (CoM and ZMP at rest) relative to the midpoint of the ankles, support frame,
    /// m. Default `[0, 0]`.
    #[serde(deserialize_with = "keel_robot::exact_array")]
    pub rest_offset_m: [f64; 2],
    /// The controller starts balancing (at start-up, and afresh after a hal came back) only a
    /// robot whose CoM leans less than this over its support, degrees from the vertical through
    /// the centre of the ankles in contact; otherwise it reports `Fault` (`NotStanding`),
    /// commands nothing, and waits until the robot stands. (Read by the loop.) Default 10: a
    /// standing robot leans about 0°, the simulated plant declares a fall at 30°. Once it
    /// balances there is no lean check: recoveries from pushes pass through leans above 25°.
    pub start_lean_deg: f64,
    /// Stance PD gains.
    pub stance_gains: StanceGains,
    /// Real-time settings of the tick thread (applied by the loop, not by this library).
    /// Default SCHED_FIFO 75 (below the hal's 80, so the bus cycle preempts the controller on a
    /// shared core), memory locked, no pinning. A `[controller.realtime]` table replaces this
    /// default as a whole: keys it leaves out take [`RealtimeConfig`]'s own defaults (0, false,
    /// none), as in the hal's section.
    pub realtime: RealtimeConfig,
    /// Capture-point stepping.
    pub stepping: SteppingParams,
    /// Disturbance observer.
    pub observer: ObserverParams,
    /// Sliding-mode robust term (off by default).
    pub robust: RobustParams,
    /// The MPC (used when `kind = "mpc"`).
    pub mpc: MpcParams,
    /// A scripted foot lift; none by default.
    pub foot_lift: Option<FootLift>,
    /// Walking on velocity commands.
    pub walking: WalkParams,
}

impl Default for BalanceParams {
    fn default() -> Self {
        Self {
            kind: ControllerKind::Lqr,
            rate_hz: keel_robot::DEFAULT_RATE_HZ,
            q_position: 15.0,
            q_velocity: 1.0,
            r_zmp: 10.0,
            stale_ticks: 3,
            hal_lost_ticks: 50,
            velocity_cutoff_hz: 15.0,
            velocity_source: VelocitySource::Filter,
            vertical_model: VerticalModel::Measured,
            height_filter_hz: 8.0,
            cop_margin_m: 0.01,
            rest_offset_m: [0.0, 0.0],
            start_lean_deg: 10.0,
            stance_gains: StanceGains::default(),
            realtime: RealtimeConfig {
                fifo_priority: 75,
                lock_memory: true,
                cpu: None,
                ..Default::default()
            },
            stepping: SteppingParams::default(),
            observer: ObserverParams::default(),
            robust: RobustParams::default(),
            mpc: MpcParams::default(),
            foot_lift: None,
            walking: WalkParams::default(),
        }
    }
}

impl BalanceParams {
    /// Parses and validates the robot description's `[controller]` section.
    pub fn from_robot(robot: &RobotConfig) -> Result<Self, ConfigError> {
        let p: Self = parse_section(&robot.controller, "controller", &robot.origin)?;
        p.validate(robot)?;
        if let Some(hal) = robot.section_rate_hz("hal")
            && hal != p.rate_hz
        {
            return Err(Fields::new(&robot.origin, "controller").error(
                "rate_hz",
                format!(
                    "{} Hz differs from hal.rate_hz = {hal} Hz: there is one control rate, the controller ticks at the rate the hal cycles",
                    p.rate_hz
                ),
            ));
        }
        Ok(p)
    }

    /// Checks the values against each other and against the robot. Errors name the field.
    pub fn validate(&self, robot: &RobotConfig) -> Result<(), ConfigError> {
        let f = Fields::new(&robot.origin, "controller");
        f.within("rate_hz", self.rate_hz, 100.0, 10_000.0, "Hz")?;
        f.positive("r_zmp", self.r_zmp)?;
        f.positive("velocity_cutoff_hz", self.velocity_cutoff_hz)?;
        f.non_negative("q_velocity", self.q_velocity)?;
        f.between("start_lean_deg", self.start_lean_deg, 1.0, 45.0, "degrees")?;
        if f.non_negative("q_position", self.q_position)? == 0.0 {
            return Err(f.error(
                "q_position",
                "must be > 0: without it the CoM position drifts",
            ));
        }
        f.sub("realtime")
            .within_int("fifo_priority", self.realtime.fifo_priority, 0, 99)?;
        if self.stale_ticks == 0 {
            return Err(f.error("stale_ticks", "must be ≥ 1"));
        }
        if self.hal_lost_ticks <= self.stale_ticks {
            return Err(f.error(
                "hal_lost_ticks",
                "must be greater than stale_ticks: a hal is lost only after it went stale",
            ));
        }
        // The height filter's Euler steps stay accurate with its pole well inside the rate.
        let height_max = self.rate_hz / 20.0;
        f.within(
            "height_filter_hz",
            self.height_filter_hz,
            1.0,
            height_max,
            "Hz",
        )?;
        let nyquist = self.rate_hz / 2.0;
        if self.velocity_cutoff_hz >= nyquist {
            return Err(f.error(
                "velocity_cutoff_hz",
                format!(
                    "must be below half the control rate ({nyquist} Hz), got {}",
                    self.velocity_cutoff_hz
                ),
            ));
        }
        let sole = &robot.geometry.sole;
        let narrowest = ((sole.front_m + sole.back_m) / 2.0).min(sole.inner_m.min(sole.outer_m));
        if !(self.cop_margin_m.is_finite()
            && self.cop_margin_m >= 0.0
            && self.cop_margin_m < narrowest)
        {
            return Err(f.error(
                "cop_margin_m",
                format!(
                    "must lie in [0, {narrowest}) m (the narrowest half-sole), got {}",
                    self.cop_margin_m
                ),
            ));
        }
        let [x, y] = self.rest_offset_m;
        let (x_lo, x_hi) = (
            -sole.back_m + self.cop_margin_m,
            sole.front_m - self.cop_margin_m,
        );
        if !(x.is_finite() && x >= x_lo && x <= x_hi) {
            return Err(f.error(
                "rest_offset_m",
                format!("x must lie in [{x_lo}, {x_hi}] m (the soles less the margin), got {x}"),
            ));
        }
        let half_width = robot.geometry.hip_width_m / 2.0;
        if !(y.is_finite() && y.abs() < half_width) {
            return Err(f.error(
                "rest_offset_m",
                format!("y must lie strictly between the ankles (|y| < {half_width} m), got {y}"),
            ));
        }
        self.stepping.validate(&f.sub("stepping"))?;
        self.observer.validate(&f.sub("observer"))?;
        self.robust.validate(&f.sub("robust"))?;
        self.mpc.validate(&f.sub("mpc"))?;
        self.walking
            .validate(&f.sub("walking"), self.stepping.min_foot_separation_m)?;
        self.validate_bob(robot, &f.sub("walking"))?;
        if let Some(l) = &self.foot_lift {
            let lift = f.sub("foot_lift");
            lift.non_negative("at_s", l.at_s)?;
            lift.positive("hold_s", l.hold_s)?;
            let inner = robot.geometry.sole.inner_m - self.cop_margin_m;
            if !(l.com_inset_m.is_finite() && l.com_inset_m >= 0.0 && l.com_inset_m <= inner) {
                return Err(lift.error(
                    "com_inset_m",
                    format!(
                        "must lie in [0, {inner}] m (the inner sole less the CoP margin), got {}",
                        l.com_inset_m
                    ),
                ));
            }
            lift.between("height_m", l.height_m, 0.01, 0.3, "m")?;
        }
        self.validate_stance_gains(robot, &f.sub("stance_gains"))
    }

    /// Every gait's highest CoM within the stance leg's reach, with the knee bent by at least
    /// `MIN_KNEE_BEND_RAD` (a straight knee is the IK's singularity).
    fn validate_bob(&self, robot: &RobotConfig, f: &Fields) -> Result<(), ConfigError> {
        const MIN_KNEE_BEND_RAD: f64 = 0.35;
        let g = &robot.geometry;
        let (l1, l2) = (g.thigh_length_m, g.shank_length_m);
        let reach = (l1 * l1 + l2 * l2 + 2.0 * l1 * l2 * MIN_KNEE_BEND_RAD.cos()).sqrt();
        let drop = g.com_height_m - g.com_above_hip_m - g.ankle_height_m;
        for (i, gait) in self.walking.gaits.iter().enumerate() {
            if drop + gait.com_bob_m > reach {
                return Err(f.sub(&format!("gait[{i}]")).error(
                    "com_bob_m",
                    format!(
                        "{} m lifts the hip {:.3} m above the ankle: more than the leg reaches with the knee bent {MIN_KNEE_BEND_RAD} rad ({reach:.3} m)",
                        gait.com_bob_m,
                        drop + gait.com_bob_m
                    ),
                ));
            }
        }
        Ok(())
    }

    /// Stance gains within each joint's motor ranges.
    fn validate_stance_gains(&self, robot: &RobotConfig, f: &Fields) -> Result<(), ConfigError> {
        for kind in [
            JointKind::HipYaw,
            JointKind::HipRoll,
            JointKind::HipPitch,
            JointKind::Knee,
        ] {
            let g = self.stance_gains.of(kind).expect("PD-held kind");
            let name = kind_field(kind);
            for leg in Leg::BOTH {
                let j = &robot.joints[robot.joint_index(leg, kind)];
                for (field, v, max) in [
                    ("kp_nm_per_rad", g.kp_nm_per_rad, j.motor.kp_max_nm_per_rad),
                    (
                        "kd_nm_s_per_rad",
                        g.kd_nm_s_per_rad,
                        j.motor.kd_max_nm_s_per_rad,
                    ),
                ] {
                    if !(v.is_finite() && v >= 0.0 && v <= max) {
                        return Err(f.error(
                            &format!("{name}.{field}"),
                            format!(
                                "must lie in [0, {max}] (the {} range of joint `{}`), got {v}",
                                j.motor.name, j.name
                            ),
                        ));
                    }
                }
            }
        }
        Ok(())
    }
}
