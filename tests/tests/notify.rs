//! The systemd notification protocol as the daemons speak it, against a fake service manager:
//! the test binds the unix datagram socket that `NOTIFY_SOCKET` names and reads what arrives.
//! `READY=1` must come only once the daemon is really ready (the hal: every motor answered; the
//! controller: its first joint state), `WATCHDOG=1` only while the loop makes progress (not
//! while the process is stopped, not while a lockstep loop waits), `STOPPING=1` on SIGTERM,
//! with `WATCHDOG_USEC=` moving the watchdog out of the teardown's way.

use ipc_types::services as svc;
use ipc_types::{JointStateSample, JointStatus};
use keel_tests::{bin, sim_lock, unique_instance};
use std::os::unix::net::UnixDatagram;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// Watchdog period handed to the daemons; they ping at a quarter of it.
const WATCHDOG_USEC: u64 = 200_000;

struct Manager {
    socket: UnixDatagram,
    path: PathBuf,
    dir: PathBuf,
    instance: String,
    config: PathBuf,
    children: Vec<Child>,
}

impl Manager {
    fn new(tag: &str) -> Self {
        let instance = unique_instance(tag);
        let dir = std::env::temp_dir().join(format!("keel-{instance}"));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("notify.sock");
        let _ = std::fs::remove_file(&path);
        let socket = UnixDatagram::bind(&path).unwrap();
        socket
            .set_read_timeout(Some(Duration::from_millis(20)))
            .unwrap();
        let config = dir.join("robot.toml");
        std::fs::write(
            &config,
            keel_robot::REFERENCE_ROBOT_TOML
                .replace("interface = \"vcan", "interface = \"shm:vcan"),
        )
        .unwrap();
        Self {
            socket,
            path,
            dir,
            instance,
            config,
            children: Vec::new(),
        }
    }

    /// Starts `name`; with `notify`, it gets this manager's socket and a watchdog period.
    fn start(&mut self, name: &str, extra: &[&str], notify: bool) -> usize {
        let mut cmd = Command::new(bin(name));
        cmd.args(["--config", self.config.to_str().unwrap()])
            .args(["--instance", &self.instance])
            .args(extra)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(self.dir.join(format!("{name}.log"))).unwrap());
        if notify {
            cmd.env("NOTIFY_SOCKET", &self.path)
                .env("WATCHDOG_USEC", WATCHDOG_USEC.to_string());
        }
        self.children.push(cmd.spawn().unwrap());
        self.children.len() - 1
    }

    fn signal(&self, child: usize, sig: libc::c_int) {
        // SAFETY: plain syscall on our own child.
        unsafe { libc::kill(self.children[child].id() as i32, sig) };
    }

    /// Every message that arrives within `span`, with its arrival time.
    fn collect(&self, span: Duration) -> Vec<(Instant, String)> {
        let t0 = Instant::now();
        let mut out = Vec::new();
        let mut buf = [0u8; 4096];
        while t0.elapsed() < span {
            if let Ok(n) = self.socket.recv(&mut buf) {
                out.push((
                    Instant::now(),
                    String::from_utf8_lossy(&buf[..n]).to_string(),
                ));
            }
        }
        out
    }

    /// Waits up to `timeout` for a message containing `what`; the messages before it too.
    fn wait_for(&self, what: &str, timeout: Duration) -> Option<Vec<(Instant, String)>> {
        let t0 = Instant::now();
        let mut seen = Vec::new();
        let mut buf = [0u8; 4096];
        while t0.elapsed() < timeout {
            if let Ok(n) = self.socket.recv(&mut buf) {
                let text = String::from_utf8_lossy(&buf[..n]).to_string();
                let hit = text.lines().any(|l| l == what);
                seen.push((Instant::now(), text));
                if hit {
                    return Some(seen);
                }
            }
        }
        None
    }

    fn log(&self, name: &str) -> String {
        std::fs::read_to_string(self.dir.join(format!("{name}.log"))).unwrap_or_default()
    }
}

