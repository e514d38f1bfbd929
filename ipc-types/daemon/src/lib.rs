//! What every Keel daemon (`keel-hal`, `keel-controller`, `keel-plant`) shares: one start-up
//! ([`run_daemon`]: logging, the termination signals, the common arguments, the robot config),
//! the pacing ([`Clock`]), and the real-time set-up of a tick thread ([`apply_realtime`]).
#![deny(missing_docs)]

pub mod supervisor;

use anyhow::Context;
use clap::{CommandFactory, FromArgMatches, Parser};
use keel_robot::RobotConfig;

use std::sync::atomic::{AtomicBool, Ordering};

static TERMINATE: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    TERMINATE.store(true, Ordering::SeqCst);
}

/// Installs SIGINT and SIGTERM handlers that set a flag read by [`terminate_requested`].
pub fn install_termination_handler() {
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        let mut sa: libc::sigaction = std::mem::zeroed();
        sa.sa_sigaction = on_signal as *const () as usize;
        libc::sigemptyset(&mut sa.sa_mask);
        libc::sigaction(libc::SIGINT, &sa, std::ptr::null_mut());
        libc::sigaction(libc::SIGTERM, &sa, std::ptr::null_mut());
    }
}

/// True once SIGINT or SIGTERM arrived. allocates: no, blocks: no.
pub fn terminate_requested() -> bool {
    TERMINATE.load(Ordering::Relaxed)
}

/// Real-time settings of a daemon, from its config section.
#[derive(Debug, Clone, Default, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RealtimeConfig {
    /// SCHED_FIFO priority (1..=99); 0 keeps the default scheduler.
    pub fifo_priority: i32,
    /// Lock all current and future pages in memory (`mlockall`).
    pub lock_memory: bool,
    /// CPU core to pin the tick thread to; none when absent.
    pub cpu: Option<usize>,
    /// Refuse to run without SCHED_FIFO and locked memory (a real robot: default false here,
    /// true in `config/robot-example.toml`; off in the embedded simulated robot).
    pub required: bool,
}

/// `required = true` and the real-time settings were not all granted.
#[derive(Debug, thiserror::Error)]
#[error(
    "{process}: real-time settings required ([*.realtime] required = true) but not granted: {missing}; run as root or with CAP_SYS_NICE and CAP_IPC_LOCK (the systemd units grant them), or set LimitRTPRIO/LimitMEMLOCK"
)]
pub struct RealtimeError {
    /// The process.
    pub process: String,
    /// What was refused.
    pub missing: String,
}

/// What [`apply_realtime`] managed to do; each refusal is also logged as a warning.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RealtimeReport {
    /// SCHED_FIFO in force.
    pub fifo: bool,
    /// Memory locked.
    pub memory_locked: bool,
    /// Pinned to this core.
    pub pinned: Option<usize>,
}

impl RealtimeReport {
    /// Ok unless `rt.required` and SCHED_FIFO or locked memory were asked for and refused
    /// (or not asked for at all: a required real-time daemon must ask for both).
    pub fn check(&self, process: &str, rt: &RealtimeConfig) -> Result<(), RealtimeError> {
        if !rt.required {
            return Ok(());
        }
        let mut missing = Vec::new();
        if !self.fifo {
            missing.push(if rt.fifo_priority > 0 {
                format!("SCHED_FIFO priority {}", rt.fifo_priority)
            } else {
                "SCHED_FIFO (fifo_priority = 0)".to_string()
            });
        }
        if !self.memory_locked {
            missing.push(if rt.lock_memory {
                "locked memory".to_string()
            } else {
                "locked memory (lock_memory = false)".to_string()
            });
        }
        if missing.is_empty() {
            Ok(())
        } else {
            Err(RealtimeError {
                process: process.to_string(),
                missing: missing.join(", "),
            })
        }
    }

