//! The double-support balance controller: LQR on the ZMP-input LIPM, realised through the ankle
//! torques, with the rest of each leg held by PD at the posture of the rest CoM.
//!
//! Per tick: the stance estimate gives the CoM `c` relative to the support frame (midpoint of the
//! ankles) and the velocity filter `ċ`; per axis the desired ZMP is `p_des = p_rest − K·[c −
//! c_rest, ċ]` with `K` the discrete LQR gain of the exact ZOH LIPM at the nominal rate. The
//! normal loads follow from the CoM by the load split `t` (`N_L = t·m·g`, `N_R = (1 − t)·m·g`),
//! which fixes the load-split point `m = t·a_L + (1 − t)·a_R`; both feet get the same CoP offset
//! `Δ = p_des − m`, clamped so that each foot's CoP stays inside its sole shrunk by the safety
//! margin, and the ankle torques that place it are `τ_pitch = N·Δx/cos(q_roll)`,
//! `τ_roll = −N·Δy`, sent as pure feed-forward (kp = kd = 0). Hip yaw is held at zero and the
//! other leg joints by PD at the inverse kinematics of the upright pelvis at the rest CoM over the
//! measured feet. Everything the tick touches is allocated in [`BalanceController::new`].

use crate::estimator::{Stance, StanceError, StanceEstimator, VelocityFilter};
use crate::kinematics::rot_z;
use crate::lipm::{Lipm, LipmError, capture_point};
use crate::lqr::{Lqr, LqrError, dlqr};
use crate::support::{ConvexPolygon, FootPlacement};
use ipc_types::process::RealtimeConfig;
use ipc_types::robot::{ConfigError, JointKind, Leg, RobotConfig, parse_section};
use ipc_types::{ControllerTelemetry, JointCommand, JointStateSample, MAX_JOINTS};
use nalgebra::{Matrix1, Matrix2, Vector3};
use serde::Deserialize;

/// PD gains of one joint, in joint space.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PdGains {
    /// Position gain, N·m/rad.
    pub kp_nm_per_rad: f64,
    /// Velocity gain, N·m·s/rad.
    pub kd_nm_s_per_rad: f64,
}

/// Stance PD gains per joint kind. The ankles are torque-controlled (kp = kd = 0) and have none.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StanceGains {
    /// Hip yaw, held at 0. Default kp 60 N·m/rad, kd 1.5 N·m·s/rad.
    pub hip_yaw: PdGains,
    /// Hip roll. Default kp 250 N·m/rad, kd 3 N·m·s/rad.
    pub hip_roll: PdGains,
    /// Hip pitch. Default kp 250 N·m/rad, kd 3 N·m·s/rad.
    pub hip_pitch: PdGains,
    /// Knee. Default kp 400 N·m/rad, kd 4 N·m·s/rad.
    pub knee: PdGains,
}

impl Default for StanceGains {
    fn default() -> Self {
        let pd = |kp, kd| PdGains {
            kp_nm_per_rad: kp,
            kd_nm_s_per_rad: kd,
        };
        Self {
            hip_yaw: pd(60.0, 1.5),
            hip_roll: pd(250.0, 3.0),
            hip_pitch: pd(250.0, 3.0),
            knee: pd(400.0, 4.0),
        }
    }
}

impl StanceGains {
    /// Gains of a PD-held joint kind; `None` for the torque-controlled ankles.
    pub fn of(&self, kind: JointKind) -> Option<PdGains> {
        match kind {
            JointKind::HipYaw => Some(self.hip_yaw),
            JointKind::HipRoll => Some(self.hip_roll),
            JointKind::HipPitch => Some(self.hip_pitch),
            JointKind::Knee => Some(self.knee),
            JointKind::AnklePitch | JointKind::AnkleRoll => None,
        }
    }

    fn field(kind: JointKind) -> &'static str {
        match kind {
            JointKind::HipYaw => "hip_yaw",
            JointKind::HipRoll => "hip_roll",
            JointKind::HipPitch => "hip_pitch",
            JointKind::Knee => "knee",
            JointKind::AnklePitch => "ankle_pitch",
            JointKind::AnkleRoll => "ankle_roll",
        }
    }
}

/// Where the CoM velocity comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum VelocitySource {
    /// The [`VelocityFilter`] on the FK CoM position (default).
    Filter,
    /// The measured joint velocities through the FK Jacobian (no filter lag, but the encoder
    /// velocity noise passes through unfiltered).
    JointVelocities,
}

