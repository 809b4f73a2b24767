// Long file: one concept, the iceoryx2 node, services and typed ports every process uses, and their one error type.
//! The one place where services are opened: every process gets its ports from here, so all
//! of them agree on names, QoS and payload types (DESIGN.md §2).
//!
//! Each topic `fin/<id>/<topic>` is a publish-subscribe service plus an event service of the
//! same name: a publisher sends, then notifies; a receiver blocks on its listener and drains
//! the subscriber (events are coalesced, so it always drains to empty). The iceoryx2 prefix
//! (`[ipc] prefix`) isolates whole stacks from each other — and parallel tests.
//!
//! ```no_run
//! use finstack_wire::ipc::Ipc;
//! use finstack_wire::samples::StateSample;
//! let ipc = Ipc::open("iox2_", "example", 0)?;
//! let state = ipc.publisher::<StateSample>()?;
//! state.publish(StateSample { seq: 0, y_mm: 4.0, ..Default::default() })?;
//! # Ok::<(), finstack_wire::ipc::IpcError>(())
//! ```

use std::fmt::Debug;
use std::time::Duration;

use iceoryx2::node::{NodeCreationFailure, NodeListFailure};
use iceoryx2::port::listener::{Listener, ListenerCreateError, ListenerWaitError};
use iceoryx2::port::notifier::{Notifier, NotifierCreateError, NotifierNotifyError};
use iceoryx2::port::publisher::{Publisher, PublisherCreateError};
use iceoryx2::port::subscriber::{Subscriber, SubscriberCreateError};
use iceoryx2::port::update_connections::{ConnectionFailure, UpdateConnections};
use iceoryx2::port::{LoanError, ReceiveError, SendError};
use iceoryx2::prelude::*;
use iceoryx2::service::builder::event::EventOpenOrCreateError;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError;
use iceoryx2::service::service_name::ServiceNameError;

use crate::samples::{
    CommandSample, ControlReply, ControlSample, ParamSample, StallSample, StateSample, TelemetrySample, ValveSample,
};

/// Identifies one publisher port (a restarted process gets a new one).
pub type PublisherId = iceoryx2::identifiers::UniquePublisherId;

/// Samples a late subscriber receives on connecting (the newest one).
pub const HISTORY_SIZE: usize = 1;
/// Largest subscriber buffer the services allow; the logger uses all of it.
pub const MAX_SUBSCRIBER_BUFFER: usize = 1024;
/// Publishers per topic: 2, so that a replacement driver can start before the old one stops.
pub const MAX_PUBLISHERS: usize = 2;
/// Subscribers per topic (controller, valve, plant, logger, `finstack top`, tools).
pub const MAX_SUBSCRIBERS: usize = 8;
/// Nodes per service.
pub const MAX_NODES: usize = 20;
/// Subscribers per host topic (`host/<core>/stall`): one logger per fin in the per-fin layout
/// (`--per-fin-processes`, or fins started by hand with `--fin`), up to [`MAX_FINS`] of them,
/// besides the usual readers.
///
/// [`MAX_FINS`]: finstack_config::MAX_FINS
pub const MAX_HOST_SUBSCRIBERS: usize = finstack_config::MAX_FINS as usize + MAX_SUBSCRIBERS;
/// Largest subscriber buffer of a host topic: a stall is rare, and the logger drains every
/// 10 ms, so a small buffer keeps the sentinel's segment small for all those subscribers.
pub const MAX_HOST_SUBSCRIBER_BUFFER: usize = 128;

/// A service's limits: (largest subscriber buffer, subscribers, nodes) of `scope`'s topics.
fn limits(scope: &str) -> (usize, usize, usize) {
    match scope {
        "host" => (MAX_HOST_SUBSCRIBER_BUFFER, MAX_HOST_SUBSCRIBERS, MAX_HOST_SUBSCRIBERS + MAX_NODES),
        _ => (MAX_SUBSCRIBER_BUFFER, MAX_SUBSCRIBERS, MAX_NODES),
    }
}
/// Event id sent to listeners when a dead notifier of the topic is cleaned up.
pub const NOTIFIER_DEAD_EVENT: usize = 254;

