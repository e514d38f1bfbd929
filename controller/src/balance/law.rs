//! Stage 4 of the tick: the balance law. It picks the reference (the rest point; the MPC plan
//! sampled now with `kind = "mpc"`; over the stance foot during a weight shift or a lift), turns
//! the estimate into a desired ZMP by the LQR (plus the observer's shift, already in the
//! reference, and the optional sliding-mode term), and shares the weight between the feet so
//! that the CoP can go there: the share puts it at the desired point's projection on the ankle
//! segment and the ankles add the rest, clamped to the soles less the CoP margin. During a
//! capture step the CoP is held as near the capture point as the stance sole allows.

use super::estimate::Estimate;
use super::phase::{LIFT_RAMP, Support, Swing};
use super::statics::load_split;
use super::{BalanceController, ControllerKind, Model, other, turn};
use crate::mpc::MpcPlan;
use crate::vertical::{real_cop, virtual_zmp};
use crate::walk::WalkPlanner;

/// The CoP the stance feet must produce, and how they share the weight.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CopCommand {
    /// The point balance returns the CoM to (world), m.
    pub rest_m: [f64; 2],
    /// Desired total CoP after clamping, as the nominal LIPM sees it (the virtual ZMP of
    /// `crate::vertical`; the real CoP with `vertical_model = "constant"`), world, m.
    pub p_des_m: [f64; 2],
    /// The CoP the ankles are asked for, after clamping, world, m.
    pub cop_m: [f64; 2],
    /// Offset of each stance foot's CoP from its ankle's projection, world axes, m (the same
    /// for both feet in double support).
    pub delta_m: [f64; 2],
    /// Normal load of each foot, N.
    pub loads_n: [f64; 2],
    /// The desired ZMP was clamped to what the soles reach.
    pub saturated: bool,
    /// This tick tracked an MPC plan.
    pub used_plan: bool,
    /// This tick wanted an MPC plan but had none usable.
    pub plan_fallback: bool,
}

impl Model {
    /// LQR (plus observer shift, already in `p_ref`, and the optional sliding-mode term) about a
    /// reference. allocates: no.
    pub(super) fn balance_zmp(
        &self,
        c: [f64; 2],
        v: [f64; 2],
        c_ref: [f64; 2],
        v_ref: [f64; 2],
        p_ref: [f64; 2],
    ) -> [f64; 2] {
        let (kc, kv) = (self.lqr.k[(0, 0)], self.lqr.k[(0, 1)]);
        let e = [c[0] - c_ref[0], c[1] - c_ref[1]];
        let ed = [v[0] - v_ref[0], v[1] - v_ref[1]];
        let smc = if self.params.robust.enabled {
            self.robust.correction(e, ed)
        } else {
            [0.0; 2]
        };
        [0, 1].map(|i| p_ref[i] - kc * e[i] - kv * ed[i] + smc[i])
    }

    /// How two feet share the normal load `total_n` (N) for a desired CoP `p`: the point on
    /// the ankle segment the share puts the CoP at, and each foot's load, N. allocates: no.
    fn share_weight(
        &self,
        p: [f64; 2],
        feet_w: &[[f64; 2]; 2],
        total_n: f64,
    ) -> ([f64; 2], [f64; 2]) {
        let t = load_split(p, feet_w[0], feet_w[1]);
        let split = [0, 1].map(|i| t * feet_w[0][i] + (1.0 - t) * feet_w[1][i]);
        (split, [t * total_n, (1.0 - t) * total_n])
    }
}

impl BalanceController {
    /// The desired ZMP that tracks a planned CoM `[position, velocity, acceleration]`: the
    /// plan's ZMP under the force estimated now, plus the LQR on the error. allocates: no.
    fn track(&self, planned: [[f64; 2]; 3], est: &Estimate) -> [f64; 2] {
        let m = &self.model;
        let w2 = m.omega_per_s * m.omega_per_s;
        let fs = est.force_shift_m;
        let [c, v, a] = planned;
        let p_ref = [0, 1].map(|i| c[i] - a[i] / w2 + fs[i]);
        m.balance_zmp(est.com_m, est.com_vel_m_s, c, v, p_ref)
    }

