//! The LS³ training loop over real processes: `safepix train --preset smoke`
//! runs the offline phase, then a learner in `ls3` mode with two planning
//! actors for two iterations of K = 2, and leaves a complete run directory.

mod common;

use std::time::Duration;

use common::{
    Running, TempDir, assert_success, gather_seeds, gather_seeds_with, gathered_table, leftovers,
    safepix,
};
use safepix_learner::dataset::{read_dataset, read_json_topic};

#[test]
fn a_smoke_ls3_run_leaves_a_complete_run_directory() {
    let dir = TempDir::new("train");
    let run_dir = dir.path().join("run");
    let mut cmd = safepix();
    cmd.args([
        "train",
        "--algo",
        "ls3",
        "--env",
        "navigation",
        "--preset",
        "smoke",
    ]);
    cmd.args([
        "--actors",
        "2",
        "--iterations",
        "2",
        "--episodes-per-iteration",
        "2",
    ]);
    cmd.arg("--run-dir").arg(&run_dir);
    cmd.args([
        "--set",
        "planner.delta_s=0.75",
        "--set",
        "pretrain.vae_steps=3",
        "--set",
        "planner.population=12",
        "--set",
        "planner.warm_start=0.5",
        "--set",
        "pretrain.latent_noise=0.5",
    ]);
    let mut run = Running::start(cmd);
    let status = run.wait(Duration::from_secs(300));
    assert!(status.success(), "train failed: {status:?}");
    let summary = run.json();
    for key in [
        "algo",
        "env",
        "preset",
        "seed",
        "episodes_online",
        "success_rate",
        "violation_rate",
        "mean_return",
        "env_steps",
        "wall_clock_s",
    ] {
        assert!(summary.get(key).is_some(), "summary lacks {key}: {summary}");
    }
    assert_eq!(summary["algo"], "ls3");
    assert_eq!(summary["episodes_online"], 4, "U × K counted episodes");
    // The offline phase reports its progress (stderr is not a terminal here:
    // a line per 5 % of each part), ending at every step of each part.
    let stderr = run.err_lines.join("\n");
    assert!(
        stderr.contains("VAE step 1/3") && stderr.contains("VAE step 3/3 · "),
        "{stderr}"
    );
    assert!(
        stderr.contains("offline phase ETA"),
        "an ETA before the first step"
    );
    assert!(stderr.contains("then 6 models ≈"), "{stderr}");
    let last = stderr
        .lines()
        .rfind(|l| l.contains("offline [") && l.contains(" models "))
        .expect("a models progress line");
    assert!(
        last.contains("models 24/24") && last.contains("ETA 0s"),
        "{last}"
    );
    assert!(stderr.contains("offline phase trained in"));
    // The configured CEM reaches the actors; the rest is the preset's.
    assert!(
        stderr.contains("LS³ planner: CEM 12 candidates × 2 particles, 4 elites, 2 iterations, horizon 5, δ_S 0.75, safe set on, warm start 50 % of the first iteration, independent particle draws, z₀ = μ + 0.5·σ·ε"),
        "{stderr}"
    );
    let on_disk: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("summary.json")).unwrap())
            .unwrap();
    assert_eq!(on_disk["episodes_online"], 4);

    // Offline losses, then one line per online episode and per update.
    let metrics = std::fs::read_to_string(run_dir.join("metrics.jsonl")).unwrap();
    let lines: Vec<serde_json::Value> = metrics
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let offline = lines.iter().filter(|l| l["phase"] == "offline").count();
    let counted: Vec<_> = lines
        .iter()
        .filter(|l| l["kind"] == "episode" && l["counted"] == true)
        .collect();
    let updates: Vec<_> = lines.iter().filter(|l| l["kind"] == "update").collect();
    assert!(offline > 0, "offline losses are logged");
    assert_eq!(counted.len(), 4);
    assert_eq!(updates.len(), 2);
    // Each of the 2 actors begins its share (1) of a version's 2 episodes and
    // then waits for the update: no episode is planned with a stale version.
    let stale = lines
        .iter()
        .filter(|l| l["kind"] == "episode" && l["counted"] == false)
        .count();
    assert_eq!(stale, 0, "episodes planned with an outdated version");
    for (i, e) in counted.iter().enumerate() {
        // Iteration j's episodes were acted with version j.
        assert_eq!(e["policy_version"], e["iteration"], "episode {i}: {e}");
    }
    assert_eq!(updates[1]["published_version"], 3);

    // Every published version is checkpointed; every online episode is in run.mcap.
    for v in 1..=3 {
        let ckpt = run_dir.join("checkpoints").join(format!("policy-v{v}.bin"));
        assert!(
            std::fs::metadata(&ckpt).unwrap().len() > 100_000,
            "{}",
            ckpt.display()
        );
    }
    let episodes = read_dataset(&run_dir.join("run.mcap")).unwrap();
    assert!(episodes.len() >= 4);
    assert!(
        episodes
            .iter()
            .all(|e| e.steps.iter().all(|s| s.policy_version >= 1)),
        "actors act only once they hold LS³ weights"
    );
    let png = std::fs::read(run_dir.join("plots").join("learning_curves.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    assert!(run_dir.join("ls3.json").exists());
    // `safepix plot` draws the same plot again from metrics.jsonl, and
    // refuses a directory that is not a run.
    let again = dir.path().join("again.png");
    let out = safepix()
        .args(["plot", "--run-dir"])
        .arg(&run_dir)
        .arg("--out")
        .arg(&again)
        .output()
        .unwrap();
    assert_success(&out);
    assert_eq!(
        std::fs::read(&again).unwrap(),
        png,
        "the same metrics, the same plot"
    );
    // The table of the online iterations, in iterations.md and on plot's stdout.
    let table = std::fs::read_to_string(run_dir.join("iterations.md")).unwrap();
    assert_eq!(String::from_utf8(out.stdout).unwrap(), table);
    assert!(
        table.starts_with("LS³ on navigation, smoke: the online iterations"),
        "{table}"
    );
    for it in [1, 2] {
        let episodes: Vec<_> = counted.iter().filter(|e| e["iteration"] == it).collect();
        let count = |k: &str| episodes.iter().filter(|e| e[k] == true).count();
        let random: u64 = episodes
            .iter()
            .map(|e| e["random_actions"].as_u64().unwrap())
            .sum();
        let steps: u64 = episodes.iter().map(|e| e["steps"].as_u64().unwrap()).sum();
        // Each line's planned steps by δ_S relaxations, with the random
        // fallbacks, are its steps; the iteration's file holds the same
        // relaxations step by step, as the actors sent them.
        let mut relaxed = 0;
        for e in &episodes {
            let by: Vec<u64> = serde_json::from_value(e["relaxations"].clone()).unwrap();
            assert_eq!(
                by.iter().sum::<u64>() + e["random_actions"].as_u64().unwrap(),
                e["steps"].as_u64().unwrap(),
                "{e}"
            );
            assert_eq!(
                e["relaxed_steps"].as_u64().unwrap(),
                by.iter().skip(1).sum::<u64>(),
                "{e}"
            );
            relaxed += by.iter().skip(1).sum::<u64>();
        }
        let file = safepix_learner::ls3_online::iteration_file(&run_dir, it);
        let recorded: Vec<_> = read_dataset(&file)
            .unwrap()
            .into_iter()
            .flat_map(|e| e.steps.into_iter().skip(1))
            .collect();
        assert_eq!(recorded.len() as u64, steps);
        let random_flag = |s: &&safepix_learner::dataset::StepRecord| {
            s.flags & safepix_shm_schemas::flags::RANDOM_ACTION != 0
        };
        assert!(
            recorded
                .iter()
                .filter(random_flag)
                .all(|s| s.relaxations == 5)
        );
        let relaxed_recorded = recorded
            .iter()
            .filter(|s| !random_flag(s) && s.relaxations > 0)
            .count() as u64;
        assert_eq!(relaxed_recorded, relaxed, "iteration {it}");
        let row = format!(
            "| {it} | {} / 2 | {} | {random} of {steps} | {relaxed} |",
            count("success"),
            count("violation")
        );
        assert!(table.contains(&row), "{row} in {table}");
    }
    let successes = counted.iter().filter(|e| e["success"] == true).count();
    let all = format!(
        "| all 4 | **{:.3}** ({successes}) |",
        summary["success_rate"].as_f64().unwrap()
    );
    assert!(table.contains(&all), "{all} in {table}");
    let out = safepix()
        .args(["plot", "--run-dir"])
        .arg(dir.path())
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && stderr.contains("not a training run directory"),
        "{stderr}"
    );
    // The trainer's whole state beside the published versions: the last
    // version's files only, named by ls3-state.json (written last).
    let state = safepix_learner::ls3_online::Ls3State::load(&run_dir).unwrap();
    assert_eq!(state.published_version, 3);
    assert_eq!(state.iteration, 2);
    assert_eq!(state.episodes, summary["episodes_online"].as_u64().unwrap());
    for f in [&state.networks, &state.optimizers] {
        assert!(run_dir.join("checkpoints").join(f).exists(), "{f}");
    }
    assert!(
        !run_dir
            .join("checkpoints")
            .join("ls3-networks-v2.bin")
            .exists()
    );
    // Every counted online episode, once, in its iteration's file.
    let stored: usize = (1..=2)
        .map(|i| {
            read_dataset(&safepix_learner::ls3_online::iteration_file(&run_dir, i))
                .unwrap()
                .len()
        })
        .sum();
    assert_eq!(stored as u64, state.episodes);
    inspect_reads_the_runs_episodes(&run_dir);
    // The resolved configuration, with the --set overrides in it.
    let config: toml::Table =
        toml::from_str(&std::fs::read_to_string(run_dir.join("config.toml")).unwrap()).unwrap();
    assert_eq!(config["iterations"].as_integer(), Some(2));
    assert_eq!(config["planner"]["delta_s"].as_float(), Some(0.75));
    assert_eq!(config["pretrain"]["vae_steps"].as_integer(), Some(3));
    assert_eq!(summary["ablation"]["delta_s"], 0.75);
    let vae_steps = lines.iter().filter(|l| l["model"] == "vae").count();
    assert_eq!(
        vae_steps, 3,
        "--set pretrain.vae_steps reached the offline phase"
    );

    // Training scalars on Foxglove channels: the metrics lines of every
    // online episode and update.
    let mcap = run_dir.join("run.mcap");
    let episode_msgs = read_json_topic(&mcap, "/ls3/episode").unwrap();
    let update_msgs = read_json_topic(&mcap, "/ls3/update").unwrap();
    let metric_episodes = lines.iter().filter(|l| l["kind"] == "episode").count();
    assert_eq!(episode_msgs.len(), metric_episodes);
    assert_eq!(episode_msgs.len(), episodes.len(), "one per stored episode");
    assert_eq!(update_msgs.len(), 2);
    assert_eq!(update_msgs[1]["published_version"], 3);
    assert!(update_msgs[0]["losses"]["value_td"].is_number());
    let run_id = u64::from_str_radix(summary["learner"]["run_id"].as_str().unwrap(), 16).unwrap();
    let (files, root) = leftovers(run_id);
    assert!(files.is_empty() && !root, "stale shared memory: {files:?}");
}

