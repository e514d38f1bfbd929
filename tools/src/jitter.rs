//! `keel jitter`: the cyclictest of Keel. A thread set up exactly as the daemons set up their
//! tick threads (`keel_daemon::apply_realtime`: SCHED_FIFO, `mlockall`, pinning) sleeps to
//! absolute `CLOCK_MONOTONIC` deadlines with `keel_daemon::sleep_until`, as the controller does,
//! and records how late each wake-up is. Options follow cyclictest's where they make sense, the
//! histogram (`-h`) is printed in cyclictest's format, and `--beside-cyclictest` runs cyclictest
//! with the same settings in the same run, first one after the other, then both at once on two
//! cores (docs/tools.md).

use crate::attach::parse_duration;
use anyhow::{Context, bail};
use keel_daemon::RealtimeConfig;
use serde::Serialize;
use std::path::PathBuf;
use std::process::Command;
use std::time::Duration;

/// `keel jitter` options.
#[derive(Debug, Clone, clap::Args)]
#[command(
    disable_help_flag = true,
    after_help = "Examples:\n  keel jitter -p 75 -i 1000 -D 10s -m               # the controller's priority and period\n  keel jitter -p 75 -m -D 30s --beside-cyclictest   # Keel's loop beside cyclictest, same run\n  keel jitter -p 80 -a 1 -D 1m -h 400 -q > hist.txt # cyclictest-format histogram"
)]
pub struct JitterArgs {
    /// SCHED_FIFO priority of the measuring thread (0: the default scheduler).
    #[arg(short = 'p', long, default_value_t = 0)]
    pub priority: i32,
    /// Interval between wake-ups, µs.
    #[arg(short = 'i', long, default_value_t = 1000)]
    pub interval: u64,
    /// How long to measure: 10, 10s, 500ms, 2m, 1h.
    #[arg(short = 'D', long, value_parser = parse_duration, default_value = "10s")]
    pub duration: Duration,
    /// Pin the measuring thread to this CPU.
    #[arg(short = 'a', long)]
    pub affinity: Option<usize>,
    /// Lock all memory (`mlockall`).
    #[arg(short = 'm', long)]
    pub mlockall: bool,
    /// Print a histogram of wake-up latencies with this many 1-µs bins, in cyclictest's format.
    #[arg(short = 'h', long, value_name = "US")]
    pub histogram: Option<usize>,
    /// Print only the summary at the end (no progress line).
    #[arg(short = 'q', long)]
    pub quiet: bool,
    /// Also run cyclictest (rt-tests) with the same settings: after Keel's loop, then beside it
    /// on another core; prints both and the ratio of their p99s.
    #[arg(long)]
    pub beside_cyclictest: bool,
    /// The cyclictest to run (default: `$KEEL_CYCLICTEST`, else `cyclictest` on PATH).
    #[arg(long)]
    pub cyclictest: Option<PathBuf>,
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
    /// Print help.
    #[arg(long, action = clap::ArgAction::Help)]
    pub help: Option<bool>,
}

/// Wake-up latency statistics, µs.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Stats {
    /// Wake-ups measured.
    pub samples: u64,
    /// Smallest, µs.
    pub min_us: f64,
    /// Mean, µs.
    pub avg_us: f64,
    /// Median, µs.
    pub p50_us: f64,
    /// 99th percentile, µs.
    pub p99_us: f64,
    /// 99.9th percentile, µs.
    pub p999_us: f64,
    /// Largest, µs.
    pub max_us: f64,
    /// Wake-ups later than the next deadline (those deadlines were skipped, as the controller
    /// skips them).
    pub overruns: u64,
}

/// One run of Keel's loop.
#[derive(Debug, Clone)]
pub struct LoopRun {
    /// Latencies, ns, in wake-up order.
    pub latencies_ns: Vec<u64>,
    /// Overruns.
    pub overruns: u64,
    /// What the real-time set-up achieved.
    pub realtime: keel_daemon::RealtimeReport,
}

