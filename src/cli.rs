//! Command-line interface: `collect`, `bench`, and the `learner` / `actor`
//! process entry points the supervisor and `scripts/launch.sh` start.

use safepix_run_dir::RunDir;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use clap::{Args, Parser, Subcommand, ValueEnum};
use safepix_actors::{ActorConfig, EXIT_SCHEMA_MISMATCH, FrameSource, Transport};
use safepix_envs::{EnvKind, PolicyKind};
use safepix_learner::{LearnerConfig, Mode};
use safepix_shm_schemas::SCHEMA_VERSION;

use crate::args::{CollectArgs, DeviceArg, FramesArg};
use crate::{bench, supervisor};

#[derive(Debug, Parser)]
#[command(
    name = "safepix",
    version,
    about = "Safe reinforcement learning from pixels over a zero-copy multi-process pipeline",
    after_help = "With no command: `safepix train` at its defaults, LS³ on Navigation at the `quick` preset, into runs/ls3-navigation-quick-s0 (or the first free runs/ls3-navigation-quick-s0-N beside it). Its time on a named machine: BENCHMARKS.md, \"What a user gets from it\"."
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Collect complete episodes with a scripted policy into an MCAP dataset
    /// (learner + K actor processes over shared memory).
    Collect(CollectArgs),
    /// Throughput benchmarks; print JSON with `--json`.
    #[command(subcommand)]
    Bench(BenchCommand),
    /// Write what the agent sees as a PNG: the frame after `--steps` steps of a
    /// scripted policy from a seeded reset (0 = the reset frame).
    Snapshot(crate::snapshot::SnapshotArgs),
    /// One Safety-Gym task over stdin / stdout for the parity runner
    /// (scripts/parity): `reset SEED`, `step A0 A1 …`, `quit`; one env step per step.
    ParityEnv {
        #[arg(long)]
        env: safepix_envs::EnvKind,
    },
    /// Print the shared-memory contract as JSON: message types (pinned names,
    /// sizes, field offsets), flags, and a run's service names and iceoryx2
    /// configuration (what foreign readers such as python/safepix_tap mirror).
    Layout {
        #[arg(long, value_parser = parse_hex, default_value = "0")]
        run_id: u64,
    },
    /// Remove the shared memory and files of runs whose processes are all dead
    /// (every run on this host, or one with `--run-id`).
    Cleanup {
        #[arg(long, value_parser = parse_hex)]
        run_id: Option<u64>,
    },
    /// Offline phase of a learner mode (LS³: VAE, dynamics, value, safe set,
    /// constraint and goal models from datasets) into a run directory.
    Pretrain(crate::pretrain::PretrainArgs),
    /// Train a learner mode end to end (LS³: the offline phase, then U online
    /// iterations of K planned episodes over the pipeline) into a run directory.
    Train(crate::train::TrainArgs),
    /// What an LS³ run's networks say about stored episodes, step by step
    /// (safe set, constraint, goal, value, beside the recorded state and
    /// action; with --plan, whether the planner
    /// finds a feasible plan and what none met), as JSON lines.
    Inspect(crate::inspect::InspectArgs),
    /// Continue a stopped or killed training run from its last checkpoint
    /// (LS³: the trainer's state, counters, and D rebuilt from the datasets and
    /// the online episodes; Safe SLAC: networks, optimizers, λ, counters, and
    /// the replay rebuilt from its log).
    Resume {
        #[arg(long)]
        run_dir: PathBuf,
        /// LS³: run the online iterations on to U = this many, more than the
        /// run has done; a finished run goes on from its last iteration
        /// (its config.toml and ls3.json then say this U).
        #[arg(long)]
        iterations: Option<usize>,
    },
    /// Draw a training run's plots again from its metrics.jsonl (LS³:
    /// plots/learning_curves.png; Safe SLAC, a run with slac.json:
    /// plots/safe_slac_curves.png), or into `--out`.
    Plot {
        #[arg(long)]
        run_dir: PathBuf,
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Gather finished runs of one configuration, one per seed, from any
    /// directories (other sweeps, other days, other machines) into the
    /// table and plot `train --seeds` writes: OUT/seeds.md, OUT/seeds.json,
    /// OUT/plots/seeds.png. Runs nothing.
    Seeds {
        /// A finished run's directory; repeat it, one per seed.
        #[arg(long = "run-dir", required = true)]
        run_dirs: Vec<PathBuf>,
        #[arg(long)]
        out: PathBuf,
        /// Also copy each run's record (its configuration, summary and the
        /// online lines of its metrics, a few hundred KiB) into
        /// OUT/seed-S, so the table and plot can be gathered again, with
        /// more seeds, after the run directories are gone.
        #[arg(long)]
        keep: bool,
    },
    /// Run the learner process of a run (started by the supervisor or scripts/launch.sh).
    Learner(LearnerArgs),
    /// Run one actor process of a run (started by the supervisor or scripts/launch.sh).
    Actor(ActorArgs),
    /// Serve the runs of a learner host on this actor host: connect to its
    /// cluster hub (`SAFEPIX_CLUSTER_LISTEN` on the learner host), start this
    /// host's actors for every run it announces, forward their transitions
    /// and bring weights and control down (docs/CLUSTER.md).
    Agent(crate::cluster::AgentArgs),
    /// Hold an iceoryx2 node named after a remote actor incarnation until
    /// SIGTERM (started by the cluster hub; its SIGKILL tells the learner
    /// that remote actor died).
    #[command(hide = true)]
    ProxyNode {
        #[arg(long, value_parser = parse_hex)]
        run_id: u64,
        #[arg(long)]
        actor: u32,
        #[arg(long)]
        incarnation: u32,
    },
}

