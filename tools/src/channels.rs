//! The channels `keel record` writes to MCAP and `keel foxglove` serves over WebSocket: what a
//! running instance publishes, turned into JSON messages with JSON schemas (which Foxglove and
//! other MCAP viewers read as they are), by a [`Collector`] that drains an [`Attached`]
//! instance in its own thread, never on a tick path.
//!
//! | topic | schema | from |
//! |---|---|---|
//! | `/keel/controller/telemetry` | `keel.ControllerTelemetry` | telemetry ring, every tick |
//! | `/keel/hal/telemetry` | `keel.HalTelemetry` | hal-telemetry ring, every cycle |
//! | `/keel/plant/truth` | `keel.PlantTruth` | truth ring, every period (simulation) |
//! | `/keel/timing` | `keel.TimingSample` | timing ring (histograms, every 100 cycles) |
//! | `/keel/joint_states` | `keel.JointStateSample` | joint-state board, each new value seen |
//! | `/keel/joint_commands` | `keel.JointCommandSample` | joint-command board, each new value seen |
//! | `/keel/can/<bus>` | `keel.CanFrame` | the bus's ring (shm) or a raw socket (SocketCAN), every frame |
//!
//! The boards hold the latest value only: a collector that polls them sees most values and
//! counts the sequence numbers it missed (`skipped`); the rings lose nothing unless the
//! collector falls a whole ring behind (`lost`).

use crate::attach::Attached;
use anyhow::Context;
use ipc_types::timing::metric;
use ipc_types::{ControllerTelemetry, HalTelemetry, JointState, PlantTruth};
use serde::Serialize;
use serde_json::{Value, json};
use std::collections::BTreeMap;

/// Topic names.
pub mod topic {
    /// Controller telemetry.
    pub const TELEMETRY: &str = "/keel/controller/telemetry";
    /// Hal telemetry.
    pub const HAL: &str = "/keel/hal/telemetry";
    /// Plant truth.
    pub const TRUTH: &str = "/keel/plant/truth";
    /// Timing histograms.
    pub const TIMING: &str = "/keel/timing";
    /// Joint states.
    pub const STATES: &str = "/keel/joint_states";
    /// Joint commands.
    pub const COMMANDS: &str = "/keel/joint_commands";
    /// CAN frames of a bus.
    pub fn can(bus: &str) -> String {
        format!("/keel/can/{bus}")
    }
}

// Schema names.
const STATE_SCHEMA: &str = "keel.JointStateSample";
const COMMAND_SCHEMA: &str = "keel.JointCommandSample";
const TELEMETRY_SCHEMA: &str = "keel.ControllerTelemetry";
const HAL_SCHEMA: &str = "keel.HalTelemetry";
const TRUTH_SCHEMA: &str = "keel.PlantTruth";
const TIMING_SCHEMA: &str = "keel.TimingSample";
const FRAME_SCHEMA: &str = "keel.CanFrame";

/// Where the messages go.
pub trait Sink {
    /// Declares a channel; returns its id for [`Sink::write`].
    fn add_channel(
        &mut self,
        topic: &str,
        schema_name: &str,
        schema: &Value,
    ) -> anyhow::Result<u16>;
    /// Writes one JSON message at `log_time_ns` (Unix epoch).
    fn write(&mut self, channel: u16, log_time_ns: u64, msg: &[u8]) -> anyhow::Result<()>;
}

/// A JSON schema for `value` (inferred from its shape: every sample has the same shape).
pub fn schema_of(value: &Value) -> Value {
    match value {
        Value::Null => json!({}),
        Value::Bool(_) => json!({"type": "boolean"}),
        Value::Number(n) if n.is_f64() => json!({"type": "number"}),
        Value::Number(_) => json!({"type": "integer"}),
        Value::String(_) => json!({"type": "string"}),
        Value::Array(a) => match a.first() {
            Some(first) => json!({"type": "array", "items": schema_of(first)}),
            None => json!({"type": "array"}),
        },
        Value::Object(o) => {
            let props: serde_json::Map<String, Value> =
                o.iter().map(|(k, v)| (k.clone(), schema_of(v))).collect();
            json!({"type": "object", "properties": props})
        }
    }
}

/// JSON of a controller telemetry sample.
pub fn telemetry_json(t: &ControllerTelemetry) -> Value {
    json!({
        "seq": t.header.seq, "stamp_ns": t.header.stamp_ns, "tick": t.tick,
        "wakeup_latency_us": t.wakeup_latency_ns as f64 / 1e3,
        "compute_us": t.compute_ns as f64 / 1e3,
        "overruns": t.overruns, "stale_ticks": t.stale_ticks, "state_seq": t.state_seq,
        "com": xy(t.com_m), "com_vel": xy(t.com_vel_m_s),
        "zmp_desired": xy(t.zmp_desired_m), "zmp_estimated": xy(t.zmp_estimated_m),
        "capture_point": xy(t.capture_point_m),
        "zmp_margin_m": t.zmp_margin_m,
        "capture_point_margin_m": t.capture_point_margin_m,
        "mode": mode_name(t.mode), "mode_id": t.mode, "phase": phase_name(t.phase),
        "phase_id": t.phase, "rest": xy(t.rest_m), "observer_force_n": xy(t.observer_force_n),
        "steps_taken": t.steps_taken, "mpc_status": t.mpc_status, "mpc_solves": t.mpc_solves,
        "mpc_failures": t.mpc_failures, "mpc_fallback_ticks": t.mpc_fallback_ticks,
        "mpc_solve_time_us": t.mpc_solve_time_us, "mpc_iterations": t.mpc_iterations,
        "fault": fault_name(t.fault), "fault_id": t.fault, "fault_joint": t.fault_joint,
        "swing_leg": t.swing_leg, "swing_step": xy(t.swing_step_m),
        "command_rate_rad_s": t.command_rate_rad_s,
        "command_rate_limited": t.command_rate_limited,
    })
}

