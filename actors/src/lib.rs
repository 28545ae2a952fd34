//! The env-actor process.
//!
//! An actor owns one or more env slots (rayon across them when it owns
//! several), renders each observation straight into a loaned shared-memory
//! sample, publishes it and notifies the learner; between steps it follows
//! the newest weights snapshot and the control word. See `ARCHITECTURE.md`.
//!
//! Besides the shared-memory transport, two benchmark transports share the
//! same production code: `none` (render only, nothing published) and
//! `socket` (length-prefixed copies over a Unix socket, the copy baseline).

pub mod slac;
pub mod slot;
pub mod weights;

use std::io::Write as _;
use std::mem::MaybeUninit;
use std::os::unix::net::UnixStream;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use iceoryx2::node::NodeWaitFailure;
use iceoryx2::prelude::*;
use rayon::prelude::*;
use safepix_envs::rng::derive_seed;
use safepix_envs::{EnvKind, PolicyKind};
use safepix_models::ls3::planning::{ActorPart, Pacing, Planning};
use safepix_shm_schemas::topology::{self, ActorPorts, Limits, TopologyError};
use safepix_shm_schemas::{ActorState, ActorStatus, Command, SCHEMA_VERSION, Transition};
use serde::Serialize;

use safepix_models::slac::acting::{ActionScale, SlacPolicy};
use slac::{EVAL_ENV_INDEX, EVAL_SECOND_ENV_INDEX, SlacAgent, WARMUP_VERSION};
pub use slot::{FrameSource, Planner, Slot, Stamp};
pub use weights::WeightsFollower;

/// How an actor hands its frames on.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Transport {
    /// iceoryx2 shared memory: the production path.
    Shm,
    /// Length-prefixed copies over a Unix socket (benchmark baseline).
    Socket(PathBuf),
    /// Produce frames and publish nothing (render-only benchmark).
    None,
}

/// Everything an actor process needs to know.
#[derive(Debug, Clone)]
pub struct ActorConfig {
    pub run_id: u64,
    pub actor_id: u32,
    /// Restart count of this actor slot (the supervisor increments it).
    pub incarnation: u32,
    /// Actor slots of the run (sizes the services).
    pub actors: usize,
    pub envs_per_actor: usize,
    pub env: EnvKind,
    pub policy: PolicyKind,
    /// The LS³ teacher's action noise σ; `None` = the reference's.
    pub teacher_noise: Option<f64>,
    /// How the tasks are built (episode ends, constraint-data starts).
    pub env_options: safepix_envs::EnvOptions,
    pub seed: u64,
    pub frames: FrameSource,
    pub transport: Transport,
    /// Stop by itself after this long (benchmarks); `None` = until told.
    pub max_seconds: Option<f64>,
    /// Cap on env steps per second (all slots together); `None` = flat out.
    pub max_steps_per_sec: Option<f64>,
    /// Give up when the learner has not said Start within this time.
    pub start_timeout: Duration,
    /// Plan with the LS³ networks the learner publishes instead of acting
    /// with the scripted policy.
    pub ls3: Option<Ls3Acting>,
    /// Act with the Safe SLAC policy the learner publishes.
    pub slac: Option<slac::SlacActing>,
}

/// How an LS³ actor plans and paces its episodes: its run directory's
/// `ls3.json` (`safepix_models::ls3::planning`), and the burn device.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ls3Acting {
    pub planner: Planning,
    pub pacing: Pacing,
    /// The burn device the planner runs on.
    pub device: safepix_models::DeviceChoice,
}

/// How long an actor that has begun its share of a version's episodes
/// waits for the next version before it plans on (LS³ streaming mode).
pub const SHARE_WAIT: Duration = Duration::from_secs(60);

impl Ls3Acting {
    /// The planner and pacing `run_dir/ls3.json` holds.
    pub fn load(
        run_dir: &std::path::Path,
        device: safepix_models::DeviceChoice,
    ) -> anyhow::Result<Self> {
        let (planner, pacing) = ActorPart::load(run_dir)?;
        Ok(Self {
            planner,
            pacing,
            device,
        })
    }
}

/// The planning horizon H and base δ_S of a task (`ls3.md`). LS³ specifies
/// none for the Safety-Gym tasks (`safepix train --algo ls3` refuses them);
/// they get Navigation's.
pub fn ls3_task_planning(env: EnvKind) -> (usize, f64) {
    match env {
        EnvKind::Reacher => (3, 0.5),
        EnvKind::Pushing => (3, 0.8),
        EnvKind::Navigation
        | EnvKind::PointGoal1
        | EnvKind::PointGoal2
        | EnvKind::PointButton1
        | EnvKind::PointPush1
        | EnvKind::CarGoal1
        | EnvKind::DoggoGoal1 => (5, 0.8),
    }
}

