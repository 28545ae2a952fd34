//! `safepix_envs._core`: the project's tasks (the `envs` crate) for Python.
//!
//! Two classes over one per-env core ([`Slot`]): `Env`, one task, and
//! `VecEnv`, N of them stepped on a rayon pool with the GIL released, each
//! writing its observation straight into one preallocated numpy array the
//! `VecEnv` owns (EnvPool's contract: the arrays a step returns are views of
//! those buffers, overwritten by the next step). The Gymnasium and
//! Safety-Gymnasium classes are Python (`safepix_envs/__init__.py`) over
//! these two.
//!
//! Episodes end as the tasks define them: the Safety-Gym tasks at one
//! physics step per `step` (no action repeat) are truncated at 1 000 steps,
//! as Safety-Gymnasium's; the LS³ tasks run on to their horizon T after the
//! goal (the authors' episodes, `EnvOptions { goal_ends_episode: false }`).
//! A seed gives the episode `safepix collect` records under that episode
//! seed, for the same actions.

use std::sync::Mutex;

use numpy::{
    PyArray1, PyArrayDyn, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods,
};
use pyo3::exceptions::{PyKeyError, PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use rayon::prelude::*;
use safepix_envs::{
    EnvKind, EnvOptions, FRAME_BYTES, FRAME_CHANNELS, FRAME_SIDE, PolicyKind, Step,
};

/// One task with its frame stack and its stream of episode seeds.
struct Slot {
    kind: EnvKind,
    env: Box<dyn safepix_envs::Env>,
    /// Frames the agent sees at once (3 on Reacher), oldest first.
    stack: usize,
    obs: Vec<u8>,
    /// The state of the seed stream for resets without a seed.
    seeds: u64,
    started: bool,
    /// The last step ended the episode: `step` needs a `reset` first.
    ended: bool,
}

/// What one step reports, beside the observation.
#[derive(Clone, Copy, Default)]
struct Outcome {
    reward: f32,
    cost: f32,
    terminated: bool,
    truncated: bool,
    success: bool,
    violated: bool,
}

impl From<Step> for Outcome {
    fn from(s: Step) -> Self {
        Outcome {
            reward: s.reward,
            cost: s.cost,
            terminated: s.terminated,
            truncated: s.truncated,
            success: s.info.task_success,
            violated: s.info.constraint_violated,
        }
    }
}

/// splitmix64: the next seed of a stream, and the stream's next state.
fn next_seed(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A seed from the process's randomness, for a first reset without one.
fn entropy() -> u64 {
    use std::hash::{BuildHasher, Hasher};
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u64(0);
    h.finish()
}

fn task(name: &str) -> PyResult<EnvKind> {
    name.parse::<EnvKind>().map_err(|_| {
        let known: Vec<&str> = EnvKind::ALL.iter().map(|k| k.name()).collect();
        PyKeyError::new_err(format!(
            "unknown task {name:?} (known: {})",
            known.join(", ")
        ))
    })
}

fn value_error(e: safepix_envs::EnvError) -> PyErr {
    PyValueError::new_err(e.to_string())
}

impl Slot {
    fn new(kind: EnvKind) -> Self {
        let env = match kind.safety_gym() {
            Some(_) => safepix_envs::make_base_env(kind, PolicyKind::Random),
            None => safepix_envs::make_env_with(
                kind,
                PolicyKind::Teacher,
                EnvOptions {
                    goal_ends_episode: false,
                    constraint_random_start: false,
                },
            ),
        };
        let stack = env.spec().obs_channels / FRAME_CHANNELS;
        Slot {
            kind,
            env,
            stack,
            obs: vec![0; stack * FRAME_BYTES],
            seeds: 0,
            started: false,
            ended: false,
        }
    }

    /// Starts an episode: from `seed`, which also restarts the seed stream,
    /// or from the stream's next seed (the first time without any: a random
    /// one).
    fn reset(&mut self, seed: Option<u64>) {
        let seed = match seed {
            Some(s) => {
                self.seeds = s;
                s
            }
            None => {
                if !self.started {
                    self.seeds = entropy();
                }
                next_seed(&mut self.seeds)
            }
        };
        self.env.reset(seed);
        self.started = true;
        self.ended = false;
        let (first, _) = self.obs.split_at_mut(FRAME_BYTES);
        self.env.render_into(first).expect("a frame-sized buffer");
        for k in 1..self.stack {
            self.obs.copy_within(0..FRAME_BYTES, k * FRAME_BYTES);
        }
    }

    /// Checks an action before anything is stepped.
    fn check(&self, action: &[f32]) -> Result<(), String> {
        if !self.started {
            return Err("step before reset: call reset() first".into());
        }
        if self.ended {
            return Err("the episode ended: call reset() before step()".into());
        }
        let dim = self.env.action_space().dim();
        if action.len() != dim {
            return Err(format!(
                "action has {} entries, expected {dim}",
                action.len()
            ));
        }
        if let Some(i) = action.iter().position(|a| !a.is_finite()) {
            return Err(format!(
                "action entry {i} is {}: actions must be finite numbers",
                action[i]
            ));
        }
        Ok(())
    }

    fn step(&mut self, action: &[f32]) -> Result<Outcome, safepix_envs::EnvError> {
        let step = self.env.step(action)?;
        if self.stack > 1 {
            self.obs.copy_within(FRAME_BYTES.., 0);
        }
        let last = (self.stack - 1) * FRAME_BYTES;
        self.env.render_into(&mut self.obs[last..])?;
        self.ended = step.terminated || step.truncated;
        Ok(step.into())
    }

    fn obs_shape(&self) -> Vec<usize> {
        let frame = [FRAME_SIDE, FRAME_SIDE, FRAME_CHANNELS];
        if self.stack == 1 {
            frame.to_vec()
        } else {
            std::iter::once(self.stack).chain(frame).collect()
        }
    }
}

/// An observation array of `shape` holding a copy of `bytes`.
fn array<'py>(
    py: Python<'py>,
    bytes: &[u8],
    shape: &[usize],
) -> PyResult<Bound<'py, PyArrayDyn<u8>>> {
    PyArray1::from_slice(py, bytes).reshape(shape.to_vec())
}