/// `{x, y}` of a pair, as floats.
fn xy(v: [f64; 2]) -> Value {
    json!({"x": v[0], "y": v[1]})
}

/// `{x, y, z}` of a triple, as floats (NaN/inf become null).
fn xyz(v: [f64; 3]) -> Value {
    json!({"x": f(v[0]), "y": f(v[1]), "z": f(v[2])})
}

fn f(v: f64) -> Value {
    // serde_json keeps integral floats as floats; NaN/inf become null.
    json!(v)
}

/// The name of a controller mode.
pub fn mode_name(m: u32) -> &'static str {
    match ipc_types::ControllerMode::from_u32(m) {
        ipc_types::ControllerMode::Starting => "starting",
        ipc_types::ControllerMode::Balancing => "balancing",
        ipc_types::ControllerMode::Holding => "holding",
        ipc_types::ControllerMode::Fault => "fault",
        ipc_types::ControllerMode::HalLost => "hal_lost",
    }
}

/// The names of the hal flags set in `flags` ([`ipc_types::hal_flags`]).
pub fn hal_flag_names(flags: u32) -> Vec<&'static str> {
    use ipc_types::hal_flags as f;
    [
        (f::DAMPING, "damping"),
        (f::LIMITED, "limited"),
        (f::SHUTDOWN, "shutdown"),
        (f::JOINT_LOST, "joint_lost"),
        (f::HOLDING, "holding"),
    ]
    .into_iter()
    .filter(|(bit, _)| flags & bit != 0)
    .map(|(_, name)| name)
    .collect()
}

/// The name of a support phase.
pub fn phase_name(p: u32) -> &'static str {
    match ipc_types::Phase::from_u32(p) {
        Some(ipc_types::Phase::Double) => "double_support",
        Some(ipc_types::Phase::Shift) => "weight_shift",
        Some(ipc_types::Phase::Step) => "capture_step",
        Some(ipc_types::Phase::Lift) => "foot_lift",
        None => "unknown",
    }
}

/// The name of a fault code (which check made the controller fault).
pub fn fault_name(c: u32) -> &'static str {
    match ipc_types::FaultCode::from_u32(c) {
        Some(ipc_types::FaultCode::None) => "none",
        Some(ipc_types::FaultCode::TooFewJoints) => "too_few_joints",
        Some(ipc_types::FaultCode::BadPeriod) => "bad_period",
        Some(ipc_types::FaultCode::NonFinitePosition) => "non_finite_position",
        Some(ipc_types::FaultCode::NonFiniteVelocity) => "non_finite_velocity",
        Some(ipc_types::FaultCode::NonFiniteTorque) => "non_finite_torque",
        Some(ipc_types::FaultCode::PostureUnreachable) => "posture_unreachable",
        Some(ipc_types::FaultCode::NotStanding) => "not_standing",
        None => "unknown",
    }
}

fn counters_json(c: &ipc_types::HalCounters) -> Value {
    json!({
        "frames_tx": c.frames_tx, "frames_rx": c.frames_rx,
        "frames_malformed": c.frames_malformed, "frames_unknown": c.frames_unknown,
        "stale_replies": c.stale_replies, "watchdog_trips": c.watchdog_trips, "cycles": c.cycles,
        "send_errors": c.send_errors, "joint_loss_trips": c.joint_loss_trips,
        "lockstep_stalls": c.lockstep_stalls,
    })
}

/// JSON of a hal telemetry sample.
pub fn hal_json(h: &HalTelemetry) -> Value {
    json!({
        "seq": h.header.seq, "stamp_ns": h.header.stamp_ns, "cycle": h.cycle,
        "command_handoff_us": h.command_handoff_ns as f64 / 1e3,
        "send_us": h.send_ns as f64 / 1e3, "reply_wait_us": h.reply_wait_ns as f64 / 1e3,
        "finish_us": h.finish_ns as f64 / 1e3,
        "wake_lateness_us": h.wake_lateness_ns as f64 / 1e3,
        "turnaround_us": h.turnaround_ns as f64 / 1e3,
        "cycle_start_ns": h.cycle_start_ns, "frames_sent_ns": h.frames_sent_ns,
        "replies_in_ns": h.replies_in_ns, "command_stamp_ns": h.command_stamp_ns,
        "command_state_seq": h.command_state_seq,
        "counters": counters_json(&h.counters),
    })
}

