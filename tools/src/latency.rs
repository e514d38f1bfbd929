//! `keel latency`: round trips through Keel's real transports, each beside a raw reference in
//! the same run, between two processes (this one and an echo child, `keel latency-echo`):
//!
//! 1. the controller ↔ hal leg as the daemons use it (`ipc_types::services`: a blackboard entry
//!    written, an event notified, the peer woken in `ppoll` by `wait_until`), against a raw
//!    iceoryx2 ping-pong (publish-subscribe and an event, `Listener::timed_wait`);
//! 2. a CAN request and reply through the hal's bus back-end (`keel_hal::bus::AnyBus`): on a
//!    vcan interface against a raw SocketCAN socket, on the shared-memory bus otherwise;
//! 3. with `--attach`, end to end on a running system from the timestamps the hal records in
//!    `HalTelemetry`: joint reply in → state published → command computed → frames on the wire.
//!
//! Round trips are paced at `--interval` on absolute deadlines, as the loops are, so each one
//! includes waking a sleeping process (docs/tools.md).

use crate::attach::{self, parse_duration};
use anyhow::{Context, bail};
use ipc_types::services as svc;
use ipc_types::timing::{TimingHistogram, bin_lower_us, bin_upper_us};
use ipc_types::{Header, JointCommandSample, JointStateSample};
use keel_daemon::RealtimeConfig;
use keel_hal::bus::{AnyBus, CanBus};
use keel_hal::frame::CanFrame;
use serde::Serialize;
use std::collections::HashMap;
use std::os::unix::process::CommandExt;
use std::time::Duration;

/// `keel latency` options.
#[derive(Debug, Clone, clap::Args)]
#[command(
    after_help = "Examples:\n  keel latency                          # both transports, 2000 round trips each\n  keel latency --count 10000 --json\n  keel latency --bus vcan0              # CAN over vcan0 beside raw SocketCAN (scripts/vcan-vm)\n  keel latency --attach -D 10s          # end to end on a running `keel sim` or robot"
)]
pub struct LatencyArgs {
    /// Round trips per transport.
    #[arg(long, default_value_t = 2000)]
    pub count: usize,
    /// Time between round trips, µs (absolute deadlines, as the loops pace themselves).
    #[arg(long, default_value_t = 1000)]
    pub interval: u64,
    /// SCHED_FIFO priority of the pinging side (the controller's, 75); the echo side runs at
    /// `--echo-priority` (the hal's, 80). 0: the default scheduler.
    #[arg(short = 'p', long, default_value_t = 75)]
    pub priority: i32,
    /// SCHED_FIFO priority of the echoing side.
    #[arg(long, default_value_t = 80)]
    pub echo_priority: i32,
    /// CAN interface for the bus round trip: a SocketCAN interface (`vcan0`), or `shm` for the
    /// shared-memory bus. Default: `vcan0` when it exists, `shm` otherwise.
    #[arg(long)]
    pub bus: Option<String>,
    /// Measure end to end on a running instance instead, from its hal's timestamps.
    #[arg(long)]
    pub attach: bool,
    /// Instance to attach to (default: `default`, or the only one running).
    #[arg(long)]
    pub instance: Option<String>,
    /// How long to watch with `--attach`: 10, 10s, 500ms, 2m.
    #[arg(short = 'D', long, value_parser = parse_duration, default_value = "5s")]
    pub duration: Duration,
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
}

/// The hidden echo side (`keel latency-echo`), started by `keel latency`.
#[derive(Debug, Clone, clap::Args)]
pub struct EchoArgs {
    /// `keel`, `iceoryx`, `bus` or `rawcan`.
    #[arg(long)]
    pub mode: String,
    /// Instance of the services.
    #[arg(long)]
    pub instance: String,
    /// Interface for `bus` and `rawcan`.
    #[arg(long, default_value = "shm")]
    pub bus: String,
    /// Round trips to answer before exiting.
    #[arg(long)]
    pub count: usize,
    /// SCHED_FIFO priority.
    #[arg(long, default_value_t = 0)]
    pub priority: i32,
}

