//! The whole plant for one robot: a point-mass body (the CoM, at the pelvis origin) with a yaw
//! inertia, carried by two massless legs whose joints are driven by simulated MIT-mode drivers.
//! [`BipedModel::step`] advances it in substeps of at most `max_substep_s`; each substep
//!
//! 1. applies the MIT law to every stance joint, whose angles come from flat-foot IK of the CoM
//!    relative to its foot in the pelvis frame (so stance encoders show where the CoM is and how
//!    the pelvis is turned relative to each foot),
//! 2. moves the CoM height towards what the stance legs' commanded joint positions hold it at
//!    (the longest stance leg carries the body; a critically damped second-order response of
//!    bandwidth `height_bandwidth_hz`), which sets the vertical acceleration `z̈`,
//! 3. splits the normal load `m(g + z̈)` between the feet in contact by what their knee torques
//!    carry (the rest by the CoM's projection on the ankle line), turns their ankle torques into
//!    per-foot CoPs in each foot's frame and a total CoP ([`crate::contact`]),
//! 4. integrates the horizontal motion exactly for that CoP and the external force with the
//!    variable-height pendulum's `ω² = (g + z̈)/z` of the substep ([`crate::lipm`]), and the
//!    pelvis yaw from the reaction of the stance hip-yaw torques, `I_z·ψ̈ = −Σ τ_hip_yaw`,
//! 5. integrates the swing-leg joints with the servo model ([`crate::servo`]),
//! 6. checks for a fall, updates stance joint angles, and lets feet lift off or land.
//!
//! A foot leaves contact when the FK of its commanded joint positions puts its sole more than
//! `lift_off_height_m` above where the other stance leg holds the body: a leg the controller
//! retracts stops pushing on the ground and its share of the load moves to the other leg. A foot
//! also leaves contact when the CoM moved beyond its leg's reach. A swing foot lands, flat and
//! turned as its hip-yaw joint turned it, where its sole comes back down to the ground after
//! having risen above it; a foot in contact neither slides nor turns. The robot has fallen when no foot is in contact, the
//! CoM is beyond the reach of every stance leg, or it leans more than `fall_lean_deg` from the
//! centre of its stance ankles; from then on the body and joints freeze while the drivers keep
//! answering.
//!
//! The commands the joints obey are set by the plant's emulated drivers
//! ([`keel_hal::driver`]), which also decide when a joint goes limp; the model only applies
//! them. Everything is allocated in [`BipedModel::new`]; stepping allocates nothing.

use crate::contact::{self, AnkleTorque, FootCop};
use crate::kinematics::{self, LegAngles};
use crate::lipm::{self, Lipm, LipmError, LipmState};
pub use crate::servo::JointCommandJs;
use crate::servo::{self, ServoParams, ServoState};
use keel_robot::check::Fields;
use keel_robot::{ConfigError, Geometry, JointKind, Leg, RobotConfig, parse_section};
use nalgebra::Vector3;
use serde::Deserialize;

/// A joint's mechanics as the plant's servo model sees them (a real robot has no such
/// setting: they are the plant's, so they live in `[plant]`).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct JointPhysics {
    /// Reflected rotor plus link inertia about the joint, kg·m² (default 0.05).
    pub rotor_inertia_kg_m2: f64,
    /// Viscous friction, N·m·s/rad (default 0.2).
    pub viscous_friction_nm_s: f64,
    /// Coulomb friction, N·m (default 0.1).
    pub coulomb_friction_nm: f64,
}

impl Default for JointPhysics {
    fn default() -> Self {
        Self {
            rotor_inertia_kg_m2: 0.05,
            viscous_friction_nm_s: 0.2,
            coulomb_friction_nm: 0.1,
        }
    }
}

/// One joint's departures from `[plant.joint_defaults]` (`[plant.joint.NAME]`).
#[derive(Debug, Clone, Copy, PartialEq, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointPhysicsOverride {
    /// See [`JointPhysics::rotor_inertia_kg_m2`].
    pub rotor_inertia_kg_m2: Option<f64>,
    /// See [`JointPhysics::viscous_friction_nm_s`].
    pub viscous_friction_nm_s: Option<f64>,
    /// See [`JointPhysics::coulomb_friction_nm`].
    pub coulomb_friction_nm: Option<f64>,
}

/// The `[plant]` section of the robot description.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlantParams {
    /// Longest integration substep, s (default 0.0005).
    pub max_substep_s: f64,
    /// A driver with no frame for this long goes limp, s (default 0.025, docs/mit-protocol.md).
    pub limp_timeout_s: f64,
    /// Lean from the stance centre beyond which the robot has fallen, degrees (default 30).
    pub fall_lean_deg: f64,
    /// Initial horizontal CoM offset from the midpoint of the ankles, world x, y, m (default 0).
    #[serde(deserialize_with = "keel_robot::exact_array")]
    pub initial_com_offset_m: [f64; 2],
    /// A foot lifts off once its commanded sole is higher than this above the ground while the
    /// other foot is in contact, m (default 0.01).
    pub lift_off_height_m: f64,
    /// Every joint's mechanics, unless `joint` says otherwise.
    pub joint_defaults: JointPhysics,
    /// Per joint (by name), departures from `joint_defaults`.
    pub joint: std::collections::BTreeMap<String, JointPhysicsOverride>,
    /// The body's moment of inertia about the vertical axis through the CoM, kg·m² (default
    /// 2.0, a 70 kg torso of about 0.35 × 0.25 m).
    pub body_yaw_inertia_kg_m2: f64,
    /// Bandwidth of the CoM height's response to the stance legs' commanded length, Hz
    /// (default 8: stiff position-controlled legs).
    pub height_bandwidth_hz: f64,
    /// The robot hangs in a harness, held still where it stands, until a driver takes the first
    /// command that is not damping (the controller's first balance command); then the harness
    /// lets go (default false). A real robot is started this way: it does not stand limp while
    /// its hal starts (seconds on an emulated CPU, where the free robot fell before the
    /// controller's first tick).
    pub harness: bool,
}

impl Default for PlantParams {
    fn default() -> Self {
        Self {
            max_substep_s: lipm::MAX_SUBSTEP_S,
            limp_timeout_s: keel_hal::driver::DEFAULT_TIMEOUT_S,
            fall_lean_deg: 30.0,
            initial_com_offset_m: [0.0, 0.0],
            lift_off_height_m: 0.01,
            joint_defaults: JointPhysics::default(),
            joint: std::collections::BTreeMap::new(),
            body_yaw_inertia_kg_m2: 2.0,
            height_bandwidth_hz: 8.0,
            harness: false,
        }
    }
}

impl PlantParams {
    /// Parses and validates the `[plant]` section of `robot`.
    pub fn from_robot(robot: &RobotConfig) -> Result<Self, ConfigError> {
        let p: Self = parse_section(&robot.plant, "plant", &robot.origin)?;
        p.validate(robot)?;
        Ok(p)
    }

    /// Checks every field's range; errors name `plant.<field>`.
    pub fn validate(&self, robot: &RobotConfig) -> Result<(), ConfigError> {
        let f = Fields::new(&robot.origin, "plant");
        f.within(
            "max_substep_s",
            self.max_substep_s,
            f64::MIN_POSITIVE,
            0.01,
            "s",
        )?;
        f.positive("limp_timeout_s", self.limp_timeout_s)?;
        f.between("fall_lean_deg", self.fall_lean_deg, 0.0, 90.0, "degrees")?;
        for v in self.initial_com_offset_m {
            f.finite("initial_com_offset_m", v)?;
        }
        f.non_negative("lift_off_height_m", self.lift_off_height_m)?;
        f.positive("body_yaw_inertia_kg_m2", self.body_yaw_inertia_kg_m2)?;
        f.within(
            "height_bandwidth_hz",
            self.height_bandwidth_hz,
            0.1,
            100.0,
            "Hz",
        )?;
        self.joint_defaults.validate(&f.sub("joint_defaults"))?;
        for name in self.joint.keys() {
            if !robot.joints.iter().any(|j| &j.name == name) {
                return Err(f.error(&format!("joint.{name}"), "no [[joint]] has this name"));
            }
            self.physics(name)
                .validate(&f.sub(&format!("joint.{name}")))?;
        }
        Ok(())
    }

