//! The fused kernels against burn's own path (`reference`), forward and
//! backward, on every kernel / stride / padding the models use; a
//! finite-difference check of each layer; and determinism (bit-identical
//! across runs and thread counts).

use burn::module::Param;
use burn::nn::conv::{Conv2d, Conv2dConfig, ConvTranspose2d, ConvTranspose2dConfig};
use burn::nn::{Linear, LinearConfig, PaddingConfig2d};
use burn::prelude::*;
use burn::tensor::Distribution;
use safepix_kernels::{Act, conv_transpose2d, conv2d, linear, reference};

const ACTS: [Act; 4] = [Act::Identity, Act::Relu, Act::LeakyRelu(0.2), Act::Elu];

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .unwrap()
}

/// max |a − b| ≤ tol · max(1, max |b|), elementwise over the whole tensor.
fn assert_close(what: &str, a: &[f32], b: &[f32], tol: f32) {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    let scale = b.iter().fold(1.0f32, |m, v| m.max(v.abs()));
    let (i, diff) = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .enumerate()
        .fold((0, 0.0f32), |m, (i, d)| if d > m.1 { (i, d) } else { m });
    assert!(
        diff <= tol * scale && a.iter().all(|v| v.is_finite()),
        "{what}: differs by {diff} at {i} ({} vs {}), scale {scale}",
        a[i],
        b[i]
    );
}

/// A layer's output and the gradients of Σ y·r for a fixed random r:
/// (y, dx, dW, db).
struct Run {
    y: Vec<f32>,
    dx: Vec<f32>,
    dw: Vec<f32>,
    db: Vec<f32>,
}

fn run<const D: usize, M>(
    module: &M,
    weight: &Param<Tensor<D>>,
    bias: &Param<Tensor<1>>,
    x: Tensor<4>,
    forward: impl Fn(&M, Tensor<4>) -> Tensor<4>,
) -> Run {
    let x = x.require_grad();
    let y = forward(module, x.clone());
    // A fixed r, not drawn from burn's RNG (one per process, shared by
    // tests running in parallel).
    let r = Tensor::<4>::from_data(
        TensorData::new(
            (0..y.shape().num_elements())
                .map(|i| ((i as f32) * 0.618_034).fract() * 2.0 - 1.0)
                .collect::<Vec<_>>(),
            y.dims(),
        ),
        &y.device(),
    );
    let loss = (y.clone() * r).sum();
    let grads = loss.backward();
    Run {
        y: values(y),
        dx: values(x.grad(&grads).expect("dx")),
        dw: values(weight.val().grad(&grads).expect("dW")),
        db: values(bias.val().grad(&grads).expect("db")),
    }
}

fn compare(what: &str, fast: &Run, slow: &Run) {
    assert_close(&format!("{what}: y"), &fast.y, &slow.y, 1e-5);
    assert_close(&format!("{what}: dx"), &fast.dx, &slow.dx, 1e-4);
    assert_close(&format!("{what}: dW"), &fast.dw, &slow.dw, 1e-4);
    assert_close(&format!("{what}: db"), &fast.db, &slow.db, 1e-4);
}

/// Every convolution of the models: (c_in, c_out, kernel, stride, padding,
/// input size) — LS³'s encoder (RGB and Reacher's 9 channels) and Safe
/// SLAC's, with fewer channels. Reacher's first layer has a patch matrix
/// over the cache budget per sample (several sub-chunks per task at batch 16).
const CONVS: &[(usize, usize, usize, usize, usize, usize)] = &[
    (3, 8, 4, 2, 0, 64),
    (9, 8, 4, 2, 0, 64),
    (8, 16, 4, 3, 0, 31),
    (16, 8, 4, 2, 0, 10),
    (8, 16, 4, 2, 0, 4),
    (3, 4, 5, 2, 2, 64),
    (4, 8, 3, 2, 1, 32),
    (8, 8, 3, 2, 1, 8),
    (16, 12, 4, 1, 0, 4),
];

/// Every transposed convolution: (c_in, c_out, kernel, stride, padding,
/// output padding, input size) — LS³'s decoder and Safe SLAC's.
const DECONVS: &[(usize, usize, usize, usize, usize, usize, usize)] = &[
    (16, 8, 5, 2, 0, 0, 1),
    (8, 8, 5, 2, 0, 0, 5),
    (8, 4, 6, 2, 0, 0, 13),
    (4, 3, 6, 2, 0, 0, 30),
    (12, 16, 4, 1, 0, 0, 1),
    (16, 8, 3, 2, 1, 1, 4),
    (8, 4, 3, 2, 1, 1, 16),
    (4, 3, 5, 2, 2, 1, 32),
    // A patch matrix over the cache budget per sample: a task in several
    // sub-chunks, its weight gradient accumulated across them.
    (8, 8, 6, 2, 0, 0, 30),
];

