//! The MPC's QP in sparse form, solved by clarabel 0.11 (`solver = "clarabel"`).
//!
//! Variables per interval `k`: the jerks `u_k` of both axes, then the state at knot `k + 1` of
//! each axis `[c, ċ, c̈]` (8 per interval, in time order, so the KKT matrix is banded). The
//! dynamics are equality rows (`x_{k+1} − A_k·x_k − B_k·u_k = 0`, the initial state on the
//! right-hand side); the ZMP rows of a knot touch only its states (`c` and `c̈` of both
//! axes); the friction rows one `c̈` each. A polygon with fewer edges has fewer rows: the
//! sparsity pattern depends on the edge counts over the horizon, so the solver is rebuilt
//! (allocating) when that pattern changes and updated in place otherwise (`update_q`,
//! `update_b` every solve, `update_A` when a normal changed; `P` never changes).

use super::{FRICTION_ROWS, MAX_EDGES, MAX_HORIZON, MpcInput, MpcStep, Problem};
use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSolver, IPSolver, NonnegativeConeT, SolverStatus, SupportedConeT,
    ZeroConeT,
};

/// Variables per interval.
const VARS: usize = 8;

fn u_var(k: usize, axis: usize) -> usize {
    VARS * k + axis
}

fn x_var(k: usize, axis: usize, comp: usize) -> usize {
    VARS * k + 2 + 3 * axis + comp
}

/// clarabel's settings for this problem, chosen by measurement (`examples/mpc_clarabel_settings`,
/// docs/mpc-solver.md): presolve off and structural zeros kept (needed for in-place updates);
/// iterative refinement off, which halves the solve time and moves the optimum's cost by less
/// than 1e-10 (the KKT system of this well-scaled QP is solved accurately by one LDLᵀ solve).
/// Tolerances, static regularisation, equilibration and step length stay at clarabel's
/// defaults: loosening the tolerances saves one iteration of eight at 1e-8 less accuracy, the
/// others only cost time. The direct solver is QDLDL (faer is an optional clarabel feature
/// that Keel does not build).
pub fn settings() -> DefaultSettings<f64> {
    DefaultSettings {
        verbose: false,
        presolve_enable: false,
        input_sparse_dropzeros: false,
        iterative_refinement_enable: false,
        ..DefaultSettings::default()
    }
}

/// The sparse QP of one problem, as clarabel gets it, for tools: minimise
/// `½xᵀPx + qᵀx + constant` subject to `A_eq·x = b_eq`, `A_in·x ≤ b_in`. Matrices as
/// `(row, column, value)` triplets; `P` upper triangle only.
#[derive(Debug, Clone, PartialEq)]
pub struct SparseExport {
    /// Number of variables.
    pub n: usize,
    /// Hessian, upper triangle.
    pub p: Vec<(usize, usize, f64)>,
    /// Linear term.
    pub q: Vec<f64>,
    /// Constant term.
    pub constant: f64,
    /// Equality rows.
    pub a_eq: Vec<(usize, usize, f64)>,
    /// Equality right-hand sides.
    pub b_eq: Vec<f64>,
    /// Inequality rows.
    pub a_in: Vec<(usize, usize, f64)>,
    /// Inequality bounds.
    pub b_in: Vec<f64>,
    /// Index of the jerk of interval `k`, axis `a`, at `[a·N + k]`.
    pub jerk_index: Vec<usize>,
}

/// Visits the non-zeros of `A` column by column, rows ascending: `entry(row, value)` per
/// non-zero, `end()` after each column. Equality rows `0..6N`, then per step its edges and
/// its four friction rows.
fn walk_a(
    prob: &Problem,
    steps: &[MpcStep],
    mut entry: impl FnMut(usize, f64),
    mut end: impl FnMut(),
) {
    let pred = &prob.pred;
    let n = pred.steps;
    let w2 = pred.omega2;
    let mut ineq_base = [0usize; MAX_HORIZON];
    let mut row = 6 * n;
    for k in 0..n {
        ineq_base[k] = row;
        row += steps[k].edge_count + FRICTION_ROWS;
    }
    for k in 0..n {
        let bk = pred.model(k).b;
        for axis in 0..2 {
            for comp in 0..3 {
                entry(6 * k + 3 * axis + comp, -bk[comp]);
            }
            end();
        }
        for axis in 0..2 {
            for comp in 0..3 {
                entry(6 * k + 3 * axis + comp, 1.0);
                if k + 1 < n {
                    let a = pred.model(k + 1).a;
                    for r in 0..=comp {
                        entry(6 * (k + 1) + 3 * axis + r, -a[(r, comp)]);
                    }
                }
                let st = &steps[k];
                match comp {
                    0 => {
                        for e in 0..st.edge_count {
                            entry(ineq_base[k] + e, st.edges[e].normal[axis]);
                        }
                    }
                    2 => {
                        for e in 0..st.edge_count {
                            entry(ineq_base[k] + e, -st.edges[e].normal[axis] / w2);
                        }
                        let f = ineq_base[k] + st.edge_count + 2 * axis;
                        entry(f, 1.0);
                        entry(f + 1, -1.0);
                    }
                    _ => {}
                }
                end();
            }
        }
    }
}

