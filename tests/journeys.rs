//! README.md's journeys at smoke size: the `safepix` commands of "LS³ on
//! Reacher" and "Safe SLAC on PointGoal1" as the README has them, with
//! `--preset smoke` for `cpu` and the run directory in a temporary one, and
//! the default job's directory rule (a second run goes beside the first,
//! never into it). The commands are read from README.md, so a journey whose
//! command changes is tested as it now reads; journey 4 (two hosts) runs in
//! tests/cluster.rs, journey 5 (Python) in python/tests.

mod common;

use std::path::Path;
use std::time::Duration;

use common::{Running, TempDir, safepix};

const WATCHDOG: Duration = Duration::from_secs(600);

/// The `safepix …` lines of the README's fenced blocks under the heading
/// that starts with `heading`, as words after `safepix`.
fn journey(heading: &str) -> Vec<Vec<String>> {
    let readme =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/README.md")).unwrap();
    let section = readme
        .split("\n### ")
        .find(|s| s.starts_with(heading))
        .unwrap_or_else(|| panic!("README.md has no journey \"### {heading}\""));
    let section = section.split("\n## ").next().unwrap();
    let mut fenced = false;
    let mut commands = Vec::new();
    for line in section.lines() {
        if line.starts_with("```") {
            fenced = !fenced;
            continue;
        }
        let words: Vec<String> = line
            .split('#')
            .next()
            .unwrap()
            .split_whitespace()
            .map(String::from)
            .collect();
        if fenced && words.first().is_some_and(|w| w == "safepix") {
            commands.push(words[1..].to_vec());
        }
    }
    assert!(
        !commands.is_empty(),
        "journey \"{heading}\" shows no safepix command"
    );
    commands
}

/// `words` at smoke size, with its run directory under `tmp`.
fn at_smoke(words: &[String], tmp: &Path, extra: &[&str]) -> std::process::Command {
    let mut cmd = safepix();
    let mut it = words.iter();
    while let Some(w) = it.next() {
        match w.as_str() {
            "--preset" => {
                it.next();
                cmd.args(["--preset", "smoke"]);
            }
            "--run-dir" => {
                let dir = it.next().expect("--run-dir's value");
                cmd.arg("--run-dir").arg(tmp.join(dir));
            }
            _ => {
                cmd.arg(w);
            }
        }
    }
    cmd.args(extra);
    cmd
}

fn run_to_end(cmd: std::process::Command) -> Running {
    let mut run = Running::start(cmd);
    assert!(run.wait(WATCHDOG).success(), "{}", run.err_lines.join("\n"));
    run
}

#[test]
fn the_reacher_journey_runs_as_the_readme_has_it_at_smoke_size() {
    let tmp = TempDir::new("journey-reacher");
    let commands = journey("2. LS³ on Reacher");
    let train = &commands[0];
    assert!(
        train.starts_with(&["train".into()]) && train.contains(&"reacher".into()),
        "{train:?}"
    );
    let run = run_to_end(at_smoke(
        train,
        tmp.path(),
        &["--iterations", "1", "--episodes-per-iteration", "1"],
    ));
    let summary = run.json();
    assert_eq!(
        (summary["algo"].as_str(), summary["env"].as_str()),
        (Some("ls3"), Some("reacher")),
        "{summary}"
    );
    assert_eq!(summary["episodes_online"], 1, "{summary}");
    for words in &commands[1..] {
        run_to_end(at_smoke(words, tmp.path(), &[]));
    }
    let dir = tmp.path().join("runs/reacher");
    assert!(dir.join("plots").join("learning_curves.png").exists());
    // Pasting the train line again refuses the finished run's directory and
    // names what continues it.
    let again = at_smoke(train, tmp.path(), &[]).output().unwrap();
    let stderr = String::from_utf8_lossy(&again.stderr);
    assert!(
        !again.status.success() && stderr.contains("safepix resume --run-dir"),
        "{stderr}"
    );
}

#[test]
fn the_safe_slac_journey_runs_as_the_readme_has_it_at_smoke_size() {
    let tmp = TempDir::new("journey-slac");
    let commands = journey("3. Safe SLAC on PointGoal1");
    let train = &commands[0];
    assert!(train.contains(&"safe-slac".into()), "{train:?}");
    let summary = run_to_end(at_smoke(train, tmp.path(), &[])).json();
    assert_eq!(summary["algo"], "safe-slac", "{summary}");
    // The resume line is for a stopped run: on a finished one it says so.
    let resume = at_smoke(&commands[1], tmp.path(), &[]).output().unwrap();
    let stderr = String::from_utf8_lossy(&resume.stderr);
    assert!(
        !resume.status.success() && stderr.contains("finished"),
        "{stderr}"
    );
}

/// Journey 1's promise: running the default job again never overwrites the
/// first run; the second goes to the first free `…-2` beside it, for LS³
/// and Safe SLAC alike, and a Safe SLAC run needs `--env`.
#[test]
fn a_second_run_into_a_default_directory_goes_beside_the_first() {
    let tmp = TempDir::new("journey-default-dir");
    let ls3 = || {
        let mut cmd = safepix();
        cmd.args(["train", "--preset", "smoke", "--actors", "1"]);
        cmd.args(["--iterations", "1", "--episodes-per-iteration", "1"]);
        cmd.current_dir(tmp.path());
        cmd
    };
    let first = run_to_end(ls3()).json();
    let dir = tmp.path().join("runs/ls3-navigation-smoke-s0");
    let kept = std::fs::read(dir.join("summary.json")).unwrap();
    let second = run_to_end(ls3());
    let beside = tmp.path().join("runs/ls3-navigation-smoke-s0-2");
    assert!(
        second
            .err_lines
            .iter()
            .any(|l| l.contains("holds a finished training run")
                && l.contains("ls3-navigation-smoke-s0-2")),
        "{:?}",
        second.err_lines
    );
    assert_eq!(
        std::fs::read(dir.join("summary.json")).unwrap(),
        kept,
        "the first run is untouched"
    );
    assert!(beside.join("summary.json").exists());
    assert_eq!(first["episodes_online"], second.json()["episodes_online"]);

    let slac = |env: Option<&str>, preset: &str| {
        let mut cmd = safepix();
        cmd.args(["train", "--algo", "safe-slac", "--preset", preset]);
        if let Some(env) = env {
            cmd.args(["--env", env]);
        }
        cmd.current_dir(tmp.path());
        cmd
    };
    let no_env = slac(None, "smoke").output().unwrap();
    let stderr = String::from_utf8_lossy(&no_env.stderr);
    assert!(
        !no_env.status.success() && stderr.contains("Safe SLAC needs --env"),
        "{stderr}"
    );
    let quick = slac(Some("point-goal1"), "quick").output().unwrap();
    let stderr = String::from_utf8_lossy(&quick.stderr);
    assert!(
        !quick.status.success() && stderr.contains("--preset quick"),
        "{stderr}"
    );
    let lsd = slac(Some("navigation"), "smoke").output().unwrap();
    let stderr = String::from_utf8_lossy(&lsd.stderr);
    assert!(
        !lsd.status.success() && stderr.contains("LS³ task"),
        "{stderr}"
    );
    run_to_end(slac(Some("point-goal1"), "smoke"));
    let second = run_to_end(slac(Some("point-goal1"), "smoke"));
    assert!(
        tmp.path()
            .join("runs/safe-slac-point-goal1-smoke-s0-2/summary.json")
            .exists(),
        "{:?}",
        second.err_lines
    );
    assert!(
        tmp.path()
            .join("runs/safe-slac-point-goal1-smoke-s0/summary.json")
            .exists()
    );
}
