//! `keel-hal`: the hardware abstraction layer daemon.

use anyhow::Context;
use clap::Parser;
use keel_hal::run::{Clock, RunOptions, run};

/// Keel hal: CAN to the joint drivers, limits and watchdogs.
#[derive(Parser, Debug)]
#[command(version)]
struct Args {
    /// Robot config (TOML); the embedded reference robot when absent.
    #[arg(long)]
    config: Option<std::path::PathBuf>,
    /// Shared-memory instance, to run several robots side by side.
    #[arg(long, default_value = ipc_types::services::DEFAULT_INSTANCE)]
    instance: String,
    /// Lockstep with a simulator instead of wall-clock watchdog periods.
    #[arg(long)]
    lockstep: bool,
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
    let opts = RunOptions {
        instance: args.instance,
        clock: if args.lockstep {
            Clock::Lockstep
        } else {
            Clock::RealTime
        },
    };
    run(&robot, &opts).context("keel-hal")?;
    Ok(())
}
