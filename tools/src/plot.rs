//! `keel plot F.mcap --out DIR`: PNG plots of a recording (`keel record`, `keel sim --record`):
//! the CoM, ZMP and capture point with the support polygons seen from above; CoM, ZMP and
//! margins over time; and the latency and jitter histograms of the loop (docs/tools.md).

use anyhow::{Context, bail};
use plotters::prelude::*;
use serde_json::Value;
use std::path::{Path, PathBuf};

/// `keel plot` options.
#[derive(Debug, Clone, clap::Args)]
#[command(
    after_help = "Example:\n  keel sim --lockstep --duration 10 --record run.mcap && keel plot run.mcap --out plots/\n  (writes plots/topview.png, plots/timeseries.png, plots/latency.png)"
)]
pub struct PlotArgs {
    /// The MCAP file (from `keel record` or `keel sim --record`).
    pub input: PathBuf,
    /// Directory for the PNG files.
    #[arg(long)]
    pub out: PathBuf,
    /// Print the files written as JSON.
    #[arg(long)]
    pub json: bool,
}

/// What the plots are made from.
#[derive(Default)]
struct Data {
    /// Controller telemetry messages.
    tel: Vec<Value>,
    /// Plant truth messages.
    truth: Vec<Value>,
    /// Hal telemetry messages.
    hal: Vec<Value>,
    /// The recorded robot config.
    robot_toml: Option<String>,
}

fn read(path: &Path) -> anyhow::Result<Data> {
    let bytes = std::fs::read(path)?;
    let mut d = Data::default();
    if let Some(summary) = mcap::Summary::read(&bytes)? {
        for idx in &summary.attachment_indexes {
            if idx.name == "robot.toml" {
                let a = mcap::read::attachment(&bytes, idx)?;
                d.robot_toml = Some(String::from_utf8_lossy(&a.data).to_string());
            }
        }
    }
    for m in mcap::MessageStream::new(&bytes)? {
        let m = m?;
        let list = match m.channel.topic.as_str() {
            crate::channels::topic::TELEMETRY => &mut d.tel,
            crate::channels::topic::TRUTH => &mut d.truth,
            crate::channels::topic::HAL => &mut d.hal,
            _ => continue,
        };
        list.push(serde_json::from_slice(&m.data)?);
    }
    if d.tel.is_empty() {
        bail!(
            "{}: no {} messages (not a Keel recording?)",
            path.display(),
            crate::channels::topic::TELEMETRY
        );
    }
    Ok(d)
}

fn num(v: &Value, path: &[&str]) -> f64 {
    let mut x = v;
    for p in path {
        x = &x[*p];
    }
    x.as_f64().unwrap_or(f64::NAN)
}