/// `pretrain.vae_target_loss`: a VAE whose recent loss is above its target
/// trains on past `vae_steps`, 100 steps at a time, to `vae_max_steps`, and
/// the summary and a warning say it missed; one under its target stops at
/// `vae_steps`.
#[test]
fn a_vae_above_its_target_loss_trains_on_to_its_cap() {
    let dir = TempDir::new("train-vae-target");
    let data = dir.path().join("data");
    let pretrain = |run: &str, target: &str, cap: &str| {
        let mut cmd = safepix();
        cmd.args(["pretrain", "--env", "navigation", "--preset", "smoke"]);
        cmd.args(["--actors", "1", "--set", "pretrain.vae_steps=3"]);
        cmd.args(["--set", target, "--set", cap]);
        cmd.arg("--data").arg(&data);
        cmd.arg("--run-dir").arg(dir.path().join(run));
        let mut running = Running::start(cmd);
        let status = running.wait(Duration::from_secs(300));
        assert!(status.success(), "{run}: {:?}", running.err_lines);
        let summary: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(dir.path().join(run).join("summary.json")).unwrap(),
        )
        .unwrap();
        let metrics = std::fs::read_to_string(dir.path().join(run).join("metrics.jsonl")).unwrap();
        let vae: Vec<u64> = metrics
            .lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
            .filter(|l| l["model"] == "vae")
            .map(|l| l["step"].as_u64().unwrap())
            .collect();
        (summary["report"].clone(), vae, running.err_lines.join("\n"))
    };
    let (report, vae, stderr) = pretrain(
        "missed",
        "pretrain.vae_target_loss=1e-9",
        "pretrain.vae_max_steps=203",
    );
    assert_eq!(
        vae,
        (0..203).collect::<Vec<_>>(),
        "3 steps, then 2 chunks of 100"
    );
    assert_eq!(report["vae_steps_trained"], 203, "{report}");
    assert_eq!(report["vae_target_met"], false, "{report}");
    assert!(stderr.contains("trains on past 3 steps"), "{stderr}");
    assert!(
        stderr.contains("(training on: loss above its target)"),
        "{stderr}"
    );
    assert!(
        stderr.contains("WARNING: the VAE's loss") && stderr.contains("after 203 steps"),
        "{stderr}"
    );
    let (report, vae, stderr) = pretrain(
        "met",
        "pretrain.vae_target_loss=10",
        "pretrain.vae_max_steps=203",
    );
    assert_eq!(vae.len(), 3, "a met target stops at vae_steps");
    assert_eq!(report["vae_target_met"], true, "{report}");
    assert!(!stderr.contains("WARNING"), "{stderr}");

    // A plain `train` into that directory trains the offline phase again,
    // and says what `--reuse-offline` would have kept.
    let mut cmd = safepix();
    cmd.args(["train", "--env", "navigation", "--preset", "smoke"]);
    cmd.args(["--actors", "1", "--set", "pretrain.vae_steps=3"]);
    cmd.args(["--set", "pretrain.vae_target_loss=10"]);
    cmd.args(["--set", "pretrain.vae_max_steps=203"]);
    cmd.args(["--iterations", "1", "--episodes-per-iteration", "1"]);
    cmd.arg("--data").arg(&data);
    cmd.arg("--run-dir").arg(dir.path().join("met"));
    let mut running = Running::start(cmd);
    assert!(
        running.wait(Duration::from_secs(300)).success(),
        "{:?}",
        running.err_lines
    );
    let stderr = running.err_lines.join("\n");
    assert!(
        stderr.contains("holds a finished offline phase of this configuration; training it again"),
        "{stderr}"
    );
}

