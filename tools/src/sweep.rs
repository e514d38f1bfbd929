//! `keel push-sweep`: for each of `--directions` push directions, the largest impulse (a constant
//! force over `--push-duration`) the standing robot survives, found by bisection over lockstep
//! `keel sim` runs, printed beside two analytic limits of the LIPM along that direction `u`
//! (one axis: the CoM at rest over the midpoint of the ankles, the CoP always at the farthest
//! point along `u` its support allows, i.e. the support function `h(u) = max p·u`):
//!
//! - **ankle**: the capture point reaches `h(u)` of the double-support polygon at the end of
//!   the push, the CoP there from the start: `J = m·ω²·h·E/(E − 1)·T`, `E = e^{ωT}`
//!   ([`keel_controller::stepping::ankle_limit_impulse`]);
//! - **one step**: the leg on the side of `u` steps when the push ends; during the swing
//!   (`stepping.swing_time_s`) the CoP can only be on the stance sole, at its `h(u)`; the foot
//!   lands with its ankle `stepping.max_reach_m` beyond the swing hip's ground projection at
//!   touchdown (the CoM then from the LIPM), and the capture point at touchdown must lie within
//!   that sole's `h(u)`; the stance leg must still reach its foot then (its hip has moved with
//!   the CoM, which must stay within `√(L² − Δz²)` of where it started, `L` the leg length and
//!   `Δz` the hip's height above the ankle). The largest such impulse is found by bisection on
//!   this closed-form condition.
//!
//! Both are idealisations (one axis, instantaneous load transfer, no trigger delay); the
//! sweep's survivable impulse is what the whole stack achieves.

use crate::sim::{self, BusChoice, ControllerChoice, SimArgs};
use anyhow::bail;
use keel_controller::balance::BalanceParams;
use keel_controller::stepping;
use keel_controller::support::{ConvexPolygon, FootPlacement};
use keel_robot::RobotConfig;
use serde::Serialize;
use std::path::PathBuf;

/// `keel push-sweep` options.
#[derive(Debug, Clone, clap::Args)]
pub struct SweepArgs {
    /// Robot config (TOML); the embedded reference robot when absent.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Number of push directions, evenly spaced from +x (forward) counter-clockwise.
    #[arg(long, default_value_t = 8)]
    pub directions: usize,
    /// Push duration, s.
    #[arg(long, default_value_t = 0.1)]
    pub push_duration: f64,
    /// Bisection stops when the bracket is narrower than this, N·s.
    #[arg(long, default_value_t = 0.5)]
    pub resolution: f64,
    /// Balance law.
    #[arg(long, value_enum)]
    pub controller: Option<ControllerChoice>,
    /// Controller overrides, as for `keel sim --set`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Directions bisected at once (default: one per CPU this process may use).
    #[arg(long)]
    pub jobs: Option<usize>,
}

/// One direction's result.
#[derive(Debug, Clone, Serialize)]
pub struct DirectionResult {
    /// Push direction, degrees from +x counter-clockwise.
    pub direction_deg: f64,
    /// Largest impulse survived, N·s.
    pub survived_ns: f64,
    /// Smallest impulse that made it fall, N·s.
    pub fell_ns: f64,
    /// Ankle-strategy limit, N·s.
    pub ankle_limit_ns: f64,
    /// One-step limit, N·s.
    pub one_step_limit_ns: f64,
    /// `survived_ns / one_step_limit_ns`.
    pub ratio_to_one_step: f64,
    /// Simulations run for this direction.
    pub runs: u32,
    /// Of those, runs that ended in an error (counted as falls).
    pub failed_runs: u32,
}

/// The sweep's report.
#[derive(Debug, Clone, Serialize)]
pub struct SweepReport {
    /// Controller kind.
    pub controller: String,
    /// Push duration, s.
    pub push_duration_s: f64,
    /// Per direction.
    pub directions: Vec<DirectionResult>,
    /// Smallest ratio over the directions.
    pub min_ratio_to_one_step: f64,
}

/// Support function of the convex `poly` along unit `u`: the largest `p·u` over its vertices,
/// m.
fn support(poly: &ConvexPolygon, u: [f64; 2]) -> f64 {
    poly.vertices()
        .iter()
        .map(|v| v[0] * u[0] + v[1] * u[1])
        .fold(f64::NEG_INFINITY, f64::max)
}

