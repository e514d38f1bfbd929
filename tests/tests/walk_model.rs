//! Walking with the controller library driving the plant model directly at 1 kHz, one
//! process, no bus: the footstep logic and the pendulum, without transport timing. (The
//! scenarios in `scenarios.rs` run the same walks through the real processes.)

use ipc_types::{Header, JointCommand, VelocityCommand, gait_name};
use keel_controller::balance::{BalanceController, BalanceParams};
use keel_controller::mpc::{Mpc, MpcPlan};
use keel_controller::vertical::VerticalModel;
use keel_controller::walk::WalkPlanner;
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
    /// With `planner = "mpc"`: the walking MPC, solved in line every 10 ticks (as the MPC
    /// thread does in lockstep), its newest plan, and what its knots showed.
    mpc: Option<Mpc>,
    plan: Option<MpcPlan>,
    knots: KnotCheck,
    vertical: VerticalCheck,
}

/// How well the controller's CoP and its view of the vertical motion match the plant's truth,
/// over the walking ticks. CoPs are compared relative to the CoM (the controller's odometry
/// frame and the plant's world need not coincide).
#[derive(Debug, Default)]
struct VerticalCheck {
    ticks: u32,
    /// Σ|commanded CoP − CoP the plant produced|², m².
    cop_err2: f64,
    /// Σ|estimated ZMP − CoP the plant produced|², m².
    zmp_err2: f64,
    /// Σ(estimated z̈ − true z̈)², (m/s²)².
    zdd_err2: f64,
    /// Σ(true z̈)², (m/s²)².
    zdd2: f64,
    /// Σ(estimated height − true height)², m².
    z_err2: f64,
    /// Σ|observer force|², N² (no force acts on the plant).
    force2: f64,
    /// The same over single-support ticks at least 0.15 s after lift-off (away from the
    /// odometry's touchdown and lift-off transients), and how many.
    settled_force2: f64,
    settled_ticks: u32,
    /// When the current single support started, s.
    lift_off_s: Option<f64>,
    /// Highest and lowest true CoM height while walking, m.
    z_range: Option<(f64, f64)>,
}

impl VerticalCheck {
    fn rms(sum: f64, n: u32) -> f64 {
        (sum / f64::from(n.max(1))).sqrt()
    }
    fn cop_rms_m(&self) -> f64 {
        Self::rms(self.cop_err2, self.ticks)
    }
    fn zmp_rms_m(&self) -> f64 {
        Self::rms(self.zmp_err2, self.ticks)
    }
}

/// The walking MPC's plans checked knot by knot against the polygons they were given.
#[derive(Debug, Default)]
struct KnotCheck {
    /// Walking plans solved, valid ones, knots checked.
    walking_solves: u32,
    valid: u32,
    knots: u32,
    /// Distance of the worst planned ZMP outside its knot's polygon shrunk by the margin, m
    /// (positive: outside).
    worst_outside_m: f64,
    /// Knots with single-support polygons (the plans did cross single support).
    single_support_knots: u32,
    /// Ticks that tracked a walking plan.
    tracked_ticks: u32,
}

impl Run {
    fn new() -> Self {
        Self::with_planner(WalkPlanner::CapturePoint)
    }

    fn with_planner(planner: WalkPlanner) -> Self {
        let robot = RobotConfig::reference();
        let mut params = BalanceParams::from_robot(&robot).unwrap();
        params.walking.planner = planner;
        Self::with_params(robot, params)
    }

