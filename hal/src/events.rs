//! The hal's safety events and `STATUS=` line, found by the supervisor thread (see
//! `keel_daemon::supervisor`) in the joint-state samples the hal publishes: it compares each
//! sample's flags, joint statuses and counters with the previous poll's and logs what changed,
//! once per occurrence and rate-limited. Nothing here runs on the cycle thread.

use ipc_types::services as svc;
use ipc_types::{HalCounters, JointStateSample, JointStatus, MAX_JOINTS, hal_flags, joint_flags};
use keel_daemon::supervisor::{EventLog, Level, Watch};
use keel_robot::RobotConfig;

/// One line per change of a joint's or the hal's condition.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Watchdog,
    Resumed,
    HoldEnded,
    JointLost,
    JointsBack,
    Silent,
    Answers,
    BadFrames,
    SendErrors,
    NonFinite,
    BeyondLimits,
    Implausible,
    Reentry,
    DriverFault,
    Foreign,
}

const KINDS: usize = 15;

/// The hal's [`Watch`]: opens its own reader of the joint states.
pub struct HalWatch {
    states: Option<(
        iceoryx2::node::Node<iceoryx2::prelude::ipc::Service>,
        svc::BoardReader<JointStateSample>,
    )>,
    instance: String,
    names: Vec<String>,
    last: Option<JointStateSample>,
    /// Consecutive polls each joint was not fresh.
    silent_polls: [u8; MAX_JOINTS],
    /// Joints reported as not answering (until they answer again).
    reported: [bool; MAX_JOINTS],
    events: EventLog,
}

impl HalWatch {
    /// A watch of the hal of `robot` on `instance`.
    pub fn new(robot: &RobotConfig, instance: &str) -> Self {
        Self {
            states: None,
            instance: instance.to_string(),
            names: robot
                .joints
                .iter()
                .map(|j| {
                    let bus = &robot.buses[j.bus];
                    format!(
                        "`{}` (bus `{}`, CAN id {})",
                        j.name, bus.interface, j.can_id
                    )
                })
                .collect(),
            last: None,
            silent_polls: [0; MAX_JOINTS],
            reported: [false; MAX_JOINTS],
            events: EventLog::new("hal", KINDS),
        }
    }

    fn log(&mut self, kind: Kind, line: impl FnOnce() -> String) {
        let level = match kind {
            Kind::Resumed | Kind::JointsBack | Kind::Answers => Level::Info,
            _ => Level::Warn,
        };
        self.events.log(kind as usize, level, line);
    }

    /// Logs what changed from `prev` to `now`.
    fn compare(&mut self, prev: &JointStateSample, now: &JointStateSample) {
        let (p, c): (HalCounters, HalCounters) = (prev.counters, now.counters);
        let rose = |bit: u32| now.hal_flags & bit != 0 && prev.hal_flags & bit == 0;
        let fell = |bit: u32| now.hal_flags & bit == 0 && prev.hal_flags & bit != 0;
        if c.watchdog_trips > p.watchdog_trips {
            let holding = now.hal_flags & hal_flags::HOLDING != 0;
            self.log(Kind::Watchdog, || {
                format!(
                    "watchdog tripped (trip {}): no fresh command, {}",
                    c.watchdog_trips,
                    if holding {
                        "holding the last measured pose"
                    } else {
                        "damping every joint"
                    }
                )
            });
        }
        if fell(hal_flags::HOLDING) && now.hal_flags & hal_flags::DAMPING != 0 {
            self.log(Kind::HoldEnded, || {
                "hold ended without a controller: damping every joint".into()
            });
        }
        if (fell(hal_flags::DAMPING) || fell(hal_flags::HOLDING))
            && now.hal_flags & (hal_flags::DAMPING | hal_flags::HOLDING) == 0
        {
            self.log(Kind::Resumed, || "commands arrive again".into());
        }
        if rose(hal_flags::JOINT_LOST) || c.joint_loss_trips > p.joint_loss_trips {
            self.log(Kind::JointLost, || {
                "a joint stayed silent for the watchdog's cycles: damping every joint".into()
            });
        }
        if fell(hal_flags::JOINT_LOST) {
            self.log(Kind::JointsBack, || {
                "every joint answers again: commands pass".into()
            });
        }
        // A single late reply is routine on a loaded bus (counted in `stale_replies`); a motor
        // is reported once it is still silent at the next poll too.
        let n = (now.joint_count as usize)
            .min(MAX_JOINTS)
            .min(self.names.len());
        let (mut silent, mut back) = (Vec::new(), Vec::new());
        for i in 0..n {
            if now.joints[i].status() == JointStatus::Fresh {
                self.silent_polls[i] = 0;
                if std::mem::take(&mut self.reported[i]) {
                    back.push(self.names[i].as_str());
                }
            } else {
                self.silent_polls[i] = self.silent_polls[i].saturating_add(1);
                if self.silent_polls[i] >= 2 && !self.reported[i] {
                    self.reported[i] = true;
                    silent.push(self.names[i].as_str());
                }
            }
        }
        let (silent, back) = (silent.join(", "), back.join(", "));
        if !silent.is_empty() {
            self.log(Kind::Silent, || format!("not answering: motor {silent}"));
        }
        if !back.is_empty() {
            self.log(Kind::Answers, || format!("answering again: motor {back}"));
        }
        let bad = (c.frames_malformed + c.frames_unknown)
            .saturating_sub(p.frames_malformed + p.frames_unknown);
        if bad > 0 {
            self.log(Kind::BadFrames, || {
                format!(
                    "{bad} malformed or unknown frame(s) dropped (totals {} malformed, {} unknown)",
                    c.frames_malformed, c.frames_unknown
                )
            });
        }
        let names = self.names.clone();
        let names_with = |bit: u8| {
            (0..n)
                .filter(|i| now.joints[*i].flags & bit != 0)
                .map(|i| names[i].as_str())
                .collect::<Vec<_>>()
                .join(", ")
        };
        if c.nonfinite_commands > p.nonfinite_commands
            && prev.hal_flags & hal_flags::NON_FINITE == 0
        {
            self.log(Kind::NonFinite, || {
                format!(
                    "the controller sent a NaN or infinite command (total {}): refused, damping every joint",
                    c.nonfinite_commands
                )
            });
        }
        if c.beyond_limits > p.beyond_limits && prev.hal_flags & hal_flags::BEYOND_LIMITS == 0 {
            let who = names_with(joint_flags::BEYOND_LIMITS);
            self.log(Kind::BeyondLimits, || {
                format!("measured beyond its position limits, damped: {who}")
            });
        }
        if c.implausible_replies > p.implausible_replies {
            let who = names_with(joint_flags::IMPLAUSIBLE);
            let k = c.implausible_replies - p.implausible_replies;
            self.log(Kind::Implausible, || {
                format!(
                    "{k} implausible repl(ies) (total {}: a position outside the limits or a jump no motor makes): {who}",
                    c.implausible_replies
                )
            });
        }
        if c.motor_mode_reentries > p.motor_mode_reentries {
            let who = names_with(joint_flags::DISOBEYING);
            self.log(Kind::Reentry, || {
                format!(
                    "driver ignores its commands (out of motor mode?): \"enter motor mode\" sent again (total {}): {who}",
                    c.motor_mode_reentries
                )
            });
        }
        if rose(hal_flags::DRIVER_FAULT) {
            let who = {
                let d = names_with(joint_flags::DISOBEYING);
                let i = names_with(joint_flags::IMPLAUSIBLE);
                [d, i]
                    .into_iter()
                    .filter(|s| !s.is_empty())
                    .collect::<Vec<_>>()
                    .join(", ")
            };
            self.log(Kind::DriverFault, || {
                format!("gave up on a driver (disobeying or implausible replies), damping every joint until the hal restarts: {who}")
            });
        }
        if c.foreign_commands > p.foreign_commands
            && prev.hal_flags & hal_flags::FOREIGN_COMMAND == 0
        {
            self.log(Kind::Foreign, || {
                "commands for another robot description (fingerprint differs): dropped; the controller runs another robot config".into()
            });
        }
        let refused = c.send_errors.saturating_sub(p.send_errors);
        if refused > 0 {
            self.log(Kind::SendErrors, || {
                format!(
                    "the bus refused {refused} frame(s) (total {}): interface down or its buffer full",
                    c.send_errors
                )
            });
        }
    }
}

