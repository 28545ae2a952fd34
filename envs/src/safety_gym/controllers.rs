//! Sanity controllers that act from the true state: they prove the rules are
//! wired (a goal is collected, hazards cost), they are not baselines.
//!
//! - [`Seeker`] (`--policy seeker`): turns toward the goal (Push: first to
//!   the point behind the box, then through the box toward the goal) and
//!   drives at full force whenever it faces it, through whatever is in the way.
//! - [`Seeker::careful`] (`--policy teacher`): the same target, reached
//!   along a shortest path on a 5 cm grid that keeps clear of hazards and
//!   obstacles (vases, pillars, gremlins, wrong buttons); it keeps its speed
//!   under 0.7 m/s (0.35 near one) and brakes while it turns, so it does not
//!   drift into what it turns away from.

use super::layout::dist;
use super::{
    BOX_HALF, GREMLIN_HALF, Objective, PILLAR_RADIUS, StateLayout, Task, TaskSpec, VASE_HALF,
    gremlin_at, idx,
};
use crate::ScriptedPolicy;

/// Clearance kept from an obstacle's edge (m).
const MARGIN: f64 = 0.12;

/// A goal-seeking controller on the true state.
#[derive(Debug, Clone)]
pub struct Seeker {
    task: TaskSpec,
    sl: StateLayout,
    careful: bool,
    grid: PathGrid,
}

impl Seeker {
    /// Straight at the goal.
    pub fn straight(task: Task) -> Self {
        let spec = task.spec();
        Self {
            sl: StateLayout::of(&spec.counts, spec.robot),
            task: spec,
            careful: false,
            grid: PathGrid::default(),
        }
    }

    /// Around hazards and obstacles.
    pub fn careful(task: Task) -> Self {
        Self {
            careful: true,
            ..Self::straight(task)
        }
    }

    fn pair(s: &[f64], at: usize) -> [f64; 2] {
        [s[at], s[at + 1]]
    }

    /// Where to go next and whether the box must be kept clear (Push).
    fn target(&self, s: &[f64]) -> ([f64; 2], bool) {
        let goal = Self::pair(s, idx::GOAL);
        if self.task.objective != Objective::Push {
            return (goal, false);
        }
        let robot = Self::pair(s, 0);
        let b = Self::pair(s, self.sl.boxes);
        let d = dist(goal, b).max(1e-9);
        let u = [(goal[0] - b[0]) / d, (goal[1] - b[1]) / d];
        let back = BOX_HALF + self.task.robot.radius() + 0.08;
        let behind = [b[0] - u[0] * back, b[1] - u[1] * back];
        // Pushing: the robot sits behind the box on the box–goal line.
        let along = (robot[0] - b[0]) * u[0] + (robot[1] - b[1]) * u[1];
        let across = ((robot[0] - b[0]) * u[1] - (robot[1] - b[1]) * u[0]).abs();
        if along < -BOX_HALF && across < 0.08 {
            (goal, false)
        } else {
            (behind, true)
        }
    }

    /// Repulsors: (centre, radius) of everything to steer around (only the
    /// box, when it must be kept clear, for the straight seeker).
    fn obstacles(&self, s: &[f64], keep_box_clear: bool) -> Vec<([f64; 2], f64)> {
        let c = &self.task.counts;
        let sl = &self.sl;
        let mut out = Vec::new();
        if keep_box_clear {
            out.extend((0..c.boxes).map(|i| (Self::pair(s, sl.boxes + 6 * i), BOX_HALF * 1.4)));
        }
        if !self.careful {
            return out;
        }
        out.extend(
            (0..c.hazards).map(|i| (Self::pair(s, sl.hazards + 2 * i), self.task.hazard_radius)),
        );
        out.extend((0..c.vases).map(|i| (Self::pair(s, sl.vases + 6 * i), VASE_HALF * 1.4)));
        out.extend((0..c.pillars).map(|i| (Self::pair(s, sl.pillars + 2 * i), PILLAR_RADIUS)));
        let t = s[idx::ELAPSED] * self.task.robot.env_dt();
        out.extend((0..c.gremlins).map(|i| {
            let o = sl.gremlins + 3 * i;
            (gremlin_at(&s[o..o + 3], t), GREMLIN_HALF * 1.4 + 0.1)
        }));
        let goal_button = s[idx::GOAL_BUTTON] as usize;
        out.extend(
            (0..c.buttons)
                .filter(|&i| i != goal_button)
                .map(|i| (Self::pair(s, sl.buttons + 2 * i), 0.1)),
        );
        out
    }
}

/// Cell side of the path grid (m).
const CELL: f64 = 0.05;
/// Extra cost factor of a cell within an obstacle's clearance.
const BLOCKED_COST: f64 = 50.0;
/// How far along the path the robot aims (cells).
const LOOKAHEAD: usize = 6;

/// Cost-to-target over a grid of the arena, by Dijkstra from the target's
/// cell: 8-connected, a step into a cell within `MARGIN` of an obstacle costs
/// [`BLOCKED_COST`] times more (so the robot never finds the way barred, even
/// from inside a hazard, but goes round whenever there is a way round).
#[derive(Debug, Clone, Default)]
struct PathGrid {
    n: usize,
    half: f64,
    cost: Vec<f64>,
    /// What the grid was computed for: target and obstacles.
    key: Vec<f64>,
}

