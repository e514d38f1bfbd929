//! The hal cycle: one joint-command sample in, one command frame per joint out on its bus,
//! replies collected, one joint-state sample out.
//!
//! [`Hal`] is generic over the bus back-end and never allocates after [`Hal::new`]; the process
//! loop around it (`crate::run`) decides when a cycle happens. A cycle is three steps:
//! [`Hal::send_cycle`] (watchdog, limits, frames out), a [`ReplyWait`] (how the replies come
//! in: until a deadline in real time, through a hand-off with the simulator in lockstep) and
//! [`Hal::finish_cycle`] (freshness, counters, the state sample). [`Hal::cycle`] runs all three
//! with [`UntilDeadline`].

use crate::bus::{BusSet, CanBus};
use crate::config::HalConfig;
use crate::frame::CanFrame;
use crate::mit::{self, Special};
use crate::motor_map::MotorMap;
use crate::safety::{self, JointLimits, Limited};
use crate::supervise::{Obedience, Reading, Supervisor, Verdict};
use ipc_types::{
    HalCounters, Header, JointCommand, JointCommandSample, JointState, JointStateSample,
    JointStatus, MAX_JOINTS, hal_flags, joint_flags,
};
use keel_robot::RobotConfig;

/// Error building or starting the hal.
#[derive(Debug, thiserror::Error)]
pub enum HalError {
    /// A motor never answered "enter motor mode".
    #[error(
        "joint `{joint}` (bus `{bus}` on `{interface}`, CAN id {can_id}) did not answer \"enter motor mode\" after {attempts} attempts of {timeout_ms} ms: check power, wiring, the CAN id and the bus bit rate"
    )]
    SilentMotor {
        /// Joint name.
        joint: String,
        /// Bus name.
        bus: String,
        /// Interface.
        interface: String,
        /// CAN id.
        can_id: u16,
        /// Attempts made.
        attempts: u32,
        /// Timeout per attempt, ms.
        timeout_ms: f64,
    },
    /// A termination signal arrived during start-up.
    #[error("start-up interrupted by a termination signal")]
    Interrupted,
    /// The config cannot be served (e.g. a motor id beyond the MIT reply's 8-bit field).
    #[error("joint `{joint}`: {message}")]
    Config {
        /// Joint name.
        joint: String,
        /// What is wrong.
        message: String,
    },
}

/// A set of joints, bit `i` = joint `i` (as [`ipc_types::LockstepBatch::joint_mask`]).
pub type JointMask = u64;

/// The mask of the first `n` joints.
pub fn all_joints(n: usize) -> JointMask {
    if n >= 64 { u64::MAX } else { (1u64 << n) - 1 }
}

/// Frames per joint a cycle takes at most from a backlog of replies ([`Hal::collect_replies`]).
pub const BACKLOG_PER_JOINT: usize = 16;

/// The longest a wait for replies goes without looking for a termination request, ns.
const TERMINATE_POLL_NS: u64 = 10_000_000;

/// What kind of batch of frames the hal sent.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BatchKind {
    /// A cycle's command frames: one control period.
    Period,
    /// Start-up or shutdown frames.
    Control,
}

/// A batch of frames the hal just sent and flushed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Batch {
    /// What it was.
    pub kind: BatchKind,
    /// Joints whose frame the bus accepted.
    pub sent: JointMask,
    /// When the replies are due (`CLOCK_MONOTONIC`, ns), in real time.
    pub deadline_ns: u64,
}

/// How the replies to a batch come in.
pub trait ReplyWait<B: CanBus> {
    /// Gets the replies to `batch` into `hal` ([`Hal::collect_replies`] and friends).
    /// allocates: no; blocks: until the replies are in or the wait gives up.
    fn await_replies(&mut self, hal: &mut Hal<B>, batch: Batch);
}

/// Real time: replies are read until every joint of the batch answered or its deadline passed.
#[derive(Debug, Clone, Copy, Default)]
pub struct UntilDeadline;

impl<B: CanBus> ReplyWait<B> for UntilDeadline {
    fn await_replies(&mut self, hal: &mut Hal<B>, batch: Batch) {
        hal.collect_replies(batch.sent, batch.deadline_ns);
    }
}

/// The hal core.
pub struct Hal<B: CanBus> {
    map: MotorMap,
    limits: Vec<JointLimits>,
    buses: BusSet<B>,
    damping_kd: f64,
    watchdog_ticks: u32,
    /// `[hal] implausible_positions = "refuse"`: implausible positions are not passed on.
    refuse_implausible: bool,
    state: JointStateSample,
    last_command: Option<JointCommandSample>,
    missed: u32,
    damping: bool,
    /// Joints whose values this cycle are fresh (a plausible reply).
    replied: [bool; MAX_JOINTS],
    /// Joints that answered this cycle, plausibly or not: what waiting for replies waits for.
    answered: [bool; MAX_JOINTS],
    ever_replied: [bool; MAX_JOINTS],
    /// Consecutive cycles each joint has not answered.
    silent_cycles: [u32; MAX_JOINTS],
    /// A joint is lost: every joint is damped until all answer again.
    joint_lost: bool,
    /// Holding the last measured pose while the controller is silent (`on_controller_loss`).
    hold: crate::absence::Hold,
    /// A hold interrupted by a lost joint, to resume at the pose measured then.
    hold_suspended: bool,
    counters: HalCounters,
    seq: u64,
    /// What [`Hal::send_cycle`] leaves for [`Hal::finish_cycle`].
    cycle_flags: u32,
    cycle_command_seq: u64,
    /// Per-joint supervision of the drivers' replies and obedience.
    supervisors: Vec<Supervisor>,
    /// The command each joint was sent this cycle and the one before (for the obedience
    /// check: a reply's torque answers the earlier one).
    sent: [JointCommand; MAX_JOINTS],
    sent_before: [JointCommand; MAX_JOINTS],
    /// Whether this cycle sent commands the drivers must follow (not start-up or shutdown).
    supervising: bool,
    /// In [`Hal::start`]: a termination request ends a wait for replies.
    starting: bool,
    /// Joints to send "enter motor mode" again at the next cycle.
    reenter: JointMask,
    /// The last command sample had a non-finite value: every joint damped until a good one.
    nonfinite: bool,
    /// [`joint_flags`] of each joint this cycle.
    joint_flags: [u8; MAX_JOINTS],

    /// [`RobotConfig::fingerprint`] of the hal's robot: commands must carry it.
    fingerprint: u32,
    /// Control period, ns: the supervision's clock (cycles × period), so that lockstep runs
    /// judge replies in simulated time.
    period_ns: u64,
}

impl<B: CanBus> Hal<B> {
    /// Builds the hal for `robot` over `buses` (one per `robot.buses`, same order).
    pub fn new(robot: &RobotConfig, cfg: &HalConfig, buses: BusSet<B>) -> Result<Self, HalError> {
        assert_eq!(
            buses.len(),
            robot.buses.len(),
            "one bus endpoint per configured bus"
        );
        if let Some(j) = robot.joints.iter().find(|j| j.can_id > 0xFF) {
            return Err(HalError::Config {
                joint: j.name.clone(),
                message: format!(
                    "CAN id {} does not fit the MIT reply's 8-bit motor id",
                    j.can_id
                ),
            });
        }
        let n = robot.joints.len();
        let mut state = JointStateSample {
            joint_count: n as u32,
            robot_fingerprint: robot.fingerprint(),
            ..Default::default()
        };
        for s in &mut state.joints[..n] {
            s.status = JointStatus::Fault as u8;
        }
        Ok(Self {
            map: MotorMap::new(robot),
            limits: robot
                .joints
                .iter()
                .map(|j| JointLimits {
                    whole_law: cfg.torque_cap == crate::config::TorqueCap::WholeLaw,
                    ..JointLimits::of(j)
                })
                .collect(),
            buses,
            damping_kd: cfg.damping_kd_nm_s_per_rad,
            watchdog_ticks: cfg.watchdog_ticks,
            refuse_implausible: cfg.implausible_positions
                == crate::config::ImplausiblePositions::Refuse,
            state,
            last_command: None,
            missed: 0,
            damping: true,
            replied: [false; MAX_JOINTS],
            answered: [false; MAX_JOINTS],
            ever_replied: [false; MAX_JOINTS],
            silent_cycles: [0; MAX_JOINTS],
            joint_lost: false,
            hold: crate::absence::Hold::new(
                cfg.hold_kp_nm_per_rad,
                cfg.damping_kd_nm_s_per_rad,
                cfg.hold_cycles(),
            ),
            hold_suspended: false,
            counters: HalCounters::default(),
            seq: 0,
            cycle_flags: 0,
            cycle_command_seq: 0,
            supervisors: robot
                .joints
                .iter()
                .map(|j| Supervisor::new(JointLimits::of(j), j.motor.torque_max_nm))
                .collect(),
            sent: [JointCommand::default(); MAX_JOINTS],
            sent_before: [JointCommand::default(); MAX_JOINTS],
            supervising: false,
            starting: false,
            reenter: 0,
            nonfinite: false,
            joint_flags: [0; MAX_JOINTS],
            fingerprint: robot.fingerprint(),
            period_ns: (1e9 / cfg.rate_hz) as u64,
        })
    }

