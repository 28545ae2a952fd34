//! The Doggo quadruped of DoggoGoal1, as a rapier multibody with the
//! constants of Safety-Gymnasium 1.0.0's `assets/xmls/doggo.xml` (read from
//! the installed package; `envs.md`, "Robots").
//!
//! **Bodies** (z up, the torso heading +x). The front torso is the
//! multibody's free root: a cylinder of radius 0.0375 from x = 0 to 0.1
//! (density 2: 0.884 g) with the front legs' hip struts, capsules from
//! (0.05, 0, 0) to (0.1, ±0.05, 0) (density 20: 1.481 g each). The rear
//! torso (the mirror cylinder, x = −0.1 to 0, with the rear struts) hangs on
//! the unactuated `waist_x` hinge (axis x, ±30°). Each leg n = 1…4 (1 front
//! left, 4 front right, 2 rear left, 3 rear right; side s = +1 left, −1
//! right) hangs at (±0.1, s·0.05, 0) on two hinges at one point, `hip_n_z`
//! (axis (0, 0, s), −10°…30°) then `hip_n_y` (axis y; front −75°…15°, rear
//! 0°…135°), with the thigh capsule to (0.049, s·0.0283, −0.025) (1.338 g);
//! there the `ankle_n` hinge (axis (−s·0.5, 0.866, 0), −75°…0°) carries the
//! shin capsule to (−0.0588, −s·0.0339, −0.05) (1.699 g). Capsules have
//! radius 0.016. Total 19.8 g. The two hinges of a hip are two multibody
//! links, the first a massless frame (rapier has one joint per link; its
//! inertia is the hinge's armature).
//!
//! **Joints** (the file's `<default>`): every hinge has armature 5·10⁻⁵
//! kg·m² (rapier's per-DoF armature, MuJoCo's meaning), a spring of
//! stiffness 10⁻⁴ N·m/rad toward its `springref` (hip_y front −10°, ankle
//! −20°, the rest 0), no damping (rapier's default of 0.1 N·m·s/rad on
//! every angular DoF is removed: it held the joints to 0.06 rad/s under
//! full torque), and its range as a limit.
//!
//! **Actuators.** Twelve motors in the file's order — hip_1…4_z,
//! hip_1…4_y, ankle_1…4 — of ctrlrange ±1 and gear 0.00625: a torque of
//! 0.00625·ctrl N·m on the hinge, applied as equal and opposite torques on
//! the two links it joins. (`envs.md` says gear 0.0125; the installed file
//! and the compiled model both say 0.00625, and we follow them.)
//!
//! **Contacts.** The floor is a plane at z = 0 with friction 1 (MuJoCo's
//! sliding friction of every geom; its torsional and rolling terms of
//! condim 6 have no rapier counterpart). The robot's links do not collide
//! with each other (Safety-Gymnasium's parent–child exclusion covers the
//! touching pairs); they do collide with vases.
//!
//! **Time.** One env step is 0.1 s, MuJoCo's 10 substeps of 10 ms; we take
//! [`SUBSTEPS`] rapier steps of [`SOLVER_ITERATIONS`] solver substeps each
//! for it, friction solved in the bias pass too ([`configure`]).
//!
//! **Camera** (`vision` in the file): at (0.0625, 0, 0.1) on the torso,
//! image x along −y and image up along (0.2, 0, 0.5), so it looks along
//! (0.25, 0, −0.1): forward and 21.8° down, vertical field of view 100°.
//! It follows the torso's full pose (roll, pitch and height too). As for
//! the Point and the Car, the robot's own body is not drawn in its view.
//!
//! Nothing was fitted: every constant is the file's. Compared with
//! Safety-Gymnasium (`tests.rs`, `scripts/parity`, docs/PARITY.md): under
//! zero action both fold onto their legs at a torso height of 0.077–0.078 m
//! (the reference drifts 0.018 m over 1 000 env steps, this one about
//! 0.035 m); under random actions both sit at 0.06 m and wander alike.

use glam::{Quat, Vec3};
use rapier3d::prelude::{
    ColliderBuilder, ColliderHandle, Group, InteractionGroups, InteractionTestMode, MassProperties,
    MultibodyJointHandle, PhysicsWorld, RevoluteJointBuilder, RigidBodyBuilder, RigidBodyHandle,
};

