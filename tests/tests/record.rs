//! `keel sim --record`: a short lockstep run recorded into MCAP and read back by an independent
//! reader, the `mcap` package from PyPI, in a venv this test creates under target/py-mcap.
//! Every channel must be there with its JSON schema, and the message counts must match the
//! run: one telemetry sample per tick and per hal cycle, one truth sample per period, every
//! CAN frame of every bus (or counted as lost), the boards' values seen plus those counted as
//! skipped spanning the sequence numbers recorded.

use serde_json::Value;

use std::process::Command;

#[test]
fn a_recorded_lockstep_run_reads_back_with_every_channel_schema_and_count() {
    let py = keel_tests::python_venv("py-mcap", "mcap", "import mcap.reader");
    let file = std::env::temp_dir().join(format!(
        "keel-record-{}.mcap",
        keel_tests::unique_instance("rec")
    ));
    let run = keel_tests::keel_sim(
        "record",
        &[
            "--lockstep",
            "--duration",
            "2",
            "--record",
            file.to_str().unwrap(),
        ],
    );
    let cycles = 2000u64;
    assert_eq!(run.f64("ticks") as u64, cycles + 1, "{}", run.report);
    let out = Command::new(&py)
        .arg(keel_tests::workspace().join("tests/py/read_mcap.py"))
        .arg(&file)
        .arg(cycles.to_string())
        .output()
        .expect("python runs");
    assert!(
        out.status.success(),
        "the mcap reader failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let read: Value = serde_json::from_slice(&out.stdout).expect("reader prints JSON");
    let _ = std::fs::remove_file(&file);
    let recorded = &run.report["recording"]["topics"];
    let channels = read["channels"].as_object().unwrap();
    let expected = [
        (
            "/keel/controller/telemetry",
            "keel.ControllerTelemetry",
            "wakeup_latency_us",
        ),
        ("/keel/hal/telemetry", "keel.HalTelemetry", "turnaround_us"),
        ("/keel/plant/truth", "keel.PlantTruth", "com"),
        ("/keel/timing", "keel.TimingSample", "bins"),
        ("/keel/joint_states", "keel.JointStateSample", "joints"),
        ("/keel/joint_commands", "keel.JointCommandSample", "joints"),
        ("/keel/can/vcan0", "keel.CanFrame", "data"),
        ("/keel/can/vcan1", "keel.CanFrame", "data"),
        ("/keel/can/vcan2", "keel.CanFrame", "data"),
        ("/keel/can/vcan3", "keel.CanFrame", "data"),
    ];
    assert_eq!(channels.len(), expected.len(), "{read}");
    for (topic, schema, property) in expected {
        let c = &channels[topic];
        assert_eq!(c["schema_name"], schema, "{topic}: {c}");
        assert_eq!(c["schema_encoding"], "jsonschema", "{topic}");
        assert_eq!(c["message_encoding"], "json", "{topic}");
        assert!(
            c["schema_properties"]
                .as_array()
                .unwrap()
                .iter()
                .any(|p| p == property),
            "{topic}: {c}"
        );
        // What the reader counted is what the recorder wrote and what the summary says.
        assert_eq!(c["count"], recorded[topic]["messages"], "{topic}");
        assert_eq!(c["count"], c["stats_count"], "{topic}");
    }
    let r = &read["run"];
    assert_eq!(r["messages_not_matching_schema"], 0, "{read}");
    let lost = |t: &str| recorded[t]["lost"].as_u64().unwrap();
    let count = |t: &str| channels[t]["count"].as_u64().unwrap();
    // The run's duration: every hal cycle, truth period and controller tick of it, recorded
    // or counted as lost.
    let covers = |key: &str, topic: &str, expected: u64| {
        let n = r[key].as_u64().unwrap();
        assert!(
            n <= expected && n + lost(topic) >= expected,
            "{key}: {n} recorded, {} lost, {expected} in the run: {r}",
            lost(topic)
        );
    };
    covers("hal_cycles_in_run", "/keel/hal/telemetry", cycles);
    covers("truth_periods_in_run", "/keel/plant/truth", cycles + 1);
    covers("telemetry_in_run", "/keel/controller/telemetry", cycles + 1);
    // Every frame on every bus: each cycle one command and one reply per joint (3 per bus),
    // and three control batches (enter motor mode, damping, exit motor mode) at start and end.
    let hal_cycles = count("/keel/hal/telemetry") + lost("/keel/hal/telemetry");
    for bus in ["vcan0", "vcan1", "vcan2", "vcan3"] {
        let t = format!("/keel/can/{bus}");
        assert_eq!(count(&t) + lost(&t), 6 * hal_cycles + 18, "{t}");
    }
    // The boards: values seen plus values skipped cover the sequence numbers recorded.
    for t in ["/keel/joint_states", "/keel/joint_commands"] {
        let skipped = recorded[t]["skipped"].as_u64().unwrap();
        assert!(count(t) > 0, "{t}");
        assert_eq!(
            count(t) + skipped,
            r["seq_span"][t].as_u64().unwrap(),
            "{t}"
        );
    }
    // The timing histograms: four hal metrics and two controller metrics every 100 cycles.
    assert!(count("/keel/timing") >= 6 * (cycles / 100), "{read}");
    let att = read["attachments"].as_array().unwrap();
    assert!(att.iter().any(|a| a["name"] == "robot.toml"), "{read}");
    assert!(read["metadata"]["keel.recording"].is_object(), "{read}");
}