    /// The mechanics of the joint named `name`.
    pub fn physics(&self, name: &str) -> JointPhysics {
        let d = self.joint_defaults;
        match self.joint.get(name) {
            None => d,
            Some(o) => JointPhysics {
                rotor_inertia_kg_m2: o.rotor_inertia_kg_m2.unwrap_or(d.rotor_inertia_kg_m2),
                viscous_friction_nm_s: o.viscous_friction_nm_s.unwrap_or(d.viscous_friction_nm_s),
                coulomb_friction_nm: o.coulomb_friction_nm.unwrap_or(d.coulomb_friction_nm),
            },
        }
    }
}

impl JointPhysics {
    fn validate(&self, f: &Fields) -> Result<(), ConfigError> {
        f.positive("rotor_inertia_kg_m2", self.rotor_inertia_kg_m2)?;
        f.non_negative("viscous_friction_nm_s", self.viscous_friction_nm_s)?;
        f.non_negative("coulomb_friction_nm", self.coulomb_friction_nm)?;
        Ok(())
    }
}

/// Ground truth of one foot.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct FootTruth {
    /// Ankle joint, world, m (z = ankle height while in contact).
    pub ankle_m: [f64; 3],
    /// The foot's heading (yaw of its x axis), world, rad.
    pub yaw_rad: f64,
    /// The foot's CoP, world x, y, m (the ankle projection when unloaded).
    pub cop_m: [f64; 2],
    /// True when the ankle torque asked for a CoP beyond the sole (the foot would tip).
    pub cop_clamped: bool,
    /// Normal force, N.
    pub normal_force_n: f64,
    /// In contact with the ground.
    pub in_contact: bool,
}

/// Ground truth of the whole plant, for reporters and tests.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Truth {
    /// Sim time, s.
    pub time_s: f64,
    /// CoM position, world, m (z: height above the ground).
    pub com_m: [f64; 3],
    /// CoM velocity, world, m/s.
    pub com_vel_m_s: [f64; 3],
    /// Vertical CoM acceleration, m/s².
    pub com_acc_z_m_s2: f64,
    /// Pelvis heading (yaw), world, rad (not wrapped: it counts whole turns).
    pub yaw_rad: f64,
    /// Pelvis yaw rate, rad/s.
    pub yaw_rate_rad_s: f64,
    /// Total CoP (ZMP) of the last substep, world x, y, m.
    pub cop_m: [f64; 2],
    /// Feet, indexed by `Leg as usize`.
    pub feet: [FootTruth; 2],
    /// The robot has fallen.
    pub fell: bool,
    /// When it fell, s.
    pub fell_at_s: Option<f64>,
}

#[derive(Debug, Clone, Copy)]
struct Foot {
    in_contact: bool,
    /// Ankle, world, m: fixed while in contact, from FK while swinging.
    ankle_m: Vector3<f64>,
    /// Heading of the foot, world, rad: fixed while in contact, from FK while swinging.
    yaw_rad: f64,
    cop: FootCop,
    normal_n: f64,
    /// The swing sole has been above the ground since lift-off (it may land again).
    airborne: bool,
}

#[derive(Debug, Clone, Copy)]
struct JointSim {
    leg: Leg,
    servo: ServoParams,
    state: ServoState,
    tau_nm: f64,
    /// The command in force (all zero: limp).
    command: JointCommandJs,
}

/// The CoM height and its rates.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Height {
    z_m: f64,
    zd_m_s: f64,
    zdd_m_s2: f64,
}

/// The pelvis heading and its rate.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct Yaw {
    rad: f64,
    rate_rad_s: f64,
}

/// The plant state of one robot. See the module documentation for what a step does.
#[derive(Debug, Clone)]
pub struct BipedModel {
    geometry: Geometry,
    params: PlantParams,
    lipm: Lipm,
    /// `|c − stance centre|` beyond which the robot has fallen, m.
    fall_offset_m: f64,
    time_s: f64,
    /// Horizontal CoM state, world.
    com: LipmState,
    height: Height,
    yaw: Yaw,
    cop_m: [f64; 2],
    feet: [Foot; 2],
    joints: Vec<JointSim>,
    leg_joints: [[usize; 6]; 2],
    fell_at_s: Option<f64>,
}

/// Sole heights below this count as on the ground (rounding of FK), m.
const GROUND_EPS_M: f64 = 1e-9;

/// Time offset of the central difference that turns stance IK into joint velocities, s.
const VELOCITY_PROBE_S: f64 = 1e-5;

impl BipedModel {
    /// Builds the plant standing on both feet: ankles at `(0, ±hip_width/2)` pointing along x,
    /// the CoM at `initial_com_offset_m` from their midpoint at the nominal height, at rest and
    /// facing x; every joint limp until its first command.
    pub fn new(robot: &RobotConfig, params: &PlantParams) -> Result<Self, ConfigError> {
        params.validate(robot)?;
        let g = robot.geometry.clone();
        let lipm = Lipm::from_geometry(&g).map_err(|e| ConfigError {
            origin: robot.origin.clone(),
            field: "robot".to_string(),
            message: e.to_string(),
        })?;
        let foot = |leg: Leg| Foot {
            in_contact: true,
            ankle_m: Vector3::new(0.0, leg.side() * g.hip_width_m / 2.0, g.ankle_height_m),
            yaw_rad: 0.0,
            cop: FootCop::default(),
            normal_n: 0.0,
            airborne: false,
        };
        let feet = [foot(Leg::Left), foot(Leg::Right)];
        let joints = robot
            .joints
            .iter()
            .map(|j| JointSim {
                leg: j.leg,
                servo: ServoParams::from_joint(j, &params.physics(&j.name)),
                state: ServoState::default(),
                tau_nm: 0.0,
                command: JointCommandJs::default(),
            })
            .collect();
        let mut m = Self {
            fall_offset_m: g.com_height_m * params.fall_lean_deg.to_radians().tan(),
            height: Height {
                z_m: g.com_height_m,
                zd_m_s: 0.0,
                zdd_m_s2: 0.0,
            },
            geometry: g,
            params: params.clone(),
            lipm,
            time_s: 0.0,
            com: LipmState {
                pos_m: params.initial_com_offset_m,
                vel_m_s: [0.0; 2],
            },
            yaw: Yaw::default(),
            cop_m: [0.0; 2],
            feet,
            joints,
            leg_joints: robot.leg_joints,
            fell_at_s: None,
        };
        for leg in Leg::BOTH {
            m.update_stance_leg(leg).map_err(|e| ConfigError {
                origin: robot.origin.clone(),
                field: "plant.initial_com_offset_m".to_string(),
                message: format!("the {leg:?} leg cannot stand with the CoM there: {e}"),
            })?;
        }
        m.update_contact_forces();
        Ok(m)
    }

    /// The plant parameters in use.
    pub fn params(&self) -> &PlantParams {
        &self.params
    }

    /// The robot geometry.
    pub fn geometry(&self) -> &Geometry {
        &self.geometry
    }

    /// Number of joints (wire order of the robot description).
    pub fn joint_count(&self) -> usize {
        self.joints.len()
    }

    /// Sim time, s.
    pub fn time_s(&self) -> f64 {
        self.time_s
    }

    /// The command `joint`'s driver applies from now on, in joint space (all zero: limp).
    /// Panics when `joint ≥ joint_count()`. allocates: no, blocks: no.
    pub fn set_command(&mut self, joint: usize, cmd: JointCommandJs) {
        self.joints[joint].command = cmd;
    }

    /// What `joint`'s encoder and driver report: position (rad), velocity (rad/s) and the torque
    /// applied over the last substep (N·m). Panics when `joint ≥ joint_count()`.
    /// allocates: no, blocks: no.
    pub fn joint_reading(&self, joint: usize) -> (f64, f64, f64) {
        let j = &self.joints[joint];
        (j.state.q_rad, j.state.qd_rad_s, j.tau_nm)
    }

