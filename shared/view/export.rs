//! `finstack export DIR --csv`: the logger's recording as one CSV per topic (DESIGN.md §6, §7),
//! for spreadsheets, pandas and PlotJuggler's CSV loader.
//!
//! `recording.mcap` holds one JSON-encoded channel per topic, `/fin/<id>/<topic>`
//! ([`finstack_stack::logger`]). Each channel becomes `<topic>.csv` in the run directory:
//!
//! - header: `log_time_ns,publish_time_ns`, then the sample's fields in the order of the first
//!   message's JSON keys — the order of the struct's fields in [`finstack_wire::samples`] (a channel
//!   without messages takes the order of its JSON schema's `properties`);
//! - one row per message, in recording order; `log_time_ns` and `publish_time_ns` are the
//!   MCAP record's times (UNIX-epoch ns);
//! - numbers exactly as the recording spells them (the logger's serde_json text: integers in
//!   full, floats as the shortest text that reads back to the same f64) — never parsed and
//!   reprinted; strings unescaped; JSON `null` (a NaN or infinite float in the sample) as an
//!   empty field; nested objects and arrays as their JSON text.
//!
//! ```no_run
//! let files = finstack_view::export::export_csv(std::path::Path::new("runs/default"))?;
//! for f in &files { println!("wrote {}", f.display()); }
//! # Ok::<(), finstack_view::export::ExportError>(())
//! ```

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde_json::value::RawValue;

/// The recording read from a run directory.
pub const RECORDING_FILE: &str = "recording.mcap";
/// The columns every CSV starts with: the MCAP log time and publish time, UNIX-epoch ns.
pub const TIME_COLUMNS: [&str; 2] = ["log_time_ns", "publish_time_ns"];

/// Why an export failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ExportError {
    /// The recording could not be read (missing run directory or `recording.mcap`).
    #[error("reading {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The file is not valid MCAP (e.g. truncated because the logger was killed).
    #[error("{path} is not a readable MCAP file: {source}")]
    Mcap {
        /// The file.
        path: PathBuf,
        /// The parser's reason.
        source: mcap::McapError,
    },
    /// A channel's messages are not JSON.
    #[error("channel {topic}: message encoding {encoding:?} is not supported (only \"json\")")]
    Encoding {
        /// Channel topic.
        topic: String,
        /// Its message encoding.
        encoding: String,
    },
    /// A message (or a schema) is not a JSON object.
    #[error("channel {topic}, message {index}: {detail}")]
    Payload {
        /// Channel topic.
        topic: String,
        /// Message index within the channel, from 0.
        index: u64,
        /// The JSON parser's reason.
        detail: String,
    },
    /// A message has a field the channel's first message did not have (no column for it).
    #[error("channel {topic}, message {index}: field {field:?} is not among the columns of the first message")]
    UnexpectedField {
        /// Channel topic.
        topic: String,
        /// Message index within the channel, from 0.
        index: u64,
        /// The field.
        field: String,
    },
    /// Two channels would write the same CSV file (e.g. the same topic for two fins).
    #[error("channels {topic} and {other} would both write {file}")]
    FileClash {
        /// The second channel's topic.
        topic: String,
        /// The first channel's topic.
        other: String,
        /// The file name.
        file: String,
    },
    /// Writing a CSV file failed.
    #[error("writing {path}: {detail}")]
    Write {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        detail: String,
    },
}

/// A JSON object's members in text order: each key with its CSV cell.
#[derive(Debug, Default)]
struct Fields<'a>(Vec<(String, Cow<'a, str>)>);

/// A JSON object's members in text order, each value as the exact text it was written with.
/// Not a `serde_json::Map`: it would keep one of two repeated keys, reprint numbers and nested
/// JSON through `Value` instead of keeping their text, and keep text order only with
/// `preserve_order`, which would reorder every other `Value` object finstack writes.
struct Members<'a>(Vec<(String, &'a RawValue)>);

impl<'de: 'a, 'a> serde::Deserialize<'de> for Members<'a> {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct MembersVisitor<'a>(std::marker::PhantomData<&'a ()>);
        impl<'de: 'a, 'a> serde::de::Visitor<'de> for MembersVisitor<'a> {
            type Value = Members<'a>;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a JSON object")
            }
            fn visit_map<M: serde::de::MapAccess<'de>>(self, mut map: M) -> Result<Members<'a>, M::Error> {
                let mut members = Vec::with_capacity(map.size_hint().unwrap_or(0));
                while let Some(member) = map.next_entry::<String, &'de RawValue>()? {
                    members.push(member);
                }
                Ok(Members(members))
            }
        }
        deserializer.deserialize_map(MembersVisitor(std::marker::PhantomData))
    }
}

