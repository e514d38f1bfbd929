//! Disturbance scenarios: horizontal pushes on the CoM read from a TOML file, evaluated as a force
//! at any sim time, so runs of the checklist tests (docs/models.md: push 50 N for 0.1 s, 20 N for
//! 2 s) repeat exactly.
//!
//! ```toml
//! [[push]]
//! kind = "impulse"        # impulse | step | sine | gaussian
//! start_s = 2.0
//! duration_s = 0.1        # required for impulse; step, sine, gaussian: until the end when absent
//! force_n = [50.0, 0.0]   # world x, y, N; sine: amplitude; gaussian: sigma per axis
//! frequency_hz = 2.0      # sine only
//! seed = 7                # gaussian only
//! ```
//!
//! A push acts on `[start_s, start_s + duration_s)`. Gaussian noise is drawn once per sampling
//! period (the control period, a parameter) on the grid `k·period` and held in between; each
//! sample is a pure function of the seed and `k`, so the force does not depend on how often or in
//! which order it is queried.

use keel_robot::ConfigError;
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, StandardNormal};
use serde::Deserialize;
use std::path::Path;

/// The shape of a push.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PushKind {
    /// Constant force for a short, required duration.
    Impulse,
    /// Constant force from the start, until the end of the run when no duration is given.
    Step,
    /// `force·sin(2π f (t − start))`.
    Sine,
    /// Zero-mean Gaussian noise, standard deviation `force` per axis, held per sampling period.
    Gaussian,
}

impl PushKind {
    fn name(self) -> &'static str {
        match self {
            PushKind::Impulse => "impulse",
            PushKind::Step => "step",
            PushKind::Sine => "sine",
            PushKind::Gaussian => "gaussian",
        }
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct PushSpec {
    kind: PushKind,
    start_s: f64,
    duration_s: Option<f64>,
    #[serde(deserialize_with = "keel_robot::exact_array")]
    force_n: [f64; 2],
    frequency_hz: Option<f64>,
    seed: Option<u64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ScenarioSpec {
    #[serde(default)]
    push: Vec<PushSpec>,
    /// Overrides for the robot's `[controller]` section (e.g. a scripted foot lift); the plant
    /// ignores them, `keel sim` merges them into the config it hands the controller.
    #[serde(default)]
    controller: Option<toml::Table>,
    /// Velocity commands (`[[command]]`): `keel sim` publishes them; the plant ignores them.
    #[serde(default)]
    #[allow(dead_code)]
    command: Vec<toml::Table>,
}

/// One validated push: its window and parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Push {
    /// Shape.
    pub kind: PushKind,
    /// Start, s (sim time).
    pub start_s: f64,
    /// End (exclusive), s; `f64::INFINITY` for a push that lasts until the end of the run.
    pub end_s: f64,
    /// World x, y, N: the force (impulse, step), the amplitude (sine) or the standard deviation
    /// (gaussian).
    pub force_n: [f64; 2],
    /// Sine frequency, Hz (0 for other kinds).
    pub frequency_hz: f64,
    /// Gaussian seed (0 for other kinds).
    pub seed: u64,
}

impl Push {
    /// True when `t_s` lies in the push's window.
    pub fn is_active(&self, t_s: f64) -> bool {
        t_s >= self.start_s && t_s < self.end_s
    }
}

/// A set of pushes, evaluated by [`Scenario::force_at`].
#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    pushes: Vec<Push>,
    noise_period_s: f64,
    controller: Option<toml::Table>,
}

impl Scenario {
    /// No pushes at all.
    pub fn none() -> Self {
        Self {
            pushes: Vec::new(),
            noise_period_s: 1e-3,
            controller: None,
        }
    }

    /// Reads a scenario file; Gaussian noise is sampled every `noise_period_s` (s).
    pub fn load(path: &Path, noise_period_s: f64) -> Result<Self, ConfigError> {
        let origin = path.display().to_string();
        let text = std::fs::read_to_string(path)
            .map_err(|e| err(&origin, "<file>", format!("cannot read: {e}")))?;
        Self::from_toml(&text, &origin, noise_period_s)
    }

