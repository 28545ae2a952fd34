//! The load test (`scripts/load.sh`; not part of the default suite: it runs
//! for 10 minutes). 8 actors on this machine's cores train Safe SLAC at the
//! smoke sizes for `SAFEPIX_LOAD_SECONDS` (default 600) seconds of learner
//! time: no deadlock (the run ends on its own, in time), learner and actor
//! memory flat after the warm-up (RSS sampled every 5 s), every frame
//! accounted for (sent = received + refused + after Stop + failed sends).
//! Prints its figures as one JSON line.

mod common;

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use common::{Running, TempDir, leftovers, safepix, started_pids};

/// Resident set size of a live process, bytes.
fn rss(pid: i32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let kb: u64 = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))?
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()?;
    Some(kb * 1024)
}

#[test]
#[ignore = "10 minutes: run by scripts/load.sh"]
fn safe_slac_with_8_actors_stays_flat_and_accounts_for_every_frame() {
    let seconds: u64 = std::env::var("SAFEPIX_LOAD_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(600);
    let dir = TempDir::new("load-slac");
    let run_dir = dir.path().join("run");
    let mut cmd = safepix();
    cmd.args(["train", "--algo", "safe-slac", "--env", "point-goal1"]);
    cmd.args(["--preset", "smoke", "--actors", "8"]);
    cmd.args(["--set", "slac.env_steps=1000000000"]);
    cmd.args(["--set", "slac.eval_every=100000"]);
    cmd.args(["--set", "slac.log_every=100"]);
    cmd.arg("--set").arg(format!("slac.time_limit_s={seconds}"));
    cmd.arg("--run-dir").arg(&run_dir);
    let started = Instant::now();
    let mut run = Running::start(cmd);
    let warm_up = Duration::from_secs((seconds / 4).max(30));
    // pid → (name, samples of (seconds, rss))
    let mut samples: BTreeMap<i32, (String, Vec<(f64, u64)>)> = BTreeMap::new();
    let deadline = started + Duration::from_secs(seconds + 180);
    let status = loop {
        if let Some(s) = run.child.try_wait().unwrap() {
            break s;
        }
        assert!(
            Instant::now() < deadline,
            "deadlock: the run did not end in time"
        );
        run.drain();
        for (name, pid) in started_pids(&run.err_lines) {
            if let Some(r) = rss(pid) {
                samples
                    .entry(pid)
                    .or_insert_with(|| (name.clone(), vec![]))
                    .1
                    .push((started.elapsed().as_secs_f64(), r));
            }
        }
        std::thread::sleep(Duration::from_secs(5));
    };
    std::thread::sleep(Duration::from_millis(100));
    let _ = run.wait(Duration::from_secs(10));
    assert!(status.success(), "the load run failed: {status:?}");
    let summary = run.json();
    let frames = &summary["frames"];
    assert_eq!(
        frames["balanced"], true,
        "every frame accounted for: {frames}"
    );
    assert_eq!(summary["learner"]["rejected"]["total"], 0);

    // Flat: after the warm-up no process grows past 1.2 × its size at the
    // end of the warm-up + 32 MB.
    let mut figures = vec![];
    for (pid, (name, s)) in &samples {
        let at_warm = s
            .iter()
            .rev()
            .find(|(t, _)| *t <= warm_up.as_secs_f64())
            .map(|&(_, r)| r);
        let after: Vec<u64> = s
            .iter()
            .filter(|(t, _)| *t > warm_up.as_secs_f64())
            .map(|&(_, r)| r)
            .collect();
        let (Some(base), Some(&peak)) = (at_warm, after.iter().max()) else {
            continue; // a process that did not live through the warm-up
        };
        let bound = base + base / 5 + (32 << 20);
        assert!(
            peak <= bound,
            "{name} (pid {pid}) grew from {base} to {peak} bytes after the warm-up"
        );
        figures.push(serde_json::json!({
            "process": name,
            "rss_end_of_warmup_mb": base as f64 / 1e6,
            "rss_peak_after_mb": peak as f64 / 1e6,
            "rss_last_mb": *after.last().unwrap() as f64 / 1e6,
            "samples": s.len(),
        }));
    }
    assert!(figures.len() >= 9, "the learner and 8 actors were sampled");
    let report = serde_json::json!({
        "test": "load/safe-slac",
        "actors": 8,
        "seconds": started.elapsed().as_secs_f64(),
        "env_steps": summary["env_steps"],
        "episodes": summary["episodes"],
        "updates": summary["updates"],
        "updates_per_step_measured": summary["updates_per_step_measured"],
        "frames": frames,
        "processes": figures,
    });
    println!("{report}");
    let run_id = u64::from_str_radix(summary["learner"]["run_id"].as_str().unwrap(), 16).unwrap();
    let (files, root) = leftovers(run_id);
    assert!(files.is_empty() && !root, "stale shared memory: {files:?}");
}