#[derive(Debug, Subcommand)]
enum BenchCommand {
    /// Step + render of one env instance on one core.
    Env(bench::EnvBenchArgs),
    /// Frames per second through the pipeline: shared memory vs render-only vs a Unix-socket copy.
    Pipeline(bench::PipelineBenchArgs),
    /// One learner update or actor plan: milliseconds per call.
    Learner(bench::LearnerBenchArgs),
    /// The MCAP dataset writer's frame encodings side by side: protobuf
    /// (the default) and JSON with base64; file size, write and read speed.
    Mcap(bench::McapBenchArgs),
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum LearnerModeArg {
    Collect,
    Bench,
    Ls3,
    SafeSlac,
}

/// What every process of a run is told alike (`supervisor::common_args`
/// writes these flags).
#[derive(Debug, Clone, Args)]
pub struct RunArgs {
    /// Run id (hex), shared by every process of the run.
    #[arg(long, value_parser = parse_hex)]
    pub run_id: u64,
    /// Actor slots of the run (sizes its services).
    #[arg(long, default_value_t = 2)]
    pub actors: usize,
    /// Envs per actor process.
    #[arg(long, default_value_t = 1)]
    pub envs_per_actor: usize,
    #[arg(long, default_value = "navigation")]
    pub env: EnvKind,
    #[arg(long, default_value = "teacher")]
    pub policy: PolicyKind,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// The LS³ teacher's action noise σ (default: the task's reference).
    #[arg(long)]
    pub teacher_noise: Option<f64>,
    /// LS³ tasks: episodes go on to the horizon T after the goal, as the
    /// authors run them (default: the goal ends an episode).
    #[arg(long)]
    pub run_to_horizon: bool,
    /// LS³ constraint data start where the teacher's do, not at a random
    /// state (the authors' Reacher).
    #[arg(long)]
    pub fixed_constraint_start: bool,
}

impl RunArgs {
    /// How the run builds its tasks.
    pub fn env_options(&self) -> safepix_envs::EnvOptions {
        env_options(self.run_to_horizon, self.fixed_constraint_start)
    }
}

/// The [`safepix_envs::EnvOptions`] of the two flags.
pub fn env_options(run_to_horizon: bool, fixed_constraint_start: bool) -> safepix_envs::EnvOptions {
    safepix_envs::EnvOptions {
        goal_ends_episode: !run_to_horizon,
        constraint_random_start: !fixed_constraint_start,
    }
}

#[derive(Debug, Clone, Args)]
pub struct LearnerArgs {
    #[command(flatten)]
    pub run: RunArgs,
    #[arg(long, value_enum, default_value = "collect")]
    pub mode: LearnerModeArg,
    /// Collect: complete episodes to write.
    #[arg(long, default_value_t = 50)]
    pub episodes: u64,
    /// Collect: output MCAP file.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Bench: seconds to measure.
    #[arg(long, default_value_t = 5.0)]
    pub seconds: f64,
    /// Bench: receive over this Unix socket instead of shared memory (copy baseline).
    #[arg(long)]
    pub socket: Option<PathBuf>,
    /// Ls3, safe-slac: the run directory `safepix train` prepared
    /// (ls3.json and the offline checkpoint; slac.json).
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// Ls3, safe-slac: continue the run in --run-dir from its last checkpoint.
    #[arg(long)]
    pub resume: bool,
    /// Ls3, safe-slac: the burn device the models train on.
    #[arg(long, value_enum, default_value = "cpu")]
    pub device: DeviceArg,
    /// Ls3, safe-slac: serve the live view on 127.0.0.1:PORT (`safepix train --live`).
    #[arg(long)]
    pub live: Option<u16>,
}

#[derive(Debug, Clone, Copy, ValueEnum, PartialEq, Eq)]
pub enum TransportArg {
    Shm,
    Socket,
    None,
}

#[derive(Debug, Clone, Args)]
pub struct ActorArgs {
    #[command(flatten)]
    pub run: RunArgs,
    #[arg(long)]
    pub actor_id: u32,
    #[arg(long, default_value_t = 0)]
    pub incarnation: u32,
    #[arg(long, value_enum, default_value = "render")]
    pub frames: FramesArg,
    #[arg(long, value_enum, default_value = "shm")]
    pub transport: TransportArg,
    /// Socket path for `--transport socket`.
    #[arg(long)]
    pub socket: Option<PathBuf>,
    /// Stop after this many seconds (benchmarks).
    #[arg(long)]
    pub max_seconds: Option<f64>,
    /// Seconds to wait for the learner's Start before giving up.
    #[arg(long, default_value_t = 60.0)]
    pub start_timeout: f64,
    /// Cap at this many env steps per second.
    #[arg(long)]
    pub max_steps_per_sec: Option<f64>,
    /// Plan with the learner's LS³ networks; the run directory's ls3.json
    /// holds the planner and the pacing (`safepix_models::ls3::planning`).
    #[arg(long, conflicts_with = "slac_run_dir")]
    pub ls3_run_dir: Option<PathBuf>,
    /// Act with the learner's Safe SLAC policy; the run directory holds
    /// slac.json (network sizes, warm-up, pacing, evaluation).
    #[arg(long)]
    pub slac_run_dir: Option<PathBuf>,
    /// The burn device the LS³ planner or the Safe SLAC filter and actor
    /// run on.
    #[arg(long, value_enum, default_value = "cpu")]
    pub device: DeviceArg,
    /// Safe SLAC deterministic mode: continue the step and episode counts of
    /// the run's checkpoint (a resumed run).
    #[arg(long)]
    pub slac_resume: bool,
}

fn parse_hex(s: &str) -> Result<u64, String> {
    u64::from_str_radix(s.trim_start_matches("0x"), 16)
        .map_err(|e| format!("run id {s:?} is not hex: {e}"))
}

impl LearnerArgs {
    pub fn to_config(&self) -> anyhow::Result<LearnerConfig> {
        let mode = match self.mode {
            LearnerModeArg::Collect => Mode::Collect {
                episodes: self.episodes,
                out: self
                    .out
                    .clone()
                    .context("--out is required in collect mode")?,
            },
            LearnerModeArg::Bench => Mode::Bench {
                seconds: self.seconds,
                socket: self.socket.clone(),
            },
            LearnerModeArg::Ls3 => Mode::Ls3 {
                device: self.device.choice(),
                resume: self.resume,
                run_dir: self
                    .run_dir
                    .clone()
                    .context("--run-dir is required in ls3 mode")?,
            },
            LearnerModeArg::SafeSlac => Mode::SafeSlac {
                device: self.device.choice(),
                resume: self.resume,
                run_dir: self
                    .run_dir
                    .clone()
                    .context("--run-dir is required in safe-slac mode")?,
            },
        };
        // Test hook: advertise another schema version, to prove that actors
        // refuse a learner built from another version.
        let advertised_schema = match std::env::var("SAFEPIX_ADVERTISE_SCHEMA_VERSION") {
            Ok(v) => v
                .parse()
                .context("SAFEPIX_ADVERTISE_SCHEMA_VERSION must be an integer")?,
            Err(_) => SCHEMA_VERSION,
        };
        Ok(LearnerConfig {
            run_id: self.run.run_id,
            actors: self.run.actors,
            envs_per_actor: self.run.envs_per_actor,
            env: self.run.env,
            policy: self.run.policy,
            teacher_noise: self.run.teacher_noise,
            env_options: self.run.env_options(),
            seed: self.run.seed,
            mode,
            advertised_schema,
            live: self.live,
        })
    }
}

impl ActorArgs {
    pub fn to_config(&self) -> anyhow::Result<ActorConfig> {
        let transport = match self.transport {
            TransportArg::Shm => Transport::Shm,
            TransportArg::Socket => Transport::Socket(
                self.socket
                    .clone()
                    .context("--socket is required with --transport socket")?,
            ),
            TransportArg::None => Transport::None,
        };
        Ok(ActorConfig {
            run_id: self.run.run_id,
            actor_id: self.actor_id,
            incarnation: self.incarnation,
            actors: self.run.actors,
            envs_per_actor: self.run.envs_per_actor,
            env: self.run.env,
            policy: self.run.policy,
            teacher_noise: self.run.teacher_noise,
            env_options: self.run.env_options(),
            seed: self.run.seed,
            frames: match self.frames {
                FramesArg::Render => FrameSource::Render,
                FramesArg::Synthetic => FrameSource::Synthetic,
            },
            transport,
            max_seconds: self.max_seconds,
            max_steps_per_sec: self.max_steps_per_sec,
            start_timeout: Duration::from_secs_f64(self.start_timeout),
            ls3: self
                .ls3_run_dir
                .as_deref()
                .map(|dir| safepix_actors::Ls3Acting::load(dir, self.device.choice()))
                .transpose()?,
            slac: self
                .slac_run_dir
                .clone()
                .map(|dir| {
                    let acting = safepix_actors::slac::SlacActing::load(dir, self.device.choice())?;
                    if self.slac_resume {
                        acting.resume_from_checkpoint()
                    } else {
                        Ok(acting)
                    }
                })
                .transpose()?,
        })
    }
}

/// Parses the command line and runs it; returns the process exit code.
pub fn run() -> anyhow::Result<i32> {
    let cli = Cli::parse();
    match cli.command {
        None => {
            // The embedded default job: `safepix train` at the `quick` preset
            // (LS³ on Navigation, configs/quick.toml).
            #[derive(Parser)]
            struct Wrapper {
                #[command(flatten)]
                args: crate::train::TrainArgs,
            }
            train(&Wrapper::parse_from(["safepix"]).args)
        }
        Some(Command::Collect(args)) => supervisor::collect(&args),
        Some(Command::Bench(BenchCommand::Env(args))) => bench::env(&args),
        Some(Command::Bench(BenchCommand::Pipeline(args))) => bench::pipeline(&args),
        Some(Command::Bench(BenchCommand::Learner(args))) => bench::learner(&args),
        Some(Command::Bench(BenchCommand::Mcap(args))) => bench::mcap(&args),
        Some(Command::Snapshot(args)) => crate::snapshot::run(&args),
        Some(Command::Inspect(args)) => crate::inspect::run(&args),
        Some(Command::ParityEnv { env }) => crate::parity::run(env),
        Some(Command::Layout { run_id }) => {
            println!(
                "{}",
                serde_json::to_string_pretty(&crate::layout::layout(run_id))?
            );
            Ok(0)
        }
        Some(Command::Pretrain(args)) => crate::pretrain::run(&args),
        Some(Command::Train(args)) => train(&args),
        Some(Command::Resume {
            run_dir,
            iterations,
        }) => resume(&run_dir, iterations),
        Some(Command::Plot { run_dir, out }) => crate::plots::replot(&run_dir, out.as_deref()),
        Some(Command::Seeds {
            run_dirs,
            out,
            keep,
        }) => crate::seeds::gather(&run_dirs, &out, keep),
        Some(Command::Cleanup { run_id }) => {
            let runs = match run_id {
                Some(id) => {
                    let c = safepix_shm_schemas::topology::cleanup_run(id)?;
                    eprintln!(
                        "safepix: run {id:016x}: {} dead node(s), {} shm file(s) removed",
                        c.dead_nodes, c.shm_files
                    );
                    vec![id]
                }
                None => safepix_shm_schemas::topology::sweep_stale_runs(Duration::ZERO),
            };
            println!(
                "{}",
                serde_json::json!({"removed": runs.iter().map(|r| format!("{r:016x}")).collect::<Vec<_>>()})
            );
            Ok(0)
        }
        Some(Command::Agent(args)) => crate::cluster::agent(&args),
        Some(Command::ProxyNode {
            run_id,
            actor,
            incarnation,
        }) => crate::cluster::proxy_node(run_id, actor, incarnation),
        Some(Command::Learner(args)) => {
            let report = safepix_learner::run(&args.to_config()?)?;
            println!("{}", serde_json::to_string(&report)?);
            Ok(if report.interrupted { 130 } else { 0 })
        }
        Some(Command::Actor(args)) => match safepix_actors::run(&args.to_config()?) {
            Ok(report) => {
                println!("{}", serde_json::to_string(&report)?);
                Ok(0)
            }
            Err(e @ safepix_actors::ActorError::Schema(_)) => {
                eprintln!("safepix actor {}: {e}", args.actor_id);
                Ok(EXIT_SCHEMA_MISMATCH)
            }
            Err(e) => Err(e.into()),
        },
    }
}

/// `safepix train`: LS³ or Safe SLAC, one run or a sweep of seeds.
fn train(args: &crate::train::TrainArgs) -> anyhow::Result<i32> {
    match (args.base.algo, &args.seeds) {
        (crate::pretrain::Algo::SafeSlac, Some(seeds)) => crate::seeds::run_slac(args, &seeds.0),
        (crate::pretrain::Algo::SafeSlac, None) => crate::slac::run(args),
        (crate::pretrain::Algo::Ls3, Some(seeds)) => crate::seeds::run(args, &seeds.0),
        (crate::pretrain::Algo::Ls3, None) => crate::train::run(args),
    }
}

/// `safepix resume --run-dir DIR`: the algorithm its `config.toml` names.
fn resume(dir: &std::path::Path, iterations: Option<usize>) -> anyhow::Result<i32> {
    let table: toml::Table = crate::config::read_run_config(dir)?;
    match table.get("algo").and_then(toml::Value::as_str) {
        Some("safe-slac") => {
            anyhow::ensure!(
                iterations.is_none(),
                "--iterations is LS³'s (its online iterations U); a Safe SLAC run's length is `slac.env_steps`"
            );
            crate::slac::resume(dir)
        }
        Some("ls3") => crate::train::resume(dir, iterations),
        other => anyhow::bail!(
            "{}: `algo` is {other:?}; resume knows \"ls3\" and \"safe-slac\"",
            RunDir::at(dir).config().display()
        ),
    }
}

/// Every `safepix …` command the documentation shows, as `(file:line,
/// arguments after the program name)`: the command lines of fenced code
/// blocks (`safepix …`, `target/release/safepix …`, `cargo run --release --
/// …`, `scripts/launch.sh … -- …`) and the inline spans that are a whole
/// command, not a synopsis (no `[`, `|`, `…` or `<`, no upper-case
/// placeholder such as `DIR` or `E`) nor a mention (no flag value, as in
/// `safepix inspect --plan`).
#[cfg(test)]
fn documented_commands(file: &str, text: &str) -> Vec<(String, Vec<String>)> {
    let mut found = Vec::new();
    let mut fenced = false;
    let mut pending = String::new();
    for (i, line) in text.lines().enumerate() {
        let at = format!("{file}:{}", i + 1);
        if line.trim_start().starts_with("```") {
            fenced = !fenced;
            continue;
        }
        if fenced {
            pending.push_str(line.trim_end_matches('\\'));
            pending.push(' ');
            if line.ends_with('\\') {
                continue;
            }
            if let Some(args) = command_args(&split_words(&std::mem::take(&mut pending))) {
                found.push((at, args));
            }
            continue;
        }
        for span in line.split('`').skip(1).step_by(2) {
            let words = split_words(span);
            let synopsis = span.contains(['[', '|', '…', '<'])
                || words
                    .iter()
                    .any(|w| w.len() <= 8 && w.chars().all(|c| c.is_ascii_uppercase() || c == '_'));
            // A mention (`safepix resume`, `safepix inspect --plan`) names a
            // command or flag; a span with a flag's value is a command.
            let valued = words.iter().skip(2).any(|w| !w.starts_with('-'));
            if words.first().is_some_and(|w| w == "safepix") && valued && !synopsis {
                found.push((at.clone(), words[1..].to_vec()));
            }
        }
    }
    found
}

/// The arguments after the program of a shell line that runs `safepix`,
/// up to its first comment or shell operator.
#[cfg(test)]
fn command_args(words: &[String]) -> Option<Vec<String>> {
    let end = words
        .iter()
        .position(|w| {
            w.starts_with('#') || ["|", "&&", ";", "&", ">", "2>&1", "||"].contains(&w.as_str())
        })
        .unwrap_or(words.len());
    let mut words = &words[..end];
    while words
        .first()
        .is_some_and(|w| w.contains('=') && !w.starts_with('-'))
    {
        words = &words[1..]; // VAR=value before the command
    }
    let program = words.first()?;
    let rest = &words[1..];
    if program == "safepix" || program.ends_with("/safepix") {
        return Some(rest.to_vec());
    }
    let after_dashes = || {
        rest.iter()
            .position(|w| w == "--")
            .map(|p| rest[p + 1..].to_vec())
    };
    if program == "cargo" && rest.first().is_some_and(|w| w == "run") {
        return Some(after_dashes().unwrap_or_default());
    }
    if program.ends_with("launch.sh") {
        return after_dashes();
    }
    None
}

/// Shell words, with single and double quotes.
#[cfg(test)]
fn split_words(line: &str) -> Vec<String> {
    let (mut words, mut word, mut quote, mut any) = (Vec::new(), String::new(), None, false);
    for c in line.chars() {
        match (quote, c) {
            (None, '\'' | '"') => (quote, any) = (Some(c), true),
            (Some(q), c) if c == q => quote = None,
            (None, c) if c.is_whitespace() => {
                if any {
                    words.push(std::mem::take(&mut word));
                }
                any = false;
            }
            (_, c) => (word.push(c), any = true).1,
        }
    }
    if any {
        words.push(word);
    }
    words
}

#[cfg(test)]
mod doc_tests {
    use super::*;

