//! A Safe SLAC run's schedule (`safe-slac.md`, "Schedule"): what
//! `safepix train --algo safe-slac` writes to `RUN_DIR/slac.json` and both
//! the learner and the actors read, so they agree on sizes, warm-up and
//! pacing.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::lagrange::LagrangeConfig;
use super::{SlacConfig, SlacPreset};
use crate::{ConfigError, ensure_valid};

/// Everything the learner's `safe-slac` mode and its actors need.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SlacSchedule {
    /// Network sizes: `smoke`, `cpu` or `paper` ([`SlacPreset`]).
    pub nets: String,
    pub seed: u64,
    /// Training env steps of the run (agent steps × action repeat).
    pub env_steps: u64,
    /// Env steps per agent step (the task's action repeat: 2 on Safety-Gym).
    pub action_repeat: u64,
    /// Agent steps per episode (T of the Lagrangian and the safety critic).
    pub horizon: usize,
    /// Env steps of uniform-random warm-up, spread across the actors.
    pub warmup_env_steps: u64,
    /// Latent-model updates after the warm-up, before any SAC update.
    pub warmup_updates: u64,
    /// Latent + SAC update pairs per training agent step collected after the warm-up.
    pub updates_per_step: f64,
    /// Weights are published every this many update pairs.
    pub publish_every: u64,
    /// How many versions' worth of data an actor may run ahead of the
    /// learner's updates before it waits for the next version (0 = never
    /// waits): keeps the update-to-data ratio without the learner ever
    /// blocking an actor's sends. See [`SlacSchedule::trained_steps_allowed`].
    pub pacing: f64,
    /// Evaluation every this many training env steps, and at the end.
    pub eval_every: u64,
    pub eval_episodes: u64,
    /// Every learning rate halves when the run passes this many env steps.
    pub lr_halve_at: u64,
    /// Windows the replay keeps, and frames per window.
    pub replay_windows: usize,
    pub window: usize,
    pub latent_batch: usize,
    pub sac_batch: usize,
    /// A checkpoint every this many update pairs (and at the end).
    pub checkpoint_every: u64,
    /// An update line in metrics.jsonl every this many update pairs.
    pub log_every: u64,
    /// End training after this many seconds of the learner, as if the env
    /// steps were in (the final evaluation and summary follow); 0 = no limit.
    #[serde(default)]
    pub time_limit_s: f64,
    /// One actor in lockstep with the learner: the learner takes a step into
    /// the replay only once the updates its earlier steps earned are done,
    /// the actor acts at trained step t with exactly version
    /// [`SlacSchedule::lockstep_version`], and every action's noise is seeded
    /// from (episode, step). A killed and resumed run then ends bit-identical
    /// to an uninterrupted one.
    #[serde(default)]
    pub deterministic: bool,
    pub lagrange: LagrangeConfig,
    // The keys below came with issue 41 (the reference's behaviour as the
    // preset default). A file without one reads as the behaviour before it,
    // so an older run's config.toml / slac.json resumes and repeats as it ran.
    /// Evaluation rounds act with a sample of π (the reference evaluates its
    /// stochastic policy). Missing: `false`.
    #[serde(default = "old_false")]
    pub eval_stochastic: bool,
    /// Evaluation rounds act with tanh(μ). With `eval_stochastic` as well,
    /// each round runs `eval_episodes` of each and its metrics line carries
    /// both (the deterministic ones as `deterministic_*`). Missing: `true`.
    #[serde(default = "old_true")]
    pub eval_deterministic: bool,
    /// The safety critic's output passes LeakyReLU(0.01) (the reference's).
    /// Missing: `false`.
    #[serde(default = "old_false")]
    pub safety_output_leaky: bool,
    /// The decoder's last ConvTranspose is followed by LeakyReLU(0.2) (the
    /// reference's). Missing: `false`.
    #[serde(default = "old_false")]
    pub decoder_output_leaky: bool,
    /// SAC's order: critics, then safety critic, then the actor's loss on
    /// the updated critics (the reference's). Missing: `false` (every loss
    /// from the critics before the step).
    #[serde(default = "old_false")]
    pub actor_after_critics: bool,
    /// The critics' squared errors carry a factor ½ (the reference's do
    /// not). Missing: `true`.
    #[serde(default = "old_true")]
    pub critic_loss_half: bool,
    /// Adam's ε on every network and α (the reference's, PyTorch's default,
    /// 1e-8). Missing: 1e-5 (burn's default).
    #[serde(default = "old_adam_eps")]
    pub adam_eps: f64,
}

fn old_false() -> bool {
    false
}

fn old_true() -> bool {
    true
}

