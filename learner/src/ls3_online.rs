//! The learner's `ls3` mode: Algorithm 1's online iterations (batch-of-K).
//!
//! The learner publishes policy version j and counts complete episodes whose
//! every step was acted with version j; at K it trains the models (dynamics,
//! value, safe set, constraint, goal: the online step counts) on a worker
//! thread while it keeps draining the actors, then publishes j + 1. Episodes
//! of older versions are stored in `run.mcap` and `metrics.jsonl` but do not
//! count. After U iterations it stops the run.

use safepix_run_dir::RunDir;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::thread::JoinHandle;
use std::time::Instant;

use anyhow::Context;
use burn::prelude::*;
use safepix_envs::rng::Rng;
use safepix_models::ls3::nets::policy_layout_hash;
use safepix_models::ls3::planning::{Pacing, Planning};
use safepix_models::ls3::train::{Ls3Trainer, NonFiniteLoss, TrainConfig};
use safepix_shm_schemas::{FRAME_BYTES, flags};
use serde::{Deserialize, Serialize};

use crate::dataset::{Episode, McapDataset, read_dataset};
use crate::ls3::{Ls3Data, Ls3Episode, PretrainConfig, train_models};
use crate::metrics::MetricsLog;
use crate::progress::{Progress, bar, clock, eta};

/// An LS³ run's resolved configuration (`RUN_DIR/ls3.json`): what
/// `safepix train` hands the learner, and the actors' planner and pacing
/// (`safepix_models::ls3::planning::ActorPart` reads those).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Ls3RunConfig {
    pub pretrain: PretrainConfig,
    /// Offline datasets and whether they train the value function.
    pub datasets: Vec<(PathBuf, bool)>,
    /// The offline phase's snapshot, published as version 1.
    pub checkpoint: PathBuf,
    /// U.
    pub iterations: usize,
    /// K.
    pub episodes_per_iteration: u64,
    /// Stop at the first iteration boundary after this many seconds of
    /// online phase; 0 = run all U iterations.
    #[serde(default)]
    pub time_limit_s: f64,
    /// How every actor plans. Absent from runs made before it moved here;
    /// `safepix train` and `resume` write it before they start an actor.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub planner: Option<Planning>,
    /// How this launch's actors pace their episodes.
    #[serde(default)]
    pub pacing: Pacing,
}

impl Ls3RunConfig {
    pub fn path(run_dir: &Path) -> PathBuf {
        RunDir::at(run_dir).ls3_run()
    }

    pub fn load(run_dir: &Path) -> anyhow::Result<Self> {
        let path = Self::path(run_dir);
        let text =
            std::fs::read_to_string(&path).with_context(|| format!("read {}", path.display()))?;
        serde_json::from_str(&text).with_context(|| format!("parse {}", path.display()))
    }
}

impl Ls3Episode {
    /// From an assembled episode of the pipeline.
    pub fn from_transitions(ep: &Episode, on_policy: bool) -> Self {
        let next = &ep.steps[1..];
        Self {
            frames: ep
                .steps
                .iter()
                .map(|t| t.frame[..FRAME_BYTES].to_vec())
                .collect(),
            actions: next
                .iter()
                .map(|t| t.action[..t.action_len as usize].to_vec())
                .collect(),
            rewards: next.iter().map(|t| t.reward).collect(),
            done: next
                .iter()
                .map(|t| t.flags & flags::TERMINAL != 0)
                .collect(),
            constraint: next
                .iter()
                .map(|t| t.flags & flags::CONSTRAINT != 0)
                .collect(),
            on_policy,
        }
    }
}

/// Writes a checkpoint atomically and durably: to a temporary file beside
/// it, synced, then a rename and a sync of the directory, so a reader never
/// sees a half-written one and an OS crash never loses one a later state
/// file names (`crate::durable`).
pub fn write_checkpoint(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    safepix_run_dir::durable::write_file(path, bytes)?;
    Ok(())
}

/// The seed stream of the offline episodes' order in a bounded replay buffer.
const OFFLINE_ORDER_STREAM: u64 = 0x006f_7264_6572;

