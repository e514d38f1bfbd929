//! The plant process: plays every joint's MIT-mode driver on the configured CAN buses and
//! integrates the biped, on the wall clock or in lockstep with the hal.
//!
//! Its loop is receive → driver → reply, and once per control period drivers → physics →
//! drivers ([`Plant`]). A driver replies to every frame addressed to it with its current
//! reading ([`keel_hal::driver`]); the body advances one period at a time:
//! - in real time, every period of the wall clock;
//! - in lockstep, once per hal cycle: the hal hands over each batch of frames
//!   ([`ipc_types::LockstepBatch`]: which joints it sent a frame to), the plant takes those
//!   frames, replies, simulates a period if the batch was a cycle's commands, and answers with
//!   the same batch number. Simulated
//!   time is thereby decoupled from wall time: runs are deterministic and do not depend on the
//!   host's speed. A frame the hal announced but the plant never received (only a broken
//!   transport loses one) is counted in the truth stream after a wall-clock guard; it never
//!   decides anything in a healthy run.

use crate::biped::{BipedModel, JointCommandJs, PlantParams};
use crate::disturbance::Scenario;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use ipc_types::ring::ShmRing;
use ipc_types::services as svc;
use ipc_types::{FootTruth, Header, LockstepBatch, MAX_JOINTS, PlantTruth};
use keel_hal::bus::{AnyBus, BusSet};
use keel_hal::driver::{DriverMode, EmulatedDriver, FrameKind, Handled};
use keel_hal::frame::CanFrame;
use keel_hal::mit::Special;
use keel_hal::motor_map::{JointReading, MotorMap};
use keel_robot::RobotConfig;
use std::io::Write;

pub use keel_daemon::{Clock, Options};

/// The plant's own options.
#[derive(Debug, Clone, Default)]
pub struct PlantOptions {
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
    Config(#[from] keel_robot::ConfigError),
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
    /// A configured SocketCAN interface is not a vcan.
    #[error("plant: refusing bus interface {0}")]
    NotVcan(String),
}

/// The simulated robot behind its drivers: what the plant process runs, without the bus loop.
pub struct Plant {
    map: MotorMap,
    drivers: Vec<EmulatedDriver>,
    model: BipedModel,
    scenario: Option<Scenario>,
    period_s: f64,
    duration_s: Option<f64>,
    /// Joints whose driver took a command frame since the last period.
    received: u64,
    /// The last command frame each joint's driver obeyed, in joint space.
    last_command: [JointCommandJs; MAX_JOINTS],
    clock: SimClock,
    log: Option<std::io::BufWriter<std::fs::File>>,
    /// In the harness (`[plant] harness`): the body is held still until a driver takes a
    /// command that is not damping.
    held: bool,
}

impl Plant {
    /// The robot at rest on both feet, every driver out of motor mode.
    pub fn new(
        robot: &RobotConfig,
        period_s: f64,
        scenario: Option<Scenario>,
        duration_s: Option<f64>,
    ) -> Result<Self, PlantError> {
        let params = PlantParams::from_robot(robot)?;
        let model = BipedModel::new(robot, &params)?;
        let map = MotorMap::new(robot);
        let drivers = map
            .slots()
            .iter()
            .map(|m| EmulatedDriver::new(m, params.limp_timeout_s))
            .collect();
        let mut plant = Self {
            map,
            drivers,
            model,
            scenario,
            period_s,
            duration_s,
            received: 0,
            last_command: [JointCommandJs::default(); MAX_JOINTS],
            clock: SimClock::default(),
            log: None,
            held: params.harness,
        };
        plant.update_shafts();
        Ok(plant)
    }

    /// Logs every frame a driver takes to a CSV file.
    pub fn log_frames_to(&mut self, path: &std::path::Path) -> Result<(), PlantError> {
        let mut w = std::io::BufWriter::new(std::fs::File::create(path)?);
        writeln!(
            w,
            "mono_ns,sim_time_s,joint,kp,kd,position_rad,velocity_rad_s,torque_nm,kind"
        )?;
        self.log = Some(w);
        Ok(())
    }

