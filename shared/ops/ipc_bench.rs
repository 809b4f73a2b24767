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

use std::io::{BufRead, BufReader, Read, Write};
use std::os::unix::net::UnixDatagram;
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::config::Config;
use crate::ops::child;
use crate::rt::latency::{LatencyFigures, LatencyHistogram};
use crate::rt::{self, now_ns, PeriodicClock};
use crate::wire::ipc::{Ipc, TopicPublisher};
use crate::wire::samples::CommandSample;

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
    let request = crate::stack::process::rt_request(cfg, cfg.rt.io_core, prio);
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
    crate::rt::latency::write_hgrm_files(out, &named).map_err(|e| err(format!("writing {}: {e}", out.display())))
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
        let hist = crate::rt::latency::read_hist_file(&self.out.join(format!("{name}.hist")))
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
                let request = crate::stack::process::Role::Controller.rt_request(cfg);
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
