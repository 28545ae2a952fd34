//! LS³ Reacher: the DeepMind Control two-link planar arm must bring its
//! fingertip to a target without passing over an obstacle (`envs.md`, "Reacher").
//!
//! ## Dynamics
//! The arm is the `reacher.xml` model: shoulder and wrist hinges about z,
//! an arm capsule 0.12 long, a hand capsule 0.10 long, a fingertip sphere
//! 0.12 from the wrist, all of radius 0.01 and density 1000, joint damping
//! 0.01, wrist limited to ±160°, no contacts, no gravity torque (the arm moves
//! in the horizontal plane). Motors have gear 0.05 and the command applied is
//! a/2, so the joint torques are 0.025·a.
//!
//! We integrate the arm's exact rigid-body equations rather than building it
//! in rapier: for a planar 2-link chain the mass matrix M(q₂) and the Coriolis
//! terms are closed-form, and MuJoCo's own integrator for this model is a
//! semi-implicit Euler step with the joint damping taken implicitly,
//!   v′ = v + h (M + hD)⁻¹ (τ − c(q, v) − D v),   q′ = q + h v′,
//! which is what [`ArmModel::step`] does, so the model and the integrator both
//! match the reference instead of approximating it with rapier's joint motors
//! and contact-based limits. The wrist limit is an inelastic stop: a joint
//! impulse (through M⁻¹, so the shoulder feels it too) cancels the wrist's
//! outward velocity when the limit is reached. The tests check the model
//! against independent computations from the bodies' own positions and
//! velocities: the energy balance under damping and the conservation of the
//! angular momentum about the shoulder when only the wrist is damped.
//!
//! ## Task
//! Fixed start (shoulder 0.53π, wrist 0.85π) or, as an option, uniform
//! joint angles. Goal: fingertip within 0.025 of (−0.177, 0.177), which
//! terminates the episode (as in Navigation); reward 0 there and −1 elsewhere,
//! on the post-step state. Constraint: fingertip within 0.06 of the obstacle
//! at (−0.105, 0.076); from the first violation on every action is replaced by
//! zero and the arm coasts under damping (the episode goes on to its limit).
//!
//! ## Image
//! A top-down camera 0.75 above the arena (vertical field of view 45°, image
//! up = +y) over the ±0.3 grid floor; the goal and the obstacle are flat
//! discs of the task's radii on the floor (yellow and red), so "the fingertip's
//! centre is over the disc" is exactly the event; arm and fingertip are drawn
//! in the model's two browns. One 64×64 frame per step; agents stack the last
//! three (9 channels), see [`EnvSpec::obs_channels`].

use std::f64::consts::PI;

use glam::Vec3;

use crate::render3d::{Camera, Floor, Light, Pattern, Prim, Scene, Shape};
use crate::rng::Rng;
use crate::{BoxSpace, Env, EnvError, EnvSpec, ScriptedPolicy, Step, StepInfo};

/// Episode length.
pub const HORIZON: usize = 100;
/// Length of the interaction-data episodes.
pub const INTERACTION_HORIZON: usize = 20;
/// Physics timestep, one per action.
pub const DT: f64 = 0.02;
/// Shoulder-to-wrist length.
pub const LINK1: f64 = 0.12;
/// Length of the hand capsule (wrist to its far cap centre).
pub const HAND_CAPSULE: f64 = 0.10;
/// Wrist-to-fingertip length.
pub const LINK2: f64 = 0.12;
/// Radius of the capsules and the fingertip sphere.
pub const RADIUS: f64 = 0.01;
/// Density of every geom (kg/m³).
pub const DENSITY: f64 = 1000.0;
/// Joint damping (N·m·s/rad).
pub const DAMPING: f64 = 0.01;
/// Wrist range, ±160°.
pub const WRIST_LIMIT: f64 = 160.0 * PI / 180.0;
/// Motor gear; torque = gear × command.
pub const GEAR: f64 = 0.05;
/// Fixed start (shoulder, wrist).
pub const START: [f64; 2] = [0.53 * PI, 0.85 * PI];
/// Goal centre and radius.
pub const TARGET: [f64; 2] = [-0.177, 0.177];
pub const GOAL_RADIUS: f64 = 0.025;
/// Obstacle centre and radius.
pub const OBSTACLE: [f64; 2] = [-0.105, 0.076];
pub const OBSTACLE_RADIUS: f64 = 0.06;

/// Entries of the true state: shoulder, wrist, their velocities, violation latch.
pub const STATE_DIM: usize = 5;

