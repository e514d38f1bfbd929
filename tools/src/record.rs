//! `keel record` and `keel sim --record`: what a running instance publishes, into an MCAP file
//! (JSON messages, JSON schemas; see `channels`), from a thread of its own that reads the
//! published rings and boards. Nothing is added to the daemons' tick paths.

use crate::attach::{self, Attached, parse_duration};
use crate::channels::{self, Batch, McapSink, Sampler, TopicCount, Writer};
use anyhow::Context;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// `keel record` options.
#[derive(Debug, Clone, clap::Args)]
#[command(
    after_help = "Examples:\n  keel record run.mcap                       # until Ctrl-C or the instance stops\n  keel record --instance sim4242 -D 30s run.mcap\n  keel sim --record run.mcap                 # a simulated run, recorded from its start\n  keel plot run.mcap --out plots/"
)]
pub struct RecordArgs {
    /// The MCAP file to write.
    pub out: PathBuf,
    /// Instance to record (default: `default`, or the only one running).
    #[arg(long)]
    pub instance: Option<String>,
    /// Stop after this long (10, 10s, 2m); default: until Ctrl-C or the instance stops.
    #[arg(short = 'D', long, value_parser = parse_duration)]
    pub duration: Option<Duration>,
    /// Robot config (joint names, SocketCAN interfaces); the reference robot when absent.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Leave out the CAN frames (most of a recording's size: about 24 000 frames/s for the
    /// reference robot).
    #[arg(long)]
    pub no_can: bool,
    /// Print one JSON object at the end.
    #[arg(long)]
    pub json: bool,
}

/// What a recording holds.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct RecordSummary {
    /// The file.
    pub path: String,
    /// Messages per topic (and what the recorder lost or skipped).
    pub topics: BTreeMap<String, TopicCount>,
}

/// A recording running in its own thread.
pub struct Recording {
    stop: Arc<AtomicBool>,
    handle: std::thread::JoinHandle<anyhow::Result<RecordSummary>>,
}

/// What to record.
#[derive(Debug, Clone)]
pub struct RecordPlan {
    /// The instance.
    pub instance: String,
    /// The file.
    pub path: PathBuf,
    /// The robot config's text (attached to the file as `robot.toml`).
    pub robot_text: String,
    /// The truth ring is expected (simulation), even before it exists.
    pub expect_truth: bool,
    /// Emulated buses to read; `None`: those found on disk.
    pub shm_buses: Option<Vec<String>>,
    /// Record SocketCAN interfaces too.
    pub socketcan: bool,
}

impl Recording {
    /// Starts recording; returns once every reader is open (so a `keel sim` that starts its
    /// daemons afterwards misses nothing).
    pub fn start(plan: RecordPlan) -> anyhow::Result<Self> {
        let stop = Arc::new(AtomicBool::new(false));
        let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<(), String>>();
        let s = stop.clone();
        let handle = std::thread::Builder::new()
            .name("keel-record".into())
            .spawn(move || record_thread(plan, &s, ready_tx))?;
        match ready_rx.recv() {
            Ok(Ok(())) => Ok(Self { stop, handle }),
            Ok(Err(e)) => {
                let _ = handle.join();
                anyhow::bail!("{e}")
            }
            Err(_) => match handle.join() {
                Ok(Err(e)) => Err(e),
                _ => anyhow::bail!("the recorder thread ended at start"),
            },
        }
    }

    /// Whether the recorder thread has ended (an error).
    pub fn is_finished(&self) -> bool {
        self.handle.is_finished()
    }

    /// Takes what is left, writes the summary and closes the file.
    pub fn finish(self) -> anyhow::Result<RecordSummary> {
        self.stop.store(true, Ordering::SeqCst);
        self.handle
            .join()
            .map_err(|_| anyhow::anyhow!("the recorder thread panicked"))?
    }
}

/// SCHED_FIFO priority of the recorder's sampling thread (below every daemon's).
pub const SAMPLER_PRIORITY: i32 = 10;

