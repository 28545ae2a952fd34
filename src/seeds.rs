//! `safepix train --seeds A..B`: one run per seed into RUN_DIR/seed-S, then
//! the paper's table, mean ± standard error over seeds — LS³: of the success
//! and violation rates (each seed's rates over all its online episodes);
//! Safe SLAC: of the final evaluation's reward and cost returns (each seed's
//! mean over its last 5 evaluation rounds, as the paper) — in
//! RUN_DIR/seeds.md and RUN_DIR/seeds.json, and RUN_DIR/plots/seeds.png (the
//! seeds' mean curves with ± s.e. bands). The table is rewritten after
//! every seed, so a stopped sweep keeps what it finished; a seed whose run
//! directory holds a finished run of the same configuration is read again,
//! not re-run.

use safepix_run_dir::RunDir;
use std::path::{Path, PathBuf};

use anyhow::Context;
use serde::Serialize;

use crate::config::{RunConfig, SlacRunConfig};
use crate::plots::{EvalRound, mean_se, slac_eval_rounds};
use crate::train::{TrainArgs, resolve};
use safepix_run_dir::write_json;

#[derive(Debug, Clone, Serialize)]
struct Row {
    seed: u64,
    episodes_online: u64,
    success_rate: f64,
    violation_rate: f64,
    mean_return: f64,
    wall_clock_s: f64,
    /// Read from an earlier finished run rather than run now.
    reused: bool,
}

/// One algorithm's part of a sweep: its configuration, its finished runs,
/// one run, a seed's row of the table, and the table and plot.
trait Sweep {
    type Config: serde::Serialize + serde::de::DeserializeOwned;
    type Row;
    fn resolve(&self, args: &TrainArgs) -> anyhow::Result<Self::Config>;
    fn finished(&self, dir: &Path, cfg: &Self::Config)
    -> anyhow::Result<Option<serde_json::Value>>;
    fn run_one(
        &self,
        args: &TrainArgs,
        cfg: &Self::Config,
    ) -> anyhow::Result<Result<serde_json::Value, i32>>;
    fn row(
        &self,
        seed: u64,
        dir: &Path,
        summary: &serde_json::Value,
        reused: bool,
    ) -> anyhow::Result<Self::Row>;
    /// `seeds.md`, `seeds.json` and `plots/seeds.png` of the rows so far.
    fn write(
        &self,
        root: &Path,
        cfg: &Self::Config,
        rows: &[Self::Row],
        dirs: &[PathBuf],
    ) -> anyhow::Result<()>;
}

/// The sweep: each seed run (or read again when finished) into
/// `root/seed-S`, the table and plot rewritten after each, the table printed.
fn sweep<W: Sweep>(
    w: &W,
    args: &TrainArgs,
    seeds: &[u64],
    default_root: String,
) -> anyhow::Result<i32> {
    let root = args
        .base
        .run_dir
        .clone()
        .unwrap_or_else(|| PathBuf::from(default_root));
    std::fs::create_dir_all(&root).with_context(|| format!("create {}", root.display()))?;
    let (mut rows, mut dirs) = (Vec::new(), Vec::new());
    for &seed in seeds {
        let mut one = args.clone();
        one.seeds = None;
        one.base.seed = seed;
        let dir = root.join(format!("seed-{seed}"));
        one.base.run_dir = Some(dir.clone());
        // The VAE of the same seed of another sweep.
        one.base.vae_from = args
            .base
            .vae_from
            .as_ref()
            .map(|d| d.join(format!("seed-{seed}")));
        // The offline phase of the same seed of another sweep.
        one.offline_from = args
            .offline_from
            .as_ref()
            .map(|d| d.join(format!("seed-{seed}")));
        let cfg = w.resolve(&one)?;
        let (summary, reused) = match w.finished(&dir, &cfg)? {
            Some(s) => {
                eprintln!(
                    "safepix train: seed {seed}: {} holds a finished run of this configuration; reading it",
                    dir.display()
                );
                (s, true)
            }
            None => match w.run_one(&one, &cfg)? {
                Ok(s) => (s, false),
                Err(code) => return Ok(code),
            },
        };
        rows.push(w.row(seed, &dir, &summary, reused)?);
        dirs.push(dir);
        w.write(&root, &cfg, &rows, &dirs)?;
    }
    print_tables(&root)
}

