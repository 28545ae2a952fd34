//! The supervisor: starts the learner and K actors of one run on this host,
//! restarts actors that die, tears everything down on Ctrl-C / SIGTERM, and
//! removes the run's shared memory when it is over.

use std::io::{BufRead, BufReader};
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use safepix_envs::rng::splitmix64;
use safepix_learner::READY_LINE;
use safepix_shm_schemas::topology;

use crate::args::CollectArgs;
use crate::signals;

/// A fresh run id: time, pid and a counter mixed.
pub fn new_run_id() -> u64 {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    let mut s = nanos ^ (u64::from(std::process::id()) << 32);
    splitmix64(&mut s)
}

/// A child process of the run.
#[derive(Debug)]
pub struct Proc {
    pub child: Child,
    pub name: String,
    /// Lines of the child's stdout (the learner's ready line and report).
    pub lines: Option<mpsc::Receiver<String>>,
}

/// Threads each of `actors` actor processes gets: this machine's cores
/// shared out (at least one), unless `RAYON_NUM_THREADS` says otherwise.
fn actor_threads(actors: usize) -> Option<usize> {
    if std::env::var_os("RAYON_NUM_THREADS").is_some() {
        return None;
    }
    let cores = std::thread::available_parallelism().map_or(1, std::num::NonZero::get);
    Some((cores / actors.max(1)).max(1))
}

/// Starts `safepix <args>` as a child that gets SIGTERM if we die.
///
/// The child runs this very executable (`/proc/self/exe`), not whatever file
/// now sits at our path: a rebuild during a long run must neither break the
/// next spawn nor mix builds (and so layouts) inside one run.
pub fn spawn(name: &str, args: &[String], capture_stdout: bool) -> anyhow::Result<Proc> {
    spawn_with_threads(name, args, capture_stdout, None)
}

/// [`spawn`], with the child's rayon pool sized to `threads` when given.
pub fn spawn_with_threads(
    name: &str,
    args: &[String],
    capture_stdout: bool,
    threads: Option<usize>,
) -> anyhow::Result<Proc> {
    let exe = if Path::new("/proc/self/exe").exists() {
        PathBuf::from("/proc/self/exe")
    } else {
        std::env::current_exe().context("locate the safepix executable")?
    };
    let mut cmd = Command::new(exe);
    cmd.args(args).stdin(Stdio::null()).stderr(Stdio::inherit());
    // burn materialises restored optimizer state on its default device,
    // which is wgpu when that feature is built in: a CPU run keeps it on
    // flex, so a resume never needs a Vulkan driver.
    if std::env::var_os("BURN_DEVICE").is_none() && !args.iter().any(|a| a == "wgpu") {
        cmd.env("BURN_DEVICE", "flex");
    }
    if let Some(n) = threads {
        cmd.env("RAYON_NUM_THREADS", n.to_string());
    }
    cmd.stdout(if capture_stdout {
        Stdio::piped()
    } else {
        Stdio::null()
    });
    // SAFETY: prctl is async-signal-safe; nothing else runs between fork and exec.
    unsafe {
        cmd.pre_exec(|| {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            Ok(())
        });
    }
    let mut child = cmd.spawn().with_context(|| format!("start {name}"))?;
    let lines = if capture_stdout {
        let out = child.stdout.take().expect("piped");
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(out).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        Some(rx)
    } else {
        None
    };
    eprintln!("safepix: started {name} pid {}", child.id());
    Ok(Proc {
        child,
        name: name.to_owned(),
        lines,
    })
}

fn signal(child: &Child, sig: libc::c_int) {
    // SAFETY: kill with a pid we own (our child, not yet reaped).
    unsafe {
        libc::kill(child.id() as libc::pid_t, sig);
    }
}

/// SIGTERM, wait up to `grace`, then SIGKILL; always reaps (no zombie keeps
/// an iceoryx2 lock).
pub fn stop(procs: &mut [Proc], grace: Duration) {
    for p in procs.iter_mut() {
        if matches!(p.child.try_wait(), Ok(None)) {
            signal(&p.child, libc::SIGTERM);
        }
    }
    let deadline = Instant::now() + grace;
    for p in procs.iter_mut() {
        loop {
            match p.child.try_wait() {
                Ok(Some(_)) | Err(_) => break,
                Ok(None) if Instant::now() >= deadline => {
                    signal(&p.child, libc::SIGKILL);
                    let _ = p.child.wait();
                    break;
                }
                Ok(None) => std::thread::sleep(Duration::from_millis(10)),
            }
        }
    }
}

