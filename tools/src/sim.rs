//! `keel sim`: starts plant, hal and controller as child processes on one robot config, shows a
//! live status line, stops them cleanly on Ctrl-C or at the end, and prints a summary.

use crate::report::{self, Percentiles, TruthPoint};
use anyhow::{Context, bail};
use hdrhistogram::Histogram;
use ipc_types::ring::{Pop, ShmRing};
use ipc_types::robot::RobotConfig;
use ipc_types::services as svc;
use ipc_types::{ControllerTelemetry, JointStateSample, PlantTruth};
use serde::Serialize;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The embedded demo: stand, take a push, recover (about 15 s).
pub const DEMO_SCENARIO_TOML: &str = include_str!("../../config/demo-scenario.toml");
/// Demo length, s.
pub const DEMO_DURATION_S: f64 = 15.0;

/// Which bus back-end to use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum BusChoice {
    /// SocketCAN when every configured interface exists, shared memory otherwise.
    Auto,
    /// Always the shared-memory bus.
    Shm,
    /// Always SocketCAN (fails without the interfaces).
    Socketcan,
}

/// `keel sim` options.
#[derive(Debug, Clone, clap::Args)]
pub struct SimArgs {
    /// Robot config (TOML); the embedded reference robot when absent.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Disturbance scenario (TOML `[[push]]` list); the embedded demo when neither this nor
    /// --duration is given.
    #[arg(long)]
    pub scenario: Option<PathBuf>,
    /// Simulated seconds to run.
    #[arg(long)]
    pub duration: Option<f64>,
    /// Lockstep: simulated time advances one period per complete command set, as fast as the
    /// machine allows.
    #[arg(long)]
    pub lockstep: bool,
    /// Print one JSON object instead of the human summary.
    #[arg(long)]
    pub json: bool,
    /// Bus back-end.
    #[arg(long, value_enum, default_value_t = BusChoice::Auto)]
    pub bus: BusChoice,
    /// Shared-memory instance name (default: unique per run).
    #[arg(long)]
    pub instance: Option<String>,
    /// Directory for the children's logs and the effective config (default: a temp dir).
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// Ask the plant to log every command frame it receives to this CSV file.
    #[arg(long)]
    pub frame_log: Option<PathBuf>,
    /// Extra wall-clock seconds allowed beyond the simulated duration (lockstep on slow hosts).
    #[arg(long, default_value_t = 600.0)]
    pub timeout: f64,
    /// Balance law (sets `controller.kind`): `lqr` or `mpc`; the config's when absent.
    #[arg(long, value_enum)]
    pub controller: Option<ControllerChoice>,
    /// Override a controller setting, `controller.<path>=<TOML value>` (repeatable), e.g.
    /// `--set controller.stepping.enabled=false`; applied after the scenario's `[controller]`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Write one CSV line per controller tick (telemetry beside the plant's truth) to this file.
    #[arg(long)]
    pub trace: Option<PathBuf>,
    /// Print nothing (for tools that call this as a library).
    #[arg(skip)]
    pub quiet: bool,
}

/// `--controller` values.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ControllerChoice {
    /// LQR about the rest point.
    Lqr,
    /// MPC on clarabel, tracked by the LQR.
    Mpc,
}

impl ControllerChoice {
    fn name(self) -> &'static str {
        match self {
            ControllerChoice::Lqr => "lqr",
            ControllerChoice::Mpc => "mpc",
        }
    }
}