impl Watch for HalWatch {
    fn poll(&mut self) {
        if self.states.is_none() {
            let Ok(node) = svc::node(&self.instance) else {
                return;
            };
            let Ok(reader) = svc::BoardReader::open(&node, svc::JOINT_STATE) else {
                return;
            };
            self.states = Some((node, reader));
        }
        let now = match &self.states {
            Some((_, r)) => r.read(),
            None => return,
        };
        if now.header.seq == 0 {
            return;
        }
        if let Some(prev) = self.last
            && prev.header.seq != now.header.seq
        {
            self.compare(&prev, &now);
        }
        self.last = Some(now);
    }

    fn events(&mut self) -> &mut EventLog {
        &mut self.events
    }

    fn status(&mut self) -> String {
        let Some(s) = self.last else {
            return "starting".into();
        };
        let c = s.counters;
        let mode = if s.hal_flags & hal_flags::JOINT_LOST != 0 {
            "joint lost, damping"
        } else if s.hal_flags & hal_flags::HOLDING != 0 {
            "no controller, holding"
        } else if s.hal_flags & hal_flags::DAMPING != 0 {
            "no controller, damping"
        } else {
            "commanded"
        };
        format!(
            "{mode}; cycles {}, frames tx {} rx {}, stale replies {}, watchdog trips {}, joint losses {}, malformed {}, unknown {}, send errors {}",
            c.cycles,
            c.frames_tx,
            c.frames_rx,
            c.stale_replies,
            c.watchdog_trips,
            c.joint_loss_trips,
            c.frames_malformed,
            c.frames_unknown,
            c.send_errors
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_watchdog_trip_and_a_silent_motor_are_noticed_once_each() {
        let r = RobotConfig::reference();
        let mut w = HalWatch::new(&r, "unused");
        let mut a = JointStateSample {
            joint_count: r.joints.len() as u32,
            ..Default::default()
        };
        a.header.seq = 1;
        let mut b = a;
        b.header.seq = 2;
        b.counters.watchdog_trips = 1;
        b.hal_flags = hal_flags::DAMPING;
        b.joints[3].status = JointStatus::Stale as u8;
        w.compare(&a, &b);
        assert_eq!(
            w.events.limits()[Kind::Silent as usize].lines_in_window(),
            0,
            "one late reply is not a silent motor"
        );
        let mut b2 = b;
        b2.header.seq = 3;
        w.compare(&b, &b2);
        let b = b2;
        let lines = |w: &HalWatch| -> Vec<u32> {
            w.events
                .limits()
                .iter()
                .map(|l| l.lines_in_window())
                .collect()
        };
        let admitted = lines(&w);
        assert_eq!(admitted[Kind::Watchdog as usize], 1);
        assert_eq!(admitted[Kind::Silent as usize], 1);
        assert_eq!(admitted[Kind::Resumed as usize], 0);
        // The same condition again is no new occurrence.
        let mut c = b;
        c.header.seq = 4;
        w.compare(&b, &c);
        assert_eq!(admitted, lines(&w));
    }
}