fn conv_layer(
    device: &Device,
    (ci, co, k, s, p, _): (usize, usize, usize, usize, usize, usize),
) -> Conv2d {
    Conv2dConfig::new([ci, co], [k, k])
        .with_stride([s, s])
        .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
        .init(device)
}

fn deconv_layer(
    device: &Device,
    (ci, co, k, s, p, op, _): (usize, usize, usize, usize, usize, usize, usize),
) -> ConvTranspose2d {
    ConvTranspose2dConfig::new([ci, co], [k, k])
        .with_stride([s, s])
        .with_padding([p, p])
        .with_padding_out([op, op])
        .init(device)
}

#[test]
fn conv2d_matches_burn_forward_and_backward() {
    let device = Device::flex().autodiff();
    for (n, &shape) in CONVS.iter().enumerate() {
        for &act in &ACTS {
            for batch in [1, 5, 16] {
                device.seed(100 + n as u64);
                let layer = conv_layer(&device, shape);
                let (ci, size) = (shape.0, shape.5);
                let x = Tensor::<4>::random(
                    [batch, ci, size, size],
                    Distribution::Normal(0.0, 1.0),
                    &device,
                );
                let bias = layer.bias.clone().unwrap();
                let fast = run(&layer, &layer.weight, &bias, x.clone(), |l, x| {
                    conv2d(l, x, act)
                });
                let slow = run(&layer, &layer.weight, &bias, x, |l, x| {
                    reference::conv2d(l, x, act)
                });
                compare(
                    &format!("conv {shape:?} {act:?} batch {batch}"),
                    &fast,
                    &slow,
                );
            }
        }
    }
}

#[test]
fn conv_transpose2d_matches_burn_forward_and_backward() {
    let device = Device::flex().autodiff();
    for (n, &shape) in DECONVS.iter().enumerate() {
        for &act in &ACTS {
            for batch in [1, 6, 16] {
                device.seed(200 + n as u64);
                let layer = deconv_layer(&device, shape);
                let (ci, size) = (shape.0, shape.6);
                let x = Tensor::<4>::random(
                    [batch, ci, size, size],
                    Distribution::Normal(0.0, 1.0),
                    &device,
                );
                let bias = layer.bias.clone().unwrap();
                let fast = run(&layer, &layer.weight, &bias, x.clone(), |l, x| {
                    conv_transpose2d(l, x, act)
                });
                let slow = run(&layer, &layer.weight, &bias, x, |l, x| {
                    reference::conv_transpose2d(l, x, act)
                });
                compare(
                    &format!("deconv {shape:?} {act:?} batch {batch}"),
                    &fast,
                    &slow,
                );
            }
        }
    }
}

/// Linear layers as 4-D tensors `[rows, d_in, 1, 1]` so they share `run`.
fn linear_4d(l: &Linear, x: Tensor<4>, act: Act, fast: bool) -> Tensor<4> {
    let [rows, d, _, _] = x.dims();
    let x = x.reshape([rows, d]);
    let y = if fast {
        linear(l, x, act)
    } else {
        reference::linear(l, x, act)
    };
    let [_, n] = y.dims();
    y.reshape([rows, n, 1, 1])
}

#[test]
fn linear_matches_burn_forward_and_backward() {
    let device = Device::flex().autodiff();
    // Small (one thread), and large enough for the row-parallel path.
    for &(rows, d_in, d_out) in &[(1, 5, 3), (7, 34, 16), (64, 232, 256), (2000, 200, 200)] {
        for &act in &ACTS {
            device.seed(rows as u64);
            let layer = LinearConfig::new(d_in, d_out).init(&device);
            let x =
                Tensor::<4>::random([rows, d_in, 1, 1], Distribution::Normal(0.0, 1.0), &device);
            let bias = layer.bias.clone().unwrap();
            let fast = run(&layer, &layer.weight, &bias, x.clone(), |l, x| {
                linear_4d(l, x, act, true)
            });
            let slow = run(&layer, &layer.weight, &bias, x, |l, x| {
                linear_4d(l, x, act, false)
            });
            compare(
                &format!("linear {rows}×{d_in}→{d_out} {act:?}"),
                &fast,
                &slow,
            );
        }
    }
}

