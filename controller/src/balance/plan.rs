//! The walking planners' view of the footstep plan, and the preview planner's state.
//!
//! While walking, [`SupportPlan`] lays the supports ahead out in time: the present phase (the
//! single support of a walking step, or the double support after its touchdown), then for each
//! planned foothold a double support (`T_ds`) and a single support (`T_ss`) on it. The
//! footholds are the capture-point rule's: the swing foot's, then nominal steps of the planned
//! velocity, turned as the walk turns. Its ZMP reference is the centre of the support: the
//! stance sole's centre in single support, moving linearly from one sole's centre to the next
//! in double support. Its polygons are the stance sole, or the hull of both soles.
//!
//! The preview planner ([`crate::preview`]) steps its servo every `preview.sample_s` along
//! this reference; the walking MPC fills one knot per polygon and reference from it
//! ([`BalanceController::mpc_input`]). Everything here is `Copy` or preallocated at start-up:
//! allocates: no, blocks: no.

use super::estimate::Estimate;
use super::phase::Support;
use super::{BalanceController, Model, other, turn};
use crate::mpc::MpcPlan;
use crate::preview::{PreviewAxis, PreviewGains};
use crate::support::ConvexPolygon;
use crate::walk::{WalkPlanner, nominal_step};
use keel_robot::Leg;

/// Most phases a plan holds (enough for 2 s of the fastest gait).
pub(super) const MAX_PHASES: usize = 12;

/// A foot on the ground in the plan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Foot {
    pub leg: Leg,
    /// Ankle, world, m.
    pub ankle_m: [f64; 2],
    /// Heading, rad.
    pub yaw_rad: f64,
}

/// One phase of the plan, from `start_s` to `end_s` after now.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct PlanPhase {
    pub start_s: f64,
    pub end_s: f64,
    /// The foot standing (single support), or the foot the weight moves to (double support).
    pub to: Foot,
    /// Double support: the foot the weight leaves and where the ZMP reference starts, m.
    pub from: Option<(Foot, [f64; 2])>,
}

/// The supports ahead; see the module documentation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct SupportPlan {
    pub phases: [PlanPhase; MAX_PHASES],
    pub count: usize,
}

impl SupportPlan {
    /// The phase at `t_s` after now (the first before the plan, the last after it).
    pub fn phase_at(&self, t_s: f64) -> &PlanPhase {
        let n = self.count.max(1);
        self.phases[..n]
            .iter()
            .find(|p| t_s < p.end_s)
            .unwrap_or(&self.phases[n - 1])
    }

    /// The ZMP reference at `t_s` after now, world, m.
    pub fn zmp_ref(&self, m: &Model, t_s: f64) -> [f64; 2] {
        let p = self.phase_at(t_s);
        let to = m.sole_centre(&p.to);
        match p.from {
            None => to,
            Some((_, from)) => {
                let span = (p.end_s - p.start_s).max(1e-9);
                let s = ((t_s - p.start_s) / span).clamp(0.0, 1.0);
                [0, 1].map(|i| from[i] + (to[i] - from[i]) * s)
            }
        }
    }

    /// The support polygon at `t_s` after now. allocates: no.
    pub fn polygon(&self, m: &Model, t_s: f64) -> ConvexPolygon {
        let p = self.phase_at(t_s);
        let mut feet = [[0.0; 2]; 2];
        let mut yaw = [0.0; 2];
        let mut contact = [false; 2];
        for f in [Some(p.to), p.from.map(|(f, _)| f)].into_iter().flatten() {
            let i = f.leg as usize;
            feet[i] = f.ankle_m;
            yaw[i] = f.yaw_rad;
            contact[i] = true;
        }
        m.support_polygon(&feet, &yaw, contact)
    }

    fn push(&mut self, start_s: f64, end_s: f64, to: Foot, from: Option<(Foot, [f64; 2])>) {
        if self.count < MAX_PHASES {
            self.phases[self.count] = PlanPhase {
                start_s,
                end_s,
                to,
                from,
            };
            self.count += 1;
        }
    }
}

impl Model {
    /// The centre of `foot`'s sole, world, m. allocates: no.
    pub(super) fn sole_centre(&self, foot: &Foot) -> [f64; 2] {
        let b = self.sole_bounds[foot.leg as usize];
        let c = turn([(b[0] + b[1]) / 2.0, (b[2] + b[3]) / 2.0], foot.yaw_rad);
        [foot.ankle_m[0] + c[0], foot.ankle_m[1] + c[1]]
    }
}

