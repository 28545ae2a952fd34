//! The LS³ networks other than the encoder, and their losses
//! (`../shared/spec/ls3.md`, "Models"). Each loss is a free function over
//! tensors so it reads against the spec and is tested on hand-computed values.

use burn::nn::conv::{ConvTranspose2d, ConvTranspose2dConfig};
use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::Distribution;
use burn::tensor::activation::sigmoid;
use safepix_kernels::{Act, conv_transpose2d, linear};

use super::{Encoder, EncoderConfig};

/// Sizes of every LS³ network; the defaults are the spec's.
#[derive(Config, Debug, PartialEq)]
pub struct NetsConfig {
    /// Image channels: 3, or 9 for Reacher's three stacked frames.
    #[config(default = 3)]
    pub channels: usize,
    /// Latent size d.
    #[config(default = 32)]
    pub latent: usize,
    #[config(default = 2)]
    pub action_dim: usize,
    /// Dynamics ensemble members.
    #[config(default = 5)]
    pub ensemble: usize,
    #[config(default = 128)]
    pub dynamics_hidden: usize,
    /// Width and hidden-layer count of the value, goal, constraint and safe-set MLPs.
    #[config(default = 200)]
    pub head_hidden: usize,
    #[config(default = 3)]
    pub head_layers: usize,
    /// Value networks averaged by the planner: 1, or the reference's 5
    /// (`--val_ensemble`), each trained on its own minibatches.
    #[config(default = 1)]
    pub value_members: usize,
}

impl NetsConfig {
    fn head(&self, device: &Device) -> Mlp {
        let mut sizes = vec![self.latent];
        sizes.extend(std::iter::repeat_n(self.head_hidden, self.head_layers));
        sizes.push(1);
        Mlp::new(&sizes, device)
    }

    pub fn encoder(&self, device: &Device) -> Encoder {
        EncoderConfig::new()
            .with_channels(self.channels)
            .with_latent(self.latent)
            .init(device)
    }

    pub fn decoder(&self, device: &Device) -> Decoder {
        let deconv = |i: usize, o: usize, k: usize| {
            ConvTranspose2dConfig::new([i, o], [k, k])
                .with_stride([2, 2])
                .init(device)
        };
        Decoder {
            fc: LinearConfig::new(self.latent, 256).init(device),
            deconv1: deconv(256, 128, 5),
            deconv2: deconv(128, 64, 5),
            deconv3: deconv(64, 32, 6),
            deconv4: deconv(32, self.channels, 6),
        }
    }

    pub fn dynamics(&self, device: &Device) -> Dynamics {
        let sizes = [
            self.latent + self.action_dim,
            self.dynamics_hidden,
            self.dynamics_hidden,
            2 * self.latent,
        ];
        Dynamics {
            members: (0..self.ensemble)
                .map(|_| Mlp::new(&sizes, device))
                .collect(),
        }
    }

    /// The networks an actor plans with, freshly initialised.
    pub fn policy(&self, device: &Device) -> Ls3Policy {
        Ls3Policy {
            encoder: self.encoder(device),
            dynamics: self.dynamics(device),
            value: self.head(device),
            goal: self.head(device),
            constraint: self.head(device),
            safe_set: self.head(device),
            extra_values: self.extra_value_heads(device),
        }
    }

    /// The value ensemble's members after the first (none with one).
    pub fn extra_value_heads(&self, device: &Device) -> Vec<Mlp> {
        (1..self.value_members.max(1))
            .map(|_| self.head(device))
            .collect()
    }

    /// A value / classifier head of the configured size.
    pub fn new_head(&self, device: &Device) -> Mlp {
        self.head(device)
    }
}

/// The β-VAE decoder: Linear(d → 256), then transposed convolutions
/// 1 → 5 → 13 → 30 → 64 with ReLU between.
#[derive(Module, Debug)]
pub struct Decoder {
    fc: Linear,
    deconv1: ConvTranspose2d,
    deconv2: ConvTranspose2d,
    deconv3: ConvTranspose2d,
    deconv4: ConvTranspose2d,
}

