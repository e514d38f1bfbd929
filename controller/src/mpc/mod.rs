//! ZMP model-predictive control on the cart-table model ([`crate::cart_table`]), after Wieber
//! (2006), with a support polygon and references per horizon step (docs/mpc-solver.md).
//!
//! **Problem.** Per axis the state is `[c, ċ, c̈]` and the input the CoM jerk, held over each of
//! the horizon's intervals. The first interval lasts one MPC period ([`MpcParams::rate_hz`]),
//! the others [`MpcParams::sample_s`]: the first interval is what the robot executes before
//! the next plan, so the plan that is tracked is one the optimiser chose for that duration
//! (with a 0.1 s first interval, re-planning every 10 ms from the measured ZMP lags the ZMP by
//! about a tenth of a second, and the closed loop swings through rest). The objective is
//! `Σₖ ½·sₖ·[w_j·j_k² + w_v·(ċ_{k+1} − v_ref,k)² + w_c·(c_{k+1} − c_ref,k)² +
//! w_z·(p_{k+1} − p_ref,k)²]` with `sₖ` the interval's length over `sample_s` (a quadrature of
//! the integral cost); the external force expected at each knot enters the ZMP output
//! `p = c − (c̈ − f/m)/ω²` there. At every knot `k = 1..N` the ZMP stays inside that step's
//! support polygon shrunk by [`MpcParams::zmp_margin_m`] (one row per edge, the axes coupled)
//! and the ground reaction inside the inner friction pyramid, `|m·c̈ − f| ≤ μ·m·g/√2` per
//! axis.
//!
//! **Solvers** ([`MpcSolver`]): the default is a dense dual active-set method
//! ([`active_set`], Goldfarb–Idnani) on the condensed problem (the jerks of both axes, `2N`
//! variables; the Hessian is fixed and factored once; rows of a step touch only the jerks up
//! to it), warm-started with the previous active set. It allocates nothing. The alternative is
//! clarabel 0.11 on the sparse problem (states as variables, dynamics as equality rows:
//! banded KKT; [`sparse`]), whose `solve()` allocates (its timers).
//!
//! **Allocation.** [`Mpc::new`] allocates. [`Mpc::solve`] allocates nothing with the
//! active-set solver (test `active_set_solve_allocates_nothing`); with clarabel one small block
//! per solve, and a rebuild (allocating) when the pattern of edge counts over the horizon
//! changes. The MPC runs on its own thread at [`MpcParams::rate_hz`] either way, and the tick
//! thread only reads its latest [`MpcPlan`] (a `Copy` value) through [`MpcPlan::sample`].
//!
//! **Per-knot data (walking).** Everything the problem knows about the future is in
//! [`MpcInput::steps`]: `steps[k]` (an [`MpcStep`]) applies at knot `k + 1`, at
//! [`MpcParams::knot_time_s`]`(k + 1)` after [`MpcInput::time_s`] (0.01 s, 0.11 s, 0.21 s, … with
//! the defaults); only the first [`MpcParams::horizon_steps`] entries are read. To plan through
//! a footstep sequence, for each `k` find the contact state at that time and set
//!
//! - `edges`/`edge_count`: that support polygon, counter-clockwise, not yet shrunk by the
//!   margin: [`halfplanes_of`] of the stance sole's corners in single support or of the hull of
//!   both soles in double support (any convex polygon of 3 to [`MAX_EDGES`] edges; each knot
//!   may have its own; `edge_count = 0` makes the plan invalid, so never leave a knot empty);
//! - `zmp_ref_m`: where the ZMP should be (the stance foot's centre in single support, moving
//!   between the feet in double support), plus `f/(m·ω²)` if a force is expected;
//! - `com_ref_m`, `velocity_ref_m_s`: the CoM's reference there (for walking, e.g. the ZMP
//!   reference smoothed, and the walking velocity);
//! - `external_force_n`: the horizontal force expected there, N (zero if none).
//!
//! The measured state goes in `com_m`, `com_vel_m_s`, `com_acc_m_s2` and `external_force_n`.
//! [`MpcInput::with_every_step`] builds the standing problem; the test
//! `a_double_single_double_support_sequence_keeps_each_predicted_zmp_in_its_own_polygon` (in
//! `tests.rs`) and [`ReferenceProblem::SupportChange`] build a double → single → double
//! sequence step by step. The active-set solver rewrites a knot's rows only when its normals
//! change and the clarabel solver is rebuilt only when the edge counts over the horizon
//! change, so a walking sequence costs little more than standing. The plan's
//! [`MpcPlan::sample`] gives the CoM position, velocity and acceleration at any time in the
//! horizon.

// Index loops mirror the QP's matrix formulas (rows k, columns j, several arrays at once).
#![allow(clippy::needless_range_loop)]

pub mod active_set;
pub mod sparse;
#[cfg(test)]
mod tests;

use crate::cart_table::CartTable;
use crate::lipm::LipmError;
use active_set::{ActiveSet, QpOutcome};
use clarabel::solver::SolverStatus;
use keel_daemon::RealtimeConfig;
use keel_robot::ConfigError;
use keel_robot::check::Fields;
use nalgebra::Vector3;

/// Longest horizon, steps: plans and inputs are fixed-size arrays of this capacity.
pub const MAX_HORIZON: usize = 64;
/// Most support-polygon edges per step (more are cut, conservatively: [`halfplanes_of`]).
pub const MAX_EDGES: usize = 8;
/// Friction rows per step: `+x, −x, +y, −y`.
const FRICTION_ROWS: usize = 4;
/// Row slots per step of the condensed problem: the polygon's edges (slots beyond its edge
/// count are not part of the problem), then the friction rows.
const SLOTS_PER_STEP: usize = MAX_EDGES + FRICTION_ROWS;

/// Which QP solver the MPC uses (`[controller.mpc] solver`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MpcSolver {
    /// Dense dual active-set (Goldfarb–Idnani) on the condensed problem, warm-started; no
    /// allocation (default; docs/mpc-solver.md for the measurements).
    #[default]
    ActiveSet,
    /// clarabel 0.11 (interior point) on the sparse problem; allocates in `solve()`.
    Clarabel,
}

impl MpcSolver {
    /// The config spelling.
    pub fn name(self) -> &'static str {
        match self {
            MpcSolver::ActiveSet => "active-set",
            MpcSolver::Clarabel => "clarabel",
        }
    }
}

