//! iceoryx2 plumbing: nodes named after their role and instance, the instance's services
//! (opened with the same settings by every side), the "one simulator per instance" guard and
//! dead-node cleanup.

use std::fmt;
use std::path::Path;

use iceoryx2::node::{NodeCreationFailure, NodeListFailure, NodeState, NodeView};
use iceoryx2::port::client::RequestSendError;
use iceoryx2::port::listener::{ListenerCreateError, ListenerWaitError};
use iceoryx2::port::notifier::{Notifier, NotifierCreateError, NotifierNotifyError};
use iceoryx2::port::publisher::{Publisher, PublisherCreateError};
use iceoryx2::port::subscriber::{Subscriber, SubscriberCreateError};
use iceoryx2::port::{LoanError, ReceiveError, SendError};
use iceoryx2::prelude::*;
use iceoryx2::service::builder::event::EventOpenOrCreateError;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError;
use iceoryx2::service::builder::request_response::RequestResponseOpenOrCreateError;
use iceoryx2::service::port_factory::client::ClientCreateError;
use iceoryx2::service::port_factory::server::ServerCreateError;
use iceoryx2::service::service_name::ServiceNameError;
use shm_schemas::frames::{Channel, CommandFrame, InstanceName, ObservationFrame, ParamVerdict};

/// How long either loop waits for its peer to connect unless told otherwise, seconds.
pub const DEFAULT_CONNECT_TIMEOUT_S: f64 = 30.0;

/// The iceoryx2 service flavour Rally uses: inter-process, one thread per port.
pub type Ipc = ipc::Service;
/// A publish-subscribe service of fixed-size frames.
pub type FrameService<Frame> =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, Frame, ()>;
/// The observation publish-subscribe service.
pub type ObservationService = FrameService<ObservationFrame>;
/// The command publish-subscribe service.
pub type CommandService = FrameService<CommandFrame>;
/// An event service (observation ready, standby wake, standby answered).
pub type EventService = iceoryx2::service::port_factory::event::PortFactory<Ipc>;
/// The "observation ready" event service.
pub type ObservationReadyService = iceoryx2::service::port_factory::event::PortFactory<Ipc>;
/// The parameter-blob request-response service.
pub type ParamsService =
    iceoryx2::service::port_factory::request_response::PortFactory<Ipc, [u8], (), ParamVerdict, ()>;

/// Who a node belongs to; part of the node name, which is how the guards find their peers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// The simulator process (owner of the clock; one per instance).
    Simulator,
    /// The policy process's control thread (one per instance).
    Policy,
    /// The policy process's parameter-validation thread.
    PolicyParams,
    /// The hot-standby policy process's control thread (`policy-process serve --standby`;
    /// one per instance).
    Standby,
    /// The standby's parameter-validation thread.
    StandbyParams,
    /// A client that publishes parameter blobs.
    ParamPublisher,
    /// The ping-pong benchmark's processes.
    PingPong,
}

impl Role {
    fn label(self) -> &'static str {
        match self {
            Role::Simulator => "sim",
            Role::Policy => "policy",
            Role::PolicyParams => "policy-params",
            Role::Standby => "standby",
            Role::StandbyParams => "standby-params",
            Role::ParamPublisher => "param-publisher",
            Role::PingPong => "pingpong",
        }
    }

    /// The node name of this role on `instance`.
    pub fn node_name(self, instance: &InstanceName) -> String {
        format!("rally.{}.{}", self.label(), instance)
    }
}

