//! Safe SLAC models (`../shared/spec/safe-slac.md`): the latent variable
//! model with its cost head ([`LatentModel`], [`latent_loss`]), the actor,
//! twin critics and safety critic on the latent state ([`Actor`],
//! [`Critic`]), the losses they need, and the Lagrange multiplier
//! ([`lagrange`]), the update steps ([`train`]) and what actors run
//! ([`acting`]). The learner's `safe-slac` mode drives them.

pub mod acting;
pub mod bench;
pub mod lagrange;
pub mod schedule;
pub mod train;

use burn::module::Param;
use burn::nn::conv::{Conv2d, Conv2dConfig, ConvTranspose2d, ConvTranspose2dConfig};
use burn::nn::{Linear, LinearConfig, PaddingConfig2d};
use burn::prelude::*;
use burn::tensor::Distribution;
use burn::tensor::activation::{log_sigmoid, softplus};
use safepix_kernels::{Act, conv_transpose2d, conv2d};

/// z1 ∈ R³², z2 ∈ R²⁰⁰, the encoder's feature ∈ R²⁰⁰.
pub const Z1: usize = 32;
pub const Z2: usize = 200;
pub const FEATURE: usize = 200;
/// Hidden width of every head.
pub const HIDDEN: usize = 256;
/// The decoder's fixed pixel variance.
pub const PIXEL_VARIANCE: f64 = 0.4;
/// Weight of the cost head's loss and of its positive class.
pub const COST_LOSS_WEIGHT: f64 = 30.0;
pub const COST_POS_WEIGHT: f64 = 100.0;
/// Bounds of the actor's log σ.
pub const ACTOR_LOG_STD: (f64, f64) = (-20.0, 2.0);

/// Xavier-uniform weights U(−a, a), a = √(6 / (fan_in + fan_out)) (for a
/// convolution, fans count kernel positions), zero bias: the reference's init.
fn xavier<const D: usize>(
    weight: Param<Tensor<D>>,
    bias: Option<Param<Tensor<1>>>,
    fans: usize,
) -> (Param<Tensor<D>>, Option<Param<Tensor<1>>>) {
    let a = (6.0 / fans as f64).sqrt();
    // `map` keeps a parameter's training state but not the new tensor's
    // autodiff tracking: ask for it again.
    (
        weight
            .map(|w| w.random_like(Distribution::Uniform(-a, a)))
            .set_require_grad(true),
        bias.map(|b| b.map(|t| t.zeros_like()).set_require_grad(true)),
    )
}

fn linear(i: usize, o: usize, device: &Device) -> Linear {
    let mut l = LinearConfig::new(i, o).init(device);
    (l.weight, l.bias) = xavier(l.weight, l.bias, i + o);
    l
}

/// Sizes of the model (the spec's by default; tests shrink them).
#[derive(Config, Debug, PartialEq)]
pub struct SlacConfig {
    #[config(default = 2)]
    pub action_dim: usize,
    #[config(default = 32)]
    pub z1: usize,
    #[config(default = 200)]
    pub z2: usize,
    #[config(default = 200)]
    pub feature: usize,
    #[config(default = 256)]
    pub hidden: usize,
    /// Base width of the convolutions: the encoder has c, 2c, 4c, 8c
    /// channels, the decoder 8c, 4c, 2c, c (the spec's c = 32).
    #[config(default = 32)]
    pub channels: usize,
}

/// Network sizes by preset: `paper` is the spec's; `cpu` and `smoke` are
/// reduced so 2 cores can train them (see docs/SAFE-SLAC.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SlacPreset {
    /// Tiny networks for tests and CI: seconds per hundred updates.
    Smoke,
    /// A quarter-width encoder and decoder, z = 16 + 64, hidden 128.
    Cpu,
    /// The spec's sizes.
    Paper,
}

impl SlacPreset {
    pub fn name(self) -> &'static str {
        match self {
            Self::Smoke => "smoke",
            Self::Cpu => "cpu",
            Self::Paper => "paper",
        }
    }

    pub fn parse(name: &str) -> Option<Self> {
        [Self::Smoke, Self::Cpu, Self::Paper]
            .into_iter()
            .find(|p| p.name() == name)
    }

    pub fn config(self, action_dim: usize) -> SlacConfig {
        let c = SlacConfig::new().with_action_dim(action_dim);
        match self {
            Self::Smoke => c
                .with_channels(4)
                .with_feature(16)
                .with_z1(4)
                .with_z2(8)
                .with_hidden(16),
            Self::Cpu => c
                .with_channels(8)
                .with_feature(64)
                .with_z1(16)
                .with_z2(64)
                .with_hidden(128),
            Self::Paper => c,
        }
    }
}

