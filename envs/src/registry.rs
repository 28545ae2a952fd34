//! Environments and scripted policies by name, as the CLI and actors select them.

use crate::episode_end::{EnvOptions, ToHorizon};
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
    make_env_with(env, policy, EnvOptions::default())
}

/// [`make_env`] with a run's [`EnvOptions`]: constraint data from the fixed
/// start where `constraint_random_start` is off, and the LS³ tasks run to
/// their horizon after the goal where `goal_ends_episode` is off.
pub fn make_env_with(env: EnvKind, policy: PolicyKind, options: EnvOptions) -> Box<dyn Env> {
    let random_start = policy == PolicyKind::Constraint && options.constraint_random_start;
    let ls3: Box<dyn Env> = match env {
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
            return Box::new(ActionRepeat::new(
                SafetyGym::new(SafetyGymConfig::new(task)),
                ACTION_REPEAT,
            ));
        }
    };
    if options.goal_ends_episode {
        ls3
    } else {
        Box::new(ToHorizon::new(ls3))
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
    make_policy_with(env, policy, space, None)
}

/// The reference's action noise σ of an LS³ task's demonstrator; `None`
/// for the Safety-Gym tasks, whose teachers steer without noise.
pub fn teacher_noise(env: EnvKind) -> Option<f64> {
    match env {
        EnvKind::Navigation => Some(crate::navigation::TEACHER_NOISE),
        EnvKind::Reacher => Some(crate::reacher::TEACHER_NOISE),
        EnvKind::Pushing => Some(crate::pushing::TEACHER_NOISE),
        _ => None,
    }
}

/// The revision of how `env` draws its frames (1 for every task whose
/// picture never changed): bumped by a change to the picture alone, which
/// leaves states and physics as they were but makes frames recorded before it
/// differ from the ones drawn now. Datasets record it.
pub fn frame_revision(env: EnvKind) -> u32 {
    match env {
        EnvKind::Pushing => crate::pushing::FRAME_REVISION,
        _ => 1,
    }
}

/// The robot's position (x, y) in metres on the floor, read from a true
/// state of `env` ([`crate::Env::state`], as every transition carries it):
/// the Safety-Gym robots' and the Navigation point's; `None` for the arm
/// tasks (Reacher, Pushing) and for a state too short to hold it.
pub fn planar_position(env: EnvKind, state: &[f64]) -> Option<[f64; 2]> {
    let at = match env {
        EnvKind::Navigation => 0,
        EnvKind::Reacher | EnvKind::Pushing => return None,
        _ => crate::safety_gym::idx::ROBOT,
    };
    state.get(at..at + 2).map(|p| [p[0], p[1]])
}

/// A name for each entry of an LS³ task's true state (what
/// [`crate::Env::state`] holds and episodes record); `None` for the
/// Safety-Gym tasks, whose state's length depends on the layout.
pub fn state_labels(env: EnvKind) -> Option<Vec<String>> {
    match env {
        EnvKind::Navigation => Some(vec!["x".into(), "y".into()]),
        EnvKind::Reacher => Some(crate::reacher::state_labels()),
        EnvKind::Pushing => Some(crate::pushing::state_labels()),
        _ => None,
    }
}

