//! What `keel sim` watches while its robot runs: the plant's ground truth, the controller's and
//! the hal's telemetry, drained from their shared-memory rings every few milliseconds into the
//! figures of the report, and optionally into a per-tick trace file.

use crate::geometry;
use crate::report::{Percentiles, TruthPoint};
use hdrhistogram::Histogram;
use ipc_types::ring::{Pop, RingReader, ShmRing};
use ipc_types::services as svc;
use ipc_types::{ControllerTelemetry, HalCounters, HalTelemetry, PlantTruth};
use keel_robot::Geometry;
use serde::Serialize;

/// Takes every sample waiting in `reader`, counting the ones it fell too far behind to get.
fn drain<T: ipc_types::ring::Pod>(
    reader: &mut RingReader<T>,
    lost: &mut u64,
    mut take: impl FnMut(T),
) {
    loop {
        match reader.pop() {
            Pop::Sample(s) => take(s),
            Pop::Lost(n) => *lost += n,
            Pop::Empty => return,
        }
    }
}

fn histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 10_000_000_000, 3).expect("valid histogram bounds")
}

/// Where the wall time of a lockstep tick goes, mean per tick, µs. The hand-offs are the
/// wake-ups of the next process in the chain plant → hal → controller → hal → plant.
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct LockstepBreakdown {
    /// Wall time per simulated period over the run.
    pub wall_per_tick_us: f64,
    /// hal announces a batch → plant takes it up.
    pub hal_to_plant_us: f64,
    /// Plant: drivers, replies and one period of physics.
    pub plant_us: f64,
    /// Plant answers → hal has taken the replies.
    pub plant_to_hal_us: f64,
    /// hal: freshness, counters, publishing the joint state.
    pub hal_publish_us: f64,
    /// Joint state published → controller awake.
    pub hal_to_controller_us: f64,
    /// Controller tick (estimation, balance, command, telemetry; the MPC plan when it runs).
    pub controller_us: f64,
    /// Command published → hal awake.
    pub controller_to_hal_us: f64,
    /// hal: watchdog, limits, encoding and sending the frames.
    pub hal_send_us: f64,
}

/// Running sums of the breakdown's parts, ns, and how many samples each has.
#[derive(Debug, Default)]
struct Sums {
    handoff: (u64, u64),
    plant: (u64, u64),
    reply_wait: (u64, u64),
    finish: (u64, u64),
    wakeup: (u64, u64),
    compute: (u64, u64),
    command: (u64, u64),
    send: (u64, u64),
}

fn add(s: &mut (u64, u64), ns: u64) {
    s.0 += ns;
    s.1 += 1;
}

fn mean_us(s: (u64, u64)) -> f64 {
    if s.1 == 0 {
        0.0
    } else {
        s.0 as f64 / s.1 as f64 / 1e3
    }
}

/// One line of `--trace`: the controller's telemetry beside the plant's truth.
#[derive(Debug, Serialize)]
struct TraceRow {
    t_s: f64,
    com_x: f64,
    com_y: f64,
    left_contact: u8,
    right_contact: u8,
    left_ankle_x: f64,
    left_ankle_y: f64,
    right_ankle_x: f64,
    right_ankle_y: f64,
    cop_x: f64,
    cop_y: f64,
    tel_com_x: f64,
    tel_com_y: f64,
    tel_vel_x: f64,
    tel_vel_y: f64,
    rest_x: f64,
    rest_y: f64,
    zmp_des_x: f64,
    zmp_des_y: f64,
    zmp_est_x: f64,
    zmp_est_y: f64,
    xi_x: f64,
    xi_y: f64,
    xi_margin: f64,
    force_x: f64,
    force_y: f64,
    phase: u32,
    steps: u32,
    mode: u32,
}

impl TraceRow {
    fn new(tr: &PlantTruth, t: &ControllerTelemetry) -> Self {
        Self {
            t_s: tr.sim_time_s,
            com_x: tr.com_m[0],
            com_y: tr.com_m[1],
            left_contact: tr.feet[0].in_contact,
            right_contact: tr.feet[1].in_contact,
            left_ankle_x: tr.feet[0].ankle_m[0],
            left_ankle_y: tr.feet[0].ankle_m[1],
            right_ankle_x: tr.feet[1].ankle_m[0],
            right_ankle_y: tr.feet[1].ankle_m[1],
            cop_x: tr.cop_m[0],
            cop_y: tr.cop_m[1],
            tel_com_x: t.com_m[0],
            tel_com_y: t.com_m[1],
            tel_vel_x: t.com_vel_m_s[0],
            tel_vel_y: t.com_vel_m_s[1],
            rest_x: t.rest_m[0],
            rest_y: t.rest_m[1],
            zmp_des_x: t.zmp_desired_m[0],
            zmp_des_y: t.zmp_desired_m[1],
            zmp_est_x: t.zmp_estimated_m[0],
            zmp_est_y: t.zmp_estimated_m[1],
            xi_x: t.capture_point_m[0],
            xi_y: t.capture_point_m[1],
            xi_margin: t.capture_point_margin_m,
            force_x: t.observer_force_n[0],
            force_y: t.observer_force_n[1],
            phase: t.phase,
            steps: t.steps_taken,
            mode: t.mode,
        }
    }
}

