//! The resolved configuration of a training run.
//!
//! `safepix train` builds it from the flags and the preset, lays the
//! preset's embedded overlay (`configs/<preset>.toml`, for presets defined
//! as changes to another), then a `--config FILE` overlay, then every
//! `--set key=value`, checks it, and writes it to `RUN_DIR/config.toml`.
//! Overlays and `--set` name keys as dotted paths into this structure
//! (`iterations`, `planner.delta_s`, `pretrain.vae_lr`); an unknown key, a
//! value of the wrong type or one out of range is refused with the key, what
//! was expected and what was found.

use safepix_run_dir::RunDir;
use std::path::Path;

use anyhow::{Context, bail, ensure};
use safepix_learner::ls3::PretrainConfig;
use safepix_models::ls3::planning::Planning;
use safepix_models::slac::schedule::SlacSchedule;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

/// The `quick` preset: `safepix train` with no arguments.
pub const QUICK_OVERLAY: &str = include_str!("../configs/quick.toml");

/// Everything a `safepix train --algo ls3` run does, resolved.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    pub algo: String,
    pub env: String,
    pub preset: String,
    pub seed: u64,
    pub device: String,
    /// Actor processes.
    pub actors: usize,
    /// One actor in lockstep with the learner (K episodes per version, each
    /// seeded from its index): a killed and resumed run ends bit-identical to
    /// an uninterrupted one.
    #[serde(default)]
    pub deterministic: bool,
    /// U: online iterations.
    pub iterations: usize,
    /// K: counted episodes per iteration.
    pub episodes_per_iteration: u64,
    /// Stop the online phase at the first update after this many seconds;
    /// 0 = run all U iterations.
    #[serde(default)]
    pub time_limit_s: f64,
    pub planner: PlannerConfig,
    pub pretrain: PretrainConfig,
    /// How the offline datasets are collected (runs from before this table
    /// collected with the reference's settings).
    #[serde(default)]
    pub data: DataConfig,
}

/// How `train`/`pretrain` collect an LS³ task's missing datasets, and how
/// the online episodes run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataConfig {
    /// The teacher's action noise σ. The task's reference value (envs.md)
    /// is written out; a wider σ spreads the demonstrations, and so the
    /// states the safe set learns as safe, further from the teacher's line.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub teacher_noise: Option<f64>,
    /// Reaching the goal ends an episode, offline and online. `false` runs
    /// every episode to its horizon T with reward 0 inside the goal and the
    /// teachers acting on, as the authors' code does; a config without the
    /// key (runs before the fidelity pass) ends them at the goal.
    #[serde(default = "old_default_true")]
    pub goal_ends_episode: bool,
    /// Constraint data start at a random state (Navigation, Reacher).
    /// `false` starts them where the teacher's do, as the authors' Reacher
    /// wrapper does; a config without the key starts them at random.
    #[serde(default = "old_default_true")]
    pub constraint_random_start: bool,
}

fn old_default_true() -> bool {
    true
}

impl Default for DataConfig {
    /// What a run from before this table collected.
    fn default() -> Self {
        Self {
            teacher_noise: None,
            goal_ends_episode: true,
            constraint_random_start: true,
        }
    }
}

impl DataConfig {
    /// The tasks as these settings build them.
    pub fn env_options(&self) -> safepix_envs::EnvOptions {
        safepix_envs::EnvOptions {
            goal_ends_episode: self.goal_ends_episode,
            constraint_random_start: self.constraint_random_start,
        }
    }
}

