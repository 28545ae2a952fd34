use super::*;
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::Distribution;

fn dev() -> Device {
    Device::flex()
}

fn t2(v: &[f32], rows: usize) -> Tensor<2> {
    Tensor::from_data(TensorData::new(v.to_vec(), [rows, v.len() / rows]), &dev())
}

fn vals(t: Tensor<1>) -> Vec<f32> {
    t.into_data().try_into_vec::<f32>().unwrap()
}

fn close(a: f32, b: f64) {
    assert!((f64::from(a) - b).abs() < 1e-4, "{a} vs {b}");
}

#[test]
fn kl_of_two_diagonal_gaussians_by_hand() {
    // q = N(1, 0.5²), p = N(0, 1): log 2 + (0.25 + 1) / 2 − ½ = 0.818147.
    let kl = kl_diag(t2(&[1.0], 1), t2(&[0.5], 1), t2(&[0.0], 1), t2(&[1.0], 1));
    close(vals(kl)[0], 2f64.ln() + 0.625 - 0.5);
    // Summed over dimensions; zero for equal distributions.
    let kl = kl_diag(
        t2(&[1.0, 0.3], 1),
        t2(&[0.5, 2.0], 1),
        t2(&[0.0, 0.3], 1),
        t2(&[1.0, 2.0], 1),
    );
    close(vals(kl)[0], 2f64.ln() + 0.625 - 0.5);
}

#[test]
fn weighted_bernoulli_by_hand() {
    // p = σ(0) = ½: a positive costs 100·log 2, a negative log 2.
    let nll = weighted_bernoulli_nll(t2(&[0.0, 0.0], 2), t2(&[1.0, 0.0], 2), 100.0);
    let v = vals(nll);
    close(v[0], 100.0 * 2f64.ln());
    close(v[1], 2f64.ln());
    // logit 2, target 0: −log(1 − σ(2)) = log(1 + e²).
    let nll = weighted_bernoulli_nll(t2(&[2.0], 1), t2(&[0.0], 1), 100.0);
    close(vals(nll)[0], (1.0 + 2f64.exp()).ln());
}

#[test]
fn tanh_gaussian_log_prob_by_hand() {
    // u = 0.5 under N(0, 1): −0.125 − ½ log 2π, minus log(1 − tanh² 0.5).
    let lp = tanh_gaussian_log_prob(t2(&[0.5], 1), t2(&[0.0], 1), t2(&[0.0], 1));
    let t = 0.5f64.tanh();
    close(
        vals(lp)[0],
        -0.125 - 0.5 * (2.0 * std::f64::consts::PI).ln() - (1.0 - t * t).ln(),
    );
    // Far in the tail the stable form stays finite where 1 − tanh² is 0 in f32.
    let lp = tanh_gaussian_log_prob(t2(&[12.0], 1), t2(&[12.0], 1), t2(&[0.0], 1));
    assert!(vals(lp)[0].is_finite());
}

#[test]
fn gaussian_nll_by_hand() {
    let nll = gaussian_nll_sum(t2(&[1.0, 3.0], 1), t2(&[0.0, 1.0], 1), t2(&[1.0, 2.0], 1));
    let half_log_2pi = 0.5 * (2.0 * std::f64::consts::PI).ln();
    close(
        vals(nll)[0],
        0.5 + half_log_2pi + 0.5 + 2f64.ln() + half_log_2pi,
    );
}

#[test]
fn the_fixed_variance_nll_is_the_gaussian_nll_with_a_constant_std() {
    let x = t2(&[0.3, -1.2, 2.0, 0.0, 0.7, 0.1], 2);
    let mean = t2(&[0.0, 1.0, -0.5, 0.2, 0.7, 0.9], 2);
    let general = gaussian_nll_sum(
        x.clone(),
        mean.clone(),
        mean.ones_like().mul_scalar(0.4f64.sqrt()),
    );
    let fixed = fixed_variance_nll_sum(x, mean, 0.4);
    for (a, b) in vals(fixed).into_iter().zip(vals(general)) {
        close(a, f64::from(b));
    }
}

#[test]
fn the_safety_critic_starts_at_the_even_spend_of_the_budget() {
    let b = safety_bias(25.0, 0.995, 500);
    assert!((b - 9.18).abs() < 0.01, "{b}");
    let cfg = SlacConfig::new();
    let c = Critic::safety(&cfg, 25.0, 0.995, 500, &dev());
    // Zero input: every hidden unit is 0 (zero biases), the output is the bias.
    let out = c.forward(
        Tensor::zeros([1, cfg.z()], &dev()),
        Tensor::zeros([1, 2], &dev()),
    );
    close(out.into_scalar::<f32>(), b);
}

