# Hardware-in-the-loop run, executed inside scripts/vcan-vm (real SocketCAN vcan0..3).
# Writes under $KEEL_OUT: report.json (stand + 50 N push), can.log (candump -L of every bus
# during that run), flood.json (a run while cangen floods vcan1 with junk frames),
# busdown.json (a run during which vcan1 goes down for 0.2 s of simulated time and comes back),
# latency.json (`keel latency` on vcan0 beside a raw SocketCAN socket; TCG timing, shape only),
# record.json (a run recorded with `keel sim --record`: the buses through raw sockets),
# walk.json (the 10 m walk of tests/scenarios/walk_10m.toml).
set -u
out=${KEEL_OUT:?}
scratch=/tmp/hil
mkdir -p "$scratch"
# One candump for all buses keeps their relative order; a large socket buffer keeps it from
# dropping frames while the simulation runs flat out.
candump -L -r 8388608 any > "$scratch/can.log" &
dump=$!
sleep 0.3
keel sim --lockstep --duration 5 --bus socketcan --json \
    --scenario tests/scenarios/impulse_50n_100ms_px.toml --instance hil1 > "$scratch/report.json"
status=$?
sleep 0.3
kill "$dump"
wait "$dump" 2>/dev/null
cp "$scratch/report.json" "$scratch/can.log" "$out/"
[ "$status" -eq 0 ] || { echo "keel sim failed ($status)" >&2; exit "$status"; }

# Junk on an id no motor or host uses (0x7E0; motor ids are at most 0xFF): random length and
# data. Random ids would sometimes hit a motor, and the MIT protocol has no way to tell such a
# frame from a real command: the driver would obey it for a period, which is not the hal's to stop.
cangen vcan1 -g 0.5 -I 7E0 -L r -D r &
flood=$!
keel sim --lockstep --duration 3 --bus socketcan --json --instance hil2 > "$out/flood.json"
status=$?
kill "$flood"
wait "$flood" 2>/dev/null
[ "$status" -eq 0 ] || { echo "keel sim (flood) failed ($status)" >&2; exit "$status"; }

# vcan1 down for 0.2 s of simulated time: the simulation waits at each instant until `ip` is
# done, so the outage is 200 periods however fast or slow the VM runs.
keel sim --lockstep --duration 5 --bus socketcan --json --instance hil3 \
    --at '2=ip link set vcan1 down' --at '2.2=ip link set vcan1 up' > "$out/busdown.json"
status=$?
[ "$status" -eq 0 ] || { echo "keel sim (bus down) failed ($status)" >&2; exit "$status"; }

keel latency --bus vcan0 --count 100 --interval 2000 --json > "$out/latency.json" || exit $?
keel sim --lockstep --duration 1 --bus socketcan --json --instance hil4 \
    --record "$scratch/run.mcap" > "$out/record.json" || exit $?
keel sim --lockstep --duration 32 --bus socketcan --json --instance hil5 \
    --scenario tests/scenarios/walk_10m.toml > "$out/walk.json"
exit $?
