//! LS³ on the learner (`../shared/spec/ls3.md`): the growing dataset D with
//! its per-transition labels, the latent encoding of every observation,
//! minibatches with fresh latent samples, and the model-training schedule of
//! Algorithm 1 (the VAE once, then dynamics, value, safe set, constraint and
//! goal models for a given number of steps each).

use std::collections::BTreeMap;

use burn::prelude::*;
use safepix_envs::rng::Rng;
use safepix_models::ls3::nets::{KlReduction, NetsConfig};
pub use safepix_models::ls3::preset::Preset;
use safepix_models::ls3::train::{Ls3Trainer, NonFiniteLoss, TrainConfig, augmented_batch_with};
use safepix_models::ls3::{Encoder, stacks_to_tensor};

use crate::dataset::RecordedEpisode;

/// One episode of D: observations o_0 … o_T and the T transitions between them.
#[derive(Debug, Clone, PartialEq)]
pub struct Ls3Episode {
    /// One 64×64 RGB8 frame per message (T + 1).
    pub frames: Vec<Vec<u8>>,
    /// Action of transition t (o_t → o_{t+1}), T entries.
    pub actions: Vec<Vec<f32>>,
    pub rewards: Vec<f32>,
    /// o_{t+1} is terminal (the goal was reached).
    pub done: Vec<bool>,
    /// o_{t+1} violates the constraint.
    pub constraint: Vec<bool>,
    /// Demonstrations and online episodes train the value function.
    pub on_policy: bool,
}

impl Ls3Episode {
    /// From a recorded episode (observation-aligned messages: message k
    /// carries o_k and the action, reward and flags of the step into it).
    pub fn from_recorded(ep: &RecordedEpisode, on_policy: bool) -> Self {
        let next = &ep.steps[1..];
        Self {
            frames: ep.frames.clone(),
            actions: next.iter().map(|s| s.action.clone()).collect(),
            rewards: next.iter().map(|s| s.reward).collect(),
            done: next.iter().map(|s| s.terminal).collect(),
            constraint: next.iter().map(|s| s.constraint_violated).collect(),
            on_policy,
        }
    }

    /// Transitions.
    pub fn len(&self) -> usize {
        self.actions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }

    /// The goal was reached (reward 0) at some step.
    pub fn success(&self) -> bool {
        self.rewards.contains(&0.0)
    }

    pub fn violated(&self) -> bool {
        self.constraint.contains(&true)
    }

    /// `safe_set[k]` for observation k: 1 for every observation of a
    /// successful episode up to its last one inside the goal, else 0.
    pub fn safe_set_labels(&self) -> Vec<f32> {
        let last_goal = self.rewards.iter().rposition(|r| *r == 0.0);
        (0..=self.len())
            .map(|k| match last_goal {
                Some(g) if k <= g + 1 => 1.0,
                _ => 0.0,
            })
            .collect()
    }

    /// Undiscounted reward-to-go of observation k (0 for the last one).
    pub fn reward_to_go(&self) -> Vec<f32> {
        let mut rtg = vec![0.0f32; self.len() + 1];
        for t in (0..self.len()).rev() {
            rtg[t] = self.rewards[t] + rtg[t + 1];
        }
        rtg
    }

    /// The `stack` frames the agent sees at observation k (oldest first; the
    /// first frame repeats before the episode starts).
    pub fn observation(&self, k: usize, stack: usize) -> Vec<&[u8]> {
        (0..stack)
            .map(|i| self.frames[(k + i + 1).saturating_sub(stack)].as_slice())
            .collect()
    }
}

/// Per-observation latent statistics of one episode.
#[derive(Debug, Clone, Default, PartialEq)]
struct Latents {
    mu: Vec<f32>,
    log_std: Vec<f32>,
}

/// The dataset D with latents and labels.
#[derive(Debug, Clone)]
pub struct Ls3Data {
    /// Frames stacked into one observation (1, or 3 for Reacher).
    pub stack: usize,
    pub latent: usize,
    episodes: Vec<Ls3Episode>,
    safe: Vec<Vec<f32>>,
    rtg: Vec<Vec<f32>>,
    latents: Vec<Latents>,
    /// (episode, t) of every transition, in the order they came.
    all: Vec<(usize, usize)>,
    /// Indices into `all` of the on-policy transitions, and of those of
    /// on-policy episodes that reached the goal (ascending).
    on_policy: Vec<usize>,
    on_policy_successes: Vec<usize>,
    /// Minibatches come from the newest this many transitions of `all`
    /// (a FIFO replay buffer, the reference's); 0 = all of D.
    pub replay_capacity: usize,
    /// Every episode's last transition is terminal (`done` = 1) in the value
    /// target: the time limit counts as an end ([`PretrainConfig::time_limit_terminal`]).
    pub time_limit_terminal: bool,
    /// The scale of the encoder's σ in the training samples:
    /// z = μ + latent_noise·σ·ε ([`PretrainConfig::latent_noise`]).
    pub latent_noise: f32,
    /// Draw z_t and z_{t+1} of a transition with one ε
    /// ([`PretrainConfig::paired_latents`]).
    pub paired_latents: bool,
    /// The value trains on the on-policy transitions of successful
    /// episodes only ([`PretrainConfig::value_on_successes`]).
    pub value_on_successes: bool,
}

/// A minibatch of transitions with latents sampled afresh.
#[derive(Debug, Clone)]
pub struct Batch {
    pub n: usize,
    pub z: Vec<f32>,
    pub z_next: Vec<f32>,
    pub action: Vec<f32>,
    pub reward: Vec<f32>,
    pub done: Vec<f32>,
    pub constraint: Vec<f32>,
    /// 1[r = 0]: o_{t+1} is in the goal set.
    pub goal: Vec<f32>,
    /// Safe-set label of o_t.
    pub safe: Vec<f32>,
    /// Reward-to-go of o_t.
    pub rtg: Vec<f32>,
}

impl Ls3Data {
    pub fn new(stack: usize, latent: usize) -> Self {
        Self {
            stack,
            latent,
            episodes: vec![],
            safe: vec![],
            rtg: vec![],
            latents: vec![],
            all: vec![],
            on_policy: vec![],
            on_policy_successes: vec![],
            replay_capacity: 0,
            time_limit_terminal: false,
            latent_noise: 1.0,
            paired_latents: false,
            value_on_successes: false,
        }
    }

    /// The same, drawing minibatches from the newest `capacity` transitions
    /// only (0 = all of D).
    pub fn with_replay_capacity(mut self, capacity: usize) -> Self {
        self.replay_capacity = capacity;
        self
    }

    /// The same, marking every episode's last transition terminal when `on`
    /// (episodes pushed from then on).
    pub fn with_time_limit_terminal(mut self, on: bool) -> Self {
        self.time_limit_terminal = on;
        self
    }

    /// The same with the training samples' σ scaled by `latent_noise`.
    pub fn with_latent_noise(mut self, latent_noise: f64) -> Self {
        self.latent_noise = latent_noise as f32;
        self
    }

    /// The same, drawing a transition's two latents with one ε when `paired`.
    pub fn with_paired_latents(mut self, paired: bool) -> Self {
        self.paired_latents = paired;
        self
    }

    /// The same, training the value on successful episodes only when `only`.
    pub fn with_value_on_successes(mut self, only: bool) -> Self {
        self.value_on_successes = only;
        self
    }

    /// Adds an episode with its labels (its latents come with [`Ls3Data::encode`]).
    pub fn push(&mut self, mut ep: Ls3Episode) {
        let e = self.episodes.len();
        let success = ep.success();
        if self.time_limit_terminal
            && let Some(last) = ep.done.last_mut()
        {
            *last = true;
        }
        for t in 0..ep.len() {
            let i = self.all.len();
            self.all.push((e, t));
            if ep.on_policy {
                self.on_policy.push(i);
                if success {
                    self.on_policy_successes.push(i);
                }
            }
        }
        self.safe.push(ep.safe_set_labels());
        self.rtg.push(ep.reward_to_go());
        self.latents.push(Latents::default());
        self.episodes.push(ep);
    }

