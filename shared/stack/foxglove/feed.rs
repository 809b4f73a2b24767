//! `fin-foxglove`'s feed: every fin's topics and the sentinels' stalls from iceoryx2, drained
//! on its own timer (every [`DRAIN_INTERVAL`]) from quiet subscribers (nobody notifies it),
//! each sample checked against its topic's sender ([`Origins`]) and served on the
//! [`LiveServer`]. Safe overflow: a slow or stopped live view loses its oldest samples and
//! never holds a publisher back. `foxglove.json` is rewritten every second and at the end.

use std::path::Path;
use std::time::{Duration, Instant};

use finstack_config::{Config, ControllerConfig};
use finstack_rt::termination_requested;
use finstack_wire::ipc::{Ipc, IpcError, TopicSample, TopicSubscriber, MAX_SUBSCRIBER_BUFFER};
use finstack_wire::recording::Recordable;
use finstack_wire::samples::{
    command_flags, CommandSample, ParamSample, StallSample, StateSample, TelemetrySample, ValveSample,
};

use super::{ChannelIdx, FoxgloveError, FoxgloveReport, LiveAddr, LiveServer, DEADLINE_MISS_TOPIC, REPORT_FILE};
use crate::origin::{Origins, Sender};

/// Longest time between two drains.
pub const DRAIN_INTERVAL: Duration = Duration::from_millis(10);
/// How often `foxglove.json` is rewritten.
pub const REPORT_INTERVAL: Duration = Duration::from_secs(1);

/// One subscription, whose samples it takes, and its channel.
struct Sub<T: Recordable> {
    sub: TopicSubscriber<T>,
    origins: Origins,
    ch: ChannelIdx,
}

impl<T: Recordable> Sub<T> {
    /// `T`'s subscription for `id`, taking its sender's samples only ([`Sender::of`]), served
    /// on `topic`.
    fn open(
        ipc: &Ipc,
        server: &mut LiveServer,
        id: u32,
        cfg: &ControllerConfig,
        topic: String,
    ) -> Result<Self, FoxgloveError> {
        let sub = ipc.quiet_subscriber_at(id, MAX_SUBSCRIBER_BUFFER)?;
        let mut origins = Origins::new(id, Sender::of::<T>(cfg));
        origins.prime(&sub);
        Ok(Self { sub, origins, ch: server.add::<T>(topic)? })
    }

    /// Serves every waiting sample of the sender; `also` sees each one served.
    fn drain(&mut self, server: &mut LiveServer, mut also: impl FnMut(&mut LiveServer, &T)) -> Result<(), IpcError> {
        let Self { sub, origins, ch } = self;
        let ch = *ch;
        sub.drain_with_origin(|publisher, sample| {
            if origins.admits(publisher, sub) {
                server.serve(ch, &sample);
                also(server, &sample);
            } else {
                server.foreign(ch);
            }
        })
        .map(drop)
    }
}

struct FinFeed {
    state: Sub<StateSample>,
    command: Sub<CommandSample>,
    valve: Sub<ValveSample>,
    telemetry: Sub<TelemetrySample>,
    params: Sub<ParamSample>,
    deadline_miss: ChannelIdx,
}

/// The running live view of the local stack.
pub struct LocalFeed {
    server: LiveServer,
    fins: Vec<FinFeed>,
    stalls: Vec<Sub<StallSample>>,
    report: FoxgloveReport,
    _ipc: Ipc,
}

impl LocalFeed {
    /// Starts the server on `addr` with a channel per fin and topic of `cfg` and per stack
    /// core, and opens their subscriptions on `ipc`.
    pub fn new(cfg: &Config, ipc: Ipc, addr: &LiveAddr) -> Result<Self, FoxgloveError> {
        let mut server = LiveServer::start(addr)?;
        let c = &cfg.controller;
        let mut fins = Vec::new();
        for fin in cfg.fin_ids() {
            let ch = |topic: &str| finstack_wire::recording::fin_channel(fin, topic);
            let s = &mut server;
            fins.push(FinFeed {
                state: Sub::open(&ipc, s, fin, c, ch(StateSample::TOPIC))?,
                command: Sub::open(&ipc, s, fin, c, ch(CommandSample::TOPIC))?,
                valve: Sub::open(&ipc, s, fin, c, ch(ValveSample::TOPIC))?,
                telemetry: Sub::open(&ipc, s, fin, c, ch(TelemetrySample::TOPIC))?,
                params: Sub::open(&ipc, s, fin, c, ch(ParamSample::TOPIC))?,
                deadline_miss: s.add::<TelemetrySample>(ch(DEADLINE_MISS_TOPIC))?,
            });
        }
        let mut stalls = Vec::new();
        if cfg.sentinel.enabled {
            for core in cfg.rt.stack_cores() {
                let topic = format!("/host/{core}/stall");
                stalls.push(Sub::open(&ipc, &mut server, core as u32, c, topic)?);
            }
        }
        let report = FoxgloveReport {
            source: format!("iceoryx2 prefix {}", cfg.ipc.prefix),
            fins: cfg.fin_ids(),
            ..FoxgloveReport::default()
        };
        Ok(Self { server, fins, stalls, report, _ipc: ipc })
    }

    /// `ws://HOST:PORT`.
    pub fn url(&self) -> &str {
        self.server.url()
    }

    /// Drains every subscription once.
    pub fn drain(&mut self) -> Result<(), IpcError> {
        let server = &mut self.server;
        for s in &mut self.stalls {
            s.drain(server, |_, _| {})?;
        }
        for f in &mut self.fins {
            f.state.drain(server, |_, _| {})?;
            f.command.drain(server, |_, _| {})?;
            f.valve.drain(server, |_, _| {})?;
            f.params.drain(server, |_, _| {})?;
            let miss = f.deadline_miss;
            f.telemetry.drain(server, |server, t| {
                if t.flags & command_flags::DEADLINE_MISS != 0 {
                    server.serve(miss, t);
                }
            })?;
        }
        Ok(())
    }

    /// The report as of now.
    pub fn report(&mut self, finished: bool) -> &FoxgloveReport {
        self.server.fill(&mut self.report);
        self.report.finished = finished;
        &self.report
    }

    /// Writes `foxglove.json` into `out` (a failure is reported on stderr, once per call).
    pub fn checkpoint(&mut self, out: &Path, finished: bool) {
        let report = self.report(finished).clone();
        if let Err(e) = crate::process::write_report(out, REPORT_FILE, &report) {
            eprintln!("fin-foxglove: writing {}: {e}", out.join(REPORT_FILE).display());
        }
    }

    /// Serves until SIGINT/SIGTERM, then drains once more, stops the server and writes the
    /// final report (returned).
    pub fn run(mut self, out: &Path, rt: Option<finstack_rt::RtReport>) -> Result<FoxgloveReport, FoxgloveError> {
        self.report.rt = rt;
        let mut last_report = Instant::now();
        while !termination_requested() {
            std::thread::sleep(DRAIN_INTERVAL);
            self.drain()?;
            if last_report.elapsed() >= REPORT_INTERVAL {
                self.checkpoint(out, false);
                last_report = Instant::now();
            }
        }
        self.drain()?;
        self.server.stop();
        self.checkpoint(out, true);
        Ok(self.report)
    }
}