/// `root/seeds.md` to stderr, `root/seeds.json` to stdout.
fn print_tables(root: &Path) -> anyhow::Result<i32> {
    let table = std::fs::read_to_string(root.join("seeds.md"))?;
    eprint!("{table}");
    let table: serde_json::Value = safepix_run_dir::read_json(&root.join("seeds.json"))?;
    println!("{table}");
    Ok(0)
}

/// `safepix seeds --run-dir D… --out OUT`: the table and plot of `train
/// --seeds` over finished runs from any directories — seeds of one
/// configuration run in different sweeps, at different times or on other
/// machines — into `OUT/seeds.md`, `OUT/seeds.json` and
/// `OUT/plots/seeds.png`. The runs must be of one configuration apart from
/// the seed, each seed once, each finished; nothing is run. With `keep`,
/// each run's record goes to `OUT/seed-S` first ([`keep_record`]) and the
/// table and plot are made from those copies.
pub fn gather(dirs: &[PathBuf], out: &Path, keep: bool) -> anyhow::Result<i32> {
    let first = dirs.first().context("name at least one --run-dir")?;
    let cfg: toml::Value = crate::config::read_run_config(first)?;
    match cfg.get("algo").and_then(toml::Value::as_str) {
        Some("safe-slac") => gather_with(&SlacSweep, dirs, out, keep),
        Some("ls3") => gather_with(&Ls3Sweep, dirs, out, keep),
        other => anyhow::bail!(
            "{}: config.toml names algo {other:?}, neither ls3 nor safe-slac",
            first.display()
        ),
    }
}

fn gather_with<W: Sweep>(w: &W, dirs: &[PathBuf], out: &Path, keep: bool) -> anyhow::Result<i32> {
    let mut first: Option<(W::Config, toml::Value, &Path)> = None;
    let (mut rows, mut seeds) = (Vec::new(), Vec::<(u64, &Path)>::new());
    for dir in dirs {
        let cfg: W::Config = crate::config::read_run_config(dir)?;
        let mut value = toml::Value::try_from(&cfg).context("config as TOML")?;
        let seed = without_seed(&mut value)
            .with_context(|| format!("{}: config.toml has no seed", dir.display()))?;
        if let Some(&(_, other)) = seeds.iter().find(|(s, _)| *s == seed) {
            anyhow::bail!(
                "seed {seed} twice: {} and {} (a seeds table takes each seed once)",
                other.display(),
                dir.display()
            );
        }
        if let Some((_, v0, d0)) = &first
            && let Some((key, a, b)) = first_difference(v0, &value, "")
        {
            anyhow::bail!(
                "{} and {} are runs of different configurations: `{key}` is {a} in one and {b} in the other \
                 (a seeds table gathers the seeds of one configuration)",
                d0.display(),
                dir.display()
            );
        }
        let summary = w.finished(dir, &cfg)?.with_context(|| {
            format!(
                "{} holds no finished run (no summary.json of its whole schedule): \
                 `safepix resume --run-dir {}` finishes it",
                dir.display(),
                dir.display()
            )
        })?;
        rows.push(w.row(seed, dir, &summary, true)?);
        seeds.push((seed, dir.as_path()));
        if first.is_none() {
            first = Some((cfg, value, dir.as_path()));
        }
    }
    let (cfg, ..) = first.context("name at least one --run-dir")?;
    std::fs::create_dir_all(out).with_context(|| format!("create {}", out.display()))?;
    let kept: Vec<PathBuf> = if keep {
        seeds
            .iter()
            .map(|&(seed, dir)| {
                let to = out.join(format!("seed-{seed}"));
                keep_record(dir, &to).map(|()| to)
            })
            .collect::<anyhow::Result<_>>()?
    } else {
        dirs.to_vec()
    };
    w.write(out, &cfg, &rows, &kept)?;
    eprintln!(
        "safepix seeds: {} finished run(s) → {}",
        rows.len(),
        out.join("seeds.md").display()
    );
    print_tables(out)
}

/// The files of a run directory a seeds table and its plot are read from:
/// the configuration (`config.json` before `config.toml`), the summary and
/// the algorithm's settings file; and, kept for a reader, an LS³ run's
/// table of its online iterations.
const RECORD_FILES: [&str; 6] = [
    safepix_run_dir::CONFIG,
    "config.json",
    safepix_run_dir::SUMMARY,
    safepix_run_dir::LS3_RUN,
    safepix_run_dir::SLAC_SCHEDULE,
    safepix_run_dir::ITERATIONS,
];

