//! The load tests (`scripts/load.sh`; not part of the default suite: each
//! runs for 10 minutes). 8 actors on this machine's cores train Safe SLAC,
//! then LS³, at the smoke sizes for `SAFEPIX_LOAD_SECONDS` (default 600)
//! seconds of learner time: no deadlock (the run ends on its own, in time),
//! learner and actor memory flat after the warm-up (RSS sampled every 5 s;
//! LS³'s learner may grow by the data D gains, which it keeps by design),
//! every frame accounted for (sent = received + refused + after Stop +
//! failed sends). Each prints its figures as one JSON line.

mod common;

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use common::{Running, TempDir, assert_no_leftovers, safepix, started_pids, summary_run_id};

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

/// pid → (name, samples of (seconds since start, rss)).
type Samples = BTreeMap<i32, (String, Vec<(f64, u64)>)>;

/// Runs `cmd` to its end, sampling every process's RSS every 5 s; fails on a
/// run that does not end within `seconds` + 180 s (a deadlock), that fails,
/// whose frames do not balance, that refused a transition or that left
/// files behind. Its summary, the samples and when it started.
fn run_sampled(cmd: std::process::Command, seconds: u64) -> (serde_json::Value, Samples, Instant) {
    let started = Instant::now();
    let mut run = Running::start(cmd);
    let mut samples = Samples::new();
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
    assert_no_leftovers(summary_run_id(&summary));
    (summary, samples, started)
}

/// Flat: after `warm_up` no process grows past 1.2 × its size at the end of
/// the warm-up + 32 MB + what `allowance(name)` grants it by design. The
/// figures of every process that lived through the warm-up.
fn assert_flat(
    samples: &Samples,
    warm_up: Duration,
    allowance: impl Fn(&str) -> u64,
) -> Vec<serde_json::Value> {
    let mut figures = vec![];
    for (pid, (name, s)) in samples {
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
        let bound = base + base / 5 + (32 << 20) + allowance(name);
        assert!(
            peak <= bound,
            "{name} (pid {pid}) grew from {base} to {peak} bytes after the warm-up (bound {bound})"
        );
        figures.push(serde_json::json!({
            "process": name,
            "rss_end_of_warmup_mb": base as f64 / 1e6,
            "rss_peak_after_mb": peak as f64 / 1e6,
            "rss_last_mb": *after.last().unwrap() as f64 / 1e6,
            "bound_mb": bound as f64 / 1e6,
            "samples": s.len(),
        }));
    }
    assert!(figures.len() >= 9, "the learner and 8 actors were sampled");
    figures
}

fn load_seconds() -> u64 {
    std::env::var("SAFEPIX_LOAD_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(600)
}

#[test]
#[ignore = "10 minutes: run by scripts/load.sh"]
fn safe_slac_with_8_actors_stays_flat_and_accounts_for_every_frame() {
    let seconds = load_seconds();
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
    let (summary, samples, started) = run_sampled(cmd, seconds);
    let frames = &summary["frames"];
    let warm_up = Duration::from_secs((seconds / 4).max(30));
    let figures = assert_flat(&samples, warm_up, |_| 0);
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
}

/// Bytes an LS³ learner holds per transition of D: its frame (64×64 RGB)
/// and its latents (μ and log σ, 4-byte floats), labels and indices.
fn ls3_bytes_per_transition(latent: usize) -> u64 {
    (64 * 64 * 3 + 2 * 4 * latent + 64) as u64
}

#[test]
#[ignore = "10 minutes: run by scripts/load.sh"]
fn ls3_with_8_actors_grows_only_by_its_data_and_accounts_for_every_frame() {
    let seconds = load_seconds();
    let dir = TempDir::new("load-ls3");
    let run_dir = dir.path().join("run");
    let mut cmd = safepix();
    cmd.args(["train", "--algo", "ls3", "--env", "navigation"]);
    cmd.args(["--preset", "smoke", "--actors", "8"]);
    cmd.args(["--iterations", "100000", "--episodes-per-iteration", "4"]);
    cmd.arg("--set").arg(format!("time_limit_s={seconds}"));
    cmd.arg("--run-dir").arg(&run_dir);
    let (summary, samples, started) = run_sampled(cmd, seconds);
    let frames = &summary["frames"];
    let ls3 = &summary["learner"]["ls3"];
    assert_eq!(ls3["timed_out"], true, "{ls3}");
    // LS³ keeps D, so its learner grows by design: by what D gained after the
    // warm-up, read from the update lines of metrics.jsonl.
    let warm_up = Duration::from_secs((seconds / 4).max(30));
    let updates: Vec<(f64, u64)> = std::fs::read_to_string(run_dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|l| l["kind"] == "update")
        .map(|l| {
            (
                l["seconds_since_start"].as_f64().unwrap_or(0.0),
                l["transitions"].as_u64().unwrap(),
            )
        })
        .collect();
    let total = ls3["data_transitions"].as_u64().unwrap();
    // The update lines carry the learner's clock, which starts a few seconds
    // after the test's: the data counted at the warm-up may include a few
    // seconds more than the sample there saw, which the 32 MB slack covers.
    let at_warm = updates
        .iter()
        .filter(|(t, _)| *t <= warm_up.as_secs_f64())
        .map(|&(_, n)| n)
        .max()
        .unwrap_or(0);
    let latent = 32;
    let grown = (total - at_warm) * ls3_bytes_per_transition(latent);
    let figures = assert_flat(&samples, warm_up, |name| {
        if name == "learner" {
            grown + grown / 2
        } else {
            0
        }
    });
    let report = serde_json::json!({
        "test": "load/ls3",
        "actors": 8,
        "seconds": started.elapsed().as_secs_f64(),
        "env_steps_counted": ls3["env_steps"],
        "episodes_online": ls3["episodes_online"],
        "stale_episodes": ls3["stale_episodes"],
        "iterations": ls3["iterations_done"],
        "data_transitions": total,
        "data_transitions_at_warm_up": at_warm,
        "data_growth_mb": grown as f64 / 1e6,
        "episodes_stored": summary["learner"]["episodes"],
        "frames": frames,
        "processes": figures,
    });
    println!("{report}");
}
