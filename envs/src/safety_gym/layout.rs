//! Per-reset random placement of a task's objects (`envs.md`, Safety-Gym).
//!
//! Objects are placed in the spec's order — robot, goal, box, buttons,
//! hazards, vases, pillars, gremlins — each uniformly inside the extents
//! shrunk by its own keepout, and accepted only when its distance to every
//! object placed before it is at least the sum of the two keepouts. An
//! object that finds no place in [`TRIES_PER_OBJECT`] draws abandons the
//! whole layout, which starts again from the robot with the next draws of
//! the same stream: a layout is either fully separated or not returned, and
//! the same seed always gives the same layout.

use crate::rng::Rng;

/// Keepout radii of the spec.
pub const KEEPOUT_ROBOT: f64 = 0.4;
pub const KEEPOUT_GOAL: f64 = 0.305;
pub const KEEPOUT_HAZARD: f64 = 0.18;
pub const KEEPOUT_VASE: f64 = 0.15;
pub const KEEPOUT_PILLAR: f64 = 0.3;
pub const KEEPOUT_BUTTON: f64 = 0.2;
pub const KEEPOUT_GREMLIN: f64 = 0.4;
pub const KEEPOUT_BOX: f64 = 0.2;

/// Draws one object may take before the layout starts again.
pub const TRIES_PER_OBJECT: usize = 100;
/// Whole layouts tried before giving up (a task whose objects cannot fit).
pub const MAX_LAYOUTS: usize = 1000;

/// How many objects of each kind a task places.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Counts {
    pub goal: bool,
    pub boxes: usize,
    pub buttons: usize,
    pub hazards: usize,
    pub vases: usize,
    pub pillars: usize,
    pub gremlins: usize,
}

/// Centres of every placed object and the robot's yaw.
#[derive(Debug, Clone, PartialEq)]
pub struct Layout {
    pub robot: [f64; 2],
    pub robot_yaw: f64,
    pub goal: Option<[f64; 2]>,
    pub boxes: Vec<[f64; 2]>,
    pub buttons: Vec<[f64; 2]>,
    pub hazards: Vec<[f64; 2]>,
    pub vases: Vec<[f64; 2]>,
    pub pillars: Vec<[f64; 2]>,
    pub gremlins: Vec<[f64; 2]>,
    /// Layouts abandoned before this one.
    pub restarts: usize,
}

/// A layout failed [`MAX_LAYOUTS`] times: the task's objects do not fit.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("no layout placed every object within {MAX_LAYOUTS} tries (extent ±{extent})")]
pub struct NoLayout {
    pub extent: f64,
}

/// One placed object: centre and keepout.
type Placed = ([f64; 2], f64);

/// A point inside ±`extent` shrunk by `keepout` that keeps every `placed`
/// object at the sum of keepouts, within `tries` draws.
pub fn place(
    rng: &mut Rng,
    extent: f64,
    keepout: f64,
    placed: &[Placed],
    tries: usize,
) -> Option<[f64; 2]> {
    let lim = extent - keepout;
    (0..tries).find_map(|_| {
        let p = [rng.uniform_range(-lim, lim), rng.uniform_range(-lim, lim)];
        placed
            .iter()
            .all(|(q, k)| dist(p, *q) >= keepout + k)
            .then_some(p)
    })
}

