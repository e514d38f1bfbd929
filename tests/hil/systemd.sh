# The units under a real systemd, executed inside `scripts/vcan-vm --systemd --deb keel_*.deb`
# (Debian root, systemd PID 1, the package installed with dpkg -i). Drives systemctl and writes
# what it saw under $KEEL_OUT for tests/tests/systemd_vm.rs to judge; it judges nothing itself
# and goes on after a step that went wrong, so that the test names what failed:
#   facts.txt      one line per observation: `NAME VALUE...` (times: seconds of CLOCK_MONOTONIC)
#   stat-NAME.jsonl  `keel stat --json` (every 0.1 s) across each kill; stat-monitor.jsonl
#                    as a member of group keel
#   journal.txt    journalctl -o short-monotonic of the keel units (systemd's lines included)
#   status-NAME.txt  systemctl status after each step
# The robot is simulated (keel-plant) on the shared-memory bus: the package's robot.toml with
# its buses moved to shm: and its loops at 200 Hz (an emulated CPU, TCG, keeps no 1 kHz loop:
# at 1 kHz the hal ran at 200-900 Hz, the watchdog tripped hundreds of times and the robot fell
# before anything was killed), real-time settings still required.
set -u
out=${KEEL_OUT:?}
fact() { echo "$*" >>"$out/facts.txt"; }
mono() { cut -d' ' -f1 /proc/uptime; }
prop() { systemctl show -p "$2" --value "$1"; }
# A unit's timestamps (CLOCK_MONOTONIC µs) as seconds.
mono_prop() { awk -v u="$(prop "$1" "$2")" 'BEGIN { printf "%.3f", u / 1e6 }'; }
status() { systemctl status --no-pager -n 0 keel-plant keel-hal keel-controller >"$out/status-$1.txt" 2>&1; }
# Waits (at most $3 s) until unit $1's MainPID differs from $2 and the unit is active.
wait_new_active() {
    n=0
    while [ "$n" -lt $(($3 * 10)) ]; do
        pid=$(prop "$1" MainPID)
        if [ "$pid" != 0 ] && [ "$pid" != "$2" ] && [ "$(systemctl is-active "$1")" = active ]; then
            return 0
        fi
        sleep 0.1
        n=$((n + 1))
    done
    return 1
}
# keel stat as the service user, started again whenever it ends (it does when the instance
# stops publishing for 2 s, as while a hal restarts); returns once samples arrive.
stat_start() { # NAME
    : >"$out/stat-$1.jsonl"
    (
        child=
        trap 'kill "$child" 2>/dev/null; exit 0' TERM
        while :; do
            setpriv --reuid=keel --regid=keel --init-groups keel stat --json --interval 0.1 \
                --config /etc/keel/robot.toml >>"$out/stat-$1.jsonl" 2>>"$out/stat-$1.err" &
            child=$!
            wait "$child"
            sleep 0.2
        done
    ) &
    stat_pid=$!
    n=0
    while [ "$(wc -l <"$out/stat-$1.jsonl")" -lt 5 ] && [ "$n" -lt 600 ]; do
        sleep 0.1
        n=$((n + 1))
    done
}
stat_stop() {
    kill "$stat_pid" 2>/dev/null
    wait "$stat_pid" 2>/dev/null
}
# A fresh robot, standing: every unit stopped, the plant started anew, then the controller
# (which pulls in the hal).
fresh_stack() {
    systemctl stop keel-controller keel-hal keel-plant
    systemctl reset-failed keel-controller keel-hal keel-plant 2>/dev/null
    systemctl start keel-plant
    # (The controller waits for a hal without a start timeout: bound it here.)
    timeout 60 systemctl start keel-controller || fact "$1_start_failed 1"
    # (Balancing from the first states takes a moment.)
    sleep 3
}
# The window of a kill's observation, [kill, now]: its journal lines are counted.
window() { fact "window_$1 $2 $(mono)"; }

cfg=/etc/keel/robot.toml
# (And the plant's drivers get 500 ms to answer "enter motor mode", not 50: under TCG a loaded
# plant once took longer, and the hal refused to start.)
sed -i 's/^interface = "\(can[0-9]*\)"/interface = "shm:\1"/; s/^rate_hz = .*/rate_hz = 200.0/' "$cfg"
sed -i 's/^\[hal\]$/[hal]\nstartup_reply_timeout_ms = 500.0/' "$cfg"
# (The plant's stance legs follow the CoM by inverse kinematics, faster than motors and past
# their limits in a fall: its readings are reported, not refused, as in every simulated run.
# The shipped whole-law torque cap stays.)
sed -i 's/^implausible_positions = .*/implausible_positions = "report"/' "$cfg"
fact config_implausible "$(grep '^implausible_positions' "$cfg")"
# The robot hangs in a harness until the controller's first balance command, as a real robot is
# started: under TCG the hal takes seconds to be ready, and a free limp robot fell meanwhile, so
# the controller found it lying down and the kills below had no standing robot to judge.
sed -i 's/^\[plant\]$/[plant]\nharness = true/' "$cfg"
fact config_harness "$(grep -c '^harness = true' "$cfg")"
fact config_torque_cap "$(grep '^torque_cap = ' "$cfg")"
fact config_buses "$(grep -c '^interface = "shm:' "$cfg")"
fact config_rates "$(grep '^rate_hz' "$cfg" | tr '\n' ' ')"
fact systemd_version "$(systemctl --version | head -1)"
fact system_state "$(systemctl is-system-running)"
fact keel_user "$(getent passwd keel)"

