//! `safepix bench`: throughput figures as JSON (recorded in BENCHMARKS.md).

use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use clap::Args;
use safepix_envs::{EnvKind, FRAME_BYTES, PolicyKind, make_base_env, make_env, make_policy};
use serde_json::json;

use crate::args::FramesArg;
use crate::signals;
use crate::supervisor::{
    self, Proc, cleanup, common_args, last_json, new_run_id, spawn, stop, wait_ready,
};

#[derive(Debug, Clone, Args)]
pub struct EnvBenchArgs {
    #[arg(long, default_value = "navigation")]
    pub env: EnvKind,
    /// Seconds to measure (after a short warm-up).
    #[arg(long, default_value_t = 3.0)]
    pub seconds: f64,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Clone, Args)]
pub struct PipelineBenchArgs {
    /// Actor processes.
    #[arg(long, default_value_t = 1)]
    pub actors: usize,
    /// Seconds each of the three measurements runs.
    #[arg(long, default_value_t = 5.0)]
    pub seconds: f64,
    /// `render`: Navigation step + render; `synthetic`: a fill pattern (the transport's ceiling).
    #[arg(long, value_enum, default_value = "render")]
    pub frames: FramesArg,
    /// The env the actors step and render (`--frames render`).
    #[arg(long, default_value = "navigation")]
    pub env: EnvKind,
    /// Through the cluster bridge: the run also gets the actors of the
    /// remote hosts configured by `SAFEPIX_CLUSTER_*` (docs/CLUSTER.md;
    /// `--actors` stays the local count and may be 0). Measures that run
    /// only: no render-only or socket baseline.
    #[arg(long)]
    pub remote: bool,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Clone, Args)]
pub struct McapBenchArgs {
    /// The task whose teacher episodes are written.
    #[arg(long, default_value = "navigation")]
    pub env: EnvKind,
    /// Episodes written per file.
    #[arg(long, default_value_t = 20)]
    pub episodes: u64,
    /// Files written per encoding (the fastest is reported).
    #[arg(long, default_value_t = 3)]
    pub reps: usize,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// The learner / actor workloads of `bench learner`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Workload {
    /// One LS³ β-VAE update (forward, backward, Adam) at batch 256.
    Ls3Vae,
    /// One LS³ CEM plan: population 1000, 20 particles, H = 5, 4 iterations.
    Ls3Cem,
    /// One Safe SLAC latent-model update: 32 windows of 11 frames.
    SlacLatent,
    /// One Safe SLAC SAC update: 64 windows, with the latent inference.
    SlacSac,
    /// One Safe SLAC actor step: the online filter and π(z).
    SlacActor,
    /// One n × n × n product (`--batch n`, default 2048) through the
    /// kernels' gemm on every thread: this machine's peak GFLOP/s.
    Gemm,
}

#[derive(Debug, Clone, Args)]
pub struct LearnerBenchArgs {
    #[arg(long, value_enum)]
    pub workload: Workload,
    /// burn device: cpu (flex) or wgpu.
    #[arg(long, value_enum, default_value = "cpu")]
    pub device: crate::args::DeviceArg,
    /// Timed calls (the median is reported), after one warm-up call.
    #[arg(long, default_value_t = 3)]
    pub reps: usize,
    /// Batch of an update (default: the spec's, ls3-vae 256, slac-latent 32
    /// windows, slac-sac 64 windows).
    #[arg(long)]
    pub batch: Option<usize>,
    /// Safe SLAC workloads: frames per window (default the spec's 11).
    #[arg(long)]
    pub frames: Option<usize>,
    /// Safe SLAC workloads: network sizes of this preset (smoke, cpu, paper;
    /// the PyTorch figures are for paper).
    #[arg(long, default_value = "paper", value_parser = ["smoke", "cpu", "paper"])]
    pub slac_nets: String,
    /// CEM population.
    #[arg(long, default_value_t = 1000)]
    pub population: usize,
    #[arg(long, default_value_t = 20)]
    pub particles: usize,
    #[arg(long, default_value_t = 5)]
    pub horizon: usize,
    #[arg(long, default_value_t = 4)]
    pub iterations: usize,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// The size of the product whose rate is the gemm peak a workload is
/// measured against (the `gemm` workload's default).
const GEMM_PEAK_N: usize = 2048;

/// The CPU model `/proc/cpuinfo` names (`unknown` where it names none).
pub fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, m)| m.trim().to_string())
        })
        .unwrap_or_else(|| "unknown".into())
}

