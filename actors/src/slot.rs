//! One env instance inside an actor and how it fills a transition in place.

use std::mem::MaybeUninit;
use std::ptr::{addr_of, addr_of_mut};

use std::collections::VecDeque;

use crate::error::{ActorError, ensure};
use safepix_envs::rng::{Rng, derive_seed};
use safepix_envs::{Env, EnvError, EnvKind, PolicyKind, ScriptedPolicy, make_policy_with};
use safepix_models::ls3::cem::{CemConfig, PolicyModel, plan_from};
use safepix_models::ls3::stacks_to_tensor;
use safepix_shm_schemas::{
    FRAME_BYTES, MAX_ACTION_DIM, MAX_STATE_DIM, SCHEMA_VERSION, Transition, TransitionHeader, flags,
};

/// Where a frame's pixels come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameSource {
    /// Step the env and render its observation.
    Render,
    /// A cheap fill pattern in 100-step episodes: measures the transport alone.
    Synthetic,
}

/// A heap transition with every byte zeroed: a local buffer that
/// [`Slot::produce`] may fill.
pub fn zeroed_transition() -> Box<MaybeUninit<Transition>> {
    let mut b: Box<MaybeUninit<Transition>> = Box::new_uninit();
    // SAFETY: writes zero bytes over the whole allocation.
    unsafe { b.as_mut_ptr().write_bytes(0, 1) };
    b
}

/// Length of a synthetic episode in steps.
pub const SYNTHETIC_HORIZON: u32 = 100;

/// Identity stamped into every header of an actor.
#[derive(Debug, Clone, Copy)]
pub struct Stamp {
    pub run_id: u64,
    pub actor_id: u32,
    pub incarnation: u32,
    pub policy_version: u64,
}

/// LS³ acting: CEM planning from the latent of the last frames.
pub struct Planner {
    model: Option<PolicyModel>,
    cem: CemConfig,
    rng: Rng,
    stack: usize,
    /// The last `stack` frames of the current episode, oldest first.
    history: VecDeque<Vec<u8>>,
    /// The sequence whose first action was executed last in this episode
    /// (none after a random fallback): the warm start of the next plan.
    last_plan: Option<Vec<f32>>,
    /// z₀ = μ + latent_noise·σ·ε.
    latent_noise: f32,
    /// Actions planned, and those that fell back to uniform random.
    pub plans: u64,
    pub random_actions: u64,
    /// δ_S relaxations over all plans (a random fallback counts all of them).
    pub relaxations: u64,
}

/// What one planned step did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Planned {
    /// The action is the planner's uniform-random fallback.
    pub random: bool,
    /// How many times δ_S was relaxed for it.
    pub relaxations: u32,
}

impl std::fmt::Debug for Planner {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Planner")
            .field("has_model", &self.model.is_some())
            .field("cem", &self.cem)
            .field("plans", &self.plans)
            .field("random_actions", &self.random_actions)
            .finish_non_exhaustive()
    }
}

impl Planner {
    pub fn new(cem: CemConfig, stack: usize, seed: u64) -> Self {
        Self {
            model: None,
            cem,
            rng: Rng::new(seed),
            stack: stack.max(1),
            history: VecDeque::new(),
            last_plan: None,
            latent_noise: 1.0,
            plans: 0,
            random_actions: 0,
            relaxations: 0,
        }
    }

    /// The same, starting each plan from z₀ = μ + `latent_noise`·σ·ε.
    pub fn with_latent_noise(mut self, latent_noise: f64) -> Self {
        self.latent_noise = latent_noise as f32;
        self
    }

    /// Adopts a newer snapshot's networks (between steps; never mid-plan).
    pub fn set_model(&mut self, model: PolicyModel) {
        self.model = Some(model);
    }

    /// Restarts the generator at `seed`, and burn's RNG on the model's
    /// device (the dynamics' samples) from it.
    pub fn reseed(&mut self, seed: u64) {
        self.rng = Rng::new(seed);
        if let Some(model) = &self.model {
            model.device.seed(derive_seed(seed, &[1]));
        }
    }

    pub fn has_model(&self) -> bool {
        self.model.is_some()
    }

