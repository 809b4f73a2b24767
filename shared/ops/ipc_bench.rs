// Long file: one benchmark, the process-to-process hop over iceoryx2 and the baselines it is held against, with its pinger and ponger.
//! The IPC hop comparison of `finstack bench`: the one-way latency of a command sample
//! between two processes through iceoryx2 (receiver blocked on the event, and receiver
//! busy-polling), a Unix domain datagram socket and a pipe.
//!
//! Method: open-loop sends on an absolute-time schedule (no coordinated omission), the
//! payload carries its CLOCK_MONOTONIC send time, the receiver records `now − send time`
//! (one hop, not a round trip over 2). Sender pinned to the controller's core at its
//! SCHED_FIFO priority; receiver pinned to the I/O core, at the valve driver's priority when
//! it blocks and at SCHED_OTHER when it polls (a polling SCHED_FIFO thread would starve the
//! core and trip RT throttling). Set-up is excluded: the receiver announces READY first.
//!
//! Beside it, the **ping-pong** of [`ping_pong`], measured the way iceoryx2's own
//! `benchmarks/publish-subscribe` measures its published figures: two processes, both
//! SCHED_OTHER and both busy-polling their subscriber, bounce one small sample back and forth
//! (a command sample out on `fin/<id>/command`, a state sample back on `fin/<id>/state`, sent
//! without an event notification); each round trip over 2 is one value, warm-up excluded. Run
//! with both processes on one core and on two cores (see [`Placement`]).

use std::io::{BufRead, BufReader, Read, Write};
use std::os::unix::net::UnixDatagram;
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::child;
use finstack_config::Config;
use finstack_rt::latency::{LatencyFigures, LatencyHistogram};
use finstack_rt::{self as rt, now_ns, termination_requested, PeriodicClock};
use finstack_wire::ipc::{Ipc, TopicPublisher};
use finstack_wire::samples::{CommandSample, StateSample};

/// The transports compared.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Transport {
    /// iceoryx2 publish + notify; the receiver blocks on the listener.
    Iceoryx2Event,
    /// iceoryx2 publish; the receiver busy-polls `receive()`.
    Iceoryx2Poll,
    /// A Unix domain datagram socket; the receiver blocks in `recv`.
    Uds,
    /// A pipe; the receiver blocks in `read`.
    Pipe,
}

impl Transport {
    /// All transports, in report order.
    pub const ALL: [Transport; 4] =
        [Transport::Iceoryx2Event, Transport::Iceoryx2Poll, Transport::Uds, Transport::Pipe];

    /// The kebab-case name.
    pub fn name(self) -> &'static str {
        match self {
            Transport::Iceoryx2Event => "iceoryx2-event",
            Transport::Iceoryx2Poll => "iceoryx2-poll",
            Transport::Uds => "uds",
            Transport::Pipe => "pipe",
        }
    }
}

/// Why the comparison failed.
#[derive(Debug, thiserror::Error)]
pub enum IpcBenchError {
    /// The receiver could not be started or did not report.
    #[error("{transport} receiver: {detail}")]
    Receiver {
        /// Transport.
        transport: &'static str,
        /// What happened.
        detail: String,
    },
    /// Sending failed.
    #[error("{transport} sender: {detail}")]
    Sender {
        /// Transport.
        transport: &'static str,
        /// What happened.
        detail: String,
    },
    /// One side of the ping-pong failed (`pinger` or `ponger`).
    #[error("ping-pong {placement} {side}: {detail}")]
    PingPong {
        /// Placement.
        placement: &'static str,
        /// `pinger` (this process) or `ponger` (the process it started).
        side: &'static str,
        /// What happened.
        detail: String,
    },
}

