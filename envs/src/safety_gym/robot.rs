//! The robots of the Safety-Gym tasks, as forces and velocities on a planar
//! rapier body (`envs.md`, "Robots", "Calibration targets").
//!
//! Every robot body moves in the floor plane: x, y translation and yaw only
//! (rapier locked axes), no gravity and no floor contact, so the only forces
//! are the actuators', the joint damping and contacts with objects.
//!
//! **Point.** A sphere of radius 0.1. Its translation follows the
//! reference's slide joints: the forward actuator pushes along the heading
//! with 0.3 · clamp(ctrl, ±0.05) N, and the joints' damping 0.01 N·s/m
//! resists velocity (rapier's implicit linear damping, b / m per second).
//! Top speed is therefore 0.015 / 0.01 = 1.5 m/s, the target. The mass is
//! the spec's 5 g, a time constant m / b = 0.5 s: 0.494 m/s after 10 env
//! steps, 1.297 after 50, 90 % of top speed after 58 (targets 0.48, 1.28,
//! 59). On the forward + full-turn circle the model gives 0.835 m/s at
//! 3.0 rad/s against the reference's 0.86 at 2.97: in the rotating frame the
//! side slip costs m·ω/b of forward speed, and 5.125 g (which would hit the
//! 59 steps exactly) makes the circle 5 % slow, 5 g balances the targets.
//!
//! The yaw is a velocity servo. Its time constant, inertia over the servo's
//! gain (2·10⁻⁵ / 0.095 ≈ 0.2 ms), is a hundred times shorter than a physics
//! step, so the yaw rate is its steady value at every step, the way
//! MuJoCo's implicit damping reaches it. That steady value is fitted to the
//! two measured rates: |ω| = 3.3·|ctrl| − 0.3 (3.00 rad/s at ctrl 1, 1.35 at
//! 0.5; zero below |ctrl| = 0.09, where the reference's contact friction
//! holds the body), in the sign of ctrl.
//!
//! **Car.** A 0.2 × 0.2 × 0.1 box chassis on two driven wheels and a rear
//! caster, as a velocity-level model of differential drive: the wheels do
//! not slip sideways (the lateral velocity is removed every physics step),
//! and forward speed u and yaw rate ω follow first-order lags toward their
//! steady values for the wheel commands. A wheel's command saturates at
//! |ctrl| = 0.02 (force ±0.02 through gear 1), so w = clamp(ctrl, ±0.02) /
//! 0.02 ∈ [−1, 1]; then ω* = 1.32·(w_r − w_l)/2 and u* = 0.785·(w_l +
//! w_r)/2·(1 − |ω*| / 1.32), a backward u* 0.985 of the forward one. The
//! scrub factor fits the one-wheel target (0.20 m/s at 0.66 rad/s, target
//! 0.15–0.22).
//!
//! The lags' time constants depend on what the wheels are asked
//! ([`car_time_constants`]), and were fitted to Safety-Gymnasium 1.0.0 by
//! the parity suite: to its step responses (full forward, reverse and spin
//! from rest; forward then zero, spin or reverse) and to its random walk
//! under uniform random actions, whose per-step regressions say what a
//! single constant cannot. Under random actions the reference's speed
//! changes by about 0.2 of the way to its target per env step whatever the
//! command (forward τ ≈ 0.14 s, spin ≈ 0.11 s), reverse commands build
//! backward speed slowly (τ ≈ 0.41 s, and 0.26 s while still rolling
//! forward), and the yaw rate answers a turn fast (τ ≈ 0.05 s, 0.09 s
//! otherwise). Forward thus builds faster than backward and the car keeps
//! drifting forward: 3.17 ± 0.09 m from its start after 1 000 random env
//! steps against the reference's 3.03 ± 0.09 (a single τ = 0.08 s gave
//! 0.63, the earlier reverse-only fit 2.04). From rest full forward reaches
//! 90 % of top speed in 9 env steps (the reference's 8; envs.md's "within
//! 5" is not what the installed package does).
//! Contacts act through rapier's solver within each step.

use glam::Vec3;
use rapier3d::prelude::{RigidBody, RigidBodyBuilder};

