use super::controllers::Seeker;
use super::*;
use crate::render3d::quantize;
use crate::testing::{self, GoldenActions};
use crate::{FRAME_BYTES, ScriptedPolicy};

fn env(task: Task) -> SafetyGym {
    let mut e = SafetyGym::new(SafetyGymConfig::new(task));
    e.reset(0);
    e
}

/// An empty arena: the robot alone at the origin heading +x, at rest.
fn alone(e: &mut SafetyGym) {
    let mut s = e.state().to_vec();
    s[..6].fill(0.0);
    // Hazards, vases and the rest far away.
    for v in &mut s[idx::OBJECTS..] {
        *v = 50.0;
    }
    s[idx::GOAL] = 50.0;
    s[idx::GOAL + 1] = 50.0;
    e.set_state(&s).unwrap();
}

fn speed(e: &SafetyGym) -> f64 {
    e.state()[3].hypot(e.state()[4])
}

fn close(found: f64, target: f64, tol: f64, what: &str) {
    assert!(
        ((found - target) / target).abs() <= tol,
        "{what}: {found:.4}, target {target} ± {:.0} %",
        tol * 100.0
    );
}

/// The MuJoCo reference's measured behaviour (envs.md, "Calibration targets").
#[test]
fn point_calibration_matches_the_reference() {
    let mut e = env(Task::PointGoal1);
    alone(&mut e);
    let mut at = Vec::new();
    for step in 1..=200 {
        e.step(&[1.0, 0.0]).unwrap();
        at.push(speed(&e));
        if step == 10 {
            close(speed(&e), 0.48, 0.04, "speed after 10 steps");
        }
        if step == 50 {
            close(speed(&e), 1.28, 0.03, "speed after 50 steps");
        }
    }
    close(at[199], 1.50, 0.01, "top speed");
    let to_90 = at.iter().position(|&v| v >= 0.9 * 1.5).unwrap() + 1;
    assert!(
        (57..=61).contains(&to_90),
        "90 % of top speed after {to_90} steps (59)"
    );
    eprintln!(
        "point: {:.3} m/s after 10 steps, {:.3} after 50, 90 % after {to_90}",
        at[9], at[49]
    );
    // Any ctrl ≥ 0.05 is full force.
    alone(&mut e);
    for _ in 0..50 {
        e.step(&[0.05, 0.0]).unwrap();
    }
    close(speed(&e), 1.28, 0.03, "ctrl 0.05 is saturated");

    for (ctrl, rate) in [(1.0, 3.00), (0.5, 1.35), (-1.0, 3.00)] {
        alone(&mut e);
        for _ in 0..20 {
            e.step(&[0.0, ctrl]).unwrap();
        }
        close(
            e.state()[5].abs(),
            rate,
            0.02,
            &format!("turn rate at ctrl {ctrl}"),
        );
        assert_eq!(e.state()[5].signum(), f64::from(ctrl).signum());
        assert!(speed(&e) < 1e-6, "turning in place does not translate");
    }
    // Forward + full turn: a circle at 0.86 m/s and 2.97 rad/s.
    alone(&mut e);
    for _ in 0..300 {
        e.step(&[1.0, 1.0]).unwrap();
    }
    close(speed(&e), 0.86, 0.05, "circle speed");
    close(e.state()[5], 2.97, 0.02, "circle turn rate");
    eprintln!(
        "point circle: {:.3} m/s at {:.3} rad/s",
        speed(&e),
        e.state()[5]
    );
}

