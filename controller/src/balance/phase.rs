//! Stage 3 of the tick: the support-phase machine. Double support balances; a scripted foot lift
//! first shifts the weight over the stance foot; a swing (a capture step or the lift) ends at
//! touchdown. A capture step starts when the capture point comes within
//! `stepping.trigger_margin_m` of the support polygon's boundary, or when a foot has left the
//! ground or a stance leg is stretched beyond its reach.

use super::estimate::{Estimate, Kinematics};
use super::telemetry::Phase;
use super::{BalanceController, other};
use crate::kinematics::LegAngles;
use keel_robot::Leg;

/// How far below the ground the swing sole is commanded once its trajectory has ended, so that
/// it meets the ground, m.
pub const PRESS_M: f64 = 0.01;
/// A swing sole this close to the stance sole's height counts as landed, m.
const TOUCHDOWN_HEIGHT_M: f64 = 0.003;
/// A touchdown is accepted only after this fraction of the swing (the foot must have risen).
const TOUCHDOWN_AFTER: f64 = 0.5;
/// A foot whose sole is this much higher than the other's has left the ground, m.
const LOST_CONTACT_M: f64 = 0.008;
/// A stance leg this much beyond `stepping.max_reach_m` from its hip must step, m.
const STRETCH_MARGIN_M: f64 = 0.03;
/// Rising and lowering fraction of a foot lift's duration.
pub const LIFT_RAMP: f64 = 0.25;
/// Weight shift done when the CoM is this close to the stance ankle (m) and this slow (m/s).
const SHIFT_DONE_M: f64 = 0.012;
const SHIFT_DONE_M_S: f64 = 0.03;
/// A weight shift that has not converged after this long lifts anyway, s.
const SHIFT_TIMEOUT_S: f64 = 3.0;

/// A foot in the air: a capture step or a scripted lift.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Swing {
    /// The leg in the air.
    pub leg: Leg,
    /// A scripted lift (else a capture step).
    pub lift: bool,
    /// When it started, controller time, s.
    pub started_s: f64,
    /// Its nominal duration, s.
    pub duration_s: f64,
    /// Apex height of the sole, m.
    pub height_m: f64,
    /// Walking: how far the stance leg lifts the CoM at mid-stance, m (0 for other steps).
    pub bob_m: f64,
    /// Where the ankle started, world, m.
    pub from_m: [f64; 2],
    /// Where the ankle goes, world, m.
    pub to_m: [f64; 2],
    /// The last reachable IK solution of the swing leg.
    pub last_q: LegAngles,
    /// A walking step (else a capture step or a lift).
    pub walk: bool,
    /// Walking: the capture point's planned offset from the stance ankle at the start, m.
    pub offset_m: [f64; 2],
    /// The foot's world heading when it lifted, rad.
    pub from_yaw_rad: f64,
    /// The world heading it lands with, rad.
    pub to_yaw_rad: f64,
}

impl Swing {
    /// Fraction of the nominal duration elapsed at controller time `now_s` (may exceed 1).
    pub fn phase(&self, now_s: f64) -> f64 {
        (now_s - self.started_s) / self.duration_s
    }
}

/// The support phase.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Support {
    /// Both feet on the ground, balancing.
    Double,
    /// Moving the CoM over `stance` before a foot lift or the first walking step.
    Shift {
        /// The foot that will stand.
        stance: Leg,
        /// When the shift began, s.
        since_s: f64,
        /// The first step of a walk follows (else a foot lift).
        walk: bool,
    },
    /// A foot in the air.
    Swing(Swing),
    /// Walking: both feet down while the CoP moves from where the last single support left it
    /// to the ankle that just landed.
    WalkDouble {
        /// The foot that landed (the next stance foot).
        stance: Leg,
        /// The CoP at touchdown, world, m.
        from_m: [f64; 2],
        /// Touchdown time, s.
        started_s: f64,
        /// Its duration, s.
        duration_s: f64,
    },
}

impl Support {
    /// Which feet carry weight.
    pub fn contact(&self) -> [bool; 2] {
        match self {
            Support::Double | Support::Shift { .. } | Support::WalkDouble { .. } => [true, true],
            Support::Swing(s) => {
                let mut c = [true, true];
                c[s.leg as usize] = false;
                c
            }
        }
    }

    /// The phase as telemetry reports it.
    pub fn phase(&self) -> Phase {
        match self {
            Support::Double | Support::WalkDouble { .. } => Phase::Double,
            Support::Shift { .. } => Phase::Shift,
            Support::Swing(s) if s.lift => Phase::Lift,
            Support::Swing(_) => Phase::Step,
        }
    }
}

