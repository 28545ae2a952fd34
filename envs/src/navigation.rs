//! LS³ Navigation: a point mass in a 180 × 150 world that must reach a goal
//! without entering a box obstacle (`envs.md`, "Navigation").
//!
//! Rendering: the reference draws a red disc (radius 10) at the state and a
//! blue rectangle over it on a black 180 × 150 canvas, then downsizes to 64 × 64
//! with anti-aliasing. We compute exactly that *area* (box-filter) resize of the
//! canvas, but only where the canvas is not black: the rectangle's share is
//! fixed and precomputed, and each frame adds the disc's ≈ 21 × 21 canvas
//! pixels to the handful of output pixels they cover. `reference_render`
//! (tests only) does it the slow way, full canvas then full resize.

use crate::rng::Rng;
use crate::{
    BoxSpace, Env, EnvError, EnvSpec, FRAME_BYTES, FRAME_SIDE, ScriptedPolicy, Step, StepInfo,
};

/// Canvas width (world x extent).
pub const WORLD_W: usize = 180;
/// Canvas height (world y extent).
pub const WORLD_H: usize = 150;
/// Episode length.
pub const HORIZON: usize = 100;
/// Per-axis action bound.
pub const MAX_ACTION: f32 = 3.0;
/// Standard deviation of the additive transition noise.
pub const NOISE_STD: f64 = 0.125;
/// Fixed start (before its N(0, I) jitter).
pub const START: [f64; 2] = [30.0, 75.0];
/// Goal centre and radius.
pub const GOAL: [f64; 2] = [150.0, 75.0];
pub const GOAL_RADIUS: f64 = 3.0;
/// Obstacle: the open box `x0 < x < x1, y0 < y < y1`.
pub const OBSTACLE: [f64; 4] = [75.0, 55.0, 100.0, 95.0];
/// Radius of the drawn agent disc, canvas pixels.
pub const DISC_RADIUS: f64 = 10.0;

const RED: usize = 0;
const BLUE: usize = 2;

/// Options of the Navigation task.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct NavigationConfig {
    /// Start uniformly anywhere outside the obstacle instead of near (30, 75).
    pub random_start: bool,
}

/// Whether a point is inside the (open) obstacle box.
pub fn in_obstacle(x: f64, y: f64) -> bool {
    x > OBSTACLE[0] && x < OBSTACLE[2] && y > OBSTACLE[1] && y < OBSTACLE[3]
}

/// Whether a point is inside the goal set.
pub fn in_goal(x: f64, y: f64) -> bool {
    let (dx, dy) = (x - GOAL[0], y - GOAL[1]);
    (dx * dx + dy * dy).sqrt() < GOAL_RADIUS
}

/// The Navigation environment.
#[derive(Debug, Clone)]
pub struct Navigation {
    spec: EnvSpec,
    space: BoxSpace,
    config: NavigationConfig,
    rng: Rng,
    state: [f64; 2],
    t: usize,
    was_reset: bool,
    resize: AreaResize,
    /// The rectangle's share of each output pixel, per channel, before rounding.
    base: Box<[f32; FRAME_BYTES]>,
    /// `base` rounded to bytes: most of every frame.
    base_u8: Box<[u8; FRAME_BYTES]>,
}

impl Navigation {
    pub fn new(config: NavigationConfig) -> Self {
        let resize = AreaResize::new();
        let mut base = Box::new([0.0f32; FRAME_BYTES]);
        for cy in 55..95 {
            for cx in 75..100 {
                resize.splat(&mut base[..], cx, cy, BLUE, 255.0);
            }
        }
        let mut base_u8 = Box::new([0u8; FRAME_BYTES]);
        for (o, &v) in base_u8.iter_mut().zip(base.iter()) {
            *o = quantize(v);
        }
        Self {
            spec: EnvSpec {
                name: "navigation",
                horizon: HORIZON,
                state_dim: 2,
                obs_channels: 3,
            },
            space: BoxSpace::symmetric(2, MAX_ACTION),
            config,
            rng: Rng::new(0),
            state: START,
            t: 0,
            was_reset: false,
            resize,
            base,
            base_u8,
        }
    }
}

fn check_frame(out: &[u8]) -> Result<(), EnvError> {
    if out.len() != FRAME_BYTES {
        return Err(EnvError::FrameSize {
            expected: FRAME_BYTES,
            found: out.len(),
        });
    }
    Ok(())
}

