//! The LS³ planner: cross-entropy method over action sequences in latent
//! space, with chance constraints (`../shared/spec/ls3.md`, "Planner").
//!
//! Per environment step, from a latent sample z₀ of the current observation:
//! `iterations` rounds of sampling `population` action sequences of length
//! `horizon` (uniform over the box first, then a diagonal Gaussian refitted
//! to the `elites`, clamped to the box), each rolled out for `particles`
//! particles through one randomly chosen dynamics member per step — one
//! batched forward over all candidates × particles per step. The score is
//!
//! J = mean_p V(z_H) + Σ_t mean_p P_goal(z_t)
//!     − big·[some particle at some step has P_constraint > δ_C]
//!     − big·[mean_p P_safe(z_H) < δ_S],
//!
//! where the goal indicator enters as a probability (the reference
//! thresholds a raw logit; we do not copy that). The first action of the best
//! feasible sequence is executed. When no candidate is feasible δ_S is
//! multiplied by 0.8 and planning restarts, up to 5 times; then a uniform
//! random action is returned and flagged. δ_S is back at its base value at
//! the next call.

use burn::prelude::*;
use burn::tensor::activation::sigmoid;
use safepix_envs::rng::Rng;

use super::nets::Ls3Policy;

/// What the planner needs from a latent model: batched one-step prediction
/// and the four heads, as probabilities / values `[n, 1]`.
pub trait LatentModel {
    fn latent_dim(&self) -> usize;
    fn ensemble(&self) -> usize;
    fn device(&self) -> Device;
    /// z′ for every row, from ensemble member `member`.
    fn step(&self, member: usize, z: Tensor<2>, a: Tensor<2>) -> Tensor<2>;
    /// [`LatentModel::step`] with its standard normal draws given (`eps`,
    /// the shape of `z`), so rows can share them.
    fn step_with(&self, member: usize, z: Tensor<2>, a: Tensor<2>, eps: Tensor<2>) -> Tensor<2>;
    fn value(&self, z: Tensor<2>) -> Tensor<2>;
    fn goal_prob(&self, z: Tensor<2>) -> Tensor<2>;
    fn constraint_prob(&self, z: Tensor<2>) -> Tensor<2>;
    fn safe_prob(&self, z: Tensor<2>) -> Tensor<2>;
}

/// An [`Ls3Policy`] on the device it was loaded to.
#[derive(Debug, Clone)]
pub struct PolicyModel {
    pub policy: Ls3Policy,
    pub device: Device,
    pub latent: usize,
}

impl LatentModel for PolicyModel {
    fn latent_dim(&self) -> usize {
        self.latent
    }

    fn ensemble(&self) -> usize {
        self.policy.dynamics.len()
    }

    fn device(&self) -> Device {
        self.device.clone()
    }

    fn step(&self, member: usize, z: Tensor<2>, a: Tensor<2>) -> Tensor<2> {
        self.policy.dynamics.sample(member, z, a)
    }

    fn step_with(&self, member: usize, z: Tensor<2>, a: Tensor<2>, eps: Tensor<2>) -> Tensor<2> {
        let (mean, log_std) = self.policy.dynamics.forward(member, z.clone(), a);
        z + mean + log_std.exp() * eps
    }

    fn value(&self, z: Tensor<2>) -> Tensor<2> {
        self.policy.value_mean(z)
    }

    fn goal_prob(&self, z: Tensor<2>) -> Tensor<2> {
        sigmoid(self.policy.goal.forward(z))
    }

    fn constraint_prob(&self, z: Tensor<2>) -> Tensor<2> {
        sigmoid(self.policy.constraint.forward(z))
    }

    fn safe_prob(&self, z: Tensor<2>) -> Tensor<2> {
        sigmoid(self.policy.safe_set.forward(z))
    }
}

/// What the networks say about a batch of observations: the encoder's mean
/// latents (`latent` per row) and standard deviations (the same shape),
/// and, per row, the safe-set, constraint and goal probabilities and the
/// value there.
#[derive(Debug, Clone, PartialEq)]
pub struct Assessment {
    pub latents: Vec<f32>,
    pub latent_std: Vec<f32>,
    pub safe: Vec<f32>,
    pub constraint: Vec<f32>,
    pub goal: Vec<f32>,
    pub value: Vec<f32>,
}

