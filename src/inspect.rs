//! `safepix inspect`: what an LS³ run's networks say about the states of
//! stored episodes — the encoder's latent of each step's frames, then the
//! safe set, constraint, goal and value there, and optionally whether the
//! planner finds a feasible plan from it and, when not, what no plan met.
//! One JSON line per step on stdout, one per episode after its steps; or,
//! with `--state-probe`, one line saying how well the latent reads each
//! entry of the true state.

use safepix_run_dir::RunDir;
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
    /// whether the plan was feasible and which first action it chose, next
    /// to the action recorded there (slow: one whole CEM plan per step).
    #[arg(long)]
    pub plan: bool,
    /// Instead of the step lines: how much of each true-state entry the
    /// encoder's latent holds, as the held-out R² of a linear (ridge) probe
    /// and of a 10-nearest-neighbour one, fitted on the file's
    /// even-numbered episodes and scored on the odd ones; one JSON line, and
    /// a table on stderr.
    #[arg(long, conflicts_with_all = ["plan", "episode"])]
    pub state_probe: bool,
    /// Instead of the step lines: whether the dynamics ensemble moves the
    /// latent the way the recorded actions moved the world, 1 step and the
    /// planner's H steps ahead. From each held-out (odd-numbered) episode's
    /// latents it rolls the ensemble's mean forward under the recorded
    /// actions and under uniform random ones, decodes the predicted latents
    /// to the true state with maps fitted on the even-numbered episodes
    /// (ridge and 10-nearest-neighbour), and scores the predicted state
    /// change against the recorded one; one JSON line, a table on stderr.
    #[arg(long, conflicts_with_all = ["plan", "episode", "state_probe"])]
    pub dynamics_probe: bool,
}

