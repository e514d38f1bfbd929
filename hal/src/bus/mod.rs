//! CAN buses: one trait, two back-ends chosen by interface name.
//!
//! A bus is one socket on one wire; it knows nothing of motors (that is the codec's and the
//! joint's business, see [`crate::mit`]). `vcan0`, `can0`, … open a SocketCAN socket; `shm:NAME`
//! opens the emulated broadcast bus in shared memory, for kernels without CAN (docs/vcan-vm.md).
//! Both are non-blocking and expose a file descriptor, so a [`BusSet`] can wait on all of them at
//! once with `ppoll` until a deadline.

pub mod link;
pub mod shm;
pub mod socketcan;

#[cfg(any(test, feature = "conformance"))]
pub mod conformance;

use crate::frame::CanFrame;
use std::os::fd::RawFd;

/// A bus-level error; small and `Copy`, as it is returned on the tick path.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum BusError {
    /// The interface is down or gone (ENETDOWN, ENXIO, ENODEV).
    #[error("interface down")]
    Down,
    /// The transmit queue is full.
    #[error("transmit queue full")]
    TxFull,
    /// Any other OS error, by errno.
    #[error("os error {0}")]
    Os(i32),
    /// The shared-memory transport failed.
    #[error("shared-memory transport failure")]
    Transport,
}

/// Error opening a bus.
#[derive(Debug, thiserror::Error)]
#[error("cannot open CAN interface `{interface}`: {reason}")]
pub struct OpenError {
    /// Interface name as configured.
    pub interface: String,
    /// Why, and what to do about it.
    pub reason: String,
    /// The underlying error (the OS's, or iceoryx2's for the emulated bus).
    #[source]
    pub source: Option<Box<dyn std::error::Error + Send + Sync + 'static>>,
}

/// One CAN bus endpoint.
pub trait CanBus {
    /// Queues one frame. Every other endpoint can receive it once this returns; one that is
    /// waiting on [`CanBus::wait_fd`] is woken by the next [`CanBus::flush`] at the latest, so
    /// a sender flushes after each batch of frames. allocates: no, blocks: no.
    fn send(&mut self, frame: &CanFrame) -> Result<(), BusError>;
    /// Wakes the endpoints waiting for the frames sent since the last flush (one wake-up per
    /// batch rather than per frame). allocates: no, blocks: no.
    fn flush(&mut self) -> Result<(), BusError>;
    /// Takes the next received frame, if any; never returns frames this endpoint sent.
    /// allocates: no, blocks: no.
    fn try_recv(&mut self) -> Result<Option<CanFrame>, BusError>;
    /// A descriptor that becomes readable when `try_recv` may have a frame.
    fn wait_fd(&self) -> RawFd;
    /// Clears the wake-up state after the descriptor polled readable. allocates: no, blocks: no.
    fn clear_wakeup(&mut self);
    /// The interface name this endpoint was opened on.
    fn interface(&self) -> &str;
}

/// Which back-end an interface name selects.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    /// Kernel SocketCAN.
    SocketCan,
    /// Shared-memory emulated bus.
    Shm,
}

impl Backend {
    /// `shm:NAME` selects the shared-memory bus; anything else is a SocketCAN interface.
    pub fn of(interface: &str) -> Backend {
        if interface.starts_with("shm:") {
            Backend::Shm
        } else {
            Backend::SocketCan
        }
    }
}

/// A bus of either back-end (static dispatch on the tick path). The size difference between the
/// variants does not matter: a process holds a handful, created once.
#[allow(clippy::large_enum_variant)]
pub enum AnyBus {
    /// Shared-memory bus.
    Shm(shm::ShmBus),
    /// SocketCAN bus.
    SocketCan(socketcan::SocketCanBus),
}

impl AnyBus {
    /// See [`shm::ShmBus::set_wakeups`]; SocketCAN's kernel wakes readers regardless.
    pub fn set_wakeups(&mut self, on: bool) {
        if let AnyBus::Shm(b) = self {
            b.set_wakeups(on);
        }
    }

    /// Opens `interface`; `node_tag` distinguishes this endpoint's own frames on a shared bus
    /// and `instance` selects the shared-memory namespace (see `ipc_types::services`).
    pub fn open(interface: &str, instance: &str) -> Result<Self, OpenError> {
        match Backend::of(interface) {
            Backend::Shm => Ok(AnyBus::Shm(shm::ShmBus::open(interface, instance)?)),
            Backend::SocketCan => Ok(AnyBus::SocketCan(socketcan::SocketCanBus::open(interface)?)),
        }
    }
}

impl CanBus for AnyBus {
    fn send(&mut self, frame: &CanFrame) -> Result<(), BusError> {
        match self {
            AnyBus::Shm(b) => b.send(frame),
            AnyBus::SocketCan(b) => b.send(frame),
        }
    }
    fn flush(&mut self) -> Result<(), BusError> {
        match self {
            AnyBus::Shm(b) => b.flush(),
            AnyBus::SocketCan(b) => b.flush(),
        }
    }
    fn try_recv(&mut self) -> Result<Option<CanFrame>, BusError> {
        match self {
            AnyBus::Shm(b) => b.try_recv(),
            AnyBus::SocketCan(b) => b.try_recv(),
        }
    }
    fn wait_fd(&self) -> RawFd {
        match self {
            AnyBus::Shm(b) => b.wait_fd(),
            AnyBus::SocketCan(b) => b.wait_fd(),
        }
    }
    fn clear_wakeup(&mut self) {
        match self {
            AnyBus::Shm(b) => b.clear_wakeup(),
            AnyBus::SocketCan(b) => b.clear_wakeup(),
        }
    }
    fn interface(&self) -> &str {
        match self {
            AnyBus::Shm(b) => b.interface(),
            AnyBus::SocketCan(b) => b.interface(),
        }
    }
}

