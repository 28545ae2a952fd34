//! Safe SLAC's Lagrange multiplier λ (`safe-slac.md`, "Lagrange multiplier"),
//! driven by the real costs the actors observe — never by the critic, never
//! by evaluation episodes (the caller feeds only training transitions).
//!
//! λ = softplus(λ_raw), so it never goes below 0. Three rules:
//! - [`LagrangeRule::PerStep`] (the default, the reference's): after every
//!   agent step with cost cₜ, λ_raw moves by η·g·(cₜ − d / T). Summed over
//!   an episode this is η·g·(episode cost − d): the paper's Eq. 11 spread
//!   over the episode. With [`LagrangeConfig::scaled`] (the default) g is
//!   the reference's factor σ(λ_raw)/softplus(λ_raw): its loss on λ_raw is
//!   softplus(λ_raw)/stopgrad(softplus(λ_raw))·(d/T − cₜ), whose gradient is
//!   that factor (≤ 1, ≈ 1/λ for large λ), under SGD; without it g = 1 (this
//!   project's rule before issue 41). The step on λ_raw divided by η is
//!   clipped to ±[`LagrangeConfig::clip`] (the reference clips the gradient
//!   norm at 50 × its gradient clip of 40). η = 2e-4 on λ_raw; near
//!   λ = 0.02, dλ/dλ_raw ≈ 0.02 and g ≈ 1, so a unit of excess cost moves λ
//!   by ≈ 4e-6.
//! - [`LagrangeRule::PerEpisode`]: at the end of each training episode,
//!   λ_raw ← λ_raw + η·(episode cost − d).
//! - [`LagrangeRule::Pid`] (Stooke et al. 2020): at the end of each episode
//!   with error e = episode cost − d, I ← max(0, I + k_i·e),
//!   λ = max(0, k_p·e + I + k_d·max(0, cost − previous cost)); λ itself, not
//!   λ_raw, is the controller's output (λ_raw is kept as softplus⁻¹(λ) for the
//!   checkpoint's sake).
//!
//! Everything the rule needs lives in [`Lagrange`], which serialises for
//! checkpoints.

use serde::{Deserialize, Serialize};

/// How λ follows the costs (`per_step`, `per_episode`, `pid` in a config).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LagrangeRule {
    PerStep,
    PerEpisode,
    Pid,
}

/// Gains of the PID rule (used only by [`LagrangeRule::Pid`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PidGains {
    pub kp: f64,
    pub ki: f64,
    pub kd: f64,
}

impl Default for PidGains {
    /// A starting point, not a tuned figure: λ ≈ 0.05 per unit of excess
    /// episode cost at once, plus 0.005 per unit accumulated.
    fn default() -> Self {
        Self {
            kp: 0.05,
            ki: 0.005,
            kd: 0.0,
        }
    }
}

/// Settings of the multiplier.
///
/// The keys added by issue 41 (`scaled`, `clip`, `during_warmup`,
/// `halve_with_lr`) read, when a file lacks them, as the behaviour before
/// it, so an older run's `config.toml` / `slac.json` / checkpoint does what
/// it did; [`LagrangeConfig::default`] (what presets write) is the
/// reference's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LagrangeConfig {
    pub rule: LagrangeRule,
    /// η on λ_raw.
    pub lr: f64,
    /// Cost budget d per episode.
    pub budget: f64,
    /// Agent steps per episode T (the per-step rule's d / T).
    pub horizon: usize,
    pub initial: f64,
    pub pid: PidGains,
    /// The reference's gradient form: λ_raw's step is multiplied by
    /// σ(λ_raw)/softplus(λ_raw) (per-step and per-episode rules). Missing
    /// from a file: `false` (the plain η·error step of earlier runs).
    #[serde(default = "old_scaled")]
    pub scaled: bool,
    /// Bound on |Δλ_raw / η| per update (the reference's gradient-norm clip
    /// on its scalar λ_raw: 50 × 40 = 2000); 0 = none. Missing: 0.
    #[serde(default = "old_clip")]
    pub clip: f64,
    /// Whether λ moves during the random warm-up's steps. The reference
    /// updates λ only in its main loop, after the warm-up: `false`.
    /// Missing: `true` (earlier runs moved it from the first step).
    #[serde(default = "old_during_warmup")]
    pub during_warmup: bool,
    /// Whether η halves with the other learning rates at `slac.lr_halve_at`
    /// (the reference's scheduler on λ halves with the rest). Missing: `false`.
    #[serde(default = "old_halve_with_lr")]
    pub halve_with_lr: bool,
}