/// Writes `q` (its length is the variable count) and `b` for `input`; returns the constant.
fn fill_qb(
    prob: &Problem,
    input: &MpcInput,
    steps: &[MpcStep],
    q: &mut [f64],
    b: &mut [f64],
) -> f64 {
    let pred = &prob.pred;
    let w = &prob.params;
    let n = pred.steps;
    let w2 = pred.omega2;
    let mut constant = 0.0;
    q.fill(0.0);
    let a0 = pred.model(0).a;
    for axis in 0..2 {
        let x0 = nalgebra::Vector3::from(Problem::x0(input, axis));
        let ax0 = a0 * x0;
        for comp in 0..3 {
            b[3 * axis + comp] = ax0[comp];
        }
    }
    for i in 6..6 * n {
        b[i] = 0.0;
    }
    let mut row = 6 * n;
    for k in 0..n {
        let s = pred.scale[k];
        let st = &steps[k];
        let ext = st.external_force_n.map(|f| f / prob.mass_kg);
        let fw = ext.map(|e| e / w2);
        for axis in 0..2 {
            let dz = fw[axis] - st.zmp_ref_m[axis];
            q[x_var(k, axis, 0)] =
                s * (-w.weight_position * st.com_ref_m[axis] + w.weight_zmp * dz);
            q[x_var(k, axis, 1)] = -s * w.weight_velocity * st.velocity_ref_m_s[axis];
            q[x_var(k, axis, 2)] = -s * w.weight_zmp * dz / w2;
            constant += 0.5
                * s
                * (w.weight_position * st.com_ref_m[axis].powi(2)
                    + w.weight_velocity * st.velocity_ref_m_s[axis].powi(2)
                    + w.weight_zmp * dz * dz);
        }
        for e in 0..st.edge_count {
            let h = st.edges[e];
            b[row] = h.offset_m - w.zmp_margin_m - h.normal[0] * fw[0] - h.normal[1] * fw[1];
            row += 1;
        }
        for axis in 0..2 {
            b[row] = prob.accel_bound_m_s2 + ext[axis];
            b[row + 1] = prob.accel_bound_m_s2 - ext[axis];
            row += 2;
        }
    }
    constant
}

/// `P`, upper triangle, column by column.
fn build_p(prob: &Problem) -> CscMatrix<f64> {
    let pred = &prob.pred;
    let w = &prob.params;
    let n = pred.steps;
    let w2 = pred.omega2;
    let (mut colptr, mut rowval, mut nzval) = (vec![0], Vec::new(), Vec::new());
    let push = |r: usize, v: f64, rowval: &mut Vec<usize>, nzval: &mut Vec<f64>| {
        rowval.push(r);
        nzval.push(v);
    };
    for k in 0..n {
        let s = pred.scale[k];
        for axis in 0..2 {
            push(u_var(k, axis), s * w.weight_jerk, &mut rowval, &mut nzval);
            colptr.push(rowval.len());
        }
        for axis in 0..2 {
            let c = x_var(k, axis, 0);
            push(
                c,
                s * (w.weight_position + w.weight_zmp),
                &mut rowval,
                &mut nzval,
            );
            colptr.push(rowval.len());
            push(c + 1, s * w.weight_velocity, &mut rowval, &mut nzval);
            colptr.push(rowval.len());
            push(c, -s * w.weight_zmp / w2, &mut rowval, &mut nzval);
            push(c + 2, s * w.weight_zmp / (w2 * w2), &mut rowval, &mut nzval);
            colptr.push(rowval.len());
        }
    }
    let nv = VARS * n;
    CscMatrix::new(nv, nv, colptr, rowval, nzval)
}

fn build_a(prob: &Problem, steps: &[MpcStep]) -> CscMatrix<f64> {
    let n = prob.pred.steps;
    let m: usize = 6 * n
        + steps[..n]
            .iter()
            .map(|s| s.edge_count + FRICTION_ROWS)
            .sum::<usize>();
    let (mut colptr, mut rowval, mut nzval) = (vec![0], Vec::new(), Vec::new());
    {
        let rv = std::cell::RefCell::new((&mut rowval, &mut nzval));
        walk_a(
            prob,
            steps,
            |r, v| {
                let mut g = rv.borrow_mut();
                g.0.push(r);
                g.1.push(v);
            },
            || colptr.push(rv.borrow().0.len()),
        );
    }
    CscMatrix::new(m, VARS * n, colptr, rowval, nzval)
}

/// The clarabel back-end: the solver and the data it was last given.
pub struct SparseQp {
    solver: Option<DefaultSolver<f64>>,
    settings: Option<DefaultSettings<f64>>,
    counts: [usize; MAX_HORIZON],
    normals: [[[f64; 2]; MAX_EDGES]; MAX_HORIZON],
    q: Vec<f64>,
    b: Vec<f64>,
    a_vals: Vec<f64>,
    /// Times the solver was built (pattern changes).
    pub rebuilds: u32,
}

