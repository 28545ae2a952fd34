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

use std::sync::{Arc, Mutex, mpsc};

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

/// The buffers a `VecEnv` step (or `recv`) writes into and returns.
struct Batch {
    obs: Py<PyArrayDyn<u8>>,
    reward: Py<PyArray1<f32>>,
    cost: Py<PyArray1<f32>>,
    terminated: Py<PyArray1<bool>>,
    truncated: Py<PyArray1<bool>>,
    success: Py<PyArray1<bool>>,
    violated: Py<PyArray1<bool>>,
    /// Which env each row is (the identity for `step`; `recv`'s order).
    env_id: Py<PyArray1<i64>>,
}

impl Batch {
    fn new(py: Python<'_>, rows: usize, obs_shape: &[usize]) -> Self {
        let shape: Vec<usize> = std::iter::once(rows)
            .chain(obs_shape.iter().copied())
            .collect();
        let flags = || PyArray1::<bool>::zeros(py, rows, false).unbind();
        let ids: Vec<i64> = (0..rows as i64).collect();
        Batch {
            obs: PyArrayDyn::<u8>::zeros(py, shape, false).unbind(),
            reward: PyArray1::<f32>::zeros(py, rows, false).unbind(),
            cost: PyArray1::<f32>::zeros(py, rows, false).unbind(),
            terminated: flags(),
            truncated: flags(),
            success: flags(),
            violated: flags(),
            env_id: PyArray1::from_vec(py, ids).unbind(),
        }
    }

    fn out<'py>(&self, py: Python<'py>) -> BatchOut<'py> {
        (
            self.obs.bind(py).clone(),
            self.reward.bind(py).clone(),
            self.cost.bind(py).clone(),
            self.terminated.bind(py).clone(),
            self.truncated.bind(py).clone(),
            self.success.bind(py).clone(),
            self.violated.bind(py).clone(),
            self.env_id.bind(py).clone(),
        )
    }
}

type BatchOut<'py> = (
    Bound<'py, PyArrayDyn<u8>>,
    Bound<'py, PyArray1<f32>>,
    Bound<'py, PyArray1<f32>>,
    Bound<'py, PyArray1<bool>>,
    Bound<'py, PyArray1<bool>>,
    Bound<'py, PyArray1<bool>>,
    Bound<'py, PyArray1<bool>>,
    Bound<'py, PyArray1<i64>>,
);

/// One env of a `VecEnv`, with its next-step autoreset.
struct Member {
    slot: Slot,
    /// The last step ended the episode: the next step resets the env
    /// instead (Gymnasium 1.x's next-step autoreset), ignoring its action.
    autoreset: bool,
}

impl Member {
    fn advance(&mut self, action: &[f32]) -> Result<Outcome, safepix_envs::EnvError> {
        let o = if self.autoreset {
            self.slot.reset(None);
            Outcome::default()
        } else {
            self.slot.step(action)?
        };
        self.autoreset = o.terminated || o.truncated;
        Ok(o)
    }
}

/// What an env stepped by `send` hands to `recv`.
type Done = Result<(usize, Outcome, Vec<u8>), String>;

struct Envs {
    members: Vec<Arc<Mutex<Member>>>,
    dim: usize,
    batch: Batch,
    pool: Arc<rayon::ThreadPool>,
    /// `send` / `recv`: envs stepping in the background, what they hand
    /// back, and `recv`'s own buffers (`batch_size` rows).
    busy: Vec<bool>,
    in_flight: usize,
    done_tx: mpsc::Sender<Done>,
    /// (In a mutex so a thread without the GIL may wait on it.)
    done_rx: Mutex<mpsc::Receiver<Done>>,
    received: Batch,
    batch_size: usize,
}

