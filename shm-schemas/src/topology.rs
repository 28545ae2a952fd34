//! Every service of a run, wired in one place and namespaced by run id.
//!
//! ```text
//!  actor i ──Transition──────────► safepix/<run>/transitions  (pub-sub, lossless) ──► learner
//!          ──notify──────────────► safepix/<run>/transitions  (event; dead-notifier event)
//!          ──ActorStatus─────────► safepix/<run>/status       (pub-sub, newest wins)
//!          ◄──[u8]+WeightsHeader── safepix/<run>/weights      (pub-sub, history 1, newest wins)
//!          ◄──Control───────────── safepix/<run>/control      (pub-sub, history 1) + event
//! ```
//!
//! The learner creates every service; actors open them. Each run also gets its
//! own iceoryx2 file prefix and root directory ([`iceoryx_config`]), so two runs
//! on one host never share a file and a run's leftovers can be removed whole.
//!
//! Generic over the service flavour: `ipc::Service` between processes,
//! `local::Service` inside one process for unit tests.

use std::time::Duration;

use iceoryx2::node::NodeView;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::{BackpressureAction, BackpressureInfo};
use iceoryx2::prelude::*;
use iceoryx2::service::attribute::AttributeSet;
use iceoryx2::waitset::WaitSetRunResult;

use crate::{ActorStatus, Control, SCHEMA_VERSION, ScalarsLine, Transition, WeightsHeader};

/// Event id the learner receives when an actor's notifier died (dead-node clean-up).
pub const EVENT_ACTOR_DEAD: EventId = EventId::new(1);
/// Event id of "transitions were published".
pub const EVENT_TRANSITIONS: EventId = EventId::new(2);
/// Event id of "a new control word or weights snapshot was published".
pub const EVENT_CONTROL: EventId = EventId::new(3);
/// Attribute every service carries: the creator's schema version.
pub const ATTR_SCHEMA: &str = "safepix.schema_version";
/// Attribute every service carries: the run id in hex.
pub const ATTR_RUN: &str = "safepix.run_id";
/// How long an actor's send may wait for a full learner queue before the
/// sample is dropped (and counted): the learner is then stuck or gone.
pub const SEND_TIMEOUT: Duration = Duration::from_secs(2);

/// Node name of a run's learner.
pub const LEARNER_NODE_NAME: &str = "safepix-learner";

/// Whether a WaitSet's wake-up asks the process to stop: SIGTERM, or SIGINT.
///
/// iceoryx2 reports every EINTR of its wait as [`WaitSetRunResult::Interrupt`],
/// and Linux interrupts that wait without any signal to handle: a process
/// stopped and continued (Ctrl-Z then `fg`, `kill -STOP` / `-CONT` to lend
/// the CPU to something else for a while) or one a debugger attaches to.
/// Those must not end a run that takes hours, so an `Interrupt` counts only
/// when the node's signal handler recorded SIGINT or SIGTERM (which
/// `Node::wait` reads, and clears: act on a `true` at once).
pub fn stop_requested<S: Service>(node: &Node<S>, woke: WaitSetRunResult) -> bool {
    match woke {
        WaitSetRunResult::TerminationRequest => true,
        WaitSetRunResult::Interrupt => node.wait(Duration::ZERO).is_err(),
        WaitSetRunResult::StopRequest | WaitSetRunResult::AllEventsHandled => false,
    }
}

/// Whether the run's learner node is alive (false once it exited or died).
pub fn learner_alive<S: Service>(cfg: &Config) -> bool {
    let mut alive = false;
    let _ = Node::<S>::list(cfg, |state| {
        if let NodeState::Alive(view) = &state
            && view
                .details()
                .as_ref()
                .is_some_and(|d| d.name().as_bytes() == LEARNER_NODE_NAME.as_bytes())
        {
            alive = true;
            return CallbackProgression::Stop;
        }
        CallbackProgression::Continue
    });
    alive
}

/// Node name of an actor slot's incarnation. The learner reads it back from
/// dead nodes to know whose unfinished episodes to drop.
pub fn actor_node_name(actor_id: u32, incarnation: u32) -> String {
    format!("safepix-actor-{actor_id}-{incarnation}")
}