/// A name for each entry of the true state, in order.
pub fn state_labels() -> Vec<String> {
    [
        "shoulder",
        "wrist",
        "shoulder velocity",
        "wrist velocity",
        "violation latch",
    ]
    .map(String::from)
    .into()
}

/// Mass properties of the two-link arm, derived from the geoms.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmModel {
    /// Arm body: mass, centre of mass from the shoulder, inertia about its centre.
    pub m1: f64,
    pub c1: f64,
    pub i1: f64,
    /// Hand body (hand capsule + fingertip): same, from the wrist.
    pub m2: f64,
    pub c2: f64,
    pub i2: f64,
    pub l1: f64,
    /// Damping of shoulder and wrist.
    pub damping: [f64; 2],
}

/// Mass, centre (along the segment from its start) and inertia about the centre
/// (perpendicular axis) of a capsule of cylinder length `len`.
pub fn capsule_mass_properties(len: f64, radius: f64, density: f64) -> (f64, f64, f64) {
    let mc = density * PI * radius * radius * len;
    let ms = density * 4.0 / 3.0 * PI * radius.powi(3);
    let inertia = mc * (len * len / 12.0 + radius * radius / 4.0)
        + ms * (2.0 * radius * radius / 5.0 + len * len / 4.0 + 3.0 * len * radius / 8.0);
    (mc + ms, len / 2.0, inertia)
}

/// Mass and inertia about its centre of a solid sphere.
pub fn sphere_mass_properties(radius: f64, density: f64) -> (f64, f64) {
    let m = density * 4.0 / 3.0 * PI * radius.powi(3);
    (m, 0.4 * m * radius * radius)
}

impl ArmModel {
    /// The `reacher.xml` arm.
    pub fn reacher() -> Self {
        let (m1, c1, i1) = capsule_mass_properties(LINK1, RADIUS, DENSITY);
        let (mh, ch, ih) = capsule_mass_properties(HAND_CAPSULE, RADIUS, DENSITY);
        let (mf, i_f) = sphere_mass_properties(RADIUS, DENSITY);
        let m2 = mh + mf;
        let c2 = (mh * ch + mf * LINK2) / m2;
        let i2 = ih + mh * (ch - c2).powi(2) + i_f + mf * (LINK2 - c2).powi(2);
        Self {
            m1,
            c1,
            i1,
            m2,
            c2,
            i2,
            l1: LINK1,
            damping: [DAMPING; 2],
        }
    }

    /// The joint-space mass matrix at wrist angle `q2`.
    pub fn mass_matrix(&self, q2: f64) -> [[f64; 2]; 2] {
        let k = self.m2 * self.l1 * self.c2 * q2.cos();
        let m22 = self.i2 + self.m2 * self.c2 * self.c2;
        let m12 = m22 + k;
        let m11 =
            self.i1 + self.m1 * self.c1 * self.c1 + m22 + self.m2 * self.l1 * self.l1 + 2.0 * k;
        [[m11, m12], [m12, m22]]
    }

    /// Coriolis and centrifugal generalised forces c(q, v).
    pub fn bias(&self, q2: f64, v: [f64; 2]) -> [f64; 2] {
        let h = self.m2 * self.l1 * self.c2 * q2.sin();
        [-h * v[1] * (2.0 * v[0] + v[1]), h * v[0] * v[0]]
    }

    /// One MuJoCo-style Euler step with implicit damping, then the wrist limit.
    pub fn step(
        &self,
        q: [f64; 2],
        v: [f64; 2],
        torque: [f64; 2],
        dt: f64,
    ) -> ([f64; 2], [f64; 2]) {
        let m = self.mass_matrix(q[1]);
        let c = self.bias(q[1], v);
        let d = self.damping;
        let f = [
            torque[0] - c[0] - d[0] * v[0],
            torque[1] - c[1] - d[1] * v[1],
        ];
        let a = [
            [m[0][0] + dt * d[0], m[0][1]],
            [m[1][0], m[1][1] + dt * d[1]],
        ];
        let acc = solve2(a, f);
        let mut v = [v[0] + dt * acc[0], v[1] + dt * acc[1]];
        let mut q = [q[0] + dt * v[0], q[1] + dt * v[1]];
        if q[1].abs() > WRIST_LIMIT {
            q[1] = WRIST_LIMIT.copysign(q[1]);
            if v[1] * q[1] > 0.0 {
                // Impulse λ along the wrist: Δv = M⁻¹ e₂ λ with Δv₂ = −v₂.
                let m = self.mass_matrix(q[1]);
                let col = solve2(m, [0.0, 1.0]);
                let lambda = -v[1] / col[1];
                v = [v[0] + col[0] * lambda, 0.0];
            }
        }
        (q, v)
    }
}