/// Why iceoryx2 set-up failed. Every variant that iceoryx2 refused keeps iceoryx2's own error
/// value ([`std::error::Error::source`] returns it).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum IpcError {
    /// iceoryx2 refused the node's name.
    NodeName {
        /// The name.
        name: String,
        /// iceoryx2's error.
        source: SemanticStringError,
    },
    /// The node could not be created.
    Node {
        /// iceoryx2's error.
        source: NodeCreationFailure,
        /// What Rally found out about the likely cause (empty, or a `; ...` clause naming
        /// files of another user).
        hint: String,
    },
    /// A service could not be opened or created.
    Service {
        /// Service name.
        service: String,
        /// iceoryx2's error.
        source: ServiceFailure,
    },
    /// A port (publisher, subscriber, ...) could not be created.
    Port {
        /// Service name.
        service: String,
        /// Which port.
        port: &'static str,
        /// iceoryx2's error.
        source: PortFailure,
    },
    /// Another live process already plays this role on the instance.
    AlreadyRunning {
        /// The role.
        role: Role,
        /// The instance.
        instance: String,
        /// Its process id.
        pid: i32,
    },
    /// The node list could not be read.
    NodeList(NodeListFailure),
}

impl fmt::Display for IpcError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::NodeName { source, .. } => {
                write!(f, "cannot create the iceoryx2 node: {source:?}")
            }
            Self::Node { source, hint } => {
                write!(f, "cannot create the iceoryx2 node: {source}{hint}")
            }
            Self::Service { service, source } => {
                write!(f, "cannot open service {service}: {:?}", source.error())
            }
            Self::Port {
                service,
                port,
                source,
            } => write!(
                f,
                "cannot create the {port} on {service}: {:?}",
                source.error()
            ),
            Self::AlreadyRunning {
                role,
                instance,
                pid,
            } => write!(
                f,
                "a {} is already running on instance {instance:?} (pid {pid}); stop it or choose another --instance",
                match role {
                    Role::Simulator => "simulator",
                    Role::Policy => "policy process",
                    Role::Standby => "standby policy process",
                    other => other.label(),
                }
            ),
            Self::NodeList(source) => write!(f, "cannot list iceoryx2 nodes: {source}"),
        }
    }
}

impl std::error::Error for IpcError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Self::NodeName { source, .. } => Some(source),
            Self::Node { source, .. } => Some(source),
            Self::Service { source, .. } => Some(source.error()),
            Self::Port { source, .. } => Some(source.error()),
            Self::AlreadyRunning { .. } => None,
            Self::NodeList(source) => Some(source),
        }
    }
}

/// Declares an enum over iceoryx2 error types, one variant per type, with `error()` (the
/// iceoryx2 value itself), a Display that is iceoryx2's, `source()` and a `From` for each
/// type: the one shape of [`ServiceFailure`], [`PortFailure`] and [`TransportFailure`].
macro_rules! iceoryx2_failure {
    ($(#[$meta:meta])* $name:ident { $($(#[$variant_meta:meta])* $variant:ident($error:ty)),* $(,)? }) => {
        $(#[$meta])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq)]
        pub enum $name {
            $($(#[$variant_meta])* $variant($error)),*
        }

        impl $name {
            /// The iceoryx2 error itself.
            pub fn error(&self) -> &(dyn std::error::Error + Send + Sync + 'static) {
                match self {
                    $(Self::$variant(e) => e),*
                }
            }
        }

        impl fmt::Display for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                fmt::Display::fmt(self.error(), f)
            }
        }

        impl std::error::Error for $name {
            fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
                Some(self.error())
            }
        }

        $(impl From<$error> for $name {
            fn from(e: $error) -> Self {
                Self::$variant(e)
            }
        })*
    };
}

iceoryx2_failure! {
    /// iceoryx2's error for a service it could not open or create: one variant per messaging
    /// pattern (each has its own error type), and the refused service name.
    ServiceFailure {
        /// The service name was refused.
        Name(ServiceNameError),
        /// A publish-subscribe service.
        PublishSubscribe(PublishSubscribeOpenOrCreateError),
        /// An event service.
        Event(EventOpenOrCreateError),
        /// A request-response service.
        RequestResponse(RequestResponseOpenOrCreateError),
    }
}

iceoryx2_failure! {
    /// iceoryx2's error for a port it could not create: one variant per kind of port (each
    /// has its own error type).
    PortFailure {
        /// A publisher.
        Publisher(PublisherCreateError),
        /// A subscriber.
        Subscriber(SubscriberCreateError),
        /// A notifier.
        Notifier(NotifierCreateError),
        /// A listener.
        Listener(ListenerCreateError),
        /// A request-response server.
        Server(ServerCreateError),
        /// A request-response client.
        Client(ClientCreateError),
    }
}

impl PortFailure {
    /// The kind of port, as [`IpcError::Port`]'s message names it.
    pub fn port(&self) -> &'static str {
        match self {
            Self::Publisher(_) => "publisher",
            Self::Subscriber(_) => "subscriber",
            Self::Notifier(_) => "notifier",
            Self::Listener(_) => "listener",
            Self::Server(_) => "server",
            Self::Client(_) => "client",
        }
    }
}