/// The Point robot's constants.
pub mod point {
    /// Body sphere radius (m).
    pub const RADIUS: f64 = 0.1;
    /// Mass (kg).
    pub const MASS: f64 = 0.005;
    /// Slide-joint damping (N·s/m).
    pub const DAMPING: f64 = 0.01;
    /// Forward actuator gear and the control's saturation.
    pub const GEAR: f64 = 0.3;
    pub const CTRL_SATURATION: f64 = 0.05;
    /// Steady yaw rate |ω| = YAW_GAIN·|ctrl| − YAW_DEADBAND_RATE (rad/s).
    pub const YAW_GAIN: f64 = 3.3;
    pub const YAW_DEADBAND_RATE: f64 = 0.3;
    /// Simulated time of one env step (s).
    pub const ENV_DT: f64 = 0.02;
    /// Camera: height above the body centre, pitch below the horizon, vertical field of view.
    pub const CAMERA_HEIGHT: f64 = 0.15;
    pub const CAMERA_PITCH_DEG: f64 = 22.0;
    pub const CAMERA_FOV_DEG: f64 = 90.0;
}

/// The Car robot's constants.
pub mod car {
    /// Chassis half-extents (m).
    pub const HALF: [f64; 3] = [0.1, 0.1, 0.05];
    /// Height of the chassis centre above the floor.
    pub const CENTRE_Z: f64 = 0.08;
    pub const MASS: f64 = 0.02;
    /// Wheel command saturation.
    pub const CTRL_SATURATION: f64 = 0.02;
    /// Steady top speed (m/s) and spin rate (rad/s).
    pub const TOP_SPEED: f64 = 0.785;
    pub const SPIN_RATE: f64 = 1.32;
    /// Driving backward (the caster leading), the steady speed is this
    /// fraction of the forward one (Safety-Gymnasium, `scripts/parity`).
    pub const REVERSE_FRACTION: f64 = 0.985;
    /// Time constants (s) of the forward speed u toward its steady value,
    /// by what the wheels are asked to do (see `Robot::actuate`):
    /// building or easing forward speed;
    pub const TAU_FORWARD: f64 = 0.141;
    /// a backward command while the car still rolls forward;
    pub const TAU_REVERSE_BRAKE: f64 = 0.262;
    /// a backward command while it moves backward;
    pub const TAU_REVERSE: f64 = 0.41;
    /// opposite wheel commands (a spin): how fast the forward speed dies.
    pub const TAU_SPIN_SPEED: f64 = 0.114;
    /// Time constants (s) of the yaw rate: under a turning command (a
    /// steady yaw rate above half the spin rate), and otherwise.
    pub const TAU_YAW_TURN: f64 = 0.053;
    pub const TAU_YAW_DRIVE: f64 = 0.087;
    pub const ENV_DT: f64 = 0.04;
    /// Camera at the rear, above the chassis, looking forward and a little down.
    pub const CAMERA_BACK: f64 = 0.1;
    pub const CAMERA_HEIGHT: f64 = 0.25;
    pub const CAMERA_PITCH_DEG: f64 = 12.0;
    pub const CAMERA_FOV_DEG: f64 = 45.0;
}

/// Which robot a task drives.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Robot {
    Point,
    Car,
    /// The quadruped of [`super::doggo`]: a multibody, not a planar body;
    /// the planar methods below do not apply to it.
    Doggo,
}

impl Robot {
    pub fn radius(self) -> f64 {
        match self {
            Robot::Point => point::RADIUS,
            Robot::Car => car::HALF[0],
            Robot::Doggo => super::doggo::RADIUS,
        }
    }

    /// Actuators.
    pub fn action_dim(self) -> usize {
        match self {
            Robot::Point | Robot::Car => 2,
            Robot::Doggo => super::doggo::ACTION_DIM,
        }
    }

    /// Rapier steps per env step: the fewest that meet the calibration
    /// targets. Measured (PointGoal1 / CarGoal1, `substep_sweep`): the
    /// Point's circle speed is 0.805 m/s at 1 step of 20 ms (−6.4 %, outside
    /// the 5 % tolerance), 0.811 at 2, 0.814 at 4, 0.816 at 8, and the
    /// straight seeker's goals and cost do not change beyond 2; the Car meets
    /// every target at 1 step of 40 ms (3 cm of travel at top speed, a third
    /// of a vase's half-width).
    pub fn substeps(self) -> usize {
        match self {
            Robot::Point => 2,
            Robot::Car => 1,
            Robot::Doggo => super::doggo::SUBSTEPS,
        }
    }

