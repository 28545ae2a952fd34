//! The production path: an actor over iceoryx2 services of any flavour
//! (`ipc` between processes, as the actor binary runs; `local` in one
//! process, as the in-process tests run a learner and its actors).
//!
//! [`ShmActor`] holds the loop's state; each turn looks at what came in
//! (control, weights, signals, the parent, the learner) when it is due,
//! decides whether this step is taken (Safe SLAC's evaluation rounds and
//! pacing, LS³'s lockstep and share), then renders every slot's step into
//! loaned samples, publishes them and wakes the learner.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use iceoryx2::config::Config;
use iceoryx2::node::NodeWaitFailure;
use iceoryx2::prelude::*;
use rayon::prelude::*;
use safepix_envs::rng::derive_seed;
use safepix_models::slac::acting::{ActionScale, SlacPolicy};
use safepix_shm_schemas::topology::{self, ActorPorts, Limits, TopologyError};
use safepix_shm_schemas::{ActorState, ActorStatus, Command, SCHEMA_VERSION};

use crate::error::ensure;
use crate::slac::{self, EVAL_ENV_INDEX, EVAL_SECOND_ENV_INDEX, SlacAgent, WARMUP_VERSION};
use crate::{
    ActorConfig, ActorError, ActorReport, NOTIFY_EVERY, NOTIFY_INTERVAL, SHARE_WAIT, Sendable,
    Slot, Stamp, WeightsFollower, report, say,
};

/// Salt of the evaluation envs' seeds.
const EVAL_SEED_SALT: u64 = 0x6576_616c;
/// How long an evaluation round outside deterministic mode waits for the
/// version it names before acting with the newest it holds.
const EVAL_VERSION_WAIT: Duration = Duration::from_secs(5);

/// Runs an actor over services of flavour `S` until Stop, a signal, its
/// time limit, its parent's death or its learner's.
pub(crate) fn run<S: Service>(
    cfg: &ActorConfig,
    slots: &mut [Slot],
) -> Result<ActorReport, ActorError>
where
    iceoryx2::port::listener::Listener<S>: SynchronousMultiplexing,
{
    let mut actor = ShmActor::<S>::join(cfg, slots)?;
    match actor.wait_for_start()? {
        Started::No => return Ok(report(cfg, slots, 0, Instant::now())),
        Started::Yes => {}
        // A late joiner finds the newest control word, an Evaluate: the run
        // is under way, and actor 0 (this one restarted) owes the round.
        Started::Evaluate(round, version) => {
            if cfg.actor_id == 0 && cfg.slac.is_some() {
                actor.evals.push_back((round, version, Instant::now()));
            }
        }
    }
    actor.status.state = ActorState::Running as u32;
    actor.started = Instant::now();
    while actor.turn(slots)? == Flow::Go {}
    Ok(actor.finish(slots))
}

/// Whether the loop goes on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Flow {
    Go,
    Stop,
}

/// Whether this turn renders the training slots' step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Step {
    Take,
    Skip,
}

/// How the wait for Start ended.
enum Started {
    Yes,
    /// The run is under way and its newest control word asks for evaluation
    /// round `seq` (with the policy version it names).
    Evaluate(u64, u64),
    No,
}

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

/// The evaluation round being run: its own slot, the round, its pass.
struct EvalRound {
    slot: Slot,
    round: u64,
    pass: EvalPass,
}

/// Safe SLAC's pacing: agent steps taken with warm-up noise and with
/// trained versions, the first trained version held, and (deterministic
/// mode) the next episode's number.
#[derive(Default)]
struct SlacPacing {
    warmup_steps: u64,
    trained_steps: u64,
    /// The first trained version this actor held: its pacing counts the
    /// versions since then, as its steps count from its own start. (From
    /// version 2 in a fresh run; a resumed run or a restarted actor starts at
    /// the run's current version and would otherwise be owed every step the
    /// run took before it.)
    pace_from: Option<u64>,
    next_episode: u64,
}

/// What has been sent and when the learner was last woken for it.
struct Stream {
    seq: u64,
    notified_seq: u64,
    last_notify: Instant,
    /// An episode ended since the last notification.
    episode_ended: bool,
    send_failures: u64,
    /// Send failures already looked at (a new one means: look now).
    failures_seen: u64,
    /// Time spent waiting for the learner (pacing, lockstep).
    paused: Duration,
}

