//! Crash recovery on the real-time clock (shared-memory bus, the plant as the robot): one
//! daemon is killed with SIGKILL while the other lives, and a new one is started in its place,
//! as systemd's `Restart=` would. The new daemon must come up (before the fix, a blackboard
//! entry held by the dead process made it fail with `HandleAlreadyExists`), rejoin, and the
//! robot must be in a safe state throughout: a dead hal is reported by the controller
//! (`HalLost`), which stops commanding and starts afresh from the new hal's joints; a dead
//! controller leaves the joints damped, or held in their pose with `on_controller_loss = "hold"`,
//! until a new controller commands.
//!
//! A recorder thread samples the shared state every 0.5 ms: the joint states (hal flags, the
//! command each cycle carried), the commands, the controller's mode and the plant's truth.

use ipc_types::ring::{Pop, ShmRing};
use ipc_types::services as svc;
use ipc_types::{
    ControllerMode, JointCommandSample, JointStateSample, PlantTruth, RobotState, hal_flags,
};
use keel_tests::{bin, sim_lock, unique_instance};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// The three daemons of one instance, each log in its own file; all killed on drop.
struct Stack {
    instance: String,
    dir: PathBuf,
    config: PathBuf,
    procs: Vec<(String, Child)>,
    starts: u32,
}

impl Stack {
    fn new(tag: &str, hal_section: &str) -> Self {
        let instance = unique_instance(tag);
        let dir = std::env::temp_dir().join(format!("keel-{instance}"));
        std::fs::create_dir_all(&dir).unwrap();
        let config = dir.join("robot.toml");
        let text = keel_robot::REFERENCE_ROBOT_TOML
            .replace("interface = \"vcan", "interface = \"shm:vcan")
            .replace("[hal]\n", &format!("[hal]\n{hal_section}\n"));
        std::fs::write(&config, text).unwrap();
        Self {
            instance,
            dir,
            config,
            procs: Vec::new(),
            starts: 0,
        }
    }

    fn start(&mut self, name: &str) {
        self.starts += 1;
        let log = self.dir.join(format!("{name}.{}.log", self.starts));
        let child = Command::new(bin(name))
            .args(["--config", self.config.to_str().unwrap()])
            .args(["--instance", &self.instance])
            .env("RUST_LOG", "info")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(log).unwrap())
            .spawn()
            .unwrap();
        self.procs.push((name.to_string(), child));
    }

    /// SIGKILL of the running `name`, reaped.
    fn kill9(&mut self, name: &str) {
        let i = self.procs.iter().position(|(n, _)| n == name).unwrap();
        let (_, mut child) = self.procs.remove(i);
        // SAFETY: plain syscall on our own child.
        unsafe { libc::kill(child.id() as i32, libc::SIGKILL) };
        child.wait().unwrap();
    }

    /// Panics with the logs when a daemon has exited.
    fn assert_running(&mut self) {
        let exited = self
            .procs
            .iter_mut()
            .find_map(|(name, child)| child.try_wait().unwrap().map(|st| (name.clone(), st)));
        if let Some((name, status)) = exited {
            panic!("{name} exited ({status}):\n{}", self.logs());
        }
    }

    fn logs(&self) -> String {
        let mut out = String::new();
        let mut entries: Vec<_> = std::fs::read_dir(&self.dir)
            .unwrap()
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.extension().is_some_and(|x| x == "log"))
            .collect();
        entries.sort();
        for p in entries {
            let text = std::fs::read_to_string(&p).unwrap_or_default();
            out += &format!("--- {}\n{}\n", p.display(), text);
        }
        out
    }
}

impl Drop for Stack {
    fn drop(&mut self) {
        for (_, c) in self.procs.iter_mut().rev() {
            // SAFETY: plain syscall on our own child.
            unsafe { libc::kill(c.id() as i32, libc::SIGTERM) };
            let _ = c.wait();
        }
    }
}

/// One recorder sample.
#[derive(Debug, Clone, Copy)]
struct Mark {
    at_ns: u64,
    state: JointStateSample,
    command: JointCommandSample,
    mode: ControllerMode,
    fell: bool,
}