    fn with_params(robot: RobotConfig, params: BalanceParams) -> Self {
        let planner = params.walking.planner;
        let ctrl = BalanceController::new(&robot, &params).unwrap();
        let g = &robot.geometry;
        let mpc = (planner == WalkPlanner::Mpc).then(|| {
            let walk = params.walking.mpc.apply(&params.mpc);
            Mpc::new(&walk, g.com_height_m, g.gravity_m_s2, g.mass_kg).unwrap()
        });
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
            mpc,
            plan: None,
            knots: KnotCheck::default(),
            vertical: VerticalCheck::default(),
        }
    }

    /// 1 s standing, then 8 s at 0.3 m/s: the mean speed over the last 4 s (plant truth) and
    /// the steps taken in them.
    fn walk_8_s(&mut self) -> (f64, u32) {
        self.run(1.0, None);
        self.run(4.0, Some((0.3, 0.0, "walk")));
        let (x0, s0) = (self.plant.truth().com_m[0], self.steps);
        self.run(4.0, Some((0.3, 0.0, "walk")));
        ((self.plant.truth().com_m[0] - x0) / 4.0, self.steps - s0)
    }

    /// Solves the MPC problem of the last tick and checks every knot of a walking plan: the
    /// planned ZMP inside that knot's polygon less the MPC's margin.
    fn solve_mpc(&mut self) {
        let Some(mpc) = self.mpc.as_mut() else {
            return;
        };
        let input = self.ctrl.mpc_input();
        let plan = mpc.solve(&input);
        if input.walking {
            let k = &mut self.knots;
            k.walking_solves += 1;
            if plan.valid {
                k.valid += 1;
                let margin = self.ctrl.params().mpc.zmp_margin_m;
                for (i, step) in input.steps[..plan.steps].iter().enumerate() {
                    let z = plan.zmp[i + 1];
                    let outside = step.edges[..step.edge_count]
                        .iter()
                        .map(|e| e.normal[0] * z[0] + e.normal[1] * z[1] - (e.offset_m - margin))
                        .fold(f64::NEG_INFINITY, f64::max);
                    k.worst_outside_m = k.worst_outside_m.max(outside);
                    k.knots += 1;
                    k.single_support_knots += u32::from(step.edge_count == 4);
                }
            }
        }
        self.plan = Some(plan);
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
                .tick_with_plan(&q, &qd, &tau, DT, self.plan.as_ref(), &mut self.out)
                .unwrap_or_else(|e| panic!("tick at {} s: {e}", self.plant.time_s()));
            self.knots.tracked_ticks += u32::from(t.used_plan && t.walk.walking);
            if k % 10 == 9 {
                self.solve_mpc();
            }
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
            if t.walk.walking {
                // The CoP this tick's commands produced, and what the controller said of it.
                let v = &mut self.vertical;
                let rel = |p: [f64; 2], c: [f64; 2]| [p[0] - c[0], p[1] - c[1]];
                let cop = rel(truth.cop_m, [truth.com_m[0], truth.com_m[1]]);
                let err2 = |p: [f64; 2]| {
                    let e = rel(p, t.com_m);
                    (e[0] - cop[0]).powi(2) + (e[1] - cop[1]).powi(2)
                };
                v.ticks += 1;
                v.cop_err2 += err2(t.zmp_desired_m);
                v.zmp_err2 += err2(t.zmp_estimated_m);
                v.zdd_err2 += (t.com_acc_z_m_s2 - truth.com_acc_z_m_s2).powi(2);
                v.zdd2 += truth.com_acc_z_m_s2.powi(2);
                v.z_err2 += (t.com_height_m - truth.com_m[2]).powi(2);
                let f2 = t.observer_force_n[0].powi(2) + t.observer_force_n[1].powi(2);
                v.force2 += f2;
                if t.phase == keel_controller::balance::Phase::Step {
                    let since = *v.lift_off_s.get_or_insert(truth.time_s);
                    if truth.time_s - since > 0.15 {
                        v.settled_force2 += f2;
                        v.settled_ticks += 1;
                    }
                } else {
                    v.lift_off_s = None;
                }
                let z = truth.com_m[2];
                v.z_range = Some(v.z_range.map_or((z, z), |(lo, hi)| (lo.min(z), hi.max(z))));
            }
        }
    }
}

