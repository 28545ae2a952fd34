//! The LS³ update steps, one function each, readable against
//! `../shared/spec/ls3.md` ("Models"), plus the training-input augmentation.
//!
//! [`Ls3Trainer`] owns every network on an autodiff device with its Adam
//! optimizer and target networks. Inputs arrive as tensors (latents are
//! sampled by the caller from stored μ, log σ, a fresh sample each time);
//! each step returns its loss as an `f32` and refuses a non-finite one.

use burn::optim::{GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use safepix_envs::rng::Rng;

use super::Encoder;
use super::nets::{
    Decoder, Dynamics, KlReduction, Ls3Policy, Mlp, NetsConfig, bce_with_logits,
    expectile_smooth_l1, gaussian_nll, safe_set_target, smooth_l1, vae_loss, value_target,
};

/// Learning rates and loss settings; the defaults are the spec's.
#[derive(Config, Debug, PartialEq)]
pub struct TrainConfig {
    #[config(default = 1e-4)]
    pub vae_lr: f64,
    /// β of the β-VAE.
    #[config(default = 1e-6)]
    pub kl_weight: f64,
    /// How the KL is reduced over the batch (the reference averages over
    /// every latent entry).
    #[config(default = "KlReduction::MeanOverEntries")]
    pub kl_reduction: KlReduction,
    #[config(default = 1e-3)]
    pub dynamics_lr: f64,
    #[config(default = 1e-4)]
    pub value_lr: f64,
    #[config(default = 1e-4)]
    pub classifier_lr: f64,
    #[config(default = 0.99)]
    pub discount: f64,
    /// γ_S of the recursive safe-set target (0.3 Navigation / Reacher, 0.8 Pushing).
    #[config(default = 0.3)]
    pub safe_set_gamma: f64,
    /// `false` = the BC SS ablation: the safe set regresses its labels only.
    #[config(default = true)]
    pub recursive_safe_set: bool,
    /// τ of the value's TD loss: 0.5 the spec's SmoothL1; above, an upper
    /// expectile ([`expectile_smooth_l1`]).
    #[config(default = 0.5)]
    pub value_expectile: f64,
    /// Target networks are hard-copied every this many updates.
    #[config(default = 100)]
    pub target_every: usize,
}

/// A step's loss was NaN or infinite: the step is refused, weights unchanged.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{what} loss is {value}: refusing the update")]
pub struct NonFiniteLoss {
    pub what: &'static str,
    pub value: f32,
}

/// Which binary classifier a step trains.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Classifier {
    /// f_G(z′) → 1[r = 0].
    Goal,
    /// f_C(z′) → constraint violated.
    Constraint,
}

/// An LS³ trainer's whole state for a checkpoint.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TrainerState {
    /// Every network and target, one module record.
    pub networks: Vec<u8>,
    /// The six optimizers' states (`crate::save_optimizers`).
    pub optimizers: Vec<u8>,
    /// Updates of the value and safe-set networks (their targets follow every
    /// `target_every`).
    pub target_counters: [usize; 2],
}

/// Every network of an LS³ trainer, one record (checkpoints).
#[derive(Module, Debug)]
struct Ls3Networks {
    encoder: Encoder,
    decoder: Decoder,
    dynamics: Dynamics,
    value: Mlp,
    value_target: Mlp,
    goal: Mlp,
    constraint: Mlp,
    safe_set: Mlp,
    safe_set_target: Mlp,
    /// The value ensemble's other members and their targets (empty with one
    /// value network: the record of a trainer from before the ensemble).
    extra_values: Vec<Mlp>,
    extra_value_targets: Vec<Mlp>,
}

/// Every LS³ network with its optimizer: the VAE, and the models trained on
/// its latents, each a learner of its own ([`Learners`]) so that
/// independent ones can train on separate threads.
pub struct Ls3Trainer {
    pub nets: NetsConfig,
    pub cfg: TrainConfig,
    device: Device,
    encoder: Encoder,
    decoder: Decoder,
    vae_optim: ModuleOptimizer,
    dynamics: DynamicsLearner,
    value: ValueLearner,
    goal: ClassifierLearner,
    constraint: ClassifierLearner,
    safe_set: SafeSetLearner,
}

impl std::fmt::Debug for Ls3Trainer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Ls3Trainer")
            .field("nets", &self.nets)
            .field("cfg", &self.cfg)
            .field("value_updates", &self.value.updates)
            .field("safe_set_updates", &self.safe_set.updates)
            .finish_non_exhaustive()
    }
}

/// The dynamics ensemble with its optimizer.
#[allow(missing_debug_implementations)] // burn's ModuleOptimizer has no Debug
pub struct DynamicsLearner {
    net: Dynamics,
    optim: ModuleOptimizer,
}