#[test]
fn inference_without_autodiff_matches_burn() {
    let device = Device::flex();
    device.seed(3);
    let conv = conv_layer(&device, CONVS[5]);
    let deconv = deconv_layer(&device, DECONVS[7]);
    let lin = LinearConfig::new(20, 30).init(&device);
    let x = Tensor::<4>::random([3, 3, 64, 64], Distribution::Normal(0.0, 1.0), &device);
    assert_close(
        "conv",
        &values(conv2d(&conv, x.clone(), Act::Elu)),
        &values(reference::conv2d(&conv, x, Act::Elu)),
        1e-5,
    );
    let x = Tensor::<4>::random([2, 4, 32, 32], Distribution::Normal(0.0, 1.0), &device);
    assert_close(
        "deconv",
        &values(conv_transpose2d(&deconv, x.clone(), Act::LeakyRelu(0.2))),
        &values(reference::conv_transpose2d(&deconv, x, Act::LeakyRelu(0.2))),
        1e-5,
    );
    let x = Tensor::<2>::random([9, 20], Distribution::Normal(0.0, 1.0), &device);
    assert_close(
        "linear",
        &values(linear(&lin, x.clone(), Act::Relu)),
        &values(reference::linear(&lin, x, Act::Relu)),
        1e-5,
    );
}

/// A NaN in the input reaches the output, through every activation: the
/// learners refuse a non-finite loss only if they can see it.
#[test]
fn a_nan_input_stays_nan() {
    let device = Device::flex();
    let conv = conv_layer(&device, CONVS[0]);
    let lin = LinearConfig::new(4, 3).init(&device);
    for act in ACTS {
        let mut v = vec![0.5f32; 3 * 64 * 64];
        v[100] = f32::NAN;
        let x = Tensor::<4>::from_data(TensorData::new(v, [1, 3, 64, 64]), &device);
        let y = values(conv2d(&conv, x, act));
        assert!(y.iter().any(|v| v.is_nan()), "conv {act:?} swallowed a NaN");
        let x = Tensor::<2>::from_data(
            TensorData::new(vec![f32::NAN, 1.0, 2.0, 3.0], [1, 4]),
            &device,
        );
        let y = values(linear(&lin, x, act));
        assert!(
            y.iter().all(|v| v.is_nan()),
            "linear {act:?} swallowed a NaN: {y:?}"
        );
    }
}

/// Central differences of L = Σ y·r at a few inputs and weights against
/// the fused backward, in f32 with a step of 1e-2 (identity and ELU: smooth
/// enough for that step).
fn check_finite_differences<const DX: usize, const DW: usize>(
    what: &str,
    f: impl Fn(Tensor<DX>, Tensor<DW>) -> Tensor<DX>,
    x: Tensor<DX>,
    w: Tensor<DW>,
) {
    let (x, w) = (x.detach(), w.detach());
    let (xg, wg) = (x.clone().require_grad(), w.clone().require_grad());
    let y = f(xg.clone(), wg.clone());
    let r = fixed(y.dims(), 99, &y.device());
    let grads = (y * r.clone()).sum().backward();
    let (dx, dw) = (
        values(xg.grad(&grads).unwrap()),
        values(wg.grad(&grads).unwrap()),
    );
    let loss = |x: Tensor<DX>, w: Tensor<DW>| -> f64 {
        f64::from((f(x, w) * r.clone()).sum().into_scalar::<f32>())
    };
    fn bump<const D: usize>(t: &Tensor<D>, i: usize, by: f32) -> Tensor<D> {
        let mut v = values(t.clone());
        v[i] += by;
        Tensor::from_data(TensorData::new(v, t.dims()), &t.device())
    }
    let eps = 1e-2f32;
    let close = |num: f64, got: f32| (num - f64::from(got)).abs() < 2e-2 * (1.0 + num.abs());
    for i in [0, dx.len() / 3, dx.len() - 1] {
        let num = (loss(bump(&x, i, eps), w.clone()) - loss(bump(&x, i, -eps), w.clone()))
            / (2.0 * f64::from(eps));
        assert!(
            close(num, dx[i]),
            "{what}: dx[{i}] {} vs numeric {num}",
            dx[i]
        );
    }
    for i in [0, dw.len() / 2, dw.len() - 1] {
        let num = (loss(x.clone(), bump(&w, i, eps)) - loss(x.clone(), bump(&w, i, -eps)))
            / (2.0 * f64::from(eps));
        assert!(
            close(num, dw[i]),
            "{what}: dW[{i}] {} vs numeric {num}",
            dw[i]
        );
    }
}

