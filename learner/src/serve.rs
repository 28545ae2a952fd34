//! The learner's loop over iceoryx2 services of any flavour (`ipc` between
//! processes, as the learner binary runs; `local` in one process, as the
//! in-process tests run a learner and its actors).
//!
//! [`Services`] holds what was created once (node, ports); [`Learner`] the
//! loop's state, with one handler per event: the queued transitions
//! ([`Learner::drain`]), a completed episode ([`Learner::on_episode`]), and
//! the tick ([`Learner::on_tick`]: dead actors, late joiners, the
//! algorithms' updates and evaluation requests); [`Learner::finish`] says
//! Stop and closes the run's accounting.

use std::collections::{BTreeMap, VecDeque};
use std::time::{Duration, Instant};

use anyhow::Context;
use iceoryx2::config::Config;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetAttachmentId;
use safepix_envs::PolicyKind;
use safepix_run_dir::RunDir;
use safepix_shm_schemas::topology::{self, EVENT_ACTOR_DEAD, LearnerPorts, Limits};
use safepix_shm_schemas::{Algorithm, Command, Phase, SCHEMA_VERSION};

use crate::dataset::{self, Episode, McapDataset};
use crate::ingest::Ingest;
use crate::{
    LearnerConfig, LearnerReport, Mode, READY_LINE, initial_snapshot, keep_earlier_mcap, live,
    liveness, ls3_online, progress, publish_control, publish_weights, slac_online, tap,
};

/// Period of the learner's housekeeping (dead actors, late joiners).
const TICK: Duration = Duration::from_millis(100);
/// Most transitions taken per loop turn before housekeeping and signals are looked at.
const DRAIN_BATCH: usize = 4096;
/// Completed episodes the benchmark keeps (the replay stand-in).
const BENCH_RING_EPISODES: usize = 16;

/// Runs the learner over services of flavour `S` until its mode is done or
/// it is told to stop.
pub(crate) fn run<S: Service + 'static>(cfg: &LearnerConfig) -> anyhow::Result<LearnerReport>
where
    iceoryx2::port::listener::Listener<S>: SynchronousMultiplexing,
{
    start_live(cfg)?;
    let services = Services::<S>::create(cfg)?;
    let mut learner = Learner::start(cfg, &services.ports)?;
    println!("{READY_LINE}");

    let ports = &services.ports;
    let waitset = WaitSetBuilder::new()
        .create::<S>()
        .map_err(|e| anyhow::anyhow!("waitset: {e:?}"))?;
    let transitions_guard = waitset
        .attach_notification(&ports.transitions_listener)
        .map_err(|e| anyhow::anyhow!("attach: {e:?}"))?;
    let tick_guard = waitset
        .attach_interval(TICK)
        .map_err(|e| anyhow::anyhow!("attach: {e:?}"))?;
    let mut backlog = false;
    let mut last_tick_work = Instant::now();
    while !learner.done {
        let mut actor_died = false;
        let mut ticked = false;
        let on_event = |id: WaitSetAttachmentId<S>| {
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
        if topology::stop_requested(&services.node, result) {
            progress::say("learner: termination requested, stopping the run");
            learner.report.interrupted = true;
            break;
        }
        backlog = learner.drain(ports)?;
        while let Ok(Some(_status)) = ports.status.receive() {}
        if actor_died || ticked {
            learner.reap_dead_actors::<S>(&services.iox_cfg);
        }
        if ticked {
            // Late joiners get the history (weights, control) on the next update.
            ports.weights.update_connections().ok();
            ports.control.update_connections().ok();
            tap::update_connections();
        }
        learner.on_tick(ports)?;
    }
    learner.finish(ports)
}

/// Serves the live view when the run asked for it, with the scalars topics
/// of its algorithm.
fn start_live(cfg: &LearnerConfig) -> anyhow::Result<()> {
    let Some(port) = cfg.live else {
        return Ok(());
    };
    let scalars: &[&str] = match &cfg.mode {
        Mode::Ls3 { .. } => &[ls3_online::TOPIC_EPISODE, ls3_online::TOPIC_UPDATE],
        Mode::SafeSlac { .. } => &[
            slac_online::TOPIC_EPISODE,
            slac_online::TOPIC_UPDATE,
            slac_online::TOPIC_EVAL,
        ],
        Mode::Collect { .. } | Mode::Bench { .. } => &[],
    };
    live::start(port, cfg.actors as u32, scalars)
}

/// What the learner creates once: its node and the run's services.
struct Services<S: Service> {
    iox_cfg: Config,
    node: Node<S>,
    ports: LearnerPorts<S>,
}

impl<S: Service + 'static> Services<S> {
    /// The learner's node, every service of the run and its tap, made
    /// private to this user.
    fn create(cfg: &LearnerConfig) -> anyhow::Result<Self> {
        let iox_cfg = topology::iceoryx_config(cfg.run_id)?;
        let node = NodeBuilder::new()
            .name(&topology::LEARNER_NODE_NAME.try_into()?)
            .config(&iox_cfg)
            .create::<S>()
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
        Ok(Self {
            iox_cfg,
            node,
            ports,
        })
    }
}