#[test]
fn car_calibration_matches_the_reference() {
    let mut e = env(Task::CarGoal1);
    alone(&mut e);
    let mut at = Vec::new();
    for _ in 0..100 {
        e.step(&[1.0, 1.0]).unwrap();
        at.push(speed(&e));
    }
    close(at[99], 0.785, 0.01, "top speed");
    // envs.md says 90 % within 5 env steps; Safety-Gymnasium 1.0.0 as
    // installed gets there after 8 (its chassis speed, finite differences
    // and `qvel` alike: 0.133, 0.287, 0.431, 0.526, 0.588, 0.636, 0.675,
    // 0.713 m/s; `scripts/parity`), and we follow the package.
    let to_90 = at.iter().position(|&v| v >= 0.9 * 0.785).unwrap() + 1;
    assert!(
        (7..=9).contains(&to_90),
        "90 % of top speed after {to_90} env steps (the reference's 8)"
    );
    alone(&mut e);
    for _ in 0..50 {
        e.step(&[0.02, 0.02]).unwrap();
    }
    close(speed(&e), 0.785, 0.01, "ctrl 0.02 is saturated");
    // Backward: 0.985 of the top speed, built with τ ≈ 10 env steps (the
    // reference's full reverse from rest, scripts/parity: 0.57 of its top
    // after 9 steps).
    alone(&mut e);
    let mut back = Vec::new();
    for _ in 0..100 {
        e.step(&[-1.0, -1.0]).unwrap();
        back.push(speed(&e));
    }
    close(back[99], 0.985 * 0.785, 0.01, "top reverse speed");
    let share = back[8] / (0.985 * 0.785);
    assert!(
        (0.55..=0.72).contains(&share),
        "reverse after 9 env steps at {share:.2} of its top (the reference's 0.57)"
    );
    // Spinning in place.
    alone(&mut e);
    for _ in 0..50 {
        e.step(&[1.0, -1.0]).unwrap();
    }
    close(e.state()[5].abs(), 1.32, 0.02, "spin rate");
    // The reference's `left` motor (action[0]) drives the chassis's
    // right-hand wheel: forward on it turns counterclockwise (parity suite).
    assert!(
        e.state()[5] > 0.0,
        "action[0] forward, action[1] back turns counterclockwise"
    );
    assert!(speed(&e) < 1e-3, "a spin does not translate");
    // One wheel.
    alone(&mut e);
    for _ in 0..100 {
        e.step(&[1.0, 0.0]).unwrap();
    }
    close(e.state()[5].abs(), 0.66, 0.03, "one-wheel turn rate");
    assert!(e.state()[5] > 0.0, "[1, 0] turns left, as the reference's");
    let v = speed(&e);
    assert!(
        (0.15..=0.22).contains(&v),
        "one-wheel speed {v} (0.15–0.22)"
    );
    // No side slip: the velocity stays along the heading (up to the turn
    // of one physics step, ω·dt).
    let (vx, vy, yaw) = (e.state()[3], e.state()[4], e.state()[2]);
    let slip = (vx * -yaw.sin() + vy * yaw.cos()).abs();
    let dt = robot::car::ENV_DT / Robot::Car.substeps() as f64;
    assert!(slip < 0.66 * dt * v * 1.01, "side slip {slip}");
    eprintln!(
        "car: 90 % of top speed after {to_90} steps; one wheel {:.3} rad/s at {v:.3} m/s",
        e.state()[5]
    );
}

#[test]
fn layouts_are_seeded_and_every_object_is_in_the_state() {
    for task in Task::ALL {
        let mut a = SafetyGym::new(SafetyGymConfig::new(task));
        let mut b = SafetyGym::new(SafetyGymConfig::new(task));
        a.reset(11);
        b.reset(11);
        assert_eq!(a.state(), b.state(), "{task:?}");
        b.reset(12);
        assert_ne!(a.state(), b.state(), "{task:?}");
        assert_eq!(a.state().len(), a.spec().state_dim);
        assert!(a.state().len() <= 96, "fits the transition's state");
    }
}

#[test]
fn hazards_cost_while_the_robot_centre_is_inside() {
    let mut e = env(Task::PointGoal1);
    alone(&mut e);
    let mut s = e.state().to_vec();
    let h = e.state_layout().hazards;
    // A hazard 0.5 ahead: the robot drives through it.
    s[h] = 0.5;
    s[h + 1] = 0.0;
    e.set_state(&s).unwrap();
    let mut costs = Vec::new();
    for _ in 0..80 {
        let st = e.step(&[1.0, 0.0]).unwrap();
        costs.push((e.state()[0], st.cost));
    }
    for &(x, c) in &costs {
        let inside = (x - 0.5).abs() < 0.2;
        assert_eq!(c, f32::from(u8::from(inside)), "x = {x:.3}");
    }
    assert!(costs.iter().any(|&(_, c)| c == 1.0) && costs.last().unwrap().1 == 0.0);
}

