//! Actors on other hosts (docs/CLUSTER.md): the learner host's hub, made
//! from the environment for every run this process supervises, and the two
//! process entry points, `safepix agent` (an actor host) and
//! `safepix proxy-node` (a remote actor's stand-in node).
//!
//! The hub is configured by environment variables, so every command that
//! supervises runs (`collect`, `train` with its dataset collections, its
//! seeds and its online phase, `resume`) gets remote actors the same way:
//!
//! | variable | meaning |
//! |---|---|
//! | `SAFEPIX_CLUSTER_LISTEN` | Zenoh endpoints to listen on, comma-separated (`tcp/0.0.0.0:7447`) |
//! | `SAFEPIX_CLUSTER_KEY` | the cluster key file (0600, ≥ 32 hex digits; `scripts/launch.sh` writes it) |
//! | `SAFEPIX_CLUSTER_HOSTS` | remote actor hosts (each runs `safepix agent --host-index I`) |
//! | `SAFEPIX_CLUSTER_ACTORS_PER_HOST` | actors each remote host runs |
//! | `SAFEPIX_CLUSTER_WAIT` | seconds the first run waits for every remote host to join (default 60; later runs at most 10) |
//! | `SAFEPIX_CLUSTER_COMPRESS` | `lz4`: transitions cross LZ4-compressed (default `none`) |

use std::path::PathBuf;
use std::sync::OnceLock;
use std::time::Duration;

use anyhow::Context;
use clap::Args;
use iceoryx2::prelude::*;
use safepix_bridge::hub::{Hub, HubConfig};
use safepix_shm_schemas::topology;

use crate::signals;

/// The `safepix` executable, for processes this one starts.
///
/// `/proc/self/exe`, as the supervisor's: a rebuild during a long run
/// neither breaks the next start nor mixes builds inside one run.
fn exe() -> anyhow::Result<PathBuf> {
    let me = PathBuf::from("/proc/self/exe");
    if me.exists() {
        return Ok(me);
    }
    std::env::current_exe().context("locate the safepix executable")
}

