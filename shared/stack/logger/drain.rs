//! The drains: every waiting sample of a subscription encoded into one buffer, counted in
//! its publisher's entry and written to the open chunk, without an allocation per message.

use finstack_config::{ControllerConfig, RecordingEncoding};
use finstack_rt::alloc as rt_alloc;
use finstack_wire::encoding::{self, Encodable};
use finstack_wire::ipc::{PublisherId, TopicSubscriber};
use finstack_wire::recording::Recordable;

use super::{write_err, LoggerReport, RecorderError, SharedFile, SourceCounts};
use crate::origin::{Origins, Sender};
use std::path::Path;

/// Publishers of one channel whose counts a table holds (a restart adds one; older ones stay).
const PUBLISHERS_PER_CHANNEL: usize = 32;

/// One subscription, its MCAP channel in the current segment, and each publisher's counts.
pub(super) struct Channel<T: Recordable> {
    pub(super) sub: TopicSubscriber<T>,
    pub(super) id: u16,
    /// Whose samples are the topic's own.
    pub(super) origins: Origins,
    /// Per publisher instance, in order of appearance.
    pub(super) counts: Vec<(PublisherId, SourceCounts)>,
}

impl<T: Recordable> Channel<T> {
    /// `sub`, taking the samples of `T`'s sender ([`Sender::of`]) for `fin` only.
    pub(super) fn new(sub: TopicSubscriber<T>, fin: u32, cfg: &ControllerConfig) -> Self {
        let origins = Origins::new(fin, Sender::of::<T>(cfg));
        Self { sub, id: 0, origins, counts: Vec::with_capacity(PUBLISHERS_PER_CHANNEL) }
    }
}

/// Where drained samples go.
pub(super) struct Sink<'a> {
    pub(super) mcap: &'a mut mcap::Writer<SharedFile>,
    pub(super) mcap_path: &'a Path,
    pub(super) report: &'a mut LoggerReport,
    /// The drain's time, UNIX-epoch ns: every message it records was received by then
    /// (one value per drain also compresses to almost nothing).
    pub(super) log_time_ns: u64,
    pub(super) epoch_offset_ns: u64,
    /// false once writing the recording failed: samples are only counted as unwritten.
    pub(super) writing: bool,
    pub(super) encoding: RecordingEncoding,
    pub(super) buf: &'a mut Vec<u8>,
    /// Messages recorded by this drain.
    pub(super) messages: u64,
    /// Allocations of new publishers' look-ups and entries ([`DrainCost`]).
    pub(super) new_publisher_allocations: &'a mut u64,
}

/// Records every sample waiting on `ch` and hands each to `also`, with whether its publisher
/// is the topic's own sender.
pub(super) fn drain_channel<T: Recordable + Encodable>(
    ch: &mut Channel<T>,
    out: &mut Sink<'_>,
    mut also: impl FnMut(bool, &T),
) -> Result<(), RecorderError> {
    let mut result = Ok(());
    let Channel { sub, id, origins, counts } = ch;
    let mut table = ChannelCounts { sub, origins, counts, cost: out.new_publisher_allocations };
    if !out.writing {
        let mut n = 0u64;
        let sub = table.sub;
        sub.drain_with_origin(|publisher, sample| {
            n += 1;
            let own = !table.counts_of(publisher, sample.source_id()).foreign;
            also(own, &sample);
        })?;
        if n > 0 {
            match out.report.unwritten.get_mut(T::TOPIC) {
                Some(v) => *v += n,
                None => {
                    out.report.unwritten.insert(T::TOPIC.to_string(), n);
                }
            }
        }
        return Ok(());
    }
    let channel_id = *id;
    let sub = table.sub;
    sub.drain_with_origin(|origin, sample| {
        if result.is_err() {
            return;
        }
        let counts = table.counts_of(origin, sample.source_id());
        let seq = sample.seq();
        if counts.recorded == 0 {
            counts.first_seq = seq;
            counts.first_stamp_ns = sample.stamp_ns();
        } else if seq > counts.last_seq + 1 {
            counts.lost += seq - counts.last_seq - 1;
        } else if seq <= counts.last_seq {
            counts.out_of_order += 1;
        }
        counts.recorded += 1;
        counts.last_seq = seq;
        counts.last_stamp_ns = sample.stamp_ns();
        let own = !counts.foreign;
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence: seq as u32,
            log_time: out.log_time_ns,
            publish_time: sample.stamp_ns() + out.epoch_offset_ns,
        };
        encoding::encode_into(&sample, out.encoding, out.buf);
        // in memory until the checkpoint (the sink only fails at a commit)
        result = out.mcap.write_to_known_channel(&header, out.buf).map_err(|e| write_err(out.mcap_path, e));
        if result.is_ok() {
            out.messages += 1;
            also(own, &sample);
        }
    })?;
    result
}

/// A channel's publisher table, borrowed apart from its subscriber.
struct ChannelCounts<'a, T: Recordable> {
    sub: &'a TopicSubscriber<T>,
    origins: &'a mut Origins,
    counts: &'a mut Vec<(PublisherId, SourceCounts)>,
    /// Allocations made for new publishers.
    cost: &'a mut u64,
}

impl<T: Recordable> ChannelCounts<'_, T> {
    /// The counts of publisher `p`: found by id, or a new entry (the one allocation a new
    /// publisher costs, with its look-up).
    fn counts_of(&mut self, p: PublisherId, source_id: u32) -> &mut SourceCounts {
        let i = match self.counts.iter().position(|(id, _)| *id == p) {
            Some(i) => i,
            None => {
                let before = rt_alloc::rt_allocations();
                let foreign = !self.origins.admits(p, self.sub);
                let counts = SourceCounts { source_id, publisher: p.to_string(), foreign, ..Default::default() };
                self.counts.push((p, counts));
                *self.cost += rt_alloc::rt_allocations() - before;
                self.counts.len() - 1
            }
        };
        &mut self.counts[i].1
    }
}