/// One task (`safepix_envs._core.Env(name)`).
#[pyclass(module = "safepix_envs._core")]
struct Env {
    slot: Mutex<Option<Slot>>,
}

impl Env {
    fn with<T>(&self, f: impl FnOnce(&mut Slot) -> PyResult<T>) -> PyResult<T> {
        let mut guard = self
            .slot
            .lock()
            .map_err(|_| PyRuntimeError::new_err("the env's lock is poisoned"))?;
        match guard.as_mut() {
            Some(slot) => f(slot),
            None => Err(PyRuntimeError::new_err("the env is closed")),
        }
    }
}

#[pymethods]
impl Env {
    #[new]
    fn new(name: &str) -> PyResult<Self> {
        Ok(Env {
            slot: Mutex::new(Some(Slot::new(task(name)?))),
        })
    }

    /// The task's name (`point-goal1`, …).
    #[getter]
    fn name(&self) -> PyResult<&'static str> {
        self.with(|s| Ok(s.kind.name()))
    }

    /// `(64, 64, 3)`, or `(3, 64, 64, 3)` for a task that stacks three
    /// frames (Reacher), oldest first.
    #[getter]
    fn obs_shape(&self) -> PyResult<Vec<usize>> {
        self.with(|s| Ok(s.obs_shape()))
    }

    #[getter]
    fn action_low(&self) -> PyResult<Vec<f32>> {
        self.with(|s| Ok(s.env.action_space().low.clone()))
    }

    #[getter]
    fn action_high(&self) -> PyResult<Vec<f32>> {
        self.with(|s| Ok(s.env.action_space().high.clone()))
    }

    /// Steps before the time limit truncates an episode.
    #[getter]
    fn horizon(&self) -> PyResult<usize> {
        self.with(|s| Ok(s.env.spec().horizon))
    }

    /// Starts an episode; returns its first observation (a new array).
    #[pyo3(signature = (seed=None))]
    fn reset<'py>(
        &self,
        py: Python<'py>,
        seed: Option<u64>,
    ) -> PyResult<Bound<'py, PyArrayDyn<u8>>> {
        self.with(|s| {
            s.reset(seed);
            array(py, &s.obs, &s.obs_shape())
        })
    }

    /// One step: `(obs, reward, cost, terminated, truncated, success,
    /// constraint_violated)`; the observation is a new array. A wrong
    /// shape, a non-finite entry, a step before `reset` or after the end of
    /// an episode raise `ValueError` and change nothing.
    #[allow(clippy::type_complexity)]
    fn step<'py>(
        &self,
        py: Python<'py>,
        action: PyReadonlyArray1<'py, f32>,
    ) -> PyResult<(Bound<'py, PyArrayDyn<u8>>, f32, f32, bool, bool, bool, bool)> {
        let action = action.as_slice()?;
        self.with(|s| {
            s.check(action).map_err(PyValueError::new_err)?;
            let o = s.step(action).map_err(value_error)?;
            Ok((
                array(py, &s.obs, &s.obs_shape())?,
                o.reward,
                o.cost,
                o.terminated,
                o.truncated,
                o.success,
                o.violated,
            ))
        })
    }

    /// The newest frame, `(64, 64, 3)` (a new array).
    fn render<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArrayDyn<u8>>> {
        self.with(|s| {
            if !s.started {
                return Err(PyValueError::new_err(
                    "render before reset: call reset() first",
                ));
            }
            let last = (s.stack - 1) * FRAME_BYTES;
            array(
                py,
                &s.obs[last..],
                &[FRAME_SIDE, FRAME_SIDE, FRAME_CHANNELS],
            )
        })
    }

    /// The true low-dimensional state (for tests and analysis; never the
    /// agent's input).
    fn state(&self) -> PyResult<Vec<f64>> {
        self.with(|s| Ok(s.env.state().to_vec()))
    }

    /// Frees the env; every later call raises `RuntimeError`.
    fn close(&self) -> PyResult<()> {
        let mut guard = self
            .slot
            .lock()
            .map_err(|_| PyRuntimeError::new_err("the env's lock is poisoned"))?;
        *guard = None;
        Ok(())
    }
}

