//! The MIT-mode joint-driver protocol (mini cheetah and CubeMars AK firmware; docs/mit-protocol.md)
//! as a codec of plain functions over [`CanFrame`]s: no sockets, no allocation, so every byte the
//! hal puts on the wire can be tested here without a bus.
//!
//! The host side is [`encode_command`], [`special_frame`] and [`decode_reply`]; the simulator,
//! playing the driver, uses [`decode_command`], [`parse_special`] and [`encode_reply`]. All values
//! are in motor space (after the joint's direction and zero offset), SI units.
//!
//! Two properties of the firmware shape this module: it does not clamp (an out-of-range value
//! wraps around in its integer field, so the host clamps every field), and four all-ones byte
//! patterns are control frames, so a command that saturates every field must be nudged off them
//! (see [`encode_command`]).

use crate::frame::CanFrame;

/// Bits of the command and reply position fields.
pub const POSITION_BITS: u32 = 16;
/// Bits of the velocity, kp, kd and torque fields.
pub const FIELD_BITS: u32 = 12;

/// Largest torque field value an encoded command may carry when every other field is all ones:
/// `0xFFC..=0xFFF` there would put `FC..FF` in byte 7 after seven `FF` bytes (a special frame).
const TORQUE_GUARD_MAX: u32 = 0xFFB;

/// The quantisation ranges stored in a motor's flash; they must match the host's table, or every
/// value is scaled wrongly.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MitRanges {
    /// Position range is ±this, rad.
    pub position_max_rad: f64,
    /// Velocity range is ±this, rad/s.
    pub velocity_max_rad_s: f64,
    /// Torque range is ±this, N·m.
    pub torque_max_nm: f64,
    /// kp range is 0..this, N·m/rad.
    pub kp_max: f64,
    /// kd range is 0..this, N·m·s/rad.
    pub kd_max: f64,
}

impl From<&keel_robot::MotorModel> for MitRanges {
    fn from(m: &keel_robot::MotorModel) -> Self {
        Self {
            position_max_rad: m.position_max_rad,
            velocity_max_rad_s: m.velocity_max_rad_s,
            torque_max_nm: m.torque_max_nm,
            kp_max: m.kp_max_nm_per_rad,
            kd_max: m.kd_max_nm_s_per_rad,
        }
    }
}

/// One MIT-mode command in motor space; the driver applies
/// `τ = kp·(p − q) + kd·(v − q̇) + t`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MitCommand {
    /// Position set point p, rad.
    pub position_rad: f64,
    /// Velocity set point v, rad/s.
    pub velocity_rad_s: f64,
    /// Position gain kp, N·m/rad.
    pub kp_nm_per_rad: f64,
    /// Velocity gain kd, N·m·s/rad.
    pub kd_nm_s_per_rad: f64,
    /// Feed-forward torque t, N·m.
    pub torque_nm: f64,
}

/// A driver's reply: its measured state, in motor space.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MitReply {
    /// The replying motor's id (byte 0 of the reply).
    pub motor_id: u8,
    /// Measured position, rad.
    pub position_rad: f64,
    /// Measured velocity, rad/s.
    pub velocity_rad_s: f64,
    /// Measured torque, N·m.
    pub torque_nm: f64,
}

/// Which command field an error is about.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Field {
    /// Position set point.
    Position,
    /// Velocity set point.
    Velocity,
    /// Position gain.
    Kp,
    /// Velocity gain.
    Kd,
    /// Feed-forward torque.
    Torque,
}

impl std::fmt::Display for Field {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Field::Position => "position",
            Field::Velocity => "velocity",
            Field::Kp => "kp",
            Field::Kd => "kd",
            Field::Torque => "torque",
        })
    }
}

/// Why a command could not be encoded; small and `Copy`, as it is returned on the tick path.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum EncodeError {
    /// A field is NaN or infinite: there is no sensible value to clamp it to.
    #[error("MIT command {field} is not finite")]
    NonFinite {
        /// The field at fault.
        field: Field,
    },
    /// The motor id does not fit an 11-bit CAN identifier.
    #[error("motor id {id:#x} exceeds the 11-bit CAN id range (≤ 0x7FF)")]
    IdOutOfRange {
        /// The id given.
        id: u16,
    },
}