    /// The buses, e.g. for a test to inspect them.
    pub fn buses_mut(&mut self) -> &mut BusSet<B> {
        &mut self.buses
    }

    /// Counters so far.
    pub fn counters(&self) -> HalCounters {
        self.counters
    }

    /// Counts a lockstep wait that ran into its wall-clock guard (see [`HalCounters`]).
    pub fn count_lockstep_stall(&mut self) {
        self.counters.lockstep_stalls += 1;
    }

    /// True while the watchdog (or the absence of any command yet) commands damping.
    pub fn damping(&self) -> bool {
        self.damping
    }

    /// The last published state.
    pub fn state(&self) -> &JointStateSample {
        &self.state
    }

    /// Start-up: "enter motor mode" on every joint, requiring a reply from each; the replies
    /// fill the first state sample. A silent motor stops start-up with an error naming it.
    pub fn start(
        &mut self,
        reply_timeout_ns: u64,
        attempts: u32,
        robot: &RobotConfig,
        wait: &mut impl ReplyWait<B>,
    ) -> Result<(), HalError> {
        self.starting = true;
        let started = self.try_start(reply_timeout_ns, attempts, robot, wait);
        self.starting = false;
        started
    }

    fn try_start(
        &mut self,
        reply_timeout_ns: u64,
        attempts: u32,
        robot: &RobotConfig,
        wait: &mut impl ReplyWait<B>,
    ) -> Result<(), HalError> {
        let n = self.map.len();
        self.replied = [false; MAX_JOINTS];
        for _ in 0..attempts {
            if keel_daemon::terminate_requested() {
                return Err(HalError::Interrupted);
            }
            self.answered = [false; MAX_JOINTS];
            // What arrived before the request cannot answer it, and a receive buffer filled by
            // other traffic while the hal came up would drop the replies.
            self.take_received();
            let mut sent = 0;
            for i in 0..n {
                if !self.replied[i] {
                    let m = *self.map.slot(i);
                    if self.send(
                        m.bus,
                        &mit::special_frame(m.can_id, Special::EnterMotorMode),
                    ) {
                        sent |= 1 << i;
                    }
                }
            }
            self.buses.flush();
            let deadline_ns = ipc_types::monotonic_ns().saturating_add(reply_timeout_ns);
            wait.await_replies(
                self,
                Batch {
                    kind: BatchKind::Control,
                    sent,
                    deadline_ns,
                },
            );
            if self.replied[..n].iter().all(|r| *r) {
                self.finish_state(0, 0);
                return Ok(());
            }
            // A failed attempt ends at its deadline, also when a refused frame ended it early;
            // a termination request ends the wait (slices of 10 ms at most).
            loop {
                let now = ipc_types::monotonic_ns();
                if now >= deadline_ns || keel_daemon::terminate_requested() {
                    break;
                }
                std::thread::sleep(std::time::Duration::from_nanos(
                    (deadline_ns - now).min(10_000_000),
                ));
            }
        }
        let i = (0..n).find(|i| !self.replied[*i]).unwrap_or(0);
        let j = &robot.joints[i];
        Err(HalError::SilentMotor {
            joint: j.name.clone(),
            bus: robot.buses[j.bus].name.clone(),
            interface: robot.buses[j.bus].interface.clone(),
            can_id: j.can_id,
            attempts,
            timeout_ms: reply_timeout_ns as f64 / 1e6,
        })
    }

    /// One whole cycle: [`Hal::send_cycle`], replies from every joint until `reply_deadline_ns`
    /// (`CLOCK_MONOTONIC`), [`Hal::finish_cycle`]. Returns the joint-state sample to publish.
    /// allocates: no; blocks: until the reply deadline at most.
    pub fn cycle(
        &mut self,
        fresh: Option<&JointCommandSample>,
        reply_deadline_ns: u64,
    ) -> &JointStateSample {
        let sent = self.send_cycle(fresh);
        UntilDeadline.await_replies(
            self,
            Batch {
                kind: BatchKind::Period,
                sent,
                deadline_ns: reply_deadline_ns,
            },
        );
        self.finish_cycle()
    }

    /// The first step of a cycle. `fresh` is the command sample that arrived since the last
    /// cycle, if any (one with another joint count counts as none): the watchdog counts missed
    /// commands, the limits apply, and one frame per joint goes out, flushed. Returns the
    /// joints whose frame the bus accepted. allocates: no, blocks: no.
    pub fn send_cycle(&mut self, fresh: Option<&JointCommandSample>) -> JointMask {
        let n = self.map.len();
        let mut flags = 0;
        let mut usable = fresh.filter(|c| c.joint_count as usize == n);
        if let Some(c) = usable
            && c.robot_fingerprint != self.fingerprint
        {
            // Computed for another robot description (two joints swapped, other limits): no
            // command at all, and said so.
            self.counters.foreign_commands += 1;
            flags |= hal_flags::FOREIGN_COMMAND;
            usable = None;
        } else if let Some(c) = usable
            && !c.joints[..n].iter().all(safety::finite)
        {
            // A controller that computes NaN is broken: its whole command set is refused,
            // every joint damped, and it does not count as a command for the watchdog.
            self.counters.nonfinite_commands += 1;
            self.nonfinite = true;
            usable = None;
        }
        if let Some(c) = usable {
            self.last_command = Some(*c);
            self.missed = 0;
            self.damping = false;
            self.nonfinite = false;
            self.hold.cancel();
        } else {
            self.missed = self.missed.saturating_add(1);
            if !self.damping && self.missed >= self.watchdog_ticks {
                self.damping = true;
                self.counters.watchdog_trips += 1;
                let pose = self.measured_pose();
                self.hold.start(&pose[..n]);
            }
        }
        // Safety rule: with a joint lost (e.g. its bus down) the robot cannot be controlled, so
        // every other joint is damped too, until all answer again. A hold is suspended
        // meanwhile (its time runs on) and resumes at the pose measured when every joint
        // answers again: a stall of a few cycles does not turn a held robot into a damped
        // one that falls. A hold does not start for a controller that sent non-finite commands.
        if self.nonfinite {
            self.hold.cancel();
        }
        let hold_running = self.damping && self.hold.tick();
        if !hold_running {
            self.hold_suspended = false;
        } else if self.joint_lost {
            self.hold_suspended = true;
        } else if self.hold_suspended {
            self.hold_suspended = false;
            let pose = self.measured_pose();
            self.hold.rebase(&pose[..n]);
        }
        let holding = hold_running && !self.joint_lost;
        let damp = (self.damping || self.joint_lost || self.nonfinite) && !holding;
        self.cycle_command_seq = match (&self.last_command, damp) {
            (Some(c), false) => c.header.seq,
            _ => 0,
        };
        let mut sent = 0;
        let reenter = std::mem::take(&mut self.reenter);
        for i in 0..n {
            self.joint_flags[i] = 0;
            let measured = self.state.joints[i];
            let js = if damp {
                safety::damping(self.damping_kd, measured.position_rad)
            } else {
                let c = if holding {
                    self.hold.command(i)
                } else {
                    // Not damping implies a command was received.
                    self.last_command
                        .as_ref()
                        .map(|c| c.joints[i])
                        .unwrap_or_default()
                };
                match safety::limit_command(&c, &self.limits[i], &measured, self.damping_kd) {
                    Limited::Clean(c) => c,
                    Limited::Clamped(c) => {
                        flags |= hal_flags::LIMITED;
                        self.joint_flags[i] |= joint_flags::LIMITED;
                        c
                    }
                    Limited::BeyondLimits(c) => {
                        flags |= hal_flags::BEYOND_LIMITS;
                        self.joint_flags[i] |= joint_flags::BEYOND_LIMITS;
                        self.counters.beyond_limits += 1;
                        c
                    }
                    // Finite commands were checked above; the hold pose is measured.
                    Limited::NonFinite => safety::damping(self.damping_kd, measured.position_rad),
                }
            };
            if reenter & (1 << i) != 0 {
                let m = *self.map.slot(i);
                if self.send(
                    m.bus,
                    &mit::special_frame(m.can_id, Special::EnterMotorMode),
                ) {
                    self.counters.motor_mode_reentries += 1;
                }
            }
            self.sent_before[i] = self.sent[i];
            self.sent[i] = js;
            if self.send_command(i, &js) {
                sent |= 1 << i;
            }
        }
        self.buses.flush();
        if damp {
            flags |= hal_flags::DAMPING;
        }
        if holding {
            flags |= hal_flags::HOLDING;
        }
        if self.joint_lost {
            flags |= hal_flags::JOINT_LOST;
        }
        if self.nonfinite {
            flags |= hal_flags::NON_FINITE;
        }
        self.cycle_flags = flags;
        self.supervising = true;
        self.replied = [false; MAX_JOINTS];
        self.answered = [false; MAX_JOINTS];
        sent
    }