/// What the actors' CEM planner is told beyond its preset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlannerConfig {
    /// `false` = LS³ (−SS): no terminal safe-set constraint.
    pub safe_set: bool,
    /// Planning horizon H.
    pub horizon: usize,
    /// Base δ_S of the adaptive safe-set threshold.
    pub delta_s: f64,
    /// CEM candidates per iteration. The preset's sizes are written out;
    /// a config without them (runs from before these keys) plans with the
    /// preset's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub population: Option<usize>,
    /// CEM elites refitted each iteration (at most `population`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub elites: Option<usize>,
    /// CEM iterations per action.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cem_iterations: Option<usize>,
    /// Latent rollouts per candidate.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub particles: Option<usize>,
    /// The fraction (0–1) of the first CEM iteration's candidates drawn
    /// around the previous step's plan shifted by one step; 0 = the spec's
    /// cold start every step.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub warm_start: Option<f64>,
    /// Every candidate's particles go through the same sampled futures
    /// (common random numbers), so candidates differ by their actions
    /// only; false = the reference's independent draws per candidate.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shared_particles: Option<bool>,
    /// The reference's CEM elites: refit to the feasible candidates only,
    /// relax δ_S at once when an iteration has none, and plan with the last
    /// iteration's best (`CemConfig::feasible_elites`). A config without the
    /// key (runs before the fidelity pass) refits to the top of all.
    #[serde(default = "old_feasible_elites")]
    pub feasible_elites: Option<bool>,
}

fn old_feasible_elites() -> Option<bool> {
    Some(false)
}

impl PlannerConfig {
    /// The planner the actors run (`ls3.json`, `inspect --plan`): the keys
    /// given, the preset's sizes where a config from before these keys has
    /// none, and the run's latent noise and value ensemble.
    pub fn resolve(&self, pretrain: &PretrainConfig) -> Planning {
        let preset = Planning::of_preset(pretrain.preset, self.horizon, self.delta_s);
        Planning {
            safe_set: self.safe_set,
            population: self.population.unwrap_or(preset.population),
            elites: self.elites.unwrap_or(preset.elites),
            cem_iterations: self.cem_iterations.unwrap_or(preset.cem_iterations),
            particles: self.particles.unwrap_or(preset.particles),
            warm_start: self.warm_start.unwrap_or(preset.warm_start),
            shared_particles: self.shared_particles.unwrap_or(preset.shared_particles),
            feasible_elites: self.feasible_elites.unwrap_or(preset.feasible_elites),
            latent_noise: pretrain.latent_noise,
            value_members: pretrain.value_ensemble,
            ..preset
        }
    }
}

/// Keys fixed by flags or by the task; an overlay may repeat them only with
/// the same value.
const FIXED: [(&str, &str); 9] = [
    ("algo", "--algo"),
    ("env", "--env"),
    ("preset", "--preset"),
    ("seed", "--seed"),
    ("device", "--device"),
    ("pretrain.preset", "--preset"),
    ("pretrain.seed", "--seed"),
    ("pretrain.stack", "the task's frame stack"),
    ("pretrain.action_dim", "the task's action space"),
];

/// A run configuration that `--config` overlays and `--set` change: a
/// TOML tree of dotted keys, checked after every change.
pub trait Settings: Serialize + DeserializeOwned + Sized {
    /// Keys fixed by flags or by the task, and who fixes them: an overlay may
    /// repeat them only with the same value.
    const FIXED: &'static [(&'static str, &'static str)];

    /// Ranges every run needs.
    fn validate(&self) -> anyhow::Result<()>;

    /// Applies a TOML overlay (`source` names it in errors).
    fn overlay(&self, text: &str, source: &str) -> anyhow::Result<Self> {
        let table: toml::Table =
            toml::from_str(text).with_context(|| format!("{source}: not valid TOML"))?;
        let mut sets = Vec::new();
        flatten(&table, "", &mut sets);
        self.apply(sets.iter().map(|(k, v)| (k.as_str(), v.clone())), source)
    }

    /// Applies `--set key=value` overrides; the value is TOML (`3`, `1e-3`,
    /// `true`, `[1, 2]`, `"text"`; a bare word is read as a string).
    fn set(&self, sets: &[String]) -> anyhow::Result<Self> {
        let mut parsed = Vec::new();
        for s in sets {
            let (key, raw) = s
                .split_once('=')
                .with_context(|| format!("--set {s}: expected key=value"))?;
            let value = match toml::from_str::<toml::Table>(&format!("v = {raw}")) {
                Ok(mut t) => t.remove("v").expect("parsed above"),
                Err(_) => toml::Value::String(raw.to_owned()),
            };
            parsed.push((key.trim().to_owned(), value));
        }
        self.apply(parsed.iter().map(|(k, v)| (k.as_str(), v.clone())), "--set")
    }