/// Capacity of a [`BusSet`]'s preallocated poll table.
pub const MAX_BUSES: usize = 16;

/// All buses of a process, waited on together.
pub struct BusSet<B: CanBus> {
    buses: Vec<B>,
    /// One entry per bus, and one more for [`BusSet::wait_with`]'s extra descriptor.
    pollfds: [libc::pollfd; MAX_BUSES + 1],
    next: usize,
}

impl<B: CanBus> BusSet<B> {
    /// Takes ownership of the buses (at most [`MAX_BUSES`]).
    pub fn new(buses: Vec<B>) -> Self {
        assert!(buses.len() <= MAX_BUSES, "at most {MAX_BUSES} buses");
        let mut pollfds = [libc::pollfd {
            fd: -1,
            events: 0,
            revents: 0,
        }; MAX_BUSES + 1];
        for (p, b) in pollfds.iter_mut().zip(&buses) {
            p.fd = b.wait_fd();
            p.events = libc::POLLIN;
        }
        Self {
            buses,
            pollfds,
            next: 0,
        }
    }

    /// Number of buses.
    pub fn len(&self) -> usize {
        self.buses.len()
    }

    /// True when there are no buses.
    pub fn is_empty(&self) -> bool {
        self.buses.is_empty()
    }

    /// The bus at `index`.
    pub fn bus_mut(&mut self, index: usize) -> &mut B {
        &mut self.buses[index]
    }

    /// The buses.
    pub fn buses(&self) -> &[B] {
        &self.buses
    }

    /// Every bus, for settings (e.g. [`AnyBus::set_wakeups`]).
    pub fn buses_mut(&mut self) -> &mut [B] {
        &mut self.buses
    }

    /// Sends `frame` on bus `index`; [`BusSet::flush`] after the batch. allocates: no,
    /// blocks: no.
    pub fn send(&mut self, index: usize, frame: &CanFrame) -> Result<(), BusError> {
        self.buses[index].send(frame)
    }

    /// Flushes every bus (wakes the endpoints waiting for this batch's frames); returns how many
    /// buses failed to. allocates: no, blocks: no.
    pub fn flush(&mut self) -> usize {
        self.buses
            .iter_mut()
            .map(|b| b.flush())
            .filter(Result::is_err)
            .count()
    }

    /// The next frame already received on any bus, without waiting. allocates: no,
    /// blocks: no.
    pub fn try_recv_any(&mut self) -> Result<Option<(usize, CanFrame)>, (usize, BusError)> {
        self.recv_until(0)
    }

    /// Clears every bus's wake-up state, for a caller that is about to take every frame with
    /// [`BusSet::try_recv_any`] instead of waiting for them. allocates: no, blocks: no.
    pub fn clear_wakeups(&mut self) {
        for b in &mut self.buses {
            b.clear_wakeup();
        }
    }

    /// The next frame from any bus, waiting until `deadline_ns` (`CLOCK_MONOTONIC`) at the
    /// latest; `Ok(None)` once the deadline has passed. Buses are served round-robin so a
    /// flooded bus cannot starve the others. Receive errors are returned with the bus index.
    /// allocates: no; blocks: until a frame or the deadline.
    pub fn recv_until(
        &mut self,
        deadline_ns: u64,
    ) -> Result<Option<(usize, CanFrame)>, (usize, BusError)> {
        let n = self.buses.len();
        if n == 0 {
            return Ok(None);
        }
        loop {
            for k in 0..n {
                let i = (self.next + k) % n;
                match self.buses[i].try_recv() {
                    Ok(Some(f)) => {
                        self.next = (i + 1) % n;
                        return Ok(Some((i, f)));
                    }
                    Ok(None) => {}
                    Err(e) => {
                        self.next = (i + 1) % n;
                        return Err((i, e));
                    }
                }
            }
            if ipc_types::monotonic_ns() >= deadline_ns {
                return Ok(None);
            }
            self.poll(n, deadline_ns);
        }
    }

    /// Waits until a bus or the descriptor `extra` may have something to read, or until
    /// `deadline_ns` (`CLOCK_MONOTONIC`); returns whether `extra` polled readable (the caller
    /// drains it). allocates: no; blocks: until then.
    pub fn wait_with(&mut self, extra: RawFd, deadline_ns: u64) -> bool {
        let n = self.buses.len();
        self.pollfds[n] = libc::pollfd {
            fd: extra,
            events: libc::POLLIN,
            revents: 0,
        };
        self.poll(n + 1, deadline_ns);
        self.pollfds[n].revents != 0
    }

    /// `ppoll` on the first `count` descriptors until `deadline_ns`, clearing the wake-up
    /// state of the buses that polled readable.
    fn poll(&mut self, count: usize, deadline_ns: u64) {
        let wait = deadline_ns.saturating_sub(ipc_types::monotonic_ns());
        let ts = libc::timespec {
            tv_sec: (wait / 1_000_000_000) as libc::time_t,
            tv_nsec: (wait % 1_000_000_000) as libc::c_long,
        };
        for p in &mut self.pollfds[..count] {
            p.revents = 0;
        }
        // SAFETY: pollfds holds `count` initialised entries; ts and the null sigmask are valid.
        let r = unsafe {
            libc::ppoll(
                self.pollfds.as_mut_ptr(),
                count as libc::nfds_t,
                &ts,
                std::ptr::null(),
            )
        };
        if r > 0 {
            for i in 0..self.buses.len() {
                if self.pollfds[i].revents != 0 {
                    self.buses[i].clear_wakeup();
                }
            }
        }
    }
}
