//! `keel sim` as a user meets it: Ctrl-C stops every child cleanly and still prints the summary.

use keel_tests::{sim_lock, unique_instance};
use std::process::Stdio;
use std::time::{Duration, Instant};

fn children_of_instance(instance: &str) -> usize {
    let out = std::process::Command::new("pgrep")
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
    let mut child = keel_tests::sim_command(&instance, &["--duration", "60"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // All three daemons up, then two seconds of balancing in real time.
    let t0 = Instant::now();
    while children_of_instance(&instance) < 3 && t0.elapsed() < Duration::from_secs(60) {
        if child.try_wait().unwrap().is_some() {
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let running = children_of_instance(&instance);
    if running != 3 {
        let _ = child.kill();
        let out = child.wait_with_output().unwrap();
        panic!(
            "plant, hal and controller should be running after {:.1} s, found {running}:\nstdout: {}\nstderr: {}",
            t0.elapsed().as_secs_f64(),
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
    }
    std::thread::sleep(Duration::from_secs(2));
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let t1 = Instant::now();
    let out = child.wait_with_output().unwrap();
    let stopped_in = t1.elapsed();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    let seen = format!(
        "exit {} after {:.2} s\nstdout: {stdout}\nstderr: {stderr}",
        out.status,
        stopped_in.as_secs_f64()
    );
    assert!(stopped_in < Duration::from_secs(20), "{seen}");
    assert!(out.status.success(), "{seen}");
    assert!(stderr.contains("interrupted"), "{seen}");
    assert!(
        stdout.contains("keel sim:") && stdout.contains("stood: no fall"),
        "{seen}"
    );
    assert_eq!(
        children_of_instance(&instance),
        0,
        "children left running: {seen}"
    );
}