/// Where the two processes of the ping-pong run, and how they wait.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Placement {
    /// Both on the controller's core, both spinning. Two runnable SCHED_OTHER tasks on one CPU
    /// do not run at once: a reply is seen only after the scheduler preempts the spinning
    /// sender, at a scheduler tick, so a hop is about one tick (4 ms at HZ = 250), not an IPC
    /// cost. iceoryx2's "same core" figure is two hyper-threads of one physical core spinning
    /// at the same time, which a machine without SMT cannot reproduce.
    SameCore,
    /// Both on the controller's core, each calling `sched_yield` after an empty poll: one hop
    /// is a context switch plus the send and the receive.
    SameCoreYield,
    /// The pinger on the controller's core, the ponger on the I/O core, both spinning:
    /// iceoryx2's "different cores" figure.
    CrossCore,
}

impl Placement {
    /// All placements, in report order.
    pub const ALL: [Placement; 3] = [Placement::SameCore, Placement::SameCoreYield, Placement::CrossCore];

    /// The kebab-case name.
    pub fn name(self) -> &'static str {
        match self {
            Placement::SameCore => "same-core",
            Placement::SameCoreYield => "same-core-yield",
            Placement::CrossCore => "cross-core",
        }
    }

    /// The cores of (pinger, ponger).
    pub fn cores(self, cfg: &Config) -> (usize, usize) {
        match self {
            Placement::SameCore | Placement::SameCoreYield => (cfg.rt.controller_core, cfg.rt.controller_core),
            Placement::CrossCore => (cfg.rt.controller_core, cfg.rt.io_core),
        }
    }

    fn yields(self) -> bool {
        self == Placement::SameCoreYield
    }
}

/// Round trips run before the timed ones and not recorded: they connect the ports (the first
/// send of each side maps the other's segment) and warm the caches.
pub const PING_PONG_WARMUP: u64 = 100;
/// `source_id` of the pinger's command samples; the ponger answers no other sample.
const PING_SOURCE_ID: u32 = 0x5049_4e47;
/// `source_id` of the ponger's state samples; the pinger takes no other sample as a reply.
const PONG_SOURCE_ID: u32 = 0x504f_4e47;
/// Longest wait for the other side's next sample before a side gives up. Generous: a
/// same-core spinner waits a scheduler tick or more per hop, longer under load.
const PING_PONG_IDLE_TIMEOUT: Duration = Duration::from_secs(10);
/// Empty polls between two looks at the clock for [`PING_PONG_IDLE_TIMEOUT`].
const POLLS_PER_CLOCK_CHECK: u32 = 4096;

/// One placement's ping-pong result in `bench.json` (`ipc_ping_pong`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PingPongResult {
    /// `same-core`, `same-core-yield` or `cross-core` ([`Placement::name`]).
    pub placement: String,
    /// Core the pinger (the bench process) was pinned to, if pinning succeeded.
    pub pinger_core: Option<usize>,
    /// Core the ponger process was pinned to, if pinning succeeded.
    pub ponger_core: Option<usize>,
    /// Both sides' scheduling policy (always SCHED_OTHER: a spinning SCHED_FIFO task would
    /// starve its core).
    pub policy: String,
    /// Round trips timed.
    pub round_trips: u64,
    /// Round trips run first and not timed ([`PING_PONG_WARMUP`]).
    pub warmup_round_trips: u64,
    /// Round-trip time over 2, one value per timed round trip, ns.
    pub hop_ns: LatencyFigures,
}

/// One transport's result in `bench.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HopResult {
    /// Transport name.
    pub transport: String,
    /// Samples sent.
    pub sent: u64,
    /// One-way latency, ns.
    pub latency_ns: LatencyFigures,
}

const SAMPLE_BYTES: usize = std::mem::size_of::<CommandSample>();

fn to_bytes(s: &CommandSample) -> [u8; SAMPLE_BYTES] {
    // SAFETY: CommandSample is #[repr(C)], Copy, with no padding-sensitive invariants.
    unsafe { std::mem::transmute_copy(s) }
}

fn from_bytes(b: &[u8; SAMPLE_BYTES]) -> CommandSample {
    // SAFETY: every bit pattern is a valid CommandSample (integers and floats only).
    unsafe { std::mem::transmute_copy(b) }
}

