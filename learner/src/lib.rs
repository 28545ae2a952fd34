//! The learner process.
//!
//! One process per run. It creates every service of the run (see
//! `safepix_shm_schemas::topology`), publishes a real weights snapshot, says
//! Start, then sleeps on a WaitSet until transitions arrive: each one is
//! validated in place (schema, run id, finite numbers) and copied once into
//! episode storage; complete episodes go to the dataset, and the unfinished
//! episodes of actors that die are dropped.
//!
//! Modes: `collect` (write exactly N complete episodes to an MCAP dataset)
//! and `bench` (count frames for a fixed time, over shared memory or over the
//! Unix-socket copy baseline). The training modes (`ls3`, `safe-slac`) build
//! on the same loop.

pub mod assembler;
pub mod dataset;
pub mod ingest;
pub mod live;
pub mod liveness;
pub mod ls3;
pub mod ls3_online;
pub mod metrics;
pub mod progress;
pub mod replay;
pub mod replay_log;
mod serve;
pub mod slac_online;
pub mod socket;
pub mod tap;

use std::path::PathBuf;

use anyhow::Context;
use iceoryx2::prelude::*;
use safepix_envs::{EnvKind, PolicyKind};
use safepix_models::ls3::{Encoder, encoder_layout_hash};
use safepix_models::{ModelDevice, save_module};
use safepix_run_dir::RunDir;
use safepix_shm_schemas::topology::LearnerPorts;
use safepix_shm_schemas::{
    Algorithm, Command, Control, Phase, SCHEMA_VERSION, WeightsHeader, checksum,
};
use serde::Serialize;

use crate::ingest::Rejections;

/// What the learner does with the episodes.
#[derive(Debug, Clone, PartialEq)]
pub enum Mode {
    /// Write exactly `episodes` complete episodes to `out`, then stop the run.
    Collect { episodes: u64, out: PathBuf },
    /// Count frames for `seconds` over shared memory (or, with `socket`, over
    /// the Unix-socket copy baseline), keeping completed episodes in a ring.
    Bench {
        seconds: f64,
        socket: Option<PathBuf>,
    },
    /// LS³'s online iterations (config in `RUN_DIR/ls3.json`) on `device`;
    /// every online episode goes to `RUN_DIR/run.mcap`.
    Ls3 {
        run_dir: PathBuf,
        device: safepix_models::DeviceChoice,
        /// Continue the run in `run_dir` from its last checkpoint and the
        /// online episodes of `RUN_DIR/online/`.
        resume: bool,
    },
    /// Continuous Safe SLAC (schedule in `RUN_DIR/slac.json`) on `device`;
    /// run.mcap holds the /slac/* metrics topics.
    SafeSlac {
        run_dir: PathBuf,
        device: safepix_models::DeviceChoice,
        /// Continue the run in `run_dir` from its last checkpoint and replay log.
        resume: bool,
    },
}

/// Everything the learner process needs to know.
#[derive(Debug, Clone)]
pub struct LearnerConfig {
    pub run_id: u64,
    pub actors: usize,
    pub envs_per_actor: usize,
    pub env: EnvKind,
    pub policy: PolicyKind,
    /// The LS³ teacher's action noise σ the actors were told (`None`: the
    /// reference's); a collected dataset records the σ it was taken with.
    pub teacher_noise: Option<f64>,
    /// How the actors build their tasks; a collected dataset records it.
    pub env_options: safepix_envs::EnvOptions,
    pub seed: u64,
    pub mode: Mode,
    /// The schema version the services advertise. Always [`SCHEMA_VERSION`]
    /// except in the test that proves mismatched peers are refused.
    pub advertised_schema: u32,
    /// Serve the live view on 127.0.0.1:PORT (`live`).
    pub live: Option<u16>,
}

