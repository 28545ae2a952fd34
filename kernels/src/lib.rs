//! Fused CPU kernels for the layers the models are made of, behind a burn
//! backend extension (`#[backend_extension]`, burn's `extension` feature).
//!
//! Three operations, each a layer with its activation fused into its
//! output: [`linear`] (y = act(x·W + b)), [`conv2d`] and
//! [`conv_transpose2d`] (y = act(conv(x, W) + b)). On burn's flex CPU
//! backend, plain or under autodiff, they run the kernels of [`cpu`]:
//! im2col + gemm per chunk of samples, the output initialised with the bias
//! and the activation applied in place, and a hand-written backward that
//! computes the weight gradient as one product per chunk accumulated over the
//! batch in a fixed order. On every other device (wgpu) they are exactly the
//! burn module's `forward` followed by burn's activation — [`reference`] —
//! so that path is untouched.
//!
//! Why an extension and not a patched burn-flex: it is a few hundred lines
//! of our own code against burn's public extension API, it leaves the
//! dependency tree as published, and it covers exactly the layers the
//! profile shows (`ARCHITECTURE.md`, `BENCHMARKS.md`).

mod adam;
pub mod cpu;
mod flex;

pub use adam::FusedAdam;

use burn::backend::{Backend, backend_extension, tensor::FloatTensor};
use burn::module::Param;
use burn::nn::conv::{Conv2d, ConvTranspose2d};
use burn::nn::{Linear, PaddingConfig2d};
use burn::prelude::*;
use burn::tensor::DType;
use burn::tensor::activation::{elu, leaky_relu, relu};

pub use cpu::Act;

/// Stride, padding and output padding of a fused convolution (symmetric
/// padding, dilation 1, groups 1: what the fast path supports).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvSpec {
    pub stride: [usize; 2],
    pub padding: [usize; 2],
    /// Transposed convolutions only.
    pub padding_out: [usize; 2],
}

/// The fused layers as backend operations: implemented for flex and for
/// autodiff over flex (`flex.rs`); the dispatch glue is generated. A layer
/// without bias passes zeros (burn's generated glue takes no optional
/// tensors).
#[backend_extension(Flex, Autodiff)]
pub trait FusedOps: Backend {
    /// act(x·W + b): x `[m, k]`, W `[k, n]`, b `[n]`.
    fn fused_linear(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        act: Act,
    ) -> FloatTensor<Self>;

    /// act(conv2d(x, W) + b): x `[b, c, h, w]`, W `[co, c, kh, kw]`.
    fn fused_conv2d(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        spec: ConvSpec,
        act: Act,
    ) -> FloatTensor<Self>;

    /// act(conv_transpose2d(x, W) + b): x `[b, ci, h, w]`, W `[ci, co, kh, kw]`.
    fn fused_conv_transpose2d(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        spec: ConvSpec,
        act: Act,
    ) -> FloatTensor<Self>;
}

/// Threads the kernels (and flex) share: rayon's global pool
/// (`RAYON_NUM_THREADS`, else one per CPU).
pub fn threads() -> usize {
    rayon::current_num_threads()
}

/// Whether `device` is burn's flex backend, directly or under autodiff.
pub fn is_flex(device: &Device) -> bool {
    use burn::backend::DispatchDevice;
    match device.as_dispatch() {
        DispatchDevice::Flex(_) => true,
        DispatchDevice::Autodiff(ad) => {
            matches!(ad.clone().inner(), DispatchDevice::Flex(_))
        }
        _ => false,
    }
}

/// The fast path is off when `SAFEPIX_KERNELS=reference` (for comparisons
/// from the command line; read once).
fn fast_enabled() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ON.get_or_init(|| std::env::var("SAFEPIX_KERNELS").map_or(true, |v| v != "reference"))
}

fn fast<const D: usize>(x: &Tensor<D>) -> bool {
    fast_enabled() && x.dtype() == DType::F32 && is_flex(&x.device())
}

