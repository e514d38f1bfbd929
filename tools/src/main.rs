//! `keel`: the Keel command line. `keel sim` launches a simulated robot; `keel push-sweep` finds
//! the largest survivable push per direction; `keel teleop` drives a running robot and `keel
//! state` shows what it reports; `keel jitter`, `keel latency`, `keel stat`, `keel record`,
//! `keel foxglove` and `keel plot` measure and show what the loop does (docs/tools.md); `keel
//! doctor` checks a robot computer (docs/deploy.md).

mod attach;
mod candump;
mod channels;
mod doctor;
mod foxglove;
mod geometry;
mod jitter;
mod latency;
mod plot;
mod rawcan;
mod record;
mod report;
mod sim;
mod stat;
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
    /// Measure wake-up jitter with the daemons' own real-time set-up and sleep (the cyclictest
    /// of Keel), optionally beside cyclictest.
    Jitter(jitter::JitterArgs),
    /// Round trips through Keel's transports beside raw references, or end to end on a running
    /// system.
    Latency(latency::LatencyArgs),
    /// The echo side of `keel latency` (started by it).
    #[command(hide = true)]
    LatencyEcho(latency::EchoArgs),
    /// A live view of a running robot or simulation.
    Stat(stat::StatArgs),
    /// Record a running robot or simulation into an MCAP file.
    Record(record::RecordArgs),
    /// Serve a running robot or simulation over the Foxglove WebSocket protocol.
    Foxglove(foxglove::FoxgloveArgs),
    /// PNG plots of an MCAP recording.
    Plot(plot::PlotArgs),
    /// Write keel's man pages and shell completions under DIR (the packaging script's use).
    #[command(hide = true)]
    WriteAssets {
        /// Output directory (`man/`, `completions/`).
        dir: std::path::PathBuf,
    },
    /// Check this computer for real-time readiness (kernel, CPUs, limits, CAN, shared memory,
    /// time sync) and say what to fix.
    Doctor(doctor::DoctorArgs),
}

fn main() {
    let cli = Cli::parse();
    let result = match &cli.command {
        Cmd::Sim(a) => sim::run(a).map(|_| ()),
        Cmd::CandumpCheck(a) => candump::run(a),
        Cmd::PushSweep(a) => sweep::run(a).map(|_| ()),
        Cmd::Teleop(a) => teleop::run(a),
        Cmd::State(a) => teleop::state(a),
        Cmd::Jitter(a) => jitter::run(a),
        Cmd::Latency(a) => latency::run(a),
        Cmd::LatencyEcho(a) => latency::echo(a),
        Cmd::Stat(a) => stat::run(a),
        Cmd::Record(a) => record::run(a),
        Cmd::Foxglove(a) => foxglove::run(a),
        Cmd::Plot(a) => plot::run(a),
        Cmd::Doctor(a) => doctor::run(a),
        Cmd::WriteAssets { dir } => {
            use clap::CommandFactory;
            keel_daemon::write_assets(Cli::command(), dir).map_err(anyhow::Error::from)
        }
    };
    if let Err(e) = result {
        eprintln!("keel: {e:#}");
        std::process::exit(1);
    }
}