/// A sample type and the topic it travels on.
pub trait TopicSample: Debug + Copy + Default + ZeroCopySend + 'static {
    /// The last component of the service name, `<SCOPE>/<id>/<TOPIC>`.
    const TOPIC: &'static str;
    /// The first component: `fin` for a fin's topics (the id is the fin's), `host` for the
    /// machine's (the id is a core).
    const SCOPE: &'static str = "fin";
}

impl TopicSample for StateSample {
    const TOPIC: &'static str = "state";
}
impl TopicSample for CommandSample {
    const TOPIC: &'static str = "command";
}
impl TopicSample for ValveSample {
    const TOPIC: &'static str = "valve";
}
impl TopicSample for TelemetrySample {
    const TOPIC: &'static str = "telemetry";
}
impl TopicSample for ControlSample {
    const TOPIC: &'static str = "control";
}
impl TopicSample for ControlReply {
    const TOPIC: &'static str = "control_reply";
}
impl TopicSample for ParamSample {
    const TOPIC: &'static str = "params";
}
impl TopicSample for StallSample {
    const TOPIC: &'static str = "stall";
    const SCOPE: &'static str = "host";
}

/// The service name of a fin's topic: `fin/<fin_id>/<topic>`.
pub fn service_name(fin_id: u32, topic: &str) -> String {
    format!("fin/{fin_id}/{topic}")
}

/// The service name of `T`'s topic for `id` (a fin, or a core for the host's topics):
/// `<scope>/<id>/<topic>`.
pub fn topic_service_name<T: TopicSample>(id: u32) -> String {
    format!("{}/{id}/{}", T::SCOPE, T::TOPIC)
}

/// Why an IPC operation failed: one variant per operation, each holding iceoryx2's own error
/// (all of them `Copy + Eq`, so a caller can match on the cause). Display gives the operation,
/// the name it was done on and iceoryx2's own `Display` of its error. The transfer variants carry no text, so building one never allocates inside the
/// real-time loop.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum IpcError {
    /// The prefix or node name is not a valid iceoryx2 name.
    #[error("invalid iceoryx2 name {name:?}: {source}")]
    InvalidName {
        /// The name.
        name: String,
        /// iceoryx2's reason.
        source: SemanticStringError,
    },
    /// The service name of a topic is not a valid iceoryx2 service name.
    #[error("invalid iceoryx2 name {name:?}: {source}")]
    InvalidServiceName {
        /// The service name.
        name: String,
        /// iceoryx2's reason.
        source: ServiceNameError,
    },
    /// The node could not be created.
    #[error("cannot create iceoryx2 node {node:?}: {source}")]
    Node {
        /// Node name.
        node: String,
        /// iceoryx2's reason.
        source: NodeCreationFailure,
    },
    /// The nodes of a prefix could not be listed (the clean-up and single-controller checks).
    #[error("cannot create iceoryx2 node \"<list {prefix}>\": {source}")]
    NodeList {
        /// The iceoryx2 prefix.
        prefix: String,
        /// iceoryx2's reason.
        source: NodeListFailure,
    },
    /// A topic's publish-subscribe service could not be opened or created (e.g. an
    /// incompatible sample layout).
    #[error("cannot open service {service}: {source}")]
    PubSubService {
        /// Service name.
        service: String,
        /// iceoryx2's reason.
        source: PublishSubscribeOpenOrCreateError,
    },
    /// A topic's event service could not be opened or created.
    #[error("cannot open service {service}: {source}")]
    EventService {
        /// Service name.
        service: String,
        /// iceoryx2's reason.
        source: EventOpenOrCreateError,
    },
    /// A publisher could not be created (e.g. the service's publisher slots are taken).
    #[error("cannot create a publisher on {service}: {source}")]
    Publisher {
        /// Service name.
        service: String,
        /// iceoryx2's reason.
        source: PublisherCreateError,
    },
    /// A subscriber could not be created (e.g. the service's subscriber slots are taken).
    #[error("cannot create a subscriber on {service}: {source}")]
    Subscriber {
        /// Service name.
        service: String,
        /// iceoryx2's reason.
        source: SubscriberCreateError,
    },
    /// A notifier could not be created.
    #[error("cannot create a notifier on {service}: {source}")]
    Notifier {
        /// Service name.
        service: String,
        /// iceoryx2's reason.
        source: NotifierCreateError,
    },
    /// A listener could not be created.
    #[error("cannot create a listener on {service}: {source}")]
    Listener {
        /// Service name.
        service: String,
        /// iceoryx2's reason.
        source: ListenerCreateError,
    },
    /// No shared-memory slot could be loaned for a sample (all loaned, or the segment is full).
    #[error("loan on the {topic} topic failed: {source}")]
    Loan {
        /// The topic.
        topic: &'static str,
        /// iceoryx2's reason.
        source: LoanError,
    },
    /// A loaned sample could not be sent.
    #[error("send on the {topic} topic failed: {source}")]
    Send {
        /// The topic.
        topic: &'static str,
        /// iceoryx2's reason.
        source: SendError,
    },
    /// The listeners could not be notified.
    #[error("notify on the {topic} topic failed: {source}")]
    Notify {
        /// The topic.
        topic: &'static str,
        /// iceoryx2's reason.
        source: NotifierNotifyError,
    },
    /// A sample could not be received.
    #[error("receive on the {topic} topic failed: {source}")]
    Receive {
        /// The topic.
        topic: &'static str,
        /// iceoryx2's reason.
        source: ReceiveError,
    },
    /// Waiting on the topic's listener failed (an interrupting signal is no error).
    #[error("wait on the {topic} topic failed: {source}")]
    Wait {
        /// The topic.
        topic: &'static str,
        /// iceoryx2's reason.
        source: ListenerWaitError,
    },
    /// A publisher could not connect subscribers that appeared since its last send.
    #[error("update connections on the {topic} topic failed: {source}")]
    UpdateConnections {
        /// The topic.
        topic: &'static str,
        /// iceoryx2's reason.
        source: ConnectionFailure,
    },
}