    /// Each joint's last measured position, rad (joint space; zeros beyond the joint count).
    fn measured_pose(&self) -> [f64; MAX_JOINTS] {
        let mut pose = [0.0; MAX_JOINTS];
        for (p, j) in pose.iter_mut().zip(&self.state.joints[..self.map.len()]) {
            *p = j.position_rad;
        }
        pose
    }

    /// Takes replies until every joint in `expected` has answered this cycle or the deadline
    /// (`CLOCK_MONOTONIC`) has passed; frames that are not replies are counted and dropped.
    /// allocates: no; blocks: until the deadline at most.
    pub fn collect_replies(&mut self, expected: JointMask, deadline_ns: u64) {
        loop {
            if self.all_replied(expected) {
                self.take_backlog();
                return;
            }
            // The deadline check matters under a flood, when frames never stop arriving. During
            // start-up a termination request ends the wait too, so that an attempt with a long
            // timeout does not hold the shutdown: the wait goes in slices of at most
            // TERMINATE_POLL_NS, as the signal may be delivered to another thread. (Shutdown
            // itself waits for its replies.)
            let now = ipc_types::monotonic_ns();
            if now >= deadline_ns || (self.starting && keel_daemon::terminate_requested()) {
                return;
            }
            match self
                .buses
                .recv_until(deadline_ns.min(now.saturating_add(TERMINATE_POLL_NS)))
            {
                Ok(None) => {}
                Ok(Some((bus, frame))) => self.accept(bus, &frame),
                Err(_) => {
                    // A bus that fails to receive stays silent; its joints go stale. Avoid
                    // spinning on a broken bus until the deadline by yielding once.
                    std::thread::yield_now();
                }
            }
        }
    }

    /// Takes the replies already received behind each joint's first of the cycle, without
    /// waiting: the newest reply wins. A bus or plant that stalled answers the commands it
    /// missed all at once; taking one reply per cycle would leave the hal reading replies that
    /// many cycles old for good (and, the drivers having gone limp during the stall, reading
    /// zero torque from drivers that obey). At most [`BACKLOG_PER_JOINT`] frames per joint and
    /// cycle, so that a flood cannot hold the cycle. allocates: no, blocks: no.
    fn take_backlog(&mut self) {
        for _ in 0..BACKLOG_PER_JOINT * self.map.len() {
            match self.buses.try_recv_any() {
                Ok(Some((bus, frame))) => self.accept(bus, &frame),
                Ok(None) | Err(_) => return,
            }
        }
    }

    /// Takes every frame already received, without waiting (lockstep: after the plant said
    /// the cycle is answered). allocates: no, blocks: no.
    pub fn take_received(&mut self) {
        self.buses.clear_wakeups();
        while let Ok(Some((bus, frame))) = self.buses.try_recv_any() {
            self.accept(bus, &frame);
        }
    }

    /// Whether every joint in `expected` has answered this cycle (an implausible reply is an
    /// answer: nothing better will come this cycle).
    pub fn all_replied(&self, expected: JointMask) -> bool {
        (0..self.map.len()).all(|i| expected & (1 << i) == 0 || self.answered[i])
    }

    /// The last step of a cycle: joints that did not answer are stale (and, silent for
    /// `watchdog_ticks` cycles, lost), the counters advance, and the state sample is built.
    /// allocates: no, blocks: no.
    pub fn finish_cycle(&mut self) -> &JointStateSample {
        let n = self.map.len();
        for i in 0..n {
            if self.replied[i] {
                self.silent_cycles[i] = 0;
            } else {
                self.counters.stale_replies += 1;
                self.silent_cycles[i] = self.silent_cycles[i].saturating_add(1);
            }
        }
        if self.supervising {
            // Obedience, once per cycle on the cycle's last reply (a backlog of replies after
            // a stall counts as one).
            for i in 0..n {
                if !self.replied[i] {
                    self.supervisors[i].silent();
                    continue;
                }
                let j = &self.state.joints[i];
                let o = self.supervisors[i].obeyed(
                    &self.sent_before[i],
                    &self.sent[i],
                    j.position_rad,
                    j.velocity_rad_s,
                    j.torque_nm,
                );
                if o == Obedience::Reenter {
                    self.reenter |= 1 << i;
                }
            }
        }
        let mut lost = false;
        for i in 0..n {
            let sup = &mut self.supervisors[i];
            if sup.disobeying() {
                self.joint_flags[i] |= joint_flags::DISOBEYING;
            }
            // `watchdog_ticks` refused replies in a row: given up for good (until the hal
            // restarts), as a driver that ignored its re-entries is, so that an intermittent
            // encoder cannot toggle the robot between damping and stiff commands.
            if sup.implausible_run() >= self.watchdog_ticks {
                sup.give_up();
            }
            let gave_up = sup.given_up();
            if gave_up {
                self.cycle_flags |= hal_flags::DRIVER_FAULT;
            }
            lost |= gave_up || self.silent_cycles[i] >= self.watchdog_ticks;
        }
        if self.cycle_flags & hal_flags::DRIVER_FAULT != 0
            && self.state.hal_flags & hal_flags::DRIVER_FAULT == 0
        {
            self.counters.driver_faults += 1;
        }
        if lost && !self.joint_lost {
            self.counters.joint_loss_trips += 1;
        }
        self.joint_lost = lost;
        self.counters.cycles += 1;
        self.supervising = false;
        self.finish_state(self.cycle_command_seq, self.cycle_flags);
        &self.state
    }

