//! Tests that compare two computations under the same noise. burn-flex's
//! RNG is one per process (`Device::seed`), so they live in their own test
//! binary, away from the unit tests that draw random numbers concurrently,
//! and take turns on a lock.

use std::sync::{Mutex, MutexGuard};

use burn::prelude::*;
use burn::tensor::Distribution;
use safepix_models::slac::acting;
use safepix_models::slac::{Actor, LatentModel, SlacConfig, SlacPreset, filter_step};

static NOISE: Mutex<()> = Mutex::new(());

fn turn() -> MutexGuard<'static, ()> {
    NOISE.lock().unwrap_or_else(|e| e.into_inner())
}

fn dev() -> Device {
    Device::flex()
}

/// A small latent model's sizes (the tests' own, not a preset).
fn tiny() -> SlacConfig {
    SlacConfig::new()
        .with_z1(4)
        .with_z2(8)
        .with_feature(16)
        .with_hidden(16)
}

#[test]
fn weights_round_trip_learner_to_actor_gives_identical_actions_for_the_same_noise() {
    let _turn = turn();
    let d = dev();
    d.seed(11);
    let cfg = tiny();
    let (model, actor) = (cfg.latent_model(&d), Actor::new(&cfg, &d));
    // What the learner publishes, and what a fresh actor process loads.
    let (m_bytes, a_bytes) = (
        safepix_models::save_module(&model),
        safepix_models::save_module(&actor),
    );
    let fresh = tiny();
    let loaded_model = safepix_models::load_module(fresh.latent_model(&d), &m_bytes, &d).unwrap();
    let loaded_actor = safepix_models::load_module(Actor::new(&fresh, &d), &a_bytes, &d).unwrap();
    let frame: Tensor<4> = Tensor::random([1, 3, 64, 64], Distribution::Uniform(0.0, 1.0), &d);
    let act = |m: &LatentModel, a: &Actor| {
        d.seed(99); // the same noise for both
        let (z, z2) = filter_step(m, frame.clone(), None);
        let (a0, _) = a.sample(z);
        let (z, _) = filter_step(m, frame.clone(), Some((z2, a0.clone())));
        let (a1, _) = a.sample(z);
        [a0, a1].map(|t| t.into_data().try_into_vec::<f32>().unwrap())
    };
    let theirs = act(&loaded_model, &loaded_actor);
    assert_eq!(act(&model, &actor), theirs, "bit-identical actions");
    // A different noise seed gives other actions: the comparison can fail.
    d.seed(5);
    let (z, _) = filter_step(&loaded_model, frame.clone(), None);
    let other = loaded_actor
        .sample(z)
        .0
        .into_data()
        .try_into_vec::<f32>()
        .unwrap();
    assert_ne!(other, theirs[0]);
}

#[test]
fn the_filter_state_resets_at_episode_start() {
    use acting::{Filter, SlacPolicy};
    let _turn = turn();
    let d = dev();
    d.seed(3);
    let policy: SlacPolicy = SlacPreset::Smoke.config(2).policy(&d);
    let frame = |v: u8| vec![v; 64 * 64 * 3];
    // An episode of two steps, then a reset and a first frame.
    let mut f = Filter::new();
    assert!(f.at_episode_start());
    f.observe(&policy, &frame(10), &d);
    f.acted(&[0.9, -0.9], &d);
    f.observe(&policy, &frame(200), &d);
    f.acted(&[0.3, 0.1], &d);
    assert!(!f.at_episode_start());
    f.reset();
    assert!(f.at_episode_start());
    d.seed(42);
    let after_reset = f.observe(&policy, &frame(50), &d);
    // A filter that never saw the earlier episode, with the same noise.
    d.seed(42);
    let fresh = Filter::new().observe(&policy, &frame(50), &d);
    let v = |t: Tensor<2>| t.into_data().try_into_vec::<f32>().unwrap();
    let after_reset = v(after_reset);
    assert_eq!(after_reset, v(fresh), "a reset filter is a fresh filter");
    // Without the reset the same frame and noise give another z: the test can fail.
    let mut carried = Filter::new();
    carried.observe(&policy, &frame(10), &d);
    carried.acted(&[0.9, -0.9], &d);
    d.seed(42);
    assert_ne!(v(carried.observe(&policy, &frame(50), &d)), after_reset);
}

