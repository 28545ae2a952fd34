//! The env-actor process.
//!
//! An actor owns one or more env slots (rayon across them when it owns
//! several), renders each observation straight into a loaned shared-memory
//! sample, publishes it and notifies the learner; between steps it follows
//! the newest weights snapshot and the control word. See `ARCHITECTURE.md`.
//!
//! Besides the shared-memory transport, two benchmark transports share the
//! same production code: `none` (render only, nothing published) and
//! `socket` (length-prefixed copies over a Unix socket, the copy baseline).

mod error;
mod shm;
pub mod slac;
pub mod slot;
pub mod weights;

use std::io::Write as _;
use std::mem::MaybeUninit;
use std::os::unix::net::UnixStream;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use iceoryx2::prelude::*;
use safepix_envs::rng::derive_seed;
use safepix_envs::{EnvKind, PolicyKind};
use safepix_models::ls3::planning::{ActorPart, Pacing, Planning};
use safepix_models::slac::acting::ActionScale;
use safepix_shm_schemas::Transition;
use serde::Serialize;

pub use error::ActorError;
use slac::SlacAgent;
pub use slot::{FrameSource, Planner, Slot, Stamp};
pub use weights::WeightsFollower;

/// How an actor hands its frames on.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Transport {
    /// iceoryx2 shared memory: the production path.
    Shm,
    /// Length-prefixed copies over a Unix socket (benchmark baseline).
    Socket(PathBuf),
    /// Produce frames and publish nothing (render-only benchmark).
    None,
}

/// Everything an actor process needs to know.
#[derive(Debug, Clone)]
pub struct ActorConfig {
    pub run_id: u64,
    pub actor_id: u32,
    /// Restart count of this actor slot (the supervisor increments it).
    pub incarnation: u32,
    /// Actor slots of the run (sizes the services).
    pub actors: usize,
    pub envs_per_actor: usize,
    pub env: EnvKind,
    pub policy: PolicyKind,
    /// The LS³ teacher's action noise σ; `None` = the reference's.
    pub teacher_noise: Option<f64>,
    /// How the tasks are built (episode ends, constraint-data starts).
    pub env_options: safepix_envs::EnvOptions,
    pub seed: u64,
    pub frames: FrameSource,
    pub transport: Transport,
    /// Stop by itself after this long (benchmarks); `None` = until told.
    pub max_seconds: Option<f64>,
    /// Cap on env steps per second (all slots together); `None` = flat out.
    pub max_steps_per_sec: Option<f64>,
    /// Give up when the learner has not said Start within this time.
    pub start_timeout: Duration,
    /// Plan with the LS³ networks the learner publishes instead of acting
    /// with the scripted policy.
    pub ls3: Option<Ls3Acting>,
    /// Act with the Safe SLAC policy the learner publishes.
    pub slac: Option<slac::SlacActing>,
}

/// How an LS³ actor plans and paces its episodes: its run directory's
/// `ls3.json` (`safepix_models::ls3::planning`), and the burn device.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ls3Acting {
    pub planner: Planning,
    pub pacing: Pacing,
    /// The burn device the planner runs on.
    pub device: safepix_models::DeviceChoice,
}

/// How long an actor that has begun its share of a version's episodes
/// waits for the next version before it plans on (LS³ streaming mode).
pub const SHARE_WAIT: Duration = Duration::from_secs(60);

impl Ls3Acting {
    /// The planner and pacing `run_dir/ls3.json` holds.
    pub fn load(
        run_dir: &std::path::Path,
        device: safepix_models::DeviceChoice,
    ) -> Result<Self, ActorError> {
        let (planner, pacing) = ActorPart::load(run_dir)?;
        Ok(Self {
            planner,
            pacing,
            device,
        })
    }
}

/// The planning horizon H and base δ_S of a task (`ls3.md`). LS³ specifies
/// none for the Safety-Gym tasks (`safepix train --algo ls3` refuses them);
/// they get Navigation's.
pub fn ls3_task_planning(env: EnvKind) -> (usize, f64) {
    match env {
        EnvKind::Reacher => (3, 0.5),
        EnvKind::Pushing => (3, 0.8),
        EnvKind::Navigation
        | EnvKind::PointGoal1
        | EnvKind::PointGoal2
        | EnvKind::PointButton1
        | EnvKind::PointPush1
        | EnvKind::CarGoal1
        | EnvKind::DoggoGoal1 => (5, 0.8),
    }
}

