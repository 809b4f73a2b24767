//! Latency recording (DESIGN.md §3): preallocated hdrhistogram histograms in nanoseconds,
//! summaries, the `.hgrm` percentile-distribution text, and a bounded outlier log.
//!
//! ```
//! use finstack_rt::latency::LatencyHistogram;
//! let mut h = LatencyHistogram::new();
//! for v in [40_000, 41_000, 9_500_000] { h.record(v); } // ns; never allocates
//! let f = h.figures();
//! assert_eq!((f.count, f.max), (3, h.histogram().max()));
//! ```

use std::io::{self, Write};

use hdrhistogram::Histogram;
use serde::{Deserialize, Serialize};

use crate::evidence::CycleEvidence;

/// Smallest recordable value, ns.
pub const LOWEST_NS: u64 = 1;
/// Largest recordable value: 60 s in ns. Larger values are clamped to it (and still counted).
pub const HIGHEST_NS: u64 = 60_000_000_000;
/// Significant decimal digits kept by the histograms (0.1 % value resolution).
pub const SIGNIFICANT_DIGITS: u8 = 3;
/// `.hgrm` values are printed in microseconds (ns / 1000).
pub const HGRM_UNIT_RATIO: f64 = 1000.0;

/// A fixed-range histogram of latencies in ns: 1 ns … 60 s, 3 significant digits (~216 KiB,
/// allocated once in `new`). Recording never allocates.
#[derive(Debug, Clone)]
pub struct LatencyHistogram {
    hist: Histogram<u64>,
}

impl Default for LatencyHistogram {
    fn default() -> Self {
        Self::new()
    }
}

impl LatencyHistogram {
    /// An empty histogram.
    pub fn new() -> Self {
        let hist = Histogram::new_with_bounds(LOWEST_NS, HIGHEST_NS, SIGNIFICANT_DIGITS).expect("valid bounds");
        Self { hist }
    }

    /// Records one value in ns (0 is recorded as 1 ns, values above 60 s as 60 s).
    pub fn record(&mut self, ns: u64) {
        self.hist.saturating_record(ns.max(LOWEST_NS));
    }

    /// The underlying histogram.
    pub fn histogram(&self) -> &Histogram<u64> {
        &self.hist
    }

    /// A copy corrected for coordinated omission: for each value v ≥ 2·period, synthetic
    /// values v − period, v − 2·period, … are added (the releases a stalled loop could not
    /// observe).
    pub fn corrected(&self, period_ns: u64) -> Self {
        Self { hist: self.hist.clone_correct(period_ns) }
    }

    /// Count, min, percentiles and max.
    pub fn figures(&self) -> LatencyFigures {
        LatencyFigures::of(&self.hist)
    }

    /// Adds another histogram's counts.
    pub fn add(&mut self, other: &LatencyHistogram) {
        self.hist.add(&other.hist).expect("same bounds");
    }

    /// Writes the percentile distribution (see [`write_hgrm`]) to `path`.
    pub fn write_hgrm_file(&self, path: &std::path::Path) -> io::Result<()> {
        let mut f = io::BufWriter::new(std::fs::File::create(path)?);
        write_hgrm(&self.hist, &mut f)?;
        f.flush()
    }
}

/// The summary of one measure in `summary.json` (`latency_ns`), all in ns.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct LatencyFigures {
    /// Number of values.
    pub count: u64,
    /// Smallest value.
    pub min: u64,
    /// Median.
    pub p50: u64,
    /// 99th percentile.
    pub p99: u64,
    /// 99.9th percentile.
    pub p999: u64,
    /// 99.99th percentile.
    pub p9999: u64,
    /// Largest value.
    pub max: u64,
    /// Arithmetic mean.
    pub mean: f64,
}

impl LatencyFigures {
    /// Figures of a histogram (all zero when empty).
    pub fn of(h: &Histogram<u64>) -> Self {
        if h.is_empty() {
            return Self::default();
        }
        Self {
            count: h.len(),
            min: h.min(),
            p50: h.value_at_quantile(0.5),
            p99: h.value_at_quantile(0.99),
            p999: h.value_at_quantile(0.999),
            p9999: h.value_at_quantile(0.9999),
            max: h.max(),
            mean: h.mean(),
        }
    }
}

