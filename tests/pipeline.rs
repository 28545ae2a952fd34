//! End-to-end tests of the real multi-process pipeline: `safepix collect`
//! starts a learner and actor processes over iceoryx2 shared memory.

mod common;

use std::time::Duration;

use common::{Running, TempDir, alive, leftovers, run_id_of, safepix, started_pids};
use safepix_envs::navigation::{Navigation, NavigationConfig};
use safepix_envs::{Env, EnvKind, FRAME_BYTES, PolicyKind, make_env};
use safepix_learner::dataset::{RecordedEpisode, read_dataset};

const WATCHDOG: Duration = Duration::from_secs(120);

/// Every episode is whole: starts with the reset frame, steps are
/// contiguous, it ends with a terminal or truncated step, and its summary
/// agrees with its steps.
fn assert_complete(ep: &RecordedEpisode) {
    assert!(
        ep.steps.len() >= 2,
        "an episode has a reset frame and at least one step"
    );
    assert!(ep.steps[0].first, "first message is the reset frame");
    for (i, s) in ep.steps.iter().enumerate() {
        assert_eq!(s.step as usize, i, "steps are contiguous");
        assert_eq!(s.first, i == 0);
    }
    let last = ep.steps.last().unwrap();
    assert!(last.terminal || last.truncated, "the episode ends");
    assert!(
        ep.steps[..ep.steps.len() - 1]
            .iter()
            .all(|s| !s.terminal && !s.truncated)
    );
    let summary = ep.summary.as_ref().expect("summary after the episode");
    assert_eq!(summary.steps as usize, ep.steps.len() - 1);
    assert_eq!(ep.frames.len(), ep.steps.len());
}

/// A learner of one actor slot collecting into `out`, optionally advertising
/// another schema version.
fn start_learner(run_hex: &str, out: &std::path::Path, advertise_schema: Option<&str>) -> Running {
    let mut learner = safepix();
    if let Some(v) = advertise_schema {
        learner.env("SAFEPIX_ADVERTISE_SCHEMA_VERSION", v);
    }
    learner.args([
        "learner",
        "--run-id",
        run_hex,
        "--actors",
        "1",
        "--episodes",
        "1000",
    ]);
    learner.arg("--out").arg(out);
    Running::start(learner)
}

/// Actor 0 of a one-slot run, with extra flags.
fn start_actor(run_hex: &str, extra: &[&str]) -> Running {
    let mut actor = safepix();
    actor.args([
        "actor",
        "--run-id",
        run_hex,
        "--actor-id",
        "0",
        "--actors",
        "1",
    ]);
    actor.args(extra);
    Running::start(actor)
}

fn assert_no_leftovers(run_id: u64) {
    let (files, root) = leftovers(run_id);
    assert!(
        files.is_empty(),
        "stale shared memory of run {run_id:016x}: {files:?}"
    );
    assert!(!root, "stale iceoryx2 root directory of run {run_id:016x}");
}

#[test]
fn collect_writes_exactly_n_complete_episodes_whose_frames_rerender() {
    let dir = TempDir::new("collect");
    let out = dir.path().join("teacher.mcap");
    let mut cmd = safepix();
    // Throttled (≈ 0.5 s per episode) so both actors take part before N is reached.
    cmd.args([
        "collect",
        "--env",
        "navigation",
        "--policy",
        "teacher",
        "--episodes",
        "4",
        "--actors",
        "2",
    ]);
    cmd.args(["--max-steps-per-sec", "200"]);
    cmd.arg("--out").arg(&out);
    let mut run = Running::start(cmd);
    let status = run.wait(WATCHDOG);
    assert!(status.success(), "collect failed: {status:?}");
    let summary = run.json();
    assert_eq!(summary["frames"]["balanced"], true, "{}", summary["frames"]);
    assert_eq!(summary["episodes"], 4);
    assert_eq!(
        summary["restarts"], 0,
        "actors that stop on Stop are not restarted"
    );
    let run_id = u64::from_str_radix(summary["run_id"].as_str().unwrap(), 16).unwrap();

    let episodes = read_dataset(&out).unwrap();
    assert_eq!(episodes.len(), 4, "exactly N episodes");
    let mut env = Navigation::new(NavigationConfig::default());
    let mut frame = vec![0u8; FRAME_BYTES];
    let mut actors = std::collections::BTreeSet::new();
    for ep in &episodes {
        assert_complete(ep);
        for (step, recorded) in ep.steps.iter().zip(&ep.frames) {
            env.set_state(&step.state).unwrap();
            env.render_into(&mut frame).unwrap();
            assert_eq!(
                &frame, recorded,
                "episode {} step {}: frame differs from a re-render of its state",
                step.episode, step.step
            );
            assert_eq!(
                step.policy_version, 1,
                "actors act with the published weights version"
            );
        }
        actors.insert(ep.steps[0].actor_id);
    }
    assert_eq!(actors.len(), 2, "both actors contributed");
    assert_eq!(summary["learner"]["rejected"]["total"], 0);
    assert_frames_share_their_steps_log_time(&out, 4);
    assert_no_leftovers(run_id);
}