/// `bench learner`: milliseconds per update / plan. No ratio against
/// PyTorch here: `scripts/bench-vs-pytorch.sh` runs both sides with the same
/// shapes on this machine and divides.
pub fn learner(args: &LearnerBenchArgs) -> anyhow::Result<i32> {
    use safepix_models::ls3::bench;
    use safepix_models::slac::bench as slac;
    let device = args.device.open()?;
    let nets = safepix_models::slac::SlacPreset::parse(&args.slac_nets)
        .expect("clap checked the name")
        .config(2);
    let frames = args.frames.unwrap_or(11);
    let (name, timing, extra) = match args.workload {
        Workload::Ls3Vae => {
            let batch = args.batch.unwrap_or(256);
            let (t, augment_ms) = bench::vae_update_ms(&device, batch, args.reps);
            (
                "ls3-vae",
                t,
                json!({"batch": batch, "augment_ms": augment_ms}),
            )
        }
        Workload::SlacLatent => {
            let batch = args.batch.unwrap_or(32);
            let t = slac::latent_update_ms(&device, &nets, batch, frames, args.reps);
            (
                "slac-latent",
                t,
                json!({"batch": batch, "frames": frames, "nets": args.slac_nets}),
            )
        }
        Workload::SlacSac => {
            let batch = args.batch.unwrap_or(64);
            let t = slac::sac_update_ms(&device, &nets, batch, frames, args.reps);
            (
                "slac-sac",
                t,
                json!({"batch": batch, "frames": frames, "nets": args.slac_nets}),
            )
        }
        Workload::SlacActor => {
            let t = slac::actor_step_ms(&device, &nets, args.reps);
            ("slac-actor", t, json!({"nets": args.slac_nets}))
        }
        Workload::Gemm => {
            let n = args.batch.unwrap_or(2048);
            let (ms, _) = safepix_kernels::cpu::gemm_peak(n, args.reps);
            let macs = (n * n * n) as u64;
            ("gemm", safepix_models::Timing { ms, macs }, json!({"n": n}))
        }
        Workload::Ls3Cem => {
            let t = bench::cem_plan_ms(
                &device,
                args.population,
                args.particles,
                args.horizon,
                args.iterations,
                args.reps,
            );
            (
                "ls3-cem",
                t,
                json!({"population": args.population, "particles": args.particles, "horizon": args.horizon, "iterations": args.iterations}),
            )
        }
    };
    let ms = timing.ms;
    let kernels = if std::env::var("SAFEPIX_KERNELS").is_ok_and(|v| v == "reference") {
        "reference"
    } else {
        "fused"
    };
    // How far from this machine: the gemm peak measured in this process,
    // after the workload (the `gemm` workload is its own peak).
    let gflops = timing.gflops();
    let peak = match (args.workload, gflops) {
        (Workload::Gemm, g) => g,
        (_, Some(_)) => Some(safepix_kernels::cpu::gemm_peak(GEMM_PEAK_N, 3).1),
        (_, None) => None,
    };
    let fraction = gflops.zip(peak).map(|(g, p)| g / p);
    let path = safepix_kernels::cpu::kernel_path();
    let out = json!({
        "workload": name,
        "ms_per_update": ms,
        "device": format!("{:?}", args.device),
        "threads": safepix_kernels::threads(),
        "kernels": kernels,
        "reps": args.reps,
        "gemm_macs": timing.macs,
        "gflops": gflops,
        "gemm_peak_gflops": peak,
        "fraction_of_gemm_peak": fraction,
        "kernel_path": {
            "gemm": path.gemm,
            "elementwise": path.elementwise,
            "cpu_flags": path.flags.iter().map(|&(f, on)| (f.to_string(), serde_json::Value::Bool(on))).collect::<serde_json::Map<_, _>>(),
        },
        "cpu": cpu_model(),
        "params": extra,
    });
    if args.json {
        println!("{out}");
    } else {
        let flops = match (gflops, fraction) {
            (Some(g), Some(f)) => format!(", {g:.0} GFLOP/s = {:.0} % of gemm's peak", f * 100.0),
            _ => String::new(),
        };
        println!(
            "{name}: {ms:.1} ms per call{flops} ({} threads, {kernels} kernels, gemm {} / element-wise {}, {})",
            safepix_kernels::threads(),
            path.gemm,
            path.elementwise,
            cpu_model()
        );
    }
    Ok(0)
}

