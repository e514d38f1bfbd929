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
/// Self-timing histograms of the hal and the controller (ring of
/// [`crate::timing::TimingSample`]), both writing to it.
pub const TIMING_RING: &str = "timing";
/// Capacity of the timing ring: each daemon publishes a few samples every 100 cycles.
pub const TIMING_CAPACITY: usize = 1024;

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
    fn a_node_counter_file_of_another_user_is_refused_and_our_own_made_private() {
        use std::os::unix::fs::PermissionsExt;
        let instance = format!("mgmt{}", std::process::id());
        let path = format!(
            "/dev/shm/keel_{instance}_{}_node.0_10_0.global_mgmt",
            "0123456789abcdef0123456789abcdef01234567"
        );
        std::fs::write(&path, [0xFFu8; 16]).unwrap();
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o666)).unwrap();
        assert_eq!(global_mgmt_files(&instance).len(), 1);
        // Another instance whose name starts the same is not matched.
        assert!(global_mgmt_files(&instance[..instance.len() - 1]).is_empty());
        guard_global_mgmt(&instance).unwrap();
        let mode = std::fs::metadata(&path).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o600);
        // SAFETY: geteuid has no preconditions.
        if unsafe { libc::geteuid() } == 0 {
            std::os::unix::fs::chown(&path, Some(65534), None).unwrap();
            let e = guard_global_mgmt(&instance).unwrap_err().to_string();
            assert!(e.contains("owned by uid 65534"), "{e}");
        } else {
            eprintln!("skipped the other-user case: needs root to give a file away");
        }
        std::fs::remove_file(&path).unwrap();
    }

    #[test]
    fn bus_service_names_embed_the_bus() {
        assert_eq!(can_bus_frames("vcan0"), "can_vcan0");
        assert_ne!(can_bus_frames("a"), can_bus_event("a"));
    }
}

/// Error opening an iceoryx2 port, with iceoryx2's own typed error in its message (not also as
/// a chained source, which would print it twice in an error chain).
#[derive(Debug, thiserror::Error)]
#[error("iceoryx2: cannot open {what} on service `{service}`: {cause}")]
pub struct IpcError {
    /// What was being opened.
    pub what: &'static str,
    /// Service name (or instance, for the node).
    pub service: String,
    /// The iceoryx2 error.
    pub cause: Box<dyn std::error::Error + Send + Sync + 'static>,
}

fn ipc_err(
    what: &'static str,
    service: &str,
    e: impl std::error::Error + Send + Sync + 'static,
) -> IpcError {
    IpcError {
        what,
        service: service.to_string(),
        cause: Box::new(e),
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
    guard_global_mgmt(instance)?;
    let node = NodeBuilder::new()
        .config(&config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| ipc_err("node", instance, e))?;
    guard_global_mgmt(instance)?;
    Ok(node)
}

/// iceoryx2 0.10 keeps a node counter per instance in a small file in `/dev/shm`
/// (`…_node.<version>.global_mgmt`) that it creates with mode 0666 and no way to configure
/// it: anyone could write it and stop every process of the instance from creating a node. So
/// before and after a node is made: a counter file someone else owns is refused (an error
/// naming it), and our own is made 0600. (Between its creation and the chmod a few microseconds
/// pass; an attacker must have it open by then.)
fn guard_global_mgmt(instance: &str) -> Result<(), IpcError> {
    use std::os::unix::fs::{MetadataExt, PermissionsExt};
    // SAFETY: geteuid has no preconditions.
    let me = unsafe { libc::geteuid() };
    for path in global_mgmt_files(instance) {
        let Ok(meta) = std::fs::symlink_metadata(&path) else {
            continue;
        };
        let refuse = |why: String| {
            ipc_err(
                "node counter file",
                instance,
                std::io::Error::other(format!("{}: {why}", path.display())),
            )
        };
        if meta.uid() != me {
            return Err(refuse(format!(
                "owned by uid {}, not this user (uid {me}): another user made this instance's iceoryx2 counter; remove it",
                meta.uid()
            )));
        }
        if meta.mode() & 0o077 != 0 {
            std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600))
                .map_err(|e| refuse(format!("cannot make it 0600: {e}")))?;
        }
    }
    Ok(())
}