/// Why a frame is not a valid command or reply; small and `Copy`, as it is returned on the tick
/// path.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    /// The data length is not what the protocol uses (8 for commands, 6..=8 for replies).
    #[error("MIT frame has {len} data bytes")]
    WrongLength {
        /// The frame's data length.
        len: u8,
    },
    /// The frame is addressed to another id than expected.
    #[error("MIT frame has CAN id {id:#x}, not the expected one")]
    WrongId {
        /// The frame's id.
        id: u32,
    },
    /// Extended-id or remote frame: the protocol uses standard data frames only.
    #[error("MIT frame is extended or remote, not a standard data frame")]
    NotStandard,
    /// The frame is one of the reserved all-ones control patterns, not a command.
    #[error("MIT frame is a special (control) frame, not a command")]
    SpecialFrame,
}

/// The control frames of the firmware (`FF FF FF FF FF FF FF xx`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Special {
    /// `… FC`: enter motor mode (start obeying commands).
    EnterMotorMode,
    /// `… FD`: exit motor mode (coast).
    ExitMotorMode,
    /// `… FE`: take the current position as zero.
    SetZero,
}

impl Special {
    fn last_byte(self) -> u8 {
        match self {
            Special::EnterMotorMode => 0xFC,
            Special::ExitMotorMode => 0xFD,
            Special::SetZero => 0xFE,
        }
    }
}

/// Quantisation step of a field of `bits` bits spanning `range_width`: the largest error one
/// encode/decode round trip may introduce.
pub fn step(range_width: f64, bits: u32) -> f64 {
    range_width / f64::from(max_uint(bits))
}

fn max_uint(bits: u32) -> u32 {
    (1u32 << bits) - 1
}

/// `x` clamped to `[min, max]` and quantised to `bits` bits as the firmware expects:
/// `(x − min)·(2^bits − 1)/(max − min)`, truncated. NaN maps to 0 (callers reject it first).
pub fn float_to_uint(x: f64, min: f64, max: f64, bits: u32) -> u32 {
    let top = max_uint(bits);
    let x = x.clamp(min, max);
    let u = (x - min) * f64::from(top) / (max - min);
    // `as` truncates towards zero and saturates; the `min` guards against rounding above the top.
    (u as u32).min(top)
}

/// The value a `bits`-bit field `u` stands for in `[min, max]` (the firmware's inverse).
pub fn uint_to_float(u: u32, min: f64, max: f64, bits: u32) -> f64 {
    f64::from(u.min(max_uint(bits))) * (max - min) / f64::from(max_uint(bits)) + min
}

/// True for the reserved patterns `FF FF FF FF FF FF FF {FC,FD,FE,FF}`: the three control frames
/// and all-ones, which the encoder also keeps clear of so that no future firmware code in that
/// corner can be hit by a command.
pub fn is_reserved_pattern(data: &[u8; 8]) -> bool {
    data[..7].iter().all(|&b| b == 0xFF) && data[7] >= 0xFC
}

fn finite(x: f64, field: Field) -> Result<f64, EncodeError> {
    if x.is_finite() {
        Ok(x)
    } else {
        Err(EncodeError::NonFinite { field })
    }
}

/// Encodes `cmd` for motor `motor_id` as an 8-byte command frame.
///
/// Rejects NaN and ±∞ (naming the field) and ids beyond 11 bits; clamps every other value to its
/// range, because the firmware does not and an out-of-range value would wrap. Packs
/// `p:16 | v:12 | kp:12 | kd:12 | t:12`, most significant bit first.
///
/// When every field saturates the packing would produce `FF…FF` and a torque field of
/// `0xFFC..=0xFFF` would turn the command into a special frame (enter/exit motor mode, set zero):
/// the driver would silently re-zero or drop out of motor mode instead of obeying. The torque
/// field is then lowered to `0xFFB`, the fewest steps that leave the reserved patterns. Torque is
/// the field to give way because it is the only one whose low byte is byte 7, a change of at most
/// four steps (≈ 0.035 N·m on an AK80-9) towards less torque, the safe direction; position, gains
/// and velocity stay exactly as commanded.
///
/// allocates: no, blocks: no.
pub fn encode_command(
    motor_id: u16,
    cmd: &MitCommand,
    r: &MitRanges,
) -> Result<CanFrame, EncodeError> {
    if motor_id > 0x7FF {
        return Err(EncodeError::IdOutOfRange { id: motor_id });
    }
    let p = finite(cmd.position_rad, Field::Position)?;
    let v = finite(cmd.velocity_rad_s, Field::Velocity)?;
    let kp = finite(cmd.kp_nm_per_rad, Field::Kp)?;
    let kd = finite(cmd.kd_nm_s_per_rad, Field::Kd)?;
    let t = finite(cmd.torque_nm, Field::Torque)?;

    let p = float_to_uint(p, -r.position_max_rad, r.position_max_rad, POSITION_BITS);
    let v = float_to_uint(v, -r.velocity_max_rad_s, r.velocity_max_rad_s, FIELD_BITS);
    let kp = float_to_uint(kp, 0.0, r.kp_max, FIELD_BITS);
    let kd = float_to_uint(kd, 0.0, r.kd_max, FIELD_BITS);
    let mut t = float_to_uint(t, -r.torque_max_nm, r.torque_max_nm, FIELD_BITS);

    let top = max_uint(FIELD_BITS);
    if p == max_uint(POSITION_BITS) && v == top && kp == top && kd == top {
        t = t.min(TORQUE_GUARD_MAX);
    }

    let data = [
        (p >> 8) as u8,
        p as u8,
        (v >> 4) as u8,
        (((v & 0xF) << 4) | (kp >> 8)) as u8,
        kp as u8,
        (kd >> 4) as u8,
        (((kd & 0xF) << 4) | (t >> 8)) as u8,
        t as u8,
    ];
    debug_assert!(!is_reserved_pattern(&data));
    Ok(data_frame(u32::from(motor_id), 8, data))
}