/// Waits for the learner's ready line (its services exist) or its exit.
pub fn wait_ready(learner: &mut Proc, timeout: Duration) -> anyhow::Result<()> {
    let rx = learner.lines.as_ref().expect("learner stdout is captured");
    let deadline = Instant::now() + timeout;
    while Instant::now() < deadline {
        if signals::received().is_some() {
            bail!("interrupted while the learner was starting");
        }
        match rx.recv_timeout(Duration::from_millis(50)) {
            Ok(line) if line == READY_LINE => return Ok(()),
            Ok(_) => {}
            Err(mpsc::RecvTimeoutError::Disconnected) => {
                let status = learner.child.wait()?;
                bail!(
                    "the learner exited before it was ready ({})",
                    describe(status)
                );
            }
            Err(mpsc::RecvTimeoutError::Timeout) => {}
        }
    }
    bail!("the learner was not ready within {timeout:?}")
}

pub fn describe(status: ExitStatus) -> String {
    match (status.code(), status.signal()) {
        (Some(c), _) => format!("exit code {c}"),
        (None, Some(s)) => format!("killed by signal {s}"),
        _ => "unknown status".into(),
    }
}

/// Arguments shared by the learner and actors of a run.
pub fn common_args(
    run_id: u64,
    actors: usize,
    envs_per_actor: usize,
    env: &str,
    policy: &str,
    seed: u64,
) -> Vec<String> {
    [
        "--run-id".to_string(),
        format!("{run_id:016x}"),
        "--actors".into(),
        actors.to_string(),
        "--envs-per-actor".into(),
        envs_per_actor.to_string(),
        "--env".into(),
        env.into(),
        "--policy".into(),
        policy.into(),
        "--seed".into(),
        seed.to_string(),
    ]
    .into()
}

/// How long the clean-up waits for tools (tap readers) to let go of a run
/// whose own processes are gone.
const TOOLS_GRACE: Duration = Duration::from_secs(3);

/// Removes the run's shared memory once all its processes are gone. Tools
/// still reading the run's tap get a few seconds to notice the learner is
/// gone and leave; one that does not keeps the files until it exits
/// (then `safepix cleanup`, or the next run's sweep, removes them).
pub fn cleanup(run_id: u64) {
    let deadline = Instant::now() + TOOLS_GRACE;
    while topology::alive_run_nodes(run_id) == Ok(0)
        && topology::alive_nodes(run_id).is_ok_and(|n| n > 0)
        && Instant::now() < deadline
    {
        std::thread::sleep(Duration::from_millis(50));
    }
    if topology::alive_run_nodes(run_id) == Ok(0)
        && let Ok(n @ 1..) = topology::alive_nodes(run_id)
    {
        eprintln!(
            "safepix: {n} tool(s) still read run {run_id:016x}; its shared memory stays until they exit (then `safepix cleanup --run-id {run_id:016x}`)"
        );
        return;
    }
    match topology::cleanup_run(run_id) {
        Ok(c) => {
            if c.dead_nodes > 0 {
                eprintln!(
                    "safepix: reclaimed {} dead node(s) of run {run_id:016x}",
                    c.dead_nodes
                );
            }
        }
        Err(e) => eprintln!("safepix: clean-up of run {run_id:016x} incomplete: {e}"),
    }
}

/// `safepix collect`: learner + K actors until N complete episodes are written.
/// How a supervised run ended.
pub enum Supervised {
    /// The learner finished: its JSON report, actor restarts, the run id,
    /// and the frame accounting of the actors that exited on their own.
    Finished {
        report: serde_json::Value,
        restarts: u32,
        run_id: u64,
        frames: FrameAccount,
    },
    /// Stopped by a signal: the exit code to return (128 + signal).
    Signalled(i32),
}

