//! Stage 6 of the tick: the joint commands. A swing leg follows its targets by the swing gains.
//! A stance leg holds its posture by the stance gains, except that its knee's
//! feed-forward carries the leg's share of the weight (the torque that balances the ground force
//! through the CoP the ankles put there, less what the knee's PD adds at the measured state) and
//! its ankles are pure torque: the ankle torques that place the CoP at the commanded offset
//! under the leg's load. Every position is clamped to the joint's limits and every feed-forward
//! to its torque limit.

use super::Model;
use super::estimate::Kinematics;
use super::law::CopCommand;
use super::statics::{ankle_torques_for_cop, knee_torque_for_load};
use crate::kinematics::{LegAngles, rot_z};
use ipc_types::JointCommand;
use keel_robot::{JointKind, Leg};
use nalgebra::Vector3;

/// What the commands are built from.
pub struct Inputs<'a> {
    /// This tick's kinematics.
    pub kin: &'a Kinematics,
    /// The stance legs' joint targets.
    pub stance: &'a [[f64; 6]; 2],
    /// The CoP command.
    pub cop: &'a CopCommand,
    /// The swing leg and its joint targets, if a foot is in the air.
    pub swing: Option<(Leg, LegAngles)>,
    /// The rate the heading reference turns at, rad/s (the stance hip yaws turn at minus it).
    pub heading_rate_rad_s: f64,
    /// Measured joint positions, rad, by joint index.
    pub q: &'a [f64],
    /// Measured joint velocities, rad/s, by joint index.
    pub qd: &'a [f64],
}

/// Writes every leg joint's command into `out` (by joint index). allocates: no, blocks: no.
pub fn write(m: &Model, i: &Inputs, out: &mut [JointCommand]) {
    for leg in Leg::BOTH {
        match i.swing.filter(|(swing_leg, _)| *swing_leg == leg) {
            Some((_, targets)) => swing_leg(m, leg, &targets, out),
            None => stance_leg(m, leg, i, out),
        }
    }
}

/// The position commands of the last tick, for the rate bound.
#[derive(Debug, Clone, Copy)]
pub struct RateBound {
    /// Last commanded position of each joint under position control (kp > 0), rad.
    last: [Option<f64>; ipc_types::MAX_JOINTS],
    /// Position commands limited since start.
    pub limited: u64,
}

impl Default for RateBound {
    fn default() -> Self {
        Self {
            last: [None; ipc_types::MAX_JOINTS],
            limited: 0,
        }
    }
}

impl RateBound {
    /// Forgets the last commands (after a gap: the next tick is not limited).
    pub fn reset(&mut self) {
        self.last = [None; ipc_types::MAX_JOINTS];
    }

    /// Limits each position command of a joint under position control, this tick and last,
    /// to `max_rad_s` from last tick's; returns the fastest change asked for before limiting,
    /// rad/s. allocates: no.
    pub fn apply(&mut self, out: &mut [JointCommand], dt_s: f64, max_rad_s: f64) -> f64 {
        let mut fastest: f64 = 0.0;
        let step = max_rad_s * dt_s;
        for (c, last) in out.iter_mut().zip(self.last.iter_mut()) {
            if c.kp_nm_per_rad <= 0.0 {
                *last = None;
                continue;
            }
            if let Some(prev) = *last {
                let d = c.position_rad - prev;
                fastest = fastest.max(d.abs() / dt_s);
                if d.abs() > step {
                    c.position_rad = prev + step.copysign(d);
                    self.limited += 1;
                }
            }
            *last = Some(c.position_rad);
        }
        fastest
    }
}

/// A swing leg: PD to its targets by the swing gains.
fn swing_leg(m: &Model, leg: Leg, targets: &LegAngles, out: &mut [JointCommand]) {
    let lj = &m.legs[leg as usize];
    for kind in JointKind::CHAIN {
        let k = kind as usize;
        let gains = m.params.stepping.swing_gains.of(kind);
        let target = targets[k];
        out[lj.index[k]] = JointCommand {
            position_rad: target.clamp(lj.min_rad[k], lj.max_rad[k]),
            velocity_rad_s: 0.0,
            kp_nm_per_rad: gains.kp_nm_per_rad,
            kd_nm_s_per_rad: gains.kd_nm_s_per_rad,
            torque_ff_nm: 0.0,
        };
    }
}

