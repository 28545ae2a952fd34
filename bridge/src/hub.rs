//! The learner host's end: one Zenoh peer for the whole `safepix` process,
//! listening on the configured endpoint; for every run the supervisor
//! starts, a thread that announces the run, republishes remote transitions
//! into the run's transitions service and sends weights and control down.
//!
//! Remote actor incarnations are stood in for by proxy processes
//! (`safepix proxy-node`) holding an iceoryx2 node of the actor's name: when
//! a remote actor dies, or its whole host goes, the hub SIGKILLs the proxy,
//! so the learner sees a dead actor node and drops its unfinished episodes
//! exactly as for a local one.

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::Context;
use iceoryx2::prelude::*;
use safepix_shm_schemas::Transition;
use safepix_shm_schemas::topology::{self, ActorPorts, Limits};
use zenoh::Wait;
use zenoh::handlers::FifoChannel;
use zenoh::qos::CongestionControl;
use zenoh::sample::SampleKind;

use crate::{Down, HostFrames, RunAnnounce, Up};

/// How the learner host serves remote actors.
#[derive(Debug, Clone)]
pub struct HubConfig {
    /// Zenoh endpoints to listen on (`tcp/0.0.0.0:7447`).
    pub listen: Vec<String>,
    /// The cluster key (see [`crate::read_key`]).
    pub key: String,
    /// Remote actor hosts and actors on each.
    pub hosts: usize,
    pub actors_per_host: usize,
    /// The `safepix` executable (for proxy nodes).
    pub exe: PathBuf,
    /// A private directory for the hub's files (the key dictionary).
    pub dir: PathBuf,
    /// Ask the actor hosts for LZ4-compressed transitions.
    pub compress: bool,
    /// How long the first run waits for every host to join.
    pub wait_for_hosts: Duration,
}

/// The hub: a listening Zenoh peer and its liveliness token.
#[derive(Debug)]
pub struct Hub {
    session: zenoh::Session,
    _token: zenoh::liveliness::LivelinessToken,
    pub cfg: HubConfig,
    /// Whether a run was served already (the first waits longer for hosts).
    served_one: AtomicBool,
}

impl Hub {
    pub fn start(cfg: HubConfig) -> anyhow::Result<Hub> {
        let zcfg = crate::zenoh_config("peer", &cfg.listen, &[], &cfg.key, &cfg.dir)?;
        let session = zenoh::open(zcfg)
            .wait()
            .map_err(|e| anyhow::anyhow!("open the cluster hub on {:?}: {e}", cfg.listen));
        crate::forget_dictionary(&cfg.dir);
        let _ = std::fs::remove_dir(&cfg.dir);
        let session = session?;
        let token = session
            .liveliness()
            .declare_token(crate::KEY_HUB)
            .wait()
            .map_err(|e| anyhow::anyhow!("hub token: {e}"))?;
        eprintln!(
            "safepix: cluster hub listening on {} for {} remote host(s) × {} actor(s)",
            cfg.listen.join(", "),
            cfg.hosts,
            cfg.actors_per_host
        );
        Ok(Hub {
            session,
            _token: token,
            cfg,
            served_one: AtomicBool::new(false),
        })
    }

    /// Remote actor slots a run gets.
    pub fn remote_actors(&self) -> usize {
        self.cfg.hosts * self.cfg.actors_per_host
    }

    /// The announcement of run `run_id` with `local_actors` slots on the
    /// learner host (ids `0..local_actors`) and this hub's remote ones after
    /// them; its actors run `actor_args` (before `--actor-id`).
    pub fn announcement(
        &self,
        run_id: u64,
        local_actors: usize,
        envs_per_actor: usize,
        actor_args: Vec<String>,
    ) -> RunAnnounce {
        RunAnnounce {
            schema_version: safepix_shm_schemas::SCHEMA_VERSION,
            run_id,
            actors: local_actors + self.remote_actors(),
            envs_per_actor,
            first_remote_actor: local_actors,
            actors_per_host: self.cfg.actors_per_host,
            hosts: self.cfg.hosts,
            actor_args,
            run_dir: None,
            files: Default::default(),
            host_epochs: vec![],
            compress: self.cfg.compress,
        }
    }