    pub fn episodes(&self) -> &[Ls3Episode] {
        &self.episodes
    }

    pub fn transitions(&self) -> usize {
        self.all.len()
    }

    /// The first index of `all` inside the replay window.
    fn window_start(&self) -> usize {
        match self.replay_capacity {
            0 => 0,
            c => self.all.len().saturating_sub(c),
        }
    }

    /// The part of an index pool inside the replay window.
    fn windowed<'a>(&self, pool: &'a [usize]) -> &'a [usize] {
        let start = self.window_start();
        &pool[pool.partition_point(|&i| i < start)..]
    }

    /// A random observation (frame stack) of D, for VAE training.
    pub fn random_observation(&self, rng: &mut Rng) -> Vec<&[u8]> {
        let (e, t) = self.all[rng.next_u64() as usize % self.all.len()];
        // Either end of the transition, so last frames are seen too.
        let k = t + (rng.next_u64() & 1) as usize;
        self.episodes[e].observation(k, self.stack)
    }

    /// Encodes every observation not encoded yet (or all, with `all`).
    pub fn encode(&mut self, encoder: &Encoder, device: &Device, all: bool) {
        const CHUNK: usize = 256;
        for e in 0..self.episodes.len() {
            if !all && !self.latents[e].mu.is_empty() {
                continue;
            }
            let ep = &self.episodes[e];
            let mut mu = Vec::with_capacity((ep.len() + 1) * self.latent);
            let mut log_std = Vec::with_capacity(mu.capacity());
            let ks: Vec<usize> = (0..=ep.len()).collect();
            for chunk in ks.chunks(CHUNK) {
                let stacks: Vec<Vec<&[u8]>> = chunk
                    .iter()
                    .map(|&k| ep.observation(k, self.stack))
                    .collect();
                let x = stacks_to_tensor(&stacks, device);
                let (m, s) = encoder.forward(x);
                mu.extend(m.into_data().try_into_vec::<f32>().expect("f32"));
                log_std.extend(s.into_data().try_into_vec::<f32>().expect("f32"));
            }
            self.latents[e] = Latents { mu, log_std };
        }
    }

    fn sample_latent(&self, e: usize, k: usize, rng: &mut Rng, out: &mut Vec<f32>) {
        self.latent_with(e, k, (0..self.latent).map(|_| rng.normal() as f32), out);
    }

    /// z = μ + latent_noise·σ·ε of step `k` of episode `e`, with ε from `eps`.
    fn latent_with(&self, e: usize, k: usize, eps: impl Iterator<Item = f32>, out: &mut Vec<f32>) {
        let d = self.latent;
        let l = &self.latents[e];
        assert!(!l.mu.is_empty(), "episode {e} is not encoded");
        for (i, eps) in (0..d).zip(eps) {
            let (m, s) = (l.mu[k * d + i], l.log_std[k * d + i]);
            out.push(m + self.latent_noise * s.exp() * eps);
        }
    }

    /// `n` transitions drawn uniformly from the replay window (from its
    /// on-policy ones only if asked).
    pub fn sample(&self, n: usize, on_policy_only: bool, rng: &mut Rng) -> Batch {
        if on_policy_only {
            self.sample_from(Some(self.windowed(&self.on_policy)), n, rng)
        } else {
            self.sample_from(None, n, rng)
        }
    }

    /// `n` transitions for the value: the on-policy ones, or with
    /// `value_on_successes` those of the on-policy episodes that reached
    /// the goal (all on-policy ones while none has), in the replay window.
    pub fn sample_value(&self, n: usize, rng: &mut Rng) -> Batch {
        let successes = self.windowed(&self.on_policy_successes);
        let pool = if self.value_on_successes && !successes.is_empty() {
            successes
        } else {
            self.windowed(&self.on_policy)
        };
        self.sample_from(Some(pool), n, rng)
    }

    /// `n` transitions from `pool` (indices into `all`), or from the whole
    /// replay window with `None`.
    fn sample_from(&self, pool: Option<&[usize]>, n: usize, rng: &mut Rng) -> Batch {
        let start = self.window_start();
        let size = pool.map_or(self.all.len() - start, <[usize]>::len);
        assert!(size > 0, "no transitions to sample");
        let d = self.latent;
        let mut b = Batch {
            n,
            z: Vec::with_capacity(n * d),
            z_next: Vec::with_capacity(n * d),
            action: vec![],
            reward: vec![],
            done: vec![],
            constraint: vec![],
            goal: vec![],
            safe: vec![],
            rtg: vec![],
        };
        // One ε per transition when its two latents are paired (reused).
        let mut eps: Vec<f32> = Vec::with_capacity(d);
        for _ in 0..n {
            let j = rng.next_u64() as usize % size;
            let (e, t) = self.all[pool.map_or(start + j, |p| p[j])];
            let ep = &self.episodes[e];
            if self.paired_latents {
                eps.clear();
                eps.extend((0..d).map(|_| rng.normal() as f32));
                self.latent_with(e, t, eps.iter().copied(), &mut b.z);
                self.latent_with(e, t + 1, eps.iter().copied(), &mut b.z_next);
            } else {
                self.sample_latent(e, t, rng, &mut b.z);
                self.sample_latent(e, t + 1, rng, &mut b.z_next);
            }
            b.action.extend_from_slice(&ep.actions[t]);
            b.reward.push(ep.rewards[t]);
            b.done.push(f32::from(u8::from(ep.done[t])));
            b.constraint.push(f32::from(u8::from(ep.constraint[t])));
            b.goal.push(f32::from(u8::from(ep.rewards[t] == 0.0)));
            b.safe.push(self.safe[e][t]);
            b.rtg.push(self.rtg[e][t]);
        }
        b
    }
}

fn col(v: Vec<f32>, device: &Device) -> Tensor<2> {
    let n = v.len();
    Tensor::from_data(TensorData::new(v, [n, 1]), device)
}

fn mat(v: Vec<f32>, cols: usize, device: &Device) -> Tensor<2> {
    let n = v.len() / cols;
    Tensor::from_data(TensorData::new(v, [n, cols]), device)
}

/// Step counts of one model-training phase.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ModelSteps {
    pub dynamics: usize,
    /// Value pre-training on the reward-to-go (offline only in the spec).
    pub value_rtg: usize,
    pub value_td: usize,
    pub safe_set: usize,
    pub constraint: usize,
    pub goal: usize,
}

impl ModelSteps {
    /// Algorithm 1, line 1 (after the VAE): 10k steps each, value 10k + 10k.
    pub const OFFLINE: ModelSteps = ModelSteps {
        dynamics: 10_000,
        value_rtg: 10_000,
        value_td: 10_000,
        safe_set: 10_000,
        constraint: 10_000,
        goal: 10_000,
    };
    /// Each online iteration: dynamics 512, value 2000, the classifiers 512.
    pub const ONLINE: ModelSteps = ModelSteps {
        dynamics: 512,
        value_rtg: 0,
        value_td: 2000,
        safe_set: 512,
        constraint: 512,
        goal: 512,
    };

    /// Every count divided by `by` (at least 1 where it was non-zero): reduced presets.
    pub fn scaled(self, by: usize) -> Self {
        let s = |v: usize| if v == 0 { 0 } else { (v / by.max(1)).max(1) };
        Self {
            dynamics: s(self.dynamics),
            value_rtg: s(self.value_rtg),
            value_td: s(self.value_td),
            safe_set: s(self.safe_set),
            constraint: s(self.constraint),
            goal: s(self.goal),
        }
    }
}

