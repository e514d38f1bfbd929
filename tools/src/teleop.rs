//! `keel teleop`: publishes a velocity command to a running controller (a `keel sim` in
//! another terminal, or the robot) every 0.1 s, for `--for` seconds or until Ctrl-C, then a
//! stop; `keel state`: prints the robot state the controller publishes.

use anyhow::{Context, bail};
use clap::Args;
use ipc_types::services as svc;
use ipc_types::{Header, RobotState, VelocityCommand};
use std::time::{Duration, Instant};

/// How often a teleop re-sends its command (well inside the controller's timeout).
const RESEND: Duration = Duration::from_millis(100);

/// `keel teleop` options.
#[derive(Args, Debug)]
pub struct TeleopArgs {
    /// Forward velocity, m/s.
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    pub vx: f64,
    /// Sideways velocity (left positive), m/s.
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    pub vy: f64,
    /// Yaw rate, rad/s.
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    pub yaw_rate: f64,
    /// Gait name (from the controller's `[controller.walking]`); default: keep the gait.
    #[arg(long)]
    pub gait: Option<String>,
    /// Send for this long, s; without it, until Ctrl-C.
    #[arg(long = "for")]
    pub for_s: Option<f64>,
    /// Shared-memory instance of the robot (`keel sim` prints it).
    #[arg(long, default_value = svc::DEFAULT_INSTANCE)]
    pub instance: String,
}

/// Runs `keel teleop`.
pub fn run(a: &TeleopArgs) -> anyhow::Result<()> {
    for (name, v) in [("--vx", a.vx), ("--vy", a.vy), ("--yaw-rate", a.yaw_rate)] {
        if !v.is_finite() {
            bail!("{name} must be a finite number, got {v}");
        }
    }
    if let Some(f) = a.for_s
        && !(f.is_finite() && f > 0.0)
    {
        bail!("--for must be a positive number of seconds, got {f}");
    }
    let gait = match &a.gait {
        Some(g) => ipc_types::gait_name(g)
            .with_context(|| format!("--gait `{g}`: at most 16 bytes, no NUL"))?,
        None => [0; ipc_types::GAIT_NAME_LEN],
    };
    keel_daemon::install_termination_handler();
    let node = svc::node(&a.instance)?;
    let publisher = svc::CommandPublisher::open(&node)?;
    let acks = svc::BoardReader::<ipc_types::CommandAck>::open(&node, svc::CMD_VEL_ACK)?;
    let source_id = u64::from(std::process::id());
    let mut seq = 0u64;
    let mut send = |vx: f64, vy: f64, yaw: f64| -> anyhow::Result<u64> {
        seq += 1;
        publisher.send(VelocityCommand {
            header: Header {
                seq,
                stamp_ns: ipc_types::monotonic_ns(),
            },
            vx_m_s: vx,
            vy_m_s: vy,
            yaw_rate_rad_s: yaw,
            gait,
            source_id,
        })?;
        Ok(seq)
    };
    let started = Instant::now();
    let end = a.for_s.map(|s| started + Duration::from_secs_f64(s));
    eprintln!(
        "keel teleop: vx {} m/s, vy {} m/s, yaw rate {} rad/s on instance `{}` ({})",
        a.vx,
        a.vy,
        a.yaw_rate,
        a.instance,
        match a.for_s {
            Some(s) => format!("for {s} s"),
            None => "until Ctrl-C".into(),
        }
    );
    let mut acked = false;
    while !keel_daemon::terminate_requested() && end.is_none_or(|e| Instant::now() < e) {
        let s = send(a.vx, a.vy, a.yaw_rate)?;
        std::thread::sleep(RESEND);
        let ack = acks.read();
        if !acked && ack.source_id == source_id && ack.command_seq >= s.saturating_sub(1) {
            eprintln!("keel teleop: the controller takes the commands");
            acked = true;
        }
    }
    // The stop: a zero command, a few times so that it is the newest the controller sees.
    let mut last = 0;
    for _ in 0..3 {
        last = send(0.0, 0.0, 0.0)?;
        std::thread::sleep(Duration::from_millis(20));
    }
    let ack = acks.read();
    if ack.source_id == source_id && ack.command_seq >= last.saturating_sub(2) {
        eprintln!("keel teleop: stop sent and taken");
    } else if acked {
        eprintln!("keel teleop: stop sent (not yet acknowledged)");
    } else {
        bail!(
            "no controller acknowledged the commands on instance `{}` (is one running?)",
            a.instance
        );
    }
    Ok(())
}

