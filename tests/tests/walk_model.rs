//! Walking with the controller library driving the plant model directly at 1 kHz, one
//! process, no bus: the footstep logic and the pendulum, without transport timing. (The
//! scenarios in `scenarios.rs` run the same walks through the real processes.)

use ipc_types::{Header, JointCommand, VelocityCommand, gait_name};
use keel_controller::balance::{BalanceController, BalanceParams};
use keel_plant::biped::{BipedModel, PlantParams};
use keel_robot::RobotConfig;

const DT: f64 = 1e-3;

struct Run {
    robot: RobotConfig,
    ctrl: BalanceController,
    plant: BipedModel,
    out: Vec<JointCommand>,
    seq: u64,
    min_margin_walking: f64,
    steps: u32,
    /// The fastest change of a commanded position between ticks, over joints under position
    /// control in both, rad/s (measured on the commands as sent).
    max_rate: f64,
}

impl Run {
    fn new() -> Self {
        let robot = RobotConfig::reference();
        let params = BalanceParams::from_robot(&robot).unwrap();
        let ctrl = BalanceController::new(&robot, &params).unwrap();
        let plant = BipedModel::new(&robot, &PlantParams::default()).unwrap();
        let n = robot.joints.len();
        Self {
            robot,
            ctrl,
            plant,
            out: vec![JointCommand::default(); n],
            seq: 0,
            min_margin_walking: f64::INFINITY,
            steps: 0,
            max_rate: 0.0,
        }
    }

    fn command(&mut self, vx: f64, vy: f64, gait: &str) {
        self.seq += 1;
        self.ctrl.offer_command(&VelocityCommand {
            header: Header {
                seq: self.seq,
                stamp_ns: 0,
            },
            vx_m_s: vx,
            vy_m_s: vy,
            yaw_rate_rad_s: 0.0,
            gait: gait_name(gait).unwrap(),
            source_id: 1,
        });
    }

    /// Runs `seconds`, re-sending the command every 0.1 s when `vx, vy` is given (a teleop).
    fn run(&mut self, seconds: f64, teleop: Option<(f64, f64, &str)>) {
        let n = self.robot.joints.len();
        let ticks = (seconds / DT).round() as usize;
        for k in 0..ticks {
            if let Some((vx, vy, g)) = teleop
                && k % 100 == 0
            {
                self.command(vx, vy, g);
            }
            let mut q = vec![0.0; n];
            let mut qd = vec![0.0; n];
            let mut tau = vec![0.0; n];
            for j in 0..n {
                (q[j], qd[j], tau[j]) = self.plant.joint_reading(j);
            }
            let before = self.out.clone();
            let t = self
                .ctrl
                .tick(&q, &qd, &tau, DT, &mut self.out)
                .unwrap_or_else(|e| panic!("tick at {} s: {e}", self.plant.time_s()));
            if t.walk.walking {
                self.min_margin_walking = self.min_margin_walking.min(t.zmp_margin_m);
            }
            self.steps = t.steps_taken;
            for (a, b) in before.iter().zip(&self.out) {
                if a.kp_nm_per_rad > 0.0 && b.kp_nm_per_rad > 0.0 {
                    let rate = (b.position_rad - a.position_rad).abs() / DT;
                    self.max_rate = self.max_rate.max(rate);
                }
            }
            for j in 0..n {
                self.plant.set_command(j, self.out[j]);
            }
            self.plant.step(DT, [0.0; 2]).unwrap();
            let truth = self.plant.truth();
            assert!(!truth.fell, "fell at {} s: {truth:?}", truth.time_s);
        }
    }
}

#[test]
fn walks_forward_on_command_and_stops_standing() {
    let mut r = Run::new();
    r.run(1.0, None);
    r.run(4.0, Some((0.3, 0.0, "walk")));
    let (x0, s0) = (r.plant.truth().com_m[0], r.steps);
    r.run(4.0, Some((0.3, 0.0, "walk")));
    let t = r.plant.truth();
    let steady = (t.com_m[0] - x0) / 4.0;
    // Five steps in the last 4 s (1.25 Hz) at the commanded speed within 5 %.
    assert_eq!(r.steps - s0, 5);
    assert!((steady - 0.3).abs() < 0.015, "{steady} m/s");
    eprintln!(
        "after 8 s at 0.3 m/s: {:?}, steps {}; last 4 s: {} m/s, {} steps; min margin {}",
        t.com_m,
        r.steps,
        (t.com_m[0] - x0) / 4.0,
        r.steps - s0,
        r.min_margin_walking
    );
    r.run(4.0, None);
    let t = r.plant.truth();
    eprintln!(
        "stopped: {:?} v {:?}, steps {}",
        t.com_m, t.com_vel_m_s, r.steps
    );
    assert!(
        t.com_vel_m_s[0].hypot(t.com_vel_m_s[1]) < 0.05,
        "still moving: {t:?}"
    );
    assert!(
        r.min_margin_walking > 0.0,
        "the ZMP left the support polygon"
    );
}

#[test]
fn gait_changes_while_walking_keep_commanded_joint_rates_within_the_bound() {
    // walk → fast → slow → walk, each for 3 s, without stopping: on the commands as sent, no
    // joint under position control moves faster than `walking.max_command_rate_rad_s`.
    let mut r = Run::new();
    let bound = r.ctrl.params().walking.max_command_rate_rad_s;
    r.run(1.0, None);
    for gait in ["walk", "fast", "slow", "walk"] {
        r.run(3.0, Some((0.2, 0.0, gait)));
    }
    r.run(3.0, None);
    assert!(
        r.max_rate <= bound + 1e-9,
        "a command moved at {} rad/s (bound {bound})",
        r.max_rate
    );
    assert!(r.steps >= 12, "{} steps", r.steps);
    assert!(
        r.min_margin_walking > 0.0,
        "the ZMP left the support polygon"
    );
}