/// Parses [`actor_node_name`].
pub fn parse_actor_node_name(name: &str) -> Option<(u32, u32)> {
    let rest = name.strip_prefix("safepix-actor-")?;
    let (a, i) = rest.split_once('-')?;
    Some((a.parse().ok()?, i.parse().ok()?))
}

/// Service names of one run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServiceNames {
    pub transitions: String,
    pub weights: String,
    pub control: String,
    pub status: String,
    /// The tap (lossy, for tools): validated transitions, training scalars.
    pub tap_transitions: String,
    pub tap_scalars: String,
}

impl ServiceNames {
    pub fn new(run_id: u64) -> Self {
        let base = format!("safepix/{run_id:016x}");
        Self {
            transitions: format!("{base}/transitions"),
            weights: format!("{base}/weights"),
            control: format!("{base}/control"),
            status: format!("{base}/status"),
            tap_transitions: format!("{base}/tap/transitions"),
            tap_scalars: format!("{base}/tap/scalars"),
        }
    }
}

/// Port and buffer limits of a run, sized from its actor count.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Actor slots of the run.
    pub actors: usize,
    /// Envs per actor (samples an actor loans at once).
    pub envs_per_actor: usize,
    /// Transitions the learner's queue holds per actor before the actor waits.
    pub transition_buffer: usize,
    /// Largest weights snapshot before the publisher grows its segment.
    pub initial_weights_bytes: usize,
}

impl Limits {
    pub fn for_actors(actors: usize, envs_per_actor: usize) -> Self {
        Self {
            actors,
            envs_per_actor,
            transition_buffer: 256,
            initial_weights_bytes: 4 << 20,
        }
    }

    /// Ports per actor-side service: a crashed actor's port lingers until its
    /// node is cleaned up while its replacement already runs, so twice the
    /// slots, plus two for tools (monitors, benchmarks).
    pub fn actor_ports(&self) -> usize {
        2 * self.actors + 2
    }

    /// Nodes: every actor port holder, the learner, and the supervisor.
    pub fn nodes(&self) -> usize {
        self.actor_ports() + 2
    }
}

/// Errors of wiring a run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum TopologyError {
    /// No service of this name: the learner of this run is not (yet) up.
    NoSuchService { service: String },
    /// The service's creator speaks another schema version.
    SchemaMismatch {
        service: String,
        ours: u32,
        theirs: String,
    },
    /// Creating or opening a service or port failed.
    Iceoryx { what: String, detail: String },
}

impl std::fmt::Display for TopologyError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::NoSuchService { service } => write!(
                f,
                "service {service} does not exist; is the learner of this run running?"
            ),
            Self::SchemaMismatch {
                service,
                ours,
                theirs,
            } => write!(
                f,
                "service {service} speaks schema version {theirs} but this process speaks schema version {ours}; were they built from different versions?"
            ),
            Self::Iceoryx { what, detail } => write!(f, "{what}: {detail}"),
        }
    }
}

impl std::error::Error for TopologyError {}

fn iox<E: std::fmt::Debug>(what: impl Into<String>) -> impl FnOnce(E) -> TopologyError {
    let what = what.into();
    move |e| TopologyError::Iceoryx {
        what,
        detail: format!("{e:?}"),
    }
}

fn service_name(name: &str) -> Result<ServiceName, TopologyError> {
    ServiceName::new(name).map_err(iox(format!("invalid service name {name}")))
}

/// The iceoryx2 configuration of a run: its own file prefix in `/dev/shm` and
/// its own root directory, so runs never share files and a dead run's
/// leftovers are found by prefix.
pub fn iceoryx_config(run_id: u64) -> Result<Config, TopologyError> {
    let mut cfg = Config::default();
    cfg.global.prefix =
        FileName::new(shm_prefix(run_id).as_bytes()).map_err(iox("iceoryx2 prefix"))?;
    let root = root_dir(run_id);
    cfg.global
        .set_root_path(&Path::new(root.as_bytes()).map_err(iox("iceoryx2 root path"))?);
    Ok(cfg)
}

