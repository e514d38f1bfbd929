//! A disturbance observer for the LIPM, per horizontal axis: it estimates the unknown external
//! horizontal force `f` on the CoM from the measured CoM position and the applied ZMP, so that the
//! balance loop can cancel it by shifting the CoP (see [`zmp_offset_for_force`]).
//!
//! Model: `c̈ = ω²(c − p) + f/m`, with `f` a random walk (`ḟ = 0 + noise`), augmented state
//! `z = [c, ċ, f]` (m, m/s, N), input the applied ZMP `p` (m; in Keel the ZMP estimated from the
//! measured ankle torques), measurement `y = c` (m, the CoM from joint-encoder kinematics,
//! ~0.1 mm noise). This is what docs/models.md asks of a "momentum observer" (integrating
//! the modelled force alone is not one); here the measured motion is compared with the modelled
//! force *plus* the estimate, and the difference drives the estimate.
//!
//! Discretisation is exact zero-order hold at the control period `T` (ZMP and force held over
//! the period): with `ch = cosh ωT`, `sh = sinh ωT`,
//!
//! ```text
//!     A = [ ch        sh/ω   (ch − 1)/(m ω²) ]      B = [ 1 − ch ]
//!         [ ω·sh      ch     sh/(m ω)        ]          [ −ω·sh  ]
//!         [ 0         0      1               ]          [ 0      ]
//! ```
//!
//! (a constant force acts like the ZMP shifted by `−f/(mω²)`, so its column is `−B/(mω²)`).
//!
//! Gain: the steady-state Kalman gain, from the discrete Riccati equation of the dual problem
//! ([`crate::lqr::solve_dare`] with `A → Aᵀ`, `B → Cᵀ`), process noise on the force only and
//! measurement noise `position_noise_m²`. Kalman rather than pole placement because pole
//! placement of a three-state observer needs three pole locations chosen by hand, while the
//! Kalman design gives a well-damped pattern that is optimal for a random-walk force with a single
//! scalar knob (the force noise to position noise ratio). That knob has no physical meaning to
//! tune by, so it is chosen at start-up (a scan plus bisection) such that the slowest observer
//! pole sits at `exp(−2π·force_bandwidth_hz·T)`: the configured bandwidth is the rate at which
//! the force estimate converges. The gain depends only on the noise ratio, so the position noise
//! does not change it; it sets the predicted noise of the force estimate,
//! [`DisturbanceObserver::force_noise_std_n`].
//!
//! Convention of [`DisturbanceObserver::update`]: it is called at tick `k` with the CoM measured
//! at `k` and the ZMP applied over the interval `(k−1, k]` that just ended, the one that moved the
//! CoM there; it predicts the state at `k` from the estimate at `k−1` with that ZMP, then corrects
//! with the measurement (a "current" estimator: the estimate at `k` already uses `y_k`). Its error
//! dynamics are `e⁺ = (I − L·C)·A·e`.

use crate::lqr::{LqrError, solve_dare};
use keel_robot::ConfigError;
use keel_robot::check::Fields;
use nalgebra::{Matrix1, Matrix3, Vector3};

/// Largest `force_bandwidth_hz · T` accepted: above it the observer poles approach the sampling
/// zero of the ZOH model and the bandwidth stops being reachable.
pub const MAX_BANDWIDTH_PERIOD_PRODUCT: f64 = 0.05;

/// Configuration of the disturbance observer (`[controller.observer]`-style section).
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ObserverParams {
    /// Whether the force estimate is reported (and so fed forward). When false the observer still
    /// filters `c` and `ċ` with the same gain but reports a zero force. Default true.
    pub enabled: bool,
    /// How fast the force estimate converges, Hz: the slowest observer pole is placed at
    /// `exp(−2π·force_bandwidth_hz·T)`. Default 4 Hz: a push is seen within tens of
    /// milliseconds, so the CoP reaches the polygon's edge while the push still acts (at 2 Hz
    /// the push sweep's sideways pushes escaped: 75 % of the one-step limit against 81 %). The
    /// price is noise: for 0.1 mm of position noise the estimate's standard deviation is 2.4 N
    /// (predicted 2.3 N), against 0.42 N at 2 Hz (predicted 0.40 N), in the noise test
    /// ([`DisturbanceObserver::force_noise_std_n`]).
    pub force_bandwidth_hz: f64,
    /// Standard deviation of the CoM position measurement, m. Default 1e-4 (0.1 mm).
    pub position_noise_m: f64,
    /// The force estimate is clamped to ±this, N. Default 200.
    pub max_force_n: f64,
}

impl Default for ObserverParams {
    fn default() -> Self {
        Self {
            enabled: true,
            force_bandwidth_hz: 4.0,
            position_noise_m: 1e-4,
            max_force_n: 200.0,
        }
    }
}

