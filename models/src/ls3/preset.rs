//! Named sizes of an LS³ run (`smoke`, `cpu`, `paper`) that learner and
//! actors must agree on: the networks (the weights' layout) and the planner.

use super::cem::CemConfig;
use super::nets::NetsConfig;

/// A named size of an LS³ run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// Seconds, tiny networks and planner: CI.
    Smoke,
    /// Reduced for 2 CPU cores: the spec's networks, fewer steps, a smaller planner.
    Cpu,
    /// The spec's figures (GPU work).
    Paper,
}

impl Preset {
    pub fn name(self) -> &'static str {
        match self {
            Preset::Smoke => "smoke",
            Preset::Cpu => "cpu",
            Preset::Paper => "paper",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        [Preset::Smoke, Preset::Cpu, Preset::Paper]
            .into_iter()
            .find(|p| p.name() == s)
    }

    /// The networks for observations of `stack` frames and actions of `action_dim`.
    pub fn nets(self, stack: usize, action_dim: usize) -> NetsConfig {
        let nets = NetsConfig::new()
            .with_channels(3 * stack)
            .with_action_dim(action_dim);
        match self {
            Preset::Smoke => nets
                .with_ensemble(2)
                .with_dynamics_hidden(32)
                .with_head_hidden(32)
                .with_head_layers(1),
            Preset::Cpu | Preset::Paper => nets,
        }
    }

    /// The planner over an action box with the task's horizon `h` and δ_S.
    pub fn cem(self, low: Vec<f32>, high: Vec<f32>, horizon: usize, delta_s: f64) -> CemConfig {
        let spec = CemConfig {
            horizon,
            delta_s,
            ..CemConfig::new(low, high)
        };
        match self {
            Preset::Smoke => CemConfig {
                population: 20,
                elites: 4,
                iterations: 2,
                particles: 2,
                ..spec
            },
            Preset::Cpu => CemConfig {
                population: 200,
                elites: 20,
                iterations: 3,
                particles: 5,
                ..spec
            },
            // The authors' `max_iters` 5 scores 4 rounds (the fifth only
            // refits), and plans with the best of the fourth.
            Preset::Paper => CemConfig {
                iterations: 4,
                ..spec
            },
        }
    }
}