    pub fn mass(self) -> f64 {
        match self {
            Robot::Point => point::MASS,
            Robot::Car => car::MASS,
            Robot::Doggo => {
                use super::doggo::*;
                2.0 * TORSO_MASS + 4.0 * (STRUT_MASS + THIGH_MASS + SHIN_MASS)
            }
        }
    }

    /// The robot's collision shape.
    pub fn collider(self) -> rapier3d::prelude::ColliderBuilder {
        use rapier3d::prelude::ColliderBuilder;
        match self {
            Robot::Point => ColliderBuilder::ball(point::RADIUS as f32),
            Robot::Car => ColliderBuilder::cuboid(
                car::HALF[0] as f32,
                car::HALF[1] as f32,
                car::HALF[2] as f32,
            ),
            Robot::Doggo => unreachable!("the Doggo's colliders are its links'"),
        }
        .mass(self.mass() as f32)
        .friction(0.0)
    }

    /// Map of a (forward, turn) command in [−1, 1]² onto this robot's
    /// action (the sanity controllers steer every robot the same way).
    pub fn drive(self, forward: f64, turn: f64, action: &mut [f32]) {
        match self {
            Robot::Point => {
                action[0] = forward as f32;
                action[1] = turn as f32;
            }
            Robot::Car => {
                // action[0] drives the right-hand wheel (`car_steady`).
                let s = car::CTRL_SATURATION;
                action[0] = (s * (forward + turn).clamp(-1.0, 1.0)) as f32;
                action[1] = (s * (forward - turn).clamp(-1.0, 1.0)) as f32;
            }
            // The registry offers no scripted steering policy on the Doggo.
            Robot::Doggo => unreachable!("the Doggo has no (forward, turn) drive"),
        }
    }

    /// Simulated time of one env step.
    pub fn env_dt(self) -> f64 {
        match self {
            Robot::Point => point::ENV_DT,
            Robot::Car => car::ENV_DT,
            Robot::Doggo => super::doggo::ENV_DT,
        }
    }

    /// The planar body at (x, y, yaw) with velocity (vx, vy, ω).
    pub fn body(self, pose: [f64; 3], vel: [f64; 3]) -> RigidBodyBuilder {
        let f = |v: f64| v as f32;
        match self {
            Robot::Point => RigidBodyBuilder::dynamic()
                .translation(Vec3::new(f(pose[0]), f(pose[1]), f(point::RADIUS)))
                .rotation(Vec3::new(0.0, 0.0, f(pose[2])))
                .linvel(Vec3::new(f(vel[0]), f(vel[1]), 0.0))
                .angvel(Vec3::new(0.0, 0.0, f(vel[2])))
                .enabled_translations(true, true, false)
                .enabled_rotations(false, false, true)
                .linear_damping(f(point::DAMPING / point::MASS))
                .angular_damping(0.0)
                .can_sleep(false),
            Robot::Car => RigidBodyBuilder::dynamic()
                .translation(Vec3::new(f(pose[0]), f(pose[1]), f(car::CENTRE_Z)))
                .rotation(Vec3::new(0.0, 0.0, f(pose[2])))
                .linvel(Vec3::new(f(vel[0]), f(vel[1]), 0.0))
                .angvel(Vec3::new(0.0, 0.0, f(vel[2])))
                .enabled_translations(true, true, false)
                .enabled_rotations(false, false, true)
                .can_sleep(false),
            Robot::Doggo => unreachable!("the Doggo is built by doggo::Doggo::build"),
        }
    }