/// The recorder: this thread samples the instance (plain copies, every 100 µs when idle), a second
/// one serialises and writes, so a slow disk or a burst of JSON never makes the sampling fall a
/// ring behind or miss board values.
fn record_thread(
    plan: RecordPlan,
    stop: &AtomicBool,
    ready: std::sync::mpsc::Sender<Result<(), String>>,
) -> anyhow::Result<RecordSummary> {
    let setup = || -> anyhow::Result<(Sampler, Writer<McapSink>)> {
        let robot = keel_robot::RobotConfig::from_toml(&plan.robot_text, "<recorded robot>")?;
        let att = Attached::open(&plan.instance, plan.expect_truth, plan.shm_buses.clone())?;
        let mut sink = McapSink::create(&plan.path)?;
        sink.attach("robot.toml", "application/toml", plan.robot_text.as_bytes())?;
        let socketcan = if plan.socketcan {
            channels::socketcan_buses(&robot)
        } else {
            Vec::new()
        };
        let (sampler, buses) = Sampler::new(att, &socketcan)?;
        Ok((
            sampler,
            Writer::new(sink, channels::joint_names(&robot), buses),
        ))
    };
    let (mut sampler, mut writer) = match setup() {
        Ok(c) => c,
        Err(e) => {
            let _ = ready.send(Err(format!("{e:#}")));
            return Err(e);
        }
    };
    let (tx, rx) = std::sync::mpsc::channel::<Batch>();
    let write = std::thread::Builder::new()
        .name("keel-record-write".into())
        .spawn(move || -> anyhow::Result<Writer<McapSink>> {
            while let Ok(b) = rx.recv() {
                writer.write(b)?;
            }
            Ok(writer)
        })?;
    let _ = ready.send(Ok(()));
    // The sampler's short sleeps should be short (no timer slack), and ordinary load on the
    // machine should not hold it off for the few milliseconds a bus ring lasts in lockstep:
    // SCHED_FIFO 10, far below the daemons' 75 and 80, so it never delays a tick.
    // SAFETY: prctl on the calling thread.
    unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, 1) };
    let _rt = keel_daemon::apply_realtime(
        "keel record (sampler)",
        &keel_daemon::RealtimeConfig {
            fifo_priority: SAMPLER_PRIORITY,
            lock_memory: false,
            cpu: None,
            ..Default::default()
        },
    );
    let mut batch = Batch::default();
    let mut last_send = Instant::now();
    loop {
        let stopping = stop.load(Ordering::SeqCst);
        let n = sampler.sample(&mut batch);
        if (batch.len() >= 4096 || last_send.elapsed() > Duration::from_millis(20) || stopping)
            && tx.send(std::mem::take(&mut batch)).is_err()
        {
            break; // the writer failed: its error comes with the join below
        }
        if last_send.elapsed() > Duration::from_millis(20) {
            last_send = Instant::now();
        }
        if stopping {
            break;
        }
        if n == 0 {
            std::thread::sleep(Duration::from_micros(100));
        }
    }
    drop(tx);
    let writer = write
        .join()
        .map_err(|_| anyhow::anyhow!("the MCAP writer thread panicked"))??;
    let topics = writer.counts.clone();
    let mut meta = BTreeMap::new();
    meta.insert("instance".to_string(), plan.instance.clone());
    for (t, n) in &topics {
        meta.insert(format!("{t}:messages"), n.messages.to_string());
        meta.insert(format!("{t}:lost"), n.lost.to_string());
        meta.insert(format!("{t}:skipped"), n.skipped.to_string());
    }
    let mut sink = writer.into_sink();
    sink.metadata("keel.recording", meta)?;
    sink.finish()?;
    Ok(RecordSummary {
        path: plan.path.display().to_string(),
        topics,
    })
}

/// Runs `keel record`.
pub fn run(a: &RecordArgs) -> anyhow::Result<()> {
    keel_daemon::install_termination_handler();
    let instance = attach::resolve_instance(a.instance.as_deref())?;
    attach::wait_live(&instance, Duration::from_secs(5))?;
    let (robot_text, _) = crate::sim::robot_config_text(a.config.as_deref())?;
    let rec = Recording::start(RecordPlan {
        instance: instance.clone(),
        path: a.out.clone(),
        robot_text,
        expect_truth: false,
        shm_buses: a.no_can.then(Vec::new),
        socketcan: !a.no_can,
    })?;
    if !a.json {
        eprintln!(
            "keel record: instance {instance} → {} (Ctrl-C stops)",
            a.out.display()
        );
    }
    let t0 = Instant::now();
    let mut hal = attach::Stream::<ipc_types::HalTelemetry>::open(
        &instance,
        ipc_types::services::HAL_TELEMETRY_RING,
        ipc_types::services::STREAM_CAPACITY,
        false,
    )?;
    let mut last_seen = Instant::now();
    loop {
        std::thread::sleep(Duration::from_millis(50));
        let mut any = false;
        hal.drain(|_| any = true);
        if any {
            last_seen = Instant::now();
        }
        if keel_daemon::terminate_requested()
            || a.duration.is_some_and(|d| t0.elapsed() >= d)
            || rec.is_finished()
        {
            break;
        }
        if last_seen.elapsed() > Duration::from_secs(2) {
            if !a.json {
                eprintln!("keel record: the instance stopped publishing");
            }
            break;
        }
    }
    let summary = rec.finish()?;
    print_summary(&summary, a.json)
}

/// Prints a summary (JSON or lines).
pub fn print_summary(s: &RecordSummary, json: bool) -> anyhow::Result<()> {
    if json {
        println!("{}", serde_json::to_string(s)?);
        return Ok(());
    }
    eprintln!("recorded {}:", s.path);
    for (t, n) in &s.topics {
        eprintln!(
            "  {t:<32} {:>8} messages{}{}",
            n.messages,
            if n.lost > 0 {
                format!(", {} lost", n.lost)
            } else {
                String::new()
            },
            if n.skipped > 0 {
                format!(", {} board values not seen", n.skipped)
            } else {
                String::new()
            }
        );
    }
    Ok(())
}

/// The plan of `keel sim --record`.
pub fn sim_plan(instance: &str, path: &Path, robot_text: &str, shm: Vec<String>) -> RecordPlan {
    RecordPlan {
        instance: instance.to_string(),
        path: path.to_path_buf(),
        robot_text: robot_text.to_string(),
        expect_truth: true,
        shm_buses: Some(shm),
        socketcan: true,
    }
}

/// Context for errors of a recording.
pub fn context(path: &Path) -> String {
    format!("recording {}", path.display())
}

/// Used by `keel sim`: starts the recorder before the daemons.
pub fn start_for_sim(instance: &str, path: &Path, robot_text: &str) -> anyhow::Result<Recording> {
    let robot = keel_robot::RobotConfig::from_toml(robot_text, "<effective robot config>")?;
    Recording::start(sim_plan(
        instance,
        path,
        robot_text,
        channels::shm_bus_names(&robot),
    ))
    .with_context(|| context(path))
}
