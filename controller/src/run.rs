//! The controller process: a fixed-rate loop on absolute `CLOCK_MONOTONIC` deadlines (or, in
//! lockstep, one tick per joint-state sample), publishing joint commands and telemetry every tick.
//!
//! Per tick it records wake-up latency and compute time and counts overruns. A joint state that
//! stops arriving or reports stale joints makes the loop hold its last command and report, rather
//! than act on old data; the hal's watchdog takes over if the controller itself goes silent.

use crate::balance::{BalanceController, BalanceParams};
use ipc_types::ring::ShmRing;
use ipc_types::robot::RobotConfig;
use ipc_types::services as svc;
use ipc_types::{
    ControllerMode, ControllerTelemetry, Header, JointCommandSample, JointStateSample, JointStatus,
    MAX_JOINTS, process,
};

pub use ipc_types::process::Clock;

/// Process options.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// Shared-memory instance.
    pub instance: String,
    /// Pacing.
    pub clock: Clock,
}

/// Error of [`run`].
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// Config.
    #[error(transparent)]
    Config(#[from] ipc_types::robot::ConfigError),
    /// The balance controller cannot be built for this robot.
    #[error(transparent)]
    Balance(#[from] crate::balance::BalanceError),
    /// iceoryx2.
    #[error(transparent)]
    Ipc(#[from] svc::IpcError),
    /// The telemetry ring.
    #[error(transparent)]
    Ring(#[from] ipc_types::ring::RingError),
}

/// The per-tick part of the loop that does not touch IPC: freshness bookkeeping, the balance
/// controller, and the command and telemetry samples. Kept separate so that a test can run
/// it under a counting allocator.
pub struct Tick {
    ctrl: BalanceController,
    joint_count: usize,
    stale_limit: u32,
    period_s: f64,
    last_state_seq: u64,
    ticks_since_state: u32,
    started: bool,
    command: JointCommandSample,
    telemetry: ControllerTelemetry,
    q: [f64; MAX_JOINTS],
    qd: [f64; MAX_JOINTS],
    tau: [f64; MAX_JOINTS],
}

impl Tick {
    /// Builds the tick for `robot` with `params`.
    pub fn new(
        robot: &RobotConfig,
        params: &BalanceParams,
    ) -> Result<Self, crate::balance::BalanceError> {
        let n = robot.joints.len();
        Ok(Self {
            ctrl: BalanceController::new(robot, params)?,
            joint_count: n,
            stale_limit: params.stale_ticks,
            period_s: 1.0 / params.rate_hz,
            last_state_seq: 0,
            ticks_since_state: 0,
            started: false,
            command: JointCommandSample {
                joint_count: n as u32,
                ..Default::default()
            },
            telemetry: ControllerTelemetry::default(),
            q: [0.0; MAX_JOINTS],
            qd: [0.0; MAX_JOINTS],
            tau: [0.0; MAX_JOINTS],
        })
    }

    /// One tick on the newest joint state (if any arrived). Returns whether a command should be
    /// published: not before the first complete state, and not while in Fault (silence lets the
    /// hal's watchdog damp the joints). allocates: no, blocks: no.
    pub fn step(&mut self, state: Option<&JointStateSample>) -> bool {
        let n = self.joint_count;
        let mut stale_joints = false;
        let fresh = match state {
            Some(s) if s.header.seq != self.last_state_seq && s.joint_count as usize == n => {
                self.last_state_seq = s.header.seq;
                self.ticks_since_state = 0;
                let all_fresh = s.joints[..n]
                    .iter()
                    .all(|j| j.status() == JointStatus::Fresh);
                if all_fresh {
                    for i in 0..n {
                        self.q[i] = s.joints[i].position_rad;
                        self.qd[i] = s.joints[i].velocity_rad_s;
                        self.tau[i] = s.joints[i].torque_nm;
                    }
                }
                stale_joints = !all_fresh;
                all_fresh
            }
            _ => {
                self.ticks_since_state = self.ticks_since_state.saturating_add(1);
                false
            }
        };
        self.telemetry.tick += 1;
        self.telemetry.state_seq = self.last_state_seq;
        if fresh {
            match self.ctrl.tick(
                &self.q[..n],
                &self.qd[..n],
                &self.tau[..n],
                self.period_s,
                &mut self.command.joints[..n],
            ) {
                Ok(t) => {
                    self.started = true;
                    t.write_to(&mut self.telemetry);
                    self.telemetry.mode = ControllerMode::Balancing as u32;
                }
                Err(_) => {
                    // The state makes no sense to the model (non-finite, out of reach, fallen):
                    // stop commanding, so the hal's watchdog damps every joint, and report it.
                    self.telemetry.mode = ControllerMode::Fault as u32;
                }
            }
        } else if self.started {
            // Stale joints, or no new state for `stale_ticks` ticks: keep sending the last
            // command unchanged and say so; never compute on old data. (A tick that merely
            // finds no new sample yet, within the limit, is phase jitter between two loops.)
            if stale_joints || self.ticks_since_state >= self.stale_limit {
                self.telemetry.mode = ControllerMode::Holding as u32;
                self.telemetry.stale_ticks += 1;
            }
        } else {
            self.telemetry.mode = ControllerMode::Starting as u32;
        }
        self.command.state_seq = self.last_state_seq;
        self.started && ControllerMode::from_u32(self.telemetry.mode) != ControllerMode::Fault
    }

    /// Sequence number of the last joint-state sample taken.
    pub fn last_state_seq(&self) -> u64 {
        self.last_state_seq
    }

    /// The command to publish (after a `step` that returned true).
    pub fn command(&mut self, seq: u64, stamp_ns: u64) -> &JointCommandSample {
        self.command.header = Header { seq, stamp_ns };
        &self.command
    }

    /// Telemetry of the last step, with timing filled in by the caller.
    pub fn telemetry_mut(&mut self) -> &mut ControllerTelemetry {
        &mut self.telemetry
    }
}

/// Runs the loop until SIGINT/SIGTERM.
pub fn run(robot: &RobotConfig, opts: &RunOptions) -> Result<(), RunError> {
    let params = BalanceParams::from_robot(robot)?;
    let node = svc::node(&opts.instance)?;
    let states = svc::BoardReader::<JointStateSample>::open(&node, svc::JOINT_STATE)?;
    let state_event = svc::listener(&node, svc::JOINT_STATE_EVENT)?;
    let commands = svc::BoardWriter::<JointCommandSample>::open(&node, svc::JOINT_COMMAND)?;
    let command_event = svc::notifier(&node, svc::JOINT_COMMAND_EVENT)?;
    let telemetry = ShmRing::<ControllerTelemetry>::open(
        &opts.instance,
        svc::TELEMETRY_RING,
        svc::STREAM_CAPACITY,
    )?;

    let mut tick = Tick::new(robot, &params)?;
    let _rt = process::apply_realtime("keel-controller", &params.realtime);
    let period = (1e9 / params.rate_hz).round() as u64;
    let mut deadline = ipc_types::monotonic_ns() + period;
    let mut seq = 0u64;
    let mut overruns = 0u64;
    tracing::info!(
        "controller: {} joints, {} Hz, {:?}",
        robot.joints.len(),
        params.rate_hz,
        opts.clock
    );

    while !process::terminate_requested() {
        let (wake, latency, state) = match opts.clock {
            Clock::RealTime => {
                process::sleep_until(deadline);
                let wake = ipc_types::monotonic_ns();
                (wake, wake.saturating_sub(deadline), states.read())
            }
            Clock::Lockstep => {
                // The plant paces the loop: tick when the next state arrives.
                let mut s = states.read();
                while s.header.seq == tick.last_state_seq() && !process::terminate_requested() {
                    svc::wait_until(&state_event, ipc_types::monotonic_ns() + 100_000_000);
                    s = states.read();
                }
                let wake = ipc_types::monotonic_ns();
                (wake, wake.saturating_sub(s.header.stamp_ns), s)
            }
        };
        if process::terminate_requested() {
            break;
        }
        let publish = tick.step(Some(&state));
        if publish {
            seq += 1;
            commands.write(*tick.command(seq, ipc_types::monotonic_ns()));
            let _ = command_event.notify();
        }
        let done = ipc_types::monotonic_ns();
        if opts.clock == Clock::RealTime {
            deadline += period;
            if done > deadline {
                overruns += 1;
                // Skip the deadlines already missed rather than bursting to catch up.
                while deadline < done {
                    deadline += period;
                }
            }
        }
        let t = tick.telemetry_mut();
        t.wakeup_latency_ns = latency;
        t.compute_ns = done - wake;
        t.overruns = overruns;
        t.header = Header {
            seq: t.tick,
            stamp_ns: done,
        };
        telemetry.push(t);
    }
    tracing::info!("controller: termination requested, stopping");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use ipc_types::JointState;
    use ipc_types::robot::{Leg, RobotConfig};

    /// A joint-state sample of the nominal standing posture, all joints fresh.
    fn standing(robot: &RobotConfig, seq: u64) -> JointStateSample {
        let g = &robot.geometry;
        let fk = crate::kinematics::LegGeometry::new(g);
        let mut s = JointStateSample {
            joint_count: robot.joints.len() as u32,
            ..Default::default()
        };
        s.header.seq = seq;
        for leg in Leg::BOTH {
            let sole =
                nalgebra::Vector3::new(0.0, leg.side() * g.hip_width_m / 2.0, -g.com_height_m);
            let q = fk.inverse(leg, &sole, 0.0).unwrap();
            for (k, kind) in ipc_types::robot::JointKind::CHAIN.iter().enumerate() {
                s.joints[robot.joint_index(leg, *kind)] = JointState {
                    position_rad: q[k],
                    ..Default::default()
                };
            }
        }
        s
    }

    fn tick() -> (RobotConfig, Tick) {
        let r = RobotConfig::reference();
        let p = BalanceParams::from_robot(&r).unwrap();
        let t = Tick::new(&r, &p).unwrap();
        (r, t)
    }

    fn mode(t: &mut Tick) -> ControllerMode {
        ControllerMode::from_u32(t.telemetry_mut().mode)
    }

    #[test]
    fn waits_for_a_first_state_before_commanding() {
        let (_, mut t) = tick();
        assert!(!t.step(None));
        assert_eq!(mode(&mut t), ControllerMode::Starting);
    }

    #[test]
    fn balances_on_fresh_states() {
        let (r, mut t) = tick();
        for seq in 1..=5 {
            assert!(t.step(Some(&standing(&r, seq))));
            assert_eq!(mode(&mut t), ControllerMode::Balancing);
        }
        assert_eq!(t.command(1, 0).state_seq, 5);
    }

    #[test]
    fn holds_after_stale_ticks_without_a_new_state() {
        let (r, mut t) = tick();
        let s = standing(&r, 1);
        t.step(Some(&s));
        let before = t.command(1, 0).joints;
        // The same sample again is no new data: within the limit it is phase jitter...
        t.step(Some(&s));
        t.step(Some(&s));
        assert_eq!(mode(&mut t), ControllerMode::Balancing);
        // ...at the limit (3 ticks) the controller holds and says so.
        t.step(Some(&s));
        assert_eq!(mode(&mut t), ControllerMode::Holding);
        assert_eq!(t.telemetry_mut().stale_ticks, 1);
        assert_eq!(
            t.command(2, 0).joints,
            before,
            "holding resends the last command unchanged"
        );
        // A new sample resumes balancing.
        t.step(Some(&standing(&r, 2)));
        assert_eq!(mode(&mut t), ControllerMode::Balancing);
    }

    #[test]
    fn a_state_the_model_rejects_stops_commanding() {
        let (r, mut t) = tick();
        assert!(t.step(Some(&standing(&r, 1))));
        let mut s = standing(&r, 2);
        s.joints[0].velocity_rad_s = f64::NAN;
        assert!(
            !t.step(Some(&s)),
            "a fault must leave the joints to the hal's watchdog"
        );
        assert_eq!(mode(&mut t), ControllerMode::Fault);
        assert!(
            t.step(Some(&standing(&r, 3))),
            "a sane state resumes balancing"
        );
    }

    #[test]
    fn a_stale_joint_makes_it_hold_at_once() {
        let (r, mut t) = tick();
        t.step(Some(&standing(&r, 1)));
        let before = t.command(1, 0).joints;
        let mut s = standing(&r, 2);
        s.joints[3].position_rad += 0.2; // must not be acted on
        s.joints[3].status = JointStatus::Stale as u8;
        t.step(Some(&s));
        assert_eq!(mode(&mut t), ControllerMode::Holding);
        assert_eq!(t.command(2, 0).joints, before);
    }
}
