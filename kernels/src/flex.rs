//! [`FusedOps`] on burn's flex backend: the forward kernels on
//! `FlexTensor`s, and under autodiff one backward step per fused layer
//! that keeps the input, the weight and (when the activation needs it) the
//! output, and hands back the three gradients.

use std::borrow::Cow;

use burn::backend::autodiff::{
    Autodiff,
    checkpoint::{base::Checkpointer, strategy::CheckpointStrategy},
    grads::Gradients,
    ops::{Backward, Ops, OpsKind},
};
use burn::backend::flex::FlexTensor;
use burn::backend::{Flex, TensorMetadata};
use burn::tensor::TensorData;

use crate::cpu::{self, Conv, ConvT};
use crate::{Act, ConvSpec, FusedOps};

/// Which layer a fused operation is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Layer {
    Linear,
    Conv(ConvSpec),
    ConvT(ConvSpec),
}

/// A tensor's values in row-major order (copied only when it is a strided view).
fn floats(t: &FlexTensor) -> Cow<'_, [f32]> {
    match t.as_slice::<f32>() {
        Some(s) => Cow::Borrowed(s),
        None => Cow::Owned(
            t.to_contiguous()
                .into_data()
                .try_into_vec::<f32>()
                .expect("fused kernels run on f32 tensors"),
        ),
    }
}

fn tensor(values: Vec<f32>, shape: Vec<usize>) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(values, shape))
}

fn dims(t: &FlexTensor) -> Vec<usize> {
    t.shape().to_vec()
}

/// The geometry of a convolution layer from its input and weight shapes.
fn conv_geometry(x: &[usize], w: &[usize], spec: &ConvSpec) -> Conv {
    assert_eq!(x.len(), 4, "conv2d: input [b, c, h, w], got {x:?}");
    assert_eq!(
        w[1], x[1],
        "conv2d: weight {w:?} does not take {} input channels",
        x[1]
    );
    Conv::new(
        [x[1], x[2], x[3]],
        w[0],
        [w[2], w[3]],
        spec.stride,
        spec.padding,
    )
}

fn conv_t_geometry(x: &[usize], w: &[usize], spec: &ConvSpec) -> ConvT {
    assert_eq!(
        x.len(),
        4,
        "conv_transpose2d: input [b, c, h, w], got {x:?}"
    );
    assert_eq!(
        w[0], x[1],
        "conv_transpose2d: weight {w:?} does not take {} input channels",
        x[1]
    );
    ConvT::new(
        [x[1], x[2], x[3]],
        w[1],
        [w[2], w[3]],
        spec.stride,
        spec.padding,
        spec.padding_out,
    )
}

fn forward(layer: Layer, act: Act, x: &FlexTensor, w: &FlexTensor, b: &FlexTensor) -> FlexTensor {
    let (xs, ws) = (dims(x), dims(w));
    let (xv, wv, bv) = (floats(x), floats(w), floats(b));
    let bias = Some(&bv[..]);
    match layer {
        Layer::Linear => {
            assert_eq!(xs.len(), 2, "linear: input [rows, d_in], got {xs:?}");
            let (m, k, n) = (xs[0], xs[1], ws[1]);
            assert_eq!(ws[0], k, "linear: weight {ws:?} does not take d_in = {k}");
            let mut out = vec![0.0f32; m * n];
            cpu::linear_forward(&xv, &wv, bias, act, (m, k, n), &mut out);
            tensor(out, vec![m, n])
        }
        Layer::Conv(spec) => {
            let cv = conv_geometry(&xs, &ws, &spec);
            let mut out = vec![0.0f32; xs[0] * cv.out_len()];
            cpu::conv2d_forward(&xv, xs[0], &cv, &wv, bias, act, &mut out);
            tensor(out, vec![xs[0], cv.co, cv.g.grid[0], cv.g.grid[1]])
        }
        Layer::ConvT(spec) => {
            let ct = conv_t_geometry(&xs, &ws, &spec);
            let mut out = vec![0.0f32; xs[0] * ct.g.image()];
            cpu::conv_transpose2d_forward(&xv, xs[0], &ct, &wv, bias, act, &mut out);
            tensor(out, vec![xs[0], ct.g.c, ct.g.h, ct.g.w])
        }
    }
}

