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
//!   counters and flags between polls: each occurrence once, rate-limited ([`EventLog`]), and
//!   what the rate limit held back is written when its window ends.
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

/// How a line is logged.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Level {
    /// A condition cleared (commands arrive again, a joint answers again).
    Info,
    /// A safety event.
    Warn,
}

/// Each event kind at most `burst` times per `window`. A suppressed line is not lost: the
/// latest one is held back, and when its window ends (or the daemon stops) it is logged with
/// how long ago it happened and how many were suppressed before it, so the journal's last word
/// on every kind is the truth.
#[derive(Debug, Clone)]
pub struct RateLimit {
    burst: u32,
    window: Duration,
    window_start: Option<Instant>,
    in_window: u32,
    suppressed: u64,
    held: Option<Held>,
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
            held: None,
        }
    }

    /// Lines admitted in the current window.
    pub fn lines_in_window(&self) -> u32 {
        self.in_window
    }

    /// The line to log at `now`, if it passes: `line()` with the number of lines suppressed
    /// since the last one that passed. A line that does not pass is held back (only the
    /// latest is kept) for [`RateLimit::overdue`].
    pub fn offer(
        &mut self,
        now: Instant,
        level: Level,
        line: impl FnOnce() -> String,
    ) -> Option<(Level, String)> {
        match self.window_start {
            Some(t) if now.duration_since(t) < self.window => {}
            _ => {
                self.window_start = Some(now);
                self.in_window = 0;
            }
        }
        if self.in_window < self.burst {
            self.in_window += 1;
            // (A held line is superseded by this newer one; it is counted in the suffix.)
            self.held = None;
            Some((
                level,
                with_suppressed(line(), std::mem::take(&mut self.suppressed)),
            ))
        } else {
            self.suppressed += 1;
            self.held = Some(Held {
                level,
                text: line(),
                at: now,
            });
            None
        }
    }

    /// The held-back line, once the window it was suppressed in has ended at `now` (see
    /// [`RateLimit::flush`]). The next line opens a new window.
    pub fn overdue(&mut self, now: Instant) -> Option<Held> {
        let ended = self
            .window_start
            .is_none_or(|t| now.duration_since(t) >= self.window);
        if ended { self.flush(now) } else { None }
    }

    /// The held-back line at `now`, window or not (on the way down): the latest suppressed
    /// line, saying how long ago it happened and how many were suppressed before it.
    pub fn flush(&mut self, now: Instant) -> Option<Held> {
        let mut held = self.held.take()?;
        let before = std::mem::take(&mut self.suppressed).saturating_sub(1);
        self.window_start = None;
        self.in_window = 0;
        let ago = now.saturating_duration_since(held.at).as_secs_f64();
        held.text = if before > 0 {
            format!(
                "{} (held back {ago:.1} s by the rate limit; {before} similar lines suppressed before it)",
                held.text
            )
        } else {
            format!("{} (held back {ago:.1} s by the rate limit)", held.text)
        };
        Some(held)
    }
}

/// A line the rate limit held back.
#[derive(Debug, Clone, PartialEq)]
pub struct Held {
    /// Its level.
    pub level: Level,
    /// Its text (by [`RateLimit::flush`]: with when it happened).
    pub text: String,
    /// When it happened.
    pub at: Instant,
}

fn with_suppressed(line: String, suppressed: u64) -> String {
    if suppressed > 0 {
        format!("{line} ({suppressed} similar lines suppressed)")
    } else {
        line
    }
}

/// A daemon's safety-event log: one [`RateLimit`] per kind of event, lines prefixed with the
/// daemon's name. The supervisor writes out held-back lines ([`EventLog::catch_up`] every poll,
/// [`EventLog::flush`] on the way down).
#[derive(Debug, Clone)]
pub struct EventLog {
    who: &'static str,
    limits: Vec<RateLimit>,
}

impl EventLog {
    /// A log for `kinds` kinds of event of daemon `who`, each at most 5 lines per 10 s.
    pub fn new(who: &'static str, kinds: usize) -> Self {
        Self {
            who,
            limits: vec![RateLimit::new(5, Duration::from_secs(10)); kinds],
        }
    }

    /// Logs `line()` as an event of kind `kind` (an index below `kinds`), if its limit lets
    /// it pass.
    pub fn log(&mut self, kind: usize, level: Level, line: impl FnOnce() -> String) {
        if let Some(l) = self.limits[kind].offer(Instant::now(), level, line) {
            self.write(l);
        }
    }

    /// The limit of each kind (for tests: what it let through).
    pub fn limits(&self) -> &[RateLimit] {
        &self.limits
    }

    /// Logs the held-back lines whose window has ended, oldest first.
    pub fn catch_up(&mut self) {
        self.write_held(false);
    }

    /// Logs every held-back line, oldest first.
    pub fn flush(&mut self) {
        self.write_held(true);
    }

    fn write_held(&mut self, all: bool) {
        for h in self.held(Instant::now(), all) {
            self.write((h.level, h.text));
        }
    }

