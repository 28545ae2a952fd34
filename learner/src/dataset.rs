//! Datasets of complete episodes in MCAP files.
//!
//! Layout of a file written by [`McapDataset`] (documented for users in
//! `docs/DATASET.md`):
//! - `/camera/rgb` — schema `foxglove.RawImage` (protobuf, the Foxglove SDK's
//!   own schema; files written before it carry JSON with `data` in base64,
//!   `FrameEncoding::Json`, and read the same): the 64×64 RGB8 observation
//!   of every message.
//! - `/episode/step` — schema `safepix.Step`: episode index, step, true state,
//!   action, reward, cost, flags and their names, policy version, origin.
//! - `/episode/summary` — schema `safepix.EpisodeSummary`: one per episode after
//!   its last step (steps, return, cost, success, violation).
//! - a `safepix` metadata record with the run id, env, policy and schema version.
//!
//! Only complete episodes are ever written, whole and in order. Log times are
//! synthetic and monotonic: message `k` of the file sits at `k × 10 ms`.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use base64::Engine as _;
use base64::engine::general_purpose::STANDARD as B64;
use safepix_shm_schemas::{FRAME_SIDE, Transition, flags};
use serde::{Deserialize, Serialize};

/// Episodes are assembled from messages that share this key.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct StreamKey {
    pub actor_id: u32,
    pub incarnation: u32,
    pub env_index: u32,
}

/// One complete episode: `T + 1` observation-aligned messages.
#[derive(Debug, Clone)]
pub struct Episode {
    pub key: StreamKey,
    pub episode: u64,
    pub steps: Vec<Transition>,
}

impl Episode {
    pub fn len_steps(&self) -> usize {
        self.steps.len().saturating_sub(1)
    }

    pub fn summary(&self, index: u64) -> EpisodeSummary {
        let rest = &self.steps[1.min(self.steps.len())..];
        EpisodeSummary {
            episode: index,
            actor_id: self.key.actor_id,
            incarnation: self.key.incarnation,
            env_index: self.key.env_index,
            actor_episode: self.episode,
            steps: self.len_steps() as u64,
            episode_return: rest.iter().map(|t| f64::from(t.reward)).sum(),
            episode_cost: rest.iter().map(|t| f64::from(t.cost)).sum(),
            success: self.steps.iter().any(|t| t.flags & flags::SUCCESS != 0),
            constraint_violated: self.steps.iter().any(|t| t.flags & flags::CONSTRAINT != 0),
            policy_version: self.steps.last().map_or(0, |t| t.header.policy_version),
        }
    }
}

/// `/episode/summary` messages.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeSummary {
    /// Index of the episode in this file.
    pub episode: u64,
    pub actor_id: u32,
    pub incarnation: u32,
    pub env_index: u32,
    /// The episode counter of its actor.
    pub actor_episode: u64,
    pub steps: u64,
    pub episode_return: f64,
    pub episode_cost: f64,
    pub success: bool,
    pub constraint_violated: bool,
    pub policy_version: u64,
}

/// `/episode/step` messages.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepRecord {
    pub episode: u64,
    pub step: u32,
    pub state: Vec<f64>,
    pub action: Vec<f32>,
    pub reward: f32,
    pub cost: f32,
    pub flags: u32,
    pub first: bool,
    pub terminal: bool,
    pub truncated: bool,
    pub success: bool,
    pub constraint_violated: bool,
    pub policy_version: u64,
    pub actor_id: u32,
    pub incarnation: u32,
    pub env_index: u32,
    /// The LS³ planner's δ_S relaxations for `action` ([`Transition::relaxations`];
    /// 0 in files written before it was recorded).
    #[serde(default)]
    pub relaxations: u32,
}

#[derive(Serialize, Deserialize)]
struct Time {
    sec: u64,
    nsec: u32,
}

/// How `/camera/rgb` frames are written. Protobuf is the default: the
/// smaller file and the faster writer (`safepix bench mcap`, BENCHMARKS.md).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum FrameEncoding {
    /// `foxglove.RawImage` in protobuf, its schema the SDK's descriptor.
    #[default]
    Protobuf,
    /// `foxglove.RawImage` as JSON with a JSON Schema, `data` in base64.
    Json,
}