/// N envs of one task stepped together (`safepix_envs._core.VecEnv(name,
/// num_envs, threads, batch_size)`).
#[pyclass(module = "safepix_envs._core")]
struct VecEnv {
    envs: Mutex<Option<Envs>>,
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
// SAFETY: the pointer is only used to write disjoint per-row ranges while
// the `VecEnv`'s lock is held and the buffers are alive.
unsafe impl<T> Send for Shared<T> {}
// SAFETY: as above.
unsafe impl<T> Sync for Shared<T> {}

/// Pointers to a batch's buffers, taken under the GIL.
struct Raw {
    obs: Shared<u8>,
    reward: Shared<f32>,
    cost: Shared<f32>,
    terminated: Shared<bool>,
    truncated: Shared<bool>,
    success: Shared<bool>,
    violated: Shared<bool>,
    env_id: Shared<i64>,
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
                env_id: Shared(b.env_id.bind(py).as_slice_mut()?.as_mut_ptr()),
            })
        }
    }

    /// Writes row `row`: env `id`'s observation `obs` and outcome.
    ///
    /// # Safety
    /// `row` is below the batch's rows, `obs` is one observation long, and
    /// no other thread writes row `row`.
    unsafe fn write(&self, row: usize, id: usize, obs: &[u8], o: Outcome) {
        let n = obs.len();
        // SAFETY: the caller's contract; each buffer holds `rows` entries.
        unsafe {
            std::ptr::copy_nonoverlapping(obs.as_ptr(), self.obs.0.add(row * n), n);
            *self.reward.0.add(row) = o.reward;
            *self.cost.0.add(row) = o.cost;
            *self.terminated.0.add(row) = o.terminated;
            *self.truncated.0.add(row) = o.truncated;
            *self.success.0.add(row) = o.success;
            *self.violated.0.add(row) = o.violated;
            *self.env_id.0.add(row) = id as i64;
        }
    }
}

fn lock(m: &Mutex<Member>) -> std::sync::MutexGuard<'_, Member> {
    // A panic in an env would have poisoned it; its state is still whole
    // (an env's step either ends or panics before writing).
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl Envs {
    fn refuse_in_flight(&self, what: &str) -> PyResult<()> {
        if self.in_flight > 0 {
            return Err(PyRuntimeError::new_err(format!(
                "{what} while {} envs sent with send() are not received: call recv() first",
                self.in_flight
            )));
        }
        Ok(())
    }

    /// Checks `actions` (rows of `dim`) for the envs `ids` before any moves.
    fn check(&self, actions: &[f32], ids: impl IntoIterator<Item = usize>) -> PyResult<()> {
        for (row, i) in ids.into_iter().enumerate() {
            let m = lock(&self.members[i]);
            if !m.autoreset {
                m.slot
                    .check(&actions[row * self.dim..(row + 1) * self.dim])
                    .map_err(|e| PyValueError::new_err(format!("env {i}: {e}")))?;
            }
        }
        Ok(())
    }
}