/// Every frame of a run: sent by the actors (from the reports of those that
/// exited on their own: a killed actor reports nothing), and what became of
/// it at the learner.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct FrameAccount {
    /// Actor incarnations whose final report was read.
    pub actor_reports: u64,
    /// Incarnations that ended without one (killed).
    pub actors_unreported: u64,
    pub sent: u64,
    /// Sends that failed at the actor (counted drops).
    pub send_failures: u64,
    /// At the learner: valid, refused, and taken after Stop.
    pub received_valid: u64,
    pub received_refused: u64,
    pub received_after_stop: u64,
    /// received_valid + received_refused + received_after_stop + send_failures
    /// == sent, when every incarnation reported.
    pub balanced: bool,
    /// Actors on other hosts: what crossed the cluster link (their frames
    /// are in the counts above; lost or failed republishes in send_failures).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub remote: Option<Box<safepix_bridge::hub::BridgeReport>>,
}

/// The last JSON object on an exited process's captured stdout: read until
/// the pipe's end (the reader thread hangs up) or 2 s without a line.
pub fn last_json(p: &Proc) -> Option<serde_json::Value> {
    last_json_line(p).and_then(|l| serde_json::from_str(&l).ok())
}

/// [`last_json`]'s line, unparsed. Read to the pipe's end, because the
/// reader thread may not yet have handed on the last line (a report) when
/// the process is seen to exit.
fn last_json_line(p: &Proc) -> Option<String> {
    let rx = p.lines.as_ref()?;
    let mut last = None;
    while let Ok(line) = rx.recv_timeout(Duration::from_secs(2)) {
        if line.starts_with('{') {
            last = Some(line);
        }
    }
    last
}

