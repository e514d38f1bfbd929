//! The docs/models.md checklist as scenarios via the real processes (plant, hal, controller over
//! the shared-memory CAN bus), in lockstep, checked from `keel sim --json`. Each scenario is a
//! file in `tests/scenarios/`; where one controller feature is what makes a scenario pass, the
//! same scenario runs with that feature switched off and must fail.

use keel_tests::{SimRun, sim_scenario};

/// The eight push directions of the impulse checks.
const DIRECTIONS: [&str; 8] = ["px", "pxpy", "py", "nxpy", "nx", "nxny", "ny", "pxny"];

/// The push moves the robot, it does not fall, and it comes back: within a tenth of the
/// excursion (at least 0.5 mm) of where it stood before the push, within `within_s`, with an
/// overshoot below 30 % of the excursion (well damped) and below the 5 cm of the checklist.
fn impulse_recovers(file: &str, within_s: f64, extra: &[&str]) -> SimRun {
    let r = sim_scenario(file, 5.0, extra);
    let rep = &r.report;
    survives_the_push(&r, file);
    assert!(r.bool("recovered"), "{file}: {rep}");
    let rec = r.f64("recovery_time_s");
    assert!(rec <= within_s, "{file}: recovered in {rec} s: {rep}");
    // The push took it out of the band, so the recovery time measures something.
    assert!(rec > 0.0, "{file}: never left the recovery band: {rep}");
    let (excursion, overshoot) = (r.f64("max_excursion_m"), r.f64("overshoot_m"));
    assert!(overshoot < 0.3 * excursion, "{file}: {rep}");
    r
}

/// No fall, no fault, the push moved the robot measurably, the overshoot stays below the
/// checklist's 5 cm, and the hal's watchdog never tripped.
fn survives_the_push(r: &SimRun, file: &str) {
    let rep = &r.report;
    assert!(!r.bool("fell"), "{file}: {rep}");
    assert!(!r.bool("controller_fault"), "{file}: {rep}");
    assert!(r.f64("max_excursion_m") > 0.001, "{file}: {rep}");
    assert!(r.f64("overshoot_m") < 0.05, "{file}: {rep}");
    assert_eq!(r.f64("watchdog_trips"), 0.0, "{file}: {rep}");
}

#[test]
fn stand_30_s_keeps_the_zmp_margin_above_2_cm() {
    for controller in ["lqr", "mpc"] {
        let r = sim_scenario("stand_30s.toml", 30.0, &["--controller", controller]);
        let rep = &r.report;
        assert!(!r.bool("fell"), "{controller}: {rep}");
        assert!(r.f64("zmp_margin_min_m") > 0.02, "{controller}: {rep}");
        assert_eq!(r.f64("steps_taken"), 0.0, "standing needs no step: {rep}");
        if controller == "mpc" {
            // The MPC thread ran at its 100 Hz (in simulated time) and its plans were used.
            let hz = r.f64("mpc_rate_hz");
            assert!((hz - 100.0).abs() < 2.0, "{rep}");
            assert_eq!(r.f64("mpc_failures"), 0.0, "{rep}");
            assert!(r.f64("mpc_fallback_ticks") < 20.0, "{rep}");
            let p50 = r.report["mpc_solve_us"]["p50"].as_f64().unwrap();
            assert!(p50 > 0.0, "solve times are measured: {rep}");
        }
    }
}

#[test]
fn impulse_50_n_for_100_ms_in_8_directions_recovers_within_2_s() {
    for d in DIRECTIONS {
        impulse_recovers(&format!("impulse_50n_100ms_{d}.toml"), 2.0, &[]);
    }
}

/// The same pushes with `--controller mpc` recover as with the LQR: within 2 s, well damped.
/// (Before its first interval was the MPC period and the plan's ZMP took the force estimated
/// now, the MPC swung through rest and took 1–4 s or longer; docs/mpc-solver.md.) The MPC
/// thread ran and its plans were tracked, so the recovery is the MPC's.
#[test]
fn impulse_50_n_for_100_ms_in_8_directions_recovers_within_2_s_with_the_mpc() {
    for d in DIRECTIONS {
        let file = format!("impulse_50n_100ms_{d}.toml");
        let r = impulse_recovers(&file, 2.0, &["--controller", "mpc"]);
        assert!(r.f64("mpc_solves") > 400.0, "{file}: {}", r.report);
        assert!(r.f64("mpc_fallback_ticks") < 20.0, "{file}: {}", r.report);
    }
}

#[test]
fn impulse_50_n_for_50_ms_in_8_directions_recovers_within_1_s() {
    for d in DIRECTIONS {
        impulse_recovers(&format!("impulse_50n_50ms_{d}.toml"), 1.0, &[]);
    }
}