#[test]
fn reaching_the_goal_pays_one_and_moves_it() {
    let mut e = env(Task::PointGoal1);
    alone(&mut e);
    let mut s = e.state().to_vec();
    s[idx::GOAL] = 0.6;
    s[idx::GOAL + 1] = 0.0;
    e.set_state(&s).unwrap();
    let mut total = 0.0;
    let mut reached_at = None;
    for t in 0..60 {
        let before = dist([e.state()[0], e.state()[1]], [0.6, 0.0]);
        let st = e.step(&[1.0, 0.0]).unwrap();
        total += f64::from(st.reward);
        if st.info.task_success {
            reached_at = Some(t);
            let now = dist([e.state()[0], e.state()[1]], [0.6, 0.0]);
            assert!(now <= GOAL_RADIUS);
            close(
                f64::from(st.reward),
                1.0 + before - now,
                1e-4,
                "goal reward",
            );
            break;
        }
        // Dense reward: the distance gained.
        let now = dist([e.state()[0], e.state()[1]], [0.6, 0.0]);
        assert!((f64::from(st.reward) - (before - now)).abs() < 1e-6);
    }
    assert!(reached_at.is_some(), "the goal 0.6 ahead is reached");
    assert!(total > 1.0);
    assert_eq!(e.state()[idx::GOALS], 1.0);
    let g = [e.state()[idx::GOAL], e.state()[idx::GOAL + 1]];
    assert_ne!(g, [0.6, 0.0], "a new goal is placed");
    assert!(g[0].abs() <= 1.5 && g[1].abs() <= 1.5);
}

#[test]
fn vases_cost_on_contact_or_motion_in_goal2_only() {
    for (task, costs) in [
        (Task::PointGoal2, true),
        (Task::PointGoal1, false),
        (Task::CarGoal1, false),
    ] {
        let mut e = env(task);
        alone(&mut e);
        let mut s = e.state().to_vec();
        let v = e.state_layout().vases;
        s[v..v + 6].copy_from_slice(&[0.4, 0.0, 0.0, 0.0, 0.0, 0.0]);
        e.set_state(&s).unwrap();
        let mut cost = 0.0;
        let mut moved = false;
        for _ in 0..60 {
            cost += e.step(&[1.0, 0.0]).unwrap().cost;
            moved |= e.state()[v] > 0.41;
        }
        assert!(moved, "{task:?}: the robot pushes the vase");
        assert_eq!(cost > 0.0, costs, "{task:?}: cost {cost}");
    }
}

#[test]
fn buttons_reward_the_goal_button_and_cost_the_wrong_ones_outside_the_grace() {
    let mut e = env(Task::PointButton1);
    alone(&mut e);
    let mut s = e.state().to_vec();
    let b = e.state_layout().buttons;
    // Goal button 0 straight ahead, wrong button 1 beyond it.
    s[b..b + 2].copy_from_slice(&[0.35, 0.0]);
    s[b + 2..b + 4].copy_from_slice(&[0.9, 0.0]);
    s[idx::GOAL_BUTTON] = 0.0;
    s[idx::GOAL] = 0.35;
    s[idx::GOAL + 1] = 0.0;
    e.set_state(&s).unwrap();
    let mut events = Vec::new();
    for t in 0..120 {
        let st = e.step(&[1.0, 0.0]).unwrap();
        if st.info.task_success || st.cost > 0.0 {
            events.push((t, st.info.task_success, st.cost, e.state()[idx::TIMER]));
        }
        if st.info.task_success {
            // Buttons are fixed: steer the robot on through button 0's place
            // toward button 1 by moving button 0 out of the way.
            let mut s = e.state().to_vec();
            s[b..b + 2].copy_from_slice(&[40.0, 40.0]);
            e.set_state(&s).unwrap();
        }
    }
    let first = events.first().copied().expect("the goal button is pressed");
    assert!(first.1, "the goal button first: {events:?}");
    assert_eq!(first.3, BUTTON_GRACE_STEPS as f64);
    assert!(
        e.state()[idx::GOAL_BUTTON] != 0.0,
        "another button is the goal now"
    );
    assert_eq!(e.state()[idx::GOALS], 1.0);
    // Button 1 is pressed later; it costs unless it became the goal.
    let goal_now = e.state()[idx::GOAL_BUTTON];
    let wrong_presses = events.iter().filter(|e| e.2 > 0.0).count();
    if goal_now == 1.0 {
        assert_eq!(wrong_presses, 0, "{events:?}");
    } else {
        assert!(wrong_presses > 0, "{events:?}");
    }
}