/// How the VAE's training inputs are augmented.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct VaeAugment {
    /// The spec's random resized crop of each input (else the frames as the
    /// planner sees them).
    pub crop: bool,
    /// A crop of its own for each frame of a stack (else one per stack).
    pub per_frame: bool,
    /// The decoder reconstructs the uncropped frames (else the crop itself).
    pub clean_target: bool,
}

impl VaeAugment {
    /// No augmentation.
    pub const NONE: VaeAugment = VaeAugment {
        crop: false,
        per_frame: false,
        clean_target: false,
    };
    /// The authors': each frame cropped on its own, the clean frames reconstructed.
    pub const REFERENCE: VaeAugment = VaeAugment {
        crop: true,
        per_frame: true,
        clean_target: true,
    };
}

/// Trains the VAE for `steps` on random observations of D, each augmented
/// as `augment` says; `log(name, step, loss)` gets every loss.
pub fn train_vae(
    data: &Ls3Data,
    trainer: &mut Ls3Trainer,
    steps: usize,
    batch: usize,
    augment: VaeAugment,
    rng: &mut Rng,
    log: &mut dyn FnMut(&'static str, usize, f32),
) -> Result<(), NonFiniteLoss> {
    let device = trainer.device().clone();
    for step in 0..steps {
        let (input, target) = vae_batch(data, batch, augment, rng, &device);
        log("vae", step, trainer.vae_step_to(input, target)?);
    }
    Ok(())
}

/// One VAE training batch of `batch` random observations of D: (the
/// encoder's input, the decoder's target). Without a crop, or when the crop
/// is its own target, the two are the same tensor.
pub fn vae_batch(
    data: &Ls3Data,
    batch: usize,
    augment: VaeAugment,
    rng: &mut Rng,
    device: &Device,
) -> (Tensor<4>, Tensor<4>) {
    let stacks: Vec<Vec<&[u8]>> = (0..batch).map(|_| data.random_observation(rng)).collect();
    if !augment.crop {
        let x = stacks_to_tensor(&stacks, device);
        return (x.clone(), x);
    }
    let cropped = augmented_batch_with(&stacks, augment.per_frame, rng, device);
    if augment.clean_target {
        (cropped, stacks_to_tensor(&stacks, device))
    } else {
        (cropped.clone(), cropped)
    }
}

/// The offline phase's VAE: `cfg.vae_steps`, then on, [`VAE_CHUNK`] steps
/// at a time up to [`PretrainConfig::vae_step_cap`], while the mean of its
/// last [`VAE_WINDOW`] losses is above `cfg.vae_target_loss` (when set).
pub fn train_vae_for_target(
    cfg: &PretrainConfig,
    data: &Ls3Data,
    trainer: &mut Ls3Trainer,
    rng: &mut Rng,
    log: &mut dyn FnMut(&'static str, usize, f32),
) -> Result<VaeOutcome, NonFiniteLoss> {
    let started = std::time::Instant::now();
    let cap = cfg.vae_step_cap();
    let mut losses = Vec::with_capacity(cfg.vae_steps);
    let (mut trained, mut target_met) = (0, None);
    loop {
        let chunk = if trained < cfg.vae_steps {
            cfg.vae_steps
        } else {
            VAE_CHUNK.min(cap - trained)
        };
        train_vae(
            data,
            trainer,
            chunk,
            cfg.vae_batch,
            cfg.augment(),
            rng,
            &mut |name, step, loss| {
                losses.push(loss);
                log(name, trained + step, loss);
            },
        )?;
        trained += chunk;
        if cfg.vae_target_loss <= 0.0 {
            break;
        }
        let met = f64::from(recent_mean(&losses, VAE_WINDOW)) <= cfg.vae_target_loss;
        target_met = Some(met);
        if met || trained >= cap {
            break;
        }
    }
    Ok(VaeOutcome {
        steps_trained: trained,
        target_met,
        wall_clock_s: started.elapsed().as_secs_f64(),
        final_loss: final_loss(&losses),
    })
}

/// A loss's final value in a report: the mean of its last 10 % (NaN for none).
pub fn final_loss(losses: &[f32]) -> f32 {
    let tail = &losses[losses.len() - (losses.len() / 10).max(1).min(losses.len())..];
    tail.iter().sum::<f32>() / tail.len() as f32
}

/// Trains dynamics, value, safe set, constraint and goal models for the
/// given step counts, each step on its own minibatch of `batch`.
///
/// The models share nothing, so they train on two threads of about equal
/// work: the value function (reward-to-go, then TD) and the goal indicator
/// on one, the dynamics, the safe set and the constraint classifier on the
/// other. Each model draws its minibatches from its own
/// stream, seeded from `rng` in a fixed order, so what is trained is a
/// function of the seed alone; `log` gets every loss as it comes (the two
/// threads' lines interleave, each model's in step order).
pub fn train_models(
    data: &Ls3Data,
    trainer: &mut Ls3Trainer,
    steps: &ModelSteps,
    batch: usize,
    rng: &mut Rng,
    log: &mut dyn FnMut(&'static str, usize, f32),
) -> Result<(), NonFiniteLoss> {
    let device = trainer.device().clone();
    let (d, ad) = (data.latent, trainer.nets.action_dim);
    let [
        mut r_dynamics,
        mut r_rtg,
        mut r_td,
        mut r_safe,
        mut r_constraint,
        mut r_goal,
    ] = std::array::from_fn(|_| Rng::new(rng.next_u64()));
    let l = trainer.learners();
    let cfg = l.cfg;
    let (tx, rx) = std::sync::mpsc::channel::<(&'static str, usize, f32)>();
    let (value, others) = std::thread::scope(|s| {
        let (value, goal) = (l.value, l.goal);
        let (tx_value, tx_others) = (tx.clone(), tx);
        let device_value = device.clone();
        let value_thread = s.spawn(move || -> Result<(), NonFiniteLoss> {
            let device = device_value;
            // Each value member on its own minibatch, drawn in member order.
            let members = value.members();
            for step in 0..steps.value_rtg {
                let batches = (0..members)
                    .map(|_| {
                        let b = data.sample_value(batch, &mut r_rtg);
                        (mat(b.z, d, &device), col(b.rtg, &device))
                    })
                    .collect();
                let loss = value.rtg_step(cfg, batches)?;
                let _ = tx_value.send(("value_rtg", step, loss));
            }
            for step in 0..steps.value_td {
                let batches = (0..members)
                    .map(|_| {
                        let b = data.sample_value(batch, &mut r_td);
                        (
                            mat(b.z, d, &device),
                            col(b.reward, &device),
                            col(b.done, &device),
                            mat(b.z_next, d, &device),
                        )
                    })
                    .collect();
                let loss = value.td_step(cfg, batches)?;
                let _ = tx_value.send(("value_td", step, loss));
            }
            for step in 0..steps.goal {
                let b = data.sample(batch, false, &mut r_goal);
                let loss = goal.step(cfg, mat(b.z_next, d, &device), col(b.goal, &device))?;
                let _ = tx_value.send(("goal", step, loss));
            }
            Ok(())
        });
        let (dynamics, safe_set, constraint) = (l.dynamics, l.safe_set, l.constraint);
        let others_thread = s.spawn(move || -> Result<(), NonFiniteLoss> {
            let members = dynamics.members();
            for step in 0..steps.dynamics {
                let batches = (0..members)
                    .map(|_| {
                        let b = data.sample(batch, false, &mut r_dynamics);
                        (
                            mat(b.z, d, &device),
                            mat(b.action, ad, &device),
                            mat(b.z_next, d, &device),
                        )
                    })
                    .collect();
                let _ = tx_others.send(("dynamics", step, dynamics.step(cfg, batches)?));
            }
            for step in 0..steps.safe_set {
                let b = data.sample(batch, false, &mut r_safe);
                let loss = safe_set.step(
                    cfg,
                    mat(b.z, d, &device),
                    col(b.safe, &device),
                    mat(b.z_next, d, &device),
                )?;
                let _ = tx_others.send(("safe_set", step, loss));
            }
            for step in 0..steps.constraint {
                let b = data.sample(batch, false, &mut r_constraint);
                let loss =
                    constraint.step(cfg, mat(b.z_next, d, &device), col(b.constraint, &device))?;
                let _ = tx_others.send(("constraint", step, loss));
            }
            Ok(())
        });
        // Both senders live in the threads: this ends when both have finished.
        for (name, step, loss) in rx {
            log(name, step, loss);
        }
        (
            value_thread
                .join()
                .expect("the value-training thread panicked"),
            others_thread
                .join()
                .expect("the model-training thread panicked"),
        )
    });
    value.and(others)
}

#[cfg(test)]
mod tests {
    use super::*;
    use safepix_envs::{EnvKind, FRAME_BYTES, PolicyKind, make_env, make_policy};

    #[test]
    fn the_offline_estimate_adds_the_vae_to_the_slower_model_thread() {
        let costs = StepCosts {
            vae: 0.1,
            models: [
                ("value_rtg", 0.001),
                ("value_td", 0.002),
                ("goal", 0.001),
                ("dynamics", 0.004),
                ("safe_set", 0.001),
                ("constraint", 0.001),
            ]
            .into_iter()
            .collect(),
        };
        let (vae, models) = costs.offline_seconds(100, &ModelSteps::OFFLINE);
        assert!((vae - 10.0).abs() < 1e-9);
        // Thread 1: 10k × (4 + 1 + 1) ms = 60 s; thread 0: 10k × 4 ms = 40 s.
        assert!((models - 60.0).abs() < 1e-9, "{models}");
        let every = MODEL_THREADS.concat();
        assert_eq!(every.len(), 6, "each model on one thread");
    }

    fn episode(rewards: &[f32], constraint: &[bool]) -> Ls3Episode {
        let n = rewards.len();
        Ls3Episode {
            frames: (0..=n).map(|k| vec![k as u8; FRAME_BYTES]).collect(),
            actions: vec![vec![0.0, 0.0]; n],
            rewards: rewards.to_vec(),
            done: rewards.iter().map(|r| *r == 0.0).collect(),
            constraint: constraint.to_vec(),
            on_policy: true,
        }
    }

    #[test]
    fn labels_follow_the_spec() {
        // Reaches the goal on its third step.
        let ok = episode(&[-1.0, -1.0, 0.0], &[false; 3]);
        assert!(ok.success() && !ok.violated());
        assert_eq!(ok.safe_set_labels(), vec![1.0; 4]);
        assert_eq!(ok.reward_to_go(), vec![-2.0, -1.0, 0.0, 0.0]);
        // Never reaches it: nothing is in the safe set.
        let bad = episode(&[-1.0, -1.0], &[false, true]);
        assert!(!bad.success() && bad.violated());
        assert_eq!(bad.safe_set_labels(), vec![0.0; 3]);
        assert_eq!(bad.reward_to_go(), vec![-2.0, -1.0, 0.0]);
    }

    #[test]
    fn observations_stack_the_last_frames_repeating_the_first() {
        let ep = episode(&[-1.0, -1.0, -1.0], &[false; 3]);
        let firsts = |k: usize| -> Vec<u8> { ep.observation(k, 3).iter().map(|f| f[0]).collect() };
        assert_eq!(firsts(0), vec![0, 0, 0]);
        assert_eq!(firsts(1), vec![0, 0, 1]);
        assert_eq!(firsts(3), vec![1, 2, 3]);
        assert_eq!(ep.observation(2, 1)[0][0], 2);
    }

    #[test]
    fn batches_carry_the_labels_of_their_transitions() {
        let mut data = Ls3Data::new(1, 4);
        data.push(episode(&[-1.0, 0.0], &[false, false]));
        data.push(Ls3Episode {
            on_policy: false,
            ..episode(&[-1.0], &[true])
        });
        // Latents by hand: μ = observation index, σ ≈ 0.
        for (e, n) in [(0, 3), (1, 2)] {
            data.latents[e] = Latents {
                mu: (0..n).flat_map(|k| vec![k as f32; 4]).collect(),
                log_std: vec![-30.0; n * 4],
            };
        }
        let mut rng = Rng::new(0);
        let b = data.sample(64, false, &mut rng);
        for i in 0..b.n {
            // σ = e⁻³⁰: the sample is μ to within 1e-12.
            let (z, zn) = (b.z[i * 4].round(), b.z_next[i * 4].round());
            assert!(
                (zn - z - 1.0).abs() < 1e-6,
                "z′ is the next observation's latent"
            );
            if b.constraint[i] == 1.0 {
                assert_eq!((b.safe[i], b.rtg[i], b.goal[i]), (0.0, -1.0, 0.0));
            } else if b.goal[i] == 1.0 {
                assert_eq!((z, b.safe[i], b.done[i], b.rtg[i]), (1.0, 1.0, 1.0, 0.0));
            } else {
                assert_eq!((z, b.safe[i], b.rtg[i]), (0.0, 1.0, -1.0));
            }
        }
        // On-policy batches never draw the off-policy episode.
        let b = data.sample(64, true, &mut rng);
        assert!(b.constraint.iter().all(|c| *c == 0.0));
    }

    #[test]
    fn the_time_limit_is_terminal_only_when_asked() {
        for on in [false, true] {
            let mut data = Ls3Data::new(1, 1).with_time_limit_terminal(on);
            data.push(episode(&[-1.0; 3], &[false; 3]));
            data.push(episode(&[-1.0, 0.0], &[false; 2]));
            assert_eq!(
                data.episodes()[0].done,
                vec![false, false, on],
                "time limit"
            );
            assert_eq!(data.episodes()[1].done, vec![false, true], "the goal");
        }
    }

    #[test]
    fn minibatches_come_from_the_newest_transitions_of_the_replay_window() {
        let draws = |capacity: usize| {
            let mut data = Ls3Data::new(1, 1).with_replay_capacity(capacity);
            data.push(Ls3Episode {
                on_policy: false,
                ..episode(&[-1.0; 4], &[false; 4])
            });
            data.push(episode(&[-1.0; 4], &[false; 4]));
            data.push(episode(&[-1.0, 0.0], &[false; 2]));
            for (e, n) in [(0, 5), (1, 5), (2, 3)] {
                data.latents[e] = Latents {
                    mu: vec![e as f32; n],
                    log_std: vec![-30.0; n],
                };
            }
            let mut rng = Rng::new(9);
            let all = data.sample(600, false, &mut rng);
            let value = data.sample_value(600, &mut rng);
            // (episode, reward-to-go) of each draw: the rtg names the step.
            let pairs = |b: &Batch| -> Vec<(i32, i32)> {
                (0..b.n)
                    .map(|i| (b.z[i].round() as i32, b.rtg[i] as i32))
                    .collect()
            };
            (pairs(&all), pairs(&value))
        };
        // The newest 5 of 10: episode 1's steps 1–3 and episode 2's two.
        let (all, value) = draws(5);
        let window = [(1, -3), (1, -2), (1, -1), (2, -1), (2, 0)];
        for p in all.iter().chain(&value) {
            assert!(window.contains(p), "{p:?} is outside the window");
        }
        for p in window {
            assert!(all.contains(&p) && value.contains(&p), "{p:?} never drawn");
        }
        // Without a capacity every transition is drawn, the oldest too.
        let (all, value) = draws(0);
        assert!(all.contains(&(0, -4)) && all.contains(&(1, -4)));
        assert!(value.iter().all(|p| p.0 != 0) && value.contains(&(1, -4)));
    }

    #[test]
    fn the_value_trains_on_successful_episodes_only_when_asked() {
        let with = |only: bool| {
            let mut data = Ls3Data::new(1, 1).with_value_on_successes(only);
            // A failed on-policy episode's rewards are all −1; the
            // successful one's reach 0; the off-policy one is never drawn.
            data.push(episode(&[-1.0; 4], &[false; 4]));
            data.push(episode(&[-1.0, 0.0], &[false; 2]));
            data.push(Ls3Episode {
                on_policy: false,
                ..episode(&[-1.0, 0.0], &[false; 2])
            });
            for (e, n) in [(0, 5), (1, 3), (2, 3)] {
                data.latents[e] = Latents {
                    mu: vec![e as f32; n],
                    log_std: vec![-30.0; n],
                };
            }
            let b = data.sample_value(400, &mut Rng::new(3));
            let drawn = |e: f32| b.z.iter().filter(|z| z.round() == e).count();
            (drawn(0.0), drawn(1.0), drawn(2.0))
        };
        let (failed, succeeded, off) = with(false);
        assert!(
            failed > 200 && succeeded > 50 && off == 0,
            "{failed} {succeeded} {off}"
        );
        assert_eq!(with(true), (0, 400, 0));
        // With no success yet the value keeps the on-policy data.
        let mut data = Ls3Data::new(1, 1).with_value_on_successes(true);
        data.push(episode(&[-1.0; 2], &[false; 2]));
        data.latents[0] = Latents {
            mu: vec![0.0; 3],
            log_std: vec![-30.0; 3],
        };
        assert_eq!(data.sample_value(8, &mut Rng::new(0)).n, 8);
    }

    #[test]
    fn latent_noise_scales_the_encoders_sigma_in_the_samples() {
        // μ = 0, σ = 1 everywhere: a sample's spread is latent_noise.
        let spread = |noise: f64| {
            let mut data = Ls3Data::new(1, 4).with_latent_noise(noise);
            data.push(episode(&[-1.0, -1.0, 0.0], &[false, false, false]));
            data.latents[0] = Latents {
                mu: vec![0.0; 4 * 4],
                log_std: vec![0.0; 4 * 4],
            };
            let b = data.sample(256, false, &mut Rng::new(1));
            let sq = b.z.iter().map(|z| f64::from(z * z)).sum::<f64>();
            (sq / b.z.len() as f64).sqrt()
        };
        let (spec, quarter, mean) = (spread(1.0), spread(0.25), spread(0.0));
        assert!((spec - 1.0).abs() < 0.1, "σ = 1 samples: {spec}");
        assert!((quarter - 0.25).abs() < 0.025, "{quarter}");
        assert_eq!(mean, 0.0, "latent_noise 0 trains on the means");
    }

    #[test]
    fn paired_latents_keep_each_draws_spread_and_take_the_encoders_change() {
        // μ_t = t in every dimension, σ = 1; the rewards (−1, −1, 0) make
        // the reward-to-go of step t equal t − 2, which names the step.
        let rms =
            |v: Vec<f32>| (v.iter().map(|x| f64::from(x * x)).sum::<f64>() / v.len() as f64).sqrt();
        for paired in [false, true] {
            let mut data = Ls3Data::new(1, 4).with_paired_latents(paired);
            data.push(episode(&[-1.0, -1.0, 0.0], &[false, false, false]));
            data.latents[0] = Latents {
                mu: (0..4).flat_map(|t| [t as f32; 4]).collect(),
                log_std: vec![0.0; 4 * 4],
            };
            let b = data.sample(512, false, &mut Rng::new(1));
            let mu = |i: usize| b.rtg[i / 4] + 2.0;
            let spread = rms((0..b.z.len()).map(|i| b.z[i] - mu(i)).collect());
            let spread_next = rms((0..b.z.len()).map(|i| b.z_next[i] - mu(i) - 1.0).collect());
            let change_noise = rms((0..b.z.len()).map(|i| b.z_next[i] - b.z[i] - 1.0).collect());
            assert!((spread - 1.0).abs() < 0.1, "z keeps σ = 1: {spread}");
            assert!(
                (spread_next - 1.0).abs() < 0.1,
                "z′ keeps σ = 1: {spread_next}"
            );
            if paired {
                assert!(
                    change_noise < 1e-5,
                    "one ε: z′ − z = μ′ − μ, off by {change_noise}"
                );
            } else {
                let two_draws = std::f64::consts::SQRT_2;
                assert!(
                    (change_noise - two_draws).abs() < 0.1,
                    "two draws: √2·σ, {change_noise}"
                );
            }
        }
    }

    /// Navigation teacher and constraint episodes, rolled out in process.
    #[test]
    fn a_vae_batch_without_augmentation_is_the_planners_view_of_the_same_draws() {
        let device = Device::flex();
        let data = navigation_data(1);
        let (plain, target) = vae_batch(&data, 4, VaeAugment::NONE, &mut Rng::new(3), &device);
        let mut rng = Rng::new(3);
        let stacks: Vec<Vec<&[u8]>> = (0..4).map(|_| data.random_observation(&mut rng)).collect();
        let read = |t: Tensor<4>| t.into_data().try_to_vec::<f32>().unwrap();
        let clean = read(stacks_to_tensor(&stacks, &device));
        assert_eq!(read(plain), clean);
        assert_eq!(read(target), clean);
        // The spec's crop as its own target (our runs before the fidelity pass).
        let own = VaeAugment {
            crop: true,
            per_frame: false,
            clean_target: false,
        };
        let (cropped, target) = vae_batch(&data, 4, own, &mut Rng::new(3), &device);
        let cropped = read(cropped);
        assert_ne!(cropped, clean);
        assert_eq!(read(target), cropped);
        // The reference's: the crop in, the clean frames out.
        let (input, target) = vae_batch(&data, 4, VaeAugment::REFERENCE, &mut Rng::new(3), &device);
        assert_ne!(read(input), clean);
        assert_eq!(read(target), clean);
    }

    fn navigation_data(episodes: u64) -> Ls3Data {
        let mut data = Ls3Data::new(1, 32);
        for (policy, on_policy) in [(PolicyKind::Teacher, true), (PolicyKind::Constraint, false)] {
            let mut env = make_env(EnvKind::Navigation, policy);
            let mut p = make_policy(EnvKind::Navigation, policy, env.action_space()).unwrap();
            for seed in 0..episodes {
                env.reset(seed);
                p.reset(seed);
                let mut frame = vec![0u8; FRAME_BYTES];
                env.render_into(&mut frame).unwrap();
                let mut ep = Ls3Episode {
                    frames: vec![frame.clone()],
                    actions: vec![],
                    rewards: vec![],
                    done: vec![],
                    constraint: vec![],
                    on_policy,
                };
                let mut a = [0.0f32; 2];
                loop {
                    p.act(env.state(), env.elapsed(), &mut a);
                    let s = env.step(&a).unwrap();
                    env.render_into(&mut frame).unwrap();
                    ep.frames.push(frame.clone());
                    ep.actions.push(a.to_vec());
                    ep.rewards.push(s.reward);
                    ep.done.push(s.terminated);
                    ep.constraint.push(s.info.constraint_violated);
                    if s.terminated || s.truncated {
                        break;
                    }
                }
                data.push(ep);
            }
        }
        data
    }

    #[test]
    fn the_offline_schedule_trains_every_model_on_real_frames() {
        let device = Device::flex();
        device.seed(0);
        let mut data = navigation_data(2);
        let nets = NetsConfig::new()
            .with_ensemble(2)
            .with_dynamics_hidden(32)
            .with_head_hidden(32)
            .with_head_layers(2);
        let mut trainer = Ls3Trainer::new(nets, TrainConfig::new().with_vae_lr(1e-3), &device);
        let mut rng = Rng::new(0);
        let mut losses: std::collections::BTreeMap<&str, Vec<f32>> = Default::default();
        let mut log = |name: &'static str, _step: usize, loss: f32| {
            losses.entry(name).or_default().push(loss);
        };
        train_vae(
            &data,
            &mut trainer,
            6,
            16,
            VaeAugment::REFERENCE,
            &mut rng,
            &mut log,
        )
        .unwrap();
        data.encode(&trainer.encoder(), &device, false);
        let steps = ModelSteps::OFFLINE.scaled(2000);
        train_models(&data, &mut trainer, &steps, 32, &mut rng, &mut log).unwrap();
        for name in [
            "vae",
            "dynamics",
            "value_rtg",
            "value_td",
            "safe_set",
            "constraint",
            "goal",
        ] {
            let l = &losses[name];
            assert_eq!(l.len(), if name == "vae" { 6 } else { 5 }, "{name}");
            assert!(l.iter().all(|v| v.is_finite()), "{name}: {l:?}");
        }
        let vae = &losses["vae"];
        assert!(vae[5] < vae[0], "the VAE learns: {vae:?}");
    }
}

/// The `cpu` preset's VAE learning rate: 2000 steps at the spec's 1e-4 leave
/// the latent blind to the small agent disc (the classifiers stay at their
/// base rates), so the reduced preset trains faster.
pub const CPU_VAE_LR: f64 = 1e-3;

/// The value ensemble of the authors' replication commands (`--val_ensemble`).
pub const REFERENCE_VALUE_ENSEMBLE: usize = 5;

/// The VAE's recent loss, for its target: the mean of this many last steps
/// (one step's loss swings with its batch).
pub const VAE_WINDOW: usize = 100;

/// The steps the VAE trains at a time past `vae_steps` while its recent
/// loss is above `vae_target_loss`.
pub const VAE_CHUNK: usize = 100;

/// The mean of the last `window` of `losses` (all of them if fewer).
pub fn recent_mean(losses: &[f32], window: usize) -> f32 {
    let tail = &losses[losses.len().saturating_sub(window)..];
    tail.iter().sum::<f32>() / tail.len().max(1) as f32
}

/// Everything the offline phase needs, resolved from a preset.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PretrainConfig {
    pub preset: Preset,
    pub seed: u64,
    /// Frames per observation (3 for Reacher).
    pub stack: usize,
    pub action_dim: usize,
    pub vae_steps: usize,
    pub vae_batch: usize,
    /// The spec's 1e-4, except the `cpu` preset (see [`PretrainConfig::new`]).
    #[serde(default = "spec_vae_lr")]
    pub vae_lr: f64,
    pub model_batch: usize,
    pub safe_set_gamma: f64,
    /// `false` = the BC SS ablation: the safe set regresses its labels only.
    #[serde(default = "recursive_default")]
    pub recursive_safe_set: bool,
    /// The VAE loss (mean of its last [`VAE_WINDOW`] steps) the offline
    /// phase must reach before the models train on its latents: while it is
    /// above, the VAE trains on, [`VAE_CHUNK`] steps at a time, up to
    /// `vae_max_steps`. 0 = none: exactly `vae_steps`.
    #[serde(default)]
    pub vae_target_loss: f64,
    /// The cap on the VAE's steps when it trains past `vae_steps` for
    /// `vae_target_loss` (0 = `vae_steps`).
    #[serde(default)]
    pub vae_max_steps: usize,
    /// The scale of the encoder's σ in the latents the models train on and
    /// the planner starts from: z = μ + latent_noise·σ·ε. 1 = the spec's
    /// sample; 0 = the encoder's mean. A VAE trained far fewer steps than
    /// the spec's leaves a σ as large as what it encodes (Reacher at the
    /// `cpu` preset: σ 0.31 against a 0.38 spread of μ over a
    /// demonstration), so the models would learn from noise.
    #[serde(default = "spec_latent_noise")]
    pub latent_noise: f64,
    /// `true`: a transition's z_t and z_{t+1} are drawn with one ε, so
    /// z_{t+1} − z_t is the encoder's change (μ_{t+1} − μ_t, plus the
    /// change of σ) instead of two independent draws' difference. Each
    /// latent's spread is the spec's, so the classifiers see the same
    /// noise; the dynamics no longer learn a target whose sampling noise
    /// (√2·σ a dimension) dwarfs what an action does in a few steps
    /// (Reacher: the actions move the predicted latent by 0.12 of its
    /// change over 3 steps). On Reacher it fits the dynamics far better
    /// (NLL −2.66 against −0.33) but its plans cut towards the obstacle
    /// (RESULTS.md, LS³ Reacher), so `false` (the default): the spec's
    /// fresh sample each time.
    #[serde(default)]
    pub paired_latents: bool,
    /// `true`: the online iterations' value updates train on the on-policy
    /// transitions of episodes that reached the goal only, the data the
    /// safe set is built from, instead of the spec's every on-policy
    /// transition (offline the on-policy data are the demonstrations
    /// either way, so an offline phase is reused across it). The planner's
    /// terminal state must lie in the safe set,
    /// so the value it reads is that of a state on a known way to the
    /// goal. With the spec's data the failed online episodes (every reward
    /// −1, the time limit not terminal) pull the states they share with
    /// the demonstrations towards −1/(1 − γ) = −100 until the value has no
    /// slope left along the route (RESULTS.md, LS³ Reacher).
    #[serde(default)]
    pub value_on_successes: bool,
    /// τ of the online iterations' value TD loss: 0.5 (the default) the
    /// spec's SmoothL1; above 0.5 an upper expectile of the targets, so a
    /// state that both the demonstrations and failed online episodes pass
    /// through keeps the value of the way that reached the goal, while a
    /// state only failures reach keeps theirs. Offline the on-policy data
    /// are the demonstrations alone, so the offline phase uses the spec's
    /// loss either way (and is reused across it).
    #[serde(default = "spec_value_expectile")]
    pub value_expectile: f64,
    /// `false`: the VAE trains on the frames as they are, without the
    /// spec's random resized crop (an ablation of the augmentation: the
    /// crop moves every object by up to a tenth of the frame, which a short
    /// VAE must learn to see through before it reads positions).
    #[serde(default = "spec_vae_augment")]
    pub vae_augment: bool,
    /// With the crop, each frame of a stack (Reacher's three) gets a crop
    /// of its own, as the reference draws them; `false` (a config without
    /// the key: our runs before the fidelity pass) one crop per stack.
    #[serde(default)]
    pub vae_crop_per_frame: bool,
    /// With the crop, the decoder reconstructs the uncropped frames, as the
    /// reference trains it, so the latent need not encode where the crop
    /// was; `false` (a config without the key) reconstructs the crop.
    #[serde(default)]
    pub vae_clean_target: bool,
    /// How the VAE's KL is reduced: `mean_over_entries` the reference's
    /// (over batch × latent entries); `sum_over_latent` (a config without
    /// the key) sums over the 32 dimensions, an effective β 32× theirs.
    #[serde(default = "old_kl_reduction")]
    pub vae_kl: KlReduction,
    /// Every episode's last transition is terminal in the value target
    /// (`done` = 1 at the time limit, as the reference labels it), so a
    /// failed episode does not bootstrap through its end and V stays above
    /// −(1 − γ^T)/(1 − γ); `false` (a config without the key) marks the
    /// goal only.
    #[serde(default)]
    pub time_limit_terminal: bool,
    /// The online iterations' minibatches come from the newest this many
    /// transitions of D, a FIFO replay buffer as the reference's (25 000 on
    /// Reacher, where the offline data are 12 000, so the offline phase is
    /// the same either way); 0 (a config without the key) = all of D.
    #[serde(default)]
    pub replay_capacity: usize,
    /// Value networks the planner averages, each trained on its own
    /// minibatches: 5 the reference's (`--val_ensemble`); 1 (a config
    /// without the key) one network.
    #[serde(default = "one")]
    pub value_ensemble: usize,
    /// Offline step counts of dynamics, value (reward-to-go, TD), safe set, constraint, goal.
    pub steps: [usize; 6],
    /// The same for each online iteration.
    pub online_steps: [usize; 6],
}

fn recursive_default() -> bool {
    true
}

fn spec_vae_lr() -> f64 {
    1e-4
}

fn spec_value_expectile() -> f64 {
    0.5
}

fn spec_latent_noise() -> f64 {
    1.0
}

fn spec_vae_augment() -> bool {
    true
}

fn one() -> usize {
    1
}

fn old_kl_reduction() -> KlReduction {
    KlReduction::SumOverLatent
}

fn step_array(s: ModelSteps) -> [usize; 6] {
    [
        s.dynamics,
        s.value_rtg,
        s.value_td,
        s.safe_set,
        s.constraint,
        s.goal,
    ]
}

fn model_steps(
    [dynamics, value_rtg, value_td, safe_set, constraint, goal]: [usize; 6],
) -> ModelSteps {
    ModelSteps {
        dynamics,
        value_rtg,
        value_td,
        safe_set,
        constraint,
        goal,
    }
}

impl PretrainConfig {
    /// `cpu`: the spec's networks, 1/50 of its VAE steps at batch 64 (at a
    /// higher learning rate), and the spec's model steps offline and online
    /// (MLP updates are cheap: minutes here; with 1/4 or 1/2 of them the value
    /// function led the planner to the goal in 0–2 of 12 episodes, see
    /// RESULTS.md); `smoke`: a handful of steps.
    pub fn new(
        preset: Preset,
        seed: u64,
        stack: usize,
        action_dim: usize,
        safe_set_gamma: f64,
    ) -> Self {
        let (vae_steps, vae_batch, vae_lr, model_batch, divide) = match preset {
            Preset::Smoke => (4, 8, 1e-4, 16, 2500),
            Preset::Cpu => (2000, 64, CPU_VAE_LR, 256, 1),
            Preset::Paper => (100_000, 256, 1e-4, 256, 1),
        };
        Self {
            preset,
            seed,
            stack,
            action_dim,
            vae_steps,
            vae_batch,
            vae_lr,
            model_batch,
            safe_set_gamma,
            recursive_safe_set: true,
            vae_target_loss: 0.0,
            vae_max_steps: 0,
            latent_noise: 1.0,
            paired_latents: false,
            value_on_successes: false,
            value_expectile: spec_value_expectile(),
            vae_augment: true,
            vae_crop_per_frame: true,
            vae_clean_target: true,
            vae_kl: KlReduction::MeanOverEntries,
            time_limit_terminal: true,
            replay_capacity: 0,
            value_ensemble: REFERENCE_VALUE_ENSEMBLE,
            steps: step_array(ModelSteps::OFFLINE.scaled(divide)),
            online_steps: step_array(ModelSteps::ONLINE.scaled(divide)),
        }
    }

    pub fn nets(&self) -> NetsConfig {
        self.preset
            .nets(self.stack, self.action_dim)
            .with_value_members(self.value_ensemble)
    }

    /// The VAE's input augmentation.
    pub fn augment(&self) -> VaeAugment {
        VaeAugment {
            crop: self.vae_augment,
            per_frame: self.vae_crop_per_frame,
            clean_target: self.vae_clean_target,
        }
    }

    /// The spec's model step counts divided by `d`, offline and online.
    pub fn set_model_steps_divisor(&mut self, d: usize) {
        self.steps = step_array(ModelSteps::OFFLINE.scaled(d));
        self.online_steps = step_array(ModelSteps::ONLINE.scaled(d));
    }

    pub fn model_steps(&self) -> ModelSteps {
        model_steps(self.steps)
    }

    /// The most steps the VAE may train: `vae_steps`, or `vae_max_steps`
    /// where a target loss can extend it.
    pub fn vae_step_cap(&self) -> usize {
        if self.vae_target_loss > 0.0 {
            self.vae_max_steps.max(self.vae_steps)
        } else {
            self.vae_steps
        }
    }

    pub fn online_model_steps(&self) -> ModelSteps {
        model_steps(self.online_steps)
    }
}

/// What the offline phase did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct PretrainReport {
    pub episodes: usize,
    pub transitions: usize,
    pub demo_episodes: usize,
    /// Mean of the last 10 % of each loss.
    pub final_losses: std::collections::BTreeMap<String, f32>,
    pub policy_bytes: usize,
    pub policy_layout_hash: String,
    pub wall_clock_s: f64,
    /// The VAE's steps: `vae_steps`, or more where it trained on for its target.
    pub vae_steps_trained: usize,
    /// Whether the VAE reached `vae_target_loss` (absent: no target).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub vae_target_met: Option<bool>,
    /// Of which the VAE's steps, and the other models' (after encoding D).
    pub vae_wall_clock_s: f64,
    pub models_wall_clock_s: f64,
}

/// Which models [`train_models`] trains on each of its two threads, in order
/// (kept in step with it by hand; the offline ETA attributes its probe's
/// timings by it).
pub const MODEL_THREADS: [&[&str]; 2] = [
    &["value_rtg", "value_td", "goal"],
    &["dynamics", "safe_set", "constraint"],
];

/// Wall-clock seconds per step of the VAE and of each latent-space model
/// (the models measured while both threads run, as they will).
#[derive(Debug, Clone, Default)]
pub struct StepCosts {
    pub vae: f64,
    pub models: BTreeMap<&'static str, f64>,
}

impl StepCosts {
    /// The offline phase's expected seconds: `vae_steps` of the VAE, then
    /// the models, their two threads side by side.
    pub fn offline_seconds(&self, vae_steps: usize, steps: &ModelSteps) -> (f64, f64) {
        let count = |m: &str| match m {
            "dynamics" => steps.dynamics,
            "value_rtg" => steps.value_rtg,
            "value_td" => steps.value_td,
            "safe_set" => steps.safe_set,
            "constraint" => steps.constraint,
            _ => steps.goal,
        };
        let models = MODEL_THREADS
            .iter()
            .map(|thread| {
                thread
                    .iter()
                    .map(|m| count(m) as f64 * self.models.get(m).copied().unwrap_or(0.0))
                    .sum::<f64>()
            })
            .fold(0.0, f64::max);
        (vae_steps as f64 * self.vae, models)
    }
}

/// Measures [`StepCosts`] before the offline phase, on a throwaway trainer
/// of the same networks and a few episodes of the data: `probe` VAE steps
/// (none without `probe_vae`: a phase whose VAE is already trained) and
/// `probe` steps of each model after one warm-up step each. Uses its own
/// RNG streams; the phase itself reseeds burn's RNG, so what it trains is
/// the same with or without the probe.
pub fn probe_step_costs(
    cfg: &PretrainConfig,
    datasets: &[(Vec<RecordedEpisode>, bool)],
    device: &Device,
    probe: usize,
    probe_vae: bool,
) -> anyhow::Result<StepCosts> {
    let nets = cfg.nets();
    let mut data = Ls3Data::new(cfg.stack, nets.latent)
        .with_latent_noise(cfg.latent_noise)
        .with_paired_latents(cfg.paired_latents)
        .with_time_limit_terminal(cfg.time_limit_terminal);
    for (episodes, on_policy) in datasets {
        for ep in episodes.iter().take(4) {
            data.push(Ls3Episode::from_recorded(ep, *on_policy));
        }
    }
    let mut trainer = Ls3Trainer::new(nets, TrainConfig::new(), device);
    let mut rng = Rng::new(cfg.seed ^ 0x9e37_79b9_7f4a_7c15);
    let mut costs = StepCosts::default();
    let mut vae_times = vec![];
    let mut at = std::time::Instant::now();
    if probe_vae {
        train_vae(
            &data,
            &mut trainer,
            probe + 1,
            cfg.vae_batch,
            cfg.augment(),
            &mut rng,
            &mut |_, step, _| {
                if step > 0 {
                    vae_times.push(at.elapsed().as_secs_f64());
                }
                at = std::time::Instant::now();
            },
        )?;
    }
    costs.vae = vae_times.iter().sum::<f64>() / vae_times.len().max(1) as f64;
    data.encode(&trainer.encoder(), device, true);
    let each = probe + 1;
    let steps = ModelSteps {
        dynamics: each,
        value_rtg: each,
        value_td: each,
        safe_set: each,
        constraint: each,
        goal: each,
    };
    // Per thread, the time between a model's log lines is one step of it.
    let started = std::time::Instant::now();
    let mut last: BTreeMap<usize, f64> = BTreeMap::new();
    let mut spent: BTreeMap<&'static str, Vec<f64>> = BTreeMap::new();
    train_models(
        &data,
        &mut trainer,
        &steps,
        cfg.model_batch,
        &mut rng,
        &mut |m, step, _| {
            let now = started.elapsed().as_secs_f64();
            let thread = MODEL_THREADS
                .iter()
                .position(|t| t.contains(&m))
                .unwrap_or(0);
            let before = last.insert(thread, now).unwrap_or(0.0);
            if step > 0 {
                spent.entry(m).or_default().push(now - before);
            }
        },
    )?;
    costs.models = spent
        .into_iter()
        .map(|(m, v)| (m, v.iter().sum::<f64>() / v.len().max(1) as f64))
        .collect();
    Ok(costs)
}

/// What the VAE part of an offline phase did.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct VaeOutcome {
    pub steps_trained: usize,
    /// Whether it reached `vae_target_loss` (absent: no target).
    pub target_met: Option<bool>,
    pub wall_clock_s: f64,
    /// The mean of its last 10 % of losses (as [`PretrainReport::final_losses`]).
    pub final_loss: f32,
}

