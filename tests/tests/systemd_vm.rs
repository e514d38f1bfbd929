//! The package's systemd units under a real systemd as PID 1: `scripts/vcan-vm --systemd` boots a
//! Debian root file system (debootstrap, cached) in a VM, installs the .deb that
//! `scripts/build-deb` makes with `dpkg -i`, and runs `tests/hil/systemd.sh` there, which drives
//! systemctl on a simulated robot computer (keel-plant on the shared-memory bus, loops at
//! 200 Hz) and writes what it saw. One VM run, judged by two tests:
//!
//! `units_under_systemd_...` (in the suite):
//! - `active` only after READY: a hal without motors never becomes active, a controller without
//!   a hal stays `activating`, and each unit entered `active` after its process started;
//! - the daemons run as the `keel` user with exactly CAP_SYS_NICE and CAP_IPC_LOCK (effective,
//!   permitted, ambient, bounding), a SCHED_FIFO thread and locked memory; the plant with none;
//! - `kill -9` of the controller: systemd restarts it, and every joint was damped meanwhile;
//! - `kill -STOP` of the controller: systemd's watchdog fires once, it is restarted, the hal
//!   damped meanwhile;
//! - `kill -9` of the hal: systemd restarts it, the controller (not restarted) reports the hal
//!   lost, and a hal answers again (and a controller's restart leaves the hal running);
//! - `kill -9` of the controller with `on_controller_loss = "hold"`: the hal held meanwhile;
//! - a member of group keel reads the telemetry rings and cannot command; others read nothing;
//! - the journal holds the lines of each of those events, one per occurrence (no trip twice),
//!   and systemd's watchdog fired for the stopped controller only (not on a clean stop);
//! - when the robot stood at a kill: the restarted controller balances it again, and with hold
//!   it did not fall from the kill to a second after the new controller was active. Under TCG
//!   on a loaded machine the loops overrun and the robot may fall before any kill; then these
//!   are not judged, and the test says so.
//!
//! `a_restarted_controller_does_not_balance_a_fallen_robot` (in the suite): a controller restarted
//! on a robot that fell while its joints were damped (a `kill -9` or `kill -STOP` of the
//! controller) must report `fault` (`NotStanding`) and command nothing. The plant hangs in its
//! harness until the first balance command, so the robot stands at each kill; one that fell
//! before the kill, while the first controller balanced, is the known limit (its legs stay in a
//! standing pose, and only an IMU would tell) and is reported `NOT JUDGED`.

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;

/// The guest's observations: facts.txt, one `NAME VALUE...` line each.
struct Facts(Vec<(String, String)>);

impl Facts {
    fn read(path: &Path) -> Self {
        let text = std::fs::read_to_string(path)
            .unwrap_or_else(|e| panic!("{}: {e} (the guest wrote nothing)", path.display()));
        Facts(
            text.lines()
                .map(|l| {
                    let (k, v) = l.split_once(' ').unwrap_or((l, ""));
                    (k.to_string(), v.trim().to_string())
                })
                .collect(),
        )
    }
    fn get(&self, key: &str) -> &str {
        self.0
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v.as_str())
            .unwrap_or_else(|| panic!("the guest did not record {key}"))
    }
    fn all(&self, key: &str) -> Vec<&str> {
        self.0
            .iter()
            .filter(|(k, _)| k == key)
            .map(|(_, v)| v.as_str())
            .collect()
    }
    /// The VALUE's fields as seconds.
    fn times(&self, key: &str) -> Vec<f64> {
        self.get(key)
            .split_whitespace()
            .map(|w| {
                w.parse()
                    .unwrap_or_else(|_| panic!("{key}: not a number: {w}"))
            })
            .collect()
    }
}

/// A journal line (`journalctl -o short-monotonic`): its time and text.
struct Line {
    t_s: f64,
    text: String,
}

fn journal(path: &Path) -> Vec<Line> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    text.lines()
        .filter_map(|l| {
            let rest = l.strip_prefix('[')?;
            let (t, text) = rest.split_once(']')?;
            Some(Line {
                t_s: t.trim().parse().ok()?,
                text: text.to_string(),
            })
        })
        .collect()
}

/// `keel stat --json` samples, each with its CLOCK_MONOTONIC time.
fn stat(path: &Path) -> Vec<Value> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    text.lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