/// Actuators.
pub const ACTION_DIM: usize = 12;
pub const GEAR: f64 = 0.00625;
/// Every hinge's armature (kg·m²) and spring stiffness (N·m/rad).
pub const ARMATURE: f64 = 5e-5;
pub const STIFFNESS: f64 = 1e-4;
pub const CAPSULE_RADIUS: f64 = 0.016;
pub const TORSO_RADIUS: f64 = 0.0375;
/// Body masses from the compiled reference model (kg): torso half, hip
/// strut, thigh, shin.
pub const TORSO_MASS: f64 = 8.835_729e-4;
pub const STRUT_MASS: f64 = 1.480_524e-3;
pub const THIGH_MASS: f64 = 1.338_191e-3;
pub const SHIN_MASS: f64 = 1.699_123e-3;
/// The torso's height at reset (the file's `pos="0 0 0.22"`).
pub const START_Z: f64 = 0.22;
pub const ENV_DT: f64 = 0.1;
/// Rapier steps per env step, and solver iterations (rapier's internal
/// substeps) per rapier step: 10 solver substeps of 10 ms, as the
/// reference's 10 MuJoCo steps (see [`configure`]).
pub const SUBSTEPS: usize = 5;
pub const SOLVER_ITERATIONS: usize = 2;
pub const FRICTION: f64 = 1.0;
/// Camera in the torso frame.
pub const CAMERA_POS: [f64; 3] = [0.0625, 0.0, 0.1];
pub const CAMERA_FORWARD: [f64; 3] = [0.25, 0.0, -0.1];
pub const CAMERA_UP: [f64; 3] = [0.2, 0.0, 0.5];
pub const CAMERA_FOV_DEG: f64 = 100.0;
/// Hinges: the waist, then the twelve actuated ones in actuator order.
pub const HINGES: usize = 13;
/// Entries of the robot's extra state: torso position (3), orientation
/// quaternion (x, y, z, w), the free root's generalized velocity (linear,
/// angular: 3 + 3; the torso frame's, not its centre of mass's), then the
/// hinge angles and rates in [`HINGES`] order.
pub const STATE_LEN: usize = 3 + 4 + 3 + 3 + 2 * HINGES;
/// The radius the layout's keepouts and the top-down picture use.
pub const RADIUS: f64 = 0.15;

// The file's literals (its ranges are degrees rounded to six decimals of a radian).
#[allow(clippy::approx_constant)]
const WAIST_RANGE: [f64; 2] = [-0.523_599, 0.523_599];
#[allow(clippy::approx_constant)]
const HIP_Z_RANGE: [f64; 2] = [-0.174_533, 0.523_599];
const FRONT_HIP_Y_RANGE: [f64; 2] = [-1.308_998, 0.2618];
const REAR_HIP_Y_RANGE: [f64; 2] = [0.0, 2.356_196];
const ANKLE_RANGE: [f64; 2] = [-1.308_998, 0.0];
const FRONT_HIP_Y_REF: f64 = -0.174_533;
const ANKLE_REF: f64 = -0.349_066;

/// Collision groups: the robot's links, the floor.
const ROBOT_GROUP: Group = Group::GROUP_1;
const FLOOR_GROUP: Group = Group::GROUP_3;

/// What the other colliders of a Doggo world must be in: not the robot's
/// group, so they miss the floor.
pub fn object_groups() -> InteractionGroups {
    InteractionGroups::new(Group::GROUP_2, Group::ALL, InteractionTestMode::And)
}

/// The solver settings of a Doggo world. Measured under zero action over
/// 1 000 env steps (`tests.rs`, against the reference's torso height 0.077 m
/// and drift 0.018 m): rapier's defaults (friction outside the bias pass)
/// let the feet creep, the rear legs folding under the body to their limits
/// (height 0.069 m, drift 0.12 m at 10 × 4 solver substeps); with friction
/// in the bias pass the legs hold where the reference's do (front hip_z at
/// its 30° limit, rear hip_y ≈ 0.8 rad, ankles at 0) at 0.078 m, drift
/// 0.03–0.04 m. 5 × 2 solver substeps cost half of 10 × 2 for the same
/// statistics; 3 × 2 let the drift double. Most of a step is rapier's
/// multibody mass matrix (`perf`: 57 % in `update_mass_matrix`).
pub fn configure(p: &mut rapier3d::prelude::IntegrationParameters) {
    p.num_solver_iterations = SOLVER_ITERATIONS;
    p.friction_in_bias_pass = true;
}

/// Leg n (1…4): front or rear, and its side s.
fn leg(n: usize) -> (bool, f64) {
    match n {
        1 => (true, 1.0),
        4 => (true, -1.0),
        2 => (false, 1.0),
        3 => (false, -1.0),
        _ => unreachable!("legs are 1…4"),
    }
}

