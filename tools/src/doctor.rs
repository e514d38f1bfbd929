//! `keel doctor`: checks a robot computer for real-time readiness and says what to fix: the
//! kernel's preemption model, isolated CPUs, the CPU frequency governor, the real-time limits,
//! the CAN interfaces of the robot config, the shared-memory directories, the service user and
//! time sync. Everything is read from /proc, /sys, `ip` and plain syscalls; nothing is changed.

use serde_json::{Value, json};
use std::path::{Path, PathBuf};

/// `keel doctor` arguments.
#[derive(clap::Args, Debug)]
pub struct DoctorArgs {
    /// Robot config whose CAN interfaces and CPU pins are checked (the embedded reference
    /// robot when absent; /etc/keel/robot.toml on an installed robot computer).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// One JSON object instead of the text report.
    #[arg(long)]
    pub json: bool,
}

/// How a check came out.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Status {
    /// Ready.
    Ok,
    /// Works, but costs latency or margin.
    Warn,
    /// The daemons will not work (or not safely) like this.
    Fail,
    /// Nothing to judge (e.g. an emulated bus).
    Info,
}

impl Status {
    fn name(self) -> &'static str {
        match self {
            Status::Ok => "ok",
            Status::Warn => "warn",
            Status::Fail => "fail",
            Status::Info => "info",
        }
    }
}

/// One check's outcome.
#[derive(Debug, Clone)]
pub struct Check {
    /// Stable identifier (`kernel_preemption`, `can:can0`, …).
    pub id: String,
    /// Outcome.
    pub status: Status,
    /// What was found.
    pub found: String,
    /// What to do about it, unless ok.
    pub fix: Option<String>,
}

fn check(id: &str, status: Status, found: impl Into<String>, fix: Option<&str>) -> Check {
    Check {
        id: id.to_string(),
        status,
        found: found.into(),
        fix: fix.map(str::to_string),
    }
}

fn read(path: impl AsRef<Path>) -> Option<String> {
    std::fs::read_to_string(path)
        .ok()
        .map(|s| s.trim().to_string())
}

fn uname_version() -> String {
    // SAFETY: uname fills a struct we own.
    let mut u: libc::utsname = unsafe { std::mem::zeroed() };
    if unsafe { libc::uname(&mut u) } != 0 {
        return String::new();
    }
    let field = |f: &[libc::c_char]| {
        let bytes: Vec<u8> = f
            .iter()
            .take_while(|c| **c != 0)
            .map(|c| *c as u8)
            .collect();
        String::from_utf8_lossy(&bytes).to_string()
    };
    format!("{} {}", field(&u.release), field(&u.version))
}

fn kernel() -> Check {
    let version = uname_version();
    let rt_flag = read("/sys/kernel/realtime").as_deref() == Some("1");
    if rt_flag || version.contains("PREEMPT_RT") {
        check(
            "kernel_preemption",
            Status::Ok,
            format!("PREEMPT_RT: {version}"),
            None,
        )
    } else {
        let model = if version.contains("PREEMPT_DYNAMIC") {
            "PREEMPT_DYNAMIC (not real-time)"
        } else if version.contains("PREEMPT") {
            "PREEMPT (low-latency desktop, not real-time)"
        } else {
            "no forced preemption"
        };
        check(
            "kernel_preemption",
            Status::Warn,
            format!("{model}: {version}"),
            Some(
                "install a PREEMPT_RT kernel (Debian: apt install linux-image-rt-amd64 or -rt-arm64) and boot it",
            ),
        )
    }
}

/// CPUs listed in a kernel cpu-list parameter (`1,3-5`).
fn cpu_list(text: &str) -> Vec<usize> {
    let mut out = Vec::new();
    for part in text.split(',') {
        // isolcpus takes flags before the list: `isolcpus=managed_irq,domain,2-3`.
        let part = part.trim();
        if let Some((a, b)) = part.split_once('-') {
            if let (Ok(a), Ok(b)) = (a.parse::<usize>(), b.parse::<usize>()) {
                out.extend(a..=b);
            }
        } else if let Ok(c) = part.parse::<usize>() {
            out.push(c);
        }
    }
    out
}