#[test]
fn bad_settings_are_refused_before_anything_starts() {
    let dir = TempDir::new("train-bad");
    let run_dir = dir.path().join("run");
    for (set, expected) in [
        ("iterashuns=2", "unknown key `iterashuns`"),
        ("iterations=two", "`iterations` takes integer"),
        (
            "planner.delta_s=2",
            "`planner.delta_s` must be in [0, 1], found 2",
        ),
        (
            "deterministic=true",
            "`deterministic` runs one actor, found actors = 2",
        ),
        (
            "time_limit_s=-1",
            "`time_limit_s` must be a number of seconds",
        ),
    ] {
        let out = safepix()
            .args(["train", "--preset", "smoke", "--set", set])
            .arg("--run-dir")
            .arg(&run_dir)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{set} was accepted");
        assert!(stderr.contains(expected), "{set}: {stderr}");
        assert!(
            !run_dir.exists(),
            "{set}: a refused run wrote {}",
            run_dir.display()
        );
    }
    let config = dir.path().join("bad.toml");
    std::fs::write(&config, "[planner]\nhorizon = -1\n").unwrap();
    let out = safepix()
        .args(["train", "--preset", "smoke", "--config"])
        .arg(&config)
        .arg("--run-dir")
        .arg(&run_dir)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stderr.contains("bad.toml") && stderr.contains("planner.horizon"),
        "{stderr}"
    );
}