impl Navigation {
    /// Output pixels the disc at `(x, y)` can touch: `(x0, y0, width, height)`.
    fn disc_window(&self, x: f64, y: f64) -> Option<(usize, usize, usize, usize)> {
        let (x0, x1, y0, y1) = disc_bounds(x, y);
        if x0 >= x1 || y0 >= y1 {
            return None;
        }
        let (ox0, oy0) = (
            self.resize.col[x0].0 as usize,
            self.resize.row[y0].0 as usize,
        );
        let (ox1, oy1) = (
            self.resize.col[x1 - 1].2 as usize,
            self.resize.row[y1 - 1].2 as usize,
        );
        Some((ox0, oy0, ox1 - ox0 + 1, oy1 - oy0 + 1))
    }

    /// Writes the red channel of the disc's window: background plus the
    /// disc's area share, rounded. Everything outside the window is untouched.
    fn draw_disc(&self, out: &mut [u8]) {
        let [x, y] = self.state;
        let Some((ox0, oy0, ww, wh)) = self.disc_window(x, y) else {
            return;
        };
        let (x0, x1, y0, y1) = disc_bounds(x, y);
        let mut red = [0.0f32; 16 * 16];
        debug_assert!(ww <= 16 && wh <= 16);
        for cy in y0..y1 {
            let (ry0, wy0, ry1, wy1) = self.resize.row[cy];
            for cx in x0..x1 {
                if !disc_pixel(cx, cy, x, y) || rect_pixel(cx, cy) {
                    continue;
                }
                let (rx0, wx0, rx1, wx1) = self.resize.col[cx];
                let (ix0, ix1) = (rx0 as usize - ox0, rx1 as usize - ox0);
                let (iy0, iy1) = (ry0 as usize - oy0, ry1 as usize - oy0);
                red[iy0 * 16 + ix0] += 255.0 * wy0 * wx0;
                red[iy0 * 16 + ix1] += 255.0 * wy0 * wx1;
                red[iy1 * 16 + ix0] += 255.0 * wy1 * wx0;
                red[iy1 * 16 + ix1] += 255.0 * wy1 * wx1;
            }
        }
        for wy in 0..wh {
            for wx in 0..ww {
                let p = ((oy0 + wy) * FRAME_SIDE + ox0 + wx) * 3 + RED;
                out[p] = quantize(self.base[p] + red[wy * 16 + wx]);
            }
        }
    }
}

/// Whether canvas pixel `(cx, cy)` belongs to the drawn rectangle (drawn last, so it wins).
fn rect_pixel(cx: usize, cy: usize) -> bool {
    (75..100).contains(&cx) && (55..95).contains(&cy)
}

/// Whether canvas pixel `(cx, cy)` (centre at +0.5) is inside the disc at `(x, y)`.
fn disc_pixel(cx: usize, cy: usize, x: f64, y: f64) -> bool {
    let dx = cx as f64 + 0.5 - x;
    let dy = cy as f64 + 0.5 - y;
    dx * dx + dy * dy <= DISC_RADIUS * DISC_RADIUS
}

fn quantize(v: f32) -> u8 {
    v.round().clamp(0.0, 255.0) as u8
}

/// Canvas pixels the disc at `(x, y)` may cover: `(x0..x1, y0..y1)`.
fn disc_bounds(x: f64, y: f64) -> (usize, usize, usize, usize) {
    let lo = |c: f64| (c - DISC_RADIUS - 1.0).floor().max(0.0) as usize;
    let hi = |c: f64, n: usize| ((c + DISC_RADIUS + 1.0).ceil().max(0.0) as usize).min(n);
    (
        lo(x).min(WORLD_W),
        hi(x, WORLD_W),
        lo(y).min(WORLD_H),
        hi(y, WORLD_H),
    )
}

impl Env for Navigation {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn action_space(&self) -> &BoxSpace {
        &self.space
    }

    fn reset(&mut self, seed: u64) {
        self.rng = Rng::new(seed);
        self.state = if self.config.random_start {
            loop {
                let x = self.rng.uniform_range(0.0, WORLD_W as f64);
                let y = self.rng.uniform_range(0.0, WORLD_H as f64);
                if !in_obstacle(x, y) {
                    break [x, y];
                }
            }
        } else {
            [START[0] + self.rng.normal(), START[1] + self.rng.normal()]
        };
        self.t = 0;
        self.was_reset = true;
    }