/// JSON of a plant truth sample.
pub fn truth_json(t: &PlantTruth) -> Value {
    let foot = |ft: &ipc_types::FootTruth| {
        json!({
            "ankle": xyz(ft.ankle_m), "yaw_rad": f(ft.yaw_rad),
            "cop": xy(ft.cop_m), "normal_force_n": f(ft.normal_force_n),
            "in_contact": ft.in_contact != 0,
        })
    };
    json!({
        "seq": t.header.seq, "stamp_ns": t.header.stamp_ns, "sim_time_s": f(t.sim_time_s),
        "periods": t.periods,
        "com": xyz(t.com_m), "com_vel": xyz(t.com_vel_m_s),
        "com_acc_z_m_s2": f(t.com_acc_z_m_s2), "yaw_rad": f(t.yaw_rad),
        "yaw_rate_rad_s": f(t.yaw_rate_rad_s), "cop": xy(t.cop_m),
        "external_force_n": xy(t.external_force_n),
        "left_foot": foot(&t.feet[0]), "right_foot": foot(&t.feet[1]),
        "fell": t.fell != 0, "fell_at_s": f(t.fell_at_s), "command_frames": t.command_frames,
        "damping_periods": t.damping_periods, "limp_joints": t.limp_joints,
        "lockstep_lost_frames": t.lockstep_lost_frames,
        "handoff_us": t.handoff_ns as f64 / 1e3, "work_us": t.work_ns as f64 / 1e3,
    })
}

/// JSON of a timing histogram sample.
pub fn timing_json(t: &ipc_types::timing::TimingSample) -> Value {
    let h = &t.histogram;
    json!({
        "seq": t.header.seq, "stamp_ns": t.header.stamp_ns,
        "source": if t.source == ipc_types::timing::source::HAL { "hal" } else { "controller" },
        "metric": metric::name(t.metric), "cycles": t.cycles, "count": h.count,
        "mean_us": f(h.mean_us().unwrap_or(0.0)),
        "p50_us": f(h.quantile_us(0.5).unwrap_or(0.0)),
        "p99_us": f(h.quantile_us(0.99).unwrap_or(0.0)),
        "p999_us": f(h.quantile_us(0.999).unwrap_or(0.0)),
        "min_us": f(if h.count == 0 { 0.0 } else { h.min_ns as f64 / 1e3 }),
        "max_us": f(h.max_ns as f64 / 1e3),
        "bin_lower_us": (0..ipc_types::timing::TIMING_BINS)
            .map(ipc_types::timing::bin_lower_us).collect::<Vec<_>>(),
        "bins": h.bins.to_vec(),
    })
}

fn joints_json(names: &[String], states: &[JointState]) -> Value {
    Value::Array(
        states
            .iter()
            .enumerate()
            .map(|(i, s)| {
                json!({
                    "name": names.get(i).cloned().unwrap_or_else(|| format!("joint{i}")),
                    "position_rad": f(s.position_rad), "velocity_rad_s": f(s.velocity_rad_s),
                    "torque_nm": f(s.torque_nm),
                    "status": status_name(s.status()),
                })
            })
            .collect(),
    )
}

/// The name of a joint status.
pub fn status_name(s: ipc_types::JointStatus) -> &'static str {
    match s {
        ipc_types::JointStatus::Fresh => "fresh",
        ipc_types::JointStatus::Stale => "stale",
        ipc_types::JointStatus::Fault => "fault",
    }
}

/// JSON of a CAN frame.
pub fn frame_json(stamp_ns: u64, id: u32, len: u8, data: &[u8; 8], extended: bool) -> Value {
    json!({
        "stamp_ns": stamp_ns, "id": id, "extended": extended, "len": len,
        "data": data[..usize::from(len.min(8))].to_vec(),
    })
}

/// Messages written and lost, per topic.
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct TopicCount {
    /// Messages written.
    pub messages: u64,
    /// Ring samples the collector lost (it fell a whole ring behind).
    pub lost: u64,
    /// Board values the collector never saw (latest-value boards: sequence numbers skipped).
    pub skipped: u64,
}

/// Raw samples taken from an instance in one pass: plain copies, serialised later.
#[derive(Default)]
pub struct Batch {
    tel: Vec<ControllerTelemetry>,
    hal: Vec<HalTelemetry>,
    truth: Vec<PlantTruth>,
    timing: Vec<ipc_types::timing::TimingSample>,
    /// (bus index, frame) from the emulated buses.
    can: Vec<(usize, keel_hal::bus::shm::ShmFrame)>,
    /// (bus index, receive time, frame) from raw SocketCAN sockets.
    raw: Vec<(usize, u64, crate::rawcan::RawFrame)>,
    states: Vec<ipc_types::JointStateSample>,
    commands: Vec<ipc_types::JointCommandSample>,
    /// Losses and skips so far, per topic.
    losses: Vec<(String, u64, u64)>,
}

impl Batch {
    /// Samples in it.
    pub fn len(&self) -> usize {
        self.tel.len()
            + self.hal.len()
            + self.truth.len()
            + self.timing.len()
            + self.can.len()
            + self.raw.len()
            + self.states.len()
            + self.commands.len()
    }
}