/// Parses a JSON object into its members, in text order, each value as its CSV cell: a string
/// unescaped, `null` empty, anything else (numbers above all) exactly as written. Number text
/// is never turned into an f64 and back: the cell must be the logger's own text.
fn object_members(text: &str) -> Result<Fields<'_>, String> {
    let members: Members<'_> = serde_json::from_str(text).map_err(|e| e.to_string())?;
    let mut fields = Vec::with_capacity(members.0.len());
    for (key, raw) in members.0 {
        let raw = raw.get();
        let cell = match raw.as_bytes().first() {
            Some(b'"') => Cow::Owned(serde_json::from_str::<String>(raw).map_err(|e| e.to_string())?),
            _ if raw == "null" => Cow::Borrowed(""),
            _ => Cow::Borrowed(raw),
        };
        fields.push((key, cell));
    }
    Ok(Fields(fields))
}

/// `<last topic component>.csv` — or `host<core>_<topic>.csv` for the machine's topics, one
/// per core — with characters other than letters, digits, `_`, `-` and `.` replaced by `_`:
/// `/fin/3/telemetry` → `telemetry.csv`, `/host/1/stall` → `host1_stall.csv`.
pub fn csv_file_name(topic: &str) -> String {
    let parts: Vec<&str> = topic.split('/').filter(|part| !part.is_empty()).collect();
    let name = match parts[..] {
        ["host", core, last] => format!("host{core}_{last}"),
        _ => parts.last().unwrap_or(&"channel").to_string(),
    };
    let stem: String =
        name.chars().map(|c| if c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.') { c } else { '_' }).collect();
    format!("{stem}.csv")
}

/// The CSV of one channel, being written.
struct TopicCsv {
    topic: String,
    path: PathBuf,
    columns: Vec<String>,
    writer: csv::Writer<std::fs::File>,
    rows: u64,
}

impl TopicCsv {
    /// Creates the file and writes the header: [`TIME_COLUMNS`], then `columns`.
    fn create(path: PathBuf, topic: &str, columns: Vec<String>) -> Result<Self, ExportError> {
        let err = |e: csv::Error| ExportError::Write { path: path.clone(), detail: e.to_string() };
        let mut writer = csv::Writer::from_path(&path).map_err(err)?;
        writer.write_record(TIME_COLUMNS.iter().copied().chain(columns.iter().map(String::as_str))).map_err(err)?;
        Ok(Self { topic: topic.into(), path, columns, writer, rows: 0 })
    }

    /// Writes one message as a row; a field missing from it leaves its cell empty.
    fn write_row(&mut self, log_time_ns: u64, publish_time_ns: u64, fields: &Fields) -> Result<(), ExportError> {
        let same_order =
            fields.0.len() == self.columns.len() && fields.0.iter().zip(&self.columns).all(|((k, _), c)| k == c);
        let cells: Vec<&str> =
            if same_order { fields.0.iter().map(|(_, cell)| cell.as_ref()).collect() } else { self.reordered(fields)? };
        let (log, publish) = (log_time_ns.to_string(), publish_time_ns.to_string());
        let record = [log.as_str(), publish.as_str()].into_iter().chain(cells);
        self.writer
            .write_record(record)
            .map_err(|e| ExportError::Write { path: self.path.clone(), detail: e.to_string() })?;
        self.rows += 1;
        Ok(())
    }

    /// The cells of a message whose keys differ in order or set from the columns.
    fn reordered<'f>(&self, fields: &'f Fields) -> Result<Vec<&'f str>, ExportError> {
        if let Some((field, _)) = fields.0.iter().find(|(k, _)| !self.columns.contains(k)) {
            return Err(ExportError::UnexpectedField {
                topic: self.topic.clone(),
                index: self.rows,
                field: field.clone(),
            });
        }
        let lookup = |c: &String| fields.0.iter().find(|(k, _)| k == c).map_or("", |(_, cell)| cell.as_ref());
        Ok(self.columns.iter().map(lookup).collect())
    }

    /// Flushes and closes the file; returns its path.
    fn finish(mut self) -> Result<PathBuf, ExportError> {
        self.writer.flush().map_err(|e| ExportError::Write { path: self.path.clone(), detail: e.to_string() })?;
        Ok(self.path)
    }
}

/// The CSVs being written, by channel id, and which topic claimed which file name.
struct Outputs<'a> {
    dir: &'a Path,
    by_channel: BTreeMap<u16, TopicCsv>,
    file_owner: BTreeMap<String, String>,
}

impl Outputs<'_> {
    /// The CSV of `channel`, created with `columns` on first use.
    fn get_or_create(
        &mut self,
        channel: &mcap::Channel,
        columns: impl FnOnce() -> Vec<String>,
    ) -> Result<&mut TopicCsv, ExportError> {
        if !self.by_channel.contains_key(&channel.id) {
            let file = csv_file_name(&channel.topic);
            if let Some(other) = self.file_owner.insert(file.clone(), channel.topic.clone()) {
                return Err(ExportError::FileClash { topic: channel.topic.clone(), other, file });
            }
            let csv = TopicCsv::create(self.dir.join(&file), &channel.topic, columns())?;
            self.by_channel.insert(channel.id, csv);
        }
        Ok(self.by_channel.get_mut(&channel.id).expect("just inserted"))
    }
}

fn parse_fields<'a>(topic: &str, index: u64, data: &'a [u8]) -> Result<Fields<'a>, ExportError> {
    let err = |detail: String| ExportError::Payload { topic: topic.into(), index, detail };
    object_members(std::str::from_utf8(data).map_err(|e| err(e.to_string()))?).map_err(err)
}