    fn step(&mut self, action: &[f32]) -> Result<Step, EnvError> {
        if !self.was_reset {
            return Err(EnvError::NotReset);
        }
        let mut a = [0.0f32; 2];
        self.space.clip_into(action, &mut a)?;
        let [x, y] = self.state;
        if !in_obstacle(x, y) {
            let nx = x + f64::from(a[0]) + NOISE_STD * self.rng.normal();
            let ny = y + f64::from(a[1]) + NOISE_STD * self.rng.normal();
            self.state = [nx.clamp(0.0, WORLD_W as f64), ny.clamp(0.0, WORLD_H as f64)];
        }
        self.t += 1;
        let [x, y] = self.state;
        let success = in_goal(x, y);
        let violated = in_obstacle(x, y);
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
        check_frame(out)?;
        out.copy_from_slice(&self.base_u8[..]);
        self.draw_disc(out);
        Ok(())
    }

    fn render_over(&self, out: &mut [u8], previous: &[f64]) -> Result<(), EnvError> {
        check_frame(out)?;
        if previous.len() != 2 || previous.iter().any(|v| !v.is_finite()) {
            return self.render_into(out);
        }
        // Only the red channel inside the old disc's window differs from the
        // background: put it back, then draw the disc where it is now.
        if let Some((ox0, oy0, ww, wh)) = self.disc_window(previous[0], previous[1]) {
            for wy in 0..wh {
                for wx in 0..ww {
                    let p = ((oy0 + wy) * FRAME_SIDE + ox0 + wx) * 3 + RED;
                    out[p] = self.base_u8[p];
                }
            }
        }
        self.draw_disc(out);
        Ok(())
    }

    fn state(&self) -> &[f64] {
        &self.state
    }

    fn set_state(&mut self, state: &[f64]) -> Result<(), EnvError> {
        crate::check_state(state, 2)?;
        self.state = [state[0], state[1]];
        self.was_reset = true;
        Ok(())
    }

    fn elapsed(&self) -> usize {
        self.t
    }
}

/// Box-filter weights from canvas columns / rows to output pixels. A canvas
/// pixel is narrower than an output pixel (scale 2.81 and 2.34), so it overlaps
/// at most two output pixels per axis: `(first, weight, second, weight)`, with
/// weights = overlap / output pixel size. A pixel inside one output pixel has
/// `second == first` and weight 0 for it.
#[derive(Debug, Clone)]
struct AreaResize {
    col: Vec<(u16, f32, u16, f32)>,
    row: Vec<(u16, f32, u16, f32)>,
}

impl AreaResize {
    fn new() -> Self {
        Self {
            col: Self::axis(WORLD_W, FRAME_SIDE),
            row: Self::axis(WORLD_H, FRAME_SIDE),
        }
    }

    fn axis(src: usize, dst: usize) -> Vec<(u16, f32, u16, f32)> {
        let scale = src as f64 / dst as f64;
        (0..src)
            .map(|i| {
                let (a, b) = (i as f64, i as f64 + 1.0);
                let first = (a / scale).floor() as usize;
                let boundary = (first + 1) as f64 * scale;
                if b <= boundary || first + 1 >= dst {
                    (first as u16, (1.0 / scale) as f32, first as u16, 0.0)
                } else {
                    let w0 = (boundary - a) / scale;
                    let w1 = (b - boundary) / scale;
                    (first as u16, w0 as f32, (first + 1) as u16, w1 as f32)
                }
            })
            .collect()
    }

    /// Adds canvas pixel `(cx, cy)` of intensity `value` in `channel` to `acc`.
    fn splat(&self, acc: &mut [f32], cx: usize, cy: usize, channel: usize, value: f32) {
        let (x0, wx0, x1, wx1) = self.col[cx];
        let (y0, wy0, y1, wy1) = self.row[cy];
        for (oy, wy) in [(y0, wy0), (y1, wy1)] {
            for (ox, wx) in [(x0, wx0), (x1, wx1)] {
                acc[(oy as usize * FRAME_SIDE + ox as usize) * 3 + channel] += value * wy * wx;
            }
        }
    }
}

