//! The SocketCAN back-end: one non-blocking raw CAN socket bound to one kernel interface
//! (`can0`, `vcan0`, …), through the `socketcan` crate.
//!
//! The socket keeps the kernel defaults that make it behave like a node on a wire: loopback on
//! (other sockets on this machine see our frames, as the simulator must), our own frames not
//! received back, and no error frames. Kernels built without CAN (these development and CI
//! machines, docs/vcan-vm.md) cannot open it; [`SocketCanBus::open`] says so and points to the
//! shared-memory bus instead.

use super::{BusError, CanBus, OpenError};
use crate::frame::CanFrame;
use ::socketcan::{
    CanSocket, EmbeddedFrame, ExtendedId, Frame, Id, Socket, SocketOptions, StandardId,
};
use std::io;
use std::os::fd::{AsRawFd, RawFd};

/// A SocketCAN raw socket bound to one interface.
pub struct SocketCanBus {
    interface: String,
    socket: CanSocket,
}

/// Whether this kernel can create CAN sockets at all: `Err` with the reason when it cannot.
fn probe_kernel_can() -> io::Result<()> {
    // SAFETY: plain socket(2) call; the descriptor is closed right away.
    let fd = unsafe {
        libc::socket(
            libc::PF_CAN,
            libc::SOCK_RAW | libc::SOCK_CLOEXEC,
            libc::CAN_RAW,
        )
    };
    if fd < 0 {
        return Err(io::Error::last_os_error());
    }
    // SAFETY: fd was just returned by socket(2) and is owned here.
    unsafe { libc::close(fd) };
    Ok(())
}

fn open_error(interface: &str, e: io::Error) -> OpenError {
    let reason = match probe_kernel_can() {
        Err(probe) => format!(
            "this kernel has no SocketCAN support (socket(PF_CAN) failed: {probe}); use an \
             emulated bus (`shm:NAME` as the interface) or run under scripts/vcan-vm for a real \
             vcan"
        ),
        Ok(()) => format!(
            "{e}; check that the interface exists and is up (`ip link show {interface}`; a \
             virtual one: `ip link add dev {interface} type vcan && ip link set up \
             {interface}`), or use an emulated bus (`shm:NAME`)"
        ),
    };
    OpenError {
        interface: interface.to_string(),
        reason,
        source: Some(Box::new(e)),
    }
}

/// Receive buffer asked for, bytes (about 1 300 frames of kernel bookkeeping each).
const RECEIVE_BUFFER_BYTES: libc::c_int = 1 << 20;

impl SocketCanBus {
    /// Opens a non-blocking raw CAN socket on `interface`.
    pub fn open(interface: &str) -> Result<Self, OpenError> {
        let socket = CanSocket::open(interface).map_err(|e| open_error(interface, e))?;
        let setup = |what: &str, r: io::Result<()>| {
            r.map_err(|e| OpenError {
                interface: interface.to_string(),
                reason: format!("cannot {what}: {e}"),
                source: Some(Box::new(e)),
            })
        };
        // Non-blocking: the tick waits in `BusSet::recv_until`'s ppoll, never in a read.
        setup("make the socket non-blocking", socket.set_nonblocking(true))?;
        // Stated explicitly rather than trusted as defaults: other local sockets (the simulator)
        // must see our frames, and the `CanBus` contract says we never see our own.
        setup("enable loopback", socket.set_loopback(true))?;
        setup(
            "disable receiving own frames",
            socket.set_recv_own_msgs(false),
        )?;
        setup("disable error frames", socket.set_error_filter_drop_all())?;
        setup("accept all frames", socket.set_filter_accept_all())?;
        // Room for bursts: a receive buffer that overflows drops frames silently, and another
        // node's traffic shares it with our replies. Best effort: beyond net.core.rmem_max only
        // with CAP_NET_ADMIN (SO_RCVBUFFORCE), else capped there.
        let bytes: libc::c_int = RECEIVE_BUFFER_BYTES;
        for opt in [libc::SO_RCVBUFFORCE, libc::SO_RCVBUF] {
            // SAFETY: setsockopt on our socket with a pointer to a c_int of the stated size.
            let r = unsafe {
                libc::setsockopt(
                    socket.as_raw_fd(),
                    libc::SOL_SOCKET,
                    opt,
                    (&bytes as *const libc::c_int).cast(),
                    std::mem::size_of::<libc::c_int>() as libc::socklen_t,
                )
            };
            if r == 0 {
                break;
            }
        }
        Ok(Self {
            interface: interface.to_string(),
            socket,
        })
    }
}

/// The `socketcan` frame for `f`; `None` when its id or length is impossible on classic CAN.
fn to_socketcan(f: &CanFrame) -> Option<::socketcan::CanFrame> {
    let len = usize::from(f.len);
    if len > 8 {
        return None;
    }
    let id: Id = if f.extended {
        ExtendedId::new(f.id)?.into()
    } else {
        StandardId::new(u16::try_from(f.id).ok()?)?.into()
    };
    if f.rtr {
        ::socketcan::CanFrame::new_remote(id, len)
    } else {
        ::socketcan::CanFrame::new(id, &f.data[..len])
    }
}

/// Our frame for a received `socketcan` frame; `None` for error frames, which report the
/// controller's state and are not traffic.
fn from_socketcan(f: &::socketcan::CanFrame) -> Option<CanFrame> {
    let rtr = match f {
        ::socketcan::CanFrame::Error(_) => return None,
        ::socketcan::CanFrame::Remote(_) => true,
        ::socketcan::CanFrame::Data(_) => false,
    };
    let len = f.dlc().min(8);
    let mut data = [0u8; 8];
    if !rtr {
        // A remote frame's DLC is a request size; it carries no data bytes.
        let d = f.data();
        let n = d.len().min(8);
        data[..n].copy_from_slice(&d[..n]);
    }
    Some(CanFrame {
        id: f.raw_id(),
        len: len as u8,
        data,
        extended: f.is_extended(),
        rtr,
    })
}