    /// `safepix pretrain`'s flags as parsed from `flags`.
    fn pretrain_args(flags: &[&str]) -> crate::pretrain::PretrainArgs {
        #[derive(Parser)]
        struct Wrap {
            #[command(flatten)]
            args: crate::pretrain::PretrainArgs,
        }
        Wrap::try_parse_from(std::iter::once("pretrain").chain(flags.iter().copied()))
            .unwrap()
            .args
    }

    fn pretrain_config(flags: &[&str]) -> safepix_learner::ls3::PretrainConfig {
        crate::pretrain::base_config(&pretrain_args(flags))
            .unwrap()
            .pretrain
    }

    /// The help text of `--NAME` among the flags `A` defines.
    fn help_of<A: clap::Args>(name: &str) -> String {
        A::augment_args(clap::Command::new("safepix"))
            .get_arguments()
            .find(|a| a.get_long() == Some(name))
            .and_then(|a| a.get_help())
            .unwrap_or_else(|| panic!("--{name} has a help text"))
            .to_string()
            .replace('\n', " ")
    }

    /// Every preset default `--help` states is the value the code uses.
    #[test]
    fn the_help_texts_state_the_defaults_the_code_uses() {
        let cases = [
            ("smoke", &["--preset", "smoke"][..]),
            ("quick", &["--preset", "quick"][..]),
            ("cpu", &["--preset", "cpu"][..]),
            ("Reacher cpu", &["--preset", "cpu", "--env", "reacher"][..]),
            ("paper", &["--preset", "paper"][..]),
        ];
        let iterations = help_of::<crate::train::TrainArgs>("iterations");
        let episodes = help_of::<crate::train::TrainArgs>("episodes-per-iteration");
        for (label, flags) in cases {
            let cfg = crate::pretrain::base_config(&pretrain_args(flags)).unwrap();
            for (help, value) in [
                (&iterations, cfg.iterations),
                (&episodes, cfg.episodes_per_iteration as usize),
            ] {
                let said = format!(" {label} {value},");
                let said_last = format!(" {label} {value})");
                assert!(
                    help.contains(&said) || help.contains(&said_last),
                    "{help:?} should say {label} {value}"
                );
            }
        }
        // The divisor of the spec's model steps each preset uses.
        let divisor = help_of::<crate::pretrain::PretrainArgs>("model-steps-divisor");
        for preset in ["smoke", "cpu", "paper"] {
            let stated: usize = divisor
                .split(&format!("{preset} "))
                .nth(1)
                .and_then(|rest| rest.split([',', ';', ')']).next())
                .and_then(|d| d.trim().parse().ok())
                .unwrap_or_else(|| panic!("{divisor:?} states {preset}'s divisor"));
            let used = pretrain_config(&["--preset", preset]);
            let mut divided = used.clone();
            divided.set_model_steps_divisor(stated);
            assert_eq!(divided.steps, used.steps, "{preset}: {divisor:?}");
            assert_eq!(
                divided.online_steps, used.online_steps,
                "{preset}: {divisor:?}"
            );
        }
        let reacher = pretrain_config(&["--preset", "cpu", "--env", "reacher"]);
        let cpu = pretrain_config(&["--preset", "cpu"]);
        let factor = crate::pretrain::REACHER_CPU_MODEL_STEPS_FACTOR;
        assert!(divisor.contains(&format!("trains {factor} × the spec's")));
        assert_eq!(
            reacher.steps,
            cpu.steps
                .map(|s| s * crate::pretrain::REACHER_CPU_MODEL_STEPS_FACTOR)
        );
        // Every collection policy is named in `collect --policy`'s help.
        let collect = help_of::<crate::cli::CollectArgs>("policy");
        for policy in safepix_envs::PolicyKind::ALL {
            assert!(
                collect.contains(&policy.to_string()),
                "{collect:?} names {policy}"
            );
        }
    }