/// The `[controller]` section of the robot description.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BalanceParams {
    /// Control rate, Hz; the LQR gain is designed for this period. Default 1000.
    pub rate_hz: f64,
    /// LQR weight on the CoM position error, 1/m². Default 100.
    pub q_position: f64,
    /// LQR weight on the CoM velocity, s²/m². Default 1.
    pub q_velocity: f64,
    /// LQR weight on the ZMP offset from rest, 1/m². Default 10.
    pub r_zmp: f64,
    /// Consecutive stale joint-state ticks after which the loop holds instead of balancing.
    /// Default 3. (Read by the loop; the controller itself does not count.)
    pub stale_ticks: u32,
    /// Cutoff of the CoM velocity filter, Hz. Default 15.
    pub velocity_cutoff_hz: f64,
    /// CoM velocity source. Default `filter`.
    pub velocity_source: VelocitySource,
    /// Distance the commanded per-foot CoP keeps from its sole's edges, m. Default 0.02.
    pub cop_margin_m: f64,
    /// Rest point (CoM and ZMP at rest) relative to the midpoint of the ankles, support frame,
    /// m. Default `[0, 0]`.
    pub rest_offset_m: [f64; 2],
    /// Stance PD gains.
    pub stance_gains: StanceGains,
    /// Real-time settings of the tick thread (applied by the loop, not by this library).
    /// Default SCHED_FIFO 75 (below the hal's 80, so the bus cycle preempts the controller on a
    /// shared core), memory locked, no pinning. A `[controller.realtime]` table replaces this
    /// default as a whole: keys it leaves out take [`RealtimeConfig`]'s own defaults (0, false,
    /// none), as in the hal's section.
    pub realtime: RealtimeConfig,
}

impl Default for BalanceParams {
    fn default() -> Self {
        Self {
            rate_hz: 1000.0,
            q_position: 100.0,
            q_velocity: 1.0,
            r_zmp: 10.0,
            stale_ticks: 3,
            velocity_cutoff_hz: 15.0,
            velocity_source: VelocitySource::Filter,
            cop_margin_m: 0.02,
            rest_offset_m: [0.0, 0.0],
            stance_gains: StanceGains::default(),
            realtime: RealtimeConfig {
                fifo_priority: 75,
                lock_memory: true,
                cpu: None,
            },
        }
    }
}

impl BalanceParams {
    /// Parses and validates the robot description's `[controller]` section.
    pub fn from_robot(robot: &RobotConfig) -> Result<Self, ConfigError> {
        let p: Self = parse_section(&robot.controller, "controller", &robot.origin)?;
        p.validate(robot)?;
        Ok(p)
    }

