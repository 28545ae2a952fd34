//! `safepix train --algo ls3`: Algorithm 1 end to end. The offline phase
//! (`pretrain`: datasets, VAE, models, snapshot version 1) runs here; then
//! a learner in `ls3` mode and planning actors run the U online iterations
//! of K episodes over the pipeline. The run directory gathers config,
//! metrics.jsonl (offline losses, then one line per online episode and per
//! update), run.mcap (every online episode), checkpoints and summary.json.

use safepix_run_dir::RunDir;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use safepix_envs::PolicyKind;
use safepix_learner::ls3::PretrainConfig;
use safepix_learner::ls3_online::Ls3RunConfig;
use safepix_models::ls3::planning::Pacing;

use crate::args::CollectArgs;
use crate::config::{RunConfig, Settings};
use crate::pretrain::{PretrainArgs, offline};
use crate::supervisor::{Supervised, supervise};
use safepix_run_dir::write_json;

#[derive(Debug, Clone, Args)]
pub struct TrainArgs {
    #[command(flatten)]
    pub base: PretrainArgs,
    /// Online iterations U (default: smoke 2, quick 3, cpu 10, Reacher cpu
    /// 25, paper 25).
    #[arg(long)]
    pub iterations: Option<usize>,
    /// Episodes per iteration K (default: smoke 2, quick 4, cpu 10, Reacher
    /// cpu 10, paper 10).
    #[arg(long)]
    pub episodes_per_iteration: Option<u64>,
    /// Reuse the offline phase already in `--run-dir` (a `safepix pretrain`
    /// of the same env, preset and seed) instead of training it again.
    #[arg(long, conflicts_with = "vae_from")]
    pub reuse_offline: bool,
    /// Plan online with RUN_DIR's finished offline phase (same env, preset,
    /// seed and offline settings): its policy v1, offline metrics and
    /// summary are copied into `--run-dir`, its datasets read where they
    /// are, nothing trained offline. An online ablation (LS³ (−SS): `--set
    /// planner.safe_set=false`) beside that run, differing from it online
    /// only. With `--seeds`, seed S's offline phase is RUN_DIR/seed-S's.
    #[arg(long, value_name = "RUN_DIR", conflicts_with_all = ["reuse_offline", "vae_from", "init_from"])]
    pub offline_from: Option<PathBuf>,
    /// LS³ (−SS): the actors plan without the terminal safe-set constraint.
    #[arg(long)]
    pub no_safe_set: bool,
    /// Planning horizon (default: the task's, 5 Navigation / 3 Reacher, Pushing).
    #[arg(long)]
    pub horizon: Option<usize>,
    /// Base δ_S (default: the task's, 0.8 Navigation, Pushing / 0.5 Reacher).
    #[arg(long)]
    pub delta_s: Option<f64>,
    /// Run these seeds one after another (`0..3` = 0, 1, 2; or `0,4,7`), each
    /// into RUN_DIR/seed-S, and write RUN_DIR/seeds.md and seeds.json: the
    /// paper's mean ± standard error. A seed whose run already finished with
    /// the same configuration is read, not run again.
    #[arg(long, value_parser = parse_seeds, conflicts_with = "seed")]
    pub seeds: Option<Seeds>,
    /// One actor in lockstep with the learner (LS³: K episodes with each
    /// version, every episode seeded from its index), so that a run killed
    /// and continued with `safepix resume` ends with weights bit-identical
    /// to the same run uninterrupted.
    #[arg(long)]
    pub deterministic: bool,
    /// Serve the run live over the Foxglove WebSocket protocol on
    /// 127.0.0.1:PORT (default 8765): a sampled camera stream per actor and
    /// the training scalars; lossy for the view, never for the run.
    #[arg(long, num_args = 0..=1, default_missing_value = "8765", value_name = "PORT")]
    pub live: Option<u16>,
}

/// The learner's `--live PORT` when `safepix train --live` asked for it
/// (passed down from the command's arguments; `resume` serves none).
pub fn live_args(live: Option<u16>) -> Vec<String> {
    live.map(|p| vec!["--live".to_string(), p.to_string()])
        .unwrap_or_default()
}

/// The seeds of `--seeds`.
#[derive(Debug, Clone)]
pub struct Seeds(pub Vec<u64>);