/// run.mcap topics of the metrics lines.
pub const TOPIC_EPISODE: &str = "/ls3/episode";
pub const TOPIC_UPDATE: &str = "/ls3/update";

type Trained = Result<(Ls3Trainer, Ls3Data, BTreeMap<String, f32>, f64), NonFiniteLoss>;

/// Online phase state of the learner.
pub struct Online {
    cfg: Ls3RunConfig,
    run_dir: PathBuf,
    device: Device,
    /// The version actors act with now.
    pub version: u64,
    /// 1-based iteration being collected.
    pub iteration: usize,
    counted: u64,
    idle: Option<(Ls3Trainer, Ls3Data)>,
    worker: Option<JoinHandle<Trained>>,
    /// metrics.jsonl and the lines queued for run.mcap.
    pub metrics: MetricsLog,
    seed: u64,
    pub layout_hash: u64,
    /// Counted online episodes: how many, reached the goal, violated, return sum, env steps.
    pub episodes: u64,
    pub successes: u64,
    pub violations: u64,
    pub return_sum: f64,
    pub env_steps: u64,
    /// Episodes of older versions (stored, not counted).
    pub stale_episodes: u64,
    pub random_actions: u64,
    started: Instant,
    /// Counted episodes before this process (a resumed run's), left out of the ETA's rate.
    episodes_at_start: u64,
    progress: Progress,
    /// This iteration's counted episodes, written as they come
    /// (`RUN_DIR/online/iteration-NNNN.mcap`, finished before its update).
    iteration_file: Option<McapDataset>,
    /// Fault injection (`SAFEPIX_FAULT_NAN_WEIGHTS_AT_UPDATE`): a NaN written
    /// into the value network after this iteration's update.
    poison_at: Option<usize>,
    /// The time limit passed when an update was published.
    pub timed_out: bool,
}

/// A checkpoint's counters and the files of its trainer state
/// (`checkpoints/ls3-state.json`, written last, so it only ever names
/// complete files).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Ls3State {
    /// The version this checkpoint published (`policy-vN.bin`).
    pub published_version: u64,
    /// The iteration whose update it is; the online episodes of iterations
    /// 1..=iteration are in `online/`.
    pub iteration: usize,
    pub episodes: u64,
    pub successes: u64,
    pub violations: u64,
    /// The return sum's f64 bits (exact), and its value for reading.
    pub return_sum_bits: u64,
    pub return_sum: f64,
    pub env_steps: u64,
    pub random_actions: u64,
    pub stale_episodes: u64,
    /// Value and safe-set updates (their targets follow every `target_every`).
    pub target_counters: [usize; 2],
    /// Files under `checkpoints/`: every network and target, the optimizers.
    pub networks: String,
    pub optimizers: String,
    pub rng: String,
    /// The data D held: the offline datasets (`ls3.json`) and these files of
    /// online episodes, relative to the run directory (what resume reads).
    pub online_episodes: Vec<String>,
}

impl Ls3State {
    pub fn path(run_dir: &Path) -> PathBuf {
        RunDir::at(run_dir).ls3_state()
    }

    pub fn load(run_dir: &Path) -> anyhow::Result<Self> {
        let path = Self::path(run_dir);
        let text =
            std::fs::read_to_string(&path).with_context(|| format!("read {}", path.display()))?;
        serde_json::from_str(&text).with_context(|| format!("parse {}", path.display()))
    }
}

/// An episode's planned steps counted by their δ_S relaxations: entry `n`
/// is the steps whose plan met δ_S after `n` relaxations, up to the most
/// any step needed. The random fallbacks (and the reset frame) are left out.
pub fn relaxation_counts(ep: &Episode) -> Vec<u64> {
    let mut counts = vec![];
    for t in ep.steps.iter().skip(1) {
        if t.flags & flags::RANDOM_ACTION == 0 {
            let n = t.relaxations as usize;
            if counts.len() <= n {
                counts.resize(n + 1, 0);
            }
            counts[n] += 1;
        }
    }
    counts
}