/// FNV-1a of the networks after a few seeded updates: run twice in separate
/// processes (`--ignored --nocapture`) to see whether training is
/// bit-reproducible run to run (the premise of exact resume).
#[test]
#[ignore = "run by seeded_training_is_bit_reproducible_across_processes"]
fn seeded_updates_hash() {
    use safepix_models::slac::train::{SlacTrainConfig, SlacTrainer, Windows};
    let _turn = turn();
    let d = dev();
    d.seed(17);
    let mut tr = SlacTrainer::new(SlacPreset::Cpu.config(2), SlacTrainConfig::new(), &d);
    let ad = d.clone().autodiff();
    let w = Windows {
        frames: Tensor::random([8, 6, 3, 64, 64], Distribution::Uniform(0.0, 1.0), &ad),
        actions: Tensor::random([8, 5, 2], Distribution::Uniform(-1.0, 1.0), &ad),
        rewards: Tensor::random([8, 5], Distribution::Uniform(-1.0, 1.0), &ad),
        costs: Tensor::random([8, 5], Distribution::Uniform(0.0, 1.0), &ad),
    };
    for _ in 0..5 {
        tr.latent_step(&w).unwrap();
        tr.sac_step(&w, 0.5).unwrap();
    }
    // The values only: a record's bytes also carry parameter ids, which are
    // random per process.
    struct Hash(u64);
    impl burn::module::ModuleVisitor for Hash {
        fn visit_float<const D: usize>(&mut self, p: &burn::module::Param<Tensor<D>>) {
            for v in p.val().into_data().iter::<f32>() {
                for b in v.to_bits().to_le_bytes() {
                    self.0 ^= u64::from(b);
                    self.0 = self.0.wrapping_mul(0x0000_0100_0000_01b3);
                }
            }
        }
    }
    let mut h = Hash(0xcbf2_9ce4_8422_2325);
    tr.model.visit(&mut h);
    tr.actor.visit(&mut h);
    tr.q1.visit(&mut h);
    tr.safety.visit(&mut h);
    println!("networks hash {:016x}", h.0);
}

/// The premise of exact resume: the same seeded updates give bit-identical
/// parameter values in two separate processes (this test binary run twice).
#[test]
fn seeded_training_is_bit_reproducible_across_processes() {
    let hash = || {
        let out = std::process::Command::new(std::env::current_exe().unwrap())
            .args(["--ignored", "--exact", "seeded_updates_hash", "--nocapture"])
            .output()
            .unwrap();
        assert!(out.status.success());
        String::from_utf8_lossy(&out.stdout)
            .lines()
            .find_map(|l| l.strip_prefix("networks hash ").map(str::to_owned))
            .expect("the hash line")
    };
    let (a, b) = (hash(), hash());
    assert_eq!(a, b, "two processes, the same updates, other weights");
}

/// Every float parameter value of the modules visited, as bits, in order.
#[derive(Default)]
struct Bits(Vec<u32>);

impl burn::module::ModuleVisitor for Bits {
    fn visit_float<const D: usize>(&mut self, p: &burn::module::Param<Tensor<D>>) {
        self.0
            .extend(p.val().into_data().iter::<f32>().map(f32::to_bits));
    }
}

/// Every parameter value of a trainer (networks, targets, α), as bits.
fn values(tr: &safepix_models::slac::train::SlacTrainer) -> Vec<u32> {
    let mut b = Bits::default();
    tr.model.visit(&mut b);
    tr.actor.visit(&mut b);
    tr.q1.visit(&mut b);
    tr.q2.visit(&mut b);
    tr.safety.visit(&mut b);
    let (t1, t2, ts) = tr.targets();
    t1.visit(&mut b);
    t2.visit(&mut b);
    ts.visit(&mut b);
    tr.temperature.visit(&mut b);
    b.0
}