/// A send, receive, loan, wait or notify on an open port that iceoryx2 refused: what Rally
/// was doing, and iceoryx2's error. Copy and allocation-free, so that the hot path can
/// return it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TransportError {
    /// What was being done ("send observation", "receive command", ...).
    pub operation: &'static str,
    /// iceoryx2's error.
    pub source: TransportFailure,
}

impl TransportError {
    /// `operation` failed with iceoryx2's `error`.
    pub fn new(operation: &'static str, error: impl Into<TransportFailure>) -> Self {
        Self {
            operation,
            source: error.into(),
        }
    }
}

impl fmt::Display for TransportError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {:?}", self.operation, self.source.error())
    }
}

impl std::error::Error for TransportError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        Some(self.source.error())
    }
}

iceoryx2_failure! {
    /// iceoryx2's error of a [`TransportError`]: one variant per operation (each has its own
    /// error type).
    TransportFailure {
        /// Loaning a sample.
        Loan(LoanError),
        /// Sending a sample.
        Send(SendError),
        /// Sending a request.
        RequestSend(RequestSendError),
        /// Receiving a sample.
        Receive(ReceiveError),
        /// Waiting on a listener.
        Wait(ListenerWaitError),
        /// Notifying listeners.
        Notify(NotifierNotifyError),
    }
}

/// Creates the node of `role` on `instance`. Signal handling is left to Rally (see
/// [`crate::plumbing::shutdown`]) so that iceoryx2 installs no handlers of its own.
pub fn create_node(role: Role, instance: &InstanceName) -> Result<Node<Ipc>, IpcError> {
    // iceoryx2 warns on stderr that it runs with its built-in default config; that is the
    // intended set-up, so only its errors are shown.
    set_log_level(LogLevel::Error);
    // Creating a node cleans up dead nodes (iceoryx2's default), which must not meet an
    // orphaned segment.
    remove_orphans();
    let name = role.node_name(instance);
    let node_name = NodeName::new(&name).map_err(|source| IpcError::NodeName {
        name: name.clone(),
        source,
    })?;
    NodeBuilder::new()
        .name(&node_name)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Ipc>()
        .map_err(|source| IpcError::Node {
            source,
            hint: permission_hint(),
        })
}

/// Best effort, after a failed node creation (iceoryx2 says only `InternalError`): if
/// iceoryx2's directories (its root path, `/tmp/iceoryx2`, and the node and service
/// directories in it) or its segments in [`SHARED_MEMORY_DIR`] belong to another user and
/// this process cannot write them, says so and whose they are; else nothing.
fn permission_hint() -> String {
    use std::os::unix::ffi::OsStrExt;
    use std::os::unix::fs::MetadataExt;
    let global = &Config::global_config().global;
    let prefix = global.prefix.to_string();
    let mut paths: Vec<std::path::PathBuf> = [
        global.root_path().to_string(),
        global.node_dir().to_string(),
        global.service_dir().to_string(),
    ]
    .into_iter()
    .map(Into::into)
    .collect();
    if let Ok(entries) = std::fs::read_dir(SHARED_MEMORY_DIR) {
        paths.extend(
            entries
                .flatten()
                .filter(|e| e.file_name().as_bytes().starts_with(prefix.as_bytes()))
                .map(|e| e.path()),
        );
    }
    // SAFETY: geteuid cannot fail.
    let me = unsafe { libc::geteuid() };
    let foreign: Vec<(std::path::PathBuf, u32)> = paths
        .into_iter()
        .filter_map(|path| {
            let owner = std::fs::metadata(&path).ok()?.uid();
            (owner != me && !writable(&path)).then_some((path, owner))
        })
        .collect();
    foreign_owner_hint(me, &foreign).unwrap_or_default()
}

