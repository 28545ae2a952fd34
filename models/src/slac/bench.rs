//! The Safe SLAC workloads of `safepix bench learner`
//! (`../shared/spec/benchmarks.md`), at the spec's network sizes: a
//! latent-model update on 32 windows of 11 frames, a SAC update on 64
//! windows (with the latent inference of z, z′), and one actor step of the
//! online filter plus the actor. Each returns milliseconds per call, the
//! median of `reps` timed calls after one warm-up call. `nets` is
//! `SlacConfig::new()` for the spec's sizes (the reduced presets' for
//! planning CPU runs).

use burn::prelude::*;
use burn::tensor::Distribution;

use super::train::{SlacTrainConfig, SlacTrainer, Windows};
use super::{Actor, SlacConfig, filter_step};
use crate::{Timing, timed};

/// Random windows of `frames` frames (the content does not change the cost).
fn windows(device: &Device, batch: usize, frames: usize) -> Windows {
    let t = frames - 1;
    Windows {
        frames: Tensor::random(
            [batch, frames, 3, 64, 64],
            Distribution::Uniform(0.0, 1.0),
            device,
        ),
        actions: Tensor::random([batch, t, 2], Distribution::Uniform(-1.0, 1.0), device),
        rewards: Tensor::random([batch, t], Distribution::Uniform(-1.0, 1.0), device),
        costs: Tensor::random([batch, t], Distribution::Uniform(0.0, 1.0), device),
    }
}

/// One latent-model update (forward, backward, clip, Adam).
pub fn latent_update_ms(
    device: &Device,
    nets: &SlacConfig,
    batch: usize,
    frames: usize,
    reps: usize,
) -> Timing {
    device.seed(0);
    let mut tr = SlacTrainer::new(nets.clone(), SlacTrainConfig::new(), device);
    let w = windows(&device.clone().autodiff(), batch, frames);
    timed(reps, || {
        tr.latent_step(&w).expect("finite loss");
    })
}

/// One SAC update: z, z′ by the posterior over the window, then critics,
/// safety critic, actor, α and the Polyak targets.
pub fn sac_update_ms(
    device: &Device,
    nets: &SlacConfig,
    batch: usize,
    frames: usize,
    reps: usize,
) -> Timing {
    device.seed(0);
    let mut tr = SlacTrainer::new(nets.clone(), SlacTrainConfig::new(), device);
    let w = windows(&device.clone().autodiff(), batch, frames);
    timed(reps, || {
        tr.sac_step(&w, 0.02).expect("finite losses");
    })
}

/// One actor step: the filter on a new frame given the previous z2 and
/// action, then an action from π(z).
pub fn actor_step_ms(device: &Device, nets: &SlacConfig, reps: usize) -> Timing {
    device.seed(0);
    let cfg = nets.clone();
    let model = cfg.latent_model(device);
    let actor = Actor::new(&cfg, device);
    let frame: Tensor<4> = Tensor::random([1, 3, 64, 64], Distribution::Uniform(0.0, 1.0), device);
    let (_, z2) = filter_step(&model, frame.clone(), None);
    let a: Tensor<2> = Tensor::zeros([1, cfg.action_dim], device);
    timed(reps.max(20), || {
        let (z, _) = filter_step(&model, frame.clone(), Some((z2.clone(), a.clone())));
        let (action, _) = actor.sample(z);
        std::hint::black_box(action.into_data());
    })
}
