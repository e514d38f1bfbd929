//! The controller process: a fixed-rate loop on absolute `CLOCK_MONOTONIC` deadlines (or, in
//! lockstep, one tick per joint-state sample), publishing joint commands and telemetry every tick.
//!
//! Per tick it records wake-up latency and compute time and counts overruns. A joint state that
//! stops arriving or reports stale joints makes the loop hold its last command and report, rather
//! than act on old data; the hal's watchdog takes over if the controller itself goes silent.
//!
//! With `kind = "mpc"` or `walking.planner = "mpc"` a second thread solves the MPC (a solve takes tens of microseconds to
//! milliseconds, and clarabel, when chosen, allocates in `solve()`, so it never runs on the tick
//! thread). The tick thread hands it the current problem every `rate_hz / mpc.rate_hz` ticks
//! and reads back the newest plan through two triple buffers
//! (`triple_buffer`: wait-free, no allocation after creation, no lock). In real time the tick never
//! waits for the solver: it tracks the newest plan that is not older than `mpc.max_plan_age_s`
//! and falls back to the LQR otherwise (counted). In lockstep the loop, outside the tick, waits
//! for the plan of the problem it just handed over, so that runs stay deterministic however fast
//! the host is.

use crate::balance::{BalanceController, BalanceParams, ControllerKind};
use crate::mpc::{Mpc, MpcInput, MpcPlan, MpcStatus};
use crate::walk::WalkPlanner;
use ipc_types::ring::ShmRing;
use ipc_types::services as svc;
use ipc_types::{
    CommandAck, ControllerMode, ControllerTelemetry, Header, JointCommandSample, JointStateSample,
    JointStatus, MAX_JOINTS, RobotState, VelocityCommand,
};
use keel_robot::RobotConfig;

pub use keel_daemon::{Clock, Options};