/// A checkpoint (networks, targets, α and the five optimizers' states)
/// restored into a fresh trainer continues training exactly as the trainer
/// that wrote it.
#[test]
fn a_restored_checkpoint_continues_training_bit_for_bit() {
    use safepix_models::slac::train::{SlacTrainConfig, SlacTrainer, Windows};
    let _turn = turn();
    let d = dev();
    let ad = d.clone().autodiff();
    let new = |seed| {
        d.seed(seed);
        SlacTrainer::new(SlacPreset::Smoke.config(2), SlacTrainConfig::new(), &d)
    };
    d.seed(1);
    let w = Windows {
        frames: Tensor::random([4, 4, 3, 64, 64], Distribution::Uniform(0.0, 1.0), &ad),
        actions: Tensor::random([4, 3, 2], Distribution::Uniform(-1.0, 1.0), &ad),
        rewards: Tensor::random([4, 3], Distribution::Uniform(-1.0, 1.0), &ad),
        costs: Tensor::random([4, 3], Distribution::Uniform(0.0, 1.0), &ad),
    };
    let step = |tr: &mut SlacTrainer, seed| {
        d.seed(seed);
        tr.latent_step(&w).unwrap();
        tr.sac_step(&w, 0.3).unwrap();
    };
    let mut a = new(2);
    for k in 0..3 {
        step(&mut a, 10 + k);
    }
    let (nets, optim) = (a.networks_bytes(), a.optimizer_bytes().unwrap());
    let mut b = new(3);
    b.restore_networks(&nets).unwrap();
    b.restore_optimizers(&optim).unwrap();
    assert_eq!(values(&b), values(&a), "restored as written");
    step(&mut a, 20);
    step(&mut b, 20);
    assert_eq!(values(&b), values(&a), "the next update is the same");
    // Without the optimizers' state Adam starts over: another update.
    let mut c = new(4);
    c.restore_networks(&nets).unwrap();
    step(&mut c, 20);
    assert_ne!(values(&c), values(&a), "the test can fail");
    // Malformed optimizer bytes are refused.
    assert!(c.restore_optimizers(&optim[..optim.len() - 1]).is_err());
}

/// The same for LS³: every network, target, optimizer and target counter
/// restored into a fresh trainer continues training bit for bit.
#[test]
fn an_ls3_trainer_restored_from_its_state_continues_bit_for_bit() {
    use safepix_models::ls3::preset::Preset;
    use safepix_models::ls3::train::{Classifier, Ls3Trainer, TrainConfig};
    let _turn = turn();
    let d = dev();
    let nets = Preset::Smoke.nets(1, 2);
    let new = |seed| {
        d.seed(seed);
        Ls3Trainer::new(nets.clone(), TrainConfig::new(), &d)
    };
    let mut a = new(2);
    let ad = a.device().clone();
    d.seed(1);
    let images = Tensor::<4>::random([4, 3, 64, 64], Distribution::Uniform(0.0, 1.0), &ad);
    let z = Tensor::<2>::random([8, nets.latent], Distribution::Normal(0.0, 1.0), &ad);
    let act = Tensor::<2>::random([8, 2], Distribution::Uniform(-1.0, 1.0), &ad);
    let z_next = z.clone() + 0.1;
    let labels = z.clone().slice([0..8, 0..1]).greater_elem(0.0).float();
    let step = |t: &mut Ls3Trainer, seed| {
        d.seed(seed);
        t.vae_step(images.clone()).unwrap();
        let batches = vec![(z.clone(), act.clone(), z_next.clone()); nets.ensemble];
        t.dynamics_step(batches).unwrap();
        t.value_rtg_step(z.clone(), labels.clone().neg()).unwrap();
        t.classifier_step(Classifier::Goal, z.clone(), labels.clone())
            .unwrap();
        t.safe_set_step(z.clone(), labels.clone(), z_next.clone())
            .unwrap();
    };
    let policy = |t: &Ls3Trainer| {
        let mut b = Bits::default();
        t.policy().visit(&mut b);
        t.decoder().visit(&mut b);
        b.0
    };
    for k in 0..3 {
        step(&mut a, 10 + k);
    }
    let state = a.state_bytes().unwrap();
    let mut b = new(3);
    b.restore_state(&state).unwrap();
    assert_eq!(policy(&b), policy(&a), "restored as written");
    step(&mut a, 20);
    step(&mut b, 20);
    assert_eq!(policy(&b), policy(&a), "the next updates are the same");
    // Without the optimizers' state: other updates (the test can fail).
    let mut fresh = new(4);
    let own = fresh.state_bytes().unwrap().optimizers;
    fresh
        .restore_state(&safepix_models::ls3::train::TrainerState {
            optimizers: own,
            ..state.clone()
        })
        .unwrap();
    step(&mut fresh, 20);
    assert_ne!(policy(&fresh), policy(&a));
    let truncated = safepix_models::ls3::train::TrainerState {
        optimizers: state.optimizers[..10].to_vec(),
        ..state
    };
    assert!(
        b.restore_state(&truncated).is_err(),
        "truncated state refused"
    );
}

