//! What kind of network link an interface is, asked of the kernel over rtnetlink
//! (`RTM_GETLINK`, the `IFLA_LINKINFO` → `IFLA_INFO_KIND` attribute): `vcan` for a virtual CAN
//! bus, `vxcan` for a virtual tunnel, none for a physical CAN controller (its driver registers
//! no link kind). The simulator uses it to refuse any interface that is not a vcan, so that
//! emulated drivers never answer on a bus with real motors on it.

use std::io;

const IFLA_LINKINFO: u16 = 18;
const IFLA_INFO_KIND: u16 = 1;
const NLA_TYPE_MASK: u16 = 0x3fff;

/// The link kind of interface `name` (`Some("vcan")`, `None` for a physical device), or an
/// error when there is no such interface or the kernel does not answer.
pub fn link_kind(name: &str) -> io::Result<Option<String>> {
    let cname = std::ffi::CString::new(name)
        .map_err(|_| io::Error::new(io::ErrorKind::InvalidInput, "interface name with NUL"))?;
    // SAFETY: a NUL-terminated name.
    let index = unsafe { libc::if_nametoindex(cname.as_ptr()) };
    if index == 0 {
        return Err(io::Error::new(
            io::ErrorKind::NotFound,
            format!("no network interface `{name}`"),
        ));
    }
    // SAFETY: plain socket syscalls; the fd is closed by OwnedFd.
    let fd = unsafe {
        let fd = libc::socket(
            libc::AF_NETLINK,
            libc::SOCK_RAW | libc::SOCK_CLOEXEC,
            libc::NETLINK_ROUTE,
        );
        if fd < 0 {
            return Err(io::Error::last_os_error());
        }
        <std::os::fd::OwnedFd as std::os::fd::FromRawFd>::from_raw_fd(fd)
    };
    let raw = std::os::fd::AsRawFd::as_raw_fd(&fd);
    // Request: nlmsghdr (16 bytes) + ifinfomsg (16 bytes).
    let mut req = [0u8; 32];
    req[0..4].copy_from_slice(&32u32.to_ne_bytes());
    req[4..6].copy_from_slice(&libc::RTM_GETLINK.to_ne_bytes());
    req[6..8].copy_from_slice(&(libc::NLM_F_REQUEST as u16).to_ne_bytes());
    req[8..12].copy_from_slice(&1u32.to_ne_bytes());
    req[16] = libc::AF_UNSPEC as u8;
    req[20..24].copy_from_slice(&(index as i32).to_ne_bytes());
    // SAFETY: the buffer outlives the call.
    if unsafe { libc::send(raw, req.as_ptr().cast(), req.len(), 0) } < 0 {
        return Err(io::Error::last_os_error());
    }
    let mut buf = vec![0u8; 32 * 1024];
    // SAFETY: the buffer outlives the call.
    let n = unsafe { libc::recv(raw, buf.as_mut_ptr().cast(), buf.len(), 0) };
    if n < 0 {
        return Err(io::Error::last_os_error());
    }
    parse_reply(&buf[..n as usize])
}

fn u16_at(b: &[u8], at: usize) -> Option<u16> {
    Some(u16::from_ne_bytes(b.get(at..at + 2)?.try_into().ok()?))
}

fn u32_at(b: &[u8], at: usize) -> Option<u32> {
    Some(u32::from_ne_bytes(b.get(at..at + 4)?.try_into().ok()?))
}

/// The attributes `(type, payload)` in `b`, each padded to 4 bytes.
fn attributes(mut b: &[u8]) -> impl Iterator<Item = (u16, &[u8])> {
    std::iter::from_fn(move || {
        let len = usize::from(u16_at(b, 0)?);
        let kind = u16_at(b, 2)? & NLA_TYPE_MASK;
        if len < 4 || len > b.len() {
            return None;
        }
        let payload = &b[4..len];
        b = &b[len.next_multiple_of(4).min(b.len())..];
        Some((kind, payload))
    })
}

fn parse_reply(b: &[u8]) -> io::Result<Option<String>> {
    let bad = || io::Error::new(io::ErrorKind::InvalidData, "malformed rtnetlink reply");
    let len = u32_at(b, 0).ok_or_else(bad)? as usize;
    let kind = u16_at(b, 4).ok_or_else(bad)?;
    if kind == libc::NLMSG_ERROR as u16 {
        let errno = u32_at(b, 16).ok_or_else(bad)? as i32;
        return Err(io::Error::from_raw_os_error(-errno));
    }
    if kind != libc::RTM_NEWLINK || len > b.len() || len < 32 {
        return Err(bad());
    }
    let link_info = attributes(&b[32..len]).find(|(t, _)| *t == IFLA_LINKINFO);
    Ok(link_info.and_then(|(_, nested)| {
        attributes(nested)
            .find(|(t, _)| *t == IFLA_INFO_KIND)
            .map(|(_, k)| {
                String::from_utf8_lossy(k)
                    .trim_end_matches('\0')
                    .to_string()
            })
    }))
}

/// Ok when `name` is a vcan; else an error saying what it is.
pub fn require_vcan(name: &str) -> Result<(), String> {
    match link_kind(name) {
        Ok(Some(k)) if k == "vcan" => Ok(()),
        Ok(Some(k)) => Err(format!(
            "`{name}` is a `{k}` link, not a vcan: the simulator never drives a real bus"
        )),
        Ok(None) => Err(format!(
            "`{name}` is a physical device (no link kind), not a vcan: the simulator never drives a real bus"
        )),
        Err(e) => Err(format!(
            "`{name}`: cannot ask the kernel its link kind: {e}"
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn loopback_has_no_link_kind_and_is_refused_as_not_a_vcan() {
        assert_eq!(link_kind("lo").unwrap(), None);
        let e = require_vcan("lo").unwrap_err();
        assert!(e.contains("not a vcan"), "{e}");
    }

    #[test]
    fn a_missing_interface_is_an_error_naming_it() {
        let e = link_kind("nosuchcan9").unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::NotFound);
        assert!(e.to_string().contains("nosuchcan9"));
    }

    #[test]
    fn the_kind_is_read_from_a_nested_link_info_attribute() {
        // A reply as the kernel sends it for a vcan: nlmsghdr, ifinfomsg, IFLA_IFNAME,
        // IFLA_LINKINFO { IFLA_INFO_KIND "vcan\0" }.
        let mut b = vec![0u8; 32];
        b[4..6].copy_from_slice(&libc::RTM_NEWLINK.to_ne_bytes());
        let attr = |t: u16, payload: &[u8]| {
            let mut a = Vec::new();
            a.extend_from_slice(&((4 + payload.len()) as u16).to_ne_bytes());
            a.extend_from_slice(&t.to_ne_bytes());
            a.extend_from_slice(payload);
            while a.len() % 4 != 0 {
                a.push(0);
            }
            a
        };
        b.extend(attr(3, b"vcan0\0"));
        b.extend(attr(IFLA_LINKINFO, &attr(IFLA_INFO_KIND, b"vcan\0")));
        let len = b.len() as u32;
        b[0..4].copy_from_slice(&len.to_ne_bytes());
        assert_eq!(parse_reply(&b).unwrap().as_deref(), Some("vcan"));
        // Cut short: an error, no panic.
        assert!(parse_reply(&b[..20]).is_err());
    }
}
