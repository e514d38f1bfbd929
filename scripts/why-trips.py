"""Explains each watchdog and joint-loss trip of a Keel recording (keel record / keel sim
--record) from the daemons' own figures: the hal's cycles before the trip (command age, wake-up
lateness, reply wait, stale replies) and the controller's ticks in the same window (wake-up
lateness, compute). Needs the `mcap` package (scripts/bench-loop makes a venv with it).
Usage: python why-trips.py FILE.mcap"""
import json
import sys

from mcap.reader import make_reader

hal, tel = [], []
with open(sys.argv[1], "rb") as f:
    for _, ch, m in make_reader(f).iter_messages(topics=["/keel/hal/telemetry", "/keel/controller/telemetry"]):
        (hal if ch.topic == "/keel/hal/telemetry" else tel).append(json.loads(m.data))
hal.sort(key=lambda h: h["cycle"])
tel.sort(key=lambda t: t["tick"])
t0 = hal[0]["cycle_start_ns"] if hal else 0
ms = lambda ns: (ns - t0) / 1e6
found = 0
if hal:
    c = hal[0]["counters"]
    if c["watchdog_trips"] or c["joint_loss_trips"]:
        print(f"before the recording began (hal cycle {hal[0]['cycle']}): {c['watchdog_trips']} watchdog "
              f"and {c['joint_loss_trips']} joint-loss trips")
for k in range(1, len(hal)):
    a, b = hal[k - 1]["counters"], hal[k]["counters"]
    for kind in ("watchdog_trips", "joint_loss_trips"):
        if b[kind] <= a[kind]:
            continue
        found += 1
        h = hal[k]
        lo = max(0, k - 6)
        last_cmd = max((x["command_stamp_ns"] for x in hal[:k + 1] if x["command_stamp_ns"]), default=0)
        print(f"{kind[:-6].replace('_', ' ')} trip at hal cycle {h['cycle']} (t {ms(h['cycle_start_ns']):.1f} ms):")
        print("   cycle    start ms   command age µs  wake-up late µs  reply wait µs  stale replies")
        for x in hal[lo:k + 1]:
            age = (x["cycle_start_ns"] - x["command_stamp_ns"]) / 1e3 if x["command_stamp_ns"] else None
            print(f"  {x['cycle']:6d} {ms(x['cycle_start_ns']):10.2f} {('%15.0f' % age) if age is not None else '    (no command)':>16} "
                  f"{x['wake_lateness_us']:16.0f} {x['reply_wait_us']:14.0f} {x['counters']['stale_replies']:14d}")
        # From before the cycles shown to a few ms after the trip: the tick that ends a silence
        # shows how late it woke.
        w0, w1 = hal[lo]["cycle_start_ns"] - 2_000_000, h["cycle_start_ns"] + 5_000_000
        near = [t for t in tel if w0 <= t["stamp_ns"] <= w1]
        print("   controller ticks in that window: tick, published at ms, wake-up late µs, compute µs, mode")
        for t in near:
            print(f"  {t['tick']:6d} {ms(t['stamp_ns']):10.2f} {t['wakeup_latency_us']:10.0f} {t['compute_us']:10.0f}  {t['mode']}")
        if not near:
            print("    none: the controller published nothing in that window")
        gaps = [(near[i + 1]["stamp_ns"] - near[i]["stamp_ns"]) / 1e3 for i in range(len(near) - 1)]
        worst = max((t["wakeup_latency_us"] + t["compute_us"], t["tick"]) for t in near) if near else (0, None)
        print(f"   largest gap between commands {max(gaps, default=float('nan')):.0f} µs; "
              f"slowest tick {worst[1]}: wake-up + compute {worst[0]:.0f} µs")
if not found:
    print("no watchdog or joint-loss trip in this recording")