# --- READY gates `active`.
# A hal without motors (no plant): it never says READY, so never becomes active.
timeout 60 systemctl start keel-hal
fact hal_without_motors_start_rc $?
fact hal_without_motors_active_enter "$(prop keel-hal ActiveEnterTimestampMonotonic)"
fact hal_without_motors_result "$(prop keel-hal Result)"
systemctl stop keel-hal
systemctl reset-failed keel-hal
# A controller without a hal (the hal masked for the moment): it stays `activating`.
systemctl mask --runtime keel-hal >/dev/null 2>&1
systemctl start keel-plant
systemctl start --no-block keel-controller
sleep 3
fact controller_without_hal_state "$(systemctl is-active keel-controller)" "$(prop keel-controller SubState)"
fact controller_without_hal_status "$(prop keel-controller StatusText)"
systemctl unmask --runtime keel-hal >/dev/null 2>&1
t_hal=$(mono)
timeout 60 systemctl start keel-hal
fact hal_start_rc $?
fact hal_start_took_s "$(awk -v a="$t_hal" -v b="$(mono)" 'BEGIN { printf "%.3f", b - a }')"
n=0
while [ "$(systemctl is-active keel-controller)" != active ] && [ "$n" -lt 100 ]; do
    sleep 0.1
    n=$((n + 1))
done
fact controller_state "$(systemctl is-active keel-controller)"
fact hal_exec_start "$(mono_prop keel-hal ExecMainStartTimestampMonotonic)"
fact hal_active_enter "$(mono_prop keel-hal ActiveEnterTimestampMonotonic)"
fact controller_exec_start "$(mono_prop keel-controller ExecMainStartTimestampMonotonic)"
fact controller_active_enter "$(mono_prop keel-controller ActiveEnterTimestampMonotonic)"
fact hal_status "$(prop keel-hal StatusText)"
fact controller_status "$(prop keel-controller StatusText)"
status ready
sleep 3

# --- Privileges and scheduling of the running daemons.
for u in keel-hal keel-controller keel-plant; do
    pid=$(prop "$u" MainPID)
    s=/proc/$pid/status
    fact "${u}_uid" "$(awk '/^Uid:/ { print $2, $3 }' "$s")"
    fact "${u}_caps" "$(awk '/^Cap(Eff|Prm|Amb|Bnd):/ { printf "%s%s ", $1, $2 }' "$s")"
    fact "${u}_vmlck" "$(awk '/^VmLck:/ { print $2 }' "$s")"
    # Each thread's policy and real-time priority (/proc/PID/task/TID/stat fields 41 and 40).
    for t in /proc/"$pid"/task/*; do
        fact "${u}_thread" "$(cat "$t/comm" | tr ' ' _)" "$(sed 's/.*) //' "$t/stat" | awk '{ print $39, $38 }')" "$(chrt -p "${t##*/}" | tr '\n' ' ')"
    done
done

# --- Who may read and who may command: a monitoring account in group keel, and one outside it.
useradd --system --no-create-home --groups keel keelmon
useradd --system --no-create-home stranger
fact ring_mode "$(stat -c '%a %U %G' /dev/shm/keel_*_ring_telemetry)"
as() { # USER COMMAND...
    u=$1
    shift
    setpriv --reuid="$u" --regid="$u" --init-groups env HOME=/tmp "$@"
}
as keelmon keel stat --json --count 2 --interval 0.3 --config "$cfg" >"$out/stat-monitor.jsonl" 2>"$out/stat-monitor.err"
fact monitor_stat_rc $?
as stranger keel stat --json --count 2 --interval 0.3 --config "$cfg" >/dev/null 2>"$out/stat-stranger.err"
fact stranger_stat_rc $?
as keelmon keel teleop --vx 0.1 --for 0.3 >/dev/null 2>"$out/teleop-monitor.err"
fact monitor_teleop_rc $?

# Kills the main process of UNIT with SIGNAL on a fresh robot, waits for systemd to have a new
# one active, and records: NAME [kill, new process started, active, NRestarts],
# NAME_peer_pid_kept (whether the other daemon kept running), its stat samples, its window.
replace() { # NAME UNIT SIGNAL
    fresh_stack "$1"
    peer=keel-hal
    [ "$2" = keel-hal ] && peer=keel-controller
    peer_pid=$(prop "$peer" MainPID)
    stat_start "$1"
    pid=$(prop "$2" MainPID)
    t=$(mono)
    kill "-$3" "$pid"
    wait_new_active "$2" "$pid" 30
    fact "$1" "$t" "$(mono_prop "$2" ExecMainStartTimestampMonotonic)" "$(mono_prop "$2" ActiveEnterTimestampMonotonic)" "$(prop "$2" NRestarts)"
    sleep 4
    fact "$1_peer_pid_kept" "$([ "$(prop "$peer" MainPID)" = "$peer_pid" ] && echo 1 || echo 0)"
    stat_stop
    window "$1" "$t"
    status "$1"
}

# kill -9 of the controller, with damping (the default).
replace c9 keel-controller KILL
# kill -STOP of the controller: the watchdog (WatchdogSec) fires and systemd restarts it.
replace cstop keel-controller STOP
# kill -9 of the hal: the controller reports it lost, the new hal brings it back.
replace h9 keel-hal KILL
# kill -9 of the controller with [hal] on_controller_loss = "hold", held for up to 30 s (the
# most it allows: a restart under TCG takes seconds).
sed -i 's/^on_controller_loss = .*/on_controller_loss = "hold"\nhold_s = 30.0/' "$cfg"
fact hold_config "$(grep -A1 '^on_controller_loss' "$cfg" | tr '\n' ' ')"
replace ch keel-controller KILL

systemctl stop keel-controller keel-hal keel-plant
fact end "$(mono)"
journalctl -o short-monotonic --no-pager -u keel-plant -u keel-hal -u keel-controller >"$out/journal.txt" 2>&1
exit 0
