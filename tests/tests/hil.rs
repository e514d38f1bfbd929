//! Hardware-in-the-loop over real SocketCAN: the full stack (plant, hal, controller) on
//! vcan0..3 inside a VM with Debian's kernel (`scripts/vcan-vm`; these machines' kernels have
//! no CAN). Checks the run's report like the shared-memory tests do, decodes `candump -L` of
//! every bus with `keel candump-check`, and floods one bus with `cangen` to show that junk is
//! counted and dropped without changing the controller's behaviour; then takes vcan1 down for
//! 0.2 s of simulated time (`keel sim --at`): its joints go stale and the hal damps every joint,
//! and all recovers when it comes back.
//! Also runs the hal's bus conformance suite for the SocketCAN back-end on real vcan0.

use keel_tests::{keel, sim_lock, unique_instance};
use std::path::Path;
use std::process::Command;

fn report(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(text.trim()).unwrap_or_else(|e| panic!("{}: {e}: {text}", path.display()))
}

#[test]
fn full_stack_over_real_socketcan_in_a_vm() {
    let _lock = sim_lock();
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let out = std::env::temp_dir().join(format!("keel-{}", unique_instance("hil")));
    std::fs::create_dir_all(&out).unwrap();
    let script = std::fs::read_to_string(root.join("tests/hil/in-vm.sh")).unwrap();
    let status = Command::new(root.join("scripts/vcan-vm"))
        .current_dir(root)
        .args([
            // Always Debian's qemu unpacked into the runner's cache, never the host's: the
            // suite exercises the path that a machine without qemu takes.
            "--qemu",
            "fetched",
            "--timeout",
            "900",
            "--out",
            out.to_str().unwrap(),
            "--",
            "sh",
            "-c",
            &script,
        ])
        .status()
        .expect("run scripts/vcan-vm");
    assert!(
        status.success(),
        "the run inside the VM failed: {status} (outputs in {})",
        out.display()
    );

    // Stand 5 s with a 50 N × 0.1 s push at 1 s, on real SocketCAN: the same criteria as on shm.
    let r = report(&out.join("report.json"));
    assert_eq!(r["bus"], "socketcan", "{r}");
    assert_eq!(r["fell"], false, "{r}");
    assert_eq!(r["recovered"], true, "{r}");
    assert!(r["recovery_time_s"].as_f64().unwrap() <= 2.0, "{r}");
    assert!(r["overshoot_m"].as_f64().unwrap() < 0.05, "{r}");
    assert!(
        r["max_excursion_m"].as_f64().unwrap() > 0.001,
        "the push did not arrive: {r}"
    );
    assert_eq!(r["watchdog_trips"], 0, "{r}");
    assert_eq!(r["stale_replies"], 0, "{r}");

    // The wire, decoded: one command per joint per tick on its bus and id, one reply each,
    // no accidental all-ones frames.
    let check = keel()
        .args(["candump-check", out.join("can.log").to_str().unwrap()])
        .output()
        .unwrap();
    let said = format!(
        "{}{}",
        String::from_utf8_lossy(&check.stdout),
        String::from_utf8_lossy(&check.stderr)
    );
    assert!(check.status.success(), "candump-check: {said}");
    let ticks: u64 = said
        .split(" complete ticks")
        .next()
        .and_then(|s| s.split(", ").last())
        .and_then(|n| n.parse().ok())
        .unwrap_or(0);
    assert!(
        ticks >= 5_000,
        "only {ticks} complete ticks on the wire: {said}"
    );

    // A flood of random frames on vcan1: counted and dropped, no fall, no watchdog trip.
    let f = report(&out.join("flood.json"));
    assert_eq!(f["bus"], "socketcan", "{f}");
    assert_eq!(f["fell"], false, "{f}");
    assert_eq!(f["watchdog_trips"], 0, "{f}");
    let junk = f["frames_unknown"].as_u64().unwrap() + f["frames_malformed"].as_u64().unwrap();
    assert!(junk > 100, "the flood was not seen by the hal: {f}");
    // (No margin criterion here: a random frame that happens to carry a motor's id is a real
    // command to that driver for up to one period, and can nudge the CoP, as on a real bus.)

    // vcan1 down for exactly 0.2 s of simulated time (200 cycles), then up again: its three
    // joints' frames are refused and their replies missing for exactly those cycles, the hal
    // damps every joint, the controller holds on the stale state, and all recovers.
    let d = report(&out.join("busdown.json"));
    assert_eq!(d["bus"], "socketcan", "{d}");
    assert_eq!(d["send_errors"], 3 * 200, "sends on the downed bus: {d}");
    assert_eq!(d["stale_replies"], 3 * 200, "vcan1's joints: {d}");
    assert_eq!(
        d["stale_ticks"], 200,
        "the controller held on stale joints: {d}"
    );
    assert_eq!(
        d["joint_loss_trips"], 1,
        "the hal damped on joint loss: {d}"
    );
    // Recovered: the run reached its end with every joint answering and the robot standing.
    assert_eq!(d["fell"], false, "{d}");
    assert!(
        (d["sim_time_s"].as_f64().unwrap() - 5.0).abs() < 0.01,
        "{d}"
    );
    // `keel latency` over real SocketCAN: the hal's bus back-end beside a raw socket on vcan0
    // (TCG timing means nothing; every round trip answered, and both measured).
    let l = report(&out.join("latency.json"));
    let can = &l["transports"][1];
    assert!(can["transport"].as_str().unwrap().contains("vcan0"), "{l}");
    for side in ["keel", "reference"] {
        assert_eq!(can[side]["samples"], 100, "{side}: {l}");
    }
    assert!(
        can["reference_name"]
            .as_str()
            .unwrap()
            .contains("SocketCAN"),
        "{l}"
    );
    // `keel sim --record` on SocketCAN: each bus recorded through a raw socket, both ways.
    let rec = report(&out.join("record.json"));
    let topics = &rec["recording"]["topics"];
    for bus in ["vcan0", "vcan1", "vcan2", "vcan3"] {
        let n = topics[format!("/keel/can/{bus}")]["messages"]
            .as_u64()
            .unwrap_or(0);
        assert!(
            n >= 2 * 3 * 1000,
            "{bus}: a command and a reply per joint per cycle: {rec}"
        );
    }
    assert!(
        topics["/keel/plant/truth"]["messages"].as_u64().unwrap() > 1000,
        "{rec}"
    );
    // The 10 m walk over real SocketCAN, by the criteria of the shared-memory walk
    // (tests/tests/walking.rs): no fall, no trip, the CoP inside the support, within 5 % of
    // the commanded 10.125 m, less than 0.2 m of drift, standing at the end.
    let w = report(&out.join("walk.json"));
    assert_eq!(w["bus"], "socketcan", "{w}");
    assert_eq!(w["fell"], false, "{w}");
    assert_eq!(w["controller_fault"], false, "{w}");
    assert_eq!(w["watchdog_trips"], 0, "{w}");
    assert!(w["zmp_margin_min_m"].as_f64().unwrap() > 0.0, "{w}");
    let x = w["final_com_m"][0].as_f64().unwrap();
    let y = w["final_com_m"][1].as_f64().unwrap();
    assert!((x - 10.125).abs() < 0.05 * 10.125, "walked {x} m: {w}");
    assert!(y.abs() < 0.2, "drift {y} m: {w}");
    assert_eq!(w["walking_at_end"], false, "{w}");
    // No wall-clock guard decided anything in any of the runs.
    for (name, run) in [("stand", &r), ("flood", &f), ("bus down", &d), ("walk", &w)] {
        assert_eq!(run["lockstep_stalls"], 0, "{name}: {run}");
        assert_eq!(run["lockstep_lost_frames"], 0, "{name}: {run}");
    }
}