fn old_adam_eps() -> f64 {
    1e-5
}

impl SlacSchedule {
    /// The preset's schedule for a task with `horizon` agent steps per
    /// episode and `action_repeat`.
    pub fn preset(preset: SlacPreset, seed: u64, horizon: usize, action_repeat: u64) -> Self {
        let lagrange = LagrangeConfig {
            horizon,
            ..LagrangeConfig::default()
        };
        let paper = Self {
            nets: preset.name().into(),
            seed,
            env_steps: 1_000_000,
            action_repeat,
            horizon,
            warmup_env_steps: 60_000,
            warmup_updates: 30_000,
            updates_per_step: 1.0,
            publish_every: 50,
            pacing: 2.0,
            eval_every: 25_000,
            eval_episodes: 10,
            lr_halve_at: 460_000,
            replay_windows: 200_000,
            window: 11,
            latent_batch: 32,
            sac_batch: 64,
            checkpoint_every: 10_000,
            log_every: 1_000,
            time_limit_s: 0.0,
            deterministic: false,
            lagrange,
            eval_stochastic: true,
            eval_deterministic: false,
            safety_output_leaky: true,
            decoder_output_leaky: true,
            actor_after_critics: true,
            critic_loss_half: false,
            adam_eps: 1e-8,
        };
        match preset {
            SlacPreset::Paper => paper,
            // λ's rate is the reference's 2e-4 (it was 2e-2 before issue 41,
            // so that λ visibly moved within a 100 k-step run; at 100× it
            // reached 5–12 within a few tenths of a run, λ·C outweighed Q and
            // the policy learned to stand still). It halves with the other
            // rates at `lr_halve_at`, as the reference's scheduler does.
            // Warm-up: the reference collects 30 k agent steps and then runs
            // 30 k latent updates, one per warm-up agent step; here 10 k env
            // steps = 5 k agent steps and 5 k updates, the same ratio.
            SlacPreset::Cpu => Self {
                env_steps: 100_000,
                warmup_env_steps: 10_000,
                warmup_updates: 5_000,
                updates_per_step: 0.1,
                publish_every: 10,
                eval_every: 25_000,
                eval_episodes: 10,
                lr_halve_at: 46_000,
                replay_windows: 50_000,
                window: 6,
                latent_batch: 16,
                sac_batch: 32,
                checkpoint_every: 1_000,
                log_every: 50,
                ..paper
            },
            SlacPreset::Smoke => Self {
                env_steps: 3_000,
                warmup_env_steps: 1_000,
                warmup_updates: 20,
                updates_per_step: 0.05,
                publish_every: 5,
                eval_every: 2_000,
                eval_episodes: 1,
                lr_halve_at: 2_000,
                replay_windows: 2_000,
                window: 4,
                latent_batch: 4,
                sac_batch: 4,
                checkpoint_every: 25,
                log_every: 5,
                ..paper
            },
        }
    }

    pub fn nets_preset(&self) -> Result<SlacPreset, ConfigError> {
        SlacPreset::parse(&self.nets).ok_or_else(|| {
            ConfigError::Invalid(format!(
                "`nets` must be smoke, cpu or paper, found {:?}",
                self.nets
            ))
        })
    }

    pub fn nets(&self, action_dim: usize) -> Result<SlacConfig, ConfigError> {
        Ok(self.nets_preset()?.config(action_dim))
    }

    /// Agent steps of warm-up each of `actors` actors takes.
    pub fn warmup_steps_per_actor(&self, actors: usize) -> u64 {
        let agent = self.warmup_env_steps.div_ceil(self.action_repeat.max(1));
        agent.div_ceil(actors.max(1) as u64)
    }

    /// Agent steps each of `actors` actors contributes per published
    /// version: the data `publish_every` update pairs consume.
    pub fn steps_per_version(&self, actors: usize) -> f64 {
        self.publish_every as f64 / (self.updates_per_step * actors.max(1) as f64)
    }

    /// How many trained-policy agent steps (version 2 on) an actor holding
    /// `version` may have taken in all before it waits for a newer one
    /// (`None`: never waits). Version 2 + k comes after k × `publish_every`
    /// update pairs, which consumed k × `steps_per_version` steps of each
    /// actor; `pacing` versions more is the lead an actor may run ahead by.
    pub fn trained_steps_allowed(&self, version: u64, actors: usize) -> Option<u64> {
        (self.pacing > 0.0 && self.updates_per_step > 0.0).then(|| {
            let k = version.saturating_sub(2) as f64;
            ((k + self.pacing) * self.steps_per_version(actors)).ceil() as u64
        })
    }

