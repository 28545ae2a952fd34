//! `safepix pretrain --algo ls3`: Algorithm 1's offline phase from datasets
//! to a policy snapshot — the VAE, then dynamics, value, safe set, constraint
//! and goal models — with a run directory of config, metrics and checkpoint.
//! Datasets missing from `--data` are collected through the pipeline first.
//! `safepix train` runs this, then the online iterations.

use safepix_run_dir::RunDir;
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::{Args, ValueEnum};
use safepix_envs::{EnvKind, PolicyKind, make_env};
use safepix_learner::dataset::read_dataset;
use safepix_learner::ls3::{OfflineStart, Preset, PretrainConfig, VaeOutcome, pretrain};

use crate::args::{CollectArgs, DeviceArg};
use crate::config::{DataConfig, PlannerConfig, QUICK_OVERLAY, RunConfig, Settings};

use safepix_run_dir::{read_json, write_json};

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Algo {
    Ls3,
    /// Safe SLAC (`safepix train` only: it has no offline phase).
    SafeSlac,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PresetArg {
    Smoke,
    /// The embedded default (`configs/quick.toml`): `cpu` with fewer steps.
    Quick,
    Cpu,
    Paper,
}

impl PresetArg {
    pub fn name(self) -> &'static str {
        match self {
            PresetArg::Smoke => "smoke",
            PresetArg::Quick => "quick",
            PresetArg::Cpu => "cpu",
            PresetArg::Paper => "paper",
        }
    }
}

#[derive(Debug, Clone, Args)]
pub struct PretrainArgs {
    #[arg(long, value_enum, default_value = "ls3")]
    pub algo: Algo,
    /// The task. LS³: navigation (default), reacher or pushing; Safe SLAC
    /// needs it: point-goal1, point-goal2, point-button1, point-push1,
    /// car-goal1 or doggo-goal1.
    #[arg(long)]
    pub env: Option<EnvKind>,
    /// LS³: smoke (seconds, tiny networks: CI), quick (the default job),
    /// cpu (reduced for 2 cores), paper (the spec's sizes). Safe SLAC:
    /// smoke, cpu (default) or paper. README.md's journeys and
    /// BENCHMARKS.md give each one's time on a named machine.
    #[arg(long, value_enum)]
    pub preset: Option<PresetArg>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Actor processes for collecting missing datasets.
    #[arg(long, default_value_t = 2)]
    pub actors: usize,
    #[arg(long, value_enum, default_value = "cpu")]
    pub device: DeviceArg,
    /// Folder of `<env>-<policy>.mcap` datasets (scripts/datasets.sh's layout);
    /// missing ones are collected into it. Default: RUN_DIR/data.
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Default: runs/<algo>-<env>-<preset>-s<seed>, or the first free
    /// `…-N` beside it when that holds a run. A given directory that holds
    /// a run is refused (`safepix resume` continues it).
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// The BC SS ablation: train the safe set on its labels only (no recursive objective).
    #[arg(long)]
    pub bc_safe_set: bool,
    /// Start every network from this snapshot (`checkpoints/policy-vJ.bin` of
    /// the same preset) and skip the VAE's training.
    #[arg(long)]
    pub init_from: Option<PathBuf>,
    /// Train the models (fresh from the seed) on the VAE of RUN_DIR's
    /// finished offline phase (same env, seed and VAE settings) and on its
    /// datasets, instead of training a VAE: an ablation of the models (BC
    /// SS) beside that run, differing from it in them only, and the VAE's
    /// time saved (32 min of a Reacher seed on a 2-vCPU AMD EPYC,
    /// RESULTS.md). With `train --seeds`, seed S's VAE is RUN_DIR/seed-S's.
    #[arg(long, value_name = "RUN_DIR", conflicts_with = "init_from")]
    pub vae_from: Option<PathBuf>,
    /// Divide the spec's model step counts (offline and online) by this
    /// instead of the preset's (smoke 2500, cpu 1, paper 1; quick sets its
    /// own steps in configs/quick.toml, and Reacher at cpu trains 2 × the
    /// spec's).
    #[arg(long)]
    pub model_steps_divisor: Option<usize>,
    /// A TOML file of settings laid over the preset and flags (a run's
    /// `config.toml` works; see src/config.rs for the keys).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Override one setting, `key=value` with a dotted key (`pretrain.vae_lr=1e-3`,
    /// `planner.delta_s=0.5`); applied last, repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
}

impl PretrainArgs {
    /// LS³'s task: `--env`, Navigation by default.
    pub fn env(&self) -> EnvKind {
        self.env.unwrap_or(EnvKind::Navigation)
    }

    /// LS³'s preset: `--preset`, `quick` (the default job) by default.
    pub fn preset(&self) -> PresetArg {
        self.preset.unwrap_or(PresetArg::Quick)
    }
}

/// The offline datasets of an LS³ task: (policy, trains the value function, episodes).
pub fn offline_sets(env: EnvKind) -> Vec<(PolicyKind, bool, u64)> {
    match env {
        EnvKind::Navigation => vec![
            (PolicyKind::Teacher, true, 50),
            (PolicyKind::Constraint, false, 50),
        ],
        EnvKind::Reacher => vec![
            (PolicyKind::Teacher, true, 50),
            (PolicyKind::Constraint, false, 50),
            (PolicyKind::Interaction, false, 100),
        ],
        EnvKind::Pushing => vec![
            (PolicyKind::Teacher, true, 500),
            (PolicyKind::Constraint, false, 300),
        ],
        // Not LS³ tasks: `base_config` refuses them.
        EnvKind::PointGoal1
        | EnvKind::PointGoal2
        | EnvKind::PointButton1
        | EnvKind::PointPush1
        | EnvKind::CarGoal1
        | EnvKind::DoggoGoal1 => {
            vec![]
        }
    }
}

