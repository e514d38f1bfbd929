//! Foot contact: where each foot's centre of pressure (CoP) lies given its ankle joint torques and
//! normal load, how the body's weight splits between two feet, and the total CoP that drives the
//! LIPM body.
//!
//! The foot is massless, so the ground reaction balances the ankle joint torques (which act on the
//! foot about the joint axes). With the foot flat, the pitch axis is `(0, cos r, sin r)` in the
//! world (its roll `r = −q_ankle_roll` comes from the hip) and the roll axis is world x; a normal
//! force `N` at `(dx, dy)` from the ankle's ground projection exerts `(dy·N, −dx·N)` about the
//! ankle, hence `dx = τ_pitch·cos(q_ankle_roll)/N`, `dy = −τ_roll/N`. A CoP beyond the sole is
//! clamped to its edge (the foot would start to tip). Feet keep yaw 0 in stance, so soles are
//! axis-aligned rectangles ([`Sole::bounds`]).
//!
//! How the weight divides between two feet in contact is decided by the legs, not by the LIPM
//! (which only fixes the total, `m·g`, and makes every ground force point at the CoM): a foot's
//! force `Fᵢ = Nᵢ·(c − pᵢ)/h` must be balanced about the knee by the knee torque, so the knee
//! torque says what load the leg carries ([`knee_supported_load`]). [`normal_loads`] gives each
//! leg what its knee carries and shares the rest, if the knees carry less than the weight, by
//! the CoM's projection on the line between the ankles (the legs then act as struts); knees
//! that push more than the weight are scaled down (the LIPM keeps its height).

use keel_robot::{Leg, Sole};
use nalgebra::Vector3;

/// Ankle joint torques of one foot, N·m (the joint torques, acting on the foot).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct AnkleTorque {
    /// Torque about the ankle pitch axis, N·m.
    pub pitch_nm: f64,
    /// Torque about the ankle roll axis, N·m.
    pub roll_nm: f64,
}

/// One foot's CoP.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct FootCop {
    /// CoP on the ground, world x, y, m.
    pub cop_m: [f64; 2],
    /// True when the torque asked for a CoP beyond the sole and it was clamped to the edge.
    pub clamped: bool,
}

/// The CoP of one foot whose ankle projects to `ankle_xy_m` (m) and which points along world
/// yaw `foot_yaw_rad`, carrying `normal_n` (N), with the ankle roll joint at `ankle_roll_rad`.
/// The ankle torques act in the foot's frame, where the sole clamps the CoP; with no load the
/// CoP is the ankle projection. allocates: no, blocks: no.
pub fn foot_cop(
    sole: &Sole,
    leg: Leg,
    ankle_xy_m: [f64; 2],
    foot_yaw_rad: f64,
    torque: AnkleTorque,
    ankle_roll_rad: f64,
    normal_n: f64,
) -> FootCop {
    if normal_n <= 0.0 {
        return FootCop {
            cop_m: ankle_xy_m,
            clamped: false,
        };
    }
    let [x_min, x_max, y_min, y_max] = sole.bounds(leg);
    let dx = torque.pitch_nm * ankle_roll_rad.cos() / normal_n;
    let dy = -torque.roll_nm / normal_n;
    let (cx, cy) = (dx.clamp(x_min, x_max), dy.clamp(y_min, y_max));
    let (s, c) = foot_yaw_rad.sin_cos();
    FootCop {
        cop_m: [
            ankle_xy_m[0] + c * cx - s * cy,
            ankle_xy_m[1] + s * cx + c * cy,
        ],
        clamped: cx != dx || cy != dy,
    }
}

/// The left foot's share `t ∈ [0, 1]` of the weight in double support: the CoM's horizontal
/// position `com_xy_m` projected on the line from the right ankle to the left (m, world).
/// Coincident ankles share equally. allocates: no, blocks: no.
pub fn left_share(
    com_xy_m: [f64; 2],
    left_ankle_xy_m: [f64; 2],
    right_ankle_xy_m: [f64; 2],
) -> f64 {
    let d = [
        left_ankle_xy_m[0] - right_ankle_xy_m[0],
        left_ankle_xy_m[1] - right_ankle_xy_m[1],
    ];
    let len2 = d[0] * d[0] + d[1] * d[1];
    if len2 <= 0.0 {
        return 0.5;
    }
    let rel = [
        com_xy_m[0] - right_ankle_xy_m[0],
        com_xy_m[1] - right_ankle_xy_m[1],
    ];
    ((rel[0] * d[0] + rel[1] * d[1]) / len2).clamp(0.0, 1.0)
}

