//! A learner and two actors as threads of one process, over iceoryx2's
//! `local` services: the same loops as the processes (`learner::run_on`,
//! `actors::run_on`), with no process, supervisor or shared memory between
//! them. A smoke collection, then one smoke LS³ iteration on an offline
//! phase the binary trained.

mod common;

use std::path::Path;
use std::sync::mpsc;
use std::time::Duration;

use common::{TempDir, assert_no_leftovers, ls3_smoke};
use iceoryx2::prelude::local;
use safepix_actors::{ActorConfig, ActorReport, FrameSource, Ls3Acting, Transport};
use safepix_envs::{EnvKind, EnvOptions, PolicyKind};
use safepix_learner::dataset::read_dataset;
use safepix_learner::{LearnerConfig, LearnerReport, Mode};
use safepix_models::DeviceChoice;
use safepix_shm_schemas::SCHEMA_VERSION;

/// Longest any thread of a test may take.
const WATCHDOG: Duration = Duration::from_secs(300);

/// A run id no other test's run has.
fn fresh_run_id(salt: u64) -> u64 {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos() as u64;
    (u64::from(std::process::id()) << 32) ^ nanos ^ salt.rotate_left(48)
}

fn learner_config(run_id: u64, env_options: EnvOptions, mode: Mode) -> LearnerConfig {
    LearnerConfig {
        run_id,
        actors: 2,
        envs_per_actor: 1,
        env: EnvKind::Navigation,
        policy: PolicyKind::Teacher,
        teacher_noise: None,
        env_options,
        seed: 7,
        mode,
        advertised_schema: SCHEMA_VERSION,
        live: None,
    }
}

fn actor_config(
    run_id: u64,
    actor_id: u32,
    env_options: EnvOptions,
    ls3: Option<Ls3Acting>,
) -> ActorConfig {
    ActorConfig {
        run_id,
        actor_id,
        incarnation: 0,
        actors: 2,
        envs_per_actor: 1,
        env: EnvKind::Navigation,
        policy: PolicyKind::Teacher,
        teacher_noise: None,
        env_options,
        seed: 7,
        frames: FrameSource::Render,
        transport: Transport::Shm,
        max_seconds: None,
        max_steps_per_sec: None,
        start_timeout: Duration::from_secs(60),
        ls3,
        slac: None,
    }
}

/// Runs `f` on a thread of its own; its result, or a panic naming `what`
/// when it takes longer than the watchdog.
fn spawn<T: Send + 'static, E: Into<anyhow::Error> + Send + 'static>(
    what: &'static str,
    f: impl FnOnce() -> Result<T, E> + Send + 'static,
) -> impl FnOnce() -> T {
    let (tx, rx) = mpsc::channel();
    std::thread::Builder::new()
        .name(what.into())
        .spawn(move || {
            let _ = tx.send(f());
        })
        .unwrap();
    move || match rx.recv_timeout(WATCHDOG) {
        Ok(result) => {
            result.unwrap_or_else(|e| panic!("{what}: {:#}", Into::<anyhow::Error>::into(e)))
        }
        Err(e) => panic!("{what} did not finish within {WATCHDOG:?}: {e}"),
    }
}

/// A learner with `cfg` and two actors, each a thread: their reports.
fn run_in_process(
    cfg: LearnerConfig,
    actor: impl Fn(u32) -> ActorConfig,
) -> (LearnerReport, Vec<ActorReport>) {
    let learner = spawn("the learner", move || {
        safepix_learner::run_on::<local::Service>(&cfg)
    });
    let actors: Vec<_> = (0..2)
        .map(|i| {
            let cfg = actor(i);
            spawn("an actor", move || {
                safepix_actors::run_on::<local::Service>(&cfg)
            })
        })
        .collect();
    let report = learner();
    let actors = actors.into_iter().map(|join| join()).collect();
    (report, actors)
}

