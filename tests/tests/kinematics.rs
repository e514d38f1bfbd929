//! The controller sees the CoM through the encoders: the plant reports stance joints as the
//! inverse kinematics of the CoM relative to the foot, and the controller's forward kinematics
//! must recover that CoM. The two sides are independent implementations of one convention;
//! this test pins them against each other.

use keel_controller::kinematics::LegGeometry;
use keel_plant::kinematics::flat_foot_ik;
use keel_robot::{Leg, RobotConfig};
use nalgebra::Vector3;

#[test]
fn controller_fk_recovers_the_com_from_the_plant_ik_over_the_stance_workspace() {
    let r = RobotConfig::reference();
    let g = &r.geometry;
    let fk = LegGeometry::new(g);
    for leg in Leg::BOTH {
        for ix in -6..=6 {
            for iy in -6..=6 {
                for iz in -2..=2 {
                    // The ankle relative to the CoM, around the nominal stance.
                    let ankle = Vector3::new(
                        ix as f64 * 0.02,
                        leg.side() * g.hip_width_m / 2.0 + iy as f64 * 0.015,
                        -(g.com_height_m - g.ankle_height_m) + iz as f64 * 0.02,
                    );
                    let q = flat_foot_ik(g, leg, &ankle).expect("inside reach");
                    let pose = fk.forward(leg, &q.0);
                    assert!(
                        (pose.ankle_m - ankle).norm() < 1e-9,
                        "{leg:?} {ankle:?}: ankle {:?}",
                        pose.ankle_m
                    );
                    assert!(
                        (pose.foot_rotation - nalgebra::Matrix3::identity()).norm() < 1e-9,
                        "foot not flat"
                    );
                    // CoM relative to the sole point, as the controller estimates it.
                    let com = fk.com_relative_to_foot(leg, &q.0);
                    let want = -(ankle + Vector3::new(0.0, 0.0, -g.ankle_height_m));
                    for k in 0..3 {
                        assert!(
                            (com[k] - want[k]).abs() < 1e-9,
                            "{leg:?} {ankle:?}: {com:?} vs {want:?}"
                        );
                    }
                }
            }
        }
    }
}