/// Whether this process may write `path` (access(2) with W_OK).
fn writable(path: &Path) -> bool {
    use std::os::unix::ffi::OsStrExt;
    let Ok(path) = std::ffi::CString::new(path.as_os_str().as_bytes()) else {
        return false;
    };
    // SAFETY: a valid NUL-terminated path.
    unsafe { libc::access(path.as_ptr(), libc::W_OK) == 0 }
}

/// The hint of [`permission_hint`] for a process running as `me` that cannot write the
/// `foreign` paths (with their owners), or None if there are none.
fn foreign_owner_hint(me: u32, foreign: &[(std::path::PathBuf, u32)]) -> Option<String> {
    let (first, owner) = foreign.first()?;
    let mut owners: Vec<u32> = foreign.iter().map(|(_, uid)| *uid).collect();
    owners.sort_unstable();
    owners.dedup();
    let others = if foreign.len() > 1 {
        format!(" (and {} more of iceoryx2's files)", foreign.len() - 1)
    } else {
        String::new()
    };
    let owners = owners
        .iter()
        .map(|uid| user_label(*uid))
        .collect::<Vec<_>>()
        .join(", ");
    Some(format!(
        "; this may be a permission problem: {}{others} belongs to {} and this process runs as {}, who cannot write it (iceoryx2's files in /tmp/iceoryx2 and its shared-memory segments in {SHARED_MEMORY_DIR} must be writable by every Rally process: run them all as one user, or have {owners} remove the old ones)",
        first.display(),
        user_label(*owner),
        user_label(me),
    ))
}

/// `name (uid N)` from /etc/passwd, or `uid N`.
fn user_label(uid: u32) -> String {
    let name = std::fs::read_to_string("/etc/passwd")
        .ok()
        .and_then(|text| {
            text.lines().find_map(|line| {
                let mut fields = line.split(':');
                let name = fields.next()?;
                (fields.nth(1)?.parse::<u32>().ok()? == uid).then(|| name.to_string())
            })
        });
    match name {
        Some(name) => format!("{name} (uid {uid})"),
        None => format!("uid {uid}"),
    }
}

/// Removes the resources of dead nodes (of any instance) and returns how many were removed.
pub fn cleanup_dead_nodes(node: &Node<Ipc>) -> u64 {
    remove_orphans();
    node.try_cleanup_dead_nodes().cleanups
}

/// Where iceoryx2's POSIX shared-memory segments live on Linux.
pub const SHARED_MEMORY_DIR: &str = "/dev/shm";

/// How long an iceoryx2 segment may stay empty before it counts as orphaned. iceoryx2 sizes a
/// segment microseconds after creating it, so one still empty after this long was left by a
/// process that died in between.
pub const ORPHANED_SEGMENT_AGE: std::time::Duration = std::time::Duration::from_secs(5);

/// [`remove_orphaned_segments`] in iceoryx2's shared-memory directory, with
/// [`ORPHANED_SEGMENT_AGE`]: what Rally runs before it creates a node or cleans up dead ones.
pub fn remove_orphans() -> usize {
    remove_orphaned_segments(Path::new(SHARED_MEMORY_DIR), ORPHANED_SEGMENT_AGE)
}

