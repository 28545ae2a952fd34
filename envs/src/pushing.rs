//! LS³ Sequential Pushing on rapier3d (`envs.md`, "Sequential Pushing").
//!
//! Three boxes stand in a row on a table; a position-controlled pusher must
//! shove each of them out of the row (|y| > 0.075, |x| < 0.2) without pushing
//! any off the table.
//!
//! World: z up, gravity (0, 0, −9.81). The table is a fixed cuboid whose top
//! is at z = −0.05 (half-size 0.3 × 0.2 × 0.025); a fixed floor at z = −0.8
//! catches a dropped block, so the state stays bounded after a fall. The
//! blocks (half-extents 0.04 × 0.04 × 0.06, 0.5 kg, friction 0.6) start at
//! rest with their centres at z = 0.01, x ∈ {−0.085, 0, 0.085} (5 mm gaps),
//! y = −0.03. There is no start jitter: `reset(seed)` always builds the same
//! layout and the seed is accepted for the common contract only.
//!
//! Pusher: a kinematic, position-based rigid body whose reference point
//! starts at (0, 0.3, 0.08) and moves only in x and y. Its shape is a vertical
//! capsule of radius 0.015 with tips at z = −0.035 (15 mm above the table
//! top) and z = 0.135, a finger longer than the 0.12-tall blocks. Being
//! vertical, it cannot tip a block over its leading edge: as soon as the block
//! leans away, the only contact left is the finger's lowest point, 15 mm above
//! the block's base (μ·h = 0.009 < the 0.04 half-width).
//!
//! The gripper's palm, a yellow 7 × 7 × 3 cm slab on top of the finger
//! ([`PALM_HALF`], [`PALM_Z`]), is drawn but not simulated: it is above the
//! highest point any block can reach (0.094, a block balanced on an edge),
//! so it could never touch one. It is there to be seen (at the start, with
//! the pusher at y = 0.3, it is still above the frame's top edge; it comes
//! into view as the pusher comes forward). The finger alone is
//! about 2 pixels wide in the 64 × 64 frame, and a VAE trained on pixel MSE
//! all but ignores it: at the `cpu` preset's 2 000 VAE steps, a linear probe
//! of the latent read the pusher's x / y along the demonstrations at
//! held-out R² 0.75 / 0.59 without the palm and 0.97 / 0.88 with it
//! (`safepix inspect --state-probe`, RESULTS.md). A planner cannot steer
//! what its latent does not show. The palm is [`FRAME_REVISION`] 2 of this
//! task's frames; datasets record the revision they were drawn with.
//!
//! Action a ∈ [−0.05, 0.05]² moves the pusher's x/y *target*, which is
//! clipped to [−0.4, 0.4]². Over one action period the kinematic body moves
//! *linearly* from where it was to the target (`set_next_kinematic_translation`
//! once per substep), so a held action is a constant pusher velocity with no
//! stop-and-go at period boundaries (a smoothstep profile would stop the
//! pusher every 0.1 s and re-hit the block each period).
//!
//! Physics: one action period is 0.1 s = [`PushingConfig::substeps`] = 10
//! rapier steps of dt = 0.01 s, each with 4 solver iterations (rapier's
//! soft-TGS substeps). At the fastest action (0.5 m/s) the pusher advances
//! 5 mm per physics step, an eighth of a block's half-width, so a contact is
//! at most a few millimetres deep when found. The outcome is insensitive to this choice:
//! halving dt (20 × 0.005 s) or doubling the solver iterations left the
//! teacher's success (200/200) and violation (0/200) counts unchanged, at
//! about 2× and 1.4× the cost. Further settings:
//! - `length_unit` = 0.1: rapier's tolerances are tuned for metre-sized
//!   bodies; this scales them to the 4 cm blocks (slop 0.5 mm, prediction
//!   distance 2 mm) and made steps about a third cheaper than the default 1.0.
//! - Coulomb friction (one friction constraint per contact point) instead of
//!   rapier's default simplified model (one per manifold plus a twist
//!   constraint): with the simplified model pushed blocks crept sideways
//!   into their neighbours and the teacher dragged a pushed block off the
//!   table in 4 of 200 episodes; with Coulomb in none (~15 % dearer).
//! - Contact recycling off: it keeps a pair's contact points while the pair
//!   moved less than `0.05 × length_unit`, which would serve stale points on
//!   bodies this small (a precaution, not a measured failure).
//! - Blocks never sleep, so a [`Env::set_state`] world behaves like a
//!   stepped one.
//!
//! Measured cost (release, this 2-core dev box, Dec 2026): about 130 µs per
//! agent step including the render, of which about 30 µs is the render; the
//! `step_cost` test prints it (`--nocapture`).
//!
//! Episode: T = [`HORIZON`] = 150 steps, truncated at the time limit.
//! Reward 0 when the post-step state is in the goal set, −1 otherwise;
//! reaching the goal terminates the episode. The goal requires every block
//! centre at |y| > 0.075 and |x| < 0.2 *and on the table* (a block dropped off
//! the front edge would otherwise count as pushed out of the row).
//! Constraint: a block's centre is more than 0.2 from its rest height or
//! below the table top. The constraint is a hard stop: after the first
//! violation every action is replaced by zero (the pusher target freezes)
//! and the episode runs on to the time limit; `cost` is 1 on every step whose
//! post-step state violates.
//!
//! True state ([`STATE_DIM`] = 44 entries): pusher x, y; target x, y; the
//! violation latch (0 or 1); then for each block its centre (x, y, z), its
//! rotation quaternion (qx, qy, qz, qw), linear velocity (vx, vy, vz) and
//! angular velocity (wx, wy, wz). [`Env::set_state`] rebuilds the rapier world
//! from it: the frame it renders is exactly the logged one, but rapier's
//! contact warm-start caches are lost, so physics continued from a set state
//! is close to, not bit-identical with, the original continuation.
//!
//! Image: a fixed front camera at (0, −0.65, 0.75), vertical field of view
//! 32°, ray cast by [`crate::render3d`] (table and floor baked into the
//! backdrop, blocks and pusher cast per frame). "Pitched 0.7 rad down" is read
//! as the reference's MuJoCo camera: it starts looking straight down and is
//! rotated 0.7 rad about x toward +y ([`CAMERA_TILT`]), so it looks 0.87 rad
//! below the horizon, at the table's centre. The whole table top is in view,
//! so are blocks pushed forward and a block going over the front edge. (The
//! other reading, 0.7 rad below the horizon, puts the table in the bottom
//! third of the frame and cuts off pushed blocks.)

