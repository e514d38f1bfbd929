//! Keel's wire contract: the samples that cross process boundaries over shared memory, the enums
//! they carry, the service names they travel on ([`services`]) and the two ways they travel
//! (iceoryx2 blackboards and events, [`services`]; the broadcast ring, [`ring`]).
//!
//! Every sample is `#[repr(C)]`, fixed-size and [`ZeroCopySend`], so it can be written straight
//! into shared memory without serialisation (docs/transport.md). Joint arrays have a fixed
//! capacity of [`MAX_JOINTS`] with an explicit count; index `i` always means joint `i` of the
//! robot description, in file order. Every sample carries a [`Header`] with a sequence number
//! and a `CLOCK_MONOTONIC` timestamp; a [`JointStateSample`] names the command sequence it
//! answers. Enums travel as integers; each has its Rust type here with a decoder that reads an
//! unknown value safely.
//!
//! **What belongs here.** Only what two separately built processes must agree on, byte for
//! byte: sample layouts (pinned by a test), their enums and flags, service names, and the
//! transport code that moves them. The robot description lives in `keel-robot`, the daemons'
//! shared start-up in `keel-daemon`; this crate depends on no CLI, logging or config-format
//! crate.
#![deny(missing_docs)]

pub mod ring;
pub mod services;
pub mod timing;

use iceoryx2::prelude::ZeroCopySend;

/// Capacity of every per-joint array on the wire.
pub const MAX_JOINTS: usize = 32;

/// Sequence number and timestamp carried by every sample.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("keel::Header")]
#[repr(C)]
pub struct Header {
    /// Per-publisher sequence number, starting at 1 and incremented by one per sample.
    pub seq: u64,
    /// `CLOCK_MONOTONIC` time the sample was written, in nanoseconds.
    pub stamp_ns: u64,
}

/// Reads `CLOCK_MONOTONIC` in nanoseconds. allocates: no, blocks: no.
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec into memory we own.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// One joint's MIT-mode command, in joint space (the hal applies direction and zero offset).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("keel::JointCommand")]
#[repr(C)]
pub struct JointCommand {
    /// Desired position, rad.
    pub position_rad: f64,
    /// Desired velocity, rad/s.
    pub velocity_rad_s: f64,
    /// Position gain, N·m/rad.
    pub kp_nm_per_rad: f64,
    /// Velocity gain, N·m·s/rad.
    pub kd_nm_s_per_rad: f64,
    /// Feed-forward torque, N·m.
    pub torque_ff_nm: f64,
}

/// Joint commands for the whole robot, published by the controller once per tick.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("keel::JointCommandSample")]
#[repr(C)]
pub struct JointCommandSample {
    /// Sequence and timestamp.
    pub header: Header,
    /// Sequence number of the joint-state sample this command was computed from (0: none).
    pub state_seq: u64,
    /// Number of valid entries in `joints`; 0 says "no command this tick" (see
    /// [`JointCommandSample::no_command`]).
    pub joint_count: u32,
    /// Fingerprint of the robot description the command was computed for
    /// (`keel_robot::RobotConfig::fingerprint`): the hal drops a command for another robot.
    pub robot_fingerprint: u32,
    /// Per-joint commands; entries at and beyond `joint_count` are ignored.
    pub joints: [JointCommand; MAX_JOINTS],
}

impl JointCommandSample {
    /// A sample that carries no command: the controller took joint state `state_seq` and has
    /// nothing to command (it is in Fault). The hal treats it as a missing command (its watchdog
    /// counts it); in lockstep it is how the controller answers a state without commanding, so
    /// the hal need not wait out a wall-clock guard.
    pub fn no_command(header: Header, state_seq: u64) -> Self {
        Self {
            header,
            state_seq,
            ..Self::default()
        }
    }
}

impl Default for JointCommandSample {
    fn default() -> Self {
        Self {
            header: Header::default(),
            state_seq: 0,
            joint_count: 0,
            robot_fingerprint: 0,
            joints: [JointCommand::default(); MAX_JOINTS],
        }
    }
}

/// Freshness of one joint's reading in a [`JointStateSample`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum JointStatus {
    /// The motor replied within this cycle's deadline.
    Fresh = 0,
    /// No reply this cycle; the values are the last good ones.
    Stale = 1,
    /// The driver reported a fault, or the joint never answered.
    Fault = 2,
}

