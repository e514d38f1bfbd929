//! The robot description: geometry, CAN buses, joints and their motors, read from one TOML file
//! that every Keel process shares (so joint `i` means the same joint to all of them).
//!
//! The file also carries one section per process (`[hal]`, `[controller]`, `[plant]`); this crate
//! keeps those as raw tables and [`parse_section`] turns one into the owning crate's typed config,
//! whose range checks use [`check`]. Every error a user can cause names the file, the field
//! (`joint[3].can_id`) and what was expected. The reference robot ships embedded as
//! [`REFERENCE_ROBOT_TOML`]. What only the simulator needs (a joint's inertia and friction) is in
//! the `[plant]` section, not here.
#![deny(missing_docs)]

use serde::Deserialize;
use serde::de::DeserializeOwned;
use std::collections::HashSet;
use std::path::Path;

use ipc_types::MAX_JOINTS;

/// The control rate when `[hal] rate_hz` / `[controller] rate_hz` do not say, Hz. There is one
/// control rate: the hal cycles and the controller ticks at it, and each daemon checks that the
/// other's section says the same ([`RobotConfig::section_rate_hz`]).
pub const DEFAULT_RATE_HZ: f64 = 1000.0;

/// Most `[[bus]]` entries a robot may have (the hal waits on all of them in one poll set).
pub const MAX_BUSES: usize = 16;

pub mod check;

/// Reads a config array of exactly `N` numbers: `#[serde(deserialize_with =
/// "keel_robot::exact_array")]`. serde's own `[f64; N]` takes the first `N` elements of a
/// longer array and ignores the rest (`[0.5, -0.5, 7.0]` would pass as `[0.5, -0.5]`); this
/// one reads the whole array and rejects any other length, naming how many it got.
pub fn exact_array<'de, D, const N: usize>(d: D) -> Result<[f64; N], D::Error>
where
    D: serde::Deserializer<'de>,
{
    let v = Vec::<f64>::deserialize(d)?;
    let len = v.len();
    v.try_into().map_err(|_| {
        serde::de::Error::invalid_length(len, &format!("an array of {N} numbers").as_str())
    })
}

/// The reference biped (12 joints, four 1 Mbit/s buses of three joints), the default config.
pub const REFERENCE_ROBOT_TOML: &str = include_str!("../../../config/reference-robot.toml");

/// A config error: where, and what was expected.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("config `{origin}`: {field}: {message}")]
pub struct ConfigError {
    /// The file (or `<embedded reference robot>`).
    pub origin: String,
    /// Dotted path of the field at fault (`joint[3].can_id`), or `<file>` for syntax errors.
    pub field: String,
    /// What was wrong and what was expected.
    pub message: String,
}

impl ConfigError {
    fn new(origin: &str, field: impl Into<String>, message: impl Into<String>) -> Self {
        Self {
            origin: origin.to_string(),
            field: field.into(),
            message: message.into(),
        }
    }
}

/// Which leg a joint belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Leg {
    /// Left leg (+y side).
    Left = 0,
    /// Right leg (−y side).
    Right = 1,
}

impl Leg {
    /// Both legs, in index order.
    pub const BOTH: [Leg; 2] = [Leg::Left, Leg::Right];
    /// +1 for the left leg, −1 for the right: the side the leg sits on along y.
    pub fn side(self) -> f64 {
        match self {
            Leg::Left => 1.0,
            Leg::Right => -1.0,
        }
    }
}

/// A joint's place in the leg chain, hip to foot.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum JointKind {
    /// Rotation about z at the hip.
    HipYaw = 0,
    /// Rotation about x at the hip.
    HipRoll = 1,
    /// Rotation about y at the hip.
    HipPitch = 2,
    /// Rotation about y at the knee (flexion positive).
    Knee = 3,
    /// Rotation about y at the ankle.
    AnklePitch = 4,
    /// Rotation about x at the ankle.
    AnkleRoll = 5,
}

impl JointKind {
    /// All kinds in chain order.
    pub const CHAIN: [JointKind; 6] = [
        JointKind::HipYaw,
        JointKind::HipRoll,
        JointKind::HipPitch,
        JointKind::Knee,
        JointKind::AnklePitch,
        JointKind::AnkleRoll,
    ];
}