/// Samples the shared state until dropped.
struct Recorder {
    stop: Arc<AtomicBool>,
    marks: Arc<Mutex<Vec<Mark>>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Recorder {
    fn start(instance: &str) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let marks = Arc::new(Mutex::new(Vec::new()));
        let (s, m, instance) = (stop.clone(), marks.clone(), instance.to_string());
        let thread = std::thread::spawn(move || {
            let node = svc::node(&instance).unwrap();
            let states =
                svc::BoardReader::<JointStateSample>::open(&node, svc::JOINT_STATE).unwrap();
            let commands =
                svc::BoardReader::<JointCommandSample>::open(&node, svc::JOINT_COMMAND).unwrap();
            let robot = svc::BoardReader::<RobotState>::open(&node, svc::ROBOT_STATE).unwrap();
            let mut truth =
                ShmRing::<PlantTruth>::open(&instance, svc::TRUTH_RING, svc::STREAM_CAPACITY)
                    .unwrap()
                    .into_reader();
            let mut fell = false;
            while !s.load(Ordering::Relaxed) {
                loop {
                    match truth.pop() {
                        Pop::Sample(t) => fell |= t.fell != 0,
                        Pop::Lost(_) => {}
                        Pop::Empty => break,
                    }
                }
                let mark = Mark {
                    at_ns: ipc_types::monotonic_ns(),
                    state: states.read(),
                    command: commands.read(),
                    mode: ControllerMode::from_u32(robot.read().mode),
                    fell,
                };
                m.lock().unwrap().push(mark);
                std::thread::sleep(Duration::from_micros(500));
            }
        });
        Self {
            stop,
            marks,
            thread: Some(thread),
        }
    }

    fn marks(&self) -> Vec<Mark> {
        self.marks.lock().unwrap().clone()
    }