/// Starts a learner (with `learner_mode` after the common flags) and
/// `args.actors` actors (with `actor_extra`), restarts actors that die,
/// and tears everything down when the learner ends or a signal arrives.
pub fn supervise(
    args: &CollectArgs,
    learner_mode: &[String],
    actor_extra: &[String],
    ready_timeout: Duration,
) -> anyhow::Result<Supervised> {
    let hub = crate::cluster::hub()?;
    let remote_actors = hub.map_or(0, |h| h.remote_actors());
    if args.actors + remote_actors == 0 {
        bail!("--actors must be at least 1");
    }
    signals::install();
    for stale in topology::sweep_stale_runs(Duration::from_secs(10)) {
        eprintln!("safepix: removed the leftovers of dead run {stale:016x}");
    }
    let run_id = new_run_id();
    eprintln!(
        "safepix: run {run_id:016x}: {} with {} actor(s){}",
        args.env,
        args.actors,
        if remote_actors > 0 {
            format!(" here and {remote_actors} on other hosts")
        } else {
            String::new()
        }
    );
    // The services are sized for every slot, local (0..actors) and remote.
    let mut common = common_args(
        run_id,
        args.actors + remote_actors,
        args.envs_per_actor,
        args.env.name(),
        args.policy.name(),
        args.seed,
    );
    if let Some(sigma) = args.teacher_noise {
        common.extend(["--teacher-noise".into(), sigma.to_string()]);
    }
    if args.run_to_horizon {
        common.push("--run-to-horizon".into());
    }
    if args.fixed_constraint_start {
        common.push("--fixed-constraint-start".into());
    }
    let mut learner_args = vec!["learner".to_string()];
    learner_args.extend(common.iter().cloned());
    learner_args.extend(learner_mode.iter().cloned());
    let mut learner = spawn("learner", &learner_args, true)?;
    if let Err(e) = wait_ready(&mut learner, ready_timeout) {
        stop(std::slice::from_mut(&mut learner), Duration::from_secs(3));
        cleanup(run_id);
        return Err(e);
    }

    // Actors share the cores: each gets its share of threads for its own
    // (planning, filtering) work, so N actors do not each start one thread
    // per core and fight over them; the learner keeps every core.
    let actor_threads = actor_threads(args.actors);
    let mut run_actor_args = vec!["actor".to_string()];
    run_actor_args.extend(common.iter().cloned());
    if let Some(rate) = args.max_steps_per_sec {
        run_actor_args.extend(["--max-steps-per-sec".into(), rate.to_string()]);
    }
    run_actor_args.extend(actor_extra.iter().cloned());
    let actor_args = |id: usize, incarnation: u32| {
        let mut a = run_actor_args.clone();
        a.extend([
            "--actor-id".into(),
            id.to_string(),
            "--incarnation".into(),
            incarnation.to_string(),
        ]);
        a
    };
    // Remote actors: the hub announces the run to the actor hosts.
    let mut bridge = match hub {
        Some(h) => {
            let (run_dir, files) = crate::cluster::actor_files(&run_actor_args);
            let mut announce = h.announcement(
                run_id,
                args.actors,
                args.envs_per_actor,
                run_actor_args.clone(),
            );
            (announce.run_dir, announce.files) = (run_dir, files);
            let served = h.serve(announce);
            match served {
                Ok(b) => Some(b),
                Err(e) => {
                    stop(std::slice::from_mut(&mut learner), Duration::from_secs(3));
                    cleanup(run_id);
                    return Err(e);
                }
            }
        }
        None => None,
    };
    let mut actors = Vec::with_capacity(args.actors);
    let mut incarnations = vec![0u32; args.actors];
    for id in 0..args.actors {
        actors.push(spawn_with_threads(
            &format!("actor {id} incarnation 0"),
            &actor_args(id, 0),
            true,
            actor_threads,
        )?);
    }
    let mut restarts = 0u32;
    let mut frames = FrameAccount::default();
    let mut finished = vec![false; args.actors];
    let mut all_finished_at: Option<Instant> = None;

    let outcome: anyhow::Result<ExitStatus> = loop {
        if let Some(sig) = signals::received() {
            eprintln!("safepix: signal {sig}: stopping the run");
            let mut all: Vec<Proc> = std::mem::take(&mut actors);
            all.push(learner);
            stop(&mut all, Duration::from_secs(5));
            drop(bridge.take());
            cleanup(run_id);
            return Ok(Supervised::Signalled(128 + sig));
        }
        if let Some(status) = learner.child.try_wait()? {
            break Ok(status);
        }
        let mut failed = None;
        for id in 0..actors.len() {
            if finished[id] {
                continue;
            }
            let Some(status) = actors[id].child.try_wait()? else {
                continue;
            };
            if status.success() {
                // A clean exit: the actor was told to stop (or lost its
                // learner). Nothing to restart.
                finished[id] = true;
                continue;
            }
            eprintln!("safepix: {} ended ({})", actors[id].name, describe(status));
            if status.code() == Some(safepix_actors::EXIT_SCHEMA_MISMATCH) {
                failed = Some(anyhow::anyhow!(
                    "actor {id} refused the learner's schema version (see above)"
                ));
                break;
            }
            if incarnations[id] >= args.max_restarts {
                failed = Some(anyhow::anyhow!(
                    "actor {id} died {} times; giving up",
                    incarnations[id] + 1
                ));
                break;
            }
            incarnations[id] += 1;
            restarts += 1;
            let name = format!("actor {id} incarnation {}", incarnations[id]);
            frames.actors_unreported += 1;
            actors[id] = spawn_with_threads(
                &name,
                &actor_args(id, incarnations[id]),
                true,
                actor_threads,
            )?;
        }
        if failed.is_none() && remote_actors == 0 && finished.iter().all(|&f| f) {
            // Every actor left while the learner still waits for episodes.
            let since = *all_finished_at.get_or_insert_with(Instant::now);
            if since.elapsed() > Duration::from_secs(10) {
                failed = Some(anyhow::anyhow!(
                    "every actor exited but the learner is still waiting for episodes"
                ));
            }
        }
        if let Some(e) = failed {
            break Err(e);
        }
        std::thread::sleep(Duration::from_millis(20));
    };

    // The learner said Stop; give actors a moment to exit on their own.
    let mut all: Vec<Proc> = std::mem::take(&mut actors);
    let deadline = Instant::now() + Duration::from_secs(5);
    while Instant::now() < deadline
        && all
            .iter_mut()
            .any(|a| matches!(a.child.try_wait(), Ok(None)))
    {
        std::thread::sleep(Duration::from_millis(10));
    }
    stop(&mut all, Duration::from_secs(2));
    for a in &all {
        match last_json(a) {
            Some(r) => {
                frames.actor_reports += 1;
                frames.sent += r["frames"].as_u64().unwrap_or(0);
                frames.send_failures += r["send_failures"].as_u64().unwrap_or(0);
            }
            None => frames.actors_unreported += 1,
        }
    }
    let status = match outcome {
        Ok(s) => s,
        Err(e) => {
            stop(std::slice::from_mut(&mut learner), Duration::from_secs(5));
            drop(bridge.take());
            cleanup(run_id);
            return Err(e);
        }
    };
    let report = last_json_line(&learner);
    if let Some(b) = bridge.take() {
        let crossed = b.finish()?;
        // Remote frames: what the hosts' actors reported, and every frame
        // that did not reach the learner's queue with its counted reason.
        frames.actor_reports += crossed.hosts.actor_reports;
        frames.actors_unreported += crossed.hosts.actors_unreported + crossed.hosts_lost;
        restarts += crossed.hosts.restarts as u32;
        frames.sent += crossed.hosts.sent;
        frames.send_failures +=
            crossed.hosts.send_failures + crossed.lost_on_link + crossed.republish_failures;
        eprintln!(
            "safepix: cluster: run {run_id:016x}: {} host(s) joined, {} transition(s) republished, {} lost on the link, {} duplicate(s) dropped",
            crossed.hosts_joined, crossed.republished, crossed.lost_on_link, crossed.duplicates
        );
        frames.remote = Some(Box::new(crossed));
    }
    cleanup(run_id);
    if !status.success() {
        bail!("the learner failed ({})", describe(status));
    }
    let learner_report: serde_json::Value = match report {
        Some(r) => serde_json::from_str(&r).context("parse the learner's report")?,
        None => bail!("the learner exited without a report"),
    };
    frames.received_valid = learner_report["frames"].as_u64().unwrap_or(0);
    frames.received_refused = learner_report["rejected"]["total"].as_u64().unwrap_or(0);
    frames.received_after_stop = learner_report["frames_after_stop"].as_u64().unwrap_or(0);
    frames.balanced = frames.actors_unreported == 0
        && frames.received_valid
            + frames.received_refused
            + frames.received_after_stop
            + frames.send_failures
            == frames.sent;
    Ok(Supervised::Finished {
        report: learner_report,
        restarts,
        run_id,
        frames,
    })
}

