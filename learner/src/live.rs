//! The live view (`safepix train … --live [PORT]`): the learner serves the
//! run over the Foxglove WebSocket protocol (the Foxglove SDK's server) on
//! 127.0.0.1:PORT. Topics: `/actor/N/camera` (foxglove.RawImage, rgb8
//! 64×64, at most [`CAMERA_HZ`] frames a second per actor, sampled from
//! the validated transitions) and the run's training scalars, the lines of
//! `metrics.jsonl` on their MCAP topics (`/ls3/episode`, `/ls3/update`,
//! `/slac/episode`, `/slac/update`, `/slac/eval`; JSON).
//!
//! Every channel a client is likely to want (each actor's camera, the mode's
//! scalars topics) exists before the server listens, so a client gets it in
//! the advertisement of its connection. A channel created while a client is
//! connected is advertised to it before the server (Foxglove SDK 0.30) has
//! recorded it as advertised, and a client quick enough to subscribe in
//! between is refused ("Unknown channel ID") and never gets its data.
//!
//! It never slows or blocks training: nothing is encoded while no client
//! subscribes to a topic, and the SDK queues each client's messages in a
//! bounded backlog that drops the oldest when a client is slow; the view is
//! lossy, the run's files and accounting are not touched.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};

use anyhow::Context;
use foxglove::messages::{RawImage, Timestamp};
use foxglove::{
    Channel, ChannelBuilder, RawChannel, Schema, WebSocketServer, WebSocketServerHandle,
};
use safepix_shm_schemas::{FRAME_SIDE, Transition};

/// Camera frames a second per actor on the live view.
pub const CAMERA_HZ: f64 = 10.0;
/// Messages queued per client before the oldest are dropped.
const BACKLOG: usize = 256;

/// An actor's camera channel and when it last carried a frame.
type Camera = (Arc<Channel<RawImage>>, Option<Instant>);

struct Live {
    _server: WebSocketServerHandle,
    cameras: Mutex<BTreeMap<u32, Camera>>,
    scalars: Mutex<BTreeMap<String, Arc<RawChannel>>>,
    started: Instant,
}

static LIVE: OnceLock<Live> = OnceLock::new();

/// Starts the server on 127.0.0.1:`port`, with the cameras of actors
/// `0..actors` and the `scalars` topics already there; later calls do nothing.
pub fn start(port: u16, actors: u32, scalars: &[&str]) -> anyhow::Result<()> {
    if LIVE.get().is_some() {
        return Ok(());
    }
    let cameras: BTreeMap<u32, Camera> = (0..actors)
        .map(|actor| (actor, (Arc::new(camera_channel(actor)), None)))
        .collect();
    let scalars: BTreeMap<String, Arc<RawChannel>> = scalars
        .iter()
        .filter_map(|topic| Some((topic.to_string(), scalars_channel(topic)?)))
        .collect();
    let server = WebSocketServer::new()
        .name("safepix")
        .bind("127.0.0.1", port)
        .message_backlog_size(BACKLOG)
        .start_blocking()
        .with_context(|| format!("start the live view on 127.0.0.1:{port}"))?;
    eprintln!(
        "learner: live view on ws://127.0.0.1:{} (Foxglove: Open connection → Foxglove WebSocket)",
        server.port()
    );
    let _ = LIVE.set(Live {
        _server: server,
        cameras: Mutex::new(cameras),
        scalars: Mutex::new(scalars),
        started: Instant::now(),
    });
    Ok(())
}

fn camera_channel(actor: u32) -> Channel<RawImage> {
    Channel::new(format!("/actor/{actor}/camera"))
}

/// A training-scalars topic's channel (JSON lines of `metrics.jsonl`).
fn scalars_channel(topic: &str) -> Option<Arc<RawChannel>> {
    let schema = Schema::new(
        "safepix.TrainingScalars",
        "jsonschema",
        br#"{"type":"object","additionalProperties":true}"#.to_vec(),
    );
    ChannelBuilder::new(topic)
        .message_encoding("json")
        .schema(schema)
        .build_raw()
        .ok()
}

/// A validated transition: its frame on its actor's camera topic, sampled.
pub fn frame(t: &Transition) {
    let Some(live) = LIVE.get() else { return };
    let mut cameras = live.cameras.lock().expect("live cameras");
    let (channel, last) = cameras
        .entry(t.header.actor_id)
        .or_insert_with(|| (Arc::new(camera_channel(t.header.actor_id)), None));
    let period = Duration::from_secs_f64(1.0 / CAMERA_HZ);
    if !channel.has_sinks() || last.is_some_and(|l| l.elapsed() < period) {
        return;
    }
    *last = Some(Instant::now());
    let nanos = live.started.elapsed().as_nanos() as u64;
    let side = FRAME_SIDE as u32;
    channel.log(&RawImage {
        timestamp: Some(Timestamp::new(
            (nanos / 1_000_000_000) as u32,
            (nanos % 1_000_000_000) as u32,
        )),
        frame_id: format!("actor-{}", t.header.actor_id),
        width: side,
        height: side,
        encoding: "rgb8".into(),
        step: side * 3,
        data: t.frame.to_vec().into(),
    });
}

/// A training-scalars line (a metrics.jsonl line) on `topic`.
pub fn scalars(topic: &str, line: &serde_json::Value) {
    let Some(live) = LIVE.get() else { return };
    let mut scalars = live.scalars.lock().expect("live scalars");
    let channel = match scalars.get(topic) {
        Some(c) => c.clone(),
        None => {
            let Some(c) = scalars_channel(topic) else {
                return;
            };
            scalars.insert(topic.to_owned(), c.clone());
            c
        }
    };
    if channel.has_sinks() {
        channel.log(line.to_string().as_bytes());
    }
}
