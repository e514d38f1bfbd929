//! Supervision of the motor drivers: is a reply believable, and does the driver still do what
//! it is told?
//!
//! **Plausibility.** [`Supervisor::check`] judges a reply: implausible when its position lies
//! more than [`WINDOW_MARGIN_RAD`] outside the joint's limits, when its torque exceeds the
//! motor's range, or when the position moved further from the reference (the last reply
//! believed) than the motor's top speed allows in the time between them, plus
//! [`JUMP_MARGIN_RAD`] for encoder noise and timing. The hal refuses a torque no motor makes;
//! an implausible position it counts, flags and logs, and then refuses it too with `[hal]
//! implausible_positions = "refuse"`, or (the default, `report`) still passes it on (the
//! simulated plant moves joints that way, docs/safety.md says why), [`Supervisor::believe`]
//! making it the new reference so that one jump is counted once.
//!
//! **Obedience.** A driver in motor mode produces the torque of its MIT law; one that left
//! motor mode (a stray "exit motor mode" frame, a reset) replies with near-zero torque whatever
//! it is told. The hal judges each joint once per cycle, on the last reply of the cycle
//! ([`Supervisor::obeyed`]). A driver's reply carries the torque it produced under the command
//! before the one it answers, so a cycle is judged only when both that command and this cycle's
//! ask for a large torque of the same sign at the measured state ([`loaded`]): a step from
//! damping to a stiff command is no evidence. When the reply's torque stays next to nothing
//! (below a tenth of the prediction and below 2 % of the joint's torque limit) for
//! [`DISOBEY_CYCLES`] judged cycles in a row, the driver is sent "enter motor mode" again (safe:
//! the command it then applies is the limited one it ignored); after [`MAX_REENTRIES`]
//! re-entries that did not help, the hal gives up on the joint: it counts as lost (every joint
//! damped) and the log names it.
//!
//! In a row means that any other cycle (obeyed, lightly loaded, or without a reply) starts the
//! count again. A stalled bus or plant is what that rules out: the drivers time out and go limp
//! meanwhile, as they should, and the backlog of their replies then arrives at once, each with
//! zero torque. Counted per reply and without the run, a few such stalls added up to a "driver
//! that ignores its commands" and, after three re-entries, a hal that dropped a healthy robot.

use crate::safety::{JointLimits, predicted_torque_nm};
use ipc_types::JointCommand;

/// How far outside its limits a reported position is still believed, rad (a joint pushed
/// past a limit, an offset slightly off).
pub const WINDOW_MARGIN_RAD: f64 = 0.5;
/// Jump allowance above top speed × time, rad.
pub const JUMP_MARGIN_RAD: f64 = 0.1;
/// Cycles of ignored commands before "enter motor mode" is re-sent.
pub const DISOBEY_CYCLES: u32 = 50;
/// Re-entries into motor mode before the hal gives up on a joint.
pub const MAX_REENTRIES: u32 = 3;
/// Loaded cycles obeyed in a row after which earlier re-entries are forgotten.
const FORGIVE_CYCLES: u32 = 20 * DISOBEY_CYCLES;
/// Reply torque below this fraction of the predicted one, and below [`IDLE_FRACTION`] of the
/// joint's torque limit, counts as not obeying.
const OBEY_FRACTION: f64 = 0.1;
/// See [`OBEY_FRACTION`].
const IDLE_FRACTION: f64 = 0.02;

/// Whether the law's torque `tau_nm` is large enough to tell an obeying driver from one that
/// is not: a fifth of the joint's torque limit, and at least 2 N·m.
pub fn loaded(tau_nm: f64, lim: &JointLimits) -> bool {
    tau_nm.abs() >= (0.2 * lim.torque_max_nm).max(2.0)
}

/// A reply, in joint space, with its arrival time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reading {
    /// Position, rad.
    pub position_rad: f64,
    /// Velocity, rad/s.
    pub velocity_rad_s: f64,
    /// Torque, N·m.
    pub torque_nm: f64,
    /// Arrival, `CLOCK_MONOTONIC` ns.
    pub at_ns: u64,
}

/// What [`Supervisor::check`] says of a reply.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Verdict {
    /// Believable: use it.
    Plausible,
    /// Position outside the limits by more than the margin, rad (the reported position).
    OutsideWindow(f64),
    /// Moved `jump_rad` since the last accepted reply, more than `allowed_rad`.
    Jump {
        /// The move, rad.
        jump_rad: f64,
        /// What the motor could have moved, rad.
        allowed_rad: f64,
    },
    /// Torque beyond the motor's range, N·m.
    Torque(f64),
}

