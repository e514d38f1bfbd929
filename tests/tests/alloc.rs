//! Real-time discipline: 10 000 ticks of the hal's cycle and of the controller's tick, with the
//! iceoryx2 publish/receive/notify calls of their process loops and real shared-memory CAN
//! buses, allocate nothing. A counting global allocator counts the allocations of the ticking
//! thread only (the emulated motor drivers answer from another thread, as the plant would).

use ipc_types::ring::ShmRing;
use ipc_types::services as svc;
use ipc_types::{ControllerTelemetry, JointCommandSample, JointStateSample};
use keel_controller::walk::WalkPlanner;
use keel_hal::bus::shm::ShmBus;
use keel_hal::bus::{BusSet, CanBus};
use keel_hal::config::HalConfig;
use keel_hal::cycle::{Hal, UntilDeadline};
use keel_hal::driver::{DEFAULT_TIMEOUT_S, EmulatedDriver};
use keel_hal::motor_map::{JointReading, MotorMap};
use keel_robot::RobotConfig;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

#[global_allocator]
static GLOBAL: keel_alloc_counter::Counting = keel_alloc_counter::Counting;
use keel_alloc_counter::counted;

#[test]
fn counting_allocator_sees_allocations_on_the_armed_thread() {
    let (_, n) = counted(|| std::hint::black_box(vec![1u8; 16]));
    assert_eq!(n, 1);
}

/// Emulated drivers: answer every frame with the standing posture, whatever they are told,
/// until told to stop.
fn drivers(robot: RobotConfig, instance: String, stop: Arc<AtomicBool>, ready: Arc<AtomicBool>) {
    let mut buses: Vec<ShmBus> = robot
        .buses
        .iter()
        .map(|b| ShmBus::open(&b.interface, &instance).unwrap())
        .collect();
    let map = MotorMap::new(&robot);
    let mut drivers: Vec<EmulatedDriver> = map
        .slots()
        .iter()
        .zip(&robot.joints)
        .map(|(m, j)| {
            let mut d = EmulatedDriver::new(m, DEFAULT_TIMEOUT_S);
            // Nominal standing posture in motor space, so the controller balances.
            d.set_shaft(m.joint_to_motor(&JointReading {
                position_rad: nominal(&robot, j),
                ..Default::default()
            }));
            d
        })
        .collect();
    ready.store(true, Ordering::SeqCst);
    while !stop.load(Ordering::SeqCst) {
        let mut idle = true;
        for (b, bus) in buses.iter_mut().enumerate() {
            while let Ok(Some(f)) = bus.try_recv() {
                idle = false;
                let joint = f.standard_id().and_then(|id| map.joint_at(b, id));
                if let Some(h) = joint.and_then(|j| drivers[j].on_frame(&f)) {
                    let _ = bus.send(&h.reply);
                }
            }
            let _ = bus.flush();
        }
        if idle {
            std::thread::yield_now();
        }
    }
}

fn nominal(robot: &RobotConfig, j: &keel_robot::Joint) -> f64 {
    let g = &robot.geometry;
    let ankle = nalgebra::Vector3::new(
        0.0,
        j.leg.side() * g.hip_width_m / 2.0,
        -(g.com_height_m - g.ankle_height_m),
    );
    keel_plant::kinematics::flat_foot_ik(g, j.leg, &ankle)
        .unwrap()
        .0[j.kind as usize]
}

#[test]
fn hal_cycle_and_controller_tick_allocate_nothing_over_10000_ticks() {
    ten_thousand_ticks(Mode::Plain);
}

/// What the controller runs in [`ten_thousand_ticks`].
#[derive(Debug, Clone, Copy, PartialEq)]
enum Mode {
    /// The LQR, standing.
    Plain,
    /// `kind = "mpc"` and a scripted foot lift.
    MpcLift,
    /// Walking on a velocity command (re-sent every 0.1 s on the tick thread) with this
    /// planner; with `mpc` the MPC thread solves the walking problems.
    Walking(WalkPlanner),
}

/// With `kind = "mpc"` the MPC thread solves (allocating only with `solver = "clarabel"`)
/// beside the tick thread, which reads its plans; a scripted foot lift walks the tick through
/// the weight shift, the swing and the touchdown. The tick thread still allocates nothing.
#[test]
fn controller_tick_with_the_mpc_thread_and_a_foot_lift_allocates_nothing() {
    ten_thousand_ticks(Mode::MpcLift);
}