fn isolated_cpus(pins: &[(String, usize)]) -> Check {
    let cmdline = read("/proc/cmdline").unwrap_or_default();
    let param = |name: &str| {
        cmdline
            .split_whitespace()
            .find_map(|w| w.strip_prefix(&format!("{name}=")))
            .map(cpu_list)
            .unwrap_or_default()
    };
    let (isol, nohz) = (param("isolcpus"), param("nohz_full"));
    let found = format!("isolcpus {isol:?}, nohz_full {nohz:?}, pinned {pins:?}");
    let fix = "isolate the cores the hal and controller pin to: add isolcpus=2,3 nohz_full=2,3 rcu_nocbs=2,3 to the kernel command line and set [hal.realtime] cpu / [controller.realtime] cpu to them";
    if isol.is_empty() {
        return check("isolated_cpus", Status::Warn, found, Some(fix));
    }
    let unisolated: Vec<&(String, usize)> =
        pins.iter().filter(|(_, c)| !isol.contains(c)).collect();
    if pins.is_empty() || !unisolated.is_empty() {
        return check("isolated_cpus", Status::Warn, found, Some(fix));
    }
    check("isolated_cpus", Status::Ok, found, None)
}

fn governor() -> Check {
    let mut govs: Vec<String> = Vec::new();
    if let Ok(dir) = std::fs::read_dir("/sys/devices/system/cpu") {
        for e in dir.flatten() {
            if let Some(g) = read(e.path().join("cpufreq/scaling_governor")) {
                govs.push(g);
            }
        }
    }
    govs.sort();
    govs.dedup();
    if govs.is_empty() {
        check(
            "cpufreq_governor",
            Status::Info,
            "no cpufreq (fixed frequency, or a virtual machine)",
            None,
        )
    } else if govs.iter().all(|g| g == "performance") {
        check("cpufreq_governor", Status::Ok, "performance", None)
    } else {
        check(
            "cpufreq_governor",
            Status::Warn,
            govs.join(", "),
            Some(
                "set every core's governor to performance (cpupower frequency-set -g performance, or a udev/tmpfiles rule); frequency changes add wake-up latency",
            ),
        )
    }
}

fn rlimit(resource: libc::__rlimit_resource_t) -> (u64, u64) {
    let mut r = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit fills a struct we own.
    unsafe { libc::getrlimit(resource, &mut r) };
    (r.rlim_cur, r.rlim_max)
}

fn show_limit(v: u64) -> String {
    if v == libc::RLIM_INFINITY {
        "unlimited".into()
    } else {
        v.to_string()
    }
}

fn limits(fifo_priority: i32) -> Vec<Check> {
    // SAFETY: plain syscall.
    let root = unsafe { libc::geteuid() } == 0;
    let (rt, _) = rlimit(libc::RLIMIT_RTPRIO);
    let (mem, _) = rlimit(libc::RLIMIT_MEMLOCK);
    let note = if root {
        " (running as root: limits do not bind root; they bind the keel user)"
    } else {
        ""
    };
    let units = "the keel units set LimitRTPRIO=95 and LimitMEMLOCK=infinity with CAP_SYS_NICE and CAP_IPC_LOCK; for a shell, add `keel - rtprio 95` and `keel - memlock unlimited` to /etc/security/limits.d/keel.conf";
    let rt_ok = root || rt >= fifo_priority as u64;
    let mem_ok = root || mem == libc::RLIM_INFINITY;
    vec![
        check(
            "rlimit_rtprio",
            if rt_ok { Status::Ok } else { Status::Warn },
            format!("{} (needed: {fifo_priority}){note}", show_limit(rt)),
            (!rt_ok).then_some(units),
        ),
        check(
            "rlimit_memlock",
            if mem_ok { Status::Ok } else { Status::Warn },
            format!("{} bytes (needed: unlimited){note}", show_limit(mem)),
            (!mem_ok).then_some(units),
        ),
    ]
}

/// The bit rate `ip -details -json link` reports for `iface`, if any.
fn can_bitrate(iface: &str) -> Option<u64> {
    let out = std::process::Command::new("ip")
        .args(["-details", "-json", "link", "show", "dev", iface])
        .output()
        .ok()?;
    let v: Value = serde_json::from_slice(&out.stdout).ok()?;
    v[0]["linkinfo"]["info_data"]["bittiming"]["bitrate"].as_u64()
}