/// The normal load (N) a stance leg's knee torque `tau_knee_nm` (N·m, acting on the shank)
/// balances, given the knee joint `knee_m` and its unit axis `knee_axis` (pelvis frame: origin
/// at the CoM, m), the ground point under the ankle `ankle_ground_m` (pelvis frame, m, so its
/// z is `−h`) and the load-weighted CoP offset `loaded_offset` (`N·d`, N·m, world x, y) the ankle
/// torques make.
///
/// The ground force on the foot acts at `p = a + d` along `c − p`: `F = −N·p/h`. The massless
/// shank and foot balance about the knee axis, `τ_k + k̂·((p − knee) × F) = 0`, so
/// `τ_k = −k̂·(knee × (N·a + N·d))/h`, linear in `N`. `None` when the knee has no lever on the
/// load (the leg stretched through the CoP). Negative loads (a knee pulling) are returned as
/// they are; [`normal_loads`] clamps them. allocates: no, blocks: no.
pub fn knee_supported_load(
    tau_knee_nm: f64,
    knee_m: &Vector3<f64>,
    knee_axis: &Vector3<f64>,
    ankle_ground_m: &Vector3<f64>,
    loaded_offset: [f64; 2],
) -> Option<f64> {
    let h = -ankle_ground_m.z;
    if h <= 0.0 {
        return None;
    }
    let per_newton = -knee_axis.dot(&knee_m.cross(ankle_ground_m)) / h;
    let m = Vector3::new(loaded_offset[0], loaded_offset[1], 0.0);
    let offset_torque = -knee_axis.dot(&knee_m.cross(&m)) / h;
    if per_newton.abs() < 1e-6 {
        return None;
    }
    let n = (tau_knee_nm - offset_torque) / per_newton;
    n.is_finite().then_some(n)
}

/// Normal loads `[left, right]`, N, for a body of weight `weight_n` (N). In double support each
/// leg carries what its knee does (`knee_loads_n`, from [`knee_supported_load`]; negative or
/// `None` is nothing), scaled down to the weight if the knees carry more; what they carry less
/// is shared by [`left_share`]. All on the one foot in contact, none when neither is.
/// `ankles_xy_m` is indexed by `Leg as usize`. allocates: no, blocks: no.
pub fn normal_loads(
    weight_n: f64,
    com_xy_m: [f64; 2],
    ankles_xy_m: [[f64; 2]; 2],
    in_contact: [bool; 2],
    knee_loads_n: [Option<f64>; 2],
) -> [f64; 2] {
    match in_contact {
        _ if weight_n <= 0.0 => [0.0, 0.0],
        [true, true] => {
            let k = knee_loads_n.map(|n| n.unwrap_or(0.0).max(0.0));
            let carried = k[0] + k[1];
            if carried >= weight_n {
                return k.map(|n| n * weight_n / carried);
            }
            let t = left_share(com_xy_m, ankles_xy_m[0], ankles_xy_m[1]);
            let rest = weight_n - carried;
            [k[0] + t * rest, k[1] + (1.0 - t) * rest]
        }
        [true, false] => [weight_n, 0.0],
        [false, true] => [0.0, weight_n],
        [false, false] => [0.0, 0.0],
    }
}

/// The total CoP `Σ Nᵢ pᵢ / Σ Nᵢ`, m, or `None` when nothing carries load.
/// allocates: no, blocks: no.
pub fn total_cop(cops_m: [[f64; 2]; 2], loads_n: [f64; 2]) -> Option<[f64; 2]> {
    let sum = loads_n[0] + loads_n[1];
    if sum <= 0.0 {
        return None;
    }
    Some([0, 1].map(|i| (loads_n[0] * cops_m[0][i] + loads_n[1] * cops_m[1][i]) / sum))
}