/// The preview planner's state (with `planner = "preview"`).
#[derive(Debug, Clone)]
pub(super) struct PreviewPlanner {
    gains: PreviewGains,
    /// x, y: the planned CoM at `time_s` and the jerk held from there.
    axes: [PreviewAxis; 2],
    /// Controller time of the axes' state, s.
    time_s: f64,
    /// Planning a walk (else the state is stale and restarts from the estimate).
    pub active: bool,
    /// The previewed ZMP reference per axis, preallocated.
    future: [Vec<f64>; 2],
}

impl PreviewPlanner {
    /// Allocates the preview buffers (start-up).
    pub fn new(gains: PreviewGains) -> Self {
        let n = gains.preview.len();
        Self {
            gains,
            axes: [PreviewAxis::default(); 2],
            time_s: 0.0,
            active: false,
            future: [vec![0.0; n], vec![0.0; n]],
        }
    }

    /// How far ahead it previews, s.
    pub fn preview_s(&self) -> f64 {
        self.gains.preview.len() as f64 * self.gains.model.dt_s
    }

    /// Fills the preview of the sample starting at `self.time_s` (`now_s` is the plan's
    /// origin) and returns the reference there.
    fn fill_future(&mut self, m: &Model, plan: &SupportPlan, now_s: f64) -> [f64; 2] {
        let dt = self.gains.model.dt_s;
        let t0 = self.time_s - now_s;
        for j in 0..self.future[0].len() {
            let p = plan.zmp_ref(m, t0 + (j + 1) as f64 * dt);
            self.future[0][j] = p[0];
            self.future[1][j] = p[1];
        }
        plan.zmp_ref(m, t0)
    }

    /// The jerks of the sample starting at `self.time_s`.
    fn plan_jerks(&mut self, m: &Model, plan: &SupportPlan, now_s: f64) {
        let p_now = self.fill_future(m, plan, now_s);
        for (i, axis) in self.axes.iter_mut().enumerate() {
            axis.plan_jerk(&self.gains, p_now[i], &self.future[i]);
        }
    }

    /// Moves the plan on to `now_s` along `plan`, starting from the estimate if it was not
    /// planning. allocates: no.
    pub fn advance(&mut self, m: &Model, plan: &SupportPlan, est: &Estimate, now_s: f64) {
        if !self.active {
            // Bumpless, from the estimate: the first jerk is zero.
            self.time_s = now_s;
            self.active = true;
            let p_now = self.fill_future(m, plan, now_s);
            self.axes = [0, 1].map(|i| {
                let x = [est.com_m[i], est.com_vel_m_s[i], est.com_acc_m_s2[i]];
                PreviewAxis::bumpless(&self.gains, x, p_now[i], &self.future[i])
            });
            self.plan_jerks(m, plan, now_s);
            return;
        }
        let dt = self.gains.model.dt_s;
        while now_s >= self.time_s + dt - 1e-9 {
            for axis in self.axes.iter_mut() {
                axis.advance(&self.gains);
            }
            self.time_s += dt;
            self.plan_jerks(m, plan, now_s);
        }
    }

    /// The planned CoM position, velocity and acceleration at `now_s`.
    pub fn sample(&self, now_s: f64) -> [[f64; 2]; 3] {
        let s = self.axes.map(|a| a.sample(now_s - self.time_s));
        [0, 1, 2].map(|k| [s[0][k], s[1][k]])
    }
}

impl BalanceController {
    /// Where the step off `stance` lands `t_land_s` from now by the nominal step of the planned
    /// velocity (not the capture-point rule's foothold, which is re-planned every tick from the
    /// state the plan itself drives: planning with it closes a loop through the preview that
    /// swings the CoP from heel to toe). allocates: no.
    fn nominal_foothold(&self, stance: &Foot, t_land_s: f64) -> Foot {
        let g = self.gait();
        let v = self.walk.planned_velocity();
        let d = turn(
            nominal_step(stance.leg.side(), v, &g),
            self.heading_ahead(t_land_s),
        );
        Foot {
            leg: other(stance.leg),
            ankle_m: [stance.ankle_m[0] + d[0], stance.ankle_m[1] + d[1]],
            yaw_rad: self.landing_yaw(t_land_s),
        }
    }

