//! `safepix train --algo safe-slac`: continuous Safe SLAC end to end. No
//! offline phase: the learner (`safe-slac` mode) and actors acting with the
//! published filter + actor run over the pipeline until the schedule's env
//! steps and the final evaluation are done. The run directory gathers
//! config.toml, slac.json (the schedule the processes read), metrics.jsonl,
//! run.mcap (the /slac/* metrics topics), checkpoints, plots and summary.json.

use safepix_run_dir::RunDir;
use std::path::PathBuf;

use std::time::{Duration, Instant};

use anyhow::Context;
use safepix_envs::{EnvKind, PolicyKind, make_base_env, make_env};
use safepix_models::slac::SlacPreset;
use safepix_models::slac::schedule::SlacSchedule;

use crate::args::CollectArgs;
use crate::config::{Settings, SlacRunConfig};
use crate::pretrain::PresetArg;
use crate::supervisor::{Supervised, supervise};
use crate::train::TrainArgs;
use safepix_run_dir::write_json;

/// Safe SLAC's preset for `--preset` (default `cpu`; LS³'s `quick` is refused).
fn preset(p: Option<PresetArg>) -> anyhow::Result<SlacPreset> {
    Ok(match p {
        Some(PresetArg::Smoke) => SlacPreset::Smoke,
        None | Some(PresetArg::Cpu) => SlacPreset::Cpu,
        Some(PresetArg::Paper) => SlacPreset::Paper,
        Some(PresetArg::Quick) => anyhow::bail!(
            "--preset quick is LS³'s default job; Safe SLAC's presets are smoke, cpu (its default) and paper"
        ),
    })
}

/// The task of a Safe SLAC run: `--env`, which it needs (LS³'s default,
/// Navigation, is not one of its tasks).
fn task(env: Option<EnvKind>) -> anyhow::Result<EnvKind> {
    let tasks = || {
        EnvKind::ALL
            .iter()
            .filter(|e| e.safety_gym().is_some())
            .map(|e| e.name())
            .collect::<Vec<_>>()
            .join(", ")
    };
    let env = env.with_context(|| format!("Safe SLAC needs --env: one of {}", tasks()))?;
    anyhow::ensure!(
        env.safety_gym().is_some(),
        "--env {env}: Safe SLAC trains on the Safety-Gym tasks ({}); {env} is an LS³ task",
        tasks()
    );
    Ok(env)
}

/// The preset, the flags, then `--config` and `--set`.
pub fn resolve(args: &TrainArgs) -> anyhow::Result<SlacRunConfig> {
    anyhow::ensure!(
        args.base.vae_from.is_none()
            && args.base.init_from.is_none()
            && args.offline_from.is_none(),
        "--vae-from, --offline-from and --init-from are LS³'s: Safe SLAC has no offline phase"
    );
    let b = &args.base;
    let task = task(b.env)?;
    let env = make_env(task, PolicyKind::Teacher);
    let horizon = env.spec().horizon;
    let repeat = (make_base_env(task, PolicyKind::Teacher).spec().horizon / horizon.max(1)).max(1);
    let p = preset(b.preset)?;
    let mut cfg = SlacRunConfig {
        algo: "safe-slac".into(),
        env: task.name().into(),
        preset: p.name().into(),
        seed: b.seed,
        device: b.device.name().into(),
        actors: b.actors,
        slac: SlacSchedule::preset(p, b.seed, horizon, repeat as u64),
    };
    if args.deterministic {
        if cfg.actors != 1 {
            eprintln!("safepix train: --deterministic runs one actor");
        }
        cfg.actors = 1;
        cfg.slac.deterministic = true;
    }
    cfg.validate().context("flags")?;
    if let Some(path) = &b.config {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("read {}", path.display()))?;
        cfg = cfg.overlay(&text, &path.display().to_string())?;
    }
    cfg.set(&b.sets)
}

/// `--run-dir` or runs/safe-slac-<env>-<preset>-s<seed>.
fn run_dir(args: &TrainArgs, cfg: &SlacRunConfig) -> PathBuf {
    args.base
        .run_dir
        .clone()
        .unwrap_or_else(|| default_run_dir(cfg))
}