/// Runs the receiver side (the hidden `finstack ipc-hop-receiver` command): records `samples`
/// one-way latencies, then writes `<out>/<transport>.hist` and `.hgrm`.
pub fn receive(
    cfg: &Config,
    transport: Transport,
    samples: u64,
    socket: &Path,
    out: &Path,
) -> Result<(), IpcBenchError> {
    let err = |d: String| IpcBenchError::Receiver { transport: transport.name(), detail: d };
    let prio = (transport != Transport::Iceoryx2Poll).then_some(cfg.rt.valve_priority);
    let request = finstack_stack::process::rt_request(cfg, cfg.rt.io_core, prio);
    let (_rt, _guard) = rt::setup(&request).map_err(|e| err(e.to_string()))?;
    let mut hist = LatencyHistogram::new();
    let deadline = Instant::now() + Duration::from_secs(60);
    let mut record = |s: CommandSample| hist.record(now_ns().saturating_sub(s.written_ns));
    let ready = || {
        println!("READY ipc-hop-receiver {}", std::process::id());
        let _ = std::io::stdout().flush();
    };
    let mut got = 0u64;
    match transport {
        Transport::Iceoryx2Event | Transport::Iceoryx2Poll => {
            let ipc = Ipc::open(&cfg.ipc.prefix, "ipc-hop-receiver", cfg.fin.id).map_err(|e| err(e.to_string()))?;
            let sub = ipc.subscriber::<CommandSample>(256).map_err(|e| err(e.to_string()))?;
            ready();
            while got < samples && Instant::now() < deadline {
                if transport == Transport::Iceoryx2Event {
                    sub.wait(Duration::from_millis(100)).map_err(|e| err(e.to_string()))?;
                }
                while let Some(s) = sub.try_next().map_err(|e| err(e.to_string()))? {
                    record(s);
                    got += 1;
                }
            }
        }
        Transport::Uds => {
            let sock = UnixDatagram::bind(socket).map_err(|e| err(format!("bind {}: {e}", socket.display())))?;
            sock.set_read_timeout(Some(Duration::from_millis(500))).map_err(|e| err(e.to_string()))?;
            ready();
            let mut buf = [0u8; SAMPLE_BYTES];
            while got < samples && Instant::now() < deadline {
                if let Ok(SAMPLE_BYTES) = sock.recv(&mut buf) {
                    record(from_bytes(&buf));
                    got += 1;
                }
            }
            let _ = std::fs::remove_file(socket);
        }
        Transport::Pipe => {
            ready();
            let mut stdin = std::io::stdin().lock();
            let mut buf = [0u8; SAMPLE_BYTES];
            while got < samples && stdin.read_exact(&mut buf).is_ok() {
                record(from_bytes(&buf));
                got += 1;
            }
        }
    }
    let named = [(transport.name(), hist)];
    finstack_rt::latency::write_hgrm_files(out, &named).map_err(|e| err(format!("writing {}: {e}", out.display())))
}

/// Runs the comparison: for each transport, starts a receiver process (`finstack_exe
/// ipc-hop-receiver …`), sends `samples` commands at `rate_hz`, and reads back its histogram.
pub fn compare(
    cfg: &Config,
    config_path: &Path,
    finstack_exe: &Path,
    samples: u64,
    rate_hz: f64,
    out: &Path,
) -> Result<Vec<HopResult>, IpcBenchError> {
    let mut results = Vec::new();
    for transport in Transport::ALL {
        results.push(compare_one(cfg, config_path, finstack_exe, transport, samples, rate_hz, out)?);
    }
    Ok(results)
}

fn compare_one(
    cfg: &Config,
    config_path: &Path,
    finstack_exe: &Path,
    transport: Transport,
    samples: u64,
    rate_hz: f64,
    out: &Path,
) -> Result<HopResult, IpcBenchError> {
    std::fs::create_dir_all(out).map_err(|e| receiver_err(transport, e))?;
    let socket: PathBuf = out.join(format!("hop-{}.sock", std::process::id()));
    let _ = std::fs::remove_file(&socket);
    let receiver = Receiver { finstack_exe, config_path, transport, samples, socket: &socket, out };
    let mut child = receiver.start()?;
    let pipe = child.stdin.take();
    let sent = match send_timed(cfg, transport, &socket, pipe, samples, rate_hz) {
        Ok(sent) => sent,
        Err(detail) => {
            child::kill(&mut child);
            return Err(IpcBenchError::Sender { transport: transport.name(), detail });
        }
    };
    receiver.finish(child, sent)
}

