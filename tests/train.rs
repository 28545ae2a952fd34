//! The LS³ training loop over real processes: `safepix train --preset smoke`
//! runs the offline phase, then a learner in `ls3` mode with two planning
//! actors for two iterations of K = 2, and leaves a complete run directory.

mod common;

use std::time::Duration;

use common::{Running, TempDir, leftovers, safepix};
use safepix_learner::dataset::read_dataset;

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
    for f in ["config.json", "ls3.json"] {
        assert!(run_dir.join(f).exists(), "{f}");
    }
    let run_id = u64::from_str_radix(summary["learner"]["run_id"].as_str().unwrap(), 16).unwrap();
    let (files, root) = leftovers(run_id);
    assert!(files.is_empty() && !root, "stale shared memory: {files:?}");
}
