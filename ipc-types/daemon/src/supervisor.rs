//! The daemon's supervisor thread: everything a service manager and an operator hear from a
//! running daemon, off the tick thread. The tick thread only stores into atomics ([`Health`]);
//! this thread, at normal priority, turns them into
//!
//! - systemd notifications (`sd_notify`, through the `sd-notify` crate; nothing is sent
//!   when `NOTIFY_SOCKET` is unset): `READY=1` once the loop says it is really ready,
//!   `WATCHDOG=1` only while the loop makes progress and reports itself healthy (a stuck loop
//!   or a faulted bus stops the pings, and systemd's `WatchdogSec=` restarts the daemon),
//!   `STATUS=` with the loop's counters, `STOPPING=1` on the way down;
//! - log lines for safety events, which the daemon's `watch` closure finds by comparing
//!   counters and flags between polls: each occurrence once, rate-limited ([`RateLimit`]).
//!
//! Nothing here runs on, or waits for, the tick thread.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// What the tick thread tells the supervisor. Every method is an atomic load or store:
/// allocates: no, blocks: no.
#[derive(Debug, Default)]
pub struct Health {
    ready: AtomicBool,
    progress: AtomicU64,
    faulted: AtomicBool,
}

impl Health {
    /// A shared health record.
    pub fn new() -> Arc<Self> {
        Arc::new(Self::default())
    }

    /// The daemon is ready (hal: every motor answered and is in motor mode; controller: the
    /// first joint state arrived).
    pub fn set_ready(&self) {
        self.ready.store(true, Ordering::Release);
    }

    /// Whether [`Health::set_ready`] was called.
    pub fn is_ready(&self) -> bool {
        self.ready.load(Ordering::Acquire)
    }

    /// The loop's progress counter (cycles or ticks done).
    pub fn progress(&self, count: u64) {
        self.progress.store(count, Ordering::Relaxed);
    }

    /// The loop cannot do its job (the hal: a joint is lost, e.g. its bus is down).
    pub fn set_faulted(&self, faulted: bool) {
        self.faulted.store(faulted, Ordering::Relaxed);
    }

    fn snapshot(&self) -> (u64, bool) {
        (
            self.progress.load(Ordering::Relaxed),
            self.faulted.load(Ordering::Relaxed),
        )
    }
}

/// Each event kind at most `burst` times per `window`; the suppressed ones are counted and
/// summed up in the next line that passes.
#[derive(Debug, Clone)]
pub struct RateLimit {
    burst: u32,
    window: Duration,
    window_start: Option<Instant>,
    in_window: u32,
    suppressed: u64,
}

impl RateLimit {
    /// `burst` lines per `window`.
    pub fn new(burst: u32, window: Duration) -> Self {
        Self {
            burst,
            window,
            window_start: None,
            in_window: 0,
            suppressed: 0,
        }
    }

    /// Lines admitted in the current window.
    pub fn lines_in_window(&self) -> u32 {
        self.in_window
    }

    /// Whether a line may be logged at `now`; `Some(n)` with the number of lines suppressed
    /// since the last one that passed.
    pub fn admit(&mut self, now: Instant) -> Option<u64> {
        match self.window_start {
            Some(t) if now.duration_since(t) < self.window => {}
            _ => {
                self.window_start = Some(now);
                self.in_window = 0;
            }
        }
        if self.in_window < self.burst {
            self.in_window += 1;
            Some(std::mem::take(&mut self.suppressed))
        } else {
            self.suppressed += 1;
            None
        }
    }
}

/// How the supervisor runs.
#[derive(Debug, Clone, Copy)]
pub struct SupervisorConfig {
    /// How often `watch` runs and the health is looked at.
    pub poll: Duration,
    /// How often `STATUS=` is refreshed.
    pub status_every: Duration,
}

impl Default for SupervisorConfig {
    fn default() -> Self {
        Self {
            poll: Duration::from_millis(10),
            status_every: Duration::from_secs(1),
        }
    }
}

/// The watchdog period announced with `STOPPING=1` (`WATCHDOG_USEC=`): longer than any unit's
/// stop timeout, so that the way down is bounded by `TimeoutStopSec=`, not by the watchdog.
pub const STOPPING_WATCHDOG_USEC: u32 = 60_000_000;

