//! Events at simulated instants: `keel sim --at SECONDS=COMMAND` shell commands (e.g. to take a
//! CAN interface down for a while) and a scenario's `[[command]]` velocity commands, published
//! on the command service as a teleop would (re-sent every [`RESEND_S`] of simulated time while
//! the command lasts). In lockstep the simulation is held at that instant (the hal waits before
//! its next cycle, see [`ipc_types::LockstepHold`]) until the shell command has finished or the
//! controller has acknowledged the velocity command, so the instant is exact and the result
//! does not depend on how long either takes; in real time the event happens as soon as the
//! monitor sees the instant pass.

use anyhow::{Context, bail};
use iceoryx2::node::Node;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use ipc_types::services as svc;
use ipc_types::{CommandAck, Header, LockstepHold, VelocityCommand};
use serde::Deserialize;

/// A scenario's velocity command is re-sent this often while it lasts (simulated time), s: well
/// inside the controller's command timeout, as a teleop would.
pub const RESEND_S: f64 = 0.25;

/// How long a held simulation waits for the controller to acknowledge a velocity command.
const ACK_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(10);

/// What happens at an event.
#[derive(Debug, Clone, PartialEq)]
pub enum Action {
    /// A shell command (`sh -c`).
    Shell(String),
    /// A velocity command to publish.
    Velocity(VelocityCommand),
}

/// One event.
#[derive(Debug, Clone, PartialEq)]
pub struct Event {
    /// Simulated time, s.
    pub at_s: f64,
    /// The hal cycle count at that time.
    pub cycle: u64,
    /// What happens.
    pub action: Action,
}

/// A scenario's `[[command]]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct CommandSpec {
    at_s: f64,
    #[serde(default)]
    vx: f64,
    #[serde(default)]
    vy: f64,
    #[serde(default)]
    yaw_rate: f64,
    #[serde(default)]
    gait: Option<String>,
    #[serde(default)]
    for_s: Option<f64>,
}

#[derive(Debug, Deserialize)]
struct CommandList {
    #[serde(default)]
    command: Vec<CommandSpec>,
}

/// The velocity-command events of scenario `text` (its `[[command]]` list; other tables are
/// the plant's) up to `duration_s`: each command re-sent every [`RESEND_S`] until the next
/// command, its `for_s` (then nothing: the teleop went quiet) or the end. `gaits` are the names
/// the controller knows; errors name the command and field.
pub fn velocity_events(
    text: &str,
    origin: &str,
    duration_s: f64,
    rate_hz: f64,
    gaits: &[String],
) -> anyhow::Result<Vec<Event>> {
    let list: CommandList =
        toml::from_str(text).with_context(|| format!("{origin}: [[command]]"))?;
    let mut specs = list.command;
    for (i, c) in specs.iter().enumerate() {
        let field = |f: &str| format!("{origin}: command[{i}].{f}");
        if !(c.at_s.is_finite() && c.at_s >= 0.0) {
            bail!("{}: must be a time ≥ 0 s, got {}", field("at_s"), c.at_s);
        }
        for (name, v) in [("vx", c.vx), ("vy", c.vy), ("yaw_rate", c.yaw_rate)] {
            if !v.is_finite() {
                bail!("{}: must be a finite number, got {v}", field(name));
            }
        }
        if let Some(f) = c.for_s
            && !(f.is_finite() && f > 0.0)
        {
            bail!(
                "{}: must be a positive number of seconds, got {f}",
                field("for_s")
            );
        }
        if let Some(g) = &c.gait
            && !gaits.iter().any(|k| k == g)
        {
            bail!(
                "{}: `{g}` is not a gait of the controller (known: {})",
                field("gait"),
                gaits.join(", ")
            );
        }
    }
    specs.sort_by(|a, b| a.at_s.total_cmp(&b.at_s));
    let mut events = Vec::new();
    let mut seq = 0u64;
    for (i, c) in specs.iter().enumerate() {
        let next = specs.get(i + 1).map_or(duration_s, |n| n.at_s);
        let end = c
            .for_s
            .map_or(next, |f| (c.at_s + f).min(next))
            .min(duration_s);
        let gait = match &c.gait {
            Some(g) => ipc_types::gait_name(g)
                .with_context(|| format!("{origin}: command[{i}].gait: `{g}` is too long"))?,
            None => [0; ipc_types::GAIT_NAME_LEN],
        };
        let mut t = c.at_s;
        loop {
            seq += 1;
            events.push(Event {
                at_s: t,
                cycle: ((t * rate_hz).round() as u64).max(1),
                action: Action::Velocity(VelocityCommand {
                    header: Header { seq, stamp_ns: 0 },
                    vx_m_s: c.vx,
                    vy_m_s: c.vy,
                    yaw_rate_rad_s: c.yaw_rate,
                    gait,
                    source_id: u64::from(std::process::id()),
                }),
            });
            t += RESEND_S;
            if t >= end - 1e-9 {
                break;
            }
        }
    }
    Ok(events)
}