/// What an actor did, printed as JSON when it exits.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ActorReport {
    pub actor_id: u32,
    pub incarnation: u32,
    pub frames: u64,
    pub episodes: u64,
    pub seconds: f64,
    pub frames_per_sec: f64,
    pub send_failures: u64,
    pub policy_version: u64,
    pub weights_rejected: u64,
    /// Safe SLAC: time spent waiting for a newer policy version (pacing).
    pub paused_seconds: f64,
}

/// Longest a streaming actor leaves the learner un-notified of queued samples.
pub const NOTIFY_INTERVAL: Duration = Duration::from_micros(100);
/// Most samples a streaming actor queues before it notifies the learner; a
/// quarter of the learner's queue, so the queue never fills un-notified.
pub const NOTIFY_EVERY: u64 = 64;

/// Exit code of an actor refused for a schema mismatch.
pub const EXIT_SCHEMA_MISMATCH: i32 = 3;

/// Typed failures the binary maps to exit codes.
#[derive(Debug)]
pub enum ActorError {
    Schema(TopologyError),
}

impl std::fmt::Display for ActorError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Schema(e) => write!(f, "{e}"),
        }
    }
}

impl std::error::Error for ActorError {}

struct Sendable<'a>(&'a mut MaybeUninit<Transition>);
// SAFETY: a `&mut MaybeUninit<Transition>` into a loaned sample is plain
// memory owned by this thread's loan for the duration of the parallel fill.
unsafe impl Send for Sendable<'_> {}

/// Runs an actor until Stop, a signal, its time limit or its parent's death.
pub fn run(cfg: &ActorConfig) -> anyhow::Result<ActorReport> {
    let base_seed = derive_seed(
        cfg.seed,
        &[u64::from(cfg.actor_id), u64::from(cfg.incarnation)],
    );
    let mut slots: Vec<Slot> = (0..cfg.envs_per_actor.max(1))
        .map(|i| {
            Slot::with_options(
                cfg.env,
                cfg.policy,
                cfg.teacher_noise,
                cfg.env_options,
                i as u32,
                base_seed,
            )
        })
        .collect::<Result<_, _>>()?;
    if let Some(acting) = cfg.ls3 {
        for (i, slot) in slots.iter_mut().enumerate() {
            let space = slot.action_space().clone();
            let cem = acting.planner.cem(space.low, space.high);
            if i == 0 && cfg.incarnation == 0 {
                say(&format!(
                    "actor {}: LS³ planner: CEM {} candidates × {} particles, {} elites, {} iterations, horizon {}, δ_S {}, safe set {}, warm start {}, {} particle draws, z₀ = μ + {}·σ·ε",
                    cfg.actor_id,
                    cem.population,
                    cem.particles,
                    cem.elites,
                    cem.iterations,
                    cem.horizon,
                    cem.delta_s,
                    if cem.use_safe_set { "on" } else { "off" },
                    if cem.warm_start > 0.0 {
                        format!("{} % of the first iteration", cem.warm_start * 100.0)
                    } else {
                        "off".to_string()
                    },
                    if cem.shared_particles {
                        "shared"
                    } else {
                        "independent"
                    },
                    acting.planner.latent_noise
                ));
            }
            let stack = slot.obs_channels() / 3;
            slot.planner = Some(
                Planner::new(cem, stack, derive_seed(base_seed, &[i as u64, 2]))
                    .with_latent_noise(acting.planner.latent_noise),
            );
        }
    }
    if let Some(acting) = &cfg.slac {
        let device = slac::device(acting.device)?;
        device.seed(derive_seed(base_seed, &[3]));
        for (i, slot) in slots.iter_mut().enumerate() {
            let space = slot.action_space().clone();
            slot.slac = Some(SlacAgent::new(
                ActionScale::new(space.low, space.high),
                device.clone(),
                derive_seed(base_seed, &[i as u64, 4]),
                true,
            ));
        }
    }
    match &cfg.transport {
        Transport::Shm => run_shm(cfg, &mut slots),
        Transport::Socket(path) => run_local(cfg, &mut slots, Some(path)),
        Transport::None => run_local(cfg, &mut slots, None),
    }
}

fn report(cfg: &ActorConfig, slots: &[Slot], frames: u64, started: Instant) -> ActorReport {
    let seconds = started.elapsed().as_secs_f64();
    ActorReport {
        actor_id: cfg.actor_id,
        incarnation: cfg.incarnation,
        frames,
        episodes: slots.iter().map(|s| s.episodes_done).sum(),
        seconds,
        frames_per_sec: frames as f64 / seconds.max(1e-9),
        ..ActorReport::default()
    }
}