/// `foxglove.RawImage` as JSON.
#[derive(Serialize, Deserialize)]
struct RawImage {
    timestamp: Time,
    frame_id: String,
    width: u32,
    height: u32,
    encoding: String,
    step: u32,
    data: String,
}

const RAW_IMAGE_SCHEMA: &str = r#"{
  "title": "foxglove.RawImage",
  "description": "A raw image",
  "type": "object",
  "properties": {
    "timestamp": {"type": "object", "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}},
    "frame_id": {"type": "string"},
    "width": {"type": "integer", "minimum": 0},
    "height": {"type": "integer", "minimum": 0},
    "encoding": {"type": "string"},
    "step": {"type": "integer", "minimum": 0},
    "data": {"type": "string", "contentEncoding": "base64"}
  }
}"#;

const STEP_SCHEMA: &str = r#"{
  "title": "safepix.Step",
  "type": "object",
  "properties": {
    "episode": {"type": "integer"}, "step": {"type": "integer"},
    "state": {"type": "array", "items": {"type": "number"}},
    "action": {"type": "array", "items": {"type": "number"}},
    "reward": {"type": "number"}, "cost": {"type": "number"}, "flags": {"type": "integer"},
    "first": {"type": "boolean"}, "terminal": {"type": "boolean"}, "truncated": {"type": "boolean"},
    "success": {"type": "boolean"}, "constraint_violated": {"type": "boolean"},
    "policy_version": {"type": "integer"}, "actor_id": {"type": "integer"},
    "incarnation": {"type": "integer"}, "env_index": {"type": "integer"},
    "relaxations": {"type": "integer"}
  }
}"#;

const SUMMARY_SCHEMA: &str = r#"{
  "title": "safepix.EpisodeSummary",
  "type": "object",
  "properties": {
    "episode": {"type": "integer"}, "actor_id": {"type": "integer"}, "incarnation": {"type": "integer"},
    "env_index": {"type": "integer"}, "actor_episode": {"type": "integer"}, "steps": {"type": "integer"},
    "episode_return": {"type": "number"}, "episode_cost": {"type": "number"},
    "success": {"type": "boolean"}, "constraint_violated": {"type": "boolean"},
    "policy_version": {"type": "integer"}
  }
}"#;

/// Training scalars (`/ls3/episode`, `/ls3/update`, `/slac/episode`,
/// `/slac/update`, `/slac/eval`): one JSON object per
/// message, plottable in Foxglove by path (`/ls3/update.losses.value_td`).
const SCALARS_SCHEMA: &str = r#"{
  "title": "safepix.TrainingScalars",
  "type": "object",
  "additionalProperties": true
}"#;

pub const TOPIC_FRAME: &str = "/camera/rgb";
pub const TOPIC_STEP: &str = "/episode/step";
pub const TOPIC_SUMMARY: &str = "/episode/summary";
const TICK_NS: u64 = 10_000_000;

/// Errors of dataset files.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("cannot create {path}")]
    Create {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot read {path}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("MCAP error in {path}")]
    Mcap {
        path: PathBuf,
        source: mcap::McapError,
    },
    #[error("cannot write {path} to disk")]
    Sync {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("malformed {topic} message in {path}: {detail}")]
    Malformed {
        path: PathBuf,
        topic: String,
        detail: String,
    },
}

/// Writes complete episodes into an MCAP file.
pub struct McapDataset {
    path: PathBuf,
    writer: mcap::Writer<BufWriter<File>>,
    encoding: FrameEncoding,
    /// A frame's encoded message, reused.
    frame_buf: Vec<u8>,
    frame_channel: u16,
    step_channel: u16,
    summary_channel: u16,
    /// Scalar topics, their channels created on first use.
    scalar_channels: BTreeMap<String, u16>,
    scalars_schema: Option<u16>,
    /// Message counter of the file (MCAP `sequence`).
    sequence: u32,
    /// The synthetic clock in ticks: one per env step (its frame and its
    /// step record share it), one per summary or scalars message.
    tick: u64,
    episodes: u64,
}

