//! Measures clarabel's settings on the MPC's sparse QP (docs/mpc-solver.md): for each variant,
//! the median solve time over a sequence of slightly different problems (solver updated in
//! place, as in the controller), the iterations, and the largest deviation of the objective
//! from the tightest variant's.
//!
//! Usage: `cargo run --release -p keel-controller --example mpc_clarabel_settings --
//! [--horizon 16] [--problem standing|single|change] [--repeats 200]`

use clarabel::solver::DefaultSettings;
use keel_controller::mpc::{Mpc, MpcParams, ReferenceProblem, sparse};
use keel_robot::{Leg, RobotConfig};
use std::time::Instant;

fn main() -> anyhow::Result<()> {
    let mut horizon = 16;
    let mut problem = ReferenceProblem::Standing;
    let mut repeats = 200;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let v = args
            .next()
            .ok_or_else(|| anyhow::anyhow!("{a} needs a value"))?;
        match a.as_str() {
            "--horizon" => horizon = v.parse()?,
            "--repeats" => repeats = v.parse()?,
            "--problem" => {
                problem = ReferenceProblem::from_name(&v)
                    .ok_or_else(|| anyhow::anyhow!("--problem {v}: unknown"))?
            }
            other => anyhow::bail!("unknown argument {other}"),
        }
    }
    let robot = RobotConfig::reference();
    let g = &robot.geometry;
    let soles = Leg::BOTH.map(|leg| g.sole.bounds(leg));
    let params = MpcParams {
        horizon_steps: horizon,
        ..MpcParams::default()
    };
    let base = problem.input(soles, &params);
    let ours = sparse::settings();
    let default = DefaultSettings {
        verbose: false,
        presolve_enable: false,
        input_sparse_dropzeros: false,
        ..DefaultSettings::default()
    };
    let variants: Vec<(&str, DefaultSettings<f64>)> = vec![
        ("clarabel defaults (updatable)", default.clone()),
        (
            "refinement off",
            DefaultSettings {
                iterative_refinement_enable: false,
                ..default.clone()
            },
        ),
        (
            "refinement 2 steps",
            DefaultSettings {
                iterative_refinement_max_iter: 2,
                ..default.clone()
            },
        ),
        (
            "refinement 1 step",
            DefaultSettings {
                iterative_refinement_max_iter: 1,
                ..default.clone()
            },
        ),
        (
            "refinement off, tolerances 1e-6",
            DefaultSettings {
                iterative_refinement_enable: false,
                tol_gap_abs: 1e-6,
                tol_gap_rel: 1e-6,
                tol_feas: 1e-6,
                tol_ktratio: 1e-5,
                ..default.clone()
            },
        ),
        (
            "tolerances 1e-6",
            DefaultSettings {
                tol_gap_abs: 1e-6,
                tol_gap_rel: 1e-6,
                tol_feas: 1e-6,
                tol_ktratio: 1e-5,
                ..default.clone()
            },
        ),
        (
            "static regularisation 1e-7",
            DefaultSettings {
                static_regularization_constant: 1e-7,
                ..default.clone()
            },
        ),
        (
            "equilibration off",
            DefaultSettings {
                equilibrate_enable: false,
                ..default.clone()
            },
        ),
        (
            "max step fraction 0.995",
            DefaultSettings {
                max_step_fraction: 0.995,
                ..default.clone()
            },
        ),
        ("Keel's choice (sparse::settings)", ours),
    ];
    println!(
        "clarabel on the sparse MPC QP, horizon {horizon}, problem {}, {repeats} solves each",
        problem.name()
    );
    println!(
        "{:<34} {:>10} {:>6} {:>12}",
        "settings", "median µs", "iter", "max |Δcost|"
    );
    let mut reference: Option<Vec<f64>> = None;
    for (name, s) in variants {
        let mut mpc =
            Mpc::with_clarabel_settings(&params, g.com_height_m, g.gravity_m_s2, g.mass_kg, s)?;
        mpc.solve(&base);
        let mut times = Vec::with_capacity(repeats);
        let mut costs = Vec::with_capacity(repeats);
        let mut iters = 0;
        for i in 0..repeats {
            let mut inp = base;
            inp.com_m[0] += 1e-4 * (i % 101) as f64 / 101.0;
            inp.com_vel_m_s[1] += 1e-3 * (i % 37) as f64 / 37.0;
            let t0 = Instant::now();
            let plan = mpc.solve(&inp);
            times.push(t0.elapsed().as_secs_f64());
            anyhow::ensure!(plan.valid, "{name}: {:?}", plan.status);
            costs.push(plan.cost);
            iters = iters.max(plan.iterations);
        }
        let dev = match &reference {
            None => {
                reference = Some(costs.clone());
                0.0
            }
            Some(r) => r
                .iter()
                .zip(&costs)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max),
        };
        times.sort_by(f64::total_cmp);
        println!(
            "{name:<34} {:>10.1} {iters:>6} {dev:>12.2e}",
            times[times.len() / 2] * 1e6
        );
    }
    Ok(())
}