/// File-name prefix of a run's shared memory in `/dev/shm`.
pub fn shm_prefix(run_id: u64) -> String {
    format!("spx{run_id:016x}_")
}

/// Root directory of a run's iceoryx2 files (kept short: socket paths are
/// limited to 108 bytes).
pub fn root_dir(run_id: u64) -> String {
    format!("/tmp/safepix-iox2/{run_id:016x}/")
}

fn specifier(run_id: u64, schema_version: u32) -> Result<AttributeSpecifier, TopologyError> {
    let key = |k: &str| k.try_into().map_err(iox::<_>(format!("attribute key {k}")));
    let value = |v: String| {
        v.as_str()
            .try_into()
            .map_err(iox::<_>(format!("attribute value {v}")))
    };
    AttributeSpecifier::new()
        .define(&key(ATTR_SCHEMA)?, &value(schema_version.to_string())?)
        .map_err(iox("define schema attribute"))?
        .define(&key(ATTR_RUN)?, &value(format!("{run_id:016x}"))?)
        .map_err(iox("define run attribute"))
}

/// Reads a service's schema-version attribute without opening it, so a peer of
/// another version is refused with both versions named instead of a type error.
pub fn check_schema<S: Service>(
    cfg: &Config,
    name: &str,
    pattern: MessagingPattern,
) -> Result<(), TopologyError> {
    let details =
        S::details(&service_name(name)?, cfg, pattern).map_err(iox(format!("look up {name}")))?;
    let details = details.ok_or_else(|| TopologyError::NoSuchService {
        service: name.into(),
    })?;
    let theirs =
        schema_attribute(details.static_details.attributes()).unwrap_or_else(|| "(none)".into());
    if theirs != SCHEMA_VERSION.to_string() {
        return Err(TopologyError::SchemaMismatch {
            service: name.into(),
            ours: SCHEMA_VERSION,
            theirs,
        });
    }
    Ok(())
}

fn schema_attribute(attributes: &AttributeSet) -> Option<String> {
    attributes
        .iter()
        .find(|a| a.key().as_bytes() == ATTR_SCHEMA.as_bytes())
        .map(|a| a.value().to_string())
}

/// Whether a run's learner has created its services.
pub fn run_exists<S: Service>(cfg: &Config, run_id: u64) -> Result<bool, TopologyError> {
    let name = ServiceNames::new(run_id).control;
    S::does_exist(
        &service_name(&name)?,
        cfg,
        MessagingPattern::PublishSubscribe,
    )
    .map_err(iox(format!("look up {name}")))
}

/// What [`cleanup_run`] removed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Cleanup {
    /// Dead nodes whose resources were reclaimed.
    pub dead_nodes: usize,
    /// Files removed from `/dev/shm`.
    pub shm_files: usize,
    /// Whether the run's root directory was removed.
    pub root_removed: bool,
}

/// Nodes of a run that are still alive.
/// Whether a node is one of the run's own processes (its learner or an
/// actor), not a tool reading it (the tap's readers).
pub fn is_run_process(name: &str) -> bool {
    name == LEARNER_NODE_NAME || parse_actor_node_name(name).is_some()
}

/// Alive nodes of the run's own processes (`is_run_process`): tools do not
/// count, so a tool never holds a run's shutdown up.
pub fn alive_run_nodes(run_id: u64) -> Result<usize, TopologyError> {
    let cfg = iceoryx_config(run_id)?;
    let mut alive = 0;
    Node::<ipc::Service>::list(&cfg, |state| {
        if let NodeState::Alive(view) = &state
            && view
                .details()
                .as_ref()
                .is_some_and(|d| is_run_process(&d.name().to_string()))
        {
            alive += 1;
        }
        CallbackProgression::Continue
    })
    .map_err(iox("list nodes"))?;
    Ok(alive)
}

pub fn alive_nodes(run_id: u64) -> Result<usize, TopologyError> {
    let cfg = iceoryx_config(run_id)?;
    let mut alive = 0;
    Node::<ipc::Service>::list(&cfg, |state| {
        if matches!(state, NodeState::Alive(_)) {
            alive += 1;
        }
        CallbackProgression::Continue
    })
    .map_err(iox("list nodes"))?;
    Ok(alive)
}

