//! A stack on another machine, through its bridge (`finstack run --bridge <endpoint>`):
//! `finstack top --connect`, `finstack record --connect` and `finstack swap --connect`.
//!
//! Each opens one Zenoh session that connects to the one endpoint given (retrying while the
//! bridge is not there, so a restarted bridge is picked up again) and listens nowhere
//! ([`finstack_wire::zenoh::session_config`]). Payloads are the recording's JSON messages; the
//! remote recording writes them into its MCAP byte for byte.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use zenoh::Wait;

use finstack_config::RecordingEncoding;
use finstack_data::trajectory::TRAJECTORY_HEADER;
use finstack_rt::latency::{LatencyFigures, LatencyHistogram};
use finstack_rt::{now_ns, termination_requested};
use finstack_view::top::{TopError, TopState};
use finstack_wire::encoding::{self, Encodable};
use finstack_wire::ipc::TopicSample;
use finstack_wire::recording::{epoch_offset_ns, fin_channel, Recordable};
use finstack_wire::samples::{
    command_flags, CommandSample, ControlReply, ControlSample, ParamSample, StallSample, StateSample, TelemetrySample,
    ValveSample,
};
use finstack_wire::zenoh::{open_session, session_err, Endpoint, Keys, Side, ZenohError};

/// Samples a remote subscription may hold before Zenoh's receive path waits for the reader.
const RECEIVE_QUEUE: usize = 1 << 16;

/// Where the remote stack is (`--connect`, `--namespace`, `--zenoh-config`).
#[derive(Debug, Clone, Default, clap::Args)]
pub struct RemoteArgs {
    /// The Zenoh endpoint of a stack's bridge (`finstack run --bridge …`), e.g.
    /// tcp/10.77.0.1:7447 or tls/rig.lab:7447.
    #[arg(long, value_name = "ENDPOINT")]
    pub connect: Option<Endpoint>,
    /// The key namespace the bridge publishes under (its `--bridge-namespace`).
    #[arg(long, value_name = "NS", requires = "connect")]
    pub namespace: Option<String>,
    /// A Zenoh config file (JSON5) as the base, e.g. with the TLS certificates.
    #[arg(long, value_name = "FILE", requires = "connect")]
    pub zenoh_config: Option<PathBuf>,
}

/// Why a remote command failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RemoteError {
    /// Zenoh failed (or the namespace was bad).
    #[error(transparent)]
    Zenoh(#[from] ZenohError),
    /// A file of the remote recording could not be written.
    #[error("writing {path}: {detail}")]
    Write {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        detail: String,
    },
    /// The bridge refused the request, or the controller did.
    #[error("{why}")]
    Refused {
        /// The fin.
        fin: u32,
        /// Why, in words.
        why: String,
    },
    /// Nothing answered.
    #[error("fin {fin}: no answer from a bridge at {endpoint} within {timeout:?} (is the stack running with --bridge there, and this --namespace?)")]
    NoAnswer {
        /// The fin.
        fin: u32,
        /// Where we asked.
        endpoint: String,
        /// How long we waited.
        timeout: Duration,
    },
}

impl RemoteArgs {
    fn keys(&self) -> Result<Keys, ZenohError> {
        self.namespace.as_deref().map_or_else(|| Ok(Keys::default()), Keys::new)
    }

    pub(crate) fn open(&self) -> Result<(zenoh::Session, Keys, &Endpoint), RemoteError> {
        let keys = self.keys()?;
        let ep = self.connect.as_ref().ok_or(ZenohError::Endpoint {
            value: String::new(),
            rule: "--connect is required: the bridge's endpoint",
        })?;
        Ok((open_session(Side::Connect, ep, self.zenoh_config.as_deref(), false)?, keys, ep))
    }