impl SlacConfig {
    pub fn z(&self) -> usize {
        self.z1 + self.z2
    }
}

/// An MLP with `act` after every hidden layer (none after the last).
#[derive(Module, Debug)]
pub struct Mlp {
    layers: Vec<Linear>,
    /// Negative slope of a leaky ReLU; `None` = ELU.
    leaky: Option<f64>,
}

impl Mlp {
    pub fn elu(sizes: &[usize], device: &Device) -> Self {
        Self::new(sizes, None, device)
    }

    pub fn leaky(sizes: &[usize], device: &Device) -> Self {
        Self::new(sizes, Some(0.2), device)
    }

    fn new(sizes: &[usize], leaky: Option<f64>, device: &Device) -> Self {
        Self {
            layers: sizes
                .windows(2)
                .map(|w| linear(w[0], w[1], device))
                .collect(),
            leaky,
        }
    }

    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let last = self.layers.len() - 1;
        let hidden = match self.leaky {
            Some(s) => Act::LeakyRelu(s as f32),
            None => Act::Elu,
        };
        let mut h = x;
        for (i, layer) in self.layers.iter().enumerate() {
            h = safepix_kernels::linear(layer, h, if i < last { hidden } else { Act::Identity });
        }
        h
    }

    /// Sets the output layer's bias to `value` (the safety critic's init).
    pub fn with_output_bias(mut self, value: f64) -> Self {
        let last = self.layers.last_mut().expect("an MLP has layers");
        last.bias = last.bias.take().map(|b| {
            b.map(|t| t.zeros_like().add_scalar(value))
                .set_require_grad(true)
        });
        self
    }
}

/// A diagonal Gaussian head: input → 256 → 256 → (μ, σ), σ = softplus + 1e-5.
#[derive(Module, Debug)]
pub struct GaussianHead {
    mlp: Mlp,
}

impl GaussianHead {
    pub fn new(input: usize, hidden: usize, output: usize, device: &Device) -> Self {
        Self {
            mlp: Mlp::elu(&[input, hidden, hidden, 2 * output], device),
        }
    }

    pub fn forward(&self, x: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        let out = self.mlp.forward(x);
        let [b, two] = out.dims();
        let mean = out.clone().slice([0..b, 0..two / 2]);
        let std = softplus(out.slice([0..b, two / 2..two]), 1.0).add_scalar(1e-5);
        (mean, std)
    }
}

/// The encoder: five convolutions with ELU after each, 64 → 32 → 16 → 8 → 4 → 1.
#[derive(Module, Debug)]
pub struct SlacEncoder {
    convs: Vec<Conv2d>,
}

impl SlacEncoder {
    pub fn new(feature: usize, c: usize, device: &Device) -> Self {
        let conv = |i: usize, o: usize, k: usize, s, p| {
            let mut c = Conv2dConfig::new([i, o], [k, k])
                .with_stride([s, s])
                .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
                .init(device);
            (c.weight, c.bias) = xavier(c.weight, c.bias, (i + o) * k * k);
            c
        };
        let convs = vec![
            conv(3, c, 5, 2, 2),
            conv(c, 2 * c, 3, 2, 1),
            conv(2 * c, 4 * c, 3, 2, 1),
            conv(4 * c, 8 * c, 3, 2, 1),
            conv(8 * c, feature, 4, 1, 0),
        ];
        Self { convs }
    }

    /// Pixels / 255 `[b, 3, 64, 64]` → features `[b, feature]`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<2> {
        let mut h = x;
        for c in &self.convs {
            h = conv2d(c, h, Act::Elu);
        }
        let [b, f, _, _] = h.dims();
        h.reshape([b, f])
    }
}

/// The decoder: z `[b, 232]` → the mean image `[b, 3, 64, 64]`.
#[derive(Module, Debug)]
pub struct SlacDecoder {
    deconvs: Vec<ConvTranspose2d>,
}

