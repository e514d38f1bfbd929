//! Walking on command through the real processes (plant, hal, controller over the shared-memory
//! CAN bus), in lockstep: each scenario in `tests/scenarios/walk_*.toml` scripts velocity
//! commands that `keel sim` publishes on the command service (re-sent every 0.25 s of simulated
//! time, as a teleop would), checked from `keel sim --json` against plant truth.

use keel_tests::{SimRun, keel, sim_lock, sim_scenario, unique_instance};
use std::time::{Duration, Instant};

fn final_com(r: &SimRun) -> [f64; 2] {
    let c = &r.report["final_com_m"];
    [c[0].as_f64().unwrap(), c[1].as_f64().unwrap()]
}

/// No fall, no fault, no watchdog trip, the CoP never left the true support polygon.
fn walked_safely(r: &SimRun, file: &str) {
    let rep = &r.report;
    assert!(!r.bool("fell"), "{file}: {rep}");
    assert!(!r.bool("controller_fault"), "{file}: {rep}");
    assert_eq!(r.f64("watchdog_trips"), 0.0, "{file}: {rep}");
    assert!(r.f64("zmp_margin_min_m") > 0.0, "{file}: {rep}");
}

/// Ends standing: no longer walking and the CoM (truth) slower than 5 cm/s.
fn stands_at_the_end(r: &SimRun, file: &str) {
    let rep = &r.report;
    assert!(!r.bool("walking_at_end"), "{file}: still walking: {rep}");
    assert!(r.f64("final_speed_m_s") < 0.05, "{file}: {rep}");
}

#[test]
fn walks_10_m_straight_at_the_walk_gaits_speed() {
    walks_10_m(&[]);
}

#[test]
fn walks_10_m_straight_with_the_preview_planner() {
    walks_10_m(&["--set", "controller.walking.planner=preview"]);
}

#[test]
fn walks_10_m_straight_with_the_walking_mpc() {
    let r = walks_10_m(&["--set", "controller.walking.planner=mpc"]);
    // The MPC thread planned the walk: 100 solves a second, at most 0.1 % of them failed
    // (measured at 8ce197f: 0 of 3 200; lockstep, so the same on any machine), and the tick
    // tracked the walking plans on all but a few of its 27 000 walking ticks (it falls back to
    // the capture-point law for the first 10 ms of a walk and after a failed solve; measured:
    // 3).
    let solves = r.f64("mpc_solves");
    assert!(solves > 3_000.0, "{}", r.report);
    assert!(r.f64("mpc_failures") <= 0.001 * solves, "{}", r.report);
    assert!(r.f64("mpc_fallback_ticks") < 30.0, "{}", r.report);
}

/// The 10 m walk with `extra` options, checked; returns the run.
fn walks_10_m(extra: &[&str]) -> SimRun {
    // 0.375 m/s from 1 s to 28 s: the acceleration limit delays the start and the stop alike,
    // so the commanded distance is 0.375 · 27 = 10.125 m.
    let file = "walk_10m.toml";
    let r = sim_scenario(file, 32.0, extra);
    walked_safely(&r, file);
    stands_at_the_end(&r, file);
    let [x, y] = final_com(&r);
    let commanded = 0.375 * 27.0;
    assert!(
        (x - commanded).abs() < 0.05 * commanded,
        "{x} m of {commanded}: {}",
        r.report
    );
    assert!(y.abs() < 0.2, "lateral drift {y} m: {}", r.report);
    // 1.25 steps per second for about 27 s.
    let steps = r.f64("steps_taken");
    assert!(
        (30.0..=40.0).contains(&steps),
        "{steps} steps: {}",
        r.report
    );
    assert_eq!(r.f64("commands_clamped"), 0.0, "{}", r.report);
    // Every step landed where the controller last planned it, relative to the standing foot
    // (plant truth against plan), within 3 cm.
    let e = r.f64("max_foot_placement_error_m");
    assert!(e < 0.03, "a step landed {e} m off its plan: {}", r.report);
    r
}