/// Where an offline phase starts.
#[derive(Debug, Clone, Copy)]
pub enum OfflineStart<'a> {
    /// Every network fresh from the seed: the VAE trains first.
    Fresh,
    /// Every network from this snapshot, the VAE not trained again (it is
    /// frozen after the offline phase anyway): the cheap way to retrain the
    /// models on a VAE that took long to train (`--init-from`).
    InitFrom(&'a [u8]),
    /// The VAE of an earlier, stopped phase of the same settings (the
    /// snapshot `after_vae` got, and what its VAE did): the models train as
    /// in a fresh phase, on the same stream of minibatches.
    TrainedVae(&'a [u8], &'a VaeOutcome),
    /// The encoder of another phase's snapshot (what its VAE did): every
    /// model fresh from the seed, as in a fresh phase, and trained with this
    /// phase's settings. An ablation of the models (BC SS) on the VAE of
    /// the same seed's LS³ run (`--vae-from`) differs from it in them only.
    /// The source's value-ensemble size says its snapshot's layout.
    EncoderFrom(&'a [u8], usize, &'a VaeOutcome),
}

/// The seed stream of the models' minibatches, apart from the VAE's so that
/// it does not depend on how many steps the VAE took.
const MODELS_STREAM: u64 = 0x6d6f_6465_6c73;

