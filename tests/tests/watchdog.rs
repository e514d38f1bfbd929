//! Killing `keel-controller` mid-run on the real-time clock: the plant must receive damping
//! commands (kp = 0, kd > 0, τ = 0) for every joint within three hal ticks of the controller's
//! last command, and never go without frames long enough for a driver to go limp. Then SIGTERM
//! to the hal: it leaves motor mode on every joint and exits 0.

use ipc_types::JointCommandSample;
use ipc_types::services as svc;
use keel_tests::{bin, sim_lock, unique_instance};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

struct Kill(Vec<Child>);
impl Drop for Kill {
    fn drop(&mut self) {
        for c in self.0.iter_mut().rev() {
            unsafe { libc::kill(c.id() as i32, libc::SIGTERM) };
            let _ = c.wait();
        }
    }
}

/// One line of the plant's frame log (its columns by name).
#[derive(Debug, Clone, serde::Deserialize)]
struct FrameRow {
    mono_ns: u64,
    joint: usize,
    kp: f64,
    kd: f64,
    torque_nm: f64,
    kind: String,
}

fn is_damping(f: &FrameRow) -> bool {
    // τ = 0 encodes to the middle of the 12-bit range, one quantisation step from exact zero.
    f.kp == 0.0 && f.kd > 1.0 && f.torque_nm.abs() < 0.1
}

#[test]
fn killing_the_controller_damps_every_joint_within_three_ticks() {
    let _lock = sim_lock();
    let instance = unique_instance("kill");
    let dir = std::env::temp_dir().join(format!("keel-{instance}"));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("robot.toml");
    std::fs::write(
        &cfg,
        keel_robot::REFERENCE_ROBOT_TOML.replace("interface = \"vcan", "interface = \"shm:vcan"),
    )
    .unwrap();
    let log = dir.join("frames.csv");
    let common = ["--config", cfg.to_str().unwrap(), "--instance", &instance];

    let node = svc::node(&instance).unwrap();
    let commands = svc::BoardReader::<JointCommandSample>::open(&node, svc::JOINT_COMMAND).unwrap();

    let spawn = |name: &str, extra: &[&str]| -> Child {
        Command::new(bin(name))
            .args(common)
            .args(extra)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(dir.join(format!("{name}.log"))).unwrap())
            .spawn()
            .unwrap()
    };
    let mut procs = Kill(vec![spawn(
        "keel-plant",
        &["--frame-log", log.to_str().unwrap()],
    )]);
    std::thread::sleep(Duration::from_millis(100));
    procs.0.push(spawn("keel-hal", &[]));
    procs.0.push(spawn("keel-controller", &[]));

    // Let it balance for a while.
    std::thread::sleep(Duration::from_millis(1500));
    let seen = commands.read().header.seq;
    assert!(
        seen > 100,
        "the controller published only {seen} commands in 1.5 s"
    );
    let controller = procs.0.pop().unwrap();
    unsafe { libc::kill(controller.id() as i32, libc::SIGKILL) };
    let mut controller = controller;
    controller.wait().unwrap();
    // The newest command the controller ever published (the blackboard keeps it).
    let last_stamp = commands.read().header.stamp_ns;
    std::thread::sleep(Duration::from_millis(300));
    // SIGTERM to the hal: it damps, leaves motor mode and exits 0 while the plant still answers.
    let mut hal = procs.0.pop().unwrap();
    unsafe { libc::kill(hal.id() as i32, libc::SIGTERM) };
    let status = hal.wait().unwrap();
    assert!(status.success(), "keel-hal exited with {status} on SIGTERM");
    drop(procs); // SIGTERM the plant; it flushes its log.

    let rows: Vec<FrameRow> = csv::Reader::from_path(&log)
        .unwrap()
        .deserialize()
        .collect::<Result<_, _>>()
        .unwrap_or_else(|e| panic!("{}: {e}", log.display()));
    let frames: Vec<&FrameRow> = rows.iter().filter(|r| r.kind == "command").collect();
    let joints = 12;
    for j in 0..joints {
        let after: Vec<&FrameRow> = frames
            .iter()
            .copied()
            .filter(|f| f.joint == j && f.mono_ns > last_stamp)
            .collect();
        let first_damping = after.iter().position(|f| is_damping(f));
        let Some(k) = first_damping else {
            panic!(
                "joint {j}: no damping frame after the controller's last command ({} frames after it)",
                after.len()
            );
        };
        // Frames before it: the cycle carrying the last command, then the held cycles; so
        // damping comes on hal tick k after the one that carried the last command.
        assert!(
            k <= 3,
            "joint {j}: damping came {k} hal ticks after the last command's"
        );
        let dt_ms = (after[k].mono_ns - last_stamp) as f64 / 1e6;
        eprintln!("joint {j}: damping {k} hal ticks ({dt_ms:.2} ms) after the last command");
        // And from then on the joint stays damped while the controller is gone.
        assert!(
            after[k..].iter().all(|f| is_damping(f)),
            "joint {j}: left damping without a controller"
        );
    }
    // The hal's SIGTERM shutdown left motor mode on every joint, last.
    for j in 0..joints {
        let last = rows.iter().rfind(|r| r.joint == j);
        assert!(
            last.is_some_and(|r| r.kind == "exit_motor_mode"),
            "joint {j}: last frame {last:?}"
        );
    }
    // No driver may go 25 ms without a frame (it would go limp, not damped).
    for j in 0..joints {
        let times: Vec<u64> = frames
            .iter()
            .filter(|f| f.joint == j)
            .map(|f| f.mono_ns)
            .collect();
        let worst = times.windows(2).map(|w| w[1] - w[0]).max().unwrap_or(0);
        assert!(
            worst < 25_000_000,
            "joint {j}: {:.1} ms without a frame",
            worst as f64 / 1e6
        );
    }
}