/// What the learner did, printed as JSON when it exits.
#[derive(Debug, Clone, Default, Serialize)]
pub struct LearnerReport {
    pub run_id: String,
    pub episodes: u64,
    /// Written episodes that reached the goal set.
    pub successes: u64,
    /// Written episodes with at least one constraint violation.
    pub violations: u64,
    pub frames: u64,
    pub seconds: f64,
    pub frames_per_sec: f64,
    pub dropped_episodes: u64,
    pub dropped_messages: u64,
    pub orphans: u64,
    /// Messages that arrived after Stop, while the actors were leaving
    /// (received and counted, not stored).
    pub frames_after_stop: u64,
    pub rejected: Rejections,
    pub dead_actors: Vec<String>,
    pub weights_bytes: usize,
    pub interrupted: bool,
    /// LS³ mode: the online figures (success / violation rates, …).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ls3: Option<serde_json::Value>,
    /// Safe SLAC mode: the run's figures (evaluation returns, λ, …).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub slac: Option<serde_json::Value>,
    /// What the run's tap sent to tools (`tap.rs`).
    pub tap: tap::TapReport,
}

/// Line the learner prints on stdout once every service exists.
pub const READY_LINE: &str = "safepix-learner ready";

/// Serializes the LS³ VAE encoder at initialisation: the snapshot the collect
/// and benchmark modes publish, so the weights path carries a realistic size.
pub fn initial_snapshot(seed: u64) -> (Vec<u8>, u64) {
    let device = ModelDevice::flex();
    device.seed(seed);
    let encoder = Encoder::init(&device);
    (save_module(&encoder), encoder_layout_hash(&device))
}

/// Publishes one weights snapshot, written once into a loaned slice.
pub fn publish_weights<S: Service>(
    ports: &LearnerPorts<S>,
    run_id: u64,
    algorithm: Algorithm,
    layout_hash: u64,
    version: u64,
    bytes: &[u8],
) -> anyhow::Result<()> {
    let mut sample = ports
        .weights
        .loan_slice_uninit(bytes.len())
        .map_err(|e| anyhow::anyhow!("loan weights: {e:?}"))?;
    *sample.user_header_mut() = WeightsHeader {
        schema_version: SCHEMA_VERSION,
        algorithm: algorithm as u32,
        run_id,
        layout_hash,
        policy_version: version,
        byte_len: bytes.len() as u64,
        checksum: checksum(bytes),
    };
    sample
        .write_from_slice(bytes)
        .send()
        .map_err(|e| anyhow::anyhow!("send weights: {e:?}"))?;
    ports.control_notifier.notify().ok();
    Ok(())
}

fn publish_control<S: Service>(
    ports: &LearnerPorts<S>,
    run_id: u64,
    seq: u64,
    command: Command,
    phase: Phase,
    policy_version: u64,
    schema: u32,
) {
    let c = Control {
        schema_version: schema,
        command: command as u32,
        run_id,
        seq,
        phase: phase as u32,
        // A version past u32 (never, in practice) names none.
        policy_version: u32::try_from(policy_version).unwrap_or(0),
    };
    ports.control.send_copy(c).ok();
    ports.control_notifier.notify().ok();
}

/// A resumed run's earlier `run.mcap` becomes `run.part-K.mcap` (the first
/// free K), so the new one starts clean and nothing is lost.
fn keep_earlier_mcap(run_dir: &std::path::Path) -> anyhow::Result<()> {
    let current = RunDir::at(run_dir).run_mcap();
    if !current.exists() {
        return Ok(());
    }
    let part = (0..)
        .map(|k| run_dir.join(format!("run.part-{k}.mcap")))
        .find(|p| !p.exists())
        .expect("a free name");
    std::fs::rename(&current, &part)
        .with_context(|| format!("rename {} to {}", current.display(), part.display()))
}

/// Runs the learner until its mode is done or it is told to stop.
pub fn run(cfg: &LearnerConfig) -> anyhow::Result<LearnerReport> {
    run_on::<ipc::Service>(cfg)
}

/// [`run`] over iceoryx2 services of flavour `S`: `ipc` between processes
/// (the learner binary), `local` when the learner and its actors are
/// threads of one process (the in-process tests). The socket benchmark
/// runs without services.
pub fn run_on<S: Service + 'static>(cfg: &LearnerConfig) -> anyhow::Result<LearnerReport>
where
    iceoryx2::port::listener::Listener<S>: SynchronousMultiplexing,
{
    if let Mode::Bench {
        socket: Some(path),
        seconds,
    } = &cfg.mode
    {
        return socket::run_socket_bench(cfg, path, *seconds);
    }
    serve::run::<S>(cfg)
}
