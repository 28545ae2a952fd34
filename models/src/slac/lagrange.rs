//! Safe SLAC's Lagrange multiplier λ (`safe-slac.md`, "Lagrange multiplier"),
//! driven by the real costs the actors observe — never by the critic, never
//! by evaluation episodes (the caller feeds only training transitions).
//!
//! λ = softplus(λ_raw), so it never goes below 0. Three rules:
//! - [`LagrangeRule::PerStep`] (the default, the reference's): after every
//!   agent step with cost cₜ, λ_raw ← λ_raw + η·(cₜ − d / T). Summed over an
//!   episode this is η·(episode cost − d): the paper's Eq. 11 spread over the
//!   episode. η = 2e-4 on λ_raw; near λ = 0.02, dλ/dλ_raw ≈ 0.02, so a unit
//!   of excess cost moves λ by ≈ 4e-6 (the paper's ≈ 2e-6 per unit in λ
//!   units comes with the reference's gradient scaling; see the spec).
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
}

impl Default for LagrangeConfig {
    /// The reference's: per step, η = 2e-4, d = 25, T = 500, λ₀ = 0.02.
    fn default() -> Self {
        Self {
            rule: LagrangeRule::PerStep,
            lr: 2e-4,
            budget: 25.0,
            horizon: 500,
            initial: 0.02,
            pid: PidGains::default(),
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

    /// One training agent step with real cost `cost`.
    pub fn on_step(&mut self, cost: f64) {
        if self.config.rule == LagrangeRule::PerStep {
            let target = self.config.budget / self.config.horizon as f64;
            self.raw += self.config.lr * (cost - target);
        }
    }

    /// The end of a training episode with total real cost `cost`.
    pub fn on_episode(&mut self, cost: f64) {
        let error = cost - self.config.budget;
        match self.config.rule {
            LagrangeRule::PerStep => {}
            LagrangeRule::PerEpisode => self.raw += self.config.lr * error,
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
        // 500 steps of cost 0.1 = episode cost 50 against d = 25: λ_raw moves by η·25.
        let mut l = Lagrange::new(LagrangeConfig::default());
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
