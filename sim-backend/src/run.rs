//! The plant process: emulates every joint's MIT-mode driver on the configured CAN buses and
//! integrates the biped, on the wall clock or in lockstep with the command stream.
//!
//! A driver replies to every frame it receives, special frames included, with its current
//! position, velocity and torque (reference §2); commands only act in motor mode. In lockstep
//! the body advances one control period once every joint has received a command frame for it,
//! so simulated time is decoupled from wall time and runs are deterministic.

use crate::biped::{BipedModel, JointCommandJs, PlantParams};
use crate::disturbance::Scenario;
use ipc_types::ring::ShmRing;
use ipc_types::robot::RobotConfig;
use ipc_types::services as svc;
use ipc_types::{FootTruth, Header, MAX_JOINTS, PlantTruth, process};
use keel_hal::bus::{AnyBus, BusSet};
use keel_hal::mit::{self, MitRanges, Special};
use std::io::Write;

pub use ipc_types::process::Clock;

/// Plant process options.
#[derive(Debug, Clone)]
pub struct PlantOptions {
    /// Shared-memory instance.
    pub instance: String,
    /// Pacing.
    pub clock: Clock,
    /// Simulated seconds after which time stops (the plant keeps answering).
    pub duration_s: Option<f64>,
    /// Disturbances.
    pub scenario: Option<Scenario>,
    /// CSV log of every command frame received.
    pub frame_log: Option<std::path::PathBuf>,
}