fn can_interface(iface: &str, bitrate_bps: u32) -> Check {
    let id = format!("can:{iface}");
    if iface.starts_with("shm:") {
        return check(
            &id,
            Status::Info,
            "emulated bus in shared memory (simulation)",
            None,
        );
    }
    let sys = Path::new("/sys/class/net").join(iface);
    if !sys.exists() {
        return check(
            &id,
            Status::Fail,
            "not present",
            Some(
                "connect the CAN adapter and load its driver (or, for a test, `modprobe vcan; ip link add dev IFACE type vcan`); the interface names must match the config's [[bus]] interface",
            ),
        );
    }
    let arphrd_can = read(sys.join("type")).as_deref() == Some("280");
    if !arphrd_can {
        return check(
            &id,
            Status::Fail,
            "not a CAN interface",
            Some("fix [[bus]] interface"),
        );
    }
    let flags = read(sys.join("flags"))
        .and_then(|f| u32::from_str_radix(f.trim_start_matches("0x"), 16).ok())
        .unwrap_or(0);
    let up = flags & libc::IFF_UP as u32 != 0;
    let real = sys.join("device").exists();
    let kind = if real { "real" } else { "virtual (vcan)" };
    let bring_up = format!("ip link set {iface} up type can bitrate {bitrate_bps}");
    if !up {
        let fix = if real {
            bring_up.clone()
        } else {
            format!("ip link set {iface} up")
        };
        return check(&id, Status::Fail, format!("{kind}, down"), Some(&fix));
    }
    if !real {
        return check(&id, Status::Ok, format!("{kind}, up (no bit rate)"), None);
    }
    match can_bitrate(iface) {
        Some(b) if b == u64::from(bitrate_bps) => {
            check(&id, Status::Ok, format!("{kind}, up, {b} bit/s"), None)
        }
        Some(b) => check(
            &id,
            Status::Fail,
            format!("{kind}, up, {b} bit/s but the config says {bitrate_bps}"),
            Some(&format!("ip link set {iface} down; {bring_up}")),
        ),
        None => check(
            &id,
            Status::Warn,
            format!("{kind}, up, bit rate unknown (no `ip -details`)"),
            Some(&bring_up),
        ),
    }
}

fn mode_of(path: &Path) -> Option<(u32, u32, u32)> {
    use std::os::unix::fs::MetadataExt;
    let m = std::fs::metadata(path).ok()?;
    Some((m.mode() & 0o7777, m.uid(), m.gid()))
}

fn shm() -> Vec<Check> {
    let mut out = Vec::new();
    match mode_of(Path::new("/dev/shm")) {
        Some((mode, _, _)) => {
            // SAFETY: statvfs fills a struct we own; the path is a valid C string.
            let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
            let free_mb = if unsafe { libc::statvfs(c"/dev/shm".as_ptr(), &mut st) } == 0 {
                st.f_bavail as u64 * st.f_frsize as u64 / (1 << 20)
            } else {
                0
            };
            let ok = mode & 0o1777 == 0o1777 && free_mb >= 256;
            out.push(check(
                "shm_dev",
                if ok { Status::Ok } else { Status::Warn },
                format!("/dev/shm mode {mode:o}, {free_mb} MiB free"),
                (!ok).then_some(
                    "/dev/shm must be a world-writable sticky tmpfs with room for iceoryx2's preallocated segments (256 MiB or more; Docker's default 64 MiB ends in SIGBUS)",
                ),
            ));
        }
        None => out.push(check(
            "shm_dev",
            Status::Fail,
            "/dev/shm missing",
            Some("mount a tmpfs on /dev/shm"),
        )),
    }
    let ice = Path::new("/tmp/iceoryx2");
    match mode_of(ice) {
        None => out.push(check(
            "shm_iceoryx2",
            Status::Info,
            "/tmp/iceoryx2 not created yet (the first Keel process creates it)",
            None,
        )),
        Some((mode, uid, gid)) => {
            let group = group_name(gid);
            let owner = user_name(uid);
            let shared = mode & 0o070 == 0o070;
            let keel_group = group.as_deref() == Some("keel");
            let found = format!(
                "/tmp/iceoryx2 mode {mode:o}, owner {}, group {}",
                owner.unwrap_or_else(|| uid.to_string()),
                group.clone().unwrap_or_else(|| gid.to_string())
            );
            if shared && keel_group {
                out.push(check("shm_iceoryx2", Status::Ok, found, None));
            } else {
                out.push(check(
                    "shm_iceoryx2",
                    Status::Warn,
                    found,
                    Some(
                        "processes of other users cannot open this instance: `systemd-tmpfiles --create` (the package's keel.conf makes it 0770 keel:keel), or stop every Keel process and remove /tmp/iceoryx2",
                    ),
                ));
            }
        }
    }
    out
}

fn user_name(uid: u32) -> Option<String> {
    // SAFETY: getpwuid returns a pointer into static storage or null; read at once.
    unsafe {
        let p = libc::getpwuid(uid);
        (!p.is_null()).then(|| {
            std::ffi::CStr::from_ptr((*p).pw_name)
                .to_string_lossy()
                .to_string()
        })
    }
}

