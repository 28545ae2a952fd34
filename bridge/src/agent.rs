//! An actor host's end: connects to the hub, and for every run the hub
//! announces, stands in for the learner on this host (it creates the run's
//! services under the learner's node name, so the actors run unchanged),
//! starts this host's actors, restarts those that die, forwards every
//! transition up with a sequence number and brings weights and control down.
//! Exits when the hub goes (or on SIGINT / SIGTERM).

use std::collections::BTreeSet;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use anyhow::Context;
use iceoryx2::port::update_connections::UpdateConnections as _;
use iceoryx2::prelude::*;
use safepix_shm_schemas::topology::{self, LearnerPorts, Limits};
use safepix_shm_schemas::{Command as ControlCommand, SCHEMA_VERSION};
use zenoh::Wait;
use zenoh::handlers::{FifoChannel, RingChannel};
use zenoh::qos::CongestionControl;
use zenoh::sample::SampleKind;

use crate::{Down, HostFrames, RunAnnounce, Up};

/// How an actor host joins a cluster.
#[derive(Debug, Clone)]
pub struct AgentConfig {
    /// The hub's endpoints (`tcp/10.0.0.1:7447`).
    pub connect: Vec<String>,
    pub key: String,
    /// This host's index (0-based): which remote actor slots are its own.
    pub host: u32,
    /// The `safepix` executable the actors run.
    pub exe: PathBuf,
    /// A private directory for the agent's files (the key dictionary, the
    /// runs' files actors read).
    pub dir: PathBuf,
    /// Give up when no hub is reachable for this long.
    pub wait_for_hub: Duration,
    /// Restarts allowed per actor slot and run.
    pub max_restarts: u32,
    /// Serve one run, then exit.
    pub once: bool,
}

/// What an agent did.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct AgentReport {
    pub runs: u64,
    pub runs_refused: u64,
    pub frames: HostFrames,
}

/// Set by SIGINT / SIGTERM.
static SIGNALLED: std::sync::atomic::AtomicI32 = std::sync::atomic::AtomicI32::new(0);

extern "C" fn on_signal(sig: libc::c_int) {
    SIGNALLED.store(sig, std::sync::atomic::Ordering::SeqCst);
}

fn signalled() -> Option<i32> {
    match SIGNALLED.load(std::sync::atomic::Ordering::SeqCst) {
        0 => None,
        s => Some(s),
    }
}

/// Runs the agent until the hub goes, a signal, or (`once`) one run.
pub fn run(cfg: &AgentConfig) -> anyhow::Result<AgentReport> {
    // SAFETY: the handler only stores into an atomic.
    unsafe {
        libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
        libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
    }
    let zcfg = crate::zenoh_config("client", &[], &cfg.connect, &cfg.key, &cfg.dir)?;
    let deadline = Instant::now() + cfg.wait_for_hub;
    let session = loop {
        match zenoh::open(zcfg.clone()).wait() {
            Ok(s) => break s,
            Err(e) if Instant::now() >= deadline => anyhow::bail!(
                "host {}: no cluster hub reachable at {} within {:?} ({e}); is the learner host up, and does this host hold the run's key?",
                cfg.host,
                cfg.connect.join(", "),
                cfg.wait_for_hub
            ),
            Err(_) => {
                if signalled().is_some() {
                    return Ok(AgentReport::default());
                }
                std::thread::sleep(Duration::from_millis(200));
            }
        }
    };
    crate::forget_dictionary(&cfg.dir);
    eprintln!(
        "safepix agent: host {} connected to {}",
        cfg.host,
        cfg.connect.join(", ")
    );
    let z = |e: zenoh::Error| anyhow::anyhow!("zenoh: {e}");
    let hub = session
        .liveliness()
        .declare_subscriber(crate::KEY_HUB)
        .history(true)
        .wait()
        .map_err(z)?;
    // A ring: announcements that arrive while a run is served are
    // overwritten, never block the session's other deliveries.
    let announcements = session
        .declare_subscriber(crate::KEY_ANNOUNCE)
        .with(RingChannel::new(16))
        .wait()
        .map_err(z)?;
    let mut report = AgentReport::default();
    let mut served: BTreeSet<u64> = BTreeSet::new();
    let mut hub_seen = false;
    loop {
        if signalled().is_some() {
            break;
        }
        while let Ok(Some(s)) = hub.try_recv() {
            match s.kind() {
                SampleKind::Put => hub_seen = true,
                SampleKind::Delete => {
                    eprintln!(
                        "safepix agent: host {}: the hub has gone; exiting",
                        cfg.host
                    );
                    return Ok(report);
                }
            }
        }
        if !hub_seen && Instant::now() >= deadline {
            anyhow::bail!(
                "host {}: connected to {} but no safepix hub answered within {:?}",
                cfg.host,
                cfg.connect.join(", "),
                cfg.wait_for_hub
            );
        }
        let Ok(Some(sample)) = announcements.recv_timeout(Duration::from_millis(100)) else {
            continue;
        };
        let Ok(announce) = serde_json::from_slice::<RunAnnounce>(&sample.payload().to_bytes())
        else {
            eprintln!(
                "safepix agent: host {}: an announcement that is not a run's",
                cfg.host
            );
            continue;
        };
        if !served.insert(announce.run_id) {
            continue;
        }
        let refuse = crate::check_schema(
            announce.schema_version,
            &format!("the learner of run {:016x}", announce.run_id),
        )
        .and_then(|()| announce.slots_of(cfg.host));
        let slots = match refuse {
            Ok(s) => s,
            Err(e) => {
                eprintln!("safepix agent: host {}: refused: {e}", cfg.host);
                report.runs_refused += 1;
                // The hub hears of it too: a hello of our schema version.
                let up = session
                    .declare_publisher(crate::key_up(announce.run_id, cfg.host))
                    .wait()
                    .map_err(z)?;
                up.put(Up::hello()).wait().map_err(z)?;
                continue;
            }
        };
        let frames = serve_run(&session, cfg, &announce, slots)?;
        report.runs += 1;
        report.frames.add(&frames);
        if cfg.once {
            break;
        }
    }
    Ok(report)
}