/// A motor model: the MIT-mode ranges stored in its flash (docs/mit-protocol.md).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MotorModel {
    /// Model name (`AK80-64`).
    pub name: String,
    /// Position range ±, rad.
    pub position_max_rad: f64,
    /// Velocity range ±, rad/s.
    pub velocity_max_rad_s: f64,
    /// Torque range ±, N·m.
    pub torque_max_nm: f64,
    /// Largest kp, N·m/rad.
    pub kp_max_nm_per_rad: f64,
    /// Largest kd, N·m·s/rad.
    pub kd_max_nm_s_per_rad: f64,
    /// Data bytes of the motor's reply frame (6 for bgkatz firmware, 8 for CubeMars).
    #[serde(default = "default_reply_bytes")]
    pub reply_bytes: u8,
}

fn default_reply_bytes() -> u8 {
    8
}

/// The AK-series ranges (P ±12.5 rad, KP 0..500, KD 0..5; docs/mit-protocol.md).
pub fn builtin_motor_models() -> Vec<MotorModel> {
    [
        ("AK10-9", 50.0, 65.0),
        ("AK60-6", 45.0, 15.0),
        ("AK70-10", 50.0, 25.0),
        ("AK80-6", 76.0, 12.0),
        ("AK80-9", 50.0, 18.0),
        ("AK80-64", 8.0, 144.0),
    ]
    .into_iter()
    .map(|(name, v, t)| MotorModel {
        name: name.to_string(),
        position_max_rad: 12.5,
        velocity_max_rad_s: v,
        torque_max_nm: t,
        kp_max_nm_per_rad: 500.0,
        kd_max_nm_s_per_rad: 5.0,
        reply_bytes: 8,
    })
    .collect()
}

/// Sole rectangle of a foot, measured from the ankle's ground projection, m.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sole {
    /// Toe distance ahead of the ankle (+x), m.
    pub front_m: f64,
    /// Heel distance behind the ankle (−x), m.
    pub back_m: f64,
    /// Extent towards the other foot, m.
    pub inner_m: f64,
    /// Extent away from the other foot, m.
    pub outer_m: f64,
}

impl Sole {
    /// The sole as `[x_min, x_max, y_min, y_max]` relative to the ankle, for a leg on `side`.
    pub fn bounds(&self, leg: Leg) -> [f64; 4] {
        match leg {
            Leg::Left => [-self.back_m, self.front_m, -self.inner_m, self.outer_m],
            Leg::Right => [-self.back_m, self.front_m, -self.outer_m, self.inner_m],
        }
    }
}

/// Body and leg geometry. The pelvis frame sits at the CoM, upright; legs hang from hip joints.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Geometry {
    /// Robot name.
    pub name: String,
    /// Total mass, kg.
    pub mass_kg: f64,
    /// Nominal CoM height above the ground (the LIPM height), m.
    pub com_height_m: f64,
    /// Gravity, m/s².
    #[serde(default = "default_gravity")]
    pub gravity_m_s2: f64,
    /// Lateral distance between the two hip joints, m.
    pub hip_width_m: f64,
    /// Height of the CoM above the hip joints, m.
    pub com_above_hip_m: f64,
    /// Hip-to-knee length, m.
    pub thigh_length_m: f64,
    /// Knee-to-ankle length, m.
    pub shank_length_m: f64,
    /// Ankle joint height above the sole, m.
    pub ankle_height_m: f64,
    /// Sole rectangle.
    pub sole: Sole,
}

fn default_gravity() -> f64 {
    9.81
}

impl Geometry {
    /// LIPM natural frequency ω = √(g/h), 1/s.
    pub fn omega(&self) -> f64 {
        (self.gravity_m_s2 / self.com_height_m).sqrt()
    }

    /// Hip joint position relative to the CoM (pelvis frame), m.
    pub fn hip_offset(&self, leg: Leg) -> [f64; 3] {
        [
            0.0,
            leg.side() * self.hip_width_m / 2.0,
            -self.com_above_hip_m,
        ]
    }