/// MPC configuration, the `[mpc]` section. Defaults are documented per field.
///
/// The default weights were chosen for the reference robot standing (h = 0.8 m, g = 9.81 m/s²,
/// m = 70 kg) in the closed loop of the tests (exact LIPM, re-solved every 10 ms) and then in
/// the scenario suite (docs/mpc-solver.md): w_c/w_v (1/s²) sets how hard the CoM is pulled
/// back, w_z smooths the ZMP, and w_j only regularises.
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MpcParams {
    /// Rate at which the MPC thread re-solves, Hz; also sets the first interval of the
    /// horizon (one period, at most `sample_s`). Default 100.
    pub rate_hz: f64,
    /// Horizon length, intervals, `1..=MAX_HORIZON`. Default 16 (0.01 s + 15 × 0.1 s).
    pub horizon_steps: usize,
    /// Length of every interval after the first, s. Default 0.1.
    pub sample_s: f64,
    /// Shrink of the support polygon for the ZMP constraint, m. Default 0.02.
    pub zmp_margin_m: f64,
    /// Ground friction coefficient μ (inner pyramid `μ/√2` per axis). Default 0.6.
    pub friction_coefficient: f64,
    /// Weight of the squared jerk, 1/(m/s³)². Must be > 0. Default 1e-5.
    pub weight_jerk: f64,
    /// Weight of the squared CoM velocity error, 1/(m/s)². Default 30.
    pub weight_velocity: f64,
    /// Weight of the squared CoM position error, 1/m². Default 100.
    pub weight_position: f64,
    /// Weight of the squared ZMP error, 1/m². Default 3.
    pub weight_zmp: f64,
    /// A plan older than this is not used, s. Must be at least one MPC period. Default 0.05.
    pub max_plan_age_s: f64,
    /// How the balance controller predicts the observer's force over the horizon: decaying as
    /// `f̂·e^(−t/τ)` with this τ, s (`inf`: held constant). Default 0.1: the estimate lags a
    /// push by tens of milliseconds, and a plan that holds a stale estimate for the whole
    /// horizon leans against a push that is gone and swings the CoM through rest.
    pub force_decay_s: f64,
    /// QP solver. Default `active-set`.
    pub solver: MpcSolver,
    /// Real-time settings of the MPC thread. Default: none.
    pub realtime: RealtimeConfig,
}

impl Default for MpcParams {
    fn default() -> Self {
        Self {
            rate_hz: 100.0,
            horizon_steps: 16,
            sample_s: 0.1,
            zmp_margin_m: 0.02,
            friction_coefficient: 0.6,
            weight_jerk: 1e-5,
            weight_velocity: 30.0,
            weight_position: 100.0,
            weight_zmp: 3.0,
            max_plan_age_s: 0.05,
            force_decay_s: 0.1,
            solver: MpcSolver::ActiveSet,
            realtime: RealtimeConfig::default(),
        }
    }
}

fn finite_positive(v: f64) -> bool {
    v.is_finite() && v > 0.0
}

impl MpcParams {
    /// Checks every field; the error names the field and says what was expected.
    pub fn validate(&self, f: &Fields) -> Result<(), ConfigError> {
        f.positive("rate_hz", self.rate_hz)?;
        f.within_int("horizon_steps", self.horizon_steps, 1, MAX_HORIZON)?;
        f.positive("sample_s", self.sample_s)?;
        f.non_negative("zmp_margin_m", self.zmp_margin_m)?;
        f.positive("friction_coefficient", self.friction_coefficient)?;
        if !finite_positive(self.weight_jerk) {
            return Err(f.error(
                "weight_jerk",
                format!(
                    "must be > 0 (it makes the QP strictly convex), got {}",
                    self.weight_jerk
                ),
            ));
        }
        f.non_negative("weight_velocity", self.weight_velocity)?;
        f.non_negative("weight_position", self.weight_position)?;
        f.non_negative("weight_zmp", self.weight_zmp)?;
        if self.force_decay_s.is_nan() || self.force_decay_s <= 0.0 {
            return Err(f.error(
                "force_decay_s",
                format!("must be > 0 (inf: held), got {}", self.force_decay_s),
            ));
        }
        let period_s = 1.0 / self.rate_hz;
        if !(self.max_plan_age_s.is_finite() && self.max_plan_age_s >= period_s) {
            return Err(f.error(
                "max_plan_age_s",
                format!(
                    "must be at least one MPC period ({period_s} s at rate_hz = {}), got {}",
                    self.rate_hz, self.max_plan_age_s
                ),
            ));
        }
        Ok(())
    }

    /// The force expected at knot `k` when `force_n` is estimated now: `f̂·e^(−t_k/τ)`, N.
    /// allocates: no.
    pub fn predicted_force_n(&self, force_n: [f64; 2], k: usize) -> [f64; 2] {
        let decay = (-self.knot_time_s(k) / self.force_decay_s).exp();
        force_n.map(|f| f * decay)
    }

    /// Length of the first interval: one MPC period, at most `sample_s`, s.
    pub fn first_interval_s(&self) -> f64 {
        (1.0 / self.rate_hz).min(self.sample_s)
    }

    /// Time of knot `k` (`0..=horizon_steps`) after the plan's start, s: step `k − 1` of an
    /// [`MpcInput`] applies there. allocates: no.
    pub fn knot_time_s(&self, k: usize) -> f64 {
        knot_time(self.first_interval_s(), self.sample_s, k)
    }
}

fn knot_time(first_s: f64, sample_s: f64, k: usize) -> f64 {
    if k == 0 {
        0.0
    } else {
        first_s + (k - 1) as f64 * sample_s
    }
}

/// Why an [`Mpc`] could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MpcError {
    /// A parameter is out of range.
    #[error(transparent)]
    InvalidParams(#[from] ConfigError),
    /// Bad model parameters (height, gravity, sample period).
    #[error("mpc model: {0}")]
    Model(#[from] LipmError),
    /// The mass must be positive.
    #[error("mass must be > 0 kg, got {mass_kg} kg")]
    NonPositiveMass {
        /// The mass given, kg.
        mass_kg: f64,
    },
    /// The solver refused the problem at set-up.
    #[error("QP solver set-up failed: {0}")]
    Solver(String),
}

/// A half-plane `normal·p ≤ offset_m` with unit outward normal.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct HalfPlane {
    /// Unit outward normal.
    pub normal: [f64; 2],
    /// Offset along the normal, m.
    pub offset_m: f64,
}