impl std::fmt::Debug for McapDataset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("McapDataset")
            .field("path", &self.path)
            .field("episodes", &self.episodes)
            .finish()
    }
}

impl McapDataset {
    /// Creates the file and its channels; `metadata` goes into a `safepix` metadata record.
    pub fn create(path: &Path, metadata: BTreeMap<String, String>) -> Result<Self, DatasetError> {
        Self::create_with(path, metadata, FrameEncoding::default())
    }

    /// `create`, its frames in `encoding`.
    pub fn create_with(
        path: &Path,
        metadata: BTreeMap<String, String>,
        encoding: FrameEncoding,
    ) -> Result<Self, DatasetError> {
        let file = File::create(path).map_err(|source| DatasetError::Create {
            path: path.to_owned(),
            source,
        })?;
        let mcap_err = |source| DatasetError::Mcap {
            path: path.to_owned(),
            source,
        };
        let mut writer = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Lz4))
            .profile("")
            .library(concat!("safepix ", env!("CARGO_PKG_VERSION")))
            .create(BufWriter::new(file))
            .map_err(mcap_err)?;
        let none = BTreeMap::new();
        let frame_channel = match encoding {
            FrameEncoding::Protobuf => {
                use foxglove::Encode as _;
                let schema = foxglove::messages::RawImage::get_schema()
                    .expect("foxglove.RawImage has a schema");
                let s = writer
                    .add_schema(&schema.name, &schema.encoding, &schema.data)
                    .map_err(mcap_err)?;
                let message_encoding = foxglove::messages::RawImage::get_message_encoding();
                writer
                    .add_channel(s, TOPIC_FRAME, &message_encoding, &none)
                    .map_err(mcap_err)?
            }
            FrameEncoding::Json => {
                let s = writer
                    .add_schema(
                        "foxglove.RawImage",
                        "jsonschema",
                        RAW_IMAGE_SCHEMA.as_bytes(),
                    )
                    .map_err(mcap_err)?;
                writer
                    .add_channel(s, TOPIC_FRAME, "json", &none)
                    .map_err(mcap_err)?
            }
        };
        let s = writer
            .add_schema("safepix.Step", "jsonschema", STEP_SCHEMA.as_bytes())
            .map_err(mcap_err)?;
        let step_channel = writer
            .add_channel(s, TOPIC_STEP, "json", &none)
            .map_err(mcap_err)?;
        let s = writer
            .add_schema(
                "safepix.EpisodeSummary",
                "jsonschema",
                SUMMARY_SCHEMA.as_bytes(),
            )
            .map_err(mcap_err)?;
        let summary_channel = writer
            .add_channel(s, TOPIC_SUMMARY, "json", &none)
            .map_err(mcap_err)?;
        writer
            .write_metadata(&mcap::records::Metadata {
                name: "safepix".into(),
                metadata,
            })
            .map_err(mcap_err)?;
        Ok(Self {
            path: path.to_owned(),
            writer,
            encoding,
            frame_buf: Vec::new(),
            frame_channel,
            step_channel,
            summary_channel,
            scalar_channels: BTreeMap::new(),
            scalars_schema: None,
            sequence: 0,
            tick: 0,
            episodes: 0,
        })
    }

    pub fn episodes(&self) -> u64 {
        self.episodes
    }

    /// One message at the current tick (the caller moves the clock on).
    fn put(&mut self, channel_id: u16, data: &[u8]) -> Result<(), DatasetError> {
        let log_time = self.tick * TICK_NS;
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence: self.sequence,
            log_time,
            publish_time: log_time,
        };
        self.sequence += 1;
        self.writer
            .write_to_known_channel(&header, data)
            .map_err(|source| DatasetError::Mcap {
                path: self.path.clone(),
                source,
            })
    }

    /// Appends one complete episode; returns its summary.
    pub fn write_episode(&mut self, episode: &Episode) -> Result<EpisodeSummary, DatasetError> {
        let index = self.episodes;
        for t in &episode.steps {
            // The frame and the step record of one instant share its log time.
            let log_time = self.tick * TICK_NS;
            let (sec, nsec) = (log_time / 1_000_000_000, (log_time % 1_000_000_000) as u32);
            let side = FRAME_SIDE as u32;
            let mut bytes = std::mem::take(&mut self.frame_buf);
            bytes.clear();
            match self.encoding {
                FrameEncoding::Protobuf => {
                    use foxglove::Encode as _;
                    foxglove::messages::RawImage {
                        timestamp: Some(foxglove::messages::Timestamp::new(sec as u32, nsec)),
                        frame_id: "camera".into(),
                        width: side,
                        height: side,
                        encoding: "rgb8".into(),
                        step: side * 3,
                        data: t.frame.to_vec().into(),
                    }
                    .encode(&mut bytes)
                    .expect("a Vec grows to fit");
                }
                FrameEncoding::Json => {
                    let image = RawImage {
                        timestamp: Time { sec, nsec },
                        frame_id: "camera".into(),
                        width: side,
                        height: side,
                        encoding: "rgb8".into(),
                        step: side * 3,
                        data: B64.encode(t.frame),
                    };
                    serde_json::to_writer(&mut bytes, &image).expect("RawImage serializes");
                }
            }
            let put = self.put(self.frame_channel, &bytes);
            self.frame_buf = bytes;
            put?;
            let record = step_record(index, t);
            let bytes = serde_json::to_vec(&record).expect("StepRecord serializes");
            self.put(self.step_channel, &bytes)?;
            self.tick += 1;
        }
        let summary = episode.summary(index);
        let bytes = serde_json::to_vec(&summary).expect("EpisodeSummary serializes");
        self.put(self.summary_channel, &bytes)?;
        self.tick += 1;
        self.episodes += 1;
        Ok(summary)
    }

    /// Appends one message of training scalars to `topic` (created on first
    /// use, JSON with a `safepix.TrainingScalars` schema), on the same clock
    /// as the episodes: it lands after the frames written before it.
    pub fn write_scalars(
        &mut self,
        topic: &str,
        value: &serde_json::Value,
    ) -> Result<(), DatasetError> {
        let mcap_err = |source| DatasetError::Mcap {
            path: self.path.clone(),
            source,
        };
        let channel = match self.scalar_channels.get(topic) {
            Some(&c) => c,
            None => {
                let schema = match self.scalars_schema {
                    Some(s) => s,
                    None => {
                        let s = self
                            .writer
                            .add_schema(
                                "safepix.TrainingScalars",
                                "jsonschema",
                                SCALARS_SCHEMA.as_bytes(),
                            )
                            .map_err(mcap_err)?;
                        self.scalars_schema = Some(s);
                        s
                    }
                };
                let c = self
                    .writer
                    .add_channel(schema, topic, "json", &BTreeMap::new())
                    .map_err(mcap_err)?;
                self.scalar_channels.insert(topic.to_owned(), c);
                c
            }
        };
        let bytes = serde_json::to_vec(value).expect("JSON values serialize");
        self.put(channel, &bytes)?;
        self.tick += 1;
        Ok(())
    }

    /// Writes the summary and puts the whole file, and its directory entry,
    /// on disk (a resume reads datasets and iteration files: an OS crash
    /// must not lose one a state file counts).
    pub fn finish(mut self) -> Result<u64, DatasetError> {
        self.writer.finish().map_err(|source| DatasetError::Mcap {
            path: self.path.clone(),
            source,
        })?;
        let sync_err = |source| DatasetError::Sync {
            path: self.path.clone(),
            source,
        };
        let file = self
            .writer
            .into_inner()
            .into_inner()
            .map_err(|e| sync_err(e.into_error()))?;
        file.sync_all().map_err(sync_err)?;
        let dir = self.path.parent().filter(|d| !d.as_os_str().is_empty());
        File::open(dir.unwrap_or(Path::new(".")))
            .and_then(|d| d.sync_all())
            .map_err(sync_err)?;
        Ok(self.episodes)
    }
}

