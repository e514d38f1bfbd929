//! `keel-hal`: the hardware abstraction layer daemon.

use anyhow::Context;
use clap::Parser;
use ipc_types::process::DaemonArgs;
use keel_hal::run::{RunOptions, run};

/// Keel hal: CAN to the joint drivers, limits and watchdogs.
#[derive(Parser, Debug)]
#[command(version)]
struct Args {
    #[command(flatten)]
    daemon: DaemonArgs,
}

fn main() -> anyhow::Result<()> {
    ipc_types::process::init_daemon();
    let Args { daemon } = Args::parse();
    let robot = ipc_types::robot::RobotConfig::load(daemon.config.as_deref())?;
    let opts = RunOptions {
        clock: daemon.clock(),
        instance: daemon.instance,
    };
    run(&robot, &opts).context("keel-hal")?;
    Ok(())
}