    /// Ground truth now. allocates: no, blocks: no.
    pub fn truth(&self) -> Truth {
        let foot = |f: &Foot| FootTruth {
            ankle_m: [f.ankle_m.x, f.ankle_m.y, f.ankle_m.z],
            yaw_rad: f.yaw_rad,
            cop_m: f.cop.cop_m,
            cop_clamped: f.cop.clamped,
            normal_force_n: f.normal_n,
            in_contact: f.in_contact,
        };
        let [vx, vy] = self.com.vel_m_s;
        Truth {
            time_s: self.time_s,
            com_m: [self.com.pos_m[0], self.com.pos_m[1], self.height.z_m],
            com_vel_m_s: [vx, vy, self.height.zd_m_s],
            com_acc_z_m_s2: self.height.zdd_m_s2,
            yaw_rad: self.yaw.rad,
            yaw_rate_rad_s: self.yaw.rate_rad_s,
            cop_m: self.cop_m,
            feet: [foot(&self.feet[0]), foot(&self.feet[1])],
            fell: self.fell_at_s.is_some(),
            fell_at_s: self.fell_at_s,
        }
    }

    /// Advances the plant by `dt_s` (s) under the external force `f_ext_n` (world x, y, N, held
    /// over the interval), in substeps of at most `max_substep_s`. allocates: no, blocks: no.
    pub fn step(&mut self, dt_s: f64, f_ext_n: [f64; 2]) -> Result<(), LipmError> {
        let n = lipm::substeps(dt_s, self.params.max_substep_s)?;
        let h = dt_s / n as f64;
        for _ in 0..n {
            self.substep(h, f_ext_n);
        }
        Ok(())
    }

    fn substep(&mut self, h: f64, f_ext_n: [f64; 2]) {
        if self.fell_at_s.is_some() {
            for j in &mut self.joints {
                j.state.qd_rad_s = 0.0;
                j.tau_nm = servo::mit_torque(&j.command, j.state.q_rad, 0.0, j.servo.torque_max_nm);
            }
            self.time_s += h;
            return;
        }

        let in_contact = self.feet.map(|f| f.in_contact);
        for j in self
            .joints
            .iter_mut()
            .filter(|j| in_contact[j.leg as usize])
        {
            j.tau_nm = servo::mit_torque(
                &j.command,
                j.state.q_rad,
                j.state.qd_rad_s,
                j.servo.torque_max_nm,
            );
        }
        // The longest stance leg carries the body; a stance leg that holds no position is a
        // strut at its present length (the plant does not model a collapsing leg).
        let held = Leg::BOTH.map(|leg| self.held_height_m(leg));
        let target = Leg::BOTH
            .iter()
            .filter(|&&leg| in_contact[leg as usize])
            .map(|&leg| held[leg as usize].unwrap_or(self.height.z_m))
            .fold(f64::NEG_INFINITY, f64::max);
        let target = if target.is_finite() {
            target
        } else {
            self.height.z_m
        };
        let wn = 2.0 * std::f64::consts::PI * self.params.height_bandwidth_hz;
        // Feet cannot pull on the ground (z̈ ≥ −g), and legs push with at most twice the weight.
        let g = self.geometry.gravity_m_s2;
        self.height.zdd_m_s2 =
            (wn * wn * (target - self.height.z_m) - 2.0 * wn * self.height.zd_m_s).clamp(-g, g);
        self.update_contact_forces();

        // The variable-height pendulum over this substep: ω² = (g + z̈)/z (a body in free fall
        // has no pendulum term left; the floor keeps ω positive).
        let w2 = ((g + self.height.zdd_m_s2) / self.height.z_m).max(1e-6 * g / self.height.z_m);
        if let Ok(pendulum) = Lipm::new(w2.sqrt(), self.lipm.mass_kg()) {
            self.com = pendulum.advance_exact(&self.com, self.cop_m, f_ext_n, h);
        }
        let yaw_torque: f64 = Leg::BOTH
            .iter()
            .filter(|&&leg| in_contact[leg as usize])
            .map(|&leg| self.joints[self.joint(leg, JointKind::HipYaw)].tau_nm)
            .sum();
        self.yaw.rate_rad_s -= yaw_torque / self.params.body_yaw_inertia_kg_m2 * h;
        self.yaw.rad += self.yaw.rate_rad_s * h;
        self.height.zd_m_s += self.height.zdd_m_s2 * h;
        self.height.z_m += self.height.zd_m_s * h;
        for j in self
            .joints
            .iter_mut()
            .filter(|j| !in_contact[j.leg as usize])
        {
            j.tau_nm = servo::step(&j.servo, &mut j.state, &j.command, h);
        }
        self.time_s += h;

        if self.has_fallen() {
            self.fell_at_s = Some(self.time_s);
            self.com.vel_m_s = [0.0; 2];
            self.height.zd_m_s = 0.0;
            self.height.zdd_m_s2 = 0.0;
            self.yaw.rate_rad_s = 0.0;
            for j in &mut self.joints {
                j.state.qd_rad_s = 0.0;
            }
            return;
        }

        for leg in Leg::BOTH {
            let i = leg as usize;
            if self.feet[i].in_contact {
                if self.update_stance_leg(leg).is_err() {
                    // Beyond this leg's reach (but not every leg's): the leg drags its foot up.
                    self.lift_off(leg);
                } else if let (true, true, Some(z)) =
                    (in_contact[1 - i], self.feet[1 - i].in_contact, held[i])
                {
                    // A leg held shorter than the other by more than the threshold leaves the
                    // ground: the other leg carries the body.
                    let body = held[1 - i].unwrap_or(self.height.z_m);
                    if body - z > self.params.lift_off_height_m {
                        self.lift_off(leg);
                    }
                }
            } else {
                self.update_swing_foot(leg);
            }
        }
    }

    /// The CoM height a stance leg's commanded joint positions hold the body at (its commanded
    /// sole on the ground), m; `None` for a leg in the air or one that holds no position.
    fn held_height_m(&self, leg: Leg) -> Option<f64> {
        (self.feet[leg as usize].in_contact && self.position_controlled(leg)).then(|| {
            -kinematics::forward(&self.geometry, leg, &self.commanded_angles(leg))
                .sole_m
                .z
        })
    }

    /// Loads, per-foot CoPs and the total CoP from the stance joints' torques.
    fn update_contact_forces(&mut self) {
        let ankles = self.feet.map(|f| [f.ankle_m.x, f.ankle_m.y]);
        let in_contact = self.feet.map(|f| f.in_contact);
        let c = self.com_world();
        let torques = Leg::BOTH.map(|leg| AnkleTorque {
            pitch_nm: self.joints[self.joint(leg, JointKind::AnklePitch)].tau_nm,
            roll_nm: self.joints[self.joint(leg, JointKind::AnkleRoll)].tau_nm,
        });
        let rolls = Leg::BOTH.map(|leg| {
            self.joints[self.joint(leg, JointKind::AnkleRoll)]
                .state
                .q_rad
        });
        let to_pelvis = kinematics::rot_z(-self.yaw.rad);
        // What each stance knee carries (only double support needs it), in the pelvis frame.
        let knee_loads = Leg::BOTH.map(|leg| {
            let i = leg as usize;
            if in_contact != [true, true] {
                return None;
            }
            let q = self.leg_angles(leg);
            let pose = kinematics::forward(&self.geometry, leg, &q);
            let axis = kinematics::rot_z(q.get(JointKind::HipYaw))
                * kinematics::rot_x(q.get(JointKind::HipRoll))
                * Vector3::y();
            let a = to_pelvis * (self.feet[i].ankle_m - c);
            let ground = Vector3::new(a.x, a.y, -self.height.z_m);
            let t = torques[i];
            // The ankle torques' load-weighted CoP offset, foot frame → pelvis frame.
            let (s, co) = (self.feet[i].yaw_rad - self.yaw.rad).sin_cos();
            let (dx, dy) = (t.pitch_nm * rolls[i].cos(), -t.roll_nm);
            contact::knee_supported_load(
                self.joints[self.joint(leg, JointKind::Knee)].tau_nm,
                &pose.knee_m,
                &axis,
                &ground,
                [co * dx - s * dy, s * dx + co * dy],
            )
        });
        let normal_n =
            (self.lipm.mass_kg() * (self.geometry.gravity_m_s2 + self.height.zdd_m_s2)).max(0.0);
        let loads = contact::normal_loads(normal_n, self.com.pos_m, ankles, in_contact, knee_loads);
        for leg in Leg::BOTH {
            let i = leg as usize;
            self.feet[i].normal_n = loads[i];
            self.feet[i].cop = contact::foot_cop(
                &self.geometry.sole,
                leg,
                ankles[i],
                self.feet[i].yaw_rad,
                torques[i],
                rolls[i],
                loads[i],
            );
        }
        if let Some(p) = contact::total_cop(self.feet.map(|f| f.cop.cop_m), loads) {
            self.cop_m = p;
        }
    }