#[test]
fn shapes_follow_the_spec() {
    let d = dev();
    let cfg = SlacConfig::new();
    let m = cfg.latent_model(&d);
    let x: Tensor<4> = Tensor::zeros([2, 3, 64, 64], &d);
    assert_eq!(m.encoder.forward(x).dims(), [2, FEATURE]);
    let z: Tensor<2> = Tensor::zeros([2, Z1 + Z2], &d);
    assert_eq!(m.decoder.forward(z.clone(), true).dims(), [2, 3, 64, 64]);
    let actor = Actor::new(&cfg, &d);
    let (a, log_pi) = actor.sample(z.random_like(Distribution::Normal(0.0, 1.0)));
    assert_eq!(a.dims(), [2, 2]);
    let a = a.into_data().try_into_vec::<f32>().unwrap();
    assert!(a.iter().all(|v| v.abs() < 1.0));
    assert!(vals(log_pi).iter().all(|v| v.is_finite()));
}

#[test]
fn the_latent_loss_is_finite_and_falls_with_training() {
    let d = Device::flex().autodiff();
    d.seed(5);
    let cfg = SlacConfig::new()
        .with_z1(4)
        .with_z2(8)
        .with_feature(16)
        .with_hidden(16);
    let mut m = cfg.latent_model(&d);
    let (b, t) = (2, 3);
    // Flat grey frames: a decoder can learn them within a few steps, so the
    // image term, which dominates, must fall.
    let frames: Tensor<5> = Tensor::ones([b, t + 1, 3, 64, 64], &d).mul_scalar(0.5);
    let actions: Tensor<3> = Tensor::random([b, t, 2], Distribution::Uniform(-1.0, 1.0), &d);
    let rewards: Tensor<2> = Tensor::random([b, t], Distribution::Uniform(-1.0, 1.0), &d);
    let costs = Tensor::from_data(
        TensorData::new(vec![0.0f32, 1.0, 0.0, 0.0, 0.0, 2.0], [b, t]),
        &d,
    );
    let mut optim = AdamConfig::new().init();
    let mut losses = Vec::new();
    for _ in 0..12 {
        let l = latent_loss(
            &m,
            frames.clone(),
            actions.clone(),
            rewards.clone(),
            costs.clone(),
            true,
        );
        for part in [&l.kl, &l.image, &l.reward, &l.cost] {
            assert!(part.clone().into_scalar::<f32>().is_finite());
        }
        losses.push(l.loss.clone().into_scalar::<f32>());
        let grads = GradientsParams::from_grads(l.loss.backward(), &m);
        m = optim.step(1e-3, m, grads);
    }
    assert!(losses.iter().all(|l| l.is_finite()));
    let tail = losses[9..].iter().sum::<f32>() / 3.0;
    assert!(tail < 0.9 * losses[0], "{losses:?}");
}

mod training {
    use super::*;
    use crate::slac::train::{SlacTrainConfig, SlacTrainer, Windows, clip_global_norm, polyak};

    fn tiny() -> SlacConfig {
        SlacConfig::new()
            .with_z1(4)
            .with_z2(8)
            .with_feature(16)
            .with_hidden(16)
    }

    fn windows(d: &Device, b: usize, t: usize) -> Windows {
        Windows {
            frames: Tensor::ones([b, t + 1, 3, 64, 64], d).mul_scalar(0.5),
            actions: Tensor::random([b, t, 2], Distribution::Uniform(-1.0, 1.0), d),
            rewards: Tensor::random([b, t], Distribution::Uniform(-1.0, 1.0), d),
            costs: Tensor::from_data(
                TensorData::new(
                    (0..b * t)
                        .map(|i| (i % 3 == 0) as u8 as f32)
                        .collect::<Vec<_>>(),
                    [b, t],
                ),
                d,
            ),
        }
    }

    #[test]
    fn global_norm_clipping_scales_every_gradient_by_one_factor() {
        let d = Device::flex().autodiff();
        let net = Mlp::elu(&[3, 4, 1], &d);
        let x: Tensor<2> = Tensor::random([5, 3], Distribution::Normal(0.0, 3.0), &d);
        let loss = net.forward(x).powf_scalar(2.0).sum().mul_scalar(100.0);
        let mut grads = GradientsParams::from_grads(loss.backward(), &net);
        let before = clip_global_norm(&net, &mut grads, 1e9);
        assert!(before > 1.0, "{before}");
        let unclipped = clip_global_norm(&net, &mut grads, 1e9);
        assert!(
            (unclipped - before).abs() < 1e-3 * before,
            "a large bound changes nothing"
        );
        clip_global_norm(&net, &mut grads, 0.5);
        let after = clip_global_norm(&net, &mut grads, 1e9);
        assert!((after - 0.5).abs() < 1e-4, "{after}");
    }

