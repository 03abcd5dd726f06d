//! Opening each process's side of a run's iceoryx2 services.
//!
//! Every link is generic over the iceoryx2 service kind: production uses
//! [`iceoryx2::service::ipc::Service`] (shared memory between processes),
//! unit tests can use [`iceoryx2::service::local::Service`] (one process).
//! See the crate docs for the channels and their sizing.

use crate::PROTOCOL_VERSION;
use crate::actor_to_replay::TransitionHeader;
use crate::learner_to_actor::ParamsHeader;
use crate::learner_to_replay::{PriorityEntry, PriorityHeader};
use crate::replay_stats::ReplayStats;
use crate::replay_to_learner::{BatchError, BatchHeader, BatchView};
use iceoryx2::node::NodeView;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::port::{BackpressureAction, BackpressureInfo};
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::sample_mut_uninit::SampleMutUninit;
use iceoryx2::service::attribute::{AttributeKey, AttributeSpecifier, AttributeValue};
use iceoryx2::service::builder::event::{EventCreateError, EventOpenError};
use iceoryx2::service::builder::publish_subscribe::{
    PublishSubscribeCreateError, PublishSubscribeOpenError,
};
use std::fmt::Display;
use std::mem::MaybeUninit;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

mod relay;
pub use relay::{ActorHostLink, RemoteActorsLink};

/// The most training actors a run may have (`run.actors`, checked by the
/// config's validation).
pub const MAX_ACTORS: usize = 1024;
/// Training actors the services are sized for in a process that did not
/// call [`size_services_for`] (tests, benches).
const DEFAULT_SERVICE_ACTORS: usize = 256;
static SERVICE_ACTORS: AtomicUsize = AtomicUsize::new(DEFAULT_SERVICE_ACTORS);

/// Sizes the services this process creates for a run of `actors` training
/// actors (its config's `run.actors`, clamped to [`MAX_ACTORS`]) and the
/// evaluator: publishers of `actor_to_replay`, subscribers of
/// `learner_to_actor`, notifiers and nodes. Every binary calls it from its
/// config before it opens a link. Whichever process of a run creates a
/// service sizes it; the others open it as it is, so a run's processes
/// need not agree on the number, but an actor beyond it cannot connect
/// (the actor binary refuses an id outside `run.actors` at start).
pub fn size_services_for(actors: usize) {
    SERVICE_ACTORS.store(actors.min(MAX_ACTORS), Ordering::Relaxed);
}

/// Ports of the actor-facing services: every actor and the evaluator,
/// twice (a restarted actor's new port while its dead one waits to be
/// cleaned), and room for tools (`learner status`, benches).
fn actor_ports() -> usize {
    2 * (SERVICE_ACTORS.load(Ordering::Relaxed) + 1) + 8
}

fn run_nodes() -> usize {
    actor_ports() + EXTRA_NODES
}
/// Transitions an actor may have queued towards the replay server before
/// its sends wait (backpressure).
pub const TRANSITION_QUEUE: usize = 32;
/// Transitions of one actor the replay server may hold borrowed at once
/// (its staging: see `replay_server::server::Staging`). iceoryx2's receive
/// skips a publisher at this limit, which is what shares the server's
/// reads fairly among the actors.
pub const MAX_BORROWED_TRANSITIONS: usize = TRANSITION_QUEUE;
/// Batches the learner may hold granted-but-unconsumed (its prefetch).
pub const MAX_BATCH_CREDITS: usize = 2;
/// Service attribute that carries [`PROTOCOL_VERSION`].
pub const VERSION_ATTRIBUTE: &str = "vima.protocol_version";

const PAYLOAD_ALIGNMENT: usize = 8;
/// Time a new actor link gives the replay server to connect to it.
const CONNECT_GRACE: Duration = Duration::from_millis(50);
const EXTRA_NODES: usize = 16;

/// Errors of the transport. Each names the service (or run id) it concerns;
/// iceoryx2's own error is the source (printed after a colon by the
/// binaries' `{:#}`), typed: `downcast_ref` it to inspect the variant.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    #[error("invalid run id `{run_id}`: {reason}")]
    InvalidRunId {
        run_id: String,
        reason: &'static str,
    },
    #[error(
        "protocol version mismatch on service `{service}`: this process speaks version {ours}, \
         the running service speaks version {theirs} (build all binaries from one commit)"
    )]
    VersionMismatch {
        service: String,
        ours: u32,
        theirs: String,
    },
    #[error("cannot create iceoryx2 node `{node}`")]
    Node {
        node: String,
        #[source]
        source: IoxError,
    },
    #[error("cannot open service `{service}`")]
    OpenService {
        service: String,
        #[source]
        source: IoxError,
    },
    #[error("cannot create {port} port on service `{service}`")]
    CreatePort {
        service: String,
        port: &'static str,
        #[source]
        source: IoxError,
    },
    #[error("cannot loan {len} bytes on service `{service}`")]
    Loan {
        service: String,
        len: usize,
        #[source]
        source: IoxError,
    },
    #[error("cannot send on service `{service}`")]
    Send {
        service: String,
        #[source]
        source: IoxError,
    },
    #[error("cannot receive on service `{service}`")]
    Receive {
        service: String,
        #[source]
        source: IoxError,
    },
    #[error("cannot wait on service `{service}`")]
    Wait {
        service: String,
        #[source]
        source: IoxError,
    },
    #[error("frame of {got} bytes on service `{service}`, expected {expected}")]
    FrameLength {
        service: String,
        expected: usize,
        got: usize,
    },
    #[error(transparent)]
    Batch(#[from] BatchError),
}

/// The iceoryx2 error under a [`TransportError`], kept as its own type
/// (`downcast_ref::<iceoryx2::port::ReceiveError>()` and so on).
pub type IoxError = Box<dyn std::error::Error + Send + Sync + 'static>;

fn msg(e: impl std::fmt::Debug) -> String {
    format!("{e:?}")
}

/// A validated run id: 1 to 48 characters of `[A-Za-z0-9_.-]`. It prefixes
/// every service and node name of the run.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct RunId(String);

impl RunId {
    /// Validates `id`.
    pub fn new(id: &str) -> Result<Self, TransportError> {
        let bad = |reason| TransportError::InvalidRunId {
            run_id: id.to_owned(),
            reason,
        };
        if id.is_empty() || id.len() > 48 {
            return Err(bad("must have 1 to 48 characters"));
        }
        if !id
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b"_.-".contains(&b))
        {
            return Err(bad("may only contain A-Z a-z 0-9 _ . -"));
        }
        Ok(Self(id.to_owned()))
    }
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl Display for RunId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

/// The services of a run, named by direction.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Channel {
    /// Actor → replay transitions (pub-sub, `[u8]` frame + [`TransitionHeader`]).
    ActorToReplay,
    /// Replay → learner batches (pub-sub, `[u8]` + [`BatchHeader`]).
    ReplayToLearner,
    /// Learner → replay priorities and credits (pub-sub, `[PriorityEntry]` + [`PriorityHeader`]).
    LearnerToReplay,
    /// Learner → actors parameters (pub-sub, `[u8]` + [`ParamsHeader`]).
    LearnerToActor,
    /// Replay → anyone counters (pub-sub, [`ReplayStats`]).
    ReplayStats,
    /// Wakes the replay server (event; actors and the learner notify).
    ReplayWake,
    /// Wakes the learner when a batch was sent (event).
    LearnerWake,
}