    /// Waits up to `timeout` for a mark that satisfies `pred`; returns it.
    fn wait_for(&self, timeout: Duration, pred: impl Fn(&Mark) -> bool) -> Option<Mark> {
        let t0 = Instant::now();
        let mut seen = 0;
        while t0.elapsed() < timeout {
            let marks = self.marks();
            if let Some(m) = marks[seen..].iter().find(|m| pred(m)) {
                return Some(*m);
            }
            seen = marks.len();
            std::thread::sleep(Duration::from_millis(5));
        }
        None
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Plant, hal and controller up and balancing for a moment.
fn balancing_stack(tag: &str, hal_section: &str) -> (Stack, Recorder) {
    let mut stack = Stack::new(tag, hal_section);
    stack.start("keel-plant");
    std::thread::sleep(Duration::from_millis(100));
    let rec = Recorder::start(&stack.instance);
    stack.start("keel-hal");
    stack.start("keel-controller");
    let balancing = rec.wait_for(Duration::from_secs(10), |m| {
        m.mode == ControllerMode::Balancing && m.state.header.seq > 500
    });
    stack.assert_running();
    assert!(balancing.is_some(), "never balanced:\n{}", stack.logs());
    (stack, rec)
}

#[test]
fn a_hal_killed_with_sigkill_is_replaced_and_the_controller_reports_it_and_resumes_afresh() {
    let _lock = sim_lock();
    let (mut stack, rec) = balancing_stack("halkill", "");
    let killed_at = ipc_types::monotonic_ns();
    stack.kill9("keel-hal");
    let lost = rec
        .wait_for(Duration::from_secs(2), |m| {
            m.mode == ControllerMode::HalLost
        })
        .unwrap_or_else(|| {
            panic!(
                "the controller never reported the hal lost:\n{}",
                stack.logs()
            )
        });
    let lost_ms = (lost.at_ns - killed_at) as f64 / 1e6;
    eprintln!("controller reported HalLost {lost_ms:.1} ms after the kill");
    assert!(lost_ms < 500.0, "HalLost only after {lost_ms:.1} ms");
    // Silence from the controller while no hal is there: nothing a new hal could take as fresh.
    std::thread::sleep(Duration::from_millis(300));
    let quiet_since = rec.marks().last().unwrap().command.header.seq;
    let restart_at = ipc_types::monotonic_ns();
    assert_eq!(
        rec.marks()
            .iter()
            .filter(|m| m.at_ns > lost.at_ns + 5_000_000)
            .map(|m| m.command.header.seq)
            .max(),
        Some(lost.command.header.seq.max(quiet_since)),
        "the controller kept commanding a lost hal"
    );
    stack.start("keel-hal");
    let first_new = rec
        .wait_for(Duration::from_secs(5), |m| {
            m.state.header.stamp_ns > restart_at && m.state.header.seq < 1000
        })
        .unwrap_or_else(|| panic!("the new hal published no state:\n{}", stack.logs()));
    eprintln!(
        "new hal's first state {:.1} ms after its start",
        (first_new.state.header.stamp_ns - restart_at) as f64 / 1e6
    );
    std::thread::sleep(Duration::from_millis(1500));
    stack.assert_running();
    let marks = rec.marks();
    let after: Vec<&Mark> = marks
        .iter()
        .filter(|m| m.state.header.stamp_ns > restart_at)
        .collect();
    let end = after.last().unwrap();
    assert!(
        end.state.header.seq > 1000,
        "the new hal cycles: {:?}",
        end.state.header
    );
    if end.fell {
        // A robot that fell while its drivers were limp: the controller must not command it
        // as if it stood; the hal damps.
        assert_eq!(end.mode, ControllerMode::Fault, "{}", stack.logs());
        assert_ne!(end.state.hal_flags & hal_flags::DAMPING, 0);
    } else {
        assert_eq!(end.mode, ControllerMode::Balancing, "{}", stack.logs());
        assert_eq!(end.state.hal_flags & hal_flags::DAMPING, 0);
    }
    // Every command the new hal carried was computed on the new hal's joints: stamped after its
    // first state, from a state sequence of its own. (The recorder may have missed the first
    // state or two: the first one seen, back by its sequence number at the 1 kHz period and
    // one period of slack, bounds when the new hal's first state came.)
    let first_state_ns = first_new
        .state
        .header
        .stamp_ns
        .saturating_sub(first_new.state.header.seq * 1_000_000)
        .max(restart_at);
    let mut carried = 0;
    for m in &after {
        let seq = m.state.command_seq;
        if seq == 0 {
            continue;
        }
        assert!(
            seq > quiet_since,
            "the new hal carried command {seq}, older than the gap"
        );
        if let Some(c) = marks.iter().find(|c| c.command.header.seq == seq) {
            carried += 1;
            assert!(
                c.command.header.stamp_ns >= first_state_ns,
                "command {seq} predates the new hal: stamped {:.3} ms after the restart, answering \
                 state {}; the first state of the new hal seen is {} at {:.3} ms",
                (c.command.header.stamp_ns as f64 - restart_at as f64) / 1e6,
                c.command.state_seq,
                first_new.state.header.seq,
                (first_new.state.header.stamp_ns as f64 - restart_at as f64) / 1e6,
            );
            assert!(
                c.command.state_seq < m.state.header.seq.max(1) + 1,
                "command {seq} answers state {} of the old hal",
                c.command.state_seq
            );
        }
    }
    eprintln!(
        "after the restart: fell {}, mode {:?}, {carried} carried commands checked",
        end.fell, end.mode
    );
    let logs = stack.logs();
    assert!(
        logs.contains("writer slot 1"),
        "the new hal took the next writer slot:\n{logs}"
    );
}

/// Kills the controller after a stable start, starts a new one, and returns the marks and the
/// kill and restart instants.
/// The marks from 10 ms after the kill to the restart (the recorder ran through them).
fn gap_marks(marks: &[Mark], killed_at: u64, restart_at: u64) -> Vec<&Mark> {
    let gap: Vec<&Mark> = marks
        .iter()
        .filter(|m| m.at_ns > killed_at + 10_000_000 && m.at_ns < restart_at)
        .collect();
    assert!(gap.len() > 100, "the recorder ran through the gap");
    gap
}

fn replace_controller(stack: &mut Stack, rec: &Recorder) -> (u64, u64) {
    let killed_at = ipc_types::monotonic_ns();
    stack.kill9("keel-controller");
    std::thread::sleep(Duration::from_millis(300));
    let restart_at = ipc_types::monotonic_ns();
    stack.start("keel-controller");
    let taken = rec.wait_for(Duration::from_secs(5), |m| {
        m.command.header.stamp_ns > restart_at
            && m.state.command_seq == m.command.header.seq
            && m.state.header.stamp_ns > m.command.header.stamp_ns
    });
    assert!(
        taken.is_some(),
        "the hal never carried a command of the new controller:\n{}",
        stack.logs()
    );
    std::thread::sleep(Duration::from_millis(1000));
    stack.assert_running();
    (killed_at, restart_at)
}

#[test]
fn a_controller_killed_with_sigkill_is_replaced_and_the_joints_are_damped_meanwhile() {
    let _lock = sim_lock();
    let (mut stack, rec) = balancing_stack("ctlkill", "");
    let (killed_at, restart_at) = replace_controller(&mut stack, &rec);
    let marks = rec.marks();
    let gap = gap_marks(&marks, killed_at, restart_at);
    assert!(
        gap.iter()
            .all(|m| m.state.hal_flags & hal_flags::DAMPING != 0),
        "every joint damped while no controller commands"
    );
    let end = marks.last().unwrap();
    eprintln!(
        "after the controller restart: fell {}, mode {:?}",
        end.fell, end.mode
    );
    if end.fell {
        assert_eq!(
            end.mode,
            ControllerMode::Fault,
            "a fallen robot is not commanded"
        );
    } else {
        assert_eq!(end.mode, ControllerMode::Balancing);
    }
    assert!(stack.logs().contains("writer slot 1"), "{}", stack.logs());
}

#[test]
fn with_hold_the_robot_stands_through_a_controller_restart() {
    let _lock = sim_lock();
    let (mut stack, rec) = balancing_stack("ctlhold", "on_controller_loss = \"hold\"");
    let (killed_at, restart_at) = replace_controller(&mut stack, &rec);
    let marks = rec.marks();
    let gap = gap_marks(&marks, killed_at, restart_at);
    // A joint lost for a few cycles (the plant late on a busy machine) damps every joint and
    // suspends the hold, by design (the hal's cycle tests): allowed, but not most of the gap.
    let lost = gap
        .iter()
        .filter(|m| m.state.hal_flags & hal_flags::JOINT_LOST != 0)
        .count();
    assert!(
        lost * 5 < gap.len(),
        "{lost} of {} marks lost a joint",
        gap.len()
    );
    let not_holding: Vec<_> = gap
        .iter()
        .filter(|m| m.state.hal_flags & (hal_flags::HOLDING | hal_flags::JOINT_LOST) == 0)
        .map(|m| ((m.at_ns - killed_at) / 1000, m.state.hal_flags))
        .take(5)
        .collect();
    assert!(
        not_holding.is_empty(),
        "the hal holds the pose while no controller commands; not holding at (µs after the kill, flags): {not_holding:?}"
    );
    let end = marks.last().unwrap();
    assert!(
        !marks.iter().any(|m| m.fell),
        "the robot fell during a held controller restart"
    );
    assert_eq!(end.mode, ControllerMode::Balancing, "balance resumed");
    assert_eq!(
        end.state.hal_flags & (hal_flags::HOLDING | hal_flags::DAMPING),
        0
    );
}

/// A plant that stops for 60 ms now and then (a loaded machine: the plant is not a real-time
/// process) is a robot whose drivers go limp after their timeout and then answer the commands
/// they missed all at once, each reply with zero torque. The hal must see joints that stopped
/// answering (damping, then commands again), never drivers that ignore their commands: before
/// the fix it took the backlog one reply per cycle, judged each stale zero-torque reply as an
/// ignored command, re-entered motor mode on healthy drivers within a second and then gave up
/// on one, dropping the robot.
#[test]
fn a_plant_that_stalls_now_and_then_is_not_taken_for_drivers_that_ignore_their_commands() {
    let _lock = sim_lock();
    let (mut stack, rec) = balancing_stack("stall", "");
    let plant = stack
        .procs
        .iter()
        .find(|(n, _)| n == "keel-plant")
        .map(|(_, c)| c.id() as i32)
        .unwrap();
    let start = rec.marks().last().unwrap().state.counters;
    for _ in 0..12 {
        std::thread::sleep(Duration::from_millis(300));
        // SAFETY: plain syscalls on our own child.
        unsafe { libc::kill(plant, libc::SIGSTOP) };
        std::thread::sleep(Duration::from_millis(60));
        unsafe { libc::kill(plant, libc::SIGCONT) };
    }
    std::thread::sleep(Duration::from_millis(300));
    stack.assert_running();
    let end = rec.marks().last().unwrap().state;
    let c = end.counters;
    eprintln!(
        "joint-loss trips {}, stale replies {}, re-entries {}, driver faults {}",
        c.joint_loss_trips - start.joint_loss_trips,
        c.stale_replies - start.stale_replies,
        c.motor_mode_reentries,
        c.driver_faults
    );
    // The stalls were seen for what they are: joints that stopped answering.
    assert!(
        c.joint_loss_trips - start.joint_loss_trips >= 6,
        "the stalls went unnoticed: {c:?}"
    );
    assert_eq!(c.motor_mode_reentries, 0, "{}", stack.logs());
    assert_eq!(c.driver_faults, 0, "{}", stack.logs());
    assert_eq!(end.hal_flags & hal_flags::DRIVER_FAULT, 0);
    // And the hal reads fresh replies again, not a backlog.
    let last_seq = end.header.seq;
    std::thread::sleep(Duration::from_millis(200));
    let later = rec.marks().last().unwrap().state;
    assert!(later.header.seq > last_seq + 100, "the hal stopped cycling");
    assert_eq!(
        later.hal_flags & hal_flags::JOINT_LOST,
        0,
        "{}",
        stack.logs()
    );
}

/// A controller started on a robot that fell meanwhile (damped while no controller ran, as the
/// systemd VM run saw) must not balance it as if it stood: it reports `Fault` (`NotStanding`),
/// commands nothing, and the hal keeps it damped. Before, it found the frozen pose plausible and
/// commanded it (−140 N·m at both knees to a robot lying down).
#[test]
fn a_controller_restarted_on_a_fallen_robot_does_not_balance_it() {
    let _lock = sim_lock();
    let (mut stack, rec) = balancing_stack("fallen", "");
    stack.kill9("keel-controller");
    // Damped, the robot falls (its legs hold no position, its ankles no torque).
    let fell = rec.wait_for(Duration::from_secs(10), |m| m.fell);
    assert!(
        fell.is_some(),
        "the damped robot did not fall: nothing to judge\n{}",
        stack.logs()
    );
    // The plant freezes its joints at the fall. Whether they show it depends on how it fell:
    // leaning over its ankles (what the controller checks), or off its feet with the legs still
    // in a standing pose, which joint encoders alone cannot tell.
    std::thread::sleep(Duration::from_millis(100));
    let last = rec.marks().last().unwrap().state;
    let q: Vec<f64> = last.joints[..last.joint_count as usize]
        .iter()
        .map(|j| j.position_rad)
        .collect();
    let robot = keel_robot::RobotConfig::reference();
    let params = keel_controller::balance::BalanceParams::from_robot(&robot).unwrap();
    let lean = keel_controller::balance::BalanceController::new(&robot, &params)
        .unwrap()
        .lean_deg(&q);
    eprintln!("the fallen robot leans {lean:.1}° to a fresh controller");
    if lean <= params.start_lean_deg {
        eprintln!(
            "NOT JUDGED: the robot fell with its legs in a standing pose ({lean:.1}° ≤ \
             start_lean_deg {}°)",
            params.start_lean_deg
        );
        return;
    }
    let restart_at = ipc_types::monotonic_ns();
    stack.start("keel-controller");
    std::thread::sleep(Duration::from_millis(2000));
    stack.assert_running();
    let marks: Vec<Mark> = rec
        .marks()
        .into_iter()
        .filter(|m| m.at_ns > restart_at + 1_000_000_000)
        .collect();
    assert!(marks.len() > 100, "{} marks", marks.len());
    // (The robot-state board still holds the dead controller's last sample: a controller in
    // Fault publishes none. Its log and the hal say what it does.)
    for m in &marks {
        assert_ne!(
            m.state.hal_flags & hal_flags::DAMPING,
            0,
            "the hal commanded"
        );
        assert_eq!(m.state.command_seq, 0, "a command reached the motors");
    }
    let logs = stack.logs();
    assert!(logs.contains("fault NotStanding"), "{logs}");
}