/// The learner loop's state.
struct Learner<'a> {
    cfg: &'a LearnerConfig,
    /// Collect: the dataset; LS³ and Safe SLAC: `run.mcap`.
    dataset: Option<McapDataset>,
    online: Option<ls3_online::Online>,
    slac: Option<slac_online::SlacOnline>,
    /// Bench: the last completed episodes.
    ring: VecDeque<Episode>,
    ingest: Ingest,
    report: LearnerReport,
    layout_hash: u64,
    control_seq: u64,
    started: Instant,
    collecting: progress::Progress,
    first_frame: Option<Instant>,
    last_frame: Instant,
    /// Collect: the episodes to write.
    target: Option<u64>,
    /// Bench: how long to count.
    bench_seconds: Option<f64>,
    done: bool,
}

impl<'a> Learner<'a> {
    /// Opens the run's output, starts the algorithm, publishes the first
    /// weights snapshot and says Start.
    fn start<S: Service>(cfg: &'a LearnerConfig, ports: &LearnerPorts<S>) -> anyhow::Result<Self> {
        let dataset = open_dataset(cfg)?;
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
                let (o, bytes) =
                    slac_online::SlacOnline::start(run_dir, cfg.env, &device, *resume)?;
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
            Mode::Collect { .. } | Mode::Bench { .. } => {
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
            ports,
            cfg.run_id,
            algorithm,
            layout_hash,
            first_version,
            &snapshot,
        )?;
        let phase = if dataset.is_some() {
            Phase::Collect
        } else {
            Phase::Training
        };
        let control_seq = 1;
        publish_control(
            ports,
            cfg.run_id,
            control_seq,
            Command::Start,
            phase,
            0,
            cfg.advertised_schema,
        );
        let (target, bench_seconds) = match &cfg.mode {
            Mode::Collect { episodes, .. } => (Some(*episodes), None),
            Mode::Bench { seconds, .. } => (None, Some(*seconds)),
            Mode::Ls3 { .. } | Mode::SafeSlac { .. } => (None, None),
        };
        Ok(Self {
            cfg,
            dataset,
            online,
            slac,
            ring: VecDeque::new(),
            ingest: Ingest::new(cfg.run_id),
            report: LearnerReport {
                run_id: format!("{:016x}", cfg.run_id),
                weights_bytes: snapshot.len(),
                ..LearnerReport::default()
            },
            layout_hash,
            control_seq,
            started: Instant::now(),
            collecting: progress::Progress::new(),
            first_frame: None,
            last_frame: Instant::now(),
            target,
            bench_seconds,
            done: target == Some(0),
        })
    }

    /// Takes what is queued, a bounded batch per turn (the one copy is
    /// inside `accept`); whether some is left.
    fn drain<S: Service>(&mut self, ports: &LearnerPorts<S>) -> anyhow::Result<bool> {
        for _ in 0..DRAIN_BATCH {
            let Some(sample) = ports.transitions.receive().context("receive transitions")? else {
                return Ok(false);
            };
            let now = Instant::now();
            self.first_frame.get_or_insert(now);
            self.last_frame = now;
            let (valid, completed) = self.ingest.accept_checked(sample.payload());
            if valid {
                live::frame(sample.payload());
                tap::transition(sample.payload());
                if let Some(s) = &mut self.slac {
                    s.on_transition(sample.payload())?;
                }
            }
            if let Some(episode) = completed {
                self.on_episode(episode)?;
            }
            if self.done {
                return Ok(false);
            }
        }
        Ok(true)
    }