impl Default for SparseQp {
    fn default() -> Self {
        Self {
            solver: None,
            settings: None,
            counts: [0; MAX_HORIZON],
            normals: [[[0.0; 2]; MAX_EDGES]; MAX_HORIZON],
            q: Vec::new(),
            b: Vec::new(),
            a_vals: Vec::new(),
            rebuilds: 0,
        }
    }
}

impl SparseQp {
    /// A back-end with `settings` instead of [`settings`] (for measuring them).
    pub fn with_settings(settings: DefaultSettings<f64>) -> Self {
        Self {
            settings: Some(settings),
            ..Self::default()
        }
    }

    /// Solves `input` (steps normalised in `steps`) and writes the jerks into `x` (x axis,
    /// then y). Returns clarabel's status, iterations and solve time. allocates: yes
    /// (clarabel's timers; a rebuild when the edge-count pattern changed).
    pub(crate) fn solve(
        &mut self,
        prob: &Problem,
        input: &MpcInput,
        steps: &[MpcStep],
        x: &mut [f64],
    ) -> Result<(SolverStatus, u32, f64), String> {
        let n = prob.pred.steps;
        let same_pattern =
            self.solver.is_some() && (0..n).all(|k| self.counts[k] == steps[k].edge_count);
        let normals_of = |s: &MpcStep| {
            let mut out = [[0.0; 2]; MAX_EDGES];
            for e in 0..s.edge_count {
                out[e] = s.edges[e].normal;
            }
            out
        };
        if !same_pattern {
            let p = build_p(prob);
            let a = build_a(prob, steps);
            self.q = vec![0.0; VARS * n];
            self.b = vec![0.0; a.m];
            fill_qb(prob, input, steps, &mut self.q, &mut self.b);
            let cones: Vec<SupportedConeT<f64>> =
                vec![ZeroConeT(6 * n), NonnegativeConeT(a.m - 6 * n)];
            let settings = self.settings.clone().unwrap_or_else(settings);
            self.a_vals = a.nzval.clone();
            self.solver = Some(
                DefaultSolver::new(&p, &self.q, &a, &self.b, &cones, settings)
                    .map_err(|e| e.to_string())?,
            );
            for k in 0..n {
                self.counts[k] = steps[k].edge_count;
                self.normals[k] = normals_of(&steps[k]);
            }
            self.rebuilds += 1;
        } else {
            let solver = self.solver.as_mut().expect("built");
            let changed = (0..n).any(|k| self.normals[k] != normals_of(&steps[k]));
            if changed {
                let mut idx = 0;
                let vals = &mut self.a_vals;
                walk_a(
                    prob,
                    steps,
                    |_, v| {
                        vals[idx] = v;
                        idx += 1;
                    },
                    || {},
                );
                solver.update_A(&self.a_vals).map_err(|e| e.to_string())?;
                for k in 0..n {
                    self.normals[k] = normals_of(&steps[k]);
                }
            }
            fill_qb(prob, input, steps, &mut self.q, &mut self.b);
            solver.update_q(&self.q).map_err(|e| e.to_string())?;
            solver.update_b(&self.b).map_err(|e| e.to_string())?;
        }
        let solver = self.solver.as_mut().expect("built");
        solver.solve();
        let sol = &solver.solution;
        for axis in 0..2 {
            for k in 0..n {
                x[axis * n + k] = sol.x[u_var(k, axis)];
            }
        }
        Ok((sol.status, sol.iterations, sol.solve_time))
    }
}

/// The sparse QP of `input` (steps normalised) for tools. Allocates.
pub(crate) fn export(prob: &Problem, input: &MpcInput, steps: &[MpcStep]) -> SparseExport {
    let n = prob.pred.steps;
    let p = build_p(prob);
    let a = build_a(prob, steps);
    let mut q = vec![0.0; VARS * n];
    let mut b = vec![0.0; a.m];
    let constant = fill_qb(prob, input, steps, &mut q, &mut b);
    let triplets = |m: &CscMatrix<f64>| {
        let mut t = Vec::new();
        for col in 0..m.n {
            for i in m.colptr[col]..m.colptr[col + 1] {
                t.push((m.rowval[i], col, m.nzval[i]));
            }
        }
        t
    };
    let all = triplets(&a);
    let neq = 6 * n;
    SparseExport {
        n: VARS * n,
        p: triplets(&p),
        q,
        constant,
        a_eq: all.iter().filter(|t| t.0 < neq).copied().collect(),
        b_eq: b[..neq].to_vec(),
        a_in: all
            .iter()
            .filter(|t| t.0 >= neq)
            .map(|&(r, c, v)| (r - neq, c, v))
            .collect(),
        b_in: b[neq..].to_vec(),
        jerk_index: (0..2)
            .flat_map(|axis| (0..n).map(move |k| u_var(k, axis)))
            .collect(),
    }
}