/// Registers a TrueType font for the labels (plotters draws text with a font it is given).
fn register_font() -> anyhow::Result<()> {
    let candidates = [
        "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
        "/usr/share/fonts/TTF/DejaVuSans.ttf",
        "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    ];
    let path = candidates
        .iter()
        .map(PathBuf::from)
        .find(|p| p.exists())
        .or_else(|| find_ttf(Path::new("/usr/share/fonts")))
        .context(
            "no TrueType font found under /usr/share/fonts (Debian: the fonts-dejavu-core package)",
        )?;
    let bytes: &'static [u8] = Box::leak(std::fs::read(&path)?.into_boxed_slice());
    plotters::style::register_font("sans-serif", FontStyle::Normal, bytes)
        .map_err(|_| anyhow::anyhow!("{} is not a usable font", path.display()))?;
    Ok(())
}

fn find_ttf(dir: &Path) -> Option<PathBuf> {
    for e in std::fs::read_dir(dir).ok()?.flatten() {
        let p = e.path();
        if p.is_dir() {
            if let Some(f) = find_ttf(&p) {
                return Some(f);
            }
        } else if p.extension().is_some_and(|x| x == "ttf") {
            return Some(p);
        }
    }
    None
}

type Res = anyhow::Result<()>;

fn err<E: std::fmt::Debug>(e: E) -> anyhow::Error {
    anyhow::anyhow!("drawing: {e:?}")
}

fn bounds(points: impl Iterator<Item = (f64, f64)>, pad: f64) -> ((f64, f64), (f64, f64)) {
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for (x, y) in points.filter(|(x, y)| x.is_finite() && y.is_finite()) {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    if x0 > x1 {
        return ((-1.0, 1.0), (-1.0, 1.0));
    }
    ((x0 - pad, x1 + pad), (y0 - pad, y1 + pad))
}

/// A point of a plot, (x, y).
type Point = (f64, f64);

/// CoM, ZMP and capture point tracks, the soles' outlines, and the frame they are in.
type TopView = (
    Vec<Point>,
    Vec<Point>,
    Vec<Point>,
    Vec<Vec<Point>>,
    &'static str,
);

/// CoM, ZMP (CoP) and capture point from above, with the support polygons: in the world
/// frame from the plant's truth when the recording has it, else in the controller's support
/// frame with the nominal stance.
fn topview(d: &Data, robot: &keel_robot::RobotConfig, out: &Path) -> Res {
    let g = &robot.geometry;
    let omega = g.omega();
    // A sole's outline (closed) with its ankle at (ax, ay), turned by the foot's heading.
    let sole = |side: keel_robot::Leg, ax: f64, ay: f64, yaw: f64| -> Vec<(f64, f64)> {
        let [x0, x1, y0, y1] = g.sole.bounds(side);
        let (s, c) = yaw.sin_cos();
        [(x0, y0), (x1, y0), (x1, y1), (x0, y1), (x0, y0)]
            .iter()
            .map(|&(dx, dy)| (ax + c * dx - s * dy, ay + s * dx + c * dy))
            .collect()
    };
    let (com, zmp, cp, feet, frame): TopView = if !d.truth.is_empty() {
        let com: Vec<(f64, f64)> = d
            .truth
            .iter()
            .map(|t| (num(t, &["com", "x"]), num(t, &["com", "y"])))
            .collect();
        let zmp = d
            .truth
            .iter()
            .map(|t| (num(t, &["cop", "x"]), num(t, &["cop", "y"])))
            .collect();
        // The plant's pendulum frequency at each instant, ω² = (g + z̈)/z (its body height
        // varies); the nominal one where a recording lacks the height.
        let cp = d
            .truth
            .iter()
            .map(|t| {
                let w2 = (g.gravity_m_s2 + num(t, &["com_acc_z_m_s2"])) / num(t, &["com", "z"]);
                let omega = if w2.is_finite() && w2 > 0.0 {
                    w2.sqrt()
                } else {
                    omega
                };
                (
                    num(t, &["com", "x"]) + num(t, &["com_vel", "x"]) / omega,
                    num(t, &["com", "y"]) + num(t, &["com_vel", "y"]) / omega,
                )
            })
            .collect();
        // A sole wherever a foot stood: at the start, and wherever it landed.
        let mut feet = Vec::new();
        for (side, key) in [
            (keel_robot::Leg::Left, "left_foot"),
            (keel_robot::Leg::Right, "right_foot"),
        ] {
            let mut was = false;
            for t in &d.truth {
                let c = t[key]["in_contact"].as_bool().unwrap_or(false);
                if c && !was {
                    let yaw = t[key]["yaw_rad"].as_f64().unwrap_or(0.0);
                    let (ax, ay) = (num(t, &[key, "ankle", "x"]), num(t, &[key, "ankle", "y"]));
                    feet.push(sole(side, ax, ay, yaw));
                }
                was = c;
            }
        }
        (com, zmp, cp, feet, "world frame, plant truth")
    } else {
        let p = |k: &str| -> Vec<(f64, f64)> {
            d.tel
                .iter()
                .map(|t| (num(t, &[k, "x"]), num(t, &[k, "y"])))
                .collect()
        };
        let mut feet = Vec::new();
        for side in keel_robot::Leg::BOTH {
            feet.push(sole(side, 0.0, side.side() * g.hip_width_m / 2.0, 0.0));
        }
        (
            p("com"),
            p("zmp_estimated"),
            p("capture_point"),
            feet,
            "controller odometry frame, controller estimate, nominal stance",
        )
    };
    let all = com
        .iter()
        .chain(&zmp)
        .chain(&cp)
        .copied()
        .chain(feet.iter().flatten().copied());
    let ((x0, x1), (y0, y1)) = bounds(all, 0.02);
    // Equal scales on both axes.
    let span = (x1 - x0).max(y1 - y0);
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    let path = out.join("topview.png");
    let root = BitMapBackend::new(&path, (900, 900)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!("CoM, ZMP and capture point from above ({frame})"),
            ("sans-serif", 20),
        )
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(
            cx - span / 2.0..cx + span / 2.0,
            cy - span / 2.0..cy + span / 2.0,
        )
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("x (m)")
        .y_desc("y (m)")
        .draw()
        .map_err(err)?;
    for (i, poly) in feet.into_iter().enumerate() {
        let s = chart
            .draw_series(std::iter::once(PathElement::new(
                poly,
                BLACK.stroke_width(2),
            )))
            .map_err(err)?;
        if i == 0 {
            s.label("support (soles in contact)")
                .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK));
        }
    }
    // The CoP jumps back and forth between the soles; a wide polyline's mitred joins at such
    // reversals shoot out as long spikes, so it is drawn one pixel wide.
    for (pts, color, name, width) in [
        (&zmp, RGBColor(220, 120, 0), "ZMP (CoP)", 1),
        (&cp, RGBColor(0, 150, 0), "capture point", 2),
        (&com, RGBColor(30, 60, 200), "CoM", 2),
    ] {
        chart
            .draw_series(LineSeries::new(
                pts.iter()
                    .copied()
                    .filter(|(x, y)| x.is_finite() && y.is_finite()),
                color.stroke_width(width),
            ))
            .map_err(err)?
            .label(name)
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
            });
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .position(SeriesLabelPosition::UpperRight)
        .label_font(("sans-serif", 16))
        .draw()
        .map_err(err)?;
    root.present().map_err(err)?;
    Ok(())
}