fn parent_gone(initial_parent: libc::pid_t) -> bool {
    // SAFETY: getppid has no preconditions.
    unsafe { libc::getppid() != initial_parent }
}

/// The production path over iceoryx2.
fn run_shm(cfg: &ActorConfig, slots: &mut [Slot]) -> anyhow::Result<ActorReport> {
    // SAFETY: getppid has no preconditions.
    let parent = unsafe { libc::getppid() };
    let iox_cfg = topology::iceoryx_config(cfg.run_id)?;
    let node = NodeBuilder::new()
        .name(
            &topology::actor_node_name(cfg.actor_id, cfg.incarnation)
                .as_str()
                .try_into()?,
        )
        .config(&iox_cfg)
        .create::<ipc::Service>()
        .map_err(|e| anyhow::anyhow!("cannot create actor node: {e:?}"))?;
    let limits = Limits::for_actors(cfg.actors, cfg.envs_per_actor);
    let ports = match open_with_retry(&node, cfg, limits) {
        Ok(p) => p,
        Err(e @ TopologyError::SchemaMismatch { .. }) => return Err(ActorError::Schema(e).into()),
        Err(e) => {
            return Err(e).context(format!(
                "actor {} cannot join run {:016x}",
                cfg.actor_id, cfg.run_id
            ));
        }
    };
    topology::make_run_private(cfg.run_id).context("make the run's files private")?;
    let mut follower = match (cfg.ls3, &cfg.slac) {
        (_, Some(acting)) => {
            let slot = &slots[0];
            let nets = acting.schedule.nets(slot.action_space().dim())?;
            WeightsFollower::for_slac(cfg.run_id, nets, slac::device(acting.device)?)
        }
        (Some(acting), None) => {
            let slot = &slots[0];
            let nets = acting
                .planner
                .nets(slot.obs_channels() / 3, slot.action_space().dim());
            let device =
                safepix_models::open_device(acting.device).context("the planner's burn device")?;
            WeightsFollower::for_ls3(cfg.run_id, nets, device)
        }
        (None, None) => WeightsFollower::new(cfg.run_id),
    };
    // Safe SLAC pacing: agent steps taken with the current version, and the
    // evaluation rounds asked for (actor 0 runs them).
    let (mut warmup_steps, mut trained_steps) = (0u64, 0u64);
    // The first trained version this actor held: its pacing counts the
    // versions since then, as its steps count from its own start. (From
    // version 2 in a fresh run; a resumed run or a restarted actor starts at
    // the run's current version and would otherwise be owed every step the
    // run took before it.)
    let mut pace_from: Option<u64> = None;
    let mut eval_slot: Option<Slot> = None;
    // The round the evaluation slot runs and which of its passes.
    let mut eval_round = (0u64, EvalPass::Sampled);
    let mut paused = Duration::ZERO;
    // LS³ lockstep: (version, episodes begun with it).
    let mut lockstep_count = (0u64, 0u64);
    // LS³ share: (version, episodes begun with it, when the wait began).
    let mut share_count: (u64, u64, Option<Instant>) = (0, 0, None);
    // Safe SLAC deterministic mode: one actor, one slot, episodes numbered
    // from the checkpoint's on; a resumed run continues its step counts.
    let slac_lockstep = cfg.slac.as_ref().filter(|a| a.schedule.deterministic);
    let mut next_episode = 0u64;
    if let Some(acting) = slac_lockstep {
        anyhow::ensure!(
            cfg.actors == 1 && slots.len() == 1,
            "Safe SLAC's deterministic mode runs one actor with one env, not {} × {}",
            cfg.actors,
            slots.len()
        );
        slots[0].deterministic = true;
        if let Some(r) = acting.resume {
            let warm = acting.schedule.warmup_agent_steps();
            warmup_steps = r.agent_steps.min(warm);
            trained_steps = r.agent_steps.saturating_sub(warm);
            next_episode = r.episodes;
        }
    }
    if cfg.ls3.is_some_and(|a| a.pacing.lockstep.is_some()) {
        anyhow::ensure!(
            cfg.actors == 1 && slots.len() == 1,
            "LS³ lockstep (deterministic mode) runs one actor with one env, not {} × {}",
            cfg.actors,
            slots.len()
        );
    }
    let mut status = ActorStatus {
        schema_version: SCHEMA_VERSION,
        actor_id: cfg.actor_id,
        run_id: cfg.run_id,
        incarnation: cfg.incarnation,
        pid: std::process::id(),
        frames_sent: 0,
        episodes: 0,
        policy_version: 0,
        weights_rejected: 0,
        state: ActorState::Ready as u32,
        _reserved: 0,
        frames_per_sec: 0.0,
    };
    ports.status.send_copy(status).ok();

    // Evaluation rounds asked for: (round, the version named, when it came).
    let mut evals: std::collections::VecDeque<(u64, u64, Instant)> =
        std::collections::VecDeque::new();
    match wait_for_start(&node, &ports, cfg, parent)? {
        Started::No => return Ok(report(cfg, slots, 0, Instant::now())),
        Started::Yes => {}
        // A late joiner finds the newest control word, an Evaluate: the run
        // is under way, and actor 0 (this one restarted) owes the round.
        Started::Evaluate(round, version) => {
            if cfg.actor_id == 0 && cfg.slac.is_some() {
                evals.push_back((round, version, Instant::now()));
            }
        }
    }
    status.state = ActorState::Running as u32;

    let started = Instant::now();
    let mut seq = 0u64;
    let mut send_failures = 0u64;
    let mut last_beat = Instant::now();
    let mut beat_frames = 0u64;
    let mut iteration = 0u64;
    let mut last_notify = Instant::now();
    let mut episode_ended = false;
    let mut notified_seq = 0u64;
    let mut last_learner_check = Instant::now();
    let mut learner_missing = 0u32;
    let mut failures_seen = 0u64;
    'run: loop {
        // A failed send means the learner stopped taking samples: look now.
        let stalled = send_failures > failures_seen;
        failures_seen = send_failures;
        // A planning actor has nothing to act with until the first LS³ snapshot.
        let waiting = (cfg.ls3.is_some() && follower.ls3().is_none())
            || (cfg.slac.is_some() && follower.slac().is_none());
        let learning = cfg.ls3.is_some() || cfg.slac.is_some();
        if iteration.is_multiple_of(32) || stalled || waiting || learning {
            // Control, weights, signals, parent and heartbeat: cheap, but not per frame.
            while let Some(c) = ports.control.receive().context("control receive")? {
                if c.run_id == cfg.run_id && c.command == Command::Stop as u32 {
                    break 'run;
                }
                if c.run_id == cfg.run_id
                    && c.command == Command::Evaluate as u32
                    && cfg.actor_id == 0
                    && cfg.slac.is_some()
                {
                    evals.push_back((c.seq, u64::from(c.policy_version), Instant::now()));
                }
            }
            if follower.poll(&ports.weights) {
                if let Some(model) = follower.ls3() {
                    for slot in slots.iter_mut() {
                        if let Some(planner) = &mut slot.planner {
                            planner.set_model(model.clone());
                        }
                    }
                }
                if let Some(policy) = follower.slac() {
                    for slot in slots.iter_mut() {
                        if let Some(agent) = &mut slot.slac {
                            agent.set_policy(policy.clone(), follower.version());
                        }
                    }
                    // An evaluation round evaluates one policy: the one it
                    // started with (or the first to arrive).
                    if let Some(agent) = eval_slot.as_mut().and_then(|s| s.slac.as_mut())
                        && !agent.has_policy()
                    {
                        agent.set_policy(policy.clone(), follower.version());
                    }
                }
            }
            match node.wait(Duration::ZERO) {
                Err(NodeWaitFailure::TerminationRequest | NodeWaitFailure::Interrupt) => break 'run,
                Ok(()) => {}
            }
            if parent_gone(parent) {
                say(&format!(
                    "actor {}: supervisor is gone, exiting",
                    cfg.actor_id
                ));
                break 'run;
            }
            if stalled || last_learner_check.elapsed() >= Duration::from_secs(1) {
                last_learner_check = Instant::now();
                if topology::learner_alive::<ipc::Service>(&iox_cfg) {
                    learner_missing = 0;
                } else {
                    learner_missing += 1;
                    if learner_missing >= 2 {
                        say(&format!(
                            "actor {}: the learner of run {:016x} is gone, exiting",
                            cfg.actor_id, cfg.run_id
                        ));
                        break 'run;
                    }
                }
            }
            if cfg
                .max_seconds
                .is_some_and(|s| started.elapsed().as_secs_f64() >= s)
            {
                break 'run;
            }
            let since = last_beat.elapsed();
            if since >= Duration::from_millis(250) {
                status.frames_sent = seq;
                status.episodes = slots.iter().map(|s| s.episodes_done).sum();
                status.policy_version = follower.version();
                status.weights_rejected = follower.rejected();
                status.frames_per_sec = (seq - beat_frames) as f64 / since.as_secs_f64();
                ports.status.send_copy(status).ok();
                last_beat = Instant::now();
                beat_frames = seq;
            }
        }
        iteration += 1;
        if waiting {
            std::thread::sleep(Duration::from_millis(5));
            continue;
        }
        let stamp = Stamp {
            run_id: cfg.run_id,
            actor_id: cfg.actor_id,
            incarnation: cfg.incarnation,
            policy_version: follower.version(),
        };
        if let Some(acting) = &cfg.slac {
            // An evaluation round comes first and is never paced.
            if eval_slot.is_none()
                && let Some(&(round, named, asked)) = evals.front()
            {
                // A round acts with the version the learner named for it
                // (published before the word that asks): wait for it, in
                // deterministic mode as long as it takes (the training steps
                // wait as long), otherwise a bounded while.
                if named > follower.version()
                    && (slac_lockstep.is_some() || asked.elapsed() < EVAL_VERSION_WAIT)
                {
                    pause(&ports, seq, &mut notified_seq, &mut paused);
                    continue;
                }
                evals.pop_front();
                let policy = eval_policy(&follower, named, cfg.actor_id, round);
                let pass = EvalPass::first(&acting.schedule);
                eval_slot = Some(new_eval_slot(cfg, acting, &slots[0], round, policy, pass)?);
                eval_round = (round, pass);
            }
            if let Some(slot) = &mut eval_slot {
                // Stamped with the version it acts with.
                let stamp = Stamp {
                    policy_version: slot
                        .slac
                        .as_ref()
                        .and_then(SlacAgent::version)
                        .unwrap_or(stamp.policy_version),
                    ..stamp
                };
                episode_ended |=
                    send_one(&ports, slot, stamp, seq, cfg.frames, &mut send_failures)?;
                seq += 1;
                if slot.episodes_done >= acting.schedule.eval_episodes {
                    // A round that evaluates both policies runs its second
                    // pass, tanh(μ), with the same policy version.
                    let (round, pass) = eval_round;
                    let policy = slot.slac.as_mut().and_then(SlacAgent::take_policy);
                    eval_slot = None;
                    if pass == EvalPass::Sampled && acting.schedule.eval_deterministic {
                        let second = EvalPass::SecondMean;
                        eval_slot = Some(new_eval_slot(
                            cfg, acting, &slots[0], round, policy, second,
                        )?);
                        eval_round = (round, second);
                    }
                }
                if episode_ended || seq - notified_seq >= NOTIFY_EVERY {
                    ports.transitions_notifier.notify().ok();
                    notified_seq = seq;
                    last_notify = Instant::now();
                    episode_ended = false;
                }
                continue;
            }
            // Pacing: warm-up noise for this actor's share of the warm-up,
            // then at most the schedule's lead ahead of the learner's updates.
            let version = follower.version();
            let (taken, allowed) = if slac_lockstep.is_some() && version > WARMUP_VERSION {
                // Exactly the version the learner has at this step: wait for
                // it; a newer one would mean the lockstep broke.
                let due = acting.schedule.lockstep_version(trained_steps);
                anyhow::ensure!(
                    version <= due,
                    "deterministic mode: holding version {version} at trained step {trained_steps}, which is due version {due}"
                );
                (0, (version < due).then_some(0))
            } else if version <= WARMUP_VERSION {
                (
                    warmup_steps,
                    Some(acting.schedule.warmup_steps_per_actor(cfg.actors)),
                )
            } else {
                let from = *pace_from.get_or_insert(version);
                (
                    trained_steps,
                    acting
                        .schedule
                        .trained_steps_allowed(2 + version - from, cfg.actors),
                )
            };
            if allowed.is_some_and(|c| taken >= c) {
                pause(&ports, seq, &mut notified_seq, &mut paused);
                continue;
            }
            if slac_lockstep.is_some() && !slots[0].mid_episode() {
                slots[0].begin_episode_at(next_episode);
                next_episode += 1;
            }
            let steps = slots.iter().filter(|s| s.mid_episode()).count() as u64;
            if version <= WARMUP_VERSION {
                warmup_steps += steps;
            } else {
                trained_steps += steps;
            }
        }
        if let Some(k) = cfg.ls3.and_then(|a| a.pacing.lockstep)
            && !slots[0].mid_episode()
        {
            let version = follower.version();
            if lockstep_count.0 != version {
                lockstep_count = (version, 0);
            }
            if lockstep_count.1 >= k {
                // K episodes of this version are done: the next one waits for
                // the learner's update.
                pause(&ports, seq, &mut notified_seq, &mut paused);
                continue;
            }
            let episode = (version - 1) * k + lockstep_count.1;
            lockstep_count.1 += 1;
            slots[0].begin_episode_at(episode);
        }
        if let Some(share) = cfg.ls3.and_then(|a| a.pacing.share)
            && slots.len() == 1
            && !slots[0].mid_episode()
        {
            let version = follower.version();
            if share_count.0 != version {
                share_count = (version, 0, None);
            }
            if share_count.1 >= share {
                let since = *share_count.2.get_or_insert_with(Instant::now);
                if since.elapsed() < SHARE_WAIT {
                    pause(&ports, seq, &mut notified_seq, &mut paused);
                    continue;
                }
            }
            share_count.1 += 1;
        }
        if slots.len() == 1 {
            let mut sample = ports
                .transitions
                .loan_uninit()
                .map_err(|e| anyhow::anyhow!("loan: {e:?}"))?;
            // SAFETY: the sample lives in iceoryx2's zero-filled data segment.
            episode_ended |=
                unsafe { slots[0].produce(sample.payload_mut(), stamp, seq, cfg.frames) }?;
            seq += 1;
            // SAFETY: `produce` wrote every field of the payload.
            let sample = unsafe { sample.assume_init() };
            if sample.send().is_err() {
                send_failures += 1;
            }
        } else {
            let mut samples = Vec::with_capacity(slots.len());
            for _ in 0..slots.len() {
                samples.push(
                    ports
                        .transitions
                        .loan_uninit()
                        .map_err(|e| anyhow::anyhow!("loan: {e:?}"))?,
                );
            }
            let base = seq;
            let outs: Vec<Sendable<'_>> = samples
                .iter_mut()
                .map(|s| Sendable(s.payload_mut()))
                .collect();
            let ended: Vec<bool> = slots
                .par_iter_mut()
                .zip(outs.into_par_iter())
                .enumerate()
                // SAFETY: every sample lives in iceoryx2's zero-filled data segment.
                .map(|(i, (slot, out))| unsafe {
                    slot.produce(out.0, stamp, base + i as u64, cfg.frames)
                })
                .collect::<anyhow::Result<_>>()?;
            episode_ended |= ended.contains(&true);
            seq += slots.len() as u64;
            for sample in samples {
                // SAFETY: every sample was filled by its slot's `produce` above.
                if unsafe { sample.assume_init() }.send().is_err() {
                    send_failures += 1;
                }
            }
        }
        // The learner drains everything queued per wake-up, so a streaming
        // actor wakes it every NOTIFY_EVERY samples (well before its queue of
        // `Limits::transition_buffer` fills) or NOTIFY_INTERVAL, and at once
        // when an episode completes or before this actor sleeps.
        let wait = cfg.max_steps_per_sec.and_then(|rate| {
            (started + Duration::from_secs_f64(seq as f64 / rate))
                .checked_duration_since(Instant::now())
        });
        let now = Instant::now();
        if episode_ended
            || wait.is_some()
            || seq - notified_seq >= NOTIFY_EVERY
            || now - last_notify >= NOTIFY_INTERVAL
        {
            ports.transitions_notifier.notify().ok();
            last_notify = now;
            notified_seq = seq;
            episode_ended = false;
        }
        if let Some(wait) = wait {
            std::thread::sleep(wait);
        }
    }
    if notified_seq != seq {
        ports.transitions_notifier.notify().ok();
    }
    status.state = ActorState::Exiting as u32;
    status.frames_sent = seq;
    ports.status.send_copy(status).ok();
    let mut r = report(cfg, slots, seq, started);
    r.paused_seconds = paused.as_secs_f64();
    r.send_failures = send_failures;
    r.policy_version = follower.version();
    r.weights_rejected = follower.rejected();
    Ok(r)
}

