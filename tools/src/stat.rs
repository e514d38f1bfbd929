//! `keel stat`: a live view of a running instance (a robot, or a `keel sim` in another
//! terminal), refreshed in place on a terminal and as plain blocks of lines (or JSON lines)
//! when piped: loop rates, wake-up and compute percentiles, overruns, watchdog trips, stale
//! replies, bus load per bus, per-joint state against its limits, and balance. It reads what
//! the daemons publish (rings and boards) and adds nothing to their ticks.

use crate::attach::{self, Attached};
use hdrhistogram::Histogram;
use ipc_types::timing::{TimingSample, metric, source};
use serde_json::{Value, json};
use std::collections::BTreeMap;
use std::io::{IsTerminal, Write};
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// `keel stat` options.
#[derive(Debug, Clone, clap::Args)]
#[command(
    after_help = "Examples:\n  keel stat                           # the instance `default`, or the only one running\n  keel stat --instance sim4242        # the name `keel sim` prints at start\n  keel stat --count 5 --json | jq .   # five refreshes as JSON lines"
)]
pub struct StatArgs {
    /// Instance to attach to (default: `default`, or the only one running).
    #[arg(long)]
    pub instance: Option<String>,
    /// Robot config (joint names and limits, bus bit rates); the reference robot when absent.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Seconds between refreshes.
    #[arg(long, default_value_t = 0.5)]
    pub interval: f64,
    /// Stop after this many refreshes (default: until Ctrl-C or the instance stops).
    #[arg(long)]
    pub count: Option<u64>,
    /// Print one JSON object per refresh.
    #[arg(long)]
    pub json: bool,
}

fn hist() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 10_000_000_000, 3).expect("valid bounds")
}

fn pct(h: &Histogram<u64>) -> Value {
    if h.is_empty() {
        return Value::Null;
    }
    json!({
        "p50_us": h.value_at_quantile(0.5) as f64 / 1e3,
        "p99_us": h.value_at_quantile(0.99) as f64 / 1e3,
        "max_us": h.max() as f64 / 1e3,
    })
}

/// One refresh window.
struct Window {
    started: Instant,
    ticks: u64,
    cycles: u64,
    wake: Histogram<u64>,
    compute: Histogram<u64>,
    hal_wake: Histogram<u64>,
    reply: Histogram<u64>,
    bus_bits: BTreeMap<String, u64>,
    bus_frames: BTreeMap<String, u64>,
}

impl Window {
    fn new() -> Self {
        Self {
            started: Instant::now(),
            ticks: 0,
            cycles: 0,
            wake: hist(),
            compute: hist(),
            hal_wake: hist(),
            reply: hist(),
            bus_bits: BTreeMap::new(),
            bus_frames: BTreeMap::new(),
        }
    }
}

