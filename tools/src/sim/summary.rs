//! The report of one `keel sim` run: what it did, from the plant's ground truth, the
//! controller's telemetry and the hal's counters, as JSON or as a human summary.

use super::monitor::{LockstepBreakdown, Monitor};
use super::{Setup, SimArgs};
use crate::report::{self, Percentiles};
use anyhow::Context;
use serde::Serialize;

/// The JSON report.
#[derive(Debug, Serialize)]
pub struct SimReport {
    /// The robot fell.
    pub fell: bool,
    /// Simulated time of the fall, s.
    pub fell_at_s: Option<f64>,
    /// Simulated time reached, s.
    pub sim_time_s: f64,
    /// Wall time of the run (children started to stopped), s.
    pub wall_time_s: f64,
    /// Clock: "lockstep" or "realtime".
    pub clock: &'static str,
    /// Controller ticks.
    pub ticks: u64,
    /// Controller overruns.
    pub overruns: u64,
    /// Controller ticks held on stale data.
    pub stale_ticks: u64,
    /// Controller wake-up latency, µs.
    pub wakeup_latency_us: Percentiles,
    /// Controller compute time, µs.
    pub compute_us: Percentiles,
    #[serde(flatten)]
    /// Trajectory metrics.
    pub trajectory: report::Trajectory,
    /// CAN frames sent by the hal.
    pub frames_tx: u64,
    /// Replies accepted by the hal.
    pub frames_rx: u64,
    /// Malformed frames dropped by the hal.
    pub frames_malformed: u64,
    /// Frames from unknown ids dropped by the hal.
    pub frames_unknown: u64,
    /// Missing replies at cycle deadlines.
    pub stale_replies: u64,
    /// Watchdog trips.
    pub watchdog_trips: u64,
    /// Times a silent joint made the hal damp every joint.
    pub joint_loss_trips: u64,
    /// Replies the hal found implausible (a position far outside the limits or a jump no motor
    /// makes, or a torque beyond the motor's range).
    pub implausible_replies: u64,
    /// Times the hal gave up on a driver (disobeying or implausible replies in a row).
    pub driver_faults: u64,
    /// Send attempts the buses refused (e.g. an interface down).
    pub send_errors: u64,
    /// Bus back-end: "shm" or "socketcan".
    pub bus: &'static str,
    /// Telemetry samples the monitor saw (of `ticks`).
    pub telemetry_samples: u64,
    /// Truth samples the monitor saw.
    pub truth_samples: u64,
    /// Telemetry and truth samples the monitor missed (it fell a whole ring behind).
    pub monitor_lost_samples: u64,
    /// Balance law the controller ran: "lqr" or "mpc".
    pub controller: String,
    /// The controller ended the run in Fault (stopped commanding for 0.2 s of simulated time):
    /// it could not make sense of the robot's state. Counts as a failure like a fall.
    pub controller_fault: bool,
    /// What the controller's last fault was (the check and the joint or leg it names).
    pub controller_fault_reason: Option<String>,
    /// Steps the controller completed (walking and capture steps).
    pub steps_taken: u32,
    /// CoM at the end, x and y (plant truth), m.
    pub final_com_m: [f64; 2],
    /// Pelvis heading at the end (plant truth), rad.
    pub final_yaw_rad: f64,
    /// Ground path length of the CoM (plant truth, averaged over 1 s windows so that the sway
    /// of each step does not count), m.
    pub distance_m: f64,
    /// Largest distance of the CoM from where it started (plant truth), m: a circle's diameter.
    pub farthest_from_start_m: f64,
    /// The controller's heading estimate at the end (its robot state), rad: compare with
    /// `final_yaw_rad`.
    pub heading_estimate_rad: f64,
    /// Largest difference between a step as it landed (plant truth, landed ankle less the
    /// standing ankle) and as the controller planned it, m; `None` without steps.
    pub max_foot_placement_error_m: Option<f64>,
    /// The fastest change of a commanded joint position any tick asked for, before the
    /// controller's bound (`walking.max_command_rate_rad_s`), rad/s.
    pub max_command_rate_rad_s: f64,
    /// Position commands that bound limited.
    pub command_rate_limited: u64,
    /// `distance_m` over the simulated time, m/s.
    pub mean_speed_m_s: f64,
    /// Velocity commands the controller clamped to its limits.
    pub commands_clamped: u64,
    /// CoM speed at the end (plant truth), m/s.
    pub final_speed_m_s: f64,
    /// The controller was still walking (stepping on command) at the end.
    pub walking_at_end: bool,
    /// Feet that left the ground (plant truth).
    pub lift_offs: u32,
    /// Feet that landed (plant truth).
    pub touchdowns: u32,
    /// Time of the last touchdown, s.
    pub last_touchdown_s: Option<f64>,
    /// Largest CoM distance from rest from 1 s after the last touchdown to the end, m.
    pub com_error_after_touchdown_m: Option<f64>,
    /// Observer force estimate averaged over the last 0.5 s, N.
    pub observer_force_n: [f64; 2],
    /// MPC solves seen by the tick thread.
    pub mpc_solves: u64,
    /// MPC solves that returned no usable plan.
    pub mpc_failures: u64,
    /// Ticks that fell back to the LQR for want of a usable plan.
    pub mpc_fallback_ticks: u64,
    /// MPC solves per simulated second, Hz.
    pub mpc_rate_hz: f64,
    /// Wall time per MPC solve, µs.
    pub mpc_solve_us: Percentiles,
    /// Status code of the last MPC solve (telemetry `mpc_status`).
    pub mpc_last_status: u32,
    /// Lockstep waits that ran into a wall-clock guard (a peer stopped taking part); 0 in a
    /// healthy run.
    pub lockstep_stalls: u64,
    /// Lockstep frames the hal announced that never reached the plant; 0 in a healthy run.
    pub lockstep_lost_frames: u64,
    /// Lockstep: where a tick's wall time goes (mean per tick, µs).
    pub lockstep_breakdown_us: Option<LockstepBreakdown>,
    /// The CPU the daemons were pinned to.
    pub cpu: Option<usize>,
    /// The shared-memory instance the run used (what `keel stat --instance` attaches to).
    pub instance: String,
    /// With `--record`: what the MCAP file holds.
    pub recording: Option<crate::record::RecordSummary>,
}

