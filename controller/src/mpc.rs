//! ZMP model-predictive control on the cart-table model ([`crate::cart_table`]), after Wieber
//! (2006): the decision variables are the CoM jerks of both axes over the horizon, condensed
//! (every predicted state is linear in the initial state and the jerks), and the QP is solved by
//! clarabel 0.11 (docs/mpc-solver.md).
//!
//! The objective per axis is `Σₖ ½[w_j·j_k² + w_v·(ċ_{k+1} − v_ref)² + w_c·(c_{k+1} − c_ref)² +
//! w_z·(p_{k+1} − p_ref)²]`; a known external force enters the ZMP output as a constant over the
//! horizon. The constraints, at every predicted step `k = 1..N`, keep the ZMP inside the support
//! polygon shrunk by [`MpcParams::zmp_margin_m`] (all [`MAX_EDGES`] half-planes, the two axes
//! coupled) and the ground reaction inside the inner friction pyramid `|m·c̈_k − f| ≤ μ·m·g/√2`
//! per axis.
//!
//! The solver is built once in [`Mpc::new`] with presolve and zero dropping disabled, so that the
//! problem data can be overwritten in place (docs/mpc-solver.md): the Hessian `P` depends on the
//! parameters only and is never touched again; `q` and `b` (state, references, polygon offsets,
//! force) are updated on every solve; `A` depends on the polygon normals only and is updated when
//! they change. Its sparsity pattern is fixed: every constraint row is dense over the
//! lower-triangular jerk columns of both axes, explicit zeros kept, and polygons with fewer edges
//! are padded with copies of their first edge ([`halfplanes_of`]).
//!
//! **[`Mpc::solve`] allocates**: clarabel's `solve()` makes a small heap allocation per call (its
//! timers). Measured with a counting allocator after warm-up: 1 allocation per solve (test
//! `solve_allocates_at_most_one_block_once_warm`), both when only `q`/`b` change and when `A` is
//! updated too. The MPC therefore runs on its own thread at [`MpcParams::rate_hz`], and the tick
//! thread only reads its latest [`MpcPlan`] (a `Copy` value) through [`MpcPlan::sample`], which
//! allocates nothing. (docs/mpc-solver.md: a balance MPC need not run at the servo rate.)
//!
//! Measured here (2 shared cores, other jobs running; criterion `cargo bench -p keel-controller
//! --bench mpc`, the standing problem of `examples/mpc_problem.rs`): median solve 0.46 ms at
//! horizon 10, 1.25 ms at 16, 2.7 ms at 20, 17 ms at 40 — 10 interior-point iterations, about
//! 60 % of the time in clarabel's iterative refinement. The rows are dense over the jerks and
//! there are 12 per step, so this is several times the docs/mpc-solver.md figure for the two-state
//! LIPM MPC. `scripts/bench-mpc`: SciPy SLSQP on the same QP at horizon 15 is about 10× slower
//! (analytic Jacobians) and 80× slower with finite-difference Jacobians (docs/mpc-solver.md).

// Index loops mirror the QP's matrix formulas (rows k, columns j, several arrays at once).
#![allow(clippy::needless_range_loop)]

use crate::cart_table::CartTable;
use crate::lipm::LipmError;
use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, NonnegativeConeT, SolverStatus};
use keel_daemon::RealtimeConfig;
use keel_robot::ConfigError;
use keel_robot::check::Fields;
use nalgebra::{DMatrix, Vector3};

/// Longest horizon, steps: plans are fixed-size arrays of this capacity.
pub const MAX_HORIZON: usize = 64;
/// Number of support-polygon half-planes in every problem (fewer are padded).
pub const MAX_EDGES: usize = 8;
/// Constraint rows per predicted step: the half-planes, then `+x, −x, +y, −y` friction rows.
const ROWS_PER_STEP: usize = MAX_EDGES + 4;

/// MPC configuration, the `[mpc]` section. Defaults are documented per field.
///
/// The default weights were chosen for the reference robot standing (h = 0.8 m, g = 9.81 m/s²,
/// m = 70 kg) in the closed loop of the tests (exact LIPM, re-solved every 10 ms): after a
/// 0.07 m/s velocity kick the CoM peaks 1.05 cm away and is back within 5 % of that after 1.24 s,
/// with no overshoot (test `default_weights_return_a_kicked_com_to_rest_well_damped`). From a
/// grid over w_j ∈ {1e-5..1e-2}, w_v ∈ {0.1, 1, 10}, w_c ∈ {1, 10, 100}, w_z ∈ {0, 1, 10}
/// (explored once with the tests' `settling` closed loop while tuning): the ratio w_c/w_v
/// (1/s²) sets the return, 10 being critically damped (w_c/w_v = 100 overshoots 5-14 %, 1 takes 3-4 s); w_z = 1 slightly slows
/// and smooths the return (larger w_z lengthens it); w_j only regularises (1e-5..1e-3 give the
/// same response, 1e-2 starts to lag), as in Wieber 2006 where it is small against the tracking
/// weights.
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MpcParams {
    /// Rate at which the MPC thread re-solves, Hz. Default 100.
    pub rate_hz: f64,
    /// Horizon length, steps, `1..=MAX_HORIZON`. Default 16 (1.6 s at the default sample).
    pub horizon_steps: usize,
    /// Sampling period of the prediction, s. Default 0.1.
    pub sample_s: f64,
    /// Shrink of the support polygon for the ZMP constraint, m. Default 0.02.
    pub zmp_margin_m: f64,
    /// Ground friction coefficient μ (inner pyramid `μ/√2` per axis). Default 0.6.
    pub friction_coefficient: f64,
    /// Weight of the squared jerk, 1/(m/s³)². Must be > 0. Default 1e-4.
    pub weight_jerk: f64,
    /// Weight of the squared CoM velocity error, 1/(m/s)². Default 1.0.
    pub weight_velocity: f64,
    /// Weight of the squared CoM position error, 1/m². Default 10.0.
    pub weight_position: f64,
    /// Weight of the squared ZMP error, 1/m². Default 1.0.
    pub weight_zmp: f64,
    /// A plan older than this is not used, s. Must be at least one MPC period. Default 0.05.
    pub max_plan_age_s: f64,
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
            weight_jerk: 1e-4,
            weight_velocity: 1.0,
            weight_position: 10.0,
            weight_zmp: 1.0,
            max_plan_age_s: 0.05,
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
    /// clarabel refused the problem at set-up.
    #[error("clarabel set-up failed: {0}")]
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
/// unused entries are copies of the first edge, so every problem has [`MAX_EDGES`] rows per step.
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
    for i in n..MAX_EDGES {
        out[i] = out[0];
    }
    (out, n)
}

