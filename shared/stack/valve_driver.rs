//! `fin-valve`: maps each command to the two proportional-valve channels and applies it
//! (DESIGN.md §2). Blocks on the command event (no polling); the watchdog vents both channels
//! when commands stop for `watchdog_periods` periods, flagged in its samples until commands
//! return; on shutdown it vents and says so.

use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::origin::{Origins, Sender};
use finstack_config::Config;
use finstack_model::valve_channels::{ValveChannels, Watchdog};
use finstack_rt::alloc::{RtAllocStats, SystemCalls};
use finstack_rt::evidence::{CycleEvidence, ThreadClock, ThreadTimes};
use finstack_rt::latency::{LatencyFigures, LatencyHistogram, Outlier, OutlierLog};
use finstack_rt::{now_ns, termination_requested, RtReport};
use finstack_wire::ipc::{Ipc, IpcError, TopicPublisher, TopicSubscriber};
use finstack_wire::samples::{valve_flags, CommandSample, ValveSample};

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
    /// `fin-controller-<id>`, or `fin-controller-<first>-<last>` of several fins with this
    /// one among them): counted, never applied, and they do not feed the watchdog.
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
    /// Several fins: each fin's own report (empty for one fin). The driver's `actuation`
    /// above is then per wake-up: the latest of the fins' outputs applied in it.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub fins: Vec<FinValveReport>,
    /// Allocator activity inside the loop (`None` when `RtAllocator` is not installed).
    #[serde(default)]
    pub loop_allocations: Option<RtAllocStats>,
    /// The peer-connect part of `loop_allocations`: identifying publishers that joined while
    /// the loop ran ([`crate::origin`]) and connecting subscribers inside publishes.
    #[serde(default)]
    pub peer_connect: SystemCalls,
}

/// One fin of a several-fin valve driver in `valve.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FinValveReport {
    /// Fin id.
    pub id: u32,
    /// The fin's counters.
    pub counters: ValveCounters,
    /// The fin's `actuation`.
    pub latency_ns: std::collections::BTreeMap<String, LatencyFigures>,
    /// Whether both of the fin's channels were vented when the driver stopped.
    pub vented_on_exit: bool,
    /// The fin's commands whose `actuation` exceeded the deadline.
    pub miss_events: Vec<Outlier>,
}

/// The valve driver of one fin (the driver process runs one per fin of its stack, see
/// [`ValveDrivers`]).
#[derive(Debug)]
pub struct ValveDriver {
    fin: u32,
    commands: TopicSubscriber<CommandSample>,
    publishers: Origins,
    output: TopicPublisher<ValveSample>,
    max_v: f64,
    deadline_ns: u64,
    source_id: u32,
    watchdog: Watchdog,
    tripped: bool,
    seq: u64,
    last: Option<CommandSample>,
    channels: ValveChannels,
    actuation: LatencyHistogram,
    miss_events: OutlierLog,
    /// `miss_events`' length at the start of this wake-up's step.
    mark: usize,
    counters: ValveCounters,
    sends_cost: SystemCalls,
}

impl ValveDriver {
    /// The driver of fin `id` on `ipc`'s node; `listening`: its command subscriber has a
    /// listener (the one fin of a group the process waits on).
    pub fn for_fin(cfg: &Config, ipc: &Ipc, id: u32, listening: bool) -> Result<Self, IpcError> {
        let period_ns = cfg.loop_.period_ns();
        let commands = if listening {
            ipc.subscriber_at::<CommandSample>(id, 64)?
        } else {
            ipc.quiet_subscriber_at::<CommandSample>(id, 64)?
        };
        Ok(Self {
            fin: id,
            commands,
            publishers: Origins::new(id, Sender::of::<CommandSample>(&cfg.controller)),
            output: ipc.publisher_at::<ValveSample>(id)?,
            max_v: cfg.valve.max_v,
            deadline_ns: cfg.loop_.deadline_ns(),
            source_id: cfg.valve.source_id,
            watchdog: Watchdog::new(u64::from(cfg.valve.watchdog_periods) * period_ns),
            tripped: false,
            seq: 0,
            last: None,
            channels: ValveChannels::VENTED,
            actuation: LatencyHistogram::new(),
            miss_events: OutlierLog::with_capacity(4096),
            mark: 0,
            counters: ValveCounters::default(),
            sends_cost: SystemCalls::default(),
        })
    }

