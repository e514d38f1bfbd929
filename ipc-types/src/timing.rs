//! The daemons' self-timing: fixed-size latency histograms recorded on the tick paths and
//! published, cumulative since start, as [`TimingSample`]s on the `timing` ring
//! ([`crate::services::TIMING_RING`]) every [`PUBLISH_EVERY`] cycles.
//!
//! The bins are log-linear in microseconds and part of the wire contract: values below 8 µs
//! have a bin per microsecond; above, each octave `[2^o, 2^(o+1))` µs is split into 8 equal bins
//! (at most 12.5 % wide), up to 2^20 µs (about 1 s); larger values go to the last bin. Recording
//! is a few integer operations and never allocates, so the hal and the controller time every
//! cycle (docs/tools.md).

use crate::Header;
use iceoryx2::prelude::ZeroCopySend;

/// Bins of a [`TimingHistogram`].
pub const TIMING_BINS: usize = 144;
/// Cycles between two publications of a daemon's histograms.
pub const PUBLISH_EVERY: u64 = 100;

/// Which process measured a [`TimingSample`].
pub mod source {
    /// keel-hal.
    pub const HAL: u32 = 1;
    /// keel-controller.
    pub const CONTROLLER: u32 = 2;
}

/// What a [`TimingSample`] measures.
pub mod metric {
    /// Wake-up lateness. Controller: wake-up minus the absolute deadline it slept to (real
    /// time), or minus the joint state's stamp (lockstep). Hal: start of the cycle minus what
    /// should have started it (the command's stamp, or the period's deadline when no command
    /// came).
    pub const WAKEUP: u32 = 1;
    /// Controller: wake-up to command published.
    pub const COMPUTE: u32 = 2;
    /// Hal: last command frame sent to the last reply in (real time), or to the plant's
    /// answer (lockstep).
    pub const REPLY_RTT: u32 = 3;
    /// Hal: joint state published to the command computed from it taken up by the hal.
    pub const TURNAROUND: u32 = 4;
    /// Hal: the whole cycle, start to joint state published.
    pub const CYCLE: u32 = 5;

    /// A short name for a metric (for tools).
    pub fn name(m: u32) -> &'static str {
        match m {
            WAKEUP => "wakeup",
            COMPUTE => "compute",
            REPLY_RTT => "reply_rtt",
            TURNAROUND => "turnaround",
            CYCLE => "cycle",
            _ => "unknown",
        }
    }
}

/// The bin of a value in nanoseconds. allocates: no, blocks: no.
pub fn bin_of(ns: u64) -> usize {
    let us = ns / 1000;
    if us < 8 {
        return us as usize;
    }
    let octave = 63 - us.leading_zeros() as usize; // >= 3
    let sub = ((us >> (octave - 3)) & 7) as usize;
    (8 + (octave - 3) * 8 + sub).min(TIMING_BINS - 1)
}

/// The lower edge of bin `b`, µs (the last bin also holds everything above its edge).
pub fn bin_lower_us(b: usize) -> u64 {
    if b < 8 {
        return b as u64;
    }
    let octave = (b - 8) / 8 + 3;
    let sub = ((b - 8) % 8) as u64;
    (8 + sub) << (octave - 3)
}

/// The upper edge of bin `b`, µs.
pub fn bin_upper_us(b: usize) -> u64 {
    if b + 1 < TIMING_BINS {
        bin_lower_us(b + 1)
    } else {
        u64::MAX
    }
}

/// A latency histogram with fixed bins ([`bin_of`]), count, sum, min and max.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("keel::TimingHistogram")]
#[repr(C)]
pub struct TimingHistogram {
    /// Values recorded.
    pub count: u64,
    /// Their sum, ns.
    pub sum_ns: u64,
    /// Smallest, ns (`u64::MAX` while empty).
    pub min_ns: u64,
    /// Largest, ns.
    pub max_ns: u64,
    /// Counts per bin.
    pub bins: [u32; TIMING_BINS],
}

impl Default for TimingHistogram {
    fn default() -> Self {
        Self {
            count: 0,
            sum_ns: 0,
            min_ns: u64::MAX,
            max_ns: 0,
            bins: [0; TIMING_BINS],
        }
    }
}

impl TimingHistogram {
    /// Records one value. allocates: no, blocks: no.
    pub fn record(&mut self, ns: u64) {
        self.count += 1;
        self.sum_ns = self.sum_ns.saturating_add(ns);
        self.min_ns = self.min_ns.min(ns);
        self.max_ns = self.max_ns.max(ns);
        let b = &mut self.bins[bin_of(ns)];
        *b = b.saturating_add(1);
    }

