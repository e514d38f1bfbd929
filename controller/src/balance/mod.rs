//! The balance controller: LIPM balance on both feet, capture-point stepping and a scripted foot
//! lift on one, realised through ankle torques and leg PD.
//!
//! A tick is a pipeline of stages, each a module with its own tests, handing typed values on:
//!
//! 1. `estimate`: the joint readings are checked; leg kinematics (levelled by the sole
//!    normals), odometry of the feet, the CoM, its velocity, the ZMP the measured ankle torques
//!    produced, the disturbance observer's force and the capture point → `estimate::Estimate`;
//! 2. `posture`: the stance legs' joint targets for an upright pelvis over the rest CoM (this
//!    can fail, and nothing has changed before it);
//! 3. `phase`: the support-phase machine (double support, weight shift, a swing) and its
//!    triggers: a capture step when the capture point nears the polygon's edge, a foot that left
//!    the ground or a leg stretched beyond reach, a scripted lift; touchdown → `phase::Support`;
//! 4. `law`: the reference (rest point, MPC plan, lift target) and the LQR, observer and
//!    sliding-mode terms → the desired CoP and how the feet share the weight → `law::CopCommand`;
//! 5. `swing`: the swing foot's foothold (re-planned from the predicted capture point) and its
//!    minimum-jerk path by inverse kinematics;
//! 6. `command`: the joint commands: stance PD, knee feed-forward for each leg's load, ankle
//!    torques for the CoP; swing PD;
//! 7. [`telemetry`].
//!
//! **Frames.** Leg odometry keeps the ankles and headings of the feet in contact fixed in a
//! *world* frame whose x axis is the pelvis heading at the first tick and whose origin is the
//! midpoint of the ankles then. The pelvis heading `ψ̂` is what the feet on the ground say (their
//! world heading less their FK yaw from the pelvis), and the FK is levelled by the sole normals
//! and turned by `ψ̂`. The CoM is the mean over the feet in contact of
//! `ankle_world − ankle_from_pelvis`; a foot that lands is placed at `CoM + ankle_from_pelvis`
//! with heading `ψ̂ + its FK yaw`, so the estimate stays continuous. The stance hips hold the
//! pelvis at the heading reference, which turns at the commanded yaw rate while walking.
//!
//! **Balance (double support).** Per axis the desired ZMP is `p = p_ref − K·[c − c_ref, ċ − ċ_ref]`
//! with `K` the discrete LQR gain of the exact-ZOH LIPM at the nominal rate; the reference is the
//! rest point (LQR) or the MPC plan sampled now (`kind = "mpc"`, planned on another thread; a
//! missing, failed or stale plan falls back to the rest point, counted). The observer's force
//! estimate `f̂` shifts the reference ZMP by `f̂/(mω²)`. The weight share puts the CoP at `p`'s
//! projection on the ankle segment, the ankles add the rest (clamped to the soles less the CoP
//! margin), and each stance knee's feed-forward carries its foot's load.
//!
//! Everything the tick touches is allocated in [`BalanceController::new`].

mod command;
mod estimate;
mod law;
pub mod params;
mod phase;
mod plan;
mod posture;
pub mod statics;
mod step_choice;
mod swing;
pub mod telemetry;
#[cfg(test)]
mod tests;
mod walking;

pub use crate::gains::{PdGains, StanceGains};
pub use params::{BalanceParams, ControllerKind, FootLift, VelocitySource};
pub use statics::{ankle_torques_for_cop, knee_torque_for_load, load_split, loaded_cop_offset};
pub use telemetry::{BalanceTelemetry, Phase, WalkTelemetry};

use crate::estimator::{StanceError, StanceEstimator, VelocityFilter};
use crate::lipm::{Lipm, LipmError};
use crate::lqr::{Lqr, LqrError, dlqr};
use crate::mpc::{MpcInput, MpcPlan, MpcStep, halfplanes_of};
use crate::observer::DisturbanceObserver;
use crate::robust::SlidingMode;
use crate::support::{ConvexPolygon, FootPlacement};
use crate::vertical::{HeightFilter, Vertical, VerticalModel, step_bob};
use estimate::Estimate;
use ipc_types::{JointCommand, JointStateSample, MAX_JOINTS};
use keel_robot::{ConfigError, JointKind, Leg, RobotConfig};
use nalgebra::{Matrix1, Matrix2};
use phase::Support;