/// The half-planes of a counter-clockwise convex polygon, one per edge, and how many there are;
/// entries from the count on are unused (zero) and no part of any problem.
///
/// Fewer than three vertices (no area, nothing for a ZMP to be strictly inside) give count 0;
/// zero-length edges are skipped; beyond [`MAX_EDGES`] vertices only the first `MAX_EDGES` are
/// used, whose hull lies inside the polygon (conservative). allocates: no, blocks: no.
pub fn halfplanes_of(vertices: &[[f64; 2]]) -> ([HalfPlane; MAX_EDGES], usize) {
    let mut out = [HalfPlane::default(); MAX_EDGES];
    let v = &vertices[..vertices.len().min(MAX_EDGES)];
    let mut n = 0;
    if v.len() >= 3 {
        for i in 0..v.len() {
            let (a, b) = (v[i], v[(i + 1) % v.len()]);
            let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
            let len = dx.hypot(dy);
            if !(len > 0.0 && len.is_finite()) {
                continue;
            }
            // Counter-clockwise: the interior is on the left, the outward normal on the right.
            let normal = [dy / len, -dx / len];
            out[n] = HalfPlane {
                normal,
                offset_m: normal[0] * a[0] + normal[1] * a[1],
            };
            n += 1;
        }
    }
    if n < 3 {
        return ([HalfPlane::default(); MAX_EDGES], 0);
    }
    (out, n)
}

/// What the MPC must respect and aim for at one knot of the horizon; how to fill one per knot
/// from a footstep sequence: the module documentation (*Per-knot data*).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MpcStep {
    /// Support polygon, not yet shrunk by the margin; entries from `edge_count` on are unused.
    pub edges: [HalfPlane; MAX_EDGES],
    /// Number of valid entries in `edges`; 0 (no support) gives an invalid plan.
    pub edge_count: usize,
    /// CoM position reference, m.
    pub com_ref_m: [f64; 2],
    /// CoM velocity reference, m/s.
    pub velocity_ref_m_s: [f64; 2],
    /// ZMP reference, m.
    pub zmp_ref_m: [f64; 2],
    /// The horizontal external force on the CoM expected at this knot, N (it enters the ZMP
    /// output and the friction rows).
    pub external_force_n: [f64; 2],
}

impl MpcStep {
    /// A step with the support polygon `(edges, edge_count)` (as [`halfplanes_of`] gives it),
    /// the CoM at `com_ref_m` at rest and the ZMP at `zmp_ref_m`. allocates: no.
    pub fn at_rest(
        polygon: ([HalfPlane; MAX_EDGES], usize),
        com_ref_m: [f64; 2],
        zmp_ref_m: [f64; 2],
    ) -> Self {
        Self {
            edges: polygon.0,
            edge_count: polygon.1,
            com_ref_m,
            velocity_ref_m_s: [0.0; 2],
            zmp_ref_m,
            external_force_n: [0.0; 2],
        }
    }

    /// This step with the external force `force_n` expected. allocates: no.
    pub fn with_force(mut self, force_n: [f64; 2]) -> Self {
        self.external_force_n = force_n;
        self
    }
}

/// One MPC problem: the measured state, and per horizon step the support polygon and the
/// references. `Copy` with fixed capacity (it crosses a triple buffer).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MpcInput {
    /// Time of the measurement, s; the plan starts here.
    pub time_s: f64,
    /// CoM position, m.
    pub com_m: [f64; 2],
    /// CoM velocity, m/s.
    pub com_vel_m_s: [f64; 2],
    /// CoM acceleration, m/s² (for the LIPM: `ω²(c − p) + f/m`).
    pub com_acc_m_s2: [f64; 2],
    /// Known horizontal external force on the CoM now, N (the force expected later is each
    /// step's).
    pub external_force_n: [f64; 2],
    /// `steps[k]` applies at knot `k + 1` (time [`MpcParams::knot_time_s`]`(k + 1)` after
    /// `time_s`); the first `horizon_steps` entries are used.
    pub steps: [MpcStep; MAX_HORIZON],
    /// A walking problem (the steps follow planned footsteps): the controller's MPC thread
    /// solves it with the walking weights, and the plan says so ([`MpcPlan::walking`]).
    pub walking: bool,
}

impl Default for MpcInput {
    fn default() -> Self {
        Self {
            time_s: 0.0,
            com_m: [0.0; 2],
            com_vel_m_s: [0.0; 2],
            com_acc_m_s2: [0.0; 2],
            external_force_n: [0.0; 2],
            steps: [MpcStep::default(); MAX_HORIZON],
            walking: false,
        }
    }
}

impl MpcInput {
    /// This input with `step` at every knot (standing: the same polygon and references over
    /// the whole horizon). allocates: no.
    pub fn with_every_step(mut self, step: MpcStep) -> Self {
        self.steps = [step; MAX_HORIZON];
        self
    }

    /// This input with the external force `force_n` now and at every knot. allocates: no.
    pub fn with_constant_force(mut self, force_n: [f64; 2]) -> Self {
        self.external_force_n = force_n;
        for s in self.steps.iter_mut() {
            s.external_force_n = force_n;
        }
        self
    }
}

/// Outcome of a solve.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum MpcStatus {
    /// Solved to full accuracy.
    Solved = 0,
    /// Solved to reduced accuracy; the plan is still marked valid.
    AlmostSolved = 1,
    /// Iteration limit reached.
    MaxIterations = 2,
    /// Time limit reached.
    MaxTime = 3,
    /// Primal or dual infeasible (e.g. the shrunk polygon is empty).
    Infeasible = 4,
    /// Numerical error or no progress.
    NumericalError = 5,
    /// Anything else: not run, invalid input (no support, non-finite values).
    Other = 6,
}

impl MpcStatus {
    /// The status as a wire code. allocates: no, blocks: no.
    pub fn as_u32(self) -> u32 {
        self as u32
    }

    fn of(s: SolverStatus) -> Self {
        match s {
            SolverStatus::Solved => Self::Solved,
            SolverStatus::AlmostSolved => Self::AlmostSolved,
            SolverStatus::MaxIterations => Self::MaxIterations,
            SolverStatus::MaxTime => Self::MaxTime,
            SolverStatus::PrimalInfeasible
            | SolverStatus::DualInfeasible
            | SolverStatus::AlmostPrimalInfeasible
            | SolverStatus::AlmostDualInfeasible => Self::Infeasible,
            SolverStatus::NumericalError | SolverStatus::InsufficientProgress => {
                Self::NumericalError
            }
            SolverStatus::Unsolved | SolverStatus::CallbackTerminated => Self::Other,
        }
    }

    fn of_active_set(o: QpOutcome) -> Self {
        match o {
            QpOutcome::Optimal => Self::Solved,
            QpOutcome::Infeasible => Self::Infeasible,
            QpOutcome::MaxIterations => Self::MaxIterations,
            QpOutcome::NumericalError => Self::NumericalError,
        }
    }
}