/// Walking with each planner: the support plan, the preview servo's steps and the walking MPC's
/// problems (built on the tick thread, solved on the MPC thread) allocate nothing on the tick.
/// These drivers report the standing posture whatever they are told, so each weight shift times
/// out into a walking step whose foot "lands" half way through; the walk goes on stepping.
#[test]
fn controller_tick_walking_with_each_planner_allocates_nothing() {
    for planner in [
        WalkPlanner::CapturePoint,
        WalkPlanner::Preview,
        WalkPlanner::Mpc,
    ] {
        ten_thousand_ticks(Mode::Walking(planner));
    }
}

fn ten_thousand_ticks(mode: Mode) {
    let mpc = matches!(mode, Mode::MpcLift | Mode::Walking(WalkPlanner::Mpc));
    let instance = keel_tests::unique_instance("alloc");
    let robot = RobotConfig::reference().with_interfaces(|b| format!("shm:{}", b.interface));
    let stop = Arc::new(AtomicBool::new(false));
    let ready = Arc::new(AtomicBool::new(false));
    let responder = {
        let (r, i, s, rd) = (robot.clone(), instance.clone(), stop.clone(), ready.clone());
        std::thread::spawn(move || drivers(r, i, s, rd))
    };
    while !ready.load(Ordering::SeqCst) {
        std::thread::yield_now();
    }

    // hal side
    let cfg = HalConfig::from_robot(&robot).unwrap();
    let buses: Vec<ShmBus> = robot
        .buses
        .iter()
        .map(|b| ShmBus::open(&b.interface, &instance).unwrap())
        .collect();
    let mut hal = Hal::new(&robot, &cfg, BusSet::new(buses)).unwrap();
    hal.start(50_000_000, 20, &robot, &mut UntilDeadline)
        .unwrap();
    // controller side
    let mut params = keel_controller::balance::BalanceParams::from_robot(&robot).unwrap();
    let mut worker = None;
    if let Mode::Walking(planner) = mode {
        params.walking.planner = planner;
    }
    if mode == Mode::MpcLift {
        params.kind = keel_controller::balance::ControllerKind::Mpc;
        params.foot_lift = Some(keel_controller::balance::FootLift {
            leg: keel_robot::Leg::Left,
            at_s: 0.5,
            hold_s: 0.5,
            height_m: 0.05,
            com_inset_m: 0.02,
        });
    }
    let mut tick = keel_controller::run::Tick::new(&robot, &params).unwrap();
    let (mut commands, command_output) =
        triple_buffer::triple_buffer(&ipc_types::VelocityCommand::default());
    tick.attach_commands(command_output);
    let walking = matches!(mode, Mode::Walking(_));
    let mut walking_ticks = 0u32;
    let mut plan_ticks = 0u64;
    if mpc {
        let (mut link, w) = keel_controller::run::mpc_link(&robot, &params).unwrap();
        let s = stop.clone();
        let handle = std::thread::spawn(move || w.run(&s));
        link.set_worker(handle.thread().clone());
        tick.attach_mpc(link);
        worker = Some(handle);
    }
    let mut phases_seen = [false; 4];

    let node = svc::node(&instance).unwrap();
    let cmd_pub = svc::BoardWriter::<JointCommandSample>::open(&node, svc::JOINT_COMMAND).unwrap();
    let cmd_notify = svc::notifier(&node, svc::JOINT_COMMAND_EVENT).unwrap();
    let cmd_sub = svc::BoardReader::<JointCommandSample>::open(&node, svc::JOINT_COMMAND).unwrap();
    let cmd_listen = svc::listener(&node, svc::JOINT_COMMAND_EVENT).unwrap();
    let state_pub = svc::BoardWriter::<JointStateSample>::open(&node, svc::JOINT_STATE).unwrap();
    let state_notify = svc::notifier(&node, svc::JOINT_STATE_EVENT).unwrap();
    let state_sub = svc::BoardReader::<JointStateSample>::open(&node, svc::JOINT_STATE).unwrap();
    let tel_pub =
        ShmRing::<ControllerTelemetry>::open(&instance, svc::TELEMETRY_RING, svc::STREAM_CAPACITY)
            .unwrap();
    // The daemons' self-timing: fixed histograms recorded every tick, published every 100.
    let timing_ring = ShmRing::<ipc_types::timing::TimingSample>::open(
        &instance,
        svc::TIMING_RING,
        svc::TIMING_CAPACITY,
    )
    .unwrap();
    let mut timing_reader = ShmRing::<ipc_types::timing::TimingSample>::open(
        &instance,
        svc::TIMING_RING,
        svc::TIMING_CAPACITY,
    )
    .unwrap()
    .into_reader();
    let mut timer = ipc_types::timing::LoopTimer::new(
        ipc_types::timing::source::HAL,
        [
            ipc_types::timing::metric::WAKEUP,
            ipc_types::timing::metric::REPLY_RTT,
            ipc_types::timing::metric::TURNAROUND,
            ipc_types::timing::metric::CYCLE,
        ],
    );
    let mut seq = 0u64;

    // The same calls the hal's and the controller's process loops make per tick.
    let mut one_tick = |seq: &mut u64| {
        // A teleop's 10 Hz re-sends (each a new sequence number: a repeat is ignored).
        if walking && (*seq).is_multiple_of(100) {
            commands.write(ipc_types::VelocityCommand {
                header: ipc_types::Header {
                    seq: *seq / 100 + 1,
                    stamp_ns: 0,
                },
                vx_m_s: 0.3,
                gait: ipc_types::gait_name("walk").unwrap(),
                source_id: 1,
                ..Default::default()
            });
        }
        // hal: newest command, one cycle, publish the state.
        let t0 = ipc_types::monotonic_ns();
        svc::wait_until(&cmd_listen, ipc_types::monotonic_ns());
        let cmd = cmd_sub.read();
        let state = *hal.cycle(
            Some(&cmd).filter(|c| c.header.seq != 0),
            ipc_types::monotonic_ns() + 20_000_000,
        );
        state_pub.write(state);
        let _ = state_notify.notify();
        let t1 = ipc_types::monotonic_ns();
        for m in 0..4 {
            timer.record(m, t1 - t0 + m as u64);
        }
        timer.end_cycle(&timing_ring, false);
        // controller: newest state, one tick, publish command and telemetry.
        let s = state_sub.read();
        let publish = tick.step(Some(&s));
        // As the controller's lockstep loop does: the plan of the problem just handed over is
        // in before the next tick, so the count of solves below does not depend on how fast
        // this shared machine runs the MPC thread.
        if let Some(link) = tick.mpc_mut() {
            link.wait_caught_up(|| true);
        }
        if publish {
            *seq += 1;
            cmd_pub.write(*tick.command(*seq, ipc_types::monotonic_ns()));
            let _ = cmd_notify.notify();
        }
        walking_ticks += tick.robot_state().walking;
        let t = tick.telemetry_mut();
        phases_seen[(t.phase as usize).min(3)] = true;
        plan_ticks = t.mpc_solves;
        tel_pub.push(t);
        state
    };
    // Warm-up: connections between ports are established on first use.
    for _ in 0..200 {
        one_tick(&mut seq);
    }
    let (last, n) = counted(|| {
        let mut last = None;
        for _ in 0..10_000 {
            last = Some(one_tick(&mut seq));
        }
        last
    });
    stop.store(true, Ordering::SeqCst);
    responder.join().unwrap();
    if let Some(w) = worker {
        w.join().unwrap();
    }
    // The histograms were published: 10 200 cycles, four metrics every 100.
    let mut timing_samples = 0;
    while let ipc_types::ring::Pop::Sample(t) = timing_reader.pop() {
        timing_samples += 1;
        assert_eq!(t.histogram.count, t.cycles, "{t:?}");
    }
    assert_eq!(timing_samples, 4 * 102);
    ipc_types::ring::remove_rings(&instance);
    let last = last.unwrap();
    // The loop really ran: every joint answered, commands flowed, and the controller balanced.
    assert!(
        last.counters.frames_rx >= 12 * 10_000,
        "{:?}",
        last.counters
    );
    assert_eq!(last.counters.watchdog_trips, 0);
    assert!(seq >= 10_000);
    assert_eq!(
        ipc_types::ControllerMode::from_u32(tick.telemetry_mut().mode),
        ipc_types::ControllerMode::Balancing
    );
    if walking {
        // The walk started (after the 3 s shift timeout) and went on to the end.
        assert!(
            walking_ticks > 5_000,
            "{mode:?}: {walking_ticks} walking ticks"
        );
        assert_eq!(tick.robot_state().walking, 1, "{mode:?}");
        if mpc {
            assert!(plan_ticks >= 1_000, "{mode:?}: {plan_ticks} solves");
        }
    }
    if mode == Mode::MpcLift {
        let t = tick.telemetry_mut();
        // One problem every 10th tick, each answered before the next tick: about 1 020 solves,
        // and the LQR stood in only until the first plan arrived.
        assert!(t.mpc_solves >= 1_000, "the MPC thread answered: {t:?}");
        assert!(t.mpc_fallback_ticks <= 20, "{t:?}");
        // These drivers report the standing posture whatever they are told, so the shift
        // times out into the lift, whose foot "lands" at once; each phase ran.
        assert_eq!(phases_seen, [true, true, false, true], "{t:?}");
    }
    assert_eq!(
        n, 0,
        "{mode:?}: {n} allocations in 10 000 hal + controller ticks"
    );
}
