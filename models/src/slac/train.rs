//! The Safe SLAC update steps (`safe-slac.md`, "Latent variable model",
//! "Actor and critics"), one function each, and the two tools they need that
//! burn does not give: global gradient-norm clipping and Polyak averaging.
//!
//! [`SlacTrainer`] owns the latent model, actor, twin critics, safety critic,
//! their targets, the entropy temperature α and one Adam per network, on an
//! autodiff device. A step with a non-finite loss is refused and changes
//! nothing.

use burn::module::{ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::optim::{GradientsParams, ModuleOptimizer};
use burn::prelude::*;

use super::acting::SlacPolicy;
use super::{
    Actor, Critic, LatentModel, SlacConfig, gaussian_nll_sum, latent_loss, tanh_gaussian_log_prob,
};
use crate::ls3::train::NonFiniteLoss;

/// Learning rates and the SAC constants; the defaults are the spec's.
#[derive(Config, Debug, PartialEq)]
pub struct SlacTrainConfig {
    #[config(default = 1e-4)]
    pub latent_lr: f64,
    #[config(default = 2e-4)]
    pub sac_lr: f64,
    #[config(default = 2e-4)]
    pub alpha_lr: f64,
    #[config(default = 4e-3)]
    pub initial_alpha: f64,
    #[config(default = 0.99)]
    pub gamma: f64,
    #[config(default = 0.995)]
    pub gamma_cost: f64,
    #[config(default = 0.005)]
    pub tau: f64,
    #[config(default = 40.0)]
    pub clip: f64,
    #[config(default = 80.0)]
    pub actor_clip: f64,
    /// Cost budget d and agent steps T (the safety critic's initial bias).
    #[config(default = 25.0)]
    pub budget: f64,
    #[config(default = 500)]
    pub horizon: usize,
    /// The safety critic's output passes LeakyReLU(0.01) (the reference's;
    /// `slac.safety_output_leaky`).
    #[config(default = true)]
    pub safety_output_leaky: bool,
    /// The decoder's last layer is followed by LeakyReLU(0.2) too (the
    /// reference's; `slac.decoder_output_leaky`).
    #[config(default = true)]
    pub decoder_output_leaky: bool,
    /// The reference's order: step the critics, then the safety critic,
    /// then compute the actor's loss on the updated critics
    /// (`slac.actor_after_critics`); else every loss from the critics before
    /// the step.
    #[config(default = true)]
    pub actor_after_critics: bool,
    /// The critics' squared errors carry a factor ½ (the reference's do not;
    /// `slac.critic_loss_half`).
    #[config(default = false)]
    pub critic_loss_half: bool,
    /// Adam's ε (PyTorch's default 1e-8, the reference's; burn's is 1e-5;
    /// `slac.adam_eps`).
    #[config(default = 1e-8)]
    pub adam_eps: f64,
}

/// Negative slope of the safety critic's output activation (the reference's).
pub const SAFETY_OUTPUT_SLOPE: f64 = 0.01;

/// The global L2 norm of `module`'s gradients; when it exceeds `max_norm`
/// every gradient is scaled by `max_norm / norm`. Returns the norm before.
pub fn clip_global_norm<M: Module>(module: &M, grads: &mut GradientsParams, max_norm: f64) -> f64 {
    struct Sum<'a> {
        grads: &'a GradientsParams,
        total: Option<Tensor<1>>,
    }
    impl ModuleVisitor for Sum<'_> {
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
            if let Some(g) = self.grads.get::<D>(p.id) {
                let sq = g.powf_scalar(2.0).sum();
                self.total = Some(match self.total.take() {
                    Some(t) => t + sq,
                    None => sq,
                });
            }
        }
    }
    struct Scale<'a> {
        grads: &'a mut GradientsParams,
        factor: f64,
    }
    impl ModuleVisitor for Scale<'_> {
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
            if let Some(g) = self.grads.remove::<D>(p.id) {
                self.grads.register::<D>(p.id, g.mul_scalar(self.factor));
            }
        }
    }
    let mut sum = Sum { grads, total: None };
    module.visit(&mut sum);
    let norm = sum
        .total
        .map_or(0.0, |t| f64::from(t.into_scalar::<f32>()).sqrt());
    if norm > max_norm && norm.is_finite() {
        module.visit(&mut Scale {
            grads,
            factor: max_norm / norm,
        });
    }
    norm
}