/// A plan evaluated at one instant.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PlanPoint {
    /// CoM position, m.
    pub com_m: [f64; 2],
    /// CoM velocity, m/s.
    pub com_vel_m_s: [f64; 2],
    /// CoM acceleration, m/s².
    pub com_acc_m_s2: [f64; 2],
    /// ZMP, m.
    pub zmp_m: [f64; 2],
}

/// The result of one solve: the predicted trajectory from `time_s` over `steps` intervals.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MpcPlan {
    /// The plan may be used (status Solved or AlmostSolved, all values finite).
    pub valid: bool,
    /// Solver outcome.
    pub status: MpcStatus,
    /// Start time of the plan (the input's `time_s`), s.
    pub time_s: f64,
    /// Length of the first interval, s.
    pub first_interval_s: f64,
    /// Length of the other intervals, s.
    pub sample_s: f64,
    /// Number of intervals planned.
    pub steps: usize,
    /// Predicted states per knot `k = 0..=steps`, per axis `[c, ċ, c̈]` (m, m/s, m/s²);
    /// `states[0]` is the input state.
    pub states: [[[f64; 3]; 2]; MAX_HORIZON + 1],
    /// Jerk held over interval `k`, per axis, m/s³.
    pub jerks: [[f64; 2]; MAX_HORIZON],
    /// ZMP at knot `k = 0..=steps`, per axis, m.
    pub zmp: [[f64; 2]; MAX_HORIZON + 1],
    /// The solver's time, s.
    pub solve_time_s: f64,
    /// Solver iterations (interior-point iterations, or active-set changes).
    pub iterations: u32,
    /// The full objective value including its constant terms (≥ 0).
    pub cost: f64,
    /// LIPM natural frequency used by the ZMP output, 1/s.
    pub omega_per_s: f64,
    /// External force per unit mass in the ZMP output at each knot, m/s² (linear in between).
    pub external_accel_m_s2: [[f64; 2]; MAX_HORIZON + 1],
    /// The input was a walking problem ([`MpcInput::walking`]).
    pub walking: bool,
}

impl MpcPlan {
    /// An invalid plan with status `status` starting at `time_s`. allocates: no, blocks: no.
    pub const fn invalid(time_s: f64, status: MpcStatus) -> Self {
        Self {
            valid: false,
            status,
            time_s,
            first_interval_s: 0.0,
            sample_s: 0.0,
            steps: 0,
            states: [[[0.0; 3]; 2]; MAX_HORIZON + 1],
            jerks: [[0.0; 2]; MAX_HORIZON],
            zmp: [[0.0; 2]; MAX_HORIZON + 1],
            solve_time_s: 0.0,
            iterations: 0,
            cost: 0.0,
            omega_per_s: 0.0,
            external_accel_m_s2: [[0.0; 2]; MAX_HORIZON + 1],
            walking: false,
        }
    }

    /// Whether the plan is valid and not older than `max_age_s` at `now_s`.
    /// allocates: no, blocks: no.
    pub fn usable_at(&self, now_s: f64, max_age_s: f64) -> bool {
        self.valid && now_s >= self.time_s && now_s - self.time_s <= max_age_s
    }

    /// Time of knot `k` after the plan's start, s. allocates: no.
    pub fn knot_time_s(&self, k: usize) -> f64 {
        knot_time(self.first_interval_s, self.sample_s, k)
    }

    /// The plan at absolute time `t_s`, by exact propagation of the cart-table model under the
    /// constant jerk of the interval containing `t_s`; `None` when the plan is invalid or `t_s`
    /// lies outside the planned span. allocates: no, blocks: no.
    pub fn sample(&self, t_s: f64) -> Option<PlanPoint> {
        if !self.valid || self.steps == 0 || !t_s.is_finite() {
            return None;
        }
        let rel = t_s - self.time_s;
        let end = self.knot_time_s(self.steps);
        if !(0.0..=end).contains(&rel) {
            return None;
        }
        let k = if rel < self.first_interval_s {
            0
        } else {
            (1 + ((rel - self.first_interval_s) / self.sample_s) as usize).min(self.steps - 1)
        };
        let tau = (rel - self.knot_time_s(k)).max(0.0);
        let w2 = self.omega_per_s * self.omega_per_s;
        let span = self.knot_time_s(k + 1) - self.knot_time_s(k);
        let frac = (tau / span).clamp(0.0, 1.0);
        let mut p = PlanPoint::default();
        for axis in 0..2 {
            let [c, v, a] = self.states[k][axis];
            let j = self.jerks[k][axis];
            let t2 = tau * tau;
            p.com_m[axis] = c + v * tau + a * t2 / 2.0 + j * t2 * tau / 6.0;
            p.com_vel_m_s[axis] = v + a * tau + j * t2 / 2.0;
            p.com_acc_m_s2[axis] = a + j * tau;
            let ext = self.external_accel_m_s2[k][axis] * (1.0 - frac)
                + self.external_accel_m_s2[k + 1][axis] * frac;
            p.zmp_m[axis] = p.com_m[axis] - (p.com_acc_m_s2[axis] - ext) / w2;
        }
        Some(p)
    }
}

/// The condensed QP of one problem in dense form, for tools and comparisons: minimise
/// `½xᵀPx + qᵀx + constant` subject to `A·x ≤ b`, `x` = the x-axis jerks then the y-axis jerks.
#[derive(Debug, Clone, PartialEq)]
pub struct DenseQp {
    /// Full symmetric Hessian, row-major rows.
    pub p: Vec<Vec<f64>>,
    /// Linear term.
    pub q: Vec<f64>,
    /// Constant term (the objective at zero jerk less the linear and quadratic parts).
    pub constant: f64,
    /// Constraint matrix, row-major rows (only the rows of the problem: no padding).
    pub a: Vec<Vec<f64>>,
    /// Constraint bound.
    pub b: Vec<f64>,
}

/// Output rows of the prediction: position, velocity, acceleration, ZMP.
const POS: usize = 0;
const VEL: usize = 1;
const ACC: usize = 2;
const ZMP: usize = 3;

/// The prediction over the horizon, shared by the condensed and the sparse problems.
#[derive(Debug, Clone)]
pub(crate) struct Prediction {
    pub(crate) steps: usize,
    /// Interval lengths, s.
    pub(crate) dt: [f64; MAX_HORIZON],
    /// Cost scale of each interval (`dt / sample_s`).
    pub(crate) scale: [f64; MAX_HORIZON],
    /// Per-interval models.
    pub(crate) first: CartTable,
    pub(crate) regular: CartTable,
    pub(crate) omega2: f64,
    /// Free response rows at knot k+1 per output: `free[k][out]` · x0.
    free: Vec<[[f64; 3]; 4]>,
    /// Jerk gains: `gain[(out·N + k)·N + j]`, output `out` at knot k+1 per jerk j ≤ k.
    gain: Vec<f64>,
}