    /// The held-back lines due at `now` (`all`: window or not), in the order they happened:
    /// "not answering" held back, then "answering again", is not written the other way round.
    fn held(&mut self, now: Instant, all: bool) -> Vec<Held> {
        let mut due: Vec<Held> = self
            .limits
            .iter_mut()
            .filter_map(|l| if all { l.flush(now) } else { l.overdue(now) })
            .collect();
        due.sort_by_key(|h| h.at);
        due
    }

    fn write(&self, (level, text): (Level, String)) {
        match level {
            Level::Info => tracing::info!("{}: {text}", self.who),
            Level::Warn => tracing::warn!("{}: {text}", self.who),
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
    /// Looks for safety events since the last call and logs them (through its [`EventLog`]).
    fn poll(&mut self);
    /// The `STATUS=` text: the loop's counters.
    fn status(&mut self) -> String;
    /// The log `poll` writes to, whose held-back lines the supervisor writes out.
    fn events(&mut self) -> &mut EventLog;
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
                    watch.events().catch_up();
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
                watch.events().flush();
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
        let s = Duration::from_secs;
        let mut r = RateLimit::new(2, s(10));
        let line = |n: u32| move || format!("trip {n}");
        assert_eq!(r.offer(t0, Level::Warn, line(1)).unwrap().1, "trip 1");
        assert_eq!(r.offer(t0, Level::Warn, line(2)).unwrap().1, "trip 2");
        assert_eq!(r.offer(t0 + s(1), Level::Warn, line(3)), None);
        assert_eq!(r.offer(t0 + s(2), Level::Warn, line(4)), None);
        assert_eq!(r.overdue(t0 + s(9)), None, "the window has not ended");
        assert_eq!(
            r.offer(t0 + s(11), Level::Warn, line(5)).unwrap().1,
            "trip 5 (2 similar lines suppressed)",
            "a new window passes again and says how many were dropped"
        );
        assert_eq!(r.overdue(t0 + s(30)), None, "nothing was held back");
    }

    #[test]
    fn held_lines_of_several_kinds_come_out_in_the_order_they_happened() {
        let t0 = Instant::now();
        let ms = Duration::from_millis;
        let mut log = EventLog::new("test", 2);
        let (silent, back) = (0, 1);
        // Each kind used up its five lines early on.
        for k in 0..5 {
            let _ = log.limits[silent].offer(t0 + ms(k), Level::Warn, || "silent".into());
            let _ = log.limits[back].offer(t0 + ms(k), Level::Info, || "back".into());
        }
        // Then: silent (held), back (held), silent again (held, the latest of its kind).
        let _ = log.limits[silent].offer(t0 + ms(1000), Level::Warn, || "silent A".into());
        let _ = log.limits[back].offer(t0 + ms(2000), Level::Info, || "back B".into());
        let _ = log.limits[silent].offer(t0 + ms(3000), Level::Warn, || "silent C".into());
        assert!(log.held(t0 + ms(9000), false).is_empty(), "the windows run");
        let order: Vec<(Level, Instant)> = log
            .held(t0 + ms(10_000), false)
            .into_iter()
            .map(|h| (h.level, h.at))
            .collect();
        assert_eq!(
            order,
            [(Level::Info, t0 + ms(2000)), (Level::Warn, t0 + ms(3000))],
            "back B, then silent C: the joint's last word is that it is silent"
        );
    }

    #[test]
    fn a_suppressed_line_is_written_when_its_window_ends_even_if_nothing_follows() {
        let t0 = Instant::now();
        let s = Duration::from_secs;
        let mut r = RateLimit::new(1, s(10));
        assert!(r.offer(t0, Level::Warn, || "trip 1".into()).is_some());
        assert_eq!(r.offer(t0 + s(1), Level::Info, || "back".into()), None);
        assert_eq!(r.offer(t0 + s(2), Level::Warn, || "trip 2".into()), None);
        assert_eq!(r.overdue(t0 + s(5)), None);
        assert_eq!(
            r.overdue(t0 + s(10)),
            Some(Held {
                level: Level::Warn,
                text: "trip 2 (held back 8.0 s by the rate limit; 1 similar lines suppressed before it)"
                    .into(),
                at: t0 + s(2),
            }),
            "the latest held line, with when it happened and what it stands for"
        );
        assert_eq!(r.overdue(t0 + s(20)), None, "written once");
        assert!(
            r.offer(t0 + s(11), Level::Warn, || "trip 3".into())
                .is_some(),
            "the next line opens a window of its own"
        );
        assert_eq!(r.offer(t0 + s(12), Level::Warn, || "trip 4".into()), None);
        assert_eq!(
            r.flush(t0 + s(13)).map(|h| h.text),
            Some("trip 4 (held back 1.0 s by the rate limit)".into()),
            "on the way down the held line goes out before its window ends"
        );
        assert_eq!(r.flush(t0 + s(14)), None);
    }
}