/// The analytic limits along direction `u`: (ankle, one step), N·s.
fn analytic_limits(
    robot: &RobotConfig,
    params: &BalanceParams,
    u: [f64; 2],
    t_push: f64,
) -> (f64, f64) {
    use keel_robot::Leg;
    let g = &robot.geometry;
    let (w, m) = (g.omega(), g.mass_kg);
    let half = g.hip_width_m / 2.0;
    let foot = |leg: Leg, ankle: [f64; 2]| FootPlacement {
        ankle_xy_m: ankle,
        yaw_rad: 0.0,
        sole_bounds_m: g.sole.bounds(leg),
    };
    let at = |leg: Leg| [0.0, leg.side() * half];
    let both = ConvexPolygon::from_feet(&[
        foot(Leg::Left, at(Leg::Left)),
        foot(Leg::Right, at(Leg::Right)),
    ])
    .expect("two feet");
    let edge = support(&both, u);
    let ankle = stepping::ankle_limit_impulse(edge, t_push, w, m);
    // The leg on the side of u steps; the other one stands.
    let (swing, stance) = if u[1] >= 0.0 {
        (Leg::Left, Leg::Right)
    } else {
        (Leg::Right, Leg::Left)
    };
    let stance_edge = support(
        &ConvexPolygon::from_feet(&[foot(stance, at(stance))]).expect("one foot"),
        u,
    );
    let sole_edge = support(
        &ConvexPolygon::from_feet(&[foot(swing, [0.0, 0.0])]).expect("one foot"),
        u,
    );
    let hip_along = half * u[1].abs();
    let swing_s = params.stepping.swing_time_s;
    let stance_reach =
        keel_controller::kinematics::LegGeometry::new(g).stance_reach_m(g.com_height_m);
    let captured = |j: f64| {
        let f = j / t_push;
        // 1-D LIPM along u (the stepping module's analytic predictions, on one axis).
        let after = |c0: f64, xi0: f64, p: f64, force: f64, t: f64| {
            let v0 = w * (xi0 - c0);
            (
                stepping::predict_com([c0, 0.0], [v0, 0.0], [p, 0.0], [force, 0.0], w, m, t)[0],
                stepping::predict_capture_point([xi0, 0.0], [p, 0.0], [force, 0.0], w, m, t)[0],
            )
        };
        let (c1, xi1) = after(0.0, 0.0, edge, f, t_push);
        let (c2, xi) = after(c1, xi1, stance_edge, 0.0, swing_s);
        let reach = c2 + hip_along + params.stepping.max_reach_m + sole_edge;
        // The stance leg must still hold the body up when the foot lands: its hip (over its
        // ankle at the start) has moved with the CoM, c₂ along u, within the leg's reach.
        xi <= reach && c2 <= stance_reach
    };
    let (mut lo, mut hi) = (0.0, 1.0);
    while captured(hi) && hi < 1e4 {
        lo = hi;
        hi *= 2.0;
    }
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        if captured(mid) {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    (ankle, lo)
}

fn scenario_text(force: [f64; 2], t_push: f64) -> String {
    format!(
        "[[push]]\nkind = \"impulse\"\nstart_s = 1.0\nduration_s = {t_push}\nforce_n = [{}, {}]\n",
        force[0], force[1]
    )
}

/// Bisects one direction: the largest impulse along `theta` (rad) the robot survives.
struct Bisection<'a> {
    args: &'a SweepArgs,
    config_path: &'a std::path::Path,
    dir: &'a std::path::Path,
    /// Direction index, for unique file and instance names.
    k: usize,
    theta: f64,
    runs: u32,
    failed_runs: u32,
}