fn parse_seeds(s: &str) -> Result<Seeds, String> {
    let bad = |e: std::num::ParseIntError| format!("{s}: {e}");
    let seeds: Vec<u64> = match s.split_once("..") {
        Some((a, b)) => (a.trim().parse().map_err(bad)?..b.trim().parse().map_err(bad)?).collect(),
        None => s
            .split(',')
            .map(|x| x.trim().parse().map_err(bad))
            .collect::<Result<_, _>>()?,
    };
    if seeds.is_empty() {
        return Err(format!("{s}: no seeds"));
    }
    Ok(Seeds(seeds))
}

/// The configuration of `args`: preset, then the flags, then `--config`
/// and `--set`.
pub fn resolve(args: &TrainArgs) -> anyhow::Result<RunConfig> {
    let mut cfg = crate::pretrain::base_config(&args.base)?;
    if let Some(u) = args.iterations {
        cfg.iterations = u;
    }
    if let Some(k) = args.episodes_per_iteration {
        cfg.episodes_per_iteration = k;
    }
    if args.no_safe_set {
        cfg.planner.safe_set = false;
    }
    if let Some(h) = args.horizon {
        cfg.planner.horizon = h;
    }
    if let Some(d) = args.delta_s {
        cfg.planner.delta_s = d;
    }
    if args.deterministic {
        if cfg.actors != 1 {
            eprintln!("safepix train: --deterministic runs one actor");
        }
        cfg.deterministic = true;
        cfg.actors = 1;
    }
    cfg.validate().context("flags")?;
    crate::pretrain::finish_config(&args.base, cfg)
}

/// The offline phase a `safepix pretrain` left in `--run-dir`, checked
/// against the configuration: the online settings may differ, the offline
/// ones may not.
fn reuse(args: &PretrainArgs, cfg: &RunConfig) -> anyhow::Result<crate::pretrain::Offline> {
    let run_dir = args
        .run_dir
        .clone()
        .context("--reuse-offline needs --run-dir")?;
    let summary: serde_json::Value = safepix_run_dir::read_json(&RunDir::at(&run_dir).summary())?;
    let done: RunConfig = crate::config::read_run_config(&run_dir)?;
    anyhow::ensure!(
        summary["phase"] == "offline"
            && (
                done.algo.as_str(),
                done.env.as_str(),
                done.preset.as_str(),
                done.seed
            ) == (
                cfg.algo.as_str(),
                cfg.env.as_str(),
                cfg.preset.as_str(),
                cfg.seed
            ),
        "{} holds no offline phase of {} / {} / seed {}",
        run_dir.display(),
        cfg.env,
        cfg.preset,
        cfg.seed
    );
    anyhow::ensure!(
        same_offline_phase(&done.pretrain, &cfg.pretrain),
        "--reuse-offline: the offline settings differ from the ones {} was trained with; \
         only online settings may change",
        run_dir.display()
    );
    let data_dir = args
        .data
        .clone()
        .unwrap_or_else(|| RunDir::at(&run_dir).data());
    let datasets = crate::pretrain::offline_sets(args.env())
        .into_iter()
        .map(|(policy, on_policy, _)| {
            let path = data_dir.join(format!("{}-{}.mcap", args.env(), policy));
            let path =
                std::fs::canonicalize(&path).with_context(|| format!("{}", path.display()))?;
            crate::pretrain::check_frame_revision(&path, args.env())?;
            Ok((path, on_policy))
        })
        .collect::<anyhow::Result<_>>()?;
    let checkpoint = std::fs::canonicalize(RunDir::at(&run_dir).policy(1))?;
    Ok(crate::pretrain::Offline {
        run_dir,
        config: cfg.pretrain.clone(),
        datasets,
        checkpoint,
        summary,
    })
}