#[pymethods]
impl VecEnv {
    #[new]
    #[pyo3(signature = (name, num_envs, threads=0, batch_size=None))]
    fn new(
        py: Python<'_>,
        name: &str,
        num_envs: usize,
        threads: usize,
        batch_size: Option<usize>,
    ) -> PyResult<Self> {
        let kind = task(name)?;
        if num_envs == 0 {
            return Err(PyValueError::new_err("num_envs must be at least 1"));
        }
        let batch_size = batch_size.unwrap_or(num_envs);
        if !(1..=num_envs).contains(&batch_size) {
            return Err(PyValueError::new_err(format!(
                "batch_size {batch_size} must be in 1..={num_envs}"
            )));
        }
        let members: Vec<Arc<Mutex<Member>>> = (0..num_envs)
            .map(|_| {
                Arc::new(Mutex::new(Member {
                    slot: Slot::new(kind),
                    autoreset: false,
                }))
            })
            .collect();
        let (obs_shape, dim) = {
            let m = lock(&members[0]);
            (m.slot.obs_shape(), m.slot.env.action_space().dim())
        };
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("safepix-envs-{i}"))
            .build()
            .map_err(|e| PyRuntimeError::new_err(format!("thread pool: {e}")))?;
        let (done_tx, done_rx) = mpsc::channel();
        Ok(VecEnv {
            envs: Mutex::new(Some(Envs {
                batch: Batch::new(py, num_envs, &obs_shape),
                received: Batch::new(py, batch_size, &obs_shape),
                members,
                dim,
                pool: Arc::new(pool),
                busy: vec![false; num_envs],
                in_flight: 0,
                done_tx,
                done_rx: Mutex::new(done_rx),
                batch_size,
            })),
        })
    }

    #[getter]
    fn num_envs(&self) -> PyResult<usize> {
        self.with(|e| Ok(e.members.len()))
    }

    /// The threads stepping the envs.
    #[getter]
    fn threads(&self) -> PyResult<usize> {
        self.with(|e| Ok(e.pool.current_num_threads()))
    }

    /// How many envs `recv` returns.
    #[getter]
    fn batch_size(&self) -> PyResult<usize> {
        self.with(|e| Ok(e.batch_size))
    }

    /// Resets every env, env i from `seeds[i]` (None: its own stream);
    /// returns the batch's arrays, the observations filled and the rest
    /// zero.
    fn reset<'py>(&self, py: Python<'py>, seeds: Vec<Option<u64>>) -> PyResult<BatchOut<'py>> {
        self.with(|e| {
            e.refuse_in_flight("reset()")?;
            if seeds.len() != e.members.len() {
                return Err(PyValueError::new_err(format!(
                    "{} seeds for {} envs",
                    seeds.len(),
                    e.members.len()
                )));
            }
            let raw = Raw::new(py, &e.batch)?;
            let (members, pool) = (&e.members, &e.pool);
            py.detach(|| {
                pool.install(|| {
                    members
                        .par_iter()
                        .zip(seeds)
                        .enumerate()
                        .for_each(|(i, (m, seed))| {
                            let mut m = lock(m);
                            m.slot.reset(seed);
                            m.autoreset = false;
                            // SAFETY: i < num_envs, one env per row.
                            unsafe { raw.write(i, i, &m.slot.obs, Outcome::default()) };
                        });
                })
            });
            Ok(e.batch.out(py))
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
            e.refuse_in_flight("step()")?;
            let n = e.members.len();
            if shape != [n, e.dim] {
                return Err(PyValueError::new_err(format!(
                    "actions have shape {shape:?}, expected ({n}, {})",
                    e.dim
                )));
            }
            e.check(actions, 0..n)?;
            let raw = Raw::new(py, &e.batch)?;
            let (members, pool, dim) = (&e.members, &e.pool, e.dim);
            let one = |i: usize, m: &Mutex<Member>| -> Result<(), safepix_envs::EnvError> {
                let mut m = lock(m);
                let o = m.advance(&actions[i * dim..(i + 1) * dim])?;
                // SAFETY: i < num_envs, one env per row.
                unsafe { raw.write(i, i, &m.slot.obs, o) };
                Ok(())
            };
            let failed = py.detach(|| {
                if n == 1 {
                    // No pool for one env: its dispatch would cost more than
                    // a cheap task's step.
                    return Some(one(0, &members[0]));
                }
                // One contiguous run of envs per thread.
                let chunk = n.div_ceil(pool.current_num_threads());
                pool.install(|| {
                    members
                        .par_iter()
                        .with_min_len(chunk)
                        .enumerate()
                        .map(|(i, m)| one(i, m))
                        .find_any(|r| r.is_err())
                })
            });
            if let Some(Err(err)) = failed {
                return Err(PyRuntimeError::new_err(format!(
                    "an env failed mid-step: {err}"
                )));
            }
            Ok(e.batch.out(py))
        })
    }

    /// EnvPool's asynchronous half: starts stepping the envs `env_ids` with
    /// the rows of `actions` in the background and returns at once; `recv`
    /// collects them. An env may be sent again only after `recv` returned
    /// it. The checks of `step` apply, before any env moves.
    fn send(&self, actions: PyReadonlyArray2<'_, f32>, env_ids: Vec<usize>) -> PyResult<()> {
        let shape = actions.shape().to_vec();
        let actions = actions.as_slice()?;
        self.with(|e| {
            let n = e.members.len();
            if shape != [env_ids.len(), e.dim] {
                return Err(PyValueError::new_err(format!(
                    "actions have shape {shape:?}, expected ({}, {}) for {} env ids",
                    env_ids.len(),
                    e.dim,
                    env_ids.len()
                )));
            }
            let mut seen = vec![false; n];
            for &i in &env_ids {
                if i >= n {
                    return Err(PyValueError::new_err(format!(
                        "env id {i} is not below num_envs {n}"
                    )));
                }
                if e.busy[i] || seen[i] {
                    return Err(PyValueError::new_err(format!(
                        "env {i} was sent and not received yet"
                    )));
                }
                seen[i] = true;
            }
            e.check(actions, env_ids.iter().copied())?;
            for (row, &i) in env_ids.iter().enumerate() {
                e.busy[i] = true;
                e.in_flight += 1;
                let member = Arc::clone(&e.members[i]);
                let action = actions[row * e.dim..(row + 1) * e.dim].to_vec();
                let tx = e.done_tx.clone();
                e.pool.spawn(move || {
                    let mut m = lock(&member);
                    let done = m
                        .advance(&action)
                        .map(|o| (i, o, m.slot.obs.clone()))
                        .map_err(|err| format!("env {i} failed mid-step: {err}"));
                    let _ = tx.send(done);
                });
            }
            Ok(())
        })
    }

    /// Waits for the first `batch_size` envs sent with `send` to finish and
    /// returns their arrays in the order they finished, `env_id` saying
    /// which env each row is (overwritten by the next `recv`).
    fn recv<'py>(&self, py: Python<'py>) -> PyResult<BatchOut<'py>> {
        self.with(|e| {
            if e.in_flight < e.batch_size {
                return Err(PyRuntimeError::new_err(format!(
                    "recv() waits for {} envs but {} are in flight: send() more first",
                    e.batch_size, e.in_flight
                )));
            }
            let raw = Raw::new(py, &e.received)?;
            let (rx, k) = (&e.done_rx, e.batch_size);
            let got: Vec<Done> = py.detach(|| {
                let rx = rx.lock().unwrap_or_else(|e| e.into_inner());
                (0..k)
                    .map(|_| rx.recv().map_err(|err| err.to_string()).and_then(|d| d))
                    .collect()
            });
            e.in_flight -= k;
            let mut failure = None;
            for (row, done) in got.into_iter().enumerate() {
                match done {
                    Ok((i, o, obs)) => {
                        e.busy[i] = false;
                        // SAFETY: row < batch_size, written by this thread only.
                        unsafe { raw.write(row, i, &obs, o) };
                    }
                    Err(msg) => failure = Some(msg),
                }
            }
            if let Some(msg) = failure {
                return Err(PyRuntimeError::new_err(msg));
            }
            Ok(e.received.out(py))
        })
    }

    /// Frees the envs (after the ones in flight finish); every later call
    /// raises `RuntimeError`.
    fn close(&self, py: Python<'_>) -> PyResult<()> {
        let mut guard = self
            .envs
            .lock()
            .map_err(|_| PyRuntimeError::new_err("the env's lock is poisoned"))?;
        if let Some(e) = guard.as_ref() {
            let (rx, k) = (&e.done_rx, e.in_flight);
            py.detach(|| {
                let rx = rx.lock().unwrap_or_else(|e| e.into_inner());
                (0..k).for_each(|_| drop(rx.recv()));
            });
        }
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