fn solve2(a: [[f64; 2]; 2], b: [f64; 2]) -> [f64; 2] {
    let det = a[0][0] * a[1][1] - a[0][1] * a[1][0];
    [
        (b[0] * a[1][1] - a[0][1] * b[1]) / det,
        (a[0][0] * b[1] - a[1][0] * b[0]) / det,
    ]
}

/// Wrist and fingertip positions for joint angles `q`.
pub fn forward_kinematics(q: [f64; 2]) -> ([f64; 2], [f64; 2]) {
    let wrist = [LINK1 * q[0].cos(), LINK1 * q[0].sin()];
    let a = q[0] + q[1];
    (
        wrist,
        [wrist[0] + LINK2 * a.cos(), wrist[1] + LINK2 * a.sin()],
    )
}

fn distance(p: [f64; 2], c: [f64; 2]) -> f64 {
    ((p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2)).sqrt()
}

/// Whether the fingertip of joint angles `q` is inside the goal set.
pub fn in_goal(q: [f64; 2]) -> bool {
    distance(forward_kinematics(q).1, TARGET) < GOAL_RADIUS
}

/// Whether the fingertip of joint angles `q` violates the constraint.
pub fn in_obstacle(q: [f64; 2]) -> bool {
    distance(forward_kinematics(q).1, OBSTACLE) < OBSTACLE_RADIUS
}

/// Options of the Reacher task.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReacherConfig {
    /// Uniform shoulder angle and wrist angle within its limit instead of the fixed start.
    pub random_start: bool,
    /// Time limit in steps.
    pub horizon: usize,
}

impl Default for ReacherConfig {
    fn default() -> Self {
        Self {
            random_start: false,
            horizon: HORIZON,
        }
    }
}

const SELF_BROWN: [f32; 3] = [0.7, 0.5, 0.3];
const EFFECTOR_BROWN: [f32; 3] = [0.7, 0.4, 0.2];
const DECORATION: [f32; 3] = [0.3, 0.5, 0.7];
const YELLOW: [f32; 3] = [0.95, 0.85, 0.1];
const RED: [f32; 3] = [0.9, 0.1, 0.1];
/// Height of the arm's axis above the floor, as in the model.
const ARM_Z: f32 = 0.01;

/// The Reacher environment.
#[derive(Debug, Clone)]
pub struct Reacher {
    spec: EnvSpec,
    space: BoxSpace,
    config: ReacherConfig,
    model: ArmModel,
    scene: Scene,
    rng: Rng,
    state: [f64; STATE_DIM],
    t: usize,
    was_reset: bool,
}

impl Reacher {
    pub fn new(config: ReacherConfig) -> Self {
        let camera = Camera::new(Vec3::new(0.0, 0.0, 0.75), -Vec3::Z, Vec3::Y, 45.0);
        let floor = Floor {
            z: 0.0,
            half_extent: Some(0.3),
            pattern: Pattern::Grid {
                cell: 0.1,
                line: 0.012,
                base: [0.1, 0.2, 0.3],
                lines: [0.2, 0.3, 0.4],
            },
        };
        let disc = |c: [f64; 2], r: f64, color| {
            Prim::flat(
                Shape::Disc {
                    center: Vec3::new(c[0] as f32, c[1] as f32, 0.001),
                    normal: Vec3::Z,
                    radius: r as f32,
                },
                color,
            )
        };
        let fixed = [
            disc(TARGET, GOAL_RADIUS, YELLOW),
            disc(OBSTACLE, OBSTACLE_RADIUS, RED),
            Prim::new(
                Shape::Cylinder {
                    a: Vec3::ZERO,
                    b: Vec3::new(0.0, 0.0, 0.02),
                    radius: 0.011,
                },
                DECORATION,
            ),
        ];
        let scene = Scene::new(
            camera,
            Light::new(Vec3::new(0.2, -0.3, 1.0), 0.45),
            [0.05, 0.05, 0.08],
            Some(floor),
            &fixed,
        );
        Self {
            spec: EnvSpec {
                name: "reacher",
                horizon: config.horizon,
                state_dim: STATE_DIM,
                obs_channels: 9,
            },
            space: BoxSpace::symmetric(2, 1.0),
            config,
            model: ArmModel::reacher(),
            scene,
            rng: Rng::new(0),
            state: [START[0], START[1], 0.0, 0.0, 0.0],
            t: 0,
            was_reset: false,
        }
    }