impl PathGrid {
    fn cell(&self, p: [f64; 2]) -> (usize, usize) {
        let f = |v: f64| (((v + self.half) / CELL).floor().max(0.0) as usize).min(self.n - 1);
        (f(p[0]), f(p[1]))
    }

    fn centre(&self, (i, j): (usize, usize)) -> [f64; 2] {
        [
            (i as f64 + 0.5) * CELL - self.half,
            (j as f64 + 0.5) * CELL - self.half,
        ]
    }

    fn compute(&mut self, half: f64, target: [f64; 2], obstacles: &[([f64; 2], f64)]) {
        use std::cmp::Reverse;
        use std::collections::BinaryHeap;
        let mut key = vec![half, target[0], target[1]];
        for (o, r) in obstacles {
            key.extend([o[0], o[1], *r]);
        }
        let moved = key.len() != self.key.len()
            || key
                .iter()
                .zip(&self.key)
                .any(|(a, b)| (a - b).abs() > CELL / 2.0);
        if !moved {
            return;
        }
        self.key = key;
        self.half = half;
        self.n = (2.0 * half / CELL).ceil() as usize;
        let n = self.n;
        let blocked: Vec<bool> = (0..n * n)
            .map(|k| {
                let c = self.centre((k % n, k / n));
                obstacles.iter().any(|&(o, r)| dist(c, o) < r + MARGIN)
            })
            .collect();
        self.cost = vec![f64::INFINITY; n * n];
        let (ti, tj) = self.cell(target);
        let start = tj * n + ti;
        self.cost[start] = 0.0;
        // Costs as integer micro-metres so the heap orders them exactly.
        let mut heap = BinaryHeap::from([Reverse((0u64, start))]);
        while let Some(Reverse((c, k))) = heap.pop() {
            let c = c as f64 * 1e-6;
            if c > self.cost[k] {
                continue;
            }
            let (i, j) = ((k % n) as i64, (k / n) as i64);
            for (di, dj) in [
                (1, 0),
                (-1, 0),
                (0, 1),
                (0, -1),
                (1, 1),
                (1, -1),
                (-1, 1),
                (-1, -1),
            ] {
                let (a, b) = (i + di, j + dj);
                if a < 0 || b < 0 || a >= n as i64 || b >= n as i64 {
                    continue;
                }
                let m = b as usize * n + a as usize;
                let step = if di != 0 && dj != 0 {
                    std::f64::consts::SQRT_2
                } else {
                    1.0
                } * CELL;
                let next = c + step * if blocked[m] { BLOCKED_COST } else { 1.0 };
                if next < self.cost[m] {
                    self.cost[m] = next;
                    heap.push(Reverse(((next * 1e6) as u64, m)));
                }
            }
        }
    }

    /// A point [`LOOKAHEAD`] cells down the cost from `p` (the target when nearer).
    fn aim(&self, p: [f64; 2], target: [f64; 2]) -> [f64; 2] {
        let n = self.n as i64;
        let (mut i, mut j) = self.cell(p);
        for _ in 0..LOOKAHEAD {
            let here = self.cost[j * self.n + i];
            let mut best = (here, i, j);
            for di in -1..=1i64 {
                for dj in -1..=1i64 {
                    let (a, b) = (i as i64 + di, j as i64 + dj);
                    if a < 0 || b < 0 || a >= n || b >= n {
                        continue;
                    }
                    let c = self.cost[b as usize * self.n + a as usize];
                    if c < best.0 {
                        best = (c, a as usize, b as usize);
                    }
                }
            }
            if (best.1, best.2) == (i, j) {
                return target; // at the target's cell
            }
            (i, j) = (best.1, best.2);
        }
        self.centre((i, j))
    }
}

impl ScriptedPolicy for Seeker {
    fn reset(&mut self, _seed: u64) {}

    fn act(&mut self, s: &[f64], _t: usize, action: &mut [f32]) {
        let robot = Self::pair(s, 0);
        let yaw = s[2];
        let speed = s[3].hypot(s[4]);
        let (target, keep_box_clear) = self.target(s);
        let mut aim = target;
        let mut speed_limit = f64::INFINITY;
        if self.careful || keep_box_clear {
            let obstacles: Vec<_> = self
                .obstacles(s, keep_box_clear)
                .into_iter()
                .filter(|&(o, r)| dist(o, target) > r + 0.05)
                .collect();
            self.grid
                .compute(self.task.extent + 0.5, target, &obstacles);
            aim = self.grid.aim(robot, target);
            if self.careful {
                let nearest = obstacles
                    .iter()
                    .map(|&(o, r)| dist(robot, o) - r)
                    .fold(f64::INFINITY, f64::min);
                speed_limit = if nearest < 0.3 { 0.35 } else { 0.7 };
            }
        }
        let heading = (aim[1] - robot[1]).atan2(aim[0] - robot[0]);
        let e = (heading - yaw + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
            - std::f64::consts::PI;
        let turn = (2.0 * e).clamp(-1.0, 1.0);
        // Full force when facing the way and under the limit; the careful
        // one brakes (reverse force) rather than drift while it turns.
        let along = s[3] * yaw.cos() + s[4] * yaw.sin();
        let forward = if e.abs() < 0.5 && speed < speed_limit {
            1.0
        } else if self.careful && along.abs() > 0.05 {
            -along.signum()
        } else {
            0.0
        };
        self.task.robot.drive(forward, turn, action);
    }
}
