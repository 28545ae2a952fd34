//! `safepix inspect`: what an LS³ run's networks say about the states of
//! stored episodes — the encoder's latent of each step's frames, then the
//! safe set, constraint, goal and value there, and optionally whether the
//! planner finds a feasible plan from it and, when not, what no plan met.
//! One JSON line per step on stdout, one per episode after its steps; or,
//! with `--state-probe`, one line saying how well the latent reads each
//! entry of the true state.

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::Args;
use safepix_envs::rng::Rng;
use safepix_models::ls3::cem::{PolicyModel, plan_from};
use safepix_models::{ModelDevice, load_module};

use crate::config::RunConfig;

#[derive(Debug, Clone, Args)]
pub struct InspectArgs {
    /// An LS³ run directory: its config.toml names the networks and the
    /// planner, its checkpoints/ holds the policies.
    #[arg(long)]
    pub run_dir: PathBuf,
    /// The policy version to load (checkpoints/policy-vN.bin); default the
    /// one that planned the episodes of an online iteration file (its
    /// metadata's `policy_version`), else the newest.
    #[arg(long)]
    pub version: Option<u64>,
    /// Episodes to read: a dataset (data/*.mcap) or an online iteration
    /// (online/iteration-N.mcap).
    #[arg(long)]
    pub episodes: PathBuf,
    /// Only the episode at this index of the file.
    #[arg(long)]
    pub episode: Option<usize>,
    /// Also plan from every step's latent with the run's planner and say
    /// whether the plan was feasible (slow: one whole CEM plan per step).
    #[arg(long)]
    pub plan: bool,
    /// Instead of the step lines: how much of each true-state entry the
    /// encoder's latent holds, as the held-out R² of a linear (ridge) probe
    /// and of a 10-nearest-neighbour one, fitted on the file's
    /// even-numbered episodes and scored on the odd ones; one JSON line, and
    /// a table on stderr.
    #[arg(long, conflicts_with_all = ["plan", "episode"])]
    pub state_probe: bool,
}

/// The newest `policy-vN.bin` in `dir`.
fn newest_version(dir: &Path) -> anyhow::Result<u64> {
    let entries = std::fs::read_dir(dir).with_context(|| format!("read {}", dir.display()))?;
    entries
        .filter_map(|e| {
            let name = e.ok()?.file_name().into_string().ok()?;
            name.strip_prefix("policy-v")?
                .strip_suffix(".bin")?
                .parse::<u64>()
                .ok()
        })
        .max()
        .with_context(|| format!("{} holds no policy-vN.bin", dir.display()))
}

/// The policy version that planned the episodes of an LS³ online
/// iteration file (`online/iteration-N.mcap`); `None` for a dataset.
fn planned_by(episodes: &Path) -> anyhow::Result<Option<u64>> {
    let meta = safepix_learner::dataset::read_metadata(episodes)
        .with_context(|| format!("read {}", episodes.display()))?;
    if meta.get("algo").map(String::as_str) != Some("ls3") {
        return Ok(None);
    }
    Ok(meta.get("policy_version").and_then(|v| v.parse().ok()))
}