/// Parses `--at` values (`SECONDS=COMMAND`), sorted by time; `rate_hz` turns times into cycles.
pub fn parse(values: &[String], rate_hz: f64) -> anyhow::Result<Vec<Event>> {
    let mut events = Vec::with_capacity(values.len());
    for v in values {
        let Some((t, cmd)) = v.split_once('=') else {
            bail!("--at {v}: expected SECONDS=COMMAND");
        };
        let at_s: f64 = t
            .trim()
            .parse()
            .with_context(|| format!("--at {v}: `{t}` is not a number of seconds"))?;
        if !(at_s.is_finite() && at_s > 0.0) {
            bail!("--at {v}: the time must be a positive number of seconds");
        }
        if cmd.trim().is_empty() {
            bail!("--at {v}: no command");
        }
        events.push(Event {
            at_s,
            cycle: ((at_s * rate_hz).round() as u64).max(1),
            action: Action::Shell(cmd.to_string()),
        });
    }
    events.sort_by(|a, b| a.at_s.total_cmp(&b.at_s));
    Ok(events)
}

/// The events of a run, and in lockstep the hold that makes them exact.
pub struct Events {
    list: Vec<Event>,
    next: usize,
    hold: Option<(svc::BoardWriter<LockstepHold>, Notifier<ipc::Service>)>,
    commands: Option<(svc::CommandPublisher, svc::BoardReader<CommandAck>)>,
    seq: u64,
    // Declared last: ports drop before their node.
    _node: Option<Node<ipc::Service>>,
}

impl Events {
    /// Prepares `list` for a run on `instance`; in lockstep holds the simulation at the first.
    pub fn new(instance: &str, mut list: Vec<Event>, lockstep: bool) -> anyhow::Result<Self> {
        list.sort_by_key(|e| e.cycle);
        let velocity = list.iter().any(|e| matches!(e.action, Action::Velocity(_)));
        let mut events = Self {
            list,
            next: 0,
            hold: None,
            commands: None,
            seq: 0,
            _node: None,
        };
        if events.list.is_empty() {
            return Ok(events);
        }
        let node = svc::node(instance)?;
        if velocity {
            let publisher = svc::CommandPublisher::open(&node)?;
            let acks = svc::BoardReader::<CommandAck>::open(&node, svc::CMD_VEL_ACK)?;
            events.commands = Some((publisher, acks));
        }
        if lockstep {
            let board = svc::BoardWriter::<LockstepHold>::open(&node, svc::LOCKSTEP_HOLD)?;
            let notifier = svc::notifier(&node, svc::LOCKSTEP_HOLD_EVENT)?;
            events.hold = Some((board, notifier));
            events.arm();
        }
        events._node = Some(node);
        Ok(events)
    }

    /// Holds at the next event (or releases, after the last).
    fn arm(&mut self) {
        if let Some((board, notifier)) = &self.hold {
            self.seq += 1;
            board.write(LockstepHold {
                header: Header {
                    seq: self.seq,
                    stamp_ns: ipc_types::monotonic_ns(),
                },
                hold_at_cycle: self.list.get(self.next).map_or(0, |e| e.cycle),
            });
            let _ = notifier.notify();
        }
    }

