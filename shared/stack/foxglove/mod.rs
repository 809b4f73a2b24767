//! The live view in Foxglove: the stack's topics on the official Foxglove SDK's WebSocket
//! server (`foxglove.websocket.v1`), for the Foxglove app or Lichtblick (Open connection →
//! Foxglove WebSocket → `ws://127.0.0.1:8765`).
//!
//! Two feeds share the one server and channel table ([`LiveServer`]):
//!
//! - `fin-foxglove` (`finstack run --foxglove ADDR`, `finstack service foxglove`; [`feed`]):
//!   an ordinary iceoryx2 subscriber like the logger, SCHED_OTHER on `[rt] io_core` (never the
//!   controller's core), with quiet subscribers it drains on its own timer; safe overflow
//!   means the real-time loop never waits on it. Only samples of each topic's own sender are
//!   served ([`crate::origin::Origins`]); foreign ones are counted and dropped.
//! - `finstack foxglove --connect` (`finstack_ops::foxglove_remote`): the same channels fed
//!   from a remote stack's Zenoh bridge.
//!
//! **Channels.** One per fin and topic, `/fin/<id>/<topic>` (`state`, `command`, `valve`,
//! `telemetry`, `params`), `/fin/<id>/deadline_miss` (the telemetry of every cycle flagged
//! [`DEADLINE_MISS`](finstack_wire::samples::command_flags::DEADLINE_MISS), as it happens)
//! and `/host/<core>/stall`. Message encoding `cdr`, schema `finstack/msg/<Type>` in
//! `ros2msg`: the recording's
//! ([`finstack_wire::encoding`]). A message's log time is the sample's own stamp
//! ([`Recordable::stamp_ns`]) as UNIX-epoch ns.
//!
//! **Read-only, localhost by default.** The server advertises no capability: no client
//! publish (a client's `advertise` is answered with an error status and ignored), no
//! services, no parameters. It binds where it is told, `127.0.0.1` unless the user names
//! another address. A slow client loses its oldest messages (the SDK's per-client queue);
//! nothing upstream ever waits.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use foxglove::websocket::{ChannelView, Client, ServerListener};
use foxglove::{Context, PartialMetadata, RawChannel, Schema, WebSocketServer, WebSocketServerHandle};
use serde::{Deserialize, Serialize};

use finstack_config::RecordingEncoding;
use finstack_wire::encoding::{self, Encodable};
use finstack_wire::ipc::IpcError;
use finstack_wire::recording::{epoch_offset_ns, fin_channel, Recordable};

pub mod feed;

/// The report file in the run directory.
pub const REPORT_FILE: &str = "foxglove.json";
/// The channel of a fin's deadline misses: `/fin/<id>/deadline_miss`.
pub const DEADLINE_MISS_TOPIC: &str = "deadline_miss";
/// Where the server listens unless told otherwise.
pub const DEFAULT_ADDR: &str = "127.0.0.1:8765";
/// The stderr line's prefix before the URL: `<process>: serving ws://HOST:PORT`.
pub const SERVING: &str = "serving";

/// The URL the live view of the run directory `dir` serves, from its `foxglove.json` (which
/// `fin-foxglove` writes before it is ready).
pub fn served_url(dir: &std::path::Path) -> Option<String> {
    let text = std::fs::read_to_string(dir.join(REPORT_FILE)).ok()?;
    serde_json::from_str::<FoxgloveReport>(&text).ok().map(|r| r.url)
}

/// The address the WebSocket server binds: an IP address and a port (0: the system picks).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LiveAddr(pub SocketAddr);

impl std::str::FromStr for LiveAddr {
    type Err = FoxgloveError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        s.parse::<SocketAddr>().map(Self).map_err(|_| FoxgloveError::Address {
            value: s.to_string(),
            rule: "must be <ip>:<port>, e.g. 127.0.0.1:8765 or [::1]:8765 (an IP address, not a name; port 0..=65535, 0: the system picks one)",
        })
    }
}

impl Default for LiveAddr {
    fn default() -> Self {
        DEFAULT_ADDR.parse().expect("the default address parses")
    }
}

impl std::fmt::Display for LiveAddr {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.0.fmt(f)
    }
}

/// Why the live view could not run.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum FoxgloveError {
    /// The address is not `<ip>:<port>`.
    #[error("address {value:?}: {rule}")]
    Address {
        /// What was given.
        value: String,
        /// The rule it broke.
        rule: &'static str,
    },
    /// `[rt] io_core` is the controller's core, where the live view must never run.
    #[error("rt.io_core = rt.controller_core = {core}: the live view runs on the I/O core and never on the controller's; give [rt] io_core another core")]
    ControllerCore {
        /// The core.
        core: usize,
    },
    /// The WebSocket server could not start (the address is taken, say).
    #[error("the WebSocket server could not listen on {addr}: {detail}")]
    Listen {
        /// Where it tried.
        addr: String,
        /// The SDK's message.
        detail: String,
    },
    /// A channel could not be created.
    #[error("the channel {topic}: {detail}")]
    Channel {
        /// The channel's topic.
        topic: String,
        /// The SDK's message.
        detail: String,
    },
    /// iceoryx2 failed.
    #[error(transparent)]
    Ipc(#[from] IpcError),
}

