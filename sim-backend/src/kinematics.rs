//! Leg kinematics in the pelvis frame (origin at the CoM, upright, x forward, y left, z up): forward
//! kinematics from the six joint angles of one leg to knee, ankle, sole point and foot rotation,
//! and the flat-foot inverse kinematics the plant uses to make stance-leg encoders show where the
//! CoM is relative to each stance foot.
//!
//! The chain, shared with the controller: `R_hip = Rz(yaw)·Rx(roll)·Ry(pitch)`; knee =
//! hip + `R_hip·(0,0,−thigh)`; ankle = knee + `R_hip·Ry(knee)·(0,0,−shank)`; `R_foot =
//! R_hip·Ry(knee)·Ry(ankle_pitch)·Rx(ankle_roll)`; sole = ankle + `R_foot·(0,0,−ankle_height)`.
//! Knee flexion is positive and puts the knee ahead of the hip–ankle line.

use keel_robot::{Geometry, JointKind, Leg};
use nalgebra::{Matrix3, Vector3};

/// Joint angles of one leg, rad, indexed in [`JointKind::CHAIN`] order (`q[kind as usize]`).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LegAngles(pub [f64; 6]);

impl LegAngles {
    /// The angle of one joint, rad.
    pub fn get(&self, kind: JointKind) -> f64 {
        self.0[kind as usize]
    }
    /// Sets the angle of one joint, rad.
    pub fn set(&mut self, kind: JointKind, q_rad: f64) {
        self.0[kind as usize] = q_rad;
    }
}

/// Where the parts of one leg are, pelvis frame (relative to the CoM), m.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LegPose {
    /// Hip joint, m.
    pub hip_m: Vector3<f64>,
    /// Knee joint, m.
    pub knee_m: Vector3<f64>,
    /// Ankle joint, m.
    pub ankle_m: Vector3<f64>,
    /// Sole point under the ankle along the foot's −z, m.
    pub sole_m: Vector3<f64>,
    /// Foot orientation relative to the pelvis (identity: flat, pointing forward).
    pub foot_rotation: Matrix3<f64>,
}

/// Why no flat-foot posture reaches an ankle position.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum IkError {
    /// The ankle is farther from the hip than the stretched leg.
    #[error("ankle {distance_m:.4} m from the hip, beyond the leg's reach of {reach_m:.4} m")]
    OutOfReach {
        /// Hip-to-ankle distance in the leg's sagittal plane, m.
        distance_m: f64,
        /// Thigh + shank, m.
        reach_m: f64,
    },
    /// The ankle is closer to the hip than the fully folded leg allows.
    #[error("ankle {distance_m:.4} m from the hip, closer than the folded leg's {min_m:.4} m")]
    TooClose {
        /// Hip-to-ankle distance in the leg's sagittal plane, m.
        distance_m: f64,
        /// |thigh − shank|, m.
        min_m: f64,
    },
    /// The ankle is not below the hip, so no roll angle hangs the leg towards it.
    #[error("ankle is not below the hip (Δz = {dz_m:.4} m)")]
    NotBelowHip {
        /// Ankle height minus hip height, m.
        dz_m: f64,
    },
    /// The target is NaN or infinite.
    #[error("ankle target is not finite")]
    NonFinite,
}

/// Rotation about x by `a` rad.
pub fn rot_x(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c)
}

/// Rotation about y by `a` rad.
pub fn rot_y(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c)
}

/// Rotation about z by `a` rad.
pub fn rot_z(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
}

/// Hip joint position relative to the CoM, m.
pub fn hip_position(geometry: &Geometry, leg: Leg) -> Vector3<f64> {
    Vector3::from(geometry.hip_offset(leg))
}

