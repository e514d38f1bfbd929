//! Standing balance through the real processes (plant, hal, controller over the shared-memory
//! CAN bus), in lockstep, checked from `keel sim --json`.

use keel_tests::{keel_sim, scenario};

#[test]
fn stands_30_s_in_lockstep_with_zmp_margin_and_faster_than_real_time() {
    let run = keel_sim(
        "stand30",
        &["--lockstep", "--duration", "30", "--bus", "shm"],
    );
    let r = &run.report;
    assert!(!run.bool("fell"), "{r}");
    assert!((run.f64("sim_time_s") - 30.0).abs() < 0.01, "{r}");
    assert!(
        run.f64("zmp_margin_min_m") >= 0.02,
        "ZMP margin {}: {r}",
        run.f64("zmp_margin_min_m")
    );
    assert!(run.f64("ticks") >= 29_000.0, "{r}");
    assert_eq!(run.f64("watchdog_trips"), 0.0, "{r}");
    assert_eq!(run.f64("stale_replies"), 0.0, "{r}");
    assert_eq!(r["bus"], "shm");
    // The criterion: 30 s of simulated time in less wall time than that. Lockstep runs
    // several times faster than real time here, so this is not a tight timing assertion.
    assert!(
        run.f64("wall_time_s") < 30.0,
        "lockstep took {} s of wall time for 30 s: {r}",
        run.f64("wall_time_s")
    );
}

fn push_recovers(file: &str) {
    let run = keel_sim(
        file,
        &[
            "--lockstep",
            "--duration",
            "5",
            "--bus",
            "shm",
            "--scenario",
            scenario(file).to_str().unwrap(),
        ],
    );
    let r = &run.report;
    assert!(!run.bool("fell"), "{file}: {r}");
    assert!(run.bool("recovered"), "{file}: {r}");
    let rec = run.f64("recovery_time_s");
    assert!(rec <= 2.0, "{file}: recovered in {rec} s: {r}");
    assert!(run.f64("overshoot_m") < 0.05, "{file}: {r}");
    // The push must have moved the robot measurably, or the test shows nothing.
    assert!(run.f64("max_excursion_m") > 0.002, "{file}: {r}");
}

#[test]
fn push_50_n_forward_recovers_within_2_s() {
    push_recovers("push_50n_px.toml");
}

#[test]
fn push_50_n_backward_recovers_within_2_s() {
    push_recovers("push_50n_nx.toml");
}

#[test]
fn push_50_n_left_recovers_within_2_s() {
    push_recovers("push_50n_py.toml");
}

#[test]
fn push_50_n_right_recovers_within_2_s() {
    push_recovers("push_50n_ny.toml");
}