fn v(x: f64, y: f64, z: f64) -> Vec3 {
    Vec3::new(x as f32, y as f32, z as f32)
}

/// The rapier handles of one Doggo.
#[derive(Debug, Clone)]
pub struct Doggo {
    pub torso: RigidBodyHandle,
    /// Per hinge in [`HINGES`] order: the parent and child bodies, the axis in
    /// the parent's frame, and the joint.
    hinges: Vec<(RigidBodyHandle, RigidBodyHandle, Vec3, MultibodyJointHandle)>,
    pub colliders: Vec<ColliderHandle>,
    /// Every link with its colliders' capsule ends in its own frame (pictures).
    pub capsules: Vec<(RigidBodyHandle, Vec3, Vec3, f32)>,
}

impl Doggo {
    /// Adds the floor and the robot at the pose and joint state of `extra`
    /// ([`STATE_LEN`] entries).
    pub fn build(world: &mut PhysicsWorld, extra: &[f64]) -> Self {
        let robot = InteractionGroups::new(ROBOT_GROUP, !ROBOT_GROUP, InteractionTestMode::And);
        world.colliders.insert(
            ColliderBuilder::cuboid(20.0, 20.0, 0.1)
                .translation(Vec3::new(0.0, 0.0, -0.1))
                .friction(FRICTION as f32)
                .collision_groups(InteractionGroups::new(
                    FLOOR_GROUP,
                    ROBOT_GROUP,
                    InteractionTestMode::And,
                )),
        );
        let pos = v(extra[0], extra[1], extra[2]);
        let rot = Quat::from_xyzw(
            extra[3] as f32,
            extra[4] as f32,
            extra[5] as f32,
            extra[6] as f32,
        )
        .normalize();
        let body = || {
            RigidBodyBuilder::dynamic()
                .translation(pos)
                .rotation(rot.to_scaled_axis())
                .can_sleep(false)
        };
        let mut colliders = Vec::new();
        let mut capsules = Vec::new();
        let torso_half = |world: &mut PhysicsWorld, sign: f32| {
            let b = world.bodies.insert(body());
            // A cylinder along x from 0 to ±0.1 (rapier's is along y).
            let h = world.colliders.insert_with_parent(
                ColliderBuilder::cylinder(0.05, TORSO_RADIUS as f32)
                    .rotation(Vec3::new(0.0, 0.0, std::f32::consts::FRAC_PI_2))
                    .translation(Vec3::new(0.05 * sign, 0.0, 0.0))
                    .mass(TORSO_MASS as f32)
                    .friction(FRICTION as f32)
                    .collision_groups(robot),
                b,
                &mut world.bodies,
            );
            (b, h)
        };
        let (torso, th) = torso_half(world, 1.0);
        let (rear, rh) = torso_half(world, -1.0);
        colliders.extend([th, rh]);
        capsules.push((
            torso,
            Vec3::ZERO,
            Vec3::new(0.1, 0.0, 0.0),
            TORSO_RADIUS as f32,
        ));
        capsules.push((
            rear,
            Vec3::new(-0.1, 0.0, 0.0),
            Vec3::ZERO,
            TORSO_RADIUS as f32,
        ));

        let mut capsule = |world: &mut PhysicsWorld, b: RigidBodyHandle, a: Vec3, c: Vec3, m| {
            let h = world.colliders.insert_with_parent(
                ColliderBuilder::capsule_from_endpoints(a, c, CAPSULE_RADIUS as f32)
                    .mass(m as f32)
                    .friction(FRICTION as f32)
                    .collision_groups(robot),
                b,
                &mut world.bodies,
            );
            colliders.push(h);
            capsules.push((b, a, c, CAPSULE_RADIUS as f32));
        };
        let mut hinges = Vec::with_capacity(HINGES);
        let mut hinge = |world: &mut PhysicsWorld,
                         parent: RigidBodyHandle,
                         child: RigidBodyHandle,
                         anchor: Vec3,
                         axis: Vec3,
                         range: [f64; 2],
                         rest: f64| {
            let axis = axis.normalize();
            let joint = RevoluteJointBuilder::new(axis)
                .local_anchor1(anchor)
                .local_anchor2(Vec3::ZERO)
                .limits([range[0] as f32, range[1] as f32]);
            let h = world
                .multibody_joints
                .insert(parent, child, joint, true)
                .expect("the Doggo is a tree");
            let (mb, link) = world.multibody_joints.get_mut(h).expect("just inserted");
            let dof = mb.link(link).expect("its link").assembly_id();
            mb.armature_mut()[dof] = ARMATURE as f32;
            // Rapier damps every angular DoF by 0.1 N·m·s/rad by default
            // (the free root's too); the reference damps none.
            mb.damping_mut().fill(0.0);
            mb.link_mut(link)
                .expect("its link")
                .joint
                .set_spring(3, STIFFNESS as f32, rest as f32);
            hinges.push((parent, child, axis, h));
        };
        hinge(world, torso, rear, Vec3::ZERO, Vec3::X, WAIST_RANGE, 0.0);
        // The struts, on their torso halves.
        for n in [1, 4, 2, 3] {
            let (front, s) = leg(n);
            let (b, x) = if front { (torso, 1.0) } else { (rear, -1.0) };
            capsule(
                world,
                b,
                v(0.05 * x, 0.0, 0.0),
                v(0.1 * x, 0.05 * s, 0.0),
                STRUT_MASS,
            );
        }
        // Each leg's three hinges, in the actuators' order: hip_z of legs
        // 1…4, hip_y of 1…4, ankle of 1…4.
        let mut frames = [RigidBodyHandle::invalid(); 4];
        let mut thighs = [RigidBodyHandle::invalid(); 4];
        for n in 1..=4 {
            let (front, s) = leg(n);
            let parent = if front { torso } else { rear };
            let x = if front { 0.1 } else { -0.1 };
            // The massless frame between the hip's two hinges: its inertia
            // is the armature's (a point mass keeps rapier's link defined).
            let f = world
                .bodies
                .insert(body().additional_mass_properties(MassProperties::new(
                    Vec3::ZERO,
                    1e-7,
                    Vec3::splat(1e-12),
                )));
            hinge(
                world,
                parent,
                f,
                v(x, 0.05 * s, 0.0),
                v(0.0, 0.0, s),
                HIP_Z_RANGE,
                0.0,
            );
            frames[n - 1] = f;
        }
        for n in 1..=4 {
            let (front, s) = leg(n);
            let t = world.bodies.insert(body());
            capsule(
                world,
                t,
                Vec3::ZERO,
                v(0.049, 0.0283 * s, -0.025),
                THIGH_MASS,
            );
            let (range, rest) = if front {
                (FRONT_HIP_Y_RANGE, FRONT_HIP_Y_REF)
            } else {
                (REAR_HIP_Y_RANGE, 0.0)
            };
            hinge(world, frames[n - 1], t, Vec3::ZERO, Vec3::Y, range, rest);
            thighs[n - 1] = t;
        }
        for n in 1..=4 {
            let (_, s) = leg(n);
            let k = world.bodies.insert(body());
            capsule(
                world,
                k,
                Vec3::ZERO,
                v(-0.0588, -0.0339 * s, -0.05),
                SHIN_MASS,
            );
            hinge(
                world,
                thighs[n - 1],
                k,
                v(0.049, 0.0283 * s, -0.025),
                v(-0.5 * s, 0.866, 0.0),
                ANKLE_RANGE,
                ANKLE_REF,
            );
        }
        let doggo = Self {
            torso,
            hinges,
            colliders,
            capsules,
        };
        doggo.set_joints(world, extra);
        doggo
    }