    /// Parses and validates a scenario text (`origin` names it in errors); Gaussian noise is
    /// sampled every `noise_period_s` (s, normally the control period).
    pub fn from_toml(text: &str, origin: &str, noise_period_s: f64) -> Result<Self, ConfigError> {
        if !(noise_period_s.is_finite() && noise_period_s > 0.0) {
            return Err(err(
                origin,
                "noise_period_s",
                format!("must be a positive finite number, got {noise_period_s}"),
            ));
        }
        let de =
            toml::Deserializer::parse(text).map_err(|e| err(origin, "<file>", e.to_string()))?;
        let spec: ScenarioSpec = serde_path_to_error::deserialize(de).map_err(|e| {
            let field = e.path().to_string();
            err(origin, field, e.into_inner().message().to_string())
        })?;
        let pushes = spec
            .push
            .iter()
            .enumerate()
            .map(|(i, p)| validate(p, i, origin))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            pushes,
            noise_period_s,
            controller: spec.controller,
        })
    }

    /// The scenario's `[controller]` overrides, if any (validated by the controller's own
    /// parser once merged into the robot config).
    pub fn controller_overrides(&self) -> Option<&toml::Table> {
        self.controller.as_ref()
    }

    /// The pushes, in file order: each one's window (`start_s`, `end_s`) and force.
    pub fn pushes(&self) -> &[Push] {
        &self.pushes
    }

    /// Gaussian sampling period, s.
    pub fn noise_period_s(&self) -> f64 {
        self.noise_period_s
    }

    /// When the last push ends, s: `None` without pushes, infinite when one lasts to the end.
    pub fn last_push_end_s(&self) -> Option<f64> {
        self.pushes.iter().map(|p| p.end_s).reduce(f64::max)
    }

    /// The sum of all pushes at sim time `t_s` (s), world x, y, N. allocates: no, blocks: no.
    pub fn force_at(&self, t_s: f64) -> [f64; 2] {
        let mut f = [0.0; 2];
        for p in self.pushes.iter().filter(|p| p.is_active(t_s)) {
            let add = match p.kind {
                PushKind::Impulse | PushKind::Step => p.force_n,
                PushKind::Sine => {
                    let s = (std::f64::consts::TAU * p.frequency_hz * (t_s - p.start_s)).sin();
                    p.force_n.map(|a| a * s)
                }
                PushKind::Gaussian => {
                    let z = gaussian_sample(p.seed, self.sample_index(t_s));
                    [p.force_n[0] * z[0], p.force_n[1] * z[1]]
                }
            };
            f[0] += add[0];
            f[1] += add[1];
        }
        f
    }

    /// The noise sample a time falls in; the slack keeps `k·period` computed by summation on `k`.
    fn sample_index(&self, t_s: f64) -> u64 {
        (t_s / self.noise_period_s + 1e-9).floor().max(0.0) as u64
    }
}

/// splitmix64: decorrelates consecutive sample indices before they seed the generator.
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Two standard normal values for sample `k` of the stream `seed`. allocates: no, blocks: no.
fn gaussian_sample(seed: u64, k: u64) -> [f64; 2] {
    let mut rng = StdRng::seed_from_u64(mix(seed) ^ mix(k.wrapping_add(0x5EED)));
    [
        StandardNormal.sample(&mut rng),
        StandardNormal.sample(&mut rng),
    ]
}

fn err(origin: &str, field: impl Into<String>, message: impl Into<String>) -> ConfigError {
    ConfigError {
        origin: origin.to_string(),
        field: field.into(),
        message: message.into(),
    }
}