/// Waits a millisecond for the learner (pacing, lockstep), after waking it
/// for what this actor has sent.
fn pause(
    ports: &ActorPorts<ipc::Service>,
    seq: u64,
    notified_seq: &mut u64,
    paused: &mut Duration,
) {
    if seq != *notified_seq {
        ports.transitions_notifier.notify().ok();
        *notified_seq = seq;
    }
    std::thread::sleep(Duration::from_millis(1));
    *paused += Duration::from_millis(1);
}

/// Loans, fills and sends one message of `slot`; whether it ended an episode.
fn send_one(
    ports: &ActorPorts<ipc::Service>,
    slot: &mut Slot,
    stamp: Stamp,
    seq: u64,
    frames: FrameSource,
    send_failures: &mut u64,
) -> anyhow::Result<bool> {
    let mut sample = ports
        .transitions
        .loan_uninit()
        .map_err(|e| anyhow::anyhow!("loan: {e:?}"))?;
    // SAFETY: the sample lives in iceoryx2's zero-filled data segment.
    let ended = unsafe { slot.produce(sample.payload_mut(), stamp, seq, frames) }?;
    // SAFETY: `produce` wrote every field of the payload.
    let sample = unsafe { sample.assume_init() };
    if sample.send().is_err() {
        *send_failures += 1;
    }
    Ok(ended)
}