/// `--offline-from SOURCE`: SOURCE's finished offline phase copied into
/// `--run-dir` (policy v1, config.toml, the offline lines of metrics.jsonl,
/// an offline summary naming SOURCE as `offline_from`), unless an earlier
/// call copied it there already; the arguments that [`reuse`] it, with
/// `--data` the directory of SOURCE's datasets. Refused, before anything is
/// written, unless SOURCE's offline phase is the one `cfg` would train, or
/// when `--run-dir` is SOURCE or holds another run.
fn copy_offline(
    source: &std::path::Path,
    args: &PretrainArgs,
    cfg: &RunConfig,
) -> anyhow::Result<PretrainArgs> {
    use crate::pretrain::{metric_lines, offline_report};
    use safepix_run_dir::read_json;
    let flag = format!("--offline-from {}", source.display());
    let source = std::fs::canonicalize(source).with_context(|| flag.clone())?;
    let run_dir = args
        .run_dir
        .clone()
        .context("--offline-from needs --run-dir")?;
    anyhow::ensure!(
        std::fs::canonicalize(&run_dir).ok().as_ref() != Some(&source),
        "{flag}: --run-dir is the source itself; give a new directory for the ablation"
    );
    let done: RunConfig = crate::config::read_run_config(&source)?;
    anyhow::ensure!(
        (
            done.algo.as_str(),
            done.env.as_str(),
            done.preset.as_str(),
            done.seed,
            &done.data
        ) == (
            cfg.algo.as_str(),
            cfg.env.as_str(),
            cfg.preset.as_str(),
            cfg.seed,
            &cfg.data
        ) && same_offline_phase(&done.pretrain, &cfg.pretrain),
        "{flag}: its offline phase was trained with other settings than this run's \
         (env, preset, seed, data or an offline pretrain setting); only online settings may differ"
    );
    let summary: serde_json::Value = read_json(&RunDir::at(&source).summary())?;
    let mut report = offline_report(&summary).clone();
    anyhow::ensure!(
        report["final_losses"].is_object(),
        "{flag}: no finished offline phase (its summary.json has no offline report)"
    );
    let data = match &args.data {
        Some(d) => d.clone(),
        None if Ls3RunConfig::path(&source).exists() => Ls3RunConfig::load(&source)?
            .datasets
            .first()
            .and_then(|(p, _)| p.parent().map(PathBuf::from))
            .with_context(|| format!("{flag}: ls3.json names no datasets"))?,
        None => RunDir::at(&source).data(),
    };
    let reused = PretrainArgs {
        data: Some(data),
        ..args.clone()
    };
    // A directory an earlier call copied into (a killed ablation's, a
    // sweep's seed) is reused as it is; any other run in it is kept.
    let source_name = source.display().to_string();
    let held: Option<serde_json::Value> = read_json(&RunDir::at(&run_dir).summary()).ok();
    match held {
        Some(s) if offline_report(&s)["offline_from"] == source_name.as_str() => {
            return Ok(reused);
        }
        Some(_) => anyhow::bail!(
            "{flag}: {} holds another run; give a new directory for the ablation",
            run_dir.display()
        ),
        None => anyhow::ensure!(
            !RunDir::at(&run_dir).config().exists()
                || std::fs::read(RunDir::at(&run_dir).config())?
                    == std::fs::read(RunDir::at(&source).config())?,
            "{flag}: {} holds another run's {}; give a new directory for the ablation",
            run_dir.display(),
            safepix_run_dir::CONFIG
        ),
    }
    let checkpoints = RunDir::at(&run_dir).checkpoints();
    std::fs::create_dir_all(&checkpoints)
        .with_context(|| format!("create {}", checkpoints.display()))?;
    let durable = safepix_run_dir::durable::write_file;
    let policy = RunDir::at(&source).policy(1);
    let snapshot = std::fs::read(&policy).with_context(|| format!("read {}", policy.display()))?;
    durable(&RunDir::at(&run_dir).policy(1), &snapshot)?;
    durable(
        &RunDir::at(&run_dir).config(),
        &std::fs::read(RunDir::at(&source).config())?,
    )?;
    let offline = metric_lines(&RunDir::at(&source).metrics(), |v| v["phase"] == "offline");
    durable(&RunDir::at(&run_dir).metrics(), offline.as_bytes())?;
    // Last: an offline summary is what makes the directory an offline phase.
    report["offline_from"] = source_name.into();
    let run_dir = std::fs::canonicalize(&run_dir)?;
    write_json(
        &RunDir::at(&run_dir).summary(),
        &serde_json::json!({
            "algo": "ls3",
            "phase": "offline",
            "env": cfg.env,
            "preset": cfg.preset,
            "seed": cfg.seed,
            "run_dir": run_dir.display().to_string(),
            "checkpoint": RunDir::at(&run_dir).policy(1).display().to_string(),
            "report": report,
        }),
    )?;
    eprintln!(
        "safepix train: {}'s offline phase copied into {}",
        source.display(),
        run_dir.display()
    );
    Ok(reused)
}

