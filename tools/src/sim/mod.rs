//! `keel sim`: starts plant, hal and controller as child processes on one robot config, shows a
//! live status line, stops them cleanly on Ctrl-C or at the end, and prints a summary.
//!
//! A run is a short pipeline: [`Setup::prepare`] reads and checks everything (robot config,
//! scenario, overrides, bus back-end) before anything starts; [`daemons::Daemons`] starts the
//! plant, waits until it is ready, then the hal and the controller; a [`monitor::Monitor`]
//! drains the rings until the run is decided (duration reached, a fall, a lasting fault, a
//! child gone, Ctrl-C or the wall-clock limit); [`summary::SimReport`] is built from what it saw.

pub mod cpu;
pub mod daemons;
pub mod events;
pub mod monitor;
pub mod summary;

use anyhow::{Context, bail};
use daemons::Daemons;
use keel_robot::RobotConfig;
use monitor::Monitor;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
pub use summary::SimReport;

/// The embedded demo: stand, take a push, recover (about 15 s).
pub const DEMO_SCENARIO_TOML: &str = include_str!("../../../config/demo-scenario.toml");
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
    /// Run a shell command when simulated time reaches SECONDS (repeatable). In lockstep the
    /// simulation waits at that instant until the command has finished, e.g.
    /// `--at '3=ip link set vcan1 down' --at '3.5=ip link set vcan1 up'`.
    #[arg(long = "at", value_name = "SECONDS=COMMAND")]
    pub at: Vec<String>,
    /// Run all three daemons on this CPU. Lockstep runs pick a free one when absent (all on
    /// one core: the daemons take turns, and a hand-off within a core is much cheaper than a
    /// wake-up across cores); real-time runs are not pinned unless asked.
    #[arg(long)]
    pub cpu: Option<usize>,
    /// Record telemetry, joint states and commands, CAN frames and the plant's truth into this
    /// MCAP file (from a thread of `keel sim`, reading the published rings and boards).
    #[arg(long, value_name = "F.mcap")]
    pub record: Option<PathBuf>,
    /// Print nothing (for tools that call this as a library).
    #[arg(skip)]
    pub quiet: bool,
}

/// `--controller` values.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ControllerChoice {
    /// LQR about the rest point.
    Lqr,
    /// ZMP MPC (`controller.mpc.solver` picks the QP solver), tracked by the LQR.
    Mpc,
}

impl ControllerChoice {
    /// The `controller.kind` value.
    pub fn name(self) -> &'static str {
        match self {
            ControllerChoice::Lqr => "lqr",
            ControllerChoice::Mpc => "mpc",
        }
    }
}

/// Everything a run needs, read and checked before anything starts.
struct Setup {
    demo: bool,
    duration_s: f64,
    robot: RobotConfig,
    controller: keel_controller::balance::BalanceParams,
    /// Push windows (start, end) in simulated time, for the recovery figures.
    pushes: Vec<(f64, f64)>,
    bus_name: &'static str,
    bus_line: String,
    instance: String,
    run_dir: PathBuf,
    /// Arguments of the hal and the controller.
    common: Vec<String>,
    /// Arguments of the plant.
    plant: Vec<String>,
    /// `--at` events.
    events: Vec<events::Event>,
    /// The control rate, Hz.
    rate_hz: f64,
}

impl Setup {
    fn prepare(args: &SimArgs) -> anyhow::Result<Self> {
        let demo = args.scenario.is_none() && args.duration.is_none();
        let duration_s = args.duration.unwrap_or(DEMO_DURATION_S);
        if !(duration_s.is_finite() && duration_s > 0.0) {
            bail!("--duration must be a positive number of seconds, got {duration_s}");
        }
        let (robot_text, origin) = robot_config_text(args.config.as_deref())?;
        RobotConfig::from_toml(&robot_text, &origin)?; // the file itself must be valid
        let (scenario_text, scenario_origin) = match &args.scenario {
            Some(p) => (
                Some(
                    std::fs::read_to_string(p)
                        .with_context(|| format!("reading {}", p.display()))?,
                ),
                p.display().to_string(),
            ),
            None if demo => (
                Some(DEMO_SCENARIO_TOML.to_string()),
                "<embedded demo scenario>".to_string(),
            ),
            None => (None, String::new()),
        };
        let scenario = match &scenario_text {
            Some(t) => Some(keel_plant::disturbance::Scenario::from_toml(
                t,
                &scenario_origin,
                1e-3,
            )?),
            None => None,
        };
        let pushes = scenario
            .iter()
            .flat_map(|s| s.pushes())
            .map(|p| (p.start_s, p.end_s.min(duration_s)))
            .collect();
        let robot_text = apply_controller_overrides(
            &robot_text,
            scenario.as_ref().and_then(|s| s.controller_overrides()),
            args.controller,
            &args.set,
        )?;
        let robot = RobotConfig::from_toml(&robot_text, &origin)?;
        let controller = keel_controller::balance::BalanceParams::from_robot(&robot)?;
        let (effective, bus_name, bus_line) = choose_bus(&robot_text, &robot, args.bus)?;
        let rate_hz = keel_hal::config::HalConfig::from_robot(&robot)?.rate_hz;
        let mut events = events::parse(&args.at, rate_hz)?;
        if let Some(t) = &scenario_text {
            let gaits: Vec<String> = controller
                .walking
                .gaits
                .iter()
                .map(|g| g.name.clone())
                .collect();
            events.extend(events::velocity_events(
                t,
                &scenario_origin,
                duration_s,
                rate_hz,
                &gaits,
            )?);
        }

        let instance = args
            .instance
            .clone()
            .unwrap_or_else(|| format!("sim{}", std::process::id()));
        let run_dir = match &args.run_dir {
            Some(d) => d.clone(),
            None => std::env::temp_dir().join(format!("keel-{instance}")),
        };
        std::fs::create_dir_all(&run_dir)?;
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
        let mut plant = common.clone();
        plant.extend(["--duration".into(), duration_s.to_string()]);
        if let Some(t) = &scenario_text {
            let p = run_dir.join("scenario.toml");
            std::fs::write(&p, t)?;
            plant.extend(["--scenario".into(), p.display().to_string()]);
        }
        if let Some(f) = &args.frame_log {
            plant.extend(["--frame-log".into(), f.display().to_string()]);
        }
        Ok(Self {
            demo,
            duration_s,
            robot,
            controller,
            pushes,
            bus_name,
            bus_line,
            instance,
            run_dir,
            common,
            plant,
            events,
            rate_hz,
        })
    }