impl SimReport {
    /// The report of a finished run.
    pub(super) fn new(
        setup: &Setup,
        args: &SimArgs,
        m: &Monitor,
        wall_s: f64,
        cpu: Option<usize>,
        state: &ipc_types::RobotState,
    ) -> anyhow::Result<Self> {
        let distance_m = path_length_1s(&m.points);
        let truth = m
            .last_truth
            .context("the plant published no ground truth")?;
        let tel = m.last_tel.unwrap_or_default();
        let counters = m.hal_counters;
        let fault =
            ipc_types::ControllerMode::from_u32(tel.mode) == ipc_types::ControllerMode::Fault;
        Ok(Self {
            fell: truth.fell != 0,
            fell_at_s: (truth.fell != 0).then_some(truth.fell_at_s),
            sim_time_s: truth.sim_time_s,
            wall_time_s: wall_s,
            clock: if args.lockstep {
                "lockstep"
            } else {
                "realtime"
            },
            ticks: tel.tick,
            overruns: tel.overruns,
            stale_ticks: tel.stale_ticks,
            wakeup_latency_us: m.wakeup(),
            compute_us: m.compute(),
            trajectory: report::trajectory(&m.points, &setup.pushes),
            frames_tx: counters.frames_tx,
            frames_rx: counters.frames_rx,
            frames_malformed: counters.frames_malformed,
            frames_unknown: counters.frames_unknown,
            stale_replies: counters.stale_replies,
            watchdog_trips: counters.watchdog_trips,
            joint_loss_trips: counters.joint_loss_trips,
            implausible_replies: counters.implausible_replies,
            driver_faults: counters.driver_faults,
            send_errors: counters.send_errors,
            bus: setup.bus_name,
            telemetry_samples: m.n_tel,
            truth_samples: m.n_truth,
            monitor_lost_samples: m.lost,
            controller: setup.controller.kind.name().to_string(),
            controller_fault: fault && truth.fell == 0,
            controller_fault_reason: fault_reason(&setup.robot, tel.fault, tel.fault_joint),
            steps_taken: tel.steps_taken,
            final_com_m: [truth.com_m[0], truth.com_m[1]],
            final_yaw_rad: truth.yaw_rad,
            distance_m,
            farthest_from_start_m: farthest_from_start(&m.points),
            heading_estimate_rad: state.heading_rad,
            max_foot_placement_error_m: m.max_foot_placement_error_m(setup.rate_hz),
            max_command_rate_rad_s: m.max_command_rate_rad_s,
            command_rate_limited: tel.command_rate_limited,
            mean_speed_m_s: if truth.sim_time_s > 0.0 {
                distance_m / truth.sim_time_s
            } else {
                0.0
            },
            commands_clamped: state.commands_clamped,
            final_speed_m_s: truth.com_vel_m_s[0].hypot(truth.com_vel_m_s[1]),
            walking_at_end: state.walking != 0,
            lift_offs: m.lift_offs,
            touchdowns: m.touchdowns,
            last_touchdown_s: m.last_touchdown_s,
            com_error_after_touchdown_m: m.last_touchdown_s.map(|td| m.com_error_after(td + 1.0)),
            observer_force_n: m.mean_force_n((0.5 * setup.rate_hz).round() as usize),
            mpc_solves: tel.mpc_solves,
            mpc_failures: tel.mpc_failures,
            mpc_fallback_ticks: tel.mpc_fallback_ticks,
            mpc_rate_hz: if truth.sim_time_s > 0.0 {
                tel.mpc_solves as f64 / truth.sim_time_s
            } else {
                0.0
            },
            mpc_solve_us: m.mpc_solve(),
            mpc_last_status: tel.mpc_status,
            lockstep_stalls: counters.lockstep_stalls,
            lockstep_lost_frames: truth.lockstep_lost_frames,
            lockstep_breakdown_us: args.lockstep.then(|| m.breakdown(wall_s)),
            cpu,
            instance: setup.instance.clone(),
            recording: None,
        })
    }
}