fn step_record(episode: u64, t: &Transition) -> StepRecord {
    StepRecord {
        episode,
        step: t.header.step,
        state: t.state().to_vec(),
        action: t.action().to_vec(),
        reward: t.reward,
        cost: t.cost,
        flags: t.flags,
        first: t.flags & flags::FIRST != 0,
        terminal: t.flags & flags::TERMINAL != 0,
        truncated: t.flags & flags::TRUNCATED != 0,
        success: t.flags & flags::SUCCESS != 0,
        constraint_violated: t.flags & flags::CONSTRAINT != 0,
        policy_version: t.header.policy_version,
        actor_id: t.header.actor_id,
        incarnation: t.header.incarnation,
        env_index: t.header.env_index,
        relaxations: t.relaxations,
    }
}

/// Every message of a JSON `topic` (the training scalars) in an MCAP file, in order.
pub fn read_json_topic(path: &Path, topic: &str) -> Result<Vec<serde_json::Value>, DatasetError> {
    let bytes = read_bytes(path)?;
    let stream = mcap::MessageStream::new(&bytes).map_err(|source| DatasetError::Mcap {
        path: path.to_owned(),
        source,
    })?;
    let mut out = Vec::new();
    for message in stream {
        let message = message.map_err(|source| DatasetError::Mcap {
            path: path.to_owned(),
            source,
        })?;
        if message.channel.topic == topic {
            out.push(serde_json::from_slice(&message.data).map_err(|e| {
                DatasetError::Malformed {
                    path: path.to_owned(),
                    topic: topic.into(),
                    detail: e.to_string(),
                }
            })?);
        }
    }
    Ok(out)
}

