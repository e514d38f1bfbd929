//! Safety limits the hal enforces whatever the controller sends: positions clamped to the joint
//! limits, gains and velocities to the motor's ranges, and the torque the whole MIT law
//! `kp·(p − q) + kd·(v − q̇) + τ` would produce at the measured state kept within the smaller
//! of motor range and cap. A joint measured beyond its limits gets damping, never stiffness.
//! A non-finite command is rejected here; the cycle makes it a fault of the whole command set.

use ipc_types::{JointCommand, JointState};
use keel_robot::Joint;

/// One joint's limits in joint space, precomputed at start.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointLimits {
    /// Position range, rad.
    pub position_min_rad: f64,
    /// Position range, rad.
    pub position_max_rad: f64,
    /// Velocity magnitude limit (motor range), rad/s.
    pub velocity_max_rad_s: f64,
    /// Torque magnitude limit: min(cap, motor range), N·m.
    pub torque_max_nm: f64,
    /// Largest kp, N·m/rad.
    pub kp_max: f64,
    /// Largest kd, N·m·s/rad.
    pub kd_max: f64,
    /// Whether the torque limit holds for the whole MIT law at the measured state (`[hal]
    /// torque_cap = "whole_law"`), or for the feed-forward term alone (`"feed_forward"`).
    pub whole_law: bool,
}

impl JointLimits {
    /// The limits of a configured joint.
    pub fn of(joint: &Joint) -> Self {
        Self {
            position_min_rad: joint.position_min_rad,
            position_max_rad: joint.position_max_rad,
            velocity_max_rad_s: joint.motor.velocity_max_rad_s,
            torque_max_nm: joint.torque_limit_nm(),
            kp_max: joint.motor.kp_max_nm_per_rad,
            kd_max: joint.motor.kd_max_nm_s_per_rad,
            whole_law: true,
        }
    }
}

/// Outcome of [`limit_command`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Limited {
    /// Within limits, passed unchanged.
    Clean(JointCommand),
    /// At least one field was clamped, or the set points were pulled in so that the predicted
    /// torque stays within the cap.
    Clamped(JointCommand),
    /// The joint is measured beyond its position limits: the command when its torque points
    /// back inside, else damping.
    BeyondLimits(JointCommand),
    /// A field was NaN or infinite.
    NonFinite,
}

/// Whether every field of `cmd` is finite.
pub fn finite(cmd: &JointCommand) -> bool {
    [
        cmd.position_rad,
        cmd.velocity_rad_s,
        cmd.kp_nm_per_rad,
        cmd.kd_nm_s_per_rad,
        cmd.torque_ff_nm,
    ]
    .iter()
    .all(|v| v.is_finite())
}

/// The torque the MIT law `kp·(p − q) + kd·(v − q̇) + τ` produces at position `q_rad` and
/// velocity `qd_rad_s`, N·m.
pub fn predicted_torque_nm(cmd: &JointCommand, q_rad: f64, qd_rad_s: f64) -> f64 {
    cmd.kp_nm_per_rad * (cmd.position_rad - q_rad)
        + cmd.kd_nm_s_per_rad * (cmd.velocity_rad_s - qd_rad_s)
        + cmd.torque_ff_nm
}