/// The iceoryx2 node-counter files of `instance` in `/dev/shm` (which [`node`] guards).
pub fn global_mgmt_files(instance: &str) -> Vec<std::path::PathBuf> {
    let prefix = format!("keel_{instance}_");
    let Ok(dir) = std::fs::read_dir("/dev/shm") else {
        return Vec::new();
    };
    dir.flatten()
        .filter(|e| {
            let name = e.file_name();
            let name = name.to_string_lossy();
            // `keel_<instance>_<40 hex digits>_node.<version>.global_mgmt`: the hex digits keep
            // instance `a` from matching instance `a_b`'s file.
            name.strip_prefix(&prefix).is_some_and(|rest| {
                rest.len() > 46
                    && rest.as_bytes()[..40].iter().all(u8::is_ascii_hexdigit)
                    && rest[40..].starts_with("_node.")
                    && rest.ends_with(".global_mgmt")
            })
        })
        .map(|e| e.path())
        .collect()
}

/// What [`clean_dead_nodes`] did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DeadNodes {
    /// Dead nodes whose stale resources were removed.
    pub removed: usize,
    /// Dead nodes that could not be removed (another user's, or being removed by another
    /// process).
    pub failed: usize,
}

/// Removes the stale iceoryx2 resources (ports, connections, service references) of every dead
/// node of `instance`, e.g. of a daemon killed with SIGKILL, so that its restarted successor
/// can register its ports again. Daemons call it before opening their node.
pub fn clean_dead_nodes(instance: &str) -> Result<DeadNodes, IpcError> {
    let config = iceoryx_config(instance).map_err(|e| ipc_err("config", instance, e))?;
    let mut dead = Vec::new();
    Node::<ipc::Service>::list(&config, |state| {
        if let iceoryx2::node::NodeState::Dead(view) = state {
            dead.push(view);
        }
        CallbackProgression::Continue
    })
    .map_err(|e| ipc_err("node list", instance, e))?;
    let mut report = DeadNodes::default();
    for view in dead {
        match view.try_remove_stale_resources() {
            Ok(()) => report.removed += 1,
            Err(_) => report.failed += 1,
        }
    }
    Ok(report)
}

/// Writer slots of every Keel blackboard: entries `0..BOARD_SLOTS` of the same type.
///
/// iceoryx2 0.10 marks a blackboard entry as owned by one writer handle, and a writer killed
/// with SIGKILL never gives that mark back: dead-node clean-up removes the dead writer port but
/// not the mark, so while any other process keeps the service open (the peer daemon, a
/// monitor) the entry can never be written again (`HandleAlreadyExists`; upstream
/// eclipse-iceoryx/iceoryx2#2008). A restarted writer therefore takes the lowest slot still
/// free, and a reader follows the slot written last. Slots below a live writer's are held by
/// dead writers, so the live one is always the highest slot written since the service was
/// created. After `BOARD_SLOTS − 1` crashed writers of one service while it stayed open, a
/// further writer fails with [`BoardSlotsExhausted`]; stopping every process of the instance
/// removes the service and frees them all (docs/deploy.md).
pub const BOARD_SLOTS: u32 = 16;

/// Samples that carry a [`crate::Header`]: a reader of a slotted blackboard picks the slot with
/// the newest stamp when it opens.
pub trait Stamped {
    /// The sample's `CLOCK_MONOTONIC` stamp, ns.
    fn stamp_ns(&self) -> u64;
}

macro_rules! stamped {
    ($($t:ty),*) => {$(
        impl Stamped for $t {
            fn stamp_ns(&self) -> u64 {
                self.header.stamp_ns
            }
        }
    )*};
}
stamped!(
    crate::JointCommandSample,
    crate::JointStateSample,
    crate::LockstepBatch,
    crate::LockstepHold,
    crate::CommandAck,
    crate::RobotState
);

/// Every writer slot of a blackboard is held (by writers that died holding them).
#[derive(Debug, thiserror::Error)]
#[error(
    "all {BOARD_SLOTS} writer slots are held by writers that died without releasing them; stop every Keel process of this instance to reset the service"
)]
pub struct BoardSlotsExhausted;

type Board = iceoryx2::service::port_factory::blackboard::PortFactory<ipc::Service, u32>;

