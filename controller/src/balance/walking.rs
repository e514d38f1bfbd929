//! Walking in the support machine: when a walk starts (a velocity command while standing: a
//! weight shift over the first stance foot), each walking step's swing and its foothold (the
//! deadbeat capture-point rule of [`crate::walk`]), the double support between steps, and when a
//! walk ends (a zero command, the robot slow and its feet side by side at a touchdown). Gait
//! changes blend the step parameters over `walking.transition_steps` steps.

use super::estimate::Estimate;
use super::law::CopCommand;
use super::phase::{Support, Swing};
use super::{BalanceController, other, turn};
use crate::stepping;
use crate::walk::{
    CommandFilter, GaitNumbers, GaitTable, foothold_for, nominal_step, steady_offset,
};
use ipc_types::VelocityCommand;
use keel_robot::Leg;

/// A walk ends at a touchdown faster than `stop_speed_m_s` if its capture point lies at least
/// this far inside both feet's polygon, m.
const STOP_CAPTURE_INSET_M: f64 = 0.03;
/// A walk ends only with the feet this close along the heading, m.
const FEET_ALIGNED_M: f64 = 0.06;
/// Fraction of a stride's relative speed error the plan corrects per step.
const SCALE_GAIN: f64 = 0.3;
/// Largest correction of the planned velocity, as a fraction.
const MAX_SCALE_CHANGE: f64 = 0.3;
/// Slowest speed on an axis whose steps teach the correction, m/s.
const MIN_LEARN_SPEED_M_S: f64 = 0.05;

/// The walking state the tick carries.
#[derive(Debug, Clone, Copy)]
pub(super) struct WalkState {
    pub filter: CommandFilter,
    /// Stepping on command.
    pub active: bool,
    /// The gait whose numbers the steps are blending towards.
    pub gait_index: usize,
    /// The numbers the blend started from.
    pub from: GaitNumbers,
    /// Steps into the blend (`walking.transition_steps`: done).
    pub blend_step: u32,
    /// Per-axis factor on the velocity the steps plan with: what the step model misses (the
    /// CoP's path in double support, the touchdown lag), learnt from the measured strides.
    pub scale: [f64; 2],
    /// The last walking step: its vector (landed ankle − stance ankle), m, and duration, s.
    pub last_step: Option<([f64; 2], f64)>,
    /// The last walking touchdown of this walk, s.
    pub last_touchdown_s: Option<f64>,
}

impl WalkState {
    pub fn new(p: &crate::walk::WalkParams, gaits: &GaitTable) -> Self {
        let g = gaits.default_index();
        Self {
            filter: CommandFilter::new(p.command_timeout_s, g),
            active: false,
            gait_index: g,
            from: gaits.get(g),
            blend_step: p.transition_steps,
            scale: [1.0; 2],
            last_step: None,
            last_touchdown_s: None,
        }
    }

    /// The velocity the steps are planned for: the command plus the learnt correction.
    pub fn planned_velocity(&self) -> [f64; 3] {
        let v = self.filter.applied;
        [v[0] * self.scale[0], v[1] * self.scale[1], v[2]]
    }

    /// Learns from a finished step (vector `d`, duration `t_s`): over the last two steps (a
    /// stride, so the alternating width cancels) the measured velocity against the command.
    fn learn(&mut self, d: [f64; 2], t_s: f64) {
        if let Some((d0, t0)) = self.last_step {
            let t = t0 + t_s;
            if t > 1e-3 {
                let v = self.filter.applied;
                for i in 0..2 {
                    // Only while the axis moves steadily enough to measure a ratio.
                    if v[i].abs() < MIN_LEARN_SPEED_M_S {
                        continue;
                    }
                    let measured = (d0[i] + d[i]) / t;
                    let error = (v[i] - measured) / v[i];
                    self.scale[i] = (self.scale[i] * (1.0 + SCALE_GAIN * error))
                        .clamp(1.0 - MAX_SCALE_CHANGE, 1.0 + MAX_SCALE_CHANGE);
                }
            }
        }
        self.last_step = Some((d, t_s));
    }

    /// The step parameters in use, blending over `transition_steps` steps.
    pub fn numbers(&self, gaits: &GaitTable, transition_steps: u32) -> GaitNumbers {
        let n = transition_steps.max(1);
        self.from.blend(
            &gaits.get(self.gait_index),
            self.blend_step.min(n) as f64 / n as f64,
        )
    }

    /// Moves the blend on one step (at a touchdown), starting a new blend if the commanded gait
    /// changed; standing, a new gait applies at once.
    fn advance_gait(&mut self, gaits: &GaitTable, transition_steps: u32) {
        let want = self.filter.gait;
        if want != self.gait_index {
            self.from = if self.active {
                self.numbers(gaits, transition_steps)
            } else {
                gaits.get(want)
            };
            self.gait_index = want;
            self.blend_step = if self.active { 1 } else { transition_steps };
        } else if self.blend_step < transition_steps {
            self.blend_step += 1;
        }
    }
}

