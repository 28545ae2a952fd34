//! How an LS³ run's actors plan, resolved once: `safepix train` builds a
//! [`Planning`] from the run's `config.toml` and writes it into the run
//! directory's `ls3.json` (`safepix_run_dir::LS3_RUN`, beside Safe SLAC's `slac.json`; the
//! learner's `Ls3RunConfig` is the rest of the file), and every actor —
//! on this host or, through the run's announcement, on another — reads it
//! there. The actors' [`CemConfig`] and networks come from it alone.

use std::path::Path;

use safepix_run_dir::RunDir;
use serde::{Deserialize, Serialize};

use super::cem::CemConfig;
use super::nets::NetsConfig;
use super::preset::Preset;
use crate::ConfigError;

/// Every setting of an LS³ actor's planner, resolved (no "the preset's"
/// left open).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Planning {
    /// The networks' sizes (the layout of the published weights) and the
    /// planner's fixed constants (δ_C, the fallbacks).
    pub preset: Preset,
    /// `false` = LS³ (−SS): no terminal safe-set constraint.
    pub safe_set: bool,
    /// Planning horizon H.
    pub horizon: usize,
    /// Base δ_S of the adaptive safe-set threshold.
    pub delta_s: f64,
    /// CEM candidates per iteration.
    pub population: usize,
    /// CEM elites refitted each iteration.
    pub elites: usize,
    /// CEM iterations per action.
    pub cem_iterations: usize,
    /// Latent rollouts per candidate.
    pub particles: usize,
    /// The fraction of the first iteration drawn around the previous step's
    /// plan (`CemConfig::warm_start`).
    pub warm_start: f64,
    /// Common particle draws for every candidate (`CemConfig::shared_particles`).
    pub shared_particles: bool,
    /// Refit to the feasible candidates only (`CemConfig::feasible_elites`).
    pub feasible_elites: bool,
    /// z₀ = μ + latent_noise·σ·ε (the run's `pretrain.latent_noise`).
    pub latent_noise: f64,
    /// Value networks in the policy (the run's `pretrain.value_ensemble`).
    pub value_members: usize,
}

impl Planning {
    /// The preset's planner with horizon `horizon` and base δ_S `delta_s`
    /// (the task's, `ls3.md`): safe set on, z₀ sampled, one value network.
    pub fn of_preset(preset: Preset, horizon: usize, delta_s: f64) -> Self {
        let cem = preset.cem(Vec::new(), Vec::new(), horizon, delta_s);
        Self {
            preset,
            safe_set: cem.use_safe_set,
            horizon,
            delta_s,
            population: cem.population,
            elites: cem.elites,
            cem_iterations: cem.iterations,
            particles: cem.particles,
            warm_start: cem.warm_start,
            shared_particles: cem.shared_particles,
            feasible_elites: cem.feasible_elites,
            latent_noise: 1.0,
            value_members: 1,
        }
    }

    /// The CEM planner over the action box `low..high`.
    pub fn cem(&self, low: Vec<f32>, high: Vec<f32>) -> CemConfig {
        CemConfig {
            population: self.population,
            elites: self.elites,
            iterations: self.cem_iterations,
            particles: self.particles,
            warm_start: self.warm_start,
            shared_particles: self.shared_particles,
            feasible_elites: self.feasible_elites,
            use_safe_set: self.safe_set,
            ..self.preset.cem(low, high, self.horizon, self.delta_s)
        }
    }

    /// The policy's networks for observations of `stack` frames.
    pub fn nets(&self, stack: usize, action_dim: usize) -> NetsConfig {
        self.preset
            .nets(stack, action_dim)
            .with_value_members(self.value_members)
    }

    /// Refuses settings no planner can run with, naming the key.
    pub fn validate(&self) -> Result<(), String> {
        let positive = [
            ("horizon", self.horizon),
            ("population", self.population),
            ("elites", self.elites),
            ("cem_iterations", self.cem_iterations),
            ("particles", self.particles),
            ("value_members", self.value_members),
        ];
        for (key, v) in positive {
            if v == 0 {
                return Err(format!("`planner.{key}` must be at least 1, found 0"));
            }
        }
        if self.elites > self.population {
            return Err(format!(
                "`planner.elites` ({}) are chosen from `planner.population` ({}) candidates: at most as many",
                self.elites, self.population
            ));
        }
        if !(0.0..=1.0).contains(&self.warm_start) {
            return Err(format!(
                "`planner.warm_start` is a fraction from 0 to 1, found {}",
                self.warm_start
            ));
        }
        if !(0.0..=1.0).contains(&self.delta_s) {
            return Err(format!(
                "`planner.delta_s` must be in [0, 1], found {}",
                self.delta_s
            ));
        }
        if !(self.latent_noise.is_finite() && self.latent_noise >= 0.0) {
            return Err(format!(
                "`planner.latent_noise` must be a number ≥ 0, found {}",
                self.latent_noise
            ));
        }
        Ok(())
    }
}