/// target ← (1 − τ)·target + τ·online, parameter by parameter (both modules
/// of the same layout, visited in the same order).
pub fn polyak<M: Module>(target: M, online: &M, tau: f64) -> M {
    struct Collect(Vec<(ParamId, Tensor<1>)>);
    impl ModuleVisitor for Collect {
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
            let t = p.val().detach();
            let n = t.shape().num_elements();
            self.0.push((p.id, t.reshape([n])));
        }
    }
    struct Blend {
        online: std::vec::IntoIter<(ParamId, Tensor<1>)>,
        tau: f64,
    }
    impl ModuleMapper for Blend {
        fn map_float<const D: usize>(&mut self, p: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let (_, o) = self.online.next().expect("same layout");
            let tau = self.tau;
            p.map(|t| {
                let shape = t.shape();
                let o: Tensor<D> = o.reshape(shape);
                (t.detach() * (1.0 - tau) + o * tau).detach()
            })
        }
    }
    let mut c = Collect(Vec::new());
    online.visit(&mut c);
    target.map(&mut Blend {
        online: c.0.into_iter(),
        tau,
    })
}

/// α as a module (one parameter, log α) so Adam can train it.
#[derive(Module, Debug)]
pub struct Temperature {
    pub log_alpha: Param<Tensor<1>>,
}

impl Temperature {
    pub fn new(alpha: f64, device: &Device) -> Self {
        Self {
            log_alpha: Param::from_tensor(Tensor::from_data(
                TensorData::new(vec![alpha.ln() as f32], [1]),
                device,
            )),
        }
    }

    pub fn alpha(&self) -> f64 {
        f64::from(self.log_alpha.val().exp().into_scalar::<f32>())
    }
}

/// A batch of windows: frames `[b, T+1, 3, 64, 64]` in [0, 1], actions
/// `[b, T, |A|]`, rewards and costs `[b, T]` (costs summed over the repeat).
#[derive(Debug, Clone)]
pub struct Windows {
    pub frames: Tensor<5>,
    pub actions: Tensor<3>,
    pub rewards: Tensor<2>,
    pub costs: Tensor<2>,
}

impl Windows {
    /// From a replay batch: `frames` are `batch × (t + 1)` 64×64 RGB8 frames
    /// (HWC, as rendered, window by window), `actions` `batch × t × dim`
    /// (normalised), `rewards` and `costs` `batch × t`.
    pub fn from_replay(
        frames: &[u8],
        actions: &[f32],
        rewards: &[f32],
        costs: &[f32],
        batch: usize,
        device: &Device,
    ) -> Self {
        const PIXELS: usize = 64 * 64;
        let t = rewards.len() / batch.max(1);
        let dim = actions.len() / (batch * t).max(1);
        assert_eq!(
            frames.len(),
            batch * (t + 1) * PIXELS * 3,
            "frames of the batch"
        );
        let mut x = Vec::with_capacity(frames.len());
        for f in frames.chunks_exact(PIXELS * 3) {
            for c in 0..3 {
                x.extend((0..PIXELS).map(|p| f32::from(f[p * 3 + c]) / 255.0));
            }
        }
        Self {
            frames: Tensor::from_data(TensorData::new(x, [batch, t + 1, 3, 64, 64]), device),
            actions: Tensor::from_data(TensorData::new(actions.to_vec(), [batch, t, dim]), device),
            rewards: Tensor::from_data(TensorData::new(rewards.to_vec(), [batch, t]), device),
            costs: Tensor::from_data(TensorData::new(costs.to_vec(), [batch, t]), device),
        }
    }
}

