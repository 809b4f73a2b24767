// Long file: the Zenoh bridge is one process, its forwarding thread and its guarded control path, which read best together.
//! `fin-bridge`: the stack on Zenoh (DESIGN.md §8, "Across machines").
//!
//! An ordinary iceoryx2 subscriber of every topic of every fin (`cfg.fin_ids()`) and of the
//! sentinels' `host/<core>/stall`, on the io core at SCHED_OTHER. Every `poll` it drains them
//! and hands each sample, encoded exactly as the recording's MCAP message
//! ([`finstack_wire::encoding::encode_json`]), to a bounded queue; a second thread puts the
//! queue on Zenoh under [`Keys`] (`<ns>/fin/<id>/<topic>`, `<ns>/host/<core>/stall`). When the
//! network is slower than the stack the queue drops its **oldest** sample and counts it: the
//! stack never waits for the bridge, and the bridge's iceoryx2 buffers (safe overflow) never
//! hold a publisher back either; a sample iceoryx2 overwrote before the bridge drained it is
//! counted as `lost_ipc` from the sequence numbers.
//!
//! **Remote control.** `finstack swap --connect` and `finstack set --connect` send its request as a Zenoh query on
//! `<ns>/fin/<id>/control` (a put there is treated alike, without an answer). Without
//! `--allow-control` every such request is refused (the query gets an error naming the flag)
//! and counted in `control.refused`; with it, the bridge publishes it on the fin's iceoryx2
//! `fin/<id>/control` and answers the query with the controller's `ControlReply`.
//!
//! Its counters go to `bridge.json` in the run directory (rewritten every second and at the
//! end) and on `<ns>/bridge/status`.

use std::collections::{BTreeMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use zenoh::Wait;

use finstack_config::Config;
use finstack_rt::{now_ns, termination_requested};
use finstack_wire::encoding::encode_json as encode_message;
use finstack_wire::ipc::{
    Ipc, IpcError, PublisherId, TopicPublisher, TopicSample, TopicSubscriber, MAX_SUBSCRIBER_BUFFER,
};
use finstack_wire::samples::{
    CommandSample, ControlReply, ControlSample, ParamSample, StallSample, StateSample, TelemetrySample, ValveSample,
};
use finstack_wire::zenoh::{open_session, session_err, Endpoint, Keys, Side, ZenohError};

/// The report file in the run directory.
pub const REPORT_FILE: &str = "bridge.json";
/// iceoryx2 node name of the bridge.
pub const NODE_NAME: &str = crate::origin::BRIDGE;
/// How long a remote control request waits for the controller's answer.
pub const CONTROL_TIMEOUT: Duration = Duration::from_secs(2);

/// The bridge's own options (`finstack service bridge`, `fin-bridge`; `finstack run --bridge …`
/// passes them on).
#[derive(Debug, Clone, Default, clap::Args)]
pub struct BridgeArgs {
    /// Zenoh endpoint to listen on, `tcp/<addr>:<port>` or `tls/<addr>:<port>` (e.g.
    /// tcp/127.0.0.1:7447). The bridge connects nowhere itself.
    #[arg(long, value_name = "ENDPOINT")]
    pub listen: Option<Endpoint>,
    /// Key namespace: keys are `<NS>/fin/<id>/<topic>` (default `finstack`).
    #[arg(long, value_name = "NS")]
    pub namespace: Option<String>,
    /// Forward remote control requests (`finstack swap --connect`) to the controller; without
    /// it they are refused and counted.
    #[arg(long)]
    pub allow_control: bool,
    /// A Zenoh config file (JSON5) as the base, e.g. with the TLS certificates
    /// (`transport.link.tls`); endpoints and scouting are set over it.
    #[arg(long, value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
    /// Turn Zenoh's multicast and gossip scouting on (off by default: only the endpoint given
    /// is ever used).
    #[arg(long)]
    pub zenoh_scouting: bool,
    /// Samples the bridge may hold for the network before it drops the oldest.
    #[arg(long, default_value_t = 4096, value_parser = clap::value_parser!(u32).range(1..=1_000_000))]
    pub queue: u32,
    /// How often the bridge drains its iceoryx2 subscribers, µs.
    #[arg(long, default_value_t = 1000, value_parser = clap::value_parser!(u32).range(100..=100_000))]
    pub poll_us: u32,
}

impl BridgeArgs {
    /// The command-line form of these options (what the launcher passes to `finstack service
    /// bridge`).
    pub fn to_args(&self) -> Vec<String> {
        let mut v = Vec::new();
        if let Some(ep) = &self.listen {
            v.extend(["--listen".to_string(), ep.to_string()]);
        }
        if let Some(ns) = &self.namespace {
            v.extend(["--namespace".to_string(), ns.clone()]);
        }
        if self.allow_control {
            v.push("--allow-control".into());
        }
        if let Some(p) = &self.zenoh_config {
            v.extend(["--zenoh-config".to_string(), p.display().to_string()]);
        }
        if self.zenoh_scouting {
            v.push("--zenoh-scouting".into());
        }
        v.extend(["--queue".to_string(), self.queue.to_string(), "--poll-us".to_string(), self.poll_us.to_string()]);
        v
    }

    /// The key space of `--namespace`.
    pub fn keys(&self) -> Result<Keys, ZenohError> {
        self.namespace.as_deref().map_or_else(|| Ok(Keys::default()), Keys::new)
    }
}

/// Why the bridge could not run.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum BridgeError {
    /// No `--listen` endpoint.
    #[error("--listen is required: the Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447")]
    NoEndpoint,
    /// iceoryx2 failed.
    #[error(transparent)]
    Ipc(#[from] IpcError),
    /// Zenoh failed.
    #[error(transparent)]
    Zenoh(#[from] ZenohError),
}

/// One key's counters.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct KeyCounts {
    /// Samples drained from iceoryx2.
    pub received: u64,
    /// Samples put on Zenoh.
    pub forwarded: u64,
    /// Samples dropped from the full queue (the oldest went).
    pub dropped: u64,
    /// Samples iceoryx2 overwrote before the bridge drained them (sequence gaps).
    pub lost_ipc: u64,
}

/// Remote control requests.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ControlCounts {
    /// Requests refused because the bridge was started without `--allow-control`.
    pub refused: u64,
    /// Requests that were no `ControlSample` JSON, or named a fin this stack does not have.
    pub invalid: u64,
    /// Requests published to a controller.
    pub forwarded: u64,
    /// Forwarded queries answered with the controller's reply.
    pub answered: u64,
    /// Forwarded queries the controller did not answer in time.
    pub timed_out: u64,
}