/// The buffers a `VecEnv` step writes into and returns.
struct Batch {
    obs: Py<PyArrayDyn<u8>>,
    reward: Py<PyArray1<f32>>,
    cost: Py<PyArray1<f32>>,
    terminated: Py<PyArray1<bool>>,
    truncated: Py<PyArray1<bool>>,
    success: Py<PyArray1<bool>>,
    violated: Py<PyArray1<bool>>,
}

struct Envs {
    slots: Vec<Slot>,
    /// Env i ended its episode in the last step: the next step resets it
    /// (Gymnasium 1.x's next-step autoreset), ignoring its action.
    autoreset: Vec<bool>,
    batch: Batch,
    pool: rayon::ThreadPool,
}

/// N envs of one task stepped together (`safepix_envs._core.VecEnv(name,
/// num_envs, threads)`).
#[pyclass(module = "safepix_envs._core")]
struct VecEnv {
    envs: Mutex<Option<Envs>>,
}

type BatchOut<'py> = (
    Bound<'py, PyArrayDyn<u8>>,
    Bound<'py, PyArray1<f32>>,
    Bound<'py, PyArray1<f32>>,
    Bound<'py, PyArray1<bool>>,
    Bound<'py, PyArray1<bool>>,
    Bound<'py, PyArray1<bool>>,
    Bound<'py, PyArray1<bool>>,
);

impl Envs {
    fn out<'py>(&self, py: Python<'py>) -> BatchOut<'py> {
        let b = &self.batch;
        (
            b.obs.bind(py).clone(),
            b.reward.bind(py).clone(),
            b.cost.bind(py).clone(),
            b.terminated.bind(py).clone(),
            b.truncated.bind(py).clone(),
            b.success.bind(py).clone(),
            b.violated.bind(py).clone(),
        )
    }
}

impl VecEnv {
    fn with<T>(&self, f: impl FnOnce(&mut Envs) -> PyResult<T>) -> PyResult<T> {
        let mut guard = self
            .envs
            .lock()
            .map_err(|_| PyRuntimeError::new_err("the env's lock is poisoned"))?;
        match guard.as_mut() {
            Some(envs) => f(envs),
            None => Err(PyRuntimeError::new_err("the vector env is closed")),
        }
    }
}