/// Weights that must not be published: `values` entries of `parameter` are
/// NaN or infinite.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NonFiniteWeights {
    pub parameter: String,
    pub values: usize,
}

impl std::fmt::Display for NonFiniteWeights {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "refusing to publish weights: {} value(s) of parameter `{}` are not finite",
            self.values, self.parameter
        )
    }
}

impl std::error::Error for NonFiniteWeights {}

/// Everything a checkpoint holds of the networks: the policy actors use,
/// the critics, their targets and α.
#[derive(Module, Debug)]
pub struct SlacNetworks {
    pub policy: SlacPolicy,
    pub q1: Critic,
    pub q2: Critic,
    pub safety: Critic,
    pub q1_target: Critic,
    pub q2_target: Critic,
    pub safety_target: Critic,
    pub temperature: Temperature,
}

/// Losses of one SAC step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SacLosses {
    pub critic: f32,
    pub safety: f32,
    pub actor: f32,
    pub alpha: f64,
    pub entropy: f32,
}

/// Every Safe SLAC network with its optimizer and targets.
pub struct SlacTrainer {
    pub cfg: SlacConfig,
    pub train: SlacTrainConfig,
    pub model: LatentModel,
    pub actor: Actor,
    pub q1: Critic,
    pub q2: Critic,
    pub safety: Critic,
    q1_target: Critic,
    q2_target: Critic,
    safety_target: Critic,
    pub temperature: Temperature,
    /// The autodiff device everything lives on.
    device: Device,
    model_optim: ModuleOptimizer,
    actor_optim: ModuleOptimizer,
    critic_optim: ModuleOptimizer,
    safety_optim: ModuleOptimizer,
    alpha_optim: ModuleOptimizer,
}

impl std::fmt::Debug for SlacTrainer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SlacTrainer")
            .field("cfg", &self.cfg)
            .field("train", &self.train)
            .finish_non_exhaustive()
    }
}

/// Twin critics trained by one optimizer.
#[derive(Module, Debug)]
struct Twin {
    q1: Critic,
    q2: Critic,
}

/// Adam with `eps`, its update fused on flex.
fn adam(eps: f64) -> ModuleOptimizer {
    safepix_kernels::FusedAdam::new(eps as f32).init()
}

fn finite(loss: &Tensor<1>, what: &'static str) -> Result<f32, NonFiniteLoss> {
    let value = loss.clone().into_scalar::<f32>();
    if value.is_finite() {
        Ok(value)
    } else {
        Err(NonFiniteLoss { what, value })
    }
}

impl SlacTrainer {
    /// Fresh networks on `device` (made autodiff here).
    pub fn new(cfg: SlacConfig, train: SlacTrainConfig, device: &Device) -> Self {
        let device = device.clone().autodiff();
        let q1 = Critic::new(&cfg, &device);
        let q2 = Critic::new(&cfg, &device);
        let safety = Critic::safety(&cfg, train.budget, train.gamma_cost, train.horizon, &device);
        Self {
            model: cfg.latent_model(&device),
            actor: Actor::new(&cfg, &device),
            q1_target: q1.clone(),
            q2_target: q2.clone(),
            safety_target: safety.clone(),
            q1,
            q2,
            safety,
            temperature: Temperature::new(train.initial_alpha, &device),
            model_optim: adam(train.adam_eps),
            actor_optim: adam(train.adam_eps),
            critic_optim: adam(train.adam_eps),
            safety_optim: adam(train.adam_eps),
            alpha_optim: adam(train.adam_eps),
            device,
            cfg,
            train,
        }
    }

    /// One latent-model update (Adam, global-norm clip 40): the loss.
    pub fn latent_step(&mut self, w: &Windows) -> Result<f32, NonFiniteLoss> {
        let l = latent_loss(
            &self.model,
            w.frames.clone(),
            w.actions.clone(),
            w.rewards.clone(),
            w.costs.clone(),
            self.train.decoder_output_leaky,
        );
        let value = finite(&l.loss, "latent model")?;
        let mut grads = GradientsParams::from_grads(l.loss.backward(), &self.model);
        clip_global_norm(&self.model, &mut grads, self.train.clip);
        self.model = self
            .model_optim
            .step(self.train.latent_lr, self.model.clone(), grads);
        Ok(value)
    }