/// Copies the record of the finished run in `dir` into `to`: the
/// [`RECORD_FILES`] it has and its `metrics.jsonl` without the offline
/// phase's per-step loss lines (every line with a `kind`: the online
/// episodes, updates and evaluations), each written durably. `to` may be
/// `dir` itself (a kept record gathered again): nothing is copied then.
fn keep_record(dir: &Path, to: &Path) -> anyhow::Result<()> {
    let same = |a: &Path, b: &Path| {
        a.canonicalize()
            .is_ok_and(|a| b.canonicalize().is_ok_and(|b| a == b))
    };
    if same(dir, to) {
        return Ok(());
    }
    std::fs::create_dir_all(to).with_context(|| format!("create {}", to.display()))?;
    for name in RECORD_FILES {
        let from = dir.join(name);
        match std::fs::read(&from) {
            Ok(bytes) => safepix_run_dir::durable::write_file(&to.join(name), &bytes)?,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(e).with_context(|| format!("read {}", from.display())),
        }
    }
    let from = RunDir::at(dir).metrics();
    let text =
        std::fs::read_to_string(&from).with_context(|| format!("read {}", from.display()))?;
    let mut online = String::new();
    for (i, line) in text.lines().enumerate() {
        let v: serde_json::Value = serde_json::from_str(line)
            .with_context(|| format!("{} line {}: not JSON", from.display(), i + 1))?;
        if v.get("kind").is_some() {
            online.push_str(line);
            online.push('\n');
        }
    }
    safepix_run_dir::durable::write_file(&RunDir::at(to).metrics(), online.as_bytes())?;
    Ok(())
}

/// Takes the run's seed out of its configuration: the top-level `seed` and
/// the sections' copies of it (`pretrain.seed`, `slac.seed`, all set by
/// `--seed`).
fn without_seed(cfg: &mut toml::Value) -> Option<u64> {
    let table = cfg.as_table_mut()?;
    let seed = table.remove("seed")?;
    for section in table.iter_mut().filter_map(|(_, v)| v.as_table_mut()) {
        if section.get("seed") == Some(&seed) {
            section.remove("seed");
        }
    }
    seed.as_integer().map(|s| s as u64)
}

/// The first key (dotted) whose values differ between two configurations,
/// with both values; `None` when they are equal.
fn first_difference(
    a: &toml::Value,
    b: &toml::Value,
    at: &str,
) -> Option<(String, toml::Value, toml::Value)> {
    let key = |k: &str| {
        if at.is_empty() {
            k.to_owned()
        } else {
            format!("{at}.{k}")
        }
    };
    match (a, b) {
        (toml::Value::Table(ta), toml::Value::Table(tb)) => {
            let missing = || toml::Value::String("(absent)".into());
            ta.keys()
                .chain(tb.keys().filter(|k| !ta.contains_key(*k)))
                .find_map(|k| match (ta.get(k), tb.get(k)) {
                    (Some(x), Some(y)) => first_difference(x, y, &key(k)),
                    (x, y) => Some((
                        key(k),
                        x.cloned().unwrap_or_else(missing),
                        y.cloned().unwrap_or_else(missing),
                    )),
                })
        }
        _ => (a != b).then(|| (at.to_owned(), a.clone(), b.clone())),
    }
}

struct Ls3Sweep;

impl Sweep for Ls3Sweep {
    type Config = RunConfig;
    type Row = Row;

    fn resolve(&self, args: &TrainArgs) -> anyhow::Result<RunConfig> {
        resolve(args)
    }

    fn finished(&self, dir: &Path, cfg: &RunConfig) -> anyhow::Result<Option<serde_json::Value>> {
        finished(dir, cfg)
    }

    fn run_one(
        &self,
        args: &TrainArgs,
        cfg: &RunConfig,
    ) -> anyhow::Result<Result<serde_json::Value, i32>> {
        crate::train::continue_or_run(args, cfg)
    }

    fn row(
        &self,
        seed: u64,
        dir: &Path,
        summary: &serde_json::Value,
        reused: bool,
    ) -> anyhow::Result<Row> {
        let num = |k: &str| {
            summary[k]
                .as_f64()
                .with_context(|| format!("{}: summary.json lacks {k}", dir.display()))
        };
        Ok(Row {
            seed,
            episodes_online: num("episodes_online")? as u64,
            success_rate: num("success_rate")?,
            violation_rate: num("violation_rate")?,
            mean_return: num("mean_return")?,
            wall_clock_s: num("wall_clock_s")?,
            reused,
        })
    }