    /// The one start-up line saying what the process got.
    pub fn summary(&self, rt: &RealtimeConfig) -> String {
        let fifo = match (rt.fifo_priority > 0, self.fifo) {
            (false, _) => "default scheduler (not asked for SCHED_FIFO)".to_string(),
            (true, true) => format!("SCHED_FIFO priority {}", rt.fifo_priority.clamp(1, 99)),
            (true, false) => format!(
                "default scheduler (SCHED_FIFO {} refused)",
                rt.fifo_priority
            ),
        };
        let memory = match (rt.lock_memory, self.memory_locked) {
            (false, _) => "memory not locked (not asked)",
            (true, true) => "memory locked",
            (true, false) => "memory NOT locked (refused)",
        };
        let cpu = match (rt.cpu, self.pinned) {
            (None, _) => "not pinned".to_string(),
            (Some(c), Some(_)) => format!("pinned to CPU {c}"),
            (Some(c), None) => format!("NOT pinned to CPU {c} (refused)"),
        };
        format!(
            "{fifo}, {memory}, {cpu}{}",
            if rt.required { "; required" } else { "" }
        )
    }
}

/// Applies SCHED_FIFO, mlockall and CPU pinning to the calling thread where permitted, with a
/// clear warning where not (containers and CI usually refuse SCHED_FIFO).
pub fn apply_realtime(process: &str, rt: &RealtimeConfig) -> RealtimeReport {
    let mut report = RealtimeReport::default();
    if rt.lock_memory {
        // SAFETY: plain syscall.
        if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } == 0 {
            report.memory_locked = true;
        } else {
            tracing::warn!(
                "{process}: mlockall refused ({}); pages may fault on the tick path",
                std::io::Error::last_os_error()
            );
        }
    }
    if let Some(cpu) = rt.cpu {
        let ids = core_affinity::get_core_ids().unwrap_or_default();
        match ids.into_iter().find(|c| c.id == cpu) {
            Some(core) if core_affinity::set_for_current(core) => report.pinned = Some(cpu),
            _ => {
                tracing::warn!("{process}: cannot pin to CPU {cpu} (not present or not permitted)")
            }
        }
    }
    if rt.fifo_priority > 0 {
        let param = libc::sched_param {
            sched_priority: rt.fifo_priority.clamp(1, 99),
        };
        // SAFETY: plain syscall on the calling thread.
        if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } == 0 {
            report.fifo = true;
        } else {
            tracing::warn!(
                "{process}: SCHED_FIFO priority {} refused ({}); running with the default scheduler",
                rt.fifo_priority,
                std::io::Error::last_os_error()
            );
        }
    }
    tracing::info!("{process}: real-time: {}", report.summary(rt));
    report
}

/// Sleeps until the absolute `CLOCK_MONOTONIC` time `deadline_ns`. allocates: no.
pub fn sleep_until(deadline_ns: u64) {
    let ts = libc::timespec {
        tv_sec: (deadline_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (deadline_ns % 1_000_000_000) as libc::c_long,
    };
    // SAFETY: valid timespec; EINTR simply returns early and the caller re-checks its deadline.
    unsafe {
        libc::clock_nanosleep(
            libc::CLOCK_MONOTONIC,
            libc::TIMER_ABSTIME,
            &ts,
            std::ptr::null_mut(),
        );
    }
}

/// How a daemon is paced.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Clock {
    /// Wall clock: fixed-rate deadlines, watchdogs count real periods.
    RealTime,
    /// Lockstep with the simulator: simulated time advances one period per complete command
    /// set; the controller ticks per joint-state sample, and wall-clock waits only guard
    /// against a dead peer.
    Lockstep,
}

/// The command-line arguments every Keel daemon takes.
#[derive(Debug, Clone, clap::Args)]
pub struct DaemonArgs {
    /// Robot config (TOML); the embedded reference robot when absent.
    #[arg(long)]
    pub config: Option<std::path::PathBuf>,
    /// Shared-memory instance, to run several robots side by side.
    #[arg(long, default_value = ipc_types::services::DEFAULT_INSTANCE)]
    pub instance: String,
    /// Lockstep with the simulator instead of the wall clock.
    #[arg(long)]
    pub lockstep: bool,
    /// Write this program's man page and shell completions under DIR (`man/`, `completions/`)
    /// and exit: the packaging script's use.
    #[arg(long, hide = true, value_name = "DIR")]
    pub write_assets: Option<std::path::PathBuf>,
}