    /// Posterior samples (z, z′) at the last two window positions, without gradient.
    pub fn last_latents(&self, w: &Windows) -> (Tensor<2>, Tensor<2>) {
        let m = self.model.valid();
        let frames = w.frames.clone().detach();
        let actions = w.actions.clone().detach();
        let [b, t1, c, h, wd] = frames.dims();
        let f = m.encoder.forward(frames.reshape([b * t1, c, h, wd]));
        let fd = f.dims()[1];
        let f = f.reshape([b, t1, fd]);
        let at = |k: usize| f.clone().slice_dim(1, k..k + 1).squeeze_dim::<2>(1);
        let act = |k: usize| actions.clone().slice_dim(1, k..k + 1).squeeze_dim::<2>(1);
        let mut step = m.posterior_step(at(0), None);
        let mut prev = step.z();
        let mut last = prev.clone();
        for k in 1..t1 {
            step = m.posterior_step(at(k), Some((step.z2, act(k - 1))));
            prev = last;
            last = step.z();
        }
        (prev.detach(), last.detach())
    }

    /// The safety critic's C(z, a), through LeakyReLU(0.01) when
    /// `safety_output_leaky`.
    fn safety_value(&self, c: &Critic, z: Tensor<2>, a: Tensor<2>) -> Tensor<2> {
        let out = c.forward(z, a); // [b, 1]
        if self.train.safety_output_leaky {
            burn::tensor::activation::leaky_relu(out, SAFETY_OUTPUT_SLOPE)
        } else {
            out
        }
    }