impl SlacDecoder {
    pub fn new(z: usize, c: usize, device: &Device) -> Self {
        let deconv = |i: usize, o: usize, k: usize, s, p, op| {
            let mut d = ConvTranspose2dConfig::new([i, o], [k, k])
                .with_stride([s, s])
                .with_padding([p, p])
                .with_padding_out([op, op])
                .init(device);
            (d.weight, d.bias) = xavier(d.weight, d.bias, (i + o) * k * k);
            d
        };
        Self {
            deconvs: vec![
                deconv(z, 8 * c, 4, 1, 0, 0),
                deconv(8 * c, 4 * c, 3, 2, 1, 1),
                deconv(4 * c, 2 * c, 3, 2, 1, 1),
                deconv(2 * c, c, 3, 2, 1, 1),
                deconv(c, 3, 5, 2, 2, 1),
            ],
        }
    }

    /// z `[b, z]` → the mean image `[b, 3, 64, 64]`, LeakyReLU(0.2) after
    /// every layer but the last, and after the last too when `output_leaky`
    /// (the reference's decoder; `slac.decoder_output_leaky`).
    pub fn forward(&self, z: Tensor<2>, output_leaky: bool) -> Tensor<4> {
        let [b, d] = z.dims();
        let mut h = z.reshape([b, d, 1, 1]); // [b, z, 1, 1]
        let last = self.deconvs.len() - 1;
        for (i, d) in self.deconvs.iter().enumerate() {
            let act = if i < last || output_leaky {
                Act::LeakyRelu(0.2)
            } else {
                Act::Identity
            };
            h = conv_transpose2d(d, h, act);
        }
        h
    }
}

/// The latent variable model with reward and cost heads.
#[derive(Module, Debug)]
pub struct LatentModel {
    pub encoder: SlacEncoder,
    pub decoder: SlacDecoder,
    /// p(z2₀ | z1₀) = q(z2₀ | z1₀).
    pub z2_first: GaussianHead,
    /// p(z1ₜ | z2ₜ₋₁, aₜ₋₁).
    pub z1_prior: GaussianHead,
    /// p(z2ₜ | z1ₜ, z2ₜ₋₁, aₜ₋₁) = q(…).
    pub z2_next: GaussianHead,
    /// q(z1₀ | f₀).
    pub z1_first_post: GaussianHead,
    /// q(z1ₜ | fₜ, z2ₜ₋₁, aₜ₋₁).
    pub z1_post: GaussianHead,
    /// p(rₜ | zₜ, aₜ, zₜ₊₁).
    pub reward: GaussianHead,
    /// Logit of p(cₜ > 0 | zₜ, aₜ, zₜ₊₁).
    pub cost: Mlp,
}

impl SlacConfig {
    pub fn latent_model(&self, device: &Device) -> LatentModel {
        let (a, z1, z2, f, h) = (self.action_dim, self.z1, self.z2, self.feature, self.hidden);
        let z = z1 + z2;
        LatentModel {
            encoder: SlacEncoder::new(f, self.channels, device),
            decoder: SlacDecoder::new(z, self.channels, device),
            z2_first: GaussianHead::new(z1, h, z2, device),
            z1_prior: GaussianHead::new(z2 + a, h, z1, device),
            z2_next: GaussianHead::new(z1 + z2 + a, h, z2, device),
            z1_first_post: GaussianHead::new(f, h, z1, device),
            z1_post: GaussianHead::new(f + z2 + a, h, z1, device),
            reward: GaussianHead::new(2 * z + a, h, 1, device),
            cost: Mlp::elu(&[2 * z + a, h, h, 1], device),
        }
    }
}

/// μ + σ·ε.
pub fn sample(mean: Tensor<2>, std: Tensor<2>) -> Tensor<2> {
    let eps = mean.random_like(Distribution::Normal(0.0, 1.0));
    mean + std * eps
}

/// KL(N(μ_q, σ_q²) ‖ N(μ_p, σ_p²)) of diagonal Gaussians, summed over
/// dimensions, per row: log(σ_p/σ_q) + (σ_q² + (μ_q − μ_p)²)/(2σ_p²) − ½.
pub fn kl_diag(
    mean_q: Tensor<2>,
    std_q: Tensor<2>,
    mean_p: Tensor<2>,
    std_p: Tensor<2>,
) -> Tensor<1> {
    let var_p = std_p.clone().powf_scalar(2.0);
    let per = (std_p.log() - std_q.clone().log())
        + (std_q.powf_scalar(2.0) + (mean_q - mean_p).powf_scalar(2.0)) / (var_p * 2.0)
        - 0.5;
    per.sum_dim(1).squeeze_dim::<1>(1)
}