/// The monitor of one simulated robot.
pub struct Monitor {
    truth_sub: RingReader<PlantTruth>,
    tel_sub: RingReader<ControllerTelemetry>,
    hal_sub: RingReader<HalTelemetry>,
    geometry: Geometry,
    /// Samples the monitor fell too far behind to see.
    pub lost: u64,
    /// Truth samples seen.
    pub n_truth: u64,
    /// Telemetry samples seen.
    pub n_tel: u64,
    /// One point per simulated period.
    pub points: Vec<TruthPoint>,
    /// The newest truth sample.
    pub last_truth: Option<PlantTruth>,
    /// The newest controller telemetry.
    pub last_tel: Option<ControllerTelemetry>,
    /// The hal's newest counters.
    pub hal_counters: HalCounters,
    contact_prev: Option<[u8; 2]>,
    /// Feet that left the ground.
    pub lift_offs: u32,
    /// Feet that landed.
    pub touchdowns: u32,
    /// When the last foot landed, s.
    pub last_touchdown_s: Option<f64>,
    /// Each landing (plant truth): the period, the leg (1 left, 2 right) and the landed ankle
    /// less the other ankle, m.
    landings: Vec<(u64, u32, [f64; 2])>,
    /// Each step the controller planned, as it stood on the step's last tick in the air: the
    /// joint state it came from (= period), the leg, the planned landing less the stance ankle.
    plans: Vec<(u64, u32, [f64; 2])>,
    /// The step in the air at the last telemetry sample.
    swing_now: Option<(u64, u32, [f64; 2])>,
    /// The fastest commanded joint rate any tick asked for, rad/s.
    pub max_command_rate_rad_s: f64,
    wake: Histogram<u64>,
    compute: Histogram<u64>,
    mpc: Histogram<u64>,
    last_solves: u64,
    /// Observer force of the recent ticks, N.
    force_tail: Vec<[f64; 2]>,
    sums: Sums,
    trace: Option<csv::Writer<std::fs::File>>,
    end: RunEnd,
    /// The run is over: later hal samples no longer move the counters (see
    /// [`Monitor::end_of_run`]).
    counters_frozen: bool,
}

/// Where the run ends, so that ticks on a plant whose time has stopped do not count.
#[derive(Debug, Clone, Copy)]
pub enum RunEnd {
    /// Lockstep: the hal cycle (= simulated period) count at the end; a tick that used a later
    /// joint state (its `state_seq` is the hal's cycle count plus one) ran past it.
    Cycle(u64),
    /// Real time: simulated seconds; ticks after the plant got there ran past it.
    Time(f64),
}

impl Monitor {
    /// Subscribes to `instance`'s rings (before the daemons start, so it misses nothing).
    pub fn open(
        instance: &str,
        geometry: &Geometry,
        capacity_hint_s: f64,
        end: RunEnd,
    ) -> anyhow::Result<Self> {
        Ok(Self {
            truth_sub: ShmRing::<PlantTruth>::open(
                instance,
                svc::TRUTH_RING,
                svc::STREAM_CAPACITY,
            )?
            .into_reader(),
            tel_sub: ShmRing::<ControllerTelemetry>::open(
                instance,
                svc::TELEMETRY_RING,
                svc::STREAM_CAPACITY,
            )?
            .into_reader(),
            hal_sub: ShmRing::<HalTelemetry>::open(
                instance,
                svc::HAL_TELEMETRY_RING,
                svc::STREAM_CAPACITY,
            )?
            .into_reader(),
            geometry: geometry.clone(),
            lost: 0,
            n_truth: 0,
            n_tel: 0,
            points: Vec::with_capacity((capacity_hint_s * 1000.0) as usize + 16),
            last_truth: None,
            last_tel: None,
            hal_counters: HalCounters::default(),
            contact_prev: None,
            lift_offs: 0,
            touchdowns: 0,
            last_touchdown_s: None,
            landings: Vec::new(),
            plans: Vec::new(),
            swing_now: None,
            max_command_rate_rad_s: 0.0,
            wake: histogram(),
            compute: histogram(),
            mpc: histogram(),
            last_solves: 0,
            force_tail: Vec::new(),
            sums: Sums::default(),
            trace: None,
            end,
            counters_frozen: false,
        })
    }

