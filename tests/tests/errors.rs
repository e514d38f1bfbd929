//! Bad input gets a clear error: a malformed config names its field, a silent motor stops the
//! hal naming joint, bus and CAN id.

use keel_tests::{bin, unique_instance};
use std::process::Command;

#[test]
fn malformed_config_error_names_the_field() {
    let text = keel_robot::REFERENCE_ROBOT_TOML.replacen("can_id = 2", "can_id = \"two\"", 1);
    let p = std::env::temp_dir().join(format!("keel-bad-{}.toml", unique_instance("badcfg")));
    std::fs::write(&p, text).unwrap();
    for b in ["keel-hal", "keel-controller", "keel-plant"] {
        let out = Command::new(bin(b))
            .args(["--config", p.to_str().unwrap()])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{b} accepted a bad config");
        assert!(
            err.contains("joint[1].can_id") && err.contains(p.to_str().unwrap()),
            "{b}: {err}"
        );
    }
}

#[test]
fn an_unknown_walking_planner_or_a_bad_preview_setting_is_named() {
    for (set, field) in [
        (
            "controller.walking.planner=zmp",
            "controller.walking.planner",
        ),
        (
            "controller.walking.preview.preview_s=0",
            "controller.walking.preview.preview_s",
        ),
        (
            "controller.walking.mpc.weight_jerk=0",
            "controller.walking.mpc.weight_jerk",
        ),
    ] {
        let out = keel_tests::keel()
            .args(["sim", "--lockstep", "--duration", "1", "--set", set])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{set} was accepted");
        assert!(err.contains(field), "{set}: {err}");
    }
}

#[test]
fn hal_without_motors_stops_naming_the_silent_joint() {
    let text =
        keel_robot::REFERENCE_ROBOT_TOML.replace("interface = \"vcan", "interface = \"shm:vcan");
    let instance = unique_instance("silent");
    let p = std::env::temp_dir().join(format!("keel-{instance}.toml"));
    std::fs::write(&p, text).unwrap();
    let out = Command::new(bin("keel-hal"))
        .args(["--config", p.to_str().unwrap(), "--instance", &instance])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("left_hip_yaw") && err.contains("left_hip") && err.contains("CAN id 1"),
        "{err}"
    );
}