    fn apply<'a>(
        &self,
        sets: impl Iterator<Item = (&'a str, toml::Value)>,
        source: &str,
    ) -> anyhow::Result<Self> {
        let mut tree = toml::Value::try_from(self).context("config to TOML")?;
        for (key, value) in sets {
            let slot = lookup(&mut tree, key).with_context(|| {
                let mut keys = Vec::new();
                flatten(
                    toml::Value::try_from(self)
                        .ok()
                        .as_ref()
                        .and_then(toml::Value::as_table)
                        .expect("a config is a table"),
                    "",
                    &mut keys,
                );
                let keys: Vec<_> = keys.into_iter().map(|(k, _)| k).collect();
                format!(
                    "{source}: unknown key `{key}`; the keys are: {}",
                    keys.join(", ")
                )
            })?;
            if let Some((_, flag)) = Self::FIXED.iter().find(|(k, _)| *k == key) {
                ensure!(
                    *slot == value,
                    "{source}: `{key}` is {slot} here (set by {flag}), the overlay says {value}"
                );
                continue;
            }
            *slot = coerce(key, slot, value).with_context(|| source.to_owned())?;
        }
        let cfg: Self = tree
            .try_into()
            .map_err(|e: toml::de::Error| anyhow::anyhow!("{source}: {}", e.message()))?;
        cfg.validate().with_context(|| source.to_owned())?;
        Ok(cfg)
    }

    fn to_toml(&self) -> anyhow::Result<String> {
        toml::to_string_pretty(self).context("config to TOML")
    }

    fn write(&self, path: &Path) -> anyhow::Result<()> {
        let text = format!(
            "# The resolved configuration of this run (safepix {}).\n{}",
            env!("CARGO_PKG_VERSION"),
            self.to_toml()?
        );
        safepix_run_dir::durable::write_file(path, text.as_bytes())?;
        Ok(())
    }
}

impl Settings for RunConfig {
    const FIXED: &'static [(&'static str, &'static str)] = &FIXED;

    fn validate(&self) -> anyhow::Result<()> {
        let p = &self.pretrain;
        let positive: [(&str, usize); 8] = [
            ("actors", self.actors),
            ("iterations", self.iterations),
            (
                "episodes_per_iteration",
                self.episodes_per_iteration as usize,
            ),
            ("planner.horizon", self.planner.horizon),
            ("pretrain.vae_batch", p.vae_batch),
            ("pretrain.model_batch", p.model_batch),
            ("pretrain.stack", p.stack),
            ("pretrain.value_ensemble", p.value_ensemble),
        ];
        let cem = [
            ("planner.population", self.planner.population),
            ("planner.elites", self.planner.elites),
            ("planner.cem_iterations", self.planner.cem_iterations),
            ("planner.particles", self.planner.particles),
        ];
        let given = cem.into_iter().filter_map(|(k, v)| Some((k, v?)));
        for (key, v) in positive.into_iter().chain(given) {
            ensure!(v >= 1, "`{key}` must be at least 1, found {v}");
        }
        ensure!(
            p.latent_noise.is_finite() && p.latent_noise >= 0.0,
            "`pretrain.latent_noise` scales the encoder's σ: a number ≥ 0, found {}",
            p.latent_noise
        );
        ensure!(
            p.value_expectile > 0.0 && p.value_expectile < 1.0,
            "`pretrain.value_expectile` is the τ of the value's TD loss, above 0 and below 1 \
             (0.5: the spec's), found {}",
            p.value_expectile
        );
        if let Some(sigma) = self.data.teacher_noise {
            ensure!(
                sigma.is_finite() && sigma >= 0.0,
                "`data.teacher_noise` is the teacher's action noise σ: a number ≥ 0, found {sigma}"
            );
        }
        if let Some(w) = self.planner.warm_start {
            ensure!(
                (0.0..=1.0).contains(&w),
                "`planner.warm_start` is a fraction of the candidates, from 0 to 1, found {w}"
            );
        }
        if let (Some(e), Some(n)) = (self.planner.elites, self.planner.population) {
            ensure!(
                e <= n,
                "`planner.elites` ({e}) are chosen from `planner.population` ({n}) candidates: at most as many"
            );
        }
        ensure!(
            self.actors <= 64,
            "`actors` must be at most 64, found {}",
            self.actors
        );
        ensure!(
            !self.deterministic || self.actors == 1,
            "`deterministic` runs one actor, found actors = {}",
            self.actors
        );
        ensure!(
            self.time_limit_s.is_finite() && self.time_limit_s >= 0.0,
            "`time_limit_s` must be a number of seconds ≥ 0, found {}",
            self.time_limit_s
        );
        let unit: [(&str, f64); 2] = [
            ("planner.delta_s", self.planner.delta_s),
            ("pretrain.safe_set_gamma", p.safe_set_gamma),
        ];
        for (key, v) in unit {
            ensure!(
                v.is_finite() && (0.0..=1.0).contains(&v),
                "`{key}` must be in [0, 1], found {v}"
            );
        }
        ensure!(
            p.vae_lr.is_finite() && p.vae_lr > 0.0,
            "`pretrain.vae_lr` must be a positive number, found {}",
            p.vae_lr
        );
        ensure!(
            p.vae_target_loss.is_finite() && p.vae_target_loss >= 0.0,
            "`pretrain.vae_target_loss` must be a loss ≥ 0 (0 = none), found {}",
            p.vae_target_loss
        );
        ensure!(
            p.vae_target_loss == 0.0 || p.vae_max_steps == 0 || p.vae_max_steps >= p.vae_steps,
            "`pretrain.vae_max_steps` ({}) caps the VAE's steps past `pretrain.vae_steps` ({}): it cannot be fewer (0 = vae_steps)",
            p.vae_max_steps,
            p.vae_steps
        );
        Ok(())
    }
}