    /// Checks the values against each other and against the robot. Errors name the field.
    pub fn validate(&self, robot: &RobotConfig) -> Result<(), ConfigError> {
        let err = |field: &str, message: String| ConfigError {
            origin: robot.origin.clone(),
            field: format!("controller.{field}"),
            message,
        };
        let positive = |field: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(err(
                    field,
                    format!("must be a positive finite number, got {v}"),
                ))
            }
        };
        positive("rate_hz", self.rate_hz)?;
        positive("r_zmp", self.r_zmp)?;
        positive("velocity_cutoff_hz", self.velocity_cutoff_hz)?;
        for (field, v) in [
            ("q_position", self.q_position),
            ("q_velocity", self.q_velocity),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(err(field, format!("must be a finite number ≥ 0, got {v}")));
            }
        }
        if self.q_position == 0.0 {
            return Err(err(
                "q_position",
                "must be > 0: without it the CoM position drifts".into(),
            ));
        }
        if !(0..=99).contains(&self.realtime.fifo_priority) {
            return Err(err(
                "realtime.fifo_priority",
                format!(
                    "must lie in 0..=99 (0: default scheduler), got {}",
                    self.realtime.fifo_priority
                ),
            ));
        }
        if self.stale_ticks == 0 {
            return Err(err("stale_ticks", "must be ≥ 1".into()));
        }
        let nyquist = self.rate_hz / 2.0;
        if self.velocity_cutoff_hz >= nyquist {
            return Err(err(
                "velocity_cutoff_hz",
                format!(
                    "must be below half the control rate ({nyquist} Hz), got {}",
                    self.velocity_cutoff_hz
                ),
            ));
        }
        let sole = &robot.geometry.sole;
        let max_margin = ((sole.front_m + sole.back_m) / 2.0).min(sole.inner_m.min(sole.outer_m));
        if !(self.cop_margin_m.is_finite()
            && self.cop_margin_m >= 0.0
            && self.cop_margin_m < max_margin)
        {
            return Err(err(
                "cop_margin_m",
                format!(
                    "must lie in [0, {max_margin}) m (the narrowest half-sole), got {}",
                    self.cop_margin_m
                ),
            ));
        }
        let [x, y] = self.rest_offset_m;
        let (x_lo, x_hi) = (
            -sole.back_m + self.cop_margin_m,
            sole.front_m - self.cop_margin_m,
        );
        if !(x.is_finite() && x >= x_lo && x <= x_hi) {
            return Err(err(
                "rest_offset_m",
                format!("x must lie in [{x_lo}, {x_hi}] m (the soles less the margin), got {x}"),
            ));
        }
        let half_width = robot.geometry.hip_width_m / 2.0;
        if !(y.is_finite() && y.abs() < half_width) {
            return Err(err(
                "rest_offset_m",
                format!("y must lie strictly between the ankles (|y| < {half_width} m), got {y}"),
            ));
        }
        for kind in [
            JointKind::HipYaw,
            JointKind::HipRoll,
            JointKind::HipPitch,
            JointKind::Knee,
        ] {
            let g = self.stance_gains.of(kind).expect("PD-held kind");
            for leg in Leg::BOTH {
                let j = &robot.joints[robot.joint_index(leg, kind)];
                let name = StanceGains::field(kind);
                if !(g.kp_nm_per_rad.is_finite()
                    && g.kp_nm_per_rad >= 0.0
                    && g.kp_nm_per_rad <= j.motor.kp_max_nm_per_rad)
                {
                    return Err(err(
                        &format!("stance_gains.{name}.kp_nm_per_rad"),
                        format!(
                            "must lie in [0, {}] (the {} range of joint `{}`), got {}",
                            j.motor.kp_max_nm_per_rad, j.motor.name, j.name, g.kp_nm_per_rad
                        ),
                    ));
                }
                if !(g.kd_nm_s_per_rad.is_finite()
                    && g.kd_nm_s_per_rad >= 0.0
                    && g.kd_nm_s_per_rad <= j.motor.kd_max_nm_s_per_rad)
                {
                    return Err(err(
                        &format!("stance_gains.{name}.kd_nm_s_per_rad"),
                        format!(
                            "must lie in [0, {}] (the {} range of joint `{}`), got {}",
                            j.motor.kd_max_nm_s_per_rad, j.motor.name, j.name, g.kd_nm_s_per_rad
                        ),
                    ));
                }
            }
        }
        Ok(())
    }
}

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

/// What one tick estimated and decided, support frame (see [`crate::estimator`]), SI units.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct BalanceTelemetry {
    /// CoM, m.
    pub com_m: [f64; 2],
    /// CoM velocity, m/s.
    pub com_vel_m_s: [f64; 2],
    /// CoM height above the soles, m.
    pub com_height_m: f64,
    /// Desired total ZMP/CoP after clamping, m.
    pub zmp_desired_m: [f64; 2],
    /// ZMP from the measured ankle torques, m.
    pub zmp_estimated_m: [f64; 2],
    /// Capture point `ξ = c + ċ/ω`, m.
    pub capture_point_m: [f64; 2],
    /// Signed distance of the estimated ZMP to the support polygon, m (positive inside).
    pub zmp_margin_m: f64,
    /// Signed distance of the capture point to the support polygon, m: well negative means the
    /// ankles alone cannot stop the CoM.
    pub capture_point_margin_m: f64,
    /// Share of the weight on the left foot, `t` in [0, 1].
    pub load_left: f64,
    /// Whether the LQR's ZMP was clamped to the reachable set this tick.
    pub cop_saturated: bool,
}

impl BalanceTelemetry {
    /// Copies the estimates into the wire telemetry (the loop fills header, timing and mode).
    /// allocates: no, blocks: no.
    pub fn write_to(&self, t: &mut ControllerTelemetry) {
        t.com_m = self.com_m;
        t.com_vel_m_s = self.com_vel_m_s;
        t.zmp_desired_m = self.zmp_desired_m;
        t.zmp_estimated_m = self.zmp_estimated_m;
        t.capture_point_m = self.capture_point_m;
        t.zmp_margin_m = self.zmp_margin_m;
    }
}