impl JointStatus {
    /// Decodes the wire byte; unknown values read as [`JointStatus::Fault`].
    pub fn from_u8(v: u8) -> Self {
        match v {
            0 => Self::Fresh,
            1 => Self::Stale,
            _ => Self::Fault,
        }
    }
}

/// One joint's measured state, in joint space.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("keel::JointState")]
#[repr(C)]
pub struct JointState {
    /// Position, rad.
    pub position_rad: f64,
    /// Velocity, rad/s.
    pub velocity_rad_s: f64,
    /// Measured torque, N·m.
    pub torque_nm: f64,
    /// [`JointStatus`] as a byte.
    pub status: u8,
    /// [`joint_flags`] bits: what the hal did about this joint this cycle.
    pub flags: u8,
    /// Reserved, zero.
    pub reserved: [u8; 6],
}

impl JointState {
    /// The joint's freshness.
    pub fn status(&self) -> JointStatus {
        JointStatus::from_u8(self.status)
    }
}

/// Running counters of the hal, carried in every joint-state sample.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("keel::HalCounters")]
#[repr(C)]
pub struct HalCounters {
    /// CAN frames sent, all buses.
    pub frames_tx: u64,
    /// CAN frames received and accepted as replies, all buses.
    pub frames_rx: u64,
    /// Frames dropped as malformed (wrong length, id or content).
    pub frames_malformed: u64,
    /// Frames dropped as coming from an unknown CAN id.
    pub frames_unknown: u64,
    /// Joint replies missing at a cycle's deadline.
    pub stale_replies: u64,
    /// Times the command watchdog switched the joints to damping.
    pub watchdog_trips: u64,
    /// Hal cycles run.
    pub cycles: u64,
    /// Send attempts the bus refused (buffer full, interface down).
    pub send_errors: u64,
    /// Times a joint stayed silent long enough that the hal damped every joint.
    pub joint_loss_trips: u64,
    /// Lockstep only: waits for a peer (the controller's command, the plant's answer) that
    /// ran into the wall-clock guard `lockstep_timeout_ms`, i.e. a peer that stopped taking
    /// part. Zero in every healthy lockstep run; always zero in real time.
    pub lockstep_stalls: u64,
    /// Command samples with a NaN or infinite value in any joint: each damps every joint and
    /// does not feed the watchdog.
    pub nonfinite_commands: u64,
    /// Joint-cycles a joint was measured beyond its position limits (and damped).
    pub beyond_limits: u64,
    /// Replies judged implausible: a position outside the limits' margin or a jump the motor
    /// cannot make in the time since the last reply (counted; passed on with `[hal]
    /// implausible_positions = "report"`, dropped with `"refuse"`), a torque beyond the motor's
    /// range (dropped).
    pub implausible_replies: u64,
    /// "Enter motor mode" re-sent to a driver that stopped following its commands.
    pub motor_mode_reentries: u64,
    /// Times the hal gave up on drivers (one that kept disobeying, or kept sending replies it
    /// refused): counted when [`hal_flags::DRIVER_FAULT`] rises, which it does once per hal
    /// run, since the fault stays until the hal restarts.
    pub driver_faults: u64,
    /// Command samples for another robot description (their fingerprint differs): dropped.
    pub foreign_commands: u64,
}

/// Bit flags in [`JointStateSample::hal_flags`].
pub mod hal_flags {
    /// The watchdog is commanding damping because no fresh command arrived.
    pub const DAMPING: u32 = 1;
    /// At least one command value was clamped by a safety limit this cycle.
    pub const LIMITED: u32 = 2;
    /// The hal is shutting down.
    pub const SHUTDOWN: u32 = 4;
    /// A joint has been silent for the watchdog's tick count: every joint is damped until all
    /// answer again.
    pub const JOINT_LOST: u32 = 8;
    /// The controller is silent and the hal holds the last measured pose (`[hal]
    /// on_controller_loss = "hold"`), for a bounded time before damping.
    pub const HOLDING: u32 = 16;
    /// The last command sample had a NaN or infinite value: every joint is damped until a
    /// finite one arrives.
    pub const NON_FINITE: u32 = 32;
    /// A joint is measured beyond its position limits and damped (see [`super::joint_flags`]).
    pub const BEYOND_LIMITS: u32 = 64;
    /// A joint's reply was implausible this cycle (see [`super::HalCounters::implausible_replies`]).
    pub const IMPLAUSIBLE: u32 = 128;
    /// A driver stopped following its commands, or kept sending replies the hal refuses
    /// (torques no motor makes; with `implausible_positions = "refuse"`, implausible
    /// positions), `watchdog_ticks` in a row: the hal gave up on it and damps every joint until
    /// the hal restarts (the hal's log names the joint).
    pub const DRIVER_FAULT: u32 = 256;
    /// The last command sample was for another robot description: dropped.
    pub const FOREIGN_COMMAND: u32 = 512;
}