/// `bridge.json`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct BridgeReport {
    /// The endpoint listened on.
    pub endpoint: String,
    /// The key namespace.
    pub namespace: String,
    /// Whether remote control is forwarded.
    pub allow_control: bool,
    /// The fins bridged.
    pub fins: Vec<u32>,
    /// The queue's capacity, samples.
    pub queue_capacity: u32,
    /// The most samples the queue held at once.
    pub queue_high_water: u64,
    /// key → counters.
    pub keys: BTreeMap<String, KeyCounts>,
    /// Sums over `keys`.
    pub total: KeyCounts,
    /// Remote control.
    pub control: ControlCounts,
    /// CPU time of the whole process (every thread, Zenoh's included), s.
    pub cpu_s: f64,
    /// Wall time since the bridge started, s.
    pub wall_s: f64,
    /// Scheduling obtained.
    pub rt: Option<finstack_rt::RtReport>,
    /// The bridge stopped cleanly (false in the once-a-second checkpoints).
    pub finished: bool,
}

/// The samples in flight to Zenoh: (key index, payload).
struct Queue {
    items: Mutex<VecDeque<(usize, Vec<u8>)>>,
    ready: Condvar,
    stop: AtomicBool,
}

struct KeyState {
    key: String,
    /// Written by the publishing thread.
    forwarded: Arc<AtomicU64>,
    received: u64,
    dropped: u64,
    lost_ipc: u64,
    /// (publisher, last sequence number) per producer instance.
    last_seq: Vec<(PublisherId, u64)>,
}

struct FinPorts {
    fin: u32,
    state: (TopicSubscriber<StateSample>, usize),
    command: (TopicSubscriber<CommandSample>, usize),
    valve: (TopicSubscriber<ValveSample>, usize),
    telemetry: (TopicSubscriber<TelemetrySample>, usize),
    params: (TopicSubscriber<ParamSample>, usize),
    control: (TopicSubscriber<ControlSample>, usize),
    control_reply: (TopicSubscriber<ControlReply>, usize),
    /// Only with `--allow-control`.
    control_out: Option<TopicPublisher<ControlSample>>,
    _ipc: Ipc,
}