fn receiver_err(transport: Transport, detail: impl std::fmt::Display) -> IpcBenchError {
    IpcBenchError::Receiver { transport: transport.name(), detail: detail.to_string() }
}

/// The receiving process of one transport (`finstack ipc-hop-receiver`).
struct Receiver<'a> {
    finstack_exe: &'a Path,
    config_path: &'a Path,
    transport: Transport,
    samples: u64,
    socket: &'a Path,
    out: &'a Path,
}

impl Receiver<'_> {
    /// Starts it and waits for its READY line, so that its set-up is not timed.
    fn start(&self) -> Result<Child, IpcBenchError> {
        let err = |d: String| receiver_err(self.transport, d);
        let mut child = Command::new(self.finstack_exe)
            .arg("ipc-hop-receiver")
            .arg("--config")
            .arg(self.config_path)
            .args(["--transport", self.transport.name(), "--samples", &self.samples.to_string(), "--socket"])
            .arg(self.socket)
            .arg("--out")
            .arg(self.out)
            .stdin(if self.transport == Transport::Pipe { Stdio::piped() } else { Stdio::null() })
            .stdout(Stdio::piped())
            .spawn()
            .map_err(|e| err(format!("cannot start {}: {e}", self.finstack_exe.display())))?;
        let mut line = String::new();
        BufReader::new(child.stdout.take().expect("piped")).read_line(&mut line).map_err(|e| err(e.to_string()))?;
        if !line.starts_with("READY") {
            let status = child::kill(&mut child).map_or("?".into(), |s| s.to_string());
            return Err(err(format!("did not become ready ({status})")));
        }
        Ok(child)
    }

    /// Waits for it to record every sample and reads back its histogram.
    fn finish(&self, mut child: Child, sent: u64) -> Result<HopResult, IpcBenchError> {
        let status = child.wait().map_err(|e| receiver_err(self.transport, e))?;
        if !status.success() {
            return Err(receiver_err(self.transport, format!("exited with {status}")));
        }
        let name = self.transport.name();
        let hist = finstack_rt::latency::read_hist_file(&self.out.join(format!("{name}.hist")))
            .map_err(|e| receiver_err(self.transport, e))?;
        Ok(HopResult { transport: name.into(), sent, latency_ns: hist.figures() })
    }
}

/// Sends `samples` commands at `rate_hz` on an absolute-time schedule, from a thread on the
/// controller's core and priority. Returns how many were sent.
fn send_timed(
    cfg: &Config,
    transport: Transport,
    socket: &Path,
    pipe: Option<ChildStdin>,
    samples: u64,
    rate_hz: f64,
) -> Result<u64, String> {
    let period_ns = (1e9 / rate_hz).round() as u64;
    std::thread::scope(|scope| {
        scope
            .spawn(move || {
                let request = finstack_stack::process::Role::Controller.rt_request(cfg);
                let (_rt, _guard) = rt::setup(&request).map_err(|e| e.to_string())?;
                let mut sender = Sender::open(transport, cfg, socket, pipe)?;
                let mut clock = PeriodicClock::new(now_ns() + 20 * period_ns, period_ns);
                for seq in 0..samples {
                    let r = clock.wait();
                    let s = CommandSample {
                        seq,
                        k: seq,
                        release_ns: r.release_ns,
                        written_ns: now_ns(),
                        ..Default::default()
                    };
                    sender.send(&s)?;
                    clock.finish(now_ns());
                }
                Ok(samples)
            })
            .join()
            .expect("sender does not panic")
    })
}