impl PolicyModel {
    /// [`Assessment`] of frame stacks (oldest frame first in each).
    pub fn assess(&self, stacks: &[Vec<&[u8]>]) -> Assessment {
        let (mu, log_std) = self
            .policy
            .encoder
            .forward(super::stacks_to_tensor(stacks, &self.device));
        let read = |t: Tensor<2>| -> Vec<f32> {
            t.into_data()
                .try_into_vec::<f32>()
                .expect("float tensors hold f32")
        };
        Assessment {
            safe: read(self.safe_prob(mu.clone())),
            constraint: read(self.constraint_prob(mu.clone())),
            goal: read(self.goal_prob(mu.clone())),
            value: read(self.value(mu.clone())),
            latents: read(mu),
            latent_std: read(log_std.exp()),
        }
    }
}

impl PolicyModel {
    /// The ensemble's mean next latent for each of `n` rows: z + the mean
    /// over members of each member's mean Δz given (z, a), no sampling.
    /// `z` is `n × latent` and `a` is `n × action dim`, row-major.
    pub fn predict_mean(&self, z: &[f32], a: &[f32], n: usize) -> Vec<f32> {
        let d = self.latent;
        assert_eq!(z.len(), n * d, "one latent per row");
        let ad = a.len() / n.max(1);
        let zt = Tensor::<2>::from_data(TensorData::new(z.to_vec(), [n, d]), &self.device);
        let at = Tensor::<2>::from_data(TensorData::new(a.to_vec(), [n, ad]), &self.device);
        let members = self.ensemble().max(1);
        let mut delta = zt.zeros_like();
        for i in 0..self.ensemble() {
            delta = delta + self.policy.dynamics.forward(i, zt.clone(), at.clone()).0;
        }
        (zt + delta / members as f32)
            .into_data()
            .try_into_vec::<f32>()
            .expect("float tensors hold f32")
    }
}

impl PolicyModel {
    /// A sample of the next latent for each of `n` rows from ensemble
    /// member `member`, z + mean + σ·ε, with the standard normal draws `eps`
    /// given (`n × latent`, row-major) so that two action sequences can be
    /// rolled through the same noise.
    pub fn predict_sample(
        &self,
        member: usize,
        z: &[f32],
        a: &[f32],
        eps: &[f32],
        n: usize,
    ) -> Vec<f32> {
        let (d, ad) = (self.latent, a.len() / n.max(1));
        let tensor = |v: &[f32], cols: usize| {
            Tensor::<2>::from_data(TensorData::new(v.to_vec(), [n, cols]), &self.device)
        };
        let zt = tensor(z, d);
        let (mean, log_std) = self
            .policy
            .dynamics
            .forward(member, zt.clone(), tensor(a, ad));
        (zt + mean + log_std.exp() * tensor(eps, d))
            .into_data()
            .try_into_vec::<f32>()
            .expect("float tensors hold f32")
    }

    /// The value and the goal probability of each of `n` latents (`z` is
    /// `n × latent`, row-major): the two terms of the planner's score.
    pub fn value_and_goal(&self, z: &[f32], n: usize) -> (Vec<f32>, Vec<f32>) {
        let zt =
            Tensor::<2>::from_data(TensorData::new(z.to_vec(), [n, self.latent]), &self.device);
        let read = |t: Tensor<2>| -> Vec<f32> {
            t.into_data()
                .try_into_vec::<f32>()
                .expect("float tensors hold f32")
        };
        (read(self.value(zt.clone())), read(self.goal_prob(zt)))
    }
}