pub fn collect(args: &CollectArgs) -> anyhow::Result<i32> {
    if args.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    if !safepix_envs::supports(args.env, args.policy) {
        let defined: Vec<&str> = safepix_envs::PolicyKind::ALL
            .into_iter()
            .filter(|&p| safepix_envs::supports(args.env, p))
            .map(|p| p.name())
            .collect();
        bail!(
            "policy {} is not defined for environment {} (it has: {})",
            args.policy,
            args.env,
            defined.join(", ")
        );
    }
    if args.teacher_noise.is_some() {
        // The actors would fail the same way, restart after restart.
        let env = safepix_envs::make_env(args.env, args.policy);
        safepix_envs::make_policy_with(
            args.env,
            args.policy,
            env.action_space(),
            args.teacher_noise,
        )
        .map_err(|e| anyhow::anyhow!("--teacher-noise: {e}"))?;
    }
    let out: PathBuf = args.out.clone();
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("create {}", dir.display()))?;
    }
    eprintln!(
        "safepix: collecting {} {} episodes on {} with {} actor(s) into {}",
        args.episodes,
        args.policy,
        args.env,
        args.actors,
        out.display()
    );
    let started = Instant::now();
    let mode = [
        "--mode".to_string(),
        "collect".into(),
        "--episodes".into(),
        args.episodes.to_string(),
        "--out".into(),
        out.display().to_string(),
    ];
    let (learner_report, restarts, run_id, frames) =
        match supervise(args, &mode, &[], Duration::from_secs(60))? {
            Supervised::Finished {
                report,
                restarts,
                run_id,
                frames,
            } => (report, restarts, run_id, frames),
            Supervised::Signalled(code) => return Ok(code),
        };
    let summary = serde_json::json!({
        "run_id": format!("{run_id:016x}"),
        "out": out.display().to_string(),
        "env": args.env.name(),
        "policy": args.policy.name(),
        "teacher_noise": (args.policy == safepix_envs::PolicyKind::Teacher)
            .then(|| args.teacher_noise.or_else(|| safepix_envs::teacher_noise(args.env)))
            .flatten(),
        "episodes": learner_report["episodes"],
        "successes": learner_report["successes"],
        "violations": learner_report["violations"],
        "restarts": restarts,
        "wall_clock_s": started.elapsed().as_secs_f64(),
        "frames": frames,
        "learner": learner_report,
    });
    println!("{summary}");
    eprintln!(
        "safepix: wrote {} complete {} {} episodes to {} in {:.1} s ({} reached the goal, {} violated; {} actor restart(s))",
        summary["episodes"],
        args.env,
        args.policy,
        out.display(),
        started.elapsed().as_secs_f64(),
        summary["successes"],
        summary["violations"],
        restarts
    );
    Ok(0)
}