/// Everything a `safepix train --algo safe-slac` run does, resolved: the
/// run's identity and actors, and the schedule the learner and actors read
/// (`RUN_DIR/slac.json`; keys `slac.*`, see `models/src/slac/schedule.rs`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SlacRunConfig {
    pub algo: String,
    pub env: String,
    pub preset: String,
    pub seed: u64,
    pub device: String,
    /// Actor processes.
    pub actors: usize,
    pub slac: SlacSchedule,
}

const SLAC_FIXED: [(&str, &str); 9] = [
    ("algo", "--algo"),
    ("env", "--env"),
    ("preset", "--preset"),
    ("seed", "--seed"),
    ("device", "--device"),
    ("slac.seed", "--seed"),
    ("slac.action_repeat", "the task's action repeat"),
    ("slac.horizon", "the task's episode length"),
    ("slac.lagrange.horizon", "the task's episode length"),
];

impl Settings for SlacRunConfig {
    const FIXED: &'static [(&'static str, &'static str)] = &SLAC_FIXED;

    fn validate(&self) -> anyhow::Result<()> {
        ensure!(
            (1..=64).contains(&self.actors),
            "`actors` must be in 1..=64, found {}",
            self.actors
        );
        ensure!(
            !self.slac.deterministic || self.actors == 1,
            "`slac.deterministic` runs one actor, found actors = {}",
            self.actors
        );
        self.slac.validate()?;
        Ok(())
    }
}

/// `value` in the type of `slot`: integers widen to floats, nothing else changes type.
/// The run configuration `dir` holds (its `config.toml`), read as `T`
/// ([`RunConfig`], [`SlacRunConfig`] or a bare table); the error names the
/// directory or the file.
pub fn read_run_config<T: DeserializeOwned>(dir: &Path) -> anyhow::Result<T> {
    let path = RunDir::at(dir).config();
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("{} holds no run ({})", dir.display(), path.display()))?;
    toml::from_str(&text).with_context(|| format!("parse {}", path.display()))
}

/// Whether `dir` holds a run of exactly `cfg` (not when its `config.toml`
/// is missing, unreadable or another kind of run's).
pub fn holds_run_of<T: DeserializeOwned + PartialEq>(dir: &Path, cfg: &T) -> bool {
    read_run_config::<T>(dir).is_ok_and(|done| done == *cfg)
}