fn validate(p: &PushSpec, i: usize, origin: &str) -> Result<Push, ConfigError> {
    let field = |name: &str| format!("push[{i}].{name}");
    let kind = p.kind.name();
    if !(p.start_s.is_finite() && p.start_s >= 0.0) {
        return Err(err(
            origin,
            field("start_s"),
            format!("must be a finite time ≥ 0 s, got {}", p.start_s),
        ));
    }
    if !p.force_n.iter().all(|f| f.is_finite()) {
        return Err(err(
            origin,
            field("force_n"),
            "must be two finite numbers [x, y] in N",
        ));
    }
    if p.kind == PushKind::Gaussian && p.force_n.iter().any(|&s| s < 0.0) {
        return Err(err(
            origin,
            field("force_n"),
            "a gaussian push's force_n is its standard deviation per axis: must be ≥ 0",
        ));
    }
    let end_s = match (p.kind, p.duration_s) {
        (_, Some(d)) if !(d.is_finite() && d > 0.0) => {
            return Err(err(
                origin,
                field("duration_s"),
                format!("must be a positive finite duration in s, got {d}"),
            ));
        }
        (PushKind::Impulse, None) => {
            return Err(err(
                origin,
                field("duration_s"),
                "an impulse needs duration_s > 0",
            ));
        }
        (_, Some(d)) => p.start_s + d,
        (_, None) => f64::INFINITY,
    };
    let frequency_hz = match (p.kind, p.frequency_hz) {
        (PushKind::Sine, Some(f)) if f.is_finite() && f > 0.0 => f,
        (PushKind::Sine, Some(f)) => {
            return Err(err(
                origin,
                field("frequency_hz"),
                format!("must be a positive finite frequency in Hz, got {f}"),
            ));
        }
        (PushKind::Sine, None) => {
            return Err(err(
                origin,
                field("frequency_hz"),
                "a sine push needs frequency_hz > 0",
            ));
        }
        (_, Some(_)) => {
            return Err(err(
                origin,
                field("frequency_hz"),
                format!("only sine pushes take frequency_hz; this push is {kind}"),
            ));
        }
        (_, None) => 0.0,
    };
    let seed = match (p.kind, p.seed) {
        (PushKind::Gaussian, Some(s)) => s,
        (PushKind::Gaussian, None) => {
            return Err(err(origin, field("seed"), "a gaussian push needs a seed"));
        }
        (_, Some(_)) => {
            return Err(err(
                origin,
                field("seed"),
                format!("only gaussian pushes take seed; this push is {kind}"),
            ));
        }
        (_, None) => 0,
    };
    Ok(Push {
        kind: p.kind,
        start_s: p.start_s,
        end_s,
        force_n: p.force_n,
        frequency_hz,
        seed,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const PERIOD: f64 = 1e-3;

    fn parse(text: &str) -> Scenario {
        Scenario::from_toml(text, "test.toml", PERIOD).unwrap()
    }

    fn error(text: &str) -> ConfigError {
        Scenario::from_toml(text, "test.toml", PERIOD).unwrap_err()
    }

    const IMPULSE: &str =
        "[[push]]\nkind = \"impulse\"\nstart_s = 2.0\nduration_s = 0.1\nforce_n = [50.0, -10.0]\n";

    #[test]
    fn impulse_acts_only_inside_its_window() {
        let s = parse(IMPULSE);
        assert_eq!(s.force_at(1.999), [0.0, 0.0]);
        assert_eq!(s.force_at(2.0), [50.0, -10.0]);
        assert_eq!(s.force_at(2.0999), [50.0, -10.0]);
        assert_eq!(s.force_at(2.1), [0.0, 0.0]);
        assert_eq!(s.pushes()[0].end_s, 2.1);
        assert_eq!(s.last_push_end_s(), Some(2.1));
    }

    #[test]
    fn impulse_integrates_to_force_times_duration() {
        let s = parse(IMPULSE);
        let h = 1e-4;
        let j: f64 = (0..40_000).map(|k| s.force_at(k as f64 * h)[0] * h).sum();
        assert!((j - 5.0).abs() < 50.0 * h + 1e-9, "{j} N·s");
    }

    #[test]
    fn step_without_duration_lasts_until_the_end() {
        let s = parse("[[push]]\nkind = \"step\"\nstart_s = 1.0\nforce_n = [0.0, 20.0]\n");
        assert_eq!(s.force_at(0.5), [0.0, 0.0]);
        assert_eq!(s.force_at(1.0), [0.0, 20.0]);
        assert_eq!(s.force_at(1e6), [0.0, 20.0]);
        assert_eq!(s.last_push_end_s(), Some(f64::INFINITY));
        let s = parse(
            "[[push]]\nkind = \"step\"\nstart_s = 1.0\nduration_s = 2.0\nforce_n = [20.0, 0.0]\n",
        );
        assert_eq!(s.force_at(2.9), [20.0, 0.0]);
        assert_eq!(s.force_at(3.0), [0.0, 0.0]);
    }

    #[test]
    fn sine_follows_amplitude_and_frequency_from_its_start() {
        let s = parse(
            "[[push]]\nkind = \"sine\"\nstart_s = 1.1\nduration_s = 2.0\nforce_n = [10.0, 4.0]\nfrequency_hz = 2.0\n",
        );
        assert_eq!(s.force_at(1.09), [0.0, 0.0]);
        let f = s.force_at(1.225); // a quarter period after the start: the crest
        assert!(
            (f[0] - 10.0).abs() < 1e-12 && (f[1] - 4.0).abs() < 1e-12,
            "{f:?}"
        );
        let f = s.force_at(1.475);
        assert!((f[0] + 10.0).abs() < 1e-12, "{f:?}");
        let f = s.force_at(1.35);
        assert!(f[0].abs() < 1e-12, "{f:?}");
        assert_eq!(s.force_at(3.1), [0.0, 0.0], "ends with its window");
    }

    #[test]
    fn pushes_sum() {
        let text =
            format!("{IMPULSE}[[push]]\nkind = \"step\"\nstart_s = 0.0\nforce_n = [1.0, 2.0]\n");
        let s = parse(&text);
        assert_eq!(s.force_at(2.05), [51.0, -8.0]);
        assert_eq!(s.force_at(3.0), [1.0, 2.0]);
        assert_eq!(s.pushes().len(), 2);
        assert_eq!(Scenario::none().force_at(1.0), [0.0, 0.0]);
        assert_eq!(Scenario::none().last_push_end_s(), None);
    }

    const NOISE: &str = "[[push]]\nkind = \"gaussian\"\nstart_s = 0.0\nduration_s = 20.0\nforce_n = [5.0, 2.0]\nseed = 7\n";

    #[test]
    fn gaussian_noise_repeats_from_its_seed_and_holds_per_sampling_period() {
        let a = parse(NOISE);
        let b = parse(NOISE);
        for k in 0..200 {
            let t = k as f64 * PERIOD;
            let f = a.force_at(t);
            assert_eq!(f, b.force_at(t), "same seed, same noise");
            assert_eq!(f, a.force_at(t + 0.3 * PERIOD), "held within the period");
            assert_eq!(f, a.force_at(t + 0.99 * PERIOD), "held within the period");
        }
        // Query order does not matter.
        let late = a.force_at(7.1234);
        let _ = a.force_at(0.5);
        assert_eq!(a.force_at(7.1234), late);
        let other = parse(&NOISE.replace("seed = 7", "seed = 8"));
        assert_ne!(
            a.force_at(0.0),
            other.force_at(0.0),
            "another seed, other noise"
        );
        assert_ne!(
            a.force_at(0.0),
            a.force_at(PERIOD),
            "a new sample every period"
        );
    }

    #[test]
    fn gaussian_noise_has_zero_mean_and_the_given_sigma_per_axis() {
        let s = parse(NOISE);
        let n = 20_000;
        let (mut sum, mut sq) = ([0.0; 2], [0.0; 2]);
        for k in 0..n {
            let f = s.force_at(k as f64 * PERIOD);
            for i in 0..2 {
                sum[i] += f[i];
                sq[i] += f[i] * f[i];
            }
        }
        for (i, sigma) in [5.0, 2.0].into_iter().enumerate() {
            let mean = sum[i] / n as f64;
            let sd = (sq[i] / n as f64 - mean * mean).sqrt();
            assert!(
                mean.abs() < 4.0 * sigma / (n as f64).sqrt(),
                "axis {i}: mean {mean}"
            );
            assert!((sd - sigma).abs() < 0.03 * sigma, "axis {i}: sd {sd}");
        }
        // Consecutive samples are uncorrelated.
        let mut c = 0.0;
        for k in 0..n - 1 {
            c += s.force_at(k as f64 * PERIOD)[0] * s.force_at((k + 1) as f64 * PERIOD)[0];
        }
        assert!(
            (c / (n as f64 * 25.0)).abs() < 0.03,
            "lag-1 correlation {}",
            c / (n as f64 * 25.0)
        );
        assert_eq!(s.force_at(20.0), [0.0, 0.0], "ends with its window");
    }

    #[test]
    fn unknown_kind_names_the_push_and_field() {
        let text =
            format!("{IMPULSE}[[push]]\nkind = \"kick\"\nstart_s = 0.0\nforce_n = [1.0, 2.0]\n");
        let e = error(&text);
        assert_eq!(e.field, "push[1].kind", "{e}");
        assert!(e.message.contains("kick"), "{e}");
        assert_eq!(e.origin, "test.toml");
    }

    #[test]
    fn unknown_and_missing_fields_are_named() {
        let e = error(&IMPULSE.replace("force_n", "forse_n"));
        assert_eq!(e.field, "push[0].forse_n", "{e}");
        assert!(e.message.contains("unknown field"), "{e}");
        let e = error("[[push]]\nkind = \"step\"\nstart_s = 1.0\n");
        assert!(e.message.contains("force_n"), "{e}");
        let e = error(&IMPULSE.replace("start_s = 2.0", "start_s = \"soon\""));
        assert_eq!(e.field, "push[0].start_s", "{e}");
        let e = error("[[pusj]]\n");
        assert!(e.message.contains("pusj"), "{e}");
    }

    #[test]
    fn each_kind_requires_its_own_fields() {
        let e = error(&IMPULSE.replace("duration_s = 0.1\n", ""));
        assert_eq!(e.field, "push[0].duration_s", "{e}");
        let e = error(&IMPULSE.replace("duration_s = 0.1", "duration_s = 0.0"));
        assert_eq!(e.field, "push[0].duration_s", "{e}");
        let e = error("[[push]]\nkind = \"sine\"\nstart_s = 1.0\nforce_n = [1.0, 0.0]\n");
        assert_eq!(e.field, "push[0].frequency_hz", "{e}");
        let e = error(
            "[[push]]\nkind = \"sine\"\nstart_s = 1.0\nforce_n = [1.0, 0.0]\nfrequency_hz = -2.0\n",
        );
        assert_eq!(e.field, "push[0].frequency_hz", "{e}");
        let e = error(&NOISE.replace("seed = 7\n", ""));
        assert_eq!(e.field, "push[0].seed", "{e}");
        let e = error(&NOISE.replace("force_n = [5.0, 2.0]", "force_n = [-5.0, 2.0]"));
        assert_eq!(e.field, "push[0].force_n", "{e}");
        let e = error(&IMPULSE.replace("start_s = 2.0", "start_s = -1.0"));
        assert_eq!(e.field, "push[0].start_s", "{e}");
    }

    #[test]
    fn fields_of_another_kind_are_rejected_by_name() {
        let e = error(&format!("{IMPULSE}seed = 3\n"));
        assert_eq!(e.field, "push[0].seed", "{e}");
        assert!(e.message.contains("impulse"), "{e}");
        let e = error(&format!("{NOISE}frequency_hz = 3.0\n"));
        assert_eq!(e.field, "push[0].frequency_hz", "{e}");
        assert!(e.message.contains("gaussian"), "{e}");
    }

    #[test]
    fn empty_file_has_no_pushes_and_a_bad_period_is_refused() {
        assert!(parse("").pushes().is_empty());
        let e = Scenario::from_toml("", "x.toml", 0.0).unwrap_err();
        assert_eq!(e.field, "noise_period_s");
        let e = Scenario::load(Path::new("/nonexistent/keel-scenario.toml"), PERIOD).unwrap_err();
        assert_eq!(e.field, "<file>");
        assert!(e.origin.contains("keel-scenario.toml"));
    }
}