/// (dx if `need_x`, dW, db) in the shapes of x, W and b.
fn backward(
    layer: Layer,
    act: Act,
    x: &FlexTensor,
    w: &FlexTensor,
    y: Option<&FlexTensor>,
    dy: &FlexTensor,
    need_x: bool,
) -> (Option<FlexTensor>, FlexTensor, FlexTensor) {
    let (xs, ws) = (dims(x), dims(w));
    let (xv, wv, dyv) = (floats(x), floats(w), floats(dy));
    let yv = y.map(floats);
    let yv = yv.as_deref();
    let (dx, dw, db, channels) = match layer {
        Layer::Linear => {
            let (m, k, n) = (xs[0], xs[1], ws[1]);
            let (dx, dw, db) = cpu::linear_backward(&xv, &wv, yv, &dyv, act, (m, k, n), need_x);
            (dx, dw, db, n)
        }
        Layer::Conv(spec) => {
            let cv = conv_geometry(&xs, &ws, &spec);
            let (dx, dw, db) = cpu::conv2d_backward(&xv, xs[0], &cv, &wv, yv, &dyv, act, need_x);
            (dx, dw, db, cv.co)
        }
        Layer::ConvT(spec) => {
            let ct = conv_t_geometry(&xs, &ws, &spec);
            let (dx, dw, db) =
                cpu::conv_transpose2d_backward(&xv, xs[0], &ct, &wv, yv, &dyv, act, need_x);
            (dx, dw, db, ct.g.c)
        }
    };
    (
        dx.map(|dx| tensor(dx, xs)),
        tensor(dw, ws),
        tensor(db, vec![channels]),
    )
}

impl FusedOps for Flex {
    fn fused_linear(x: FlexTensor, weight: FlexTensor, bias: FlexTensor, act: Act) -> FlexTensor {
        forward(Layer::Linear, act, &x, &weight, &bias)
    }

    fn fused_conv2d(
        x: FlexTensor,
        weight: FlexTensor,
        bias: FlexTensor,
        spec: ConvSpec,
        act: Act,
    ) -> FlexTensor {
        forward(Layer::Conv(spec), act, &x, &weight, &bias)
    }

    fn fused_conv_transpose2d(
        x: FlexTensor,
        weight: FlexTensor,
        bias: FlexTensor,
        spec: ConvSpec,
        act: Act,
    ) -> FlexTensor {
        forward(Layer::ConvT(spec), act, &x, &weight, &bias)
    }
}

type AdTensor = burn::backend::tensor::FloatTensor<Autodiff<Flex>>;

/// The backward step of every fused layer: parents (x, W, b).
#[derive(Debug)]
struct FusedBackward;

impl Backward<Flex, 3> for FusedBackward {
    /// (layer, activation, x, W, y when the activation needs it).
    type State = (Layer, Act, FlexTensor, FlexTensor, Option<FlexTensor>);

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [node_x, node_w, node_b] = ops.parents;
        let dy = grads.consume::<Flex>(&ops.node);
        let (layer, act, x, w, y) = ops.state;
        let (dx, dw, db) = backward(layer, act, &x, &w, y.as_ref(), &dy, node_x.is_some());
        if let Some(node) = node_x {
            grads.register::<Flex>(node.id, dx.expect("asked for dx"));
        }
        if let Some(node) = node_w {
            grads.register::<Flex>(node.id, dw);
        }
        if let Some(node) = node_b {
            grads.register::<Flex>(node.id, db);
        }
    }
}

fn fused<C: CheckpointStrategy>(
    layer: Layer,
    act: Act,
    x: AdTensor,
    w: AdTensor,
    b: AdTensor,
) -> AdTensor {
    match FusedBackward
        .prepare::<C>([x.node(), w.node(), b.node()])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => {
            let (xp, wp) = (x.primitive().clone(), w.primitive().clone());
            let y = forward(layer, act, &xp, &wp, b.primitive());
            let keep = act.needs_output().then(|| y.clone());
            prep.finish((layer, act, xp, wp, keep), y)
        }
        OpsKind::UnTracked(prep) => prep.finish(forward(
            layer,
            act,
            x.primitive(),
            w.primitive(),
            b.primitive(),
        )),
    }
}

impl<C: CheckpointStrategy> FusedOps for Autodiff<Flex, C> {
    fn fused_linear(x: AdTensor, weight: AdTensor, bias: AdTensor, act: Act) -> AdTensor {
        fused::<C>(Layer::Linear, act, x, weight, bias)
    }

    fn fused_conv2d(
        x: AdTensor,
        weight: AdTensor,
        bias: AdTensor,
        spec: ConvSpec,
        act: Act,
    ) -> AdTensor {
        fused::<C>(Layer::Conv(spec), act, x, weight, bias)
    }

    fn fused_conv_transpose2d(
        x: AdTensor,
        weight: AdTensor,
        bias: AdTensor,
        spec: ConvSpec,
        act: Act,
    ) -> AdTensor {
        fused::<C>(Layer::ConvT(spec), act, x, weight, bias)
    }
}