impl Decoder {
    /// Latents `[b, d]` → images `[b, C, 64, 64]` (unclamped; clamp to [0, 1] to show).
    pub fn forward(&self, z: Tensor<2>) -> Tensor<4> {
        let [b, _] = z.dims();
        let h = linear(&self.fc, z, Act::Relu).reshape([b, 256, 1, 1]);
        let h = conv_transpose2d(&self.deconv1, h, Act::Relu); // [b, 128, 5, 5]
        let h = conv_transpose2d(&self.deconv2, h, Act::Relu); // [b, 64, 13, 13]
        let h = conv_transpose2d(&self.deconv3, h, Act::Relu); // [b, 32, 30, 30]
        conv_transpose2d(&self.deconv4, h, Act::Identity) // [b, C, 64, 64]
    }
}

/// A ReLU multilayer perceptron (no activation after the last layer).
#[derive(Module, Debug)]
pub struct Mlp {
    layers: Vec<Linear>,
}

impl Mlp {
    /// Layer sizes from input to output, e.g. `[32, 200, 200, 200, 1]`.
    pub fn new(sizes: &[usize], device: &Device) -> Self {
        Self {
            layers: sizes
                .windows(2)
                .map(|w| LinearConfig::new(w[0], w[1]).init(device))
                .collect(),
        }
    }

    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let last = self.layers.len() - 1;
        let mut h = x;
        for (i, layer) in self.layers.iter().enumerate() {
            h = linear(layer, h, if i < last { Act::Relu } else { Act::Identity });
        }
        h
    }
}

/// Bounds of the dynamics members' log σ.
pub const LOG_STD_MIN: f32 = -10.0;
pub const LOG_STD_MAX: f32 = 2.0;

/// The ensemble of diagonal-Gaussian models of Δz given [z, a].
#[derive(Module, Debug)]
pub struct Dynamics {
    members: Vec<Mlp>,
}

impl Dynamics {
    pub fn len(&self) -> usize {
        self.members.len()
    }

    pub fn is_empty(&self) -> bool {
        self.members.is_empty()
    }

    /// Member `i`'s (mean, log σ) of Δz, each `[b, d]`.
    pub fn forward(&self, i: usize, z: Tensor<2>, a: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        let out = self.members[i].forward(Tensor::cat(vec![z, a], 1));
        let [_, two_d] = out.dims();
        let mut halves = out.split(two_d / 2, 1).into_iter();
        let mean = halves.next().expect("mean half");
        let log_std = halves
            .next()
            .expect("log std half")
            .clamp(LOG_STD_MIN, LOG_STD_MAX);
        (mean, log_std)
    }

    /// A sample of z′ = z + Δ from member `i`.
    pub fn sample(&self, i: usize, z: Tensor<2>, a: Tensor<2>) -> Tensor<2> {
        let (mean, log_std) = self.forward(i, z.clone(), a);
        let eps = mean.random_like(Distribution::Normal(0.0, 1.0));
        z + mean + log_std.exp() * eps
    }
}

/// Everything an actor plans with, as one module so it travels as one record.
#[derive(Module, Debug)]
pub struct Ls3Policy {
    pub encoder: Encoder,
    pub dynamics: Dynamics,
    /// The value network, the first member of the ensemble.
    pub value: Mlp,
    pub goal: Mlp,
    pub constraint: Mlp,
    pub safe_set: Mlp,
    /// The value ensemble's other members (empty: one value network, and
    /// the record and layout of a policy from before the ensemble).
    pub extra_values: Vec<Mlp>,
}

impl Ls3Policy {
    /// V(z): the mean over the value ensemble's members.
    pub fn value_mean(&self, z: Tensor<2>) -> Tensor<2> {
        let first = self.value.forward(z.clone());
        if self.extra_values.is_empty() {
            return first;
        }
        let n = 1 + self.extra_values.len();
        self.extra_values
            .iter()
            .fold(first, |acc, m| acc + m.forward(z.clone()))
            .div_scalar(n as f64)
    }
}