/// Error of [`run`].
#[derive(Debug, thiserror::Error)]
pub enum PlantError {
    /// Config.
    #[error(transparent)]
    Config(#[from] ipc_types::robot::ConfigError),
    /// A bus.
    #[error(transparent)]
    Open(#[from] keel_hal::bus::OpenError),
    /// iceoryx2.
    #[error(transparent)]
    Ipc(#[from] svc::IpcError),
    /// The truth ring.
    #[error(transparent)]
    Ring(#[from] ipc_types::ring::RingError),
    /// The frame log.
    #[error("frame log: {0}")]
    Io(#[from] std::io::Error),
}

/// Lockstep: wall time after the first frame of a command set beyond which a partial set is
/// simulated anyway (a bus is down). The hal sends a whole set back to back, so a healthy set
/// completes far sooner, even under emulation.
const PARTIAL_SET_TIMEOUT_NS: u64 = 100_000_000;

#[derive(Clone, Copy)]
struct Driver {
    can_id: u16,
    host_id: u16,
    ranges: MitRanges,
    reply_bytes: u8,
    direction: f64,
    zero_offset_rad: f64,
    motor_mode: bool,
}

/// Runs the plant until a termination signal.
pub fn run(robot: &RobotConfig, opts: &PlantOptions) -> Result<(), PlantError> {
    let params = PlantParams::from_robot(robot)?;
    let mut model = BipedModel::new(robot, &params)?;
    // The plant steps at the control rate the hal cycles at: one period per command set.
    let rate_hz = keel_hal::config::HalConfig::from_robot(robot)?.rate_hz;
    let period_s = 1.0 / rate_hz;
    let period_ns = (1e9 / rate_hz).round() as u64;

    let mut buses = Vec::with_capacity(robot.buses.len());
    for b in &robot.buses {
        buses.push(AnyBus::open(&b.interface, &opts.instance)?);
    }
    let mut buses = BusSet::new(buses);
    let mut drivers: Vec<Driver> = robot
        .joints
        .iter()
        .map(|j| Driver {
            can_id: j.can_id,
            host_id: robot.buses[j.bus].host_id,
            ranges: MitRanges::from(&j.motor),
            reply_bytes: j.motor.reply_bytes,
            direction: j.direction,
            zero_offset_rad: j.zero_offset_rad,
            motor_mode: false,
        })
        .collect();
    // joint_of[bus][can id] = joint + 1.
    let mut joint_of = vec![[0u8; 2048]; robot.buses.len()];
    for (i, j) in robot.joints.iter().enumerate() {
        joint_of[j.bus][usize::from(j.can_id)] = (i + 1) as u8;
    }

    let truth_pub =
        ShmRing::<PlantTruth>::open(&opts.instance, svc::TRUTH_RING, svc::STREAM_CAPACITY)?;
    let mut log = match &opts.frame_log {
        Some(p) => {
            let mut w = std::io::BufWriter::new(std::fs::File::create(p)?);
            writeln!(
                w,
                "mono_ns,sim_time_s,joint,kp,kd,position_rad,velocity_rad_s,torque_nm,kind"
            )?;
            Some(w)
        }
        None => None,
    };

    let n = robot.joints.len();
    let mut got = [false; MAX_JOINTS];
    let mut last_cmd = [JointCommandJs::default(); MAX_JOINTS];
    let mut sim = SimClock::default();
    let mut next_step = ipc_types::monotonic_ns() + period_ns;
    // Lockstep: when the first command frame of the current set arrived.
    let mut set_started: Option<u64> = None;
    let frozen = |t: f64| opts.duration_s.is_some_and(|d| t >= d - 1e-9);
    publish_truth(&truth_pub, &model, &mut sim);

    while !process::terminate_requested() {
        // Checked before reading so that a flooded bus cannot hold simulated time still.
        if opts.clock == Clock::RealTime && ipc_types::monotonic_ns() >= next_step {
            if !frozen(sim.time_s) {
                sim.step(&mut model, period_s, opts.scenario.as_ref(), &last_cmd[..n]);
            }
            got = [false; MAX_JOINTS];
            publish_truth(&truth_pub, &model, &mut sim);
            next_step += period_ns;
            let now = ipc_types::monotonic_ns();
            if next_step + 10 * period_ns < now {
                // Fell far behind (machine overloaded): do not try to catch up in a burst.
                next_step = now + period_ns;
            }
            continue;
        }
        let deadline = match (opts.clock, set_started) {
            (Clock::RealTime, _) => next_step,
            (Clock::Lockstep, Some(t)) => t + PARTIAL_SET_TIMEOUT_NS,
            (Clock::Lockstep, None) => ipc_types::monotonic_ns() + 100_000_000,
        };
        let (bus, frame) = match buses.recv_until(deadline) {
            Ok(Some(x)) => x,
            Ok(None) => {
                // Lockstep with part of a command set and no more coming (a bus is down):
                // advance anyway, with the silent joints' drivers keeping their last command
                // (until their own timeout makes them limp), so simulated time goes on.
                if opts.clock == Clock::Lockstep && set_started.is_some() {
                    if !frozen(sim.time_s) {
                        sim.step(&mut model, period_s, opts.scenario.as_ref(), &last_cmd[..n]);
                    }
                    got = [false; MAX_JOINTS];
                    set_started = None;
                    publish_truth(&truth_pub, &model, &mut sim);
                }
                continue;
            }
            Err(_) => {
                std::thread::yield_now();
                continue;
            }
        };
        let Some(id) = frame.standard_id() else {
            continue;
        };
        let slot = joint_of[bus][usize::from(id)];
        if slot == 0 {
            continue; // not addressed to any emulated driver (e.g. another motor's reply)
        }
        let j = usize::from(slot - 1);
        let d = &mut drivers[j];
        model.mark_frame(j);
        if let Some(s) = mit::parse_special(&frame) {
            if let Some(w) = log.as_mut() {
                let kind = match s {
                    Special::EnterMotorMode => "enter_motor_mode",
                    Special::ExitMotorMode => "exit_motor_mode",
                    Special::SetZero => "set_zero",
                };
                let _ = writeln!(
                    w,
                    "{},{:.6},{},0,0,0,0,0,{kind}",
                    ipc_types::monotonic_ns(),
                    sim.time_s,
                    j
                );
            }
            match s {
                Special::EnterMotorMode => d.motor_mode = true,
                Special::ExitMotorMode => {
                    d.motor_mode = false;
                    model.set_command(j, JointCommandJs::default());
                }
                Special::SetZero => {
                    // The driver's reading becomes 0 here: m = d·q + o' = 0.
                    let (q, _, _) = model.joint_reading(j);
                    d.zero_offset_rad = -d.direction * q;
                }
            }
        } else if let Ok(c) = mit::decode_command(&frame, d.can_id, &d.ranges) {
            let js = JointCommandJs {
                position_rad: d.direction * (c.position_rad - d.zero_offset_rad),
                velocity_rad_s: d.direction * c.velocity_rad_s,
                kp_nm_per_rad: c.kp_nm_per_rad,
                kd_nm_s_per_rad: c.kd_nm_s_per_rad,
                torque_ff_nm: d.direction * c.torque_nm,
            };
            sim.command_frames += 1;
            if d.motor_mode {
                model.set_command(j, js);
                last_cmd[j] = js;
            }
            got[j] = true;
            set_started.get_or_insert_with(ipc_types::monotonic_ns);
            if let Some(w) = log.as_mut() {
                let _ = writeln!(
                    w,
                    "{},{:.6},{},{},{},{},{},{},command",
                    ipc_types::monotonic_ns(),
                    sim.time_s,
                    j,
                    js.kp_nm_per_rad,
                    js.kd_nm_s_per_rad,
                    js.position_rad,
                    js.velocity_rad_s,
                    js.torque_ff_nm
                );
            }
        } else {
            continue; // malformed: a real driver ignores it
        }
        let (q, qd, tau) = model.joint_reading(j);
        let reply = mit::encode_reply(
            d.host_id,
            d.can_id as u8,
            d.direction * q + d.zero_offset_rad,
            d.direction * qd,
            d.direction * tau,
            &d.ranges,
            d.reply_bytes,
            [40, 0], // 40 °C, no error
        );
        let _ = buses.send(bus, &reply);
        if opts.clock == Clock::Lockstep && got[..n].iter().all(|g| *g) {
            if !frozen(sim.time_s) {
                sim.step(&mut model, period_s, opts.scenario.as_ref(), &last_cmd[..n]);
            }
            got = [false; MAX_JOINTS];
            set_started = None;
            publish_truth(&truth_pub, &model, &mut sim);
        }
    }
    if let Some(mut w) = log {
        w.flush()?;
    }
    Ok(())
}

/// Simulated time and the counters published with the truth.
#[derive(Debug, Default)]
struct SimClock {
    seq: u64,
    periods: u64,
    time_s: f64,
    f_ext: [f64; 2],
    command_frames: u64,
    damping_periods: u64,
}

impl SimClock {
    fn step(
        &mut self,
        model: &mut BipedModel,
        period_s: f64,
        scenario: Option<&Scenario>,
        cmds: &[JointCommandJs],
    ) {
        self.f_ext = scenario
            .map(|s| s.force_at(self.time_s))
            .unwrap_or([0.0, 0.0]);
        // A LIPM error means a non-finite state, which only a broken model produces: the body
        // then stops moving, and the truth stream shows it.
        let _ = model.step(period_s, self.f_ext);
        self.periods += 1;
        self.time_s = self.periods as f64 * period_s;
        if is_damping(cmds) {
            self.damping_periods += 1;
        }
    }
}

fn publish_truth(publisher: &ShmRing<PlantTruth>, model: &BipedModel, sim: &mut SimClock) {
    sim.seq += 1;
    let t = model.truth();
    let mut feet = [FootTruth::default(); 2];
    for (f, ft) in feet.iter_mut().zip(&t.feet) {
        *f = FootTruth {
            ankle_m: ft.ankle_m,
            cop_m: ft.cop_m,
            normal_force_n: ft.normal_force_n,
            in_contact: u8::from(ft.in_contact),
            reserved: [0; 7],
        };
    }
    publisher.push(&PlantTruth {
        header: Header {
            seq: sim.seq,
            stamp_ns: ipc_types::monotonic_ns(),
        },
        sim_time_s: sim.time_s,
        periods: sim.periods,
        com_m: t.com_m,
        com_vel_m_s: t.com_vel_m_s,
        cop_m: t.cop_m,
        external_force_n: sim.f_ext,
        feet,
        fell: u8::from(t.fell),
        reserved: [0; 7],
        fell_at_s: t.fell_at_s.unwrap_or(0.0),
        command_frames: sim.command_frames,
        damping_periods: sim.damping_periods,
        limp_joints: t.limp_joints,
        reserved2: 0,
    });
}

/// Every joint commanded to damping: kp = 0, kd > 0, τ within one torque quantisation step of 0.
fn is_damping(cmds: &[JointCommandJs]) -> bool {
    cmds.iter()
        .all(|c| c.kp_nm_per_rad == 0.0 && c.kd_nm_s_per_rad > 0.0 && c.torque_ff_nm.abs() < 0.1)
}