/// Removes the iceoryx2 segments in `dir` (named with iceoryx2's prefix) that are empty and
/// older than `min_age`; returns how many.
///
/// iceoryx2 0.10 waits forever to open an empty segment: its shared-memory open retries
/// "mapping size is zero" without looking at its timeout. A dead-node cleanup opens the
/// dynamic configuration of every service the dead node was in, and creating a node runs one,
/// so a process killed between creating a segment and sizing it made every later process
/// that reached that dead node hang: seen here as a test that hung for 45 minutes inside
/// `NodeBuilder::create` and a policy process that never connected. An orphan is what a
/// killed process leaves, so removing it loses nothing.
pub fn remove_orphaned_segments(dir: &Path, min_age: std::time::Duration) -> usize {
    let prefix = Config::global_config().global.prefix.to_string();
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    let now = std::time::SystemTime::now();
    let mut removed = 0;
    for entry in entries.flatten() {
        if !entry.file_name().to_string_lossy().starts_with(&prefix) {
            continue;
        }
        let Ok(meta) = entry.metadata() else { continue };
        let old_enough = meta
            .modified()
            .ok()
            .and_then(|modified| now.duration_since(modified).ok())
            .is_some_and(|age| age >= min_age);
        if meta.is_file()
            && meta.len() == 0
            && old_enough
            && std::fs::remove_file(entry.path()).is_ok()
        {
            removed += 1;
        }
    }
    removed
}

/// Removes dead nodes' resources on a thread of its own, for a control thread that must not
/// do it inline: listing and cleaning the nodes walks files and formats paths (thousands of
/// allocations, milliseconds with many stale nodes), which on the tick path turned one lost
/// policy into more missed ticks. The control thread only raises a flag and reads a counter.
pub struct DeadNodeCleaner {
    shared: std::sync::Arc<CleanerShared>,
    thread: Option<std::thread::JoinHandle<()>>,
    reported: u64,
}

#[derive(Default)]
struct CleanerShared {
    requested: std::sync::atomic::AtomicBool,
    stop: std::sync::atomic::AtomicBool,
    cleaned: std::sync::atomic::AtomicU64,
}

/// How often the cleaner looks for a request; a dead peer is cleaned within this after the
/// control thread asks. Slow on purpose: every wake-up of a helper thread is a timer
/// interrupt, and here a VM exit, on one of the two loop cores. With this cleaner, the
/// policy's parameter thread and the launcher polling every 5-10 ms (~500 wake-ups a
/// second), six alternating pairs of `rally play --throws 10` (12:12-12:15) gave end to end
/// p99 median 20.6 us and tick lateness p99 median 247 us, against 16.2 and 14.4 us with all
/// three at 100 ms.
const CLEANER_POLL: std::time::Duration = std::time::Duration::from_millis(100);

impl DeadNodeCleaner {
    /// Starts the cleaner thread (under the normal scheduler and affinity of the caller, so
    /// start it before the control thread raises its own priority).
    pub fn spawn() -> std::io::Result<Self> {
        use std::sync::atomic::Ordering;
        let shared = std::sync::Arc::new(CleanerShared::default());
        let worker = shared.clone();
        let thread = std::thread::Builder::new()
            .name("rally-node-cleaner".into())
            .spawn(move || {
                while !worker.stop.load(Ordering::Acquire) {
                    if worker.requested.swap(false, Ordering::AcqRel) {
                        let nodes = cleanup_dead_nodes_of(Config::global_config());
                        worker.cleaned.fetch_add(nodes, Ordering::AcqRel);
                    }
                    std::thread::sleep(CLEANER_POLL);
                }
            })?;
        Ok(Self {
            shared,
            thread: Some(thread),
            reported: 0,
        })
    }

    /// Asks for one cleanup pass (an atomic store; no lock, no syscall).
    pub fn request(&self) {
        self.shared
            .requested
            .store(true, std::sync::atomic::Ordering::Release);
    }