    /// Vertical hip-to-ankle distance when the CoM stands at its nominal height, m.
    pub fn nominal_leg_drop_m(&self) -> f64 {
        self.com_height_m - self.com_above_hip_m - self.ankle_height_m
    }
}

/// A CAN bus.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Bus {
    /// Name joints refer to.
    pub name: String,
    /// Interface: a SocketCAN interface (`can0`, `vcan0`) or an emulated bus (`shm:NAME`).
    pub interface: String,
    /// Nominal bit rate, bit/s.
    #[serde(default = "default_bitrate")]
    pub bitrate_bps: u32,
    /// CAN id the motors reply to (the host id).
    #[serde(default)]
    pub host_id: u16,
}

fn default_bitrate() -> u32 {
    1_000_000
}

/// A joint as written in the file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct JointSpec {
    name: String,
    leg: Leg,
    kind: JointKind,
    bus: String,
    can_id: u16,
    motor: String,
    #[serde(default = "one")]
    direction: f64,
    #[serde(default)]
    zero_offset_rad: f64,
    #[serde(deserialize_with = "exact_array")]
    position_limits_rad: [f64; 2],
    torque_cap_nm: f64,
}

fn one() -> f64 {
    1.0
}

/// A validated joint.
#[derive(Debug, Clone, PartialEq)]
pub struct Joint {
    /// Unique name.
    pub name: String,
    /// Leg.
    pub leg: Leg,
    /// Place in the chain.
    pub kind: JointKind,
    /// Index into [`RobotConfig::buses`].
    pub bus: usize,
    /// Motor CAN id on that bus.
    pub can_id: u16,
    /// Motor model and ranges.
    pub motor: MotorModel,
    /// +1 or −1: motor angle = direction · joint angle + zero offset.
    pub direction: f64,
    /// Motor angle at joint zero, rad.
    pub zero_offset_rad: f64,
    /// Joint position limits, rad.
    pub position_min_rad: f64,
    /// Joint position limits, rad.
    pub position_max_rad: f64,
    /// Torque cap, N·m (the hal uses the smaller of this and the motor range).
    pub torque_cap_nm: f64,
}

impl Joint {
    /// Largest torque the hal lets through, N·m.
    pub fn torque_limit_nm(&self) -> f64 {
        self.torque_cap_nm.min(self.motor.torque_max_nm)
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileSpec {
    robot: Geometry,
    #[serde(default)]
    motor_model: Vec<MotorModel>,
    bus: Vec<Bus>,
    joint: Vec<JointSpec>,
    #[serde(default)]
    hal: toml::Table,
    #[serde(default)]
    controller: toml::Table,
    #[serde(default)]
    plant: toml::Table,
}

/// The validated robot description.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotConfig {
    /// Where it came from, for error messages.
    pub origin: String,
    /// Geometry and mass.
    pub geometry: Geometry,
    /// CAN buses.
    pub buses: Vec<Bus>,
    /// Joints, in wire order.
    pub joints: Vec<Joint>,
    /// `leg_joints[leg][kind]` is the joint index.
    pub leg_joints: [[usize; 6]; 2],
    /// `[hal]` section, for the hal's own parser.
    pub hal: toml::Table,
    /// `[controller]` section.
    pub controller: toml::Table,
    /// `[plant]` section.
    pub plant: toml::Table,
}

impl RobotConfig {
    /// The embedded reference robot.
    pub fn reference() -> Self {
        Self::from_toml(REFERENCE_ROBOT_TOML, "<embedded reference robot>")
            .expect("the embedded reference robot config is valid")
    }

    /// Loads a file, or the embedded reference robot when `path` is `None`.
    pub fn load(path: Option<&Path>) -> Result<Self, ConfigError> {
        match path {
            None => Ok(Self::reference()),
            Some(p) => {
                let origin = p.display().to_string();
                let text = std::fs::read_to_string(p).map_err(|e| {
                    ConfigError::new(&origin, "<file>", format!("cannot read: {e}"))
                })?;
                Self::from_toml(&text, &origin)
            }
        }
    }