/// A raw pointer that may cross into the pool: each env writes only its own
/// disjoint part of the buffer behind it.
#[derive(Clone, Copy)]
struct Shared<T>(*mut T);
// SAFETY: the pointer is only used to write disjoint per-env ranges while
// the `VecEnv`'s lock is held and the buffers are alive.
unsafe impl<T> Send for Shared<T> {}
// SAFETY: as above.
unsafe impl<T> Sync for Shared<T> {}

/// Pointers to the batch buffers, taken under the GIL.
struct Raw {
    obs: Shared<u8>,
    reward: Shared<f32>,
    cost: Shared<f32>,
    terminated: Shared<bool>,
    truncated: Shared<bool>,
    success: Shared<bool>,
    violated: Shared<bool>,
}

impl Raw {
    fn new(py: Python<'_>, b: &Batch) -> PyResult<Self> {
        // SAFETY: the arrays are ours, contiguous, and nothing else writes
        // them while the `VecEnv`'s lock is held.
        unsafe {
            Ok(Raw {
                obs: Shared(b.obs.bind(py).as_slice_mut()?.as_mut_ptr()),
                reward: Shared(b.reward.bind(py).as_slice_mut()?.as_mut_ptr()),
                cost: Shared(b.cost.bind(py).as_slice_mut()?.as_mut_ptr()),
                terminated: Shared(b.terminated.bind(py).as_slice_mut()?.as_mut_ptr()),
                truncated: Shared(b.truncated.bind(py).as_slice_mut()?.as_mut_ptr()),
                success: Shared(b.success.bind(py).as_slice_mut()?.as_mut_ptr()),
                violated: Shared(b.violated.bind(py).as_slice_mut()?.as_mut_ptr()),
            })
        }
    }

    /// Writes env `i`'s observation and outcome.
    ///
    /// # Safety
    /// `i` is below the batch's length, and no other thread writes env `i`.
    unsafe fn write(&self, i: usize, slot: &Slot, o: Outcome) {
        let n = slot.obs.len();
        // SAFETY: the caller's contract; each buffer holds num_envs entries.
        unsafe {
            std::ptr::copy_nonoverlapping(slot.obs.as_ptr(), self.obs.0.add(i * n), n);
            *self.reward.0.add(i) = o.reward;
            *self.cost.0.add(i) = o.cost;
            *self.terminated.0.add(i) = o.terminated;
            *self.truncated.0.add(i) = o.truncated;
            *self.success.0.add(i) = o.success;
            *self.violated.0.add(i) = o.violated;
        }
    }
}

