//! A raw SocketCAN socket with nothing of Keel's in between (plain `socket`/`bind`/`write`/
//! `read` through libc): the reference that `keel latency` sets beside the hal's bus back-end,
//! and the listener `keel record` uses to record a SocketCAN bus from another process (a raw
//! socket receives every frame other sockets send on the interface).

use std::io;
use std::os::fd::RawFd;

/// A frame as read from a raw socket.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RawFrame {
    /// CAN id with the kernel's flag bits (EFF, RTR, ERR) in the top bits.
    pub id: u32,
    /// Data length.
    pub len: u8,
    /// Data.
    pub data: [u8; 8],
}

/// A raw CAN socket bound to one interface, non-blocking.
pub struct RawCan {
    fd: RawFd,
}

impl Drop for RawCan {
    fn drop(&mut self) {
        // SAFETY: the descriptor is ours.
        unsafe { libc::close(self.fd) };
    }
}

impl RawCan {
    /// Opens a raw socket on `interface` (e.g. `vcan0`).
    pub fn open(interface: &str) -> io::Result<Self> {
        let name = std::ffi::CString::new(interface).map_err(io::Error::other)?;
        // SAFETY: plain syscalls; the address is initialised before bind.
        unsafe {
            let fd = libc::socket(
                libc::PF_CAN,
                libc::SOCK_RAW | libc::SOCK_CLOEXEC | libc::SOCK_NONBLOCK,
                libc::CAN_RAW,
            );
            if fd < 0 {
                return Err(io::Error::last_os_error());
            }
            let s = Self { fd };
            let ifindex = libc::if_nametoindex(name.as_ptr());
            if ifindex == 0 {
                return Err(io::Error::last_os_error());
            }
            let mut addr: libc::sockaddr_can = std::mem::zeroed();
            addr.can_family = libc::AF_CAN as libc::sa_family_t;
            addr.can_ifindex = ifindex as libc::c_int;
            if libc::bind(
                fd,
                (&addr as *const libc::sockaddr_can).cast(),
                std::mem::size_of::<libc::sockaddr_can>() as libc::socklen_t,
            ) != 0
            {
                return Err(io::Error::last_os_error());
            }
            Ok(s)
        }
    }

    /// The descriptor, for `ppoll`.
    pub fn fd(&self) -> RawFd {
        self.fd
    }

    /// Sends a standard data frame.
    pub fn send(&self, id: u32, data: &[u8]) -> io::Result<()> {
        // SAFETY: a zeroed can_frame is valid; write(2) reads exactly its size.
        unsafe {
            let mut f: libc::can_frame = std::mem::zeroed();
            f.can_id = id;
            let n = data.len().min(8);
            f.can_dlc = n as u8;
            f.data[..n].copy_from_slice(&data[..n]);
            let size = std::mem::size_of::<libc::can_frame>();
            let w = libc::write(self.fd, (&f as *const libc::can_frame).cast(), size);
            if w != size as isize {
                return Err(io::Error::last_os_error());
            }
        }
        Ok(())
    }

    /// The next frame, if one is waiting.
    pub fn try_recv(&self) -> io::Result<Option<RawFrame>> {
        // SAFETY: read(2) into a can_frame we own.
        unsafe {
            let mut f: libc::can_frame = std::mem::zeroed();
            let size = std::mem::size_of::<libc::can_frame>();
            let r = libc::read(self.fd, (&mut f as *mut libc::can_frame).cast(), size);
            if r < 0 {
                let e = io::Error::last_os_error();
                return if e.kind() == io::ErrorKind::WouldBlock {
                    Ok(None)
                } else {
                    Err(e)
                };
            }
            Ok(Some(RawFrame {
                id: f.can_id,
                len: f.can_dlc.min(8),
                data: f.data,
            }))
        }
    }
}

/// Whether SocketCAN interface `name` exists on this machine.
pub fn interface_exists(name: &str) -> bool {
    std::path::Path::new("/sys/class/net").join(name).exists()
}
