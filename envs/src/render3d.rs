//! A small 64×64 ray caster shared by every 3-D scene (Reacher, Sequential
//! Pushing, and later the Safety-Gym tasks).
//!
//! A scene is a perspective [`Camera`], an optional patterned [`Floor`], a
//! light, and analytic [`Shape`]s with flat colours and diffuse shading. What
//! never moves for a fixed camera (floor, table, walls) is cast once into a
//! *backdrop* (colour + depth per pixel); each frame copies the backdrop and
//! casts only the moving primitives, each inside the screen rectangle its
//! bounding box projects to. That keeps a frame at a few hundred
//! ray–primitive tests instead of 4096 × the primitive count.
//!
//! Determinism: everything is plain `f32` arithmetic in a fixed order (no
//! threads, no fused multiply-add, no platform math beyond `sqrt`, which IEEE
//! 754 rounds exactly), so the same scene draws the same bytes.
//!
//! Coordinates are right-handed with z up, as in the MuJoCo references.

use glam::{Mat3, Vec3};

use crate::{EnvError, FRAME_BYTES, FRAME_SIDE};

const PIXELS: usize = FRAME_SIDE * FRAME_SIDE;
const HALF: f32 = FRAME_SIDE as f32 / 2.0;
/// Rays start this far in front of the eye.
const NEAR: f32 = 1e-3;

/// A pinhole camera.
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    pub eye: Vec3,
    /// Unit viewing direction.
    pub forward: Vec3,
    /// Unit vector to the right of the image.
    pub right: Vec3,
    /// Unit vector to the top of the image.
    pub up: Vec3,
    /// Pixels per unit of `tan(angle)`: `32 / tan(fov_y / 2)`.
    pub focal: f32,
}

impl Camera {
    /// A camera at `eye` looking along `forward`, with `up_hint` giving the
    /// image's up direction (it need not be orthogonal to `forward`) and a
    /// vertical field of view in degrees.
    pub fn new(eye: Vec3, forward: Vec3, up_hint: Vec3, fov_y_deg: f32) -> Self {
        let forward = forward.normalize();
        let right = forward.cross(up_hint).normalize();
        let up = right.cross(forward);
        let focal = HALF / (fov_y_deg.to_radians() / 2.0).tan();
        Self {
            eye,
            forward,
            right,
            up,
            focal,
        }
    }

    /// A camera at `eye` looking at `target`.
    pub fn look_at(eye: Vec3, target: Vec3, up_hint: Vec3, fov_y_deg: f32) -> Self {
        Self::new(eye, target - eye, up_hint, fov_y_deg)
    }

    /// Unit ray direction through the centre of pixel (`px`, `py`), row 0 at the top.
    pub fn ray(&self, px: usize, py: usize) -> Vec3 {
        let sx = (px as f32 + 0.5 - HALF) / self.focal;
        let sy = (HALF - (py as f32 + 0.5)) / self.focal;
        (self.forward + self.right * sx + self.up * sy).normalize()
    }

    /// Continuous pixel coordinates of a world point, or `None` behind the camera.
    pub fn project(&self, p: Vec3) -> Option<(f32, f32)> {
        let v = p - self.eye;
        let z = v.dot(self.forward);
        if z <= NEAR {
            return None;
        }
        Some((
            HALF + v.dot(self.right) / z * self.focal,
            HALF - v.dot(self.up) / z * self.focal,
        ))
    }
}

/// An analytic primitive.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    Sphere {
        center: Vec3,
        radius: f32,
    },
    /// An oriented box: `axes` holds the box's unit axes as columns.
    Cuboid {
        center: Vec3,
        half: Vec3,
        axes: Mat3,
    },
    /// Segment `a`–`b` swept by a sphere.
    Capsule {
        a: Vec3,
        b: Vec3,
        radius: f32,
    },
    /// A capped cylinder with axis `a`–`b`.
    Cylinder {
        a: Vec3,
        b: Vec3,
        radius: f32,
    },
    /// A flat, double-sided disc.
    Disc {
        center: Vec3,
        normal: Vec3,
        radius: f32,
    },
}

