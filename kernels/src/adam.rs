//! Adam with its whole update in one pass over each parameter on flex.
//!
//! burn's `Adam` runs thirteen tensor operations per parameter per step,
//! each a serial loop that allocates its output: for the LS³ VAE's 1.8 M
//! parameters that was tens of milliseconds a step whatever the batch. This
//! is the same algorithm with the same arithmetic, in the same order, one
//! loop per parameter (threads over chunks of large ones), and the same
//! state type — [`burn::optim::AdamState`] — so its records (checkpoints)
//! are burn's and load either way. Off flex it is burn's `Adam`.

use burn::backend::Flex;
use burn::backend::flex::FlexTensor;
use burn::optim::{
    Adam, AdamConfig, AdamState, AdaptiveMomentumState, LearningRate, ModuleOptimizer, Optimizer,
};
use burn::prelude::*;
use burn::tensor::{DType, TensorData};
use rayon::prelude::*;

/// Elements per thread task of one parameter's update.
const CHUNK: usize = 1 << 16;

/// Adam (β₁ 0.9, β₂ 0.999, no weight decay, no AMSGrad) with a fused update
/// on flex.
#[derive(Clone)]
pub struct FusedAdam {
    beta_1: f32,
    beta_2: f32,
    epsilon: f32,
    /// burn's own, for other devices.
    burn: Adam,
}

impl std::fmt::Debug for FusedAdam {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FusedAdam")
            .field("beta_1", &self.beta_1)
            .field("beta_2", &self.beta_2)
            .field("epsilon", &self.epsilon)
            .finish_non_exhaustive()
    }
}

impl FusedAdam {
    /// burn's `AdamConfig::new().with_epsilon(epsilon)`.
    pub fn new(epsilon: f32) -> Self {
        Self {
            beta_1: 0.9,
            beta_2: 0.999,
            epsilon,
            burn: AdamConfig::new().with_epsilon(epsilon).build(),
        }
    }

    /// As a module optimizer (what `AdamConfig::init` returns).
    pub fn init(self) -> ModuleOptimizer {
        ModuleOptimizer::from(self)
    }
}

fn flex<const D: usize>(t: Tensor<D>) -> Option<FlexTensor> {
    if t.dtype() != DType::F32 || !crate::fast_enabled() {
        return None;
    }
    t.try_into_primitive::<Flex>().ok()
}

fn floats(t: FlexTensor) -> Vec<f32> {
    t.into_data().try_into_vec::<f32>().expect("an f32 tensor")
}

fn make<const D: usize>(values: Vec<f32>, shape: burn::tensor::Shape) -> Tensor<D> {
    Tensor::from_primitive::<Flex>(FlexTensor::from_data(TensorData::new(values, shape)))
}

impl Optimizer for FusedAdam {
    type State<const D: usize> = AdamState<D>;

    fn step<const D: usize>(
        &self,
        lr: LearningRate,
        tensor: Tensor<D>,
        grad: Tensor<D>,
        state: Option<AdamState<D>>,
    ) -> (Tensor<D>, Option<AdamState<D>>) {
        let on_flex = crate::is_flex(&tensor.device())
            && !tensor.device().is_autodiff()
            && tensor.dtype() == DType::F32
            && crate::fast_enabled();
        if !on_flex {
            return self.burn.step(lr, tensor, grad, state);
        }
        let shape = tensor.shape();
        let (Some(p), Some(g)) = (flex(tensor.clone()), flex(grad.clone())) else {
            return self.burn.step(lr, tensor, grad, state);
        };
        let (mut p, g) = (floats(p), floats(g));
        let (b1, b2) = (self.beta_1, self.beta_2);
        let (f1, f2) = (1.0 - b1, 1.0 - b2);
        let (mut m1, mut m2, time) = match state {
            Some(s) => {
                let m = s.momentum;
                match (flex(m.moment_1.clone()), flex(m.moment_2.clone())) {
                    (Some(a), Some(b)) if m.max_moment_2.is_none() => {
                        (Some(floats(a)), Some(floats(b)), m.time + 1)
                    }
                    _ => {
                        return self.burn.step(lr, tensor, grad, Some(AdamState::new(m)));
                    }
                }
            }
            None => (None, None, 1),
        };
        let fresh = m1.is_none();
        let mut m1v = m1.take().unwrap_or_else(|| vec![0.0; g.len()]);
        let mut m2v = m2.take().unwrap_or_else(|| vec![0.0; g.len()]);
        // burn's scalars, computed as burn computes them (f32).
        let t = time as i32;
        let bc2 = (1.0 - b2.powi(t)).sqrt();
        let combined = bc2 / (1.0 - b1.powi(t));
        let eps = self.epsilon * bc2;
        let lr = lr as f32;
        let update = |p: &mut [f32], g: &[f32], m1: &mut [f32], m2: &mut [f32]| {
            for (((p, &g), m1), m2) in p.iter_mut().zip(g).zip(m1).zip(m2) {
                if fresh {
                    *m1 = g * f1;
                    *m2 = (g * g) * f2;
                } else {
                    *m1 = *m1 * b1 + g * f1;
                    *m2 = *m2 * b2 + (g * g) * f2;
                }
                let step = (*m1 * combined) / (m2.sqrt() + eps);
                *p -= step * lr;
            }
        };
        if p.len() <= CHUNK {
            update(&mut p, &g, &mut m1v, &mut m2v);
        } else {
            p.par_chunks_mut(CHUNK)
                .zip(g.par_chunks(CHUNK))
                .zip(m1v.par_chunks_mut(CHUNK))
                .zip(m2v.par_chunks_mut(CHUNK))
                .for_each(|(((p, g), m1), m2)| update(p, g, m1, m2));
        }
        let state = AdamState::new(AdaptiveMomentumState::new(
            time,
            make(m1v, shape.clone()),
            make(m2v, shape.clone()),
        ));
        (make(p, shape), Some(state))
    }

    fn to_device<const D: usize>(state: AdamState<D>, device: &Device) -> AdamState<D> {
        <Adam as Optimizer>::to_device(state, device)
    }
}