/// Error of [`run`].
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// Config.
    #[error(transparent)]
    Config(#[from] keel_robot::ConfigError),
    /// The balance controller cannot be built for this robot.
    #[error(transparent)]
    Balance(#[from] crate::balance::BalanceError),
    /// iceoryx2.
    #[error(transparent)]
    Ipc(#[from] svc::IpcError),
    /// The telemetry ring.
    #[error(transparent)]
    Ring(#[from] ipc_types::ring::RingError),
    /// The MPC cannot be built.
    #[error("MPC: {0}")]
    Mpc(#[from] crate::mpc::MpcError),
    /// The MPC or the command thread could not be started.
    #[error("starting a thread: {0}")]
    Thread(std::io::Error),
    /// `[controller.realtime] required = true` and the real-time settings were refused.
    #[error(transparent)]
    Realtime(#[from] keel_daemon::RealtimeError),
    /// The hal runs another robot description.
    #[error(
        "the hal runs another robot description (fingerprint {hal:08x}, this controller's {own:08x}): controller and hal must be started with the same robot config; refusing to command"
    )]
    ForeignHal {
        /// The hal's fingerprint.
        hal: u32,
        /// This controller's.
        own: u32,
    },
}

/// A problem handed to the MPC thread.
#[derive(Debug, Clone, Copy, Default)]
pub struct MpcRequest {
    /// Request number, from 1.
    pub seq: u64,
    /// The problem.
    pub input: MpcInput,
}

/// A plan handed back, with the request it answers.
#[derive(Debug, Clone, Copy)]
pub struct MpcReply {
    /// The request's `seq` (0: no plan yet).
    pub seq: u64,
    /// The plan.
    pub plan: MpcPlan,
    /// Wall time of the solve, ns.
    pub wall_ns: u64,
}

impl Default for MpcReply {
    fn default() -> Self {
        Self {
            seq: 0,
            plan: MpcPlan::invalid(0.0, MpcStatus::Other),
            wall_ns: 0,
        }
    }
}

/// The tick thread's ends of the MPC hand-off.
pub struct MpcLink {
    requests: triple_buffer::Input<MpcRequest>,
    replies: triple_buffer::Output<MpcReply>,
    decimation: u64,
    next_seq: u64,
    last_reply_seq: u64,
    /// Replies to requests before this one belong to a controller since re-armed: not used.
    first_valid_seq: u64,
    /// The MPC thread, woken after each request.
    worker: Option<std::thread::Thread>,
}

/// The MPC thread's ends of the hand-off.
pub struct MpcWorker {
    requests: triple_buffer::Output<MpcRequest>,
    replies: triple_buffer::Input<MpcReply>,
    mpc: Mpc,
    /// The walking MPC (`walking.planner = "mpc"`: the walking weights), for walking problems.
    walk_mpc: Option<Mpc>,
    last_seq: u64,
    /// The thread that built the link (the tick thread), woken after each reply.
    tick_thread: std::thread::Thread,
}

/// Builds the MPC (allocating) and the hand-off between the tick and the MPC thread. Call it on
/// the tick thread: the worker wakes the calling thread after each reply. Wake-ups are
/// `std::thread::unpark` (an atomic and at most one futex wake: no allocation, no lock), so
/// neither side spins: on a shared core a spinning waiter at a higher real-time priority would
/// never let the solver run.
pub fn mpc_link(
    robot: &RobotConfig,
    params: &BalanceParams,
) -> Result<(MpcLink, MpcWorker), crate::mpc::MpcError> {
    let g = &robot.geometry;
    let mpc = Mpc::new(&params.mpc, g.com_height_m, g.gravity_m_s2, g.mass_kg)?;
    let walk_mpc = match params.walking.planner {
        WalkPlanner::Mpc => {
            let walk = params.walking.mpc.apply(&params.mpc);
            Some(Mpc::new(&walk, g.com_height_m, g.gravity_m_s2, g.mass_kg)?)
        }
        _ => None,
    };
    let (req_in, req_out) = triple_buffer::triple_buffer(&MpcRequest::default());
    let (rep_in, rep_out) = triple_buffer::triple_buffer(&MpcReply::default());
    let decimation = (params.rate_hz / params.mpc.rate_hz).round().max(1.0) as u64;
    Ok((
        MpcLink {
            requests: req_in,
            replies: rep_out,
            decimation,
            next_seq: 1,
            last_reply_seq: 0,
            first_valid_seq: 0,
            worker: None,
        },
        MpcWorker {
            requests: req_out,
            replies: rep_in,
            mpc,
            walk_mpc,
            last_seq: 0,
            tick_thread: std::thread::current(),
        },
    ))
}

impl MpcWorker {
    /// Solves the newest request if it is new; returns whether it solved. Allocates with
    /// `solver = "clarabel"` (not with the default active-set solver).
    pub fn poll(&mut self) -> bool {
        let req = *self.requests.read();
        if req.seq == self.last_seq {
            return false;
        }
        self.last_seq = req.seq;
        let t0 = ipc_types::monotonic_ns();
        let mpc = match self.walk_mpc.as_mut() {
            Some(walk) if req.input.walking => walk,
            _ => &mut self.mpc,
        };
        let plan = mpc.solve(&req.input);
        let wall_ns = ipc_types::monotonic_ns() - t0;
        self.replies.write(MpcReply {
            seq: req.seq,
            plan,
            wall_ns,
        });
        self.tick_thread.unpark();
        true
    }

    /// Runs until `stop` is set, sleeping until the tick hands over a problem (and every
    /// 100 ms, to see `stop`). The tick never waits for it in real time.
    pub fn run(mut self, stop: &std::sync::atomic::AtomicBool) {
        while !stop.load(std::sync::atomic::Ordering::Relaxed)
            && !keel_daemon::terminate_requested()
        {
            if !self.poll() {
                std::thread::park_timeout(std::time::Duration::from_millis(100));
            }
        }
    }
}

impl MpcLink {
    /// The MPC thread to wake after each request.
    pub fn set_worker(&mut self, worker: std::thread::Thread) {
        self.worker = Some(worker);
    }

    /// Whether every request handed over so far has been answered.
    pub fn caught_up(&mut self) -> bool {
        self.replies.read().seq + 1 >= self.next_seq
    }

    /// Sleeps until every request so far is answered or `alive` says the worker is gone (the
    /// worker wakes this thread after each reply; lockstep only, outside the tick).
    pub fn wait_caught_up(&mut self, alive: impl Fn() -> bool) {
        while !self.caught_up() && alive() && !keel_daemon::terminate_requested() {
            std::thread::park_timeout(std::time::Duration::from_millis(100));
        }
    }
}

/// The per-tick part of the loop that does not touch IPC: freshness bookkeeping, the balance
/// controller, the MPC hand-off, and the command and telemetry samples. Kept separate so that a
/// test can run it under a counting allocator.
pub struct Tick {
    mpc: Option<MpcLink>,
    ctrl: BalanceController,
    /// What a re-armed controller is built from.
    robot: RobotConfig,
    params: BalanceParams,
    joint_count: usize,
    stale_limit: u32,
    hal_lost_limit: u32,
    /// No joint state for `hal_lost_limit` ticks: not commanding, waiting for a hal.
    hal_lost: bool,
    /// The balance state belongs to the hal that was lost: [`Tick::rearm`] before resuming.
    needs_rearm: bool,
    /// `[controller] start_lean_deg`.
    start_lean_deg: f64,
    /// The last fresh state showed a robot that does not stand (not yet balancing).
    not_standing: bool,
    /// Times a hal answered again after being lost.
    hal_returns: u64,
    period_s: f64,
    last_state_seq: u64,
    ticks_since_state: u32,
    started: bool,
    command: JointCommandSample,
    telemetry: ControllerTelemetry,
    q: [f64; MAX_JOINTS],
    qd: [f64; MAX_JOINTS],
    tau: [f64; MAX_JOINTS],
    commands: Option<triple_buffer::Output<VelocityCommand>>,
    state: RobotState,
}

/// The command thread's end of the velocity-command hand-off: it receives from the command
/// service (receiving may allocate, so never on the tick thread), hands the newest command to
/// the tick through a triple buffer and acknowledges it.
pub struct CommandWorker {
    input: triple_buffer::Input<VelocityCommand>,
    acks: u64,
}

/// A velocity-command hand-off: the worker's end and the tick's.
pub fn command_link() -> (CommandWorker, triple_buffer::Output<VelocityCommand>) {
    let (input, output) = triple_buffer::triple_buffer(&VelocityCommand::default());
    (CommandWorker { input, acks: 0 }, output)
}

impl CommandWorker {
    /// Polls the command service on `instance` every 2 ms until `stop`: each new command goes
    /// to the tick, then its ack to [`svc::CMD_VEL_ACK`] (once the ack is readable the next
    /// tick acts on the command).
    pub fn run(
        mut self,
        instance: &str,
        stop: &std::sync::atomic::AtomicBool,
    ) -> Result<(), svc::IpcError> {
        let node = svc::node(instance)?;
        let subscriber = svc::CommandSubscriber::open(&node)?;
        let acks = svc::BoardWriter::<CommandAck>::open(&node, svc::CMD_VEL_ACK)?;
        while !stop.load(std::sync::atomic::Ordering::Relaxed) {
            match subscriber.newest() {
                Ok(Some(cmd)) => {
                    self.input.write(cmd);
                    self.acks += 1;
                    acks.write(CommandAck {
                        header: Header {
                            seq: self.acks,
                            stamp_ns: ipc_types::monotonic_ns(),
                        },
                        source_id: cmd.source_id,
                        command_seq: cmd.header.seq,
                    });
                }
                Ok(None) => {}
                Err(e) => tracing::warn!("velocity commands: {e}"),
            }
            std::thread::sleep(std::time::Duration::from_millis(2));
        }
        Ok(())
    }
}

impl Tick {
    /// Builds the tick for `robot` with `params`.
    pub fn new(
        robot: &RobotConfig,
        params: &BalanceParams,
    ) -> Result<Self, crate::balance::BalanceError> {
        let n = robot.joints.len();
        Ok(Self {
            mpc: None,
            ctrl: BalanceController::new(robot, params)?,
            robot: robot.clone(),
            params: params.clone(),
            joint_count: n,
            stale_limit: params.stale_ticks,
            hal_lost_limit: params.hal_lost_ticks,
            hal_lost: false,
            needs_rearm: false,
            start_lean_deg: params.start_lean_deg,
            not_standing: false,
            hal_returns: 0,
            period_s: 1.0 / params.rate_hz,
            last_state_seq: 0,
            ticks_since_state: 0,
            started: false,
            command: JointCommandSample {
                joint_count: n as u32,
                robot_fingerprint: robot.fingerprint(),
                ..Default::default()
            },
            telemetry: ControllerTelemetry::default(),
            q: [0.0; MAX_JOINTS],
            qd: [0.0; MAX_JOINTS],
            tau: [0.0; MAX_JOINTS],
            commands: None,
            state: RobotState::default(),
        })
    }

    /// Attaches the tick's end of the velocity-command hand-off.
    pub fn attach_commands(&mut self, commands: triple_buffer::Output<VelocityCommand>) {
        self.commands = Some(commands);
    }

    /// The robot state of the last step.
    pub fn robot_state(&self) -> &RobotState {
        &self.state
    }

    /// Attaches the tick thread's end of the MPC hand-off (with `kind = "mpc"`).
    pub fn attach_mpc(&mut self, link: MpcLink) {
        self.mpc = Some(link);
    }

    /// The MPC hand-off, if attached.
    pub fn mpc_mut(&mut self) -> Option<&mut MpcLink> {
        self.mpc.as_mut()
    }

    /// One tick on the newest joint state (if any arrived). Returns whether a command should be
    /// published: not before the first complete state, and not while in Fault (silence lets the
    /// hal's watchdog damp the joints). allocates: no, blocks: no.
    pub fn step(&mut self, state: Option<&JointStateSample>) -> bool {
        let n = self.joint_count;
        let mut stale_joints = false;
        let fresh = match state {
            Some(s) if s.header.seq < self.last_state_seq && !self.hal_lost && self.started => {
                // The sequence restarted: a new hal, without a gap long enough to be noticed.
                // Its joints are not the ones the balance state was built on: start afresh.
                self.last_state_seq = s.header.seq;
                self.hal_lost = true;
                self.needs_rearm = true;
                false
            }
            Some(s)
                if s.header.seq != self.last_state_seq
                    && s.joint_count as usize == n
                    && !self.needs_rearm =>
            {
                self.last_state_seq = s.header.seq;
                self.ticks_since_state = 0;
                if self.hal_lost {
                    self.hal_lost = false;
                    self.hal_returns += 1;
                }
                let all_fresh = s.joints[..n]
                    .iter()
                    .all(|j| j.status() == JointStatus::Fresh);
                if all_fresh {
                    for i in 0..n {
                        self.q[i] = s.joints[i].position_rad;
                        self.qd[i] = s.joints[i].velocity_rad_s;
                        self.tau[i] = s.joints[i].torque_nm;
                    }
                }
                stale_joints = !all_fresh;
                all_fresh
            }
            _ => {
                self.ticks_since_state = self.ticks_since_state.saturating_add(1);
                false
            }
        };
        self.telemetry.tick += 1;
        self.telemetry.state_seq = self.last_state_seq;
        if let Some(c) = self.commands.as_mut() {
            let cmd = *c.read();
            self.ctrl.offer_command(&cmd);
        }
        if fresh && !self.started && self.ctrl.lean_deg(&self.q[..n]) > self.start_lean_deg {
            // A robot that does not stand (fallen while no controller ran, or while the hal
            // was gone) is not balanced as if it stood: nothing is commanded, so the hal's
            // watchdog damps it, and balance starts once it stands again.
            self.not_standing = true;
            self.telemetry.mode = ControllerMode::Fault as u32;
            self.telemetry.fault = ipc_types::FaultCode::NotStanding as u32;
            self.telemetry.fault_joint = 0;
        } else if fresh {
            let plan = match self.mpc.as_mut() {
                Some(link) => {
                    let reply = link.replies.read();
                    if reply.seq != link.last_reply_seq {
                        link.last_reply_seq = reply.seq;
                        self.telemetry.mpc_solves += 1;
                        if !reply.plan.valid {
                            self.telemetry.mpc_failures += 1;
                        }
                        self.telemetry.mpc_status = reply.plan.status.as_u32() + 1;
                        self.telemetry.mpc_solve_time_us = reply.wall_ns as f64 / 1e3;
                        self.telemetry.mpc_iterations = reply.plan.iterations;
                    }
                    (reply.seq >= link.first_valid_seq).then_some(&reply.plan)
                }
                None => None,
            };
            match self.ctrl.tick_with_plan(
                &self.q[..n],
                &self.qd[..n],
                &self.tau[..n],
                self.period_s,
                plan,
                &mut self.command.joints[..n],
            ) {
                Ok(t) => {
                    self.started = true;
                    self.not_standing = false;
                    t.write_to(&mut self.telemetry);
                    t.write_state(&mut self.state);
                    self.state.header = Header {
                        seq: self.telemetry.tick,
                        stamp_ns: ipc_types::monotonic_ns(),
                    };
                    self.state.time_s = self.ctrl.time_s();
                    self.telemetry.fault = ipc_types::FaultCode::None as u32;
                    self.telemetry.fault_joint = 0;
                    self.telemetry.mpc_fallback_ticks += u64::from(t.plan_fallback);
                    self.telemetry.mode = ControllerMode::Balancing as u32;
                    if let Some(link) = self.mpc.as_mut()
                        && self.telemetry.tick.is_multiple_of(link.decimation)
                    {
                        link.requests.write(MpcRequest {
                            seq: link.next_seq,
                            input: self.ctrl.mpc_input(),
                        });
                        link.next_seq += 1;
                        if let Some(w) = &link.worker {
                            w.unpark();
                        }
                    }
                }
                Err(e) => {
                    // The state makes no sense to the model (non-finite, out of reach, fallen):
                    // stop commanding, so the hal's watchdog damps every joint, and report
                    // which check failed.
                    self.telemetry.mode = ControllerMode::Fault as u32;
                    let (code, joint) = e.fault();
                    self.telemetry.fault = code as u32;
                    self.telemetry.fault_joint = joint;
                }
            }
        } else if self.hal_lost {
            self.telemetry.mode = ControllerMode::HalLost as u32;
        } else if (self.started || self.not_standing)
            && self.ticks_since_state >= self.hal_lost_limit
        {
            // The hal is gone. Stop commanding: a new hal must not find a held command of ours
            // as its first fresh one; and re-arm, so that balance starts afresh from the
            // joints a new hal measures, never from this hal's last state.
            self.hal_lost = true;
            self.needs_rearm = true;
            self.telemetry.mode = ControllerMode::HalLost as u32;
        } else if self.started {
            // Stale joints, or no new state for `stale_ticks` ticks: keep sending the last
            // command unchanged and say so; never compute on old data. (A tick that merely
            // finds no new sample yet, within the limit, is phase jitter between two loops.)
            if stale_joints || self.ticks_since_state >= self.stale_limit {
                self.telemetry.mode = ControllerMode::Holding as u32;
                self.telemetry.stale_ticks += 1;
            }
        } else if self.not_standing {
            // Between states: still waiting for the robot to stand.
            self.telemetry.mode = ControllerMode::Fault as u32;
        } else {
            self.telemetry.mode = ControllerMode::Starting as u32;
        }
        self.command.state_seq = self.last_state_seq;
        self.state.mode = self.telemetry.mode;
        self.started
            && !self.hal_lost
            && ControllerMode::from_u32(self.telemetry.mode) != ControllerMode::Fault
    }

    /// Whether the hal was lost and the balance state must be rebuilt ([`Tick::rearm`]) before
    /// a new hal's states are taken.
    pub fn needs_rearm(&self) -> bool {
        self.needs_rearm
    }

    /// Rebuilds the balance controller as at start, so that a hal that answers again is
    /// balanced from its measured joints with no estimate, observer force or plan of before.
    /// Allocates: call it outside the tick, while no hal is there to command (the loop does,
    /// after a tick that declared the hal lost).
    pub fn rearm(&mut self) -> Result<(), crate::balance::BalanceError> {
        self.ctrl = BalanceController::new(&self.robot, &self.params)?;
        self.started = false;
        self.not_standing = false;
        self.q = [0.0; MAX_JOINTS];
        self.qd = [0.0; MAX_JOINTS];
        self.tau = [0.0; MAX_JOINTS];
        self.command.joints = Default::default();
        if let Some(link) = self.mpc.as_mut() {
            link.first_valid_seq = link.next_seq;
        }
        self.needs_rearm = false;
        Ok(())
    }

    /// Whether the hal is lost (no joint state for `hal_lost_ticks`).
    pub fn hal_lost(&self) -> bool {
        self.hal_lost
    }

    /// Times a hal answered again after being lost.
    pub fn hal_returns(&self) -> u64 {
        self.hal_returns
    }

    /// Sequence number of the last joint-state sample taken.
    pub fn last_state_seq(&self) -> u64 {
        self.last_state_seq
    }

    /// The command to publish (after a `step` that returned true).
    pub fn command(&mut self, seq: u64, stamp_ns: u64) -> &JointCommandSample {
        self.command.header = Header { seq, stamp_ns };
        &self.command
    }

    /// Telemetry of the last step, with timing filled in by the caller.
    pub fn telemetry_mut(&mut self) -> &mut ControllerTelemetry {
        &mut self.telemetry
    }
}

/// Runs the loop until SIGINT/SIGTERM.
pub fn run(robot: &RobotConfig, opts: &Options) -> Result<(), RunError> {
    let params = BalanceParams::from_robot(robot)?;
    let node = svc::node(&opts.instance)?;
    let states = svc::BoardReader::<JointStateSample>::open(&node, svc::JOINT_STATE)?;
    let state_event = svc::listener(&node, svc::JOINT_STATE_EVENT)?;
    let commands = svc::BoardWriter::<JointCommandSample>::open(&node, svc::JOINT_COMMAND)?;
    let command_event = svc::notifier(&node, svc::JOINT_COMMAND_EVENT)?;
    if commands.slot() > 0 {
        tracing::warn!(
            "controller: `{}`: writer slot {} (earlier controller(s) died holding the slots below)",
            svc::JOINT_COMMAND,
            commands.slot()
        );
    }
    let telemetry = ShmRing::<ControllerTelemetry>::open(
        &opts.instance,
        svc::TELEMETRY_RING,
        svc::STREAM_CAPACITY,
    )?;
    // Self-timing: wake-up and compute into fixed histograms, published on the timing ring.
    let timing_ring = ShmRing::<ipc_types::timing::TimingSample>::open(
        &opts.instance,
        svc::TIMING_RING,
        svc::TIMING_CAPACITY,
    )?;
    let mut timer = ipc_types::timing::LoopTimer::new(
        ipc_types::timing::source::CONTROLLER,
        [
            ipc_types::timing::metric::WAKEUP,
            ipc_types::timing::metric::COMPUTE,
        ],
    );

    let robot_state = svc::BoardWriter::<RobotState>::open(&node, svc::ROBOT_STATE)?;
    let robot_state_event = svc::notifier(&node, svc::ROBOT_STATE_EVENT)?;

    let mut tick = Tick::new(robot, &params)?;
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let (command_worker, command_output) = command_link();
    tick.attach_commands(command_output);
    let command_thread = {
        let stop = stop.clone();
        let instance = opts.instance.clone();
        std::thread::Builder::new()
            .name("keel-commands".into())
            .spawn(move || {
                if let Err(e) = command_worker.run(&instance, &stop) {
                    tracing::error!("velocity commands unavailable: {e}");
                }
            })
            .map_err(RunError::Thread)?
    };
    let mut worker_thread = None;
    if params.kind == ControllerKind::Mpc || params.walking.planner == WalkPlanner::Mpc {
        let (mut link, worker) = mpc_link(robot, &params)?;
        let stop = stop.clone();
        let rt = params.mpc.realtime.clone();
        let handle = std::thread::Builder::new()
            .name("keel-mpc".into())
            .spawn(move || {
                let _rt = keel_daemon::apply_realtime("keel-controller mpc", &rt);
                worker.run(&stop);
            })
            .map_err(RunError::Thread)?;
        link.set_worker(handle.thread().clone());
        tick.attach_mpc(link);
        worker_thread = Some(handle);
    }
    let health = keel_daemon::supervisor::Health::new();
    let supervisor = keel_daemon::supervisor::Supervisor::spawn(
        "keel-controller",
        health.clone(),
        {
            let (instance, ticks) = (opts.instance.clone(), params.hal_lost_ticks);
            move || crate::events::ControllerWatch::new(&instance, ticks)
        },
        keel_daemon::supervisor::SupervisorConfig::default(),
    )
    .map_err(RunError::Thread)?;
    let rt = keel_daemon::apply_realtime("keel-controller", &params.realtime);
    rt.check("keel-controller", &params.realtime)?;
    let period = (1e9 / params.rate_hz).round() as u64;
    let fingerprint = robot.fingerprint();
    let mut deadline = ipc_types::monotonic_ns() + period;
    let mut seq = 0u64;
    let mut overruns = 0u64;
    tracing::info!(
        "controller: {} joints, {} Hz, {:?}",
        robot.joints.len(),
        params.rate_hz,
        opts.clock
    );

    while !keel_daemon::terminate_requested() {
        let (wake, latency, state) = match opts.clock {
            Clock::RealTime => {
                keel_daemon::sleep_until(deadline);
                let wake = ipc_types::monotonic_ns();
                (wake, wake.saturating_sub(deadline), states.read())
            }
            Clock::Lockstep => {
                // The plant paces the loop: tick when the next state arrives.
                let mut s = states.read();
                while s.header.seq == tick.last_state_seq() && !keel_daemon::terminate_requested() {
                    svc::wait_until(&state_event, ipc_types::monotonic_ns() + 100_000_000);
                    s = states.read();
                }
                let wake = ipc_types::monotonic_ns();
                (wake, wake.saturating_sub(s.header.stamp_ns), s)
            }
        };
        if keel_daemon::terminate_requested() {
            break;
        }
        if state.header.seq != 0 && state.robot_fingerprint != fingerprint {
            supervisor.stop();
            return Err(RunError::ForeignHal {
                hal: state.robot_fingerprint,
                own: fingerprint,
            });
        }
        let publish = tick.step(Some(&state));
        health.progress(tick.telemetry_mut().tick);
        if tick.last_state_seq() != 0 {
            // The first joint state arrived: ready for systemd.
            health.set_ready();
        }
        if tick.needs_rearm() {
            // The hal is gone: nothing to command until one answers again, so this tick can
            // afford to rebuild the balance state (it allocates) for that hal.
            tick.rearm()?;
        }
        if opts.clock == Clock::Lockstep
            && let Some(link) = tick.mpc_mut()
        {
            // Deterministic lockstep: the plan of the problem just handed over is in before
            // the next tick, however slow the host. (A solver thread that died is no reason to
            // wait; the tick then falls back to the LQR, counted.)
            link.wait_caught_up(|| worker_thread.as_ref().is_some_and(|h| !h.is_finished()));
        }
        if publish {
            seq += 1;
            commands.write(*tick.command(seq, ipc_types::monotonic_ns()));
            let _ = command_event.notify();
        } else if opts.clock == Clock::Lockstep {
            // Lockstep: answer every state, with "no command" when there is none (Fault), so
            // the hal cycles at once and counts it as missing, as it counts silence in real time.
            seq += 1;
            commands.write(JointCommandSample::no_command(
                Header {
                    seq,
                    stamp_ns: ipc_types::monotonic_ns(),
                },
                tick.last_state_seq(),
            ));
            let _ = command_event.notify();
        }
        let done = ipc_types::monotonic_ns();
        if opts.clock == Clock::RealTime {
            deadline += period;
            if done > deadline {
                overruns += 1;
                // Skip the deadlines already missed rather than bursting to catch up.
                while deadline < done {
                    deadline += period;
                }
            }
        }
        robot_state.write(*tick.robot_state());
        let _ = robot_state_event.notify();
        let t = tick.telemetry_mut();
        t.wakeup_latency_ns = latency;
        t.compute_ns = done - wake;
        t.overruns = overruns;
        t.header = Header {
            seq: t.tick,
            stamp_ns: done,
        };
        telemetry.push(t);
        timer.record(0, latency);
        timer.record(1, done - wake);
        timer.end_cycle(&timing_ring, false);
    }
    timer.end_cycle(&timing_ring, true);
    supervisor.stop();
    tracing::info!("controller: termination requested, stopping");
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    if let Some(h) = worker_thread {
        let _ = h.join();
    }
    let _ = command_thread.join();
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use ipc_types::JointState;
    use keel_robot::{Leg, RobotConfig};

    /// A joint-state sample of the nominal standing posture, all joints fresh.
    fn standing(robot: &RobotConfig, seq: u64) -> JointStateSample {
        let g = &robot.geometry;
        let fk = crate::kinematics::LegGeometry::new(g);
        let mut s = JointStateSample {
            joint_count: robot.joints.len() as u32,
            ..Default::default()
        };
        s.header.seq = seq;
        for leg in Leg::BOTH {
            let sole =
                nalgebra::Vector3::new(0.0, leg.side() * g.hip_width_m / 2.0, -g.com_height_m);
            let q = fk.inverse(leg, &sole, 0.0).unwrap();
            for (k, kind) in keel_robot::JointKind::CHAIN.iter().enumerate() {
                s.joints[robot.joint_index(leg, *kind)] = JointState {
                    position_rad: q[k],
                    ..Default::default()
                };
            }
        }
        s
    }

    fn tick() -> (RobotConfig, Tick) {
        let r = RobotConfig::reference();
        let p = BalanceParams::from_robot(&r).unwrap();
        let t = Tick::new(&r, &p).unwrap();
        (r, t)
    }

    fn mode(t: &mut Tick) -> ControllerMode {
        ControllerMode::from_u32(t.telemetry_mut().mode)
    }

    #[test]
    fn waits_for_a_first_state_before_commanding() {
        let (_, mut t) = tick();
        assert!(!t.step(None));
        assert_eq!(mode(&mut t), ControllerMode::Starting);
    }

    #[test]
    fn a_robot_that_does_not_stand_is_not_balanced_until_it_stands() {
        let (r, mut t) = tick();
        // Both ankles pitched 0.35 rad: the whole robot leans 20° over its ankles.
        let lying = |seq| {
            let mut s = standing(&r, seq);
            for (i, j) in r.joints.iter().enumerate() {
                if j.name.ends_with("ankle_pitch") {
                    s.joints[i].position_rad += 0.35;
                }
            }
            s
        };
        for seq in 1..=5 {
            assert!(!t.step(Some(&lying(seq))), "commanded a robot lying down");
            assert_eq!(mode(&mut t), ControllerMode::Fault);
            assert_eq!(
                t.telemetry_mut().fault,
                ipc_types::FaultCode::NotStanding as u32
            );
        }
        // Between states it still says so.
        assert!(!t.step(None));
        assert_eq!(mode(&mut t), ControllerMode::Fault);
        // Stood up again: balanced.
        assert!(t.step(Some(&standing(&r, 6))));
        assert_eq!(mode(&mut t), ControllerMode::Balancing);
    }

    #[test]
    fn balances_on_fresh_states() {
        let (r, mut t) = tick();
        for seq in 1..=5 {
            assert!(t.step(Some(&standing(&r, seq))));
            assert_eq!(mode(&mut t), ControllerMode::Balancing);
        }
        assert_eq!(t.command(1, 0).state_seq, 5);
    }

    #[test]
    fn holds_after_stale_ticks_without_a_new_state() {
        let (r, mut t) = tick();
        let s = standing(&r, 1);
        t.step(Some(&s));
        let before = t.command(1, 0).joints;
        // The same sample again is no new data: within the limit it is phase jitter...
        t.step(Some(&s));
        t.step(Some(&s));
        assert_eq!(mode(&mut t), ControllerMode::Balancing);
        // ...at the limit (3 ticks) the controller holds and says so.
        t.step(Some(&s));
        assert_eq!(mode(&mut t), ControllerMode::Holding);
        assert_eq!(t.telemetry_mut().stale_ticks, 1);
        assert_eq!(
            t.command(2, 0).joints,
            before,
            "holding resends the last command unchanged"
        );
        // A new sample resumes balancing.
        t.step(Some(&standing(&r, 2)));
        assert_eq!(mode(&mut t), ControllerMode::Balancing);
    }

    #[test]
    fn a_state_the_model_rejects_stops_commanding() {
        let (r, mut t) = tick();
        assert!(t.step(Some(&standing(&r, 1))));
        let mut s = standing(&r, 2);
        s.joints[0].velocity_rad_s = f64::NAN;
        assert!(
            !t.step(Some(&s)),
            "a fault must leave the joints to the hal's watchdog"
        );
        assert_eq!(mode(&mut t), ControllerMode::Fault);
        let tel = *t.telemetry_mut();
        assert_eq!(
            (tel.fault, tel.fault_joint),
            (ipc_types::FaultCode::NonFiniteVelocity as u32, 0),
            "the telemetry names the check and the joint"
        );
        assert!(
            t.step(Some(&standing(&r, 3))),
            "a sane state resumes balancing"
        );
        assert_eq!(t.telemetry_mut().fault, 0);
    }

    #[test]
    fn a_silent_hal_is_lost_and_a_new_one_is_balanced_afresh_from_its_joints() {
        let (r, mut t) = tick();
        // Balance a while on a leaning posture, so that estimates and filters hold state.
        let mut seq = 0;
        for k in 0..200 {
            seq += 1;
            let mut s = standing(&r, seq);
            s.joints[2].position_rad += 0.0002 * k as f64;
            assert!(t.step(Some(&s)));
        }
        let limit = BalanceParams::from_robot(&r).unwrap().hal_lost_ticks;
        let last = standing(&r, seq);
        let mut published_while_silent = 0;
        for _ in 0..limit + 5 {
            published_while_silent += u32::from(t.step(Some(&last)));
        }
        assert_eq!(mode(&mut t), ControllerMode::HalLost);
        assert!(t.hal_lost() && t.needs_rearm());
        assert!(
            published_while_silent < limit,
            "it stops commanding once the hal is lost"
        );
        assert!(!t.step(None), "no command while the hal is lost");
        t.rearm().unwrap();
        assert_eq!(
            mode(&mut t),
            ControllerMode::HalLost,
            "re-arming does not resume"
        );
        // A new hal: its sequence restarts, its joints are what they are now.
        let new_hal = standing(&r, 1);
        assert!(
            t.step(Some(&new_hal)),
            "a new hal's state resumes commanding"
        );
        assert_eq!(mode(&mut t), ControllerMode::Balancing);
        assert_eq!(t.hal_returns(), 1);
        let (_, mut fresh) = tick();
        assert!(fresh.step(Some(&new_hal)));
        assert_eq!(
            t.command(1, 0).joints,
            fresh.command(1, 0).joints,
            "the first command for a new hal is that of a controller started on its joints"
        );
    }

    #[test]
    fn a_restarted_hal_sequence_rearms_even_without_a_gap() {
        let (r, mut t) = tick();
        for seq in 100..110 {
            assert!(t.step(Some(&standing(&r, seq))));
        }
        assert!(
            !t.step(Some(&standing(&r, 1))),
            "sequence went back: not acted on"
        );
        assert!(t.needs_rearm());
        t.rearm().unwrap();
        assert!(t.step(Some(&standing(&r, 2))));
        assert_eq!(mode(&mut t), ControllerMode::Balancing);
    }

    #[test]
    fn a_stale_joint_makes_it_hold_at_once() {
        let (r, mut t) = tick();
        t.step(Some(&standing(&r, 1)));
        let before = t.command(1, 0).joints;
        let mut s = standing(&r, 2);
        s.joints[3].position_rad += 0.2; // must not be acted on
        s.joints[3].status = JointStatus::Stale as u8;
        t.step(Some(&s));
        assert_eq!(mode(&mut t), ControllerMode::Holding);
        assert_eq!(t.command(2, 0).joints, before);
    }
}