    /// Serves one run whose learner is up: `announce` says what its actors
    /// run. The run's services must exist.
    pub fn serve(&self, announce: RunAnnounce) -> anyhow::Result<RunBridge> {
        let stop = Arc::new(AtomicBool::new(false));
        let session = self.session.clone();
        let exe = self.cfg.exe.clone();
        let flag = stop.clone();
        let run = announce.run_id;
        let joined = Arc::new(AtomicU64::new(0));
        let counter = joined.clone();
        let thread = std::thread::Builder::new()
            .name(format!("hub-{run:016x}"))
            .spawn(move || serve_run(&session, &announce, &exe, &flag, &counter))
            .context("start the hub thread")?;
        let bridge = RunBridge {
            stop,
            thread: Some(thread),
            joined,
        };
        // A run starts with the cluster: the first waits up to
        // `wait_for_hosts` for every host (agents may still be starting),
        // later ones at most 10 s.
        let first = !self.served_one.swap(true, Ordering::SeqCst);
        let limit = if first {
            self.cfg.wait_for_hosts
        } else {
            self.cfg.wait_for_hosts.min(Duration::from_secs(10))
        };
        let want = self.cfg.hosts as u64;
        let started = Instant::now();
        while bridge.joined.load(Ordering::SeqCst) < want && started.elapsed() < limit {
            std::thread::sleep(Duration::from_millis(20));
        }
        let got = bridge.joined.load(Ordering::SeqCst);
        if got < want {
            eprintln!(
                "safepix: cluster: run {run:016x} goes on with {got} of {want} remote host(s) (waited {:.0} s)",
                started.elapsed().as_secs_f64()
            );
        }
        Ok(bridge)
    }
}

/// A run being served; [`RunBridge::finish`] when its learner has ended.
#[derive(Debug)]
pub struct RunBridge {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<anyhow::Result<BridgeReport>>>,
    /// Hosts that said hello in this run.
    joined: Arc<AtomicU64>,
}

impl RunBridge {
    /// Stops serving (waits a few seconds for the hosts' final accounting)
    /// and returns what crossed.
    pub fn finish(mut self) -> anyhow::Result<BridgeReport> {
        self.stop.store(true, Ordering::SeqCst);
        match self.thread.take().expect("joined once").join() {
            Ok(r) => r,
            Err(_) => anyhow::bail!("the hub thread panicked"),
        }
    }
}

impl Drop for RunBridge {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// What crossed the link in one run.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct BridgeReport {
    /// Hosts that said hello.
    pub hosts_joined: u64,
    /// Hosts whose liveliness was lost before they said done.
    pub hosts_lost: u64,
    /// Transitions received from the link, and republished to the learner.
    pub received: u64,
    pub republished: u64,
    /// Republishes that failed (the learner's queue full for 2 s, or gone).
    pub republish_failures: u64,
    /// Sequence gaps (transitions lost on the link) and duplicates dropped.
    pub lost_on_link: u64,
    pub duplicates: u64,
    /// Messages that were not ours, or from a host of another schema.
    pub refused: u64,
    /// Hellos from a host index the run does not have (`h >= hosts`).
    pub refused_hosts: u64,
    /// Messages of host h about an actor that is not one of h's slots, or of
    /// an incarnation not of h's current agent (a transition refused, a
    /// `Gone` ignored): the learner never sees them.
    pub impersonations: u64,
    pub weights_sent: u64,
    pub control_sent: u64,
    /// Remote actor incarnations that ended dead (proxies killed).
    pub remote_actor_deaths: u64,
    /// The hosts' own accounting (their `Done`), summed.
    pub hosts: HostFrames,
    /// Hosts that sent `Done`.
    pub hosts_done: u64,
}