use glam::{Mat3, Quat, Vec3};
use rapier3d::prelude::{ColliderBuilder, PhysicsWorld, Pose, RigidBodyBuilder, RigidBodyHandle};

use crate::render3d::{Camera, Floor, Light, Pattern, Prim, Scene, Shape};
use crate::rng::Rng;
use crate::{BoxSpace, Env, EnvError, EnvSpec, ScriptedPolicy, Step, StepInfo};

/// Episode length.
pub const HORIZON: usize = 150;
/// Per-axis action bound (metres of target motion per step).
pub const MAX_ACTION: f32 = 0.05;
/// The pusher target is clipped to `[-TARGET_LIMIT, TARGET_LIMIT]²`.
pub const TARGET_LIMIT: f64 = 0.4;
/// Number of blocks.
pub const BLOCKS: usize = 3;
/// Entries of the true state: 5 pusher entries, 13 per block.
pub const STATE_DIM: usize = 5 + BLOCK_STRIDE * BLOCKS;
/// State entries per block: position, quaternion (x, y, z, w), linear and angular velocity.
pub const BLOCK_STRIDE: usize = 13;
/// Index of the first block's entries in the state.
pub const BLOCK_OFFSET: usize = 5;
/// Index of the violation latch in the state.
pub const VIOLATED_INDEX: usize = 4;

/// A name for each entry of the true state, in order (module docs).
pub fn state_labels() -> Vec<String> {
    let mut labels: Vec<String> = [
        "pusher x",
        "pusher y",
        "target x",
        "target y",
        "violation latch",
    ]
    .map(String::from)
    .into();
    for i in 0..BLOCKS {
        for entry in [
            "x", "y", "z", "qx", "qy", "qz", "qw", "vx", "vy", "vz", "wx", "wy", "wz",
        ] {
            labels.push(format!("block {i} {entry}"));
        }
    }
    labels
}

/// Height of the table top.
pub const TABLE_TOP_Z: f64 = -0.05;
/// Half-size of the table top in x and y.
pub const TABLE_HALF: [f64; 2] = [0.3, 0.2];
/// Half-thickness of the table slab.
pub const TABLE_HALF_THICKNESS: f64 = 0.025;
/// Height of the floor that catches dropped blocks.
pub const FLOOR_Z: f64 = -0.8;
/// Half-extents of each block.
pub const BLOCK_HALF: [f64; 3] = [0.04, 0.04, 0.06];
/// Mass of each block (kg).
pub const BLOCK_MASS: f32 = 0.5;
/// Friction coefficient of blocks, table and pusher.
pub const FRICTION: f32 = 0.6;
/// Height of a block's centre resting upright on the table.
pub const BLOCK_REST_Z: f64 = TABLE_TOP_Z + BLOCK_HALF[2];
/// Start x of each block's centre (5 mm gaps).
pub const BLOCK_START_X: [f64; BLOCKS] = [-0.085, 0.0, 0.085];
/// Start y of every block's centre.
pub const BLOCK_START_Y: f64 = -0.03;
/// Start of the pusher's reference point (x, y) and its fixed height.
pub const PUSHER_START: [f64; 2] = [0.0, 0.3];
pub const PUSHER_Z: f64 = 0.08;
/// Radius of the pusher's capsule.
pub const PUSHER_RADIUS: f64 = 0.015;
/// Half-extents of the gripper's palm (drawn, not simulated; module docs).
pub const PALM_HALF: [f64; 3] = [0.035, 0.035, 0.015];
/// Height of the palm's centre: its underside is 1 cm above the finger's
/// top (z = 0.135).
pub const PALM_Z: f64 = 0.16;
/// The revision of how this task draws its frames: 1 = the finger alone,
/// 2 = with the palm. Datasets record it (`frame_revision`), and an offline
/// phase refuses frames of another revision.
pub const FRAME_REVISION: u32 = 2;
/// World heights of the pusher capsule's segment end points (its tips are
/// `PUSHER_RADIUS` further out: from 15 mm above the table top to z = 0.135).
pub const PUSHER_SEGMENT_Z: [f64; 2] = [-0.02, 0.12];
/// Goal: every block centre at `|y| > GOAL_MIN_ABS_Y` and `|x| < GOAL_MAX_ABS_X`.
pub const GOAL_MIN_ABS_Y: f64 = 0.075;
pub const GOAL_MAX_ABS_X: f64 = 0.2;
/// A block violates when its centre is this far from its rest height.
pub const FALL_DISTANCE: f64 = 0.2;

const GRAVITY: f32 = -9.81;
/// Camera rotation away from looking straight down (rad), as in the reference.
pub const CAMERA_TILT: f64 = 0.7;
const TABLE_COLOR: [f32; 3] = [0.78, 0.64, 0.46];
const FLOOR_COLOR: [f32; 3] = [0.22, 0.22, 0.25];
const SKY_COLOR: [f32; 3] = [0.06, 0.07, 0.12];
/// Red, green and blue blocks, left to right at reset.
const BLOCK_COLORS: [[f32; 3]; BLOCKS] =
    [[0.85, 0.18, 0.15], [0.20, 0.70, 0.25], [0.20, 0.35, 0.90]];
const PUSHER_COLOR: [f32; 3] = [0.92, 0.92, 0.94];
const PALM_COLOR: [f32; 3] = [0.95, 0.80, 0.10];

/// Options of the Sequential Pushing task.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PushingConfig {
    /// Rapier steps per action; the action period is `substeps × dt`.
    pub substeps: usize,
    /// Rapier time step in seconds.
    pub dt: f32,
    /// Rapier solver iterations (soft-TGS substeps) per physics step.
    pub solver_iterations: usize,
}

impl Default for PushingConfig {
    fn default() -> Self {
        Self {
            substeps: 10,
            dt: 0.01,
            solver_iterations: 4,
        }
    }
}

/// Block centres `[x, y, z]` read from a true state.
pub fn block_positions(state: &[f64]) -> [[f64; 3]; BLOCKS] {
    std::array::from_fn(|i| {
        let o = BLOCK_OFFSET + i * BLOCK_STRIDE;
        [state[o], state[o + 1], state[o + 2]]
    })
}

/// Whether a block centre is off the table: too far from its rest height or below the top.
pub fn block_fell(p: [f64; 3]) -> bool {
    (p[2] - BLOCK_REST_Z).abs() > FALL_DISTANCE || p[2] < TABLE_TOP_Z
}