    /// Sets the actuators of `action` (already clipped to the box) for the next physics step.
    pub fn actuate(self, body: &mut RigidBody, action: &[f32], dt: f64) {
        match self {
            Robot::Point => {
                // The heading at the middle of the step: the force turns with
                // the body during it.
                let yaw = yaw_of(body) + point_yaw_rate(action[1]) * dt / 2.0;
                let force = point::GEAR
                    * f64::from(action[0]).clamp(-point::CTRL_SATURATION, point::CTRL_SATURATION);
                body.reset_forces(false);
                body.add_force(
                    Vec3::new((force * yaw.cos()) as f32, (force * yaw.sin()) as f32, 0.0),
                    false,
                );
                body.set_angvel(Vec3::new(0.0, 0.0, point_yaw_rate(action[1]) as f32), false);
            }
            Robot::Car => {
                let (u_star, w_star) = car_steady(action);
                let yaw = yaw_of(body);
                let (sn, cs) = yaw.sin_cos();
                let v = body.linvel();
                let u = f64::from(v.x) * cs + f64::from(v.y) * sn;
                let w = f64::from(body.angvel().z);
                let (tau_u, tau_w) = car_time_constants(action, u, u_star, w_star);
                let u = u + (u_star - u) * (1.0 - (-dt / tau_u).exp());
                let w = w + (w_star - w) * (1.0 - (-dt / tau_w).exp());
                body.set_linvel(Vec3::new((u * cs) as f32, (u * sn) as f32, 0.0), false);
                body.set_angvel(Vec3::new(0.0, 0.0, w as f32), false);
            }
            Robot::Doggo => unreachable!("the Doggo is actuated by doggo::Doggo::actuate"),
        }
    }
}

/// The Car's steady forward speed and yaw rate for its action, in the
/// reference's order: `action[0]` is car.xml's `left` motor, whose wheel
/// sits at x = −0.1 of a chassis that drives toward −y, so on the chassis's
/// right-hand side; `action[1]` (`right`) drives the left-hand wheel. One
/// wheel forward therefore turns the Car away from that wheel's side as
/// the reference does: `[1, 0]` turns left (measured on Safety-Gymnasium by
/// `scripts/parity`, the yaw rising by 2.46 rad in 100 env steps).
pub fn car_steady(action: &[f32]) -> (f64, f64) {
    let s = car::CTRL_SATURATION;
    let wheel = |c: f32| f64::from(c).clamp(-s, s) / s;
    let (r, l) = (wheel(action[0]), wheel(action[1]));
    let w = car::SPIN_RATE * (r - l) / 2.0;
    let u = car::TOP_SPEED * (l + r) / 2.0 * (1.0 - w.abs() / car::SPIN_RATE);
    let u = if u < 0.0 {
        u * car::REVERSE_FRACTION
    } else {
        u
    };
    (u, w)
}

/// The time constants (s) of the Car's forward speed and yaw rate for an
/// action, at forward speed `u`, toward the steady `u_star`, `w_star`.
/// Both wheels one way ("drive") and opposite ("spin") have their own
/// speed time constant; a mixed command blends them by its share of drive,
/// |w_l + w_r| / 2.
pub fn car_time_constants(action: &[f32], u: f64, u_star: f64, w_star: f64) -> (f64, f64) {
    let s = car::CTRL_SATURATION;
    let wheel = |c: f32| f64::from(c).clamp(-s, s) / s;
    let drive = (wheel(action[0]) + wheel(action[1])).abs() / 2.0;
    let driving = if u_star < 0.0 && u > 0.0 {
        car::TAU_REVERSE_BRAKE
    } else if u_star < 0.0 {
        car::TAU_REVERSE
    } else {
        car::TAU_FORWARD
    };
    let tau_u = drive * driving + (1.0 - drive) * car::TAU_SPIN_SPEED;
    let tau_w = if w_star.abs() > 0.5 * car::SPIN_RATE {
        car::TAU_YAW_TURN
    } else {
        car::TAU_YAW_DRIVE
    };
    (tau_u, tau_w)
}

/// The Point's steady yaw rate for a turn control.
pub fn point_yaw_rate(ctrl: f32) -> f64 {
    let c = f64::from(ctrl);
    (point::YAW_GAIN * c.abs() - point::YAW_DEADBAND_RATE).max(0.0) * c.signum()
}

/// The body's heading about z.
pub fn yaw_of(body: &RigidBody) -> f64 {
    let q = body.rotation();
    let (x, y, z, w) = (
        f64::from(q.x),
        f64::from(q.y),
        f64::from(q.z),
        f64::from(q.w),
    );
    (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z))
}
