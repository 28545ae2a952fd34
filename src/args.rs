//! The flag groups several commands share: what `collect` (and the
//! collections of `pretrain` and `train`) take, the burn device and the
//! frame source. A leaf module, so the commands need not import the CLI's
//! entry point (`cli.rs`) for them.

use std::path::PathBuf;

use clap::{Args, Parser, ValueEnum};
use safepix_envs::{EnvKind, PolicyKind};

#[derive(Debug, Clone, Args)]
pub struct CollectArgs {
    /// Environment.
    #[arg(long, default_value = "navigation")]
    pub env: EnvKind,
    /// Scripted policy: teacher (demos), constraint (violating data),
    /// random (uniform actions), interaction (Reacher's short random walks
    /// from the start) or seeker (Safety-Gym: straight at the goal, through
    /// hazards).
    #[arg(long, default_value = "teacher")]
    pub policy: PolicyKind,
    /// Complete episodes to write.
    #[arg(long, default_value_t = 50)]
    pub episodes: u64,
    /// Actor processes.
    #[arg(long, default_value_t = 2)]
    pub actors: usize,
    /// Envs per actor process (stepped in parallel with rayon).
    #[arg(long, default_value_t = 1)]
    pub envs_per_actor: usize,
    /// Output MCAP file.
    #[arg(long, default_value = "navigation-teacher.mcap")]
    pub out: PathBuf,
    /// Seed of the run (episode seeds derive from it, the actor id and restart count).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Restarts allowed per actor slot before the run fails.
    #[arg(long, default_value_t = 20)]
    pub max_restarts: u32,
    /// Cap each actor at this many env steps per second (default: as fast as it renders).
    #[arg(long)]
    pub max_steps_per_sec: Option<f64>,
    /// The action noise σ of an LS³ task's teacher (default: the
    /// reference's, envs.md); recorded in the dataset's metadata.
    #[arg(long, allow_negative_numbers = true)]
    pub teacher_noise: Option<f64>,
    /// LS³ tasks: episodes go on to the horizon T after the goal, as the
    /// authors run them (default: the goal ends an episode).
    #[arg(long)]
    pub run_to_horizon: bool,
    /// LS³ constraint data start where the teacher's do, not at a random
    /// state (the authors' Reacher).
    #[arg(long)]
    pub fixed_constraint_start: bool,
}

impl CollectArgs {
    /// The defaults of `safepix collect`, as if given no flags.
    pub(crate) fn parse_default() -> Self {
        #[derive(Parser)]
        struct Wrapper {
            #[command(flatten)]
            args: CollectArgs,
        }
        Wrapper::parse_from(["safepix"]).args
    }
}

/// The burn device of a process.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum DeviceArg {
    Cpu,
    Wgpu,
}

impl DeviceArg {
    pub fn name(self) -> &'static str {
        match self {
            DeviceArg::Cpu => "cpu",
            DeviceArg::Wgpu => "wgpu",
        }
    }

    pub fn choice(self) -> safepix_models::DeviceChoice {
        match self {
            DeviceArg::Cpu => safepix_models::DeviceChoice::Cpu,
            DeviceArg::Wgpu => safepix_models::DeviceChoice::Wgpu,
        }
    }

    pub fn open(self) -> anyhow::Result<safepix_models::ModelDevice> {
        Ok(safepix_models::open_device(self.choice())?)
    }
}

#[derive(Debug, Clone, Copy, ValueEnum, PartialEq, Eq)]
pub enum FramesArg {
    Render,
    Synthetic,
}