/// Whether two pretrain settings train the same offline phase: they may
/// differ in what only the online iterations read (their step counts, the
/// value's data and loss).
fn same_offline_phase(done: &PretrainConfig, now: &PretrainConfig) -> bool {
    let online_only = |c: &PretrainConfig| PretrainConfig {
        online_steps: [0; 6],
        value_on_successes: false,
        value_expectile: 0.5,
        replay_capacity: 0,
        ..c.clone()
    };
    online_only(done) == online_only(now)
}

/// One LS³ training run (`cli::train` dispatches Safe SLAC and `--seeds`).
pub fn run(args: &TrainArgs) -> anyhow::Result<i32> {
    // No run is overwritten (`run_dir`); `--reuse-offline` reads the
    // offline phase in the default directory when none is given.
    let default = crate::pretrain::run_dir(&args.base);
    let given = args
        .base
        .run_dir
        .clone()
        .or(args.reuse_offline.then(|| default.clone()));
    let mut args = args.clone();
    args.base.run_dir = Some(crate::run_dir::for_new_run(given.as_deref(), default)?);
    let cfg = resolve(&args)?;
    Ok(match run_one(&args, &cfg)? {
        Ok(_) => 0,
        Err(code) => code,
    })
}

/// One training run: its summary, or the exit code of a signal that stopped it.
pub fn run_one(
    args: &TrainArgs,
    cfg: &RunConfig,
) -> anyhow::Result<Result<serde_json::Value, i32>> {
    crate::cluster::refuse_deterministic(cfg.deterministic)?;
    let started = Instant::now();
    let off = if let Some(source) = &args.offline_from {
        reuse(&copy_offline(source, &args.base, cfg)?, cfg)?
    } else if args.reuse_offline {
        reuse(&args.base, cfg)?
    } else {
        if let Some(dir) = &args.base.run_dir
            && partial(dir, cfg) != Partial::Nothing
        {
            eprintln!(
                "safepix train: {} holds a finished offline phase of this configuration; training it again (`--reuse-offline` would reuse it)",
                dir.display()
            );
        }
        offline(&args.base, cfg)?
    };
    let run_dir: PathBuf = std::fs::canonicalize(&off.run_dir)?;
    clear_online_state(&run_dir)?;
    cfg.write(&RunDir::at(&run_dir).config())?;
    let run_cfg = Ls3RunConfig {
        pretrain: off.config.clone(),
        datasets: off.datasets.clone(),
        checkpoint: off.checkpoint.clone(),
        iterations: cfg.iterations,
        episodes_per_iteration: cfg.episodes_per_iteration,
        time_limit_s: cfg.time_limit_s,
        planner: Some(cfg.planner.resolve(&cfg.pretrain)),
        pacing: Pacing::default(),
    };
    write_json(&Ls3RunConfig::path(&run_dir), &run_cfg)?;
    online(
        cfg,
        &run_dir,
        &off.summary["report"],
        started,
        cfg.seed,
        args.live,
    )
}

/// A fresh `train` into a directory that held online iterations starts them
/// afresh: the earlier trainer state, online episodes and resumed parts go
/// (`resume` continues them instead).
fn clear_online_state(run_dir: &std::path::Path) -> anyhow::Result<()> {
    let state = safepix_learner::ls3_online::Ls3State::path(run_dir);
    if !state.exists() && !RunDir::at(run_dir).online().exists() {
        return Ok(());
    }
    eprintln!(
        "safepix train: {} held online iterations; starting them afresh (`safepix resume` would have continued them)",
        run_dir.display()
    );
    let _ = std::fs::remove_file(&state);
    let online = RunDir::at(run_dir).online();
    if online.exists() {
        std::fs::remove_dir_all(&online).with_context(|| format!("remove {}", online.display()))?;
    }
    // metrics.jsonl keeps the offline phase's lines only (the earlier online
    // lines go to a part file, removed below with the other parts).
    safepix_learner::metrics::cut_to_checkpoint(run_dir, |v| v["phase"] == "offline")?;
    let stale = |dir: &std::path::Path, name: &str| {
        (dir.ends_with(safepix_run_dir::CHECKPOINTS)
            && (name.starts_with("ls3-networks-v") || name.starts_with("ls3-optim-v")))
            || name.starts_with("run.part-")
            || name.starts_with("metrics.part-")
    };
    for dir in [run_dir.to_owned(), RunDir::at(run_dir).checkpoints()] {
        for entry in std::fs::read_dir(&dir)? {
            let path = entry?.path();
            let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
            if stale(&dir, name) {
                std::fs::remove_file(&path)
                    .with_context(|| format!("remove {}", path.display()))?;
            }
        }
    }
    Ok(())
}

