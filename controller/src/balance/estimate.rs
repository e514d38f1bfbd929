//! Stage 1 of the tick: what the joints say. The readings are checked, the legs' forward
//! kinematics are levelled by the sole normals of the feet in contact, the CoM follows from the
//! odometry of those feet, and the CoM velocity, the ZMP the measured ankle torques produced,
//! the disturbance observer's force and the capture point follow from it → [`Estimate`].

use super::statics::{load_split, loaded_cop_offset};
use super::{BalanceController, Model, TickError, VelocitySource};
use crate::estimator::StanceError;
use crate::kinematics::{level_rotation, rot_x, rot_z, yaw_of};
use crate::lipm::capture_point;
use keel_robot::{JointKind, Leg};
use nalgebra::{Matrix3, Vector3};

/// What one tick estimated from the joints: FK levelled by the sole normals and turned by the
/// estimated heading, so every vector has the world's axes (origin at the CoM).
#[derive(Debug, Clone, Copy)]
pub struct Kinematics {
    /// Ankle relative to the CoM, world axes, m.
    pub ankle: [Vector3<f64>; 2],
    /// Knee joint relative to the CoM, world axes, m.
    pub knee: [Vector3<f64>; 2],
    /// Unit knee axis, world axes.
    pub knee_axis: [Vector3<f64>; 2],
    /// Sole point relative to the CoM, world axes, m.
    pub sole: [Vector3<f64>; 2],
    /// Height of the CoM above each sole, along the foot's own normal, m: for a foot flat on
    /// the ground, the CoM's height above it, whatever the other foot does (no levelling).
    pub height_over_sole_m: [f64; 2],
    /// Foot heading in the world, rad.
    pub yaw: [f64; 2],
    /// Pelvis → world axes: the heading's turn after the levelling, `Rz(ψ̂)·tilt`.
    pub level: Matrix3<f64>,
    /// Levelling rotation alone (pelvis → gravity-aligned, pelvis heading).
    pub tilt: Matrix3<f64>,
    /// Estimated pelvis heading ψ̂ in the world, rad (not wrapped).
    pub heading_rad: f64,
}

/// The estimated state of the body, world frame (see the module documentation of
/// [`super`]), SI units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimate {
    /// CoM, m.
    pub com_m: [f64; 2],
    /// CoM velocity, m/s.
    pub com_vel_m_s: [f64; 2],
    /// CoM acceleration the LIPM gives for the estimated ZMP and force, m/s².
    pub com_acc_m_s2: [f64; 2],
    /// ZMP the measured ankle torques produced with the loads last commanded, m.
    pub zmp_m: [f64; 2],
    /// The observer's estimate of the external horizontal force, N (zero with it off).
    pub force_n: [f64; 2],
    /// The ZMP shift that balances that force at rest, `f/(mω²)`, m.
    pub force_shift_m: [f64; 2],
    /// Capture point `ξ = c + ċ/ω`, m.
    pub capture_point_m: [f64; 2],
    /// Share of the weight on the left foot that the ZMP estimate assumed.
    pub left_share: f64,
}

/// Checks the tick's inputs: slices at least as long as the robot's joints, a positive finite
/// period, finite leg readings. allocates: no.
pub fn check_inputs(
    m: &Model,
    q: &[f64],
    qd: &[f64],
    tau: &[f64],
    out_len: usize,
    dt_s: f64,
) -> Result<(), TickError> {
    let n = m.joint_count;
    for (what, len) in [
        ("positions", q.len()),
        ("velocities", qd.len()),
        ("torques", tau.len()),
        ("commands", out_len),
    ] {
        if len < n {
            return Err(TickError::TooFewJoints {
                what,
                given: len,
                expected: n,
            });
        }
    }
    if !(dt_s.is_finite() && dt_s > 0.0) {
        return Err(TickError::BadPeriod { dt_s });
    }
    for leg in &m.legs {
        for &i in &leg.index {
            if !q[i].is_finite() {
                return Err(TickError::Stance(StanceError::NonFinite { joint: i }));
            }
            if !qd[i].is_finite() {
                return Err(TickError::NonFinite {
                    joint: i,
                    what: "velocity",
                });
            }
            if !tau[i].is_finite() {
                return Err(TickError::NonFinite {
                    joint: i,
                    what: "torque",
                });
            }
        }
    }
    Ok(())
}

/// Leg FK levelled by the sole normals of the feet in `contact`, at heading 0 (before any
/// odometry: the world's axes are the pelvis heading of the first tick). allocates: no.
#[cfg(test)]
pub fn kinematics(m: &Model, q: &[f64], contact: [bool; 2]) -> Kinematics {
    world_kinematics(m, q, contact, None)
}

