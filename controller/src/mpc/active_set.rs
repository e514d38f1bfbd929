//! A dense dual active-set QP solver (Goldfarb & Idnani 1983, the method of quadprog) for
//! `min ½xᵀGx + aᵀx` subject to `nᵢᵀx ≤ bᵢ`, with `G` positive definite and fixed.
//!
//! `G` is factored once ([`ActiveSet::new`], allocating); every solve then allocates nothing.
//! The method starts from the unconstrained minimum and adds violated constraints one at a
//! time, dropping those whose multipliers would turn negative, so every iterate is dual
//! feasible and the first primal feasible one is the optimum. It keeps `J = L⁻ᵀQ` and the
//! upper-triangular `R` of `L⁻¹N_A = Q[R; 0]` (`G = LLᵀ`, `N_A` the active normals) and updates
//! them by Givens rotations: O(n²) per change of the active set.
//!
//! Rows are stored in fixed slots; a slot may be switched off (not part of the problem), so a
//! caller whose constraint count varies (polygons with fewer edges) keeps stable indices
//! without duplicating rows. Each row has at most two column ranges with non-zeros (the
//! condensed MPC's rows are lower-triangular per axis), and products skip the rest. Rows are
//! normalised to unit length, so slacks are distances in `x`-space.
//!
//! Warm start: the constraints active at the previous optimum are tried first (any violated
//! constraint may be added next in this method), which saves the add-then-drop detours when the
//! active set changes little between solves.

/// `a·b` in four independent sums (no bounds checks, and room for the compiler to vectorise).
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let mut acc = [0.0; 4];
    let (ca, cb) = (a.chunks_exact(4), b.chunks_exact(4));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for i in 0..4 {
            acc[i] += x[i] * y[i];
        }
    }
    let mut s = (acc[0] + acc[1]) + (acc[2] + acc[3]);
    for (x, y) in ra.iter().zip(rb) {
        s += x * y;
    }
    s
}

/// Outcome of [`ActiveSet::solve`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum QpOutcome {
    /// Optimal: every used row holds to the tolerance.
    Optimal,
    /// A violated row cannot be satisfied together with the active ones: no feasible point.
    Infeasible,
    /// The iteration limit was reached.
    MaxIterations,
    /// Non-finite data or iterates.
    NumericalError,
}

/// The solver and its problem data. See the module documentation.
#[derive(Debug, Clone)]
pub struct ActiveSet {
    n: usize,
    slots: usize,
    /// `L⁻ᵀ` (upper triangular), column-major n×n.
    j0: Vec<f64>,
    /// Working `J`, column-major n×n.
    j: Vec<f64>,
    /// Upper-triangular `R`, column-major n×n (the first `q` columns are used).
    r: Vec<f64>,
    /// Linear term `a`.
    a: Vec<f64>,
    /// Rows `nᵢ` (normalised), row-major `slots × n`.
    rows: Vec<f64>,
    /// Right-hand sides (normalised).
    b: Vec<f64>,
    /// Norm of each row as given.
    norms: Vec<f64>,
    /// Per row: two column ranges `[s0, e0, s1, e1]` holding its non-zeros.
    ranges: Vec<[u16; 4]>,
    used: Vec<bool>,
    /// Primal iterate / solution.
    x: Vec<f64>,
    /// Multipliers of the active rows (in active order).
    u: Vec<f64>,
    /// Active rows (slot indices), `q` of them.
    active: Vec<usize>,
    q: usize,
    is_active: Vec<bool>,
    /// Rows active at the last optimum (warm start).
    previous: Vec<usize>,
    previous_count: usize,
    d: Vec<f64>,
    z: Vec<f64>,
    rv: Vec<f64>,
    /// Iterations (additions and drops) of the last solve.
    pub iterations: u32,
    /// Largest number of iterations per solve before giving up.
    pub max_iterations: u32,
    /// Feasibility tolerance on a normalised row, in units of `x`.
    pub tolerance: f64,
}

/// Why [`ActiveSet::new`] failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ActiveSetError {
    /// `G` is not (numerically) positive definite.
    #[error("the Hessian is not positive definite")]
    NotPositiveDefinite,
    /// `G` is not n×n with n ≥ 1, or a dimension exceeds the range of the row extents.
    #[error("bad dimensions")]
    BadDimensions,
}

