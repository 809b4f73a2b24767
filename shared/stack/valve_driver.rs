//! `fin-valve`: maps each command to the two proportional-valve channels and applies it
//! (DESIGN.md §2). Blocks on the command event (no polling); the watchdog vents both channels
//! when commands stop for `watchdog_periods` periods, flagged in its samples until commands
//! return; on shutdown it vents and says so.

use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::config::Config;
use crate::model::valve_channels::{ValveChannels, Watchdog};
use crate::rt::latency::{LatencyFigures, LatencyHistogram, Outlier, OutlierLog};
use crate::rt::{now_ns, termination_requested, RtReport};
use crate::wire::ipc::{Ipc, IpcError, PublisherId, TopicPublisher, TopicSubscriber};
use crate::wire::samples::{valve_flags, CommandSample, ValveSample};

/// Counters of one valve-driver run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ValveCounters {
    /// Commands received.
    pub commands: u64,
    /// Commands applied (the newest of each wake-up).
    pub applied: u64,
    /// Commands superseded by a newer one before they could be applied.
    pub superseded: u64,
    /// Commands whose `actuation` exceeded the deadline.
    pub misses: u64,
    /// Times the watchdog tripped.
    pub watchdog_trips: u64,
    /// Vent samples published by the watchdog.
    pub watchdog_vent_samples: u64,
    /// Non-finite commands rejected.
    pub rejected: u64,
    /// Commands from a publisher that is not this fin's controller (`finstack`'s node
    /// `fin-controller-<id>`): counted, never applied, and they do not feed the watchdog.
    pub foreign_publisher: u64,
    /// Commands clamped to the valve range.
    pub clamped: u64,
    /// Failed publishes.
    pub publish_errors: u64,
    /// Valve samples published: applied commands, watchdog vents and the shutdown vent
    /// (what a complete recording of `valve` holds).
    #[serde(default)]
    pub samples_published: u64,
}

/// What `fin-valve` writes to `valve.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ValveReport {
    /// Scheduling obtained.
    pub rt: RtReport,
    /// Counters.
    pub counters: ValveCounters,
    /// `actuation` = valve output applied − t_k.
    pub latency_ns: std::collections::BTreeMap<String, LatencyFigures>,
    /// Whether both channels were vented when the driver stopped.
    pub vented_on_exit: bool,
    /// Commands whose `actuation` exceeded the deadline (k, release, actuation).
    pub miss_events: Vec<Outlier>,
}

/// Command publishers whose owner was looked up (a new publisher is looked up once).
pub const KNOWN_PUBLISHERS: usize = 8;

/// The publishers of `fin/<id>/command` seen so far and whether each is the fin's controller.
#[derive(Debug)]
struct Publishers {
    controller_node: String,
    known: [Option<(PublisherId, bool)>; KNOWN_PUBLISHERS],
    next: usize,
}

impl Publishers {
    /// Whether publisher `id` belongs to the fin's controller. A publisher seen for the first
    /// time is looked up in iceoryx2's registry (a peer change, like a restart or a stranger
    /// joining — not a per-cycle cost); the answer is remembered.
    fn is_controller(&mut self, id: PublisherId, commands: &TopicSubscriber<CommandSample>) -> bool {
        if let Some((_, ok)) = self.known.iter().flatten().find(|(p, _)| *p == id) {
            return *ok;
        }
        // A publisher already gone is remembered as foreign too: its queued samples must not
        // cost one registry look-up each.
        let ok = commands.publisher_node_name(&id).is_some_and(|name| name == self.controller_node);
        self.known[self.next % KNOWN_PUBLISHERS] = Some((id, ok));
        self.next += 1;
        ok
    }
}

/// The valve driver.
#[derive(Debug)]
pub struct ValveDriver {
    commands: TopicSubscriber<CommandSample>,
    publishers: Publishers,
    output: TopicPublisher<ValveSample>,
    max_v: f64,
    period_ns: u64,
    deadline_ns: u64,
    source_id: u32,
    watchdog: Watchdog,
    tripped: bool,
    seq: u64,
    last: Option<CommandSample>,
    channels: ValveChannels,
    actuation: LatencyHistogram,
    miss_events: OutlierLog,
    counters: ValveCounters,
}

impl ValveDriver {
    /// Opens the ports on `ipc` and sets up the driver for `cfg`.
    pub fn new(cfg: &Config, ipc: &Ipc) -> Result<Self, IpcError> {
        let period_ns = cfg.loop_.period_ns();
        Ok(Self {
            commands: ipc.subscriber::<CommandSample>(64)?,
            publishers: Publishers {
                controller_node: crate::stack::controller::node_name(ipc.fin_id()),
                known: [None; KNOWN_PUBLISHERS],
                next: 0,
            },
            output: ipc.publisher::<ValveSample>()?,
            max_v: cfg.valve.max_v,
            period_ns,
            deadline_ns: cfg.loop_.deadline_ns(),
            source_id: cfg.valve.source_id,
            watchdog: Watchdog::new(u64::from(cfg.valve.watchdog_periods) * period_ns),
            tripped: false,
            seq: 0,
            last: None,
            channels: ValveChannels::VENTED,
            actuation: LatencyHistogram::new(),
            miss_events: OutlierLog::with_capacity(4096),
            counters: ValveCounters::default(),
        })
    }

