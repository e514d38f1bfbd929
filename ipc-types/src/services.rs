//! The one place that names Keel's iceoryx2 services, and builds the iceoryx2 configuration every
//! Keel process uses.
//!
//! Several simulated robots can run side by side (parallel integration tests): each is an
//! *instance*, and the instance name becomes the iceoryx2 file prefix, so their shared-memory
//! resources never meet. The configuration is built in code rather than read from an
//! `iceoryx2.toml`, so no process depends on a file being installed (docs/transport.md).

use iceoryx2::config::Config;
use iceoryx2::node::Node;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;

/// Instance used when none is given.
pub const DEFAULT_INSTANCE: &str = "default";

/// Joint commands, controller → hal.
pub const JOINT_COMMAND: &str = "keel/joint_command";
/// Event raised after each joint command sample.
pub const JOINT_COMMAND_EVENT: &str = "keel/joint_command/event";
/// Joint states, hal → controller.
pub const JOINT_STATE: &str = "keel/joint_state";
/// Event raised after each joint state sample.
pub const JOINT_STATE_EVENT: &str = "keel/joint_state/event";
/// Lockstep hand-off, hal → plant: a cycle's frames are on the bus (simulation only).
pub const LOCKSTEP_SENT: &str = "keel/lockstep/sent";
/// Event raised after each [`LOCKSTEP_SENT`] hand-off.
pub const LOCKSTEP_SENT_EVENT: &str = "keel/lockstep/sent/event";
/// Lockstep hand-off, plant → hal: the cycle's frames are answered and the period simulated.
pub const LOCKSTEP_DONE: &str = "keel/lockstep/done";
/// Event raised after each [`LOCKSTEP_DONE`] hand-off.
pub const LOCKSTEP_DONE_EVENT: &str = "keel/lockstep/done/event";
/// Lockstep hold, launcher → hal: stop at a simulated instant until released.
pub const LOCKSTEP_HOLD: &str = "keel/lockstep/hold";
/// Event raised after each change of [`LOCKSTEP_HOLD`].
pub const LOCKSTEP_HOLD_EVENT: &str = "keel/lockstep/hold/event";
/// Base velocity command (`/cmd_vel`): publish-subscribe of [`crate::VelocityCommand`], any
/// number of publishers, the controller subscribes.
pub const CMD_VEL: &str = "keel/cmd_vel";
/// The controller's [`crate::CommandAck`] of the newest command it took (blackboard).
pub const CMD_VEL_ACK: &str = "keel/cmd_vel/ack";
/// The robot state (`/zmp_state`): blackboard of [`crate::RobotState`], written every tick.
pub const ROBOT_STATE: &str = "keel/robot_state";
/// Event raised after each write of [`ROBOT_STATE`].
pub const ROBOT_STATE_EVENT: &str = "keel/robot_state/event";
/// Publishers [`CMD_VEL`] admits at once.
pub const MAX_COMMAND_PUBLISHERS: usize = 8;

/// Ring carrying the frames of the emulated CAN bus named `bus` (the part after `shm:`).
pub fn can_bus_frames(bus: &str) -> String {
    format!("can_{bus}")
}

/// Event raised after frames were written to the emulated CAN bus named `bus`.
pub fn can_bus_event(bus: &str) -> String {
    format!("keel/can/{bus}/event")
}

/// Most readers a Keel blackboard or listeners an event service accepts: the consumer,
/// `keel sim`, a recorder and tests.
pub const MAX_READERS: usize = 8;
/// Most notifiers an event service accepts (a restarted process briefly overlaps its old port).
pub const MAX_NOTIFIERS: usize = 8;
/// Ring capacity of the telemetry and truth streams: about 8 s of a 1 kHz stream, so a monitor
/// that polls every few milliseconds of wall time keeps every sample of a lockstep run.
pub const STREAM_CAPACITY: usize = 8192;
/// Telemetry stream (ring) name.
pub const TELEMETRY_RING: &str = "telemetry";
/// Hal telemetry stream (ring) name.
pub const HAL_TELEMETRY_RING: &str = "hal_telemetry";
/// Plant truth stream (ring) name.
pub const TRUTH_RING: &str = "truth";

