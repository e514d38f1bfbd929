//! The CoM's vertical motion, as the horizontal model needs it.
//!
//! The balance stack (LQR, observer, MPC, capture-point stepping) is designed for the LIPM at
//! the nominal height `h₀`: `c̈ = ω₀²(c − p)`, `ω₀² = g/h₀`. A body whose height `z` moves,
//! with vertical acceleration `z̈`, obeys the variable-height pendulum instead,
//! `c̈ = ω²(c − p)` with `ω² = (g + z̈)/z`, and its feet carry `m(g + z̈)`, not `mg`.
//!
//! Both are exact through a *virtual ZMP*: with `κ = ω²/ω₀²`, the point
//! `p̃ = c − κ(c − p)` gives the nominal LIPM the true horizontal acceleration,
//! `ω₀²(c − p̃) = ω²(c − p)`. The controller turns the CoP it measures into `p̃` before the
//! observer and the capture point see it, designs in the nominal model as before, and turns
//! the virtual CoP its law asks for back into the real one, `p = c − (c − p̃)/κ`, which the
//! ankles produce under the load `m(g + z̈)`. With `κ = 1` and the load `mg` (the
//! [`VerticalModel::Constant`] controller) this is the constant-height controller.
//!
//! The height comes from the stance legs' kinematics, its rates from the commanded height
//! profile plus [`HeightFilter`], a third-order observer of the measurement's deviation from
//! it (no IMU on the reference robot). The balance controller applies the model while walking.
//!
//! Walking, a gait may move the CoM up and down with the step ([`step_bob`]).

use serde::Deserialize;

/// How the controller models the CoM's vertical motion (`[controller] vertical_model`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum VerticalModel {
    /// The measured height and its filtered acceleration set `ω` and the load (default).
    #[default]
    Measured,
    /// The nominal height, `z̈ = 0`: the constant-height LIPM (kept as a baseline).
    Constant,
}

impl VerticalModel {
    /// The config spelling.
    pub fn name(self) -> &'static str {
        match self {
            VerticalModel::Measured => "measured",
            VerticalModel::Constant => "constant",
        }
    }
}

/// The vertical support `g + z̈` is held within this fraction of `g` either side, so that a
/// bad estimate cannot make the load or `κ` absurd.
pub const MAX_SUPPORT_DEVIATION: f64 = 0.5;

/// The CoM height and its rates, m, m/s, m/s².
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Vertical {
    /// Height of the CoM above the stance soles, m.
    pub z_m: f64,
    /// Its rate, m/s.
    pub zd_m_s: f64,
    /// Its acceleration, m/s².
    pub zdd_m_s2: f64,
}

impl Vertical {
    /// At rest at height `z_m`.
    pub fn at_rest(z_m: f64) -> Self {
        Self {
            z_m,
            zd_m_s: 0.0,
            zdd_m_s2: 0.0,
        }
    }

    /// `g + z̈`, held within [`MAX_SUPPORT_DEVIATION`] of `g`, m/s². allocates: no.
    pub fn support_m_s2(&self, gravity_m_s2: f64) -> f64 {
        let d = MAX_SUPPORT_DEVIATION * gravity_m_s2;
        (gravity_m_s2 + self.zdd_m_s2).clamp(gravity_m_s2 - d, gravity_m_s2 + d)
    }

    /// `κ = ω²/ω₀² = (g + z̈)·h₀/(g·z)` for the nominal height `h0_m` (the height held within
    /// a factor of two of it). allocates: no.
    pub fn omega_ratio(&self, gravity_m_s2: f64, h0_m: f64) -> f64 {
        let z = self.z_m.clamp(0.5 * h0_m, 2.0 * h0_m);
        self.support_m_s2(gravity_m_s2) * h0_m / (gravity_m_s2 * z)
    }
}

/// The virtual ZMP `p̃ = c − κ(c − p)` of a real CoP `p` (m) for the CoM `c` (m), per axis;
/// `p` itself when `κ = 1` exactly (no rounding). allocates: no.
pub fn virtual_zmp(c: [f64; 2], p: [f64; 2], kappa: f64) -> [f64; 2] {
    if kappa == 1.0 {
        p
    } else {
        [0, 1].map(|i| c[i] - kappa * (c[i] - p[i]))
    }
}

