//! The live view: a WebSocket client speaking the Foxglove protocol
//! connects to a real `safepix train --live` run, subscribes to an actor's
//! camera and to a training-scalars topic, and receives both while the run
//! trains; the run itself finishes with every frame accounted for.

mod common;

use std::collections::BTreeMap;
use std::net::TcpStream;
use std::time::{Duration, Instant};

use common::{Running, TempDir, safepix};
use tungstenite::Message;
use tungstenite::client::IntoClientRequest;

const WATCHDOG: Duration = Duration::from_secs(240);

#[test]
fn a_foxglove_client_receives_camera_frames_and_scalars_during_a_run() {
    let tmp = TempDir::new("live");
    let port = 20_000 + (std::process::id() % 20_000) as u16;
    let mut cmd = safepix();
    cmd.args(["train", "--algo", "safe-slac", "--env", "point-goal1"]);
    cmd.args(["--preset", "smoke", "--set", "slac.env_steps=30000"]);
    cmd.arg("--live").arg(port.to_string());
    cmd.arg("--run-dir").arg(tmp.path().join("run"));
    let mut run = Running::start(cmd);

    // Connect once the learner serves (bounded).
    let deadline = Instant::now() + Duration::from_secs(120);
    let stream = loop {
        if let Ok(s) = TcpStream::connect(("127.0.0.1", port)) {
            break s;
        }
        assert!(
            Instant::now() < deadline,
            "the live view never listened on {port}"
        );
        run.drain();
        std::thread::sleep(Duration::from_millis(100));
    };
    stream
        .set_read_timeout(Some(Duration::from_millis(500)))
        .unwrap();
    let mut request = format!("ws://127.0.0.1:{port}")
        .into_client_request()
        .unwrap();
    request
        .headers_mut()
        .insert("Sec-WebSocket-Protocol", "foxglove.sdk.v1".parse().unwrap());
    let (mut ws, _) = tungstenite::client(request, stream).expect("WebSocket handshake");

    // topic → channel id, from the server's advertisements; subscription id → topic.
    let mut channels: BTreeMap<String, u64> = BTreeMap::new();
    let mut subscribed: BTreeMap<u32, String> = BTreeMap::new();
    let mut received: BTreeMap<String, Vec<Vec<u8>>> = BTreeMap::new();
    let wanted = |t: &str| t == "/actor/0/camera" || t == "/slac/episode";
    let deadline = Instant::now() + Duration::from_secs(180);
    while !(received.contains_key("/actor/0/camera") && received.contains_key("/slac/episode")) {
        assert!(
            Instant::now() < deadline,
            "no camera frame and episode scalars within the run; channels {channels:?}, received {:?}",
            received.keys().collect::<Vec<_>>()
        );
        run.drain();
        let message = match ws.read() {
            Ok(m) => m,
            Err(tungstenite::Error::Io(e))
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                continue;
            }
            Err(e) => panic!("the live view's connection failed: {e}"),
        };
        match message {
            Message::Text(text) => {
                let v: serde_json::Value = serde_json::from_str(&text).unwrap();
                if v["op"] == "advertise" {
                    for c in v["channels"].as_array().unwrap() {
                        let topic = c["topic"].as_str().unwrap().to_owned();
                        let id = c["id"].as_u64().unwrap();
                        channels.insert(topic.clone(), id);
                        if wanted(&topic) && !subscribed.values().any(|t| t == &topic) {
                            let sub = subscribed.len() as u32 + 1;
                            subscribed.insert(sub, topic);
                            let op = serde_json::json!({
                                "op": "subscribe",
                                "subscriptions": [{"id": sub, "channelId": id}],
                            });
                            ws.send(Message::text(op.to_string())).unwrap();
                        }
                    }
                }
            }
            Message::Binary(data) if data.first() == Some(&1) && data.len() > 13 => {
                // Message data: op 1, subscription id (u32), log time (u64), payload.
                let sub = u32::from_le_bytes(data[1..5].try_into().unwrap());
                if let Some(topic) = subscribed.get(&sub) {
                    received
                        .entry(topic.clone())
                        .or_default()
                        .push(data[13..].to_vec());
                }
            }
            _ => {}
        }
    }
    let frame = &received["/actor/0/camera"][0];
    assert!(
        frame.len() > 64 * 64 * 3,
        "a RawImage carries the 64×64 RGB frame ({} bytes)",
        frame.len()
    );
    let episode: serde_json::Value = serde_json::from_slice(&received["/slac/episode"][0]).unwrap();
    assert!(episode["reward_return"].is_number(), "{episode}");
    drop(ws);

    let status = run.wait(WATCHDOG);
    assert!(status.success(), "the run failed: {status:?}");
    let summary = run.json();
    assert_eq!(summary["frames"]["balanced"], true, "{}", summary["frames"]);
}