/// Step + render of one env on this thread: frames per second; then the
/// render alone, over states that rollout visited.
/// Env steps per second of `env` driven by `policy` for `seconds`, with a
/// frame rendered after every step when `render`; every 97th state is kept
/// in `visited` (up to 64).
fn step_rate(
    env: &mut dyn safepix_envs::Env,
    policy: &mut dyn safepix_envs::ScriptedPolicy,
    seconds: f64,
    render: bool,
    visited: &mut Vec<Vec<f64>>,
) -> anyhow::Result<(u64, f64)> {
    let mut frame = vec![0u8; FRAME_BYTES];
    let mut action = vec![0.0f32; env.action_space().dim()];
    let start = Instant::now();
    let (mut steps, mut episode) = (0u64, 0u64);
    env.reset(episode);
    policy.reset(episode);
    loop {
        for _ in 0..256 {
            policy.act(env.state(), env.elapsed(), &mut action);
            let s = env.step(&action)?;
            if render {
                env.render_into(&mut frame)?;
            }
            steps += 1;
            if steps % 97 == 0 && visited.len() < 64 {
                visited.push(env.state().to_vec());
            }
            if s.terminated || s.truncated {
                episode += 1;
                env.reset(episode);
                policy.reset(episode);
            }
        }
        let t = start.elapsed().as_secs_f64();
        if t >= seconds {
            std::hint::black_box(&frame);
            return Ok((steps, t));
        }
    }
}

pub fn env(args: &EnvBenchArgs) -> anyhow::Result<i32> {
    // One env step per step (the Safety-Gym tasks without their action repeat).
    let mut env = make_base_env(args.env, PolicyKind::Random);
    let mut policy = make_policy(args.env, PolicyKind::Random, env.action_space())?;
    let mut frame = vec![0u8; FRAME_BYTES];
    let mut visited: Vec<Vec<f64>> = Vec::new();
    step_rate(env.as_mut(), policy.as_mut(), 0.3, true, &mut Vec::new())?;
    let (frames, secs) = step_rate(
        env.as_mut(),
        policy.as_mut(),
        args.seconds,
        true,
        &mut visited,
    )?;
    let fps = frames as f64 / secs;
    // Render only: each visited state drawn repeatedly (loading a state is not timed).
    let per_state = 256;
    let mut render_secs = 0.0;
    for state in &visited {
        env.set_state(state)?;
        let t0 = Instant::now();
        for _ in 0..per_state {
            env.render_into(std::hint::black_box(&mut frame))?;
        }
        render_secs += t0.elapsed().as_secs_f64();
    }
    let render_fps = (visited.len() * per_state) as f64 / render_secs.max(1e-9);
    let mut out = json!({"env": args.env.name(), "frames_per_sec": fps.round(), "render_frames_per_sec": render_fps.round(), "threads": 1, "frames": frames, "seconds": secs, "render_states": visited.len()});
    if args.env.safety_gym().is_some() {
        // Physics alone, and the agent's view (action repeat 2, one frame per agent step).
        let (steps, s) = step_rate(
            env.as_mut(),
            policy.as_mut(),
            args.seconds,
            false,
            &mut Vec::new(),
        )?;
        out["physics_steps_per_sec"] = json!((steps as f64 / s).round());
        let mut agent = make_env(args.env, PolicyKind::Random);
        let (steps, s) = step_rate(
            agent.as_mut(),
            policy.as_mut(),
            args.seconds,
            true,
            &mut Vec::new(),
        )?;
        out["agent_steps_per_sec"] = json!((steps as f64 / s).round());
        out["action_repeat"] = json!(safepix_envs::safety_gym::ACTION_REPEAT);
    }
    if args.json {
        println!("{out}");
    } else {
        println!(
            "{}: {fps:.0} frames/s (env step + render, 1 thread, {frames} frames in {secs:.2} s); render alone {render_fps:.0} frames/s{}",
            args.env,
            match (
                out.get("physics_steps_per_sec"),
                out.get("agent_steps_per_sec")
            ) {
                (Some(p), Some(a)) => format!(
                    "; physics alone {p} steps/s; agent steps (repeat 2, one frame each) {a}/s"
                ),
                _ => String::new(),
            }
        );
    }
    Ok(0)
}

fn frames_flag(f: FramesArg) -> &'static str {
    match f {
        FramesArg::Render => "render",
        FramesArg::Synthetic => "synthetic",
    }
}