/// Percentiles and histogram of one set of round trips, µs.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Measured {
    /// Round trips measured (a lost one is not counted here).
    pub samples: u64,
    /// Round trips that got no answer within 100 ms.
    pub lost: u64,
    /// Median, µs.
    pub p50_us: f64,
    /// 99th percentile, µs.
    pub p99_us: f64,
    /// Largest, µs.
    pub max_us: f64,
    /// Non-empty bins of the histogram (the daemons' bins): `[lower µs, upper µs, count]`.
    pub histogram: Vec<(u64, u64, u32)>,
}

fn measured(lat_ns: &[u64], lost: u64) -> Measured {
    let mut v = lat_ns.to_vec();
    v.sort_unstable();
    let q = |p: f64| {
        if v.is_empty() {
            return 0.0;
        }
        let rank = ((p * v.len() as f64).ceil() as usize).clamp(1, v.len());
        v[rank - 1] as f64 / 1e3
    };
    let mut h = TimingHistogram::default();
    for x in &v {
        h.record(*x);
    }
    Measured {
        samples: v.len() as u64,
        lost,
        p50_us: q(0.5),
        p99_us: q(0.99),
        max_us: v.last().map_or(0.0, |x| *x as f64 / 1e3),
        histogram: bins(&h),
    }
}

/// The non-empty bins of a histogram.
pub fn bins(h: &TimingHistogram) -> Vec<(u64, u64, u32)> {
    h.bins
        .iter()
        .enumerate()
        .filter(|(_, n)| **n > 0)
        .map(|(b, n)| {
            (
                bin_lower_us(b),
                bin_upper_us(b).min(u64::from(u32::MAX)),
                *n,
            )
        })
        .collect()
}

/// One transport beside its reference.
#[derive(Debug, Clone, Serialize)]
pub struct Comparison {
    /// What Keel uses.
    pub transport: String,
    /// Keel's round trips.
    pub keel: Measured,
    /// The raw reference.
    pub reference_name: Option<String>,
    /// The reference's round trips (`None` when there is none here: `reference_note` says why).
    pub reference: Option<Measured>,
    /// Why there is no reference.
    pub reference_note: Option<String>,
    /// Keel's p99 over the reference's.
    pub p99_ratio: Option<f64>,
}

/// The end-to-end figures of a running system.
#[derive(Debug, Clone, Serialize)]
pub struct EndToEnd {
    /// The instance watched.
    pub instance: String,
    /// Cycles whose chain was complete.
    pub chains: u64,
    /// Joint reply in → joint state published (hal).
    pub reply_to_state: Measured,
    /// Joint state published → command computed and published (controller, incl. its wake-up).
    pub state_to_command: Measured,
    /// Command published → the hal's frames on the wire.
    pub command_to_frames: Measured,
    /// The whole chain: joint reply in → the frames of the command computed from it sent.
    pub reply_to_frames: Measured,
    /// The daemons' own cumulative histograms (newest of each), `source/metric` → figures.
    pub self_timing: Vec<SelfTiming>,
}

/// One of the daemons' published histograms, summarised.
#[derive(Debug, Clone, Serialize)]
pub struct SelfTiming {
    /// `hal` or `controller`.
    pub source: &'static str,
    /// Metric name.
    pub metric: &'static str,
    /// Values recorded since the daemon started.
    pub count: u64,
    /// Median (upper edge of its bin), µs.
    pub p50_us: Option<f64>,
    /// 99th percentile (upper edge of its bin), µs.
    pub p99_us: Option<f64>,
    /// Largest, µs.
    pub max_us: f64,
}

/// The JSON report.
#[derive(Debug, Clone, Serialize)]
pub struct LatencyReport {
    /// Round trips per transport.
    pub count: usize,
    /// Pacing, µs.
    pub interval_us: u64,
    /// Priorities (ping, echo).
    pub priorities: [i32; 2],
    /// The transports.
    pub transports: Vec<Comparison>,
    /// With `--attach`.
    pub end_to_end: Option<EndToEnd>,
}