    /// [`RemoteArgs::open`], subscribed to every key of the bridge (`keys.all()`) through a
    /// queue of [`RECEIVE_QUEUE`] samples: what `record` and `foxglove --connect` read.
    pub(crate) fn subscribe_all(&self) -> Result<(zenoh::Session, Keys, &Endpoint, AllKeys), RemoteError> {
        let (session, keys, ep) = self.open()?;
        let sub = session
            .declare_subscriber(keys.all())
            .with(zenoh::handlers::FifoChannel::new(RECEIVE_QUEUE))
            .wait()
            .map_err(session_err("subscribe"))?;
        Ok((session, keys, ep, sub))
    }
}

/// A subscription to every key of a bridge ([`RemoteArgs::subscribe_all`]).
pub(crate) type AllKeys = zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>;

/// `finstack top --connect`: the same view as `finstack top`, fed from the bridge's
/// `<ns>/fin/<id>/telemetry` and `<ns>/host/<controller core>/stall`. With `snapshot`, no
/// terminal: collects for that long, then prints one frame (`width` × `height`) on stdout.
pub fn top(
    remote: &RemoteArgs,
    mut state: TopState,
    refresh: Duration,
    snapshot: Option<(Duration, u16, u16)>,
) -> Result<(), TopError> {
    let (session, keys, ep) = remote.open().map_err(|e| TopError::Remote(e.to_string()))?;
    let telemetry = session
        .declare_subscriber(keys.every_fin(TelemetrySample::TOPIC))
        .with(zenoh::handlers::FifoChannel::new(RECEIVE_QUEUE))
        .wait()
        .map_err(|e| TopError::Remote(session_err("subscribe")(e).to_string()))?;
    let params = session
        .declare_subscriber(keys.every_fin(ParamSample::TOPIC))
        .with(zenoh::handlers::FifoChannel::new(RECEIVE_QUEUE))
        .wait()
        .map_err(|e| TopError::Remote(session_err("subscribe")(e).to_string()))?;
    let stalls = session
        .declare_subscriber(keys.host(state.controller_core(), StallSample::TOPIC))
        .with(zenoh::handlers::FifoChannel::new(RECEIVE_QUEUE))
        .wait()
        .map_err(|e| TopError::Remote(session_err("subscribe")(e).to_string()))?;
    let mut drain = |state: &mut TopState| -> Result<usize, TopError> {
        while let Ok(Some(s)) = stalls.try_recv() {
            if let Ok(stall) = serde_json::from_slice::<StallSample>(&s.payload().to_bytes()) {
                state.observe_stall(&stall);
            }
        }
        while let Ok(Some(s)) = params.try_recv() {
            let Some(key) = keys.parse(s.key_expr().as_str()) else { continue };
            if let Ok(c) = serde_json::from_slice::<ParamSample>(&s.payload().to_bytes()) {
                state.observe_params(key.id, &c);
            }
        }
        let mut n = 0;
        while let Ok(Some(s)) = telemetry.try_recv() {
            let Some(key) = keys.parse(s.key_expr().as_str()) else { continue };
            if let Ok(t) = serde_json::from_slice::<TelemetrySample>(&s.payload().to_bytes()) {
                state.observe(key.id, &t);
                n += 1;
            }
        }
        Ok(n)
    };
    state = state.with_title(format!("finstack top  ·  {ep}  ·  {}", keys.namespace()));
    match snapshot {
        None => finstack_view::top::show(&mut drain, &mut state, refresh),
        Some((after, width, height)) => {
            finstack_rt::install_termination_handler();
            let end = Instant::now() + after;
            while Instant::now() < end && !termination_requested() {
                drain(&mut state)?;
                std::thread::sleep(Duration::from_millis(20));
            }
            drain(&mut state)?;
            state.advance(now_ns());
            print!("{}", finstack_view::top::render_to_string(&state, width, height));
            Ok(())
        }
    }
}