    fn docs() -> Vec<(String, String)> {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        let mut files = vec![root.join("README.md")];
        let mut in_docs: Vec<_> = std::fs::read_dir(root.join("docs"))
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|e| e == "md"))
            .collect();
        in_docs.sort();
        files.extend(in_docs);
        files
            .into_iter()
            .map(|p| {
                let name = p.strip_prefix(root).unwrap().display().to_string();
                (name, std::fs::read_to_string(&p).unwrap())
            })
            .collect()
    }

    /// What `clap` says of each documented command that does not parse.
    fn unparsed(file: &str, text: &str) -> Vec<String> {
        documented_commands(file, text)
            .into_iter()
            .filter_map(|(at, args)| {
                let argv = std::iter::once("safepix".to_string()).chain(args.iter().cloned());
                Cli::try_parse_from(argv)
                    .err()
                    .filter(|e| {
                        !matches!(
                            e.kind(),
                            clap::error::ErrorKind::DisplayHelp
                                | clap::error::ErrorKind::DisplayVersion
                        )
                    })
                    .map(|e| format!("{at}: safepix {}: {}", args.join(" "), e.render()))
            })
            .collect()
    }

    #[test]
    fn every_documented_command_parses() {
        let mut failures = Vec::new();
        let mut commands = 0;
        for (file, text) in docs() {
            commands += documented_commands(&file, &text).len();
            failures.extend(unparsed(&file, &text));
        }
        assert!(
            commands >= 20,
            "only {commands} commands found in README.md and docs/"
        );
        assert!(failures.is_empty(), "{}", failures.join("\n"));
    }

    #[test]
    fn a_broken_documented_command_is_found_with_its_file_and_line() {
        let text = "Intro.\n\n```sh\nsafepix train --algo ls3 \\\n    --env navigation   # fine\nsafepix train --algo ls3 --iterationz 3\nRAYON_NUM_THREADS=1 target/release/safepix resume\n```\n\nInline: `safepix plot --run-dir runs/x`, `safepix seeds --out o`, a synopsis `safepix train --env E`, a mention `safepix inspect --plan`.\n";
        let found = documented_commands("X.md", text);
        let at: Vec<&str> = found.iter().map(|(a, _)| a.as_str()).collect();
        assert_eq!(at, ["X.md:5", "X.md:6", "X.md:7", "X.md:10", "X.md:10"]);
        let errors = unparsed("X.md", text);
        assert_eq!(errors.len(), 3, "{errors:?}");
        assert!(
            errors[0].starts_with("X.md:6: safepix train --algo ls3 --iterationz 3"),
            "{errors:?}"
        );
        assert!(
            errors[1].starts_with("X.md:7: safepix resume") && errors[1].contains("--run-dir"),
            "{errors:?}"
        );
        assert!(
            errors[2].starts_with("X.md:10: safepix seeds --out o"),
            "{errors:?}"
        );
    }
}