    /// Dead nodes removed since the last call (an atomic load).
    pub fn take_cleaned(&mut self) -> u64 {
        let total = self
            .shared
            .cleaned
            .load(std::sync::atomic::Ordering::Acquire);
        let new = total - self.reported;
        self.reported = total;
        new
    }
}

impl Drop for DeadNodeCleaner {
    fn drop(&mut self) {
        self.shared
            .stop
            .store(true, std::sync::atomic::Ordering::Release);
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

/// [`cleanup_dead_nodes`] without a node of one's own: what [`DeadNodeCleaner`]'s thread runs.
pub fn cleanup_dead_nodes_of(config: &Config) -> u64 {
    remove_orphans();
    let mut cleaned = 0;
    let _ = Node::<Ipc>::list(config, |state| {
        if let NodeState::Dead(dead) = state
            && dead
                .blocking_remove_stale_resources(std::time::Duration::ZERO)
                .is_ok()
        {
            cleaned += 1;
        }
        CallbackProgression::Continue
    });
    cleaned
}

/// Fails with [`IpcError::AlreadyRunning`] if a live node other than `node` plays `role` on
/// `instance`. Call after [`cleanup_dead_nodes`] so that a crashed predecessor does not count.
pub fn ensure_sole(role: Role, instance: &InstanceName, node: &Node<Ipc>) -> Result<(), IpcError> {
    let wanted = role.node_name(instance);
    let mut other = None;
    Node::<Ipc>::list(Config::global_config(), |state| {
        if let NodeState::Alive(view) = &state
            && view.id() != node.id()
            && let Some(details) = view.details()
            && details.name().as_str() == wanted
        {
            other = Some(details.process_id().value());
            return CallbackProgression::Stop;
        }
        CallbackProgression::Continue
    })
    .map_err(IpcError::NodeList)?;
    match other {
        Some(pid) => Err(IpcError::AlreadyRunning {
            role,
            instance: instance.to_string(),
            pid,
        }),
        None => Ok(()),
    }
}

/// Whether any live node plays `role` on `instance`.
pub fn is_role_alive(role: Role, instance: &InstanceName) -> Result<bool, IpcError> {
    set_log_level(LogLevel::Error);
    let wanted = role.node_name(instance);
    let mut alive = false;
    Node::<Ipc>::list(Config::global_config(), |state| {
        if let NodeState::Alive(view) = &state
            && view
                .details()
                .as_ref()
                .is_some_and(|d| d.name().as_str() == wanted)
        {
            alive = true;
            return CallbackProgression::Stop;
        }
        CallbackProgression::Continue
    })
    .map_err(IpcError::NodeList)?;
    Ok(alive)
}

fn service_name(
    instance: &InstanceName,
    channel: Channel,
) -> Result<(String, ServiceName), IpcError> {
    let text = instance.service_name(channel);
    let name = ServiceName::new(&text).map_err(|e| service_error(&text, e))?;
    Ok((text, name))
}

fn service_error(service: &str, e: impl Into<ServiceFailure>) -> IpcError {
    IpcError::Service {
        service: service.to_owned(),
        source: e.into(),
    }
}

/// The observation service: one publisher (the simulator), a few subscribers (the policy and
/// monitors), no history (a late joiner must not act on a stale observation).
pub fn observation_service(
    node: &Node<Ipc>,
    instance: &InstanceName,
) -> Result<ObservationService, IpcError> {
    frame_service::<ObservationFrame>(node, instance, Channel::Observation, 1)
}

/// The command service: two publishers so that a restarted policy can connect before the
/// dead one's port has been cleaned up.
pub fn command_service(
    node: &Node<Ipc>,
    instance: &InstanceName,
) -> Result<CommandService, IpcError> {
    command_channel_service(node, instance, Channel::Command)
}

/// The hot standby's command service, with the settings of [`command_service`].
pub fn standby_command_service(
    node: &Node<Ipc>,
    instance: &InstanceName,
) -> Result<CommandService, IpcError> {
    command_channel_service(node, instance, Channel::StandbyCommand)
}

fn command_channel_service(
    node: &Node<Ipc>,
    instance: &InstanceName,
    channel: Channel,
) -> Result<CommandService, IpcError> {
    frame_service::<CommandFrame>(node, instance, channel, 2)
}

/// A frame channel: a few subscribers (the peer and monitors) with small buffers that
/// overwrite the oldest frame, and no history (a late joiner must not act on a stale frame).
fn frame_service<Frame: fmt::Debug + ZeroCopySend + 'static>(
    node: &Node<Ipc>,
    instance: &InstanceName,
    channel: Channel,
    max_publishers: usize,
) -> Result<FrameService<Frame>, IpcError> {
    let (text, name) = service_name(instance, channel)?;
    node.service_builder(&name)
        .publish_subscribe::<Frame>()
        .max_publishers(max_publishers)
        .max_subscribers(4)
        .history_size(0)
        .subscriber_max_buffer_size(4)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|e| service_error(&text, e))
}