/// Algorithm 1, line 1: trains the VAE on D, encodes D, trains dynamics,
/// value, safe set, constraint and goal models. `log` receives every loss;
/// `after_vae` the policy snapshot (its encoder trained, the models still
/// fresh) and the VAE's outcome once the VAE has trained, so a stopped phase
/// can start again from there; returns the report and the serialized
/// [`safepix_models::ls3::nets::Ls3Policy`].
pub fn pretrain(
    cfg: &PretrainConfig,
    datasets: &[(Vec<RecordedEpisode>, bool)],
    start: OfflineStart<'_>,
    device: &Device,
    log: &mut dyn FnMut(&'static str, usize, f32),
    after_vae: &mut dyn FnMut(&[u8], &VaeOutcome) -> anyhow::Result<()>,
) -> anyhow::Result<(PretrainReport, Vec<u8>)> {
    let started = std::time::Instant::now();
    device.seed(cfg.seed);
    let mut rng = Rng::new(cfg.seed);
    let nets = cfg.nets();
    let mut data = Ls3Data::new(cfg.stack, nets.latent)
        .with_latent_noise(cfg.latent_noise)
        .with_paired_latents(cfg.paired_latents)
        .with_time_limit_terminal(cfg.time_limit_terminal);
    let mut demos = 0;
    for (episodes, on_policy) in datasets {
        for ep in episodes {
            data.push(Ls3Episode::from_recorded(ep, *on_policy));
            demos += usize::from(*on_policy);
        }
    }
    let train_cfg = TrainConfig::new()
        .with_vae_lr(cfg.vae_lr)
        .with_kl_reduction(cfg.vae_kl)
        .with_safe_set_gamma(cfg.safe_set_gamma)
        .with_recursive_safe_set(cfg.recursive_safe_set);
    let mut trainer = Ls3Trainer::new(nets.clone(), train_cfg, device);
    let mut history: std::collections::BTreeMap<&'static str, Vec<f32>> = Default::default();
    let mut record = |name: &'static str, step: usize, loss: f32| {
        history.entry(name).or_default().push(loss);
        log(name, step, loss);
    };
    let vae = match start {
        OfflineStart::Fresh => {
            let vae = train_vae_for_target(cfg, &data, &mut trainer, &mut rng, &mut record)?;
            after_vae(&safepix_models::save_module(&trainer.policy()), &vae)?;
            Some(vae)
        }
        OfflineStart::InitFrom(bytes) => {
            trainer.load_policy(bytes)?;
            None
        }
        OfflineStart::TrainedVae(bytes, vae) => {
            trainer.load_policy(bytes)?;
            Some(vae.clone())
        }
        OfflineStart::EncoderFrom(bytes, source_values, vae) => {
            let layout = nets.clone().with_value_members(source_values);
            let source = safepix_models::load_module(layout.policy(device), bytes, device)?;
            let mut fresh = trainer.policy();
            fresh.encoder = source.encoder;
            trainer.load_policy(&safepix_models::save_module(&fresh))?;
            Some(vae.clone())
        }
    };
    data.encode(&trainer.encoder(), device, true);
    let models_started = std::time::Instant::now();
    let mut models_rng = Rng::new(safepix_envs::rng::derive_seed(cfg.seed, &[MODELS_STREAM]));
    train_models(
        &data,
        &mut trainer,
        &cfg.model_steps(),
        cfg.model_batch,
        &mut models_rng,
        &mut record,
    )?;
    let models_wall_clock_s = models_started.elapsed().as_secs_f64();
    let policy = trainer.policy();
    let bytes = safepix_models::save_module(&policy);
    let mut final_losses: BTreeMap<String, f32> = history
        .into_iter()
        .map(|(k, v)| (k.to_owned(), final_loss(&v)))
        .collect();
    if let Some(vae) = vae.as_ref().filter(|v| v.steps_trained > 0) {
        final_losses.insert("vae".into(), vae.final_loss);
    }
    let report = PretrainReport {
        episodes: data.episodes().len(),
        transitions: data.transitions(),
        demo_episodes: demos,
        final_losses,
        policy_bytes: bytes.len(),
        policy_layout_hash: format!(
            "{:016x}",
            safepix_models::ls3::nets::policy_layout_hash(&nets, device)
        ),
        wall_clock_s: started.elapsed().as_secs_f64(),
        vae_steps_trained: vae.as_ref().map_or(0, |v| v.steps_trained),
        vae_target_met: vae.as_ref().and_then(|v| v.target_met),
        vae_wall_clock_s: vae.as_ref().map_or(0.0, |v| v.wall_clock_s),
        models_wall_clock_s,
    };
    Ok((report, bytes))
}