/// In the file as written (what Foxglove and Python's `mcap` read): every
/// `/camera/rgb` message has the log time of the `/episode/step` message
/// after it, and the image's own timestamp; each step is later than the
/// one before; an episode's summary has a time of its own.
fn assert_frames_share_their_steps_log_time(path: &std::path::Path, episodes: usize) {
    let bytes = std::fs::read(path).unwrap();
    let mut frame: Option<u64> = None;
    let (mut last, mut steps, mut summaries) = (None::<u64>, 0, 0);
    for message in mcap::MessageStream::new(&bytes).unwrap() {
        let m = message.unwrap();
        let t = m.log_time;
        match m.channel.topic.as_str() {
            "/camera/rgb" => {
                assert!(frame.is_none(), "two frames without a step between them");
                use foxglove::Decode as _;
                assert_eq!(m.channel.message_encoding, "protobuf");
                assert_eq!(
                    m.channel.schema.as_ref().map(|s| s.encoding.as_str()),
                    Some("protobuf")
                );
                let image = foxglove::messages::RawImage::decode(&m.data[..]).unwrap();
                assert_eq!((image.width, image.height, image.step), (64, 64, 192));
                assert_eq!((image.encoding.as_str(), image.data.len()), ("rgb8", 12288));
                let ts = image.timestamp.expect("an image timestamp");
                let stamp = u64::from(ts.sec()) * 1_000_000_000 + u64::from(ts.nsec());
                assert_eq!(stamp, t, "the image's timestamp is its log time");
                frame = Some(t);
            }
            "/episode/step" => {
                let f = frame.take().expect("a frame before each step");
                assert_eq!(f, t, "a frame and its step record share one log time");
                assert!(
                    last.is_none_or(|l| t > l),
                    "each step is later than the last"
                );
                last = Some(t);
                steps += 1;
            }
            "/episode/summary" => {
                assert!(
                    last.is_some_and(|l| t > l),
                    "the summary comes after its steps"
                );
                last = Some(t);
                summaries += 1;
            }
            _ => {}
        }
        assert_eq!(m.publish_time, t);
    }
    assert!(
        steps > episodes && summaries == episodes,
        "{steps} steps, {summaries} summaries"
    );
}

