//! `keel`: the Keel command line. `keel sim` launches a simulated robot; `keel push-sweep` finds
//! the largest survivable push per direction; `keel teleop` drives a running robot and `keel
//! state` shows what it reports.

mod candump;
mod geometry;
mod report;
mod sim;
mod sweep;
mod teleop;

use clap::{Parser, Subcommand};

/// Keel: real-time balance control for legged robots.
#[derive(Parser, Debug)]
#[command(name = "keel", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Run a simulated robot: plant, hal and controller as child processes.
    Sim(sim::SimArgs),
    /// Check `candump -L` logs of a run against the robot config.
    CandumpCheck(candump::CandumpArgs),
    /// Find the largest push the standing robot survives in each direction, beside the LIPM's
    /// analytic ankle and one-step limits.
    PushSweep(sweep::SweepArgs),
    /// Send a velocity command to a running controller (a `keel sim`, or the robot) until
    /// Ctrl-C or for `--for` seconds, then a stop.
    Teleop(teleop::TeleopArgs),
    /// Print the robot state a running controller publishes.
    State(teleop::StateArgs),
}

fn main() {
    let cli = Cli::parse();
    let result = match &cli.command {
        Cmd::Sim(a) => sim::run(a).map(|_| ()),
        Cmd::CandumpCheck(a) => candump::run(a),
        Cmd::PushSweep(a) => sweep::run(a).map(|_| ()),
        Cmd::Teleop(a) => teleop::run(a),
        Cmd::State(a) => teleop::state(a),
    };
    if let Err(e) = result {
        eprintln!("keel: {e:#}");
        std::process::exit(1);
    }
}
