//! Fault injection with real processes (`docs/RELIABILITY.md`): processes
//! SIGKILLed during training and collection, and what the next run on the
//! host finds. Every wait is bounded by a watchdog.

mod common;

use std::time::Duration;

use common::{
    Running, TempDir, alive, assert_no_leftovers, assert_success, first_run_id, leftovers,
    ls3_smoke, run_id_of, safepix, started_pids, summary_run_id,
};
use safepix_learner::dataset::read_json_topic;

const WATCHDOG: Duration = Duration::from_secs(240);

fn signal(pid: i32, sig: i32) {
    // SAFETY: signalling a pid the supervisor just reported for its child.
    assert_eq!(unsafe { libc::kill(pid, sig) }, 0, "signal {sig} to {pid}");
}

fn kill(pid: i32) {
    signal(pid, libc::SIGKILL);
}

/// `safepix train` of Safe SLAC at the smoke sizes on PointGoal1 into
/// `run_dir`, with `sets` (`key=value`) on top.
fn slac_smoke(run_dir: &std::path::Path, sets: &[&str]) -> std::process::Command {
    let mut cmd = safepix();
    cmd.args(["train", "--algo", "safe-slac", "--env", "point-goal1"]);
    cmd.args(["--preset", "smoke"]);
    for set in sets {
        cmd.args(["--set", set]);
    }
    cmd.arg("--run-dir").arg(run_dir);
    cmd
}

/// SIGKILLs every process a run started, and the supervisor itself; waits
/// until they are gone.
fn kill_everything(run: &mut Running) {
    kill_started_after(run, 0);
}

