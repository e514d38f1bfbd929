"""Reads a Keel MCAP recording with the `mcap` package from PyPI (an independent reader) and
prints one JSON object: per channel its schema and message count, the file's metadata and
attachments, and the figures tests/tests/record.rs checks against the run (cycles, periods,
sequence spans). Usage: python read_mcap.py FILE.mcap CYCLES"""
import json
import sys

from mcap.reader import make_reader

path, cycles = sys.argv[1], int(sys.argv[2])
out = {"channels": {}, "metadata": {}, "attachments": []}
hal_cycles, truth_periods, tel_in_run = set(), set(), 0
seqs = {}
bad = 0
with open(path, "rb") as f:
    reader = make_reader(f)
    summary = reader.get_summary()
    for ch in summary.channels.values():
        sc = summary.schemas[ch.schema_id]
        schema = json.loads(sc.data)
        out["channels"][ch.topic] = {
            "schema_name": sc.name,
            "schema_encoding": sc.encoding,
            "message_encoding": ch.message_encoding,
            "schema_properties": sorted(schema.get("properties", {}).keys()),
            "count": 0,
            "stats_count": summary.statistics.channel_message_counts.get(ch.id, 0),
        }
    for m in reader.iter_metadata():
        out["metadata"][m.name] = dict(m.metadata)
    for a in reader.iter_attachments():
        out["attachments"].append({"name": a.name, "bytes": len(a.data)})
    for schema, channel, message in reader.iter_messages():
        c = out["channels"][channel.topic]
        c["count"] += 1
        try:
            msg = json.loads(message.data)
        except ValueError:
            bad += 1
            continue
        missing = [p for p in c["schema_properties"] if p not in msg]
        if missing:
            bad += 1
        t = channel.topic
        if t == "/keel/hal/telemetry" and msg["cycle"] <= cycles:
            hal_cycles.add(msg["cycle"])
        elif t == "/keel/plant/truth" and msg["periods"] <= cycles:
            truth_periods.add(msg["periods"])
        elif t == "/keel/controller/telemetry" and msg["state_seq"] <= cycles + 1:
            tel_in_run += 1
        if t in ("/keel/joint_states", "/keel/joint_commands"):
            lo, hi = seqs.get(t, (msg["seq"], msg["seq"]))
            seqs[t] = (min(lo, msg["seq"]), max(hi, msg["seq"]))
out["run"] = {
    "hal_cycles_in_run": len(hal_cycles),
    "truth_periods_in_run": len(truth_periods),
    "telemetry_in_run": tel_in_run,
    "seq_span": {t: hi - lo + 1 for t, (lo, hi) in seqs.items()},
    "messages_not_matching_schema": bad,
}
print(json.dumps(out))