/// Path length of the CoM through the means of consecutive 1 s windows (plus the ends), m.
/// Largest distance of any point from the first, m.
fn farthest_from_start(points: &[crate::report::TruthPoint]) -> f64 {
    let Some(first) = points.first() else {
        return 0.0;
    };
    points
        .iter()
        .map(|p| (p.com[0] - first.com[0]).hypot(p.com[1] - first.com[1]))
        .fold(0.0, f64::max)
}

fn path_length_1s(points: &[crate::report::TruthPoint]) -> f64 {
    let Some(first) = points.first() else {
        return 0.0;
    };
    let mut anchors = vec![first.com];
    let (mut sum, mut n, mut window_end) = ([0.0; 2], 0.0, first.t + 1.0);
    for p in points {
        if p.t >= window_end && n > 0.0 {
            anchors.push([sum[0] / n, sum[1] / n]);
            (sum, n) = ([0.0; 2], 0.0);
            window_end += 1.0;
        }
        sum = [sum[0] + p.com[0], sum[1] + p.com[1]];
        n += 1.0;
    }
    anchors.push(points[points.len() - 1].com);
    anchors
        .windows(2)
        .map(|w| (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]))
        .sum()
}

/// A fault code from telemetry in words, naming the joint or leg.
fn fault_reason(robot: &keel_robot::RobotConfig, code: u32, joint: u32) -> Option<String> {
    use ipc_types::FaultCode as F;
    let name = |j: u32| {
        robot
            .joints
            .get(j as usize)
            .map_or(format!("joint {j}"), |j| format!("joint `{}`", j.name))
    };
    let leg = if joint == 0 { "left" } else { "right" };
    Some(match F::from_u32(code) {
        Some(F::None) => return None,
        Some(F::TooFewJoints) => "the joint state has fewer joints than the robot".into(),
        Some(F::BadPeriod) => "the tick period is not a positive number".into(),
        Some(F::NonFinitePosition) => format!("non-finite position of {}", name(joint)),
        Some(F::NonFiniteVelocity) => format!("non-finite velocity of {}", name(joint)),
        Some(F::NonFiniteTorque) => format!("non-finite torque of {}", name(joint)),
        Some(F::PostureUnreachable) => {
            format!("the {leg} leg cannot hold the pelvis upright over its foot")
        }
        Some(F::NotStanding) => {
            "the robot does not stand: its CoM leans beyond start_lean_deg over its support".into()
        }
        None => format!("unknown fault code {code}"),
    })
}

