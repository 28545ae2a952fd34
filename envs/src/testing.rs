//! Test helpers shared by the environments' tests.

use crate::hash::Fnv64;
use crate::{Env, FRAME_BYTES, ScriptedPolicy};

/// Runs `policy` for `episodes` seeded episodes (env seed `ep`, policy seed
/// `ep + 1000`) up to the env's time limit: how many reached the goal and
/// how many violated the constraint at least once.
pub fn run_policy(
    env: &mut dyn Env,
    policy: &mut dyn ScriptedPolicy,
    episodes: u64,
) -> (usize, usize) {
    let (mut successes, mut violations) = (0, 0);
    let mut a = vec![0.0f32; env.action_space().dim()];
    for ep in 0..episodes {
        env.reset(ep);
        policy.reset(ep + 1000);
        let (mut ok, mut bad) = (false, false);
        for t in 0..env.spec().horizon {
            policy.act(env.state(), t, &mut a);
            let s = env.step(&a).unwrap();
            ok |= s.info.task_success;
            bad |= s.info.constraint_violated;
            if s.terminated || s.truncated {
                break;
            }
        }
        successes += usize::from(ok);
        violations += usize::from(bad);
    }
    (successes, violations)
}

/// (state hash, pixel hash) of `steps` steps from `reset(seed)` with
/// `policy` as the caller has seeded it; episode ends are ignored.
pub fn rollout_hash(
    env: &mut dyn Env,
    seed: u64,
    steps: usize,
    policy: &mut dyn ScriptedPolicy,
) -> (u64, u64) {
    env.reset(seed);
    let mut frame = vec![0u8; FRAME_BYTES];
    let mut a = vec![0.0f32; env.action_space().dim()];
    let (mut hs, mut hp) = (Fnv64::default(), Fnv64::default());
    for t in 0..steps {
        policy.act(env.state(), t, &mut a);
        env.step(&a).unwrap();
        env.render_into(&mut frame).unwrap();
        hs.f64s(env.state());
        hp.bytes(&frame);
    }
    (hs.finish(), hp.finish())
}

/// Uniform actions in `[-limit, limit]` per axis from `Rng::new(seed ^ 0xabc)`
/// (the goldens' action stream; `limit` beyond the box exercises clipping).
#[derive(Debug)]
pub struct GoldenActions {
    pub rng: crate::rng::Rng,
    pub limit: f64,
}

impl GoldenActions {
    pub fn new(seed: u64, limit: f64) -> Self {
        Self {
            rng: crate::rng::Rng::new(seed ^ 0xabc),
            limit,
        }
    }
}

impl ScriptedPolicy for GoldenActions {
    fn reset(&mut self, seed: u64) {
        self.rng = crate::rng::Rng::new(seed ^ 0xabc);
    }

    fn act(&mut self, _state: &[f64], _t: usize, action: &mut [f32]) {
        for a in action.iter_mut() {
            *a = self.rng.uniform_range(-self.limit, self.limit) as f32;
        }
    }
}
