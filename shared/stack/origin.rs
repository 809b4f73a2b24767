//! Who may send what to whom. Every hop of the stack checks the iceoryx2 node that published
//! a sample, never what the sample says about itself (`source_id` is a field anyone can write):
//!
//! | topic | read by | accepted only from |
//! |---|---|---|
//! | `fin/<id>/command` | valve driver | the fin's controller |
//! | `fin/<id>/valve` | plant emulator, hardware driver, controller | the fin's valve driver |
//! | `fin/<id>/state` | controller | the fin's plant emulators and hardware driver, and the nodes an operator registered (`[controller] state_nodes`) |
//! | `fin/<id>/telemetry` | logger (trajectory rows) | the fin's controller |
//! | `fin/<id>/control` | controller (`swap`, `set`) | the `finstack` command line's tool node, the bridge, and the nodes an operator registered (`[controller] control_nodes`) |
//! | `fin/<id>/params`, `fin/<id>/control_reply` | logger, live view | the fin's controller |
//! | `host/<core>/stall` | logger, live view | the core's sentinel |
//!
//! Every reader takes this table from one place, [`Sender::of_topic`]; the merge checks each
//! publisher's tally by it too.
//!
//! A node's name says which role it plays for which fins: `<role>-<id>` for one fin,
//! `<role>-<first>-<last>` for a consecutive range ([`node_name`]). A node name is what its
//! creator declares (the stock CLI takes `iox2 service publish --node-name fin-valve-0`), so a
//! stack role is also held to its process: the node's process must carry the role's process
//! name (`/proc/<pid>/comm`, which `finstack service <role>` and the `fin-*` binaries set).
//! That stops strangers, tools and tunnels and a second rig's processes; it does not stop a
//! program written to impersonate both (root on this machine can write the shared memory
//! anyway). A registered state node is taken by its name, as the operator registered it. A publisher is looked up
//! once: the publishers already there before a loop starts are looked up then
//! ([`Origins::prime`]), a publisher that joins later when its first sample arrives
//! ([`Origins::admits`]). That look-up reads iceoryx2's registries and allocates, so a loop
//! counts what a look-up inside it costs apart ([`Origins::lookup_cost`]): the documented
//! peer-connect cost. The loop's own count must stay 0.

use finstack_config::ControllerConfig;
use finstack_rt::alloc::{count_system_calls, SystemCalls};
use finstack_wire::ipc::{PublisherId, TopicSample, TopicSubscriber};
use finstack_wire::samples::{
    CommandSample, ControlReply, ControlSample, ParamSample, StallSample, StateSample, TelemetrySample, ValveSample,
};

/// Node-name prefix of a controller.
pub const CONTROLLER: &str = "fin-controller";
/// Node-name prefix of a valve driver.
pub const VALVE_DRIVER: &str = "fin-valve";
/// Node-name prefix of a plant emulator.
pub const PLANT: &str = "fin-plant";
/// Node-name prefix, and process name, of a core's stall sentinel.
pub const SENTINEL: &str = "fin-sentinel";
/// Node-name prefix of a hardware driver.
pub const HARDWARE: &str = "fin-hw";
/// Node name of the `finstack` command line's operator tools (`finstack swap`, `finstack
/// set`); its process is [`COMMAND_LINE`].
pub const OPERATOR_TOOL: &str = "finstack-swap";
/// Process name of the `finstack` command line.
pub const COMMAND_LINE: &str = "finstack";
/// Node name, and process name, of the Zenoh bridge (`fin-bridge`).
pub const BRIDGE: &str = "fin-bridge";

/// The node name of `role` serving the fins `ids`: `<role>-<id>` for one fin,
/// `<role>-<first>-<last>` for a consecutive range (as `[fins]` gives a stack's fins), and
/// `<role>-<a>.<b>.<c>` for any other set (a hardware device serving fins 0, 2 and 4).
///
/// ```
/// use finstack_stack::origin::{node_name, HARDWARE, VALVE_DRIVER};
/// assert_eq!(node_name(VALVE_DRIVER, &[3]), "fin-valve-3");
/// assert_eq!(node_name(VALVE_DRIVER, &[0, 1, 2]), "fin-valve-0-2");
/// assert_eq!(node_name(HARDWARE, &[0, 2, 4]), "fin-hw-0.2.4");
/// ```
pub fn node_name(role: &str, ids: &[u32]) -> String {
    let consecutive = ids.windows(2).all(|w| w[1] == w[0] + 1);
    match ids {
        [] => role.to_string(),
        [one] => format!("{role}-{one}"),
        [first, .., last] if consecutive => format!("{role}-{first}-{last}"),
        _ => format!("{role}-{}", ids.iter().map(u32::to_string).collect::<Vec<_>>().join(".")),
    }
}