/// Error of [`iceoryx_config`].
#[derive(Debug, thiserror::Error)]
#[error(
    "instance name `{0}` is not usable as a shared-memory prefix (use [A-Za-z0-9_-], at most 32 bytes)"
)]
pub struct InstanceNameError(pub String);

/// The iceoryx2 configuration for an instance: the default configuration with the instance as
/// file prefix, so parallel instances stay apart.
pub fn iceoryx_config(instance: &str) -> Result<Config, InstanceNameError> {
    let ok = !instance.is_empty()
        && instance.len() <= 32
        && instance
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-');
    if !ok {
        return Err(InstanceNameError(instance.to_string()));
    }
    let mut config = Config::default();
    let prefix = format!("keel_{instance}_");
    config.global.prefix =
        FileName::new(prefix.as_bytes()).map_err(|_| InstanceNameError(instance.to_string()))?;
    Ok(config)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn instance_names_outside_the_safe_alphabet_are_rejected() {
        assert!(iceoryx_config("test_7-a").is_ok());
        assert!(iceoryx_config("").is_err());
        assert!(iceoryx_config("a/b").is_err());
        assert!(iceoryx_config(&"x".repeat(33)).is_err());
    }

    #[test]
    fn instance_becomes_the_file_prefix() {
        let c = iceoryx_config("t1").unwrap();
        assert_eq!(c.global.prefix.to_string(), "keel_t1_");
    }

    #[test]
    fn bus_service_names_embed_the_bus() {
        assert_eq!(can_bus_frames("vcan0"), "can_vcan0");
        assert_ne!(can_bus_frames("a"), can_bus_event("a"));
    }
}

/// Error opening an iceoryx2 port. Its source is iceoryx2's own typed error.
#[derive(Debug, thiserror::Error)]
#[error("iceoryx2: cannot open {what} on service `{service}`: {source}")]
pub struct IpcError {
    /// What was being opened.
    pub what: &'static str,
    /// Service name (or instance, for the node).
    pub service: String,
    /// The iceoryx2 error.
    #[source]
    pub source: Box<dyn std::error::Error + Send + Sync + 'static>,
}

fn ipc_err(
    what: &'static str,
    service: &str,
    e: impl std::error::Error + Send + Sync + 'static,
) -> IpcError {
    IpcError {
        what,
        service: service.to_string(),
        source: Box::new(e),
    }
}

/// Both attempts at a blackboard that neither could be created nor opened.
#[derive(Debug, thiserror::Error)]
#[error("create: {create}; open: {open}")]
pub struct BoardRace {
    /// Why creating failed (it exists, or is being created).
    pub create: iceoryx2::service::builder::blackboard::BlackboardCreateError,
    /// Why opening failed (it is not complete yet).
    pub open: iceoryx2::service::builder::blackboard::BlackboardOpenError,
}

/// Creates the process's iceoryx2 node for `instance`. Signal handling is left to the process
/// (see `keel_daemon`).
pub fn node(instance: &str) -> Result<Node<ipc::Service>, IpcError> {
    let config = iceoryx_config(instance).map_err(|e| ipc_err("config", instance, e))?;
    NodeBuilder::new()
        .config(&config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| ipc_err("node", instance, e))
}

/// The one entry key of a Keel blackboard.
const ENTRY: u32 = 0;

type Board = iceoryx2::service::port_factory::blackboard::PortFactory<ipc::Service, u32>;

/// Creates blackboard `service` holding one `T`, or opens it when another process created it
/// first; retries for a moment while a concurrent creation finishes.
fn board<T: core::fmt::Debug + ZeroCopySend + Copy + Default + 'static>(
    node: &Node<ipc::Service>,
    service: &str,
) -> Result<Board, IpcError> {
    let name: ServiceName = service
        .try_into()
        .map_err(|e| ipc_err("service name", service, e))?;
    let mut last = None;
    for _ in 0..200 {
        let create = match node
            .service_builder(&name)
            .blackboard_creator::<u32>()
            .max_readers(MAX_READERS)
            .add::<T>(ENTRY, T::default())
            .create()
        {
            Ok(b) => return Ok(b),
            Err(e) => e,
        };
        match node
            .service_builder(&name)
            .blackboard_opener::<u32>()
            .max_readers(MAX_READERS)
            .open()
        {
            Ok(b) => return Ok(b),
            Err(open) => last = Some(BoardRace { create, open }),
        }
        std::thread::sleep(core::time::Duration::from_millis(10));
    }
    Err(ipc_err(
        "blackboard",
        service,
        last.expect("the loop ran at least once"),
    ))
}