#[test]
fn walks_forward_on_command_and_stops_standing() {
    let mut r = Run::new();
    let (steady, steps) = r.walk_8_s();
    let t = r.plant.truth();
    // Five steps in the last 4 s (1.25 Hz) at the commanded speed within 5 %.
    assert_eq!(steps, 5);
    assert!((steady - 0.3).abs() < 0.015, "{steady} m/s");
    eprintln!(
        "after 8 s at 0.3 m/s: {:?}, steps {}; last 4 s: {steady} m/s, {steps} steps; min margin {}",
        t.com_m, r.steps, r.min_margin_walking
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

/// 4 s walk at 0.3 m/s from standing, 4 s more, then a stop, with `planner`: no fall (checked
/// every tick), the speed of the second 4 s within 10 %, standing at the end. (In this window
/// the learnt speed correction has not settled with these planners: measured +9.7 % with the
/// preview, +6.9 % with the MPC, where the capture-point rule is within 5 %
/// (`walks_forward_on_command_and_stops_standing`); over the 10 m walk through the real
/// processes all three end within 2 % of the distance, `walking.rs`.)
fn walks_with(planner: WalkPlanner) -> Run {
    let mut r = Run::with_planner(planner);
    let (steady, steps) = r.walk_8_s();
    let t = r.plant.truth();
    eprintln!(
        "{planner:?}: last 4 s {steady} m/s, {steps} steps, y {}, least estimated ZMP margin {} m",
        t.com_m[1], r.min_margin_walking
    );
    assert!((steady - 0.3).abs() < 0.03, "{planner:?}: {steady} m/s");
    r.run(4.0, None);
    let t = r.plant.truth();
    assert!(
        t.com_vel_m_s[0].hypot(t.com_vel_m_s[1]) < 0.05,
        "{planner:?}: still moving: {t:?}"
    );
    r
}

#[test]
fn the_preview_planner_walks_near_the_commanded_speed_and_stops() {
    walks_with(WalkPlanner::Preview);
}

#[test]
fn the_walking_mpc_keeps_every_planned_zmp_inside_its_knots_polygon() {
    let r = walks_with(WalkPlanner::Mpc);
    let k = &r.knots;
    eprintln!("{k:?}");
    // About 100 walking problems a second for 8 s; all but 1 % solved (measured: 7 of 882
    // failed, the tick then keeps the capture-point law for those 10 ms), single support in
    // them, and the tick tracked their plans.
    assert!(k.walking_solves > 700, "{k:?}");
    assert!(k.valid * 100 >= k.walking_solves * 99, "{k:?}");
    assert!(k.single_support_knots > k.knots / 4, "{k:?}");
    assert!(k.tracked_ticks > 7000, "{k:?}");
    assert!(k.worst_outside_m <= 1e-6, "{k:?}");
}

/// A walk whose CoM rises `bob_m` at every mid-stance, 1 s standing then 8 s at 0.3 m/s, with
/// the controller modelling the vertical motion as `model`.
fn bobbing_walk(bob_m: f64, model: VerticalModel) -> Run {
    let robot = RobotConfig::reference();
    let mut params = BalanceParams::from_robot(&robot).unwrap();
    for g in &mut params.walking.gaits {
        g.com_bob_m = bob_m;
    }
    params.vertical_model = model;
    let mut r = Run::with_params(robot, params);
    let (steady, _) = r.walk_8_s();
    let v = &r.vertical;
    eprintln!(
        "bob {bob_m} m, {model:?}: {steady:.3} m/s, CoP error {:.2} mm, ZMP estimate error {:.2} mm, \
         z error {:.2} mm, z̈ error {:.3} of {:.3} m/s² rms, true height {:?}, least margin {:.4} m, phantom force {:.2} N rms, settled {:.2} N rms",
        v.cop_rms_m() * 1e3,
        v.zmp_rms_m() * 1e3,
        VerticalCheck::rms(v.z_err2, v.ticks) * 1e3,
        VerticalCheck::rms(v.zdd_err2, v.ticks),
        VerticalCheck::rms(v.zdd2, v.ticks),
        v.z_range,
        r.min_margin_walking,
        VerticalCheck::rms(v.force2, v.ticks),
        VerticalCheck::rms(v.settled_force2, v.settled_ticks),
    );
    r
}

/// The walking CoM rising 3 cm at every mid-stance (the plant integrates the variable-height
/// pendulum, `ω² = (g + z̈)/z`, and its feet carry `m(g + z̈)`). No force acts on the plant, so
/// whatever force the disturbance observer reports is the controller's model error: measured
/// 5.71 N rms over the walking ticks with the constant-height model, 3.09 N with the measured
/// one (5.28 and 1.53 N over single support away from the contact changes), 0.36 N on a level
/// walk (35–39 N before the odometry measured double support from the anchor foot).
#[test]
fn a_walk_whose_com_rises_and_falls_is_tracked_better_by_the_measured_vertical_model() {
    let measured = bobbing_walk(0.03, VerticalModel::Measured);
    let constant = bobbing_walk(0.03, VerticalModel::Constant);
    let flat = bobbing_walk(0.0, VerticalModel::Measured);
    let total = |r: &Run| VerticalCheck::rms(r.vertical.force2, r.vertical.ticks);
    let settled = |r: &Run| VerticalCheck::rms(r.vertical.settled_force2, r.vertical.settled_ticks);
    let (lo, hi) = measured.vertical.z_range.unwrap();
    assert!(hi - lo > 0.025, "the CoM did not rise: {lo}..{hi} m");
    let (lo, hi) = flat.vertical.z_range.unwrap();
    assert!(hi - lo < 0.002, "the level walk bobbed: {lo}..{hi} m");
    let z_rms = VerticalCheck::rms(measured.vertical.z_err2, measured.vertical.ticks);
    assert!(z_rms < 5e-4, "height estimate off by {z_rms} m rms");
    assert!(total(&flat) < 1.0, "a level walk shows {} N", total(&flat));
    assert!(
        total(&constant) > 1.5 * total(&measured) && settled(&constant) > 2.5 * settled(&measured),
        "constant {} N ({} settled), measured {} N ({} settled)",
        total(&constant),
        settled(&constant),
        total(&measured),
        settled(&measured)
    );
    for r in [&measured, &constant] {
        assert!(
            r.min_margin_walking > 0.0,
            "the ZMP left the support polygon"
        );
    }
}