/// The file of iteration `i`'s counted online episodes.
pub fn iteration_file(run_dir: &Path, i: usize) -> PathBuf {
    run_dir.join(iteration_name(i))
}

/// [`iteration_file`] relative to the run directory.
fn iteration_name(i: usize) -> String {
    format!("online/iteration-{i:04}.mcap")
}

impl std::fmt::Debug for Online {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Online")
            .field("version", &self.version)
            .field("iteration", &self.iteration)
            .field("episodes", &self.episodes)
            .finish_non_exhaustive()
    }
}

impl Online {
    /// Loads D and the offline snapshot; returns the state and the bytes of
    /// version 1. With `resume`, it continues from the last checkpoint
    /// instead: the trainer's whole state, D with the online episodes of
    /// every checkpointed iteration, the counters; the bytes are its version.
    pub fn start(run_dir: &Path, device: &Device, resume: bool) -> anyhow::Result<(Self, Vec<u8>)> {
        let cfg = Ls3RunConfig::load(run_dir)?;
        let nets = cfg.pretrain.nets();
        let bytes = std::fs::read(&cfg.checkpoint)
            .with_context(|| format!("read {}", cfg.checkpoint.display()))?;
        let train_cfg = TrainConfig::new()
            .with_kl_reduction(cfg.pretrain.vae_kl)
            .with_safe_set_gamma(cfg.pretrain.safe_set_gamma)
            .with_recursive_safe_set(cfg.pretrain.recursive_safe_set)
            .with_value_expectile(cfg.pretrain.value_expectile);
        let mut trainer = Ls3Trainer::new(nets.clone(), train_cfg, device);
        trainer
            .load_policy(&bytes)
            .with_context(|| format!("load {}", cfg.checkpoint.display()))?;
        let mut data = Ls3Data::new(cfg.pretrain.stack, nets.latent)
            .with_latent_noise(cfg.pretrain.latent_noise)
            .with_paired_latents(cfg.pretrain.paired_latents)
            .with_value_on_successes(cfg.pretrain.value_on_successes)
            .with_time_limit_terminal(cfg.pretrain.time_limit_terminal)
            .with_replay_capacity(cfg.pretrain.replay_capacity);
        let mut offline = vec![];
        for (path, on_policy) in &cfg.datasets {
            for ep in read_dataset(path).with_context(|| format!("read {}", path.display()))? {
                offline.push(Ls3Episode::from_recorded(&ep, *on_policy));
            }
        }
        if cfg.pretrain.replay_capacity > 0 {
            // A FIFO buffer drops the oldest first: fill it in a seeded random
            // order, as the reference shuffles its offline trajectories, so
            // the demonstrations do not age out before the constraint data.
            let mut rng = Rng::new(safepix_envs::rng::derive_seed(
                cfg.pretrain.seed,
                &[OFFLINE_ORDER_STREAM],
            ));
            for i in (1..offline.len()).rev() {
                offline.swap(i, rng.next_u64() as usize % (i + 1));
            }
        }
        for ep in offline {
            data.push(ep);
        }
        let resumed = if resume {
            let state = Ls3State::load(run_dir)?;
            let dir = RunDir::at(run_dir).checkpoints();
            let read = |name: &str| {
                let path = dir.join(name);
                std::fs::read(&path).with_context(|| format!("read {}", path.display()))
            };
            trainer
                .restore_state(&safepix_models::ls3::train::TrainerState {
                    networks: read(&state.networks)?,
                    optimizers: read(&state.optimizers)?,
                    target_counters: state.target_counters,
                })
                .with_context(|| format!("restore the trainer of {}", dir.display()))?;
            for name in &state.online_episodes {
                let path = run_dir.join(name);
                for ep in read_dataset(&path).with_context(|| format!("read {}", path.display()))? {
                    data.push(Ls3Episode::from_recorded(&ep, true));
                }
            }
            // The offline phase's lines and the checkpointed iterations'.
            crate::metrics::cut_to_checkpoint(run_dir, |v| {
                v["iteration"]
                    .as_u64()
                    .is_none_or(|i| i <= state.iteration as u64)
            })?;
            let bytes = read(&safepix_run_dir::policy_file(state.published_version))?;
            Some((state, bytes))
        } else {
            None
        };
        // The encoder does not train online: every latent is the one the
        // uninterrupted run computed.
        data.encode(&trainer.encoder(), device, true);
        let metrics = MetricsLog::open(run_dir)?;
        let mut online = Self {
            run_dir: run_dir.to_owned(),
            seed: cfg.pretrain.seed,
            layout_hash: policy_layout_hash(&nets, device),
            cfg,
            device: device.clone(),
            version: 1,
            iteration: 1,
            counted: 0,
            idle: Some((trainer, data)),
            worker: None,
            metrics,
            episodes: 0,
            successes: 0,
            violations: 0,
            return_sum: 0.0,
            env_steps: 0,
            stale_episodes: 0,
            random_actions: 0,
            started: Instant::now(),
            episodes_at_start: 0,
            progress: Progress::new(),
            iteration_file: None,
            timed_out: false,
            poison_at: std::env::var("SAFEPIX_FAULT_NAN_WEIGHTS_AT_UPDATE")
                .ok()
                .and_then(|v| v.parse().ok()),
        };
        let Some((state, bytes)) = resumed else {
            return Ok((online, bytes));
        };
        online.version = state.published_version;
        online.iteration = state.iteration + 1;
        online.episodes = state.episodes;
        online.episodes_at_start = state.episodes;
        online.successes = state.successes;
        online.violations = state.violations;
        online.return_sum = f64::from_bits(state.return_sum_bits);
        online.env_steps = state.env_steps;
        online.random_actions = state.random_actions;
        online.stale_episodes = state.stale_episodes;
        online.progress.line(&format!(
            "learner: ls3 resumed after iteration {} ({} online episodes); publishing version {}",
            state.iteration, state.episodes, state.published_version
        ));
        Ok((online, bytes))
    }