/// The single writer of a latest-value exchange (joint commands, joint states): an iceoryx2
/// blackboard with one entry. Readers always see the newest complete sample; its header's
/// sequence number tells them whether it is new. (Not publish-subscribe: in iceoryx2 0.10 every
/// publisher loan heap-allocates, see [`crate::ring`].)
pub struct BoardWriter<T: Copy + ZeroCopySend + core::fmt::Debug + 'static> {
    entry: iceoryx2::port::writer::EntryHandleMut<ipc::Service, u32, T>,
    _writer: iceoryx2::port::writer::Writer<ipc::Service, u32>,
    _board: Board,
}

impl<T: Copy + ZeroCopySend + core::fmt::Debug + Default + 'static> BoardWriter<T> {
    /// Opens the writer of `service` (creating the blackboard when needed).
    pub fn open(node: &Node<ipc::Service>, service: &str) -> Result<Self, IpcError> {
        let board = board::<T>(node, service)?;
        let writer = board
            .writer_builder()
            .create()
            .map_err(|e| ipc_err("blackboard writer", service, e))?;
        let entry = writer
            .entry::<T>(&ENTRY)
            .map_err(|e| ipc_err("blackboard entry", service, e))?;
        Ok(Self {
            entry,
            _writer: writer,
            _board: board,
        })
    }

    /// Replaces the value. allocates: no, blocks: no.
    pub fn write(&self, value: T) {
        self.entry.update_with_copy(value);
    }
}

/// A reader of a latest-value exchange.
pub struct BoardReader<T: Copy + ZeroCopySend + core::fmt::Debug + 'static> {
    entry: iceoryx2::port::reader::EntryHandle<ipc::Service, u32, T>,
    _reader: iceoryx2::port::reader::Reader<ipc::Service, u32>,
    _board: Board,
}

impl<T: Copy + ZeroCopySend + core::fmt::Debug + Default + 'static> BoardReader<T> {
    /// Opens a reader of `service` (creating the blackboard when needed).
    pub fn open(node: &Node<ipc::Service>, service: &str) -> Result<Self, IpcError> {
        let board = board::<T>(node, service)?;
        let reader = board
            .reader_builder()
            .create()
            .map_err(|e| ipc_err("blackboard reader", service, e))?;
        let entry = reader
            .entry::<T>(&ENTRY)
            .map_err(|e| ipc_err("blackboard entry", service, e))?;
        Ok(Self {
            entry,
            _reader: reader,
            _board: board,
        })
    }

    /// The newest value. allocates: no, blocks: no.
    pub fn read(&self) -> T {
        *self.entry.get()
    }
}

fn event(
    node: &Node<ipc::Service>,
    service: &str,
) -> Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>, IpcError> {
    let name: ServiceName = service
        .try_into()
        .map_err(|e| ipc_err("service name", service, e))?;
    node.service_builder(&name)
        .event()
        .max_listeners(MAX_READERS)
        .max_notifiers(MAX_NOTIFIERS)
        .open_or_create()
        .map_err(|e| ipc_err("event service", service, e))
}

/// A notifier on the event service `service`.
pub fn notifier(
    node: &Node<ipc::Service>,
    service: &str,
) -> Result<Notifier<ipc::Service>, IpcError> {
    event(node, service)?
        .notifier_builder()
        .create()
        .map_err(|e| ipc_err("notifier", service, e))
}

/// A listener on the event service `service`.
pub fn listener(
    node: &Node<ipc::Service>,
    service: &str,
) -> Result<Listener<ipc::Service>, IpcError> {
    event(node, service)?
        .listener_builder()
        .create()
        .map_err(|e| ipc_err("listener", service, e))
}