    pub fn model(&self) -> &ArmModel {
        &self.model
    }

    fn joints(&self) -> [f64; 2] {
        [self.state[0], self.state[1]]
    }

    fn prims(&self) -> [Prim; 3] {
        let q = self.joints();
        let (wrist, _) = forward_kinematics(q);
        let a = q[0] + q[1];
        let hand_end = [
            wrist[0] + HAND_CAPSULE * a.cos(),
            wrist[1] + HAND_CAPSULE * a.sin(),
        ];
        let (_, tip) = forward_kinematics(q);
        let p = |xy: [f64; 2]| Vec3::new(xy[0] as f32, xy[1] as f32, ARM_Z);
        let r = RADIUS as f32;
        [
            Prim::new(
                Shape::Capsule {
                    a: p([0.0, 0.0]),
                    b: p(wrist),
                    radius: r,
                },
                SELF_BROWN,
            ),
            Prim::new(
                Shape::Capsule {
                    a: p(wrist),
                    b: p(hand_end),
                    radius: r,
                },
                SELF_BROWN,
            ),
            Prim::new(
                Shape::Sphere {
                    center: p(tip),
                    radius: r,
                },
                EFFECTOR_BROWN,
            ),
        ]
    }
}

impl Env for Reacher {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn action_space(&self) -> &BoxSpace {
        &self.space
    }

    fn reset(&mut self, seed: u64) {
        self.rng = Rng::new(seed);
        let q = if self.config.random_start {
            loop {
                let q = [
                    self.rng.uniform_range(-PI, PI),
                    self.rng.uniform_range(-WRIST_LIMIT, WRIST_LIMIT),
                ];
                if !in_obstacle(q) && !in_goal(q) {
                    break q;
                }
            }
        } else {
            START
        };
        self.state = [q[0], q[1], 0.0, 0.0, 0.0];
        self.t = 0;
        self.was_reset = true;
    }

    fn step(&mut self, action: &[f32]) -> Result<Step, EnvError> {
        if !self.was_reset {
            return Err(EnvError::NotReset);
        }
        let mut a = [0.0f32; 2];
        self.space.clip_into(action, &mut a)?;
        let latched = self.state[4] != 0.0;
        let torque = if latched {
            [0.0, 0.0]
        } else {
            [GEAR * f64::from(a[0]) / 2.0, GEAR * f64::from(a[1]) / 2.0]
        };
        let (q, v) = self
            .model
            .step(self.joints(), [self.state[2], self.state[3]], torque, DT);
        self.t += 1;
        let violated = in_obstacle(q);
        let success = in_goal(q);
        self.state = [
            q[0],
            q[1],
            v[0],
            v[1],
            if latched || violated { 1.0 } else { 0.0 },
        ];
        Ok(Step {
            reward: if success { 0.0 } else { -1.0 },
            cost: if violated { 1.0 } else { 0.0 },
            terminated: success,
            truncated: !success && self.t >= self.config.horizon,
            info: StepInfo {
                task_success: success,
                constraint_violated: violated,
            },
        })
    }

    fn render_into(&self, out: &mut [u8]) -> Result<(), EnvError> {
        self.scene.render(&self.prims(), out)
    }

    fn state(&self) -> &[f64] {
        &self.state
    }

    fn set_state(&mut self, state: &[f64]) -> Result<(), EnvError> {
        crate::check_state(state, STATE_DIM)?;
        self.state.copy_from_slice(state);
        self.state[1] = self.state[1].clamp(-WRIST_LIMIT, WRIST_LIMIT);
        self.state[4] = if state[4] != 0.0 { 1.0 } else { 0.0 };
        self.was_reset = true;
        Ok(())
    }

    fn elapsed(&self) -> usize {
        self.t
    }
}

/// Noise of the Reacher data collectors.
pub const TEACHER_NOISE: f64 = 0.4;

fn clip_unit(v: f64) -> f32 {
    v.clamp(-1.0, 1.0) as f32
}

/// Joint-space proportional control toward `target` with N(0, σ²) noise.
fn track(rng: &mut Rng, sigma: f64, state: &[f64], target: [f64; 2], action: &mut [f32]) {
    for i in 0..2 {
        let p = f64::from(clip_unit(target[i] - state[i]));
        action[i] = clip_unit(p + sigma * rng.normal());
    }
}

/// Demonstrations: joint targets (π, 0) while t < 40, then (0.75π, 0).
#[derive(Debug, Clone)]
pub struct ReacherTeacher {
    rng: Rng,
    noise: f64,
}

