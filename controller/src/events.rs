//! The controller's safety events and `STATUS=` line, found by the supervisor thread (see
//! `keel_daemon::supervisor`) in the telemetry the loop publishes every tick: mode changes (the
//! hal lost and back, a fault and its cause, stale joints), and bursts of overruns. Each is
//! logged once per occurrence, rate-limited. Nothing here runs on the tick thread.

use ipc_types::ring::{Pop, RingReader, ShmRing};
use ipc_types::services as svc;
use ipc_types::{ControllerMode, ControllerTelemetry, FaultCode};
use keel_daemon::supervisor::{EventLog, Level, Watch};
use std::time::{Duration, Instant};

/// Overruns within [`BURST_WINDOW`] that make a burst worth a line.
pub const BURST_OVERRUNS: u64 = 3;
/// The window over which overruns are counted.
pub const BURST_WINDOW: Duration = Duration::from_secs(1);

#[derive(Debug, Clone, Copy)]
enum Kind {
    HalLost,
    HalBack,
    Fault,
    FaultCleared,
    Holding,
    Overruns,
}
const KINDS: usize = 6;

/// The controller's [`Watch`]: a reader of its own telemetry ring.
pub struct ControllerWatch {
    instance: String,
    hal_lost_ticks: u32,
    ring: Option<RingReader<ControllerTelemetry>>,
    last: Option<ControllerTelemetry>,
    window: (Instant, u64),
    events: EventLog,
}

impl ControllerWatch {
    /// A watch of the controller on `instance` (whose `hal_lost_ticks` it names in its lines).
    pub fn new(instance: &str, hal_lost_ticks: u32) -> Self {
        Self {
            instance: instance.to_string(),
            hal_lost_ticks,
            ring: None,
            last: None,
            window: (Instant::now(), 0),
            events: EventLog::new("controller", KINDS),
        }
    }

    fn log(&mut self, kind: Kind, warn: bool, line: impl FnOnce() -> String) {
        let level = if warn { Level::Warn } else { Level::Info };
        self.events.log(kind as usize, level, line);
    }

    /// Logs what changed from `prev` to `now` (consecutive telemetry samples).
    fn compare(&mut self, prev: &ControllerTelemetry, now: &ControllerTelemetry) {
        let (was, is) = (
            ControllerMode::from_u32(prev.mode),
            ControllerMode::from_u32(now.mode),
        );
        if was == is {
            return;
        }
        let ticks = self.hal_lost_ticks;
        match is {
            ControllerMode::HalLost => self.log(Kind::HalLost, true, || {
                format!(
                    "no joint state for {ticks} ticks: the hal is lost; not commanding until a hal answers again"
                )
            }),
            ControllerMode::Fault => {
                if was == ControllerMode::HalLost {
                    self.log(Kind::HalBack, false, || {
                        "a hal answers again, but the controller does not balance (below)".into()
                    });
                }
                let (code, joint) = (now.fault, now.fault_joint);
                self.log(Kind::Fault, true, || {
                    let code = FaultCode::from_u32(code).unwrap_or_default();
                    let waits = if code == FaultCode::NotStanding {
                        " (the robot does not stand: balancing starts once it does)"
                    } else {
                        ""
                    };
                    format!(
                        "fault {code:?} (joint/leg {joint}): not commanding, the hal's watchdog damps{waits}"
                    )
                })
            }
            ControllerMode::Holding => self.log(Kind::Holding, true, || {
                "joint data stale: holding the last command".into()
            }),
            ControllerMode::Balancing | ControllerMode::Starting => {
                if was == ControllerMode::HalLost {
                    self.log(Kind::HalBack, false, || {
                        "a hal answers again: balancing afresh from its measured joints".into()
                    });
                } else if was == ControllerMode::Fault {
                    self.log(Kind::FaultCleared, false, || "fault cleared: balancing".into());
                }
            }
        }
    }

    fn overruns(&mut self, now: &ControllerTelemetry) {
        let t = Instant::now();
        if t.duration_since(self.window.0) >= BURST_WINDOW {
            let burst = now.overruns.saturating_sub(self.window.1);
            if burst >= BURST_OVERRUNS {
                let total = now.overruns;
                self.log(Kind::Overruns, true, || {
                    format!(
                        "overrun burst: {burst} missed deadlines in the last {:.1} s (total {total})",
                        BURST_WINDOW.as_secs_f64()
                    )
                });
            }
            self.window = (t, now.overruns);
        }
    }
}

impl Watch for ControllerWatch {
    fn poll(&mut self) {
        if self.ring.is_none() {
            self.ring = ShmRing::<ControllerTelemetry>::open(
                &self.instance,
                svc::TELEMETRY_RING,
                svc::STREAM_CAPACITY,
            )
            .ok()
            .map(ShmRing::into_reader);
        }
        loop {
            let sample = match self.ring.as_mut().map(RingReader::pop) {
                Some(Pop::Sample(s)) => s,
                Some(Pop::Lost(_)) => continue,
                _ => break,
            };
            // (Before its first sample the loop was starting: a first sample in Fault is logged.)
            let prev = self.last.unwrap_or(ControllerTelemetry {
                mode: ControllerMode::Starting as u32,
                ..Default::default()
            });
            self.compare(&prev, &sample);
            self.last = Some(sample);
        }
        if let Some(now) = self.last {
            self.overruns(&now);
        }
    }

    fn events(&mut self) -> &mut EventLog {
        &mut self.events
    }

    fn status(&mut self) -> String {
        let Some(t) = self.last else {
            return "starting".into();
        };
        format!(
            "{:?}; ticks {}, overruns {}, stale ticks {}, state seq {}",
            ControllerMode::from_u32(t.mode),
            t.tick,
            t.overruns,
            t.stale_ticks,
            t.state_seq
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tel(mode: ControllerMode) -> ControllerTelemetry {
        ControllerTelemetry {
            mode: mode as u32,
            ..Default::default()
        }
    }

    #[test]
    fn mode_changes_are_noticed_once_per_occurrence() {
        let mut w = ControllerWatch::new("unused", 50);
        let count = |w: &ControllerWatch, k: Kind| w.events.limits()[k as usize].lines_in_window();
        w.compare(
            &tel(ControllerMode::Balancing),
            &tel(ControllerMode::HalLost),
        );
        w.compare(&tel(ControllerMode::HalLost), &tel(ControllerMode::HalLost));
        assert_eq!(count(&w, Kind::HalLost), 1);
        w.compare(
            &tel(ControllerMode::HalLost),
            &tel(ControllerMode::Balancing),
        );
        assert_eq!(count(&w, Kind::HalBack), 1);
        w.compare(&tel(ControllerMode::Balancing), &tel(ControllerMode::Fault));
        assert_eq!(count(&w, Kind::Fault), 1);
        assert_eq!(count(&w, Kind::FaultCleared), 0);
    }
}
