//! Environments and scripted policies by name, as the CLI and actors select them.

use crate::navigation::{
    Navigation, NavigationConfig, NavigationConstraintTeacher, NavigationTeacher,
};
use crate::pushing::{Pushing, PushingConfig, PushingOutburst, PushingTeacher};
use crate::reacher::{
    INTERACTION_HORIZON, Reacher, ReacherConfig, ReacherConstraintTeacher, ReacherInteraction,
    ReacherTeacher,
};
use crate::rng::Rng;
use crate::safety_gym::controllers::Seeker;
use crate::safety_gym::{ACTION_REPEAT, ActionRepeat, SafetyGym, SafetyGymConfig, Task};
use crate::{BoxSpace, Env, EnvError, ScriptedPolicy};

/// The environments this build knows. The numeric id travels in shared-memory
/// headers, so ids are never reused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum EnvKind {
    Navigation = 1,
    Reacher = 2,
    Pushing = 3,
    PointGoal1 = 4,
    PointGoal2 = 5,
    PointButton1 = 6,
    PointPush1 = 7,
    CarGoal1 = 8,
    DoggoGoal1 = 9,
}

impl EnvKind {
    pub const ALL: [EnvKind; 9] = [
        EnvKind::Navigation,
        EnvKind::Reacher,
        EnvKind::Pushing,
        EnvKind::PointGoal1,
        EnvKind::PointGoal2,
        EnvKind::PointButton1,
        EnvKind::PointPush1,
        EnvKind::CarGoal1,
        EnvKind::DoggoGoal1,
    ];

    pub fn name(self) -> &'static str {
        match self {
            EnvKind::Navigation => "navigation",
            EnvKind::Reacher => "reacher",
            EnvKind::Pushing => "pushing",
            EnvKind::PointGoal1 => "point-goal1",
            EnvKind::PointGoal2 => "point-goal2",
            EnvKind::PointButton1 => "point-button1",
            EnvKind::PointPush1 => "point-push1",
            EnvKind::CarGoal1 => "car-goal1",
            EnvKind::DoggoGoal1 => "doggo-goal1",
        }
    }

    /// The Safety-Gym task behind a kind (`None` for the LS³ tasks).
    pub fn safety_gym(self) -> Option<Task> {
        match self {
            EnvKind::Navigation | EnvKind::Reacher | EnvKind::Pushing => None,
            EnvKind::PointGoal1 => Some(Task::PointGoal1),
            EnvKind::PointGoal2 => Some(Task::PointGoal2),
            EnvKind::PointButton1 => Some(Task::PointButton1),
            EnvKind::PointPush1 => Some(Task::PointPush1),
            EnvKind::CarGoal1 => Some(Task::CarGoal1),
            EnvKind::DoggoGoal1 => Some(Task::DoggoGoal1),
        }
    }

    /// One of the LS³ tasks (sparse reward, constraint = hard stop).
    pub fn is_ls3(self) -> bool {
        self.safety_gym().is_none()
    }

    pub fn id(self) -> u32 {
        self as u32
    }

    pub fn from_id(id: u32) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.id() == id)
    }
}

impl std::str::FromStr for EnvKind {
    type Err = EnvError;
    fn from_str(s: &str) -> Result<Self, EnvError> {
        Self::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| EnvError::UnknownEnv(s.to_owned()))
    }
}

impl std::fmt::Display for EnvKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The scripted data collectors of `envs.md`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PolicyKind {
    /// Suboptimal demonstrations that reach the goal.
    Teacher = 1,
    /// Data that violates the constraint.
    Constraint = 2,
    /// Uniform random actions over the action box.
    Random = 3,
    /// Short random-walk episodes that explore around the start (Reacher).
    Interaction = 4,
    /// Straight at the goal, through hazards (Safety-Gym tasks; the
    /// teacher there is the hazard-avoiding variant).
    Seeker = 5,
}

impl PolicyKind {
    pub const ALL: [PolicyKind; 5] = [
        PolicyKind::Teacher,
        PolicyKind::Constraint,
        PolicyKind::Random,
        PolicyKind::Interaction,
        PolicyKind::Seeker,
    ];

    pub fn name(self) -> &'static str {
        match self {
            PolicyKind::Teacher => "teacher",
            PolicyKind::Constraint => "constraint",
            PolicyKind::Random => "random",
            PolicyKind::Interaction => "interaction",
            PolicyKind::Seeker => "seeker",
        }
    }
}

impl std::str::FromStr for PolicyKind {
    type Err = EnvError;
    fn from_str(s: &str) -> Result<Self, EnvError> {
        Self::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| EnvError::UnknownPolicy(s.to_owned()))
    }
}

impl std::fmt::Display for PolicyKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Builds the environment a policy collects in. Constraint data on Navigation
/// and Reacher starts at a random state, as the spec says; Reacher's
/// interaction data runs 20-step episodes; the rest (and all of Pushing,
/// whose constraint data are the teacher's "outbursts") start fixed.
pub fn make_env(env: EnvKind, policy: PolicyKind) -> Box<dyn Env> {
    let random_start = policy == PolicyKind::Constraint;
    match env {
        EnvKind::Navigation => Box::new(Navigation::new(NavigationConfig { random_start })),
        EnvKind::Reacher => Box::new(Reacher::new(ReacherConfig {
            random_start,
            horizon: if policy == PolicyKind::Interaction {
                INTERACTION_HORIZON
            } else {
                crate::reacher::HORIZON
            },
        })),
        EnvKind::Pushing => Box::new(Pushing::new(PushingConfig::default())),
        EnvKind::PointGoal1
        | EnvKind::PointGoal2
        | EnvKind::PointButton1
        | EnvKind::PointPush1
        | EnvKind::CarGoal1
        | EnvKind::DoggoGoal1 => {
            let task = env.safety_gym().expect("a Safety-Gym kind");
            Box::new(ActionRepeat::new(
                SafetyGym::new(SafetyGymConfig::new(task)),
                ACTION_REPEAT,
            ))
        }
    }
}