/// One episode read back from a dataset file.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedEpisode {
    pub steps: Vec<StepRecord>,
    /// One 64×64 RGB8 frame per step record.
    pub frames: Vec<Vec<u8>>,
    pub summary: Option<EpisodeSummary>,
}

fn read_bytes(path: &Path) -> Result<Vec<u8>, DatasetError> {
    std::fs::read(path).map_err(|source| DatasetError::Read {
        path: path.to_owned(),
        source,
    })
}

/// The metadata key of the action noise σ a teacher dataset was taken with
/// (files from before it was recorded hold the reference's).
pub const TEACHER_NOISE_KEY: &str = "teacher_noise";
/// Metadata keys of an LS³ dataset's [`safepix_envs::EnvOptions`] ("true" /
/// "false"); a file without them was collected with the defaults.
pub const GOAL_ENDS_EPISODE_KEY: &str = "goal_ends_episode";
pub const CONSTRAINT_RANDOM_START_KEY: &str = "constraint_random_start";

/// The metadata key of the revision of the env's drawing the frames were
/// taken with ([`safepix_envs::frame_revision`]; files from before it was
/// recorded hold revision 1).
pub const FRAME_REVISION_KEY: &str = "frame_revision";

/// The frame revision a dataset's metadata records (1 where it records none).
pub fn recorded_frame_revision(meta: &BTreeMap<String, String>) -> Result<u32, String> {
    match meta.get(FRAME_REVISION_KEY) {
        None => Ok(1),
        Some(v) => v
            .parse()
            .map_err(|_| format!("{FRAME_REVISION_KEY} {v:?} is not a whole number")),
    }
}

/// The `safepix` metadata record of a dataset file (empty if it has none).
pub fn read_metadata(path: &Path) -> Result<BTreeMap<String, String>, DatasetError> {
    let bytes = read_bytes(path)?;
    let mcap_err = |source| DatasetError::Mcap {
        path: path.to_owned(),
        source,
    };
    for record in mcap::read::LinearReader::new(&bytes).map_err(mcap_err)? {
        if let mcap::records::Record::Metadata(m) = record.map_err(mcap_err)?
            && m.name == "safepix"
        {
            return Ok(m.metadata);
        }
    }
    Ok(BTreeMap::new())
}