impl ActiveSet {
    /// Factors `g` (n×n, row-major, symmetric positive definite) and allocates room for `slots`
    /// rows, all switched off. Allocates (set-up only).
    pub fn new(g: &[f64], n: usize, slots: usize) -> Result<Self, ActiveSetError> {
        if n == 0 || g.len() != n * n || n > u16::MAX as usize {
            return Err(ActiveSetError::BadDimensions);
        }
        // Cholesky G = L·Lᵀ (L lower, row-major).
        let mut l = vec![0.0; n * n];
        for i in 0..n {
            for k in 0..=i {
                let mut s = g[i * n + k];
                for p in 0..k {
                    s -= l[i * n + p] * l[k * n + p];
                }
                if i == k {
                    if !(s > 0.0 && s.is_finite()) {
                        return Err(ActiveSetError::NotPositiveDefinite);
                    }
                    l[i * n + i] = s.sqrt();
                } else {
                    l[i * n + k] = s / l[k * n + k];
                }
            }
        }
        // J0 = L⁻ᵀ: column c of L⁻ᵀ is row c of L⁻¹; solve L·y = e_c for each column of L⁻¹.
        let mut linv = vec![0.0; n * n]; // row-major L⁻¹ (lower)
        for c in 0..n {
            for i in c..n {
                let mut s = if i == c { 1.0 } else { 0.0 };
                for p in c..i {
                    s -= l[i * n + p] * linv[p * n + c];
                }
                linv[i * n + c] = s / l[i * n + i];
            }
        }
        // Column-major J0[row + col·n] = (L⁻ᵀ)[row][col] = L⁻¹[col][row].
        let mut j0 = vec![0.0; n * n];
        for col in 0..n {
            for row in 0..n {
                j0[row + col * n] = linv[col * n + row];
            }
        }
        Ok(Self {
            n,
            slots,
            j: j0.clone(),
            j0,
            r: vec![0.0; n * n],
            a: vec![0.0; n],
            rows: vec![0.0; slots * n],
            b: vec![0.0; slots],
            norms: vec![1.0; slots],
            ranges: vec![[0; 4]; slots],
            used: vec![false; slots],
            x: vec![0.0; n],
            u: vec![0.0; n + 1],
            active: vec![0; n],
            q: 0,
            is_active: vec![false; slots],
            previous: vec![0; n],
            previous_count: 0,
            d: vec![0.0; n],
            z: vec![0.0; n],
            rv: vec![0.0; n],
            iterations: 0,
            max_iterations: 1000,
            tolerance: 1e-9,
        })
    }

    /// Number of variables.
    pub fn n(&self) -> usize {
        self.n
    }

    /// The linear term, to be written before a solve. allocates: no.
    pub fn linear_mut(&mut self) -> &mut [f64] {
        &mut self.a
    }

    /// Sets row `slot` to `coeffs·x ≤ rhs`, its non-zeros confined to the column ranges
    /// `ranges` (`[start0, end0, start1, end1]`, ends exclusive; coefficients outside them are
    /// ignored and must be zero). A zero row is switched off. allocates: no.
    pub fn set_row(&mut self, slot: usize, coeffs: &[f64], ranges: [usize; 4], rhs: f64) {
        let n = self.n;
        let row = &mut self.rows[slot * n..(slot + 1) * n];
        row.fill(0.0);
        let mut norm2 = 0.0;
        for (s, e) in [(ranges[0], ranges[1]), (ranges[2], ranges[3])] {
            for c in s..e.min(n) {
                row[c] = coeffs[c];
                norm2 += coeffs[c] * coeffs[c];
            }
        }
        let norm = norm2.sqrt();
        if norm.is_nan() || norm <= 0.0 || !norm.is_finite() {
            self.used[slot] = false;
            return;
        }
        for v in row.iter_mut() {
            *v /= norm;
        }
        self.b[slot] = rhs / norm;
        self.norms[slot] = norm;
        self.ranges[slot] = ranges.map(|v| v.min(n) as u16);
        self.used[slot] = true;
    }

    /// Changes only the right-hand side of row `slot` (for the row as it was passed to
    /// [`Self::set_row`]). allocates: no.
    pub fn set_rhs(&mut self, slot: usize, rhs: f64) {
        self.b[slot] = rhs / self.norms[slot];
    }

    /// Switches row `slot` off. allocates: no.
    pub fn disable_row(&mut self, slot: usize) {
        self.used[slot] = false;
    }

    /// Whether row `slot` is part of the problem.
    pub fn row_used(&self, slot: usize) -> bool {
        self.used[slot]
    }

    /// The solution of the last solve.
    pub fn solution(&self) -> &[f64] {
        &self.x
    }

    /// The rows active at the last solution (slot indices).
    pub fn active_rows(&self) -> &[usize] {
        &self.active[..self.q]
    }