    /// A complete episode: to Safe SLAC's or LS³'s training, to the
    /// collection's dataset, or to the benchmark's ring.
    fn on_episode(&mut self, episode: Episode) -> anyhow::Result<()> {
        if let (Some(s), Some(ds)) = (&mut self.slac, &mut self.dataset) {
            s.on_episode(&episode)?;
            return s.metrics.copy_to(ds);
        }
        if let (Some(o), Some(ds)) = (&mut self.online, &mut self.dataset) {
            let summary = ds.write_episode(&episode)?;
            self.report.episodes = ds.episodes();
            self.report.successes += u64::from(summary.success);
            self.report.violations += u64::from(summary.constraint_violated);
            o.on_episode(&episode)?;
            return o.metrics.copy_to(ds);
        }
        match (&mut self.dataset, self.target) {
            (Some(ds), Some(n)) if ds.episodes() < n => {
                let summary = ds.write_episode(&episode)?;
                let got = ds.episodes();
                self.report.episodes = got;
                self.report.successes += u64::from(summary.success);
                self.report.violations += u64::from(summary.constraint_violated);
                let (successes, violations) = (self.report.successes, self.report.violations);
                let elapsed = self.started.elapsed().as_secs_f64();
                self.collecting.throttled("collect", got, n, || {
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
                self.done |= got == n;
            }
            (Some(_), _) => {}
            (None, _) => {
                self.report.episodes += 1;
                if self.ring.len() == BENCH_RING_EPISODES {
                    self.ring.pop_front();
                }
                self.ring.push_back(episode);
            }
        }
        Ok(())
    }

    /// Whoever died: drops the unfinished episodes of every actor
    /// incarnation whose node is dead, and reclaims its resources.
    fn reap_dead_actors<S: Service>(&mut self, iox_cfg: &Config) {
        for (actor, incarnation) in liveness::reap_dead_actors::<S>(iox_cfg) {
            let dropped = self.ingest.drop_actor(actor, incarnation);
            progress::say(&format!(
                "learner: actor {actor} (incarnation {incarnation}) died; dropped {dropped} unfinished episode(s)"
            ));
            self.report
                .dead_actors
                .push(format!("{actor}/{incarnation}"));
            if let Some(s) = &mut self.slac {
                s.on_actor_dead(actor);
            }
        }
    }

    /// Every turn, after the queue: the benchmark's clock, LS³'s and Safe
    /// SLAC's updates (a new snapshot is published), Safe SLAC's evaluation
    /// requests, and the metrics into `run.mcap`.
    fn on_tick<S: Service>(&mut self, ports: &LearnerPorts<S>) -> anyhow::Result<()> {
        let cfg = self.cfg;
        if let (Some(s), Some(t0)) = (self.bench_seconds, self.first_frame)
            && t0.elapsed().as_secs_f64() >= s
        {
            self.done = true;
        }
        if let Some(o) = &mut self.online {
            if let Some(bytes) = o.poll()? {
                publish_weights(
                    ports,
                    cfg.run_id,
                    Algorithm::Ls3,
                    self.layout_hash,
                    o.version,
                    &bytes,
                )?;
                self.report.weights_bytes = bytes.len();
            }
            if let Some(ds) = &mut self.dataset {
                o.metrics.copy_to(ds)?;
            }
            self.done |= o.done();
        }
        if let Some(s) = &mut self.slac {
            if let Some(bytes) = s.poll()? {
                publish_weights(
                    ports,
                    cfg.run_id,
                    Algorithm::SafeSlac,
                    self.layout_hash,
                    s.version,
                    &bytes,
                )?;
                self.report.weights_bytes = bytes.len();
            }
            for (round, version) in s.evaluate_requests.drain(..) {
                self.control_seq += 1;
                publish_control(
                    ports,
                    cfg.run_id,
                    self.control_seq,
                    Command::Evaluate,
                    Phase::Training,
                    version,
                    cfg.advertised_schema,
                );
                progress::say(&format!(
                    "learner: asked for evaluation round {round} (policy version {version})"
                ));
            }
            if let Some(ds) = &mut self.dataset {
                s.metrics.copy_to(ds)?;
            }
            self.done |= s.done();
        }
        if self
            .bench_seconds
            .is_some_and(|s| self.started.elapsed().as_secs_f64() > s + 30.0)
        {
            anyhow::bail!("benchmark saw no frames within 30 s of its end");
        }
        Ok(())
    }

    /// Says Stop, closes the output and the algorithm, and counts what the
    /// actors still send while they leave.
    fn finish<S: Service>(mut self, ports: &LearnerPorts<S>) -> anyhow::Result<LearnerReport> {
        let cfg = self.cfg;
        self.control_seq += 1;
        publish_control(
            ports,
            cfg.run_id,
            self.control_seq,
            Command::Stop,
            Phase::Shutdown,
            0,
            cfg.advertised_schema,
        );
        let mut report = self.report;
        if let (Some(n), Some(ds)) = (self.target, &self.dataset) {
            self.collecting.line(&format!(
                "learner: collected {}/{n} episodes in {} ({} successes, {} violations)",
                ds.episodes(),
                progress::clock(self.started.elapsed().as_secs_f64()),
                report.successes,
                report.violations,
            ));
        }
        if let Some(ds) = self.dataset {
            report.episodes = ds.finish()?;
        }
        report.ls3 = self.online.as_ref().map(ls3_online::Online::summary);
        if let Some(s) = &mut self.slac {
            s.shutdown();
            report.slac = Some(s.summary());
            // run.mcap holds its metrics, not its frames: count training episodes.
            report.episodes = s.episodes;
        }
        let stats = self.ingest.stats();
        report.frames = self.ingest.frames;
        report.seconds = match self.first_frame {
            Some(t0) => (self.last_frame - t0).as_secs_f64(),
            None => 0.0,
        };
        report.frames_per_sec = report.frames as f64 / report.seconds.max(1e-9);
        report.dropped_episodes = stats.dropped_episodes;
        report.dropped_messages = stats.dropped_messages;
        report.orphans = stats.orphans;
        report.rejected = self.ingest.rejections().clone();
        report.frames_after_stop = drain_while_leaving(ports, cfg.run_id);
        report.tap = tap::report();
        tap::stop();
        Ok(report)
    }
}

/// Keeps taking (and counting) what actors send until every one has read
/// Stop and left, so the run's frame accounting closes: at least 200 ms, at
/// most 5 s.
fn drain_while_leaving<S: Service>(ports: &LearnerPorts<S>, run_id: u64) -> u64 {
    let mut after_stop = 0;
    let started_leaving = Instant::now();
    loop {
        while let Ok(Some(_)) = ports.transitions.receive() {
            after_stop += 1;
        }
        let waited = started_leaving.elapsed();
        if waited >= Duration::from_secs(5)
            || (waited >= Duration::from_millis(200)
                && topology::alive_run_nodes(run_id).is_ok_and(|n| n <= 1))
        {
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    while let Ok(Some(_)) = ports.transitions.receive() {
        after_stop += 1;
    }
    after_stop
}

/// The run's output: a collection's dataset (with what it was collected
/// with), or a training run's `run.mcap` (an earlier one is kept as a part
/// on resume); none for a benchmark.
fn open_dataset(cfg: &LearnerConfig) -> anyhow::Result<Option<McapDataset>> {
    let mut meta = BTreeMap::new();
    meta.insert("run_id".into(), format!("{:016x}", cfg.run_id));
    meta.insert("env".into(), cfg.env.name().into());
    let path = match &cfg.mode {
        Mode::Collect { out, .. } => {
            meta.insert("policy".into(), cfg.policy.name().into());
            collection_meta(cfg, &mut meta);
            out.clone()
        }
        Mode::Ls3 {
            run_dir, resume, ..
        }
        | Mode::SafeSlac {
            run_dir, resume, ..
        } => {
            if *resume {
                keep_earlier_mcap(run_dir)?;
            }
            let algo = if matches!(cfg.mode, Mode::Ls3 { .. }) {
                "ls3"
            } else {
                "safe-slac"
            };
            meta.insert("policy".into(), algo.into());
            RunDir::at(run_dir).run_mcap()
        }
        Mode::Bench { .. } => return Ok(None),
    };
    meta.insert("schema_version".into(), SCHEMA_VERSION.to_string());
    meta.insert("seed".into(), cfg.seed.to_string());
    Ok(Some(McapDataset::create(&path, meta)?))
}

/// What a collected dataset records of how it was taken: the teacher's σ,
/// the frame revision, the LS³ episode options and the task's sizes.
fn collection_meta(cfg: &LearnerConfig, meta: &mut BTreeMap<String, String>) {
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
}