pub fn run(args: &InspectArgs) -> anyhow::Result<i32> {
    let cfg: RunConfig = crate::config::read_run_config(&args.run_dir)
        .context("`safepix inspect` reads an LS³ run directory")?;
    anyhow::ensure!(
        cfg.algo == "ls3",
        "{} is a {} run; inspect reads LS³ runs",
        args.run_dir.display(),
        cfg.algo
    );
    let env: safepix_envs::EnvKind = cfg.env.parse().map_err(|e| anyhow::anyhow!("{e}"))?;
    let ckpts = args.run_dir.join("checkpoints");
    let version = match args.version {
        Some(v) => v,
        None => match planned_by(&args.episodes)? {
            Some(v) if ckpts.join(format!("policy-v{v}.bin")).exists() => v,
            _ => newest_version(&ckpts)?,
        },
    };
    let ckpt = ckpts.join(format!("policy-v{version}.bin"));
    let bytes = std::fs::read(&ckpt).with_context(|| format!("read {}", ckpt.display()))?;
    let device = ModelDevice::flex();
    device.seed(cfg.seed);
    let nets = cfg.pretrain.nets();
    let policy = load_module(nets.policy(&device), &bytes, &device)
        .with_context(|| format!("load {}", ckpt.display()))?;
    let model = PolicyModel {
        policy,
        device: device.clone(),
        latent: nets.latent,
    };
    let space = safepix_envs::make_env(env, safepix_envs::PolicyKind::Teacher)
        .action_space()
        .clone();
    let acting = safepix_actors::Ls3Acting {
        use_safe_set: cfg.planner.safe_set,
        horizon: Some(cfg.planner.horizon),
        delta_s: Some(cfg.planner.delta_s),
        cem: cfg.planner.cem_sizes(),
        ..safepix_actors::Ls3Acting::new(cfg.pretrain.preset)
    };
    let cem = safepix_actors::ls3_planner(env, acting, space.low, space.high);
    let mut rng = Rng::new(cfg.seed);
    let episodes = safepix_learner::dataset::read_dataset(&args.episodes)
        .with_context(|| format!("read {}", args.episodes.display()))?;
    if let Some(i) = args.episode {
        anyhow::ensure!(
            i < episodes.len(),
            "{} holds {} episodes; --episode {i} is past them",
            args.episodes.display(),
            episodes.len()
        );
    }
    let stack = cfg.pretrain.stack.max(1);
    if args.state_probe {
        let labels = safepix_envs::state_labels(env)
            .with_context(|| format!("{env} has no labelled state to probe"))?;
        let probe = StateProbe {
            latent_noise: cfg.pretrain.latent_noise,
            seed: cfg.seed,
        };
        let line = probe.run(&model, &episodes, stack, &labels, version, &args.episodes)?;
        println!("{line}");
        return Ok(0);
    }
    let safe_floor = cem.delta_s * cem.fallback_factor.powi(cem.max_fallbacks as i32);
    for (index, ep) in episodes.iter().enumerate() {
        if args.episode.is_some_and(|i| i != index) {
            continue;
        }
        let seen = model.assess(&frame_stacks(ep, stack));
        let (mut below_floor, mut recorded_random) = (0u64, 0u64);
        let (mut random_plans, mut constraint_unmet) = (0u64, 0u64);
        // With a warm start, each plan starts from the one before it here.
        let mut last_plan: Option<Vec<f32>> = None;
        for (t, step) in ep.steps.iter().enumerate() {
            let safe = seen.safe[t];
            below_floor += u64::from(f64::from(safe) < safe_floor);
            let random = step.flags & safepix_shm_schemas::flags::RANDOM_ACTION != 0;
            recorded_random += u64::from(random);
            let mut line = serde_json::json!({
                "episode": index,
                "step": step.step,
                "safe_set": safe,
                "constraint": seen.constraint[t],
                "goal": seen.goal[t],
                "value": seen.value[t],
                "random_action": random,
                "success": step.success,
                "constraint_violated": step.constraint_violated,
            });
            if args.plan {
                let z = &seen.latents[t * nets.latent..(t + 1) * nets.latent];
                let p = plan_from(&model, z, last_plan.as_deref(), &cem, &mut rng);
                last_plan = (!p.random).then(|| p.sequence.clone());
                random_plans += u64::from(p.random);
                constraint_unmet += u64::from(p.random && !p.constraint_met);
                line["plan"] = if !p.random {
                    serde_json::json!({"feasible": true, "fallbacks": p.fallbacks, "delta_s": p.delta_s, "score": p.score})
                } else {
                    let unmet = if p.constraint_met {
                        "safe set"
                    } else {
                        "constraint"
                    };
                    serde_json::json!({"feasible": false, "unmet": unmet})
                };
            }
            println!("{line}");
        }
        let (spread, noise) = latent_spread_and_noise(&seen, nets.latent);
        let mut summary = serde_json::json!({
            "episode": index,
            "steps": ep.steps.len(),
            "policy_version": version,
            "random_actions_recorded": recorded_random,
            "mean_safe_set": seen.safe.iter().map(|&v| f64::from(v)).sum::<f64>() / seen.safe.len().max(1) as f64,
            "steps_safe_set_below_last_delta_s": below_floor,
            "last_delta_s": safe_floor,
            // How far the encoder's mean moves over the episode (per
            // dimension, the standard deviation over its steps, averaged)
            // against the spread of the latent samples the models train
            // on and the planner starts from (the encoder's σ, averaged).
            "latent_mean_spread": mean(&spread),
            "latent_sample_std": mean(&noise),
            "latent_dims_moving_more_than_their_noise": spread.iter().zip(&noise).filter(|(s, n)| s > n).count(),
        });
        if args.plan {
            summary["plans_random"] = random_plans.into();
            summary["plans_random_constraint_unmet"] = constraint_unmet.into();
        }
        println!("{summary}");
    }
    Ok(0)
}