/// Forward kinematics of one leg, pelvis frame. allocates: no, blocks: no.
pub fn forward(geometry: &Geometry, leg: Leg, q: &LegAngles) -> LegPose {
    use JointKind::*;
    let hip = hip_position(geometry, leg);
    let r_hip = rot_z(q.get(HipYaw)) * rot_x(q.get(HipRoll)) * rot_y(q.get(HipPitch));
    let knee = hip + r_hip * Vector3::new(0.0, 0.0, -geometry.thigh_length_m);
    let r_shank = r_hip * rot_y(q.get(Knee));
    let ankle = knee + r_shank * Vector3::new(0.0, 0.0, -geometry.shank_length_m);
    let r_foot = r_shank * rot_y(q.get(AnklePitch)) * rot_x(q.get(AnkleRoll));
    let sole = ankle + r_foot * Vector3::new(0.0, 0.0, -geometry.ankle_height_m);
    LegPose {
        hip_m: hip,
        knee_m: knee,
        ankle_m: ankle,
        sole_m: sole,
        foot_rotation: r_foot,
    }
}

/// Flat-foot inverse kinematics with hip yaw 0: the angles that put the ankle of `leg` at
/// `ankle_m` (pelvis frame, m) with the foot flat. allocates: no, blocks: no.
pub fn flat_foot_ik(
    geometry: &Geometry,
    leg: Leg,
    ankle_m: &Vector3<f64>,
) -> Result<LegAngles, IkError> {
    let d = ankle_m - hip_position(geometry, leg);
    if !d.iter().all(|v| v.is_finite()) {
        return Err(IkError::NonFinite);
    }
    if d.z >= 0.0 {
        return Err(IkError::NotBelowHip { dz_m: d.z });
    }
    let (l1, l2) = (geometry.thigh_length_m, geometry.shank_length_m);
    let roll = d.y.atan2(-d.z);
    let (sr, cr) = roll.sin_cos();
    // Components of d in the frame rolled by `roll`: the leg's sagittal plane.
    let x = d.x;
    let z = -sr * d.y + cr * d.z;
    let (u, v) = (-x, -z);
    let dist2 = u * u + v * v;
    let cos_k = (dist2 - l1 * l1 - l2 * l2) / (2.0 * l1 * l2);
    if cos_k > 1.0 {
        return Err(IkError::OutOfReach {
            distance_m: dist2.sqrt(),
            reach_m: l1 + l2,
        });
    }
    if cos_k < -1.0 {
        return Err(IkError::TooClose {
            distance_m: dist2.sqrt(),
            min_m: (l1 - l2).abs(),
        });
    }
    let knee = cos_k.acos();
    let pitch = u.atan2(v) - (l2 * knee.sin()).atan2(l1 + l2 * knee.cos());
    Ok(LegAngles([0.0, roll, pitch, knee, -(pitch + knee), -roll]))
}

/// Flat-foot inverse kinematics for a foot turned by `foot_yaw_rad` about z relative to the
/// pelvis: the hip yaw joint takes the turn, the rest of the chain is [`flat_foot_ik`] in the
/// turned frame. allocates: no, blocks: no.
pub fn flat_foot_ik_yawed(
    geometry: &Geometry,
    leg: Leg,
    ankle_m: &Vector3<f64>,
    foot_yaw_rad: f64,
) -> Result<LegAngles, IkError> {
    if !foot_yaw_rad.is_finite() {
        return Err(IkError::NonFinite);
    }
    let hip = hip_position(geometry, leg);
    let turned = hip + rot_z(-foot_yaw_rad) * (ankle_m - hip);
    let mut q = flat_foot_ik(geometry, leg, &turned)?;
    q.set(JointKind::HipYaw, foot_yaw_rad);
    Ok(q)
}

/// Yaw of a rotation about the world z axis (the heading of its x axis), rad.
pub fn yaw_of(r: &Matrix3<f64>) -> f64 {
    r[(1, 0)].atan2(r[(0, 0)])
}

#[cfg(test)]
mod tests {
    use super::*;
    use keel_robot::RobotConfig;

    fn geometry() -> Geometry {
        RobotConfig::reference().geometry
    }