/// What `finstack record --connect` writes to `remote.json`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RemoteRecordReport {
    /// The endpoint connected to.
    pub endpoint: String,
    /// The key namespace.
    pub namespace: String,
    /// MCAP channel (`/fin/<id>/<topic>`, `/host/<core>/stall`) → messages recorded.
    pub recorded: BTreeMap<String, u64>,
    /// Payloads that were not the JSON of their topic's sample (none in a healthy link).
    pub undecodable: u64,
    /// Telemetry rows written, per fin.
    pub trajectory_rows: BTreeMap<u32, u64>,
    /// Telemetry: the cycle's release → received here, ns (the stack's and the bridge's and
    /// the network's latency together; CLOCK_MONOTONIC on both ends, so it means something
    /// only when both are one machine's clock, e.g. two network namespaces).
    pub release_to_receive_ns: Option<LatencyFigures>,
    /// Telemetry: the controller's send → received here, ns (the bridge and the network).
    pub publish_to_receive_ns: Option<LatencyFigures>,
    /// The recording ended at every fin's last cycle (`--until-last`).
    pub saw_last: bool,
}

struct FinTrajectory {
    file: BufWriter<File>,
    rows: u64,
}

/// `finstack record --connect <endpoint> --out DIR`: writes `recording.mcap` (the logger's
/// channels and schemas, in `encoding`: each message received as JSON is decoded and
/// written as the logger writes it, in zstd chunks) and
/// `trajectory.csv` (`fins/<id>/trajectory.csv` for each fin when `fins` has more than one),
/// plus `remote.json` and two latency `.hgrm`s. Prints `connected to <endpoint>` once the
/// bridge is reached. Runs until SIGINT/SIGTERM, `duration`, or with `until_last` half a
/// second after every fin's last command.
pub fn record(
    remote: &RemoteArgs,
    fins: &[u32],
    out: &Path,
    duration: Option<Duration>,
    until_last: bool,
    encoding: RecordingEncoding,
) -> Result<RemoteRecordReport, RemoteError> {
    let werr = |path: &Path| {
        let path = path.to_path_buf();
        move |e: &dyn std::fmt::Display| RemoteError::Write { path: path.clone(), detail: e.to_string() }
    };
    std::fs::create_dir_all(out).map_err(|e| werr(out)(&e))?;
    let (session, keys, ep, sub) = remote.subscribe_all()?;
    let mcap_path = out.join("recording.mcap");
    let file = File::create(&mcap_path).map_err(|e| werr(&mcap_path)(&e))?;
    let mut mcap = mcap::WriteOptions::new()
        .profile(if encoding == RecordingEncoding::Cdr { "ros2" } else { "" })
        .compression(Some(mcap::Compression::Zstd))
        .library("finstack (remote)")
        .create(BufWriter::new(file))
        .map_err(|e| werr(&mcap_path)(&e))?;
    let mut trajectories = BTreeMap::new();
    for &fin in fins {
        let path = if fins.len() == 1 {
            out.join("trajectory.csv")
        } else {
            let dir = finstack_data::summary::fin_dir(out, fin);
            std::fs::create_dir_all(&dir).map_err(|e| werr(&dir)(&e))?;
            dir.join("trajectory.csv")
        };
        let mut file = BufWriter::new(File::create(&path).map_err(|e| werr(&path)(&e))?);
        writeln!(file, "{TRAJECTORY_HEADER}").map_err(|e| werr(&path)(&e))?;
        trajectories.insert(fin, (path, FinTrajectory { file, rows: 0 }));
    }
    let mut report = RemoteRecordReport {
        endpoint: ep.to_string(),
        namespace: keys.namespace().to_string(),
        ..RemoteRecordReport::default()
    };
    let mut channels: BTreeMap<String, u16> = BTreeMap::new();
    let mut release_hist = LatencyHistogram::new();
    let mut publish_hist = LatencyHistogram::new();
    let offset = epoch_offset_ns();
    let started = Instant::now();
    let mut last_seen: BTreeMap<u32, Instant> = BTreeMap::new();
    finstack_rt::install_termination_handler();
    let mut connected = false;
    loop {
        if !connected && session.info().peers_zid().wait().next().is_some() {
            // Give the subscription a moment to reach the bridge, then say so (scripts and
            // tests start the stack on this line to record it from its first cycle).
            std::thread::sleep(Duration::from_millis(200));
            println!("connected to {ep}");
            let _ = std::io::stdout().flush();
            connected = true;
        }
        if termination_requested() || duration.is_some_and(|d| started.elapsed() >= d) {
            break;
        }
        if until_last
            && !fins.is_empty()
            && fins.iter().all(|f| last_seen.get(f).is_some_and(|t| t.elapsed() >= Duration::from_millis(500)))
        {
            report.saw_last = true;
            break;
        }
        let Ok(Some(sample)) = sub.recv_timeout(Duration::from_millis(50)) else { continue };
        let received_ns = now_ns();
        let Some(key) = keys.parse(sample.key_expr().as_str()) else { continue };
        let bytes = sample.payload().to_bytes();
        let (channel, topic) = match key.scope {
            "fin" if fins.contains(&key.id) => (fin_channel(key.id, key.topic), key.topic),
            "host" if key.topic == StallSample::TOPIC => (format!("/host/{}/stall", key.id), key.topic),
            _ => continue,
        };
        // The recording holds these topics (control and control_reply are not recorded).
        let decoded = match topic {
            StateSample::TOPIC => reencode::<StateSample>(&bytes, encoding).map(|(s, q, b, m)| (s, q, None, b, m)),
            CommandSample::TOPIC => serde_json::from_slice::<CommandSample>(&bytes).ok().map(|c| {
                if c.flags & command_flags::LAST != 0 {
                    last_seen.insert(key.id, Instant::now());
                }
                (
                    c.stamp_ns(),
                    c.seq,
                    None,
                    encoding::encode(&c, encoding),
                    encoding::schema::<CommandSample> as SchemaFn,
                )
            }),
            ValveSample::TOPIC => reencode::<ValveSample>(&bytes, encoding).map(|(s, q, b, m)| (s, q, None, b, m)),
            TelemetrySample::TOPIC => serde_json::from_slice::<TelemetrySample>(&bytes).ok().map(|t| {
                (
                    t.stamp_ns(),
                    t.seq,
                    Some(t),
                    encoding::encode(&t, encoding),
                    encoding::schema::<TelemetrySample> as SchemaFn,
                )
            }),
            StallSample::TOPIC => reencode::<StallSample>(&bytes, encoding).map(|(s, q, b, m)| (s, q, None, b, m)),
            ParamSample::TOPIC => reencode::<ParamSample>(&bytes, encoding).map(|(s, q, b, m)| (s, q, None, b, m)),
            ControlSample::TOPIC | ControlReply::TOPIC => continue,
            _ => None,
        };
        let Some((stamp_ns, seq, telemetry, payload, schema)) = decoded else {
            report.undecodable += 1;
            continue;
        };
        let id = match channels.get(&channel) {
            Some(id) => *id,
            None => {
                let (schema_name, schema_encoding, schema_data) = schema(encoding);
                let schema_id =
                    mcap.add_schema(schema_name, schema_encoding, &schema_data).map_err(|e| werr(&mcap_path)(&e))?;
                let id = mcap
                    .add_channel(schema_id, &channel, encoding::message_encoding(encoding), &BTreeMap::new())
                    .map_err(|e| werr(&mcap_path)(&e))?;
                channels.insert(channel.clone(), id);
                id
            }
        };
        let header = mcap::records::MessageHeader {
            channel_id: id,
            sequence: seq as u32,
            log_time: received_ns + offset,
            publish_time: stamp_ns + offset,
        };
        mcap.write_to_known_channel(&header, &payload).map_err(|e| werr(&mcap_path)(&e))?;
        *report.recorded.entry(channel).or_default() += 1;
        if let Some(t) = telemetry {
            release_hist.record(received_ns.saturating_sub(t.release_ns));
            publish_hist.record(received_ns.saturating_sub(t.publish_ns));
            if let Some((path, traj)) = trajectories.get_mut(&key.id) {
                finstack_data::trajectory::write_row(&mut traj.file, &t.trajectory_row())
                    .map_err(|e| werr(path)(&e))?;
                traj.rows += 1;
            }
        }
    }
    mcap.finish().map_err(|e| werr(&mcap_path)(&e))?;
    mcap.into_inner().flush().map_err(|e| werr(&mcap_path)(&e))?;
    for (fin, (path, mut traj)) in trajectories {
        traj.file.flush().map_err(|e| werr(&path)(&e))?;
        report.trajectory_rows.insert(fin, traj.rows);
    }
    if !release_hist.histogram().is_empty() {
        report.release_to_receive_ns = Some(release_hist.figures());
        report.publish_to_receive_ns = Some(publish_hist.figures());
    }
    let hgrms = [("remote_release_to_receive", release_hist), ("remote_publish_to_receive", publish_hist)];
    finstack_rt::latency::write_hgrm_files(out, &hgrms).map_err(|e| werr(out)(&e))?;
    finstack_stack::process::write_report(out, "remote.json", &report).map_err(|e| werr(out)(&e))?;
    Ok(report)
}