/// The state probe's settings: the latent samples it also fits are the ones
/// the models train on, z = μ + `latent_noise`·σ·ε.
struct StateProbe {
    latent_noise: f64,
    seed: u64,
}

/// The stream of the probe's latent noise, apart from every other seed's.
const PROBE_STREAM: u64 = 0x5052_4f42;

/// Entries whose held-out spread is below this (in the state's units:
/// metres, radians, their rates) are left out of the stderr table: an R² of
/// a column that does not move says nothing.
const PROBE_TABLE_MIN_STD: f64 = 1e-3;

/// Neighbours of the k-NN probe (on the encoder's means).
const PROBE_NEIGHBOURS: usize = 10;

/// The ridge penalty per row (the latents' spread is of order 0.1–1, so
/// this barely shrinks a direction that carries anything).
const PROBE_LAMBDA: f64 = 1e-3;

/// The frames the planner sees at each step of `ep`: frames t−stack+1 … t,
/// the first repeated before the episode began.
fn frame_stacks(ep: &safepix_learner::dataset::RecordedEpisode, stack: usize) -> Vec<Vec<&[u8]>> {
    (0..ep.frames.len())
        .map(|t| {
            (0..stack)
                .map(|k| ep.frames[(t + k + 1).saturating_sub(stack)].as_slice())
                .collect()
        })
        .collect()
}