/// The value function, its target network and its optimizer, and the
/// ensemble's other members, each with its own.
#[allow(missing_debug_implementations)] // burn's ModuleOptimizer has no Debug
pub struct ValueLearner {
    net: Mlp,
    target: Mlp,
    optim: ModuleOptimizer,
    extra: Vec<ValueMember>,
    /// Updates so far (the targets follow every `target_every`).
    updates: usize,
}

/// A value-ensemble member after the first.
#[allow(missing_debug_implementations)] // burn's ModuleOptimizer has no Debug
pub struct ValueMember {
    net: Mlp,
    target: Mlp,
    optim: ModuleOptimizer,
}

/// The goal indicator or the constraint classifier with its optimizer.
#[allow(missing_debug_implementations)] // burn's ModuleOptimizer has no Debug
pub struct ClassifierLearner {
    net: Mlp,
    optim: ModuleOptimizer,
    what: &'static str,
}

/// The safe set, its target network and its optimizer.
#[allow(missing_debug_implementations)] // burn's ModuleOptimizer has no Debug
pub struct SafeSetLearner {
    net: Mlp,
    target: Mlp,
    optim: ModuleOptimizer,
    updates: usize,
}

/// The learners of the latent-space models, borrowed apart (they share no
/// state, so they may train at the same time on different threads).
#[allow(missing_debug_implementations)] // burn's ModuleOptimizer has no Debug
pub struct Learners<'a> {
    pub cfg: &'a TrainConfig,
    pub dynamics: &'a mut DynamicsLearner,
    pub value: &'a mut ValueLearner,
    pub goal: &'a mut ClassifierLearner,
    pub constraint: &'a mut ClassifierLearner,
    pub safe_set: &'a mut SafeSetLearner,
}

/// Adam with ε = 1e-8, its update fused on flex (burn's `Adam` elsewhere).
fn adam() -> ModuleOptimizer {
    safepix_kernels::FusedAdam::new(1e-8).init()
}

/// One Adam step on a loss already checked to be finite.
fn step_on<M: Module>(optim: &mut ModuleOptimizer, lr: f64, model: M, loss: Tensor<1>) -> M {
    let grads = GradientsParams::from_grads(loss.backward(), &model);
    optim.step(lr, model, grads)
}

/// One Adam step on `loss`; a non-finite loss leaves `model` as it was.
fn descend<M: Module>(
    optim: &mut ModuleOptimizer,
    lr: f64,
    model: M,
    loss: Tensor<1>,
    what: &'static str,
) -> (M, Result<f32, NonFiniteLoss>) {
    let value = loss.clone().into_scalar::<f32>();
    if !value.is_finite() {
        return (model, Err(NonFiniteLoss { what, value }));
    }
    (step_on(optim, lr, model, loss), Ok(value))
}

impl Ls3Trainer {
    /// Fresh networks on `device` (made autodiff here).
    pub fn new(nets: NetsConfig, cfg: TrainConfig, device: &Device) -> Self {
        let device = device.clone().autodiff();
        let value = nets.new_head(&device);
        let safe_set = nets.new_head(&device);
        let mut trainer = Self {
            encoder: nets.encoder(&device),
            decoder: nets.decoder(&device),
            vae_optim: adam(),
            dynamics: DynamicsLearner {
                net: nets.dynamics(&device),
                optim: adam(),
            },
            value: ValueLearner {
                target: value.clone(),
                net: value,
                optim: adam(),
                extra: vec![],
                updates: 0,
            },
            goal: ClassifierLearner {
                net: nets.new_head(&device),
                optim: adam(),
                what: "goal",
            },
            constraint: ClassifierLearner {
                net: nets.new_head(&device),
                optim: adam(),
                what: "constraint",
            },
            safe_set: SafeSetLearner {
                target: safe_set.clone(),
                net: safe_set,
                optim: adam(),
                updates: 0,
            },
            nets,
            cfg,
            device,
        };
        // After every other network, so one value network draws the same
        // initial weights as before the ensemble existed.
        trainer.value.extra = trainer
            .nets
            .extra_value_heads(&trainer.device)
            .into_iter()
            .map(|net| ValueMember {
                target: net.clone(),
                net,
                optim: adam(),
            })
            .collect();
        trainer
    }

    /// The autodiff device the networks live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The encoder without autodiff, to encode the dataset.
    pub fn encoder(&self) -> Encoder {
        self.encoder.valid()
    }

    /// The decoder without autodiff (reconstructions for logs).
    pub fn decoder(&self) -> Decoder {
        self.decoder.valid()
    }

    /// One β-VAE step on a batch of images in [0, 1] that it reconstructs.
    pub fn vae_step(&mut self, images: Tensor<4>) -> Result<f32, NonFiniteLoss> {
        self.vae_step_to(images.clone(), images)
    }