    fn announce(&self) {
        let c = &self.controller;
        eprintln!("{}", self.bus_line);
        eprintln!(
            "instance: {} (watch it with `keel stat --instance {}`)",
            self.instance, self.instance
        );
        eprintln!(
            "controller: {}, stepping {}, observer {}, sliding mode {}",
            c.kind.name(),
            on_off(c.stepping.enabled),
            on_off(c.observer.enabled),
            on_off(c.robust.enabled)
        );
        if self.demo {
            eprintln!(
                "demo: standing, a 50 N push forward at 3 s and sideways at 8 s, {DEMO_DURATION_S} s (Ctrl-C stops)"
            );
        }
    }
}

/// Wall time the plant gets to open its buses and publish its first truth sample, s.
const PLANT_READY_TIMEOUT_S: f64 = 30.0;

/// Starts the daemons: the plant first, and the hal once the plant is ready (its first truth
/// sample says its buses are open), so a big robot is never given up on by a hal that started
/// too soon.
fn start_daemons(
    setup: &Setup,
    cpu: Option<usize>,
    monitor: &mut Monitor,
) -> anyhow::Result<Daemons> {
    let mut daemons = Daemons::new(&daemons::daemon_dir()?, &setup.run_dir, cpu);
    daemons.spawn("keel-plant", &setup.plant)?;
    let t0 = Instant::now();
    while monitor.last_truth.is_none() {
        monitor.drain()?;
        if let Some((name, st)) = daemons.exited() {
            bail!(
                "{name} exited at start ({st}); its log ends:\n{}",
                daemons.log_tail(name)
            );
        }
        if t0.elapsed().as_secs_f64() > PLANT_READY_TIMEOUT_S {
            bail!("keel-plant was not ready after {PLANT_READY_TIMEOUT_S} s");
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    daemons.spawn("keel-hal", &setup.common)?;
    daemons.spawn("keel-controller", &setup.common)?;
    Ok(daemons)
}

/// Why the monitoring loop ended.
enum End {
    /// The run is decided (duration, fall, lasting fault) or was interrupted.
    Decided,
    /// Something went wrong: the message says what.
    Failed(String),
}

/// Simulated time a run goes on after the controller faulted, s.
const FAULT_SETTLE_S: f64 = 1.5;

/// Watches the run until it is decided, showing a status line on a terminal.
fn watch(
    setup: &Setup,
    args: &SimArgs,
    monitor: &mut Monitor,
    daemons: &mut Daemons,
    events: &mut events::Events,
    started: Instant,
) -> anyhow::Result<End> {
    let wall_limit = Duration::from_secs_f64(setup.duration_s + args.timeout);
    let interactive = !args.json && !args.quiet;
    let mut last_status = Instant::now();
    let mut fault_since: Option<f64> = None;
    loop {
        monitor.drain()?;
        let sim_t = monitor.sim_time_s();
        if let Err(e) = events.run_due(monitor.hal_counters.cycles, sim_t) {
            return Ok(End::Failed(format!("{e:#}")));
        }
        if sim_t >= setup.duration_s - 1e-9 {
            return Ok(End::Decided);
        }
        // A fault decides the run, as a fall does half a second after it. After a fault the
        // controller goes quiet and the hal damps: the robot goes down in well under a second,
        // so the run goes on for FAULT_SETTLE_S to report the fall that follows (or that the
        // robot did not fall), not the moment the fault began.
        if let (Some(te), Some(tr)) = (monitor.last_tel, monitor.last_truth) {
            if te.mode == ipc_types::ControllerMode::Fault as u32 {
                let since = *fault_since.get_or_insert(tr.sim_time_s);
                if tr.sim_time_s >= since + FAULT_SETTLE_S {
                    return Ok(End::Decided);
                }
            } else {
                fault_since = None;
            }
        }
        if let Some(t) = monitor.last_truth
            && t.fell != 0
            && sim_t >= t.fell_at_s + 0.5
        {
            return Ok(End::Decided);
        }
        if keel_daemon::terminate_requested() {
            eprintln!();
            eprintln!("interrupted: stopping the robot");
            return Ok(End::Decided);
        }
        if let Some((name, st)) = daemons.exited() {
            return Ok(End::Failed(format!(
                "{name} exited early ({st}); its log ends:\n{}",
                daemons.log_tail(name)
            )));
        }
        if started.elapsed() > wall_limit {
            return Ok(End::Failed(format!(
                "timed out after {:.0} s of wall time at simulated {sim_t:.2} s",
                started.elapsed().as_secs_f64()
            )));
        }
        if interactive && last_status.elapsed() > Duration::from_millis(250) {
            last_status = Instant::now();
            print_status(monitor);
        }
        std::thread::sleep(Duration::from_millis(2));
    }
}

fn print_status(monitor: &Monitor) {
    if let (Some(tr), Some(te)) = (monitor.last_truth, monitor.last_tel) {
        let p = monitor.points.last().copied();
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

/// Runs `keel sim`. Returns the report (already printed).
pub fn run(args: &SimArgs) -> anyhow::Result<SimReport> {
    keel_daemon::install_termination_handler();
    let setup = Setup::prepare(args)?;
    if !args.quiet {
        setup.announce();
    }
    // Lockstep: the three daemons share one core (see `cpu`); real time: as configured.
    let claimed = args.lockstep.then(|| cpu::claim(args.cpu));
    let cpu = claimed.as_ref().map(|c| c.cpu).or(args.cpu);

    let end = if args.lockstep {
        monitor::RunEnd::Cycle((setup.duration_s * setup.rate_hz).round() as u64)
    } else {
        monitor::RunEnd::Time(setup.duration_s)
    };
    let mut monitor = Monitor::open(
        &setup.instance,
        &setup.robot.geometry,
        setup.duration_s,
        end,
    )?;
    if let Some(p) = &args.trace {
        monitor
            .trace_to(p)
            .with_context(|| format!("creating {}", p.display()))?;
    }
    let mut events = events::Events::new(&setup.instance, setup.events.clone(), args.lockstep)?;
    // Opened before the controller starts: the board then outlives it, with its last state.
    let state_node = ipc_types::services::node(&setup.instance)?;
    let robot_state = ipc_types::services::BoardReader::<ipc_types::RobotState>::open(
        &state_node,
        ipc_types::services::ROBOT_STATE,
    )?;
    let recording = match &args.record {
        Some(p) => Some(crate::record::start_for_sim(
            &setup.instance,
            p,
            &std::fs::read_to_string(setup.run_dir.join("robot.toml"))?,
        )?),
        None => None,
    };
    let started = Instant::now();
    let mut daemons = start_daemons(&setup, cpu, &mut monitor)?;
    let end = watch(
        &setup,
        args,
        &mut monitor,
        &mut daemons,
        &mut events,
        started,
    )?;
    // The last samples of the final period, then the daemons stop, then what they wrote last.
    std::thread::sleep(Duration::from_millis(5));
    monitor.drain()?;
    monitor.end_of_run();
    daemons.stop();
    monitor.drain()?;
    monitor.finish()?;
    let wall_s = started.elapsed().as_secs_f64();
    let recorded = recording.map(|r| r.finish()).transpose();
    ipc_types::ring::remove_rings(&setup.instance);
    // iceoryx2 leaves its node counter behind; every daemon of the instance is gone.
    for f in ipc_types::services::global_mgmt_files(&setup.instance) {
        let _ = std::fs::remove_file(f);
    }
    if !args.json && !args.quiet {
        eprintln!();
    }
    if let End::Failed(f) = end {
        bail!("{f}\n(logs in {})", setup.run_dir.display());
    }
    let mut rep = SimReport::new(&setup, args, &monitor, wall_s, cpu, &robot_state.read())?;
    rep.recording = recorded?;
    if args.quiet {
    } else if args.json {
        println!("{}", serde_json::to_string(&rep)?);
    } else {
        summary::print(&rep);
        if let Some(r) = &rep.recording {
            crate::record::print_summary(r, false)?;
        }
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
            keel_robot::REFERENCE_ROBOT_TOML.to_string(),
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
    // The simulator never drives a real bus: interfaces that exist must be vcans.
    let real: Vec<String> = robot
        .buses
        .iter()
        .filter(|b| !b.interface.starts_with("shm:") && interface_exists(&b.interface))
        .filter_map(|b| keel_hal::bus::link::require_vcan(&b.interface).err())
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
            if !real.is_empty() {
                bail!("--bus socketcan: {}", real.join("; "));
            }
            true
        }
        BusChoice::Auto => all_socketcan && missing.is_empty() && real.is_empty(),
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
    } else if !real.is_empty() && choice == BusChoice::Auto {
        format!("bus: shared-memory CAN emulation ({})", real.join("; "))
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