/// A host in a run, by index.
#[derive(Debug, Default)]
struct HostState {
    nonce: Option<u64>,
    next_seq: u64,
    alive: bool,
    done: bool,
    /// The first incarnation of its current agent's actors (the
    /// announcement's epoch when the agent said hello, times 1000).
    first_incarnation: u32,
}

/// Incarnations one agent's actors may take: its first and its restarts
/// (the agent gives up on a slot long before).
const INCARNATIONS_PER_AGENT: u32 = 1000;

/// Whether host `h` (its current agent: `state`) may speak for actor
/// `actor`, incarnation `incarnation`: one of h's slots, and an incarnation
/// of the agent that said hello last. A host cannot claim a local actor's id
/// or another host's (the learner would drop that actor's unfinished
/// episodes), nor speak for an earlier agent's actors.
fn admit(
    announce: &RunAnnounce,
    state: &HostState,
    h: u32,
    actor: u32,
    incarnation: u32,
) -> Result<(), String> {
    let slots = announce.slots_of(h)?;
    if !slots.contains(&(actor as usize)) {
        return Err(format!(
            "host {h} spoke for actor {actor}; its actors are {}..{}",
            slots.start, slots.end
        ));
    }
    let current = state.first_incarnation..state.first_incarnation + INCARNATIONS_PER_AGENT;
    if !current.contains(&incarnation) {
        return Err(format!(
            "host {h} spoke for actor {actor} incarnation {incarnation}; its current agent's are {}..{}",
            current.start, current.end
        ));
    }
    Ok(())
}

/// Counts a refused claim and says the first few.
fn impersonation(report: &mut BridgeReport, why: &str) {
    report.impersonations += 1;
    if report.impersonations <= 5 {
        eprintln!("safepix: cluster: refused: {why}");
    }
}

/// The proxy process of one remote actor incarnation.
#[derive(Debug)]
struct Proxy {
    child: Child,
    host: u32,
}

fn spawn_proxy(exe: &PathBuf, run_id: u64, actor: u32, incarnation: u32) -> anyhow::Result<Child> {
    use std::os::unix::process::CommandExt;
    let mut cmd = Command::new(exe);
    cmd.args([
        "proxy-node".to_string(),
        "--run-id".into(),
        format!("{run_id:016x}"),
        "--actor".into(),
        actor.to_string(),
        "--incarnation".into(),
        incarnation.to_string(),
    ])
    .stdin(Stdio::null())
    .stdout(Stdio::null())
    .stderr(Stdio::inherit());
    // SAFETY: prctl is async-signal-safe; nothing else runs between fork and exec.
    unsafe {
        cmd.pre_exec(|| {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
            Ok(())
        });
    }
    cmd.spawn().context("start a proxy node")
}

/// SIGKILLs the proxies of every actor of host `h` (the learner drops
/// their unfinished episodes); returns how many.
fn kill_host_proxies(proxies: &mut HashMap<(u32, u32), Proxy>, h: u32) -> u64 {
    let gone: Vec<_> = proxies
        .iter()
        .filter(|(_, p)| p.host == h)
        .map(|(k, _)| *k)
        .collect();
    for k in &gone {
        let mut p = proxies.remove(k).expect("listed");
        end_proxy(&mut p, true);
    }
    gone.len() as u64
}

/// SIGKILLs the proxies of `actor`'s incarnations before `incarnation`
/// (they are dead); returns how many.
fn end_earlier_incarnations(
    proxies: &mut HashMap<(u32, u32), Proxy>,
    actor: u32,
    incarnation: u32,
) -> u64 {
    let earlier: Vec<_> = proxies
        .keys()
        .filter(|&&(a, i)| a == actor && i < incarnation)
        .copied()
        .collect();
    for k in &earlier {
        let mut p = proxies.remove(k).expect("listed");
        end_proxy(&mut p, true);
    }
    earlier.len() as u64
}

