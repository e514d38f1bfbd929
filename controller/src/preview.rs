//! Kajita's preview control of the ZMP (Kajita et al. 2003, "Biped walking pattern generation
//! by using preview control of zero-moment point"): a CoM trajectory whose cart-table ZMP
//! follows a reference known over the next [`PreviewParams::preview_s`], the baseline walking
//! planner (`[controller.walking] planner = "preview"`, docs/walking.md).
//!
//! **Design.** Per axis the plant is the cart-table model ([`CartTable`]) sampled every
//! [`PreviewParams::sample_s`]: `x⁺ = A·x + B·u` (u the CoM jerk), ZMP `p = C·x` with
//! `C = [1, 0, −h/g]`. The servo minimises `Σ Q_e·e(k)² + R·Δu(k)²`, `e = p − p_ref`, over the
//! incremental system `x̃ = [e; Δx]`, `Ã = [[1, CA], [0, A]]`, `B̃ = [CB; B]` (Katayama's
//! augmented form). With `P̃` the stabilising solution of its discrete Riccati equation (by
//! the plain recursion, `riccati`) and `S = R + B̃ᵀP̃B̃`:
//!
//! - `G_i = S⁻¹B̃ᵀP̃Ĩ`, `Ĩ = [1, 0, 0, 0]ᵀ` (integral gain),
//! - `G_x = S⁻¹B̃ᵀP̃F̃`, `F̃ = [CA; A]` (state gain),
//! - `G_p(1) = −G_i`, `G_p(j) = S⁻¹B̃ᵀX̃(j−1)` with `X̃(1) = −A_cᵀP̃Ĩ`, `X̃(j) = A_cᵀX̃(j−1)` and
//!   `A_c = Ã − B̃S⁻¹B̃ᵀP̃Ã` (preview gains),
//!
//! and the law is `u(k) = −G_i·Σ_{i≤k} e(i) − G_x·x(k) − Σ_{j=1..N} G_p(j)·p_ref(k+j)`.
//!
//! [`PreviewGains::design`] allocates (the `N` preview gains) and belongs at start-up; a step
//! ([`PreviewAxis::step`]) is `N + 4` multiply-adds. allocates: no, blocks: no.

use crate::cart_table::CartTable;
use crate::lqr::LqrError;
use keel_robot::ConfigError;
use keel_robot::check::Fields;
use nalgebra::{Matrix4, SMatrix, Vector3, Vector4};

/// The `[controller.walking.preview]` section.
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PreviewParams {
    /// Sampling period of the preview servo, s. Default 0.005 (Kajita's).
    pub sample_s: f64,
    /// How far ahead the ZMP reference is previewed, s. Default 1.6: the preview gains have
    /// decayed to under 1 % of the first one by then (test
    /// `preview_gains_decay_within_the_default_preview`).
    pub preview_s: f64,
    /// Weight of the squared ZMP error `Q_e`, 1/m². Default 1.
    pub weight_zmp_error: f64,
    /// Weight of the squared jerk increment `R`, 1/(m/s³)². Default 1e-6.
    pub weight_jerk: f64,
}

impl Default for PreviewParams {
    fn default() -> Self {
        Self {
            sample_s: 0.005,
            preview_s: 1.6,
            weight_zmp_error: 1.0,
            weight_jerk: 1e-6,
        }
    }
}

/// Most preview samples ([`PreviewParams::preview_s`] over [`PreviewParams::sample_s`]).
pub const MAX_PREVIEW_SAMPLES: usize = 2000;

impl PreviewParams {
    /// Checks the ranges; errors name the field within `f`'s section.
    pub fn validate(&self, f: &Fields) -> Result<(), ConfigError> {
        f.within("sample_s", self.sample_s, 1e-3, 0.05, "s")?;
        f.within("preview_s", self.preview_s, 0.1, 5.0, "s")?;
        if self.samples() > MAX_PREVIEW_SAMPLES {
            return Err(f.error(
                "preview_s",
                format!(
                    "preview_s / sample_s must be at most {MAX_PREVIEW_SAMPLES} samples, got {}",
                    self.samples()
                ),
            ));
        }
        f.positive("weight_zmp_error", self.weight_zmp_error)?;
        f.positive("weight_jerk", self.weight_jerk)?;
        Ok(())
    }