fn t(v: &Value) -> f64 {
    v["monotonic_s"].as_f64().unwrap()
}
fn flags(v: &Value) -> Vec<&str> {
    v["hal"]["flags"]
        .as_array()
        .map(|a| a.iter().filter_map(Value::as_str).collect())
        .unwrap_or_default()
}
fn fell(v: &Value) -> bool {
    v["plant"]["fell"].as_bool().unwrap_or(false)
}
fn mode(v: &Value) -> &str {
    v["controller"]["mode"].as_str().unwrap_or("-")
}

/// The trip number of a hal's "watchdog tripped (trip N)" line.
fn trip_number(text: &str) -> Option<u64> {
    let n = text.split("watchdog tripped (trip ").nth(1)?;
    n.split(')').next()?.parse().ok()
}

/// The process id of a `DAEMON[PID]:` journal line (`daemon`: `keel-hal`, `keel-controller`).
fn pid_of(daemon: &str, text: &str) -> Option<u32> {
    let n = text.split(&format!(" {daemon}[")).nth(1)?;
    n.split(']').next()?.parse().ok()
}

/// The lines `daemon` logged from `t_s` on, by the process of it that logged last before
/// `t_s` (the one that saw a kill at `t_s`), up to that process's end: a rate-limited line
/// may come out after the observation window (the one the limit held back, written when its
/// window ends or on the way down).
fn lines_of_process<'a>(lines: &'a [Line], daemon: &str, t_s: f64) -> Vec<&'a Line> {
    let pid = lines
        .iter()
        .rev()
        .filter(|l| l.t_s < t_s)
        .find_map(|l| pid_of(daemon, &l.text));
    lines
        .iter()
        .filter(|l| l.t_s >= t_s && pid.is_some() && pid_of(daemon, &l.text) == pid)
        .collect()
}

fn is_root() -> bool {
    use std::os::unix::fs::MetadataExt;
    std::fs::metadata("/proc/self").map(|m| m.uid()).ok() == Some(0)
}

/// Runs the VM once for both tests: its output directory, or why it was skipped.
fn vm_run() -> Result<&'static Path, &'static str> {
    static RUN: std::sync::OnceLock<Result<PathBuf, &'static str>> = std::sync::OnceLock::new();
    let run = RUN.get_or_init(|| {
        // (To judge a previous run's outputs again: KEEL_SYSTEMD_VM_OUT=DIR.)
        if let Some(dir) = std::env::var_os("KEEL_SYSTEMD_VM_OUT") {
            return Ok(PathBuf::from(dir));
        }
        if !is_root() {
            return Err("needs root: the VM's Debian root file system is built with debootstrap, \
                        which unpacks packages as root and runs their maintainer scripts in a chroot");
        }
        if Command::new("dpkg-deb").arg("--version").output().is_err() {
            return Err("dpkg-deb is not installed on this machine (the .deb cannot be built)");
        }
        let _lock = keel_tests::sim_lock();
        let root = keel_tests::workspace();
        let deb = keel_tests::build_deb();
        let out = std::env::temp_dir().join(format!("keel-{}", keel_tests::unique_instance("sysd")));
        std::fs::create_dir_all(&out).unwrap();
        let script = std::fs::read_to_string(root.join("tests/hil/systemd.sh")).unwrap();
        let status = Command::new(root.join("scripts/vcan-vm"))
            .current_dir(&root)
            .args(["--systemd", "--qemu", "fetched", "--accel", "auto", "--timeout", "1800"])
            .arg("--deb")
            .arg(&deb)
            .arg("--out")
            .arg(&out)
            .args(["--", "sh", "-c", &script])
            .status()
            .expect("run scripts/vcan-vm");
        assert!(
            status.success(),
            "the run inside the VM failed: {status} (outputs in {})",
            out.display()
        );
        Ok(out)
    });
    run.as_ref().map(PathBuf::as_path).map_err(|e| *e)
}

/// The VM run's output directory, or None (having said why) when it was skipped.
fn vm_outputs() -> Option<&'static Path> {
    vm_run().map_err(|why| eprintln!("SKIPPED: {why}")).ok()
}

/// The last sample before `t_s`: whether the robot stood then.
fn stood_at(s: &[Value], t_s: f64) -> bool {
    s.iter()
        .rev()
        .find(|v| t(v) < t_s)
        .is_some_and(|v| !fell(v))
}