fn end_proxy(p: &mut Proxy, kill: bool) {
    let sig = if kill { libc::SIGKILL } else { libc::SIGTERM };
    // SAFETY: our own child, not yet reaped.
    unsafe {
        libc::kill(p.child.id() as libc::pid_t, sig);
    }
    let _ = p.child.wait();
}

fn serve_run(
    session: &zenoh::Session,
    announce: &RunAnnounce,
    exe: &PathBuf,
    stop: &AtomicBool,
    joined: &AtomicU64,
) -> anyhow::Result<BridgeReport> {
    let run = announce.run_id;
    let iox_cfg = topology::iceoryx_config(run)?;
    let node = NodeBuilder::new()
        .name(&"safepix-bridge".try_into().expect("valid node name"))
        .config(&iox_cfg)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| anyhow::anyhow!("hub node of run {run:016x}: {e:?}"))?;
    let limits = Limits::for_actors(announce.actors, announce.envs_per_actor);
    let ports: ActorPorts<ipc::Service> = topology::open_actor(&node, run, limits)?;

    let z = |e: zenoh::Error| anyhow::anyhow!("zenoh: {e}");
    let up = session
        .declare_subscriber(format!("safepix/{run:016x}/up/*"))
        .with(FifoChannel::new(256))
        .wait()
        .map_err(z)?;
    let hosts = session
        .liveliness()
        .declare_subscriber(format!("safepix/{run:016x}/host/*"))
        .history(true)
        .wait()
        .map_err(z)?;
    let down = session
        .declare_publisher(crate::key_down(run))
        .congestion_control(CongestionControl::Block)
        .wait()
        .map_err(z)?;
    let announcer = session
        .declare_publisher(crate::KEY_ANNOUNCE)
        .wait()
        .map_err(z)?;
    let _token = session
        .liveliness()
        .declare_token(crate::key_learner(run))
        .wait()
        .map_err(z)?;
    let mut hub = HubRun::new(announce, exe, joined);
    let mut last_announce = Instant::now() - Duration::from_secs(1);
    let mut stop_seen: Option<Instant> = None;
    loop {
        if stop.load(Ordering::SeqCst) {
            let since = *stop_seen.get_or_insert_with(Instant::now);
            // The learner has ended: wait (a little) for every joined
            // host's final accounting.
            if !hub.accounting_pending() || since.elapsed() > Duration::from_secs(30) {
                break;
            }
        }
        if last_announce.elapsed() >= Duration::from_millis(500) && stop_seen.is_none() {
            announcer
                .put(serde_json::to_vec(&hub.announce)?)
                .wait()
                .map_err(z)?;
            last_announce = Instant::now();
        }
        while let Ok(Some(s)) = hosts.try_recv() {
            let Some(h) = host_of(s.key_expr().as_str()) else {
                continue;
            };
            for m in hub.on_host(h, s.kind()) {
                down.put(m).wait().map_err(z)?;
            }
        }
        // Weights and control down: newest wins (the subscribers' history 1).
        while let Some(w) = ports.weights.receive().context("receive weights")? {
            let m = Down::Weights {
                header: *w.user_header(),
                blob: w.payload().to_vec(),
            }
            .encode();
            down.put(m.clone()).wait().map_err(z)?;
            hub.last_weights = Some(m);
            hub.report.weights_sent += 1;
        }
        while let Some(c) = ports.control.receive().context("receive control")? {
            let m = Down::Control(*c.payload()).encode();
            down.put(m.clone()).wait().map_err(z)?;
            hub.last_control = Some(m);
            hub.report.control_sent += 1;
        }
        ports.control_listener.try_wait(|_| {}).ok();

        // Transitions up, a bounded batch per turn.
        let mut published = false;
        let first = up.recv_timeout(Duration::from_millis(5)).ok().flatten();
        let mut drained = first.is_none();
        let mut next = first;
        let mut taken = 0;
        while let Some(s) = next {
            taken += 1;
            match host_of(s.key_expr().as_str()) {
                Some(h) => published |= hub.on_up(&ports, h, &s.payload().to_bytes())?,
                None => hub.report.refused += 1,
            }
            if taken >= 256 && hub.pending_left.is_empty() {
                break;
            }
            next = up.try_recv().ok().flatten();
            drained = next.is_none();
        }
        if published {
            ports.transitions_notifier.notify().ok();
        }
        if drained {
            hub.reap_left_hosts();
        }
    }
    Ok(hub.finish())
}