/// Writes HdrHistogram's percentile-distribution text (Java `outputPercentileDistribution`,
/// 5 ticks per half-distance), values in µs: a `Value Percentile TotalCount 1/(1-Percentile)`
/// header, one row per step, and the `#[Mean …]`, `#[Max …]`, `#[Buckets …]` footer. Plotters
/// such as HdrHistogram's `plotFiles.html` read it as is.
pub fn write_hgrm<W: Write>(h: &Histogram<u64>, w: &mut W) -> io::Result<()> {
    let r = HGRM_UNIT_RATIO;
    writeln!(w, "{:>12} {:>14} {:>10} {:>14}", "Value", "Percentile", "TotalCount", "1/(1-Percentile)")?;
    writeln!(w)?;
    let mut total = 0u64;
    if !h.is_empty() {
        for v in h.iter_quantiles(5) {
            total += v.count_since_last_iteration();
            let value = h.highest_equivalent(v.value_iterated_to()) as f64 / r;
            let q = v.quantile_iterated_to();
            if q < 1.0 {
                writeln!(w, "{:>12.3} {:>2.12} {:>10} {:>14.2}", value, q, total, 1.0 / (1.0 - q))?;
            } else {
                writeln!(w, "{:>12.3} {:>2.12} {:>10}", value, q, total)?;
            }
        }
    }
    let (mean, stdev, max) =
        if h.is_empty() { (0.0, 0.0, 0.0) } else { (h.mean() / r, h.stdev() / r, h.max() as f64 / r) };
    writeln!(w, "#[Mean    = {:>12.3}, StdDeviation   = {:>12.3}]", mean, stdev)?;
    writeln!(w, "#[Max     = {:>12.3}, Total count    = {:>12}]", max, h.len())?;
    let sub_buckets = (2.0 * 10f64.powi(i32::from(SIGNIFICANT_DIGITS))).log2().ceil().exp2() as u64;
    writeln!(w, "#[Buckets = {:>12}, SubBuckets     = {:>12}]", h.buckets(), sub_buckets)
}

/// One row of a `.hgrm` file.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HgrmRow {
    /// Value in µs.
    pub value_us: f64,
    /// Percentile as a fraction in [0, 1].
    pub quantile: f64,
    /// Values ≤ this one.
    pub total_count: u64,
}

/// A parsed `.hgrm` file.
#[derive(Debug, Clone, PartialEq)]
pub struct Hgrm {
    /// The rows.
    pub rows: Vec<HgrmRow>,
    /// `#[Mean = …]` in µs.
    pub mean_us: f64,
    /// `#[Max = …]` in µs.
    pub max_us: f64,
    /// `Total count`.
    pub total_count: u64,
}

/// Parses a `.hgrm` file written by [`write_hgrm`] (or by HdrHistogram's Java/C tools).
pub fn parse_hgrm(text: &str) -> Result<Hgrm, String> {
    let mut lines = text.lines();
    let header = lines.next().ok_or("empty file")?;
    if !header.contains("Value") || !header.contains("Percentile") || !header.contains("TotalCount") {
        return Err(format!("bad header {header:?}"));
    }
    let mut rows = Vec::new();
    let (mut mean_us, mut max_us, mut total_count) = (None, None, None);
    let field = |line: &str, key: &str| -> Option<String> {
        let rest = &line[line.find(key)? + key.len()..];
        let rest = rest.trim_start().strip_prefix('=')?.trim_start();
        Some(rest.split([',', ']']).next()?.trim().to_string())
    };
    for line in lines {
        let t = line.trim();
        if t.is_empty() {
            continue;
        }
        if t.starts_with("#[") {
            if t.starts_with("#[Mean") {
                mean_us = field(t, "Mean").and_then(|v| v.parse().ok());
            } else if t.starts_with("#[Max") {
                max_us = field(t, "Max").and_then(|v| v.parse().ok());
                total_count = field(t, "Total count").and_then(|v| v.parse().ok());
            }
            continue;
        }
        let cols: Vec<&str> = t.split_whitespace().collect();
        if cols.len() < 3 {
            return Err(format!("bad row {t:?}"));
        }
        let p = |s: &str| s.parse::<f64>().map_err(|e| format!("bad number {s:?}: {e}"));
        rows.push(HgrmRow {
            value_us: p(cols[0])?,
            quantile: p(cols[1])?,
            total_count: cols[2].parse().map_err(|e| format!("bad count {:?}: {e}", cols[2]))?,
        });
    }
    Ok(Hgrm {
        rows,
        mean_us: mean_us.ok_or("no #[Mean] footer")?,
        max_us: max_us.ok_or("no #[Max] footer")?,
        total_count: total_count.ok_or("no Total count")?,
    })
}