fn data_frame(id: u32, len: u8, data: [u8; 8]) -> CanFrame {
    CanFrame {
        id,
        len,
        data,
        extended: false,
        rtr: false,
    }
}

/// Decodes a command frame addressed to `expected_motor_id` (the simulator's driver side).
///
/// Rejects extended or remote frames, other ids, lengths other than 8, and the reserved
/// patterns (use [`parse_special`] for those). allocates: no, blocks: no.
pub fn decode_command(
    frame: &CanFrame,
    expected_motor_id: u16,
    r: &MitRanges,
) -> Result<MitCommand, DecodeError> {
    if frame.extended || frame.rtr {
        return Err(DecodeError::NotStandard);
    }
    if frame.id != u32::from(expected_motor_id) {
        return Err(DecodeError::WrongId { id: frame.id });
    }
    if frame.len != 8 {
        return Err(DecodeError::WrongLength { len: frame.len });
    }
    let d = &frame.data;
    if is_reserved_pattern(d) {
        return Err(DecodeError::SpecialFrame);
    }
    let b = |i: usize| u32::from(d[i]);
    let p = (b(0) << 8) | b(1);
    let v = (b(2) << 4) | (b(3) >> 4);
    let kp = ((b(3) & 0xF) << 8) | b(4);
    let kd = (b(5) << 4) | (b(6) >> 4);
    let t = ((b(6) & 0xF) << 8) | b(7);
    Ok(MitCommand {
        position_rad: uint_to_float(p, -r.position_max_rad, r.position_max_rad, POSITION_BITS),
        velocity_rad_s: uint_to_float(v, -r.velocity_max_rad_s, r.velocity_max_rad_s, FIELD_BITS),
        kp_nm_per_rad: uint_to_float(kp, 0.0, r.kp_max, FIELD_BITS),
        kd_nm_s_per_rad: uint_to_float(kd, 0.0, r.kd_max, FIELD_BITS),
        torque_nm: uint_to_float(t, -r.torque_max_nm, r.torque_max_nm, FIELD_BITS),
    })
}

/// The control frame `s` for motor `motor_id`.
///
/// # Panics
/// When `motor_id` exceeds 11 bits; validated configs never hold such an id, and silently
/// masking it would address another motor.
pub fn special_frame(motor_id: u16, s: Special) -> CanFrame {
    assert!(motor_id <= 0x7FF, "motor id {motor_id:#x} exceeds 11 bits");
    let mut data = [0xFF; 8];
    data[7] = s.last_byte();
    data_frame(u32::from(motor_id), 8, data)
}

/// The control frame `frame` carries, if it is one (whatever its id: the caller filters ids).
pub fn parse_special(frame: &CanFrame) -> Option<Special> {
    if frame.extended || frame.rtr || frame.len != 8 || frame.data[..7].iter().any(|&b| b != 0xFF) {
        return None;
    }
    [
        Special::EnterMotorMode,
        Special::ExitMotorMode,
        Special::SetZero,
    ]
    .into_iter()
    .find(|s| s.last_byte() == frame.data[7])
}

fn finite_or_zero(x: f64) -> f64 {
    if x.is_finite() { x } else { 0.0 }
}