/// The column names a channel's JSON schema lists, in its order (none without a schema).
fn schema_columns(channel: &mcap::Channel) -> Result<Vec<String>, ExportError> {
    let Some(schema) = &channel.schema else { return Ok(Vec::new()) };
    let err = |e: String| ExportError::Payload {
        topic: channel.topic.clone(),
        index: 0,
        detail: format!("schema {:?}: {e}", schema.name),
    };
    let text = std::str::from_utf8(&schema.data).map_err(|e| err(e.to_string()))?;
    if schema.encoding == "ros2msg" {
        // `<type> <name>` per line, up to the nested types' definitions (a `===` line)
        let own = text.lines().take_while(|l| !l.starts_with("==="));
        return Ok(own.filter_map(|l| l.split_whitespace().nth(1)).map(str::to_string).collect());
    }
    let properties = object_members(text).map_err(err)?.0.into_iter().find(|(k, _)| k == "properties");
    let Some((_, properties)) = properties else { return Ok(Vec::new()) };
    Ok(object_members(&properties).map_err(err)?.0.into_iter().map(|(k, _)| k).collect())
}

/// Reads the run's recording — `run_dir/recording.mcap` and the segments of restarted
/// loggers after it (`recording.1.mcap`, …), in order — and writes one CSV per channel into
/// `run_dir` (`state.csv`, `command.csv`, `valve.csv`, `telemetry.csv` for a finstack
/// recording; see the module doc for the format). Rows follow the segments' order; a sample
/// that two segments both hold (a restarted logger is handed each topic's last sample again)
/// is exported from both. A channel without messages gets a header-only file. Returns the
/// files written, sorted. Existing files of those names are replaced.
pub fn export_csv(run_dir: &Path) -> Result<Vec<PathBuf>, ExportError> {
    let mut outputs = Outputs { dir: run_dir, by_channel: BTreeMap::new(), file_owner: BTreeMap::new() };
    let mut files = finstack_data::recording::recording_segments(run_dir);
    if files.is_empty() {
        files.push(run_dir.join(RECORDING_FILE)); // reported as missing below
    }
    for path in files {
        export_segment(&path, &mut outputs)?;
    }
    let mut written = outputs.by_channel.into_values().map(TopicCsv::finish).collect::<Result<Vec<_>, _>>()?;
    written.sort();
    Ok(written)
}

fn export_segment(path: &Path, outputs: &mut Outputs<'_>) -> Result<(), ExportError> {
    let file = std::fs::File::open(path).map_err(|source| ExportError::Read { path: path.to_path_buf(), source })?;
    let mcap_err = |source| ExportError::Mcap { path: path.to_path_buf(), source };
    // Streamed, one chunk in memory at a time. A file cut short (a logger killed in the
    // middle of a write, before the next logger repaired it): export everything up to the
    // last complete record.
    let reader = mcap::io::MessageReader::new(std::io::BufReader::with_capacity(1 << 20, &file));
    for (i, message) in reader.enumerate() {
        let message = match message {
            Ok(m) => m,
            Err(e) if i == 0 => return Err(mcap_err(e)),
            Err(_) => break,
        };
        let channel = &message.channel;
        let index = outputs.by_channel.get(&channel.id).map_or(0, |c| c.rows);
        // a CDR message is decoded by its schema's type into the JSON form a JSON one has
        let schema = channel.schema.as_ref().map_or("", |s| s.name.as_str());
        let encoding = channel.message_encoding.as_str();
        if encoding != "json" && encoding != "cdr" {
            return Err(ExportError::Encoding { topic: channel.topic.clone(), encoding: encoding.to_string() });
        }
        let Some(text) = finstack_data::recording::decode_json_text(encoding, schema, &message.data) else {
            return Err(ExportError::Payload {
                topic: channel.topic.clone(),
                index,
                detail: format!("not a CDR message of a finstack schema ({schema:?})"),
            });
        };
        let data: &[u8] = &text;
        let fields = parse_fields(&channel.topic, index, data)?;
        let csv = outputs.get_or_create(channel, || fields.0.iter().map(|(k, _)| k.clone()).collect())?;
        csv.write_row(message.log_time, message.publish_time, &fields)?;
    }
    // (a segment finished at a checkpoint has no summary section); mapped: only the
    // footer and the summary are read
    // SAFETY: a finished run's recording, not written while it is exported.
    let bytes = unsafe { memmap2::Mmap::map(&file) }
        .map_err(|source| ExportError::Read { path: path.to_path_buf(), source })?;
    if let Some(summary) = mcap::Summary::read(&bytes).ok().flatten() {
        let mut silent: Vec<_> =
            summary.channels.values().filter(|c| !outputs.by_channel.contains_key(&c.id)).collect();
        silent.sort_by_key(|c| c.id);
        for channel in silent {
            let columns = schema_columns(channel)?;
            outputs.get_or_create(channel, || columns)?;
        }
    }
    Ok(())
}