impl Shape {
    /// The shape moved by the rigid motion `p ↦ rot·p + offset`.
    pub fn transformed(&self, rot: Mat3, offset: Vec3) -> Shape {
        let p = |v: Vec3| rot * v + offset;
        match *self {
            Shape::Sphere { center, radius } => Shape::Sphere {
                center: p(center),
                radius,
            },
            Shape::Cuboid { center, half, axes } => Shape::Cuboid {
                center: p(center),
                half,
                axes: rot * axes,
            },
            Shape::Capsule { a, b, radius } => Shape::Capsule {
                a: p(a),
                b: p(b),
                radius,
            },
            Shape::Cylinder { a, b, radius } => Shape::Cylinder {
                a: p(a),
                b: p(b),
                radius,
            },
            Shape::Disc {
                center,
                normal,
                radius,
            } => Shape::Disc {
                center: p(center),
                normal: rot * normal,
                radius,
            },
        }
    }
}

/// A shape with a colour (linear 0..1 RGB).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Prim {
    pub shape: Shape,
    pub color: [f32; 3],
    /// Lit with diffuse shading (`true`) or drawn in its flat colour.
    pub shaded: bool,
}

impl Prim {
    pub fn new(shape: Shape, color: [f32; 3]) -> Self {
        Self {
            shape,
            color,
            shaded: true,
        }
    }

    /// Drawn in its flat colour, whatever the light (markers, hazards).
    pub fn flat(shape: Shape, color: [f32; 3]) -> Self {
        Self {
            shape,
            color,
            shaded: false,
        }
    }
}

/// The pattern of a horizontal floor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pattern {
    /// Alternating squares of side `cell`.
    Checker { cell: f32, a: [f32; 3], b: [f32; 3] },
    /// Lines of width `line` every `cell`, over `base`.
    Grid {
        cell: f32,
        line: f32,
        base: [f32; 3],
        lines: [f32; 3],
    },
}

/// A horizontal floor at height `z`, optionally limited to `|x|, |y| <= half_extent`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Floor {
    pub z: f32,
    pub half_extent: Option<f32>,
    pub pattern: Pattern,
}

impl Floor {
    fn color_at(&self, x: f32, y: f32) -> Option<[f32; 3]> {
        if let Some(h) = self.half_extent
            && (x.abs() > h || y.abs() > h)
        {
            return None;
        }
        Some(match self.pattern {
            Pattern::Checker { cell, a, b } => {
                let i = (x / cell).floor() as i64 + (y / cell).floor() as i64;
                if i.rem_euclid(2) == 0 { a } else { b }
            }
            Pattern::Grid {
                cell,
                line,
                base,
                lines,
            } => {
                let on = |v: f32| {
                    let r = v.rem_euclid(cell);
                    r < line / 2.0 || r > cell - line / 2.0
                };
                if on(x) || on(y) { lines } else { base }
            }
        })
    }
}

/// Lighting: one directional light plus ambient.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Light {
    /// Unit direction *towards* the light.
    pub toward: Vec3,
    /// Share of the colour every surface gets, lit or not.
    pub ambient: f32,
}

impl Light {
    pub fn new(toward: Vec3, ambient: f32) -> Self {
        Self {
            toward: toward.normalize(),
            ambient,
        }
    }

    fn shade(&self, prim: &Prim, normal: Vec3) -> [f32; 3] {
        if !prim.shaded {
            return prim.color;
        }
        let k = self.ambient + (1.0 - self.ambient) * normal.dot(self.toward).max(0.0);
        [prim.color[0] * k, prim.color[1] * k, prim.color[2] * k]
    }
}