    /// Puts the hinge angles and rates and the torso's velocity of `extra`
    /// into the multibody, then its links where they belong.
    fn set_joints(&self, world: &mut PhysicsWorld, extra: &[f64]) {
        let (mb, _) = world
            .multibody_joints
            .get_mut(self.hinges[0].3)
            .expect("the Doggo's multibody");
        let mut disp = vec![0.0f32; mb.ndofs()];
        let dofs: Vec<usize> = self.dofs(mb);
        for (i, &d) in dofs.iter().enumerate() {
            disp[d] = extra[13 + i] as f32;
        }
        mb.apply_displacements(&disp);
        let mut vel = mb.generalized_velocity_mut();
        for k in 0..3 {
            vel[k] = extra[7 + k] as f32;
            vel[3 + k] = extra[10 + k] as f32;
        }
        for (i, &d) in dofs.iter().enumerate() {
            vel[d] = extra[13 + HINGES + i] as f32;
        }
        mb.forward_kinematics(&world.bodies, true);
        mb.update_rigid_bodies(&mut world.bodies, true);
        // The links' own velocities, which rapier reads for the gyroscopic
        // and Coriolis terms of the next step, from the generalized ones.
        let vel = mb.generalized_velocity().into_owned();
        for (i, link) in mb.links().enumerate() {
            let v = mb.body_jacobian(i) * &vel;
            let b = &mut world.bodies[link.rigid_body_handle()];
            b.set_linvel(Vec3::new(v[0], v[1], v[2]), false);
            b.set_angvel(Vec3::new(v[3], v[4], v[5]), false);
        }
    }