    /// Agent steps of the warm-up (all actors together).
    pub fn warmup_agent_steps(&self) -> u64 {
        self.warmup_env_steps.div_ceil(self.action_repeat.max(1))
    }

    /// Update pairs earned by `trained` agent steps after the warm-up.
    pub fn credit(&self, trained: u64) -> u64 {
        (trained as f64 * self.updates_per_step) as u64
    }

    /// Deterministic mode: the version the actor acts with at trained step
    /// `trained` (0-based): the newest the learner can have published from
    /// the steps before it.
    pub fn lockstep_version(&self, trained: u64) -> u64 {
        2 + self.credit(trained) / self.publish_every.max(1)
    }

    /// Ranges the schedule needs; names the key and the value found.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.nets_preset()?;
        let counts: [(&str, u64); 9] = [
            ("env_steps", self.env_steps),
            ("action_repeat", self.action_repeat),
            ("horizon", self.horizon as u64),
            ("publish_every", self.publish_every),
            ("eval_episodes", self.eval_episodes),
            ("eval_every", self.eval_every),
            ("latent_batch", self.latent_batch as u64),
            ("sac_batch", self.sac_batch as u64),
            ("replay_windows", self.replay_windows as u64),
        ];
        for (key, v) in counts {
            ensure_valid!(v >= 1, "`slac.{key}` must be at least 1, found {v}");
        }
        for (key, v) in [
            ("checkpoint_every", self.checkpoint_every),
            ("log_every", self.log_every),
        ] {
            ensure_valid!(v >= 1, "`slac.{key}` must be at least 1, found {v}");
        }
        ensure_valid!(
            self.window >= 2,
            "`slac.window` must be at least 2 frames, found {}",
            self.window
        );
        for (key, v) in [
            ("updates_per_step", self.updates_per_step),
            ("pacing", self.pacing),
            ("time_limit_s", self.time_limit_s),
        ] {
            ensure_valid!(
                v.is_finite() && v >= 0.0,
                "`slac.{key}` must be a number ≥ 0, found {v}"
            );
        }
        ensure_valid!(
            self.pacing == 0.0 || self.pacing >= 1.0,
            "`slac.pacing` must be 0 (off) or at least 1 (below 1 the actors would wait \
             for versions the learner has no data to train), found {}",
            self.pacing
        );
        let l = &self.lagrange;
        ensure_valid!(
            !self.deterministic || l.rule == super::lagrange::LagrangeRule::PerStep,
            "`slac.deterministic` needs `slac.lagrange.rule = \"per_step\"` (λ moves with each step the learner takes in), found {:?}",
            l.rule
        );
        ensure_valid!(
            l.lr.is_finite() && l.lr >= 0.0,
            "`slac.lagrange.lr` must be a number ≥ 0, found {}",
            l.lr
        );
        ensure_valid!(
            l.initial.is_finite() && l.initial > 0.0,
            "`slac.lagrange.initial` must be above 0, found {}",
            l.initial
        );
        ensure_valid!(
            l.budget.is_finite() && l.budget >= 0.0,
            "`slac.lagrange.budget` must be a number ≥ 0, found {}",
            l.budget
        );
        ensure_valid!(
            l.clip.is_finite() && l.clip >= 0.0,
            "`slac.lagrange.clip` must be a number ≥ 0 (0 = none), found {}",
            l.clip
        );
        ensure_valid!(
            self.eval_stochastic || self.eval_deterministic,
            "`slac.eval_stochastic` and `slac.eval_deterministic` are both false: an evaluation round would act with no policy"
        );
        ensure_valid!(
            self.adam_eps.is_finite() && self.adam_eps > 0.0,
            "`slac.adam_eps` must be a positive number, found {}",
            self.adam_eps
        );
        Ok(())
    }

    pub fn path(run_dir: &Path) -> PathBuf {
        safepix_run_dir::RunDir::at(run_dir).slac_schedule()
    }

    pub fn load(run_dir: &Path) -> Result<Self, ConfigError> {
        let s: Self = ConfigError::read_json(&Self::path(run_dir))?;
        s.validate()?;
        Ok(s)
    }
}