fn old_scaled() -> bool {
    false
}

fn old_clip() -> f64 {
    0.0
}

fn old_during_warmup() -> bool {
    true
}

fn old_halve_with_lr() -> bool {
    false
}

/// The reference's gradient clip (40) times its factor for λ (50).
pub const REFERENCE_CLIP: f64 = 50.0 * 40.0;

impl Default for LagrangeConfig {
    /// The reference's: per step with its gradient form and clip, η = 2e-4
    /// halving with the other rates, d = 25, T = 500, λ₀ = 0.02, frozen
    /// during the warm-up.
    fn default() -> Self {
        Self {
            rule: LagrangeRule::PerStep,
            lr: 2e-4,
            budget: 25.0,
            horizon: 500,
            initial: 0.02,
            pid: PidGains::default(),
            scaled: true,
            clip: REFERENCE_CLIP,
            during_warmup: false,
            halve_with_lr: true,
        }
    }
}

impl LagrangeConfig {
    /// The settings of runs before issue 41 (what a file without its keys reads as).
    pub fn before_issue_41() -> Self {
        Self {
            scaled: old_scaled(),
            clip: old_clip(),
            during_warmup: old_during_warmup(),
            halve_with_lr: old_halve_with_lr(),
            ..Self::default()
        }
    }
}

/// λ and its controller state. The state's floats serialise as their bits,
/// so a checkpoint restores them exactly (decimal JSON may be off by an ulp).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Lagrange {
    pub config: LagrangeConfig,
    #[serde(with = "bits")]
    raw: f64,
    /// PID: the integral term and the previous episode's cost.
    #[serde(with = "bits")]
    integral: f64,
    previous_cost: Option<u64>,
    /// PID: λ as the controller last set it.
    #[serde(with = "bits")]
    pid_lambda: f64,
    /// η was halved with the other learning rates ([`Lagrange::halve_lr_once`]).
    #[serde(default)]
    lr_halved: bool,
}

mod bits {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_u64(v.to_bits())
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        u64::deserialize(d).map(f64::from_bits)
    }
}

pub fn softplus(x: f64) -> f64 {
    if x > 30.0 { x } else { x.exp().ln_1p() }
}

pub fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// softplus⁻¹(y) for y > 0.
pub fn softplus_inv(y: f64) -> f64 {
    if y > 30.0 { y } else { y.exp_m1().ln() }
}

impl Lagrange {
    pub fn new(config: LagrangeConfig) -> Self {
        assert!(config.initial > 0.0, "λ starts above 0");
        Self {
            raw: softplus_inv(config.initial),
            integral: 0.0,
            previous_cost: None,
            pid_lambda: config.initial,
            lr_halved: false,
            config,
        }
    }

    /// The current λ (≥ 0).
    pub fn lambda(&self) -> f64 {
        match self.config.rule {
            LagrangeRule::Pid => self.pid_lambda,
            _ => softplus(self.raw),
        }
    }

    /// The step on λ_raw for a constraint error `error` (cost − budget):
    /// η·g·error, g = σ(λ_raw)/softplus(λ_raw) when `scaled`, else 1, with
    /// g·error clipped to ±`clip` (0: no clip).
    pub fn raw_step(&self, error: f64) -> f64 {
        let c = &self.config;
        let gradient = if c.scaled {
            sigmoid(self.raw) / softplus(self.raw) * error
        } else {
            error
        };
        let gradient = if c.clip > 0.0 {
            gradient.clamp(-c.clip, c.clip)
        } else {
            gradient
        };
        c.lr * gradient
    }

    /// One training agent step with real cost `cost`.
    pub fn on_step(&mut self, cost: f64) {
        if self.config.rule == LagrangeRule::PerStep {
            let target = self.config.budget / self.config.horizon as f64;
            self.raw += self.raw_step(cost - target);
        }
    }

