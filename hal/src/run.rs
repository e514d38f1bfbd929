//! The hal process: opens the buses, starts the motors, then cycles on each new command sample
//! (or on the watchdog's deadline) and publishes joint states, until SIGINT/SIGTERM.

use crate::bus::{AnyBus, Backend, BusSet};
use crate::busload;
use crate::config::HalConfig;
use crate::cycle::{Hal, HalError};
use ipc_types::process;
use ipc_types::robot::RobotConfig;
use ipc_types::services::{self as svc};
use ipc_types::{JointCommandSample, JointStateSample};

pub use ipc_types::process::Clock;

/// Process options from the command line.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// Shared-memory instance.
    pub instance: String,
    /// Pacing.
    pub clock: Clock,
}

/// Error of [`run`].
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// Config.
    #[error(transparent)]
    Config(#[from] ipc_types::robot::ConfigError),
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
}

/// Runs the hal until a termination signal. Returns after damping and leaving motor mode.
pub fn run(robot: &RobotConfig, opts: &RunOptions) -> Result<(), RunError> {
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
        buses.push(AnyBus::open(&b.interface, &opts.instance)?);
    }
    let backend = robot.buses.first().map(|b| Backend::of(&b.interface));
    tracing::info!(
        "hal: {} joints on {} buses ({:?})",
        robot.joints.len(),
        robot.buses.len(),
        backend
    );

    let node = svc::node(&opts.instance)?;
    let commands = svc::BoardReader::<JointCommandSample>::open(&node, svc::JOINT_COMMAND)?;
    let command_event = svc::listener(&node, svc::JOINT_COMMAND_EVENT)?;
    let states = svc::BoardWriter::<JointStateSample>::open(&node, svc::JOINT_STATE)?;
    let state_event = svc::notifier(&node, svc::JOINT_STATE_EVENT)?;

    let mut hal = Hal::new(robot, &cfg, BusSet::new(buses))?;
    let startup_timeout_ns = (cfg.startup_reply_timeout_ms * 1e6) as u64;
    hal.start(startup_timeout_ns, cfg.startup_attempts, robot)?;
    tracing::info!("hal: all {} motors in motor mode", robot.joints.len());

    let _rt = process::apply_realtime("keel-hal", &cfg.realtime);
    let period = cfg.period_ns();
    let lockstep_timeout = (cfg.lockstep_timeout_ms * 1e6) as u64;
    states.write(*hal.state());
    let _ = state_event.notify();
    // A command counts as fresh when its sequence number is new (the board keeps the last one).
    let mut last_seq = commands.read().header.seq;
    let mut newest = || {
        let c = commands.read();
        (c.header.seq != last_seq).then(|| {
            last_seq = c.header.seq;
            c
        })
    };

    let mut last_cycle = ipc_types::monotonic_ns();
    // Until the first command, and once a command is late, cycles follow the period exactly,
    // damping every joint: the drivers must hear from us well within their ~25 ms timeout.
    let mut missing = true;
    while !process::terminate_requested() {
        let wait_deadline = match opts.clock {
            Clock::Lockstep => ipc_types::monotonic_ns() + lockstep_timeout,
            // A quarter period of grace keeps a slightly late command from causing a
            // double cycle; the watchdog still trips after `watchdog_ticks` missed periods.
            Clock::RealTime if missing => last_cycle + period,
            Clock::RealTime => last_cycle + period + period / 4,
        };
        let mut fresh = newest();
        while fresh.is_none()
            && ipc_types::monotonic_ns() < wait_deadline
            && !process::terminate_requested()
        {
            svc::wait_until(&command_event, wait_deadline);
            fresh = newest();
        }
        missing = fresh.is_none();
        let start = ipc_types::monotonic_ns();
        let reply_deadline = match opts.clock {
            Clock::Lockstep => start + lockstep_timeout,
            Clock::RealTime => start + (period as f64 * cfg.reply_deadline_fraction) as u64,
        };
        let state = *hal.cycle(fresh.as_ref(), reply_deadline);
        last_cycle = start;
        states.write(state);
        let _ = state_event.notify();
    }
    tracing::info!("hal: termination requested: damping, leaving motor mode");
    // In lockstep the simulated drivers may answer slowly (e.g. under emulation): wait as long
    // as for any lockstep reply, so every shutdown frame is answered before we go.
    hal.shutdown(match opts.clock {
        Clock::Lockstep => lockstep_timeout,
        Clock::RealTime => startup_timeout_ns,
    });
    let mut last = *hal.state();
    last.hal_flags |= ipc_types::hal_flags::SHUTDOWN | ipc_types::hal_flags::DAMPING;
    states.write(last);
    Ok(())
}