/// [`make_policy`], with the LS³ demonstrator's action noise σ set to
/// `teacher_noise` where given (the reference's where `None`). Only an LS³
/// task's teacher has a noise to set; σ must be finite and non-negative.
pub fn make_policy_with(
    env: EnvKind,
    policy: PolicyKind,
    space: &BoxSpace,
    teacher_noise: Option<f64>,
) -> Result<Box<dyn ScriptedPolicy>, EnvError> {
    if let Some(sigma) = teacher_noise {
        if !(env.is_ls3() && policy == PolicyKind::Teacher) {
            return Err(EnvError::NoTeacherNoise {
                env: env.name(),
                policy: policy.name(),
            });
        }
        if !(sigma.is_finite() && sigma >= 0.0) {
            return Err(EnvError::BadTeacherNoise(sigma));
        }
        return Ok(match env {
            EnvKind::Navigation => Box::new(NavigationTeacher::with_noise(sigma)),
            EnvKind::Reacher => Box::new(ReacherTeacher::with_noise(sigma)),
            _ => Box::new(PushingTeacher::with_noise(sigma)),
        });
    }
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
    fn the_planar_position_follows_the_robot() {
        for kind in [EnvKind::PointGoal1, EnvKind::CarGoal1] {
            let mut env = make_env(kind, PolicyKind::Teacher);
            env.reset(3);
            let start = planar_position(kind, env.state()).expect("a robot on the floor");
            let action = vec![1.0f32; env.action_space().dim()];
            for _ in 0..20 {
                env.step(&action).unwrap();
            }
            let end = planar_position(kind, env.state()).unwrap();
            let moved = ((end[0] - start[0]).powi(2) + (end[1] - start[1]).powi(2)).sqrt();
            assert!(moved > 0.01, "{kind:?} moved {moved} m under full throttle");
        }
        let mut nav = make_env(EnvKind::Navigation, PolicyKind::Teacher);
        nav.reset(3);
        let s = nav.state().to_vec();
        assert_eq!(planar_position(EnvKind::Navigation, &s), Some([s[0], s[1]]));
        let reacher = make_env(EnvKind::Reacher, PolicyKind::Teacher);
        assert_eq!(planar_position(EnvKind::Reacher, reacher.state()), None);
    }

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

    /// The spread of a teacher's actions about its noiseless ones, over
    /// one episode's first `steps` states of the env (reset with seed 1).
    fn action_spread(env: EnvKind, noise: Option<f64>, steps: usize) -> f64 {
        let mut e = make_env(env, PolicyKind::Teacher);
        let mut noisy =
            make_policy_with(env, PolicyKind::Teacher, e.action_space(), noise).unwrap();
        let mut clean =
            make_policy_with(env, PolicyKind::Teacher, e.action_space(), Some(0.0)).unwrap();
        e.reset(1);
        noisy.reset(2);
        clean.reset(2);
        let (mut a, mut b) = ([0.0f32; 2], [0.0f32; 2]);
        let mut sq = 0.0;
        for t in 1..=steps {
            noisy.act(e.state(), t, &mut a);
            clean.act(e.state(), t, &mut b);
            sq += a
                .iter()
                .zip(&b)
                .map(|(x, y)| f64::from(x - y).powi(2))
                .sum::<f64>();
        }
        (sq / (2 * steps) as f64).sqrt()
    }

    #[test]
    fn an_ls3_teachers_noise_is_the_references_unless_set() {
        for env in [EnvKind::Navigation, EnvKind::Reacher, EnvKind::Pushing] {
            let sigma = teacher_noise(env).unwrap();
            // With σ = 0 the two policies agree exactly; the reference's σ
            // and a set one show up as the actions' spread (clipping at the
            // box's edge, where the noiseless action saturates, halves the
            // spread of that component).
            assert_eq!(action_spread(env, Some(0.0), 50), 0.0, "{env}");
            let reference = action_spread(env, None, 50);
            assert!(
                (0.4 * sigma..1.2 * sigma).contains(&reference),
                "{env}: {reference} for σ {sigma}"
            );
            let wider = action_spread(env, Some(2.0 * sigma), 50);
            assert!(
                wider > 1.4 * reference,
                "{env}: {wider} against {reference}"
            );
        }
    }

    #[test]
    fn a_teacher_noise_is_refused_where_it_means_nothing() {
        let e = make_env(EnvKind::PointGoal1, PolicyKind::Teacher);
        let err = make_policy_with(
            EnvKind::PointGoal1,
            PolicyKind::Teacher,
            e.action_space(),
            Some(0.1),
        )
        .err()
        .expect("no noise on a Safety-Gym teacher");
        assert!(matches!(err, EnvError::NoTeacherNoise { .. }), "{err}");
        let e = make_env(EnvKind::Pushing, PolicyKind::Constraint);
        let err = make_policy_with(
            EnvKind::Pushing,
            PolicyKind::Constraint,
            e.action_space(),
            Some(0.1),
        )
        .err()
        .expect("the constraint collector keeps its noise");
        assert!(err.to_string().contains("constraint"), "{err}");
        let e = make_env(EnvKind::Pushing, PolicyKind::Teacher);
        for bad in [f64::NAN, -0.1, f64::INFINITY] {
            let err = make_policy_with(
                EnvKind::Pushing,
                PolicyKind::Teacher,
                e.action_space(),
                Some(bad),
            )
            .err()
            .expect("a bad σ is refused");
            assert!(matches!(err, EnvError::BadTeacherNoise(_)), "{err}");
        }
        assert_eq!(teacher_noise(EnvKind::CarGoal1), None);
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

    #[test]
    fn every_ls3_state_entry_has_one_label() {
        for env in EnvKind::ALL {
            let state = make_env(env, PolicyKind::Teacher).state().len();
            match state_labels(env) {
                Some(labels) => {
                    assert!(env.is_ls3(), "{env}");
                    assert_eq!(labels.len(), state, "{env}");
                    let distinct: std::collections::BTreeSet<_> = labels.iter().collect();
                    assert_eq!(distinct.len(), labels.len(), "{env}: a label twice");
                }
                None => assert!(!env.is_ls3(), "{env} has no labels"),
            }
        }
        let pushing = state_labels(EnvKind::Pushing).unwrap();
        assert_eq!(pushing[crate::pushing::VIOLATED_INDEX], "violation latch");
        assert_eq!(pushing[crate::pushing::BLOCK_OFFSET + 1], "block 0 y");
        assert_eq!(pushing[crate::pushing::STATE_DIM - 1], "block 2 wz");
    }
}
