//! The measuring tools run for short durations and their JSON is checked for shape and sanity
//! (no timing thresholds: those live in scripts/bench-loop): `keel jitter` (alone, in
//! cyclictest's histogram format, and beside cyclictest or saying that it is missing),
//! `keel latency` (both transports and their references), and, against a running lockstep
//! `keel sim`, `keel stat` and `keel latency --attach`.

use serde_json::Value;

fn json_of(args: &[&str]) -> Value {
    let out = keel_tests::keel().args(args).output().expect("keel runs");
    assert!(
        out.status.success(),
        "keel {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "keel {args:?} printed no JSON ({e}): {}",
            String::from_utf8_lossy(&out.stdout)
        )
    })
}

fn f(v: &Value, k: &str) -> f64 {
    v[k].as_f64()
        .unwrap_or_else(|| panic!("`{k}` missing or not a number in {v}"))
}

/// min ≤ p50 ≤ p99 ≤ p99.9 ≤ max, all finite and not negative.
fn ordered(v: &Value, keys: &[&str]) {
    let xs: Vec<f64> = keys.iter().map(|k| f(v, k)).collect();
    assert!(xs.iter().all(|x| x.is_finite() && *x >= 0.0), "{v}");
    assert!(
        xs.windows(2).all(|w| w[0] <= w[1]),
        "{keys:?} out of order in {v}"
    );
}

#[test]
fn jitter_reports_ordered_percentiles_and_cyclictest_or_why_not() {
    let _lock = keel_tests::sim_lock();
    let r = json_of(&[
        "jitter",
        "-p",
        "75",
        "-m",
        "-i",
        "1000",
        "-D",
        "1s",
        "--beside-cyclictest",
        "--json",
    ]);
    let k = &r["keel"];
    let n = f(k, "samples");
    assert!(
        (900.0..=1000.0).contains(&n),
        "about one wake-up per ms: {k}"
    );
    ordered(k, &["min_us", "p50_us", "p99_us", "p999_us", "max_us"]);
    assert!(f(k, "avg_us") >= f(k, "min_us") && f(k, "avg_us") <= f(k, "max_us"));
    assert!(k["overruns"].is_u64(), "{k}");
    assert_eq!(r["interval_us"], 1000);
    let b = &r["beside_cyclictest"];
    if b["available"] == true {
        let seq = &b["sequential"];
        ordered(&seq["keel"], &["min_us", "p50_us", "p99_us", "max_us"]);
        assert!(f(&seq["cyclictest"], "samples") > 0.0, "{b}");
        assert!(f(seq, "p99_ratio") > 0.0, "{b}");
    } else {
        // Not installed here: it must say so, and how to get it.
        let note = b["note"].as_str().unwrap_or("");
        assert!(note.contains("rt-tests"), "{b}");
    }
}