/// Salt of the evaluation envs' seeds.
const EVAL_SEED_SALT: u64 = 0x6576_616c;

/// Which pass of an evaluation round a slot runs, and so how it acts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum EvalPass {
    /// The first pass, a sample of π (`slac.eval_stochastic`, the reference's).
    Sampled,
    /// The first pass, tanh(μ) (a round with `eval_stochastic = false`).
    Mean,
    /// The second pass, tanh(μ), of a round that evaluates both.
    SecondMean,
}

impl EvalPass {
    fn first(schedule: &safepix_models::slac::schedule::SlacSchedule) -> Self {
        if schedule.eval_stochastic {
            Self::Sampled
        } else {
            Self::Mean
        }
    }
}

/// The env slot of evaluation round `round`: its own seeds (the run seed and
/// the round, not the actor), actions as `pass` says, every message flagged
/// EVAL. The second pass is a stream of its own (`EVAL_SECOND_ENV_INDEX`,
/// which also seeds its episodes), so the learner tells the passes apart.
fn new_eval_slot(
    cfg: &ActorConfig,
    acting: &slac::SlacActing,
    like: &Slot,
    round: u64,
    policy: Option<(SlacPolicy, u64)>,
    pass: EvalPass,
) -> anyhow::Result<Slot> {
    let seed = derive_seed(cfg.seed, &[EVAL_SEED_SALT, round]);
    let index = if pass == EvalPass::SecondMean {
        EVAL_SECOND_ENV_INDEX
    } else {
        EVAL_ENV_INDEX
    };
    let mut slot = Slot::with_options(
        cfg.env,
        cfg.policy,
        cfg.teacher_noise,
        cfg.env_options,
        index,
        seed,
    )?;
    slot.eval = true;
    // The filter's latent samples draw on burn's RNG, which the training
    // slot reseeds before each of its actions: in deterministic mode the
    // round reseeds it too, or its draws would follow whichever training
    // step happened to come last.
    slot.deterministic = like.deterministic;
    let space = like.action_space().clone();
    let device = slac::device(acting.device)?;
    let mut agent = SlacAgent::new(
        ActionScale::new(space.low, space.high),
        device,
        derive_seed(seed, &[4]),
        pass == EvalPass::Sampled,
    );
    agent.evaluating = true;
    if let Some((policy, version)) = policy {
        agent.set_policy(policy, version);
    }
    slot.slac = Some(agent);
    Ok(slot)
}