    /// Flushes the frame log.
    pub fn flush_log(&mut self) -> Result<(), PlantError> {
        if let Some(w) = self.log.as_mut() {
            w.flush()?;
        }
        Ok(())
    }

    /// A frame from bus `bus`: the driver it is addressed to takes it; returns its reply.
    /// allocates: no (the frame log, when on, writes into its buffer), blocks: no.
    pub fn on_frame(&mut self, bus: usize, frame: &CanFrame) -> Option<CanFrame> {
        let joint = self.map.joint_at(bus, frame.standard_id()?)?;
        let handled = self.drivers[joint].on_frame(frame)?;
        self.received |= 1 << joint;
        if let FrameKind::Command(_) = handled.kind {
            self.clock.command_frames += 1;
            if let Some(c) = self.drivers[joint].shaft_command() {
                self.last_command[joint] = self.map.slot(joint).to_joint(&c);
                if !is_damping(&self.last_command[joint..=joint]) {
                    // The first balance command: the harness lets go.
                    self.held = false;
                }
            }
        }
        if self.log.is_some() {
            self.log_frame(joint, &handled);
        }
        Some(handled.reply)
    }

    /// Joints whose driver took a frame since the last period or [`Plant::clear_received`]
    /// (bit `i` = joint `i`).
    pub fn received(&self) -> u64 {
        self.received
    }

    /// Forgets which joints took a frame (a batch that is no period was answered).
    pub fn clear_received(&mut self) {
        self.received = 0;
    }

    /// Simulates one control period (unless the duration is over): the drivers' clocks run,
    /// the joints obey the commands in force, the body moves, the drivers read the new shaft
    /// states. allocates: no, blocks: no.
    pub fn step(&mut self) {
        self.received = 0;
        if self
            .duration_s
            .is_some_and(|d| self.clock.time_s >= d - 1e-9)
        {
            return;
        }
        for (j, d) in self.drivers.iter_mut().enumerate() {
            d.advance(self.period_s);
            let cmd = d
                .shaft_command()
                .map(|c| self.map.slot(j).to_joint(&c))
                .unwrap_or_default();
            self.model.set_command(j, cmd);
        }
        self.clock.f_ext = self
            .scenario
            .as_ref()
            .map(|s| s.force_at(self.clock.time_s))
            .unwrap_or([0.0, 0.0]);
        // A LIPM error means a non-finite state, which only a broken model produces: the body
        // then stops moving, and the truth stream shows it. In the harness it is held still.
        if !self.held {
            let _ = self.model.step(self.period_s, self.clock.f_ext);
        }
        self.clock.periods += 1;
        self.clock.time_s = self.clock.periods as f64 * self.period_s;
        if is_damping(&self.last_command[..self.drivers.len()]) {
            self.clock.damping_periods += 1;
        }
        self.update_shafts();
    }

    /// Counts frames the hal announced that never arrived.
    pub fn count_lost_frames(&mut self, n: u32) {
        self.clock.lost_frames += u64::from(n);
    }

    /// The truth sample of the current state. allocates: no, blocks: no.
    pub fn truth(&mut self, handoff_ns: u64, work_ns: u64) -> PlantTruth {
        self.clock.seq += 1;
        let t = self.model.truth();
        let mut feet = [FootTruth::default(); 2];
        for (f, ft) in feet.iter_mut().zip(&t.feet) {
            *f = FootTruth {
                ankle_m: ft.ankle_m,
                yaw_rad: ft.yaw_rad,
                cop_m: ft.cop_m,
                normal_force_n: ft.normal_force_n,
                in_contact: u8::from(ft.in_contact),
                reserved: [0; 7],
            };
        }
        PlantTruth {
            header: Header {
                seq: self.clock.seq,
                stamp_ns: ipc_types::monotonic_ns(),
            },
            sim_time_s: self.clock.time_s,
            periods: self.clock.periods,
            com_m: t.com_m,
            com_vel_m_s: t.com_vel_m_s,
            com_acc_z_m_s2: t.com_acc_z_m_s2,
            yaw_rad: t.yaw_rad,
            yaw_rate_rad_s: t.yaw_rate_rad_s,
            cop_m: t.cop_m,
            external_force_n: self.clock.f_ext,
            feet,
            fell: u8::from(t.fell),
            reserved: [0; 7],
            fell_at_s: t.fell_at_s.unwrap_or(0.0),
            command_frames: self.clock.command_frames,
            damping_periods: self.clock.damping_periods,
            limp_joints: self
                .drivers
                .iter()
                .filter(|d| d.mode() == DriverMode::TimedOut)
                .count() as u32,
            reserved2: 0,
            lockstep_lost_frames: self.clock.lost_frames,
            handoff_ns,
            work_ns,
        }
    }