/// The real CoP `p = c − (c − p̃)/κ` of a virtual ZMP `p̃` (m), the inverse of
/// [`virtual_zmp`]. allocates: no.
pub fn real_cop(c: [f64; 2], virtual_p: [f64; 2], kappa: f64) -> [f64; 2] {
    if kappa == 1.0 {
        virtual_p
    } else {
        [0, 1].map(|i| c[i] - (c[i] - virtual_p[i]) / kappa)
    }
}

/// Third-order observer of the measured height: the state `[z, ż, z̈]` with constant
/// acceleration between samples, corrected by the measurement error with a triple pole at
/// `2π·cutoff_hz` (gains `3ω, 3ω², ω³`, forward Euler). Its lag at a frequency `f` well below
/// the cutoff is about `3·f/cutoff` radians. allocates: no.
#[derive(Debug, Clone, Copy)]
pub struct HeightFilter {
    omega_rad_s: f64,
    state: Vertical,
    primed: bool,
}

impl HeightFilter {
    /// A filter with the triple pole at `cutoff_hz` (> 0).
    pub fn new(cutoff_hz: f64) -> Self {
        Self {
            omega_rad_s: 2.0 * std::f64::consts::PI * cutoff_hz,
            state: Vertical::default(),
            primed: false,
        }
    }

    /// Forgets the state: the next sample starts it at rest.
    pub fn reset(&mut self) {
        self.primed = false;
    }

    /// Takes a height sample `z_m` after `dt_s` and returns the estimate. allocates: no.
    pub fn update(&mut self, z_m: f64, dt_s: f64) -> Vertical {
        if !self.primed {
            self.state = Vertical::at_rest(z_m);
            self.primed = true;
            return self.state;
        }
        let w = self.omega_rad_s;
        let s = &mut self.state;
        let e = z_m - s.z_m;
        s.z_m += dt_s * (s.zd_m_s + 3.0 * w * e);
        s.zd_m_s += dt_s * (s.zdd_m_s2 + 3.0 * w * w * e);
        s.zdd_m_s2 += dt_s * (w * w * w * e);
        *s
    }
}

