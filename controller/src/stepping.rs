//! Capture-point stepping: when to step, where to put the foot, and the swing-foot trajectory.
//!
//! The capture point `ξ = c + ċ/ω` obeys `ξ̇ = ω(ξ − p) + f/(mω)` for the CoP `p` and an external
//! force `f` (from `c̈ = ω²(c − p) + f/m`). Holding the stance CoP at `p_s` for the remaining swing
//! time `T` therefore puts it at `ξ(T) = p' + (ξ − p')·e^{ωT}` with `p' = p_s − f/(mω²)`; a foot
//! whose ankle lands there captures the motion (the CoM comes to rest over it). [`foothold`]
//! clamps that point to the leg's reach around the hip at touchdown and keeps the feet apart.
//! A step is triggered (by the balance controller) when `ξ` comes within `trigger_margin_m` of
//! the support polygon's boundary (a foot that left the ground, or a leg stretched beyond its
//! reach, steps regardless).
//!
//! Everything here is plain arithmetic on `Copy` values: allocates: no, blocks: no.

pub use crate::gains::SwingGains;
use keel_robot::ConfigError;
use keel_robot::check::Fields;
use serde::Deserialize;

/// The `[controller.stepping]` section.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SteppingParams {
    /// Step when the capture point comes closer than `trigger_margin_m` to the support polygon's
    /// boundary. Default true.
    pub enabled: bool,
    /// Capture-point margin that triggers a step, m. Default 0.03.
    pub trigger_margin_m: f64,
    /// Swing duration (the minimal swing time of the analytic one-step limit), s. Default 0.3.
    pub swing_time_s: f64,
    /// Apex of the swing sole above the ground, m. Default 0.04.
    pub step_height_m: f64,
    /// Largest horizontal distance of the landing ankle from its hip's ground projection at
    /// touchdown, m. Default 0.22 (the leg at about 97 % of its length).
    pub max_reach_m: f64,
    /// Smallest lateral distance between the ankles, m (the soles must not collide). Default
    /// 0.14.
    pub min_foot_separation_m: f64,
    /// Double support after a touchdown before another step may start, s. Default 0.05.
    pub settle_s: f64,
    /// The foothold is re-planned until this fraction of the swing, then frozen. Default 0.7.
    pub replan_until: f64,
    /// The foothold lies this far beyond the predicted capture point, away from the stance
    /// CoP, m (slack for an underestimate). Default 0.015.
    pub capture_offset_m: f64,
    /// Expected lag of the touchdown behind the nominal swing end, s (the prediction horizon
    /// adds it). Default 0.015.
    pub landing_delay_s: f64,
    /// Swing-leg gains.
    pub swing_gains: SwingGains,
}

impl Default for SteppingParams {
    fn default() -> Self {
        Self {
            enabled: true,
            trigger_margin_m: 0.03,
            swing_time_s: 0.3,
            step_height_m: 0.04,
            max_reach_m: 0.22,
            min_foot_separation_m: 0.14,
            settle_s: 0.05,
            replan_until: 0.7,
            capture_offset_m: 0.015,
            landing_delay_s: 0.015,
            swing_gains: SwingGains::default(),
        }
    }
}

impl SteppingParams {
    /// Checks the ranges; errors name the field within `f`'s section.
    pub fn validate(&self, f: &Fields) -> Result<(), ConfigError> {
        f.finite("trigger_margin_m", self.trigger_margin_m)?;
        f.positive("swing_time_s", self.swing_time_s)?;
        f.positive("step_height_m", self.step_height_m)?;
        f.positive("max_reach_m", self.max_reach_m)?;
        f.positive("min_foot_separation_m", self.min_foot_separation_m)?;
        f.non_negative("capture_offset_m", self.capture_offset_m)?;
        f.non_negative("landing_delay_s", self.landing_delay_s)?;
        f.non_negative("settle_s", self.settle_s)?;
        if !(self.replan_until > 0.0 && self.replan_until <= 1.0) {
            return Err(f.error(
                "replan_until",
                format!("must lie in (0, 1], got {}", self.replan_until),
            ));
        }
        Ok(())
    }
}