    /// Multiplies η by `factor`; kept in the state, so a checkpoint carries
    /// the scaled rate.
    pub fn scale_lr(&mut self, factor: f64) {
        self.config.lr *= factor;
    }

    /// Halves η the first time it is called (the halving of every learning
    /// rate at `slac.lr_halve_at`); later calls change nothing.
    pub fn halve_lr_once(&mut self) {
        if !self.lr_halved {
            self.lr_halved = true;
            self.scale_lr(0.5);
        }
    }

    /// The end of a training episode with total real cost `cost`.
    pub fn on_episode(&mut self, cost: f64) {
        let error = cost - self.config.budget;
        match self.config.rule {
            LagrangeRule::PerStep => {}
            LagrangeRule::PerEpisode => self.raw += self.raw_step(error),
            LagrangeRule::Pid => {
                let PidGains { kp, ki, kd } = self.config.pid;
                self.integral = (self.integral + ki * error).max(0.0);
                let rise = self
                    .previous_cost
                    .map_or(0.0, |p| (cost - f64::from_bits(p)).max(0.0));
                self.previous_cost = Some(cost.to_bits());
                self.pid_lambda = (kp * error + self.integral + kd * rise).max(0.0);
                self.raw = softplus_inv(self.pid_lambda.max(1e-12));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(rule: LagrangeRule, cost_per_step: f64, episodes: usize) -> Vec<f64> {
        let mut l = Lagrange::new(LagrangeConfig {
            rule,
            lr: 1e-2,
            pid: PidGains {
                kp: 0.01,
                ki: 0.005,
                kd: 0.0,
            },
            ..LagrangeConfig::default()
        });
        let mut out = vec![l.lambda()];
        for _ in 0..episodes {
            for _ in 0..500 {
                l.on_step(cost_per_step);
            }
            l.on_episode(cost_per_step * 500.0);
            out.push(l.lambda());
        }
        out
    }

    #[test]
    fn lambda_starts_at_its_initial_value() {
        let l = Lagrange::new(LagrangeConfig::default());
        assert!((l.lambda() - 0.02).abs() < 1e-12);
        assert!((softplus(softplus_inv(0.7)) - 0.7).abs() < 1e-12);
    }

    #[test]
    fn the_per_step_rule_is_the_paper_rule_spread_over_the_episode() {
        // 500 steps of cost 0.1 = episode cost 50 against d = 25: λ_raw moves
        // by η·25 (the unscaled rule of earlier runs).
        let mut l = Lagrange::new(LagrangeConfig::before_issue_41());
        let raw0 = softplus_inv(0.02);
        for _ in 0..500 {
            l.on_step(0.1);
        }
        let expected = softplus(raw0 + 2e-4 * 25.0);
        assert!((l.lambda() - expected).abs() < 1e-12, "{}", l.lambda());
    }

    #[test]
    fn lambda_rises_over_budget_and_falls_to_zero_or_above_under_it() {
        for rule in [
            LagrangeRule::PerStep,
            LagrangeRule::PerEpisode,
            LagrangeRule::Pid,
        ] {
            // 0.2 per step = 100 per episode > 25.
            let over = run(rule, 0.2, 20);
            assert!(
                over.windows(2).all(|w| w[1] >= w[0]) && over[20] > over[0],
                "{rule:?} over budget: {over:?}"
            );
            // No cost at all: λ falls, never below 0.
            let under = run(rule, 0.0, 200);
            assert!(
                under.windows(2).all(|w| w[1] <= w[0] + 1e-15),
                "{rule:?}: {under:?}"
            );
            assert!(under[200] < under[0] || under[0] == 0.0, "{rule:?}");
            assert!(under.iter().all(|&l| l >= 0.0), "{rule:?}");
        }
    }

    #[test]
    fn the_reference_step_is_scaled_by_sigmoid_over_softplus() {
        // σ(x) = 1 − e^(−softplus(x)), so the factor at λ is (1 − e^(−λ))/λ.
        for lambda in [0.02, 5.0] {
            let mut l = Lagrange::new(LagrangeConfig {
                initial: lambda,
                ..LagrangeConfig::default()
            });
            let raw0 = softplus_inv(lambda);
            l.on_step(1.0); // error 1 − 25/500 = 0.95
            let factor = (1.0 - (-lambda).exp()) / lambda;
            let expected = raw0 + 2e-4 * factor * 0.95;
            assert!(
                (softplus_inv(l.lambda()) - expected).abs() < 1e-12,
                "λ₀ {lambda}: raw {} against {expected}",
                softplus_inv(l.lambda())
            );
        }
        // At λ₀ = 0.02 the factor is 0.990066…, at 5 it is 0.198652…: the
        // reference's λ moves 5× slower than the plain rule's at λ ≈ 5.
        assert!(((1.0 - (-0.02f64).exp()) / 0.02 - 0.990_066_4).abs() < 1e-6);
        // The clip bounds |Δraw / η|.
        let mut l = Lagrange::new(LagrangeConfig {
            clip: 0.5,
            ..LagrangeConfig::default()
        });
        let raw0 = softplus_inv(0.02);
        l.on_step(10.0);
        assert!((softplus_inv(l.lambda()) - (raw0 + 2e-4 * 0.5)).abs() < 1e-12);
        // Halving η halves the step.
        let mut a = Lagrange::new(LagrangeConfig::default());
        let mut b = a.clone();
        b.scale_lr(0.5);
        a.on_step(1.0);
        b.on_step(1.0);
        let (da, db) = (
            softplus_inv(a.lambda()) - raw0,
            softplus_inv(b.lambda()) - raw0,
        );
        assert!((da - 2.0 * db).abs() < 1e-15, "{da} {db}");
    }

    #[test]
    fn a_config_without_the_issue_41_keys_reads_as_the_old_rule() {
        let old = r#"{"rule":"per_step","lr":0.02,"budget":25.0,"horizon":500,"initial":0.02,"pid":{"kp":0.05,"ki":0.005,"kd":0.0}}"#;
        let c: LagrangeConfig = serde_json::from_str(old).unwrap();
        assert_eq!(
            c,
            LagrangeConfig {
                lr: 0.02,
                ..LagrangeConfig::before_issue_41()
            }
        );
        assert!(!c.scaled && c.during_warmup && !c.halve_with_lr && c.clip == 0.0);
        // And it steps as before: η·(c − d/T).
        let mut l = Lagrange::new(c);
        l.on_step(1.0);
        let expected = softplus_inv(0.02) + 0.02 * 0.95;
        assert!((softplus_inv(l.lambda()) - expected).abs() < 1e-12);
        // The new default writes every key.
        let text = serde_json::to_string(&LagrangeConfig::default()).unwrap();
        for key in ["scaled", "clip", "during_warmup", "halve_with_lr"] {
            assert!(text.contains(key), "{text}");
        }
    }

    #[test]
    fn pid_follows_the_stooke_update() {
        let mut l = Lagrange::new(LagrangeConfig {
            rule: LagrangeRule::Pid,
            pid: PidGains {
                kp: 0.1,
                ki: 0.01,
                kd: 0.05,
            },
            ..LagrangeConfig::default()
        });
        l.on_episode(35.0); // e = 10: I = 0.1, λ = 1 + 0.1 + 0
        assert!((l.lambda() - 1.1).abs() < 1e-12);
        l.on_episode(45.0); // e = 20: I = 0.3, rise 10: λ = 2 + 0.3 + 0.5
        assert!((l.lambda() - 2.8).abs() < 1e-12);
        l.on_episode(0.0); // e = −25: I = max(0, 0.05), λ = max(0, −2.5 + 0.05)
        assert_eq!(l.lambda(), 0.0);
    }

    #[test]
    fn the_state_round_trips_for_checkpoints() {
        let mut l = Lagrange::new(LagrangeConfig::default());
        for c in [0.0, 1.0, 2.0] {
            l.on_step(c);
        }
        let text = serde_json::to_string(&l).unwrap();
        let back: Lagrange = serde_json::from_str(&text).unwrap();
        assert_eq!(back, l);
    }
}