/// Load split between the feet: the weight share `t` of the left foot, from the horizontal CoM
/// `c` and the ankle projections, `t = ((c − a_R)·(a_L − a_R))/|a_L − a_R|²` clamped to [0, 1]
/// (0.5 if the ankles coincide). allocates: no, blocks: no.
pub fn load_split(c: [f64; 2], ankle_left: [f64; 2], ankle_right: [f64; 2]) -> f64 {
    let d = [
        ankle_left[0] - ankle_right[0],
        ankle_left[1] - ankle_right[1],
    ];
    let len2 = d[0] * d[0] + d[1] * d[1];
    if len2.is_nan() || len2 <= 1e-12 {
        return 0.5;
    }
    (((c[0] - ankle_right[0]) * d[0] + (c[1] - ankle_right[1]) * d[1]) / len2).clamp(0.0, 1.0)
}

/// Ankle torques `(τ_pitch, τ_roll)` (N·m) that put a foot's CoP at offset `d` (m, foot frame)
/// from its ankle projection under normal load `normal_n` (N), with ankle roll `q_roll`:
/// `τ_pitch = N·dx/cos(q_roll)`, `τ_roll = −N·dy`. allocates: no, blocks: no.
pub fn ankle_torques_for_cop(d: [f64; 2], normal_n: f64, q_roll_rad: f64) -> (f64, f64) {
    (normal_n * d[0] / q_roll_rad.cos(), -normal_n * d[1])
}

/// The load-weighted CoP offset `N·d` (N·m, foot frame) that ankle torques produce — the inverse
/// of [`ankle_torques_for_cop`] times the load: `N·dx = τ_pitch·cos(q_roll)`, `N·dy = −τ_roll`.
/// Keeping the load factor avoids dividing by the load of an unloaded foot.
/// allocates: no, blocks: no.
pub fn loaded_cop_offset(tau_pitch_nm: f64, tau_roll_nm: f64, q_roll_rad: f64) -> [f64; 2] {
    [tau_pitch_nm * q_roll_rad.cos(), -tau_roll_nm]
}

/// Joint indices, limits and torque caps of one leg, copied out of the robot description.
#[derive(Debug, Clone, Copy, PartialEq)]
struct LegJoints {
    index: [usize; 6],
    min_rad: [f64; 6],
    max_rad: [f64; 6],
    torque_limit_nm: [f64; 6],
}

/// The balance controller. Build it once with [`BalanceController::new`]; [`Self::tick`] then
/// allocates nothing.
#[derive(Debug, Clone)]
pub struct BalanceController {
    params: BalanceParams,
    estimator: StanceEstimator,
    filter: VelocityFilter<2>,
    lqr: Lqr<2, 1>,
    omega_per_s: f64,
    weight_n: f64,
    com_height_m: f64,
    sole_bounds: [[f64; 4]; 2],
    /// Reachable CoP offset from the load-split point, `[x_min, x_max, y_min, y_max]`, m.
    reach: [f64; 4],
    legs: [LegJoints; 2],
    joint_count: usize,
    scratch: [[f64; MAX_JOINTS]; 3],
}