/// Takes what an attached instance publishes, as fast as it can and without serialising
/// anything: ring samples as they are, and each new value of the two boards.
pub struct Sampler {
    att: Attached,
    raw: Vec<crate::rawcan::RawCan>,
    last_state: u64,
    last_command: u64,
    skipped_states: u64,
    skipped_commands: u64,
}

impl Sampler {
    /// A sampler of `att`, and of the SocketCAN interfaces `socketcan` (`(bus, interface)`,
    /// read with raw sockets; their buses follow `att`'s emulated ones in `Sampler::buses`).
    pub fn new(
        att: Attached,
        socketcan: &[(String, String)],
    ) -> anyhow::Result<(Self, Vec<String>)> {
        let mut raw = Vec::new();
        let mut buses: Vec<String> = att.can.iter().map(|(b, _)| b.clone()).collect();
        for (bus, iface) in socketcan {
            raw.push(
                crate::rawcan::RawCan::open(iface)
                    .with_context(|| format!("a raw CAN socket on {iface}"))?,
            );
            buses.push(bus.clone());
        }
        let (last_state, last_command) = match &att.boards {
            Ok(b) => (b.states.read().header.seq, b.commands.read().header.seq),
            Err(_) => (0, 0),
        };
        Ok((
            Self {
                att,
                raw,
                last_state,
                last_command,
                skipped_states: 0,
                skipped_commands: 0,
            },
            buses,
        ))
    }

    /// Adds everything new to `b`; returns how many samples.
    pub fn sample(&mut self, b: &mut Batch) -> usize {
        let before = b.len();
        // A monitor of the service's group records without the boards (see `Attached`).
        if let Ok(boards) = &self.att.boards {
            let s = boards.states.read();
            if s.header.seq != self.last_state && s.header.seq != 0 {
                if self.last_state != 0 {
                    self.skipped_states += s.header.seq.saturating_sub(self.last_state + 1);
                }
                self.last_state = s.header.seq;
                b.states.push(s);
            }
            let c = boards.commands.read();
            if c.header.seq != self.last_command && c.header.seq != 0 {
                if self.last_command != 0 {
                    self.skipped_commands += c.header.seq.saturating_sub(self.last_command + 1);
                }
                self.last_command = c.header.seq;
                b.commands.push(c);
            }
        }
        self.att.telemetry.drain(|t| b.tel.push(t));
        self.att.hal.drain(|h| b.hal.push(h));
        if let Some(tr) = self.att.truth.as_mut() {
            tr.drain(|t| b.truth.push(t));
        }
        self.att.timing.drain(|t| b.timing.push(t));
        for (i, (_, s)) in self.att.can.iter_mut().enumerate() {
            s.drain(|f| b.can.push((i, f)));
        }
        let shm = self.att.can.len();
        for (k, s) in self.raw.iter().enumerate() {
            while let Ok(Some(f)) = s.try_recv() {
                b.raw.push((shm + k, ipc_types::monotonic_ns(), f));
            }
        }
        let mut losses = vec![
            (topic::TELEMETRY.to_string(), self.att.telemetry.lost, 0),
            (topic::HAL.to_string(), self.att.hal.lost, 0),
            (topic::TIMING.to_string(), self.att.timing.lost, 0),
            (topic::STATES.to_string(), 0, self.skipped_states),
            (topic::COMMANDS.to_string(), 0, self.skipped_commands),
        ];
        if let Some(tr) = &self.att.truth {
            losses.push((topic::TRUTH.to_string(), tr.lost, 0));
        }
        for (bus, s) in &self.att.can {
            losses.push((topic::can(bus), s.lost, 0));
        }
        b.losses = losses;
        b.len() - before
    }
}

/// Turns batches into JSON messages on a [`Sink`].
pub struct Writer<S: Sink> {
    sink: S,
    channels: BTreeMap<String, u16>,
    /// Per topic.
    pub counts: BTreeMap<String, TopicCount>,
    offset_ns: i128,
    joint_names: Vec<String>,
    buses: Vec<String>,
}

/// `CLOCK_REALTIME − CLOCK_MONOTONIC`, ns: samples carry monotonic stamps, viewers want Unix
/// time.
pub fn realtime_offset_ns() -> i128 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec we own.
    unsafe { libc::clock_gettime(libc::CLOCK_REALTIME, &mut ts) };
    let real = ts.tv_sec as i128 * 1_000_000_000 + ts.tv_nsec as i128;
    real - ipc_types::monotonic_ns() as i128
}

impl<S: Sink> Writer<S> {
    /// A writer into `sink`; `joint_names` label the joints, `buses` name the buses of the
    /// batches' frames (from [`Sampler::new`]).
    pub fn new(sink: S, joint_names: Vec<String>, buses: Vec<String>) -> Self {
        Self {
            sink,
            channels: BTreeMap::new(),
            counts: BTreeMap::new(),
            offset_ns: realtime_offset_ns(),
            joint_names,
            buses,
        }
    }