/// `fin-foxglove`'s own option (`finstack service foxglove`; `finstack run --foxglove ADDR`
/// passes it on).
#[derive(Debug, Clone, clap::Args)]
pub struct FoxgloveArgs {
    /// Address of the WebSocket server, `<ip>:<port>` (port 0: the system picks one; the
    /// process prints `fin-foxglove: serving ws://HOST:PORT` on stderr).
    #[arg(long = "ws-listen", value_name = "ADDR", default_value = DEFAULT_ADDR)]
    pub ws_listen: String,
}

impl Default for FoxgloveArgs {
    fn default() -> Self {
        Self { ws_listen: DEFAULT_ADDR.to_string() }
    }
}

impl FoxgloveArgs {
    /// The parsed `--ws-listen`.
    pub fn address(&self) -> Result<LiveAddr, FoxgloveError> {
        self.ws_listen.parse()
    }
}

/// `finstack run --foxglove ADDR`.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct RunFoxgloveArgs {
    /// Start `fin-foxglove` beside the stack: a live view for the Foxglove app or Lichtblick
    /// (Open connection → Foxglove WebSocket → ws://ADDR), read-only, every fin's topics and
    /// deadline misses as they happen. ADDR is `<ip>:<port>`, e.g. 127.0.0.1:8765 (this
    /// machine only; port 0: the system picks one, printed on stderr). SCHED_OTHER on the I/O core.
    #[arg(long = "foxglove", value_name = "ADDR")]
    pub foxglove: Option<String>,
}

impl RunFoxgloveArgs {
    /// The address, `None` without `--foxglove`; a bad one is an error naming it.
    pub fn address(&self) -> Result<Option<LiveAddr>, FoxgloveError> {
        self.foxglove.as_deref().map(str::parse).transpose()
    }
}

/// One channel's counts.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ChannelCounts {
    /// Samples of the topic's own sender taken from the feed.
    pub received: u64,
    /// Of those, logged while at least one client was subscribed.
    pub served: u64,
    /// Samples of any other publisher: counted and dropped.
    pub foreign_dropped: u64,
}

/// `foxglove.json`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct FoxgloveReport {
    /// `ws://HOST:PORT`, the port the server actually bound.
    pub url: String,
    /// What feeds it: `iceoryx2 prefix …` or the bridge's endpoint.
    pub source: String,
    /// The fins shown.
    pub fins: Vec<u32>,
    /// Channel topic → counts.
    pub channels: BTreeMap<String, ChannelCounts>,
    /// Messages served, over every channel.
    pub served: u64,
    /// Foreign samples dropped, over every channel.
    pub foreign_dropped: u64,
    /// Remote feed only: payloads that were not their topic's JSON.
    pub undecodable: u64,
    /// Clients that connected.
    pub clients_seen: u64,
    /// Clients connected now.
    pub clients_now: u64,
    /// Channel subscriptions clients made.
    pub subscriptions: u64,
    /// Scheduling obtained (the process only).
    pub rt: Option<finstack_rt::RtReport>,
    /// Wall time since the server started, s.
    pub wall_s: f64,
    /// The server stopped cleanly (false in the once-a-second checkpoints).
    pub finished: bool,
}

/// What the server's listener counts (from the SDK's threads).
#[derive(Debug, Default)]
struct ClientCounter {
    seen: AtomicU64,
    subscriptions: AtomicU64,
}

impl ServerListener for ClientCounter {
    fn on_client_connect(&self) {
        self.seen.fetch_add(1, Ordering::Relaxed);
    }
    fn on_subscribe(&self, _client: Client, _channel: ChannelView) {
        self.subscriptions.fetch_add(1, Ordering::Relaxed);
    }
}

/// A channel of the table: `LiveServer::add`'s answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChannelIdx(usize);

struct LiveChannel {
    raw: Arc<RawChannel>,
    counts: ChannelCounts,
}

/// The WebSocket server and its channel table; every message is encoded into one buffer.
pub struct LiveServer {
    handle: Option<WebSocketServerHandle>,
    ctx: Arc<Context>,
    channels: Vec<LiveChannel>,
    clients: Arc<ClientCounter>,
    buf: Vec<u8>,
    epoch_offset_ns: u64,
    url: String,
    started: std::time::Instant,
}