/// A named, coloured line.
type Series<'a> = (&'a str, RGBColor, Vec<(f64, f64)>);

fn panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    title: &str,
    ylabel: &str,
    series: &[Series],
) -> Res
where
    DB::ErrorType: 'static,
{
    let ((x0, x1), (y0, y1)) = bounds(series.iter().flat_map(|s| s.2.iter().copied()), 0.0);
    let pad = ((y1 - y0) * 0.1).max(1e-4);
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 18))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(70)
        .build_cartesian_2d(x0..x1.max(x0 + 1e-3), y0 - pad..y1 + pad)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("time (s)")
        .y_desc(ylabel)
        .draw()
        .map_err(err)?;
    for (name, color, pts) in series {
        let c = *color;
        chart
            .draw_series(LineSeries::new(pts.iter().copied(), c.stroke_width(2)))
            .map_err(err)?
            .label(*name)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 14))
        .draw()
        .map_err(err)?;
    Ok(())
}

/// CoM, ZMP and margins over time (the controller's telemetry; time = tick × period).
fn timeseries(d: &Data, rate_hz: f64, out: &Path) -> Res {
    let t = |v: &Value| num(v, &["tick"]) / rate_hz;
    let s = |path: &[&str], scale: f64| -> Vec<(f64, f64)> {
        d.tel
            .iter()
            .map(|v| (t(v), num(v, path) * scale))
            .filter(|(a, b)| a.is_finite() && b.is_finite())
            .collect()
    };
    let path = out.join("timeseries.png");
    let root = BitMapBackend::new(&path, (1200, 1000)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let areas = root.split_evenly((3, 1));
    let blue = RGBColor(30, 60, 200);
    let orange = RGBColor(220, 120, 0);
    let green = RGBColor(0, 150, 0);
    let grey = RGBColor(120, 120, 120);
    panel(
        &areas[0],
        "x, controller odometry frame (x = heading at start)",
        "mm",
        &[
            ("CoM x", blue, s(&["com", "x"], 1e3)),
            ("ZMP x (estimated)", orange, s(&["zmp_estimated", "x"], 1e3)),
            ("ZMP x (desired)", grey, s(&["zmp_desired", "x"], 1e3)),
            ("capture point x", green, s(&["capture_point", "x"], 1e3)),
        ],
    )?;
    panel(
        &areas[1],
        "y, controller odometry frame",
        "mm",
        &[
            ("CoM y", blue, s(&["com", "y"], 1e3)),
            ("ZMP y (estimated)", orange, s(&["zmp_estimated", "y"], 1e3)),
            ("ZMP y (desired)", grey, s(&["zmp_desired", "y"], 1e3)),
            ("capture point y", green, s(&["capture_point", "y"], 1e3)),
        ],
    )?;
    panel(
        &areas[2],
        "margins to the support polygon's edge (positive inside)",
        "mm",
        &[
            ("ZMP margin", orange, s(&["zmp_margin_m"], 1e3)),
            (
                "capture-point margin",
                green,
                s(&["capture_point_margin_m"], 1e3),
            ),
        ],
    )?;
    root.present().map_err(err)?;
    Ok(())
}

/// One histogram panel on log-log axes, in the daemons' bins.
fn hist_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    title: &str,
    values_us: &[f64],
    color: RGBColor,
) -> Res
where
    DB::ErrorType: 'static,
{
    let mut h = ipc_types::timing::TimingHistogram::default();
    for v in values_us.iter().filter(|v| v.is_finite()) {
        h.record((v * 1e3) as u64);
    }
    let bars: Vec<(f64, f64, f64)> = h
        .bins
        .iter()
        .enumerate()
        .filter(|(_, n)| **n > 0)
        .map(|(b, n)| {
            (
                (ipc_types::timing::bin_lower_us(b) as f64).max(0.5),
                (ipc_types::timing::bin_upper_us(b).min(10_000_000) as f64).max(1.0),
                f64::from(*n),
            )
        })
        .collect();
    let xmax = bars.iter().map(|b| b.1).fold(10.0, f64::max) * 1.5;
    let ymax = bars.iter().map(|b| b.2).fold(10.0, f64::max) * 2.0;
    let caption = format!(
        "{title}: n {}, p50 {:.0} µs, p99 {:.0} µs, max {:.0} µs",
        h.count,
        h.quantile_us(0.5).unwrap_or(0.0),
        h.quantile_us(0.99).unwrap_or(0.0),
        h.max_ns as f64 / 1e3
    );
    let mut chart = ChartBuilder::on(area)
        .caption(caption, ("sans-serif", 16))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(60)
        .build_cartesian_2d((0.5f64..xmax).log_scale(), (0.8f64..ymax).log_scale())
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("µs")
        .y_desc("count")
        .draw()
        .map_err(err)?;
    chart
        .draw_series(
            bars.iter()
                .map(|(lo, hi, n)| Rectangle::new([(*lo, 0.8), (*hi, *n)], color.filled())),
        )
        .map_err(err)?;
    Ok(())
}