/// Runs `keel latency`.
pub fn run(a: &LatencyArgs) -> anyhow::Result<()> {
    if a.attach {
        let instance = attach::resolve_instance(a.instance.as_deref())?;
        attach::wait_live(&instance, Duration::from_secs(5))?;
        let e2e = end_to_end(&instance, a.duration)?;
        let report = LatencyReport {
            count: 0,
            interval_us: 0,
            priorities: [0, 0],
            transports: Vec::new(),
            end_to_end: Some(e2e),
        };
        return print(a, &report);
    }
    if a.count == 0 {
        bail!("--count must be at least 1");
    }
    let _rt = keel_daemon::apply_realtime(
        "keel latency",
        &RealtimeConfig {
            fifo_priority: a.priority,
            lock_memory: false,
            cpu: None,
            ..Default::default()
        },
    );
    let bus = a.bus.clone().unwrap_or_else(|| {
        if crate::rawcan::interface_exists("vcan0") {
            "vcan0".into()
        } else {
            "shm".into()
        }
    });
    let mut transports = Vec::new();
    let keel = ping(a, "keel", &bus)?;
    let raw = ping(a, "iceoryx", &bus)?;
    transports.push(compare(
        "controller ↔ hal leg: blackboard + event, ppoll wait (ipc_types::services)",
        keel,
        Some((
            "raw iceoryx2: publish-subscribe + event, Listener::timed_wait",
            raw,
        )),
        None,
    ));
    let can = ping(a, "bus", &bus)?;
    let (reference, note) = if bus == "shm" {
        (
            None,
            Some(
                "no vcan interface here (this kernel has no CAN): the shared-memory bus has no raw \
                 kernel reference; run `scripts/vcan-vm -- keel latency --bus vcan0`"
                    .to_string(),
            ),
        )
    } else {
        (
            Some((
                "raw SocketCAN socket (libc socket/write/read)",
                ping(a, "rawcan", &bus)?,
            )),
            None,
        )
    };
    transports.push(compare(
        &format!(
            "CAN request/reply through keel_hal::bus on {}",
            if bus == "shm" {
                "the shared-memory bus".to_string()
            } else {
                bus.clone()
            }
        ),
        can,
        reference,
        note,
    ));
    let report = LatencyReport {
        count: a.count,
        interval_us: a.interval,
        priorities: [a.priority, a.echo_priority],
        transports,
        end_to_end: None,
    };
    print(a, &report)
}

fn compare(
    transport: &str,
    keel: Measured,
    reference: Option<(&str, Measured)>,
    note: Option<String>,
) -> Comparison {
    let p99_ratio = reference
        .as_ref()
        .filter(|(_, r)| r.p99_us > 0.0)
        .map(|(_, r)| keel.p99_us / r.p99_us);
    Comparison {
        transport: transport.to_string(),
        keel,
        reference_name: reference.as_ref().map(|(n, _)| n.to_string()),
        reference: reference.map(|(_, r)| r),
        reference_note: note,
        p99_ratio,
    }
}

/// Starts the echo child for `mode` and runs the pinging side; returns the round trips.
fn ping(a: &LatencyArgs, mode: &str, bus: &str) -> anyhow::Result<Measured> {
    let instance = format!("lat{}{mode}", std::process::id());
    let warmup = 50;
    let total = warmup + a.count;
    let mut pinger = Pinger::open(mode, &instance, bus)?;
    let exe = std::env::current_exe()?;
    let mut cmd = std::process::Command::new(exe);
    cmd.args(["latency-echo", "--mode", mode, "--instance", &instance])
        .args(["--bus", bus, "--count", &total.to_string()])
        .args(["--priority", &a.echo_priority.to_string()])
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped());
    // SAFETY: only prctl between fork and exec.
    unsafe {
        cmd.pre_exec(|| {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            Ok(())
        });
    }
    let mut child = cmd.spawn().context("starting the echo side")?;
    let result = (|| {
        pinger.wait_ready(&mut child)?;
        let interval = a.interval * 1000;
        let mut lat = Vec::with_capacity(a.count);
        let mut lost = 0;
        let mut deadline = ipc_types::monotonic_ns() + interval;
        for k in 0..total {
            keel_daemon::sleep_until(deadline);
            deadline = (deadline + interval).max(ipc_types::monotonic_ns());
            match pinger.round_trip(k as u64 + 1)? {
                Some(ns) if k >= warmup => lat.push(ns),
                None if k >= warmup => lost += 1,
                _ => {}
            }
        }
        Ok::<_, anyhow::Error>(measured(&lat, lost))
    })();
    let out = child.wait_with_output()?;
    ipc_types::ring::remove_rings(&instance);
    for f in ipc_types::services::global_mgmt_files(&instance) {
        let _ = std::fs::remove_file(f);
    }
    let m = result?;
    if !out.status.success() {
        bail!(
            "the echo side ({mode}) failed ({}): {}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
        );
    }
    Ok(m)
}

