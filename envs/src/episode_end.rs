//! How the LS³ tasks' episodes end (`ls3.md`, "Episode ends").
//!
//! Each task by itself ends an episode when the goal is reached
//! (`terminated`). The authors' code runs every episode to its horizon T
//! instead: reward 0 on every step inside the goal, the policy (a teacher
//! too) acting on. [`ToHorizon`] wraps a task so it does that, and
//! [`EnvOptions`] says which a run wants.

use crate::{BoxSpace, Env, EnvError, EnvSpec, Step};

/// How a run builds its LS³ tasks (the run's `data.*` keys). The default is
/// what the tasks did before these options existed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EnvOptions {
    /// Reaching the goal ends the episode; `false` runs every episode to
    /// its horizon T, as the authors' code does ([`ToHorizon`]). No effect
    /// on the Safety-Gym tasks, whose goals never end an episode.
    pub goal_ends_episode: bool,
    /// Constraint data start at a random state (Navigation, Reacher);
    /// `false` starts them where every other episode starts (the authors'
    /// Reacher wrapper drops its `random_start` argument).
    pub constraint_random_start: bool,
}

impl Default for EnvOptions {
    fn default() -> Self {
        Self {
            goal_ends_episode: true,
            constraint_random_start: true,
        }
    }
}

/// An LS³ task whose episodes go on to the horizon after the goal: a step
/// is never `terminated`, and `truncated` exactly at T. Reward, cost, flags
/// and the state are the task's (inside the goal the reward is 0 and
/// `task_success` is set on every step).
pub struct ToHorizon {
    inner: Box<dyn Env>,
}

impl std::fmt::Debug for ToHorizon {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ToHorizon")
            .field("env", &self.inner.spec().name)
            .finish()
    }
}

impl ToHorizon {
    pub fn new(inner: Box<dyn Env>) -> Self {
        Self { inner }
    }
}

impl Env for ToHorizon {
    fn spec(&self) -> &EnvSpec {
        self.inner.spec()
    }

    fn action_space(&self) -> &BoxSpace {
        self.inner.action_space()
    }

    fn reset(&mut self, seed: u64) {
        self.inner.reset(seed);
    }

    fn step(&mut self, action: &[f32]) -> Result<Step, EnvError> {
        let s = self.inner.step(action)?;
        Ok(Step {
            terminated: false,
            truncated: self.inner.elapsed() >= self.inner.spec().horizon,
            ..s
        })
    }

    fn render_into(&self, out: &mut [u8]) -> Result<(), EnvError> {
        self.inner.render_into(out)
    }

    fn render_over(&self, out: &mut [u8], previous: &[f64]) -> Result<(), EnvError> {
        self.inner.render_over(out, previous)
    }

    fn state(&self) -> &[f64] {
        self.inner.state()
    }

    fn set_state(&mut self, state: &[f64]) -> Result<(), EnvError> {
        self.inner.set_state(state)
    }

    fn elapsed(&self) -> usize {
        self.inner.elapsed()
    }
}

#[cfg(test)]
mod tests {
    use crate::{
        EnvKind, EnvOptions, FRAME_BYTES, PolicyKind, make_env, make_env_with, make_policy,
    };

    /// (steps, first step in the goal, rewards after it, last step's flags).
    fn teacher_episode(
        env: EnvKind,
        options: EnvOptions,
        seed: u64,
    ) -> (usize, Option<usize>, Vec<f32>, (bool, bool)) {
        let mut e = make_env_with(env, PolicyKind::Teacher, options);
        let mut p = make_policy(env, PolicyKind::Teacher, e.action_space()).unwrap();
        e.reset(seed);
        p.reset(seed);
        let mut a = vec![0.0f32; e.action_space().dim()];
        let (mut first_goal, mut after, mut t) = (None, vec![], 0);
        loop {
            p.act(e.state(), e.elapsed(), &mut a);
            let s = e.step(&a).unwrap();
            t += 1;
            if first_goal.is_some() {
                after.push(s.reward);
            } else if s.info.task_success {
                first_goal = Some(t);
            }
            assert_eq!(s.reward == 0.0, s.info.task_success, "step {t}");
            if s.terminated || s.truncated {
                return (t, first_goal, after, (s.terminated, s.truncated));
            }
        }
    }

    #[test]
    fn run_to_the_horizon_the_teacher_goes_on_inside_the_goal() {
        let to_t = EnvOptions {
            goal_ends_episode: false,
            ..EnvOptions::default()
        };
        let horizon = make_env(EnvKind::Navigation, PolicyKind::Teacher)
            .spec()
            .horizon;
        let (steps, goal, after, last) =
            teacher_episode(EnvKind::Navigation, EnvOptions::default(), 1);
        let g = goal.expect("Navigation's teacher reaches the goal");
        assert_eq!(
            (steps, after.len(), last),
            (g, 0, (true, false)),
            "the goal ends it"
        );
        let (steps, goal, after, last) = teacher_episode(EnvKind::Navigation, to_t, 1);
        assert_eq!(goal, Some(g), "the same episode up to the goal");
        assert_eq!((steps, last), (horizon, (false, true)), "then on to T");
        assert_eq!(after.len(), horizon - g);
        let inside = after.iter().filter(|r| **r == 0.0).count();
        assert!(
            inside * 10 >= after.len() * 9,
            "the teacher holds the goal: {after:?}"
        );
    }

    #[test]
    fn constraint_data_start_fixed_where_asked() {
        let fixed = EnvOptions {
            constraint_random_start: false,
            ..EnvOptions::default()
        };
        for env in [EnvKind::Navigation, EnvKind::Reacher] {
            let start = |options: EnvOptions, policy: PolicyKind, seed: u64| {
                let mut e = make_env_with(env, policy, options);
                e.reset(seed);
                let mut frame = vec![0u8; FRAME_BYTES];
                e.render_into(&mut frame).unwrap();
                (e.state().to_vec(), frame)
            };
            let teacher = start(EnvOptions::default(), PolicyKind::Teacher, 0);
            assert_ne!(
                start(EnvOptions::default(), PolicyKind::Constraint, 0).0,
                teacher.0,
                "{env}"
            );
            for seed in [0, 5] {
                let s = start(fixed, PolicyKind::Constraint, seed);
                let t = start(fixed, PolicyKind::Teacher, seed);
                assert_eq!(s, t, "{env} seed {seed}: the teacher's start");
            }
        }
    }
}