/// One MPC problem: the measured state, the references and the support polygon.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MpcInput {
    /// Time of the measurement, s; the plan starts here.
    pub time_s: f64,
    /// CoM position, m.
    pub com_m: [f64; 2],
    /// CoM velocity, m/s.
    pub com_vel_m_s: [f64; 2],
    /// CoM acceleration, m/s² (for the LIPM: `ω²(c − p) + f/m`).
    pub com_acc_m_s2: [f64; 2],
    /// CoM position reference, m.
    pub com_ref_m: [f64; 2],
    /// CoM velocity reference, m/s.
    pub velocity_ref_m_s: [f64; 2],
    /// ZMP reference, m.
    pub zmp_ref_m: [f64; 2],
    /// Support polygon, not yet shrunk by the margin; entries from `edge_count` on are ignored
    /// (the first edge is used in their place).
    pub edges: [HalfPlane; MAX_EDGES],
    /// Number of valid entries in `edges`; 0 (no support) gives an invalid plan.
    pub edge_count: usize,
    /// Known horizontal external force on the CoM, N, held constant over the horizon.
    pub external_force_n: [f64; 2],
}

/// Outcome of a solve, from clarabel's [`SolverStatus`].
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

/// The result of one solve: the predicted trajectory from `time_s` over `steps` samples.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MpcPlan {
    /// The plan may be used (status Solved or AlmostSolved, all values finite).
    pub valid: bool,
    /// Solver outcome.
    pub status: MpcStatus,
    /// Start time of the plan (the input's `time_s`), s.
    pub time_s: f64,
    /// Sampling period, s.
    pub sample_s: f64,
    /// Number of steps planned.
    pub steps: usize,
    /// Predicted states per step `k = 0..=steps`, per axis `[c, ċ, c̈]` (m, m/s, m/s²);
    /// `states[0]` is the input state.
    pub states: [[[f64; 3]; 2]; MAX_HORIZON + 1],
    /// Jerk held over step `k`, per axis, m/s³.
    pub jerks: [[f64; 2]; MAX_HORIZON],
    /// ZMP at step `k = 0..=steps`, per axis, m.
    pub zmp: [[f64; 2]; MAX_HORIZON + 1],
    /// clarabel's solve time, s.
    pub solve_time_s: f64,
    /// Interior-point iterations.
    pub iterations: u32,
    /// The full objective value including its constant terms (≥ 0).
    pub cost: f64,
    /// LIPM natural frequency used by the ZMP output, 1/s.
    pub omega_per_s: f64,
    /// External force per unit mass in the ZMP output, m/s².
    pub external_accel_m_s2: [f64; 2],
}

impl MpcPlan {
    /// An invalid plan with status `status` starting at `time_s`. allocates: no, blocks: no.
    pub const fn invalid(time_s: f64, status: MpcStatus) -> Self {
        Self {
            valid: false,
            status,
            time_s,
            sample_s: 0.0,
            steps: 0,
            states: [[[0.0; 3]; 2]; MAX_HORIZON + 1],
            jerks: [[0.0; 2]; MAX_HORIZON],
            zmp: [[0.0; 2]; MAX_HORIZON + 1],
            solve_time_s: 0.0,
            iterations: 0,
            cost: 0.0,
            omega_per_s: 0.0,
            external_accel_m_s2: [0.0; 2],
        }
    }

    /// Whether the plan is valid and not older than `max_age_s` at `now_s`.
    /// allocates: no, blocks: no.
    pub fn usable_at(&self, now_s: f64, max_age_s: f64) -> bool {
        self.valid && now_s >= self.time_s && now_s - self.time_s <= max_age_s
    }

    /// The plan at absolute time `t_s`, by exact propagation of the cart-table model under the
    /// constant jerk of the interval containing `t_s`; `None` when the plan is invalid or `t_s`
    /// lies outside `[time_s, time_s + steps·sample_s]`. allocates: no, blocks: no.
    pub fn sample(&self, t_s: f64) -> Option<PlanPoint> {
        if !self.valid || self.steps == 0 || !t_s.is_finite() {
            return None;
        }
        let rel = t_s - self.time_s;
        let end = self.steps as f64 * self.sample_s;
        if !(0.0..=end).contains(&rel) {
            return None;
        }
        let k = ((rel / self.sample_s) as usize).min(self.steps - 1);
        let tau = (rel - k as f64 * self.sample_s).max(0.0);
        let w2 = self.omega_per_s * self.omega_per_s;
        let mut p = PlanPoint::default();
        for axis in 0..2 {
            let [c, v, a] = self.states[k][axis];
            let j = self.jerks[k][axis];
            let t2 = tau * tau;
            p.com_m[axis] = c + v * tau + a * t2 / 2.0 + j * t2 * tau / 6.0;
            p.com_vel_m_s[axis] = v + a * tau + j * t2 / 2.0;
            p.com_acc_m_s2[axis] = a + j * tau;
            p.zmp_m[axis] =
                p.com_m[axis] - (p.com_acc_m_s2[axis] - self.external_accel_m_s2[axis]) / w2;
        }
        Some(p)
    }
}

/// The QP of one problem in dense form, for tools and comparisons: minimise `½xᵀPx + qᵀx`
/// subject to `A·x ≤ b`, `x` = the x-axis jerks then the y-axis jerks.
#[derive(Debug, Clone, PartialEq)]
pub struct DenseQp {
    /// Full symmetric Hessian, row-major rows.
    pub p: Vec<Vec<f64>>,
    /// Linear term.
    pub q: Vec<f64>,
    /// Constraint matrix, row-major rows.
    pub a: Vec<Vec<f64>>,
    /// Constraint bound.
    pub b: Vec<f64>,
}

/// The ZMP MPC: condensed prediction, fixed-pattern QP, one clarabel solver reused.
pub struct Mpc {
    params: MpcParams,
    model: CartTable,
    steps: usize,
    omega2: f64,
    mass_kg: f64,
    /// Bound on |c̈ − f/m| per axis, m/s².
    accel_bound_m_s2: f64,
    /// Free response rows `A^k` (k = 1..=N) for position, velocity, acceleration and ZMP.
    free: [[[f64; 3]; MAX_HORIZON]; 4],
    /// Toeplitz jerk gains `(A^i·B)` for i = 0..N: position, velocity, acceleration, ZMP.
    gain: [[f64; MAX_HORIZON]; 4],
    p_csc: CscMatrix<f64>,
    a_csc: CscMatrix<f64>,
    q: Vec<f64>,
    b: Vec<f64>,
    normals: [[f64; 2]; MAX_EDGES],
    solver: DefaultSolver<f64>,
}