/// Takes group and other permissions off every `/dev/shm` file and every
/// entry of the iceoryx2 root of a run. iceoryx2 creates its node-counter
/// segment (`…global_mgmt`, 16 bytes, no run data) world-writable and its
/// directories 0750 whatever the umask; everything else it creates follows
/// the process umask (0077 in safepix). The learner calls this once its
/// services exist, each actor once its node does. Returns the entries changed.
pub fn make_run_private(run_id: u64) -> std::io::Result<usize> {
    use std::os::unix::fs::PermissionsExt;
    let private = |path: &std::path::Path| -> std::io::Result<usize> {
        // Entries may come and go while other processes of the run start.
        let Ok(meta) = std::fs::symlink_metadata(path) else {
            return Ok(0);
        };
        let mode = meta.permissions().mode();
        if mode & 0o077 == 0 || meta.file_type().is_symlink() {
            return Ok(0);
        }
        match std::fs::set_permissions(path, std::fs::Permissions::from_mode(mode & 0o7700)) {
            Ok(()) => Ok(1),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(0),
            Err(e) => Err(e),
        }
    };
    let prefix = shm_prefix(run_id);
    let mut changed = 0;
    for entry in std::fs::read_dir("/dev/shm")?.flatten() {
        if entry.file_name().to_string_lossy().starts_with(&prefix) {
            changed += private(&entry.path())?;
        }
    }
    let mut stack = vec![std::path::PathBuf::from(root_dir(run_id))];
    while let Some(p) = stack.pop() {
        changed += private(&p)?;
        if p.is_dir() {
            stack.extend(std::fs::read_dir(&p)?.flatten().map(|e| e.path()));
        }
    }
    Ok(changed)
}

/// Removes every trace of a finished run: reclaims dead nodes (dead-node
/// clean-up), then deletes the run's `/dev/shm` files and root directory.
/// Refuses while any node of the run is alive.
pub fn cleanup_run(run_id: u64) -> Result<Cleanup, TopologyError> {
    let cfg = iceoryx_config(run_id)?;
    let mut out = Cleanup::default();
    let mut alive = 0;
    Node::<ipc::Service>::list(&cfg, |state| {
        match state {
            NodeState::Alive(_) => alive += 1,
            NodeState::Dead(view) => {
                out.dead_nodes += usize::from(view.try_remove_stale_resources().is_ok())
            }
            _ => {}
        }
        CallbackProgression::Continue
    })
    .map_err(iox("list nodes"))?;
    if alive > 0 {
        return Err(TopologyError::Iceoryx {
            what: format!("clean up run {run_id:016x}"),
            detail: format!("{alive} node(s) still alive"),
        });
    }
    let prefix = shm_prefix(run_id);
    if let Ok(entries) = std::fs::read_dir("/dev/shm") {
        for e in entries.flatten() {
            if e.file_name().to_string_lossy().starts_with(&prefix)
                && std::fs::remove_file(e.path()).is_ok()
            {
                out.shm_files += 1;
            }
        }
    }
    out.root_removed = std::fs::remove_dir_all(root_dir(run_id)).is_ok();
    Ok(out)
}

/// Cleans up every run on this host whose nodes are all dead (e.g. after a
/// SIGKILL of everything), so a new run starts without manual clean-up.
/// Runs younger than `min_age` are left alone: their first node may still be
/// coming up. Returns the run ids that were removed.
pub fn sweep_stale_runs(min_age: Duration) -> Vec<u64> {
    let mut removed = vec![];
    let Ok(entries) = std::fs::read_dir("/tmp/safepix-iox2") else {
        return removed;
    };
    for e in entries.flatten() {
        let Some(run_id) = u64::from_str_radix(&e.file_name().to_string_lossy(), 16).ok() else {
            continue;
        };
        let age = e
            .metadata()
            .and_then(|m| m.modified())
            .ok()
            .and_then(|t| t.elapsed().ok());
        if age.is_none_or(|a| a < min_age) {
            continue;
        }
        if alive_nodes(run_id) == Ok(0) && cleanup_run(run_id).is_ok() {
            removed.push(run_id);
        }
    }
    removed
}

