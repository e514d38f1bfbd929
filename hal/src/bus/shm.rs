//! The emulated CAN bus in shared memory, for kernels without SocketCAN (these machines and CI,
//! docs/vcan-vm.md).
//!
//! One shared-memory ring per bus ([`ipc_types::ring`]) carries every frame to every endpoint, as
//! a wire does, without allocating; an iceoryx2 event service on the side wakes endpoints waiting
//! in `ppoll`, once per flushed batch of frames rather than once per frame (a wake-up is a
//! system call on each side, a frame in the ring is not). Each endpoint tags
//! its frames with a random sender id and skips its own, matching SocketCAN's default of not
//! receiving one's own frames. A slow reader loses its oldest frames (bounded receive buffer), as a
//! controller's receive FIFO does.

use super::{BusError, CanBus, OpenError};
use crate::frame::CanFrame;
use iceoryx2::node::Node;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use ipc_types::ring::{Pop, RingReader, ShmRing};
use std::os::fd::RawFd;

/// Frames an endpoint buffers before the oldest are dropped.
pub const RX_BUFFER_FRAMES: usize = 512;
/// Endpoints a bus accepts (hal, plant, sniffers, tests).
pub const MAX_ENDPOINTS: usize = 8;

/// A frame as it travels in shared memory.
#[derive(Debug, Clone, Copy, Default)]
#[repr(C)]
pub struct ShmFrame {
    /// Sending endpoint's tag.
    pub sender: u64,
    /// `CLOCK_MONOTONIC` send time, ns.
    pub stamp_ns: u64,
    /// CAN id.
    pub id: u32,
    /// Data length.
    pub len: u8,
    /// Bit 0: extended id; bit 1: remote frame.
    pub flags: u8,
    /// Reserved.
    pub reserved: [u8; 2],
    /// Data.
    pub data: [u8; 8],
}

// SAFETY: repr(C), integers only; `len` beyond 8 is refused where a frame is rebuilt.
unsafe impl ipc_types::ring::Pod for ShmFrame {}

/// One endpoint on an emulated bus.
pub struct ShmBus {
    interface: String,
    tag: u64,
    ring: RingReader<ShmFrame>,
    lost: u64,
    /// Frames were sent since the last flush.
    unflushed: bool,
    /// Flushes notify (off in lockstep, where the hand-offs do the waking).
    wakeups: bool,
    notifier: Notifier<ipc::Service>,
    listener: Listener<ipc::Service>,
    // Declared last: ports must drop before their node.
    _node: Node<ipc::Service>,
}

fn open_err(
    interface: &str,
    what: &str,
    e: impl std::error::Error + Send + Sync + 'static,
) -> OpenError {
    OpenError {
        interface: interface.to_string(),
        reason: format!("{what}: {e}"),
        source: Some(Box::new(e)),
    }
}

fn endpoint_tag() -> u64 {
    // pid, time and a per-process counter: unique among the endpoints of one machine.
    use std::sync::atomic::{AtomicU64, Ordering};
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let pid = u64::from(std::process::id());
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let t = ipc_types::monotonic_ns();
    (pid << 40) ^ (n << 32) ^ (t & 0xFFFF_FFFF) ^ 0x9E37_79B9_7F4A_7C15
}

impl ShmBus {
    /// Opens (creating if needed) the emulated bus `shm:NAME` of `instance`.
    pub fn open(interface: &str, instance: &str) -> Result<Self, OpenError> {
        let name = interface.strip_prefix("shm:").unwrap_or(interface);
        let config = ipc_types::services::iceoryx_config(instance)
            .map_err(|e| open_err(interface, "instance", e))?;
        let node = NodeBuilder::new()
            .config(&config)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| open_err(interface, "iceoryx2 node", e))?;
        let frames_name = ipc_types::services::can_bus_frames(name);
        let event_name: ServiceName = ipc_types::services::can_bus_event(name)
            .as_str()
            .try_into()
            .map_err(|e| open_err(interface, "service name", e))?;
        let ring = ShmRing::<ShmFrame>::open(instance, &frames_name, RX_BUFFER_FRAMES)
            .map_err(|e| open_err(interface, "frame ring", e))?
            .into_reader();
        let events = node
            .service_builder(&event_name)
            .event()
            .max_listeners(MAX_ENDPOINTS)
            .max_notifiers(MAX_ENDPOINTS)
            .open_or_create()
            .map_err(|e| open_err(interface, "event service", e))?;
        let notifier = events
            .notifier_builder()
            .create()
            .map_err(|e| open_err(interface, "notifier", e))?;
        let listener = events
            .listener_builder()
            .create()
            .map_err(|e| open_err(interface, "listener", e))?;
        Ok(Self {
            interface: interface.to_string(),
            tag: endpoint_tag(),
            ring,
            lost: 0,
            unflushed: false,
            wakeups: true,
            notifier,
            listener,
            _node: node,
        })
    }
}

impl ShmBus {
    /// Whether flushes wake the other endpoints. Lockstep turns them off: there the hal and the
    /// plant hand each batch over explicitly and take its frames without waiting, so a wake-up
    /// per batch and bus would only cost two system calls and a context switch.
    pub fn set_wakeups(&mut self, on: bool) {
        self.wakeups = on;
    }

    /// Frames this endpoint lost because it fell a whole ring behind.
    pub fn frames_lost(&self) -> u64 {
        self.lost
    }
}

impl CanBus for ShmBus {
    fn send(&mut self, frame: &CanFrame) -> Result<(), BusError> {
        self.ring.push(&ShmFrame {
            sender: self.tag,
            stamp_ns: ipc_types::monotonic_ns(),
            id: frame.id,
            len: frame.len.min(8),
            flags: u8::from(frame.extended) | (u8::from(frame.rtr) << 1),
            reserved: [0; 2],
            data: frame.data,
        });
        self.unflushed = true;
        Ok(())
    }

    fn flush(&mut self) -> Result<(), BusError> {
        if std::mem::take(&mut self.unflushed) && self.wakeups {
            self.notifier.notify().map_err(|_| BusError::Transport)?;
        }
        Ok(())
    }

    fn try_recv(&mut self) -> Result<Option<CanFrame>, BusError> {
        loop {
            let f = match self.ring.pop() {
                Pop::Empty => return Ok(None),
                Pop::Lost(n) => {
                    // An overrun receive FIFO: the frames are gone, as on a real controller.
                    self.lost += n;
                    continue;
                }
                Pop::Sample(f) => f,
            };
            if f.sender == self.tag {
                continue;
            }
            return Ok(Some(CanFrame {
                id: f.id,
                len: f.len.min(8),
                data: f.data,
                extended: f.flags & 1 != 0,
                rtr: f.flags & 2 != 0,
            }));
        }
    }

    fn wait_fd(&self) -> RawFd {
        unsafe { self.listener.file_descriptor().native_handle() }
    }

    fn clear_wakeup(&mut self) {
        // Without wake-ups (lockstep) nobody notifies this bus: nothing to drain.
        if !self.wakeups {
            return;
        }
        // Drain the notifications that made the descriptor readable; frames are read separately.
        let _ = self.listener.try_wait(|_| {});
    }

    fn interface(&self) -> &str {
        &self.interface
    }
}