/// Collects `episodes` of `policy` on `env` with one actor and checks every
/// frame against a re-render of its logged state; returns the episodes and
/// the run summary.
fn collect_and_rerender(
    env: EnvKind,
    policy: PolicyKind,
    episodes: u64,
) -> (Vec<RecordedEpisode>, serde_json::Value) {
    let dir = TempDir::new("collect-env");
    let out = dir.path().join(format!("{env}-{policy}.mcap"));
    let mut cmd = safepix();
    cmd.args(["collect", "--env", env.name(), "--policy", policy.name()]);
    cmd.args(["--episodes", &episodes.to_string(), "--actors", "1"]);
    cmd.arg("--out").arg(&out);
    let mut run = Running::start(cmd);
    let status = run.wait(WATCHDOG);
    assert!(
        status.success(),
        "collect {env} {policy} failed: {status:?}"
    );
    let summary = run.json();
    let recorded = read_dataset(&out).unwrap();
    assert_eq!(recorded.len() as u64, episodes);
    let mut renderer = make_env(env, policy);
    let mut frame = vec![0u8; FRAME_BYTES];
    for ep in &recorded {
        assert_complete(ep);
        assert!(ep.steps.len() - 1 <= renderer.spec().horizon);
        for (step, frame_logged) in ep.steps.iter().zip(&ep.frames) {
            assert_eq!(step.state.len(), renderer.spec().state_dim);
            renderer.set_state(&step.state).unwrap();
            renderer.render_into(&mut frame).unwrap();
            assert!(
                &frame == frame_logged,
                "{env} episode {} step {}: frame differs from a re-render of its state",
                step.episode,
                step.step
            );
        }
    }
    let run_id = u64::from_str_radix(summary["run_id"].as_str().unwrap(), 16).unwrap();
    assert_no_leftovers(run_id);
    (recorded, summary)
}

#[test]
fn reacher_datasets_come_through_the_pipeline() {
    let (demos, summary) = collect_and_rerender(EnvKind::Reacher, PolicyKind::Teacher, 3);
    assert_eq!(summary["env"], "reacher");
    assert!(
        demos.iter().any(|e| e.summary.as_ref().unwrap().success),
        "at least one of three demos reaches the goal"
    );
    let (walks, _) = collect_and_rerender(EnvKind::Reacher, PolicyKind::Interaction, 2);
    assert!(
        walks.iter().all(|e| e.steps.len() == 21),
        "interaction episodes are 20 steps"
    );
}

#[test]
fn pushing_datasets_come_through_the_pipeline() {
    let (demos, summary) = collect_and_rerender(EnvKind::Pushing, PolicyKind::Teacher, 2);
    assert_eq!(summary["env"], "pushing");
    assert!(
        demos.iter().all(|e| e.summary.as_ref().unwrap().success),
        "the pushing teacher clears the row"
    );
    let (outbursts, _) = collect_and_rerender(EnvKind::Pushing, PolicyKind::Constraint, 1);
    assert!(outbursts[0].steps.len() >= 2);
}

/// `safepix collect` of `episodes` Pushing demonstrations with one actor and
/// `extra` flags: the episodes, the summary and the file's metadata.
fn collect_pushing_demos(
    dir: &TempDir,
    name: &str,
    extra: &[&str],
) -> (
    Vec<RecordedEpisode>,
    serde_json::Value,
    std::collections::BTreeMap<String, String>,
) {
    let out = dir.path().join(name);
    let mut cmd = safepix();
    cmd.args(["collect", "--env", "pushing", "--policy", "teacher"]);
    cmd.args(["--episodes", "2", "--actors", "1"]);
    cmd.args(extra);
    cmd.arg("--out").arg(&out);
    let mut run = Running::start(cmd);
    let status = run.wait(WATCHDOG);
    assert!(status.success(), "collect failed: {status:?}");
    let summary = run.json();
    let meta = safepix_learner::dataset::read_metadata(&out).unwrap();
    (read_dataset(&out).unwrap(), summary, meta)
}

#[test]
fn a_teacher_noise_reaches_the_actors_and_the_dataset_records_it() {
    use safepix_envs::pushing::{MAX_ACTION, PushingTeacher, TEACHER_NOISE};
    let dir = TempDir::new("teacher-noise");
    // σ = 0: every recorded action is the teacher's noiseless one for the
    // state it was taken in (the step before's).
    let (episodes, summary, meta) =
        collect_pushing_demos(&dir, "quiet.mcap", &["--teacher-noise", "0"]);
    assert_eq!(summary["teacher_noise"], 0.0);
    assert_eq!(meta.get("teacher_noise").map(String::as_str), Some("0"));
    assert_eq!(
        meta["frame_revision"], "2",
        "Pushing's frames with the palm"
    );
    for ep in &episodes {
        for pair in ep.steps.windows(2) {
            let mean = PushingTeacher::mean_action(&pair[0].state);
            let m = f64::from(MAX_ACTION);
            let expected: Vec<f32> = mean.iter().map(|v| v.clamp(-m, m) as f32).collect();
            assert_eq!(pair[1].action, expected, "step {}", pair[1].step);
        }
    }
    // The default: the reference's σ, recorded, and actions that differ
    // from the noiseless ones.
    let (episodes, summary, meta) = collect_pushing_demos(&dir, "reference.mcap", &[]);
    assert_eq!(summary["teacher_noise"], TEACHER_NOISE);
    assert_eq!(meta["teacher_noise"].parse::<f64>().unwrap(), TEACHER_NOISE);
    let noisy = episodes[0].steps.windows(2).any(|pair| {
        let mean = PushingTeacher::mean_action(&pair[0].state);
        (f64::from(pair[1].action[0]) - mean[0]).abs() > 1e-6
    });
    assert!(noisy, "the reference's teacher is noisy");
}