/// What [`Supervisor::obeyed`] asks the hal to do.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Obedience {
    /// Nothing.
    Fine,
    /// Send "enter motor mode" to the joint again.
    Reenter,
    /// The driver does not obey after re-entries: give up on the joint.
    GiveUp,
}

/// One joint's supervision state. allocates: never.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Supervisor {
    limits: JointLimits,
    /// Motor's torque range (not the cap), N·m.
    motor_torque_max_nm: f64,
    /// Position of the last accepted reply, rad, and the time the allowance counts from, ns.
    reference: Option<(f64, u64)>,
    disobeying_cycles: u32,
    /// Loaded cycles obeyed in a row since the last re-entry.
    obeying_cycles: u32,
    reentries: u32,
    /// Re-entered and not seen obeying since.
    awaiting: bool,
    given_up: bool,
    /// Consecutive implausible replies.
    implausible_run: u32,
}

impl Supervisor {
    /// Supervision of a joint with these limits and this motor torque range (N·m).
    pub fn new(limits: JointLimits, motor_torque_max_nm: f64) -> Self {
        Self {
            limits,
            motor_torque_max_nm,
            reference: None,
            disobeying_cycles: 0,
            obeying_cycles: 0,
            reentries: 0,
            awaiting: false,
            given_up: false,
            implausible_run: 0,
        }
    }

    /// Judges a reply; a plausible one becomes the new reference. allocates: no, blocks: no.
    pub fn check(&mut self, r: &Reading) -> Verdict {
        let lim = &self.limits;
        let q = r.position_rad;
        let verdict = if !(lim.position_min_rad - WINDOW_MARGIN_RAD
            ..=lim.position_max_rad + WINDOW_MARGIN_RAD)
            .contains(&q)
        {
            Verdict::OutsideWindow(q)
        } else if r.torque_nm.abs() > self.motor_torque_max_nm * 1.001 {
            Verdict::Torque(r.torque_nm)
        } else if let Some((q_ref, t_ref)) = self.reference {
            let dt_s = r.at_ns.saturating_sub(t_ref) as f64 * 1e-9;
            let allowed_rad = lim.velocity_max_rad_s * dt_s + JUMP_MARGIN_RAD;
            let jump_rad = (q - q_ref).abs();
            if jump_rad > allowed_rad {
                Verdict::Jump {
                    jump_rad,
                    allowed_rad,
                }
            } else {
                Verdict::Plausible
            }
        } else {
            Verdict::Plausible
        };
        match verdict {
            Verdict::Plausible => {
                self.reference = Some((q, r.at_ns));
                self.implausible_run = 0;
            }
            _ => {
                // The allowance restarts here: a reading that jumped and then holds still is
                // not believed later just because time passed.
                if let Some((q_ref, _)) = self.reference {
                    self.reference = Some((q_ref, r.at_ns));
                }
                self.implausible_run = self.implausible_run.saturating_add(1);
            }
        }
        verdict
    }

    /// Believes a reply [`Supervisor::check`] found a jump, after all (the whole leg moved):
    /// it becomes the reference.
    pub fn believe(&mut self, r: &Reading) {
        self.reference = Some((r.position_rad, r.at_ns));
        self.implausible_run = 0;
    }

    /// Consecutive implausible replies so far.
    pub fn implausible_run(&self) -> u32 {
        self.implausible_run
    }

    /// A cycle's last reply: `before` is the command the driver was sent the cycle before (the
    /// one its reported torque answers), `now` this cycle's (both already limited), `q_rad` and
    /// `qd_rad_s` the reply's position and velocity, `reply_torque_nm` its torque. Call it once
    /// per cycle per joint that answered; [`Supervisor::silent`] for one that did not.
    /// allocates: no, blocks: no.
    pub fn obeyed(
        &mut self,
        before: &JointCommand,
        now: &JointCommand,
        q_rad: f64,
        qd_rad_s: f64,
        reply_torque_nm: f64,
    ) -> Obedience {
        if self.given_up {
            return Obedience::GiveUp;
        }
        let tau_before = predicted_torque_nm(before, q_rad, qd_rad_s);
        let tau_now = predicted_torque_nm(now, q_rad, qd_rad_s);
        if !loaded(tau_before, &self.limits)
            || !loaded(tau_now, &self.limits)
            || tau_before.signum() != tau_now.signum()
        {
            // Tells nothing, and breaks a run of ignored commands.
            self.disobeying_cycles = 0;
            return Obedience::Fine;
        }
        let tau = tau_before.abs().min(tau_now.abs());
        // An idle driver reports next to no torque; one whose torque merely differs from the
        // prediction (the velocity term, friction, a plant that models the leg differently)
        // is still obeying.
        let idle_nm = (OBEY_FRACTION * tau).min(IDLE_FRACTION * self.limits.torque_max_nm);
        if reply_torque_nm.abs() >= idle_nm {
            self.disobeying_cycles = 0;
            self.awaiting = false;
            self.obeying_cycles = self.obeying_cycles.saturating_add(1);
            // Re-entries that worked are forgotten after a long spell of obeying, so that a
            // driver that keeps dropping out is given up on, one that did so once is not.
            if self.obeying_cycles >= FORGIVE_CYCLES {
                self.reentries = 0;
            }
            return Obedience::Fine;
        }
        self.obeying_cycles = 0;
        self.disobeying_cycles += 1;
        if self.disobeying_cycles < DISOBEY_CYCLES {
            return Obedience::Fine;
        }
        self.disobeying_cycles = 0;
        if self.reentries >= MAX_REENTRIES {
            self.given_up = true;
            Obedience::GiveUp
        } else {
            self.reentries += 1;
            self.awaiting = true;
            Obedience::Reenter
        }
    }