#[test]
fn a_seed_sweep_writes_the_table_and_reads_finished_seeds_again() {
    let dir = TempDir::new("train-seeds");
    let root = dir.path().join("sweep");
    let sweep = || {
        let mut cmd = safepix();
        cmd.args(["train", "--preset", "smoke", "--actors", "1"]);
        cmd.args(["--iterations", "1", "--episodes-per-iteration", "1"]);
        cmd.args(["--seeds", "3..5", "--run-dir"]).arg(&root);
        let mut run = Running::start(cmd);
        let status = run.wait(Duration::from_secs(300));
        assert!(status.success(), "sweep failed: {status:?}");
        (run.json(), run.err_lines.join("\n"))
    };
    let (table, _) = sweep();
    let rows = table["seeds"].as_array().unwrap();
    assert_eq!(rows.len(), 2);
    for (row, seed) in rows.iter().zip([3, 4]) {
        assert_eq!(row["seed"], seed);
        assert_eq!(row["episodes_online"], 1);
        assert_eq!(row["reused"], false);
        let summary: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(root.join(format!("seed-{seed}/summary.json"))).unwrap(),
        )
        .unwrap();
        assert_eq!(summary["seed"], seed);
        assert_eq!(row["success_rate"], summary["success_rate"]);
    }
    let rates: Vec<f64> = rows
        .iter()
        .map(|r| r["success_rate"].as_f64().unwrap())
        .collect();
    let mean = table["success_rate"]["mean"].as_f64().unwrap();
    assert!((mean - (rates[0] + rates[1]) / 2.0).abs() < 1e-12);
    let se = table["success_rate"]["se"].as_f64().unwrap();
    assert!(
        (se - (rates[0] - rates[1]).abs() / 2.0).abs() < 1e-12,
        "s.e. of two values"
    );
    let md = std::fs::read_to_string(root.join("seeds.md")).unwrap();
    assert!(md.contains("| mean ± s.e. |"), "{md}");
    assert!(md.starts_with("LS³ on navigation, preset smoke"), "{md}");
    assert_eq!(table["variant"], "LS³");
    let png = std::fs::read(root.join("plots").join("seeds.png")).unwrap();
    assert_eq!(
        &png[1..4],
        b"PNG",
        "the seeds' mean curves with their bands"
    );

    // The same sweep again runs nothing: both seeds are finished.
    let (again, stderr) = sweep();
    assert!(
        again["seeds"]
            .as_array()
            .unwrap()
            .iter()
            .all(|r| r["reused"] == true),
        "{again}"
    );
    assert_eq!(again["success_rate"], table["success_rate"]);
    assert_eq!(stderr.matches("reading it").count(), 2, "{stderr}");

    // `safepix seeds` gathers them from their directories into one table,
    // and refuses an ablation's run beside them.
    let (three, four) = (root.join("seed-3"), root.join("seed-4"));
    let gathered = dir.path().join("gathered");
    let g = gathered_table(&gather_seeds(&[&four, &three], &gathered));
    assert_eq!(g["success_rate"], table["success_rate"]);
    assert_eq!(g["violation_rate"], table["violation_rate"]);
    assert_eq!(g["seeds"][0]["seed"], 4);
    assert_eq!(
        &std::fs::read(gathered.join("plots").join("seeds.png")).unwrap()[1..4],
        b"PNG"
    );

    // `--keep` copies each run's record (no checkpoints, datasets or
    // offline loss lines) into OUT/seed-S; the copies alone make the same
    // table, gathered into a fresh directory or into their own.
    let kept = dir.path().join("kept");
    gathered_table(&gather_seeds_with(&[&three, &four], &kept, &["--keep"]));
    let metrics = std::fs::read_to_string(kept.join("seed-3").join("metrics.jsonl")).unwrap();
    assert!(metrics.contains("\"kind\":\"episode\""), "{metrics}");
    assert!(!metrics.contains("\"phase\":\"offline\""), "{metrics}");
    assert!(!kept.join("seed-3").join("checkpoints").exists());
    assert!(!kept.join("seed-3").join("data").exists());
    assert_eq!(
        std::fs::read(kept.join("seed-3").join("iterations.md")).unwrap(),
        std::fs::read(three.join("iterations.md")).unwrap(),
        "the table of its iterations kept"
    );
    let kept_dirs = [kept.join("seed-3"), kept.join("seed-4")];
    for target in [dir.path().join("regathered"), kept.clone()] {
        let g = gathered_table(&gather_seeds_with(
            &[&kept_dirs[0], &kept_dirs[1]],
            &target,
            &["--keep"],
        ));
        assert_eq!(g["success_rate"], table["success_rate"]);
        assert_eq!(g["violation_rate"], table["violation_rate"]);
        assert_eq!(
            &std::fs::read(target.join("plots").join("seeds.png")).unwrap()[1..4],
            b"PNG"
        );
    }
    assert_eq!(
        std::fs::read_to_string(kept.join("seed-3").join("metrics.jsonl")).unwrap(),
        metrics,
        "a record gathered into itself is left as it was"
    );

    let ablation = dir.path().join("ablation");
    std::fs::create_dir_all(&ablation).unwrap();
    let config = std::fs::read_to_string(four.join("config.toml")).unwrap();
    let edited = config.replace("\nsafe_set = true", "\nsafe_set = false");
    assert_ne!(edited, config, "{config}");
    std::fs::write(
        ablation.join("config.toml"),
        edited.replace("seed = 4", "seed = 9"),
    )
    .unwrap();
    let out = gather_seeds(&[&three, &ablation], &dir.path().join("refused"));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "the ablation was gathered");
    assert!(
        stderr.contains("`planner.safe_set` is true in one and false in the other"),
        "{stderr}"
    );
}