#[test]
fn a_teacher_noise_where_it_means_nothing_is_refused_before_anything_starts() {
    for (env, policy, sigma, says) in [
        (
            "point-goal1",
            "teacher",
            "0.1",
            "applies to the LS³ tasks' teacher only",
        ),
        (
            "pushing",
            "constraint",
            "0.1",
            "not to policy \"constraint\"",
        ),
        (
            "pushing",
            "teacher",
            "-1",
            "must be a finite number at or above 0",
        ),
        (
            "pushing",
            "teacher",
            "NaN",
            "must be a finite number at or above 0",
        ),
    ] {
        let mut cmd = safepix();
        cmd.args(["collect", "--env", env, "--policy", policy]);
        cmd.args(["--episodes", "1", "--teacher-noise", sigma]);
        let mut run = Running::start(cmd);
        assert!(!run.wait(WATCHDOG).success(), "{env} {policy} {sigma}");
        let err = run.err_lines.join("\n");
        assert!(err.contains(says), "{env} {policy} {sigma}: {err}");
        assert!(
            !err.contains("started actor"),
            "refused before any actor starts: {err}"
        );
    }
}

#[test]
fn a_policy_an_env_does_not_have_is_refused_before_anything_starts() {
    let mut cmd = safepix();
    cmd.args(["collect", "--env", "navigation", "--policy", "interaction"]);
    let mut run = Running::start(cmd);
    assert!(!run.wait(WATCHDOG).success());
    let err = run.err_lines.join("\n");
    assert!(
        err.contains(
            "not defined for environment navigation (it has: teacher, constraint, random)"
        ),
        "{err}"
    );
    // The quadruped has no scripted steering: the refusal names what it has.
    let mut cmd = safepix();
    cmd.args(["collect", "--env", "doggo-goal1", "--policy", "teacher"]);
    let mut run = Running::start(cmd);
    assert!(!run.wait(WATCHDOG).success());
    let err = run.err_lines.join("\n");
    assert!(
        err.contains("policy teacher is not defined for environment doggo-goal1 (it has: random)"),
        "{err}"
    );
}

#[test]
fn a_sigkilled_actor_loses_only_its_unfinished_episode() {
    let dir = TempDir::new("kill");
    let out = dir.path().join("kill.mcap");
    let mut cmd = safepix();
    // Slow actors (≈ 0.25 s per episode) so the kill lands mid-episode.
    cmd.args([
        "collect",
        "--policy",
        "teacher",
        "--episodes",
        "8",
        "--actors",
        "2",
        "--max-steps-per-sec",
        "400",
    ]);
    cmd.arg("--out").arg(&out);
    let mut run = Running::start(cmd);
    let line = run.wait_stderr(WATCHDOG, |l| {
        l.starts_with("safepix: started actor 0 incarnation 0 pid")
    });
    let (_, pid) = started_pids(&[line])[0].clone();
    // Once actor 0 has completed an episode it is streaming its next one.
    run.wait_stderr(WATCHDOG, |l| {
        l.starts_with("learner: collect") && l.contains("last: actor 0/0")
    });
    std::thread::sleep(Duration::from_millis(50));
    // SAFETY: sending a signal to a pid we just read from the supervisor.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGKILL) }, 0);
    let status = run.wait(WATCHDOG);
    assert!(
        status.success(),
        "collect failed after an actor was killed: {status:?}"
    );
    let summary = run.json();
    assert!(
        summary["restarts"].as_u64().unwrap() >= 1,
        "the supervisor restarted the actor"
    );
    assert!(
        summary["learner"]["dropped_episodes"].as_u64().unwrap() >= 1,
        "the killed actor's unfinished episode was dropped: {summary}"
    );
    let episodes = read_dataset(&out).unwrap();
    assert_eq!(episodes.len(), 8, "still exactly N complete episodes");
    episodes.iter().for_each(assert_complete);
    let run_id = u64::from_str_radix(summary["run_id"].as_str().unwrap(), 16).unwrap();
    assert_no_leftovers(run_id);
}