/// A camera with its backdrop (sky, floor and static primitives) cast once.
#[derive(Debug, Clone)]
pub struct Scene {
    camera: Camera,
    light: Light,
    rays: Vec<Vec3>,
    backdrop: Vec<u8>,
    depth: Vec<f32>,
}

impl Scene {
    /// Casts the backdrop: `sky` where nothing is hit, then the floor, then `fixed`.
    pub fn new(
        camera: Camera,
        light: Light,
        sky: [f32; 3],
        floor: Option<Floor>,
        fixed: &[Prim],
    ) -> Self {
        let mut rays = Vec::with_capacity(PIXELS);
        for py in 0..FRAME_SIDE {
            for px in 0..FRAME_SIDE {
                rays.push(camera.ray(px, py));
            }
        }
        let mut scene = Self {
            camera,
            light,
            rays,
            backdrop: vec![0; FRAME_BYTES],
            depth: vec![f32::INFINITY; PIXELS],
        };
        let sky = quantize(sky);
        for (i, d) in scene.rays.iter().enumerate() {
            scene.backdrop[i * 3..i * 3 + 3].copy_from_slice(&sky);
            let Some(floor) = floor else { continue };
            let o = scene.camera.eye;
            if d.z.abs() < 1e-9 {
                continue;
            }
            let t = (floor.z - o.z) / d.z;
            if t <= NEAR {
                continue;
            }
            let hit = o + *d * t;
            if let Some(c) = floor.color_at(hit.x, hit.y) {
                scene.backdrop[i * 3..i * 3 + 3].copy_from_slice(&quantize(c));
                scene.depth[i] = t;
            }
        }
        let mut backdrop = std::mem::take(&mut scene.backdrop);
        let mut depth = std::mem::take(&mut scene.depth);
        scene.draw(fixed, &mut backdrop, &mut depth);
        scene.backdrop = backdrop;
        scene.depth = depth;
        scene
    }

    pub fn camera(&self) -> &Camera {
        &self.camera
    }

    /// Draws the backdrop with `prims` over it into `out` (64×64 RGB8).
    pub fn render(&self, prims: &[Prim], out: &mut [u8]) -> Result<(), EnvError> {
        if out.len() != FRAME_BYTES {
            return Err(EnvError::FrameSize {
                expected: FRAME_BYTES,
                found: out.len(),
            });
        }
        out.copy_from_slice(&self.backdrop);
        let mut depth = [0.0f32; PIXELS];
        depth.copy_from_slice(&self.depth);
        self.draw(prims, out, &mut depth);
        Ok(())
    }

    /// Casts `prims` over a frame whose depth buffer is `depth` (ray
    /// parameter per pixel, `INFINITY` where nothing was drawn).
    pub fn draw(&self, prims: &[Prim], out: &mut [u8], depth: &mut [f32]) {
        let o = self.camera.eye;
        for prim in prims {
            let Some((x0, y0, x1, y1)) = self.screen_rect(&prim.shape) else {
                continue;
            };
            for py in y0..y1 {
                for px in x0..x1 {
                    let i = py * FRAME_SIDE + px;
                    let Some((t, n)) = intersect(&prim.shape, o, self.rays[i]) else {
                        continue;
                    };
                    if t < depth[i] {
                        depth[i] = t;
                        out[i * 3..i * 3 + 3].copy_from_slice(&quantize(self.light.shade(prim, n)));
                    }
                }
            }
        }
    }

