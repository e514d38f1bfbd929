//! The hal process: opens the buses, starts the motors, then cycles on each new command sample
//! (or on the watchdog's deadline) and publishes joint states and its own telemetry, until
//! SIGINT/SIGTERM. In lockstep it cycles once per controller answer and hands each cycle's
//! frames to the plant explicitly.

use crate::bus::{AnyBus, Backend, BusSet};
use crate::busload;
use crate::config::HalConfig;
use crate::cycle::{Batch, BatchKind, Hal, HalError, ReplyWait, UntilDeadline};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use ipc_types::ring::ShmRing;
use ipc_types::services::{self as svc};
use ipc_types::timing::{LoopTimer, TimingSample, metric, source};
use ipc_types::{
    HalTelemetry, Header, JointCommandSample, JointStateSample, LockstepBatch, LockstepHold,
};
use keel_robot::RobotConfig;

use keel_daemon::supervisor::{Health, Supervisor, SupervisorConfig};
pub use keel_daemon::{Clock, Options};

/// Error of [`run`].
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// Config.
    #[error(transparent)]
    Config(#[from] keel_robot::ConfigError),
    /// Bus load over 100%.
    #[error(transparent)]
    BusLoad(#[from] busload::BusLoadError),
    /// Opening a bus.
    #[error(transparent)]
    Open(#[from] crate::bus::OpenError),
    /// Start-up.
    #[error(transparent)]
    Hal(#[from] HalError),
    /// iceoryx2.
    #[error(transparent)]
    Ipc(#[from] svc::IpcError),
    /// The telemetry ring.
    #[error(transparent)]
    Ring(#[from] ipc_types::ring::RingError),
    /// The supervisor thread could not be started.
    #[error("starting the supervisor thread: {0}")]
    Thread(std::io::Error),
    /// `[hal.realtime] required = true` and the real-time settings were refused.
    #[error(transparent)]
    Realtime(#[from] keel_daemon::RealtimeError),
}

/// Runs the hal until a termination signal. Returns after damping and leaving motor mode.
pub fn run(robot: &RobotConfig, opts: &Options) -> Result<(), RunError> {
    let cfg = HalConfig::from_robot(robot)?;
    for warn in busload::check_bus_loads(robot, cfg.rate_hz)? {
        tracing::warn!(
            "bus `{}` ({}) worst-case load {:.0}% at {} Hz: above 85%, little margin for retransmissions",
            warn.name,
            warn.interface,
            warn.load * 100.0,
            cfg.rate_hz
        );
    }
    let mut buses = Vec::with_capacity(robot.buses.len());
    for b in &robot.buses {
        let mut bus = AnyBus::open(&b.interface, &opts.instance)?;
        bus.set_wakeups(opts.clock == Clock::RealTime);
        buses.push(bus);
    }
    let backend = robot.buses.first().map(|b| Backend::of(&b.interface));
    tracing::info!(
        "hal: {} joints on {} buses ({:?})",
        robot.joints.len(),
        robot.buses.len(),
        backend
    );

    let node = svc::node(&opts.instance)?;
    let ports = Ports {
        commands: svc::BoardReader::<JointCommandSample>::open(&node, svc::JOINT_COMMAND)?,
        command_event: svc::listener(&node, svc::JOINT_COMMAND_EVENT)?,
        states: svc::BoardWriter::<JointStateSample>::open(&node, svc::JOINT_STATE)?,
        state_event: svc::notifier(&node, svc::JOINT_STATE_EVENT)?,
        telemetry: ShmRing::<HalTelemetry>::open(
            &opts.instance,
            svc::HAL_TELEMETRY_RING,
            svc::STREAM_CAPACITY,
        )?,
        health: Health::new(),
    };
    let supervisor = Supervisor::spawn(
        "keel-hal",
        ports.health.clone(),
        {
            let (robot, instance) = (robot.clone(), opts.instance.clone());
            move || crate::events::HalWatch::new(&robot, &instance)
        },
        SupervisorConfig::default(),
    )
    .map_err(RunError::Thread)?;
    if ports.states.slot() > 0 {
        tracing::warn!(
            "hal: `{}`: writer slot {} (earlier hal(s) died holding the slots below)",
            svc::JOINT_STATE,
            ports.states.slot()
        );
    }
    let mut timer = HalTimer::open(&opts.instance)?;
    let lockstep_timeout = (cfg.lockstep_timeout_ms * 1e6) as u64;
    let mut handoff = match opts.clock {
        Clock::Lockstep => Some(LockstepHandoff::open(&node, lockstep_timeout)?),
        Clock::RealTime => None,
    };

    let mut hal = Hal::new(robot, &cfg, BusSet::new(buses))?;
    let startup_timeout_ns = (cfg.startup_reply_timeout_ms * 1e6) as u64;
    let started = match handoff.as_mut() {
        Some(h) => hal.start(startup_timeout_ns, cfg.startup_attempts, robot, h),
        None => hal.start(
            startup_timeout_ns,
            cfg.startup_attempts,
            robot,
            &mut UntilDeadline,
        ),
    };
    if let Err(HalError::Interrupted) = started {
        // Some motors may be in motor mode already: leave it before going.
        tracing::info!("hal: termination requested during start-up: leaving motor mode");
        shut_down(&mut hal, handoff.as_mut(), startup_timeout_ns);
        supervisor.stop();
        return Ok(());
    }
    started?;
    tracing::info!("hal: all {} motors in motor mode", robot.joints.len());

    let rt = keel_daemon::apply_realtime("keel-hal", &cfg.realtime);
    rt.check("keel-hal", &cfg.realtime)?;
    ports.states.write(*hal.state());
    let _ = ports.state_event.notify();
    // Every motor answered and is in motor mode: ready for systemd.
    ports.health.set_ready();
    match handoff.as_mut() {
        Some(h) => run_lockstep(&mut hal, &ports, &mut timer, h),
        None => run_realtime(&mut hal, &ports, &mut timer, &cfg),
    }
    timer.timer.end_cycle(&timer.ring, true);
    // Not waited for here: the damping frames below must follow the last cycle within the
    // drivers' timeout, whatever the supervisor thread's scheduling.
    supervisor.begin_stop();
    tracing::info!("hal: termination requested: damping, leaving motor mode");
    shut_down(&mut hal, handoff.as_mut(), startup_timeout_ns);
    let mut last = *hal.state();
    last.hal_flags |= ipc_types::hal_flags::SHUTDOWN | ipc_types::hal_flags::DAMPING;
    ports.states.write(last);
    supervisor.stop();
    Ok(())
}

/// Damping, then "exit motor mode", each batch waited for.
fn shut_down(hal: &mut Hal<AnyBus>, handoff: Option<&mut LockstepHandoff>, reply_timeout_ns: u64) {
    match handoff {
        Some(h) => {
            // The termination request must not cut these waits short: the plant still answers
            // when `keel sim` stops the daemons in order. But when `keel sim` itself died, the
            // plant got the same SIGTERM: a short guard then keeps the hal from outliving
            // everything by two full lockstep guards.
            h.shutting_down = true;
            h.guard_ns = h.guard_ns.min(LOCKSTEP_SHUTDOWN_GUARD_NS);
            let guard_ns = h.guard_ns;
            hal.shutdown(guard_ns, h)
        }
        None => hal.shutdown(reply_timeout_ns, &mut UntilDeadline),
    }
}

/// Longest wait for the plant's answer to each of the two shutdown batches in lockstep, ns
/// (a live plant answers in microseconds).
const LOCKSTEP_SHUTDOWN_GUARD_NS: u64 = 1_000_000_000;

/// The hal's iceoryx2 ports and rings towards the controller and monitors.
struct Ports {
    commands: svc::BoardReader<JointCommandSample>,
    command_event: Listener<ipc::Service>,
    states: svc::BoardWriter<JointStateSample>,
    state_event: Notifier<ipc::Service>,
    telemetry: ShmRing<HalTelemetry>,
    /// What the supervisor thread (systemd readiness and watchdog) learns from the loop.
    health: std::sync::Arc<Health>,
}

impl Ports {
    fn publish(&self, hal: &Hal<AnyBus>, timing: &CycleTiming, timer: &mut HalTimer) {
        let state = hal.state();
        self.states.write(*state);
        self.health.progress(state.counters.cycles);
        self.health
            .set_faulted(state.hal_flags & ipc_types::hal_flags::JOINT_LOST != 0);
        let _ = self.state_event.notify();
        let published = ipc_types::monotonic_ns();
        timer
            .timer
            .record(HalTimer::CYCLE, published - timing.start_ns);
        timer.last_state = (state.header.seq, state.header.stamp_ns);
        self.telemetry.push(&HalTelemetry {
            header: state.header,
            cycle: state.counters.cycles,
            command_handoff_ns: timing.command_handoff_ns,
            send_ns: timing.sent_ns - timing.start_ns,
            reply_wait_ns: timing.replied_ns - timing.sent_ns,
            finish_ns: published.saturating_sub(timing.replied_ns),
            counters: state.counters,
            cycle_start_ns: timing.start_ns,
            frames_sent_ns: timing.sent_ns,
            replies_in_ns: timing.replied_ns,
            command_stamp_ns: timing.command_stamp_ns,
            command_state_seq: timing.command_state_seq,
            wake_lateness_ns: timing.wake_lateness_ns,
            turnaround_ns: timing.turnaround_ns,
        });
        timer.timer.end_cycle(&timer.ring, false);
    }
}

/// Wall-clock marks of one cycle, for [`HalTelemetry`] and the hal's histograms.
#[derive(Debug, Clone, Copy, Default)]
struct CycleTiming {
    command_handoff_ns: u64,
    start_ns: u64,
    sent_ns: u64,
    replied_ns: u64,
    command_stamp_ns: u64,
    command_state_seq: u64,
    wake_lateness_ns: u64,
    turnaround_ns: u64,
}

/// The hal's self-timing (docs/tools.md): fixed histograms of wake-up lateness, reply round
/// trip, state-to-command turnaround and cycle time, recorded every cycle and published on the
/// timing ring. Nothing here allocates after [`HalTimer::open`].
struct HalTimer {
    timer: LoopTimer<4>,
    ring: ShmRing<TimingSample>,
    /// Sequence and stamp of the last published joint state.
    last_state: (u64, u64),
}

impl HalTimer {
    const WAKEUP: usize = 0;
    const REPLY_RTT: usize = 1;
    const TURNAROUND: usize = 2;
    const CYCLE: usize = 3;

    fn open(instance: &str) -> Result<Self, ipc_types::ring::RingError> {
        Ok(Self {
            timer: LoopTimer::new(
                source::HAL,
                [
                    metric::WAKEUP,
                    metric::REPLY_RTT,
                    metric::TURNAROUND,
                    metric::CYCLE,
                ],
            ),
            ring: ShmRing::open(instance, svc::TIMING_RING, svc::TIMING_CAPACITY)?,
            last_state: (0, 0),
        })
    }
}

/// Reads the command board: the sample when its sequence number is new since the last call.
struct NewCommands<'a> {
    board: &'a svc::BoardReader<JointCommandSample>,
    last_seq: u64,
}

impl<'a> NewCommands<'a> {
    fn new(board: &'a svc::BoardReader<JointCommandSample>) -> Self {
        Self {
            board,
            last_seq: board.read().header.seq,
        }
    }

    /// allocates: no, blocks: no.
    fn take(&mut self) -> Option<JointCommandSample> {
        let c = self.board.read();
        (c.header.seq != self.last_seq).then(|| {
            self.last_seq = c.header.seq;
            c
        })
    }
}

/// One cycle on `fresh`, its replies got by `wait`, published with its timing. `trigger_ns`
/// is when the cycle should have started: the command's stamp, or the period's deadline.
fn cycle(
    hal: &mut Hal<AnyBus>,
    ports: &Ports,
    timer: &mut HalTimer,
    fresh: Option<&JointCommandSample>,
    trigger_ns: u64,
    reply_deadline_ns: u64,
    wait: &mut impl ReplyWait<AnyBus>,
) {
    let start = ipc_types::monotonic_ns();
    let sent = hal.send_cycle(fresh);
    let sent_at = ipc_types::monotonic_ns();
    wait.await_replies(
        hal,
        Batch {
            kind: BatchKind::Period,
            sent,
            deadline_ns: reply_deadline_ns,
        },
    );
    let replied = ipc_types::monotonic_ns();
    hal.finish_cycle();
    let wake_lateness_ns = start.saturating_sub(trigger_ns);
    let turnaround_ns = match fresh {
        Some(c) if c.state_seq != 0 && c.state_seq == timer.last_state.0 => {
            start.saturating_sub(timer.last_state.1)
        }
        _ => 0,
    };
    timer.timer.record(HalTimer::WAKEUP, wake_lateness_ns);
    timer.timer.record(HalTimer::REPLY_RTT, replied - sent_at);
    if turnaround_ns > 0 {
        timer.timer.record(HalTimer::TURNAROUND, turnaround_ns);
    }
    ports.publish(
        hal,
        &CycleTiming {
            command_handoff_ns: fresh.map_or(0, |c| start.saturating_sub(c.header.stamp_ns)),
            start_ns: start,
            sent_ns: sent_at,
            replied_ns: replied,
            command_stamp_ns: fresh.map_or(0, |c| c.header.stamp_ns),
            command_state_seq: fresh.map_or(0, |c| c.state_seq),
            wake_lateness_ns,
            turnaround_ns,
        },
        timer,
    );
}

/// Real time: one cycle per command, or per period (plus a quarter of grace) without one.
fn run_realtime(hal: &mut Hal<AnyBus>, ports: &Ports, timer: &mut HalTimer, cfg: &HalConfig) {
    let period = cfg.period_ns();
    let mut commands = NewCommands::new(&ports.commands);
    let mut last_cycle = ipc_types::monotonic_ns();
    // Until the first command, and once a command is late, cycles follow the period exactly,
    // damping every joint: the drivers must hear from us well within their ~25 ms timeout.
    let mut missing = true;
    while !keel_daemon::terminate_requested() {
        // A quarter period of grace keeps a slightly late command from causing a double
        // cycle; the watchdog still trips after `watchdog_ticks` missed periods.
        let wait_deadline = last_cycle + period + if missing { 0 } else { period / 4 };
        let mut fresh = commands.take();
        while fresh.is_none()
            && ipc_types::monotonic_ns() < wait_deadline
            && !keel_daemon::terminate_requested()
        {
            svc::wait_until(&ports.command_event, wait_deadline);
            fresh = commands.take();
        }
        missing = fresh.is_none();
        let start = ipc_types::monotonic_ns();
        let reply_deadline = start + (period as f64 * cfg.reply_deadline_fraction) as u64;
        let trigger = fresh.as_ref().map_or(wait_deadline, |c| c.header.stamp_ns);
        cycle(
            hal,
            ports,
            timer,
            fresh.as_ref(),
            trigger,
            reply_deadline,
            &mut UntilDeadline,
        );
        last_cycle = start;
    }
}

/// Lockstep: one cycle per controller answer, each batch of frames handed to the plant through
/// [`LockstepHandoff`]. Before the controller's first command the hal waits without a guard,
/// so the simulation starts at the same simulated instant however slowly the controller comes
/// up (the plant's time stands still meanwhile); after it, `guard_ns` only ends a wait on a
/// controller that stopped answering, and such a wait is counted (`lockstep_stalls`).
fn run_lockstep(
    hal: &mut Hal<AnyBus>,
    ports: &Ports,
    timer: &mut HalTimer,
    handoff: &mut LockstepHandoff,
) {
    let mut commands = NewCommands::new(&ports.commands);
    let mut commanded = false;
    let mut waiting_since = ipc_types::monotonic_ns();
    while !keel_daemon::terminate_requested() {
        let guard = commanded.then(|| ipc_types::monotonic_ns().saturating_add(handoff.guard_ns));
        let mut fresh = commands.take();
        while fresh.is_none() && !keel_daemon::terminate_requested() {
            let now = ipc_types::monotonic_ns();
            if guard.is_some_and(|g| now >= g) {
                hal.count_lockstep_stall();
                break;
            }
            // (A termination request ends this wait through the loop condition, uncounted.)
            if !commanded && now - waiting_since > 5_000_000_000 {
                tracing::info!("hal: lockstep: waiting for the controller's first command");
                waiting_since = now;
            }
            wait_taking_frames(
                hal,
                &ports.command_event,
                guard.unwrap_or(now + 100_000_000),
            );
            fresh = commands.take();
        }
        if keel_daemon::terminate_requested() {
            break;
        }
        commanded |= fresh.is_some();
        handoff.hold_while_asked(hal);
        let trigger = fresh
            .as_ref()
            .map_or_else(ipc_types::monotonic_ns, |c| c.header.stamp_ns);
        cycle(hal, ports, timer, fresh.as_ref(), trigger, 0, handoff);
    }
}

/// Waits for `listener` until `deadline_ns`, taking the frames that arrive meanwhile: traffic
/// from other nodes (or a flood) must not pile up in a receive buffer until the kernel drops
/// the next cycle's replies.
fn wait_taking_frames(hal: &mut Hal<AnyBus>, listener: &Listener<ipc::Service>, deadline_ns: u64) {
    if hal
        .buses_mut()
        .wait_with(svc::listener_fd(listener), deadline_ns)
    {
        svc::drain(listener);
    }
    hal.take_received();
}

/// The hal's side of the lockstep hand-offs with the plant (see [`LockstepBatch`]): each batch
/// is announced, and its replies are taken once the plant says it answered them. `guard_ns`
/// ends a wait on a plant that stopped answering; such a wait is counted (`lockstep_stalls`).
struct LockstepHandoff {
    sent: svc::BoardWriter<LockstepBatch>,
    sent_event: Notifier<ipc::Service>,
    done: svc::BoardReader<LockstepBatch>,
    done_event: Listener<ipc::Service>,
    hold: svc::BoardReader<LockstepHold>,
    hold_event: Listener<ipc::Service>,
    batch: u64,
    guard_ns: u64,
    /// The hal is shutting down: waits end at the guard only, not at the termination request.
    shutting_down: bool,
}

impl LockstepHandoff {
    fn open(node: &Node<ipc::Service>, guard_ns: u64) -> Result<Self, svc::IpcError> {
        let done = svc::BoardReader::<LockstepBatch>::open(node, svc::LOCKSTEP_DONE)?;
        let batch = done.read().batch;
        Ok(Self {
            sent: svc::BoardWriter::<LockstepBatch>::open(node, svc::LOCKSTEP_SENT)?,
            sent_event: svc::notifier(node, svc::LOCKSTEP_SENT_EVENT)?,
            done,
            done_event: svc::listener(node, svc::LOCKSTEP_DONE_EVENT)?,
            hold: svc::BoardReader::<LockstepHold>::open(node, svc::LOCKSTEP_HOLD)?,
            hold_event: svc::listener(node, svc::LOCKSTEP_HOLD_EVENT)?,
            batch,
            guard_ns,
            shutting_down: false,
        })
    }

    /// Waits, before the next cycle, for as long as the launcher holds the simulation at the
    /// cycle count reached ([`LockstepHold`]). allocates: no; blocks: while held.
    fn hold_while_asked(&self, hal: &mut Hal<AnyBus>) {
        loop {
            let at = self.hold.read().hold_at_cycle;
            if at == 0 || hal.counters().cycles < at || keel_daemon::terminate_requested() {
                return;
            }
            wait_taking_frames(
                hal,
                &self.hold_event,
                ipc_types::monotonic_ns() + 100_000_000,
            );
        }
    }
}

impl ReplyWait<AnyBus> for LockstepHandoff {
    fn await_replies(&mut self, hal: &mut Hal<AnyBus>, batch: Batch) {
        self.batch += 1;
        self.sent.write(LockstepBatch {
            header: Header {
                seq: self.batch,
                stamp_ns: ipc_types::monotonic_ns(),
            },
            batch: self.batch,
            joint_mask: batch.sent,
            kind: match batch.kind {
                BatchKind::Period => LockstepBatch::PERIOD,
                BatchKind::Control => LockstepBatch::CONTROL,
            },
            reserved: 0,
        });
        let _ = self.sent_event.notify();
        let guard = ipc_types::monotonic_ns().saturating_add(self.guard_ns);
        let answered = loop {
            let a = self.done.read();
            if a.batch == self.batch {
                break Some(a.joint_mask);
            }
            if keel_daemon::terminate_requested() && !self.shutting_down {
                break None; // stopping: the cycle's replies no longer matter
            }
            if ipc_types::monotonic_ns() >= guard {
                hal.count_lockstep_stall();
                break None;
            }
            wait_taking_frames(hal, &self.done_event, guard);
        };
        hal.take_received();
        // On SocketCAN a reply's delivery may trail the plant's answer by a moment.
        if let Some(mask) = answered
            && !hal.all_replied(mask)
        {
            hal.collect_replies(
                mask,
                ipc_types::monotonic_ns().saturating_add(self.guard_ns),
            );
            if !hal.all_replied(mask) {
                hal.count_lockstep_stall();
            }
        }
    }
}