/// One actor process of this host.
#[derive(Debug)]
struct Actor {
    id: usize,
    incarnation: u32,
    child: Child,
    lines: mpsc::Receiver<String>,
    ended: bool,
}

fn spawn_actor(
    exe: &Path,
    args: &[String],
    id: usize,
    incarnation: u32,
    threads: usize,
) -> anyhow::Result<Actor> {
    use std::os::unix::process::CommandExt;
    let mut cmd = Command::new(exe);
    cmd.args(args)
        .args([
            "--actor-id".to_string(),
            id.to_string(),
            "--incarnation".into(),
            incarnation.to_string(),
        ])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .env("RAYON_NUM_THREADS", threads.to_string());
    if std::env::var_os("BURN_DEVICE").is_none() && !args.iter().any(|a| a == "wgpu") {
        cmd.env("BURN_DEVICE", "flex");
    }
    // SAFETY: prctl is async-signal-safe; nothing else runs between fork and exec.
    unsafe {
        cmd.pre_exec(|| {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            Ok(())
        });
    }
    let mut child = cmd.spawn().with_context(|| format!("start actor {id}"))?;
    let out = child.stdout.take().expect("piped");
    let (tx, lines) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(out).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    eprintln!(
        "safepix agent: started actor {id} incarnation {incarnation} pid {}",
        child.id()
    );
    Ok(Actor {
        id,
        incarnation,
        child,
        lines,
        ended: false,
    })
}

/// The actor's final JSON report (its frames and failed sends), if any.
fn final_report(a: &Actor) -> Option<serde_json::Value> {
    let mut last = None;
    while let Ok(line) = a.lines.recv_timeout(Duration::from_secs(2)) {
        if line.starts_with('{') {
            last = Some(line);
        }
    }
    last.and_then(|l| serde_json::from_str(&l).ok())
}

/// Adds an ended actor's final report (frames sent, failed sends) to the
/// host's accounting, or counts it unreported.
fn account(frames: &mut HostFrames, a: &Actor) {
    match final_report(a) {
        Some(r) => {
            frames.actor_reports += 1;
            frames.sent += r["frames"].as_u64().unwrap_or(0);
            frames.send_failures += r["send_failures"].as_u64().unwrap_or(0);
        }
        None => frames.actors_unreported += 1,
    }
}

fn signal(child: &Child, sig: libc::c_int) {
    // SAFETY: our own child, not yet reaped.
    unsafe {
        libc::kill(child.id() as libc::pid_t, sig);
    }
}