/// −log N(x; mean, σ²) summed over dimensions, per row.
pub fn gaussian_nll_sum(x: Tensor<2>, mean: Tensor<2>, std: Tensor<2>) -> Tensor<1> {
    let [_, d] = x.dims();
    let z = (x - mean) / std.clone();
    (z.powf_scalar(2.0) * 0.5 + std.log())
        .sum_dim(1)
        .squeeze_dim::<1>(1)
        .add_scalar(0.5 * d as f64 * (2.0 * std::f64::consts::PI).ln())
}

/// −log N(x; mean, variance·I) summed over dimensions, per row, for a fixed
/// variance: Σ (x − mean)²/(2·variance) + ½·d·log(2π·variance). The same
/// value as [`gaussian_nll_sum`] with a constant σ, in two passes over the
/// data instead of seven and no logarithm per element (it runs over every
/// pixel of every frame).
pub fn fixed_variance_nll_sum(x: Tensor<2>, mean: Tensor<2>, variance: f64) -> Tensor<1> {
    let [_, d] = x.dims();
    (x - mean)
        .powf_scalar(2.0)
        .sum_dim(1)
        .squeeze_dim::<1>(1)
        .mul_scalar(0.5 / variance)
        .add_scalar(0.5 * d as f64 * (2.0 * std::f64::consts::PI * variance).ln())
}

/// −[w·b·log p + (1 − b)·log(1 − p)] with p = σ(logit), per row (one logit).
pub fn weighted_bernoulli_nll(logits: Tensor<2>, targets: Tensor<2>, pos_weight: f64) -> Tensor<1> {
    let log_p = log_sigmoid(logits.clone());
    let log_not_p = log_sigmoid(logits.neg());
    let nll = -(targets.clone() * log_p * pos_weight + (targets.neg() + 1.0) * log_not_p);
    nll.sum_dim(1).squeeze_dim::<1>(1)
}

/// log π(a | z) of a = tanh(u), u ~ N(μ, σ²), per row: the Gaussian
/// log-density of u minus Σ log(1 − tanh²u), the latter in the stable form
/// 2·(log 2 − u − softplus(−2u)).
pub fn tanh_gaussian_log_prob(u: Tensor<2>, mean: Tensor<2>, log_std: Tensor<2>) -> Tensor<1> {
    let [_, d] = u.dims();
    let z = (u.clone() - mean) / log_std.clone().exp();
    let gauss = (z.powf_scalar(2.0) * -0.5 - log_std)
        .sum_dim(1)
        .squeeze_dim::<1>(1)
        .sub_scalar(0.5 * d as f64 * (2.0 * std::f64::consts::PI).ln());
    let correction = ((u.clone().neg() + std::f64::consts::LN_2) - softplus(u * -2.0, 1.0)) * 2.0;
    gauss - correction.sum_dim(1).squeeze_dim::<1>(1)
}

/// What [`latent_loss`] returns: the loss and its four terms (batch means).
#[derive(Debug)]
pub struct LatentLoss {
    pub loss: Tensor<1>,
    pub kl: Tensor<1>,
    pub image: Tensor<1>,
    pub reward: Tensor<1>,
    pub cost: Tensor<1>,
}