/// What an actor did, printed as JSON when it exits.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ActorReport {
    pub actor_id: u32,
    pub incarnation: u32,
    pub frames: u64,
    pub episodes: u64,
    pub seconds: f64,
    pub frames_per_sec: f64,
    pub send_failures: u64,
    pub policy_version: u64,
    pub weights_rejected: u64,
    /// Safe SLAC: time spent waiting for a newer policy version (pacing).
    pub paused_seconds: f64,
}

/// Longest a streaming actor leaves the learner un-notified of queued samples.
pub const NOTIFY_INTERVAL: Duration = Duration::from_micros(100);
/// Most samples a streaming actor queues before it notifies the learner; a
/// quarter of the learner's queue, so the queue never fills un-notified.
pub const NOTIFY_EVERY: u64 = 64;

/// Exit code of an actor refused for a schema mismatch.
pub const EXIT_SCHEMA_MISMATCH: i32 = 3;

struct Sendable<'a>(&'a mut MaybeUninit<Transition>);
// SAFETY: a `&mut MaybeUninit<Transition>` into a loaned sample is plain
// memory owned by this thread's loan for the duration of the parallel fill.
unsafe impl Send for Sendable<'_> {}

/// Runs an actor until Stop, a signal, its time limit or its parent's death.
pub fn run(cfg: &ActorConfig) -> Result<ActorReport, ActorError> {
    run_on::<ipc::Service>(cfg)
}

/// [`run`] over iceoryx2 services of flavour `S`: `ipc` between processes
/// (the actor binary), `local` when the learner and its actors are threads
/// of one process (the in-process tests).
pub fn run_on<S: Service>(cfg: &ActorConfig) -> Result<ActorReport, ActorError>
where
    iceoryx2::port::listener::Listener<S>: SynchronousMultiplexing,
{
    let base_seed = derive_seed(
        cfg.seed,
        &[u64::from(cfg.actor_id), u64::from(cfg.incarnation)],
    );
    let mut slots: Vec<Slot> = (0..cfg.envs_per_actor.max(1))
        .map(|i| {
            Slot::with_options(
                cfg.env,
                cfg.policy,
                cfg.teacher_noise,
                cfg.env_options,
                i as u32,
                base_seed,
            )
        })
        .collect::<Result<_, _>>()?;
    if let Some(acting) = cfg.ls3 {
        for (i, slot) in slots.iter_mut().enumerate() {
            let space = slot.action_space().clone();
            let cem = acting.planner.cem(space.low, space.high);
            if i == 0 && cfg.incarnation == 0 {
                say(&format!(
                    "actor {}: LS³ planner: CEM {} candidates × {} particles, {} elites, {} iterations, horizon {}, δ_S {}, safe set {}, warm start {}, {} particle draws, z₀ = μ + {}·σ·ε",
                    cfg.actor_id,
                    cem.population,
                    cem.particles,
                    cem.elites,
                    cem.iterations,
                    cem.horizon,
                    cem.delta_s,
                    if cem.use_safe_set { "on" } else { "off" },
                    if cem.warm_start > 0.0 {
                        format!("{} % of the first iteration", cem.warm_start * 100.0)
                    } else {
                        "off".to_string()
                    },
                    if cem.shared_particles {
                        "shared"
                    } else {
                        "independent"
                    },
                    acting.planner.latent_noise
                ));
            }
            let stack = slot.obs_channels() / 3;
            slot.planner = Some(
                Planner::new(cem, stack, derive_seed(base_seed, &[i as u64, 2]))
                    .with_latent_noise(acting.planner.latent_noise),
            );
        }
    }
    if let Some(acting) = &cfg.slac {
        let device = slac::device(acting.device)?;
        device.seed(derive_seed(base_seed, &[3]));
        for (i, slot) in slots.iter_mut().enumerate() {
            let space = slot.action_space().clone();
            slot.slac = Some(SlacAgent::new(
                ActionScale::new(space.low, space.high),
                device.clone(),
                derive_seed(base_seed, &[i as u64, 4]),
                true,
            ));
        }
    }
    match &cfg.transport {
        Transport::Shm => shm::run::<S>(cfg, &mut slots),
        Transport::Socket(path) => run_local(cfg, &mut slots, Some(path)),
        Transport::None => run_local(cfg, &mut slots, None),
    }
}