/// Whether the node `name` plays `role` for fin `fin` (see [`node_name`]).
///
/// ```
/// use finstack_stack::origin::{node_name, serves_fin, CONTROLLER, HARDWARE, PLANT};
/// assert!(serves_fin(&node_name(CONTROLLER, &[0, 1, 2, 3]), CONTROLLER, 3));
/// assert!(!serves_fin(&node_name(CONTROLLER, &[0, 1, 2, 3]), CONTROLLER, 4));
/// assert!(serves_fin("fin-plant-7", PLANT, 7) && !serves_fin("fin-plant-7", PLANT, 1));
/// assert!(!serves_fin("fin-plant-7", CONTROLLER, 7));
/// assert!(!serves_fin("fin-plant", PLANT, 0) && !serves_fin("fin-plant-x", PLANT, 0));
/// assert!(!serves_fin("fin-plantation-0", PLANT, 0));
/// assert!(serves_fin("fin-hw-0.2.4", HARDWARE, 2) && !serves_fin("fin-hw-0.2.4", HARDWARE, 3));
/// ```
pub fn serves_fin(name: &str, role: &str, fin: u32) -> bool {
    let Some(ids) = name.strip_prefix(role).and_then(|rest| rest.strip_prefix('-')) else { return false };
    if ids.contains('.') {
        return ids.split('.').map(str::parse::<u32>).any(|id| id == Ok(fin));
    }
    let mut parts = ids.splitn(2, '-').map(str::parse::<u32>);
    match (parts.next(), parts.next()) {
        (Some(Ok(a)), None) => a == fin,
        (Some(Ok(a)), Some(Ok(b))) => (a..=b).contains(&fin),
        _ => false,
    }
}

/// Whose samples a reader takes on one of fin `fin`'s topics.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Sender {
    /// The fin's controller (commands, telemetry).
    Controller,
    /// The fin's valve driver (valve samples).
    ValveDriver,
    /// The fin's state sources: its plant emulators and hardware driver, and the nodes named
    /// here, which an operator registered on purpose (a lab's own driver).
    StateSource {
        /// Registered node names, accepted as they are.
        registered: Vec<String>,
    },
    /// A core's stall sentinel (`host/<core>/stall`; the "fin" is the core).
    Sentinel,
    /// Operator commands (`fin/<id>/control`): the `finstack` command line's tools, the bridge
    /// (which forwards only with `--bridge-allow-control`), and the nodes named here.
    Operator {
        /// Registered node names, accepted as they are.
        registered: Vec<String>,
    },
}

impl Sender {
    /// The sender whose samples every reader (controller, valve driver, logger, live view,
    /// merge) takes on `topic`, a [`TopicSample::TOPIC`], under `cfg`; `None` for a topic no
    /// process of the stack publishes. The module's table, in code, and its one place.
    ///
    /// ```
    /// use finstack_stack::origin::Sender;
    /// let cfg = finstack_config::ControllerConfig { state_nodes: vec!["lab-driver".into()], ..Default::default() };
    /// assert_eq!(Sender::of_topic("valve", &cfg), Some(Sender::ValveDriver));
    /// assert_eq!(Sender::of_topic("state", &cfg), Some(Sender::StateSource { registered: vec!["lab-driver".into()] }));
    /// assert_eq!(Sender::of_topic("steal", &cfg), None); // the logger's own reading
    /// ```
    pub fn of_topic(topic: &str, cfg: &ControllerConfig) -> Option<Self> {
        Some(match topic {
            <StateSample as TopicSample>::TOPIC => Sender::StateSource { registered: cfg.state_nodes.clone() },
            <ValveSample as TopicSample>::TOPIC => Sender::ValveDriver,
            <CommandSample as TopicSample>::TOPIC
            | <TelemetrySample as TopicSample>::TOPIC
            | <ParamSample as TopicSample>::TOPIC
            | <ControlReply as TopicSample>::TOPIC => Sender::Controller,
            <ControlSample as TopicSample>::TOPIC => Sender::Operator { registered: cfg.control_nodes.clone() },
            <StallSample as TopicSample>::TOPIC => Sender::Sentinel,
            _ => return None,
        })
    }

    /// [`Sender::of_topic`] of `T`'s topic: every sample type has its sender.
    pub fn of<T: TopicSample>(cfg: &ControllerConfig) -> Self {
        Self::of_topic(T::TOPIC, cfg).expect("every TopicSample's topic is in Sender::of_topic")
    }