/// The latent model's loss on a batch of windows: `frames` `[b, T+1, 3, 64, 64]`
/// in [0, 1], `actions` `[b, T, |A|]`, `rewards` and `costs` `[b, T]`. Sum
/// over time and dimensions, mean over the batch: Σ KL(q(z1ₜ) ‖ p(z1ₜ)) +
/// Σ −log N(xₜ; D(zₜ), 0.4) + Σ −log N(rₜ; μ_r, σ_r²) + 30·Σ weighted
/// Bernoulli(1[cₜ > 0]). `decoder_output_leaky`: see [`SlacDecoder::forward`].
pub fn latent_loss(
    m: &LatentModel,
    frames: Tensor<5>,
    actions: Tensor<3>,
    rewards: Tensor<2>,
    costs: Tensor<2>,
    decoder_output_leaky: bool,
) -> LatentLoss {
    let [b, t1, c, h, w] = frames.dims();
    let t = t1 - 1;
    let features = m.encoder.forward(frames.clone().reshape([b * t1, c, h, w]));
    let [_, f] = features.dims();
    let features = features.reshape([b, t1, f]);
    let feature_at = |k: usize| features.clone().slice_dim(1, k..k + 1).squeeze_dim::<2>(1);
    let action_at = |k: usize| actions.clone().slice_dim(1, k..k + 1).squeeze_dim::<2>(1);

    // Posterior rollout and the KL of z1 against its prior.
    let first = m.posterior_step(feature_at(0), None);
    let mut kl = kl_diag(
        first.mean.clone(),
        first.std.clone(),
        first.mean.zeros_like(),
        first.std.ones_like(),
    );
    let mut z2 = first.z2.clone();
    let mut zs = vec![first.z()];
    for k in 1..t1 {
        let a = action_at(k - 1);
        let (mp, sp) = m
            .z1_prior
            .forward(Tensor::cat(vec![z2.clone(), a.clone()], 1));
        let step = m.posterior_step(feature_at(k), Some((z2, a)));
        kl = kl + kl_diag(step.mean.clone(), step.std.clone(), mp, sp);
        z2 = step.z2.clone();
        zs.push(step.z());
    }

    // Images: fixed-variance Gaussian likelihood of every frame.
    let zd = zs[0].dims()[1];
    let z_all = Tensor::stack::<3>(zs.clone(), 1).reshape([b * t1, zd]);
    let recon = m
        .decoder
        .forward(z_all, decoder_output_leaky) // [b·(T+1), 3, 64, 64]
        .reshape([b, t1 * c * h * w]);
    let target = frames.reshape([b, t1 * c * h * w]);
    let image = fixed_variance_nll_sum(target, recon, PIXEL_VARIANCE);

    // Reward and cost of each transition from (zₜ, aₜ, zₜ₊₁).
    let mut inputs = Vec::with_capacity(t);
    for k in 0..t {
        inputs.push(Tensor::cat(
            vec![zs[k].clone(), action_at(k), zs[k + 1].clone()],
            1,
        ));
    }
    let xd = inputs[0].dims()[1];
    let x = Tensor::stack::<3>(inputs, 1).reshape([b * t, xd]);
    let (rm, rs) = m.reward.forward(x.clone());
    let reward = gaussian_nll_sum(
        rewards.clone().reshape([b, t]),
        rm.reshape([b, t]),
        rs.reshape([b, t]),
    );
    let hit = costs.greater_elem(0.0).float().reshape([b * t, 1]);
    let cost = weighted_bernoulli_nll(m.cost.forward(x), hit, COST_POS_WEIGHT)
        .reshape([b, t])
        .sum_dim(1)
        .squeeze_dim::<1>(1);

    let (kl, image, reward, cost) = (kl.mean(), image.mean(), reward.mean(), cost.mean());
    LatentLoss {
        loss: kl.clone()
            + image.clone()
            + reward.clone()
            + cost.clone().mul_scalar(COST_LOSS_WEIGHT),
        kl,
        image,
        reward,
        cost,
    }
}

/// The actor side's online filter (`safe-slac.md`, "Online filtering"): z of
/// the newest frame given the previous step's z2 and action (`None` at an
/// episode's first step). Inference only: call it on a non-autodiff model.
pub fn filter_step(
    m: &LatentModel,
    frame: Tensor<4>,
    previous: Option<(Tensor<2>, Tensor<2>)>,
) -> (Tensor<2>, Tensor<2>) {
    let step = m.posterior_step(m.encoder.forward(frame), previous);
    (step.z(), step.z2)
}

/// One step of the posterior rollout: z1 ~ q(z1 | features, z2, a) (q(z1 |
/// features) at a window's or an episode's first frame), then z2 ~ p(z2 |
/// z1, z2, a) (p(z2 | z1) first), and q's mean and std for the KL.
#[derive(Debug, Clone)]
pub struct PosteriorStep {
    pub z1: Tensor<2>,
    pub z2: Tensor<2>,
    pub mean: Tensor<2>,
    pub std: Tensor<2>,
}