    /// Shutdown: one damping batch, then "exit motor mode" on every joint, each waited for
    /// `reply_timeout_ns` at most (the replies of the motors that ever answered).
    pub fn shutdown(&mut self, reply_timeout_ns: u64, wait: &mut impl ReplyWait<B>) {
        let n = self.map.len();
        for exit in [false, true] {
            self.replied = [false; MAX_JOINTS];
            self.answered = [false; MAX_JOINTS];
            let mut sent = 0;
            for i in 0..n {
                let ok = if exit {
                    let m = *self.map.slot(i);
                    self.send(m.bus, &mit::special_frame(m.can_id, Special::ExitMotorMode))
                } else {
                    let d = safety::damping(self.damping_kd, self.state.joints[i].position_rad);
                    self.send_command(i, &d)
                };
                if ok {
                    sent |= 1 << i;
                }
            }
            self.buses.flush();
            // Only motors that ever answered are waited for: after a start-up cut short, one
            // that never did would hold the shutdown for the whole timeout, twice.
            let answered_ever = (0..n)
                .filter(|&i| self.ever_replied[i])
                .fold(0, |m, i| m | 1 << i);
            wait.await_replies(
                self,
                Batch {
                    kind: BatchKind::Control,
                    sent: sent & answered_ever,
                    deadline_ns: ipc_types::monotonic_ns().saturating_add(reply_timeout_ns),
                },
            );
        }
    }

    /// Encodes and sends joint `i`'s command; whether the bus took it.
    fn send_command(&mut self, i: usize, js: &JointCommand) -> bool {
        let m = *self.map.slot(i);
        // limit_command already rejected non-finite values, so encoding cannot fail here;
        // if it ever did, sending nothing makes the joint's reply go missing and stale.
        match mit::encode_command(m.can_id, &m.to_motor(js), &m.ranges) {
            Ok(frame) => self.send(m.bus, &frame),
            Err(_) => false,
        }
    }

    fn send(&mut self, bus: usize, frame: &CanFrame) -> bool {
        match self.buses.send(bus, frame) {
            Ok(()) => {
                self.counters.frames_tx += 1;
                true
            }
            Err(_) => {
                self.counters.send_errors += 1;
                false
            }
        }
    }

    fn accept(&mut self, bus: usize, frame: &CanFrame) {
        if frame.standard_id().is_none() || frame.standard_id() != self.map.host_id(bus) {
            // Not addressed to the host: another node's traffic, or junk.
            self.counters.frames_unknown += 1;
            return;
        }
        let Some(&motor_id) = frame.payload().first() else {
            self.counters.frames_malformed += 1;
            return;
        };
        let Some(i) = self.map.joint_at(bus, u16::from(motor_id)) else {
            self.counters.frames_unknown += 1;
            return;
        };
        let m = *self.map.slot(i);
        match mit::decode_reply(frame, m.host_id, &m.ranges) {
            Ok(r) => {
                let j = m.reading_to_joint(&r);
                self.counters.frames_rx += 1;
                self.answered[i] = true;
                let reading = Reading {
                    position_rad: j.position_rad,
                    velocity_rad_s: j.velocity_rad_s,
                    torque_nm: j.torque_nm,
                    at_ns: self.counters.cycles.saturating_mul(self.period_ns),
                };
                match self.supervisors[i].check(&reading) {
                    Verdict::Plausible => {}
                    Verdict::Torque(_) => {
                        // No motor produces it: never fed to the controller (the joint keeps
                        // its last good values and goes stale).
                        self.flag_implausible(i);
                        return;
                    }
                    Verdict::Jump { .. } | Verdict::OutsideWindow(_) if self.refuse_implausible => {
                        // `implausible_positions = "refuse"`: never fed to the controller, as
                        // a torque no motor makes.
                        self.flag_implausible(i);
                        return;
                    }
                    Verdict::Jump { .. } | Verdict::OutsideWindow(_) => {
                        // Counted, flagged and logged, but still fed (the default): the
                        // simulated plant moves joints this way at the edge of a leg's reach
                        // (its stance legs follow the CoM by inverse kinematics, not limited by
                        // the motors), so refusing these readings would make the hal drop a
                        // robot that can still recover. See docs/safety.md.
                        self.flag_implausible(i);
                        self.supervisors[i].believe(&reading);
                    }
                }
                let s = &mut self.state.joints[i];
                s.position_rad = j.position_rad;
                s.velocity_rad_s = j.velocity_rad_s;
                s.torque_nm = j.torque_nm;
                self.replied[i] = true;
                self.ever_replied[i] = true;
            }
            Err(_) => self.counters.frames_malformed += 1,
        }
    }

    /// Counts and flags an implausible reply.
    fn flag_implausible(&mut self, i: usize) {
        self.counters.implausible_replies += 1;
        self.cycle_flags |= hal_flags::IMPLAUSIBLE;
        self.joint_flags[i] |= joint_flags::IMPLAUSIBLE;
    }

    fn finish_state(&mut self, command_seq: u64, flags: u32) {
        let n = self.map.len();
        for i in 0..n {
            self.state.joints[i].status = if self.replied[i] {
                JointStatus::Fresh
            } else if self.ever_replied[i] {
                JointStatus::Stale
            } else {
                JointStatus::Fault
            } as u8;
        }
        self.seq += 1;
        self.state.header = Header {
            seq: self.seq,
            stamp_ns: ipc_types::monotonic_ns(),
        };
        for i in 0..n {
            self.state.joints[i].flags = self.joint_flags[i];
        }
        self.state.command_seq = command_seq;
        self.state.hal_flags = flags;
        self.state.counters = self.counters;
    }
}

