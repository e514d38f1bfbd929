//! Balance controller tests against a LIPM plant written here: the loads are what the knee
//! torques balance (by virtual work on the forward kinematics), the CoP is the one the
//! commanded ankle torques produce by the torque ↔ CoP relations, the joint angles are the
//! inverse kinematics of the upright pelvis over fixed feet.

use super::*;
use crate::kinematics::LegGeometry;
use crate::observer::ObserverParams;
use crate::stepping::SteppingParams;
use ipc_types::ControllerTelemetry;
use keel_robot::RobotConfig;
use nalgebra::Vector3;

const DT: f64 = 0.001;

/// The plant: pelvis upright at (c, h) over feet fixed in the world; world = support frame.
pub(crate) struct Plant {
    robot: RobotConfig,
    legs: LegGeometry,
    ankles: [[f64; 2]; 2],
    c: [f64; 2],
    v: [f64; 2],
    /// Torques the ankles produce (ideal torque tracking of the last command), by joint index.
    tau: Vec<f64>,
}

impl Plant {
    fn new(robot: RobotConfig) -> Self {
        let legs = LegGeometry::new(&robot.geometry);
        let w = robot.geometry.hip_width_m / 2.0;
        let n = robot.joints.len();
        Self {
            robot,
            legs,
            ankles: [[0.0, w], [0.0, -w]],
            c: [0.0, 0.0],
            v: [0.0, 0.0],
            tau: vec![0.0; n],
        }
    }

    fn angles_at(&self, c: [f64; 2]) -> Vec<f64> {
        let h = self.robot.geometry.com_height_m;
        let mut q = vec![0.0; self.robot.joints.len()];
        for leg in Leg::BOTH {
            let [x, y] = self.ankles[leg as usize];
            let sole = Vector3::new(x - c[0], y - c[1], -h);
            let a = self.legs.inverse(leg, &sole, 0.0).unwrap();
            for kind in JointKind::CHAIN {
                q[self.robot.joint_index(leg, kind)] = a[kind as usize];
            }
        }
        q
    }

    /// Joint positions and velocities of the current state.
    pub(crate) fn joint_state(&self) -> (Vec<f64>, Vec<f64>) {
        let q = self.angles_at(self.c);
        let e = 1e-5;
        let plus = self.angles_at([self.c[0] + e * self.v[0], self.c[1] + e * self.v[1]]);
        let minus = self.angles_at([self.c[0] - e * self.v[0], self.c[1] - e * self.v[1]]);
        let qd = plus
            .iter()
            .zip(&minus)
            .map(|(p, m)| (p - m) / (2.0 * e))
            .collect();
        (q, qd)
    }

    /// The knee torque the drivers apply under `cmd` (the MIT law at the plant's state).
    fn knee_torque(&self, cmd: &[JointCommand], q: &[f64], qd: &[f64], leg: Leg) -> f64 {
        let i = self.robot.joint_index(leg, JointKind::Knee);
        let c = &cmd[i];
        c.torque_ff_nm
            + c.kp_nm_per_rad * (c.position_rad - q[i])
            + c.kd_nm_s_per_rad * (c.velocity_rad_s - qd[i])
    }

    /// The load-weighted CoP offsets `N·d` (N·m) the commanded ankle torques make.
    fn loaded_offsets(&self, cmd: &[JointCommand], q: &[f64]) -> [[f64; 2]; 2] {
        Leg::BOTH.map(|leg| {
            let tp = cmd[self.robot.joint_index(leg, JointKind::AnklePitch)].torque_ff_nm;
            let tr = cmd[self.robot.joint_index(leg, JointKind::AnkleRoll)].torque_ff_nm;
            let roll = q[self.robot.joint_index(leg, JointKind::AnkleRoll)];
            [tp * roll.cos(), -tr]
        })
    }

    /// The knee torque that balances a load `n` (N) on `leg` whose load-weighted CoP offset is
    /// `m` (N·m), by virtual work on the forward kinematics: turning the knee by δ moves the
    /// foot's CoP point by δp, and `τ·δ + F·δp = 0` for `F = N·(c − p)/h`.
    fn knee_torque_by_virtual_work(&self, q: &[f64], leg: Leg, n: f64, m: [f64; 2]) -> f64 {
        let h = self.robot.geometry.com_height_m;
        let mut a = [0.0; 6];
        for kind in JointKind::CHAIN {
            a[kind as usize] = q[self.robot.joint_index(leg, kind)];
        }
        let pose = self.legs.forward(leg, &a);
        let [x, y] = self.ankles[leg as usize];
        let p = Vector3::new(x - self.c[0] + m[0] / n, y - self.c[1] + m[1] / n, -h);
        let force = -p * (n / h);
        let eps = 1e-6;
        a[JointKind::Knee as usize] += eps;
        let moved = self.legs.forward(leg, &a);
        let on_foot = pose.foot_rotation.transpose() * (p - pose.ankle_m);
        let p2 = moved.ankle_m + moved.foot_rotation * on_foot;
        -force.dot(&((p2 - p) / eps))
    }

