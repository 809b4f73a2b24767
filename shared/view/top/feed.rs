//! The telemetry feeds: one iceoryx2 subscriber per fin, drained into the model each frame.

use super::model::TopState;
use super::{TopError, NODE_NAME};
use crate::wire::ipc::{Ipc, TopicSubscriber, MAX_SUBSCRIBER_BUFFER};
use crate::wire::samples::TelemetrySample;

/// One fin's subscription. Declared before the node so that it is dropped first.
pub(super) struct Feed {
    subscriber: TopicSubscriber<TelemetrySample>,
    ipc: Ipc,
}

pub(super) fn open_feeds(prefix: &str, fins: &[u32]) -> Result<Vec<Feed>, TopError> {
    fins.iter()
        .map(|&fin| {
            let ipc = Ipc::open(prefix, NODE_NAME, fin)?;
            let subscriber = ipc.subscriber::<TelemetrySample>(MAX_SUBSCRIBER_BUFFER)?;
            Ok(Feed { subscriber, ipc })
        })
        .collect()
}

/// Drains every feed into `state`; returns the samples taken.
pub(super) fn drain_feeds(feeds: &[Feed], state: &mut TopState) -> Result<usize, TopError> {
    let mut n = 0;
    for feed in feeds {
        let fin = feed.ipc.fin_id();
        n += feed.subscriber.drain(|s| {
            state.observe(fin, &s);
        })?;
    }
    Ok(n)
}