#[test]
fn units_under_systemd_start_on_ready_restart_after_kills_and_log_each_event() {
    let Some(out) = vm_outputs() else { return };
    let facts = Facts::read(&out.join("facts.txt"));
    let lines = journal(&out.join("journal.txt"));
    let o = out.display();

    assert_eq!(facts.get("config_buses"), "4", "{o}");
    assert_eq!(facts.get("config_harness"), "1", "{o}");
    // Its robot is the simulated plant: positions reported, not refused (docs/safety.md).
    assert_eq!(
        facts.get("config_implausible"),
        "implausible_positions = \"report\"",
        "{o}"
    );
    // The shipped config's whole-law torque cap is what the units run with here.
    assert_eq!(
        facts.get("config_torque_cap"),
        "torque_cap = \"whole_law\"",
        "{o}"
    );
    assert!(facts.get("keel_user").starts_with("keel:"), "{o}");

    // READY gates `active`.
    assert_ne!(facts.get("hal_without_motors_start_rc"), "0", "{o}");
    assert_eq!(facts.get("hal_without_motors_active_enter"), "0", "{o}");
    assert_eq!(
        facts.get("controller_without_hal_state"),
        "activating start",
        "a controller without joint states must not be active ({o})"
    );
    assert_eq!(facts.get("hal_start_rc"), "0", "{o}");
    assert_eq!(facts.get("controller_state"), "active", "{o}");
    let (hal_exec, hal_active) = (
        facts.times("hal_exec_start")[0],
        facts.times("hal_active_enter")[0],
    );
    let (c_exec, c_active) = (
        facts.times("controller_exec_start")[0],
        facts.times("controller_active_enter")[0],
    );
    assert!(hal_active > hal_exec, "{hal_exec} {hal_active}");
    // (The controller is READY with its first joint state, which may come before the hal's
    // supervisor has sent READY: both after the hal's process started.)
    assert!(
        c_active > c_exec && c_active > hal_exec,
        "{c_exec} {c_active} {hal_exec}"
    );
    assert!(
        facts.get("hal_status").starts_with("commanded"),
        "{}",
        facts.get("hal_status")
    );

    // Privileges: the keel user, exactly CAP_SYS_NICE (23) and CAP_IPC_LOCK (14), SCHED_FIFO.
    let keel_uid = facts
        .get("keel_user")
        .split(':')
        .nth(2)
        .unwrap()
        .to_string();
    assert_ne!(keel_uid, "0");
    let two = format!("{:016x}", (1u64 << 23) | (1u64 << 14));
    for d in ["keel-hal", "keel-controller"] {
        assert_eq!(
            facts.get(&format!("{d}_uid")),
            format!("{keel_uid} {keel_uid}"),
            "{d}"
        );
        let caps = facts.get(&format!("{d}_caps"));
        for set in ["CapPrm", "CapEff", "CapBnd", "CapAmb"] {
            assert!(caps.contains(&format!("{set}:{two}")), "{d} {set}: {caps}");
        }
        let threads = facts.all(&format!("{d}_thread"));
        assert!(
            threads
                .iter()
                .any(|t| t.split_whitespace().nth(1) == Some("1")),
            "{d}: no SCHED_FIFO thread: {threads:?}"
        );
        let vmlck: u64 = facts.get(&format!("{d}_vmlck")).parse().unwrap();
        assert!(vmlck > 0, "{d}: memory not locked");
    }
    assert_eq!(
        facts.get("keel-plant_uid"),
        format!("{keel_uid} {keel_uid}")
    );
    assert!(
        facts
            .get("keel-plant_caps")
            .contains("CapEff:0000000000000000")
    );
    // (Its scheduling comes from the unit, CPUSchedulingPolicy=fifo, priority 85.)
    let threads = facts.all("keel-plant_thread");
    assert!(
        threads
            .iter()
            .any(|t| t.split_whitespace().take(3).collect::<Vec<_>>()[1..] == ["1", "85"]),
        "keel-plant: not at SCHED_FIFO 85: {threads:?}"
    );

    // Shared memory: the rings are the keel user's to write and its group's to read; a member
    // of the group reads the telemetry (not the iceoryx2 boards) and cannot command; anyone
    // else reads nothing.
    assert_eq!(facts.get("ring_mode"), "640 keel keel", "{o}");
    let err = |f: &str| std::fs::read_to_string(out.join(f)).unwrap_or_default();
    assert_eq!(
        facts.get("monitor_stat_rc"),
        "0",
        "keel stat as a member of group keel: {}",
        err("stat-monitor.err")
    );
    let monitor = stat(&out.join("stat-monitor.jsonl"));
    let last = monitor
        .last()
        .expect("keel stat as a member of group keel printed nothing");
    assert!(
        last["controller"]["rate_hz"].as_f64().unwrap_or(0.0) > 0.0,
        "{last}"
    );
    assert!(
        last["joints"].is_null() && last["boards"].is_string(),
        "{last}"
    );
    assert_ne!(
        facts.get("stranger_stat_rc"),
        "0",
        "a user outside group keel read the telemetry"
    );
    assert!(
        err("stat-stranger.err").contains("Permission denied"),
        "{}",
        err("stat-stranger.err")
    );
    assert!(
        facts.get("monitor_teleop_rc") != "0" && err("teleop-monitor.err").contains("iceoryx2"),
        "a member of group keel sent velocity commands, or failed for another reason: {}",
        err("teleop-monitor.err")
    );

    // Each kill: [kill time, new process started, new process active, NRestarts].
    let restarted = |name: &str| {
        let v = facts.times(name);
        let kept = facts.get(&format!("{name}_peer_pid_kept"));
        assert_eq!(
            kept, "1",
            "{name}: the other daemon was restarted too ({o})"
        );
        assert!(
            v.len() == 4 && v[2] > v[0],
            "{name} was not restarted: {v:?} ({o})"
        );
        assert!(v[3] >= 1.0, "{name}: NRestarts {}", v[3]);
        v
    };
    // The journal's lines of one kind in a kill's window: at least one, the first after the
    // kill and before the new process was active.
    let logged = |name: &str, what: &str, by: f64| {
        let w = facts.times(&format!("window_{name}"));
        let hits: Vec<&Line> = lines
            .iter()
            .filter(|l| l.t_s >= w[0] && l.t_s <= w[1] && l.text.contains(what))
            .collect();
        assert!(
            hits.first().is_some_and(|l| l.t_s <= by),
            "{name}: no journal line '{what}' between the kill and {by:.3} s: {:?} ({o})",
            hits.iter().map(|l| &l.text).collect::<Vec<_>>()
        );
        hits.len()
    };
    // The hal's stat samples across a controller's replacement: the watchdog trip shows in a
    // sample after the kill (its trip counter moved), that sample and each after it carry
    // `flag`, and the first that does not comes after the new process started: no command
    // passed in between.
    // Returns the samples, and whether commands passed at the kill: a controller that
    // commanded nothing then (it found the robot lying down: `NotStanding`) leaves no watchdog
    // to trip; then every joint must have been damped from the kill until the new process.
    let gap_flagged = |file: &str, kill: &[f64], flag: &str| {
        let s = stat(&out.join(file));
        let at_kill = s.iter().rev().find(|v| t(v) < kill[0]).cloned();
        if at_kill
            .as_ref()
            .is_some_and(|v| flags(v).contains(&"damping"))
        {
            for v in s.iter().filter(|v| t(v) >= kill[0] && t(v) <= kill[1]) {
                assert!(
                    flags(v).contains(&"damping"),
                    "{file}: not damping at {:.3} s, while no controller ran: {v}",
                    t(v)
                );
            }
            eprintln!("{file}: the hal damped already at the kill (no commands: {at_kill:?})");
            return (s, false);
        }
        let trips = |v: &Value| v["hal"]["watchdog_trips"].as_u64().unwrap_or(0);
        let before = s.iter().rev().find(|v| t(v) < kill[0]).map_or(0, trips);
        let tripped = s
            .iter()
            .position(|v| t(v) > kill[0] && trips(v) > before)
            .unwrap_or_else(|| panic!("{file}: no watchdog trip after the kill ({o})"));
        // (A joint lost for a few cycles, the plant late under the emulated CPU, damps every
        // joint and suspends a hold: that is not commands passing.)
        let resumed = s[tripped..]
            .iter()
            .find(|v| !flags(v).contains(&flag) && !flags(v).contains(&"joint_lost"));
        assert!(
            flags(&s[tripped]).contains(&flag),
            "{file}: the trip is not {flag}: {:?}",
            flags(&s[tripped])
        );
        if let Some(v) = resumed {
            assert!(
                t(v) > kill[1],
                "{file}: commands passed at {:.3} s, before the new process started at {:.3} s",
                t(v),
                kill[1]
            );
        }
        eprintln!(
            "{file}: tripped {:.3} s after the kill, {flag} until {}",
            t(&s[tripped]) - kill[0],
            resumed.map_or("the end".into(), |v| format!(
                "{:.3} s after it",
                t(v) - kill[0]
            ))
        );
        (s, true)
    };
    // The hal's watchdog trip that the kill caused (its number: the trip counter of the first
    // sample in the gap) is in the journal: on a line of its own, or, when trips before it used
    // up the rate limit, in the line the limit held back and wrote when its window ended or
    // the hal stopped (the latest trip, "(held back … by the rate limit …)"), or in a later
    // trip's line.
    let trip_logged = |name: &str, s: &[Value], kill: &[f64], what: &str| {
        let first = s
            .iter()
            .find(|v| t(v) > kill[0] + 0.2)
            .unwrap_or_else(|| panic!("{name}: no sample after the kill"));
        let trip = first["hal"]["watchdog_trips"].as_u64().unwrap();
        // The hal that saw the kill (its trip counter is its own), up to its end.
        let numbers: Vec<u64> = lines_of_process(&lines, "keel-hal", kill[0])
            .into_iter()
            .filter(|l| l.text.contains(what))
            .filter_map(|l| trip_number(&l.text))
            .collect();
        assert!(
            numbers.iter().any(|&n| n >= trip),
            "{name}: trip {trip} not in the journal ('{what}': trips {numbers:?}) ({o})"
        );
    };
    let mut not_judged = Vec::new();

    // kill -9 of the controller, damping.
    let c9 = restarted("c9");
    let (s, commanded) = gap_flagged("stat-c9.jsonl", &c9, "damping");
    logged(
        "c9",
        "keel-controller.service: Main process exited, code=killed, status=9/KILL",
        c9[1],
    );
    if commanded {
        trip_logged("c9", &s, &c9, "no fresh command, damping every joint");
    } else {
        not_judged.push("c9: no commands at the kill (the robot lay down), so no trip");
    }
    let end = s.last().cloned().unwrap_or_default();
    if !stood_at(&s, c9[0]) {
        not_judged.push("c9: the robot had fallen before the kill");
    } else if !fell(&end) {
        assert_eq!(mode(&end), "balancing", "c9: not balancing again: {end}");
        assert!(flags(&end).is_empty(), "c9: {end}");
    }

    // kill -STOP of the controller: systemd's watchdog, SIGABRT, a restart.
    let cs = restarted("cstop");
    let (s, commanded) = gap_flagged("stat-cstop.jsonl", &cs, "damping");
    assert_eq!(
        logged("cstop", "keel-controller.service: Watchdog timeout", cs[1]),
        1,
        "systemd's watchdog fired more than once ({o})"
    );
    if commanded {
        trip_logged("cstop", &s, &cs, "no fresh command, damping every joint");
    } else {
        not_judged.push("cstop: no commands at the kill (the robot lay down), so no trip");
    }

    // kill -9 of the hal.
    let h9 = restarted("h9");
    logged(
        "h9",
        "keel-hal.service: Main process exited, code=killed, status=9/KILL",
        h9[1],
    );
    logged("h9", "the hal is lost", h9[1]);
    assert!(
        lines_of_process(&lines, "keel-controller", h9[0])
            .iter()
            // (Not "… until a hal answers again", the line of the loss.)
            .any(|l| l.text.contains("controller: a hal answers again")),
        "h9: the controller never logged the new hal ({o})"
    );
    let s = stat(&out.join("stat-h9.jsonl"));
    let end = s.last().cloned().unwrap_or_default();
    assert!(
        t(&end) > h9[2],
        "no stat sample after the new hal was active ({o})"
    );
    if !stood_at(&s, h9[0]) {
        not_judged.push("h9: the robot had fallen before the kill");
    } else if !fell(&end) {
        assert_eq!(mode(&end), "balancing", "h9: not balancing again: {end}");
    }

    // kill -9 of the controller, hold.
    let ch = restarted("ch");
    assert!(facts.get("hold_config").contains("\"hold\""), "{o}");
    let (s, commanded) = gap_flagged("stat-ch.jsonl", &ch, "holding");
    if commanded {
        trip_logged(
            "ch",
            &s,
            &ch,
            "no fresh command, holding the last measured pose",
        );
        assert!(
            lines_of_process(&lines, "keel-hal", ch[0])
                .iter()
                .any(|l| l.text.contains("commands arrive again")),
            "ch: the hal never logged commands arriving again ({o})"
        );
    } else {
        not_judged.push("ch: no commands at the kill (the robot lay down), so no hold");
    }
    if !stood_at(&s, ch[0]) {
        not_judged.push("ch: the robot had fallen before the kill");
    } else {
        // Judged from the kill to a second after the new controller is active: the hold
        // through the gap, and balance taken up again. (Later, the emulated CPU's overruns can
        // drop a robot that balanced again, as before any kill: that is said, not judged.)
        let settled = ch[2] + 1.0;
        let held: Vec<&Value> = s.iter().filter(|v| t(v) <= settled).collect();
        assert!(
            held.iter().all(|v| !fell(v)),
            "the robot fell during a held restart ({o})"
        );
        let after = s
            .iter()
            .find(|v| t(v) > settled)
            .cloned()
            .unwrap_or_default();
        assert_eq!(
            mode(&after),
            "balancing",
            "ch: not balancing a second after the restart: {after}"
        );
        if let Some(v) = s.iter().find(|v| fell(v)) {
            eprintln!(
                "ch: the robot fell {:.2} s after the restarted controller was active, balancing \
                 again (not judged: the emulated CPU's overruns)",
                t(v) - ch[2]
            );
        }
    }

    // systemd's watchdog fired for the stopped controller only: never on a clean stop (each
    // fresh robot stops the units first), nor on a loop that runs.
    let dogs: Vec<&str> = lines
        .iter()
        .filter(|l| l.text.contains("Watchdog timeout"))
        .map(|l| l.text.as_str())
        .collect();
    assert_eq!(dogs.len(), 1, "systemd watchdog timeouts: {dogs:?} ({o})");

    // One journal line per occurrence: no watchdog trip of a hal is logged twice.
    let mut trips: Vec<(String, u64)> = lines
        .iter()
        .filter_map(|l| {
            let (who, _) = l.text.split_once("]: ")?;
            Some((who.to_string(), trip_number(&l.text)?))
        })
        .collect();
    let all = trips.len();
    trips.sort();
    trips.dedup();
    assert!(
        all > 0 && trips.len() == all,
        "a watchdog trip logged twice ({o})"
    );

    eprintln!(
        "systemd VM: from the kill to active again: controller {:.2} s (kill -9, damping), \
         {:.2} s (SIGSTOP, watchdog), {:.2} s (kill -9, hold); hal {:.2} s; restart started \
         {:.2}/{:.2}/{:.2}/{:.2} s after; the hal READY {:.2} s after its start",
        c9[2] - c9[0],
        cs[2] - cs[0],
        ch[2] - ch[0],
        h9[2] - h9[0],
        c9[1] - c9[0],
        cs[1] - cs[0],
        ch[1] - ch[0],
        h9[1] - h9[0],
        hal_active - hal_exec
    );
    if !not_judged.is_empty() {
        eprintln!(
            "NOT JUDGED (balance after a restart; the loops overran: {}): {not_judged:?}",
            facts.get("controller_status")
        );
    }
}