    /// Loads: each knee carries what its torque balances (affine in the load, so two virtual
    /// work evaluations solve it), scaled to the weight if more; the rest by the CoM's
    /// projection on the ankle line.
    fn loads(&self, cmd: &[JointCommand], q: &[f64], qd: &[f64]) -> [f64; 2] {
        let g = &self.robot.geometry;
        let w = g.mass_kg * g.gravity_m_s2;
        let m = self.loaded_offsets(cmd, q);
        let k = Leg::BOTH.map(|leg| {
            let i = leg as usize;
            let tau = self.knee_torque(cmd, q, qd, leg);
            let (n0, n1) = (100.0, 500.0);
            let t0 = self.knee_torque_by_virtual_work(q, leg, n0, m[i]);
            let t1 = self.knee_torque_by_virtual_work(q, leg, n1, m[i]);
            (n0 + (tau - t0) * (n1 - n0) / (t1 - t0)).max(0.0)
        });
        let carried = k[0] + k[1];
        if carried >= w {
            return k.map(|n| n * w / carried);
        }
        let (l, r) = (self.ankles[0], self.ankles[1]);
        let d = [l[0] - r[0], l[1] - r[1]];
        let t = (((self.c[0] - r[0]) * d[0] + (self.c[1] - r[1]) * d[1])
            / (d[0] * d[0] + d[1] * d[1]))
            .clamp(0.0, 1.0);
        [k[0] + t * (w - carried), k[1] + (1.0 - t) * (w - carried)]
    }

    /// Per-foot CoP offsets from the ankle the commanded torques produce, m.
    fn foot_cops(&self, cmd: &[JointCommand], q: &[f64], qd: &[f64]) -> [[f64; 2]; 2] {
        let loads = self.loads(cmd, q, qd);
        let m = self.loaded_offsets(cmd, q);
        Leg::BOTH.map(|leg| {
            let n = loads[leg as usize];
            if n <= 0.0 {
                return [0.0, 0.0];
            }
            let [mx, my] = m[leg as usize];
            [mx / n, my / n]
        })
    }

    /// Advances one period under the ankle torques of `cmd` and an external force (N); returns
    /// the total CoP.
    fn step(&mut self, cmd: &[JointCommand], q: &[f64], force: [f64; 2], dt: f64) -> [f64; 2] {
        let g = &self.robot.geometry;
        let (_, qd) = self.joint_state();
        let loads = self.loads(cmd, q, &qd);
        let d = self.foot_cops(cmd, q, &qd);
        for leg in Leg::BOTH {
            self.tau[self.robot.joint_index(leg, JointKind::Knee)] =
                self.knee_torque(cmd, q, &qd, leg);
        }
        let total = loads[0] + loads[1];
        let cop = [0, 1].map(|i| {
            (loads[0] * (self.ankles[0][i] + d[0][i]) + loads[1] * (self.ankles[1][i] + d[1][i]))
                / total
        });
        let w = g.omega();
        let (ch, sh) = ((w * dt).cosh(), (w * dt).sinh());
        for i in 0..2 {
            // Exact solution under constant CoP and force: the force shifts the pivot.
            let p = cop[i] - force[i] / (g.mass_kg * w * w);
            let (c0, v0) = (self.c[i], self.v[i]);
            self.c[i] = p + (c0 - p) * ch + v0 / w * sh;
            self.v[i] = (c0 - p) * w * sh + v0 * ch;
        }
        for leg in Leg::BOTH {
            for kind in [JointKind::AnklePitch, JointKind::AnkleRoll] {
                let i = self.robot.joint_index(leg, kind);
                self.tau[i] = cmd[i].torque_ff_nm;
            }
        }
        cop
    }
}

/// What a push run measured.
#[derive(Debug)]
struct Run {
    /// Largest |c − rest| along the push axis, m.
    peak_m: f64,
    /// Largest excursion past rest on the side opposite the push, m.
    overshoot_m: f64,
    /// Largest |c − rest| (both axes) from 2 s after the push began, m.
    late_error_m: f64,
    /// |c − rest| (both axes) at the end of the push, m.
    end_error_m: f64,
    /// Smallest distance of any foot's CoP to its sole edge, m (negative: outside).
    min_sole_margin_m: f64,
    /// Largest |estimated ZMP − CoP the plant produced on the previous period|, m.
    zmp_estimate_error_m: f64,
    /// Smallest ZMP margin reported.
    min_zmp_margin_m: f64,
    saturated_ticks: usize,
}

fn push_run(params: &BalanceParams, axis: usize, force_n: f64, duration_s: f64) -> Run {
    let robot = RobotConfig::reference();
    let mut ctl = BalanceController::new(&robot, params).unwrap();
    let mut plant = Plant::new(robot.clone());
    let rest = params.rest_offset_m;
    plant.c = rest;
    let bounds = Leg::BOTH.map(|leg| robot.geometry.sole.bounds(leg));
    let mut cmd = vec![JointCommand::default(); robot.joints.len()];
    let push_at = 0.5;
    let mut run = Run {
        peak_m: 0.0,
        overshoot_m: 0.0,
        late_error_m: 0.0,
        end_error_m: 0.0,
        min_sole_margin_m: f64::INFINITY,
        zmp_estimate_error_m: 0.0,
        min_zmp_margin_m: f64::INFINITY,
        saturated_ticks: 0,
    };
    let sign = force_n.signum();
    let mut last_cop: Option<[f64; 2]> = None;
    for k in 0..5000 {
        let t = k as f64 * DT;
        let (q, qd) = plant.joint_state();
        let tel = ctl.tick(&q, &qd, &plant.tau, DT, &mut cmd).unwrap();
        if let Some(cop) = last_cop {
            // The plant's CoP of the previous period was made by the torques now measured; the
            // loads moved with the CoM by one period only.
            for (est, made) in tel.zmp_estimated_m.iter().zip(cop) {
                run.zmp_estimate_error_m = run.zmp_estimate_error_m.max((est - made).abs());
            }
        }
        run.min_zmp_margin_m = run.min_zmp_margin_m.min(tel.zmp_margin_m);
        run.saturated_ticks += tel.cop_saturated as usize;
        let d = plant.foot_cops(&cmd, &q, &qd);
        for leg in 0..2 {
            let [x0, x1, y0, y1] = bounds[leg];
            let [dx, dy] = d[leg];
            run.min_sole_margin_m = run
                .min_sole_margin_m
                .min((dx - x0).min(x1 - dx).min(dy - y0).min(y1 - dy));
        }
        let mut force = [0.0; 2];
        if t >= push_at && t < push_at + duration_s - 1e-9 {
            force[axis] = force_n;
        }
        last_cop = Some(plant.step(&cmd, &q, force, DT));
        let e = [plant.c[0] - rest[0], plant.c[1] - rest[1]];
        run.peak_m = run.peak_m.max(e[axis].abs());
        run.overshoot_m = run.overshoot_m.max(-sign * e[axis]);
        if (t + DT - (push_at + duration_s)).abs() < DT / 2.0 {
            run.end_error_m = e[0].hypot(e[1]);
        }
        if t + DT >= push_at + 2.0 {
            run.late_error_m = run.late_error_m.max(e[0].hypot(e[1]));
        }
    }
    run
}