    /// Parses and validates a config text.
    pub fn from_toml(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let de = toml::Deserializer::parse(text)
            .map_err(|e| ConfigError::new(origin, "<file>", e.to_string()))?;
        let spec: FileSpec = serde_path_to_error::deserialize(de).map_err(|e| {
            let field = e.path().to_string();
            ConfigError::new(origin, field, e.into_inner().message().to_string())
        })?;
        validate(spec, origin)
    }

    /// A 32-bit fingerprint (FNV-1a) of what the controller and the hal must agree on: the
    /// geometry, each joint in wire order (name, leg, place, motor model, limits, torque cap) and
    /// the control rate. Bus interfaces, CAN ids, directions and offsets are left out: they are
    /// the hal's business, and `keel sim` moves the interfaces onto its own bus. Both daemons put
    /// it in the wire contract's samples; a peer with another fingerprint runs another robot.
    pub fn fingerprint(&self) -> u32 {
        let mut text = format!("{:?}", self.geometry);
        for j in &self.joints {
            text.push_str(&format!(
                "|{}:{:?}:{:?}:{}:{:?}:{:?}:{:?}",
                j.name,
                j.leg,
                j.kind,
                j.motor.name,
                j.position_min_rad,
                j.position_max_rad,
                j.torque_cap_nm
            ));
        }
        for section in ["hal", "controller"] {
            text.push_str(&format!("|{:?}", self.section_rate_hz(section)));
        }
        text.bytes().fold(0x811c_9dc5_u32, |h, b| {
            (h ^ u32::from(b)).wrapping_mul(0x0100_0193)
        })
    }

    /// The `rate_hz` a daemon's section (`hal`, `controller`) says, or [`DEFAULT_RATE_HZ`]
    /// (`None` when it is not a number: the section's own parse reports that).
    pub fn section_rate_hz(&self, section: &str) -> Option<f64> {
        let table = match section {
            "hal" => &self.hal,
            "controller" => &self.controller,
            _ => &self.plant,
        };
        match table.get("rate_hz") {
            None => Some(DEFAULT_RATE_HZ),
            Some(toml::Value::Float(v)) => Some(*v),
            Some(toml::Value::Integer(v)) => Some(*v as f64),
            Some(_) => None,
        }
    }

    /// Index of the joint of `kind` on `leg`.
    pub fn joint_index(&self, leg: Leg, kind: JointKind) -> usize {
        self.leg_joints[leg as usize][kind as usize]
    }

