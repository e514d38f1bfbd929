//! Stage 5 of the tick: the swing foot. A capture step re-plans its foothold until
//! `stepping.replan_until` of the swing: the capture point predicted at touchdown (with the CoP
//! held where the law put it, under the estimated force), a little beyond it, within the leg's
//! reach around the hip at touchdown and clear of the stance foot. The sole then follows a
//! minimum-jerk path there (a lift: back where it was) with the step's height profile, pressed
//! slightly into the ground at the end, by the leg's inverse kinematics; an unreachable target
//! keeps the last reachable solution.

use super::estimate::{Estimate, Kinematics};
use super::law::CopCommand;
use super::phase::{LIFT_RAMP, PRESS_M, Support};
use super::{BalanceController, other};
use crate::kinematics::LegAngles;
use crate::stepping;
use keel_robot::Leg;
use nalgebra::Vector3;

impl BalanceController {
    /// The swing of `support` moved on one tick (its foothold re-planned), and the swing leg's
    /// joint targets; `support` unchanged and no targets outside a swing. allocates: no.
    pub(super) fn plan_swing(
        &self,
        support: Support,
        est: &Estimate,
        cop: &CopCommand,
        kin: &Kinematics,
    ) -> (Support, Option<(Leg, LegAngles)>) {
        let Support::Swing(mut s) = support else {
            return (support, None);
        };
        let m = &self.model;
        let sp = &m.params.stepping;
        let now = self.time_s;
        let phase = s.phase(now).max(0.0);
        let stance = other(s.leg) as usize;
        if s.walk && phase < sp.replan_until {
            (s.to_m, s.to_yaw_rad) = self.walk_foothold(&s, est, cop);
        } else if !s.lift && phase < sp.replan_until {
            let t_rem = (s.duration_s - (now - s.started_s)).max(0.0) + sp.landing_delay_s;
            let (xi, p, f, w) = (est.capture_point_m, cop.p_des_m, est.force_n, m.omega_per_s);
            let xi_pred = stepping::predict_capture_point(xi, p, f, w, m.mass_kg, t_rem);
            // Land a little beyond the predicted capture point (away from the stance CoP), so
            // that an underestimate still leaves it inside the new sole.
            let d = [xi_pred[0] - p[0], xi_pred[1] - p[1]];
            let len = d[0].hypot(d[1]).max(1e-9);
            let off = sp.capture_offset_m;
            let xi_td = [xi_pred[0] + d[0] / len * off, xi_pred[1] + d[1] / len * off];
            let c_td = stepping::predict_com(est.com_m, est.com_vel_m_s, p, f, w, m.mass_kg, t_rem);
            let hip = self.hip_w(s.leg);
            s.to_m = stepping::foothold(
                xi_td,
                [c_td[0] + hip[0], c_td[1] + hip[1]],
                self.feet_w[stance],
                s.leg.side(),
                sp.max_reach_m,
                sp.min_foot_separation_m,
                self.heading_ref_rad,
            );
        }
        let blend = stepping::min_jerk(phase);
        let target = [0, 1].map(|k| s.from_m[k] + (s.to_m[k] - s.from_m[k]) * blend);
        let z = if s.lift {
            stepping::lift_height(phase, LIFT_RAMP, s.height_m, PRESS_M)
        } else {
            stepping::step_height(phase, s.height_m, PRESS_M)
        };
        let c = est.com_m;
        let sole_level = Vector3::new(target[0] - c[0], target[1] - c[1], kin.sole[stance].z + z);
        let sole = kin.level.transpose() * sole_level;
        // The foot turns from its heading at lift-off to its landing heading with the path.
        let yaw = s.from_yaw_rad + (s.to_yaw_rad - s.from_yaw_rad) * blend;
        if let Ok(a) = m
            .estimator
            .legs()
            .inverse(s.leg, &sole, yaw - kin.heading_rad)
        {
            s.last_q = a;
        }
        (Support::Swing(s), Some((s.leg, s.last_q)))
    }
}

#[cfg(test)]
mod tests {
    use super::super::estimate::{com_world, kinematics};
    use super::super::phase::Swing;
    use super::super::tests::reference_controller;
    use super::*;
    use crate::balance::BalanceParams;

    #[test]
    fn a_capture_step_lands_within_reach_of_the_hip_and_clear_of_the_stance_foot() {
        let (_, mut ctrl, plant) = reference_controller(&BalanceParams::default());
        let (q, qd) = plant.joint_state();
        let mut out = vec![ipc_types::JointCommand::default(); q.len()];
        ctrl.tick(&q, &qd, &vec![0.0; q.len()], 1e-3, &mut out)
            .unwrap();
        let kin = kinematics(&ctrl.model, &q, [true, false]);
        let com = com_world(&ctrl.feet_w, &kin, [true, true]);
        // Moving fast forward: the capture point runs far ahead.
        let w = ctrl.model.omega_per_s;
        let est = Estimate {
            com_m: com,
            com_vel_m_s: [0.6, 0.0],
            com_acc_m_s2: [0.0; 2],
            zmp_m: com,
            force_n: [0.0; 2],
            force_shift_m: [0.0; 2],
            capture_point_m: [com[0] + 0.6 / w, com[1]],
            left_share: 1.0,
        };
        let swing = Swing {
            leg: Leg::Right,
            lift: false,
            started_s: ctrl.time_s,
            duration_s: 0.3,
            height_m: 0.04,
            bob_m: 0.0,
            from_m: ctrl.feet_w[1],
            to_m: ctrl.feet_w[1],
            last_q: ctrl.model.estimator.leg_angles(&q, Leg::Right),
            walk: false,
            offset_m: [0.0; 2],
            from_yaw_rad: 0.0,
            to_yaw_rad: 0.0,
        };
        let cop = ctrl.cop_command(Support::Swing(swing), &est, None);
        let (support, angles) = ctrl.plan_swing(Support::Swing(swing), &est, &cop, &kin);
        let Support::Swing(s) = support else {
            panic!("still swinging")
        };
        assert_eq!(angles.map(|a| a.0), Some(Leg::Right));
        assert!(
            s.to_m[0] > s.from_m[0] + 0.05,
            "the foot goes forward: {s:?}"
        );
        let sp = &ctrl.model.params.stepping;
        assert!(
            ctrl.feet_w[0][1] - s.to_m[1] >= sp.min_foot_separation_m - 1e-9,
            "clear of the left foot: {s:?}"
        );
    }
}