/// Why the controller could not be built (a [`ConfigError`] for user input, otherwise a design
/// failure).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BalanceError {
    /// A `[controller]` value is invalid.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The LIPM parameters are invalid.
    #[error("LIPM: {0}")]
    Lipm(#[from] LipmError),
    /// No LQR gain exists for these weights.
    #[error("LQR design: {0}")]
    Lqr(#[from] LqrError),
    /// The observer cannot be designed.
    #[error("disturbance observer")]
    Observer(#[source] crate::observer::ObserverError),
    /// The sliding-mode term cannot be designed.
    #[error("sliding-mode term")]
    Robust(#[source] crate::robust::RobustError),
}

/// Why a tick produced no command; the loop should hold or damp. Small and `Copy` (tick path).
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum TickError {
    /// An input or output slice is shorter than the robot's joint count.
    #[error("{what}: {given} entries, the robot has {expected} joints")]
    TooFewJoints {
        /// Which slice (`positions`, `velocities`, `torques`, `commands`).
        what: &'static str,
        /// Its length.
        given: usize,
        /// Joints in the robot description.
        expected: usize,
    },
    /// The period since the previous tick is not a positive finite number.
    #[error("tick period must be positive and finite, got {dt_s} s")]
    BadPeriod {
        /// The period given, s.
        dt_s: f64,
    },
    /// A joint velocity or torque reading is NaN or infinite.
    #[error("joint {joint}: non-finite {what}")]
    NonFinite {
        /// Robot joint index.
        joint: usize,
        /// `velocity` or `torque`.
        what: &'static str,
    },
    /// The stance estimate failed.
    #[error("stance estimate: {0}")]
    Stance(#[from] StanceError),
    /// The legs cannot hold the pelvis upright at the rest CoM over the measured feet.
    #[error("rest posture of the {leg:?} leg is out of reach")]
    RestPostureUnreachable {
        /// The leg.
        leg: Leg,
    },
}

impl TickError {
    /// The fault code and the joint (or leg) it names, for telemetry.
    pub fn fault(&self) -> (ipc_types::FaultCode, u32) {
        use ipc_types::FaultCode as F;
        match *self {
            TickError::TooFewJoints { .. } => (F::TooFewJoints, 0),
            TickError::BadPeriod { .. } => (F::BadPeriod, 0),
            TickError::NonFinite { joint, what } => (
                if what == "velocity" {
                    F::NonFiniteVelocity
                } else {
                    F::NonFiniteTorque
                },
                joint as u32,
            ),
            TickError::Stance(StanceError::NonFinite { joint }) => {
                (F::NonFinitePosition, joint as u32)
            }
            TickError::Stance(StanceError::TooFewJoints { .. }) => (F::TooFewJoints, 0),
            TickError::RestPostureUnreachable { leg } => (F::PostureUnreachable, leg as u32),
        }
    }
}

/// Joint indices, limits and torque caps of one leg, copied out of the robot description.
#[derive(Debug, Clone, Copy, PartialEq)]
struct LegJoints {
    index: [usize; 6],
    min_rad: [f64; 6],
    max_rad: [f64; 6],
    torque_limit_nm: [f64; 6],
}

/// What does not change after [`BalanceController::new`]: the parameters, the designs and the
/// robot as the controller sees it.
#[derive(Debug, Clone)]
struct Model {
    params: BalanceParams,
    estimator: StanceEstimator,
    lqr: Lqr<2, 1>,
    robust: SlidingMode,
    omega_per_s: f64,
    mass_kg: f64,
    weight_n: f64,
    gravity_m_s2: f64,
    com_height_m: f64,
    sole_bounds: [[f64; 4]; 2],
    /// Reachable CoP offset from the load-split point, `[x_min, x_max, y_min, y_max]`, m.
    reach: [f64; 4],
    legs: [LegJoints; 2],
    joint_count: usize,
    /// The gaits of `params.walking`, as the tick reads them.
    gaits: crate::walk::GaitTable,
}

impl Model {
    /// The CoP offsets from ankle `foot`'s projection its sole allows, less the CoP margin,
    /// `[x_min, x_max, y_min, y_max]`, m. allocates: no.
    fn sole_reach(&self, foot: usize) -> [f64; 4] {
        let m = self.params.cop_margin_m;
        let b = self.sole_bounds[foot];
        [b[0] + m, b[1] - m, b[2] + m, b[3] - m]
    }

    /// The double-support rest point: the midpoint of the ankles `feet_w` plus
    /// `rest_offset_m`. allocates: no.
    fn double_rest(&self, feet_w: &[[f64; 2]; 2]) -> [f64; 2] {
        let r = self.params.rest_offset_m;
        [
            (feet_w[0][0] + feet_w[1][0]) / 2.0 + r[0],
            (feet_w[0][1] + feet_w[1][1]) / 2.0 + r[1],
        ]
    }

    /// Support polygon of the feet in `contact` at `feet_w`, world frame. allocates: no.
    fn support_polygon(
        &self,
        feet_w: &[[f64; 2]; 2],
        foot_yaw_rad: &[f64; 2],
        contact: [bool; 2],
    ) -> ConvexPolygon {
        let foot = |leg: Leg| FootPlacement {
            ankle_xy_m: feet_w[leg as usize],
            yaw_rad: foot_yaw_rad[leg as usize],
            sole_bounds_m: self.sole_bounds[leg as usize],
        };
        // Finite feet never exceed the capacity; the estimate is finite.
        match contact {
            [true, true] => ConvexPolygon::from_feet(&[foot(Leg::Left), foot(Leg::Right)]),
            [true, false] => ConvexPolygon::from_feet(&[foot(Leg::Left)]),
            _ => ConvexPolygon::from_feet(&[foot(Leg::Right)]),
        }
        .unwrap_or(ConvexPolygon::EMPTY)
    }
}

/// The balance controller. Build it once with [`BalanceController::new`]; [`Self::tick`] then
/// allocates nothing.
#[derive(Debug, Clone)]
pub struct BalanceController {
    model: Model,
    filter: VelocityFilter<2>,
    observer: DisturbanceObserver,
    observer_primed: bool,
    scratch: [[f64; MAX_JOINTS]; 3],
    // Odometry and support state.
    time_s: f64,
    feet_w: [[f64; 2]; 2],
    /// World heading of each foot, fixed while it stands (set at the first tick and at each
    /// touchdown), rad.
    feet_yaw_w: [f64; 2],
    /// The heading the pelvis is turned to (ψ_d): the estimate at the first tick, then the
    /// commanded yaw rate integrated while walking, rad.
    heading_ref_rad: f64,
    /// This tick's heading estimate ψ̂, rad.
    heading_rad: f64,
    /// Its rate, low-passed over `YAW_RATE_TAU_S`, rad/s.
    yaw_rate_rad_s: f64,
    odometry_started: bool,
    support: Support,
    last_touchdown_s: f64,
    steps_taken: u32,
    lift_done: bool,
    /// The left foot's weight share the last double-support command asked the knees for.
    commanded_share: Option<f64>,
    mpc_state: MpcState,
    walk: walking::WalkState,
    /// The CoP the last tick commanded, world, m.
    last_p_des: [f64; 2],
    /// The bound on commanded joint rates.
    rate_bound: command::RateBound,
    /// The fastest commanded joint rate this tick asked for, before the bound, rad/s.
    command_rate_rad_s: f64,
    /// The preview planner (with `walking.planner = "preview"`).
    preview: Option<plan::PreviewPlanner>,
    /// The foot the CoM is measured from in the first `ANCHOR_SETTLE_S` of a double support
    /// that a walking touchdown began, and when that touchdown was, s.
    anchor: Option<(Leg, f64)>,
    /// The height filter.
    height_filter: HeightFilter,
    /// This tick's estimate of the CoM's vertical motion.
    vertical: Vertical,
}

/// What the last tick estimated, for the MPC problem.
#[derive(Debug, Clone, Copy, Default)]
struct MpcState {
    time_s: f64,
    com_m: [f64; 2],
    com_vel_m_s: [f64; 2],
    com_acc_m_s2: [f64; 2],
    force_n: [f64; 2],
    foot_yaw_rad: [f64; 2],
}

impl BalanceController {
    /// Validates `params` against the robot and designs the LQR gain and the observer for the
    /// nominal period.
    pub fn new(robot: &RobotConfig, params: &BalanceParams) -> Result<Self, BalanceError> {
        params.validate(robot)?;
        let g = &robot.geometry;
        let dt = 1.0 / params.rate_hz;
        let lipm = Lipm::new(g.com_height_m, g.gravity_m_s2, dt)?;
        let lqr = dlqr(
            &lipm.a,
            &lipm.b,
            &Matrix2::new(params.q_position, 0.0, 0.0, params.q_velocity),
            &Matrix1::new(params.r_zmp),
        )?;
        let sole_bounds = Leg::BOTH.map(|leg| g.sole.bounds(leg));
        let m = params.cop_margin_m;
        // Both feet take the same offset Δ, so it must fit inside both soles.
        let reach = [
            sole_bounds[0][0].max(sole_bounds[1][0]) + m,
            sole_bounds[0][1].min(sole_bounds[1][1]) - m,
            sole_bounds[0][2].max(sole_bounds[1][2]) + m,
            sole_bounds[0][3].min(sole_bounds[1][3]) - m,
        ];
        let legs = Leg::BOTH.map(|leg| {
            let index = JointKind::CHAIN.map(|k| robot.joint_index(leg, k));
            LegJoints {
                index,
                min_rad: index.map(|i| robot.joints[i].position_min_rad),
                max_rad: index.map(|i| robot.joints[i].position_max_rad),
                torque_limit_nm: index.map(|i| robot.joints[i].torque_limit_nm()),
            }
        });
        let observer = DisturbanceObserver::new(&params.observer, lipm.omega_per_s, g.mass_kg, dt)
            .map_err(BalanceError::Observer)?;
        let robust = SlidingMode::new(&params.robust, lipm.omega_per_s, g.mass_kg)
            .map_err(BalanceError::Robust)?;
        let gaits = crate::walk::GaitTable::new(&params.walking);
        let preview = match params.walking.planner {
            crate::walk::WalkPlanner::Preview => {
                let pp = &params.walking.preview;
                let cart =
                    crate::cart_table::CartTable::new(g.com_height_m, g.gravity_m_s2, pp.sample_s)?;
                let gains = crate::preview::PreviewGains::design(
                    cart,
                    pp.weight_zmp_error,
                    pp.weight_jerk,
                    pp.samples(),
                )?;
                Some(plan::PreviewPlanner::new(gains))
            }
            _ => None,
        };
        Ok(Self {
            model: Model {
                params: params.clone(),
                estimator: StanceEstimator::new(robot),
                lqr,
                robust,
                omega_per_s: lipm.omega_per_s,
                mass_kg: g.mass_kg,
                weight_n: g.mass_kg * g.gravity_m_s2,
                gravity_m_s2: g.gravity_m_s2,
                com_height_m: g.com_height_m,
                sole_bounds,
                reach,
                legs,
                joint_count: robot.joints.len(),
                gaits,
            },
            filter: VelocityFilter::new(params.velocity_cutoff_hz).map_err(|e| ConfigError {
                origin: robot.origin.clone(),
                field: "controller.velocity_cutoff_hz".into(),
                message: e.to_string(),
            })?,
            observer,
            observer_primed: false,
            scratch: [[0.0; MAX_JOINTS]; 3],
            time_s: 0.0,
            feet_w: [[0.0; 2]; 2],
            feet_yaw_w: [0.0; 2],
            heading_ref_rad: 0.0,
            heading_rad: 0.0,
            yaw_rate_rad_s: 0.0,
            odometry_started: false,
            support: Support::Double,
            last_touchdown_s: f64::NEG_INFINITY,
            steps_taken: 0,
            lift_done: false,
            commanded_share: None,
            mpc_state: MpcState::default(),
            walk: walking::WalkState::new(&params.walking, &gaits),
            last_p_des: [0.0; 2],
            rate_bound: command::RateBound::default(),
            command_rate_rad_s: 0.0,
            preview,
            anchor: None,
            height_filter: HeightFilter::new(params.height_filter_hz),
            vertical: Vertical::at_rest(g.com_height_m),
        })
    }

    /// The parameters in use.
    pub fn params(&self) -> &BalanceParams {
        &self.model.params
    }

    /// The LQR design: `p_des = p_rest − K·[c − c_rest, ċ]` per axis.
    pub fn lqr(&self) -> &Lqr<2, 1> {
        &self.model.lqr
    }

    /// `K = [k_position (1), k_velocity (s)]`.
    pub fn gain(&self) -> [f64; 2] {
        let k = &self.model.lqr.k;
        [k[(0, 0)], k[(0, 1)]]
    }

    /// Reachable CoP offset from the load-split point, `[x_min, x_max, y_min, y_max]`, m.
    pub fn reachable_offset_m(&self) -> [f64; 4] {
        self.model.reach
    }

    /// Controller time: the sum of the tick periods so far, s.
    pub fn time_s(&self) -> f64 {
        self.time_s
    }

    /// The MPC problem for the state of the last tick: its CoM state and force estimate (decaying
    /// over the horizon, [`crate::mpc::MpcParams::force_decay_s`]), and at every step the
    /// double-support polygon and the rest point (standing; the MPC thread solves it).
    /// allocates: no, blocks: no.
    pub fn mpc_input(&self) -> MpcInput {
        let st = &self.mpc_state;
        let m = &self.model;
        let mp = &m.params.mpc;
        let polygon = m.support_polygon(&self.feet_w, &st.foot_yaw_rad, [true, true]);
        let rest = m.double_rest(&self.feet_w);
        let w2 = m.omega_per_s * m.omega_per_s;
        let mut input = MpcInput {
            time_s: st.time_s,
            com_m: st.com_m,
            com_vel_m_s: st.com_vel_m_s,
            com_acc_m_s2: st.com_acc_m_s2,
            external_force_n: st.force_n,
            ..MpcInput::default()
        }
        .with_every_step(MpcStep::at_rest(
            halfplanes_of(polygon.vertices()),
            rest,
            rest,
        ));
        let walk_plan = (m.params.walking.planner == crate::walk::WalkPlanner::Mpc)
            .then(|| self.support_plan(&self.support, mp.knot_time_s(mp.horizon_steps)))
            .flatten();
        input.walking = walk_plan.is_some();
        // The observer's force as the MPC expects it over the horizon, and the ZMP that holds
        // the CoM at rest against it (walking: the centre of the planned support, and the
        // commanded velocity turned as the walk turns).
        for (k, step) in input.steps[..mp.horizon_steps].iter_mut().enumerate() {
            let f = mp.predicted_force_n(st.force_n, k + 1);
            step.external_force_n = f;
            let shift = f.map(|f| f / (m.mass_kg * w2));
            let Some(plan) = &walk_plan else {
                step.zmp_ref_m = [0, 1].map(|i| rest[i] + shift[i]);
                continue;
            };
            let t = mp.knot_time_s(k + 1);
            let (edges, count) = halfplanes_of(plan.polygon(m, t).vertices());
            let zmp = plan.zmp_ref(m, t);
            let v = self.walk.filter.applied;
            step.edges = edges;
            step.edge_count = count;
            step.zmp_ref_m = [0, 1].map(|i| zmp[i] + shift[i]);
            step.com_ref_m = zmp;
            step.velocity_ref_m_s = turn([v[0], v[1]], self.heading_ahead(t));
        }
        input
    }

    /// Forgets the velocity and force estimates (call after a gap in the joint data, before
    /// resuming). allocates: no, blocks: no.
    pub fn reset(&mut self) {
        self.filter.reset();
        self.observer_primed = false;
        self.commanded_share = None;
        self.rate_bound.reset();
        self.height_filter.reset();
        self.anchor = None;
    }

    /// One control tick from a hal sample: copies positions, velocities and torques out of it
    /// and calls [`Self::tick`]. allocates: no, blocks: no.
    pub fn tick_sample(
        &mut self,
        sample: &JointStateSample,
        dt_s: f64,
        out: &mut [JointCommand],
    ) -> Result<BalanceTelemetry, TickError> {
        let n = (sample.joint_count as usize).min(MAX_JOINTS);
        if n < self.model.joint_count {
            return Err(TickError::TooFewJoints {
                what: "joint-state sample",
                given: n,
                expected: self.model.joint_count,
            });
        }
        let mut q = [0.0; MAX_JOINTS];
        let mut qd = [0.0; MAX_JOINTS];
        let mut tau = [0.0; MAX_JOINTS];
        for (i, s) in sample.joints[..n].iter().enumerate() {
            q[i] = s.position_rad;
            qd[i] = s.velocity_rad_s;
            tau[i] = s.torque_nm;
        }
        self.tick(&q[..n], &qd[..n], &tau[..n], dt_s, out)
    }

    /// One control tick without an MPC plan; see [`Self::tick_with_plan`].
    /// allocates: no, blocks: no.
    pub fn tick(
        &mut self,
        q: &[f64],
        qd: &[f64],
        tau: &[f64],
        dt_s: f64,
        out: &mut [JointCommand],
    ) -> Result<BalanceTelemetry, TickError> {
        self.tick_with_plan(q, qd, tau, dt_s, None, out)
    }

    /// How far the CoM leans over the support the controller assumes now, degrees from the
    /// vertical through the centre of the ankles in contact, at the joint positions `q`.
    /// allocates: no.
    pub fn lean_deg(&self, q: &[f64]) -> f64 {
        let contact = self.support.contact();
        let kin = estimate::world_kinematics(&self.model, q, contact, None);
        estimate::lean_deg(&kin, contact)
    }

    /// One control tick. `q` (rad), `qd` (rad/s) and `tau` (N·m, measured) are indexed by robot
    /// joint index; `dt_s` is the time since the previous tick; `plan` is the newest MPC plan
    /// (used with `kind = "mpc"`); `out[i]` receives joint `i`'s command (entries beyond the
    /// joint count are left alone). On error nothing changes and `out` is untouched.
    /// allocates: no, blocks: no.
    pub fn tick_with_plan(
        &mut self,
        q: &[f64],
        qd: &[f64],
        tau: &[f64],
        dt_s: f64,
        plan: Option<&MpcPlan>,
        out: &mut [JointCommand],
    ) -> Result<BalanceTelemetry, TickError> {
        estimate::check_inputs(&self.model, q, qd, tau, out.len(), dt_s)?;
        let contact = self.support.contact();
        // In a double support that a touchdown began, the feet are measured from the foot that
        // stood before (the anchor): it levels the kinematics, gives the heading and the CoM,
        // and the landed foot's position and heading are refined from it every tick. The
        // touchdown is detected a few millimetres above the ground, and a mean over both feet
        // would jump as the landed foot settles (docs/walking.md, *Odometry*).
        let anchor = self.anchor.filter(|&(_, t0)| {
            contact == [true, true] && self.time_s + dt_s - t0 <= ANCHOR_SETTLE_S
        });
        let measured_from = match anchor {
            Some((a, _)) => {
                let mut only = [false; 2];
                only[a as usize] = true;
                only
            }
            None => contact,
        };
        let yaw = self.odometry_started.then_some(&self.feet_yaw_w);
        let kin = estimate::world_kinematics(&self.model, q, measured_from, yaw);
        let (mut feet_w, mut feet_yaw_w) = self.odometry_feet(&kin);
        let com = match anchor {
            Some((a, _)) => {
                let com = estimate::com_world(&feet_w, &kin, measured_from);
                let o = other(a) as usize;
                feet_w[o] = [com[0] + kin.ankle[o].x, com[1] + kin.ankle[o].y];
                feet_yaw_w[o] = kin.yaw[o];
                com
            }
            None => estimate::com_world(&feet_w, &kin, contact),
        };
        let heading_ref = self.next_heading_ref(&kin, &feet_yaw_w, contact, dt_s);
        // An unreachable rest posture is an error, and nothing may change before it.
        let stance = posture::stance_targets(
            &self.model,
            &posture::Pose {
                kin: &kin,
                feet_w: &feet_w,
                feet_yaw_w: &feet_yaw_w,
                heading_rad: heading_ref,
                walking: self.walk.active
                    || matches!(self.support, Support::Shift { walk: true, .. }),
                height_m: self.height_target(self.time_s + dt_s).z_m,
            },
            com,
            contact,
            q,
        )?;
        self.feet_w = feet_w;
        self.feet_yaw_w = feet_yaw_w;
        self.anchor = anchor;
        self.heading_ref_rad = heading_ref;
        if self.odometry_started {
            let rate = (kin.heading_rad - self.heading_rad) / dt_s;
            let a = dt_s / (YAW_RATE_TAU_S + dt_s);
            self.yaw_rate_rad_s += a * (rate - self.yaw_rate_rad_s);
        }
        self.heading_rad = kin.heading_rad;
        self.odometry_started = true;
        self.time_s += dt_s;
        self.advance_command(dt_s);

        self.vertical = self.measure_height(&kin, contact, dt_s);
        let est = self.estimate(q, qd, tau, &kin, com, contact, dt_s)?;
        let support = self.advance_support(&est, &kin, q);
        self.advance_planner(&support, &est);
        let cop = self.cop_command(support, &est, plan);
        self.last_p_des = cop.p_des_m;
        // (With the contact this tick started with: the share the next ZMP estimate assumes.)
        self.commanded_share =
            (contact == [true, true]).then_some(cop.loads_n[0] / self.support_n());
        let (support, swing_angles) = self.plan_swing(support, &est, &cop, &kin);
        // A foot that landed this tick had no stance posture yet (it was in the air when the
        // postures were solved): it holds the angles it landed with until the next tick.
        let mut stance = stance;
        for leg in Leg::BOTH {
            let i = leg as usize;
            if support.contact()[i] && !contact[i] {
                stance[i] = self.model.estimator.leg_angles(q, leg);
            }
        }
        command::write(
            &self.model,
            &command::Inputs {
                kin: &kin,
                stance: &stance,
                cop: &cop,
                swing: swing_angles,
                heading_rate_rad_s: self.heading_rate(),
                q,
                qd,
            },
            out,
        );
        let n = self.model.joint_count;
        let max_rate = self.model.params.walking.max_command_rate_rad_s;
        self.command_rate_rad_s = self.rate_bound.apply(&mut out[..n], dt_s, max_rate);

        // The MPC's next problem is built from this state when the loop asks for it.
        self.mpc_state = MpcState {
            time_s: self.time_s,
            com_m: est.com_m,
            com_vel_m_s: est.com_vel_m_s,
            com_acc_m_s2: est.com_acc_m_s2,
            force_n: est.force_n,
            foot_yaw_rad: kin.yaw,
        };
        self.support = support;
        Ok(self.telemetry(&est, &cop, &kin))
    }

    /// The feet's odometry for this tick, ankles and headings: as they stand, or (first tick)
    /// centred on the origin, turned as the pelvis sees them.
    fn odometry_feet(&self, kin: &estimate::Kinematics) -> ([[f64; 2]; 2], [f64; 2]) {
        if self.odometry_started {
            return (self.feet_w, self.feet_yaw_w);
        }
        let mid = [
            (kin.ankle[0].x + kin.ankle[1].x) / 2.0,
            (kin.ankle[0].y + kin.ankle[1].y) / 2.0,
        ];
        (
            [0, 1].map(|i| [kin.ankle[i].x - mid[0], kin.ankle[i].y - mid[1]]),
            kin.yaw,
        )
    }

    /// The heading reference for this tick: the estimate at the first tick; while walking,
    /// advanced by the commanded yaw rate; always within what the stance hips can turn from
    /// the feet on the ground (`TURN_MARGIN_RAD` inside their yaw limits). allocates: no.
    fn next_heading_ref(
        &self,
        kin: &estimate::Kinematics,
        feet_yaw_w: &[f64; 2],
        contact: [bool; 2],
        dt_s: f64,
    ) -> f64 {
        if !self.odometry_started {
            return kin.heading_rad;
        }
        let mut h = self.heading_ref_rad + self.heading_rate() * dt_s;
        for leg in Leg::BOTH {
            let i = leg as usize;
            if !contact[i] {
                continue;
            }
            let k = JointKind::HipYaw as usize;
            let lj = &self.model.legs[i];
            // Hip yaw q = φ_foot − ψ, so ψ ∈ [φ − q_max, φ − q_min].
            let lo = feet_yaw_w[i] - (lj.max_rad[k] - TURN_MARGIN_RAD);
            let hi = feet_yaw_w[i] - (lj.min_rad[k] + TURN_MARGIN_RAD);
            if lo <= hi {
                h = h.clamp(lo, hi);
            }
        }
        h
    }

    /// Hip `leg`'s offset from the CoM on the ground, world axes (turned by the heading
    /// estimate), m. allocates: no.
    fn hip_w(&self, leg: Leg) -> [f64; 2] {
        let h = self.model.estimator.legs().hip(leg);
        turn([h.x, h.y], self.heading_rad)
    }

    /// The rate the heading reference turns at: the commanded yaw rate while walking, rad/s.
    fn heading_rate(&self) -> f64 {
        if self.walk.active {
            self.walk.filter.applied[2]
        } else {
            0.0
        }
    }

    /// The CoM height the stance legs hold at controller time `now_s`: the nominal one, plus a
    /// walking step's rise over its single support ([`crate::vertical::step_bob`]), with its
    /// rates. allocates: no.
    fn height_target(&self, now_s: f64) -> Vertical {
        let h0 = self.model.com_height_m;
        match self.support {
            Support::Swing(s) if s.walk => {
                let b = step_bob(s.bob_m, now_s - s.started_s, s.duration_s);
                Vertical {
                    z_m: h0 + b.z_m,
                    ..b
                }
            }
            _ => Vertical::at_rest(h0),
        }
    }

    /// The CoM's height and its rates: the commanded height ([`Self::height_target`]) plus the
    /// filtered deviation of the measurement from it. The measurement is the height over the
    /// soles of the feet in `contact` along each foot's own normal, the larger of two (a foot
    /// already unloaded, before the controller knows, reads low), its deviation held within
    /// `MAX_HEIGHT_DEVIATION_M`. allocates: no.
    fn measure_height(
        &mut self,
        kin: &estimate::Kinematics,
        contact: [bool; 2],
        dt_s: f64,
    ) -> Vertical {
        let h = kin.height_over_sole_m;
        let z = match contact {
            [true, true] => h[0].max(h[1]),
            [false, true] => h[1],
            _ => h[0],
        };
        // The filter observes the deviation from the height the legs were commanded to, whose
        // rates are known exactly: only the deviation (the legs' lag behind their commands)
        // carries the filter's lag.
        let r = self.height_target(self.time_s);
        let dev = (z - r.z_m).clamp(-MAX_HEIGHT_DEVIATION_M, MAX_HEIGHT_DEVIATION_M);
        let d = self.height_filter.update(dev, dt_s);
        Vertical {
            z_m: r.z_m + d.z_m,
            zd_m_s: r.zd_m_s + d.zd_m_s,
            zdd_m_s2: r.zdd_m_s2 + d.zdd_m_s2,
        }
    }

    /// `κ = ω²/ω₀²` of this tick's vertical motion while walking (1 standing, and with
    /// `vertical_model = "constant"`). Standing, the legs hold a constant height and what the
    /// joints say of its changes is mostly contact transients (after a push, a foot the plant
    /// has unloaded before the controller knows): on the push sweep the measured model lost a
    /// bisection step sideways (41.85 → 40.87 N·s at 90°), so it is applied while walking only.
    /// allocates: no.
    fn omega_ratio(&self) -> f64 {
        self.modelled_vertical().map_or(1.0, |v| {
            v.omega_ratio(self.model.gravity_m_s2, self.model.com_height_m)
        })
    }

    /// The normal load the feet carry this tick, `m(g + z̈)` while walking (`mg` standing, and
    /// with `vertical_model = "constant"`), N. allocates: no.
    fn support_n(&self) -> f64 {
        self.modelled_vertical().map_or(self.model.weight_n, |v| {
            self.model.mass_kg * v.support_m_s2(self.model.gravity_m_s2)
        })
    }

    /// The vertical motion the horizontal model takes into account this tick: the estimate
    /// while walking with `vertical_model = "measured"`, else none. allocates: no.
    fn modelled_vertical(&self) -> Option<&Vertical> {
        (self.model.params.vertical_model == VerticalModel::Measured && self.walk.active)
            .then_some(&self.vertical)
    }

    /// The telemetry of a tick. allocates: no.
    fn telemetry(
        &self,
        est: &Estimate,
        cop: &law::CopCommand,
        kin: &estimate::Kinematics,
    ) -> BalanceTelemetry {
        let m = &self.model;
        let poly_now = m.support_polygon(&self.feet_w, &kin.yaw, self.support.contact());
        BalanceTelemetry {
            com_m: est.com_m,
            com_vel_m_s: est.com_vel_m_s,
            com_height_m: self.vertical.z_m,
            com_acc_z_m_s2: self.vertical.zdd_m_s2,
            zmp_desired_m: cop.cop_m,
            zmp_estimated_m: est.zmp_m,
            capture_point_m: est.capture_point_m,
            zmp_margin_m: poly_now.signed_distance(est.zmp_m),
            capture_point_margin_m: poly_now.signed_distance(est.capture_point_m),
            load_left: cop.loads_n[0] / self.support_n(),
            cop_saturated: cop.saturated,
            rest_m: cop.rest_m,
            observer_force_n: est.force_n,
            phase: self.support.phase(),
            steps_taken: self.steps_taken,
            used_plan: cop.used_plan,
            plan_fallback: cop.plan_fallback,
            walk: self.walk_telemetry(kin),
            command_rate_rad_s: self.command_rate_rad_s,
            command_rate_limited: self.rate_bound.limited,
            swing_step: match self.support {
                Support::Swing(s) if !s.lift => {
                    let a = self.feet_w[other(s.leg) as usize];
                    Some((s.leg, [s.to_m[0] - a[0], s.to_m[1] - a[1]]))
                }
                _ => None,
            },
        }
    }
}

impl BalanceController {
    /// Walking, command and feet for the telemetry. allocates: no.
    fn walk_telemetry(&self, kin: &estimate::Kinematics) -> telemetry::WalkTelemetry {
        let f = &self.walk.filter;
        let (next_footsteps, footstep_count) = self.planned_footsteps();
        telemetry::WalkTelemetry {
            walking: self.walk.active,
            command: f.applied,
            gait: self.model.gaits.name(self.walk.gait_index),
            command_age_s: f.age_s(self.time_s),
            command_clamped: f.clamped,
            commands_clamped: f.clamped_count,
            feet_m: self.feet_w,
            feet_yaw_rad: kin.yaw,
            contact: self.support.contact(),
            next_footsteps,
            footstep_count,
            heading_rad: self.heading_rad,
            yaw_rate_rad_s: self.yaw_rate_rad_s,
        }
    }
}

/// Time constant of the yaw-rate estimate's low-pass, s.
const YAW_RATE_TAU_S: f64 = 0.05;
/// How long after a walking touchdown the landed foot is still refined from the other, s.
const ANCHOR_SETTLE_S: f64 = 0.03;
/// The measured height's deviation from the commanded one is held within this, m: a foot the
/// plant or the ground has already unloaded (the controller learns of it a few ticks later)
/// reads a body centimetres off, which is not how far a stance leg lags its command.
const MAX_HEIGHT_DEVIATION_M: f64 = 0.02;

/// How far inside its yaw limits a stance hip keeps the heading reference, rad.
const TURN_MARGIN_RAD: f64 = 0.1;

/// `v` (world) in the frame turned by `yaw_rad`, or back with `-yaw_rad`. allocates: no.
fn turn(v: [f64; 2], yaw_rad: f64) -> [f64; 2] {
    let (s, c) = yaw_rad.sin_cos();
    [c * v[0] - s * v[1], s * v[0] + c * v[1]]
}

/// The other leg.
fn other(leg: Leg) -> Leg {
    match leg {
        Leg::Left => Leg::Right,
        Leg::Right => Leg::Left,
    }
}
