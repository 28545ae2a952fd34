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
    assert_eq!(m.decoder.forward(z.clone()).dims(), [2, 3, 64, 64]);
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
    let frames: Tensor<5> =
        Tensor::random([b, t + 1, 3, 64, 64], Distribution::Uniform(0.0, 1.0), &d);
    let actions: Tensor<3> = Tensor::random([b, t, 2], Distribution::Uniform(-1.0, 1.0), &d);
    let rewards: Tensor<2> = Tensor::random([b, t], Distribution::Uniform(-1.0, 1.0), &d);
    let costs = Tensor::from_data(
        TensorData::new(vec![0.0f32, 1.0, 0.0, 0.0, 0.0, 2.0], [b, t]),
        &d,
    );
    let mut optim = AdamConfig::new().init();
    let mut losses = Vec::new();
    for _ in 0..8 {
        let l = latent_loss(
            &m,
            frames.clone(),
            actions.clone(),
            rewards.clone(),
            costs.clone(),
        );
        for part in [&l.kl, &l.image, &l.reward, &l.cost] {
            assert!(part.clone().into_scalar::<f32>().is_finite());
        }
        losses.push(l.loss.clone().into_scalar::<f32>());
        let grads = GradientsParams::from_grads(l.loss.backward(), &m);
        m = optim.step(1e-3, m, grads);
    }
    assert!(losses.iter().all(|l| l.is_finite()));
    assert!(losses[7] < losses[0], "{losses:?}");
}