    /// Runs every event that is due, given the hal's cycle count and the simulated time (s).
    pub fn run_due(&mut self, hal_cycles: u64, sim_time_s: f64) -> anyhow::Result<()> {
        while let Some(e) = self.list.get(self.next) {
            let due = match self.hold {
                Some(_) => hal_cycles >= e.cycle,
                None => sim_time_s >= e.at_s - 1e-9,
            };
            if !due {
                return Ok(());
            }
            match &e.action {
                Action::Shell(command) => {
                    let st = std::process::Command::new("sh")
                        .arg("-c")
                        .arg(command)
                        .status()
                        .with_context(|| format!("--at {}: running `{command}`", e.at_s))?;
                    if !st.success() {
                        bail!("--at {}: `{command}` failed ({st})", e.at_s);
                    }
                }
                Action::Velocity(cmd) => {
                    let Some((publisher, acks)) = &self.commands else {
                        bail!("no command publisher");
                    };
                    let mut cmd = *cmd;
                    cmd.header.stamp_ns = ipc_types::monotonic_ns();
                    publisher.send(cmd)?;
                    if self.hold.is_some() {
                        // Held: the controller must have taken it before the next cycle.
                        let deadline = std::time::Instant::now() + ACK_TIMEOUT;
                        loop {
                            let a = acks.read();
                            if a.source_id == cmd.source_id && a.command_seq >= cmd.header.seq {
                                break;
                            }
                            if std::time::Instant::now() > deadline {
                                bail!(
                                    "the controller did not acknowledge the velocity command \
                                     at {} s within {ACK_TIMEOUT:?}",
                                    e.at_s
                                );
                            }
                            std::thread::sleep(std::time::Duration::from_millis(1));
                        }
                    }
                }
            }
            self.next += 1;
            self.arm();
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn events_parse_sorted_into_cycles_and_bad_ones_are_named() {
        let e = parse(
            &[
                "3.5=ip link set vcan1 up".into(),
                "3=ip link set vcan1 down".into(),
            ],
            1000.0,
        )
        .unwrap();
        assert_eq!(e[0].cycle, 3000);
        assert_eq!(e[0].action, Action::Shell("ip link set vcan1 down".into()));
        assert_eq!(e[1].cycle, 3500);
        for bad in ["3", "x=ls", "-1=ls", "2="] {
            let err = parse(&[bad.into()], 1000.0).unwrap_err().to_string();
            assert!(err.contains(bad), "{bad}: {err}");
        }
    }

    #[test]
    fn scenario_commands_are_resent_until_the_next_one_or_their_end() {
        let gaits = ["slow".to_string(), "walk".to_string()];
        let text = r#"
            [[push]]
            kind = "impulse"
            start_s = 1.0
            duration_s = 0.1
            force_n = [10.0, 0.0]
            [[command]]
            at_s = 2.0
            vx = 0.1
            for_s = 0.5
            [[command]]
            at_s = 1.0
            vx = 0.3
            gait = "walk"
        "#;
        let e = velocity_events(text, "s.toml", 10.0, 1000.0, &gaits).unwrap();
        let times: Vec<f64> = e.iter().map(|e| e.at_s).collect();
        // 1.0 until 2.0 every 0.25 s, then 2.0 and 2.25 (for 0.5 s), then silence.
        assert_eq!(times, [1.0, 1.25, 1.5, 1.75, 2.0, 2.25]);
        let Action::Velocity(c) = e[0].action else {
            panic!()
        };
        assert_eq!((c.vx_m_s, ipc_types::gait_str(&c.gait)), (0.3, "walk"));
        assert_eq!(e[0].cycle, 1000);
        let seqs: Vec<u64> = e
            .iter()
            .map(|e| match e.action {
                Action::Velocity(c) => c.header.seq,
                _ => 0,
            })
            .collect();
        assert_eq!(seqs, [1, 2, 3, 4, 5, 6], "every send is a new sample");
        let bad = "[[command]]\nat_s = 1.0\ngait = \"run\"\n";
        let err = velocity_events(bad, "s.toml", 10.0, 1000.0, &gaits).unwrap_err();
        assert!(err.to_string().contains("command[0].gait"), "{err}");
        let bad = "[[command]]\nat_s = 1.0\nspeed = 2.0\n";
        let err = velocity_events(bad, "s.toml", 10.0, 1000.0, &gaits).unwrap_err();
        assert!(format!("{err:#}").contains("speed"), "{err:#}");
    }
}