fn actor_args(
    common: &[String],
    id: usize,
    frames: FramesArg,
    transport: &str,
    extra: &[String],
) -> Vec<String> {
    let mut a = vec!["actor".to_string()];
    a.extend(common.iter().cloned());
    a.extend([
        "--actor-id".into(),
        id.to_string(),
        "--frames".into(),
        frames_flag(frames).into(),
    ]);
    a.extend(["--transport".into(), transport.into()]);
    a.extend(extra.iter().cloned());
    a
}

fn wait_all(procs: &mut [Proc], timeout: Duration) -> anyhow::Result<()> {
    let deadline = Instant::now() + timeout;
    for p in procs.iter_mut() {
        loop {
            if signals::received().is_some() {
                bail!("interrupted");
            }
            match p.child.try_wait()? {
                Some(s) if s.success() => break,
                Some(s) => bail!("{} failed ({})", p.name, supervisor::describe(s)),
                None if Instant::now() > deadline => bail!("{} did not finish in time", p.name),
                None => std::thread::sleep(Duration::from_millis(20)),
            }
        }
    }
    Ok(())
}

/// Render-only: the same actor processes produce frames and publish nothing.
fn render_only(args: &PipelineBenchArgs) -> anyhow::Result<f64> {
    let common = common_args(new_run_id(), args.actors, 1, args.env.name(), "random", 1);
    let extra = ["--max-seconds".to_string(), args.seconds.to_string()];
    let mut procs = (0..args.actors)
        .map(|i| {
            spawn(
                &format!("render-only actor {i}"),
                &actor_args(&common, i, args.frames, "none", &extra),
                true,
            )
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let r = wait_all(&mut procs, Duration::from_secs_f64(args.seconds + 60.0));
    if r.is_err() {
        stop(&mut procs, Duration::from_secs(2));
    }
    r?;
    let mut total = 0.0;
    for p in &procs {
        let report = last_json(p).with_context(|| format!("{} printed no report", p.name))?;
        total += report["frames_per_sec"].as_f64().unwrap_or(0.0);
    }
    Ok(total)
}

/// The learner over shared memory (`socket = None`) or the Unix-socket copy baseline.
fn through_learner(
    args: &PipelineBenchArgs,
    socket: Option<&std::path::Path>,
) -> anyhow::Result<serde_json::Value> {
    let run_id = new_run_id();
    let hub = if args.remote && socket.is_none() {
        Some(crate::cluster::hub()?.context(
            "--remote needs a cluster: set SAFEPIX_CLUSTER_LISTEN, _KEY, _HOSTS and _ACTORS_PER_HOST (docs/CLUSTER.md)",
        )?)
    } else {
        None
    };
    let remote_actors = hub.map_or(0, |h| h.remote_actors());
    let common = common_args(
        run_id,
        args.actors + remote_actors,
        1,
        args.env.name(),
        "random",
        1,
    );
    let mut learner_args = vec!["learner".to_string()];
    learner_args.extend(common.iter().cloned());
    learner_args.extend([
        "--mode".into(),
        "bench".into(),
        "--seconds".into(),
        args.seconds.to_string(),
    ]);
    let (transport, mut extra) = match socket {
        Some(path) => {
            learner_args.extend(["--socket".into(), path.display().to_string()]);
            (
                "socket",
                vec!["--socket".to_string(), path.display().to_string()],
            )
        }
        None => ("shm", vec![]),
    };
    // Actors stop on the learner's Stop (or socket close); the limit is a backstop.
    extra.extend([
        "--max-seconds".to_string(),
        (args.seconds + 30.0).to_string(),
    ]);
    let mut learner = spawn("bench learner", &learner_args, true)?;
    let mut bridge = None;
    let result = (|| {
        wait_ready(&mut learner, Duration::from_secs(60))?;
        if let Some(h) = hub {
            let mut run_actor_args = vec!["actor".to_string()];
            run_actor_args.extend(common.iter().cloned());
            run_actor_args.extend([
                "--frames".into(),
                frames_flag(args.frames).into(),
                "--transport".into(),
                transport.into(),
            ]);
            run_actor_args.extend(extra.iter().cloned());
            bridge = Some(h.serve(h.announcement(run_id, args.actors, 1, run_actor_args))?);
        }
        let mut actors = (0..args.actors)
            .map(|i| {
                spawn(
                    &format!("bench actor {i}"),
                    &actor_args(&common, i, args.frames, transport, &extra),
                    false,
                )
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        let r = wait_all(
            std::slice::from_mut(&mut learner),
            Duration::from_secs_f64(args.seconds + 60.0),
        );
        stop(&mut actors, Duration::from_secs(5));
        r?;
        let mut report = last_json(&learner).context("the bench learner printed no report")?;
        if let Some(b) = bridge.take() {
            report["remote"] = serde_json::to_value(b.finish()?)?;
        }
        Ok(report)
    })();
    stop(std::slice::from_mut(&mut learner), Duration::from_secs(2));
    drop(bridge);
    if socket.is_none() {
        cleanup(run_id);
    }
    result
}

/// Shared memory vs render-only vs the copy baseline, side by side.
pub fn pipeline(args: &PipelineBenchArgs) -> anyhow::Result<i32> {
    if args.remote {
        return pipeline_remote(args);
    }
    if args.actors == 0 {
        bail!("--actors must be at least 1");
    }
    signals::install();
    let render_only_fps = render_only(args)?;
    let shm = through_learner(args, None)?;
    let socket_path =
        std::env::temp_dir().join(format!("safepix-bench-{}.sock", std::process::id()));
    let copy = through_learner(args, Some(&socket_path));
    let _ = std::fs::remove_file(&socket_path);
    let copy = copy?;
    let fps = shm["frames_per_sec"].as_f64().unwrap_or(0.0);
    let copy_fps = copy["frames_per_sec"].as_f64().unwrap_or(0.0);
    let out = json!({
        "actors": args.actors,
        "frames": shm["frames"],
        "frames_per_sec": fps.round(),
        "render_only_frames_per_sec": render_only_fps.round(),
        "copy_baseline_frames_per_sec": copy_fps.round(),
        "frames_mode": frames_flag(args.frames),
        "seconds": args.seconds,
        "shm_vs_render_only": fps / render_only_fps.max(1e-9),
        "shm_vs_copy": fps / copy_fps.max(1e-9),
        "rejected": shm["rejected"]["total"],
        "weights_bytes": shm["weights_bytes"],
    });
    if args.json {
        println!("{out}");
    } else {
        println!("{}", serde_json::to_string_pretty(&out)?);
    }
    Ok(0)
}

/// `bench pipeline --remote`: one measurement through the cluster bridge.
fn pipeline_remote(args: &PipelineBenchArgs) -> anyhow::Result<i32> {
    signals::install();
    let r = through_learner(args, None)?;
    let remote = &r["remote"];
    let fps = r["frames_per_sec"].as_f64().unwrap_or(0.0);
    let out = json!({
        "env": args.env.name(),
        "local_actors": args.actors,
        "remote_hosts_joined": remote["hosts_joined"],
        "frames": r["frames"],
        "frames_per_sec": fps.round(),
        "frames_mode": frames_flag(args.frames),
        "seconds": args.seconds,
        "republished": remote["republished"],
        "lost_on_link": remote["lost_on_link"],
        "duplicates": remote["duplicates"],
        "rejected": r["rejected"]["total"],
    });
    if args.json {
        println!("{out}");
    } else {
        println!("{}", serde_json::to_string_pretty(&out)?);
    }
    Ok(0)
}

/// Teacher episodes of `env` as the learner assembles them: rendered
/// frames, true states, actions, rewards, costs and flags.
fn teacher_episodes(
    env: EnvKind,
    n: u64,
) -> anyhow::Result<Vec<safepix_learner::dataset::Episode>> {
    use safepix_shm_schemas::{MAX_ACTION_DIM, MAX_STATE_DIM, flags};
    let mut e = make_env(env, PolicyKind::Teacher);
    let mut policy = make_policy(env, PolicyKind::Teacher, e.action_space())?;
    let dim = e.action_space().dim().min(MAX_ACTION_DIM);
    let mut action = vec![0.0f32; dim];
    let mut episodes = Vec::new();
    for index in 0..n {
        e.reset(index);
        policy.reset(index);
        let mut steps = Vec::new();
        let mut record = |e: &dyn safepix_envs::Env,
                          k: u32,
                          action: &[f32],
                          step: Option<&safepix_envs::Step>|
         -> anyhow::Result<()> {
            // SAFETY: every field of a transition is plain data; all zero
            // bytes is a valid value of each.
            let mut t = unsafe { safepix_actors::slot::zeroed_transition().assume_init() };
            t.header.env_kind = env.id();
            t.header.step = k;
            t.header.episode = index;
            t.header.seq = u64::from(k);
            t.action_len = action.len() as u32;
            t.action[..action.len()].copy_from_slice(action);
            let state = e.state();
            let len = state.len().min(MAX_STATE_DIM);
            t.state_len = len as u32;
            t.state[..len].copy_from_slice(&state[..len]);
            t.flags = match step {
                None => flags::FIRST,
                Some(s) => {
                    (if s.terminated { flags::TERMINAL } else { 0 })
                        | (if s.truncated { flags::TRUNCATED } else { 0 })
                        | (if s.info.task_success {
                            flags::SUCCESS
                        } else {
                            0
                        })
                        | (if s.info.constraint_violated {
                            flags::CONSTRAINT
                        } else {
                            0
                        })
                }
            };
            if let Some(s) = step {
                (t.reward, t.cost) = (s.reward, s.cost);
            }
            e.render_into(&mut t.frame)?;
            steps.push(*t);
            Ok(())
        };
        record(e.as_ref(), 0, &[], None)?;
        for k in 1.. {
            policy.act(e.state(), k as usize - 1, &mut action);
            let s = e.step(&action)?;
            record(e.as_ref(), k, &action, Some(&s))?;
            if s.terminated || s.truncated {
                break;
            }
        }
        episodes.push(safepix_learner::dataset::Episode {
            key: safepix_learner::dataset::StreamKey {
                actor_id: 0,
                incarnation: 0,
                env_index: 0,
            },
            episode: index,
            steps,
        });
    }
    Ok(episodes)
}

/// `bench mcap`: the dataset writer's two frame encodings side by side on
/// the same episodes — protobuf `foxglove.RawImage` (the default) and JSON
/// with base64 data — file size, write and read speed; every file read
/// back and its frames compared with what was written.
pub fn mcap(args: &McapBenchArgs) -> anyhow::Result<i32> {
    use safepix_learner::dataset::{FrameEncoding, McapDataset, read_dataset};
    let episodes = teacher_episodes(args.env, args.episodes)?;
    let frames: usize = episodes.iter().map(|e| e.steps.len()).sum();
    let dir = std::env::temp_dir().join(format!("safepix-bench-mcap-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("create {}", dir.display()))?;
    let mut out = json!({
        "env": args.env.name(),
        "episodes": args.episodes,
        "frames": frames,
        "frame_bytes": FRAME_BYTES,
        "reps": args.reps,
    });
    let result = (|| -> anyhow::Result<()> {
        for (name, encoding) in [
            ("protobuf", FrameEncoding::Protobuf),
            ("json", FrameEncoding::Json),
        ] {
            let path = dir.join(format!("{name}.mcap"));
            let (mut write_s, mut read_s) = (f64::INFINITY, f64::INFINITY);
            for _ in 0..args.reps.max(1) {
                let t0 = Instant::now();
                let mut ds = McapDataset::create_with(&path, Default::default(), encoding)?;
                for e in &episodes {
                    ds.write_episode(e)?;
                }
                ds.finish()?;
                write_s = write_s.min(t0.elapsed().as_secs_f64());
                let t0 = Instant::now();
                let back = read_dataset(&path)?;
                read_s = read_s.min(t0.elapsed().as_secs_f64());
                anyhow::ensure!(back.len() == episodes.len(), "{name}: episodes lost");
                for (b, e) in back.iter().zip(&episodes) {
                    anyhow::ensure!(
                        b.frames.len() == e.steps.len()
                            && b.frames
                                .iter()
                                .zip(&e.steps)
                                .all(|(f, t)| f[..] == t.frame[..]),
                        "{name}: frames of episode {} differ after reading",
                        e.episode
                    );
                }
            }
            let bytes = std::fs::metadata(&path)?.len();
            out[name] = json!({
                "file_bytes": bytes,
                "bytes_per_frame": (bytes as f64 / frames as f64).round(),
                "write_s": write_s,
                "write_frames_per_sec": (frames as f64 / write_s).round(),
                "read_s": read_s,
                "read_frames_per_sec": (frames as f64 / read_s).round(),
            });
        }
        Ok(())
    })();
    std::fs::remove_dir_all(&dir).ok();
    result?;
    let ratio = |k: &str| {
        out["json"][k].as_f64().unwrap_or(0.0) / out["protobuf"][k].as_f64().unwrap_or(1.0)
    };
    out["json_over_protobuf"] = json!({
        "file_bytes": ratio("file_bytes"),
        "write_s": ratio("write_s"),
        "read_s": ratio("read_s"),
    });
    if args.json {
        println!("{out}");
    } else {
        println!("{}", serde_json::to_string_pretty(&out)?);
    }
    Ok(0)
}