/// Layout hash of the policy a configuration builds.
pub fn policy_layout_hash(cfg: &NetsConfig, device: &Device) -> u64 {
    crate::layout_hash("ls3.policy", &cfg.policy(device))
}

/// z = μ + σ·ε with a fresh ε.
pub fn reparameterize(mu: Tensor<2>, log_std: Tensor<2>) -> Tensor<2> {
    let eps = mu.random_like(Distribution::Normal(0.0, 1.0));
    mu + log_std.exp() * eps
}

/// How the VAE's KL term is reduced over a batch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum KlReduction {
    /// Summed over the latent's dimensions, averaged over the batch (an
    /// effective β `latent` times the reference's; our runs before the
    /// fidelity pass).
    SumOverLatent,
    /// Averaged over batch × latent entries, as the authors' VAE does
    /// (docs/FIDELITY.md, "VAE loss").
    MeanOverEntries,
}

/// KL(N(μ, σ²) ‖ N(0, I)) per sample, reduced as `reduction` says.
pub fn kl_to_standard_normal(
    mu: Tensor<2>,
    log_std: Tensor<2>,
    reduction: KlReduction,
) -> Tensor<1> {
    let [b, d] = mu.dims();
    let per = mu.powf_scalar(2.0) + (log_std.clone() * 2.0).exp() - log_std * 2.0 - 1.0;
    let n = match reduction {
        KlReduction::SumOverLatent => b,
        KlReduction::MeanOverEntries => b * d,
    };
    per.sum().mul_scalar(0.5 / n as f64)
}

/// The β-VAE loss: pixel MSE (mean) of the reconstruction of `input`
/// against `target` + β·KL. `target` is `input` itself, or the uncropped
/// frames when `input` is their augmented crop (the reference's). Returns
/// (loss, mse, kl).
pub fn vae_loss(
    encoder: &Encoder,
    decoder: &Decoder,
    input: Tensor<4>,
    target: Tensor<4>,
    kl_weight: f64,
    reduction: KlReduction,
) -> (Tensor<1>, Tensor<1>, Tensor<1>) {
    let (mu, log_std) = encoder.forward(input);
    let z = reparameterize(mu.clone(), log_std.clone());
    let recon = decoder.forward(z);
    let mse = (recon - target).powf_scalar(2.0).mean();
    let kl = kl_to_standard_normal(mu, log_std, reduction);
    (mse.clone() + kl.clone().mul_scalar(kl_weight), mse, kl)
}

/// Gaussian negative log-likelihood of `target` under N(mean, σ²), averaged
/// over every element: (t − m)²/(2σ²) + log σ + ½ log 2π.
pub fn gaussian_nll(mean: Tensor<2>, log_std: Tensor<2>, target: Tensor<2>) -> Tensor<1> {
    let inv_var = (log_std.clone() * -2.0).exp();
    let sq = (target - mean).powf_scalar(2.0) * inv_var * 0.5;
    (sq + log_std)
        .mean()
        .add_scalar(0.5 * (2.0 * std::f64::consts::PI).ln())
}

/// Binary cross-entropy of `targets` in [0, 1] against `logits`, stable form:
/// max(x, 0) − x·y + log(1 + e^{−|x|}), averaged.
pub fn bce_with_logits(logits: Tensor<2>, targets: Tensor<2>) -> Tensor<1> {
    let pos = logits.clone().clamp_min(0.0);
    let soft = (logits.clone().abs().neg().exp()).log1p();
    (pos - logits * targets + soft).mean()
}

/// Smooth L1 (Huber, δ = 1), averaged.
pub fn smooth_l1(pred: Tensor<2>, target: Tensor<2>) -> Tensor<1> {
    smooth_l1_each(pred, target).mean()
}

/// SmoothL1 of each entry (β = 1).
fn smooth_l1_each(pred: Tensor<2>, target: Tensor<2>) -> Tensor<2> {
    let d = (pred - target).abs();
    let quad = d.clone().lower_elem(1.0).float();
    quad.clone() * d.clone().powf_scalar(2.0) * 0.5 + (quad.neg() + 1.0) * (d - 0.5)
}