type PubSub = (
    iceoryx2::port::publisher::Publisher<iceoryx2::prelude::ipc::Service, u64, ()>,
    iceoryx2::port::subscriber::Subscriber<iceoryx2::prelude::ipc::Service, u64, ()>,
);

fn pubsub(
    node: &iceoryx2::node::Node<iceoryx2::prelude::ipc::Service>,
    out: &str,
    back: &str,
) -> anyhow::Result<PubSub> {
    use iceoryx2::prelude::*;
    let service = |name: &str| -> anyhow::Result<_> {
        let n: ServiceName = name.try_into().map_err(|e| anyhow::anyhow!("{e:?}"))?;
        node.service_builder(&n)
            .publish_subscribe::<u64>()
            .open_or_create()
            .map_err(|e| anyhow::anyhow!("{name}: {e:?}"))
    };
    let publisher = service(out)?
        .publisher_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let subscriber = service(back)?
        .subscriber_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    Ok((publisher, subscriber))
}

/// One side of a ping-pong (one per process, built once: the sizes do not matter).
#[allow(clippy::large_enum_variant)]
enum Side {
    /// Keel's leg: the command board out, the state board back (or the reverse on the echo).
    Keel {
        _node: iceoryx2::node::Node<iceoryx2::prelude::ipc::Service>,
        commands: Option<svc::BoardWriter<JointCommandSample>>,
        states_in: Option<svc::BoardReader<JointStateSample>>,
        states: Option<svc::BoardWriter<JointStateSample>>,
        commands_in: Option<svc::BoardReader<JointCommandSample>>,
        notifier: iceoryx2::port::notifier::Notifier<iceoryx2::prelude::ipc::Service>,
        listener: iceoryx2::port::listener::Listener<iceoryx2::prelude::ipc::Service>,
    },
    /// Raw iceoryx2 publish-subscribe and events.
    Iceoryx {
        _node: iceoryx2::node::Node<iceoryx2::prelude::ipc::Service>,
        io: PubSub,
        notifier: iceoryx2::port::notifier::Notifier<iceoryx2::prelude::ipc::Service>,
        listener: iceoryx2::port::listener::Listener<iceoryx2::prelude::ipc::Service>,
    },
    /// The hal's bus back-end.
    Bus(Box<AnyBus>),
    /// A raw SocketCAN socket.
    RawCan(crate::rawcan::RawCan),
}

const PING_ID: u16 = 0x321;
const PONG_ID: u16 = 0x322;
const READY_SEQ: u64 = u64::MAX;

fn open_side(mode: &str, instance: &str, bus: &str, echo: bool) -> anyhow::Result<Side> {
    Ok(match mode {
        "keel" => {
            let node = svc::node(instance)?;
            let (out_ev, in_ev) = if echo {
                (svc::JOINT_STATE_EVENT, svc::JOINT_COMMAND_EVENT)
            } else {
                (svc::JOINT_COMMAND_EVENT, svc::JOINT_STATE_EVENT)
            };
            Side::Keel {
                commands: (!echo)
                    .then(|| svc::BoardWriter::open(&node, svc::JOINT_COMMAND))
                    .transpose()?,
                states_in: (!echo)
                    .then(|| svc::BoardReader::open(&node, svc::JOINT_STATE))
                    .transpose()?,
                states: echo
                    .then(|| svc::BoardWriter::open(&node, svc::JOINT_STATE))
                    .transpose()?,
                commands_in: echo
                    .then(|| svc::BoardReader::open(&node, svc::JOINT_COMMAND))
                    .transpose()?,
                notifier: svc::notifier(&node, out_ev)?,
                listener: svc::listener(&node, in_ev)?,
                _node: node,
            }
        }
        "iceoryx" => {
            let node = svc::node(instance)?;
            let (out, back) = if echo {
                ("lat/pong", "lat/ping")
            } else {
                ("lat/ping", "lat/pong")
            };
            let io = pubsub(&node, out, back)?;
            Side::Iceoryx {
                io,
                notifier: svc::notifier(&node, &format!("{out}/event"))?,
                listener: svc::listener(&node, &format!("{back}/event"))?,
                _node: node,
            }
        }
        "bus" => {
            let iface = if bus == "shm" {
                "shm:latency".to_string()
            } else {
                bus.to_string()
            };
            let mut b = AnyBus::open(&iface, instance)?;
            b.set_wakeups(true);
            Side::Bus(Box::new(b))
        }
        "rawcan" => Side::RawCan(
            crate::rawcan::RawCan::open(bus).with_context(|| format!("raw socket on {bus}"))?,
        ),
        m => bail!("unknown latency mode `{m}`"),
    })
}