    fn joint(&self, leg: Leg, kind: JointKind) -> usize {
        self.leg_joints[leg as usize][kind as usize]
    }

    fn com_world(&self) -> Vector3<f64> {
        Vector3::new(self.com.pos_m[0], self.com.pos_m[1], self.height.z_m)
    }

    fn leg_angles(&self, leg: Leg) -> LegAngles {
        LegAngles(self.leg_joints[leg as usize].map(|j| self.joints[j].state.q_rad))
    }

    /// Whether the leg's hip and knee drivers hold positions (kp > 0): only such a leg can be
    /// commanded up. A damped or limp leg (kp = 0) goes nowhere its stale targets say.
    fn position_controlled(&self, leg: Leg) -> bool {
        [JointKind::HipRoll, JointKind::HipPitch, JointKind::Knee]
            .iter()
            .all(|&k| self.joints[self.joint(leg, k)].command.kp_nm_per_rad > 0.0)
    }

    fn commanded_angles(&self, leg: Leg) -> LegAngles {
        LegAngles(self.leg_joints[leg as usize].map(|j| self.joints[j].command.position_rad))
    }

    /// Flat-foot IK of a stance leg for the CoM at `com` (world, m) and the pelvis at heading
    /// `yaw_rad`: the ankle relative to the CoM in the pelvis frame, the foot turned by its
    /// heading less the pelvis's.
    fn stance_ik(
        &self,
        leg: Leg,
        com: &Vector3<f64>,
        yaw_rad: f64,
    ) -> Result<LegAngles, kinematics::IkError> {
        let f = &self.feet[leg as usize];
        let rel = kinematics::rot_z(-yaw_rad) * (f.ankle_m - com);
        kinematics::flat_foot_ik_yawed(&self.geometry, leg, &rel, f.yaw_rad - yaw_rad)
    }

    /// Sets a stance leg's joint angles and velocities from flat-foot IK of the CoM.
    fn update_stance_leg(&mut self, leg: Leg) -> Result<(), kinematics::IkError> {
        let c = self.com_world();
        let q = self.stance_ik(leg, &c, self.yaw.rad)?;
        // The foot stays put; the body moves by its velocity and turns at its yaw rate.
        let dc = Vector3::new(self.com.vel_m_s[0], self.com.vel_m_s[1], self.height.zd_m_s)
            * VELOCITY_PROBE_S;
        let dyaw = self.yaw.rate_rad_s * VELOCITY_PROBE_S;
        let ahead = self.stance_ik(leg, &(c + dc), self.yaw.rad + dyaw);
        let behind = self.stance_ik(leg, &(c - dc), self.yaw.rad - dyaw);
        let qd = match (ahead, behind) {
            (Ok(a), Ok(b)) => {
                [0, 1, 2, 3, 4, 5].map(|k| (a.0[k] - b.0[k]) / (2.0 * VELOCITY_PROBE_S))
            }
            (Ok(a), Err(_)) => [0, 1, 2, 3, 4, 5].map(|k| (a.0[k] - q.0[k]) / VELOCITY_PROBE_S),
            (Err(_), Ok(b)) => [0, 1, 2, 3, 4, 5].map(|k| (q.0[k] - b.0[k]) / VELOCITY_PROBE_S),
            (Err(_), Err(_)) => [0.0; 6],
        };
        for (k, &j) in self.leg_joints[leg as usize].iter().enumerate() {
            self.joints[j].state = ServoState {
                q_rad: q.0[k],
                qd_rad_s: qd[k],
            };
        }
        Ok(())
    }

    fn lift_off(&mut self, leg: Leg) {
        let f = &mut self.feet[leg as usize];
        f.in_contact = false;
        f.airborne = false;
        f.normal_n = 0.0;
    }

    /// Moves a swing foot with its joints and lands it when its sole comes down to the ground.
    fn update_swing_foot(&mut self, leg: Leg) {
        let pose = kinematics::forward(&self.geometry, leg, &self.leg_angles(leg));
        let c = self.com_world();
        let to_world = kinematics::rot_z(self.yaw.rad);
        let i = leg as usize;
        self.feet[i].ankle_m = c + to_world * pose.ankle_m;
        self.feet[i].yaw_rad = self.yaw.rad + kinematics::yaw_of(&pose.foot_rotation);
        let sole = c + to_world * pose.sole_m;
        if sole.z > GROUND_EPS_M {
            self.feet[i].airborne = true;
        } else if self.feet[i].airborne {
            let swing_ankle = self.feet[i].ankle_m;
            self.feet[i].ankle_m = Vector3::new(sole.x, sole.y, self.geometry.ankle_height_m);
            self.feet[i].in_contact = true;
            if self.update_stance_leg(leg).is_err() {
                self.feet[i].ankle_m = swing_ankle;
                self.feet[i].in_contact = false;
            }
        }
    }

