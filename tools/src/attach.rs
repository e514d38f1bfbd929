//! Attaching to a running Keel instance (a robot, or a `keel sim` in another terminal) from
//! another process, as `keel stat`, `keel record`, `keel foxglove` and `keel latency --attach`
//! do: finding the instance, and reading what its daemons publish (the telemetry, hal-telemetry,
//! truth and timing rings, the emulated CAN buses' rings, the joint-state and joint-command
//! boards). Readers only read: nothing here slows a tick (a ring reader keeps its own position;
//! a blackboard reader copies the newest value), and nothing here is on a tick path.

use anyhow::{Context, bail};
use ipc_types::ring::{Pop, RingReader, RingView, ShmRing, ring_path};
use ipc_types::services as svc;
use ipc_types::timing::TimingSample;
use ipc_types::{
    ControllerTelemetry, HalTelemetry, JointCommandSample, JointStateSample, PlantTruth,
};
use keel_hal::bus::shm::{RX_BUFFER_FRAMES, ShmFrame};
use std::time::{Duration, Instant};

/// Instances with a hal-telemetry ring in `/dev/shm` (running, or left behind by a process that
/// was killed), sorted.
pub fn instances_on_disk() -> Vec<String> {
    let mut out: Vec<String> = std::fs::read_dir("/dev/shm")
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().to_string();
            name.strip_prefix("keel_")?
                .strip_suffix("_ring_hal_telemetry")
                .map(str::to_string)
        })
        .collect();
    out.sort();
    out
}