/// The JSON report.
#[derive(Debug, Serialize)]
pub struct SimReport {
    /// The robot fell.
    pub fell: bool,
    /// Simulated time of the fall, s.
    pub fell_at_s: Option<f64>,
    /// Simulated time reached, s.
    pub sim_time_s: f64,
    /// Wall time of the run (children started to stopped), s.
    pub wall_time_s: f64,
    /// Clock: "lockstep" or "realtime".
    pub clock: &'static str,
    /// Controller ticks.
    pub ticks: u64,
    /// Controller overruns.
    pub overruns: u64,
    /// Controller ticks held on stale data.
    pub stale_ticks: u64,
    /// Controller wake-up latency, µs.
    pub wakeup_latency_us: Percentiles,
    /// Controller compute time, µs.
    pub compute_us: Percentiles,
    #[serde(flatten)]
    /// Trajectory metrics.
    pub trajectory: report::Trajectory,
    /// CAN frames sent by the hal.
    pub frames_tx: u64,
    /// Replies accepted by the hal.
    pub frames_rx: u64,
    /// Malformed frames dropped by the hal.
    pub frames_malformed: u64,
    /// Frames from unknown ids dropped by the hal.
    pub frames_unknown: u64,
    /// Missing replies at cycle deadlines.
    pub stale_replies: u64,
    /// Watchdog trips.
    pub watchdog_trips: u64,
    /// Times a silent joint made the hal damp every joint.
    pub joint_loss_trips: u64,
    /// Send attempts the buses refused (e.g. an interface down).
    pub send_errors: u64,
    /// Bus back-end: "shm" or "socketcan".
    pub bus: &'static str,
    /// Telemetry samples the monitor saw (of `ticks`).
    pub telemetry_samples: u64,
    /// Truth samples the monitor saw.
    pub truth_samples: u64,
    /// Telemetry and truth samples the monitor missed (it fell a whole ring behind).
    pub monitor_lost_samples: u64,
    /// Balance law the controller ran: "lqr" or "mpc".
    pub controller: String,
    /// The controller ended the run in Fault (stopped commanding for 0.2 s of simulated time):
    /// it could not make sense of the robot's state. Counts as a failure like a fall.
    pub controller_fault: bool,
    /// Capture steps the controller completed.
    pub steps_taken: u32,
    /// Feet that left the ground (plant truth).
    pub lift_offs: u32,
    /// Feet that landed (plant truth).
    pub touchdowns: u32,
    /// Time of the last touchdown, s.
    pub last_touchdown_s: Option<f64>,
    /// Largest CoM distance from rest from 1 s after the last touchdown to the end, m.
    pub com_error_after_touchdown_m: Option<f64>,
    /// Observer force estimate averaged over the last 0.5 s, N.
    pub observer_force_n: [f64; 2],
    /// MPC solves seen by the tick thread.
    pub mpc_solves: u64,
    /// MPC solves that returned no usable plan.
    pub mpc_failures: u64,
    /// Ticks that fell back to the LQR for want of a usable plan.
    pub mpc_fallback_ticks: u64,
    /// MPC solves per simulated second, Hz.
    pub mpc_rate_hz: f64,
    /// Wall time per MPC solve, µs.
    pub mpc_solve_us: Percentiles,
    /// Status code of the last MPC solve (telemetry `mpc_status`).
    pub mpc_last_status: u32,
}

struct Daemons {
    children: Vec<(&'static str, Child)>,
    run_dir: PathBuf,
    stopped: bool,
}

impl Daemons {
    fn stop(&mut self) {
        if std::mem::replace(&mut self.stopped, true) {
            return; // never signal a reaped pid, which may belong to someone else by now
        }
        // Reverse start order: controller first, then hal (which damps and leaves motor mode
        // while the plant still answers), then the plant.
        let n = self.children.len();
        for (k, (_, c)) in self.children.iter_mut().rev().enumerate() {
            if k + 1 == n && n > 1 {
                // The plant goes last, after a moment to answer the hal's final frames.
                std::thread::sleep(Duration::from_millis(200));
            }
            // SAFETY: plain kill(2) on our own child.
            unsafe { libc::kill(c.id() as libc::pid_t, libc::SIGTERM) };
            let t0 = Instant::now();
            loop {
                match c.try_wait() {
                    Ok(Some(_)) => break,
                    _ if t0.elapsed() > Duration::from_secs(5) => {
                        let _ = c.kill();
                        let _ = c.wait();
                        break;
                    }
                    _ => std::thread::sleep(Duration::from_millis(5)),
                }
            }
        }
    }

    fn exited(&mut self) -> Option<(&'static str, std::process::ExitStatus)> {
        for (name, c) in &mut self.children {
            if let Ok(Some(st)) = c.try_wait() {
                return Some((name, st));
            }
        }
        None
    }