/// Bit flags in [`JointState::flags`].
pub mod joint_flags {
    /// The command was clamped, or its predicted torque capped.
    pub const LIMITED: u8 = 1;
    /// Measured beyond its position limits: damped.
    pub const BEYOND_LIMITS: u8 = 2;
    /// This cycle's reply was implausible (see [`super::HalCounters::implausible_replies`]).
    pub const IMPLAUSIBLE: u8 = 4;
    /// The driver does not follow its commands (re-entering motor mode, or given up).
    pub const DISOBEYING: u8 = 8;
}

/// Joint states for the whole robot, published by the hal once per cycle.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("keel::JointStateSample")]
#[repr(C)]
pub struct JointStateSample {
    /// Sequence and timestamp.
    pub header: Header,
    /// Sequence number of the command sample this cycle sent (0: none, e.g. damping).
    pub command_seq: u64,
    /// Number of valid entries in `joints`.
    pub joint_count: u32,
    /// [`hal_flags`] bits.
    pub hal_flags: u32,
    /// Fingerprint of the hal's robot description (`keel_robot::RobotConfig::fingerprint`): a
    /// controller whose own differs refuses to run.
    pub robot_fingerprint: u32,
    /// Reserved, zero.
    pub reserved: u32,
    /// Hal counters at the end of this cycle.
    pub counters: HalCounters,
    /// Per-joint states.
    pub joints: [JointState; MAX_JOINTS],
}

impl Default for JointStateSample {
    fn default() -> Self {
        Self {
            header: Header::default(),
            command_seq: 0,
            joint_count: 0,
            hal_flags: 0,
            robot_fingerprint: 0,
            reserved: 0,
            counters: HalCounters::default(),
            joints: [JointState::default(); MAX_JOINTS],
        }
    }
}

/// What the controller is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum ControllerMode {
    /// Waiting for the first complete joint state.
    Starting = 0,
    /// Balancing in double support.
    Balancing = 1,
    /// Joint data is stale: holding the last posture and reporting, not acting on old data.
    Holding = 2,
    /// The robot state is outside what the controller can handle (e.g. fallen).
    Fault = 3,
    /// No joint state for `hal_lost_ticks` ticks: the hal is gone. The controller stops
    /// commanding and starts afresh from the measured joints when a hal answers again.
    HalLost = 4,
}

impl ControllerMode {
    /// Decodes the wire value; unknown values read as [`ControllerMode::Fault`].
    pub fn from_u32(v: u32) -> Self {
        match v {
            0 => Self::Starting,
            1 => Self::Balancing,
            2 => Self::Holding,
            4 => Self::HalLost,
            _ => Self::Fault,
        }
    }
}

/// Support phase of the balance controller, as telemetry carries it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[repr(u32)]
pub enum Phase {
    /// Both feet on the ground, balancing.
    #[default]
    Double = 0,
    /// Moving the CoM over one foot before a foot lift.
    Shift = 1,
    /// A capture step is in the air.
    Step = 2,
    /// A scripted foot lift is in the air.
    Lift = 3,
}

impl Phase {
    /// Decodes the wire value; `None` for an unknown one.
    pub fn from_u32(v: u32) -> Option<Self> {
        match v {
            0 => Some(Self::Double),
            1 => Some(Self::Shift),
            2 => Some(Self::Step),
            3 => Some(Self::Lift),
            _ => None,
        }
    }
}

