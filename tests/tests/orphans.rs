//! `keel sim` never leaves its daemons behind, however it ends: killed with SIGKILL (no chance
//! to clean up), its children get SIGTERM from the kernel (`PR_SET_PDEATHSIG`), damp, leave
//! motor mode and exit, in real time and in lockstep.

use keel_tests::{sim_lock, unique_instance};
use std::time::{Duration, Instant};

/// The pids whose parent is `parent` (from /proc).
fn children_of(parent: u32) -> Vec<(u32, String)> {
    let mut out = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
            continue;
        };
        // pid (comm) state ppid ...
        let Some(close) = stat.rfind(')') else {
            continue;
        };
        let comm = stat[stat.find('(').unwrap() + 1..close].to_string();
        let fields: Vec<&str> = stat[close + 2..].split(' ').collect();
        if fields.get(1).and_then(|p| p.parse::<u32>().ok()) == Some(parent) {
            out.push((pid, comm));
        }
    }
    out
}

/// Whether `pid` still runs (a zombie waiting for its new parent to reap it does not).
fn alive(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Ok(stat) => {
            let state = stat[stat.rfind(')').unwrap() + 2..].chars().next();
            state != Some('Z') && state != Some('X')
        }
        Err(_) => false,
    }
}

fn sigkill_of_keel_sim_leaves_no_daemon(extra: &[&str]) {
    let _lock = sim_lock();
    let instance = unique_instance("orphan");
    let mut sim = keel_tests::sim_command(&instance, &["--duration", "60"])
        .args(extra)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    let daemons = loop {
        let kids: Vec<(u32, String)> = children_of(sim.id())
            .into_iter()
            .filter(|(_, c)| c.starts_with("keel-"))
            .collect();
        if kids.len() == 3 {
            break kids;
        }
        assert!(t0.elapsed() < Duration::from_secs(20), "daemons: {kids:?}");
        std::thread::sleep(Duration::from_millis(50));
    };
    std::thread::sleep(Duration::from_millis(1000));
    assert!(daemons.iter().all(|(p, _)| alive(*p)), "{daemons:?}");
    sim.kill().unwrap(); // SIGKILL
    sim.wait().unwrap();
    let t1 = Instant::now();
    while daemons.iter().any(|(p, _)| alive(*p)) && t1.elapsed() < Duration::from_secs(5) {
        std::thread::sleep(Duration::from_millis(20));
    }
    let left: Vec<_> = daemons.iter().filter(|(p, _)| alive(*p)).collect();
    eprintln!(
        "{extra:?}: daemons gone {:.0} ms after SIGKILL of keel sim",
        t1.elapsed().as_secs_f64() * 1e3
    );
    for (p, _) in &left {
        // SAFETY: plain syscall; clean up what the test found running.
        unsafe { libc::kill(*p as i32, libc::SIGKILL) };
    }
    assert!(
        left.is_empty(),
        "still running after keel sim died: {left:?}"
    );
}

#[test]
fn sigkill_of_a_realtime_keel_sim_leaves_no_daemon() {
    sigkill_of_keel_sim_leaves_no_daemon(&[]);
}

#[test]
fn sigkill_of_a_lockstep_keel_sim_leaves_no_daemon() {
    sigkill_of_keel_sim_leaves_no_daemon(&["--lockstep"]);
}