    /// Whether the node `name`, whose process is named `process`, is this sender for `fin`.
    ///
    /// ```
    /// use finstack_stack::origin::Sender;
    /// assert!(Sender::ValveDriver.is("fin-valve-0-11", "fin-valve", 4));
    /// // a stranger that named its node like the valve driver
    /// assert!(!Sender::ValveDriver.is("fin-valve-0", "iox2-service", 0));
    /// let states = Sender::StateSource { registered: vec!["lab-driver".into()] };
    /// assert!(states.is("fin-hw-0-11", "fin-hw", 3) && states.is("fin-plant-3", "fin-plant", 3));
    /// assert!(states.is("lab-driver", "python3", 3) && !states.is("fin-plant-4", "fin-plant", 3));
    /// let operator = Sender::Operator { registered: Vec::new() };
    /// assert!(operator.is("finstack-swap", "finstack", 0) && operator.is("fin-bridge", "fin-bridge", 0));
    /// // the stock CLI under the tool's node name
    /// assert!(!operator.is("finstack-swap", "iox2-service", 0));
    /// ```
    pub fn is(&self, name: &str, process: &str, fin: u32) -> bool {
        let role = |r: &str| serves_fin(name, r, fin) && process == r;
        match self {
            Sender::Controller => role(CONTROLLER),
            Sender::ValveDriver => role(VALVE_DRIVER),
            Sender::StateSource { registered } => role(PLANT) || role(HARDWARE) || registered.iter().any(|r| r == name),
            Sender::Sentinel => role(SENTINEL),
            Sender::Operator { registered } => {
                (name == OPERATOR_TOOL && process == COMMAND_LINE)
                    || (name == BRIDGE && process == BRIDGE)
                    || registered.iter().any(|r| r == name)
            }
        }
    }
}

/// Publishers whose owner was looked up (a new publisher is looked up once).
pub const KNOWN_PUBLISHERS: usize = 8;

/// The publishers of one of a fin's topics seen so far, and whether each is the sender the
/// reader takes samples from. Fixed-size: checking a known publisher allocates nothing.
#[derive(Debug)]
pub struct Origins {
    fin: u32,
    sender: Sender,
    known: [Option<(PublisherId, bool)>; KNOWN_PUBLISHERS],
    next: usize,
    lookups: u64,
    lookup_cost: SystemCalls,
}

impl Origins {
    /// Nothing known yet; samples of `fin` are taken from `sender` only.
    pub fn new(fin: u32, sender: Sender) -> Self {
        Self { fin, sender, known: [None; KNOWN_PUBLISHERS], next: 0, lookups: 0, lookup_cost: SystemCalls::default() }
    }

    /// Whether publisher `id` of `sub`'s topic belongs to the sender. A publisher seen for
    /// the first time is looked up in iceoryx2's registry (a peer change, like a restart or a
    /// stranger joining — not a per-cycle cost) and the answer remembered; a publisher whose
    /// node is already gone counts as foreign (its queued samples must not cost one look-up
    /// each).
    pub fn admits<T: TopicSample>(&mut self, id: PublisherId, sub: &TopicSubscriber<T>) -> bool {
        if let Some((_, ok)) = self.known.iter().flatten().find(|(p, _)| *p == id) {
            return *ok;
        }
        let (ok, cost) = count_system_calls(|| {
            sub.publisher_node(&id).is_some_and(|(name, pid)| self.sender.is(&name, &process_name(pid), self.fin))
        });
        self.lookup_cost.add(cost);
        self.lookups += 1;
        self.known[self.next % KNOWN_PUBLISHERS] = Some((id, ok));
        self.next += 1;
        ok
    }

    /// Looks up every publisher `sub`'s topic has now (before a loop starts, so that the loop
    /// finds them known).
    pub fn prime<T: TopicSample>(&mut self, sub: &TopicSubscriber<T>) {
        for id in sub.publisher_ids().into_iter().take(KNOWN_PUBLISHERS) {
            self.admits(id, sub);
        }
    }

    /// Publishers looked up so far.
    pub fn lookups(&self) -> u64 {
        self.lookups
    }

    /// System-allocator calls the look-ups made on a real-time thread (iceoryx2's registry
    /// reads): the documented peer-connect cost, counted apart from the loop's own.
    pub fn lookup_cost(&self) -> SystemCalls {
        self.lookup_cost
    }
}

/// The name of process `pid` (`/proc/<pid>/comm`, at most 15 bytes), or "" when it is gone.
fn process_name(pid: u32) -> String {
    std::fs::read_to_string(format!("/proc/{pid}/comm")).map(|s| s.trim_end().to_string()).unwrap_or_default()
}