fn coerce(key: &str, slot: &toml::Value, value: toml::Value) -> anyhow::Result<toml::Value> {
    use toml::Value as V;
    Ok(match (slot, value) {
        (V::Table(_), _) => bail!("`{key}` is a table; set one of its keys"),
        (V::Float(_), V::Integer(i)) => V::Float(i as f64),
        // Every integer setting is a count or a seed.
        (V::Integer(_), V::Integer(i)) if i < 0 => bail!("`{key}` must be at least 0, found {i}"),
        (V::Array(old), V::Array(new)) => {
            ensure!(
                old.len() == new.len(),
                "`{key}` takes {} values, found {}",
                old.len(),
                new.len()
            );
            let items = old
                .iter()
                .zip(new)
                .map(|(o, n)| coerce(key, o, n))
                .collect::<anyhow::Result<_>>()?;
            V::Array(items)
        }
        (old, new) if std::mem::discriminant(old) == std::mem::discriminant(&new) => new,
        (old, new) => bail!(
            "`{key}` takes {} (like {old}), found {} {new}",
            old.type_str(),
            new.type_str()
        ),
    })
}

fn lookup<'a>(tree: &'a mut toml::Value, key: &str) -> Option<&'a mut toml::Value> {
    key.split('.')
        .try_fold(tree, |node, part| node.as_table_mut()?.get_mut(part))
}