impl LiveServer {
    /// Starts a read-only server (no capability at all) on `addr`, with a context of its own.
    pub fn start(addr: &LiveAddr) -> Result<Self, FoxgloveError> {
        let ctx = Context::new();
        let clients = Arc::new(ClientCounter::default());
        let handle = WebSocketServer::new()
            .name("finstack")
            .bind(addr.0.ip().to_string(), addr.0.port())
            .capabilities([])
            .listener(clients.clone())
            .context(&ctx)
            .start_blocking()
            .map_err(|e| FoxgloveError::Listen { addr: addr.to_string(), detail: e.to_string() })?;
        let host = match addr.0 {
            SocketAddr::V4(a) => a.ip().to_string(),
            SocketAddr::V6(a) => format!("[{}]", a.ip()),
        };
        let url = format!("ws://{host}:{}", handle.port());
        Ok(Self {
            handle: Some(handle),
            ctx,
            channels: Vec::new(),
            clients,
            buf: Vec::with_capacity(1024),
            epoch_offset_ns: epoch_offset_ns(),
            url,
            started: std::time::Instant::now(),
        })
    }

    /// `ws://HOST:PORT`, with the port the server bound.
    pub fn url(&self) -> &str {
        &self.url
    }

    /// Adds the channel `topic` of samples `T` (CDR, the recording's `ros2msg` schema).
    pub fn add<T: Encodable>(&mut self, topic: String) -> Result<ChannelIdx, FoxgloveError> {
        let (name, schema_encoding, data) = encoding::schema::<T>(RecordingEncoding::Cdr);
        let raw = self
            .ctx
            .channel_builder(topic.clone())
            .message_encoding(encoding::message_encoding(RecordingEncoding::Cdr))
            .schema(Schema::new(name, schema_encoding, data))
            .build_raw()
            .map_err(|e| FoxgloveError::Channel { topic, detail: e.to_string() })?;
        self.channels.push(LiveChannel { raw, counts: ChannelCounts::default() });
        Ok(ChannelIdx(self.channels.len() - 1))
    }

    /// Adds fin `fin`'s channel of `T`'s topic, `/fin/<id>/<topic>`.
    pub fn add_fin<T: Encodable + Recordable>(&mut self, fin: u32) -> Result<ChannelIdx, FoxgloveError> {
        self.add::<T>(fin_channel(fin, T::TOPIC))
    }

    /// Serves `sample` on `ch`, logged at its own stamp; encoded only when a client listens.
    pub fn serve<T: Recordable>(&mut self, ch: ChannelIdx, sample: &T) {
        let c = &mut self.channels[ch.0];
        c.counts.received += 1;
        if c.raw.has_sinks() {
            encoding::encode_into(sample, RecordingEncoding::Cdr, &mut self.buf);
            let log_time = sample.stamp_ns() + self.epoch_offset_ns;
            c.raw.log_with_meta(&self.buf, PartialMetadata::with_log_time(log_time));
            c.counts.served += 1;
        }
    }

    /// Counts a sample of a foreign publisher on `ch` (dropped).
    pub fn foreign(&mut self, ch: ChannelIdx) {
        self.channels[ch.0].counts.foreign_dropped += 1;
    }

    /// The counts so far, in `report` (its `source`, `fins`, `undecodable` and `rt` are the
    /// feed's).
    pub fn fill(&self, report: &mut FoxgloveReport) {
        report.url.clone_from(&self.url);
        report.channels =
            self.channels.iter().map(|c| (c.raw.topic().to_string(), c.counts)).collect::<BTreeMap<_, _>>();
        report.served = self.channels.iter().map(|c| c.counts.served).sum();
        report.foreign_dropped = self.channels.iter().map(|c| c.counts.foreign_dropped).sum();
        report.clients_seen = self.clients.seen.load(Ordering::Relaxed);
        report.subscriptions = self.clients.subscriptions.load(Ordering::Relaxed);
        report.clients_now = self.handle.as_ref().map_or(0, |h| h.client_count() as u64);
        report.wall_s = self.started.elapsed().as_secs_f64();
    }

    /// Stops the server: every client is disconnected.
    pub fn stop(&mut self) {
        if let Some(h) = self.handle.take() {
            h.stop().wait_blocking();
        }
    }
}

impl Drop for LiveServer {
    fn drop(&mut self) {
        self.stop();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_address_is_an_ip_and_a_port_and_defaults_to_localhost() {
        assert_eq!(LiveAddr::default().to_string(), "127.0.0.1:8765");
        assert_eq!("0.0.0.0:0".parse::<LiveAddr>().unwrap().0.port(), 0);
        assert!("[::1]:9000".parse::<LiveAddr>().is_ok());
        for bad in ["8765", "localhost:8765", "127.0.0.1", "127.0.0.1:65536", ""] {
            let e = bad.parse::<LiveAddr>().unwrap_err().to_string();
            assert!(e.contains(&format!("{bad:?}")) && e.contains("<ip>:<port>"), "{e}");
        }
        assert_eq!(RunFoxgloveArgs::default().address().unwrap(), None);
    }
}