const POS: usize = 0;
const VEL: usize = 1;
const ACC: usize = 2;
const ZMP: usize = 3;

fn settings() -> DefaultSettings<f64> {
    // Data updates need presolve off and structural zeros kept (docs/mpc-solver.md); chordal
    // decomposition exists only with clarabel's "sdp" feature, which Keel does not enable.
    DefaultSettings {
        verbose: false,
        presolve_enable: false,
        input_sparse_dropzeros: false,
        ..DefaultSettings::default()
    }
}

impl Mpc {
    /// Builds the condensed problem and the solver for a CoM at `height_m` under `gravity_m_s2`
    /// of a robot of `mass_kg`. Allocates (start-up only).
    pub fn new(
        params: &MpcParams,
        height_m: f64,
        gravity_m_s2: f64,
        mass_kg: f64,
    ) -> Result<Self, MpcError> {
        params.validate(&Fields::new("<mpc parameters>", "mpc"))?;
        let model = CartTable::new(height_m, gravity_m_s2, params.sample_s)?;
        if !finite_positive(mass_kg) {
            return Err(MpcError::NonPositiveMass { mass_kg });
        }
        let n = params.horizon_steps;
        let omega2 = gravity_m_s2 / height_m;
        let to_zmp = |x: &Vector3<f64>| x[0] - x[2] / omega2;

        let mut free = [[[0.0; 3]; MAX_HORIZON]; 4];
        let mut gain = [[0.0; MAX_HORIZON]; 4];
        let mut ak = model.a;
        let mut akb = model.b;
        for k in 0..n {
            // free[..][k] is row block A^(k+1); gain[..][k] is A^k·B.
            for col in 0..3 {
                let column = ak.column(col).into_owned();
                free[POS][k][col] = column[0];
                free[VEL][k][col] = column[1];
                free[ACC][k][col] = column[2];
                free[ZMP][k][col] = to_zmp(&column);
            }
            gain[POS][k] = akb[0];
            gain[VEL][k] = akb[1];
            gain[ACC][k] = akb[2];
            gain[ZMP][k] = to_zmp(&akb);
            ak = model.a * ak;
            akb = model.a * akb;
        }

        // Hessian of one axis: w_j·I + Σ_w w·Uᵀ U over the Toeplitz prediction matrices.
        let weights = [
            params.weight_position,
            params.weight_velocity,
            0.0,
            params.weight_zmp,
        ];
        let mut h = DMatrix::<f64>::identity(n, n) * params.weight_jerk;
        for (out, &w) in weights.iter().enumerate() {
            if w == 0.0 {
                continue;
            }
            let u = DMatrix::from_fn(n, n, |k, j| if j <= k { gain[out][k - j] } else { 0.0 });
            h += u.transpose() * &u * w;
        }
        // Upper triangle of blockdiag(H, H), column by column.
        let (mut colptr, mut rowval, mut nzval) = (vec![0], Vec::new(), Vec::new());
        for block in 0..2 {
            for col in 0..n {
                for row in 0..=col {
                    rowval.push(block * n + row);
                    nzval.push(h[(row, col)]);
                }
                colptr.push(rowval.len());
            }
        }
        let p_csc = CscMatrix::new(2 * n, 2 * n, colptr, rowval, nzval);

        // Constraint pattern: column j of an axis meets every row of steps k > j (1-based k).
        let m = n * ROWS_PER_STEP;
        let (mut colptr, mut rowval) = (vec![0], Vec::new());
        for axis in 0..2 {
            for j in 0..n {
                for k in j..n {
                    let base = k * ROWS_PER_STEP;
                    for e in 0..MAX_EDGES {
                        rowval.push(base + e);
                    }
                    rowval.push(base + MAX_EDGES + 2 * axis);
                    rowval.push(base + MAX_EDGES + 2 * axis + 1);
                }
                colptr.push(rowval.len());
            }
        }
        let nnz = rowval.len();
        let a_csc = CscMatrix::new(m, 2 * n, colptr, rowval, vec![0.0; nnz]);

        let mut mpc = Self {
            params: params.clone(),
            model,
            steps: n,
            omega2,
            mass_kg,
            accel_bound_m_s2: params.friction_coefficient * gravity_m_s2 / std::f64::consts::SQRT_2,
            free,
            gain,
            p_csc,
            a_csc,
            q: vec![0.0; 2 * n],
            b: vec![0.0; m],
            normals: [[0.0; 2]; MAX_EDGES],
            // Replaced below, once the data are filled.
            solver: DefaultSolver::new(
                &CscMatrix::identity(1),
                &[0.0],
                &CscMatrix::zeros((1, 1)),
                &[0.0],
                &[NonnegativeConeT(1)],
                settings(),
            )
            .map_err(|e| MpcError::Solver(e.to_string()))?,
        };
        // Initial data: at rest at the origin inside a 1 m square.
        let (edges, edge_count) =
            halfplanes_of(&[[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]]);
        let input = MpcInput {
            edges,
            edge_count,
            ..MpcInput::default()
        };
        mpc.fill(&input);
        mpc.fill_a(&edges);
        mpc.solver = mpc.fresh_solver()?;
        Ok(mpc)
    }

    /// The parameters this MPC was built with.
    pub fn params(&self) -> &MpcParams {
        &self.params
    }

    /// The cart-table model of one axis at the MPC's sample period.
    pub fn model(&self) -> &CartTable {
        &self.model
    }

    fn fresh_solver(&self) -> Result<DefaultSolver<f64>, MpcError> {
        DefaultSolver::new(
            &self.p_csc,
            &self.q,
            &self.a_csc,
            &self.b,
            &[NonnegativeConeT(self.b.len())],
            settings(),
        )
        .map_err(|e| MpcError::Solver(e.to_string()))
    }

    /// The edge at index `e`, with unused entries replaced by the first edge.
    fn edge(input: &MpcInput, e: usize) -> HalfPlane {
        input.edges[if e < input.edge_count { e } else { 0 }]
    }

    /// Writes the constraint values of the polygon normals into the fixed pattern.
    fn fill_a(&mut self, edges: &[HalfPlane; MAX_EDGES]) {
        let n = self.steps;
        let mut idx = 0;
        let vals = &mut self.a_csc.nzval;
        for axis in 0..2 {
            for j in 0..n {
                for k in j..n {
                    let gz = self.gain[ZMP][k - j];
                    let ga = self.gain[ACC][k - j];
                    for edge in edges {
                        vals[idx] = edge.normal[axis] * gz;
                        idx += 1;
                    }
                    vals[idx] = ga;
                    vals[idx + 1] = -ga;
                    idx += 2;
                }
            }
        }
        for (dst, e) in self.normals.iter_mut().zip(edges) {
            *dst = e.normal;
        }
    }