/// SmoothL1 weighted 2τ where the target is above the prediction and
/// 2(1 − τ) where it is below: τ = 0.5 is [`smooth_l1`]; τ > 0.5 fits an
/// upper expectile of the targets, so where behaviours of different worth
/// pass through one state the fit leans to the better ones.
pub fn expectile_smooth_l1(pred: Tensor<2>, target: Tensor<2>, tau: f64) -> Tensor<1> {
    let above = target.clone().greater(pred.clone()).float();
    let weight = above * (4.0 * tau - 2.0) + (2.0 - 2.0 * tau);
    (weight * smooth_l1_each(pred, target)).mean()
}

/// The TD target y = 1[r ≠ 0]·(r + γ(1 − done)·V̄(z′)): zero at the goal, where
/// the reward is 0 and the task is over.
pub fn value_target(
    reward: Tensor<2>,
    done: Tensor<2>,
    next_value: Tensor<2>,
    discount: f64,
) -> Tensor<2> {
    let nonzero = reward.clone().equal_elem(0.0).bool_not().float();
    nonzero * (reward + (done.neg() + 1.0) * next_value * discount)
}

/// The safe set's recursive target max(1_S, γ_S·σ(f̄_S(z′))).
pub fn safe_set_target(in_safe_set: Tensor<2>, next_logit: Tensor<2>, gamma_s: f64) -> Tensor<2> {
    in_safe_set.max_pair(sigmoid(next_logit) * gamma_s)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t2(v: &[f32], rows: usize) -> Tensor<2> {
        let dev = Device::flex();
        Tensor::from_data(TensorData::new(v.to_vec(), [rows, v.len() / rows]), &dev)
    }

    fn scalar(t: Tensor<1>) -> f32 {
        t.into_scalar::<f32>()
    }

    fn vec(t: Tensor<2>) -> Vec<f32> {
        t.into_data().try_into_vec::<f32>().unwrap()
    }

    fn close(a: f32, b: f32) {
        assert!((a - b).abs() < 1e-5, "{a} vs {b}");
    }

    #[test]
    fn shapes_follow_the_spec() {
        let dev = Device::flex();
        let cfg = NetsConfig::new();
        let dec = cfg.decoder(&dev);
        let img = dec.forward(Tensor::zeros([2, 32], &dev));
        assert_eq!(img.dims(), [2, 3, 64, 64]);
        let nine = NetsConfig::new().with_channels(9).decoder(&dev);
        assert_eq!(
            nine.forward(Tensor::zeros([1, 32], &dev)).dims(),
            [1, 9, 64, 64]
        );
        let dynamics = cfg.dynamics(&dev);
        assert_eq!(dynamics.len(), 5);
        let (m, s) = dynamics.forward(3, Tensor::zeros([4, 32], &dev), Tensor::zeros([4, 2], &dev));
        assert_eq!((m.dims(), s.dims()), ([4, 32], [4, 32]));
        let layout = crate::parameter_layout(&cfg.new_head(&dev));
        let shapes: Vec<_> = layout.iter().map(|(_, s)| s.clone()).collect();
        assert_eq!(
            shapes,
            vec![
                vec![32, 200],
                vec![200],
                vec![200, 200],
                vec![200],
                vec![200, 200],
                vec![200],
                vec![200, 1],
                vec![1]
            ]
        );
    }

    #[derive(Module, Debug)]
    struct Before {
        a: Mlp,
    }

    #[derive(Module, Debug)]
    struct After {
        a: Mlp,
        extra: Vec<Mlp>,
    }

    #[test]
    fn a_record_from_before_the_value_ensemble_loads_with_no_extra_members() {
        let dev = Device::flex();
        let cfg = NetsConfig::new().with_head_hidden(8).with_head_layers(1);
        let before = Before {
            a: cfg.new_head(&dev),
        };
        let bytes = crate::save_module(&before);
        let fresh = After {
            a: cfg.new_head(&dev),
            extra: vec![],
        };
        assert_eq!(
            crate::layout_hash("x", &fresh),
            crate::layout_hash("x", &before),
            "no extra member, no change of layout"
        );
        let after = crate::load_module(fresh, &bytes, &dev).unwrap();
        assert_eq!(crate::save_module(&after.a), crate::save_module(&before.a));
        // With members the layout differs, so a snapshot of one is refused by the other.
        let more = After {
            a: cfg.new_head(&dev),
            extra: vec![cfg.new_head(&dev)],
        };
        assert_ne!(
            crate::layout_hash("x", &more),
            crate::layout_hash("x", &before)
        );
    }

    #[test]
    fn the_planners_value_is_the_mean_of_the_ensemble() {
        let dev = Device::flex();
        let cfg = NetsConfig::new()
            .with_head_hidden(8)
            .with_head_layers(1)
            .with_value_members(3);
        let p = cfg.policy(&dev);
        assert_eq!(p.extra_values.len(), 2);
        let z = Tensor::<2>::random([4, 32], Distribution::Default, &dev);
        let read = |t: Tensor<2>| t.into_data().try_into_vec::<f32>().unwrap();
        let each: Vec<Vec<f32>> = std::iter::once(&p.value)
            .chain(&p.extra_values)
            .map(|m| read(m.forward(z.clone())))
            .collect();
        for (i, v) in read(p.value_mean(z)).into_iter().enumerate() {
            let mean = each.iter().map(|m| m[i]).sum::<f32>() / 3.0;
            assert!((v - mean).abs() < 1e-6, "{v} {mean}");
        }
        assert!(NetsConfig::new().policy(&dev).extra_values.is_empty());
    }

    #[test]
    fn kl_and_vae_loss_by_hand() {
        let sum = KlReduction::SumOverLatent;
        // μ = 1, log σ = 0 on 2 dims: ½·(1 + 1 − 0 − 1)·2 = 1 per sample.
        close(
            scalar(kl_to_standard_normal(
                t2(&[1.0, 1.0], 1),
                t2(&[0.0, 0.0], 1),
                sum,
            )),
            1.0,
        );
        // The reference's mean over entries: the same sum over 2 dims / 2.
        close(
            scalar(kl_to_standard_normal(
                t2(&[1.0, 1.0], 1),
                t2(&[0.0, 0.0], 1),
                KlReduction::MeanOverEntries,
            )),
            0.5,
        );
        // μ = 0, log σ = ln 2: ½·(4 − 2 ln 2 − 1) per dim.
        let l = 2f32.ln();
        close(
            scalar(kl_to_standard_normal(t2(&[0.0], 1), t2(&[l], 1), sum)),
            0.5 * (4.0 - 2.0 * l - 1.0),
        );
        // The full loss is MSE + β·KL of its own parts.
        let dev = Device::flex();
        let cfg = NetsConfig::new();
        let x = Tensor::<4>::random([2, 3, 64, 64], Distribution::Default, &dev);
        let (enc, dec) = (cfg.encoder(&dev), cfg.decoder(&dev));
        let (loss, mse, kl) = vae_loss(&enc, &dec, x.clone(), x.clone(), 0.5, sum);
        let (loss, mse, kl) = (scalar(loss), scalar(mse), scalar(kl));
        assert!(mse > 0.0 && kl >= 0.0);
        close(loss, mse + 0.5 * kl);
        // Against another target the MSE is that target's.
        dev.seed(3);
        let (_, mse_self, _) = vae_loss(&enc, &dec, x.clone(), x.clone(), 0.5, sum);
        dev.seed(3);
        let (_, mse_zero, _) = vae_loss(&enc, &dec, x.clone(), x.zeros_like(), 0.5, sum);
        assert!((scalar(mse_self) - scalar(mse_zero)).abs() > 1e-3);
    }

    #[test]
    fn gaussian_nll_by_hand() {
        let half_log_2pi = 0.5 * (2.0 * std::f32::consts::PI).ln();
        // Δ = 1 from mean 0 with σ = 1: ½ + 0 + ½ log 2π.
        close(
            scalar(gaussian_nll(t2(&[0.0], 1), t2(&[0.0], 1), t2(&[1.0], 1))),
            0.5 + half_log_2pi,
        );
        // σ = e: (2²)/(2e²) + 1 + ½ log 2π.
        let e = std::f32::consts::E;
        close(
            scalar(gaussian_nll(t2(&[1.0], 1), t2(&[1.0], 1), t2(&[3.0], 1))),
            4.0 / (2.0 * e * e) + 1.0 + half_log_2pi,
        );
    }

    #[test]
    fn bce_and_smooth_l1_by_hand() {
        let ln2 = 2f32.ln();
        close(
            scalar(bce_with_logits(t2(&[0.0, 0.0], 2), t2(&[1.0, 0.0], 2))),
            ln2,
        );
        // Logit 3, target 1: log(1 + e⁻³); logit −2, target 1: 2 + log(1 + e⁻²).
        let want = ((1.0 + (-3f32).exp()).ln() + 2.0 + (1.0 + (-2f32).exp()).ln()) / 2.0;
        close(
            scalar(bce_with_logits(t2(&[3.0, -2.0], 2), t2(&[1.0, 1.0], 2))),
            want,
        );
        // Large logits stay finite.
        let big = scalar(bce_with_logits(t2(&[80.0, -80.0], 2), t2(&[0.0, 1.0], 2)));
        close(big, 80.0);
        // |d| = 0.5 → 0.125; |d| = 2 → 1.5.
        close(
            scalar(smooth_l1(t2(&[0.5, 2.0], 2), t2(&[0.0, 0.0], 2))),
            (0.125 + 1.5) / 2.0,
        );
    }

    #[test]
    fn the_expectile_loss_weights_targets_above_by_2_tau_and_below_by_2_1_minus_tau() {
        let (pred, target) = (|| t2(&[0.0, 0.0], 2), || t2(&[0.5, -2.0], 2));
        let plain = scalar(smooth_l1(pred(), target()));
        close(scalar(expectile_smooth_l1(pred(), target(), 0.5)), plain);
        // Above by 0.5 (0.125) weighs 1.8, below by 2 (1.5) weighs 0.2.
        close(
            scalar(expectile_smooth_l1(pred(), target(), 0.9)),
            (1.8 * 0.125 + 0.2 * 1.5) / 2.0,
        );
    }

    #[test]
    fn value_target_is_zero_at_the_goal_and_bootstraps_elsewhere() {
        let y = vec(value_target(
            t2(&[0.0, -1.0, -1.0], 3),
            t2(&[1.0, 0.0, 1.0], 3),
            t2(&[-5.0, -5.0, -5.0], 3),
            0.99,
        ));
        assert_eq!(y[0], 0.0);
        close(y[1], -1.0 - 0.99 * 5.0);
        close(y[2], -1.0);
    }

    #[test]
    fn safe_set_target_is_the_max_of_label_and_discounted_successor() {
        // In the set: 1 whatever the successor; outside: γ_S·σ(logit).
        let y = vec(safe_set_target(
            t2(&[1.0, 0.0, 0.0], 3),
            t2(&[-9.0, 0.0, 100.0], 3),
            0.3,
        ));
        close(y[0], 1.0);
        close(y[1], 0.15);
        close(y[2], 0.3);
    }

    #[test]
    fn dynamics_log_std_is_bounded_and_samples_move_from_z() {
        let dev = Device::flex();
        dev.seed(1);
        let d = NetsConfig::new().with_ensemble(2).dynamics(&dev);
        let z = Tensor::<2>::random([8, 32], Distribution::Normal(0.0, 100.0), &dev);
        let a = Tensor::<2>::random([8, 2], Distribution::Normal(0.0, 100.0), &dev);
        let (_, s) = d.forward(0, z.clone(), a.clone());
        assert!(
            vec(s)
                .iter()
                .all(|v| (LOG_STD_MIN..=LOG_STD_MAX).contains(v))
        );
        assert_eq!(d.sample(1, z, a).dims(), [8, 32]);
    }
}
