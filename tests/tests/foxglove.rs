//! `keel foxglove` against a running lockstep `keel sim`: a WebSocket client (tungstenite)
//! speaking the Foxglove protocol connects, reads the channels the server advertises,
//! subscribes to all of them and receives messages on every one.

use serde_json::Value;
use std::io::{BufRead, BufReader};
use std::process::{Child, Stdio};
use std::time::{Duration, Instant};
use tungstenite::Message;
use tungstenite::client::IntoClientRequest;

struct Kill(Child);
impl Drop for Kill {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[test]
fn a_websocket_client_receives_messages_on_every_advertised_channel() {
    let _lock = keel_tests::lockstep_lock();
    let instance = keel_tests::unique_instance("fox");
    // Long enough to outlast the test however fast lockstep runs (at its 27x real time, 600 s of
    // simulated time pass in about 22 s, less than the 30 s this test may wait); killed at the end.
    let _sim = keel_tests::EndlessSim::start(&instance);
    let mut server = keel_tests::keel()
        .args(["foxglove", "--instance", &instance, "--port", "0", "--json"])
        .args(["-D", "60s"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("keel foxglove");
    let mut lines = BufReader::new(server.stdout.take().unwrap()).lines();
    let first = lines.next().expect("a line").expect("stdout");
    let _server = Kill(server);
    let hello: Value = serde_json::from_str(&first).expect("JSON address line");
    let url = hello["url"].as_str().expect("url").to_string();
    assert!(url.starts_with("ws://127.0.0.1:"), "{hello}");

    let mut req = url.into_client_request().unwrap();
    req.headers_mut()
        .insert("Sec-WebSocket-Protocol", "foxglove.sdk.v1".parse().unwrap());
    let (mut ws, resp) = tungstenite::connect(req).expect("connects");
    assert_eq!(
        resp.headers()
            .get("sec-websocket-protocol")
            .map(|v| v.to_str().unwrap()),
        Some("foxglove.sdk.v1")
    );
    if let tungstenite::stream::MaybeTlsStream::Plain(s) = ws.get_ref() {
        s.set_read_timeout(Some(Duration::from_millis(500)))
            .unwrap();
    }
    // The server creates every channel before it takes a client, so the first advertisement
    // names them all (a channel created later races the client's subscription in the
    // `foxglove` crate, which refuses a subscription that comes too soon).
    let mut advertisements = 0;
    let mut channels: std::collections::BTreeMap<u64, String> = Default::default();
    let mut received: std::collections::BTreeMap<String, u64> = Default::default();
    let mut subscribed: std::collections::BTreeSet<u64> = Default::default();
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(30) {
        match ws.read() {
            Ok(Message::Text(t)) => {
                let m: Value = serde_json::from_str(&t).unwrap();
                // Level 2 is an error (e.g. a refused subscription).
                assert!(
                    !(m["op"] == "status" && m["level"] == 2),
                    "the server says: {m}"
                );
                if m["op"] == "advertise" {
                    advertisements += 1;
                    if advertisements == 1 {
                        assert_eq!(m["channels"].as_array().unwrap().len(), 10, "{m}");
                    }
                    for c in m["channels"].as_array().unwrap() {
                        assert_eq!(c["encoding"], "json", "{c}");
                        assert_eq!(c["schemaEncoding"], "jsonschema", "{c}");
                        let schema: Value =
                            serde_json::from_str(c["schema"].as_str().unwrap()).unwrap();
                        assert_eq!(schema["type"], "object", "{c}");
                        channels.insert(
                            c["id"].as_u64().unwrap(),
                            c["topic"].as_str().unwrap().to_string(),
                        );
                    }
                }
            }
            Ok(Message::Binary(b)) => {
                assert_eq!(b[0], 1, "message data opcode");
                let sub = u32::from_le_bytes(b[1..5].try_into().unwrap()) as u64;
                let topic = channels[&sub].clone();
                let payload: Value = serde_json::from_slice(&b[13..]).expect("a JSON message");
                assert!(payload.is_object(), "{topic}: {payload}");
                *received.entry(topic).or_default() += 1;
            }
            Ok(_) => {}
            Err(tungstenite::Error::Io(e))
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) => {}
            Err(e) => panic!(
                "websocket: {e} after {:.1} s; advertised {channels:?}, received {received:?}",
                t0.elapsed().as_secs_f64()
            ),
        }
        let new: Vec<u64> = channels
            .keys()
            .filter(|id| !subscribed.contains(id))
            .copied()
            .collect();
        if !new.is_empty() {
            // Subscription id = channel id.
            let subs: Vec<Value> = new
                .iter()
                .map(|id| serde_json::json!({"id": id, "channelId": id}))
                .collect();
            ws.send(Message::text(
                serde_json::json!({"op": "subscribe", "subscriptions": subs}).to_string(),
            ))
            .unwrap();
            subscribed.extend(new);
        }
        if channels.len() >= 10
            && channels
                .values()
                .all(|t| received.get(t).copied() >= Some(1))
        {
            break;
        }
    }
    for topic in [
        "/keel/controller/telemetry",
        "/keel/hal/telemetry",
        "/keel/plant/truth",
        "/keel/timing",
        "/keel/joint_states",
        "/keel/joint_commands",
        "/keel/can/vcan0",
        "/keel/can/vcan3",
    ] {
        assert!(
            channels.values().any(|t| t == topic),
            "{topic} not advertised: {channels:?}"
        );
    }
    for t in channels.values() {
        assert!(
            received.get(t).copied().unwrap_or(0) > 0,
            "no message on {t}: {received:?}"
        );
    }
    let _ = ws.close(None);
}
