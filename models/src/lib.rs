//! burn model definitions shared by the learner (training) and the actors
//! (acting), and the byte format weights travel in.
//!
//! Modules carry no backend type parameter (burn 0.22): the device is chosen
//! at run time, once, by the process (`Device::flex()` on CPU, wgpu where a
//! GPU exists). This crate knows nothing of iceoryx2 or envs.

pub mod ls3;
pub mod slac;

use burn::module::{Module, ModuleVisitor, Param};
use burn::prelude::*;
use burn::store::ModuleRecord;
use burn::tensor::Bytes;

/// The run-time burn device of a process.
pub type ModelDevice = Device;

/// Errors of moving weights between processes.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("weights bytes do not decode as a burn record: {0}")]
    Decode(String),
    #[error("weights record does not fit the model: {0}")]
    Load(String),
    #[error("burn device unavailable: {0}")]
    Device(String),
}

/// A run's resolved configuration (`slac.json`, `ls3.json`) that cannot be
/// used: a file that does not read or parse, or a value outside its range
/// (the message names the key, what it must be and what was found).
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{op} {}: {detail}", path.display())]
    File {
        op: &'static str,
        path: std::path::PathBuf,
        detail: String,
    },
    #[error("{0}")]
    Invalid(String),
}

impl ConfigError {
    /// The JSON file at `path`, parsed (its own errors name the file).
    pub(crate) fn read_json<T: serde::de::DeserializeOwned>(
        path: &std::path::Path,
    ) -> Result<T, Self> {
        let file = |op, detail: String| Self::File {
            op,
            path: path.to_owned(),
            detail,
        };
        let text = std::fs::read_to_string(path).map_err(|e| file("read", e.to_string()))?;
        serde_json::from_str(&text).map_err(|e| file("parse", e.to_string()))
    }
}

/// Returns [`ConfigError::Invalid`] with the formatted message unless
/// `cond` holds.
macro_rules! ensure_valid {
    ($cond:expr, $($message:tt)+) => {
        if !$cond {
            return Err($crate::ConfigError::Invalid(format!($($message)+)));
        }
    };
}
pub(crate) use ensure_valid;

/// The burn devices a process can choose.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeviceChoice {
    /// burn's flex CPU backend.
    Cpu,
    /// burn-wgpu (a GPU, or Mesa's software Vulkan where there is none).
    Wgpu,
}

/// Opens a device once at start-up.
pub fn open_device(choice: DeviceChoice) -> Result<Device, ModelError> {
    match choice {
        DeviceChoice::Cpu => Ok(Device::flex()),
        DeviceChoice::Wgpu => Device::wgpu_options()
            .init()
            .map_err(|e| ModelError::Device(e.to_string())),
    }
}

/// What a `bench learner` workload measured: milliseconds per call, the
/// median of `reps` timed calls after one warm-up call, and the kernels'
/// multiply-adds in the warm-up call (their gemm's; 0 off flex).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Timing {
    pub ms: f64,
    pub macs: u64,
}

impl Timing {
    /// GFLOP/s of the kernels' products (2 FLOPs a multiply-add); `None`
    /// where nothing went through them (wgpu).
    pub fn gflops(&self) -> Option<f64> {
        (self.macs > 0 && self.ms > 0.0).then(|| 2.0 * self.macs as f64 / (self.ms * 1e6))
    }
}

/// `f` timed: the median of `reps` calls after one warm-up call, whose
/// multiply-adds are counted.
pub(crate) fn timed(reps: usize, mut f: impl FnMut()) -> Timing {
    let before = safepix_kernels::cpu::macs();
    f();
    let macs = safepix_kernels::cpu::macs() - before;
    let mut times: Vec<f64> = (0..reps.max(1))
        .map(|_| {
            let t0 = std::time::Instant::now();
            f();
            t0.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    times.sort_by(f64::total_cmp);
    Timing {
        ms: times[times.len() / 2],
        macs,
    }
}

/// Serializes a module's parameters (of any device, autodiff or not).
pub fn save_module<M: Module>(module: &M) -> Vec<u8> {
    module
        .clone()
        .into_record()
        .into_bytes()
        .expect("a module record always serializes")
        .to_vec()
}

/// Loads serialized parameters into a freshly initialised module on `device`.
pub fn load_module<M: Module>(fresh: M, bytes: &[u8], device: &Device) -> Result<M, ModelError> {
    let record = ModuleRecord::from_bytes(Bytes::from_bytes_vec(bytes.to_vec()))
        .map_err(|e| ModelError::Decode(format!("{e:?}")))?;
    let fresh = fresh.to_device(device);
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| fresh.load_record(record))).map_err(
        |p| {
            let msg = p
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| p.downcast_ref::<&str>().map(|s| (*s).to_owned()));
            ModelError::Load(msg.unwrap_or_else(|| "load_record panicked".into()))
        },
    )
}

/// Optimizers' states for a checkpoint: each burn optimizer record, prefixed
/// by its length (u64, little-endian), in the order given. Records refer to
/// parameters by id, which a module record (`save_module`) carries: restore
/// the modules and their optimizers from one checkpoint.
pub fn save_optimizers(optims: &[&burn::optim::ModuleOptimizer]) -> Result<Vec<u8>, ModelError> {
    let mut out = Vec::new();
    for o in optims {
        let b = o
            .to_record()
            .into_bytes()
            .map_err(|e| ModelError::Decode(format!("optimizer state: {e:?}")))?;
        out.extend((b.len() as u64).to_le_bytes());
        out.extend_from_slice(&b);
    }
    Ok(out)
}