/// Writes `command`'s man page to `dir/man/<name>.1` (one more per subcommand,
/// `<name>-<sub>.1`) and its completions to `dir/completions/bash/<name>`,
/// `dir/completions/zsh/_<name>` and `dir/completions/fish/<name>.fish`, the names the shells
/// look for.
pub fn write_assets(mut command: clap::Command, dir: &std::path::Path) -> std::io::Result<()> {
    let name = command.get_name().to_string();
    std::fs::create_dir_all(dir.join("man"))?;
    command.build();
    let mut page = Vec::new();
    clap_mangen::Man::new(command.clone()).render(&mut page)?;
    std::fs::write(dir.join("man").join(format!("{name}.1")), page)?;
    for sub in command
        .get_subcommands()
        .filter(|s| !s.is_hide_set() && s.get_name() != "help")
    {
        let full = format!("{name}-{}", sub.get_name());
        let mut page = Vec::new();
        clap_mangen::Man::new(sub.clone())
            .title(full.clone())
            .render(&mut page)?;
        std::fs::write(dir.join("man").join(format!("{full}.1")), page)?;
    }
    use clap_complete::Shell;
    for (shell, sub, file) in [
        (Shell::Bash, "bash", name.clone()),
        (Shell::Zsh, "zsh", format!("_{name}")),
        (Shell::Fish, "fish", format!("{name}.fish")),
    ] {
        let mut out = Vec::new();
        clap_complete::generate(shell, &mut command, &name, &mut out);
        let d = dir.join("completions").join(sub);
        std::fs::create_dir_all(&d)?;
        std::fs::write(d.join(file), out)?;
    }
    Ok(())
}

impl DaemonArgs {
    /// The pacing these arguments ask for.
    pub fn clock(&self) -> Clock {
        if self.lockstep {
            Clock::Lockstep
        } else {
            Clock::RealTime
        }
    }
}

/// Daemon start-up common to all: logging to stderr (`RUST_LOG`, default info) and the
/// termination-signal handler.
pub fn init_daemon() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        // Colour only for a person at a terminal: journald and log files get plain text.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    install_termination_handler();
}

/// What a daemon's loop needs to know from its command line, besides the robot.
#[derive(Debug, Clone)]
pub struct Options {
    /// Shared-memory instance.
    pub instance: String,
    /// Pacing.
    pub clock: Clock,
}

/// A daemon's command line: the common arguments and the daemon's own (`A`).
#[derive(Parser, Debug)]
#[command(version)]
struct Cli<A: clap::Args> {
    #[command(flatten)]
    daemon: DaemonArgs,
    #[command(flatten)]
    own: A,
}

/// The start-up every daemon shares: parses the command line (the common [`DaemonArgs`] plus the
/// daemon's own `A`), sets up logging and the termination handler, loads the robot config, and
/// runs `run`; errors come back with the daemon's name in front. `name` and `about` are what
/// `--help` and `--version` say.
pub fn run_daemon<A: clap::Args + std::fmt::Debug>(
    name: &'static str,
    about: &'static str,
    run: impl FnOnce(&RobotConfig, Options, A) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    let command = Cli::<A>::command().name(name).bin_name(name).about(about);
    let cli =
        Cli::<A>::from_arg_matches(&command.clone().get_matches()).unwrap_or_else(|e| e.exit());
    if let Some(dir) = &cli.daemon.write_assets {
        write_assets(command, dir).with_context(|| format!("writing {}", dir.display()))?;
        return Ok(());
    }
    init_daemon();
    let robot = RobotConfig::load(cli.daemon.config.as_deref())?;
    // A predecessor killed with SIGKILL leaves its iceoryx2 ports registered: remove them, so
    // that this process can take its place while its peers keep running.
    match ipc_types::services::clean_dead_nodes(&cli.daemon.instance) {
        Ok(d) if d.removed + d.failed > 0 => tracing::warn!(
            "{name}: removed the stale shared-memory resources of {} dead iceoryx2 node(s) (a Keel process that was killed){}",
            d.removed,
            if d.failed > 0 {
                format!("; {} could not be removed (another user's?)", d.failed)
            } else {
                String::new()
            }
        ),
        Ok(_) => {}
        Err(e) => tracing::warn!("{name}: cannot look for dead Keel processes: {e}"),
    }
    let opts = Options {
        clock: cli.daemon.clock(),
        instance: cli.daemon.instance,
    };
    run(&robot, opts, cli.own).context(name)
}

/// A daemon with no arguments of its own.
#[derive(clap::Args, Debug, Clone, Copy)]
pub struct NoArgs {}
