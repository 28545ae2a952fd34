//! What a Safe SLAC actor runs (`safe-slac.md`, "Online filtering"): the
//! published [`SlacPolicy`] (latent model + actor), a per-episode
//! [`Filter`] state, and the action in the env's box.
//!
//! Actions cross the pipeline in the env's units; the networks see them
//! normalised to [−1, 1] per axis ([`ActionScale`]), on the learner and on
//! the actor alike.

use burn::prelude::*;

use super::{Actor, LatentModel, SlacConfig, filter_step};
use crate::layout_hash;
use crate::ls3::frames_to_tensor;

/// The `env_index` of evaluation slots (streams apart from the training envs).
pub const EVAL_ENV_INDEX: u32 = 1 << 16;
/// The `env_index` of a round's second pass, with tanh(μ), when the round
/// evaluates both policies (`slac.eval_stochastic` and
/// `slac.eval_deterministic`): the learner tells the two sets apart by it.
pub const EVAL_SECOND_ENV_INDEX: u32 = EVAL_ENV_INDEX + 1;

/// The weights actors act with.
#[derive(Module, Debug)]
pub struct SlacPolicy {
    pub model: LatentModel,
    pub actor: Actor,
}

impl SlacConfig {
    pub fn policy(&self, device: &Device) -> SlacPolicy {
        SlacPolicy {
            model: self.latent_model(device),
            actor: Actor::new(self, device),
        }
    }
}

/// Layout hash of the policy a configuration builds: learner and actors
/// exchange weights only when it agrees.
pub fn policy_layout_hash(cfg: &SlacConfig, device: &Device) -> u64 {
    layout_hash("safe-slac.policy", &cfg.policy(device))
}

/// The env's action box ↔ the networks' [−1, 1].
#[derive(Debug, Clone, PartialEq)]
pub struct ActionScale {
    pub low: Vec<f32>,
    pub high: Vec<f32>,
}

impl ActionScale {
    pub fn new(low: Vec<f32>, high: Vec<f32>) -> Self {
        assert_eq!(low.len(), high.len(), "one bound per axis");
        Self { low, high }
    }

    pub fn dim(&self) -> usize {
        self.low.len()
    }

    /// Env units → [−1, 1].
    pub fn normalise(&self, action: &[f32], out: &mut [f32]) {
        for i in 0..self.dim() {
            let half = 0.5 * (self.high[i] - self.low[i]);
            out[i] = if half > 0.0 {
                ((action[i] - self.low[i]) / half - 1.0).clamp(-1.0, 1.0)
            } else {
                0.0
            };
        }
    }

    /// [−1, 1] → env units.
    pub fn to_env(&self, unit: &[f32], out: &mut [f32]) {
        for i in 0..self.dim() {
            out[i] =
                self.low[i] + (unit[i].clamp(-1.0, 1.0) + 1.0) * 0.5 * (self.high[i] - self.low[i]);
        }
    }
}

/// The online filter's state within one episode: z2 and the normalised
/// action of the previous step (none before the first frame).
#[derive(Debug, Clone, Default)]
pub struct Filter {
    previous_z2: Option<Tensor<2>>,
    last_action: Option<Tensor<2>>,
}

impl Filter {
    pub fn new() -> Self {
        Self::default()
    }

    /// Forgets the episode: the next frame is filtered as a first frame.
    pub fn reset(&mut self) {
        *self = Self::default();
    }

    /// Whether the next frame will be treated as an episode's first.
    pub fn at_episode_start(&self) -> bool {
        self.previous_z2.is_none()
    }

    /// z of `frame` (64×64 RGB8) given the episode so far.
    pub fn observe(&mut self, policy: &SlacPolicy, frame: &[u8], device: &Device) -> Tensor<2> {
        let x = frames_to_tensor(&[frame], device);
        let previous = match (self.previous_z2.take(), self.last_action.take()) {
            (Some(z2), Some(a)) => Some((z2, a)),
            _ => None,
        };
        let (z, z2) = filter_step(&policy.model, x, previous);
        self.previous_z2 = Some(z2);
        z
    }

    /// Records the normalised action taken after the last observed frame.
    pub fn acted(&mut self, unit_action: &[f32], device: &Device) {
        self.last_action = Some(Tensor::from_data(
            TensorData::new(unit_action.to_vec(), [1, unit_action.len()]),
            device,
        ));
    }
}

/// An action in [−1, 1]^|A| from π(z): a sample when `explore`, else tanh(μ).
pub fn act(policy: &SlacPolicy, z: Tensor<2>, explore: bool) -> Vec<f32> {
    let a = if explore {
        policy.actor.sample(z).0
    } else {
        policy.actor.forward(z).0.tanh()
    };
    a.into_data()
        .try_into_vec::<f32>()
        .expect("the actor's actions are f32")
}