/// Loads [`save_optimizers`]'s bytes into `optims` (the same count and
/// order). Malformed bytes are refused before any optimizer changes.
///
/// burn materialises the loaded state on its default device and moves it to
/// the parameters' device at the next step; with the wgpu feature built in,
/// that default is wgpu (a Vulkan driver is initialised even on a CPU run)
/// unless `BURN_DEVICE` names another: the supervisor sets `BURN_DEVICE=flex`
/// for the processes of a CPU run.
pub fn load_optimizers(
    bytes: &[u8],
    optims: &mut [&mut burn::optim::ModuleOptimizer],
) -> Result<(), ModelError> {
    use burn::optim::OptimizerRecord;
    let bad = |what: &str| ModelError::Decode(format!("optimizer state: {what}"));
    let mut records = Vec::with_capacity(optims.len());
    let mut rest = bytes;
    for _ in 0..optims.len() {
        let (len, tail) = rest
            .split_first_chunk::<8>()
            .ok_or_else(|| bad("truncated"))?;
        let len = usize::try_from(u64::from_le_bytes(*len)).map_err(|_| bad("length"))?;
        if tail.len() < len {
            return Err(bad("truncated"));
        }
        let (chunk, tail) = tail.split_at(len);
        records.push(
            OptimizerRecord::from_bytes(Bytes::from_bytes_vec(chunk.to_vec()))
                .map_err(|e| bad(&format!("{e:?}")))?,
        );
        rest = tail;
    }
    if !rest.is_empty() {
        return Err(bad("trailing bytes"));
    }
    for (o, record) in optims.iter_mut().zip(records) {
        let taken = std::mem::replace(&mut **o, burn::optim::AdamConfig::new().init());
        **o = taken.load_record(record);
    }
    Ok(())
}

/// Names and shapes of every float parameter, in visiting order.
pub fn parameter_layout<M: Module>(module: &M) -> Vec<(String, Vec<usize>)> {
    #[derive(Default)]
    struct Layout {
        path: Vec<String>,
        out: Vec<(String, Vec<usize>)>,
    }
    impl ModuleVisitor for Layout {
        fn enter_module(&mut self, name: &str, _container: &str) {
            self.path.push(name.to_owned());
        }
        fn exit_module(&mut self, _name: &str, _container: &str) {
            self.path.pop();
        }
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
            self.out
                .push((self.path.join("."), p.lazy_shape().to_vec()));
        }
    }
    let mut v = Layout::default();
    module.visit(&mut v);
    v.out
}

/// Fault injection: `module` with a NaN in the first value of its first
/// float parameter (the tests of what a learner refuses to publish).
pub fn poison_first<M: Module>(module: M) -> M {
    use burn::module::ModuleMapper;
    struct First(bool);
    impl ModuleMapper for First {
        fn map_float<const D: usize>(&mut self, p: Param<Tensor<D>>) -> Param<Tensor<D>> {
            if !std::mem::replace(&mut self.0, false) {
                return p;
            }
            p.map(|t| {
                let shape = t.shape();
                let mut v = t
                    .clone()
                    .into_data()
                    .try_into_vec::<f32>()
                    .unwrap_or_default();
                if let Some(x) = v.first_mut() {
                    *x = f32::NAN;
                }
                Tensor::from_data(burn::tensor::TensorData::new(v, shape), &t.device())
                    .require_grad()
            })
        }
    }
    module.map(&mut First(true))
}

/// Every float parameter value of `module` as bits, in visiting order: two
/// modules hold the same weights exactly when these agree (their record
/// bytes also carry random parameter ids, which differ between processes).
pub fn parameter_bits<M: Module>(module: &M) -> Vec<u32> {
    #[derive(Default)]
    struct Bits(Vec<u32>);
    impl ModuleVisitor for Bits {
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
            self.0
                .extend(p.val().into_data().iter::<f32>().map(f32::to_bits));
        }
    }
    let mut v = Bits::default();
    module.visit(&mut v);
    v.0
}

/// The first float parameter (by path, in visiting order) holding a NaN or
/// an infinity, and how many of its values are: weights that must never be
/// published.
pub fn first_non_finite<M: Module>(module: &M) -> Option<(String, usize)> {
    #[derive(Default)]
    struct Scan {
        path: Vec<String>,
        found: Option<(String, usize)>,
    }
    impl ModuleVisitor for Scan {
        fn enter_module(&mut self, name: &str, _container: &str) {
            self.path.push(name.to_owned());
        }
        fn exit_module(&mut self, _name: &str, _container: &str) {
            self.path.pop();
        }
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
            if self.found.is_some() {
                return;
            }
            let data = p.val().into_data();
            let bad = match data.iter::<f32>().filter(|v| !v.is_finite()).count() {
                0 => return,
                n => n,
            };
            self.found = Some((self.path.join("."), bad));
        }
    }
    let mut v = Scan::default();
    module.visit(&mut v);
    v.found
}

/// FNV-1a over a model's name and its parameter names and shapes: two
/// processes agree on it exactly when they can exchange weights.
pub fn layout_hash<M: Module>(model_name: &str, module: &M) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |bytes: &[u8]| {
        for &b in bytes {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
    };
    eat(model_name.as_bytes());
    for (name, shape) in parameter_layout(module) {
        eat(name.as_bytes());
        for d in shape {
            eat(&(d as u64).to_le_bytes());
        }
        eat(b";");
    }
    h
}