    /// Runs until SIGINT/SIGTERM, then vents.
    pub fn run(&mut self) -> Result<(), IpcError> {
        while !termination_requested() {
            let now = now_ns();
            let wait_ns = match self.watchdog.deadline_ns() {
                Some(d) if !self.tripped => d.saturating_sub(now).clamp(100_000, self.period_ns),
                _ => self.period_ns,
            };
            self.commands.wait(Duration::from_nanos(wait_ns))?;
            self.step()?;
        }
        self.vent(valve_flags::SHUTDOWN_VENTED);
        Ok(())
    }

    /// Applies the newest pending command of the fin's controller, or runs the watchdog when
    /// there is none. Commands of any other publisher are counted and dropped.
    pub fn step(&mut self) -> Result<(), IpcError> {
        // The newest command wins, except that a lockstep-stall hold never supersedes a real
        // command of the same wake-up: it only stands in while no cycle could run, and the
        // lockstep plant steps on the real one.
        let (mut newest, mut newest_stall): (Option<CommandSample>, Option<CommandSample>) = (None, None);
        let (mut n, mut foreign) = (0u64, 0u64);
        let (publishers, commands) = (&mut self.publishers, &self.commands);
        commands.drain_with_origin(|origin, c| {
            if !publishers.is_controller(origin, commands) {
                foreign += 1;
            } else {
                n += 1;
                if c.flags & crate::wire::samples::command_flags::LOCKSTEP_STALL != 0 {
                    newest_stall = Some(c);
                } else {
                    newest = Some(c);
                }
            }
        })?;
        let newest = newest.or(newest_stall);
        self.counters.commands += n;
        self.counters.foreign_publisher += foreign;
        match newest {
            Some(c) => {
                self.counters.superseded += n - 1;
                self.apply(c);
            }
            None if self.watchdog.expired(now_ns()) => {
                if !self.tripped {
                    self.counters.watchdog_trips += 1;
                    self.tripped = true;
                }
                self.counters.watchdog_vent_samples += 1;
                self.vent(valve_flags::WATCHDOG_VENTED);
            }
            None => {}
        }
        Ok(())
    }

    fn apply(&mut self, c: CommandSample) {
        let mut flags = valve_flags::FROM_COMMAND;
        if c.flags & crate::wire::samples::command_flags::LOCKSTEP_STALL != 0 {
            flags |= valve_flags::LOCKSTEP_STALL;
        }
        if !c.u_v.is_finite() {
            flags |= valve_flags::REJECTED_COMMAND;
            self.counters.rejected += 1;
        } else if c.u_v.abs() > self.max_v {
            flags |= valve_flags::CLAMPED;
            self.counters.clamped += 1;
        }
        self.channels = ValveChannels::from_command(c.u_v, self.max_v);
        self.tripped = false;
        let applied_ns = now_ns();
        self.watchdog.feed(applied_ns);
        self.last = Some(c);
        self.publish(c.k, c.release_ns, applied_ns, c.u_v, flags);
        self.counters.applied += 1;
        if flags & valve_flags::LOCKSTEP_STALL != 0 {
            // A stand-in for a cycle that could not run yet: `actuation` is measured per cycle.
            return;
        }
        let actuation = applied_ns.saturating_sub(c.release_ns);
        self.actuation.record(actuation);
        if actuation > self.deadline_ns {
            self.counters.misses += 1;
            self.miss_events.push(Outlier { k: c.k, release_ns: c.release_ns, value_ns: actuation });
        }
    }

    /// Both channels to 0 V, published with `flag`.
    fn vent(&mut self, flag: u32) {
        self.channels = ValveChannels::VENTED;
        let (k, release, u) = self.last.map_or((0, 0, 0.0), |c| (c.k, c.release_ns, c.u_v));
        self.publish(k, release, now_ns(), u, flag);
    }

    /// Publishes the channels as applied; a failed send is counted, not fatal (the next
    /// command or vent publishes again).
    fn publish(&mut self, command_k: u64, release_ns: u64, applied_ns: u64, u_cmd_v: f64, flags: u32) {
        let sample = ValveSample {
            seq: self.seq,
            command_k,
            release_ns,
            applied_ns,
            lower_v: self.channels.lower_v,
            upper_v: self.channels.upper_v,
            u_cmd_v,
            source_id: self.source_id,
            flags,
        };
        self.seq += 1;
        match self.output.publish(sample) {
            Ok(_) => self.counters.samples_published += 1,
            Err(_) => self.counters.publish_errors += 1,
        }
    }

    /// The `actuation` histogram.
    pub fn actuation(&self) -> &LatencyHistogram {
        &self.actuation
    }

    /// The report of the run so far.
    pub fn report(&self, rt: RtReport) -> ValveReport {
        let mut latency_ns = std::collections::BTreeMap::new();
        latency_ns.insert("actuation".to_string(), self.actuation.figures());
        ValveReport {
            rt,
            counters: self.counters,
            latency_ns,
            vented_on_exit: self.channels == ValveChannels::VENTED,
            miss_events: self.miss_events.events().to_vec(),
        }
    }
}