impl Channel {
    /// The last part of the service name.
    pub fn suffix(self) -> &'static str {
        match self {
            Channel::ActorToReplay => "actor_to_replay",
            Channel::ReplayToLearner => "replay_to_learner",
            Channel::LearnerToReplay => "learner_to_replay",
            Channel::LearnerToActor => "learner_to_actor",
            Channel::ReplayStats => "replay_stats",
            Channel::ReplayWake => "replay_wake",
            Channel::LearnerWake => "learner_wake",
        }
    }
    /// `<run_id>/<suffix>`.
    pub fn service_name(self, run_id: &RunId) -> String {
        format!("{}/{}", run_id.as_str(), self.suffix())
    }
}

fn service_name(run_id: &RunId, channel: Channel) -> Result<(String, ServiceName), TransportError> {
    let s = channel.service_name(run_id);
    let name = ServiceName::new(&s).map_err(|e| TransportError::OpenService {
        service: s.clone(),
        source: e.into(),
    })?;
    Ok((s, name))
}

fn version_key() -> AttributeKey {
    AttributeKey::try_from(VERSION_ATTRIBUTE).expect("constant attribute key is valid")
}

fn version_value(version: u32) -> AttributeValue {
    AttributeValue::try_from(version.to_string().as_str())
        .expect("a number is a valid attribute value")
}

fn version_verifier_for(version: u32) -> AttributeVerifier {
    AttributeVerifier::new()
        .require(&version_key(), &version_value(version))
        .expect("one attribute fits")
}

/// The version attribute a service is created with.
fn version_specifier_for(version: u32) -> AttributeSpecifier {
    AttributeSpecifier::new()
        .define(&version_key(), &version_value(version))
        .expect("one attribute fits")
}

/// Fails with [`TransportError::VersionMismatch`] when the service exists
/// and was created by a process of another protocol version.
fn check_version<S: Service>(
    name: &ServiceName,
    service: &str,
    pattern: MessagingPattern,
    config: &Config,
    ours: u32,
) -> Result<(), TransportError> {
    let details = S::details(name, config, pattern).map_err(|e| TransportError::OpenService {
        service: service.to_owned(),
        source: e.into(),
    })?;
    let Some(details) = details else {
        return Ok(());
    };
    let theirs = details
        .static_details
        .attributes()
        .key_value(&version_key(), 0)
        .map(|v| v.to_string())
        .unwrap_or_else(|| "none (not a vima service)".to_owned());
    if theirs == ours.to_string() {
        Ok(())
    } else {
        Err(TransportError::VersionMismatch {
            service: service.to_owned(),
            ours,
            theirs,
        })
    }
}

/// An open-or-create failure of iceoryx2 that may be a peer of another
/// protocol version: attributes (the version) or payload types that do
/// not match the running service's.
trait OpenFailure: std::error::Error + Send + Sync + 'static {
    fn incompatible(&self) -> bool;
}

impl OpenFailure for PublishSubscribeOpenError {
    fn incompatible(&self) -> bool {
        matches!(
            self,
            PublishSubscribeOpenError::IncompatibleAttributes
                | PublishSubscribeOpenError::IncompatibleTypes
        )
    }
}

impl OpenFailure for EventOpenError {
    fn incompatible(&self) -> bool {
        matches!(self, EventOpenError::IncompatibleAttributes)
    }
}

/// The error of a failed [`open_then_create`] (`Ok`: the open failed,
/// `Err`: the creation): [`TransportError::VersionMismatch`] where the
/// running service speaks another version, else `OpenService`.
fn open_error<S: Service>(
    e: Result<impl OpenFailure, impl std::error::Error + Send + Sync + 'static>,
    name: &ServiceName,
    service: &str,
    pattern: MessagingPattern,
    config: &Config,
    ours: u32,
) -> TransportError {
    let source: IoxError = match e {
        Ok(open) => {
            if open.incompatible()
                && let Err(v) = check_version::<S>(name, service, pattern, config, ours)
            {
                return v;
            }
            open.into()
        }
        Err(create) => create.into(),
    };
    TransportError::OpenService {
        service: service.to_owned(),
        source,
    }
}

/// Creates this process's node, named `<run_id>/<role>` (so that
/// [`cleanup_stale`] can find a dead one of this run).
pub fn open_node<S: Service>(run_id: &RunId, role: &str) -> Result<Node<S>, TransportError> {
    set_log_level_from_env_or(LogLevel::Error);
    let node = format!("{}/{}", run_id.as_str(), role);
    let name = NodeName::new(&node).map_err(|e| TransportError::Node {
        node: node.clone(),
        source: e.into(),
    })?;
    let created =
        NodeBuilder::new()
            .name(&name)
            .create::<S>()
            .map_err(|e| TransportError::Node {
                node,
                source: e.into(),
            })?;
    let prefix =
        String::from_utf8_lossy(Config::global_config().global.prefix.as_bytes()).into_owned();
    restrict_global_segments(std::path::Path::new(SHM_DIR), &prefix);
    Ok(created)
}

/// Where iceoryx2 keeps its POSIX shared memory on Linux.
const SHM_DIR: &str = "/dev/shm";

/// iceoryx2 0.10 creates its global management segment (its node-id
/// counter, `<SHM_DIR>/<prefix>*.global_mgmt`) with mode 0666, and its
/// config has no permission setting; every other file of a run is 0600
/// or in a 0750 directory. The first node of a user on this host therefore
/// takes the group and other bits off those segments it owns: another user
/// can then neither read the counter nor write it (a write could hand two
/// nodes one id and fail the next node's creation). Segments another user
/// owns are left as they are, with a warning. Returns how many were changed.
pub fn restrict_global_segments(dir: &std::path::Path, prefix: &str) -> usize {
    use std::os::unix::fs::{MetadataExt, PermissionsExt};
    let Ok(me) = std::fs::metadata("/proc/self").map(|m| m.uid()) else {
        return 0;
    };
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    let mut changed = 0;
    for entry in entries.flatten() {
        let name = entry.file_name();
        let name = name.to_string_lossy();
        if !name.starts_with(prefix) || !name.ends_with(".global_mgmt") {
            continue;
        }
        let Ok(meta) = entry.metadata() else { continue };
        if meta.mode() & 0o077 == 0 {
            continue;
        }
        if meta.uid() != me {
            tracing::warn!(
                file = %entry.path().display(),
                owner = meta.uid(),
                mode = format!("{:o}", meta.mode() & 0o777),
                "iceoryx2's global segment belongs to another user and is open to others"
            );
            continue;
        }
        let mode = meta.mode() & 0o700;
        match std::fs::set_permissions(entry.path(), std::fs::Permissions::from_mode(mode)) {
            Ok(()) => changed += 1,
            Err(e) => {
                tracing::warn!(file = %entry.path().display(), error = %e, "cannot restrict iceoryx2's global segment")
            }
        }
    }
    changed
}

/// Removes the resources of dead nodes of this run (a crashed earlier run
/// with the same id, or a killed process). Returns how many were cleaned.
pub fn cleanup_stale<S: Service>(run_id: &RunId) -> Result<u64, TransportError> {
    set_log_level_from_env_or(LogLevel::Error);
    let prefix = format!("{}/", run_id.as_str());
    let mut cleaned = 0;
    let mut failure = None;
    Node::<S>::list(Config::global_config(), |state| {
        if let NodeState::Dead(view) = state {
            let ours = view
                .details()
                .as_ref()
                .is_some_and(|d| d.name().as_str().starts_with(&prefix));
            if ours {
                match view.try_remove_stale_resources() {
                    Ok(()) => cleaned += 1,
                    Err(e) => failure = Some(msg(e)),
                }
            }
        }
        CallbackProgression::Continue
    })
    .map_err(|e| TransportError::Node {
        node: format!("{prefix}*"),
        source: e.into(),
    })?;
    if let Some(message) = failure {
        tracing::warn!(
            run_id = run_id.as_str(),
            message,
            "could not clean a dead node"
        );
    }
    Ok(cleaned)
}