/// A process's iceoryx2 node for one fin, with the stack's prefix.
#[derive(Debug)]
pub struct Ipc {
    node: Node<ipc::Service>,
    fin_id: u32,
    prefix: String,
    node_name: String,
    /// This node's tally page ([`crate::tally`]), made with its first publisher: `None` when
    /// tmpfs refused it (the publishers then go uncounted, and the merge says so).
    tally: std::sync::OnceLock<Option<std::sync::Arc<crate::tally::Tally>>>,
}

static LOGGING: std::sync::Once = std::sync::Once::new();

/// Quiets iceoryx2's console logger to warnings unless `IOX2_LOG_LEVEL` says otherwise.
fn init_iceoryx2_logging() {
    LOGGING.call_once(|| iceoryx2::prelude::set_log_level_from_env_or(LogLevel::Warn));
}

/// For the stack's processes: iceoryx2 logs errors only (unless `IOX2_LOG_LEVEL` says
/// otherwise). Its warnings are formatted where they happen — `Notifier::notify` inside the
/// real-time cycle among them — and formatting allocates. Call before the first [`Ipc::open`].
pub fn quiet_iceoryx2_logging() {
    LOGGING.call_once(|| iceoryx2::prelude::set_log_level_from_env_or(LogLevel::Error));
}

/// An iceoryx2 config with `global.prefix = prefix` and everything else at its default.
pub fn iceoryx2_config(prefix: &str) -> Result<iceoryx2::config::Config, IpcError> {
    let mut cfg = iceoryx2::config::Config::default();
    cfg.global.prefix =
        FileName::new(prefix.as_bytes()).map_err(|source| IpcError::InvalidName { name: prefix.into(), source })?;
    Ok(cfg)
}