/// The newest `policy-vN.bin` in `dir`.
fn newest_version(dir: &Path) -> anyhow::Result<u64> {
    let entries = std::fs::read_dir(dir).with_context(|| format!("read {}", dir.display()))?;
    entries
        .filter_map(|e| {
            let name = e.ok()?.file_name().into_string().ok()?;
            safepix_run_dir::policy_version(&name)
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
    let run = RunDir::at(&args.run_dir);
    let version = match args.version {
        Some(v) => v,
        None => match planned_by(&args.episodes)? {
            Some(v) if run.policy(v).exists() => v,
            _ => newest_version(&run.checkpoints())?,
        },
    };
    let ckpt = run.policy(version);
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
    let cem = cfg
        .planner
        .resolve(&cfg.pretrain)
        .cem(space.low.clone(), space.high.clone());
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
    if args.dynamics_probe {
        let labels = safepix_envs::state_labels(env)
            .with_context(|| format!("{env} has no labelled state to probe"))?;
        let probe = DynamicsProbe {
            horizon: cfg.planner.horizon.max(1),
            particles: cem.particles.max(1),
            seed: cfg.seed,
            low: space.low.clone(),
            high: space.high.clone(),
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
                "state": step.state,
                // The action taken from this step is on the next record.
                "action_recorded": ep.steps.get(t + 1).map(|s| s.action.clone()),
                // …and the δ_S relaxations its plan needed.
                "relaxations_recorded": ep.steps.get(t + 1).map(|s| s.relaxations),
            });
            if args.plan {
                let z = &seen.latents[t * nets.latent..(t + 1) * nets.latent];
                let p = plan_from(&model, z, last_plan.as_deref(), &cem, &mut rng);
                last_plan = (!p.random).then(|| p.sequence.clone());
                random_plans += u64::from(p.random);
                constraint_unmet += u64::from(p.random && !p.constraint_met);
                line["plan"] = if !p.random {
                    serde_json::json!({"feasible": true, "fallbacks": p.fallbacks, "delta_s": p.delta_s, "score": p.score, "action": p.action})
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

/// A probe splits a file's episodes into even (fitted) and odd (scored)
/// ones, so it needs two of them; `how` says what it does with each.
fn two_or_more(path: &Path, episodes: usize, how: &str) -> anyhow::Result<()> {
    anyhow::ensure!(
        episodes >= 2,
        "{} holds {episodes} episode(s); the probe {how}, so it needs two or more",
        path.display(),
    );
    Ok(())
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
        two_or_more(
            path,
            episodes.len(),
            "fits on even-numbered episodes and scores on odd ones",
        )?;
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

/// The dynamics probe's settings: how far ahead it rolls (besides one
/// step), and the action box its random actions are drawn from.
struct DynamicsProbe {
    horizon: usize,
    /// The planner's particles per candidate: the score noise is reported
    /// for a mean over this many.
    particles: usize,
    seed: u64,
    low: Vec<f32>,
    high: Vec<f32>,
}

/// The stream of the dynamics probe's random actions.
const DYNAMICS_PROBE_STREAM: u64 = 0x4459_4e50;

/// One look-ahead of the dynamics probe, over every held-out start t with
/// t + k within its episode: the states s_t and s_{t+k}, and the latents
/// μ_t, μ_{t+k} and the ensemble's predictions of z_{t+k} under the
/// recorded and under random actions (row-major, one row per start).
#[derive(Default)]
struct Lookahead {
    state_now: Vec<f64>,
    state_then: Vec<f64>,
    latent_now: Vec<f64>,
    latent_then: Vec<f64>,
    recorded: Vec<f64>,
    random: Vec<f64>,
    /// Per start, the planner's score of the recorded and of the random
    /// actions: V(ẑ_k) + Σ_{j ≤ k} P_goal(ẑ_j), no feasibility terms.
    score_recorded: Vec<f64>,
    score_random: Vec<f64>,
    /// Per start, the standard deviation of one particle's score of the
    /// recorded actions when the dynamics are sampled as the planner
    /// samples them (a random member per step, its Gaussian drawn).
    score_particle_std: Vec<f64>,
    /// The same for the difference of the recorded and the random actions'
    /// scores when both are rolled through the same draws.
    score_paired_std: Vec<f64>,
}

/// Adds the planner's score terms at look-ahead latents `z` (one row per
/// start) to `score`: the goal probability, and at the last step the value.
fn add_score(model: &PolicyModel, z: &[f32], last: bool, score: &mut [f64]) {
    let (value, goal) = model.value_and_goal(z, score.len());
    for (t, s) in score.iter_mut().enumerate() {
        *s += f64::from(goal[t]);
        if last {
            *s += f64::from(value[t]);
        }
    }
}

/// Per start, the standard deviation over [`SCORE_NOISE_DRAWS`] sampled
/// rollouts (a random member per step for all rows, as the planner draws
/// it, and a Gaussian per row) of one particle's score of the `recorded`
/// actions, and of the difference of its score and the `random` actions'
/// when both go through the same member and the same Gaussian draws.
/// `recorded[j]` holds look-ahead step j's action of every start.
fn sampled_score_noise(
    model: &PolicyModel,
    mu: &[f32],
    recorded: &[Vec<f32>],
    random: &[Vec<f32>],
    rng: &mut Rng,
) -> (Vec<f64>, Vec<f64>) {
    let latent = model.latent;
    let starts = mu.len() / latent;
    let draws = starts * SCORE_NOISE_DRAWS;
    // Row t·D + i is draw i of start t.
    let repeat = |v: &[f32], cols: usize| -> Vec<f32> {
        v.chunks(cols)
            .flat_map(|row| {
                std::iter::repeat_n(row, SCORE_NOISE_DRAWS)
                    .flatten()
                    .copied()
            })
            .collect()
    };
    let (mut z_rec, mut z_rand) = (repeat(mu, latent), repeat(mu, latent));
    let (mut s_rec, mut s_rand) = (vec![0.0; draws], vec![0.0; draws]);
    let k = recorded.len();
    for j in 0..k {
        let ad = recorded[j].len() / starts.max(1);
        let member = (rng.next_u64() % model.policy.dynamics.len().max(1) as u64) as usize;
        let eps: Vec<f32> = (0..draws * latent).map(|_| rng.normal() as f32).collect();
        z_rec = model.predict_sample(member, &z_rec, &repeat(&recorded[j], ad), &eps, draws);
        z_rand = model.predict_sample(member, &z_rand, &repeat(&random[j], ad), &eps, draws);
        add_score(model, &z_rec, j + 1 == k, &mut s_rec);
        add_score(model, &z_rand, j + 1 == k, &mut s_rand);
    }
    let std = |c: &[f64]| {
        let m = mean(c);
        (c.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / (c.len() - 1) as f64).sqrt()
    };
    let diff: Vec<f64> = s_rec.iter().zip(&s_rand).map(|(a, b)| a - b).collect();
    (
        s_rec.chunks(SCORE_NOISE_DRAWS).map(std).collect(),
        diff.chunks(SCORE_NOISE_DRAWS).map(std).collect(),
    )
}

/// Sampled rollouts per start for the score's particle noise.
const SCORE_NOISE_DRAWS: usize = 16;

impl DynamicsProbe {
    fn run(
        &self,
        model: &PolicyModel,
        episodes: &[safepix_learner::dataset::RecordedEpisode],
        stack: usize,
        labels: &[String],
        version: u64,
        path: &Path,
    ) -> anyhow::Result<serde_json::Value> {
        use crate::probe::{Rows, fit, knn_predict, r2};
        two_or_more(
            path,
            episodes.len(),
            "fits its state maps on even-numbered episodes and rolls the odd ones",
        )?;
        let (dim, latent, ad) = (labels.len(), model.latent, self.low.len());
        let mut rng = Rng::new(safepix_envs::rng::derive_seed(
            self.seed,
            &[DYNAMICS_PROBE_STREAM],
        ));
        let mut ks = vec![1, self.horizon];
        ks.dedup();
        let mut ahead: Vec<Lookahead> = ks.iter().map(|_| Lookahead::default()).collect();
        // The state maps' rows: the even-numbered episodes' μ_t and s_t.
        let (mut map_latents, mut map_states) = (vec![], vec![]);
        for (index, ep) in episodes.iter().enumerate() {
            for (t, step) in ep.steps.iter().enumerate() {
                anyhow::ensure!(
                    step.state.len() == dim && (t == 0 || step.action.len() == ad),
                    "{} episode {index} step {t}: a state of {} and an action of {} entries, not this task's {dim} and {ad}",
                    path.display(),
                    step.state.len(),
                    step.action.len()
                );
            }
            let mu = model.assess(&frame_stacks(ep, stack)).latents;
            let steps = ep.steps.len();
            if index % 2 == 0 {
                map_latents.extend(mu.iter().map(|&v| f64::from(v)));
                ep.steps
                    .iter()
                    .for_each(|s| map_states.extend_from_slice(&s.state));
                continue;
            }
            for (&k, look) in ks.iter().zip(&mut ahead) {
                let starts = steps.saturating_sub(k);
                if starts == 0 {
                    continue;
                }
                // Step t + j + 1's record carries the action of transition
                // t + j; per look-ahead step j, the recorded actions of every
                // start, and as many uniform random ones.
                let a_rec: Vec<Vec<f32>> = (0..k)
                    .map(|j| {
                        (0..starts)
                            .flat_map(|t| ep.steps[t + j + 1].action.iter().copied())
                            .collect()
                    })
                    .collect();
                let a_rand: Vec<Vec<f32>> = (0..k)
                    .map(|_| {
                        (0..starts * ad)
                            .map(|i| {
                                let c = i % ad;
                                rng.uniform_range(f64::from(self.low[c]), f64::from(self.high[c]))
                                    as f32
                            })
                            .collect()
                    })
                    .collect();
                let mut recorded = mu[..starts * latent].to_vec();
                let mut random = recorded.clone();
                let (mut score_rec, mut score_rand) = (vec![0.0; starts], vec![0.0; starts]);
                for j in 0..k {
                    recorded = model.predict_mean(&recorded, &a_rec[j], starts);
                    random = model.predict_mean(&random, &a_rand[j], starts);
                    add_score(model, &recorded, j + 1 == k, &mut score_rec);
                    add_score(model, &random, j + 1 == k, &mut score_rand);
                }
                look.score_recorded.extend(score_rec);
                look.score_random.extend(score_rand);
                let (alone, paired) =
                    sampled_score_noise(model, &mu[..starts * latent], &a_rec, &a_rand, &mut rng);
                look.score_particle_std.extend(alone);
                look.score_paired_std.extend(paired);
                for t in 0..starts {
                    look.state_now.extend_from_slice(&ep.steps[t].state);
                    look.state_then.extend_from_slice(&ep.steps[t + k].state);
                }
                let wide = |v: &[f32]| v.iter().map(|&x| f64::from(x)).collect::<Vec<f64>>();
                look.latent_now.extend(wide(&mu[..starts * latent]));
                look.latent_then
                    .extend(wide(&mu[k * latent..(k + starts) * latent]));
                look.recorded.extend(wide(&recorded));
                look.random.extend(wide(&random));
            }
        }
        let ridge = fit(
            &Rows::new(&map_latents, latent),
            &Rows::new(&map_states, dim),
            PROBE_LAMBDA,
        );
        // The two state maps: what is linear in the latent, and what is
        // there in any shape.
        let decode = |knn: bool, z: &[f64]| -> Vec<f64> {
            let z = Rows::new(z, latent);
            if knn {
                knn_predict(
                    &Rows::new(&map_latents, latent),
                    &Rows::new(&map_states, dim),
                    &z,
                    PROBE_NEIGHBOURS,
                )
            } else {
                ridge.predict(&z)
            }
        };
        let sq =
            |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum::<f64>();
        let mut report = vec![];
        eprintln!(
            "safepix inspect: dynamics probe of policy v{version} on {} (state maps fitted on {} episodes, rolled from {}; R² of the state change, 1 = the change exactly, 0 = no better than its mean)",
            path.display(),
            episodes.len().div_ceil(2),
            episodes.len() / 2,
        );
        for (&k, look) in ks.iter().zip(&ahead) {
            let n = look.state_now.len() / dim;
            if n == 0 {
                continue;
            }
            let change: Vec<f64> = look
                .state_then
                .iter()
                .zip(&look.state_now)
                .map(|(a, b)| a - b)
                .collect();
            // The latent's own change, and how much of it each prediction
            // leaves unexplained.
            let still = sq(&look.latent_then, &look.latent_now);
            let unexplained_rec = sq(&look.recorded, &look.latent_then);
            let unexplained_rand = sq(&look.random, &look.latent_then);
            let action_effect = sq(&look.recorded, &look.random);
            let mut decoded = serde_json::Map::new();
            let mut table: Vec<[Option<f64>; 3]> = vec![[None; 3]; dim * 2];
            for (di, name) in ["ridge", "knn"].into_iter().enumerate() {
                let knn = di == 1;
                let now = decode(knn, &look.latent_now);
                let delta = |then: &[f64]| -> Vec<f64> {
                    decode(knn, then)
                        .iter()
                        .zip(&now)
                        .map(|(a, b)| a - b)
                        .collect()
                };
                let y = Rows::new(&change, dim);
                let ceiling = r2(&y, &delta(&look.latent_then));
                let recorded = r2(&y, &delta(&look.recorded));
                let random = r2(&y, &delta(&look.random));
                for i in 0..dim {
                    table[i * 2 + di] = [ceiling[i], recorded[i], random[i]];
                }
                decoded.insert(
                    name.to_owned(),
                    serde_json::json!({
                        "r2_encoded_change": ceiling,
                        "r2_recorded_actions": recorded,
                        "r2_random_actions": random,
                    }),
                );
            }
            let change_std: Vec<f64> = (0..dim)
                .map(|i| {
                    let col: Vec<f64> = change.iter().skip(i).step_by(dim).copied().collect();
                    let m = mean(&col);
                    (col.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / n as f64).sqrt()
                })
                .collect();
            let frac = |x: f64| if still > 0.0 { x / still } else { f64::NAN };
            let gains: Vec<f64> = look
                .score_recorded
                .iter()
                .zip(&look.score_random)
                .map(|(r, q)| r - q)
                .collect();
            let gain = mean(&gains);
            let preferred = gains.iter().filter(|&&g| g > 0.0).count() as f64 / n as f64;
            // A candidate's score is a mean over the planner's particles.
            let candidate_noise = mean(&look.score_particle_std) / (self.particles as f64).sqrt();
            let paired_noise = mean(&look.score_paired_std) / (self.particles as f64).sqrt();
            eprintln!(
                "  {k} step(s) ahead, {n} starts: latent change left unexplained {:.3} with the recorded actions, {:.3} with random ones (1 = no better than standing still); the actions move the prediction by {:.3} of the latent's own change",
                frac(unexplained_rec),
                frac(unexplained_rand),
                frac(action_effect)
            );
            eprintln!(
                "    the planner's score (value + goal, no feasibility) of the recorded actions beats random ones' at {:.1} % of starts, by {gain:.3} on average; a candidate's score over {} particles is noisy by ±{candidate_noise:.3}, the difference of two candidates' by ±{paired_noise:.3} when they share the particles' draws",
                100.0 * preferred,
                self.particles
            );
            eprintln!(
                "    {:<18} {:>9}   {:>17} {:>17} {:>17}",
                "entry", "Δ std", "encoded rdg/kNN", "recorded rdg/kNN", "random rdg/kNN"
            );
            let show = |r: Option<f64>| r.map_or("const".to_owned(), |v| format!("{v:.2}"));
            for (i, label) in labels.iter().enumerate() {
                if change_std[i] < PROBE_TABLE_MIN_STD {
                    continue;
                }
                let (r, n) = (table[i * 2], table[i * 2 + 1]);
                let pair = |c: usize| format!("{}/{}", show(r[c]), show(n[c]));
                eprintln!(
                    "    {label:<18} {:>9.4}   {:>17} {:>17} {:>17}",
                    change_std[i],
                    pair(0),
                    pair(1),
                    pair(2)
                );
            }
            report.push(serde_json::json!({
                "steps_ahead": k,
                "starts": n,
                "latent_unexplained_recorded": frac(unexplained_rec),
                "latent_unexplained_random": frac(unexplained_rand),
                "latent_action_effect": frac(action_effect),
                "score_gain_recorded_over_random": gain,
                "score_recorded_preferred": preferred,
                "score_noise_per_candidate": candidate_noise,
                "score_difference_noise_shared_draws": paired_noise,
                "particles": self.particles,
                "state_change_std": change_std,
                "decoded": decoded,
            }));
        }
        Ok(serde_json::json!({
            "dynamics_probe": {
                "policy_version": version,
                "labels": labels,
                "episodes_fit": episodes.len().div_ceil(2),
                "episodes_rolled": episodes.len() / 2,
                "ensemble": model.policy.dynamics.len(),
                "lookahead": report,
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
