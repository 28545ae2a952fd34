//! The LS³ learner / actor workloads of `safepix bench learner`
//! (`../shared/spec/benchmarks.md`): each returns milliseconds per call,
//! the median of `reps` timed calls after one warm-up call.

use burn::prelude::*;
use burn::tensor::Distribution;
use safepix_envs::rng::Rng;

use super::cem::{CemConfig, PolicyModel, plan};
use super::nets::NetsConfig;
use super::train::{Ls3Trainer, TrainConfig, augmented_batch};
use crate::{Timing, timed};

/// One β-VAE update (forward, backward, Adam) at `batch` on `device`, and
/// the augmentation of the batch timed apart (milliseconds).
pub fn vae_update_ms(device: &Device, batch: usize, reps: usize) -> (Timing, f64) {
    device.seed(0);
    let mut trainer = Ls3Trainer::new(NetsConfig::new(), TrainConfig::new(), device);
    let mut rng = Rng::new(0);
    let frames: Vec<Vec<u8>> = (0..batch)
        .map(|i| {
            (0..64 * 64 * 3)
                .map(|p| ((p * 7 + i * 13) % 256) as u8)
                .collect()
        })
        .collect();
    let stacks: Vec<Vec<&[u8]>> = frames.iter().map(|f| vec![f.as_slice()]).collect();
    let ad = trainer.device().clone();
    let augment = timed(reps, || {
        std::hint::black_box(augmented_batch(&stacks, &mut rng, &ad));
    });
    let images = augmented_batch(&stacks, &mut rng, &ad);
    let update = timed(reps, || {
        trainer.vae_step(images.clone()).expect("finite loss");
    });
    (update, augment.ms)
}

/// One CEM plan (`population` × `particles`, horizon `horizon`,
/// `iterations` rounds) with the spec's networks on `device`. The networks
/// are untrained, so the chance constraints are switched off (δ_C = 1, no
/// safe set): otherwise nothing would be feasible and the call would time
/// the δ_S fallbacks (up to 6 CEM runs) instead of one plan.
pub fn cem_plan_ms(
    device: &Device,
    population: usize,
    particles: usize,
    horizon: usize,
    iterations: usize,
    reps: usize,
) -> Timing {
    device.seed(0);
    let nets = NetsConfig::new();
    let model = PolicyModel {
        policy: nets.policy(device),
        device: device.clone(),
        latent: nets.latent,
    };
    let cfg = CemConfig {
        population,
        particles,
        horizon,
        iterations,
        elites: (population / 10).max(1),
        delta_c: 1.0,
        use_safe_set: false,
        ..CemConfig::new(vec![-1.0; 2], vec![1.0; 2])
    };
    let z0: Vec<f32> = Tensor::<1>::random([nets.latent], Distribution::Normal(0.0, 1.0), device)
        .into_data()
        .try_into_vec::<f32>()
        .expect("f32");
    let mut rng = Rng::new(0);
    timed(reps, || {
        let p = plan(&model, &z0, &cfg, &mut rng);
        assert_eq!(p.fallbacks, 0, "one CEM run per plan");
        std::hint::black_box(p);
    })
}