    fn update_shafts(&mut self) {
        for (j, d) in self.drivers.iter_mut().enumerate() {
            let (q, qd, tau) = self.model.joint_reading(j);
            d.set_shaft(self.map.slot(j).joint_to_motor(&JointReading {
                position_rad: q,
                velocity_rad_s: qd,
                torque_nm: tau,
            }));
        }
    }

    fn log_frame(&mut self, joint: usize, handled: &Handled) {
        let (cmd, kind) = match handled.kind {
            FrameKind::Command(c) => {
                let shaft = self.drivers[joint].to_shaft(&c);
                (self.map.slot(joint).to_joint(&shaft), "command")
            }
            FrameKind::Special(s) => (
                JointCommandJs::default(),
                match s {
                    Special::EnterMotorMode => "enter_motor_mode",
                    Special::ExitMotorMode => "exit_motor_mode",
                    Special::SetZero => "set_zero",
                },
            ),
        };
        let time_s = self.clock.time_s;
        if let Some(w) = self.log.as_mut() {
            let _ = writeln!(
                w,
                "{},{:.6},{},{},{},{},{},{},{kind}",
                ipc_types::monotonic_ns(),
                time_s,
                joint,
                cmd.kp_nm_per_rad,
                cmd.kd_nm_s_per_rad,
                cmd.position_rad,
                cmd.velocity_rad_s,
                cmd.torque_ff_nm
            );
        }
    }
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
    lost_frames: u64,
}

/// Every joint commanded to damping: kp = 0, kd > 0, τ within one torque quantisation step of 0.
fn is_damping(cmds: &[JointCommandJs]) -> bool {
    cmds.iter()
        .all(|c| c.kp_nm_per_rad == 0.0 && c.kd_nm_s_per_rad > 0.0 && c.torque_ff_nm.abs() < 0.1)
}

/// Takes every frame already received: each driver's reply goes out, flushed once.
/// allocates: no, blocks: no.
fn serve_received(plant: &mut Plant, buses: &mut BusSet<AnyBus>) {
    let mut any = false;
    buses.clear_wakeups();
    while let Ok(Some((bus, frame))) = buses.try_recv_any() {
        if let Some(reply) = plant.on_frame(bus, &frame) {
            let _ = buses.send(bus, &reply);
            any = true;
        }
    }
    if any {
        buses.flush();
    }
}

/// Runs the plant until a termination signal.
pub fn run(
    robot: &RobotConfig,
    opts: &Options,
    plant_opts: &PlantOptions,
) -> Result<(), PlantError> {
    // The plant steps at the control rate the hal cycles at: one period per command set.
    let hal_cfg = keel_hal::config::HalConfig::from_robot(robot)?;
    let rate_hz = hal_cfg.rate_hz;
    let mut plant = Plant::new(
        robot,
        1.0 / rate_hz,
        plant_opts.scenario.clone(),
        plant_opts.duration_s,
    )?;
    if let Some(p) = &plant_opts.frame_log {
        plant.log_frames_to(p)?;
    }
    let mut buses = Vec::with_capacity(robot.buses.len());
    for b in &robot.buses {
        // Emulated drivers answer every command: on a bus with real motors they would answer
        // for them. Only a virtual CAN bus is simulated on.
        if !b.interface.starts_with("shm:") {
            keel_hal::bus::link::require_vcan(&b.interface).map_err(PlantError::NotVcan)?;
        }
        let mut bus = AnyBus::open(&b.interface, &opts.instance)?;
        bus.set_wakeups(opts.clock == Clock::RealTime);
        buses.push(bus);
    }
    let mut buses = BusSet::new(buses);
    let truth = ShmRing::<PlantTruth>::open(&opts.instance, svc::TRUTH_RING, svc::STREAM_CAPACITY)?;
    match opts.clock {
        Clock::RealTime => {
            truth.push(&plant.truth(0, 0));
            run_realtime(
                &mut plant,
                &mut buses,
                &truth,
                (1e9 / rate_hz).round() as u64,
            );
        }
        Clock::Lockstep => {
            let node = svc::node(&opts.instance)?;
            let link = LockstepPorts {
                sent: svc::BoardReader::<LockstepBatch>::open(&node, svc::LOCKSTEP_SENT)?,
                sent_event: svc::listener(&node, svc::LOCKSTEP_SENT_EVENT)?,
                done: svc::BoardWriter::<LockstepBatch>::open(&node, svc::LOCKSTEP_DONE)?,
                done_event: svc::notifier(&node, svc::LOCKSTEP_DONE_EVENT)?,
            };
            // The first truth sample says the plant is ready: its buses and hand-offs are open.
            truth.push(&plant.truth(0, 0));
            // The hal's guard on a silent peer is also how long an announced frame may take:
            // only a broken transport loses one.
            let guard_ns = (hal_cfg.lockstep_timeout_ms * 1e6) as u64;
            run_lockstep(&mut plant, &mut buses, &truth, &link, guard_ns);
        }
    }
    plant.flush_log()
}

/// Real time: a period every `period_ns` of the wall clock; frames answered as they come.
fn run_realtime(
    plant: &mut Plant,
    buses: &mut BusSet<AnyBus>,
    truth: &ShmRing<PlantTruth>,
    period_ns: u64,
) {
    let mut next_step = ipc_types::monotonic_ns() + period_ns;
    while !keel_daemon::terminate_requested() {
        // Checked before reading so that a flooded bus cannot hold simulated time still.
        let now = ipc_types::monotonic_ns();
        if now >= next_step {
            let t0 = now;
            plant.step();
            truth.push(&plant.truth(0, ipc_types::monotonic_ns() - t0));
            next_step += period_ns;
            if next_step + 10 * period_ns < now {
                // Fell far behind (machine overloaded): do not try to catch up in a burst.
                next_step = now + period_ns;
            }
            continue;
        }
        match buses.recv_until(next_step) {
            Ok(Some((bus, frame))) => {
                if let Some(reply) = plant.on_frame(bus, &frame) {
                    let _ = buses.send(bus, &reply);
                }
                serve_received(plant, buses);
                buses.flush();
            }
            Ok(None) => {}
            Err(_) => std::thread::yield_now(),
        }
    }
}

/// The plant's ends of the lockstep hand-offs.
struct LockstepPorts {
    sent: svc::BoardReader<LockstepBatch>,
    sent_event: Listener<ipc::Service>,
    done: svc::BoardWriter<LockstepBatch>,
    done_event: Notifier<ipc::Service>,
}

/// Lockstep: each batch the hal hands over is answered once its frames are in, and a period is
/// simulated after each batch of commands. Frames that belong to no batch (another program on
/// the bus) are taken as they come.
fn run_lockstep(
    plant: &mut Plant,
    buses: &mut BusSet<AnyBus>,
    truth: &ShmRing<PlantTruth>,
    link: &LockstepPorts,
    guard_ns: u64,
) {
    let mut last_batch = link.sent.read().batch;
    let event_fd = svc::listener_fd(&link.sent_event);
    while !keel_daemon::terminate_requested() {
        let batch = link.sent.read();
        if batch.batch == last_batch {
            // Frames that arrive meanwhile (another node's, a flood) are taken as they come, so
            // they cannot fill a receive buffer until the kernel drops the next batch.
            if buses.wait_with(event_fd, ipc_types::monotonic_ns() + 100_000_000) {
                svc::drain(&link.sent_event);
            }
            serve_received(plant, buses);
            continue;
        }
        let taken = ipc_types::monotonic_ns();
        last_batch = batch.batch;
        serve_received(plant, buses);
        // The announced frames, which may trail the hand-off by a moment on SocketCAN.
        let guard = taken.saturating_add(guard_ns);
        while plant.received() & batch.joint_mask != batch.joint_mask
            && ipc_types::monotonic_ns() < guard
            && !keel_daemon::terminate_requested()
        {
            match buses.recv_until(guard) {
                Ok(Some((bus, frame))) => {
                    if let Some(reply) = plant.on_frame(bus, &frame) {
                        let _ = buses.send(bus, &reply);
                    }
                }
                Ok(None) => {}
                Err(_) => std::thread::yield_now(),
            }
        }
        buses.flush();
        let answered = plant.received();
        if !keel_daemon::terminate_requested() {
            plant.count_lost_frames((batch.joint_mask & !answered).count_ones());
        }
        if batch.kind == LockstepBatch::PERIOD {
            plant.step();
        } else {
            plant.clear_received();
        }
        let done = ipc_types::monotonic_ns();
        if batch.kind == LockstepBatch::PERIOD {
            truth.push(&plant.truth(taken.saturating_sub(batch.header.stamp_ns), done - taken));
        }
        link.done.write(LockstepBatch {
            header: Header {
                seq: batch.batch,
                stamp_ns: ipc_types::monotonic_ns(),
            },
            joint_mask: answered,
            ..batch
        });
        let _ = link.done_event.notify();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use keel_hal::mit::{self, MitCommand, Special};

    /// The reference robot, its CoM 2 cm ahead of the ankles (it falls forward if let go),
    /// with `harness` as given.
    fn plant(harness: bool) -> Plant {
        let text = keel_robot::REFERENCE_ROBOT_TOML.replace(
            "[plant]",
            &format!("[plant]\ninitial_com_offset_m = [0.02, 0.0]\nharness = {harness}"),
        );
        let robot = RobotConfig::from_toml(&text, "test").unwrap();
        Plant::new(&robot, 0.001, None, None).unwrap()
    }

    /// Every driver into motor mode, then one command each (damping, or stiff at zero).
    fn command_all(p: &mut Plant, stiff: bool) {
        for j in 0..p.drivers.len() {
            let m = *p.map.slot(j);
            let _ = p.on_frame(
                m.bus,
                &mit::special_frame(m.can_id, Special::EnterMotorMode),
            );
            let c = MitCommand {
                position_rad: m.zero_offset_rad,
                velocity_rad_s: 0.0,
                kp_nm_per_rad: if stiff { 50.0 } else { 0.0 },
                kd_nm_s_per_rad: 1.0,
                torque_nm: 0.0,
            };
            let f = mit::encode_command(m.can_id, &c, &m.ranges).unwrap();
            let _ = p.on_frame(m.bus, &f);
        }
    }

    fn com_x(p: &Plant) -> f64 {
        p.model.truth().com_m[0]
    }

    #[test]
    fn a_robot_in_the_harness_is_held_until_the_first_command_that_is_not_damping() {
        let mut free = plant(false);
        let mut held = plant(true);
        let x0 = com_x(&held);
        for _ in 0..300 {
            command_all(&mut free, false);
            free.step();
            command_all(&mut held, false);
            held.step();
        }
        // Limp (damped) for 0.3 s: the free robot tips forward, the held one has not moved.
        assert!(com_x(&free) - x0 > 1e-3, "{} {x0}", com_x(&free));
        assert_eq!(com_x(&held), x0);
        // The first balance command lets go: the body moves from then on.
        command_all(&mut held, true);
        for _ in 0..300 {
            held.step();
        }
        assert_ne!(com_x(&held), x0);
        assert!(!held.held);
    }
}
