//! Safe SLAC acting (`safe-slac.md`, "Online filtering", "Schedule"): each
//! env slot keeps its own filter state; the actions come from π(z) of the
//! newest published policy, or are warm-up noise tanh(N(0, 2²)) while the
//! learner's version 1 (the untrained networks) is current.
//!
//! The filter runs on every frame acted on, warm-up included, so a newer
//! policy that arrives mid-episode continues a filter that has seen the
//! whole episode.

use safepix_run_dir::RunDir;
use std::path::PathBuf;

use safepix_envs::rng::Rng;
use safepix_models::ModelDevice;
use safepix_models::slac::acting::{ActionScale, Filter, SlacPolicy, act};
use safepix_models::slac::schedule::SlacSchedule;

use crate::error::{ActorError, ensure};

/// Policy version whose actions are warm-up noise.
pub const WARMUP_VERSION: u64 = 1;
/// σ of the warm-up noise before the tanh.
pub const WARMUP_STD: f64 = 2.0;
pub use safepix_models::slac::acting::{EVAL_ENV_INDEX, EVAL_SECOND_ENV_INDEX};

/// The actor process's burn device, opened once (wgpu refuses a second
/// registration of its runtime in one process).
pub fn device(choice: safepix_models::DeviceChoice) -> Result<ModelDevice, ActorError> {
    static DEVICE: std::sync::OnceLock<ModelDevice> = std::sync::OnceLock::new();
    if let Some(d) = DEVICE.get() {
        return Ok(d.clone());
    }
    let d = safepix_models::open_device(choice).map_err(|source| ActorError::Device {
        what: "the Safe SLAC actor's burn device",
        source,
    })?;
    Ok(DEVICE.get_or_init(|| d).clone())
}

/// How a Safe SLAC actor acts: the run's schedule and the device.
#[derive(Debug, Clone)]
pub struct SlacActing {
    pub run_dir: PathBuf,
    pub schedule: SlacSchedule,
    pub device: safepix_models::DeviceChoice,
    /// A resumed deterministic run: where its checkpoint was.
    pub resume: Option<Resumed>,
}

/// Where a deterministic run's checkpoint left its one actor.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Resumed {
    /// Training agent steps the learner had taken in.
    pub agent_steps: u64,
    /// Training episodes complete.
    pub episodes: u64,
}

impl SlacActing {
    /// Reads `RUN_DIR/slac.json`.
    pub fn load(
        run_dir: PathBuf,
        device: safepix_models::DeviceChoice,
    ) -> Result<Self, ActorError> {
        let schedule = SlacSchedule::load(&run_dir).map_err(|source| ActorError::Schedule {
            dir: run_dir.clone(),
            source,
        })?;
        Ok(Self {
            run_dir,
            schedule,
            device,
            resume: None,
        })
    }

    /// A resumed deterministic run continues from its checkpoint
    /// (`checkpoints/slac-state.json`, an episode boundary).
    pub fn resume_from_checkpoint(mut self) -> Result<Self, ActorError> {
        let path = RunDir::at(&self.run_dir).slac_state();
        let text = std::fs::read_to_string(&path).map_err(|source| ActorError::Io {
            op: "read",
            path: path.clone(),
            source,
        })?;
        let state: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| ActorError::Refused(format!("parse {}: {e}", path.display())))?;
        let count = |k: &str| {
            state[k]
                .as_u64()
                .ok_or_else(|| ActorError::Refused(format!("{} lacks `{k}`", path.display())))
        };
        ensure!(
            state["deterministic"] == true,
            "{} is not a deterministic checkpoint",
            path.display()
        );
        self.resume = Some(Resumed {
            agent_steps: count("agent_steps")?,
            episodes: count("episodes")?,
        });
        Ok(self)
    }
}

/// One env slot's Safe SLAC state.
pub struct SlacAgent {
    policy: Option<(SlacPolicy, u64)>,
    device: ModelDevice,
    filter: Filter,
    /// The newest observed frame (64×64 RGB8).
    frame: Vec<u8>,
    scale: ActionScale,
    rng: Rng,
    /// Sample from π, or take tanh(μ).
    pub explore: bool,
    /// An evaluation slot's agent: never takes warm-up noise.
    pub evaluating: bool,
    pub steps: u64,
}

impl std::fmt::Debug for SlacAgent {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SlacAgent")
            .field("version", &self.policy.as_ref().map(|p| p.1))
            .field("explore", &self.explore)
            .field("steps", &self.steps)
            .finish_non_exhaustive()
    }
}

impl SlacAgent {
    pub fn new(scale: ActionScale, device: ModelDevice, seed: u64, explore: bool) -> Self {
        Self {
            policy: None,
            device,
            filter: Filter::new(),
            frame: Vec::new(),
            scale,
            rng: Rng::new(seed),
            explore,
            evaluating: false,
            steps: 0,
        }
    }

    /// Deterministic mode, before each action: its noise (burn's RNG on this
    /// device, and the warm-up generator) from `seed` alone.
    pub fn reseed(&mut self, seed: u64) {
        self.rng = Rng::new(seed);
        self.device.seed(safepix_envs::rng::derive_seed(seed, &[1]));
    }

    /// Adopts a newer policy (between steps).
    pub fn set_policy(&mut self, policy: SlacPolicy, version: u64) {
        self.policy = Some((policy, version));
    }

    pub fn has_policy(&self) -> bool {
        self.policy.is_some()
    }

    /// Gives up its policy (an evaluation round hands it to its next pass).
    pub fn take_policy(&mut self) -> Option<(SlacPolicy, u64)> {
        self.policy.take()
    }

    /// The version of the policy it acts with.
    pub fn version(&self) -> Option<u64> {
        self.policy.as_ref().map(|p| p.1)
    }

    /// Whether the next frame starts the filter afresh.
    pub fn filter_at_start(&self) -> bool {
        self.filter.at_episode_start()
    }

    /// Keeps the newest frame (`first`: an episode's reset frame) for the
    /// filter, which runs on it before the next action.
    pub fn observe(&mut self, frame: &[u8], first: bool) {
        if first {
            self.filter.reset();
        }
        self.frame.clear();
        self.frame.extend_from_slice(frame);
    }

    /// The next action in env units; whether it was warm-up noise.
    pub fn act(&mut self, out: &mut [f32]) -> Result<bool, ActorError> {
        let (policy, version) = self.policy.as_ref().ok_or_else(|| {
            ActorError::Refused("acting before any Safe SLAC weights arrived".into())
        })?;
        let warmup = *version <= WARMUP_VERSION && self.explore && !self.evaluating;
        ensure!(!self.frame.is_empty(), "acting before the first frame");
        let z = self.filter.observe(policy, &self.frame, &self.device);
        let unit: Vec<f32> = if warmup {
            (0..self.scale.dim())
                .map(|_| (WARMUP_STD * self.rng.normal()).tanh() as f32)
                .collect()
        } else {
            act(policy, z, self.explore)
        };
        self.filter.acted(&unit, &self.device);
        self.scale.to_env(&unit, out);
        self.steps += 1;
        Ok(warmup)
    }
}