/// The bus-level meaning of an OS error from a CAN socket.
fn bus_error(e: &io::Error) -> BusError {
    match e.raw_os_error() {
        // ENOBUFS is what a full SocketCAN transmit queue reports; EAGAIN (= EWOULDBLOCK) what a
        // full non-blocking socket buffer does.
        Some(libc::ENOBUFS | libc::EAGAIN) => BusError::TxFull,
        Some(libc::ENETDOWN | libc::ENXIO | libc::ENODEV) => BusError::Down,
        Some(errno) => BusError::Os(errno),
        // Short reads and writes carry no errno; a CAN socket transfers whole frames or fails.
        None => BusError::Os(libc::EIO),
    }
}

impl CanBus for SocketCanBus {
    /// allocates: no, blocks: no. A frame with an impossible id or length is refused with
    /// `Os(EINVAL)`, as the kernel would.
    fn send(&mut self, frame: &CanFrame) -> Result<(), BusError> {
        let f = to_socketcan(frame).ok_or(BusError::Os(libc::EINVAL))?;
        self.socket.write_frame(&f).map_err(|e| bus_error(&e))
    }

    fn flush(&mut self) -> Result<(), BusError> {
        Ok(()) // the kernel delivers every frame as it is sent
    }

    /// allocates: no, blocks: no. Error frames are skipped.
    fn try_recv(&mut self) -> Result<Option<CanFrame>, BusError> {
        loop {
            match self.socket.read_frame() {
                Ok(f) => {
                    if let Some(frame) = from_socketcan(&f) {
                        return Ok(Some(frame));
                    }
                }
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => return Ok(None),
                Err(e) => return Err(bus_error(&e)),
            }
        }
    }

    fn wait_fd(&self) -> RawFd {
        self.socket.as_raw_fd()
    }

    fn clear_wakeup(&mut self) {
        // Readability is the receive queue itself; reading the frames clears it.
    }

    fn interface(&self) -> &str {
        &self.interface
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_convert_to_socketcan_and_back_unchanged() {
        let cases = [
            CanFrame::from_parts(0x123, &[1, 2, 3, 4, 5, 6, 7, 8], false, false),
            CanFrame::from_parts(0x7FF, &[], false, false),
            CanFrame::from_parts(0x1ABC_DEF0, &[9, 8, 7], true, false),
            // Extended id below 0x800: must stay extended, not turn into a standard one.
            CanFrame::from_parts(0x5, &[1], true, false),
            CanFrame::from_parts(0x42, &[0; 4], false, true),
            CanFrame::from_parts(0x1000_0000, &[0; 8], true, true),
        ];
        for f in cases {
            let s = to_socketcan(&f).unwrap();
            assert_eq!(from_socketcan(&s), Some(f), "{f:?} via {s:?}");
        }
        for n in 0..=8 {
            let data: Vec<u8> = (0..n).map(|i| 0xA0 + i).collect();
            let f = CanFrame::from_parts(0x10, &data, false, false);
            assert_eq!(from_socketcan(&to_socketcan(&f).unwrap()), Some(f));
        }
    }

    #[test]
    fn impossible_ids_and_lengths_are_not_converted() {
        assert!(to_socketcan(&CanFrame::from_parts(0x800, &[], false, false)).is_none());
        assert!(to_socketcan(&CanFrame::from_parts(0x2000_0000, &[], true, false)).is_none());
        let mut long = CanFrame::from_parts(1, &[0; 8], false, false);
        long.len = 9;
        assert!(to_socketcan(&long).is_none());
    }

    #[test]
    fn error_frames_are_not_traffic() {
        let e = ::socketcan::CanErrorFrame::new_error(0x004, &[0; 8]).unwrap();
        assert_eq!(from_socketcan(&::socketcan::CanFrame::Error(e)), None);
    }

    #[test]
    fn errno_maps_to_tx_full_down_or_os() {
        let os = io::Error::from_raw_os_error;
        assert_eq!(bus_error(&os(libc::ENOBUFS)), BusError::TxFull);
        assert_eq!(bus_error(&os(libc::EAGAIN)), BusError::TxFull);
        assert_eq!(bus_error(&os(libc::ENETDOWN)), BusError::Down);
        assert_eq!(bus_error(&os(libc::ENXIO)), BusError::Down);
        assert_eq!(bus_error(&os(libc::ENODEV)), BusError::Down);
        assert_eq!(bus_error(&os(libc::EPERM)), BusError::Os(libc::EPERM));
        assert_eq!(
            bus_error(&io::Error::from(io::ErrorKind::WriteZero)),
            BusError::Os(libc::EIO)
        );
    }

    #[test]
    fn opening_a_missing_interface_names_it_and_says_what_to_use_instead() {
        let e = match SocketCanBus::open("keelnosuch7") {
            Ok(_) => panic!("interface keelnosuch7 should not exist"),
            Err(e) => e,
        };
        assert_eq!(e.interface, "keelnosuch7");
        assert!(e.reason.contains("shm:NAME"), "{e}");
        if probe_kernel_can().is_err() {
            // This machine: the kernel has no CAN, and the message must say so.
            assert!(e.reason.contains("no SocketCAN support"), "{e}");
            assert!(e.reason.contains("scripts/vcan-vm"), "{e}");
        } else {
            assert!(e.reason.contains("ip link"), "{e}");
        }
        assert!(e.to_string().contains("keelnosuch7"), "{e}");
    }
}