impl Ipc {
    /// Creates the node `node_name` under `prefix` for fin `fin_id`, and cleans up the
    /// resources of dead nodes (a SIGKILLed predecessor) under that prefix.
    pub fn open(prefix: &str, node_name: &str, fin_id: u32) -> Result<Self, IpcError> {
        init_iceoryx2_logging();
        let cfg = iceoryx2_config(prefix)?;
        if !domain_exists(prefix) {
            mark_domain_created(prefix);
        }
        let name =
            NodeName::new(node_name).map_err(|source| IpcError::InvalidName { name: node_name.into(), source })?;
        let node = NodeBuilder::new()
            .name(&name)
            .config(&cfg)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|source| IpcError::Node { node: node_name.into(), source })?;
        let _ = node.try_cleanup_dead_nodes();
        Ok(Self { node, fin_id, prefix: prefix.into(), node_name: node_name.into(), tally: Default::default() })
    }

    /// A counter of the samples `publisher` sends on `topic`/`id`, in this node's tally page.
    fn tally_counter(&self, topic: &str, id: u32, publisher: &PublisherId) -> Option<crate::tally::TallyCounter> {
        let tally = self.tally.get_or_init(|| {
            crate::tally::Tally::create(&crate::tally::dir_for(&self.prefix), &self.node_name, self.fin_id).ok()
        });
        tally.as_ref()?.entry(topic, id, &publisher.to_string())
    }

    /// The node.
    pub fn node(&self) -> &Node<ipc::Service> {
        &self.node
    }

    /// The fin this node serves.
    pub fn fin_id(&self) -> u32 {
        self.fin_id
    }

    /// The iceoryx2 prefix.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// Removes what dead nodes under this prefix left behind; returns how many were cleaned.
    /// Takes milliseconds when something is dead: never call it from the real-time loop.
    pub fn cleanup_dead_nodes(&self) -> u64 {
        self.node.try_cleanup_dead_nodes().cleanups
    }

    fn services<T: TopicSample>(&self, id: u32) -> Result<TopicServices<T>, IpcError> {
        let service = topic_service_name::<T>(id);
        let name = ServiceName::new(&service)
            .map_err(|source| IpcError::InvalidServiceName { name: service.clone(), source })?;
        let (max_buffer, max_subscribers, max_nodes) = limits(T::SCOPE);
        let pubsub = self
            .node
            .service_builder(&name)
            .publish_subscribe::<T>()
            .history_size(HISTORY_SIZE)
            .subscriber_max_buffer_size(max_buffer)
            .subscriber_max_borrowed_samples(2)
            .max_publishers(MAX_PUBLISHERS)
            .max_subscribers(max_subscribers)
            .max_nodes(max_nodes)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(|source| IpcError::PubSubService { service: service.clone(), source })?;
        let event = self
            .node
            .service_builder(&name)
            .event()
            .max_notifiers(2 * MAX_PUBLISHERS)
            .max_listeners(max_subscribers)
            .max_nodes(max_nodes)
            .notifier_dead_event(EventId::new(NOTIFIER_DEAD_EVENT))
            .open_or_create()
            .map_err(|source| IpcError::EventService { service: service.clone(), source })?;
        Ok(TopicServices { pubsub, event, service })
    }

    /// A publisher (with its notifier) for `T`'s topic. Retries once after dead-node cleanup
    /// when the publisher slots are held by a dead process.
    pub fn publisher<T: TopicSample>(&self) -> Result<TopicPublisher<T>, IpcError> {
        self.publisher_at(self.fin_id)
    }

    /// A publisher for `T`'s topic of `id` (a core for the host's topics), as [`Ipc::publisher`].
    pub fn publisher_at<T: TopicSample>(&self, id: u32) -> Result<TopicPublisher<T>, IpcError> {
        let s = self.services::<T>(id)?;
        let publisher = match s.pubsub.publisher_builder().max_loaned_samples(2).create() {
            Ok(p) => p,
            Err(_) => {
                s.pubsub.blocking_cleanup_dead_nodes(Duration::from_millis(100));
                s.pubsub
                    .publisher_builder()
                    .max_loaned_samples(2)
                    .create()
                    .map_err(|source| IpcError::Publisher { service: s.service.clone(), source })?
            }
        };
        let notifier = s
            .event
            .notifier_builder()
            .create()
            .map_err(|source| IpcError::Notifier { service: s.service.clone(), source })?;
        let tally = self.tally_counter(T::TOPIC, id, &publisher.id());
        Ok(TopicPublisher { publisher, notifier, topic: T::TOPIC, tally })
    }

    /// A subscriber (with its listener) for `T`'s topic holding up to `buffer` unread samples
    /// (clamped to [`MAX_SUBSCRIBER_BUFFER`]); when full, the oldest is overwritten.
    pub fn subscriber<T: TopicSample>(&self, buffer: usize) -> Result<TopicSubscriber<T>, IpcError> {
        self.subscriber_at(self.fin_id, buffer)
    }

    /// A subscriber for `T`'s topic of `id` (a core for the host's topics), as
    /// [`Ipc::subscriber`].
    pub fn subscriber_at<T: TopicSample>(&self, id: u32, buffer: usize) -> Result<TopicSubscriber<T>, IpcError> {
        self.subscriber_with(id, buffer, true)
    }

    /// A subscriber for `T`'s topic of `id` without a listener, for a reader that drains at
    /// times of its own and never waits on this topic (a fin of a group whose process waits
    /// on its first fin's event, or a port only drained at each release): no notification
    /// queues up for it. [`TopicSubscriber::wait`] on it only sleeps.
    pub fn quiet_subscriber_at<T: TopicSample>(&self, id: u32, buffer: usize) -> Result<TopicSubscriber<T>, IpcError> {
        self.subscriber_with(id, buffer, false)
    }

    fn subscriber_with<T: TopicSample>(
        &self,
        id: u32,
        buffer: usize,
        listening: bool,
    ) -> Result<TopicSubscriber<T>, IpcError> {
        let s = self.services::<T>(id)?;
        let subscriber = s
            .pubsub
            .subscriber_builder()
            .buffer_size(buffer.clamp(1, limits(T::SCOPE).0))
            .create()
            .map_err(|source| IpcError::Subscriber { service: s.service.clone(), source })?;
        let listener = if listening {
            let l = s.event.listener_builder().create();
            Some(l.map_err(|source| IpcError::Listener { service: s.service.clone(), source })?)
        } else {
            None
        };
        Ok(TopicSubscriber { subscriber, listener, topic: T::TOPIC, pubsub: s.pubsub })
    }
}