/// Dotted keys of every leaf (arrays are leaves).
fn flatten(table: &toml::Table, prefix: &str, out: &mut Vec<(String, toml::Value)>) {
    for (k, v) in table {
        let key = if prefix.is_empty() {
            k.clone()
        } else {
            format!("{prefix}.{k}")
        };
        match v {
            toml::Value::Table(t) => flatten(t, &key, out),
            _ => out.push((key, v.clone())),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use safepix_learner::ls3::Preset;

    fn config() -> RunConfig {
        RunConfig {
            deterministic: false,
            time_limit_s: 0.0,
            algo: "ls3".into(),
            env: "navigation".into(),
            preset: "cpu".into(),
            seed: 0,
            device: "cpu".into(),
            actors: 2,
            iterations: 10,
            episodes_per_iteration: 10,
            planner: PlannerConfig {
                safe_set: true,
                horizon: 5,
                delta_s: 0.8,
                population: Some(200),
                elites: Some(20),
                cem_iterations: Some(3),
                particles: Some(5),
                warm_start: Some(0.0),
                shared_particles: Some(false),
                feasible_elites: Some(true),
            },
            pretrain: PretrainConfig::new(Preset::Cpu, 0, 1, 2, 0.3),
            data: DataConfig {
                teacher_noise: Some(1.2),
                goal_ends_episode: false,
                constraint_random_start: true,
            },
        }
    }

    fn set(keys: &[&str]) -> anyhow::Result<RunConfig> {
        config().set(&keys.iter().map(|s| s.to_string()).collect::<Vec<_>>())
    }

    #[test]
    fn set_changes_the_named_keys_only() {
        let c = set(&[
            "iterations=3",
            "planner.delta_s=0.5",
            "pretrain.vae_lr=1",
            "planner.safe_set=false",
        ])
        .unwrap();
        assert_eq!(c.iterations, 3);
        assert_eq!(c.planner.delta_s, 0.5);
        assert_eq!(c.pretrain.vae_lr, 1.0, "an integer widens to a float");
        assert!(!c.planner.safe_set);
        let mut expected = config();
        expected.iterations = 3;
        expected.planner.delta_s = 0.5;
        expected.pretrain.vae_lr = 1.0;
        expected.planner.safe_set = false;
        assert_eq!(c, expected);
    }

    #[test]
    fn the_cem_sizes_are_keys_and_an_older_config_without_them_keeps_the_presets() {
        let c = set(&[
            "planner.population=1000",
            "planner.elites=100",
            "planner.cem_iterations=5",
            "planner.particles=20",
            "planner.warm_start=0.5",
            "planner.shared_particles=true",
        ])
        .unwrap();
        let sizes = c.planner.resolve(&c.pretrain);
        assert_eq!(sizes.warm_start, 0.5);
        assert!(sizes.shared_particles);
        let e = format!("{:#}", set(&["pretrain.latent_noise=-1"]).unwrap_err());
        assert!(e.contains("`pretrain.latent_noise` scales"), "{e}");
        assert_eq!(
            set(&["pretrain.latent_noise=0.25"])
                .unwrap()
                .pretrain
                .latent_noise,
            0.25
        );
        let e = format!("{:#}", set(&["planner.warm_start=1.5"]).unwrap_err());
        assert!(
            e.contains("`planner.warm_start` is a fraction") && e.contains("1.5"),
            "{e}"
        );
        assert_eq!(
            (
                sizes.population,
                sizes.elites,
                sizes.cem_iterations,
                sizes.particles
            ),
            (1000, 100, 5, 20)
        );
        let e = format!("{:#}", set(&["planner.elites=300"]).unwrap_err());
        assert!(
            e.contains("`planner.elites` (300)") && e.contains("`planner.population` (200)"),
            "{e}"
        );
        let e = format!("{:#}", set(&["planner.particles=0"]).unwrap_err());
        assert!(
            e.contains("`planner.particles` must be at least 1, found 0"),
            "{e}"
        );
        // A config.toml written before the keys existed.
        let mut old = config();
        old.planner.population = None;
        old.planner.elites = None;
        old.planner.cem_iterations = None;
        old.planner.particles = None;
        old.planner.warm_start = None;
        old.planner.shared_particles = None;
        old.planner.feasible_elites = None;
        let text = old.to_toml().unwrap();
        assert!(!text.contains("population"), "{text}");
        let back: RunConfig = toml::from_str(&text).unwrap();
        let preset = Planning::of_preset(
            back.pretrain.preset,
            back.planner.horizon,
            back.planner.delta_s,
        );
        assert_eq!(
            back.planner.resolve(&back.pretrain),
            Planning {
                feasible_elites: false,
                latent_noise: back.pretrain.latent_noise,
                value_members: back.pretrain.value_ensemble,
                ..preset
            },
            "a config without the sizes plans with the preset's, and without `feasible_elites` as before the key"
        );
    }

    #[test]
    fn a_config_from_before_the_fidelity_keys_reproduces_the_old_behaviour() {
        let text = config().to_toml().unwrap();
        let new_keys = [
            "feasible_elites",
            "vae_crop_per_frame",
            "vae_clean_target",
            "vae_kl",
            "time_limit_terminal",
            "replay_capacity",
            "value_ensemble",
            "goal_ends_episode",
        ];
        for key in new_keys {
            assert!(
                text.contains(&format!("\n{key} = ")),
                "{key} is written: {text}"
            );
        }
        let old: String = text
            .lines()
            .filter(|l| !new_keys.iter().any(|k| l.starts_with(&format!("{k} = "))))
            .map(|l| format!("{l}\n"))
            .collect();
        let back: RunConfig = toml::from_str(&old).unwrap();
        let p = &back.pretrain;
        assert_eq!(back.planner.feasible_elites, Some(false));
        assert!(!p.vae_crop_per_frame && !p.vae_clean_target && !p.time_limit_terminal);
        assert_eq!(
            p.vae_kl,
            safepix_models::ls3::nets::KlReduction::SumOverLatent
        );
        assert_eq!((p.replay_capacity, p.value_ensemble), (0, 1));
        assert_eq!(back.data.env_options(), safepix_envs::EnvOptions::default());
        // The new defaults are the reference's.
        let now = config();
        assert_eq!(now.planner.feasible_elites, Some(true));
        let p = &now.pretrain;
        assert!(p.vae_crop_per_frame && p.vae_clean_target && p.time_limit_terminal);
        assert_eq!(
            p.vae_kl,
            safepix_models::ls3::nets::KlReduction::MeanOverEntries
        );
    }

    #[test]
    fn the_teacher_noise_is_a_key_and_an_older_config_without_it_collects_the_references() {
        let c = set(&["data.teacher_noise=0.012"]).unwrap();
        assert_eq!(c.data.teacher_noise, Some(0.012));
        let text = c.to_toml().unwrap();
        assert!(
            text.contains("[data]") && text.contains("teacher_noise = 0.012"),
            "{text}"
        );
        let e = format!("{:#}", set(&["data.teacher_noise=-0.1"]).unwrap_err());
        assert!(
            e.contains("`data.teacher_noise` is the teacher's action noise"),
            "{e}"
        );
        let e = format!("{:#}", set(&["data.teacher_noise=nan"]).unwrap_err());
        assert!(e.contains("`data.teacher_noise`"), "{e}");
        // A config.toml written before the table existed.
        let mut text = config().to_toml().unwrap();
        let at = text.find("[data]").expect("written out");
        text.truncate(at);
        let back: RunConfig = toml::from_str(&text).unwrap();
        assert_eq!(back.data, DataConfig::default());
    }

    /// A boolean `pretrain` key: `default` in a fresh config and in an
    /// older config.toml that lacks it, the other value through `--set`,
    /// written back out, and a non-boolean refused naming the key.
    fn a_boolean_pretrain_key(key: &str, default: bool, read: fn(&RunConfig) -> bool) {
        assert_eq!(read(&config()), default, "{key}'s default");
        let c = set(&[&format!("pretrain.{key}={}", !default)]).unwrap();
        assert_eq!(read(&c), !default, "{key} set");
        let text = c.to_toml().unwrap();
        assert!(text.contains(&format!("{key} = {}", !default)), "{text}");
        let older = config()
            .to_toml()
            .unwrap()
            .replace(&format!("{key} = {default}\n"), "");
        assert!(!older.contains(key), "{older}");
        let back: RunConfig = toml::from_str(&older).unwrap();
        assert_eq!(read(&back), default, "an older config without {key}");
        let e = format!("{:#}", set(&[&format!("pretrain.{key}=3")]).unwrap_err());
        assert!(e.contains(&format!("`pretrain.{key}`")), "{e}");
    }

    #[test]
    fn the_vae_augmentation_is_a_key_and_an_older_config_without_it_crops() {
        a_boolean_pretrain_key("vae_augment", true, |c| c.pretrain.vae_augment);
    }

    #[test]
    fn paired_latents_are_a_key_off_by_default_and_an_older_config_reads_them_off() {
        a_boolean_pretrain_key("paired_latents", false, |c| c.pretrain.paired_latents);
    }

    #[test]
    fn the_values_expectile_is_a_key_the_specs_loss_by_default_and_inside_0_1() {
        assert_eq!(config().pretrain.value_expectile, 0.5);
        let c = set(&["pretrain.value_expectile=0.9"]).unwrap();
        assert_eq!(c.pretrain.value_expectile, 0.9);
        assert!(c.to_toml().unwrap().contains("value_expectile = 0.9"));
        let older = config()
            .to_toml()
            .unwrap()
            .replace("value_expectile = 0.5\n", "");
        assert!(!older.contains("value_expectile"), "{older}");
        let back: RunConfig = toml::from_str(&older).unwrap();
        assert_eq!(back.pretrain.value_expectile, 0.5);
        for bad in ["1.0", "0", "-0.2", "nan"] {
            let e = format!(
                "{:#}",
                set(&[&format!("pretrain.value_expectile={bad}")]).unwrap_err()
            );
            assert!(
                e.contains("`pretrain.value_expectile` is the τ"),
                "{bad}: {e}"
            );
        }
    }

    #[test]
    fn the_values_data_is_a_key_every_on_policy_transition_by_default() {
        a_boolean_pretrain_key("value_on_successes", false, |c| {
            c.pretrain.value_on_successes
        });
    }

    #[test]
    fn set_refuses_unknown_keys_wrong_types_and_ranges() {
        let e = set(&["iterashuns=3"]).unwrap_err().to_string();
        assert!(
            e.contains("unknown key `iterashuns`") && e.contains("iterations"),
            "{e}"
        );
        let e = format!("{:#}", set(&["iterations=many"]).unwrap_err());
        assert!(e.contains("`iterations` takes integer"), "{e}");
        assert!(e.contains("found string \"many\""), "{e}");
        let e = format!("{:#}", set(&["planner.delta_s=1.5"]).unwrap_err());
        assert!(
            e.contains("`planner.delta_s` must be in [0, 1], found 1.5"),
            "{e}"
        );
        let e = format!("{:#}", set(&["iterations=0"]).unwrap_err());
        assert!(
            e.contains("`iterations` must be at least 1, found 0"),
            "{e}"
        );
        let e = format!("{:#}", set(&["pretrain.vae_lr=nan"]).unwrap_err());
        assert!(
            e.contains("`pretrain.vae_lr` must be a positive number"),
            "{e}"
        );
        let e = format!("{:#}", set(&["pretrain.vae_target_loss=-1"]).unwrap_err());
        assert!(
            e.contains("`pretrain.vae_target_loss` must be a loss ≥ 0"),
            "{e}"
        );
        let e = format!(
            "{:#}",
            set(&[
                "pretrain.vae_target_loss=0.001",
                "pretrain.vae_max_steps=10"
            ])
            .unwrap_err()
        );
        assert!(e.contains("`pretrain.vae_max_steps` (10) caps"), "{e}");
        let e = format!("{:#}", set(&["pretrain.steps=[1, 2]"]).unwrap_err());
        assert!(e.contains("takes 6 values, found 2"), "{e}");
        let e = format!("{:#}", set(&["planner=3"]).unwrap_err());
        assert!(e.contains("`planner` is a table"), "{e}");
        let e = format!("{:#}", set(&["iterations"]).unwrap_err());
        assert!(e.contains("expected key=value"), "{e}");
        let e = format!("{:#}", set(&["seed=4"]).unwrap_err());
        assert!(e.contains("set by --seed"), "{e}");
    }

    #[test]
    fn a_written_config_reads_back_as_an_overlay_that_changes_nothing() {
        let mut c = config();
        c.iterations = 7;
        let text = c.to_toml().unwrap();
        assert_eq!(config().overlay(&text, "file").unwrap(), c);
        let e = format!(
            "{:#}",
            config().overlay("env = \"reacher\"", "file").unwrap_err()
        );
        assert!(
            e.contains("`env` is \"navigation\" here (set by --env)"),
            "{e}"
        );
        let e = format!(
            "{:#}",
            config().overlay("iterations = ", "file").unwrap_err()
        );
        assert!(e.contains("file: not valid TOML"), "{e}");
    }

    /// An old run's config.toml (before issue 41's keys) reads as the
    /// behaviour that run had, and `--set` reaches the new keys.
    #[test]
    fn a_safe_slac_config_without_the_issue_41_keys_reads_as_before() {
        use safepix_models::slac::SlacPreset;
        let now = SlacRunConfig {
            algo: "safe-slac".into(),
            env: "point-goal1".into(),
            preset: "cpu".into(),
            seed: 0,
            device: "cpu".into(),
            actors: 2,
            slac: SlacSchedule::preset(SlacPreset::Cpu, 0, 500, 2),
        };
        let mut t = toml::Value::try_from(&now).unwrap();
        let slac = t["slac"].as_table_mut().unwrap();
        for k in safepix_models::slac::schedule::ISSUE_41_KEYS {
            assert!(slac.remove(k).is_some(), "{k}");
        }
        let lagrange = slac["lagrange"].as_table_mut().unwrap();
        for k in safepix_models::slac::schedule::ISSUE_41_LAGRANGE_KEYS {
            assert!(lagrange.remove(k).is_some(), "{k}");
        }
        let old: SlacRunConfig = toml::from_str(&toml::to_string(&t).unwrap()).unwrap();
        old.validate().unwrap();
        let s = &old.slac;
        assert!(!s.eval_stochastic && s.eval_deterministic && s.critic_loss_half);
        assert!(!s.safety_output_leaky && !s.decoder_output_leaky && !s.actor_after_critics);
        assert_eq!(s.adam_eps, 1e-5);
        let l = &s.lagrange;
        assert!(!l.scaled && l.during_warmup && !l.halve_with_lr && l.clip == 0.0);
        // The new keys take `--set`.
        let both = now
            .set(&[
                "slac.eval_deterministic=true".into(),
                "slac.lagrange.during_warmup=true".into(),
            ])
            .unwrap();
        assert!(both.slac.eval_stochastic && both.slac.eval_deterministic);
        assert!(both.slac.lagrange.during_warmup);
    }

    #[test]
    fn the_quick_preset_overlay_applies() {
        let quick = config().overlay(QUICK_OVERLAY, "quick").unwrap();
        assert!(quick.iterations < config().iterations);
        assert!(quick.pretrain.steps.iter().sum::<usize>() < config().pretrain.steps.iter().sum());
    }
}