    /// The pixel rectangle `[x0, x1) × [y0, y1)` that holds the shape's
    /// projection: the projected corners of its world bounding box, one pixel
    /// of margin. Nothing when the whole box is behind the camera; a box that
    /// reaches behind it is clipped at the camera's near plane first.
    fn screen_rect(&self, shape: &Shape) -> Option<(usize, usize, usize, usize)> {
        let (lo, hi) = bounds(shape);
        let (mut x0, mut y0, mut x1, mut y1) = (f32::MAX, f32::MAX, f32::MIN, f32::MIN);
        let corner = |k: usize| {
            Vec3::new(
                if k & 1 == 0 { lo.x } else { hi.x },
                if k & 2 == 0 { lo.y } else { hi.y },
                if k & 4 == 0 { lo.z } else { hi.z },
            )
        };
        let cam = &self.camera;
        let depth = |p: Vec3| (p - cam.eye).dot(cam.forward);
        // Every visible point lies at depth ≥ CLIP: a ray's hits start at
        // t > NEAR, and its direction is within 60° of the view axis.
        const CLIP: f32 = NEAR * 0.25;
        let mut add = |p: Vec3, z: f32| {
            let v = p - cam.eye;
            let (x, y) = (
                HALF + v.dot(cam.right) / z * cam.focal,
                HALF - v.dot(cam.up) / z * cam.focal,
            );
            x0 = x0.min(x);
            y0 = y0.min(y);
            x1 = x1.max(x);
            y1 = y1.max(y);
        };
        let mut any = false;
        for k in 0..8 {
            let (p, dp) = (corner(k), depth(corner(k)));
            if dp >= CLIP {
                add(p, dp);
                any = true;
            }
            // The box's edges from this corner that cross the clip plane:
            // the visible part of the box is bounded by its front corners
            // and these crossings.
            for bit in [1, 2, 4] {
                let q = corner(k ^ bit);
                let dq = depth(q);
                if k & bit == 0 && (dp < CLIP) != (dq < CLIP) {
                    let c = p + (q - p) * ((CLIP - dp) / (dq - dp));
                    add(c, CLIP);
                }
            }
        }
        if !any {
            return None; // wholly behind the camera
        }
        let side = FRAME_SIDE as f32;
        if x1 < 0.0 || y1 < 0.0 || x0 > side || y0 > side {
            return None;
        }
        let clamp = |v: f32| v.clamp(0.0, side) as usize;
        Some((
            clamp(x0 - 1.0),
            clamp(y0 - 1.0),
            clamp(x1 + 2.0),
            clamp(y1 + 2.0),
        ))
    }
}

/// A camera carried by a robot that moves in the plane and turns about z.
///
/// The camera is fixed in the robot's frame (robot at the origin, heading
/// +x), so its rays and where each meets the floor (z = 0) are computed once.
/// A frame at robot pose (x, y, yaw) colours the floor pixels from the world
/// point under them, then casts the world's primitives moved into the
/// robot's frame. Nothing about the world is baked, so every object is drawn
/// in every frame.
#[derive(Debug, Clone)]
pub struct FirstPerson {
    scene: Scene,
    /// Per pixel: the floor point in the robot's frame and the ray parameter there.
    ground: Vec<Option<(f32, f32, f32)>>,
}

impl FirstPerson {
    /// `camera` in the robot's frame; `sky` where neither floor nor object is hit.
    pub fn new(camera: Camera, light: Light, sky: [f32; 3]) -> Self {
        let scene = Scene::new(camera, light, sky, None, &[]);
        let eye = scene.camera.eye;
        let ground = scene
            .rays
            .iter()
            .map(|d| {
                if d.z >= -1e-6 {
                    return None;
                }
                let t = -eye.z / d.z;
                (t > NEAR).then_some((eye.x + d.x * t, eye.y + d.y * t, t))
            })
            .collect();
        Self { scene, ground }
    }

    pub fn camera(&self) -> &Camera {
        &self.scene.camera
    }