/// One cycle worth naming in a report: a deadline miss or a skip.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Outlier {
    /// Cycle index.
    pub k: u64,
    /// Release time, CLOCK_MONOTONIC ns.
    pub release_ns: u64,
    /// The measured value (response or lateness), ns.
    pub value_ns: u64,
    /// Where the cycle's time went, from the late thread's own clocks (unmeasured when it
    /// has none: a bare timer loop, the valve driver, an older report).
    #[serde(default, skip_serializing_if = "CycleEvidence::is_unmeasured")]
    pub evidence: CycleEvidence,
}

impl Outlier {
    /// An outlier without evidence.
    pub fn new(k: u64, release_ns: u64, value_ns: u64) -> Self {
        Self { k, release_ns, value_ns, evidence: CycleEvidence::default() }
    }

    /// The same outlier with the cycle's `evidence`.
    pub fn with_evidence(self, evidence: CycleEvidence) -> Self {
        Self { evidence, ..self }
    }
}

/// A preallocated list of outliers: `push` never allocates; past its capacity it only counts.
#[derive(Debug, Clone)]
pub struct OutlierLog {
    events: Vec<Outlier>,
    dropped: u64,
}

impl OutlierLog {
    /// Room for `capacity` events.
    pub fn with_capacity(capacity: usize) -> Self {
        Self { events: Vec::with_capacity(capacity), dropped: 0 }
    }

    /// Logs an event, or counts it as dropped when full.
    pub fn push(&mut self, e: Outlier) {
        if self.events.len() < self.events.capacity() {
            self.events.push(e);
        } else {
            self.dropped += 1;
        }
    }

    /// The logged events.
    pub fn events(&self) -> &[Outlier] {
        &self.events
    }

    /// Events logged so far: a mark for [`OutlierLog::amend_from`].
    pub fn len(&self) -> usize {
        self.events.len()
    }

    /// Whether none is logged.
    pub fn is_empty(&self) -> bool {
        self.events.is_empty()
    }

    /// Calls `f` on each event logged since the mark `from` (to add what was known only
    /// after it was pushed: the evidence of the rest of its cycle). No allocation.
    pub fn amend_from(&mut self, from: usize, f: impl FnMut(&mut Outlier)) {
        self.events.iter_mut().skip(from).for_each(f);
    }

    /// Events that did not fit.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }
}

/// Writes `<dir>/<name>.hgrm` (percentile text) and `<dir>/<name>.hist` (lossless, compressed
/// base64: see [`write_hist_file`]) for each named histogram.
pub fn write_hgrm_files(dir: &std::path::Path, named: &[(&str, LatencyHistogram)]) -> io::Result<()> {
    std::fs::create_dir_all(dir)?;
    for (name, h) in named {
        h.write_hgrm_file(&dir.join(format!("{name}.hgrm")))?;
        write_hist_file(h, &dir.join(format!("{name}.hist")))?;
    }
    Ok(())
}

impl LatencyHistogram {
    /// Records `count` occurrences of `ns`.
    pub fn record_n(&mut self, ns: u64, count: u64) {
        let _ = self.hist.record_n(ns.clamp(LOWEST_NS, HIGHEST_NS), count);
    }
}

/// The `.hist` encoding: HdrHistogram's compressed V2 serialization (cookie 0x1c849314, the
/// counts deflated) in standard base64, one line: what `HistogramLogWriter` puts in an
/// interval log and what `HdrHistogram.decode` (Python), `decodeFromCompressedBase64`
/// (JavaScript) and `Histogram.fromString` (Java) read.
pub fn encode_compressed_base64(h: &LatencyHistogram) -> io::Result<String> {
    use base64::Engine as _;
    use hdrhistogram::serialization::Serializer;
    let mut buf = Vec::new();
    hdrhistogram::serialization::V2DeflateSerializer::new()
        .serialize(&h.hist, &mut buf)
        .map_err(|e| io::Error::other(format!("{e:?}")))?;
    Ok(base64::engine::general_purpose::STANDARD.encode(buf))
}

/// Decodes [`encode_compressed_base64`]'s text (surrounding whitespace ignored). Raw V2
/// binary, compressed or not, is accepted too (the `.hist` files of older runs).
pub fn decode_hist(bytes: &[u8]) -> Result<LatencyHistogram, String> {
    use base64::Engine as _;
    let text = std::str::from_utf8(bytes).ok().map(str::trim);
    let binary = match text.map(|t| base64::engine::general_purpose::STANDARD.decode(t)) {
        Some(Ok(b)) => b,
        _ => bytes.to_vec(),
    };
    let h: Histogram<u64> = hdrhistogram::serialization::Deserializer::new()
        .deserialize(&mut binary.as_slice())
        .map_err(|e| format!("{e:?}"))?;
    let mut out = LatencyHistogram::new();
    out.hist.add(&h).map_err(|e| format!("{e:?}"))?;
    Ok(out)
}