/// The sending end of one transport, open before the timed sends start. Dropping it closes
/// the pipe, which ends a pipe receiver.
enum Sender {
    /// Both iceoryx2 modes: only their receivers differ. Boxed: the ports are large, and the
    /// box is made once, before the timed sends.
    Iceoryx2(Box<Iceoryx2Sender>),
    Uds(UnixDatagram),
    Pipe(ChildStdin),
}

/// The publisher is dropped before the node it was made by.
struct Iceoryx2Sender {
    publisher: TopicPublisher<CommandSample>,
    _ipc: Ipc,
}

impl Sender {
    fn open(transport: Transport, cfg: &Config, socket: &Path, pipe: Option<ChildStdin>) -> Result<Self, String> {
        match transport {
            Transport::Iceoryx2Event | Transport::Iceoryx2Poll => {
                let ipc = Ipc::open(&cfg.ipc.prefix, "ipc-hop-sender", cfg.fin.id).map_err(|e| e.to_string())?;
                let publisher = ipc.publisher::<CommandSample>().map_err(|e| e.to_string())?;
                // let the receiver's subscriber connect before timing starts
                std::thread::sleep(Duration::from_millis(50));
                publisher.update_connections().map_err(|e| e.to_string())?;
                Ok(Sender::Iceoryx2(Box::new(Iceoryx2Sender { publisher, _ipc: ipc })))
            }
            Transport::Uds => {
                let sock = UnixDatagram::unbound().map_err(|e| e.to_string())?;
                sock.connect(socket).map_err(|e| format!("connect: {e}"))?;
                Ok(Sender::Uds(sock))
            }
            Transport::Pipe => pipe.map(Sender::Pipe).ok_or_else(|| "the receiver's stdin is not a pipe".into()),
        }
    }

    fn send(&mut self, s: &CommandSample) -> Result<(), String> {
        match self {
            Sender::Iceoryx2(i) => i.publisher.publish(*s).map(drop).map_err(|e| e.to_string()),
            Sender::Uds(sock) => sock.send(&to_bytes(s)).map(drop).map_err(|e| e.to_string()),
            Sender::Pipe(w) => w.write_all(&to_bytes(s)).map_err(|e| e.to_string()),
        }
    }
}

fn ping_pong_err(placement: Placement, side: &'static str, detail: impl std::fmt::Display) -> IpcBenchError {
    IpcBenchError::PingPong { placement: placement.name(), side, detail: detail.to_string() }
}

/// Pins the calling thread to `core` and makes sure it runs SCHED_OTHER (a spawned thread or
/// process inherits its creator's policy, and a spinning SCHED_FIFO task would starve the
/// core). Returns the core obtained and the policy read back.
fn spin_setup(cfg: &Config, core: usize) -> Result<(Option<usize>, String, rt::RtGuard), String> {
    if rt::current_policy().0 != "SCHED_OTHER" {
        let param = libc::sched_param { sched_priority: 0 };
        // Stays libc: neither rustix nor nix wraps sched_setscheduler.
        // SAFETY: valid sched_param for the calling thread.
        if unsafe { libc::sched_setscheduler(0, libc::SCHED_OTHER, &param) } != 0 {
            return Err(format!("cannot return to SCHED_OTHER: {}", std::io::Error::last_os_error()));
        }
    }
    let request = finstack_stack::process::rt_request(cfg, core, None);
    let (report, guard) = rt::setup(&request).map_err(|e| e.to_string())?;
    if report.policy != "SCHED_OTHER" {
        return Err(format!("runs {} instead of SCHED_OTHER; it must not spin", report.policy));
    }
    Ok((report.core, report.policy, guard))
}