    /// One β-VAE step that encodes `input` and reconstructs `target` (the
    /// uncropped frames of an augmented `input`, as the reference trains).
    pub fn vae_step_to(
        &mut self,
        input: Tensor<4>,
        target: Tensor<4>,
    ) -> Result<f32, NonFiniteLoss> {
        let (loss, _, _) = vae_loss(
            &self.encoder,
            &self.decoder,
            input,
            target,
            self.cfg.kl_weight,
            self.cfg.kl_reduction,
        );
        // Encoder and decoder step together: one module pair, one optimizer.
        let pair = (self.encoder.clone(), self.decoder.clone());
        let (pair, r) = descend(&mut self.vae_optim, self.cfg.vae_lr, pair, loss, "vae");
        (self.encoder, self.decoder) = pair;
        r
    }

    /// The model learners, borrowed apart (see [`Learners`]).
    pub fn learners(&mut self) -> Learners<'_> {
        Learners {
            cfg: &self.cfg,
            dynamics: &mut self.dynamics,
            value: &mut self.value,
            goal: &mut self.goal,
            constraint: &mut self.constraint,
            safe_set: &mut self.safe_set,
        }
    }

    /// One step of every dynamics member ([`DynamicsLearner::step`]).
    pub fn dynamics_step(
        &mut self,
        batches: Vec<(Tensor<2>, Tensor<2>, Tensor<2>)>,
    ) -> Result<f32, NonFiniteLoss> {
        self.dynamics.step(&self.cfg, batches)
    }

    /// Value pre-training ([`ValueLearner::rtg_step`]), every member on this batch.
    pub fn value_rtg_step(&mut self, z: Tensor<2>, rtg: Tensor<2>) -> Result<f32, NonFiniteLoss> {
        let batches = vec![(z, rtg); self.value.members()];
        self.value.rtg_step(&self.cfg, batches)
    }

    /// A value TD step ([`ValueLearner::td_step`]), every member on this batch.
    pub fn value_td_step(
        &mut self,
        z: Tensor<2>,
        reward: Tensor<2>,
        done: Tensor<2>,
        z_next: Tensor<2>,
    ) -> Result<f32, NonFiniteLoss> {
        let batches = vec![(z, reward, done, z_next); self.value.members()];
        self.value.td_step(&self.cfg, batches)
    }

    /// A BCE step of the goal indicator or the constraint classifier on z′.
    pub fn classifier_step(
        &mut self,
        which: Classifier,
        z_next: Tensor<2>,
        labels: Tensor<2>,
    ) -> Result<f32, NonFiniteLoss> {
        match which {
            Classifier::Goal => self.goal.step(&self.cfg, z_next, labels),
            Classifier::Constraint => self.constraint.step(&self.cfg, z_next, labels),
        }
    }

    /// A safe-set step ([`SafeSetLearner::step`]).
    pub fn safe_set_step(
        &mut self,
        z: Tensor<2>,
        in_safe_set: Tensor<2>,
        z_next: Tensor<2>,
    ) -> Result<f32, NonFiniteLoss> {
        self.safe_set.step(&self.cfg, z, in_safe_set, z_next)
    }

    fn networks(&self) -> Ls3Networks {
        Ls3Networks {
            encoder: self.encoder.clone(),
            decoder: self.decoder.clone(),
            dynamics: self.dynamics.net.clone(),
            value: self.value.net.clone(),
            value_target: self.value.target.clone(),
            goal: self.goal.net.clone(),
            constraint: self.constraint.net.clone(),
            safe_set: self.safe_set.net.clone(),
            safe_set_target: self.safe_set.target.clone(),
            extra_values: self.value.extra.iter().map(|m| m.net.clone()).collect(),
            extra_value_targets: self.value.extra.iter().map(|m| m.target.clone()).collect(),
        }
    }

    /// Every network, target and counter of the trainer for a checkpoint:
    /// (networks record, optimizers' states, the two target counters). The
    /// optimizer records refer to the networks' parameter ids: restore both
    /// from one checkpoint ([`Self::restore_state`]).
    pub fn state_bytes(&self) -> Result<TrainerState, crate::ModelError> {
        let nets = crate::save_module(&self.networks());
        // The value ensemble's extra members' optimizers after the six.
        let mut all = vec![
            &self.vae_optim,
            &self.dynamics.optim,
            &self.value.optim,
            &self.goal.optim,
            &self.constraint.optim,
            &self.safe_set.optim,
        ];
        all.extend(self.value.extra.iter().map(|m| &m.optim));
        let optims = crate::save_optimizers(&all)?;
        Ok(TrainerState {
            networks: nets,
            optimizers: optims,
            target_counters: [self.value.updates, self.safe_set.updates],
        })
    }

    /// Loads [`Self::state_bytes`]: training continues exactly as in the
    /// trainer that wrote it. Bytes of another size are refused.
    pub fn restore_state(&mut self, state: &TrainerState) -> Result<(), crate::ModelError> {
        let (nets, optims, counters) = (
            &state.networks[..],
            &state.optimizers[..],
            state.target_counters,
        );
        let fresh = self.networks();
        let n = crate::load_module(fresh, nets, &self.device)?;
        let mut o = [
            self.vae_optim.clone(),
            self.dynamics.optim.clone(),
            self.value.optim.clone(),
            self.goal.optim.clone(),
            self.constraint.optim.clone(),
            self.safe_set.optim.clone(),
        ];
        let mut extra: Vec<ModuleOptimizer> =
            self.value.extra.iter().map(|m| m.optim.clone()).collect();
        {
            let [a, b, c, d, e, f] = &mut o;
            let mut all: Vec<&mut ModuleOptimizer> = vec![a, b, c, d, e, f];
            all.extend(extra.iter_mut());
            crate::load_optimizers(optims, &mut all)?;
        }
        for ((m, optim), (net, target)) in self
            .value
            .extra
            .iter_mut()
            .zip(extra)
            .zip(n.extra_values.into_iter().zip(n.extra_value_targets))
        {
            (m.optim, m.net, m.target) = (optim, net, target);
        }
        [
            self.vae_optim,
            self.dynamics.optim,
            self.value.optim,
            self.goal.optim,
            self.constraint.optim,
            self.safe_set.optim,
        ] = o;
        (self.encoder, self.decoder, self.dynamics.net) = (n.encoder, n.decoder, n.dynamics);
        (self.value.net, self.value.target) = (n.value, n.value_target);
        (self.goal.net, self.constraint.net) = (n.goal, n.constraint);
        (self.safe_set.net, self.safe_set.target) = (n.safe_set, n.safe_set_target);
        [self.value.updates, self.safe_set.updates] = counters;
        Ok(())
    }

    /// Continues from a published policy snapshot (the online phase after
    /// `pretrain`): every planner network and its target takes the snapshot's
    /// weights; optimizers start afresh; the decoder is not in a snapshot
    /// (the VAE is frozen online).
    /// Fault injection: a NaN in the value network's first weight.
    pub fn poison_value(&mut self) {
        self.value.net = crate::poison_first(self.value.net.clone());
    }

    pub fn load_policy(&mut self, bytes: &[u8]) -> Result<(), crate::ModelError> {
        let p = crate::load_module(self.nets.policy(&self.device), bytes, &self.device)?;
        self.encoder = p.encoder;
        self.dynamics.net = p.dynamics;
        self.value.target = p.value.clone();
        self.value.net = p.value;
        self.goal.net = p.goal;
        self.constraint.net = p.constraint;
        self.safe_set.target = p.safe_set.clone();
        self.safe_set.net = p.safe_set;
        for (m, net) in self.value.extra.iter_mut().zip(p.extra_values) {
            m.target = net.clone();
            m.net = net;
        }
        Ok(())
    }

    /// The networks an actor plans with, without autodiff.
    pub fn policy(&self) -> Ls3Policy {
        Ls3Policy {
            encoder: self.encoder.valid(),
            dynamics: self.dynamics.net.valid(),
            value: self.value.net.valid(),
            goal: self.goal.net.valid(),
            constraint: self.constraint.net.valid(),
            safe_set: self.safe_set.net.valid(),
            extra_values: self.value.extra.iter().map(|m| m.net.valid()).collect(),
        }
    }
}