impl BalanceController {
    /// The support phase for this tick, from the last one: starts a shift, a lift or a capture
    /// step, or ends a swing at touchdown (placing the landed foot and counting the step).
    /// allocates: no.
    pub(super) fn advance_support(
        &mut self,
        est: &Estimate,
        kin: &Kinematics,
        q: &[f64],
    ) -> Support {
        let m = &self.model;
        let now = self.time_s;
        let sp = &m.params.stepping;
        match self.support {
            Support::Double => {
                let lift_due = m
                    .params
                    .foot_lift
                    .filter(|l| !self.lift_done && now >= l.at_s);
                if let Some(l) = lift_due {
                    return Support::Shift {
                        stance: other(l.leg),
                        since_s: now,
                        walk: false,
                    };
                }
                if let Some(stance) = self.walk_start() {
                    return Support::Shift {
                        stance,
                        since_s: now,
                        walk: true,
                    };
                }
                if !sp.enabled || now - self.last_touchdown_s < sp.settle_s {
                    return Support::Double;
                }
                // A foot the plant (or the world) took off the ground, or a leg stretched past
                // its reach, must step whatever the capture point says. (Not just after a
                // touchdown: the landing foot may still be settling flat, and a foot that landed
                // far out is stretched until the CoM comes over it.)
                let forced = Leg::BOTH.into_iter().find(|&leg| {
                    let i = leg as usize;
                    let lifted = kin.sole[i].z - kin.sole[1 - i].z > LOST_CONTACT_M;
                    let hip = m.estimator.legs().hip(leg);
                    let stretch = (kin.ankle[i].x - hip.x).hypot(kin.ankle[i].y - hip.y);
                    lifted || stretch > sp.max_reach_m + STRETCH_MARGIN_M
                });
                let polygon = m.support_polygon(&self.feet_w, &kin.yaw, [true, true]);
                let cp_margin = polygon.signed_distance(est.capture_point_m);
                let leg = match forced {
                    Some(leg) => leg,
                    None if cp_margin < sp.trigger_margin_m => self.step_leg(est),
                    None => return Support::Double,
                };
                Support::Swing(self.new_swing(leg, false, now, q))
            }
            Support::Shift {
                stance,
                since_s,
                walk,
            } => {
                let a = if walk {
                    self.walk_shift_target(stance)
                } else {
                    self.lift_com_target(stance)
                };
                let (c, v) = (est.com_m, est.com_vel_m_s);
                let d = (c[0] - a[0]).hypot(c[1] - a[1]);
                if (d < SHIFT_DONE_M && v[0].hypot(v[1]) < SHIFT_DONE_M_S)
                    || now - since_s > SHIFT_TIMEOUT_S
                {
                    if walk {
                        self.walk.active = true;
                        Support::Swing(self.walk_swing(other(stance), now, q))
                    } else {
                        Support::Swing(self.new_swing(other(stance), true, now, q))
                    }
                } else {
                    self.support
                }
            }
            Support::WalkDouble {
                stance,
                started_s,
                duration_s,
                ..
            } => {
                if now - started_s >= duration_s {
                    Support::Swing(self.walk_swing(other(stance), now, q))
                } else {
                    self.support
                }
            }
            Support::Swing(s) => {
                let i = s.leg as usize;
                let height = kin.sole[i].z - kin.sole[1 - i].z;
                if s.phase(now) < TOUCHDOWN_AFTER || height > TOUCHDOWN_HEIGHT_M {
                    return self.support;
                }
                let c = est.com_m;
                self.feet_w[i] = [c[0] + kin.ankle[i].x, c[1] + kin.ankle[i].y];
                self.feet_yaw_w[i] = kin.yaw[i];
                // (Walking steps only: after a capture step the sweep of docs/results.md lost a
                // bisection step sideways with it, 41.85 → 40.87 N·s at 90°, and gained one
                // forward; left as it was.)
                self.anchor = s.walk.then_some((other(s.leg), now));
                self.last_touchdown_s = now;
                if s.lift {
                    self.lift_done = true;
                } else {
                    self.steps_taken += 1;
                }
                if s.walk {
                    return self.walk_touchdown(s.leg, now, est);
                }
                Support::Double
            }
        }
    }