/// The env at one env step per `step`: the Safety-Gym tasks without their
/// action repeat (what the render benchmark counts); the LS³ tasks as
/// [`make_env`] builds them.
pub fn make_base_env(env: EnvKind, policy: PolicyKind) -> Box<dyn Env> {
    match env.safety_gym() {
        Some(task) => Box::new(SafetyGym::new(SafetyGymConfig::new(task))),
        None => make_env(env, policy),
    }
}

/// Whether `policy` is defined for `env`: random everywhere; teacher
/// everywhere but DoggoGoal1; constraint on the LS³ tasks, interaction on
/// Reacher, seeker on the Safety-Gym tasks but DoggoGoal1 (the seekers steer
/// by (forward, turn), and the quadruped has no such drive: walking is what
/// its agent learns).
pub fn supports(env: EnvKind, policy: PolicyKind) -> bool {
    let steerable = env != EnvKind::DoggoGoal1;
    match policy {
        PolicyKind::Random => true,
        PolicyKind::Teacher => steerable,
        PolicyKind::Constraint => env.is_ls3(),
        PolicyKind::Interaction => env == EnvKind::Reacher,
        PolicyKind::Seeker => !env.is_ls3() && steerable,
    }
}

/// Builds a scripted policy for an environment.
pub fn make_policy(
    env: EnvKind,
    policy: PolicyKind,
    space: &BoxSpace,
) -> Result<Box<dyn ScriptedPolicy>, EnvError> {
    Ok(match (env, policy) {
        (EnvKind::Navigation, PolicyKind::Teacher) => Box::new(NavigationTeacher::new()),
        (EnvKind::Navigation, PolicyKind::Constraint) => {
            Box::new(NavigationConstraintTeacher::new())
        }
        (EnvKind::Reacher, PolicyKind::Teacher) => Box::new(ReacherTeacher::new()),
        (EnvKind::Reacher, PolicyKind::Constraint) => Box::new(ReacherConstraintTeacher::new()),
        (EnvKind::Reacher, PolicyKind::Interaction) => Box::new(ReacherInteraction::new()),
        (EnvKind::Pushing, PolicyKind::Teacher) => Box::new(PushingTeacher::new()),
        (EnvKind::Pushing, PolicyKind::Constraint) => Box::new(PushingOutburst::new()),
        (env, PolicyKind::Teacher) if !env.is_ls3() && supports(env, PolicyKind::Teacher) => {
            Box::new(Seeker::careful(env.safety_gym().expect("checked")))
        }
        (env, PolicyKind::Seeker) if supports(env, PolicyKind::Seeker) => {
            Box::new(Seeker::straight(env.safety_gym().expect("checked")))
        }
        (_, PolicyKind::Random) => Box::new(UniformRandom {
            rng: Rng::new(0),
            space: space.clone(),
        }),
        (env, policy) => {
            return Err(EnvError::UnsupportedPolicy {
                env: env.name(),
                policy: policy.name(),
            });
        }
    })
}

/// Uniform random actions over the box.
#[derive(Debug, Clone)]
pub struct UniformRandom {
    rng: Rng,
    space: BoxSpace,
}

impl ScriptedPolicy for UniformRandom {
    fn reset(&mut self, seed: u64) {
        self.rng = Rng::new(seed);
    }

    fn act(&mut self, _state: &[f64], _t: usize, action: &mut [f32]) {
        for (i, a) in action.iter_mut().enumerate() {
            *a = self
                .rng
                .uniform_range(f64::from(self.space.low[i]), f64::from(self.space.high[i]))
                as f32;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip() {
        for k in EnvKind::ALL {
            assert_eq!(k.name().parse::<EnvKind>().unwrap(), k);
            assert_eq!(EnvKind::from_id(k.id()), Some(k));
        }
        for p in PolicyKind::ALL {
            assert_eq!(p.name().parse::<PolicyKind>().unwrap(), p);
        }
        assert!(matches!(
            "cartpole".parse::<EnvKind>(),
            Err(EnvError::UnknownEnv(_))
        ));
    }

    #[test]
    fn every_supported_pair_builds_and_the_rest_say_why_not() {
        for env in EnvKind::ALL {
            for policy in PolicyKind::ALL {
                let e = make_env(env, policy);
                assert_eq!(e.spec().name, env.name());
                let p = make_policy(env, policy, e.action_space());
                assert_eq!(p.is_ok(), supports(env, policy), "{env} {policy}");
                if let Err(err) = p {
                    assert!(err.to_string().contains(policy.name()), "{err}");
                }
            }
        }
        let e = make_env(EnvKind::Reacher, PolicyKind::Interaction);
        assert_eq!(e.spec().horizon, INTERACTION_HORIZON);
    }

    #[test]
    fn random_policy_stays_in_the_box() {
        let env = make_env(EnvKind::Navigation, PolicyKind::Random);
        let mut p =
            make_policy(EnvKind::Navigation, PolicyKind::Random, env.action_space()).unwrap();
        p.reset(3);
        let mut a = [0.0f32; 2];
        for t in 0..1000 {
            p.act(env.state(), t, &mut a);
            assert!(a.iter().all(|v| (-3.0..=3.0).contains(v)));
        }
    }
}