/// Prints the human summary of a run.
pub fn print(r: &SimReport) {
    let t = &r.trajectory;
    println!(
        "keel sim: {:.2} s simulated in {:.2} s wall ({}, bus {})",
        r.sim_time_s, r.wall_time_s, r.clock, r.bus
    );
    match r.fell_at_s {
        Some(at) => println!("  FELL at {at:.2} s"),
        None if r.controller_fault => println!(
            "  CONTROLLER FAULT: it stopped commanding ({})",
            r.controller_fault_reason
                .as_deref()
                .unwrap_or("no reason reported")
        ),
        None => println!("  stood: no fall"),
    }
    println!(
        "  CoM error max {:.1} mm, ZMP margin min {:.1} mm, steady-state error {:.1} mm",
        t.com_error_max_m * 1e3,
        t.zmp_margin_min_m * 1e3,
        t.steady_state_error_m * 1e3
    );
    match t.recovery_time_s {
        Some(rt) => println!(
            "  after the last push: excursion {:.1} mm, overshoot {:.1} mm, back within {:.1} mm in {rt:.2} s",
            t.max_excursion_m * 1e3,
            t.overshoot_m * 1e3,
            t.recovery_band_m * 1e3
        ),
        None if t.max_excursion_m > 0.0 => println!(
            "  after the last push: excursion {:.1} mm, NOT back within {:.1} mm",
            t.max_excursion_m * 1e3,
            t.recovery_band_m * 1e3
        ),
        None => {}
    }
    println!(
        "  controller: {} ticks, {} overruns, {} stale; wake-up p50/p99/max {:.0}/{:.0}/{:.0} µs, compute {:.0}/{:.0}/{:.0} µs",
        r.ticks,
        r.overruns,
        r.stale_ticks,
        r.wakeup_latency_us.p50,
        r.wakeup_latency_us.p99,
        r.wakeup_latency_us.max,
        r.compute_us.p50,
        r.compute_us.p99,
        r.compute_us.max
    );
    println!(
        "  balance: {} controller, {} capture steps, {} touchdowns, observer force {:+.1} {:+.1} N",
        r.controller, r.steps_taken, r.touchdowns, r.observer_force_n[0], r.observer_force_n[1]
    );
    if r.mpc_solves > 0 {
        println!(
            "  mpc: {} solves ({:.0} Hz), {} failed, {} fallback ticks; solve p50/p99/max {:.0}/{:.0}/{:.0} µs",
            r.mpc_solves,
            r.mpc_rate_hz,
            r.mpc_failures,
            r.mpc_fallback_ticks,
            r.mpc_solve_us.p50,
            r.mpc_solve_us.p99,
            r.mpc_solve_us.max
        );
    }
    println!(
        "  hal: {} frames tx, {} rx, {} malformed, {} unknown, {} stale replies, {} watchdog trips",
        r.frames_tx,
        r.frames_rx,
        r.frames_malformed,
        r.frames_unknown,
        r.stale_replies,
        r.watchdog_trips
    );
    if let Some(b) = &r.lockstep_breakdown_us {
        println!(
            "  lockstep: {:.1} µs per tick: hal→plant {:.1}, plant {:.1}, plant→hal {:.1}, hal publish {:.1}, hal→controller {:.1}, controller {:.1}, controller→hal {:.1}, hal send {:.1}; {} stalls, {} lost frames",
            b.wall_per_tick_us,
            b.hal_to_plant_us,
            b.plant_us,
            b.plant_to_hal_us,
            b.hal_publish_us,
            b.hal_to_controller_us,
            b.controller_us,
            b.controller_to_hal_us,
            b.hal_send_us,
            r.lockstep_stalls,
            r.lockstep_lost_frames
        );
    }
}