/// Reclaims the resources of this run's dead nodes on this host.
fn reap_dead(cfg: &Config) {
    let _ = Node::<ipc::Service>::list(cfg, |state| {
        if let NodeState::Dead(view) = state {
            let _ = view.try_remove_stale_resources();
        }
        CallbackProgression::Continue
    });
}

/// Writes the files the run's actors read into this host's copy of the run
/// directory; returns the actor arguments with the directory replaced.
fn materialise(cfg: &AgentConfig, a: &RunAnnounce) -> anyhow::Result<Vec<String>> {
    let Some(remote_dir) = &a.run_dir else {
        return Ok(a.actor_args.clone());
    };
    let local = cfg.dir.join(format!("run-{:016x}", a.run_id));
    for (rel, text) in &a.files {
        anyhow::ensure!(
            !rel.starts_with('/') && !rel.split('/').any(|c| c == ".."),
            "run file {rel} is not inside the run directory"
        );
        let path = local.join(rel);
        if let Some(d) = path.parent() {
            std::fs::create_dir_all(d).with_context(|| format!("create {}", d.display()))?;
        }
        std::fs::write(&path, text).with_context(|| format!("write {}", path.display()))?;
    }
    let local = local.display().to_string();
    Ok(a.actor_args
        .iter()
        .map(|s| {
            if s == remote_dir {
                local.clone()
            } else {
                s.clone()
            }
        })
        .collect())
}

fn serve_run(
    session: &zenoh::Session,
    cfg: &AgentConfig,
    announce: &RunAnnounce,
    slots: std::ops::Range<usize>,
) -> anyhow::Result<HostFrames> {
    let run = announce.run_id;
    let z = |e: zenoh::Error| anyhow::anyhow!("zenoh: {e}");
    for stale in topology::sweep_stale_runs(Duration::from_secs(10)) {
        eprintln!("safepix agent: removed the leftovers of dead run {stale:016x}");
    }
    let iox_cfg = topology::iceoryx_config(run)?;
    let node = NodeBuilder::new()
        .name(
            &topology::LEARNER_NODE_NAME
                .try_into()
                .expect("valid node name"),
        )
        .config(&iox_cfg)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| anyhow::anyhow!("node of run {run:016x}: {e:?}"))?;
    let limits = Limits::for_actors(announce.actors, announce.envs_per_actor);
    let ports: LearnerPorts<ipc::Service> =
        topology::create_learner(&node, run, limits, SCHEMA_VERSION)?;
    topology::make_run_private(run).ok();

    let up = session
        .declare_publisher(crate::key_up(run, cfg.host))
        .congestion_control(CongestionControl::Block)
        .wait()
        .map_err(z)?;
    let down = session
        .declare_subscriber(crate::key_down(run))
        .with(FifoChannel::new(256))
        .wait()
        .map_err(z)?;
    let learner = session
        .liveliness()
        .declare_subscriber(crate::key_learner(run))
        .history(true)
        .wait()
        .map_err(z)?;
    up.put(Up::hello()).wait().map_err(z)?;
    let _token = session
        .liveliness()
        .declare_token(crate::key_host(run, cfg.host))
        .wait()
        .map_err(z)?;
    eprintln!(
        "safepix agent: host {} serves run {run:016x} with actors {}..{}",
        cfg.host, slots.start, slots.end
    );

    let mut link = Uplink {
        ports: &ports,
        up: &up,
        compress: announce.compress,
        // Test hook: this host speaks for another actor id (a compromised
        // host), so a test can check that the hub refuses it.
        claim: std::env::var("SAFEPIX_TEST_CLAIM_ACTOR")
            .ok()
            .and_then(|v| v.parse().ok()),
        seq: 0,
        frames: HostFrames::default(),
    };
    let mut fleet = Fleet::start(cfg, announce, slots)?;
    let mut stop_said = false;
    let mut learner_gone = false;
    let mut last_reap = Instant::now();
    let mut last_connect = Instant::now();
    loop {
        if let Some(sig) = signalled() {
            eprintln!("safepix agent: signal {sig}: stopping run {run:016x}");
            break;
        }
        // Sleep until an actor publishes (or 5 ms pass).
        let _ = ports
            .transitions_listener
            .timed_wait(|_| {}, Duration::from_millis(5));
        link.forward(64)?;
        while let Ok(Some(s)) = down.try_recv() {
            stop_said |= deliver_down(&ports, run, &s.payload().to_bytes())?;
        }
        while let Some(_status) = ports.status.receive().ok().flatten() {}
        while let Ok(Some(s)) = learner.try_recv() {
            learner_gone |= s.kind() == SampleKind::Delete;
        }
        if learner_gone {
            eprintln!("safepix agent: the learner of run {run:016x} has gone; stopping its actors");
            break;
        }
        fleet.tend(&mut link, stop_said)?;
        if stop_said && fleet.actors.iter().all(|a| a.ended) {
            break;
        }
        if last_connect.elapsed() > Duration::from_millis(50) {
            // History reaches a subscriber only when the publisher looks for
            // new ones: an actor that subscribes after the Start came down
            // gets it here (without this it waited for a Start that never
            // came; cluster::safe_slac_trains_with_actors_on_two_hosts hung
            // about one run in ten on a loaded machine). The learner does
            // the same on its tick for the learner host's actors; an actor
            // waiting for its Start polls its subscriber every 50 ms.
            ports.control.update_connections().ok();
            ports.weights.update_connections().ok();
            last_connect = Instant::now();
        }
        if last_reap.elapsed() > Duration::from_millis(500) {
            reap_dead(&iox_cfg);
            last_reap = Instant::now();
        }
    }
    fleet.stop(&mut link.frames);
    if !learner_gone {
        link.forward(usize::MAX)?;
        up.put(Up::Done(link.frames).encode()).wait().map_err(z)?;
    }
    let frames = link.frames;
    drop(ports);
    drop(node);
    reap_dead(&iox_cfg);
    if let Err(e) = topology::cleanup_run(run) {
        eprintln!("safepix agent: clean-up of run {run:016x} incomplete: {e}");
    }
    let _ = std::fs::remove_dir_all(cfg.dir.join(format!("run-{run:016x}")));
    eprintln!(
        "safepix agent: host {} done with run {run:016x}: {} transition(s) forwarded, {} actor restart(s)",
        cfg.host, frames.forwarded, frames.restarts
    );
    Ok(frames)
}

