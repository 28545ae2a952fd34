//! The learner's `safe-slac` mode: continuous Safe SLAC (`safe-slac.md`,
//! "Schedule").
//!
//! Two threads. The learner's loop (this module's [`SlacOnline`], called by
//! `lib.rs`) never stops draining the actors: every valid training
//! transition goes into the sequence replay at once (its action normalised
//! to [−1, 1]) and its real cost into λ; complete episodes are logged;
//! evaluation episodes (flagged EVAL) only fill evaluation rounds. The
//! training thread waits for the warm-up's data, runs the warm-up's
//! latent-model updates, then runs update pairs (one latent-model update and
//! one SAC update) while it has credit — `updates_per_step` per training
//! agent step collected after the warm-up — and hands a policy snapshot to
//! publish every `publish_every` pairs. Actors pace themselves on those
//! versions (`SlacSchedule::pacing`), so the ratio holds and no send ever
//! waits on the learner.
//!
//! Version 1 is the untrained policy: actors take warm-up noise with it.
//! Evaluation rounds are asked for every `eval_every` training env steps
//! and once at the end; the run ends when the last round is in.

use safepix_run_dir::RunDir;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, Sender, channel};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::Context;
use burn::prelude::*;
use safepix_envs::rng::{Rng, derive_seed};
use safepix_envs::{EnvKind, PolicyKind, make_env};
use safepix_models::slac::acting::{ActionScale, EVAL_SECOND_ENV_INDEX, policy_layout_hash};
use safepix_models::slac::lagrange::Lagrange;
use safepix_models::slac::schedule::SlacSchedule;
use safepix_models::slac::train::{SacLosses, SlacTrainConfig, SlacTrainer, Windows};
use safepix_shm_schemas::{Transition, flags};
use serde::Serialize;

use crate::dataset::Episode;
use crate::ls3_online::write_checkpoint;
use crate::metrics::MetricsLog;
use crate::progress::{Progress, bar, clock, eta};
use crate::replay::{Replay, ReplayConfig};

/// run.mcap topics of the metrics lines.
pub const TOPIC_EPISODE: &str = "/slac/episode";
pub const TOPIC_UPDATE: &str = "/slac/update";
pub const TOPIC_EVAL: &str = "/slac/eval";

/// Longest the run waits for its final evaluation round.
const FINAL_EVAL_TIMEOUT: Duration = Duration::from_secs(600);
/// Consecutive non-finite losses after which training gives up.
const MAX_NON_FINITE: u64 = 100;
/// How often `poll` redraws the progress line between episodes.
const POLL_PROGRESS: Duration = Duration::from_millis(500);

/// What both threads touch.
struct Shared {
    replay: Mutex<Replay>,
    lagrange: Mutex<Lagrange>,
    /// Training agent steps taken into the replay.
    agent_steps: AtomicU64,
    /// Set when the run has its env steps: training runs out its credit, then ends.
    stop: AtomicBool,
    /// Set when the run is interrupted: training ends at once.
    abort: AtomicBool,
    /// Deterministic mode: update pairs done, and the warm-up's updates done.
    updates: AtomicU64,
    /// The warm-up's latent-model updates done.
    warmup_updates: AtomicU64,
    warmup_done: AtomicBool,
    /// Deterministic mode: what the learner loop has taken in.
    gate: Mutex<Gate>,
}

/// Deterministic mode: the learner loop takes the next message into the
/// replay only once the updates the steps before it earned are done, and
/// holds it at an episode end while a checkpoint is due (written there, so
/// a resumed actor starts at an episode's beginning).
#[derive(Debug, Default)]
struct Gate {
    /// Messages taken (the replay log's records).
    records: u64,
    /// Records written through to the log file.
    flushed: u64,
    /// Training episodes whose last message was taken.
    episodes: u64,
    /// The last message taken ended an episode (or none was taken yet).
    at_episode_end: bool,
    /// The trainer passed a checkpoint interval; written at the next episode end.
    checkpoint_due: bool,
}

impl Gate {
    /// A run's gate before its first message: at an episode's start.
    fn at_start() -> Self {
        Self {
            at_episode_end: true,
            ..Self::default()
        }
    }
}

/// A training episode's line, before it is logged.
#[derive(Debug)]
struct EpisodeInfo {
    actor_id: u32,
    policy_version: u64,
    warmup: bool,
    steps: u64,
    reward_return: f64,
    cost_return: f64,
}

/// A message waiting at the gate (deterministic mode).
#[derive(Debug)]
struct Pending {
    stream: u64,
    first: bool,
    ends: bool,
    frame: Vec<u8>,
    action: Vec<f32>,
    reward: f32,
    cost: f32,
}

/// From the training thread to the learner's loop.
enum FromTrainer {
    /// Policy snapshot number `version` (version 1 is the initial one): the
    /// loop publishes the newest it has, so a slow loop skips versions but
    /// never renumbers them (actors pace themselves on the number).
    Weights(u64, Vec<u8>),
    /// A metrics line for /slac/update.
    Update(serde_json::Value),
}

/// What the training thread did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct TrainerReport {
    pub warmup_updates: u64,
    pub updates: u64,
    pub skipped_non_finite: u64,
    pub lr_halved: bool,
    pub seconds: f64,
}

/// One evaluation round: asked for at `env_steps`, its episodes' returns
/// and displacements. `reward_returns` … `displacements` are the episodes of
/// the round's first pass, acting with a sample of π (`slac.eval_stochastic`)
/// or else with tanh(μ); `deterministic` holds the second pass, with tanh(μ),
/// when the round evaluates both.
#[derive(Debug, Clone, Serialize)]
pub struct EvalRound {
    pub round: u64,
    pub env_steps: u64,
    pub policy_version: u64,
    pub reward_returns: Vec<f64>,
    pub cost_returns: Vec<f64>,
    /// Metres between the robot's position at the episode's start and at its
    /// end (NaN for a task whose state holds no planar position).
    pub displacements: Vec<f64>,
    pub deterministic: Option<EvalSet>,
}

/// The episodes of one pass of a round.
#[derive(Debug, Clone, Default, Serialize)]
pub struct EvalSet {
    pub reward_returns: Vec<f64>,
    pub cost_returns: Vec<f64>,
    pub displacements: Vec<f64>,
}

impl EvalRound {
    fn mean(v: &[f64]) -> f64 {
        v.iter().sum::<f64>() / v.len().max(1) as f64
    }

    /// A mean displacement for a metrics line: null where no episode had a
    /// position (NaN is no JSON number).
    fn mean_displacement(v: &[f64]) -> Option<f64> {
        let m = Self::mean(v);
        m.is_finite().then_some(m)
    }

    fn clear(&mut self) {
        self.reward_returns.clear();
        self.cost_returns.clear();
        self.displacements.clear();
        if let Some(d) = &mut self.deterministic {
            *d = EvalSet::default();
        }
    }
}

/// Metres between the robot's planar position at the first and at the last
/// message of `ep` (NaN where its task's state holds none): how far the
/// round's policy moved the robot from where it started.
pub fn displacement(ep: &Episode) -> f64 {
    let (Some(first), Some(last)) = (ep.steps.first(), ep.steps.last()) else {
        return f64::NAN;
    };
    let Some(kind) = EnvKind::from_id(first.header.env_kind) else {
        return f64::NAN;
    };
    match (
        safepix_envs::planar_position(kind, first.state()),
        safepix_envs::planar_position(kind, last.state()),
    ) {
        (Some(a), Some(b)) => ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt(),
        _ => f64::NAN,
    }
}