/// Encodes a driver's reply to host id `host_id` (the simulator's driver side).
///
/// Byte 0 motor id, bytes 1-2 position (16 bits), byte 3 `v[11:4]`, byte 4 `v[3:0] t[11:8]`,
/// byte 5 `t[7:0]`, then up to two `vendor` bytes (CubeMars: temperature, error code) as `reply_bytes`
/// (clamped to 6..=8) allows. Values are clamped to the ranges, and non-finite ones encode as 0,
/// as a driver reports a sensor it cannot read rather than refusing to reply.
///
/// # Panics
/// When `host_id` exceeds 11 bits (validated configs never hold one).
///
/// allocates: no, blocks: no.
// The argument list mirrors the reply's wire layout field by field; a struct would only rename it.
#[allow(clippy::too_many_arguments)]
pub fn encode_reply(
    host_id: u16,
    motor_id: u8,
    position_rad: f64,
    velocity_rad_s: f64,
    torque_nm: f64,
    r: &MitRanges,
    reply_bytes: u8,
    vendor: [u8; 2],
) -> CanFrame {
    assert!(host_id <= 0x7FF, "host id {host_id:#x} exceeds 11 bits");
    let p = float_to_uint(
        finite_or_zero(position_rad),
        -r.position_max_rad,
        r.position_max_rad,
        POSITION_BITS,
    );
    let v = float_to_uint(
        finite_or_zero(velocity_rad_s),
        -r.velocity_max_rad_s,
        r.velocity_max_rad_s,
        FIELD_BITS,
    );
    let t = float_to_uint(
        finite_or_zero(torque_nm),
        -r.torque_max_nm,
        r.torque_max_nm,
        FIELD_BITS,
    );
    let len = reply_bytes.clamp(6, 8);
    let mut data = [
        motor_id,
        (p >> 8) as u8,
        p as u8,
        (v >> 4) as u8,
        (((v & 0xF) << 4) | (t >> 8)) as u8,
        t as u8,
        vendor[0],
        vendor[1],
    ];
    // Bytes beyond `len` must be zero (a `CanFrame` invariant).
    data[usize::from(len)..].fill(0);
    data_frame(u32::from(host_id), len, data)
}