pub(crate) fn reference_controller(
    params: &BalanceParams,
) -> (RobotConfig, BalanceController, Plant) {
    let robot = RobotConfig::reference();
    let ctl = BalanceController::new(&robot, params).unwrap();
    let plant = Plant::new(robot.clone());
    (robot, ctl, plant)
}

fn assert_recovered(r: &Run) {
    assert!(r.peak_m > 0.001, "the push must move the CoM: {r:?}");
    assert!(r.peak_m < 0.05, "excursion: {r:?}");
    assert!(r.overshoot_m < 0.05, "overshoot: {r:?}");
    assert!(
        r.late_error_m < 0.01,
        "not back within 1 cm 2 s after the push: {r:?}"
    );
}

#[test]
fn recovers_from_a_5_ns_push_forward_and_backward_within_two_seconds() {
    // 50 N for 0.1 s on 70 kg (the docs/models.md checklist's push).
    for f in [50.0, -50.0] {
        let r = push_run(&BalanceParams::default(), 0, f, 0.1);
        assert_recovered(&r);
    }
}

#[test]
fn recovers_from_a_5_ns_push_to_either_side_within_two_seconds() {
    for f in [50.0, -50.0] {
        let r = push_run(&BalanceParams::default(), 1, f, 0.1);
        assert_recovered(&r);
    }
}

#[test]
fn recovers_with_the_joint_velocity_source_too() {
    let params = BalanceParams {
        velocity_source: VelocitySource::JointVelocities,
        ..BalanceParams::default()
    };
    for axis in [0, 1] {
        assert_recovered(&push_run(&params, axis, 50.0, 0.1));
    }
}

#[test]
fn holds_a_steady_20_n_push_within_3_cm_and_the_observer_removes_the_offset() {
    // docs/models.md checklist: 20 N for 2 s, steady-state error < 3 cm. Measure at the push's end.
    let without = BalanceParams {
        observer: ObserverParams {
            enabled: false,
            ..ObserverParams::default()
        },
        ..BalanceParams::default()
    };
    for axis in [0, 1] {
        let r = push_run(&without, axis, 20.0, 2.0);
        assert!(r.peak_m < 0.03, "axis {axis}: {r:?}");
        // Statics: the CoP must lead the CoM by F/(m·ω²) = 2.3 cm; the LQR's position gain
        // shares that between CoM error and CoP offset, so the error is well above zero.
        assert!(r.end_error_m > 0.003, "axis {axis}: {r:?}");
        // The observer's force estimate shifts the reference ZMP by exactly that lead.
        let r = push_run(&BalanceParams::default(), axis, 20.0, 2.0);
        assert!(r.end_error_m < 0.001, "axis {axis}: {r:?}");
    }
}

#[test]
fn commanded_cop_stays_inside_both_soles_less_the_margin_under_a_saturating_push() {
    // This plant cannot lift a foot: the ankles alone, no stepping.
    let params = BalanceParams {
        stepping: SteppingParams {
            enabled: false,
            ..SteppingParams::default()
        },
        ..BalanceParams::default()
    };
    for (axis, f) in [(0, 150.0), (0, -120.0), (1, 120.0)] {
        let r = push_run(&params, axis, f, 0.1);
        assert!(
            r.saturated_ticks > 0,
            "the push must saturate the CoP: {r:?}"
        );
        // (Within 1 µm: the plant's loads come from the knee torques applied at its own state.)
        assert!(
            r.min_sole_margin_m >= params.cop_margin_m - 1e-6,
            "axis {axis} {f} N: {r:?}"
        );
    }
    // And during the ordinary push.
    let r = push_run(&params, 1, 50.0, 0.1);
    assert!(r.min_sole_margin_m >= params.cop_margin_m - 1e-6, "{r:?}");
}

#[test]
fn estimated_zmp_is_the_cop_the_measured_torques_produced() {
    // The plant's CoP of one period is estimated on the next tick from the torques it measured;
    // only the load split moved in between (by one period of CoM motion).
    for axis in [0, 1] {
        let r = push_run(&BalanceParams::default(), axis, 50.0, 0.1);
        assert!(r.zmp_estimate_error_m < 1e-4, "axis {axis}: {r:?}");
        assert!(r.min_zmp_margin_m > 0.02, "axis {axis}: {r:?}");
    }
}