    /// Draws the view from pose (`x`, `y`, `yaw`): `floor(wx, wy)` gives the
    /// floor's RGB8 at a world point; `prims` are in world coordinates.
    pub fn render(
        &self,
        pose: (f32, f32, f32),
        floor: impl Fn(f32, f32) -> [u8; 3],
        prims: &[Prim],
        out: &mut [u8],
    ) -> Result<(), EnvError> {
        if out.len() != FRAME_BYTES {
            return Err(EnvError::FrameSize {
                expected: FRAME_BYTES,
                found: out.len(),
            });
        }
        let (x, y, yaw) = pose;
        let (s, c) = yaw.sin_cos();
        out.copy_from_slice(&self.scene.backdrop);
        let mut depth = [f32::INFINITY; PIXELS];
        for (i, g) in self.ground.iter().enumerate() {
            if let Some((lx, ly, t)) = *g {
                let rgb = floor(x + c * lx - s * ly, y + s * lx + c * ly);
                out[i * 3..i * 3 + 3].copy_from_slice(&rgb);
                depth[i] = t;
            }
        }
        // World → robot frame: p ↦ R(−yaw)·(p − (x, y, 0)).
        let rot = Mat3::from_rotation_z(-yaw);
        let offset = -(rot * Vec3::new(x, y, 0.0));
        let local: Vec<Prim> = prims
            .iter()
            .map(|p| Prim {
                shape: p.shape.transformed(rot, offset),
                ..*p
            })
            .collect();
        self.scene.draw(&local, out, &mut depth);
        Ok(())
    }
}

/// A linear 0..1 colour as RGB8.
pub fn quantize(c: [f32; 3]) -> [u8; 3] {
    c.map(|v| (v * 255.0).round().clamp(0.0, 255.0) as u8)
}

/// World axis-aligned bounds of a shape.
fn bounds(shape: &Shape) -> (Vec3, Vec3) {
    match *shape {
        Shape::Sphere { center, radius } => (center - radius, center + radius),
        Shape::Cuboid { center, half, axes } => {
            let ext = axes.x_axis.abs() * half.x
                + axes.y_axis.abs() * half.y
                + axes.z_axis.abs() * half.z;
            (center - ext, center + ext)
        }
        Shape::Capsule { a, b, radius } | Shape::Cylinder { a, b, radius } => {
            (a.min(b) - radius, a.max(b) + radius)
        }
        Shape::Disc { center, radius, .. } => (center - radius, center + radius),
    }
}