/// The learner's ends of every service of a run.
#[derive(Debug)]
pub struct LearnerPorts<S: Service> {
    pub transitions: Subscriber<S, Transition, ()>,
    pub transitions_listener: Listener<S>,
    pub status: Subscriber<S, ActorStatus, ()>,
    pub weights: Publisher<S, [u8], WeightsHeader>,
    pub control: Publisher<S, Control, ()>,
    pub control_notifier: Notifier<S>,
}

/// The actor's ends of every service of a run.
#[derive(Debug)]
pub struct ActorPorts<S: Service> {
    pub transitions: Publisher<S, Transition, ()>,
    pub transitions_notifier: Notifier<S>,
    pub status: Publisher<S, ActorStatus, ()>,
    pub weights: Subscriber<S, [u8], WeightsHeader>,
    pub control: Subscriber<S, Control, ()>,
    pub control_listener: Listener<S>,
}

/// Creates every service of a run and the learner's ports. `schema_version`
/// is what the services advertise: [`SCHEMA_VERSION`] except in the test that
/// proves a mismatched peer is refused.
pub fn create_learner<S: Service>(
    node: &Node<S>,
    run_id: u64,
    limits: Limits,
    schema_version: u32,
) -> Result<LearnerPorts<S>, TopologyError> {
    let names = ServiceNames::new(run_id);
    let attrs = specifier(run_id, schema_version)?;
    let ports = limits.actor_ports();
    let nodes = limits.nodes();

    let transitions = node
        .service_builder(&service_name(&names.transitions)?)
        .publish_subscribe::<Transition>()
        .max_publishers(ports)
        .max_subscribers(1)
        .max_nodes(nodes)
        .subscriber_max_buffer_size(limits.transition_buffer)
        .subscriber_max_borrowed_samples(4)
        .history_size(0)
        .enable_safe_overflow(false)
        .create_with_attributes(&attrs)
        .map_err(iox(format!("create {}", names.transitions)))?;
    let transitions_event = node
        .service_builder(&service_name(&names.transitions)?)
        .event()
        .max_notifiers(ports)
        .max_listeners(1)
        .max_nodes(nodes)
        .notifier_dead_event(EVENT_ACTOR_DEAD)
        .create_with_attributes(&attrs)
        .map_err(iox(format!("create event {}", names.transitions)))?;
    let status = node
        .service_builder(&service_name(&names.status)?)
        .publish_subscribe::<ActorStatus>()
        .max_publishers(ports)
        .max_subscribers(2)
        .max_nodes(nodes)
        .subscriber_max_buffer_size(limits.actor_ports() * 4)
        .enable_safe_overflow(true)
        .create_with_attributes(&attrs)
        .map_err(iox(format!("create {}", names.status)))?;
    let weights = node
        .service_builder(&service_name(&names.weights)?)
        .publish_subscribe::<[u8]>()
        .user_header::<WeightsHeader>()
        .max_publishers(1)
        .max_subscribers(ports)
        .max_nodes(nodes)
        .subscriber_max_buffer_size(1)
        .subscriber_max_borrowed_samples(1)
        .history_size(1)
        .enable_safe_overflow(true)
        .create_with_attributes(&attrs)
        .map_err(iox(format!("create {}", names.weights)))?;
    let control = node
        .service_builder(&service_name(&names.control)?)
        .publish_subscribe::<Control>()
        .max_publishers(2)
        .max_subscribers(ports)
        .max_nodes(nodes)
        .subscriber_max_buffer_size(2)
        .history_size(1)
        .enable_safe_overflow(true)
        .create_with_attributes(&attrs)
        .map_err(iox(format!("create {}", names.control)))?;
    let control_event = node
        .service_builder(&service_name(&names.control)?)
        .event()
        .max_notifiers(2)
        .max_listeners(ports)
        .max_nodes(nodes)
        .create_with_attributes(&attrs)
        .map_err(iox(format!("create event {}", names.control)))?;

    Ok(LearnerPorts {
        transitions: transitions
            .subscriber_builder()
            .create()
            .map_err(iox("transitions subscriber"))?,
        transitions_listener: transitions_event
            .listener_builder()
            .create()
            .map_err(iox("transitions listener"))?,
        status: status
            .subscriber_builder()
            .create()
            .map_err(iox("status subscriber"))?,
        weights: weights
            .publisher_builder()
            .initial_max_slice_len(limits.initial_weights_bytes)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(1)
            .create()
            .map_err(iox("weights publisher"))?,
        control: control
            .publisher_builder()
            .create()
            .map_err(iox("control publisher"))?,
        control_notifier: control_event
            .notifier_builder()
            .default_event_id(EVENT_CONTROL)
            .create()
            .map_err(iox("control notifier"))?,
    })
}