/// The CoM height a walking step adds over its single support, and its rates: `a·sin²(πu)`
/// for the step's fraction `u` of the single support of duration `duration_s` (clamped to
/// [0, 1]: before and after it the offset is zero, at rest), peak `a = bob_m` at mid-stance.
/// Height and rate are continuous at both ends; the acceleration steps to `±2a(π/T)²`.
/// allocates: no.
pub fn step_bob(bob_m: f64, elapsed_s: f64, duration_s: f64) -> Vertical {
    if duration_s.is_nan()
        || duration_s <= 0.0
        || bob_m == 0.0
        || elapsed_s <= 0.0
        || elapsed_s >= duration_s
    {
        return Vertical::default();
    }
    let k = std::f64::consts::PI / duration_s;
    let x = k * elapsed_s;
    Vertical {
        z_m: bob_m * x.sin().powi(2),
        zd_m_s: bob_m * k * (2.0 * x).sin(),
        zdd_m_s2: 2.0 * bob_m * k * k * (2.0 * x).cos(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_virtual_zmp_gives_the_nominal_lipm_the_variable_height_acceleration() {
        // z = 0.83 m, z̈ = 1.2 m/s², h₀ = 0.8 m: ω₀²(c − p̃) equals (g + z̈)/z·(c − p).
        let (g, h0) = (9.81, 0.8);
        let v = Vertical {
            z_m: 0.83,
            zd_m_s: 0.1,
            zdd_m_s2: 1.2,
        };
        let k = v.omega_ratio(g, h0);
        let (c, p) = (0.05, 0.01);
        let virtual_p = c - k * (c - p);
        let nominal = g / h0 * (c - virtual_p);
        let true_acc = (g + 1.2) / 0.83 * (c - p);
        assert!(
            (nominal - true_acc).abs() < 1e-12,
            "{nominal} vs {true_acc}"
        );
        // And back.
        assert!((c - (c - virtual_p) / k - p).abs() < 1e-15);
        assert_eq!(Vertical::at_rest(h0).omega_ratio(g, h0), 1.0);
    }

    #[test]
    fn the_virtual_zmp_and_the_real_cop_are_inverse_and_exact_at_kappa_1() {
        let (c, p) = ([0.05, -0.02], [0.01, 0.03]);
        let k = 1.13;
        let v = virtual_zmp(c, p, k);
        assert!((v[0] - (0.05 - k * 0.04)).abs() < 1e-15);
        let back = real_cop(c, v, k);
        assert!((back[0] - p[0]).abs() < 1e-15 && (back[1] - p[1]).abs() < 1e-15);
        assert_eq!(virtual_zmp(c, p, 1.0), p);
        assert_eq!(real_cop(c, p, 1.0), p);
    }

    #[test]
    fn the_support_is_held_within_half_of_gravity() {
        let v = |zdd| Vertical {
            z_m: 0.8,
            zd_m_s: 0.0,
            zdd_m_s2: zdd,
        };
        assert_eq!(v(-20.0).support_m_s2(9.81), 0.5 * 9.81);
        assert_eq!(v(20.0).support_m_s2(9.81), 1.5 * 9.81);
        assert!((v(1.0).support_m_s2(9.81) - 10.81).abs() < 1e-12);
    }

    #[test]
    fn the_filter_recovers_a_sinusoids_acceleration_with_the_lag_it_states() {
        // z = h + A sin(2πft), f = 1.5 Hz, A = 2 cm, sampled at 1 kHz and quantised to 0.1 mm
        // (about what an encoder gives through the leg): after the transient the estimated
        // z̈ is the true one delayed by ≈ 3f/fc rad, within 10 % of its amplitude, and the
        // quantisation adds little.
        let (f, a, fc, dt) = (1.5, 0.02, 15.0, 1e-3);
        let w = 2.0 * std::f64::consts::PI * f;
        let mut filter = HeightFilter::new(fc);
        let lag = 3.0 * f / fc;
        let mut worst: f64 = 0.0;
        for k in 0..4000 {
            let t = k as f64 * dt;
            let z = 0.8 + a * (w * t).sin();
            let quantised = (z / 1e-4).round() * 1e-4;
            let est = filter.update(quantised, dt);
            if t > 1.0 {
                let delayed = -a * w * w * (w * t - lag).sin();
                worst = worst.max((est.zdd_m_s2 - delayed).abs());
            }
        }
        let amplitude = a * w * w;
        assert!(worst < 0.1 * amplitude, "{worst} of {amplitude} m/s²");
    }

    #[test]
    fn the_filter_starts_at_rest_and_holds_a_constant_height() {
        let mut filter = HeightFilter::new(8.0);
        assert_eq!(filter.update(0.8, 1e-3), Vertical::at_rest(0.8));
        for _ in 0..100 {
            assert_eq!(filter.update(0.8, 1e-3), Vertical::at_rest(0.8));
        }
        filter.reset();
        assert_eq!(filter.update(0.75, 1e-3), Vertical::at_rest(0.75));
    }

    #[test]
    fn the_step_bob_is_the_derivatives_of_its_height_and_zero_outside_single_support() {
        let (a, t) = (0.03, 0.64);
        let peak = step_bob(a, t / 2.0, t);
        assert!((peak.z_m - a).abs() < 1e-12 && peak.zd_m_s.abs() < 1e-12);
        // Rates by central differences.
        let e = 1e-5;
        for &s in &[0.1, 0.25, 0.4, 0.55] {
            let (lo, mid, hi) = (
                step_bob(a, s - e, t),
                step_bob(a, s, t),
                step_bob(a, s + e, t),
            );
            assert!(((hi.z_m - lo.z_m) / (2.0 * e) - mid.zd_m_s).abs() < 1e-6);
            assert!(((hi.zd_m_s - lo.zd_m_s) / (2.0 * e) - mid.zdd_m_s2).abs() < 1e-4);
        }
        assert_eq!(step_bob(a, -0.1, t), Vertical::default());
        assert_eq!(step_bob(a, t + 0.1, t), Vertical::default());
        assert_eq!(step_bob(0.0, 0.3, t), Vertical::default());
    }
}