#[test]
fn gradients_match_finite_differences() {
    let device = Device::flex().autodiff();
    let conv = conv_layer(&device, (2, 3, 3, 2, 1, 7));
    check_finite_differences(
        "conv",
        |x, w| {
            let mut l = conv.clone();
            l.weight = Param::from_tensor(w);
            conv2d(&l, x, Act::Elu)
        },
        fixed([2, 2, 7, 7], 1, &device),
        fixed([3, 2, 3, 3], 2, &device),
    );
    let deconv = deconv_layer(&device, (3, 2, 3, 2, 1, 1, 3));
    check_finite_differences(
        "deconv",
        |x, w| {
            let mut l = deconv.clone();
            l.weight = Param::from_tensor(w);
            conv_transpose2d(&l, x, Act::Identity)
        },
        fixed([2, 3, 3, 3], 3, &device),
        fixed([3, 2, 3, 3], 4, &device),
    );
    let lin = LinearConfig::new(4, 3).init(&device);
    check_finite_differences(
        "linear",
        |x, w| {
            let mut l = lin.clone();
            l.weight = Param::from_tensor(w);
            linear(&l, x, Act::Elu)
        },
        fixed([5, 4], 5, &device),
        fixed([4, 3], 6, &device),
    );
}

/// Pseudo-random values from a seed alone (not burn's per-process RNG,
/// which tests running in parallel share).
fn fixed<const D: usize>(shape: [usize; D], salt: u64, device: &Device) -> Tensor<D> {
    let mut rng = safepix_envs::rng::Rng::new(salt);
    let n = shape.iter().product::<usize>();
    let v: Vec<f32> = (0..n).map(|_| rng.normal() as f32 * 0.3).collect();
    Tensor::from_data(TensorData::new(v, shape), device)
}

/// The same backward twice, and on 1 and 3 threads: bit-identical.
#[test]
fn results_do_not_depend_on_threads_or_timing() {
    let bits = |threads: usize| -> Vec<u32> {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let device = Device::flex().autodiff();
            // Large enough that every layer spreads over the threads.
            let mut conv = conv_layer(&device, (3, 32, 4, 2, 0, 64));
            let mut deconv = deconv_layer(&device, (32, 3, 6, 2, 0, 0, 31));
            let mut lin = LinearConfig::new(31, 64).init(&device);
            conv.weight = Param::from_tensor(fixed([32, 3, 4, 4], 1, &device));
            conv.bias = Some(Param::from_tensor(fixed([32], 2, &device)));
            deconv.weight = Param::from_tensor(fixed([32, 3, 6, 6], 3, &device));
            deconv.bias = Some(Param::from_tensor(fixed([3], 4, &device)));
            lin.weight = Param::from_tensor(fixed([31, 64], 5, &device));
            lin.bias = Some(Param::from_tensor(fixed([64], 6, &device)));
            let x = fixed([40, 3, 64, 64], 7, &device);
            let h = conv2d(&conv, x, Act::Relu); // [40, 32, 31, 31]
            let y = conv_transpose2d(&deconv, h.clone(), Act::Identity); // [40, 3, 66, 66]
            let z = linear(&lin, h.reshape([40 * 32 * 31, 31]), Act::Elu); // [39680, 64]
            let loss = y.powf_scalar(2.0).mean() + z.sum();
            let grads = loss.backward();
            let mut params: Vec<Vec<f32>> = vec![
                values(conv.weight.val().grad(&grads).unwrap()),
                values(deconv.weight.val().grad(&grads).unwrap()),
                values(lin.weight.val().grad(&grads).unwrap()),
            ];
            for b in [&conv.bias, &deconv.bias, &lin.bias] {
                params.push(values(b.as_ref().unwrap().val().grad(&grads).unwrap()));
            }
            params.into_iter().flatten().map(f32::to_bits).collect()
        })
    };
    let one = bits(1);
    assert_eq!(one, bits(1), "two runs on one thread");
    assert_eq!(one, bits(3), "one thread against three");
}