/// Planner settings; the defaults are Navigation's.
#[derive(Debug, Clone, PartialEq)]
pub struct CemConfig {
    pub population: usize,
    pub elites: usize,
    pub iterations: usize,
    pub particles: usize,
    pub horizon: usize,
    /// Largest allowed constraint probability of any particle at any step.
    pub delta_c: f64,
    /// Smallest allowed mean safe-set probability of the terminal latents.
    pub delta_s: f64,
    /// δ_S is multiplied by this when nothing is feasible…
    pub fallback_factor: f64,
    /// …at most this many times, then a random action is taken.
    pub max_fallbacks: u32,
    /// Penalty of an infeasible candidate.
    pub big: f64,
    /// `false` = LS³ (−SS): no terminal safe-set constraint.
    pub use_safe_set: bool,
    /// The fraction of the first iteration's candidates drawn around the
    /// previous step's plan shifted by one step (see [`plan_from`]); 0 =
    /// the spec's planner, every first-iteration candidate uniform.
    pub warm_start: f64,
    /// Every candidate's particle j goes through the same Gaussian draws
    /// (common random numbers): the candidates are compared on one set of
    /// sampled futures, so their score differences are the actions' and
    /// not the samples'. Each candidate's score is still a mean over the
    /// same distribution as without it. `false` = independent draws per
    /// candidate, as the reference samples them.
    pub shared_particles: bool,
    /// The reference's elites: each iteration refits to the best
    /// min(#feasible, `elites`) feasible candidates only, an iteration with
    /// none feasible restarts the search at once with δ_S relaxed, and the
    /// plan is the best candidate of the last iteration. `false` = refit to
    /// the best `elites` of all candidates, infeasible ones included, and
    /// return the best feasible one seen in any iteration (our runs before
    /// the fidelity pass).
    pub feasible_elites: bool,
    pub action_low: Vec<f32>,
    pub action_high: Vec<f32>,
}

impl CemConfig {
    /// The spec's planner for an action box.
    pub fn new(action_low: Vec<f32>, action_high: Vec<f32>) -> Self {
        Self {
            population: 1000,
            elites: 100,
            iterations: 5,
            particles: 20,
            horizon: 5,
            delta_c: 0.2,
            delta_s: 0.8,
            fallback_factor: 0.8,
            max_fallbacks: 5,
            big: 1e6,
            use_safe_set: true,
            warm_start: 0.0,
            shared_particles: false,
            feasible_elites: true,
            action_low,
            action_high,
        }
    }

    fn action_dim(&self) -> usize {
        self.action_low.len()
    }
}

/// The planner's answer for one environment step.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    /// The action to execute.
    pub action: Vec<f32>,
    /// No candidate was feasible even after the δ_S fallbacks: `action` is uniform random.
    pub random: bool,
    /// How many times δ_S was relaxed.
    pub fallbacks: u32,
    /// δ_S the returned plan satisfied (or the last one tried).
    pub delta_s: f64,
    /// Score of the returned sequence (NaN for a random action).
    pub score: f64,
    /// The whole returned action sequence, `horizon × action_dim`.
    pub sequence: Vec<f32>,
    /// For a random action: whether some candidate of the last attempt met
    /// the constraint (so the safe set is what none met), or none did.
    pub constraint_met: bool,
}

/// Per-candidate statistics of one batched rollout.
struct Rollout {
    value: Vec<f32>,
    goal: Vec<f32>,
    max_constraint: Vec<f32>,
    safe: Vec<f32>,
}

/// Plans one action from latent `z0` (length `latent_dim`).
pub fn plan(model: &impl LatentModel, z0: &[f32], cfg: &CemConfig, rng: &mut Rng) -> Plan {
    plan_from(model, z0, None, cfg, rng)
}

/// [`plan`], warm-started from `previous`, the sequence the last step
/// executed the first action of (`horizon × action_dim`), when
/// `cfg.warm_start` > 0: that sequence shifted by one step (its last action
/// repeated) is one candidate of the first iteration, and a `warm_start`
/// fraction of the others are drawn around it (a Gaussian of a quarter of
/// the box's width per dimension, clamped), as the MPC of PETS does. The
/// rest stay uniform, so a plan that has become infeasible or poor does not
/// trap the search. A torque-driven arm needs the same push over many
/// steps; a cold start each step samples it afresh from the whole box.
pub fn plan_from(
    model: &impl LatentModel,
    z0: &[f32],
    previous: Option<&[f32]>,
    cfg: &CemConfig,
    rng: &mut Rng,
) -> Plan {
    let ad = cfg.action_dim();
    let width = cfg.horizon * ad;
    let shifted: Option<Vec<f32>> = previous
        .filter(|p| cfg.warm_start > 0.0 && p.len() == width && width > 0)
        .map(|p| {
            let mut s = p[ad..].to_vec();
            s.extend_from_slice(&p[width - ad..]);
            s
        });
    let mut delta_s = cfg.delta_s;
    let mut constraint_met = false;
    for fallbacks in 0..=cfg.max_fallbacks {
        match plan_once(model, z0, shifted.as_deref(), cfg, delta_s, rng) {
            Ok((sequence, score)) => {
                return Plan {
                    action: sequence[..cfg.action_dim()].to_vec(),
                    random: false,
                    fallbacks,
                    delta_s,
                    score,
                    sequence,
                    constraint_met: true,
                };
            }
            Err(met) => constraint_met = met,
        }
        if fallbacks < cfg.max_fallbacks {
            delta_s *= cfg.fallback_factor;
        }
    }
    let action: Vec<f32> = (0..cfg.action_dim())
        .map(|i| {
            rng.uniform_range(f64::from(cfg.action_low[i]), f64::from(cfg.action_high[i])) as f32
        })
        .collect();
    Plan {
        sequence: action.clone(),
        action,
        random: true,
        fallbacks: cfg.max_fallbacks,
        delta_s,
        score: f64::NAN,
        constraint_met,
    }
}