/// The networks and planner of a preset (`quick` is `cpu`'s).
pub fn preset(p: PresetArg) -> Preset {
    match p {
        PresetArg::Smoke => Preset::Smoke,
        PresetArg::Quick | PresetArg::Cpu => Preset::Cpu,
        PresetArg::Paper => Preset::Paper,
    }
}

/// Navigation's VAE loss once it sees the agent, at the `cpu` and `quick`
/// presets. Its loss sits on a plateau near 0.0030 while it reconstructs the
/// background only, then falls to 0.0005–0.0011 once it finds the small
/// agent disc, somewhere between step 800 and past 2 000 by seed and data; a
/// run whose VAE stayed on the plateau learned nothing (RESULTS.md, LS³ (BC
/// SS) seed 0). So the offline phase trains on until the loss is under this.
pub const NAVIGATION_VAE_TARGET: f64 = 0.0015;

/// The cap on Navigation's VAE steps at those presets (three times `cpu`'s).
pub const NAVIGATION_VAE_MAX_STEPS: usize = 6000;

/// Reacher's VAE steps at the `cpu` preset. Its loss has no plateau but
/// falls slowly (the arm's links are 2 px wide): 0.0011 after `cpu`'s 2 000
/// steps, 0.00059 after 6 000, and the constraint classifier on its latents
/// 5× better (BCE 0.104 → 0.019; RESULTS.md, LS³ Reacher).
pub const REACHER_CPU_VAE_STEPS: usize = 6000;

/// How many times the spec's offline model steps Reacher trains at the `cpu`
/// preset (dynamics, value's reward-to-go and TD, safe set, constraint,
/// goal: 20 000 each instead of 10 000). Its latent is noisy (σ about as
/// large as the spread of μ along a demonstration) and the planner's score
/// of the wrist's push is small: with the spec's steps the planned actions
/// average (0.04, −0.07) over steps 1–30, with twice the steps (0.58,
/// −0.64), where the teacher's are (0.74, −0.84) (RESULTS.md, LS³ Reacher).
pub const REACHER_CPU_MODEL_STEPS_FACTOR: usize = 2;

/// Reacher's replay buffer, the authors' (`arg_parser.py`): the online
/// iterations train on the newest 25 000 transitions of D, so the offline
/// data (12 000) age out after about 130 online episodes.
pub const REACHER_REPLAY_CAPACITY: usize = 25_000;

/// Reacher's online iterations at the `cpu` preset: the paper's U = 25
/// (250 episodes), not `cpu`'s 10. Its planner learns the task online: no
/// success in the first 20 episodes of seed 0, 10 of 10 in iteration 10
/// (RESULTS.md, LS³ Reacher), so a success rate over 100 episodes would
/// measure mostly how long it took, and the paper's is over 250.
pub const REACHER_CPU_ITERATIONS: usize = 25;

/// The configuration of the flags and preset, before `--config` and `--set`.
pub fn base_config(args: &PretrainArgs) -> anyhow::Result<RunConfig> {
    anyhow::ensure!(
        args.env().is_ls3(),
        "LS³ is defined for navigation, reacher and pushing, not {} (Safe SLAC's tasks)",
        args.env()
    );
    let env = make_env(args.env(), PolicyKind::Teacher);
    let stack = env.spec().obs_channels / 3;
    let safe_set_gamma = if args.env() == EnvKind::Pushing {
        0.8
    } else {
        0.3
    };
    let mut pretrain = PretrainConfig::new(
        preset(args.preset()),
        args.seed,
        stack,
        env.action_space().dim(),
        safe_set_gamma,
    );
    pretrain.recursive_safe_set = !args.bc_safe_set;
    if args.env() == EnvKind::Navigation
        && matches!(args.preset(), PresetArg::Quick | PresetArg::Cpu)
    {
        pretrain.vae_target_loss = NAVIGATION_VAE_TARGET;
        pretrain.vae_max_steps = NAVIGATION_VAE_MAX_STEPS;
    }
    if args.env() == EnvKind::Reacher {
        pretrain.replay_capacity = REACHER_REPLAY_CAPACITY;
    } else {
        // The authors' image loader crops every single frame it loads, so
        // on Navigation and Pushing their decoder reconstructs a crop, as
        // ours does with this off; only Reacher's stacks reconstruct the
        // clean frames (docs/FIDELITY.md, "Crop augmentation").
        pretrain.vae_clean_target = false;
    }
    let reacher_cpu = args.env() == EnvKind::Reacher && args.preset() == PresetArg::Cpu;
    if reacher_cpu {
        pretrain.vae_steps = REACHER_CPU_VAE_STEPS;
        pretrain.steps = pretrain.steps.map(|s| s * REACHER_CPU_MODEL_STEPS_FACTOR);
    }
    if let Some(d) = args.model_steps_divisor {
        anyhow::ensure!(d >= 1, "--model-steps-divisor must be at least 1");
        pretrain.set_model_steps_divisor(d);
    }
    let (iterations, episodes_per_iteration) = match args.preset() {
        PresetArg::Smoke => (2, 2),
        PresetArg::Cpu if reacher_cpu => (REACHER_CPU_ITERATIONS, 10),
        PresetArg::Quick | PresetArg::Cpu => (10, 10),
        PresetArg::Paper => (25, 10),
    };
    let (horizon, delta_s) = safepix_actors::ls3_task_planning(args.env());
    let cem = preset(args.preset()).cem(Vec::new(), Vec::new(), horizon, delta_s);
    let cfg = RunConfig {
        algo: "ls3".into(),
        env: args.env().name().into(),
        preset: args.preset().name().into(),
        seed: args.seed,
        device: args.device.name().into(),
        actors: args.actors,
        deterministic: false,
        time_limit_s: 0.0,
        iterations,
        episodes_per_iteration,
        planner: PlannerConfig {
            safe_set: true,
            horizon,
            delta_s,
            population: Some(cem.population),
            elites: Some(cem.elites),
            cem_iterations: Some(cem.iterations),
            particles: Some(cem.particles),
            warm_start: Some(cem.warm_start),
            // Reacher's score of a push is below a candidate's particle
            // noise; shared draws compare candidates on the same futures.
            shared_particles: Some(cem.shared_particles || reacher_cpu),
            feasible_elites: Some(cem.feasible_elites),
        },
        pretrain,
        data: DataConfig {
            teacher_noise: safepix_envs::teacher_noise(args.env()),
            // The authors' episodes: on to T after the goal, and Reacher's
            // constraint data from the fixed start (docs/FIDELITY.md).
            goal_ends_episode: false,
            constraint_random_start: args.env() != EnvKind::Reacher,
        },
    };
    match args.preset() {
        PresetArg::Quick => cfg.overlay(QUICK_OVERLAY, "the quick preset (configs/quick.toml)"),
        _ => Ok(cfg),
    }
}