/// Polls `poll` until it yields a value; yields the CPU after each empty poll when `yields`.
/// Gives up after about [`PING_PONG_IDLE_TIMEOUT`] without one. Reads the clock only every
/// [`POLLS_PER_CLOCK_CHECK`] empty polls, so a prompt reply is never slowed by it.
fn spin_until<T>(yields: bool, mut poll: impl FnMut() -> Result<Option<T>, String>) -> Result<T, String> {
    let mut first_check: Option<Instant> = None;
    let mut empty = 0u32;
    loop {
        if let Some(v) = poll()? {
            return Ok(v);
        }
        if yields {
            rustix::thread::sched_yield();
        }
        empty += 1;
        if empty == POLLS_PER_CLOCK_CHECK {
            empty = 0;
            let now = Instant::now();
            if now.duration_since(*first_check.get_or_insert(now)) > PING_PONG_IDLE_TIMEOUT {
                return Err(format!("nothing from the other side for {} s", PING_PONG_IDLE_TIMEOUT.as_secs()));
            }
            if termination_requested() {
                return Err("interrupted".into());
            }
        }
    }
}

/// The ponger (the hidden `finstack ipc-pong` command): pinned to `placement`'s second core,
/// SCHED_OTHER, it busy-polls `fin/<id>/command` and answers each of the pinger's `total`
/// pings, in order, with a state sample of the same `seq` on `fin/<id>/state` (sent, not
/// notified), then exits. Prints `READY` once its ports exist.
pub fn pong(cfg: &Config, placement: Placement, total: u64) -> Result<(), IpcBenchError> {
    let err = |d: String| ping_pong_err(placement, "ponger", d);
    let (_, ponger_core) = placement.cores(cfg);
    let (core, _policy, _guard) = spin_setup(cfg, ponger_core).map_err(err)?;
    let ipc = Ipc::open(&cfg.ipc.prefix, "ipc-pong", cfg.fin.id).map_err(|e| err(e.to_string()))?;
    let pings = ipc.subscriber::<CommandSample>(16).map_err(|e| err(e.to_string()))?;
    let pongs = ipc.publisher::<StateSample>().map_err(|e| err(e.to_string()))?;
    // the pinger reads the core this process got from this line
    let core = core.map_or("-".to_string(), |c| c.to_string());
    println!("READY ipc-pong {} core={core}", std::process::id());
    let _ = std::io::stdout().flush();
    for seq in 0..total {
        let ping = spin_until(placement.yields(), || {
            let got = pings.try_next().map_err(|e| e.to_string())?;
            Ok(got.filter(|p| p.source_id == PING_SOURCE_ID && p.seq == seq))
        })
        .map_err(|d| err(format!("waiting for ping {seq} of {total}: {d}")))?;
        let reply = StateSample {
            seq,
            k: ping.k,
            sample_time_ns: ping.written_ns,
            source_id: PONG_SOURCE_ID,
            ..Default::default()
        };
        pongs.send(reply).map_err(|e| err(e.to_string()))?;
    }
    Ok(())
}

/// The ping-pong in every [`Placement`]: for each, starts a ponger process (`finstack_exe
/// ipc-pong …`), runs [`PING_PONG_WARMUP`] + `round_trips` round trips from a thread of this
/// process, and records each timed round trip over 2. Writes `<out>/ping-pong-<placement>.hgrm`.
pub fn ping_pong(
    cfg: &Config,
    config_path: &Path,
    finstack_exe: &Path,
    round_trips: u64,
    out: &Path,
) -> Result<Vec<PingPongResult>, IpcBenchError> {
    std::fs::create_dir_all(out).map_err(|e| ping_pong_err(Placement::SameCore, "pinger", e))?;
    let mut results = Vec::new();
    for placement in Placement::ALL {
        let (result, hist) = ping_pong_one(cfg, config_path, finstack_exe, placement, round_trips)?;
        let name = format!("ping-pong-{}", placement.name());
        finstack_rt::latency::write_hgrm_files(out, &[(name.as_str(), hist)])
            .map_err(|e| ping_pong_err(placement, "pinger", format!("writing {}: {e}", out.display())))?;
        results.push(result);
    }
    Ok(results)
}

/// About how long [`ping_pong`] takes with `round_trips`, s: the same-core spinning placement
/// dominates, one scheduler tick (4 ms at HZ = 250) per hop, two per round trip.
pub fn ping_pong_expected_s(round_trips: u64) -> f64 {
    if round_trips == 0 {
        return 0.0;
    }
    (PING_PONG_WARMUP + round_trips) as f64 * 2.0 * 0.004 + 1.0
}