// ---------------------------------------------------------------- services

/// What a failed open says about creating the service.
enum Absent {
    /// It does not exist: create it.
    Create,
    /// It is being created or destroyed: try to open it again.
    Wait,
    /// Any other failure.
    Fail,
}

/// How long [`open_then_create`] retries a service in flux.
const OPEN_OR_CREATE_TIMEOUT: Duration = Duration::from_secs(5);

/// Opens a service as it exists (as its creator sized it: nothing is
/// required of its sizes, so a process sized for fewer actors can open a
/// service made for more, and the reverse), else creates it with this
/// process's sizes; a creation that lost a race to another process opens
/// what that one made. The error: `Ok(open error)` or `Err(create error)`.
fn open_then_create<F, O, C>(
    mut open: impl FnMut() -> Result<F, O>,
    absent: impl Fn(&O) -> Absent,
    mut create: impl FnMut() -> Result<F, C>,
    raced: impl Fn(&C) -> bool,
) -> Result<F, Result<O, C>> {
    let start = Instant::now();
    loop {
        let e = match open() {
            Ok(f) => return Ok(f),
            Err(e) => e,
        };
        let in_time = start.elapsed() < OPEN_OR_CREATE_TIMEOUT;
        match absent(&e) {
            Absent::Fail => return Err(Ok(e)),
            Absent::Wait if !in_time => return Err(Ok(e)),
            Absent::Wait => {}
            Absent::Create => match create() {
                Ok(f) => return Ok(f),
                Err(c) if raced(&c) && in_time => {}
                Err(c) => return Err(Err(c)),
            },
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn pubsub_absent(e: &PublishSubscribeOpenError) -> Absent {
    match e {
        PublishSubscribeOpenError::DoesNotExist => Absent::Create,
        PublishSubscribeOpenError::HangsInCreation
        | PublishSubscribeOpenError::IsMarkedForDestruction => Absent::Wait,
        _ => Absent::Fail,
    }
}

fn pubsub_raced(e: &PublishSubscribeCreateError) -> bool {
    matches!(
        e,
        PublishSubscribeCreateError::AlreadyExists
            | PublishSubscribeCreateError::IsBeingCreatedByAnotherInstance
    )
}

fn event_absent(e: &EventOpenError) -> Absent {
    match e {
        EventOpenError::DoesNotExist => Absent::Create,
        EventOpenError::HangsInCreation | EventOpenError::IsMarkedForDestruction => Absent::Wait,
        _ => Absent::Fail,
    }
}

fn event_raced(e: &EventCreateError) -> bool {
    matches!(
        e,
        EventCreateError::AlreadyExists | EventCreateError::IsBeingCreatedByAnotherInstance
    )
}

struct Opened<F> {
    factory: F,
    name: String,
}

macro_rules! open_pubsub {
    ($node:expr, $run_id:expr, $channel:expr, $payload:ty, $header:ty, $version:expr, |$b:ident| $cfg:expr) => {{
        let (service, name) = service_name($run_id, $channel)?;
        let config = $node.config().clone();
        check_version::<S>(
            &name,
            &service,
            MessagingPattern::PublishSubscribe,
            &config,
            $version,
        )?;
        let builder = || {
            $node
                .service_builder(&name)
                .publish_subscribe::<$payload>()
                .user_header::<$header>()
                .payload_alignment(Alignment::new(PAYLOAD_ALIGNMENT).expect("power of two"))
        };
        let factory = open_then_create(
            || builder().open_with_attributes(&version_verifier_for($version)),
            pubsub_absent,
            || {
                let $b = builder();
                $cfg.create_with_attributes(&version_specifier_for($version))
            },
            pubsub_raced,
        )
        .map_err(|e| {
            open_error::<S>(
                e,
                &name,
                &service,
                MessagingPattern::PublishSubscribe,
                &config,
                $version,
            )
        })?;
        Opened {
            factory,
            name: service,
        }
    }};
}

type PubSub<S, P, H> = iceoryx2::service::port_factory::publish_subscribe::PortFactory<S, P, H>;
type EventFactory<S> = iceoryx2::service::port_factory::event::PortFactory<S>;
type ActorFactories<S> = (
    PubSub<S, [u8], TransitionHeader>,
    PubSub<S, [u8], ParamsHeader>,
    EventFactory<S>,
);
type ReplayFactories<S> = (
    PubSub<S, [u8], TransitionHeader>,
    PubSub<S, [PriorityEntry], PriorityHeader>,
    PubSub<S, [u8], BatchHeader>,
    PubSub<S, ReplayStats, ()>,
    EventFactory<S>,
    EventFactory<S>,
);
type LearnerFactories<S> = (
    PubSub<S, [u8], BatchHeader>,
    PubSub<S, [PriorityEntry], PriorityHeader>,
    PubSub<S, [u8], ParamsHeader>,
    PubSub<S, ReplayStats, ()>,
    EventFactory<S>,
    EventFactory<S>,
);

fn open_transitions<S: Service>(
    node: &Node<S>,
    run_id: &RunId,
    version: u32,
) -> Result<Opened<PubSub<S, [u8], TransitionHeader>>, TransportError> {
    Ok(open_pubsub!(
        node,
        run_id,
        Channel::ActorToReplay,
        [u8],
        TransitionHeader,
        version,
        |b| b
            .max_publishers(actor_ports())
            .max_subscribers(2)
            .max_nodes(run_nodes())
            .subscriber_max_buffer_size(TRANSITION_QUEUE)
            .subscriber_max_borrowed_samples(MAX_BORROWED_TRANSITIONS)
            .history_size(0)
            .enable_safe_overflow(false)
    ))
}

fn open_batches<S: Service>(
    node: &Node<S>,
    run_id: &RunId,
) -> Result<Opened<PubSub<S, [u8], BatchHeader>>, TransportError> {
    Ok(open_pubsub!(
        node,
        run_id,
        Channel::ReplayToLearner,
        [u8],
        BatchHeader,
        PROTOCOL_VERSION,
        |b| b
            .max_publishers(2)
            .max_subscribers(2)
            .max_nodes(EXTRA_NODES)
            .subscriber_max_buffer_size(MAX_BATCH_CREDITS)
            .subscriber_max_borrowed_samples(1)
            .history_size(0)
            .enable_safe_overflow(false)
    ))
}

fn open_priorities<S: Service>(
    node: &Node<S>,
    run_id: &RunId,
) -> Result<Opened<PubSub<S, [PriorityEntry], PriorityHeader>>, TransportError> {
    Ok(open_pubsub!(
        node,
        run_id,
        Channel::LearnerToReplay,
        [PriorityEntry],
        PriorityHeader,
        PROTOCOL_VERSION,
        |b| b
            .max_publishers(2)
            .max_subscribers(2)
            .max_nodes(EXTRA_NODES)
            .subscriber_max_buffer_size(16)
            .subscriber_max_borrowed_samples(1)
            .history_size(0)
            .enable_safe_overflow(false)
    ))
}

fn open_params<S: Service>(
    node: &Node<S>,
    run_id: &RunId,
) -> Result<Opened<PubSub<S, [u8], ParamsHeader>>, TransportError> {
    Ok(open_pubsub!(
        node,
        run_id,
        Channel::LearnerToActor,
        [u8],
        ParamsHeader,
        PROTOCOL_VERSION,
        |b| b
            .max_publishers(2)
            .max_subscribers(actor_ports())
            .max_nodes(run_nodes())
            .subscriber_max_buffer_size(1)
            .subscriber_max_borrowed_samples(1)
            .history_size(1)
            .enable_safe_overflow(true)
    ))
}

fn open_stats<S: Service>(
    node: &Node<S>,
    run_id: &RunId,
) -> Result<Opened<PubSub<S, ReplayStats, ()>>, TransportError> {
    Ok(open_pubsub!(
        node,
        run_id,
        Channel::ReplayStats,
        ReplayStats,
        (),
        PROTOCOL_VERSION,
        |b| b
            .max_publishers(2)
            .max_subscribers(16)
            .max_nodes(run_nodes())
            .subscriber_max_buffer_size(1)
            .subscriber_max_borrowed_samples(1)
            .history_size(1)
            .enable_safe_overflow(true)
    ))
}

fn open_event<S: Service>(
    node: &Node<S>,
    run_id: &RunId,
    channel: Channel,
) -> Result<Opened<EventFactory<S>>, TransportError> {
    let (service, name) = service_name(run_id, channel)?;
    let config = node.config().clone();
    check_version::<S>(
        &name,
        &service,
        MessagingPattern::Event,
        &config,
        PROTOCOL_VERSION,
    )?;
    let factory = open_then_create(
        || {
            node.service_builder(&name)
                .event()
                .open_with_attributes(&version_verifier_for(PROTOCOL_VERSION))
        },
        event_absent,
        || {
            node.service_builder(&name)
                .event()
                .max_notifiers(actor_ports())
                .max_listeners(2)
                .max_nodes(run_nodes())
                .create_with_attributes(&version_specifier_for(PROTOCOL_VERSION))
        },
        event_raced,
    )
    .map_err(|e| {
        open_error::<S>(
            e,
            &name,
            &service,
            MessagingPattern::Event,
            &config,
            PROTOCOL_VERSION,
        )
    })?;
    Ok(Opened {
        factory,
        name: service,
    })
}

fn port_err(
    service: &str,
    port: &'static str,
    e: impl std::error::Error + Send + Sync + 'static,
) -> TransportError {
    TransportError::CreatePort {
        service: service.to_owned(),
        port,
        source: e.into(),
    }
}

/// The subscriber of the transitions of a host's actors (the replay
/// server's, or an actor host's bridge's).
fn transitions_subscriber<S: Service>(
    t: &Opened<PubSub<S, [u8], TransitionHeader>>,
) -> Result<Subscriber<S, [u8], TransitionHeader>, TransportError> {
    t.factory
        .subscriber_builder()
        .buffer_size(TRANSITION_QUEUE)
        .create()
        .map_err(|e| port_err(&t.name, "subscriber", e))
}

/// The next transition, if one is queued by an actor of which
/// `transitions` holds fewer than [`MAX_BORROWED_TRANSITIONS`] samples.
fn receive_transition<S: Service>(
    transitions: &Subscriber<S, [u8], TransitionHeader>,
    service: &str,
) -> Result<Option<TransitionSample<S>>, TransportError> {
    match transitions.receive() {
        Ok(o) => Ok(o.map(|sample| TransitionSample { sample })),
        // Every actor with data queued is at the borrow limit: nothing
        // more to take until the held samples are released.
        Err(iceoryx2::port::ReceiveError::ExceedsMaxBorrows) => Ok(None),
        Err(e) => Err(TransportError::Receive {
            service: service.to_owned(),
            source: e.into(),
        }),
    }
}

/// The publisher of parameter blobs of about `param_bytes` (larger ones
/// grow the segment): the learner's, or an actor host's bridge's.
fn params_publisher<S: Service>(
    p: &Opened<PubSub<S, [u8], ParamsHeader>>,
    param_bytes: usize,
) -> Result<Publisher<S, [u8], ParamsHeader>, TransportError> {
    p.factory
        .publisher_builder()
        .initial_max_slice_len(param_bytes.max(1))
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .max_loaned_samples(1)
        // Only the newest blob matters: the queues overwrite, actors copy
        // the blob out and release it, so a handful of samples suffices
        // instead of one per subscriber (see DESIGN.md pitfalls).
        .override_sample_preallocation(|_| 6)
        .create()
        .map_err(|e| port_err(&p.name, "publisher", e))
}

/// A subscriber of parameter blobs that keeps only the newest.
fn params_subscriber<S: Service>(
    p: &Opened<PubSub<S, [u8], ParamsHeader>>,
) -> Result<Subscriber<S, [u8], ParamsHeader>, TransportError> {
    p.factory
        .subscriber_builder()
        .buffer_size(1)
        .create()
        .map_err(|e| port_err(&p.name, "subscriber", e))
}

fn notifier<S: Service>(e: &Opened<EventFactory<S>>) -> Result<Notifier<S>, TransportError> {
    e.factory
        .notifier_builder()
        .create()
        .map_err(|err| port_err(&e.name, "notifier", err))
}

fn listener<S: Service>(e: &Opened<EventFactory<S>>) -> Result<Listener<S>, TransportError> {
    e.factory
        .listener_builder()
        .create()
        .map_err(|err| port_err(&e.name, "listener", err))
}

/// Casts a loaned byte slice to initialised bytes.
fn shm_bytes(slice: &mut [MaybeUninit<u8>]) -> &mut [u8] {
    // SAFETY: the slice lies in an iceoryx2 data segment, a POSIX shared
    // memory object that the kernel zero-fills when it is created and that is
    // only ever written with `u8` values afterwards; every byte is therefore
    // initialised, and `u8` has no invalid bit patterns. `MaybeUninit<u8>` has
    // the layout of `u8`.
    unsafe { &mut *(slice as *mut [MaybeUninit<u8>] as *mut [u8]) }
}

/// Waits up to `timeout` for notifications on `listener`; a zero timeout
/// only takes what is pending (iceoryx2's `timed_wait` with a zero
/// timeout blocks on its socket-pair events: a receive timeout of 0 is
/// "none" there).
fn wait_on<S: Service>(
    listener: &Listener<S>,
    timeout: Duration,
    service: &str,
) -> Result<u64, TransportError> {
    let waited = if timeout.is_zero() {
        listener.try_wait(|_| {})
    } else {
        listener.timed_wait(|_| {}, timeout)
    };
    match waited {
        Ok(n) => Ok(n),
        Err(iceoryx2::port::listener::ListenerWaitError::InterruptSignal) => Ok(0),
        Err(e) => Err(TransportError::Wait {
            service: service.to_owned(),
            source: e.into(),
        }),
    }
}

/// Termination state latched from iceoryx2's signal handler (SIGINT/SIGTERM).
#[derive(Debug, Default)]
struct Termination(std::cell::Cell<bool>);

impl Termination {
    fn requested<S: Service>(&self, node: &Node<S>) -> bool {
        if !self.0.get() && node.wait(Duration::ZERO).is_err() {
            self.0.set(true);
        }
        self.0.get()
    }
}

// ---------------------------------------------------------------- actor

/// What happened to a published transition.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Delivery {
    /// Handed to the replay server.
    Delivered,
    /// No replay server was connected.
    NoReceiver,
    /// The replay server's queue stayed full past the insert timeout.
    Backpressure,
}

/// Counters of an [`ActorLink`]:
/// `published = delivered + dropped_no_receiver + dropped_backpressure`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct ActorLinkCounters {
    pub published: u64,
    pub delivered: u64,
    pub dropped_no_receiver: u64,
    pub dropped_backpressure: u64,
    pub params_received: u64,
}

/// A transition loaned in shared memory: fill the header fields and render
/// the frame into [`TransitionLoan::frame_mut`], then [`ActorLink::publish`].
pub struct TransitionLoan<S: Service> {
    sample: SampleMutUninit<S, [MaybeUninit<u8>], TransitionHeader>,
}

impl<S: Service> TransitionLoan<S> {
    /// The header (starts as [`TransitionHeader::default`] with the frame
    /// geometry of the link; `actor_id`, `incarnation`, `sequence` and
    /// `protocol_version` are set by the link when publishing).
    pub fn header_mut(&mut self) -> &mut TransitionHeader {
        self.sample.user_header_mut()
    }
    /// The payload in shared memory: the frame bytes (`width * height *
    /// channels`), then the conditioning vector's (`4 * condition_len`) when
    /// the link has one. Write every byte: the memory holds an older one.
    pub fn frame_mut(&mut self) -> &mut [u8] {
        shm_bytes(self.sample.payload_mut())
    }
}

/// A parameter blob received from the learner.
pub struct ParamsSample<S: Service> {
    sample: Sample<S, [u8], ParamsHeader>,
}

impl<S: Service> ParamsSample<S> {
    pub fn header(&self) -> &ParamsHeader {
        self.sample.user_header()
    }
    /// The blob (8-byte aligned).
    pub fn blob(&self) -> &[u8] {
        let p = self.sample.payload();
        &p[..(self.header().blob_len as usize).min(p.len())]
    }
}

/// The actor's side: publishes transitions, receives parameters.
///
/// A new link's first [`TRANSITION_QUEUE`] transitions wait in its queue
/// until the replay server connects to it; transitions that find that queue
/// full before the connection count as [`Delivery::NoReceiver`]. To make
/// that practically impossible, `open` wakes a running replay server and
/// gives it 50 ms to connect. With no replay server open yet, every
/// transition counts as [`Delivery::NoReceiver`], so an actor that may
/// start first calls [`ActorLink::wait_for_replay_server`] before it
/// publishes.
pub struct ActorLink<S: Service> {
    transitions: Publisher<S, [u8], TransitionHeader>,
    replay_wake: Notifier<S>,
    params: Subscriber<S, [u8], ParamsHeader>,
    transitions_service: String,
    params_service: String,
    actor_id: u32,
    incarnation: u64,
    next_sequence: u64,
    frame: (u32, u32, u32),
    /// f32 values of conditioning after each frame.
    condition_len: u32,
    /// Bytes of a transition's payload: the frame, then the conditioning.
    payload_len: usize,
    counters: ActorLinkCounters,
    gave_up: Arc<AtomicU64>,
    termination: Termination,
    factories: ActorFactories<S>,
    node: Node<S>,
}

impl<S: Service> ActorLink<S> {
    /// Opens the actor's side for observations of `(width, height,
    /// channels)` bytes (`Config::observation_geometry`: an RGB frame is
    /// `(S, S, 3)`, a state vector `(bytes, 1, 1)`). A send waits up to
    /// `insert_timeout` while the replay server's queue for this actor is
    /// full (the replay rate limiter throttles actors this way), then drops
    /// the transition ([`Delivery::Backpressure`]).
    pub fn open(
        run_id: &RunId,
        actor_id: u32,
        geometry: (u32, u32, u32),
        insert_timeout: Duration,
    ) -> Result<Self, TransportError> {
        Self::open_with_version(run_id, actor_id, geometry, insert_timeout, PROTOCOL_VERSION)
    }

    /// As [`ActorLink::open`], claiming another protocol version (for tests
    /// of the version check).
    #[doc(hidden)]
    pub fn open_with_version(
        run_id: &RunId,
        actor_id: u32,
        geometry: (u32, u32, u32),
        insert_timeout: Duration,
        version: u32,
    ) -> Result<Self, TransportError> {
        Self::open_with(run_id, actor_id, geometry, 0, insert_timeout, version, None)
    }

    /// As [`ActorLink::open`] for transitions that carry `condition_len`
    /// f32 of conditioning after the frame (`Config::condition_len`), with
    /// a fixed `incarnation` when given (see [`ActorLink::open_with_incarnation`]).
    pub fn open_conditioned(
        run_id: &RunId,
        actor_id: u32,
        geometry: (u32, u32, u32),
        condition_len: u32,
        insert_timeout: Duration,
        incarnation: Option<u64>,
    ) -> Result<Self, TransportError> {
        Self::open_with(
            run_id,
            actor_id,
            geometry,
            condition_len,
            insert_timeout,
            PROTOCOL_VERSION,
            incarnation,
        )
    }

    /// As [`ActorLink::open`] with a fixed `incarnation` instead of one
    /// drawn from the process id and the clock: the lockstep mode, whose
    /// actor's random stream (which mixes in the incarnation) must be the
    /// same in every run of a seed.
    pub fn open_with_incarnation(
        run_id: &RunId,
        actor_id: u32,
        geometry: (u32, u32, u32),
        insert_timeout: Duration,
        incarnation: u64,
    ) -> Result<Self, TransportError> {
        Self::open_with(
            run_id,
            actor_id,
            geometry,
            0,
            insert_timeout,
            PROTOCOL_VERSION,
            Some(incarnation),
        )
    }

    fn open_with(
        run_id: &RunId,
        actor_id: u32,
        geometry: (u32, u32, u32),
        condition_len: u32,
        insert_timeout: Duration,
        version: u32,
        incarnation: Option<u64>,
    ) -> Result<Self, TransportError> {
        let node = open_node::<S>(run_id, &format!("actor-{actor_id}"))?;
        let t = open_transitions(&node, run_id, version)?;
        let p = open_params(&node, run_id)?;
        let w = open_event(&node, run_id, Channel::ReplayWake)?;
        let payload_bytes =
            (geometry.0 * geometry.1 * geometry.2) as usize + 4 * condition_len as usize;
        let gave_up = Arc::new(AtomicU64::new(0));
        let transitions = transition_publisher(
            &t.factory,
            &t.name,
            payload_bytes,
            AllocationStrategy::Static,
            insert_timeout,
            &gave_up,
        )?;
        let params = params_subscriber(&p)?;
        let replay_wake = notifier(&w)?;
        let incarnation = incarnation.unwrap_or_else(|| {
            let nanos = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_nanos() as u64)
                .unwrap_or(0);
            (u64::from(std::process::id()) << 32) ^ nanos ^ u64::from(actor_id)
        });
        if t.factory.dynamic_config().number_of_subscribers() > 0 {
            // A replay server is up: wake it so that it connects to this new
            // publisher before the first transitions could overflow the queue.
            let _ = replay_wake.notify();
            std::thread::sleep(CONNECT_GRACE);
        }
        Ok(Self {
            transitions,
            replay_wake,
            params,
            transitions_service: t.name,
            params_service: p.name,
            actor_id,
            incarnation,
            next_sequence: 0,
            frame: geometry,
            condition_len,
            payload_len: payload_bytes,
            counters: ActorLinkCounters::default(),
            gave_up,
            termination: Termination::default(),
            factories: (t.factory, p.factory, w.factory),
            node,
        })
    }

    /// Loans a transition in shared memory.
    pub fn loan(&mut self) -> Result<TransitionLoan<S>, TransportError> {
        let len = self.payload_len;
        let mut sample =
            self.transitions
                .loan_slice_uninit(len)
                .map_err(|e| TransportError::Loan {
                    service: self.transitions_service.clone(),
                    len,
                    source: e.into(),
                })?;
        let h = sample.user_header_mut();
        *h = TransitionHeader {
            frame_width: self.frame.0,
            frame_height: self.frame.1,
            frame_channels: self.frame.2,
            condition_len: self.condition_len,
            ..TransitionHeader::default()
        };
        Ok(TransitionLoan { sample })
    }

    /// Stamps the header (actor id, incarnation, sequence, version), sends
    /// it and wakes the replay server.
    pub fn publish(&mut self, mut loan: TransitionLoan<S>) -> Result<Delivery, TransportError> {
        let h = loan.sample.user_header_mut();
        h.protocol_version = PROTOCOL_VERSION;
        h.actor_id = self.actor_id;
        h.incarnation = self.incarnation;
        h.sequence = self.next_sequence;
        self.next_sequence += 1;
        self.counters.published += 1;
        // SAFETY: every byte of the payload is initialised (see `shm_bytes`).
        let sample = unsafe { loan.sample.assume_init() };
        let delivery = send_transition(
            sample,
            &self.gave_up,
            &self.replay_wake,
            &self.transitions_service,
        )?;
        match delivery {
            Delivery::Delivered => self.counters.delivered += 1,
            Delivery::NoReceiver => self.counters.dropped_no_receiver += 1,
            Delivery::Backpressure => self.counters.dropped_backpressure += 1,
        }
        Ok(delivery)
    }

    /// Waits up to `timeout` for the run's replay server to open its side
    /// of the transitions, then wakes it and gives it the same grace to
    /// connect as [`ActorLink::open`] gives one already up. Returns whether
    /// one is there: `false` after `timeout`, or once the process was asked
    /// to stop. Transitions published before a replay server opens are
    /// lost (counted as [`Delivery::NoReceiver`]); a resumed run's replay
    /// server restores its table before it opens, so an actor started
    /// beside it waits here first.
    pub fn wait_for_replay_server(&self, timeout: Duration) -> Result<bool, TransportError> {
        let present = || self.factories.0.dynamic_config().number_of_subscribers() > 0;
        if present() {
            return Ok(true);
        }
        let deadline = Instant::now() + timeout;
        while !present() {
            if Instant::now() >= deadline || self.termination_requested() {
                return Ok(false);
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        // This side of the connection now, the server's on its wake-up.
        self.transitions
            .update_connections()
            .map_err(|e| TransportError::Send {
                service: self.transitions_service.clone(),
                source: e.into(),
            })?;
        let _ = self.replay_wake.notify();
        std::thread::sleep(CONNECT_GRACE);
        Ok(true)
    }

    /// The newest parameters published since the last call, if any (older
    /// ones are skipped).
    pub fn latest_params(&mut self) -> Result<Option<ParamsSample<S>>, TransportError> {
        newest_params(
            &self.params,
            &self.params_service,
            &mut self.counters.params_received,
        )
    }

    pub fn counters(&self) -> ActorLinkCounters {
        self.counters
    }
    pub fn incarnation(&self) -> u64 {
        self.incarnation
    }
    /// `true` once SIGINT or SIGTERM arrived (iceoryx2's handler).
    pub fn termination_requested(&self) -> bool {
        self.termination.requested(&self.node)
    }
}

/// The publisher of one actor's transitions: a send waits up to
/// `insert_timeout` while the replay server's queue for it is full, then
/// drops the transition, counted in `gave_up`.
fn transition_publisher<S: Service>(
    factory: &PubSub<S, [u8], TransitionHeader>,
    service: &str,
    payload_bytes: usize,
    allocation: AllocationStrategy,
    insert_timeout: Duration,
    gave_up: &Arc<AtomicU64>,
) -> Result<Publisher<S, [u8], TransitionHeader>, TransportError> {
    let gave_up_in_handler = gave_up.clone();
    factory
        .publisher_builder()
        .initial_max_slice_len(payload_bytes)
        .allocation_strategy(allocation)
        .max_loaned_samples(2)
        .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
        .set_backpressure_handler(move |info: &BackpressureInfo| {
            // iceoryx2 waits adaptively between retries (spin, yield, sleep).
            if info.elapsed_time >= insert_timeout {
                gave_up_in_handler.fetch_add(1, Ordering::Relaxed);
                BackpressureAction::DiscardDataAndFail
            } else {
                BackpressureAction::Retry
            }
        })
        .create()
        .map_err(|e| port_err(service, "publisher", e))
}

/// Sends a transition of a [`transition_publisher`] and wakes the replay
/// server when it was delivered.
fn send_transition<S: Service>(
    sample: iceoryx2::sample_mut::SampleMut<S, [u8], TransitionHeader>,
    gave_up: &AtomicU64,
    replay_wake: &Notifier<S>,
    service: &str,
) -> Result<Delivery, TransportError> {
    let gave_up_before = gave_up.load(Ordering::Relaxed);
    let delivery = match sample.send() {
        // iceoryx2 reports a receiver whose queue stayed full as "0
        // receivers"; the handler's counter tells the two cases apart.
        Ok(0) if gave_up.load(Ordering::Relaxed) != gave_up_before => Delivery::Backpressure,
        Ok(0) => Delivery::NoReceiver,
        Ok(_) => Delivery::Delivered,
        Err(iceoryx2::port::SendError::UnableToDeliver) => Delivery::Backpressure,
        Err(e) => {
            return Err(TransportError::Send {
                service: service.to_owned(),
                source: e.into(),
            });
        }
    };
    if delivery == Delivery::Delivered {
        // A missed wake-up only delays the replay server by its poll
        // interval, so a failed notify is not an error.
        let _ = replay_wake.notify();
    }
    Ok(delivery)
}

/// The newest parameter blob queued on `params` since the last call, if
/// any (older ones are skipped); counts every blob taken in `received`.
fn newest_params<S: Service>(
    params: &Subscriber<S, [u8], ParamsHeader>,
    service: &str,
    received: &mut u64,
) -> Result<Option<ParamsSample<S>>, TransportError> {
    let receive_err = |e: IoxError| TransportError::Receive {
        service: service.to_owned(),
        source: e,
    };
    let mut newest = None;
    loop {
        // A subscriber may borrow one sample of this service: the one held
        // is released before the next is taken (a blob published between
        // two receives would otherwise fail the second with
        // ExceedsMaxBorrows).
        if newest.is_some() {
            if !params.has_samples().map_err(|e| receive_err(e.into()))? {
                return Ok(newest);
            }
            newest = None;
        }
        match params.receive().map_err(|e| receive_err(e.into()))? {
            Some(sample) => {
                *received += 1;
                newest = Some(ParamsSample { sample });
            }
            None => return Ok(newest),
        }
    }
}

// ---------------------------------------------------------------- replay

/// A transition received by the replay server.
pub struct TransitionSample<S: Service> {
    sample: Sample<S, [u8], TransitionHeader>,
}

impl<S: Service> TransitionSample<S> {
    pub fn header(&self) -> &TransitionHeader {
        self.sample.user_header()
    }
    pub fn frame(&self) -> &[u8] {
        self.sample.payload()
    }
}

/// Priority updates received by the replay server.
pub struct PrioritySample<S: Service> {
    sample: Sample<S, [PriorityEntry], PriorityHeader>,
}

impl<S: Service> PrioritySample<S> {
    pub fn header(&self) -> &PriorityHeader {
        self.sample.user_header()
    }
    pub fn entries(&self) -> &[PriorityEntry] {
        self.sample.payload()
    }
}

/// A batch loaned in shared memory by the replay server.
pub struct BatchLoan<S: Service> {
    sample: SampleMutUninit<S, [MaybeUninit<u8>], BatchHeader>,
}

impl<S: Service> BatchLoan<S> {
    pub fn header(&self) -> &BatchHeader {
        self.sample.user_header()
    }
    pub fn header_mut(&mut self) -> &mut BatchHeader {
        self.sample.user_header_mut()
    }
    /// The payload (8-byte aligned, `header.payload_bytes` long).
    pub fn bytes_mut(&mut self) -> &mut [u8] {
        shm_bytes(self.sample.payload_mut())
    }
}

/// The replay server's side.
pub struct ReplayLink<S: Service> {
    transitions: Subscriber<S, [u8], TransitionHeader>,
    priorities: Subscriber<S, [PriorityEntry], PriorityHeader>,
    batches: Publisher<S, [u8], BatchHeader>,
    stats: Publisher<S, ReplayStats, ()>,
    learner_wake: Notifier<S>,
    wake: Listener<S>,
    transitions_service: String,
    priorities_service: String,
    batches_service: String,
    stats_service: String,
    wake_service: String,
    termination: Termination,
    _factories: ReplayFactories<S>,
    node: Node<S>,
}

impl<S: Service> ReplayLink<S> {
    /// Opens the replay server's side; batches up to `max_batch_bytes`.
    pub fn open(run_id: &RunId, max_batch_bytes: usize) -> Result<Self, TransportError> {
        let node = open_node::<S>(run_id, "replay")?;
        let t = open_transitions(&node, run_id, PROTOCOL_VERSION)?;
        let p = open_priorities(&node, run_id)?;
        let b = open_batches(&node, run_id)?;
        let s = open_stats(&node, run_id)?;
        let rw = open_event(&node, run_id, Channel::ReplayWake)?;
        let lw = open_event(&node, run_id, Channel::LearnerWake)?;
        let transitions = transitions_subscriber(&t)?;
        let priorities = p
            .factory
            .subscriber_builder()
            .buffer_size(16)
            .create()
            .map_err(|e| port_err(&p.name, "subscriber", e))?;
        let batches = b
            .factory
            .publisher_builder()
            .initial_max_slice_len(max_batch_bytes.max(1))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(1)
            .backpressure_strategy(BackpressureStrategy::DiscardData)
            // Credits bound the batches in flight to MAX_BATCH_CREDITS, so
            // the worst case of the default preallocation is never reached.
            .override_sample_preallocation(|_| MAX_BATCH_CREDITS + 2)
            .create()
            .map_err(|e| port_err(&b.name, "publisher", e))?;
        let stats = s
            .factory
            .publisher_builder()
            .create()
            .map_err(|e| port_err(&s.name, "publisher", e))?;
        let wake = listener(&rw)?;
        let learner_wake = notifier(&lw)?;
        Ok(Self {
            transitions,
            priorities,
            batches,
            stats,
            learner_wake,
            wake,
            transitions_service: t.name,
            priorities_service: p.name,
            batches_service: b.name,
            stats_service: s.name,
            wake_service: rw.name,
            termination: Termination::default(),
            _factories: (
                t.factory, p.factory, b.factory, s.factory, rw.factory, lw.factory,
            ),
            node,
        })
    }

    /// The next transition, if one is queued by an actor of which this
    /// side holds fewer than [`MAX_BORROWED_TRANSITIONS`] samples.
    pub fn recv_transition(&self) -> Result<Option<TransitionSample<S>>, TransportError> {
        receive_transition(&self.transitions, &self.transitions_service)
    }

    /// Connects to newly started actors without taking their data: while
    /// the rate limiter blocks inserts, a new actor is only throttled (its
    /// send waits) once the server has connected to it; before that, a full
    /// queue counts as "no receiver" on the actor's side.
    pub fn update_connections(&self) -> Result<(), TransportError> {
        self.transitions
            .update_connections()
            .map_err(|e| TransportError::Receive {
                service: self.transitions_service.clone(),
                source: e.into(),
            })
    }

    /// The next priority update, if one is queued.
    pub fn recv_priorities(&self) -> Result<Option<PrioritySample<S>>, TransportError> {
        self.priorities
            .receive()
            .map(|o| o.map(|sample| PrioritySample { sample }))
            .map_err(|e| TransportError::Receive {
                service: self.priorities_service.clone(),
                source: e.into(),
            })
    }

    /// Loans a batch of `header.layout().total_bytes` and sets its header.
    pub fn loan_batch(&self, header: BatchHeader) -> Result<BatchLoan<S>, TransportError> {
        let len = header.layout().total_bytes;
        let mut sample = self
            .batches
            .loan_slice_uninit(len)
            .map_err(|e| TransportError::Loan {
                service: self.batches_service.clone(),
                len,
                source: e.into(),
            })?;
        *sample.user_header_mut() = BatchHeader {
            protocol_version: PROTOCOL_VERSION,
            payload_bytes: len as u64,
            ..header
        };
        Ok(BatchLoan { sample })
    }

    /// Sends a filled batch and wakes the learner; returns the number of
    /// learners that received it (0: none connected).
    pub fn send_batch(&self, loan: BatchLoan<S>) -> Result<usize, TransportError> {
        // SAFETY: every byte of the payload is initialised (see `shm_bytes`).
        let sample = unsafe { loan.sample.assume_init() };
        let n = sample.send().map_err(|e| TransportError::Send {
            service: self.batches_service.clone(),
            source: e.into(),
        })?;
        let _ = self.learner_wake.notify();
        Ok(n)
    }

    /// Publishes the counters (newest only is kept).
    pub fn publish_stats(&self, stats: &ReplayStats) -> Result<(), TransportError> {
        self.stats
            .send_copy(*stats)
            .map(|_| ())
            .map_err(|e| TransportError::Send {
                service: self.stats_service.clone(),
                source: e.into(),
            })
    }

    /// Blocks until an actor or the learner notifies, or `timeout` passes.
    /// Returns the number of notifications.
    /// A signal interrupting the wait is not an error (poll
    /// [`ReplayLink::termination_requested`]).
    pub fn wait(&self, timeout: Duration) -> Result<u64, TransportError> {
        wait_on(&self.wake, timeout, &self.wake_service)
    }

    /// The listener the server blocks on (to attach to a WaitSet).
    pub fn listener(&self) -> &Listener<S> {
        &self.wake
    }

    /// Frees the slots of dead (killed) processes in every service.
    pub fn cleanup_dead_nodes(&self) -> u64 {
        self.node.try_cleanup_dead_nodes().cleanups
    }

    /// `true` once SIGINT or SIGTERM arrived.
    pub fn termination_requested(&self) -> bool {
        self.termination.requested(&self.node)
    }
}

// ---------------------------------------------------------------- learner

/// A batch received by the learner.
pub struct BatchSample<S: Service> {
    sample: Sample<S, [u8], BatchHeader>,
}

impl<S: Service> BatchSample<S> {
    pub fn header(&self) -> &BatchHeader {
        self.sample.user_header()
    }
    /// Typed view of the payload.
    pub fn view(&self) -> Result<BatchView<'_>, BatchError> {
        BatchView::new(self.sample.user_header(), self.sample.payload())
    }
}

/// A parameter blob loaned in shared memory by the learner.
pub struct ParamsLoan<S: Service> {
    sample: SampleMutUninit<S, [MaybeUninit<u8>], ParamsHeader>,
}

impl<S: Service> ParamsLoan<S> {
    /// The blob bytes (8-byte aligned); write all of them.
    pub fn blob_mut(&mut self) -> &mut [u8] {
        shm_bytes(self.sample.payload_mut())
    }
}

/// The learner's side: receives batches, sends priorities and credits,
/// publishes parameters, reads the replay counters.
pub struct LearnerLink<S: Service> {
    batches: Subscriber<S, [u8], BatchHeader>,
    priorities: Publisher<S, [PriorityEntry], PriorityHeader>,
    params: Publisher<S, [u8], ParamsHeader>,
    stats: Subscriber<S, ReplayStats, ()>,
    replay_wake: Notifier<S>,
    wake: Listener<S>,
    batches_service: String,
    priorities_service: String,
    params_service: String,
    stats_service: String,
    termination: Termination,
    incarnation: u64,
    _factories: LearnerFactories<S>,
    node: Node<S>,
}

impl<S: Service> LearnerLink<S> {
    /// This learner process's incarnation (stamped on every parameter blob).
    pub fn incarnation(&self) -> u64 {
        self.incarnation
    }

    /// Opens the learner's side: priority updates of up to
    /// `max_batch_size` entries, parameter blobs of about `param_bytes`
    /// (larger ones grow the segment).
    pub fn open(
        run_id: &RunId,
        max_batch_size: usize,
        param_bytes: usize,
    ) -> Result<Self, TransportError> {
        let node = open_node::<S>(run_id, "learner")?;
        let b = open_batches(&node, run_id)?;
        let p = open_priorities(&node, run_id)?;
        let a = open_params(&node, run_id)?;
        let s = open_stats(&node, run_id)?;
        let rw = open_event(&node, run_id, Channel::ReplayWake)?;
        let lw = open_event(&node, run_id, Channel::LearnerWake)?;
        let batches = b
            .factory
            .subscriber_builder()
            .buffer_size(MAX_BATCH_CREDITS)
            .create()
            .map_err(|e| port_err(&b.name, "subscriber", e))?;
        let priorities = p
            .factory
            .publisher_builder()
            .initial_max_slice_len(max_batch_size.max(1))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .set_backpressure_handler(|info: &BackpressureInfo| {
                if info.elapsed_time >= Duration::from_secs(5) {
                    BackpressureAction::DiscardDataAndFail
                } else {
                    BackpressureAction::Retry
                }
            })
            .create()
            .map_err(|e| port_err(&p.name, "publisher", e))?;
        let params = params_publisher(&a, param_bytes)?;
        let stats = s
            .factory
            .subscriber_builder()
            .buffer_size(1)
            .create()
            .map_err(|e| port_err(&s.name, "subscriber", e))?;
        let replay_wake = notifier(&rw)?;
        let wake = listener(&lw)?;
        Ok(Self {
            batches,
            priorities,
            params,
            stats,
            replay_wake,
            wake,
            batches_service: b.name,
            priorities_service: p.name,
            params_service: a.name,
            stats_service: s.name,
            termination: Termination::default(),
            incarnation: {
                let nanos = std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .map(|d| d.as_nanos() as u64)
                    .unwrap_or(0);
                // Never 0: 0 is "no learner seen yet" on the actor's side.
                ((u64::from(std::process::id()) << 32) ^ nanos) | 1
            },
            _factories: (
                b.factory, p.factory, a.factory, s.factory, rw.factory, lw.factory,
            ),
            node,
        })
    }

    /// Asks the replay server for `credits` more batches (send
    /// [`MAX_BATCH_CREDITS`] at start; afterwards each
    /// [`LearnerLink::send_priorities`] grants one).
    pub fn request_batches(&self, credits: u32, learner_step: u64) -> Result<(), TransportError> {
        self.send_priorities(u64::MAX, &[], credits, learner_step)
    }

    /// The next batch; waits up to `timeout` for one.
    pub fn recv_batch(&self, timeout: Duration) -> Result<Option<BatchSample<S>>, TransportError> {
        let receive = || {
            self.batches
                .receive()
                .map(|o| o.map(|sample| BatchSample { sample }))
                .map_err(|e| TransportError::Receive {
                    service: self.batches_service.clone(),
                    source: e.into(),
                })
        };
        if let Some(b) = receive()? {
            return Ok(Some(b));
        }
        wait_on(&self.wake, timeout, &self.batches_service)?;
        receive()
    }

    /// Sends new priorities for the items of batch `batch_seq`, granting
    /// `credits` more batches, and wakes the replay server.
    pub fn send_priorities(
        &self,
        batch_seq: u64,
        entries: &[PriorityEntry],
        credits: u32,
        learner_step: u64,
    ) -> Result<(), TransportError> {
        let mut sample = self
            .priorities
            .loan_slice_uninit(entries.len())
            .map_err(|e| TransportError::Loan {
                service: self.priorities_service.clone(),
                len: entries.len(),
                source: e.into(),
            })?;
        *sample.user_header_mut() = PriorityHeader {
            protocol_version: PROTOCOL_VERSION,
            credits,
            batch_seq,
            learner_step,
        };
        sample
            .write_from_slice(entries)
            .send()
            .map_err(|e| TransportError::Send {
                service: self.priorities_service.clone(),
                source: e.into(),
            })?;
        let _ = self.replay_wake.notify();
        Ok(())
    }

    /// Loans a parameter blob of `blob_len` bytes.
    pub fn loan_params(&self, blob_len: usize) -> Result<ParamsLoan<S>, TransportError> {
        let mut sample =
            self.params
                .loan_slice_uninit(blob_len)
                .map_err(|e| TransportError::Loan {
                    service: self.params_service.clone(),
                    len: blob_len,
                    source: e.into(),
                })?;
        *sample.user_header_mut() = ParamsHeader {
            blob_len: blob_len as u64,
            ..ParamsHeader::default()
        };
        Ok(ParamsLoan { sample })
    }

    /// Publishes a filled blob as `param_version`; returns how many actors
    /// it reached.
    pub fn publish_params(
        &self,
        mut loan: ParamsLoan<S>,
        param_version: u64,
        layout_version: u32,
        learner_step: u64,
    ) -> Result<usize, TransportError> {
        let h = loan.sample.user_header_mut();
        h.protocol_version = PROTOCOL_VERSION;
        h.param_version = param_version;
        h.layout_version = layout_version;
        h.learner_step = learner_step;
        h.learner_incarnation = self.incarnation;
        // SAFETY: every byte of the payload is initialised (see `shm_bytes`).
        let sample = unsafe { loan.sample.assume_init() };
        sample.send().map_err(|e| TransportError::Send {
            service: self.params_service.clone(),
            source: e.into(),
        })
    }

    /// Connects newly started actors and hands them the newest parameter
    /// blob (iceoryx2 delivers history when the publisher updates its
    /// connections, which it otherwise only does on the next publication).
    /// Call it every learner step or so; it is cheap.
    pub fn update_connections(&self) -> Result<(), TransportError> {
        self.params
            .update_connections()
            .map_err(|e| TransportError::Send {
                service: self.params_service.clone(),
                source: e.into(),
            })
    }

    /// The newest replay counters, if the replay server published any since
    /// the last call.
    pub fn replay_stats(&self) -> Result<Option<ReplayStats>, TransportError> {
        let mut newest = None;
        while let Some(s) = self.stats.receive().map_err(|e| TransportError::Receive {
            service: self.stats_service.clone(),
            source: e.into(),
        })? {
            newest = Some(*s.payload());
        }
        Ok(newest)
    }

    /// The listener woken when a batch arrives (to attach to a WaitSet).
    pub fn listener(&self) -> &Listener<S> {
        &self.wake
    }

    /// `true` once SIGINT or SIGTERM arrived.
    pub fn termination_requested(&self) -> bool {
        self.termination.requested(&self.node)
    }
}

/// Reads the replay server's counters (for the launcher or a monitor).
pub struct ReplayStatsReader<S: Service> {
    stats: Subscriber<S, ReplayStats, ()>,
    name: String,
    _factory: PubSub<S, ReplayStats, ()>,
    _node: Node<S>,
}

impl<S: Service> ReplayStatsReader<S> {
    pub fn open(run_id: &RunId, role: &str) -> Result<Self, TransportError> {
        let node = open_node::<S>(run_id, role)?;
        let s = open_stats(&node, run_id)?;
        let stats = s
            .factory
            .subscriber_builder()
            .buffer_size(1)
            .create()
            .map_err(|e| port_err(&s.name, "subscriber", e))?;
        Ok(Self {
            stats,
            name: s.name,
            _factory: s.factory,
            _node: node,
        })
    }

    /// The newest counters published since the last call.
    pub fn latest(&self) -> Result<Option<ReplayStats>, TransportError> {
        let mut newest = None;
        while let Some(s) = self.stats.receive().map_err(|e| TransportError::Receive {
            service: self.name.clone(),
            source: e.into(),
        })? {
            newest = Some(*s.payload());
        }
        Ok(newest)
    }
}