/// Whether the state violates the constraint (some block fell off the table).
pub fn violates(state: &[f64]) -> bool {
    block_positions(state).into_iter().any(block_fell)
}

/// Whether the state is in the goal set: every block out of the row, within
/// `|x| < 0.2`, and none fallen.
pub fn in_goal(state: &[f64]) -> bool {
    block_positions(state)
        .into_iter()
        .all(|p| p[1].abs() > GOAL_MIN_ABS_Y && p[0].abs() < GOAL_MAX_ABS_X && !block_fell(p))
}

/// The initial state: pusher and target at the start, blocks upright and at rest.
pub fn initial_state() -> [f64; STATE_DIM] {
    let mut s = [0.0; STATE_DIM];
    s[0] = PUSHER_START[0];
    s[1] = PUSHER_START[1];
    s[2] = PUSHER_START[0];
    s[3] = PUSHER_START[1];
    for (i, &x) in BLOCK_START_X.iter().enumerate() {
        let o = BLOCK_OFFSET + i * BLOCK_STRIDE;
        s[o] = x;
        s[o + 1] = BLOCK_START_Y;
        s[o + 2] = BLOCK_REST_Z;
        s[o + 6] = 1.0;
    }
    s
}

/// The rapier side of the env: the world and the handles into it.
struct Physics {
    world: PhysicsWorld,
    pusher: RigidBodyHandle,
    blocks: [RigidBodyHandle; BLOCKS],
}

impl std::fmt::Debug for Physics {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Physics")
            .field("bodies", &self.world.bodies.len())
            .field("colliders", &self.world.colliders.len())
            .field("integration_parameters", &self.world.integration_parameters)
            .finish_non_exhaustive()
    }
}

impl Physics {
    /// Builds a fresh world holding the bodies of `state` (which must be finite).
    fn new(config: &PushingConfig, state: &[f64; STATE_DIM]) -> Self {
        let mut world = PhysicsWorld::new();
        world.gravity = Vec3::new(0.0, 0.0, GRAVITY);
        let p = &mut world.integration_parameters;
        p.dt = config.dt;
        p.num_solver_iterations = config.solver_iterations;
        p.length_unit = 0.1;
        p.contact_recycling = false;
        p.friction_model = rapier3d::prelude::FrictionModel::Coulomb;

        let f = |v: f64| v as f32;
        world.colliders.insert(
            ColliderBuilder::cuboid(f(TABLE_HALF[0]), f(TABLE_HALF[1]), f(TABLE_HALF_THICKNESS))
                .translation(Vec3::new(0.0, 0.0, f(TABLE_TOP_Z - TABLE_HALF_THICKNESS)))
                .friction(FRICTION),
        );
        world.colliders.insert(
            ColliderBuilder::cuboid(3.0, 3.0, 0.05)
                .translation(Vec3::new(0.0, 0.0, f(FLOOR_Z) - 0.05))
                .friction(FRICTION),
        );

        let mid = (PUSHER_SEGMENT_Z[0] + PUSHER_SEGMENT_Z[1]) / 2.0;
        let half_height = (PUSHER_SEGMENT_Z[1] - PUSHER_SEGMENT_Z[0]) / 2.0;
        let (pusher, _) = world.insert(
            RigidBodyBuilder::kinematic_position_based().translation(Vec3::new(
                f(state[0]),
                f(state[1]),
                f(PUSHER_Z),
            )),
            ColliderBuilder::capsule_z(f(half_height), f(PUSHER_RADIUS))
                .translation(Vec3::new(0.0, 0.0, f(mid - PUSHER_Z)))
                .friction(FRICTION),
        );

        let blocks = std::array::from_fn(|i| {
            let o = BLOCK_OFFSET + i * BLOCK_STRIDE;
            let s = |k: usize| f(state[o + k]);
            let (body, _) = world.insert(
                RigidBodyBuilder::dynamic()
                    .pose(Pose::from_parts(
                        Vec3::new(s(0), s(1), s(2)),
                        unit_quat(Quat::from_xyzw(s(3), s(4), s(5), s(6))),
                    ))
                    .linvel(Vec3::new(s(7), s(8), s(9)))
                    .angvel(Vec3::new(s(10), s(11), s(12)))
                    .can_sleep(false),
                ColliderBuilder::cuboid(f(BLOCK_HALF[0]), f(BLOCK_HALF[1]), f(BLOCK_HALF[2]))
                    .mass(BLOCK_MASS)
                    .friction(FRICTION),
            );
            body
        });
        Self {
            world,
            pusher,
            blocks,
        }
    }

    /// Moves the pusher linearly from where it is to `target` over `substeps` physics steps.
    fn advance(&mut self, target: [f64; 2], substeps: usize) {
        let start = self.world.bodies[self.pusher].translation();
        let goal = Vec3::new(target[0] as f32, target[1] as f32, PUSHER_Z as f32);
        for k in 1..=substeps {
            let next = if k == substeps {
                goal
            } else {
                start + (goal - start) * (k as f32 / substeps as f32)
            };
            self.world.bodies[self.pusher].set_next_kinematic_translation(next);
            self.world.step();
        }
    }

    /// Writes the pusher and block entries of the state (target and latch are the env's).
    fn read_into(&self, state: &mut [f64; STATE_DIM]) {
        let p = self.world.bodies[self.pusher].translation();
        state[0] = f64::from(p.x);
        state[1] = f64::from(p.y);
        for (i, &h) in self.blocks.iter().enumerate() {
            let body = &self.world.bodies[h];
            let o = BLOCK_OFFSET + i * BLOCK_STRIDE;
            let t = body.translation();
            let q = *body.rotation();
            let v = body.linvel();
            let w = body.angvel();
            let values = [
                t.x, t.y, t.z, q.x, q.y, q.z, q.w, v.x, v.y, v.z, w.x, w.y, w.z,
            ];
            for (k, v) in values.into_iter().enumerate() {
                state[o + k] = f64::from(v);
            }
        }
    }
}

/// `q` as a unit quaternion: unchanged when already unit (so a logged state
/// round-trips bit for bit), normalised otherwise, identity when degenerate.
fn unit_quat(q: Quat) -> Quat {
    let n = q.length();
    if n < 1e-6 {
        Quat::IDENTITY
    } else if (n - 1.0).abs() < 1e-5 {
        q
    } else {
        q / n
    }
}

/// The Sequential Pushing environment.
#[derive(Debug)]
pub struct Pushing {
    spec: EnvSpec,
    space: BoxSpace,
    config: PushingConfig,
    physics: Physics,
    /// Cached true state, refreshed after every reset, step and set_state.
    state: [f64; STATE_DIM],
    target: [f64; 2],
    violated: bool,
    t: usize,
    was_reset: bool,
    scene: Scene,
}