    /// Writes `q` and `b` for `input` (edges already normalised and padded).
    fn fill(&mut self, input: &MpcInput) {
        let n = self.steps;
        let w = &self.params;
        let ext = input.external_force_n.map(|f| f / self.mass_kg);
        let mut edges = [HalfPlane::default(); MAX_EDGES];
        for (e, dst) in edges.iter_mut().enumerate() {
            *dst = Self::edge(input, e);
        }
        // Free (zero-jerk) responses at k = 1..=N per axis.
        let mut zmp_free = [[0.0; MAX_HORIZON]; 2];
        for axis in 0..2 {
            let x0 = [
                input.com_m[axis],
                input.com_vel_m_s[axis],
                input.com_acc_m_s2[axis],
            ];
            let dot = |r: &[f64; 3]| r[0] * x0[0] + r[1] * x0[1] + r[2] * x0[2];
            let mut res = [[0.0; MAX_HORIZON]; 4];
            for k in 0..n {
                let zf = dot(&self.free[ZMP][k]) + ext[axis] / self.omega2;
                zmp_free[axis][k] = zf;
                res[POS][k] = w.weight_position * (dot(&self.free[POS][k]) - input.com_ref_m[axis]);
                res[VEL][k] =
                    w.weight_velocity * (dot(&self.free[VEL][k]) - input.velocity_ref_m_s[axis]);
                res[ZMP][k] = w.weight_zmp * (zf - input.zmp_ref_m[axis]);
                // Friction rows: ±(a_free + T·Σ jerks) ∓ f/m ≤ bound.
                let af = dot(&self.free[ACC][k]);
                let base = k * ROWS_PER_STEP + MAX_EDGES + 2 * axis;
                self.b[base] = self.accel_bound_m_s2 + ext[axis] - af;
                self.b[base + 1] = self.accel_bound_m_s2 - ext[axis] + af;
            }
            // q_j = Σ_{k ≥ j} gain(k − j)·res_k.
            for j in 0..n {
                let mut s = 0.0;
                for k in j..n {
                    s += self.gain[POS][k - j] * res[POS][k]
                        + self.gain[VEL][k - j] * res[VEL][k]
                        + self.gain[ZMP][k - j] * res[ZMP][k];
                }
                self.q[axis * n + j] = s;
            }
        }
        let margin = self.params.zmp_margin_m;
        for k in 0..n {
            for (e, edge) in edges.iter().enumerate() {
                self.b[k * ROWS_PER_STEP + e] = edge.offset_m
                    - margin
                    - edge.normal[0] * zmp_free[0][k]
                    - edge.normal[1] * zmp_free[1][k];
            }
        }
    }

    /// Input with its edges padded and normalised, or `None` when it cannot be solved.
    fn prepare(input: &MpcInput) -> Option<MpcInput> {
        if input.edge_count == 0 || input.edge_count > MAX_EDGES {
            return None;
        }
        let finite2 = |v: [f64; 2]| v[0].is_finite() && v[1].is_finite();
        if !(input.time_s.is_finite()
            && finite2(input.com_m)
            && finite2(input.com_vel_m_s)
            && finite2(input.com_acc_m_s2)
            && finite2(input.com_ref_m)
            && finite2(input.velocity_ref_m_s)
            && finite2(input.zmp_ref_m)
            && finite2(input.external_force_n))
        {
            return None;
        }
        let mut out = *input;
        for e in 0..MAX_EDGES {
            let h = Self::edge(input, e);
            let len = h.normal[0].hypot(h.normal[1]);
            if !(len > 0.0 && len.is_finite() && h.offset_m.is_finite()) {
                return None;
            }
            out.edges[e] = HalfPlane {
                normal: [h.normal[0] / len, h.normal[1] / len],
                offset_m: h.offset_m / len,
            };
        }
        out.edge_count = MAX_EDGES;
        Some(out)
    }

    /// Solves the problem of `input` with the reused solver: `q` and `b` are overwritten, `A`
    /// only when the polygon normals changed. Never panics: a failure gives an invalid plan with
    /// its status. **allocates: yes** (clarabel, about one small block per call — run it on
    /// its own thread), blocks: no.
    pub fn solve(&mut self, input: &MpcInput) -> MpcPlan {
        let Some(input) = Self::prepare(input) else {
            return MpcPlan::invalid(input.time_s, MpcStatus::Other);
        };
        self.fill(&input);
        let normals_changed = self
            .normals
            .iter()
            .zip(&input.edges)
            .any(|(n, e)| *n != e.normal);
        if normals_changed {
            self.fill_a(&input.edges);
            if self.solver.update_A(&self.a_csc.nzval).is_err() {
                return MpcPlan::invalid(input.time_s, MpcStatus::Other);
            }
        }
        if self.solver.update_q(&self.q).is_err() || self.solver.update_b(&self.b).is_err() {
            return MpcPlan::invalid(input.time_s, MpcStatus::Other);
        }
        self.solver.solve();
        self.plan(&input)
    }

    /// Solves `input` with a solver built afresh from the same data (for checking that the
    /// in-place updates are equivalent). Allocates.
    #[cfg(test)]
    fn solve_fresh(&mut self, input: &MpcInput) -> MpcPlan {
        let input = Self::prepare(input).expect("valid input");
        self.fill(&input);
        self.fill_a(&input.edges);
        self.solver = self.fresh_solver().expect("solver");
        self.solver.solve();
        self.plan(&input)
    }

    /// The QP of `input` in dense form (tools and comparisons only; allocates). `None` when
    /// the input cannot be solved.
    pub fn dense_qp(&mut self, input: &MpcInput) -> Option<DenseQp> {
        let input = Self::prepare(input)?;
        self.fill(&input);
        self.fill_a(&input.edges);
        // Keep the solver in step with the data it is supposed to hold.
        self.solver.update_A(&self.a_csc.nzval).ok()?;
        let dense = |m: &CscMatrix<f64>, symmetric: bool| {
            let mut d = vec![vec![0.0; m.n]; m.m];
            for col in 0..m.n {
                for i in m.colptr[col]..m.colptr[col + 1] {
                    d[m.rowval[i]][col] = m.nzval[i];
                    if symmetric {
                        d[col][m.rowval[i]] = m.nzval[i];
                    }
                }
            }
            d
        };
        Some(DenseQp {
            p: dense(&self.p_csc, true),
            q: self.q.clone(),
            a: dense(&self.a_csc, false),
            b: self.b.clone(),
        })
    }