struct TopicServices<T: TopicSample> {
    pubsub: iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, T, ()>,
    event: iceoryx2::service::port_factory::event::PortFactory<ipc::Service>,
    service: String,
}

/// Sends samples of one topic and wakes its receivers.
#[derive(Debug)]
pub struct TopicPublisher<T: TopicSample> {
    publisher: Publisher<ipc::Service, T, ()>,
    notifier: Notifier<ipc::Service>,
    topic: &'static str,
    /// Counts every sample sent ([`crate::tally`]).
    tally: Option<crate::tally::TallyCounter>,
}

impl<T: TopicSample> TopicPublisher<T> {
    /// Loans a slot in shared memory, writes `value` into it, sends it and notifies the
    /// listeners. Returns the number of subscribers reached. No heap allocation while the set
    /// of peers is unchanged.
    pub fn publish(&self, value: T) -> Result<usize, IpcError> {
        let reached = self.send(value)?;
        self.notify()?;
        Ok(reached)
    }

    /// The first half of [`TopicPublisher::publish`]: loans a slot, writes `value` into it and
    /// sends it, without waking anyone: for readers that drain on a timer of their own (the
    /// logger, `finstack top`), where a notification would only cost the sender a cross-core
    /// wake-up, and for a busy-polling receiver (the IPC ping-pong and the cycle-parts bench
    /// time the halves apart). Returns the number of subscribers reached.
    pub fn send(&self, value: T) -> Result<usize, IpcError> {
        let topic = self.topic;
        let sample = self.publisher.loan_uninit().map_err(|source| IpcError::Loan { topic, source })?;
        let reached = sample.write_payload(value).send().map_err(|source| IpcError::Send { topic, source })?;
        if let Some(t) = &self.tally {
            t.bump();
        }
        Ok(reached)
    }

