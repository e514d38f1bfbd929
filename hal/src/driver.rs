//! An emulated MIT-mode joint driver: what the firmware of one motor does with the frames it
//! receives (the plant plays every driver of the robot with it; the hal's tests put it behind a
//! fake bus). Motor space throughout; see [`crate::motor_map`] for the joint side.
//!
//! What the firmware does, and so what this does:
//! - it replies to every frame addressed to it, special frames included, with its position,
//!   velocity and torque ([`crate::mit::encode_reply`]); frames for other ids and malformed ones
//!   get no reply;
//! - commands act only in motor mode ("enter motor mode" switches it on, "exit motor mode" off,
//!   dropping the command); "set zero" makes the current position read 0 from then on, and
//!   position set points are taken relative to that zero;
//! - with no frame for its timeout (about 25 ms) it zeroes kp, kd and τ: the joint goes limp, not
//!   damped, until the next command.

use crate::frame::CanFrame;
use crate::mit::{self, MitCommand, MitRanges, Special};
use crate::motor_map::{JointReading, MotorSlot};

/// The firmware's command timeout, s: about 25 ms on the MIT-mode firmwares.
pub const DEFAULT_TIMEOUT_S: f64 = 0.025;

/// What a frame was, for a driver that took it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FrameKind {
    /// A command, as decoded (the driver's own frame: positions relative to its zero).
    Command(MitCommand),
    /// A control frame.
    Special(Special),
}

/// A frame a driver took, and its reply.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Handled {
    /// What arrived.
    pub kind: FrameKind,
    /// The reply to put on the bus.
    pub reply: CanFrame,
}

/// Whether a driver is applying a command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DriverMode {
    /// Out of motor mode, or in it without a command yet: no torque.
    Idle,
    /// Applying its last command.
    Active,
    /// Its timeout ran out after a command: kp, kd and τ zeroed until the next one.
    TimedOut,
}

/// One emulated driver. allocates: never.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EmulatedDriver {
    can_id: u16,
    host_id: u16,
    ranges: MitRanges,
    reply_bytes: u8,
    timeout_s: f64,
    motor_mode: bool,
    /// Shaft angle that reads as zero (moved by "set zero"), rad.
    zero_rad: f64,
    /// The command held, in the driver's frame.
    command: Option<MitCommand>,
    timed_out: bool,
    since_frame_s: f64,
    /// The shaft's state, from the physics.
    shaft: JointReading,
}

impl EmulatedDriver {
    /// The driver of the motor in `slot`, out of motor mode, with the given timeout (s).
    pub fn new(slot: &MotorSlot, timeout_s: f64) -> Self {
        Self {
            can_id: slot.can_id,
            host_id: slot.host_id,
            ranges: slot.ranges,
            reply_bytes: slot.reply_bytes,
            timeout_s,
            motor_mode: false,
            zero_rad: 0.0,
            command: None,
            timed_out: false,
            since_frame_s: 0.0,
            shaft: JointReading::default(),
        }
    }

    /// Takes the shaft's current position, velocity and torque (what the next replies report).
    /// allocates: no, blocks: no.
    pub fn set_shaft(&mut self, shaft: JointReading) {
        self.shaft = shaft;
    }

    /// Handles one frame from the bus: `None` when it is not for this driver or malformed (no
    /// reply), else what it was and the reply. allocates: no, blocks: no.
    pub fn on_frame(&mut self, frame: &CanFrame) -> Option<Handled> {
        if frame.extended || frame.rtr || frame.id != u32::from(self.can_id) {
            return None;
        }
        let kind = if let Some(s) = mit::parse_special(frame) {
            match s {
                Special::EnterMotorMode => self.motor_mode = true,
                Special::ExitMotorMode => {
                    self.motor_mode = false;
                    self.command = None;
                }
                Special::SetZero => self.zero_rad = self.shaft.position_rad,
            }
            FrameKind::Special(s)
        } else {
            let c = mit::decode_command(frame, self.can_id, &self.ranges).ok()?;
            if self.motor_mode {
                self.command = Some(c);
                self.timed_out = false;
            }
            FrameKind::Command(c)
        };
        self.since_frame_s = 0.0;
        Some(Handled {
            kind,
            reply: self.reply(),
        })
    }

    /// Lets `dt_s` (s) pass on the driver's own clock: its timeout runs. allocates: no,
    /// blocks: no.
    pub fn advance(&mut self, dt_s: f64) {
        self.since_frame_s += dt_s;
        if self.command.is_some() && self.since_frame_s >= self.timeout_s {
            self.timed_out = true;
        }
    }

    /// What the driver is doing.
    pub fn mode(&self) -> DriverMode {
        match (self.motor_mode, self.command, self.timed_out) {
            (true, Some(_), false) => DriverMode::Active,
            (true, Some(_), true) => DriverMode::TimedOut,
            _ => DriverMode::Idle,
        }
    }

    /// The command in force, as set points on the shaft (`None`: no torque at all).
    /// allocates: no, blocks: no.
    pub fn shaft_command(&self) -> Option<MitCommand> {
        match self.mode() {
            DriverMode::Active => self.command.map(|c| self.to_shaft(&c)),
            _ => None,
        }
    }

    /// A command in the driver's frame as set points on the shaft.
    pub fn to_shaft(&self, c: &MitCommand) -> MitCommand {
        MitCommand {
            position_rad: c.position_rad + self.zero_rad,
            ..*c
        }
    }