fn group_name(gid: u32) -> Option<String> {
    // SAFETY: getgrgid returns a pointer into static storage or null; read at once.
    unsafe {
        let g = libc::getgrgid(gid);
        (!g.is_null()).then(|| {
            std::ffi::CStr::from_ptr((*g).gr_name)
                .to_string_lossy()
                .to_string()
        })
    }
}

fn service_user() -> Check {
    // SAFETY: getpwnam returns a pointer into static storage or null.
    let found = unsafe { !libc::getpwnam(c"keel".as_ptr()).is_null() };
    if found {
        check("service_user", Status::Ok, "user keel exists", None)
    } else {
        check(
            "service_user",
            Status::Warn,
            "no user keel",
            Some(
                "install the keel package (it creates the user), or `systemd-sysusers deploy/sysusers/keel.conf`",
            ),
        )
    }
}

fn time_sync() -> Check {
    // SAFETY: adjtimex with modes = 0 only reads the kernel's clock state.
    let mut t: libc::timex = unsafe { std::mem::zeroed() };
    let state = unsafe { libc::adjtimex(&mut t) };
    let unsynced = state == libc::TIME_ERROR || t.status & libc::STA_UNSYNC != 0;
    if state < 0 {
        check("time_sync", Status::Info, "adjtimex not permitted", None)
    } else if unsynced {
        check(
            "time_sync",
            Status::Warn,
            "system clock not synchronised (kernel STA_UNSYNC)",
            Some(
                "enable NTP or PTP (systemd-timesyncd, chrony, linuxptp): logs and recordings from several computers only line up on a synchronised clock",
            ),
        )
    } else {
        check(
            "time_sync",
            Status::Ok,
            format!("synchronised, estimated error {} µs", t.esterror),
            None,
        )
    }
}

/// Every check, for `robot`.
pub fn checks(robot: &keel_robot::RobotConfig) -> Vec<Check> {
    let hal = keel_hal::config::HalConfig::from_robot(robot).ok();
    let ctl = keel_controller::balance::BalanceParams::from_robot(robot).ok();
    let mut pins = Vec::new();
    if let Some(c) = hal.as_ref().and_then(|h| h.realtime.cpu) {
        pins.push(("hal".to_string(), c));
    }
    if let Some(c) = ctl.as_ref().and_then(|p| p.realtime.cpu) {
        pins.push(("controller".to_string(), c));
    }
    let fifo = hal.as_ref().map_or(80, |h| h.realtime.fifo_priority);
    let mut out = vec![kernel(), isolated_cpus(&pins), governor()];
    out.extend(limits(fifo));
    for b in &robot.buses {
        out.push(can_interface(&b.interface, b.bitrate_bps));
    }
    out.extend(shm());
    out.push(service_user());
    out.push(time_sync());
    out
}

/// The JSON report.
pub fn to_json(checks: &[Check]) -> Value {
    let count = |s: Status| checks.iter().filter(|c| c.status == s).count();
    json!({
        "checks": checks.iter().map(|c| json!({
            "id": c.id, "status": c.status.name(), "found": c.found, "fix": c.fix,
        })).collect::<Vec<_>>(),
        "summary": {
            "ok": count(Status::Ok), "warn": count(Status::Warn),
            "fail": count(Status::Fail), "info": count(Status::Info),
        },
    })
}

/// Runs `keel doctor`; exits 1 when a check failed.
pub fn run(args: &DoctorArgs) -> anyhow::Result<()> {
    let robot = keel_robot::RobotConfig::load(args.config.as_deref())?;
    let all = checks(&robot);
    if args.json {
        println!("{}", to_json(&all));
    } else {
        for c in &all {
            println!("[{:>4}] {:<18} {}", c.status.name(), c.id, c.found);
            if let Some(fix) = &c.fix {
                println!("       {:<18} fix: {fix}", "");
            }
        }
    }
    if all.iter().any(|c| c.status == Status::Fail) {
        std::process::exit(1);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_lists_are_read_with_ranges_and_flags() {
        assert_eq!(cpu_list("2-3"), [2, 3]);
        assert_eq!(cpu_list("managed_irq,domain,1,4-5"), [1, 4, 5]);
        assert!(cpu_list("").is_empty());
    }

    #[test]
    fn an_emulated_bus_is_not_judged_and_a_missing_interface_fails() {
        assert_eq!(can_interface("shm:vcan0", 1_000_000).status, Status::Info);
        let c = can_interface("keel-no-such-if9", 1_000_000);
        assert_eq!((c.status, c.found.as_str()), (Status::Fail, "not present"));
    }
}