/// The event the simulator raises after publishing each observation.
pub fn observation_ready_service(
    node: &Node<Ipc>,
    instance: &InstanceName,
) -> Result<ObservationReadyService, IpcError> {
    event_service(node, instance, Channel::ObservationReady)
}

/// One of the instance's event services: two notifiers, so that a restarted process can
/// connect before its dead predecessor's port has been cleaned up.
pub fn event_service(
    node: &Node<Ipc>,
    instance: &InstanceName,
    channel: Channel,
) -> Result<EventService, IpcError> {
    let (text, name) = service_name(instance, channel)?;
    node.service_builder(&name)
        .event()
        .max_notifiers(2)
        .max_listeners(4)
        .open_or_create()
        .map_err(|e| service_error(&text, e))
}

/// The parameter-blob service (`[u8]` request, [`ParamVerdict`] response) of the policy
/// ([`Channel::Params`]) or of its hot standby ([`Channel::StandbyParams`]).
pub fn params_service(
    node: &Node<Ipc>,
    instance: &InstanceName,
    channel: Channel,
) -> Result<ParamsService, IpcError> {
    let (text, name) = service_name(instance, channel)?;
    node.service_builder(&name)
        .request_response::<[u8], ParamVerdict>()
        .max_servers(2)
        .max_clients(8)
        .max_active_requests_per_client(1)
        .open_or_create()
        .map_err(|e| service_error(&text, e))
}

/// The simulator's side of an instance: its node (what other processes see as the
/// instance's simulator), the three services it owns and its ports on them. The serve loop
/// opens it, and so does `rally replay`, which stands in for the simulator.
pub struct SimulatorPorts {
    /// Kept alive for the run.
    pub node: Node<Ipc>,
    /// The observation publish-subscribe service, owned by the simulator.
    pub observation_service: ObservationService,
    /// The command publish-subscribe service, owned by the simulator.
    pub command_service: CommandService,
    /// Tells whether any policy waits on the observation-ready event.
    pub ready_service: ObservationReadyService,
    /// Publishes each tick's observation frame.
    pub observations: Publisher<Ipc, ObservationFrame, ()>,
    /// Receives the policies' command frames.
    pub commands: Subscriber<Ipc, CommandFrame, ()>,
    /// Signals the observation-ready event after each publish, for policies that wait on it.
    pub observation_ready: Notifier<Ipc>,
}