/// Resumes a run directory has been through (each kept its earlier
/// `run.mcap` as `run.part-K.mcap`).
pub fn resumes_so_far(dir: &std::path::Path) -> u64 {
    (0..)
        .take_while(|k| dir.join(format!("run.part-{k}.mcap")).exists())
        .count() as u64
}

/// The actors' seed of a run's next resume: a deterministic run's episodes
/// are seeded by their index, which goes on, so it keeps the run's seed;
/// others get fresh env seeds, so they do not replay their episodes.
pub fn resume_actor_seed(dir: &std::path::Path, seed: u64, deterministic: bool) -> u64 {
    if deterministic {
        seed
    } else {
        safepix_envs::rng::derive_seed(seed, &[0x7265_7375_6d65, resumes_so_far(dir) + 1])
    }
}

/// `safepix resume --run-dir DIR` of an LS³ run: the online iterations go on
/// from the last checkpoint (`checkpoints/ls3-state.json`), with the trainer's
/// whole state and D rebuilt from the datasets and `online/iteration-*.mcap`.
/// With `iterations`, they go on to that U, a finished run's from its last
/// iteration as if it had been started with that U.
pub fn resume(dir: &std::path::Path, iterations: Option<usize>) -> anyhow::Result<i32> {
    let started = Instant::now();
    let config = RunDir::at(dir).config();
    let dir = std::fs::canonicalize(dir).with_context(|| format!("{}", dir.display()))?;
    let summary: serde_json::Value = std::fs::read_to_string(RunDir::at(&dir).summary())
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or_default();
    // The offline phase's summary.json until the online iterations finish.
    let finished = !summary["episodes_online"].is_null();
    anyhow::ensure!(
        !finished || iterations.is_some(),
        "{} finished (summary.json): there is nothing to resume (`--iterations U` runs it on to U online iterations)",
        dir.display()
    );
    anyhow::ensure!(
        safepix_learner::ls3_online::Ls3State::path(&dir).exists(),
        "{} has no checkpoint yet (the first is written after iteration 1's update): train it again with --reuse-offline",
        dir.display()
    );
    let mut cfg: RunConfig = crate::config::read_run_config(&dir)?;
    cfg.validate()
        .with_context(|| format!("{}", config.display()))?;
    let mut ls3 = Ls3RunConfig::load(&dir)?;
    if let Some(u) = iterations {
        let done = safepix_learner::ls3_online::Ls3State::load(&dir)?.iteration;
        anyhow::ensure!(
            u > done,
            "{} has run {done} online iteration(s); --iterations {u} must be more",
            dir.display()
        );
        if u != cfg.iterations {
            eprintln!(
                "safepix resume: online iterations U {} → {u} (config.toml, ls3.json)",
                cfg.iterations
            );
            cfg.iterations = u;
            ls3.iterations = u;
            // The learner reads U from ls3.json; config.toml says it for
            // `seeds` and the next resume.
            write_json(&Ls3RunConfig::path(&dir), &ls3)?;
            cfg.write(&config)?;
        }
    }
    // The offline models saw these datasets' frames; the actors will draw
    // this build's.
    let env: safepix_envs::EnvKind = cfg.env.parse().map_err(|e| anyhow::anyhow!("{e}"))?;
    for (path, _) in &ls3.datasets {
        crate::pretrain::check_frame_revision(path, env)?;
    }
    // A finished run's summary keeps the offline report under `offline`.
    let report = if finished {
        &summary["offline"]
    } else {
        &summary["report"]
    };
    Ok(match resume_online(&dir, &cfg, report, started, None)? {
        Ok(_) => 0,
        Err(code) => code,
    })
}