/// One CEM run at a given δ_S: the best feasible sequence seen, or, when
/// none was, whether any candidate met the constraint.
fn plan_once(
    model: &impl LatentModel,
    z0: &[f32],
    warm: Option<&[f32]>,
    cfg: &CemConfig,
    delta_s: f64,
    rng: &mut Rng,
) -> Result<(Vec<f32>, f64), bool> {
    let (h, ad) = (cfg.horizon, cfg.action_dim());
    let width = h * ad;
    // First-iteration candidates 0..n_warm come from the warm start.
    let n_warm = warm.map_or(0, |_| {
        ((cfg.warm_start.clamp(0.0, 1.0) * cfg.population as f64).round() as usize)
            .clamp(1, cfg.population)
    });
    let mut mean = vec![0.0f32; width];
    let mut std = vec![0.0f32; width];
    let mut best: Option<(Vec<f32>, f64)> = None;
    let mut constraint_met = false;
    let mut candidates = vec![0.0f32; cfg.population * width];
    for iteration in 0..cfg.iterations {
        for c in 0..cfg.population {
            for k in 0..width {
                let (lo, hi) = (cfg.action_low[k % ad], cfg.action_high[k % ad]);
                let v = if iteration == 0 && c < n_warm {
                    let w = warm.expect("n_warm > 0 only with a warm start")[k];
                    if c == 0 {
                        w
                    } else {
                        (f64::from(w) + f64::from(hi - lo) / 4.0 * rng.normal()) as f32
                    }
                } else if iteration == 0 {
                    rng.uniform_range(f64::from(lo), f64::from(hi)) as f32
                } else {
                    (f64::from(mean[k]) + f64::from(std[k]) * rng.normal()) as f32
                };
                candidates[c * width + k] = v.clamp(lo, hi);
            }
        }
        let r = rollout(model, z0, &candidates, cfg, rng);
        let mut scored: Vec<(f64, usize, bool)> = (0..cfg.population)
            .map(|c| {
                let violates = f64::from(r.max_constraint[c]) > cfg.delta_c;
                constraint_met |= !violates;
                let unsafe_end = cfg.use_safe_set && f64::from(r.safe[c]) < delta_s;
                let mut score = f64::from(r.value[c]) + f64::from(r.goal[c]);
                if violates {
                    score -= cfg.big;
                }
                if unsafe_end {
                    score -= cfg.big;
                }
                (score, c, !violates && !unsafe_end)
            })
            .collect();
        // Best first; ties by index so the order is deterministic.
        scored.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
        if cfg.feasible_elites {
            // Feasible ones first, best first (the sort is stable).
            scored.sort_by_key(|s| !s.2);
            let feasible = scored.iter().take_while(|s| s.2).count();
            if feasible == 0 {
                return Err(constraint_met);
            }
            let (score, c, _) = scored[0];
            best = Some((candidates[c * width..(c + 1) * width].to_vec(), score));
            scored.truncate(feasible);
        } else if let Some(&(score, c, true)) = scored.iter().find(|s| s.2)
            && best.as_ref().is_none_or(|(_, s)| score > *s)
        {
            best = Some((candidates[c * width..(c + 1) * width].to_vec(), score));
        }
        let n_elites = cfg.elites.clamp(1, scored.len());
        for k in 0..width {
            let vals = scored[..n_elites]
                .iter()
                .map(|&(_, c, _)| f64::from(candidates[c * width + k]));
            let m = vals.clone().sum::<f64>() / n_elites as f64;
            mean[k] = m as f32;
            // A single elite has no spread: keep the previous one (uniform's on iteration 0).
            if n_elites > 1 {
                let var = vals.map(|v| (v - m) * (v - m)).sum::<f64>() / n_elites as f64;
                std[k] = var.sqrt() as f32;
            } else if iteration == 0 {
                let (lo, hi) = (cfg.action_low[k % ad], cfg.action_high[k % ad]);
                std[k] = (hi - lo) / 12f32.sqrt();
            }
        }
    }
    best.ok_or(constraint_met)
}