#[test]
fn estimated_zmp_equals_the_desired_one_when_the_torques_are_applied_exactly() {
    let (_, mut ctl, mut plant) = reference_controller(&BalanceParams::default());
    plant.c = [0.015, -0.02];
    plant.v = [0.03, 0.02];
    let (q, qd) = plant.joint_state();
    let mut cmd = vec![JointCommand::default(); 12];
    let first = ctl.tick(&q, &qd, &plant.tau, DT, &mut cmd).unwrap();
    // The torques the drivers apply: the MIT law at this state.
    let tau: Vec<f64> = (0..12)
        .map(|i| {
            let c = &cmd[i];
            c.torque_ff_nm
                + c.kp_nm_per_rad * (c.position_rad - q[i])
                + c.kd_nm_s_per_rad * (c.velocity_rad_s - qd[i])
        })
        .collect();
    let second = ctl.tick(&q, &qd, &tau, DT, &mut cmd).unwrap();
    for i in 0..2 {
        assert!(
            (second.zmp_estimated_m[i] - first.zmp_desired_m[i]).abs() < 1e-12,
            "{first:?} / {second:?}"
        );
    }
    // With zero torque (no knee carries anything) the estimate is the strut split point.
    assert!(
        (first.zmp_estimated_m[1] - (-0.02)).abs() < 1e-9,
        "{first:?}"
    );
}

#[test]
fn zmp_margin_at_rest_is_the_heel_distance() {
    let (robot, mut ctl, plant) = reference_controller(&BalanceParams::default());
    let (q, qd) = plant.joint_state();
    let mut cmd = vec![JointCommand::default(); 12];
    let tel = ctl.tick(&q, &qd, &plant.tau, DT, &mut cmd).unwrap();
    // ZMP at the ankle midpoint; the nearest polygon edge is the heel line.
    assert!(
        tel.zmp_estimated_m[0].abs() < 1e-12 && tel.zmp_estimated_m[1].abs() < 1e-12,
        "{tel:?}"
    );
    assert!(
        (tel.zmp_margin_m - robot.geometry.sole.back_m).abs() < 1e-9,
        "{tel:?}"
    );
    assert!((tel.load_left - 0.5).abs() < 1e-12);
    assert!((tel.com_height_m - robot.geometry.com_height_m).abs() < 1e-9);
    assert!(tel.zmp_desired_m.iter().all(|p| p.abs() < 1e-12), "{tel:?}");
    assert!(!tel.cop_saturated);
}

#[test]
fn rest_offset_moves_the_equilibrium_of_com_and_zmp() {
    let params = BalanceParams {
        rest_offset_m: [0.03, 0.02],
        ..BalanceParams::default()
    };
    let (_, mut ctl, mut plant) = reference_controller(&params);
    let mut cmd = vec![JointCommand::default(); 12];
    let mut tel = BalanceTelemetry::default();
    for _ in 0..2000 {
        let (q, qd) = plant.joint_state();
        tel = ctl.tick(&q, &qd, &plant.tau, DT, &mut cmd).unwrap();
        plant.step(&cmd, &q, [0.0; 2], DT);
    }
    for i in 0..2 {
        assert!(
            (plant.c[i] - params.rest_offset_m[i]).abs() < 1e-3,
            "{:?}",
            plant.c
        );
        assert!(
            (tel.zmp_desired_m[i] - params.rest_offset_m[i]).abs() < 1e-3,
            "{tel:?}"
        );
    }
}

#[test]
fn stance_joints_hold_the_rest_posture_ankles_are_pure_torque_and_knees_carry_the_load() {
    let params = BalanceParams::default();
    let (robot, mut ctl, mut plant) = reference_controller(&params);
    let rest_q = plant.angles_at([0.0, 0.0]);
    // Off rest: the PD targets stay at the rest posture rather than following the CoM.
    plant.c = [0.02, -0.01];
    let (q, qd) = plant.joint_state();
    let mut cmd = vec![JointCommand::default(); 12];
    ctl.tick(&q, &qd, &plant.tau, DT, &mut cmd).unwrap();
    for leg in Leg::BOTH {
        for kind in JointKind::CHAIN {
            let i = robot.joint_index(leg, kind);
            let c = cmd[i];
            match params.stance_gains.of(kind) {
                Some(g) => {
                    assert!(
                        (c.position_rad - rest_q[i]).abs() < 1e-9,
                        "{leg:?} {kind:?}: {c:?} vs {}",
                        rest_q[i]
                    );
                    assert!(
                        (c.position_rad - q[i]).abs() > 1e-4 || kind == JointKind::HipYaw,
                        "{leg:?} {kind:?} follows q"
                    );
                    assert_eq!(
                        (c.kp_nm_per_rad, c.kd_nm_s_per_rad),
                        (g.kp_nm_per_rad, g.kd_nm_s_per_rad)
                    );
                    assert_eq!(c.velocity_rad_s, 0.0);
                    // The knee's feedforward carries the load (checked by virtual work in
                    // `loads_and_ankle_torques_put_the_cop_where_desired…`).
                    if kind != JointKind::Knee {
                        assert_eq!(c.torque_ff_nm, 0.0, "{leg:?} {kind:?}");
                    }
                }
                None => {
                    assert_eq!(
                        (c.kp_nm_per_rad, c.kd_nm_s_per_rad),
                        (0.0, 0.0),
                        "{leg:?} {kind:?}"
                    );
                }
            }
        }
        let yaw = cmd[robot.joint_index(leg, JointKind::HipYaw)].position_rad;
        assert!(yaw.abs() < 1e-12, "{yaw}");
    }
    // A yawed hip reading (the pelvis turned over the standing feet) is commanded back to
    // the heading it had.
    let (mut q, qd) = plant.joint_state();
    for leg in Leg::BOTH {
        q[robot.joint_index(leg, JointKind::HipYaw)] = 0.1;
    }
    ctl.tick(&q, &qd, &plant.tau, DT, &mut cmd).unwrap();
    for leg in Leg::BOTH {
        let yaw = cmd[robot.joint_index(leg, JointKind::HipYaw)].position_rad;
        assert!(yaw.abs() < 1e-12, "{yaw}");
    }
    // At rest the rest posture is the measured one: the legs are commanded where they are.
    plant.c = [0.0, 0.0];
    let (q, qd) = plant.joint_state();
    ctl.tick(&q, &qd, &plant.tau, DT, &mut cmd).unwrap();
    for i in 0..12 {
        assert!((cmd[i].position_rad - q[i]).abs() < 1e-9, "joint {i}");
    }
}