    /// Returns a copy whose bus interfaces are replaced by `f(bus)`.
    pub fn with_interfaces(mut self, mut f: impl FnMut(&Bus) -> String) -> Self {
        for b in &mut self.buses {
            b.interface = f(b);
        }
        self
    }
}

/// Parses one process section (`[hal]`, …) into its typed config, naming the field at fault.
pub fn parse_section<T: DeserializeOwned>(
    table: &toml::Table,
    section: &str,
    origin: &str,
) -> Result<T, ConfigError> {
    let value = toml::Value::Table(table.clone());
    serde_path_to_error::deserialize(value).map_err(|e| {
        let path = e.path().to_string();
        let field = if path == "." || path.is_empty() {
            section.to_string()
        } else {
            format!("{section}.{path}")
        };
        ConfigError::new(origin, field, e.into_inner().to_string())
    })
}

fn positive(origin: &str, field: &str, v: f64) -> Result<(), ConfigError> {
    check::Fields::new(origin, "")
        .positive(field, v)
        .map(|_| ())
}

fn validate(spec: FileSpec, origin: &str) -> Result<RobotConfig, ConfigError> {
    let g = &spec.robot;
    // Ranges a legged robot on Earth (or a planet like it) lies in: a value beyond them is a
    // typo, and reported as such rather than as a failure of some computation downstream.
    let f = check::Fields::new(origin, "robot");
    f.within("mass_kg", g.mass_kg, 0.1, 10_000.0, "kg")?;
    f.within("com_height_m", g.com_height_m, 0.05, 5.0, "m")?;
    f.within("gravity_m_s2", g.gravity_m_s2, 0.1, 100.0, "m/s²")?;
    for (name, v) in [
        ("hip_width_m", g.hip_width_m),
        ("thigh_length_m", g.thigh_length_m),
        ("shank_length_m", g.shank_length_m),
        ("ankle_height_m", g.ankle_height_m),
    ] {
        f.within(name, v, 1e-3, 5.0, "m")?;
    }
    let sole = f.sub("sole");
    for (name, v) in [
        ("front_m", g.sole.front_m),
        ("back_m", g.sole.back_m),
        ("inner_m", g.sole.inner_m),
        ("outer_m", g.sole.outer_m),
    ] {
        sole.within(name, v, 1e-3, 1.0, "m")?;
    }
    if !(g.com_above_hip_m.is_finite() && g.com_above_hip_m >= 0.0) {
        return Err(ConfigError::new(
            origin,
            "robot.com_above_hip_m",
            "must be ≥ 0",
        ));
    }
    let drop = g.nominal_leg_drop_m();
    if drop <= 0.0 || drop >= g.thigh_length_m + g.shank_length_m {
        return Err(ConfigError::new(
            origin,
            "robot.com_height_m",
            format!(
                "the legs cannot hold the CoM at {} m: hip-to-ankle drop {drop:.3} m must lie in (0, thigh + shank = {:.3} m)",
                g.com_height_m,
                g.thigh_length_m + g.shank_length_m
            ),
        ));
    }

    let mut models = builtin_motor_models();
    for (i, m) in spec.motor_model.iter().enumerate() {
        let f = |n: &str| format!("motor_model[{i}].{n}");
        positive(origin, &f("position_max_rad"), m.position_max_rad)?;
        positive(origin, &f("velocity_max_rad_s"), m.velocity_max_rad_s)?;
        positive(origin, &f("torque_max_nm"), m.torque_max_nm)?;
        positive(origin, &f("kp_max_nm_per_rad"), m.kp_max_nm_per_rad)?;
        positive(origin, &f("kd_max_nm_s_per_rad"), m.kd_max_nm_s_per_rad)?;
        if !(6..=8).contains(&m.reply_bytes) {
            return Err(ConfigError::new(
                origin,
                f("reply_bytes"),
                "must be 6, 7 or 8",
            ));
        }
        models.retain(|b| b.name != m.name);
        models.push(m.clone());
    }

    if spec.bus.is_empty() {
        return Err(ConfigError::new(
            origin,
            "bus",
            "at least one [[bus]] is required",
        ));
    }
    if spec.bus.len() > MAX_BUSES {
        return Err(ConfigError::new(
            origin,
            "bus",
            format!(
                "at most {MAX_BUSES} [[bus]] entries, got {}",
                spec.bus.len()
            ),
        ));
    }
    let mut bus_names = HashSet::new();
    for (i, b) in spec.bus.iter().enumerate() {
        if !bus_names.insert(b.name.as_str()) {
            return Err(ConfigError::new(
                origin,
                format!("bus[{i}].name"),
                format!("`{}` is used twice", b.name),
            ));
        }
        if b.interface.is_empty() || b.interface == "shm:" {
            return Err(ConfigError::new(
                origin,
                format!("bus[{i}].interface"),
                "must name a SocketCAN interface or `shm:NAME`",
            ));
        }
        if b.bitrate_bps == 0 {
            return Err(ConfigError::new(
                origin,
                format!("bus[{i}].bitrate_bps"),
                "must be > 0",
            ));
        }
        if b.host_id > 0x7FF {
            return Err(ConfigError::new(
                origin,
                format!("bus[{i}].host_id"),
                "must be an 11-bit id (≤ 0x7FF)",
            ));
        }
    }

    if spec.joint.is_empty() || spec.joint.len() > MAX_JOINTS {
        return Err(ConfigError::new(
            origin,
            "joint",
            format!(
                "between 1 and {MAX_JOINTS} joints are required, got {}",
                spec.joint.len()
            ),
        ));
    }
    let mut joints = Vec::with_capacity(spec.joint.len());
    let mut names = HashSet::new();
    let mut ids = HashSet::new();
    let mut leg_joints = [[usize::MAX; 6]; 2];
    for (i, j) in spec.joint.iter().enumerate() {
        let f = |n: &str| format!("joint[{i}].{n}");
        if !names.insert(j.name.as_str()) {
            return Err(ConfigError::new(
                origin,
                f("name"),
                format!("`{}` is used twice", j.name),
            ));
        }
        let bus = spec
            .bus
            .iter()
            .position(|b| b.name == j.bus)
            .ok_or_else(|| {
                ConfigError::new(origin, f("bus"), format!("no [[bus]] is named `{}`", j.bus))
            })?;
        // MIT-mode replies name their motor in one byte, so motor ids stop at 0xFF.
        if j.can_id == 0 || j.can_id > 0xFF || j.can_id == spec.bus[bus].host_id {
            return Err(ConfigError::new(
                origin,
                f("can_id"),
                format!(
                    "must be a motor id in 1..=255 (the MIT reply carries it in one byte) other than the bus host id, got {}",
                    j.can_id
                ),
            ));
        }
        // Two [[bus]] entries may name one interface: ids must be unique on the wire.
        let interface = spec.bus[bus].interface.as_str();
        if !ids.insert((interface, j.can_id)) {
            return Err(ConfigError::new(
                origin,
                f("can_id"),
                format!(
                    "id {} is used twice on interface `{interface}` (bus `{}`)",
                    j.can_id, j.bus
                ),
            ));
        }
        let motor = models
            .iter()
            .find(|m| m.name == j.motor)
            .cloned()
            .ok_or_else(|| {
                let known: Vec<&str> = models.iter().map(|m| m.name.as_str()).collect();
                ConfigError::new(
                    origin,
                    f("motor"),
                    format!(
                        "unknown motor model `{}`; known: {}",
                        j.motor,
                        known.join(", ")
                    ),
                )
            })?;
        if j.direction != 1.0 && j.direction != -1.0 {
            return Err(ConfigError::new(
                origin,
                f("direction"),
                format!("must be 1 or -1, got {}", j.direction),
            ));
        }
        if !j.zero_offset_rad.is_finite() {
            return Err(ConfigError::new(
                origin,
                f("zero_offset_rad"),
                "must be finite",
            ));
        }
        let [lo, hi] = j.position_limits_rad;
        if !(lo.is_finite() && hi.is_finite() && lo < hi) {
            return Err(ConfigError::new(
                origin,
                f("position_limits_rad"),
                format!("must be [min, max] with min < max, got [{lo}, {hi}]"),
            ));
        }
        for q in [lo, hi] {
            let m = j.direction * q + j.zero_offset_rad;
            if m.abs() > motor.position_max_rad {
                return Err(ConfigError::new(
                    origin,
                    f("position_limits_rad"),
                    format!(
                        "limit {q} rad maps to motor angle {m:.3} rad, outside the {} range ±{} rad",
                        motor.name, motor.position_max_rad
                    ),
                ));
            }
        }
        positive(origin, &f("torque_cap_nm"), j.torque_cap_nm)?;
        let slot = &mut leg_joints[j.leg as usize][j.kind as usize];
        if *slot != usize::MAX {
            return Err(ConfigError::new(
                origin,
                f("kind"),
                format!("leg {:?} already has a {:?} joint", j.leg, j.kind),
            ));
        }
        *slot = i;
        joints.push(Joint {
            name: j.name.clone(),
            leg: j.leg,
            kind: j.kind,
            bus,
            can_id: j.can_id,
            motor,
            direction: j.direction,
            zero_offset_rad: j.zero_offset_rad,
            position_min_rad: lo,
            position_max_rad: hi,
            torque_cap_nm: j.torque_cap_nm,
        });
    }
    for leg in Leg::BOTH {
        for kind in JointKind::CHAIN {
            if leg_joints[leg as usize][kind as usize] == usize::MAX {
                return Err(ConfigError::new(
                    origin,
                    "joint",
                    format!("leg {leg:?} has no {kind:?} joint (a biped needs all six per leg)"),
                ));
            }
        }
    }
    Ok(RobotConfig {
        origin: origin.to_string(),
        geometry: spec.robot,
        buses: spec.bus,
        joints,
        leg_joints,
        hal: spec.hal,
        controller: spec.controller,
        plant: spec.plant,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn with(replace: &str, by: &str) -> Result<RobotConfig, ConfigError> {
        assert!(
            REFERENCE_ROBOT_TOML.contains(replace),
            "fixture text `{replace}` not in config"
        );
        RobotConfig::from_toml(&REFERENCE_ROBOT_TOML.replacen(replace, by, 1), "test.toml")
    }

    #[test]
    fn reference_robot_has_twelve_joints_on_four_buses_of_three() {
        let r = RobotConfig::reference();
        assert_eq!(r.joints.len(), 12);
        assert_eq!(r.buses.len(), 4);
        for b in 0..4 {
            assert_eq!(r.joints.iter().filter(|j| j.bus == b).count(), 3);
        }
        assert_eq!(r.geometry.mass_kg, 70.0);
        assert_eq!(r.geometry.com_height_m, 0.8);
    }

    #[test]
    fn reference_ankle_motors_can_hold_the_cop_at_the_sole_edge() {
        let r = RobotConfig::reference();
        let g = &r.geometry;
        let weight = g.mass_kg * g.gravity_m_s2;
        for leg in Leg::BOTH {
            let pitch = &r.joints[r.joint_index(leg, JointKind::AnklePitch)];
            let roll = &r.joints[r.joint_index(leg, JointKind::AnkleRoll)];
            assert!(pitch.torque_limit_nm() >= weight * g.sole.front_m.max(g.sole.back_m));
            assert!(roll.torque_limit_nm() >= weight * g.sole.inner_m.max(g.sole.outer_m));
        }
    }

    #[test]
    fn more_buses_than_the_hal_can_wait_on_are_refused_naming_the_field() {
        let extra: String = (0..13)
            .map(|k| {
                format!(
                    "[[bus]]\nname = \"spare{k}\"\ninterface = \"vcan{}\"\nbitrate_bps = 1_000_000\nhost_id = 0\n\n",
                    10 + k
                )
            })
            .collect();
        let e = with(
            "[[bus]]\nname = \"left_hip\"",
            &format!("{extra}[[bus]]\nname = \"left_hip\""),
        )
        .unwrap_err();
        assert_eq!(e.field, "bus");
        assert!(e.message.contains("at most 16"), "{e}");
    }

    #[test]
    fn arrays_of_another_length_or_with_junk_are_refused_naming_the_field() {
        for bad in [
            "position_limits_rad = [-0.5, 0.5, 7.0]",
            "position_limits_rad = [-0.5]",
            "position_limits_rad = [-1.0, 0.8, \"junk\", {a=1}]",
        ] {
            let e = with("position_limits_rad = [-0.5, 0.5]", bad).unwrap_err();
            assert!(
                e.field.contains("position_limits_rad"),
                "{bad}: {e} (field {})",
                e.field
            );
        }
    }

    #[test]
    fn one_can_id_twice_on_one_interface_through_two_bus_entries_is_refused() {
        // A fifth bus entry on the same wire as `left_hip`, with a joint moved onto it under the
        // id a `left_hip` joint already has.
        let text = REFERENCE_ROBOT_TOML
            .replacen(
                "[[bus]]\nname = \"left_hip\"",
                "[[bus]]\nname = \"left_hip_again\"\ninterface = \"vcan0\"\nbitrate_bps = 1_000_000\nhost_id = 0\n\n[[bus]]\nname = \"left_hip\"",
                1,
            )
            .replacen("bus = \"left_lower\"\ncan_id = 4", "bus = \"left_hip_again\"\ncan_id = 1", 1);
        let e = RobotConfig::from_toml(&text, "t.toml").unwrap_err();
        assert!(e.field.ends_with("can_id"), "{e}");
        assert!(e.message.contains("interface `vcan0`"), "{e}");
    }

    #[test]
    fn absurd_masses_and_gravities_name_their_field() {
        for (from, to, field) in [
            ("mass_kg = 70.0", "mass_kg = 1e308", "robot.mass_kg"),
            (
                "gravity_m_s2 = 9.81",
                "gravity_m_s2 = 1e-300",
                "robot.gravity_m_s2",
            ),
        ] {
            let e = with(from, to).unwrap_err();
            assert_eq!(e.field, field, "{e}");
        }
    }

    #[test]
    fn the_fingerprint_tells_robots_apart_but_not_their_wiring() {
        let r = RobotConfig::reference();
        assert_eq!(r.fingerprint(), RobotConfig::reference().fingerprint());
        // Another bus interface (what keel sim does) is the same robot.
        let moved = RobotConfig::reference().with_interfaces(|b| format!("shm:{}", b.name));
        assert_eq!(moved.fingerprint(), r.fingerprint());
        // Two joints swapped, a limit changed, another rate: another robot.
        let mut swapped = RobotConfig::reference();
        swapped.joints.swap(0, 1);
        assert_ne!(swapped.fingerprint(), r.fingerprint());
        let mut limit = RobotConfig::reference();
        limit.joints[3].position_max_rad += 0.01;
        assert_ne!(limit.fingerprint(), r.fingerprint());
        let mut rate = RobotConfig::reference();
        rate.hal.insert("rate_hz".into(), toml::Value::Float(500.0));
        assert_ne!(rate.fingerprint(), r.fingerprint());
    }

    #[test]
    fn unknown_field_is_named() {
        let e = with(
            "torque_cap_nm = 18.0",
            "torque_cap_nm = 18.0\ntorque_kap = 1",
        )
        .unwrap_err();
        assert!(e.field.starts_with("joint[0]"), "{e}");
        assert!(e.message.contains("torque_kap"), "{e}");
    }

    #[test]
    fn wrong_type_names_the_field() {
        let e = with("mass_kg = 70.0", "mass_kg = \"heavy\"").unwrap_err();
        assert_eq!(e.field, "robot.mass_kg", "{e}");
    }

    #[test]
    fn duplicate_can_id_on_a_bus_is_rejected_with_its_joint() {
        let e = with("can_id = 2", "can_id = 1").unwrap_err();
        assert_eq!(e.field, "joint[1].can_id", "{e}");
    }

    #[test]
    fn motor_ids_beyond_the_reply_byte_are_rejected_by_field() {
        let e = with("can_id = 2", "can_id = 300").unwrap_err();
        assert_eq!(e.field, "joint[1].can_id", "{e}");
        assert!(e.message.contains("1..=255"), "{e}");
    }

    #[test]
    fn unknown_bus_and_motor_are_named() {
        let e = with("bus = \"left_hip\"", "bus = \"nowhere\"").unwrap_err();
        assert_eq!(e.field, "joint[0].bus");
        let e = with("motor = \"AK80-9\"", "motor = \"AK99\"").unwrap_err();
        assert_eq!(e.field, "joint[0].motor");
        assert!(e.message.contains("AK80-64"));
    }

    #[test]
    fn limits_outside_the_motor_range_are_rejected() {
        let e = with(
            "position_limits_rad = [-0.5, 0.5]",
            "position_limits_rad = [-0.5, 13.0]",
        )
        .unwrap_err();
        assert_eq!(e.field, "joint[0].position_limits_rad", "{e}");
    }

    #[test]
    fn syntax_errors_point_at_the_file() {
        let e = RobotConfig::from_toml("[robot\nmass_kg = 1", "x.toml").unwrap_err();
        assert_eq!(e.field, "<file>");
        assert!(e.to_string().contains("x.toml"));
    }

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    #[allow(dead_code)]
    struct Section {
        rate_hz: f64,
    }

    #[test]
    fn section_errors_carry_the_section_name() {
        let t: toml::Table = toml::from_str("rate_hz = 1000.0\nrat_hz = 5").unwrap();
        let e = parse_section::<Section>(&t, "hal", "f.toml").unwrap_err();
        assert!(e.field.starts_with("hal"), "{e}");
        assert!(e.message.contains("rat_hz"), "{e}");
    }
}