/// `--config FILE`, then every `--set`, over `cfg`.
pub fn finish_config(args: &PretrainArgs, mut cfg: RunConfig) -> anyhow::Result<RunConfig> {
    if let Some(path) = &args.config {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("read {}", path.display()))?;
        cfg = cfg.overlay(&text, &path.display().to_string())?;
    }
    cfg.set(&args.sets)
}

/// The run directory of `args`: `--run-dir` or runs/ls3-<env>-<preset>-s<seed>.
pub fn run_dir(args: &PretrainArgs) -> PathBuf {
    args.run_dir.clone().unwrap_or_else(|| {
        PathBuf::from(format!(
            "runs/ls3-{}-{}-s{}",
            args.env(),
            args.preset().name(),
            args.seed
        ))
    })
}

/// What the offline phase left in the run directory.
pub struct Offline {
    pub run_dir: PathBuf,
    pub config: PretrainConfig,
    pub datasets: Vec<(PathBuf, bool)>,
    pub checkpoint: PathBuf,
    pub summary: serde_json::Value,
}

pub fn run(args: &PretrainArgs) -> anyhow::Result<i32> {
    anyhow::ensure!(
        args.algo == Algo::Ls3,
        "Safe SLAC has no offline phase: run `safepix train --algo safe-slac`"
    );
    let args = &PretrainArgs {
        run_dir: Some(crate::run_dir::for_new_run(
            args.run_dir.as_deref(),
            run_dir(args),
        )?),
        ..args.clone()
    };
    let cfg = finish_config(args, base_config(args)?)?;
    let offline = offline(args, &cfg)?;
    println!("{}", offline.summary);
    Ok(0)
}

/// Refuses a dataset collected with other [`safepix_envs::EnvOptions`] than
/// the run's (a file that does not record them: the defaults), so a shared
/// `--data` folder cannot mix episodes that end at the goal with episodes
/// that run on to T. The start of constraint data matters for constraint
/// data only.
fn check_env_options(
    path: &Path,
    meta: &BTreeMap<String, String>,
    policy: PolicyKind,
    wanted: safepix_envs::EnvOptions,
) -> anyhow::Result<()> {
    let recorded = |key: &str| -> anyhow::Result<bool> {
        meta.get(key).map_or(Ok(true), |v| {
            v.parse::<bool>()
                .with_context(|| format!("{}: {key} {v:?} is not true or false", path.display()))
        })
    };
    let ends = recorded(safepix_learner::dataset::GOAL_ENDS_EPISODE_KEY)?;
    anyhow::ensure!(
        ends == wanted.goal_ends_episode,
        "{} holds episodes that {} at the goal, this run's `data.goal_ends_episode` is {}: give it another --data folder (or remove the file to collect it again)",
        path.display(),
        if ends { "end" } else { "go on past" },
        wanted.goal_ends_episode
    );
    let random = recorded(safepix_learner::dataset::CONSTRAINT_RANDOM_START_KEY)?;
    anyhow::ensure!(
        policy != PolicyKind::Constraint || random == wanted.constraint_random_start,
        "{} holds constraint episodes with `constraint_random_start` {random}, this run's `data.constraint_random_start` is {}: give it another --data folder (or remove the file to collect it again)",
        path.display(),
        wanted.constraint_random_start
    );
    Ok(())
}

/// Refuses a teacher dataset taken with another action noise than the run's
/// `data.teacher_noise` (`None` and files that do not record it: the
/// task's reference σ), so a shared `--data` folder cannot mix them.
fn check_teacher_noise(
    path: &Path,
    meta: &BTreeMap<String, String>,
    env: EnvKind,
    wanted: Option<f64>,
) -> anyhow::Result<()> {
    let reference = safepix_envs::teacher_noise(env);
    let Some(wanted) = wanted.or(reference) else {
        return Ok(());
    };
    let recorded = match meta.get(safepix_learner::dataset::TEACHER_NOISE_KEY) {
        Some(v) => v
            .parse::<f64>()
            .with_context(|| format!("{}: teacher_noise {v:?} is not a number", path.display()))?,
        None => reference.unwrap_or(wanted),
    };
    anyhow::ensure!(
        (recorded - wanted).abs() <= 1e-12 * wanted.abs().max(1.0),
        "{} holds demonstrations taken with teacher noise σ = {recorded}, this run's `data.teacher_noise` is {wanted}: give it another --data folder (or remove the file to collect it again)",
        path.display()
    );
    Ok(())
}

/// Refuses a dataset whose frames were drawn by another revision of the
/// env's picture than this build's ([`safepix_envs::frame_revision`]): models
/// trained on them would plan on frames they never saw.
pub fn check_frame_revision(path: &Path, env: EnvKind) -> anyhow::Result<()> {
    check_recorded_frame_revision(path, &dataset_metadata(path)?, env)
}

/// The `safepix` metadata record of the dataset at `path`.
fn dataset_metadata(path: &Path) -> anyhow::Result<BTreeMap<String, String>> {
    safepix_learner::dataset::read_metadata(path)
        .with_context(|| format!("read the metadata of {}", path.display()))
}

