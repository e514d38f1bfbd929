//! The one place that names Keel's iceoryx2 services, and builds the iceoryx2 configuration every
//! Keel process uses.
//!
//! Several simulated robots can run side by side (parallel integration tests): each is an
//! *instance*, and the instance name becomes the iceoryx2 file prefix, so their shared-memory
//! resources never meet. The configuration is built in code rather than read from an
//! `iceoryx2.toml`, so no process depends on a file being installed (reference §4).

use iceoryx2::config::Config;
use iceoryx2::node::Node;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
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
/// Controller telemetry.
pub const TELEMETRY: &str = "keel/controller/telemetry";
/// Base velocity command (`/cmd_vel`).
pub const CMD_VEL: &str = "keel/cmd_vel";
/// Plant ground truth.
pub const PLANT_TRUTH: &str = "keel/plant/truth";

/// Frames of the emulated CAN bus named `bus` (the part after `shm:`).
pub fn can_bus_frames(bus: &str) -> String {
    format!("keel/can/{bus}/frames")
}

/// Event raised after frames were written to the emulated CAN bus named `bus`.
pub fn can_bus_event(bus: &str) -> String {
    format!("keel/can/{bus}/event")
}

/// Most subscribers any Keel sample service accepts: the consumer, `keel sim`, a recorder and
/// tests.
pub const MAX_SUBSCRIBERS: usize = 8;
/// Most publishers any Keel service accepts (a restarted process briefly overlaps its old port).
pub const MAX_PUBLISHERS: usize = 4;
/// Samples a daemon's subscriber buffers (it only ever wants the newest).
pub const SUBSCRIBER_BUFFER: usize = 64;
/// Largest buffer a subscriber may ask for: a monitor (`keel sim`, a recorder) that polls every
/// few milliseconds of wall time keeps every sample of a lockstep run going many times faster
/// than real time.
pub const SUBSCRIBER_MAX_BUFFER: usize = 4096;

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
        assert_eq!(can_bus_frames("vcan0"), "keel/can/vcan0/frames");
        assert_ne!(can_bus_frames("a"), can_bus_event("a"));
    }
}

/// Error opening an iceoryx2 port.
#[derive(Debug, thiserror::Error)]
#[error("iceoryx2: cannot open {what} on service `{service}`: {detail}")]
pub struct IpcError {
    /// What was being opened.
    pub what: &'static str,
    /// Service name.
    pub service: String,
    /// The iceoryx2 error.
    pub detail: String,
}

fn ipc_err(what: &'static str, service: &str, e: impl std::fmt::Debug) -> IpcError {
    IpcError {
        what,
        service: service.to_string(),
        detail: format!("{e:?}"),
    }
}

/// Creates the process's iceoryx2 node for `instance`. Signal handling is left to the process
/// (see [`crate::process`]).
pub fn node(instance: &str) -> Result<Node<ipc::Service>, IpcError> {
    let config = iceoryx_config(instance).map_err(|e| ipc_err("config", instance, e))?;
    NodeBuilder::new()
        .config(&config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| ipc_err("node", instance, e))
}

fn pubsub<T: core::fmt::Debug + ZeroCopySend + 'static>(
    node: &Node<ipc::Service>,
    service: &str,
) -> Result<
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, T, ()>,
    IpcError,
> {
    let name: ServiceName = service
        .try_into()
        .map_err(|e| ipc_err("service name", service, e))?;
    node.service_builder(&name)
        .publish_subscribe::<T>()
        .max_publishers(MAX_PUBLISHERS)
        .max_subscribers(MAX_SUBSCRIBERS)
        .subscriber_max_buffer_size(SUBSCRIBER_MAX_BUFFER)
        .history_size(0)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|e| ipc_err("publish-subscribe service", service, e))
}

/// A publisher on `service`, with Keel's uniform quality of service.
pub fn publisher<T: core::fmt::Debug + ZeroCopySend + 'static>(
    node: &Node<ipc::Service>,
    service: &str,
) -> Result<Publisher<ipc::Service, T, ()>, IpcError> {
    pubsub::<T>(node, service)?
        .publisher_builder()
        .create()
        .map_err(|e| ipc_err("publisher", service, e))
}

/// A subscriber on `service` buffering [`SUBSCRIBER_BUFFER`] samples (oldest dropped first).
pub fn subscriber<T: core::fmt::Debug + ZeroCopySend + 'static>(
    node: &Node<ipc::Service>,
    service: &str,
) -> Result<Subscriber<ipc::Service, T, ()>, IpcError> {
    subscriber_buffered(node, service, SUBSCRIBER_BUFFER)
}

/// A subscriber on `service` buffering `buffer` samples (at most [`SUBSCRIBER_MAX_BUFFER`]).
pub fn subscriber_buffered<T: core::fmt::Debug + ZeroCopySend + 'static>(
    node: &Node<ipc::Service>,
    service: &str,
    buffer: usize,
) -> Result<Subscriber<ipc::Service, T, ()>, IpcError> {
    pubsub::<T>(node, service)?
        .subscriber_builder()
        .buffer_size(buffer.clamp(1, SUBSCRIBER_MAX_BUFFER))
        .create()
        .map_err(|e| ipc_err("subscriber", service, e))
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
        .max_listeners(MAX_SUBSCRIBERS)
        .max_notifiers(MAX_PUBLISHERS)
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

/// Publishes one sample by copy into a loaned shared-memory slot. allocates: no, blocks: no.
pub fn publish<T: core::fmt::Debug + ZeroCopySend + Copy + 'static>(
    publisher: &Publisher<ipc::Service, T, ()>,
    value: T,
) -> bool {
    match publisher.loan_uninit() {
        Ok(s) => s.write_payload(value).send().is_ok(),
        Err(_) => false,
    }
}

/// Takes every pending sample and returns the newest. allocates: no, blocks: no.
pub fn latest<T: core::fmt::Debug + ZeroCopySend + Copy + 'static>(
    subscriber: &Subscriber<ipc::Service, T, ()>,
) -> Option<T> {
    let mut last = None;
    while let Ok(Some(s)) = subscriber.receive() {
        last = Some(*s);
    }
    last
}

/// Waits on `listener` until `deadline_ns` (`CLOCK_MONOTONIC`), draining its notifications;
/// returns true when notified. blocks: until notified or the deadline.
pub fn wait_until(listener: &Listener<ipc::Service>, deadline_ns: u64) -> bool {
    let now = crate::monotonic_ns();
    if now >= deadline_ns {
        return listener.try_wait(|_| {}).map(|n| n > 0).unwrap_or(false);
    }
    let timeout = core::time::Duration::from_nanos(deadline_ns - now);
    listener
        .timed_wait(|_| {}, timeout)
        .map(|n| n > 0)
        .unwrap_or(false)
}