/// The running supervisor thread; [`Supervisor::stop`] (or drop) sends `STOPPING=1` and ends it.
pub struct Supervisor {
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

/// What the daemon's `watch` closure is asked each poll.
pub trait Watch {
    /// Looks for safety events since the last call and logs them (through `limit`, one per
    /// event kind, which it owns).
    fn poll(&mut self);
    /// The `STATUS=` text: the loop's counters.
    fn status(&mut self) -> String;
}

fn notify(states: &[sd_notify::NotifyState]) {
    if std::env::var_os("NOTIFY_SOCKET").is_some()
        && let Err(e) = sd_notify::notify(states)
    {
        tracing::debug!("sd_notify: {e}");
    }
}

impl Supervisor {
    /// Starts the supervisor of daemon `name` over `health`, with the watch `make_watch` builds
    /// on the supervisor thread (it may hold iceoryx2 ports, which stay on their thread) for
    /// its events and status. The watchdog period comes from systemd (`WATCHDOG_USEC`); pings go out at a
    /// quarter of it, each only if the loop's progress counter moved since the last one and the
    /// loop is not faulted.
    pub fn spawn<W: Watch>(
        name: &'static str,
        health: Arc<Health>,
        make_watch: impl FnOnce() -> W + Send + 'static,
        cfg: SupervisorConfig,
    ) -> std::io::Result<Self> {
        let stop = Arc::new(AtomicBool::new(false));
        let stopping = stop.clone();
        let watchdog = sd_notify::watchdog_enabled();
        if let Some(w) = watchdog {
            tracing::info!(
                "{name}: systemd watchdog every {:.0} ms",
                w.as_secs_f64() * 1e3
            );
        }
        let thread = std::thread::Builder::new()
            .name(format!("{name}-supervisor"))
            .spawn(move || {
                let mut watch = make_watch();
                let ping_every = watchdog.map(|w| w / 4);
                let mut announced_ready = false;
                let mut last_ping = Instant::now();
                let mut last_status: Option<Instant> = None;
                let mut pinged_progress = None;
                let mut unhealthy_logged = false;
                while !stopping.load(Ordering::Relaxed) {
                    watch.poll();
                    let now = Instant::now();
                    if !announced_ready && health.is_ready() {
                        announced_ready = true;
                        let status = watch.status();
                        notify(&[
                            sd_notify::NotifyState::Ready,
                            sd_notify::NotifyState::Status(&status),
                        ]);
                        tracing::info!("{name}: ready");
                        last_status = Some(now);
                        // Only progress made from now on earns a ping.
                        pinged_progress = Some(health.snapshot().0);
                        last_ping = now;
                    }
                    if announced_ready
                        && last_status.is_none_or(|t| now.duration_since(t) >= cfg.status_every)
                    {
                        let status = watch.status();
                        notify(&[sd_notify::NotifyState::Status(&status)]);
                        last_status = Some(now);
                    }
                    if let Some(every) = ping_every
                        && announced_ready
                        && now.duration_since(last_ping) >= every
                    {
                        let (progress, faulted) = health.snapshot();
                        let moved = pinged_progress != Some(progress);
                        if moved && !faulted {
                            notify(&[sd_notify::NotifyState::Watchdog]);
                            pinged_progress = Some(progress);
                            last_ping = now;
                            unhealthy_logged = false;
                        } else if !unhealthy_logged {
                            unhealthy_logged = true;
                            tracing::error!(
                                "{name}: {}: withholding the systemd watchdog ping",
                                if faulted {
                                    "the loop reports a fault"
                                } else {
                                    "the loop made no progress"
                                }
                            );
                        }
                    }
                    std::thread::sleep(cfg.poll);
                }
                watch.poll();
                // systemd keeps the watchdog armed while a unit stops, and the loop makes no
                // more progress: a teardown longer than WatchdogSec= (dropping locked memory and
                // shared-memory services; over a second on an emulated CPU) ended a clean
                // `systemctl stop` in SIGABRT, "Failed with result 'watchdog'". So the last
                // word also moves the watchdog out of the way; TimeoutStopSec= still bounds
                // the stop.
                if watchdog.is_some() {
                    notify(&[
                        sd_notify::NotifyState::Stopping,
                        sd_notify::NotifyState::WatchdogUsec(STOPPING_WATCHDOG_USEC),
                    ]);
                } else {
                    notify(&[sd_notify::NotifyState::Stopping]);
                }
            })?;
        Ok(Self {
            stop,
            thread: Some(thread),
        })
    }

    /// Asks the thread to send `STOPPING=1` and end, without waiting for it: the caller may
    /// have frames to send on time (the hal's shutdown) and this thread runs at normal
    /// priority.
    pub fn begin_stop(&self) {
        self.stop.store(true, Ordering::Relaxed);
    }

    /// Sends `STOPPING=1` and ends the thread, waiting for it.
    pub fn stop(mut self) {
        self.end();
    }

    fn end(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for Supervisor {
    fn drop(&mut self) {
        self.end();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rate_limit_passes_a_burst_per_window_and_counts_the_rest() {
        let t0 = Instant::now();
        let mut r = RateLimit::new(2, Duration::from_secs(10));
        assert_eq!(r.admit(t0), Some(0));
        assert_eq!(r.admit(t0), Some(0));
        assert_eq!(r.admit(t0 + Duration::from_secs(1)), None);
        assert_eq!(r.admit(t0 + Duration::from_secs(2)), None);
        assert_eq!(
            r.admit(t0 + Duration::from_secs(11)),
            Some(2),
            "a new window passes again and says how many were dropped"
        );
    }
}