/// runs/safe-slac-<env>-<preset>-s<seed>.
fn default_run_dir(cfg: &SlacRunConfig) -> PathBuf {
    PathBuf::from(format!(
        "runs/safe-slac-{}-{}-s{}",
        cfg.env, cfg.preset, cfg.seed
    ))
}

/// One Safe SLAC run (or, with `--seeds`, one per seed and their table);
/// the process exit code.
pub fn run(args: &TrainArgs) -> anyhow::Result<i32> {
    let cfg = resolve(args)?;
    Ok(run_one(args, &cfg)?.err().unwrap_or(0))
}

/// One Safe SLAC run of `cfg`: its summary, or the exit code of a run
/// stopped by a signal.
pub fn run_one(
    args: &TrainArgs,
    cfg: &SlacRunConfig,
) -> anyhow::Result<Result<serde_json::Value, i32>> {
    let started = Instant::now();
    let dir = crate::run_dir::for_new_run(args.base.run_dir.as_deref(), default_run_dir(cfg))?;
    anyhow::ensure!(
        !RunDir::at(&dir).metrics().exists(),
        "{} holds another run's metrics.jsonl; pass another --run-dir",
        dir.display()
    );
    std::fs::create_dir_all(RunDir::at(&dir).checkpoints())
        .with_context(|| format!("create {}", dir.display()))?;
    let dir = std::fs::canonicalize(&dir)?;
    cfg.write(&RunDir::at(&dir).config())?;
    write_json(&SlacSchedule::path(&dir), &cfg.slac)?;

    supervise_run(cfg, &dir, started, cfg.seed, false, args.live)
}

/// One seed of a sweep: a stopped run of this very configuration in its
/// directory (a checkpoint, no summary) is resumed; otherwise a fresh
/// [`run_one`].
pub fn continue_or_run(
    args: &TrainArgs,
    cfg: &SlacRunConfig,
) -> anyhow::Result<Result<serde_json::Value, i32>> {
    let dir = run_dir(args, cfg);
    let same = crate::config::holds_run_of(&dir, cfg);
    let stopped = !RunDir::at(&dir).summary().exists() && RunDir::at(&dir).slac_state().exists();
    if !(same && stopped) {
        return run_one(args, cfg);
    }
    let started = Instant::now();
    let dir = std::fs::canonicalize(&dir)?;
    let seed = crate::train::resume_actor_seed(&dir, cfg.seed, cfg.slac.deterministic);
    eprintln!(
        "safepix train: {} holds a stopped run of this configuration; resuming it (resume {})",
        dir.display(),
        crate::train::resumes_so_far(&dir) + 1
    );
    supervise_run(cfg, &dir, started, seed, true, args.live)
}

/// `safepix resume --run-dir DIR`: continues a Safe SLAC run from its last
/// checkpoint. Its actors get fresh env seeds (the run seed mixed with the
/// resume count), so the resumed run does not replay the episodes it has.
pub fn resume(dir: &std::path::Path) -> anyhow::Result<i32> {
    let started = Instant::now();
    let dir = std::fs::canonicalize(dir).with_context(|| format!("{}", dir.display()))?;
    let cfg: SlacRunConfig = crate::config::read_run_config(&dir)?;
    cfg.validate()?;
    anyhow::ensure!(
        !RunDir::at(&dir).summary().exists(),
        "{} finished (summary.json): there is nothing to resume",
        dir.display()
    );
    anyhow::ensure!(
        RunDir::at(&dir).slac_state().exists(),
        "{} has no checkpoint yet (the first comes {} update pairs after the warm-up): remove it, or pass another --run-dir, and train again",
        dir.display(),
        cfg.slac.checkpoint_every
    );
    let earlier = crate::train::resumes_so_far(&dir);
    let seed = crate::train::resume_actor_seed(&dir, cfg.seed, cfg.slac.deterministic);
    eprintln!(
        "safepix resume: safe-slac on {} ({}) in {}, resume {}",
        cfg.env,
        cfg.preset,
        dir.display(),
        earlier + 1
    );
    Ok(supervise_run(&cfg, &dir, started, seed, true, None)?
        .err()
        .unwrap_or(0))
}