impl Prediction {
    fn new(params: &MpcParams, model: CartTable, first: CartTable) -> Self {
        let n = params.horizon_steps;
        let omega2 = model.gravity_m_s2 / model.height_m;
        let mut dt = [0.0; MAX_HORIZON];
        let mut scale = [0.0; MAX_HORIZON];
        for k in 0..n {
            dt[k] = if k == 0 { first.dt_s } else { model.dt_s };
            scale[k] = dt[k] / params.sample_s;
        }
        let to_zmp = |x: &Vector3<f64>| x[0] - x[2] / omega2;
        let mut free = vec![[[0.0; 3]; 4]; n];
        let mut gain = vec![0.0; 4 * n * n];
        // Φ (3×3) and Γ (3×N) after each interval.
        let mut phi = nalgebra::Matrix3::<f64>::identity();
        let mut gam = vec![Vector3::<f64>::zeros(); n];
        for k in 0..n {
            let m = if k == 0 { &first } else { &model };
            phi = m.a * phi;
            for j in 0..k {
                gam[j] = m.a * gam[j];
            }
            gam[k] = m.b;
            for col in 0..3 {
                let c = phi.column(col).into_owned();
                free[k][POS][col] = c[0];
                free[k][VEL][col] = c[1];
                free[k][ACC][col] = c[2];
                free[k][ZMP][col] = to_zmp(&c);
            }
            for j in 0..=k {
                let g = gam[j];
                gain[(POS * n + k) * n + j] = g[0];
                gain[(VEL * n + k) * n + j] = g[1];
                gain[(ACC * n + k) * n + j] = g[2];
                gain[(ZMP * n + k) * n + j] = to_zmp(&g);
            }
        }
        Self {
            steps: n,
            dt,
            scale,
            first,
            regular: model,
            omega2,
            free,
            gain,
        }
    }

    fn gain(&self, out: usize, k: usize, j: usize) -> f64 {
        self.gain[(out * self.steps + k) * self.steps + j]
    }

    pub(crate) fn model(&self, k: usize) -> &CartTable {
        if k == 0 { &self.first } else { &self.regular }
    }
}

enum Backend {
    ActiveSet(Box<ActiveSet>),
    Clarabel(Box<sparse::SparseQp>),
}

/// What does not change after [`Mpc::new`].
pub(crate) struct Problem {
    pub(crate) params: MpcParams,
    pub(crate) pred: Prediction,
    pub(crate) mass_kg: f64,
    /// Bound on |c̈ − f/m| per axis, m/s².
    pub(crate) accel_bound_m_s2: f64,
}

/// The ZMP MPC: the prediction, the problem data and one solver reused.
pub struct Mpc {
    prob: Problem,
    /// Hessian of one axis (N×N, row-major); the problem's is blockdiag(H, H).
    hess: Vec<f64>,
    /// Condensed linear term (2N) and the constant term of the objective.
    q: Vec<f64>,
    constant: f64,
    /// The input with its normals made unit (the solvers' view).
    steps_n: Box<[MpcStep; MAX_HORIZON]>,
    /// The normals and edge counts written into the active-set rows.
    rows_of: Box<[([[f64; 2]; MAX_EDGES], usize); MAX_HORIZON]>,
    /// Jerks of the last solution (x axis, then y).
    x: Vec<f64>,
    backend: Backend,
}

impl Problem {
    pub(crate) fn x0(input: &MpcInput, axis: usize) -> [f64; 3] {
        [
            input.com_m[axis],
            input.com_vel_m_s[axis],
            input.com_acc_m_s2[axis],
        ]
    }

    /// Free (zero-jerk) ZMP and acceleration at knot k+1 per axis, under the force of `step`.
    fn free_response(&self, input: &MpcInput, step: &MpcStep, axis: usize, k: usize) -> (f64, f64) {
        let x0 = Self::x0(input, axis);
        let dot = |r: &[f64; 3]| r[0] * x0[0] + r[1] * x0[1] + r[2] * x0[2];
        let ext = step.external_force_n[axis] / self.mass_kg;
        let f = &self.pred.free[k];
        (dot(&f[ZMP]) + ext / self.pred.omega2, dot(&f[ACC]))
    }

    /// The condensed row of edge `e` at step `k` into `row` (2N), with its bound.
    fn polygon_row(
        &self,
        input: &MpcInput,
        step: &MpcStep,
        k: usize,
        e: usize,
        row: &mut [f64],
    ) -> f64 {
        let n = self.pred.steps;
        let h = step.edges[e];
        let mut rhs = h.offset_m - self.params.zmp_margin_m;
        for axis in 0..2 {
            for j in 0..=k {
                row[axis * n + j] = h.normal[axis] * self.pred.gain(ZMP, k, j);
            }
            rhs -= h.normal[axis] * self.free_response(input, step, axis, k).0;
        }
        rhs
    }

    /// The bounds of the friction rows at step `k`: `[+x, −x, +y, −y]`.
    fn friction_rhs(&self, input: &MpcInput, step: &MpcStep, k: usize) -> [f64; 4] {
        let mut out = [0.0; 4];
        for axis in 0..2 {
            let ext = step.external_force_n[axis] / self.mass_kg;
            let af = self.free_response(input, step, axis, k).1;
            out[2 * axis] = self.accel_bound_m_s2 + ext - af;
            out[2 * axis + 1] = self.accel_bound_m_s2 - ext + af;
        }
        out
    }
}