/// Which check made the controller fault (it stopped commanding), as telemetry carries it;
/// [`ControllerTelemetry::fault_joint`] names the joint (or leg) where one is at fault.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[repr(u32)]
pub enum FaultCode {
    /// No fault.
    #[default]
    None = 0,
    /// The joint-state sample has fewer joints than the robot.
    TooFewJoints = 1,
    /// The tick period is not a positive finite number.
    BadPeriod = 2,
    /// A joint position is not finite (`fault_joint`: the joint).
    NonFinitePosition = 3,
    /// A joint velocity is not finite (`fault_joint`: the joint).
    NonFiniteVelocity = 4,
    /// A joint torque is not finite (`fault_joint`: the joint).
    NonFiniteTorque = 5,
    /// A stance leg cannot hold the pelvis upright over its foot (`fault_joint`: the leg,
    /// 0 left, 1 right).
    PostureUnreachable = 6,
    /// The robot does not stand: at the start of balancing (start-up, or a hal that came back)
    /// the CoM leans more than `[controller] start_lean_deg` over its support. The controller
    /// commands nothing and waits until it stands.
    NotStanding = 7,
}

impl FaultCode {
    /// Decodes the wire value; `None` for an unknown one.
    pub fn from_u32(v: u32) -> Option<Self> {
        [
            Self::None,
            Self::TooFewJoints,
            Self::BadPeriod,
            Self::NonFinitePosition,
            Self::NonFiniteVelocity,
            Self::NonFiniteTorque,
            Self::PostureUnreachable,
            Self::NotStanding,
        ]
        .into_iter()
        .find(|c| *c as u32 == v)
    }
}

/// Per-tick controller telemetry.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("keel::ControllerTelemetry")]
#[repr(C)]
pub struct ControllerTelemetry {
    /// Sequence and timestamp.
    pub header: Header,
    /// Tick index since start.
    pub tick: u64,
    /// Wake-up latency of this tick (actual wake-up minus deadline), ns.
    pub wakeup_latency_ns: u64,
    /// Compute time of this tick (wake-up to command published), ns.
    pub compute_ns: u64,
    /// Ticks whose compute ran past the next deadline, since start.
    pub overruns: u64,
    /// Ticks the controller held because the joint state was stale, since start.
    pub stale_ticks: u64,
    /// Joint-state sequence this tick used.
    pub state_seq: u64,
    /// Estimated CoM relative to the support frame (midpoint of the stance ankles), m.
    pub com_m: [f64; 2],
    /// Estimated CoM velocity, m/s.
    pub com_vel_m_s: [f64; 2],
    /// Desired ZMP/CoP, m.
    pub zmp_desired_m: [f64; 2],
    /// ZMP estimated from the measured ankle torques, m.
    pub zmp_estimated_m: [f64; 2],
    /// Capture point ξ = c + ċ/ω, m.
    pub capture_point_m: [f64; 2],
    /// Signed distance of the estimated ZMP to the support polygon boundary, m (positive inside).
    pub zmp_margin_m: f64,
    /// [`ControllerMode`] as u32.
    pub mode: u32,
    /// [`Phase`] as u32.
    pub phase: u32,
    /// Signed distance of the capture point to the support polygon, m (positive inside).
    pub capture_point_margin_m: f64,
    /// The point balance returns the CoM to, m (same frame as `com_m`).
    pub rest_m: [f64; 2],
    /// Disturbance-observer estimate of the external horizontal force, N.
    pub observer_force_n: [f64; 2],
    /// Capture steps completed since start.
    pub steps_taken: u32,
    /// Status of the last MPC solve (0 none yet, else `MpcStatus` + 1; 1 = solved).
    pub mpc_status: u32,
    /// MPC solves since start.
    pub mpc_solves: u64,
    /// MPC solves that did not return a usable plan (status other than solved), since start.
    pub mpc_failures: u64,
    /// Ticks that wanted an MPC plan but had none usable (fell back to LQR), since start.
    pub mpc_fallback_ticks: u64,
    /// Wall time of the last MPC solve, µs.
    pub mpc_solve_time_us: f64,
    /// Interior-point iterations of the last MPC solve.
    pub mpc_iterations: u32,
    /// [`FaultCode`] of the last tick that faulted (0 none: reset when balancing resumes).
    pub fault: u32,
    /// The joint (or leg) the fault names, else 0.
    pub fault_joint: u32,
    /// The leg of the step in the air: 0 none (or a scripted lift), 1 left, 2 right.
    pub swing_leg: u32,
    /// Reserved, zero.
    pub reserved: u32,
    /// That step as planned now: its landing ankle less the stance ankle, controller's
    /// odometry frame, m (zero with no step in the air).
    pub swing_step_m: [f64; 2],
    /// The fastest change of a commanded joint position this tick asked for, before the
    /// controller's bound on it, rad/s.
    pub command_rate_rad_s: f64,
    /// Position commands that bound limited since start.
    pub command_rate_limited: u64,
}