/// Corners of a foot's sole on the ground, m, counter-clockwise from the rear inner/outer corner
/// at `y_min`: `(x_min, y_min), (x_max, y_min), (x_max, y_max), (x_min, y_max)`.
pub fn sole_corners(sole: &Sole, leg: Leg, ankle_xy_m: [f64; 2]) -> [[f64; 2]; 4] {
    let [x_min, x_max, y_min, y_max] = sole.bounds(leg);
    let [ax, ay] = ankle_xy_m;
    [
        [ax + x_min, ay + y_min],
        [ax + x_max, ay + y_min],
        [ax + x_max, ay + y_max],
        [ax + x_min, ay + y_max],
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use keel_robot::RobotConfig;

    /// The reference sole made asymmetric (inner ≠ outer), so that side mix-ups show.
    fn sole() -> Sole {
        Sole {
            inner_m: 0.04,
            outer_m: 0.06,
            ..RobotConfig::reference().geometry.sole
        }
    }

    const ANKLE: [f64; 2] = [0.3, -0.1];
    const NO_KNEES: [Option<f64>; 2] = [None, None];

    #[test]
    fn a_yawed_foot_turns_its_cop_offset_with_it() {
        // 100 N·m of pitch under 1000 N: 10 cm ahead of the ankle in the foot's frame; the foot
        // turned by 90°: 10 cm along world y.
        let t = AnkleTorque {
            pitch_nm: 10.0,
            roll_nm: 0.0,
        };
        let c = foot_cop(
            &sole(),
            Leg::Left,
            ANKLE,
            std::f64::consts::FRAC_PI_2,
            t,
            0.0,
            100.0,
        );
        assert!((c.cop_m[0] - ANKLE[0]).abs() < 1e-12, "{c:?}");
        assert!((c.cop_m[1] - ANKLE[1] - 0.1).abs() < 1e-12, "{c:?}");
    }

    #[test]
    fn zero_ankle_torque_puts_the_cop_at_the_ankle_projection() {
        let c = foot_cop(
            &sole(),
            Leg::Right,
            ANKLE,
            0.0,
            AnkleTorque::default(),
            0.1,
            300.0,
        );
        assert_eq!(
            c,
            FootCop {
                cop_m: ANKLE,
                clamped: false
            }
        );
    }

    #[test]
    fn unloaded_foot_has_its_cop_at_the_ankle_whatever_the_torque() {
        let t = AnkleTorque {
            pitch_nm: 40.0,
            roll_nm: -10.0,
        };
        assert_eq!(
            foot_cop(&sole(), Leg::Left, ANKLE, 0.0, t, 0.0, 0.0).cop_m,
            ANKLE
        );
    }

    #[test]
    fn positive_pitch_torque_moves_the_cop_forward_and_positive_roll_torque_to_minus_y() {
        let n = 343.35;
        let c = foot_cop(
            &sole(),
            Leg::Left,
            ANKLE,
            0.0,
            AnkleTorque {
                pitch_nm: 10.0,
                roll_nm: 0.0,
            },
            0.0,
            n,
        );
        assert!((c.cop_m[0] - (ANKLE[0] + 10.0 / n)).abs() < 1e-15);
        assert_eq!(c.cop_m[1], ANKLE[1]);
        let c = foot_cop(
            &sole(),
            Leg::Left,
            ANKLE,
            0.0,
            AnkleTorque {
                pitch_nm: 0.0,
                roll_nm: 5.0,
            },
            0.0,
            n,
        );
        assert_eq!(c.cop_m[0], ANKLE[0]);
        assert!((c.cop_m[1] - (ANKLE[1] - 5.0 / n)).abs() < 1e-15);
    }

    #[test]
    fn cop_offset_times_load_balances_the_ankle_torques_when_not_clamped() {
        let s = sole();
        for (pitch, roll, q_roll, n) in [
            (12.0, -3.0, 0.2, 400.0),
            (-8.0, 4.0, -0.35, 250.0),
            (30.0, 0.5, 0.05, 686.7),
        ] {
            let c = foot_cop(
                &s,
                Leg::Right,
                ANKLE,
                0.0,
                AnkleTorque {
                    pitch_nm: pitch,
                    roll_nm: roll,
                },
                q_roll,
                n,
            );
            assert!(!c.clamped);
            let (dx, dy) = (c.cop_m[0] - ANKLE[0], c.cop_m[1] - ANKLE[1]);
            // Moments about the ankle: the pitch axis's world-y part plus N·(dy, −dx) vanish.
            assert!(
                (n * dx - pitch * f64::cos(q_roll)).abs() < 1e-12,
                "pitch balance"
            );
            assert!((n * dy + roll).abs() < 1e-12, "roll balance");
        }
    }

    #[test]
    fn cop_is_clamped_to_the_sole_edge() {
        let s = sole();
        let n = 100.0;
        let big = AnkleTorque {
            pitch_nm: 100.0,
            roll_nm: 100.0,
        };
        let c = foot_cop(&s, Leg::Left, ANKLE, 0.0, big, 0.0, n);
        assert!(c.clamped);
        assert!((c.cop_m[0] - (ANKLE[0] + s.front_m)).abs() < 1e-15);
        // Positive roll torque pushes to −y: for the left foot that is the inner edge.
        assert!((c.cop_m[1] - (ANKLE[1] - s.inner_m)).abs() < 1e-15);
        let c = foot_cop(
            &s,
            Leg::Right,
            ANKLE,
            0.0,
            AnkleTorque {
                pitch_nm: -100.0,
                roll_nm: 100.0,
            },
            0.0,
            n,
        );
        assert!((c.cop_m[0] - (ANKLE[0] - s.back_m)).abs() < 1e-15);
        assert!(
            (c.cop_m[1] - (ANKLE[1] - s.outer_m)).abs() < 1e-15,
            "right foot: −y is outer"
        );
    }

    #[test]
    fn load_splits_by_the_com_projection_on_the_ankle_line() {
        let (l, r) = ([0.0, 0.1], [0.0, -0.1]);
        let w = 686.7;
        assert_eq!(normal_loads(w, l, [l, r], [true, true], NO_KNEES), [w, 0.0]);
        assert_eq!(
            normal_loads(w, [0.05, 0.0], [l, r], [true, true], NO_KNEES),
            [w / 2.0, w / 2.0]
        );
        assert_eq!(
            normal_loads(w, [0.0, -0.3], [l, r], [true, true], NO_KNEES),
            [0.0, w],
            "clamped beyond the right ankle"
        );
        let t = left_share([0.2, 0.05], l, r);
        assert!((t - 0.75).abs() < 1e-15);
        // Staggered feet: the projection is along the ankle line, not along y.
        let t = left_share([0.1, 0.0], [0.1, 0.1], [-0.1, -0.1]);
        assert!((t - 0.75).abs() < 1e-15, "{t}");
        assert_eq!(left_share([1.0, 2.0], l, l), 0.5);
    }

    #[test]
    fn single_support_carries_the_whole_weight_and_flight_carries_none() {
        let a = [[0.0, 0.1], [0.0, -0.1]];
        assert_eq!(
            normal_loads(700.0, [0.0, -0.1], a, [true, false], NO_KNEES),
            [700.0, 0.0]
        );
        assert_eq!(
            normal_loads(700.0, [0.0, 0.1], a, [false, true], NO_KNEES),
            [0.0, 700.0]
        );
        assert_eq!(
            normal_loads(700.0, [0.0, 0.0], a, [false, false], NO_KNEES),
            [0.0, 0.0]
        );
    }

    #[test]
    fn total_cop_is_the_load_weighted_mean() {
        let p = total_cop([[0.1, 0.1], [-0.2, -0.1]], [300.0, 100.0]).unwrap();
        assert!(
            (p[0] - 0.025).abs() < 1e-15 && (p[1] - 0.05).abs() < 1e-15,
            "{p:?}"
        );
        assert_eq!(total_cop([[0.1, 0.1], [0.0, 0.0]], [0.0, 0.0]), None);
        assert_eq!(
            total_cop([[0.1, 0.1], [0.5, 0.5]], [10.0, 0.0]),
            Some([0.1, 0.1])
        );
    }

    #[test]
    fn sole_corners_span_the_sole_rectangle_counter_clockwise() {
        let s = sole();
        let c = sole_corners(&s, Leg::Left, ANKLE);
        assert_eq!(c[0], [ANKLE[0] - s.back_m, ANKLE[1] - s.inner_m]);
        assert_eq!(c[2], [ANKLE[0] + s.front_m, ANKLE[1] + s.outer_m]);
        let area2: f64 = (0..4)
            .map(|i| c[i][0] * c[(i + 1) % 4][1] - c[(i + 1) % 4][0] * c[i][1])
            .sum();
        assert!(
            (area2 / 2.0 - (s.front_m + s.back_m) * (s.inner_m + s.outer_m)).abs() < 1e-12,
            "positive area: CCW"
        );
        let r = sole_corners(&s, Leg::Right, ANKLE);
        assert_eq!(
            r[0],
            [ANKLE[0] - s.back_m, ANKLE[1] - s.outer_m],
            "right foot: −y is outer"
        );
    }

    #[test]
    fn knee_loads_decide_the_split_the_rest_goes_by_projection_and_excess_is_scaled() {
        let (l, r) = ([0.0, 0.1], [0.0, -0.1]);
        let w = 700.0;
        // The knees carry the whole weight 70/30 with the CoM in the middle.
        let n = normal_loads(
            w,
            [0.0, 0.0],
            [l, r],
            [true, true],
            [Some(490.0), Some(210.0)],
        );
        assert!(
            (n[0] - 490.0).abs() < 1e-12 && (n[1] - 210.0).abs() < 1e-12,
            "{n:?}"
        );
        // They carry 300 N: the other 400 N splits by the CoM's projection (3/4 left).
        let n = normal_loads(
            w,
            [0.0, 0.05],
            [l, r],
            [true, true],
            [Some(0.0), Some(300.0)],
        );
        assert!(
            (n[0] - 300.0).abs() < 1e-12 && (n[1] - 400.0).abs() < 1e-12,
            "{n:?}"
        );
        // A knee that pulls carries nothing; knees pushing more than the weight scale down.
        let n = normal_loads(
            w,
            [0.0, 0.0],
            [l, r],
            [true, true],
            [Some(-50.0), Some(1400.0)],
        );
        assert_eq!(n, [0.0, w]);
        // Stance-only: one foot in contact carries everything whatever its knee does.
        let n = normal_loads(
            w,
            [0.0, 0.0],
            [l, r],
            [true, false],
            [Some(10.0), Some(600.0)],
        );
        assert_eq!(n, [w, 0.0]);
    }

    /// The knee torque a load needs, by virtual work on the plant's own forward kinematics
    /// (independent of the cross-product formula): rotating the knee by δ with the other joints
    /// fixed moves the CoP point of the foot by δp, and `τ_k·δ + F·δp = 0`.
    #[test]
    fn knee_supported_load_inverts_the_virtual_work_of_the_ground_force() {
        use crate::kinematics::{self, LegAngles};
        use keel_robot::JointKind;
        let g = RobotConfig::reference().geometry;
        let h = g.com_height_m;
        for (leg, com_xy, d, n) in [
            (Leg::Left, [0.02, -0.03], [0.05, 0.01], 420.0),
            (Leg::Right, [-0.04, 0.06], [-0.03, -0.02], 150.0),
            (Leg::Left, [0.1, 0.0], [0.12, 0.04], 686.7),
        ] {
            let ankle_w = Vector3::new(0.0, leg.side() * g.hip_width_m / 2.0, g.ankle_height_m);
            let rel = ankle_w - Vector3::new(com_xy[0], com_xy[1], h);
            let q = kinematics::flat_foot_ik(&g, leg, &rel).unwrap();
            let pose = kinematics::forward(&g, leg, &q);
            let ground = Vector3::new(rel.x, rel.y, -h);
            let p = ground + Vector3::new(d[0], d[1], 0.0);
            let force = -p * (n / h);
            let eps = 1e-6;
            let mut q2: LegAngles = q;
            q2.set(JointKind::Knee, q.get(JointKind::Knee) + eps);
            let pose2 = kinematics::forward(&g, leg, &q2);
            let p_body = pose.foot_rotation.transpose() * (p - pose.ankle_m);
            let p2 = pose2.ankle_m + pose2.foot_rotation * p_body;
            let tau_k = -force.dot(&((p2 - p) / eps));
            let r_hip = kinematics::rot_z(q.get(JointKind::HipYaw))
                * kinematics::rot_x(q.get(JointKind::HipRoll));
            let axis = r_hip * Vector3::y();
            let got =
                knee_supported_load(tau_k, &pose.knee_m, &axis, &ground, [n * d[0], n * d[1]])
                    .unwrap();
            assert!((got - n).abs() < 1e-4 * n, "{leg:?}: {got} N for {n} N");
        }
        // A leg whose knee has no lever (straight through the CoP) says nothing.
        let ground = Vector3::new(0.0, 0.0, -h);
        let knee = Vector3::new(0.0, 0.0, -0.4);
        assert_eq!(
            knee_supported_load(5.0, &knee, &Vector3::y(), &ground, [0.0; 2]),
            None
        );
    }
}