fn ping_pong_one(
    cfg: &Config,
    config_path: &Path,
    finstack_exe: &Path,
    placement: Placement,
    round_trips: u64,
) -> Result<(PingPongResult, LatencyHistogram), IpcBenchError> {
    let err = |side, d: String| ping_pong_err(placement, side, d);
    let total = PING_PONG_WARMUP + round_trips;
    let mut cmd = Command::new(finstack_exe);
    cmd.arg("ipc-pong")
        .arg("--config")
        .arg(config_path)
        .args(["--placement", placement.name(), "--round-trips", &total.to_string()])
        .stdin(Stdio::null())
        .stdout(Stdio::piped());
    let mut ponger = child::spawn(&mut cmd, child::Signal::KILL)
        .map_err(|e| err("ponger", format!("cannot start {}: {e}", finstack_exe.display())))?;
    let mut line = String::new();
    let read = BufReader::new(ponger.stdout.take().expect("piped")).read_line(&mut line);
    if read.is_err() || !line.starts_with("READY") {
        let status = child::kill(&mut ponger).map_or("?".into(), |s| s.to_string());
        return Err(err("ponger", format!("did not become ready ({status})")));
    }
    let ponger_core = line.split_whitespace().find_map(|w| w.strip_prefix("core=")?.parse().ok());
    let pinged = std::thread::scope(|scope| {
        scope.spawn(|| ping(cfg, placement, total)).join().expect("the pinger does not panic")
    });
    let (pinger_core, policy, hist) = match pinged {
        Ok(v) => v,
        Err(detail) => {
            let status = child::kill(&mut ponger).map_or("?".into(), |s| s.to_string());
            return Err(err("pinger", format!("{detail} (ponger: {status})")));
        }
    };
    let status = ponger.wait().map_err(|e| err("ponger", e.to_string()))?;
    if !status.success() {
        return Err(err("ponger", format!("exited with {status}")));
    }
    let result = PingPongResult {
        placement: placement.name().into(),
        pinger_core,
        ponger_core,
        policy,
        round_trips,
        warmup_round_trips: PING_PONG_WARMUP,
        hop_ns: hist.figures(),
    };
    Ok((result, hist))
}

/// The pinger: `total` round trips, the first [`PING_PONG_WARMUP`] untimed. Each sends a
/// command sample (loan, write, send; no notify) and spins until the ponger's state sample of
/// the same `seq` arrives.
fn ping(cfg: &Config, placement: Placement, total: u64) -> Result<(Option<usize>, String, LatencyHistogram), String> {
    let (pinger_core, _) = placement.cores(cfg);
    let (core, policy, _guard) = spin_setup(cfg, pinger_core)?;
    let ipc = Ipc::open(&cfg.ipc.prefix, "ipc-ping", cfg.fin.id).map_err(|e| e.to_string())?;
    let pongs = ipc.subscriber::<StateSample>(16).map_err(|e| e.to_string())?;
    let pings = ipc.publisher::<CommandSample>().map_err(|e| e.to_string())?;
    let mut hist = LatencyHistogram::new();
    for seq in 0..total {
        let t0 = now_ns();
        let s = CommandSample { seq, k: seq, written_ns: t0, source_id: PING_SOURCE_ID, ..Default::default() };
        pings.send(s).map_err(|e| e.to_string())?;
        spin_until(placement.yields(), || {
            let got = pongs.try_next().map_err(|e| e.to_string())?;
            Ok(got.filter(|p| p.source_id == PONG_SOURCE_ID && p.seq == seq))
        })
        .map_err(|d| format!("waiting for pong {seq} of {total}: {d}"))?;
        let rtt = now_ns() - t0;
        if seq >= PING_PONG_WARMUP {
            hist.record(rtt / 2);
        }
    }
    Ok((core, policy, hist))
}
