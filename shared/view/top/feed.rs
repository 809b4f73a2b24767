//! The telemetry feeds: one iceoryx2 subscriber per fin, and one to the sentinel of the
//! controllers' core, drained into the model each frame (the stalls first).

use super::model::TopState;
use super::{TopError, NODE_NAME};
use finstack_wire::ipc::{Ipc, TopicSubscriber, MAX_SUBSCRIBER_BUFFER};
use finstack_wire::samples::{ParamSample, StallSample, TelemetrySample};

/// One fin's subscription. Declared before the node so that it is dropped first.
struct Feed {
    subscriber: TopicSubscriber<TelemetrySample>,
    /// `fin/<id>/params`: the live changes.
    params: TopicSubscriber<ParamSample>,
    /// The first feed's: `host/<controller core>/stall`.
    stalls: Option<TopicSubscriber<StallSample>>,
    ipc: Ipc,
}

/// What `finstack top` subscribes to: `fin/<id>/telemetry` and `fin/<id>/params` of each fin
/// (one iceoryx2 node each, named [`NODE_NAME`]) and `host/<controller core>/stall`. Usable without a terminal:
/// open, then [`TopFeeds::drain`] into a [`TopState`] and render it headless.
pub struct TopFeeds {
    feeds: Vec<Feed>,
}

impl TopFeeds {
    /// Subscribes to the telemetry of `fins` under the iceoryx2 `prefix`, and to the stalls of
    /// the sentinel of `controller_core`.
    pub fn open(prefix: &str, fins: &[u32], controller_core: u32) -> Result<Self, TopError> {
        open_feeds(prefix, fins, controller_core).map(|feeds| Self { feeds })
    }

    /// Drains every feed into `state`, the stalls first; returns the telemetry samples taken.
    pub fn drain(&self, state: &mut TopState) -> Result<usize, TopError> {
        drain_feeds(&self.feeds, state)
    }
}

fn open_feeds(prefix: &str, fins: &[u32], controller_core: u32) -> Result<Vec<Feed>, TopError> {
    fins.iter()
        .enumerate()
        .map(|(i, &fin)| {
            let ipc = Ipc::open(prefix, NODE_NAME, fin)?;
            let subscriber = ipc.subscriber::<TelemetrySample>(MAX_SUBSCRIBER_BUFFER)?;
            let params = ipc.subscriber::<ParamSample>(64)?;
            let stalls = if i == 0 {
                Some(ipc.subscriber_at::<StallSample>(controller_core, MAX_SUBSCRIBER_BUFFER)?)
            } else {
                None
            };
            Ok(Feed { subscriber, params, stalls, ipc })
        })
        .collect()
}

fn drain_feeds(feeds: &[Feed], state: &mut TopState) -> Result<usize, TopError> {
    for stalls in feeds.iter().filter_map(|f| f.stalls.as_ref()) {
        stalls.drain(|s| state.observe_stall(&s))?;
    }
    let mut n = 0;
    for feed in feeds {
        let fin = feed.ipc.fin_id();
        feed.params.drain(|c| {
            state.observe_params(fin, &c);
        })?;
        n += feed.subscriber.drain(|s| {
            state.observe(fin, &s);
        })?;
    }
    Ok(n)
}