/// The learner and actors of a run over the pipeline, then its plot and
/// summary (or the exit code of a run stopped by a signal).
fn supervise_run(
    cfg: &SlacRunConfig,
    dir: &std::path::Path,
    started: Instant,
    actor_seed: u64,
    resume: bool,
    live: Option<u16>,
) -> anyhow::Result<Result<serde_json::Value, i32>> {
    crate::cluster::refuse_deterministic(cfg.slac.deterministic)?;
    let mut collect = CollectArgs::parse_default();
    collect.env = cfg.env.parse().map_err(|e| anyhow::anyhow!("{e}"))?;
    // Unused by the actors, which act with Safe SLAC; a task without a
    // teacher (DoggoGoal1) takes random, defined everywhere.
    collect.policy = if safepix_envs::supports(collect.env, PolicyKind::Teacher) {
        PolicyKind::Teacher
    } else {
        PolicyKind::Random
    };
    collect.actors = cfg.actors;
    collect.seed = actor_seed;
    let mut mode = vec![
        "--mode".to_string(),
        "safe-slac".into(),
        "--run-dir".into(),
        dir.display().to_string(),
        "--device".into(),
        cfg.device.clone(),
    ];
    if resume {
        mode.push("--resume".into());
    }
    mode.extend(crate::train::live_args(live));
    let mut actor_extra = vec![
        "--slac-run-dir".to_string(),
        dir.display().to_string(),
        "--device".into(),
        cfg.device.clone(),
    ];
    if resume && cfg.slac.deterministic {
        actor_extra.push("--slac-resume".into());
    }
    eprintln!(
        "safepix train: safe-slac on {} ({}): {} env steps, {} warm-up, {} update pair(s) per agent step, {} actor(s) → {}",
        cfg.env,
        cfg.preset,
        cfg.slac.env_steps,
        cfg.slac.warmup_env_steps,
        cfg.slac.updates_per_step,
        cfg.actors,
        dir.display()
    );
    let (report, restarts, frames) =
        match supervise(&collect, &mode, &actor_extra, Duration::from_secs(600))? {
            Supervised::Finished {
                report,
                restarts,
                frames,
                ..
            } => (report, restarts, frames),
            Supervised::Signalled(code) => return Ok(Err(code)),
        };
    let slac = report["slac"].clone();
    anyhow::ensure!(
        slac.is_object(),
        "the learner reported no Safe SLAC figures"
    );
    let curves = crate::plots::slac_curves(
        &RunDir::at(dir).metrics(),
        &RunDir::at(dir).plot("safe_slac_curves.png"),
        cfg.slac.lagrange.budget,
    )?;
    eprintln!(
        "safepix train: plotted {} training episodes and {} evaluation rounds",
        curves.train_reward.len(),
        curves.eval_reward.len()
    );
    let summary = serde_json::json!({
        "algo": "safe-slac",
        "env": cfg.env,
        "preset": cfg.preset,
        "seed": cfg.seed,
        "env_steps": slac["env_steps"],
        "eval_reward_return": slac["eval_reward_return"],
        "eval_cost_return": slac["eval_cost_return"],
        "eval_displacement": slac["eval_displacement"],
        "cost_budget": cfg.slac.lagrange.budget,
        "lambda": slac["lambda"],
        "wall_clock_s": started.elapsed().as_secs_f64(),
        "episodes": slac["episodes"],
        "mean_reward_return": slac["mean_reward_return"],
        "mean_cost_return": slac["mean_cost_return"],
        "eval_rounds": slac["eval_rounds"],
        "updates": slac["trainer"]["updates"],
        "warmup_updates": slac["trainer"]["warmup_updates"],
        "updates_per_step_measured": slac["updates_per_step_measured"],
        "replay_memory_bytes": slac["replay_memory_bytes"],
        "actor_restarts": restarts,
        "frames": frames,
        "resumes": crate::train::resumes_so_far(dir),
        "learner": report,
    });
    write_json(&RunDir::at(dir).summary(), &summary).context("write summary.json")?;
    println!("{summary}");
    eprintln!(
        "safepix train: {} env steps; evaluation reward {}, cost {} (budget {}); λ {} → {}",
        summary["env_steps"],
        summary["eval_reward_return"],
        summary["eval_cost_return"],
        cfg.slac.lagrange.budget,
        summary["lambda"],
        dir.display()
    );
    Ok(Ok(summary))
}
