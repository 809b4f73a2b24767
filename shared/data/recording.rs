//! Reading a run's recording: its segments (`recording.mcap`, `recording.1.mcap`, …) and
//! their messages, for the merge, the report, the export, the bench and the tests. The file
//! is mapped and scanned, so a long run's recording is read in the memory of what the caller
//! keeps. Both of the logger's encodings are read (`finstack_wire::encoding`): a CDR
//! message is decoded by its schema's type and handed on in the same JSON form as a JSON one.

use std::path::{Path, PathBuf};

/// The file name of `stem.ext` in segment `n`: `stem.ext` for 0, `stem.n.ext` after that.
pub fn segment_file(stem: &str, ext: &str, n: u32) -> String {
    if n == 0 {
        format!("{stem}.{ext}")
    } else {
        format!("{stem}.{n}.{ext}")
    }
}

/// The first segment number whose recording does not exist yet in `dir`.
pub fn next_segment(dir: &Path) -> u32 {
    (0..).find(|n| !dir.join(segment_file("recording", "mcap", *n)).exists()).unwrap_or(0)
}

/// Whether `bytes` is a finished MCAP file (magic at both ends and a readable footer).
pub fn is_finished_mcap(bytes: &[u8]) -> bool {
    mcap::read::footer(bytes).is_ok()
}

/// Whether the file at `path` is a finished MCAP, from its first and last bytes only (a
/// long run's recording is GBs). An unreadable file is not.
pub fn is_finished_mcap_file(path: &Path) -> bool {
    use std::io::{Read, Seek, SeekFrom};
    const TAIL: u64 = 64; // footer record (29 bytes) and magic (8), with room
    let Ok(mut file) = std::fs::File::open(path) else { return false };
    let Ok(len) = file.metadata().map(|m| m.len()) else { return false };
    let mut bytes = Vec::new();
    if len <= 8 + TAIL {
        return file.read_to_end(&mut bytes).is_ok() && is_finished_mcap(&bytes);
    }
    let mut head = [0u8; 8];
    let mut tail = vec![0u8; TAIL as usize];
    let read = file
        .read_exact(&mut head)
        .and_then(|()| file.seek(SeekFrom::End(-(TAIL as i64))))
        .and_then(|_| file.read_exact(&mut tail));
    if read.is_err() {
        return false;
    }
    bytes.extend_from_slice(&head);
    bytes.extend_from_slice(&tail);
    is_finished_mcap(&bytes)
}

/// One recorded message: the topic (last component of the channel, e.g. `telemetry`) and its
/// sample as JSON (serde field names; a non-finite float is `null`), whatever its encoding.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedMessage {
    /// `state`, `command`, `valve` or `telemetry`.
    pub topic: String,
    /// The fin of a `/fin/<id>/<topic>` channel (`None` for the host's channels).
    pub fin: Option<u32>,
    /// The sample as recorded.
    pub value: serde_json::Value,
}

impl RecordedMessage {
    /// An unsigned integer field (0 when absent).
    pub fn u64(&self, field: &str) -> u64 {
        self.value.get(field).and_then(serde_json::Value::as_u64).unwrap_or(0)
    }
}

/// Every message of the MCAP file at `path`, in file order. Reading stops at the first
/// unreadable record (the partial chunk of a logger killed during a checkpoint's write). A
/// missing or unreadable file gives nothing.
pub fn read_recording(path: &Path) -> Vec<RecordedMessage> {
    let mut all = Vec::new();
    for_each_message(path, &|_| true, &mut |m| all.push(m));
    all
}

/// Calls `f` with each message of the MCAP file at `path` whose channel topic `keep` admits,
/// in file order, as [`read_recording`] reads them. The file is streamed through the mcap
/// crate's `io::MessageReader` (one chunk in memory at a time), and a payload is decoded only
/// for a channel `keep` admits: a long run's recording of many fins (GBs) is scanned in the
/// memory of what `f` keeps.
fn for_each_message(path: &Path, keep: &dyn Fn(&str) -> bool, f: &mut dyn FnMut(RecordedMessage)) {
    let Ok(file) = std::fs::File::open(path) else { return };
    let reader = mcap::io::MessageReader::new(std::io::BufReader::with_capacity(1 << 20, file));
    for msg in reader.map_while(Result::ok) {
        let channel = &msg.channel.topic;
        if !keep(channel) {
            continue;
        }
        let topic = channel.rsplit('/').next().unwrap_or_default().to_string();
        let fin = channel.strip_prefix("/fin/").and_then(|r| r.split('/').next()).and_then(|id| id.parse().ok());
        let schema = msg.channel.schema.as_ref().map_or("", |s| s.name.as_str());
        if let Some(value) = decode_value(&msg.channel.message_encoding, schema, &msg.data) {
            f(RecordedMessage { topic, fin, value });
        }
    }
}

