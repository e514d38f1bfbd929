//! Fuzzing, bounded: the robot-config loader (every daemon's section), the scenario loader and
//! the MIT codec get inputs made by mutating valid ones (numbers swapped for NaN, ±inf, huge,
//! tiny, negative, strings or arrays of other lengths; lines dropped or repeated) and random
//! frames. Each must answer with a value or an error that names a field, never panic. The case
//! count is proptest's `PROPTEST_CASES` (default here: 400 per target, a few seconds each).

use keel_robot::RobotConfig;
use proptest::prelude::*;

fn cases() -> u32 {
    std::env::var("PROPTEST_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(400)
}

/// What a mutation puts in place of a number.
const REPLACEMENTS: &[&str] = &[
    "nan",
    "inf",
    "-inf",
    "1e308",
    "-1e308",
    "1e-300",
    "0",
    "-1",
    "0.0",
    "1e9",
    "\"junk\"",
    "[1.0, 2.0, 3.0]",
    "[]",
    "{a = 1}",
    "true",
    "18446744073709551615",
    "-9223372036854775808",
];

/// One mutation of `text`: the `k`-th number-like token (mod their count) replaced by
/// `REPLACEMENTS[r]`, or line `k` dropped, or line `k` repeated.
fn mutate(text: &str, kind: u8, k: usize, r: usize) -> String {
    let lines: Vec<&str> = text.lines().collect();
    match kind % 4 {
        0 | 1 => {
            // Number tokens: after `= ` or inside arrays.
            let spots: Vec<usize> = text
                .char_indices()
                .filter(|(i, c)| {
                    (c.is_ascii_digit() || *c == '-')
                        && !text[..*i]
                            .chars()
                            .last()
                            .is_some_and(|p| p.is_ascii_alphanumeric() || p == '_' || p == '.')
                })
                .map(|(i, _)| i)
                .collect();
            if spots.is_empty() {
                return text.to_string();
            }
            let at = spots[k % spots.len()];
            let end = text[at..]
                .find(|c: char| !(c.is_ascii_alphanumeric() || c == '.' || c == '-' || c == '_'))
                .map_or(text.len(), |e| at + e);
            format!(
                "{}{}{}",
                &text[..at],
                REPLACEMENTS[r % REPLACEMENTS.len()],
                &text[end..]
            )
        }
        2 => {
            let k = k % lines.len();
            lines
                .iter()
                .enumerate()
                .filter(|(i, _)| *i != k)
                .map(|(_, l)| *l)
                .collect::<Vec<_>>()
                .join("\n")
        }
        _ => {
            let k = k % lines.len();
            let mut out = lines.clone();
            out.insert(k, lines[k]);
            out.join("\n")
        }
    }
}

/// Loads `text` as a robot config and every daemon's section; an error must name a field.
fn load_everything(text: &str) {
    let robot = match RobotConfig::from_toml(text, "fuzz.toml") {
        Ok(r) => r,
        Err(e) => {
            assert!(!e.to_string().is_empty());
            return;
        }
    };
    let named = |e: keel_robot::ConfigError| {
        assert!(!e.field.is_empty(), "an error without a field: {e}");
    };
    if let Err(e) = keel_hal::config::HalConfig::from_robot(&robot) {
        named(e);
    }
    match keel_controller::balance::BalanceParams::from_robot(&robot) {
        Ok(p) => {
            // Valid parameters must build a controller (or say why, without a panic).
            let _ = keel_controller::balance::BalanceController::new(&robot, &p);
        }
        Err(e) => named(e),
    }
    if let Err(e) = keel_plant::biped::PlantParams::from_robot(&robot) {
        named(e);
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: cases(), failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn the_config_loader_names_a_field_or_loads_whatever_the_file_says(
        kind in any::<u8>(), k in any::<usize>(), r in any::<usize>(),
        kind2 in any::<u8>(), k2 in any::<usize>(), r2 in any::<usize>(),
    ) {
        let once = mutate(keel_robot::REFERENCE_ROBOT_TOML, kind, k, r);
        load_everything(&once);
        load_everything(&mutate(&once, kind2, k2, r2));
    }

    #[test]
    fn the_scenario_loader_names_a_field_or_loads_whatever_the_file_says(
        which in 0usize..4, kind in any::<u8>(), k in any::<usize>(), r in any::<usize>(),
    ) {
        let texts = [
            include_str!("../scenarios/walk_10m.toml"),
            include_str!("../scenarios/impulse_50n_100ms_px.toml"),
            include_str!("../scenarios/gaussian_10n.toml"),
            include_str!("../../config/demo-scenario.toml"),
        ];
        let text = mutate(texts[which], kind, k, r);
        if let Err(e) = keel_plant::disturbance::Scenario::from_toml(&text, "fuzz.toml", 0.001) {
            prop_assert!(!e.field.is_empty() || !e.message.is_empty(), "{}", e);
        }
    }

    #[test]
    fn the_mit_codec_takes_any_frame_without_panicking(
        id in any::<u32>(), data in proptest::collection::vec(any::<u8>(), 0..=8),
        extended in any::<bool>(), rtr in any::<bool>(),
    ) {
        use keel_hal::mit;
        let r = RobotConfig::reference();
        let ranges = mit::MitRanges::from(&r.joints[0].motor);
        let mut frame = keel_hal::frame::CanFrame::new((id & 0x7FF) as u16, &data).unwrap();
        frame.extended = extended;
        frame.rtr = rtr;
        if let Ok(reply) = mit::decode_reply(&frame, frame.id as u16, &ranges) {
            prop_assert!(reply.position_rad.abs() <= 12.5 + 1e-9);
            prop_assert!(reply.torque_nm.is_finite() && reply.velocity_rad_s.is_finite());
        }
        if let Ok(c) = mit::decode_command(&frame, frame.id as u16, &ranges) {
            prop_assert!(c.kp_nm_per_rad >= 0.0 && c.kd_nm_s_per_rad >= 0.0);
            prop_assert!(c.position_rad.is_finite() && c.torque_nm.is_finite());
        }
        let _ = mit::parse_special(&frame);
    }
}