/// Applies the joint's limits to a command, given the joint's last measured state. Each field
/// is clamped to its range; then, when the law would produce more than the torque limit at the
/// measured state, the position and velocity set points are pulled towards the measured ones and
/// the feed-forward scaled, all by the one factor that puts the predicted torque on the limit
/// (stiffness and damping stay as commanded, so the joint still resists motion). A joint
/// measured beyond its position limits keeps a command whose torque points back inside and gets
/// [`damping`] (kd = `damping_kd`) for one that would push it further out: never more stiffness
/// outwards. The limit holds
/// at the measured state; between two cycles (1 ms) the joint moves little. allocates: no,
/// blocks: no.
pub fn limit_command(
    cmd: &JointCommand,
    lim: &JointLimits,
    measured: &JointState,
    damping_kd: f64,
) -> Limited {
    if !finite(cmd) {
        return Limited::NonFinite;
    }
    let q = measured.position_rad;
    // The way out of the limits the joint is (+1 above, −1 below, 0 within).
    let way_out = if q > lim.position_max_rad {
        1.0
    } else if q < lim.position_min_rad {
        -1.0
    } else {
        0.0
    };
    let damp = || Limited::BeyondLimits(damping(damping_kd.min(lim.kd_max), q));
    let mut out = JointCommand {
        position_rad: cmd
            .position_rad
            .clamp(lim.position_min_rad, lim.position_max_rad),
        velocity_rad_s: cmd
            .velocity_rad_s
            .clamp(-lim.velocity_max_rad_s, lim.velocity_max_rad_s),
        kp_nm_per_rad: cmd.kp_nm_per_rad.clamp(0.0, lim.kp_max),
        kd_nm_s_per_rad: cmd.kd_nm_s_per_rad.clamp(0.0, lim.kd_max),
        torque_ff_nm: cmd
            .torque_ff_nm
            .clamp(-lim.torque_max_nm, lim.torque_max_nm),
    };
    // A non-finite reading (never fed here by the hal) would make the scaling meaningless.
    let qd = if measured.velocity_rad_s.is_finite() {
        measured.velocity_rad_s
    } else {
        0.0
    };
    let tau = predicted_torque_nm(&out, q, qd);
    if lim.whole_law && tau.abs() > lim.torque_max_nm {
        let s = lim.torque_max_nm / tau.abs();
        out.position_rad = q + s * (out.position_rad - q);
        out.velocity_rad_s = qd + s * (out.velocity_rad_s - qd);
        out.torque_ff_nm *= s;
    }
    if way_out != 0.0 {
        // A torque back inside passes, one further out is replaced by damping. (Damping every
        // joint beyond a limit would make a straight stance knee a hair past 0 rad limp, and
        // the simulated plant's stance legs follow the CoM by inverse kinematics far past
        // their limits in a hard recovery the controller still wins.)
        if predicted_torque_nm(&out, q, qd) * way_out > 0.0 {
            return damp();
        }
        return Limited::BeyondLimits(out);
    }
    if out == *cmd {
        Limited::Clean(out)
    } else {
        Limited::Clamped(out)
    }
}

