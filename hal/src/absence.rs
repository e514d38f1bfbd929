//! What the hal commands while the controller is silent (the watchdog has tripped): damping
//! (kp = 0, the default, as the drivers' own limp timeout would but braked), or holding the
//! pose the joints were last measured in, with a configured stiffness, for a bounded time and
//! then damping. Holding keeps a standing robot standing through a controller restart; it is
//! bounded because a held robot is not balanced: a push, or a slow drift, is not answered.

use ipc_types::{JointCommand, MAX_JOINTS};
use serde::Deserialize;

/// `[hal] on_controller_loss`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ControllerLoss {
    /// Damp every joint (kp = 0, kd = `damping_kd_nm_s_per_rad`, τ = 0).
    #[default]
    Damping,
    /// Hold the last measured pose (kp = `hold_kp_nm_per_rad`, kd =
    /// `damping_kd_nm_s_per_rad`, τ = 0) for `hold_s`, then damp.
    Hold,
}

/// The hold of the last measured pose, counted down in cycles. allocates: never.
#[derive(Debug, Clone, Copy)]
pub struct Hold {
    kp_nm_per_rad: f64,
    kd_nm_s_per_rad: f64,
    cycles: u32,
    pose_rad: [f64; MAX_JOINTS],
    left: u32,
}

impl Hold {
    /// A hold of `cycles` cycles (0: never holds) at the given gains.
    pub fn new(kp_nm_per_rad: f64, kd_nm_s_per_rad: f64, cycles: u32) -> Self {
        Self {
            kp_nm_per_rad,
            kd_nm_s_per_rad,
            cycles,
            pose_rad: [0.0; MAX_JOINTS],
            left: 0,
        }
    }

    /// The watchdog tripped: hold `pose_rad` (joint space) from the next cycle on.
    pub fn start(&mut self, pose_rad: &[f64]) {
        let n = pose_rad.len().min(MAX_JOINTS);
        self.pose_rad[..n].copy_from_slice(&pose_rad[..n]);
        self.left = self.cycles;
    }

    /// The pose to hold from now on, the hold's time left unchanged (a hold resumed after a
    /// gap holds where the joints are, not where they were).
    pub fn rebase(&mut self, pose_rad: &[f64]) {
        let n = pose_rad.len().min(MAX_JOINTS);
        self.pose_rad[..n].copy_from_slice(&pose_rad[..n]);
    }

    /// A command arrived, or something else (non-finite commands) overrides the hold: stop
    /// holding.
    pub fn cancel(&mut self) {
        self.left = 0;
    }

    /// Whether this cycle holds; counts the cycle down. allocates: no, blocks: no.
    pub fn tick(&mut self) -> bool {
        if self.left == 0 {
            return false;
        }
        self.left -= 1;
        true
    }

    /// Whether a hold is in progress (cycles left).
    pub fn active(&self) -> bool {
        self.left > 0
    }

    /// The hold command of joint `i`.
    pub fn command(&self, i: usize) -> JointCommand {
        JointCommand {
            position_rad: self.pose_rad[i],
            velocity_rad_s: 0.0,
            kp_nm_per_rad: self.kp_nm_per_rad,
            kd_nm_s_per_rad: self.kd_nm_s_per_rad,
            torque_ff_nm: 0.0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn holds_the_captured_pose_for_the_configured_cycles_then_stops() {
        let mut h = Hold::new(300.0, 2.0, 3);
        assert!(!h.tick(), "nothing to hold before a trip");
        h.start(&[0.1, -0.2]);
        let held: Vec<bool> = (0..5).map(|_| h.tick()).collect();
        assert_eq!(held, [true, true, true, false, false]);
        let c = h.command(1);
        assert_eq!(
            (c.position_rad, c.kp_nm_per_rad, c.kd_nm_s_per_rad),
            (-0.2, 300.0, 2.0)
        );
        assert_eq!(c.torque_ff_nm, 0.0);
    }

    #[test]
    fn a_command_cancels_the_hold() {
        let mut h = Hold::new(300.0, 2.0, 100);
        h.start(&[0.0]);
        assert!(h.tick());
        h.cancel();
        assert!(!h.tick() && !h.active());
    }
}