/// Length of a gait name on the wire, bytes (UTF-8, zero-padded).
pub const GAIT_NAME_LEN: usize = 16;

/// Encodes a gait name for the wire: UTF-8, zero-padded; `None` if longer than
/// [`GAIT_NAME_LEN`] bytes or if it contains a NUL.
pub fn gait_name(name: &str) -> Option<[u8; GAIT_NAME_LEN]> {
    let b = name.as_bytes();
    if b.len() > GAIT_NAME_LEN || b.contains(&0) {
        return None;
    }
    let mut out = [0u8; GAIT_NAME_LEN];
    out[..b.len()].copy_from_slice(b);
    Some(out)
}

/// Decodes a wire gait name (empty if it is not UTF-8).
pub fn gait_str(name: &[u8; GAIT_NAME_LEN]) -> &str {
    let n = name.iter().position(|&c| c == 0).unwrap_or(GAIT_NAME_LEN);
    core::str::from_utf8(&name[..n]).unwrap_or("")
}

/// Velocity command for the base: the `/cmd_vel` of this system, published on
/// [`services::CMD_VEL`] by any number of processes (the newest sample wins). Velocities are in
/// the robot's heading frame (x forward, y left).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("keel::VelocityCommand")]
#[repr(C)]
pub struct VelocityCommand {
    /// Sequence (per source, from 1) and the sender's `CLOCK_MONOTONIC` stamp.
    pub header: Header,
    /// Forward velocity, m/s.
    pub vx_m_s: f64,
    /// Lateral velocity, m/s.
    pub vy_m_s: f64,
    /// Yaw rate, rad/s.
    pub yaw_rate_rad_s: f64,
    /// Gait name ([`gait_name`]); all zeros keeps the gait in use.
    pub gait: [u8; GAIT_NAME_LEN],
    /// Who sent it (any number the sender picks, e.g. its process id); echoed in the ack.
    pub source_id: u64,
}

/// The controller's acknowledgement of the newest velocity command it took (the blackboard
/// [`services::CMD_VEL_ACK`]): the tick after this was written acts on that command.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("keel::CommandAck")]
#[repr(C)]
pub struct CommandAck {
    /// Sequence (acks written, from 1) and stamp.
    pub header: Header,
    /// The command's `source_id`.
    pub source_id: u64,
    /// The command's `header.seq`.
    pub command_seq: u64,
}

/// A foot as the robot state reports it.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("keel::FootState")]
#[repr(C)]
pub struct FootState {
    /// Ankle position on the ground, odometry frame, m.
    pub ankle_m: [f64; 2],
    /// Foot heading, odometry frame, rad.
    pub yaw_rad: f64,
    /// 1 if the foot carries weight.
    pub in_contact: u32,
    /// Reserved, zero.
    pub reserved: u32,
}

/// Planned footsteps the robot state carries.
pub const MAX_PLANNED_STEPS: usize = 4;

/// The robot's state at the controller's rate: Keel's `/zmp_state`, the blackboard
/// [`services::ROBOT_STATE`] (event [`services::ROBOT_STATE_EVENT`] after each write). Positions
/// are in the controller's odometry frame: origin at the midpoint of the ankles at start, x the
/// initial heading, z up; m, m/s, rad.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("keel::RobotState")]
#[repr(C)]
pub struct RobotState {
    /// Tick number and stamp.
    pub header: Header,
    /// Controller time, s.
    pub time_s: f64,
    /// Estimated CoM: x, y, and height above the stance soles, m.
    pub com_m: [f64; 3],
    /// Estimated CoM velocity, m/s.
    pub com_vel_m_s: [f64; 2],
    /// ZMP estimated from the measured ankle torques, m.
    pub zmp_m: [f64; 2],
    /// Capture point, m.
    pub capture_point_m: [f64; 2],
    /// Signed distance of the ZMP to the support polygon's boundary, m (positive inside).
    pub zmp_margin_m: f64,
    /// Estimated heading, rad.
    pub heading_rad: f64,
    /// Estimated yaw rate, rad/s.
    pub yaw_rate_rad_s: f64,
    /// The feet, left then right.
    pub feet: [FootState; 2],
    /// The next planned footholds: x, y, yaw (m, m, rad); `footstep_count` of them are valid.
    pub next_footsteps: [[f64; 3]; MAX_PLANNED_STEPS],
    /// The velocity command being followed after limits: vx, vy, yaw rate (m/s, m/s, rad/s).
    pub command: [f64; 3],
    /// The gait in use ([`gait_str`]).
    pub gait: [u8; GAIT_NAME_LEN],
    /// Age of the newest command at this tick, s (infinite before the first).
    pub command_age_s: f64,
    /// Commands (as received) that the limits clamped, since start.
    pub commands_clamped: u64,
    /// Walking and recovery steps completed, since start.
    pub steps_taken: u64,
    /// [`ControllerMode`] as u32.
    pub mode: u32,
    /// [`Phase`] as u32.
    pub phase: u32,
    /// Number of valid `next_footsteps`.
    pub footstep_count: u32,
    /// 1 while walking (stepping on command), 0 standing.
    pub walking: u32,
    /// 1 if the newest command was clamped.
    pub command_clamped: u32,
    /// Reserved, zero.
    pub reserved: u32,
}