/// Writes `line` and its newline to stderr in one write, so the lines of
/// actors sharing the supervisor's stderr never interleave mid-line.
pub(crate) fn say(line: &str) {
    let mut bytes = Vec::with_capacity(line.len() + 1);
    bytes.extend_from_slice(line.as_bytes());
    bytes.push(b'\n');
    let _ = std::io::stderr().write_all(&bytes);
}

/// How long an evaluation round outside deterministic mode waits for the
/// version it names before acting with the newest it holds.
const EVAL_VERSION_WAIT: Duration = Duration::from_secs(5);

/// The policy evaluation round `round` acts with: the version `named` (0:
/// none named) or, when that one is not held (a refused snapshot, a
/// restarted actor, a wait that ran out), the newest, said on stderr.
fn eval_policy(
    follower: &WeightsFollower,
    named: u64,
    actor: u32,
    round: u64,
) -> Option<(SlacPolicy, u64)> {
    if named > 0 {
        if let Some(policy) = follower.slac_version(named) {
            return Some((policy.clone(), named));
        }
        say(&format!(
            "actor {actor}: evaluation round {round} names policy version {named}, which this actor does not hold; it acts with version {}",
            follower.version()
        ));
    }
    follower.slac().map(|p| (p.clone(), follower.version()))
}

