//! The files of a run directory, in one place: every name a run writes or
//! reads (`RunDir`'s paths), crash-consistent writes ([`durable`]) and the
//! JSON helpers over them. The binary, the learner, the actors and the
//! models ask here; nothing else spells a run's file names.
//!
//! ```text
//! RUN_DIR/
//!   config.toml          the resolved configuration (`safepix train`)
//!   ls3.json | slac.json what the learner and every actor read (one per algorithm)
//!   metrics.jsonl        one line per episode, update, evaluation round
//!   run.mcap             every transition the learner received, and the metrics
//!   summary.json         the finished run (or, for LS³ until online, its offline phase)
//!   iterations.md        LS³: the table of its online iterations
//!   data/                LS³: the offline datasets (`<env>-<policy>.mcap`)
//!   online/              LS³: each iteration's counted episodes
//!   checkpoints/         policy-vN.bin, ls3-state.json / slac-state.json, …
//!   plots/               PNGs
//! ```

pub mod durable;
pub use durable::RunFileError;

use std::path::{Path, PathBuf};

/// The resolved configuration.
pub const CONFIG: &str = "config.toml";
/// LS³'s resolved configuration for the learner and the actors.
pub const LS3_RUN: &str = "ls3.json";
/// Safe SLAC's schedule for the learner and the actors.
pub const SLAC_SCHEDULE: &str = "slac.json";
/// The metrics lines.
pub const METRICS: &str = "metrics.jsonl";
/// The learner's record of the run.
pub const RUN_MCAP: &str = "run.mcap";
/// The finished run's summary.
pub const SUMMARY: &str = "summary.json";
/// LS³'s table of online iterations.
pub const ITERATIONS: &str = "iterations.md";
/// The checkpoint folder.
pub const CHECKPOINTS: &str = "checkpoints";
/// LS³'s resume state, in [`CHECKPOINTS`].
pub const LS3_STATE: &str = "ls3-state.json";
/// Safe SLAC's resume state, in [`CHECKPOINTS`].
pub const SLAC_STATE: &str = "slac-state.json";
/// The plots folder.
pub const PLOTS: &str = "plots";
/// LS³'s offline datasets folder (the default of `--data`).
pub const DATA: &str = "data";
/// LS³'s folder of online iterations' episodes.
pub const ONLINE: &str = "online";

/// The paths of one run directory.
#[derive(Debug, Clone, Copy)]
pub struct RunDir<'a>(pub &'a Path);

impl<'a> RunDir<'a> {
    pub fn at(dir: &'a Path) -> Self {
        Self(dir)
    }

    pub fn config(self) -> PathBuf {
        self.0.join(CONFIG)
    }

    pub fn ls3_run(self) -> PathBuf {
        self.0.join(LS3_RUN)
    }

    pub fn slac_schedule(self) -> PathBuf {
        self.0.join(SLAC_SCHEDULE)
    }

    pub fn metrics(self) -> PathBuf {
        self.0.join(METRICS)
    }

    pub fn run_mcap(self) -> PathBuf {
        self.0.join(RUN_MCAP)
    }

    pub fn summary(self) -> PathBuf {
        self.0.join(SUMMARY)
    }

    pub fn iterations(self) -> PathBuf {
        self.0.join(ITERATIONS)
    }

    pub fn checkpoints(self) -> PathBuf {
        self.0.join(CHECKPOINTS)
    }

    pub fn ls3_state(self) -> PathBuf {
        self.checkpoints().join(LS3_STATE)
    }

    pub fn slac_state(self) -> PathBuf {
        self.checkpoints().join(SLAC_STATE)
    }

    /// LS³'s policy snapshot of `version` (version 1: the offline phase's).
    pub fn policy(self, version: u64) -> PathBuf {
        self.checkpoints().join(policy_file(version))
    }

    /// A plot's path.
    pub fn plot(self, name: &str) -> PathBuf {
        self.0.join(PLOTS).join(name)
    }

    pub fn data(self) -> PathBuf {
        self.0.join(DATA)
    }

    pub fn online(self) -> PathBuf {
        self.0.join(ONLINE)
    }
}

/// The file name of LS³'s policy snapshot of `version`.
pub fn policy_file(version: u64) -> String {
    format!("policy-v{version}.bin")
}

/// The version of a policy snapshot's file name (`policy-v12.bin` → 12).
pub fn policy_version(name: &str) -> Option<u64> {
    name.strip_prefix("policy-v")?
        .strip_suffix(".bin")?
        .parse()
        .ok()
}

/// The files of a run directory a host of a cluster gets a copy of for its
/// actors (relative paths).
pub const ACTOR_FILES: [&str; 3] = [LS3_RUN, SLAC_SCHEDULE, "checkpoints/slac-state.json"];

/// Writes `value` as pretty JSON to `path`, durably (temporary file, sync,
/// rename).
pub fn write_json(path: &Path, value: &impl serde::Serialize) -> Result<(), RunFileError> {
    let text = serde_json::to_string_pretty(value).map_err(|source| RunFileError::Json {
        op: "serialize",
        path: path.to_owned(),
        source,
    })?;
    durable::write_file(path, (text + "\n").as_bytes())
}

/// The JSON file at `path`, parsed; either error names the file.
pub fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, RunFileError> {
    let text = std::fs::read_to_string(path).map_err(durable::io("read", path))?;
    serde_json::from_str(&text).map_err(|source| RunFileError::Json {
        op: "parse",
        path: path.to_owned(),
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_paths_and_the_policy_names_round_trip() {
        let run = RunDir::at(Path::new("/r"));
        assert_eq!(run.policy(12), Path::new("/r/checkpoints/policy-v12.bin"));
        assert_eq!(
            run.slac_state(),
            Path::new("/r/checkpoints/slac-state.json")
        );
        assert_eq!(policy_version(&policy_file(7)), Some(7));
        assert_eq!(policy_version("policy-vx.bin"), None);
        assert_eq!(policy_version("ls3-state.json"), None);
        assert_eq!(
            format!("{CHECKPOINTS}/{SLAC_STATE}"),
            ACTOR_FILES[2],
            "a host's copy of the Safe SLAC state"
        );
    }

    #[test]
    fn a_json_file_round_trips_and_a_bad_one_names_itself() {
        let dir = std::env::temp_dir().join(format!("safepix-run-dir-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join(SUMMARY);
        write_json(&path, &serde_json::json!({"a": 1})).unwrap();
        let back: serde_json::Value = read_json(&path).unwrap();
        assert_eq!(back["a"], 1);
        std::fs::write(&path, "{").unwrap();
        let e = format!("{:#}", read_json::<serde_json::Value>(&path).unwrap_err());
        assert!(e.contains("parse") && e.contains(SUMMARY), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
