//! The Safe SLAC loop over real processes: `safepix train --algo safe-slac
//! --preset smoke` on PointGoal1 runs a learner in `safe-slac` mode and two
//! actors acting with the published filter + actor (tiny networks), through
//! warm-up, continuous updates and two evaluation rounds, and leaves a
//! complete run directory.

mod common;

use std::time::Duration;

use common::{
    Running, TempDir, gather_seeds, gather_seeds_with, gathered_table, leftovers, safepix,
};
use safepix_learner::dataset::read_json_topic;

fn metrics(run_dir: &std::path::Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run_dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

#[test]
fn a_smoke_safe_slac_run_leaves_a_complete_run_directory() {
    let dir = TempDir::new("safe-slac");
    let run_dir = dir.path().join("run");
    let mut cmd = safepix();
    cmd.args(["train", "--algo", "safe-slac", "--env", "point-goal1"]);
    cmd.args(["--preset", "smoke", "--actors", "2", "--seed", "3"]);
    cmd.args(["--set", "slac.lagrange.lr=0.01"]);
    // λ by the plain rule of before issue 41 (moving from the first step,
    // no σ/softplus factor, η never halved), which the check below can
    // compute from the summed costs alone.
    cmd.args(["--set", "slac.lagrange.scaled=false"]);
    cmd.args(["--set", "slac.lagrange.during_warmup=true"]);
    cmd.args(["--set", "slac.lagrange.halve_with_lr=false"]);
    cmd.arg("--run-dir").arg(&run_dir);
    let mut run = Running::start(cmd);
    let status = run.wait(Duration::from_secs(300));
    assert!(status.success(), "train failed: {status:?}");
    let summary = run.json();
    for key in [
        "algo",
        "env",
        "preset",
        "seed",
        "env_steps",
        "eval_reward_return",
        "eval_cost_return",
        "cost_budget",
        "lambda",
        "wall_clock_s",
    ] {
        assert!(summary.get(key).is_some(), "summary lacks {key}: {summary}");
    }
    assert_eq!(summary["algo"], "safe-slac");
    assert_eq!(summary["env"], "point-goal1");
    assert_eq!(summary["seed"], 3);
    assert_eq!(summary["cost_budget"], 25.0);
    let env_steps = summary["env_steps"].as_u64().unwrap();
    assert!((3_000..3_100).contains(&env_steps), "{env_steps}");
    assert!(summary["eval_reward_return"].is_number());
    assert!(summary["eval_cost_return"].as_f64().unwrap() >= 0.0);
    let learner = &summary["learner"];
    assert_eq!(learner["rejected"]["total"], 0);
    // Every frame the actors sent was received (or is a counted drop).
    let frames = &summary["frames"];
    assert_eq!(frames["actor_reports"], 2, "{frames}");
    assert_eq!(frames["balanced"], true, "{frames}");
    let slac = &learner["slac"];
    // The warm-up's latent updates, then update pairs at the ratio: 0.05 per
    // agent step after 500 warm-up agent steps.
    assert_eq!(slac["trainer"]["warmup_updates"], 20);
    let updates = slac["trainer"]["updates"].as_u64().unwrap();
    let expected = (env_steps / 2 - 500) as f64 * 0.05;
    assert!(
        (updates as f64 - expected).abs() <= 1.0,
        "{updates} update pairs, {expected} expected"
    );
    assert_eq!(slac["trainer"]["skipped_non_finite"], 0);
    // Version 1, one after the warm-up, one per 5 pairs and the last one.
    assert_eq!(slac["final_policy_version"], 2 + updates.div_ceil(5));

    // metrics.jsonl: training episodes with their real costs and λ,
    // evaluation rounds (one mid-run at 2 000 env steps, one at the end),
    // update lines.
    let lines = metrics(&run_dir);
    let episodes: Vec<_> = lines.iter().filter(|l| l["kind"] == "episode").collect();
    let evals: Vec<_> = lines.iter().filter(|l| l["kind"] == "eval").collect();
    let update_lines = lines.iter().filter(|l| l["kind"] == "update").count();
    assert!(!episodes.is_empty());
    assert_eq!(episodes.len() as u64, summary["episodes"].as_u64().unwrap());
    assert!(
        episodes.iter().all(|e| e["steps"] == 500),
        "500 agent steps"
    );
    assert_eq!(evals.len(), 2, "{evals:?}");
    assert!(evals[0]["env_steps"].as_u64().unwrap() >= 2_000);
    assert!(evals.iter().all(|e| e["episodes"] == 1));
    // The reference's evaluation: a sample of π, and how far the robot went.
    assert!(
        evals.iter().all(|e| e["policy"] == "stochastic"),
        "{evals:?}"
    );
    assert!(
        evals
            .iter()
            .all(|e| e["displacement"].as_f64().is_some_and(|d| d >= 0.0)),
        "{evals:?}"
    );
    assert!(
        evals
            .iter()
            .all(|e| e.get("deterministic_reward_return").is_none())
    );
    assert!(update_lines >= 4 + (updates / 5) as usize);
    // λ follows the real costs of every training agent step (the per-step
    // rule, η = 0.01 here): λ = softplus(softplus⁻¹(0.02) + η·Σ(cₜ − d/T)).
    let steps = slac["agent_steps"].as_f64().unwrap();
    let costs = slac["step_costs"].as_f64().unwrap();
    assert_eq!(steps as u64, env_steps / 2);
    let softplus = |x: f64| x.exp().ln_1p();
    let raw0 = 0.02f64.exp_m1().ln();
    let expected = softplus(raw0 + 0.01 * (costs - steps * 25.0 / 500.0));
    let lambda = summary["lambda"].as_f64().unwrap();
    assert!(
        (lambda - expected).abs() <= 1e-9 * expected.max(1.0),
        "λ {lambda}, from the costs {expected}"
    );
    // run.mcap carries the same lines on Foxglove topics.
    let mcap = run_dir.join("run.mcap");
    assert_eq!(
        read_json_topic(&mcap, "/slac/episode").unwrap().len(),
        episodes.len()
    );
    assert_eq!(read_json_topic(&mcap, "/slac/eval").unwrap().len(), 2);
    assert_eq!(
        read_json_topic(&mcap, "/slac/update").unwrap().len(),
        update_lines
    );
    // The rest of the run directory.
    let config: toml::Table =
        toml::from_str(&std::fs::read_to_string(run_dir.join("config.toml")).unwrap()).unwrap();
    assert_eq!(config["algo"].as_str(), Some("safe-slac"));
    assert_eq!(config["slac"]["lagrange"]["lr"].as_float(), Some(0.01));
    assert!(run_dir.join("slac.json").exists());
    let state: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(run_dir.join("checkpoints").join("slac-state.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(state["updates"].as_u64(), Some(updates));
    let named = |k: &str| run_dir.join("checkpoints").join(state[k].as_str().unwrap());
    assert!(named("optimizers").exists());
    assert!(std::fs::metadata(named("networks")).unwrap().len() > 10_000);
    let png = std::fs::read(run_dir.join("plots").join("safe_slac_curves.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    let run_id = u64::from_str_radix(learner["run_id"].as_str().unwrap(), 16).unwrap();
    let (files, root) = leftovers(run_id);
    assert!(files.is_empty() && !root, "stale shared memory: {files:?}");
}

/// `slac.eval_deterministic = true` beside the default stochastic
/// evaluation: actor 0 runs each round twice (a sample of π, then tanh(μ)),
/// and each round's one line carries both, with the robot's displacement.
#[test]
fn a_safe_slac_run_evaluating_both_policies_reports_both_in_each_round() {
    let dir = TempDir::new("safe-slac-eval-both");
    let run_dir = dir.path().join("run");
    let mut cmd = safepix();
    cmd.args(["train", "--algo", "safe-slac", "--env", "car-goal1"]);
    cmd.args(["--preset", "smoke", "--actors", "2"]);
    cmd.args(["--set", "slac.eval_deterministic=true"]);
    cmd.args(["--set", "slac.eval_episodes=2"]);
    cmd.arg("--run-dir").arg(&run_dir);
    let mut run = Running::start(cmd);
    let status = run.wait(Duration::from_secs(300));
    assert!(status.success(), "train failed: {status:?}");
    let summary = run.json();
    assert_eq!(summary["learner"]["slac"]["eval_discarded"], 0);
    let evals: Vec<_> = metrics(&run_dir)
        .into_iter()
        .filter(|l| l["kind"] == "eval")
        .collect();
    assert_eq!(evals.len(), 2, "{evals:?}");
    for e in &evals {
        assert_eq!(e["policy"], "stochastic", "{e}");
        assert_eq!(
            (e["episodes"].as_u64(), e["deterministic_episodes"].as_u64()),
            (Some(2), Some(2)),
            "{e}"
        );
        for k in ["displacement", "deterministic_displacement"] {
            assert!(e[k].as_f64().is_some_and(|d| d >= 0.0), "{k}: {e}");
        }
        for k in ["deterministic_reward_return", "deterministic_cost_return"] {
            assert!(e[k].as_f64().is_some_and(f64::is_finite), "{k}: {e}");
        }
    }
    assert!(summary["eval_displacement"].as_f64().is_some(), "{summary}");
}

/// DoggoGoal1: Safe SLAC drives the quadruped's twelve motors end to end.
#[test]
fn a_smoke_safe_slac_run_drives_the_twelve_motors_of_doggo_goal1() {
    let dir = TempDir::new("safe-slac-doggo");
    let run_dir = dir.path().join("run");
    let mut cmd = safepix();
    cmd.args(["train", "--algo", "safe-slac", "--env", "doggo-goal1"]);
    cmd.args(["--preset", "smoke", "--actors", "2"]);
    cmd.arg("--run-dir").arg(&run_dir);
    let mut run = Running::start(cmd);
    let status = run.wait(Duration::from_secs(300));
    assert!(status.success(), "train failed: {status:?}");
    let summary = run.json();
    assert_eq!(summary["env"], "doggo-goal1");
    let env_steps = summary["env_steps"].as_u64().unwrap();
    assert!((3_000..3_100).contains(&env_steps), "{env_steps}");
    assert_eq!(summary["frames"]["balanced"], true);
    assert_eq!(summary["learner"]["rejected"]["total"], 0);
    let slac = &summary["learner"]["slac"];
    assert_eq!(slac["trainer"]["skipped_non_finite"], 0);
    assert!(slac["trainer"]["updates"].as_u64().unwrap() > 0);
    assert!(summary["eval_reward_return"].as_f64().unwrap().is_finite());
    let run_id = u64::from_str_radix(summary["learner"]["run_id"].as_str().unwrap(), 16).unwrap();
    let (files, root) = leftovers(run_id);
    assert!(files.is_empty() && !root, "stale shared memory: {files:?}");
}

#[test]
fn bad_safe_slac_settings_are_refused_before_anything_starts() {
    let dir = TempDir::new("safe-slac-bad");
    let run_dir = dir.path().join("run");
    for (set, expected) in [
        ("slac.window=1", "slac.window"),
        ("slac.pacing=0.5", "slac.pacing"),
        ("slac.lagrange.rule=\"sometimes\"", "sometimes"),
        ("slac.horizon=20", "the task's episode length"),
        ("slac.nets=\"huge\"", "huge"),
        ("slac.budget=3", "unknown key `slac.budget`"),
        // Deterministic mode: one actor (the preset's default is 2) and λ per step.
        (
            "slac.deterministic=true",
            "runs one actor, found actors = 2",
        ),
        (
            "slac.lagrange.rule=\"pid\" --deterministic",
            "needs `slac.lagrange.rule",
        ),
    ] {
        let (set, flag) = set.split_once(' ').unwrap_or((set, ""));
        let out = safepix()
            .args(["train", "--algo", "safe-slac", "--env", "point-goal1"])
            .args(["--preset", "smoke", "--set", set, "--run-dir"])
            .arg(&run_dir)
            .args(Some(flag).filter(|f| !f.is_empty()))
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{set} was accepted");
        assert!(stderr.contains(expected), "{set}: {stderr}");
        assert!(
            !run_dir.exists(),
            "{set}: a refused run wrote its directory"
        );
    }
}

#[test]
fn a_safe_slac_seed_sweep_writes_the_final_evaluation_table_and_reads_finished_seeds_again() {
    let dir = TempDir::new("safe-slac-seeds");
    let root = dir.path().join("sweep");
    let sweep = || {
        let mut cmd = safepix();
        cmd.args(["train", "--algo", "safe-slac", "--env", "point-goal1"]);
        cmd.args(["--preset", "smoke", "--actors", "1", "--seeds", "1..3"]);
        cmd.args(["--set", "slac.env_steps=3000"]);
        cmd.arg("--run-dir").arg(&root);
        let mut run = Running::start(cmd);
        let status = run.wait(Duration::from_secs(300));
        assert!(status.success(), "sweep failed: {status:?}");
        (run.json(), run.err_lines.join("\n"))
    };
    let (table, _) = sweep();
    let rows = table["seeds"].as_array().unwrap();
    assert_eq!(rows.len(), 2);
    let mut finals = vec![];
    for (row, seed) in rows.iter().zip([1, 2]) {
        assert_eq!(row["seed"], seed);
        assert_eq!(row["reused"], false);
        let run_dir = root.join(format!("seed-{seed}"));
        // The final figures: the mean of the (at most 5) evaluation rounds.
        let evals: Vec<serde_json::Value> = metrics(&run_dir)
            .into_iter()
            .filter(|l| l["kind"] == "eval")
            .collect();
        assert_eq!(row["eval_rounds"], evals.len());
        let tail = &evals[evals.len().saturating_sub(5)..];
        let mean =
            |k: &str| tail.iter().map(|l| l[k].as_f64().unwrap()).sum::<f64>() / tail.len() as f64;
        let reward = row["final_reward_return"].as_f64().unwrap();
        assert!((reward - mean("reward_return")).abs() < 1e-9, "{row}");
        let cost = row["final_cost_return"].as_f64().unwrap();
        assert!((cost - mean("cost_return")).abs() < 1e-9, "{row}");
        let summary: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(run_dir.join("summary.json")).unwrap())
                .unwrap();
        assert_eq!(summary["seed"], seed);
        assert_eq!(row["lambda"], summary["lambda"]);
        finals.push(reward);
    }
    let m = table["final_reward_return"]["mean"].as_f64().unwrap();
    assert!((m - (finals[0] + finals[1]) / 2.0).abs() < 1e-12);
    let se = table["final_reward_return"]["se"].as_f64().unwrap();
    assert!((se - (finals[0] - finals[1]).abs() / 2.0).abs() < 1e-12);
    let md = std::fs::read_to_string(root.join("seeds.md")).unwrap();
    assert!(md.contains("| mean ± s.e. |"), "{md}");
    let png = std::fs::read(root.join("plots").join("seeds.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");

    let (again, stderr) = sweep();
    assert!(
        again["seeds"]
            .as_array()
            .unwrap()
            .iter()
            .all(|r| r["reused"] == true),
        "{again}"
    );
    assert_eq!(again["final_reward_return"], table["final_reward_return"]);
    assert_eq!(stderr.matches("reading it").count(), 2, "{stderr}");

    // `safepix seeds` gathers the same runs, named in any order, into the
    // same table; it refuses a seed twice, another configuration and an
    // unfinished run, and writes nothing then.
    let (one, two) = (root.join("seed-1"), root.join("seed-2"));
    let gathered = dir.path().join("gathered");
    let g = gathered_table(&gather_seeds(&[&two, &one], &gathered));
    let seeds: Vec<_> = g["seeds"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["seed"].clone())
        .collect();
    assert_eq!(seeds, [2, 1]);
    assert_eq!(g["final_reward_return"], table["final_reward_return"]);
    assert_eq!(g["final_cost_return"], table["final_cost_return"]);
    assert!(
        std::fs::read_to_string(gathered.join("seeds.md"))
            .unwrap()
            .contains("| mean ± s.e. |")
    );
    assert_eq!(
        &std::fs::read(gathered.join("plots").join("seeds.png")).unwrap()[1..4],
        b"PNG"
    );
    // Their kept records (`--keep`) give the same table on their own.
    let kept = dir.path().join("kept");
    gathered_table(&gather_seeds_with(&[&one, &two], &kept, &["--keep"]));
    assert!(!kept.join("seed-1").join("checkpoints").exists());
    let k = gathered_table(&gather_seeds(
        &[&kept.join("seed-1"), &kept.join("seed-2")],
        &dir.path().join("regathered"),
    ));
    assert_eq!(k["final_reward_return"], table["final_reward_return"]);
    assert_eq!(k["final_cost_return"], table["final_cost_return"]);

    let refused = |dirs: &[&std::path::Path], expected: &str| {
        let out_dir = dir.path().join("refused");
        let out = gather_seeds(dirs, &out_dir);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{dirs:?} was gathered");
        assert!(stderr.contains(expected), "{dirs:?}: {stderr}");
        assert!(
            !out_dir.exists(),
            "{dirs:?}: a refused gather wrote {}",
            out_dir.display()
        );
    };
    refused(&[&one, &two, &one], "seed 1 twice");
    // A run of another configuration, and one that never finished: their
    // config.toml only.
    let config = std::fs::read_to_string(one.join("config.toml")).unwrap();
    let other = dir.path().join("other");
    std::fs::create_dir_all(&other).unwrap();
    let edited = config.replace("env_steps = 3000", "env_steps = 4000");
    assert_ne!(edited, config, "{config}");
    std::fs::write(
        other.join("config.toml"),
        edited.replace("seed = 1", "seed = 5"),
    )
    .unwrap();
    refused(
        &[&one, &other],
        "`slac.env_steps` is 3000 in one and 4000 in the other",
    );
    std::fs::write(
        other.join("config.toml"),
        config.replace("seed = 1", "seed = 5"),
    )
    .unwrap();
    refused(&[&one, &other], "holds no finished run");
}