/// The link up to the hub: this host's transitions, numbered in order, and
/// what it counts of them.
struct Uplink<'a> {
    ports: &'a LearnerPorts<ipc::Service>,
    up: &'a zenoh::pubsub::Publisher<'a>,
    compress: bool,
    /// Test hook: the actor id every transition claims.
    claim: Option<u32>,
    seq: u64,
    frames: HostFrames,
}

impl Uplink<'_> {
    /// Sends at most `batch` queued transitions up: the loop must also bring
    /// control (a Stop) down while the actors keep the queue full.
    fn forward(&mut self, batch: usize) -> anyhow::Result<()> {
        for _ in 0..batch {
            let Some(s) = self
                .ports
                .transitions
                .receive()
                .context("receive transitions")?
            else {
                break;
            };
            let m = match self.claim {
                Some(actor) => {
                    let mut t = *s.payload();
                    t.header.actor_id = actor;
                    Up::encode_transition(self.seq, &t, self.compress)
                }
                None => Up::encode_transition(self.seq, s.payload(), self.compress),
            };
            drop(s);
            self.put(m)?;
            self.seq += 1;
            self.frames.forwarded += 1;
        }
        Ok(())
    }

    fn put(&self, message: Vec<u8>) -> anyhow::Result<()> {
        self.up
            .put(message)
            .wait()
            .map_err(|e| anyhow::anyhow!("zenoh: {e}"))
    }
}