/// The damping command: kp = 0, kd = `kd`, τ = 0, v = 0 (position is irrelevant with kp = 0;
/// `hold_position_rad` keeps the frame meaningful to a reader).
pub fn damping(kd: f64, hold_position_rad: f64) -> JointCommand {
    JointCommand {
        position_rad: hold_position_rad,
        velocity_rad_s: 0.0,
        kp_nm_per_rad: 0.0,
        kd_nm_s_per_rad: kd,
        torque_ff_nm: 0.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lim() -> JointLimits {
        JointLimits {
            position_min_rad: -0.5,
            position_max_rad: 0.8,
            velocity_max_rad_s: 8.0,
            torque_max_nm: 60.0,
            kp_max: 500.0,
            kd_max: 5.0,
            whole_law: true,
        }
    }

    const KD: f64 = 2.0;

    fn at(q: f64) -> JointState {
        JointState {
            position_rad: q,
            ..Default::default()
        }
    }

    fn cmd(p: f64, t: f64) -> JointCommand {
        JointCommand {
            position_rad: p,
            velocity_rad_s: 0.0,
            kp_nm_per_rad: 10.0,
            kd_nm_s_per_rad: 1.0,
            torque_ff_nm: t,
        }
    }

    #[test]
    fn command_within_limits_passes_unchanged() {
        assert_eq!(
            limit_command(&cmd(0.1, 5.0), &lim(), &at(0.1), KD),
            Limited::Clean(cmd(0.1, 5.0))
        );
    }

    #[test]
    fn position_is_clamped_to_joint_limits() {
        let Limited::Clamped(c) = limit_command(&cmd(2.0, 0.0), &lim(), &at(0.79), KD) else {
            panic!()
        };
        assert_eq!(c.position_rad, 0.8);
        let Limited::Clamped(c) = limit_command(&cmd(-2.0, 0.0), &lim(), &at(-0.49), KD) else {
            panic!()
        };
        assert_eq!(c.position_rad, -0.5);
    }

    #[test]
    fn torque_is_clamped_to_the_smaller_of_cap_and_motor_range() {
        let Limited::Clamped(c) = limit_command(&cmd(0.0, -100.0), &lim(), &at(0.0), KD) else {
            panic!()
        };
        assert_eq!(c.torque_ff_nm, -60.0);
        let r = keel_robot::RobotConfig::reference();
        let knee = r.joints.iter().find(|j| j.name == "left_knee").unwrap();
        assert_eq!(JointLimits::of(knee).torque_max_nm, 140.0); // cap 140 < AK80-64's 144
        let yaw = r.joints.iter().find(|j| j.name == "left_hip_yaw").unwrap();
        assert_eq!(JointLimits::of(yaw).torque_max_nm, 18.0);
    }

    #[test]
    fn negative_gains_are_clamped_to_zero() {
        let mut c = cmd(0.0, 0.0);
        c.kp_nm_per_rad = -3.0;
        c.kd_nm_s_per_rad = 99.0;
        let Limited::Clamped(o) = limit_command(&c, &lim(), &at(0.0), KD) else {
            panic!()
        };
        assert_eq!((o.kp_nm_per_rad, o.kd_nm_s_per_rad), (0.0, 5.0));
    }

    #[test]
    fn non_finite_command_counts_as_missing() {
        assert_eq!(
            limit_command(&cmd(f64::NAN, 0.0), &lim(), &at(0.0), KD),
            Limited::NonFinite
        );
        assert_eq!(
            limit_command(&cmd(0.0, f64::INFINITY), &lim(), &at(0.0), KD),
            Limited::NonFinite
        );
    }

    #[test]
    fn the_torque_of_the_whole_law_is_capped_at_the_measured_state() {
        // kp 500 N·m/rad × 0.5 rad error alone is 250 N·m against a 60 N·m limit.
        let mut c = cmd(0.6, 0.0);
        c.kp_nm_per_rad = 500.0;
        let m = JointState {
            position_rad: 0.1,
            velocity_rad_s: -2.0,
            ..Default::default()
        };
        let uncapped = predicted_torque_nm(&c, m.position_rad, m.velocity_rad_s);
        assert!(uncapped > 200.0, "{uncapped}");
        let Limited::Clamped(o) = limit_command(&c, &lim(), &m, KD) else {
            panic!()
        };
        let tau = predicted_torque_nm(&o, m.position_rad, m.velocity_rad_s);
        assert!((tau - 60.0).abs() < 1e-9, "{tau}");
        // The stiffness is kept: the set point is pulled in, not the gain.
        assert_eq!((o.kp_nm_per_rad, o.kd_nm_s_per_rad), (500.0, 1.0));
        assert!(o.position_rad > 0.1 && o.position_rad < 0.6);
        // Also in the other direction, and when the feed-forward is what is too much.
        let mut c = cmd(-0.4, -50.0);
        c.kp_nm_per_rad = 100.0;
        let Limited::Clamped(o) = limit_command(&c, &lim(), &m, KD) else {
            panic!()
        };
        let tau = predicted_torque_nm(&o, m.position_rad, m.velocity_rad_s);
        assert!((tau + 60.0).abs() < 1e-9, "{tau}");
    }

    #[test]
    fn a_law_within_the_cap_is_not_touched_however_large_its_gains() {
        let mut c = cmd(0.2, 3.0);
        c.kp_nm_per_rad = 500.0;
        let m = at(0.2);
        assert_eq!(limit_command(&c, &lim(), &m, KD), Limited::Clean(c));
    }

    #[test]
    fn a_joint_measured_beyond_its_limits_gets_damping_not_stiffness() {
        // Beyond either limit, near or far: a torque further out is replaced by damping...
        for (q, p, tau) in [(0.81, 0.8, 20.0), (1.4, 0.8, 700.0), (-0.6, -0.5, -20.0)] {
            let mut c = cmd(p, tau);
            c.kp_nm_per_rad = 10.0;
            let Limited::BeyondLimits(o) = limit_command(&c, &lim(), &at(q), KD) else {
                panic!("{q}")
            };
            assert_eq!(o, damping(KD, q), "{q}");
        }
        // ...a torque back inside passes.
        let inward = cmd(0.7, 0.0);
        for q in [0.81, 1.4] {
            let Limited::BeyondLimits(o) = limit_command(&inward, &lim(), &at(q), KD) else {
                panic!()
            };
            assert_eq!(o, inward);
        }
    }
}