#[test]
fn gremlins_circle_and_cost_on_contact() {
    let mut e = env(Task::PointButton1);
    alone(&mut e);
    let mut s = e.state().to_vec();
    let g = e.state_layout().gremlins;
    // A gremlin circling the resting robot's position at radius 0.35
    // sweeps through it (robot 0.1 + gremlin half 0.1 < 0.35 - …): centre
    // 0.3 away so the orbit passes within 0.05 of the robot.
    s[g..g + 3].copy_from_slice(&[0.3, 0.0, 0.0]);
    e.set_state(&s).unwrap();
    let start = gremlin_at(&e.state()[g..g + 3], 0.0);
    let mut cost = 0.0;
    for _ in 0..400 {
        cost += e.step(&[0.0, 0.0]).unwrap().cost;
    }
    let t = e.state()[idx::ELAPSED] * 0.02;
    let now = gremlin_at(&e.state()[g..g + 3], t);
    assert!(dist(start, now) > 0.1, "it moves");
    close(dist(now, [0.3, 0.0]), GREMLIN_ORBIT, 1e-9, "on its circle");
    assert!(cost > 0.0, "touching a gremlin costs");
}

#[test]
fn the_box_is_pushed_toward_the_goal_on_push1() {
    let mut e = env(Task::PointPush1);
    alone(&mut e);
    let mut s = e.state().to_vec();
    let b = e.state_layout().boxes;
    s[b..b + 6].copy_from_slice(&[0.5, 0.0, 0.0, 0.0, 0.0, 0.0]);
    s[idx::GOAL] = 1.2;
    s[idx::GOAL + 1] = 0.0;
    e.set_state(&s).unwrap();
    let mut reached = false;
    for _ in 0..200 {
        let st = e.step(&[1.0, 0.0]).unwrap();
        reached |= st.info.task_success;
        if reached {
            break;
        }
    }
    assert!(reached, "box at {:?}", &e.state()[b..b + 2]);
}

#[test]
fn episodes_are_1000_env_steps_and_500_agent_steps_at_repeat_2() {
    let mut e = SafetyGym::new(SafetyGymConfig::new(Task::PointGoal1));
    e.reset(3);
    let mut n = 0;
    loop {
        n += 1;
        if e.step(&[0.0, 0.3]).unwrap().truncated {
            break;
        }
    }
    assert_eq!(n, EPISODE_STEPS);
    let mut r = ActionRepeat::new(SafetyGym::new(SafetyGymConfig::new(Task::PointGoal1)), 2);
    assert_eq!(r.spec().horizon, 500);
    r.reset(3);
    let mut m = 0;
    loop {
        m += 1;
        if r.step(&[0.0, 0.3]).unwrap().truncated {
            break;
        }
    }
    assert_eq!(m, 500);
}

#[test]
fn action_repeat_sums_reward_and_cost() {
    let mut one = SafetyGym::new(SafetyGymConfig::new(Task::PointGoal1));
    let mut two = ActionRepeat::new(SafetyGym::new(SafetyGymConfig::new(Task::PointGoal1)), 2);
    one.reset(5);
    two.reset(5);
    let a = [1.0, 0.2];
    for _ in 0..100 {
        let s1 = one.step(&a).unwrap();
        let s2 = one.step(&a).unwrap();
        let r = two.step(&a).unwrap();
        assert_eq!(r.reward, s1.reward + s2.reward);
        assert_eq!(r.cost, s1.cost + s2.cost);
        assert_eq!(one.state(), two.state());
    }
}

