//! The one place that names Keel's iceoryx2 services, and builds the iceoryx2 configuration every
//! Keel process uses.
//!
//! Several simulated robots can run side by side (parallel integration tests): each is an
//! *instance*, and the instance name becomes the iceoryx2 file prefix, so their shared-memory
//! resources never meet. The configuration is built in code rather than read from an
//! `iceoryx2.toml`, so no process depends on a file being installed (reference §4).

use iceoryx2::config::Config;
use iceoryx2::prelude::{FileName, SemanticString};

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
/// Samples a subscriber buffers; telemetry readers that poll at a few hundred Hz keep up with a
/// 1 kHz publisher.
pub const SUBSCRIBER_BUFFER: usize = 64;

/// Error of [`iceoryx_config`].
#[derive(Debug, thiserror::Error)]
#[error("instance name `{0}` is not usable as a shared-memory prefix (use [A-Za-z0-9_-], at most 32 bytes)")]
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