    /// The solver's last primal solution `x` (x-axis jerks, then y-axis) and its QP objective
    /// `½xᵀPx + qᵀx` (without the constant terms of [`MpcPlan::cost`]).
    pub fn last_solution(&self) -> (&[f64], f64) {
        (&self.solver.solution.x, self.solver.solution.obj_val)
    }

    /// Reads the solver's solution into a plan. allocates: no.
    fn plan(&self, input: &MpcInput) -> MpcPlan {
        let sol = &self.solver.solution;
        let status = MpcStatus::of(sol.status);
        let mut plan = MpcPlan::invalid(input.time_s, status);
        plan.solve_time_s = sol.solve_time;
        plan.iterations = sol.iterations;
        if !matches!(status, MpcStatus::Solved | MpcStatus::AlmostSolved) {
            return plan;
        }
        let n = self.steps;
        let ext = input.external_force_n.map(|f| f / self.mass_kg);
        plan.sample_s = self.params.sample_s;
        plan.steps = n;
        plan.omega_per_s = self.omega2.sqrt();
        plan.external_accel_m_s2 = ext;
        let w = &self.params;
        let mut cost = 0.0;
        for axis in 0..2 {
            let mut x = Vector3::new(
                input.com_m[axis],
                input.com_vel_m_s[axis],
                input.com_acc_m_s2[axis],
            );
            plan.states[0][axis] = x.into();
            plan.zmp[0][axis] = self.model.zmp(&x, ext[axis]);
            for k in 0..n {
                let j = sol.x[axis * n + k];
                plan.jerks[k][axis] = j;
                x = self.model.step(&x, j);
                let p = self.model.zmp(&x, ext[axis]);
                plan.states[k + 1][axis] = x.into();
                plan.zmp[k + 1][axis] = p;
                let sq = |v: f64| v * v;
                cost += 0.5
                    * (w.weight_jerk * sq(j)
                        + w.weight_velocity * sq(x[1] - input.velocity_ref_m_s[axis])
                        + w.weight_position * sq(x[0] - input.com_ref_m[axis])
                        + w.weight_zmp * sq(p - input.zmp_ref_m[axis]));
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

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::DVector;

    const H: f64 = 0.8;
    const G: f64 = 9.81;
    const M: f64 = 70.0;

    // The lib test binary has one global allocator, the counting one of the observer tests
    // (per-thread flag, so parallel tests do not disturb the count).
    use crate::observer::tests::counted;

    /// Counter-clockwise rectangle `[x0, x1] × [y0, y1]`.
    fn rect(x0: f64, x1: f64, y0: f64, y1: f64) -> ([HalfPlane; MAX_EDGES], usize) {
        halfplanes_of(&[[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
    }

    /// The reference robot's double support: ankles at (0, ±0.1), soles 0.14 front, 0.08 back,
    /// 0.05 inner and outer.
    fn double_support() -> ([HalfPlane; MAX_EDGES], usize) {
        rect(-0.08, 0.14, -0.15, 0.15)
    }

    fn input(
        c: [f64; 2],
        v: [f64; 2],
        a: [f64; 2],
        poly: ([HalfPlane; MAX_EDGES], usize),
    ) -> MpcInput {
        MpcInput {
            time_s: 1.0,
            com_m: c,
            com_vel_m_s: v,
            com_acc_m_s2: a,
            edges: poly.0,
            edge_count: poly.1,
            ..MpcInput::default()
        }
    }

    fn mpc(params: &MpcParams) -> Mpc {
        Mpc::new(params, H, G, M).unwrap()
    }

    /// Independent closed form of one axis: prediction matrices by stepping the cart-table
    /// model with unit jerk impulses, then the normal equations of the same cost.
    fn least_squares_axis(p: &MpcParams, input: &MpcInput, axis: usize) -> DVector<f64> {
        let n = p.horizon_steps;
        let ct = CartTable::new(H, G, p.sample_s).unwrap();
        let ext = input.external_force_n[axis] / M;
        let outputs = |x0: Vector3<f64>, u: &DVector<f64>, with_ext: bool| {
            let mut x = x0;
            let (mut c, mut v, mut z) = (DVector::zeros(n), DVector::zeros(n), DVector::zeros(n));
            for k in 0..n {
                x = ct.step(&x, u[k]);
                c[k] = x[0];
                v[k] = x[1];
                z[k] = ct.zmp(&x, if with_ext { ext } else { 0.0 });
            }
            (c, v, z)
        };
        let x0 = Vector3::new(
            input.com_m[axis],
            input.com_vel_m_s[axis],
            input.com_acc_m_s2[axis],
        );
        let (fc, fv, fz) = outputs(x0, &DVector::zeros(n), true);
        let (mut gc, mut gv, mut gz) = (
            DMatrix::zeros(n, n),
            DMatrix::zeros(n, n),
            DMatrix::zeros(n, n),
        );
        for j in 0..n {
            let mut e = DVector::zeros(n);
            e[j] = 1.0;
            let (c, v, z) = outputs(Vector3::zeros(), &e, false);
            gc.set_column(j, &c);
            gv.set_column(j, &v);
            gz.set_column(j, &z);
        }
        let ones = DVector::from_element(n, 1.0);
        let rc = fc - &ones * input.com_ref_m[axis];
        let rv = fv - &ones * input.velocity_ref_m_s[axis];
        let rz = fz - &ones * input.zmp_ref_m[axis];
        let hess = DMatrix::identity(n, n) * p.weight_jerk
            + gc.transpose() * &gc * p.weight_position
            + gv.transpose() * &gv * p.weight_velocity
            + gz.transpose() * &gz * p.weight_zmp;
        let grad = gc.transpose() * rc * p.weight_position
            + gv.transpose() * rv * p.weight_velocity
            + gz.transpose() * rz * p.weight_zmp;
        hess.cholesky().unwrap().solve(&(-grad))
    }

    fn margin_of(plan: &MpcPlan, input: &MpcInput, margin: f64, k: usize) -> f64 {
        let p = plan.zmp[k];
        input.edges[..input.edge_count]
            .iter()
            .map(|e| e.offset_m - margin - (e.normal[0] * p[0] + e.normal[1] * p[1]))
            .fold(f64::INFINITY, f64::min)
    }

    #[test]
    fn halfplanes_of_a_rectangle_are_its_four_outward_edges_padded() {
        let (h, n) = rect(-0.08, 0.14, -0.15, 0.15);
        assert_eq!(n, 4);
        let expect = [
            ([0.0, -1.0], 0.15),
            ([1.0, 0.0], 0.14),
            ([0.0, 1.0], 0.15),
            ([-1.0, 0.0], 0.08),
        ];
        for (i, (normal, offset)) in expect.iter().enumerate() {
            assert!(
                (h[i].normal[0] - normal[0]).abs() < 1e-15,
                "{i}: {:?}",
                h[i]
            );
            assert!(
                (h[i].normal[1] - normal[1]).abs() < 1e-15,
                "{i}: {:?}",
                h[i]
            );
            assert!((h[i].offset_m - offset).abs() < 1e-15, "{i}: {:?}", h[i]);
        }
        for e in &h[4..] {
            assert_eq!(*e, h[0]);
        }
        // A triangle: a point inside meets every half-plane, one outside violates one.
        let (t, n) = halfplanes_of(&[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]);
        assert_eq!(n, 3);
        let inside = |p: [f64; 2]| {
            t.iter()
                .all(|e| e.normal[0] * p[0] + e.normal[1] * p[1] <= e.offset_m)
        };
        assert!(inside([0.2, 0.2]));
        assert!(!inside([0.6, 0.6]));
        assert!(!inside([-0.01, 0.5]));
        // Degenerate hulls have no half-planes.
        assert_eq!(halfplanes_of(&[[0.0, 0.0], [1.0, 0.0]]).1, 0);
        assert_eq!(halfplanes_of(&[]).1, 0);
    }

    #[test]
    fn unconstrained_solution_equals_the_normal_equations() {
        let params = MpcParams {
            friction_coefficient: 1e3,
            ..MpcParams::default()
        };
        let mut m = mpc(&params);
        let mut inp = input(
            [0.03, -0.01],
            [0.1, 0.05],
            [0.2, -0.1],
            rect(-100.0, 100.0, -100.0, 100.0),
        );
        inp.com_ref_m = [0.01, 0.0];
        inp.velocity_ref_m_s = [0.02, 0.0];
        inp.zmp_ref_m = [0.01, -0.005];
        inp.external_force_n = [10.0, -5.0];
        let plan = m.solve(&inp);
        assert_eq!(plan.status, MpcStatus::Solved);
        assert!(plan.valid);
        for axis in 0..2 {
            let u = least_squares_axis(&params, &inp, axis);
            let scale = u.amax();
            assert!(scale > 0.1, "the problem must ask for real jerks: {scale}");
            for k in 0..params.horizon_steps {
                assert!(
                    (plan.jerks[k][axis] - u[k]).abs() < 1e-6 * scale,
                    "axis {axis}, step {k}: {} vs {}",
                    plan.jerks[k][axis],
                    u[k]
                );
            }
        }
    }

    #[test]
    fn tight_polygon_and_friction_bounds_hold_on_every_predicted_step() {
        let params = MpcParams {
            friction_coefficient: 0.04,
            zmp_margin_m: 0.01,
            ..MpcParams::default()
        };
        let bound = 0.04 * G / std::f64::consts::SQRT_2;
        let mut m = mpc(&params);
        let mut inp = input(
            [0.0, -0.01],
            [0.1, -0.05],
            [0.0, 0.0],
            rect(-0.03, 0.05, -0.04, 0.04),
        );
        inp.external_force_n = [-7.0, 0.0];
        let ext = -7.0 / M;
        let plan = m.solve(&inp);
        assert!(plan.valid, "{:?}", plan.status);
        let tol = 1e-6;
        let (mut min_margin, mut max_friction) = (f64::INFINITY, 0.0f64);
        for k in 1..=params.horizon_steps {
            let margin = margin_of(&plan, &inp, params.zmp_margin_m, k);
            assert!(
                margin >= -tol,
                "step {k}: ZMP {:?} outside by {margin}",
                plan.zmp[k]
            );
            min_margin = min_margin.min(margin);
            for axis in 0..2 {
                let f = (plan.states[k][axis][2] - if axis == 0 { ext } else { 0.0 }).abs();
                assert!(
                    f <= bound + tol,
                    "step {k} axis {axis}: |c̈ − f/m| = {f} > {bound}"
                );
                max_friction = max_friction.max(f);
            }
        }
        // Both constraint kinds are active: otherwise the test would pin nothing.
        assert!(min_margin < 1e-5, "{min_margin}");
        assert!(max_friction > bound - 1e-5, "{max_friction} vs {bound}");
        // And the unconstrained optimum of the same problem violates them.
        let mut loose = mpc(&MpcParams {
            friction_coefficient: 1e3,
            ..params.clone()
        });
        let free = loose.solve(&MpcInput {
            edges: rect(-100.0, 100.0, -100.0, 100.0).0,
            ..inp
        });
        assert!(
            (1..=params.horizon_steps)
                .any(|k| margin_of(&free, &inp, params.zmp_margin_m, k) < -1e-3)
        );
    }

    #[test]
    fn plan_states_agree_with_stepping_the_cart_table() {
        let params = MpcParams::default();
        let mut m = mpc(&params);
        let mut inp = input([0.03, 0.01], [0.1, -0.05], [0.1, 0.0], double_support());
        inp.external_force_n = [-20.0, 5.0];
        let plan = m.solve(&inp);
        assert!(plan.valid);
        let ct = CartTable::new(H, G, params.sample_s).unwrap();
        let half = CartTable::new(H, G, params.sample_s / 2.0).unwrap();
        for axis in 0..2 {
            let ext = inp.external_force_n[axis] / M;
            let mut x = Vector3::new(
                inp.com_m[axis],
                inp.com_vel_m_s[axis],
                inp.com_acc_m_s2[axis],
            );
            for k in 0..plan.steps {
                let t = plan.time_s + k as f64 * plan.sample_s;
                // Mid-interval sample: half a period of the same jerk.
                let mid = half.step(&x, plan.jerks[k][axis]);
                let s = plan.sample(t + plan.sample_s / 2.0).unwrap();
                assert!((s.com_m[axis] - mid[0]).abs() < 1e-12, "{k}");
                assert!((s.com_vel_m_s[axis] - mid[1]).abs() < 1e-12, "{k}");
                assert!((s.com_acc_m_s2[axis] - mid[2]).abs() < 1e-12, "{k}");
                assert!((s.zmp_m[axis] - ct.zmp(&mid, ext)).abs() < 1e-12, "{k}");
                x = ct.step(&x, plan.jerks[k][axis]);
                for i in 0..3 {
                    assert!(
                        (plan.states[k + 1][axis][i] - x[i]).abs() < 1e-12,
                        "axis {axis} step {k} component {i}"
                    );
                }
                assert!((plan.zmp[k + 1][axis] - ct.zmp(&x, ext)).abs() < 1e-12);
                let at_knot = plan.sample(t + plan.sample_s).unwrap();
                assert!((at_knot.com_m[axis] - x[0]).abs() < 1e-12);
            }
        }
        let end = plan.time_s + plan.steps as f64 * plan.sample_s;
        assert!(plan.sample(end).is_some());
        assert!(plan.sample(end + 1e-9).is_none());
        assert!(plan.sample(plan.time_s - 1e-9).is_none());
        assert!(plan.sample(f64::NAN).is_none());
        assert!(
            MpcPlan::invalid(0.0, MpcStatus::Other)
                .sample(0.0)
                .is_none()
        );
    }

    /// Time (s), CoM position (m) and velocity (m/s) of a closed-loop sample.
    type Sample = (f64, [f64; 2], [f64; 2]);

    /// Closed loop on an exact LIPM: every `dt_s` the MPC is solved on the LIPM state and the
    /// ZMP it plans for the end of the interval is held over it. Returns the CoM history
    /// (t, [c], [ċ]) and the applied ZMPs.
    fn closed_loop(
        params: &MpcParams,
        v0: [f64; 2],
        duration_s: f64,
    ) -> (Vec<Sample>, Vec<[f64; 2]>) {
        let dt = 0.01;
        let mut m = mpc(params);
        let lipm = crate::lipm::Lipm::new(H, G, dt).unwrap();
        let w2 = G / H;
        let poly = double_support();
        let mut x = [
            nalgebra::Vector2::new(0.0, v0[0]),
            nalgebra::Vector2::new(0.0, v0[1]),
        ];
        let mut p = [0.0, 0.0];
        let (mut hist, mut zmps) = (Vec::new(), Vec::new());
        let steps = (duration_s / dt).round() as usize;
        for i in 0..steps {
            let t = i as f64 * dt;
            let inp = MpcInput {
                time_s: t,
                com_m: [x[0][0], x[1][0]],
                com_vel_m_s: [x[0][1], x[1][1]],
                com_acc_m_s2: [w2 * (x[0][0] - p[0]), w2 * (x[1][0] - p[1])],
                edges: poly.0,
                edge_count: poly.1,
                ..MpcInput::default()
            };
            let plan = m.solve(&inp);
            assert!(plan.valid, "t = {t}: {:?}", plan.status);
            p = plan.sample(t + dt).unwrap().zmp_m;
            zmps.push(p);
            for axis in 0..2 {
                x[axis] = lipm.step(&x[axis], p[axis]);
            }
            hist.push((t + dt, [x[0][0], x[1][0]], [x[0][1], x[1][1]]));
        }
        (hist, zmps)
    }

    #[test]
    fn closed_loop_on_a_lipm_brings_a_kicked_com_back_to_rest_inside_the_polygon() {
        let params = MpcParams::default();
        let (hist, zmps) = closed_loop(&params, [0.1, 0.1], 2.5);
        // Within 1 cm of rest from 2 s on.
        for &(t, c, v) in hist.iter().filter(|h| h.0 >= 2.0 - 1e-9) {
            assert!(c[0].hypot(c[1]) < 0.01, "t = {t}: c = {c:?}");
            assert!(v[0].hypot(v[1]) < 0.02, "t = {t}: v = {v:?}");
        }
        // The kick moved it measurably first (else "back" means nothing).
        let peak = hist.iter().map(|h| h.1[0].abs()).fold(0.0, f64::max);
        assert!(peak > 0.015, "{peak}");
        let (edges, n) = double_support();
        for (i, p) in zmps.iter().enumerate() {
            for e in &edges[..n] {
                let s = e.normal[0] * p[0] + e.normal[1] * p[1] - e.offset_m;
                assert!(s <= 1e-6, "tick {i}: ZMP {p:?} outside the polygon");
            }
        }
    }

    /// Settling metrics of the x axis after a kick `v0`: (peak |c|, overshoot past zero
    /// as a fraction of the peak, time after which |c| stays under 5 % of the peak).
    fn settling(params: &MpcParams, v0: f64) -> (f64, f64, f64) {
        let (hist, _) = closed_loop(params, [v0, 0.0], 4.0);
        let peak = hist.iter().map(|h| h.1[0]).fold(0.0, f64::max);
        let under = -hist.iter().map(|h| h.1[0]).fold(0.0, f64::min);
        let settle = hist
            .iter()
            .rev()
            .find(|h| h.1[0].abs() > 0.05 * peak)
            .map_or(0.0, |h| h.0);
        (peak, under / peak, settle)
    }

    #[test]
    fn default_weights_return_a_kicked_com_to_rest_well_damped() {
        let (peak, overshoot, settle) = settling(&MpcParams::default(), 0.07);
        assert!(peak > 0.005, "{peak}");
        assert!(overshoot < 0.1, "overshoot {overshoot}");
        assert!((0.7..=1.6).contains(&settle), "settling time {settle} s");
    }

    #[test]
    fn updated_solver_gives_the_answer_of_a_freshly_built_one() {
        let params = MpcParams::default();
        let mut reused = mpc(&params);
        // Different states and polygons first, so q, b and A have all been overwritten.
        for (c, poly) in [
            ([0.01, 0.0], rect(-0.1, 0.1, -0.1, 0.1)),
            ([0.05, -0.02], double_support()),
            (
                [-0.02, 0.03],
                halfplanes_of(&[
                    [-0.1, -0.1],
                    [0.12, -0.05],
                    [0.1, 0.1],
                    [-0.08, 0.12],
                    [-0.12, 0.0],
                ]),
            ),
        ] {
            assert!(reused.solve(&input(c, [0.05, 0.0], [0.0, 0.0], poly)).valid);
        }
        let mut inp = input(
            [0.01, -0.01],
            [0.05, 0.03],
            [0.1, 0.0],
            // Tilted edges: normals unlike any polygon before, so A must be rewritten.
            halfplanes_of(&[[-0.05, -0.07], [0.06, -0.06], [0.05, 0.05], [-0.06, 0.04]]),
        );
        inp.external_force_n = [5.0, -3.0];
        inp.zmp_ref_m = [0.005, 0.0];
        let a = reused.solve(&inp);
        let mut fresh = mpc(&params);
        let b = fresh.solve_fresh(&inp);
        assert!(a.valid && b.valid, "{:?} {:?}", a.status, b.status);
        for k in 0..params.horizon_steps {
            for axis in 0..2 {
                assert!(
                    (a.jerks[k][axis] - b.jerks[k][axis]).abs() < 1e-6,
                    "step {k} axis {axis}: {} vs {}",
                    a.jerks[k][axis],
                    b.jerks[k][axis]
                );
            }
        }
        assert!((a.cost - b.cost).abs() < 1e-8 * (1.0 + b.cost.abs()));
        // The polygon matters here: solved with the previous polygon the answer differs.
        let other = reused.solve(&MpcInput {
            edges: rect(-0.05, 0.06, -0.07, 0.05).0,
            edge_count: 4,
            ..inp
        });
        assert!(
            (0..params.horizon_steps).any(|k| (other.jerks[k][0] - a.jerks[k][0]).abs() > 1e-3)
        );
    }

    #[test]
    fn solve_allocates_at_most_one_block_once_warm() {
        let mut m = mpc(&MpcParams::default());
        let polys = [double_support(), rect(-0.05, 0.06, -0.07, 0.05)];
        let inputs: Vec<MpcInput> = (0..200)
            .map(|i| {
                let s = i as f64 * 1e-3;
                input(
                    [0.01 + s * 0.01, -s * 0.01],
                    [0.05 - s * 0.05, 0.02],
                    [0.0, 0.0],
                    polys[(i / 50) % 2],
                )
            })
            .collect();
        for inp in &inputs[..5] {
            m.solve(inp);
        }
        let (valid, allocs) = counted(|| inputs.iter().filter(|inp| m.solve(inp).valid).count());
        assert_eq!(valid, inputs.len());
        // docs/mpc-solver.md: one small allocation per clarabel solve (its timers), none of Keel's.
        assert!(
            allocs <= inputs.len() as u64,
            "{allocs} allocations in {} solves",
            inputs.len()
        );
        eprintln!(
            "allocations per solve: {}",
            allocs as f64 / inputs.len() as f64
        );
        // The counter works.
        let (_, n) = counted(|| std::hint::black_box(vec![0u8; 8]));
        assert!(n >= 1);
    }

    #[test]
    fn unsolvable_inputs_give_invalid_plans_without_panicking() {
        let mut m = mpc(&MpcParams::default());
        let good = input([0.0, 0.0], [0.0, 0.0], [0.0, 0.0], double_support());
        let no_support = MpcInput {
            edge_count: 0,
            ..good
        };
        let p = m.solve(&no_support);
        assert!(!p.valid);
        assert_eq!(p.status, MpcStatus::Other);
        let nan = MpcInput {
            com_m: [f64::NAN, 0.0],
            ..good
        };
        assert!(!m.solve(&nan).valid);
        // Polygon narrower than twice the margin: nothing is left after shrinking.
        let empty = input(
            [0.0, 0.0],
            [0.0, 0.0],
            [0.0, 0.0],
            rect(-0.01, 0.01, -0.1, 0.1),
        );
        let p = m.solve(&empty);
        assert!(!p.valid);
        assert_ne!(p.status, MpcStatus::Solved);
        assert!(p.sample(p.time_s).is_none());
        // The solver recovers on the next good problem.
        let p = m.solve(&good);
        assert!(p.valid, "{:?}", p.status);
        assert_eq!(p.status.as_u32(), 0);
    }

    #[test]
    fn params_validation_names_the_field() {
        assert_eq!(
            MpcParams::default().validate(&Fields::new("t", "mpc")),
            Ok(())
        );
        let cases: [(&str, MpcParams); 10] = [
            (
                "rate_hz",
                MpcParams {
                    rate_hz: 0.0,
                    ..Default::default()
                },
            ),
            (
                "horizon_steps",
                MpcParams {
                    horizon_steps: 0,
                    ..Default::default()
                },
            ),
            (
                "horizon_steps",
                MpcParams {
                    horizon_steps: MAX_HORIZON + 1,
                    ..Default::default()
                },
            ),
            (
                "sample_s",
                MpcParams {
                    sample_s: f64::NAN,
                    ..Default::default()
                },
            ),
            (
                "zmp_margin_m",
                MpcParams {
                    zmp_margin_m: -0.01,
                    ..Default::default()
                },
            ),
            (
                "friction_coefficient",
                MpcParams {
                    friction_coefficient: 0.0,
                    ..Default::default()
                },
            ),
            (
                "weight_jerk",
                MpcParams {
                    weight_jerk: 0.0,
                    ..Default::default()
                },
            ),
            (
                "weight_velocity",
                MpcParams {
                    weight_velocity: -1.0,
                    ..Default::default()
                },
            ),
            (
                "weight_zmp",
                MpcParams {
                    weight_zmp: f64::INFINITY,
                    ..Default::default()
                },
            ),
            (
                "max_plan_age_s",
                MpcParams {
                    max_plan_age_s: 0.001,
                    ..Default::default()
                },
            ),
        ];
        for (field, p) in cases {
            let got = p.validate(&Fields::new("t", "mpc")).unwrap_err();
            assert_eq!(got.field, format!("mpc.{field}"), "{got}");
            let e = Mpc::new(&p, H, G, M).err().unwrap();
            assert!(e.to_string().contains(&format!("mpc.{field}:")), "{e}");
        }
        assert!(matches!(
            Mpc::new(&MpcParams::default(), H, G, 0.0),
            Err(MpcError::NonPositiveMass { .. })
        ));
        assert!(matches!(
            Mpc::new(&MpcParams::default(), -H, G, M),
            Err(MpcError::Model(LipmError::NonPositiveHeight { .. }))
        ));
        // Config parsing: defaults fill the gaps, unknown fields are refused by name.
        let p: MpcParams = toml::from_str("horizon_steps = 20\nweight_zmp = 2.0").unwrap();
        assert_eq!((p.horizon_steps, p.weight_zmp, p.sample_s), (20, 2.0, 0.1));
        let e = toml::from_str::<MpcParams>("horizon = 20").unwrap_err();
        assert!(e.to_string().contains("horizon"), "{e}");
    }

    #[test]
    fn status_mapping_covers_clarabel_outcomes() {
        assert_eq!(MpcStatus::of(SolverStatus::Solved), MpcStatus::Solved);
        assert_eq!(
            MpcStatus::of(SolverStatus::AlmostSolved),
            MpcStatus::AlmostSolved
        );
        assert_eq!(
            MpcStatus::of(SolverStatus::PrimalInfeasible),
            MpcStatus::Infeasible
        );
        assert_eq!(
            MpcStatus::of(SolverStatus::AlmostDualInfeasible),
            MpcStatus::Infeasible
        );
        assert_eq!(
            MpcStatus::of(SolverStatus::MaxIterations),
            MpcStatus::MaxIterations
        );
        assert_eq!(MpcStatus::of(SolverStatus::MaxTime), MpcStatus::MaxTime);
        assert_eq!(
            MpcStatus::of(SolverStatus::InsufficientProgress),
            MpcStatus::NumericalError
        );
        assert_eq!(MpcStatus::of(SolverStatus::Unsolved), MpcStatus::Other);
        assert_eq!(MpcStatus::Other.as_u32(), 6);
    }
}