impl BalanceController {
    /// Takes a velocity command (the newest of the command service); a repeat of the one held
    /// changes nothing. allocates: no, blocks: no.
    pub fn offer_command(&mut self, cmd: &VelocityCommand) {
        self.walk.filter.offer(cmd, self.time_s, &self.model.gaits);
    }

    /// Advances the command filter by one tick. allocates: no.
    pub(super) fn advance_command(&mut self, dt_s: f64) {
        self.walk
            .filter
            .advance(self.time_s, dt_s, &self.model.gaits);
        if !self.walk.active {
            self.advance_gait();
        }
    }

    /// The step parameters in use. allocates: no.
    pub(super) fn gait(&self) -> GaitNumbers {
        let steps = self.model.params.walking.transition_steps;
        self.walk.numbers(&self.model.gaits, steps)
    }

    fn advance_gait(&mut self) {
        let steps = self.model.params.walking.transition_steps;
        self.walk.advance_gait(&self.model.gaits, steps);
    }

    /// The first stance foot if a walk should start now: the right one when the command goes
    /// left (the left foot steps first), else the left. allocates: no.
    pub(super) fn walk_start(&self) -> Option<Leg> {
        let p = &self.model.params.walking;
        let f = &self.walk.filter;
        if !p.enabled || self.walk.active || !f.wants_motion(self.time_s, &self.model.gaits) {
            return None;
        }
        let target = f.target(self.time_s, &self.model.gaits);
        Some(if target[1] > 0.0 {
            Leg::Right
        } else {
            Leg::Left
        })
    }

    /// The heading the pelvis reference will have `ahead_s` from now, turning at the planned
    /// yaw rate, rad. allocates: no.
    pub(super) fn heading_ahead(&self, ahead_s: f64) -> f64 {
        self.heading_ref_rad + self.walk.filter.applied[2] * ahead_s
    }

    /// The planned capture-point offset from `stance`'s ankle at the start of its single
    /// support, for the velocity now, when the step off `stance` lands at heading
    /// `heading_rad` (and the one after it a step's turn later). allocates: no.
    fn walk_offset(&self, stance: Leg, heading_rad: f64) -> [f64; 2] {
        let g = self.gait();
        let v = self.walk.planned_velocity();
        let side = stance.side();
        let turn_per_step = v[2] * g.period_s;
        steady_offset(
            turn(nominal_step(side, v, &g), heading_rad),
            turn(nominal_step(-side, v, &g), heading_rad + turn_per_step),
            &g,
            self.model.omega_per_s,
        )
    }

    /// The heading a walking foot lands with when it touches down `t_rem_s` from now: half
    /// way through the turn it will stand for (a double support, the other foot's swing,
    /// a double support), so its hip turns equally either side of straight. allocates: no.
    pub(super) fn landing_yaw(&self, t_rem_s: f64) -> f64 {
        let g = self.gait();
        self.heading_ahead(t_rem_s + (g.period_s + g.double_s()) / 2.0)
    }

    /// Where the weight shift before a walk puts the CoM: the planned start of the first
    /// single support (at rest, capture point and CoM coincide). allocates: no.
    pub(super) fn walk_shift_target(&self, stance: Leg) -> [f64; 2] {
        let a = self.feet_w[stance as usize];
        let o = self.walk_offset(stance, self.heading_ahead(self.gait().single_s()));
        [a[0] + o[0], a[1] + o[1]]
    }

    /// A walking step of `leg` starting now. allocates: no.
    pub(super) fn walk_swing(&self, leg: Leg, now: f64, q: &[f64]) -> Swing {
        let g = self.gait();
        let t_ss = g.single_s();
        Swing {
            leg,
            lift: false,
            started_s: now,
            duration_s: g.single_s(),
            height_m: g.step_height_m,
            bob_m: g.com_bob_m,
            from_m: self.feet_w[leg as usize],
            to_m: self.feet_w[leg as usize],
            last_q: self.model.estimator.leg_angles(q, leg),
            walk: true,
            offset_m: self.walk_offset(other(leg), self.heading_ahead(t_ss)),
            from_yaw_rad: self.feet_yaw_w[leg as usize],
            to_yaw_rad: self.landing_yaw(t_ss),
        }
    }