/// A weights snapshot or control word from the hub, published to this
/// host's actors when it passes its checks; whether it said Stop.
fn deliver_down(
    ports: &LearnerPorts<ipc::Service>,
    run: u64,
    bytes: &[u8],
) -> anyhow::Result<bool> {
    match Down::decode(bytes) {
        Ok(Down::Weights { header, blob }) => {
            if header.run_id != run
                || header.byte_len != blob.len() as u64
                || header.checksum != safepix_shm_schemas::checksum(&blob)
            {
                eprintln!("safepix agent: refused a weights snapshot that fails its checks");
                return Ok(false);
            }
            let mut w = ports
                .weights
                .loan_slice_uninit(blob.len())
                .map_err(|e| anyhow::anyhow!("loan weights: {e:?}"))?;
            *w.user_header_mut() = header;
            w.write_from_slice(&blob)
                .send()
                .map_err(|e| anyhow::anyhow!("send weights: {e:?}"))?;
            ports.control_notifier.notify().ok();
            Ok(false)
        }
        Ok(Down::Control(c)) => {
            if c.run_id != run {
                return Ok(false);
            }
            let sample = ports
                .control
                .loan_uninit()
                .map_err(|e| anyhow::anyhow!("loan control: {e:?}"))?;
            sample
                .write_payload(c)
                .send()
                .map_err(|e| anyhow::anyhow!("send control: {e:?}"))?;
            ports.control_notifier.notify().ok();
            Ok(c.command == ControlCommand::Stop as u32)
        }
        Err(e) => {
            eprintln!("safepix agent: refused {e} from the hub");
            Ok(false)
        }
    }
}

/// This host's actor processes of one run, restarted when they die.
struct Fleet<'a> {
    cfg: &'a AgentConfig,
    actors: Vec<Actor>,
    /// The actors' arguments, with this host's copy of the run directory.
    args: Vec<String>,
    /// Compute threads per actor.
    threads: usize,
    /// The incarnation this agent's actors started at (its epoch).
    first_incarnation: u32,
}

impl<'a> Fleet<'a> {
    /// Starts one actor per slot of this host.
    fn start(
        cfg: &'a AgentConfig,
        announce: &RunAnnounce,
        slots: std::ops::Range<usize>,
    ) -> anyhow::Result<Self> {
        let args = materialise(cfg, announce)?;
        let cores = std::thread::available_parallelism().map_or(1, std::num::NonZero::get);
        let threads = (cores / slots.len().max(1)).max(1);
        let first_incarnation = announce.first_incarnation(cfg.host);
        let actors = slots
            .map(|id| spawn_actor(&cfg.exe, &args, id, first_incarnation, threads))
            .collect::<anyhow::Result<Vec<_>>>()?;
        Ok(Self {
            cfg,
            actors,
            args,
            threads,
            first_incarnation,
        })
    }

    /// Every actor that ended since the last look is reported gone (after
    /// its last transitions); one that was killed before Stop is restarted
    /// as its next incarnation, up to the restart limit.
    fn tend(&mut self, link: &mut Uplink<'_>, stop_said: bool) -> anyhow::Result<()> {
        for a in self.actors.iter_mut().filter(|a| !a.ended) {
            let Some(status) = a.child.try_wait()? else {
                continue;
            };
            // Its last transitions are queued: forward them before saying it
            // has gone, so the learner never drops an episode it completed.
            link.forward(usize::MAX)?;
            let killed = !status.success();
            account(&mut link.frames, a);
            link.put(
                Up::Gone {
                    actor: a.id as u32,
                    incarnation: a.incarnation,
                    killed,
                }
                .encode(),
            )?;
            a.ended = true;
            if !killed || stop_said {
                continue;
            }
            eprintln!(
                "safepix agent: actor {} incarnation {} ended ({status})",
                a.id, a.incarnation
            );
            if a.incarnation - self.first_incarnation >= self.cfg.max_restarts {
                eprintln!(
                    "safepix agent: actor {} died {} times; not restarting it",
                    a.id,
                    a.incarnation + 1
                );
                continue;
            }
            link.frames.restarts += 1;
            *a = spawn_actor(
                &self.cfg.exe,
                &self.args,
                a.id,
                a.incarnation + 1,
                self.threads,
            )?;
        }
        Ok(())
    }

    /// Stops what still runs (SIGTERM, SIGKILL after 5 s), then accounts
    /// for it.
    fn stop(&mut self, frames: &mut HostFrames) {
        for a in self.actors.iter().filter(|a| !a.ended) {
            signal(&a.child, libc::SIGTERM);
        }
        let deadline = Instant::now() + Duration::from_secs(5);
        for a in self.actors.iter_mut().filter(|a| !a.ended) {
            loop {
                match a.child.try_wait() {
                    Ok(Some(_)) | Err(_) => break,
                    Ok(None) if Instant::now() >= deadline => {
                        signal(&a.child, libc::SIGKILL);
                        let _ = a.child.wait();
                        break;
                    }
                    Ok(None) => std::thread::sleep(Duration::from_millis(10)),
                }
            }
            account(frames, a);
        }
    }
}