/// Runs Keel's loop timing on a thread of its own: real-time set-up as the daemons, then
/// `sleep_until` absolute deadlines every `interval_ns` for `duration`.
pub fn run_loop(rt: &RealtimeConfig, interval_ns: u64, duration: Duration) -> LoopRun {
    let rt = rt.clone();
    let n = (duration.as_nanos() as u64 / interval_ns.max(1)).max(1) as usize;
    std::thread::spawn(move || {
        // Allocated and touched before the loop, so the loop itself neither allocates nor
        // faults pages in (with -m they stay locked).
        let mut lat = vec![0u64; n];
        let realtime = keel_daemon::apply_realtime("keel jitter", &rt);
        let mut overruns = 0u64;
        let start = ipc_types::monotonic_ns();
        let end = start + duration.as_nanos() as u64;
        let mut deadline = start + interval_ns;
        let mut k = 0;
        while deadline <= end && k < n {
            keel_daemon::sleep_until(deadline);
            let wake = ipc_types::monotonic_ns();
            if wake < deadline {
                continue; // interrupted early (a signal): sleep again to the same deadline
            }
            lat[k] = wake - deadline;
            k += 1;
            deadline += interval_ns;
            if wake > deadline {
                overruns += 1;
                while deadline < wake {
                    deadline += interval_ns;
                }
            }
        }
        lat.truncate(k);
        LoopRun {
            latencies_ns: lat,
            overruns,
            realtime,
        }
    })
    .join()
    .expect("the measuring thread panicked")
}

/// Statistics of latencies in ns.
pub fn stats(latencies_ns: &[u64], overruns: u64) -> Stats {
    let mut v = latencies_ns.to_vec();
    v.sort_unstable();
    let q = |p: f64| -> f64 {
        if v.is_empty() {
            return 0.0;
        }
        let rank = ((p * v.len() as f64).ceil() as usize).clamp(1, v.len());
        v[rank - 1] as f64 / 1e3
    };
    Stats {
        samples: v.len() as u64,
        min_us: v.first().map_or(0.0, |x| *x as f64 / 1e3),
        avg_us: if v.is_empty() {
            0.0
        } else {
            v.iter().sum::<u64>() as f64 / v.len() as f64 / 1e3
        },
        p50_us: q(0.5),
        p99_us: q(0.99),
        p999_us: q(0.999),
        max_us: v.last().map_or(0.0, |x| *x as f64 / 1e3),
        overruns,
    }
}

/// cyclictest's histogram output (`-h N`) for one thread: one line per 1-µs bin, then the total,
/// min, avg and max latencies, the overflows and the cycles at which they happened.
pub fn cyclictest_histogram(latencies_ns: &[u64], bins: usize) -> String {
    use std::fmt::Write;
    let mut h = vec![0u64; bins];
    let mut overflow_at = Vec::new();
    for (cycle, ns) in latencies_ns.iter().enumerate() {
        let us = (*ns / 1000) as usize;
        if us < bins {
            h[us] += 1;
        } else {
            overflow_at.push(cycle);
        }
    }
    let s = stats(latencies_ns, 0);
    let mut out = String::from("# Histogram\n");
    for (i, n) in h.iter().enumerate() {
        let _ = writeln!(out, "{i:06} {n:06}");
    }
    let _ = writeln!(
        out,
        "# Total: {:09}",
        latencies_ns.len() - overflow_at.len()
    );
    let _ = writeln!(out, "# Min Latencies: {:05}", s.min_us as u64);
    let _ = writeln!(out, "# Avg Latencies: {:05}", s.avg_us as u64);
    let _ = writeln!(out, "# Max Latencies: {:05}", s.max_us as u64);
    let _ = writeln!(out, "# Histogram Overflows: {:05}", overflow_at.len());
    out.push_str("# Histogram Overflow at cycle number:\n# Thread 0:");
    // As cyclictest: the first 50, then how many others.
    for c in overflow_at.iter().take(50) {
        let _ = write!(out, " {c:05}");
    }
    if overflow_at.len() > 50 {
        let _ = write!(out, " # {:05} others", overflow_at.len() - 50);
    }
    out.push('\n');
    out
}

/// What cyclictest reported, read from its histogram output.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct CyclictestStats {
    /// As [`Stats`]; percentiles from its 1-µs histogram (`None` when they fall beyond it).
    pub samples: u64,
    /// Smallest, µs.
    pub min_us: f64,
    /// Mean, µs.
    pub avg_us: f64,
    /// Median, µs.
    pub p50_us: Option<f64>,
    /// 99th percentile, µs.
    pub p99_us: Option<f64>,
    /// 99.9th percentile, µs.
    pub p999_us: Option<f64>,
    /// Largest, µs.
    pub max_us: f64,
    /// Samples beyond the histogram.
    pub overflows: u64,
}