    /// Preview samples `N`.
    pub fn samples(&self) -> usize {
        (self.preview_s / self.sample_s).round().max(1.0) as usize
    }
}

/// The preview servo's gains for one cart-table model (both axes use the same).
#[derive(Debug, Clone, PartialEq)]
pub struct PreviewGains {
    /// The model sampled every [`PreviewParams::sample_s`].
    pub model: CartTable,
    /// `G_i`, m/s³ per m·sample.
    pub integral: f64,
    /// `G_x` on `[c, ċ, c̈]`.
    pub state: [f64; 3],
    /// `G_p(j)`, `j = 1..=N` (index `j − 1`).
    pub preview: Vec<f64>,
    /// The Riccati solution `P̃` of the augmented system.
    pub riccati: Matrix4<f64>,
}

/// The augmented system `(Ã, B̃, F̃)` and the output row `C` of `model`.
pub(crate) fn augmented(
    model: &CartTable,
) -> (Matrix4<f64>, Vector4<f64>, SMatrix<f64, 4, 3>, [f64; 3]) {
    let c = [1.0, 0.0, -model.height_m / model.gravity_m_s2];
    let (a, b) = (&model.a, &model.b);
    let ca = [0, 1, 2].map(|col| (0..3).map(|i| c[i] * a[(i, col)]).sum::<f64>());
    let cb: f64 = (0..3).map(|i| c[i] * b[i]).sum();
    let mut at = Matrix4::zeros();
    let mut f = SMatrix::<f64, 4, 3>::zeros();
    at[(0, 0)] = 1.0;
    for col in 0..3 {
        at[(0, col + 1)] = ca[col];
        f[(0, col)] = ca[col];
        for row in 0..3 {
            at[(row + 1, col + 1)] = a[(row, col)];
            f[(row + 1, col)] = a[(row, col)];
        }
    }
    let bt = Vector4::new(cb, b[0], b[1], b[2]);
    (at, bt, f, c)
}

/// Most iterations of the Riccati recursion (it settles in about 1 200 with the defaults).
const MAX_RICCATI_ITERATIONS: usize = 200_000;

/// The stabilising solution of the augmented system's Riccati equation by the plain recursion
/// `P ← Q + ÃᵀPÃ − ÃᵀPB̃·S⁻¹·B̃ᵀPÃ` from `P = Q` until it stops changing. (The doubling solver
/// of [`crate::lqr`] loses accuracy here: with `R = 1e-6` its answer leaves a residual of about
/// 1e-3 of `P` and gains 6 % off; the recursion's residual is 1e-12 of `P`.)
fn riccati(
    model: &CartTable,
    weight_zmp_error: f64,
    weight_jerk: f64,
) -> Result<Matrix4<f64>, LqrError> {
    let (at, bt, _, _) = augmented(model);
    let mut q = Matrix4::zeros();
    q[(0, 0)] = weight_zmp_error;
    let mut p = q;
    for _ in 0..MAX_RICCATI_ITERATIONS {
        let btp = bt.transpose() * p;
        let s = weight_jerk + (btp * bt)[0];
        let next = q + at.transpose() * p * at - (at.transpose() * p * bt) * (btp * at) / s;
        let next = (next + next.transpose()) * 0.5;
        if !next.iter().all(|v| v.is_finite()) {
            return Err(LqrError::NonFinite);
        }
        let change = (next - p).norm();
        p = next;
        if change <= 1e-14 * p.norm() {
            return Ok(p);
        }
    }
    Err(LqrError::NotConverged {
        iterations: MAX_RICCATI_ITERATIONS,
    })
}