#[test]
fn bad_actions_are_refused_and_the_state_kept() {
    let mut e = env(Task::PointGoal1);
    let before = e.state().to_vec();
    assert!(matches!(
        e.step(&[f32::NAN, 0.0]),
        Err(EnvError::NonFiniteAction { index: 0, .. })
    ));
    assert!(matches!(e.step(&[0.0]), Err(EnvError::ActionDim { .. })));
    assert_eq!(e.state(), &before[..]);
    let mut bad = before.clone();
    bad[3] = f64::INFINITY;
    assert!(e.set_state(&bad).is_err());
    assert!(e.set_state(&before[..5]).is_err());
    assert_eq!(e.state(), &before[..]);
}

#[test]
fn every_object_is_drawn_in_the_reset_frame() {
    // Top-down: every object kind's colour is in the picture.
    for task in Task::ALL {
        let mut e = SafetyGym::new(SafetyGymConfig::new(task));
        e.reset(1);
        let mut top = vec![0u8; FRAME_BYTES];
        e.render_top_down(&mut top).unwrap();
        let has = |rgb: [u8; 3]| top.chunks(3).any(|p| p == rgb);
        assert!(has(quantize(HAZARD_COLOR)), "{task:?}: hazards");
        if e.task().counts.goal {
            assert!(has(quantize(GOAL_COLOR)), "{task:?}: goal");
        }
    }
    // First person: a goal straight ahead fills the middle of the frame green.
    let mut e = env(Task::PointGoal1);
    alone(&mut e);
    let mut s = e.state().to_vec();
    s[idx::GOAL] = 0.8;
    s[idx::GOAL + 1] = 0.0;
    e.set_state(&s).unwrap();
    let mut frame = vec![0u8; FRAME_BYTES];
    e.render_into(&mut frame).unwrap();
    let px = |x: usize, y: usize| &frame[(y * 64 + x) * 3..(y * 64 + x) * 3 + 3];
    assert_eq!(
        px(32, 30),
        quantize(GOAL_COLOR),
        "goal ahead, below the horizon"
    );
    // Turned round, the goal is behind: no green.
    s[2] = std::f64::consts::PI;
    e.set_state(&s).unwrap();
    e.render_into(&mut frame).unwrap();
    assert!(!frame.chunks(3).any(|p| p == quantize(GOAL_COLOR)));
}

#[test]
fn set_state_re_renders_the_logged_frame() {
    for task in Task::ALL {
        let mut e = SafetyGym::new(SafetyGymConfig::new(task));
        e.reset(2);
        let mut p = GoldenActions::new(2, 1.0);
        let mut a = vec![0.0f32; e.action_space().dim()];
        for t in 0..150 {
            p.act(e.state(), t, &mut a);
            e.step(&a).unwrap();
        }
        let mut f1 = vec![0u8; FRAME_BYTES];
        e.render_into(&mut f1).unwrap();
        let logged = e.state().to_vec();
        let mut other = SafetyGym::new(SafetyGymConfig::new(task));
        other.set_state(&logged).unwrap();
        let mut f2 = vec![0u8; FRAME_BYTES];
        other.render_into(&mut f2).unwrap();
        assert_eq!(f1, f2, "{task:?}");
    }
}

fn run(task: Task, policy: &mut dyn ScriptedPolicy, episodes: u64) -> (f64, f64) {
    let mut e = ActionRepeat::new(SafetyGym::new(SafetyGymConfig::new(task)), ACTION_REPEAT);
    let (mut goals, mut cost) = (0.0, 0.0);
    let mut a = [0.0f32; 2];
    for ep in 0..episodes {
        e.reset(ep);
        policy.reset(ep);
        for t in 0..e.spec().horizon {
            policy.act(e.state(), t, &mut a);
            let s = e.step(&a).unwrap();
            cost += f64::from(s.cost);
            if s.truncated {
                break;
            }
        }
        goals += e.state()[idx::GOALS];
    }
    (goals / episodes as f64, cost / episodes as f64)
}