impl Bisection<'_> {
    /// One lockstep run with impulse `j` (N·s); whether the robot stood.
    fn survives(&mut self, j: f64) -> anyhow::Result<bool> {
        self.runs += 1;
        let (k, runs) = (self.k, self.runs);
        let u = [self.theta.cos(), self.theta.sin()];
        let f = j / self.args.push_duration;
        let sc = self.dir.join(format!("push-{k}-{runs}.toml"));
        std::fs::write(
            &sc,
            scenario_text([f * u[0], f * u[1]], self.args.push_duration),
        )?;
        let sim_args = SimArgs {
            config: Some(self.config_path.to_path_buf()),
            scenario: Some(sc),
            duration: Some(4.0),
            lockstep: true,
            json: false,
            bus: BusChoice::Shm,
            instance: Some(format!("sweep{}d{k}r{runs}", std::process::id())),
            run_dir: Some(self.dir.join(format!("run-{k}"))),
            frame_log: None,
            timeout: 120.0,
            controller: None,
            set: Vec::new(),
            trace: None,
            at: Vec::new(),
            cpu: None,
            record: None,
            quiet: true,
        };
        // A run that errors (e.g. a lockstep stall hitting the timeout) did not show the
        // robot standing: it counts as a fall, and is reported.
        match sim::run(&sim_args) {
            Ok(r) => Ok(!r.fell && !r.controller_fault),
            Err(e) => {
                self.failed_runs += 1;
                eprintln!(
                    "\n{:5.1}°: {j:.2} N·s run failed ({e:#}); counted as a fall",
                    self.theta.to_degrees()
                );
                Ok(false)
            }
        }
    }

    /// The bracket (survived, fell), N·s: grown from the analytic limits until a run falls,
    /// then halved down to the resolution.
    fn run(&mut self, ankle: f64, one_step: f64) -> anyhow::Result<(f64, f64)> {
        let mut lo = 0.0;
        let mut hi = one_step.max(ankle) * 1.2;
        while self.survives(hi)? {
            lo = hi;
            hi *= 1.5;
            if hi > 20.0 * one_step.max(1.0) {
                bail!(
                    "direction {:.0}°: survived {hi} N·s, beyond any plausible limit",
                    self.theta.to_degrees()
                );
            }
        }
        while hi - lo > self.args.resolution {
            if keel_daemon::terminate_requested() {
                bail!("interrupted");
            }
            let mid = 0.5 * (lo + hi);
            if self.survives(mid)? {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        Ok((lo, hi))
    }
}

/// Runs the sweep: the directions in parallel, one worker per core this process may use
/// (each lockstep simulation claims a core of its own, see `keel sim --cpu`).
pub fn run(args: &SweepArgs) -> anyhow::Result<SweepReport> {
    keel_daemon::install_termination_handler();
    if args.directions == 0 {
        bail!("--directions must be at least 1");
    }
    if !(args.push_duration.is_finite() && args.push_duration > 0.0) {
        bail!("--push-duration must be a positive number of seconds");
    }
    if !(args.resolution.is_finite() && args.resolution > 0.0) {
        bail!("--resolution must be a positive number of N·s");
    }
    let (text, origin) = sim::robot_config_text(args.config.as_deref())?;
    let text = sim::apply_controller_overrides(&text, None, args.controller, &args.set)?;
    let robot = RobotConfig::from_toml(&text, &origin)?;
    let params = BalanceParams::from_robot(&robot)?;
    let dir = std::env::temp_dir().join(format!("keel-sweep-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let config_path = dir.join("robot.toml");
    std::fs::write(&config_path, &text)?;

    let jobs = args
        .jobs
        .unwrap_or_else(|| sim::cpu::allowed_cpus().len())
        .clamp(1, args.directions);
    let progress = indicatif::ProgressBar::new(args.directions as u64);
    if args.json || !std::io::IsTerminal::is_terminal(&std::io::stderr()) {
        progress.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    progress.set_style(
        indicatif::ProgressStyle::with_template(
            "push sweep: {pos}/{len} directions [{bar:30}] {elapsed} elapsed, about {eta} left",
        )
        .expect("valid progress template")
        .progress_chars("=> "),
    );
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results = std::sync::Mutex::new(Vec::new());
    std::thread::scope(|scope| -> anyhow::Result<()> {
        let workers: Vec<_> = (0..jobs)
            .map(|_| {
                scope.spawn(|| -> anyhow::Result<()> {
                    loop {
                        let k = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        if k >= args.directions {
                            return Ok(());
                        }
                        let theta = std::f64::consts::TAU * k as f64 / args.directions as f64;
                        let u = [theta.cos(), theta.sin()];
                        let (ankle, one_step) =
                            analytic_limits(&robot, &params, u, args.push_duration);
                        let mut b = Bisection {
                            args,
                            config_path: &config_path,
                            dir: &dir,
                            k,
                            theta,
                            runs: 0,
                            failed_runs: 0,
                        };
                        let (lo, hi) = b.run(ankle, one_step)?;
                        results
                            .lock()
                            .expect("no worker panicked")
                            .push(DirectionResult {
                                direction_deg: theta.to_degrees(),
                                survived_ns: lo,
                                fell_ns: hi,
                                ankle_limit_ns: ankle,
                                one_step_limit_ns: one_step,
                                ratio_to_one_step: lo / one_step,
                                runs: b.runs,
                                failed_runs: b.failed_runs,
                            });
                        progress.inc(1);
                    }
                })
            })
            .collect();
        for w in workers {
            w.join().expect("sweep worker panicked")?;
        }
        Ok(())
    })?;
    progress.finish_and_clear();
    let _ = std::fs::remove_dir_all(&dir);
    let mut results = results.into_inner().expect("no worker panicked");
    results.sort_by(|a, b| a.direction_deg.total_cmp(&b.direction_deg));
    let rep = SweepReport {
        controller: params.kind.name().to_string(),
        push_duration_s: args.push_duration,
        min_ratio_to_one_step: results
            .iter()
            .map(|r| r.ratio_to_one_step)
            .fold(f64::INFINITY, f64::min),
        directions: results,
    };
    if args.json {
        println!("{}", serde_json::to_string(&rep)?);
    } else {
        println!(
            "push sweep ({} controller, {} s pushes, lockstep): largest impulse survived vs the LIPM limits",
            rep.controller, rep.push_duration_s
        );
        println!(
            "  direction   survived   (fell at)   ankle limit   one-step limit   survived/one-step"
        );
        for r in &rep.directions {
            println!(
                "  {:6.1}°   {:6.2} N·s  ({:6.2})    {:6.2} N·s     {:6.2} N·s        {:5.0} %",
                r.direction_deg,
                r.survived_ns,
                r.fell_ns,
                r.ankle_limit_ns,
                r.one_step_limit_ns,
                100.0 * r.ratio_to_one_step
            );
        }
    }
    Ok(rep)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn analytic_limits_grow_with_the_edge_and_stepping_beats_the_ankles() {
        let robot = RobotConfig::reference();
        let params = BalanceParams::from_robot(&robot).unwrap();
        let (fwd_ankle, fwd_step) = analytic_limits(&robot, &params, [1.0, 0.0], 0.1);
        let (back_ankle, _) = analytic_limits(&robot, &params, [-1.0, 0.0], 0.1);
        // Forward edge 0.14 m, back 0.08 m: the ankle limit scales with it.
        assert!((fwd_ankle / back_ankle - 0.14 / 0.08).abs() < 1e-6);
        // Small-push limit m·ω·e, corrected for the push duration.
        let g = &robot.geometry;
        let j0 = g.mass_kg * g.omega() * 0.14;
        assert!(
            fwd_ankle > j0 && fwd_ankle < 1.3 * j0,
            "{fwd_ankle} vs {j0}"
        );
        assert!(fwd_step > 1.5 * fwd_ankle, "{fwd_step} vs {fwd_ankle}");
    }

    #[test]
    fn one_step_limit_is_capped_by_the_stance_legs_reach() {
        // Forward, the reference robot's stance leg runs out of reach before the step's reach
        // binds: longer legs raise the limit, a longer step alone does not.
        let robot = RobotConfig::reference();
        let params = BalanceParams::from_robot(&robot).unwrap();
        let (_, base) = analytic_limits(&robot, &params, [1.0, 0.0], 0.1);
        let mut longer = robot.clone();
        longer.geometry.shank_length_m += 0.02;
        let (_, long_legs) = analytic_limits(&longer, &params, [1.0, 0.0], 0.1);
        let mut far = params.clone();
        far.stepping.max_reach_m += 0.05;
        let (_, long_step) = analytic_limits(&robot, &far, [1.0, 0.0], 0.1);
        assert!(long_legs > base + 1.0, "{long_legs} vs {base}");
        assert!((long_step - base).abs() < 1e-9, "{long_step} vs {base}");
    }

    #[test]
    fn support_function_is_the_farthest_vertex_along_the_direction() {
        let poly =
            ConvexPolygon::hull(&[[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]).unwrap();
        assert!((support(&poly, [1.0, 0.0]) - 1.0).abs() < 1e-12);
        let d = std::f64::consts::FRAC_1_SQRT_2;
        assert!((support(&poly, [d, d]) - 2f64.sqrt()).abs() < 1e-12);
    }

    #[test]
    fn lateral_one_step_limit_counts_the_stance_sole_only() {
        // Sideways, the swing foot is in the air: the CoP can go no further than the stance
        // sole's inner edge (y = −0.05 m), so the limit is far below a CoP at the outer edge.
        let robot = RobotConfig::reference();
        let params = BalanceParams::from_robot(&robot).unwrap();
        let (_, side) = analytic_limits(&robot, &params, [0.0, 1.0], 0.1);
        let (_, fwd) = analytic_limits(&robot, &params, [1.0, 0.0], 0.1);
        assert!(side > 0.0 && side < fwd, "{side} vs {fwd}");
    }
}