/// [`check_frame_revision`] on metadata already read from `path`.
fn check_recorded_frame_revision(
    path: &Path,
    meta: &BTreeMap<String, String>,
    env: EnvKind,
) -> anyhow::Result<()> {
    let recorded = safepix_learner::dataset::recorded_frame_revision(meta)
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let drawn = safepix_envs::frame_revision(env);
    anyhow::ensure!(
        recorded == drawn,
        "{} holds frames of {env} drawn by revision {recorded} of its picture; this build draws revision {drawn} (docs/DATASET.md, `frame_revision`): collect the datasets again (remove the file, or give another --data folder)",
        path.display()
    );
    Ok(())
}

/// Collects missing datasets, trains the offline phase of `cfg`, writes the
/// run directory (config.toml, metrics.jsonl, checkpoints/policy-v1.bin, summary.json).
pub fn offline(args: &PretrainArgs, run_cfg: &RunConfig) -> anyhow::Result<Offline> {
    let preset_name = args.preset().name();
    let run_dir = run_dir(args);
    let vae_source = match &args.vae_from {
        Some(dir) => Some(VaeSource::read(dir, run_cfg)?),
        None => None,
    };
    if let Some(source) = &vae_source {
        anyhow::ensure!(
            std::fs::canonicalize(&run_dir).ok().as_ref() != Some(&source.dir),
            "--vae-from {0} --run-dir {0}: the ablation would overwrite the run it reads; give it another --run-dir",
            source.dir.display()
        );
    }
    let data_dir = match (&args.data, &vae_source) {
        (Some(dir), _) => dir.clone(),
        (None, Some(source)) => source.data_dir(),
        (None, None) => RunDir::at(&run_dir).data(),
    };
    for dir in [&run_dir, &data_dir, &RunDir::at(&run_dir).checkpoints()] {
        std::fs::create_dir_all(dir).with_context(|| format!("create {}", dir.display()))?;
    }
    let device = args.device.open()?;

    // The datasets, collected through the pipeline where missing.
    let mut datasets = Vec::new();
    let mut dataset_paths = Vec::new();
    for (policy, on_policy, episodes) in offline_sets(args.env()) {
        let path = data_dir.join(format!("{}-{}.mcap", args.env(), policy));
        if let Some(source) = &vae_source {
            source.check_dataset(&path, on_policy)?;
        }
        if !path.exists() {
            let mut collect = CollectArgs::parse_default();
            collect.env = args.env();
            collect.policy = policy;
            collect.episodes = if args.preset() == PresetArg::Smoke {
                3
            } else {
                episodes
            };
            collect.actors = run_cfg.actors;
            collect.seed = args.seed;
            collect.out = path.clone();
            if policy == PolicyKind::Teacher {
                collect.teacher_noise = run_cfg.data.teacher_noise;
            }
            collect.run_to_horizon = !run_cfg.data.goal_ends_episode;
            collect.fixed_constraint_start = !run_cfg.data.constraint_random_start;
            if crate::supervisor::collect(&collect)? != 0 {
                anyhow::bail!("collecting {} failed", path.display());
            }
        }
        // One read of the metadata serves both checks.
        let meta = dataset_metadata(&path)?;
        check_recorded_frame_revision(&path, &meta, args.env())?;
        if policy == PolicyKind::Teacher {
            check_teacher_noise(&path, &meta, args.env(), run_cfg.data.teacher_noise)?;
        }
        check_env_options(&path, &meta, policy, run_cfg.data.env_options())?;
        let episodes = read_dataset(&path).with_context(|| format!("read {}", path.display()))?;
        eprintln!(
            "safepix pretrain: {} episodes from {}",
            episodes.len(),
            path.display()
        );
        datasets.push((episodes, on_policy));
        dataset_paths.push((std::fs::canonicalize(&path)?, on_policy));
    }

    let cfg = run_cfg.pretrain.clone();
    let init = match &args.init_from {
        Some(path) => {
            Some(std::fs::read(path).with_context(|| format!("read {}", path.display()))?)
        }
        None => None,
    };
    let vae_ckpt = VaeCheckpoint::new(&run_dir);
    let trained_vae = match (&init, &vae_source) {
        (None, None) => vae_ckpt.read(&cfg, &dataset_paths),
        _ => None,
    };
    run_cfg.write(&RunDir::at(&run_dir).config())?;
    let metrics_path = RunDir::at(&run_dir).metrics();
    // A phase that starts again from its VAE keeps the VAE's losses.
    let kept = match (&trained_vae, &vae_source) {
        (_, Some(source)) => {
            eprintln!(
                "safepix pretrain: the VAE of {} ({} steps, loss {:.5}); training the models fresh on it",
                source.dir.display(),
                source.vae.steps_trained,
                source.vae.final_loss,
            );
            vae_lines(&RunDir::at(&source.dir).metrics())
        }
        (Some((_, vae)), None) => {
            eprintln!(
                "safepix pretrain: {} holds the VAE of a stopped offline phase of these settings ({} steps, loss {:.5}); training the models on it",
                vae_ckpt.bytes.display(),
                vae.steps_trained,
                vae.final_loss,
            );
            vae_lines(&metrics_path)
        }
        (None, None) => String::new(),
    };
    let mut metrics = std::io::BufWriter::new(
        std::fs::File::create(&metrics_path)
            .with_context(|| format!("create {}", metrics_path.display()))?,
    );
    metrics.write_all(kept.as_bytes())?;
    // The losses' log, shared by the loss callback and the VAE's checkpoint
    // (which must find the VAE's lines on disk before it names them).
    let metrics = std::cell::RefCell::new(metrics);
    let mut write_error = None;
    let vae_steps = if init.is_some() || trained_vae.is_some() || vae_source.is_some() {
        0
    } else {
        cfg.vae_steps
    };
    // The phase's ETA before its first step: a few steps of each network on
    // a throwaway trainer (the phase reseeds, so it trains the same).
    // A VAE that is already trained is not probed.
    let costs = safepix_learner::ls3::probe_step_costs(&cfg, &datasets, &device, 3, vae_steps > 0)?;
    let (vae_s, models_s) = costs.offline_seconds(vae_steps, &cfg.model_steps());
    if vae_steps > 0 {
        eprintln!(
            "safepix pretrain: offline phase ETA {} (VAE {} steps ≈ {}, then the models ≈ {}; {:.0} ms a VAE step measured)",
            safepix_learner::progress::clock(vae_s + models_s),
            vae_steps,
            safepix_learner::progress::clock(vae_s),
            safepix_learner::progress::clock(models_s),
            costs.vae * 1e3,
        );
    } else {
        eprintln!(
            "safepix pretrain: offline phase ETA {} (the models only: the VAE is trained)",
            safepix_learner::progress::clock(models_s),
        );
    }
    if vae_steps > 0 && cfg.vae_target_loss > 0.0 {
        eprintln!(
            "safepix pretrain: the VAE trains on past {vae_steps} steps while its loss (mean of the last {}) is above {}, up to {} steps",
            safepix_learner::ls3::VAE_WINDOW,
            cfg.vae_target_loss,
            cfg.vae_step_cap(),
        );
    }
    let vae_cap = if vae_steps == 0 {
        0
    } else {
        cfg.vae_step_cap()
    };
    let mut progress = OfflineProgress::new(vae_steps, vae_cap, &cfg.model_steps(), models_s);
    let mut log = |model: &'static str, step: usize, loss: f32| {
        // The dataset collection before this phase installs the SIGINT /
        // SIGTERM handlers, which only record the signal: without this check
        // a Ctrl-C waited for the whole offline phase (tens of minutes).
        if let Some(sig) = crate::signals::received() {
            eprintln!(
                "\nsafepix pretrain: signal {sig} during the offline phase; stopping (the same command runs the phase again, from its VAE where that had finished)"
            );
            std::process::exit(128 + sig);
        }
        let line =
            serde_json::json!({"phase": "offline", "model": model, "step": step, "loss": loss});
        if let Err(e) = writeln!(metrics.borrow_mut(), "{line}") {
            write_error.get_or_insert(e);
        }
        progress.step(model, step, loss);
    };
    let start = match (&init, &trained_vae, &vae_source) {
        (Some(bytes), _, _) => OfflineStart::InitFrom(bytes),
        (None, _, Some(source)) => {
            OfflineStart::EncoderFrom(&source.snapshot, source.value_members, &source.vae)
        }
        (None, Some((bytes, vae)), None) => OfflineStart::TrainedVae(bytes, vae),
        (None, None, None) => OfflineStart::Fresh,
    };
    let mut after_vae = |bytes: &[u8], vae: &VaeOutcome| {
        metrics
            .borrow_mut()
            .flush()
            .context("write metrics.jsonl")?;
        safepix_run_dir::durable::sync_file(&metrics_path)?;
        vae_ckpt.write(&cfg, &dataset_paths, bytes, vae)
    };
    let (report, policy) = pretrain(&cfg, &datasets, start, &device, &mut log, &mut after_vae)?;
    progress.done();
    if report.vae_target_met == Some(false) {
        eprintln!(
            "safepix pretrain: WARNING: the VAE's loss {:.5} is still above its target {} after {} steps: its latent may not see the agent (the classifiers then stay near chance); rerun with more `pretrain.vae_max_steps` or another seed",
            report.final_losses.get("vae").copied().unwrap_or(f32::NAN),
            cfg.vae_target_loss,
            report.vae_steps_trained,
        );
    }
    if let Some(e) = write_error {
        return Err(e).context("write metrics.jsonl");
    }
    metrics.borrow_mut().flush()?;
    let ckpt = RunDir::at(&run_dir).policy(1);
    safepix_learner::ls3_online::write_checkpoint(&ckpt, &policy)?;
    let mut report_json = serde_json::to_value(&report)?;
    if let Some(source) = &vae_source {
        // The VAE's figures in the report are the source's (its steps, loss
        // and wall clock were spent there); this names where.
        report_json["vae_from"] = source.dir.display().to_string().into();
    }
    let summary = serde_json::json!({
        "algo": "ls3",
        "phase": "offline",
        "env": args.env().name(),
        "preset": preset_name,
        "seed": args.seed,
        "run_dir": run_dir.display().to_string(),
        "checkpoint": ckpt.display().to_string(),
        "report": report_json,
    });
    write_json(&RunDir::at(&run_dir).summary(), &summary)?;
    vae_ckpt.remove()?;
    eprintln!(
        "safepix pretrain: {} transitions, policy {} bytes in {:.1} s → {}",
        report.transitions,
        report.policy_bytes,
        report.wall_clock_s,
        ckpt.display()
    );
    Ok(Offline {
        run_dir,
        config: cfg,
        datasets: dataset_paths,
        checkpoint: std::fs::canonicalize(&ckpt)?,
        summary,
    })
}