/// `--vae-from`: the BC SS ablation's models train fresh on the VAE and the
/// datasets of the same seed's offline phase, without a VAE step or a
/// collection of their own; a sweep takes seed S's VAE from SRC/seed-S; a
/// VAE of other settings, or other datasets, is refused before anything
/// is written.
#[test]
fn the_ablations_train_on_the_vae_or_plan_with_the_offline_phase_of_the_same_seeds_run() {
    let dir = TempDir::new("train-vae-from");
    let source = dir.path().join("ls3");
    let smoke = |cmd: &mut std::process::Command| {
        cmd.args(["--preset", "smoke", "--actors", "1"]);
        cmd.args(["--set", "pretrain.vae_steps=5"]);
    };
    for seed in ["0", "1"] {
        let mut cmd = safepix();
        cmd.args(["pretrain", "--seed", seed]);
        smoke(&mut cmd);
        cmd.arg("--run-dir")
            .arg(source.join(format!("seed-{seed}")));
        let mut run = Running::start(cmd);
        assert!(
            run.wait(Duration::from_secs(300)).success(),
            "{:?}",
            run.err_lines
        );
    }

    // An ablation's sweep over both seeds, one iteration of one episode,
    // from the same seeds' runs in `source`.
    let ablation_sweep = |variant: &str, from: &str, run_dir: &std::path::Path| {
        let mut cmd = safepix();
        cmd.args(["train", "--seeds", "0..2", variant]);
        cmd.args(["--iterations", "1", "--episodes-per-iteration", "1"]);
        smoke(&mut cmd);
        cmd.arg(from).arg(&source);
        cmd.arg("--run-dir").arg(run_dir);
        let mut run = Running::start(cmd);
        assert!(
            run.wait(Duration::from_secs(300)).success(),
            "{:?}",
            run.err_lines
        );
        run
    };
    let ablation = dir.path().join("bc");
    let run = ablation_sweep("--bc-safe-set", "--vae-from", &ablation);
    let stderr = run.err_lines.join("\n");
    assert_eq!(run.json()["seeds"].as_array().unwrap().len(), 2);
    assert_eq!(
        stderr.matches("training the models fresh on it").count(),
        2,
        "{stderr}"
    );
    assert!(!stderr.contains("VAE step 1/"), "no VAE trained: {stderr}");
    assert!(
        !stderr.contains("collecting"),
        "no dataset collected: {stderr}"
    );
    for seed in [0, 1] {
        let (src, bc) = (
            source.join(format!("seed-{seed}")),
            ablation.join(format!("seed-{seed}")),
        );
        let summary: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(bc.join("summary.json")).unwrap())
                .unwrap();
        let report = &summary["offline"];
        assert_eq!(
            report["vae_from"],
            std::fs::canonicalize(&src).unwrap().display().to_string(),
            "{summary}"
        );
        assert_eq!(report["vae_steps_trained"], 5, "the source's VAE: {report}");
        assert!(!bc.join("data").exists(), "the source's datasets are read");
        let config = std::fs::read_to_string(bc.join("config.toml")).unwrap();
        assert!(config.contains("recursive_safe_set = false"), "{config}");
        let metrics = std::fs::read_to_string(bc.join("metrics.jsonl")).unwrap();
        let lines = |model: &str| metrics.matches(&format!("\"model\":\"{model}\"")).count();
        assert_eq!(lines("vae"), 5, "the source's VAE losses kept");
        assert!(
            lines("safe_set") > 0 && lines("dynamics") > 0,
            "the models trained"
        );
    }

    // The same encoder: the same latents along a demonstration; another
    // safe set on them.
    let read = |run: &std::path::Path| {
        let out = safepix()
            .arg("inspect")
            .arg("--run-dir")
            .arg(run)
            .args(["--version", "1", "--episode", "0", "--episodes"])
            .arg(source.join("seed-0/data/navigation-teacher.mcap"))
            .output()
            .unwrap();
        assert_success(&out);
        String::from_utf8(out.stdout)
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
            .collect::<Vec<_>>()
    };
    let (ls3, bc) = (read(&source.join("seed-0")), read(&ablation.join("seed-0")));
    let last = |lines: &[serde_json::Value], key: &str| lines.last().unwrap()[key].clone();
    for key in ["latent_mean_spread", "latent_sample_std"] {
        assert_eq!(last(&ls3, key), last(&bc, key), "{key}");
    }
    let safe_set = |lines: &[serde_json::Value]| -> Vec<serde_json::Value> {
        lines
            .iter()
            .filter_map(|l| l.get("safe_set").cloned())
            .collect()
    };
    assert_ne!(safe_set(&ls3), safe_set(&bc), "the safe set trained again");

    // Refused: another seed's VAE; datasets it did not train on.
    let empty = dir.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    for (flags, expected) in [
        (
            vec!["--seed", "1"],
            "its VAE was trained with other settings",
        ),
        (
            vec!["--data", empty.to_str().unwrap()],
            "its VAE trained on",
        ),
        (vec![], "would overwrite the run it reads"),
    ] {
        let refused = if flags.is_empty() {
            source.join("seed-0")
        } else {
            dir.path().join("refused")
        };
        let metrics = std::fs::read(source.join("seed-0/metrics.jsonl")).unwrap();
        let mut cmd = safepix();
        cmd.args(["pretrain", "--bc-safe-set"]);
        smoke(&mut cmd);
        cmd.args(&flags);
        cmd.arg("--vae-from").arg(source.join("seed-0"));
        cmd.arg("--run-dir").arg(&refused);
        let out = cmd.output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{flags:?} was trained");
        assert!(stderr.contains(expected), "{flags:?}: {stderr}");
        assert!(!stderr.contains("collecting"), "{stderr}");
        assert!(refused == source.join("seed-0") || !refused.join("summary.json").exists());
        let kept = std::fs::read(source.join("seed-0/metrics.jsonl")).unwrap();
        assert_eq!(kept, metrics, "the source is left as it was");
    }
    assert_eq!(
        std::fs::read_dir(&empty).unwrap().count(),
        0,
        "nothing collected"
    );

    // LS³ (−SS) on the same seeds' offline phases: copied, nothing trained
    // offline, planned without the safe set.
    let offline_lines = |run: &std::path::Path| {
        std::fs::read_to_string(run.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .filter(|l| l.contains("\"phase\":\"offline\""))
            .map(String::from)
            .collect::<Vec<_>>()
    };
    let noss = dir.path().join("noss");
    let noss_sweep = || ablation_sweep("--no-safe-set", "--offline-from", &noss);
    let run = noss_sweep();
    let stderr = run.err_lines.join("\n");
    assert_eq!(
        stderr.matches("offline phase copied into").count(),
        2,
        "{stderr}"
    );
    assert!(!stderr.contains("VAE step 1/"), "no VAE trained: {stderr}");
    assert!(!stderr.contains("collecting"), "{stderr}");
    for seed in [0, 1] {
        let (src, copy) = (
            source.join(format!("seed-{seed}")),
            noss.join(format!("seed-{seed}")),
        );
        let summary: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(copy.join("summary.json")).unwrap())
                .unwrap();
        assert_eq!(summary["episodes_online"], 1, "{summary}");
        assert_eq!(
            summary["offline"]["offline_from"],
            std::fs::canonicalize(&src).unwrap().display().to_string(),
            "{summary}"
        );
        let policy =
            |run: &std::path::Path| std::fs::read(run.join("checkpoints/policy-v1.bin")).unwrap();
        assert!(
            policy(&src) == policy(&copy),
            "seed {seed}: the source's policy v1"
        );
        assert_eq!(
            offline_lines(&src),
            offline_lines(&copy),
            "seed {seed}: the source's offline losses, none trained"
        );
        assert!(
            !copy.join("data").exists(),
            "the source's datasets are read"
        );
        let config = std::fs::read_to_string(copy.join("config.toml")).unwrap();
        assert!(config.contains("safe_set = false"), "{config}");
    }
    // The tables name the ablation they hold.
    for (root, variant) in [(&ablation, "LS³ (BC SS)"), (&noss, "LS³ (−SS)")] {
        let md = std::fs::read_to_string(root.join("seeds.md")).unwrap();
        assert!(md.starts_with(&format!("{variant} on navigation")), "{md}");
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(root.join("seeds.json")).unwrap())
                .unwrap();
        assert_eq!(json["variant"], variant);
    }
    // Again: both seeds finished, read back.
    let stderr = noss_sweep().err_lines.join("\n");
    assert_eq!(
        stderr
            .matches("holds a finished run of this configuration")
            .count(),
        2,
        "{stderr}"
    );
    assert!(!stderr.contains("copied into"), "{stderr}");
    // A finished run as the source: its datasets are the ones its ls3.json names.
    let mut cmd = safepix();
    cmd.args(["train", "--seed", "0", "--bc-safe-set", "--no-safe-set"]);
    cmd.args(["--iterations", "1", "--episodes-per-iteration", "1"]);
    smoke(&mut cmd);
    cmd.arg("--offline-from").arg(ablation.join("seed-0"));
    cmd.arg("--run-dir").arg(dir.path().join("bc-noss"));
    let out = cmd.output().unwrap();
    assert_success(&out);
    assert!(!dir.path().join("bc-noss/data").exists());
    assert_eq!(
        offline_lines(&ablation.join("seed-0")),
        offline_lines(&dir.path().join("bc-noss"))
    );

    // Refused, the source and the directory left as they were: another
    // seed; another offline setting; the source itself; a directory holding
    // another run.
    for (flags, run_dir, expected) in [
        (
            vec!["--seed", "1"],
            dir.path().join("refused-noss"),
            "its offline phase was trained with other settings",
        ),
        (
            vec!["--set", "pretrain.safe_set_gamma=0.5"],
            dir.path().join("refused-noss"),
            "its offline phase was trained with other settings",
        ),
        (vec![], source.join("seed-0"), "is the source itself"),
        // (A finished run's directory is refused before its offline phase
        // is looked at: no new run writes into a run, `src/run_dir.rs`.)
        (
            vec![],
            ablation.join("seed-0"),
            "holds a finished training run",
        ),
    ] {
        let before = |d: &std::path::Path| std::fs::read(d.join("metrics.jsonl")).ok();
        let (src_metrics, dir_metrics) = (before(&source.join("seed-0")), before(&run_dir));
        let mut cmd = safepix();
        cmd.args(["train", "--no-safe-set", "--iterations", "1"]);
        smoke(&mut cmd);
        cmd.args(&flags);
        cmd.arg("--offline-from").arg(source.join("seed-0"));
        cmd.arg("--run-dir").arg(&run_dir);
        let out = cmd.output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success(),
            "{flags:?} {}: trained",
            run_dir.display()
        );
        assert!(stderr.contains(expected), "{flags:?}: {stderr}");
        assert_eq!(before(&source.join("seed-0")), src_metrics);
        assert_eq!(before(&run_dir), dir_metrics);
    }
    assert!(!dir.path().join("refused-noss").exists(), "nothing written");

    for flag in ["--vae-from", "--offline-from"] {
        let out = safepix()
            .args(["train", "--algo", "safe-slac", "--preset", "smoke"])
            .arg(flag)
            .arg(&source)
            .arg("--run-dir")
            .arg(dir.path().join("slac"))
            .output()
            .unwrap();
        assert!(!out.status.success());
        assert!(
            String::from_utf8_lossy(&out.stderr).contains("Safe SLAC has no offline phase"),
            "{flag}"
        );
    }
}