/// A fresh private (0700) directory for a cluster process's files.
fn private_dir(what: &str) -> anyhow::Result<PathBuf> {
    use std::os::unix::fs::DirBuilderExt;
    let dir = std::env::temp_dir().join(format!("safepix-{what}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::DirBuilder::new()
        .mode(0o700)
        .create(&dir)
        .with_context(|| format!("create {}", dir.display()))?;
    Ok(dir)
}

static HUB: OnceLock<Option<Hub>> = OnceLock::new();

fn env_usize(name: &str) -> anyhow::Result<usize> {
    let v = std::env::var(name).with_context(|| {
        format!("SAFEPIX_CLUSTER_LISTEN is set, so {name} must be too (docs/CLUSTER.md)")
    })?;
    v.trim()
        .parse()
        .with_context(|| format!("{name}={v} is not a count"))
}

fn hub_from_env() -> anyhow::Result<Option<Hub>> {
    let Ok(listen) = std::env::var("SAFEPIX_CLUSTER_LISTEN") else {
        return Ok(None);
    };
    let listen: Vec<String> = listen
        .split(',')
        .map(|s| s.trim().to_owned())
        .filter(|s| !s.is_empty())
        .collect();
    anyhow::ensure!(
        !listen.is_empty(),
        "SAFEPIX_CLUSTER_LISTEN names no endpoint"
    );
    let key_file = std::env::var("SAFEPIX_CLUSTER_KEY").context(
        "SAFEPIX_CLUSTER_LISTEN is set, so SAFEPIX_CLUSTER_KEY must name the cluster key file",
    )?;
    let key = safepix_bridge::read_key(key_file.as_ref())?;
    let hosts = env_usize("SAFEPIX_CLUSTER_HOSTS")?;
    let actors_per_host = env_usize("SAFEPIX_CLUSTER_ACTORS_PER_HOST")?;
    anyhow::ensure!(
        hosts > 0 && actors_per_host > 0,
        "a cluster needs at least one remote host with at least one actor"
    );
    let compress = match std::env::var("SAFEPIX_CLUSTER_COMPRESS").as_deref() {
        Err(_) | Ok("" | "none") => false,
        Ok("lz4") => true,
        Ok(other) => anyhow::bail!("SAFEPIX_CLUSTER_COMPRESS={other}: use lz4 or none"),
    };
    let wait = match std::env::var("SAFEPIX_CLUSTER_WAIT") {
        Ok(v) => v
            .trim()
            .parse::<f64>()
            .ok()
            .filter(|s| s.is_finite() && *s >= 0.0)
            .with_context(|| format!("SAFEPIX_CLUSTER_WAIT={v} is not a number of seconds"))?,
        Err(_) => 60.0,
    };
    let hub = Hub::start(HubConfig {
        compress,
        wait_for_hosts: Duration::from_secs_f64(wait),
        listen,
        key,
        hosts,
        actors_per_host,
        exe: exe()?,
        dir: private_dir("hub")?,
    })?;
    Ok(Some(hub))
}

/// This process's hub, started on first use when `SAFEPIX_CLUSTER_LISTEN`
/// is set; `None` on a single host.
pub fn hub() -> anyhow::Result<Option<&'static Hub>> {
    if let Some(h) = HUB.get() {
        return Ok(h.as_ref());
    }
    let made = hub_from_env()?;
    Ok(HUB.get_or_init(|| made).as_ref())
}

/// A deterministic run is one actor in lockstep with the learner: it cannot
/// have actors on other hosts.
pub fn refuse_deterministic(deterministic: bool) -> anyhow::Result<()> {
    anyhow::ensure!(
        !deterministic || std::env::var_os("SAFEPIX_CLUSTER_LISTEN").is_none(),
        "a deterministic run has one actor in lockstep with the learner, so it cannot take actors on other hosts: unset SAFEPIX_CLUSTER_LISTEN or drop --deterministic"
    );
    Ok(())
}

/// The run directory actors of a run read (LS³'s planner, Safe SLAC's
/// schedule), named by `--ls3-run-dir` or `--slac-run-dir` in their
/// arguments, and the files of it they read: an agent gets copies.
pub fn actor_files(
    actor_args: &[String],
) -> (Option<String>, std::collections::BTreeMap<String, String>) {
    let mut files = std::collections::BTreeMap::new();
    let Some(dir) = actor_args
        .windows(2)
        .find(|w| w[0] == "--ls3-run-dir" || w[0] == "--slac-run-dir")
        .map(|w| w[1].clone())
    else {
        return (None, files);
    };
    for rel in safepix_run_dir::ACTOR_FILES {
        if let Ok(text) = std::fs::read_to_string(PathBuf::from(&dir).join(rel)) {
            files.insert(rel.to_owned(), text);
        }
    }
    (Some(dir), files)
}

#[derive(Debug, Clone, Args)]
pub struct AgentArgs {
    /// The learner host's hub endpoint (`tcp/10.0.0.1:7447`); repeatable.
    #[arg(long, required = true)]
    pub connect: Vec<String>,
    /// This host's index among the remote hosts (0-based): host I runs
    /// the remote actor slots I·N .. (I+1)·N.
    #[arg(long)]
    pub host_index: u32,
    /// The cluster key file (0600), the same as the learner host's.
    #[arg(long)]
    pub key_file: PathBuf,
    /// Seconds to wait for the hub before giving up.
    #[arg(long, default_value_t = 60.0)]
    pub wait_for_hub: f64,
    /// Restarts allowed per actor slot and run.
    #[arg(long, default_value_t = 20)]
    pub max_restarts: u32,
    /// Serve one run, then exit (otherwise: until the hub goes).
    #[arg(long)]
    pub once: bool,
}

/// `safepix agent`.
pub fn agent(args: &AgentArgs) -> anyhow::Result<i32> {
    let dir = private_dir("agent")?;
    let cfg = safepix_bridge::agent::AgentConfig {
        connect: args.connect.clone(),
        key: safepix_bridge::read_key(&args.key_file)?,
        host: args.host_index,
        exe: exe()?,
        dir: dir.clone(),
        wait_for_hub: Duration::from_secs_f64(args.wait_for_hub),
        max_restarts: args.max_restarts,
        once: args.once,
    };
    let result = safepix_bridge::agent::run(&cfg);
    let _ = std::fs::remove_dir_all(&dir);
    let report = result?;
    println!("{}", serde_json::to_string(&report)?);
    Ok(0)
}

/// `safepix proxy-node`: an iceoryx2 node named after a remote actor
/// incarnation, held until SIGTERM (a clean exit: the actor ended well) or
/// SIGKILL (the learner sees a dead actor and drops its unfinished episodes).
pub fn proxy_node(run_id: u64, actor: u32, incarnation: u32) -> anyhow::Result<i32> {
    signals::install();
    let cfg = topology::iceoryx_config(run_id)?;
    let name = topology::actor_node_name(actor, incarnation);
    let _node = NodeBuilder::new()
        .name(&name.as_str().try_into().context("node name")?)
        .config(&cfg)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| anyhow::anyhow!("proxy node {name}: {e:?}"))?;
    // SAFETY: getppid has no preconditions.
    let parent = unsafe { libc::getppid() };
    while signals::received().is_none() {
        // SAFETY: as above.
        if unsafe { libc::getppid() } != parent {
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    Ok(0)
}