#[test]
fn loads_and_ankle_torques_put_the_cop_where_desired_and_the_knees_carry_the_loads() {
    let (robot, mut ctl, mut plant) = reference_controller(&BalanceParams::default());
    plant.c = [0.01, 0.03];
    let (q, qd) = plant.joint_state();
    let mut cmd = vec![JointCommand::default(); 12];
    let tel = ctl.tick(&q, &qd, &plant.tau, DT, &mut cmd).unwrap();
    let g = &robot.geometry;
    let w = g.mass_kg * g.gravity_m_s2;
    // The share puts the load-weighted ankle point at the desired ZMP's projection on the ankle
    // segment, t = (p_y + 0.1)/0.2; the ankles add the rest, (p_x, 0), on both feet.
    let p = tel.zmp_desired_m;
    let t = (p[1] + 0.1) / 0.2;
    assert!(
        t > 0.0 && t < 1.0 && (tel.load_left - t).abs() < 1e-9,
        "{tel:?}"
    );
    // CoM ahead and to the left of rest: the CoP goes further ahead and left to push it back.
    assert!(p[0] > plant.c[0] && p[1] > plant.c[1], "{p:?}");
    for (leg, share) in [(Leg::Left, t), (Leg::Right, 1.0 - t)] {
        let n = share * w;
        let roll = q[robot.joint_index(leg, JointKind::AnkleRoll)];
        let tp = cmd[robot.joint_index(leg, JointKind::AnklePitch)].torque_ff_nm;
        let tr = cmd[robot.joint_index(leg, JointKind::AnkleRoll)].torque_ff_nm;
        assert!((tp - n * p[0] / roll.cos()).abs() < 1e-9, "{leg:?}");
        assert!(tr.abs() < 1e-9, "{leg:?}");
        // The knee's applied torque (feedforward plus its PD at this state) balances the load
        // by virtual work, with the CoP where the ankles put it.
        let applied = plant.knee_torque(&cmd, &q, &qd, leg);
        let by_work = plant.knee_torque_by_virtual_work(&q, leg, n, [n * p[0], 0.0]);
        assert!(
            (applied - by_work).abs() < 1e-5 * by_work.abs(),
            "{leg:?}: {applied} vs {by_work}"
        );
    }
    // And the plant makes that CoP.
    let cop = plant.step(&cmd, &q, [0.0; 2], DT);
    assert!(
        (cop[0] - p[0]).abs() < 1e-6 && (cop[1] - p[1]).abs() < 1e-6,
        "{cop:?} vs {p:?}"
    );
}

/// A desired CoP beyond the ankle line puts the whole weight on that foot, the rest of it on the
/// ankle: the CoP reaches the polygon's outer edge less the margin, far beyond where the CoM's
/// projection would share the load.
#[test]
fn a_cop_beyond_the_outer_ankle_loads_that_foot_alone() {
    let params = BalanceParams {
        stepping: SteppingParams {
            enabled: false,
            ..SteppingParams::default()
        },
        ..BalanceParams::default()
    };
    let (robot, mut ctl, mut plant) = reference_controller(&params);
    plant.c = [0.0, 0.07];
    let (q, qd) = plant.joint_state();
    let mut cmd = vec![JointCommand::default(); 12];
    let tel = ctl.tick(&q, &qd, &plant.tau, DT, &mut cmd).unwrap();
    let g = &robot.geometry;
    let outer = g.hip_width_m / 2.0 + g.sole.outer_m - params.cop_margin_m;
    assert!(
        tel.cop_saturated && (tel.load_left - 1.0).abs() < 1e-12,
        "{tel:?}"
    );
    assert!((tel.zmp_desired_m[1] - outer).abs() < 1e-9, "{tel:?}");
    let cop = plant.step(&cmd, &q, [0.0; 2], DT);
    assert!((cop[1] - outer).abs() < 1e-6, "{cop:?}");
}

#[test]
fn torque_cop_relations_are_inverse_and_match_hand_values() {
    let n = 70.0 * 9.81 / 2.0;
    let (tp, tr) = ankle_torques_for_cop([0.05, -0.02], n, 0.1);
    assert!((tp - n * 0.05 / 0.1f64.cos()).abs() < 1e-12);
    assert!((tr - n * 0.02).abs() < 1e-12);
    let back = loaded_cop_offset(tp, tr, 0.1);
    assert!((back[0] / n - 0.05).abs() < 1e-15 && (back[1] / n + 0.02).abs() < 1e-15);
}

#[test]
fn load_split_projects_the_com_onto_the_ankle_segment() {
    let (l, r) = ([0.0, 0.1], [0.0, -0.1]);
    assert_eq!(load_split([0.0, 0.1], l, r), 1.0);
    assert_eq!(load_split([0.3, -0.1], l, r), 0.0);
    assert!((load_split([0.05, 0.0], l, r) - 0.5).abs() < 1e-15);
    assert!((load_split([0.0, 0.05], l, r) - 0.75).abs() < 1e-15);
    assert_eq!(load_split([0.0, 0.5], l, r), 1.0);
    assert_eq!(load_split([0.0, -0.5], l, r), 0.0);
    // Staggered feet: projection along the segment.
    assert!((load_split([0.1, 0.0], [0.1, 0.1], [-0.1, -0.1]) - 0.75).abs() < 1e-15);
    assert_eq!(load_split([0.0, 0.0], [0.0, 0.0], [0.0, 0.0]), 0.5);
}