    fn observe(&mut self, frame: &[u8], first: bool) {
        if first {
            self.history.clear();
            self.last_plan = None;
        }
        if self.history.len() == self.stack {
            self.history.pop_front();
        }
        self.history.push_back(frame.to_vec());
    }

    /// Plans from the latest observation: z₀ ~ encoder, then CEM, into `out`.
    pub fn act(&mut self, out: &mut [f32]) -> Result<Planned, ActorError> {
        let model = self
            .model
            .as_ref()
            .ok_or_else(|| ActorError::Refused("planning before any LS³ weights arrived".into()))?;
        let newest = self.history.len();
        ensure!(newest > 0, "planning before the first observation");
        let frames: Vec<&[u8]> = (0..self.stack)
            .map(|i| {
                self.history[(newest + i).saturating_sub(self.stack).min(newest - 1)].as_slice()
            })
            .collect();
        let x = stacks_to_tensor(&[frames], &model.device);
        let (mu, log_std) = model.policy.encoder.forward(x);
        let read = |t: burn::Tensor<2>| {
            t.into_data()
                .try_into_vec::<f32>()
                .map_err(|e| ActorError::Refused(format!("latent: {e:?}")))
        };
        let (mu, log_std) = (read(mu)?, read(log_std)?);
        let z0: Vec<f32> = mu
            .iter()
            .zip(&log_std)
            .map(|(m, s)| m + self.latent_noise * s.exp() * self.rng.normal() as f32)
            .collect();
        let p = plan_from(
            model,
            &z0,
            self.last_plan.as_deref(),
            &self.cem,
            &mut self.rng,
        );
        self.plans += 1;
        self.random_actions += u64::from(p.random);
        self.relaxations += u64::from(p.fallbacks);
        out.copy_from_slice(&p.action[..out.len()]);
        self.last_plan = (!p.random).then_some(p.sequence);
        Ok(Planned {
            random: p.random,
            relaxations: p.fallbacks,
        })
    }
}

/// An env, its scripted policy and where it is in its episode.
pub struct Slot {
    env: Box<dyn Env>,
    policy: Box<dyn ScriptedPolicy>,
    env_kind: EnvKind,
    index: u32,
    base_seed: u64,
    episode: u64,
    step: u32,
    needs_reset: bool,
    action: [f32; MAX_ACTION_DIM],
    /// δ_S relaxations of the planner for `action` (0 unless it planned).
    relaxations: u32,
    /// Episodes finished by this slot.
    pub episodes_done: u64,
    /// The frame source of every message so far.
    source: Option<FrameSource>,
    /// Plans actions instead of the scripted policy (LS³ online episodes).
    pub planner: Option<Planner>,
    /// Acts with Safe SLAC's filter and actor instead of the scripted policy.
    pub slac: Option<crate::slac::SlacAgent>,
    /// Every message of this slot is flagged as evaluation.
    pub eval: bool,
    /// Safe SLAC deterministic mode: each action's noise is seeded from
    /// (slot seed, episode, step).
    pub deterministic: bool,
}

impl std::fmt::Debug for Slot {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Slot")
            .field("env", &self.env_kind)
            .field("index", &self.index)
            .field("episode", &self.episode)
            .finish()
    }
}

impl Slot {
    /// `base_seed` already mixes the run seed, actor id and incarnation.
    /// `teacher_noise`: the LS³ teacher's σ (`None`: the reference's).
    pub fn new(
        env_kind: EnvKind,
        policy: PolicyKind,
        teacher_noise: Option<f64>,
        index: u32,
        base_seed: u64,
    ) -> Result<Self, EnvError> {
        let options = safepix_envs::EnvOptions::default();
        Self::with_options(env_kind, policy, teacher_noise, options, index, base_seed)
    }

    /// [`Slot::new`] with the run's [`safepix_envs::EnvOptions`].
    pub fn with_options(
        env_kind: EnvKind,
        policy: PolicyKind,
        teacher_noise: Option<f64>,
        options: safepix_envs::EnvOptions,
        index: u32,
        base_seed: u64,
    ) -> Result<Self, EnvError> {
        let env = safepix_envs::make_env_with(env_kind, policy, options);
        let policy = make_policy_with(env_kind, policy, env.action_space(), teacher_noise)?;
        Ok(Self {
            env,
            policy,
            env_kind,
            index,
            base_seed,
            episode: 0,
            step: 0,
            needs_reset: true,
            action: [0.0; MAX_ACTION_DIM],
            relaxations: 0,
            episodes_done: 0,
            source: None,
            planner: None,
            slac: None,
            eval: false,
            deterministic: false,
        })
    }