/// Runs `keel stat`.
pub fn run(a: &StatArgs) -> anyhow::Result<()> {
    keel_daemon::install_termination_handler();
    let instance = attach::resolve_instance(a.instance.as_deref())?;
    attach::wait_live(&instance, Duration::from_secs(5))?;
    let (text, origin) = crate::sim::robot_config_text(a.config.as_deref())?;
    let robot = keel_robot::RobotConfig::from_toml(&text, &origin)?;
    let mut att = Attached::open(&instance, false, None)?;
    let tty = std::io::stdout().is_terminal() && !a.json;
    let mut last_tel = None;
    let mut last_hal: Option<ipc_types::HalTelemetry> = None;
    let mut last_truth = None;
    let mut timing: BTreeMap<(u32, u32), TimingSample> = BTreeMap::new();
    let mut refreshes = 0u64;
    let mut last_seen = Instant::now();
    let mut w = Window::new();
    let rate_hz = keel_hal::config::HalConfig::from_robot(&robot)?.rate_hz;
    let bitrate = |bus: &str| -> u32 {
        robot
            .buses
            .iter()
            .find(|b| b.interface.trim_start_matches("shm:") == bus || b.name == bus)
            .map_or(1_000_000, |b| b.bitrate_bps)
    };
    loop {
        att.telemetry.drain(|t| {
            w.ticks += 1;
            let _ = w.wake.record(t.wakeup_latency_ns.max(1));
            let _ = w.compute.record(t.compute_ns.max(1));
            last_tel = Some(t);
        });
        let mut any = false;
        att.hal.drain(|h| {
            any = true;
            w.cycles += 1;
            let _ = w.hal_wake.record(h.wake_lateness_ns.max(1));
            let _ = w.reply.record(h.reply_wait_ns.max(1));
            last_hal = Some(h);
        });
        if any {
            last_seen = Instant::now();
        }
        if let Some(tr) = att.truth.as_mut() {
            tr.drain(|t| last_truth = Some(t));
        }
        att.timing.drain(|t| {
            timing.insert((t.source, t.metric), t);
        });
        for (bus, s) in &mut att.can {
            let (bits, frames) = (
                w.bus_bits.entry(bus.clone()).or_default(),
                w.bus_frames.entry(bus.clone()).or_default(),
            );
            let (lost_before, mut seen, mut seen_bits) = (s.lost, 0u64, 0u64);
            s.drain(|f| {
                seen_bits += u64::from(keel_hal::busload::frame_bits(f.len));
                seen += 1;
            });
            // Frames this reader fell too far behind to see were on the bus all the same:
            // count them, at the mean size of those seen (a lockstep run outpaces a viewer).
            let lost = s.lost - lost_before;
            *frames += seen + lost;
            *bits += seen_bits + (seen_bits * lost).checked_div(seen).unwrap_or(0);
        }
        let elapsed = w.started.elapsed().as_secs_f64();
        if elapsed >= a.interval {
            let v = view(
                &instance, &robot, &att, &w, elapsed, last_tel, last_hal, last_truth, &timing,
                &bitrate, rate_hz,
            );
            if a.json {
                println!("{}", serde_json::to_string(&v)?);
            } else {
                let text = render(&v);
                if tty {
                    print!("\x1b[H\x1b[2J{text}");
                } else {
                    println!("{text}");
                }
            }
            std::io::stdout().flush()?;
            refreshes += 1;
            w = Window::new();
            if a.count.is_some_and(|c| refreshes >= c) {
                return Ok(());
            }
        }
        if keel_daemon::terminate_requested() {
            return Ok(());
        }
        if last_seen.elapsed() > Duration::from_secs(2) {
            eprintln!("keel stat: instance {instance} stopped publishing");
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// The figures of one refresh, as JSON (rendered as text on a terminal).
#[allow(clippy::too_many_arguments)]
fn view(
    instance: &str,
    robot: &keel_robot::RobotConfig,
    att: &Attached,
    w: &Window,
    elapsed: f64,
    tel: Option<ipc_types::ControllerTelemetry>,
    hal: Option<ipc_types::HalTelemetry>,
    truth: Option<ipc_types::PlantTruth>,
    timing: &BTreeMap<(u32, u32), TimingSample>,
    bitrate: &dyn Fn(&str) -> u32,
    rate_hz: f64,
) -> Value {
    // The boards are the service user's alone: a monitor of its group shows the rest.
    let boards = att.boards.as_ref().ok();
    let (joints, hal_flags) = match boards {
        Some(b) => {
            let state = b.states.read();
            let command = b.commands.read();
            let n = (state.joint_count as usize).min(robot.joints.len());
            let joints = (0..n)
                .map(|i| {
                    let j = &robot.joints[i];
                    let s = &state.joints[i];
                    let c = &command.joints[i];
                    let near = |v: f64, lo: f64, hi: f64| (v - lo).min(hi - v) < 0.05 * (hi - lo);
                    json!({
                        "name": j.name, "position_rad": s.position_rad, "velocity_rad_s": s.velocity_rad_s,
                        "torque_nm": s.torque_nm,
                        "status": crate::channels::status_name(s.status()),
                        "limits_rad": [j.position_min_rad, j.position_max_rad],
                        "torque_limit_nm": j.torque_limit_nm(),
                        "near_position_limit": near(s.position_rad, j.position_min_rad, j.position_max_rad),
                        "torque_ff_command_nm": c.torque_ff_nm,
                    })
                })
                .collect::<Vec<Value>>();
            (
                Value::from(joints),
                crate::channels::hal_flag_names(state.hal_flags).into(),
            )
        }
        None => (Value::Null, Value::Null),
    };
    let buses: Vec<Value> = w
        .bus_bits
        .iter()
        .map(|(b, bits)| {
            // Per control period, so that it means the same in lockstep: the bits one cycle puts
            // on the bus over what the bus carries in one period.
            let per_cycle = *bits as f64 / w.cycles.max(1) as f64;
            json!({
                "bus": b, "frames_per_s": w.bus_frames[b] as f64 / elapsed,
                "frames_per_cycle": w.bus_frames[b] as f64 / w.cycles.max(1) as f64,
                "load": per_cycle * rate_hz / f64::from(bitrate(b)),
            })
        })
        .collect();
    let self_timing: Vec<Value> = timing
        .values()
        .map(|t| {
            json!({
                "source": if t.source == source::HAL { "hal" } else { "controller" },
                "metric": metric::name(t.metric), "count": t.histogram.count,
                "p50_us": t.histogram.quantile_us(0.5), "p99_us": t.histogram.quantile_us(0.99),
                "p999_us": t.histogram.quantile_us(0.999),
                "max_us": t.histogram.max_ns as f64 / 1e3,
            })
        })
        .collect();
    let counters = hal.map(|h| h.counters).unwrap_or_default();
    json!({
        "instance": instance,
        "monotonic_s": ipc_types::monotonic_ns() as f64 / 1e9,
        "window_s": elapsed,
        "controller": {
            "rate_hz": w.ticks as f64 / elapsed,
            "wakeup": pct(&w.wake), "compute": pct(&w.compute),
            "overruns": tel.map(|t| t.overruns), "stale_ticks": tel.map(|t| t.stale_ticks),
            "mode": tel.map(|t| crate::channels::mode_name(t.mode)),
        },
        "hal": {
            "rate_hz": w.cycles as f64 / elapsed,
            "flags": hal_flags,
            "wakeup": pct(&w.hal_wake), "reply_wait": pct(&w.reply),
            "watchdog_trips": counters.watchdog_trips, "stale_replies": counters.stale_replies,
            "joint_loss_trips": counters.joint_loss_trips, "frames_tx": counters.frames_tx,
            "frames_rx": counters.frames_rx, "frames_unknown": counters.frames_unknown,
            "frames_malformed": counters.frames_malformed, "send_errors": counters.send_errors,
        },
        "self_timing": self_timing,
        "buses": buses,
        "joints": joints,
        "boards": att.boards.as_ref().err(),
        "balance": tel.map(|t| json!({
            "com": t.com_m, "com_vel": t.com_vel_m_s, "zmp_estimated": t.zmp_estimated_m,
            "zmp_desired": t.zmp_desired_m, "zmp_margin_m": t.zmp_margin_m,
            "capture_point": t.capture_point_m, "capture_point_margin_m": t.capture_point_margin_m,
            "phase": crate::channels::phase_name(t.phase),
            "fault": crate::channels::fault_name(t.fault), "fault_joint": t.fault_joint,
            "mode": crate::channels::mode_name(t.mode), "steps_taken": t.steps_taken,
            "observer_force_n": t.observer_force_n,
        })),
        "plant": truth.map(|t| json!({"sim_time_s": t.sim_time_s, "fell": t.fell != 0})),
    })
}

fn us(v: &Value, key: &str) -> String {
    v[key]
        .as_f64()
        .map_or_else(|| "-".into(), |x| format!("{x:.0}"))
}

fn triple(v: &Value) -> String {
    if v.is_null() {
        return "-".into();
    }
    format!(
        "{}/{}/{}",
        us(v, "p50_us"),
        us(v, "p99_us"),
        us(v, "max_us")
    )
}

/// The text of one refresh.
fn render(v: &Value) -> String {
    use std::fmt::Write;
    let mut o = String::new();
    let c = &v["controller"];
    let h = &v["hal"];
    let _ = writeln!(
        o,
        "keel stat: instance {}   (window {:.2} s{})",
        v["instance"].as_str().unwrap_or("?"),
        v["window_s"].as_f64().unwrap_or(0.0),
        v["plant"]["sim_time_s"]
            .as_f64()
            .map_or(String::new(), |t| format!(", simulated t {t:.2} s"))
    );
    let _ = writeln!(
        o,
        "controller {:>7.1} Hz  mode {:<9}  wake-up p50/p99/max {:>14} µs  compute {:>14} µs  overruns {}  stale ticks {}",
        c["rate_hz"].as_f64().unwrap_or(0.0),
        c["mode"].as_str().unwrap_or("-"),
        triple(&c["wakeup"]),
        triple(&c["compute"]),
        c["overruns"],
        c["stale_ticks"]
    );
    let _ = writeln!(
        o,
        "hal        {:>7.1} Hz  wake-up p50/p99/max {:>14} µs  reply wait {:>14} µs  watchdog trips {}  stale replies {}  joint-loss trips {}",
        h["rate_hz"].as_f64().unwrap_or(0.0),
        triple(&h["wakeup"]),
        triple(&h["reply_wait"]),
        h["watchdog_trips"],
        h["stale_replies"],
        h["joint_loss_trips"]
    );
    let _ = writeln!(
        o,
        "frames tx {} rx {} unknown {} malformed {} send errors {}",
        h["frames_tx"],
        h["frames_rx"],
        h["frames_unknown"],
        h["frames_malformed"],
        h["send_errors"]
    );
    if let Some(st) = v["self_timing"].as_array().filter(|a| !a.is_empty()) {
        let _ = write!(o, "since start (daemons' histograms, p50/p99/max µs):");
        for s in st {
            let _ = write!(
                o,
                "  {} {} {}",
                s["source"].as_str().unwrap_or(""),
                s["metric"].as_str().unwrap_or(""),
                triple(s)
            );
        }
        o.push('\n');
    }
    if let Some(buses) = v["buses"].as_array() {
        let _ = write!(o, "bus load (per control period, no stuffing):");
        for b in buses {
            let _ = write!(
                o,
                "  {} {:.0} % ({:.1} frames/cycle, {:.0}/s)",
                b["bus"].as_str().unwrap_or(""),
                b["load"].as_f64().unwrap_or(0.0) * 100.0,
                b["frames_per_cycle"].as_f64().unwrap_or(0.0),
                b["frames_per_s"].as_f64().unwrap_or(0.0)
            );
        }
        o.push('\n');
    }
    let b = &v["balance"];
    if !b.is_null() {
        let p = |k: &str| {
            format!(
                "({:+.1}, {:+.1}) mm",
                b[k][0].as_f64().unwrap_or(0.0) * 1e3,
                b[k][1].as_f64().unwrap_or(0.0) * 1e3
            )
        };
        let _ = writeln!(
            o,
            "balance: {} / {}  CoM {}  ZMP {} (desired {})  margin {:.1} mm  capture point {} margin {:.1} mm  steps {}",
            b["mode"].as_str().unwrap_or(""),
            b["phase"].as_str().unwrap_or(""),
            p("com"),
            p("zmp_estimated"),
            p("zmp_desired"),
            b["zmp_margin_m"].as_f64().unwrap_or(0.0) * 1e3,
            p("capture_point"),
            b["capture_point_margin_m"].as_f64().unwrap_or(0.0) * 1e3,
            b["steps_taken"]
        );
    }
    if let Some(why) = v["boards"].as_str() {
        let _ = writeln!(
            o,
            "joints: not shown, the joint boards are not readable here ({why})"
        );
        return o;
    }
    let _ = writeln!(
        o,
        "{:<18} {:>9} {:>10} {:>9} {:>6} {:>17} {:>8}",
        "joint", "pos rad", "vel rad/s", "τ N·m", "status", "limits rad", "τ max"
    );
    for j in v["joints"].as_array().into_iter().flatten() {
        let _ = writeln!(
            o,
            "{:<18} {:>+9.3} {:>+10.3} {:>+9.2} {:>6} {:>17} {:>8.1}{}",
            j["name"].as_str().unwrap_or(""),
            j["position_rad"].as_f64().unwrap_or(0.0),
            j["velocity_rad_s"].as_f64().unwrap_or(0.0),
            j["torque_nm"].as_f64().unwrap_or(0.0),
            j["status"].as_str().unwrap_or(""),
            format!(
                "[{:+.2}, {:+.2}]",
                j["limits_rad"][0].as_f64().unwrap_or(0.0),
                j["limits_rad"][1].as_f64().unwrap_or(0.0)
            ),
            j["torque_limit_nm"].as_f64().unwrap_or(0.0),
            if j["near_position_limit"].as_bool() == Some(true) {
                "  NEAR LIMIT"
            } else {
                ""
            }
        );
    }
    o
}