    /// A swing of `leg` starting now from where it stands: a capture step, or the scripted
    /// lift (`lift`, which requires `foot_lift`). allocates: no.
    fn new_swing(&self, leg: Leg, lift: bool, now: f64, q: &[f64]) -> Swing {
        let p = &self.model.params;
        let (duration_s, height_m) = match p.foot_lift.filter(|_| lift) {
            Some(l) => (l.hold_s, l.height_m),
            None => (p.stepping.swing_time_s, p.stepping.step_height_m),
        };
        Swing {
            leg,
            lift,
            started_s: now,
            duration_s,
            height_m,
            bob_m: 0.0,
            from_m: self.feet_w[leg as usize],
            to_m: self.feet_w[leg as usize],
            last_q: self.model.estimator.leg_angles(q, leg),
            walk: false,
            offset_m: [0.0; 2],
            from_yaw_rad: self.feet_yaw_w[leg as usize],
            // A capture step lands square to the heading; a lift comes back as it was.
            to_yaw_rad: if lift {
                self.feet_yaw_w[leg as usize]
            } else {
                self.heading_ref_rad
            },
        }
    }

    /// Where a foot lift holds the CoM: over the stance ankle, `com_inset_m` towards the other
    /// foot. allocates: no.
    pub(super) fn lift_com_target(&self, stance: Leg) -> [f64; 2] {
        let a = self.feet_w[stance as usize];
        let o = self.feet_w[other(stance) as usize];
        let inset = self
            .model
            .params
            .foot_lift
            .map(|l| l.com_inset_m)
            .unwrap_or(0.0);
        let (dx, dy) = (o[0] - a[0], o[1] - a[1]);
        let len = dx.hypot(dy).max(1e-9);
        [a[0] + dx / len * inset, a[1] + dy / len * inset]
    }
}

#[cfg(test)]
mod tests {
    use super::super::estimate::{com_world, kinematics};
    use super::super::tests::reference_controller;
    use super::*;
    use crate::balance::BalanceParams;

    /// The controller after one standing tick, and the estimate of that state with the CoM
    /// velocity replaced by `v` (the capture point moves with it).
    fn at_rest_moving(v: [f64; 2]) -> (BalanceController, Estimate, Kinematics, Vec<f64>) {
        let (_, mut ctrl, plant) = reference_controller(&BalanceParams::default());
        let (q, qd) = plant.joint_state();
        let mut out = vec![ipc_types::JointCommand::default(); q.len()];
        ctrl.tick(&q, &qd, &vec![0.0; q.len()], 1e-3, &mut out)
            .unwrap();
        let kin = kinematics(&ctrl.model, &q, [true, true]);
        let com = com_world(&ctrl.feet_w, &kin, [true, true]);
        let w = ctrl.model.omega_per_s;
        let est = Estimate {
            com_m: com,
            com_vel_m_s: v,
            com_acc_m_s2: [0.0; 2],
            zmp_m: com,
            force_n: [0.0; 2],
            force_shift_m: [0.0; 2],
            capture_point_m: [com[0] + v[0] / w, com[1] + v[1] / w],
            left_share: 0.5,
        };
        (ctrl, est, kin, q)
    }

    #[test]
    fn standing_still_stays_in_double_support() {
        let (mut ctrl, est, kin, q) = at_rest_moving([0.0, 0.0]);
        assert_eq!(ctrl.advance_support(&est, &kin, &q), Support::Double);
    }

    #[test]
    fn a_capture_point_near_the_toe_starts_a_capture_step() {
        // ξ = c + v/ω beyond the toe (0.14 m ahead) less the 3 cm trigger margin.
        let w = (9.81f64 / 0.8).sqrt();
        let (mut ctrl, est, kin, q) = at_rest_moving([0.13 * w, 0.0]);
        match ctrl.advance_support(&est, &kin, &q) {
            Support::Swing(s) => {
                assert!(!s.lift);
                assert_eq!(s.started_s, ctrl.time_s);
                assert_eq!(s.from_m, ctrl.feet_w[s.leg as usize]);
            }
            other => panic!("no step: {other:?}"),
        }
        // With stepping off it balances on.
        ctrl.model.params.stepping.enabled = false;
        assert_eq!(ctrl.advance_support(&est, &kin, &q), Support::Double);
    }

    #[test]
    fn a_swing_lands_only_after_half_its_duration_and_counts_a_step() {
        let (mut ctrl, est, kin, q) = at_rest_moving([0.0, 0.0]);
        let swing = ctrl.new_swing(Leg::Left, false, ctrl.time_s, &q);
        ctrl.support = Support::Swing(swing);
        // Both soles at the same height (the measured feet are flat on the ground): landed, but
        // not before half the swing.
        assert!(matches!(
            ctrl.advance_support(&est, &kin, &q),
            Support::Swing(_)
        ));
        ctrl.time_s += swing.duration_s * 0.6;
        assert_eq!(ctrl.advance_support(&est, &kin, &q), Support::Double);
        assert_eq!(ctrl.steps_taken, 1);
        assert_eq!(ctrl.last_touchdown_s, ctrl.time_s);
    }
}