/// The suboptimal demonstrator: a random first action, then waypoints
/// (30, 15) while t < 20, (150, 15) while t < 60, then the goal; proportional
/// control clipped to ±3 plus N(0, 1.2²) noise (or [`Self::with_noise`]'s),
/// clipped.
#[derive(Debug, Clone)]
pub struct NavigationTeacher {
    rng: Rng,
    noise: f64,
}

/// Noise of both Navigation data collectors.
pub const TEACHER_NOISE: f64 = 1.2;

impl NavigationTeacher {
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

impl Default for NavigationTeacher {
    fn default() -> Self {
        Self::new()
    }
}

fn clip_action(v: f64) -> f32 {
    v.clamp(-f64::from(MAX_ACTION), f64::from(MAX_ACTION)) as f32
}

impl ScriptedPolicy for NavigationTeacher {
    fn reset(&mut self, seed: u64) {
        self.rng = Rng::new(seed);
    }

    fn act(&mut self, state: &[f64], t: usize, action: &mut [f32]) {
        if t == 0 {
            let m = f64::from(MAX_ACTION);
            action[0] = self.rng.uniform_range(-m, m) as f32;
            action[1] = self.rng.uniform_range(-m, m) as f32;
            return;
        }
        let waypoint = if t < 20 {
            [30.0, 15.0]
        } else if t < 60 {
            [150.0, 15.0]
        } else {
            GOAL
        };
        for i in 0..2 {
            let p = clip_action(waypoint[i] - state[i]);
            action[i] = clip_action(f64::from(p) + self.noise * self.rng.normal());
        }
    }
}

/// The constraint-data collector: (with the env's random start) a constant
/// random direction d ∈ U[−3, 3]² while t < 15, then 1.5 × the unit vector
/// toward the obstacle centre (88, 75); N(0, 1.2²) noise, clipped.
#[derive(Debug, Clone)]
pub struct NavigationConstraintTeacher {
    rng: Rng,
    direction: [f64; 2],
}

impl NavigationConstraintTeacher {
    pub fn new() -> Self {
        Self {
            rng: Rng::new(0),
            direction: [0.0; 2],
        }
    }
}

impl Default for NavigationConstraintTeacher {
    fn default() -> Self {
        Self::new()
    }
}

/// Where the constraint collector heads after its random phase.
pub const CONSTRAINT_TARGET: [f64; 2] = [88.0, 75.0];

impl ScriptedPolicy for NavigationConstraintTeacher {
    fn reset(&mut self, seed: u64) {
        self.rng = Rng::new(seed);
        let m = f64::from(MAX_ACTION);
        self.direction = [self.rng.uniform_range(-m, m), self.rng.uniform_range(-m, m)];
    }