/// The online iterations of a stopped LS³ run in `dir` (its configuration
/// `cfg`, its offline phase's report), from its last checkpoint.
fn resume_online(
    dir: &std::path::Path,
    cfg: &RunConfig,
    offline_report: &serde_json::Value,
    started: Instant,
    live: Option<u16>,
) -> anyhow::Result<Result<serde_json::Value, i32>> {
    eprintln!(
        "safepix resume: ls3 on {} ({}) in {}, resume {}",
        cfg.env,
        cfg.preset,
        dir.display(),
        resumes_so_far(dir) + 1
    );
    let actor_seed = resume_actor_seed(dir, cfg.seed, cfg.deterministic);
    online(cfg, dir, offline_report, started, actor_seed, live)
}

/// What a stopped run of `cfg` left in `dir` that a sweep can go on from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Partial {
    /// Nothing of this configuration (or a finished run: the sweep reads it).
    Nothing,
    /// The offline phase of these offline settings: train online from it.
    Offline,
    /// Online iterations of this very configuration up to a checkpoint:
    /// resume them.
    Online,
}

/// Which part of a run of `cfg` a stopped run left in `dir`.
pub fn partial(dir: &std::path::Path, cfg: &RunConfig) -> Partial {
    let read = |name: &str| std::fs::read_to_string(dir.join(name)).ok();
    let Ok(done) = crate::config::read_run_config::<RunConfig>(dir) else {
        return Partial::Nothing;
    };
    let Some(summary) =
        read("summary.json").and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
    else {
        return Partial::Nothing;
    };
    // Until the online iterations finish, summary.json is the offline phase's.
    if summary["phase"] != "offline" || done.pretrain != cfg.pretrain {
        return Partial::Nothing;
    }
    if !RunDir::at(dir).policy(1).exists() {
        return Partial::Nothing;
    }
    if done == *cfg && safepix_learner::ls3_online::Ls3State::path(dir).exists() {
        Partial::Online
    } else {
        Partial::Offline
    }
}

/// One seed of a sweep: a stopped run of `cfg` in its directory goes on
/// (its checkpoint resumed, or its offline phase reused); otherwise a fresh
/// [`run_one`].
pub fn continue_or_run(
    args: &TrainArgs,
    cfg: &RunConfig,
) -> anyhow::Result<Result<serde_json::Value, i32>> {
    let Some(dir) = args.base.run_dir.clone() else {
        return run_one(args, cfg);
    };
    match partial(&dir, cfg) {
        Partial::Nothing => run_one(args, cfg),
        Partial::Offline => {
            eprintln!(
                "safepix train: {} holds this configuration's offline phase; training online from it",
                dir.display()
            );
            let mut reuse = args.clone();
            reuse.reuse_offline = true;
            run_one(&reuse, cfg)
        }
        Partial::Online => {
            eprintln!(
                "safepix train: {} holds a stopped run of this configuration; resuming it",
                dir.display()
            );
            let dir = std::fs::canonicalize(&dir)?;
            let summary: serde_json::Value =
                safepix_run_dir::read_json(&RunDir::at(&dir).summary())?;
            resume_online(&dir, cfg, &summary["report"], Instant::now(), args.live)
        }
    }
}

/// Writes this launch's actor part of `run_dir/ls3.json`: the planner
/// `cfg` resolves to and the pacing of its actors (a run from before the
/// planner moved there gets it now).
fn write_acting(run_dir: &std::path::Path, cfg: &RunConfig) -> anyhow::Result<()> {
    let mut ls3 = Ls3RunConfig::load(run_dir)?;
    ls3.planner = Some(cfg.planner.resolve(&cfg.pretrain));
    ls3.pacing = if cfg.deterministic {
        Pacing {
            lockstep: Some(cfg.episodes_per_iteration),
            share: None,
        }
    } else {
        // Each actor begins its share of a version's K episodes, then waits
        // for the update instead of planning episodes that will not count;
        // every actor of the run counts, those on other hosts too.
        let remote = crate::cluster::hub()?.map_or(0, |h| h.remote_actors());
        Pacing {
            lockstep: None,
            share: Some(
                cfg.episodes_per_iteration
                    .div_ceil((cfg.actors + remote).max(1) as u64),
            ),
        }
    };
    write_json(&Ls3RunConfig::path(run_dir), &ls3)?;
    Ok(())
}