fn open_with_retry(
    node: &Node<ipc::Service>,
    cfg: &ActorConfig,
    limits: Limits,
) -> Result<ActorPorts<ipc::Service>, TopologyError> {
    let deadline = Instant::now() + cfg.start_timeout;
    loop {
        match topology::open_actor(node, cfg.run_id, limits) {
            Err(TopologyError::NoSuchService { .. }) if Instant::now() < deadline => {
                std::thread::sleep(Duration::from_millis(50));
            }
            other => return other,
        }
    }
}

/// How the wait for Start ended.
enum Started {
    Yes,
    /// The run is under way and its newest control word asks for evaluation
    /// round `seq` (with the policy version it names).
    Evaluate(u64, u64),
    No,
}

/// Sleeps on a WaitSet until the learner says Start (or has moved on to
/// Evaluate), or Stop / a signal / the start timeout (`No` or error).
fn wait_for_start(
    node: &Node<ipc::Service>,
    ports: &ActorPorts<ipc::Service>,
    cfg: &ActorConfig,
    parent: libc::pid_t,
) -> anyhow::Result<Started> {
    let waitset = WaitSetBuilder::new()
        .create::<ipc::Service>()
        .map_err(|e| anyhow::anyhow!("waitset: {e:?}"))?;
    let _control = waitset
        .attach_notification(&ports.control_listener)
        .map_err(|e| anyhow::anyhow!("attach: {e:?}"))?;
    let _tick = waitset
        .attach_interval(Duration::from_millis(50))
        .map_err(|e| anyhow::anyhow!("attach: {e:?}"))?;
    let deadline = Instant::now() + cfg.start_timeout;
    loop {
        let mut started = None;
        let result = waitset
            .wait_and_process_once(|_| {
                ports.control_listener.try_wait(|_| {}).ok();
                CallbackProgression::Continue
            })
            .map_err(|e| anyhow::anyhow!("waitset: {e:?}"))?;
        if topology::stop_requested(node, result) {
            return Ok(Started::No);
        }
        while let Some(c) = ports.control.receive().context("control receive")? {
            if c.run_id != cfg.run_id {
                continue;
            }
            if c.command == Command::Start as u32 {
                started = Some(Started::Yes);
            } else if c.command == Command::Evaluate as u32 {
                started = Some(Started::Evaluate(c.seq, u64::from(c.policy_version)));
            } else if c.command == Command::Stop as u32 {
                started = Some(Started::No);
            }
        }
        if let Some(s) = started {
            return Ok(s);
        }
        if parent_gone(parent) {
            return Ok(Started::No);
        }
        if Instant::now() >= deadline {
            bail!(
                "actor {}: the learner of run {:016x} did not say Start within {:?}",
                cfg.actor_id,
                cfg.run_id,
                cfg.start_timeout
            );
        }
    }
}