    /// The sink, taken back.
    pub fn into_sink(self) -> S {
        self.sink
    }

    fn emit(
        &mut self,
        topic: &str,
        schema_name: &str,
        stamp_ns: u64,
        msg: &Value,
    ) -> anyhow::Result<()> {
        let id = match self.channels.get(topic) {
            Some(id) => *id,
            None => {
                let id = self.sink.add_channel(topic, schema_name, &schema_of(msg))?;
                self.channels.insert(topic.to_string(), id);
                id
            }
        };
        let t = (stamp_ns as i128 + self.offset_ns).max(0) as u64;
        self.sink.write(id, t, &serde_json::to_vec(msg)?)?;
        self.counts.entry(topic.to_string()).or_default().messages += 1;
        Ok(())
    }

    /// Creates every channel an instance with these buses (and, with `truth`, a plant) can
    /// publish on, before any message, with the schema of a representative sample (the same
    /// shape as every sample). A live server needs them all before it lets a client in: the
    /// `foxglove` crate (0.30) advertises a channel created while a client is connected before
    /// it can take that client's subscription, and refuses one that comes at once ("Unknown
    /// channel ID"); channels that exist when a client connects are advertised in full first.
    pub fn declare_channels(&mut self, truth: bool) -> anyhow::Result<()> {
        let joints = self.joint_names.len().clamp(1, ipc_types::MAX_JOINTS) as u32;
        let state = ipc_types::JointStateSample {
            joint_count: joints,
            ..Default::default()
        };
        let command = ipc_types::JointCommandSample {
            joint_count: joints,
            ..Default::default()
        };
        let mut decls = vec![
            (
                topic::STATES.to_string(),
                STATE_SCHEMA,
                self.state_json(&state),
            ),
            (
                topic::COMMANDS.to_string(),
                COMMAND_SCHEMA,
                self.command_json(&command),
            ),
            (
                topic::TELEMETRY.to_string(),
                TELEMETRY_SCHEMA,
                telemetry_json(&ControllerTelemetry::default()),
            ),
            (
                topic::HAL.to_string(),
                HAL_SCHEMA,
                hal_json(&HalTelemetry::default()),
            ),
            (
                topic::TIMING.to_string(),
                TIMING_SCHEMA,
                timing_json(&ipc_types::timing::TimingSample::default()),
            ),
        ];
        if truth {
            decls.push((
                topic::TRUTH.to_string(),
                TRUTH_SCHEMA,
                truth_json(&PlantTruth::default()),
            ));
        }
        for bus in &self.buses {
            decls.push((
                topic::can(bus),
                FRAME_SCHEMA,
                frame_json(0, 0, 8, &[0; 8], false),
            ));
        }
        for (topic, schema_name, sample) in decls {
            if !self.channels.contains_key(&topic) {
                let id = self
                    .sink
                    .add_channel(&topic, schema_name, &schema_of(&sample))?;
                self.channels.insert(topic, id);
            }
        }
        Ok(())
    }

    /// JSON of a joint-state sample.
    fn state_json(&self, s: &ipc_types::JointStateSample) -> Value {
        let k = (s.joint_count as usize).min(ipc_types::MAX_JOINTS);
        json!({
            "seq": s.header.seq, "stamp_ns": s.header.stamp_ns,
            "command_seq": s.command_seq, "hal_flags": s.hal_flags,
            "joints": joints_json(&self.joint_names, &s.joints[..k]),
        })
    }

    /// JSON of a joint-command sample.
    fn command_json(&self, c: &ipc_types::JointCommandSample) -> Value {
        let k = (c.joint_count as usize).min(ipc_types::MAX_JOINTS);
        let joints: Vec<Value> = c.joints[..k]
            .iter()
            .enumerate()
            .map(|(i, j)| {
                json!({
                    "name": self.joint_name(i),
                    "position_rad": f(j.position_rad), "velocity_rad_s": f(j.velocity_rad_s),
                    "kp_nm_per_rad": f(j.kp_nm_per_rad), "kd_nm_s_per_rad": f(j.kd_nm_s_per_rad),
                    "torque_ff_nm": f(j.torque_ff_nm),
                })
            })
            .collect();
        json!({
            "seq": c.header.seq, "stamp_ns": c.header.stamp_ns,
            "state_seq": c.state_seq, "joint_count": c.joint_count, "joints": joints,
        })
    }

    fn joint_name(&self, i: usize) -> String {
        self.joint_names
            .get(i)
            .cloned()
            .unwrap_or_else(|| format!("joint{i}"))
    }