/// A sample received as JSON: its stamp, its sequence number, its bytes in `encoding` and
/// its schema.
type Reencoded = (u64, u64, Vec<u8>, SchemaFn);

/// A type's MCAP schema ([`encoding::schema`]).
type SchemaFn = fn(RecordingEncoding) -> (&'static str, &'static str, Vec<u8>);

fn reencode<T: Recordable + Encodable>(bytes: &[u8], encoding: RecordingEncoding) -> Option<Reencoded> {
    serde_json::from_slice::<T>(bytes)
        .ok()
        .map(|s| (s.stamp_ns(), s.seq(), encoding::encode(&s, encoding), encoding::schema::<T> as SchemaFn))
}

/// `finstack swap --connect`: asks the bridge (a Zenoh query on `<ns>/fin/<fin>/control`) to
/// make fin `fin`'s controller follow source `to`, and returns the controller's answer as
/// [`crate::swap::swap_source`] does; a bridge without `--bridge-allow-control` refuses.
pub fn swap(
    remote: &RemoteArgs,
    cfg: &finstack_config::Config,
    fin: u32,
    to: u32,
    timeout: Duration,
) -> Result<crate::swap::SwapOutcome, RemoteError> {
    let r = exchange(remote, fin, crate::swap::follow_request(to), timeout)?;
    crate::swap::outcome(cfg, fin, to, &r).map_err(|e| RemoteError::Refused { fin, why: e.to_string() })
}