    /// The multiplier of each active row, in the order of [`Self::active_rows`], for the
    /// normalised rows.
    pub fn multipliers(&self) -> &[f64] {
        &self.u[..self.q]
    }

    /// Forgets the warm start.
    pub fn forget_warm_start(&mut self) {
        self.previous_count = 0;
    }

    fn row_dot(&self, slot: usize, v: &[f64]) -> f64 {
        let n = self.n;
        let row = &self.rows[slot * n..(slot + 1) * n];
        let rg = self.ranges[slot];
        let mut s = 0.0;
        for (a, b) in [
            (rg[0] as usize, rg[1] as usize),
            (rg[2] as usize, rg[3] as usize),
        ] {
            s += dot(&row[a..b], &v[a..b]);
        }
        s
    }

    /// Slack `b − n·x` of a used row (negative: violated).
    fn slack(&self, slot: usize) -> f64 {
        self.b[slot] - self.row_dot(slot, &self.x)
    }

    /// `d = Jᵀc` for the row's GI normal `c = −n`.
    fn compute_d(&mut self, slot: usize) {
        let n = self.n;
        let row = &self.rows[slot * n..(slot + 1) * n];
        let rg = self.ranges[slot];
        let spans = [
            (rg[0] as usize, rg[1] as usize),
            (rg[2] as usize, rg[3] as usize),
        ];
        for (col, d) in self.d.iter_mut().enumerate() {
            let jc = &self.j[col * n..(col + 1) * n];
            *d = -spans
                .iter()
                .map(|&(a, b)| dot(&jc[a..b], &row[a..b]))
                .sum::<f64>();
        }
    }

    /// Solves the problem with the current data. allocates: no, blocks: no.
    pub fn solve(&mut self) -> QpOutcome {
        let n = self.n;
        self.iterations = 0;
        // Reset the factorisation to the empty active set.
        self.j.copy_from_slice(&self.j0);
        for &s in &self.active[..self.q] {
            self.is_active[s] = false;
        }
        self.q = 0;
        // Unconstrained minimum x = −G⁻¹a = −J0·(J0ᵀa).
        for col in 0..n {
            let jc = &self.j0[col * n..(col + 1) * n];
            // J0 is upper triangular: column col has rows 0..=col.
            self.d[col] = (0..=col).map(|i| jc[i] * self.a[i]).sum::<f64>();
        }
        self.x.fill(0.0);
        for col in 0..n {
            let dc = self.d[col];
            let jc = &self.j0[col * n..(col + 1) * n];
            for i in 0..=col {
                self.x[i] -= jc[i] * dc;
            }
        }
        if !self.x.iter().all(|v| v.is_finite()) || !self.b.iter().all(|v| v.is_finite()) {
            return QpOutcome::NumericalError;
        }
        let mut warm = 0;
        loop {
            // Step 1: choose a violated row: the previous active ones first, then the most
            // violated.
            let mut p = usize::MAX;
            let mut sp = -self.tolerance;
            while warm < self.previous_count && p == usize::MAX {
                let s = self.previous[warm];
                warm += 1;
                if self.used[s] && !self.is_active[s] {
                    let sl = self.slack(s);
                    if sl < -self.tolerance {
                        p = s;
                        sp = sl;
                    }
                }
            }
            if p == usize::MAX {
                for s in 0..self.slots {
                    if self.used[s] && !self.is_active[s] {
                        let sl = self.slack(s);
                        if sl < sp {
                            sp = sl;
                            p = s;
                        }
                    }
                }
            }
            if p == usize::MAX {
                self.previous[..self.q].copy_from_slice(&self.active[..self.q]);
                self.previous_count = self.q;
                return QpOutcome::Optimal;
            }
            if !sp.is_finite() {
                return QpOutcome::NumericalError;
            }
            // u⁺ = [u; 0]
            self.u[self.q] = 0.0;
            // Step 2: move towards satisfying row p.
            loop {
                self.iterations += 1;
                if self.iterations > self.max_iterations {
                    self.previous_count = 0;
                    return QpOutcome::MaxIterations;
                }
                let q = self.q;
                self.compute_d(p);
                // z = J2·d2, r = R⁻¹·d1.
                self.z.fill(0.0);
                let mut zc = 0.0;
                for col in q..n {
                    let dc = self.d[col];
                    zc += dc * dc;
                    if dc != 0.0 {
                        let jc = &self.j[col * n..(col + 1) * n];
                        for (z, j) in self.z.iter_mut().zip(jc) {
                            *z += j * dc;
                        }
                    }
                }
                for i in (0..q).rev() {
                    let mut s = self.d[i];
                    for k in i + 1..q {
                        s -= self.r[i + k * n] * self.rv[k];
                    }
                    self.rv[i] = s / self.r[i + i * n];
                }
                // Partial (dual) step: the first active multiplier to reach zero.
                let mut t1 = f64::INFINITY;
                let mut drop_at = usize::MAX;
                for i in 0..q {
                    if self.rv[i] > 0.0 {
                        let t = self.u[i] / self.rv[i];
                        if t < t1 {
                            t1 = t;
                            drop_at = i;
                        }
                    }
                }
                let dnorm2: f64 = self.d.iter().map(|v| v * v).sum();
                let full = zc > 1e-24 * dnorm2.max(1e-300);
                // Full (primal) step: row p becomes active.
                let t2 = if full { -sp / zc } else { f64::INFINITY };
                let t = t1.min(t2);
                if !t.is_finite() {
                    if t1.is_infinite() && t2.is_infinite() {
                        self.previous_count = 0;
                        return QpOutcome::Infeasible;
                    }
                    return QpOutcome::NumericalError;
                }
                if full {
                    for i in 0..n {
                        self.x[i] += t * self.z[i];
                    }
                }
                for i in 0..q {
                    self.u[i] -= t * self.rv[i];
                }
                self.u[q] += t;
                if full && t2 <= t1 {
                    self.add(p);
                    break;
                }
                // Partial step: drop the row whose multiplier reached zero, then retry p.
                self.drop(drop_at);
                // (Rounding may leave it a hair inside; the next full step is then zero.)
                sp = self.slack(p).min(0.0);
            }
        }
    }