/// Sends `seq` (pinging side: a ping; echo side: the pong).
fn send(side: &mut Side, seq: u64, echo: bool) -> anyhow::Result<()> {
    match side {
        Side::Keel {
            commands,
            states,
            notifier,
            ..
        } => {
            let header = Header {
                seq,
                stamp_ns: ipc_types::monotonic_ns(),
            };
            if echo {
                states.as_ref().expect("echo side").write(JointStateSample {
                    header,
                    command_seq: seq,
                    ..Default::default()
                });
            } else {
                commands
                    .as_ref()
                    .expect("ping side")
                    .write(JointCommandSample {
                        header,
                        ..Default::default()
                    });
            }
            let _ = notifier.notify();
        }
        Side::Iceoryx { io, notifier, .. } => {
            io.0.send_copy(seq).map_err(|e| anyhow::anyhow!("{e:?}"))?;
            let _ = notifier.notify();
        }
        Side::Bus(b) => {
            let id = if echo { PONG_ID } else { PING_ID };
            let f = CanFrame::new(id, &seq.to_le_bytes()).expect("valid frame");
            b.send(&f).map_err(|e| anyhow::anyhow!("bus send: {e}"))?;
            b.flush().map_err(|e| anyhow::anyhow!("bus flush: {e}"))?;
        }
        Side::RawCan(s) => {
            let id = if echo { PONG_ID } else { PING_ID };
            s.send(u32::from(id), &seq.to_le_bytes())?;
        }
    }
    Ok(())
}

/// Waits until the peer's message carrying a sequence number arrives (or `deadline_ns`); returns
/// it. Echo side: any new ping; pinging side: the pong.
fn receive(
    side: &mut Side,
    deadline_ns: u64,
    echo: bool,
    last: u64,
) -> anyhow::Result<Option<u64>> {
    loop {
        let got = match side {
            Side::Keel {
                states_in,
                commands_in,
                ..
            } => {
                let seq = if echo {
                    commands_in.as_ref().expect("echo side").read().header.seq
                } else {
                    states_in.as_ref().expect("ping side").read().command_seq
                };
                (seq != last && seq != 0).then_some(seq)
            }
            Side::Iceoryx { io, .. } => {
                let mut newest = None;
                while let Some(s) = io.1.receive().map_err(|e| anyhow::anyhow!("{e:?}"))? {
                    newest = Some(*s);
                }
                newest.filter(|s| *s != last)
            }
            Side::Bus(b) => {
                let want = if echo { PING_ID } else { PONG_ID };
                let mut got = None;
                while let Ok(Some(f)) = b.try_recv() {
                    if f.standard_id() == Some(want) && f.len == 8 {
                        got = Some(u64::from_le_bytes(f.data));
                    }
                }
                got.filter(|s| *s != last)
            }
            Side::RawCan(s) => {
                let want = u32::from(if echo { PING_ID } else { PONG_ID });
                let mut got = None;
                while let Some(f) = s.try_recv()? {
                    if f.id == want && f.len == 8 {
                        got = Some(u64::from_le_bytes(f.data));
                    }
                }
                got.filter(|s| *s != last)
            }
        };
        if got.is_some() {
            return Ok(got);
        }
        if ipc_types::monotonic_ns() >= deadline_ns {
            return Ok(None);
        }
        // Wait as each transport is meant to be waited on.
        match side {
            Side::Keel { listener, .. } => {
                svc::wait_until(listener, deadline_ns);
            }
            Side::Iceoryx { listener, .. } => {
                let wait = deadline_ns.saturating_sub(ipc_types::monotonic_ns());
                let _ = listener.timed_wait(|_| {}, Duration::from_nanos(wait));
            }
            Side::Bus(b) => {
                let fd = b.wait_fd();
                poll_fd(fd, deadline_ns);
                b.clear_wakeup();
            }
            Side::RawCan(s) => poll_fd(s.fd(), deadline_ns),
        }
    }
}