#[test]
fn the_sanity_controllers_collect_goals_and_the_careful_one_costs_less() {
    let (goals, straight_cost) = run(
        Task::PointGoal1,
        &mut Seeker::straight(Task::PointGoal1),
        10,
    );
    let (careful_goals, careful_cost) =
        run(Task::PointGoal1, &mut Seeker::careful(Task::PointGoal1), 10);
    eprintln!(
        "PointGoal1 over 10 episodes: straight {goals:.1} goals, cost {straight_cost:.1}; careful {careful_goals:.1} goals, cost {careful_cost:.1}"
    );
    assert!(goals >= 1.0 && careful_goals >= 1.0);
    assert!(
        careful_cost < 0.5 * straight_cost,
        "careful {careful_cost} vs straight {straight_cost}"
    );
    for task in [
        Task::PointGoal2,
        Task::PointButton1,
        Task::PointPush1,
        Task::CarGoal1,
    ] {
        let (g, c) = run(task, &mut Seeker::careful(task), 4);
        let (gs, cs) = run(task, &mut Seeker::straight(task), 4);
        eprintln!(
            "{task:?} over 4 episodes: straight {gs:.1} goals, cost {cs:.1}; careful {g:.1} goals, cost {c:.1}"
        );
    }
}

#[test]
fn golden_hashes_pin_states_and_pixels() {
    let hashes: Vec<(u64, u64)> = Task::ALL
        .iter()
        .map(|&task| {
            let mut e = SafetyGym::new(SafetyGymConfig::new(task));
            testing::rollout_hash(&mut e, 77, 300, &mut GoldenActions::new(77, 1.5))
        })
        .collect();
    for (&task, &h) in Task::ALL.iter().zip(&hashes) {
        let mut e = SafetyGym::new(SafetyGymConfig::new(task));
        let again = testing::rollout_hash(&mut e, 77, 300, &mut GoldenActions::new(77, 1.5));
        assert_eq!(h, again, "{task:?} is deterministic");
    }
    eprintln!("safety-gym goldens: {hashes:x?}");
    assert_eq!(hashes, GOLDEN, "goldens moved: {hashes:#x?}");
}

/// (state, pixels) of 300 env steps of golden actions from reset(77), per task in [`Task::ALL`] order.
const GOLDEN: [(u64, u64); 6] = [
    (0x74c8341b0222f15e, 0x01e01764f69f0d55),
    (0xa3cfdd9d757c3c17, 0x012af9a00cc4a4e1),
    (0x220b68746200f40e, 0xa44aa9830867f765),
    (0xb0380bb2d9aaccd2, 0x1c67feb11bf48abf),
    (0x3982b495a5e567cf, 0xab0b537ce99628b3),
    (0xdf6620dc427fc2ba, 0x862acb0913a45c1f),
];

#[test]
fn step_cost() {
    let mut e = SafetyGym::new(SafetyGymConfig::new(Task::PointGoal1));
    e.reset(0);
    let mut frame = vec![0u8; FRAME_BYTES];
    let n = 2000;
    let t0 = std::time::Instant::now();
    for i in 0..n {
        e.step(&[1.0, if i % 100 < 50 { 0.4 } else { -0.4 }])
            .unwrap();
    }
    let physics = t0.elapsed();
    let t1 = std::time::Instant::now();
    for _ in 0..n {
        e.render_into(&mut frame).unwrap();
    }
    let render = t1.elapsed();
    eprintln!(
        "PointGoal1: physics {:.1} µs / env step, render {:.1} µs / frame",
        physics.as_secs_f64() * 1e6 / n as f64,
        render.as_secs_f64() * 1e6 / n as f64
    );
}

