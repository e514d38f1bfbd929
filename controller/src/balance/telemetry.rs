//! What one balance tick estimated and decided, and how it goes into the wire telemetry.

use ipc_types::{ControllerTelemetry, FootState, RobotState};

/// What one tick estimated and decided, support frame (see [`crate::estimator`]), SI units.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct BalanceTelemetry {
    /// CoM, m.
    pub com_m: [f64; 2],
    /// CoM velocity, m/s.
    pub com_vel_m_s: [f64; 2],
    /// CoM height above the soles, filtered (`crate::vertical::HeightFilter`), m.
    pub com_height_m: f64,
    /// Its vertical acceleration estimate, m/s².
    pub com_acc_z_m_s2: f64,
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
    /// The point balance returns the CoM to (world), m.
    pub rest_m: [f64; 2],
    /// Observer force estimate, N (zero with the observer off).
    pub observer_force_n: [f64; 2],
    /// Support phase.
    pub phase: Phase,
    /// Steps completed (touchdowns of capture steps) since start.
    pub steps_taken: u32,
    /// This tick tracked an MPC plan.
    pub used_plan: bool,
    /// This tick wanted an MPC plan (kind = mpc, double support) but had none usable.
    pub plan_fallback: bool,
    /// Walking and the feet.
    pub walk: WalkTelemetry,
    /// The fastest change of a commanded joint position this tick asked for (before the
    /// bound `walking.max_command_rate_rad_s`), rad/s.
    pub command_rate_rad_s: f64,
    /// Position commands the bound limited since start.
    pub command_rate_limited: u64,
    /// The step in the air (not a scripted lift) and its planned landing less the stance
    /// ankle, m.
    pub swing_step: Option<(keel_robot::Leg, [f64; 2])>,
}

/// Walking, the command and the feet, for the robot state.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct WalkTelemetry {
    /// Stepping on command.
    pub walking: bool,
    /// The velocity followed after limits and acceleration: vx, vy (m/s), yaw rate (rad/s).
    pub command: [f64; 3],
    /// The gait in use (wire name).
    pub gait: [u8; ipc_types::GAIT_NAME_LEN],
    /// Age of the newest command, s (infinite before the first).
    pub command_age_s: f64,
    /// The newest command was clamped.
    pub command_clamped: bool,
    /// Commands clamped since start.
    pub commands_clamped: u64,
    /// Ankles on the ground (odometry), m; headings, rad; which carry weight.
    pub feet_m: [[f64; 2]; 2],
    /// Foot headings, rad.
    pub feet_yaw_rad: [f64; 2],
    /// Feet carrying weight.
    pub contact: [bool; 2],
    /// The next footholds x, y, yaw; `footstep_count` valid.
    pub next_footsteps: [[f64; 3]; 2],
    /// Valid `next_footsteps`.
    pub footstep_count: u32,
    /// Estimated pelvis heading (odometry of the feet on the ground), rad, not wrapped.
    pub heading_rad: f64,
    /// Its rate, low-passed, rad/s.
    pub yaw_rate_rad_s: f64,
}

pub use ipc_types::Phase;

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
        t.capture_point_margin_m = self.capture_point_margin_m;
        t.rest_m = self.rest_m;
        t.observer_force_n = self.observer_force_n;
        t.phase = self.phase as u32;
        t.steps_taken = self.steps_taken;
        t.command_rate_rad_s = self.command_rate_rad_s;
        t.command_rate_limited = self.command_rate_limited;
        (t.swing_leg, t.swing_step_m) = match self.swing_step {
            Some((leg, d)) => (leg as u32 + 1, d),
            None => (0, [0.0; 2]),
        };
    }

    /// Fills the robot state (the loop fills header, time and mode). allocates: no.
    pub fn write_state(&self, s: &mut RobotState) {
        let w = &self.walk;
        s.com_m = [self.com_m[0], self.com_m[1], self.com_height_m];
        s.com_vel_m_s = self.com_vel_m_s;
        s.zmp_m = self.zmp_estimated_m;
        s.capture_point_m = self.capture_point_m;
        s.zmp_margin_m = self.zmp_margin_m;
        s.heading_rad = w.heading_rad;
        s.yaw_rate_rad_s = w.yaw_rate_rad_s;
        for i in 0..2 {
            s.feet[i] = FootState {
                ankle_m: w.feet_m[i],
                yaw_rad: w.feet_yaw_rad[i],
                in_contact: u32::from(w.contact[i]),
                reserved: 0,
            };
        }
        s.next_footsteps = [[0.0; 3]; ipc_types::MAX_PLANNED_STEPS];
        s.next_footsteps[..2].copy_from_slice(&w.next_footsteps);
        s.footstep_count = w.footstep_count;
        s.command = w.command;
        s.gait = w.gait;
        s.command_age_s = w.command_age_s;
        s.commands_clamped = w.commands_clamped;
        s.command_clamped = u32::from(w.command_clamped);
        s.steps_taken = u64::from(self.steps_taken);
        s.phase = self.phase as u32;
        s.walking = u32::from(w.walking);
    }
}