/// The learner loop's side of the mode.
pub struct SlacOnline {
    pub schedule: SlacSchedule,
    shared: Arc<Shared>,
    worker: Option<JoinHandle<anyhow::Result<TrainerReport>>>,
    trainer_report: Option<TrainerReport>,
    from_trainer: Receiver<FromTrainer>,
    scale: ActionScale,
    run_dir: PathBuf,
    /// metrics.jsonl and the lines queued for run.mcap.
    pub metrics: MetricsLog,
    pub layout_hash: u64,
    /// The newest published version.
    pub version: u64,
    streams: HashMap<(u32, u32, u32), u64>,
    /// Replay stream ids start here (a resumed run's log used the ones below).
    stream_base: u64,
    /// The replay on disk.
    log: crate::replay_log::ReplayLog,
    pub episodes: u64,
    reward_sum: f64,
    cost_sum: f64,
    next_eval_at: u64,
    eval_rounds_asked: u64,
    /// Evaluation rounds completed before this process (a resumed run's).
    eval_rounds_resumed: u64,
    open_round: Option<EvalRound>,
    /// This process's completed evaluation rounds.
    pub rounds: Vec<EvalRound>,
    pub eval_discarded: u64,
    /// Training transitions refused for a policy version never published.
    pub foreign_versions: u64,
    /// Sum of the real costs of every training agent step taken (what λ saw).
    pub step_costs: f64,
    /// Rounds asked for and not yet sent to the actors (the loop sends
    /// them): (round, the policy version it acts with).
    pub evaluate_requests: Vec<(u64, u64)>,
    /// Deterministic mode: the version the trainer holds when the gate lets
    /// the current message in (a function of the steps taken, not of timing).
    gate_version: u64,
    training_done_at: Option<Instant>,
    final_round_asked: bool,
    final_asked_at: Option<Instant>,
    started: Instant,
    /// Env steps before this process (a resumed run's), left out of the ETA's rate.
    env_steps_at_start: u64,
    progress: Progress,
    polled_progress: Instant,
    /// Deterministic mode: the messages the gate has not let in yet.
    pending: std::collections::VecDeque<Pending>,
    /// Deterministic mode: episodes complete at ingest, and those whose last
    /// message the gate took in during training, not yet logged.
    episode_infos: std::collections::VecDeque<EpisodeInfo>,
    episodes_taken: u64,
}

impl std::fmt::Debug for SlacOnline {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SlacOnline")
            .field("version", &self.version)
            .field("episodes", &self.episodes)
            .finish_non_exhaustive()
    }
}
/// What a run's learner starts from besides its trainer: λ, the agent steps
/// and their costs, the next replay stream, the checkpoint gate and the
/// metrics' counts (a fresh run's are empty).
struct Restored {
    lagrange: Lagrange,
    agent_steps: u64,
    step_costs: f64,
    next_stream: u64,
    gate: Gate,
    counts: MetricsCounts,
}

impl Restored {
    fn fresh(schedule: &SlacSchedule) -> Self {
        Self {
            lagrange: Lagrange::new(schedule.lagrange.clone()),
            agent_steps: 0,
            step_costs: 0.0,
            next_stream: 0,
            gate: Gate::at_start(),
            counts: MetricsCounts::default(),
        }
    }
}

/// A resumed run: the replay rebuilt from the log (cut to what a
/// deterministic checkpoint saw), λ from the checkpoint and then every
/// logged cost after it, and the metrics cut to the checkpoint's counts.
fn restore(
    run_dir: &Path,
    schedule: &SlacSchedule,
    action_dim: usize,
    r: &ResumeState,
    replay: &mut Replay,
) -> anyhow::Result<Restored> {
    let mut lagrange = r.lagrange.clone();
    let (mut agent_steps, mut step_costs, mut next_stream) = (0u64, 0.0f64, 0u64);
    let mut gate = Gate::at_start();
    // A deterministic checkpoint names how much of the log it saw;
    // the rest (taken after it) goes, so the log ends where it did.
    let keep = r.log_records;
    crate::replay_log::truncate(run_dir, action_dim, keep)?;
    let records = crate::replay_log::read(run_dir, action_dim, |rec| {
        replay.push(
            rec.stream,
            rec.first,
            &rec.frame,
            &rec.action,
            rec.reward,
            rec.cost,
        );
        next_stream = next_stream.max(rec.stream + 1);
        if !rec.first {
            agent_steps += 1;
            step_costs += f64::from(rec.cost);
            // λ's checkpoint saw the first `r.agent_steps` steps.
            if agent_steps > r.agent_steps {
                let index = agent_steps - 1;
                lambda_on_step(&mut lagrange, schedule, index, f64::from(rec.cost));
            }
        }
    })?;
    if let Some(n) = keep {
        anyhow::ensure!(
            records == n && agent_steps == r.agent_steps,
            "{}: the checkpoint saw {n} records and {} agent steps; the log holds {records} and {agent_steps}",
            run_dir.join(crate::replay_log::REPLAY_LOG).display(),
            r.agent_steps
        );
        // One actor's one stream, continued under its own id.
        next_stream = 0;
        gate.records = n;
        gate.flushed = n;
        gate.episodes = r.episodes;
        // The lines of what the checkpoint had seen: episodes and
        // updates up to its counts, rounds asked before its step.
        let repeat = schedule.action_repeat;
        crate::metrics::cut_to_checkpoint(run_dir, |v| {
            let n = |k: &str| v[k].as_u64().unwrap_or(0);
            match v["kind"].as_str() {
                Some("episode") => n("episode") <= r.episodes,
                Some("update") => v["phase"] == "warmup" || n("updates") <= r.updates,
                Some("eval") => n("env_steps") <= r.agent_steps * repeat,
                _ => false,
            }
        })?;
    }
    let counts = MetricsCounts::read(run_dir)?;
    eprintln!(
        "learner: resuming safe-slac at update {} (version {}): {records} logged transitions, {agent_steps} agent steps, {} episodes, λ {:.4}",
        r.updates,
        r.version,
        counts.episodes,
        lagrange.lambda()
    );
    Ok(Restored {
        lagrange,
        agent_steps,
        step_costs,
        next_stream,
        gate,
        counts,
    })
}

fn train_config(schedule: &SlacSchedule) -> SlacTrainConfig {
    SlacTrainConfig::new()
        .with_budget(schedule.lagrange.budget)
        .with_horizon(schedule.horizon)
        .with_safety_output_leaky(schedule.safety_output_leaky)
        .with_decoder_output_leaky(schedule.decoder_output_leaky)
        .with_actor_after_critics(schedule.actor_after_critics)
        .with_critic_loss_half(schedule.critic_loss_half)
        .with_adam_eps(schedule.adam_eps)
}

/// λ's part of training agent step number `index` (0-based, over the run)
/// with real cost `cost`: η halves once the run passes `lr_halve_at` env
/// steps (`slac.lagrange.halve_with_lr`), and the step moves λ unless it is
/// one of the warm-up's (`slac.lagrange.during_warmup`; the reference
/// updates λ only after its warm-up collection). A function of the step's
/// index alone, so a resumed run replays its logged steps into λ exactly.
fn lambda_on_step(l: &mut Lagrange, schedule: &SlacSchedule, index: u64, cost: f64) {
    if l.config.halve_with_lr && (index + 1) * schedule.action_repeat >= schedule.lr_halve_at {
        l.halve_lr_once();
    }
    if l.config.during_warmup || index >= schedule.warmup_agent_steps() {
        l.on_step(cost);
    }
}

