//! `safepix train --algo ls3`: Algorithm 1 end to end. The offline phase
//! (`pretrain`: datasets, VAE, models, snapshot version 1) runs here; then
//! a learner in `ls3` mode and planning actors run the U online iterations
//! of K episodes over the pipeline. The run directory gathers config,
//! metrics.jsonl (offline losses, then one line per online episode and per
//! update), run.mcap (every online episode), checkpoints and summary.json.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use safepix_envs::PolicyKind;
use safepix_learner::ls3_online::Ls3RunConfig;

use crate::cli::CollectArgs;
use crate::pretrain::{PresetArg, PretrainArgs, offline, write_json};
use crate::supervisor::{Supervised, supervise};

#[derive(Debug, Clone, Args)]
pub struct TrainArgs {
    #[command(flatten)]
    pub base: PretrainArgs,
    /// Online iterations U (default: smoke 2, cpu 10, paper 25).
    #[arg(long)]
    pub iterations: Option<usize>,
    /// Episodes per iteration K (default: smoke 2, cpu 10, paper 10).
    #[arg(long)]
    pub episodes_per_iteration: Option<u64>,
    /// Reuse the offline phase already in `--run-dir` (a `safepix pretrain`
    /// of the same env, preset and seed) instead of training it again.
    #[arg(long)]
    pub reuse_offline: bool,
    /// LS³ (−SS): the actors plan without the terminal safe-set constraint.
    #[arg(long)]
    pub no_safe_set: bool,
    /// Planning horizon (default: the task's, 5 Navigation / 3 Reacher, Pushing).
    #[arg(long)]
    pub horizon: Option<usize>,
    /// Base δ_S (default: the task's, 0.8 Navigation, Pushing / 0.5 Reacher).
    #[arg(long)]
    pub delta_s: Option<f64>,
}

/// The offline phase a `safepix pretrain` left in `--run-dir`, checked
/// against the flags.
fn reuse(args: &PretrainArgs) -> anyhow::Result<crate::pretrain::Offline> {
    let run_dir = args
        .run_dir
        .clone()
        .context("--reuse-offline needs --run-dir")?;
    let read = |name: &str| -> anyhow::Result<serde_json::Value> {
        let path = run_dir.join(name);
        let text =
            std::fs::read_to_string(&path).with_context(|| format!("read {}", path.display()))?;
        serde_json::from_str(&text).with_context(|| format!("parse {}", path.display()))
    };
    let (config, summary) = (read("config.json")?, read("summary.json")?);
    let preset = format!("{:?}", args.preset).to_lowercase();
    anyhow::ensure!(
        summary["phase"] == "offline"
            && summary["env"] == args.env.name()
            && summary["preset"] == preset.as_str()
            && summary["seed"] == args.seed,
        "{} holds no offline phase of {} / {preset} / seed {}",
        run_dir.display(),
        args.env,
        args.seed
    );
    let pretrain: safepix_learner::ls3::PretrainConfig =
        serde_json::from_value(config["pretrain"].clone()).context("config.json: pretrain")?;
    let data_dir = args.data.clone().unwrap_or_else(|| run_dir.join("data"));
    let datasets = crate::pretrain::offline_sets(args.env)
        .into_iter()
        .map(|(policy, on_policy, _)| {
            let path = data_dir.join(format!("{}-{}.mcap", args.env, policy));
            Ok((
                std::fs::canonicalize(&path).with_context(|| format!("{}", path.display()))?,
                on_policy,
            ))
        })
        .collect::<anyhow::Result<_>>()?;
    let checkpoint = std::fs::canonicalize(run_dir.join("checkpoints").join("policy-v1.bin"))?;
    Ok(crate::pretrain::Offline {
        run_dir,
        config: pretrain,
        datasets,
        checkpoint,
        summary,
    })
}

