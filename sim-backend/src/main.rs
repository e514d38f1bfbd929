//! `keel-plant`: the LIPM biped simulator, answering on the CAN bus as MIT-mode drivers do.

use anyhow::Context;
use clap::Parser;
use ipc_types::process::DaemonArgs;
use keel_plant::disturbance::Scenario;
use keel_plant::run::{PlantOptions, run};

/// Keel plant: a simulated biped behind emulated joint drivers.
#[derive(Parser, Debug)]
#[command(version)]
struct Args {
    #[command(flatten)]
    daemon: DaemonArgs,
    /// Stop simulated time after this many seconds (the drivers keep answering).
    #[arg(long)]
    duration: Option<f64>,
    /// Disturbance scenario (TOML with [[push]] entries).
    #[arg(long)]
    scenario: Option<std::path::PathBuf>,
    /// Log every command frame received to this CSV file.
    #[arg(long)]
    frame_log: Option<std::path::PathBuf>,
}

fn main() -> anyhow::Result<()> {
    ipc_types::process::init_daemon();
    let args = Args::parse();
    let robot = ipc_types::robot::RobotConfig::load(args.daemon.config.as_deref())?;
    // Gaussian pushes draw one sample per control period.
    let period_s = 1.0 / keel_hal::config::HalConfig::from_robot(&robot)?.rate_hz;
    let scenario = match &args.scenario {
        Some(p) => Some(Scenario::load(p, period_s)?),
        None => None,
    };
    let opts = PlantOptions {
        clock: args.daemon.clock(),
        instance: args.daemon.instance,
        duration_s: args.duration,
        scenario,
        frame_log: args.frame_log,
    };
    run(&robot, &opts).context("keel-plant")?;
    Ok(())
}