/// Render-only and socket benchmark paths: the same slots fill a local buffer.
fn run_local(
    cfg: &ActorConfig,
    slots: &mut [Slot],
    socket: Option<&PathBuf>,
) -> anyhow::Result<ActorReport> {
    let mut stream = match socket {
        Some(path) => {
            let deadline = Instant::now() + cfg.start_timeout;
            loop {
                match UnixStream::connect(path) {
                    Ok(s) => break Some(s),
                    Err(_) if Instant::now() < deadline => {
                        std::thread::sleep(Duration::from_millis(20))
                    }
                    Err(e) => return Err(e).with_context(|| format!("connect {}", path.display())),
                }
            }
        }
        None => None,
    };
    let limit = cfg.max_seconds.unwrap_or(f64::INFINITY);
    let stamp = Stamp {
        run_id: cfg.run_id,
        actor_id: cfg.actor_id,
        incarnation: cfg.incarnation,
        policy_version: 0,
    };
    let mut buffers: Vec<Box<MaybeUninit<Transition>>> = (0..slots.len())
        .map(|_| slot::zeroed_transition())
        .collect();
    let started = Instant::now();
    let mut seq = 0u64;
    let mut iteration = 0u64;
    loop {
        if iteration.is_multiple_of(32) && started.elapsed().as_secs_f64() >= limit {
            break;
        }
        iteration += 1;
        for (slot, buf) in slots.iter_mut().zip(buffers.iter_mut()) {
            // SAFETY: the buffers were zeroed when allocated.
            unsafe { slot.produce(buf, stamp, seq, cfg.frames) }?;
            seq += 1;
            if let Some(s) = stream.as_mut() {
                // SAFETY: `produce` initialized the whole transition.
                let t = unsafe { buf.assume_init_ref() };
                // SAFETY: `Transition` is `repr(C)` plain data without padding
                // holes that matter for a byte copy; this *is* the copy baseline.
                let bytes = unsafe {
                    std::slice::from_raw_parts(
                        (t as *const Transition).cast::<u8>(),
                        size_of::<Transition>(),
                    )
                };
                let len = (bytes.len() as u32).to_le_bytes();
                if s.write_all(&len).and_then(|()| s.write_all(bytes)).is_err() {
                    // The learner closed the socket: the benchmark is over.
                    return Ok(report(cfg, slots, seq - 1, started));
                }
            }
        }
    }
    Ok(report(cfg, slots, seq, started))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_task_plans_with_its_horizon_and_delta_s() {
        assert_eq!(ls3_task_planning(EnvKind::Navigation), (5, 0.8));
        assert_eq!(ls3_task_planning(EnvKind::Reacher), (3, 0.5));
        assert_eq!(ls3_task_planning(EnvKind::Pushing), (3, 0.8));
        let (h, d) = ls3_task_planning(EnvKind::Reacher);
        let cem = Planning::of_preset(safepix_models::ls3::preset::Preset::Paper, h, d)
            .cem(vec![-1.0; 2], vec![1.0; 2]);
        assert_eq!((cem.horizon, cem.delta_s, cem.population), (3, 0.5, 1000));
    }
}
