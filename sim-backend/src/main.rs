//! `keel-plant`: the LIPM biped simulator, answering on the CAN bus as MIT-mode drivers do.

use anyhow::Context;
use clap::Parser;
use keel_plant::disturbance::Scenario;
use keel_plant::run::{Clock, PlantOptions, run};

/// Keel plant: a simulated biped behind emulated joint drivers.
#[derive(Parser, Debug)]
#[command(version)]
struct Args {
    /// Robot config (TOML); the embedded reference robot when absent.
    #[arg(long)]
    config: Option<std::path::PathBuf>,
    /// Shared-memory instance, to run several robots side by side.
    #[arg(long, default_value = ipc_types::services::DEFAULT_INSTANCE)]
    instance: String,
    /// Advance one period per complete command set instead of with the wall clock.
    #[arg(long)]
    lockstep: bool,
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
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    ipc_types::process::install_termination_handler();
    let args = Args::parse();
    let robot = ipc_types::robot::RobotConfig::load(args.config.as_deref())?;
    // Gaussian pushes draw one sample per control period.
    let period_s = 1.0 / keel_hal::config::HalConfig::from_robot(&robot)?.rate_hz;
    let scenario = match &args.scenario {
        Some(p) => Some(Scenario::load(p, period_s)?),
        None => None,
    };
    let opts = PlantOptions {
        instance: args.instance,
        clock: if args.lockstep {
            Clock::Lockstep
        } else {
            Clock::RealTime
        },
        duration_s: args.duration,
        scenario,
        frame_log: args.frame_log,
    };
    run(&robot, &opts).context("keel-plant")?;
    Ok(())
}
