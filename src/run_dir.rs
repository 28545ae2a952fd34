//! Which directory a new run writes to, so that no run is ever overwritten.
//!
//! A directory that holds a training run (finished, or stopped at a
//! checkpoint) is never written by a new one. With `--run-dir` given the
//! command refuses and names `safepix resume`; with the default directory
//! the new run goes to the first of `DIR-2`, `DIR-3`, … that holds none,
//! and says so. LS³ and Safe SLAC follow the same rule, so pasting the
//! README's examples in order works and re-running `cargo run --release`
//! starts a second default job beside the first.

use std::path::{Path, PathBuf};

use safepix_run_dir::{RunDir, read_json};

/// What a run directory holds that a new run must not overwrite, in words
/// (`None`: nothing, or only an LS³ offline phase a training run may reuse).
pub fn held_run(dir: &Path) -> Option<&'static str> {
    let run = RunDir::at(dir);
    let summary: Option<serde_json::Value> = read_json(&run.summary()).ok();
    if summary.is_some_and(|s| s["phase"] != "offline") {
        Some("a finished training run")
    } else if run.ls3_state().exists() || run.slac_state().exists() {
        Some("a stopped training run")
    } else if run.slac_schedule().exists() && run.metrics().exists() {
        // A Safe SLAC run killed before its first checkpoint: nothing to
        // resume, but its metrics are someone's.
        Some("a Safe SLAC run's metrics")
    } else {
        None
    }
}

/// The directory a new run writes to: `given` (`--run-dir`), refused when
/// it holds a run, or the first free one of `default`, `default-2`, ….
pub fn for_new_run(given: Option<&Path>, default: PathBuf) -> anyhow::Result<PathBuf> {
    if let Some(dir) = given {
        if let Some(what) = held_run(dir) {
            anyhow::bail!(
                "{} holds {what}; nothing was changed. `safepix resume --run-dir {}` continues a stopped run \
                 (LS³: `--iterations U` runs a finished one on); pass another --run-dir for a new run",
                dir.display(),
                dir.display()
            );
        }
        return Ok(dir.to_owned());
    }
    let Some(what) = held_run(&default) else {
        return Ok(default);
    };
    let beside = (2..)
        .map(|k| PathBuf::from(format!("{}-{k}", default.display())))
        .find(|d| held_run(d).is_none())
        .expect("an unbounded search finds a free directory");
    eprintln!(
        "safepix: {} holds {what}; this run goes to {} (`--run-dir` picks another)",
        default.display(),
        beside.display()
    );
    Ok(beside)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> PathBuf {
        let dir =
            std::env::temp_dir().join(format!("safepix-run-dir-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    fn finish(dir: &Path) {
        std::fs::create_dir_all(dir).unwrap();
        std::fs::write(
            RunDir::at(dir).summary(),
            r#"{"algo":"ls3","episodes_online":4}"#,
        )
        .unwrap();
    }

    #[test]
    fn a_default_directory_holding_a_run_moves_the_new_run_beside_it() {
        let root = tmp("default");
        let default = root.join("ls3-navigation-quick-s0");
        assert_eq!(
            for_new_run(None, default.clone()).unwrap(),
            default,
            "an empty one is used"
        );
        // An offline phase alone is reusable, not a run to keep.
        std::fs::create_dir_all(&default).unwrap();
        std::fs::write(RunDir::at(&default).summary(), r#"{"phase":"offline"}"#).unwrap();
        assert_eq!(for_new_run(None, default.clone()).unwrap(), default);
        finish(&default);
        let second = root.join("ls3-navigation-quick-s0-2");
        assert_eq!(for_new_run(None, default.clone()).unwrap(), second);
        // A stopped run counts as much as a finished one.
        std::fs::create_dir_all(RunDir::at(&second).checkpoints()).unwrap();
        std::fs::write(RunDir::at(&second).slac_state(), "{}").unwrap();
        assert_eq!(
            for_new_run(None, default.clone()).unwrap(),
            root.join("ls3-navigation-quick-s0-3")
        );
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn a_given_directory_holding_a_run_is_refused_and_left_as_it_was() {
        let root = tmp("given");
        let dir = root.join("run");
        finish(&dir);
        let before = std::fs::read(RunDir::at(&dir).summary()).unwrap();
        let err = for_new_run(Some(&dir), root.join("unused"))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("holds a finished training run")
                && err.contains("safepix resume --run-dir")
                && err.contains("another --run-dir"),
            "{err}"
        );
        assert_eq!(std::fs::read(RunDir::at(&dir).summary()).unwrap(), before);
        // A Safe SLAC run killed in its warm-up has metrics but no checkpoint.
        let slac = root.join("slac");
        std::fs::create_dir_all(&slac).unwrap();
        std::fs::write(RunDir::at(&slac).slac_schedule(), "{}").unwrap();
        assert!(for_new_run(Some(&slac), root.join("unused")).is_ok());
        std::fs::write(RunDir::at(&slac).metrics(), "{}\n").unwrap();
        assert!(for_new_run(Some(&slac), root.join("unused")).is_err());
        std::fs::remove_dir_all(&root).unwrap();
    }
}