/// The host index at the end of a key (`…/host/3`, `…/up/3`).
fn host_of(key: &str) -> Option<u32> {
    key.rsplit('/').next()?.parse().ok()
}

/// The hub's state of one run: the announcement it makes (with each
/// host's epoch), what it knows of each host and remote actor proxy, the
/// newest weights and control (for hosts that join late), and its counts.
struct HubRun<'a> {
    announce: RunAnnounce,
    exe: &'a PathBuf,
    joined: &'a AtomicU64,
    report: BridgeReport,
    host_state: BTreeMap<u32, HostState>,
    proxies: HashMap<(u32, u32), Proxy>,
    last_weights: Option<Vec<u8>>,
    last_control: Option<Vec<u8>>,
    /// Hosts whose liveliness went: (host, when, its hello's nonce then).
    pending_left: Vec<(u32, Instant, Option<u64>)>,
}

impl<'a> HubRun<'a> {
    fn new(announce: &RunAnnounce, exe: &'a PathBuf, joined: &'a AtomicU64) -> Self {
        let mut announce = announce.clone();
        announce.host_epochs = vec![0; announce.hosts];
        Self {
            announce,
            exe,
            joined,
            report: BridgeReport::default(),
            host_state: BTreeMap::new(),
            proxies: HashMap::new(),
            last_weights: None,
            last_control: None,
            pending_left: vec![],
        }
    }

    /// Whether a joined host has not yet sent its final accounting.
    fn accounting_pending(&self) -> bool {
        self.host_state.values().any(|h| h.alive && !h.done) || !self.pending_left.is_empty()
    }

    /// Host `h`'s liveliness came or went; what to send down to it.
    fn on_host(&mut self, h: u32, kind: SampleKind) -> Vec<Vec<u8>> {
        let state = self.host_state.entry(h).or_default();
        match kind {
            SampleKind::Put => {
                state.alive = true;
                eprintln!(
                    "safepix: cluster: host {h} joined run {:016x}",
                    self.announce.run_id
                );
                // A host that joins late gets what the local history gives a
                // late local actor: the newest weights and control.
                [&self.last_weights, &self.last_control]
                    .into_iter()
                    .flatten()
                    .cloned()
                    .collect()
            }
            // Acted on 2 s later, once the up queue is drained: the news that
            // a host went (a declaration) may overtake its last data.
            SampleKind::Delete => {
                self.pending_left.push((h, Instant::now(), state.nonce));
                vec![]
            }
        }
    }

    /// One message up from host `h`; whether a transition was republished.
    fn on_up(
        &mut self,
        ports: &ActorPorts<ipc::Service>,
        h: u32,
        bytes: &[u8],
    ) -> anyhow::Result<bool> {
        match Up::decode(bytes) {
            Err(e) => {
                self.report.refused += 1;
                if self.report.refused <= 5 {
                    eprintln!("safepix: cluster: refused {e} from host {h}");
                }
            }
            Ok(Up::Hello {
                schema_version,
                nonce,
            }) => self.on_hello(h, schema_version, nonce),
            Ok(Up::Transition { seq, transition }) => {
                return self.on_transition(ports, h, seq, &transition);
            }
            Ok(Up::Gone {
                actor,
                incarnation,
                killed,
            }) => self.on_gone(h, actor, incarnation, killed),
            Ok(Up::Done(frames)) => {
                let state = self.host_state.entry(h).or_default();
                if !state.done {
                    state.done = true;
                    self.report.hosts_done += 1;
                    self.report.hosts.add(&frames);
                }
            }
        }
        Ok(false)
    }