impl DynamicsLearner {
    /// One step of every member, member `i` on its own batch `batches[i]` =
    /// (z, a, z′): Gaussian NLL of Δz = z′ − z.
    pub fn step(
        &mut self,
        cfg: &TrainConfig,
        batches: Vec<(Tensor<2>, Tensor<2>, Tensor<2>)>,
    ) -> Result<f32, NonFiniteLoss> {
        assert_eq!(batches.len(), self.net.len(), "one batch per member");
        let members = batches.len() as f64;
        let mut total: Option<Tensor<1>> = None;
        for (i, (z, a, z_next)) in batches.into_iter().enumerate() {
            let (mean, log_std) = self.net.forward(i, z.clone(), a);
            let nll = gaussian_nll(mean, log_std, z_next - z);
            total = Some(match total {
                Some(t) => t + nll,
                None => nll,
            });
        }
        let loss = total.expect("at least one member").div_scalar(members);
        let (d, r) = descend(
            &mut self.optim,
            cfg.dynamics_lr,
            self.net.clone(),
            loss,
            "dynamics",
        );
        self.net = d;
        r
    }

    /// Ensemble members.
    pub fn members(&self) -> usize {
        self.net.len()
    }
}

impl ValueLearner {
    /// Members of the value ensemble (1: one value network).
    pub fn members(&self) -> usize {
        1 + self.extra.len()
    }

