//! LS³ models (`../shared/spec/ls3.md`): the β-VAE encoder (whose initial
//! weights the pipeline publishes as its first snapshot) here, the decoder,
//! dynamics ensemble and heads with their losses in [`nets`], the update
//! steps in [`train`], the chance-constrained CEM planner in [`cem`].

pub mod bench;
pub mod cem;
pub mod nets;
pub mod planning;
pub mod preset;
pub mod train;

use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;
use safepix_kernels::{Act, conv2d, linear};

/// Latent size d.
pub const LATENT: usize = 32;

/// Hyperparameters of the encoder.
#[derive(Config, Debug)]
pub struct EncoderConfig {
    /// Input channels: 3 (one RGB frame) or 9 (Reacher: 3 stacked frames).
    #[config(default = 3)]
    pub channels: usize,
    /// Latent size d.
    #[config(default = 32)]
    pub latent: usize,
}

/// The β-VAE encoder: four strided convolutions, ReLU after each
/// (64 → 31 → 10 → 4 → 1), then linear heads for μ and log σ.
#[derive(Module, Debug)]
pub struct Encoder {
    conv1: Conv2d,
    conv2: Conv2d,
    conv3: Conv2d,
    conv4: Conv2d,
    mu: Linear,
    log_std: Linear,
}

impl EncoderConfig {
    pub fn init(&self, device: &Device) -> Encoder {
        Encoder {
            conv1: Conv2dConfig::new([self.channels, 32], [4, 4])
                .with_stride([2, 2])
                .init(device),
            conv2: Conv2dConfig::new([32, 64], [4, 4])
                .with_stride([3, 3])
                .init(device),
            conv3: Conv2dConfig::new([64, 128], [4, 4])
                .with_stride([2, 2])
                .init(device),
            conv4: Conv2dConfig::new([128, 256], [4, 4])
                .with_stride([2, 2])
                .init(device),
            mu: LinearConfig::new(256, self.latent).init(device),
            log_std: LinearConfig::new(256, self.latent).init(device),
        }
    }
}

impl Encoder {
    /// The default encoder (3 channels, d = 32).
    pub fn init(device: &Device) -> Self {
        EncoderConfig::new().init(device)
    }

    /// Pixels in [0, 1] → (μ, log σ).
    pub fn forward(&self, x: Tensor<4>) -> (Tensor<2>, Tensor<2>) {
        let h = conv2d(&self.conv1, x, Act::Relu); // [b, 32, 31, 31]
        let h = conv2d(&self.conv2, h, Act::Relu); // [b, 64, 10, 10]
        let h = conv2d(&self.conv3, h, Act::Relu); // [b, 128, 4, 4]
        let h = conv2d(&self.conv4, h, Act::Relu); // [b, 256, 1, 1]
        let [b, c, hh, ww] = h.dims();
        let h = h.reshape([b, c * hh * ww]); // [b, 256]
        (
            linear(&self.mu, h.clone(), Act::Identity),
            linear(&self.log_std, h, Act::Identity),
        ) // [b, 32] each
    }
}

/// Layout hash of the default encoder.
pub fn encoder_layout_hash(device: &Device) -> u64 {
    crate::layout_hash("ls3.encoder", &Encoder::init(device))
}

/// Stacks of 64×64 RGB8 frames (HWC each, oldest first) → a
/// `[b, 3·stack, 64, 64]` tensor in [0, 1] (no augmentation).
pub fn stacks_to_tensor(stacks: &[Vec<&[u8]>], device: &Device) -> Tensor<4> {
    let k = stacks.first().map_or(1, Vec::len);
    let mut data = Vec::with_capacity(stacks.len() * 3 * k * 64 * 64);
    for stack in stacks {
        for frame in stack {
            for c in 0..3 {
                data.extend((0..64 * 64).map(|p| f32::from(frame[p * 3 + c]) / 255.0));
            }
        }
    }
    Tensor::from_data(TensorData::new(data, [stacks.len(), 3 * k, 64, 64]), device)
}