impl Drop for Manager {
    fn drop(&mut self) {
        for c in self.children.iter_mut().rev() {
            // SAFETY: plain syscalls on our own child.
            unsafe {
                libc::kill(c.id() as i32, libc::SIGCONT);
                libc::kill(c.id() as i32, libc::SIGTERM);
            }
            let _ = c.wait();
        }
    }
}

fn count(msgs: &[(Instant, String)], line: &str) -> usize {
    msgs.iter()
        .filter(|(_, m)| m.lines().any(|l| l == line))
        .count()
}

#[test]
fn hal_is_ready_once_every_motor_answered_and_pings_only_while_its_loop_runs() {
    let _lock = sim_lock();
    let mut m = Manager::new("notifyhal");
    // No plant: no motor answers, so the hal gives up and must never have said READY.
    let lonely = m.start("keel-hal", &[], true);
    let status = m.children[lonely].wait().unwrap();
    assert!(!status.success(), "a hal without motors must fail");
    let before = m.collect(Duration::from_millis(50));
    assert_eq!(
        count(&before, "READY=1"),
        0,
        "READY without motors: {before:?}"
    );

    m.start("keel-plant", &[], false);
    std::thread::sleep(Duration::from_millis(100));
    let node = svc::node(&m.instance).unwrap();
    let states = svc::BoardReader::<JointStateSample>::open(&node, svc::JOINT_STATE).unwrap();
    let hal = m.start("keel-hal", &[], true);
    let upto_ready = m
        .wait_for("READY=1", Duration::from_secs(10))
        .unwrap_or_else(|| panic!("no READY=1:\n{}", m.log("keel-hal")));
    let at_ready = states.read();
    assert!(
        at_ready.header.seq >= 1,
        "READY before the first joint state"
    );
    assert!(
        at_ready.joints[..at_ready.joint_count as usize]
            .iter()
            .all(|j| j.status() == JointStatus::Fresh),
        "READY before every motor answered"
    );
    assert_eq!(
        count(&upto_ready, "WATCHDOG=1"),
        0,
        "a watchdog ping before READY"
    );
    let ready_msg = &upto_ready.last().unwrap().1;
    assert!(
        ready_msg.contains("STATUS=") && ready_msg.contains("cycles"),
        "READY carries the counters: {ready_msg}"
    );

    let running = m.collect(Duration::from_millis(1000));
    let pings = count(&running, "WATCHDOG=1");
    eprintln!("hal: {pings} watchdog pings in 1 s at WATCHDOG_USEC={WATCHDOG_USEC}");
    assert!(pings >= 10, "{pings} pings in 1 s: {running:?}");

    m.signal(hal, libc::SIGSTOP);
    std::thread::sleep(Duration::from_millis(50)); // a ping already in flight
    let _ = m.collect(Duration::from_millis(10));
    let stopped = m.collect(Duration::from_millis(600));
    assert_eq!(count(&stopped, "WATCHDOG=1"), 0, "pings from a stopped hal");
    m.signal(hal, libc::SIGCONT);
    let resumed = m.collect(Duration::from_millis(500));
    assert!(
        count(&resumed, "WATCHDOG=1") >= 3,
        "pings resume after SIGCONT"
    );

    m.signal(hal, libc::SIGTERM);
    let down = m
        .wait_for("STOPPING=1", Duration::from_secs(5))
        .unwrap_or_else(|| panic!("no STOPPING=1:\n{}", m.log("keel-hal")));
    // With it, the watchdog moves out of the way of the teardown (systemd keeps it armed
    // while a unit stops).
    let last = &down.last().unwrap().1;
    assert!(
        last.lines().any(|l| l == "WATCHDOG_USEC=60000000"),
        "STOPPING=1 without WATCHDOG_USEC: {last:?}"
    );
    assert!(m.children[hal].wait().unwrap().success());
}