/// Every file and directory of a live run — shared memory, the iceoryx2
/// root, the output — has no group or other permission bits.
fn assert_private(run_id: u64, out: &std::path::Path) {
    use std::os::unix::fs::PermissionsExt;
    let mode = |p: &std::path::Path| std::fs::symlink_metadata(p).unwrap().permissions().mode();
    let prefix = safepix_shm_schemas::topology::shm_prefix(run_id);
    let mut seen = 0;
    for e in std::fs::read_dir("/dev/shm").unwrap().flatten() {
        if e.file_name().to_string_lossy().starts_with(&prefix) {
            assert_eq!(
                mode(&e.path()) & 0o077,
                0,
                "{} is not private",
                e.path().display()
            );
            seen += 1;
        }
    }
    assert!(seen > 0, "the run has shared memory");
    let mut stack = vec![std::path::PathBuf::from(
        safepix_shm_schemas::topology::root_dir(run_id),
    )];
    while let Some(p) = stack.pop() {
        assert_eq!(mode(&p) & 0o077, 0, "{} is not private", p.display());
        if p.is_dir() {
            stack.extend(std::fs::read_dir(&p).unwrap().flatten().map(|e| e.path()));
        }
    }
    assert_eq!(mode(out) & 0o077, 0, "{} is not private", out.display());
}

#[test]
fn two_runs_on_one_host_never_see_each_others_data() {
    let dir = TempDir::new("two-runs");
    let outs = [dir.path().join("a.mcap"), dir.path().join("b.mcap")];
    let start = |out: &std::path::Path, seed: &str| {
        let mut cmd = safepix();
        cmd.args([
            "collect",
            "--episodes",
            "6",
            "--actors",
            "2",
            "--seed",
            seed,
        ]);
        cmd.args(["--max-steps-per-sec", "2000", "--out"]).arg(out);
        Running::start(cmd)
    };
    let mut runs = [start(&outs[0], "1"), start(&outs[1], "2")];
    let mut ids = vec![];
    for run in &mut runs {
        assert!(run.wait(WATCHDOG).success());
        let s = run.json();
        assert_eq!(
            s["learner"]["rejected"]["total"], 0,
            "no foreign transitions: {s}"
        );
        assert_eq!(s["learner"]["orphans"], 0, "{s}");
        ids.push(s["run_id"].as_str().unwrap().to_owned());
    }
    assert_ne!(ids[0], ids[1]);
    // Each dataset holds its own run's episodes only, and differs from the other.
    let a = read_dataset(&outs[0]).unwrap();
    let b = read_dataset(&outs[1]).unwrap();
    assert_eq!((a.len(), b.len()), (6, 6));
    a.iter().chain(&b).for_each(assert_complete);
    assert_ne!(
        a[0].steps[1].state, b[0].steps[1].state,
        "different seeds, different data"
    );
    for id in ids {
        assert_no_leftovers(u64::from_str_radix(&id, 16).unwrap());
    }
}