pub fn run(args: &TrainArgs) -> anyhow::Result<i32> {
    let started = Instant::now();
    let (u, k) = match args.base.preset {
        PresetArg::Smoke => (2, 2),
        PresetArg::Cpu => (10, 10),
        PresetArg::Paper => (25, 10),
    };
    let iterations = args.iterations.unwrap_or(u);
    let episodes_per_iteration = args.episodes_per_iteration.unwrap_or(k);
    anyhow::ensure!(
        iterations >= 1 && episodes_per_iteration >= 1,
        "--iterations and --episodes-per-iteration must be at least 1"
    );
    let off = if args.reuse_offline {
        reuse(&args.base)?
    } else {
        offline(&args.base)?
    };
    let run_cfg = Ls3RunConfig {
        pretrain: off.config.clone(),
        datasets: off.datasets.clone(),
        checkpoint: off.checkpoint.clone(),
        iterations,
        episodes_per_iteration,
    };
    let run_dir: PathBuf = std::fs::canonicalize(&off.run_dir)?;
    write_json(&Ls3RunConfig::path(&run_dir), &run_cfg)?;

    let mut collect = CollectArgs::parse_default();
    collect.env = args.base.env;
    collect.policy = PolicyKind::Teacher; // the fixed start of the task
    collect.actors = args.base.actors;
    collect.seed = args.base.seed;
    let preset_name = format!("{:?}", args.base.preset).to_lowercase();
    let mode = [
        "--mode".to_string(),
        "ls3".into(),
        "--run-dir".into(),
        run_dir.display().to_string(),
    ];
    let mut actor_extra = vec!["--ls3-preset".to_string(), preset_name.clone()];
    if args.no_safe_set {
        actor_extra.push("--ls3-no-safe-set".into());
    }
    if let Some(h) = args.horizon {
        actor_extra.extend(["--ls3-horizon".into(), h.to_string()]);
    }
    if let Some(d) = args.delta_s {
        actor_extra.extend(["--ls3-delta-s".into(), d.to_string()]);
    }
    eprintln!(
        "safepix train: ls3 on {} ({preset_name}): {iterations} iteration(s) of {episodes_per_iteration} episode(s) with {} actor(s)",
        args.base.env, args.base.actors
    );
    let report = match supervise(&collect, &mode, &actor_extra, Duration::from_secs(600))? {
        Supervised::Finished { report, .. } => report,
        Supervised::Signalled(code) => return Ok(code),
    };
    let ls3 = report["ls3"].clone();
    let plotted = crate::plots::learning_curves(
        &run_dir.join("metrics.jsonl"),
        &run_dir.join("plots").join("learning_curves.png"),
    )?;
    eprintln!("safepix train: plotted {plotted} online episodes");
    anyhow::ensure!(ls3.is_object(), "the learner reported no LS³ figures");
    let summary = serde_json::json!({
        "algo": "ls3",
        "env": args.base.env.name(),
        "preset": preset_name,
        "seed": args.base.seed,
        "episodes_online": ls3["episodes_online"],
        "success_rate": ls3["success_rate"],
        "violation_rate": ls3["violation_rate"],
        "mean_return": ls3["mean_return"],
        "env_steps": ls3["env_steps"],
        "wall_clock_s": started.elapsed().as_secs_f64(),
        "iterations": iterations,
        "episodes_per_iteration": episodes_per_iteration,
        "ablation": {
            "safe_set": !args.no_safe_set,
            "recursive_safe_set": off.config.recursive_safe_set,
            "horizon": args.horizon,
            "delta_s": args.delta_s,
        },
        "offline": off.summary["report"],
        "learner": report,
    });
    write_json(&run_dir.join("summary.json"), &summary).context("write summary.json")?;
    println!("{summary}");
    eprintln!(
        "safepix train: {} online episodes, success rate {}, violation rate {} → {}",
        summary["episodes_online"],
        summary["success_rate"],
        summary["violation_rate"],
        run_dir.display()
    );
    Ok(0)
}