impl SlacOnline {
    /// Reads `RUN_DIR/slac.json`, builds the networks on `device` and starts
    /// the training thread; returns the state and the bytes of version 1.
    ///
    /// With `resume`, it continues the run in `run_dir` from its last
    /// checkpoint (`checkpoints/slac-*`) and its replay log: the networks,
    /// optimizers, learning rates and version of the checkpoint; the replay
    /// rebuilt from the log; λ from the checkpoint, then every logged cost
    /// after it; the episode and evaluation counts from metrics.jsonl.
    pub fn start(
        run_dir: &Path,
        env: EnvKind,
        device: &Device,
        resume: bool,
    ) -> anyhow::Result<(Self, Vec<u8>)> {
        let schedule = SlacSchedule::load(run_dir)?;
        let space = make_env(env, PolicyKind::Teacher).action_space().clone();
        let scale = ActionScale::new(space.low, space.high);
        let nets = schedule.nets(scale.dim())?;
        device.seed(derive_seed(schedule.seed, &[6]));
        let mut trainer = SlacTrainer::new(nets.clone(), train_config(&schedule), device);
        let resumed = if resume {
            Some(ResumeState::load(run_dir, &mut trainer)?)
        } else {
            None
        };
        let initial = trainer.policy_bytes()?;
        let replay_cfg = ReplayConfig {
            windows: schedule.replay_windows,
            window: schedule.window,
            action_dim: scale.dim(),
            streams: 64,
        };
        let replay = Replay::new(replay_cfg);
        eprintln!(
            "learner: safe-slac replay of {} windows × {} frames: {:.1} MB",
            replay_cfg.windows,
            replay_cfg.window,
            replay.memory_bytes() as f64 / 1e6
        );
        let mut replay = replay;
        let Restored {
            lagrange,
            agent_steps,
            step_costs,
            next_stream,
            gate,
            counts,
        } = match &resumed {
            Some(r) => restore(run_dir, &schedule, scale.dim(), r, &mut replay)?,
            None => Restored::fresh(&schedule),
        };
        let shared = Arc::new(Shared {
            replay: Mutex::new(replay),
            lagrange: Mutex::new(lagrange),
            agent_steps: AtomicU64::new(agent_steps),
            stop: AtomicBool::new(false),
            abort: AtomicBool::new(false),
            updates: AtomicU64::new(resumed.as_ref().map_or(0, |r| r.updates)),
            warmup_updates: AtomicU64::new(0),
            warmup_done: AtomicBool::new(resumed.is_some()),
            gate: Mutex::new(gate),
        });
        std::fs::create_dir_all(RunDir::at(run_dir).checkpoints())
            .with_context(|| format!("create {}/checkpoints", run_dir.display()))?;
        let (tx, rx) = channel();
        let worker = {
            let shared = Arc::clone(&shared);
            let schedule = schedule.clone();
            let run_dir = run_dir.to_owned();
            let device = device.clone().autodiff();
            let resumed = resumed.clone();
            std::thread::Builder::new()
                .name("safe-slac training".into())
                .spawn(move || train(&shared, &schedule, trainer, &device, &tx, &run_dir, resumed))
                .context("start the training thread")?
        };
        let log = crate::replay_log::ReplayLog::open(run_dir, scale.dim())?;
        let env_steps = agent_steps * schedule.action_repeat;
        let metrics = MetricsLog::open(run_dir)?;
        let online = Self {
            layout_hash: policy_layout_hash(&nets, device),
            next_eval_at: (env_steps / schedule.eval_every + 1) * schedule.eval_every,
            log,
            stream_base: next_stream,
            schedule,
            shared,
            worker: Some(worker),
            trainer_report: None,
            from_trainer: rx,
            scale,
            run_dir: run_dir.to_owned(),
            metrics,
            version: resumed.as_ref().map_or(1, |r| r.version),
            streams: HashMap::new(),
            episodes: counts.episodes,
            reward_sum: counts.reward_sum,
            cost_sum: counts.cost_sum,
            eval_rounds_asked: counts.eval_rounds,
            eval_rounds_resumed: counts.eval_rounds,
            open_round: None,
            rounds: Vec::new(),
            eval_discarded: 0,
            foreign_versions: 0,
            step_costs,
            evaluate_requests: Vec::new(),
            gate_version: 0,
            training_done_at: None,
            final_round_asked: false,
            final_asked_at: None,
            started: Instant::now(),
            env_steps_at_start: env_steps,
            progress: Progress::new(),
            polled_progress: Instant::now(),
            pending: std::collections::VecDeque::new(),
            episode_infos: std::collections::VecDeque::new(),
            episodes_taken: 0,
        };
        Ok((online, initial))
    }

    /// Training env steps taken so far.
    pub fn env_steps(&self) -> u64 {
        self.shared.agent_steps.load(Ordering::Relaxed) * self.schedule.action_repeat
    }

    pub fn lambda(&self) -> f64 {
        self.shared.lagrange.lock().expect("λ lock").lambda()
    }

    /// One valid message as it arrives: into the replay and λ (training
    /// messages only; evaluation messages wait for their episode).
    pub fn on_transition(&mut self, t: &Transition) -> anyhow::Result<()> {
        if t.flags & flags::EVAL != 0 || self.training_done_at.is_some() {
            return Ok(());
        }
        let h = &t.header;
        // Only versions this learner published: 0 (no weights) or a future
        // one is not data of this run's policies.
        if h.policy_version == 0 || h.policy_version > self.version {
            if self.foreign_versions == 0 {
                crate::progress::say(&format!(
                    "learner: refused a transition of policy version {} (published: 1 to {})",
                    h.policy_version, self.version
                ));
            }
            self.foreign_versions += 1;
            return Ok(());
        }
        let next = self.stream_base + self.streams.len() as u64;
        let stream = *self
            .streams
            .entry((h.actor_id, h.incarnation, h.env_index))
            .or_insert(next);
        let first = t.flags & flags::FIRST != 0;
        let mut action = vec![0.0f32; self.scale.dim()];
        self.scale.normalise(t.action(), &mut action);
        if !self.schedule.deterministic {
            return self.take(stream, first, &t.frame, &action, t.reward, t.cost);
        }
        self.pending.push_back(Pending {
            stream,
            first,
            ends: t.flags & (flags::TERMINAL | flags::TRUNCATED) != 0,
            frame: t.frame.to_vec(),
            action,
            reward: t.reward,
            cost: t.cost,
        });
        self.release()
    }

    /// Deterministic mode: takes in the waiting messages the gate lets through.
    fn release(&mut self) -> anyhow::Result<()> {
        let warm = self.schedule.warmup_agent_steps();
        while let Some(head) = self.pending.front() {
            if self.training_done_at.is_some() {
                self.pending.clear();
                break;
            }
            let mut gate = self.shared.gate.lock().expect("gate lock");
            let steps = self.shared.agent_steps.load(Ordering::SeqCst);
            let open = steps < warm
                || (self.shared.warmup_done.load(Ordering::SeqCst)
                    && !(gate.checkpoint_due && gate.at_episode_end)
                    && self.shared.updates.load(Ordering::SeqCst)
                        >= self.schedule.credit(steps - warm));
            if !open {
                if gate.checkpoint_due && gate.at_episode_end && gate.flushed < gate.records {
                    // The checkpoint will name every record so far: on disk first.
                    self.log.flush()?;
                    gate.flushed = gate.records;
                }
                break;
            }
            gate.records += 1;
            gate.at_episode_end = head.ends;
            if head.ends {
                gate.episodes += 1;
            }
            drop(gate);
            // Open, the trainer has done exactly the updates these steps
            // earned (it never goes past them): its version follows. In the
            // warm-up no version is named.
            self.gate_version = if steps < warm {
                0
            } else {
                self.schedule.lockstep_version(steps - warm)
            };
            let p = self.pending.pop_front().expect("looked at above");
            self.take(p.stream, p.first, &p.frame, &p.action, p.reward, p.cost)?;
            // The step that ends training ends no counted episode (as in
            // the streaming mode, whose episode comes after its last step).
            if p.ends && self.training_done_at.is_none() {
                self.episodes_taken += 1;
            }
        }
        self.log_taken_episodes()
    }

    /// One training message into the replay, the log and λ.
    fn take(
        &mut self,
        stream: u64,
        first: bool,
        frame: &[u8],
        action: &[f32],
        reward: f32,
        cost: f32,
    ) -> anyhow::Result<()> {
        self.shared
            .replay
            .lock()
            .expect("replay lock")
            .push(stream, first, frame, action, reward, cost);
        self.log
            .append(stream, first, action, reward, cost, frame)?;
        if !first {
            let index = self.shared.agent_steps.load(Ordering::SeqCst);
            lambda_on_step(
                &mut self.shared.lagrange.lock().expect("λ lock"),
                &self.schedule,
                index,
                f64::from(cost),
            );
            self.step_costs += f64::from(cost);
            self.shared.agent_steps.fetch_add(1, Ordering::SeqCst);
        }
        let env_steps = self.env_steps();
        // The round at the end comes after the last update (see `poll`).
        if env_steps >= self.next_eval_at
            && env_steps < self.schedule.env_steps
            && self.open_round.is_none()
        {
            self.ask_round(env_steps);
            while self.next_eval_at <= env_steps {
                self.next_eval_at += self.schedule.eval_every;
            }
        }
        if env_steps >= self.schedule.env_steps {
            self.end_training(&format!("reached {env_steps} env steps"));
        }
        Ok(())
    }