/// Reads every episode of a dataset file, in file order.
pub fn read_dataset(path: &Path) -> Result<Vec<RecordedEpisode>, DatasetError> {
    let bytes = read_bytes(path)?;
    let malformed = |topic: &str, detail: String| DatasetError::Malformed {
        path: path.to_owned(),
        topic: topic.into(),
        detail,
    };
    let mut episodes: BTreeMap<u64, RecordedEpisode> = BTreeMap::new();
    let mut pending_frame: Option<Vec<u8>> = None;
    let stream = mcap::MessageStream::new(&bytes).map_err(|source| DatasetError::Mcap {
        path: path.to_owned(),
        source,
    })?;
    for message in stream {
        let message = message.map_err(|source| DatasetError::Mcap {
            path: path.to_owned(),
            source,
        })?;
        match message.channel.topic.as_str() {
            TOPIC_FRAME => {
                let (width, height, encoding, data) =
                    match message.channel.message_encoding.as_str() {
                        "protobuf" => {
                            use foxglove::Decode as _;
                            let image = foxglove::messages::RawImage::decode(&message.data[..])
                                .map_err(|e| malformed(TOPIC_FRAME, e.to_string()))?;
                            (
                                image.width,
                                image.height,
                                image.encoding,
                                image.data.to_vec(),
                            )
                        }
                        "json" => {
                            let image: RawImage = serde_json::from_slice(&message.data)
                                .map_err(|e| malformed(TOPIC_FRAME, e.to_string()))?;
                            let data = B64
                                .decode(image.data)
                                .map_err(|e| malformed(TOPIC_FRAME, e.to_string()))?;
                            (image.width, image.height, image.encoding, data)
                        }
                        other => {
                            return Err(malformed(
                                TOPIC_FRAME,
                                format!("message encoding {other:?} (protobuf or json expected)"),
                            ));
                        }
                    };
                let side = FRAME_SIDE as u32;
                if (width, height, encoding.as_str()) != (side, side, "rgb8")
                    || data.len() != FRAME_SIDE * FRAME_SIDE * 3
                {
                    return Err(malformed(
                        TOPIC_FRAME,
                        format!(
                            "a {width}×{height} {encoding} frame of {} bytes ({side}×{side} rgb8 expected)",
                            data.len()
                        ),
                    ));
                }
                pending_frame = Some(data);
            }
            TOPIC_STEP => {
                let step: StepRecord = serde_json::from_slice(&message.data)
                    .map_err(|e| malformed(TOPIC_STEP, e.to_string()))?;
                let frame = pending_frame.take().ok_or_else(|| {
                    malformed(TOPIC_STEP, "step without a preceding frame".into())
                })?;
                let e = episodes
                    .entry(step.episode)
                    .or_insert_with(|| RecordedEpisode {
                        steps: vec![],
                        frames: vec![],
                        summary: None,
                    });
                e.steps.push(step);
                e.frames.push(frame);
            }
            TOPIC_SUMMARY => {
                let s: EpisodeSummary = serde_json::from_slice(&message.data)
                    .map_err(|e| malformed(TOPIC_SUMMARY, e.to_string()))?;
                let e = episodes.get_mut(&s.episode).ok_or_else(|| {
                    malformed(TOPIC_SUMMARY, "summary of an unknown episode".into())
                })?;
                e.summary = Some(s);
            }
            _ => {}
        }
    }
    Ok(episodes.into_values().collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn episode(frames: u8) -> Episode {
        let steps = (0..frames)
            .map(|k| {
                // SAFETY: a transition is plain data; all zero bytes is valid.
                let mut t: Transition = unsafe { std::mem::zeroed() };
                t.header.step = u32::from(k);
                t.flags = if k == 0 { flags::FIRST } else { 0 };
                t.relaxations = u32::from(k % 3);
                if k + 1 == frames {
                    t.flags |= flags::TERMINAL;
                }
                for (i, p) in t.frame.iter_mut().enumerate() {
                    *p = (i as u8).wrapping_mul(k.wrapping_add(7));
                }
                t
            })
            .collect();
        Episode {
            key: StreamKey {
                actor_id: 0,
                incarnation: 0,
                env_index: 0,
            },
            episode: 0,
            steps,
        }
    }

    #[test]
    fn both_frame_encodings_read_back_the_frames_written() {
        let dir = std::env::temp_dir().join(format!("safepix-dataset-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let ep = episode(5);
        for (name, encoding) in [
            ("protobuf", FrameEncoding::Protobuf),
            ("json", FrameEncoding::Json),
        ] {
            let path = dir.join(format!("{name}.mcap"));
            let mut ds = McapDataset::create_with(&path, BTreeMap::new(), encoding).unwrap();
            ds.write_episode(&ep).unwrap();
            ds.write_episode(&ep).unwrap();
            assert_eq!(ds.finish().unwrap(), 2);
            let back = read_dataset(&path).unwrap();
            assert_eq!(back.len(), 2, "{name}");
            for b in &back {
                assert_eq!(b.frames.len(), ep.steps.len(), "{name}");
                for (f, t) in b.frames.iter().zip(&ep.steps) {
                    assert_eq!(f[..], t.frame[..], "{name}: a frame changed");
                }
                let relaxations: Vec<u32> = b.steps.iter().map(|s| s.relaxations).collect();
                assert_eq!(relaxations, [0, 1, 2, 0, 1], "{name}");
            }
        }
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_step_record_from_before_relaxations_were_recorded_reads_zero_of_them() {
        let old = r#"{"episode":0,"step":1,"state":[],"action":[0.1],"reward":-1.0,"cost":0.0,
            "flags":0,"first":false,"terminal":false,"truncated":false,"success":false,
            "constraint_violated":false,"policy_version":3,"actor_id":0,"incarnation":0,
            "env_index":0}"#;
        let step: StepRecord = serde_json::from_str(old).unwrap();
        assert_eq!((step.policy_version, step.relaxations), (3, 0));
    }

    #[test]
    fn a_frame_of_the_wrong_size_is_refused_by_name() {
        use foxglove::Encode as _;
        let dir = std::env::temp_dir().join(format!("safepix-dataset-bad-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("bad.mcap");
        let mut w = mcap::Writer::new(BufWriter::new(File::create(&path).unwrap())).unwrap();
        let schema = foxglove::messages::RawImage::get_schema().unwrap();
        let s = w
            .add_schema(&schema.name, &schema.encoding, &schema.data)
            .unwrap();
        let c = w
            .add_channel(s, TOPIC_FRAME, "protobuf", &BTreeMap::new())
            .unwrap();
        let mut buf = Vec::new();
        foxglove::messages::RawImage {
            width: 32,
            height: 32,
            encoding: "rgb8".into(),
            step: 96,
            data: vec![0u8; 32 * 32 * 3].into(),
            ..Default::default()
        }
        .encode(&mut buf)
        .unwrap();
        let header = mcap::records::MessageHeader {
            channel_id: c,
            sequence: 0,
            log_time: 0,
            publish_time: 0,
        };
        w.write_to_known_channel(&header, &buf).unwrap();
        w.finish().unwrap();
        drop(w);
        let err = read_dataset(&path).unwrap_err().to_string();
        assert!(err.contains("32×32 rgb8 frame"), "{err}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_dataset_without_a_frame_revision_is_revision_one() {
        let meta = |v: Option<&str>| -> BTreeMap<String, String> {
            v.map(|v| (FRAME_REVISION_KEY.to_owned(), v.to_owned()))
                .into_iter()
                .collect()
        };
        assert_eq!(recorded_frame_revision(&meta(None)), Ok(1));
        assert_eq!(recorded_frame_revision(&meta(Some("2"))), Ok(2));
        let e = recorded_frame_revision(&meta(Some("two"))).unwrap_err();
        assert!(
            e.contains("frame_revision \"two\" is not a whole number"),
            "{e}"
        );
    }
}