impl Mpc {
    /// Builds the prediction, the Hessian and the solver for a CoM at `height_m` under
    /// `gravity_m_s2` of a robot of `mass_kg`. Allocates (start-up only).
    pub fn new(
        params: &MpcParams,
        height_m: f64,
        gravity_m_s2: f64,
        mass_kg: f64,
    ) -> Result<Self, MpcError> {
        params.validate(&Fields::new("<mpc parameters>", "mpc"))?;
        let model = CartTable::new(height_m, gravity_m_s2, params.sample_s)?;
        let first = CartTable::new(height_m, gravity_m_s2, params.first_interval_s())?;
        if !finite_positive(mass_kg) {
            return Err(MpcError::NonPositiveMass { mass_kg });
        }
        let pred = Prediction::new(params, model, first);
        let n = params.horizon_steps;
        // Hessian of one axis: Σₖ sₖ·(w_j·eₖeₖᵀ + Σ_out w_out·gₖᵀgₖ).
        let weights = [
            params.weight_position,
            params.weight_velocity,
            0.0,
            params.weight_zmp,
        ];
        let mut hess = vec![0.0; n * n];
        for k in 0..n {
            let s = pred.scale[k];
            hess[k * n + k] += s * params.weight_jerk;
            for (out, &w) in weights.iter().enumerate() {
                if w == 0.0 {
                    continue;
                }
                for i in 0..=k {
                    for j in 0..=k {
                        hess[i * n + j] += s * w * pred.gain(out, k, i) * pred.gain(out, k, j);
                    }
                }
            }
        }
        let accel_bound_m_s2 =
            params.friction_coefficient * gravity_m_s2 / std::f64::consts::SQRT_2;
        let backend = match params.solver {
            MpcSolver::ActiveSet => {
                let mut g = vec![0.0; 4 * n * n];
                for i in 0..n {
                    for j in 0..n {
                        g[i * 2 * n + j] = hess[i * n + j];
                        g[(n + i) * 2 * n + n + j] = hess[i * n + j];
                    }
                }
                let mut qp = ActiveSet::new(&g, 2 * n, n * SLOTS_PER_STEP)
                    .map_err(|e| MpcError::Solver(e.to_string()))?;
                // Friction rows depend on the model only; their bounds change per solve.
                let mut row = vec![0.0; 2 * n];
                for k in 0..n {
                    for axis in 0..2 {
                        for sign in [1.0, -1.0] {
                            row.fill(0.0);
                            for j in 0..=k {
                                row[axis * n + j] = sign * pred.gain(ACC, k, j);
                            }
                            let slot =
                                k * SLOTS_PER_STEP + MAX_EDGES + 2 * axis + usize::from(sign < 0.0);
                            qp.set_row(slot, &row, [axis * n, axis * n + k + 1, 0, 0], 0.0);
                        }
                    }
                }
                Backend::ActiveSet(Box::new(qp))
            }
            MpcSolver::Clarabel => Backend::Clarabel(Box::default()),
        };
        Ok(Self {
            prob: Problem {
                params: params.clone(),
                pred,
                mass_kg,
                accel_bound_m_s2,
            },
            hess,
            q: vec![0.0; 2 * n],
            constant: 0.0,
            steps_n: Box::new([MpcStep::default(); MAX_HORIZON]),
            rows_of: Box::new([([[0.0; 2]; MAX_EDGES], 0); MAX_HORIZON]),
            x: vec![0.0; 2 * n],
            backend,
        })
    }

    /// An MPC on clarabel (whatever `params.solver` says) with `settings` instead of
    /// [`sparse::settings`], for measuring them (`examples/mpc_clarabel_settings.rs`).
    /// Allocates.
    pub fn with_clarabel_settings(
        params: &MpcParams,
        height_m: f64,
        gravity_m_s2: f64,
        mass_kg: f64,
        settings: clarabel::solver::DefaultSettings<f64>,
    ) -> Result<Self, MpcError> {
        let mut mpc = Self::new(
            &MpcParams {
                solver: MpcSolver::Clarabel,
                ..params.clone()
            },
            height_m,
            gravity_m_s2,
            mass_kg,
        )?;
        mpc.backend = Backend::Clarabel(Box::new(sparse::SparseQp::with_settings(settings)));
        Ok(mpc)
    }

    /// The parameters this MPC was built with.
    pub fn params(&self) -> &MpcParams {
        &self.prob.params
    }

    /// Which solver this MPC uses.
    pub fn solver(&self) -> MpcSolver {
        self.prob.params.solver
    }

    /// Forgets what the last solve leaves for the next (the active-set solver's warm start),
    /// so that the next solve starts cold (for benchmarks). allocates: no.
    pub fn forget_warm_start(&mut self) {
        if let Backend::ActiveSet(qp) = &mut self.backend {
            qp.forget_warm_start();
        }
    }

    /// The cart-table model of one axis over the regular interval.
    pub fn model(&self) -> &CartTable {
        &self.prob.pred.regular
    }

    /// Checks `input` and writes its steps, normals made unit, into `steps_n`; false when it
    /// cannot be solved (no support at a step, non-finite values). allocates: no.
    fn prepare(&mut self, input: &MpcInput) -> bool {
        let finite2 = |v: [f64; 2]| v[0].is_finite() && v[1].is_finite();
        if !(input.time_s.is_finite()
            && finite2(input.com_m)
            && finite2(input.com_vel_m_s)
            && finite2(input.com_acc_m_s2)
            && finite2(input.external_force_n))
        {
            return false;
        }
        for k in 0..self.prob.pred.steps {
            let s = &input.steps[k];
            if s.edge_count == 0
                || s.edge_count > MAX_EDGES
                || !(finite2(s.com_ref_m)
                    && finite2(s.velocity_ref_m_s)
                    && finite2(s.zmp_ref_m)
                    && finite2(s.external_force_n))
            {
                return false;
            }
            let mut out = *s;
            for e in 0..MAX_EDGES {
                if e >= s.edge_count {
                    out.edges[e] = HalfPlane::default();
                    continue;
                }
                let h = s.edges[e];
                let len = h.normal[0].hypot(h.normal[1]);
                if !(len > 0.0 && len.is_finite() && h.offset_m.is_finite()) {
                    return false;
                }
                out.edges[e] = HalfPlane {
                    normal: [h.normal[0] / len, h.normal[1] / len],
                    offset_m: h.offset_m / len,
                };
            }
            self.steps_n[k] = out;
        }
        true
    }

    /// Writes the condensed linear term `q` and the constant for `input` (steps prepared).
    /// allocates: no.
    fn fill_objective(&mut self, input: &MpcInput) {
        let n = self.prob.pred.steps;
        let w = &self.prob.params;
        let mut constant = 0.0;
        for axis in 0..2 {
            let x0 = Problem::x0(input, axis);
            let dot = |r: &[f64; 3]| r[0] * x0[0] + r[1] * x0[1] + r[2] * x0[2];
            // Weighted residuals of the free response per knot.
            let mut res = [[0.0; MAX_HORIZON]; 4];
            for k in 0..n {
                let st = &self.steps_n[k];
                let f = &self.prob.pred.free[k];
                let s = self.prob.pred.scale[k];
                let rc = dot(&f[POS]) - st.com_ref_m[axis];
                let rv = dot(&f[VEL]) - st.velocity_ref_m_s[axis];
                let ext = st.external_force_n[axis] / self.prob.mass_kg;
                let rz = dot(&f[ZMP]) + ext / self.prob.pred.omega2 - st.zmp_ref_m[axis];
                res[POS][k] = s * w.weight_position * rc;
                res[VEL][k] = s * w.weight_velocity * rv;
                res[ZMP][k] = s * w.weight_zmp * rz;
                constant += 0.5
                    * s
                    * (w.weight_position * rc * rc
                        + w.weight_velocity * rv * rv
                        + w.weight_zmp * rz * rz);
            }
            for j in 0..n {
                let mut s = 0.0;
                for k in j..n {
                    s += self.prob.pred.gain(POS, k, j) * res[POS][k]
                        + self.prob.pred.gain(VEL, k, j) * res[VEL][k]
                        + self.prob.pred.gain(ZMP, k, j) * res[ZMP][k];
                }
                self.q[axis * n + j] = s;
            }
        }
        self.constant = constant;
    }