/// Creates blackboard `service` holding [`BOARD_SLOTS`] entries of `T`, or opens it when another
/// process created it first; retries for a moment while a concurrent creation finishes.
fn board<T: core::fmt::Debug + ZeroCopySend + Copy + Default + 'static>(
    node: &Node<ipc::Service>,
    service: &str,
) -> Result<Board, IpcError> {
    let name: ServiceName = service
        .try_into()
        .map_err(|e| ipc_err("service name", service, e))?;
    let mut last = None;
    for _ in 0..200 {
        let mut creator = node
            .service_builder(&name)
            .blackboard_creator::<u32>()
            .max_readers(MAX_READERS);
        for slot in 0..BOARD_SLOTS {
            creator = creator.add::<T>(slot, T::default());
        }
        let create = match creator.create() {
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
/// blackboard with [`BOARD_SLOTS`] entries, of which this writer holds one. Readers always see
/// the newest complete sample; its header's sequence number tells them whether it is new. (Not
/// publish-subscribe: in iceoryx2 0.10 every publisher loan heap-allocates, see
/// [`crate::ring`].)
pub struct BoardWriter<T: Copy + ZeroCopySend + core::fmt::Debug + 'static> {
    entry: iceoryx2::port::writer::EntryHandleMut<ipc::Service, u32, T>,
    slot: u32,
    _writer: iceoryx2::port::writer::Writer<ipc::Service, u32>,
    _board: Board,
}

impl<T: Copy + ZeroCopySend + core::fmt::Debug + Default + 'static> BoardWriter<T> {
    /// Opens the writer of `service` (creating the blackboard when needed) on the lowest free
    /// slot.
    pub fn open(node: &Node<ipc::Service>, service: &str) -> Result<Self, IpcError> {
        let board = board::<T>(node, service)?;
        let writer = board
            .writer_builder()
            .create()
            .map_err(|e| ipc_err("blackboard writer", service, e))?;
        for slot in 0..BOARD_SLOTS {
            match writer.entry::<T>(&slot) {
                Ok(entry) => {
                    return Ok(Self {
                        entry,
                        slot,
                        _writer: writer,
                        _board: board,
                    });
                }
                Err(iceoryx2::port::writer::EntryHandleMutError::HandleAlreadyExists) => continue,
                Err(e) => return Err(ipc_err("blackboard entry", service, e)),
            }
        }
        Err(ipc_err("blackboard entry", service, BoardSlotsExhausted))
    }

    /// The slot this writer holds: above 0 when earlier writers died holding theirs.
    pub fn slot(&self) -> u32 {
        self.slot
    }

    /// Replaces the value. allocates: no, blocks: no.
    pub fn write(&self, value: T) {
        self.entry.update_with_copy(value);
    }
}

/// A reader of a latest-value exchange: it reads the slot of the live writer (see
/// [`BOARD_SLOTS`]), and moves to a higher slot as soon as a restarted writer writes there.
pub struct BoardReader<T: Copy + ZeroCopySend + core::fmt::Debug + 'static> {
    entries: Vec<iceoryx2::port::reader::EntryHandle<ipc::Service, u32, T>>,
    /// Each slot's value when the reader opened: a slot whose generation has moved on since was
    /// written since.
    opened: Vec<iceoryx2::port::reader::BlackboardValue<T>>,
    active: core::sync::atomic::AtomicUsize,
    _reader: iceoryx2::port::reader::Reader<ipc::Service, u32>,
    _board: Board,
}