/// The VAE of an offline phase still under way (`checkpoints/offline-vae.bin`
/// and `offline-vae.json`, which names its settings, datasets and outcome and
/// is written after it): a phase stopped after its VAE (tens of minutes at
/// the `cpu` preset, hours at `paper`) starts again from there. Removed once
/// the phase has finished.
struct VaeCheckpoint {
    bytes: PathBuf,
    state: PathBuf,
}

#[derive(serde::Serialize, serde::Deserialize)]
struct VaeState {
    pretrain: PretrainConfig,
    datasets: Vec<(PathBuf, bool)>,
    vae: VaeOutcome,
}

impl VaeCheckpoint {
    fn new(run_dir: &Path) -> Self {
        let dir = RunDir::at(run_dir).checkpoints();
        Self {
            bytes: dir.join("offline-vae.bin"),
            state: dir.join("offline-vae.json"),
        }
    }

    /// The snapshot and outcome of a VAE trained with these settings on these
    /// datasets, if one is here.
    fn read(
        &self,
        cfg: &PretrainConfig,
        datasets: &[(PathBuf, bool)],
    ) -> Option<(Vec<u8>, VaeOutcome)> {
        let text = std::fs::read_to_string(&self.state).ok()?;
        let state: VaeState = serde_json::from_str(&text).ok()?;
        if state.pretrain != *cfg || state.datasets != datasets {
            return None;
        }
        Some((std::fs::read(&self.bytes).ok()?, state.vae))
    }

