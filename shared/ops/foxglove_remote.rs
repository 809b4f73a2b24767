//! `finstack foxglove --connect <endpoint>`: the live view of a stack on another machine, fed
//! from its Zenoh bridge (`finstack run --bridge …` there) instead of iceoryx2.
//!
//! The same server and channels as `fin-foxglove` ([`finstack_stack::foxglove`]): each
//! bridge sample (`<ns>/fin/<id>/<topic>`, `<ns>/host/<core>/stall`, the recording's JSON) is
//! decoded into its typed sample and served as CDR; a fin's telemetry flagged as a deadline
//! miss also on `/fin/<id>/deadline_miss`. The bridge forwards what its stack's topics
//! carried, so the sender check is the bridge's side of the link; a payload that is not its
//! topic's JSON is counted (`undecodable`) and dropped. The log time is the sample's own
//! stamp converted with this machine's clock offset (as `finstack record --connect` does).

use std::collections::BTreeMap;
use std::io::Write;
use std::time::{Duration, Instant};

use zenoh::Wait;

use finstack_rt::termination_requested;
use finstack_stack::foxglove::{
    ChannelIdx, FoxgloveError, FoxgloveReport, LiveAddr, LiveServer, DEADLINE_MISS_TOPIC, SERVING,
};
use finstack_wire::ipc::TopicSample;
use finstack_wire::recording::{fin_channel, Recordable};
use finstack_wire::samples::{
    command_flags, CommandSample, ParamSample, StallSample, StateSample, TelemetrySample, ValveSample,
};
use finstack_wire::zenoh::ZenohError;

use crate::remote::{RemoteArgs, RemoteError};

/// Why the remote live view failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RemoteViewError {
    /// The bridge could not be reached (or the namespace was bad).
    #[error(transparent)]
    Remote(#[from] RemoteError),
    /// Zenoh failed.
    #[error(transparent)]
    Zenoh(#[from] ZenohError),
    /// The WebSocket server failed.
    #[error(transparent)]
    Foxglove(#[from] FoxgloveError),
}

/// One fin's channels.
struct FinChannels {
    state: ChannelIdx,
    command: ChannelIdx,
    valve: ChannelIdx,
    telemetry: ChannelIdx,
    params: ChannelIdx,
    deadline_miss: ChannelIdx,
}

impl FinChannels {
    fn add(server: &mut LiveServer, fin: u32) -> Result<Self, FoxgloveError> {
        Ok(Self {
            state: server.add_fin::<StateSample>(fin)?,
            command: server.add_fin::<CommandSample>(fin)?,
            valve: server.add_fin::<ValveSample>(fin)?,
            telemetry: server.add_fin::<TelemetrySample>(fin)?,
            params: server.add_fin::<ParamSample>(fin)?,
            deadline_miss: server.add::<TelemetrySample>(fin_channel(fin, DEADLINE_MISS_TOPIC))?,
        })
    }
}

/// Serves `bytes`, the JSON of a `T`, on `ch`, and returns the sample; `None` when it is not
/// a `T`'s JSON.
fn serve_json<T: Recordable>(server: &mut LiveServer, ch: ChannelIdx, bytes: &[u8]) -> Option<T> {
    let sample = serde_json::from_slice::<T>(bytes).ok()?;
    server.serve(ch, &sample);
    Some(sample)
}

/// Serves the remote stack's fins `fins` on `listen` until SIGINT/SIGTERM or `duration`.
/// Prints `finstack foxglove: serving ws://HOST:PORT` on stderr once the server listens, and
/// `connected to <endpoint>` on stdout once the bridge is reached. Returns the counts.
pub fn serve(
    remote: &RemoteArgs,
    fins: &[u32],
    listen: &LiveAddr,
    duration: Option<Duration>,
) -> Result<FoxgloveReport, RemoteViewError> {
    let mut server = LiveServer::start(listen)?;
    let mut channels = BTreeMap::new();
    for &fin in fins {
        channels.insert(fin, FinChannels::add(&mut server, fin)?);
    }
    let (session, keys, ep, sub) = remote.subscribe_all()?;
    eprintln!("finstack foxglove: {SERVING} {}", server.url());
    let mut report = FoxgloveReport {
        source: format!("zenoh {ep} ({})", keys.namespace()),
        fins: fins.to_vec(),
        ..Default::default()
    };
    // A core's stall channel appears with its first stall (the remote stack's cores are its own).
    let mut stalls: BTreeMap<u32, ChannelIdx> = BTreeMap::new();
    let started = Instant::now();
    let mut connected = false;
    finstack_rt::install_termination_handler();
    loop {
        if !connected && session.info().peers_zid().wait().next().is_some() {
            println!("connected to {ep}");
            let _ = std::io::stdout().flush();
            connected = true;
        }
        if termination_requested() || duration.is_some_and(|d| started.elapsed() >= d) {
            break;
        }
        let Ok(Some(sample)) = sub.recv_timeout(Duration::from_millis(50)) else { continue };
        let Some(key) = keys.parse(sample.key_expr().as_str()) else { continue };
        let bytes = sample.payload().to_bytes();
        let served = match (key.scope, key.topic) {
            ("host", StallSample::TOPIC) => {
                let ch = match stalls.get(&key.id) {
                    Some(&ch) => ch,
                    None => {
                        let ch = server.add::<StallSample>(format!("/host/{}/stall", key.id))?;
                        stalls.insert(key.id, ch);
                        ch
                    }
                };
                serve_json::<StallSample>(&mut server, ch, &bytes).is_some()
            }
            ("fin", topic) => {
                let Some(f) = channels.get(&key.id) else { continue };
                match topic {
                    StateSample::TOPIC => serve_json::<StateSample>(&mut server, f.state, &bytes).is_some(),
                    CommandSample::TOPIC => serve_json::<CommandSample>(&mut server, f.command, &bytes).is_some(),
                    ValveSample::TOPIC => serve_json::<ValveSample>(&mut server, f.valve, &bytes).is_some(),
                    ParamSample::TOPIC => serve_json::<ParamSample>(&mut server, f.params, &bytes).is_some(),
                    TelemetrySample::TOPIC => match serve_json::<TelemetrySample>(&mut server, f.telemetry, &bytes) {
                        Some(t) if t.flags & command_flags::DEADLINE_MISS != 0 => {
                            server.serve(f.deadline_miss, &t);
                            true
                        }
                        Some(_) => true,
                        None => false,
                    },
                    // control and control_reply are not part of the view
                    _ => continue,
                }
            }
            _ => continue,
        };
        if !served {
            report.undecodable += 1;
        }
    }
    server.fill(&mut report);
    server.stop();
    report.finished = true;
    Ok(report)
}