/// Capture point after holding the CoP at `p_m` under force `f_n` for `t_s`:
/// `ξ(t) = p' + (ξ0 − p')·e^{ωt}`, `p' = p − f/(mω²)`. allocates: no, blocks: no.
pub fn predict_capture_point(
    xi_m: [f64; 2],
    p_m: [f64; 2],
    f_n: [f64; 2],
    omega_per_s: f64,
    mass_kg: f64,
    t_s: f64,
) -> [f64; 2] {
    let e = (omega_per_s * t_s).exp();
    let k = mass_kg * omega_per_s * omega_per_s;
    [0, 1].map(|i| {
        let pe = p_m[i] - f_n[i] / k;
        pe + (xi_m[i] - pe) * e
    })
}

/// CoM position after holding the CoP at `p_m` under force `f_n` for `t_s` (analytic LIPM):
/// `c(t) = p' + (c0 − p')·cosh ωt + (ċ0/ω)·sinh ωt`. allocates: no, blocks: no.
pub fn predict_com(
    c_m: [f64; 2],
    v_m_s: [f64; 2],
    p_m: [f64; 2],
    f_n: [f64; 2],
    omega_per_s: f64,
    mass_kg: f64,
    t_s: f64,
) -> [f64; 2] {
    let (ch, sh) = ((omega_per_s * t_s).cosh(), (omega_per_s * t_s).sinh());
    let k = mass_kg * omega_per_s * omega_per_s;
    [0, 1].map(|i| {
        let pe = p_m[i] - f_n[i] / k;
        pe + (c_m[i] - pe) * ch + v_m_s[i] / omega_per_s * sh
    })
}

/// Where the swing ankle should land (world x, y, m): the predicted capture point `xi_td_m`,
/// pulled into the disc of radius `max_reach_m` around the swing hip's ground projection
/// `hip_td_m` at touchdown, and kept at least `min_separation_m` to the swing leg's side
/// (`side` +1 left, −1 right) of the stance ankle `stance_m`, sideways to the heading
/// `heading_rad` (the feet never cross). allocates: no, blocks: no.
pub fn foothold(
    xi_td_m: [f64; 2],
    hip_td_m: [f64; 2],
    stance_m: [f64; 2],
    side: f64,
    max_reach_m: f64,
    min_separation_m: f64,
    heading_rad: f64,
) -> [f64; 2] {
    let mut t = xi_td_m;
    let d = [t[0] - hip_td_m[0], t[1] - hip_td_m[1]];
    let r = d[0].hypot(d[1]);
    if r > max_reach_m {
        t = [
            hip_td_m[0] + d[0] * max_reach_m / r,
            hip_td_m[1] + d[1] * max_reach_m / r,
        ];
    }
    // The target's offset from the stance ankle along the heading (a) and sideways (b).
    let (sn, cs) = heading_rad.sin_cos();
    let d = [t[0] - stance_m[0], t[1] - stance_m[1]];
    let (a, b) = (cs * d[0] + sn * d[1], -sn * d[0] + cs * d[1]);
    if side * b < min_separation_m {
        let b = side * min_separation_m;
        t = [stance_m[0] + cs * a - sn * b, stance_m[1] + sn * a + cs * b];
    }
    t
}

/// Minimum-jerk blend `10s³ − 15s⁴ + 6s⁵` of `s` clamped to [0, 1]. allocates: no.
pub fn min_jerk(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s * s * s * (10.0 + s * (-15.0 + 6.0 * s))
}

/// Sole height of a capture step at swing phase `s`: `h·sin(πs)` over the swing, then
/// `−press_m` (pressing down until the foot touches). allocates: no.
pub fn step_height(s: f64, height_m: f64, press_m: f64) -> f64 {
    if s < 1.0 {
        height_m * (std::f64::consts::PI * s.max(0.0)).sin()
    } else {
        -press_m
    }
}