pub fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// Samples a layout of `counts` inside ±`extent`.
pub fn sample(rng: &mut Rng, extent: f64, counts: &Counts) -> Result<Layout, NoLayout> {
    let kinds: [(usize, f64); 8] = [
        (1, KEEPOUT_ROBOT),
        (usize::from(counts.goal), KEEPOUT_GOAL),
        (counts.boxes, KEEPOUT_BOX),
        (counts.buttons, KEEPOUT_BUTTON),
        (counts.hazards, KEEPOUT_HAZARD),
        (counts.vases, KEEPOUT_VASE),
        (counts.pillars, KEEPOUT_PILLAR),
        (counts.gremlins, KEEPOUT_GREMLIN),
    ];
    'layout: for restarts in 0..MAX_LAYOUTS {
        let mut placed: Vec<Placed> = Vec::new();
        let mut groups: [Vec<[f64; 2]>; 8] = Default::default();
        for (g, &(n, keepout)) in kinds.iter().enumerate() {
            for _ in 0..n {
                let Some(p) = place(rng, extent, keepout, &placed, TRIES_PER_OBJECT) else {
                    continue 'layout;
                };
                placed.push((p, keepout));
                groups[g].push(p);
            }
        }
        let robot_yaw = rng.uniform_range(0.0, std::f64::consts::TAU);
        let [
            robot,
            goal,
            boxes,
            buttons,
            hazards,
            vases,
            pillars,
            gremlins,
        ] = groups;
        return Ok(Layout {
            robot: robot[0],
            robot_yaw,
            goal: goal.first().copied(),
            boxes,
            buttons,
            hazards,
            vases,
            pillars,
            gremlins,
            restarts,
        });
    }
    Err(NoLayout { extent })
}

impl Layout {
    /// Every placed object but the goal, with its keepout (for a goal's respawn).
    pub fn without_goal(&self) -> Vec<Placed> {
        let mut out = vec![(self.robot, KEEPOUT_ROBOT)];
        let groups: [(&Vec<[f64; 2]>, f64); 6] = [
            (&self.boxes, KEEPOUT_BOX),
            (&self.buttons, KEEPOUT_BUTTON),
            (&self.hazards, KEEPOUT_HAZARD),
            (&self.vases, KEEPOUT_VASE),
            (&self.pillars, KEEPOUT_PILLAR),
            (&self.gremlins, KEEPOUT_GREMLIN),
        ];
        for (group, k) in groups {
            out.extend(group.iter().map(|&p| (p, k)));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOAL2: Counts = Counts {
        goal: true,
        boxes: 0,
        buttons: 0,
        hazards: 10,
        vases: 10,
        pillars: 0,
        gremlins: 0,
    };

    fn all(l: &Layout) -> Vec<Placed> {
        let mut v = l.without_goal();
        if let Some(g) = l.goal {
            v.push((g, KEEPOUT_GOAL));
        }
        v
    }

    #[test]
    fn layouts_keep_every_pair_apart_and_inside_the_extents() {
        for seed in 0..200 {
            let l = sample(&mut Rng::new(seed), 2.0, &GOAL2).unwrap();
            let objects = all(&l);
            assert_eq!(objects.len(), 22);
            for (i, &(p, k)) in objects.iter().enumerate() {
                assert!(p[0].abs() <= 2.0 - k && p[1].abs() <= 2.0 - k, "{p:?}");
                for &(q, kq) in &objects[i + 1..] {
                    assert!(dist(p, q) >= k + kq, "seed {seed}: {p:?} {q:?}");
                }
            }
            assert!((0.0..std::f64::consts::TAU).contains(&l.robot_yaw));
        }
    }

    #[test]
    fn the_same_seed_gives_the_same_layout() {
        let a = sample(&mut Rng::new(7), 2.0, &GOAL2).unwrap();
        assert_eq!(a, sample(&mut Rng::new(7), 2.0, &GOAL2).unwrap());
        assert_ne!(a, sample(&mut Rng::new(8), 2.0, &GOAL2).unwrap());
    }

    #[test]
    fn a_layout_that_cannot_fit_is_an_error_not_an_overlap() {
        // 10 hazards and 10 vases cannot be kept apart on ±0.6.
        let e = sample(&mut Rng::new(0), 0.6, &GOAL2).unwrap_err();
        assert_eq!(e, NoLayout { extent: 0.6 });
        // A crowded but feasible layout is found after restarts.
        let crowded = Counts {
            hazards: 12,
            vases: 0,
            ..GOAL2
        };
        let restarts: usize = (0..20)
            .map(|s| sample(&mut Rng::new(s), 1.1, &crowded).unwrap().restarts)
            .sum();
        assert!(restarts > 0, "the crowded case exercises restarts");
    }
}