    /// The second half of [`TopicPublisher::publish`]: notifies the topic's listeners (a
    /// receiver blocked on its listener wakes up).
    pub fn notify(&self) -> Result<(), IpcError> {
        self.notifier.notify().map(drop).map_err(|source| IpcError::Notify { topic: self.topic, source })
    }

    /// Connects subscribers that appeared since the last send and delivers their history
    /// (iceoryx2 has no background thread: a publisher that is not sending must call this
    /// for a late subscriber to receive the newest sample).
    pub fn update_connections(&self) -> Result<(), IpcError> {
        self.publisher.update_connections().map_err(|source| IpcError::UpdateConnections { topic: self.topic, source })
    }
}

/// Receives samples of one topic; blocks on the paired event instead of polling.
pub struct TopicSubscriber<T: TopicSample> {
    subscriber: Subscriber<ipc::Service, T, ()>,
    /// `None` for a quiet subscriber ([`Ipc::quiet_subscriber_at`]).
    listener: Option<Listener<ipc::Service>>,
    topic: &'static str,
    pubsub: iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, T, ()>,
}

impl<T: TopicSample> Debug for TopicSubscriber<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TopicSubscriber").field("topic", &self.topic).finish_non_exhaustive()
    }
}

impl<T: TopicSample> TopicSubscriber<T> {
    /// The name and process id of the live node that owns publisher `id` on this topic, or
    /// `None` when that publisher or its node is gone. Reads iceoryx2's service and node
    /// registries (and allocates): call it once per new publisher, not per sample.
    pub fn publisher_node(&self, id: &PublisherId) -> Option<(String, u32)> {
        use iceoryx2::node::NodeView;
        use iceoryx2::service::port_factory::PortFactory as _;
        let mut node_id = None;
        self.pubsub.dynamic_config().list_publishers(|d| {
            if d.publisher_id == *id {
                node_id = Some(d.node_id);
                CallbackProgression::Stop
            } else {
                CallbackProgression::Continue
            }
        });
        let node_id = node_id?;
        let mut node = None;
        let _ = self.pubsub.nodes(|state| {
            if let NodeState::Alive(view) = state {
                if *view.id() == node_id {
                    node =
                        view.details().as_ref().map(|d| (d.name().as_str().to_string(), d.process_id().value() as u32));
                    return CallbackProgression::Stop;
                }
            }
            CallbackProgression::Continue
        });
        node
    }

    /// The publishers this topic has now (reads iceoryx2's service registry and allocates:
    /// call it before a loop, not in one).
    pub fn publisher_ids(&self) -> Vec<PublisherId> {
        use iceoryx2::service::port_factory::PortFactory as _;
        let mut ids = Vec::new();
        self.pubsub.dynamic_config().list_publishers(|d| {
            ids.push(d.publisher_id);
            CallbackProgression::Continue
        });
        ids
    }

    /// Takes the next unread sample, if any (non-blocking).
    pub fn try_next(&self) -> Result<Option<T>, IpcError> {
        match self.subscriber.receive() {
            Ok(Some(s)) => Ok(Some(*s.payload())),
            Ok(None) => Ok(None),
            Err(source) => Err(IpcError::Receive { topic: self.topic, source }),
        }
    }

    /// Like [`TopicSubscriber::drain`], also passing the id of the publisher that sent each
    /// sample (a restarted producer has a new one).
    pub fn drain_with_origin(&self, mut f: impl FnMut(PublisherId, T)) -> Result<usize, IpcError> {
        let mut n = 0;
        loop {
            match self.subscriber.receive() {
                Ok(Some(s)) => {
                    f(s.origin(), *s.payload());
                    n += 1;
                }
                Ok(None) => return Ok(n),
                Err(source) => return Err(IpcError::Receive { topic: self.topic, source }),
            }
        }
    }