    fn end_training(&mut self, why: &str) {
        if self.training_done_at.is_some() {
            return;
        }
        self.training_done_at = Some(Instant::now());
        self.shared.stop.store(true, Ordering::Relaxed);
        self.progress.line(&format!(
            "learner: safe-slac {why}; training stops, final evaluation"
        ));
    }

    /// Asks for the next round, naming the version it acts with: the newest
    /// published (the loop published it before this message came in), or in
    /// deterministic mode during training, the gate's, so that a loaded run
    /// evaluates the same version as an idle one. (The final round comes
    /// after the trainer has finished: its last version either way.)
    fn ask_round(&mut self, env_steps: u64) {
        self.eval_rounds_asked += 1;
        let version = if self.schedule.deterministic && self.training_done_at.is_none() {
            self.gate_version
        } else {
            self.version
        };
        let both = self.schedule.eval_stochastic && self.schedule.eval_deterministic;
        self.open_round = Some(EvalRound {
            round: self.eval_rounds_asked,
            env_steps,
            policy_version: version,
            reward_returns: Vec::new(),
            cost_returns: Vec::new(),
            displacements: Vec::new(),
            deterministic: both.then(EvalSet::default),
        });
        self.evaluate_requests
            .push((self.eval_rounds_asked, version));
    }

    /// Actor `actor` died: when it was actor 0 (the one that evaluates) and a
    /// round is open, the round starts over and is asked for again.
    pub fn on_actor_dead(&mut self, actor: u32) {
        if actor != 0 {
            return;
        }
        if let Some(round) = &mut self.open_round {
            round.clear();
            self.evaluate_requests
                .push((round.round, round.policy_version));
            self.progress.line(&format!(
                "learner: actor 0 died during evaluation round {}; asking for it again",
                round.round
            ));
        }
    }

    /// A complete episode (after its messages went through `on_transition`).
    pub fn on_episode(&mut self, ep: &Episode) -> anyhow::Result<()> {
        let summary = ep.summary(0);
        let cost: f64 = ep.steps[1..].iter().map(|t| f64::from(t.cost)).sum();
        let eval = ep.steps.iter().any(|t| t.flags & flags::EVAL != 0);
        if eval {
            let second = ep.key.env_index == EVAL_SECOND_ENV_INDEX;
            return self.on_eval_episode(summary.episode_return, cost, displacement(ep), second);
        }
        let info = EpisodeInfo {
            actor_id: summary.actor_id,
            policy_version: summary.policy_version,
            warmup: ep.steps[1..]
                .iter()
                .all(|t| t.flags & flags::RANDOM_ACTION != 0),
            steps: summary.steps,
            reward_return: summary.episode_return,
            cost_return: cost,
        };
        if self.schedule.deterministic {
            // Logged when the gate takes its last message in, so its line
            // (env steps, λ) is the same in every run.
            self.episode_infos.push_back(info);
            return self.log_taken_episodes();
        }
        if self.training_done_at.is_some() {
            return Ok(());
        }
        self.log_episode(info)
    }

    /// Deterministic mode: the lines of the episodes the gate has taken in.
    fn log_taken_episodes(&mut self) -> anyhow::Result<()> {
        while self.episodes_taken > 0
            && let Some(info) = self.episode_infos.pop_front()
        {
            self.episodes_taken -= 1;
            self.log_episode(info)?;
        }
        Ok(())
    }

    fn log_episode(&mut self, info: EpisodeInfo) -> anyhow::Result<()> {
        let cost = info.cost_return;
        let lambda = {
            let mut l = self.shared.lagrange.lock().expect("λ lock");
            // The episode rules, like the step rule, leave out the warm-up's
            // episodes unless `slac.lagrange.during_warmup`.
            if l.config.during_warmup || !info.warmup {
                l.on_episode(cost);
            }
            l.lambda()
        };
        self.episodes += 1;
        self.reward_sum += info.reward_return;
        self.cost_sum += cost;
        let env_steps = self.env_steps();
        self.metrics.log(
            TOPIC_EPISODE,
            serde_json::json!({
                "kind": "episode",
                "episode": self.episodes,
                "env_steps": env_steps,
                "actor_id": info.actor_id,
                "policy_version": info.policy_version,
                "warmup": info.warmup,
                "steps": info.steps,
                "reward_return": info.reward_return,
                "cost_return": cost,
                "lambda": lambda,
            }),
        )?;
        self.draw_progress();
        Ok(())
    }

    /// The progress line: env steps, episodes, update pairs (or the warm-up's
    /// updates while they run), version, λ, the last evaluation, ETA.
    /// Throttled (`Progress::throttled`): called from every episode and poll.
    fn draw_progress(&mut self) {
        let env_steps = self.env_steps();
        let total = self.schedule.env_steps;
        let warmup_total = self.schedule.warmup_updates;
        let warming = !self.shared.warmup_done.load(Ordering::Relaxed)
            && env_steps >= self.schedule.warmup_env_steps;
        let warmup = self.shared.warmup_updates.load(Ordering::Relaxed);
        let pairs = self.shared.updates.load(Ordering::Relaxed);
        let lambda = self.lambda();
        let (episodes, version) = (self.episodes, self.version);
        let elapsed = self.started.elapsed().as_secs_f64();
        let done_here = env_steps.saturating_sub(self.env_steps_at_start);
        let last_eval = self.rounds.last().map(|r| {
            (
                EvalRound::mean(&r.reward_returns),
                EvalRound::mean(&r.cost_returns),
            )
        });
        let text = move || {
            let updates = if warming {
                format!("warm-up updates {warmup}/{warmup_total}")
            } else {
                format!("update pairs {pairs}")
            };
            let last_eval = last_eval.map_or_else(|| "-".into(), |(r, c)| format!("{r:.1}/{c:.1}"));
            format!(
                "safe-slac {} env steps {env_steps}/{total} · episodes {episodes} · {updates} · version {version} · λ {lambda:.4} · eval reward/cost {last_eval} · {} elapsed, ETA {}",
                bar(env_steps.min(total), total, 20),
                clock(elapsed),
                eta(elapsed, done_here, total.saturating_sub(env_steps)),
            )
        };
        if warming {
            self.progress
                .throttled("safe-slac warm-up", warmup, warmup_total, text);
        } else {
            self.progress
                .throttled("safe-slac", env_steps.min(total), total, text);
        }
    }