    /// Value pre-training: member i regresses the reward-to-go of its own
    /// batch `batches[i]` = (z, rtg). Returns the members' mean loss.
    pub fn rtg_step(
        &mut self,
        cfg: &TrainConfig,
        batches: Vec<(Tensor<2>, Tensor<2>)>,
    ) -> Result<f32, NonFiniteLoss> {
        self.update(cfg, batches.len(), "value (reward-to-go)", |i, net, _| {
            let (z, rtg) = batches[i].clone();
            smooth_l1(net.forward(z), rtg)
        })
    }

    /// A TD step of member i on `batches[i]` = (z, r, done, z′) toward
    /// y = 1[r ≠ 0]·(r + γ(1 − done)·V̄ᵢ(z′)), each member with its own
    /// target network. Returns the members' mean loss.
    pub fn td_step(
        &mut self,
        cfg: &TrainConfig,
        batches: Vec<(Tensor<2>, Tensor<2>, Tensor<2>, Tensor<2>)>,
    ) -> Result<f32, NonFiniteLoss> {
        self.update(cfg, batches.len(), "value (TD)", |i, net, target| {
            let (z, reward, done, z_next) = batches[i].clone();
            let next = target.valid().forward(z_next.detach());
            let y = value_target(reward, done, next, cfg.discount).detach();
            expectile_smooth_l1(net.forward(z), y, cfg.value_expectile)
        })
    }

    /// One step of every member on `loss(i, net, target)`; a non-finite
    /// loss of any member leaves every member as it was.
    fn update(
        &mut self,
        cfg: &TrainConfig,
        batches: usize,
        what: &'static str,
        loss: impl Fn(usize, &Mlp, &Mlp) -> Tensor<1>,
    ) -> Result<f32, NonFiniteLoss> {
        assert_eq!(batches, self.members(), "one batch per value member");
        let mut losses = vec![loss(0, &self.net, &self.target)];
        losses.extend(
            self.extra
                .iter()
                .enumerate()
                .map(|(i, m)| loss(i + 1, &m.net, &m.target)),
        );
        let values: Vec<f32> = losses
            .iter()
            .map(|l| l.clone().into_scalar::<f32>())
            .collect();
        if let Some(&value) = values.iter().find(|v| !v.is_finite()) {
            return Err(NonFiniteLoss { what, value });
        }
        let mut losses = losses.into_iter();
        let first = losses.next().expect("member 0");
        self.net = step_on(&mut self.optim, cfg.value_lr, self.net.clone(), first);
        for (m, l) in self.extra.iter_mut().zip(losses) {
            m.net = step_on(&mut m.optim, cfg.value_lr, m.net.clone(), l);
        }
        self.updates += 1;
        if self.updates.is_multiple_of(cfg.target_every) {
            self.target = self.net.clone();
            for m in &mut self.extra {
                m.target = m.net.clone();
            }
        }
        Ok(values.iter().sum::<f32>() / values.len() as f32)
    }
}

impl ClassifierLearner {
    /// A BCE step on z′ toward `labels`.
    pub fn step(
        &mut self,
        cfg: &TrainConfig,
        z_next: Tensor<2>,
        labels: Tensor<2>,
    ) -> Result<f32, NonFiniteLoss> {
        let loss = bce_with_logits(self.net.forward(z_next), labels);
        let (updated, r) = descend(
            &mut self.optim,
            cfg.classifier_lr,
            self.net.clone(),
            loss,
            self.what,
        );
        self.net = updated;
        r
    }
}

impl SafeSetLearner {
    /// A BCE step toward max(1_S, γ_S·σ(f̄_S(z′))), or toward 1_S alone
    /// without the recursive objective.
    pub fn step(
        &mut self,
        cfg: &TrainConfig,
        z: Tensor<2>,
        in_safe_set: Tensor<2>,
        z_next: Tensor<2>,
    ) -> Result<f32, NonFiniteLoss> {
        let y = if cfg.recursive_safe_set {
            let next = self.target.valid().forward(z_next.detach());
            safe_set_target(in_safe_set, next, cfg.safe_set_gamma).detach()
        } else {
            in_safe_set
        };
        let loss = bce_with_logits(self.net.forward(z), y);
        let (s, r) = descend(
            &mut self.optim,
            cfg.classifier_lr,
            self.net.clone(),
            loss,
            "safe set",
        );
        self.net = s;
        if r.is_ok() {
            self.updates += 1;
            if self.updates.is_multiple_of(cfg.target_every) {
                self.target = self.net.clone();
            }
        }
        r
    }
}