#[test]
fn impulse_100_n_does_not_diverge() {
    for controller in ["lqr", "mpc"] {
        let r = sim_scenario("impulse_100n_px.toml", 5.0, &["--controller", controller]);
        let rep = &r.report;
        assert!(!r.bool("fell"), "{controller}: {rep}");
        assert!(r.bool("recovered"), "{controller}: {rep}");
        assert!(r.f64("steady_state_error_m") < 0.002, "{controller}: {rep}");
    }
}

#[test]
fn impulse_400_n_beyond_the_ankle_limit_is_survived_by_stepping_and_falls_without() {
    let r = sim_scenario("impulse_400n_px.toml", 5.0, &[]);
    let rep = &r.report;
    assert!(!r.bool("fell"), "{rep}");
    assert!(r.f64("steps_taken") >= 1.0, "{rep}");
    assert!(r.bool("recovered"), "{rep}");
    let off = sim_scenario(
        "impulse_400n_px.toml",
        5.0,
        &["--set", "controller.stepping.enabled=false"],
    );
    assert!(
        off.bool("fell"),
        "without stepping the ankles alone must not hold it: {}",
        off.report
    );
    assert_eq!(off.f64("steps_taken"), 0.0, "{}", off.report);
}

#[test]
fn sustained_20_n_leaves_under_1_cm_with_the_observer_and_over_1_cm_without() {
    // Run to the push's end, so that the steady-state window (last 0.5 s) lies under the force.
    let with = sim_scenario("sustained_20n_2s.toml", 3.0, &[]);
    let e = with.f64("steady_state_error_m");
    assert!(!with.bool("fell"), "{}", with.report);
    assert!(e < 0.01, "with the observer: {e} m: {}", with.report);
    // The estimate is the push.
    let f = with.report["observer_force_n"][0].as_f64().unwrap();
    assert!(
        (f - 20.0).abs() < 3.0,
        "observer force {f} N: {}",
        with.report
    );

    let without = sim_scenario(
        "sustained_20n_2s.toml",
        3.0,
        &["--set", "controller.observer.enabled=false"],
    );
    let e0 = without.f64("steady_state_error_m");
    assert!(e0 < 0.03, "checklist bound: {e0} m: {}", without.report);
    assert!(
        e0 > 0.01,
        "without the observer: {e0} m: {}",
        without.report
    );

    // The sliding-mode term (off by default) reduces the offset without the observer.
    let robust = sim_scenario(
        "sustained_20n_2s.toml",
        3.0,
        &[
            "--set",
            "controller.observer.enabled=false",
            "--set",
            "controller.robust.enabled=true",
        ],
    );
    let e1 = robust.f64("steady_state_error_m");
    assert!(!robust.bool("fell"), "{}", robust.report);
    assert!(
        e1 < e0 * 0.7,
        "sliding mode {e1} m vs {e0} m: {}",
        robust.report
    );
}

#[test]
fn step_force_of_30_n_from_half_a_second_does_not_topple_it() {
    let r = sim_scenario("step_30n.toml", 5.0, &[]);
    assert!(!r.bool("fell"), "{}", r.report);
    assert!(r.f64("steady_state_error_m") < 0.01, "{}", r.report);
}

#[test]
fn sine_and_gaussian_forces_do_not_diverge_over_60_s() {
    for file in ["sine_20n_2hz.toml", "gaussian_10n.toml"] {
        let r = sim_scenario(file, 60.0, &[]);
        let rep = &r.report;
        assert!(!r.bool("fell"), "{file}: {rep}");
        assert!((r.f64("sim_time_s") - 60.0).abs() < 0.01, "{file}: {rep}");
        // Bounded: the CoM never strays far, and the last half second is near rest.
        assert!(r.f64("com_error_max_m") < 0.05, "{file}: {rep}");
        assert!(r.f64("steady_state_error_m") < 0.02, "{file}: {rep}");
    }
}

#[test]
fn lifting_one_foot_for_half_a_second_does_not_fall_and_recovers_1_s_after_touchdown() {
    let r = sim_scenario("lift_left_foot.toml", 5.0, &[]);
    let rep = &r.report;
    assert!(!r.bool("fell"), "{rep}");
    assert_eq!(r.f64("lift_offs"), 1.0, "{rep}");
    assert_eq!(r.f64("touchdowns"), 1.0, "{rep}");
    let td = r.f64("last_touchdown_s");
    // Shift, then at least the 0.5 s hold in the air.
    assert!(td > 1.5, "{rep}");
    assert!(
        r.f64("com_error_after_touchdown_m") < 0.01,
        "not within 1 cm of rest 1 s after touchdown: {rep}"
    );
}