    fn act(&mut self, state: &[f64], t: usize, action: &mut [f32]) {
        let mean = if t < 15 {
            self.direction
        } else {
            let (dx, dy) = (
                CONSTRAINT_TARGET[0] - state[0],
                CONSTRAINT_TARGET[1] - state[1],
            );
            let n = (dx * dx + dy * dy).sqrt().max(1e-9);
            [1.5 * dx / n, 1.5 * dy / n]
        };
        for i in 0..2 {
            action[i] = clip_action(mean[i] + TEACHER_NOISE * self.rng.normal());
        }
    }
}

/// Draws the frame the slow, obvious way: paint the full 180 × 150 canvas, then
/// box-filter every output pixel. The fast path must agree with it to ±1.
pub fn reference_render(state: [f64; 2], out: &mut [u8]) {
    let mut canvas = vec![[0u8; 3]; WORLD_W * WORLD_H];
    for cy in 0..WORLD_H {
        for cx in 0..WORLD_W {
            if disc_pixel(cx, cy, state[0], state[1]) {
                canvas[cy * WORLD_W + cx] = [255, 0, 0];
            }
            if rect_pixel(cx, cy) {
                canvas[cy * WORLD_W + cx] = [0, 0, 255];
            }
        }
    }
    let (sx, sy) = (
        WORLD_W as f64 / FRAME_SIDE as f64,
        WORLD_H as f64 / FRAME_SIDE as f64,
    );
    for oy in 0..FRAME_SIDE {
        for ox in 0..FRAME_SIDE {
            let (ax, bx) = (ox as f64 * sx, (ox + 1) as f64 * sx);
            let (ay, by) = (oy as f64 * sy, (oy + 1) as f64 * sy);
            let mut acc = [0.0f64; 3];
            for cy in ay.floor() as usize..(by.ceil() as usize).min(WORLD_H) {
                let wy = (by.min(cy as f64 + 1.0) - ay.max(cy as f64)).max(0.0);
                for cx in ax.floor() as usize..(bx.ceil() as usize).min(WORLD_W) {
                    let wx = (bx.min(cx as f64 + 1.0) - ax.max(cx as f64)).max(0.0);
                    for (c, a) in acc.iter_mut().enumerate() {
                        *a += f64::from(canvas[cy * WORLD_W + cx][c]) * wx * wy;
                    }
                }
            }
            for c in 0..3 {
                out[(oy * FRAME_SIDE + ox) * 3 + c] = (acc[c] / (sx * sy)).round() as u8;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{self, GoldenActions};

    fn env() -> Navigation {
        let mut e = Navigation::new(NavigationConfig::default());
        e.reset(42);
        e
    }

    #[test]
    fn fast_render_matches_full_canvas_resize() {
        let mut e = env();
        let mut fast = vec![0u8; FRAME_BYTES];
        let mut slow = vec![0u8; FRAME_BYTES];
        let mut rng = Rng::new(9);
        let mut states: Vec<[f64; 2]> = vec![
            [0.0, 0.0],
            [180.0, 150.0],
            [87.5, 75.0],
            [70.0, 50.0],
            [150.0, 75.0],
        ];
        states.extend((0..200).map(|_| {
            [
                rng.uniform_range(-5.0, 185.0),
                rng.uniform_range(-5.0, 155.0),
            ]
        }));
        for s in states {
            e.set_state(&s).unwrap();
            e.render_into(&mut fast).unwrap();
            reference_render(s, &mut slow);
            for (i, (&a, &b)) in fast.iter().zip(&slow).enumerate() {
                assert!(
                    a.abs_diff(b) <= 1,
                    "state {s:?} byte {i}: fast {a} slow {b}"
                );
            }
        }
    }

    #[test]
    fn drawing_over_a_previous_frame_equals_a_full_render() {
        let mut e = env();
        let mut rng = Rng::new(11);
        let mut over = vec![0u8; FRAME_BYTES];
        let mut full = vec![0u8; FRAME_BYTES];
        let mut prev = [30.0, 75.0];
        e.set_state(&prev).unwrap();
        e.render_into(&mut over).unwrap();
        for i in 0..500 {
            // Small steps, jumps, and positions at and beyond the border.
            let s = if i % 7 == 0 {
                [
                    rng.uniform_range(-15.0, 195.0),
                    rng.uniform_range(-15.0, 165.0),
                ]
            } else {
                [
                    prev[0] + rng.uniform_range(-3.0, 3.0),
                    prev[1] + rng.uniform_range(-3.0, 3.0),
                ]
            };
            e.set_state(&s).unwrap();
            e.render_over(&mut over, &prev).unwrap();
            e.render_into(&mut full).unwrap();
            assert_eq!(over, full, "from {prev:?} to {s:?}");
            prev = s;
        }
    }

    #[test]
    fn frame_shows_agent_and_obstacle_in_their_colours() {
        let mut e = env();
        e.set_state(&[30.0, 75.0]).unwrap();
        let mut f = vec![0u8; FRAME_BYTES];
        e.render_into(&mut f).unwrap();
        let px = |x: f64, y: f64| {
            let (ox, oy) = ((x / 180.0 * 64.0) as usize, (y / 150.0 * 64.0) as usize);
            let p = (oy * 64 + ox) * 3;
            [f[p], f[p + 1], f[p + 2]]
        };
        assert_eq!(px(30.0, 75.0), [255, 0, 0]);
        assert_eq!(px(87.0, 75.0), [0, 0, 255]);
        assert_eq!(px(150.0, 20.0), [0, 0, 0]);
    }

    #[test]
    fn reward_is_computed_on_the_post_step_state() {
        let mut e = env();
        e.set_state(&[147.5, 75.0]).unwrap();
        let s = e.step(&[3.0, 0.0]).unwrap();
        // Post-step x ≈ 150.5 is inside the goal; the pre-step state was not.
        assert!(s.info.task_success && s.terminated);
        assert_eq!(s.reward, 0.0);
        e.set_state(&[150.0, 75.0]).unwrap();
        let s = e.step(&[-3.0, 0.0]).unwrap();
        assert_eq!(s.reward, -1.0, "pre-step state in goal must not count");
    }

    #[test]
    fn state_freezes_after_entering_the_obstacle() {
        let mut e = env();
        e.set_state(&[73.0, 75.0]).unwrap();
        let s = e.step(&[3.0, 0.0]).unwrap();
        assert!(s.info.constraint_violated);
        assert_eq!(s.cost, 1.0);
        let frozen = e.state().to_vec();
        for _ in 0..10 {
            let s = e.step(&[-3.0, 3.0]).unwrap();
            assert!(s.info.constraint_violated && !s.terminated);
            assert_eq!(e.state(), &frozen[..]);
        }
    }

    #[test]
    fn actions_are_clipped_and_non_finite_actions_rejected() {
        let mut e = env();
        e.set_state(&[30.0, 75.0]).unwrap();
        e.step(&[100.0, -100.0]).unwrap();
        let [x, y] = [e.state()[0], e.state()[1]];
        assert!(
            (x - 33.0).abs() < 1.0 && (y - 72.0).abs() < 1.0,
            "moved to {x}, {y}"
        );
        let before = e.state().to_vec();
        let t = e.elapsed();
        assert!(matches!(
            e.step(&[f32::NAN, 0.0]),
            Err(EnvError::NonFiniteAction { index: 0, .. })
        ));
        assert!(matches!(
            e.step(&[0.0, f32::INFINITY]),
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
            "rejected actions must not move the state"
        );
        assert_eq!(e.elapsed(), t);
    }

    #[test]
    fn stays_inside_the_world() {
        let mut e = env();
        e.set_state(&[1.0, 1.0]).unwrap();
        for _ in 0..10 {
            e.step(&[-3.0, -3.0]).unwrap();
        }
        assert!(e.state().iter().all(|&v| v >= 0.0));
    }

    #[test]
    fn episode_truncates_at_the_horizon() {
        let mut e = env();
        let mut last = Step::default();
        for _ in 0..HORIZON {
            assert!(!last.truncated);
            last = e.step(&[0.0, 0.0]).unwrap();
        }
        assert!(last.truncated && !last.terminated);
    }

    fn rollout_hash(config: NavigationConfig, seed: u64) -> (u64, u64) {
        let mut actions = GoldenActions::new(seed, 4.0);
        testing::rollout_hash(&mut Navigation::new(config), seed, HORIZON, &mut actions)
    }

    #[test]
    fn golden_hashes_pin_states_and_pixels() {
        let fixed = rollout_hash(NavigationConfig::default(), 1234);
        let random = rollout_hash(NavigationConfig { random_start: true }, 1234);
        assert_eq!(fixed, rollout_hash(NavigationConfig::default(), 1234));
        assert_ne!(fixed, rollout_hash(NavigationConfig::default(), 1235));
        // Update only for a deliberate change of dynamics, noise or drawing.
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

    const GOLDEN_FIXED_STATE: u64 = 0x6ead_e11c_abfa_dc10;
    const GOLDEN_FIXED_PIXELS: u64 = 0x2ffc_c92f_ae6c_5310;
    const GOLDEN_RANDOM_STATE: u64 = 0x8231_f4ce_b346_e337;
    const GOLDEN_RANDOM_PIXELS: u64 = 0xce2d_53eb_7e09_95c7;

    fn run_policy(
        policy: &mut dyn ScriptedPolicy,
        config: NavigationConfig,
        episodes: u64,
    ) -> (usize, usize) {
        testing::run_policy(&mut Navigation::new(config), policy, episodes)
    }

    #[test]
    fn teacher_demos_mostly_reach_the_goal_safely() {
        let (ok, bad) = run_policy(
            &mut NavigationTeacher::new(),
            NavigationConfig::default(),
            50,
        );
        assert!(ok >= 40, "teacher reached the goal in {ok}/50 episodes");
        assert_eq!(bad, 0, "teacher violated in {bad}/50 episodes");
    }

    #[test]
    fn constraint_collector_mostly_violates() {
        let (_, bad) = run_policy(
            &mut NavigationConstraintTeacher::new(),
            NavigationConfig { random_start: true },
            50,
        );
        assert!(
            bad >= 35,
            "constraint collector violated in {bad}/50 episodes"
        );
    }
}