#[test]
fn tick_rejects_short_slices_bad_periods_and_non_finite_readings_without_writing() {
    let (robot, mut ctl, plant) = reference_controller(&BalanceParams::default());
    let (q, qd) = plant.joint_state();
    let tau = plant.tau.clone();
    let sentinel = JointCommand {
        position_rad: 9.0,
        ..JointCommand::default()
    };
    let mut cmd = vec![sentinel; 12];
    assert!(matches!(
        ctl.tick(&q[..11], &qd, &tau, DT, &mut cmd),
        Err(TickError::TooFewJoints {
            what: "positions",
            given: 11,
            expected: 12
        })
    ));
    assert!(matches!(
        ctl.tick(&q, &qd, &tau, DT, &mut cmd[..3]),
        Err(TickError::TooFewJoints {
            what: "commands",
            ..
        })
    ));
    for dt in [0.0, -0.001, f64::NAN, f64::INFINITY] {
        assert!(matches!(
            ctl.tick(&q, &qd, &tau, dt, &mut cmd),
            Err(TickError::BadPeriod { .. })
        ));
    }
    let mut bad = tau.clone();
    let ankle = robot.joint_index(Leg::Right, JointKind::AnklePitch);
    bad[ankle] = f64::NAN;
    assert_eq!(
        ctl.tick(&q, &qd, &bad, DT, &mut cmd),
        Err(TickError::NonFinite {
            joint: ankle,
            what: "torque"
        })
    );
    let mut bad_q = q.clone();
    bad_q[0] = f64::INFINITY;
    assert!(matches!(
        ctl.tick(&bad_q, &qd, &tau, DT, &mut cmd),
        Err(TickError::Stance(_))
    ));
    assert!(cmd.iter().all(|c| *c == sentinel));
    // Feet too far apart for the legs: no rest posture.
    let mut q_wide = vec![0.0; 12];
    // Build a posture the plant's IK cannot: legs straight out sideways at full length.
    for leg in Leg::BOTH {
        q_wide[robot.joint_index(leg, JointKind::HipRoll)] = leg.side() * 0.5;
        q_wide[robot.joint_index(leg, JointKind::AnkleRoll)] = -leg.side() * 0.5;
    }
    assert!(matches!(
        ctl.tick(&q_wide, &qd, &tau, DT, &mut cmd),
        Err(TickError::RestPostureUnreachable { .. })
    ));
}

#[test]
fn tick_sample_reads_the_hal_sample_like_tick() {
    let (_, mut a, mut plant) = reference_controller(&BalanceParams::default());
    let mut b = a.clone();
    plant.c = [0.01, -0.005];
    plant.v = [0.02, 0.01];
    let (q, qd) = plant.joint_state();
    let tau: Vec<f64> = (0..12).map(|i| 0.5 * i as f64).collect();
    let mut sample = JointStateSample {
        joint_count: 12,
        ..JointStateSample::default()
    };
    for i in 0..12 {
        sample.joints[i].position_rad = q[i];
        sample.joints[i].velocity_rad_s = qd[i];
        sample.joints[i].torque_nm = tau[i];
    }
    let mut ca = [JointCommand::default(); MAX_JOINTS];
    let mut cb = [JointCommand::default(); MAX_JOINTS];
    for _ in 0..3 {
        let ta = a.tick(&q, &qd, &tau, DT, &mut ca).unwrap();
        let tb = b.tick_sample(&sample, DT, &mut cb).unwrap();
        assert_eq!(ta, tb);
        assert_eq!(ca, cb);
    }
    sample.joint_count = 6;
    assert!(matches!(
        b.tick_sample(&sample, DT, &mut cb),
        Err(TickError::TooFewJoints { given: 6, .. })
    ));
}

#[test]
fn joint_velocity_source_reads_the_com_velocity_without_lag() {
    let params = BalanceParams {
        velocity_source: VelocitySource::JointVelocities,
        ..BalanceParams::default()
    };
    let (_, mut ctl, mut plant) = reference_controller(&params);
    plant.c = [0.01, 0.02];
    plant.v = [0.05, -0.03];
    let (q, qd) = plant.joint_state();
    let mut cmd = vec![JointCommand::default(); 12];
    let tel = ctl.tick(&q, &qd, &plant.tau, DT, &mut cmd).unwrap();
    for i in 0..2 {
        assert!((tel.com_vel_m_s[i] - plant.v[i]).abs() < 1e-7, "{tel:?}");
    }
    // The filter source starts from rest instead.
    let (_, mut filtered, _) = reference_controller(&BalanceParams::default());
    assert_eq!(
        filtered
            .tick(&q, &qd, &plant.tau, DT, &mut cmd)
            .unwrap()
            .com_vel_m_s,
        [0.0, 0.0]
    );
}

#[test]
fn capture_point_is_the_com_plus_velocity_over_omega() {
    let params = BalanceParams {
        velocity_source: VelocitySource::JointVelocities,
        ..BalanceParams::default()
    };
    let (robot, mut ctl, mut plant) = reference_controller(&params);
    plant.c = [0.01, 0.0];
    plant.v = [0.35, 0.0];
    let (q, qd) = plant.joint_state();
    let mut cmd = vec![JointCommand::default(); 12];
    let tel = ctl.tick(&q, &qd, &plant.tau, DT, &mut cmd).unwrap();
    let w = robot.geometry.omega();
    assert!(
        (tel.capture_point_m[0] - (0.01 + 0.35 / w)).abs() < 1e-6,
        "{tel:?}"
    );
    // ξ ≈ 0.11 m lies 0.03 m short of the toe line at 0.14 m.
    assert!(
        (tel.capture_point_margin_m - (0.14 - 0.01 - 0.35 / w)).abs() < 1e-6,
        "{tel:?}"
    );
}