/// Subscriber slots of each tap service: tools reading a run at once (a
/// killed tool's slot is freed when the learner reaps its node).
pub const TAP_TOOLS: usize = 4;
/// Samples a tool's queue holds before the oldest is overwritten.
pub const TAP_BUFFER: usize = 64;

/// The learner's ends of the run's tap: a lossy copy, for tools, of what
/// the learner validated and logged. Safe overflow: a tool that stops
/// reading loses its oldest samples, never holds the learner up.
#[derive(Debug)]
pub struct TapPorts<S: Service> {
    pub transitions: Publisher<S, Transition, ()>,
    pub scalars: Publisher<S, ScalarsLine, ()>,
    transitions_service:
        iceoryx2::service::port_factory::publish_subscribe::PortFactory<S, Transition, ()>,
    scalars_service:
        iceoryx2::service::port_factory::publish_subscribe::PortFactory<S, ScalarsLine, ()>,
}

impl<S: Service> TapPorts<S> {
    /// Tools subscribed to the transitions (a dead tool counts until reaped).
    pub fn transition_readers(&self) -> usize {
        use iceoryx2::service::port_factory::PortFactory as _;
        self.transitions_service
            .dynamic_config()
            .number_of_subscribers()
    }

    /// Tools subscribed to the scalars.
    pub fn scalar_readers(&self) -> usize {
        use iceoryx2::service::port_factory::PortFactory as _;
        self.scalars_service
            .dynamic_config()
            .number_of_subscribers()
    }
}

type TapService<S, T> = iceoryx2::service::port_factory::publish_subscribe::PortFactory<S, T, ()>;
/// A tap service and the learner's publisher on it.
type TapEnd<S, T> = (TapService<S, T>, Publisher<S, T, ()>);

/// One tap service of payload `T` and the learner's publisher on it:
/// safe overflow, [`TAP_TOOLS`] subscribers of [`TAP_BUFFER`] samples, the
/// learner the one publisher, which discards rather than waits.
fn tap_service<S: Service, T: std::fmt::Debug + ZeroCopySend>(
    node: &Node<S>,
    name: &str,
    attrs: &AttributeSpecifier,
) -> Result<TapEnd<S, T>, TopologyError> {
    let service = node
        .service_builder(&service_name(name)?)
        .publish_subscribe::<T>()
        .max_publishers(1)
        .max_subscribers(TAP_TOOLS)
        // The learner, the tools, and as many dead tools not yet reaped.
        .max_nodes(1 + 2 * TAP_TOOLS)
        .subscriber_max_buffer_size(TAP_BUFFER)
        .subscriber_max_borrowed_samples(2)
        .history_size(0)
        .enable_safe_overflow(true)
        .create_with_attributes(attrs)
        .map_err(iox(format!("create {name}")))?;
    let publisher = service
        .publisher_builder()
        .max_loaned_samples(1)
        .backpressure_strategy(BackpressureStrategy::DiscardData)
        .create()
        .map_err(iox(format!("{name} publisher")))?;
    Ok((service, publisher))
}