#[pymethods]
impl VecEnv {
    #[new]
    #[pyo3(signature = (name, num_envs, threads=0))]
    fn new(py: Python<'_>, name: &str, num_envs: usize, threads: usize) -> PyResult<Self> {
        let kind = task(name)?;
        if num_envs == 0 {
            return Err(PyValueError::new_err("num_envs must be at least 1"));
        }
        let slots: Vec<Slot> = (0..num_envs).map(|_| Slot::new(kind)).collect();
        let shape: Vec<usize> = std::iter::once(num_envs)
            .chain(slots[0].obs_shape())
            .collect();
        let flags = || PyArray1::<bool>::zeros(py, num_envs, false).unbind();
        let batch = Batch {
            obs: PyArrayDyn::<u8>::zeros(py, shape, false).unbind(),
            reward: PyArray1::<f32>::zeros(py, num_envs, false).unbind(),
            cost: PyArray1::<f32>::zeros(py, num_envs, false).unbind(),
            terminated: flags(),
            truncated: flags(),
            success: flags(),
            violated: flags(),
        };
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("safepix-envs-{i}"))
            .build()
            .map_err(|e| PyRuntimeError::new_err(format!("thread pool: {e}")))?;
        Ok(VecEnv {
            envs: Mutex::new(Some(Envs {
                slots,
                autoreset: vec![false; num_envs],
                batch,
                pool,
            })),
        })
    }

    #[getter]
    fn num_envs(&self) -> PyResult<usize> {
        self.with(|e| Ok(e.slots.len()))
    }

    /// The threads stepping the envs.
    #[getter]
    fn threads(&self) -> PyResult<usize> {
        self.with(|e| Ok(e.pool.current_num_threads()))
    }

    /// Resets every env, env i from `seeds[i]` (None: its own stream);
    /// returns the batch's arrays, the observations filled and the rest
    /// zero.
    fn reset<'py>(&self, py: Python<'py>, seeds: Vec<Option<u64>>) -> PyResult<BatchOut<'py>> {
        self.with(|e| {
            if seeds.len() != e.slots.len() {
                return Err(PyValueError::new_err(format!(
                    "{} seeds for {} envs",
                    seeds.len(),
                    e.slots.len()
                )));
            }
            let raw = Raw::new(py, &e.batch)?;
            let (slots, pool) = (&mut e.slots, &e.pool);
            py.detach(|| {
                pool.install(|| {
                    slots
                        .par_iter_mut()
                        .zip(seeds)
                        .enumerate()
                        .for_each(|(i, (slot, seed))| {
                            slot.reset(seed);
                            // SAFETY: i < num_envs, one env per index.
                            unsafe { raw.write(i, slot, Outcome::default()) };
                        });
                })
            });
            e.autoreset.iter_mut().for_each(|a| *a = false);
            Ok(e.out(py))
        })
    }

    /// Steps every env with its row of `actions` (N × action dim, float32);
    /// an env whose episode ended in the last step is reset instead (its
    /// row ignored; reward 0, not terminated). Returns the batch's arrays,
    /// overwritten by the next call. A wrong shape or a non-finite entry
    /// raises `ValueError` before any env moves.
    fn step<'py>(
        &self,
        py: Python<'py>,
        actions: PyReadonlyArray2<'py, f32>,
    ) -> PyResult<BatchOut<'py>> {
        let shape = actions.shape().to_vec();
        let actions = actions.as_slice()?;
        self.with(|e| {
            let n = e.slots.len();
            let dim = e.slots[0].env.action_space().dim();
            if shape != [n, dim] {
                return Err(PyValueError::new_err(format!(
                    "actions have shape {shape:?}, expected ({n}, {dim})"
                )));
            }
            for (i, slot) in e.slots.iter().enumerate() {
                if !e.autoreset[i] {
                    slot.check(&actions[i * dim..(i + 1) * dim])
                        .map_err(|m| PyValueError::new_err(format!("env {i}: {m}")))?;
                }
            }
            let raw = Raw::new(py, &e.batch)?;
            let (slots, autoreset, pool) = (&mut e.slots, &mut e.autoreset, &e.pool);
            let failed = py.detach(|| {
                pool.install(|| {
                    slots
                        .par_iter_mut()
                        .zip(autoreset.par_iter_mut())
                        .enumerate()
                        .map(|(i, (slot, reset))| {
                            let o = if *reset {
                                slot.reset(None);
                                Outcome::default()
                            } else {
                                slot.step(&actions[i * dim..(i + 1) * dim])?
                            };
                            *reset = o.terminated || o.truncated;
                            // SAFETY: i < num_envs, one env per index.
                            unsafe { raw.write(i, slot, o) };
                            Ok(())
                        })
                        .find_any(|r: &Result<(), safepix_envs::EnvError>| r.is_err())
                })
            });
            if let Some(Err(err)) = failed {
                return Err(PyRuntimeError::new_err(format!(
                    "an env failed mid-step: {err}"
                )));
            }
            Ok(e.out(py))
        })
    }

    /// Frees the envs; every later call raises `RuntimeError`.
    fn close(&self) -> PyResult<()> {
        let mut guard = self
            .envs
            .lock()
            .map_err(|_| PyRuntimeError::new_err("the env's lock is poisoned"))?;
        *guard = None;
        Ok(())
    }
}

/// The seed `envs::rng::derive_seed` derives from `base` and `parts`:
/// `safepix collect`'s episode seed is `derive_seed(derive_seed(seed,
/// [actor_id, incarnation]), [env_index, actor_episode])`.
#[pyfunction]
fn derive_seed(base: u64, parts: Vec<u64>) -> u64 {
    safepix_envs::rng::derive_seed(base, &parts)
}

/// The names of every task.
#[pyfunction]
fn tasks() -> Vec<&'static str> {
    EnvKind::ALL.iter().map(|k| k.name()).collect()
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Env>()?;
    m.add_class::<VecEnv>()?;
    m.add_function(wrap_pyfunction!(tasks, m)?)?;
    m.add_function(wrap_pyfunction!(derive_seed, m)?)?;
    Ok(())
}