    /// Writes the active-set solver's rows and bounds for `input`; a step's polygon rows are
    /// rewritten only when its normals or edge count changed. allocates: no.
    fn fill_rows(&mut self, input: &MpcInput) {
        let n = self.prob.pred.steps;
        let Backend::ActiveSet(qp) = &mut self.backend else {
            return;
        };
        let mut scratch = [0.0; 2 * MAX_HORIZON];
        for k in 0..n {
            let st = self.steps_n[k];
            let mut normals = [[0.0; 2]; MAX_EDGES];
            for e in 0..st.edge_count {
                normals[e] = st.edges[e].normal;
            }
            let rewrite = self.rows_of[k] != (normals, st.edge_count);
            for e in 0..MAX_EDGES {
                let slot = k * SLOTS_PER_STEP + e;
                if e >= st.edge_count {
                    qp.disable_row(slot);
                    continue;
                }
                let row = &mut scratch[..2 * n];
                row.fill(0.0);
                let rhs = self.prob.polygon_row(input, &st, k, e, row);
                if rewrite || !qp.row_used(slot) {
                    qp.set_row(slot, row, [0, k + 1, n, n + k + 1], rhs);
                } else {
                    qp.set_rhs(slot, rhs);
                }
            }
            self.rows_of[k] = (normals, st.edge_count);
            for (i, rhs) in self
                .prob
                .friction_rhs(input, &st, k)
                .into_iter()
                .enumerate()
            {
                qp.set_rhs(k * SLOTS_PER_STEP + MAX_EDGES + i, rhs);
            }
        }
        qp.linear_mut().copy_from_slice(&self.q);
    }

    /// Solves the problem of `input`. Never panics: a failure gives an invalid plan with its
    /// status. **allocates**: no with the active-set solver; with clarabel yes (about one small
    /// block per solve, and a rebuild when the edge counts over the horizon change) — run it on
    /// its own thread. blocks: no.
    pub fn solve(&mut self, input: &MpcInput) -> MpcPlan {
        let mut plan = self.solve_input(input);
        plan.walking = input.walking;
        plan
    }

    fn solve_input(&mut self, input: &MpcInput) -> MpcPlan {
        let t0 = std::time::Instant::now();
        if !self.prepare(input) {
            return MpcPlan::invalid(input.time_s, MpcStatus::Other);
        }
        self.fill_objective(input);
        let (status, iterations, solve_time_s) = match &self.backend {
            Backend::ActiveSet(_) => {
                self.fill_rows(input);
                let Backend::ActiveSet(qp) = &mut self.backend else {
                    unreachable!()
                };
                let outcome = qp.solve();
                self.x.copy_from_slice(qp.solution());
                (
                    MpcStatus::of_active_set(outcome),
                    qp.iterations,
                    t0.elapsed().as_secs_f64(),
                )
            }
            Backend::Clarabel(_) => {
                let Backend::Clarabel(sp) = &mut self.backend else {
                    unreachable!()
                };
                let r = sp.solve(&self.prob, input, &self.steps_n[..], &mut self.x);
                match r {
                    Ok((status, iterations, time_s)) => (MpcStatus::of(status), iterations, time_s),
                    Err(_) => (MpcStatus::Other, 0, 0.0),
                }
            }
        };
        self.plan(input, status, iterations, solve_time_s)
    }

    /// Solves `input` with a solver built afresh (for checking that the in-place updates and
    /// warm starts are equivalent). Allocates.
    #[cfg(test)]
    fn solve_fresh(&mut self, input: &MpcInput) -> MpcPlan {
        let mut fresh = Mpc::new(
            &self.prob.params,
            self.prob.pred.regular.height_m,
            self.prob.pred.regular.gravity_m_s2,
            self.prob.mass_kg,
        )
        .expect("same parameters");
        let plan = fresh.solve(input);
        self.x.copy_from_slice(&fresh.x);
        plan
    }

    /// The condensed QP of `input` in dense form (tools and comparisons only; allocates).
    /// `None` when the input cannot be solved.
    pub fn dense_qp(&mut self, input: &MpcInput) -> Option<DenseQp> {
        if !self.prepare(input) {
            return None;
        }
        self.fill_objective(input);
        let n = self.prob.pred.steps;
        let mut p = vec![vec![0.0; 2 * n]; 2 * n];
        for i in 0..n {
            for j in 0..n {
                p[i][j] = self.hess[i * n + j];
                p[n + i][n + j] = self.hess[i * n + j];
            }
        }
        let (mut a, mut b) = (Vec::new(), Vec::new());
        for k in 0..n {
            for e in 0..self.steps_n[k].edge_count {
                let mut row = vec![0.0; 2 * n];
                b.push(
                    self.prob
                        .polygon_row(input, &self.steps_n[k], k, e, &mut row),
                );
                a.push(row);
            }
            let fr = self.prob.friction_rhs(input, &self.steps_n[k], k);
            for axis in 0..2 {
                for (i, sign) in [1.0, -1.0].into_iter().enumerate() {
                    let mut row = vec![0.0; 2 * n];
                    for j in 0..=k {
                        row[axis * n + j] = sign * self.prob.pred.gain(ACC, k, j);
                    }
                    a.push(row);
                    b.push(fr[2 * axis + i]);
                }
            }
        }
        Some(DenseQp {
            p,
            q: self.q.clone(),
            constant: self.constant,
            a,
            b,
        })
    }

    /// The sparse QP of `input` (states as variables), as clarabel gets it (tools and
    /// comparisons only; allocates). `None` when the input cannot be solved.
    pub fn sparse_qp(&mut self, input: &MpcInput) -> Option<sparse::SparseExport> {
        if !self.prepare(input) {
            return None;
        }
        Some(sparse::export(&self.prob, input, &self.steps_n[..]))
    }