/// Creates the run's tap services (`safepix/<run>/tap/transitions`,
/// `…/tap/scalars`, the run's schema attributes) and the learner's publishers.
pub fn create_tap<S: Service>(
    node: &Node<S>,
    run_id: u64,
    schema_version: u32,
) -> Result<TapPorts<S>, TopologyError> {
    let names = ServiceNames::new(run_id);
    let attrs = specifier(run_id, schema_version)?;
    let (transitions_service, transitions) = tap_service(node, &names.tap_transitions, &attrs)?;
    let (scalars_service, scalars) = tap_service(node, &names.tap_scalars, &attrs)?;
    Ok(TapPorts {
        transitions,
        scalars,
        transitions_service,
        scalars_service,
    })
}

/// Opens the services of a run for an actor, after checking the learner
/// speaks this build's schema version.
pub fn open_actor<S: Service>(
    node: &Node<S>,
    run_id: u64,
    limits: Limits,
) -> Result<ActorPorts<S>, TopologyError> {
    let names = ServiceNames::new(run_id);
    let cfg = node.config();
    check_schema::<S>(cfg, &names.control, MessagingPattern::PublishSubscribe)?;
    for name in [&names.transitions, &names.weights, &names.status] {
        check_schema::<S>(cfg, name, MessagingPattern::PublishSubscribe)?;
    }

    let transitions = node
        .service_builder(&service_name(&names.transitions)?)
        .publish_subscribe::<Transition>()
        .enable_safe_overflow(false)
        .open()
        .map_err(iox(format!("open {}", names.transitions)))?;
    let transitions_event = node
        .service_builder(&service_name(&names.transitions)?)
        .event()
        .open()
        .map_err(iox(format!("open event {}", names.transitions)))?;
    let status = node
        .service_builder(&service_name(&names.status)?)
        .publish_subscribe::<ActorStatus>()
        .open()
        .map_err(iox(format!("open {}", names.status)))?;
    let weights = node
        .service_builder(&service_name(&names.weights)?)
        .publish_subscribe::<[u8]>()
        .user_header::<WeightsHeader>()
        .open()
        .map_err(iox(format!("open {}", names.weights)))?;
    let control = node
        .service_builder(&service_name(&names.control)?)
        .publish_subscribe::<Control>()
        .open()
        .map_err(iox(format!("open {}", names.control)))?;
    let control_event = node
        .service_builder(&service_name(&names.control)?)
        .event()
        .open()
        .map_err(iox(format!("open event {}", names.control)))?;

    Ok(ActorPorts {
        transitions: transitions
            .publisher_builder()
            .max_loaned_samples(limits.envs_per_actor.max(1) + 1)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .set_backpressure_handler(bounded_retry)
            .create()
            .map_err(iox("transitions publisher"))?,
        transitions_notifier: transitions_event
            .notifier_builder()
            .default_event_id(EVENT_TRANSITIONS)
            .create()
            .map_err(iox("transitions notifier"))?,
        status: status
            .publisher_builder()
            .create()
            .map_err(iox("status publisher"))?,
        weights: weights
            .subscriber_builder()
            .history_request(1)
            .create()
            .map_err(iox("weights subscriber"))?,
        control: control
            .subscriber_builder()
            .history_request(1)
            .create()
            .map_err(iox("control subscriber"))?,
        control_listener: control_event
            .listener_builder()
            .create()
            .map_err(iox("control listener"))?,
    })
}