    /// Writes a batch in time order across topics; returns the number of messages written.
    ///
    /// Time order matters to a live viewer: the Foxglove server drops a slow client's oldest
    /// queued messages, so a batch written topic by topic would lose whole topics (those written
    /// first) whenever the client lags; interleaved, the losses fall on every topic alike.
    pub fn write(&mut self, b: Batch) -> anyhow::Result<u64> {
        let n = b.len() as u64;
        // (stamp, kind, index into that kind's list); a stable sort keeps each topic's order.
        #[derive(Clone, Copy)]
        enum Kind {
            State,
            Command,
            Tel,
            Hal,
            Truth,
            Timing,
            Can,
            Raw,
        }
        let mut order: Vec<(u64, Kind, usize)> = Vec::with_capacity(b.len());
        order.extend(
            b.states
                .iter()
                .enumerate()
                .map(|(i, s)| (s.header.stamp_ns, Kind::State, i)),
        );
        order.extend(
            b.commands
                .iter()
                .enumerate()
                .map(|(i, c)| (c.header.stamp_ns, Kind::Command, i)),
        );
        order.extend(
            b.tel
                .iter()
                .enumerate()
                .map(|(i, t)| (t.header.stamp_ns, Kind::Tel, i)),
        );
        order.extend(
            b.hal
                .iter()
                .enumerate()
                .map(|(i, h)| (h.header.stamp_ns, Kind::Hal, i)),
        );
        order.extend(
            b.truth
                .iter()
                .enumerate()
                .map(|(i, t)| (t.header.stamp_ns, Kind::Truth, i)),
        );
        order.extend(
            b.timing
                .iter()
                .enumerate()
                .map(|(i, t)| (t.header.stamp_ns, Kind::Timing, i)),
        );
        order.extend(
            b.can
                .iter()
                .enumerate()
                .map(|(i, (_, f))| (f.stamp_ns, Kind::Can, i)),
        );
        order.extend(
            b.raw
                .iter()
                .enumerate()
                .map(|(i, (_, at, _))| (*at, Kind::Raw, i)),
        );
        order.sort_by_key(|&(stamp, _, _)| stamp);
        for (_, kind, i) in order {
            match kind {
                Kind::State => {
                    let s = &b.states[i];
                    let msg = self.state_json(s);
                    self.emit(topic::STATES, STATE_SCHEMA, s.header.stamp_ns, &msg)?;
                }
                Kind::Command => {
                    let c = &b.commands[i];
                    let msg = self.command_json(c);
                    self.emit(topic::COMMANDS, COMMAND_SCHEMA, c.header.stamp_ns, &msg)?;
                }
                Kind::Tel => {
                    let t = &b.tel[i];
                    self.emit(
                        topic::TELEMETRY,
                        TELEMETRY_SCHEMA,
                        t.header.stamp_ns,
                        &telemetry_json(t),
                    )?;
                }
                Kind::Hal => {
                    let h = &b.hal[i];
                    self.emit(topic::HAL, HAL_SCHEMA, h.header.stamp_ns, &hal_json(h))?;
                }
                Kind::Truth => {
                    let t = &b.truth[i];
                    self.emit(
                        topic::TRUTH,
                        TRUTH_SCHEMA,
                        t.header.stamp_ns,
                        &truth_json(t),
                    )?;
                }
                Kind::Timing => {
                    let t = &b.timing[i];
                    self.emit(
                        topic::TIMING,
                        TIMING_SCHEMA,
                        t.header.stamp_ns,
                        &timing_json(t),
                    )?;
                }
                Kind::Can => {
                    let (bus, fr) = &b.can[i];
                    let topic = topic::can(&self.buses[*bus]);
                    let msg = frame_json(fr.stamp_ns, fr.id, fr.len, &fr.data, fr.flags & 1 != 0);
                    self.emit(&topic, FRAME_SCHEMA, fr.stamp_ns, &msg)?;
                }
                Kind::Raw => {
                    let (bus, at, fr) = &b.raw[i];
                    let ext = fr.id & libc::CAN_EFF_FLAG != 0;
                    let mask = if ext {
                        libc::CAN_EFF_MASK
                    } else {
                        libc::CAN_SFF_MASK
                    };
                    let topic = topic::can(&self.buses[*bus]);
                    let msg = frame_json(*at, fr.id & mask, fr.len, &fr.data, ext);
                    self.emit(&topic, FRAME_SCHEMA, *at, &msg)?;
                }
            }
        }
        for (t, lost, skipped) in b.losses {
            if lost > 0 || skipped > 0 {
                let c = self.counts.entry(t).or_default();
                c.lost = lost;
                c.skipped = skipped;
            }
        }
        Ok(n)
    }
}

/// A [`Sampler`] and a [`Writer`] in one thread (the live server: a slow write only delays
/// what is served).
pub struct Collector<S: Sink> {
    sampler: Sampler,
    /// The writer.
    pub writer: Writer<S>,
}

impl<S: Sink> Collector<S> {
    /// A collector of `att` into `sink`.
    pub fn new(
        att: Attached,
        sink: S,
        joint_names: Vec<String>,
        socketcan: &[(String, String)],
    ) -> anyhow::Result<Self> {
        let (sampler, buses) = Sampler::new(att, socketcan)?;
        Ok(Self {
            sampler,
            writer: Writer::new(sink, joint_names, buses),
        })
    }

    /// Creates every channel the attached instance can publish on ([`Writer::declare_channels`]).
    pub fn declare_channels(&mut self) -> anyhow::Result<()> {
        let truth = self.sampler.att.truth.is_some();
        self.writer.declare_channels(truth)
    }