/// `keel state` options.
#[derive(Args, Debug)]
pub struct StateArgs {
    /// Shared-memory instance of the robot.
    #[arg(long, default_value = svc::DEFAULT_INSTANCE)]
    pub instance: String,
    /// Print one line per this many seconds (wall time).
    #[arg(long, default_value_t = 0.2)]
    pub every: f64,
    /// Stop after this many lines (default: until Ctrl-C).
    #[arg(long)]
    pub count: Option<u64>,
    /// One JSON object per line instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Runs `keel state`.
pub fn state(a: &StateArgs) -> anyhow::Result<()> {
    if !(a.every.is_finite() && a.every > 0.0) {
        bail!(
            "--every must be a positive number of seconds, got {}",
            a.every
        );
    }
    keel_daemon::install_termination_handler();
    let node = svc::node(&a.instance)?;
    let board = svc::BoardReader::<RobotState>::open(&node, svc::ROBOT_STATE)?;
    let mut printed = 0u64;
    while !keel_daemon::terminate_requested() && a.count.is_none_or(|c| printed < c) {
        let s = board.read();
        if s.header.seq == 0 {
            eprintln!("keel state: no state yet on instance `{}`", a.instance);
        } else if a.json {
            println!("{}", state_json(&s));
        } else {
            println!(
                "t {:8.3} s  CoM ({:+.3}, {:+.3}) m  v ({:+.3}, {:+.3}) m/s  ZMP margin {:+.3} m  {:?} {}  gait {}  cmd ({:+.2}, {:+.2}, {:+.2}){}  steps {}",
                s.time_s,
                s.com_m[0],
                s.com_m[1],
                s.com_vel_m_s[0],
                s.com_vel_m_s[1],
                s.zmp_margin_m,
                ipc_types::ControllerMode::from_u32(s.mode),
                if s.walking != 0 {
                    "walking"
                } else {
                    "standing"
                },
                ipc_types::gait_str(&s.gait),
                s.command[0],
                s.command[1],
                s.command[2],
                if s.command_clamped != 0 {
                    " clamped"
                } else {
                    ""
                },
                s.steps_taken,
            );
        }
        printed += 1;
        std::thread::sleep(Duration::from_secs_f64(a.every));
    }
    Ok(())
}

/// The state as JSON (field names as in the wire struct).
pub fn state_json(s: &RobotState) -> serde_json::Value {
    let n = (s.footstep_count as usize).min(ipc_types::MAX_PLANNED_STEPS);
    serde_json::json!({
        "seq": s.header.seq,
        "time_s": s.time_s,
        "com_m": s.com_m,
        "com_vel_m_s": s.com_vel_m_s,
        "zmp_m": s.zmp_m,
        "capture_point_m": s.capture_point_m,
        "zmp_margin_m": s.zmp_margin_m,
        "heading_rad": s.heading_rad,
        "yaw_rate_rad_s": s.yaw_rate_rad_s,
        "feet": s.feet.iter().map(|f| serde_json::json!({
            "ankle_m": f.ankle_m, "yaw_rad": f.yaw_rad, "in_contact": f.in_contact != 0,
        })).collect::<Vec<_>>(),
        "next_footsteps": &s.next_footsteps[..n],
        "command": s.command,
        "gait": ipc_types::gait_str(&s.gait),
        "command_age_s": if s.command_age_s.is_finite() { Some(s.command_age_s) } else { None },
        "commands_clamped": s.commands_clamped,
        "command_clamped": s.command_clamped != 0,
        "steps_taken": s.steps_taken,
        "mode": format!("{:?}", ipc_types::ControllerMode::from_u32(s.mode)),
        "phase": s.phase,
        "walking": s.walking != 0,
    })
}