    /// An evaluation episode: into the open round's first pass, or its second
    /// (`second`: the tanh(μ) pass of a round that evaluates both). The
    /// round's line goes out once both passes have `eval_episodes` each.
    fn on_eval_episode(
        &mut self,
        reward: f64,
        cost: f64,
        displacement: f64,
        second: bool,
    ) -> anyhow::Result<()> {
        let Some(round) = &mut self.open_round else {
            self.eval_discarded += 1;
            return Ok(());
        };
        let wanted = self.schedule.eval_episodes as usize;
        match (&mut round.deterministic, second) {
            (Some(d), true) if d.reward_returns.len() < wanted => {
                d.reward_returns.push(reward);
                d.cost_returns.push(cost);
                d.displacements.push(displacement);
            }
            (_, false) if round.reward_returns.len() < wanted => {
                round.reward_returns.push(reward);
                round.cost_returns.push(cost);
                round.displacements.push(displacement);
            }
            // A pass this round does not run, or one already complete.
            _ => {
                self.eval_discarded += 1;
                return Ok(());
            }
        }
        let second_done = round
            .deterministic
            .as_ref()
            .is_none_or(|d| d.reward_returns.len() >= wanted);
        if round.reward_returns.len() < wanted || !second_done {
            return Ok(());
        }
        let round = self.open_round.take().expect("checked above");
        let policy = if self.schedule.eval_stochastic {
            "stochastic"
        } else {
            "deterministic"
        };
        let mut line = serde_json::json!({
            "kind": "eval",
            "round": round.round,
            "env_steps": round.env_steps,
            "policy_version": round.policy_version,
            "policy": policy,
            "episodes": round.reward_returns.len(),
            "reward_return": EvalRound::mean(&round.reward_returns),
            "cost_return": EvalRound::mean(&round.cost_returns),
            "displacement": EvalRound::mean_displacement(&round.displacements),
            "cost_budget": self.schedule.lagrange.budget,
            "lambda": self.lambda(),
        });
        let mut second = String::new();
        if let Some(d) = &round.deterministic {
            let (r, c) = (
                EvalRound::mean(&d.reward_returns),
                EvalRound::mean(&d.cost_returns),
            );
            line["deterministic_episodes"] = d.reward_returns.len().into();
            line["deterministic_reward_return"] = r.into();
            line["deterministic_cost_return"] = c.into();
            line["deterministic_displacement"] =
                EvalRound::mean_displacement(&d.displacements).into();
            second = format!("; with tanh(μ): reward {r:.2}, cost {c:.1}");
        }
        let moved = EvalRound::mean_displacement(&round.displacements)
            .map_or_else(String::new, |m| format!(", moved {m:.2} m"));
        self.progress.line(&format!(
            "learner: evaluation {} at {} env steps ({policy}): reward {:.2}, cost {:.1} (budget {}){moved}{second}",
            round.round,
            round.env_steps,
            EvalRound::mean(&round.reward_returns),
            EvalRound::mean(&round.cost_returns),
            self.schedule.lagrange.budget
        ));
        self.rounds.push(round);
        self.metrics.log(TOPIC_EVAL, line)
    }

    /// Housekeeping: a new snapshot to publish (its bytes), the training
    /// thread's metrics lines, the final evaluation round.
    pub fn poll(&mut self) -> anyhow::Result<Option<Vec<u8>>> {
        if self.schedule.deterministic {
            self.release()?;
        }
        self.log.flush()?;
        if self.env_steps() >= self.schedule.env_steps {
            self.end_training("has its env steps");
        }
        let limit = self.schedule.time_limit_s;
        if limit > 0.0 && self.started.elapsed().as_secs_f64() >= limit {
            self.end_training(&format!("reached its time limit of {limit} s"));
        }
        // Whether the thread had finished, looked at before draining: then
        // everything it sent is drained below.
        let finished = self.worker.as_ref().is_some_and(JoinHandle::is_finished);
        let mut newest = None;
        while let Ok(msg) = self.from_trainer.try_recv() {
            match msg {
                FromTrainer::Weights(version, bytes) => newest = Some((version, bytes)),
                FromTrainer::Update(line) => self.metrics.log(TOPIC_UPDATE, line)?,
            }
        }
        if finished {
            let report = self
                .worker
                .take()
                .expect("checked above")
                .join()
                .map_err(|_| anyhow::anyhow!("the safe-slac training thread panicked"))?
                .context("safe-slac training")?;
            self.trainer_report = Some(report);
        }
        let newest = newest.map(|(version, bytes)| {
            self.version = version;
            bytes
        });
        // Between episodes (the warm-up's updates, a slow stretch) the line
        // still moves.
        if self.training_done_at.is_none()
            && self.episodes > 0
            && self.polled_progress.elapsed() >= POLL_PROGRESS
        {
            self.polled_progress = Instant::now();
            self.draw_progress();
        }
        // The final round: once training has used up its credit and its last
        // snapshot goes out (the loop publishes it before the Evaluate word).
        if self.training_done_at.is_some()
            && self.trainer_report.is_some()
            && !self.final_round_asked
            && self.open_round.is_none()
        {
            self.final_round_asked = true;
            self.final_asked_at = Some(Instant::now());
            self.ask_round(self.env_steps());
        }
        Ok(newest)
    }

    /// Training over, the trainer joined, the final evaluation in (or given
    /// up on, 10 minutes after it was asked for).
    pub fn done(&self) -> bool {
        let Some(asked) = self.final_asked_at else {
            return false;
        };
        if self.open_round.is_none() {
            return true;
        }
        let late = asked.elapsed() > FINAL_EVAL_TIMEOUT;
        if late {
            crate::progress::say(&format!(
                "learner: the final evaluation did not come in within {FINAL_EVAL_TIMEOUT:?}; stopping without it"
            ));
        }
        late
    }

    /// Stops the training thread (at once when the run ends before its env steps).
    pub fn shutdown(&mut self) {
        if self.training_done_at.is_none() {
            self.shared.abort.store(true, Ordering::Relaxed);
        }
        self.shared.stop.store(true, Ordering::Relaxed);
        if let Some(w) = self.worker.take()
            && let Ok(Ok(report)) = w.join()
        {
            self.trainer_report = Some(report);
        }
    }

    /// The run's figures: the last evaluation round, λ, counts.
    pub fn summary(&self) -> serde_json::Value {
        let last = self.rounds.last();
        let replay = self.shared.replay.lock().expect("replay lock");
        let report = self.trainer_report.clone().unwrap_or_default();
        let after_warmup = self
            .shared
            .agent_steps
            .load(Ordering::Relaxed)
            .saturating_sub(
                self.schedule
                    .warmup_env_steps
                    .div_ceil(self.schedule.action_repeat),
            );
        serde_json::json!({
            "env_steps": self.env_steps(),
            "episodes": self.episodes,
            "mean_reward_return": self.reward_sum / self.episodes.max(1) as f64,
            "mean_cost_return": self.cost_sum / self.episodes.max(1) as f64,
            "eval_reward_return": last.map(|r| EvalRound::mean(&r.reward_returns)),
            "eval_cost_return": last.map(|r| EvalRound::mean(&r.cost_returns)),
            "eval_displacement": last.and_then(|r| EvalRound::mean_displacement(&r.displacements)),
            "eval_rounds": self.eval_rounds_resumed + self.rounds.len() as u64,
            "eval_discarded": self.eval_discarded,
            "foreign_versions": self.foreign_versions,
            "agent_steps": self.shared.agent_steps.load(Ordering::Relaxed),
            "step_costs": self.step_costs,
            "cost_budget": self.schedule.lagrange.budget,
            "lambda": self.lambda(),
            "lagrange_rule": self.schedule.lagrange.rule,
            "final_policy_version": self.version,
            "trainer": report,
            "updates_per_step_measured": report.updates as f64 / after_warmup.max(1) as f64,
            "replay_windows": replay.len(),
            "replay_memory_bytes": replay.memory_bytes(),
            "run_dir": self.run_dir,
        })
    }
}

/// What a resumed run takes from its last checkpoint.
#[derive(Debug, Clone)]
pub struct ResumeState {
    pub updates: u64,
    pub warmup_updates: u64,
    pub version: u64,
    pub lr_halved: bool,
    /// Training agent steps λ had seen when the checkpoint was written.
    pub agent_steps: u64,
    pub lagrange: Lagrange,
    /// Deterministic checkpoints: the log's records and the training
    /// episodes they hold (the checkpoint is at an episode end).
    pub log_records: Option<u64>,
    pub episodes: u64,
}

impl ResumeState {
    /// Reads `checkpoints/slac-*` and loads them into `trainer`.
    pub fn load(run_dir: &Path, trainer: &mut SlacTrainer) -> anyhow::Result<Self> {
        let dir = RunDir::at(run_dir).checkpoints();
        let read = |name: &str| {
            let path = dir.join(name);
            std::fs::read(&path).with_context(|| {
                format!(
                    "{} has no checkpoint to resume from ({} is missing)",
                    run_dir.display(),
                    path.display()
                )
            })
        };
        let state: serde_json::Value = serde_json::from_slice(&read(safepix_run_dir::SLAC_STATE)?)
            .context("parse slac-state.json")?;
        let name = |k: &str| {
            state[k]
                .as_str()
                .map(str::to_owned)
                .with_context(|| format!("slac-state.json lacks `{k}`"))
        };
        let (networks, optimizers) = (name("networks")?, name("optimizers")?);
        trainer
            .restore_networks(&read(&networks)?)
            .with_context(|| format!("load {networks}"))?;
        trainer
            .restore_optimizers(&read(&optimizers)?)
            .with_context(|| format!("load {optimizers}"))?;
        let count = |k: &str| {
            state[k]
                .as_u64()
                .with_context(|| format!("slac-state.json lacks `{k}`"))
        };
        let r = Self {
            updates: count("updates")?,
            warmup_updates: count("warmup_updates")?,
            version: count("version")?,
            lr_halved: state["lr_halved"].as_bool().unwrap_or(false),
            agent_steps: count("agent_steps")?,
            lagrange: serde_json::from_value(state["lagrange"].clone())
                .context("slac-state.json: `lagrange`")?,
            log_records: state["log_records"].as_u64(),
            episodes: state["episodes"].as_u64().unwrap_or(0),
        };
        if r.lr_halved {
            trainer.scale_learning_rates(0.5);
        }
        Ok(r)
    }
}