    /// The CoP command for `support` (this tick's phase). allocates: no.
    pub(super) fn cop_command(
        &self,
        support: Support,
        est: &Estimate,
        plan: Option<&MpcPlan>,
    ) -> CopCommand {
        let m = &self.model;
        let (c, v, fs) = (est.com_m, est.com_vel_m_s, est.force_shift_m);
        let feet_w = &self.feet_w;
        let now = self.time_s;
        // The law works in the nominal LIPM; the ankles make the real CoP under the real load
        // (`crate::vertical`): p = c − (c − p̃)/κ.
        let (k, total_n) = (self.omega_ratio(), self.support_n());
        let real = |p| real_cop(c, p, k);
        let mut used_plan = false;
        let mut plan_fallback = false;
        // A walking planner's CoM (preview or the walking MPC), tracked by the LQR.
        let walking_phase = matches!(
            support,
            Support::WalkDouble { .. } | Support::Swing(Swing { walk: true, .. })
        );
        let planned = if walking_phase {
            let (planned, fallback) = self.planned_com(plan);
            plan_fallback = fallback;
            used_plan = planned.is_some() && m.params.walking.planner == WalkPlanner::Mpc;
            planned.map(|r| self.track(r, est))
        } else {
            None
        };
        // The soles' reach holds in the feet's own frame: the stance foot's, or both feet's
        // mean heading in double support.
        let yaw = &self.feet_yaw_w;
        let reach_yaw = match support {
            Support::Swing(s) => yaw[other(s.leg) as usize],
            _ => (yaw[0] + yaw[1]) / 2.0,
        };
        let (rest, p_target, split, reach, loads) = match support {
            Support::WalkDouble {
                stance,
                from_m,
                started_s,
                duration_s,
            } => {
                // The CoP glides from where the single support left it to the landed ankle.
                let to = feet_w[stance as usize];
                let s = ((now - started_s) / duration_s).clamp(0.0, 1.0);
                let p = real(
                    planned.unwrap_or_else(|| [0, 1].map(|i| from_m[i] + (to[i] - from_m[i]) * s)),
                );
                let (split, loads) = m.share_weight(p, feet_w, total_n);
                (to, p, split, m.reach, loads)
            }
            Support::Double | Support::Shift { .. } => {
                let rest = match support {
                    Support::Shift {
                        stance, walk: true, ..
                    } => self.walk_shift_target(stance),
                    Support::Shift { stance, .. } => self.lift_com_target(stance),
                    _ => m.double_rest(feet_w),
                };
                let mut c_ref = rest;
                let mut v_ref = [0.0; 2];
                let mut p_ref = [rest[0] + fs[0], rest[1] + fs[1]];
                if m.params.kind == ControllerKind::Mpc && matches!(support, Support::Double) {
                    let sample = plan
                        .filter(|p| {
                            p.valid && !p.walking && now - p.time_s <= m.params.mpc.max_plan_age_s
                        })
                        .and_then(|p| p.sample(now));
                    match sample {
                        Some(pt) => {
                            c_ref = pt.com_m;
                            v_ref = pt.com_vel_m_s;
                            // The ZMP that gives the plan's acceleration under the force
                            // estimated now (the plan's own ZMP assumes the force it predicted,
                            // which decays over its horizon: holding that would leave an offset
                            // under a sustained push).
                            let w2 = m.omega_per_s * m.omega_per_s;
                            p_ref = [0, 1].map(|i| pt.com_m[i] - pt.com_acc_m_s2[i] / w2 + fs[i]);
                            used_plan = true;
                        }
                        None => plan_fallback = true,
                    }
                }
                let p = real(m.balance_zmp(c, v, c_ref, v_ref, p_ref));
                let (split, loads) = m.share_weight(p, feet_w, total_n);
                (rest, p, split, m.reach, loads)
            }
            Support::Swing(s) => {
                let st = other(s.leg) as usize;
                let a = feet_w[st];
                let p = if let Some(p) = planned {
                    p
                } else if s.walk {
                    // Walking: the CoP at the stance ankle, plus the capture point's error
                    // from its planned course ξ_ref = a + o·e^{ω(t − t₀)} fed back.
                    let e = (m.omega_per_s * (now - s.started_s).max(0.0)).exp();
                    let k = 1.0 + m.params.walking.dcm_gain_per_s / m.omega_per_s;
                    let xi = est.capture_point_m;
                    [0, 1].map(|i| a[i] + k * (xi[i] - (a[i] + s.offset_m[i] * e)))
                } else if s.lift {
                    // Over the stance foot; in the lowering ramp, already towards the middle
                    // (the CoP at the stance sole's inner edge gives the return a head start).
                    let target = if s.phase(now) > 1.0 - LIFT_RAMP {
                        m.double_rest(feet_w)
                    } else {
                        self.lift_com_target(other(s.leg))
                    };
                    m.balance_zmp(
                        c,
                        v,
                        target,
                        [0.0; 2],
                        [target[0] + fs[0], target[1] + fs[1]],
                    )
                } else {
                    // Capture step: hold the CoP as near the capture point as the sole allows.
                    est.capture_point_m
                };
                let mut loads = [0.0; 2];
                loads[st] = total_n;
                (a, real(p), a, m.sole_reach(st), loads)
            }
        };
        let raw = [p_target[0] - split[0], p_target[1] - split[1]];
        let in_foot = turn(raw, -reach_yaw);
        let delta = turn(
            [
                in_foot[0].clamp(reach[0], reach[1]),
                in_foot[1].clamp(reach[2], reach[3]),
            ],
            reach_yaw,
        );
        let cop = [split[0] + delta[0], split[1] + delta[1]];
        CopCommand {
            rest_m: rest,
            p_des_m: virtual_zmp(c, cop, k),
            cop_m: cop,
            delta_m: delta,
            loads_n: loads,
            saturated: (delta[0] - raw[0]).abs() > 1e-12 || (delta[1] - raw[1]).abs() > 1e-12,
            used_plan,
            plan_fallback,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::reference_controller;
    use super::*;
    use crate::balance::BalanceParams;
    use crate::vertical::{Vertical, VerticalModel};

    fn standing() -> (BalanceController, Estimate) {
        let (_, mut ctrl, plant) = reference_controller(&BalanceParams::default());
        let (q, qd) = plant.joint_state();
        let mut out = vec![ipc_types::JointCommand::default(); q.len()];
        ctrl.tick(&q, &qd, &vec![0.0; q.len()], 1e-3, &mut out)
            .unwrap();
        let rest = ctrl.model.double_rest(&ctrl.feet_w);
        let est = Estimate {
            com_m: rest,
            com_vel_m_s: [0.0; 2],
            com_acc_m_s2: [0.0; 2],
            zmp_m: rest,
            force_n: [0.0; 2],
            force_shift_m: [0.0; 2],
            capture_point_m: rest,
            left_share: 0.5,
        };
        (ctrl, est)
    }

    #[test]
    fn at_rest_the_cop_is_the_rest_point_and_the_feet_share_the_weight() {
        let (ctrl, est) = standing();
        let c = ctrl.cop_command(Support::Double, &est, None);
        assert!((c.p_des_m[0] - est.com_m[0]).abs() < 1e-12);
        assert!((c.p_des_m[1] - est.com_m[1]).abs() < 1e-12);
        let w = ctrl.model.weight_n;
        assert!((c.loads_n[0] + c.loads_n[1] - w).abs() < 1e-9);
        assert!(!c.saturated && !c.used_plan && !c.plan_fallback);
    }

    #[test]
    fn a_com_ahead_of_rest_moves_the_cop_further_ahead_by_the_lqr_gain() {
        let (ctrl, mut est) = standing();
        est.com_m[0] += 0.01;
        let c = ctrl.cop_command(Support::Double, &est, None);
        let k = ctrl.gain()[0];
        assert!(
            k < 0.0,
            "K·e is subtracted: a negative gain moves the CoP past the CoM"
        );
        assert!(
            (c.p_des_m[0] - (c.rest_m[0] - k * 0.01)).abs() < 1e-12,
            "{c:?}"
        );
    }

    #[test]
    fn walking_the_cop_and_the_loads_follow_the_measured_vertical_motion_standing_they_do_not() {
        let (mut ctrl, mut est) = standing();
        est.com_m[0] += 0.01;
        let nominal = ctrl.cop_command(Support::Double, &est, None);
        // The CoM 2 cm high and accelerating up at 2 m/s²: κ = (g + 2)·h₀/(g·z).
        ctrl.vertical = Vertical {
            z_m: 0.82,
            zd_m_s: 0.0,
            zdd_m_s2: 2.0,
        };
        let standing = ctrl.cop_command(Support::Double, &est, None);
        assert_eq!(
            standing, nominal,
            "standing is the constant-height controller"
        );
        ctrl.walk.active = true;
        let walking = ctrl.cop_command(Support::Double, &est, None);
        let g = 9.81;
        let k = (g + 2.0) * 0.8 / (g * 0.82);
        let c = est.com_m[0];
        // The law's (virtual) CoP is the same; the real one is nearer the CoM by 1/κ.
        assert!(
            (walking.p_des_m[0] - nominal.p_des_m[0]).abs() < 1e-12,
            "{walking:?}"
        );
        assert!((walking.cop_m[0] - (c - (c - nominal.p_des_m[0]) / k)).abs() < 1e-12);
        let total = walking.loads_n[0] + walking.loads_n[1];
        assert!(
            (total - ctrl.model.mass_kg * (g + 2.0)).abs() < 1e-9,
            "{total} N"
        );
        ctrl.model.params.vertical_model = VerticalModel::Constant;
        assert_eq!(ctrl.cop_command(Support::Double, &est, None), nominal);
    }

    #[test]
    fn a_desired_cop_beyond_the_soles_is_clamped_and_flagged() {
        let (ctrl, mut est) = standing();
        est.com_vel_m_s[0] = 5.0;
        let c = ctrl.cop_command(Support::Double, &est, None);
        assert!(c.saturated);
        assert_eq!(
            c.delta_m[0], ctrl.model.reach[1],
            "at the toe less the margin"
        );
    }

    #[test]
    fn the_mpc_controller_without_a_plan_falls_back_to_the_rest_point_and_says_so() {
        let (mut ctrl, est) = standing();
        ctrl.model.params.kind = ControllerKind::Mpc;
        let c = ctrl.cop_command(Support::Double, &est, None);
        assert!(c.plan_fallback && !c.used_plan);
        assert!((c.p_des_m[0] - est.com_m[0]).abs() < 1e-12);
    }
}