    /// The supports from now over at least `horizon_s` while `support` is a walking phase
    /// (else `None`). allocates: no.
    pub(super) fn support_plan(&self, support: &Support, horizon_s: f64) -> Option<SupportPlan> {
        let g = self.gait();
        let v = self.walk.planned_velocity();
        let now = self.time_s;
        let foot = |leg: Leg| Foot {
            leg,
            ankle_m: self.feet_w[leg as usize],
            yaw_rad: self.feet_yaw_w[leg as usize],
        };
        let mut plan = SupportPlan {
            phases: [PlanPhase {
                start_s: 0.0,
                end_s: 0.0,
                to: foot(Leg::Left),
                from: None,
            }; MAX_PHASES],
            count: 0,
        };
        // The foot standing when the next double support starts, that double support's
        // start, and the foot landing there.
        let (mut stance, mut t, mut next) = match *support {
            Support::Swing(s) if s.walk => {
                let stance = foot(other(s.leg));
                let t_rem = (s.duration_s - (now - s.started_s)).max(0.0);
                plan.push(s.started_s - now, t_rem, stance, None);
                (stance, t_rem, self.nominal_foothold(&stance, t_rem))
            }
            Support::WalkDouble {
                stance,
                started_s,
                duration_s,
                ..
            } => {
                let (to, from) = (foot(stance), foot(other(stance)));
                let end = (started_s + duration_s - now).max(0.0);
                let from_centre = self.model.sole_centre(&from);
                plan.push(started_s - now, end, to, Some((from, from_centre)));
                let t_ss = end + g.single_s();
                plan.push(end, t_ss, to, None);
                (to, t_ss, self.nominal_foothold(&to, t_ss))
            }
            _ => return None,
        };
        let turn_per_step = v[2] * g.period_s;
        while plan.count + 2 <= MAX_PHASES {
            let from = self.model.sole_centre(&stance);
            plan.push(t, t + g.double_s(), next, Some((stance, from)));
            plan.push(t + g.double_s(), t + g.period_s, next, None);
            t += g.period_s;
            if t >= horizon_s {
                break;
            }
            let d = turn(
                nominal_step(next.leg.side(), v, &g),
                next.yaw_rad + turn_per_step - (g.period_s + g.double_s()) / 2.0 * v[2],
            );
            stance = next;
            next = Foot {
                leg: other(next.leg),
                ankle_m: [next.ankle_m[0] + d[0], next.ankle_m[1] + d[1]],
                yaw_rad: next.yaw_rad + turn_per_step,
            };
        }
        Some(plan)
    }

    /// Advances the preview planner to this tick (with `planner = "preview"`; a non-walking
    /// phase stops it). allocates: no.
    pub(super) fn advance_planner(&mut self, support: &Support, est: &Estimate) {
        let Some(horizon) = self.preview.as_ref().map(|p| p.preview_s()) else {
            return;
        };
        let plan = self.support_plan(support, horizon + 0.1);
        let now = self.time_s;
        let (m, preview) = (&self.model, self.preview.as_mut().expect("checked above"));
        match plan {
            Some(plan) => preview.advance(m, &plan, est, now),
            None => preview.active = false,
        }
    }

    /// The planned CoM position, velocity and acceleration at this tick from the walking
    /// planner (preview, or the MPC's walking plan), if it has one; and whether the MPC planner
    /// wanted one and had none. allocates: no.
    pub(super) fn planned_com(&self, plan: Option<&MpcPlan>) -> (Option<[[f64; 2]; 3]>, bool) {
        let m = &self.model;
        let now = self.time_s;
        match m.params.walking.planner {
            WalkPlanner::CapturePoint => (None, false),
            WalkPlanner::Preview => (
                self.preview
                    .as_ref()
                    .filter(|p| p.active)
                    .map(|p| p.sample(now)),
                false,
            ),
            WalkPlanner::Mpc => {
                let pt = plan
                    .filter(|p| p.walking && p.usable_at(now, m.params.mpc.max_plan_age_s))
                    .and_then(|p| p.sample(now));
                match pt {
                    Some(pt) => (Some([pt.com_m, pt.com_vel_m_s, pt.com_acc_m_s2]), false),
                    None => (None, true),
                }
            }
        }
    }
}