    /// All iterations done and the last update published (or the time
    /// limit passed at an update).
    pub fn done(&self) -> bool {
        self.iteration > self.cfg.iterations || self.timed_out
    }

    /// Takes one complete episode: logs it, and counts it toward K when every
    /// step was acted with the current version.
    pub fn on_episode(&mut self, ep: &Episode) -> anyhow::Result<()> {
        let current = ep.steps[1..]
            .iter()
            .all(|t| t.header.policy_version == self.version);
        let counts = current && self.worker.is_none() && !self.done();
        let summary = ep.summary(0);
        let random = ep
            .steps
            .iter()
            .filter(|t| t.flags & flags::RANDOM_ACTION != 0)
            .count() as u64;
        let relaxations = relaxation_counts(ep);
        if counts {
            self.counted += 1;
            self.episodes += 1;
            self.successes += u64::from(summary.success);
            self.violations += u64::from(summary.constraint_violated);
            self.return_sum += summary.episode_return;
            self.env_steps += summary.steps;
            self.random_actions += random;
            if let Some((_, data)) = &mut self.idle {
                data.push(Ls3Episode::from_transitions(ep, true));
            }
            if self.iteration_file.is_none() {
                let path = iteration_file(&self.run_dir, self.iteration);
                std::fs::create_dir_all(path.parent().expect("online/"))
                    .with_context(|| format!("create {}", path.display()))?;
                let mut meta = std::collections::BTreeMap::new();
                meta.insert("algo".into(), "ls3".into());
                meta.insert("iteration".into(), self.iteration.to_string());
                meta.insert("policy_version".into(), self.version.to_string());
                meta.insert("seed".into(), self.seed.to_string());
                self.iteration_file =
                    Some(McapDataset::create(&path.with_extension("mcap.tmp"), meta)?);
            }
            self.iteration_file
                .as_mut()
                .expect("opened above")
                .write_episode(ep)?;
        } else {
            self.stale_episodes += 1;
        }
        self.metrics.log(
            TOPIC_EPISODE,
            serde_json::json!({
                "kind": "episode",
                "iteration": self.iteration,
                "policy_version": summary.policy_version,
                "counted": counts,
                "online_episode": if counts { Some(self.episodes) } else { None },
                "actor_id": summary.actor_id,
                "steps": summary.steps,
                "return": summary.episode_return,
                "success": summary.success,
                "violation": summary.constraint_violated,
                "random_actions": random,
                // Planned steps by how many times δ_S was relaxed (0: the base
                // δ_S held); the random fallbacks are not among them.
                "relaxations": relaxations,
                "relaxed_steps": relaxations.iter().skip(1).sum::<u64>(),
                "success_rate": self.successes as f64 / self.episodes.max(1) as f64,
                "violation_rate": self.violations as f64 / self.episodes.max(1) as f64,
            }),
        )?;
        if counts {
            let total = self.cfg.iterations as u64 * self.cfg.episodes_per_iteration;
            let elapsed = self.started.elapsed().as_secs_f64();
            let (iteration, iterations) = (self.iteration, self.cfg.iterations);
            let (episodes, successes, violations) =
                (self.episodes, self.successes, self.violations);
            let done_here = episodes - self.episodes_at_start;
            self.progress.throttled("ls3", episodes, total, || {
                format!(
                    "ls3 {} iteration {iteration}/{iterations} · episodes {episodes}/{total} · success {successes} · violations {violations} · {} elapsed, ETA {}",
                    bar(episodes, total, 20),
                    clock(elapsed),
                    eta(elapsed, done_here, total.saturating_sub(episodes)),
                )
            });
        }
        if self.counted >= self.cfg.episodes_per_iteration && self.worker.is_none() {
            self.start_update()?;
        }
        Ok(())
    }