/// Waits on `listener` until `deadline_ns` (`CLOCK_MONOTONIC`), draining its notifications;
/// returns true when notified. Uses `ppoll` on the listener's descriptor: iceoryx2's own
/// `timed_wait` oversleeps short timeouts by milliseconds, too coarse for a 1 ms watchdog.
/// allocates: no; blocks: until notified or the deadline.
pub fn wait_until(listener: &Listener<ipc::Service>, deadline_ns: u64) -> bool {
    loop {
        if drain(listener) {
            return true;
        }
        let now = crate::monotonic_ns();
        if now >= deadline_ns {
            return false;
        }
        let wait = deadline_ns - now;
        let ts = libc::timespec {
            tv_sec: (wait / 1_000_000_000) as libc::time_t,
            tv_nsec: (wait % 1_000_000_000) as libc::c_long,
        };
        let mut pfd = libc::pollfd {
            fd: listener_fd(listener),
            events: libc::POLLIN,
            revents: 0,
        };
        // SAFETY: one valid pollfd, a valid timespec and no signal mask.
        unsafe { libc::ppoll(&mut pfd, 1, &ts, std::ptr::null()) };
    }
}

/// The descriptor that polls readable when `listener` has notifications, for waiting on it
/// together with other descriptors; [`drain`] it after it fired.
pub fn listener_fd(listener: &Listener<ipc::Service>) -> std::os::fd::RawFd {
    // SAFETY: the descriptor belongs to the listener; the caller does not outlive it.
    unsafe { listener.file_descriptor().native_handle() }
}

/// Takes every pending notification of `listener`; whether there was any. allocates: no,
/// blocks: no.
pub fn drain(listener: &Listener<ipc::Service>) -> bool {
    listener.try_wait(|_| {}).map(|n| n > 0).unwrap_or(false)
}

type CommandService = iceoryx2::service::port_factory::publish_subscribe::PortFactory<
    ipc::Service,
    crate::VelocityCommand,
    (),
>;

/// The [`CMD_VEL`] service (created or opened).
fn command_service(node: &Node<ipc::Service>) -> Result<CommandService, IpcError> {
    let name: ServiceName = CMD_VEL
        .try_into()
        .map_err(|e| ipc_err("service name", CMD_VEL, e))?;
    node.service_builder(&name)
        .publish_subscribe::<crate::VelocityCommand>()
        .max_publishers(MAX_COMMAND_PUBLISHERS)
        .max_subscribers(MAX_READERS)
        .subscriber_max_buffer_size(4)
        .history_size(1)
        .open_or_create()
        .map_err(|e| ipc_err("publish-subscribe", CMD_VEL, e))
}

/// A publisher of velocity commands. Sending allocates (an iceoryx2 0.10 loan): never call it
/// from a tick path.
pub struct CommandPublisher {
    publisher: iceoryx2::port::publisher::Publisher<ipc::Service, crate::VelocityCommand, ()>,
    _service: CommandService,
}

impl CommandPublisher {
    /// Opens a publisher on [`CMD_VEL`].
    pub fn open(node: &Node<ipc::Service>) -> Result<Self, IpcError> {
        let service = command_service(node)?;
        let publisher = service
            .publisher_builder()
            .create()
            .map_err(|e| ipc_err("publisher", CMD_VEL, e))?;
        Ok(Self {
            publisher,
            _service: service,
        })
    }

    /// Sends `command`.
    pub fn send(&self, command: crate::VelocityCommand) -> Result<(), IpcError> {
        self.publisher
            .send_copy(command)
            .map(|_| ())
            .map_err(|e| ipc_err("send", CMD_VEL, e))
    }
}

/// A subscriber of velocity commands.
pub struct CommandSubscriber {
    subscriber: iceoryx2::port::subscriber::Subscriber<ipc::Service, crate::VelocityCommand, ()>,
    _service: CommandService,
}

impl CommandSubscriber {
    /// Opens a subscriber on [`CMD_VEL`].
    pub fn open(node: &Node<ipc::Service>) -> Result<Self, IpcError> {
        let service = command_service(node)?;
        let subscriber = service
            .subscriber_builder()
            .create()
            .map_err(|e| ipc_err("subscriber", CMD_VEL, e))?;
        Ok(Self {
            subscriber,
            _service: service,
        })
    }

    /// The newest command received since the last call, if any (older ones are dropped).
    pub fn newest(&self) -> Result<Option<crate::VelocityCommand>, IpcError> {
        let mut newest = None;
        loop {
            match self.subscriber.receive() {
                Ok(Some(sample)) => newest = Some(*sample.payload()),
                Ok(None) => return Ok(newest),
                Err(e) => return Err(ipc_err("receive", CMD_VEL, e)),
            }
        }
    }
}