impl ObserverParams {
    /// Checks every field; the error names the field at fault and what was expected.
    pub fn validate(&self, f: &Fields) -> Result<(), ConfigError> {
        f.positive("force_bandwidth_hz", self.force_bandwidth_hz)?;
        f.positive("position_noise_m", self.position_noise_m)?;
        f.positive("max_force_n", self.max_force_n)?;
        Ok(())
    }
}

/// Why no observer could be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ObserverError {
    /// A parameter is out of range.
    #[error(transparent)]
    InvalidParameter(#[from] ConfigError),
    /// The LIPM frequency, mass or period is not a finite positive number.
    #[error("{what} must be a finite number > 0, got {value}")]
    NonPositiveModel {
        /// Which quantity (`omega_per_s`, `mass_kg`, `dt_s`).
        what: &'static str,
        /// The value given.
        value: f64,
    },
    /// The bandwidth is too high for the control period.
    #[error(
        "observer parameter `force_bandwidth_hz` must be at most {max_hz} Hz at a period of \
         {dt_s} s, got {bandwidth_hz} Hz"
    )]
    BandwidthTooHigh {
        /// The bandwidth asked for, Hz.
        bandwidth_hz: f64,
        /// The largest accepted at this period, Hz.
        max_hz: f64,
        /// The control period, s.
        dt_s: f64,
    },
    /// No force noise level places the slowest observer pole at the bandwidth.
    #[error(
        "no Kalman gain reaches an observer bandwidth of {bandwidth_hz} Hz (last Riccati error: {last:?})"
    )]
    GainNotFound {
        /// The bandwidth asked for, Hz.
        bandwidth_hz: f64,
        /// The last Riccati solver error met during the search, if any.
        last: Option<LqrError>,
    },
}

/// The observer's estimate of both horizontal axes (index 0 = x, 1 = y).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ObserverEstimate {
    /// CoM position, m.
    pub com_m: [f64; 2],
    /// CoM velocity, m/s.
    pub com_vel_m_s: [f64; 2],
    /// External horizontal force on the CoM, N (zero when the observer is disabled).
    pub force_n: [f64; 2],
}

/// The CoP/ZMP shift that cancels a horizontal force `force_n` at equilibrium, m:
/// `c̈ = ω²(c − p) + f/m = 0 ⇒ p = c + f/(mω²)`. Sign: a force pushing the CoM in +x is cancelled
/// by moving the CoP in +x, ahead of the CoM, so that gravity's moment pulls back; add the result
/// to the ZMP command. allocates: no, blocks: no.
pub fn zmp_offset_for_force(force_n: f64, mass_kg: f64, omega_per_s: f64) -> f64 {
    force_n / (mass_kg * omega_per_s * omega_per_s)
}

/// Exact zero-order-hold discretisation `(A, B)` of the force-augmented LIPM `[c, ċ, f]` for
/// period `dt_s` (the matrices in the module documentation). allocates: no, blocks: no.
pub fn discretise_augmented(
    omega_per_s: f64,
    mass_kg: f64,
    dt_s: f64,
) -> (Matrix3<f64>, Vector3<f64>) {
    let w = omega_per_s;
    let (ch, sh) = ((w * dt_s).cosh(), (w * dt_s).sinh());
    let mw2 = mass_kg * w * w;
    #[rustfmt::skip]
    let a = Matrix3::new(
        ch,     sh / w, (ch - 1.0) / mw2,
        w * sh, ch,     sh / (mass_kg * w),
        0.0,    0.0,    1.0,
    );
    (a, Vector3::new(1.0 - ch, -w * sh, 0.0))
}

fn spectral_radius(m: &Matrix3<f64>) -> f64 {
    m.complex_eigenvalues()
        .iter()
        .map(|e| e.norm())
        .fold(0.0, f64::max)
}

/// The scaled design problem: states in units of the position noise (`c/σ`, `ċ·T/σ`,
/// `f·T²/(mσ)`), so that the Riccati matrices are O(1) whatever the period and mass.
struct Design {
    a_s: Matrix3<f64>,
    scale: Vector3<f64>,
}

impl Design {
    /// Kalman gain (scaled) for force process noise `q_s` (scaled units) per step.
    fn gain(&self, q_s: f64) -> Result<Vector3<f64>, LqrError> {
        let c_t = Vector3::new(1.0, 0.0, 0.0);
        let w = Matrix3::from_diagonal(&Vector3::new(0.0, 0.0, q_s));
        let (p, _) = solve_dare(&self.a_s.transpose(), &c_t, &w, &Matrix1::new(1.0))?;
        let l = p.column(0) / (p[(0, 0)] + 1.0);
        Ok(l.into_owned())
    }

