//! `keel sim` as a user meets it: Ctrl-C stops every child cleanly and still prints the summary.

use keel_tests::{bin, sim_lock, unique_instance};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn children_of_instance(instance: &str) -> usize {
    let out = Command::new("pgrep")
        .args([
            "-f",
            "--",
            &format!("keel-(plant|hal|controller) .*--instance {instance}"),
        ])
        .output()
        .unwrap();
    String::from_utf8_lossy(&out.stdout).lines().count()
}

#[test]
fn ctrl_c_stops_all_children_and_prints_the_summary() {
    let _lock = sim_lock();
    let instance = unique_instance("ctrlc");
    let child = Command::new(bin("keel"))
        .args([
            "sim",
            "--duration",
            "60",
            "--bus",
            "shm",
            "--instance",
            &instance,
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_secs(2));
    let running = children_of_instance(&instance);
    if running != 3 {
        let mut child = child;
        let _ = child.kill();
        let out = child.wait_with_output().unwrap();
        panic!(
            "plant, hal and controller should be running, found {running}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let t0 = Instant::now();
    let out = child.wait_with_output().unwrap();
    assert!(t0.elapsed() < Duration::from_secs(20));
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "keel sim exited with {}: {stderr}",
        out.status
    );
    assert!(stderr.contains("interrupted"), "{stderr}");
    assert!(
        stdout.contains("keel sim:") && stdout.contains("stood: no fall"),
        "{stdout}"
    );
    assert_eq!(children_of_instance(&instance), 0, "children left running");
}
