//! Stage 2 of the tick: the joint targets of the stance legs. In double support each stance leg
//! holds the posture of an upright pelvis over the rest CoM (or, when it cannot reach that, as
//! after a push, over the current CoM); in single support the stance leg holds the current CoM's
//! posture (its torques do not move a LIPM body; the ankle's do). A double-support leg that
//! reaches neither is an error, and the tick then changes nothing. Walking (and in the weight
//! shift that starts a walk), every stance leg holds the current CoM's posture.
//!
//! The pelvis is held at the heading reference `ψ_d`: each stance foot keeps its world heading
//! `φ`, so its hip yaw target is `φ − ψ_d`, and the leg's other joints are solved for the
//! pelvis turned to `ψ_d`. Walking on a curve, `ψ_d` turns at the commanded yaw rate and the
//! stance hips turn the pelvis over the feet.

use super::estimate::Kinematics;
use super::{Model, TickError};
use crate::kinematics::rot_z;
use keel_robot::Leg;
use nalgebra::Vector3;

/// Where the feet stand and the heading the pelvis should have.
pub struct Pose<'a> {
    /// This tick's kinematics.
    pub kin: &'a Kinematics,
    /// Ankles, world, m.
    pub feet_w: &'a [[f64; 2]; 2],
    /// Foot headings, world, rad.
    pub feet_yaw_w: &'a [f64; 2],
    /// The heading reference ψ_d, rad.
    pub heading_rad: f64,
    /// Walking: every stance leg holds the current CoM's posture (the CoM passes through
    /// double support; the rest point between the feet is not where it is going).
    pub walking: bool,
    /// The CoM height above the ground the stance legs hold, m (the nominal height, plus a
    /// walking step's rise).
    pub height_m: f64,
}

/// Joint targets of each stance leg, chain order (zeros for a leg in the air). allocates: no.
pub fn stance_targets(
    m: &Model,
    pose: &Pose,
    com: [f64; 2],
    contact: [bool; 2],
    q: &[f64],
) -> Result<[[f64; 6]; 2], TickError> {
    let Pose {
        kin,
        feet_w,
        feet_yaw_w,
        heading_rad,
        walking,
        height_m,
    } = *pose;
    let rest_com_rel = |rest: [f64; 2], foot: [f64; 2]| {
        Vector3::new(foot[0] - rest[0], foot[1] - rest[1], -height_m)
    };
    // World → the pelvis frame of an upright pelvis at the reference heading (tilt as now).
    let to_pelvis = (rot_z(heading_rad) * kin.tilt).transpose();
    let double_rest = m.double_rest(feet_w);
    let legs = m.estimator.legs();
    let mut targets = [[0.0; 6]; 2];
    for leg in Leg::BOTH {
        let i = leg as usize;
        if !contact[i] {
            continue;
        }
        let at = |centre: [f64; 2]| {
            legs.inverse(
                leg,
                &(to_pelvis * rest_com_rel(centre, feet_w[i])),
                feet_yaw_w[i] - heading_rad,
            )
        };
        targets[i] = if contact == [true, true] && !walking {
            at(double_rest)
                .or_else(|_| at(com))
                .map_err(|_| TickError::RestPostureUnreachable { leg })?
        } else {
            at(com).unwrap_or_else(|_| m.estimator.leg_angles(q, leg))
        };
    }
    Ok(targets)
}

#[cfg(test)]
mod tests {
    use super::super::estimate::{com_world, kinematics};
    use super::super::tests::reference_controller;
    use super::*;
    use crate::balance::BalanceParams;

    /// Standing at heading 0.
    fn standing<'a>(kin: &'a Kinematics, feet: &'a [[f64; 2]; 2], yaw: &'a [f64; 2]) -> Pose<'a> {
        Pose {
            kin,
            feet_w: feet,
            feet_yaw_w: yaw,
            heading_rad: 0.0,
            walking: false,
            height_m: 0.8,
        }
    }

    #[test]
    fn standing_at_rest_the_targets_are_the_measured_posture() {
        let (_, ctrl, plant) = reference_controller(&BalanceParams::default());
        let (q, _) = plant.joint_state();
        let kin = kinematics(&ctrl.model, &q, [true, true]);
        let (feet, yaw) = ctrl.odometry_feet(&kin);
        let com = com_world(&feet, &kin, [true, true]);
        let pose = standing(&kin, &feet, &yaw);
        let t = stance_targets(&ctrl.model, &pose, com, [true, true], &q).unwrap();
        for leg in Leg::BOTH {
            let measured = ctrl.model.estimator.leg_angles(&q, leg);
            for k in 0..6 {
                assert!(
                    (t[leg as usize][k] - measured[k]).abs() < 1e-6,
                    "{leg:?} joint {k}: {} vs {}",
                    t[leg as usize][k],
                    measured[k]
                );
            }
        }
    }

    #[test]
    fn a_double_support_leg_that_reaches_neither_posture_is_an_error() {
        let (_, ctrl, plant) = reference_controller(&BalanceParams::default());
        let (q, _) = plant.joint_state();
        let kin = kinematics(&ctrl.model, &q, [true, true]);
        let (mut feet, yaw) = ctrl.odometry_feet(&kin);
        feet[0][0] += 2.0; // the left foot two metres ahead of where the legs can be
        let com = [0.0, 0.0];
        let pose = standing(&kin, &feet, &yaw);
        let e = stance_targets(&ctrl.model, &pose, com, [true, true], &q).unwrap_err();
        assert_eq!(e, TickError::RestPostureUnreachable { leg: Leg::Left });
    }
}