    /// A cycle in which the joint did not answer (or answered only implausibly): it breaks a
    /// run of ignored commands. allocates: no, blocks: no.
    pub fn silent(&mut self) {
        self.disobeying_cycles = 0;
    }

    /// Gives up on this joint for good (until the hal restarts): its replies were refused too
    /// long. allocates: no, blocks: no.
    pub fn give_up(&mut self) {
        self.given_up = true;
    }

    /// Whether the hal gave up on this joint.
    pub fn given_up(&self) -> bool {
        self.given_up
    }

    /// Whether the driver is being treated as not obeying: ignoring its commands now (for
    /// more than a tenth of [`DISOBEY_CYCLES`]), re-entered and not seen obeying since, or
    /// given up on.
    pub fn disobeying(&self) -> bool {
        self.given_up || self.awaiting || self.disobeying_cycles > DISOBEY_CYCLES / 10
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lim() -> JointLimits {
        JointLimits {
            position_min_rad: 0.0,
            position_max_rad: 2.3,
            velocity_max_rad_s: 8.0,
            torque_max_nm: 100.0,
            kp_max: 500.0,
            kd_max: 5.0,
            whole_law: true,
        }
    }

    fn at(q: f64, ms: u64) -> Reading {
        Reading {
            position_rad: q,
            velocity_rad_s: 0.0,
            torque_nm: 0.0,
            at_ns: ms * 1_000_000,
        }
    }

    #[test]
    fn a_reading_that_jumps_and_then_holds_still_is_never_believed() {
        let mut s = Supervisor::new(lim(), 144.0);
        assert_eq!(s.check(&at(0.8, 0)), Verdict::Plausible);
        assert_eq!(s.check(&at(0.801, 1)), Verdict::Plausible);
        // "Set zero": the knee now reads 0 where it was 0.8.
        for ms in 2..2000 {
            assert!(
                matches!(s.check(&at(0.0, ms)), Verdict::Jump { .. }),
                "believed at {ms} ms"
            );
        }
        assert_eq!(s.implausible_run(), 1998);
    }

    #[test]
    fn a_single_glitch_is_dropped_and_the_next_good_reply_is_believed() {
        let mut s = Supervisor::new(lim(), 144.0);
        s.check(&at(0.8, 0));
        assert!(matches!(s.check(&at(2.0, 1)), Verdict::Jump { .. }));
        assert_eq!(s.check(&at(0.805, 2)), Verdict::Plausible);
        assert_eq!(s.implausible_run(), 0);
    }

    #[test]
    fn after_a_silence_the_joint_is_believed_where_it_moved_at_top_speed() {
        let mut s = Supervisor::new(lim(), 144.0);
        s.check(&at(0.5, 0));
        // 100 ms of silence: up to 0.8 rad + margin.
        assert_eq!(s.check(&at(1.35, 100)), Verdict::Plausible);
        assert!(matches!(s.check(&at(2.35, 101)), Verdict::Jump { .. }));
    }

    #[test]
    fn outside_the_window_and_beyond_the_torque_range_are_implausible() {
        let mut s = Supervisor::new(lim(), 144.0);
        assert_eq!(s.check(&at(12.8, 0)), Verdict::OutsideWindow(12.8));
        assert_eq!(s.check(&at(-0.6, 0)), Verdict::OutsideWindow(-0.6));
        assert_eq!(s.check(&at(-0.4, 0)), Verdict::Plausible);
        let mut r = at(-0.4, 1);
        r.torque_nm = 150.0;
        assert_eq!(s.check(&r), Verdict::Torque(150.0));
    }

    #[test]
    fn a_driver_that_ignores_a_loaded_command_is_reentered_then_given_up() {
        let mut s = Supervisor::new(lim(), 144.0);
        let cmd = JointCommand {
            position_rad: 1.0,
            kp_nm_per_rad: 100.0,
            kd_nm_s_per_rad: 1.0,
            ..Default::default()
        };
        // 50 N·m predicted at q = 0.5, the reply says 45: obeying.
        for _ in 0..500 {
            assert_eq!(s.obeyed(&cmd, &cmd, 0.5, 0.0, 45.0), Obedience::Fine);
        }
        assert!(!s.disobeying());
        // A light load tells nothing: 10 N·m predicted, below a fifth of 100.
        for _ in 0..500 {
            assert_eq!(s.obeyed(&cmd, &cmd, 0.9, 0.0, 0.0), Obedience::Fine);
        }
        let mut actions = Vec::new();
        for _ in 0..(DISOBEY_CYCLES * (MAX_REENTRIES + 1)) {
            let o = s.obeyed(&cmd, &cmd, 0.5, 0.0, 0.3);
            if o != Obedience::Fine {
                actions.push(o);
            }
        }
        assert_eq!(
            actions,
            [
                Obedience::Reenter,
                Obedience::Reenter,
                Obedience::Reenter,
                Obedience::GiveUp
            ]
        );
        assert!(s.given_up());
    }

    #[test]
    fn a_driver_that_dropped_out_once_long_ago_is_not_given_up_on() {
        let mut s = Supervisor::new(lim(), 144.0);
        let cmd = JointCommand {
            position_rad: 1.0,
            kp_nm_per_rad: 100.0,
            ..Default::default()
        };
        let drop_out = |s: &mut Supervisor| {
            (0..DISOBEY_CYCLES)
                .map(|_| s.obeyed(&cmd, &cmd, 0.5, 0.0, 0.0))
                .filter(|o| *o != Obedience::Fine)
                .collect::<Vec<_>>()
        };
        for _ in 0..2 * MAX_REENTRIES {
            assert_eq!(drop_out(&mut s), [Obedience::Reenter]);
            assert!(s.disobeying());
            for _ in 0..FORGIVE_CYCLES {
                assert_eq!(s.obeyed(&cmd, &cmd, 0.5, 0.0, 48.0), Obedience::Fine);
            }
            assert!(!s.disobeying());
        }
    }

    #[test]
    fn only_ignored_commands_in_a_row_count() {
        let mut s = Supervisor::new(lim(), 144.0);
        let cmd = JointCommand {
            position_rad: 1.0,
            kp_nm_per_rad: 100.0,
            ..Default::default()
        };
        // Bursts of 40 ignored cycles (a plant that stalled, its drivers limp meanwhile), each
        // broken by an obeyed cycle, an unloaded one or a cycle without a reply: never a
        // re-entry, however many.
        for k in 0..300 {
            for _ in 0..DISOBEY_CYCLES - 10 {
                assert_eq!(s.obeyed(&cmd, &cmd, 0.5, 0.0, 0.0), Obedience::Fine);
            }
            match k % 3 {
                0 => assert_eq!(s.obeyed(&cmd, &cmd, 0.5, 0.0, 48.0), Obedience::Fine),
                1 => assert_eq!(s.obeyed(&cmd, &cmd, 0.95, 0.0, 0.0), Obedience::Fine),
                _ => s.silent(),
            }
        }
        assert!(!s.given_up());
        // Without the break, the run reaches DISOBEY_CYCLES.
        let o: Vec<_> = (0..DISOBEY_CYCLES)
            .map(|_| s.obeyed(&cmd, &cmd, 0.5, 0.0, 0.0))
            .filter(|o| *o != Obedience::Fine)
            .collect();
        assert_eq!(o, [Obedience::Reenter]);
    }

    #[test]
    fn a_step_from_damping_to_a_stiff_command_is_not_judged() {
        let mut s = Supervisor::new(lim(), 144.0);
        let damping = JointCommand {
            kd_nm_s_per_rad: 2.0,
            ..Default::default()
        };
        let stiff = JointCommand {
            position_rad: 1.0,
            kp_nm_per_rad: 100.0,
            ..Default::default()
        };
        let pull = JointCommand {
            position_rad: 0.0,
            kp_nm_per_rad: 100.0,
            ..Default::default()
        };
        // The reply still carries the damped torque (0): one command later it is judged.
        for _ in 0..10 * DISOBEY_CYCLES {
            assert_eq!(s.obeyed(&damping, &stiff, 0.5, 0.0, 0.0), Obedience::Fine);
            // A reversal (+50 N·m before, −50 now) tells nothing either.
            assert_eq!(s.obeyed(&stiff, &pull, 0.5, 0.0, 0.0), Obedience::Fine);
        }
        assert!(!s.disobeying());
    }
}