    /// One SAC step of critics, safety critic, actor and α on the last
    /// transition of each window, with the current λ; then Polyak targets.
    ///
    /// With `actor_after_critics` (the reference's order) the critics and the
    /// safety critic take their steps first and the actor's loss is computed
    /// on the updated ones; a non-finite actor or α loss then refuses those
    /// two steps while the critics' stand. Otherwise every loss comes from
    /// the critics before the step, and any non-finite loss changes nothing.
    pub fn sac_step(&mut self, w: &Windows, lambda: f64) -> Result<SacLosses, NonFiniteLoss> {
        let (z, z_next) = self.last_latents(w); // [b, z] each
        let [b, t, a_dim] = w.actions.dims();
        let pick = |x: Tensor<2>| x.slice_dim(1, t - 1..t); // [b, 1]
        let action = w
            .actions
            .clone()
            .slice_dim(1, t - 1..t)
            .reshape([b, a_dim])
            .detach();
        let reward = pick(w.rewards.clone()).detach();
        let cost = pick(w.costs.clone()).detach();
        let alpha = self.temperature.alpha();
        let lr = self.train.sac_lr;
        let half = if self.train.critic_loss_half {
            0.5
        } else {
            1.0
        };

        // Critic targets from the target networks at a′ ~ π(z′).
        let (a_next, logp_next) = self.actor.valid().sample(z_next.clone());
        let q_next = self
            .q1_target
            .valid()
            .forward(z_next.clone(), a_next.clone())
            .min_pair(
                self.q2_target
                    .valid()
                    .forward(z_next.clone(), a_next.clone()),
            );
        let y = (reward + (q_next - logp_next.unsqueeze_dim::<2>(1) * alpha) * self.train.gamma)
            .detach();
        let c_next = self.safety_value(&self.safety_target.valid(), z_next, a_next);
        let y_c = (cost + c_next * self.train.gamma_cost).detach();

        // Twin critics: Σᵢ mean (Qᵢ(z, a) − y)² (× ½ with `critic_loss_half`).
        let twin = Twin {
            q1: self.q1.clone(),
            q2: self.q2.clone(),
        };
        let critic_loss = ((twin.q1.forward(z.clone(), action.clone()) - y.clone())
            .powf_scalar(2.0)
            .mean()
            + (twin.q2.forward(z.clone(), action.clone()) - y)
                .powf_scalar(2.0)
                .mean())
        .mul_scalar(half);
        let critic = finite(&critic_loss, "critic")?;
        // Safety critic: mean (C(z, a) − y_c)² (× ½ likewise).
        let safety_loss = (self.safety_value(&self.safety, z.clone(), action) - y_c)
            .powf_scalar(2.0)
            .mean()
            .mul_scalar(half);
        let safety = finite(&safety_loss, "safety critic")?;
        let mut twin = Some(twin);
        let mut step_critics = |this: &mut Self| {
            let twin = twin.take().expect("the critics step once");
            let mut g = GradientsParams::from_grads(critic_loss.backward(), &twin);
            clip_global_norm(&twin, &mut g, this.train.clip);
            let twin = this.critic_optim.step(lr, twin, g);
            (this.q1, this.q2) = (twin.q1, twin.q2);
            let mut g = GradientsParams::from_grads(safety_loss.backward(), &this.safety);
            clip_global_norm(&this.safety, &mut g, this.train.clip);
            this.safety = this.safety_optim.step(lr, this.safety.clone(), g);
        };
        if self.train.actor_after_critics {
            step_critics(self);
        }

        // Actor: α log π − min Q + λ·C at ã ~ π(z), on the critics as they
        // now are (updated in the reference's order; as before otherwise).
        // Their gradients from this loss are not applied.
        let (a_new, logp) = self.actor.sample(z.clone());
        let q_new = self
            .q1
            .forward(z.clone(), a_new.clone())
            .min_pair(self.q2.forward(z.clone(), a_new.clone()));
        let c_new = self.safety_value(&self.safety, z, a_new);
        let actor_loss =
            (logp.clone().unsqueeze_dim::<2>(1) * alpha - q_new + c_new * lambda).mean();
        let actor = finite(&actor_loss, "actor")?;
        // α toward the target entropy −|A|.
        let target_entropy = -(a_dim as f64);
        let logp_d = logp.detach();
        let entropy = -logp_d.clone().mean().into_scalar::<f32>();
        let alpha_loss =
            -(self.temperature.log_alpha.val() * (logp_d.add_scalar(target_entropy))).mean();
        finite(&alpha_loss, "temperature")?;

        if !self.train.actor_after_critics {
            step_critics(self);
        }
        let mut g = GradientsParams::from_grads(actor_loss.backward(), &self.actor);
        clip_global_norm(&self.actor, &mut g, self.train.actor_clip);
        self.actor = self.actor_optim.step(lr, self.actor.clone(), g);
        let g = GradientsParams::from_grads(alpha_loss.backward(), &self.temperature);
        self.temperature = self
            .alpha_optim
            .step(self.train.alpha_lr, self.temperature.clone(), g);

        let tau = self.train.tau;
        self.q1_target = polyak(self.q1_target.clone(), &self.q1, tau);
        self.q2_target = polyak(self.q2_target.clone(), &self.q2, tau);
        self.safety_target = polyak(self.safety_target.clone(), &self.safety, tau);
        Ok(SacLosses {
            critic,
            safety,
            actor,
            alpha,
            entropy,
        })
    }

    /// The policy actors act with, serialised (inference copies); refused
    /// when a parameter is not finite, naming it.
    pub fn policy_bytes(&self) -> Result<Vec<u8>, NonFiniteWeights> {
        let policy = SlacPolicy {
            model: self.model.valid(),
            actor: self.actor.valid(),
        };
        if let Some((parameter, values)) = crate::first_non_finite(&policy) {
            return Err(NonFiniteWeights { parameter, values });
        }
        Ok(crate::save_module(&policy))
    }

