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

    let mut ws = connect(port, &mut run, None);

    let (subscribed, first) = subscribe(&mut ws, &mut run, &["/actor/0/camera", "/slac/episode"]);
    // The channels were there before the server listened: the connection's
    // own advertisement has them (one created later could be refused to a
    // client that subscribes at once, see learner/src/live.rs).
    for topic in [
        "/actor/0/camera",
        "/actor/1/camera",
        "/slac/episode",
        "/slac/eval",
    ] {
        assert!(
            first.iter().any(|t| t == topic),
            "{topic} not in the first advertisement: {first:?}"
        );
    }
    let mut received: BTreeMap<String, Vec<Vec<u8>>> = BTreeMap::new();
    let deadline = Instant::now() + Duration::from_secs(180);
    while !(received.contains_key("/actor/0/camera") && received.contains_key("/slac/episode")) {
        assert!(
            Instant::now() < deadline,
            "no camera frame and episode scalars within the run; received {:?}",
            received.keys().collect::<Vec<_>>()
        );
        // Message data: op 1, subscription id (u32), log time (u64), payload.
        let seen = || {
            let counts: Vec<_> = received.iter().map(|(t, m)| (t, m.len())).collect();
            format!("subscribed {subscribed:?}, messages received {counts:?}")
        };
        if let Some(Message::Binary(data)) = read(&mut ws, &mut run, seen)
            && data.first() == Some(&1)
            && data.len() > 13
        {
            let sub = u32::from_le_bytes(data[1..5].try_into().unwrap());
            if let Some(topic) = subscribed.get(&sub) {
                received
                    .entry(topic.clone())
                    .or_default()
                    .push(data[13..].to_vec());
            }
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

/// A WebSocket client of the live view on `port`, connected once the
/// learner serves (bounded), its socket's receive buffer `rcvbuf` bytes when
/// given (set before connecting, so the window stays that small).
fn connect(port: u16, run: &mut Running, rcvbuf: Option<i32>) -> tungstenite::WebSocket<TcpStream> {
    let deadline = Instant::now() + Duration::from_secs(120);
    let stream = loop {
        if let Ok(s) = tcp_connect(port, rcvbuf) {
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
    tungstenite::client(request, stream)
        .expect("WebSocket handshake")
        .0
}

fn tcp_connect(port: u16, rcvbuf: Option<i32>) -> std::io::Result<TcpStream> {
    use std::os::fd::FromRawFd;
    let Some(size) = rcvbuf else {
        return TcpStream::connect(("127.0.0.1", port));
    };
    // SAFETY: plain socket calls on a descriptor this function owns; it is
    // closed on every error path and handed to TcpStream on success.
    unsafe {
        let fd = libc::socket(libc::AF_INET, libc::SOCK_STREAM | libc::SOCK_CLOEXEC, 0);
        if fd < 0 {
            return Err(std::io::Error::last_os_error());
        }
        let stream = TcpStream::from_raw_fd(fd);
        let r = libc::setsockopt(
            fd,
            libc::SOL_SOCKET,
            libc::SO_RCVBUF,
            (&size as *const i32).cast(),
            std::mem::size_of::<i32>() as libc::socklen_t,
        );
        if r != 0 {
            return Err(std::io::Error::last_os_error());
        }
        let addr = libc::sockaddr_in {
            sin_family: libc::AF_INET as libc::sa_family_t,
            sin_port: port.to_be(),
            sin_addr: libc::in_addr {
                s_addr: u32::from(std::net::Ipv4Addr::LOCALHOST).to_be(),
            },
            sin_zero: [0; 8],
        };
        let r = libc::connect(
            fd,
            (&addr as *const libc::sockaddr_in).cast(),
            std::mem::size_of::<libc::sockaddr_in>() as libc::socklen_t,
        );
        if r != 0 {
            return Err(std::io::Error::last_os_error());
        }
        Ok(stream)
    }
}

/// The live view's next message, `None` after a read timeout (the run's
/// output drained meanwhile). A failed connection panics with `seen`, what
/// the client had got so far.
fn read(
    ws: &mut tungstenite::WebSocket<TcpStream>,
    run: &mut Running,
    seen: impl FnOnce() -> String,
) -> Option<Message> {
    run.drain();
    match ws.read() {
        Ok(m) => Some(m),
        Err(tungstenite::Error::Io(e))
            if matches!(
                e.kind(),
                std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
            ) =>
        {
            None
        }
        Err(e) => panic!("the live view's connection failed: {e}; {}", seen()),
    }
}

/// Reads the live view until every topic of `wanted` is advertised and
/// subscribed; returns the subscription ids' topics and the topics of the
/// first advertisement.
fn subscribe(
    ws: &mut tungstenite::WebSocket<TcpStream>,
    run: &mut Running,
    wanted: &[&str],
) -> (BTreeMap<u32, String>, Vec<String>) {
    let mut subscribed: BTreeMap<u32, String> = BTreeMap::new();
    let mut advertised: Vec<String> = Vec::new();
    let mut first: Option<Vec<String>> = None;
    let deadline = Instant::now() + Duration::from_secs(180);
    while subscribed.len() < wanted.len() {
        assert!(
            Instant::now() < deadline,
            "{wanted:?} not all advertised; subscribed {subscribed:?}"
        );
        let seen =
            || format!("still subscribing: advertised {advertised:?}, subscribed {subscribed:?}");
        let Some(message) = read(ws, run, seen) else {
            continue;
        };
        let Message::Text(text) = message else {
            continue;
        };
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        if v["op"] != "advertise" {
            continue;
        }
        first.get_or_insert_with(|| {
            v["channels"]
                .as_array()
                .unwrap()
                .iter()
                .map(|c| c["topic"].as_str().unwrap().to_owned())
                .collect()
        });
        for c in v["channels"].as_array().unwrap() {
            let topic = c["topic"].as_str().unwrap().to_owned();
            advertised.push(topic.clone());
            if wanted.contains(&topic.as_str()) && !subscribed.values().any(|t| t == &topic) {
                let sub = subscribed.len() as u32 + 1;
                let op = serde_json::json!({
                    "op": "subscribe",
                    "subscriptions": [{"id": sub, "channelId": c["id"]}],
                });
                ws.send(Message::text(op.to_string())).unwrap();
                subscribed.insert(sub, topic);
            }
        }
    }
    (subscribed, first.unwrap_or_default())
}

/// A deterministic Safe SLAC smoke run (one actor in lockstep), with a live
/// view on `port` when given.
fn deterministic_run(run_dir: &std::path::Path, port: Option<u16>) -> Running {
    let mut cmd = safepix();
    cmd.args(["train", "--algo", "safe-slac", "--env", "point-goal1"]);
    cmd.args(["--preset", "smoke", "--deterministic"]);
    cmd.args(["--set", "slac.env_steps=10000"]);
    if let Some(port) = port {
        cmd.arg("--live").arg(port.to_string());
    }
    cmd.arg("--run-dir").arg(run_dir);
    Running::start(cmd)
}

fn metrics_lines(run_dir: &std::path::Path, kind: &str) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run_dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|l| l["kind"] == kind)
        .collect()
}

#[test]
fn a_stalled_live_client_changes_nothing_in_the_run() {
    let tmp = TempDir::new("live-stalled");
    let port = 20_000 + (std::process::id().wrapping_add(7919) % 20_000) as u16;
    let live_dir = tmp.path().join("live");
    let mut run = deterministic_run(&live_dir, Some(port));
    // A client with a 4 KiB receive window subscribes to the camera and the
    // scalars, then never reads again for the rest of the run: the server's
    // sends to it back up at once (a frame is 12 KiB).
    let mut ws = connect(port, &mut run, Some(4096));
    let (topics, _) = subscribe(
        &mut ws,
        &mut run,
        &["/actor/0/camera", "/slac/episode", "/slac/update"],
    );
    assert_eq!(topics.len(), 3);
    let status = run.wait(WATCHDOG);
    assert!(
        status.success(),
        "the run with a stalled client failed: {status:?}"
    );
    let with_stalled = run.json();
    // The stall was real: bytes the server sent wait unread in the socket.
    let mut unread: libc::c_int = 0;
    // SAFETY: FIONREAD writes one int for a valid socket descriptor.
    let r = unsafe {
        libc::ioctl(
            std::os::fd::AsRawFd::as_raw_fd(ws.get_ref()),
            libc::FIONREAD,
            &mut unread,
        )
    };
    assert_eq!(r, 0);
    assert!(unread > 0, "the client was sent nothing after it stalled");
    drop(ws);

    let plain_dir = tmp.path().join("plain");
    let mut run = deterministic_run(&plain_dir, None);
    assert!(run.wait(WATCHDOG).success(), "{:?}", run.err_lines);
    let plain = run.json();

    assert_eq!(
        with_stalled["frames"]["balanced"], true,
        "{}",
        with_stalled["frames"]
    );
    for key in [
        "updates",
        "env_steps",
        "episodes",
        "lambda",
        "eval_reward_return",
        "eval_cost_return",
    ] {
        assert_eq!(with_stalled[key], plain[key], "{key}");
    }
    assert_eq!(
        with_stalled["frames"]["send_failures"], plain["frames"]["send_failures"],
        "send failures"
    );
    for kind in ["episode", "eval"] {
        assert_eq!(
            metrics_lines(&live_dir, kind),
            metrics_lines(&plain_dir, kind),
            "the {kind} lines differ with a stalled live client"
        );
    }
}