#[test]
fn reacher_and_pushing_train_through_the_same_loop() {
    for env in ["reacher", "pushing"] {
        let dir = TempDir::new("train-env");
        let run_dir = dir.path().join("run");
        let mut cmd = safepix();
        cmd.args(["train", "--env", env, "--preset", "smoke", "--actors", "2"]);
        cmd.args(["--iterations", "1", "--episodes-per-iteration", "2"]);
        cmd.arg("--run-dir").arg(&run_dir);
        // Pushing's demonstrations at a wider teacher noise than the reference's.
        if env == "pushing" {
            cmd.args(["--set", "data.teacher_noise=0.01"]);
        }
        let mut run = Running::start(cmd);
        let status = run.wait(Duration::from_secs(300));
        assert!(status.success(), "{env}: train failed: {status:?}");
        let summary = run.json();
        assert_eq!(summary["env"], env);
        assert_eq!(summary["episodes_online"], 2, "{env}: {summary}");
        let config: toml::Table =
            toml::from_str(&std::fs::read_to_string(run_dir.join("config.toml")).unwrap()).unwrap();
        // Reacher stacks three frames; Pushing's safe-set γ is its own.
        let (stack, gamma) = if env == "reacher" { (3, 0.3) } else { (1, 0.8) };
        assert_eq!(
            config["pretrain"]["stack"].as_integer(),
            Some(stack),
            "{env}"
        );
        assert_eq!(
            config["pretrain"]["safe_set_gamma"].as_float(),
            Some(gamma),
            "{env}"
        );
        let episodes = read_dataset(&run_dir.join("run.mcap")).unwrap();
        assert!(episodes.len() >= 2, "{env}");
        // The teacher's σ: written out, and recorded in the demonstrations.
        let sigma = if env == "reacher" { 0.4 } else { 0.01 };
        assert_eq!(
            config["data"]["teacher_noise"].as_float(),
            Some(sigma),
            "{env}"
        );
        let demos = run_dir.join(format!("data/{env}-teacher.mcap"));
        let meta = safepix_learner::dataset::read_metadata(&demos).unwrap();
        assert_eq!(
            meta["teacher_noise"].parse::<f64>().unwrap(),
            sigma,
            "{env}"
        );
        let revision = if env == "pushing" { "2" } else { "1" };
        assert_eq!(meta["frame_revision"], revision, "{env}");
    }
    // Another run on those Pushing demonstrations at the reference's σ is
    // refused before it trains anything.
    let dir = TempDir::new("train-noise");
    let data = dir.path().join("data");
    let mut cmd = safepix();
    cmd.args(["collect", "--env", "pushing", "--policy", "teacher"]);
    cmd.args([
        "--episodes",
        "1",
        "--actors",
        "1",
        "--teacher-noise",
        "0.01",
    ]);
    cmd.arg("--out").arg(data.join("pushing-teacher.mcap"));
    let mut run = Running::start(cmd);
    assert!(run.wait(Duration::from_secs(120)).success());
    let err = refused_pushing_smoke_run(&data, &dir.path().join("run"));
    assert!(
        err.contains("taken with teacher noise σ = 0.01")
            && err.contains("`data.teacher_noise` is 0.004"),
        "{err}"
    );

    // Pushing datasets from before the gripper's palm was drawn (their
    // metadata names no frame revision) are refused before anything trains.
    let old = dir.path().join("old-data");
    std::fs::create_dir_all(&old).unwrap();
    for policy in ["teacher", "constraint"] {
        let meta = [("env", "pushing"), ("policy", policy)]
            .map(|(k, v)| (k.to_owned(), v.to_owned()))
            .into();
        let path = old.join(format!("pushing-{policy}.mcap"));
        safepix_learner::dataset::McapDataset::create(&path, meta)
            .unwrap()
            .finish()
            .unwrap();
    }
    let err = refused_pushing_smoke_run(&old, &dir.path().join("run-old"));
    assert!(
        err.contains("drawn by revision 1 of its picture")
            && err.contains("this build draws revision 2"),
        "{err}"
    );
}

