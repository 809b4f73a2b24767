//! Helpers shared by the integration tests that start real processes.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

use finstack::ops::child;

pub mod device;

static SERIAL: Mutex<()> = Mutex::new(());

/// Serialises the real-time tests of one test binary: they pin to the same cores.
pub fn serial() -> MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

/// A unique iceoryx2 prefix for this test process and tag.
pub fn prefix(tag: &str) -> String {
    format!("ft{}{tag}_", std::process::id())
}

/// A config of the repository's `config/` folder.
pub fn config(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("config").join(name)
}

/// A config in `dir`: the embedded default (the paper's sine, lockstep plant) named `name`,
/// plus `text` (whole TOML tables, e.g. `"[loop]\nduration_s = 2.0\n"`).
pub fn write_cfg(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(format!("{name}.toml"));
    std::fs::write(&p, format!("name = \"{name}\"\n{text}")).unwrap();
    p
}

/// A `finstack` command.
pub fn finstack(args: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_finstack"));
    c.args(args);
    c
}

/// One of the stack's binaries, beside `finstack`.
pub fn bin(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_finstack")).with_file_name(name)
}

/// The trajectory `finstack sim` writes for `cfg` (in `dir/sim`).
pub fn sim_trajectory(cfg: &Path, dir: &Path) -> Vec<u8> {
    let out = dir.join("sim");
    run_ok(finstack(&["sim", "--no-report", "--config"]).arg(cfg).arg("--out").arg(&out));
    std::fs::read(out.join("trajectory.csv")).unwrap()
}

/// A quiet `finstack run` of `cfg` into `out` on prefix `pfx`, without the report.
pub fn run_cmd(cfg: &Path, out: &Path, pfx: &str) -> Command {
    let mut c = finstack(&["run", "--quiet", "--no-report", "--ipc-prefix", pfx, "--config"]);
    c.arg(cfg).arg("--out").arg(out);
    c
}

/// Runs a command and requires success.
pub fn run_ok(cmd: &mut Command) -> Output {
    let out = cmd.output().expect("runs");
    assert!(
        out.status.success(),
        "{:?} failed: {}\n{}",
        cmd,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// Files iceoryx2 left in /dev/shm (and its root path) for this prefix.
pub fn shm_left(prefix: &str) -> Vec<String> {
    let mut left = Vec::new();
    for dir in ["/dev/shm", "/tmp/iceoryx2/services", "/tmp/iceoryx2/nodes"] {
        if let Ok(rd) = std::fs::read_dir(dir) {
            for e in rd.flatten() {
                let name = e.file_name().to_string_lossy().into_owned();
                if name.starts_with(prefix) {
                    left.push(format!("{dir}/{name}"));
                }
            }
        }
    }
    left
}

/// Every message of an MCAP file as (topic, the sample as JSON), checking channel metadata:
/// CDR with a `ros2msg` schema (the default) or JSON with a JSON schema.
pub fn mcap_messages(path: &Path) -> Vec<(String, serde_json::Value)> {
    let bytes = std::fs::read(path).unwrap();
    let mut out = Vec::new();
    for msg in mcap::MessageStream::new(&bytes).unwrap().map_while(Result::ok) {
        let topic = msg.channel.topic.rsplit('/').next().unwrap().to_string();
        let schema = msg.channel.schema.as_ref().expect("every channel has a schema");
        let encoding = msg.channel.message_encoding.as_str();
        match encoding {
            "cdr" => assert_eq!(schema.encoding, "ros2msg"),
            "json" => assert_eq!(schema.encoding, "jsonschema"),
            other => panic!("{}: message encoding {other}", msg.channel.topic),
        }
        let value = finstack::data::recording::decode_value(encoding, &schema.name, &msg.data)
            .unwrap_or_else(|| panic!("{}: an undecodable {encoding} payload", msg.channel.topic));
        out.push((topic, value));
    }
    out
}

/// The messages of one topic.
pub fn topic(messages: &[(String, serde_json::Value)], name: &str) -> Vec<serde_json::Value> {
    messages.iter().filter(|(t, _)| t == name).map(|(_, v)| v.clone()).collect()
}

/// A JSON file.
pub fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))).unwrap()
}