/// The newest unit-test executable of the hal that contains the SocketCAN conformance test.
fn hal_unit_tests() -> Option<std::path::PathBuf> {
    let deps = keel_tests::bin_dir().join("deps");
    let mut found: Vec<(std::time::SystemTime, std::path::PathBuf)> = std::fs::read_dir(&deps)
        .ok()?
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            let name = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
            name.starts_with("keel_hal-") && p.extension().is_none()
        })
        .filter(|p| {
            Command::new(p)
                .args(["--list", "socketcan_bus_passes_the_conformance_suite"])
                .output()
                .map(|o| String::from_utf8_lossy(&o.stdout).contains("socketcan_bus_passes"))
                .unwrap_or(false)
        })
        .filter_map(|p| Some((std::fs::metadata(&p).ok()?.modified().ok()?, p)))
        .collect();
    found.sort();
    found.pop().map(|(_, p)| p)
}

#[test]
fn socketcan_back_end_passes_the_bus_conformance_suite_on_real_vcan() {
    let _lock = sim_lock();
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let tests = hal_unit_tests().expect("the hal's unit-test executable (scripts/test builds it)");
    let out = Command::new(root.join("scripts/vcan-vm"))
        .current_dir(root)
        .args(["--qemu", "fetched", "--timeout", "600", "--"])
        .arg(&tests)
        .args([
            "socketcan_bus_passes_the_conformance_suite",
            "--nocapture",
            "--test-threads",
            "1",
        ])
        .output()
        .expect("run scripts/vcan-vm");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}\n{}",
        stdout,
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        !stdout.contains("skipped SocketCAN"),
        "it skipped inside the VM: {stdout}"
    );
    assert!(stdout.contains("1 passed"), "{stdout}");
}