    pub fn action_space(&self) -> &safepix_envs::BoxSpace {
        self.env.action_space()
    }

    /// Channels the agent observes (3, or 9 when it stacks three frames).
    pub fn obs_channels(&self) -> usize {
        self.env.spec().obs_channels
    }

    /// Episodes begun by this slot (the one under way included).
    pub fn episode(&self) -> u64 {
        self.episode
    }

    /// Makes the next episode number `episode` (between episodes only): its
    /// env seed, and its planner's generator and burn's RNG, come from
    /// (slot seed, episode) alone. Deterministic mode.
    pub fn begin_episode_at(&mut self, episode: u64) {
        debug_assert!(self.needs_reset, "between episodes only");
        self.episode = episode;
        let seed = derive_seed(self.base_seed, &[u64::from(self.index), episode, 2]);
        if let Some(planner) = &mut self.planner {
            planner.reseed(seed);
        }
    }

    /// Whether the slot is inside an episode (its next message is not a reset).
    pub fn mid_episode(&self) -> bool {
        !self.needs_reset
    }

    /// Advances this slot by one message and writes it into `out` in place:
    /// header, scalars, action, state, and the frame rendered straight into
    /// the sample. Returns whether the message ended an episode.
    ///
    /// # Safety
    /// Every byte of `out` must hold an initialized value (any value): the
    /// frame is handed to the renderer as `&mut [u8]` before it is written.
    /// iceoryx2's data segments are zero-filled shared memory, and local
    /// buffers must be zeroed once when allocated ([`zeroed_transition`]).
    pub unsafe fn produce(
        &mut self,
        out: &mut MaybeUninit<Transition>,
        stamp: Stamp,
        seq: u64,
        source: FrameSource,
    ) -> Result<bool, ActorError> {
        // Redrawing over stale frames relies on one frame source per slot.
        ensure!(
            *self.source.get_or_insert(source) == source,
            "a slot cannot switch its frame source"
        );
        self.relaxations = 0;
        let (reward, cost, mut bits) = match source {
            FrameSource::Render => self.advance_env()?,
            FrameSource::Synthetic => self.advance_synthetic(),
        };
        let ends = self.step > 0 && bits & (flags::TERMINAL | flags::TRUNCATED) != 0;
        if self.step == 0 {
            bits |= flags::FIRST;
        }
        if self.eval {
            bits |= flags::EVAL;
        }
        let action_dim = self.env.action_space().dim();
        let state = self.env.state();
        let header = TransitionHeader {
            schema_version: SCHEMA_VERSION,
            env_kind: self.env_kind.id(),
            run_id: stamp.run_id,
            actor_id: stamp.actor_id,
            incarnation: stamp.incarnation,
            env_index: self.index,
            step: self.step,
            episode: self.episode,
            policy_version: stamp.policy_version,
            seq,
        };
        let p = out.as_mut_ptr();
        // SAFETY: `p` points to one properly aligned `Transition` whose bytes
        // are initialized (this function's contract), so reading the stale
        // header and state left by an earlier message is sound; any bit
        // pattern is a valid value of these plain-data fields.
        let (stale, stale_state) =
            unsafe { (addr_of!((*p).header).read(), addr_of!((*p).state).read()) };
        // A loaned chunk lives in this publisher's own data segment (the
        // learner maps it read-only), so if its stale header says this run,
        // actor incarnation and env kind, its frame is exactly what this env
        // kind rendered for the stale state: redraw only what changed.
        let redraw = source == FrameSource::Render
            && stale.schema_version == SCHEMA_VERSION
            && stale.run_id == stamp.run_id
            && stale.actor_id == stamp.actor_id
            && stale.incarnation == stamp.incarnation
            && stale.env_kind == self.env_kind.id();
        let stale_len = self.env.spec().state_dim.min(MAX_STATE_DIM);
        // SAFETY: as above, every field is written below through raw pointers
        // before the caller calls `assume_init`. The frame is viewed as
        // `&mut [u8]` (initialized bytes, any value valid) and then either
        // fully overwritten, or redrawn over the frame it provably holds.
        unsafe {
            addr_of_mut!((*p).header).write(header);
            addr_of_mut!((*p).reward).write(reward);
            addr_of_mut!((*p).cost).write(cost);
            addr_of_mut!((*p).flags).write(bits);
            addr_of_mut!((*p).action_len).write(action_dim as u32);
            addr_of_mut!((*p).state_len).write(state.len().min(MAX_STATE_DIM) as u32);
            addr_of_mut!((*p).relaxations).write(self.relaxations);
            let mut action = [0.0f32; MAX_ACTION_DIM];
            if self.step > 0 {
                action[..action_dim].copy_from_slice(&self.action[..action_dim]);
            }
            addr_of_mut!((*p).action).write(action);
            let sp = addr_of_mut!((*p).state).cast::<f64>();
            for i in 0..MAX_STATE_DIM {
                sp.add(i).write(state.get(i).copied().unwrap_or(0.0));
            }
            let frame: &mut [u8; FRAME_BYTES] = &mut *addr_of_mut!((*p).frame);
            match source {
                FrameSource::Render if redraw => {
                    self.env.render_over(frame, &stale_state[..stale_len])?
                }
                FrameSource::Render => self.env.render_into(frame)?,
                FrameSource::Synthetic => frame.fill(seq as u8),
            }
            if let Some(planner) = &mut self.planner {
                planner.observe(frame, self.step == 0);
            }
            if let Some(agent) = &mut self.slac {
                agent.observe(frame, self.step == 0);
            }
        }
        if ends {
            self.needs_reset = true;
            self.episode += 1;
            self.episodes_done += 1;
        } else {
            self.step += 1;
        }
        Ok(ends)
    }