/// A child process killed when dropped (so that a failing test leaves nothing running).
pub struct Guard(pub Child);

impl Drop for Guard {
    fn drop(&mut self) {
        child::kill(&mut self.0);
    }
}

/// Starts one of the stack's binaries and waits for its READY line. It runs in a process group
/// of its own and dies with the test's thread, as under `finstack run`.
pub fn start_process(name: &str, args: &[&std::ffi::OsStr]) -> Guard {
    let mut cmd = Command::new(bin(name));
    cmd.args(args).stdout(Stdio::piped());
    let mut guard = Guard(child::spawn(&mut cmd, child::Signal::KILL).unwrap());
    let mut line = String::new();
    std::io::BufRead::read_line(&mut std::io::BufReader::new(guard.0.stdout.take().unwrap()), &mut line).unwrap();
    assert!(line.starts_with("READY"), "{name}: {line:?}");
    guard
}

/// Starts `fin-logger` with `args` (stdout and stderr piped) and waits for its READY line.
pub fn start_logger(args: &[&std::ffi::OsStr]) -> Guard {
    let mut logger =
        Command::new(bin("fin-logger")).args(args).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let mut line = String::new();
    std::io::BufRead::read_line(&mut std::io::BufReader::new(logger.stdout.take().unwrap()), &mut line).unwrap();
    assert!(line.starts_with("READY"), "{line:?}");
    Guard(logger)
}

/// Sends `sig` (a `libc::SIG*` number) to a child.
pub fn signal(child: &Child, sig: i32) {
    let sig = child::Signal::from_named_raw(sig).unwrap_or_else(|| panic!("{sig} is not a signal"));
    // a child that is already gone has nothing left to be told
    let _ = child::signal(child, sig);
}

/// Waits for a child to exit, at most `timeout`.
pub fn wait_exit(child: &mut Child, timeout: Duration) -> std::process::ExitStatus {
    child::wait_timeout(child, timeout).unwrap_or_else(|| panic!("process did not exit within {timeout:?}"))
}

/// Waits until the file at `path` has at least `bytes` bytes.
pub fn wait_for_file(path: &Path, bytes: u64, timeout: Duration) {
    let start = Instant::now();
    while std::fs::metadata(path).map_or(0, |m| m.len()) < bytes {
        assert!(start.elapsed() < timeout, "{} did not grow to {bytes} bytes", path.display());
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The Python interpreter that has the standard readers (PyPI `mcap`, `hdrhistogram`):
/// `$FINSTACK_PYTHON` (`.ci/run` sets it to its venv), else `python3`.
pub fn python() -> String {
    std::env::var("FINSTACK_PYTHON").unwrap_or_else(|_| "python3".to_string())
}

/// Runs `script` with [`python`] and `args`; its stdout must be one JSON value. A missing
/// module is a test failure naming what to install, never a skip.
pub fn run_python(script: &str, args: &[&Path]) -> serde_json::Value {
    let script = format!("{PY_DECODE}\n{script}");
    let out = Command::new(python())
        .arg("-c")
        .arg(&script)
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("cannot run {} (set FINSTACK_PYTHON): {e}", python()));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !stderr.contains("ModuleNotFoundError"),
        "{} lacks a standard reader: {stderr}\nInstall them: python3 -m venv .ci/venv && .ci/venv/bin/pip install \
         hdrhistogram mcap, then FINSTACK_PYTHON=.ci/venv/bin/python (bash .ci/run does this)",
        python()
    );
    assert!(out.status.success(), "python failed: {stderr}");
    serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("python printed no JSON ({e}): {}", String::from_utf8_lossy(&out.stdout)))
}

