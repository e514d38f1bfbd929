//! The hal's `[hal]` config section: loop timing, reply deadline, watchdog and real-time settings.

use keel_daemon::RealtimeConfig;
use keel_robot::{ConfigError, RobotConfig, parse_section};
use serde::Deserialize;

/// `[hal]` section. Defaults are the documented values below.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HalConfig {
    /// Cycle rate, Hz (default 1000).
    pub rate_hz: f64,
    /// Replies are collected until this fraction of the period after the cycle starts
    /// (default 0.9: three 8-byte commands and replies need up to 0.81 ms of wire per bus at
    /// 1 Mbit/s with worst-case bit stuffing, docs/can-timing.md).
    pub reply_deadline_fraction: f64,
    /// Cycles without a fresh command before every joint is commanded to damping (default 3).
    pub watchdog_ticks: u32,
    /// Damping gain commanded by the watchdog and at shutdown, N·m·s/rad (default 2.0).
    pub damping_kd_nm_s_per_rad: f64,
    /// What the watchdog commands once the controller went silent: `damping` (default) or
    /// `hold` (the last measured pose at `hold_kp_nm_per_rad` for `hold_s`, then damping).
    pub on_controller_loss: crate::absence::ControllerLoss,
    /// Stiffness of a hold, N·m/rad, every joint (default 300; must not exceed any joint's
    /// motor kp range).
    pub hold_kp_nm_per_rad: f64,
    /// Longest hold, s (default 2; at most 30): long enough for a controller restart.
    pub hold_s: f64,
    /// How long start-up waits for each motor's reply to "enter motor mode", ms (default 50).
    pub startup_reply_timeout_ms: f64,
    /// Start-up attempts per motor before giving up (default 5).
    pub startup_attempts: u32,
    /// Lockstep: wall-clock guard on a wait for a peer (the controller's command, the plant's
    /// answer, a frame announced), ms (default 10000). Only a peer that stopped taking part
    /// reaches it: no healthy run, however slow the host, may depend on it, and each time it
    /// is reached is counted (`lockstep_stalls`, `lockstep_lost_frames`).
    pub lockstep_timeout_ms: f64,
    /// What the joints' torque limits (the smaller of `torque_cap_nm` and the motor range)
    /// bound: `feed_forward` (default), the τ term alone; or `whole_law`, the torque the whole
    /// MIT law `kp·(p − q) + kd·(v − q̇) + τ` produces at the measured state (docs/safety.md:
    /// why it is not yet the default).
    pub torque_cap: TorqueCap,
    /// What the hal does with a reply whose position is implausible (outside the limits by
    /// more than 0.5 rad, or a jump no motor makes): `report` (default) counts, flags and logs
    /// it but still passes it on; `refuse` never passes it on (the joint goes stale, and after
    /// `watchdog_ticks` such replies in a row the hal gives up on the joint: every joint
    /// damped until the hal restarts). `refuse` is right for a robot whose legs move only as
    /// their motors drive them; the simulated plant's do not (docs/safety.md).
    pub implausible_positions: ImplausiblePositions,
    /// Real-time settings of the cycle thread.
    pub realtime: RealtimeConfig,
}

/// `[hal] torque_cap`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TorqueCap {
    /// The limit bounds the feed-forward torque.
    #[default]
    FeedForward,
    /// The limit bounds the whole law's torque at the measured state.
    WholeLaw,
}

/// `[hal] implausible_positions`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ImplausiblePositions {
    /// Counted, flagged and logged, and still passed on.
    #[default]
    Report,
    /// Counted, flagged and logged, and never passed on.
    Refuse,
}

impl Default for HalConfig {
    fn default() -> Self {
        Self {
            rate_hz: keel_robot::DEFAULT_RATE_HZ,
            reply_deadline_fraction: 0.9,
            watchdog_ticks: 3,
            damping_kd_nm_s_per_rad: 2.0,
            on_controller_loss: crate::absence::ControllerLoss::Damping,
            hold_kp_nm_per_rad: 300.0,
            hold_s: 2.0,
            startup_reply_timeout_ms: 50.0,
            startup_attempts: 5,
            lockstep_timeout_ms: 10_000.0,
            torque_cap: TorqueCap::FeedForward,
            implausible_positions: ImplausiblePositions::Report,
            realtime: RealtimeConfig {
                fifo_priority: 80,
                lock_memory: true,
                cpu: None,
                required: false,
            },
        }
    }
}