    fn advance_env(&mut self) -> Result<(f32, f32, u32), ActorError> {
        if self.needs_reset {
            let seed = derive_seed(self.base_seed, &[u64::from(self.index), self.episode]);
            self.env.reset(seed);
            self.policy.reset(derive_seed(seed, &[1]));
            self.needs_reset = false;
            self.step = 0;
            return Ok((0.0, 0.0, 0));
        }
        let dim = self.env.action_space().dim();
        let mut proposed = [0.0f32; MAX_ACTION_DIM];
        let mut random = false;
        match (&mut self.planner, &mut self.slac) {
            (Some(planner), _) => {
                let planned = planner.act(&mut proposed[..dim])?;
                (random, self.relaxations) = (planned.random, planned.relaxations);
            }
            (None, Some(agent)) => {
                if self.deterministic {
                    agent.reseed(derive_seed(
                        self.base_seed,
                        &[u64::from(self.index), self.episode, u64::from(self.step), 5],
                    ));
                }
                random = agent.act(&mut proposed[..dim])?;
            }
            (None, None) => self.policy.act(
                self.env.state(),
                self.step as usize - 1,
                &mut proposed[..dim],
            ),
        }
        // Record the action as applied: clipped into the box.
        self.env
            .action_space()
            .clip_into(&proposed[..dim], &mut self.action[..dim])?;
        let s = self.env.step(&self.action[..dim])?;
        let mut bits = if random { flags::RANDOM_ACTION } else { 0 };
        if s.terminated {
            bits |= flags::TERMINAL;
        }
        if s.truncated {
            bits |= flags::TRUNCATED;
        }
        if s.info.task_success {
            bits |= flags::SUCCESS;
        }
        if s.info.constraint_violated {
            bits |= flags::CONSTRAINT;
        }
        Ok((s.reward, s.cost, bits))
    }