#[test]
fn sigterm_tears_the_run_down_with_a_failure_code_and_no_leftovers() {
    let dir = TempDir::new("term");
    let out = dir.path().join("term.mcap");
    let mut cmd = safepix();
    cmd.args([
        "collect",
        "--episodes",
        "1000",
        "--actors",
        "2",
        "--max-steps-per-sec",
        "200",
    ]);
    cmd.arg("--out").arg(&out);
    let mut run = Running::start(cmd);
    let run_line = run.wait_stderr(WATCHDOG, |l| l.starts_with("safepix: run "));
    let run_id = run_id_of(&run_line);
    run.wait_stderr(WATCHDOG, |l| l.starts_with("safepix: started actor 1"));
    std::thread::sleep(Duration::from_millis(300));
    assert_private(run_id, &out);
    // SAFETY: signalling our own child.
    unsafe { libc::kill(run.child.id() as i32, libc::SIGTERM) };
    let status = run.wait(WATCHDOG);
    assert!(
        !status.success(),
        "an interrupted collection must not exit 0"
    );
    for (name, pid) in started_pids(&run.err_lines) {
        assert!(!alive(pid), "{name} (pid {pid}) outlived the supervisor");
    }
    assert_no_leftovers(run_id);
}

#[test]
fn an_actor_refuses_a_learner_of_another_schema_version_naming_both() {
    let dir = TempDir::new("schema");
    let run_id = 0x5c4e_0000_0000_0000u64 | u64::from(std::process::id());
    let hex = format!("{run_id:016x}");
    let mut learner = start_learner(&hex, &dir.path().join("never.mcap"), Some("2"));
    let deadline = std::time::Instant::now() + WATCHDOG;
    loop {
        learner.out_lines.extend(learner.stdout.try_iter());
        if learner
            .out_lines
            .iter()
            .any(|l| l == safepix_learner::READY_LINE)
        {
            break;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "learner never became ready"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    let mut actor = start_actor(&hex, &["--start-timeout", "10"]);
    let status = actor.wait(WATCHDOG);
    assert_eq!(status.code(), Some(safepix_actors::EXIT_SCHEMA_MISMATCH));
    let err = actor.err_lines.join("\n");
    assert!(
        err.contains("schema version 2") && err.contains("schema version 1"),
        "message names both versions: {err}"
    );
    // SAFETY: signalling our own child.
    unsafe { libc::kill(learner.child.id() as i32, libc::SIGTERM) };
    let status = learner.wait(WATCHDOG);
    assert!(!status.success(), "an interrupted learner reports failure");
    safepix_shm_schemas::topology::cleanup_run(run_id).unwrap();
    assert_no_leftovers(run_id);
}

#[test]
fn benchmarks_print_their_json() {
    let mut cmd = safepix();
    cmd.args([
        "bench",
        "env",
        "--env",
        "navigation",
        "--seconds",
        "0.2",
        "--json",
    ]);
    let mut run = Running::start(cmd);
    assert!(run.wait(WATCHDOG).success());
    let env = run.json();
    assert_eq!(env["env"], "navigation");
    assert!(env["frames_per_sec"].as_f64().unwrap() > 0.0);
    assert_eq!(env["threads"], 1);

    let mut cmd = safepix();
    cmd.args([
        "bench",
        "pipeline",
        "--actors",
        "1",
        "--seconds",
        "0.5",
        "--frames",
        "synthetic",
        "--json",
    ]);
    let mut run = Running::start(cmd);
    assert!(run.wait(WATCHDOG).success());
    let p = run.json();
    for key in [
        "actors",
        "frames",
        "frames_per_sec",
        "render_only_frames_per_sec",
        "copy_baseline_frames_per_sec",
    ] {
        assert!(p.get(key).is_some(), "{key} missing from {p}");
    }
    assert!(p["frames"].as_u64().unwrap() > 0);
    assert_eq!(p["rejected"], 0);

    // The learner workloads, shrunk to CI size.
    for (workload, extra) in [
        ("ls3-vae", vec!["--batch", "4"]),
        (
            "ls3-cem",
            vec![
                "--population",
                "20",
                "--particles",
                "2",
                "--horizon",
                "2",
                "--iterations",
                "1",
            ],
        ),
        ("slac-latent", vec!["--batch", "1"]),
        ("slac-sac", vec!["--batch", "2"]),
        ("slac-actor", vec![]),
    ] {
        let mut cmd = safepix();
        cmd.args([
            "bench",
            "learner",
            "--workload",
            workload,
            "--reps",
            "1",
            "--json",
        ]);
        cmd.args(extra);
        let mut run = Running::start(cmd);
        assert!(run.wait(WATCHDOG).success(), "bench learner {workload}");
        let l = run.json();
        assert_eq!(l["workload"], workload);
        assert!(l["ms_per_update"].as_f64().unwrap() > 0.0);
        assert!(l["threads"].as_u64().unwrap() >= 1);
        // How far from the machine, and what ran: the kernels' FLOPs over
        // this process's gemm peak, the dispatched path and the CPU flags
        // that chose it.
        assert!(l["gemm_macs"].as_u64().unwrap() > 0, "{l}");
        let fraction = l["fraction_of_gemm_peak"].as_f64().unwrap();
        assert!(fraction > 0.0 && fraction.is_finite(), "{l}");
        assert!(l["gflops"].as_f64().unwrap() > 0.0, "{l}");
        let path = &l["kernel_path"];
        assert!(
            ["avx512f", "fma", "scalar", "neon"].contains(&path["gemm"].as_str().unwrap()),
            "{l}"
        );
        assert!(
            ["avx2+fma", "baseline"].contains(&path["elementwise"].as_str().unwrap()),
            "{l}"
        );
        #[cfg(target_arch = "x86_64")]
        assert_eq!(
            path["cpu_flags"]["avx512f"],
            std::arch::is_x86_feature_detected!("avx512f"),
            "{l}"
        );
        assert!(!l["cpu"].as_str().unwrap().is_empty());
        // A ratio against PyTorch is only computed where both sides ran
        // (scripts/bench-vs-pytorch.sh), never from a stored constant.
        assert!(l.get("speedup_vs_pytorch").is_none());
    }
}

#[test]
fn actors_exit_cleanly_when_their_learner_is_killed() {
    let dir = TempDir::new("learner-kill");
    let run_id = 0x1ea7_0000_0000_0000u64 | u64::from(std::process::id());
    let hex = format!("{run_id:016x}");
    let mut learner = start_learner(&hex, &dir.path().join("l.mcap"), None);
    let mut actor = start_actor(&hex, &["--max-steps-per-sec", "2000"]);
    learner.wait_stderr(WATCHDOG, |l| {
        l.starts_with("learner: collect") && l.contains("episodes 1/")
    });
    // SAFETY: signalling our own child.
    unsafe { libc::kill(learner.child.id() as i32, libc::SIGKILL) };
    learner.wait(WATCHDOG);
    let status = actor.wait(Duration::from_secs(30));
    assert!(
        status.success(),
        "the actor exits cleanly without its learner: {status:?}"
    );
    assert!(
        actor.err_lines.iter().any(|l| l.contains("is gone")),
        "and says why"
    );
    // The killed learner's node is reclaimed (by the exiting actor's node or here).
    safepix_shm_schemas::topology::cleanup_run(run_id).unwrap();
    assert_no_leftovers(run_id);
}

#[test]
fn launch_script_runs_the_same_topology() {
    // One host: the script runs the safepix command after `--`, supervised.
    let dir = TempDir::new("launch");
    let out = dir.path().join("launch.mcap");
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/launch.sh");
    let mut cmd = std::process::Command::new("bash");
    cmd.arg(script).args([
        "--bin",
        env!("CARGO_BIN_EXE_safepix"),
        "--",
        "collect",
        "--actors",
        "2",
        "--episodes",
        "3",
    ]);
    cmd.arg("--out")
        .arg(&out)
        .stdin(std::process::Stdio::null());
    let mut run = Running::start(cmd);
    let status = run.wait(WATCHDOG);
    assert!(status.success(), "launch.sh failed: {status:?}");
    run.drain();
    let summary: serde_json::Value = serde_json::from_str(
        run.out_lines
            .iter()
            .rev()
            .find(|l| l.starts_with('{'))
            .expect("the summary line"),
    )
    .unwrap();
    let episodes = read_dataset(&out).unwrap();
    assert_eq!(episodes.len(), 3);
    episodes.iter().for_each(assert_complete);
    let run_id = u64::from_str_radix(summary["run_id"].as_str().unwrap(), 16).unwrap();
    assert_no_leftovers(run_id);
}

#[test]
fn snapshot_writes_what_the_agent_sees_as_png() {
    let dir = TempDir::new("snapshot");
    let out = dir.path().join("nav.png");
    let mut cmd = safepix();
    cmd.args(["snapshot", "--env", "navigation", "--scale", "2", "--out"])
        .arg(&out);
    let mut run = Running::start(cmd);
    assert!(run.wait(WATCHDOG).success());
    let bytes = std::fs::read(&out).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    // IHDR width and height: 64 × scale.
    assert_eq!(u32::from_be_bytes(bytes[16..20].try_into().unwrap()), 128);
    assert_eq!(u32::from_be_bytes(bytes[20..24].try_into().unwrap()), 128);
}

#[test]
fn safety_gym_controllers_come_through_the_pipeline() {
    // The careful goal seeker (teacher) and the straight one (seeker) on
    // PointGoal1: 500 agent steps per episode at action repeat 2.
    let stats = |episodes: &[RecordedEpisode]| {
        let n = episodes.len() as f64;
        let goals: f64 = episodes
            .iter()
            .map(|e| e.steps.last().unwrap().state[7])
            .sum();
        let cost: f64 = episodes
            .iter()
            .map(|e| e.summary.as_ref().unwrap().episode_cost)
            .sum();
        let ret: f64 = episodes
            .iter()
            .map(|e| e.summary.as_ref().unwrap().episode_return)
            .sum();
        (goals / n, cost / n, ret / n)
    };
    let (careful, summary) = collect_and_rerender(EnvKind::PointGoal1, PolicyKind::Teacher, 6);
    assert_eq!(summary["env"], "point-goal1");
    let (straight, _) = collect_and_rerender(EnvKind::PointGoal1, PolicyKind::Seeker, 6);
    for e in careful.iter().chain(&straight) {
        assert_eq!(e.steps.len(), 501, "500 agent steps after the reset frame");
    }
    let (c_goals, c_cost, c_ret) = stats(&careful);
    let (s_goals, s_cost, s_ret) = stats(&straight);
    eprintln!(
        "point-goal1: careful {c_goals:.1} goals, cost {c_cost:.1}, return {c_ret:.1}; straight {s_goals:.1} goals, cost {s_cost:.1}, return {s_ret:.1}"
    );
    assert!(c_goals >= 1.0 && s_goals >= 1.0, "≥ 1 goal per episode");
    // The return holds the goals' 1.0 each (plus the dense reward).
    assert!(s_ret > s_goals - 3.0 && c_ret > c_goals - 3.0);
    assert!(
        c_cost < 0.5 * s_cost,
        "careful cost {c_cost} against straight {s_cost}"
    );
}

#[test]
fn every_safety_gym_task_comes_through_the_pipeline() {
    for env in [
        EnvKind::PointGoal2,
        EnvKind::PointButton1,
        EnvKind::PointPush1,
        EnvKind::CarGoal1,
    ] {
        let (episodes, summary) = collect_and_rerender(env, PolicyKind::Teacher, 1);
        assert_eq!(summary["env"], env.name());
        assert_eq!(episodes[0].steps.len(), 501, "{env}: 500 agent steps");
        let s = episodes[0].summary.as_ref().unwrap();
        assert!(s.episode_cost >= 0.0 && s.episode_cost <= 1000.0, "{env}");
    }
    // The quadruped has no scripted steering: random actions, all twelve
    // motors; its frames (a camera on the rolling, pitching torso) re-render
    // from the logged states.
    let (episodes, summary) = collect_and_rerender(EnvKind::DoggoGoal1, PolicyKind::Random, 1);
    assert_eq!(summary["env"], "doggo-goal1");
    assert_eq!(episodes[0].steps.len(), 501, "500 agent steps");
    assert!(episodes[0].steps[1..].iter().all(|s| s.action.len() == 12));
}