    /// Takes everything new and writes it; returns the number of messages written.
    pub fn poll(&mut self) -> anyhow::Result<u64> {
        let mut b = Batch::default();
        self.sampler.sample(&mut b);
        self.writer.write(b)
    }
}

/// An MCAP file as a [`Sink`] (uncompressed, chunked, with a summary: seekable readers and
/// Foxglove open it as it is).
pub struct McapSink {
    writer: mcap::Writer<std::io::BufWriter<std::fs::File>>,
    schemas: BTreeMap<String, u16>,
}

impl McapSink {
    /// Creates `path`.
    pub fn create(path: &std::path::Path) -> anyhow::Result<Self> {
        let file =
            std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
        let writer = mcap::WriteOptions::new()
            .compression(None)
            .profile("")
            .library(concat!("keel ", env!("CARGO_PKG_VERSION")))
            .create(std::io::BufWriter::new(file))?;
        Ok(Self {
            writer,
            schemas: BTreeMap::new(),
        })
    }

    /// Adds a metadata record.
    pub fn metadata(
        &mut self,
        name: &str,
        entries: BTreeMap<String, String>,
    ) -> anyhow::Result<()> {
        self.writer.write_metadata(&mcap::records::Metadata {
            name: name.to_string(),
            metadata: entries,
        })?;
        Ok(())
    }

    /// Adds an attachment (e.g. the robot config).
    pub fn attach(&mut self, name: &str, media_type: &str, data: &[u8]) -> anyhow::Result<()> {
        let now = (ipc_types::monotonic_ns() as i128 + realtime_offset_ns()) as u64;
        self.writer.attach(&mcap::Attachment {
            log_time: now,
            create_time: now,
            name: name.to_string(),
            media_type: media_type.to_string(),
            data: std::borrow::Cow::Borrowed(data),
        })?;
        Ok(())
    }

    /// Writes the summary and closes the file.
    pub fn finish(mut self) -> anyhow::Result<()> {
        self.writer.finish()?;
        Ok(())
    }
}

impl Sink for McapSink {
    fn add_channel(
        &mut self,
        topic: &str,
        schema_name: &str,
        schema: &Value,
    ) -> anyhow::Result<u16> {
        let schema_id = match self.schemas.get(schema_name) {
            Some(id) => *id,
            None => {
                let mut s = schema.clone();
                if let Value::Object(o) = &mut s {
                    o.insert("title".into(), Value::String(schema_name.into()));
                }
                let id =
                    self.writer
                        .add_schema(schema_name, "jsonschema", &serde_json::to_vec(&s)?)?;
                self.schemas.insert(schema_name.to_string(), id);
                id
            }
        };
        Ok(self
            .writer
            .add_channel(schema_id, topic, "json", &BTreeMap::new())?)
    }

    fn write(&mut self, channel: u16, log_time_ns: u64, msg: &[u8]) -> anyhow::Result<()> {
        self.writer.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: channel,
                sequence: 0,
                log_time: log_time_ns,
                publish_time: log_time_ns,
            },
            msg,
        )?;
        Ok(())
    }
}

/// The names of a robot's joints, in file order.
pub fn joint_names(robot: &keel_robot::RobotConfig) -> Vec<String> {
    robot.joints.iter().map(|j| j.name.clone()).collect()
}

/// The SocketCAN buses of `robot` that exist here, as `(bus name, interface)`.
pub fn socketcan_buses(robot: &keel_robot::RobotConfig) -> Vec<(String, String)> {
    robot
        .buses
        .iter()
        .filter(|b| {
            !b.interface.starts_with("shm:") && crate::rawcan::interface_exists(&b.interface)
        })
        .map(|b| (b.interface.clone(), b.interface.clone()))
        .collect()
}

