//! How a sample is recorded: its MCAP channel, its payload encoding and its schema, the
//! same for the logger, the bridge and the remote recorder (readers are in
//! `finstack_data::recording`).

use serde::Serialize;

use crate::encoding::Encodable;

use finstack_rt::now_ns;

use crate::ipc::TopicSample;
use crate::samples::{
    CommandSample, ControlReply, ControlSample, ParamSample, StallSample, StateSample, TelemetrySample, ValveSample,
};

/// How a sample type is recorded.
pub trait Recordable: TopicSample + Encodable {
    /// Per-source sequence number.
    fn seq(&self) -> u64;
    /// Producer id.
    fn source_id(&self) -> u32;
    /// The sample's own CLOCK_MONOTONIC timestamp (publish or measurement time), ns.
    fn stamp_ns(&self) -> u64;
}

/// Implements [`Recordable`] from the name of a sample's timestamp field.
macro_rules! recordable {
    ($($ty:ty => $stamp:ident),* $(,)?) => {$(
        impl Recordable for $ty {
            fn seq(&self) -> u64 {
                self.seq
            }
            fn source_id(&self) -> u32 {
                self.source_id
            }
            fn stamp_ns(&self) -> u64 {
                self.$stamp
            }
        }
    )*};
}

recordable! {
    StateSample => sample_time_ns,
    CommandSample => written_ns,
    ValveSample => applied_ns,
    TelemetrySample => publish_ns,
    ParamSample => applied_ns,
}

/// Implements [`Encodable`]: the ROS 2 message type is `finstack/msg/<Type>`.
macro_rules! encodable {
    ($($ty:ident),* $(,)?) => {$(
        impl Encodable for $ty {
            const MESSAGE_TYPE: &'static str = concat!("finstack/msg/", stringify!($ty));
        }
    )*};
}

encodable!(
    StateSample,
    CommandSample,
    ValveSample,
    TelemetrySample,
    ParamSample,
    StallSample,
    StealSample,
    ControlSample,
    ControlReply
);

impl Recordable for StallSample {
    fn seq(&self) -> u64 {
        self.seq
    }
    fn source_id(&self) -> u32 {
        self.source_id
    }
    fn stamp_ns(&self) -> u64 {
        self.release_ns + self.late_ns
    }
}

/// An operator's request: its issuer has no producer id (`source_id` here is the source the
/// request asks for), so it records as source 0, stamped when it was issued.
impl Recordable for ControlSample {
    fn seq(&self) -> u64 {
        self.seq
    }
    fn source_id(&self) -> u32 {
        0
    }
    fn stamp_ns(&self) -> u64 {
        self.issued_ns
    }
}

/// The controller's answer, stamped when it answered; source 0 as its request.
impl Recordable for ControlReply {
    fn seq(&self) -> u64 {
        self.seq
    }
    fn source_id(&self) -> u32 {
        0
    }
    fn stamp_ns(&self) -> u64 {
        self.answered_ns
    }
}

/// `host/<core>/steal` in the recording: a core's steal time, sampled once a second from
/// `/proc/stat` by the logger (one-tick resolution; supporting evidence for the sentinels).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, serde::Deserialize)]
pub struct StealSample {
    /// Per-core sequence number.
    pub seq: u64,
    /// When it was read, CLOCK_MONOTONIC ns.
    pub sample_ns: u64,
    /// Steal time since the logger started, ns.
    pub steal_ns: u64,
    /// Steal time since the previous sample, ns.
    pub interval_steal_ns: u64,
    /// The core.
    pub core: u32,
    /// Producer id: the core again.
    pub source_id: u32,
}

/// The MCAP channel (topic) of a fin's topic: `/fin/<id>/<topic>`.
pub fn fin_channel(fin: u32, topic: &str) -> String {
    format!("/fin/{fin}/{topic}")
}

/// UNIX-epoch time minus CLOCK_MONOTONIC, ns: converts monotonic stamps to wall time.
pub fn epoch_offset_ns() -> u64 {
    let wall = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64);
    wall.saturating_sub(now_ns())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::encoding::{decode, encode, ros2msg_schema};
    use finstack_config::RecordingEncoding;

    #[test]
    fn a_steal_sample_round_trips_and_has_a_flat_schema() {
        let s = StealSample { seq: 2, sample_ns: u64::MAX, steal_ns: 5, interval_steal_ns: 1, core: 1, source_id: 1 };
        for (encoding, name) in [(RecordingEncoding::Cdr, "cdr"), (RecordingEncoding::Json, "json")] {
            assert_eq!(decode::<StealSample>(&encode(&s, encoding), name).unwrap(), s);
        }
        assert_eq!(ros2msg_schema::<StealSample>().lines().next(), Some("uint64 seq"));
        assert_eq!(StealSample::MESSAGE_TYPE, "finstack/msg/StealSample");
    }

    #[test]
    fn an_operator_request_with_its_parameters_round_trips_in_both_encodings() {
        let mut c =
            ControlSample { seq: 3, request_id: 77, issued_ns: 9, command: 2, n_params: 2, ..Default::default() };
        c.params[0] = crate::samples::ParamValue { param: 4, reserved: 0, value: -0.5 };
        c.params[1] = crate::samples::ParamValue { param: 7, reserved: 0, value: f64::MAX };
        let r = ControlReply {
            seq: 1,
            request_id: 77,
            k: 5,
            age_ns: u64::MAX,
            answered_ns: 12,
            status: 3,
            ..Default::default()
        };
        for (encoding, name) in [(RecordingEncoding::Cdr, "cdr"), (RecordingEncoding::Json, "json")] {
            assert_eq!(decode::<ControlSample>(&encode(&c, encoding), name).unwrap(), c);
            assert_eq!(decode::<ControlReply>(&encode(&r, encoding), name).unwrap(), r);
        }
    }
}