/// Sends `request` to fin `fin`'s controller through the bridge (a Zenoh query on
/// `<ns>/fin/<fin>/control`) and returns the controller's answer; a bridge without
/// `--bridge-allow-control` refuses (`swap --connect`, `set --connect`).
pub fn exchange(
    remote: &RemoteArgs,
    fin: u32,
    request: ControlSample,
    timeout: Duration,
) -> Result<ControlReply, RemoteError> {
    let (session, keys, ep) = remote.open()?;
    let end = Instant::now() + timeout;
    let request = ControlSample { issued_ns: now_ns(), ..request };
    let payload = finstack_wire::encoding::encode_json(&request);
    let no_answer = || RemoteError::NoAnswer { fin, endpoint: ep.to_string(), timeout };
    while Instant::now() < end {
        // Ask once the bridge is connected; a query nobody can answer yet ends without replies.
        if session.info().peers_zid().wait().next().is_none() {
            std::thread::sleep(Duration::from_millis(20));
            continue;
        }
        let replies = session
            .get(keys.fin(fin, ControlSample::TOPIC))
            .payload(payload.clone())
            .timeout(end.saturating_duration_since(Instant::now()).max(Duration::from_millis(10)))
            .wait()
            .map_err(session_err("query"))?;
        if let Ok(reply) = replies.recv() {
            return match reply.result() {
                Ok(sample) => serde_json::from_slice(&sample.payload().to_bytes()).map_err(|e| RemoteError::Refused {
                    fin,
                    why: format!("fin {fin}: the bridge answered with no ControlReply: {e}"),
                }),
                Err(e) => {
                    let why = String::from_utf8_lossy(&e.payload().to_bytes()).into_owned();
                    Err(RemoteError::Refused { fin, why: format!("fin {fin}: {why}") })
                }
            };
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    Err(no_answer())
}