    /// A hello: admitted from a host index the run announced whose schema
    /// matches; a new nonce means a restarted agent, whose predecessor's
    /// actors are dead.
    fn on_hello(&mut self, h: u32, schema_version: u32, nonce: u64) {
        let run = self.announce.run_id;
        let state = self.host_state.entry(h).or_default();
        let report = &mut self.report;
        if let Err(e) = self.announce.slots_of(h) {
            report.refused_hosts += 1;
            if report.refused_hosts <= 5 {
                eprintln!("safepix: cluster: refused a hello: {e}");
            }
            state.nonce = None;
            return;
        }
        if let Err(e) = crate::check_schema(schema_version, &format!("host {h}")) {
            eprintln!("safepix: cluster: refused host {h} of run {run:016x}: {e}");
            report.refused += 1;
            state.nonce = None;
            return;
        }
        if state.nonce.is_some_and(|old| old != nonce) {
            // A restarted agent: its predecessor is gone.
            if !state.done {
                report.hosts_lost += 1;
            }
            report.remote_actor_deaths += kill_host_proxies(&mut self.proxies, h);
        }
        state.nonce = Some(nonce);
        state.next_seq = 0;
        state.done = false;
        // The epoch its agent read before this hello.
        state.first_incarnation = self.announce.first_incarnation(h);
        report.hosts_joined += 1;
        self.joined.fetch_add(1, Ordering::SeqCst);
        if let Some(e) = self.announce.host_epochs.get_mut(h as usize) {
            *e += 1;
        }
    }

    /// A transition: counted against the host's sequence (duplicates, gaps
    /// lost on the link), admitted only for the host's own actor slots and
    /// current incarnations, then republished into the run's service behind
    /// the actor's proxy node; whether it was.
    fn on_transition(
        &mut self,
        ports: &ActorPorts<ipc::Service>,
        h: u32,
        seq: u64,
        transition: &Transition,
    ) -> anyhow::Result<bool> {
        let state = self.host_state.entry(h).or_default();
        let report = &mut self.report;
        if state.nonce.is_none() {
            report.refused += 1;
            return Ok(false);
        }
        if seq < state.next_seq {
            report.duplicates += 1;
            return Ok(false);
        }
        if seq > state.next_seq {
            let gap = seq - state.next_seq;
            report.lost_on_link += gap;
            eprintln!(
                "safepix: cluster: {gap} transition(s) from host {h} lost on the link (seq {} .. {seq})",
                state.next_seq
            );
        }
        state.next_seq = seq + 1;
        report.received += 1;
        let who = (transition.header.actor_id, transition.header.incarnation);
        if let Err(why) = admit(&self.announce, state, h, who.0, who.1) {
            impersonation(report, &why);
            return Ok(false);
        }
        if self.proxies.keys().any(|&(a, i)| a == who.0 && i > who.1) {
            let why = format!(
                "host {h} sent actor {} incarnation {} after a later one",
                who.0, who.1
            );
            impersonation(report, &why);
            return Ok(false);
        }
        // A later incarnation of a slot ends the earlier one's proxy (its
        // Gone may still be on the link): one proxy per slot.
        report.remote_actor_deaths += end_earlier_incarnations(&mut self.proxies, who.0, who.1);
        if let std::collections::hash_map::Entry::Vacant(v) = self.proxies.entry(who) {
            v.insert(Proxy {
                child: spawn_proxy(self.exe, self.announce.run_id, who.0, who.1)?,
                host: h,
            });
        }
        if republish(ports, transition) {
            report.republished += 1;
            Ok(true)
        } else {
            report.republish_failures += 1;
            Ok(false)
        }
    }