/// Sole height of a foot lift held for a while: up over the first `ramp` fraction, held,
/// down over the last `ramp` fraction (minimum-jerk ramps), then `−press_m`. allocates: no.
pub fn lift_height(s: f64, ramp: f64, height_m: f64, press_m: f64) -> f64 {
    if s >= 1.0 {
        -press_m
    } else if s < ramp {
        height_m * min_jerk(s / ramp)
    } else if s > 1.0 - ramp {
        height_m * min_jerk((1.0 - s) / ramp)
    } else {
        height_m
    }
}

/// The analytic one-axis push limits of the LIPM for a constant push of `duration_s` (s),
/// the CoM at rest over `c0` = 0 and the best CoP held at the polygon edge `edge_m` (m, > 0)
/// from the start: the largest force the ankles alone capture is the one that brings `ξ` to
/// the edge at the end of the push,
/// `F = m·ω²·e·E/(E − 1)`, `E = e^{ωT}`. Returns the impulse `F·T`, N·s.
pub fn ankle_limit_impulse(edge_m: f64, duration_s: f64, omega_per_s: f64, mass_kg: f64) -> f64 {
    let e = (omega_per_s * duration_s).exp();
    mass_kg * omega_per_s * omega_per_s * edge_m * e / (e - 1.0) * duration_s
}

#[cfg(test)]
mod tests {
    use super::*;

    const W: f64 = 3.5;
    const M: f64 = 70.0;

