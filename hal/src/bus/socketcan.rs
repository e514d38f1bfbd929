//! SocketCAN back-end (being written).
use super::{BusError, CanBus, OpenError};
use crate::frame::CanFrame;
use std::os::fd::RawFd;

/// A SocketCAN raw socket bound to one interface.
pub struct SocketCanBus {
    interface: String,
}

impl SocketCanBus {
    /// Opens `interface`.
    pub fn open(interface: &str) -> Result<Self, OpenError> {
        Err(OpenError { interface: interface.to_string(), reason: "not yet implemented".into() })
    }
}

impl CanBus for SocketCanBus {
    fn send(&mut self, _frame: &CanFrame) -> Result<(), BusError> {
        Err(BusError::Down)
    }
    fn try_recv(&mut self) -> Result<Option<CanFrame>, BusError> {
        Ok(None)
    }
    fn wait_fd(&self) -> RawFd {
        -1
    }
    fn clear_wakeup(&mut self) {}
    fn interface(&self) -> &str {
        &self.interface
    }
}