impl PreviewGains {
    /// Designs the servo for `model` with weights `Q_e` = `weight_zmp_error`, `R` =
    /// `weight_jerk` and `samples` preview gains. Allocates; call it at start-up.
    pub fn design(
        model: CartTable,
        weight_zmp_error: f64,
        weight_jerk: f64,
        samples: usize,
    ) -> Result<Self, LqrError> {
        let p = riccati(&model, weight_zmp_error, weight_jerk)?;
        Ok(Self::from_riccati(model, p, weight_jerk, samples))
    }

    /// The gains that the Riccati solution `p` of `model`'s augmented system gives.
    pub(crate) fn from_riccati(
        model: CartTable,
        p: Matrix4<f64>,
        weight_jerk: f64,
        samples: usize,
    ) -> Self {
        let (at, bt, ft, _) = augmented(&model);
        let btp = bt.transpose() * p;
        let s = weight_jerk + (btp * bt)[0];
        let integral = btp[0] / s;
        let gx = btp * ft / s;
        let ac = at - bt * (btp * at) / s;
        let mut preview = vec![0.0; samples];
        preview[0] = -integral;
        let mut x = -(ac.transpose() * p.column(0));
        for g in preview.iter_mut().skip(1) {
            *g = (bt.transpose() * x)[0] / s;
            x = ac.transpose() * x;
        }
        Self {
            model,
            integral,
            state: [gx[0], gx[1], gx[2]],
            preview,
            riccati: p,
        }
    }

    /// ZMP of state `x` (cart-table output, no external force), m.
    pub fn zmp(&self, x: &[f64; 3]) -> f64 {
        self.model.zmp(&Vector3::from(*x), 0.0)
    }
}

/// One axis of the servo: the planned CoM state and the summed ZMP error.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PreviewAxis {
    /// `[c, ċ, c̈]`, m, m/s, m/s².
    pub state: [f64; 3],
    /// `Σ e(i)`, m (one sample each).
    pub error_sum_m: f64,
    /// The jerk of the last step, m/s³.
    pub jerk_m_s3: f64,
}

impl PreviewAxis {
    /// An axis at `state` with no error summed.
    pub fn at(state: [f64; 3]) -> Self {
        Self {
            state,
            error_sum_m: 0.0,
            jerk_m_s3: 0.0,
        }
    }

    /// An axis at `state` whose first jerk is zero: the error sum is set to what holds
    /// `u(0) = 0` against the reference ahead (`p_ref_now_m`, `future` as in
    /// [`Self::plan_jerk`]), so a servo started in mid-motion does not kick the ZMP. Without
    /// it, a walk's first footsteps arriving in the preview all at once would swing the planned
    /// ZMP by centimetres in the first sample (test
    /// `a_bumpless_start_keeps_the_zmp_on_the_reference_from_the_first_sample`).
    /// allocates: no.
    pub fn bumpless(
        gains: &PreviewGains,
        state: [f64; 3],
        p_ref_now_m: f64,
        future: &[f64],
    ) -> Self {
        let mut axis = Self::at(state);
        let free = axis.plan_jerk(gains, p_ref_now_m, future);
        // u = −G_i·Σe + (the rest): shift Σe by u/G_i to make it zero.
        axis.error_sum_m += free / gains.integral;
        axis.jerk_m_s3 = 0.0;
        // plan_jerk adds e(0) again when the first sample is planned.
        axis.error_sum_m -= gains.zmp(&state) - p_ref_now_m;
        axis
    }

    /// One sample: [`Self::plan_jerk`], then [`Self::advance`]; returns `u(k)`.
    /// allocates: no, blocks: no.
    pub fn step(&mut self, gains: &PreviewGains, p_ref_now_m: f64, future: &[f64]) -> f64 {
        let u = self.plan_jerk(gains, p_ref_now_m, future);
        self.advance(gains);
        u
    }