/// The online iterations over the pipeline (a resumed run's with
/// `actor_seed`), then the plot and summary.json.
fn online(
    cfg: &RunConfig,
    run_dir: &std::path::Path,
    offline_report: &serde_json::Value,
    started: Instant,
    actor_seed: u64,
    live: Option<u16>,
) -> anyhow::Result<Result<serde_json::Value, i32>> {
    let env: safepix_envs::EnvKind = cfg.env.parse().map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut collect = CollectArgs::parse_default();
    collect.env = env;
    collect.policy = PolicyKind::Teacher; // the fixed start of the task
    collect.actors = cfg.actors;
    collect.run_to_horizon = !cfg.data.goal_ends_episode;
    collect.seed = actor_seed;
    let mut mode = vec![
        "--mode".to_string(),
        "ls3".into(),
        "--run-dir".into(),
        run_dir.display().to_string(),
        "--device".into(),
        cfg.device.clone(),
    ];
    let resumed = safepix_learner::ls3_online::Ls3State::path(run_dir).exists();
    if resumed {
        mode.push("--resume".into());
    }
    mode.extend(live_args(live));
    write_acting(run_dir, cfg)?;
    let actor_extra = vec![
        "--ls3-run-dir".to_string(),
        run_dir.display().to_string(),
        "--device".into(),
        cfg.device.clone(),
    ];
    eprintln!(
        "safepix train: ls3 on {} ({}): {} iteration(s) of {} episode(s) with {} actor(s){}",
        cfg.env,
        cfg.preset,
        cfg.iterations,
        cfg.episodes_per_iteration,
        cfg.actors,
        if cfg.deterministic {
            ", deterministic"
        } else {
            ""
        }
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
    let ls3 = report["ls3"].clone();
    let plotted = crate::plots::learning_curves(
        &RunDir::at(run_dir).metrics(),
        &RunDir::at(run_dir).plot("learning_curves.png"),
    )?;
    eprintln!("safepix train: plotted {plotted} online episodes");
    let table = crate::plots::iteration_table(&RunDir::at(run_dir).metrics())?;
    safepix_run_dir::durable::write_file(&RunDir::at(run_dir).iterations(), table.as_bytes())?;
    anyhow::ensure!(ls3.is_object(), "the learner reported no LS³ figures");
    let summary = serde_json::json!({
        "algo": "ls3",
        "env": cfg.env,
        "preset": cfg.preset,
        "seed": cfg.seed,
        "episodes_online": ls3["episodes_online"],
        "success_rate": ls3["success_rate"],
        "violation_rate": ls3["violation_rate"],
        "mean_return": ls3["mean_return"],
        "env_steps": ls3["env_steps"],
        "wall_clock_s": started.elapsed().as_secs_f64(),
        "iterations": cfg.iterations,
        "episodes_per_iteration": cfg.episodes_per_iteration,
        "deterministic": cfg.deterministic,
        "ablation": {
            "safe_set": cfg.planner.safe_set,
            "recursive_safe_set": cfg.pretrain.recursive_safe_set,
            "horizon": cfg.planner.horizon,
            "delta_s": cfg.planner.delta_s,
            "population": cfg.planner.population,
            "elites": cfg.planner.elites,
            "cem_iterations": cfg.planner.cem_iterations,
            "particles": cfg.planner.particles,
            "warm_start": cfg.planner.warm_start,
            "shared_particles": cfg.planner.shared_particles,
            "feasible_elites": cfg.planner.feasible_elites,
            "latent_noise": cfg.pretrain.latent_noise,
        },
        "offline": offline_report,
        "actor_restarts": restarts,
        "frames": frames,
        "resumes": resumes_so_far(run_dir),
        "learner": report,
    });
    write_json(&RunDir::at(run_dir).summary(), &summary).context("write summary.json")?;
    println!("{summary}");
    eprintln!(
        "safepix train: {} online episodes, success rate {}, violation rate {} → {}",
        summary["episodes_online"],
        summary["success_rate"],
        summary["violation_rate"],
        run_dir.display()
    );
    Ok(Ok(summary))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_offline_phase_is_reused_across_online_settings_only() {
        let done = PretrainConfig::new(safepix_learner::ls3::Preset::Cpu, 0, 3, 2, 0.3);
        let mut now = done.clone();
        now.online_steps[2] *= 2;
        now.value_on_successes = !now.value_on_successes;
        now.value_expectile = 0.9;
        assert!(same_offline_phase(&done, &now));
        now.paired_latents = !now.paired_latents;
        assert!(!same_offline_phase(&done, &now));
        let mut now = done.clone();
        now.steps[0] += 1;
        assert!(!same_offline_phase(&done, &now));
    }
}