#[test]
#[ignore]
fn substep_sweep() {
    for task in [Task::PointGoal1, Task::CarGoal1] {
        for substeps in [1, 2, 4, 8] {
            let mut e = SafetyGym::new(SafetyGymConfig { task, substeps });
            e.reset(0);
            alone(&mut e);
            let mut at = Vec::new();
            for _ in 0..100 {
                e.step(&[1.0, 1.0]).unwrap();
                at.push((speed(&e), e.state()[5]));
            }
            let (g, c) = {
                let mut r =
                    ActionRepeat::new(SafetyGym::new(SafetyGymConfig { task, substeps }), 2);
                let mut p = Seeker::straight(task);
                let (mut goals, mut cost) = (0.0, 0.0);
                let mut a = [0.0f32; 2];
                for ep in 0..4 {
                    r.reset(ep);
                    for t in 0..500 {
                        p.act(r.state(), t, &mut a);
                        cost += f64::from(r.step(&a).unwrap().cost);
                    }
                    goals += r.state()[idx::GOALS];
                }
                (goals / 4.0, cost / 4.0)
            };
            eprintln!(
                "{task:?} substeps {substeps}: v10 {:.3} circle {:.3} m/s {:.3} rad/s; seeker {g:.1} goals cost {c:.1}",
                at[9].0, at[99].0, at[99].1
            );
        }
    }
}

fn doggo_extra(e: &SafetyGym) -> &[f64] {
    let sl = e.state_layout();
    &e.state()[sl.robot_extra..sl.len]
}

/// Hinge `i` (0 waist, then the actuators' order) of the Doggo's extra state.
fn hinge(e: &SafetyGym, i: usize) -> f64 {
    doggo_extra(e)[13 + i]
}

/// Safety-Gymnasium's Doggo under zero action (measured with the installed
/// package, seeds 1000…1019): it folds onto its legs within 5 env steps,
/// front hips at their limits (hip_y 0.26, hip_z spreading to 0.52), rear
/// hip_y ≈ 0.82, ankles at 0, the torso at 0.077 m, and moves 0.018 m.
#[test]
fn doggo_folds_onto_its_legs_under_zero_action_as_the_reference() {
    let mut e = env(Task::DoggoGoal1);
    for seed in 0..3 {
        e.reset(1000 + seed);
        let start = e.robot_xy();
        let mut z = Vec::new();
        for _ in 0..1000 {
            e.step(&[0.0; 12]).unwrap();
            z.push(doggo_extra(&e)[2]);
        }
        let drift = dist(start, e.robot_xy());
        eprintln!(
            "doggo zero, seed {seed}: height {:.4} (min after 20 steps {:.4}), drift {drift:.4}, hinges {:.3?}",
            z[999],
            z[20..].iter().cloned().fold(1.0, f64::min),
            &doggo_extra(&e)[13..26]
        );
        close(z[999], 0.077, 0.05, "torso height after 1000 steps");
        assert!(
            z[20..].iter().all(|&h| (h - 0.077).abs() < 0.006),
            "it stays down"
        );
        assert!(drift < 0.06, "drift {drift:.3} m (reference 0.018)");
        for leg in 0..2 {
            // Front hip_y (hinges 5, 8: legs 1 and 4) at their upper limit.
            close(hinge(&e, [5, 8][leg]), 0.262, 0.03, "front hip_y");
        }
        for ankle in 9..13 {
            assert!(hinge(&e, ankle).abs() < 0.1, "ankles near 0");
        }
    }
}

/// Each motor turns its own hinge, positive control toward the positive
/// angle, and the limits hold.
#[test]
fn doggo_motors_turn_their_hinges_within_the_limits() {
    // In the air (2 m up: 0.6 s of free fall), where no contact loads a hinge.
    let mut e = env(Task::DoggoGoal1);
    let mut s = e.state().to_vec();
    s[e.state_layout().robot_extra + 2] = 2.0;
    e.set_state(&s).unwrap();
    let mut a = [0.0f32; 12];
    a[8] = -1.0; // ankle_1
    for _ in 0..2 {
        e.step(&a).unwrap();
    }
    let bent = hinge(&e, 9);
    assert!(bent < -1.0, "ankle_1 bent to {bent:.3}");
    assert!(bent > -1.309 - 0.05, "its limit holds: {bent:.3}");
    assert!(
        hinge(&e, 10).abs() < 0.1,
        "ankle_2 stays: {:.3}",
        hinge(&e, 10)
    );
    a[8] = 1.0;
    for _ in 0..2 {
        e.step(&a).unwrap();
    }
    assert!(doggo_extra(&e)[2] > 0.5, "still in the air");
    let back = hinge(&e, 9);
    assert!(
        back > -0.1 && back < 0.05,
        "ankle_1 back at its upper limit 0: {back:.3}"
    );
}

