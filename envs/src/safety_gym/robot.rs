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
//! **Car** is not built yet (CarGoal1 is listed in the registry as planned).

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

/// Which robot a task drives.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Robot {
    Point,
}

impl Robot {
    pub fn radius(self) -> f64 {
        match self {
            Robot::Point => point::RADIUS,
        }
    }

    /// Simulated time of one env step.
    pub fn env_dt(self) -> f64 {
        match self {
            Robot::Point => point::ENV_DT,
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
        }
    }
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