fn poll_fd(fd: i32, deadline_ns: u64) {
    let wait = deadline_ns.saturating_sub(ipc_types::monotonic_ns());
    let ts = libc::timespec {
        tv_sec: (wait / 1_000_000_000) as libc::time_t,
        tv_nsec: (wait % 1_000_000_000) as libc::c_long,
    };
    let mut pfd = libc::pollfd {
        fd,
        events: libc::POLLIN,
        revents: 0,
    };
    // SAFETY: one valid pollfd and timespec.
    unsafe { libc::ppoll(&mut pfd, 1, &ts, std::ptr::null()) };
}

struct Pinger {
    side: Side,
    last: u64,
}

impl Pinger {
    fn open(mode: &str, instance: &str, bus: &str) -> anyhow::Result<Self> {
        Ok(Self {
            side: open_side(mode, instance, bus, false)?,
            last: 0,
        })
    }

    /// Pings until the echo side answers the ready handshake.
    fn wait_ready(&mut self, child: &mut std::process::Child) -> anyhow::Result<()> {
        let t0 = std::time::Instant::now();
        loop {
            send(&mut self.side, READY_SEQ, false)?;
            let deadline = ipc_types::monotonic_ns() + 20_000_000;
            if let Some(s) = receive(&mut self.side, deadline, false, self.last)? {
                self.last = s;
                if s == READY_SEQ {
                    return Ok(());
                }
            }
            if let Some(st) = child.try_wait()? {
                bail!("the echo side exited at start ({st})");
            }
            if t0.elapsed() > Duration::from_secs(10) {
                bail!("the echo side did not answer within 10 s");
            }
        }
    }

    /// One round trip; its duration in ns, or `None` when no answer came within 100 ms.
    fn round_trip(&mut self, seq: u64) -> anyhow::Result<Option<u64>> {
        let t0 = ipc_types::monotonic_ns();
        send(&mut self.side, seq, false)?;
        let deadline = t0 + 100_000_000;
        loop {
            match receive(&mut self.side, deadline, false, self.last)? {
                Some(s) => {
                    self.last = s;
                    if s == seq {
                        return Ok(Some(ipc_types::monotonic_ns() - t0));
                    }
                }
                None => return Ok(None),
            }
        }
    }
}

/// Runs the echo side: answers each ping with the same sequence number until `count` pings
/// (after the ready handshake) or 30 s of silence.
pub fn echo(a: &EchoArgs) -> anyhow::Result<()> {
    let _rt = keel_daemon::apply_realtime(
        "keel latency-echo",
        &RealtimeConfig {
            fifo_priority: a.priority,
            lock_memory: false,
            cpu: None,
            ..Default::default()
        },
    );
    let mut side = open_side(&a.mode, &a.instance, &a.bus, true)?;
    let mut last = 0;
    let mut answered = 0;
    while answered < a.count {
        let deadline = ipc_types::monotonic_ns() + 30_000_000_000;
        match receive(&mut side, deadline, true, last)? {
            Some(seq) => {
                last = seq;
                send(&mut side, seq, true)?;
                if seq != READY_SEQ {
                    answered += 1;
                }
            }
            None => bail!("no ping for 30 s"),
        }
    }
    // Let the last reply be read before the ports go.
    std::thread::sleep(Duration::from_millis(20));
    Ok(())
}