    fn write(
        &self,
        cfg: &PretrainConfig,
        datasets: &[(PathBuf, bool)],
        bytes: &[u8],
        vae: &VaeOutcome,
    ) -> anyhow::Result<()> {
        safepix_run_dir::durable::write_file(&self.bytes, bytes)?;
        let state = VaeState {
            pretrain: cfg.clone(),
            datasets: datasets.to_vec(),
            vae: vae.clone(),
        };
        write_json(&self.state, &state)?;
        Ok(())
    }

    fn remove(&self) -> anyhow::Result<()> {
        for path in [&self.state, &self.bytes] {
            match std::fs::remove_file(path) {
                Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                    return Err(e).with_context(|| format!("remove {}", path.display()));
                }
                _ => {}
            }
        }
        Ok(())
    }
}

/// `--vae-from RUN_DIR`: the VAE of a finished offline phase (its
/// `checkpoints/policy-v1.bin`, whose encoder is the VAE's; the decoder is
/// not used past the VAE's steps), what its VAE did (the offline report in
/// `summary.json`) and the datasets it trained on (`ls3.json`, or
/// RUN_DIR/data when the run stopped after its offline phase).
struct VaeSource {
    dir: PathBuf,
    snapshot: Vec<u8>,
    /// Value networks in the source's snapshot (its layout).
    value_members: usize,
    vae: VaeOutcome,
    datasets: Vec<(PathBuf, bool)>,
}

impl VaeSource {
    /// The source in `dir`, refused unless its VAE is the one `cfg` would train.
    fn read(dir: &Path, cfg: &RunConfig) -> anyhow::Result<Self> {
        let dir =
            std::fs::canonicalize(dir).with_context(|| format!("--vae-from {}", dir.display()))?;
        let done: RunConfig = crate::config::read_run_config(&dir)?;
        anyhow::ensure!(
            (done.algo.as_str(), done.env.as_str(), &done.data)
                == (cfg.algo.as_str(), cfg.env.as_str(), &cfg.data)
                && same_vae(&done.pretrain, &cfg.pretrain),
            "--vae-from {}: its VAE was trained with other settings than this run's \
             (env, data, or one of pretrain's preset, seed, stack, action_dim, vae_*); \
             only the models' settings may differ",
            dir.display()
        );
        let path = RunDir::at(&dir).summary();
        let summary: serde_json::Value = read_json(&path)?;
        let report = offline_report(&summary);
        let vae = VaeOutcome {
            steps_trained: report["vae_steps_trained"]
                .as_u64()
                .with_context(|| format!("{}: no finished offline phase", path.display()))?
                as usize,
            target_met: report["vae_target_met"].as_bool(),
            wall_clock_s: report["vae_wall_clock_s"].as_f64().unwrap_or(0.0),
            final_loss: report["final_losses"]["vae"].as_f64().unwrap_or(f64::NAN) as f32,
        };
        use safepix_learner::ls3_online::Ls3RunConfig;
        let datasets = if Ls3RunConfig::path(&dir).exists() {
            Ls3RunConfig::load(&dir)?.datasets
        } else {
            let env: EnvKind = cfg.env.parse().map_err(|e| anyhow::anyhow!("{e}"))?;
            offline_sets(env)
                .into_iter()
                .map(|(policy, on_policy, _)| {
                    (
                        RunDir::at(&dir).data().join(format!("{env}-{policy}.mcap")),
                        on_policy,
                    )
                })
                .collect()
        };
        let ckpt = RunDir::at(&dir).policy(1);
        let snapshot = std::fs::read(&ckpt).with_context(|| format!("read {}", ckpt.display()))?;
        Ok(Self {
            dir,
            snapshot,
            value_members: done.pretrain.value_ensemble,
            vae,
            datasets,
        })
    }

    /// Where the source's datasets are (the default `--data`).
    fn data_dir(&self) -> PathBuf {
        self.datasets
            .first()
            .and_then(|(path, _)| path.parent())
            .map_or_else(|| RunDir::at(&self.dir).data(), Path::to_path_buf)
    }

    /// Refuses a dataset the source's VAE did not train on.
    fn check_dataset(&self, path: &Path, on_policy: bool) -> anyhow::Result<()> {
        let same = |(source, source_on_policy): &(PathBuf, bool)| {
            *source_on_policy == on_policy
                && std::fs::canonicalize(source).ok() == std::fs::canonicalize(path).ok()
        };
        anyhow::ensure!(
            path.exists() && self.datasets.iter().any(same),
            "--vae-from {}: its VAE trained on {}, not on {} (leave --data out to read its datasets)",
            self.dir.display(),
            self.datasets
                .iter()
                .map(|(p, _)| p.display().to_string())
                .collect::<Vec<_>>()
                .join(", "),
            path.display()
        );
        Ok(())
    }
}

/// Whether two pretrain settings train the same VAE: the settings its steps
/// read (the models' may differ).
fn same_vae(a: &PretrainConfig, b: &PretrainConfig) -> bool {
    let vae = |c: &PretrainConfig| {
        (
            c.preset,
            c.seed,
            c.stack,
            c.action_dim,
            c.vae_steps,
            c.vae_batch,
            c.vae_lr,
            c.vae_target_loss,
            c.vae_max_steps,
            c.vae_augment,
            (c.vae_crop_per_frame, c.vae_clean_target, c.vae_kl),
        )
    };
    vae(a) == vae(b)
}