/// Python that decodes a message as a user would: JSON with `json`, CDR with PyPI
/// `mcap-ros2-support`'s decoder of the channel's `ros2msg` schema; `decoded(schema, channel,
/// message)` is a dict of the sample's fields.
pub const PY_DECODE: &str = r#"
import json
from mcap_ros2.decoder import DecoderFactory
_factory, _decoders = DecoderFactory(), {}
def decoded(schema, channel, message):
    if channel.message_encoding == "json":
        return json.loads(message.data)
    if channel.id not in _decoders:
        _decoders[channel.id] = _factory.decoder_for(channel.message_encoding, schema)
    m = _decoders[channel.id](message.data)
    return {k: getattr(m, k) for k in m.__slots__}
"#;

/// Reads MCAP files with PyPI `mcap` (`make_reader(f).iter_messages()`, as a user would, and
/// [`PY_DECODE`]): per file, `{"summary": bool, "messages": {topic: [[source_id, seq], …]}}`
/// (topic = last path component).
pub const PY_MCAP: &str = r#"
import json, sys
from mcap.reader import make_reader
out = {}
for path in sys.argv[1:]:
    with open(path, "rb") as f:
        reader = make_reader(f)
        msgs = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            v = decoded(schema, channel, message)
            msgs.setdefault(channel.topic.rsplit("/", 1)[-1], []).append([v["source_id"], v["seq"]])
        out[path] = {"summary": reader.get_summary() is not None, "messages": msgs}
print(json.dumps(out))
"#;

/// Decodes `.hist` files with PyPI `hdrhistogram` (`HdrHistogram.decode` of the file's
/// base64 text): per file, `{"count": n, "max": ns}`.
pub const PY_HIST: &str = r#"
import json, sys
from hdrh.histogram import HdrHistogram
out = {}
for path in sys.argv[1:]:
    with open(path) as f:
        h = HdrHistogram.decode(f.read().strip())
    out[path] = {"count": h.get_total_count(), "max": h.get_max_value()}
print(json.dumps(out))
"#;

/// Reads `.hlog` interval logs with PyPI `hdrhistogram`'s `HistogramLogReader`: per file,
/// `{"intervals": n, "count": total values, "max": ns, "start_time": s}`.
pub const PY_HLOG: &str = r#"
import json, sys
from hdrh.histogram import HdrHistogram
from hdrh.log import HistogramLogReader
out = {}
for path in sys.argv[1:]:
    ref = HdrHistogram(1, 60 * 10**9, 3)
    reader = HistogramLogReader(path, ref)
    n, count, mx = 0, 0, 0
    while True:
        h = reader.get_next_interval_histogram()
        if h is None:
            break
        n += 1
        count += h.get_total_count()
        mx = max(mx, h.get_max_value())
    out[path] = {"intervals": n, "count": count, "max": mx, "start_time": reader.get_start_time_sec()}
print(json.dumps(out))
"#;