/// Parses cyclictest's `-h` output (one thread).
pub fn parse_cyclictest(out: &str) -> anyhow::Result<CyclictestStats> {
    let mut bins: Vec<u64> = Vec::new();
    let (mut min, mut avg, mut max, mut overflows) = (None, None, None, 0u64);
    let field = |l: &str, key: &str| -> Option<f64> {
        l.strip_prefix(key)
            .and_then(|r| r.split_whitespace().next())
            .and_then(|v| v.parse().ok())
    };
    for l in out.lines() {
        if let Some(v) = field(l, "# Min Latencies:") {
            min = Some(v);
        } else if let Some(v) = field(l, "# Avg Latencies:") {
            avg = Some(v);
        } else if let Some(v) = field(l, "# Max Latencies:") {
            max = Some(v);
        } else if let Some(v) = field(l, "# Histogram Overflows:") {
            overflows = v as u64;
        } else if !l.starts_with('#') {
            let mut it = l.split_whitespace();
            if let (Some(a), Some(b)) = (it.next(), it.next())
                && let (Ok(i), Ok(n)) = (a.parse::<usize>(), b.parse::<u64>())
            {
                if bins.len() <= i {
                    bins.resize(i + 1, 0);
                }
                bins[i] = n;
            }
        }
    }
    let (Some(min), Some(avg), Some(max)) = (min, avg, max) else {
        bail!("cyclictest printed no histogram summary:\n{out}");
    };
    let total: u64 = bins.iter().sum::<u64>() + overflows;
    let q = |p: f64| -> Option<f64> {
        let rank = ((p * total as f64).ceil() as u64).max(1);
        let mut seen = 0;
        for (i, n) in bins.iter().enumerate() {
            seen += n;
            if seen >= rank {
                return Some(i as f64);
            }
        }
        None
    };
    Ok(CyclictestStats {
        samples: total,
        min_us: min,
        avg_us: avg,
        p50_us: q(0.5),
        p99_us: q(0.99),
        p999_us: q(0.999),
        max_us: max,
        overflows,
    })
}

/// Finds cyclictest: `explicit`, `$KEEL_CYCLICTEST`, or `cyclictest` on PATH.
pub fn find_cyclictest(explicit: Option<&std::path::Path>) -> Result<PathBuf, String> {
    if let Some(p) = explicit {
        return if p.is_file() {
            Ok(p.to_path_buf())
        } else {
            Err(format!("--cyclictest {}: no such file", p.display()))
        };
    }
    if let Some(p) = std::env::var_os("KEEL_CYCLICTEST") {
        let p = PathBuf::from(p);
        return if p.is_file() {
            Ok(p)
        } else {
            Err(format!("KEEL_CYCLICTEST={}: no such file", p.display()))
        };
    }
    for dir in std::env::split_paths(&std::env::var_os("PATH").unwrap_or_default()) {
        let p = dir.join("cyclictest");
        if p.is_file() {
            return Ok(p);
        }
    }
    Err(
        "cyclictest is not installed: it comes with rt-tests (Debian/Ubuntu: `apt-get install \
         rt-tests`); or pass --cyclictest PATH"
            .into(),
    )
}

/// Histogram size cyclictest is run with, µs: large enough that its p99 is in it.
const CYCLICTEST_BINS: usize = 20_000;

/// Starts cyclictest with the same settings (one thread, histogram output).
fn spawn_cyclictest(
    bin: &std::path::Path,
    a: &JitterArgs,
    cpu: Option<usize>,
) -> anyhow::Result<std::process::Child> {
    let mut cmd = Command::new(bin);
    cmd.args(["-q", "-t", "1"])
        .arg(format!("-p{}", a.priority))
        .arg(format!("-i{}", a.interval))
        .arg(format!("-D{}", a.duration.as_secs_f64().ceil() as u64))
        .arg(format!(
            "-h{}",
            a.histogram.unwrap_or(0).max(CYCLICTEST_BINS)
        ));
    if a.mlockall {
        cmd.arg("-m");
    }
    if let Some(c) = cpu {
        cmd.arg(format!("-a{c}"));
    }
    cmd.stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .with_context(|| format!("starting {}", bin.display()))
}

fn finish_cyclictest(child: std::process::Child) -> anyhow::Result<CyclictestStats> {
    let out = child.wait_with_output()?;
    if !out.status.success() {
        bail!(
            "cyclictest failed ({}): {}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
        );
    }
    parse_cyclictest(&String::from_utf8_lossy(&out.stdout))
}

/// Keel's loop and cyclictest side by side.
#[derive(Debug, Clone, Serialize)]
pub struct Pair {
    /// CPU Keel's loop ran on (None: not pinned).
    pub keel_cpu: Option<usize>,
    /// CPU cyclictest ran on.
    pub cyclictest_cpu: Option<usize>,
    /// Keel's loop.
    pub keel: Stats,
    /// cyclictest.
    pub cyclictest: CyclictestStats,
    /// Keel's p99 over cyclictest's p99.
    pub p99_ratio: Option<f64>,
}