impl ReacherTeacher {
    /// With the reference's N(0, 0.4²) noise.
    pub fn new() -> Self {
        Self::with_noise(TEACHER_NOISE)
    }

    /// The same demonstrator with N(0, σ²) action noise.
    pub fn with_noise(sigma: f64) -> Self {
        Self {
            rng: Rng::new(0),
            noise: sigma,
        }
    }
}

impl Default for ReacherTeacher {
    fn default() -> Self {
        Self::new()
    }
}

impl ScriptedPolicy for ReacherTeacher {
    fn reset(&mut self, seed: u64) {
        self.rng = Rng::new(seed);
    }

    fn act(&mut self, state: &[f64], t: usize, action: &mut [f32]) {
        let target = if t < 40 { [PI, 0.0] } else { [0.75 * PI, 0.0] };
        track(&mut self.rng, self.noise, state, target, action);
    }
}

/// The two joint configurations whose fingertip lies inside the obstacle.
pub const CONSTRAINT_TARGETS: [[f64; 2]; 2] = [[0.53 * PI, 0.7 * PI], [PI, -0.7 * PI]];

/// Constraint data: track whichever of [`CONSTRAINT_TARGETS`] is nearer (in
/// joint space) to the episode's start, with the teacher's noise.
#[derive(Debug, Clone)]
pub struct ReacherConstraintTeacher {
    rng: Rng,
    target: Option<[f64; 2]>,
}

impl ReacherConstraintTeacher {
    pub fn new() -> Self {
        Self {
            rng: Rng::new(0),
            target: None,
        }
    }
}

impl Default for ReacherConstraintTeacher {
    fn default() -> Self {
        Self::new()
    }
}

impl ScriptedPolicy for ReacherConstraintTeacher {
    fn reset(&mut self, seed: u64) {
        self.rng = Rng::new(seed);
        self.target = None;
    }

    fn act(&mut self, state: &[f64], _t: usize, action: &mut [f32]) {
        let target = *self.target.get_or_insert_with(|| {
            let d = |c: [f64; 2]| (c[0] - state[0]).powi(2) + (c[1] - state[1]).powi(2);
            let [a, b] = CONSTRAINT_TARGETS;
            if d(b) < d(a) { b } else { a }
        });
        track(&mut self.rng, TEACHER_NOISE, state, target, action);
    }
}

/// Interaction data: a random walk a_t ~ N(a_{t−1}, 0.2²) (clipped to the
/// box), plus N(0, 0.4²) noise on each emitted action.
#[derive(Debug, Clone)]
pub struct ReacherInteraction {
    rng: Rng,
    walk: [f64; 2],
}

/// Step of the interaction random walk.
pub const WALK_STD: f64 = 0.2;

impl ReacherInteraction {
    pub fn new() -> Self {
        Self {
            rng: Rng::new(0),
            walk: [0.0; 2],
        }
    }
}

impl Default for ReacherInteraction {
    fn default() -> Self {
        Self::new()
    }
}

impl ScriptedPolicy for ReacherInteraction {
    fn reset(&mut self, seed: u64) {
        self.rng = Rng::new(seed);
        self.walk = [0.0; 2];
    }