/// Ground truth of one foot.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("keel::FootTruth")]
#[repr(C)]
pub struct FootTruth {
    /// Ankle position in the world, m.
    pub ankle_m: [f64; 3],
    /// Heading of the foot (yaw of its x axis) in the world, rad.
    pub yaw_rad: f64,
    /// Centre of pressure under this foot, m (ankle projection when unloaded).
    pub cop_m: [f64; 2],
    /// Normal force on this foot, N.
    pub normal_force_n: f64,
    /// 1 when in contact.
    pub in_contact: u8,
    /// Reserved, zero.
    pub reserved: [u8; 7],
}

/// Per-cycle telemetry of the hal: how long the parts of this cycle took, and its counters.
/// Published on a ring ([`crate::services::HAL_TELEMETRY_RING`]) every cycle.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("keel::HalTelemetry")]
#[repr(C)]
pub struct HalTelemetry {
    /// Sequence and timestamp (`stamp_ns`: when the cycle's state was published).
    pub header: Header,
    /// Cycle number, from 1.
    pub cycle: u64,
    /// Wall time from the stamp of the command this cycle sent to the hal taking it up, ns
    /// (0 when the cycle had no fresh command).
    pub command_handoff_ns: u64,
    /// Encoding and sending the cycle's frames, ns.
    pub send_ns: u64,
    /// From the last frame sent until the replies were in (real time) or the plant answered
    /// (lockstep), ns.
    pub reply_wait_ns: u64,
    /// Taking the replies and publishing the joint state, ns.
    pub finish_ns: u64,
    /// Counters at the end of the cycle.
    pub counters: HalCounters,
    /// `CLOCK_MONOTONIC` start of the cycle, ns.
    pub cycle_start_ns: u64,
    /// `CLOCK_MONOTONIC` time the cycle's last command frame was sent (flushed), ns.
    pub frames_sent_ns: u64,
    /// `CLOCK_MONOTONIC` time the replies were in (or the plant answered, lockstep), ns.
    pub replies_in_ns: u64,
    /// Stamp of the command this cycle sent (`header.stamp_ns` of the command sample: when the
    /// controller published it), ns; 0 without a fresh command.
    pub command_stamp_ns: u64,
    /// The joint-state sequence the command this cycle sent was computed from (its
    /// `state_seq`); 0 without a fresh command. With `header.seq` of the cycle that published
    /// that state, it chains reply → state → command → frames (`keel latency --attach`).
    pub command_state_seq: u64,
    /// Wake-up lateness of the cycle: its start minus the command's stamp, or minus the
    /// period's deadline when no command came, ns (see [`timing::metric::WAKEUP`]).
    pub wake_lateness_ns: u64,
    /// Joint state published to the command computed from it taken up here, ns (0 without a
    /// fresh command).
    pub turnaround_ns: u64,
}

