//! Prints the QP of one representative balance problem as JSON, with Keel's own solve times,
//! for comparing solvers (`scripts/mpc_peers.py`, `scripts/mpc_slsqp.py`, run by
//! `scripts/bench-mpc`).
//!
//! The problems are [`ReferenceProblem`]s of the reference robot with the default MPC weights.
//! The JSON carries the condensed QP (`dense`: `min ½xᵀPx + qᵀx + constant s.t. A·x ≤ b`, `x` the
//! x-axis jerks then the y-axis jerks, the form dense solvers take) and the sparse QP
//! (`sparse`: states as variables, dynamics as equalities, the form clarabel gets here), the
//! solution and full objective of each of Keel's solvers, and their solve times: `repeats`
//! solves, each timed, median and 90th percentile; "cold" forgets the warm start before each
//! solve of the exported problem, "warm" solves a sequence of slightly different problems (the
//! CoM moved by up to 0.1 mm, as from one plan to the next) with the warm start, as the
//! controller does.
//!
//! Usage: `cargo run --release -p keel-controller --example mpc_problem -- --horizon 16
//! --problem standing|single|change [--repeats 400]`

use keel_controller::mpc::{Mpc, MpcInput, MpcParams, MpcSolver, ReferenceProblem};
use keel_robot::{Leg, RobotConfig};
use std::time::Instant;

fn median_p90(mut t: Vec<f64>) -> (f64, f64) {
    t.sort_by(f64::total_cmp);
    (t[t.len() / 2], t[t.len() * 9 / 10])
}

/// Times `repeats` solves: cold on `input`, and warm on perturbed copies.
fn timings(mpc: &mut Mpc, input: &MpcInput, repeats: usize) -> ((f64, f64), (f64, f64)) {
    let mut cold = Vec::with_capacity(repeats);
    for _ in 0..repeats {
        mpc.forget_warm_start();
        let t0 = Instant::now();
        std::hint::black_box(mpc.solve(std::hint::black_box(input)));
        cold.push(t0.elapsed().as_secs_f64());
    }
    let mut warm = Vec::with_capacity(repeats);
    for i in 0..repeats {
        let mut inp = *input;
        inp.com_m[0] += 1e-4 * (i % 101) as f64 / 101.0;
        inp.com_vel_m_s[1] += 1e-3 * (i % 37) as f64 / 37.0;
        let t0 = Instant::now();
        std::hint::black_box(mpc.solve(std::hint::black_box(&inp)));
        warm.push(t0.elapsed().as_secs_f64());
    }
    (median_p90(cold), median_p90(warm))
}

fn main() -> anyhow::Result<()> {
    let mut horizon = MpcParams::default().horizon_steps;
    let mut problem = ReferenceProblem::Standing;
    let mut repeats = 400;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut value = || {
            args.next()
                .ok_or_else(|| anyhow::anyhow!("{a} needs a value"))
        };
        match a.as_str() {
            "--horizon" => {
                let v = value()?;
                horizon = v
                    .parse()
                    .map_err(|e| anyhow::anyhow!("--horizon {v}: {e}"))?;
            }
            "--repeats" => {
                let v = value()?;
                repeats = v
                    .parse()
                    .map_err(|e| anyhow::anyhow!("--repeats {v}: {e}"))?;
            }
            "--problem" => {
                let v = value()?;
                problem = ReferenceProblem::from_name(&v).ok_or_else(|| {
                    anyhow::anyhow!("--problem {v}: expected standing, single or change")
                })?;
            }
            other => anyhow::bail!(
                "unknown argument {other} (expected --horizon N, --problem P, --repeats N)"
            ),
        }
    }
    let robot = RobotConfig::reference();
    let g = &robot.geometry;
    let soles = Leg::BOTH.map(|leg| g.sole.bounds(leg));
    let mut out = serde_json::Map::new();
    let mut solvers = serde_json::Map::new();
    for solver in [MpcSolver::ActiveSet, MpcSolver::Clarabel] {
        let params = MpcParams {
            horizon_steps: horizon,
            solver,
            ..MpcParams::default()
        };
        let input = problem.input(soles, &params);
        let mut mpc = Mpc::new(&params, g.com_height_m, g.gravity_m_s2, g.mass_kg)?;
        if solver == MpcSolver::ActiveSet {
            let qp = mpc
                .dense_qp(&input)
                .ok_or_else(|| anyhow::anyhow!("the problem is not solvable"))?;
            let sp = mpc.sparse_qp(&input).expect("solvable");
            out.insert("horizon".into(), horizon.into());
            out.insert("problem".into(), problem.name().into());
            out.insert("sample_s".into(), params.sample_s.into());
            out.insert(
                "dense".into(),
                serde_json::json!({
                    "n_variables": qp.q.len(),
                    "n_inequalities": qp.b.len(),
                    "P": qp.p, "q": qp.q, "A": qp.a, "b": qp.b, "constant": qp.constant,
                }),
            );
            out.insert(
                "sparse".into(),
                serde_json::json!({
                    "n_variables": sp.n,
                    "n_equalities": sp.b_eq.len(),
                    "n_inequalities": sp.b_in.len(),
                    "P": sp.p, "q": sp.q, "A_eq": sp.a_eq, "b_eq": sp.b_eq,
                    "A_in": sp.a_in, "b_in": sp.b_in, "constant": sp.constant,
                    "jerk_index": sp.jerk_index,
                }),
            );
        }
        let plan = mpc.solve(&input);
        anyhow::ensure!(plan.valid, "{}: {:?}", solver.name(), plan.status);
        let (x, objective) = mpc.last_solution();
        let x = x.to_vec();
        let constant = mpc.dense_qp(&input).expect("solvable").constant;
        let (cold, warm) = timings(&mut mpc, &input, repeats);
        // The warm runs moved the solver on; solve the exported problem once more for its
        // iteration count as the controller would see it after a similar one.
        let again = mpc.solve(&input);
        solvers.insert(
            solver.name().into(),
            serde_json::json!({
                "x": x,
                "objective": objective + constant,
                "status": format!("{:?}", plan.status),
                "iterations_cold": plan.iterations,
                "iterations_warm": again.iterations,
                "solve_time_cold_s": cold.0, "solve_time_cold_p90_s": cold.1,
                "solve_time_warm_s": warm.0, "solve_time_warm_p90_s": warm.1,
            }),
        );
    }
    out.insert("keel".into(), solvers.into());
    println!("{}", serde_json::Value::Object(out));
    Ok(())
}