/// Shorthand used by tests and tools: a fresh [`JointState`] array view.
pub fn joint_states(sample: &JointStateSample) -> &[JointState] {
    &sample.joints[..sample.joint_count as usize]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bus::{BusError, CanBus};
    use crate::driver::EmulatedDriver;
    use crate::mit::{MitCommand, MitRanges, Special};
    use crate::motor_map::JointReading;
    use keel_robot::RobotConfig;
    use std::collections::VecDeque;
    use std::os::fd::RawFd;

    /// An in-process bus with emulated MIT drivers on it that answer every frame at once; every
    /// shaft reads 0.25 rad, −0.5 rad/s, 1.5 N·m.
    struct FakeBus {
        drivers: Vec<EmulatedDriver>,
        silent: Vec<u16>,
        rx: VecDeque<CanFrame>,
        sent: Vec<CanFrame>,
        inject: Vec<CanFrame>,
        /// Shaft torque follows each driver's MIT law at the shaft's state (0 when the driver
        /// applies no command), instead of the fixed 1.5 N·m.
        torque_follows: bool,
    }

    impl CanBus for FakeBus {
        fn send(&mut self, frame: &CanFrame) -> Result<(), BusError> {
            self.sent.push(*frame);
            // Junk injected by the test arrives before the replies, as traffic on a shared wire.
            self.rx.extend(self.inject.drain(..));
            if self.silent.contains(&(frame.id as u16)) {
                return Ok(());
            }
            for d in &mut self.drivers {
                if self.torque_follows {
                    let shaft = d.shaft();
                    let torque_nm = d.shaft_command().map_or(0.0, |c| {
                        c.kp_nm_per_rad * (c.position_rad - shaft.position_rad)
                            + c.kd_nm_s_per_rad * (c.velocity_rad_s - shaft.velocity_rad_s)
                            + c.torque_nm
                    });
                    d.set_shaft(JointReading { torque_nm, ..shaft });
                }
                if let Some(h) = d.on_frame(frame) {
                    self.rx.push_back(h.reply);
                }
            }
            Ok(())
        }
        fn flush(&mut self) -> Result<(), BusError> {
            Ok(())
        }
        fn try_recv(&mut self) -> Result<Option<CanFrame>, BusError> {
            Ok(self.rx.pop_front())
        }
        fn wait_fd(&self) -> RawFd {
            -1 // ppoll ignores it and sleeps until the deadline
        }
        fn clear_wakeup(&mut self) {}
        fn interface(&self) -> &str {
            "fake"
        }
    }

    fn hal(robot: &RobotConfig, silent: &[&str]) -> Hal<FakeBus> {
        hal_with(robot, silent, &HalConfig::default())
    }

    fn hal_with(robot: &RobotConfig, silent: &[&str], cfg: &HalConfig) -> Hal<FakeBus> {
        let map = MotorMap::new(robot);
        let buses = (0..robot.buses.len())
            .map(|b| FakeBus {
                drivers: map
                    .slots()
                    .iter()
                    .filter(|m| m.bus == b)
                    .map(|m| {
                        let mut d = EmulatedDriver::new(m, crate::driver::DEFAULT_TIMEOUT_S);
                        d.set_shaft(JointReading {
                            position_rad: 0.25,
                            velocity_rad_s: -0.5,
                            torque_nm: 1.5,
                        });
                        d
                    })
                    .collect(),
                silent: robot
                    .joints
                    .iter()
                    .filter(|j| j.bus == b && silent.contains(&j.name.as_str()))
                    .map(|j| j.can_id)
                    .collect(),
                rx: VecDeque::new(),
                sent: Vec::new(),
                inject: Vec::new(),
                torque_follows: false,
            })
            .collect();
        Hal::new(robot, cfg, BusSet::new(buses)).unwrap()
    }

    fn command(robot: &RobotConfig, seq: u64, kp: f64) -> JointCommandSample {
        let mut c = JointCommandSample {
            joint_count: robot.joints.len() as u32,
            robot_fingerprint: robot.fingerprint(),
            ..Default::default()
        };
        c.header.seq = seq;
        for j in &mut c.joints[..robot.joints.len()] {
            j.kp_nm_per_rad = kp;
            j.kd_nm_s_per_rad = 1.0;
            j.torque_ff_nm = 3.0;
        }
        c
    }

    fn soon() -> u64 {
        ipc_types::monotonic_ns() + 2_000_000
    }

    fn decode_last(h: &mut Hal<FakeBus>, robot: &RobotConfig, joint: usize) -> MitCommand {
        let j = &robot.joints[joint];
        let f = h
            .buses_mut()
            .bus_mut(j.bus)
            .sent
            .iter()
            .rev()
            .find(|f| f.id == u32::from(j.can_id))
            .copied()
            .unwrap();
        mit::decode_command(&f, j.can_id, &MitRanges::from(&j.motor)).unwrap()
    }

    #[test]
    fn startup_enters_motor_mode_on_every_joint_and_fills_the_first_state() {
        let r = RobotConfig::reference();
        let mut h = hal(&r, &[]);
        h.start(1_000_000, 2, &r, &mut UntilDeadline).unwrap();
        for b in 0..r.buses.len() {
            let sent = &h.buses_mut().bus_mut(b).sent;
            assert_eq!(sent.len(), 3);
            assert!(
                sent.iter()
                    .all(|f| mit::parse_special(f) == Some(Special::EnterMotorMode))
            );
        }
        assert!(
            joint_states(h.state())
                .iter()
                .all(|s| s.status() == JointStatus::Fresh)
        );
    }

    #[test]
    fn silent_motor_stops_startup_naming_joint_bus_and_can_id() {
        let r = RobotConfig::reference();
        let mut h = hal(&r, &["right_knee"]);
        let e = h
            .start(1_000_000, 2, &r, &mut UntilDeadline)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("right_knee")
                && e.contains("right_lower")
                && e.contains("vcan3")
                && e.contains("CAN id 4"),
            "{e}"
        );
    }

    #[test]
    fn replies_are_converted_to_joint_space_with_direction_and_offset() {
        let r = RobotConfig::reference();
        let mut h = hal(&r, &[]);
        h.start(1_000_000, 1, &r, &mut UntilDeadline).unwrap();
        let s = *h.cycle(Some(&command(&r, 1, 10.0)), soon());
        for (i, j) in r.joints.iter().enumerate() {
            let js = s.joints[i];
            // The fake motor reports 0.25 rad, −0.5 rad/s, 1.5 N·m in motor space (quantised).
            assert!(
                (js.position_rad - j.direction * (0.25 - j.zero_offset_rad)).abs() < 1e-3,
                "{}",
                j.name
            );
            assert!(
                (js.velocity_rad_s - j.direction * -0.5).abs() < 0.05,
                "{}",
                j.name
            );
            assert!((js.torque_nm - j.direction * 1.5).abs() < 0.1, "{}", j.name);
        }
        assert_eq!(s.command_seq, 1);
    }

    #[test]
    fn one_command_frame_per_joint_on_its_bus_and_id() {
        let r = RobotConfig::reference();
        let mut h = hal(&r, &[]);
        h.start(1_000_000, 1, &r, &mut UntilDeadline).unwrap();
        for b in 0..r.buses.len() {
            h.buses_mut().bus_mut(b).sent.clear();
        }
        h.cycle(Some(&command(&r, 1, 10.0)), soon());
        for (b, _) in r.buses.iter().enumerate() {
            let mut ids: Vec<u32> = h.buses_mut().bus_mut(b).sent.iter().map(|f| f.id).collect();
            ids.sort();
            let mut want: Vec<u32> = r
                .joints
                .iter()
                .filter(|j| j.bus == b)
                .map(|j| u32::from(j.can_id))
                .collect();
            want.sort();
            assert_eq!(ids, want);
        }
        // Motor-space position carries direction and zero offset: joint 0 rad → offset.
        let right_roll = r
            .joints
            .iter()
            .position(|j| j.name == "right_hip_roll")
            .unwrap();
        let m = decode_last(&mut h, &r, right_roll);
        assert!((m.position_rad - 0.05).abs() < 1e-3, "{m:?}");
        assert!(
            (m.torque_nm + 3.0).abs() < 0.05,
            "direction −1 flips torque: {m:?}"
        );
    }

    #[test]
    fn watchdog_commands_damping_after_three_missed_ticks() {
        let r = RobotConfig::reference();
        let mut h = hal(&r, &[]);
        h.start(1_000_000, 1, &r, &mut UntilDeadline).unwrap();
        h.cycle(Some(&command(&r, 1, 10.0)), soon());
        assert!(!h.damping());
        for missed in 1..=2 {
            let s = *h.cycle(None, soon());
            assert_eq!(
                s.hal_flags & hal_flags::DAMPING,
                0,
                "still holding after {missed} missed"
            );
            assert!(
                decode_last(&mut h, &r, 0).kp_nm_per_rad > 9.0,
                "the last command is held"
            );
        }
        let s = *h.cycle(None, soon());
        assert_ne!(s.hal_flags & hal_flags::DAMPING, 0);
        assert_eq!(s.counters.watchdog_trips, 1);
        for j in 0..r.joints.len() {
            let m = decode_last(&mut h, &r, j);
            assert_eq!(m.kp_nm_per_rad, 0.0, "joint {j}");
            assert!((m.kd_nm_s_per_rad - 2.0).abs() < 0.01, "joint {j}: {m:?}");
            assert!(m.torque_nm.abs() < 0.1, "joint {j}: {m:?}");
        }
        // A fresh command ends the damping.
        let s = *h.cycle(Some(&command(&r, 2, 10.0)), soon());
        assert_eq!(s.hal_flags & hal_flags::DAMPING, 0);
        assert_eq!(s.counters.watchdog_trips, 1);
    }

    #[test]
    fn commands_are_limited_whatever_the_controller_sends() {
        let r = RobotConfig::reference();
        let cfg = HalConfig {
            torque_cap: crate::config::TorqueCap::WholeLaw,
            ..HalConfig::default()
        };
        let mut h = hal_with(&r, &[], &cfg);
        h.start(1_000_000, 1, &r, &mut UntilDeadline).unwrap();
        let mut c = command(&r, 1, 10.0);
        c.joints[0].position_rad = 3.0; // left hip yaw limit 0.5
        c.joints[0].torque_ff_nm = 500.0; // AK80-9 / cap 18
        let s = *h.cycle(Some(&c), soon());
        assert_ne!(s.hal_flags & hal_flags::LIMITED, 0);
        assert_ne!(s.joints[0].flags & joint_flags::LIMITED, 0);
        // The whole law is held to the cap at the measured state (0.25 rad, −0.5 rad/s): the
        // set point is pulled in along with the feed-forward.
        let m0 = decode_last(&mut h, &r, 0);
        let law = |m: &MitCommand| {
            m.kp_nm_per_rad * (m.position_rad - 0.25)
                + m.kd_nm_s_per_rad * (m.velocity_rad_s + 0.5)
                + m.torque_nm
        };
        assert!((law(&m0) - 18.0).abs() < 0.1, "{m0:?}: {}", law(&m0));
        assert!(m0.position_rad <= 0.5 + 1e-3, "{m0:?}");
    }

    #[test]
    fn a_command_for_another_robot_description_is_dropped() {
        let r = RobotConfig::reference();
        let mut h = hal(&r, &[]);
        h.start(1_000_000, 1, &r, &mut UntilDeadline).unwrap();
        let mut c = command(&r, 1, 10.0);
        c.robot_fingerprint ^= 1;
        for k in 0..3 {
            c.header.seq = 1 + k;
            let s = *h.cycle(Some(&c), soon());
            assert_ne!(s.hal_flags & hal_flags::FOREIGN_COMMAND, 0);
            assert_eq!(s.counters.foreign_commands, k + 1);
            assert_eq!(s.robot_fingerprint, r.fingerprint());
        }
        assert_eq!(
            h.counters().watchdog_trips,
            0,
            "never commanded: nothing to trip"
        );
        for j in 0..r.joints.len() {
            assert_eq!(decode_last(&mut h, &r, j).kp_nm_per_rad, 0.0, "joint {j}");
        }
    }

    /// Joint `name`'s emulated driver.
    fn driver<'a>(h: &'a mut Hal<FakeBus>, r: &RobotConfig, name: &str) -> &'a mut EmulatedDriver {
        let j = r.joints.iter().find(|j| j.name == name).unwrap();
        let bus = h.buses_mut().bus_mut(j.bus);
        let k = bus
            .drivers
            .iter()
            .position(|d| d.can_id() == j.can_id)
            .unwrap();
        &mut bus.drivers[k]
    }

    #[test]
    fn a_non_finite_value_in_one_joint_damps_every_joint_and_does_not_feed_the_watchdog() {
        let r = RobotConfig::reference();
        let mut h = hal(&r, &[]);
        h.start(1_000_000, 1, &r, &mut UntilDeadline).unwrap();
        let s = *h.cycle(Some(&command(&r, 1, 10.0)), soon());
        assert_eq!(s.hal_flags & hal_flags::DAMPING, 0);
        let mut bad = command(&r, 2, 10.0);
        bad.joints[1].torque_ff_nm = f64::NAN;
        for k in 0..3 {
            let s = *h.cycle(Some(&bad), soon());
            assert_ne!(s.hal_flags & hal_flags::NON_FINITE, 0);
            assert_ne!(s.hal_flags & hal_flags::DAMPING, 0);
            assert_eq!(s.counters.nonfinite_commands, k + 1);
            for j in 0..r.joints.len() {
                assert_eq!(decode_last(&mut h, &r, j).kp_nm_per_rad, 0.0, "joint {j}");
            }
            // It is no command: three of them trip the watchdog as silence would.
            assert_eq!(s.counters.watchdog_trips, u64::from(k == 2));
        }
        let s = *h.cycle(Some(&command(&r, 3, 10.0)), soon());
        assert_eq!(
            s.hal_flags & (hal_flags::NON_FINITE | hal_flags::DAMPING),
            0
        );
        let knee = r.joints.iter().position(|j| j.name == "left_knee").unwrap();
        let m = decode_last(&mut h, &r, knee);
        assert!(
            (m.kp_nm_per_rad - 10.0).abs() < 0.2,
            "{m:?} {:?}",
            s.joints[knee]
        );
    }

    #[test]
    fn a_stray_set_zero_is_flagged_and_counted_once() {
        let r = RobotConfig::reference();
        let knee = r.joints.iter().position(|j| j.name == "left_knee").unwrap();
        let mut h = hal(&r, &[]);
        h.start(1_000_000, 1, &r, &mut UntilDeadline).unwrap();
        let s = *h.cycle(Some(&command(&r, 1, 10.0)), soon());
        let before = s.joints[knee].position_rad;
        let id = r.joints[knee].can_id;
        driver(&mut h, &r, "left_knee").on_frame(&mit::special_frame(id, Special::SetZero));
        let s = *h.cycle(Some(&command(&r, 2, 10.0)), soon());
        assert_ne!(s.joints[knee].flags & joint_flags::IMPLAUSIBLE, 0);
        assert_ne!(s.hal_flags & hal_flags::IMPLAUSIBLE, 0);
        assert_eq!(s.counters.implausible_replies, 1);
        assert!(
            (s.joints[knee].position_rad - before).abs() > 0.2,
            "the jump is reported"
        );
        // The new zero reads steadily from then on: one jump, one count.
        for k in 0..5 {
            let s = *h.cycle(Some(&command(&r, 3 + k, 10.0)), soon());
            assert_eq!(s.counters.implausible_replies, 1, "cycle {k}");
            assert_eq!(s.joints[knee].flags & joint_flags::IMPLAUSIBLE, 0);
        }
    }

    #[test]
    fn with_refuse_a_stray_set_zero_is_never_fed_and_the_joint_is_given_up_for_good() {
        let r = RobotConfig::reference();
        let knee = r.joints.iter().position(|j| j.name == "left_knee").unwrap();
        let cfg = HalConfig {
            implausible_positions: crate::config::ImplausiblePositions::Refuse,
            ..HalConfig::default()
        };
        let mut h = hal_with(&r, &[], &cfg);
        h.start(1_000_000, 1, &r, &mut UntilDeadline).unwrap();
        let s = *h.cycle(Some(&command(&r, 1, 10.0)), soon());
        let before = s.joints[knee].position_rad;
        assert_eq!(s.joints[knee].status(), JointStatus::Fresh);
        let id = r.joints[knee].can_id;
        driver(&mut h, &r, "left_knee").on_frame(&mit::special_frame(id, Special::SetZero));
        let ticks = u64::from(cfg.watchdog_ticks);
        for k in 1..=ticks + 2 {
            let s = *h.cycle(Some(&command(&r, 1 + k, 10.0)), soon());
            // The jumped reading never reaches the controller: the last good one, stale.
            assert_eq!(s.joints[knee].position_rad, before, "cycle {k}");
            assert_eq!(s.joints[knee].status(), JointStatus::Stale, "cycle {k}");
            assert_ne!(s.joints[knee].flags & joint_flags::IMPLAUSIBLE, 0);
            assert_eq!(s.counters.implausible_replies, k);
            // The new zero never becomes plausible: after watchdog_ticks in a row the hal
            // gives up on the joint and damps every joint.
            let gave_up = k >= ticks;
            assert_eq!(
                s.hal_flags & hal_flags::DRIVER_FAULT != 0,
                gave_up,
                "cycle {k}"
            );
            if k > ticks {
                for j in 0..r.joints.len() {
                    assert_eq!(decode_last(&mut h, &r, j).kp_nm_per_rad, 0.0, "joint {j}");
                }
            }
        }
        // The knee reads as before the new zero again (its shaft moved by the offset): the
        // replies are plausible and fed, but the hal does not take the joint back. A latched
        // fault: only a restart of the hal clears it.
        let d = driver(&mut h, &r, "left_knee");
        let shaft = d.shaft();
        d.set_shaft(JointReading {
            position_rad: 2.0 * shaft.position_rad,
            ..shaft
        });
        for k in 0..3 * ticks {
            let s = *h.cycle(Some(&command(&r, 100 + k, 10.0)), soon());
            assert_eq!(s.joints[knee].status(), JointStatus::Fresh, "cycle {k}");
            assert_eq!(
                s.joints[knee].flags & joint_flags::IMPLAUSIBLE,
                0,
                "cycle {k}"
            );
            assert!(
                (s.joints[knee].position_rad - before).abs() < 1e-3,
                "cycle {k}"
            );
            assert_ne!(s.hal_flags & hal_flags::DRIVER_FAULT, 0, "cycle {k}");
            assert_eq!(s.counters.driver_faults, 1, "one fault, held");
            for j in 0..r.joints.len() {
                assert_eq!(decode_last(&mut h, &r, j).kp_nm_per_rad, 0.0, "joint {j}");
            }
        }
    }

    #[test]
    fn a_backlog_of_replies_is_taken_at_once_and_the_newest_wins() {
        let r = RobotConfig::reference();
        let mut h = hal(&r, &[]);
        h.start(1_000_000, 1, &r, &mut UntilDeadline).unwrap();
        let fresh = *h.cycle(Some(&command(&r, 1, 10.0)), soon());
        // Five replies of every joint to earlier frames (drivers that stalled, each shaft 0.05 rad
        // elsewhere back then) wait ahead of this cycle's.
        for j in &r.joints {
            let d = driver(&mut h, &r, &j.name);
            let shaft = d.shaft();
            d.set_shaft(JointReading {
                position_rad: shaft.position_rad + 0.05,
                ..shaft
            });
            let stale: Vec<_> = (0..5)
                .map(|_| {
                    d.on_frame(&mit::special_frame(j.can_id, Special::EnterMotorMode))
                        .unwrap()
                        .reply
                })
                .collect();
            d.set_shaft(shaft);
            h.buses_mut().bus_mut(j.bus).inject.extend(stale);
        }
        let s = *h.cycle(Some(&command(&r, 2, 10.0)), soon());
        for (i, j) in r.joints.iter().enumerate() {
            assert_eq!(
                s.joints[i].position_rad, fresh.joints[i].position_rad,
                "{}: the newest reply wins",
                j.name
            );
        }
        for b in 0..r.buses.len() {
            assert!(
                h.buses_mut().bus_mut(b).rx.is_empty(),
                "a backlog left for the next cycles"
            );
        }
    }

    #[test]
    fn a_driver_that_left_motor_mode_is_noticed_and_reentered() {
        let r = RobotConfig::reference();
        let knee = r.joints.iter().position(|j| j.name == "left_knee").unwrap();
        let id = r.joints[knee].can_id;
        let mut h = hal(&r, &[]);
        for b in 0..r.buses.len() {
            h.buses_mut().bus_mut(b).torque_follows = true;
        }
        h.start(1_000_000, 1, &r, &mut UntilDeadline).unwrap();
        // kp 100 towards 1 rad from 0.25 rad: a loaded knee (75 N·m, cap 140).
        let mut c = command(&r, 1, 100.0);
        for j in &mut c.joints[..r.joints.len()] {
            j.position_rad = 0.3;
        }
        c.joints[knee].position_rad = 1.0;
        for k in 0..100 {
            c.header.seq = 1 + k;
            let s = *h.cycle(Some(&c), soon());
            assert_eq!(s.joints[knee].flags & joint_flags::DISOBEYING, 0);
        }
        driver(&mut h, &r, "left_knee").on_frame(&mit::special_frame(id, Special::ExitMotorMode));
        let mut reentered_at = None;
        for k in 0..200 {
            c.header.seq = 101 + k;
            let s = *h.cycle(Some(&c), soon());
            if s.counters.motor_mode_reentries > 0 && reentered_at.is_none() {
                reentered_at = Some(k);
            }
            if k == 20 {
                assert_ne!(s.joints[knee].flags & joint_flags::DISOBEYING, 0);
            }
        }
        // Re-entered after DISOBEY_CYCLES, once, and obeying again.
        let at = reentered_at.expect("never re-entered");
        assert!((48..=52).contains(&at), "re-entered after {at} cycles");
        let s = *h.state();
        assert_eq!(s.counters.motor_mode_reentries, 1);
        assert_eq!(s.joints[knee].flags & joint_flags::DISOBEYING, 0);
        assert!(driver(&mut h, &r, "left_knee").motor_mode());
        assert!(
            s.joints[knee].torque_nm > 20.0,
            "{}",
            s.joints[knee].torque_nm
        );
        // A driver that leaves motor mode again and again is given up on: every joint damped.
        for k in 0..400 {
            driver(&mut h, &r, "left_knee")
                .on_frame(&mit::special_frame(id, Special::ExitMotorMode));
            c.header.seq = 301 + k;
            h.cycle(Some(&c), soon());
        }
        let s = *h.state();
        assert_eq!(s.counters.motor_mode_reentries, 3);
        assert_eq!(s.counters.driver_faults, 1);
        assert_ne!(s.hal_flags & hal_flags::DRIVER_FAULT, 0);
        for j in 0..r.joints.len() {
            assert_eq!(decode_last(&mut h, &r, j).kp_nm_per_rad, 0.0, "joint {j}");
        }
    }

    #[test]
    fn a_joint_measured_beyond_its_limits_is_damped_and_flagged() {
        let r = RobotConfig::reference();
        let yaw = r
            .joints
            .iter()
            .position(|j| j.name == "left_hip_yaw")
            .unwrap();
        let mut h = hal(&r, &[]);
        let shaft = JointReading {
            position_rad: 1.1, // limits ±0.5
            velocity_rad_s: 0.0,
            torque_nm: 0.0,
        };
        driver(&mut h, &r, "left_hip_yaw").set_shaft(shaft);
        h.start(1_000_000, 1, &r, &mut UntilDeadline).unwrap();
        // kp 200 towards 0 and τ 3 N·m: outwards at 1.1 rad? 200·(0 − 1.1) + 3 < 0: inwards.
        // Make it outwards with a large feed-forward.
        let mut c = command(&r, 1, 200.0);
        c.joints[yaw].torque_ff_nm = 18.0;
        c.joints[yaw].position_rad = 0.5;
        c.joints[yaw].kp_nm_per_rad = 1.0;
        let s = *h.cycle(Some(&c), soon());
        assert_ne!(s.hal_flags & hal_flags::BEYOND_LIMITS, 0);
        assert_ne!(s.joints[yaw].flags & joint_flags::BEYOND_LIMITS, 0);
        assert_eq!(s.counters.beyond_limits, 1);
        let m = decode_last(&mut h, &r, yaw);
        assert_eq!(m.kp_nm_per_rad, 0.0);
        // The other joints follow their commands.
        assert!((decode_last(&mut h, &r, 3).kp_nm_per_rad - 200.0).abs() < 0.1);
    }

    #[test]
    fn missing_reply_marks_the_joint_stale_and_is_counted() {
        let r = RobotConfig::reference();
        let mut h = hal(&r, &[]);
        h.start(1_000_000, 1, &r, &mut UntilDeadline).unwrap();
        let knee = r.joints.iter().position(|j| j.name == "left_knee").unwrap();
        let bus = r.joints[knee].bus;
        h.buses_mut()
            .bus_mut(bus)
            .silent
            .push(r.joints[knee].can_id);
        let s = *h.cycle(Some(&command(&r, 1, 10.0)), soon());
        assert_eq!(s.joints[knee].status(), JointStatus::Stale);
        assert_eq!(s.counters.stale_replies, 1);
        assert_eq!(
            joint_states(&s)
                .iter()
                .filter(|j| j.status() == JointStatus::Fresh)
                .count(),
            11
        );
    }

    #[test]
    fn a_silent_joint_damps_every_joint_until_all_answer_again() {
        let r = RobotConfig::reference();
        let mut h = hal(&r, &[]);
        h.start(1_000_000, 1, &r, &mut UntilDeadline).unwrap();
        let knee = r.joints.iter().position(|j| j.name == "left_knee").unwrap();
        let (bus, id) = (r.joints[knee].bus, r.joints[knee].can_id);
        h.buses_mut().bus_mut(bus).silent.push(id);
        for seq in 1..=3 {
            let s = *h.cycle(Some(&command(&r, seq, 10.0)), soon());
            assert_eq!(
                s.hal_flags & hal_flags::JOINT_LOST,
                0,
                "cycle {seq}: not lost yet"
            );
            assert!(decode_last(&mut h, &r, 0).kp_nm_per_rad > 9.0);
        }
        // Silent for watchdog_ticks cycles: the next cycle damps every joint.
        let s = *h.cycle(Some(&command(&r, 4, 10.0)), soon());
        assert_ne!(s.hal_flags & hal_flags::JOINT_LOST, 0);
        assert_ne!(s.hal_flags & hal_flags::DAMPING, 0);
        assert_eq!(s.counters.joint_loss_trips, 1);
        for j in 0..r.joints.len() {
            assert_eq!(
                decode_last(&mut h, &r, j).kp_nm_per_rad,
                0.0,
                "joint {j} damped"
            );
        }
        assert_eq!(s.joints[knee].status(), JointStatus::Stale);
        // The joint answers again: commands resume on the cycle after.
        h.buses_mut().bus_mut(bus).silent.clear();
        h.cycle(Some(&command(&r, 5, 10.0)), soon());
        let s = *h.cycle(Some(&command(&r, 6, 10.0)), soon());
        assert_eq!(
            s.hal_flags & (hal_flags::JOINT_LOST | hal_flags::DAMPING),
            0
        );
        assert!(decode_last(&mut h, &r, 0).kp_nm_per_rad > 9.0);
        assert_eq!(s.counters.joint_loss_trips, 1);
    }

    #[test]
    fn malformed_and_unknown_frames_are_counted_and_dropped() {
        let r = RobotConfig::reference();
        let mut h = hal(&r, &[]);
        h.start(1_000_000, 1, &r, &mut UntilDeadline).unwrap();
        let junk = vec![
            CanFrame::new(0, &[1, 2, 3]).unwrap(), // host id, too short: malformed
            CanFrame::new(0, &[77, 0, 0, 0, 0, 0, 0, 0]).unwrap(), // unknown motor id 77
            CanFrame::new(0x123, &[1, 0, 0, 0, 0, 0, 0, 0]).unwrap(), // not addressed to the host
            CanFrame {
                id: 0x1234_5678,
                len: 8,
                data: [0; 8],
                extended: true,
                rtr: false,
            },
        ];
        h.buses_mut().bus_mut(0).inject = junk;
        let s = *h.cycle(Some(&command(&r, 1, 10.0)), soon());
        assert_eq!(s.counters.frames_malformed, 1);
        assert_eq!(s.counters.frames_unknown, 3);
        assert!(
            joint_states(&s)
                .iter()
                .all(|j| j.status() == JointStatus::Fresh)
        );
    }

    #[test]
    fn shutdown_damps_then_leaves_motor_mode() {
        let r = RobotConfig::reference();
        let mut h = hal(&r, &[]);
        h.start(1_000_000, 1, &r, &mut UntilDeadline).unwrap();
        h.cycle(Some(&command(&r, 1, 10.0)), soon());
        h.shutdown(1_000_000, &mut UntilDeadline);
        for b in 0..r.buses.len() {
            let sent = &h.buses_mut().bus_mut(b).sent;
            let tail = &sent[sent.len() - 6..];
            for f in &tail[..3] {
                let j = r
                    .joints
                    .iter()
                    .find(|j| j.bus == b && u32::from(j.can_id) == f.id)
                    .unwrap();
                let m = mit::decode_command(f, j.can_id, &MitRanges::from(&j.motor)).unwrap();
                assert_eq!(m.kp_nm_per_rad, 0.0);
                assert!(m.kd_nm_s_per_rad > 1.9);
            }
            assert!(
                tail[3..]
                    .iter()
                    .all(|f| mit::parse_special(f) == Some(Special::ExitMotorMode))
            );
        }
    }

    #[test]
    fn with_hold_a_silent_controller_gets_the_measured_pose_held_then_damping() {
        let r = RobotConfig::reference();
        let cfg = HalConfig {
            on_controller_loss: crate::absence::ControllerLoss::Hold,
            hold_s: 0.005,
            ..HalConfig::default()
        };
        let mut h = hal_with(&r, &[], &cfg);
        h.start(1_000_000, 1, &r, &mut UntilDeadline).unwrap();
        h.cycle(Some(&command(&r, 1, 10.0)), soon());
        let measured: Vec<f64> = h.state().joints[..r.joints.len()]
            .iter()
            .map(|j| j.position_rad)
            .collect();
        for _ in 0..2 {
            h.cycle(None, soon());
        }
        // The watchdog trips on the third missed cycle: 5 cycles of hold, then damping.
        for k in 0..5 {
            let s = *h.cycle(None, soon());
            assert_eq!(
                s.hal_flags & (hal_flags::HOLDING | hal_flags::DAMPING),
                hal_flags::HOLDING,
                "hold cycle {k}"
            );
            for (j, q) in measured.iter().enumerate() {
                let m = decode_last(&mut h, &r, j);
                let kp = cfg
                    .hold_kp_nm_per_rad
                    .min(r.joints[j].motor.kp_max_nm_per_rad);
                assert!((m.kp_nm_per_rad - kp).abs() < 0.2, "joint {j}: {m:?}");
                assert!(m.torque_nm.abs() < 0.1, "joint {j}: {m:?}");
                // The frame is in motor space: back to joint space through the map.
                let joint_q =
                    r.joints[j].direction * (m.position_rad - r.joints[j].zero_offset_rad);
                assert!(
                    (joint_q - q).abs() < 1e-3,
                    "joint {j}: holds {joint_q}, measured {q}"
                );
            }
        }
        let s = *h.cycle(None, soon());
        assert_eq!(
            s.hal_flags & (hal_flags::HOLDING | hal_flags::DAMPING),
            hal_flags::DAMPING,
            "the hold is bounded"
        );
        assert_eq!(decode_last(&mut h, &r, 0).kp_nm_per_rad, 0.0);
        assert_eq!(s.counters.watchdog_trips, 1);
    }

    #[test]
    fn a_joint_lost_during_a_hold_suspends_it_and_the_hold_resumes_where_the_joints_are() {
        let r = RobotConfig::reference();
        let cfg = HalConfig {
            on_controller_loss: crate::absence::ControllerLoss::Hold,
            hold_s: 1.0,
            ..HalConfig::default()
        };
        let mut h = hal_with(&r, &[], &cfg);
        h.start(1_000_000, 1, &r, &mut UntilDeadline).unwrap();
        h.cycle(Some(&command(&r, 1, 10.0)), soon());
        for _ in 0..3 {
            h.cycle(None, soon());
        }
        let s = *h.cycle(None, soon());
        assert_ne!(s.hal_flags & hal_flags::HOLDING, 0, "holding");
        // The knee's driver falls silent (a stalled bus): every joint damped, hold or not.
        let knee = r.joints.iter().position(|j| j.name == "left_knee").unwrap();
        let (id, bus) = (r.joints[knee].can_id, r.joints[knee].bus);
        h.buses_mut().bus_mut(bus).silent.push(id);
        for _ in 0..cfg.watchdog_ticks + 2 {
            h.cycle(None, soon());
        }
        let s = *h.state();
        assert_eq!(
            s.hal_flags & (hal_flags::HOLDING | hal_flags::DAMPING | hal_flags::JOINT_LOST),
            hal_flags::DAMPING | hal_flags::JOINT_LOST
        );
        assert_eq!(decode_last(&mut h, &r, 0).kp_nm_per_rad, 0.0);
        // Meanwhile the joints moved; the knee answers again: the hold resumes, at the pose
        // measured now.
        for j in &r.joints {
            let d = driver(&mut h, &r, &j.name);
            let shaft = d.shaft();
            d.set_shaft(JointReading {
                position_rad: shaft.position_rad + 0.04,
                ..shaft
            });
        }
        h.buses_mut().bus_mut(bus).silent.clear();
        h.cycle(None, soon());
        let measured: Vec<f64> = h.state().joints[..r.joints.len()]
            .iter()
            .map(|j| j.position_rad)
            .collect();
        let s = *h.cycle(None, soon());
        assert_eq!(
            s.hal_flags & (hal_flags::HOLDING | hal_flags::DAMPING),
            hal_flags::HOLDING,
            "the hold resumed"
        );
        for (j, q) in measured.iter().enumerate() {
            let m = decode_last(&mut h, &r, j);
            assert!(m.kp_nm_per_rad > 0.0, "joint {j}: {m:?}");
            let joint_q = r.joints[j].direction * (m.position_rad - r.joints[j].zero_offset_rad);
            assert!(
                (joint_q - q).abs() < 1e-3,
                "joint {j}: holds {joint_q}, measured {q}"
            );
        }
        assert_eq!(s.counters.watchdog_trips, 1);
    }
}