#[test]
fn starts_stops_speeds_up_slows_down_and_walks_backwards_and_sideways() {
    // (file, duration, expected final x, y, tolerance as a fraction of the distance)
    let cases: [(&str, f64, [f64; 2], f64); 4] = [
        // 0.3 m/s for 5 s, then standing still within 2 s of the zero command.
        ("walk_start_stop.toml", 8.0, [1.5, 0.0], 0.1),
        // 0.15 · 4 + 0.375 · 5 + 0.15 · 4 (acceleration lags cancel pairwise).
        ("walk_speed_change.toml", 17.0, [3.075, 0.0], 0.1),
        ("walk_backwards.toml", 9.0, [-0.9, 0.0], 0.1),
        ("walk_sideways.toml", 9.0, [0.0, 0.45], 0.15),
    ];
    for (file, duration, expected, tolerance) in cases {
        let r = sim_scenario(file, duration, &[]);
        walked_safely(&r, file);
        stands_at_the_end(&r, file);
        let c = final_com(&r);
        let d = expected[0].hypot(expected[1]);
        let e = (c[0] - expected[0]).hypot(c[1] - expected[1]);
        assert!(
            e < tolerance * d,
            "{file}: ended at {c:?}, expected {expected:?}: {}",
            r.report
        );
    }
}

#[test]
fn a_teleop_that_goes_quiet_stops_the_robot() {
    // 0.3 m/s for 3 s, then nothing: after the 0.5 s timeout the target is zero; the robot
    // decelerates, closes its feet and stands.
    let file = "walk_teleop_timeout.toml";
    let r = sim_scenario(file, 7.0, &[]);
    walked_safely(&r, file);
    stands_at_the_end(&r, file);
    let [x, _] = final_com(&r);
    // It went 0.3 m/s · (3 s + the 0.5 s timeout) ≈ 1.05 m, then stopped.
    assert!((x - 1.05).abs() < 0.15, "{x}: {}", r.report);
}

#[test]
fn pushes_while_walking_are_absorbed_by_the_next_steps() {
    for file in ["walk_push_side.toml", "walk_push_behind.toml"] {
        let r = sim_scenario(file, 15.0, &[]);
        walked_safely(&r, file);
        stands_at_the_end(&r, file);
        // Walking went on: 0.3 m/s for 11 s.
        let [x, y] = final_com(&r);
        assert!((x - 3.3).abs() < 0.3, "{file}: x {x}: {}", r.report);
        assert!(y.abs() < 0.2, "{file}: y {y}: {}", r.report);
    }
}

#[test]
fn gait_changes_while_walking_keep_the_speed_and_the_balance() {
    // (The joint-rate bound across these changes: walk_model.rs, on every command.)
    let file = "walk_gait_change.toml";
    let r = sim_scenario(file, 20.0, &[]);
    walked_safely(&r, file);
    stands_at_the_end(&r, file);
    let [x, _] = final_com(&r);
    assert!((x - 0.2 * 16.0).abs() < 0.05 * 3.2, "{x}: {}", r.report);
}

#[test]
fn keel_teleop_drives_a_running_simulation_and_keel_state_shows_it() {
    // As a user would: `keel sim` in one terminal, `keel teleop` in another (a lockstep sim
    // with the command timeout stretched to its speed: `spawn_teleop_sim`).
    let _lock = sim_lock();
    let instance = unique_instance("teleop");
    let sim = keel_tests::spawn_teleop_sim(&instance);
    // Wait for the controller's first state.
    let started = Instant::now();
    loop {
        let out = keel()
            .args(["state", "--json", "--count", "1", "--instance", &instance])
            .output()
            .unwrap();
        let line = String::from_utf8_lossy(&out.stdout);
        if line.contains("\"seq\"") {
            let v: serde_json::Value = serde_json::from_str(line.trim()).unwrap();
            assert_eq!(v["walking"], false, "{v}");
            break;
        }
        assert!(
            started.elapsed() < Duration::from_secs(20),
            "no robot state"
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    let teleop = keel()
        .args([
            "teleop",
            "--vx",
            "0.3",
            "--for",
            "3",
            "--instance",
            &instance,
        ])
        .output()
        .unwrap();
    let said = String::from_utf8_lossy(&teleop.stderr);
    assert!(teleop.status.success(), "{said}");
    assert!(said.contains("the controller takes the commands"), "{said}");
    let out = sim.wait_with_output().unwrap();
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!("{e}: {}", String::from_utf8_lossy(&out.stderr));
    });
    assert_eq!(report["fell"], false, "{report}");
    // 2 s of wall time is many seconds of simulated walking; then the stop.
    let x = report["final_com_m"][0].as_f64().unwrap();
    assert!(x > 1.0, "walked {x} m: {report}");
    assert!(report["steps_taken"].as_f64().unwrap() >= 4.0, "{report}");
    assert_eq!(
        report["walking_at_end"], false,
        "the stop was taken: {report}"
    );
}

