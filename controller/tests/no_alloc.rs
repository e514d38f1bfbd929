//! The balance tick allocates nothing (docs/design.md): a counting global allocator counts every
//! allocation made on the measuring thread while 10 000 ticks run, through pushes, CoP
//! saturation, both velocity sources and the error path.

use ipc_types::{JointCommand, JointStateSample, MAX_JOINTS};
use keel_controller::balance::{BalanceController, BalanceParams, VelocitySource};
use keel_controller::kinematics::LegGeometry;
use keel_robot::{JointKind, Leg, RobotConfig};
use nalgebra::Vector3;

#[global_allocator]
static GLOBAL: keel_alloc_counter::Counting = keel_alloc_counter::Counting;
use keel_alloc_counter::counted;

#[test]
fn counting_allocator_sees_an_allocation() {
    // Guards the guard: if counting were broken, the zero below would mean nothing.
    let (_, n) = counted(|| std::hint::black_box(vec![1u8; 16]));
    assert!(n >= 1, "{n}");
}

/// Joint state of an upright pelvis at `c` (support frame) over feet at the hips' width.
fn sample_at(
    robot: &RobotConfig,
    legs: &LegGeometry,
    c: [f64; 2],
    v: [f64; 2],
    tau: &[f64; MAX_JOINTS],
) -> JointStateSample {
    let mut s = JointStateSample {
        joint_count: robot.joints.len() as u32,
        ..JointStateSample::default()
    };
    let h = robot.geometry.com_height_m;
    let angles = |c: [f64; 2]| {
        Leg::BOTH.map(|leg| {
            let y = leg.side() * robot.geometry.hip_width_m / 2.0;
            legs.inverse(leg, &Vector3::new(-c[0], y - c[1], -h), 0.0)
                .unwrap()
        })
    };
    let e = 1e-5;
    let q = angles(c);
    let qp = angles([c[0] + e * v[0], c[1] + e * v[1]]);
    for leg in Leg::BOTH {
        for kind in JointKind::CHAIN {
            let i = robot.joint_index(leg, kind);
            let (l, k) = (leg as usize, kind as usize);
            s.joints[i].position_rad = q[l][k];
            s.joints[i].velocity_rad_s = (qp[l][k] - q[l][k]) / e;
            s.joints[i].torque_nm = tau[i];
        }
    }
    s
}

#[test]
fn ten_thousand_balance_ticks_allocate_nothing() {
    let robot = RobotConfig::reference();
    let legs = LegGeometry::new(&robot.geometry);
    let g = &robot.geometry;
    let w = g.omega();
    // Samples for a pushed, swaying CoM, prepared before counting starts.
    let mut samples = Vec::with_capacity(10_000);
    let mut tau = [0.0; MAX_JOINTS];
    for k in 0..10_000 {
        let t = k as f64 * 0.001;
        let c = [0.04 * (1.3 * t).sin(), 0.03 * (0.7 * t).cos()];
        let v = [0.052 * (1.3 * t).cos(), -0.021 * (0.7 * t).sin()];
        tau[robot.joint_index(Leg::Left, JointKind::AnklePitch)] = 10.0 * (w * t).sin();
        tau[robot.joint_index(Leg::Right, JointKind::AnkleRoll)] = -5.0 * t;
        samples.push(sample_at(&robot, &legs, c, v, &tau));
    }
    let mut filter = BalanceController::new(&robot, &BalanceParams::default()).unwrap();
    let mut jacobian = BalanceController::new(
        &robot,
        &BalanceParams {
            velocity_source: VelocitySource::JointVelocities,
            ..BalanceParams::default()
        },
    )
    .unwrap();
    let mut out = [JointCommand::default(); MAX_JOINTS];
    let q: Vec<f64> = (0..12).map(|i| samples[0].joints[i].position_rad).collect();
    let zeros = vec![0.0; 12];

    let ((ok, saturated, errors), allocations) = counted(|| {
        let (mut ok, mut saturated, mut errors) = (0, 0, 0);
        for (k, s) in samples.iter().enumerate() {
            // Jittered periods, as the real loop sees them.
            let dt = 0.001 * (1.0 + 0.2 * ((k % 7) as f64 - 3.0) / 3.0);
            let ctl = if k % 2 == 0 {
                &mut filter
            } else {
                &mut jacobian
            };
            match ctl.tick_sample(s, dt, &mut out) {
                Ok(t) => {
                    ok += 1;
                    saturated += t.cop_saturated as usize;
                }
                Err(_) => errors += 1,
            }
            if k % 1000 == 0 {
                // The error path (bad period, short slice) must not allocate either.
                errors += filter.tick(&q, &zeros, &zeros, f64::NAN, &mut out).is_err() as usize;
                errors += filter
                    .tick(&q[..5], &zeros, &zeros, 0.001, &mut out)
                    .is_err() as usize;
                filter.reset();
            }
        }
        (ok, saturated, errors)
    });
    assert_eq!(
        allocations, 0,
        "the tick path allocated {allocations} times"
    );
    assert_eq!(ok, 10_000);
    assert!(saturated > 0, "the run should exercise CoP saturation");
    assert_eq!(errors, 20);
}