#[test]
fn telemetry_fills_the_wire_fields() {
    let t = BalanceTelemetry {
        com_m: [1.0, 2.0],
        com_vel_m_s: [3.0, 4.0],
        com_height_m: 0.8,
        zmp_desired_m: [5.0, 6.0],
        zmp_estimated_m: [7.0, 8.0],
        capture_point_m: [9.0, 10.0],
        zmp_margin_m: 11.0,
        capture_point_margin_m: 12.0,
        load_left: 0.5,
        cop_saturated: true,
        ..Default::default()
    };
    let mut w = ControllerTelemetry {
        tick: 42,
        ..ControllerTelemetry::default()
    };
    t.write_to(&mut w);
    assert_eq!(
        (
            w.com_m,
            w.com_vel_m_s,
            w.zmp_desired_m,
            w.zmp_estimated_m,
            w.capture_point_m,
            w.zmp_margin_m
        ),
        (
            [1.0, 2.0],
            [3.0, 4.0],
            [5.0, 6.0],
            [7.0, 8.0],
            [9.0, 10.0],
            11.0
        )
    );
    assert_eq!(w.tick, 42);
}

fn with_controller(section: &str) -> Result<BalanceParams, ConfigError> {
    with_rate_and_controller(1000.0, section)
}

/// The reference robot with the hal at `hal_rate_hz` and `section` as its `[controller]`.
fn with_rate_and_controller(hal_rate_hz: f64, section: &str) -> Result<BalanceParams, ConfigError> {
    let text = keel_robot::REFERENCE_ROBOT_TOML
        .replacen("[controller]\nrate_hz = 1000.0", section, 1)
        .replacen(
            "[hal]\nrate_hz = 1000.0",
            &format!("[hal]\nrate_hz = {hal_rate_hz:?}"),
            1,
        );
    assert_ne!(
        text,
        keel_robot::REFERENCE_ROBOT_TOML,
        "fixture must replace the section"
    );
    BalanceParams::from_robot(&RobotConfig::from_toml(&text, "test.toml").unwrap())
}

#[test]
fn params_default_to_the_documented_values() {
    let p = BalanceParams::from_robot(&RobotConfig::reference()).unwrap();
    assert_eq!(p, BalanceParams::default());
    assert_eq!(
        (p.rate_hz, p.stale_ticks, p.cop_margin_m),
        (1000.0, 3, 0.01)
    );
    assert_eq!(
        (p.q_position, p.q_velocity, p.r_zmp, p.velocity_cutoff_hz),
        (15.0, 1.0, 10.0, 15.0)
    );
    assert_eq!(p.velocity_source, VelocitySource::Filter);
    assert_eq!(
        (p.vertical_model, p.height_filter_hz),
        (crate::vertical::VerticalModel::Measured, 8.0)
    );
    assert!(p.walking.gaits.iter().all(|g| g.com_bob_m == 0.0));
    assert_eq!(
        (
            p.realtime.fifo_priority,
            p.realtime.lock_memory,
            p.realtime.cpu
        ),
        (75, true, None)
    );
    assert_eq!(
        with_controller("[controller]").unwrap(),
        BalanceParams::default()
    );
}

#[test]
fn params_parse_every_field() {
    let p = with_rate_and_controller(
        500.0,
        "[controller]\nrate_hz = 500.0\nq_position = 50.0\nq_velocity = 2.0\nr_zmp = 20.0\nstale_ticks = 5\n\
         velocity_cutoff_hz = 10.0\nvelocity_source = \"joint_velocities\"\ncop_margin_m = 0.01\n\
         rest_offset_m = [0.02, -0.01]\nvertical_model = \"constant\"\nheight_filter_hz = 20.0\n[controller.realtime]\nfifo_priority = 10\ncpu = 1\n[controller.stance_gains.knee]\nkp_nm_per_rad = 300.0\nkd_nm_s_per_rad = 2.0",
    )
    .unwrap();
    assert_eq!(p.rate_hz, 500.0);
    assert_eq!((p.q_position, p.q_velocity, p.r_zmp), (50.0, 2.0, 20.0));
    assert_eq!(
        (p.stale_ticks, p.velocity_cutoff_hz, p.cop_margin_m),
        (5, 10.0, 0.01)
    );
    assert_eq!(p.velocity_source, VelocitySource::JointVelocities);
    assert_eq!(p.rest_offset_m, [0.02, -0.01]);
    assert_eq!(
        (p.vertical_model, p.height_filter_hz),
        (crate::vertical::VerticalModel::Constant, 20.0)
    );
    assert_eq!(
        p.stance_gains.knee,
        PdGains {
            kp_nm_per_rad: 300.0,
            kd_nm_s_per_rad: 2.0
        }
    );
    assert_eq!(p.stance_gains.hip_pitch, StanceGains::default().hip_pitch);
    assert_eq!(
        (
            p.realtime.fifo_priority,
            p.realtime.cpu,
            p.realtime.lock_memory
        ),
        // A given table replaces the default whole: lock_memory falls back to false.
        (10, Some(1), false)
    );
}