    /// The last solution's jerks (x axis, then y) and its condensed objective `½xᵀPx + qᵀx`
    /// (without the constant of [`DenseQp::constant`]).
    pub fn last_solution(&self) -> (&[f64], f64) {
        let n = self.prob.pred.steps;
        let mut obj = 0.0;
        for axis in 0..2 {
            for i in 0..n {
                let xi = self.x[axis * n + i];
                let hx: f64 = (0..n)
                    .map(|j| self.hess[i * n + j] * self.x[axis * n + j])
                    .sum();
                obj += 0.5 * xi * hx + self.q[axis * n + i] * xi;
            }
        }
        (&self.x, obj)
    }

    /// Reads the solution `self.x` into a plan. allocates: no.
    fn plan(
        &self,
        input: &MpcInput,
        status: MpcStatus,
        iterations: u32,
        solve_time_s: f64,
    ) -> MpcPlan {
        let mut plan = MpcPlan::invalid(input.time_s, status);
        plan.solve_time_s = solve_time_s;
        plan.iterations = iterations;
        if !matches!(status, MpcStatus::Solved | MpcStatus::AlmostSolved) {
            return plan;
        }
        let n = self.prob.pred.steps;
        let per_mass = |f: [f64; 2]| f.map(|f| f / self.prob.mass_kg);
        plan.external_accel_m_s2[0] = per_mass(input.external_force_n);
        for k in 0..n {
            plan.external_accel_m_s2[k + 1] = per_mass(self.steps_n[k].external_force_n);
        }
        let ext = plan.external_accel_m_s2;
        plan.first_interval_s = self.prob.pred.dt[0];
        plan.sample_s = self.prob.params.sample_s;
        plan.steps = n;
        plan.omega_per_s = self.prob.pred.omega2.sqrt();
        let w = &self.prob.params;
        let mut cost = 0.0;
        for axis in 0..2 {
            let mut x = Vector3::from(Problem::x0(input, axis));
            plan.states[0][axis] = x.into();
            plan.zmp[0][axis] = self.prob.pred.regular.zmp(&x, ext[0][axis]);
            for k in 0..n {
                let j = self.x[axis * n + k];
                let st = &self.steps_n[k];
                plan.jerks[k][axis] = j;
                x = self.prob.pred.model(k).step(&x, j);
                let p = self.prob.pred.regular.zmp(&x, ext[k + 1][axis]);
                plan.states[k + 1][axis] = x.into();
                plan.zmp[k + 1][axis] = p;
                let sq = |v: f64| v * v;
                cost += 0.5
                    * self.prob.pred.scale[k]
                    * (w.weight_jerk * sq(j)
                        + w.weight_velocity * sq(x[1] - st.velocity_ref_m_s[axis])
                        + w.weight_position * sq(x[0] - st.com_ref_m[axis])
                        + w.weight_zmp * sq(p - st.zmp_ref_m[axis]));
            }
        }
        plan.cost = cost;
        plan.valid = cost.is_finite()
            && plan.states[..=n]
                .iter()
                .all(|s| s.iter().flatten().all(|v| v.is_finite()));
        plan
    }
}

/// The representative problems of the benchmarks and tools (`benches/mpc.rs`,
/// `examples/mpc_problem.rs`, `scripts/bench-mpc`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReferenceProblem {
    /// Double support (ankles at (0, ±0.1) m), the CoM 0.03 m ahead moving forward at
    /// 0.1 m/s, references at rest over the ankles' midpoint.
    Standing,
    /// Single support on the left sole, the CoM 1 cm inside the ankle moving outwards and
    /// forwards (0.1, 0.1) m/s, references at rest over the ankle.
    SingleSupport,
    /// Double support, then the left foot alone from 0.25 s, then both feet again from
    /// 0.85 s with the right foot 0.15 m ahead: the polygon and the references change twice
    /// inside the horizon.
    SupportChange,
}

impl ReferenceProblem {
    /// The name used on command lines and in reports.
    pub fn name(self) -> &'static str {
        match self {
            Self::Standing => "standing",
            Self::SingleSupport => "single",
            Self::SupportChange => "change",
        }
    }

    /// The problem `name` names.
    pub fn from_name(name: &str) -> Option<Self> {
        [Self::Standing, Self::SingleSupport, Self::SupportChange]
            .into_iter()
            .find(|p| p.name() == name)
    }

    /// The problem's input for a robot with soles `sole_bounds_m` (left, right; as
    /// `FootPlacement::sole_bounds_m`) and the MPC `params`. allocates: no.
    pub fn input(self, sole_bounds_m: [[f64; 4]; 2], params: &MpcParams) -> MpcInput {
        use crate::support::{ConvexPolygon, FootPlacement};
        let foot = |i: usize, at: [f64; 2]| FootPlacement {
            ankle_xy_m: at,
            yaw_rad: 0.0,
            sole_bounds_m: sole_bounds_m[i],
        };
        let (left, right) = ([0.0, 0.1], [0.0, -0.1]);
        let both = |r: [f64; 2]| {
            let poly =
                ConvexPolygon::from_feet(&[foot(0, left), foot(1, r)]).expect("two finite feet");
            halfplanes_of(poly.vertices())
        };
        let single = {
            let poly = ConvexPolygon::from_feet(&[foot(0, left)]).expect("one finite foot");
            halfplanes_of(poly.vertices())
        };
        let mid = |r: [f64; 2]| [(left[0] + r[0]) / 2.0, (left[1] + r[1]) / 2.0];
        let base = MpcInput::default();
        match self {
            Self::Standing => MpcInput {
                com_m: [0.03, 0.0],
                com_vel_m_s: [0.1, 0.0],
                ..base
            }
            .with_every_step(MpcStep::at_rest(both(right), mid(right), mid(right))),
            Self::SingleSupport => MpcInput {
                com_m: [0.0, 0.09],
                com_vel_m_s: [0.1, 0.1],
                ..base
            }
            .with_every_step(MpcStep::at_rest(single, left, left)),
            Self::SupportChange => {
                let mut input = MpcInput {
                    com_m: [0.0, 0.0],
                    com_vel_m_s: [0.05, 0.05],
                    ..base
                };
                let ahead = [0.15, -0.1];
                for k in 0..params.horizon_steps {
                    let t = params.knot_time_s(k + 1);
                    input.steps[k] = if t < 0.25 {
                        MpcStep::at_rest(both(right), mid(right), mid(right))
                    } else if t < 0.85 {
                        MpcStep::at_rest(single, left, left)
                    } else {
                        MpcStep::at_rest(both(ahead), mid(ahead), mid(ahead))
                    };
                }
                input
            }
        }
    }
}