impl SimulatorPorts {
    /// Creates the simulator's node (after removing dead nodes' leftovers) and its ports,
    /// refusing to start while another simulator is alive on `instance`.
    pub fn open(instance: &InstanceName) -> Result<Self, IpcError> {
        let node = create_node(Role::Simulator, instance)?;
        cleanup_dead_nodes(&node);
        ensure_sole(Role::Simulator, instance, &node)?;
        let observation_service = observation_service(&node, instance)?;
        let command_service = command_service(&node, instance)?;
        let ready_service = observation_ready_service(&node, instance)?;
        let observations = observation_service
            .publisher_builder()
            .create()
            .map_err(|e| {
                // Two simulators started at the same moment both pass the guard above; the
                // service's single publisher slot then refuses the second one, which names
                // the first if it can.
                ensure_sole(Role::Simulator, instance, &node)
                    .err()
                    .unwrap_or_else(|| port_error(instance, Channel::Observation, e))
            })?;
        let commands = command_service
            .subscriber_builder()
            .create()
            .map_err(|e| port_error(instance, Channel::Command, e))?;
        let observation_ready = ready_service
            .notifier_builder()
            .create()
            .map_err(|e| port_error(instance, Channel::ObservationReady, e))?;
        Ok(Self {
            node,
            observation_service,
            command_service,
            ready_service,
            observations,
            commands,
            observation_ready,
        })
    }
}

/// Maps an iceoryx2 port-creation failure on `instance`'s `channel` to [`IpcError::Port`].
pub fn port_error(
    instance: &InstanceName,
    channel: Channel,
    e: impl Into<PortFailure>,
) -> IpcError {
    let source = e.into();
    IpcError::Port {
        service: instance.service_name(channel),
        port: source.port(),
        source,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::{Duration, SystemTime};

    #[test]
    fn a_node_creation_failure_names_the_files_of_another_user() {
        assert_eq!(foreign_owner_hint(1000, &[]), None);
        let hint = foreign_owner_hint(
            4_000_000_001,
            &[
                ("/tmp/iceoryx2".into(), 4_000_000_000),
                ("/dev/shm/iox2_x.dynamic".into(), 4_000_000_000),
            ],
        )
        .unwrap();
        assert!(
            hint.starts_with(
                "; this may be a permission problem: /tmp/iceoryx2 (and 1 more of iceoryx2's files) belongs to uid 4000000000 and this process runs as uid 4000000001, who cannot write it"
            ),
            "{hint}"
        );
        assert!(
            hint.contains("have uid 4000000000 remove the old ones"),
            "{hint}"
        );
        assert!(!hint.contains('\n'));
        // The configuration's root path is the one the message names.
        assert_eq!(
            Config::global_config().global.root_path().to_string(),
            "/tmp/iceoryx2/"
        );
    }

    #[test]
    fn only_empty_old_segments_with_the_iceoryx2_prefix_are_orphans() {
        let dir = std::env::temp_dir().join(format!("rally-orphans-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let prefix = Config::global_config().global.prefix.to_string();
        let long_ago = SystemTime::now() - Duration::from_secs(60);
        let make = |name: &str, bytes: &[u8], modified: SystemTime| {
            let path = dir.join(name);
            std::fs::write(&path, bytes).unwrap();
            std::fs::File::options()
                .write(true)
                .open(&path)
                .unwrap()
                .set_modified(modified)
                .unwrap();
            path
        };
        let orphan = make(&format!("{prefix}a.dynamic"), b"", long_ago);
        // Being created right now: sized within microseconds.
        let fresh = make(&format!("{prefix}b.dynamic"), b"", SystemTime::now());
        let sized = make(&format!("{prefix}c.dynamic"), b"state", long_ago);
        let foreign = make("other.dynamic", b"", long_ago);

        assert_eq!(remove_orphaned_segments(&dir, Duration::from_secs(5)), 1);
        assert!(!orphan.exists());
        assert!(fresh.exists() && sized.exists() && foreign.exists());
        // Once aged, the empty one goes too; nothing else ever does.
        assert_eq!(remove_orphaned_segments(&dir, Duration::ZERO), 1);
        assert!(!fresh.exists() && sized.exists() && foreign.exists());
        assert_eq!(
            remove_orphaned_segments(&dir.join("missing"), Duration::ZERO),
            0
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