    /// Fine RK4 of the LIPM with constant CoP and force, returning (c, ċ).
    fn rk4(c: f64, v: f64, p: f64, f: f64, t: f64) -> (f64, f64) {
        let n = 20_000;
        let h = t / n as f64;
        let acc = |c: f64| W * W * (c - p) + f / M;
        let (mut c, mut v) = (c, v);
        for _ in 0..n {
            let (k1c, k1v) = (v, acc(c));
            let (k2c, k2v) = (v + 0.5 * h * k1v, acc(c + 0.5 * h * k1c));
            let (k3c, k3v) = (v + 0.5 * h * k2v, acc(c + 0.5 * h * k2c));
            let (k4c, k4v) = (v + h * k3v, acc(c + h * k3c));
            c += h / 6.0 * (k1c + 2.0 * k2c + 2.0 * k3c + k4c);
            v += h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v);
        }
        (c, v)
    }

    #[test]
    fn capture_point_and_com_predictions_match_an_independent_integration() {
        let (c, v, p, f, t) = (0.02, 0.3, 0.1, 25.0, 0.35);
        let (ce, ve) = rk4(c, v, p, f, t);
        let xi = predict_capture_point([c + v / W, 0.0], [p, 0.0], [f, 0.0], W, M, t);
        let cc = predict_com([c, 0.0], [v, 0.0], [p, 0.0], [f, 0.0], W, M, t);
        assert!((cc[0] - ce).abs() < 1e-9, "{} vs {ce}", cc[0]);
        assert!(
            (xi[0] - (ce + ve / W)).abs() < 1e-9,
            "{} vs {}",
            xi[0],
            ce + ve / W
        );
    }

    #[test]
    fn foothold_is_the_capture_point_when_reachable_and_clamped_otherwise() {
        let stance = [0.0, -0.1];
        let t = foothold([0.15, 0.1], [0.1, 0.1], stance, 1.0, 0.22, 0.14, 0.0);
        assert_eq!(t, [0.15, 0.1]);
        // Too far ahead: on the reach circle, in the same direction.
        let t = foothold([0.6, 0.1], [0.1, 0.1], stance, 1.0, 0.22, 0.14, 0.0);
        assert!(
            (t[0] - 0.32).abs() < 1e-12 && (t[1] - 0.1).abs() < 1e-12,
            "{t:?}"
        );
        // Crossing over the stance foot is refused: kept 14 cm to the left of it.
        let t = foothold([0.1, -0.12], [0.1, 0.1], stance, 1.0, 0.5, 0.14, 0.0);
        assert!((t[1] - 0.04).abs() < 1e-12, "{t:?}");
        let t = foothold([0.1, 0.12], [0.1, -0.1], [0.0, 0.1], -1.0, 0.5, 0.14, 0.0);
        assert!((t[1] + 0.04).abs() < 1e-12, "{t:?}");
        // Heading along +y (turned a quarter left): "left of the stance foot" is −x. A target
        // 5 cm to the stance foot's left keeps its forward part and moves out to 14 cm.
        let h = std::f64::consts::FRAC_PI_2;
        let t = foothold([-0.05, 0.2], [0.0, 0.2], [0.0, 0.0], 1.0, 0.5, 0.14, h);
        assert!(
            (t[0] + 0.14).abs() < 1e-12 && (t[1] - 0.2).abs() < 1e-12,
            "{t:?}"
        );
        // Far enough to the left along that heading: unchanged.
        let t = foothold([-0.2, 0.1], [-0.1, 0.1], [0.0, 0.0], 1.0, 0.5, 0.14, h);
        assert!((t[0] + 0.2).abs() < 1e-12 && (t[1] - 0.1).abs() < 1e-12);
    }

    #[test]
    fn a_foot_placed_at_the_predicted_capture_point_stops_the_com_over_it() {
        // Stance CoP at 0.1 for the swing, then the CoP jumps to the new ankle at the predicted
        // capture point: the CoM converges to it (ξ stays put), by the independent integrator.
        let (c, v, p, t_s) = (0.0, 0.5, 0.1, 0.3);
        let xi_td = predict_capture_point([c + v / W, 0.0], [p, 0.0], [0.0; 2], W, M, t_s)[0];
        let (c1, v1) = rk4(c, v, p, 0.0, t_s);
        let (c2, v2) = rk4(c1, v1, xi_td, 0.0, 3.0);
        assert!(
            (c2 - xi_td).abs() < 1e-3 && v2.abs() < 5e-3,
            "{c2} {v2} {xi_td}"
        );
        // A foot 2 cm short of it does not: the CoM runs away.
        let (c3, _) = rk4(c1, v1, xi_td - 0.02, 0.0, 3.0);
        assert!(c3 - xi_td > 0.2, "{c3}");
    }

    #[test]
    fn ankle_limit_brings_the_capture_point_exactly_to_the_edge() {
        let (edge, dur) = (0.12, 0.1);
        let j = ankle_limit_impulse(edge, dur, W, M);
        // Small-T limit: m·ω·e.
        assert!((ankle_limit_impulse(edge, 1e-6, W, M) - M * W * edge).abs() < 1e-3);
        for (scale, inside) in [(0.99, true), (1.01, false)] {
            let f = j * scale / dur;
            let (c, v) = rk4(0.0, 0.0, edge, f, dur);
            assert_eq!(c + v / W <= edge, inside, "{scale}: ξ = {}", c + v / W);
        }
    }

    #[test]
    fn swing_profiles_start_and_end_on_the_ground_and_press_after() {
        assert_eq!(step_height(0.0, 0.04, 0.01), 0.0);
        assert!((step_height(0.5, 0.04, 0.01) - 0.04).abs() < 1e-12);
        assert!(step_height(0.999_999, 0.04, 0.01).abs() < 1e-6);
        assert_eq!(step_height(1.2, 0.04, 0.01), -0.01);
        assert_eq!(lift_height(0.0, 0.2, 0.04, 0.01), 0.0);
        assert_eq!(lift_height(0.5, 0.2, 0.04, 0.01), 0.04);
        assert!(lift_height(0.999_999, 0.2, 0.04, 0.01) < 1e-9);
        assert_eq!(min_jerk(0.5), 0.5);
        assert_eq!((min_jerk(-1.0), min_jerk(2.0)), (0.0, 1.0));
    }

    #[test]
    fn params_validate_naming_the_field() {
        let f = Fields::new("t", "stepping");
        assert!(SteppingParams::default().validate(&f).is_ok());
        let p = SteppingParams {
            swing_time_s: 0.0,
            ..Default::default()
        };
        assert_eq!(p.validate(&f).unwrap_err().field, "stepping.swing_time_s");
        let p = SteppingParams {
            replan_until: 1.5,
            ..Default::default()
        };
        assert_eq!(p.validate(&f).unwrap_err().field, "stepping.replan_until");
    }
}