    fn has_fallen(&self) -> bool {
        let c = self.com_world();
        let reach = self.geometry.thigh_length_m + self.geometry.shank_length_m;
        let to_world = kinematics::rot_z(self.yaw.rad);
        let (mut stance, mut in_reach) = (0usize, false);
        let mut centre = [0.0; 2];
        for leg in Leg::BOTH {
            let f = &self.feet[leg as usize];
            if f.in_contact {
                stance += 1;
                centre[0] += f.ankle_m.x;
                centre[1] += f.ankle_m.y;
                let hip = c + to_world * kinematics::hip_position(&self.geometry, leg);
                in_reach |= (f.ankle_m - hip).norm() <= reach;
            }
        }
        if stance == 0 || !in_reach {
            return true;
        }
        let dx = self.com.pos_m[0] - centre[0] / stance as f64;
        let dy = self.com.pos_m[1] - centre[1] / stance as f64;
        dx.hypot(dy) > self.fall_offset_m
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::{flat_foot_ik, forward, hip_position};
    use nalgebra::Matrix3;
    #[global_allocator]
    static ALLOCATOR: keel_alloc_counter::Counting = keel_alloc_counter::Counting;

    const DT: f64 = 1e-3;

    fn robot() -> RobotConfig {
        RobotConfig::reference()
    }

    fn model(offset: [f64; 2]) -> BipedModel {
        let params = PlantParams {
            initial_com_offset_m: offset,
            ..PlantParams::default()
        };
        BipedModel::new(&robot(), &params).unwrap()
    }

    fn torque(tau: f64) -> JointCommandJs {
        JointCommandJs {
            torque_ff_nm: tau,
            ..JointCommandJs::default()
        }
    }

    fn hold(q: f64, kp: f64, kd: f64) -> JointCommandJs {
        JointCommandJs {
            position_rad: q,
            kp_nm_per_rad: kp,
            kd_nm_s_per_rad: kd,
            ..JointCommandJs::default()
        }
    }

    /// Flat-foot angles that put `leg`'s ankle `lift_m` above the ground at `x_m`, on its nominal
    /// line `y = ±hip_width/2`, with the CoM at `com_xy_m`.
    fn leg_target(g: &Geometry, leg: Leg, com_xy_m: [f64; 2], x_m: f64, lift_m: f64) -> LegAngles {
        let ankle = Vector3::new(
            x_m,
            leg.side() * g.hip_width_m / 2.0,
            g.ankle_height_m + lift_m,
        );
        let com = Vector3::new(com_xy_m[0], com_xy_m[1], g.com_height_m);
        flat_foot_ik(g, leg, &(ankle - com)).unwrap()
    }

    fn command_leg(m: &mut BipedModel, r: &RobotConfig, leg: Leg, q: &LegAngles) {
        for (k, &j) in r.leg_joints[leg as usize].iter().enumerate() {
            m.set_command(j, hold(q.0[k], 200.0, 4.0));
        }
    }

    fn ankle_joint(r: &RobotConfig, leg: Leg, kind: JointKind) -> usize {
        r.joint_index(leg, kind)
    }

    #[test]
    fn with_the_com_over_the_cop_and_zero_ankle_torque_the_robot_stays_put() {
        for offset in [[0.0, 0.0], [0.0, 0.05], [0.0, -0.08]] {
            let mut m = model(offset);
            for _ in 0..2000 {
                m.step(DT, [0.0; 2]).unwrap();
            }
            let t = m.truth();
            assert!(!t.fell, "{offset:?}");
            assert!(
                (t.com_m[0] - offset[0]).abs() < 1e-12 && (t.com_m[1] - offset[1]).abs() < 1e-12,
                "{offset:?}: {t:?}"
            );
            assert!(
                t.com_vel_m_s[0].abs() < 1e-12 && t.com_vel_m_s[1].abs() < 1e-12,
                "{t:?}"
            );
            assert!(
                (t.cop_m[0] - offset[0]).abs() < 1e-12 && (t.cop_m[1] - offset[1]).abs() < 1e-12,
                "{t:?}"
            );
            let w = 70.0 * 9.81;
            let left = (offset[1] + 0.1) / 0.2;
            assert!((t.feet[0].normal_force_n - left * w).abs() < 1e-9, "{t:?}");
            assert!(
                (t.feet[1].normal_force_n - (1.0 - left) * w).abs() < 1e-9,
                "{t:?}"
            );
            assert!((t.time_s - 2.0).abs() < 1e-9);
        }
    }

    /// First time `0.01·cosh(ωt)` exceeds `limit`.
    fn analytic_crossing(x0: f64, omega: f64, limit: f64) -> f64 {
        (limit / x0).acosh() / omega
    }

    #[test]
    fn com_offset_with_zero_torque_falls_when_the_analytic_lipm_solution_says() {
        let r = robot();
        let g = &r.geometry;
        let w = g.omega();
        let x0 = 0.01;
        // Default lean limit: the legs run out of reach first, at |d| = thigh + shank.
        let reach = g.thigh_length_m + g.shank_length_m;
        let drop = g.com_height_m - g.com_above_hip_m - g.ankle_height_m;
        let reach_x = (reach * reach - drop * drop).sqrt();
        let lean_x = g.com_height_m * 30f64.to_radians().tan();
        assert!(reach_x < lean_x);
        // A tighter lean limit: the lean decides.
        let lean10_x = g.com_height_m * 10f64.to_radians().tan();
        for (lean_deg, limit_x) in [(30.0, reach_x), (10.0, lean10_x)] {
            let params = PlantParams {
                initial_com_offset_m: [x0, 0.0],
                fall_lean_deg: lean_deg,
                ..PlantParams::default()
            };
            let mut m = BipedModel::new(&r, &params).unwrap();
            let expected = analytic_crossing(x0, w, limit_x);
            while !m.truth().fell && m.time_s() < 3.0 {
                m.step(DT, [0.0; 2]).unwrap();
                let t = m.truth();
                if !t.fell {
                    let c = x0 * (w * t.time_s).cosh();
                    assert!(
                        (t.com_m[0] - c).abs() < 1e-11 * c.max(1.0),
                        "t={}: {} vs {c}",
                        t.time_s,
                        t.com_m[0]
                    );
                }
            }
            let at = m.truth().fell_at_s.expect("it falls");
            assert!(
                at >= expected && at <= expected + params.max_substep_s + 1e-12,
                "lean {lean_deg}: fell at {at}, analytic {expected}"
            );
        }
    }

    #[test]
    fn fallen_robot_freezes_and_keeps_answering() {
        let mut m = model([0.05, 0.0]);
        while !m.truth().fell {
            m.step(DT, [0.0; 2]).unwrap();
        }
        let at = m.truth();
        let knee = robot().joint_index(Leg::Left, JointKind::Knee);
        m.set_command(knee, torque(5.0));
        for _ in 0..100 {
            m.step(DT, [100.0, 0.0]).unwrap();
        }
        let t = m.truth();
        assert_eq!(t.fell_at_s, at.fell_at_s);
        assert_eq!(t.com_m, at.com_m);
        assert_eq!(t.com_vel_m_s, [0.0; 3]);
        assert!((t.time_s - at.time_s - 0.1).abs() < 1e-9);
        m.set_command(knee, torque(7.0));
        m.step(DT, [0.0; 2]).unwrap();
        assert_eq!(m.joint_reading(knee).2, 7.0, "drivers still apply commands");
    }

    /// Knee torque that makes a stance leg carry `n` (N) with its CoP at `p` (world, m), by
    /// virtual work on the forward kinematics (independent of [`contact::knee_supported_load`]):
    /// turning the knee by δ moves the foot's CoP point by δp, and `τ_k·δ + F·δp = 0` for the
    /// ground force `F = N·(c − p)/h`.
    fn knee_torque_by_virtual_work(
        g: &Geometry,
        leg: Leg,
        q: &LegAngles,
        com: Vector3<f64>,
        p: [f64; 2],
        n: f64,
    ) -> f64 {
        let pose = forward(g, leg, q);
        let p_rel = Vector3::new(p[0], p[1], 0.0) - com;
        let force = -p_rel * (n / g.com_height_m);
        let eps = 1e-6;
        let mut q2 = *q;
        q2.set(JointKind::Knee, q.get(JointKind::Knee) + eps);
        let pose2 = forward(g, leg, &q2);
        let p_body = pose.foot_rotation.transpose() * (p_rel - pose.ankle_m);
        let moved = pose2.ankle_m + pose2.foot_rotation * p_body;
        -force.dot(&((moved - p_rel) / eps))
    }

    #[test]
    fn knee_and_ankle_torques_give_the_predicted_loads_cops_and_acceleration() {
        let r = robot();
        let g = &r.geometry;
        let (m_kg, grav, w) = (g.mass_kg, g.gravity_m_s2, g.omega());
        let weight = m_kg * grav;
        let c0 = [0.01, 0.03];
        let com = Vector3::new(c0[0], c0[1], g.com_height_m);
        let mut m = model(c0);
        // Chosen independently of the CoM's position: 35 % left, and CoPs off each ankle.
        let n = [0.35 * weight, 0.65 * weight];
        let d = [[0.06, -0.02], [0.03, 0.03]];
        let mut p = [0.0; 2];
        for leg in Leg::BOTH {
            let i = leg as usize;
            let ankle = Vector3::new(0.0, leg.side() * g.hip_width_m / 2.0, g.ankle_height_m);
            let q = flat_foot_ik(g, leg, &(ankle - com)).unwrap();
            let q_roll = q.get(JointKind::AnkleRoll);
            let foot = [ankle.x + d[i][0], ankle.y + d[i][1]];
            m.set_command(
                ankle_joint(&r, leg, JointKind::AnklePitch),
                torque(n[i] * d[i][0] / q_roll.cos()),
            );
            m.set_command(
                ankle_joint(&r, leg, JointKind::AnkleRoll),
                torque(-n[i] * d[i][1]),
            );
            m.set_command(
                ankle_joint(&r, leg, JointKind::Knee),
                torque(knee_torque_by_virtual_work(g, leg, &q, com, foot, n[i])),
            );
            for k in 0..2 {
                p[k] += n[i] * foot[k] / weight;
            }
        }
        let h = 0.5e-3;
        m.step(h, [0.0; 2]).unwrap();
        let t = m.truth();
        for leg in Leg::BOTH {
            let i = leg as usize;
            assert!(
                (t.feet[i].normal_force_n - n[i]).abs() < 1e-3,
                "{leg:?}: {} N for {} N",
                t.feet[i].normal_force_n,
                n[i]
            );
        }
        assert!(
            (t.cop_m[0] - p[0]).abs() < 1e-6 && (t.cop_m[1] - p[1]).abs() < 1e-6,
            "{:?} vs {p:?}",
            t.cop_m
        );
        // Far from where a split by the CoM's projection (65 % left here) would have put it.
        let share = (c0[1] + g.hip_width_m / 2.0) / g.hip_width_m;
        let projected = share * (g.hip_width_m / 2.0 + d[0][1])
            + (1.0 - share) * (-g.hip_width_m / 2.0 + d[1][1]);
        assert!((p[1] - projected).abs() > 0.04, "{p:?} vs {projected}");
        for k in 0..2 {
            let a = w * w * (c0[k] - p[k]);
            let measured = t.com_vel_m_s[k] / h;
            assert!(
                (measured - a).abs() < 1e-4 * a.abs(),
                "axis {k}: {measured} vs {a}"
            );
        }
    }

    #[test]
    fn stance_encoders_show_the_ik_of_the_truth_com() {
        let r = robot();
        let g = &r.geometry;
        let mut m = model([0.02, 0.04]);
        let mut prev: Option<Vec<(f64, f64, f64)>> = None;
        for _ in 0..300 {
            for leg in Leg::BOTH {
                m.set_command(ankle_joint(&r, leg, JointKind::AnklePitch), torque(-15.0));
            }
            m.step(DT, [10.0, -5.0]).unwrap();
            let t = m.truth();
            let readings: Vec<_> = (0..m.joint_count()).map(|j| m.joint_reading(j)).collect();
            let c = Vector3::from(t.com_m);
            for leg in Leg::BOTH {
                let foot = t.feet[leg as usize];
                assert!(foot.in_contact);
                let rel = Vector3::from(foot.ankle_m) - c;
                let q = LegAngles(r.leg_joints[leg as usize].map(|j| readings[j].0));
                let ik = flat_foot_ik(g, leg, &rel).unwrap();
                for k in 0..6 {
                    assert!((q.0[k] - ik.0[k]).abs() < 1e-12, "{leg:?} joint {k}");
                }
                let pose = forward(g, leg, &q);
                assert!(
                    (pose.ankle_m - rel).norm() < 1e-12,
                    "FK of the encoders reaches the foot"
                );
                assert!(
                    (pose.foot_rotation - Matrix3::identity()).norm() < 1e-12,
                    "foot flat"
                );
            }
            if let Some(before) = &prev {
                // Velocities agree with the change of position (trapezoid over one step).
                for j in 0..m.joint_count() {
                    let dq = readings[j].0 - before[j].0;
                    let mean_v = 0.5 * (readings[j].1 + before[j].1) * DT;
                    assert!(
                        (dq - mean_v).abs() < 1e-8 * (1.0 + dq.abs()),
                        "joint {j}: {dq} vs {mean_v}"
                    );
                }
            }
            prev = Some(readings);
        }
        assert!(m.truth().com_vel_m_s[0].abs() > 0.05, "the CoM did move");
    }

    #[test]
    fn momentum_change_equals_the_integrated_lipm_force() {
        let r = robot();
        let g = &r.geometry;
        let (mass, w) = (g.mass_kg, g.omega());
        let mut m = model([0.005, 0.02]);
        let f = [30.0, -15.0];
        let h = 0.5e-3;
        let v0 = m.truth().com_vel_m_s;
        let mut impulse = [0.0; 2];
        for _ in 0..400 {
            for leg in Leg::BOTH {
                m.set_command(ankle_joint(&r, leg, JointKind::AnklePitch), torque(10.0));
            }
            let before = m.truth();
            m.step(h, f).unwrap();
            let after = m.truth();
            // The CoP reported after a one-substep step is the one that acted during it.
            for k in 0..2 {
                let fa = mass * w * w * (before.com_m[k] - after.cop_m[k]) + f[k];
                let fb = mass * w * w * (after.com_m[k] - after.cop_m[k]) + f[k];
                impulse[k] += 0.5 * (fa + fb) * h;
            }
        }
        let t = m.truth();
        assert!(!t.fell && t.feet.iter().all(|f| f.in_contact));
        for k in 0..2 {
            let dp = mass * (t.com_vel_m_s[k] - v0[k]);
            assert!(
                (dp - impulse[k]).abs() < 1e-6 * impulse[k].abs().max(1.0),
                "axis {k}: m·Δv {dp} vs ∫F dt {}",
                impulse[k]
            );
            assert!(dp.abs() > 1.0, "axis {k}: the test exercised the dynamics");
        }
    }

    #[test]
    fn limp_ankles_put_each_foot_cop_back_under_its_ankle() {
        let r = robot();
        let mut m = model([0.0, 0.0]);
        let pitch = [Leg::Left, Leg::Right].map(|l| ankle_joint(&r, l, JointKind::AnklePitch));
        for &j in &pitch {
            m.set_command(j, torque(20.0));
        }
        m.step(DT, [0.0; 2]).unwrap();
        assert!(m.truth().cop_m[0] > 0.05, "the ankle torque moves the CoP");
        assert_eq!(m.joint_reading(pitch[0]).2, 20.0);
        for &j in &pitch {
            m.set_command(j, JointCommandJs::default()); // what a timed-out driver applies
        }
        m.step(DT, [0.0; 2]).unwrap();
        let t = m.truth();
        assert_eq!(m.joint_reading(pitch[0]).2, 0.0, "limp: no torque");
        assert_eq!(
            t.feet[0].cop_m,
            [t.feet[0].ankle_m[0], t.feet[0].ankle_m[1]]
        );
        assert_eq!(
            t.feet[1].cop_m,
            [t.feet[1].ankle_m[0], t.feet[1].ankle_m[1]]
        );
    }

    #[test]
    fn unloaded_foot_lifts_when_commanded_up_and_lands_where_its_sole_meets_the_ground() {
        let r = robot();
        let g = &r.geometry;
        let c0 = [0.0, g.hip_width_m / 2.0]; // over the left ankle: the right foot carries nothing
        let mut m = model(c0);
        let command = |m: &mut BipedModel, q: &LegAngles| command_leg(m, &r, Leg::Right, q);
        let up = leg_target(g, Leg::Right, c0, 0.0, 0.05);
        command(&mut m, &up);
        m.step(DT, [0.0; 2]).unwrap();
        let t = m.truth();
        assert!(!t.feet[1].in_contact && t.feet[0].in_contact, "{t:?}");
        assert!((t.feet[0].normal_force_n - g.mass_kg * g.gravity_m_s2).abs() < 1e-9);
        for _ in 0..500 {
            command(&mut m, &up);
            m.step(DT, [0.0; 2]).unwrap();
        }
        let t = m.truth();
        assert!(!t.feet[1].in_contact);
        assert!(
            (t.feet[1].ankle_m[2] - (g.ankle_height_m + 0.05)).abs() < 2e-3,
            "{:?}",
            t.feet[1]
        );

        let down = leg_target(g, Leg::Right, c0, 0.05, -0.02);
        let mut steps = 0;
        let mut com_before_landing = m.truth().com_m;
        while !m.truth().feet[1].in_contact {
            com_before_landing = m.truth().com_m;
            command(&mut m, &down);
            m.step(DT, [0.0; 2]).unwrap();
            steps += 1;
            assert!(steps < 1000, "the foot never landed");
        }
        let t = m.truth();
        assert_eq!(t.feet[1].ankle_m[2], g.ankle_height_m, "landed flat");
        // Somewhere on the way from above (0, −w/2) to above (0.05, −w/2).
        let landed = t.feet[1].ankle_m;
        assert!(
            landed[0] > 0.0 && landed[0] < 0.055 && (landed[1] + g.hip_width_m / 2.0).abs() < 0.01,
            "{:?}",
            t.feet[1]
        );
        // Until the landing, the CoM stood over the stance ankle with zero torque: it has not
        // moved. (From the landing on, the leg pressing into the ground takes load by its knee.)
        let c = com_before_landing;
        assert!(
            (c[0] - c0[0]).abs() < 1e-12 && (c[1] - c0[1]).abs() < 1e-12,
            "{t:?}"
        );
        assert!(!t.fell);
        // The landed leg's encoders show the CoM again.
        let rel = Vector3::from(t.feet[1].ankle_m) - Vector3::from(t.com_m);
        let q = LegAngles(r.leg_joints[Leg::Right as usize].map(|j| m.joint_reading(j).0));
        // Not to machine precision: the landing leg reaches its held height within the substep
        // in which the body height integrates, so they agree to well under a micron.
        let e = (forward(g, Leg::Right, &q).ankle_m - rel).norm();
        assert!(e < 1e-6, "encoders and truth differ by {e} m");
        for _ in 0..100 {
            command(&mut m, &down);
            m.step(DT, [0.0; 2]).unwrap();
        }
        assert!(
            m.truth().feet[1].in_contact,
            "a foot commanded into the ground stays down"
        );
    }

    #[test]
    fn loaded_foot_commanded_up_lifts_and_the_other_foot_takes_the_weight() {
        let r = robot();
        let mut m = model([0.0, 0.0]);
        // Just below the lift-off height: stays down with half the weight.
        let low = leg_target(&r.geometry, Leg::Right, [0.0, 0.0], 0.0, 0.009);
        command_leg(&mut m, &r, Leg::Right, &low);
        m.step(DT, [0.0; 2]).unwrap();
        assert!(m.truth().feet[1].in_contact);
        let up = leg_target(&r.geometry, Leg::Right, [0.0, 0.0], 0.0, 0.05);
        command_leg(&mut m, &r, Leg::Right, &up);
        m.step(DT, [0.0; 2]).unwrap();
        let t = m.truth();
        assert!(!t.feet[1].in_contact, "retracted leg leaves the ground");
        m.step(DT, [0.0; 2]).unwrap();
        let t = m.truth();
        assert!(
            (t.feet[0].normal_force_n - 70.0 * 9.81).abs() < 1e-6,
            "the left foot carries the whole weight: {t:?}"
        );
        // With the CoM between the feet and the CoP at the left ankle, the body now falls
        // towards the lifted side, as the LIPM says: c̈_y = ω²(c_y − p_y) < 0.
        assert!(t.com_vel_m_s[1] < 0.0, "{t:?}");
        // Both legs told to shorten by the same 5 cm: neither leaves the ground, the body comes
        // down 5 cm instead (never faster than free fall), and the feet carry its weight again.
        let mut m = model([0.0, 0.0]);
        let h0 = m.truth().com_m[2];
        let both_up = Leg::BOTH.map(|leg| leg_target(&r.geometry, leg, [0.0, 0.0], 0.0, 0.05));
        for _ in 0..1000 {
            for leg in Leg::BOTH {
                command_leg(&mut m, &r, leg, &both_up[leg as usize]);
            }
            m.step(DT, [0.0; 2]).unwrap();
            let t = m.truth();
            assert!(t.feet[0].in_contact && t.feet[1].in_contact, "{t:?}");
            assert!(t.com_acc_z_m_s2 >= -9.81, "{t:?}");
        }
        let t = m.truth();
        assert!((t.com_m[2] - (h0 - 0.05)).abs() < 1e-4, "{t:?}");
        let load = t.feet[0].normal_force_n + t.feet[1].normal_force_n;
        assert!((load - 70.0 * 9.81).abs() < 1.0, "{t:?}");
    }

    #[test]
    fn a_stance_hip_yaw_servo_turns_the_pelvis_as_a_damped_oscillator_and_the_foot_stays() {
        // Single support on the left with the CoM straight above the ankle and the ankle joints
        // limp (zero torque: the CoP stays under the CoM, which therefore stays put however the
        // offset hip swings round the turning pelvis), so yaw is the only motion. Hip yaw q = φ_foot − ψ; its servo's τ turns the pelvis by −τ/I_z, so ψ
        // obeys I_z·ψ̈ = −kp·(q_ref + ψ) − kd·ψ̇ (φ = 0): the 2nd-order response, solved here.
        let r = robot();
        let g = &r.geometry;
        let c0 = [0.0, g.hip_width_m / 2.0];
        let mut m = model(c0);
        let (kp, kd, q_ref) = (30.0, 8.0, 0.2);
        let i_z = PlantParams::default().body_yaw_inertia_kg_m2;
        let stance = leg_target(g, Leg::Left, c0, 0.0, 0.0);
        let up = leg_target(g, Leg::Right, c0, 0.0, 0.05);
        let hip_yaw = ankle_joint(&r, Leg::Left, JointKind::HipYaw);
        let (wn, zeta) = ((kp / i_z).sqrt(), kd / (2.0 * (kp * i_z).sqrt()));
        let wd = wn * (1.0 - zeta * zeta).sqrt();
        let analytic = |t: f64| {
            // ψ(0) = 0, ψ̇(0) = 0, settling at −q_ref.
            -q_ref
                * (1.0
                    - (-zeta * wn * t).exp() * ((wd * t).cos() + zeta * wn / wd * (wd * t).sin()))
        };
        let mut worst = 0.0_f64;
        for k in 1..=4000 {
            command_leg(&mut m, &r, Leg::Left, &stance);
            m.set_command(hip_yaw, hold(q_ref, kp, kd));
            for (k, kind) in [(4, JointKind::AnklePitch), (5, JointKind::AnkleRoll)] {
                m.set_command(
                    ankle_joint(&r, Leg::Left, kind),
                    hold(stance.0[k], 0.0, 0.0),
                );
            }
            command_leg(&mut m, &r, Leg::Right, &up);
            m.step(DT, [0.0; 2]).unwrap();
            let t = m.truth();
            worst = worst.max((t.yaw_rad - analytic(k as f64 * DT)).abs());
            assert!(t.feet[0].in_contact && !t.fell, "{t:?}");
        }
        let t = m.truth();
        // Semi-implicit Euler at 0.25 ms against the closed form: a few tenths of a milliradian.
        assert!(worst < 1e-3, "yaw off the analytic response by {worst} rad");
        assert!((t.yaw_rad + q_ref).abs() < 1e-3, "{t:?}");
        assert!(t.yaw_rate_rad_s.abs() < 1e-3, "{t:?}");
        assert_eq!(t.feet[0].yaw_rad, 0.0, "the stance foot does not turn");
        assert!((m.joint_reading(hip_yaw).0 - q_ref).abs() < 1e-3);
        // The swing foot, its hip yaw held at zero, turned with the pelvis.
        assert!((t.feet[1].yaw_rad - t.yaw_rad).abs() < 1e-2, "{t:?}");
        let c = t.com_m;
        assert!(
            (c[0] - c0[0]).abs() < 1e-9 && (c[1] - c0[1]).abs() < 1e-9,
            "{t:?}"
        );
    }

    #[test]
    fn the_body_height_follows_a_small_leg_shortening_as_a_critically_damped_system() {
        // 2 mm: small enough that z̈ stays inside its ±g clamp, so the closed form
        // z(t) = z₁ + (z₀ − z₁)(1 + ω t)e^(−ω t) holds throughout; and the feet carry m(g + z̈).
        let r = robot();
        let mut m = model([0.0, 0.0]);
        let z0 = m.truth().com_m[2];
        let dz = 0.002;
        let legs = Leg::BOTH.map(|leg| leg_target(&r.geometry, leg, [0.0, 0.0], 0.0, dz));
        let w = 2.0 * std::f64::consts::PI * PlantParams::default().height_bandwidth_hz;
        let mut worst = 0.0_f64;
        let mut worst_load = 0.0_f64;
        for k in 1..=500 {
            for leg in Leg::BOTH {
                command_leg(&mut m, &r, leg, &legs[leg as usize]);
            }
            m.step(DT, [0.0; 2]).unwrap();
            let t = m.truth();
            let s = k as f64 * DT;
            let z = (z0 - dz) + dz * (1.0 + w * s) * (-w * s).exp();
            worst = worst.max((t.com_m[2] - z).abs());
            let load = t.feet[0].normal_force_n + t.feet[1].normal_force_n;
            worst_load = worst_load.max((load - 70.0 * (9.81 + t.com_acc_z_m_s2)).abs());
            assert!(t.com_acc_z_m_s2.abs() < 9.81, "{t:?}");
        }
        assert!(worst < 2e-5, "height off the closed form by {worst} m");
        assert!(worst_load < 1e-6, "loads off m(g + z̈) by {worst_load} N");
        assert!((m.truth().com_m[2] - (z0 - dz)).abs() < 1e-6);
    }

    #[test]
    fn a_damped_leg_with_stale_raised_targets_stays_on_the_ground() {
        // The hal's damping (kp = 0) keeps whatever target the frame carries: not a lift.
        let r = robot();
        let g = &r.geometry;
        let mut m = model([0.0, 0.0]);
        let up = leg_target(g, Leg::Right, [0.0, 0.0], 0.0, 0.05);
        for _ in 0..50 {
            for (k, &j) in r.leg_joints[Leg::Right as usize].iter().enumerate() {
                m.set_command(j, hold(up.0[k], 0.0, 2.0));
            }
            m.step(DT, [0.0; 2]).unwrap();
        }
        assert!(m.truth().feet[1].in_contact, "{:?}", m.truth());
    }

    #[test]
    fn foot_that_lifted_off_lands_only_after_rising_so_contact_does_not_flicker() {
        let r = robot();
        let g = &r.geometry;
        let c0 = [0.0, g.hip_width_m / 2.0];
        let mut m = model(c0);
        // Commanded up for one period, then let go (no gains): nothing raises the foot.
        let up = leg_target(g, Leg::Right, c0, 0.0, 0.05);
        let mut changes = 0;
        let mut was = true;
        for n in 0..100 {
            let kp = if n == 0 { 100.0 } else { 0.0 };
            for (k, &j) in r.leg_joints[Leg::Right as usize].iter().enumerate() {
                m.set_command(j, hold(up.0[k], kp, 0.0));
            }
            m.step(DT, [0.0; 2]).unwrap();
            let now = m.truth().feet[1].in_contact;
            changes += usize::from(now != was);
            was = now;
        }
        assert_eq!(
            changes, 1,
            "lifted once, and did not land again at ground level"
        );
    }

    #[test]
    fn stance_joint_damping_acts_on_the_velocity_the_encoders_report() {
        let r = robot();
        let mut m = model([0.03, 0.0]);
        let kd = 5.0;
        let j = r.joint_index(Leg::Left, JointKind::AnklePitch);
        let h = 0.5e-3;
        for _ in 0..200 {
            m.set_command(j, hold(0.0, 0.0, kd));
            let (_, qd_before, _) = m.joint_reading(j);
            m.step(h, [0.0; 2]).unwrap();
            let (_, _, tau) = m.joint_reading(j);
            assert!(
                (tau + kd * qd_before).abs() < 1e-12,
                "{tau} vs {}",
                -kd * qd_before
            );
        }
        let (_, qd, tau) = m.joint_reading(j);
        assert!(
            qd.abs() > 0.05 && tau.abs() > 0.25,
            "the CoM moved the stance ankle: q̇ {qd}, τ {tau}"
        );
    }

    #[test]
    fn plant_params_parse_with_documented_defaults_and_name_bad_fields() {
        let r = robot();
        assert_eq!(PlantParams::from_robot(&r).unwrap(), PlantParams::default());
        let d = PlantParams::default();
        assert_eq!(
            (d.max_substep_s, d.limp_timeout_s, d.fall_lean_deg),
            (0.0005, 0.025, 30.0)
        );
        assert_eq!(
            (d.initial_com_offset_m, d.lift_off_height_m),
            ([0.0, 0.0], 0.01)
        );

        let mut bad = r.clone();
        bad.plant = toml::from_str("fall_lean_deg = 20.0\nsubstep_max = 0.001").unwrap();
        let e = PlantParams::from_robot(&bad).unwrap_err();
        assert!(
            e.field.starts_with("plant") && e.message.contains("substep_max"),
            "{e}"
        );

        bad.plant = toml::from_str("max_substep_s = -0.001").unwrap();
        assert_eq!(
            PlantParams::from_robot(&bad).unwrap_err().field,
            "plant.max_substep_s"
        );

        bad.plant = toml::from_str("fall_lean_deg = 25.0").unwrap();
        assert_eq!(PlantParams::from_robot(&bad).unwrap().fall_lean_deg, 25.0);

        let far = PlantParams {
            initial_com_offset_m: [0.4, 0.0],
            ..PlantParams::default()
        };
        let e = BipedModel::new(&r, &far).unwrap_err();
        assert_eq!(e.field, "plant.initial_com_offset_m", "{e}");
    }

    #[test]
    fn a_step_is_cut_into_substeps_of_at_most_the_bound() {
        // One 10 ms step equals twenty 0.5 ms steps (the CoP is re-evaluated every substep).
        let r = robot();
        let mut a = model([0.01, 0.0]);
        let mut b = model([0.01, 0.0]);
        for m in [&mut a, &mut b] {
            for leg in Leg::BOTH {
                let j = r.joint_index(leg, JointKind::AnklePitch);
                m.set_command(j, hold(-0.42, 300.0, 2.0));
            }
        }
        a.step(0.01, [0.0; 2]).unwrap();
        for _ in 0..20 {
            b.step(0.5e-3, [0.0; 2]).unwrap();
        }
        let (ta, tb) = (a.truth(), b.truth());
        assert!((ta.time_s - tb.time_s).abs() < 1e-15);
        for k in 0..2 {
            assert!(
                (ta.com_m[k] - tb.com_m[k]).abs() < 1e-15
                    && (ta.com_vel_m_s[k] - tb.com_vel_m_s[k]).abs() < 1e-14,
                "{ta:?} vs {tb:?}"
            );
        }
        // With the CoP frozen over the whole step instead, the result would differ.
        let mut c = model([0.01, 0.0]);
        for leg in Leg::BOTH {
            c.set_command(
                r.joint_index(leg, JointKind::AnklePitch),
                hold(-0.42, 300.0, 2.0),
            );
        }
        let start = c.com;
        c.step(0.5e-3, [0.0; 2]).unwrap();
        let frozen = c.lipm.advance_exact(&start, c.cop_m, [0.0; 2], 0.01);
        let gap = (frozen.vel_m_s[0] - ta.com_vel_m_s[0]).abs();
        assert!(gap > 1e-9, "the CoP feedback acts within the step: {gap}");
        assert!(a.step(-1.0, [0.0; 2]).is_err());
    }

    #[test]
    fn stepping_does_not_allocate() {
        let r = robot();
        let mut m = model([0.01, 0.1]);
        let up = leg_target(&r.geometry, Leg::Right, [0.01, 0.1], 0.0, 0.05);
        let scenario = crate::disturbance::Scenario::from_toml(
            "[[push]]\nkind = \"gaussian\"\nstart_s = 0.0\nforce_n = [5.0, 5.0]\nseed = 1\n",
            "t",
            1e-3,
        )
        .unwrap();
        let ((), witness) = keel_alloc_counter::counted(|| {
            std::hint::black_box(vec![0u8; 8]);
        });
        assert_eq!(witness, 1, "the counter sees an allocation");
        let ((), allocations) = keel_alloc_counter::counted(|| {
            for k in 0..500 {
                command_leg(&mut m, &r, Leg::Right, &up);
                let f = scenario.force_at(k as f64 * 1e-3);
                m.step(1e-3, f).unwrap();
                let t = m.truth();
                std::hint::black_box((t, m.joint_reading(k % 12)));
            }
        });
        assert!(
            !m.truth().feet[1].in_contact,
            "the run exercised swing legs"
        );
        assert_eq!(
            allocations, 0,
            "step, truth, joint_reading and force_at allocated"
        );
    }

    #[test]
    fn hip_positions_follow_the_shared_convention() {
        let g = robot().geometry;
        let h = hip_position(&g, Leg::Right);
        assert_eq!(
            [h.x, h.y, h.z],
            [0.0, -g.hip_width_m / 2.0, -g.com_above_hip_m]
        );
    }
}