#[test]
fn a_restarted_controller_does_not_balance_a_fallen_robot() {
    let Some(out) = vm_outputs() else { return };
    let facts = Facts::read(&out.join("facts.txt"));
    let mut judged = 0;
    for name in ["c9", "cstop"] {
        let s = stat(&out.join(format!("stat-{name}.jsonl")));
        let times = facts.times(name);
        let (kill, active) = (times[0], times[2]);
        // A robot that fell while the first controller balanced (the emulated CPU's overruns)
        // keeps its legs in a standing pose, and no controller can tell that from the joints
        // (docs/deploy.md: the known limit, which needs an IMU). Judged: a robot that stood at
        // the kill and fell because its joints were damped, lying down when the new controller
        // came up.
        if !stood_at(&s, kill) {
            eprintln!("NOT JUDGED {name}: the robot had fallen before the kill (the known limit)");
            continue;
        }
        if stood_at(&s, active) {
            continue;
        }
        for v in s.iter().filter(|v| t(v) > active + 1.0 && fell(v)) {
            judged += 1;
            let said = format!(
                "at {:.2} s: mode {}, hal flags {:?}",
                t(v),
                mode(v),
                flags(v)
            );
            assert_eq!(mode(v), "fault", "{name}: a fallen robot balanced, {said}");
            assert!(
                flags(v).contains(&"damping"),
                "{name}: a fallen robot commanded, {said}"
            );
        }
    }
    if judged == 0 {
        eprintln!(
            "NOT JUDGED: no robot that stood at its kill lay down when its controller came up"
        );
    }
}