fn pair(keel: Stats, keel_cpu: Option<usize>, ct: CyclictestStats, ct_cpu: Option<usize>) -> Pair {
    let p99_ratio = ct.p99_us.filter(|p| *p > 0.0).map(|p| keel.p99_us / p);
    Pair {
        keel_cpu,
        cyclictest_cpu: ct_cpu,
        keel,
        cyclictest: ct,
        p99_ratio,
    }
}

/// The `--beside-cyclictest` part of the report.
#[derive(Debug, Clone, Serialize, Default)]
pub struct Beside {
    /// Whether cyclictest was found.
    pub available: bool,
    /// Why not, or why a phase was skipped.
    pub note: Option<String>,
    /// Keel's loop, then cyclictest, on the same settings.
    pub sequential: Option<Pair>,
    /// Both at once, on two different cores.
    pub concurrent: Option<Pair>,
}

/// The JSON report of `keel jitter`.
#[derive(Debug, Clone, Serialize)]
pub struct JitterReport {
    /// SCHED_FIFO priority asked for.
    pub priority: i32,
    /// Interval, µs.
    pub interval_us: u64,
    /// Duration of each measurement, s.
    pub duration_s: f64,
    /// CPU asked for.
    pub affinity: Option<usize>,
    /// mlockall asked for.
    pub mlockall: bool,
    /// SCHED_FIFO in force.
    pub fifo: bool,
    /// Memory locked.
    pub memory_locked: bool,
    /// Keel's loop (alone).
    pub keel: Stats,
    /// With `--beside-cyclictest`.
    pub beside_cyclictest: Option<Beside>,
}

fn rt_config(a: &JitterArgs, cpu: Option<usize>) -> RealtimeConfig {
    RealtimeConfig {
        fifo_priority: a.priority,
        lock_memory: a.mlockall,
        cpu,
        ..Default::default()
    }
}

/// Runs `keel jitter`.
pub fn run(a: &JitterArgs) -> anyhow::Result<()> {
    if a.interval == 0 {
        bail!("--interval must be at least 1 µs");
    }
    let interval_ns = a.interval * 1000;
    if !a.quiet && !a.json {
        eprintln!(
            "keel jitter: priority {}, interval {} µs, {:.1} s{}{}",
            a.priority,
            a.interval,
            a.duration.as_secs_f64(),
            a.affinity.map(|c| format!(", CPU {c}")).unwrap_or_default(),
            if a.mlockall { ", mlockall" } else { "" }
        );
    }
    let alone = run_loop(&rt_config(a, a.affinity), interval_ns, a.duration);
    let keel = stats(&alone.latencies_ns, alone.overruns);
    let beside = a.beside_cyclictest.then(|| beside(a, interval_ns, &keel));
    let beside = beside.transpose()?;
    let report = JitterReport {
        priority: a.priority,
        interval_us: a.interval,
        duration_s: a.duration.as_secs_f64(),
        affinity: a.affinity,
        mlockall: a.mlockall,
        fifo: alone.realtime.fifo,
        memory_locked: alone.realtime.memory_locked,
        keel,
        beside_cyclictest: beside,
    };
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        if let Some(bins) = a.histogram {
            print!("{}", cyclictest_histogram(&alone.latencies_ns, bins));
        }
        print_report(&report);
    }
    Ok(())
}

fn beside(a: &JitterArgs, interval_ns: u64, keel: &Stats) -> anyhow::Result<Beside> {
    let bin = match find_cyclictest(a.cyclictest.as_deref()) {
        Ok(b) => b,
        Err(why) => {
            return Ok(Beside {
                available: false,
                note: Some(why),
                ..Default::default()
            });
        }
    };
    if !a.quiet && !a.json {
        eprintln!("cyclictest ({}) with the same settings...", bin.display());
    }
    let ct = finish_cyclictest(spawn_cyclictest(&bin, a, a.affinity)?)?;
    let sequential = pair(keel.clone(), a.affinity, ct, a.affinity);
    let cpus = crate::sim::cpu::allowed_cpus();
    let keel_cpu = a.affinity.unwrap_or(cpus[0]);
    let Some(other) = cpus.iter().copied().find(|c| *c != keel_cpu) else {
        return Ok(Beside {
            available: true,
            note: Some("one CPU only: no concurrent run".into()),
            sequential: Some(sequential),
            concurrent: None,
        });
    };
    if !a.quiet && !a.json {
        eprintln!("both at once: Keel on CPU {keel_cpu}, cyclictest on CPU {other}...");
    }
    let child = spawn_cyclictest(&bin, a, Some(other))?;
    let run = run_loop(&rt_config(a, Some(keel_cpu)), interval_ns, a.duration);
    let ct = finish_cyclictest(child)?;
    Ok(Beside {
        available: true,
        note: None,
        sequential: Some(sequential),
        concurrent: Some(pair(
            stats(&run.latencies_ns, run.overruns),
            Some(keel_cpu),
            ct,
            Some(other),
        )),
    })
}