/// The actor's loop state over services of flavour `S`.
struct ShmActor<'a, S: Service> {
    cfg: &'a ActorConfig,
    /// The supervisor: when it goes, so does this actor.
    parent: libc::pid_t,
    iox_cfg: Config,
    node: Node<S>,
    ports: ActorPorts<S>,
    follower: WeightsFollower,
    status: ActorStatus,
    /// Evaluation rounds asked for: (round, the version named, when it came).
    evals: VecDeque<(u64, u64, Instant)>,
    eval: Option<EvalRound>,
    slac_pacing: SlacPacing,
    /// LS³ lockstep: (version, episodes begun with it).
    lockstep_count: (u64, u64),
    /// LS³ share: (version, episodes begun with it, when the wait began).
    share_count: (u64, u64, Option<Instant>),
    stream: Stream,
    /// The last heartbeat: when, and `seq` then.
    beat: (Instant, u64),
    last_learner_check: Instant,
    learner_missing: u32,
    iteration: u64,
    started: Instant,
}

impl<'a, S: Service> ShmActor<'a, S> {
    /// Creates this actor's node, joins the run's services (waiting for the
    /// learner to create them) and says Ready.
    fn join(cfg: &'a ActorConfig, slots: &mut [Slot]) -> Result<Self, ActorError> {
        // SAFETY: getppid has no preconditions.
        let parent = unsafe { libc::getppid() };
        let iox_cfg = topology::iceoryx_config(cfg.run_id)?;
        let node = NodeBuilder::new()
            .name(
                &topology::actor_node_name(cfg.actor_id, cfg.incarnation)
                    .as_str()
                    .try_into()
                    .map_err(ActorError::ipc("actor node name"))?,
            )
            .config(&iox_cfg)
            .create::<S>()
            .map_err(ActorError::ipc("cannot create actor node"))?;
        let limits = Limits::for_actors(cfg.actors, cfg.envs_per_actor);
        let ports = match open_with_retry(&node, cfg, limits) {
            Ok(p) => p,
            Err(e @ TopologyError::SchemaMismatch { .. }) => {
                return Err(ActorError::Schema(e));
            }
            Err(source) => {
                return Err(ActorError::Join {
                    actor: cfg.actor_id,
                    run: cfg.run_id,
                    source,
                });
            }
        };
        topology::make_run_private(cfg.run_id).map_err(|source| ActorError::Io {
            op: "make private the shared memory of run",
            path: topology::shm_prefix(cfg.run_id).into(),
            source,
        })?;
        let follower = follower_for(cfg, &slots[0])?;
        let slac_pacing = slac_pacing(cfg, slots)?;
        if cfg.ls3.is_some_and(|a| a.pacing.lockstep.is_some()) {
            ensure!(
                cfg.actors == 1 && slots.len() == 1,
                "LS³ lockstep (deterministic mode) runs one actor with one env, not {} × {}",
                cfg.actors,
                slots.len()
            );
        }
        let status = ActorStatus {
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
        let now = Instant::now();
        Ok(Self {
            cfg,
            parent,
            iox_cfg,
            node,
            ports,
            follower,
            status,
            evals: VecDeque::new(),
            eval: None,
            slac_pacing,
            lockstep_count: (0, 0),
            share_count: (0, 0, None),
            stream: Stream {
                seq: 0,
                notified_seq: 0,
                last_notify: now,
                episode_ended: false,
                send_failures: 0,
                failures_seen: 0,
                paused: Duration::ZERO,
            },
            beat: (now, 0),
            last_learner_check: now,
            learner_missing: 0,
            iteration: 0,
            started: now,
        })
    }

    /// Sleeps on a WaitSet until the learner says Start (or has moved on to
    /// Evaluate), or Stop / a signal / the start timeout (`No` or error).
    fn wait_for_start(&self) -> Result<Started, ActorError>
    where
        iceoryx2::port::listener::Listener<S>: SynchronousMultiplexing,
    {
        let cfg = self.cfg;
        let waitset = WaitSetBuilder::new()
            .create::<S>()
            .map_err(ActorError::ipc("waitset"))?;
        let _control = waitset
            .attach_notification(&self.ports.control_listener)
            .map_err(ActorError::ipc("attach"))?;
        let _tick = waitset
            .attach_interval(Duration::from_millis(50))
            .map_err(ActorError::ipc("attach"))?;
        let deadline = Instant::now() + cfg.start_timeout;
        let mut learner_missing = 0u32;
        loop {
            let mut started = None;
            let result = waitset
                .wait_and_process_once(|_| {
                    self.ports.control_listener.try_wait(|_| {}).ok();
                    CallbackProgression::Continue
                })
                .map_err(ActorError::ipc("waitset"))?;
            if topology::stop_requested(&self.node, result) {
                return Ok(Started::No);
            }
            while let Some(c) = self
                .ports
                .control
                .receive()
                .map_err(ActorError::ipc("control receive"))?
            {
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
            if parent_gone(self.parent) {
                return Ok(Started::No);
            }
            // A learner that said Start and Stop before this actor's
            // subscriber connected (a short run) has left: its history
            // never reaches this actor, so its absence ends the wait.
            learner_missing = if topology::learner_alive::<S>(&self.iox_cfg) {
                0
            } else {
                learner_missing + 1
            };
            if learner_missing >= 2 {
                say(&format!(
                    "actor {}: the learner of run {:016x} left before this actor saw Start",
                    cfg.actor_id, cfg.run_id
                ));
                return Ok(Started::No);
            }
            if Instant::now() >= deadline {
                return Err(ActorError::Refused(format!(
                    "actor {}: the learner of run {:016x} did not say Start within {:?}",
                    cfg.actor_id, cfg.run_id, cfg.start_timeout
                )));
            }
        }
    }

    /// One turn: what came in (when due), then at most one step of every
    /// training slot (or of the evaluation round's slot).
    fn turn(&mut self, slots: &mut [Slot]) -> Result<Flow, ActorError> {
        let cfg = self.cfg;
        // A failed send means the learner stopped taking samples: look now.
        let stalled = self.stream.send_failures > self.stream.failures_seen;
        self.stream.failures_seen = self.stream.send_failures;
        // A planning actor has nothing to act with until the first snapshot.
        let waiting = (cfg.ls3.is_some() && self.follower.ls3().is_none())
            || (cfg.slac.is_some() && self.follower.slac().is_none());
        let learning = cfg.ls3.is_some() || cfg.slac.is_some();
        if (self.iteration.is_multiple_of(32) || stalled || waiting || learning)
            && self.look(slots, stalled)? == Flow::Stop
        {
            return Ok(Flow::Stop);
        }
        self.iteration += 1;
        if waiting {
            std::thread::sleep(Duration::from_millis(5));
            return Ok(Flow::Go);
        }
        let stamp = Stamp {
            run_id: cfg.run_id,
            actor_id: cfg.actor_id,
            incarnation: cfg.incarnation,
            policy_version: self.follower.version(),
        };
        if let Some(acting) = &cfg.slac
            && self.slac_step(slots, acting, stamp)? == Step::Skip
        {
            return Ok(Flow::Go);
        }
        if self.ls3_step(slots) == Step::Skip {
            return Ok(Flow::Go);
        }
        self.produce(slots, stamp)?;
        self.wake_learner();
        Ok(Flow::Go)
    }

    /// Control, weights, signals, parent, learner, time limit and
    /// heartbeat: cheap, but not per frame.
    fn look(&mut self, slots: &mut [Slot], stalled: bool) -> Result<Flow, ActorError> {
        let cfg = self.cfg;
        if self.on_control()? == Flow::Stop {
            return Ok(Flow::Stop);
        }
        if self.follower.poll(&self.ports.weights) {
            self.on_weights(slots);
        }
        match self.node.wait(Duration::ZERO) {
            Err(NodeWaitFailure::TerminationRequest | NodeWaitFailure::Interrupt) => {
                return Ok(Flow::Stop);
            }
            Ok(()) => {}
        }
        if parent_gone(self.parent) {
            say(&format!(
                "actor {}: supervisor is gone, exiting",
                cfg.actor_id
            ));
            return Ok(Flow::Stop);
        }
        if self.learner_gone(stalled) {
            return Ok(Flow::Stop);
        }
        if cfg
            .max_seconds
            .is_some_and(|s| self.started.elapsed().as_secs_f64() >= s)
        {
            return Ok(Flow::Stop);
        }
        self.heartbeat(slots);
        Ok(Flow::Go)
    }

    /// The control words queued: Stop ends the run; Evaluate queues a round
    /// (actor 0 of a Safe SLAC run).
    fn on_control(&mut self) -> Result<Flow, ActorError> {
        let cfg = self.cfg;
        while let Some(c) = self
            .ports
            .control
            .receive()
            .map_err(ActorError::ipc("control receive"))?
        {
            if c.run_id == cfg.run_id && c.command == Command::Stop as u32 {
                return Ok(Flow::Stop);
            }
            if c.run_id == cfg.run_id
                && c.command == Command::Evaluate as u32
                && cfg.actor_id == 0
                && cfg.slac.is_some()
            {
                self.evals
                    .push_back((c.seq, u64::from(c.policy_version), Instant::now()));
            }
        }
        Ok(Flow::Go)
    }

    /// A new snapshot was taken in: every slot acts with it.
    fn on_weights(&mut self, slots: &mut [Slot]) {
        if let Some(model) = self.follower.ls3() {
            for planner in slots.iter_mut().filter_map(|s| s.planner.as_mut()) {
                planner.set_model(model.clone());
            }
        }
        if let Some(policy) = self.follower.slac() {
            let version = self.follower.version();
            for agent in slots.iter_mut().filter_map(|s| s.slac.as_mut()) {
                agent.set_policy(policy.clone(), version);
            }
            // An evaluation round evaluates one policy: the one it started
            // with (or the first to arrive).
            if let Some(agent) = self.eval.as_mut().and_then(|e| e.slot.slac.as_mut())
                && !agent.has_policy()
            {
                agent.set_policy(policy.clone(), version);
            }
        }
    }

    /// Whether the learner's node has been missing twice in a row (looked
    /// at once a second, or at once after a failed send).
    fn learner_gone(&mut self, stalled: bool) -> bool {
        if !stalled && self.last_learner_check.elapsed() < Duration::from_secs(1) {
            return false;
        }
        self.last_learner_check = Instant::now();
        if topology::learner_alive::<S>(&self.iox_cfg) {
            self.learner_missing = 0;
            return false;
        }
        self.learner_missing += 1;
        if self.learner_missing < 2 {
            return false;
        }
        say(&format!(
            "actor {}: the learner of run {:016x} is gone, exiting",
            self.cfg.actor_id, self.cfg.run_id
        ));
        true
    }

    /// The status word, every 250 ms.
    fn heartbeat(&mut self, slots: &[Slot]) {
        let (at, frames) = self.beat;
        let since = at.elapsed();
        if since < Duration::from_millis(250) {
            return;
        }
        let seq = self.stream.seq;
        self.status.frames_sent = seq;
        self.status.episodes = slots.iter().map(|s| s.episodes_done).sum();
        self.status.policy_version = self.follower.version();
        self.status.weights_rejected = self.follower.rejected();
        self.status.frames_per_sec = (seq - frames) as f64 / since.as_secs_f64();
        self.ports.status.send_copy(self.status).ok();
        self.beat = (Instant::now(), seq);
    }

    /// Safe SLAC: an evaluation round's step comes first and is never
    /// paced; otherwise the training step is taken when the pacing allows.
    fn slac_step(
        &mut self,
        slots: &mut [Slot],
        acting: &slac::SlacActing,
        stamp: Stamp,
    ) -> Result<Step, ActorError> {
        let lockstep = acting.schedule.deterministic;
        if self.eval.is_none()
            && let Some(&(round, named, asked)) = self.evals.front()
        {
            // A round acts with the version the learner named for it
            // (published before the word that asks): wait for it, in
            // deterministic mode as long as it takes (the training steps
            // wait as long), otherwise a bounded while.
            if named > self.follower.version() && (lockstep || asked.elapsed() < EVAL_VERSION_WAIT)
            {
                self.pause();
                return Ok(Step::Skip);
            }
            self.evals.pop_front();
            let policy = eval_policy(&self.follower, named, self.cfg.actor_id, round);
            let pass = EvalPass::first(&acting.schedule);
            let slot = new_eval_slot(self.cfg, acting, &slots[0], round, policy, pass)?;
            self.eval = Some(EvalRound { slot, round, pass });
        }
        if self.eval.is_some() {
            self.eval_step(slots, acting, stamp)?;
            return Ok(Step::Skip);
        }
        self.slac_paced(slots, acting)
    }

    /// One step of the evaluation round's slot, stamped with the version it
    /// acts with; the round's last episode starts its second pass or ends it.
    fn eval_step(
        &mut self,
        slots: &[Slot],
        acting: &slac::SlacActing,
        stamp: Stamp,
    ) -> Result<(), ActorError> {
        let Some(round) = self.eval.as_mut() else {
            return Ok(());
        };
        let stamp = Stamp {
            policy_version: round
                .slot
                .slac
                .as_ref()
                .and_then(SlacAgent::version)
                .unwrap_or(stamp.policy_version),
            ..stamp
        };
        let s = &mut self.stream;
        s.episode_ended |= send_one(
            &self.ports,
            &mut round.slot,
            stamp,
            s.seq,
            self.cfg.frames,
            &mut s.send_failures,
        )?;
        s.seq += 1;
        if round.slot.episodes_done >= acting.schedule.eval_episodes {
            // A round that evaluates both policies runs its second pass,
            // tanh(μ), with the same policy version.
            let (number, pass) = (round.round, round.pass);
            let policy = round.slot.slac.as_mut().and_then(SlacAgent::take_policy);
            self.eval = None;
            if pass == EvalPass::Sampled && acting.schedule.eval_deterministic {
                let second = EvalPass::SecondMean;
                let slot = new_eval_slot(self.cfg, acting, &slots[0], number, policy, second)?;
                self.eval = Some(EvalRound {
                    slot,
                    round: number,
                    pass: second,
                });
            }
        }
        let s = &mut self.stream;
        if s.episode_ended || s.seq - s.notified_seq >= NOTIFY_EVERY {
            self.ports.transitions_notifier.notify().ok();
            s.notified_seq = s.seq;
            s.last_notify = Instant::now();
            s.episode_ended = false;
        }
        Ok(())
    }

    /// Safe SLAC's pacing: warm-up noise for this actor's share of the
    /// warm-up, then at most the schedule's lead ahead of the learner's
    /// updates (in deterministic mode, exactly the version due).
    fn slac_paced(
        &mut self,
        slots: &mut [Slot],
        acting: &slac::SlacActing,
    ) -> Result<Step, ActorError> {
        let lockstep = acting.schedule.deterministic;
        let version = self.follower.version();
        let p = &mut self.slac_pacing;
        let (taken, allowed) = if lockstep && version > WARMUP_VERSION {
            // Exactly the version the learner has at this step: wait for
            // it; a newer one would mean the lockstep broke.
            let due = acting.schedule.lockstep_version(p.trained_steps);
            ensure!(
                version <= due,
                "deterministic mode: holding version {version} at trained step {}, which is due version {due}",
                p.trained_steps
            );
            (0, (version < due).then_some(0))
        } else if version <= WARMUP_VERSION {
            (
                p.warmup_steps,
                Some(acting.schedule.warmup_steps_per_actor(self.cfg.actors)),
            )
        } else {
            let from = *p.pace_from.get_or_insert(version);
            (
                p.trained_steps,
                acting
                    .schedule
                    .trained_steps_allowed(2 + version - from, self.cfg.actors),
            )
        };
        if allowed.is_some_and(|c| taken >= c) {
            self.pause();
            return Ok(Step::Skip);
        }
        if lockstep && !slots[0].mid_episode() {
            slots[0].begin_episode_at(p.next_episode);
            p.next_episode += 1;
        }
        let steps = slots.iter().filter(|s| s.mid_episode()).count() as u64;
        if version <= WARMUP_VERSION {
            p.warmup_steps += steps;
        } else {
            p.trained_steps += steps;
        }
        Ok(Step::Take)
    }

    /// LS³'s pacing at an episode's start: lockstep begins exactly K
    /// episodes of each version; share begins this actor's share of them,
    /// then waits a bounded while for the next version.
    fn ls3_step(&mut self, slots: &mut [Slot]) -> Step {
        let Some(acting) = self.cfg.ls3 else {
            return Step::Take;
        };
        let version = self.follower.version();
        if let Some(k) = acting.pacing.lockstep
            && !slots[0].mid_episode()
        {
            if self.lockstep_count.0 != version {
                self.lockstep_count = (version, 0);
            }
            if self.lockstep_count.1 >= k {
                // K episodes of this version are done: the next one waits
                // for the learner's update.
                self.pause();
                return Step::Skip;
            }
            let episode = (version - 1) * k + self.lockstep_count.1;
            self.lockstep_count.1 += 1;
            slots[0].begin_episode_at(episode);
        }
        if let Some(share) = acting.pacing.share
            && slots.len() == 1
            && !slots[0].mid_episode()
        {
            if self.share_count.0 != version {
                self.share_count = (version, 0, None);
            }
            if self.share_count.1 >= share {
                let since = *self.share_count.2.get_or_insert_with(Instant::now);
                if since.elapsed() < SHARE_WAIT {
                    self.pause();
                    return Step::Skip;
                }
            }
            self.share_count.1 += 1;
        }
        Step::Take
    }

    /// Every slot's step rendered straight into loaned samples (in
    /// parallel where there are several) and sent.
    fn produce(&mut self, slots: &mut [Slot], stamp: Stamp) -> Result<(), ActorError> {
        let frames = self.cfg.frames;
        let s = &mut self.stream;
        if let [slot] = slots {
            s.episode_ended |= send_one(
                &self.ports,
                slot,
                stamp,
                s.seq,
                frames,
                &mut s.send_failures,
            )?;
            s.seq += 1;
            return Ok(());
        }
        let mut samples = Vec::with_capacity(slots.len());
        for _ in 0..slots.len() {
            samples.push(
                self.ports
                    .transitions
                    .loan_uninit()
                    .map_err(ActorError::ipc("loan"))?,
            );
        }
        let base = s.seq;
        let outs: Vec<Sendable<'_>> = samples
            .iter_mut()
            .map(|s| Sendable(s.payload_mut()))
            .collect();
        let ended: Vec<bool> = slots
            .par_iter_mut()
            .zip(outs.into_par_iter())
            .enumerate()
            // SAFETY: every sample lives in iceoryx2's zero-filled data segment.
            .map(|(i, (slot, out))| unsafe { slot.produce(out.0, stamp, base + i as u64, frames) })
            .collect::<Result<_, ActorError>>()?;
        s.episode_ended |= ended.contains(&true);
        s.seq += slots.len() as u64;
        for sample in samples {
            // SAFETY: every sample was filled by its slot's `produce` above.
            if unsafe { sample.assume_init() }.send().is_err() {
                s.send_failures += 1;
            }
        }
        Ok(())
    }

    /// The learner drains everything queued per wake-up, so a streaming
    /// actor wakes it every NOTIFY_EVERY samples (well before its queue of
    /// `Limits::transition_buffer` fills) or NOTIFY_INTERVAL, and at once
    /// when an episode completes or before this actor sleeps (its step-rate
    /// cap).
    fn wake_learner(&mut self) {
        let s = &mut self.stream;
        let wait = self.cfg.max_steps_per_sec.and_then(|rate| {
            (self.started + Duration::from_secs_f64(s.seq as f64 / rate))
                .checked_duration_since(Instant::now())
        });
        let now = Instant::now();
        if s.episode_ended
            || wait.is_some()
            || s.seq - s.notified_seq >= NOTIFY_EVERY
            || now - s.last_notify >= NOTIFY_INTERVAL
        {
            self.ports.transitions_notifier.notify().ok();
            s.last_notify = now;
            s.notified_seq = s.seq;
            s.episode_ended = false;
        }
        if let Some(wait) = wait {
            std::thread::sleep(wait);
        }
    }

    /// Waits a millisecond for the learner (pacing, lockstep), after waking
    /// it for what this actor has sent.
    fn pause(&mut self) {
        let s = &mut self.stream;
        if s.seq != s.notified_seq {
            self.ports.transitions_notifier.notify().ok();
            s.notified_seq = s.seq;
        }
        std::thread::sleep(Duration::from_millis(1));
        s.paused += Duration::from_millis(1);
    }

    /// Wakes the learner for the last samples, says Exiting, and reports.
    fn finish(mut self, slots: &[Slot]) -> ActorReport {
        let s = &self.stream;
        if s.notified_seq != s.seq {
            self.ports.transitions_notifier.notify().ok();
        }
        self.status.state = ActorState::Exiting as u32;
        self.status.frames_sent = s.seq;
        self.ports.status.send_copy(self.status).ok();
        let mut r = report(self.cfg, slots, s.seq, self.started);
        r.paused_seconds = s.paused.as_secs_f64();
        r.send_failures = s.send_failures;
        r.policy_version = self.follower.version();
        r.weights_rejected = self.follower.rejected();
        r
    }
}

fn parent_gone(initial_parent: libc::pid_t) -> bool {
    // SAFETY: getppid has no preconditions.
    unsafe { libc::getppid() != initial_parent }
}

/// What follows the published weights: Safe SLAC's policy, LS³'s planner
/// networks, or (collection, benchmarks) the snapshot's header only.
fn follower_for(cfg: &ActorConfig, slot: &Slot) -> Result<WeightsFollower, ActorError> {
    Ok(match (cfg.ls3, &cfg.slac) {
        (_, Some(acting)) => {
            let nets = acting.schedule.nets(slot.action_space().dim())?;
            WeightsFollower::for_slac(cfg.run_id, nets, slac::device(acting.device)?)
        }
        (Some(acting), None) => {
            let nets = acting
                .planner
                .nets(slot.obs_channels() / 3, slot.action_space().dim());
            let device = safepix_models::open_device(acting.device).map_err(|source| {
                ActorError::Device {
                    what: "the planner's burn device",
                    source,
                }
            })?;
            WeightsFollower::for_ls3(cfg.run_id, nets, device)
        }
        (None, None) => WeightsFollower::new(cfg.run_id),
    })
}

/// Safe SLAC's pacing at the start: in deterministic mode (one actor, one
/// slot, episodes numbered from the checkpoint's on) a resumed run
/// continues its step counts.
fn slac_pacing(cfg: &ActorConfig, slots: &mut [Slot]) -> Result<SlacPacing, ActorError> {
    let mut pacing = SlacPacing::default();
    let Some(acting) = cfg.slac.as_ref().filter(|a| a.schedule.deterministic) else {
        return Ok(pacing);
    };
    ensure!(
        cfg.actors == 1 && slots.len() == 1,
        "Safe SLAC's deterministic mode runs one actor with one env, not {} × {}",
        cfg.actors,
        slots.len()
    );
    slots[0].deterministic = true;
    if let Some(r) = acting.resume {
        let warm = acting.schedule.warmup_agent_steps();
        pacing.warmup_steps = r.agent_steps.min(warm);
        pacing.trained_steps = r.agent_steps.saturating_sub(warm);
        pacing.next_episode = r.episodes;
    }
    Ok(pacing)
}

/// Loans, fills and sends one message of `slot`; whether it ended an episode.
fn send_one<S: Service>(
    ports: &ActorPorts<S>,
    slot: &mut Slot,
    stamp: Stamp,
    seq: u64,
    frames: crate::FrameSource,
    send_failures: &mut u64,
) -> Result<bool, ActorError> {
    let mut sample = ports
        .transitions
        .loan_uninit()
        .map_err(ActorError::ipc("loan"))?;
    // SAFETY: the sample lives in iceoryx2's zero-filled data segment.
    let ended = unsafe { slot.produce(sample.payload_mut(), stamp, seq, frames) }?;
    // SAFETY: `produce` wrote every field of the payload.
    let sample = unsafe { sample.assume_init() };
    if sample.send().is_err() {
        *send_failures += 1;
    }
    Ok(ended)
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
) -> Result<Slot, ActorError> {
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

/// Opens the run's services, waiting (up to the start timeout) for the
/// learner to create them.
fn open_with_retry<S: Service>(
    node: &Node<S>,
    cfg: &ActorConfig,
    limits: Limits,
) -> Result<ActorPorts<S>, TopologyError> {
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