    /// Writes one CSV line per controller tick to `path`.
    pub fn trace_to(&mut self, path: &std::path::Path) -> anyhow::Result<()> {
        self.trace = Some(csv::Writer::from_path(path)?);
        Ok(())
    }

    /// The largest difference between a step as it landed (plant truth: the landed ankle less
    /// the standing one) and as the controller last planned it, m, over the steps matched (a
    /// landing of the same leg within 0.1 s before to 0.2 s after the plan's last tick in the
    /// air, at `rate_hz` periods per second); `None` without any step.
    pub fn max_foot_placement_error_m(&self, rate_hz: f64) -> Option<f64> {
        let (before, after) = ((0.1 * rate_hz) as u64, (0.2 * rate_hz) as u64);
        let mut worst: Option<f64> = None;
        for &(end, leg, planned) in &self.plans {
            let landing = self
                .landings
                .iter()
                .filter(|l| l.1 == leg && l.0 + before >= end && l.0 <= end + after)
                .min_by_key(|l| l.0.abs_diff(end));
            if let Some(&(_, _, landed)) = landing {
                let e = (landed[0] - planned[0]).hypot(landed[1] - planned[1]);
                worst = Some(worst.map_or(e, |w: f64| w.max(e)));
            }
        }
        worst
    }

    /// Takes every new sample of the three rings.
    pub fn drain(&mut self) -> anyhow::Result<()> {
        let mut truth = Vec::new();
        drain(&mut self.truth_sub, &mut self.lost, |t| truth.push(t));
        for t in truth {
            self.take_truth(t);
        }
        let mut tel = Vec::new();
        drain(&mut self.tel_sub, &mut self.lost, |t| tel.push(t));
        for t in tel {
            self.take_telemetry(t)?;
        }
        let (sums, counters, end) = (&mut self.sums, &mut self.hal_counters, self.end);
        let frozen = self.counters_frozen;
        drain(&mut self.hal_sub, &mut self.lost, |h| {
            if let RunEnd::Cycle(c) = end
                && h.cycle > c
            {
                return; // a cycle on a plant whose time has stopped
            }
            add(&mut sums.command, h.command_handoff_ns);
            add(&mut sums.send, h.send_ns);
            add(&mut sums.reply_wait, h.reply_wait_ns);
            add(&mut sums.finish, h.finish_ns);
            if !frozen {
                *counters = h.counters;
            }
        });
        Ok(())
    }

    fn take_truth(&mut self, t: PlantTruth) {
        self.n_truth += 1;
        // A plant whose time stopped (the duration is over) still answers: one point per period.
        let new_period = self.last_truth.is_none_or(|l| l.periods != t.periods);
        if t.periods > 0 && new_period {
            add(&mut self.sums.handoff, t.handoff_ns);
            add(&mut self.sums.plant, t.work_ns);
        }
        let contact = [t.feet[0].in_contact, t.feet[1].in_contact];
        if let Some(prev) = self.contact_prev {
            for i in 0..2 {
                if prev[i] != 0 && contact[i] == 0 {
                    self.lift_offs += 1;
                }
                if prev[i] == 0 && contact[i] != 0 {
                    self.touchdowns += 1;
                    self.last_touchdown_s = Some(t.sim_time_s);
                    let (a, b) = (t.feet[i].ankle_m, t.feet[1 - i].ankle_m);
                    self.landings
                        .push((t.periods, i as u32 + 1, [a[0] - b[0], a[1] - b[1]]));
                }
            }
        }
        self.contact_prev = Some(contact);
        if new_period {
            self.points.push(TruthPoint {
                t: t.sim_time_s,
                com: [t.com_m[0], t.com_m[1]],
                rest: geometry::rest_point(&t),
                margin: geometry::cop_margin(&t, &self.geometry),
            });
        }
        self.last_truth = Some(t);
    }