/// The offline report of a run's `summary.json`: an offline phase's
/// summary, or a finished run's (which keeps it).
pub fn offline_report(summary: &serde_json::Value) -> &serde_json::Value {
    if summary["phase"] == "offline" {
        &summary["report"]
    } else {
        &summary["offline"]
    }
}

/// The lines of an earlier `metrics.jsonl` that `keep` accepts (none if it
/// is not there).
pub fn metric_lines(path: &Path, keep: impl Fn(&serde_json::Value) -> bool) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    text.lines()
        .filter(|l| serde_json::from_str::<serde_json::Value>(l).is_ok_and(|v| keep(&v)))
        .map(|l| format!("{l}\n"))
        .collect()
}

/// The VAE's lines of an earlier `metrics.jsonl`.
fn vae_lines(path: &Path) -> String {
    metric_lines(path, |v| v["phase"] == "offline" && v["model"] == "vae")
}

/// The offline phase's progress: one live line on a terminal (redrawn at
/// most 5 times a second), a line every 5 % of a part in a log. The VAE's
/// ETA comes from its own rate; the models' (six of them on two threads)
/// from the steps all of them have done so far, so it is rough at first and
/// settles as they go. While the VAE trains, the models' time is not known
/// yet and the line says what follows instead.
struct OfflineProgress {
    line: safepix_learner::progress::Progress,
    started: std::time::Instant,
    vae: (usize, usize),
    /// The most steps the VAE may train for its target loss.
    vae_cap: usize,
    /// (model, done, total, last loss).
    models: Vec<(&'static str, usize, usize, f32)>,
    models_total: usize,
    models_started: Option<std::time::Instant>,
    /// The models' seconds as the probe measured them, until their own
    /// progress says better.
    models_estimate: f64,
}

impl OfflineProgress {
    fn new(
        vae_steps: usize,
        vae_cap: usize,
        steps: &safepix_learner::ls3::ModelSteps,
        models_estimate: f64,
    ) -> Self {
        let models = [
            ("dynamics", steps.dynamics),
            ("value_rtg", steps.value_rtg),
            ("value_td", steps.value_td),
            ("safe_set", steps.safe_set),
            ("constraint", steps.constraint),
            ("goal", steps.goal),
        ];
        Self {
            line: safepix_learner::progress::Progress::new(),
            started: std::time::Instant::now(),
            vae: (0, vae_steps),
            vae_cap: vae_cap.max(vae_steps),
            models: models.iter().map(|&(m, t)| (m, 0, t, f32::NAN)).collect(),
            models_total: models.iter().map(|m| m.1).sum(),
            models_started: None,
            models_estimate,
        }
    }

    fn step(&mut self, model: &'static str, step: usize, loss: f32) {
        use safepix_learner::progress::{bar, clock};
        let elapsed = self.started.elapsed().as_secs_f64();
        let (part, done, total, text) = if model == "vae" {
            self.vae.0 = step + 1;
            // Past its planned steps the VAE trains on for its target loss,
            // a chunk at a time, up to its cap: the bar and ETA then count
            // to the cap (an upper bound), under a part of their own.
            let extended = self.vae.0 > self.vae.1;
            let (done, total) = if extended {
                (self.vae.0, self.vae_cap)
            } else {
                self.vae
            };
            let eta = elapsed / done as f64 * total.saturating_sub(done) as f64;
            let text = format!(
                "offline {} VAE step {done}/{total}{} · loss {loss:.5} · {} elapsed, ETA {} (VAE {}, then 6 models ≈ {})",
                bar(done as u64, total as u64, 20),
                if extended {
                    " (training on: loss above its target)"
                } else {
                    ""
                },
                clock(elapsed),
                clock(eta + self.models_estimate),
                clock(eta),
                clock(self.models_estimate),
            );
            (
                if extended { "vae-extended" } else { "vae" },
                done,
                total,
                text,
            )
        } else {
            let now = std::time::Instant::now();
            let started = *self.models_started.get_or_insert(now);
            if let Some(m) = self.models.iter_mut().find(|m| m.0 == model) {
                m.1 = step + 1;
                m.3 = loss;
            }
            let done: usize = self.models.iter().map(|m| m.1).sum();
            let total = self.models_total;
            let spent = now.duration_since(started).as_secs_f64();
            // The probe's estimate until 2 % of the steps are done, then their own rate.
            let eta = if done * 50 < total {
                (self.models_estimate - spent).max(0.0)
            } else {
                spent / done as f64 * total.saturating_sub(done) as f64
            };
            let training: Vec<String> = self
                .models
                .iter()
                .filter(|m| m.1 > 0 && m.1 < m.2)
                .map(|m| format!("{} {}/{} loss {:.4}", m.0, m.1, m.2, m.3))
                .collect();
            let training: String = training.iter().map(|t| format!(" · {t}")).collect();
            let text = format!(
                "offline {} models {done}/{total}{training} · {} elapsed, ETA {}",
                bar(done as u64, total as u64, 20),
                clock(elapsed),
                clock(eta),
            );
            ("models", done, total, text)
        };
        let prefix = if self.line.is_terminal() {
            ""
        } else {
            "safepix pretrain: "
        };
        self.line.throttled(part, done as u64, total as u64, || {
            format!("{prefix}{text}")
        });
    }

