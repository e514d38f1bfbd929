//! The `keel sim` summary: what a run did, computed from the plant's ground truth, the
//! controller's telemetry and the hal's counters.

use hdrhistogram::Histogram;
use serde::Serialize;

/// Distance from rest below which the CoM counts as recovered, m (issue: 1 cm).
pub const RECOVERED_WITHIN_M: f64 = 0.01;
/// Displacement that marks the start of the first excursion after a push, m.
pub const EXCURSION_ONSET_M: f64 = 0.002;

/// p50/p99/max of a latency, µs.
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct Percentiles {
    /// Median, µs.
    pub p50: f64,
    /// 99th percentile, µs.
    pub p99: f64,
    /// Maximum, µs.
    pub max: f64,
}

impl Percentiles {
    /// From a histogram recorded in ns.
    pub fn from_ns(h: &Histogram<u64>) -> Self {
        if h.is_empty() {
            return Self::default();
        }
        Self {
            p50: h.value_at_quantile(0.5) as f64 / 1e3,
            p99: h.value_at_quantile(0.99) as f64 / 1e3,
            max: h.max() as f64 / 1e3,
        }
    }
}

/// One ground-truth point of the CoM trajectory.
#[derive(Debug, Clone, Copy)]
pub struct TruthPoint {
    /// Simulated time, s.
    pub t: f64,
    /// CoM, m.
    pub com: [f64; 2],
    /// Rest point (midpoint of the stance ankles), m.
    pub rest: [f64; 2],
    /// CoP signed distance to the support polygon, m.
    pub margin: f64,
}

/// Trajectory metrics.
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct Trajectory {
    /// Largest CoM distance from rest over the run, m.
    pub com_error_max_m: f64,
    /// Smallest CoP margin to the support polygon boundary, m.
    pub zmp_margin_min_m: f64,
    /// After the last push: time until the CoM stays within 1 cm of rest; `None` without
    /// pushes or when it never settled.
    pub recovery_time_s: Option<f64>,
    /// Whether the CoM settled within 1 cm after the last push (true without pushes if it
    /// stayed there).
    pub recovered: bool,
    /// Largest CoM distance from rest after the first push began, m.
    pub max_excursion_m: f64,
    /// Largest CoM displacement past rest on the side opposite the first excursion, m.
    pub overshoot_m: f64,
    /// Mean CoM distance from rest over the last 0.5 s, m (the steady-state error).
    pub steady_state_error_m: f64,
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// Computes the trajectory metrics. `pushes` are (start, end) windows in simulated time.
pub fn trajectory(points: &[TruthPoint], pushes: &[(f64, f64)]) -> Trajectory {
    let mut out = Trajectory {
        zmp_margin_min_m: f64::INFINITY,
        ..Default::default()
    };
    if points.is_empty() {
        out.zmp_margin_min_m = 0.0;
        return out;
    }
    for p in points {
        out.com_error_max_m = out.com_error_max_m.max(dist(p.com, p.rest));
        out.zmp_margin_min_m = out.zmp_margin_min_m.min(p.margin);
    }
    let end_t = points.last().map(|p| p.t).unwrap_or(0.0);
    let tail: Vec<f64> = points
        .iter()
        .filter(|p| p.t >= end_t - 0.5)
        .map(|p| dist(p.com, p.rest))
        .collect();
    out.steady_state_error_m = tail.iter().sum::<f64>() / tail.len().max(1) as f64;

    let settled_after = |from: f64| -> Option<f64> {
        // The last time the CoM was outside the band; settled if that is before the end.
        let mut last_out = None;
        for p in points.iter().filter(|p| p.t >= from) {
            if dist(p.com, p.rest) >= RECOVERED_WITHIN_M {
                last_out = Some(p.t);
            }
        }
        match last_out {
            None => Some(from),
            Some(t) if t < end_t => Some(t),
            Some(_) => None,
        }
    };

    let Some(first_start) = pushes.iter().map(|w| w.0).reduce(f64::min) else {
        out.recovered = settled_after(points[0].t).is_some();
        return out;
    };
    let last_end = pushes.iter().map(|w| w.1).fold(f64::NEG_INFINITY, f64::max);

    let mut direction: Option<[f64; 2]> = None;
    for p in points.iter().filter(|p| p.t >= first_start) {
        let d = [p.com[0] - p.rest[0], p.com[1] - p.rest[1]];
        let r = dist(p.com, p.rest);
        out.max_excursion_m = out.max_excursion_m.max(r);
        match direction {
            None if r > EXCURSION_ONSET_M => direction = Some([d[0] / r, d[1] / r]),
            None => {}
            Some(u) => out.overshoot_m = out.overshoot_m.max(-(d[0] * u[0] + d[1] * u[1])),
        }
    }
    match settled_after(last_end) {
        Some(t) if last_end <= end_t => {
            out.recovered = true;
            out.recovery_time_s = Some((t - last_end).max(0.0));
        }
        _ => out.recovered = false,
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pt(t: f64, x: f64) -> TruthPoint {
        TruthPoint {
            t,
            com: [x, 0.0],
            rest: [0.0, 0.0],
            margin: 0.05,
        }
    }

    #[test]
    fn damped_oscillation_gives_excursion_overshoot_and_recovery_time() {
        // x(t) = 0.04·e^{−2(t−1)}·sin(4(t−1)) after a push at t = 1 s.
        let pts: Vec<TruthPoint> = (0..4000)
            .map(|k| {
                let t = k as f64 * 1e-3;
                let x = if t < 1.0 {
                    0.0
                } else {
                    0.04 * (-(2.0 * (t - 1.0))).exp() * (4.0 * (t - 1.0)).sin()
                };
                pt(t, x)
            })
            .collect();
        let m = trajectory(&pts, &[(1.0, 1.1)]);
        // Peak of e^{−2s} sin 4s at tan 4s = 2 → s = atan(2)/4.
        let s = 2.0f64.atan() / 4.0;
        let peak = 0.04 * (-2.0 * s).exp() * (4.0 * s).sin();
        assert!((m.max_excursion_m - peak).abs() < 1e-4, "{m:?}");
        let s2 = s + std::f64::consts::PI / 4.0;
        let trough = 0.04 * (-2.0 * s2).exp() * (4.0 * s2).sin().abs();
        assert!((m.overshoot_m - trough).abs() < 1e-4, "{m:?}");
        assert!(m.recovered);
        let r = m.recovery_time_s.unwrap();
        assert!(r > 0.0 && r < 1.0, "{r}");
        // Never out of the band after the recovery time.
        assert!(
            pts.iter()
                .filter(|p| p.t > 1.1 + r + 1e-9)
                .all(|p| p.com[0].abs() < 0.01)
        );
    }

    #[test]
    fn run_ending_outside_the_band_is_not_recovered() {
        let pts: Vec<TruthPoint> = (0..1000)
            .map(|k| pt(k as f64 * 1e-3, k as f64 * 1e-4))
            .collect();
        let m = trajectory(&pts, &[(0.1, 0.2)]);
        assert!(!m.recovered);
        assert_eq!(m.recovery_time_s, None);
    }

    #[test]
    fn no_push_means_no_recovery_time() {
        let pts: Vec<TruthPoint> = (0..100).map(|k| pt(k as f64 * 1e-3, 0.001)).collect();
        let m = trajectory(&pts, &[]);
        assert_eq!(m.recovery_time_s, None);
        assert!(m.recovered);
        assert!((m.steady_state_error_m - 0.001).abs() < 1e-12);
        assert_eq!(m.zmp_margin_min_m, 0.05);
    }
}