/// A random resized crop: the source rectangle of a 64×64 frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Crop {
    x0: usize,
    y0: usize,
    w: usize,
    h: usize,
}

impl Crop {
    /// Area scale U[0.8, 1], aspect log-uniform in [3/4, 4/3], position uniform.
    pub fn draw(rng: &mut Rng) -> Self {
        const S: usize = 64;
        let area = rng.uniform_range(0.8, 1.0) * (S * S) as f64;
        let ratio = rng
            .uniform_range((3.0f64 / 4.0).ln(), (4.0f64 / 3.0).ln())
            .exp();
        let w = ((area * ratio).sqrt().round() as usize).clamp(1, S);
        let h = ((area / ratio).sqrt().round() as usize).clamp(1, S);
        let x0 = (rng.uniform() * (S - w + 1) as f64) as usize;
        let y0 = (rng.uniform() * (S - h + 1) as f64) as usize;
        Self { x0, y0, w, h }
    }

    /// This crop of a stack of 64×64 RGB8 frames (HWC each), resized back to
    /// 64×64 bilinearly, written as CHW floats in [0, 1] into `out`
    /// (`3·frames.len()·64·64` long). The same crop applies to every frame.
    pub fn apply(&self, frames: &[&[u8]], out: &mut [f32]) {
        const S: usize = 64;
        let (x0, y0) = (self.x0, self.y0);
        let (sx, sy) = (self.w as f32 / S as f32, self.h as f32 / S as f32);
        for (f, frame) in frames.iter().enumerate() {
            for oy in 0..S {
                let fy = (y0 as f32 + (oy as f32 + 0.5) * sy - 0.5).clamp(0.0, (S - 1) as f32);
                let (ya, ty) = (fy.floor() as usize, fy.fract());
                let yb = (ya + 1).min(S - 1);
                for ox in 0..S {
                    let fx = (x0 as f32 + (ox as f32 + 0.5) * sx - 0.5).clamp(0.0, (S - 1) as f32);
                    let (xa, tx) = (fx.floor() as usize, fx.fract());
                    let xb = (xa + 1).min(S - 1);
                    for c in 0..3 {
                        let px = |x: usize, y: usize| f32::from(frame[(y * S + x) * 3 + c]);
                        let top = px(xa, ya) * (1.0 - tx) + px(xb, ya) * tx;
                        let bottom = px(xa, yb) * (1.0 - tx) + px(xb, yb) * tx;
                        out[((f * 3 + c) * S + oy) * S + ox] =
                            (top * (1.0 - ty) + bottom * ty) / 255.0;
                    }
                }
            }
        }
    }
}

/// Random resized crop (area scale U[0.8, 1], aspect log-uniform in
/// [3/4, 4/3]) of a stack of 64×64 RGB8 frames (HWC each), resized back to
/// 64×64 bilinearly, written as CHW floats in [0, 1] into `out`
/// (`3·frames.len()·64·64` long). The same crop applies to every frame of the stack.
pub fn random_resized_crop(frames: &[&[u8]], rng: &mut Rng, out: &mut [f32]) {
    Crop::draw(rng).apply(frames, out);
}

/// A batch of augmented frame stacks as a `[b, 3·k, 64, 64]` tensor, one
/// crop per stack. The crops are drawn in order from `rng`, then resized on
/// every thread (the same batch whatever the thread count).
pub fn augmented_batch(stacks: &[Vec<&[u8]>], rng: &mut Rng, device: &Device) -> Tensor<4> {
    augmented_batch_with(stacks, false, rng, device)
}