/// Whether `instance`'s hal publishes: a hal-telemetry sample arrives within `within`. A ring
/// that is missing or still being created is not live; one this user may not read (another
/// user's, outside its group; or not a ring of this version) is an error saying why.
fn liveness(instance: &str, within: Duration) -> Result<bool, ipc_types::ring::RingError> {
    if !ring_exists(instance, svc::HAL_TELEMETRY_RING) {
        return Ok(false);
    }
    let mut r = match RingView::<HalTelemetry>::open(
        instance,
        svc::HAL_TELEMETRY_RING,
        svc::STREAM_CAPACITY,
    ) {
        Ok(r) => r,
        Err(e) if e.is_not_initialised() || e.is_missing() => return Ok(false),
        Err(e) => return Err(e),
    };
    let t0 = Instant::now();
    while t0.elapsed() < within {
        if matches!(r.pop(), Pop::Sample(_)) {
            return Ok(true);
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    Ok(false)
}

/// Whether ring `name` of `instance` exists (opening a ring creates it, so look first).
pub fn ring_exists(instance: &str, name: &str) -> bool {
    std::path::Path::new(&ring_path(instance, name)).exists()
}

/// The instance to attach to: `requested` when given; else `default` when it runs; else the one
/// instance that runs. Errors list what was found.
pub fn resolve_instance(requested: Option<&str>) -> anyhow::Result<String> {
    if let Some(i) = requested {
        svc::iceoryx_config(i)?;
        return Ok(i.to_string());
    }
    let mut live = Vec::new();
    let mut unreadable = None;
    for i in instances_on_disk() {
        match liveness(&i, Duration::from_millis(300)) {
            Ok(true) => live.push(i),
            Ok(false) => {}
            Err(e) => {
                unreadable.get_or_insert((i, e));
            }
        }
    }
    if live.iter().any(|i| i == svc::DEFAULT_INSTANCE) {
        return Ok(svc::DEFAULT_INSTANCE.to_string());
    }
    match live.as_slice() {
        [one] => Ok(one.clone()),
        [] => {
            // Instances there but not ours to read: say why instead of "none found".
            if let Some((i, e)) = unreadable {
                bail!("instance `{i}` cannot be read by this user: {e}");
            }
            bail!(
                "no running Keel instance found (no hal publishing under /dev/shm/keel_*); start \
                 one (`keel sim` prints its instance name) or pass --instance"
            )
        }
        many => bail!(
            "several Keel instances are running ({}): pick one with --instance",
            many.join(", ")
        ),
    }
}

/// Waits until `instance`'s hal publishes, up to `timeout`.
pub fn wait_live(instance: &str, timeout: Duration) -> anyhow::Result<()> {
    let t0 = Instant::now();
    // There, but not ours to read (another user's, outside its group): said at once.
    while !liveness(instance, Duration::from_millis(200))
        .map_err(|e| anyhow::anyhow!("instance `{instance}`: {e}"))?
    {
        if t0.elapsed() > timeout {
            bail!(
                "instance `{instance}` is not running (its hal published nothing for {:.0} s); running: [{}]",
                timeout.as_secs_f64(),
                instances_on_disk().join(", ")
            );
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    Ok(())
}

/// The emulated CAN buses of `instance` (their rings' names without `can_`), sorted.
pub fn shm_buses(instance: &str) -> Vec<String> {
    let prefix = format!("keel_{instance}_ring_can_");
    let mut out: Vec<String> = std::fs::read_dir("/dev/shm")
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            e.file_name()
                .to_string_lossy()
                .strip_prefix(&prefix)
                .map(str::to_string)
        })
        .collect();
    out.sort();
    out
}

/// How a [`Stream`] reads its ring.
enum Source<T: ipc_types::ring::Pod> {
    /// Read-only: the ring existed (its writer's, perhaps another user of this user's group).
    View(RingView<T>),
    /// Created here because its writer has not started yet (`keel sim` attaching first).
    Own(RingReader<T>),
}

/// How long [`Stream::open`] waits for a ring's writer to finish creating it.
const WAIT_HEADER: Duration = Duration::from_millis(500);
/// How long [`Stream::open`] waits for a missing ring it may not create.
const WAIT_MISSING: Duration = Duration::from_secs(5);

/// What a reader takes from a ring, and what it lost by falling a whole ring behind.
pub struct Stream<T: ipc_types::ring::Pod> {
    reader: Source<T>,
    /// Samples lost so far.
    pub lost: u64,
    /// Samples taken so far.
    pub taken: u64,
}

impl<T: ipc_types::ring::Pod> Stream<T> {
    /// A reader of ring `name`: read-only when the ring exists, else (with `create`) created,
    /// so open only rings that exist or will. A ring whose writer is still writing its header
    /// is waited for. Without `create` a missing ring is an error: a ring made by a monitor
    /// of another user would be refused by the daemon that should write it.
    pub fn open(instance: &str, name: &str, capacity: usize, create: bool) -> anyhow::Result<Self> {
        let t0 = Instant::now();
        let reader = loop {
            if create && !ring_exists(instance, name) {
                break Source::Own(ShmRing::<T>::open(instance, name, capacity)?.into_reader());
            }
            match RingView::<T>::open(instance, name, capacity) {
                Ok(v) => break Source::View(v),
                Err(e) if e.is_not_initialised() && t0.elapsed() < WAIT_HEADER => {
                    std::thread::sleep(Duration::from_millis(5));
                }
                // Not created here: wait a while for the daemon that writes it (a controller
                // still starting behind a hal that runs).
                Err(e) if e.is_missing() && t0.elapsed() < WAIT_MISSING => {
                    std::thread::sleep(Duration::from_millis(20));
                }
                Err(e) => return Err(e.into()),
            }
        };
        Ok(Self {
            reader,
            lost: 0,
            taken: 0,
        })
    }

    /// Takes every waiting sample.
    pub fn drain(&mut self, mut take: impl FnMut(T)) {
        loop {
            let next = match &mut self.reader {
                Source::View(v) => v.pop(),
                Source::Own(r) => r.pop(),
            };
            match next {
                Pop::Sample(s) => {
                    self.taken += 1;
                    take(s)
                }
                Pop::Lost(n) => self.lost += n,
                Pop::Empty => return,
            }
        }
    }
}

/// Every stream a running instance publishes, opened from another process.
pub struct Attached {
    /// Controller telemetry, per tick.
    pub telemetry: Stream<ControllerTelemetry>,
    /// Hal telemetry, per cycle.
    pub hal: Stream<HalTelemetry>,
    /// Plant truth (simulation only; `None` on a robot).
    pub truth: Option<Stream<PlantTruth>>,
    /// The daemons' timing histograms.
    pub timing: Stream<TimingSample>,
    /// The emulated CAN buses: name and frames.
    pub can: Vec<(String, Stream<ShmFrame>)>,
    /// The joint-state and joint-command boards, or why they could not be opened: they are
    /// iceoryx2 services, which only the service user can open (a monitor of its group reads
    /// the rings alone).
    pub boards: Result<Boards, String>,
}

/// The iceoryx2 boards between hal and controller, read from another process.
pub struct Boards {
    /// The joint-state board (hal → controller).
    pub states: svc::BoardReader<JointStateSample>,
    /// The joint-command board (controller → hal).
    pub commands: svc::BoardReader<JointCommandSample>,
    _node: iceoryx2::node::Node<iceoryx2::prelude::ipc::Service>,
}

impl Boards {
    fn open(instance: &str) -> anyhow::Result<Self> {
        let node = svc::node(instance)?;
        Ok(Self {
            states: svc::BoardReader::open(&node, svc::JOINT_STATE)
                .context("opening the joint-state board")?,
            commands: svc::BoardReader::open(&node, svc::JOINT_COMMAND)
                .context("opening the joint-command board")?,
            _node: node,
        })
    }
}

/// Whether this user may create `instance`'s rings: it runs the instance (owns its hal's
/// telemetry ring), or nothing of the instance runs yet.
fn owns_instance(instance: &str) -> bool {
    use std::os::unix::fs::MetadataExt;
    match std::fs::metadata(ring_path(instance, svc::HAL_TELEMETRY_RING)) {
        // SAFETY: geteuid has no preconditions.
        Ok(m) => m.uid() == unsafe { libc::geteuid() },
        Err(_) => true,
    }
}

impl Attached {
    /// Opens every stream of `instance`. With `expect_truth` the truth ring is opened even
    /// before it exists (a `keel sim` that attaches before starting the plant); otherwise only
    /// when it exists. `buses` names the emulated buses to read (their rings may not exist
    /// yet); `None` takes those found on disk. Only the instance's own user creates a ring
    /// that is missing; another user (of the service's group) reads the rings that exist, and
    /// the boards are left out with the reason.
    pub fn open(
        instance: &str,
        expect_truth: bool,
        buses: Option<Vec<String>>,
    ) -> anyhow::Result<Self> {
        let own = owns_instance(instance);
        let truth = ((own && expect_truth) || ring_exists(instance, svc::TRUTH_RING))
            .then(|| Stream::open(instance, svc::TRUTH_RING, svc::STREAM_CAPACITY, own))
            .transpose()?;
        let buses = buses.unwrap_or_else(|| shm_buses(instance));
        let mut can = Vec::new();
        for b in buses {
            can.push((
                b.clone(),
                Stream::open(instance, &svc::can_bus_frames(&b), RX_BUFFER_FRAMES, own)?,
            ));
        }
        // Only the service user opens the boards: another user would create iceoryx2 node
        // files as itself, which the daemons then refuse.
        let boards = if own {
            Boards::open(instance).map_err(|e| e.to_string())
        } else {
            Err("iceoryx2 0.10 makes its services the service user's alone: run as that user for the joint boards".to_string())
        };
        match &boards {
            // The service user itself: the boards are there to open.
            Err(e) if own => bail!("{e}"),
            Err(e) => eprintln!(
                "keel: instance `{instance}` belongs to another user: reading its rings only, not \
                 the joint boards ({e})"
            ),
            Ok(_) => {}
        }
        Ok(Self {
            telemetry: Stream::open(instance, svc::TELEMETRY_RING, svc::STREAM_CAPACITY, own)?,
            hal: Stream::open(instance, svc::HAL_TELEMETRY_RING, svc::STREAM_CAPACITY, own)?,
            truth,
            timing: Stream::open(instance, svc::TIMING_RING, svc::TIMING_CAPACITY, own)?,
            can,
            boards,
        })
    }
}

/// Parses a duration: `10` or `10s` (seconds), `500ms`, `2m`, `1h`, as cyclictest's `-D` takes.
pub fn parse_duration(s: &str) -> Result<Duration, String> {
    let s = s.trim();
    let (num, mult) = if let Some(n) = s.strip_suffix("ms") {
        (n, 1e-3)
    } else if let Some(n) = s.strip_suffix('s') {
        (n, 1.0)
    } else if let Some(n) = s.strip_suffix('m') {
        (n, 60.0)
    } else if let Some(n) = s.strip_suffix('h') {
        (n, 3600.0)
    } else if let Some(n) = s.strip_suffix('d') {
        (n, 86400.0)
    } else {
        (s, 1.0)
    };
    let v: f64 = num
        .trim()
        .parse()
        .map_err(|_| format!("`{s}` is not a duration (e.g. 10, 10s, 500ms, 2m)"))?;
    if !(v.is_finite() && v > 0.0) {
        return Err(format!("duration `{s}` must be positive"));
    }
    Ok(Duration::from_secs_f64(v * mult))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations_parse_as_cyclictest_takes_them() {
        assert_eq!(parse_duration("10").unwrap(), Duration::from_secs(10));
        assert_eq!(parse_duration("10s").unwrap(), Duration::from_secs(10));
        assert_eq!(parse_duration("2m").unwrap(), Duration::from_secs(120));
        assert_eq!(parse_duration("250ms").unwrap(), Duration::from_millis(250));
        assert!(parse_duration("x").is_err());
        assert!(parse_duration("-1").is_err());
    }
}