fn opt(v: Option<f64>) -> String {
    v.map_or_else(|| "beyond".into(), |v| format!("{v:.0}"))
}

fn print_report(r: &JitterReport) {
    let k = &r.keel;
    println!(
        "keel jitter: {} wake-ups every {} µs, SCHED_FIFO {} ({}), memory {}",
        k.samples,
        r.interval_us,
        r.priority,
        if r.fifo { "in force" } else { "not in force" },
        if r.memory_locked {
            "locked"
        } else {
            "not locked"
        }
    );
    println!(
        "  wake-up latency µs: min {:.1}  avg {:.1}  p50 {:.1}  p99 {:.1}  p99.9 {:.1}  max {:.1}; overruns {}",
        k.min_us, k.avg_us, k.p50_us, k.p99_us, k.p999_us, k.max_us, k.overruns
    );
    let Some(b) = &r.beside_cyclictest else {
        return;
    };
    if !b.available {
        println!(
            "  beside cyclictest: {}",
            b.note.as_deref().unwrap_or("not available")
        );
        return;
    }
    println!("  beside cyclictest (same priority, interval, duration, mlockall):");
    println!(
        "    {:<40} {:>6} {:>7} {:>7} {:>7} {:>8} {:>9}",
        "run", "min", "p50", "p99", "p99.9", "max", "p99 ratio"
    );
    for (name, p) in [
        ("one after the other", &b.sequential),
        ("at once, two cores", &b.concurrent),
    ] {
        let Some(p) = p else { continue };
        let cpu = |c: Option<usize>| c.map_or_else(|| "any".into(), |c| c.to_string());
        println!(
            "    {:<40} {:>6.0} {:>7.0} {:>7.0} {:>7.0} {:>8.0} {:>9}",
            format!("{name}: keel (CPU {})", cpu(p.keel_cpu)),
            p.keel.min_us,
            p.keel.p50_us,
            p.keel.p99_us,
            p.keel.p999_us,
            p.keel.max_us,
            p.p99_ratio.map_or("-".into(), |x| format!("{x:.2}"))
        );
        println!(
            "    {:<40} {:>6.0} {:>7} {:>7} {:>7} {:>8.0}",
            format!("{name}: cyclictest (CPU {})", cpu(p.cyclictest_cpu)),
            p.cyclictest.min_us,
            opt(p.cyclictest.p50_us),
            opt(p.cyclictest.p99_us),
            opt(p.cyclictest.p999_us),
            p.cyclictest.max_us
        );
    }
    if let Some(n) = &b.note {
        println!("    ({n})");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn our_histogram_reads_back_through_the_cyclictest_parser() {
        let lat: Vec<u64> = (0..1000u64).map(|k| (k % 50) * 1000 + 300).collect();
        let mut with_overflow = lat.clone();
        with_overflow.push(70_000);
        let text = cyclictest_histogram(&with_overflow, 60);
        assert!(text.starts_with("# Histogram\n000000 000020\n"), "{text}");
        assert!(text.contains("# Histogram Overflows: 00001"), "{text}");
        assert!(text.contains("# Thread 0: 01000"), "{text}");
        let s = parse_cyclictest(&text).unwrap();
        assert_eq!(s.samples, 1001);
        assert_eq!(s.overflows, 1);
        assert_eq!(s.min_us, 0.0);
        assert_eq!(s.max_us, 70.0);
        assert_eq!(s.p50_us, Some(25.0));
        assert_eq!(s.p99_us, Some(49.0));
    }

    #[test]
    fn stats_take_exact_ranks() {
        let lat: Vec<u64> = (1..=1000u64).map(|k| k * 1000).collect();
        let s = stats(&lat, 3);
        assert_eq!((s.p50_us, s.p99_us, s.p999_us), (500.0, 990.0, 999.0));
        assert_eq!((s.min_us, s.max_us, s.overruns), (1.0, 1000.0, 3));
    }
}
