use super::*;
use nalgebra::{DMatrix, DVector};

const H: f64 = 0.8;
const G: f64 = 9.81;
const M: f64 = 70.0;

// The lib test binary has one global allocator, the counting one of the observer tests
// (per-thread flag, so parallel tests do not disturb the count).
use crate::observer::tests::counted;

const SOLVERS: [MpcSolver; 2] = [MpcSolver::ActiveSet, MpcSolver::Clarabel];

/// Counter-clockwise rectangle `[x0, x1] × [y0, y1]`.
fn rect(x0: f64, x1: f64, y0: f64, y1: f64) -> ([HalfPlane; MAX_EDGES], usize) {
    halfplanes_of(&[[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
}

/// The reference robot's double support: ankles at (0, ±0.1), soles 0.14 front, 0.08 back,
/// 0.05 inner and outer.
fn double_support() -> ([HalfPlane; MAX_EDGES], usize) {
    rect(-0.08, 0.14, -0.15, 0.15)
}

/// The left sole alone.
fn left_support() -> ([HalfPlane; MAX_EDGES], usize) {
    rect(-0.08, 0.14, 0.05, 0.15)
}

fn input(c: [f64; 2], v: [f64; 2], a: [f64; 2], poly: ([HalfPlane; MAX_EDGES], usize)) -> MpcInput {
    MpcInput {
        time_s: 1.0,
        com_m: c,
        com_vel_m_s: v,
        com_acc_m_s2: a,
        ..MpcInput::default()
    }
    .with_every_step(MpcStep::at_rest(poly, [0.0; 2], [0.0; 2]))
}

fn with_polygon(inp: &MpcInput, poly: ([HalfPlane; MAX_EDGES], usize)) -> MpcInput {
    let mut out = *inp;
    for s in out.steps.iter_mut() {
        s.edges = poly.0;
        s.edge_count = poly.1;
    }
    out
}

fn mpc(params: &MpcParams) -> Mpc {
    Mpc::new(params, H, G, M).unwrap()
}

fn with_solver(params: &MpcParams, solver: MpcSolver) -> MpcParams {
    MpcParams {
        solver,
        ..params.clone()
    }
}

/// Independent closed form of one axis: prediction matrices by stepping the cart-table model
/// (first interval one MPC period, the others `sample_s`) with unit jerk impulses, then the
/// normal equations of the same cost (each knot weighted by its interval over `sample_s`).
fn least_squares_axis(p: &MpcParams, input: &MpcInput, axis: usize) -> DVector<f64> {
    let n = p.horizon_steps;
    let first = CartTable::new(H, G, 1.0 / p.rate_hz).unwrap();
    let regular = CartTable::new(H, G, p.sample_s).unwrap();
    let model = |k: usize| if k == 0 { &first } else { &regular };
    let scale = |k: usize| model(k).dt_s / p.sample_s;
    let ext = input.external_force_n[axis] / M;
    let outputs = |x0: Vector3<f64>, u: &DVector<f64>, with_ext: bool| {
        let mut x = x0;
        let (mut c, mut v, mut z) = (DVector::zeros(n), DVector::zeros(n), DVector::zeros(n));
        for k in 0..n {
            x = model(k).step(&x, u[k]);
            c[k] = x[0];
            v[k] = x[1];
            z[k] = regular.zmp(&x, if with_ext { ext } else { 0.0 });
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
    let s = DMatrix::from_diagonal(&DVector::from_fn(n, |k, _| scale(k)));
    let refs = |f: &dyn Fn(&MpcStep) -> f64| DVector::from_fn(n, |k, _| f(&input.steps[k]));
    let rc = fc - refs(&|s| s.com_ref_m[axis]);
    let rv = fv - refs(&|s| s.velocity_ref_m_s[axis]);
    let rz = fz - refs(&|s| s.zmp_ref_m[axis]);
    let hess = &s * p.weight_jerk
        + gc.transpose() * &s * &gc * p.weight_position
        + gv.transpose() * &s * &gv * p.weight_velocity
        + gz.transpose() * &s * &gz * p.weight_zmp;
    let grad = gc.transpose() * &s * rc * p.weight_position
        + gv.transpose() * &s * rv * p.weight_velocity
        + gz.transpose() * &s * rz * p.weight_zmp;
    hess.cholesky().unwrap().solve(&(-grad))
}

/// Smallest margin of the plan's ZMP at knot `k` inside step `k − 1`'s polygon shrunk by
/// `margin` (negative: outside).
fn margin_of(plan: &MpcPlan, input: &MpcInput, margin: f64, k: usize) -> f64 {
    let p = plan.zmp[k];
    let st = &input.steps[k - 1];
    st.edges[..st.edge_count]
        .iter()
        .map(|e| {
            let len = e.normal[0].hypot(e.normal[1]);
            (e.offset_m - (e.normal[0] * p[0] + e.normal[1] * p[1])) / len - margin
        })
        .fold(f64::INFINITY, f64::min)
}

#[test]
fn halfplanes_of_a_rectangle_are_its_four_outward_edges_and_nothing_else() {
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
    // No padding: the unused entries are empty, not copies of an edge.
    for e in &h[4..] {
        assert_eq!(*e, HalfPlane::default());
    }
    // A triangle: a point inside meets every half-plane, one outside violates one.
    let (t, n) = halfplanes_of(&[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]);
    assert_eq!(n, 3);
    let inside = |p: [f64; 2]| {
        t[..n]
            .iter()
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
    for solver in SOLVERS {
        let params = MpcParams {
            friction_coefficient: 1e3,
            solver,
            ..MpcParams::default()
        };
        let mut m = mpc(&params);
        let mut inp = input(
            [0.03, -0.01],
            [0.1, 0.05],
            [0.2, -0.1],
            rect(-100.0, 100.0, -100.0, 100.0),
        );
        // References that change over the horizon.
        for (k, s) in inp.steps.iter_mut().enumerate() {
            let t = k as f64 * 0.1;
            s.com_ref_m = [0.01 + 0.02 * t, 0.0];
            s.velocity_ref_m_s = [0.02, -0.01 * t];
            s.zmp_ref_m = [0.01, -0.005 + 0.01 * t];
        }
        inp = inp.with_constant_force([10.0, -5.0]);
        let plan = m.solve(&inp);
        assert_eq!(plan.status, MpcStatus::Solved, "{solver:?}");
        assert!(plan.valid);
        for axis in 0..2 {
            let u = least_squares_axis(&params, &inp, axis);
            let scale = u.amax();
            assert!(scale > 0.1, "the problem must ask for real jerks: {scale}");
            for k in 0..params.horizon_steps {
                assert!(
                    (plan.jerks[k][axis] - u[k]).abs() < 1e-6 * scale,
                    "{solver:?} axis {axis}, step {k}: {} vs {}",
                    plan.jerks[k][axis],
                    u[k]
                );
            }
        }
    }
}

#[test]
fn tight_polygon_and_friction_bounds_hold_on_every_predicted_step() {
    for solver in SOLVERS {
        let params = MpcParams {
            friction_coefficient: 0.04,
            zmp_margin_m: 0.01,
            solver,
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
        inp = inp.with_constant_force([-7.0, 0.0]);
        let ext = -7.0 / M;
        let plan = m.solve(&inp);
        assert!(plan.valid, "{solver:?}: {:?}", plan.status);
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
        let free = loose.solve(&with_polygon(&inp, rect(-100.0, 100.0, -100.0, 100.0)));
        assert!(
            (1..=params.horizon_steps)
                .any(|k| margin_of(&free, &inp, params.zmp_margin_m, k) < -1e-3)
        );
    }
}

#[test]
fn plan_states_agree_with_stepping_the_cart_table() {
    let params = MpcParams::default();
    let mut m = mpc(&params);
    let mut inp = input([0.03, 0.01], [0.1, -0.05], [0.1, 0.0], double_support());
    inp = inp.with_constant_force([-20.0, 5.0]);
    // A force that changes over the horizon: the ZMP output follows it knot by knot.
    for k in 0..params.horizon_steps {
        inp.steps[k].external_force_n = params.predicted_force_n([-20.0, 5.0], k + 1);
    }
    let plan = m.solve(&inp);
    assert!(plan.valid);
    assert_eq!(plan.first_interval_s, 0.01);
    for axis in 0..2 {
        let force = |k: usize| if k == 0 { inp.external_force_n[axis] } else { inp.steps[k - 1].external_force_n[axis] } / M;
        let mut x = Vector3::new(
            inp.com_m[axis],
            inp.com_vel_m_s[axis],
            inp.com_acc_m_s2[axis],
        );
        for k in 0..plan.steps {
            // Between knots the force is taken linearly: at the middle, the mean.
            let ext_mid = (force(k) + force(k + 1)) / 2.0;
            let ext = force(k + 1);
            let dt = if k == 0 { 0.01 } else { params.sample_s };
            let ct = CartTable::new(H, G, dt).unwrap();
            let half = CartTable::new(H, G, dt / 2.0).unwrap();
            let t = plan.time_s + plan.knot_time_s(k);
            // Mid-interval sample: half an interval of the same jerk.
            let mid = half.step(&x, plan.jerks[k][axis]);
            let s = plan.sample(t + dt / 2.0).unwrap();
            assert!((s.com_m[axis] - mid[0]).abs() < 1e-12, "{k}");
            assert!((s.com_vel_m_s[axis] - mid[1]).abs() < 1e-12, "{k}");
            assert!((s.com_acc_m_s2[axis] - mid[2]).abs() < 1e-12, "{k}");
            assert!((s.zmp_m[axis] - ct.zmp(&mid, ext_mid)).abs() < 1e-12, "{k}");
            x = ct.step(&x, plan.jerks[k][axis]);
            for i in 0..3 {
                assert!(
                    (plan.states[k + 1][axis][i] - x[i]).abs() < 1e-12,
                    "axis {axis} step {k} component {i}"
                );
            }
            assert!((plan.zmp[k + 1][axis] - ct.zmp(&x, ext)).abs() < 1e-12);
            let at_knot = plan
                .sample((t + dt).min(plan.time_s + plan.knot_time_s(plan.steps)))
                .unwrap();
            assert!((at_knot.com_m[axis] - x[0]).abs() < 1e-12);
        }
    }
    let end = plan.time_s + plan.knot_time_s(plan.steps);
    assert!((end - plan.time_s - (0.01 + 1.5)).abs() < 1e-12);
    assert!(plan.sample(end).is_some());
    assert!(plan.sample(end + 1e-9).is_none());
    assert!(plan.sample(plan.time_s - 1e-9).is_none());
    assert!(plan.sample(f64::NAN).is_none());
    assert!(
        MpcPlan::invalid(0.0, MpcStatus::Other)
            .sample(0.0)
            .is_none()
    );
    assert_eq!(params.knot_time_s(3), plan.knot_time_s(3));
}

#[test]
fn a_double_single_double_support_sequence_keeps_each_predicted_zmp_in_its_own_polygon() {
    // Double support, the left foot alone from 0.3 s, both again from 0.9 s with the right
    // foot placed 0.15 m ahead; the references follow the support (the rest point of each).
    for solver in SOLVERS {
        let params = MpcParams {
            solver,
            ..MpcParams::default()
        };
        let mut m = mpc(&params);
        let ahead = rect(-0.08, 0.29, -0.15, 0.15);
        let mut inp = input([0.0, 0.0], [0.05, 0.0], [0.0, 0.0], double_support());
        let mut phase = [0usize; MAX_HORIZON];
        for k in 0..params.horizon_steps {
            let t = params.knot_time_s(k + 1);
            let (poly, rest, ph) = if t < 0.3 {
                (double_support(), [0.0, 0.0], 0)
            } else if t < 0.9 {
                (left_support(), [0.0, 0.1], 1)
            } else {
                (ahead, [0.075, 0.0], 2)
            };
            inp.steps[k] = MpcStep::at_rest(poly, rest, rest);
            phase[k] = ph;
        }
        let plan = m.solve(&inp);
        assert!(plan.valid, "{solver:?}: {:?}", plan.status);
        let mut active = 0;
        for k in 1..=params.horizon_steps {
            let margin = margin_of(&plan, &inp, params.zmp_margin_m, k);
            assert!(
                margin >= -1e-7,
                "{solver:?} knot {k}: ZMP {:?} outside its polygon by {margin}",
                plan.zmp[k]
            );
            if margin < 1e-6 {
                active += 1;
            }
        }
        // The single-support polygon is what binds (the ZMP has to get over the left sole
        // in time), so the test holds something in place.
        assert!(active > 0, "{solver:?}: no constraint was active");
        // During single support the ZMP is over the left sole, not between the feet, and
        // at the end the CoM heads for the new rest point.
        for k in 1..=params.horizon_steps {
            if phase[k - 1] == 1 {
                assert!(plan.zmp[k][1] >= 0.07 - 1e-7, "knot {k}: {:?}", plan.zmp[k]);
            }
        }
        let last = plan.states[params.horizon_steps];
        assert!(last[0][0] > 0.02 && last[1][0].abs() < 0.05, "{last:?}");
        // The same ZMPs outside their steps: with the single-support polygon everywhere the
        // start (ZMP between the feet at y ≈ 0) is not allowed, so the sequence mattered.
        let all_single = with_polygon(&inp, left_support());
        let p0 = plan.zmp[1];
        assert!(
            margin_of(&plan, &all_single, params.zmp_margin_m, 1) < 0.0,
            "{p0:?}"
        );
    }
}

/// Time (s), CoM position (m) and velocity (m/s) of a closed-loop sample.
type Sample = (f64, [f64; 2], [f64; 2]);

/// Closed loop on an exact LIPM: every `dt_s` the MPC is solved on the LIPM state and the ZMP
/// it plans is applied, sampled from the plan every millisecond over the interval (as the tick
/// does). Returns the CoM history (t, [c], [ċ]) and the applied ZMPs.
fn closed_loop(params: &MpcParams, v0: [f64; 2], duration_s: f64) -> (Vec<Sample>, Vec<[f64; 2]>) {
    closed_loop_every(params, 1.0 / params.rate_hz, v0, duration_s)
}

/// [`closed_loop`] re-solving every `dt` instead of every MPC period.
fn closed_loop_every(
    params: &MpcParams,
    dt: f64,
    v0: [f64; 2],
    duration_s: f64,
) -> (Vec<Sample>, Vec<[f64; 2]>) {
    let sub = 10;
    let h = dt / sub as f64;
    let mut m = mpc(params);
    let lipm = crate::lipm::Lipm::new(H, G, h).unwrap();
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
            ..MpcInput::default()
        }
        .with_every_step(MpcStep::at_rest(poly, [0.0; 2], [0.0; 2]));
        let plan = m.solve(&inp);
        assert!(plan.valid, "t = {t}: {:?}", plan.status);
        for s in 0..sub {
            p = plan.sample(t + (s as f64 + 0.5) * h).unwrap().zmp_m;
            zmps.push(p);
            for axis in 0..2 {
                x[axis] = lipm.step(&x[axis], p[axis]);
            }
        }
        hist.push((t + dt, [x[0][0], x[1][0]], [x[0][1], x[1][1]]));
    }
    (hist, zmps)
}

#[test]
fn closed_loop_on_a_lipm_brings_a_kicked_com_back_to_rest_inside_the_polygon() {
    let params = MpcParams::default();
    let (hist, zmps) = closed_loop(&params, [0.1, 0.1], 2.5);
    // Within 1 mm of rest from 1.5 s on.
    for &(t, c, v) in hist.iter().filter(|h| h.0 >= 1.5 - 1e-9) {
        assert!(c[0].hypot(c[1]) < 0.001, "t = {t}: c = {c:?}");
        assert!(v[0].hypot(v[1]) < 0.005, "t = {t}: v = {v:?}");
    }
    // The kick moved it measurably first (else "back" means nothing).
    let peak = hist.iter().map(|h| h.1[0].abs()).fold(0.0, f64::max);
    assert!(peak > 0.003, "{peak}");
    let (edges, n) = double_support();
    for (i, p) in zmps.iter().enumerate() {
        for e in &edges[..n] {
            let s = e.normal[0] * p[0] + e.normal[1] * p[1] - e.offset_m;
            assert!(s <= 1e-6, "sample {i}: ZMP {p:?} outside the polygon");
        }
    }
}

/// Settling metrics of the x axis after a kick `v0`: (peak |c|, overshoot past zero as a
/// fraction of the peak, time after which |c| stays under 10 % of the peak).
fn settling(params: &MpcParams, replan_s: f64, v0: f64) -> (f64, f64, f64) {
    let (hist, _) = closed_loop_every(params, replan_s, [v0, 0.0], 3.0);
    let peak = hist.iter().map(|h| h.1[0]).fold(0.0, f64::max);
    let under = -hist.iter().map(|h| h.1[0]).fold(0.0, f64::min);
    let settle = hist
        .iter()
        .rev()
        .find(|h| h.1[0].abs() > 0.1 * peak)
        .map_or(0.0, |h| h.0);
    (peak, under / peak, settle)
}

#[test]
fn default_weights_return_a_kicked_com_to_rest_quickly_and_well_damped() {
    // The 50 N × 0.1 s push of the scenarios as a velocity kick (0.071 m/s).
    let (peak, overshoot, settle) = settling(&MpcParams::default(), 0.01, 0.071);
    eprintln!("peak {peak} m, overshoot {overshoot}, settling {settle} s");
    assert!(peak > 0.002, "{peak}");
    assert!(overshoot < 0.05, "overshoot {overshoot}");
    assert!(settle < 1.2, "settling time {settle} s");
    // A first interval as long as the others (0.1 s) while re-planning every 10 ms: the plan
    // tracked is not the one chosen for the time until the next plan, and the CoM goes
    // further and returns later.
    let slow = settling(
        &MpcParams {
            rate_hz: 10.0,
            max_plan_age_s: 0.1,
            ..MpcParams::default()
        },
        0.01,
        0.071,
    );
    eprintln!("first interval 0.1 s: {slow:?}");
    assert!(
        slow.0 > 1.2 * peak && slow.2 > settle + 0.1,
        "{slow:?} vs {peak} {settle}"
    );
}

#[test]
fn updated_solver_gives_the_answer_of_a_freshly_built_one() {
    for solver in SOLVERS {
        let params = with_solver(&MpcParams::default(), solver);
        let mut reused = mpc(&params);
        // Different states and polygons first, so every piece of data has been overwritten
        // (and the edge counts changed: a rebuild for clarabel).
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
            [0.03, 0.03],
            [0.05, 0.0],
            // Tilted edges: normals unlike any polygon before, so A must be rewritten.
            halfplanes_of(&[[-0.05, -0.07], [0.06, -0.06], [0.05, 0.05], [-0.06, 0.04]]),
        );
        inp = inp.with_constant_force([5.0, -3.0]);
        for s in inp.steps.iter_mut() {
            s.zmp_ref_m = [0.005, 0.0];
        }
        let a = reused.solve(&inp);
        let b = reused.solve_fresh(&inp);
        assert!(a.valid && b.valid, "{:?} {:?}", a.status, b.status);
        for k in 0..params.horizon_steps {
            for axis in 0..2 {
                assert!(
                    (a.jerks[k][axis] - b.jerks[k][axis]).abs() < 1e-6,
                    "{solver:?} step {k} axis {axis}: {} vs {}",
                    a.jerks[k][axis],
                    b.jerks[k][axis]
                );
            }
        }
        assert!((a.cost - b.cost).abs() < 1e-8 * (1.0 + b.cost.abs()));
        // The polygon matters here: solved with another polygon the answer differs.
        let other = reused.solve(&with_polygon(&inp, rect(-0.05, 0.02, -0.07, 0.05)));
        assert!(
            (0..params.horizon_steps).any(|k| (other.jerks[k][0] - a.jerks[k][0]).abs() > 1e-3)
        );
    }
}

fn varying_inputs() -> Vec<MpcInput> {
    let polys = [double_support(), rect(-0.05, 0.06, -0.07, 0.05)];
    (0..200)
        .map(|i| {
            let s = i as f64 * 1e-3;
            input(
                [0.01 + s * 0.01, -s * 0.01],
                [0.05 - s * 0.05, 0.02],
                [0.0, 0.0],
                polys[(i / 50) % 2],
            )
        })
        .collect()
}

#[test]
fn active_set_solve_allocates_nothing() {
    let mut m = mpc(&MpcParams::default());
    let inputs = varying_inputs();
    m.solve(&inputs[0]);
    let (results, allocs) = counted(|| {
        inputs
            .iter()
            .map(|inp| {
                let p = m.solve(inp);
                (p.valid, p.iterations)
            })
            .fold((0, 0), |(v, it), (ok, i)| (v + usize::from(ok), it + i))
    });
    assert_eq!(results.0, inputs.len());
    // Constraints were active, so the solver did more than the unconstrained step.
    assert!(results.1 > 0, "no active-set iterations");
    assert_eq!(allocs, 0);
    // The counter works.
    let (_, n) = counted(|| std::hint::black_box(vec![0u8; 8]));
    assert!(n >= 1);
}

#[test]
fn clarabel_solve_allocates_at_most_one_block_once_warm() {
    let mut m = mpc(&with_solver(&MpcParams::default(), MpcSolver::Clarabel));
    let inputs = varying_inputs();
    // Both edge-count patterns are the same (rectangles): one build, then updates only.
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
    // The counter works.
    let (_, n) = counted(|| std::hint::black_box(vec![0u8; 8]));
    assert!(n >= 1);
}

#[test]
fn unsolvable_inputs_give_invalid_plans_without_panicking() {
    for solver in SOLVERS {
        let mut m = mpc(&with_solver(&MpcParams::default(), solver));
        let good = input([0.0, 0.0], [0.0, 0.0], [0.0, 0.0], double_support());
        let mut no_support = good;
        no_support.steps[3].edge_count = 0;
        let p = m.solve(&no_support);
        assert!(!p.valid);
        assert_eq!(p.status, MpcStatus::Other);
        let nan = MpcInput {
            com_m: [f64::NAN, 0.0],
            ..good
        };
        assert!(!m.solve(&nan).valid);
        let mut nan_ref = good;
        nan_ref.steps[0].zmp_ref_m[1] = f64::INFINITY;
        assert!(!m.solve(&nan_ref).valid);
        // Polygon narrower than twice the margin: nothing is left after shrinking.
        let empty = input(
            [0.0, 0.0],
            [0.0, 0.0],
            [0.0, 0.0],
            rect(-0.01, 0.01, -0.1, 0.1),
        );
        let p = m.solve(&empty);
        assert!(!p.valid);
        assert_eq!(p.status, MpcStatus::Infeasible, "{solver:?}");
        assert!(p.sample(p.time_s).is_none());
        // A CoM running out of the polygon faster than the ZMP can catch it.
        let runaway = input([0.1, 0.0], [1.5, 0.0], [0.0, 0.0], double_support());
        let p = m.solve(&runaway);
        assert_eq!(p.status, MpcStatus::Infeasible, "{solver:?}");
        // The solver recovers on the next good problem.
        let p = m.solve(&good);
        assert!(p.valid, "{:?}", p.status);
        assert_eq!(p.status.as_u32(), 0);
    }
}

/// A small deterministic generator (xorshift64*), for the random instances.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
    }

    fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.next()
    }

    /// A random convex polygon with 3..=MAX_EDGES edges around `centre`, radius ~`r`.
    fn polygon(&mut self, centre: [f64; 2], r: f64) -> ([HalfPlane; MAX_EDGES], usize) {
        let n = 3 + (self.next() * (MAX_EDGES - 2) as f64) as usize;
        let mut angles: Vec<f64> = (0..n.min(MAX_EDGES))
            .map(|_| self.range(0.0, std::f64::consts::TAU))
            .collect();
        angles.sort_by(f64::total_cmp);
        let rad: Vec<f64> = angles.iter().map(|_| self.range(0.6 * r, r)).collect();
        let pts: Vec<[f64; 2]> = angles
            .iter()
            .zip(&rad)
            .map(|(a, q)| [centre[0] + q * a.cos(), centre[1] + q * a.sin()])
            .collect();
        // Points at sorted angles around the centre form a star-shaped polygon; its hull is
        // convex.
        let hull = crate::support::ConvexPolygon::hull(&pts).expect("three or more points");
        halfplanes_of(hull.vertices())
    }
}

/// Keel's problems with random states, forces, references, polygons per step (3–8 edges,
/// changing inside the horizon), margins and friction: the active-set solver must agree with
/// clarabel on the optimum (objective and jerks), and on which problems are infeasible.
#[test]
fn active_set_agrees_with_clarabel_on_thousands_of_random_problems() {
    let mut rng = Rng(0x9E37_79B9_7F4A_7C15);
    let (mut solved, mut infeasible, mut active_rows) = (0, 0, 0u32);
    let mut instances = 0;
    for set in 0..8 {
        let params = MpcParams {
            horizon_steps: [4, 8, 12, 16, 20, 10, 16, 30][set],
            weight_position: [100.0, 10.0, 1000.0, 100.0, 1.0, 100.0, 30.0, 100.0][set],
            weight_velocity: [1.0, 1.0, 10.0, 0.1, 1.0, 1.0, 3.0, 1.0][set],
            weight_zmp: [1.0, 10.0, 0.0, 1.0, 1.0, 0.1, 1.0, 1.0][set],
            weight_jerk: [1e-4, 1e-3, 1e-5, 1e-4, 1e-2, 1e-4, 1e-6, 1e-4][set],
            ..MpcParams::default()
        };
        let mut fast = mpc(&params);
        let mut reference = mpc(&with_solver(&params, MpcSolver::Clarabel));
        for _ in 0..300 {
            instances += 1;
            let mut p = params.clone();
            let tight_friction = rng.next() < 0.2;
            let mut inp = MpcInput {
                time_s: 0.0,
                com_m: [rng.range(-0.05, 0.05), rng.range(-0.05, 0.05)],
                com_vel_m_s: [rng.range(-0.15, 0.15), rng.range(-0.15, 0.15)],
                com_acc_m_s2: [rng.range(-0.3, 0.3), rng.range(-0.3, 0.3)],
                ..MpcInput::default()
            }
            .with_constant_force([rng.range(-30.0, 30.0), rng.range(-30.0, 30.0)]);
            let switches = [rng.next() * 1.5, rng.next() * 1.5];
            let mut poly = |cx: f64, cy: f64| {
                let c = [rng.range(-cx, cx), rng.range(-cy, cy)];
                let r = rng.range(0.08, 0.25);
                rng.polygon(c, r)
            };
            let polys = [poly(0.03, 0.03), poly(0.05, 0.05), poly(0.1, 0.05)];
            for k in 0..p.horizon_steps {
                let t = p.knot_time_s(k + 1);
                let i = usize::from(t > switches[0]) + usize::from(t > switches[1]);
                let r = [rng.range(-0.03, 0.03), rng.range(-0.03, 0.03)];
                let f = inp.external_force_n;
                inp.steps[k] = MpcStep {
                    velocity_ref_m_s: [rng.range(-0.1, 0.1), rng.range(-0.1, 0.1)],
                    external_force_n: p.predicted_force_n(f, k + 1),
                    ..MpcStep::at_rest(polys[i], r, [r[0] + rng.range(-0.01, 0.01), r[1]])
                };
            }
            p.zmp_margin_m = rng.range(0.0, 0.02);
            p.friction_coefficient = if tight_friction {
                rng.range(0.02, 0.1)
            } else {
                0.6
            };
            // Margins and friction are parameters: rebuild when they change (cheaply: the
            // instance's own MPCs).
            let (a, b) = if p != params {
                let mut f = mpc(&p);
                let mut r = mpc(&with_solver(&p, MpcSolver::Clarabel));
                (f.solve(&inp), r.solve(&inp))
            } else {
                (fast.solve(&inp), reference.solve(&inp))
            };
            match (a.status, b.status) {
                (MpcStatus::Solved, MpcStatus::Solved | MpcStatus::AlmostSolved) => {
                    solved += 1;
                    active_rows += a.iterations;
                    let scale = 1.0 + b.cost.abs();
                    assert!(
                        (a.cost - b.cost).abs() < 1e-6 * scale,
                        "instance {instances}: cost {} vs clarabel {}",
                        a.cost,
                        b.cost
                    );
                    let jmax = (0..p.horizon_steps)
                        .flat_map(|k| b.jerks[k])
                        .fold(0.0f64, |m, v| m.max(v.abs()));
                    for k in 0..p.horizon_steps {
                        for axis in 0..2 {
                            let d = (a.jerks[k][axis] - b.jerks[k][axis]).abs();
                            assert!(
                                d < 1e-3 * (1.0 + jmax),
                                "instance {instances} step {k} axis {axis}: {} vs {}",
                                a.jerks[k][axis],
                                b.jerks[k][axis]
                            );
                        }
                    }
                }
                (MpcStatus::Infeasible, MpcStatus::Infeasible) => infeasible += 1,
                (x, y) => panic!("instance {instances}: active set {x:?}, clarabel {y:?}"),
            }
        }
    }
    eprintln!(
        "{instances} instances: {solved} solved, {infeasible} infeasible, {active_rows} active-set iterations"
    );
    // Both outcomes and real constraint work occur, so the comparison covers them.
    assert!(solved > instances / 2, "{solved}");
    assert!(infeasible > 20, "{infeasible}");
    assert!(active_rows as usize > 2 * solved, "{active_rows}");
}

#[test]
fn params_validation_names_the_field() {
    assert_eq!(
        MpcParams::default().validate(&Fields::new("t", "mpc")),
        Ok(())
    );
    let cases: [(&str, MpcParams); 11] = [
        (
            "force_decay_s",
            MpcParams {
                force_decay_s: 0.0,
                ..Default::default()
            },
        ),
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
    assert_eq!(p.solver, MpcSolver::ActiveSet);
    let p: MpcParams = toml::from_str("solver = \"clarabel\"").unwrap();
    assert_eq!(p.solver, MpcSolver::Clarabel);
    assert_eq!(p.solver.name(), "clarabel");
    let e = toml::from_str::<MpcParams>("solver = \"osqp\"").unwrap_err();
    assert!(e.to_string().contains("osqp"), "{e}");
    let e = toml::from_str::<MpcParams>("horizon = 20").unwrap_err();
    assert!(e.to_string().contains("horizon"), "{e}");
}

#[test]
fn status_mapping_covers_the_solvers_outcomes() {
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
    assert_eq!(
        MpcStatus::of_active_set(QpOutcome::Optimal),
        MpcStatus::Solved
    );
    assert_eq!(
        MpcStatus::of_active_set(QpOutcome::Infeasible),
        MpcStatus::Infeasible
    );
    assert_eq!(
        MpcStatus::of_active_set(QpOutcome::MaxIterations),
        MpcStatus::MaxIterations
    );
    assert_eq!(
        MpcStatus::of_active_set(QpOutcome::NumericalError),
        MpcStatus::NumericalError
    );
    assert_eq!(MpcStatus::Other.as_u32(), 6);
}
