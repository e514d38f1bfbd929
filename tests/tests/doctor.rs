//! `keel doctor --json` on this machine: the report's shape (every check with an id, a status,
//! what was found and a fix when not ok), one check per CAN interface of the config, figures that
//! agree with what the test reads itself, and an exit status that says whether a check failed.

use keel_tests::{keel, unique_instance};
use serde_json::Value;

fn doctor(config: Option<&std::path::Path>) -> (Value, i32) {
    let mut cmd = keel();
    cmd.args(["doctor", "--json"]);
    if let Some(c) = config {
        cmd.arg("--config").arg(c);
    }
    let out = cmd.output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    let v: Value = serde_json::from_str(text.trim())
        .unwrap_or_else(|e| panic!("{e}: {text}\n{}", String::from_utf8_lossy(&out.stderr)));
    (v, out.status.code().unwrap())
}

fn by_id<'a>(v: &'a Value, id: &str) -> &'a Value {
    v["checks"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["id"] == id)
        .unwrap_or_else(|| panic!("no check `{id}` in {v}"))
}

#[test]
fn doctor_json_has_one_entry_per_check_and_agrees_with_this_machine() {
    let (v, code) = doctor(None);
    let checks = v["checks"].as_array().unwrap();
    for c in checks {
        let status = c["status"].as_str().unwrap();
        assert!(["ok", "warn", "fail", "info"].contains(&status), "{c}");
        assert!(c["found"].as_str().is_some_and(|f| !f.is_empty()), "{c}");
        if status == "warn" || status == "fail" {
            assert!(
                c["fix"].as_str().is_some_and(|f| !f.is_empty()),
                "no fix: {c}"
            );
        }
    }
    for id in [
        "kernel_preemption",
        "isolated_cpus",
        "cpufreq_governor",
        "rlimit_rtprio",
        "rlimit_memlock",
        "can:vcan0",
        "can:vcan1",
        "can:vcan2",
        "can:vcan3",
        "shm_dev",
        "shm_iceoryx2",
        "service_user",
        "time_sync",
    ] {
        by_id(&v, id);
    }
    let uname = std::process::Command::new("uname")
        .arg("-v")
        .output()
        .unwrap();
    let version = String::from_utf8_lossy(&uname.stdout).trim().to_string();
    let kernel = by_id(&v, "kernel_preemption")["found"].as_str().unwrap();
    assert!(kernel.contains(&version), "{kernel} vs uname -v {version}");
    let mut mem = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit fills a struct we own; the child inherited the same limits.
    unsafe { libc::getrlimit(libc::RLIMIT_MEMLOCK, &mut mem) };
    let shown = if mem.rlim_cur == libc::RLIM_INFINITY {
        "unlimited".to_string()
    } else {
        mem.rlim_cur.to_string()
    };
    let found = by_id(&v, "rlimit_memlock")["found"].as_str().unwrap();
    assert!(found.starts_with(&shown), "{found} vs {shown}");
    for iface in ["vcan0", "vcan1", "vcan2", "vcan3"] {
        let present = std::path::Path::new("/sys/class/net").join(iface).exists();
        let c = by_id(&v, &format!("can:{iface}"));
        assert_eq!(c["found"] == "not present", !present, "{c}");
    }
    let s = &v["summary"];
    let total: u64 = ["ok", "warn", "fail", "info"]
        .iter()
        .map(|k| s[k].as_u64().unwrap())
        .sum();
    assert_eq!(total as usize, checks.len());
    assert_eq!(
        code == 1,
        s["fail"].as_u64().unwrap() > 0,
        "exit {code}, {s}"
    );
}

#[test]
fn doctor_does_not_judge_emulated_buses() {
    let dir = std::env::temp_dir().join(format!("keel-{}", unique_instance("doctor")));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("robot.toml");
    std::fs::write(
        &cfg,
        keel_robot::REFERENCE_ROBOT_TOML.replace("interface = \"vcan", "interface = \"shm:vcan"),
    )
    .unwrap();
    let (v, _) = doctor(Some(&cfg));
    for b in 0..4 {
        assert_eq!(by_id(&v, &format!("can:shm:vcan{b}"))["status"], "info");
    }
}