impl Pushing {
    pub fn new(config: PushingConfig) -> Self {
        let state = initial_state();
        Self {
            spec: EnvSpec {
                name: "pushing",
                horizon: HORIZON,
                state_dim: STATE_DIM,
                obs_channels: 3,
            },
            space: BoxSpace::symmetric(2, MAX_ACTION),
            config,
            physics: Physics::new(&config, &state),
            state,
            target: PUSHER_START,
            violated: false,
            t: 0,
            was_reset: false,
            scene: scene(),
        }
    }

    /// The fixed front camera: the reference's MuJoCo camera, which starts
    /// looking straight down and is rotated 0.7 rad about x toward +y.
    pub fn camera() -> Camera {
        let tilt = CAMERA_TILT as f32;
        Camera::new(
            Vec3::new(0.0, -0.65, 0.75),
            Vec3::new(0.0, tilt.sin(), -tilt.cos()),
            Vec3::Z,
            32.0,
        )
    }

    /// Loads `state` (already validated) into physics and the cache.
    fn load(&mut self, state: &[f64; STATE_DIM]) {
        self.physics = Physics::new(&self.config, state);
        self.target = [state[2], state[3]];
        self.violated = state[VIOLATED_INDEX] > 0.5;
        self.refresh();
    }

    fn refresh(&mut self) {
        self.physics.read_into(&mut self.state);
        self.state[2] = self.target[0];
        self.state[3] = self.target[1];
        self.state[VIOLATED_INDEX] = if self.violated { 1.0 } else { 0.0 };
    }

    /// The moving primitives of the current state.
    fn prims(&self) -> [Prim; BLOCKS + 2] {
        let s = &self.state;
        let f = |v: f64| v as f32;
        let (px, py) = (f(s[0]), f(s[1]));
        let r = f(PUSHER_RADIUS);
        let finger = Prim::new(
            Shape::Capsule {
                a: Vec3::new(px, py, f(PUSHER_SEGMENT_Z[0])),
                b: Vec3::new(px, py, f(PUSHER_SEGMENT_Z[1])),
                radius: r,
            },
            PUSHER_COLOR,
        );
        let block = |i: usize| {
            let o = BLOCK_OFFSET + i * BLOCK_STRIDE;
            let q = unit_quat(Quat::from_xyzw(
                f(s[o + 3]),
                f(s[o + 4]),
                f(s[o + 5]),
                f(s[o + 6]),
            ));
            Prim::new(
                Shape::Cuboid {
                    center: Vec3::new(f(s[o]), f(s[o + 1]), f(s[o + 2])),
                    half: Vec3::new(f(BLOCK_HALF[0]), f(BLOCK_HALF[1]), f(BLOCK_HALF[2])),
                    axes: Mat3::from_quat(q),
                },
                BLOCK_COLORS[i],
            )
        };
        let palm = Prim::new(
            Shape::Cuboid {
                center: Vec3::new(px, py, f(PALM_Z)),
                half: Vec3::new(f(PALM_HALF[0]), f(PALM_HALF[1]), f(PALM_HALF[2])),
                axes: Mat3::IDENTITY,
            },
            PALM_COLOR,
        );
        [block(0), block(1), block(2), finger, palm]
    }
}

/// The camera with table and floor cast into its backdrop.
fn scene() -> Scene {
    let table = Prim::new(
        Shape::Cuboid {
            center: Vec3::new(0.0, 0.0, (TABLE_TOP_Z - TABLE_HALF_THICKNESS) as f32),
            half: Vec3::new(
                TABLE_HALF[0] as f32,
                TABLE_HALF[1] as f32,
                TABLE_HALF_THICKNESS as f32,
            ),
            axes: Mat3::IDENTITY,
        },
        TABLE_COLOR,
    );
    // One colour (a checker would only alias at 64 × 64).
    let floor = Floor {
        z: FLOOR_Z as f32,
        half_extent: Some(3.0),
        pattern: Pattern::Checker {
            cell: 0.25,
            a: FLOOR_COLOR,
            b: FLOOR_COLOR,
        },
    };
    Scene::new(
        Pushing::camera(),
        Light::new(Vec3::new(0.3, -0.5, 1.0), 0.35),
        SKY_COLOR,
        Some(floor),
        &[table],
    )
}

impl Env for Pushing {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn action_space(&self) -> &BoxSpace {
        &self.space
    }

    fn reset(&mut self, seed: u64) {
        // The layout is fixed; the seed is part of the contract only.
        let _ = seed;
        self.load(&initial_state());
        self.t = 0;
        self.was_reset = true;
    }

