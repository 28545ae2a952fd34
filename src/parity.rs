//! `safepix parity-env --env E`: one Safety-Gym task of this repo driven
//! over stdin / stdout, one env step per step (no action repeat), so the
//! parity runner (`scripts/parity/runner.py`) plays the *same* policy code
//! on it and on Safety-Gymnasium. Commands, one per line:
//!
//! - `reset SEED` → the state line
//! - `step A0 A1 …` → the state line after one env step
//! - `quit`
//!
//! The state line is JSON in the runner's common description: robot `x`,
//! `y` (m), `yaw` (rad), `goal_x`, `goal_y`, `goals` (reached so far), and
//! after a step its `reward`, `cost`, `terminated`, `truncated`; on
//! DoggoGoal1 also the torso's height `z`. A bad line
//! gets `{"error": …}` and the session goes on.

use std::io::{BufRead, Write};

use anyhow::Context;
use safepix_envs::safety_gym::robot::Robot;
use safepix_envs::safety_gym::{StateLayout, idx};
use safepix_envs::{EnvKind, PolicyKind, make_base_env};
use serde_json::json;

pub fn run(env_kind: EnvKind) -> anyhow::Result<i32> {
    anyhow::ensure!(
        env_kind.safety_gym().is_some(),
        "{env_kind} is not a Safety-Gym task (point-goal1, point-goal2, point-button1, point-push1, car-goal1, doggo-goal1)"
    );
    let mut env = make_base_env(env_kind, PolicyKind::Random);
    let dim = env.action_space().dim();
    // The Doggo's torso height, from its extra state.
    let task = env_kind.safety_gym().expect("checked").spec();
    let torso_z = (task.robot == Robot::Doggo)
        .then(|| StateLayout::of(&task.counts, task.robot).robot_extra + 2);
    let mut action = vec![0.0f32; dim];
    let stdin = std::io::stdin();
    let mut out = std::io::BufWriter::new(std::io::stdout().lock());
    let state = |env: &dyn safepix_envs::Env| {
        let s = env.state();
        let mut v = json!({
            "x": s[idx::ROBOT],
            "y": s[idx::ROBOT + 1],
            "yaw": s[idx::ROBOT + 2],
            "goals": s[idx::GOALS],
            "goal_x": s[idx::GOAL],
            "goal_y": s[idx::GOAL + 1],
        });
        if let Some(i) = torso_z {
            v["z"] = json!(s[i]);
        }
        v
    };
    for line in stdin.lock().lines() {
        let line = line.context("read stdin")?;
        let mut words = line.split_whitespace();
        let reply = match words.next() {
            Some("reset") => match words.next().map(str::parse::<u64>) {
                Some(Ok(seed)) => {
                    env.reset(seed);
                    state(env.as_ref())
                }
                _ => json!({"error": format!("reset wants a seed: {line:?}")}),
            },
            Some("step") => {
                let parsed: Result<Vec<f32>, _> = words.map(str::parse::<f32>).collect();
                match parsed {
                    Ok(a) if a.len() == dim => {
                        env.action_space().clip_into(&a, &mut action)?;
                        match env.step(&action) {
                            Ok(s) => {
                                let mut v = state(env.as_ref());
                                v["reward"] = json!(s.reward);
                                v["cost"] = json!(s.cost);
                                v["terminated"] = json!(s.terminated);
                                v["truncated"] = json!(s.truncated);
                                v
                            }
                            Err(e) => json!({"error": e.to_string()}),
                        }
                    }
                    Ok(a) => {
                        json!({"error": format!("{} action values, the task takes {dim}", a.len())})
                    }
                    Err(e) => json!({"error": format!("{line:?}: {e}")}),
                }
            }
            Some("quit") => break,
            _ => json!({"error": format!("unknown command {line:?} (reset SEED, step A…, quit)")}),
        };
        writeln!(out, "{reply}")?;
        out.flush()?;
    }
    Ok(0)
}
