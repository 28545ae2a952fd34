//! `FusedAdam` against burn's `Adam`: the same weights after several steps,
//! and records that load across the two.

use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Linear, LinearConfig};
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use safepix_kernels::FusedAdam;

#[derive(Module, Debug)]
struct Net {
    conv: Conv2d,
    /// Over 65 536 parameters: the threaded update.
    wide: Linear,
    head: Linear,
}

fn net(device: &Device) -> Net {
    Net {
        conv: Conv2dConfig::new([2, 4], [3, 3]).init(device),
        wide: LinearConfig::new(300, 300).init(device),
        head: LinearConfig::new(300, 1).init(device),
    }
}

fn loss(n: &Net, step: usize, device: &Device) -> Tensor<1> {
    let v = |len: usize, salt: usize| -> Vec<f32> {
        (0..len)
            .map(|i| (((i * 7 + salt * 13) % 97) as f32 / 48.5) - 1.0)
            .collect()
    };
    let x = Tensor::<4>::from_data(
        TensorData::new(v(2 * 2 * 5 * 5, step), [2, 2, 5, 5]),
        device,
    );
    let h = Tensor::<2>::from_data(TensorData::new(v(3 * 300, step + 1), [3, 300]), device);
    let a = n.conv.forward(x).powf_scalar(2.0).mean();
    let b = n
        .head
        .forward(n.wide.forward(h).tanh())
        .powf_scalar(2.0)
        .mean();
    a + b
}

fn train(
    mut optim: ModuleOptimizer,
    mut n: Net,
    steps: std::ops::Range<usize>,
    device: &Device,
) -> (Net, ModuleOptimizer) {
    for step in steps {
        let grads = GradientsParams::from_grads(loss(&n, step, device).backward(), &n);
        n = optim.step(1e-2, n, grads);
    }
    (n, optim)
}

fn bits(n: &Net) -> Vec<f32> {
    let mut out = Vec::new();
    for t in [
        n.conv.weight.val().into_data(),
        n.wide.weight.val().into_data(),
        n.head.weight.val().into_data(),
        n.head.bias.as_ref().unwrap().val().into_data(),
    ] {
        out.extend(t.iter::<f32>());
    }
    out
}

fn assert_close(a: &[f32], b: &[f32]) {
    assert_eq!(a.len(), b.len());
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!(
            (x - y).abs() <= 1e-6 * (1.0 + y.abs()),
            "weight {i}: {x} vs {y}"
        );
    }
}

#[test]
fn fused_adam_takes_burns_steps() {
    let device = Device::flex().autodiff();
    let start = net(&device);
    for eps in [1e-8f32, 1e-5] {
        let (ours, _) = train(FusedAdam::new(eps).init(), start.clone(), 0..5, &device);
        let (burns, _) = train(
            AdamConfig::new().with_epsilon(eps).init(),
            start.clone(),
            0..5,
            &device,
        );
        let (a, b) = (bits(&ours), bits(&burns));
        assert_ne!(a, bits(&start), "the weights moved");
        assert_close(&a, &b);
    }
}

#[test]
fn records_load_across_burns_adam_and_the_fused_one() {
    let device = Device::flex().autodiff();
    let start = net(&device);
    // Three steps with burn's Adam, its record into a fused one, two more steps…
    let (n, burn_optim) = train(AdamConfig::new().init(), start.clone(), 0..3, &device);
    let record = burn_optim.to_record();
    let fused = FusedAdam::new(1e-5).init().load_record(record);
    let (mixed, fused) = train(fused, n, 3..5, &device);
    // …equals five steps of burn's Adam.
    let (burns, _) = train(AdamConfig::new().init(), start.clone(), 0..5, &device);
    assert_close(&bits(&mixed), &bits(&burns));
    // And back: the fused optimizer's record continues in burn's Adam.
    let back = AdamConfig::new().init().load_record(fused.to_record());
    let (n7, _) = train(back, mixed, 5..7, &device);
    let (burns7, _) = train(AdamConfig::new().init(), start, 0..7, &device);
    assert_close(&bits(&n7), &bits(&burns7));
}