/// The JSON form of a recorded payload: JSON as it is; CDR decoded as the sample type its
/// schema names (`finstack/msg/<Type>`). `None` for anything else.
pub fn decode_value(message_encoding: &str, schema: &str, data: &[u8]) -> Option<serde_json::Value> {
    match message_encoding {
        "json" => serde_json::from_slice(data).ok(),
        _ => with_sample(message_encoding, schema, data, |s| s.to_value().ok()),
    }
}

/// The payload as JSON text, fields in the sample's order (for CSV columns): JSON as it is;
/// CDR decoded as [`decode_value`] does, then written as JSON.
pub fn decode_json_text<'a>(
    message_encoding: &str,
    schema: &str,
    data: &'a [u8],
) -> Option<std::borrow::Cow<'a, [u8]>> {
    match message_encoding {
        "json" => Some(std::borrow::Cow::Borrowed(data)),
        _ => with_sample(message_encoding, schema, data, |s| s.to_vec().ok()).map(std::borrow::Cow::Owned),
    }
}

/// Decodes a CDR payload as the sample type `schema` names and hands it to `f`.
fn with_sample<R>(
    message_encoding: &str,
    schema: &str,
    data: &[u8],
    f: impl Fn(&dyn erased::Sample) -> Option<R>,
) -> Option<R> {
    use finstack_wire::encoding::{decode, Encodable};
    use finstack_wire::recording::StealSample;
    use finstack_wire::samples::*;
    fn typed<T: Encodable + serde::Serialize + 'static, R>(
        data: &[u8],
        f: &dyn Fn(&dyn erased::Sample) -> Option<R>,
    ) -> Option<R> {
        decode::<T>(data, "cdr").ok().and_then(|t| f(&t))
    }
    if message_encoding != "cdr" {
        return None;
    }
    match schema {
        StateSample::MESSAGE_TYPE => typed::<StateSample, R>(data, &f),
        CommandSample::MESSAGE_TYPE => typed::<CommandSample, R>(data, &f),
        ValveSample::MESSAGE_TYPE => typed::<ValveSample, R>(data, &f),
        TelemetrySample::MESSAGE_TYPE => typed::<TelemetrySample, R>(data, &f),
        ParamSample::MESSAGE_TYPE => typed::<ParamSample, R>(data, &f),
        StallSample::MESSAGE_TYPE => typed::<StallSample, R>(data, &f),
        StealSample::MESSAGE_TYPE => typed::<StealSample, R>(data, &f),
        ControlSample::MESSAGE_TYPE => typed::<ControlSample, R>(data, &f),
        ControlReply::MESSAGE_TYPE => typed::<ControlReply, R>(data, &f),
        _ => None,
    }
}

/// A decoded sample of any recorded type, as `serde_json` serialises it.
mod erased {
    /// Any serialisable sample.
    pub trait Sample {
        /// Its JSON value.
        fn to_value(&self) -> Result<serde_json::Value, serde_json::Error>;
        /// Its JSON text.
        fn to_vec(&self) -> Result<Vec<u8>, serde_json::Error>;
    }
    impl<T: serde::Serialize> Sample for T {
        fn to_value(&self) -> Result<serde_json::Value, serde_json::Error> {
            serde_json::to_value(self)
        }
        fn to_vec(&self) -> Result<Vec<u8>, serde_json::Error> {
            serde_json::to_vec(self)
        }
    }
}

/// The recording files of a run directory, segment 0 first: `recording.mcap`,
/// `recording.1.mcap`, … (every segment that exists, up to the first missing number).
pub fn recording_segments(dir: &Path) -> Vec<PathBuf> {
    (0..).map(|n| dir.join(segment_file("recording", "mcap", n))).take_while(|p| p.is_file()).collect()
}

/// Every message of every segment of the run in `dir`, segment by segment in file order. A
/// sample that two segments both hold (a restarted logger is handed the last sample of
/// each topic again) appears twice.
pub fn read_run_recording(dir: &Path) -> Vec<RecordedMessage> {
    let mut all = Vec::new();
    for_each_recorded(dir, |_| true, |m| all.push(m));
    all
}

/// Calls `f` with every message of the run in `dir` (every segment, in the order of
/// [`read_run_recording`]) on a channel whose MCAP topic (`/fin/<id>/<topic>`,
/// `/host/<core>/<topic>`) `keep` admits; the others are skipped unparsed.
pub fn for_each_recorded(dir: &Path, keep: impl Fn(&str) -> bool, mut f: impl FnMut(RecordedMessage)) {
    for path in recording_segments(dir) {
        for_each_message(&path, &keep, &mut f);
    }
}