/// One lockstep hand-off between the hal and the plant (simulation only, `--lockstep`).
///
/// The hal writes one after each batch of frames it sends (a cycle's commands, or the start-up
/// and shutdown frames): `batch` numbers the batches, `joint_mask` holds the joints whose frame
/// the bus accepted (bit `i` = joint `i`; a frame the bus refused, e.g. on an interface that is
/// down, is not in it) and `kind` says whether the batch is a control period
/// ([`LockstepBatch::PERIOD`]: the plant simulates one period after answering it) or not
/// ([`LockstepBatch::CONTROL`]). The plant answers with the same `batch` once it has taken
/// those frames and replied; `joint_mask` then holds the joints whose frame it received. The
/// frames are on the bus before the hand-off that announces them, so no wall-clock deadline
/// decides what a period contains.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("keel::LockstepBatch")]
#[repr(C)]
pub struct LockstepBatch {
    /// Sequence and timestamp (`stamp_ns`: when the hand-off was written).
    pub header: Header,
    /// The hal cycle this hand-off belongs to, from 1.
    pub batch: u64,
    /// Joints concerned, bit `i` = joint `i`.
    pub joint_mask: u64,
    /// [`LockstepBatch::PERIOD`] or [`LockstepBatch::CONTROL`].
    pub kind: u32,
    /// Reserved, zero.
    pub reserved: u32,
}

impl LockstepBatch {
    /// A cycle's command frames: the plant simulates one period after answering them.
    pub const PERIOD: u32 = 0;
    /// Start-up or shutdown frames: answered, no period simulated.
    pub const CONTROL: u32 = 1;
}

/// A hold of a lockstep simulation at a simulated instant, set by whoever launched it (`keel sim
/// --at`, to do something to the running system at an exact simulated time): the hal does not
/// start its cycle `hold_at_cycle + 1` (simulated time `hold_at_cycle` periods) until the hold
/// moves on. `hold_at_cycle` 0: no hold.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("keel::LockstepHold")]
#[repr(C)]
pub struct LockstepHold {
    /// Sequence and timestamp.
    pub header: Header,
    /// The cycle count at which the hal waits, 0 for none.
    pub hold_at_cycle: u64,
}

const _: () = assert!(
    MAX_JOINTS <= 64,
    "LockstepBatch::joint_mask holds one bit per joint"
);

/// Plant ground truth, published by the simulator; the controller never reads it.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("keel::PlantTruth")]
#[repr(C)]
pub struct PlantTruth {
    /// Sequence and timestamp.
    pub header: Header,
    /// Simulated time, s.
    pub sim_time_s: f64,
    /// Control periods simulated.
    pub periods: u64,
    /// CoM position in the world, m.
    pub com_m: [f64; 3],
    /// CoM velocity in the world, m/s.
    pub com_vel_m_s: [f64; 3],
    /// Vertical CoM acceleration, m/s².
    pub com_acc_z_m_s2: f64,
    /// Pelvis heading (yaw) in the world, rad, not wrapped (it counts whole turns).
    pub yaw_rad: f64,
    /// Pelvis yaw rate, rad/s.
    pub yaw_rate_rad_s: f64,
    /// Total centre of pressure, m.
    pub cop_m: [f64; 2],
    /// External force applied this period, N.
    pub external_force_n: [f64; 2],
    /// Left (0) and right (1) foot.
    pub feet: [FootTruth; 2],
    /// 1 once the robot has fallen (it stays 1).
    pub fell: u8,
    /// Reserved, zero.
    pub reserved: [u8; 7],
    /// Simulated time of the fall, s (0 while standing).
    pub fell_at_s: f64,
    /// Command frames received, all joints.
    pub command_frames: u64,
    /// Periods in which every joint was commanded to damping (kp = 0, kd > 0, τ = 0).
    pub damping_periods: u64,
    /// Joints whose driver went limp on its own command timeout, this period.
    pub limp_joints: u32,
    /// Reserved, zero.
    pub reserved2: u32,
    /// Lockstep: frames the hal announced that never reached the plant, since start.
    pub lockstep_lost_frames: u64,
    /// Lockstep: wall time from the hal's hand-off to the plant taking it up, this period, ns.
    pub handoff_ns: u64,
    /// Wall time the plant spent on this period (drivers, replies, physics), ns.
    pub work_ns: u64,
}

#[cfg(test)]
mod tests {
    use super::*;
    use core::mem::{align_of, size_of};