/// y = act(layer(x)) for a burn `Linear` on `[rows, d_in]` inputs.
pub fn linear(layer: &Linear, x: Tensor<2>, act: Act) -> Tensor<2> {
    if !fast(&x) {
        return reference::linear(layer, x, act);
    }
    let bias = bias_or_zeros(&layer.bias, &x.device(), layer.weight.dims()[1]);
    Tensor::from_dispatch(<burn::backend::Dispatch as FusedOps>::fused_linear(
        x.into_dispatch(),
        layer.weight.val().into_dispatch(),
        bias.into_dispatch(),
        act,
    ))
}

/// A layer's bias, or zeros (untracked, so no gradient) when it has none.
fn bias_or_zeros(bias: &Option<Param<Tensor<1>>>, device: &Device, n: usize) -> Tensor<1> {
    match bias {
        Some(b) => b.val(),
        None => Tensor::zeros([n], device),
    }
}

/// Symmetric explicit (or no) padding, as `[ph, pw]`.
fn symmetric(padding: &PaddingConfig2d) -> Option<[usize; 2]> {
    match *padding {
        PaddingConfig2d::Valid => Some([0, 0]),
        PaddingConfig2d::Explicit(top, left, bottom, right) if top == bottom && left == right => {
            Some([top, left])
        }
        _ => None,
    }
}

/// y = act(layer(x)) for a burn `Conv2d`.
pub fn conv2d(layer: &Conv2d, x: Tensor<4>, act: Act) -> Tensor<4> {
    let padding = symmetric(&layer.padding);
    match padding {
        Some(padding) if fast(&x) && layer.groups == 1 && layer.dilation == [1, 1] => {
            let spec = ConvSpec {
                stride: layer.stride,
                padding,
                padding_out: [0, 0],
            };
            let bias = bias_or_zeros(&layer.bias, &x.device(), layer.weight.dims()[0]);
            Tensor::from_dispatch(<burn::backend::Dispatch as FusedOps>::fused_conv2d(
                x.into_dispatch(),
                layer.weight.val().into_dispatch(),
                bias.into_dispatch(),
                spec,
                act,
            ))
        }
        _ => reference::conv2d(layer, x, act),
    }
}

/// y = act(layer(x)) for a burn `ConvTranspose2d`.
pub fn conv_transpose2d(layer: &ConvTranspose2d, x: Tensor<4>, act: Act) -> Tensor<4> {
    if !fast(&x) || layer.groups != 1 || layer.dilation != [1, 1] {
        return reference::conv_transpose2d(layer, x, act);
    }
    let spec = ConvSpec {
        stride: layer.stride,
        padding: layer.padding,
        padding_out: layer.padding_out,
    };
    let bias = bias_or_zeros(&layer.bias, &x.device(), layer.weight.dims()[1]);
    Tensor::from_dispatch(
        <burn::backend::Dispatch as FusedOps>::fused_conv_transpose2d(
            x.into_dispatch(),
            layer.weight.val().into_dispatch(),
            bias.into_dispatch(),
            spec,
            act,
        ),
    )
}

/// burn's own path: the module's `forward`, then burn's activation. What
/// every non-flex device runs, and what the tests hold the kernels to.
pub mod reference {
    use super::*;

    /// burn's activation function for `act`.
    pub fn activate<const D: usize>(x: Tensor<D>, act: Act) -> Tensor<D> {
        match act {
            Act::Identity => x,
            Act::Relu => relu(x),
            Act::LeakyRelu(s) => leaky_relu(x, f64::from(s)),
            Act::Elu => elu(x, 1.0),
        }
    }

    pub fn linear(layer: &Linear, x: Tensor<2>, act: Act) -> Tensor<2> {
        activate(layer.forward(x), act)
    }

    pub fn conv2d(layer: &Conv2d, x: Tensor<4>, act: Act) -> Tensor<4> {
        activate(layer.forward(x), act)
    }

    pub fn conv_transpose2d(layer: &ConvTranspose2d, x: Tensor<4>, act: Act) -> Tensor<4> {
        activate(layer.forward(x), act)
    }
}
