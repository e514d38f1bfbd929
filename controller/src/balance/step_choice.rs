//! Which leg takes a capture step. The choice is made one step ahead: for each leg the LIPM
//! predicts the capture point at touchdown with the CoP held on the other sole (as near the
//! capture point as that sole allows), the foothold is planned as the swing will plan it
//! (without its capture offset), and the leg whose option leaves that capture point deeper
//! inside the new double-support polygon (less the CoP margin) steps; an option whose stance leg
//! would run out of reach before touchdown loses. Ties go to the leg on the side the capture
//! point moves to, else to the less loaded one.

use super::estimate::Estimate;
use super::{BalanceController, other};
use crate::stepping;
use crate::support::{ConvexPolygon, FootPlacement};
use keel_robot::Leg;

impl BalanceController {
    /// The leg that steps now. allocates: no.
    pub(super) fn step_leg(&self, est: &Estimate) -> Leg {
        let (l, r) = (
            self.step_score(Leg::Left, est),
            self.step_score(Leg::Right, est),
        );
        if (l - r).abs() < 1e-6 || !(l.is_finite() && r.is_finite()) {
            // Where the capture point goes under the estimated force.
            let xi = est.capture_point_m;
            let xi_f = [xi[0] + est.force_shift_m[0], xi[1] + est.force_shift_m[1]];
            self.swing_leg(xi_f, self.model.double_rest(&self.feet_w), est.left_share)
        } else if l > r {
            Leg::Left
        } else {
            Leg::Right
        }
    }

    /// How far inside the new double-support polygon the capture point would be at touchdown
    /// if `leg` stepped now, m (below −1 when the stance leg would run out of reach first).
    fn step_score(&self, leg: Leg, est: &Estimate) -> f64 {
        let m = &self.model;
        let (c, v, xi, force) = (est.com_m, est.com_vel_m_s, est.capture_point_m, est.force_n);
        let st = other(leg) as usize;
        let a = self.feet_w[st];
        let r = m.sole_reach(st);
        let p = [
            xi[0].clamp(a[0] + r[0], a[0] + r[1]),
            xi[1].clamp(a[1] + r[2], a[1] + r[3]),
        ];
        let sp = &m.params.stepping;
        let t = sp.swing_time_s + sp.landing_delay_s;
        let w = m.omega_per_s;
        let xi_td = stepping::predict_capture_point(xi, p, force, w, m.mass_kg, t);
        let c_td = stepping::predict_com(c, v, p, force, w, m.mass_kg, t);
        let legs = m.estimator.legs();
        let stance_hip = self.hip_w(other(leg));
        let stretch = (c_td[0] + stance_hip[0] - a[0]).hypot(c_td[1] + stance_hip[1] - a[1]);
        let stance_reach = legs.stance_reach_m(m.com_height_m);
        if stretch > stance_reach {
            return -1.0 - (stretch - stance_reach);
        }
        let hip = self.hip_w(leg);
        let to = stepping::foothold(
            xi_td,
            [c_td[0] + hip[0], c_td[1] + hip[1]],
            a,
            leg.side(),
            sp.max_reach_m,
            sp.min_foot_separation_m,
            self.heading_ref_rad,
        );
        let mut feet = self.feet_w;
        feet[leg as usize] = to;
        let mut yaw = self.feet_yaw_w;
        yaw[leg as usize] = self.heading_ref_rad;
        let poly = ConvexPolygon::from_feet(&Leg::BOTH.map(|l| FootPlacement {
            ankle_xy_m: feet[l as usize],
            yaw_rad: yaw[l as usize],
            sole_bounds_m: m.sole_bounds[l as usize],
        }));
        poly.map_or(f64::NEG_INFINITY, |p| {
            p.signed_distance(xi_td) - m.params.cop_margin_m
        })
    }

    /// The leg on the side the capture point `xi` moves to from `rest`, else the less loaded
    /// one; but a foot whose sole already holds the capture point stands and the other steps.
    /// allocates: no.
    fn swing_leg(&self, xi: [f64; 2], rest: [f64; 2], left_share: f64) -> Leg {
        // A foot whose sole already holds the capture point (inside it by the CoP margin) can
        // capture alone once the other foot is off the ground: the other one steps.
        let m = &self.model;
        let margin = m.params.cop_margin_m;
        let inside = Leg::BOTH.map(|leg| {
            let a = self.feet_w[leg as usize];
            let [x0, x1, y0, y1] = m.sole_bounds[leg as usize];
            xi[0] > a[0] + x0 + margin
                && xi[0] < a[0] + x1 - margin
                && xi[1] > a[1] + y0 + margin
                && xi[1] < a[1] + y1 - margin
        });
        match inside {
            [true, false] => return Leg::Right,
            [false, true] => return Leg::Left,
            _ => {}
        }
        let [l, r] = self.feet_w;
        let d = [l[0] - r[0], l[1] - r[1]];
        let side = (xi[0] - rest[0]) * d[0] + (xi[1] - rest[1]) * d[1];
        let len = d[0].hypot(d[1]).max(1e-9);
        if side / len > 0.01 {
            Leg::Left
        } else if side / len < -0.01 {
            Leg::Right
        } else if left_share <= 0.5 {
            Leg::Left
        } else {
            Leg::Right
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::reference_controller;
    use super::*;
    use crate::balance::BalanceParams;

    fn moving(v: [f64; 2]) -> (BalanceController, Estimate) {
        let (_, mut ctrl, plant) = reference_controller(&BalanceParams::default());
        let (q, qd) = plant.joint_state();
        let mut out = vec![ipc_types::JointCommand::default(); q.len()];
        ctrl.tick(&q, &qd, &vec![0.0; q.len()], 1e-3, &mut out)
            .unwrap();
        let c = ctrl.model.double_rest(&ctrl.feet_w);
        let w = ctrl.model.omega_per_s;
        let est = Estimate {
            com_m: c,
            com_vel_m_s: v,
            com_acc_m_s2: [0.0; 2],
            zmp_m: c,
            force_n: [0.0; 2],
            force_shift_m: [0.0; 2],
            capture_point_m: [c[0] + v[0] / w, c[1] + v[1] / w],
            left_share: 0.5,
        };
        (ctrl, est)
    }

    #[test]
    fn a_sideways_fall_is_caught_by_the_leg_on_that_side() {
        let (ctrl, est) = moving([0.0, 0.5]);
        assert_eq!(ctrl.step_leg(&est), Leg::Left);
        let (ctrl, est) = moving([0.0, -0.5]);
        assert_eq!(ctrl.step_leg(&est), Leg::Right);
    }

    #[test]
    fn a_stepping_option_whose_stance_leg_runs_out_of_reach_loses() {
        // Fast to the left: stepping with the left leg leaves the body on the right leg, which
        // the hips outrun; standing on the left leg instead keeps it in reach.
        let (ctrl, est) = moving([0.0, 0.9]);
        let (left, right) = (
            ctrl.step_score(Leg::Left, &est),
            ctrl.step_score(Leg::Right, &est),
        );
        assert!(left < -1.0, "{left}");
        assert!(right > left, "{right} vs {left}");
    }
}
