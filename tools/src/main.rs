//! `keel`: the Keel command line. `keel sim` launches a simulated robot.

mod candump;
mod geometry;
mod report;
mod sim;

use clap::{Parser, Subcommand};

/// Keel: real-time balance control for legged robots.
#[derive(Parser, Debug)]
#[command(version, about)]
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
}

fn main() {
    let cli = Cli::parse();
    let result = match &cli.command {
        Cmd::Sim(a) => sim::run(a).map(|_| ()),
        Cmd::CandumpCheck(a) => candump::run(a),
    };
    if let Err(e) = result {
        eprintln!("keel: {e:#}");
        std::process::exit(1);
    }
}