/// Leg FK levelled by the sole normals of the feet in `contact` and turned by the heading
/// those feet give: a foot on the ground keeps its world heading `φ` (`feet_yaw_w`), and FK
/// says how it is turned from the pelvis (`φ_rel`), so `ψ̂ = φ − φ_rel`, averaged over the feet
/// in contact (heading 0 with `feet_yaw_w` `None`). allocates: no.
pub fn world_kinematics(
    m: &Model,
    q: &[f64],
    contact: [bool; 2],
    feet_yaw_w: Option<&[f64; 2]>,
) -> Kinematics {
    let legs = m.estimator.legs();
    let poses = Leg::BOTH.map(|leg| legs.forward(leg, &m.estimator.leg_angles(q, leg)));
    let mut normal = Vector3::zeros();
    for leg in Leg::BOTH {
        if contact[leg as usize] {
            normal += poses[leg as usize].foot_rotation * Vector3::z();
        }
    }
    let tilt = level_rotation(&normal);
    let yaw_rel = poses.map(|p| yaw_of(&(tilt * p.foot_rotation)));
    let heading = match feet_yaw_w {
        Some(phi) => {
            let (mut sum, mut n) = (0.0, 0.0);
            for i in 0..2 {
                if contact[i] {
                    sum += phi[i] - yaw_rel[i];
                    n += 1.0;
                }
            }
            if n > 0.0 { sum / n } else { 0.0 }
        }
        None => 0.0,
    };
    let level = rot_z(heading) * tilt;
    let knee_axis = Leg::BOTH.map(|leg| {
        let a = m.estimator.leg_angles(q, leg);
        level
            * rot_z(a[JointKind::HipYaw as usize])
            * rot_x(a[JointKind::HipRoll as usize])
            * Vector3::y()
    });
    Kinematics {
        ankle: poses.map(|p| level * p.ankle_m),
        knee: poses.map(|p| level * p.knee_m),
        knee_axis,
        sole: poses.map(|p| level * p.sole_m),
        height_over_sole_m: poses.map(|p| -(p.foot_rotation.transpose() * p.sole_m).z),
        yaw: yaw_rel.map(|y| y + heading),
        level,
        tilt,
        heading_rad: heading,
    }
}

/// World CoM from the ankles `feet_w` of the feet in `contact`: the mean of
/// `ankle_world − ankle_from_pelvis`. allocates: no.
pub fn com_world(feet_w: &[[f64; 2]; 2], k: &Kinematics, contact: [bool; 2]) -> [f64; 2] {
    let (mut c, mut n) = ([0.0; 2], 0.0);
    for leg in Leg::BOTH {
        let i = leg as usize;
        if contact[i] {
            c[0] += feet_w[i][0] - k.ankle[i].x;
            c[1] += feet_w[i][1] - k.ankle[i].y;
            n += 1.0;
        }
    }
    [c[0] / n, c[1] / n]
}

/// How far the CoM leans over the support, degrees from the vertical: the angle between the
/// vertical and the line from the centre of the ankles in contact to the CoM (0 with no foot in
/// contact). allocates: no.
pub fn lean_deg(k: &Kinematics, contact: [bool; 2]) -> f64 {
    let (mut c, mut n) = (Vector3::zeros(), 0.0);
    for leg in Leg::BOTH {
        if contact[leg as usize] {
            c -= k.ankle[leg as usize];
            n += 1.0;
        }
    }
    if n == 0.0 {
        return 0.0;
    }
    let c = c / n;
    c.x.hypot(c.y).atan2(c.z).to_degrees()
}