    /// Sums `e(k) = C·x(k) − p_ref(k)` and sets the jerk `u(k)` from `future`
    /// (`future[j − 1] = p_ref(k + j)`, as many as there are gains); returns it.
    /// allocates: no, blocks: no.
    pub fn plan_jerk(&mut self, gains: &PreviewGains, p_ref_now_m: f64, future: &[f64]) -> f64 {
        self.error_sum_m += gains.zmp(&self.state) - p_ref_now_m;
        let gx = &gains.state;
        let mut u = -gains.integral * self.error_sum_m
            - (gx[0] * self.state[0] + gx[1] * self.state[1] + gx[2] * self.state[2]);
        for (g, p) in gains.preview.iter().zip(future) {
            u -= g * p;
        }
        self.jerk_m_s3 = u;
        u
    }

    /// Advances the state by one period under the jerk set last. allocates: no.
    pub fn advance(&mut self, gains: &PreviewGains) {
        let next = gains.model.step(&Vector3::from(self.state), self.jerk_m_s3);
        self.state = [next[0], next[1], next[2]];
    }

    /// The planned state `tau_s` after the last step (held jerk, exact), `[c, ċ, c̈]`.
    /// allocates: no.
    pub fn sample(&self, tau_s: f64) -> [f64; 3] {
        let [c, v, a] = self.state;
        let j = self.jerk_m_s3;
        let t = tau_s.max(0.0);
        [
            c + v * t + a * t * t / 2.0 + j * t * t * t / 6.0,
            v + a * t + j * t * t / 2.0,
            a + j * t,
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const H: f64 = 0.8;
    const G: f64 = 9.81;

    fn gains() -> PreviewGains {
        let p = PreviewParams::default();
        let model = CartTable::new(H, G, p.sample_s).unwrap();
        PreviewGains::design(model, p.weight_zmp_error, p.weight_jerk, p.samples()).unwrap()
    }

    /// Runs the servo over `reference` (one value per sample, held after its end) from rest at
    /// `reference[0]`; returns the ZMP and the state per sample.
    fn run(g: &PreviewGains, reference: &[f64]) -> Vec<(f64, [f64; 3])> {
        run_from(g, reference, false)
    }

    /// [`run`], with a bumpless start or not.
    fn run_from(g: &PreviewGains, reference: &[f64], bumpless: bool) -> Vec<(f64, [f64; 3])> {
        let n = g.preview.len();
        let at = |k: usize| reference[k.min(reference.len() - 1)];
        let mut future = vec![0.0; n];
        for (j, f) in future.iter_mut().enumerate() {
            *f = at(j + 1);
        }
        let start = [reference[0], 0.0, 0.0];
        let mut axis = if bumpless {
            PreviewAxis::bumpless(g, start, at(0), &future)
        } else {
            PreviewAxis::at(start)
        };
        let mut out = Vec::new();
        for k in 0..reference.len() {
            out.push((g.zmp(&axis.state), axis.state));
            for (j, f) in future.iter_mut().enumerate() {
                *f = at(k + j + 1);
            }
            axis.step(g, at(k), &future);
        }
        out
    }

    #[test]
    fn the_riccati_solution_is_the_stabilising_one_and_the_gains_follow_from_it() {
        // The stabilising solution is the only P ⪰ 0 that solves the Riccati equation and
        // makes the closed loop stable: check both properties directly, then the gains against
        // their formulas written out in this test.
        let p = PreviewParams::default();
        let model = CartTable::new(H, G, p.sample_s).unwrap();
        let (at, bt, ft, _) = augmented(&model);
        let mut q = Matrix4::zeros();
        q[(0, 0)] = p.weight_zmp_error;
        let r = p.weight_jerk;
        let g = gains();
        let pk = g.riccati;
        let btp = bt.transpose() * pk;
        let s = r + (btp * bt)[0];
        let residual =
            (q + at.transpose() * pk * at - (at.transpose() * pk * bt) * (btp * at) / s - pk)
                .norm();
        assert!(residual < 1e-9 * pk.norm(), "residual {residual}, P {pk}");
        assert!(
            pk.symmetric_eigenvalues().min() >= -1e-9 * pk.norm(),
            "P ⪰ 0: {pk}"
        );
        let ac = at - bt * (btp * at) / s;
        let radius = ac
            .complex_eigenvalues()
            .iter()
            .map(|e| e.norm())
            .fold(0.0, f64::max);
        assert!(radius < 1.0, "closed loop spectral radius {radius}");
        // The gains: G_i = S⁻¹B̃ᵀP̃Ĩ, G_x = S⁻¹B̃ᵀP̃F̃, G_p(1) = −G_i, G_p(2) = −S⁻¹B̃ᵀA_cᵀP̃Ĩ.
        let rel = |a: f64, b: f64| (a - b).abs() / b.abs().max(1e-12);
        assert!(rel(g.integral, btp[0] / s) < 1e-12);
        let gx = btp * ft / s;
        for i in 0..3 {
            assert!(rel(g.state[i], gx[i]) < 1e-12, "G_x[{i}]");
        }
        assert_eq!(g.preview[0], -g.integral);
        let g2 = -(bt.transpose() * ac.transpose() * pk.column(0))[0] / s;
        assert!(rel(g.preview[1], g2) < 1e-12, "{} vs {g2}", g.preview[1]);
        // The doubling solver's answer for the same problem is measurably off (see `riccati`).
        let (sda, _) = crate::lqr::solve_dare(&at, &bt, &q, &nalgebra::Matrix1::new(r)).unwrap();
        let sda_btp = bt.transpose() * sda;
        let sda_residual = (q + at.transpose() * sda * at
            - (at.transpose() * sda * bt) * (sda_btp * at) / (r + (sda_btp * bt)[0])
            - sda)
            .norm();
        assert!(
            sda_residual > 1e3 * residual,
            "{sda_residual} vs {residual}"
        );
    }

    #[test]
    fn preview_gains_decay_within_the_default_preview() {
        let g = gains();
        let first = g.preview[0].abs();
        let last = g.preview.last().unwrap().abs();
        assert!(last < 0.01 * first, "G_p(N) {last} vs G_p(1) {first}");
    }

    #[test]
    fn a_step_of_the_zmp_reference_is_tracked_without_steady_state_error() {
        // 2 s at 0, then 0.1 m: the ZMP and the CoM settle on the new reference at rest.
        let g = gains();
        let mut reference = vec![0.0; 400];
        reference.extend(vec![0.1; 1200]);
        let out = run(&g, &reference);
        let (p_end, x_end) = out.last().unwrap();
        assert!((p_end - 0.1).abs() < 1e-5, "ZMP {p_end}");
        assert!((x_end[0] - 0.1).abs() < 1e-5, "CoM {x_end:?}");
        assert!(x_end[1].abs() < 1e-5, "CoM velocity {x_end:?}");
        // The preview starts moving the CoM before the step (it knows it is coming) ...
        let (_, x_before) = out[399];
        assert!(x_before[0] > 0.01, "{x_before:?}");
        // ... and the ZMP swings against it first (the cart must be pushed back to start).
        let min_p = out[..400].iter().map(|o| o.0).fold(f64::INFINITY, f64::min);
        assert!(min_p < -0.001, "{min_p}");
    }

    /// A walking ZMP reference per sample: the ankles alternate ±0.1 m sideways, 0.3 m forward
    /// per step, single support 0.64 s on each, double support 0.16 s ramping between them.
    fn walking_reference(dt: f64, steps: usize) -> (Vec<f64>, Vec<f64>) {
        let (t_ss, t_ds) = (0.64, 0.16);
        let foot = |i: usize| -> [f64; 2] {
            if i == 0 {
                [0.0, 0.0]
            } else {
                [0.3 * (i - 1) as f64, if i % 2 == 1 { 0.1 } else { -0.1 }]
            }
        };
        let (mut x, mut y) = (Vec::new(), Vec::new());
        let total = (steps as f64 + 1.0) * (t_ss + t_ds) + 2.0;
        let n = (total / dt) as usize;
        for k in 0..n {
            let t = k as f64 * dt;
            // 1 s standing between the feet, then step i's single support starts at
            // 1 + t_ds + (i − 1)(t_ss + t_ds).
            let s = ((t - 1.0) / (t_ss + t_ds)).floor();
            let p = if t < 1.0 {
                foot(0)
            } else {
                let i = (s as usize + 1).min(steps);
                let into = t - 1.0 - s * (t_ss + t_ds);
                let (a, b) = (foot(i - 1), foot(i));
                let r = if s as usize + 1 > steps {
                    1.0
                } else {
                    (into / t_ds).min(1.0)
                };
                [a[0] + (b[0] - a[0]) * r, a[1] + (b[1] - a[1]) * r]
            };
            x.push(p[0]);
            y.push(p[1]);
        }
        (x, y)
    }

    #[test]
    fn the_planned_com_produces_the_reference_zmp_through_the_cart_table_output() {
        let g = gains();
        let (rx, ry) = walking_reference(g.model.dt_s, 10);
        for (axis, reference) in [("x", &rx), ("y", &ry)] {
            let out = run_from(&g, reference, true);
            let err = out
                .iter()
                .zip(reference.iter())
                .map(|(o, r)| (o.0 - r).abs())
                .fold(0.0, f64::max);
            assert!(err < 0.01, "{axis}: largest ZMP error {err} m");
            // Independently of the servo's own output row: the ZMP of the LIPM acceleration
            // (the planned c̈ against ω²(c − p)) is the same point.
            let w2 = G / H;
            for (o, _) in out.iter().zip(reference.iter()).step_by(50) {
                let [c, _, a] = o.1;
                assert!((c - a / w2 - o.0).abs() < 1e-12);
            }
            // Without the preview (only the integral and state feedback) it is much worse: the
            // test can tell.
            let mut blind = g.clone();
            for p in blind.preview.iter_mut().skip(1) {
                *p = 0.0;
            }
            let out = run_from(&blind, reference, true);
            let blind_err = out
                .iter()
                .zip(reference.iter())
                .map(|(o, r)| (o.0 - r).abs())
                .fold(0.0, f64::max);
            assert!(blind_err > 3.0 * err, "{axis}: {blind_err} vs {err}");
        }
    }

    #[test]
    fn a_bumpless_start_keeps_the_zmp_on_the_reference_from_the_first_sample() {
        // Footsteps 1 s ahead at the start: started plainly, the first samples swing the ZMP
        // by centimetres; started bumpless, by millimetres.
        let g = gains();
        let (_, ry) = walking_reference(g.model.dt_s, 4);
        let first = |bumpless: bool| {
            run_from(&g, &ry, bumpless)[..40]
                .iter()
                .map(|o| o.0.abs())
                .fold(0.0, f64::max)
        };
        let (plain, bumpless) = (first(false), first(true));
        assert!(plain > 0.03, "{plain}");
        assert!(bumpless < 0.005, "{bumpless}");
    }

    #[test]
    fn sampling_between_steps_follows_the_held_jerk() {
        let g = gains();
        let mut axis = PreviewAxis::at([0.0, 0.2, 0.5]);
        axis.plan_jerk(&g, 0.0, &vec![0.05; g.preview.len()]);
        let s = axis.sample(0.0);
        assert_eq!(s, axis.state);
        let t = g.model.dt_s;
        let next = g.model.step(&Vector3::from(axis.state), axis.jerk_m_s3);
        let s = axis.sample(t);
        for i in 0..3 {
            assert!((s[i] - next[i]).abs() < 1e-12, "{s:?} vs {next:?}");
        }
    }

    #[test]
    fn bad_params_name_the_field() {
        let p = PreviewParams {
            preview_s: 0.0,
            ..Default::default()
        };
        let e = p
            .validate(&Fields::new("robot.toml", "controller.walking.preview"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("controller.walking.preview.preview_s"), "{e}");
    }
}