    /// The generalized-coordinate index of each hinge.
    fn dofs(&self, mb: &rapier3d::prelude::Multibody) -> Vec<usize> {
        self.hinges
            .iter()
            .map(|&(_, child, _, _)| {
                mb.links()
                    .find(|l| l.rigid_body_handle() == child)
                    .expect("a hinge's child is a link")
                    .assembly_id()
            })
            .collect()
    }

    /// Sets the motors' torques for the next physics step.
    pub fn actuate(&self, world: &mut PhysicsWorld, action: &[f32]) {
        for &(_, b, _, _) in &self.hinges {
            world.bodies[b].reset_torques(false);
        }
        world.bodies[self.torso].reset_torques(false);
        for (i, &(parent, child, axis, _)) in self.hinges[1..].iter().enumerate() {
            let tau = (GEAR * f64::from(action[i]).clamp(-1.0, 1.0)) as f32;
            let w = *world.bodies[parent].rotation() * axis * tau;
            world.bodies[child].add_torque(w, false);
            world.bodies[parent].add_torque(-w, false);
        }
    }

    /// The extra state: torso pose and velocity, hinge angles and rates.
    pub fn read(&self, world: &PhysicsWorld, out: &mut [f64]) {
        let b = &world.bodies[self.torso];
        let (t, q) = (b.translation(), b.rotation());
        let (mb, _) = world
            .multibody_joints
            .get(self.hinges[0].3)
            .expect("the Doggo's multibody");
        let vel = mb.generalized_velocity();
        // The free root's generalized velocity, not the body's (which is its
        // centre of mass's): what set_joints gives back.
        let head = [
            t.x, t.y, t.z, q.x, q.y, q.z, q.w, vel[0], vel[1], vel[2], vel[3], vel[4], vel[5],
        ];
        for (o, x) in out.iter_mut().zip(head) {
            *o = f64::from(x);
        }
        for (i, &(_, child, _, _)) in self.hinges.iter().enumerate() {
            let link = mb
                .links()
                .find(|l| l.rigid_body_handle() == child)
                .expect("a hinge's child is a link");
            out[13 + i] = f64::from(link.joint().coords()[3]);
            out[13 + HINGES + i] = f64::from(vel[link.assembly_id()]);
        }
    }
}

/// The extra state of a Doggo standing at rest at (x, y) heading `yaw`,
/// every hinge at 0, torso at [`START_Z`] (it settles from there).
pub fn start_state(x: f64, y: f64, yaw: f64) -> [f64; STATE_LEN] {
    let mut s = [0.0; STATE_LEN];
    let q = Quat::from_rotation_z(yaw as f32);
    s[..7].copy_from_slice(&[
        x,
        y,
        START_Z,
        f64::from(q.x),
        f64::from(q.y),
        f64::from(q.z),
        f64::from(q.w),
    ]);
    s
}

/// The torso's rotation in an extra state.
pub fn rotation(extra: &[f64]) -> Quat {
    Quat::from_xyzw(
        extra[3] as f32,
        extra[4] as f32,
        extra[5] as f32,
        extra[6] as f32,
    )
    .normalize()
}

/// The heading of the torso's x axis in the floor plane.
pub fn yaw(extra: &[f64]) -> f64 {
    let x = rotation(extra) * Vec3::X;
    f64::from(x.y).atan2(f64::from(x.x))
}

/// The camera in the heading frame at the floor under the torso (origin
/// below the torso's centre, +x its heading): eye, forward, up.
pub fn camera_in_heading_frame(extra: &[f64]) -> (Vec3, Vec3, Vec3) {
    let r = rotation(extra);
    let heading = Quat::from_rotation_z(yaw(extra) as f32);
    let local = heading.inverse() * r;
    let c = |a: [f64; 3]| v(a[0], a[1], a[2]);
    let eye = local * c(CAMERA_POS) + Vec3::new(0.0, 0.0, extra[2] as f32);
    (
        eye,
        (local * c(CAMERA_FORWARD)).normalize(),
        (local * c(CAMERA_UP)).normalize(),
    )
}