/// A stance leg: PD-held hips, a knee that carries the leg's load, torque-driven ankles.
fn stance_leg(m: &Model, leg: Leg, i: &Inputs, out: &mut [JointCommand]) {
    let l = leg as usize;
    let lj = &m.legs[l];
    let (kin, delta, load) = (i.kin, i.cop.delta_m, i.cop.loads_n[l]);
    let target = &i.stance[l];
    // Δ is in the world frame; each foot's CoP relation holds in its own frame.
    let d = rot_z(-kin.yaw[l]) * Vector3::new(delta[0], delta[1], 0.0);
    let roll = i.q[lj.index[JointKind::AnkleRoll as usize]];
    let (tau_pitch, tau_roll) = ankle_torques_for_cop([d.x, d.y], load, roll);
    // The knee carries the leg's share of the weight, its CoP where the ankles put it.
    let cop_rel = Vector3::new(
        kin.ankle[l].x + delta[0],
        kin.ankle[l].y + delta[1],
        kin.sole[l].z,
    );
    let tau_knee = knee_torque_for_load(load, &kin.knee[l], &kin.knee_axis[l], &cop_rel);
    for kind in JointKind::CHAIN {
        let k = kind as usize;
        let idx = lj.index[k];
        let cap = lj.torque_limit_nm[k];
        let hold = |position_rad: f64| position_rad.clamp(lj.min_rad[k], lj.max_rad[k]);
        out[idx] = match m.params.stance_gains.of(kind) {
            // The knee's torque is the leg's load: the feed-forward cancels what its PD
            // (towards the same posture as the other joints) adds at the measured state.
            Some(g) if kind == JointKind::Knee => {
                let target = hold(target[k]);
                let pd = g.kp_nm_per_rad * (target - i.q[idx]) - g.kd_nm_s_per_rad * i.qd[idx];
                JointCommand {
                    position_rad: target,
                    velocity_rad_s: 0.0,
                    kp_nm_per_rad: g.kp_nm_per_rad,
                    kd_nm_s_per_rad: g.kd_nm_s_per_rad,
                    torque_ff_nm: (tau_knee - pd).clamp(-cap, cap),
                }
            }
            Some(g) => JointCommand {
                position_rad: hold(target[k]),
                // Hip yaw q = φ_foot − ψ: turning the pelvis at ψ̇_d turns the hip at −ψ̇_d.
                velocity_rad_s: if kind == JointKind::HipYaw {
                    -i.heading_rate_rad_s
                } else {
                    0.0
                },
                kp_nm_per_rad: g.kp_nm_per_rad,
                kd_nm_s_per_rad: g.kd_nm_s_per_rad,
                torque_ff_nm: 0.0,
            },
            None => JointCommand {
                position_rad: hold(i.q[idx]),
                velocity_rad_s: 0.0,
                kp_nm_per_rad: 0.0,
                kd_nm_s_per_rad: 0.0,
                torque_ff_nm: if kind == JointKind::AnklePitch {
                    tau_pitch
                } else {
                    tau_roll
                }
                .clamp(-cap, cap),
            },
        };
    }
}

#[cfg(test)]
mod tests {
    use super::super::estimate::kinematics;
    use super::super::tests::reference_controller;
    use super::*;
    use crate::balance::BalanceParams;

    fn cop(delta_m: [f64; 2], loads_n: [f64; 2]) -> CopCommand {
        CopCommand {
            rest_m: [0.0; 2],
            p_des_m: [0.0; 2],
            cop_m: [0.0; 2],
            delta_m,
            loads_n,
            saturated: false,
            used_plan: false,
            plan_fallback: false,
        }
    }