struct PendingQuery {
    query: zenoh::query::Query,
    fin: u32,
    request_id: u64,
    deadline: Instant,
}

/// The running bridge.
pub struct Bridge {
    fins: Vec<FinPorts>,
    stalls: Vec<(TopicSubscriber<StallSample>, usize)>,
    _host_ipc: Option<Ipc>,
    keys: Vec<KeyState>,
    queue: Arc<Queue>,
    capacity: usize,
    high_water: u64,
    session: zenoh::Session,
    queryable: zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<zenoh::query::Query>>,
    control_puts: zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    status: zenoh::pubsub::Publisher<'static>,
    pending: Vec<PendingQuery>,
    control_seq: u64,
    key_space: Keys,
    report: BridgeReport,
    started: Instant,
    poll: Duration,
    publisher_thread: Option<std::thread::JoinHandle<()>>,
}

fn add_key(keys: &mut Vec<KeyState>, key: String) -> usize {
    keys.push(KeyState {
        key,
        forwarded: Arc::new(AtomicU64::new(0)),
        received: 0,
        dropped: 0,
        lost_ipc: 0,
        last_seq: Vec::new(),
    });
    keys.len() - 1
}

impl Bridge {
    /// Opens every subscription (and, with `--allow-control`, each fin's control publisher),
    /// the Zenoh session listening on `args.listen`, its publishers, the control queryable,
    /// and starts the publishing thread.
    pub fn new(cfg: &Config, args: &BridgeArgs) -> Result<Self, BridgeError> {
        let endpoint = args.listen.as_ref().ok_or(BridgeError::NoEndpoint)?;
        let key_space = args.keys()?;
        let mut keys = Vec::new();
        let mut fins = Vec::new();
        for fin in cfg.fin_ids() {
            let ipc = Ipc::open(&cfg.ipc.prefix, NODE_NAME, fin)?;
            let mut k = |topic: &str| add_key(&mut keys, key_space.fin(fin, topic));
            let state = k(StateSample::TOPIC);
            let command = k(CommandSample::TOPIC);
            let valve = k(ValveSample::TOPIC);
            let telemetry = k(TelemetrySample::TOPIC);
            let params = k(ParamSample::TOPIC);
            let control = k(ControlSample::TOPIC);
            let control_reply = k(ControlReply::TOPIC);
            let buf = MAX_SUBSCRIBER_BUFFER;
            fins.push(FinPorts {
                fin,
                state: (ipc.subscriber(buf)?, state),
                command: (ipc.subscriber(buf)?, command),
                valve: (ipc.subscriber(buf)?, valve),
                telemetry: (ipc.subscriber(buf)?, telemetry),
                params: (ipc.subscriber(64)?, params),
                control: (ipc.subscriber(64)?, control),
                control_reply: (ipc.subscriber(64)?, control_reply),
                control_out: if args.allow_control { Some(ipc.publisher()?) } else { None },
                _ipc: ipc,
            });
        }
        let mut stalls = Vec::new();
        let host_ipc = if cfg.sentinel.enabled {
            let ipc = Ipc::open(&cfg.ipc.prefix, NODE_NAME, cfg.fin.id)?;
            for core in cfg.rt.stack_cores() {
                let idx = add_key(&mut keys, key_space.host(core as u32, StallSample::TOPIC));
                stalls.push((ipc.subscriber_at(core as u32, MAX_SUBSCRIBER_BUFFER)?, idx));
            }
            Some(ipc)
        } else {
            None
        };
        let session = open_session(Side::Listen, endpoint, args.zenoh_config.as_deref(), args.zenoh_scouting)?;
        let mut publishers = Vec::new();
        for k in &keys {
            let p = session
                .declare_publisher(k.key.clone())
                .congestion_control(zenoh::qos::CongestionControl::Block)
                .express(true)
                // never back to the bridge's own control subscriber (its `control` key is one)
                .allowed_destination(zenoh::sample::Locality::Remote)
                .wait()
                .map_err(session_err("declare a publisher"))?;
            publishers.push(p);
        }
        let status =
            session.declare_publisher(key_space.status()).wait().map_err(session_err("declare a publisher"))?;
        let control_key = key_space.every_fin(ControlSample::TOPIC);
        // Requests come from elsewhere only: the bridge republishes the stack's own control
        // samples under the same key.
        let queryable = session
            .declare_queryable(control_key.clone())
            .allowed_origin(zenoh::sample::Locality::Remote)
            .wait()
            .map_err(session_err("declare the control queryable"))?;
        let control_puts = session
            .declare_subscriber(control_key)
            .allowed_origin(zenoh::sample::Locality::Remote)
            .wait()
            .map_err(session_err("declare the control subscriber"))?;
        let queue =
            Arc::new(Queue { items: Mutex::new(VecDeque::new()), ready: Condvar::new(), stop: AtomicBool::new(false) });
        let counters: Vec<Arc<AtomicU64>> = keys.iter().map(|k| k.forwarded.clone()).collect();
        let q = queue.clone();
        let publisher_thread = std::thread::Builder::new()
            .name("bridge-put".into())
            .spawn(move || publish_loop(&q, &publishers, &counters))
            .expect("spawn the publishing thread");
        let report = BridgeReport {
            endpoint: endpoint.to_string(),
            namespace: key_space.namespace().to_string(),
            allow_control: args.allow_control,
            fins: cfg.fin_ids(),
            queue_capacity: args.queue,
            ..BridgeReport::default()
        };
        Ok(Self {
            fins,
            stalls,
            _host_ipc: host_ipc,
            keys,
            queue,
            capacity: args.queue as usize,
            high_water: 0,
            session,
            queryable,
            control_puts,
            status,
            pending: Vec::new(),
            control_seq: 0,
            key_space,
            report,
            started: Instant::now(),
            poll: Duration::from_micros(u64::from(args.poll_us)),
            publisher_thread: Some(publisher_thread),
        })
    }