impl BalanceController {
    /// Validates `params` against the robot and designs the LQR gain for the nominal period.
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
        Ok(Self {
            params: params.clone(),
            estimator: StanceEstimator::new(robot),
            filter: VelocityFilter::new(params.velocity_cutoff_hz).map_err(|e| ConfigError {
                origin: robot.origin.clone(),
                field: "controller.velocity_cutoff_hz".into(),
                message: e.to_string(),
            })?,
            lqr,
            omega_per_s: lipm.omega_per_s,
            weight_n: g.mass_kg * g.gravity_m_s2,
            com_height_m: g.com_height_m,
            sole_bounds,
            reach,
            legs,
            joint_count: robot.joints.len(),
            scratch: [[0.0; MAX_JOINTS]; 3],
        })
    }

    /// The parameters in use.
    pub fn params(&self) -> &BalanceParams {
        &self.params
    }

    /// The LQR design: `p_des = p_rest − K·[c − c_rest, ċ]` per axis.
    pub fn lqr(&self) -> &Lqr<2, 1> {
        &self.lqr
    }

    /// `K = [k_position (1), k_velocity (s)]`.
    pub fn gain(&self) -> [f64; 2] {
        [self.lqr.k[(0, 0)], self.lqr.k[(0, 1)]]
    }

    /// Reachable CoP offset from the load-split point, `[x_min, x_max, y_min, y_max]`, m.
    pub fn reachable_offset_m(&self) -> [f64; 4] {
        self.reach
    }

    /// Forgets the velocity estimate (call after a gap in the joint data, before resuming).
    /// allocates: no, blocks: no.
    pub fn reset(&mut self) {
        self.filter.reset();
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
        if n < self.joint_count {
            return Err(TickError::TooFewJoints {
                what: "joint-state sample",
                given: n,
                expected: self.joint_count,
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

    /// One control tick. `q` (rad), `qd` (rad/s) and `tau` (N·m, measured) are indexed by robot
    /// joint index; `dt_s` is the time since the previous tick; `out[i]` receives joint `i`'s
    /// command (entries beyond the joint count are left alone). On error `out` is untouched.
    /// allocates: no, blocks: no.
    pub fn tick(
        &mut self,
        q: &[f64],
        qd: &[f64],
        tau: &[f64],
        dt_s: f64,
        out: &mut [JointCommand],
    ) -> Result<BalanceTelemetry, TickError> {
        let n = self.joint_count;
        for (what, len) in [
            ("positions", q.len()),
            ("velocities", qd.len()),
            ("torques", tau.len()),
            ("commands", out.len()),
        ] {
            if len < n {
                return Err(TickError::TooFewJoints {
                    what,
                    given: len,
                    expected: n,
                });
            }
        }
        if !(dt_s.is_finite() && dt_s > 0.0) {
            return Err(TickError::BadPeriod { dt_s });
        }
        for leg in &self.legs {
            for &i in &leg.index {
                if !qd[i].is_finite() {
                    return Err(TickError::NonFinite {
                        joint: i,
                        what: "velocity",
                    });
                }
                if !tau[i].is_finite() {
                    return Err(TickError::NonFinite {
                        joint: i,
                        what: "torque",
                    });
                }
            }
        }
        let stance = self.estimator.estimate(q)?;
        let c = stance.com_m;
        let v = match self.params.velocity_source {
            VelocitySource::Filter => self.filter.update(&c, dt_s),
            VelocitySource::JointVelocities => self.jacobian_velocity(q, qd)?,
        };
        let [al, ar] = stance.ankle_xy_m;

        // LQR about the rest point (CoM and ZMP coincide at rest).
        let rest = self.params.rest_offset_m;
        let [kc, kv] = self.gain();
        let p_lqr = [0, 1].map(|i| rest[i] - kc * (c[i] - rest[i]) - kv * v[i]);

        // Load split and the reachable set around the load-split point.
        let t = load_split(c, al, ar);
        let split = [0, 1].map(|i| t * al[i] + (1.0 - t) * ar[i]);
        let raw = [p_lqr[0] - split[0], p_lqr[1] - split[1]];
        let delta = [
            raw[0].clamp(self.reach[0], self.reach[1]),
            raw[1].clamp(self.reach[2], self.reach[3]),
        ];
        let saturated = delta != raw;
        let p_des = [split[0] + delta[0], split[1] + delta[1]];
        let loads = [t * self.weight_n, (1.0 - t) * self.weight_n];

        // Rest posture: upright pelvis at the rest CoM and nominal height over the measured soles,
        // feet along the pelvis heading (hip yaw 0).
        let rest_com = Vector3::new(rest[0], rest[1], self.com_height_m);
        let mut targets = [[0.0; 6]; 2];
        for leg in Leg::BOTH {
            let a = stance.ankle_xy_m[leg as usize];
            let sole = Vector3::new(a[0], a[1], 0.0) - rest_com;
            targets[leg as usize] = self
                .estimator
                .legs()
                .inverse(leg, &sole, 0.0)
                .map_err(|_| TickError::RestPostureUnreachable { leg })?;
        }

        // Estimated ZMP from the measured torques, in the support frame.
        let mut loaded = [0.0; 2];
        for leg in Leg::BOTH {
            let lj = &self.legs[leg as usize];
            let f = loaded_cop_offset(
                tau[lj.index[JointKind::AnklePitch as usize]],
                tau[lj.index[JointKind::AnkleRoll as usize]],
                q[lj.index[JointKind::AnkleRoll as usize]],
            );
            let w = rot_z(stance.foot_yaw_rad[leg as usize]) * Vector3::new(f[0], f[1], 0.0);
            loaded[0] += w.x;
            loaded[1] += w.y;
        }
        let zmp_est = [
            split[0] + loaded[0] / self.weight_n,
            split[1] + loaded[1] / self.weight_n,
        ];
        let polygon = self.support_polygon(&stance);
        let xi = [0, 1].map(|i| capture_point(c[i], v[i], self.omega_per_s));

        // Commands.
        for leg in Leg::BOTH {
            let lj = &self.legs[leg as usize];
            let target = &targets[leg as usize];
            // Δ is in the support frame; each foot's CoP relation holds in its own frame.
            let d =
                rot_z(-stance.foot_yaw_rad[leg as usize]) * Vector3::new(delta[0], delta[1], 0.0);
            let roll = q[lj.index[JointKind::AnkleRoll as usize]];
            let (tp, tr) = ankle_torques_for_cop([d.x, d.y], loads[leg as usize], roll);
            for kind in JointKind::CHAIN {
                let k = kind as usize;
                let i = lj.index[k];
                out[i] = match self.params.stance_gains.of(kind) {
                    Some(g) => JointCommand {
                        position_rad: if kind == JointKind::HipYaw {
                            0.0
                        } else {
                            target[k]
                        }
                        .clamp(lj.min_rad[k], lj.max_rad[k]),
                        velocity_rad_s: 0.0,
                        kp_nm_per_rad: g.kp_nm_per_rad,
                        kd_nm_s_per_rad: g.kd_nm_s_per_rad,
                        torque_ff_nm: 0.0,
                    },
                    None => {
                        let tau_ff = if kind == JointKind::AnklePitch {
                            tp
                        } else {
                            tr
                        };
                        let cap = lj.torque_limit_nm[k];
                        JointCommand {
                            position_rad: q[i].clamp(lj.min_rad[k], lj.max_rad[k]),
                            velocity_rad_s: 0.0,
                            kp_nm_per_rad: 0.0,
                            kd_nm_s_per_rad: 0.0,
                            torque_ff_nm: tau_ff.clamp(-cap, cap),
                        }
                    }
                };
            }
        }

        Ok(BalanceTelemetry {
            com_m: c,
            com_vel_m_s: v,
            com_height_m: stance.com_height_m,
            zmp_desired_m: p_des,
            zmp_estimated_m: zmp_est,
            capture_point_m: xi,
            zmp_margin_m: polygon.signed_distance(zmp_est),
            capture_point_margin_m: polygon.signed_distance(xi),
            load_left: t,
            cop_saturated: saturated,
        })
    }

    /// Support polygon of both soles in the support frame. allocates: no, blocks: no.
    fn support_polygon(&self, stance: &Stance) -> ConvexPolygon {
        let feet = Leg::BOTH.map(|leg| FootPlacement {
            ankle_xy_m: stance.ankle_xy_m[leg as usize],
            yaw_rad: stance.foot_yaw_rad[leg as usize],
            sole_bounds_m: self.sole_bounds[leg as usize],
        });
        // Two finite feet never exceed the capacity; the estimate is finite.
        ConvexPolygon::from_feet(&feet).unwrap_or(ConvexPolygon::EMPTY)
    }

    /// CoM velocity from the joint velocities: the directional derivative of the stance
    /// estimate along `qd`, by a central difference. allocates: no, blocks: no.
    fn jacobian_velocity(&mut self, q: &[f64], qd: &[f64]) -> Result<[f64; 2], TickError> {
        const H_S: f64 = 1e-4;
        let n = self.joint_count;
        let [plus, minus, _] = &mut self.scratch;
        for i in 0..n {
            plus[i] = q[i] + H_S * qd[i];
            minus[i] = q[i] - H_S * qd[i];
        }
        let a = self.estimator.estimate(&plus[..n])?.com_m;
        let b = self.estimator.estimate(&minus[..n])?.com_m;
        Ok([(a[0] - b[0]) / (2.0 * H_S), (a[1] - b[1]) / (2.0 * H_S)])
    }
}

#[cfg(test)]
mod tests;