/// [`augmented_batch`], or with `per_frame` a crop of its own for every
/// frame of a stack (the reference crops each of Reacher's three frames on
/// its own).
pub fn augmented_batch_with(
    stacks: &[Vec<&[u8]>],
    per_frame: bool,
    rng: &mut Rng,
    device: &Device,
) -> Tensor<4> {
    use rayon::prelude::*;
    let k = stacks.first().map_or(1, Vec::len);
    let per = 3 * k * 64 * 64;
    let crops_per_stack = if per_frame { k } else { 1 };
    let crops: Vec<Vec<Crop>> = stacks
        .iter()
        .map(|_| (0..crops_per_stack).map(|_| Crop::draw(rng)).collect())
        .collect();
    let mut data = vec![0.0f32; stacks.len() * per];
    data.par_chunks_mut(per.max(1))
        .zip(stacks.par_iter().zip(&crops))
        .for_each(|(out, (stack, crops))| {
            if let [crop] = crops[..] {
                crop.apply(stack, out);
            } else {
                let frame = 3 * 64 * 64;
                for (f, (frame_bytes, crop)) in stack.iter().zip(crops).enumerate() {
                    crop.apply(&[frame_bytes], &mut out[f * frame..(f + 1) * frame]);
                }
            }
        });
    Tensor::from_data(TensorData::new(data, [stacks.len(), 3 * k, 64, 64]), device)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    fn tiny() -> NetsConfig {
        NetsConfig::new()
            .with_ensemble(2)
            .with_dynamics_hidden(16)
            .with_head_hidden(16)
            .with_head_layers(1)
    }

    #[test]
    fn crop_is_the_identity_on_a_flat_image_and_stays_in_range() {
        let flat = vec![200u8; 64 * 64 * 3];
        let mut out = vec![0.0f32; 3 * 64 * 64];
        let mut rng = Rng::new(1);
        random_resized_crop(&[&flat], &mut rng, &mut out);
        assert!(out.iter().all(|v| (v - 200.0 / 255.0).abs() < 1e-6));
        // A gradient image: values stay in [0, 1] and the crop changes them.
        let ramp: Vec<u8> = (0..64 * 64 * 3).map(|i| ((i / 3) % 64 * 4) as u8).collect();
        random_resized_crop(&[&ramp], &mut rng, &mut out);
        assert!(out.iter().all(|v| (0.0..=1.0).contains(v)));
        let plain: Vec<f32> = (0..64 * 64)
            .map(|p| f32::from(ramp[p * 3]) / 255.0)
            .collect();
        assert_ne!(&out[..64 * 64], &plain[..]);
    }

    #[test]
    fn per_frame_crops_differ_between_the_frames_of_a_stack() {
        let dev = Device::flex();
        let ramp: Vec<u8> = (0..64 * 64 * 3).map(|i| ((i / 3) % 64 * 4) as u8).collect();
        let stacks = vec![vec![&ramp[..], &ramp[..], &ramp[..]]; 2];
        let read = |t: Tensor<4>| t.into_data().try_into_vec::<f32>().unwrap();
        let frame = 3 * 64 * 64;
        let shared = read(augmented_batch_with(&stacks, false, &mut Rng::new(4), &dev));
        assert_eq!(
            shared[..frame],
            shared[frame..2 * frame],
            "one crop per stack"
        );
        let own = read(augmented_batch_with(&stacks, true, &mut Rng::new(4), &dev));
        assert_ne!(own[..frame], own[frame..2 * frame], "a crop per frame");
        assert_ne!(own[frame..2 * frame], own[2 * frame..3 * frame]);
        // The first frame's crop is the first draw either way.
        assert_eq!(own[..frame], shared[..frame]);
    }

    #[test]
    fn each_step_lowers_its_loss_on_a_fixed_batch() {
        let dev = Device::flex();
        dev.seed(5);
        let cfg = TrainConfig::new()
            .with_dynamics_lr(1e-2)
            .with_classifier_lr(1e-2)
            .with_value_lr(1e-2);
        let mut t = Ls3Trainer::new(tiny(), cfg, &dev);
        let ad = t.device().clone();
        let z = Tensor::<2>::random([64, 32], Distribution::Normal(0.0, 1.0), &ad);
        let a = Tensor::<2>::random([64, 2], Distribution::Uniform(-1.0, 1.0), &ad);
        let z_next = z.clone() + 0.1;
        let labels = z.clone().slice([0..64, 0..1]).greater_elem(0.0).float();
        let first = |r: Result<f32, NonFiniteLoss>| r.unwrap();
        let d0 = first(t.dynamics_step(vec![(z.clone(), a.clone(), z_next.clone()); 2]));
        let c0 = first(t.classifier_step(Classifier::Constraint, z.clone(), labels.clone()));
        let v0 = first(t.value_rtg_step(z.clone(), labels.clone().neg()));
        let s0 = first(t.safe_set_step(z.clone(), labels.clone(), z_next.clone()));
        let (mut d, mut c, mut v, mut s) = (d0, c0, v0, s0);
        for _ in 0..30 {
            d = first(t.dynamics_step(vec![(z.clone(), a.clone(), z_next.clone()); 2]));
            c = first(t.classifier_step(Classifier::Constraint, z.clone(), labels.clone()));
            v = first(t.value_rtg_step(z.clone(), labels.clone().neg()));
            s = first(t.safe_set_step(z.clone(), labels.clone(), z_next.clone()));
        }
        assert!(
            d < d0 && c < c0 && v < v0 && s < s0,
            "{d0}→{d} {c0}→{c} {v0}→{v} {s0}→{s}"
        );
    }

    #[test]
    fn each_value_member_trains_on_its_own_batch_and_resumes_exactly() {
        let dev = Device::flex();
        dev.seed(6);
        let nets = tiny().with_value_members(3);
        let mut t = Ls3Trainer::new(nets.clone(), TrainConfig::new().with_value_lr(1e-2), &dev);
        let ad = t.device().clone();
        let batch = |seed: u64| {
            ad.seed(seed);
            let z = Tensor::<2>::random([32, 32], Distribution::Normal(0.0, 1.0), &ad);
            let y = z.clone().slice([0..32, 0..1]);
            (z, y)
        };
        let before = crate::save_module(&t.policy());
        let losses: Vec<f32> = (0..20)
            .map(|s| {
                let batches = (0..3).map(|m| batch(s * 3 + m)).collect();
                t.learners()
                    .value
                    .rtg_step(&TrainConfig::new().with_value_lr(1e-2), batches)
            })
            .map(Result::unwrap)
            .collect();
        assert!(losses[19] < losses[0], "{losses:?}");
        let p = t.policy();
        let read = |m: &Mlp| crate::save_module(m);
        assert_ne!(read(&p.value), read(&p.extra_values[0]));
        assert_ne!(read(&p.extra_values[0]), read(&p.extra_values[1]));
        assert_ne!(crate::save_module(&p), before);
        // The whole state, the extra members' optimizers too, round-trips.
        let state = t.state_bytes().unwrap();
        let mut back = Ls3Trainer::new(nets, TrainConfig::new(), &dev);
        back.restore_state(&state).unwrap();
        assert_eq!(crate::save_module(&back.policy()), crate::save_module(&p));
        // …so the next steps are the same in both (Adam's moments included).
        let cfg = TrainConfig::new().with_value_lr(1e-2);
        for s in 0..3 {
            let batches: Vec<_> = (0..3).map(|m| batch(100 + s * 3 + m)).collect();
            t.learners().value.rtg_step(&cfg, batches.clone()).unwrap();
            back.learners().value.rtg_step(&cfg, batches).unwrap();
        }
        assert_eq!(
            crate::save_module(&back.policy()),
            crate::save_module(&t.policy())
        );
    }

    #[test]
    fn a_non_finite_loss_is_refused_and_changes_nothing() {
        let dev = Device::flex();
        let mut t = Ls3Trainer::new(tiny(), TrainConfig::new(), &dev);
        let ad = t.device().clone();
        let before = crate::save_module(&t.policy());
        let z = Tensor::<2>::full([4, 32], f32::NAN, &ad);
        let err = t
            .classifier_step(Classifier::Goal, z, Tensor::zeros([4, 1], &ad))
            .unwrap_err();
        assert_eq!(err.what, "goal");
        assert_eq!(crate::save_module(&t.policy()), before);
    }

    #[test]
    fn a_loaded_snapshot_predicts_the_same_and_keeps_training() {
        let dev = Device::flex();
        dev.seed(8);
        let source = Ls3Trainer::new(tiny(), TrainConfig::new(), &dev);
        let bytes = crate::save_module(&source.policy());
        let mut t = Ls3Trainer::new(tiny(), TrainConfig::new(), &dev);
        t.load_policy(&bytes).unwrap();
        assert_eq!(crate::save_module(&t.policy()), bytes);
        let ad = t.device().clone();
        let z = Tensor::<2>::random([16, 32], Distribution::Normal(0.0, 1.0), &ad);
        let y = Tensor::<2>::ones([16, 1], &ad);
        let first = t
            .classifier_step(Classifier::Goal, z.clone(), y.clone())
            .unwrap();
        let mut last = first;
        for _ in 0..20 {
            last = t
                .classifier_step(Classifier::Goal, z.clone(), y.clone())
                .unwrap();
        }
        assert!(last < first, "{first} → {last}: loaded weights still learn");
    }

    #[test]
    fn policy_weights_round_trip_to_identical_predictions() {
        let dev = Device::flex();
        dev.seed(2);
        let t = Ls3Trainer::new(tiny(), TrainConfig::new(), &dev);
        let bytes = crate::save_module(&t.policy());
        let loaded = crate::load_module(tiny().policy(&dev), &bytes, &dev).unwrap();
        let z = Tensor::<2>::random([5, 32], Distribution::Normal(0.0, 1.0), &dev);
        let a = Tensor::<2>::random([5, 2], Distribution::Normal(0.0, 1.0), &dev);
        let read = |x: Tensor<2>| x.into_data().try_into_vec::<f32>().unwrap();
        let p = t.policy();
        assert_eq!(
            read(p.safe_set.forward(z.clone())),
            read(loaded.safe_set.forward(z.clone()))
        );
        assert_eq!(
            read(p.dynamics.forward(1, z.clone(), a.clone()).0),
            read(loaded.dynamics.forward(1, z, a).0)
        );
    }
}