impl<T: Copy + ZeroCopySend + core::fmt::Debug + Default + Stamped + 'static> BoardReader<T> {
    /// Opens a reader of `service` (creating the blackboard when needed), on the slot with the
    /// newest sample.
    pub fn open(node: &Node<ipc::Service>, service: &str) -> Result<Self, IpcError> {
        let board = board::<T>(node, service)?;
        let reader = board
            .reader_builder()
            .create()
            .map_err(|e| ipc_err("blackboard reader", service, e))?;
        let mut entries = Vec::with_capacity(BOARD_SLOTS as usize);
        for slot in 0..BOARD_SLOTS {
            entries.push(
                reader
                    .entry::<T>(&slot)
                    .map_err(|e| ipc_err("blackboard entry", service, e))?,
            );
        }
        let opened: Vec<_> = entries.iter().map(|e| e.get()).collect();
        let mut active = 0;
        for (slot, value) in opened.iter().enumerate() {
            if value.stamp_ns() > opened[active].stamp_ns() {
                active = slot;
            }
        }
        Ok(Self {
            entries,
            opened,
            active: core::sync::atomic::AtomicUsize::new(active),
            _reader: reader,
            _board: board,
        })
    }

    /// The newest value of the live writer. allocates: no, blocks: no.
    pub fn read(&self) -> T {
        use core::sync::atomic::Ordering::Relaxed;
        let mut active = self.active.load(Relaxed);
        // A restarted writer takes a higher slot than any dead one: follow the highest written.
        for slot in (active + 1..self.entries.len()).rev() {
            if !self.entries[slot].is_up_to_date(&self.opened[slot]) {
                active = slot;
                self.active.store(slot, Relaxed);
                break;
            }
        }
        *self.entries[active].get()
    }

    /// The slot read from.
    pub fn slot(&self) -> usize {
        self.active.load(core::sync::atomic::Ordering::Relaxed)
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

#[cfg(test)]
mod restart_tests {
    use super::*;
    use crate::{Header, JointStateSample};

    /// Set in the child process the test below starts: the child opens a writer, writes, and
    /// dies by SIGKILL without releasing anything.
    const CHILD_ENV: &str = "KEEL_BOARD_TEST_CHILD_INSTANCE";

    fn sample(seq: u64) -> JointStateSample {
        JointStateSample {
            header: Header {
                seq,
                stamp_ns: crate::monotonic_ns(),
            },
            ..Default::default()
        }
    }

    #[test]
    fn a_writer_killed_holding_its_entry_is_replaced_and_readers_follow() {
        if let Ok(instance) = std::env::var(CHILD_ENV) {
            let node = node(&instance).unwrap();
            let w = BoardWriter::<JointStateSample>::open(&node, JOINT_STATE).unwrap();
            w.write(sample(7));
            // SAFETY: plain syscall; the process ends here, as with `kill -9`.
            unsafe { libc::kill(libc::getpid(), libc::SIGKILL) };
            unreachable!();
        }
        let instance = format!("slots{}", std::process::id());
        let node = node(&instance).unwrap();
        // The peer that keeps the service open while its writer dies.
        let reader = BoardReader::<JointStateSample>::open(&node, JOINT_STATE).unwrap();
        let status = std::process::Command::new(std::env::current_exe().unwrap())
            .args([
                "--exact",
                "services::restart_tests::a_writer_killed_holding_its_entry_is_replaced_and_readers_follow",
            ])
            .env(CHILD_ENV, &instance)
            .stdout(std::process::Stdio::null())
            .status()
            .unwrap();
        use std::os::unix::process::ExitStatusExt;
        assert_eq!(
            status.signal(),
            Some(libc::SIGKILL),
            "the child must die by SIGKILL"
        );
        assert_eq!(reader.read().header.seq, 7, "the child wrote before dying");

        let cleaned = clean_dead_nodes(&instance).unwrap();
        assert_eq!(
            cleaned,
            DeadNodes {
                removed: 1,
                failed: 0
            }
        );
        let writer = BoardWriter::<JointStateSample>::open(&node, JOINT_STATE)
            .expect("a restarted writer must get a slot while the dead one holds its own");
        assert_eq!(writer.slot(), 1);
        writer.write(sample(1));
        assert_eq!(
            reader.read().header.seq,
            1,
            "the open reader follows the new writer"
        );
        assert_eq!(reader.slot(), 1);
        let late = BoardReader::<JointStateSample>::open(&node, JOINT_STATE).unwrap();
        assert_eq!(
            late.read().header.seq,
            1,
            "a reader opened later finds the live slot"
        );
        // A writer that goes away cleanly releases its slot for the next one.
        drop(writer);
        let next = BoardWriter::<JointStateSample>::open(&node, JOINT_STATE).unwrap();
        assert_eq!(next.slot(), 1);
        next.write(sample(2));
        assert_eq!(reader.read().header.seq, 2);
        drop((next, late, reader, node));
        for f in global_mgmt_files(&instance) {
            let _ = std::fs::remove_file(f);
        }
    }
}