/// The emulated buses of `robot` (ring names).
pub fn shm_bus_names(robot: &keel_robot::RobotConfig) -> Vec<String> {
    robot
        .buses
        .iter()
        .filter_map(|b| b.interface.strip_prefix("shm:").map(str::to_string))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn truth_json_carries_the_plants_height_heading_and_foot_headings() {
        let foot = |yaw_rad| ipc_types::FootTruth {
            yaw_rad,
            ..Default::default()
        };
        let t = PlantTruth {
            com_m: [0.1, -0.2, 0.83],
            com_vel_m_s: [0.3, -0.4, 0.05],
            com_acc_z_m_s2: -0.7,
            yaw_rad: 7.0,
            yaw_rate_rad_s: -0.25,
            feet: [foot(0.125), foot(-0.5)],
            ..Default::default()
        };
        let j = truth_json(&t);
        assert_eq!(j["com"]["z"], 0.83);
        assert_eq!(j["com_vel"]["z"], 0.05, "{j}");
        assert_eq!(j["com_acc_z_m_s2"], -0.7);
        assert_eq!(j["yaw_rad"], 7.0, "not wrapped");
        assert_eq!(j["yaw_rate_rad_s"], -0.25);
        assert_eq!(j["left_foot"]["yaw_rad"], 0.125);
        assert_eq!(j["right_foot"]["yaw_rad"], -0.5);
        // The schema a viewer gets names them.
        let schema = schema_of(&j);
        for k in ["com_acc_z_m_s2", "yaw_rad", "yaw_rate_rad_s"] {
            assert_eq!(schema["properties"][k]["type"], "number", "{k}: {schema}");
        }
        assert_eq!(
            schema["properties"]["com_vel"]["properties"]["z"]["type"],
            "number"
        );
        assert_eq!(
            schema["properties"]["left_foot"]["properties"]["yaw_rad"]["type"],
            "number"
        );
    }

    /// A sink that keeps the topic of every message, in the order written.
    #[derive(Default)]
    struct Topics {
        names: Vec<String>,
        written: Vec<String>,
    }

    impl Sink for Topics {
        fn add_channel(&mut self, topic: &str, _: &str, _: &Value) -> anyhow::Result<u16> {
            self.names.push(topic.to_string());
            Ok((self.names.len() - 1) as u16)
        }
        fn write(&mut self, channel: u16, _: u64, _: &[u8]) -> anyhow::Result<()> {
            self.written.push(self.names[usize::from(channel)].clone());
            Ok(())
        }
    }

    #[test]
    fn a_batch_is_written_in_time_order_across_topics() {
        let stamped = |stamp_ns| ipc_types::Header {
            stamp_ns,
            ..Default::default()
        };
        let mut b = Batch::default();
        for ns in [10, 40] {
            b.tel.push(ControllerTelemetry {
                header: stamped(ns),
                ..Default::default()
            });
        }
        for ns in [20, 30] {
            b.hal.push(HalTelemetry {
                header: stamped(ns),
                ..Default::default()
            });
        }
        b.truth.push(PlantTruth {
            header: stamped(5),
            ..Default::default()
        });
        let mut w = Writer::new(Topics::default(), Vec::new(), Vec::new());
        assert_eq!(w.write(b).unwrap(), 5);
        assert_eq!(
            w.into_sink().written,
            [
                topic::TRUTH,
                topic::TELEMETRY,
                topic::HAL,
                topic::HAL,
                topic::TELEMETRY
            ]
        );
    }

    /// A sink that keeps each channel's topic and schema.
    #[derive(Default)]
    struct Schemas(Vec<(String, String, Value)>);

    impl Sink for Schemas {
        fn add_channel(&mut self, topic: &str, name: &str, schema: &Value) -> anyhow::Result<u16> {
            self.0
                .push((topic.to_string(), name.to_string(), schema.clone()));
            Ok((self.0.len() - 1) as u16)
        }
        fn write(&mut self, _: u16, _: u64, _: &[u8]) -> anyhow::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn declared_channels_have_the_schemas_of_real_messages() {
        let names: Vec<String> = (0..12).map(|i| format!("j{i}")).collect();
        let buses = vec!["can0".to_string(), "can1".to_string()];
        let mut w = Writer::new(Schemas::default(), names, buses);
        w.declare_channels(true).unwrap();
        // Declaring again adds nothing.
        w.declare_channels(true).unwrap();
        let declared = w.into_sink().0;
        let topics: Vec<&str> = declared.iter().map(|(t, _, _)| t.as_str()).collect();
        assert_eq!(
            topics,
            [
                topic::STATES,
                topic::COMMANDS,
                topic::TELEMETRY,
                topic::HAL,
                topic::TIMING,
                topic::TRUTH,
                "/keel/can/can0",
                "/keel/can/can1"
            ]
        );
        // A sample with other values has the same schema as the declared one.
        let real = PlantTruth {
            sim_time_s: 1.5,
            com_m: [0.1, 0.2, 0.8],
            yaw_rad: 0.3,
            fell: 1,
            ..Default::default()
        };
        let (_, name, schema) = &declared[5];
        assert_eq!(name, TRUTH_SCHEMA);
        assert_eq!(*schema, schema_of(&truth_json(&real)));
        let frame = frame_json(123, 0x7ff, 8, &[1, 2, 3, 4, 5, 6, 7, 8], false);
        assert_eq!(declared[6].2, schema_of(&frame));
        // The joint arrays carry the shape of one joint.
        assert_eq!(
            declared[0].2["properties"]["joints"]["items"]["properties"]["position_rad"]["type"],
            "number"
        );
        // Without a plant, no truth channel.
        let mut w = Writer::new(Schemas::default(), Vec::new(), Vec::new());
        w.declare_channels(false).unwrap();
        assert!(w.into_sink().0.iter().all(|(t, _, _)| t != topic::TRUTH));
    }

    #[test]
    fn telemetry_json_names_the_phase_and_the_fault() {
        let t = ControllerTelemetry {
            phase: ipc_types::Phase::Step as u32,
            fault: ipc_types::FaultCode::NonFiniteTorque as u32,
            fault_joint: 7,
            ..Default::default()
        };
        let j = telemetry_json(&t);
        assert_eq!(j["phase"], "capture_step");
        assert_eq!(j["fault"], "non_finite_torque");
        assert_eq!(j["fault_id"], 5);
        assert_eq!(j["fault_joint"], 7);
        assert_eq!(phase_name(99), "unknown");
        assert_eq!(fault_name(99), "unknown");
        assert_eq!(fault_name(0), "none");
    }
}