    fn write(
        &self,
        root: &Path,
        cfg: &RunConfig,
        rows: &[Row],
        dirs: &[PathBuf],
    ) -> anyhow::Result<()> {
        write_table(root, cfg, rows)?;
        crate::plots::seed_curves(dirs, &RunDir::at(root).plot("seeds.png"))?;
        Ok(())
    }
}

/// `safepix train --seeds A..B` (LS³).
pub fn run(args: &TrainArgs, seeds: &[u64]) -> anyhow::Result<i32> {
    let root = format!(
        "runs/ls3-{}-{}-seeds",
        args.base.env(),
        args.base.preset().name()
    );
    sweep(&Ls3Sweep, args, seeds, root)
}

/// `dir/summary.json`, if the run wrote one.
fn read_summary(dir: &Path) -> anyhow::Result<Option<serde_json::Value>> {
    let path = RunDir::at(dir).summary();
    if !path.exists() {
        return Ok(None);
    }
    Ok(Some(safepix_run_dir::read_json(&path)?))
}

/// The summary of a finished run in `dir` whose configuration is `cfg`.
fn finished(dir: &Path, cfg: &RunConfig) -> anyhow::Result<Option<serde_json::Value>> {
    let Some(summary) = read_summary(dir)? else {
        return Ok(None);
    };
    if summary.get("episodes_online").is_none() {
        return Ok(None); // an offline phase only
    }
    let same = if RunDir::at(dir).config().exists() {
        crate::config::holds_run_of(dir, cfg)
    } else {
        legacy_same(dir, &summary, cfg)
    };
    Ok(same.then_some(summary))
}

/// Runs from before config.toml: config.json's pretrain settings and the
/// summary's schedule and planner.
fn legacy_same(dir: &Path, summary: &serde_json::Value, cfg: &RunConfig) -> bool {
    let Ok(text) = std::fs::read_to_string(dir.join("config.json")) else {
        return false;
    };
    let Ok(config) = serde_json::from_str::<serde_json::Value>(&text) else {
        return false;
    };
    let pretrain =
        serde_json::from_value::<safepix_learner::ls3::PretrainConfig>(config["pretrain"].clone());
    let ablation = &summary["ablation"];
    let planner_default =
        |key: &str, want: f64| ablation[key].is_null() || ablation[key].as_f64() == Some(want);
    let env: Result<safepix_envs::EnvKind, _> = cfg.env.parse();
    let (horizon, delta_s) = match env {
        Ok(env) => safepix_actors::ls3_task_planning(env),
        Err(_) => return false,
    };
    pretrain.is_ok_and(|p| p == cfg.pretrain)
        && summary["algo"] == cfg.algo.as_str()
        && summary["env"] == cfg.env.as_str()
        && summary["preset"] == cfg.preset.as_str()
        && summary["seed"] == cfg.seed
        && summary["iterations"] == cfg.iterations
        && summary["episodes_per_iteration"] == cfg.episodes_per_iteration
        && ablation["safe_set"] == cfg.planner.safe_set
        && planner_default("horizon", cfg.planner.horizon as f64)
        && planner_default("delta_s", cfg.planner.delta_s)
        && (cfg.planner.horizon, cfg.planner.delta_s) == (horizon, delta_s)
        && presets_cem(cfg)
}

/// Whether `cfg` plans with its preset's CEM sizes, as every run from
/// before config.toml did.
fn presets_cem(cfg: &RunConfig) -> bool {
    let preset = cfg.pretrain.preset.cem(Vec::new(), Vec::new(), 1, 0.0);
    let p = &cfg.planner;
    [
        (p.population, preset.population),
        (p.elites, preset.elites),
        (p.cem_iterations, preset.iterations),
        (p.particles, preset.particles),
    ]
    .iter()
    .all(|&(given, want)| given.is_none_or(|g| g == want))
        && p.warm_start.is_none_or(|w| w == preset.warm_start)
        && p.shared_particles
            .is_none_or(|s| s == preset.shared_particles)
}

/// `root/seeds.md` and `root/seeds.json`.
fn write_tables(root: &Path, md: &str, json: &serde_json::Value) -> anyhow::Result<()> {
    std::fs::write(root.join("seeds.md"), md)
        .with_context(|| format!("write {}", root.join("seeds.md").display()))?;
    write_json(&root.join("seeds.json"), json)?;
    Ok(())
}