/// The loop's latency and jitter histograms, from the per-tick telemetry.
fn latency(d: &Data, out: &Path) -> Res {
    let tel = |k: &str| -> Vec<f64> { d.tel.iter().map(|v| num(v, &[k])).collect() };
    let hal = |k: &str| -> Vec<f64> { d.hal.iter().map(|v| num(v, &[k])).collect() };
    let path = out.join("latency.png");
    let root = BitMapBackend::new(&path, (1200, 900)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let a = root.split_evenly((2, 2));
    hist_panel(
        &a[0],
        "controller wake-up",
        &tel("wakeup_latency_us"),
        RGBColor(30, 60, 200),
    )?;
    hist_panel(
        &a[1],
        "controller compute",
        &tel("compute_us"),
        RGBColor(0, 150, 0),
    )?;
    hist_panel(
        &a[2],
        "hal wake-up",
        &hal("wake_lateness_us"),
        RGBColor(220, 120, 0),
    )?;
    hist_panel(
        &a[3],
        "hal reply wait",
        &hal("reply_wait_us"),
        RGBColor(150, 0, 150),
    )?;
    root.present().map_err(err)?;
    Ok(())
}

/// Runs `keel plot`.
pub fn run(a: &PlotArgs) -> anyhow::Result<()> {
    let d = read(&a.input).with_context(|| format!("reading {}", a.input.display()))?;
    let robot = match &d.robot_toml {
        Some(t) => keel_robot::RobotConfig::from_toml(t, "<robot.toml in the recording>")?,
        None => keel_robot::RobotConfig::reference(),
    };
    let rate_hz = keel_controller::balance::BalanceParams::from_robot(&robot)?.rate_hz;
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    register_font()?;
    topview(&d, &robot, &a.out)?;
    timeseries(&d, rate_hz, &a.out)?;
    latency(&d, &a.out)?;
    let files: Vec<String> = ["topview.png", "timeseries.png", "latency.png"]
        .iter()
        .map(|f| a.out.join(f).display().to_string())
        .collect();
    if a.json {
        println!("{}", serde_json::json!({ "files": files }));
    } else {
        for f in &files {
            println!("{f}");
        }
    }
    Ok(())
}