impl BalanceController {
    /// Velocity, ZMP, force and capture point for the CoM `com` (world) of this tick, whose
    /// odometry (`self.feet_w`) is already this tick's. allocates: no.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn estimate(
        &mut self,
        q: &[f64],
        qd: &[f64],
        tau: &[f64],
        kin: &Kinematics,
        com: [f64; 2],
        contact: [bool; 2],
        dt_s: f64,
    ) -> Result<Estimate, TickError> {
        let source = self.model.params.velocity_source;
        let v_filter = self.filter.update(&com, dt_s);
        let v_meas = match source {
            VelocitySource::Filter => v_filter,
            VelocitySource::JointVelocities => self.jacobian_velocity(q, qd, contact)?,
        };
        let zmp = self.estimated_zmp(q, tau, kin, com, contact);
        // The nominal LIPM's view of the measured CoP (`crate::vertical`).
        let k = self.omega_ratio();
        let virtual_zmp = crate::vertical::virtual_zmp(com, zmp.0, k);
        let m = &self.model;
        let (v, force) = if m.params.observer.enabled {
            if self.observer_primed {
                let e = self.observer.update(com, virtual_zmp);
                let v = match source {
                    VelocitySource::Filter => e.com_vel_m_s,
                    VelocitySource::JointVelocities => v_meas,
                };
                (v, e.force_n)
            } else {
                // First sample (or after a reset): start from the measurement, no force yet.
                self.observer.reset(com, v_meas);
                self.observer_primed = true;
                (v_meas, [0.0; 2])
            }
        } else {
            (v_meas, [0.0; 2])
        };
        let w = m.omega_per_s;
        Ok(Estimate {
            com_m: com,
            com_vel_m_s: v,
            com_acc_m_s2: [0, 1].map(|i| w * w * (com[i] - virtual_zmp[i]) + force[i] / m.mass_kg),
            zmp_m: zmp.0,
            force_n: force,
            force_shift_m: [0, 1].map(|i| force[i] / (m.mass_kg * w * w)),
            capture_point_m: [0, 1].map(|i| capture_point(com[i], v[i], w)),
            left_share: zmp.1,
        })
    }

    /// The ZMP the measured ankle torques produce with the loads the last command shared out
    /// (before any, the struts' split by the CoM's projection) of this tick's normal load
    /// `m(g + z̈)`, and the left share it assumed.
    fn estimated_zmp(
        &self,
        q: &[f64],
        tau: &[f64],
        kin: &Kinematics,
        com: [f64; 2],
        contact: [bool; 2],
    ) -> ([f64; 2], f64) {
        let m = &self.model;
        let feet_w = &self.feet_w;
        let offsets = Leg::BOTH.map(|leg| {
            let lj = &m.legs[leg as usize];
            let f = loaded_cop_offset(
                tau[lj.index[JointKind::AnklePitch as usize]],
                tau[lj.index[JointKind::AnkleRoll as usize]],
                q[lj.index[JointKind::AnkleRoll as usize]],
            );
            rot_z(kin.yaw[leg as usize]) * Vector3::new(f[0], f[1], 0.0)
        });
        let share = match (contact, self.commanded_share) {
            ([true, true], Some(t)) => t,
            ([true, true], None) => load_split(com, feet_w[0], feet_w[1]),
            ([true, false], _) => 1.0,
            _ => 0.0,
        };
        let total = self.support_n();
        let loads = [share * total, (1.0 - share) * total];
        let mut zmp = [0.0; 2];
        for leg in Leg::BOTH {
            let i = leg as usize;
            if !contact[i] {
                continue;
            }
            let w = offsets[i];
            zmp[0] += (loads[i] * feet_w[i][0] + w.x) / total;
            zmp[1] += (loads[i] * feet_w[i][1] + w.y) / total;
        }
        (zmp, share)
    }

    /// CoM velocity from the joint velocities: the directional derivative of the odometry CoM
    /// along `qd`, by a central difference. allocates: no, blocks: no.
    fn jacobian_velocity(
        &mut self,
        q: &[f64],
        qd: &[f64],
        contact: [bool; 2],
    ) -> Result<[f64; 2], TickError> {
        const H_S: f64 = 1e-4;
        let n = self.model.joint_count;
        let [plus, minus, _] = &mut self.scratch;
        for i in 0..n {
            plus[i] = q[i] + H_S * qd[i];
            minus[i] = q[i] - H_S * qd[i];
        }
        let (plus, minus) = (self.scratch[0], self.scratch[1]);
        let m = &self.model;
        let yaw = self.odometry_started.then_some(&self.feet_yaw_w);
        let a = com_world(
            &self.feet_w,
            &world_kinematics(m, &plus[..n], contact, yaw),
            contact,
        );
        let b = com_world(
            &self.feet_w,
            &world_kinematics(m, &minus[..n], contact, yaw),
            contact,
        );
        Ok([(a[0] - b[0]) / (2.0 * H_S), (a[1] - b[1]) / (2.0 * H_S)])
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::reference_controller;
    use super::*;
    use crate::balance::BalanceParams;

    #[test]
    fn the_estimated_zmp_is_where_the_measured_ankle_torques_put_the_cop() {
        let (_, mut ctrl, plant) = reference_controller(&BalanceParams::default());
        let (q, _) = plant.joint_state();
        let n = q.len();
        let contact = [true, true];
        let kin = kinematics(&ctrl.model, &q, contact);
        ctrl.feet_w = ctrl.odometry_feet(&kin).0;
        let com = com_world(&ctrl.feet_w, &kin, contact);
        // No torque: the CoP is the load-weighted mean of the ankles, i.e. the CoM's
        // projection on the ankle segment.
        let (zmp, share) = ctrl.estimated_zmp(&q, &vec![0.0; n], &kin, com, contact);
        let mid = [
            share * ctrl.feet_w[0][0] + (1.0 - share) * ctrl.feet_w[1][0],
            share * ctrl.feet_w[0][1] + (1.0 - share) * ctrl.feet_w[1][1],
        ];
        assert!((zmp[0] - mid[0]).abs() < 1e-12 && (zmp[1] - mid[1]).abs() < 1e-12);
        // 10 N·m of pitch torque on each (flat, unrolled) ankle moves the total CoP forward by
        // 2·10/W.
        let mut tau = vec![0.0; n];
        for leg in &ctrl.model.legs {
            tau[leg.index[JointKind::AnklePitch as usize]] = 10.0;
        }
        let (zmp, _) = ctrl.estimated_zmp(&q, &tau, &kin, com, contact);
        let w = ctrl.model.weight_n;
        assert!((zmp[0] - mid[0] - 20.0 / w).abs() < 1e-6, "{zmp:?}");
    }

    #[test]
    fn the_heading_comes_from_the_feet_on_the_ground_and_turns_every_vector() {
        let (_, ctrl, plant) = reference_controller(&BalanceParams::default());
        let (mut q, _) = plant.joint_state();
        let m = &ctrl.model;
        let contact = [true, true];
        let straight = kinematics(m, &q, contact);
        // Feet standing at world heading 0.5 rad, hips straight: the pelvis heads 0.5 rad.
        let turned = world_kinematics(m, &q, contact, Some(&[0.5, 0.5]));
        assert!((turned.heading_rad - 0.5).abs() < 1e-12);
        for i in 0..2 {
            let want = rot_z(0.5) * straight.ankle[i];
            assert!((turned.ankle[i] - want).norm() < 1e-12, "{i}");
            assert!((turned.knee_axis[i] - rot_z(0.5) * straight.knee_axis[i]).norm() < 1e-12);
            assert!((turned.yaw[i] - straight.yaw[i] - 0.5).abs() < 1e-12);
        }
        // Both hips yawed by +0.1 (feet turned left of the pelvis) over feet that did not
        // move: the pelvis has turned right, to 0.4 rad.
        for leg in Leg::BOTH {
            q[m.legs[leg as usize].index[JointKind::HipYaw as usize]] += 0.1;
        }
        let k = world_kinematics(m, &q, contact, Some(&[0.5, 0.5]));
        assert!((k.heading_rad - 0.4).abs() < 1e-9, "{}", k.heading_rad);
        assert!(k.yaw.iter().all(|y| (y - 0.5).abs() < 1e-9), "{:?}", k.yaw);
        // With one foot in the air only the other one counts.
        let k = world_kinematics(m, &q, [false, true], Some(&[9.0, 0.5]));
        assert!((k.heading_rad - 0.4).abs() < 1e-9, "{}", k.heading_rad);
    }

    #[test]
    fn the_capture_point_leads_the_com_by_its_velocity_over_omega() {
        let (_, mut ctrl, plant) = reference_controller(&BalanceParams::default());
        let (q, qd) = plant.joint_state();
        let n = q.len();
        let kin = kinematics(&ctrl.model, &q, [true, true]);
        ctrl.feet_w = ctrl.odometry_feet(&kin).0;
        let com = com_world(&ctrl.feet_w, &kin, [true, true]);
        let e = ctrl
            .estimate(&q, &qd, &vec![0.0; n], &kin, com, [true, true], 1e-3)
            .unwrap();
        let w = ctrl.model.omega_per_s;
        for i in 0..2 {
            let xi = e.com_m[i] + e.com_vel_m_s[i] / w;
            assert!((e.capture_point_m[i] - xi).abs() < 1e-12);
        }
        assert_eq!(e.force_n, [0.0; 2], "the observer starts with no force");
    }

    #[test]
    fn the_lean_is_the_angle_of_the_com_over_the_centre_of_the_ankles_in_contact() {
        let (_, ctrl, plant) = reference_controller(&BalanceParams::default());
        let (q, _) = plant.joint_state();
        // The standing reference robot: CoM over the ankles' midpoint.
        assert!(ctrl.lean_deg(&q) < 0.5, "{}", ctrl.lean_deg(&q));
        // Hand-made ankles (relative to the CoM): 0.1 m forward of the midpoint, 0.7 m below.
        let mut kin = kinematics(&ctrl.model, &q, [true, true]);
        kin.ankle = [
            Vector3::new(-0.1, 0.1, -0.7),
            Vector3::new(-0.1, -0.1, -0.7),
        ];
        let both = (0.1f64).atan2(0.7).to_degrees();
        assert!((lean_deg(&kin, [true, true]) - both).abs() < 1e-12);
        // Over the left ankle alone the CoM is also 0.1 m to the right of it.
        let left = (0.1f64).hypot(0.1).atan2(0.7).to_degrees();
        assert!((lean_deg(&kin, [true, false]) - left).abs() < 1e-12);
        assert_eq!(lean_deg(&kin, [false, false]), 0.0);
    }
}