/// How the actors of one launch pace their episodes against the learner's
/// versions (rewritten at each launch: a resumed run may have other hosts).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pacing {
    /// Deterministic mode (one actor, one slot): exactly K episodes with
    /// each version, then wait for the next. Episode e = (version − 1)·K + n
    /// has its env and planner (and burn's RNG) seeded from e alone, so a
    /// resumed run replays exactly what an uninterrupted one would.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lockstep: Option<u64>,
    /// Streaming mode (one slot): begin at most this many episodes with each
    /// version, then wait for the next (up to a minute, then go on, so an
    /// episode lost to a fault cannot stall the run). The supervisor gives
    /// each of N actors ⌈K / N⌉, counting the actors on other hosts.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub share: Option<u64>,
}

/// What an actor reads of `ls3.json` (the rest is the learner's).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
pub struct ActorPart {
    /// Absent from runs made before the planner moved into `ls3.json`:
    /// `safepix train` and `resume` write it before they start an actor.
    pub planner: Option<Planning>,
    #[serde(default)]
    pub pacing: Pacing,
}

impl ActorPart {
    /// `run_dir/ls3.json`'s planner and pacing, checked.
    pub fn load(run_dir: &Path) -> Result<(Planning, Pacing), ConfigError> {
        let path = RunDir::at(run_dir).ls3_run();
        let part: Self = ConfigError::read_json(&path)?;
        let planner = part.planner.ok_or_else(|| {
            ConfigError::Invalid(format!(
                "{} has no `planner`: it was written before the planner moved there; `safepix resume` writes it",
                path.display()
            ))
        })?;
        planner
            .validate()
            .map_err(|e| ConfigError::Invalid(format!("{}: {e}", path.display())))?;
        Ok((planner, part.pacing))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_presets_planner_is_the_presets_cem_and_the_settings_replace_it() {
        let paper = Planning::of_preset(Preset::Paper, 5, 0.8);
        let cem = paper.cem(vec![-1.0; 2], vec![1.0; 2]);
        assert_eq!(
            (cem.population, cem.particles, cem.iterations, cem.horizon),
            (1000, 20, 4, 5)
        );
        assert!(cem.feasible_elites && cem.use_safe_set);
        let sized = Planning {
            safe_set: false,
            population: 600,
            particles: 10,
            warm_start: 0.5,
            shared_particles: true,
            ..Planning::of_preset(Preset::Cpu, 3, 0.5)
        };
        let cem = sized.cem(vec![-1.0; 2], vec![1.0; 2]);
        assert_eq!(
            (cem.population, cem.elites, cem.iterations, cem.particles),
            (600, 20, 3, 10)
        );
        assert_eq!((cem.horizon, cem.delta_s, cem.warm_start), (3, 0.5, 0.5));
        assert!(cem.shared_particles && !cem.use_safe_set);
        assert_eq!(cem.delta_c, 0.2, "the preset's constants stay");
    }

    #[test]
    fn an_actor_reads_its_part_and_refuses_a_file_without_one() {
        let dir = std::env::temp_dir().join(format!("planning-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let planner = Planning::of_preset(Preset::Smoke, 5, 0.8);
        let text = serde_json::json!({
            "iterations": 3,
            "planner": planner,
            "pacing": {"share": 2},
        });
        std::fs::write(RunDir::at(&dir).ls3_run(), text.to_string()).unwrap();
        let (p, pacing) = ActorPart::load(&dir).unwrap();
        assert_eq!((p, pacing.share, pacing.lockstep), (planner, Some(2), None));
        std::fs::write(RunDir::at(&dir).ls3_run(), r#"{"iterations": 3}"#).unwrap();
        let e = ActorPart::load(&dir).unwrap_err().to_string();
        assert!(e.contains("has no `planner`"), "{e}");
        let bad = Planning {
            elites: 30,
            population: 20,
            ..planner
        };
        let text = serde_json::json!({ "planner": bad });
        std::fs::write(RunDir::at(&dir).ls3_run(), text.to_string()).unwrap();
        let e = ActorPart::load(&dir).unwrap_err().to_string();
        assert!(e.contains("`planner.elites` (30)"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