/// Lossless delivery while the learner keeps up; a learner that has not taken
/// a sample for [`SEND_TIMEOUT`] is stuck or gone, and the sample is dropped
/// and reported as a failed send instead of spinning forever.
fn bounded_retry(info: &BackpressureInfo) -> BackpressureAction {
    if info.elapsed_time < SEND_TIMEOUT {
        if info.retries > 64 {
            std::thread::yield_now();
        }
        BackpressureAction::Retry
    } else {
        BackpressureAction::DiscardDataAndFail
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tests::transition;

    fn node(name: &str) -> Node<local::Service> {
        NodeBuilder::new()
            .name(&name.try_into().unwrap())
            .create::<local::Service>()
            .unwrap()
    }

    #[test]
    fn actor_node_names_round_trip() {
        assert_eq!(parse_actor_node_name(&actor_node_name(3, 7)), Some((3, 7)));
        assert_eq!(parse_actor_node_name("safepix-learner"), None);
    }

    #[test]
    fn names_are_namespaced_by_run() {
        let a = ServiceNames::new(1);
        let b = ServiceNames::new(2);
        assert_ne!(a.transitions, b.transitions);
        assert!(a.transitions.contains("0000000000000001"));
        assert!(shm_prefix(1) != shm_prefix(2) && root_dir(1) != root_dir(2));
    }

    #[test]
    fn transitions_flow_in_place_from_actor_to_learner() {
        let run = 0x5a_fe;
        let learner_node = node("learner");
        let learner =
            create_learner(&learner_node, run, Limits::for_actors(2, 1), SCHEMA_VERSION).unwrap();
        let actor_node = node("actor");
        let actor = open_actor(&actor_node, run, Limits::for_actors(2, 1)).unwrap();
        let mut sample = actor.transitions.loan_uninit().unwrap();
        let msg = transition(run);
        // SAFETY: the whole payload is written before `assume_init`.
        let sample = unsafe {
            sample.payload_mut().as_mut_ptr().write(msg);
            sample.assume_init()
        };
        assert_eq!(sample.send().unwrap(), 1);
        actor.transitions_notifier.notify().unwrap();
        let mut events = vec![];
        learner
            .transitions_listener
            .try_wait(|e| events.push(e.id))
            .unwrap();
        assert_eq!(events, vec![EVENT_TRANSITIONS]);
        let got = learner.transitions.receive().unwrap().expect("one sample");
        assert_eq!(got.payload().header, msg.header);
        assert_eq!(got.payload().validate(run), Ok(()));
    }

    #[test]
    fn weights_reach_a_late_actor_through_history() {
        let run = 0x77;
        let learner_node = node("learner");
        let learner =
            create_learner(&learner_node, run, Limits::for_actors(1, 1), SCHEMA_VERSION).unwrap();
        let blob: Vec<u8> = (0..5000u32).map(|i| i as u8).collect();
        let mut s = learner.weights.loan_slice_uninit(blob.len()).unwrap();
        *s.user_header_mut() = WeightsHeader {
            schema_version: SCHEMA_VERSION,
            algorithm: crate::Algorithm::Collect as u32,
            run_id: run,
            layout_hash: 9,
            policy_version: 1,
            byte_len: blob.len() as u64,
            checksum: crate::checksum(&blob),
        };
        s.write_from_slice(&blob).send().unwrap();
        let actor_node = node("actor");
        let actor = open_actor(&actor_node, run, Limits::for_actors(1, 1)).unwrap();
        use iceoryx2::port::update_connections::UpdateConnections;
        learner.weights.update_connections().unwrap();
        let got = actor
            .weights
            .receive()
            .unwrap()
            .expect("history delivers the snapshot");
        assert_eq!(got.user_header().validate(run, 9, got.payload()), Ok(()));
        assert_eq!(got.payload(), &blob[..]);
    }

    #[test]
    fn a_learner_of_another_schema_version_is_refused_by_name() {
        let run = 0x99;
        let learner_node = node("learner");
        let _learner = create_learner(
            &learner_node,
            run,
            Limits::for_actors(1, 1),
            SCHEMA_VERSION + 1,
        )
        .unwrap();
        let actor_node = node("actor");
        let err = open_actor(&actor_node, run, Limits::for_actors(1, 1)).unwrap_err();
        assert!(
            matches!(err, TopologyError::SchemaMismatch { .. }),
            "{err:?}"
        );
        let msg = err.to_string();
        assert!(
            msg.contains("schema version 2") && msg.contains("schema version 1"),
            "{msg}"
        );
    }

    #[test]
    fn an_actor_without_a_learner_is_told_so() {
        let actor_node = node("actor");
        let err = open_actor(&actor_node, 0x1234, Limits::for_actors(1, 1)).unwrap_err();
        assert!(
            matches!(err, TopologyError::NoSuchService { .. }),
            "{err:?}"
        );
    }
}