    /// Calls `f` on every unread sample in order; returns how many there were.
    pub fn drain(&self, mut f: impl FnMut(T)) -> Result<usize, IpcError> {
        self.drain_with_origin(|_, v| f(v))
    }

    /// Blocks until a publisher notifies or `timeout` passes, consuming the pending events.
    /// Returns whether an event arrived. Call [`TopicSubscriber::drain`] afterwards.
    pub fn wait(&self, timeout: Duration) -> Result<bool, IpcError> {
        let Some(listener) = &self.listener else {
            std::thread::sleep(timeout);
            return Ok(false);
        };
        match listener.timed_wait(|_| {}, timeout) {
            Ok(n) => Ok(n > 0),
            // A signal (e.g. SIGTERM) interrupted the wait: the caller looks at its flags.
            Err(ListenerWaitError::InterruptSignal) => Ok(false),
            Err(source) => Err(IpcError::Wait { topic: self.topic, source }),
        }
    }

    /// Consumes pending events without blocking.
    pub fn clear_events(&self) -> Result<(), IpcError> {
        let Some(listener) = &self.listener else { return Ok(()) };
        match listener.try_wait(|_| {}) {
            Ok(_) | Err(ListenerWaitError::InterruptSignal) => Ok(()),
            Err(source) => Err(IpcError::Wait { topic: self.topic, source }),
        }
    }

    /// The listener, to attach to a WaitSet (`None` for a quiet subscriber).
    pub fn listener(&self) -> Option<&Listener<ipc::Service>> {
        self.listener.as_ref()
    }
}

/// After a stack has stopped: cleans up what dead nodes under `prefix` left and, when no node
/// at all remains, removes iceoryx2's per-prefix management segment too, so that a clean run
/// leaves nothing in `/dev/shm`. Returns whether the prefix is now entirely gone. Never call
/// it while a process of that prefix may be starting.
pub fn remove_unused_domain(prefix: &str) -> Result<bool, IpcError> {
    init_iceoryx2_logging();
    let cfg = iceoryx2_config(prefix)?;
    let mut alive = 0usize;
    let listed = Node::<ipc::Service>::list(&cfg, |state| {
        match state {
            NodeState::Dead(view) => {
                let _ = view.try_remove_stale_resources();
            }
            _ => alive += 1,
        }
        CallbackProgression::Continue
    });
    listed.map_err(|source| IpcError::NodeList { prefix: prefix.into(), source })?;
    if alive > 0 {
        return Ok(false);
    }
    // Stays unsafe: iceoryx2 offers this removal only as an unsafe fn (it cannot see our callers).
    // SAFETY: no node of this prefix exists; the caller guarantees none is being created.
    let removed = unsafe { iceoryx2::testing::remove_global_mgmt_segment::<ipc::Service>(&cfg) };
    Ok(removed.is_ok())
}

/// Whether iceoryx2's management segment of `prefix` exists in `/dev/shm` — that is, whether
/// some process (of this stack or any other iceoryx2 application) has used the prefix since
/// the host booted or the segment was last removed.
pub fn domain_exists(prefix: &str) -> bool {
    std::fs::read_dir("/dev/shm").is_ok_and(|rd| {
        rd.flatten().any(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            // `<prefix><40 hex digits>_node.<version>.global_mgmt`
            name.strip_prefix(prefix).is_some_and(|rest| {
                rest.len() > 40
                    && rest[..40].bytes().all(|b| b.is_ascii_hexdigit())
                    && rest[40..].starts_with("_node.")
                    && rest.ends_with(".global_mgmt")
            })
        })
    })
}

fn domain_marker(prefix: &str) -> std::path::PathBuf {
    finstack_rt::runtime_dir().join(format!("{prefix}.created-by-finstack"))
}