/// Every frame an actor sent was taken in by the learner, before or after
/// Stop, and none was dropped or refused.
fn assert_frames_close(report: &LearnerReport, actors: &[ActorReport]) {
    let sent: u64 = actors.iter().map(|a| a.frames).sum();
    assert_eq!(
        report.frames + report.frames_after_stop,
        sent,
        "learner {report:?}, actors {actors:?}"
    );
    assert_eq!(report.dropped_messages, 0, "{report:?}");
    assert_eq!(report.rejected.total, 0, "{report:?}");
    assert!(actors.iter().all(|a| a.send_failures == 0), "{actors:?}");
}

#[test]
fn a_learner_and_two_actors_in_one_process_collect_a_dataset() {
    let dir = TempDir::new("in-process-collect");
    let out = dir.path().join("navigation.mcap");
    let run_id = fresh_run_id(1);
    let options = EnvOptions::default();
    let mode = Mode::Collect {
        episodes: 6,
        out: out.clone(),
    };
    let (report, actors) = run_in_process(learner_config(run_id, options, mode), |i| {
        actor_config(run_id, i, options, None)
    });
    assert_eq!(report.episodes, 6, "{report:?}");
    assert!(!report.interrupted);
    // Both actors' frames are counted (one may join after the sixth
    // episode: a collection this small is over in a tenth of a second).
    assert_frames_close(&report, &actors);
    let episodes = read_dataset(&out).unwrap();
    assert_eq!(episodes.len(), 6);
    // The frames of episodes still open at the sixth were taken in, not written.
    let steps: usize = episodes.iter().map(|e| e.steps.len()).sum();
    assert!(
        steps > 0 && steps as u64 <= report.frames,
        "{steps} steps, {report:?}"
    );
    assert_no_leftovers(run_id);
}

/// `data.goal_ends_episode` of a run's config.toml (the actors build their
/// tasks as the run says).
fn env_options_of(run_dir: &Path) -> EnvOptions {
    let text = std::fs::read_to_string(run_dir.join("config.toml")).unwrap();
    let cfg: toml::Value = toml::from_str(&text).unwrap();
    let goal_ends_episode = cfg["data"]
        .get("goal_ends_episode")
        .and_then(toml::Value::as_bool)
        .unwrap_or(true);
    EnvOptions {
        goal_ends_episode,
        ..EnvOptions::default()
    }
}

#[test]
fn a_learner_and_two_planning_actors_in_one_process_run_an_ls3_iteration() {
    let dir = TempDir::new("in-process-ls3");
    let run_dir = dir.path().join("run");
    // The offline phase and a first iteration over the pipeline, as a user
    // runs it.
    let out = ls3_smoke(&run_dir, 1).output().unwrap();
    common::assert_success(&out);
    // The second iteration in one process: the learner resumes the run.
    let ls3_json = run_dir.join("ls3.json");
    let mut ls3: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&ls3_json).unwrap()).unwrap();
    ls3["iterations"] = 2.into();
    std::fs::write(&ls3_json, ls3.to_string()).unwrap();
    let run_id = fresh_run_id(2);
    let options = env_options_of(&run_dir);
    let mode = Mode::Ls3 {
        run_dir: run_dir.clone(),
        device: DeviceChoice::Cpu,
        resume: true,
    };
    let acting = Ls3Acting::load(&run_dir, DeviceChoice::Cpu).unwrap();
    let (report, actors) = run_in_process(learner_config(run_id, options, mode), |i| {
        actor_config(run_id, i, options, Some(acting))
    });
    assert!(!report.interrupted);
    assert_eq!(
        report.episodes, 4,
        "the second iteration's K = 4: {report:?}"
    );
    let ls3 = report.ls3.as_ref().expect("the LS³ summary");
    assert_eq!(ls3["iterations_done"], 2, "{ls3}");
    assert_frames_close(&report, &actors);
    assert!(
        actors.iter().all(|a| a.policy_version >= 2),
        "the actors planned with the trained networks: {actors:?}"
    );
    // Both iterations' episodes are in the run's metrics.
    let metrics = std::fs::read_to_string(run_dir.join("metrics.jsonl")).unwrap();
    let episodes = metrics
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|l| l["kind"] == "episode")
        .count();
    assert_eq!(episodes, 8, "{metrics}");
    assert_no_leftovers(run_id);
}
