//! Seeded, headless environments for safepix.
//!
//! Every environment renders its own 64×64 RGB8 observation on the CPU straight
//! into a caller-supplied `&mut [u8]`, so an actor can draw into a loaned
//! shared-memory sample and nothing is copied. This crate deliberately knows
//! nothing of iceoryx2 or burn (see `ARCHITECTURE.md`).
//!
//! The contract every environment keeps (`../shared/spec/envs.md`):
//! - `reset(seed)` then `render_into` gives the first observation;
//! - `step(action)` clips the action to the box, rejects NaN / inf with
//!   [`EnvError::NonFiniteAction`] without touching the state;
//! - the same seed and actions give bit-identical states and pixels.

pub mod episode_end;
pub mod hash;
pub mod navigation;
pub mod pushing;
pub mod reacher;
pub mod registry;
pub mod render3d;
pub mod rng;
pub mod safety_gym;
#[cfg(test)]
pub(crate) mod testing;

pub use episode_end::EnvOptions;
pub use registry::{
    EnvKind, PolicyKind, frame_revision, make_base_env, make_env, make_env_with, make_policy,
    make_policy_with, planar_position, state_labels, supports, teacher_noise,
};

/// Width and height of every observation frame, in pixels.
pub const FRAME_SIDE: usize = 64;
/// Channels of one rendered frame (RGB8).
pub const FRAME_CHANNELS: usize = 3;
/// Bytes of one rendered 64×64 RGB8 frame.
pub const FRAME_BYTES: usize = FRAME_SIDE * FRAME_SIDE * FRAME_CHANNELS;

/// An axis-aligned box of allowed actions.
#[derive(Debug, Clone, PartialEq)]
pub struct BoxSpace {
    pub low: Vec<f32>,
    pub high: Vec<f32>,
}

impl BoxSpace {
    /// A box with the same bound `[-limit, limit]` on each of `dim` axes.
    pub fn symmetric(dim: usize, limit: f32) -> Self {
        Self {
            low: vec![-limit; dim],
            high: vec![limit; dim],
        }
    }

    pub fn dim(&self) -> usize {
        self.low.len()
    }

    /// Checks `action` has the right length and finite entries, then clips it
    /// into `out`. Nothing is written when the action is rejected.
    pub fn clip_into(&self, action: &[f32], out: &mut [f32]) -> Result<(), EnvError> {
        if action.len() != self.dim() {
            return Err(EnvError::ActionDim {
                expected: self.dim(),
                found: action.len(),
            });
        }
        if let Some(index) = action.iter().position(|a| !a.is_finite()) {
            return Err(EnvError::NonFiniteAction {
                index,
                value: action[index],
            });
        }
        for (i, &a) in action.iter().enumerate() {
            out[i] = a.clamp(self.low[i], self.high[i]);
        }
        Ok(())
    }
}

/// What one step reports beside reward and cost.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StepInfo {
    /// The post-step state is inside the goal set.
    pub task_success: bool,
    /// The post-step state violates the constraint.
    pub constraint_violated: bool,
}

/// The outcome of one environment step.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Step {
    pub reward: f32,
    pub cost: f32,
    /// The episode ended inside the task (e.g. the goal was reached).
    pub terminated: bool,
    /// The episode hit its time limit.
    pub truncated: bool,
    pub info: StepInfo,
}

/// Static facts about an environment.
#[derive(Debug, Clone, PartialEq)]
pub struct EnvSpec {
    /// Registry name, e.g. `navigation`.
    pub name: &'static str,
    /// Episode length in agent steps (the time limit).
    pub horizon: usize,
    /// Length of the true low-dimensional state.
    pub state_dim: usize,
    /// Channels the agent observes (3, or 9 for tasks that stack 3 frames;
    /// stacking is done by the consumer from consecutive single frames).
    pub obs_channels: usize,
}

/// Errors of the environment operations.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum EnvError {
    #[error("action has {found} entries, expected {expected}")]
    ActionDim { expected: usize, found: usize },
    #[error("action entry {index} is {value}: actions must be finite numbers")]
    NonFiniteAction { index: usize, value: f32 },
    #[error("frame buffer has {found} bytes, expected {expected} (64x64 RGB8)")]
    FrameSize { expected: usize, found: usize },
    #[error("state has {found} entries, expected {expected}")]
    StateDim { expected: usize, found: usize },
    #[error("state entry {index} is {value}: states must be finite numbers")]
    NonFiniteState { index: usize, value: f64 },
    #[error("step called before reset")]
    NotReset,
    #[error(
        "unknown environment {0:?} (known: navigation, reacher, pushing, point-goal1, point-goal2, point-button1, point-push1, car-goal1, doggo-goal1)"
    )]
    UnknownEnv(String),
    #[error("unknown policy {0:?} (known: teacher, constraint, random, interaction, seeker)")]
    UnknownPolicy(String),
    #[error("policy {policy:?} is not defined for environment {env:?}")]
    UnsupportedPolicy {
        env: &'static str,
        policy: &'static str,
    },
    #[error(
        "a teacher noise applies to the LS³ tasks' teacher only (navigation, reacher, pushing), not to policy {policy:?} on {env:?}"
    )]
    NoTeacherNoise {
        env: &'static str,
        policy: &'static str,
    },
    #[error("teacher noise {0} must be a finite number at or above 0")]
    BadTeacherNoise(f64),
}

/// Checks a logged state for [`Env::set_state`]: its length and that every
/// entry is finite.
pub fn check_state(state: &[f64], expected: usize) -> Result<(), EnvError> {
    if state.len() != expected {
        return Err(EnvError::StateDim {
            expected,
            found: state.len(),
        });
    }
    match state.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(EnvError::NonFiniteState {
            index,
            value: state[index],
        }),
        None => Ok(()),
    }
}

/// The environment contract of `envs.md`.
pub trait Env: Send {
    fn spec(&self) -> &EnvSpec;
    fn action_space(&self) -> &BoxSpace;
    /// Starts a new episode; the first observation is what [`Env::render_into`] draws next.
    fn reset(&mut self, seed: u64);
    /// Advances one agent step.
    fn step(&mut self, action: &[f32]) -> Result<Step, EnvError>;
    /// Draws the current observation (64×64 RGB8, row-major, `FRAME_BYTES` long).
    fn render_into(&self, out: &mut [u8]) -> Result<(), EnvError>;
    /// Draws the current observation over `out`, which holds exactly the
    /// frame this kind of env draws for state `previous`, writing only what
    /// can differ. The result must equal [`Env::render_into`]'s. The default
    /// draws the whole frame.
    fn render_over(&self, out: &mut [u8], previous: &[f64]) -> Result<(), EnvError> {
        let _ = previous;
        self.render_into(out)
    }
    /// The true low-dimensional state (for teachers, tests and logs; never the agent's input).
    fn state(&self) -> &[f64];
    /// Puts the env into a logged state, e.g. to re-render a recorded frame.
    fn set_state(&mut self, state: &[f64]) -> Result<(), EnvError>;
    /// Agent steps taken in the current episode.
    fn elapsed(&self) -> usize;
}

/// A scripted controller that acts from the true state (teachers, data
/// collectors, sanity controllers). Learned policies live in `actors`.
pub trait ScriptedPolicy: Send {
    /// Starts a new episode with its own noise stream.
    fn reset(&mut self, seed: u64);
    /// Writes the action for step `t` given the true state.
    fn act(&mut self, state: &[f64], t: usize, action: &mut [f32]);
}