    /// Applies the newest pending command of the fin's controller, or runs the watchdog when
    /// there is none. Commands of any other publisher are counted and dropped. Returns the
    /// `actuation` of the command applied, if one was (and it was a cycle's, not a stand-in).
    pub fn step(&mut self) -> Result<Option<u64>, IpcError> {
        self.mark = self.miss_events.len();
        // The newest command wins, except that a lockstep-stall hold never supersedes a real
        // command of the same wake-up: it only stands in while no cycle could run, and the
        // lockstep plant steps on the real one.
        let (mut newest, mut newest_stall): (Option<CommandSample>, Option<CommandSample>) = (None, None);
        let (mut n, mut foreign) = (0u64, 0u64);
        let (publishers, commands) = (&mut self.publishers, &self.commands);
        commands.drain_with_origin(|origin, c| {
            if !publishers.admits(origin, commands) {
                foreign += 1;
            } else {
                n += 1;
                if c.flags & finstack_wire::samples::command_flags::LOCKSTEP_STALL != 0 {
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
                return Ok(self.apply(c));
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
        Ok(None)
    }

    /// When the watchdog next needs a look, ns (`None`: it has tripped, or no command came yet).
    fn watchdog_due_ns(&self) -> Option<u64> {
        self.watchdog.deadline_ns().filter(|_| !self.tripped)
    }

    fn apply(&mut self, c: CommandSample) -> Option<u64> {
        let mut flags = valve_flags::FROM_COMMAND;
        if c.flags & finstack_wire::samples::command_flags::LOCKSTEP_STALL != 0 {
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
            return None;
        }
        let actuation = applied_ns.saturating_sub(c.release_ns);
        self.actuation.record(actuation);
        if actuation > self.deadline_ns {
            self.counters.misses += 1;
            self.miss_events.push(Outlier::new(c.k, c.release_ns, actuation).with_evidence(woken_by(&c)));
        }
        Some(actuation)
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
        // iceoryx2 0.10 connects a subscriber that joined since the last publish inside it (and
        // its notifier collects the new listener set): the peer-connect cost, counted apart.
        let (sent, cost) = finstack_rt::alloc::count_system_calls(|| self.output.publish(sample));
        self.sends_cost.add(cost);
        match sent {
            Ok(_) => self.counters.samples_published += 1,
            Err(_) => self.counters.publish_errors += 1,
        }
    }

    /// The peer-connect part of the loop's allocator calls: identifying new publishers of
    /// commands, and connecting new subscribers inside publishes.
    fn peer_connect(&self) -> SystemCalls {
        let mut c = self.publishers.lookup_cost();
        c.add(self.sends_cost);
        c
    }

    /// The `actuation` histogram.
    pub fn actuation(&self) -> &LatencyHistogram {
        &self.actuation
    }

    /// The report of the run so far.
    pub fn report(&self, rt: RtReport) -> ValveReport {
        let f = self.fin_report();
        ValveReport {
            rt,
            counters: f.counters,
            latency_ns: f.latency_ns,
            vented_on_exit: f.vented_on_exit,
            miss_events: f.miss_events,
            fins: Vec::new(),
            loop_allocations: finstack_rt::alloc::stats(),
            peer_connect: self.peer_connect(),
        }
    }

    fn fin_report(&self) -> FinValveReport {
        let mut latency_ns = std::collections::BTreeMap::new();
        latency_ns.insert("actuation".to_string(), self.actuation.figures());
        FinValveReport {
            id: self.fin,
            counters: self.counters,
            latency_ns,
            vented_on_exit: self.channels == ValveChannels::VENTED,
            miss_events: self.miss_events.events().to_vec(),
        }
    }
}

/// A miss's evidence until the wake-up's clocks are read: when its command was written, the
/// earliest its event could have woken the driver.
fn woken_by(c: &CommandSample) -> CycleEvidence {
    CycleEvidence { woken_by_ns: c.written_ns, ..CycleEvidence::default() }
}

/// `fin-valve` for the fins of its stack: one [`ValveDriver`] per fin, each with its own
/// watchdog, in one process that blocks on its first fin's command event (the controller
/// sends every fin's command before it notifies any), so that it wakes once per release.
#[derive(Debug)]
pub struct ValveDrivers {
    fins: Vec<ValveDriver>,
    period_ns: u64,
    deadline_ns: u64,
    /// Per wake-up with applied commands: the latest `actuation` among them.
    actuation: LatencyHistogram,
    miss_events: OutlierLog,
    /// `miss_events`' length at the start of this wake-up's step.
    mark: usize,
    misses: u64,
}

impl ValveDrivers {
    /// The drivers of every fin of `cfg` on `ipc`'s node.
    pub fn new(cfg: &Config, ipc: &Ipc) -> Result<Self, IpcError> {
        let fins = cfg
            .fin_ids()
            .into_iter()
            .enumerate()
            .map(|(i, id)| ValveDriver::for_fin(cfg, ipc, id, i == 0))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            fins,
            period_ns: cfg.loop_.period_ns(),
            deadline_ns: cfg.loop_.deadline_ns(),
            actuation: LatencyHistogram::new(),
            miss_events: OutlierLog::with_capacity(4096),
            mark: 0,
            misses: 0,
        })
    }

    /// The peer-connect part of the loop's allocator calls, over every fin.
    fn peer_connect(&self) -> SystemCalls {
        let mut c = SystemCalls::default();
        self.fins.iter().for_each(|f| c.add(f.peer_connect()));
        c
    }

    /// Runs until SIGINT/SIGTERM, then vents every fin. The publishers already on the command
    /// topics are identified before the loop; the loop itself runs as real-time for the
    /// allocator (its system-allocator calls are counted: the claim is 0).
    pub fn run(&mut self) -> Result<(), IpcError> {
        for f in &mut self.fins {
            f.publishers.prime(&f.commands);
        }
        // opened on the loop's thread, before the loop: its schedstat file is this thread's
        let clock = ThreadClock::for_current_thread();
        finstack_rt::alloc::enter_rt();
        let result = self.run_loop(&clock);
        finstack_rt::alloc::leave_rt();
        result
    }

    /// Blocks on the first fin's command event (or the next watchdog's due time) and steps,
    /// reading the thread's clocks before it blocks, when it wakes and when the step is
    /// done: each actuation miss carries where its hop's time went (two reads per wake-up,
    /// the one before blocking being the last one's end).
    fn run_loop(&mut self, clock: &ThreadClock) -> Result<(), IpcError> {
        let mut before = clock.read();
        while !termination_requested() {
            let now = now_ns();
            let due = self.fins.iter().filter_map(ValveDriver::watchdog_due_ns).min();
            let wait_ns = due.map_or(self.period_ns, |d| d.saturating_sub(now).clamp(100_000, self.period_ns));
            self.fins[0].commands.wait(Duration::from_nanos(wait_ns))?;
            let wake = clock.read();
            self.step()?;
            let done = clock.read();
            self.add_evidence(&before, &wake, &done);
            before = done;
        }
        for f in &mut self.fins {
            f.vent(valve_flags::SHUTDOWN_VENTED);
        }
        Ok(())
    }

    /// One wake-up: every fin's step.
    pub fn step(&mut self) -> Result<(), IpcError> {
        self.mark = self.miss_events.len();
        let mut latest: Option<(u64, CommandSample)> = None;
        for f in &mut self.fins {
            if let Some(a) = f.step()? {
                let c = f.last.expect("a command was applied");
                if latest.is_none_or(|(l, _)| a > l) {
                    latest = Some((a, c));
                }
            }
        }
        if let Some((a, c)) = latest {
            self.actuation.record(a);
            if a > self.deadline_ns {
                self.misses += 1;
                self.miss_events.push(Outlier::new(c.k, c.release_ns, a).with_evidence(woken_by(&c)));
            }
        }
        Ok(())
    }

    /// Completes the evidence of the misses this wake-up logged (each holds its command's
    /// write time): the thread's clocks `before` it blocked, at the `wake`-up and when `done`.
    fn add_evidence(&mut self, before: &ThreadTimes, wake: &ThreadTimes, done: &ThreadTimes) {
        let add = |o: &mut Outlier| o.evidence = CycleEvidence::woken(o.evidence.woken_by_ns, before, wake, done);
        self.miss_events.amend_from(self.mark, add);
        for f in &mut self.fins {
            f.miss_events.amend_from(f.mark, add);
        }
    }

    /// The `actuation` histogram: the fin's for one fin, per wake-up for several.
    pub fn actuation(&self) -> &LatencyHistogram {
        match self.fins.as_slice() {
            [one] => one.actuation(),
            _ => &self.actuation,
        }
    }

    /// The report of the run so far: for one fin its own, for several the sum of their
    /// counters (misses per wake-up) with each fin's report in `fins`.
    pub fn report(&self, rt: RtReport) -> ValveReport {
        if let [one] = self.fins.as_slice() {
            return one.report(rt);
        }
        let fins: Vec<FinValveReport> = self.fins.iter().map(ValveDriver::fin_report).collect();
        let mut counters = ValveCounters::default();
        for f in &fins {
            let c = &f.counters;
            counters.commands += c.commands;
            counters.applied += c.applied;
            counters.superseded += c.superseded;
            counters.watchdog_trips += c.watchdog_trips;
            counters.watchdog_vent_samples += c.watchdog_vent_samples;
            counters.rejected += c.rejected;
            counters.foreign_publisher += c.foreign_publisher;
            counters.clamped += c.clamped;
            counters.publish_errors += c.publish_errors;
            counters.samples_published += c.samples_published;
        }
        counters.misses = self.misses;
        let mut latency_ns = std::collections::BTreeMap::new();
        latency_ns.insert("actuation".to_string(), self.actuation.figures());
        ValveReport {
            rt,
            counters,
            latency_ns,
            vented_on_exit: fins.iter().all(|f| f.vented_on_exit),
            miss_events: self.miss_events.events().to_vec(),
            fins,
            loop_allocations: finstack_rt::alloc::stats(),
            peer_connect: self.peer_connect(),
        }
    }
}