/// What a run's metrics.jsonl already counts (a resumed run continues them).
#[derive(Debug, Clone, Default)]
struct MetricsCounts {
    episodes: u64,
    reward_sum: f64,
    cost_sum: f64,
    eval_rounds: u64,
}

impl MetricsCounts {
    fn read(run_dir: &Path) -> anyhow::Result<Self> {
        let path = RunDir::at(run_dir).metrics();
        let text = std::fs::read_to_string(&path).unwrap_or_default();
        let mut c = Self::default();
        for line in text.lines() {
            // A line cut short by a kill is not a line.
            let Ok(v) = serde_json::from_str::<serde_json::Value>(line) else {
                continue;
            };
            match v["kind"].as_str() {
                Some("episode") => {
                    c.episodes += 1;
                    c.reward_sum += v["reward_return"].as_f64().unwrap_or(0.0);
                    c.cost_sum += v["cost_return"].as_f64().unwrap_or(0.0);
                }
                Some("eval") => c.eval_rounds += 1,
                _ => {}
            }
        }
        Ok(c)
    }
}
/// What the warm-up's updates count into: the trainer's report and the
/// non-finite losses in a row.
struct Warmup<'a> {
    report: &'a mut TrainerReport,
    non_finite: &'a mut u64,
}

/// The warm-up's latent-model updates (the replay holds the warm-up's
/// data), each logged every `log_every`.
fn warmup_updates(
    shared: &Shared,
    schedule: &SlacSchedule,
    trainer: &mut SlacTrainer,
    tx: &Sender<FromTrainer>,
    counts: &mut Warmup<'_>,
    reseed: &impl Fn(u64, u64) -> Rng,
    sample: &impl Fn(&mut Rng, usize) -> Option<Windows>,
) -> anyhow::Result<()> {
    let Warmup { report, non_finite } = counts;
    let mut last_latent = f32::NAN;
    while report.warmup_updates < schedule.warmup_updates && !shared.abort.load(Ordering::Relaxed) {
        let mut rng = reseed(0, report.warmup_updates);
        let w = sample(&mut rng, schedule.latent_batch).context("an empty replay")?;
        match trainer.latent_step(&w) {
            Ok(l) => {
                last_latent = l;
                **non_finite = 0;
            }
            Err(e) => {
                report.skipped_non_finite += 1;
                **non_finite += 1;
                anyhow::ensure!(**non_finite < MAX_NON_FINITE, "{e} ({non_finite} in a row)");
            }
        }
        report.warmup_updates += 1;
        shared
            .warmup_updates
            .store(report.warmup_updates, Ordering::Relaxed);
        if report.warmup_updates.is_multiple_of(schedule.log_every) {
            tx.send(FromTrainer::Update(serde_json::json!({
                "kind": "update",
                "phase": "warmup",
                "updates": report.warmup_updates,
                "latent_loss": last_latent,
            })))
            .ok();
        }
    }
    Ok(())
}
/// A training update's metrics line.
fn update_line(
    updates: u64,
    env_steps: u64,
    latent: f32,
    sac: &SacLosses,
    lambda: f64,
    lr_halved: bool,
) -> serde_json::Value {
    serde_json::json!({
        "kind": "update",
        "phase": "train",
        "updates": updates,
        "env_steps": env_steps,
        "latent_loss": latent,
        "critic_loss": sac.critic,
        "safety_loss": sac.safety,
        "actor_loss": sac.actor,
        "alpha": sac.alpha,
        "entropy": sac.entropy,
        "lambda": lambda,
        "lr_halved": lr_halved,
    })
}