/// Nearest hit `t > NEAR` of the ray `o + t·d` (unit `d`) and the outward unit normal there.
pub fn intersect(shape: &Shape, o: Vec3, d: Vec3) -> Option<(f32, Vec3)> {
    match *shape {
        Shape::Sphere { center, radius } => {
            let oc = o - center;
            let b = oc.dot(d);
            let c = oc.dot(oc) - radius * radius;
            let h = b * b - c;
            if h < 0.0 {
                return None;
            }
            let t = -b - h.sqrt();
            (t > NEAR).then(|| (t, (oc + d * t) / radius))
        }
        Shape::Cuboid { center, half, axes } => {
            // The ray in the box's frame, then the slab test.
            let rel = o - center;
            let lo = axes.transpose() * rel;
            let ld = axes.transpose() * d;
            let (mut t_near, mut t_far) = (f32::MIN, f32::MAX);
            let mut axis = 0usize;
            let mut sign = 1.0f32;
            for k in 0..3 {
                let (ok, dk, hk) = (lo[k], ld[k], half[k]);
                if dk.abs() < 1e-12 {
                    if ok.abs() > hk {
                        return None;
                    }
                    continue;
                }
                let inv = 1.0 / dk;
                let mut t1 = (-hk - ok) * inv;
                let mut t2 = (hk - ok) * inv;
                let mut s = -1.0;
                if t1 > t2 {
                    std::mem::swap(&mut t1, &mut t2);
                    s = 1.0;
                }
                if t1 > t_near {
                    t_near = t1;
                    axis = k;
                    sign = s;
                }
                t_far = t_far.min(t2);
                if t_near > t_far {
                    return None;
                }
            }
            if t_near <= NEAR {
                return None;
            }
            Some((t_near, axes.col(axis) * sign))
        }
        Shape::Capsule { a, b, radius } => {
            let ba = b - a;
            let oa = o - a;
            let baba = ba.dot(ba);
            let bard = ba.dot(d);
            let baoa = ba.dot(oa);
            let rdoa = d.dot(oa);
            let oaoa = oa.dot(oa);
            let qa = baba - bard * bard;
            let qb = baba * rdoa - baoa * bard;
            let qc = baba * oaoa - baoa * baoa - radius * radius * baba;
            let h = qb * qb - qa * qc;
            if h >= 0.0 && qa > 1e-12 {
                let t = (-qb - h.sqrt()) / qa;
                let y = baoa + t * bard;
                if y > 0.0 && y < baba && t > NEAR {
                    let p = o + d * t;
                    let axis_point = a + ba * (y / baba);
                    return Some((t, (p - axis_point) / radius));
                }
            }
            // The end caps are spheres.
            let ends = [
                intersect(&Shape::Sphere { center: a, radius }, o, d),
                intersect(&Shape::Sphere { center: b, radius }, o, d),
            ];
            nearest(ends[0], ends[1])
        }
        Shape::Cylinder { a, b, radius } => {
            let ba = b - a;
            let oc = o - a;
            let baba = ba.dot(ba);
            let bard = ba.dot(d);
            let baoc = ba.dot(oc);
            let k2 = baba - bard * bard;
            let k1 = baba * oc.dot(d) - baoc * bard;
            let k0 = baba * oc.dot(oc) - baoc * baoc - radius * radius * baba;
            let mut best = None;
            if k2.abs() > 1e-12 {
                let h = k1 * k1 - k2 * k0;
                if h >= 0.0 {
                    let t = (-k1 - h.sqrt()) / k2;
                    let y = baoc + t * bard;
                    if y > 0.0 && y < baba && t > NEAR {
                        let p = o + d * t;
                        let axis_point = a + ba * (y / baba);
                        best = Some((t, (p - axis_point) / radius));
                    }
                }
            }
            let axis = ba / baba.sqrt();
            let caps = [
                disc_hit(a, -axis, radius, o, d, true),
                disc_hit(b, axis, radius, o, d, true),
            ];
            nearest(best, nearest(caps[0], caps[1]))
        }
        Shape::Disc {
            center,
            normal,
            radius,
        } => disc_hit(center, normal, radius, o, d, false),
    }
}

/// Hit on a disc; `one_sided` keeps only hits on the face `normal` points out of.
fn disc_hit(
    center: Vec3,
    normal: Vec3,
    radius: f32,
    o: Vec3,
    d: Vec3,
    one_sided: bool,
) -> Option<(f32, Vec3)> {
    let dn = d.dot(normal);
    if dn.abs() < 1e-12 || (one_sided && dn > 0.0) {
        return None;
    }
    let t = (center - o).dot(normal) / dn;
    if t <= NEAR {
        return None;
    }
    let q = o + d * t - center;
    if q.dot(q) > radius * radius {
        return None;
    }
    Some((t, if dn < 0.0 { normal } else { -normal }))
}