    // The layout is the contract between separately built processes: pin it.
    #[test]
    fn sample_sizes_and_alignments_are_pinned() {
        assert_eq!((size_of::<Header>(), align_of::<Header>()), (16, 8));
        assert_eq!(
            (size_of::<JointCommand>(), align_of::<JointCommand>()),
            (40, 8)
        );
        assert_eq!(
            size_of::<JointCommandSample>(),
            16 + 8 + 8 + 40 * MAX_JOINTS
        );
        assert_eq!(align_of::<JointCommandSample>(), 8);
        assert_eq!((size_of::<JointState>(), align_of::<JointState>()), (32, 8));
        assert_eq!(size_of::<HalCounters>(), 128);
        assert_eq!(
            size_of::<JointStateSample>(),
            16 + 8 + 8 + 8 + 128 + 32 * MAX_JOINTS
        );
        assert_eq!(size_of::<LockstepBatch>(), 16 + 8 + 8 + 8);
        assert_eq!(size_of::<HalTelemetry>(), 16 + 5 * 8 + 128 + 7 * 8);
        assert_eq!(
            size_of::<timing::TimingHistogram>(),
            4 * 8 + 4 * timing::TIMING_BINS
        );
        assert_eq!(
            size_of::<timing::TimingSample>(),
            16 + 4 + 4 + 8 + 32 + 4 * 144
        );
        assert!(size_of::<timing::TimingSample>() <= ring::MAX_SAMPLE_BYTES);
        assert!(size_of::<HalTelemetry>() <= ring::MAX_SAMPLE_BYTES);
        assert_eq!(size_of::<LockstepHold>(), 16 + 8);
        assert_eq!(align_of::<JointStateSample>(), 8);
        assert_eq!(
            size_of::<ControllerTelemetry>(),
            16 + 6 * 8 + 5 * 16 + 8 + 8 + 8 + 2 * 16 + 8 + 3 * 8 + 8 + 8 + 8 + 8 + 16 + 16
        );
        assert_eq!(size_of::<VelocityCommand>(), 16 + 24 + 16 + 8);
        assert_eq!(size_of::<CommandAck>(), 16 + 16);
        assert_eq!(size_of::<FootState>(), 16 + 8 + 8);
        assert_eq!(
            size_of::<RobotState>(),
            16 + 8 + 24 + 16 * 3 + 8 * 3 + 2 * 32 + 24 * 4 + 24 + 16 + 8 * 3 + 4 * 6
        );
        assert_eq!(size_of::<FootTruth>(), 24 + 8 + 16 + 8 + 8);
        assert_eq!(
            size_of::<PlantTruth>(),
            16 + 8 + 8 + 24 + 24 + 3 * 8 + 16 + 16 + 2 * 64 + 8 + 8 + 8 + 8 + 8 + 3 * 8
        );
        for a in [
            align_of::<ControllerTelemetry>(),
            align_of::<VelocityCommand>(),
            align_of::<RobotState>(),
            align_of::<PlantTruth>(),
            align_of::<FootTruth>(),
        ] {
            assert_eq!(a, 8);
        }
    }

    #[test]
    fn wire_enums_decode_unknown_values_as_fault() {
        assert_eq!(JointStatus::from_u8(0), JointStatus::Fresh);
        assert_eq!(JointStatus::from_u8(1), JointStatus::Stale);
        assert_eq!(JointStatus::from_u8(9), JointStatus::Fault);
        assert_eq!(ControllerMode::from_u32(1), ControllerMode::Balancing);
        assert_eq!(ControllerMode::from_u32(77), ControllerMode::Fault);
        for p in [Phase::Double, Phase::Shift, Phase::Step, Phase::Lift] {
            assert_eq!(Phase::from_u32(p as u32), Some(p));
        }
        assert_eq!(Phase::from_u32(9), None);
        assert_eq!(FaultCode::from_u32(6), Some(FaultCode::PostureUnreachable));
        assert_eq!(FaultCode::from_u32(60), None);
    }

    #[test]
    fn gait_names_round_trip_and_overlong_ones_are_refused() {
        let w = gait_name("walk").unwrap();
        assert_eq!(gait_str(&w), "walk");
        assert_eq!(gait_str(&[0; GAIT_NAME_LEN]), "");
        assert_eq!(
            gait_str(&gait_name("sixteen_bytes_ok").unwrap()),
            "sixteen_bytes_ok"
        );
        assert_eq!(gait_name("seventeen_bytes_x"), None);
        assert_eq!(gait_name("a\0b"), None);
    }

    #[test]
    fn monotonic_clock_advances() {
        let a = monotonic_ns();
        let b = monotonic_ns();
        assert!(a > 0 && b >= a);
    }
}