/// Notes that a finstack process is about to create `prefix`'s management segment.
fn mark_domain_created(prefix: &str) {
    let _ = std::fs::create_dir_all(finstack_rt::runtime_dir());
    let _ = std::fs::write(domain_marker(prefix), b"");
}

/// Whether finstack created `prefix`'s management segment (and so may remove it): no other
/// iceoryx2 application on the host had used the prefix when a finstack process first did.
pub fn domain_created_by_finstack(prefix: &str) -> bool {
    domain_marker(prefix).exists()
}

/// After a stack has stopped: cleans up dead nodes and, when finstack created `prefix`'s
/// management segment and no node of the prefix is alive, removes the segment too, so that a
/// clean run leaves nothing in `/dev/shm` — but never a segment another iceoryx2 application
/// on the host made (the default `iox2_` one of `iox2` tools, for instance). Once no node of
/// the prefix is alive, its publishers' sent counts ([`crate::tally`]) go too: a launcher
/// collects them into its run directory before it cleans up, and nothing else reads them.
pub fn clean_up_domain(prefix: &str) -> Result<(), IpcError> {
    let none_alive = if !domain_exists(prefix) || !domain_created_by_finstack(prefix) {
        remove_dead_nodes(prefix)?;
        !any_node_alive(prefix)?
    } else {
        let removed = remove_unused_domain(prefix)?;
        if removed {
            let _ = std::fs::remove_file(domain_marker(prefix));
        }
        removed
    };
    if none_alive {
        crate::tally::clear(prefix);
    }
    Ok(())
}

/// Whether any node of `prefix` is alive, this process's own included.
fn any_node_alive(prefix: &str) -> Result<bool, IpcError> {
    init_iceoryx2_logging();
    let cfg = iceoryx2_config(prefix)?;
    let mut alive = false;
    Node::<ipc::Service>::list(&cfg, |state| {
        alive |= matches!(state, NodeState::Alive(_));
        if alive {
            CallbackProgression::Stop
        } else {
            CallbackProgression::Continue
        }
    })
    .map_err(|source| IpcError::NodeList { prefix: prefix.into(), source })?;
    Ok(alive)
}

/// After a stack has stopped: removes what dead nodes under `prefix` left, and nothing else.
/// Returns how many dead nodes were cleaned.
pub fn remove_dead_nodes(prefix: &str) -> Result<u64, IpcError> {
    init_iceoryx2_logging();
    let cfg = iceoryx2_config(prefix)?;
    let mut cleaned = 0;
    Node::<ipc::Service>::list(&cfg, |state| {
        if let NodeState::Dead(view) = state {
            cleaned += u64::from(view.try_remove_stale_resources().is_ok());
        }
        CallbackProgression::Continue
    })
    .map_err(|source| IpcError::NodeList { prefix: prefix.into(), source })?;
    Ok(cleaned)
}

/// Process ids of the live nodes named `node_name` under `prefix` (other than this process).
pub fn live_nodes_named(prefix: &str, node_name: &str) -> Result<Vec<u32>, IpcError> {
    live_nodes_where(prefix, |name| name == node_name).map(|v| v.into_iter().map(|(_, pid)| pid).collect())
}

/// The names and process ids of the live nodes under `prefix` (other than this process)
/// whose name satisfies `wanted`.
pub fn live_nodes_where(prefix: &str, wanted: impl Fn(&str) -> bool) -> Result<Vec<(String, u32)>, IpcError> {
    init_iceoryx2_logging();
    let cfg = iceoryx2_config(prefix)?;
    let me = std::process::id();
    let mut nodes = Vec::new();
    Node::<ipc::Service>::list(&cfg, |state| {
        if let NodeState::Alive(view) = state {
            if let Some(d) = iceoryx2::node::NodeView::details(&view) {
                let pid = d.process_id().value() as u32;
                if wanted(d.name().as_str()) && pid != me {
                    nodes.push((d.name().as_str().to_string(), pid));
                }
            }
        }
        CallbackProgression::Continue
    })
    .map_err(|source| IpcError::NodeList { prefix: prefix.into(), source })?;
    Ok(nodes)
}
