//! What the robot computer gets: the systemd units in `deploy/systemd/` pass `systemd-analyze
//! verify` and carry the settings the daemons rely on; the shipped robot config requires the
//! real-time settings and a daemon that requires them refuses to start without them (here:
//! CAP_SYS_NICE and CAP_IPC_LOCK dropped from its bounding set, RLIMIT_RTPRIO 0, a small
//! RLIMIT_MEMLOCK), while one that does not require them runs and says what it got.

use keel_tests::{bin, unique_instance};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

/// Capability numbers (linux/capability.h).
const CAP_IPC_LOCK: u32 = 14;
const CAP_SYS_NICE: u32 = 23;

const UNITS: [&str; 3] = [
    "keel-hal.service",
    "keel-controller.service",
    "keel-plant.service",
];

#[test]
fn systemd_units_pass_systemd_analyze_verify() {
    let analyze = Path::new("/usr/bin/systemd-analyze");
    if !analyze.exists() {
        eprintln!("SKIPPED: /usr/bin/systemd-analyze is not installed on this machine");
        return;
    }
    // verify checks that ExecStart= names an executable: point the copies at the built ones.
    let dir = std::env::temp_dir().join(format!("keel-{}", unique_instance("units")));
    std::fs::create_dir_all(&dir).unwrap();
    let bins = bin("keel-hal");
    let bin_dir = bins.parent().unwrap().to_str().unwrap();
    let mut paths = Vec::new();
    for unit in UNITS {
        let text = std::fs::read_to_string(root().join("deploy/systemd").join(unit)).unwrap();
        let path = dir.join(unit);
        std::fs::write(&path, text.replace("/usr/bin", bin_dir)).unwrap();
        paths.push(path);
    }
    let out = Command::new(analyze)
        .args(["verify", "--man=no"])
        .args(&paths)
        .output()
        .unwrap();
    let said = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        out.status.success(),
        "systemd-analyze verify failed:\n{said}"
    );
    assert!(
        said.trim().is_empty(),
        "systemd-analyze verify warned:\n{said}"
    );
}

fn unit(name: &str) -> String {
    std::fs::read_to_string(root().join("deploy/systemd").join(name)).unwrap()
}

#[test]
fn daemon_units_are_notify_services_with_a_watchdog_and_only_two_capabilities() {
    for name in ["keel-hal.service", "keel-controller.service"] {
        let u = unit(name);
        for line in [
            "Type=notify",
            "WatchdogSec=1s",
            "Restart=on-failure",
            "StartLimitBurst=5",
            "User=keel",
            "Group=keel",
            "AmbientCapabilities=CAP_SYS_NICE CAP_IPC_LOCK",
            "CapabilityBoundingSet=CAP_SYS_NICE CAP_IPC_LOCK",
            "LimitMEMLOCK=infinity",
            "ProtectSystem=strict",
            "ReadWritePaths=/dev/shm /tmp/iceoryx2",
            "NoNewPrivileges=yes",
            "RemoveIPC=no",
        ] {
            assert!(u.lines().any(|l| l == line), "{name}: no `{line}`");
        }
        assert!(
            !u.lines().any(|l| l.starts_with("PrivateTmp=yes")),
            "{name}: a private /tmp hides /tmp/iceoryx2 from the other daemons"
        );
    }
    let c = unit("keel-controller.service");
    assert!(c.lines().any(|l| l == "After=keel-hal.service"));
    assert!(
        !c.lines()
            .any(|l| l.starts_with("Requires=") || l.starts_with("BindsTo=")),
        "the controller must outlive a hal restart"
    );
}