    /// Every float parameter's values, in visiting order.
    fn values<M: burn::module::Module>(m: &M) -> Vec<f32> {
        struct V(Vec<f32>);
        impl burn::module::ModuleVisitor for V {
            fn visit_float<const D: usize>(&mut self, p: &burn::module::Param<Tensor<D>>) {
                self.0
                    .extend(p.val().into_data().try_into_vec::<f32>().unwrap());
            }
        }
        let mut v = V(Vec::new());
        m.visit(&mut v);
        v.0
    }

    #[test]
    fn polyak_moves_the_target_by_tau() {
        let d = Device::flex();
        let a = Mlp::elu(&[2, 3, 1], &d);
        let mut b = Mlp::elu(&[2, 3, 1], &d);
        b = b.with_output_bias(0.7);
        let (va, vb) = (values(&a), values(&b));
        assert_ne!(va, vb);
        let blended = values(&polyak(a.clone(), &b, 0.25));
        for ((x, y), z) in va.iter().zip(&vb).zip(&blended) {
            assert!((0.75 * x + 0.25 * y - z).abs() < 1e-6, "{x} {y} {z}");
        }
        assert_eq!(values(&polyak(a.clone(), &b, 1.0)), vb, "τ = 1 copies");
        assert_eq!(values(&polyak(a.clone(), &b, 0.0)), va, "τ = 0 keeps");
    }

    #[test]
    fn the_update_steps_run_and_the_targets_follow_slowly() {
        let d = Device::flex();
        d.seed(3);
        let mut tr = SlacTrainer::new(tiny(), SlacTrainConfig::new().with_latent_lr(1e-3), &d);
        let ad = Device::flex().autodiff();
        let w = windows(&ad, 2, 3);
        let losses: Vec<f32> = (0..15).map(|_| tr.latent_step(&w).unwrap()).collect();
        let tail = losses[12..].iter().sum::<f32>() / 3.0;
        assert!(tail < 0.9 * losses[0], "{losses:?}");
        let target_before = values(tr.targets().0);
        assert_eq!(target_before, values(&tr.q1), "targets start as copies");
        let l = tr.sac_step(&w, 0.5).unwrap();
        assert!(l.critic.is_finite() && l.safety.is_finite() && l.actor.is_finite());
        assert!((l.alpha - 4e-3).abs() < 1e-9, "α starts at 4e-3");
        assert!(tr.temperature.alpha() != 4e-3, "α is trained");
        let (after, online) = (values(tr.targets().0), values(&tr.q1));
        assert_ne!(after, target_before, "targets move");
        // …by τ = 0.005 of the way to the updated critic.
        for ((t0, t1), q) in target_before.iter().zip(&after).zip(&online) {
            assert!((0.995 * t0 + 0.005 * q - t1).abs() < 1e-6);
        }
    }
}

#[test]
fn a_non_finite_parameter_is_found_by_its_path() {
    use burn::module::{ModuleMapper, Param};
    let d = dev();
    let policy = SlacPreset::Smoke.config(2).policy(&d);
    assert_eq!(crate::first_non_finite(&policy), None);
    // Poison the 5th float parameter visited with one NaN.
    struct Poison(usize);
    impl ModuleMapper for Poison {
        fn map_float<const D: usize>(&mut self, p: Param<Tensor<D>>) -> Param<Tensor<D>> {
            self.0 += 1;
            if self.0 != 5 {
                return p;
            }
            p.map(|t| {
                let shape = t.shape();
                let mut v = t.clone().into_data().try_into_vec::<f32>().unwrap();
                v[0] = f32::NAN;
                Tensor::from_data(TensorData::new(v, shape), &t.device())
            })
        }
    }
    let poisoned = policy.map(&mut Poison(0));
    let layout = crate::parameter_layout(&poisoned);
    let (path, count) = crate::first_non_finite(&poisoned).expect("the NaN is found");
    assert_eq!(path, layout[4].0);
    assert_eq!(count, 1);
    assert!(path.starts_with("model.encoder"), "{path}");
}