    fn error_dynamics(&self, l_s: &Vector3<f64>) -> Matrix3<f64> {
        let c = Vector3::new(1.0, 0.0, 0.0).transpose();
        (Matrix3::identity() - l_s * c) * self.a_s
    }

    /// Spectral radius of the error dynamics for `q_s`, 1 (too slow) when there is no solution.
    fn radius(&self, q_s: f64) -> (f64, Option<LqrError>) {
        match self.gain(q_s) {
            Ok(l) => (spectral_radius(&self.error_dynamics(&l)), None),
            Err(e) => (1.0, Some(e)),
        }
    }
}

/// Steady-state covariance of `e⁺ = F·e + l·n` with unit-variance white `n`, by doubling
/// (`Σ_{2k} = Σ_k + F^k Σ_k F^kᵀ`).
fn noise_covariance(f: &Matrix3<f64>, l: &Vector3<f64>) -> Matrix3<f64> {
    let mut sigma = l * l.transpose();
    let mut fk = *f;
    for _ in 0..64 {
        sigma += fk * sigma * fk.transpose();
        fk *= fk;
        if fk.norm() < 1e-16 {
            break;
        }
    }
    sigma
}

/// Force-augmented LIPM Kalman observer for both horizontal axes. Copy, no heap.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DisturbanceObserver {
    a: Matrix3<f64>,
    b: Vector3<f64>,
    l: Vector3<f64>,
    z: [Vector3<f64>; 2],
    enabled: bool,
    max_force_n: f64,
    process_noise_n2: f64,
    force_noise_std_n: f64,
    rejected_inputs: u64,
}

impl DisturbanceObserver {
    /// Designs the observer for a LIPM of frequency `omega_per_s` (1/s) and mass `mass_kg`
    /// sampled every `dt_s`; the state starts at rest at the origin with zero force (see
    /// [`Self::reset`]). Start-up only: solves about a hundred small Riccati equations.
    pub fn new(
        params: &ObserverParams,
        omega_per_s: f64,
        mass_kg: f64,
        dt_s: f64,
    ) -> Result<Self, ObserverError> {
        params.validate(&Fields::new("<observer parameters>", "observer"))?;
        for (what, value) in [
            ("omega_per_s", omega_per_s),
            ("mass_kg", mass_kg),
            ("dt_s", dt_s),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(ObserverError::NonPositiveModel { what, value });
            }
        }
        let bandwidth_hz = params.force_bandwidth_hz;
        let max_hz = MAX_BANDWIDTH_PERIOD_PRODUCT / dt_s;
        if bandwidth_hz > max_hz {
            return Err(ObserverError::BandwidthTooHigh {
                bandwidth_hz,
                max_hz,
                dt_s,
            });
        }
        let (a, b) = discretise_augmented(omega_per_s, mass_kg, dt_s);
        let sigma = params.position_noise_m;
        let scale = Vector3::new(sigma, sigma / dt_s, mass_kg * sigma / (dt_s * dt_s));
        let s = Matrix3::from_diagonal(&scale);
        let s_inv = Matrix3::from_diagonal(&scale.map(|v| 1.0 / v));
        let design = Design {
            a_s: s_inv * a * s,
            scale,
        };
        let target = (-2.0 * std::f64::consts::PI * bandwidth_hz * dt_s).exp();
        let not_found = |last| ObserverError::GainNotFound { bandwidth_hz, last };