    /// Adds row `p` (its `d = Jᵀc` is current) to the active set.
    fn add(&mut self, p: usize) {
        let n = self.n;
        let q = self.q;
        // Rotate d[q+1..n] into d[q], applying the rotations to J's columns.
        for i in (q + 1..n).rev() {
            let (a, b) = (self.d[i - 1], self.d[i]);
            if b == 0.0 {
                continue;
            }
            let h = a.hypot(b);
            let (c, s) = (a / h, b / h);
            self.d[i - 1] = h;
            self.d[i] = 0.0;
            let (lo, hi) = self.j.split_at_mut(i * n);
            let ja = &mut lo[(i - 1) * n..i * n];
            let jb = &mut hi[..n];
            for k in 0..n {
                let (x, y) = (ja[k], jb[k]);
                ja[k] = c * x + s * y;
                jb[k] = -s * x + c * y;
            }
        }
        if self.d[q] < 0.0 {
            self.d[q] = -self.d[q];
            for v in &mut self.j[q * n..(q + 1) * n] {
                *v = -*v;
            }
        }
        for i in 0..=q {
            self.r[i + q * n] = self.d[i];
        }
        self.active[q] = p;
        self.is_active[p] = true;
        self.q += 1;
    }

    /// Drops the active row at position `at`, restoring R's triangular form.
    fn drop(&mut self, at: usize) {
        let n = self.n;
        let q = self.q;
        self.is_active[self.active[at]] = false;
        // Shift the columns after `at` left (R, the active list, the multipliers).
        for col in at..q - 1 {
            for i in 0..=col + 1 {
                self.r[i + col * n] = self.r[i + (col + 1) * n];
            }
            self.active[col] = self.active[col + 1];
            self.u[col] = self.u[col + 1];
        }
        // u⁺'s entry for the row being added moves down with them.
        self.u[q - 1] = self.u[q];
        // R is now upper Hessenberg in columns at..q-1: rotate rows (i, i+1).
        for i in at..q - 1 {
            let (a, b) = (self.r[i + i * n], self.r[i + 1 + i * n]);
            let h = a.hypot(b);
            if h == 0.0 {
                continue;
            }
            let (c, s) = (a / h, b / h);
            for col in i..q - 1 {
                let (x, y) = (self.r[i + col * n], self.r[i + 1 + col * n]);
                self.r[i + col * n] = c * x + s * y;
                self.r[i + 1 + col * n] = -s * x + c * y;
            }
            self.r[i + 1 + i * n] = 0.0;
            let (lo, hi) = self.j.split_at_mut((i + 1) * n);
            let ja = &mut lo[i * n..(i + 1) * n];
            let jb = &mut hi[..n];
            for k in 0..n {
                let (x, y) = (ja[k], jb[k]);
                ja[k] = c * x + s * y;
                jb[k] = -s * x + c * y;
            }
        }
        self.q -= 1;
    }
}