/// SIGKILLs the processes a run started from its stderr line `first` on
/// (the earlier ones, a collection's, have exited), and the supervisor;
/// waits until they are gone.
fn kill_started_after(run: &mut Running, first: usize) {
    run.drain();
    let mut pids: Vec<i32> = started_pids(&run.err_lines[first..])
        .into_iter()
        .map(|(_, p)| p)
        .collect();
    pids.push(run.child.id() as i32);
    for &pid in &pids {
        kill(pid);
    }
    let _ = run.wait(WATCHDOG);
    let deadline = std::time::Instant::now() + WATCHDOG;
    while pids.iter().any(|&p| alive(p)) {
        assert!(
            std::time::Instant::now() < deadline,
            "killed processes linger"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Ages a dead run's iceoryx2 root so the next run's sweep (which leaves
/// runs younger than 10 s alone: their first node may be starting) removes it.
fn age(run_id: u64) {
    let root = safepix_shm_schemas::topology::root_dir(run_id);
    let aged = std::process::Command::new("touch")
        .args(["-d", "1 minute ago", &root])
        .status()
        .unwrap();
    assert!(aged.success(), "touch {root}");
}

#[test]
fn safe_slac_training_survives_actors_killed_mid_episode_and_counts_every_episode_once() {
    let dir = TempDir::new("faults-slac");
    let run_dir = dir.path().join("run");
    // Long enough to kill an actor three times: 16 episodes.
    let sets = ["slac.env_steps=16000", "slac.eval_every=100000"];
    let mut run = Running::start(slac_smoke(&run_dir, &sets));
    let mut killed = 0;
    for incarnation in 0..3 {
        let line = run.wait_stderr(WATCHDOG, |l| {
            l.starts_with(&format!(
                "safepix: started actor 1 incarnation {incarnation} pid"
            ))
        });
        let (_, pid) = started_pids(&[line])[0].clone();
        // Mid-episode: an episode is 500 agent steps, about a second here.
        std::thread::sleep(Duration::from_millis(700));
        if !alive(pid) {
            break;
        }
        kill(pid);
        killed += 1;
    }
    assert!(killed >= 2, "the run ended before two kills");
    let status = run.wait(WATCHDOG);
    assert!(
        status.success(),
        "train failed after actors were killed: {status:?}"
    );
    let summary = run.json();
    let learner = &summary["learner"];
    assert!(
        summary["actor_restarts"].as_u64().unwrap() >= killed,
        "{summary}"
    );
    assert!(
        learner["dropped_episodes"].as_u64().unwrap() >= 1,
        "a killed actor's unfinished episode was dropped: {learner}"
    );
    assert_eq!(learner["rejected"]["total"], 0);
    // Every completed episode once: metrics.jsonl, run.mcap, the summary.
    let text = std::fs::read_to_string(run_dir.join("metrics.jsonl")).unwrap();
    let episodes: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|l| l["kind"] == "episode")
        .collect();
    let mcap = read_json_topic(&run_dir.join("run.mcap"), "/slac/episode").unwrap();
    assert_eq!(mcap.len(), episodes.len());
    assert_eq!(summary["episodes"].as_u64().unwrap(), episodes.len() as u64);
    assert!(
        episodes.iter().all(|e| e["steps"] == 500),
        "only complete episodes"
    );
    let numbers: Vec<u64> = episodes
        .iter()
        .map(|e| e["episode"].as_u64().unwrap())
        .collect();
    assert_eq!(numbers, (1..=episodes.len() as u64).collect::<Vec<_>>());
    assert_eq!(mcap, episodes, "the same lines in both");
    let env_steps = summary["env_steps"].as_u64().unwrap();
    assert!(env_steps >= 16_000, "{env_steps}");
    let run_id = u64::from_str_radix(learner["run_id"].as_str().unwrap(), 16).unwrap();
    assert_no_leftovers(run_id);
}

#[test]
fn after_a_sigkill_of_every_process_the_next_run_cleans_up_by_itself() {
    let dir = TempDir::new("faults-all");
    let out = dir.path().join("first.mcap");
    let mut cmd = safepix();
    cmd.args(["collect", "--episodes", "1000", "--actors", "2"]);
    cmd.args(["--max-steps-per-sec", "200", "--out"]).arg(&out);
    let mut run = Running::start(cmd);
    let run_line = run.wait_stderr(WATCHDOG, |l| l.starts_with("safepix: run "));
    let dead_run = run_id_of(&run_line);
    run.wait_stderr(WATCHDOG, |l| l.starts_with("safepix: started actor 1"));
    std::thread::sleep(Duration::from_millis(300));
    // Everything at once: the supervisor, the learner, both actors.
    kill_everything(&mut run);
    let (files, root) = leftovers(dead_run);
    assert!(!files.is_empty() && root, "a SIGKILL leaves files behind");
    age(dead_run);

    let out2 = dir.path().join("second.mcap");
    let mut cmd = safepix();
    cmd.args(["collect", "--episodes", "2", "--actors", "1", "--out"])
        .arg(&out2);
    let mut next = Running::start(cmd);
    let status = next.wait(WATCHDOG);
    assert!(
        status.success(),
        "the next run failed: {:?}",
        next.err_lines
    );
    let said = format!("removed the leftovers of dead run {dead_run:016x}");
    assert!(
        next.err_lines.iter().any(|l| l.contains(&said)),
        "{:?}",
        next.err_lines
    );
    assert_no_leftovers(dead_run);
}

/// Ctrl-Z then `fg`, or `kill -STOP` / `-CONT` to lend the CPU to something
/// else for a while: Linux ends the processes' waits with EINTR, which
/// iceoryx2 reports as an interrupt. That is not a request to stop (it ended
/// the run before); SIGINT still is.
#[test]
fn a_run_stopped_and_continued_goes_on_and_sigint_still_stops_it() {
    let dir = TempDir::new("faults-stop-cont");
    let out = dir.path().join("stopped.mcap");
    let mut cmd = safepix();
    cmd.args(["collect", "--episodes", "1000", "--actors", "2"]);
    cmd.args(["--max-steps-per-sec", "200", "--out"]).arg(&out);
    let mut run = Running::start(cmd);
    run.wait_stderr(WATCHDOG, |l| l.starts_with("learner: collect ["));
    let mut pids: Vec<i32> = started_pids(&run.err_lines)
        .into_iter()
        .map(|(_, p)| p)
        .collect();
    assert_eq!(pids.len(), 3, "{:?}", run.err_lines);
    pids.push(run.child.id() as i32);
    for _ in 0..3 {
        for &pid in &pids {
            signal(pid, libc::SIGSTOP);
        }
        std::thread::sleep(Duration::from_millis(200));
        for &pid in &pids {
            signal(pid, libc::SIGCONT);
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    // Episodes still arrive after the last continue.
    let collected = |l: &str| -> Option<u64> {
        let rest = l.strip_prefix("learner: collect [")?;
        let n = rest.split_once("] episodes ")?.1.split_once('/')?.0;
        n.parse().ok()
    };
    run.drain();
    let before = run.err_lines.iter().filter_map(|l| collected(l)).max();
    run.wait_stderr(WATCHDOG, |l| collected(l) > before);
    let stderr = run.err_lines.join("\n");
    assert!(!stderr.contains("termination requested"), "{stderr}");
    let learner = started_pids(&run.err_lines)
        .into_iter()
        .find(|(n, _)| n == "learner")
        .unwrap()
        .1;
    signal(learner, libc::SIGINT);
    let status = run.wait(WATCHDOG);
    let stderr = run.err_lines.join("\n");
    assert!(!status.success(), "{stderr}");
    assert!(
        stderr.contains("learner: termination requested")
            && stderr.contains("the learner failed (exit code 130)"),
        "{stderr}"
    );
    for (name, pid) in started_pids(&run.err_lines) {
        assert!(!alive(pid), "{name} (pid {pid}) outlived the run");
    }
    assert_no_leftovers(first_run_id(&run.err_lines));
}

#[test]
fn a_full_disk_at_a_checkpoint_fails_the_run_cleanly_with_the_last_checkpoint_intact() {
    let dir = TempDir::new("faults-full");
    let run_dir = dir.path().join("run");
    let sets = ["slac.env_steps=200000", "slac.eval_every=1000000"];
    let mut run = Running::start(slac_smoke(&run_dir, &sets));
    let state_file = run_dir.join("checkpoints").join("slac-state.json");
    let deadline = std::time::Instant::now() + WATCHDOG;
    while !state_file.exists() {
        assert!(std::time::Instant::now() < deadline, "no checkpoint came");
        std::thread::sleep(Duration::from_millis(20));
    }
    // The next checkpoints (every 25 updates) go to a full disk: their
    // temporary files are /dev/full.
    for u in (50..=500).step_by(25) {
        std::os::unix::fs::symlink(
            "/dev/full",
            run_dir
                .join("checkpoints")
                .join(format!("slac-networks-u{u}.bin.tmp")),
        )
        .unwrap();
    }
    let status = run.wait(WATCHDOG);
    let stderr = run.err_lines.join("\n");
    assert!(!status.success(), "the run cannot have finished: {stderr}");
    assert_eq!(status.code(), Some(1), "an error exit, not a signal");
    assert!(
        stderr.contains("slac-networks-u") && stderr.contains(".bin.tmp: No space left on device"),
        "the failure names the file and the reason: {stderr}"
    );
    // The checkpoint written before is whole: it loads into the networks.
    let state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&state_file).unwrap()).unwrap();
    let ckpt = |k: &str| run_dir.join("checkpoints").join(state[k].as_str().unwrap());
    let bytes = std::fs::read(ckpt("networks")).unwrap();
    let mut fresh = smoke_trainer_from(&bytes);
    assert_eq!(fresh.networks_bytes().len(), bytes.len());
    let optim = std::fs::read(ckpt("optimizers")).unwrap();
    fresh
        .restore_optimizers(&optim)
        .expect("the optimizers' state loads");
    assert!(state["updates"].as_u64().unwrap() >= 25);
    assert_no_leftovers(first_run_id(&run.err_lines));
}

#[test]
fn when_the_safe_slac_learner_is_killed_the_actors_exit_and_the_run_fails_cleanly() {
    let dir = TempDir::new("faults-learner");
    let run_dir = dir.path().join("run");
    let mut run = Running::start(slac_smoke(&run_dir, &["slac.env_steps=200000"]));
    let run_line = run.wait_stderr(WATCHDOG, |l| l.starts_with("safepix: run "));
    let run_id = run_id_of(&run_line);
    // Into continuous training: the first episode is logged.
    run.wait_stderr(WATCHDOG, |l| l.starts_with("safe-slac ["));
    let pids = started_pids(&run.err_lines);
    let learner = pids.iter().find(|(n, _)| n == "learner").unwrap().1;
    kill(learner);
    let status = run.wait(WATCHDOG);
    assert!(!status.success(), "a run without its learner must fail");
    let stderr = run.err_lines.join("\n");
    assert!(stderr.contains("the learner failed"), "{stderr}");
    for (name, pid) in started_pids(&run.err_lines) {
        assert!(!alive(pid), "{name} (pid {pid}) outlived the run");
    }
    assert_no_leftovers(run_id);
}

#[test]
fn ls3_training_survives_an_actor_killed_mid_episode_and_counts_every_episode_once() {
    let dir = TempDir::new("faults-ls3");
    let run_dir = dir.path().join("run");
    let mut run = Running::start(ls3_smoke(&run_dir, 2));
    // Online (after the offline phase's collections): actor 1's first
    // episode is in metrics.jsonl, so it is in the middle of its second (each
    // of the 2 actors begins K / 2 = 2 episodes of a version, back to back).
    // The progress line alone is printed before any episode, when the actor
    // may not have sent a step yet.
    run.wait_stderr(WATCHDOG, |l| l.starts_with("safepix train: ls3 on"));
    let line = run.wait_stderr(WATCHDOG, |l| {
        l.starts_with("safepix: started actor 1 incarnation 0 pid")
    });
    let (_, pid) = started_pids(&[line])[0].clone();
    let actor_1_episodes = || {
        std::fs::read_to_string(run_dir.join("metrics.jsonl"))
            .unwrap_or_default()
            .lines()
            .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
            .filter(|l| l["kind"] == "episode" && l["actor_id"] == 1)
            .count()
    };
    let deadline = std::time::Instant::now() + WATCHDOG;
    while actor_1_episodes() == 0 {
        assert!(
            std::time::Instant::now() < deadline,
            "actor 1 finished no online episode"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    kill(pid);
    let status = run.wait(WATCHDOG);
    assert!(
        status.success(),
        "train failed after an actor was killed: {status:?}"
    );
    let summary = run.json();
    assert!(
        summary["actor_restarts"].as_u64().unwrap() >= 1,
        "{summary}"
    );
    assert_eq!(summary["episodes_online"], 8, "U × K counted episodes");
    assert!(
        summary["learner"]["dropped_episodes"].as_u64().unwrap() >= 1,
        "the killed actor's unfinished episode was dropped: {}",
        summary["learner"]
    );
    // Every episode once: metrics.jsonl, /ls3/episode, the episodes in run.mcap.
    let text = std::fs::read_to_string(run_dir.join("metrics.jsonl")).unwrap();
    let metric_episodes = text
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|l| l["kind"] == "episode")
        .count();
    let mcap = run_dir.join("run.mcap");
    let stored = safepix_learner::dataset::read_dataset(&mcap).unwrap();
    assert_eq!(
        read_json_topic(&mcap, "/ls3/episode").unwrap().len(),
        metric_episodes
    );
    assert_eq!(stored.len(), metric_episodes);
    assert!(
        stored
            .iter()
            .all(|e| e.steps.first().is_some_and(|s| s.first)
                && e.steps.last().is_some_and(|s| s.terminal || s.truncated)),
        "only complete episodes are stored"
    );
    let run_id = summary_run_id(&summary);
    assert_no_leftovers(run_id);
}

#[test]
fn a_killed_safe_slac_run_resumes_from_its_checkpoint_and_finishes() {
    let dir = TempDir::new("faults-resume");
    let run_dir = dir.path().join("run");
    let sets = ["slac.env_steps=12000", "slac.eval_every=2000"];
    let mut run = Running::start(slac_smoke(&run_dir, &sets));
    let run_line = run.wait_stderr(WATCHDOG, |l| l.starts_with("safepix: run "));
    let first_run = run_id_of(&run_line);
    // Wait for a checkpoint past the first and a finished evaluation
    // round, then kill every process.
    let state_file = run_dir.join("checkpoints").join("slac-state.json");
    let eval_lines = || {
        std::fs::read_to_string(run_dir.join("metrics.jsonl"))
            .unwrap_or_default()
            .lines()
            .filter(|l| l.contains("\"kind\":\"eval\""))
            .count()
    };
    let deadline = std::time::Instant::now() + WATCHDOG;
    let at_kill = loop {
        assert!(
            std::time::Instant::now() < deadline,
            "no second checkpoint and evaluation round"
        );
        let updates = std::fs::read_to_string(&state_file)
            .ok()
            .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
            .and_then(|v| v["updates"].as_u64());
        if updates.is_some_and(|u| u >= 50) && eval_lines() >= 1 {
            break updates.unwrap();
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    kill_everything(&mut run);
    assert!(
        !run_dir.join("summary.json").exists(),
        "killed before the end"
    );
    let episodes_before = std::fs::read_to_string(run_dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .filter(|l| l.contains("\"kind\":\"episode\""))
        .count();

    // The killed run's files: old enough for the next run's sweep.
    age(first_run);
    let mut cmd = safepix();
    cmd.args(["resume", "--run-dir"]).arg(&run_dir);
    let mut resumed = Running::start(cmd);
    let status = resumed.wait(WATCHDOG);
    assert!(status.success(), "resume failed: {:?}", resumed.err_lines);
    let stderr = resumed.err_lines.join("\n");
    assert!(stderr.contains("resuming safe-slac at update"), "{stderr}");
    let summary = resumed.json();
    assert_eq!(summary["resumes"], 1);
    assert!(summary["env_steps"].as_u64().unwrap() >= 12_000);
    let slac = &summary["learner"]["slac"];
    // The summary counts the rounds of both processes, as metrics.jsonl does.
    let rounds = eval_lines();
    assert!(rounds >= 2, "rounds before and after the kill: {rounds}");
    assert_eq!(slac["eval_rounds"], rounds, "{slac}");
    let updates = slac["trainer"]["updates"].as_u64().unwrap();
    assert!(
        updates > at_kill,
        "training went on from update {at_kill}: {updates}"
    );
    // The whole run's ratio: the credit of every agent step, logged before
    // and after the kill.
    let steps = slac["agent_steps"].as_u64().unwrap();
    assert_eq!(updates, ((steps - 500) as f64 * 0.05) as u64, "{slac}");
    // The episodes go on counting; the earlier run.mcap is kept beside the new one.
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(run_dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect();
    let numbers: Vec<u64> = lines
        .iter()
        .filter(|l| l["kind"] == "episode")
        .map(|l| l["episode"].as_u64().unwrap())
        .collect();
    assert!(numbers.len() > episodes_before, "episodes after the resume");
    assert_eq!(numbers, (1..=numbers.len() as u64).collect::<Vec<_>>());
    // The pacing held across the resume: at every update line the actors
    // were at most their lead (2 versions of 5 pairs, each actor) and what
    // is in flight ahead of the updates, not a whole run's steps.
    let lag: Vec<i64> = lines
        .iter()
        .filter(|l| l["kind"] == "update" && l["phase"] == "train")
        .map(|l| {
            let trained = (l["env_steps"].as_u64().unwrap() / 2).saturating_sub(500);
            (trained as f64 * 0.05) as i64 - l["updates"].as_i64().unwrap()
        })
        .collect();
    let worst = lag.iter().copied().max().unwrap();
    assert!(
        worst <= 30,
        "the actors ran {worst} update pairs ahead of the learner: {lag:?}"
    );
    assert!(run_dir.join("run.part-0.mcap").exists());
    assert!(run_dir.join("summary.json").exists());
    // A finished run is not resumed again.
    let out = safepix()
        .args(["resume", "--run-dir"])
        .arg(&run_dir)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("nothing to resume"));
    for id in [first_run, summary_run_id(&summary)] {
        assert_no_leftovers(id);
    }
}

#[test]
fn when_the_ls3_learner_is_killed_the_actors_exit_and_the_run_fails_cleanly() {
    let dir = TempDir::new("faults-ls3-learner");
    let run_dir = dir.path().join("run");
    let mut run = Running::start(ls3_smoke(&run_dir, 50));
    run.wait_stderr(WATCHDOG, |l| l.starts_with("safepix train: ls3 on"));
    run.wait_stderr(WATCHDOG, |l| l.starts_with("ls3 ["));
    // The online run's id: the last run line (the first ones collected data).
    let run_line = run
        .err_lines
        .iter()
        .rev()
        .find(|l| l.starts_with("safepix: run "))
        .unwrap()
        .clone();
    let run_id = run_id_of(&run_line);
    let learner = started_pids(&run.err_lines)
        .into_iter()
        .rev()
        .find(|(n, _)| n == "learner")
        .unwrap()
        .1;
    kill(learner);
    let status = run.wait(WATCHDOG);
    assert!(!status.success(), "a run without its learner must fail");
    let stderr = run.err_lines.join("\n");
    assert!(stderr.contains("the learner failed"), "{stderr}");
    for (name, pid) in started_pids(&run.err_lines) {
        assert!(!alive(pid), "{name} (pid {pid}) outlived the run");
    }
    // What was published before stays: version 1 and its trainer state.
    assert!(run_dir.join("checkpoints").join("policy-v1.bin").exists());
    assert_no_leftovers(run_id);
}

/// Every policy version a deterministic LS³ run published, as parameter bits.
fn published_policies(run_dir: &std::path::Path) -> Vec<Vec<u32>> {
    let cfg = safepix_learner::ls3_online::Ls3RunConfig::load(run_dir).unwrap();
    let dev = safepix_models::ModelDevice::flex();
    let nets = cfg.pretrain.nets();
    (1..)
        .map(|v| run_dir.join("checkpoints").join(format!("policy-v{v}.bin")))
        .take_while(|p| p.exists())
        .map(|p| {
            let bytes = std::fs::read(&p).unwrap();
            let policy = safepix_models::load_module(nets.policy(&dev), &bytes, &dev).unwrap();
            safepix_models::parameter_bits(&policy)
        })
        .collect()
}

/// The online episodes of every iteration file, and the counted episode
/// lines of metrics.jsonl (return, steps, version).
fn online_record(run_dir: &std::path::Path, iterations: usize) -> (Vec<usize>, Vec<String>) {
    let mut frames = vec![];
    for i in 1..=iterations {
        let path = safepix_learner::ls3_online::iteration_file(run_dir, i);
        let eps = safepix_learner::dataset::read_dataset(&path).unwrap();
        frames.push(eps.len());
    }
    let counted = std::fs::read_to_string(run_dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|l| l["kind"] == "episode" && l["counted"] == true)
        .map(|l| {
            format!(
                "{} {} {} {}",
                l["online_episode"], l["policy_version"], l["steps"], l["return"]
            )
        })
        .collect();
    (frames, counted)
}

#[test]
fn a_deterministic_ls3_run_killed_and_resumed_ends_bit_identical_to_the_uninterrupted_run() {
    let dir = TempDir::new("faults-ls3-deterministic");
    // One offline phase for both runs.
    let base = dir.path().join("base");
    // Trained long enough that some plans are feasible (not all fallbacks);
    // one collecting actor, so the datasets, and this, are the same each time.
    let steps = "pretrain.steps=[1000,1000,1000,1000,1000,1000]";
    let out = safepix()
        .args(["pretrain", "--env", "navigation", "--preset", "smoke"])
        .args(["--actors", "1"])
        .args(["--set", steps])
        .arg("--run-dir")
        .arg(&base)
        .output()
        .unwrap();
    assert_success(&out);
    let train = |run_dir: &std::path::Path, iterations: &str| {
        let copied = std::process::Command::new("cp")
            .arg("-r")
            .arg(&base)
            .arg(run_dir)
            .status()
            .unwrap();
        assert!(copied.success());
        let mut cmd = safepix();
        cmd.args(["train", "--env", "navigation", "--preset", "smoke"]);
        // Without the safe-set constraint some of the smoke models' plans are
        // feasible, so the dynamics' samples (burn's RNG) reach the actions.
        cmd.args(["--reuse-offline", "--deterministic", "--no-safe-set"]);
        cmd.args(["--set", steps]);
        cmd.args(["--iterations", iterations, "--episodes-per-iteration", "2"]);
        cmd.arg("--run-dir").arg(run_dir);
        cmd
    };
    let whole = dir.path().join("whole");
    let mut run = Running::start(train(&whole, "4"));
    assert!(run.wait(WATCHDOG).success(), "{:?}", run.err_lines);
    let uninterrupted = run.json();
    assert_eq!(uninterrupted["deterministic"], true);
    let ls3 = &uninterrupted["learner"]["ls3"];
    assert!(
        ls3["random_actions"].as_u64() < ls3["env_steps"].as_u64(),
        "some actions were planned: {ls3}"
    );

    // The same run, its learner SIGKILLed mid-episode during iteration 3.
    let killed = dir.path().join("killed");
    let mut run = Running::start(train(&killed, "4"));
    run.wait_stderr(WATCHDOG, |l| l.contains("publishing version 3"));
    let learner = started_pids(&run.err_lines)
        .into_iter()
        .find(|(n, _)| n == "learner")
        .unwrap()
        .1;
    kill(learner);
    let status = run.wait(WATCHDOG);
    assert!(!status.success(), "a run without its learner fails");
    assert!(run.err_lines.join("\n").contains("the learner failed"));
    for (name, pid) in started_pids(&run.err_lines) {
        assert!(!alive(pid), "{name} (pid {pid}) outlived the run");
    }
    assert!(
        !killed.join("summary.json").exists() || {
            let s: serde_json::Value = serde_json::from_str(
                &std::fs::read_to_string(killed.join("summary.json")).unwrap(),
            )
            .unwrap();
            s["phase"] == "offline"
        }
    );
    let first_run = run_id_of(
        run.err_lines
            .iter()
            .rev()
            .find(|l| l.starts_with("safepix: run "))
            .unwrap(),
    );
    // The supervisor outlived its learner and cleaned up the run's files.
    assert_no_leftovers(first_run);
    let mut cmd = safepix();
    cmd.args(["resume", "--run-dir"]).arg(&killed);
    let mut resumed = Running::start(cmd);
    assert!(
        resumed.wait(WATCHDOG).success(),
        "resume failed: {:?}",
        resumed.err_lines
    );
    let stderr = resumed.err_lines.join("\n");
    assert!(
        stderr.contains("learner: ls3 resumed after iteration"),
        "{stderr}"
    );
    let summary = resumed.json();
    assert_eq!(summary["resumes"], 1);

    // Bit for bit: every published version, the figures, the episodes.
    let same_as_whole = |dir: &std::path::Path, summary: &serde_json::Value| {
        let (a, b) = (published_policies(&whole), published_policies(dir));
        assert_eq!(a.len(), 5, "versions 1..=5");
        assert_eq!(b.len(), a.len());
        for (v, (x, y)) in a.iter().zip(&b).enumerate() {
            assert!(
                x == y,
                "policy version {} differs in {}",
                v + 1,
                dir.display()
            );
        }
        for key in [
            "episodes_online",
            "env_steps",
            "mean_return",
            "success_rate",
            "violation_rate",
        ] {
            assert_eq!(summary[key], uninterrupted[key], "{key}");
        }
        assert_eq!(online_record(dir, 4), online_record(&whole, 4));
    };
    same_as_whole(&killed, &summary);
    assert!(killed.join("run.part-0.mcap").exists());
    // A finished run is not resumed again, nor run on to the U it has.
    let refused = |extra: &[&str]| {
        let out = safepix()
            .args(["resume", "--run-dir"])
            .arg(&killed)
            .args(extra)
            .output()
            .unwrap();
        assert!(!out.status.success());
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let stderr = refused(&[]);
    assert!(
        stderr.contains("nothing to resume") && stderr.contains("--iterations"),
        "{stderr}"
    );
    let stderr = refused(&["--iterations", "4"]);
    assert!(
        stderr.contains("has run 4 online iteration(s); --iterations 4 must be more"),
        "{stderr}"
    );
    let resumed_id = summary_run_id(&summary);
    for id in [first_run, resumed_id] {
        assert_no_leftovers(id);
    }

    // A finished run of U = 2 run on to U = 4 ends as the run of U = 4 did.
    let extended = dir.path().join("extended");
    let mut run = Running::start(train(&extended, "2"));
    assert!(run.wait(WATCHDOG).success(), "{:?}", run.err_lines);
    let short = run.json();
    assert_eq!(short["iterations"], 2);
    let mut cmd = safepix();
    cmd.args(["resume", "--iterations", "4", "--run-dir"])
        .arg(&extended);
    let mut run = Running::start(cmd);
    assert!(run.wait(WATCHDOG).success(), "{:?}", run.err_lines);
    let stderr = run.err_lines.join("\n");
    assert!(
        stderr.contains("online iterations U 2 → 4")
            && stderr.contains("resumed after iteration 2"),
        "{stderr}"
    );
    let summary = run.json();
    assert_eq!(summary["iterations"], 4);
    same_as_whole(&extended, &summary);
    let config = std::fs::read_to_string(extended.join("config.toml")).unwrap();
    assert!(config.contains("iterations = 4"), "{config}");
    let table = std::fs::read_to_string(extended.join("iterations.md")).unwrap();
    assert!(
        table.contains("| 4 |") && table.contains("| all 8 |"),
        "{table}"
    );
    assert_no_leftovers(summary_run_id(&short));
    assert_no_leftovers(summary_run_id(&summary));
}

/// A Safe SLAC trainer of the smoke sizes with a checkpoint's networks.
fn smoke_trainer_from(networks: &[u8]) -> safepix_models::slac::train::SlacTrainer {
    let mut t = safepix_models::slac::train::SlacTrainer::new(
        safepix_models::slac::SlacPreset::Smoke.config(2),
        safepix_models::slac::train::SlacTrainConfig::new(),
        &safepix_models::ModelDevice::flex(),
    );
    t.restore_networks(networks).expect("the checkpoint loads");
    t
}

/// Runs `cmd` to its end: an error exit (1) whose stderr holds every one
/// of `needles` (the refusal names what and why).
fn fails_naming(cmd: std::process::Command, needles: &[&str]) -> Running {
    let mut run = Running::start(cmd);
    let status = run.wait(WATCHDOG);
    let stderr = run.err_lines.join("\n");
    assert_eq!(status.code(), Some(1), "an error exit: {stderr}");
    for n in needles {
        assert!(stderr.contains(n), "the failure says `{n}`: {stderr}");
    }
    run
}

/// The networks file a Safe SLAC run's last checkpoint names.
fn slac_networks_file(run_dir: &std::path::Path) -> std::path::PathBuf {
    let dir = run_dir.join("checkpoints");
    let state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("slac-state.json")).unwrap())
            .unwrap();
    dir.join(state["networks"].as_str().unwrap())
}

/// Every parameter value of a Safe SLAC run's last checkpoint (networks,
/// targets, α), as bits.
fn slac_checkpoint_bits(run_dir: &std::path::Path) -> Vec<u32> {
    let bytes = std::fs::read(slac_networks_file(run_dir)).unwrap();
    let t = smoke_trainer_from(&bytes);
    let (t1, t2, ts) = t.targets();
    [
        safepix_models::parameter_bits(&t.model),
        safepix_models::parameter_bits(&t.actor),
        safepix_models::parameter_bits(&t.q1),
        safepix_models::parameter_bits(&t.q2),
        safepix_models::parameter_bits(&t.safety),
        safepix_models::parameter_bits(t1),
        safepix_models::parameter_bits(t2),
        safepix_models::parameter_bits(ts),
        safepix_models::parameter_bits(&t.temperature),
    ]
    .concat()
}

#[test]
fn a_deterministic_safe_slac_run_interrupted_and_resumed_ends_bit_identical_to_the_uninterrupted_run()
 {
    let dir = TempDir::new("faults-slac-deterministic");
    // 6 episodes of 500 agent steps: 1 of warm-up, 125 update pairs after it,
    // a checkpoint due every 25 (written at the episode ends), evaluation
    // rounds interleaved at 2 000 and 4 000 env steps.
    let sets = ["slac.env_steps=6000"];
    let train = |run_dir: &std::path::Path| {
        let mut cmd = slac_smoke(run_dir, &sets);
        cmd.arg("--deterministic");
        cmd
    };
    let whole = dir.path().join("whole");
    let mut run = Running::start(train(&whole));
    assert!(run.wait(WATCHDOG).success(), "{:?}", run.err_lines);
    let uninterrupted = run.json();
    assert_eq!(uninterrupted["updates"], 125);

    // The same run interrupted after its second checkpoint, then resumed:
    // its learner SIGKILLed, or the supervisor told to stop (Ctrl-C's path).
    for (name, sigkill_learner) in [("killed", true), ("terminated", false)] {
        let killed = dir.path().join(name);
        let mut run = Running::start(train(&killed));
        let state_file = killed.join("checkpoints").join("slac-state.json");
        let deadline = std::time::Instant::now() + WATCHDOG;
        loop {
            assert!(std::time::Instant::now() < deadline, "no second checkpoint");
            let state = std::fs::read_to_string(&state_file)
                .ok()
                .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok());
            if state.is_some_and(|s| s["updates"].as_u64() >= Some(50)) {
                break;
            }
            run.drain();
            std::thread::sleep(Duration::from_millis(5));
        }
        run.drain();
        if sigkill_learner {
            let learner = started_pids(&run.err_lines)
                .into_iter()
                .find(|(n, _)| n == "learner")
                .unwrap()
                .1;
            kill(learner);
        } else {
            // SAFETY: signalling the supervisor this test started.
            unsafe { libc::kill(run.child.id() as i32, libc::SIGTERM) };
        }
        let status = run.wait(WATCHDOG);
        assert!(!status.success(), "{name}: an interrupted run fails");
        let state: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&state_file).unwrap()).unwrap();
        assert_eq!(state["deterministic"], true);
        // At an episode end: the checkpoint's steps are whole episodes.
        assert_eq!(state["agent_steps"].as_u64().unwrap() % 500, 0, "{state}");
        let updates_at_kill = state["updates"].as_u64().unwrap();
        assert!(updates_at_kill < 125, "killed before the end");

        let mut cmd = safepix();
        cmd.args(["resume", "--run-dir"]).arg(&killed);
        let mut resumed = Running::start(cmd);
        assert!(
            resumed.wait(WATCHDOG).success(),
            "resume failed: {:?}",
            resumed.err_lines
        );
        let summary = resumed.json();
        assert_eq!(summary["resumes"], 1);
        for key in ["updates", "env_steps", "episodes", "lambda"] {
            assert_eq!(summary[key], uninterrupted[key], "{key}");
        }
        assert!(
            slac_checkpoint_bits(&killed) == slac_checkpoint_bits(&whole),
            "{name}: the final networks differ after the resume (at update {updates_at_kill})"
        );
        // The episodes' lines, numbered 1..n across both parts, each once, are
        // those of the uninterrupted run, λ and env steps included.
        let episodes = |d: &std::path::Path| -> Vec<serde_json::Value> {
            std::fs::read_to_string(d.join("metrics.jsonl"))
                .unwrap()
                .lines()
                .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
                .filter(|l| l["kind"] == "episode")
                .collect()
        };
        let lines = episodes(&killed);
        assert_eq!(
            lines.len() as u64,
            uninterrupted["episodes"].as_u64().unwrap()
        );
        assert_eq!(lines, episodes(&whole));
        let first_run = first_run_id(&run.err_lines);
        let resumed_id = summary_run_id(&summary);
        for id in [first_run, resumed_id] {
            assert_no_leftovers(id);
        }
    }
}

#[test]
fn non_finite_weights_are_never_published_and_the_run_says_which_tensor() {
    let dir = TempDir::new("faults-nan");
    let run_dir = dir.path().join("run");
    // The NaN goes in after update 30, a publishing update (every 5).
    let mut cmd = slac_smoke(&run_dir, &["slac.env_steps=12000"]);
    cmd.env("SAFEPIX_FAULT_NAN_WEIGHTS_AT_UPDATE", "30");
    let run = fails_naming(
        cmd,
        &[
            "refusing to publish weights",
            "parameter `actor.",
            "not finite",
        ],
    );
    // The last checkpoint (update 25) is whole and finite.
    let state: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(run_dir.join("checkpoints").join("slac-state.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(state["updates"], 25);
    let bytes = std::fs::read(slac_networks_file(&run_dir)).unwrap();
    let t = smoke_trainer_from(&bytes);
    assert!(
        t.policy_bytes().is_ok(),
        "the checkpoint's weights are finite"
    );
    assert_no_leftovers(first_run_id(&run.err_lines));
}

#[test]
fn ls3_refuses_to_publish_non_finite_weights_and_keeps_the_last_checkpoint() {
    let dir = TempDir::new("faults-ls3-nan");
    let run_dir = dir.path().join("run");
    // The NaN goes into the value network after iteration 2's update.
    let mut cmd = ls3_smoke(&run_dir, 3);
    cmd.env("SAFEPIX_FAULT_NAN_WEIGHTS_AT_UPDATE", "2");
    let run = fails_naming(
        cmd,
        &[
            "refusing to publish LS³ version 3",
            "parameter `value.",
            "not finite",
        ],
    );
    // Version 3 was never written; the last checkpoint is version 2's, whole
    // and finite, and its state names it.
    let ckpt = run_dir.join("checkpoints");
    assert!(!ckpt.join("policy-v3.bin").exists());
    let state = safepix_learner::ls3_online::Ls3State::load(&run_dir).unwrap();
    assert_eq!((state.published_version, state.iteration), (2, 1));
    let cfg = safepix_learner::ls3_online::Ls3RunConfig::load(&run_dir).unwrap();
    let dev = safepix_models::ModelDevice::flex();
    let bytes = std::fs::read(ckpt.join("policy-v2.bin")).unwrap();
    let policy =
        safepix_models::load_module(cfg.pretrain.nets().policy(&dev), &bytes, &dev).unwrap();
    assert_eq!(safepix_models::first_non_finite(&policy), None);
    for (name, pid) in started_pids(&run.err_lines) {
        assert!(!alive(pid), "{name} (pid {pid}) outlived the run");
    }
}

/// Makes `dir` unwritable: `chattr +i` for root (whom permissions do not
/// stop), mode 0500 otherwise; `false` when this host allows neither.
fn make_unwritable(dir: &std::path::Path, on: bool) -> bool {
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } == 0 {
        std::process::Command::new("chattr")
            .arg(if on { "+i" } else { "-i" })
            .arg(dir)
            .status()
            .is_ok_and(|s| s.success())
    } else {
        use std::os::unix::fs::PermissionsExt;
        let mode = if on { 0o500 } else { 0o700 };
        std::fs::set_permissions(dir, std::fs::Permissions::from_mode(mode)).is_ok()
    }
}

#[test]
fn an_unwritable_checkpoint_directory_fails_the_ls3_run_cleanly_and_resume_finishes_it() {
    let dir = TempDir::new("faults-ls3-readonly");
    let run_dir = dir.path().join("run");
    let mut run = Running::start(ls3_smoke(&run_dir, 3));
    // Once iteration 1's checkpoint is whole, the directory turns read-only.
    let deadline = std::time::Instant::now() + WATCHDOG;
    loop {
        assert!(std::time::Instant::now() < deadline, "no checkpoint came");
        let state = safepix_learner::ls3_online::Ls3State::load(&run_dir).ok();
        if state.is_some_and(|s| s.published_version == 2) {
            break;
        }
        run.drain();
        std::thread::sleep(Duration::from_millis(5));
    }
    let ckpt = run_dir.join("checkpoints");
    if !make_unwritable(&ckpt, true) {
        eprintln!("this host cannot make a directory unwritable (no chattr +i): not tested here");
        let _ = run.wait(WATCHDOG);
        return;
    }
    let status = run.wait(WATCHDOG);
    assert!(
        make_unwritable(&ckpt, false),
        "undo the read-only directory"
    );
    let stderr = run.err_lines.join("\n");
    assert_eq!(status.code(), Some(1), "an error exit: {stderr}");
    assert!(
        stderr.contains("policy-v3.bin.tmp")
            && (stderr.contains("Operation not permitted") || stderr.contains("Permission denied")),
        "the failure names the file and the reason: {stderr}"
    );
    for (name, pid) in started_pids(&run.err_lines) {
        assert!(!alive(pid), "{name} (pid {pid}) outlived the run");
    }
    // The last checkpoint is whole: version 2's; resume continues from it.
    let state = safepix_learner::ls3_online::Ls3State::load(&run_dir).unwrap();
    assert_eq!(state.published_version, 2);
    let mut cmd = safepix();
    cmd.args(["resume", "--run-dir"]).arg(&run_dir);
    let mut resumed = Running::start(cmd);
    assert!(
        resumed.wait(WATCHDOG).success(),
        "resume failed: {:?}",
        resumed.err_lines
    );
    let summary = resumed.json();
    assert_eq!(summary["episodes_online"], 12, "U × K counted episodes");
    assert_eq!(summary["learner"]["ls3"]["final_policy_version"], 4);
    assert!(run_dir.join("run.part-0.mcap").exists());

    // A fresh `train` into the finished run's directory is refused, naming
    // `safepix resume`, and changes nothing there.
    let summary_before = std::fs::read(run_dir.join("summary.json")).unwrap();
    let refused = ls3_smoke(&run_dir, 1).output().unwrap();
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success(), "{stderr}");
    assert!(
        stderr.contains("holds a finished training run")
            && stderr.contains("safepix resume --run-dir"),
        "{stderr}"
    );
    assert_eq!(
        std::fs::read(run_dir.join("summary.json")).unwrap(),
        summary_before
    );
    assert!(run_dir.join("run.part-0.mcap").exists());

    // A directory whose online iterations stopped before any checkpoint
    // (no trainer state, no final summary) has nothing to resume: a fresh
    // `train` starts over, and nothing of the earlier online state or parts
    // is left to mix with it.
    std::fs::remove_file(safepix_learner::ls3_online::Ls3State::path(&run_dir)).unwrap();
    std::fs::remove_file(run_dir.join("summary.json")).unwrap();
    let mut again = Running::start(ls3_smoke(&run_dir, 1));
    assert!(again.wait(WATCHDOG).success(), "{:?}", again.err_lines);
    assert!(
        again
            .err_lines
            .iter()
            .any(|l| l.contains("starting them afresh")),
        "{:?}",
        again.err_lines
    );
    let fresh = again.json();
    assert_eq!(
        (fresh["resumes"].as_u64(), fresh["episodes_online"].as_u64()),
        (Some(0), Some(4))
    );
    assert!(!run_dir.join("run.part-0.mcap").exists());
    assert!(!safepix_learner::ls3_online::iteration_file(&run_dir, 2).exists());
    assert!(!run_dir.join("metrics.part-0.jsonl").exists());
    let online_lines = std::fs::read_to_string(run_dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|l| l["kind"] == "episode" && l["counted"] == true)
        .count();
    // (Episodes that ended during the update are logged too, not counted.)
    assert_eq!(online_lines, 4, "only the fresh run's counted episodes");
    let state = safepix_learner::ls3_online::Ls3State::load(&run_dir).unwrap();
    assert_eq!((state.published_version, state.iteration), (2, 1));
}

#[test]
fn resume_refuses_what_it_cannot_continue_and_says_why() {
    let dir = TempDir::new("faults-resume-refused");
    let resume = |d: &std::path::Path| {
        let out = safepix()
            .args(["resume", "--run-dir"])
            .arg(d)
            .output()
            .unwrap();
        assert!(!out.status.success());
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let empty = dir.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    assert!(resume(&empty).contains("holds no run"));
    let ls3 = dir.path().join("ls3");
    std::fs::create_dir_all(&ls3).unwrap();
    std::fs::write(ls3.join("config.toml"), "algo = \"ls3\"\n").unwrap();
    assert!(resume(&ls3).contains("no checkpoint yet"));
    std::fs::write(ls3.join("config.toml"), "algo = \"sac\"\n").unwrap();
    assert!(resume(&ls3).contains("resume knows"));
    // A Safe SLAC run as if killed before its first checkpoint.
    let early = dir.path().join("early");
    let out = slac_smoke(&early, &[]).output().unwrap();
    assert!(out.status.success());
    std::fs::remove_file(early.join("summary.json")).unwrap();
    std::fs::remove_file(early.join("checkpoints").join("slac-state.json")).unwrap();
    assert!(resume(&early).contains("no checkpoint yet"));
}

/// SIGTERM during the offline phase of a run that collected its own data
/// (which installs the signal handlers) stops it within seconds, not at
/// the end of the phase (2 000 VAE steps at the `cpu` preset: minutes).
#[test]
fn a_signal_during_the_offline_phase_stops_the_run_promptly() {
    let dir = TempDir::new("offline-signal");
    let mut cmd = safepix();
    cmd.args([
        "train",
        "--algo",
        "ls3",
        "--env",
        "navigation",
        "--preset",
        "cpu",
    ]);
    cmd.args(["--actors", "1"]);
    cmd.arg("--run-dir").arg(dir.path().join("run"));
    let mut run = Running::start(cmd);
    run.wait_stderr(Duration::from_secs(300), |l| l.contains("VAE step"));
    // SAFETY: signalling the child this test spawned.
    unsafe { libc::kill(run.child.id() as i32, libc::SIGTERM) };
    let status = run.wait(Duration::from_secs(60));
    assert_eq!(status.code(), Some(128 + libc::SIGTERM), "{status:?}");
    let err = run.err_lines.join("\n");
    assert!(err.contains("signal 15 during the offline phase"), "{err}");
}

/// `--seeds` over seeds that a stop interrupted: one holding only its offline
/// phase trains online from it, one killed after a checkpoint is resumed;
/// neither collects or pretrains again, and both finish.
#[test]
fn a_seed_sweep_goes_on_from_where_each_stopped_seed_stopped() {
    let dir = TempDir::new("faults-sweep");
    let root = dir.path().join("sweep");
    let vae = "pretrain.vae_steps=3";
    // Seed 1: the offline phase alone.
    let out = safepix()
        .args(["pretrain", "--env", "navigation", "--preset", "smoke"])
        .args(["--actors", "1", "--seed", "1", "--set", vae])
        .arg("--run-dir")
        .arg(root.join("seed-1"))
        .output()
        .unwrap();
    assert_success(&out);
    let train = |seeds: &[&str]| {
        let mut cmd = safepix();
        cmd.args(["train", "--env", "navigation", "--preset", "smoke"]);
        cmd.args(["--actors", "1", "--iterations", "6"]);
        cmd.args(["--episodes-per-iteration", "1", "--set", vae]);
        cmd.args(seeds);
        cmd
    };
    // Seed 2: killed after its first online checkpoint.
    let seed2 = root.join("seed-2");
    let mut cmd = train(&["--seed", "2"]);
    cmd.arg("--run-dir").arg(&seed2);
    let mut run = Running::start(cmd);
    let state = seed2.join("checkpoints").join("ls3-state.json");
    let deadline = std::time::Instant::now() + WATCHDOG;
    while !state.exists() {
        assert!(std::time::Instant::now() < deadline, "no checkpoint");
        std::thread::sleep(Duration::from_millis(10));
    }
    // The online run: from the last run line on (the first ones collected data).
    run.drain();
    let last = run
        .err_lines
        .iter()
        .rposition(|l| l.starts_with("safepix: run "))
        .expect("a run line");
    let killed = run_id_of(&run.err_lines[last]);
    kill_started_after(&mut run, last);
    let summary = std::fs::read_to_string(seed2.join("summary.json")).unwrap();
    assert!(
        !summary.contains("episodes_online"),
        "killed before the end"
    );
    age(killed);

    let mut cmd = train(&["--seeds", "1..3"]);
    cmd.arg("--run-dir").arg(&root);
    let mut sweep = Running::start(cmd);
    let status = sweep.wait(WATCHDOG);
    assert!(status.success(), "sweep failed: {:?}", sweep.err_lines);
    let stderr = sweep.err_lines.join("\n");
    assert!(
        stderr.contains("seed-1 holds this configuration's offline phase; training online from it"),
        "{stderr}"
    );
    assert!(
        stderr.contains("seed-2 holds a stopped run of this configuration; resuming it"),
        "{stderr}"
    );
    assert!(
        !stderr.contains("collecting"),
        "no data collected again: {stderr}"
    );
    assert!(
        !stderr.contains("VAE step"),
        "no offline phase again: {stderr}"
    );
    let table = sweep.json();
    let rows = table["seeds"].as_array().unwrap();
    assert_eq!(rows.len(), 2, "{table}");
    for seed in [1, 2] {
        let summary: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(root.join(format!("seed-{seed}/summary.json"))).unwrap(),
        )
        .unwrap();
        assert_eq!(summary["episodes_online"], 6, "seed {seed}: {summary}");
        assert_eq!(summary["resumes"], u64::from(seed == 2), "seed {seed}");
    }
    assert_no_leftovers(killed);
}

/// An offline phase killed after its VAE starts again from the VAE's
/// checkpoint: the same command trains the models only, keeps the VAE's
/// losses in metrics.jsonl, and removes the checkpoint when it finishes.
#[test]
fn an_offline_phase_killed_after_its_vae_starts_again_from_it() {
    let dir = TempDir::new("offline-vae-ckpt");
    let run_dir = dir.path().join("run");
    let pretrain = || {
        let mut cmd = safepix();
        cmd.args(["pretrain", "--env", "navigation", "--preset", "smoke"]);
        cmd.args(["--actors", "1", "--set", "pretrain.vae_steps=5"]);
        cmd.args(["--set", "pretrain.steps=[3000,3000,3000,3000,3000,3000]"]);
        cmd.arg("--run-dir").arg(&run_dir);
        cmd
    };
    let mut run = Running::start(pretrain());
    let state = run_dir.join("checkpoints").join("offline-vae.json");
    let deadline = std::time::Instant::now() + WATCHDOG;
    while !state.exists() {
        assert!(std::time::Instant::now() < deadline, "no VAE checkpoint");
        std::thread::sleep(Duration::from_millis(5));
    }
    kill(run.child.id() as i32);
    let _ = run.wait(WATCHDOG);
    assert!(
        !run_dir.join("summary.json").exists(),
        "killed before the phase finished"
    );

    let mut again = Running::start(pretrain());
    assert!(again.wait(WATCHDOG).success(), "{:?}", again.err_lines);
    let err = again.err_lines.join("\n");
    assert!(
        err.contains("holds the VAE of a stopped offline phase of these settings (5 steps"),
        "{err}"
    );
    assert!(
        !err.contains("VAE step 1/"),
        "the VAE did not train again: {err}"
    );
    assert!(
        err.contains("offline phase ETA") && err.contains("(the models only: the VAE is trained)"),
        "nor is it probed for the ETA: {err}"
    );
    assert!(
        !err.contains("collecting"),
        "nor were the datasets collected: {err}"
    );
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("summary.json")).unwrap())
            .unwrap();
    let report = &summary["report"];
    assert_eq!(report["vae_steps_trained"], 5, "{report}");
    assert!(report["final_losses"]["vae"].is_number(), "{report}");
    let metrics = std::fs::read_to_string(run_dir.join("metrics.jsonl")).unwrap();
    let vae = metrics
        .lines()
        .filter(|l| l.contains("\"model\":\"vae\""))
        .count();
    assert_eq!(vae, 5, "the VAE's losses kept");
    let dynamics = metrics
        .lines()
        .filter(|l| l.contains("\"model\":\"dynamics\""))
        .count();
    assert_eq!(
        dynamics, 3000,
        "the models' losses once, from the second run"
    );
    assert!(!state.exists() && !run_dir.join("checkpoints/offline-vae.bin").exists());
}

/// `--seeds` of Safe SLAC over a seed killed after a checkpoint: the sweep
/// resumes it (as `safepix resume`) rather than refusing its directory or
/// training it afresh, and writes the table.
#[test]
fn a_safe_slac_seed_sweep_resumes_a_killed_seed() {
    let dir = TempDir::new("faults-slac-sweep");
    let root = dir.path().join("sweep");
    let sets = ["slac.env_steps=12000", "slac.eval_every=100000"];
    let mut first = slac_smoke(&root.join("seed-1"), &sets);
    first.args(["--seed", "1"]);
    let mut run = Running::start(first);
    let run_line = run.wait_stderr(WATCHDOG, |l| l.starts_with("safepix: run "));
    let killed = run_id_of(&run_line);
    let state_file = root
        .join("seed-1")
        .join("checkpoints")
        .join("slac-state.json");
    let deadline = std::time::Instant::now() + WATCHDOG;
    while !state_file.exists() {
        assert!(std::time::Instant::now() < deadline, "no checkpoint");
        std::thread::sleep(Duration::from_millis(10));
    }
    kill_everything(&mut run);
    assert!(
        !root.join("seed-1").join("summary.json").exists(),
        "killed before the end"
    );
    age(killed);

    let mut cmd = slac_smoke(&root, &sets);
    cmd.args(["--seeds", "1..2"]);
    let mut sweep = Running::start(cmd);
    assert!(sweep.wait(WATCHDOG).success(), "{:?}", sweep.err_lines);
    let err = sweep.err_lines.join("\n");
    assert!(
        err.contains("seed-1 holds a stopped run of this configuration; resuming it (resume 1)"),
        "{err}"
    );
    let summary: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(root.join("seed-1").join("summary.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(summary["resumes"], 1, "{summary}");
    assert!(summary["env_steps"].as_u64().unwrap() >= 12_000);
    let table = sweep.json();
    assert_eq!(table["seeds"].as_array().map(Vec::len), Some(1), "{table}");
    assert_no_leftovers(killed);
}