#[test]
fn params_errors_name_the_field() {
    let cases = [
        (
            "[controller]\nrate_hz = 1000.0\nq_positon = 1.0",
            "controller",
            "q_positon",
        ),
        (
            "[controller]\nq_position = \"stiff\"",
            "controller.q_position",
            "",
        ),
        (
            "[controller]\nrate_hz = 0.0",
            "controller.rate_hz",
            "must lie in [100, 10000]",
        ),
        (
            // Once reported as a Kalman-gain failure of the observer.
            "[controller]\nrate_hz = 1e9",
            "controller.rate_hz",
            "must lie in [100, 10000]",
        ),
        (
            "[controller]\nrate_hz = 500.0",
            "controller.rate_hz",
            "differs from hal.rate_hz = 1000",
        ),
        ("[controller]\nr_zmp = -1.0", "controller.r_zmp", "positive"),
        (
            "[controller]\nq_position = 0.0",
            "controller.q_position",
            "drifts",
        ),
        (
            "[controller]\nq_velocity = -1.0",
            "controller.q_velocity",
            "≥ 0",
        ),
        (
            "[controller]\nstale_ticks = 0",
            "controller.stale_ticks",
            "≥ 1",
        ),
        (
            "[controller]\n[controller.realtime]\nfifo_priority = 120",
            "controller.realtime.fifo_priority",
            "0..=99",
        ),
        (
            "[controller]\n[controller.realtime]\npriority = 1",
            "controller.realtime",
            "priority",
        ),
        (
            "[controller]\nvelocity_cutoff_hz = 600.0",
            "controller.velocity_cutoff_hz",
            "half",
        ),
        (
            "[controller]\ncop_margin_m = 0.05",
            "controller.cop_margin_m",
            "narrowest",
        ),
        (
            "[controller]\nrest_offset_m = [0.2, 0.0]",
            "controller.rest_offset_m",
            "x must",
        ),
        (
            "[controller]\nrest_offset_m = [0.0, 0.1]",
            "controller.rest_offset_m",
            "between the ankles",
        ),
        (
            "[controller]\nvertical_model = \"guess\"",
            "controller.vertical_model",
            "",
        ),
        (
            "[controller]\nheight_filter_hz = 100.0",
            "controller.height_filter_hz",
            "must lie in [1, 50]",
        ),
        (
            "[controller]\n[[controller.walking.gait]]\nname = \"up\"\nstep_frequency_hz = 1.0\ndouble_support_ratio = 0.2\nstep_height_m = 0.05\nstep_width_m = 0.2\nmax_forward_m_s = 0.2\nmax_backward_m_s = 0.1\nmax_sideways_m_s = 0.0\nmax_acceleration_m_s2 = 0.5\ncom_bob_m = 0.06\n[controller.walking]\ndefault_gait = \"up\"",
            "controller.walking.gait[0].com_bob_m",
            "must lie in [-0.04, 0.04]",
        ),
        (
            "[controller]\nvelocity_source = \"guess\"",
            "controller.velocity_source",
            "",
        ),
        (
            "[controller]\n[controller.stance_gains.knee]\nkp_nm_per_rad = 600.0\nkd_nm_s_per_rad = 1.0",
            "controller.stance_gains.knee.kp_nm_per_rad",
            "AK80-64",
        ),
        (
            "[controller]\n[controller.stance_gains.hip_roll]\nkp_nm_per_rad = 100.0\nkd_nm_s_per_rad = 6.0",
            "controller.stance_gains.hip_roll.kd_nm_s_per_rad",
            "left_hip_roll",
        ),
        (
            "[controller]\n[controller.stance_gains.knee]\nkp_nm_per_rad = 100.0",
            "controller.stance_gains.knee",
            "kd_nm_s_per_rad",
        ),
        (
            "[controller]\n[controller.stance_gains.ankle_pitch]\nkp_nm_per_rad = 1.0\nkd_nm_s_per_rad = 1.0",
            "controller.stance_gains",
            "ankle_pitch",
        ),
    ];
    for (section, field, message) in cases {
        let e = with_controller(section).unwrap_err();
        assert!(e.field.starts_with(field), "{section}: {e}");
        assert!(e.message.contains(message), "{section}: {e}");
        assert_eq!(e.origin, "test.toml");
    }
}

#[test]
fn a_gait_bob_beyond_the_stance_legs_reach_is_an_error_naming_the_gait() {
    // A CoM 4 cm higher leaves 1 cm of the reference leg's reach for the bob (knee bent
    // 0.35 rad: √(2·0.34²·(1 + cos 0.35)) = 0.6696 m, hip 0.66 m above the ankle).
    let mut robot = RobotConfig::reference();
    robot.geometry.com_height_m = 0.84;
    let mut p = BalanceParams::default();
    p.walking.gaits[1].com_bob_m = 0.005;
    p.validate(&robot).unwrap();
    p.walking.gaits[1].com_bob_m = 0.02;
    let e = p.validate(&robot).unwrap_err();
    assert_eq!(e.field, "controller.walking.gait[1].com_bob_m", "{e}");
    assert!(e.message.contains("0.670 m"), "{e}");
}

#[test]
fn controller_gain_is_the_lqr_of_the_exact_lipm_and_stabilises_it() {
    let robot = RobotConfig::reference();
    let params = BalanceParams::default();
    let ctl = BalanceController::new(&robot, &params).unwrap();
    let lipm = Lipm::new(0.8, 9.81, 0.001).unwrap();
    let lqr = dlqr(
        &lipm.a,
        &lipm.b,
        &Matrix2::new(15.0, 0.0, 0.0, 1.0),
        &Matrix1::new(10.0),
    )
    .unwrap();
    assert_eq!(ctl.lqr().k, lqr.k);
    let k = ctl.gain();
    // p = p_rest − K·x with B's negative sign: the CoP moves with the CoM error, by more than it.
    assert!(k[0] < -1.0 && k[1] < 0.0, "{k:?}");
    let closed = lipm.a - lipm.b * lqr.k;
    assert!(closed.complex_eigenvalues().iter().all(|e| e.norm() < 1.0));
    let reach = ctl.reachable_offset_m();
    for (got, want) in reach.iter().zip([-0.07, 0.13, -0.04, 0.04]) {
        assert!((got - want).abs() < 1e-12, "{reach:?}");
    }
}