#[test]
fn a_loop_that_makes_no_progress_gets_no_watchdog_pings() {
    let _lock = sim_lock();
    let mut m = Manager::new("notifystall");
    // Lockstep without a controller: the motors answer (READY), then the hal's loop waits for a
    // first command and runs no cycle, while its process and supervisor thread are alive.
    m.start("keel-plant", &["--lockstep"], false);
    std::thread::sleep(Duration::from_millis(100));
    m.start("keel-hal", &["--lockstep"], true);
    m.wait_for("READY=1", Duration::from_secs(10))
        .unwrap_or_else(|| panic!("no READY=1:\n{}", m.log("keel-hal")));
    let waiting = m.collect(Duration::from_millis(800));
    assert_eq!(
        count(&waiting, "WATCHDOG=1"),
        0,
        "pings from a loop that runs no cycle: {waiting:?}"
    );
    assert!(
        m.log("keel-hal")
            .contains("withholding the systemd watchdog ping"),
        "{}",
        m.log("keel-hal")
    );
    // The controller comes: cycles run, pings come.
    m.start("keel-controller", &["--lockstep"], false);
    let cycling = m.collect(Duration::from_millis(1500));
    assert!(
        count(&cycling, "WATCHDOG=1") >= 5,
        "no pings once the loop cycles: {cycling:?}\n{}",
        m.log("keel-hal")
    );
}

#[test]
fn controller_is_ready_only_after_its_first_joint_state() {
    let _lock = sim_lock();
    let mut m = Manager::new("notifyctl");
    m.start("keel-controller", &[], true);
    let alone = m.collect(Duration::from_millis(1000));
    assert_eq!(
        count(&alone, "READY=1"),
        0,
        "READY without a hal: {alone:?}"
    );
    assert_eq!(count(&alone, "WATCHDOG=1"), 0, "a ping before READY");
    let node = svc::node(&m.instance).unwrap();
    let states = svc::BoardReader::<JointStateSample>::open(&node, svc::JOINT_STATE).unwrap();
    m.start("keel-plant", &[], false);
    std::thread::sleep(Duration::from_millis(100));
    m.start("keel-hal", &[], false);
    m.wait_for("READY=1", Duration::from_secs(10))
        .unwrap_or_else(|| panic!("no READY=1:\n{}", m.log("keel-controller")));
    assert!(states.read().header.seq >= 1, "READY before a joint state");
    let running = m.collect(Duration::from_millis(500));
    assert!(count(&running, "WATCHDOG=1") >= 5, "{running:?}");
}

/// SIGTERM while the hal waits for its motors (no plant: none answers; 1000 attempts of 5 s
/// each) ends it at once: it leaves motor mode, says STOPPING=1, never READY=1, and exits 0.
/// Before, the signal was seen only between attempts, 5 s later.
#[test]
fn a_hal_told_to_stop_during_start_up_stops_at_once() {
    let _lock = sim_lock();
    let mut m = Manager::new("termstart");
    let text = std::fs::read_to_string(&m.config).unwrap().replace(
        "[hal]\n",
        "[hal]\nstartup_reply_timeout_ms = 5000.0\nstartup_attempts = 1000\n",
    );
    std::fs::write(&m.config, text).unwrap();
    let hal = m.start("keel-hal", &[], true);
    // Well inside the first attempt.
    std::thread::sleep(Duration::from_millis(1500));
    assert!(
        m.children[hal].try_wait().unwrap().is_none(),
        "the hal did not wait for its motors:\n{}",
        m.log("keel-hal")
    );
    let t0 = Instant::now();
    m.signal(hal, libc::SIGTERM);
    let status = loop {
        if let Some(s) = m.children[hal].try_wait().unwrap() {
            break s;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(4),
            "still waiting for motors 4 s after SIGTERM:\n{}",
            m.log("keel-hal")
        );
        std::thread::sleep(Duration::from_millis(10));
    };
    let took = t0.elapsed();
    eprintln!("hal exited {took:?} after SIGTERM during start-up: {status}");
    assert!(status.success(), "{status}:\n{}", m.log("keel-hal"));
    assert!(
        took < Duration::from_millis(1000),
        "exit took {took:?} after SIGTERM"
    );
    let msgs = m.collect(Duration::from_millis(50));
    assert_eq!(count(&msgs, "READY=1"), 0, "READY without motors: {msgs:?}");
    assert_eq!(count(&msgs, "STOPPING=1"), 1, "{msgs:?}");
    assert!(
        m.log("keel-hal")
            .contains("termination requested during start-up"),
        "{}",
        m.log("keel-hal")
    );
}
