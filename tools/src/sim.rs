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
    let robot_text = match &args.config {
        Some(p) => {
            std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?
        }
        None => ipc_types::robot::REFERENCE_ROBOT_TOML.to_string(),
    };
    let origin = args
        .config
        .as_ref()
        .map(|p| p.display().to_string())
        .unwrap_or("<embedded reference robot>".into());
    let robot = RobotConfig::from_toml(&robot_text, &origin)?;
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
    eprintln!("{bus_line}");
    if demo {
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
    let interactive = !args.json;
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
            last_tel = Some(t);
        }
        let sim_t = last_truth.map(|t| t.sim_time_s).unwrap_or(0.0);
        if sim_t >= duration - 1e-9 {
            break;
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
    };
    if args.json {
        println!("{}", serde_json::to_string(&rep)?);
    } else {
        print_summary(&rep);
    }
    Ok(rep)
}

fn print_summary(r: &SimReport) {
    let t = &r.trajectory;
    println!(
        "keel sim: {:.2} s simulated in {:.2} s wall ({}, bus {})",
        r.sim_time_s, r.wall_time_s, r.clock, r.bus
    );
    match r.fell_at_s {
        Some(at) => println!("  FELL at {at:.2} s"),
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
        "  hal: {} frames tx, {} rx, {} malformed, {} unknown, {} stale replies, {} watchdog trips",
        r.frames_tx,
        r.frames_rx,
        r.frames_malformed,
        r.frames_unknown,
        r.stale_replies,
        r.watchdog_trips
    );
}