    fn done(&mut self) {
        let text = format!(
            "safepix pretrain: offline phase trained in {} (VAE {} steps, models {} steps)",
            safepix_learner::progress::clock(self.started.elapsed().as_secs_f64()),
            self.vae.0,
            self.models_total,
        );
        self.line.line(&text);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Wrap {
        #[command(flatten)]
        args: PretrainArgs,
    }

    fn pretrain_config(flags: &[&str]) -> PretrainConfig {
        let args = Wrap::try_parse_from(std::iter::once("pretrain").chain(flags.iter().copied()))
            .unwrap()
            .args;
        base_config(&args).unwrap().pretrain
    }

    #[test]
    fn a_dataset_collected_with_other_episode_ends_or_starts_is_refused() {
        use safepix_envs::EnvOptions;
        let path = Path::new("data/reacher-constraint.mcap");
        let meta = |pairs: &[(&str, &str)]| -> BTreeMap<String, String> {
            pairs
                .iter()
                .map(|(k, v)| (k.to_string(), v.to_string()))
                .collect()
        };
        let to_t = EnvOptions {
            goal_ends_episode: false,
            constraint_random_start: false,
        };
        let recorded = meta(&[
            ("goal_ends_episode", "false"),
            ("constraint_random_start", "false"),
        ]);
        check_env_options(path, &recorded, PolicyKind::Constraint, to_t).unwrap();
        // A file from before the keys was collected with the defaults.
        let old = meta(&[]);
        check_env_options(path, &old, PolicyKind::Teacher, EnvOptions::default()).unwrap();
        let e = format!(
            "{:#}",
            check_env_options(path, &old, PolicyKind::Teacher, to_t).unwrap_err()
        );
        assert!(
            e.contains("episodes that end at the goal")
                && e.contains("`data.goal_ends_episode` is false")
                && e.contains("another --data folder"),
            "{e}"
        );
        let random = meta(&[("goal_ends_episode", "false")]);
        let e = format!(
            "{:#}",
            check_env_options(path, &random, PolicyKind::Constraint, to_t).unwrap_err()
        );
        assert!(e.contains("`data.constraint_random_start` is false"), "{e}");
        // The start of the teacher's data does not depend on it.
        check_env_options(path, &random, PolicyKind::Teacher, to_t).unwrap();
        let bad = meta(&[("goal_ends_episode", "maybe")]);
        let e = format!(
            "{:#}",
            check_env_options(path, &bad, PolicyKind::Teacher, to_t).unwrap_err()
        );
        assert!(e.contains("is not true or false"), "{e}");
    }

    #[test]
    fn every_preset_runs_the_authors_episodes_replay_and_augmentation_per_task() {
        for preset in ["smoke", "quick", "cpu", "paper"] {
            let config = |env: &str| {
                let flags = ["pretrain", "--env", env, "--preset", preset];
                base_config(&Wrap::try_parse_from(flags).unwrap().args).unwrap()
            };
            for env in ["navigation", "reacher", "pushing"] {
                let c = config(env);
                let reacher = env == "reacher";
                assert!(!c.data.goal_ends_episode, "{preset} {env}: on to T");
                assert_eq!(c.data.constraint_random_start, !reacher, "{preset} {env}");
                let p = &c.pretrain;
                assert!(
                    p.time_limit_terminal && p.vae_crop_per_frame,
                    "{preset} {env}"
                );
                assert_eq!(p.vae_clean_target, reacher, "{preset} {env}");
                assert_eq!(p.replay_capacity, if reacher { 25_000 } else { 0 });
                assert_eq!(p.value_ensemble, 5, "{preset} {env}: --val_ensemble");
                assert_eq!(c.planner.feasible_elites, Some(true), "{preset} {env}");
            }
        }
    }

    #[test]
    fn reachers_cpu_preset_trains_its_models_longer_shares_the_draws_and_runs_the_papers_u() {
        let config = |env: &str| {
            let flags = ["pretrain", "--env", env, "--preset", "cpu"];
            base_config(&Wrap::try_parse_from(flags).unwrap().args).unwrap()
        };
        let (reacher, nav) = (config("reacher"), config("navigation"));
        assert_eq!(nav.pretrain.steps, [10_000; 6], "the spec's offline steps");
        assert_eq!(
            reacher.pretrain.steps,
            nav.pretrain
                .steps
                .map(|s| s * REACHER_CPU_MODEL_STEPS_FACTOR)
        );
        assert_eq!(
            reacher.pretrain.online_steps, nav.pretrain.online_steps,
            "online: the spec's"
        );
        assert_eq!(reacher.planner.shared_particles, Some(true));
        assert_eq!(
            (reacher.iterations, reacher.episodes_per_iteration),
            (REACHER_CPU_ITERATIONS, 10),
            "the paper's U"
        );
        assert_eq!((nav.iterations, nav.episodes_per_iteration), (10, 10));
        assert_eq!(
            nav.planner.shared_particles,
            Some(false),
            "the reference's draws"
        );
        assert_eq!(config("pushing").planner.shared_particles, Some(false));
    }

    #[test]
    fn the_cpu_presets_vae_follows_its_task() {
        let nav = pretrain_config(&["--env", "navigation", "--preset", "cpu"]);
        assert_eq!(
            (nav.vae_steps, nav.vae_target_loss),
            (2000, NAVIGATION_VAE_TARGET)
        );
        assert_eq!(nav.vae_step_cap(), NAVIGATION_VAE_MAX_STEPS);
        let quick = pretrain_config(&["--env", "navigation", "--preset", "quick"]);
        assert_eq!(
            (quick.vae_steps, quick.vae_target_loss),
            (2400, NAVIGATION_VAE_TARGET)
        );
        let reacher = pretrain_config(&["--env", "reacher", "--preset", "cpu"]);
        assert_eq!(
            (reacher.vae_steps, reacher.vae_target_loss),
            (REACHER_CPU_VAE_STEPS, 0.0)
        );
        assert_eq!(
            reacher.vae_step_cap(),
            REACHER_CPU_VAE_STEPS,
            "no target: no more"
        );

        let pushing = pretrain_config(&["--env", "pushing", "--preset", "cpu"]);
        assert_eq!((pushing.vae_steps, pushing.vae_target_loss), (2000, 0.0));
        let smoke = pretrain_config(&["--env", "navigation", "--preset", "smoke"]);
        assert_eq!(smoke.vae_target_loss, 0.0, "smoke stays seconds");
    }
}
