//! Criterion benchmark of `Mpc::solve` at horizons 10, 16, 20 and 40 on the reference problems
//! of `examples/mpc_problem.rs` (`ReferenceProblem`: standing in double support, single
//! support, and a double→single→double support change), for each solver. The solver is built
//! once per case, as in the controller; the CoM is perturbed slightly on every iteration so no
//! answer is a repeat (the active-set solver warm-starts from the previous active set, as it
//! does in the controller).

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use keel_controller::mpc::{Mpc, MpcParams, MpcSolver, ReferenceProblem};
use keel_robot::{Leg, RobotConfig};
use std::hint::black_box;
use std::time::Duration;

fn solve(c: &mut Criterion) {
    let robot = RobotConfig::reference();
    let g = &robot.geometry;
    let soles = Leg::BOTH.map(|leg| g.sole.bounds(leg));
    for solver in [MpcSolver::ActiveSet, MpcSolver::Clarabel] {
        for problem in [
            ReferenceProblem::Standing,
            ReferenceProblem::SingleSupport,
            ReferenceProblem::SupportChange,
        ] {
            let mut group = c.benchmark_group(format!("mpc_{}_{}", solver.name(), problem.name()));
            group
                .sample_size(30)
                .warm_up_time(Duration::from_millis(300))
                .measurement_time(Duration::from_secs(2));
            for horizon in [10, 16, 20, 40] {
                let params = MpcParams {
                    horizon_steps: horizon,
                    solver,
                    ..MpcParams::default()
                };
                let base = problem.input(soles, &params);
                let mut mpc = Mpc::new(&params, g.com_height_m, g.gravity_m_s2, g.mass_kg).unwrap();
                assert!(mpc.solve(&base).valid);
                let mut i = 0u32;
                group.bench_with_input(BenchmarkId::from_parameter(horizon), &horizon, |b, _| {
                    b.iter(|| {
                        i = i.wrapping_add(1);
                        let mut input = base;
                        input.com_m[0] += 1e-4 * f64::from(i % 101) / 101.0;
                        input.com_vel_m_s[1] += 1e-3 * f64::from(i % 37) / 37.0;
                        black_box(mpc.solve(black_box(&input)))
                    })
                });
            }
            group.finish();
        }
    }
}

criterion_group!(benches, solve);
criterion_main!(benches);