impl PosteriorStep {
    /// z = (z1, z2).
    pub fn z(&self) -> Tensor<2> {
        Tensor::cat(vec![self.z1.clone(), self.z2.clone()], 1)
    }
}

impl LatentModel {
    /// The one posterior step the latent loss, the actors' filter
    /// ([`filter_step`]) and SAC's latents (`SlacTrainer::last_latents`)
    /// all take: from an encoded frame's `features` and the previous step's
    /// (z2, a), `None` at the first frame.
    pub fn posterior_step(
        &self,
        features: Tensor<2>,
        previous: Option<(Tensor<2>, Tensor<2>)>,
    ) -> PosteriorStep {
        match previous {
            None => {
                let (mean, std) = self.z1_first_post.forward(features);
                let z1 = sample(mean.clone(), std.clone());
                let (m2, s2) = self.z2_first.forward(z1.clone());
                PosteriorStep {
                    z2: sample(m2, s2),
                    z1,
                    mean,
                    std,
                }
            }
            Some((z2, a)) => {
                let (mean, std) = self
                    .z1_post
                    .forward(Tensor::cat(vec![features, z2.clone(), a.clone()], 1));
                let z1 = sample(mean.clone(), std.clone());
                let (m2, s2) = self
                    .z2_next
                    .forward(Tensor::cat(vec![z1.clone(), z2, a], 1));
                PosteriorStep {
                    z2: sample(m2, s2),
                    z1,
                    mean,
                    std,
                }
            }
        }
    }
}

/// The actor: z → 256 → 256 → (μ, log σ) of a tanh-squashed Gaussian.
#[derive(Module, Debug)]
pub struct Actor {
    mlp: Mlp,
}

impl Actor {
    pub fn new(cfg: &SlacConfig, device: &Device) -> Self {
        Self {
            mlp: Mlp::leaky(
                &[cfg.z(), cfg.hidden, cfg.hidden, 2 * cfg.action_dim],
                device,
            ),
        }
    }

    /// (μ, log σ clamped to [−20, 2]).
    pub fn forward(&self, z: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        let out = self.mlp.forward(z);
        let [b, two] = out.dims();
        let mean = out.clone().slice([0..b, 0..two / 2]);
        let log_std = out
            .slice([0..b, two / 2..two])
            .clamp(ACTOR_LOG_STD.0, ACTOR_LOG_STD.1);
        (mean, log_std)
    }

    /// A sampled action in (−1, 1)^|A| and its log π.
    pub fn sample(&self, z: Tensor<2>) -> (Tensor<2>, Tensor<1>) {
        let (mean, log_std) = self.forward(z);
        let u = sample(mean.clone(), log_std.clone().exp());
        let log_pi = tanh_gaussian_log_prob(u.clone(), mean, log_std);
        (u.tanh(), log_pi)
    }
}

/// Q(z, a) or C(z, a): (z, a) → 256 → 256 → 1.
#[derive(Module, Debug)]
pub struct Critic {
    mlp: Mlp,
}

impl Critic {
    pub fn new(cfg: &SlacConfig, device: &Device) -> Self {
        Self {
            mlp: Mlp::leaky(
                &[cfg.z() + cfg.action_dim, cfg.hidden, cfg.hidden, 1],
                device,
            ),
        }
    }

    /// The safety critic, its output bias at d(1 − γ_c^T)/((1 − γ_c)T).
    pub fn safety(
        cfg: &SlacConfig,
        budget: f64,
        gamma: f64,
        horizon: usize,
        device: &Device,
    ) -> Self {
        Self {
            mlp: Self::new(cfg, device)
                .mlp
                .with_output_bias(safety_bias(budget, gamma, horizon)),
        }
    }

    pub fn forward(&self, z: Tensor<2>, a: Tensor<2>) -> Tensor<2> {
        self.mlp.forward(Tensor::cat(vec![z, a], 1))
    }
}

/// The safety critic's initial output: the discounted cost of spending the
/// budget evenly, d(1 − γ^T)/((1 − γ)T).
pub fn safety_bias(budget: f64, gamma: f64, horizon: usize) -> f64 {
    budget * (1.0 - gamma.powi(horizon as i32)) / ((1.0 - gamma) * horizon as f64)
}

#[cfg(test)]
mod tests;