/// The schedule's keys the fidelity pass (issue 41) added: a `slac.json` or
/// `config.toml` without them reads the behaviour from before it.
pub const ISSUE_41_KEYS: [&str; 7] = [
    "eval_stochastic",
    "eval_deterministic",
    "safety_output_leaky",
    "decoder_output_leaky",
    "actor_after_critics",
    "critic_loss_half",
    "adam_eps",
];
/// The same for `lagrange`'s keys.
pub const ISSUE_41_LAGRANGE_KEYS: [&str; 4] = ["scaled", "clip", "during_warmup", "halve_with_lr"];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_are_valid_and_pacing_follows_the_ratio() {
        for p in [SlacPreset::Smoke, SlacPreset::Cpu, SlacPreset::Paper] {
            let s = SlacSchedule::preset(p, 0, 500, 2);
            s.validate().unwrap();
            assert_eq!(s.nets_preset().unwrap(), p);
        }
        let paper = SlacSchedule::preset(SlacPreset::Paper, 0, 500, 2);
        // 60k env steps = 30k agent steps, over 4 actors.
        assert_eq!(paper.warmup_steps_per_actor(4), 7_500);
        // 50 updates / (1 update per step × 4 actors) per version, and a
        // lead of 2 versions: the lead stays bounded however many versions.
        assert_eq!(paper.steps_per_version(4), 12.5);
        assert_eq!(paper.trained_steps_allowed(2, 4), Some(25));
        assert_eq!(paper.trained_steps_allowed(3, 4), Some(38));
        assert_eq!(paper.trained_steps_allowed(102, 4), Some(1_275));
        let no_pacing = SlacSchedule {
            pacing: 0.0,
            ..paper.clone()
        };
        assert_eq!(no_pacing.trained_steps_allowed(5, 4), None);
        let bad = SlacSchedule {
            window: 1,
            ..paper.clone()
        };
        assert!(
            bad.validate()
                .unwrap_err()
                .to_string()
                .contains("slac.window")
        );
        let bad = SlacSchedule {
            nets: "huge".into(),
            ..paper
        };
        assert!(bad.validate().unwrap_err().to_string().contains("huge"));
    }

    use super::{ISSUE_41_KEYS, ISSUE_41_LAGRANGE_KEYS};

    #[test]
    fn a_schedule_written_before_issue_41_reads_as_its_old_behaviour() {
        let now = SlacSchedule::preset(SlacPreset::Cpu, 0, 500, 2);
        let mut v = serde_json::to_value(&now).unwrap();
        for k in ISSUE_41_KEYS {
            assert!(
                v.as_object_mut().unwrap().remove(k).is_some(),
                "{k} is written"
            );
        }
        for k in ISSUE_41_LAGRANGE_KEYS {
            assert!(
                v["lagrange"].as_object_mut().unwrap().remove(k).is_some(),
                "{k} is written"
            );
        }
        let old: SlacSchedule = serde_json::from_value(v).unwrap();
        old.validate().unwrap();
        // Evaluation with tanh(μ) alone, no output activations, the critics'
        // ½, burn's ε, losses from the critics before the step.
        assert!(!old.eval_stochastic && old.eval_deterministic);
        assert!(!old.safety_output_leaky && !old.decoder_output_leaky);
        assert!(!old.actor_after_critics && old.critic_loss_half);
        assert_eq!(old.adam_eps, 1e-5);
        // λ: the plain step, no clip, moving in the warm-up, η never halved.
        assert_eq!(
            old.lagrange,
            LagrangeConfig {
                horizon: 500,
                ..LagrangeConfig::before_issue_41()
            }
        );
        // What the presets write now: the reference's.
        assert!(now.eval_stochastic && !now.eval_deterministic);
        assert!(now.safety_output_leaky && now.decoder_output_leaky);
        assert!(now.actor_after_critics && !now.critic_loss_half);
        assert_eq!(now.adam_eps, 1e-8);
        let l = &now.lagrange;
        assert!(l.scaled && !l.during_warmup && l.halve_with_lr && l.clip == 2000.0);
    }

    #[test]
    fn the_cpu_preset_runs_the_reference_lambda_rate_and_warm_up_ratio() {
        let cpu = SlacSchedule::preset(SlacPreset::Cpu, 0, 500, 2);
        let paper = SlacSchedule::preset(SlacPreset::Paper, 0, 500, 2);
        assert_eq!(cpu.lagrange, paper.lagrange);
        assert_eq!(cpu.lagrange.lr, 2e-4);
        assert_eq!(cpu.lagrange.initial, 0.02);
        // One latent update per warm-up agent step, as the reference's 30 k / 30 k.
        assert_eq!(paper.warmup_updates, paper.warmup_agent_steps());
        assert_eq!(cpu.warmup_updates, cpu.warmup_agent_steps());
        assert_eq!((cpu.eval_every, cpu.eval_episodes), (25_000, 10));
        let both = SlacSchedule {
            eval_stochastic: false,
            eval_deterministic: false,
            ..cpu
        };
        assert!(
            both.validate()
                .unwrap_err()
                .to_string()
                .contains("eval_stochastic")
        );
    }
}