    /// Bridges until SIGINT/SIGTERM, writing `bridge.json` into `out` every second; returns
    /// the final report (also written).
    pub fn run(mut self, out: &Path, rt: Option<finstack_rt::RtReport>) -> Result<BridgeReport, BridgeError> {
        self.report.rt = rt;
        let mut last_report = Instant::now();
        while !termination_requested() {
            std::thread::sleep(self.poll);
            self.drain()?;
            self.control()?;
            if last_report.elapsed() >= Duration::from_secs(1) {
                self.checkpoint(out, false);
                last_report = Instant::now();
            }
        }
        self.drain()?;
        // let the publishing thread empty the queue (briefly: the network may be gone)
        let end = Instant::now() + Duration::from_millis(500);
        while Instant::now() < end && !self.queue.items.lock().expect("queue lock").is_empty() {
            std::thread::sleep(Duration::from_millis(5));
        }
        self.queue.stop.store(true, Ordering::Relaxed);
        self.queue.ready.notify_all();
        if let Some(t) = self.publisher_thread.take() {
            let _ = t.join();
        }
        for p in self.pending.drain(..) {
            let _ = p.query.reply_err("the bridge is stopping").wait();
        }
        self.checkpoint(out, true);
        Ok(self.report)
    }

    fn push(&mut self, idx: usize, bytes: Vec<u8>) {
        let mut q = self.queue.items.lock().expect("queue lock");
        if q.len() >= self.capacity {
            if let Some((old, _)) = q.pop_front() {
                self.keys[old].dropped += 1;
            }
        }
        q.push_back((idx, bytes));
        self.high_water = self.high_water.max(q.len() as u64);
        drop(q);
        self.queue.ready.notify_one();
    }