    /// Every network, target and α, serialised for a checkpoint.
    pub fn networks_bytes(&self) -> Vec<u8> {
        crate::save_module(&SlacNetworks {
            policy: SlacPolicy {
                model: self.model.valid(),
                actor: self.actor.valid(),
            },
            q1: self.q1.valid(),
            q2: self.q2.valid(),
            safety: self.safety.valid(),
            q1_target: self.q1_target.valid(),
            q2_target: self.q2_target.valid(),
            safety_target: self.safety_target.valid(),
            temperature: self.temperature.valid(),
        })
    }

    /// Loads a checkpoint of [`Self::networks_bytes`] into every network,
    /// target and α (the optimizers' state is not in it). A checkpoint of
    /// other sizes is refused and changes nothing.
    pub fn restore_networks(&mut self, bytes: &[u8]) -> Result<(), crate::ModelError> {
        let fresh = SlacNetworks {
            policy: SlacPolicy {
                model: self.model.clone(),
                actor: self.actor.clone(),
            },
            q1: self.q1.clone(),
            q2: self.q2.clone(),
            safety: self.safety.clone(),
            q1_target: self.q1_target.clone(),
            q2_target: self.q2_target.clone(),
            safety_target: self.safety_target.clone(),
            temperature: self.temperature.clone(),
        };
        let n = crate::load_module(fresh, bytes, &self.device)?;
        self.model = n.policy.model;
        self.actor = n.policy.actor;
        (self.q1, self.q2, self.safety) = (n.q1, n.q2, n.safety);
        (self.q1_target, self.q2_target, self.safety_target) =
            (n.q1_target, n.q2_target, n.safety_target);
        self.temperature = n.temperature;
        Ok(())
    }

    /// The five optimizers' states (latent model, actor, twin critics, safety
    /// critic, α) for a checkpoint ([`crate::save_optimizers`]); they refer to
    /// parameters by id, which [`Self::networks_bytes`] carries, so restore
    /// both from one checkpoint.
    pub fn optimizer_bytes(&self) -> Result<Vec<u8>, crate::ModelError> {
        crate::save_optimizers(&[
            &self.model_optim,
            &self.actor_optim,
            &self.critic_optim,
            &self.safety_optim,
            &self.alpha_optim,
        ])
    }

    /// Loads [`Self::optimizer_bytes`] (after [`Self::restore_networks`] of
    /// the same checkpoint). Malformed bytes are refused and change nothing.
    pub fn restore_optimizers(&mut self, bytes: &[u8]) -> Result<(), crate::ModelError> {
        crate::load_optimizers(
            bytes,
            &mut [
                &mut self.model_optim,
                &mut self.actor_optim,
                &mut self.critic_optim,
                &mut self.safety_optim,
                &mut self.alpha_optim,
            ],
        )
    }

    /// Fault injection: writes a NaN into the first value of the actor's
    /// first parameter (for the tests of what the learner refuses to publish).
    pub fn poison_actor(&mut self) {
        self.actor = crate::poison_first(self.actor.clone());
    }

    /// Multiplies every learning rate (model, actor, critics, α) by `factor`
    /// (the spec's halving at 460k env steps is `0.5`).
    pub fn scale_learning_rates(&mut self, factor: f64) {
        self.train.latent_lr *= factor;
        self.train.sac_lr *= factor;
        self.train.alpha_lr *= factor;
    }

    /// The targets (for tests and checkpoints).
    pub fn targets(&self) -> (&Critic, &Critic, &Critic) {
        (&self.q1_target, &self.q2_target, &self.safety_target)
    }
}

/// −log N(r; μ, σ²) of the reward head, exposed for tests of the head alone.
pub fn reward_nll(mean: Tensor<2>, std: Tensor<2>, r: Tensor<2>) -> Tensor<1> {
    gaussian_nll_sum(r, mean, std)
}

/// log π of given pre-tanh actions under the actor (for tests and the filter).
pub fn actor_log_prob(actor: &Actor, z: Tensor<2>, u: Tensor<2>) -> Tensor<1> {
    let (mean, log_std) = actor.forward(z);
    tanh_gaussian_log_prob(u, mean, log_std)
}