    /// The value at quantile `q` (0..=1), µs: the upper edge of the bin that holds it, capped
    /// at the maximum (so it never understates). `None` while empty.
    pub fn quantile_us(&self, q: f64) -> Option<f64> {
        if self.count == 0 {
            return None;
        }
        let rank = ((q.clamp(0.0, 1.0) * self.count as f64).ceil() as u64).max(1);
        let mut seen = 0u64;
        for (b, n) in self.bins.iter().enumerate() {
            seen += u64::from(*n);
            if seen >= rank {
                let upper = bin_upper_us(b) as f64;
                return Some(upper.min(self.max_ns as f64 / 1e3));
            }
        }
        Some(self.max_ns as f64 / 1e3)
    }

    /// Mean, µs.
    pub fn mean_us(&self) -> Option<f64> {
        (self.count > 0).then(|| self.sum_ns as f64 / self.count as f64 / 1e3)
    }
}

/// A daemon's histogram of one metric, cumulative since the daemon started.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("keel::TimingSample")]
#[repr(C)]
pub struct TimingSample {
    /// Sequence (per source and metric) and timestamp.
    pub header: Header,
    /// [`source`] of the measurement.
    pub source: u32,
    /// [`metric`] measured.
    pub metric: u32,
    /// The daemon's cycle (tick) count when published.
    pub cycles: u64,
    /// The histogram.
    pub histogram: TimingHistogram,
}

/// A daemon's set of histograms: one per metric it measures, published together every
/// [`PUBLISH_EVERY`] cycles. `N` is the number of metrics.
#[derive(Debug, Clone, Copy)]
pub struct LoopTimer<const N: usize> {
    source: u32,
    metrics: [u32; N],
    histograms: [TimingHistogram; N],
    cycles: u64,
    seq: u64,
}

impl<const N: usize> LoopTimer<N> {
    /// Histograms of `metrics` measured by `source`.
    pub fn new(source: u32, metrics: [u32; N]) -> Self {
        Self {
            source,
            metrics,
            histograms: [TimingHistogram::default(); N],
            cycles: 0,
            seq: 0,
        }
    }

    /// Records `ns` for the metric at index `i` of `metrics`. allocates: no, blocks: no.
    pub fn record(&mut self, i: usize, ns: u64) {
        self.histograms[i].record(ns);
    }

    /// The histogram of the metric at index `i`.
    pub fn histogram(&self, i: usize) -> &TimingHistogram {
        &self.histograms[i]
    }

    /// Ends a cycle; every [`PUBLISH_EVERY`] cycles (and when `force`) pushes every histogram
    /// to `ring`. allocates: no, blocks: no.
    pub fn end_cycle(&mut self, ring: &crate::ring::ShmRing<TimingSample>, force: bool) {
        self.cycles += 1;
        if force || self.cycles.is_multiple_of(PUBLISH_EVERY) {
            self.seq += 1;
            let stamp_ns = crate::monotonic_ns();
            for (m, h) in self.metrics.iter().zip(&self.histograms) {
                ring.push(&TimingSample {
                    header: Header {
                        seq: self.seq,
                        stamp_ns,
                    },
                    source: self.source,
                    metric: *m,
                    cycles: self.cycles,
                    histogram: *h,
                });
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bins_are_contiguous_and_hold_their_values() {
        assert_eq!(bin_lower_us(0), 0);
        for b in 0..TIMING_BINS - 1 {
            assert!(bin_lower_us(b) < bin_lower_us(b + 1), "bin {b}");
            assert_eq!(bin_of(bin_lower_us(b) * 1000), b, "lower edge of bin {b}");
            assert_eq!(bin_of(bin_lower_us(b + 1) * 1000 - 1), b, "top of bin {b}");
        }
        // Above 8 µs no bin is wider than an eighth of its lower edge.
        for b in 8..TIMING_BINS - 1 {
            let (lo, hi) = (bin_lower_us(b), bin_lower_us(b + 1));
            assert!((hi - lo) * 8 <= lo, "bin {b}: {lo}..{hi}");
        }
        assert_eq!(bin_of(u64::MAX), TIMING_BINS - 1);
        assert_eq!(bin_lower_us(TIMING_BINS - 1), 15 << 16); // the top eighth below 2^20 µs
    }

    #[test]
    fn quantiles_never_understate_and_stay_within_a_bin() {
        let mut h = TimingHistogram::default();
        assert_eq!(h.quantile_us(0.5), None);
        for us in 1..=1000u64 {
            h.record(us * 1000 + 500);
        }
        let p50 = h.quantile_us(0.5).unwrap();
        assert!((500.0..=500.0 * 1.125 + 1.0).contains(&p50), "{p50}");
        let p99 = h.quantile_us(0.99).unwrap();
        assert!((990.0..=990.0 * 1.125 + 1.0).contains(&p99), "{p99}");
        assert_eq!(h.quantile_us(1.0).unwrap(), 1000.5);
        assert_eq!(h.count, 1000);
        assert_eq!(h.min_ns, 1500);
        assert!((h.mean_us().unwrap() - 501.0).abs() < 1e-9);
    }
}