impl HalConfig {
    /// Parses and validates the `[hal]` section of `robot`.
    pub fn from_robot(robot: &RobotConfig) -> Result<Self, ConfigError> {
        let c: HalConfig = parse_section(&robot.hal, "hal", &robot.origin)?;
        let err = |field: &str, message: String| ConfigError {
            origin: robot.origin.clone(),
            field: format!("hal.{field}"),
            message,
        };
        if !(c.rate_hz.is_finite() && (100.0..=10_000.0).contains(&c.rate_hz)) {
            return Err(err(
                "rate_hz",
                format!("must be in [100, 10000] Hz, got {}", c.rate_hz),
            ));
        }
        if let Some(ctl) = robot.section_rate_hz("controller")
            && ctl != c.rate_hz
        {
            return Err(err(
                "rate_hz",
                format!(
                    "{} Hz differs from controller.rate_hz = {ctl} Hz: there is one control rate, the hal cycles at the rate the controller ticks",
                    c.rate_hz
                ),
            ));
        }
        if !(c.reply_deadline_fraction > 0.0 && c.reply_deadline_fraction < 1.0) {
            return Err(err(
                "reply_deadline_fraction",
                format!("must be in (0, 1), got {}", c.reply_deadline_fraction),
            ));
        }
        if c.watchdog_ticks == 0 {
            return Err(err("watchdog_ticks", "must be ≥ 1".into()));
        }
        // The drivers go limp after ~25 ms without a frame (docs/mit-protocol.md): damping must
        // be commanded before that.
        let watchdog_s = f64::from(c.watchdog_ticks) / c.rate_hz;
        if watchdog_s >= 0.020 {
            return Err(err(
                "watchdog_ticks",
                format!(
                    "{} ticks at {} Hz is {:.1} ms; damping must start well before the drivers' ~25 ms limp timeout (< 20 ms)",
                    c.watchdog_ticks,
                    c.rate_hz,
                    watchdog_s * 1e3
                ),
            ));
        }
        for j in &robot.joints {
            if c.damping_kd_nm_s_per_rad > j.motor.kd_max_nm_s_per_rad {
                return Err(err(
                    "damping_kd_nm_s_per_rad",
                    format!(
                        "{} exceeds joint `{}`'s motor kd range {}",
                        c.damping_kd_nm_s_per_rad, j.name, j.motor.kd_max_nm_s_per_rad
                    ),
                ));
            }
        }
        if !(c.hold_s.is_finite() && c.hold_s > 0.0 && c.hold_s <= 30.0) {
            return Err(err(
                "hold_s",
                format!("must be in (0, 30] s, got {}", c.hold_s),
            ));
        }
        if !(c.hold_kp_nm_per_rad.is_finite() && c.hold_kp_nm_per_rad >= 0.0) {
            return Err(err("hold_kp_nm_per_rad", "must be ≥ 0".into()));
        }
        if let Some(j) = robot
            .joints
            .iter()
            .find(|j| c.hold_kp_nm_per_rad > j.motor.kp_max_nm_per_rad)
        {
            return Err(err(
                "hold_kp_nm_per_rad",
                format!(
                    "{} exceeds joint `{}`'s motor kp range {}",
                    c.hold_kp_nm_per_rad, j.name, j.motor.kp_max_nm_per_rad
                ),
            ));
        }
        if c.damping_kd_nm_s_per_rad.is_nan() || c.damping_kd_nm_s_per_rad <= 0.0 {
            return Err(err("damping_kd_nm_s_per_rad", "must be > 0".into()));
        }
        // Upper bounds keep every time conversion far from overflow (ms → ns in u64) and catch
        // units mistaken (a timeout of hours is a typo, not a choice).
        let f = keel_robot::check::Fields::new(&robot.origin, "hal");
        f.within(
            "startup_reply_timeout_ms",
            c.startup_reply_timeout_ms,
            0.1,
            10_000.0,
            "ms",
        )?;
        f.within_int("startup_attempts", c.startup_attempts, 1, 1000)?;
        // Lockstep's guard against a peer that stopped: long enough for a loaded machine, short
        // enough that a stall is noticed.
        f.within(
            "lockstep_timeout_ms",
            c.lockstep_timeout_ms,
            1.0,
            600_000.0,
            "ms",
        )?;
        f.sub("realtime")
            .within_int("fifo_priority", c.realtime.fifo_priority, 0, 99)?;
        Ok(c)
    }