#[test]
fn the_shipped_robot_config_requires_real_time_and_strict_safety_and_the_embedded_one_does_not() {
    use keel_hal::config::{ImplausiblePositions, TorqueCap};
    let text = std::fs::read_to_string(root().join("config/robot-example.toml")).unwrap();
    let robot = keel_robot::RobotConfig::from_toml(&text, "robot-example.toml").unwrap();
    let hal = keel_hal::config::HalConfig::from_robot(&robot).unwrap();
    let ctl = keel_controller::balance::BalanceParams::from_robot(&robot).unwrap();
    assert!(hal.realtime.required && ctl.realtime.required);
    // A real robot's legs obey their motors: jumps are faults, the cap covers the whole law.
    assert_eq!(hal.implausible_positions, ImplausiblePositions::Refuse);
    assert_eq!(hal.torque_cap, TorqueCap::WholeLaw);
    let sim_hal =
        keel_hal::config::HalConfig::from_robot(&keel_robot::RobotConfig::reference()).unwrap();
    assert_eq!(sim_hal.implausible_positions, ImplausiblePositions::Report);
    assert_eq!(sim_hal.torque_cap, TorqueCap::FeedForward);
    assert!(robot.buses.iter().all(|b| b.interface.starts_with("can")));
    let sim = keel_robot::RobotConfig::reference();
    assert!(
        !keel_hal::config::HalConfig::from_robot(&sim)
            .unwrap()
            .realtime
            .required
    );
    assert!(
        !keel_controller::balance::BalanceParams::from_robot(&sim)
            .unwrap()
            .realtime
            .required
    );
}

/// Runs `keel-controller` with real-time settings `realtime` (TOML body of
/// `[controller.realtime]`) and, when `deny`, without the means to get them. Returns whether it
/// was still running after 1.5 s, and its log.
fn controller_with(realtime: &str, deny: bool) -> (bool, String) {
    let instance = unique_instance("rtreq");
    let dir = std::env::temp_dir().join(format!("keel-{instance}"));
    std::fs::create_dir_all(&dir).unwrap();
    let config = dir.join("robot.toml");
    std::fs::write(
        &config,
        keel_robot::REFERENCE_ROBOT_TOML.replace(
            "[controller]\nrate_hz = 1000.0\n",
            &format!("[controller]\nrate_hz = 1000.0\n\n[controller.realtime]\n{realtime}\n"),
        ),
    )
    .unwrap();
    let log = dir.join("controller.log");
    let mut cmd = Command::new(bin("keel-controller"));
    cmd.args([
        "--config",
        config.to_str().unwrap(),
        "--instance",
        &instance,
    ])
    .stdin(Stdio::null())
    .stdout(Stdio::null())
    .stderr(std::fs::File::create(&log).unwrap());
    if deny {
        // SAFETY: only async-signal-safe syscalls between fork and exec.
        unsafe {
            cmd.pre_exec(|| {
                for cap in [CAP_SYS_NICE, CAP_IPC_LOCK] {
                    // Fails without CAP_SETPCAP: then the process never had them anyway.
                    libc::prctl(libc::PR_CAPBSET_DROP, cap as libc::c_ulong, 0, 0, 0);
                }
                let none = libc::rlimit {
                    rlim_cur: 0,
                    rlim_max: 0,
                };
                let small = libc::rlimit {
                    rlim_cur: 64 * 1024,
                    rlim_max: 64 * 1024,
                };
                libc::setrlimit(libc::RLIMIT_RTPRIO, &none);
                libc::setrlimit(libc::RLIMIT_MEMLOCK, &small);
                Ok(())
            });
        }
    }
    let mut child = cmd.spawn().unwrap();
    let t0 = Instant::now();
    let mut running = true;
    while t0.elapsed() < Duration::from_millis(1500) {
        if child.try_wait().unwrap().is_some() {
            running = false;
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    if running {
        // SAFETY: plain syscall on our own child.
        unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    }
    let status = child.wait().unwrap();
    let text = std::fs::read_to_string(&log).unwrap();
    if !running {
        assert!(!status.success() || text.contains("termination"), "{text}");
    }
    (running, text)
}

#[test]
fn a_daemon_that_requires_real_time_refuses_to_start_without_it() {
    let settings = "fifo_priority = 75\nlock_memory = true";
    let (running, log) = controller_with(&format!("{settings}\nrequired = true"), true);
    assert!(!running, "it ran without SCHED_FIFO:\n{log}");
    assert!(
        log.contains("required") && log.contains("SCHED_FIFO priority 75"),
        "the error names what was refused:\n{log}"
    );
    assert!(!log.contains('\x1b'), "ANSI colour in a log file:\n{log}");
    let (running, log) = controller_with(settings, true);
    assert!(running, "without `required` it runs anyway:\n{log}");
    let line = log
        .lines()
        .find(|l| l.contains("keel-controller: real-time:"))
        .unwrap_or_else(|| panic!("no real-time line:\n{log}"));
    assert!(line.contains("SCHED_FIFO 75 refused"), "{line}");
    assert!(line.contains("memory NOT locked"), "{line}");
    eprintln!("{line}");
}