    #[test]
    fn stance_ankles_are_pure_torque_for_the_cop_and_hips_hold_by_pd() {
        let (robot, ctrl, plant) = reference_controller(&BalanceParams::default());
        let (q, qd) = plant.joint_state();
        let kin = kinematics(&ctrl.model, &q, [true, true]);
        let stance = [[0.1; 6], [0.1; 6]];
        let c = cop([0.02, 0.0], [300.0, 386.7]);
        let mut out = vec![JointCommand::default(); q.len()];
        let inputs = Inputs {
            kin: &kin,
            stance: &stance,
            cop: &c,
            swing: None,
            heading_rate_rad_s: 0.2,
            q: &q,
            qd: &qd,
        };
        write(&ctrl.model, &inputs, &mut out);
        for leg in Leg::BOTH {
            let l = leg as usize;
            let pitch = out[robot.joint_index(leg, JointKind::AnklePitch)];
            assert_eq!((pitch.kp_nm_per_rad, pitch.kd_nm_s_per_rad), (0.0, 0.0));
            let roll_q = q[robot.joint_index(leg, JointKind::AnkleRoll)];
            let (tp, _) = ankle_torques_for_cop([0.02, 0.0], c.loads_n[l], roll_q);
            assert!((pitch.torque_ff_nm - tp).abs() < 0.02 * tp.abs(), "{leg:?}");
            let roll = out[robot.joint_index(leg, JointKind::HipRoll)];
            assert_eq!(roll.kp_nm_per_rad, 250.0);
            assert_eq!(roll.position_rad, 0.1);
            // Hip yaw to the posture's target, turning with the heading reference.
            let yaw = out[robot.joint_index(leg, JointKind::HipYaw)];
            assert_eq!(yaw.position_rad, 0.1);
            assert_eq!(yaw.velocity_rad_s, -0.2);
        }
    }

    #[test]
    fn the_rate_bound_limits_a_jump_and_counts_it() {
        let mut b = RateBound::default();
        let held = |q: f64| JointCommand {
            position_rad: q,
            kp_nm_per_rad: 100.0,
            ..Default::default()
        };
        let mut out = [held(0.0), held(0.5), JointCommand::default()];
        assert_eq!(
            b.apply(&mut out, 1e-3, 10.0),
            0.0,
            "nothing to compare with yet"
        );
        // Joint 0 asks for 2 mrad in a tick (2 rad/s): taken. Joint 1 jumps 0.1 rad (100
        // rad/s): moved by 10 mrad only. Joint 2 is torque-driven: left alone.
        let mut out = [held(0.002), held(0.6), JointCommand::default()];
        out[2].position_rad = 3.0;
        let fastest = b.apply(&mut out, 1e-3, 10.0);
        assert!((fastest - 100.0).abs() < 1e-9, "{fastest}");
        assert_eq!(out[0].position_rad, 0.002);
        assert!((out[1].position_rad - 0.51).abs() < 1e-12);
        assert_eq!(out[2].position_rad, 3.0);
        assert_eq!(b.limited, 1);
        // Limited again from where it was limited to.
        let mut out = [held(0.002), held(0.6), JointCommand::default()];
        b.apply(&mut out, 1e-3, 10.0);
        assert!((out[1].position_rad - 0.52).abs() < 1e-12);
        b.reset();
        let mut out = [held(0.002), held(0.9), JointCommand::default()];
        b.apply(&mut out, 1e-3, 10.0);
        assert_eq!(out[1].position_rad, 0.9, "after a reset nothing is limited");
    }

    #[test]
    fn a_swing_leg_gets_the_swing_gains_and_position_targets_only() {
        let (robot, ctrl, plant) = reference_controller(&BalanceParams::default());
        let (q, qd) = plant.joint_state();
        let kin = kinematics(&ctrl.model, &q, [true, false]);
        let stance = [[0.0; 6]; 2];
        let c = cop([0.0, 0.0], [686.7, 0.0]);
        let mut out = vec![JointCommand::default(); q.len()];
        let targets: LegAngles = [0.0, 0.05, -0.3, 0.6, -0.3, -0.05];
        let inputs = Inputs {
            kin: &kin,
            stance: &stance,
            cop: &c,
            swing: Some((Leg::Right, targets)),
            heading_rate_rad_s: 0.0,
            q: &q,
            qd: &qd,
        };
        write(&ctrl.model, &inputs, &mut out);
        let knee = out[robot.joint_index(Leg::Right, JointKind::Knee)];
        assert_eq!((knee.kp_nm_per_rad, knee.torque_ff_nm), (150.0, 0.0));
        assert_eq!(knee.position_rad, 0.6);
        let ankle = out[robot.joint_index(Leg::Right, JointKind::AnklePitch)];
        assert_eq!(ankle.kp_nm_per_rad, 40.0);
    }
}