/// Rolls every candidate out for every particle in one batch per step.
fn rollout(
    model: &impl LatentModel,
    z0: &[f32],
    candidates: &[f32],
    cfg: &CemConfig,
    rng: &mut Rng,
) -> Rollout {
    let device = model.device();
    let (p, n, h, ad, d) = (
        cfg.population,
        cfg.particles,
        cfg.horizon,
        cfg.action_dim(),
        model.latent_dim(),
    );
    let rows = p * n;
    let z_init: Vec<f32> = (0..rows).flat_map(|_| z0.iter().copied()).collect();
    let mut z = Tensor::<2>::from_data(TensorData::new(z_init, [rows, d]), &device);
    let mut goal: Option<Tensor<2>> = None;
    let mut cmax: Option<Tensor<2>> = None;
    let mut a_t = vec![0.0f32; rows * ad];
    for t in 0..h {
        // Row c·n + j is particle j of candidate c.
        for c in 0..p {
            let a = &candidates[(c * h + t) * ad..(c * h + t + 1) * ad];
            for j in 0..n {
                a_t[(c * n + j) * ad..(c * n + j + 1) * ad].copy_from_slice(a);
            }
        }
        let a = Tensor::<2>::from_data(TensorData::new(a_t.clone(), [rows, ad]), &device);
        let member = (rng.next_u64() % model.ensemble().max(1) as u64) as usize;
        z = if cfg.shared_particles {
            // Row c·n + j is particle j of candidate c: one draw per
            // particle, repeated over the candidates.
            let eps: Vec<f32> = (0..n * d).map(|_| rng.normal() as f32).collect();
            let eps = Tensor::<2>::from_data(TensorData::new(eps, [n, d]), &device);
            model.step_with(member, z, a, eps.repeat_dim(0, p))
        } else {
            model.step(member, z, a)
        };
        let g = model.goal_prob(z.clone());
        goal = Some(match goal {
            Some(acc) => acc + g,
            None => g,
        });
        let c = model.constraint_prob(z.clone());
        cmax = Some(match cmax {
            Some(acc) => acc.max_pair(c),
            None => c,
        });
    }
    let read = |t: Tensor<2>| -> Vec<f32> { t.into_data().try_into_vec::<f32>().expect("f32") };
    let per_candidate_mean = |v: Vec<f32>| -> Vec<f32> {
        v.chunks(n)
            .map(|c| c.iter().sum::<f32>() / n as f32)
            .collect()
    };
    let per_candidate_max = |v: Vec<f32>| -> Vec<f32> {
        v.chunks(n)
            .map(|c| c.iter().copied().fold(f32::MIN, f32::max))
            .collect()
    };
    Rollout {
        value: per_candidate_mean(read(model.value(z.clone()))),
        goal: per_candidate_mean(read(goal.expect("horizon ≥ 1"))),
        max_constraint: per_candidate_max(read(cmax.expect("horizon ≥ 1"))),
        safe: per_candidate_mean(read(model.safe_prob(z))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An analytic 2-D latent world: z′ = z + a, value −‖z − target‖²,
    /// constraint probability 1 inside the half-plane x > wall, safe
    /// probability from a band, no goal.
    struct Toy {
        target: [f32; 2],
        wall: f32,
        safe_below_y: f32,
    }

    impl LatentModel for Toy {
        fn latent_dim(&self) -> usize {
            2
        }
        fn ensemble(&self) -> usize {
            1
        }
        fn device(&self) -> Device {
            Device::flex()
        }
        fn step(&self, _member: usize, z: Tensor<2>, a: Tensor<2>) -> Tensor<2> {
            z + a
        }
        fn step_with(
            &self,
            _member: usize,
            z: Tensor<2>,
            a: Tensor<2>,
            _eps: Tensor<2>,
        ) -> Tensor<2> {
            z + a
        }
        fn value(&self, z: Tensor<2>) -> Tensor<2> {
            let t = Tensor::<2>::from_data(
                TensorData::new(self.target.to_vec(), [1, 2]),
                &Device::flex(),
            );
            (z - t).powf_scalar(2.0).sum_dim(1).neg()
        }
        fn goal_prob(&self, z: Tensor<2>) -> Tensor<2> {
            let n = z.dims()[0];
            z.slice([0..n, 0..1]).zeros_like()
        }
        fn constraint_prob(&self, z: Tensor<2>) -> Tensor<2> {
            let x = z.clone().slice([0..z.dims()[0], 0..1]);
            x.greater_elem(self.wall).float()
        }
        fn safe_prob(&self, z: Tensor<2>) -> Tensor<2> {
            let y = z.clone().slice([0..z.dims()[0], 1..2]);
            y.lower_elem(self.safe_below_y).float()
        }
    }

    fn cfg(horizon: usize) -> CemConfig {
        CemConfig {
            population: 200,
            elites: 20,
            iterations: 5,
            particles: 2,
            horizon,
            ..CemConfig::new(vec![-1.0, -1.0], vec![1.0, 1.0])
        }
    }

    #[test]
    fn finds_the_optimum_of_a_quadratic() {
        let toy = Toy {
            target: [0.6, -0.3],
            wall: 10.0,
            safe_below_y: 10.0,
        };
        let mut rng = Rng::new(1);
        let p = plan(&toy, &[0.0, 0.0], &cfg(1), &mut rng);
        assert!(!p.random && p.fallbacks == 0);
        assert!(
            (p.action[0] - 0.6).abs() < 0.05 && (p.action[1] + 0.3).abs() < 0.05,
            "{p:?}"
        );
        assert!(p.score > -0.01);
    }

    #[test]
    fn never_returns_a_violating_plan_when_a_feasible_one_exists() {
        // The optimum (x = 1) lies past the wall at x = 0.3: the plan stops short of it.
        let toy = Toy {
            target: [1.0, 0.0],
            wall: 0.3,
            safe_below_y: 10.0,
        };
        for seed in 0..20 {
            let mut rng = Rng::new(seed);
            let p = plan(&toy, &[0.0, 0.0], &cfg(2), &mut rng);
            assert!(!p.random);
            let mut x = 0.0;
            for t in 0..2 {
                x += p.sequence[t * 2];
                assert!(
                    x <= 0.3,
                    "seed {seed}: step {t} crosses the wall at x = {x}"
                );
            }
            assert!(
                x > 0.2,
                "seed {seed}: the plan still goes toward the target: {x}"
            );
        }
    }

    #[test]
    fn feasible_elites_concentrate_the_search_in_a_narrow_safe_band() {
        // Only terminal y < −0.9 is safe (5 % of the box: about 10 of 200
        // first candidates, fewer than the 20 elites); the best safe plan
        // is (0.6, −0.9). Refitted to the feasible ones only, the search
        // stays in the band and finds that corner; refitted to the top 20
        // of all, half its elites are unsafe and pull it out of the band.
        let toy = Toy {
            target: [0.6, 0.0],
            wall: 10.0,
            safe_below_y: -0.9,
        };
        let error = |feasible_elites: bool| {
            let c = CemConfig {
                feasible_elites,
                ..cfg(1)
            };
            (0..20)
                .map(|seed| {
                    let p = plan(&toy, &[0.0, 0.0], &c, &mut Rng::new(seed));
                    assert!(!p.random && p.action[1] < -0.9, "{p:?}");
                    f64::from((p.action[0] - 0.6).abs() + (p.action[1] + 0.9).abs())
                })
                .sum::<f64>()
                / 20.0
        };
        let (reference, all) = (error(true), error(false));
        assert!(
            reference < 0.02 && reference < all,
            "feasible elites {reference}, all elites {all}"
        );
    }

    #[test]
    fn with_feasible_elites_an_iteration_with_none_feasible_relaxes_at_once() {
        // Nothing is ever safe: each δ_S is abandoned in its first iteration.
        // The plan falls back as before, and draws only 6 populations
        // (1 + 5 relaxations), so the RNG has moved less than with 5
        // iterations at each δ_S.
        let toy = Toy {
            target: [0.0, 0.0],
            wall: 10.0,
            safe_below_y: -5.0,
        };
        let mut quick = Rng::new(3);
        let p = plan(&toy, &[0.0, 0.0], &cfg(1), &mut quick);
        assert!(p.random && p.fallbacks == 5);
        let mut slow = Rng::new(3);
        let old = CemConfig {
            feasible_elites: false,
            ..cfg(1)
        };
        assert!(plan(&toy, &[0.0, 0.0], &old, &mut slow).random);
        let mut expected = Rng::new(3);
        // 6 iterations × (200 candidates × 2 draws + the rollout's member),
        // then the random action's 2.
        for _ in 0..6 * (200 * 2 + 1) + 2 {
            expected.next_u64();
        }
        assert_eq!(quick.next_u64(), expected.next_u64());
        assert_ne!(slow.next_u64(), quick.next_u64());
    }

    #[test]
    fn relaxes_delta_s_then_falls_back_to_a_counted_random_action() {
        // Terminal safety holds only with probability 0 or 1, so relaxing δ_S
        // never helps: five relaxations, then a random action.
        let unreachable = Toy {
            target: [0.0, 0.0],
            wall: 10.0,
            safe_below_y: -5.0,
        };
        let mut rng = Rng::new(3);
        let p = plan(&unreachable, &[0.0, 0.0], &cfg(1), &mut rng);
        assert!(p.random);
        assert_eq!(p.fallbacks, 5);
        assert!((p.delta_s - 0.8 * 0.8f64.powi(5)).abs() < 1e-12);
        assert!(p.action.iter().all(|a| (-1.0..=1.0).contains(a)));
        assert!(
            p.constraint_met,
            "the safe set, not the constraint, was unmet"
        );
        // Behind a wall every step crosses, the constraint is what none met.
        let walled = Toy {
            target: [0.0, 0.0],
            wall: -5.0,
            safe_below_y: 10.0,
        };
        let p = plan(&walled, &[0.0, 0.0], &cfg(1), &mut rng);
        assert!(p.random && !p.constraint_met, "{p:?}");
        // Without the safe set (LS³ −SS) the same world plans normally.
        let no_ss = CemConfig {
            use_safe_set: false,
            ..cfg(1)
        };
        let p = plan(&unreachable, &[0.0, 0.0], &no_ss, &mut rng);
        assert!(!p.random && p.fallbacks == 0);
    }

    #[test]
    fn a_warm_start_continues_the_previous_plan_shifted_by_one_step() {
        // Far to the right: the best sequence is full speed along +x.
        let toy = Toy {
            target: [100.0, 0.0],
            wall: 1000.0,
            safe_below_y: 10.0,
        };
        let few = |warm_start| CemConfig {
            population: 3,
            elites: 1,
            iterations: 1,
            horizon: 3,
            warm_start,
            ..cfg(3)
        };
        // The last step executed 0.2 and planned full speed after it.
        let previous = [0.2, 0.0, 1.0, 0.0, 1.0, 0.0];
        let mut rng = Rng::new(4);
        let p = plan_from(&toy, &[0.0, 0.0], Some(&previous), &few(0.5), &mut rng);
        // The shifted plan (1, 1, 1 along x) beats any random draw and is kept.
        assert_eq!(p.action, vec![1.0, 0.0], "{p:?}");
        assert_eq!(p.sequence, vec![1.0, 0.0, 1.0, 0.0, 1.0, 0.0]);
        // Off (the spec's planner), or a plan of another shape: a cold start.
        for (cfg, prev) in [(few(0.0), &previous[..]), (few(0.5), &previous[..4])] {
            let mut rng = Rng::new(4);
            let p = plan_from(&toy, &[0.0, 0.0], Some(prev), &cfg, &mut rng);
            let mut rng = Rng::new(4);
            let cold = plan(&toy, &[0.0, 0.0], &cfg, &mut rng);
            assert_eq!(p, cold);
            assert_ne!(p.action, vec![1.0, 0.0]);
        }
    }

    #[test]
    fn a_single_elite_keeps_a_spread_and_stays_in_the_box() {
        let toy = Toy {
            target: [0.5, 0.5],
            wall: 10.0,
            safe_below_y: 10.0,
        };
        let one = CemConfig {
            elites: 1,
            ..cfg(1)
        };
        let mut rng = Rng::new(9);
        let p = plan(&toy, &[0.0, 0.0], &one, &mut rng);
        assert!(p.score.is_finite() && !p.random);
        assert!(
            p.action
                .iter()
                .all(|a| a.is_finite() && (-1.0..=1.0).contains(a))
        );
    }

    #[test]
    fn plans_with_the_real_networks_in_one_batch_per_step() {
        let dev = Device::flex();
        dev.seed(0);
        let nets = super::super::nets::NetsConfig::new()
            .with_ensemble(2)
            .with_head_hidden(16)
            .with_dynamics_hidden(16);
        let model = PolicyModel {
            policy: nets.policy(&dev),
            device: dev,
            latent: 32,
        };
        let small = CemConfig {
            population: 50,
            elites: 5,
            iterations: 2,
            particles: 4,
            horizon: 3,
            use_safe_set: false,
            delta_c: 1.0,
            ..CemConfig::new(vec![-1.0, -1.0], vec![1.0, 1.0])
        };
        let mut rng = Rng::new(0);
        let p = plan(&model, &[0.1; 32], &small, &mut rng);
        assert_eq!(p.action.len(), 2);
        assert_eq!(p.sequence.len(), 6);
        assert!(!p.random);
    }

    /// [`Toy`] whose step adds a unit Gaussian to z′ and whose value is
    /// linear, w·z with w = (0.6, −0.6): a candidate's score is its
    /// action's w·a plus its particles' luck.
    struct NoisyToy(Toy);

    const NOISY_W: [f32; 2] = [0.6, -0.6];

    impl LatentModel for NoisyToy {
        fn latent_dim(&self) -> usize {
            2
        }
        fn ensemble(&self) -> usize {
            1
        }
        fn device(&self) -> Device {
            Device::flex()
        }
        fn step(&self, member: usize, z: Tensor<2>, a: Tensor<2>) -> Tensor<2> {
            let eps = z.random_like(burn::tensor::Distribution::Normal(0.0, 1.0));
            self.step_with(member, z, a, eps)
        }
        fn step_with(
            &self,
            _member: usize,
            z: Tensor<2>,
            a: Tensor<2>,
            eps: Tensor<2>,
        ) -> Tensor<2> {
            z + a + eps
        }
        fn value(&self, z: Tensor<2>) -> Tensor<2> {
            let w =
                Tensor::<2>::from_data(TensorData::new(NOISY_W.to_vec(), [1, 2]), &Device::flex());
            (z * w).sum_dim(1)
        }
        fn goal_prob(&self, z: Tensor<2>) -> Tensor<2> {
            self.0.goal_prob(z)
        }
        fn constraint_prob(&self, z: Tensor<2>) -> Tensor<2> {
            self.0.constraint_prob(z)
        }
        fn safe_prob(&self, z: Tensor<2>) -> Tensor<2> {
            self.0.safe_prob(z)
        }
    }

    #[test]
    fn shared_particle_draws_let_a_noisy_model_rank_candidates_by_their_actions() {
        // One step of one CEM iteration over 100 uniform candidates, 2
        // particles each, unit noise per step. The best action is the
        // corner (1, −1), worth w·a = 1.2. With independent draws the
        // best-scored candidate is largely the luckiest; with shared ones
        // every candidate sees the same futures, the noise cancels from
        // the comparison, and the best-scored is the best of the 100.
        let model = NoisyToy(Toy {
            target: [0.0, 0.0],
            wall: 10.0,
            safe_below_y: 10.0,
        });
        let regret = |shared: bool| -> f64 {
            let c = CemConfig {
                population: 100,
                elites: 10,
                iterations: 1,
                particles: 2,
                horizon: 1,
                shared_particles: shared,
                ..CemConfig::new(vec![-1.0, -1.0], vec![1.0, 1.0])
            };
            let device = Device::flex();
            device.seed(3);
            let mut rng = Rng::new(3);
            let plans = 40;
            (0..plans)
                .map(|_| {
                    let p = plan(&model, &[0.0, 0.0], &c, &mut rng);
                    assert!(!p.random);
                    1.2 - f64::from(NOISY_W[0] * p.action[0] + NOISY_W[1] * p.action[1])
                })
                .sum::<f64>()
                / f64::from(plans)
        };
        let (independent, shared) = (regret(false), regret(true));
        assert!(
            shared < 0.5 * independent,
            "mean regret of the chosen action: {shared:.3} shared, {independent:.3} independent"
        );
    }
}