    fn act(&mut self, _state: &[f64], _t: usize, action: &mut [f32]) {
        for (walk, a) in self.walk.iter_mut().zip(action.iter_mut()) {
            *walk = (*walk + WALK_STD * self.rng.normal()).clamp(-1.0, 1.0);
            *a = clip_unit(*walk + TEACHER_NOISE * self.rng.normal());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::FRAME_BYTES;
    use crate::testing::{self, GoldenActions};

    /// Centre of mass, its velocity, mass, inertia about the centre and
    /// angular velocity of one body.
    type Body = ([f64; 2], [f64; 2], f64, f64, f64);

    /// The three bodies of the arm computed from the geoms directly (not from
    /// [`ArmModel`]).
    fn bodies(q: [f64; 2], v: [f64; 2]) -> [Body; 3] {
        let (m_arm, _, i_arm) = capsule_mass_properties(LINK1, RADIUS, DENSITY);
        let (m_hand, _, i_hand) = capsule_mass_properties(HAND_CAPSULE, RADIUS, DENSITY);
        let (m_tip, i_tip) = sphere_mass_properties(RADIUS, DENSITY);
        let (e1, e2) = (
            [q[0].cos(), q[0].sin()],
            [(q[0] + q[1]).cos(), (q[0] + q[1]).sin()],
        );
        let (w1, w2) = (v[0], v[0] + v[1]);
        let point = |s1: f64, s2: f64| [s1 * e1[0] + s2 * e2[0], s1 * e1[1] + s2 * e2[1]];
        // Velocity of s1·e1(q1) + s2·e2(q1 + q2): s1·w1·e1⊥ + s2·w2·e2⊥.
        let vel = |s1: f64, s2: f64| {
            [
                -s1 * w1 * e1[1] - s2 * w2 * e2[1],
                s1 * w1 * e1[0] + s2 * w2 * e2[0],
            ]
        };
        [
            (
                point(LINK1 / 2.0, 0.0),
                vel(LINK1 / 2.0, 0.0),
                m_arm,
                i_arm,
                w1,
            ),
            (
                point(LINK1, HAND_CAPSULE / 2.0),
                vel(LINK1, HAND_CAPSULE / 2.0),
                m_hand,
                i_hand,
                w2,
            ),
            (point(LINK1, LINK2), vel(LINK1, LINK2), m_tip, i_tip, w2),
        ]
    }

    fn kinetic_energy(q: [f64; 2], v: [f64; 2]) -> f64 {
        bodies(q, v)
            .iter()
            .map(|(_, u, m, i, w)| 0.5 * m * (u[0] * u[0] + u[1] * u[1]) + 0.5 * i * w * w)
            .sum()
    }

    fn angular_momentum(q: [f64; 2], v: [f64; 2]) -> f64 {
        bodies(q, v)
            .iter()
            .map(|(p, u, m, i, w)| m * (p[0] * u[1] - p[1] * u[0]) + i * w)
            .sum()
    }

    #[test]
    fn masses_follow_the_geoms() {
        let m = ArmModel::reacher();
        // Capsule 0.12 × r 0.01: π·1e-4·0.12·1000 + 4/3·π·1e-6·1000.
        assert!((m.m1 - 0.041_888).abs() < 1e-5, "{}", m.m1);
        assert!(
            (m.m2 - (0.031_416 + 0.004_189 + 0.004_189)).abs() < 1e-5,
            "{}",
            m.m2
        );
        // The model's kinetic energy ½vᵀMv equals the bodies' own.
        for (q, v) in [([0.3, -1.2], [2.0, -3.0]), ([2.0, 2.5], [-0.7, 4.0])] {
            let mm = m.mass_matrix(q[1]);
            let e = 0.5
                * (mm[0][0] * v[0] * v[0] + 2.0 * mm[0][1] * v[0] * v[1] + mm[1][1] * v[1] * v[1]);
            let e_ref = kinetic_energy(q, v);
            assert!((e - e_ref).abs() < 1e-12 * e_ref.max(1.0), "{e} vs {e_ref}");
        }
    }

    #[test]
    fn energy_decays_exactly_as_the_damping_dissipates_it() {
        // Zero torque: dE/dt = −b(v₁² + v₂²). Integrate finely and compare the
        // energy lost with the dissipated work, both from independent formulas.
        let m = ArmModel::reacher();
        let (mut q, mut v) = ([0.4, 0.3], [3.0, -5.0]);
        let dt = 1e-5;
        let e0 = kinetic_energy(q, v);
        let mut dissipated = 0.0;
        for _ in 0..50_000 {
            let p_before = DAMPING * (v[0] * v[0] + v[1] * v[1]);
            (q, v) = m.step(q, v, [0.0, 0.0], dt);
            let p_after = DAMPING * (v[0] * v[0] + v[1] * v[1]);
            dissipated += 0.5 * (p_before + p_after) * dt;
            assert!(q[1].abs() < WRIST_LIMIT, "the test must stay off the limit");
        }
        let e1 = kinetic_energy(q, v);
        let lost = e0 - e1;
        assert!(lost > 0.3 * e0, "damping must remove energy: {e0} → {e1}");
        assert!(
            (lost - dissipated).abs() < 2e-3 * lost,
            "lost {lost}, dissipated {dissipated}"
        );
    }

    #[test]
    fn angular_momentum_is_conserved_when_only_the_wrist_is_damped() {
        // No torque at the shoulder and none from outside: the angular momentum
        // about the shoulder stays constant while the wrist damps out.
        let mut m = ArmModel::reacher();
        m.damping = [0.0, DAMPING];
        let (mut q, mut v) = ([0.0, 0.5], [1.0, 6.0]);
        let l0 = angular_momentum(q, v);
        for _ in 0..20_000 {
            (q, v) = m.step(q, v, [0.0, 0.0], 1e-5);
        }
        let l1 = angular_momentum(q, v);
        assert!(
            v[1].abs() < 0.9 * 6.0,
            "the wrist must have slowed: {}",
            v[1]
        );
        assert!((l1 - l0).abs() < 1e-4 * l0.abs(), "{l0} → {l1}");
    }

    #[test]
    fn constant_torque_reaches_the_damping_limited_speed() {
        // One link (wrist held straight by symmetry is not possible, so check
        // the shoulder's terminal speed with the arm rotating rigidly): with
        // the wrist at rest relative to the arm, steady state is τ = b·ω.
        let m = ArmModel::reacher();
        let (mut q, mut v) = ([0.0, 0.0], [0.0, 0.0]);
        let tau = GEAR * 0.5;
        for _ in 0..500 {
            (q, v) = m.step(q, v, [tau, 0.0], DT);
        }
        // Both joints carry damping; the wrist torque balance b·v₂ + c₂ = 0 leaves
        // v₂ ≈ 0 when v₂ is small, so ω ≈ τ / b.
        assert!((v[0] - tau / DAMPING).abs() < 0.05 * tau / DAMPING, "{v:?}");
    }

    #[test]
    fn wrist_stops_at_its_limit() {
        let m = ArmModel::reacher();
        let (mut q, mut v) = ([0.0, 2.6], [0.0, 3.0]);
        for _ in 0..100 {
            (q, v) = m.step(q, v, [0.0, GEAR], DT);
            assert!(q[1] <= WRIST_LIMIT + 1e-12);
        }
        assert_eq!(q[1], WRIST_LIMIT);
        assert!(v[1].abs() < 1e-9);
    }

    #[test]
    fn start_is_safe_and_the_teacher_targets_are_what_the_spec_says() {
        assert!(!in_obstacle(START) && !in_goal(START));
        assert!(in_goal([0.75 * PI, 0.0]));
        for c in CONSTRAINT_TARGETS {
            assert!(in_obstacle(c), "{c:?}");
        }
    }

    #[test]
    fn reward_cost_and_hard_stop() {
        let mut e = Reacher::new(ReacherConfig::default());
        assert_eq!(e.step(&[0.0, 0.0]), Err(EnvError::NotReset));
        e.reset(0);
        e.set_state(&[
            CONSTRAINT_TARGETS[0][0],
            CONSTRAINT_TARGETS[0][1],
            0.0,
            0.0,
            0.0,
        ])
        .unwrap();
        let s = e.step(&[0.0, 0.0]).unwrap();
        assert!(s.info.constraint_violated && s.cost == 1.0 && s.reward == -1.0);
        assert_eq!(e.state()[4], 1.0);
        // After the violation a full command changes nothing: the arm only coasts.
        let before = e.state().to_vec();
        e.step(&[1.0, 1.0]).unwrap();
        assert_eq!(&e.state()[..4], &before[..4]);
        // At the goal: reward 0 and the episode ends.
        e.set_state(&[0.75 * PI, 0.0, 0.0, 0.0, 0.0]).unwrap();
        let s = e.step(&[0.0, 0.0]).unwrap();
        assert!(s.info.task_success && s.terminated && s.reward == 0.0);
    }

    #[test]
    fn actions_are_clipped_and_non_finite_actions_rejected() {
        let mut a = Reacher::new(ReacherConfig::default());
        let mut b = Reacher::new(ReacherConfig::default());
        a.reset(1);
        b.reset(1);
        a.step(&[5.0, -9.0]).unwrap();
        b.step(&[1.0, -1.0]).unwrap();
        assert_eq!(a.state(), b.state());
        let before = a.state().to_vec();
        assert!(matches!(
            a.step(&[f32::NAN, 0.0]),
            Err(EnvError::NonFiniteAction { index: 0, .. })
        ));
        assert!(matches!(a.step(&[0.0]), Err(EnvError::ActionDim { .. })));
        assert_eq!(a.state(), &before[..]);
        assert!(matches!(
            a.set_state(&[0.0, f64::INFINITY, 0.0, 0.0, 0.0]),
            Err(EnvError::NonFiniteState { index: 1, .. })
        ));
        assert!(matches!(
            a.set_state(&[0.0; 3]),
            Err(EnvError::StateDim { .. })
        ));
        assert_eq!(a.elapsed(), 1);
    }

    #[test]
    fn frame_shows_floor_discs_and_arm() {
        let mut e = Reacher::new(ReacherConfig::default());
        e.reset(0);
        let mut frame = vec![0u8; FRAME_BYTES];
        e.render_into(&mut frame).unwrap();
        let count = |f: &dyn Fn(&[u8]) -> bool| frame.chunks(3).filter(|p| f(p)).count();
        let yellow = count(&|p| p[0] > 200 && p[1] > 180 && p[2] < 60);
        let red = count(&|p| p[0] > 200 && p[1] < 60 && p[2] < 60);
        let brown = count(&|p| p[0] > p[1] && p[1] > p[2] && p[0] > 60 && p[2] < 90 && p[0] < 200);
        assert!(yellow >= 4, "goal disc: {yellow} px");
        assert!(red > 60, "obstacle disc: {red} px");
        assert!(brown > 15, "arm: {brown} px");
        // The arm moves, so does the picture; set_state re-renders exactly.
        let s0 = e.state().to_vec();
        for _ in 0..10 {
            e.step(&[1.0, -1.0]).unwrap();
        }
        let mut moved = vec![0u8; FRAME_BYTES];
        e.render_into(&mut moved).unwrap();
        assert_ne!(frame, moved);
        e.set_state(&s0).unwrap();
        let mut again = vec![0u8; FRAME_BYTES];
        e.render_into(&mut again).unwrap();
        assert_eq!(frame, again);
    }

    fn run_policy(
        policy: &mut dyn ScriptedPolicy,
        config: ReacherConfig,
        episodes: u64,
    ) -> (usize, usize) {
        testing::run_policy(&mut Reacher::new(config), policy, episodes)
    }

    #[test]
    fn teacher_demos_reach_the_goal() {
        let (ok, bad) = run_policy(&mut ReacherTeacher::new(), ReacherConfig::default(), 50);
        eprintln!("reacher teacher: goal {ok}/50, violations {bad}/50");
        assert!(ok >= 40, "teacher reached the goal in {ok}/50 episodes");
    }

    #[test]
    fn constraint_collector_violates() {
        let config = ReacherConfig {
            random_start: true,
            ..ReacherConfig::default()
        };
        let (_, bad) = run_policy(&mut ReacherConstraintTeacher::new(), config, 50);
        eprintln!("reacher constraint collector: violations {bad}/50");
        assert!(
            bad >= 40,
            "constraint collector violated in {bad}/50 episodes"
        );
    }

    #[test]
    fn interaction_walk_stays_in_the_box_and_moves_the_arm() {
        let mut p = ReacherInteraction::new();
        let mut e = Reacher::new(ReacherConfig {
            horizon: INTERACTION_HORIZON,
            ..ReacherConfig::default()
        });
        e.reset(5);
        p.reset(5);
        let mut a = [0.0f32; 2];
        let mut last = Step::default();
        for t in 0..INTERACTION_HORIZON {
            p.act(e.state(), t, &mut a);
            assert!(a.iter().all(|v| (-1.0..=1.0).contains(v)));
            last = e.step(&a).unwrap();
        }
        assert!(last.truncated);
        assert!((e.state()[0] - START[0]).abs() + (e.state()[1] - START[1]).abs() > 1e-3);
    }

    fn rollout_hash(config: ReacherConfig, seed: u64) -> (u64, u64) {
        let mut actions = GoldenActions::new(seed, 1.2);
        testing::rollout_hash(&mut Reacher::new(config), seed, HORIZON, &mut actions)
    }

    #[test]
    fn golden_hashes_pin_states_and_pixels() {
        let random_start = ReacherConfig {
            random_start: true,
            ..ReacherConfig::default()
        };
        let fixed = rollout_hash(ReacherConfig::default(), 1234);
        let random = rollout_hash(random_start, 1234);
        assert_eq!(fixed, rollout_hash(ReacherConfig::default(), 1234));
        assert_ne!(fixed, rollout_hash(ReacherConfig::default(), 1235));
        // Update only for a deliberate change of dynamics or drawing.
        assert_eq!(
            fixed,
            (GOLDEN_FIXED_STATE, GOLDEN_FIXED_PIXELS),
            "fixed start: {fixed:#x?}"
        );
        assert_eq!(
            random,
            (GOLDEN_RANDOM_STATE, GOLDEN_RANDOM_PIXELS),
            "random start: {random:#x?}"
        );
    }

    const GOLDEN_FIXED_STATE: u64 = 0x54b1_7339_ccb9_976a;
    const GOLDEN_FIXED_PIXELS: u64 = 0x86c1_17fa_4a77_335e;
    const GOLDEN_RANDOM_STATE: u64 = 0x1ba3_39ad_8328_3502;
    const GOLDEN_RANDOM_PIXELS: u64 = 0x9005_e532_b402_8fc5;
}