    /// Ankle position relative to the CoM when the CoM stands `com` (x, y, height) over the
    /// ground point below the nominal ankle of `leg`.
    fn ankle_below(g: &Geometry, leg: Leg, com: [f64; 3]) -> Vector3<f64> {
        Vector3::new(
            -com[0],
            leg.side() * g.hip_width_m / 2.0 - com[1],
            g.ankle_height_m - com[2],
        )
    }

    #[test]
    fn yawed_ik_puts_the_ankle_there_with_the_foot_flat_and_turned() {
        let g = geometry();
        for leg in Leg::BOTH {
            for yaw in [-0.4, -0.1, 0.0, 0.25, 0.5] {
                let target = ankle_below(&g, leg, [0.05, -0.02, 0.78]);
                let q = flat_foot_ik_yawed(&g, leg, &target, yaw).unwrap();
                let pose = forward(&g, leg, &q);
                assert!((pose.ankle_m - target).norm() < 1e-12, "{leg:?} {yaw}");
                assert!(
                    (pose.foot_rotation - rot_z(yaw)).norm() < 1e-12,
                    "{leg:?} {yaw}: the foot is flat and turned by the yaw"
                );
                assert!((yaw_of(&pose.foot_rotation) - yaw).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn fk_of_ik_returns_the_ankle_with_the_foot_flat_over_a_grid_inside_reach() {
        let g = geometry();
        let mut checked = 0;
        for leg in Leg::BOTH {
            for ix in -6..=6 {
                for iy in -6..=6 {
                    for h in [0.72, 0.76, 0.8, 0.84] {
                        let com = [ix as f64 * 0.03, iy as f64 * 0.03, h];
                        let target = ankle_below(&g, leg, com);
                        let Ok(q) = flat_foot_ik(&g, leg, &target) else {
                            let reach = (target - hip_position(&g, leg)).norm();
                            assert!(
                                reach > g.thigh_length_m + g.shank_length_m - 1e-9,
                                "{com:?}: IK failed inside reach"
                            );
                            continue;
                        };
                        let pose = forward(&g, leg, &q);
                        assert!(
                            (pose.ankle_m - target).norm() < 1e-12,
                            "{leg:?} {com:?}: {:?} vs {target:?}",
                            pose.ankle_m
                        );
                        assert!(
                            (pose.foot_rotation - Matrix3::identity()).norm() < 1e-12,
                            "{leg:?} {com:?}: foot not flat"
                        );
                        let sole = target - Vector3::new(0.0, 0.0, g.ankle_height_m);
                        assert!((pose.sole_m - sole).norm() < 1e-12);
                        assert!(q.get(JointKind::Knee) >= 0.0);
                        assert_eq!(q.get(JointKind::HipYaw), 0.0);
                        checked += 1;
                    }
                }
            }
        }
        assert!(
            checked > 1000,
            "only {checked} grid points were inside reach"
        );
    }

    #[test]
    fn ankle_beyond_the_stretched_leg_is_out_of_reach() {
        let g = geometry();
        let hip = hip_position(&g, Leg::Left);
        let reach = g.thigh_length_m + g.shank_length_m;
        let target = hip + Vector3::new(0.3, 0.0, -(reach * reach - 0.09f64).sqrt() - 1e-6);
        match flat_foot_ik(&g, Leg::Left, &target) {
            Err(IkError::OutOfReach {
                distance_m,
                reach_m,
            }) => {
                assert!(distance_m > reach_m);
                assert_eq!(reach_m, reach);
            }
            other => panic!("expected OutOfReach, got {other:?}"),
        }
        let inside = hip + Vector3::new(0.3, 0.0, -(reach * reach - 0.09f64).sqrt() + 1e-6);
        assert!(flat_foot_ik(&g, Leg::Left, &inside).is_ok());
        let above = hip + Vector3::new(0.0, 0.0, 0.1);
        assert!(matches!(
            flat_foot_ik(&g, Leg::Left, &above),
            Err(IkError::NotBelowHip { .. })
        ));
        let nan = Vector3::new(f64::NAN, 0.0, -0.5);
        assert_eq!(flat_foot_ik(&g, Leg::Left, &nan), Err(IkError::NonFinite));
    }

    #[test]
    fn nominal_standing_posture_lies_inside_the_reference_joint_limits() {
        let r = RobotConfig::reference();
        let g = &r.geometry;
        for leg in Leg::BOTH {
            let q = flat_foot_ik(g, leg, &ankle_below(g, leg, [0.0, 0.0, g.com_height_m])).unwrap();
            for kind in JointKind::CHAIN {
                let j = &r.joints[r.joint_index(leg, kind)];
                let v = q.get(kind);
                assert!(
                    v > j.position_min_rad && v < j.position_max_rad,
                    "{}: {v} outside [{}, {}]",
                    j.name,
                    j.position_min_rad,
                    j.position_max_rad
                );
            }
            assert!(
                q.get(JointKind::Knee) > 0.1,
                "the nominal stance bends the knee"
            );
        }
    }

    #[test]
    fn positive_knee_flexion_puts_the_knee_ahead_of_the_hip_ankle_line() {
        let g = geometry();
        let q = flat_foot_ik(
            &g,
            Leg::Right,
            &ankle_below(&g, Leg::Right, [0.02, 0.0, 0.8]),
        )
        .unwrap();
        let p = forward(&g, Leg::Right, &q);
        let t = (p.knee_m.z - p.hip_m.z) / (p.ankle_m.z - p.hip_m.z);
        let line_x = p.hip_m.x + t * (p.ankle_m.x - p.hip_m.x);
        assert!(
            p.knee_m.x > line_x + 0.05,
            "knee {:?} not ahead of the line at x = {line_x}",
            p.knee_m
        );
    }

    #[test]
    fn single_joint_rotations_follow_the_right_handed_convention() {
        let g = geometry();
        let (l1, l2, ha) = (g.thigh_length_m, g.shank_length_m, g.ankle_height_m);
        let hip = hip_position(&g, Leg::Left);
        let zero = forward(&g, Leg::Left, &LegAngles::default());
        assert!((zero.sole_m - (hip - Vector3::new(0.0, 0.0, l1 + l2 + ha))).norm() < 1e-15);

        // Hip pitch +a swings the leg backwards: Ry(a)·(0,0,−L) = (−L sin a, 0, −L cos a).
        let a: f64 = 0.3;
        let mut q = LegAngles::default();
        q.set(JointKind::HipPitch, a);
        let p = forward(&g, Leg::Left, &q);
        assert!(
            (p.knee_m - (hip + Vector3::new(-l1 * a.sin(), 0.0, -l1 * a.cos()))).norm() < 1e-15
        );

        // Hip roll +a swings the leg to +y: Rx(a)·(0,0,−L) = (0, L sin a, −L cos a).
        let mut q = LegAngles::default();
        q.set(JointKind::HipRoll, a);
        let p = forward(&g, Leg::Left, &q);
        assert!(
            (p.ankle_m - (hip + Vector3::new(0.0, (l1 + l2) * a.sin(), -(l1 + l2) * a.cos())))
                .norm()
                < 1e-15
        );

        // Hip yaw +90° turns the bent leg: the shank's backward (−x) swing turns to −y.
        let mut q = LegAngles::default();
        q.set(JointKind::HipYaw, std::f64::consts::FRAC_PI_2);
        q.set(JointKind::Knee, a);
        let p = forward(&g, Leg::Left, &q);
        // Ry(a)·(0,0,−L2) = (−L2 sin a, 0, −L2 cos a), turned by +90° about z: (0, −L2 sin a, ·).
        assert!((p.ankle_m.y - (hip.y - l2 * a.sin())).abs() < 1e-12);
        assert!(p.ankle_m.x.abs() < 1e-12);

        // Ankle roll +a swings the sole point to +y: Rx(a)·(0,0,−h) = (0, h sin a, −h cos a).
        let mut q = LegAngles::default();
        q.set(JointKind::AnkleRoll, a);
        let p = forward(&g, Leg::Left, &q);
        assert!((p.sole_m.y - (p.ankle_m.y + ha * a.sin())).abs() < 1e-15);
    }
}