fn write_table(root: &Path, cfg: &RunConfig, rows: &[Row]) -> anyhow::Result<()> {
    let col = |f: fn(&Row) -> f64| mean_se(&rows.iter().map(f).collect::<Vec<_>>());
    let success = col(|r| r.success_rate);
    let violation = col(|r| r.violation_rate);
    let ret = col(|r| r.mean_return);
    let mut md = format!(
        "{} on {}, preset {}, U {} × K {}, {} seed(s)\n\n\
         | seed | online episodes | success rate | violation rate | mean return | wall clock (s) |\n\
         |---|---|---|---|---|---|\n",
        crate::plots::ls3_variant(cfg),
        cfg.env,
        cfg.preset,
        cfg.iterations,
        cfg.episodes_per_iteration,
        rows.len()
    );
    for r in rows {
        md += &format!(
            "| {} | {} | {:.3} | {:.3} | {:.1} | {:.0} |\n",
            r.seed,
            r.episodes_online,
            r.success_rate,
            r.violation_rate,
            r.mean_return,
            r.wall_clock_s
        );
    }
    md += &format!("| mean ± s.e. | | {success} | {violation} | {ret:.1} | |\n");
    write_tables(
        root,
        &md,
        &serde_json::json!({
            "algo": cfg.algo,
            "variant": crate::plots::ls3_variant(cfg),
            "env": cfg.env,
            "preset": cfg.preset,
            "iterations": cfg.iterations,
            "episodes_per_iteration": cfg.episodes_per_iteration,
            "seeds": rows,
            "success_rate": success,
            "violation_rate": violation,
            "mean_return": ret,
        }),
    )
}

/// Evaluation rounds averaged into a seed's final figures (the paper's 5).
pub const FINAL_ROUNDS: usize = 5;

#[derive(Debug, Clone, Serialize)]
struct SlacRow {
    seed: u64,
    env_steps: u64,
    eval_rounds: usize,
    /// Means over the last `FINAL_ROUNDS` evaluation rounds (fewer if the
    /// run had fewer).
    final_reward_return: f64,
    final_cost_return: f64,
    /// The last round's.
    last_reward_return: f64,
    last_cost_return: f64,
    lambda: f64,
    update_pairs: u64,
    wall_clock_s: f64,
    reused: bool,
}

struct SlacSweep;

impl Sweep for SlacSweep {
    type Config = SlacRunConfig;
    type Row = SlacRow;

    fn resolve(&self, args: &TrainArgs) -> anyhow::Result<SlacRunConfig> {
        crate::slac::resolve(args)
    }

    fn finished(
        &self,
        dir: &Path,
        cfg: &SlacRunConfig,
    ) -> anyhow::Result<Option<serde_json::Value>> {
        finished_slac(dir, cfg)
    }

    fn run_one(
        &self,
        args: &TrainArgs,
        cfg: &SlacRunConfig,
    ) -> anyhow::Result<Result<serde_json::Value, i32>> {
        crate::slac::continue_or_run(args, cfg)
    }

    fn row(
        &self,
        seed: u64,
        dir: &Path,
        summary: &serde_json::Value,
        reused: bool,
    ) -> anyhow::Result<SlacRow> {
        let rounds = slac_eval_rounds(dir)?;
        anyhow::ensure!(
            !rounds.is_empty(),
            "{}: the run has no evaluation round",
            dir.display()
        );
        let tail = &rounds[rounds.len().saturating_sub(FINAL_ROUNDS)..];
        let avg = |f: fn(&EvalRound) -> f64| tail.iter().map(f).sum::<f64>() / tail.len() as f64;
        let last = rounds[rounds.len() - 1];
        Ok(SlacRow {
            seed,
            env_steps: summary["env_steps"].as_u64().unwrap_or(0),
            eval_rounds: rounds.len(),
            final_reward_return: avg(|r| r.reward),
            final_cost_return: avg(|r| r.cost),
            last_reward_return: last.reward,
            last_cost_return: last.cost,
            lambda: summary["lambda"].as_f64().unwrap_or(f64::NAN),
            update_pairs: summary["updates"].as_u64().unwrap_or(0),
            wall_clock_s: summary["wall_clock_s"].as_f64().unwrap_or(f64::NAN),
            reused,
        })
    }

    fn write(
        &self,
        root: &Path,
        cfg: &SlacRunConfig,
        rows: &[SlacRow],
        dirs: &[PathBuf],
    ) -> anyhow::Result<()> {
        write_slac_table(root, cfg, rows)?;
        crate::plots::slac_seed_curves(
            dirs,
            &RunDir::at(root).plot("seeds.png"),
            cfg.slac.lagrange.budget,
        )?;
        Ok(())
    }
}