    fn advance_synthetic(&mut self) -> (f32, f32, u32) {
        if self.needs_reset {
            self.needs_reset = false;
            self.step = 0;
            return (0.0, 0.0, 0);
        }
        let last = self.step >= SYNTHETIC_HORIZON;
        (-1.0, 0.0, if last { flags::TRUNCATED } else { 0 })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use safepix_envs::navigation::{Navigation, NavigationConfig};

    fn stamp() -> Stamp {
        Stamp {
            run_id: 5,
            actor_id: 1,
            incarnation: 2,
            policy_version: 9,
        }
    }

    // Like a publisher's chunk pool: buffers reused round-robin, so a chunk
    // holds a frame several messages (or an episode) old when it is reused.
    thread_local! {
        static POOL: std::cell::RefCell<Vec<Box<MaybeUninit<Transition>>>> =
            std::cell::RefCell::new((0..3).map(|_| zeroed_transition()).collect());
    }

    fn produce_episode(slot: &mut Slot, source: FrameSource) -> Vec<Transition> {
        let mut out = vec![];
        for seq in 0..10_000u64 {
            let (ends, t) = POOL.with_borrow_mut(|pool| {
                let buf = &mut pool[seq as usize % 3];
                // SAFETY: the pool's buffers were zeroed when allocated.
                let ends = unsafe { slot.produce(buf, stamp(), seq, source) }.unwrap();
                // SAFETY: `produce` initialized every field.
                (ends, unsafe { *buf.assume_init_ref() })
            });
            out.push(t);
            if ends {
                return out;
            }
        }
        panic!("episode never ended");
    }

    #[test]
    fn an_episode_is_observation_aligned_and_frames_show_the_state() {
        let mut slot = Slot::new(EnvKind::Navigation, PolicyKind::Teacher, None, 0, 42).unwrap();
        let ep = produce_episode(&mut slot, FrameSource::Render);
        assert_eq!(ep[0].flags & flags::FIRST, flags::FIRST);
        assert_eq!((ep[0].reward, ep[0].action()), (0.0, &[0.0f32, 0.0][..]));
        assert!(ep.last().unwrap().ends_episode());
        assert!(ep[..ep.len() - 1].iter().all(|t| !t.ends_episode()));
        let mut env = Navigation::new(NavigationConfig::default());
        let mut frame = vec![0u8; FRAME_BYTES];
        for (k, t) in ep.iter().enumerate() {
            assert_eq!(t.header.step as usize, k);
            assert_eq!(t.header.policy_version, 9);
            assert_eq!((t.header.actor_id, t.header.incarnation), (1, 2));
            assert_eq!(t.validate(5), Ok(()));
            assert!(
                t.action().iter().all(|a| a.abs() <= 3.0),
                "recorded actions are clipped"
            );
            env.set_state(t.state()).unwrap();
            env.render_into(&mut frame).unwrap();
            assert_eq!(&frame[..], &t.frame[..], "step {k}");
        }
        // The next message starts the next episode with a new seed.
        let next = produce_episode(&mut slot, FrameSource::Render);
        assert_eq!(next[0].header.episode, 1);
        assert_ne!(next[0].state(), ep[0].state());
    }

    #[test]
    fn the_same_seed_gives_the_same_episode() {
        let a = produce_episode(
            &mut Slot::new(EnvKind::Navigation, PolicyKind::Random, None, 0, 7).unwrap(),
            FrameSource::Render,
        );
        let b = produce_episode(
            &mut Slot::new(EnvKind::Navigation, PolicyKind::Random, None, 0, 7).unwrap(),
            FrameSource::Render,
        );
        let c = produce_episode(
            &mut Slot::new(EnvKind::Navigation, PolicyKind::Random, None, 1, 7).unwrap(),
            FrameSource::Render,
        );
        let states = |e: &[Transition]| {
            e.iter()
                .flat_map(|t| t.state().to_vec())
                .collect::<Vec<_>>()
        };
        assert_eq!(states(&a), states(&b));
        assert_ne!(states(&a), states(&c), "env slots draw different seeds");
    }

    #[test]
    fn synthetic_episodes_are_valid_and_end() {
        let mut slot = Slot::new(EnvKind::Navigation, PolicyKind::Random, None, 0, 1).unwrap();
        let ep = produce_episode(&mut slot, FrameSource::Synthetic);
        assert_eq!(ep.len(), SYNTHETIC_HORIZON as usize + 1);
        assert!(ep.iter().all(|t| t.validate(5).is_ok()));
    }

    #[test]
    fn a_planning_slot_acts_only_with_weights_and_plans_every_step() {
        use safepix_models::ls3::preset::Preset;
        let device = safepix_models::ModelDevice::flex();
        device.seed(4);
        let mut slot = Slot::new(EnvKind::Reacher, PolicyKind::Teacher, None, 0, 3).unwrap();
        let space = slot.action_space().clone();
        let cem = Preset::Smoke.cem(space.low.clone(), space.high.clone(), 3, 0.5);
        slot.planner = Some(Planner::new(cem, slot.obs_channels() / 3, 1));
        // The reset frame needs no action; the first step without weights is an error.
        let mut buf = zeroed_transition();
        // SAFETY: the buffer was zeroed when allocated.
        unsafe { slot.produce(&mut buf, stamp(), 0, FrameSource::Render) }.unwrap();
        // SAFETY: as above.
        let err = unsafe { slot.produce(&mut buf, stamp(), 1, FrameSource::Render) }.unwrap_err();
        assert!(err.to_string().contains("before any LS³ weights"), "{err}");

        let nets = Preset::Smoke.nets(3, 2);
        let model = PolicyModel {
            policy: nets.policy(&device),
            device: device.clone(),
            latent: nets.latent,
        };
        let mut slot = Slot::new(EnvKind::Reacher, PolicyKind::Teacher, None, 0, 3).unwrap();
        let cem = Preset::Smoke.cem(space.low, space.high, 3, 0.5);
        slot.planner = Some(Planner::new(cem, 3, 1));
        slot.planner.as_mut().unwrap().set_model(model);
        let episode = produce_episode(&mut slot, FrameSource::Render);
        assert_eq!(episode.len(), 101, "a full Reacher episode");
        let planner = slot.planner.as_ref().unwrap();
        assert_eq!(planner.plans, 100);
        for t in &episode[1..] {
            assert!(t.action[..2].iter().all(|a| (-1.0..=1.0).contains(a)));
            // Untrained networks: whatever was random is flagged as such.
            let random = t.flags & flags::RANDOM_ACTION != 0;
            assert!(!random || planner.random_actions > 0);
        }
        let flagged = episode
            .iter()
            .filter(|t| t.flags & flags::RANDOM_ACTION != 0)
            .count();
        assert_eq!(flagged as u64, planner.random_actions);
        // Each message carries its plan's δ_S relaxations: all of them with a
        // random fallback, none on the reset frame.
        let most = planner.cem.max_fallbacks;
        assert_eq!(episode[0].relaxations, 0);
        for t in &episode[1..] {
            if t.flags & flags::RANDOM_ACTION != 0 {
                assert_eq!(t.relaxations, most);
            } else {
                assert!(t.relaxations <= most, "{}", t.relaxations);
            }
        }
        let relaxed: u64 = episode.iter().map(|t| u64::from(t.relaxations)).sum();
        assert_eq!(relaxed, planner.relaxations);

        // With no constraint and a base δ_S of 1 (never met), every action
        // comes from a relaxed δ_S or is random, and the untrained safe set
        // (about 0.5) meets a relaxed one.
        let mut slot = Slot::new(EnvKind::Reacher, PolicyKind::Teacher, None, 0, 3).unwrap();
        let mut cem = planner.cem.clone();
        (cem.delta_c, cem.delta_s) = (1.0, 1.0);
        slot.planner = Some(Planner::new(cem, 3, 1));
        slot.planner.as_mut().unwrap().set_model(PolicyModel {
            policy: nets.policy(&device),
            device,
            latent: nets.latent,
        });
        let episode = produce_episode(&mut slot, FrameSource::Render);
        let planned: Vec<_> = episode[1..]
            .iter()
            .filter(|t| t.flags & flags::RANDOM_ACTION == 0)
            .collect();
        assert!(!planned.is_empty(), "a relaxed δ_S is met");
        assert!(planned.iter().all(|t| (1..=most).contains(&t.relaxations)));
        let relaxed: u64 = episode.iter().map(|t| u64::from(t.relaxations)).sum();
        assert_eq!(relaxed, slot.planner.as_ref().unwrap().relaxations);
    }
}