impl StateProbe {
    fn run(
        &self,
        model: &PolicyModel,
        episodes: &[safepix_learner::dataset::RecordedEpisode],
        stack: usize,
        labels: &[String],
        version: u64,
        path: &Path,
    ) -> anyhow::Result<serde_json::Value> {
        use crate::probe::{Rows, fit, knn_r2};
        anyhow::ensure!(
            episodes.len() >= 2,
            "{} holds {} episode(s); the state probe fits on even-numbered episodes and scores on odd ones, so it needs two or more",
            path.display(),
            episodes.len()
        );
        let dim = labels.len();
        let mut rng = Rng::new(safepix_envs::rng::derive_seed(self.seed, &[PROBE_STREAM]));
        // [fit, held out] × (latent means, latent samples, states).
        let mut sets: [(Vec<f64>, Vec<f64>, Vec<f64>); 2] = Default::default();
        let latent = model.latent;
        for (index, ep) in episodes.iter().enumerate() {
            let seen = model.assess(&frame_stacks(ep, stack));
            let set = &mut sets[index % 2];
            for (t, step) in ep.steps.iter().enumerate() {
                anyhow::ensure!(
                    step.state.len() == dim,
                    "{} episode {index} step {t}: a state of {} entries, not this task's {dim}",
                    path.display(),
                    step.state.len()
                );
                let row = t * latent..(t + 1) * latent;
                for (&mu, &sd) in seen.latents[row.clone()].iter().zip(&seen.latent_std[row]) {
                    set.0.push(f64::from(mu));
                    set.1
                        .push(f64::from(mu) + self.latent_noise * f64::from(sd) * rng.normal());
                }
                set.2.extend_from_slice(&step.state);
            }
        }
        let [fit_set, held] = &sets;
        let rows = |v| Rows::new(v, latent);
        let states = |v| Rows::new(v, dim);
        let r2_mean = fit(&rows(&fit_set.0), &states(&fit_set.2), PROBE_LAMBDA)
            .r2(&rows(&held.0), &states(&held.2));
        let r2_sample = fit(&rows(&fit_set.1), &states(&fit_set.2), PROBE_LAMBDA)
            .r2(&rows(&held.1), &states(&held.2));
        let r2_knn = knn_r2(
            &rows(&fit_set.0),
            &states(&fit_set.2),
            &rows(&held.0),
            &states(&held.2),
            PROBE_NEIGHBOURS,
        );
        let n_held = held.2.len() / dim;
        let entries: Vec<serde_json::Value> = (0..dim)
            .map(|i| {
                let column: Vec<f64> = held.2.iter().skip(i).step_by(dim).copied().collect();
                let m = mean(&column);
                let var =
                    column.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / n_held.max(1) as f64;
                serde_json::json!({
                    "index": i,
                    "label": labels[i],
                    "held_out_std": var.sqrt(),
                    "r2_mean": r2_mean[i],
                    "r2_sample": r2_sample[i],
                    "r2_knn": r2_knn[i],
                })
            })
            .collect();
        eprintln!(
            "safepix inspect: state probe of policy v{version} on {} ({} + {} episodes, {} + {n_held} steps; R² held out, 1 = read exactly, 0 = no better than the mean)",
            path.display(),
            episodes.len().div_ceil(2),
            episodes.len() / 2,
            fit_set.2.len() / dim,
        );
        eprintln!(
            "  {:<18} {:>10} {:>8} {:>8} {:>8}",
            "entry", "std", "R² μ", "R² z", "R² kNN"
        );
        let show = |r: Option<f64>| r.map_or("const".to_owned(), |v| format!("{v:.3}"));
        let mut still = 0;
        for (i, label) in labels.iter().enumerate() {
            let std = entries[i]["held_out_std"].as_f64().unwrap_or(0.0);
            if std < PROBE_TABLE_MIN_STD {
                still += 1;
                continue;
            }
            eprintln!(
                "  {label:<18} {std:>10.4} {:>8} {:>8} {:>8}",
                show(r2_mean[i]),
                show(r2_sample[i]),
                show(r2_knn[i]),
            );
        }
        if still > 0 {
            eprintln!(
                "  ({still} entries that barely move here, std < {PROBE_TABLE_MIN_STD}, are in the JSON line only)"
            );
        }
        Ok(serde_json::json!({
            "state_probe": {
                "policy_version": version,
                "episodes_fit": episodes.len().div_ceil(2),
                "episodes_held_out": episodes.len() / 2,
                "steps_fit": fit_set.2.len() / dim,
                "steps_held_out": n_held,
                "latent_noise": self.latent_noise,
                "ridge_lambda": PROBE_LAMBDA,
                "knn_k": PROBE_NEIGHBOURS,
                "entries": entries,
            }
        }))
    }
}

/// Per latent dimension: the standard deviation of the encoder's mean over
/// the assessed rows, and the mean of its σ.
fn latent_spread_and_noise(
    seen: &safepix_models::ls3::cem::Assessment,
    latent: usize,
) -> (Vec<f64>, Vec<f64>) {
    let rows = seen.latents.len() / latent.max(1);
    (0..latent)
        .map(|d| {
            let mu: Vec<f64> = (0..rows)
                .map(|r| f64::from(seen.latents[r * latent + d]))
                .collect();
            let sigma: Vec<f64> = (0..rows)
                .map(|r| f64::from(seen.latent_std[r * latent + d]))
                .collect();
            let m = mean(&mu);
            let var = mu.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / rows.max(1) as f64;
            (var.sqrt(), mean(&sigma))
        })
        .unzip()
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}