#[test]
fn jitter_prints_a_histogram_in_cyclictest_format() {
    let _lock = keel_tests::sim_lock();
    let out = keel_tests::keel()
        .args(["jitter", "-i", "500", "-D", "300ms", "-h", "40", "-q"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines[0], "# Histogram");
    let mut total = 0u64;
    for (i, l) in lines[1..=40].iter().enumerate() {
        let (bin, n) = l.split_once(' ').expect(l);
        assert_eq!(bin, format!("{i:06}"), "{l}");
        assert_eq!(n.len(), 6, "{l}");
        total += n.parse::<u64>().unwrap();
    }
    let field = |key: &str| -> u64 {
        let l = lines.iter().find(|l| l.starts_with(key)).expect(key);
        l[key.len()..].trim().parse().unwrap()
    };
    let overflows = field("# Histogram Overflows:");
    assert_eq!(field("# Total:"), total);
    // Two wake-ups per ms for 300 ms, less the deadlines an overrun skipped.
    assert!((450..=600).contains(&(total + overflows)), "{text}");
    assert!(field("# Min Latencies:") <= field("# Avg Latencies:"));
    assert!(field("# Avg Latencies:") <= field("# Max Latencies:"));
    assert!(lines.iter().any(|l| l.starts_with("# Thread 0:")));
}

#[test]
fn latency_measures_both_transports_beside_their_references() {
    let _lock = keel_tests::sim_lock();
    let r = json_of(&["latency", "--count", "200", "--interval", "500", "--json"]);
    let t = r["transports"].as_array().unwrap();
    assert_eq!(t.len(), 2, "{r}");
    for c in t {
        let k = &c["keel"];
        assert_eq!(f(k, "samples") + f(k, "lost"), 200.0, "{c}");
        assert!(f(k, "samples") > 0.0, "{c}");
        ordered(k, &["p50_us", "p99_us", "max_us"]);
        let hist: u64 = k["histogram"]
            .as_array()
            .unwrap()
            .iter()
            .map(|b| b[2].as_u64().unwrap())
            .sum();
        assert_eq!(
            hist as f64,
            f(k, "samples"),
            "the histogram holds every sample: {c}"
        );
        match c["reference"].as_object() {
            Some(_) => {
                ordered(&c["reference"], &["p50_us", "p99_us", "max_us"]);
                assert!(f(c, "p99_ratio") > 0.0, "{c}");
            }
            None => assert!(
                c["reference_note"].as_str().unwrap().contains("vcan"),
                "{c}"
            ),
        }
    }
    // The first one always has its raw iceoryx2 reference.
    assert!(t[0]["reference"].is_object(), "{r}");
}

/// `keel stat` of `instance`: two JSON views, 0.3 s apart.
fn stat_twice(instance: &str) -> [&str; 8] {
    [
        "stat",
        "--instance",
        instance,
        "--count",
        "2",
        "--interval",
        "0.3",
        "--json",
    ]
}

#[test]
fn stat_and_latency_attach_to_a_running_simulation() {
    let _lock = keel_tests::lockstep_lock();
    let instance = keel_tests::unique_instance("stat");
    // Long enough to outlast the test however fast lockstep runs; killed at the end.
    let _sim = keel_tests::EndlessSim::start(&instance);
    let out = keel_tests::keel()
        .args(stat_twice(&instance))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    let views: Vec<Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(views.len(), 2, "{text}");
    let v = &views[1];
    assert_eq!(v["instance"], instance.as_str());
    assert!(f(&v["controller"], "rate_hz") > 0.0, "{v}");
    assert!(f(&v["hal"], "rate_hz") > 0.0, "{v}");
    ordered(&v["controller"]["wakeup"], &["p50_us", "p99_us", "max_us"]);
    assert_eq!(v["joints"].as_array().unwrap().len(), 12, "{v}");
    assert_eq!(v["buses"].as_array().unwrap().len(), 4, "{v}");
    for b in v["buses"].as_array().unwrap() {
        // 3 joints on each bus: a command and a reply each per cycle.
        assert!((f(b, "frames_per_cycle") - 6.0).abs() < 0.5, "{b}");
    }
    assert_eq!(v["balance"]["mode"], "balancing", "{v}");
    assert!(v["self_timing"].as_array().unwrap().len() >= 6, "{v}");

    let r = json_of(&[
        "latency",
        "--attach",
        "--instance",
        &instance,
        "-D",
        "500ms",
        "--json",
    ]);
    let e = &r["end_to_end"];
    assert!(f(e, "chains") > 0.0, "{e}");
    for k in [
        "reply_to_state",
        "state_to_command",
        "command_to_frames",
        "reply_to_frames",
    ] {
        ordered(&e[k], &["p50_us", "p99_us", "max_us"]);
    }
    // Each chain is the sum of its three parts, so its largest is at least each part's.
    for k in ["reply_to_state", "state_to_command", "command_to_frames"] {
        assert!(
            f(&e["reply_to_frames"], "max_us") >= f(&e[k], "max_us"),
            "{e}"
        );
    }
    let metrics: Vec<&str> = e["self_timing"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["metric"].as_str().unwrap())
        .collect();
    for m in ["wakeup", "compute", "reply_rtt", "turnaround", "cycle"] {
        assert!(metrics.contains(&m), "{m} missing: {e}");
    }
}

/// `keel` run as uid 65534 with `gid` as its only group, from a copy of the binary that user
/// can reach (the build tree may sit under a directory only root enters).
fn keel_as(exe: &std::path::Path, gid: u32, args: &[&str]) -> std::process::Output {
    use std::os::unix::process::CommandExt;
    std::process::Command::new(exe)
        .args(args)
        .uid(65534)
        .gid(gid)
        .env("HOME", "/tmp")
        .env("KEEL_NO_DAEMON_BUILD", "1")
        .output()
        .expect("keel runs")
}

#[test]
fn a_monitor_of_the_service_group_reads_the_telemetry_and_nobody_else_can() {
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } != 0 {
        eprintln!("skipped: needs root to run the monitor as another user");
        return;
    }
    let _lock = keel_tests::lockstep_lock();
    let instance = keel_tests::unique_instance("group");
    let _sim = keel_tests::EndlessSim::start(&instance);
    // The daemons run as root, so root's group (0) is the service group here.
    let dir = std::env::temp_dir().join(format!("keel-monitor-{instance}"));
    std::fs::create_dir_all(&dir).unwrap();
    let exe = dir.join("keel");
    std::fs::copy(keel_tests::bin("keel"), &exe).unwrap();
    use std::os::unix::fs::PermissionsExt;
    for p in [&dir, &exe] {
        std::fs::set_permissions(p, std::fs::Permissions::from_mode(0o755)).unwrap();
    }
    let stat = stat_twice(&instance);

    let out = keel_as(&exe, 0, &stat);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let text = String::from_utf8_lossy(&out.stdout);
    let v: Value = serde_json::from_str(text.lines().last().unwrap()).unwrap();
    assert!(f(&v["controller"], "rate_hz") > 0.0, "{v}");
    assert!(f(&v["hal"], "rate_hz") > 0.0, "{v}");
    assert_eq!(v["balance"]["mode"], "balancing", "{v}");
    assert_eq!(v["buses"].as_array().unwrap().len(), 4, "{v}");
    // The iceoryx2 boards are the service user's alone: left out, and said why.
    assert!(v["joints"].is_null(), "{v}");
    assert!(v["boards"].as_str().is_some_and(|s| !s.is_empty()), "{v}");

    // Outside the group: nothing to read, and told why.
    let out = keel_as(&exe, 65534, &stat);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "a stranger read the telemetry");
    assert!(stderr.contains("Permission denied"), "{stderr}");

    // Inside the group: no writing a ring, no commanding the robot.
    let ring = format!("/dev/shm/keel_{instance}_ring_telemetry");
    let size = std::fs::metadata(&ring).unwrap().len();
    let wrote = {
        use std::os::unix::process::CommandExt;
        std::process::Command::new("sh")
            .args(["-c", &format!(": >> {ring}")])
            .uid(65534)
            .gid(0)
            .status()
            .unwrap()
    };
    assert!(
        !wrote.success(),
        "a monitor of the group opened a ring for writing"
    );
    assert_eq!(std::fs::metadata(&ring).unwrap().len(), size);
    let out = keel_as(
        &exe,
        0,
        &[
            "teleop",
            "--instance",
            &instance,
            "--vx",
            "0.2",
            "--for",
            "0.5",
        ],
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && stderr.contains("iceoryx2"),
        "a monitor of the group sent velocity commands, or failed for another reason: {stderr}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