/// The posterior rollout as the loss, the actors' filter and SAC's latents
/// take it, pinned bit for bit on a seeded tiny model (the values of the
/// three written apart, before they became one `LatentModel::posterior_step`):
/// a refactor of them must leave these as they are.
#[test]
fn the_posterior_rollout_of_the_loss_the_filter_and_sacs_latents_is_pinned() {
    use safepix_models::slac::latent_loss;
    use safepix_models::slac::train::{SlacTrainConfig, SlacTrainer, Windows};
    let _turn = turn();
    // A tensor's sum in f64, folded to 32 bits.
    let bits = |t: Tensor<2>| -> u32 {
        let v = t.into_data().try_into_vec::<f32>().unwrap();
        let sum = v.iter().map(|x| f64::from(*x)).sum::<f64>().to_bits();
        sum as u32 ^ (sum >> 32) as u32
    };
    let d = Device::flex().autodiff();
    d.seed(11);
    let cfg = tiny();
    let (b, t) = (2, 3);
    let w = Windows {
        frames: Tensor::random([b, t + 1, 3, 64, 64], Distribution::Uniform(0.0, 1.0), &d),
        actions: Tensor::random([b, t, 2], Distribution::Uniform(-1.0, 1.0), &d),
        rewards: Tensor::random([b, t], Distribution::Uniform(-1.0, 1.0), &d),
        costs: Tensor::random([b, t], Distribution::Uniform(0.0, 1.0), &d),
    };
    let m = cfg.latent_model(&d);
    let l = latent_loss(
        &m,
        w.frames.clone(),
        w.actions.clone(),
        w.rewards.clone(),
        w.costs.clone(),
        false,
    );
    let loss = l.loss.into_scalar::<f32>().to_bits();
    let kl = l.kl.into_scalar::<f32>().to_bits();
    // The filter over the first window, on the model without autodiff.
    let inner = m.valid();
    let frame = |k: usize| {
        w.frames
            .clone()
            .detach()
            .slice_dim(1, k..k + 1)
            .squeeze_dim::<4>(1)
    };
    let (z0, z2) = filter_step(&inner, frame(0), None);
    let a0 = w
        .actions
        .clone()
        .detach()
        .slice_dim(1, 0..1)
        .squeeze_dim::<2>(1);
    let (z1, _) = filter_step(&inner, frame(1), Some((z2, a0)));
    let trainer = SlacTrainer::new(cfg.clone(), SlacTrainConfig::new(), &d);
    let (prev, last) = trainer.last_latents(&w);
    let got = [loss, kl, bits(z0), bits(z1), bits(prev), bits(last)];
    assert_eq!(
        got,
        [
            1194450037, 1100277047, 770984779, 2442152799, 1040404656, 4020771155
        ]
    );
}