fn nearest(a: Option<(f32, Vec3)>, b: Option<(f32, Vec3)>) -> Option<(f32, Vec3)> {
    match (a, b) {
        (Some(x), Some(y)) => Some(if y.0 < x.0 { y } else { x }),
        (x, None) => x,
        (None, y) => y,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn top_down() -> Camera {
        Camera::new(Vec3::new(0.0, 0.0, 1.0), -Vec3::Z, Vec3::Y, 45.0)
    }

    fn pixel(frame: &[u8], px: usize, py: usize) -> [u8; 3] {
        let i = (py * FRAME_SIDE + px) * 3;
        [frame[i], frame[i + 1], frame[i + 2]]
    }

    const RED: [f32; 3] = [1.0, 0.0, 0.0];
    const GREEN: [f32; 3] = [0.0, 1.0, 0.0];
    const GREY: [f32; 3] = [0.5, 0.5, 0.5];

    #[test]
    fn projection_and_rays_agree() {
        let cam = Camera::look_at(Vec3::new(0.3, -1.0, 0.8), Vec3::ZERO, Vec3::Z, 60.0);
        for (px, py) in [(0, 0), (10, 50), (32, 32), (63, 63)] {
            let p = cam.eye + cam.ray(px, py) * 2.0;
            let (x, y) = cam.project(p).unwrap();
            assert!((x - (px as f32 + 0.5)).abs() < 1e-3, "{x} vs {px}");
            assert!((y - (py as f32 + 0.5)).abs() < 1e-3, "{y} vs {py}");
        }
        assert!(cam.project(cam.eye - cam.forward).is_none());
    }

    #[test]
    fn image_axes_follow_the_camera() {
        // Right of the image is +x, top is +y for a top-down camera with up = +y.
        let cam = top_down();
        let (x, y) = cam.project(Vec3::new(0.2, 0.0, 0.0)).unwrap();
        assert!(x > 32.0 && (y - 32.0).abs() < 1e-4);
        let (x, y) = cam.project(Vec3::new(0.0, 0.2, 0.0)).unwrap();
        assert!(y < 32.0 && (x - 32.0).abs() < 1e-4);
    }

    #[test]
    fn every_shape_is_hit_where_it_projects_and_nearer_wins() {
        let floor = Floor {
            z: 0.0,
            half_extent: None,
            pattern: Pattern::Checker {
                cell: 10.0,
                a: GREY,
                b: GREY,
            },
        };
        let scene = Scene::new(
            top_down(),
            Light::new(Vec3::Z, 1.0),
            [0.0; 3],
            Some(floor),
            &[],
        );
        let shapes = [
            Shape::Sphere {
                center: Vec3::new(0.0, 0.0, 0.1),
                radius: 0.05,
            },
            Shape::Cuboid {
                center: Vec3::new(0.0, 0.0, 0.05),
                half: Vec3::splat(0.05),
                axes: Mat3::from_rotation_z(0.3),
            },
            Shape::Capsule {
                a: Vec3::new(-0.1, 0.0, 0.05),
                b: Vec3::new(0.1, 0.0, 0.05),
                radius: 0.02,
            },
            Shape::Cylinder {
                a: Vec3::new(0.0, 0.0, 0.0),
                b: Vec3::new(0.0, 0.0, 0.1),
                radius: 0.05,
            },
            Shape::Disc {
                center: Vec3::new(0.0, 0.0, 0.01),
                normal: Vec3::Z,
                radius: 0.05,
            },
        ];
        let mut frame = vec![0u8; FRAME_BYTES];
        for shape in shapes {
            scene.render(&[Prim::new(shape, RED)], &mut frame).unwrap();
            // Full ambient: the centre shows the flat colour, a corner the floor.
            assert_eq!(pixel(&frame, 32, 32), [255, 0, 0], "{shape:?}");
            assert_eq!(pixel(&frame, 2, 2), [128, 128, 128], "{shape:?}");
        }
        // A higher green sphere hides a lower red one, whatever the order.
        let low = Prim::new(
            Shape::Sphere {
                center: Vec3::new(0.0, 0.0, 0.05),
                radius: 0.05,
            },
            RED,
        );
        let high = Prim::new(
            Shape::Sphere {
                center: Vec3::new(0.0, 0.0, 0.3),
                radius: 0.02,
            },
            GREEN,
        );
        for prims in [[low, high], [high, low]] {
            scene.render(&prims, &mut frame).unwrap();
            assert_eq!(pixel(&frame, 32, 32), [0, 255, 0]);
        }
    }

    #[test]
    fn sphere_outline_matches_its_analytic_projection() {
        // A sphere straight below a top-down camera projects to a disc of radius
        // f·r/√(D² − r²) pixels; count the pixels.
        let scene = Scene::new(top_down(), Light::new(Vec3::Z, 1.0), [0.0; 3], None, &[]);
        let r = 0.1f32;
        let prim = Prim::new(
            Shape::Sphere {
                center: Vec3::ZERO,
                radius: r,
            },
            RED,
        );
        let mut frame = vec![0u8; FRAME_BYTES];
        scene.render(&[prim], &mut frame).unwrap();
        let count = frame.chunks(3).filter(|p| p[0] == 255).count() as f32;
        let rho = scene.camera().focal * r / (1.0 - r * r).sqrt();
        let expected = std::f32::consts::PI * rho * rho;
        assert!(
            (count - expected).abs() < 0.03 * expected,
            "{count} vs {expected}"
        );
    }

    #[test]
    fn diffuse_shading_darkens_surfaces_facing_away() {
        let scene = Scene::new(top_down(), Light::new(Vec3::X, 0.2), [0.0; 3], None, &[]);
        let prim = Prim::new(
            Shape::Sphere {
                center: Vec3::ZERO,
                radius: 0.2,
            },
            [1.0, 1.0, 1.0],
        );
        let mut frame = vec![0u8; FRAME_BYTES];
        scene.render(&[prim], &mut frame).unwrap();
        let lit = pixel(&frame, 44, 32)[0];
        let centre = pixel(&frame, 32, 32)[0];
        let dark = pixel(&frame, 20, 32)[0];
        assert!(lit > centre && centre >= dark, "{lit} {centre} {dark}");
        assert_eq!(dark, (0.2f32 * 255.0).round() as u8);
        // A flat primitive ignores the light.
        scene
            .render(&[Prim::flat(prim.shape, [1.0, 1.0, 1.0])], &mut frame)
            .unwrap();
        assert_eq!(pixel(&frame, 20, 32), [255, 255, 255]);
    }

    #[test]
    fn grid_floor_draws_lines_and_stops_at_its_extent() {
        let floor = Floor {
            z: 0.0,
            half_extent: Some(0.2),
            pattern: Pattern::Grid {
                cell: 0.1,
                line: 0.02,
                base: GREY,
                lines: [1.0, 1.0, 1.0],
            },
        };
        let scene = Scene::new(top_down(), Light::new(Vec3::Z, 1.0), RED, Some(floor), &[]);
        let mut frame = vec![0u8; FRAME_BYTES];
        scene.render(&[], &mut frame).unwrap();
        // Outside ±0.2 (the frame spans ±0.414) is sky.
        assert_eq!(pixel(&frame, 1, 1), [255, 0, 0]);
        // Near the world origin is a line crossing, between lines the base.
        assert_eq!(pixel(&frame, 32, 32), [255, 255, 255]);
        let between = scene.camera().project(Vec3::new(0.05, 0.05, 0.0)).unwrap();
        assert_eq!(
            pixel(&frame, between.0 as usize, between.1 as usize),
            [128, 128, 128]
        );
    }

    #[test]
    fn rendering_is_repeatable_and_checks_the_buffer() {
        let cam = Camera::look_at(Vec3::new(0.0, -0.65, 0.75), Vec3::ZERO, Vec3::Z, 32.0);
        let scene = Scene::new(
            cam,
            Light::new(Vec3::new(0.3, -0.5, 1.0), 0.3),
            [0.1; 3],
            None,
            &[],
        );
        let prims = [Prim::new(
            Shape::Cuboid {
                center: Vec3::new(0.01, 0.02, 0.0),
                half: Vec3::new(0.04, 0.04, 0.06),
                axes: Mat3::from_rotation_z(0.7),
            },
            RED,
        )];
        let mut a = vec![0u8; FRAME_BYTES];
        let mut b = vec![7u8; FRAME_BYTES];
        scene.render(&prims, &mut a).unwrap();
        scene.render(&prims, &mut b).unwrap();
        assert_eq!(a, b);
        assert!(matches!(
            scene.render(&prims, &mut [0u8; 10]),
            Err(EnvError::FrameSize { .. })
        ));
    }
}