    fn take_telemetry(&mut self, t: ControllerTelemetry) -> anyhow::Result<()> {
        let past_end = match self.end {
            RunEnd::Cycle(c) => t.state_seq > c + 1,
            RunEnd::Time(end_s) => self.sim_time_s() >= end_s - 1e-9 && self.last_tel.is_some(),
        };
        if past_end {
            return Ok(());
        }
        self.n_tel += 1;
        // A step ends when the telemetry stops naming it: keep its last plan.
        let now = (t.swing_leg != 0).then_some((t.state_seq, t.swing_leg, t.swing_step_m));
        if let Some(s) = self.swing_now
            && now.is_none_or(|n| n.1 != s.1)
        {
            self.plans.push(s);
        }
        self.swing_now = now;
        self.max_command_rate_rad_s = self.max_command_rate_rad_s.max(t.command_rate_rad_s);
        if t.tick > 0 {
            let _ = self.wake.record(t.wakeup_latency_ns.max(1));
            let _ = self.compute.record(t.compute_ns.max(1));
            add(&mut self.sums.wakeup, t.wakeup_latency_ns);
            add(&mut self.sums.compute, t.compute_ns);
        }
        if let (Some(w), Some(tr)) = (self.trace.as_mut(), self.last_truth) {
            w.serialize(TraceRow::new(&tr, &t))?;
        }
        if t.mpc_solves != self.last_solves {
            self.last_solves = t.mpc_solves;
            let _ = self.mpc.record((t.mpc_solve_time_us * 1e3).max(1.0) as u64);
        }
        self.force_tail.push(t.observer_force_n);
        if self.force_tail.len() > 4096 {
            self.force_tail.drain(..2048);
        }
        self.last_tel = Some(t);
        Ok(())
    }

    /// The run is over (real time: the simulated duration is reached); from now on the hal's
    /// counters stay as they are. Stopping the daemons stops the controller first, and the hal
    /// then cycles without commands until it is stopped: its watchdog trips then, by design,
    /// and that trip is the stop sequence's, not the run's. (Lockstep needs no freeze: its
    /// cycles past the end are left out by number.)
    pub fn end_of_run(&mut self) {
        if matches!(self.end, RunEnd::Time(_)) {
            self.counters_frozen = true;
        }
    }

    /// Simulated time of the newest truth sample, s.
    pub fn sim_time_s(&self) -> f64 {
        self.last_truth.map(|t| t.sim_time_s).unwrap_or(0.0)
    }

    /// Controller wake-up latency.
    pub fn wakeup(&self) -> Percentiles {
        Percentiles::from_ns(&self.wake)
    }

    /// Controller compute time.
    pub fn compute(&self) -> Percentiles {
        Percentiles::from_ns(&self.compute)
    }

    /// MPC solve time.
    pub fn mpc_solve(&self) -> Percentiles {
        Percentiles::from_ns(&self.mpc)
    }

    /// The observer's force estimate, mean over the last `ticks` controller ticks.
    pub fn mean_force_n(&self, ticks: usize) -> [f64; 2] {
        let tail = &self.force_tail[self.force_tail.len().saturating_sub(ticks)..];
        if tail.is_empty() {
            return [0.0; 2];
        }
        let n = tail.len() as f64;
        [
            tail.iter().map(|f| f[0]).sum::<f64>() / n,
            tail.iter().map(|f| f[1]).sum::<f64>() / n,
        ]
    }

    /// Largest CoM distance from rest from `from_s` on, m.
    pub fn com_error_after(&self, from_s: f64) -> f64 {
        self.points
            .iter()
            .filter(|p| p.t >= from_s)
            .map(|p| (p.com[0] - p.rest[0]).hypot(p.com[1] - p.rest[1]))
            .fold(0.0, f64::max)
    }

    /// The lockstep breakdown over the run so far, given its wall time (s).
    pub fn breakdown(&self, wall_s: f64) -> LockstepBreakdown {
        let s = &self.sums;
        let periods = self.last_truth.map(|t| t.periods).unwrap_or(0).max(1);
        let handoff = mean_us(s.handoff);
        let plant = mean_us(s.plant);
        LockstepBreakdown {
            wall_per_tick_us: wall_s * 1e6 / periods as f64,
            hal_to_plant_us: handoff,
            plant_us: plant,
            plant_to_hal_us: (mean_us(s.reply_wait) - handoff - plant).max(0.0),
            hal_publish_us: mean_us(s.finish),
            hal_to_controller_us: mean_us(s.wakeup),
            controller_us: mean_us(s.compute),
            controller_to_hal_us: mean_us(s.command),
            hal_send_us: mean_us(s.send),
        }
    }

    /// Flushes the trace file.
    pub fn finish(&mut self) -> anyhow::Result<()> {
        if let Some(w) = self.trace.as_mut() {
            w.flush()?;
        }
        Ok(())
    }
}