/// The end-to-end chain on a running instance, from its hal's telemetry.
fn end_to_end(instance: &str, duration: Duration) -> anyhow::Result<EndToEnd> {
    let mut hal = attach::Stream::<ipc_types::HalTelemetry>::open(
        instance,
        svc::HAL_TELEMETRY_RING,
        svc::STREAM_CAPACITY,
        false,
    )?;
    let mut timing = attach::Stream::<ipc_types::timing::TimingSample>::open(
        instance,
        svc::TIMING_RING,
        svc::TIMING_CAPACITY,
        false,
    )?;
    // Joint-state sequence → (replies in, state published), for the last few hundred cycles.
    let mut states: HashMap<u64, (u64, u64)> = HashMap::new();
    let (mut r2s, mut s2c, mut c2f, mut r2f) = (vec![], vec![], vec![], vec![]);
    let mut newest: HashMap<(u32, u32), ipc_types::timing::TimingSample> = HashMap::new();
    let t0 = std::time::Instant::now();
    while t0.elapsed() < duration {
        hal.drain(|h| {
            if h.command_state_seq != 0
                && let Some((replies_in, published)) = states.get(&h.command_state_seq)
                && h.command_stamp_ns >= *published
                && h.frames_sent_ns >= h.command_stamp_ns
            {
                r2s.push(published.saturating_sub(*replies_in));
                s2c.push(h.command_stamp_ns - published);
                c2f.push(h.frames_sent_ns - h.command_stamp_ns);
                r2f.push(h.frames_sent_ns.saturating_sub(*replies_in));
            }
            states.insert(h.header.seq, (h.replies_in_ns, h.header.stamp_ns));
            if states.len() > 512 {
                let cut = h.header.seq.saturating_sub(256);
                states.retain(|s, _| *s > cut);
            }
        });
        timing.drain(|t| {
            newest.insert((t.source, t.metric), t);
        });
        std::thread::sleep(Duration::from_millis(2));
    }
    if r2f.is_empty() {
        bail!(
            "instance `{instance}`: no complete reply → command → frames chain in {:.1} s (is the controller commanding?)",
            duration.as_secs_f64()
        );
    }
    let mut self_timing: Vec<SelfTiming> = newest
        .values()
        .map(|t| SelfTiming {
            source: if t.source == ipc_types::timing::source::HAL {
                "hal"
            } else {
                "controller"
            },
            metric: ipc_types::timing::metric::name(t.metric),
            count: t.histogram.count,
            p50_us: t.histogram.quantile_us(0.5),
            p99_us: t.histogram.quantile_us(0.99),
            max_us: t.histogram.max_ns as f64 / 1e3,
        })
        .collect();
    self_timing.sort_by_key(|s| (s.source, s.metric));
    Ok(EndToEnd {
        instance: instance.to_string(),
        chains: r2f.len() as u64,
        reply_to_state: measured(&r2s, 0),
        state_to_command: measured(&s2c, 0),
        command_to_frames: measured(&c2f, 0),
        reply_to_frames: measured(&r2f, 0),
        self_timing,
    })
}

fn print(a: &LatencyArgs, r: &LatencyReport) -> anyhow::Result<()> {
    if a.json {
        println!("{}", serde_json::to_string(r)?);
        return Ok(());
    }
    let line = |name: &str, m: &Measured| {
        println!(
            "    {:<62} p50 {:>7.1}  p99 {:>7.1}  max {:>8.1} µs  ({} samples{})",
            name,
            m.p50_us,
            m.p99_us,
            m.max_us,
            m.samples,
            if m.lost > 0 {
                format!(", {} lost", m.lost)
            } else {
                String::new()
            }
        )
    };
    if !r.transports.is_empty() {
        println!(
            "keel latency: {} round trips each, one every {} µs, SCHED_FIFO {} (ping) / {} (echo)",
            r.count, r.interval_us, r.priorities[0], r.priorities[1]
        );
    }
    for c in &r.transports {
        println!("  {}", c.transport);
        line("keel", &c.keel);
        match (&c.reference_name, &c.reference) {
            (Some(n), Some(m)) => {
                line(n, m);
                if let Some(x) = c.p99_ratio {
                    println!("    p99 ratio keel / reference: {x:.2}");
                }
            }
            _ => println!(
                "    reference: {}",
                c.reference_note.as_deref().unwrap_or("none")
            ),
        }
    }
    if let Some(e) = &r.end_to_end {
        println!(
            "keel latency --attach: instance {}, {} complete chains",
            e.instance, e.chains
        );
        line(
            "joint reply in → joint state published (hal)",
            &e.reply_to_state,
        );
        line(
            "joint state published → command published (controller)",
            &e.state_to_command,
        );
        line(
            "command published → frames on the wire (hal)",
            &e.command_to_frames,
        );
        line(
            "joint reply in → frames of its command on the wire",
            &e.reply_to_frames,
        );
        println!("  the daemons' own histograms (since start; p50/p99 are bin upper edges):");
        for s in &e.self_timing {
            println!(
                "    {:<10} {:<10} n {:>9}  p50 {:>7}  p99 {:>7}  max {:>9.1} µs",
                s.source,
                s.metric,
                s.count,
                s.p50_us.map_or("-".into(), |v| format!("{v:.0}")),
                s.p99_us.map_or("-".into(), |v| format!("{v:.0}")),
                s.max_us
            );
        }
    }
    Ok(())
}