    /// A remote actor gone: only h's own actors (a proxy of another host's,
    /// or an id outside h's slots, is refused; an earlier agent's actor of
    /// h's may still be reported gone).
    fn on_gone(&mut self, h: u32, actor: u32, incarnation: u32, killed: bool) {
        let own_slot = self
            .announce
            .slots_of(h)
            .is_ok_and(|s| s.contains(&(actor as usize)));
        let proxy_host = self.proxies.get(&(actor, incarnation)).map(|p| p.host);
        if !own_slot || proxy_host.is_some_and(|p| p != h) {
            let why = format!("host {h} reported actor {actor} incarnation {incarnation} gone");
            impersonation(&mut self.report, &why);
            return;
        }
        if let Some(mut p) = self.proxies.remove(&(actor, incarnation)) {
            end_proxy(&mut p, killed);
        }
        self.report.remote_actor_deaths += u64::from(killed);
    }

    /// Hosts whose liveliness went 2 s ago and have not said hello since:
    /// their actors count as dead (their proxies are killed).
    fn reap_left_hosts(&mut self) {
        let due: Vec<(u32, Option<u64>)> = self
            .pending_left
            .iter()
            .filter(|(_, at, _)| at.elapsed() >= Duration::from_secs(2))
            .map(|(h, _, n)| (*h, *n))
            .collect();
        self.pending_left
            .retain(|(_, at, _)| at.elapsed() < Duration::from_secs(2));
        for (h, nonce) in due {
            let state = self.host_state.entry(h).or_default();
            if state.nonce != nonce {
                // It has said hello again since: the rejoin handled it.
                continue;
            }
            state.alive = false;
            state.nonce = None;
            if !state.done {
                self.report.hosts_lost += 1;
                eprintln!(
                    "safepix: cluster: host {h} left run {:016x} without finishing; its actors count as dead",
                    self.announce.run_id
                );
            }
            self.report.remote_actor_deaths += kill_host_proxies(&mut self.proxies, h);
        }
    }

    /// Ends every proxy left; the run's report.
    fn finish(mut self) -> BridgeReport {
        for (_, mut p) in self.proxies.drain() {
            end_proxy(&mut p, false);
        }
        self.report
    }
}

fn republish(ports: &ActorPorts<ipc::Service>, t: &Transition) -> bool {
    let Ok(sample) = ports.transitions.loan_uninit() else {
        return false;
    };
    let sample = sample.write_payload(*t);
    matches!(sample.send(), Ok(n) if n > 0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_host_speaks_only_for_its_own_slots_and_its_current_agent() {
        let a = RunAnnounce::for_tests(vec![1, 2]);
        let first = HostState {
            first_incarnation: 0,
            ..HostState::default()
        };
        // Host 0's slots are actors 2 and 3; host 1's 4 and 5.
        assert!(admit(&a, &first, 0, 2, 0).is_ok());
        assert!(admit(&a, &first, 0, 3, 7).is_ok(), "a restarted actor");
        let local = admit(&a, &first, 0, 0, 0).unwrap_err();
        assert!(
            local.contains("spoke for actor 0") && local.contains("2..4"),
            "{local}"
        );
        assert!(admit(&a, &first, 0, 4, 0).is_err(), "host 1's actor");
        assert!(
            admit(&a, &first, 2, 6, 0)
                .unwrap_err()
                .contains("this is host 2"),
            "no host 2"
        );
        // Host 1's second agent (epoch 1 when it said hello) runs
        // incarnations 1000.. : the first agent's are refused.
        let second = HostState {
            first_incarnation: 1000,
            ..HostState::default()
        };
        assert!(admit(&a, &second, 1, 4, 1000).is_ok());
        let stale = admit(&a, &second, 1, 4, 3).unwrap_err();
        assert!(
            stale.contains("incarnation 3") && stale.contains("1000..2000"),
            "{stale}"
        );
        assert!(admit(&a, &second, 1, 5, 2000).is_err());
    }
}