/// Decodes a driver's reply sent to `host_id`.
///
/// Rejects extended or remote frames, other ids, and lengths outside 6..=8 (vendor bytes beyond
/// the sixth are ignored). allocates: no, blocks: no.
pub fn decode_reply(
    frame: &CanFrame,
    host_id: u16,
    r: &MitRanges,
) -> Result<MitReply, DecodeError> {
    if frame.extended || frame.rtr {
        return Err(DecodeError::NotStandard);
    }
    if frame.id != u32::from(host_id) {
        return Err(DecodeError::WrongId { id: frame.id });
    }
    if !(6..=8).contains(&frame.len) {
        return Err(DecodeError::WrongLength { len: frame.len });
    }
    let b = |i: usize| u32::from(frame.data[i]);
    let p = (b(1) << 8) | b(2);
    let v = (b(3) << 4) | (b(4) >> 4);
    let t = ((b(4) & 0xF) << 8) | b(5);
    Ok(MitReply {
        motor_id: frame.data[0],
        position_rad: uint_to_float(p, -r.position_max_rad, r.position_max_rad, POSITION_BITS),
        velocity_rad_s: uint_to_float(v, -r.velocity_max_rad_s, r.velocity_max_rad_s, FIELD_BITS),
        torque_nm: uint_to_float(t, -r.torque_max_nm, r.torque_max_nm, FIELD_BITS),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// AK80-9: P ±12.5 rad, V ±50 rad/s, T ±18 N·m, KP 0..500, KD 0..5.
    fn ak80_9() -> MitRanges {
        MitRanges {
            position_max_rad: 12.5,
            velocity_max_rad_s: 50.0,
            torque_max_nm: 18.0,
            kp_max: 500.0,
            kd_max: 5.0,
        }
    }

    fn cmd(p: f64, v: f64, kp: f64, kd: f64, t: f64) -> MitCommand {
        MitCommand {
            position_rad: p,
            velocity_rad_s: v,
            kp_nm_per_rad: kp,
            kd_nm_s_per_rad: kd,
            torque_nm: t,
        }
    }

    fn roundtrip(c: MitCommand) -> MitCommand {
        let r = ak80_9();
        decode_command(&encode_command(7, &c, &r).unwrap(), 7, &r).unwrap()
    }

    const EPS: f64 = 1e-9;

    #[test]
    fn ranges_come_from_the_motor_model() {
        let m = keel_robot::builtin_motor_models()
            .into_iter()
            .find(|m| m.name == "AK80-64")
            .unwrap();
        let r = MitRanges::from(&m);
        assert_eq!(
            r,
            MitRanges {
                position_max_rad: 12.5,
                velocity_max_rad_s: 8.0,
                torque_max_nm: 144.0,
                kp_max: 500.0,
                kd_max: 5.0,
            }
        );
    }

    #[test]
    fn zero_command_encodes_to_hand_computed_bytes() {
        // p: (0 + 12.5)·65535/25 = 32767.5 → 32767 = 0x7FFF
        // v: (0 + 50)·4095/100 = 2047.5 → 2047 = 0x7FF; kp = kd = 0;
        // t: (0 + 18)·4095/36 = 2047.5 → 0x7FF
        // bytes: 7F FF | 7F | F·0 | 00 | 00 | 0·7 | FF
        let f = encode_command(0x12, &cmd(0.0, 0.0, 0.0, 0.0, 0.0), &ak80_9()).unwrap();
        assert_eq!(f.id, 0x12);
        assert_eq!(f.len, 8);
        assert!(!f.extended && !f.rtr);
        assert_eq!(f.data, [0x7F, 0xFF, 0x7F, 0xF0, 0x00, 0x00, 0x07, 0xFF]);
    }

    #[test]
    fn mixed_command_encodes_to_hand_computed_bytes() {
        // p = +12.5 → 0xFFFF; v = −50 → 0x000; kp = 500 → 0xFFF;
        // kd = 2.5: 2.5·4095/5 = 2047.5 → 0x7FF; t = −18 → 0x000; t = −9 would be
        // 9·4095/36 = 1023.75 → 0x3FF, used below.
        let f = encode_command(1, &cmd(12.5, -50.0, 500.0, 2.5, -18.0), &ak80_9()).unwrap();
        assert_eq!(f.data, [0xFF, 0xFF, 0x00, 0x0F, 0xFF, 0x7F, 0xF0, 0x00]);
        let f = encode_command(1, &cmd(12.5, -50.0, 500.0, 2.5, -9.0), &ak80_9()).unwrap();
        assert_eq!(f.data, [0xFF, 0xFF, 0x00, 0x0F, 0xFF, 0x7F, 0xF3, 0xFF]);
    }

    #[test]
    fn quantisation_truncates_rather_than_rounds() {
        // 2047.5 must become 2047, and a value just below a step stays on the lower step.
        assert_eq!(float_to_uint(0.0, -50.0, 50.0, 12), 2047);
        let s = step(100.0, 12);
        assert_eq!(float_to_uint(-50.0 + 2.999 * s, -50.0, 50.0, 12), 2);
        assert_eq!(float_to_uint(50.0, -50.0, 50.0, 12), 4095);
        assert_eq!(float_to_uint(-50.0, -50.0, 50.0, 12), 0);
        assert!((uint_to_float(4095, -50.0, 50.0, 12) - 50.0).abs() < EPS);
        assert!((uint_to_float(0, -50.0, 50.0, 12) + 50.0).abs() < EPS);
        assert!((step(25.0, 16) - 25.0 / 65535.0).abs() < 1e-15);
    }

    #[test]
    fn encode_clamps_torque_to_motor_range() {
        let hi = roundtrip(cmd(0.0, 0.0, 0.0, 0.0, 1000.0));
        assert!((hi.torque_nm - 18.0).abs() < EPS, "{hi:?}");
        let lo = roundtrip(cmd(0.0, 0.0, 0.0, 0.0, -1000.0));
        assert!((lo.torque_nm + 18.0).abs() < EPS, "{lo:?}");
    }

    #[test]
    fn encode_clamps_position_velocity_and_gains_to_their_ranges() {
        let hi = roundtrip(cmd(100.0, 1e6, 1e9, 80.0, 0.0));
        assert!((hi.position_rad - 12.5).abs() < EPS, "{hi:?}");
        assert!((hi.velocity_rad_s - 50.0).abs() < EPS, "{hi:?}");
        assert!((hi.kp_nm_per_rad - 500.0).abs() < EPS, "{hi:?}");
        assert!((hi.kd_nm_s_per_rad - 5.0).abs() < EPS, "{hi:?}");
        // Gains have no negative half: a negative gain clamps to zero rather than wrapping to a
        // huge one.
        let lo = roundtrip(cmd(-100.0, -1e6, -3.0, -0.1, 0.0));
        assert!((lo.position_rad + 12.5).abs() < EPS, "{lo:?}");
        assert!((lo.velocity_rad_s + 50.0).abs() < EPS, "{lo:?}");
        assert_eq!(lo.kp_nm_per_rad, 0.0);
        assert_eq!(lo.kd_nm_s_per_rad, 0.0);
    }

    #[test]
    fn encode_rejects_nan_and_infinity_naming_the_field() {
        let fields = [
            Field::Position,
            Field::Velocity,
            Field::Kp,
            Field::Kd,
            Field::Torque,
        ];
        for (i, field) in fields.into_iter().enumerate() {
            for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
                let mut v = [0.0; 5];
                v[i] = bad;
                let c = cmd(v[0], v[1], v[2], v[3], v[4]);
                assert_eq!(
                    encode_command(1, &c, &ak80_9()),
                    Err(EncodeError::NonFinite { field }),
                    "{c:?}"
                );
            }
        }
    }

    #[test]
    fn encode_rejects_ids_beyond_eleven_bits() {
        assert_eq!(
            encode_command(0x800, &MitCommand::default(), &ak80_9()),
            Err(EncodeError::IdOutOfRange { id: 0x800 })
        );
        assert!(encode_command(0x7FF, &MitCommand::default(), &ak80_9()).is_ok());
    }

    #[test]
    fn fully_saturated_command_lowers_torque_just_off_the_special_patterns() {
        let r = ak80_9();
        let f = encode_command(1, &cmd(12.5, 50.0, 500.0, 5.0, 18.0), &r).unwrap();
        assert!(!is_reserved_pattern(&f.data), "{:02X?}", f.data);
        assert_eq!(f.data, [0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFB]);
        let back = decode_command(&f, 1, &r).unwrap();
        assert!((back.position_rad - 12.5).abs() < EPS);
        assert!((back.kp_nm_per_rad - 500.0).abs() < EPS);
        let s = step(36.0, 12);
        assert!((back.torque_nm - (18.0 - 4.0 * s)).abs() < EPS, "{back:?}");
    }

    #[test]
    fn every_torque_that_would_hit_a_special_pattern_becomes_0xffb() {
        let r = ak80_9();
        for t_field in 0xFFA..=0xFFF_u32 {
            // The middle of each torque step, so truncation lands on `t_field`.
            let t = uint_to_float(t_field, -18.0, 18.0, 12) + step(36.0, 12) / 2.0;
            let f = encode_command(1, &cmd(12.5, 50.0, 500.0, 5.0, t), &r).unwrap();
            assert!(!is_reserved_pattern(&f.data));
            assert_eq!(
                u32::from(f.data[7]),
                t_field.min(0xFFB) & 0xFF,
                "t field {t_field:#x}"
            );
        }
    }

    #[test]
    fn torque_is_not_lowered_when_any_other_field_is_below_max() {
        let r = ak80_9();
        // kd one step below its top: byte 6 is no longer FF, so full torque is safe.
        let kd = uint_to_float(0xFFE, 0.0, 5.0, 12) + step(5.0, 12) / 2.0;
        let f = encode_command(1, &cmd(12.5, 50.0, 500.0, kd, 18.0), &r).unwrap();
        assert_eq!(f.data, [0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xEF, 0xFF]);
    }

    #[test]
    fn decode_command_rejects_wrong_length_id_frame_kind_and_specials() {
        let r = ak80_9();
        let good = encode_command(5, &MitCommand::default(), &r).unwrap();
        assert!(decode_command(&good, 5, &r).is_ok());
        assert_eq!(
            decode_command(&good, 6, &r),
            Err(DecodeError::WrongId { id: 5 })
        );
        let short = CanFrame::new(5, &good.data[..7]).unwrap();
        assert_eq!(
            decode_command(&short, 5, &r),
            Err(DecodeError::WrongLength { len: 7 })
        );
        let mut ext = good;
        ext.extended = true;
        assert_eq!(decode_command(&ext, 5, &r), Err(DecodeError::NotStandard));
        let mut rtr = good;
        rtr.rtr = true;
        assert_eq!(decode_command(&rtr, 5, &r), Err(DecodeError::NotStandard));
        for s in [
            Special::EnterMotorMode,
            Special::ExitMotorMode,
            Special::SetZero,
        ] {
            assert_eq!(
                decode_command(&special_frame(5, s), 5, &r),
                Err(DecodeError::SpecialFrame)
            );
        }
        let all_ones = CanFrame::new(5, &[0xFF; 8]).unwrap();
        assert_eq!(
            decode_command(&all_ones, 5, &r),
            Err(DecodeError::SpecialFrame)
        );
    }

    #[test]
    fn special_frames_have_the_documented_bytes_and_parse_back() {
        let f = special_frame(3, Special::EnterMotorMode);
        assert_eq!((f.id, f.len), (3, 8));
        assert_eq!(f.data, [0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFC]);
        assert_eq!(special_frame(3, Special::ExitMotorMode).data[7], 0xFD);
        assert_eq!(special_frame(3, Special::SetZero).data[7], 0xFE);
        for s in [
            Special::EnterMotorMode,
            Special::ExitMotorMode,
            Special::SetZero,
        ] {
            assert_eq!(parse_special(&special_frame(9, s)), Some(s));
        }
    }

    #[test]
    fn parse_special_ignores_commands_all_ones_and_short_frames() {
        let r = ak80_9();
        let c = encode_command(3, &cmd(12.5, 50.0, 500.0, 5.0, 18.0), &r).unwrap();
        assert_eq!(parse_special(&c), None);
        assert_eq!(parse_special(&CanFrame::new(3, &[0xFF; 8]).unwrap()), None);
        let mut short = [0xFF; 7];
        short[6] = 0xFC;
        assert_eq!(parse_special(&CanFrame::new(3, &short).unwrap()), None);
        let mut ext = special_frame(3, Special::SetZero);
        ext.extended = true;
        assert_eq!(parse_special(&ext), None);
    }

    #[test]
    fn zero_reply_encodes_to_hand_computed_bytes() {
        // p = 0 → 0x7FFF; v = 0 → 0x7FF; t = 0 → 0x7FF:
        // 03 | 7F FF | 7F | F·7 | FF | vendor
        let f = encode_reply(0, 3, 0.0, 0.0, 0.0, &ak80_9(), 8, [40, 0]);
        assert_eq!((f.id, f.len), (0, 8));
        assert_eq!(f.data, [0x03, 0x7F, 0xFF, 0x7F, 0xF7, 0xFF, 40, 0]);
    }

    #[test]
    fn six_byte_reply_drops_the_vendor_bytes() {
        let f = encode_reply(0, 3, 0.0, 0.0, 0.0, &ak80_9(), 6, [40, 7]);
        assert_eq!(f.len, 6);
        assert_eq!(f.data[6..], [0, 0]);
        let f = encode_reply(0, 3, 0.0, 0.0, 0.0, &ak80_9(), 7, [40, 7]);
        assert_eq!((f.len, f.data[6], f.data[7]), (7, 40, 0));
    }

    #[test]
    fn reply_clamps_and_encodes_non_finite_as_zero() {
        let r = ak80_9();
        let f = encode_reply(0, 1, 99.0, -1e9, f64::NAN, &r, 8, [0, 0]);
        let d = decode_reply(&f, 0, &r).unwrap();
        assert!((d.position_rad - 12.5).abs() < EPS, "{d:?}");
        assert!((d.velocity_rad_s + 50.0).abs() < EPS, "{d:?}");
        assert!(d.torque_nm.abs() <= step(36.0, 12), "{d:?}");
        let f = encode_reply(0, 1, f64::INFINITY, f64::NEG_INFINITY, 1e9, &r, 8, [0, 0]);
        let d = decode_reply(&f, 0, &r).unwrap();
        assert!(d.position_rad.abs() <= step(25.0, 16), "{d:?}");
        assert!(d.velocity_rad_s.abs() <= step(100.0, 12), "{d:?}");
        assert!((d.torque_nm - 18.0).abs() < EPS, "{d:?}");
    }

    #[test]
    fn decode_reply_rejects_wrong_length_id_and_frame_kind() {
        let r = ak80_9();
        let good = encode_reply(0, 2, 0.1, 0.2, 0.3, &r, 8, [0, 0]);
        assert_eq!(decode_reply(&good, 0, &r).unwrap().motor_id, 2);
        assert_eq!(
            decode_reply(&good, 1, &r),
            Err(DecodeError::WrongId { id: 0 })
        );
        for len in [0u8, 5] {
            let f = CanFrame::new(0, &good.data[..usize::from(len)]).unwrap();
            assert_eq!(
                decode_reply(&f, 0, &r),
                Err(DecodeError::WrongLength { len })
            );
        }
        let mut nine = good;
        nine.len = 9;
        assert_eq!(
            decode_reply(&nine, 0, &r),
            Err(DecodeError::WrongLength { len: 9 })
        );
        for len in 6..=8u8 {
            let f = CanFrame::new(0, &good.data[..usize::from(len)]).unwrap();
            assert!(decode_reply(&f, 0, &r).is_ok(), "len {len}");
        }
        let mut ext = good;
        ext.extended = true;
        assert_eq!(decode_reply(&ext, 0, &r), Err(DecodeError::NotStandard));
        let mut rtr = good;
        rtr.rtr = true;
        assert_eq!(decode_reply(&rtr, 0, &r), Err(DecodeError::NotStandard));
    }

    /// A value of the symmetric range ±`max`, often exactly at an end or beyond it, since the
    /// ends are where clamping and the reserved patterns live.
    fn around(max: f64) -> impl Strategy<Value = f64> {
        prop_oneof![
            2 => Just(max),
            1 => Just(-max),
            3 => -max..=max,
            1 => -10.0 * max..=10.0 * max,
        ]
    }

    fn gain(max: f64) -> impl Strategy<Value = f64> {
        prop_oneof![
            2 => Just(max),
            1 => Just(0.0),
            3 => 0.0..=max,
            1 => -max..=10.0 * max,
        ]
    }

    fn any_command() -> impl Strategy<Value = MitCommand> {
        (
            around(12.5),
            around(50.0),
            gain(500.0),
            gain(5.0),
            around(18.0),
        )
            .prop_map(|(p, v, kp, kd, t)| cmd(p, v, kp, kd, t))
    }

    /// Truncation makes the decoded value the largest step ≤ the input: never above it, less
    /// than one step below.
    fn within_one_step_below(decoded: f64, x: f64, s: f64) -> bool {
        decoded <= x + EPS && decoded > x - s - EPS
    }

    proptest! {
        #[test]
        fn no_encoded_command_is_ever_a_special_pattern(c in any_command(), id in 1u16..=0x7FF) {
            let f = encode_command(id, &c, &ak80_9()).unwrap();
            prop_assert!(!is_reserved_pattern(&f.data), "{:?} → {:02X?}", c, f.data);
            prop_assert_eq!(parse_special(&f), None);
        }

        #[test]
        fn command_round_trip_is_within_one_quantisation_step(
            p in -12.5..=12.5f64,
            v in -50.0..=50.0f64,
            kp in 0.0..=500.0f64,
            kd in 0.0..=5.0f64,
            t in -18.0..=18.0f64,
        ) {
            let c = cmd(p, v, kp, kd, t);
            let d = roundtrip(c);
            prop_assert!(within_one_step_below(d.position_rad, p, step(25.0, 16)), "{:?} → {:?}", c, d);
            prop_assert!(within_one_step_below(d.velocity_rad_s, v, step(100.0, 12)), "{:?} → {:?}", c, d);
            prop_assert!(within_one_step_below(d.kp_nm_per_rad, kp, step(500.0, 12)), "{:?} → {:?}", c, d);
            prop_assert!(within_one_step_below(d.kd_nm_s_per_rad, kd, step(5.0, 12)), "{:?} → {:?}", c, d);
            // The special-pattern guard may take up to four more steps off a saturated torque.
            let saturated = (d.position_rad - 12.5).abs() < EPS
                && (d.velocity_rad_s - 50.0).abs() < EPS
                && (d.kp_nm_per_rad - 500.0).abs() < EPS
                && (d.kd_nm_s_per_rad - 5.0).abs() < EPS;
            let ts = if saturated { 5.0 } else { 1.0 } * step(36.0, 12);
            prop_assert!(within_one_step_below(d.torque_nm, t, ts), "{:?} → {:?}", c, d);
        }

        #[test]
        fn out_of_range_commands_decode_to_the_range_ends(c in any_command()) {
            let d = roundtrip(c);
            prop_assert!(d.position_rad.abs() <= 12.5 + EPS);
            prop_assert!(d.velocity_rad_s.abs() <= 50.0 + EPS);
            prop_assert!((-EPS..=500.0 + EPS).contains(&d.kp_nm_per_rad));
            prop_assert!((-EPS..=5.0 + EPS).contains(&d.kd_nm_s_per_rad));
            prop_assert!(d.torque_nm.abs() <= 18.0 + EPS);
            if c.position_rad >= 12.5 { prop_assert!((d.position_rad - 12.5).abs() < EPS); }
            if c.position_rad <= -12.5 { prop_assert!((d.position_rad + 12.5).abs() < EPS); }
            if c.kp_nm_per_rad <= 0.0 { prop_assert_eq!(d.kp_nm_per_rad, 0.0); }
            if c.torque_nm <= -18.0 { prop_assert!((d.torque_nm + 18.0).abs() < EPS); }
        }

        #[test]
        fn reply_round_trip_is_within_one_quantisation_step(
            id in any::<u8>(),
            p in -12.5..=12.5f64,
            v in -50.0..=50.0f64,
            t in -18.0..=18.0f64,
            len in 6u8..=8,
        ) {
            let r = ak80_9();
            let d = decode_reply(&encode_reply(0x10, id, p, v, t, &r, len, [1, 2]), 0x10, &r).unwrap();
            prop_assert_eq!(d.motor_id, id);
            prop_assert!(within_one_step_below(d.position_rad, p, step(25.0, 16)), "{:?}", d);
            prop_assert!(within_one_step_below(d.velocity_rad_s, v, step(100.0, 12)), "{:?}", d);
            prop_assert!(within_one_step_below(d.torque_nm, t, step(36.0, 12)), "{:?}", d);
        }
    }
}