/// A closed walk on a curve: back within 0.3 m of the start, facing `final_yaw` (±0.4 rad),
/// having walked `path_m` (±10 %) and been at least `farthest_m` from the start; the
/// controller's heading estimate agrees with the plant's heading within 0.05 rad.
fn closes_the_loop(file: &str, duration_s: f64, path_m: f64, farthest_m: f64, final_yaw: f64) {
    let r = sim_scenario(file, duration_s, &[]);
    walked_safely(&r, file);
    stands_at_the_end(&r, file);
    let [x, y] = final_com(&r);
    assert!(
        x.hypot(y) < 0.3,
        "{file}: ended {:.3} m from the start: {}",
        x.hypot(y),
        r.report
    );
    let d = r.f64("distance_m");
    assert!(
        (d - path_m).abs() < 0.1 * path_m,
        "{file}: walked {d} m: {}",
        r.report
    );
    let far = r.f64("farthest_from_start_m");
    assert!(
        far > farthest_m,
        "{file}: at most {far} m away: {}",
        r.report
    );
    let yaw = r.f64("final_yaw_rad");
    assert!(
        (yaw - final_yaw).abs() < 0.4,
        "{file}: heading {yaw}: {}",
        r.report
    );
    let est = r.f64("heading_estimate_rad");
    assert!(
        (est - yaw).abs() < 0.05,
        "{file}: heading estimate {est} against {yaw}: {}",
        r.report
    );
}

#[test]
fn walks_a_circle_of_1_m_radius_back_to_the_start() {
    // One turn: 2π m of path, 2 m across, a whole turn of heading.
    let turn = 2.0 * std::f64::consts::PI;
    closes_the_loop("walk_circle.toml", 26.0, turn, 1.8, turn);
}

#[test]
fn walks_a_figure_eight_back_to_the_start_facing_as_it_started() {
    let turn = 2.0 * std::f64::consts::PI;
    closes_the_loop("walk_figure_eight.toml", 47.0, 2.0 * turn, 1.8, 0.0);
}

#[test]
fn the_shipped_robot_config_with_its_strict_safety_walks_and_takes_a_push() {
    // config/robot-example.toml (the package's /etc/keel/robot.toml) refuses implausible
    // positions and caps the whole MIT law's torque. (Real time is not what this checks: not
    // required here, so that the test runs without root too.)
    let shipped =
        std::fs::read_to_string(keel_tests::workspace().join("config/robot-example.toml")).unwrap();
    assert!(shipped.contains("implausible_positions = \"refuse\""));
    assert!(shipped.contains("torque_cap = \"whole_law\""));
    let cfg = std::env::temp_dir().join(format!("keel-{}.toml", unique_instance("shipped")));
    std::fs::write(&cfg, shipped.replace("required = true", "required = false")).unwrap();
    let file = "walk_push_side.toml";
    let r = sim_scenario(file, 15.0, &["--config", cfg.to_str().unwrap()]);
    let _ = std::fs::remove_file(&cfg);
    walked_safely(&r, file);
    stands_at_the_end(&r, file);
    // Nothing the hal would refuse on an ordinary walk and push.
    assert_eq!(r.f64("implausible_replies"), 0.0, "{}", r.report);
    assert_eq!(r.f64("driver_faults"), 0.0, "{}", r.report);
    let [x, y] = final_com(&r);
    assert!((x - 3.3).abs() < 0.3, "x {x}: {}", r.report);
    assert!(y.abs() < 0.2, "y {y}: {}", r.report);
}