    fn start_update(&mut self) -> anyhow::Result<()> {
        // The iteration's episodes are on disk (complete) before its update.
        let path = iteration_file(&self.run_dir, self.iteration);
        let file = self
            .iteration_file
            .take()
            .context("no episodes were counted")?;
        file.finish()?;
        safepix_run_dir::durable::rename_synced(&path.with_extension("mcap.tmp"), &path)?;
        let (mut trainer, mut data) = self.idle.take().context("an update is already running")?;
        let steps = self.cfg.pretrain.online_model_steps();
        let batch = self.cfg.pretrain.model_batch;
        let device = self.device.clone();
        let seed = self.seed ^ (self.iteration as u64) << 20;
        self.worker = Some(std::thread::spawn(move || {
            let started = Instant::now();
            let mut rng = Rng::new(seed);
            // burn's noise too, so an update is a function of its inputs.
            device.seed(seed);
            data.encode(&trainer.encoder(), &device, false);
            let mut last: BTreeMap<String, f32> = BTreeMap::new();
            let mut log = |name: &'static str, _step: usize, loss: f32| {
                last.insert(name.to_owned(), loss);
            };
            train_models(&data, &mut trainer, &steps, batch, &mut rng, &mut log)?;
            Ok((trainer, data, last, started.elapsed().as_secs_f64()))
        }));
        Ok(())
    }

    /// When an update has finished: the bytes of the next version to publish.
    pub fn poll(&mut self) -> anyhow::Result<Option<Vec<u8>>> {
        if !self.worker.as_ref().is_some_and(JoinHandle::is_finished) {
            return Ok(None);
        }
        let worker = self.worker.take().expect("checked above");
        let (mut trainer, data, losses, seconds) = worker
            .join()
            .map_err(|_| anyhow::anyhow!("the LS³ update thread panicked"))??;
        if self.poison_at == Some(self.iteration) {
            trainer.poison_value();
        }
        let policy = trainer.policy();
        if let Some((parameter, values)) = safepix_models::first_non_finite(&policy) {
            anyhow::bail!(
                "refusing to publish LS³ version {}: {values} value(s) of parameter `{parameter}` are not finite",
                self.version + 1
            );
        }
        let bytes = safepix_models::save_module(&policy);
        // Atomic checkpoint of the version about to be published.
        let ckpt = RunDir::at(&self.run_dir).policy(self.version + 1);
        write_checkpoint(&ckpt, &bytes)?;
        // The trainer's whole state beside it: every network and target, the
        // optimizers' states and the target counters, in files of this
        // version; ls3-state.json last, so it only names complete files.
        let dir = RunDir::at(&self.run_dir).checkpoints();
        let published = self.version + 1;
        let trainer_state = trainer.state_bytes()?;
        let networks = format!("ls3-networks-v{published}.bin");
        let optimizers = format!("ls3-optim-v{published}.bin");
        write_checkpoint(&dir.join(&networks), &trainer_state.networks)?;
        write_checkpoint(&dir.join(&optimizers), &trainer_state.optimizers)?;
        let state = Ls3State {
            published_version: published,
            iteration: self.iteration,
            episodes: self.episodes,
            successes: self.successes,
            violations: self.violations,
            return_sum_bits: self.return_sum.to_bits(),
            return_sum: self.return_sum,
            env_steps: self.env_steps,
            random_actions: self.random_actions,
            stale_episodes: self.stale_episodes,
            target_counters: trainer_state.target_counters,
            networks,
            optimizers,
            rng: "each update's sampler and burn's RNG are seeded from (seed, iteration)".into(),
            online_episodes: (1..=self.iteration).map(iteration_name).collect(),
        };
        // The lines a resume keeps are on disk before the state that counts them.
        self.metrics.sync()?;
        write_checkpoint(
            &Ls3State::path(&self.run_dir),
            serde_json::to_string_pretty(&state)?.as_bytes(),
        )?;
        // The previous version's state files are superseded.
        for name in [
            format!("ls3-networks-v{}.bin", self.version),
            format!("ls3-optim-v{}.bin", self.version),
        ] {
            let _ = std::fs::remove_file(dir.join(name));
        }
        self.metrics.log(
            TOPIC_UPDATE,
            serde_json::json!({
                "kind": "update",
                "iteration": self.iteration,
                "published_version": self.version + 1,
                "seconds": seconds,
                "seconds_since_start": self.started.elapsed().as_secs_f64(),
                "transitions": data.transitions(),
                "losses": losses,
            }),
        )?;
        self.progress.line(&format!(
            "learner: ls3 iteration {} trained in {seconds:.1} s; publishing version {}",
            self.iteration,
            self.version + 1
        ));
        self.idle = Some((trainer, data));
        self.version += 1;
        self.iteration += 1;
        self.counted = 0;
        let limit = self.cfg.time_limit_s;
        if limit > 0.0 && self.started.elapsed().as_secs_f64() >= limit && !self.done() {
            self.timed_out = true;
            self.progress.line(&format!(
                "learner: the time limit ({limit} s) passed; stopping after iteration {}",
                self.iteration - 1
            ));
        }
        Ok(Some(bytes))
    }

    /// The paper's table figures over every counted online episode.
    pub fn summary(&self) -> serde_json::Value {
        let n = self.episodes.max(1) as f64;
        serde_json::json!({
            "episodes_online": self.episodes,
            "success_rate": self.successes as f64 / n,
            "violation_rate": self.violations as f64 / n,
            "mean_return": self.return_sum / n,
            "env_steps": self.env_steps,
            "stale_episodes": self.stale_episodes,
            "random_actions": self.random_actions,
            "final_policy_version": self.version,
            "iterations_done": self.iteration - 1,
            "timed_out": self.timed_out,
            "data_transitions": self.idle.as_ref().map(|(_, d)| d.transitions()),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn progress_bar_and_clock() {
        assert_eq!(bar(0, 10, 10), "[----------]");
        assert_eq!(bar(5, 10, 10), "[#####-----]");
        assert_eq!(bar(10, 10, 4), "[####]");
        assert_eq!(clock(12.4), "12s");
        assert_eq!(clock(245.0), "4m05s");
        assert_eq!(clock(3720.0), "1h02m");
        assert_eq!(clock(f64::INFINITY), "?");
    }
}
