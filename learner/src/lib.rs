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
pub mod slac_online;
pub mod socket;
pub mod tap;

use safepix_run_dir::RunDir;
use std::collections::{BTreeMap, VecDeque};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetAttachmentId;
use safepix_envs::{EnvKind, PolicyKind};
use safepix_models::ls3::{Encoder, encoder_layout_hash};
use safepix_models::{ModelDevice, save_module};
use safepix_shm_schemas::topology::{self, EVENT_ACTOR_DEAD, LearnerPorts, Limits};
use safepix_shm_schemas::{
    Algorithm, Command, Control, Phase, SCHEMA_VERSION, WeightsHeader, checksum,
};
use serde::Serialize;

use crate::dataset::{Episode, McapDataset};
use crate::ingest::{Ingest, Rejections};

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
/// Period of the learner's housekeeping (dead actors, late joiners).
const TICK: Duration = Duration::from_millis(100);
/// Most transitions taken per loop turn before housekeeping and signals are looked at.
const DRAIN_BATCH: usize = 4096;
/// Completed episodes the benchmark keeps (the replay stand-in).
const BENCH_RING_EPISODES: usize = 16;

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
    if let Mode::Bench {
        socket: Some(path),
        seconds,
    } = &cfg.mode
    {
        return socket::run_socket_bench(cfg, path, *seconds);
    }
    if let Some(port) = cfg.live {
        let scalars: &[&str] = match &cfg.mode {
            Mode::Ls3 { .. } => &[ls3_online::TOPIC_EPISODE, ls3_online::TOPIC_UPDATE],
            Mode::SafeSlac { .. } => &[
                slac_online::TOPIC_EPISODE,
                slac_online::TOPIC_UPDATE,
                slac_online::TOPIC_EVAL,
            ],
            Mode::Collect { .. } | Mode::Bench { .. } => &[],
        };
        live::start(port, cfg.actors as u32, scalars)?;
    }
    let iox_cfg = topology::iceoryx_config(cfg.run_id)?;
    let node = NodeBuilder::new()
        .name(&topology::LEARNER_NODE_NAME.try_into()?)
        .config(&iox_cfg)
        .create::<ipc::Service>()
        .map_err(|e| anyhow::anyhow!("cannot create learner node: {e:?}"))?;
    let limits = Limits::for_actors(cfg.actors, cfg.envs_per_actor);
    let ports = topology::create_learner(&node, cfg.run_id, limits, cfg.advertised_schema)
        .with_context(|| {
            format!(
                "learner cannot create the services of run {:016x}",
                cfg.run_id
            )
        })?;
    tap::start(&node, cfg.run_id, cfg.advertised_schema).context("create the run's tap")?;
    topology::make_run_private(cfg.run_id).context("make the run's shared memory private")?;

    let mut dataset = match &cfg.mode {
        Mode::Collect { out, .. } => {
            let mut meta = BTreeMap::new();
            meta.insert("run_id".into(), format!("{:016x}", cfg.run_id));
            meta.insert("env".into(), cfg.env.name().into());
            meta.insert("policy".into(), cfg.policy.name().into());
            if cfg.policy == PolicyKind::Teacher
                && let Some(sigma) = cfg
                    .teacher_noise
                    .or_else(|| safepix_envs::teacher_noise(cfg.env))
            {
                meta.insert(dataset::TEACHER_NOISE_KEY.into(), sigma.to_string());
            }
            meta.insert(
                dataset::FRAME_REVISION_KEY.into(),
                safepix_envs::frame_revision(cfg.env).to_string(),
            );
            if cfg.env.is_ls3() {
                let o = cfg.env_options;
                meta.insert(
                    dataset::GOAL_ENDS_EPISODE_KEY.into(),
                    o.goal_ends_episode.to_string(),
                );
                meta.insert(
                    dataset::CONSTRAINT_RANDOM_START_KEY.into(),
                    o.constraint_random_start.to_string(),
                );
            }
            let env = safepix_envs::make_env_with(cfg.env, cfg.policy, cfg.env_options);
            meta.insert("horizon".into(), env.spec().horizon.to_string());
            meta.insert("state_dim".into(), env.spec().state_dim.to_string());
            meta.insert("obs_channels".into(), env.spec().obs_channels.to_string());
            meta.insert("schema_version".into(), SCHEMA_VERSION.to_string());
            meta.insert("seed".into(), cfg.seed.to_string());
            Some(McapDataset::create(out, meta)?)
        }
        Mode::Ls3 { run_dir, .. } | Mode::SafeSlac { run_dir, .. } => {
            if let Mode::SafeSlac { resume: true, .. } | Mode::Ls3 { resume: true, .. } = cfg.mode {
                keep_earlier_mcap(run_dir)?;
            }
            let mut meta = BTreeMap::new();
            meta.insert("run_id".into(), format!("{:016x}", cfg.run_id));
            meta.insert("env".into(), cfg.env.name().into());
            let algo = if matches!(cfg.mode, Mode::Ls3 { .. }) {
                "ls3"
            } else {
                "safe-slac"
            };
            meta.insert("policy".into(), algo.into());
            meta.insert("schema_version".into(), SCHEMA_VERSION.to_string());
            meta.insert("seed".into(), cfg.seed.to_string());
            Some(McapDataset::create(&RunDir::at(run_dir).run_mcap(), meta)?)
        }
        Mode::Bench { .. } => None,
    };

    let mut online = None;
    let mut slac = None;
    let (snapshot, layout_hash, algorithm) = match &cfg.mode {
        Mode::SafeSlac {
            run_dir,
            device,
            resume,
        } => {
            let device =
                safepix_models::open_device(*device).context("the learner's burn device")?;
            let (o, bytes) = slac_online::SlacOnline::start(run_dir, cfg.env, &device, *resume)?;
            let hash = o.layout_hash;
            slac = Some(o);
            (bytes, hash, Algorithm::SafeSlac)
        }
        Mode::Ls3 {
            run_dir,
            device,
            resume,
        } => {
            let device =
                safepix_models::open_device(*device).context("the learner's burn device")?;
            let (o, bytes) = ls3_online::Online::start(run_dir, &device, *resume)?;
            let hash = o.layout_hash;
            online = Some(o);
            (bytes, hash, Algorithm::Ls3)
        }
        _ => {
            let (bytes, hash) = initial_snapshot(cfg.seed);
            (bytes, hash, Algorithm::Collect)
        }
    };
    // Version 1, or a resumed run's version.
    let first_version = slac
        .as_ref()
        .map(|s| s.version)
        .or(online.as_ref().map(|o| o.version))
        .unwrap_or(1);
    publish_weights(
        &ports,
        cfg.run_id,
        algorithm,
        layout_hash,
        first_version,
        &snapshot,
    )?;
    let mut control_seq = 1;
    let phase = if dataset.is_some() {
        Phase::Collect
    } else {
        Phase::Training
    };
    publish_control(
        &ports,
        cfg.run_id,
        control_seq,
        Command::Start,
        phase,
        0,
        cfg.advertised_schema,
    );
    println!("{READY_LINE}");

    let waitset = WaitSetBuilder::new()
        .create::<ipc::Service>()
        .map_err(|e| anyhow::anyhow!("waitset: {e:?}"))?;
    let transitions_guard = waitset
        .attach_notification(&ports.transitions_listener)
        .map_err(|e| anyhow::anyhow!("attach: {e:?}"))?;
    let tick_guard = waitset
        .attach_interval(TICK)
        .map_err(|e| anyhow::anyhow!("attach: {e:?}"))?;

    let mut ingest = Ingest::new(cfg.run_id);
    let mut ring: VecDeque<Episode> = VecDeque::new();
    let mut report = LearnerReport {
        run_id: format!("{:016x}", cfg.run_id),
        weights_bytes: snapshot.len(),
        ..LearnerReport::default()
    };
    let started = Instant::now();
    let mut collecting = progress::Progress::new();
    let mut first_frame: Option<Instant> = None;
    let mut last_frame = Instant::now();
    let target = match &cfg.mode {
        Mode::Collect { episodes, .. } => Some(*episodes),
        Mode::Bench { .. } | Mode::Ls3 { .. } | Mode::SafeSlac { .. } => None,
    };
    let bench_seconds = match &cfg.mode {
        Mode::Bench { seconds, .. } => Some(*seconds),
        Mode::Collect { .. } | Mode::Ls3 { .. } | Mode::SafeSlac { .. } => None,
    };

    let mut done = target == Some(0);
    let mut backlog = false;
    let mut last_tick_work = Instant::now();
    while !done {
        let mut actor_died = false;
        let mut ticked = false;
        let on_event = |id: WaitSetAttachmentId<ipc::Service>| {
            if id.has_event_from(&transitions_guard) {
                ports
                    .transitions_listener
                    .try_wait(|e| actor_died |= e.id == EVENT_ACTOR_DEAD)
                    .ok();
            }
            if id.has_event_from(&tick_guard) {
                ticked = true;
            }
            CallbackProgression::Continue
        };
        // With a backlog, only look (signals, events) without sleeping.
        let result = if backlog {
            waitset.wait_and_process_once_with_timeout(on_event, Duration::ZERO)
        } else {
            waitset.wait_and_process_once(on_event)
        }
        .map_err(|e| anyhow::anyhow!("waitset: {e:?}"))?;
        // The tick's work must not starve behind a queue that never empties.
        if last_tick_work.elapsed() >= TICK {
            ticked = true;
        }
        if ticked {
            last_tick_work = Instant::now();
        }
        if topology::stop_requested(&node, result) {
            progress::say("learner: termination requested, stopping the run");
            report.interrupted = true;
            break;
        }

        // Drain what is queued, a bounded batch per turn: the one copy is
        // inside `accept`.
        backlog = false;
        for taken in 0.. {
            if taken == DRAIN_BATCH {
                backlog = true;
                break;
            }
            let Some(sample) = ports.transitions.receive().context("receive transitions")? else {
                break;
            };
            let now = Instant::now();
            first_frame.get_or_insert(now);
            last_frame = now;
            let (valid, completed) = ingest.accept_checked(sample.payload());
            if valid {
                live::frame(sample.payload());
                tap::transition(sample.payload());
            }
            if valid && let Some(s) = &mut slac {
                s.on_transition(sample.payload())?;
            }
            let Some(episode) = completed else {
                continue;
            };
            if let (Some(s), Some(ds)) = (&mut slac, &mut dataset) {
                s.on_episode(&episode)?;
                s.metrics.copy_to(ds)?;
                continue;
            }
            if let (Some(o), Some(ds)) = (&mut online, &mut dataset) {
                let summary = ds.write_episode(&episode)?;
                report.episodes = ds.episodes();
                report.successes += u64::from(summary.success);
                report.violations += u64::from(summary.constraint_violated);
                o.on_episode(&episode)?;
                o.metrics.copy_to(ds)?;
                continue;
            }
            match (&mut dataset, target) {
                (Some(ds), Some(n)) if ds.episodes() < n => {
                    let summary = ds.write_episode(&episode)?;
                    report.episodes = ds.episodes();
                    report.successes += u64::from(summary.success);
                    report.violations += u64::from(summary.constraint_violated);
                    let got = ds.episodes();
                    let (successes, violations) = (report.successes, report.violations);
                    let elapsed = started.elapsed().as_secs_f64();
                    collecting.throttled("collect", got, n, || {
                        format!(
                            "learner: collect {} episodes {got}/{n} · successes {successes} · violations {violations} · last: actor {}/{}, {} steps, return {:.1} · {} elapsed, ETA {}",
                            progress::bar(got, n, 20),
                            summary.actor_id,
                            summary.incarnation,
                            summary.steps,
                            summary.episode_return,
                            progress::clock(elapsed),
                            progress::clock(elapsed / got as f64 * (n - got) as f64),
                        )
                    });
                    if ds.episodes() == n {
                        done = true;
                    }
                }
                (Some(_), _) => {}
                (None, _) => {
                    report.episodes += 1;
                    if ring.len() == BENCH_RING_EPISODES {
                        ring.pop_front();
                    }
                    ring.push_back(episode);
                }
            }
            if done {
                break;
            }
        }
        while let Ok(Some(_status)) = ports.status.receive() {}

        if actor_died || ticked {
            // Whoever died: drop the unfinished episodes of every actor
            // incarnation whose node is dead, and reclaim its resources.
            for (actor, incarnation) in liveness::reap_dead_actors::<ipc::Service>(&iox_cfg) {
                let dropped = ingest.drop_actor(actor, incarnation);
                progress::say(&format!(
                    "learner: actor {actor} (incarnation {incarnation}) died; dropped {dropped} unfinished episode(s)"
                ));
                report.dead_actors.push(format!("{actor}/{incarnation}"));
                if let Some(s) = &mut slac {
                    s.on_actor_dead(actor);
                }
            }
        }
        if ticked {
            // Late joiners get the history (weights, control) on the next update.
            ports.weights.update_connections().ok();
            ports.control.update_connections().ok();
            tap::update_connections();
        }
        if let (Some(s), Some(t0)) = (bench_seconds, first_frame)
            && t0.elapsed().as_secs_f64() >= s
        {
            done = true;
        }
        if let Some(o) = &mut online {
            if let Some(bytes) = o.poll()? {
                publish_weights(
                    &ports,
                    cfg.run_id,
                    Algorithm::Ls3,
                    layout_hash,
                    o.version,
                    &bytes,
                )?;
                report.weights_bytes = bytes.len();
            }
            if let Some(ds) = &mut dataset {
                o.metrics.copy_to(ds)?;
            }
            done |= o.done();
        }
        if let Some(s) = &mut slac {
            if let Some(bytes) = s.poll()? {
                publish_weights(
                    &ports,
                    cfg.run_id,
                    Algorithm::SafeSlac,
                    layout_hash,
                    s.version,
                    &bytes,
                )?;
                report.weights_bytes = bytes.len();
            }
            for (round, version) in s.evaluate_requests.drain(..) {
                control_seq += 1;
                publish_control(
                    &ports,
                    cfg.run_id,
                    control_seq,
                    Command::Evaluate,
                    Phase::Training,
                    version,
                    cfg.advertised_schema,
                );
                progress::say(&format!(
                    "learner: asked for evaluation round {round} (policy version {version})"
                ));
            }
            if let Some(ds) = &mut dataset {
                s.metrics.copy_to(ds)?;
            }
            done |= s.done();
        }
        if bench_seconds.is_some_and(|s| started.elapsed().as_secs_f64() > s + 30.0) {
            anyhow::bail!("benchmark saw no frames within 30 s of its end");
        }
    }
    control_seq += 1;
    publish_control(
        &ports,
        cfg.run_id,
        control_seq,
        Command::Stop,
        Phase::Shutdown,
        0,
        cfg.advertised_schema,
    );

    if let (Some(n), Some(ds)) = (target, &dataset) {
        collecting.line(&format!(
            "learner: collected {}/{n} episodes in {} ({} successes, {} violations)",
            ds.episodes(),
            progress::clock(started.elapsed().as_secs_f64()),
            report.successes,
            report.violations,
        ));
    }
    if let Some(ds) = dataset {
        report.episodes = ds.finish()?;
    }
    report.ls3 = online.as_ref().map(ls3_online::Online::summary);
    if let Some(s) = &mut slac {
        s.shutdown();
        report.slac = Some(s.summary());
        // run.mcap holds its metrics, not its frames: count training episodes.
        report.episodes = s.episodes;
    }
    let stats = ingest.stats();
    report.frames = ingest.frames;
    report.seconds = match first_frame {
        Some(t0) => (last_frame - t0).as_secs_f64(),
        None => 0.0,
    };
    report.frames_per_sec = report.frames as f64 / report.seconds.max(1e-9);
    report.dropped_episodes = stats.dropped_episodes;
    report.dropped_messages = stats.dropped_messages;
    report.orphans = stats.orphans;
    report.rejected = ingest.rejections().clone();
    // Keep taking (and counting) what actors send until every one has read
    // Stop and left, so the run's frame accounting closes: at least 200 ms,
    // at most 5 s.
    let started_leaving = Instant::now();
    loop {
        while let Ok(Some(_)) = ports.transitions.receive() {
            report.frames_after_stop += 1;
        }
        let waited = started_leaving.elapsed();
        if waited >= Duration::from_secs(5)
            || (waited >= Duration::from_millis(200)
                && topology::alive_run_nodes(cfg.run_id).is_ok_and(|n| n <= 1))
        {
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    while let Ok(Some(_)) = ports.transitions.receive() {
        report.frames_after_stop += 1;
    }
    report.tap = tap::report();
    tap::stop();
    Ok(report)
}