    /// Drains every subscription once into the queue.
    pub fn drain(&mut self) -> Result<(), BridgeError> {
        let mut batch: Vec<(usize, PublisherId, u64, Vec<u8>)> = Vec::new();
        let mut replies: Vec<(u32, ControlReply)> = Vec::new();
        for f in &self.fins {
            take(&f.state, &mut batch, |s| s.seq)?;
            take(&f.command, &mut batch, |s| s.seq)?;
            take(&f.valve, &mut batch, |s| s.seq)?;
            take(&f.telemetry, &mut batch, |s| s.seq)?;
            take(&f.params, &mut batch, |s| s.seq)?;
            take(&f.control, &mut batch, |s| s.seq)?;
            let (sub, idx) = &f.control_reply;
            sub.drain_with_origin(|p, s| {
                replies.push((f.fin, s));
                batch.push((*idx, p, s.seq, encode_message(&s)));
            })?;
        }
        for s in &self.stalls {
            take(s, &mut batch, |s| s.seq)?;
        }
        for (idx, publisher, seq, bytes) in batch {
            let k = &mut self.keys[idx];
            k.received += 1;
            match k.last_seq.iter_mut().find(|(p, _)| *p == publisher) {
                Some((_, last)) => {
                    if seq > *last + 1 {
                        k.lost_ipc += seq - *last - 1;
                    }
                    *last = seq;
                }
                None => k.last_seq.push((publisher, seq)),
            }
            self.push(idx, bytes);
        }
        for (fin, reply) in replies {
            if let Some(i) = self.pending.iter().position(|p| p.fin == fin && p.request_id == reply.request_id) {
                let p = self.pending.swap_remove(i);
                // a reply must carry the query's own key (the request's `…/control`)
                let key = p.query.key_expr().clone();
                if p.query.reply(key, encode_message(&reply)).wait().is_ok() {
                    self.report.control.answered += 1;
                }
            }
        }
        Ok(())
    }

    /// Handles the remote control requests that arrived (queries and puts), and times out
    /// forwarded queries nobody answered.
    fn control(&mut self) -> Result<(), BridgeError> {
        while let Ok(Some(query)) = self.queryable.try_recv() {
            let payload = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
            let key = query.key_expr().as_str().to_string();
            match self.request(&key, &payload)? {
                Ok((fin, request_id)) => self.pending.push(PendingQuery {
                    query,
                    fin,
                    request_id,
                    deadline: Instant::now() + CONTROL_TIMEOUT,
                }),
                Err(why) => {
                    let _ = query.reply_err(why).wait();
                }
            }
        }
        while let Ok(Some(sample)) = self.control_puts.try_recv() {
            let payload = sample.payload().to_bytes().into_owned();
            let key = sample.key_expr().as_str().to_string();
            let _ = self.request(&key, &payload)?;
        }
        let now = Instant::now();
        while let Some(i) = self.pending.iter().position(|p| p.deadline <= now) {
            let p = self.pending.swap_remove(i);
            self.report.control.timed_out += 1;
            let why = format!("fin {}: no controller answered within {CONTROL_TIMEOUT:?}", p.fin);
            let _ = p.query.reply_err(why).wait();
        }
        Ok(())
    }

    /// One remote control request: `Ok(Ok((fin, request id)))` when forwarded, `Ok(Err(why))`
    /// when refused (counted).
    fn request(&mut self, key: &str, payload: &[u8]) -> Result<Result<(u32, u64), String>, BridgeError> {
        let fin = self.key_space.parse(key).filter(|k| k.scope == "fin").map(|k| k.id);
        let Some(ports) = fin.and_then(|id| self.fins.iter().find(|f| f.fin == id)) else {
            self.report.control.invalid += 1;
            return Ok(Err(format!("{key}: no such fin in this stack (fins {:?})", self.report.fins)));
        };
        let Some(out) = &ports.control_out else {
            self.report.control.refused += 1;
            return Ok(Err(
                "remote control refused: this stack's bridge was started without --bridge-allow-control".to_string()
            ));
        };
        let request: ControlSample = match serde_json::from_slice(payload) {
            Ok(r) => r,
            Err(e) => {
                self.report.control.invalid += 1;
                return Ok(Err(format!("not a ControlSample JSON: {e}")));
            }
        };
        let sample = ControlSample { seq: self.control_seq, issued_ns: now_ns(), ..request };
        self.control_seq += 1;
        out.publish(sample)?;
        self.report.control.forwarded += 1;
        Ok(Ok((ports.fin, request.request_id)))
    }

    fn refresh_report(&mut self) {
        let mut total = KeyCounts::default();
        self.report.keys.clear();
        for k in &self.keys {
            let c = KeyCounts {
                received: k.received,
                forwarded: k.forwarded.load(Ordering::Relaxed),
                dropped: k.dropped,
                lost_ipc: k.lost_ipc,
            };
            total.received += c.received;
            total.forwarded += c.forwarded;
            total.dropped += c.dropped;
            total.lost_ipc += c.lost_ipc;
            self.report.keys.insert(k.key.clone(), c);
        }
        self.report.total = total;
        self.report.queue_high_water = self.high_water;
        self.report.cpu_s = finstack_rt::platform::cpu_time_s(None).unwrap_or(0.0);
        self.report.wall_s = self.started.elapsed().as_secs_f64();
    }