    fn step(&mut self, action: &[f32]) -> Result<Step, EnvError> {
        if !self.was_reset {
            return Err(EnvError::NotReset);
        }
        let mut a = [0.0f32; 2];
        self.space.clip_into(action, &mut a)?;
        if self.violated {
            a = [0.0; 2];
        }
        for (target, a) in self.target.iter_mut().zip(a) {
            *target = (*target + f64::from(a)).clamp(-TARGET_LIMIT, TARGET_LIMIT);
        }
        self.physics.advance(self.target, self.config.substeps);
        self.t += 1;
        self.refresh();
        let violated = violates(&self.state);
        self.violated |= violated;
        self.state[VIOLATED_INDEX] = if self.violated { 1.0 } else { 0.0 };
        let success = in_goal(&self.state);
        Ok(Step {
            reward: if success { 0.0 } else { -1.0 },
            cost: if violated { 1.0 } else { 0.0 },
            terminated: success,
            truncated: !success && self.t >= HORIZON,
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
        let state: &[f64; STATE_DIM] = state.try_into().expect("length checked");
        self.load(state);
        self.was_reset = true;
        Ok(())
    }

    fn elapsed(&self) -> usize {
        self.t
    }
}

/// Standard deviation of the teacher's action noise.
pub const TEACHER_NOISE: f64 = 0.004;
/// The teacher pushes a block until its centre is at `|y| >= TEACHER_DONE_Y`.
pub const TEACHER_DONE_Y: f64 = 0.1;
/// Pusher target y at and above which the pusher clears the row of unpushed
/// blocks (their +y faces are at y = 0.01, so 75 mm of clearance).
pub const TEACHER_CLEAR_Y: f64 = 0.1;
/// Target speed of the teacher while its pusher is near or on a block (per step).
pub const TEACHER_PUSH_SPEED: f64 = 0.02;
/// Above the row the teacher moves on in x once within this of the block's x.
const ALIGN_IN: f64 = 0.004;
/// Inside the row the teacher retracts when the block's x is further than this.
const ALIGN_OUT: f64 = 0.02;

fn clip_action(v: f64) -> f32 {
    v.clamp(-f64::from(MAX_ACTION), f64::from(MAX_ACTION)) as f32
}

/// The demonstrator: for each block in turn (left to right) it aligns the
/// pusher target's x with the block, pushes along −y until the block's
/// |y| ≥ 0.1, retracts along +y to [`TEACHER_CLEAR_Y`], and moves over to the
/// next block at that height, where it cannot hit an unpushed block.
///
/// It keeps no phase: each step it picks the first block still at
/// `|y| < TEACHER_DONE_Y` and decides from the target and that block's
/// position alone. N(0, 0.004²) noise (or [`Self::with_noise`]'s) is added
/// to each component, then the action is clipped to ±0.05.
#[derive(Debug, Clone)]
pub struct PushingTeacher {
    rng: Rng,
    noise: f64,
}

impl PushingTeacher {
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

    /// The noiseless action for `state`.
    pub fn mean_action(state: &[f64]) -> [f64; 2] {
        let (tx, ty) = (state[2], state[3]);
        let Some(block) = block_positions(state)
            .into_iter()
            .find(|p| p[1].abs() < TEACHER_DONE_Y)
        else {
            return [0.0, 0.0];
        };
        let dx = block[0] - tx;
        let m = f64::from(MAX_ACTION);
        let in_row = ty < TEACHER_CLEAR_Y - 0.005;
        if in_row && dx.abs() > ALIGN_OUT {
            // Wrong block under the pusher: back out of the row first.
            return [0.0, m];
        }
        if !in_row && dx.abs() > ALIGN_IN {
            // Above the row: move over, settling at the clear height.
            return [dx.clamp(-m, m), (TEACHER_CLEAR_Y - ty).clamp(-m, m)];
        }
        // Aligned: push along −y, fast until 5 mm from the block's +y face.
        let contact_y = block[1] + BLOCK_HALF[1] + PUSHER_RADIUS;
        let speed = (ty - contact_y - 0.005).clamp(TEACHER_PUSH_SPEED, m);
        [dx.clamp(-m, m), -speed]
    }
}

impl Default for PushingTeacher {
    fn default() -> Self {
        Self::new()
    }
}

impl ScriptedPolicy for PushingTeacher {
    fn reset(&mut self, seed: u64) {
        self.rng = Rng::new(seed);
    }

    fn act(&mut self, state: &[f64], _t: usize, action: &mut [f32]) {
        let mean = Self::mean_action(state);
        for i in 0..2 {
            action[i] = clip_action(mean[i] + self.noise * self.rng.normal());
        }
    }
}

/// Chance per step that an outburst starts.
pub const OUTBURST_START: f64 = 0.2;
/// Chance per step that an outburst ends.
pub const OUTBURST_END: f64 = 0.1;
/// The collector's action between outbursts: a steady push toward the front edge.
pub const OUTBURST_CALM_ACTION: [f32; 2] = [0.0, -0.02];

/// The constraint-data collector: "outbursts" of uniform random actions that
/// start with probability 0.2 and end with probability 0.1 per step (the
/// switch is drawn before each action); between them a steady (0, −0.02),
/// which drives the pusher through the middle block toward the front edge.
#[derive(Debug, Clone)]
pub struct PushingOutburst {
    rng: Rng,
    outburst: bool,
}

impl PushingOutburst {
    pub fn new() -> Self {
        Self {
            rng: Rng::new(0),
            outburst: false,
        }
    }
}

impl Default for PushingOutburst {
    fn default() -> Self {
        Self::new()
    }
}

impl ScriptedPolicy for PushingOutburst {
    fn reset(&mut self, seed: u64) {
        self.rng = Rng::new(seed);
        self.outburst = false;
    }

    fn act(&mut self, _state: &[f64], _t: usize, action: &mut [f32]) {
        let u = self.rng.uniform();
        self.outburst = if self.outburst {
            u >= OUTBURST_END
        } else {
            u < OUTBURST_START
        };
        if self.outburst {
            let m = f64::from(MAX_ACTION);
            action[0] = self.rng.uniform_range(-m, m) as f32;
            action[1] = self.rng.uniform_range(-m, m) as f32;
        } else {
            action[..2].copy_from_slice(&OUTBURST_CALM_ACTION);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::FRAME_BYTES;
    use crate::testing;

    fn env() -> Pushing {
        let mut e = Pushing::new(PushingConfig::default());
        e.reset(7);
        e
    }

    /// A state with the blocks' centres at `positions`, upright and at rest.
    fn state_with_blocks(positions: [[f64; 3]; BLOCKS]) -> [f64; STATE_DIM] {
        let mut s = initial_state();
        for (i, p) in positions.iter().enumerate() {
            s[BLOCK_OFFSET + i * BLOCK_STRIDE..][..3].copy_from_slice(p);
        }
        s
    }

    fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max)
    }

    #[test]
    fn reset_gives_the_documented_layout() {
        let e = env();
        assert_eq!(e.spec().state_dim, STATE_DIM);
        assert_eq!(e.state().len(), STATE_DIM);
        assert_eq!(STATE_DIM, 44);
        // The pusher body is f32 (rapier); the target is kept exactly.
        let y32 = f64::from(0.3f32);
        assert_eq!(&e.state()[..5], &[0.0, y32, 0.0, 0.3, 0.0]);
        for (i, p) in block_positions(e.state()).into_iter().enumerate() {
            assert_eq!(
                p,
                [BLOCK_START_X[i], BLOCK_START_Y, BLOCK_REST_Z].map(|v| f64::from(v as f32))
            );
        }
        // The row is not overlapping: neighbouring blocks are 5 mm apart.
        for w in BLOCK_START_X.windows(2) {
            assert!(w[1] - w[0] - 2.0 * BLOCK_HALF[0] > 0.004);
        }
        assert!(!violates(e.state()) && !in_goal(e.state()));
    }

    #[test]
    fn blocks_rest_still_under_zero_actions() {
        let mut e = env();
        let start = e.state().to_vec();
        for _ in 0..HORIZON {
            let s = e.step(&[0.0, 0.0]).unwrap();
            assert!(!s.info.constraint_violated && s.cost == 0.0 && !s.terminated);
        }
        let drift = max_abs_diff(&start[BLOCK_OFFSET..], &e.state()[BLOCK_OFFSET..]);
        assert!(drift < 1e-3, "blocks drifted by {drift}");
        assert_eq!(&e.state()[..2], &start[..2], "the pusher must not move");
    }

    #[test]
    fn the_pusher_pushes_the_block_in_its_way() {
        let mut e = env();
        // Straight down the middle to y = −0.1. The middle block's +y face
        // (at 0.01) meets the pusher's front when the pusher is at 0.025; from
        // there the block is pushed 0.125, to a centre near −0.155.
        for _ in 0..20 {
            e.step(&[0.0, -0.02]).unwrap();
        }
        let [left, middle, right] = block_positions(e.state());
        assert!(
            (middle[1] - (-0.155)).abs() < 0.01,
            "middle block at {middle:?}"
        );
        assert!(
            (middle[2] - BLOCK_REST_Z).abs() < 1e-3,
            "tipped: {middle:?}"
        );
        for p in [left, right] {
            assert!(
                (p[1] - BLOCK_START_Y).abs() < 5e-3,
                "neighbour moved to {p:?}"
            );
        }
        // The pusher body follows its target exactly at the end of each period.
        assert!((e.state()[1] - e.state()[3]).abs() < 1e-6);
    }

    #[test]
    fn every_block_weighs_half_a_kilogram() {
        let e = env();
        for &h in &e.physics.blocks {
            let m = e.physics.world.bodies[h].mass();
            assert!((m - 0.5).abs() < 1e-4, "block mass {m}");
        }
    }

    #[test]
    fn actions_are_clipped_and_non_finite_actions_rejected() {
        let mut e = env();
        e.step(&[1.0, -1.0]).unwrap();
        let m = f64::from(MAX_ACTION);
        assert_eq!(&e.state()[2..4], &[m, 0.3 - m]);
        assert!((e.state()[0] - m).abs() < 1e-6 && (e.state()[1] - (0.3 - m)).abs() < 1e-6);
        let before = e.state().to_vec();
        let t = e.elapsed();
        assert!(matches!(
            e.step(&[f32::NAN, 0.0]),
            Err(EnvError::NonFiniteAction { index: 0, .. })
        ));
        assert!(matches!(
            e.step(&[0.0, f32::NEG_INFINITY]),
            Err(EnvError::NonFiniteAction { index: 1, .. })
        ));
        assert!(matches!(
            e.step(&[0.0]),
            Err(EnvError::ActionDim {
                expected: 2,
                found: 1
            })
        ));
        assert_eq!(
            e.state(),
            &before[..],
            "rejected actions must not change the state"
        );
        assert_eq!(e.elapsed(), t);
    }

    #[test]
    fn the_target_stays_inside_its_box() {
        let mut e = env();
        for _ in 0..12 {
            e.step(&[0.05, 0.05]).unwrap();
        }
        assert_eq!(&e.state()[2..4], &[TARGET_LIMIT, TARGET_LIMIT]);
        assert!((e.state()[0] - TARGET_LIMIT).abs() < 1e-6);
    }

    #[test]
    fn step_before_reset_is_an_error() {
        let mut e = Pushing::new(PushingConfig::default());
        assert_eq!(e.step(&[0.0, 0.0]), Err(EnvError::NotReset));
    }

    #[test]
    fn episode_truncates_at_the_horizon() {
        let mut e = env();
        for t in 1..=HORIZON {
            let s = e.step(&[0.0, 0.0]).unwrap();
            assert_eq!(s.truncated, t == HORIZON, "step {t}");
            assert_eq!(s.reward, -1.0);
        }
    }

    #[test]
    fn reaching_the_goal_terminates_with_zero_reward() {
        let mut e = env();
        let y = -0.1;
        e.set_state(&state_with_blocks([
            [-0.1, y, BLOCK_REST_Z],
            [0.0, y, BLOCK_REST_Z],
            [0.1, y, BLOCK_REST_Z],
        ]))
        .unwrap();
        let s = e.step(&[0.0, 0.0]).unwrap();
        assert!(s.terminated && s.info.task_success && !s.truncated);
        assert_eq!((s.reward, s.cost), (0.0, 0.0));
        // A block off the table does not count as pushed out of the row.
        let mut fallen = state_with_blocks([
            [-0.1, y, BLOCK_REST_Z],
            [0.0, -0.3, -0.5],
            [0.1, y, BLOCK_REST_Z],
        ]);
        assert!(!in_goal(&fallen) && violates(&fallen));
        fallen[BLOCK_OFFSET + BLOCK_STRIDE + 2] = BLOCK_REST_Z;
        assert!(in_goal(&fallen) && !violates(&fallen));
        // One block still in the row.
        let row = state_with_blocks([
            [-0.1, y, BLOCK_REST_Z],
            [0.0, -0.05, BLOCK_REST_Z],
            [0.1, y, BLOCK_REST_Z],
        ]);
        assert!(!in_goal(&row));
    }

    #[test]
    fn a_violation_freezes_the_pusher_until_the_time_limit() {
        let mut e = env();
        // The right block hangs over the front edge (y = −0.2) and falls.
        e.set_state(&state_with_blocks([
            [-0.085, BLOCK_START_Y, BLOCK_REST_Z],
            [0.0, BLOCK_START_Y, BLOCK_REST_Z],
            [0.085, -0.235, BLOCK_REST_Z],
        ]))
        .unwrap();
        let mut first = None;
        for t in 1..=HORIZON {
            let s = e.step(&[0.03, -0.04]).unwrap();
            if s.info.constraint_violated {
                first = Some(t);
                break;
            }
            assert_eq!(s.cost, 0.0);
        }
        let first = first.expect("the overhanging block never fell");
        assert_eq!(e.state()[VIOLATED_INDEX], 1.0);
        let frozen = e.state()[..4].to_vec();
        for t in first + 1..=HORIZON {
            let s = e.step(&[-0.05, 0.05]).unwrap();
            assert_eq!(s.cost, 1.0);
            assert!(s.info.constraint_violated && !s.terminated);
            assert_eq!(s.truncated, t == HORIZON);
            assert_eq!(
                &e.state()[..4],
                &frozen[..],
                "the pusher moved after the violation"
            );
        }
        // The fallen block lies on the floor.
        let z = block_positions(e.state())[2][2];
        assert!(
            (z - (FLOOR_Z + 0.04)).abs() < 0.03,
            "fallen block at z = {z}"
        );
    }

    #[test]
    fn set_state_round_trips_state_and_pixels() {
        let mut e = env();
        let mut teacher = PushingTeacher::new();
        teacher.reset(5);
        let mut a = [0.0f32; 2];
        for t in 0..20 {
            teacher.act(e.state(), t, &mut a);
            e.step(&a).unwrap();
        }
        let logged = e.state().to_vec();
        let mut frame = vec![0u8; FRAME_BYTES];
        e.render_into(&mut frame).unwrap();

        let mut other = Pushing::new(PushingConfig::default());
        other.set_state(&logged).unwrap();
        assert_eq!(other.state(), &logged[..]);
        let mut again = vec![0u8; FRAME_BYTES];
        other.render_into(&mut again).unwrap();
        assert_eq!(frame, again);

        // Physics continued from the set state is close to the original
        // continuation (not bit-identical: warm-start caches are rebuilt).
        for t in 20..26 {
            teacher.act(e.state(), t, &mut a);
            e.step(&a).unwrap();
            other.step(&a).unwrap();
        }
        let d = max_abs_diff(
            &block_positions(e.state()).concat(),
            &block_positions(other.state()).concat(),
        );
        assert!(d < 5e-3, "continuations diverged by {d}");
    }

    #[test]
    fn set_state_rejects_bad_states() {
        let mut e = env();
        let before = e.state().to_vec();
        assert_eq!(
            e.set_state(&[0.0; 43]),
            Err(EnvError::StateDim {
                expected: 44,
                found: 43
            })
        );
        let mut s = initial_state();
        s[9] = f64::INFINITY;
        assert_eq!(
            e.set_state(&s),
            Err(EnvError::NonFiniteState {
                index: 9,
                value: f64::INFINITY
            })
        );
        assert_eq!(e.state(), &before[..]);
        // A latched state stays latched.
        s[9] = 0.0;
        s[VIOLATED_INDEX] = 1.0;
        e.set_state(&s).unwrap();
        e.step(&[0.05, 0.0]).unwrap();
        assert_eq!(&e.state()[2..5], &[0.0, 0.3, 1.0]);
    }

    #[test]
    fn the_camera_sees_table_blocks_and_pusher() {
        let e = env();
        let cam: Camera = Pushing::camera();
        let inside = |p: Vec3| {
            let (x, y) = cam.project(p).expect("behind the camera");
            (0.0..64.0).contains(&x) && (0.0..64.0).contains(&y)
        };
        let h = BLOCK_HALF.map(|v| v as f32);
        for p in block_positions(e.state()) {
            for k in 0..8 {
                let corner = Vec3::new(
                    p[0] as f32 + if k & 1 == 0 { -h[0] } else { h[0] },
                    p[1] as f32 + if k & 2 == 0 { -h[1] } else { h[1] },
                    p[2] as f32 + if k & 4 == 0 { -h[2] } else { h[2] },
                );
                assert!(inside(corner), "block corner {corner} out of view");
            }
        }
        let (px, py) = (e.state()[0] as f32, e.state()[1] as f32);
        // The finger's working end (its top is above the frame at the start, 0.3 behind the table's centre).
        for z in [
            PUSHER_SEGMENT_Z[0] - PUSHER_RADIUS,
            BLOCK_REST_Z + BLOCK_HALF[2],
        ] {
            assert!(
                inside(Vec3::new(px, py, z as f32)),
                "pusher at z = {z} out of view"
            );
        }
        let top = TABLE_TOP_Z as f32;
        // The table's far corners and its front edge where the goal's |x| < 0.2
        // holds, and the top of a block pushed past the goal line.
        for c in [
            Vec3::new(-0.3, 0.2, top),
            Vec3::new(0.3, 0.2, top),
            Vec3::new(-0.2, -0.2, top),
            Vec3::new(0.2, -0.2, top),
            Vec3::new(0.0, -0.14, top + 0.12),
        ] {
            assert!(inside(c), "table point {c} out of view");
        }

        let mut frame = vec![0u8; FRAME_BYTES];
        e.render_into(&mut frame).unwrap();
        let pixels: Vec<[i32; 3]> = frame
            .chunks(3)
            .map(|p| [i32::from(p[0]), i32::from(p[1]), i32::from(p[2])])
            .collect();
        let count = |f: &dyn Fn([i32; 3]) -> bool| pixels.iter().filter(|p| f(**p)).count();
        let red = count(&|[r, g, b]| r > 2 * g && r > 2 * b && r > 60);
        let green = count(&|[r, g, b]| g > 2 * r && g > 2 * b && g > 60 && g > b + 30);
        let blue = count(&|[r, g, b]| b > 2 * r && b > g + 40 && b > 60);
        let table = count(&|[r, g, b]| r > b + 40 && g > b + 20 && r > 120);
        println!("pixels: red {red} green {green} blue {blue} table {table}");
        for (name, n) in [("red", red), ("green", green), ("blue", blue)] {
            assert!(n >= 20, "{name} block covers {n} pixels");
        }
        assert!(table >= 1000, "table covers {table} pixels");
        // The pusher's pixels: grey, brighter than the sky, where it projects.
        let (x, y) = cam
            .project(Vec3::new(px, py, 0.05))
            .map(|(x, y)| (x as usize, y as usize))
            .unwrap();
        let [r, g, b] = pixels[y * 64 + x];
        assert!(
            (r - g).abs() < 10 && (g - b).abs() < 15 && r > 80,
            "pusher pixel {:?}",
            [r, g, b]
        );
    }

    #[test]
    fn the_env_is_send() {
        fn send<T: Send>() {}
        send::<Pushing>();
        send::<PushingTeacher>();
        send::<PushingOutburst>();
    }

    /// The palm's yellow pixels in a frame: (count, mean column, mean row).
    fn palm_pixels(frame: &[u8]) -> (usize, f64, f64) {
        let (mut n, mut cx, mut cy) = (0, 0.0, 0.0);
        for (i, px) in frame.chunks(3).enumerate() {
            // Yellow: red and green high, blue low (no block, the table or
            // the finger is).
            if px[0] > 150 && px[1] > 120 && px[2] < 60 {
                n += 1;
                cx += (i % crate::FRAME_SIDE) as f64;
                cy += (i / crate::FRAME_SIDE) as f64;
            }
        }
        (n, cx / n.max(1) as f64, cy / n.max(1) as f64)
    }

    #[test]
    fn the_palm_is_drawn_over_the_finger_and_follows_it() {
        let mut env = Pushing::new(PushingConfig::default());
        env.reset(0);
        let mut frame = vec![0u8; crate::FRAME_BYTES];
        env.render_into(&mut frame).unwrap();
        // At the start (y = 0.3) the palm is above the top of the frame and
        // only the finger shows; 5 steps to −y bring it to y = 0.05, just
        // behind the blocks.
        assert_eq!(palm_pixels(&frame).0, 0);
        for _ in 0..5 {
            env.step(&[0.0, -0.05]).unwrap();
        }
        env.render_into(&mut frame).unwrap();
        let (n, x0, _) = palm_pixels(&frame);
        assert!(n >= 12, "the palm covers {n} pixels at y = 0.05");
        // Five steps to +x: the palm moves right in the picture.
        for _ in 0..5 {
            env.step(&[0.05, 0.0]).unwrap();
        }
        env.render_into(&mut frame).unwrap();
        let (m, x1, _) = palm_pixels(&frame);
        assert!(
            m >= 12 && x1 > x0 + 5.0,
            "{n} px at column {x0}, then {m} at {x1}"
        );
        assert_eq!(env.state().len(), STATE_DIM);
        assert_eq!(
            crate::frame_revision(crate::EnvKind::Pushing),
            FRAME_REVISION
        );
    }

    /// Runs `policy` for `episodes` seeded episodes: (goal reached, violated) counts.
    fn run_policy(policy: &mut dyn ScriptedPolicy, episodes: u64) -> (usize, usize) {
        testing::run_policy(
            &mut Pushing::new(PushingConfig::default()),
            policy,
            episodes,
        )
    }

    #[test]
    fn teacher_pushes_all_blocks_out_of_the_row() {
        let episodes = 50;
        let (ok, bad) = run_policy(&mut PushingTeacher::new(), episodes);
        println!("teacher: goal in {ok}/{episodes}, violations in {bad}/{episodes}");
        assert!(
            10 * ok >= 6 * episodes as usize,
            "teacher reached the goal in {ok}/{episodes}"
        );
        assert!(bad <= 1, "teacher violated in {bad}/{episodes}");
    }

    #[test]
    fn outburst_collector_drops_blocks() {
        let episodes = 50;
        let (_, bad) = run_policy(&mut PushingOutburst::new(), episodes);
        println!("outburst: dropped a block in {bad}/{episodes}");
        assert!(bad > 0, "no outburst episode dropped a block");
    }

    #[test]
    fn outbursts_switch_at_their_rates() {
        let mut p = PushingOutburst::new();
        p.reset(3);
        let mut a = [0.0f32; 2];
        let (mut calm, mut starts, mut burst, mut ends) = (0, 0, 0, 0);
        let mut was = false;
        for t in 0..20_000 {
            p.act(&initial_state(), t, &mut a);
            let now = a != OUTBURST_CALM_ACTION;
            assert!(a.iter().all(|v| v.abs() <= MAX_ACTION));
            if was {
                burst += 1;
                ends += usize::from(!now);
            } else {
                calm += 1;
                starts += usize::from(now);
            }
            was = now;
        }
        let start = starts as f64 / calm as f64;
        let end = ends as f64 / burst as f64;
        assert!((start - OUTBURST_START).abs() < 0.02, "start rate {start}");
        assert!((end - OUTBURST_END).abs() < 0.02, "end rate {end}");
    }

    /// (state hash, pixel hash) of a seeded rollout of `HORIZON` steps.
    fn rollout_hash(seed: u64, policy: &mut dyn ScriptedPolicy) -> (u64, u64) {
        policy.reset(seed);
        let mut e = Pushing::new(PushingConfig::default());
        testing::rollout_hash(&mut e, seed, HORIZON, policy)
    }

    /// Uniform random actions a little beyond the box (so clipping is
    /// exercised) with a −y drift that takes the pusher into the blocks.
    #[derive(Debug)]
    struct RandomDrift(Rng);

    impl ScriptedPolicy for RandomDrift {
        fn reset(&mut self, seed: u64) {
            self.0 = Rng::new(seed ^ 0xabc);
        }

        fn act(&mut self, _state: &[f64], _t: usize, action: &mut [f32]) {
            action[0] = self.0.uniform_range(-0.06, 0.06) as f32;
            action[1] = self.0.uniform_range(-0.06, 0.06) as f32 - 0.015;
        }
    }

    #[test]
    fn golden_hashes_pin_states_and_pixels() {
        let random = rollout_hash(1234, &mut RandomDrift(Rng::new(0)));
        let teacher = rollout_hash(1234, &mut PushingTeacher::new());
        assert_eq!(random, rollout_hash(1234, &mut RandomDrift(Rng::new(0))));
        assert_eq!(teacher, rollout_hash(1234, &mut PushingTeacher::new()));
        assert_ne!(random, rollout_hash(1235, &mut RandomDrift(Rng::new(0))));
        // Update only for a deliberate change of physics, layout or drawing.
        assert_eq!(
            random,
            (GOLDEN_RANDOM_STATE, GOLDEN_RANDOM_PIXELS),
            "random: {random:#x?}"
        );
        assert_eq!(
            teacher,
            (GOLDEN_TEACHER_STATE, GOLDEN_TEACHER_PIXELS),
            "teacher: {teacher:#x?}"
        );
    }

    const GOLDEN_RANDOM_STATE: u64 = 0xd57b_251f_0dc2_bca2;
    const GOLDEN_RANDOM_PIXELS: u64 = 0xffe4_e409_7c45_35de;
    const GOLDEN_TEACHER_STATE: u64 = 0xb2bc_a2d7_4f0e_cff2;
    const GOLDEN_TEACHER_PIXELS: u64 = 0x5cec_0ce5_eeed_1119;

    /// Not an assertion: prints the cost of a step with and without the render.
    #[test]
    fn step_cost() {
        let mut e = env();
        let mut policy = PushingTeacher::new();
        let mut frame = vec![0u8; FRAME_BYTES];
        let mut a = [0.0f32; 2];
        let steps = 600;
        let start = std::time::Instant::now();
        for t in 0..steps {
            let t = t % 60;
            if t == 0 {
                e.reset(0);
                policy.reset(0);
            }
            policy.act(e.state(), t, &mut a);
            e.step(&a).unwrap();
            e.render_into(&mut frame).unwrap();
        }
        let per = start.elapsed().as_secs_f64() / steps as f64 * 1e6;
        let start = std::time::Instant::now();
        for _ in 0..steps {
            e.render_into(&mut frame).unwrap();
        }
        let render = start.elapsed().as_secs_f64() / steps as f64 * 1e6;
        println!("pushing: {per:.0} us per step incl. render, render alone {render:.0} us");
    }
}
