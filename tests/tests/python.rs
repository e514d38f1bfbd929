//! A program outside Rust speaks Keel's services: `tools/examples/cmd_vel.py`, on the iceoryx2
//! Python package from PyPI (the version of Keel's Rust crate, in a venv this test creates
//! under target/py-iceoryx2), waits for the robot state of a running `keel sim`, walks it
//! forward for 3 s of wall time and stops it. The script's structures mirror the wire types
//! with their iceoryx2 type names, so a layout that does not match fails at open time.

use std::process::Command;

#[test]
fn the_python_example_walks_a_running_sim_and_reads_its_state() {
    let py = keel_tests::python_venv(
        "py-iceoryx2",
        "iceoryx2==0.10.0",
        "import iceoryx2; iceoryx2.NodeBuilder",
    );
    let _lock = keel_tests::sim_lock();
    let instance = keel_tests::unique_instance("py");
    let sim = keel_tests::spawn_teleop_sim(&instance);
    let out = Command::new(&py)
        .arg(keel_tests::workspace().join("tools/examples/cmd_vel.py"))
        .args(["--instance", &instance, "--vx", "0.3", "--seconds", "3"])
        .output()
        .expect("python runs");
    let said = String::from_utf8_lossy(&out.stderr).to_string();
    let sim = sim.wait_with_output().unwrap();
    let report: serde_json::Value = serde_json::from_slice(&sim.stdout)
        .unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&sim.stderr)));
    assert!(out.status.success(), "cmd_vel.py failed: {said}");
    let py_out: serde_json::Value = serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&out.stdout)));
    // The script's commands walked the robot, and it read the walk in the state.
    assert!(py_out["commands_sent"].as_u64().unwrap() >= 20, "{py_out}");
    assert_eq!(py_out["saw_walking"], true, "{py_out}");
    let first = &py_out["first_state"];
    let last = &py_out["last_state"];
    assert!(first["seq"].as_u64().unwrap() > 0, "{py_out}");
    assert_eq!(
        first["walking"], false,
        "standing before the first command: {py_out}"
    );
    let x_py = last["com_m"][0].as_f64().unwrap();
    assert!(x_py > 1.0, "the state says {x_py} m: {py_out}");
    assert!(last["steps_taken"].as_u64().unwrap() >= 4, "{py_out}");
    // The sim agrees: walked, did not fall, took the stop.
    assert_eq!(report["fell"], false, "{report}");
    let x = report["final_com_m"][0].as_f64().unwrap();
    assert!(x > 1.0, "walked {x} m: {report}");
    assert_eq!(
        report["walking_at_end"], false,
        "the stop was taken: {report}"
    );
    // The state the script read (the controller's estimate) agrees with the plant's truth at
    // the end within a few centimetres of sway.
    assert!((x - x_py).abs() < 0.5, "state {x_py} m, truth {x} m");
}