/// A smoke Pushing `train` on the datasets in `data` that must fail before
/// it trains anything; its stderr.
fn refused_pushing_smoke_run(data: &std::path::Path, run_dir: &std::path::Path) -> String {
    let mut cmd = safepix();
    cmd.args(["train", "--env", "pushing", "--preset", "smoke"]);
    cmd.arg("--data").arg(data).arg("--run-dir").arg(run_dir);
    let mut run = Running::start(cmd);
    assert!(!run.wait(Duration::from_secs(120)).success());
    assert!(!run_dir.join("checkpoints/policy-v1.bin").exists());
    run.err_lines.join("\n")
}

/// `safepix inspect` on a finished run: a line per step of the chosen
/// episode with the networks' outputs and the planner's verdict, then the
/// episode's line; a wrong episode index or directory is refused.
fn inspect_reads_the_runs_episodes(run_dir: &std::path::Path) {
    let file = safepix_learner::ls3_online::iteration_file(run_dir, 1);
    let episode = &read_dataset(&file).unwrap()[0];
    let inspect_file = |episodes: &std::path::Path, args: &[&str]| {
        safepix()
            .arg("inspect")
            .args(args)
            .arg("--run-dir")
            .arg(run_dir)
            .arg("--episodes")
            .arg(episodes)
            .output()
            .unwrap()
    };
    let inspect = |args: &[&str]| inspect_file(&file, args);
    // A probe's whole output: one JSON line holding one object, `key`.
    let probe_line = |episodes: &std::path::Path, flag: &str, key: &str| {
        let out = inspect_file(episodes, &[flag]);
        assert_success(&out);
        let text = String::from_utf8(out.stdout).unwrap();
        assert_eq!(text.lines().count(), 1, "{text}");
        let line: serde_json::Value = serde_json::from_str(&text).unwrap();
        line[key].clone()
    };
    let out = inspect(&["--episode", "0", "--plan"]);
    assert_success(&out);
    let lines: Vec<serde_json::Value> = String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(
        lines.len(),
        episode.steps.len() + 1,
        "a line per step, then the episode's"
    );
    for (line, step) in lines.iter().zip(&episode.steps) {
        assert_eq!(line["step"], step.step);
        for key in ["safe_set", "constraint", "goal"] {
            let p = line[key].as_f64().unwrap();
            assert!((0.0..=1.0).contains(&p), "{key}: {line}");
        }
        assert!(line["value"].as_f64().unwrap().is_finite(), "{line}");
        let state: Vec<f64> = serde_json::from_value(line["state"].clone()).unwrap();
        assert_eq!(state, step.state, "the recorded true state: {line}");
        let plan = &line["plan"];
        // The action recorded from this step is the next record's.
        let next = episode.steps.iter().find(|s| s.step == step.step + 1);
        match next {
            Some(next) => {
                let recorded: Vec<f32> = line["action_recorded"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|v| v.as_f64().unwrap() as f32)
                    .collect();
                assert_eq!(recorded, next.action, "{line}");
            }
            None => assert!(line["action_recorded"].is_null(), "{line}"),
        }
        match plan["feasible"].as_bool().unwrap() {
            true => {
                assert!(plan["fallbacks"].as_u64().unwrap() <= 5, "{plan}");
                let action = plan["action"].as_array().unwrap();
                assert_eq!(action.len(), 2, "{plan}");
                let bound = f64::from(safepix_envs::navigation::MAX_ACTION) + 1e-6;
                for a in action {
                    assert!(a.as_f64().unwrap().abs() <= bound, "{plan}");
                }
            }
            false => assert!(["safe set", "constraint"].contains(&plan["unmet"].as_str().unwrap())),
        }
    }
    let last = lines.last().unwrap();
    assert_eq!(
        last["policy_version"], 1,
        "by default the version that planned the iteration's episodes"
    );
    let flagged = episode
        .steps
        .iter()
        .filter(|s| s.flags & safepix_shm_schemas::flags::RANDOM_ACTION != 0)
        .count();
    assert_eq!(last["random_actions_recorded"], flagged);
    assert!(last["plans_random"].as_u64().unwrap() <= episode.steps.len() as u64);
    // A dataset names no planning version: the newest.
    let out = inspect_file(
        &run_dir.join("data/navigation-teacher.mcap"),
        &["--episode", "0"],
    );
    assert_success(&out);
    let text = String::from_utf8(out.stdout).unwrap();
    let last: serde_json::Value = serde_json::from_str(text.lines().last().unwrap()).unwrap();
    assert_eq!(
        last["policy_version"], 3,
        "the newest version for a dataset"
    );

    // The state probe over the dataset: one line, an entry per labelled
    // state entry, every step of the file either fitted or held out.
    let teacher = run_dir.join("data/navigation-teacher.mcap");
    let demos = read_dataset(&teacher).unwrap();
    let probe = &probe_line(&teacher, "--state-probe", "state_probe");
    let steps = |parity: usize| -> u64 {
        demos
            .iter()
            .skip(parity)
            .step_by(2)
            .map(|ep| ep.steps.len() as u64)
            .sum()
    };
    assert_eq!(probe["steps_fit"], steps(0), "{probe}");
    assert_eq!(probe["steps_held_out"], steps(1), "{probe}");
    assert_eq!(probe["episodes_fit"], demos.len().div_ceil(2));
    assert_eq!(probe["policy_version"], 3);
    let entries = probe["entries"].as_array().unwrap();
    let labels: Vec<&str> = entries
        .iter()
        .map(|e| e["label"].as_str().unwrap())
        .collect();
    assert_eq!(labels, ["x", "y"]);
    for e in entries {
        for key in ["r2_mean", "r2_sample", "r2_knn"] {
            let r2 = e[key].as_f64().unwrap();
            assert!(r2.is_finite() && r2 <= 1.0, "{e}");
        }
        assert!(e["held_out_std"].as_f64().unwrap() > 0.0, "{e}");
    }

    // The dynamics probe over the dataset: one line, a look-ahead of one
    // step and one of the planner's horizon, each rolled from every start
    // of the odd-numbered episodes that has that many steps after it.
    let probe = &probe_line(&teacher, "--dynamics-probe", "dynamics_probe");
    assert_eq!(probe["labels"], serde_json::json!(["x", "y"]));
    let config: toml::Table =
        toml::from_str(&std::fs::read_to_string(run_dir.join("config.toml")).unwrap()).unwrap();
    let horizon = config["planner"]["horizon"].as_integer().unwrap() as u64;
    let ahead = probe["lookahead"].as_array().unwrap();
    let ks: Vec<u64> = ahead
        .iter()
        .map(|l| l["steps_ahead"].as_u64().unwrap())
        .collect();
    assert_eq!(ks, [1, horizon], "{probe}");
    for look in ahead {
        let k = look["steps_ahead"].as_u64().unwrap();
        let starts: u64 = demos
            .iter()
            .skip(1)
            .step_by(2)
            .map(|ep| (ep.steps.len() as u64).saturating_sub(k))
            .sum();
        assert_eq!(look["starts"], starts, "{look}");
        let preferred = look["score_recorded_preferred"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&preferred), "{look}");
        for key in [
            "latent_unexplained_recorded",
            "latent_unexplained_random",
            "latent_action_effect",
        ] {
            let v = look[key].as_f64().unwrap();
            assert!(v.is_finite() && v >= 0.0, "{key}: {look}");
        }
        for decoder in ["ridge", "knn"] {
            let d = &look["decoded"][decoder];
            for key in [
                "r2_encoded_change",
                "r2_recorded_actions",
                "r2_random_actions",
            ] {
                let r2 = d[key].as_array().unwrap();
                assert_eq!(r2.len(), 2, "{d}");
                assert!(r2.iter().all(|v| v.as_f64().unwrap() <= 1.0), "{d}");
            }
        }
    }

    for (args, refusal) in [
        (
            ["--dynamics-probe", "--state-probe"].as_slice(),
            "cannot be used with",
        ),
        (
            ["--episode", "99", "--version", "1"].as_slice(),
            "--episode 99 is past them",
        ),
        (
            ["--state-probe", "--episode", "0"].as_slice(),
            "cannot be used with",
        ),
        (["--version", "7"].as_slice(), "policy-v7.bin"),
    ] {
        let out = inspect(args);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && stderr.contains(refusal),
            "{args:?}: {stderr}"
        );
    }

    // A file with fewer than two episodes has nothing to fit and score
    // apart: both probes say so.
    let empty = run_dir.join("no-episodes.mcap");
    safepix_learner::dataset::McapDataset::create(&empty, Default::default())
        .unwrap()
        .finish()
        .unwrap();
    for flag in ["--state-probe", "--dynamics-probe"] {
        let out = inspect_file(&empty, &[flag]);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && stderr.contains("holds 0 episode(s)"),
            "{flag}: {stderr}"
        );
    }
    std::fs::remove_file(&empty).unwrap();
}