    fn log_tail(&self, name: &str) -> String {
        let text =
            std::fs::read_to_string(self.run_dir.join(format!("{name}.log"))).unwrap_or_default();
        let lines: Vec<&str> = text.lines().collect();
        lines[lines.len().saturating_sub(15)..].join("\n")
    }
}

impl Drop for Daemons {
    fn drop(&mut self) {
        self.stop();
    }
}

/// Finds the daemon binaries beside this executable, building them first when this executable
/// runs from the Keel workspace's target directory (so `cargo run --bin keel -- sim` works on a
/// fresh clone and never runs stale daemons).
fn daemon_dir() -> anyhow::Result<PathBuf> {
    let exe = std::env::current_exe().context("locating the keel executable")?;
    let dir = exe
        .parent()
        .context("keel executable has no directory")?
        .to_path_buf();
    let workspace = Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .map(Path::to_path_buf);
    if let Some(ws) = workspace
        && dir.starts_with(ws.join("target"))
        && ws.join("Cargo.toml").exists()
    {
        let release = dir.ends_with("release");
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
        let mut cmd = Command::new(cargo);
        cmd.current_dir(&ws).args([
            "build",
            "--quiet",
            "--bin",
            "keel-plant",
            "--bin",
            "keel-hal",
            "--bin",
            "keel-controller",
        ]);
        if release {
            cmd.arg("--release");
        }
        let st = cmd.status().context("building the daemons with cargo")?;
        if !st.success() {
            bail!("building keel-plant, keel-hal and keel-controller failed");
        }
    }
    for b in ["keel-plant", "keel-hal", "keel-controller"] {
        if !dir.join(b).exists() {
            bail!(
                "`{b}` not found beside {} (install all four Keel binaries together)",
                exe.display()
            );
        }
    }
    Ok(dir)
}

fn interface_exists(name: &str) -> bool {
    Path::new("/sys/class/net").join(name).exists()
}

/// Chooses the back-end and rewrites the interfaces accordingly; returns the effective config
/// text, the backend's name and the one line that says what was chosen.
fn choose_bus(
    robot_text: &str,
    robot: &RobotConfig,
    choice: BusChoice,
) -> anyhow::Result<(String, &'static str, String)> {
    let all_socketcan = robot.buses.iter().all(|b| !b.interface.starts_with("shm:"));
    let missing: Vec<&str> = robot
        .buses
        .iter()
        .filter(|b| !b.interface.starts_with("shm:") && !interface_exists(&b.interface))
        .map(|b| b.interface.as_str())
        .collect();
    let use_socketcan = match choice {
        BusChoice::Shm => false,
        BusChoice::Socketcan => {
            if !missing.is_empty() {
                bail!(
                    "--bus socketcan: interface(s) {} do not exist (this kernel may lack CAN; try scripts/vcan-vm)",
                    missing.join(", ")
                );
            }
            true
        }
        BusChoice::Auto => all_socketcan && missing.is_empty(),
    };
    let names: Vec<&str> = robot
        .buses
        .iter()
        .map(|b| b.interface.trim_start_matches("shm:"))
        .collect();
    let mut table: toml::Table =
        toml::from_str(robot_text).context("re-reading the robot config")?;
    if let Some(toml::Value::Array(buses)) = table.get_mut("bus") {
        for (b, name) in buses.iter_mut().zip(&names) {
            if let Some(t) = b.as_table_mut() {
                let iface = if use_socketcan {
                    name.to_string()
                } else {
                    format!("shm:{name}")
                };
                t.insert("interface".into(), toml::Value::String(iface));
            }
        }
    }
    let line = if use_socketcan {
        format!("bus: SocketCAN on {}", names.join(", "))
    } else if missing.is_empty() || choice == BusChoice::Shm {
        format!("bus: shared-memory CAN emulation ({})", names.join(", "))
    } else {
        format!(
            "bus: shared-memory CAN emulation ({} not present: this kernel has no such CAN interface)",
            missing.join(", ")
        )
    };
    Ok((
        toml::to_string(&table)?,
        if use_socketcan { "socketcan" } else { "shm" },
        line,
    ))
}

fn spawn(dir: &Path, run_dir: &Path, name: &'static str, args: &[String]) -> anyhow::Result<Child> {
    let log = std::fs::File::create(run_dir.join(format!("{name}.log")))?;
    Command::new(dir.join(name))
        .args(args)
        .stdin(Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log)
        .spawn()
        .with_context(|| format!("starting {name}"))
}

/// Runs `keel sim`. Returns the report (already printed).
pub fn run(args: &SimArgs) -> anyhow::Result<SimReport> {
    ipc_types::process::install_termination_handler();
    let demo = args.scenario.is_none() && args.duration.is_none();
    let duration = args.duration.unwrap_or(DEMO_DURATION_S);
    if !(duration.is_finite() && duration > 0.0) {
        bail!("--duration must be a positive number of seconds, got {duration}");
    }
    let (robot_text, origin) = robot_config_text(args.config.as_deref())?;
    RobotConfig::from_toml(&robot_text, &origin)?; // the file itself must be valid
    let scenario_text = match &args.scenario {
        Some(p) => {
            Some(std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?)
        }
        None if demo => Some(DEMO_SCENARIO_TOML.to_string()),
        None => None,
    };
    let scenario_origin = args
        .scenario
        .as_ref()
        .map(|p| p.display().to_string())
        .unwrap_or("<embedded demo scenario>".into());
    let pushes: Vec<(f64, f64)> = match &scenario_text {
        Some(t) => keel_plant::disturbance::Scenario::from_toml(t, &scenario_origin, 1e-3)?
            .pushes()
            .iter()
            .map(|p| (p.start_s, p.end_s.min(duration)))
            .collect(),
        None => Vec::new(),
    };

    let instance = args
        .instance
        .clone()
        .unwrap_or_else(|| format!("sim{}", std::process::id()));
    let run_dir = match &args.run_dir {
        Some(d) => d.clone(),
        None => std::env::temp_dir().join(format!("keel-{instance}")),
    };
    std::fs::create_dir_all(&run_dir)?;
    let overrides = match &scenario_text {
        Some(t) => keel_plant::disturbance::Scenario::from_toml(t, &scenario_origin, 1e-3)?
            .controller_overrides()
            .cloned(),
        None => None,
    };
    let robot_text =
        apply_controller_overrides(&robot_text, overrides.as_ref(), args.controller, &args.set)?;
    let robot = RobotConfig::from_toml(&robot_text, &origin)?;
    let controller_params = keel_controller::balance::BalanceParams::from_robot(&robot)?;
    let (effective, bus_name, bus_line) = choose_bus(&robot_text, &robot, args.bus)?;
    let config_path = run_dir.join("robot.toml");
    std::fs::write(&config_path, &effective)?;
    let mut common = vec![
        "--config".to_string(),
        config_path.display().to_string(),
        "--instance".into(),
        instance.clone(),
    ];
    if args.lockstep {
        common.push("--lockstep".into());
    }
    let mut plant_args = common.clone();
    plant_args.extend(["--duration".into(), duration.to_string()]);
    if let Some(t) = &scenario_text {
        let p = run_dir.join("scenario.toml");
        std::fs::write(&p, t)?;
        plant_args.extend(["--scenario".into(), p.display().to_string()]);
    }
    if let Some(f) = &args.frame_log {
        plant_args.extend(["--frame-log".into(), f.display().to_string()]);
    }

    let dir = daemon_dir()?;
    if !args.quiet {
        eprintln!("{bus_line}");
        eprintln!(
            "controller: {}, stepping {}, observer {}, sliding mode {}",
            controller_params.kind.name(),
            on_off(controller_params.stepping.enabled),
            on_off(controller_params.observer.enabled),
            on_off(controller_params.robust.enabled)
        );
    }
    if demo && !args.quiet {
        eprintln!(
            "demo: standing, a 50 N push forward at 3 s and sideways at 8 s, {DEMO_DURATION_S} s (Ctrl-C stops)"
        );
    }

    // The monitor subscribes before the daemons start, so it misses nothing.
    let node = svc::node(&instance)?;
    let mut truth_sub =
        ShmRing::<PlantTruth>::open(&instance, svc::TRUTH_RING, svc::STREAM_CAPACITY)?
            .into_reader();
    let mut tel_sub =
        ShmRing::<ControllerTelemetry>::open(&instance, svc::TELEMETRY_RING, svc::STREAM_CAPACITY)?
            .into_reader();
    let state_sub = svc::BoardReader::<JointStateSample>::open(&node, svc::JOINT_STATE)?;
    let (mut lost_truth, mut lost_tel) = (0u64, 0u64);

    let started = Instant::now();
    let mut daemons = Daemons {
        children: Vec::new(),
        run_dir: run_dir.clone(),
        stopped: false,
    };
    daemons.children.push((
        "keel-plant",
        spawn(&dir, &run_dir, "keel-plant", &plant_args)?,
    ));
    std::thread::sleep(Duration::from_millis(100));
    daemons
        .children
        .push(("keel-hal", spawn(&dir, &run_dir, "keel-hal", &common)?));
    daemons.children.push((
        "keel-controller",
        spawn(&dir, &run_dir, "keel-controller", &common)?,
    ));

    let mut wake = Histogram::<u64>::new_with_bounds(1, 10_000_000_000, 3)?;
    let mut compute = Histogram::<u64>::new_with_bounds(1, 10_000_000_000, 3)?;
    let mut points: Vec<TruthPoint> = Vec::with_capacity((duration * 1000.0) as usize + 16);
    let mut last_truth: Option<PlantTruth> = None;
    let mut last_tel: Option<ControllerTelemetry> = None;
    let (mut n_tel, mut n_truth) = (0u64, 0u64);
    let wall_limit = Duration::from_secs_f64(duration + args.timeout);
    let mut last_status = Instant::now();
    let interactive = !args.json && !args.quiet;
    let mut contact_prev: Option<[u8; 2]> = None;
    let mut fault_since: Option<f64> = None;
    let (mut lift_offs, mut touchdowns) = (0u32, 0u32);
    let mut last_touchdown: Option<f64> = None;
    let mut mpc_us = Histogram::<u64>::new_with_bounds(1, 10_000_000_000, 3)?;
    let mut last_solves = 0u64;
    let mut force_tail: Vec<(f64, [f64; 2])> = Vec::new();
    let mut trace = match &args.trace {
        Some(p) => {
            let mut f = std::io::BufWriter::new(
                std::fs::File::create(p).with_context(|| format!("creating {}", p.display()))?,
            );
            writeln!(
                f,
                "t_s,com_x,com_y,left_contact,right_contact,left_ankle_x,left_ankle_y,right_ankle_x,right_ankle_y,cop_x,cop_y,\
                 tel_com_x,tel_com_y,tel_vel_x,tel_vel_y,rest_x,rest_y,zmp_des_x,zmp_des_y,zmp_est_x,zmp_est_y,xi_x,xi_y,\
                 xi_margin,force_x,force_y,phase,steps,mode"
            )?;
            Some(f)
        }
        None => None,
    };
    let mut failure: Option<String> = None;
    let geometry = robot.geometry.clone();

    loop {
        loop {
            let t = match truth_sub.pop() {
                Pop::Sample(t) => t,
                Pop::Lost(n) => {
                    lost_truth += n;
                    continue;
                }
                Pop::Empty => break,
            };
            n_truth += 1;
            let contact = [t.feet[0].in_contact, t.feet[1].in_contact];
            if let Some(prev) = contact_prev {
                for i in 0..2 {
                    if prev[i] != 0 && contact[i] == 0 {
                        lift_offs += 1;
                    }
                    if prev[i] == 0 && contact[i] != 0 {
                        touchdowns += 1;
                        last_touchdown = Some(t.sim_time_s);
                    }
                }
            }
            contact_prev = Some(contact);
            points.push(TruthPoint {
                t: t.sim_time_s,
                com: [t.com_m[0], t.com_m[1]],
                rest: crate::geometry::rest_point(&t),
                margin: crate::geometry::cop_margin(&t, &geometry),
            });
            last_truth = Some(t);
        }
        loop {
            let t = match tel_sub.pop() {
                Pop::Sample(t) => t,
                Pop::Lost(n) => {
                    lost_tel += n;
                    continue;
                }
                Pop::Empty => break,
            };
            n_tel += 1;
            if t.tick > 0 {
                let _ = wake.record(t.wakeup_latency_ns.max(1));
                let _ = compute.record(t.compute_ns.max(1));
            }
            if let (Some(f), Some(tr)) = (trace.as_mut(), last_truth) {
                let ft = |i: usize| tr.feet[i];
                writeln!(
                    f,
                    "{:.4},{:.5},{:.5},{},{},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.2},{:.2},{},{},{}",
                    tr.sim_time_s,
                    tr.com_m[0],
                    tr.com_m[1],
                    ft(0).in_contact,
                    ft(1).in_contact,
                    ft(0).ankle_m[0],
                    ft(0).ankle_m[1],
                    ft(1).ankle_m[0],
                    ft(1).ankle_m[1],
                    tr.cop_m[0],
                    tr.cop_m[1],
                    t.com_m[0],
                    t.com_m[1],
                    t.com_vel_m_s[0],
                    t.com_vel_m_s[1],
                    t.rest_m[0],
                    t.rest_m[1],
                    t.zmp_desired_m[0],
                    t.zmp_desired_m[1],
                    t.zmp_estimated_m[0],
                    t.zmp_estimated_m[1],
                    t.capture_point_m[0],
                    t.capture_point_m[1],
                    t.capture_point_margin_m,
                    t.observer_force_n[0],
                    t.observer_force_n[1],
                    t.phase,
                    t.steps_taken,
                    t.mode
                )?;
            }
            if t.mpc_solves != last_solves {
                last_solves = t.mpc_solves;
                let _ = mpc_us.record((t.mpc_solve_time_us * 1e3).max(1.0) as u64);
            }
            let sim_now = last_truth.map(|t| t.sim_time_s).unwrap_or(0.0);
            force_tail.push((sim_now, t.observer_force_n));
            if force_tail.len() > 4096 {
                force_tail.drain(..2048);
            }
            last_tel = Some(t);
        }
        let sim_t = last_truth.map(|t| t.sim_time_s).unwrap_or(0.0);
        if sim_t >= duration - 1e-9 {
            break;
        }
        // A controller in Fault stops commanding and the hal damps; in lockstep the loop then
        // advances only at the hal's timeout. A fault that lasts decides the run too.
        if let (Some(te), Some(tr)) = (last_tel, last_truth) {
            if te.mode == ipc_types::ControllerMode::Fault as u32 {
                let since = *fault_since.get_or_insert(tr.sim_time_s);
                if tr.sim_time_s >= since + 0.2 {
                    break;
                }
            } else {
                fault_since = None;
            }
        }
        // A fall decides the run; the controller then goes quiet (Fault) and the hal damps,
        // which in lockstep advances only at the hal's timeout. Half a second more is enough.
        if let Some(t) = last_truth
            && t.fell != 0
            && sim_t >= t.fell_at_s + 0.5
        {
            break;
        }
        if ipc_types::process::terminate_requested() {
            eprintln!();
            eprintln!("interrupted: stopping the robot");
            break;
        }
        if let Some((name, st)) = daemons.exited() {
            failure = Some(format!(
                "{name} exited early ({st}); its log ends:\n{}",
                daemons.log_tail(name)
            ));
            break;
        }
        if started.elapsed() > wall_limit {
            failure = Some(format!(
                "timed out after {:.0} s of wall time at simulated {sim_t:.2} s",
                started.elapsed().as_secs_f64()
            ));
            break;
        }
        if interactive && last_status.elapsed() > Duration::from_millis(250) {
            last_status = Instant::now();
            if let (Some(tr), Some(te)) = (last_truth, last_tel) {
                let p = points.last().copied();
                eprint!(
                    "\rt {:6.2} s  CoM {:+.3} {:+.3} m  margin {:.3} m  ticks {}  overruns {}  {}   ",
                    tr.sim_time_s,
                    tr.com_m[0] - p.map(|p| p.rest[0]).unwrap_or(0.0),
                    tr.com_m[1] - p.map(|p| p.rest[1]).unwrap_or(0.0),
                    p.map(|p| p.margin).unwrap_or(0.0),
                    te.tick,
                    te.overruns,
                    if tr.fell != 0 { "FELL" } else { "" }
                );
                let _ = std::io::stderr().flush();
            }
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    // Let the last samples of the final period arrive, then stop the daemons.
    std::thread::sleep(Duration::from_millis(20));
    while let Pop::Sample(t) = tel_sub.pop() {
        n_tel += 1;
        last_tel = Some(t);
    }
    let last_state = state_sub.read();
    daemons.stop();
    drop(state_sub);
    drop(node);
    ipc_types::ring::remove_rings(&instance);
    let wall = started.elapsed().as_secs_f64();
    if interactive {
        eprintln!();
    }
    if let Some(f) = failure {
        bail!("{f}\n(logs in {})", run_dir.display());
    }
    let truth = last_truth.context("the plant published no ground truth")?;
    let tel = last_tel.unwrap_or_default();
    let tail: Vec<[f64; 2]> = force_tail
        .iter()
        .filter(|(t, _)| *t >= truth.sim_time_s - 0.5)
        .map(|(_, f)| *f)
        .collect();
    let observer_force_n = if tail.is_empty() {
        [0.0; 2]
    } else {
        let n = tail.len() as f64;
        [
            tail.iter().map(|f| f[0]).sum::<f64>() / n,
            tail.iter().map(|f| f[1]).sum::<f64>() / n,
        ]
    };
    let com_error_after_touchdown_m = last_touchdown.map(|td| {
        points
            .iter()
            .filter(|p| p.t >= td + 1.0)
            .map(|p| (p.com[0] - p.rest[0]).hypot(p.com[1] - p.rest[1]))
            .fold(0.0, f64::max)
    });
    let counters = last_state.counters;
    let rep = SimReport {
        fell: truth.fell != 0,
        fell_at_s: (truth.fell != 0).then_some(truth.fell_at_s),
        sim_time_s: truth.sim_time_s,
        wall_time_s: wall,
        clock: if args.lockstep {
            "lockstep"
        } else {
            "realtime"
        },
        ticks: tel.tick,
        overruns: tel.overruns,
        stale_ticks: tel.stale_ticks,
        wakeup_latency_us: Percentiles::from_ns(&wake),
        compute_us: Percentiles::from_ns(&compute),
        trajectory: report::trajectory(&points, &pushes),
        frames_tx: counters.frames_tx,
        frames_rx: counters.frames_rx,
        frames_malformed: counters.frames_malformed,
        frames_unknown: counters.frames_unknown,
        stale_replies: counters.stale_replies,
        watchdog_trips: counters.watchdog_trips,
        joint_loss_trips: counters.joint_loss_trips,
        send_errors: counters.send_errors,
        bus: bus_name,
        telemetry_samples: n_tel,
        truth_samples: n_truth,
        monitor_lost_samples: lost_tel + lost_truth,
        controller: controller_params.kind.name().to_string(),
        controller_fault: fault_since.is_some(),
        steps_taken: tel.steps_taken,
        lift_offs,
        touchdowns,
        last_touchdown_s: last_touchdown,
        com_error_after_touchdown_m,
        observer_force_n,
        mpc_solves: tel.mpc_solves,
        mpc_failures: tel.mpc_failures,
        mpc_fallback_ticks: tel.mpc_fallback_ticks,
        mpc_rate_hz: if truth.sim_time_s > 0.0 {
            tel.mpc_solves as f64 / truth.sim_time_s
        } else {
            0.0
        },
        mpc_solve_us: Percentiles::from_ns(&mpc_us),
        mpc_last_status: tel.mpc_status,
    };
    if args.quiet {
    } else if args.json {
        println!("{}", serde_json::to_string(&rep)?);
    } else {
        print_summary(&rep);
    }
    Ok(rep)
}

/// The robot config's text and its name for errors: the file at `path`, or the embedded
/// reference robot.
pub fn robot_config_text(path: Option<&std::path::Path>) -> anyhow::Result<(String, String)> {
    Ok(match path {
        Some(p) => (
            std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
            p.display().to_string(),
        ),
        None => (
            ipc_types::robot::REFERENCE_ROBOT_TOML.to_string(),
            "<embedded reference robot>".into(),
        ),
    })
}

fn on_off(b: bool) -> &'static str {
    if b { "on" } else { "off" }
}

/// Merges the scenario's `[controller]` table, `--controller` and the `--set` overrides into
/// the robot config text (in that order). Values parse as TOML (`false`, `0.5`, `"mpc"`);
/// anything else is taken as a string.
pub fn apply_controller_overrides(
    robot_text: &str,
    scenario: Option<&toml::Table>,
    kind: Option<ControllerChoice>,
    sets: &[String],
) -> anyhow::Result<String> {
    if scenario.is_none() && kind.is_none() && sets.is_empty() {
        return Ok(robot_text.to_string());
    }
    let mut table: toml::Table =
        toml::from_str(robot_text).context("re-reading the robot config")?;
    fn merge(dst: &mut toml::Table, src: &toml::Table) {
        for (k, v) in src {
            match (dst.get_mut(k), v) {
                (Some(toml::Value::Table(d)), toml::Value::Table(s)) => merge(d, s),
                _ => {
                    dst.insert(k.clone(), v.clone());
                }
            }
        }
    }
    let controller = table
        .entry("controller")
        .or_insert_with(|| toml::Value::Table(toml::Table::new()));
    let Some(controller) = controller.as_table_mut() else {
        bail!("the robot config's `controller` is not a table");
    };
    if let Some(s) = scenario {
        merge(controller, s);
    }
    if let Some(k) = kind {
        controller.insert("kind".into(), toml::Value::String(k.name().into()));
    }
    for set in sets {
        let Some((key, value)) = set.split_once('=') else {
            bail!("--set {set}: expected controller.<path>=<value>");
        };
        let Some(path) = key.trim().strip_prefix("controller.") else {
            bail!("--set {set}: only controller.<path> settings can be overridden");
        };
        let value = value.trim();
        let parsed: toml::Value = toml::from_str::<toml::Table>(&format!("v = {value}"))
            .ok()
            .and_then(|mut t| t.remove("v"))
            .unwrap_or_else(|| toml::Value::String(value.to_string()));
        let parts: Vec<&str> = path.split('.').collect();
        let mut t: &mut toml::Table = controller;
        for p in &parts[..parts.len() - 1] {
            let e = t
                .entry(p.to_string())
                .or_insert_with(|| toml::Value::Table(toml::Table::new()));
            t = e
                .as_table_mut()
                .with_context(|| format!("--set {set}: `{p}` is not a table"))?;
        }
        t.insert(parts[parts.len() - 1].to_string(), parsed);
    }
    Ok(toml::to_string(&table)?)
}

fn print_summary(r: &SimReport) {
    let t = &r.trajectory;
    println!(
        "keel sim: {:.2} s simulated in {:.2} s wall ({}, bus {})",
        r.sim_time_s, r.wall_time_s, r.clock, r.bus
    );
    match r.fell_at_s {
        Some(at) => println!("  FELL at {at:.2} s"),
        None if r.controller_fault => println!("  CONTROLLER FAULT: it stopped commanding"),
        None => println!("  stood: no fall"),
    }
    println!(
        "  CoM error max {:.1} mm, ZMP margin min {:.1} mm, steady-state error {:.1} mm",
        t.com_error_max_m * 1e3,
        t.zmp_margin_min_m * 1e3,
        t.steady_state_error_m * 1e3
    );
    match t.recovery_time_s {
        Some(rt) => println!(
            "  after the last push: recovered within 1 cm in {rt:.2} s; excursion {:.1} mm, overshoot {:.1} mm",
            t.max_excursion_m * 1e3,
            t.overshoot_m * 1e3
        ),
        None if t.max_excursion_m > 0.0 => println!(
            "  after the last push: NOT recovered within 1 cm; excursion {:.1} mm",
            t.max_excursion_m * 1e3
        ),
        None => {}
    }
    println!(
        "  controller: {} ticks, {} overruns, {} stale; wake-up p50/p99/max {:.0}/{:.0}/{:.0} µs, compute {:.0}/{:.0}/{:.0} µs",
        r.ticks,
        r.overruns,
        r.stale_ticks,
        r.wakeup_latency_us.p50,
        r.wakeup_latency_us.p99,
        r.wakeup_latency_us.max,
        r.compute_us.p50,
        r.compute_us.p99,
        r.compute_us.max
    );
    println!(
        "  balance: {} controller, {} capture steps, {} touchdowns, observer force {:+.1} {:+.1} N",
        r.controller, r.steps_taken, r.touchdowns, r.observer_force_n[0], r.observer_force_n[1]
    );
    if r.mpc_solves > 0 {
        println!(
            "  mpc: {} solves ({:.0} Hz), {} failed, {} fallback ticks; solve p50/p99/max {:.0}/{:.0}/{:.0} µs",
            r.mpc_solves,
            r.mpc_rate_hz,
            r.mpc_failures,
            r.mpc_fallback_ticks,
            r.mpc_solve_us.p50,
            r.mpc_solve_us.p99,
            r.mpc_solve_us.max
        );
    }
    println!(
        "  hal: {} frames tx, {} rx, {} malformed, {} unknown, {} stale replies, {} watchdog trips",
        r.frames_tx,
        r.frames_rx,
        r.frames_malformed,
        r.frames_unknown,
        r.stale_replies,
        r.watchdog_trips
    );
}
