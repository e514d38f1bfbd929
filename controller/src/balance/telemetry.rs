//! What one balance tick estimated and decided, and how it goes into the wire telemetry.

use ipc_types::ControllerTelemetry;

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
    }
}