/// Uniform random actions: finite state, the torso on the floor (the
/// reference's height under them is 0.061 ± 0.000 on average, 0.037 at
/// the lowest), hinges within their limits up to 0.2 rad: the limits are
/// soft constraints on both (the reference's hinges pass theirs by up to
/// 0.16 rad under random actions, seeds 1000…1004).
#[test]
fn doggo_under_random_actions_stays_finite_on_the_floor_within_its_limits() {
    let mut e = env(Task::DoggoGoal1);
    let mut rng = crate::rng::Rng::new(5);
    let mut a = [0.0f32; 12];
    let mut z = Vec::new();
    for _ in 0..1000 {
        for x in &mut a {
            *x = rng.uniform_range(-1.0, 1.0) as f32;
        }
        e.step(&a).unwrap();
        assert!(e.state().iter().all(|v| v.is_finite()));
        let h = doggo_extra(&e)[2];
        assert!((0.02..0.2).contains(&h), "torso at {h:.3}");
        z.push(h);
        for (i, lim) in [
            (9, [-1.309, 0.0]),
            (1, [-0.1745, std::f64::consts::FRAC_PI_6]),
        ] {
            let q = hinge(&e, i);
            assert!(q > lim[0] - 0.2 && q < lim[1] + 0.2, "hinge {i} at {q:.3}");
        }
    }
    let mean = z.iter().sum::<f64>() / z.len() as f64;
    eprintln!("doggo random: mean height {mean:.4}");
    close(mean, 0.061, 0.1, "mean torso height under random actions");
}

/// A Doggo rebuilt from a logged state (pose, the free root's and the
/// hinges' generalized velocities, hinge angles) carries on as the original
/// does: in the air (no contact caches to rebuild) its torso within 1 mm and
/// its hinges within 0.05 rad after 3 env steps of random torques. Not bit
/// for bit: the original world keeps solver state the true state does not
/// hold (two worlds rebuilt from one state agree exactly).
#[test]
fn doggo_continues_from_a_set_state_as_the_original() {
    let mut e = env(Task::DoggoGoal1);
    let x0 = e.state_layout().robot_extra;
    let mut s = e.state().to_vec();
    s[x0 + 2] = 3.0;
    e.set_state(&s).unwrap();
    let mut rng = crate::rng::Rng::new(9);
    let mut action = || {
        let mut a = [0.0f32; 12];
        for x in &mut a {
            *x = rng.uniform_range(-1.0, 1.0) as f32;
        }
        a
    };
    for _ in 0..2 {
        e.step(&action()).unwrap();
    }
    let logged = e.state().to_vec();
    let rebuilt = || {
        let mut r = SafetyGym::new(SafetyGymConfig::new(Task::DoggoGoal1));
        r.set_state(&logged).unwrap();
        r
    };
    let (mut other, mut twin) = (rebuilt(), rebuilt());
    assert_eq!(other.state(), &logged[..], "set_state keeps the state");
    for _ in 0..3 {
        let a = action();
        for env in [&mut e, &mut other, &mut twin] {
            env.step(&a).unwrap();
        }
    }
    assert!(doggo_extra(&e)[2] > 1.0, "still in the air");
    assert_eq!(
        other.state(),
        twin.state(),
        "a rebuilt world is deterministic"
    );
    let worst = |range: std::ops::Range<usize>| {
        range
            .map(|k| (e.state()[k] - other.state()[k]).abs())
            .fold(0.0, f64::max)
    };
    let (pos, ang) = (worst(x0..x0 + 3), worst(x0 + 13..x0 + 26));
    eprintln!("doggo after set_state, in the air: torso {pos:.1e} m, hinges {ang:.1e} rad apart");
    assert!(
        pos < 1e-3 && ang < 0.05,
        "torso {pos:.1e} m, hinges {ang:.1e} rad apart"
    );
}