/// `safepix train --algo safe-slac --seeds A..B`.
pub fn run_slac(args: &TrainArgs, seeds: &[u64]) -> anyhow::Result<i32> {
    let cfg = crate::slac::resolve(args)?;
    let root = format!("runs/safe-slac-{}-{}-seeds", cfg.env, cfg.preset);
    sweep(&SlacSweep, args, seeds, root)
}

/// The summary of a finished Safe SLAC run in `dir` whose configuration is `cfg`.
fn finished_slac(dir: &Path, cfg: &SlacRunConfig) -> anyhow::Result<Option<serde_json::Value>> {
    let Some(summary) = read_summary(dir)? else {
        return Ok(None);
    };
    Ok(crate::config::holds_run_of(dir, cfg).then_some(summary))
}

fn write_slac_table(root: &Path, cfg: &SlacRunConfig, rows: &[SlacRow]) -> anyhow::Result<()> {
    let col = |f: fn(&SlacRow) -> f64| mean_se(&rows.iter().map(f).collect::<Vec<_>>());
    let reward = col(|r| r.final_reward_return);
    let cost = col(|r| r.final_cost_return);
    let lambda = col(|r| r.lambda);
    let mut md = format!(
        "Safe SLAC on {}, preset {}, {} env steps, cost budget {}, {} seed(s); \
         final = mean of the last {FINAL_ROUNDS} evaluation rounds\n\n\
         | seed | env steps | update pairs | eval rounds | final reward return | final cost return | last round reward / cost | λ | wall clock (s) |\n\
         |---|---|---|---|---|---|---|---|---|\n",
        cfg.env,
        cfg.preset,
        cfg.slac.env_steps,
        cfg.slac.lagrange.budget,
        rows.len()
    );
    for r in rows {
        md += &format!(
            "| {} | {} | {} | {} | {:.2} | {:.1} | {:.2} / {:.1} | {:.4} | {:.0} |\n",
            r.seed,
            r.env_steps,
            r.update_pairs,
            r.eval_rounds,
            r.final_reward_return,
            r.final_cost_return,
            r.last_reward_return,
            r.last_cost_return,
            r.lambda,
            r.wall_clock_s
        );
    }
    md += &format!("| mean ± s.e. | | | | {reward:.2} | {cost:.1} | | {lambda:.4} | |\n");
    write_tables(
        root,
        &md,
        &serde_json::json!({
            "algo": cfg.algo,
            "env": cfg.env,
            "preset": cfg.preset,
            "env_steps": cfg.slac.env_steps,
            "cost_budget": cfg.slac.lagrange.budget,
            "final_rounds": FINAL_ROUNDS,
            "seeds": rows,
            "final_reward_return": reward,
            "final_cost_return": cost,
            "lambda": lambda,
        }),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_and_standard_error_by_hand() {
        // mean 2; sample variance ((1)² + 0 + 1²) / 2 = 1; s.e. = 1 / √3.
        let m = mean_se(&[1.0, 2.0, 3.0]);
        assert_eq!(m.mean, 2.0);
        assert!((m.se.unwrap() - 1.0 / 3f64.sqrt()).abs() < 1e-12);
        assert_eq!(format!("{m}"), "2.000 ± 0.577");
        let one = mean_se(&[0.5]);
        assert_eq!((one.mean, one.se), (0.5, None));
        assert_eq!(mean_se(&[1.0, 1.0]).se, Some(0.0));
    }

    #[test]
    fn the_first_difference_names_its_dotted_key() {
        let a: toml::Value =
            toml::from_str("env = 'reacher'\n[planner]\nhorizon = 5\nsafe_set = true").unwrap();
        let mut b = a.clone();
        assert_eq!(first_difference(&a, &b, ""), None);
        b["planner"]["safe_set"] = toml::Value::Boolean(false);
        let (key, x, y) = first_difference(&a, &b, "").unwrap();
        assert_eq!(
            (key.as_str(), x, y),
            ("planner.safe_set", true.into(), false.into())
        );
        b["planner"].as_table_mut().unwrap().remove("safe_set");
        let (key, _, y) = first_difference(&a, &b, "").unwrap();
        assert_eq!(
            (key.as_str(), y.as_str()),
            ("planner.safe_set", Some("(absent)"))
        );
    }
}