    /// Cycles of the longest hold.
    pub fn hold_cycles(&self) -> u32 {
        match self.on_controller_loss {
            crate::absence::ControllerLoss::Damping => 0,
            crate::absence::ControllerLoss::Hold => (self.hold_s * self.rate_hz).round() as u32,
        }
    }

    /// Cycle period, ns.
    pub fn period_ns(&self) -> u64 {
        (1e9 / self.rate_hz).round() as u64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn robot_with_hal(hal: &str) -> RobotConfig {
        let text = keel_robot::REFERENCE_ROBOT_TOML
            .replace("[hal]\nrate_hz = 1000.0", &format!("[hal]\n{hal}"));
        RobotConfig::from_toml(&text, "t.toml").unwrap()
    }

    #[test]
    fn hold_settings_are_parsed_and_checked_naming_the_field() {
        let c = HalConfig::from_robot(&robot_with_hal(
            "rate_hz = 1000.0\non_controller_loss = \"hold\"\nhold_s = 1.5",
        ))
        .unwrap();
        assert_eq!(c.hold_cycles(), 1500);
        assert_eq!(HalConfig::default().hold_cycles(), 0, "damping by default");
        for (bad, field) in [
            ("on_controller_loss = \"limp\"", "on_controller_loss"),
            ("hold_s = 0.0", "hal.hold_s"),
            ("hold_kp_nm_per_rad = 9000.0", "hal.hold_kp_nm_per_rad"),
        ] {
            let robot = RobotConfig::from_toml(
                &keel_robot::REFERENCE_ROBOT_TOML.replace("[hal]\n", &format!("[hal]\n{bad}\n")),
                "t.toml",
            )
            .unwrap();
            let e = HalConfig::from_robot(&robot).unwrap_err().to_string();
            assert!(e.contains(field), "{bad}: {e}");
        }
    }

    #[test]
    fn timeouts_priorities_and_rates_out_of_range_name_their_field() {
        for (bad, field) in [
            ("lockstep_timeout_ms = inf", "hal.lockstep_timeout_ms"),
            ("lockstep_timeout_ms = 1e-9", "hal.lockstep_timeout_ms"),
            (
                "startup_reply_timeout_ms = inf",
                "hal.startup_reply_timeout_ms",
            ),
            ("startup_attempts = 100000", "hal.startup_attempts"),
            (
                "realtime.fifo_priority = 1000",
                "hal.realtime.fifo_priority",
            ),
        ] {
            let robot = RobotConfig::from_toml(
                &keel_robot::REFERENCE_ROBOT_TOML.replace("[hal]\n", &format!("[hal]\n{bad}\n")),
                "t.toml",
            )
            .unwrap();
            let e = HalConfig::from_robot(&robot).unwrap_err();
            assert_eq!(e.field, field, "{bad}: {e}");
        }
    }

    #[test]
    fn a_hal_rate_other_than_the_controllers_is_refused() {
        let robot = robot_with_hal("rate_hz = 500.0");
        let e = HalConfig::from_robot(&robot).unwrap_err();
        assert_eq!(e.field, "hal.rate_hz");
        assert!(e.message.contains("controller.rate_hz = 1000"), "{e}");
    }

    #[test]
    fn reference_hal_section_parses_with_defaults() {
        let c = HalConfig::from_robot(&RobotConfig::reference()).unwrap();
        assert_eq!(c.watchdog_ticks, 3);
        assert_eq!(c.period_ns(), 1_000_000);
    }

    #[test]
    fn unknown_hal_field_is_named() {
        let e = HalConfig::from_robot(&robot_with_hal("rate_hz = 1000.0\nwatchdog_tick = 3"))
            .unwrap_err();
        assert!(e.field.starts_with("hal"), "{e}");
        assert!(e.message.contains("watchdog_tick"), "{e}");
    }

    #[test]
    fn watchdog_slower_than_the_driver_limp_timeout_is_refused() {
        let e = HalConfig::from_robot(&robot_with_hal("watchdog_ticks = 30")).unwrap_err();
        assert_eq!(e.field, "hal.watchdog_ticks", "{e}");
    }

    #[test]
    fn damping_gain_beyond_a_motor_kd_range_is_refused() {
        let e =
            HalConfig::from_robot(&robot_with_hal("damping_kd_nm_s_per_rad = 9.0")).unwrap_err();
        assert_eq!(e.field, "hal.damping_kd_nm_s_per_rad", "{e}");
    }
}