    /// Rewrites `bridge.json` and publishes the counters on `<ns>/bridge/status`.
    fn checkpoint(&mut self, out: &Path, finished: bool) {
        self.refresh_report();
        self.report.finished = finished;
        if let Err(e) = crate::process::write_report(out, REPORT_FILE, &self.report) {
            eprintln!("{NODE_NAME}: writing {}: {e}", out.join(REPORT_FILE).display());
        }
        let _ = self.status.put(encode_message(&self.report)).wait();
    }

    /// The Zenoh session (for tests and diagnostics).
    pub fn session(&self) -> &zenoh::Session {
        &self.session
    }
}

fn take<T: TopicSample + Serialize>(
    (sub, idx): &(TopicSubscriber<T>, usize),
    batch: &mut Vec<(usize, PublisherId, u64, Vec<u8>)>,
    seq: impl Fn(&T) -> u64,
) -> Result<(), IpcError> {
    sub.drain_with_origin(|p, s| batch.push((*idx, p, seq(&s), encode_message(&s)))).map(drop)
}

/// The publishing thread: takes everything queued and puts it on Zenoh (blocking on a full
/// link; the queue in front of it drops the oldest meanwhile).
fn publish_loop(q: &Queue, publishers: &[zenoh::pubsub::Publisher<'static>], forwarded: &[Arc<AtomicU64>]) {
    let mut batch = Vec::new();
    loop {
        {
            let mut items = q.items.lock().expect("queue lock");
            while items.is_empty() && !q.stop.load(Ordering::Relaxed) {
                items = q.ready.wait_timeout(items, Duration::from_millis(100)).expect("queue lock").0;
            }
            if items.is_empty() {
                return;
            }
            batch.extend(items.drain(..));
        }
        for (idx, bytes) in batch.drain(..) {
            if publishers[idx].put(bytes).wait().is_ok() {
                forwarded[idx].fetch_add(1, Ordering::Relaxed);
            }
        }
    }
}

/// `finstack run`'s options for the bridge (`--bridge <endpoint>` starts it).
#[derive(Debug, Clone, Default, clap::Args)]
pub struct RunBridgeArgs {
    /// Start `fin-bridge` beside the stack, listening on this Zenoh endpoint (e.g.
    /// tcp/127.0.0.1:7447, tls/0.0.0.0:7447): every topic of every fin on Zenoh for
    /// `finstack top|record|swap --connect` and any Zenoh client.
    #[arg(long = "bridge", value_name = "ENDPOINT")]
    pub endpoint: Option<Endpoint>,
    /// Key namespace of the bridge: keys `<NS>/fin/<id>/<topic>` (default `finstack`).
    #[arg(long = "bridge-namespace", value_name = "NS", requires = "endpoint")]
    pub namespace: Option<String>,
    /// Let remote clients swap state sources (`finstack swap --connect`); refused and counted
    /// otherwise.
    #[arg(long = "bridge-allow-control", requires = "endpoint")]
    pub allow_control: bool,
    /// The bridge's Zenoh config file (JSON5), e.g. the TLS certificates for a `tls/` endpoint.
    #[arg(long = "bridge-zenoh-config", value_name = "FILE", requires = "endpoint")]
    pub zenoh_config: Option<PathBuf>,
}

impl RunBridgeArgs {
    /// The bridge's options, `None` without `--bridge`; a bad namespace is an error.
    pub fn bridge_args(&self) -> Result<Option<BridgeArgs>, ZenohError> {
        let Some(ep) = &self.endpoint else { return Ok(None) };
        let args = BridgeArgs {
            listen: Some(ep.clone()),
            namespace: self.namespace.clone(),
            allow_control: self.allow_control,
            zenoh_config: self.zenoh_config.clone(),
            zenoh_scouting: false,
            queue: 4096,
            poll_us: 1000,
        };
        args.keys()?;
        if let Some(p) = &args.zenoh_config {
            // read it now: a missing file is a usage error before anything starts
            finstack_wire::zenoh::session_config(finstack_wire::zenoh::Side::Listen, ep, Some(p), false)?;
        }
        Ok(Some(args))
    }
}