    /// The foothold of walking step `s`: the ankle whose double support starts the next single
    /// support at its planned offset (from the capture point predicted at touchdown under the
    /// present CoP and force), within the leg's reach and clear of the stance foot; and the
    /// heading it lands with. allocates: no.
    pub(super) fn walk_foothold(
        &self,
        s: &Swing,
        est: &Estimate,
        cop: &CopCommand,
    ) -> ([f64; 2], f64) {
        let m = &self.model;
        let sp = &m.params.stepping;
        let g = self.gait();
        let now = self.time_s;
        let t_rem = (s.duration_s - (now - s.started_s)).max(0.0) + sp.landing_delay_s;
        let (xi, p, f, w) = (est.capture_point_m, cop.p_des_m, est.force_n, m.omega_per_s);
        let xi_td = stepping::predict_capture_point(xi, p, f, w, m.mass_kg, t_rem);
        // The next single support stands on the landing foot; its step lands a step later.
        let heading_td = self.heading_ahead(t_rem);
        let o_next = self.walk_offset(s.leg, self.heading_ahead(t_rem + g.period_s));
        let target = foothold_for(xi_td, p, o_next, &g, w);
        let c_td = stepping::predict_com(est.com_m, est.com_vel_m_s, p, f, w, m.mass_kg, t_rem);
        // The hip where the pelvis will be turned at touchdown.
        let h = m.estimator.legs().hip(s.leg);
        let hip = turn([h.x, h.y], heading_td);
        let to = stepping::foothold(
            target,
            [c_td[0] + hip[0], c_td[1] + hip[1]],
            self.feet_w[other(s.leg) as usize],
            s.leg.side(),
            sp.max_reach_m,
            sp.min_foot_separation_m,
            heading_td,
        );
        (to, self.landing_yaw(t_rem))
    }

    /// The phase after walking step `leg` touched down: the double support towards the next
    /// step, or (a zero command, slow or capturable on the ankles, feet side by side) standing,
    /// from this tick's estimate `est`. allocates: no.
    pub(super) fn walk_touchdown(&mut self, leg: Leg, now: f64, est: &Estimate) -> Support {
        let v = est.com_vel_m_s;
        let stop_speed = self.model.params.walking.stop_speed_m_s;
        let still = !self.walk.filter.wants_motion(now, &self.model.gaits);
        let (i, st) = (leg as usize, other(leg) as usize);
        // The step in the heading frame: forward along the heading, then sideways.
        let d = turn(
            [
                self.feet_w[i][0] - self.feet_w[st][0],
                self.feet_w[i][1] - self.feet_w[st][1],
            ],
            -self.heading_rad,
        );
        let aligned = d[0].abs() < FEET_ALIGNED_M;
        if let Some(t0) = self.walk.last_touchdown_s {
            self.walk.learn(d, now - t0);
        }
        self.walk.last_touchdown_s = Some(now);
        self.advance_gait();
        let v = turn(v, -self.heading_rad);
        // Capturable on the ankles: the capture point well inside both feet's polygon.
        let polygon = self
            .model
            .support_polygon(&self.feet_w, &self.feet_yaw_w, [true, true]);
        let capturable = polygon.signed_distance(est.capture_point_m) > STOP_CAPTURE_INSET_M;
        let slow = v[0].abs() < stop_speed || capturable;
        if !self.model.params.walking.enabled || (still && slow && aligned) {
            self.walk.active = false;
            self.walk.last_step = None;
            self.walk.last_touchdown_s = None;
            return Support::Double;
        }
        Support::WalkDouble {
            stance: leg,
            from_m: self.last_p_des,
            started_s: now,
            duration_s: self.gait().double_s(),
        }
    }

    /// The next footholds after this tick, x, y, yaw (up to two: the swing's, then the nominal
    /// one after it), and how many. allocates: no.
    pub(super) fn planned_footsteps(&self) -> ([[f64; 3]; 2], u32) {
        let mut out = [[0.0; 3]; 2];
        let g = self.gait();
        let v = self.walk.planned_velocity();
        // The foot landing next (on `leg`'s side) and its heading, then the other one after it.
        let (first, yaw, leg) = match self.support {
            Support::Swing(s) if s.walk => (s.to_m, s.to_yaw_rad, s.leg),
            Support::WalkDouble { stance, .. } => {
                let a = self.feet_w[stance as usize];
                let t = g.double_s() + g.single_s();
                let d = turn(nominal_step(stance.side(), v, &g), self.heading_ahead(t));
                (
                    [a[0] + d[0], a[1] + d[1]],
                    self.landing_yaw(t),
                    other(stance),
                )
            }
            _ => return (out, 0),
        };
        let turn_per_step = v[2] * g.period_s;
        let d = turn(
            nominal_step(leg.side(), v, &g),
            yaw + turn_per_step - (g.period_s + g.double_s()) / 2.0 * v[2],
        );
        out[0] = [first[0], first[1], yaw];
        out[1] = [first[0] + d[0], first[1] + d[1], yaw + turn_per_step];
        (out, 2)
    }
}