        // The radius falls as the force noise grows, until the poles near the ZOH sampling zero
        // take over: take the first decade (from the slow side) that reaches the target, then
        // bisect inside it, which stays on the falling branch.
        let mut last = None;
        let mut lo = f64::NAN;
        let mut hi = f64::NAN;
        let mut prev = -40.0;
        for decade in -40..=10 {
            let x = f64::from(decade);
            let (r, e) = design.radius(10f64.powf(x));
            last = e.or(last);
            if r <= target {
                (lo, hi) = (prev, x);
                break;
            }
            prev = x;
        }
        if hi.is_nan() || lo == hi {
            return Err(not_found(last));
        }
        for _ in 0..60 {
            let mid = 0.5 * (lo + hi);
            let (r, e) = design.radius(10f64.powf(mid));
            last = e.or(last);
            if r <= target {
                hi = mid;
            } else {
                lo = mid;
            }
        }
        let q_s = 10f64.powf(hi);
        let l_s = design.gain(q_s).map_err(|e| not_found(Some(e)))?;
        let f_s = design.error_dynamics(&l_s);
        if (spectral_radius(&f_s) - target).abs() > 1e-6 {
            return Err(not_found(last));
        }
        let force_noise_std_n = design.scale[2] * noise_covariance(&f_s, &l_s)[(2, 2)].sqrt();
        // Back to SI: a correction of `l_s` scaled units per σ of innovation.
        let l = l_s.component_mul(&design.scale) / sigma;
        Ok(Self {
            a,
            b,
            l,
            z: [Vector3::zeros(); 2],
            enabled: params.enabled,
            max_force_n: params.max_force_n,
            process_noise_n2: q_s * design.scale[2] * design.scale[2],
            force_noise_std_n,
            rejected_inputs: 0,
        })
    }

    /// Sets the estimate of both axes to CoM `c_m` (m) moving at `c_dot_m_s` (m/s) with zero
    /// force. allocates: no, blocks: no.
    pub fn reset(&mut self, c_m: [f64; 2], c_dot_m_s: [f64; 2]) {
        for i in 0..2 {
            self.z[i] = Vector3::new(c_m[i], c_dot_m_s[i], 0.0);
        }
    }

    /// One tick: `measured_c_m` is the CoM measured now (m), `applied_zmp_m` the ZMP applied over
    /// the period that just ended (m). Predicts with the ZMP, corrects with the measurement and
    /// clamps the force to ±`max_force_n` (the clamp acts on the state, so one bad sample cannot
    /// leave a runaway estimate behind). An axis whose inputs are not finite keeps its estimate
    /// unchanged and counts in [`Self::rejected_inputs`]. allocates: no, blocks: no.
    pub fn update(&mut self, measured_c_m: [f64; 2], applied_zmp_m: [f64; 2]) -> ObserverEstimate {
        for i in 0..2 {
            let (y, p) = (measured_c_m[i], applied_zmp_m[i]);
            if !(y.is_finite() && p.is_finite()) {
                self.rejected_inputs += 1;
                continue;
            }
            let predicted = self.a * self.z[i] + self.b * p;
            let mut z = predicted + self.l * (y - predicted[0]);
            z[2] = z[2].clamp(-self.max_force_n, self.max_force_n);
            self.z[i] = z;
        }
        self.estimate()
    }

    /// The current estimate. allocates: no, blocks: no.
    pub fn estimate(&self) -> ObserverEstimate {
        let force = |i: usize| if self.enabled { self.z[i][2] } else { 0.0 };
        ObserverEstimate {
            com_m: [self.z[0][0], self.z[1][0]],
            com_vel_m_s: [self.z[0][1], self.z[1][1]],
            force_n: [force(0), force(1)],
        }
    }

    /// The Kalman gain `L` (per axis, SI units: 1, 1/s, N/m).
    pub fn gain(&self) -> Vector3<f64> {
        self.l
    }

    /// The discrete model `(A, B)` the observer predicts with.
    pub fn model(&self) -> (Matrix3<f64>, Vector3<f64>) {
        (self.a, self.b)
    }

    /// The estimation error dynamics `(I − L·C)·A` (`C = [1, 0, 0]`); its eigenvalues are those
    /// of the predictor form `A − A·L·C`.
    pub fn error_dynamics(&self) -> Matrix3<f64> {
        let c = Vector3::new(1.0, 0.0, 0.0).transpose();
        (Matrix3::identity() - self.l * c) * self.a
    }

    /// The force random-walk increment variance per period the gain was designed for, N².
    pub fn process_noise_n2(&self) -> f64 {
        self.process_noise_n2
    }

    /// Predicted standard deviation of the force estimate, N, under a constant force, caused by
    /// white position noise of `position_noise_m` alone.
    pub fn force_noise_std_n(&self) -> f64 {
        self.force_noise_std_n
    }

    /// Axis updates skipped because an input was not finite, since construction.
    pub fn rejected_inputs(&self) -> u64 {
        self.rejected_inputs
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    // The crate's only unit-test global allocator (the integration tests have their own).
    #[global_allocator]
    static GLOBAL: keel_alloc_counter::Counting = keel_alloc_counter::Counting;
    pub(crate) use keel_alloc_counter::counted;

    const DT: f64 = 1e-3;
    const MASS: f64 = 70.0;
    const SIGMA: f64 = 1e-4;

    fn w() -> f64 {
        (9.81f64 / 0.8).sqrt()
    }

    /// One RK4 step of `[c, ċ]` under `c̈ = ω²(c − p) + f/m`, written from the ODE alone.
    fn rk4(c: f64, v: f64, p: f64, f: f64, h: f64) -> (f64, f64) {
        let w2 = w() * w();
        let d = |c: f64, v: f64| (v, w2 * (c - p) + f / MASS);
        let (k1c, k1v) = d(c, v);
        let (k2c, k2v) = d(c + 0.5 * h * k1c, v + 0.5 * h * k1v);
        let (k3c, k3v) = d(c + 0.5 * h * k2c, v + 0.5 * h * k2v);
        let (k4c, k4v) = d(c + h * k3c, v + h * k3v);
        (
            c + h / 6.0 * (k1c + 2.0 * k2c + 2.0 * k3c + k4c),
            v + h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v),
        )
    }

    /// The simulated robot: one axis of the LIPM, integrated by RK4 in 10 substeps per tick.
    #[derive(Clone, Copy)]
    struct Plant {
        c: f64,
        v: f64,
    }

    impl Plant {
        fn tick(&mut self, p: f64, f: f64) {
            for _ in 0..10 {
                (self.c, self.v) = rk4(self.c, self.v, p, f, DT / 10.0);
            }
        }
    }

    /// Deterministic uniform noise of standard deviation `SIGMA` (a 64-bit LCG).
    struct Lcg(u64);

    impl Lcg {
        fn next(&mut self) -> f64 {
            self.0 = self
                .0
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            let u = (self.0 >> 11) as f64 / (1u64 << 53) as f64;
            (2.0 * u - 1.0) * SIGMA * 3f64.sqrt()
        }
    }

    /// The observer at 2 Hz, where these tests' settling and noise bands were set (the 4 Hz
    /// default settles faster and is noisier: see the noise test).
    fn observer() -> DisturbanceObserver {
        let params = ObserverParams {
            force_bandwidth_hz: 2.0,
            ..ObserverParams::default()
        };
        DisturbanceObserver::new(&params, w(), MASS, DT).unwrap()
    }

    /// PD on the ZMP: `c̈ = −kp·c − kd·ċ` without force (kp = 20 s⁻², kd = 9 s⁻¹).
    fn pd_zmp(c: f64, v: f64) -> f64 {
        c + (20.0 * c + 9.0 * v) / (w() * w())
    }

    struct Run {
        t: Vec<f64>,
        truth: Vec<[f64; 4]>, // c, ċ, f, p (the ZMP applied over the tick ending here)
        est: Vec<ObserverEstimate>,
    }

    /// Closed loop on the x axis: plant, noisy measurement, observer, PD on the estimate (plus
    /// the force compensation when `compensate`). The y axis sees no force and stays at rest.
    fn closed_loop(
        obs: &mut DisturbanceObserver,
        force: impl Fn(f64) -> f64,
        compensate: bool,
        seconds: f64,
    ) -> Run {
        let mut plant = Plant { c: 0.0, v: 0.0 };
        let mut noise = Lcg(7);
        let mut p = 0.0;
        let mut run = Run {
            t: vec![],
            truth: vec![],
            est: vec![],
        };
        let n = (seconds / DT).round() as usize;
        for k in 1..=n {
            let t_start = (k - 1) as f64 * DT;
            let f = force(t_start);
            plant.tick(p, f);
            let y = plant.c + noise.next();
            let e = obs.update([y, noise.next()], [p, 0.0]);
            run.t.push(k as f64 * DT);
            run.truth.push([plant.c, plant.v, f, p]);
            run.est.push(e);
            p = pd_zmp(e.com_m[0], e.com_vel_m_s[0]);
            if compensate {
                p += zmp_offset_for_force(e.force_n[0], MASS, w());
            }
        }
        run
    }

    /// The first time after which `|x(t) − target| ≤ tol` for good.
    fn settling_time(t: &[f64], x: impl Fn(usize) -> f64, target: f64, tol: f64) -> f64 {
        let last_out = (0..t.len()).rev().find(|&k| (x(k) - target).abs() > tol);
        last_out.map_or(0.0, |k| t[k])
    }

    #[test]
    fn augmented_zoh_agrees_with_independent_rk4_integration() {
        // A coarse period too: an approximate discretisation (Euler) fails there visibly.
        for dt in [1e-3, 0.05, 0.3] {
            let (a, b) = discretise_augmented(w(), MASS, dt);
            for (c, v, f, p) in [
                (0.01, -0.2, 25.0, 0.03),
                (-0.05, 0.1, -60.0, -0.02),
                (0.0, 0.0, 20.0, 0.0),
            ] {
                let z = a * Vector3::new(c, v, f) + b * p;
                let (mut rc, mut rv) = (c, v);
                let n = 20_000;
                for _ in 0..n {
                    (rc, rv) = rk4(rc, rv, p, f, dt / n as f64);
                }
                assert!(
                    (z[0] - rc).abs() < 1e-12 && (z[1] - rv).abs() < 1e-11,
                    "dt {dt}: {z} vs ({rc}, {rv})"
                );
                assert_eq!(z[2], f, "the force is held");
            }
        }
    }

    #[test]
    fn zmp_offset_cancels_the_force_at_equilibrium() {
        let (c, f) = (0.01, 20.0);
        let p = c + zmp_offset_for_force(f, MASS, w());
        // Hand value: 20 / (70 · 9.81/0.8) = 0.0233 m, ahead of the CoM for a +x push.
        assert!((p - c - 20.0 / (70.0 * 9.81 / 0.8)).abs() < 1e-15);
        assert!(p > c);
        let c_ddot = w() * w() * (c - p) + f / MASS;
        assert!(c_ddot.abs() < 1e-12, "{c_ddot}");
    }

    #[test]
    fn kalman_gain_agrees_with_a_long_horizon_covariance_recursion() {
        // The textbook Kalman covariance recursion, in SI units, with the force noise the design
        // chose: it does not use the doubling solver, the scaling or the dual substitution.
        let obs = observer();
        let (a, _) = obs.model();
        let c = Vector3::new(1.0, 0.0, 0.0);
        let w_f = Matrix3::from_diagonal(&Vector3::new(0.0, 0.0, obs.process_noise_n2()));
        let r = SIGMA * SIGMA;
        let mut p = Matrix3::from_diagonal(&Vector3::new(1e-4, 1e-2, 1e2));
        let mut l = Vector3::zeros();
        for _ in 0..100_000 {
            l = p * c / (c.dot(&(p * c)) + r);
            let posterior = (Matrix3::identity() - l * c.transpose()) * p;
            p = a * posterior * a.transpose() + w_f;
            p = (p + p.transpose()) * 0.5;
        }
        let g = obs.gain();
        for i in 0..3 {
            assert!(
                (g[i] - l[i]).abs() < 1e-6 * l[i].abs(),
                "L[{i}] {} vs {}",
                g[i],
                l[i]
            );
        }
    }

    #[test]
    fn observer_is_stable_with_its_slowest_pole_at_the_force_bandwidth() {
        for hz in [0.5, 2.0, 10.0] {
            let params = ObserverParams {
                force_bandwidth_hz: hz,
                ..ObserverParams::default()
            };
            let obs = DisturbanceObserver::new(&params, w(), MASS, DT).unwrap();
            let rho = spectral_radius(&obs.error_dynamics());
            assert!(rho < 1.0, "{hz} Hz: spectral radius {rho}");
            let target = (-2.0 * std::f64::consts::PI * hz * DT).exp();
            assert!((rho - target).abs() < 1e-6, "{hz} Hz: {rho} vs {target}");
        }
        // The model itself is unstable (e^{ωT} > 1) with a marginal force mode.
        let (a, _) = observer().model();
        assert!(spectral_radius(&a) > 1.0);
    }

    #[test]
    fn a_20_n_step_force_is_estimated_within_2_n_in_under_1_s() {
        let mut obs = observer();
        let run = closed_loop(&mut obs, |t| if t >= 0.5 { 20.0 } else { 0.0 }, false, 3.0);
        let t_settle = settling_time(&run.t, |k| run.est[k].force_n[0], 20.0, 2.0) - 0.5;
        assert!(t_settle < 1.0, "settled {t_settle} s after the step");
        eprintln!("20 N step: force estimate within 2 N {t_settle:.3} s after the step");
        // Converged, the velocity estimate tracks and the force estimate is 20 N on average.
        let settled = (2000..3000).map(|k| (run.est[k], run.truth[k]));
        let (mut v_err, mut f_sum) = (0.0f64, 0.0);
        for (e, tr) in settled {
            v_err = v_err.max((e.com_vel_m_s[0] - tr[1]).abs());
            f_sum += e.force_n[0];
        }
        let f_mean = f_sum / 1000.0;
        assert!(v_err < 2e-3, "velocity error {v_err} m/s");
        assert!((f_mean - 20.0).abs() < 0.2, "mean force {f_mean} N");
        eprintln!("20 N step: max |ċ̂ − ċ| {v_err:.2e} m/s, mean f̂ {f_mean:.3} N");
        // The unforced axis sees no force.
        let fy = run
            .est
            .iter()
            .map(|e| e.force_n[1].abs())
            .fold(0.0, f64::max);
        assert!(fy < 2.0, "y force {fy} N");
    }

    #[test]
    fn feeding_the_estimate_forward_returns_the_com_to_the_reference() {
        let step = |t: f64| if t >= 0.5 { 20.0 } else { 0.0 };
        let pd = closed_loop(&mut observer(), step, false, 4.0);
        let fed = closed_loop(&mut observer(), step, true, 4.0);
        let (c_pd, c_fed) = (pd.truth[3999][0], fed.truth[3999][0]);
        // PD alone leaves f/(m·kp) = 14.3 mm; the compensated loop removes it.
        assert!((c_pd - 20.0 / (MASS * 20.0)).abs() < 1e-3, "{c_pd}");
        assert!(c_fed.abs() < 1e-3, "{c_fed}");
    }

    #[test]
    fn without_force_the_estimate_stays_near_zero_at_the_predicted_noise() {
        let mut obs = observer();
        let run = closed_loop(&mut obs, |_| 0.0, false, 5.0);
        let f: Vec<f64> = run.est[1000..].iter().map(|e| e.force_n[0]).collect();
        let mean = f.iter().sum::<f64>() / f.len() as f64;
        let std = (f.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / f.len() as f64).sqrt();
        let peak = f.iter().map(|x| x.abs()).fold(0.0, f64::max);
        let predicted = obs.force_noise_std_n();
        eprintln!(
            "no force: f̂ mean {mean:.3} N, std {std:.3} N (predicted {predicted:.3}), peak {peak:.3} N"
        );
        assert!(mean.abs() < 0.3, "{mean}");
        assert!(peak < 3.0, "{peak}");
        assert!((std / predicted - 1.0).abs() < 0.3, "{std} vs {predicted}");
        // The default bandwidth: noisier, still as predicted.
        let mut obs = DisturbanceObserver::new(&ObserverParams::default(), w(), MASS, DT).unwrap();
        let run = closed_loop(&mut obs, |_| 0.0, false, 5.0);
        let f: Vec<f64> = run.est[1000..].iter().map(|e| e.force_n[0]).collect();
        let std_default = (f.iter().map(|x| x * x).sum::<f64>() / f.len() as f64).sqrt();
        let predicted_default = obs.force_noise_std_n();
        eprintln!(
            "no force, default bandwidth: f̂ rms {std_default:.3} N (predicted {predicted_default:.3})"
        );
        assert!(std_default > std, "{std_default} vs {std}");
        assert!(
            (std_default / predicted_default - 1.0).abs() < 0.3,
            "{std_default} vs {predicted_default}"
        );
    }

    #[test]
    fn momentum_change_equals_the_impulse_of_modelled_force_plus_estimate() {
        let mut obs = observer();
        let run = closed_loop(&mut obs, |t| if t >= 0.5 { 20.0 } else { 0.0 }, false, 3.0);
        let w2 = w() * w();
        // Window 2 s … 3 s: converged. Trapezoidal rule on c, the ZMP is held per tick.
        let (k0, k1) = (1999, 2999);
        let measured = MASS * (run.truth[k1][1] - run.truth[k0][1]);
        let (mut modelled, mut with_estimate) = (0.0, 0.0);
        for k in k0 + 1..=k1 {
            let (c0, c1, p) = (run.truth[k - 1][0], run.truth[k][0], run.truth[k][3]);
            let gravity = MASS * w2 * (0.5 * (c0 + c1) - p) * DT;
            let f_hat = 0.5 * (run.est[k - 1].force_n[0] + run.est[k].force_n[0]) * DT;
            modelled += gravity;
            with_estimate += gravity + f_hat;
        }
        eprintln!(
            "momentum over 1 s: measured {measured:.4} N·s, model + estimate {with_estimate:.4}, model alone {modelled:.4}"
        );
        assert!(
            (measured - with_estimate).abs() < 0.2,
            "{measured} vs {with_estimate}"
        );
        // Integrating the model alone (no observer) misses the 20 N·s of the push.
        assert!(
            (measured - modelled - 20.0).abs() < 0.2,
            "{measured} vs {modelled}"
        );
    }

    #[test]
    fn reset_sets_the_state_and_clears_the_force() {
        let mut obs = observer();
        closed_loop(&mut obs, |_| 30.0, false, 2.0);
        assert!(obs.estimate().force_n[0] > 25.0);
        obs.reset([0.02, -0.01], [0.1, 0.0]);
        assert_eq!(
            obs.estimate(),
            ObserverEstimate {
                com_m: [0.02, -0.01],
                com_vel_m_s: [0.1, 0.0],
                force_n: [0.0, 0.0],
            }
        );
        // After the reset the estimate follows the new motion without a kick from the old force:
        // x is held at its capture point (it comes to rest there), y stands still.
        let mut plant = [Plant { c: 0.02, v: 0.1 }, Plant { c: -0.01, v: 0.0 }];
        let p = [0.02 + 0.1 / w(), -0.01];
        let (mut f_peak, mut c_err): (f64, f64) = (0.0, 0.0);
        for _ in 0..500 {
            for (pl, &p) in plant.iter_mut().zip(&p) {
                pl.tick(p, 0.0);
            }
            let e = obs.update([plant[0].c, plant[1].c], p);
            f_peak = f_peak.max(e.force_n[0].abs()).max(e.force_n[1].abs());
            c_err = c_err.max((e.com_m[0] - plant[0].c).abs());
        }
        assert!(f_peak < 0.1, "force estimate after reset {f_peak} N");
        assert!(c_err < 1e-6, "{c_err} m");
    }

    #[test]
    fn the_force_estimate_is_clamped_to_the_configured_bound() {
        let mut obs = observer();
        let run = closed_loop(&mut obs, |_| 500.0, true, 2.0);
        let peak = run.est.iter().map(|e| e.force_n[0]).fold(0.0, f64::max);
        assert_eq!(peak, 200.0);
    }

    #[test]
    fn a_disabled_observer_reports_no_force_but_still_tracks_the_com() {
        let params = ObserverParams {
            enabled: false,
            ..ObserverParams::default()
        };
        let mut obs = DisturbanceObserver::new(&params, w(), MASS, DT).unwrap();
        let run = closed_loop(&mut obs, |_| 20.0, false, 2.0);
        let last = run.est[1999];
        assert_eq!(last.force_n, [0.0, 0.0]);
        assert!((last.com_m[0] - run.truth[1999][0]).abs() < 5e-4);
    }

    #[test]
    fn non_finite_inputs_leave_the_estimate_unchanged() {
        let mut obs = observer();
        obs.reset([0.01, 0.0], [0.0, 0.0]);
        let before = obs.estimate();
        let after = obs.update([f64::NAN, 0.0], [0.0, f64::INFINITY]);
        assert_eq!(before, after);
        assert_eq!(obs.rejected_inputs(), 2);
        let e = obs.update([0.01, 0.0], [0.01, 0.0]);
        assert!(e.com_m.iter().chain(&e.force_n).all(|v| v.is_finite()));
    }

    #[test]
    fn parameters_are_validated_naming_the_field() {
        let ok = ObserverParams::default();
        let f = Fields::new("t", "observer");
        assert_eq!(ok.validate(&f), Ok(()));
        for (field, params) in [
            (
                "force_bandwidth_hz",
                ObserverParams {
                    force_bandwidth_hz: 0.0,
                    ..ok.clone()
                },
            ),
            (
                "position_noise_m",
                ObserverParams {
                    position_noise_m: f64::NAN,
                    ..ok.clone()
                },
            ),
            (
                "max_force_n",
                ObserverParams {
                    max_force_n: -1.0,
                    ..ok.clone()
                },
            ),
        ] {
            let e = params.validate(&f).unwrap_err();
            assert_eq!(e.field, format!("observer.{field}"));
            assert!(e.message.contains("positive"), "{e}");
            let e = DisturbanceObserver::new(&params, w(), MASS, DT).unwrap_err();
            assert!(e.to_string().contains(field), "{e}");
        }
        assert!(matches!(
            DisturbanceObserver::new(&ok, w(), 0.0, DT),
            Err(ObserverError::NonPositiveModel {
                what: "mass_kg",
                ..
            })
        ));
        assert!(matches!(
            DisturbanceObserver::new(&ok, f64::NAN, MASS, DT),
            Err(ObserverError::NonPositiveModel {
                what: "omega_per_s",
                ..
            })
        ));
        assert!(matches!(
            DisturbanceObserver::new(&ok, w(), MASS, -DT),
            Err(ObserverError::NonPositiveModel { what: "dt_s", .. })
        ));
        let fast = ObserverParams {
            force_bandwidth_hz: 80.0,
            ..ok.clone()
        };
        let e = DisturbanceObserver::new(&fast, w(), MASS, DT).unwrap_err();
        assert!(matches!(e, ObserverError::BandwidthTooHigh { .. }), "{e:?}");
        assert!(e.to_string().contains("force_bandwidth_hz"), "{e}");
    }

    #[test]
    fn params_parse_with_defaults_and_reject_unknown_fields() {
        let p: ObserverParams = toml::from_str("").unwrap();
        assert_eq!(p, ObserverParams::default());
        assert!(p.enabled);
        assert_eq!(
            (p.force_bandwidth_hz, p.position_noise_m, p.max_force_n),
            (4.0, 1e-4, 200.0)
        );
        let p: ObserverParams = toml::from_str("force_bandwidth_hz = 5.0").unwrap();
        assert_eq!(p.force_bandwidth_hz, 5.0);
        let e = toml::from_str::<ObserverParams>("bandwidth = 5.0").unwrap_err();
        assert!(e.to_string().contains("bandwidth"), "{e}");
    }

    #[test]
    fn counting_allocator_sees_an_allocation() {
        // Guards the guard: if counting were broken, the zero below would mean nothing.
        let (_, n) = counted(|| std::hint::black_box(vec![1u8; 16]));
        assert!(n >= 1, "{n}");
    }

    #[test]
    fn ten_thousand_updates_allocate_nothing() {
        let mut obs = observer();
        let mut noise = Lcg(3);
        let (sum, n) = counted(|| {
            let mut sum = 0.0;
            for k in 0..10_000 {
                let y = 1e-3 * (k as f64 * 1e-3).sin();
                let e = obs.update([y + noise.next(), noise.next()], [0.0, f64::NAN]);
                sum += e.force_n[0] + obs.estimate().com_m[0];
            }
            sum
        });
        std::hint::black_box(sum);
        assert_eq!(n, 0, "{n} allocations in 10 000 updates");
    }
}