/// Polls `ok` every 20 ms until it holds, failing the test after `timeout`.
pub fn wait_until(what: &str, timeout: Duration, mut ok: impl FnMut() -> bool) {
    let end = Instant::now() + timeout;
    while !ok() {
        assert!(Instant::now() < end, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The raw bytes of a `#[repr(C)]` sample, as the stock `iox2 service publish` takes them
/// (space-separated hex).
pub fn sample_hex<T: Copy>(sample: &T) -> String {
    // SAFETY: the samples are `#[repr(C)]` plain data without padding (u64, f64, u32 fields).
    let bytes = unsafe { std::slice::from_raw_parts((sample as *const T).cast::<u8>(), std::mem::size_of::<T>()) };
    bytes.iter().map(|b| format!("{b:02x}")).collect::<Vec<_>>().join(" ")
}

/// The stock iceoryx2 CLI as a stranger, as a user would be one: `iox2 service publish` under
/// `prefix`, as the node `node` (`None`: the CLI's default, `iox2-cli-service-publisher`).
/// The CLI reads the prefix from `config/iceoryx2.toml` in its working directory, written
/// below `dir`.
pub struct Iox2<'a> {
    /// A scratch directory.
    pub dir: &'a Path,
    /// The stack's iceoryx2 prefix.
    pub prefix: &'a str,
    /// The node name the CLI declares.
    pub node: Option<&'a str>,
}

impl Iox2<'_> {
    /// Publishes `sample` `repetitions` times, `every_ms` apart, on `service` (whose type is
    /// `type_name`, fixed-size).
    pub fn publish<T: Copy>(
        &self,
        service: &str,
        type_name: &str,
        sample: &T,
        repetitions: u32,
        every_ms: u32,
    ) -> Child {
        let cwd = self.dir.join(format!("iox2-{}", self.prefix));
        std::fs::create_dir_all(cwd.join("config")).unwrap();
        std::fs::write(cwd.join("config/iceoryx2.toml"), format!("[global]\nprefix = \"{}\"\n", self.prefix)).unwrap();
        let mut cmd = Command::new("iox2");
        cmd.current_dir(&cwd).args([
            "service",
            "publish",
            service,
            "--type-variant",
            "FIXEDSIZE",
            "--type-name",
            type_name,
        ]);
        cmd.args(["--type-size", &std::mem::size_of::<T>().to_string()]);
        cmd.args(["--type-alignment", &std::mem::align_of::<T>().to_string()]);
        cmd.args(["-t", &every_ms.to_string(), "-r", &repetitions.to_string(), "-m", &sample_hex(sample)]);
        if let Some(n) = self.node {
            cmd.args(["--node-name", n]);
        }
        cmd.stdout(Stdio::null()).stderr(Stdio::piped());
        cmd.spawn().unwrap_or_else(|e| {
            panic!("the stock iceoryx2 CLI `iox2` (cargo install iceoryx2-cli) must be on PATH: {e}")
        })
    }
}

/// Waits for a CLI publisher to finish and requires success.
pub fn finish_publisher(mut child: Child, what: &str) {
    let status = wait_exit(&mut child, Duration::from_secs(60));
    let mut err = String::new();
    if let Some(e) = child.stderr.as_mut() {
        let _ = std::io::Read::read_to_string(e, &mut err);
    }
    assert!(status.success(), "{what}: {status:?} {err}");
}

/// Runs `finstack replay` on the run directory `out` and requires that it reproduces every
/// recorded command exactly: one replayed cycle per telemetry sample of each fin in the
/// recording, each state found, Δu = 0 on every one. Returns `replay.json`.
pub fn assert_replays_exactly(out: &Path) -> serde_json::Value {
    let res = finstack(&["replay"]).arg(out).output().unwrap();
    let stdout = String::from_utf8_lossy(&res.stdout);
    assert!(res.status.success(), "replay of {}: {stdout}{}", out.display(), String::from_utf8_lossy(&res.stderr));
    let report = json(&out.join("replay").join("replay.json"));
    let mut telemetry: std::collections::BTreeMap<String, std::collections::BTreeSet<(u64, u64)>> = Default::default();
    let segments = finstack::data::recording::recording_segments(out);
    let files: Vec<Vec<u8>> = segments.iter().map(|p| std::fs::read(p).unwrap()).collect();
    for msg in files.iter().flat_map(|bytes| mcap::MessageStream::new(bytes).unwrap().map_while(Result::ok)) {
        if msg.channel.topic.ends_with("/telemetry") {
            let schema = msg.channel.schema.as_ref().map_or("", |s| s.name.as_str());
            let t = finstack::data::recording::decode_value(&msg.channel.message_encoding, schema, &msg.data).unwrap();
            let key = (t["seq"].as_u64().unwrap(), t["publish_ns"].as_u64().unwrap());
            telemetry.entry(msg.channel.topic.clone()).or_default().insert(key);
        }
    }
    for fin in report["fins"].as_array().unwrap() {
        let id = fin["fin"].as_u64().unwrap();
        let recorded = telemetry.remove(&format!("/fin/{id}/telemetry")).unwrap_or_default();
        assert_eq!(fin["cycles"].as_u64().unwrap(), recorded.len() as u64, "fin {id}: one cycle per telemetry sample");
        assert!(!recorded.is_empty());
        assert_eq!(fin["differing"], 0, "fin {id}: {fin}");
        assert_eq!(fin["states_missing"], 0, "fin {id}: {fin}");
        assert_eq!(fin["commands_missing"], 0, "fin {id}: {fin}");
    }
    report
}