    /// The motor's CAN id.
    pub fn can_id(&self) -> u16 {
        self.can_id
    }

    /// The shaft state the replies report.
    pub fn shaft(&self) -> JointReading {
        self.shaft
    }

    /// Whether the driver is in motor mode.
    pub fn motor_mode(&self) -> bool {
        self.motor_mode
    }

    fn reply(&self) -> CanFrame {
        mit::encode_reply(
            self.host_id,
            // Motor ids are one byte in replies; the robot description enforces it.
            self.can_id as u8,
            self.shaft.position_rad - self.zero_rad,
            self.shaft.velocity_rad_s,
            self.shaft.torque_nm,
            &self.ranges,
            self.reply_bytes,
            [40, 0], // 40 °C, no error
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::motor_map::MotorMap;
    use keel_robot::RobotConfig;

    fn driver() -> (EmulatedDriver, MotorSlot) {
        let r = RobotConfig::reference();
        let slot = *MotorMap::new(&r).slot(3);
        (EmulatedDriver::new(&slot, DEFAULT_TIMEOUT_S), slot)
    }

    fn command(slot: &MotorSlot, p: f64) -> CanFrame {
        let c = MitCommand {
            position_rad: p,
            velocity_rad_s: 0.0,
            kp_nm_per_rad: 50.0,
            kd_nm_s_per_rad: 1.0,
            torque_nm: 2.0,
        };
        mit::encode_command(slot.can_id, &c, &slot.ranges).unwrap()
    }

    fn replied_position(slot: &MotorSlot, h: &Handled) -> f64 {
        mit::decode_reply(&h.reply, slot.host_id, &slot.ranges)
            .unwrap()
            .position_rad
    }

    #[test]
    fn commands_act_only_in_motor_mode_and_every_frame_is_answered() {
        let (mut d, slot) = driver();
        let h = d
            .on_frame(&command(&slot, 0.5))
            .expect("a command is answered");
        assert!(matches!(h.kind, FrameKind::Command(_)));
        assert_eq!(d.mode(), DriverMode::Idle, "not in motor mode yet");
        assert_eq!(d.shaft_command(), None);
        let h = d
            .on_frame(&mit::special_frame(slot.can_id, Special::EnterMotorMode))
            .expect("a special frame is answered too");
        assert_eq!(h.kind, FrameKind::Special(Special::EnterMotorMode));
        d.on_frame(&command(&slot, 0.5)).unwrap();
        assert_eq!(d.mode(), DriverMode::Active);
        let c = d.shaft_command().unwrap();
        assert!((c.position_rad - 0.5).abs() < 1e-3 && c.kp_nm_per_rad > 49.0);
        d.on_frame(&mit::special_frame(slot.can_id, Special::ExitMotorMode))
            .unwrap();
        assert_eq!(d.shaft_command(), None, "exit motor mode drops the command");
    }

    #[test]
    fn frames_for_other_ids_and_malformed_frames_get_no_reply() {
        let (mut d, slot) = driver();
        let other = mit::special_frame(slot.can_id + 1, Special::EnterMotorMode);
        assert_eq!(d.on_frame(&other), None);
        let short = CanFrame::new(slot.can_id, &[1, 2, 3]).unwrap();
        assert_eq!(d.on_frame(&short), None);
        assert!(!d.motor_mode());
    }

    #[test]
    fn the_timeout_makes_it_limp_and_the_next_command_restores_it() {
        let (mut d, slot) = driver();
        d.on_frame(&mit::special_frame(slot.can_id, Special::EnterMotorMode));
        d.on_frame(&command(&slot, 0.1)).unwrap();
        for _ in 0..24 {
            d.advance(0.001);
        }
        assert_eq!(d.mode(), DriverMode::Active, "24 ms without a frame");
        d.advance(0.001);
        assert_eq!(d.mode(), DriverMode::TimedOut, "25 ms: limp");
        assert_eq!(d.shaft_command(), None);
        d.on_frame(&command(&slot, 0.1)).unwrap();
        assert_eq!(d.mode(), DriverMode::Active);
    }

    #[test]
    fn a_special_frame_restarts_the_timeout_but_keeps_the_command() {
        let (mut d, slot) = driver();
        d.on_frame(&mit::special_frame(slot.can_id, Special::EnterMotorMode));
        d.on_frame(&command(&slot, 0.1)).unwrap();
        d.advance(0.020);
        d.on_frame(&mit::special_frame(slot.can_id, Special::EnterMotorMode));
        d.advance(0.020);
        assert_eq!(d.mode(), DriverMode::Active, "restarted 20 ms ago");
    }

    #[test]
    fn set_zero_makes_the_current_position_read_zero_and_moves_set_points_with_it() {
        let (mut d, slot) = driver();
        d.set_shaft(JointReading {
            position_rad: 1.2,
            ..Default::default()
        });
        let before = d
            .on_frame(&mit::special_frame(slot.can_id, Special::EnterMotorMode))
            .unwrap();
        assert!((replied_position(&slot, &before) - 1.2).abs() < 1e-3);
        let after = d
            .on_frame(&mit::special_frame(slot.can_id, Special::SetZero))
            .unwrap();
        assert!(replied_position(&slot, &after).abs() < 1e-3);
        d.on_frame(&command(&slot, 0.0)).unwrap();
        let c = d.shaft_command().unwrap();
        assert!(
            (c.position_rad - 1.2).abs() < 1e-3,
            "a set point of 0 is the new zero on the shaft: {c:?}"
        );
    }
}