/// 64×64 RGB8 frames (HWC, as rendered) → a `[b, 3, 64, 64]` tensor in [0, 1].
pub fn frames_to_tensor(frames: &[&[u8]], device: &Device) -> Tensor<4> {
    let b = frames.len();
    let mut data = Vec::with_capacity(b * 3 * 64 * 64);
    for f in frames {
        for c in 0..3 {
            for p in 0..64 * 64 {
                data.push(f32::from(f[p * 3 + c]) / 255.0);
            }
        }
    }
    Tensor::from_data(TensorData::new(data, [b, 3, 64, 64]), device)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{layout_hash, load_module, parameter_layout, save_module};
    use burn::optim::{AdamConfig, GradientsParams};

    fn input(device: &Device) -> Tensor<4> {
        let frame: Vec<u8> = (0..64 * 64 * 3).map(|i| ((i * 37) % 251) as u8).collect();
        frames_to_tensor(
            &[&frame, &frame[..].iter().rev().copied().collect::<Vec<_>>()],
            device,
        )
    }

    #[test]
    fn encoder_shapes_follow_the_spec() {
        let device = Device::flex();
        let enc = Encoder::init(&device);
        let (mu, log_std) = enc.forward(input(&device));
        assert_eq!(mu.dims(), [2, LATENT]);
        assert_eq!(log_std.dims(), [2, LATENT]);
        let layout = parameter_layout(&enc);
        let conv1 = layout
            .iter()
            .find(|(n, _)| n.starts_with("conv1") && n.ends_with("weight"))
            .unwrap();
        assert_eq!(conv1.1, vec![32, 3, 4, 4]);
    }

    #[test]
    fn weights_round_trip_through_bytes_gives_identical_outputs() {
        let device = Device::flex();
        device.seed(7);
        let enc = Encoder::init(&device);
        let bytes = save_module(&enc);
        assert!(
            bytes.len() > 2_000_000,
            "the encoder snapshot is realistic in size: {}",
            bytes.len()
        );
        let loaded = load_module(Encoder::init(&device), &bytes, &device).unwrap();
        let (a, _) = enc.forward(input(&device));
        let (b, _) = loaded.forward(input(&device));
        let (a, b) = (
            a.into_data().try_into_vec::<f32>().unwrap(),
            b.into_data().try_into_vec::<f32>().unwrap(),
        );
        assert_eq!(a, b);
    }

    #[test]
    fn layout_hash_tells_architectures_apart_and_garbage_is_refused() {
        let device = Device::flex();
        let a = layout_hash("ls3.encoder", &Encoder::init(&device));
        assert_eq!(a, encoder_layout_hash(&device));
        let nine = layout_hash(
            "ls3.encoder",
            &EncoderConfig::new().with_channels(9).init(&device),
        );
        assert_ne!(a, nine);
        assert!(load_module(Encoder::init(&device), &[1, 2, 3, 4], &device).is_err());
    }

    /// One training step on the wgpu device matches the same step on flex.
    /// Needs a Vulkan driver: Mesa's software one in CI (scripts/test.sh).
    #[test]
    fn a_training_step_on_wgpu_matches_flex() {
        let required = std::env::var("SAFEPIX_WGPU_TEST").is_ok_and(|v| v == "required");
        let wgpu = match std::panic::catch_unwind(|| Device::wgpu_options().init()) {
            Ok(Ok(d)) => d,
            other => {
                let why = match other {
                    Ok(Err(e)) => format!("{e}"),
                    _ => "wgpu initialisation panicked".into(),
                };
                assert!(
                    !required,
                    "SAFEPIX_WGPU_TEST=required but no wgpu adapter: {why}"
                );
                eprintln!(
                    "skipping: no wgpu adapter ({why}); install mesa-vulkan-drivers to run it"
                );
                return;
            }
        };
        let flex = Device::flex();
        flex.seed(3);
        let bytes = save_module(&Encoder::init(&flex));
        let step = |device: Device| -> Vec<f32> {
            let ad = device.autodiff();
            let enc = load_module(Encoder::init(&ad), &bytes, &ad).unwrap();
            let x = input(&ad);
            let (mu, log_std) = enc.forward(x.clone());
            let loss = mu.powf_scalar(2.0).mean() + log_std.exp().mean();
            let grads = GradientsParams::from_grads(loss.backward(), &enc);
            let mut optim = AdamConfig::new().init();
            let enc = optim.step(1e-3, enc, grads);
            let (mu, _) = enc.valid().forward(input(&ad));
            mu.into_data().try_into_vec::<f32>().unwrap()
        };
        let on_flex = step(flex);
        let on_wgpu = step(wgpu);
        let max_diff = on_flex
            .iter()
            .zip(&on_wgpu)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(max_diff < 1e-4, "wgpu and flex differ by {max_diff}");
    }
}