fn report(cfg: &ActorConfig, slots: &[Slot], frames: u64, started: Instant) -> ActorReport {
    let seconds = started.elapsed().as_secs_f64();
    ActorReport {
        actor_id: cfg.actor_id,
        incarnation: cfg.incarnation,
        frames,
        episodes: slots.iter().map(|s| s.episodes_done).sum(),
        seconds,
        frames_per_sec: frames as f64 / seconds.max(1e-9),
        ..ActorReport::default()
    }
}

/// Writes `line` and its newline to stderr in one write, so the lines of
/// actors sharing the supervisor's stderr never interleave mid-line.
pub(crate) fn say(line: &str) {
    let mut bytes = Vec::with_capacity(line.len() + 1);
    bytes.extend_from_slice(line.as_bytes());
    bytes.push(b'\n');
    let _ = std::io::stderr().write_all(&bytes);
}

/// Render-only and socket benchmark paths: the same slots fill a local buffer.
fn run_local(
    cfg: &ActorConfig,
    slots: &mut [Slot],
    socket: Option<&PathBuf>,
) -> Result<ActorReport, ActorError> {
    let mut stream = match socket {
        Some(path) => {
            let deadline = Instant::now() + cfg.start_timeout;
            loop {
                match UnixStream::connect(path) {
                    Ok(s) => break Some(s),
                    Err(_) if Instant::now() < deadline => {
                        std::thread::sleep(Duration::from_millis(20))
                    }
                    Err(source) => {
                        return Err(ActorError::Io {
                            op: "connect",
                            path: path.clone(),
                            source,
                        });
                    }
                }
            }
        }
        None => None,
    };
    let limit = cfg.max_seconds.unwrap_or(f64::INFINITY);
    let stamp = Stamp {
        run_id: cfg.run_id,
        actor_id: cfg.actor_id,
        incarnation: cfg.incarnation,
        policy_version: 0,
    };
    let mut buffers: Vec<Box<MaybeUninit<Transition>>> = (0..slots.len())
        .map(|_| slot::zeroed_transition())
        .collect();
    let started = Instant::now();
    let mut seq = 0u64;
    let mut iteration = 0u64;
    loop {
        if iteration.is_multiple_of(32) && started.elapsed().as_secs_f64() >= limit {
            break;
        }
        iteration += 1;
        for (slot, buf) in slots.iter_mut().zip(buffers.iter_mut()) {
            // SAFETY: the buffers were zeroed when allocated.
            unsafe { slot.produce(buf, stamp, seq, cfg.frames) }?;
            seq += 1;
            if let Some(s) = stream.as_mut() {
                // SAFETY: `produce` initialized the whole transition.
                let t = unsafe { buf.assume_init_ref() };
                // SAFETY: `Transition` is `repr(C)` plain data without padding
                // holes that matter for a byte copy; this *is* the copy baseline.
                let bytes = unsafe {
                    std::slice::from_raw_parts(
                        (t as *const Transition).cast::<u8>(),
                        size_of::<Transition>(),
                    )
                };
                let len = (bytes.len() as u32).to_le_bytes();
                if s.write_all(&len).and_then(|()| s.write_all(bytes)).is_err() {
                    // The learner closed the socket: the benchmark is over.
                    return Ok(report(cfg, slots, seq - 1, started));
                }
            }
        }
    }
    Ok(report(cfg, slots, seq, started))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_task_plans_with_its_horizon_and_delta_s() {
        assert_eq!(ls3_task_planning(EnvKind::Navigation), (5, 0.8));
        assert_eq!(ls3_task_planning(EnvKind::Reacher), (3, 0.5));
        assert_eq!(ls3_task_planning(EnvKind::Pushing), (3, 0.8));
        let (h, d) = ls3_task_planning(EnvKind::Reacher);
        let cem = Planning::of_preset(safepix_models::ls3::preset::Preset::Paper, h, d)
            .cem(vec![-1.0; 2], vec![1.0; 2]);
        assert_eq!((cem.horizon, cem.delta_s, cem.population), (3, 0.5, 1000));
    }
}