/// The training thread's last checkpoint. Interrupted, a deterministic run
/// keeps its last one instead, which is at an episode end: one written here
/// would not be.
fn last_checkpoint(
    run_dir: &Path,
    trainer: &SlacTrainer,
    shared: &Shared,
    schedule: &SlacSchedule,
    report: &TrainerReport,
    version: u64,
) -> anyhow::Result<()> {
    if !schedule.deterministic {
        return checkpoint(run_dir, trainer, shared, report, version, None);
    }
    if shared.abort.load(Ordering::Relaxed) {
        return Ok(());
    }
    let gate = shared.gate.lock().expect("gate lock");
    checkpoint(run_dir, trainer, shared, report, version, Some(&gate))
}
/// Waits until the actors have taken the warm-up's agent steps and the
/// replay holds a window; `false` when the run stopped first.
fn wait_for_warmup_data(shared: &Shared, warm_agent: u64) -> bool {
    while shared.agent_steps.load(Ordering::Relaxed) < warm_agent
        || shared.replay.lock().expect("replay lock").is_empty()
    {
        if shared.stop.load(Ordering::Relaxed) {
            return false;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    true
}
/// Fault injection for the test suite: a NaN written into the actor's
/// weights after this update (docs/RELIABILITY.md).
fn fault_nan_weights_at() -> Option<u64> {
    std::env::var("SAFEPIX_FAULT_NAN_WEIGHTS_AT_UPDATE")
        .ok()
        .and_then(|v| v.parse().ok())
}

/// The training thread.
fn train(
    shared: &Shared,
    schedule: &SlacSchedule,
    mut trainer: SlacTrainer,
    device: &Device,
    tx: &Sender<FromTrainer>,
    run_dir: &Path,
    resumed: Option<ResumeState>,
) -> anyhow::Result<TrainerReport> {
    let started = Instant::now();
    // Every update draws its batches and its noise from generators seeded by
    // (run seed, phase, update number), so no generator state needs saving.
    let reseed = |phase: u64, n: u64| {
        device.seed(derive_seed(schedule.seed, &[8, phase, n]));
        Rng::new(derive_seed(schedule.seed, &[7, phase, n]))
    };
    let mut report = TrainerReport::default();
    let poison_at = fault_nan_weights_at();
    let warm_agent = schedule
        .warmup_env_steps
        .div_ceil(schedule.action_repeat.max(1));
    let aborted = || shared.abort.load(Ordering::Relaxed);
    let sample = |rng: &mut Rng, batch: usize| {
        let b = shared
            .replay
            .lock()
            .expect("replay lock")
            .sample(rng, batch)?;
        Some(Windows::from_replay(
            &b.frames, &b.actions, &b.rewards, &b.costs, b.batch, device,
        ))
    };

    // Non-finite losses in a row (across the phases).
    let mut non_finite = 0u64;
    let mut version = 2;
    if let Some(r) = &resumed {
        // A resumed run starts where its checkpoint was: after the warm-up.
        report.warmup_updates = r.warmup_updates;
        report.updates = r.updates;
        report.lr_halved = r.lr_halved;
        version = r.version;
    } else if !wait_for_warmup_data(shared, warm_agent) {
        // 1. The warm-up's data; the run stopped before it came.
        return Ok(report);
    }
    // 2. The warm-up's latent-model updates.
    if resumed.is_none() {
        let mut warmup = Warmup {
            report: &mut report,
            non_finite: &mut non_finite,
        };
        warmup_updates(
            shared,
            schedule,
            &mut trainer,
            tx,
            &mut warmup,
            &reseed,
            &sample,
        )?;
    }
    if resumed.is_none() {
        tx.send(FromTrainer::Weights(version, trainer.policy_bytes()?))
            .ok();
    }
    shared.warmup_done.store(true, Ordering::SeqCst);

    // 3. Update pairs on credit; once the run has its env steps, the credit
    // left (at most what pacing lets the actors run ahead) is used up.
    let mut last = None;
    while !aborted() {
        let ending = shared.stop.load(Ordering::Relaxed);
        let steps = shared.agent_steps.load(Ordering::Relaxed);
        if !report.lr_halved && steps * schedule.action_repeat >= schedule.lr_halve_at {
            trainer.scale_learning_rates(0.5);
            report.lr_halved = true;
        }
        let credit = schedule.credit(steps.saturating_sub(warm_agent));
        if report.updates >= credit {
            if ending {
                break;
            }
            if schedule.deterministic {
                // A due checkpoint is written at an episode end, with every
                // update the steps so far earned done and the log on disk.
                let mut gate = shared.gate.lock().expect("gate lock");
                if gate.checkpoint_due && gate.at_episode_end && gate.flushed == gate.records {
                    checkpoint(run_dir, &trainer, shared, &report, version, Some(&gate))?;
                    gate.checkpoint_due = false;
                }
            }
            std::thread::sleep(Duration::from_millis(1));
            continue;
        }
        let lambda = shared.lagrange.lock().expect("λ lock").lambda();
        let mut rng = reseed(1, report.updates);
        let lw = sample(&mut rng, schedule.latent_batch).context("an empty replay")?;
        let sw = sample(&mut rng, schedule.sac_batch).context("an empty replay")?;
        match (trainer.latent_step(&lw), trainer.sac_step(&sw, lambda)) {
            (Ok(latent), Ok(sac)) => {
                last = Some((latent, sac));
                non_finite = 0;
            }
            (Err(e), _) | (_, Err(e)) => {
                report.skipped_non_finite += 1;
                non_finite += 1;
                anyhow::ensure!(non_finite < MAX_NON_FINITE, "{e} ({non_finite} in a row)");
            }
        }
        report.updates += 1;
        shared.updates.store(report.updates, Ordering::SeqCst);
        let n = report.updates;
        if poison_at == Some(n) {
            crate::progress::say(&format!(
                "learner: fault injection: a NaN in the actor's weights after update {n}"
            ));
            trainer.poison_actor();
        }
        if n.is_multiple_of(schedule.publish_every) {
            version += 1;
            tx.send(FromTrainer::Weights(version, trainer.policy_bytes()?))
                .ok();
        }
        if n.is_multiple_of(schedule.checkpoint_every) {
            if schedule.deterministic {
                shared.gate.lock().expect("gate lock").checkpoint_due = true;
            } else {
                checkpoint(run_dir, &trainer, shared, &report, version, None)?;
            }
        }
        if n.is_multiple_of(schedule.log_every)
            && let Some((latent, sac)) = &last
        {
            let env_steps = steps * schedule.action_repeat;
            let line = update_line(n, env_steps, *latent, sac, lambda, report.lr_halved);
            tx.send(FromTrainer::Update(line)).ok();
        }
    }
    if !aborted() && !report.updates.is_multiple_of(schedule.publish_every) {
        version += 1;
        tx.send(FromTrainer::Weights(version, trainer.policy_bytes()?))
            .ok();
    }
    last_checkpoint(run_dir, &trainer, shared, schedule, &report, version)?;
    report.seconds = started.elapsed().as_secs_f64();
    Ok(report)
}

/// Networks, then λ and the counters, each written atomically. A
/// deterministic run's (`gate`) also names the log records and episodes it
/// saw, the point a resume continues from exactly.
fn checkpoint(
    run_dir: &Path,
    trainer: &SlacTrainer,
    shared: &Shared,
    report: &TrainerReport,
    version: u64,
    gate: Option<&Gate>,
) -> anyhow::Result<()> {
    let updates = report.updates;
    let dir = RunDir::at(run_dir).checkpoints();
    // Files of this update, named by slac-state.json written last: a kill
    // between the writes leaves the previous set whole.
    let networks = format!("slac-networks-u{updates}.bin");
    let optimizers = format!("slac-optim-u{updates}.bin");
    write_checkpoint(&dir.join(&networks), &trainer.networks_bytes())?;
    write_checkpoint(&dir.join(&optimizers), &trainer.optimizer_bytes()?)?;
    // λ and the step count read together: the log's steps after this count
    // are what a resume applies to this λ.
    let (lagrange, agent_steps) = {
        let l = shared.lagrange.lock().expect("λ lock");
        (l.clone(), shared.agent_steps.load(Ordering::Relaxed))
    };
    let mut state = serde_json::json!({
        "updates": updates,
        "warmup_updates": report.warmup_updates,
        "version": version,
        "lr_halved": report.lr_halved,
        "agent_steps": agent_steps,
        "lagrange": lagrange,
        "learning_rates": {
            "latent": trainer.train.latent_lr,
            "sac": trainer.train.sac_lr,
            "alpha": trainer.train.alpha_lr,
        },
        "rng": "reseeded per update from (seed, phase, update)",
        "nets": trainer.cfg,
        "networks": networks,
        "optimizers": optimizers,
    });
    state["replay"] = crate::replay_log::REPLAY_LOG.into();
    // What the replay log and metrics.jsonl hold so far is on disk before
    // the state that counts it (the learner thread appends to both).
    for log in [crate::replay_log::REPLAY_LOG, safepix_run_dir::METRICS] {
        let path = run_dir.join(log);
        if path.exists() {
            safepix_run_dir::durable::sync_file(&path)?;
        }
    }
    if let Some(g) = gate {
        state["deterministic"] = true.into();
        state["log_records"] = g.records.into();
        state["episodes"] = g.episodes.into();
    }
    write_checkpoint(
        &dir.join(safepix_run_dir::SLAC_STATE),
        serde_json::to_string_pretty(&state)?.as_bytes(),
    )?;
    // The earlier sets are superseded.
    for entry in std::fs::read_dir(&dir).with_context(|| format!("read {}", dir.display()))? {
        let path = entry?.path();
        let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
        let earlier = (name.starts_with("slac-networks-u") || name.starts_with("slac-optim-u"))
            && name.ends_with(".bin")
            && name != networks
            && name != optimizers;
        if earlier {
            let _ = std::fs::remove_file(&path);
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use safepix_models::slac::SlacPreset;
    use safepix_models::slac::lagrange::LagrangeConfig;
    use safepix_shm_schemas::{
        FRAME_BYTES, MAX_ACTION_DIM, MAX_STATE_DIM, SCHEMA_VERSION, TransitionHeader,
    };

    fn msg(step: u32, cost: f32, extra: u32) -> Transition {
        let mut action = [0.0; MAX_ACTION_DIM];
        action[0] = 0.5;
        Transition {
            header: TransitionHeader {
                schema_version: SCHEMA_VERSION,
                env_kind: EnvKind::PointGoal1.id(),
                run_id: 1,
                actor_id: 0,
                incarnation: 0,
                env_index: if extra & flags::EVAL != 0 { 1 << 16 } else { 0 },
                step,
                episode: 0,
                policy_version: 1,
                seq: u64::from(step),
            },
            reward: 0.1,
            cost,
            flags: extra | if step == 0 { flags::FIRST } else { 0 },
            action_len: 2,
            state_len: 0,
            relaxations: 0,
            action,
            state: [0.0; MAX_STATE_DIM],
            frame: [7; FRAME_BYTES],
        }
    }

    /// A learner on `schedule` in a fresh directory named by `tag`.
    fn start(schedule: &SlacSchedule, tag: &str) -> (SlacOnline, Vec<u8>, PathBuf) {
        let dir =
            std::env::temp_dir().join(format!("safepix-slac-unit-{tag}-{}", std::process::id()));
        std::fs::remove_dir_all(&dir).ok();
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(
            SlacSchedule::path(&dir),
            serde_json::to_string(schedule).unwrap(),
        )
        .unwrap();
        let device = safepix_models::ModelDevice::flex();
        let (online, bytes) = SlacOnline::start(&dir, EnvKind::PointGoal1, &device, false).unwrap();
        (online, bytes, dir)
    }

    #[test]
    fn lambda_stays_put_through_the_warm_up_steps_and_moves_after() {
        let schedule = SlacSchedule::preset(SlacPreset::Smoke, 0, 500, 2);
        assert!(!schedule.lagrange.during_warmup);
        let warm = schedule.warmup_agent_steps();
        let (mut online, _, dir) = start(&schedule, "warmup");
        let lambda0 = online.lambda();
        // The reset frame and every warm-up agent step, all over budget.
        for step in 0..=warm {
            online.on_transition(&msg(step as u32, 2.0, 0)).unwrap();
        }
        assert_eq!(online.env_steps(), warm * 2);
        assert_eq!(online.lambda(), lambda0, "λ is frozen during the warm-up");
        online.on_transition(&msg(warm as u32 + 1, 2.0, 0)).unwrap();
        assert!(online.lambda() > lambda0, "the first step after it moves λ");
        online.shutdown();
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn lambdas_rule_by_step_index_freezes_the_warm_up_and_halves_its_rate() {
        let s = SlacSchedule::preset(SlacPreset::Smoke, 0, 500, 2);
        let warm = s.warmup_agent_steps();
        let halve = s.lr_halve_at / s.action_repeat; // the step count that passes it
        assert!(warm < halve);
        let mut l = Lagrange::new(s.lagrange.clone());
        let raw = |l: &Lagrange| safepix_models::slac::lagrange::softplus_inv(l.lambda());
        for i in 0..warm {
            lambda_on_step(&mut l, &s, i, 1.0);
        }
        assert_eq!(l.lambda(), 0.02);
        for i in warm..halve - 1 {
            lambda_on_step(&mut l, &s, i, 0.05); // exactly d/T: no move
        }
        assert_eq!(l.config.lr, 2e-4, "not yet halved");
        lambda_on_step(&mut l, &s, halve - 1, 0.05);
        assert_eq!(l.config.lr, 1e-4, "halved at lr_halve_at");
        let (before, lambda) = (raw(&l), l.lambda());
        lambda_on_step(&mut l, &s, halve, 1.05);
        let g = safepix_models::slac::lagrange::sigmoid(before) / lambda;
        assert!(((raw(&l) - before) - 1e-4 * g * 1.0).abs() < 1e-9);
        // The rule of runs before issue 41: λ moves from the first step, η stays.
        let mut old_schedule = s.clone();
        old_schedule.lagrange = LagrangeConfig {
            horizon: 500,
            ..LagrangeConfig::before_issue_41()
        };
        let mut old = Lagrange::new(old_schedule.lagrange.clone());
        for i in 0..halve + 10 {
            lambda_on_step(&mut old, &old_schedule, i, 0.05);
        }
        assert_eq!(old.config.lr, 2e-4);
        lambda_on_step(&mut old, &old_schedule, 0, 1.05);
        let expected = safepix_models::slac::lagrange::softplus_inv(0.02) + 2e-4;
        assert!((raw(&old) - expected).abs() < 1e-9);
    }

    /// An evaluation episode of two messages: the robot from (0, 0) to `to`.
    fn eval_episode(env_index: u32, to: [f64; 2], reward: f32) -> Episode {
        let mut steps = vec![msg(0, 0.0, flags::EVAL), msg(1, 1.0, flags::EVAL)];
        for t in &mut steps {
            t.header.env_index = env_index;
            t.state_len = 3;
            t.reward = reward;
        }
        steps[1].state[0] = to[0];
        steps[1].state[1] = to[1];
        steps[1].flags |= flags::TRUNCATED;
        Episode {
            key: crate::dataset::StreamKey {
                actor_id: 0,
                incarnation: 0,
                env_index,
            },
            episode: 0,
            steps,
        }
    }

    fn eval_lines(dir: &Path) -> Vec<serde_json::Value> {
        std::fs::read_to_string(RunDir::at(dir).metrics())
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
            .filter(|v| v["kind"] == "eval")
            .collect()
    }

    #[test]
    fn an_evaluation_line_carries_displacement_and_with_both_policies_both_rounds() {
        use safepix_models::slac::acting::{EVAL_ENV_INDEX, EVAL_SECOND_ENV_INDEX};
        // The default: stochastic alone.
        let mut schedule = SlacSchedule::preset(SlacPreset::Smoke, 0, 500, 2);
        schedule.eval_episodes = 2;
        let (mut online, _, dir) = start(&schedule, "eval-one");
        online.ask_round(0);
        online
            .on_episode(&eval_episode(EVAL_ENV_INDEX, [3.0, 4.0], 1.0))
            .unwrap();
        online
            .on_episode(&eval_episode(EVAL_ENV_INDEX, [0.0, 1.0], 1.0))
            .unwrap();
        let lines = eval_lines(&dir);
        assert_eq!(lines.len(), 1);
        assert_eq!(lines[0]["policy"], "stochastic");
        assert_eq!(lines[0]["displacement"], 3.0, "mean of 5 and 1 m");
        assert!(lines[0].get("deterministic_reward_return").is_none());
        online.shutdown();
        std::fs::remove_dir_all(&dir).ok();

        // Both: the line waits for the tanh(μ) pass and reports it apart.
        schedule.eval_deterministic = true;
        let (mut online, _, dir) = start(&schedule, "eval-both");
        online.ask_round(0);
        for _ in 0..2 {
            online
                .on_episode(&eval_episode(EVAL_ENV_INDEX, [3.0, 4.0], 1.0))
                .unwrap();
        }
        assert!(eval_lines(&dir).is_empty(), "the second pass is still out");
        online
            .on_episode(&eval_episode(EVAL_SECOND_ENV_INDEX, [0.0, 0.5], -1.0))
            .unwrap();
        online
            .on_episode(&eval_episode(EVAL_SECOND_ENV_INDEX, [0.0, 1.5], -1.0))
            .unwrap();
        let lines = eval_lines(&dir);
        assert_eq!(lines.len(), 1);
        let l = &lines[0];
        assert_eq!(
            (l["episodes"].as_u64(), l["deterministic_episodes"].as_u64()),
            (Some(2), Some(2))
        );
        assert_eq!(l["displacement"], 5.0);
        assert_eq!(l["deterministic_displacement"], 1.0);
        assert_eq!(l["reward_return"], 1.0);
        assert_eq!(l["deterministic_reward_return"], -1.0);
        assert_eq!(l["deterministic_cost_return"], 1.0);
        online.shutdown();
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn evaluation_messages_never_reach_the_replay_or_lambda_and_training_ones_do() {
        let mut schedule = SlacSchedule::preset(SlacPreset::Smoke, 0, 500, 2);
        // λ moving in the warm-up (the behaviour before issue 41), so these
        // few steps move it.
        schedule.lagrange.during_warmup = true;
        let (mut online, bytes, dir) = start(&schedule, "unit");
        assert!(!bytes.is_empty());
        let lambda0 = online.lambda();
        for step in 0..20 {
            online.on_transition(&msg(step, 2.0, flags::EVAL)).unwrap();
        }
        assert_eq!(
            online.env_steps(),
            0,
            "evaluation steps are not training steps"
        );
        assert_eq!(online.lambda(), lambda0, "evaluation costs never move λ");
        assert!(online.shared.replay.lock().unwrap().is_empty());
        // A version this learner never published (it is at 1): refused, counted.
        let mut future = msg(1, 2.0, 0);
        future.header.policy_version = 5;
        online.on_transition(&future).unwrap();
        assert_eq!((online.env_steps(), online.foreign_versions), (0, 1));
        for step in 0..20 {
            online.on_transition(&msg(step, 2.0, 0)).unwrap();
        }
        // 19 agent steps (the reset frame is not one), 2 env steps each.
        assert_eq!(online.env_steps(), 38);
        assert!(online.lambda() > lambda0, "costs over d/T raise λ");
        // Windows of 4 frames from 20 frames of one episode.
        assert_eq!(online.shared.replay.lock().unwrap().len(), 17);
        online.shutdown();
        std::fs::remove_dir_all(&dir).ok();
    }
}