/// Writes the histogram losslessly to `path`, conventionally `<measure>.hist`, in the
/// standard compressed-base64 form of [`encode_compressed_base64`] (one line, newline at the
/// end).
pub fn write_hist_file(h: &LatencyHistogram, path: &std::path::Path) -> io::Result<()> {
    std::fs::write(path, encode_compressed_base64(h)? + "\n")
}

/// Reads a histogram written by [`write_hist_file`].
pub fn read_hist_file(path: &std::path::Path) -> io::Result<LatencyHistogram> {
    let bytes = std::fs::read(path)?;
    decode_hist(&bytes).map_err(|e| io::Error::new(io::ErrorKind::InvalidData, format!("{}: {e}", path.display())))
}

/// Interval length of the `.hlog` files, ns.
pub const HLOG_INTERVAL_NS: u64 = 1_000_000_000;

/// Writes an HdrHistogram interval log (`.hlog`, Java `HistogramLogWriter`'s format, via the
/// hdrhistogram crate's `interval_log`) to `path`: `#[StartTime: …]` and `#[BaseTime: …]`
/// (the first value's wall time), the `"StartTimestamp","Interval_Length","Interval_Max",
/// "Interval_Compressed_Histogram"` legend, then one compressed-base64 histogram per
/// [`HLOG_INTERVAL_NS`] of `(stamp_ns, value_ns)` samples (CLOCK_MONOTONIC stamps, sorted or
/// not). Interval_Max is in ms (the Java default ratio 1e6 for ns values). An interval with
/// no sample is written empty, so a stall shows as a hole at its time. `epoch_offset_ns` is
/// UNIX time − CLOCK_MONOTONIC.
pub fn write_interval_log(
    path: &std::path::Path,
    samples: &[(u64, u64)],
    epoch_offset_ns: u64,
    comment: &str,
) -> io::Result<()> {
    use hdrhistogram::serialization::interval_log::IntervalLogWriterBuilder;
    let Some(first) = samples.iter().map(|s| s.0).min() else {
        return Err(io::Error::new(io::ErrorKind::InvalidInput, "no samples for the interval log"));
    };
    let last = samples.iter().map(|s| s.0).max().unwrap_or(first);
    let n = ((last - first) / HLOG_INTERVAL_NS + 1) as usize;
    let mut intervals = vec![LatencyHistogram::new(); n];
    for &(stamp, v) in samples {
        intervals[((stamp - first) / HLOG_INTERVAL_NS) as usize].record(v);
    }
    let base = std::time::UNIX_EPOCH + std::time::Duration::from_nanos(first + epoch_offset_ns);
    let mut serializer = hdrhistogram::serialization::V2DeflateSerializer::new();
    let io_err = |e| io::Error::other(format!("{e}"));
    // Java's order: comments, StartTime, BaseTime, (divisor), the legend, the intervals. The
    // crate writes no legend and repeats the divisor line in every builder's header, so the
    // body's own header line is dropped.
    let mut out = Vec::new();
    IntervalLogWriterBuilder::new()
        .add_comment(comment)
        .with_start_time(base)
        .with_base_time(base)
        .with_max_value_divisor(1e6)
        .begin_log_with(&mut out, &mut serializer)?;
    out.extend_from_slice(
        b"\"StartTimestamp\",\"Interval_Length\",\"Interval_Max\",\"Interval_Compressed_Histogram\"\n",
    );
    let mut body = Vec::new();
    {
        let mut w =
            IntervalLogWriterBuilder::new().with_max_value_divisor(1e6).begin_log_with(&mut body, &mut serializer)?;
        let len = std::time::Duration::from_nanos(HLOG_INTERVAL_NS);
        for (i, h) in intervals.iter().enumerate() {
            let start = std::time::Duration::from_nanos(i as u64 * HLOG_INTERVAL_NS);
            w.write_histogram(&h.hist, start, len, None).map_err(io_err)?;
        }
    }
    let skip = if body.starts_with(b"#[MaxValueDivisor") {
        body.iter().position(|&b| b == b'\n').map_or(0, |i| i + 1)
    } else {
        0
    };
    out.extend_from_slice(&body[skip..]);
    std::fs::write(path, out)
}
