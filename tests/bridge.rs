//! The stack across machines on Zenoh (DESIGN.md §8): `fin-bridge` beside a stack in network
//! namespace A, the remote tools in namespace B, joined only by a veth pair. Each side runs
//! with its own private /dev/shm, iceoryx2 root and /tmp/finstack (`tests/netns.sh`), so
//! nothing can cross through shared memory: what B sees came over the network.
//!
//! Counts are derived from the config (cycles = duration / period + 1) and from the stack's
//! own recording; no latency is asserted. The loop being untouched is checked by behaviour:
//! the lockstep trajectory stays byte-equal to `finstack sim`, and no deadline miss is the
//! stack's own while the bridge dies and comes back (its response figures per window are
//! printed, for the eye).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

use finstack::config::Config;
use finstack::data::recording::{read_recording, read_run_recording, RecordedMessage};

use crate::common::{bin, json, python, serial, wait_exit, write_cfg, Guard};

/// The recorded topics compared between the stack's recording and the remote one.
const TOPICS: [&str; 5] = ["state", "command", "valve", "telemetry", "stall"];

static NEXT_NET: AtomicU32 = AtomicU32::new(0);

/// Two network namespaces joined by a veth pair; deleted on drop.
struct Hosts {
    a: String,
    b: String,
    /// A's address on the veth.
    addr_a: String,
}

fn netns_sh() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/netns.sh")
}

impl Hosts {
    fn up() -> Self {
        let n = NEXT_NET.fetch_add(1, Ordering::Relaxed);
        let tag = format!("{}{n}", std::process::id() % 100_000);
        let (a, b) = (format!("fzA{tag}"), format!("fzB{tag}"));
        // a /24 of 10.77.0.0/16 per test, inside the namespaces only
        let net = format!("10.77.{}", 1 + (std::process::id() * 4 + n) % 250);
        let (addr_a, addr_b) = (format!("{net}.1"), format!("{net}.2"));
        let out = Command::new(netns_sh()).args(["up", &a, &b, &addr_a, &addr_b]).output().unwrap();
        assert!(
            out.status.success(),
            "tests/netns.sh up (needs root and iproute2): {}",
            String::from_utf8_lossy(&out.stderr)
        );
        Self { a, b, addr_a }
    }

    /// `program args…` in namespace `ns` with its private /dev/shm and iceoryx2 root.
    fn cmd(&self, ns: &str, program: &Path, args: &[&str]) -> Command {
        let mut c = Command::new(netns_sh());
        c.arg("exec").arg(ns).arg(program).args(args);
        c
    }

    fn in_a(&self, program: &Path, args: &[&str]) -> Command {
        self.cmd(&self.a, program, args)
    }

    fn in_b(&self, program: &Path, args: &[&str]) -> Command {
        self.cmd(&self.b, program, args)
    }

    fn endpoint(&self) -> String {
        format!("tcp/{}:7447", self.addr_a)
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        let _ = Command::new(netns_sh()).args(["down", &self.a, &self.b]).output();
    }
}

fn finstack_exe() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_finstack"))
}

fn spawn(mut c: Command) -> Guard {
    c.stdout(Stdio::piped()).stderr(Stdio::piped());
    Guard(finstack::ops::child::spawn(&mut c, finstack::ops::child::Signal::KILL).unwrap())
}

fn finish(mut g: Guard, what: &str, timeout: Duration) -> Output {
    let status = wait_exit(&mut g.0, timeout);
    let read = |r: Option<&mut dyn std::io::Read>| {
        let mut s = Vec::new();
        if let Some(r) = r {
            let _ = r.read_to_end(&mut s);
        }
        s
    };
    let stdout = read(g.0.stdout.as_mut().map(|s| s as &mut dyn std::io::Read));
    let stderr = read(g.0.stderr.as_mut().map(|s| s as &mut dyn std::io::Read));
    let out = Output { status, stdout, stderr };
    assert!(
        out.status.success(),
        "{what} failed ({}): {}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// Waits until the CSV file at `path` has `rows` rows after its header.
fn wait_for_rows(path: &Path, rows: usize, timeout: Duration) {
    let start = Instant::now();
    while std::fs::read_to_string(path).map_or(0, |t| t.lines().count()) < rows + 1 {
        assert!(start.elapsed() < timeout, "{} did not reach {rows} rows", path.display());
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn sim_trajectory(cfg: &Path, dir: &Path) -> Vec<u8> {
    let out = dir.join("sim");
    crate::common::run_ok(crate::common::finstack(&["sim", "--no-report", "--config"]).arg(cfg).arg("--out").arg(&out));
    std::fs::read(out.join("trajectory.csv")).unwrap()
}

/// (topic, source, seq) → message, for the compared topics. The sentinels run before the
/// bridge starts and after it stops: their stalls count only within the run's cycles.
fn by_identity(messages: &[RecordedMessage]) -> BTreeMap<(String, u64, u64), serde_json::Value> {
    let releases: Vec<u64> = messages.iter().filter(|m| m.topic == "telemetry").map(|m| m.u64("release_ns")).collect();
    let (first, last) = (releases.iter().min().copied().unwrap_or(0), releases.iter().max().copied().unwrap_or(0));
    messages
        .iter()
        .filter(|m| TOPICS.contains(&m.topic.as_str()))
        .filter(|m| m.topic != "stall" || (first..=last).contains(&m.u64("release_ns")))
        .map(|m| ((m.topic.clone(), m.u64("source_id"), m.u64("seq")), m.value.clone()))
        .collect()
}

/// Every remote message equals the local one of the same identity (none corrupted, none
/// invented). Returns (local, remote) counts per topic.
fn compare_recordings(local: &[RecordedMessage], remote: &[RecordedMessage]) -> BTreeMap<String, (usize, usize)> {
    let local = by_identity(local);
    let remote = by_identity(remote);
    for (id, value) in &remote {
        let mine = local.get(id).unwrap_or_else(|| panic!("remote message {id:?} is not in the stack's recording"));
        assert_eq!(value, mine, "remote message {id:?} differs from the recording's");
    }
    let mut counts = BTreeMap::new();
    for t in TOPICS {
        let l = local.keys().filter(|(topic, ..)| topic == t).count();
        let r = remote.keys().filter(|(topic, ..)| topic == t).count();
        counts.insert(t.to_string(), (l, r));
    }
    counts
}

fn percentile(v: &mut [u64], p: f64) -> u64 {
    v.sort_unstable();
    if v.is_empty() {
        return 0;
    }
    v[((v.len() - 1) as f64 * p).round() as usize]
}

/// A stack in A with a hand-started bridge (the lab set-up), and in B: `finstack record --connect`, `finstack top
/// --connect`, the official Python client, and a remote swap that the bridge refuses.
#[test]
fn across_the_veth_remote_record_top_python_client_and_refused_swap() {
    let _g = serial();
    let hosts = Hosts::up();
    let dir = tempfile::tempdir().unwrap();
    // As below: lockstep rides over a host stall of up to 50 periods.
    let cfg_path = write_cfg(
        dir.path(),
        "bridge1",
        "[loop]\nduration_s = 6.0\n[controller]\nstale_after_periods = 50\n[valve]\nwatchdog_periods = 50\n",
    );
    let cfg = Config::load(Some(&cfg_path)).unwrap();
    let cycles = cfg.loop_.last_k() + 1;
    let (a_out, b_out) = (dir.path().join("a"), dir.path().join("b"));
    let ep = hosts.endpoint();
    let cfg_s = cfg_path.to_str().unwrap();
    let exe = finstack_exe();

    // The lab set-up: in A the bridge on its own (`fin-bridge`), then, once B's recorder is
    // connected to it, the stack, so that B records it from its first cycle.
    let bridge_out = dir.path().join("a-bridge");
    let go = dir.path().join("go");
    let script = format!(
        "{bridge} --config {cfg} --out {bo} --listen {ep} & B=$!; while [ ! -e {go} ]; do sleep 0.05; done; \
         {exe} run --quiet --no-report --config {cfg} --out {a}; S=$?; kill -TERM $B; wait $B || S=1; exit $S",
        bridge = bin("fin-bridge").display(),
        cfg = cfg_s,
        bo = bridge_out.display(),
        go = go.display(),
        exe = exe.display(),
        a = a_out.display(),
    );
    let stack = spawn(hosts.in_a(Path::new("/bin/sh"), &["-c", &script]));
    let mut record =
        spawn(hosts.in_b(&exe, &["record", "--connect", &ep, "--out", b_out.to_str().unwrap(), "--until-last"]));
    let mut line = String::new();
    let mut lines = std::io::BufReader::new(record.0.stdout.take().unwrap());
    std::io::BufRead::read_line(&mut lines, &mut line).unwrap();
    assert!(line.starts_with("connected to "), "{line:?}");
    std::fs::write(&go, b"").unwrap();
    wait_for_rows(&a_out.join("trajectory.csv"), 100, Duration::from_secs(40));

    // While it runs: top and the Python client in B, then a remote swap.
    let top = spawn(hosts.in_b(&exe, &["top", "--connect", &ep, "--snapshot-after", "1.5"]));
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/zenoh_client.py");
    let py = spawn(hosts.in_b(Path::new(&python()), &[script.to_str().unwrap(), &ep, "1.5"]));
    let frame = String::from_utf8(finish(top, "finstack top --connect", Duration::from_secs(20)).stdout).unwrap();
    let py = finish(py, "the Python client", Duration::from_secs(30));
    let asked = Instant::now();
    let swap = hosts.in_b(&exe, &["swap", "--connect", &ep, "--to", "1", "--timeout-ms", "5000"]).output().unwrap();
    eprintln!("remote swap answered in {:?}", asked.elapsed());
    let set = hosts.in_b(&exe, &["set", "--connect", &ep, "--timeout-ms", "5000", "controller.k=70"]).output().unwrap();

    finish(stack, "fin-bridge and finstack run in A", Duration::from_secs(60));
    finish(record, "finstack record --connect", Duration::from_secs(30));

    // top rendered the remote stack's telemetry
    assert!(frame.contains("fin 0 "), "{frame}");
    assert!(frame.contains(&ep), "the title names the endpoint: {frame}");
    let recv: u64 =
        frame.split("recv ").nth(1).and_then(|r| r.split_whitespace().next()).and_then(|n| n.parse().ok()).unwrap_or(0);
    assert!(recv > 0, "top --connect received nothing:\n{frame}");

    // the Python client parsed every payload
    let stdout = String::from_utf8_lossy(&py.stdout);
    let seen: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap_or_else(|e| panic!("{e}: {stdout}"));
    assert_eq!(seen["bad"], serde_json::json!([]), "{seen}");
    for topic in ["state", "command", "valve", "telemetry"] {
        assert!(seen["counts"][format!("finstack/fin/0/{topic}")].as_u64().unwrap_or(0) > 0, "{topic}: {seen}");
    }
    let fields: Vec<&str> = seen["telemetry_fields"].as_array().unwrap().iter().filter_map(|v| v.as_str()).collect();
    for f in ["k", "release_ns", "publish_ns", "z_d_mm", "z_mm", "u_v", "r_mm"] {
        assert!(fields.contains(&f), "telemetry field {f}: {fields:?}");
    }

    // the swap was refused by the bridge, and counted
    let stderr = String::from_utf8_lossy(&swap.stderr);
    assert_eq!(swap.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("refused") && stderr.contains("--bridge-allow-control"), "{stderr}");
    // ... and so was the remote set
    let stderr = String::from_utf8_lossy(&set.stderr);
    assert_eq!(set.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("--bridge-allow-control"), "{stderr}");
    let bridge = json(&bridge_out.join("bridge.json"));
    assert_eq!(bridge["control"]["refused"].as_u64(), Some(2), "{bridge}");
    assert_eq!(bridge["control"]["forwarded"].as_u64(), Some(0), "{bridge}");
    assert_eq!(bridge["finished"].as_bool(), Some(true), "{bridge}");
    let total = &bridge["total"];
    assert_eq!(
        total["forwarded"].as_u64().unwrap() + total["dropped"].as_u64().unwrap(),
        total["received"].as_u64().unwrap(),
        "every sample the bridge took was put on Zenoh or counted as dropped: {total}"
    );

    // the remote recording: the same messages, at least 99 % of them, none altered
    let local = read_run_recording(&a_out);
    let remote = read_recording(&b_out.join("recording.mcap"));
    let counts = compare_recordings(&local, &remote);
    assert_eq!(counts["telemetry"].0 as u64, cycles, "the stack recorded every cycle");
    for (topic, (l, r)) in &counts {
        assert!(*r as f64 >= 0.99 * *l as f64, "{topic}: remote {r} of local {l}: {counts:?}");
    }
    let report = json(&b_out.join("remote.json"));
    assert_eq!(report["undecodable"].as_u64(), Some(0), "{report}");
    assert_eq!(report["saw_last"].as_bool(), Some(true), "{report}");
    // its trajectory rows are the stack's rows
    let local_rows = std::fs::read_to_string(a_out.join("trajectory.csv")).unwrap();
    let remote_rows = std::fs::read_to_string(b_out.join("trajectory.csv")).unwrap();
    let local_set: std::collections::BTreeSet<&str> = local_rows.lines().collect();
    let remote_lines: Vec<&str> = remote_rows.lines().collect();
    assert!(remote_lines.len() as f64 >= 0.99 * (cycles + 1) as f64, "{} rows", remote_lines.len());
    for line in &remote_lines {
        assert!(local_set.contains(line), "remote row {line:?} is not the stack's");
    }
    // and the bridge, the remote tools and the refused swap never touched the loop
    assert_eq!(local_rows.as_bytes(), sim_trajectory(&cfg_path, dir.path()), "run ≡ sim with the bridge");
    eprintln!("remote release → receive (ns): {}", report["release_to_receive_ns"]);
}

/// The bridge killed and restarted mid-run (the fault plan): the loop runs on unchanged,
/// the remote recording resumes, and with --bridge-allow-control a remote swap works.
#[test]
fn bridge_killed_and_restarted_mid_run_remote_record_resumes_and_allowed_swap_works() {
    let _g = serial();
    let hosts = Hosts::up();
    let dir = tempfile::tempdir().unwrap();
    // Lockstep rides over a host stall of up to 50 periods here (the default, 3, is 30 ms,
    // shorter than this VM's vCPU stalls): a stall of the valve path as the second emulator
    // joins once held the fin for a cycle (CI, 2026-12-18), and run ≡ sim is what this test
    // checks, not the hold (tests/faults.rs does). (The 3 s holds of 1 run in 4 seen later
    // that day were a state refused as "from the future": the controller's drain took over
    // 1 ms connecting the joining emulator's publisher, and judged plant 1's state by the
    // clock read before it. Fixed in `accept_state`.)
    let cfg_path = write_cfg(
        dir.path(),
        "bridge2",
        "[loop]\nduration_s = 7.0\n[controller]\nstale_after_periods = 50\n[valve]\nwatchdog_periods = 50\n",
    );
    let cfg = Config::load(Some(&cfg_path)).unwrap();
    let period_ns = cfg.loop_.period_ns();
    let (kill_s, restart_s) = (2.0, 3.0);
    let (a_out, b_out) = (dir.path().join("a"), dir.path().join("b"));
    let ep = hosts.endpoint();
    let exe = finstack_exe();
    let plant2 = bin("fin-plant");

    let record =
        spawn(hosts.in_b(&exe, &["record", "--connect", &ep, "--out", b_out.to_str().unwrap(), "--until-last"]));
    // In A: the stack and, a second later, a second emulator (source 2) on the same /dev/shm.
    let script = format!(
        "{exe} run --quiet --no-report --config {cfg} --out {a} --bridge {ep} --bridge-allow-control \
         --fault kill:bridge@{kill_s} --fault restart:bridge@{restart_s} & P=$!; sleep 1; \
         {plant2} --config {cfg} --out {a}/plant2 --source-id 2 & Q=$!; wait $P; S=$?; kill -TERM $Q; wait $Q; exit $S",
        exe = exe.display(),
        cfg = cfg_path.display(),
        a = a_out.display(),
        plant2 = plant2.display(),
    );
    let stack = spawn(hosts.in_a(Path::new("/bin/sh"), &["-c", &script]));
    // after the restart: 4.5 s of cycles in the stack's trajectory
    wait_for_rows(&a_out.join("trajectory.csv"), (4.5 / cfg.loop_.period_s) as usize, Duration::from_secs(40));
    let swap = hosts.in_b(&exe, &["swap", "--connect", &ep, "--to", "2", "--timeout-ms", "5000"]).output().unwrap();
    let set = hosts.in_b(&exe, &["set", "--connect", &ep, "--timeout-ms", "5000", "controller.k=70"]).output().unwrap();
    finish(stack, "the stack in A", Duration::from_secs(60));
    finish(record, "finstack record --connect", Duration::from_secs(30));

    let stdout = String::from_utf8_lossy(&swap.stdout);
    assert!(swap.status.success(), "{stdout}{}", String::from_utf8_lossy(&swap.stderr));
    assert!(stdout.contains("now follows source 2"), "{stdout}");
    let switch_k: u64 = stdout.split("k = ").nth(1).and_then(|r| r.trim_end_matches([')', '\n']).parse().ok()).unwrap();
    let summary = json(&a_out.join("summary.json"));
    assert_eq!(summary["faults"]["source_switches"].as_u64(), Some(1), "{}", summary["faults"]);
    let bridge = json(&a_out.join("bridge.json"));
    assert_eq!(
        bridge["control"]["forwarded"].as_u64(),
        Some(2),
        "the restarted bridge forwarded swap and set: {bridge}"
    );
    assert_eq!(bridge["control"]["answered"].as_u64(), Some(2), "{bridge}");
    // The remote set: applied at the cycle it named, in the summary and in both recordings.
    let set_out = String::from_utf8_lossy(&set.stdout);
    assert!(set.status.success(), "{set_out}{}", String::from_utf8_lossy(&set.stderr));
    let set_k: u64 = set_out.rsplit("k = ").next().and_then(|r| r.trim_end_matches([')', '\n']).parse().ok()).unwrap();
    assert_eq!(summary["live_changes"][0]["k"].as_u64(), Some(set_k), "{}", summary["live_changes"]);
    assert_eq!(summary["live_changes"][0]["param"], "controller.k");
    for rec in [read_run_recording(&a_out), read_recording(&b_out.join("recording.mcap"))] {
        let params: Vec<&RecordedMessage> = rec.iter().filter(|m| m.topic == "params").collect();
        assert_eq!(params.len(), 1);
        assert_eq!(params[0].u64("k"), set_k);
    }
    assert_eq!(bridge["control"]["refused"].as_u64(), Some(0), "{bridge}");

    // The loop: every cycle ran, and up to the swap the trajectory is `finstack sim`'s.
    let local_rows = String::from_utf8(std::fs::read(a_out.join("trajectory.csv")).unwrap()).unwrap();
    let sim = String::from_utf8(sim_trajectory(&cfg_path, dir.path())).unwrap();
    let lines = local_rows.lines().count() as u64;
    assert_eq!(lines, cfg.loop_.last_k() + 2, "every cycle (and the header)");
    let before = |s: &str| s.lines().take(1 + switch_k as usize).collect::<Vec<_>>().join("\n");
    assert_eq!(
        before(&local_rows),
        before(&sim),
        "run ≡ sim up to the swap at k = {switch_k}, through the bridge's death"
    );
    // No miss of the stack's own in the window the bridge was dead and restarting.
    let window = ((kill_s * 1e9) as u64, ((restart_s + 1.0) * 1e9) as u64);
    let local = read_run_recording(&a_out);
    let telemetry: Vec<&RecordedMessage> = local.iter().filter(|m| m.topic == "telemetry").collect();
    let t0 = telemetry[0].u64("release_ns");
    let in_window = |m: &RecordedMessage| {
        let t = m.u64("release_ns") - t0;
        t >= window.0 && t < window.1
    };
    let stack_misses: Vec<&serde_json::Value> = summary["deadline"]["miss_events"]
        .as_array()
        .map(|v| v.iter().filter(|e| e["cause"] == "stack").collect())
        .unwrap_or_default();
    for e in &stack_misses {
        let k = e["k"].as_u64().unwrap_or(0);
        assert!(
            !(window.0 / period_ns..window.1 / period_ns).contains(&k),
            "a miss of the stack's own while the bridge died and restarted: {e}"
        );
    }
    // the response per window, for the eye (no threshold: this VM's timers decide them)
    let response = |sel: &dyn Fn(&RecordedMessage) -> bool| {
        let mut v: Vec<u64> =
            telemetry.iter().filter(|m| sel(m)).map(|m| m.u64("publish_ns") - m.u64("release_ns")).collect();
        (v.len(), percentile(&mut v, 0.5), percentile(&mut v, 0.99))
    };
    eprintln!(
        "response (count, p50 ns, p99 ns): bridge dead/restarting {:?}, otherwise {:?}",
        response(&|m| in_window(m)),
        response(&|m| !in_window(m))
    );

    // Remote: a gap while the bridge was dead, then every cycle again up to the end.
    let remote = read_recording(&b_out.join("recording.mcap"));
    compare_recordings(&local, &remote);
    let remote_k: Vec<u64> = remote.iter().filter(|m| m.topic == "telemetry").map(|m| m.u64("k")).collect();
    let kill_k = (kill_s / cfg.loop_.period_s) as u64;
    let restart_k = (restart_s / cfg.loop_.period_s) as u64;
    assert!(remote_k.iter().any(|&k| k < kill_k), "remote telemetry before the kill");
    let resumed = *remote_k.iter().find(|&&k| k > restart_k).expect("remote telemetry after the restart");
    let last_k = cfg.loop_.last_k();
    assert!(resumed < last_k - 100, "resumed at k = {resumed}, too late to see the rest of the run");
    let after = remote_k.iter().filter(|&&k| k >= resumed).count() as f64;
    assert!(
        after >= 0.99 * (last_k + 1 - resumed) as f64,
        "remote holds {after} of {} cycles after k = {resumed}",
        last_k + 1 - resumed
    );
    let gap = remote_k.iter().filter(|&&k| (kill_k + 20..restart_k).contains(&k)).count();
    assert_eq!(gap, 0, "nothing can arrive while the bridge is dead");
    eprintln!("remote telemetry resumed at k = {resumed} (bridge restarted at k ≈ {restart_k})");
}

/// Runs `openssl` with `args` in `dir`.
fn openssl(dir: &Path, args: &[&str]) {
    let out = Command::new("openssl").args(args).current_dir(dir).output().expect("openssl (Debian's openssl package)");
    assert!(out.status.success(), "openssl {args:?}: {}", String::from_utf8_lossy(&out.stderr));
}

/// A test CA, and a server and a client certificate it signed, for `ip` (subjectAltName).
fn certificates(dir: &Path, ip: &str) {
    openssl(
        dir,
        &[
            "req",
            "-x509",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-keyout",
            "ca.key",
            "-out",
            "ca.pem",
            "-days",
            "2",
            "-subj",
            "/CN=finstack test CA",
        ],
    );
    std::fs::write(dir.join("san.ext"), format!("subjectAltName=IP:{ip}\n")).unwrap();
    for n in ["server", "client"] {
        let (key, csr, pem) = (format!("{n}.key"), format!("{n}.csr"), format!("{n}.pem"));
        openssl(
            dir,
            &["req", "-newkey", "rsa:2048", "-nodes", "-keyout", &key, "-out", &csr, "-subj", &format!("/CN={n}")],
        );
        openssl(
            dir,
            &[
                "x509",
                "-req",
                "-in",
                &csr,
                "-CA",
                "ca.pem",
                "-CAkey",
                "ca.key",
                "-CAcreateserial",
                "-out",
                &pem,
                "-days",
                "2",
                "-extfile",
                "san.ext",
            ],
        );
    }
}

/// mTLS across the veth: a recorder with a client certificate the stack's CA signed records
/// the run (every message equal to the stack's); one without a client certificate is refused
/// by the bridge and records nothing.
#[test]
fn mutual_tls_endpoint_admits_the_certified_client_only() {
    let _g = serial();
    let hosts = Hosts::up();
    let dir = tempfile::tempdir().unwrap();
    let certs = dir.path().join("certs");
    std::fs::create_dir(&certs).unwrap();
    certificates(&certs, &hosts.addr_a);
    let c = |f: &str| certs.join(f).display().to_string();
    let bridge_cfg = dir.path().join("bridge.json5");
    std::fs::write(
        &bridge_cfg,
        format!(
            "{{ transport: {{ link: {{ tls: {{ root_ca_certificate: {:?}, listen_private_key: {:?}, listen_certificate: {:?}, enable_mtls: true }} }} }} }}",
            c("ca.pem"), c("server.key"), c("server.pem")
        ),
    )
    .unwrap();
    let client_cfg = dir.path().join("client.json5");
    std::fs::write(
        &client_cfg,
        format!(
            "{{ transport: {{ link: {{ tls: {{ root_ca_certificate: {:?}, connect_private_key: {:?}, connect_certificate: {:?}, enable_mtls: true }} }} }} }}",
            c("ca.pem"), c("client.key"), c("client.pem")
        ),
    )
    .unwrap();
    let stranger_cfg = dir.path().join("stranger.json5");
    std::fs::write(
        &stranger_cfg,
        format!("{{ transport: {{ link: {{ tls: {{ root_ca_certificate: {:?} }} }} }} }}", c("ca.pem")),
    )
    .unwrap();
    let cfg_path = write_cfg(dir.path(), "bridgetls", "[loop]\nduration_s = 3.0\n");
    let ep = format!("tls/{}:7447", hosts.addr_a);
    let exe = finstack_exe();
    let (a_out, b_out, s_out) = (dir.path().join("a"), dir.path().join("b"), dir.path().join("stranger"));
    let rec = |out: &Path, zcfg: &Path, extra: &str| {
        spawn(hosts.in_b(
            &exe,
            &[
                "record",
                "--connect",
                &ep,
                "--zenoh-config",
                zcfg.to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
                extra,
                "--duration",
                "12",
            ],
        ))
    };
    let record = rec(&b_out, &client_cfg, "--until-last");
    let stranger = rec(&s_out, &stranger_cfg, "--fins=0");
    let stack = spawn(hosts.in_a(
        &exe,
        &[
            "run",
            "--quiet",
            "--no-report",
            "--config",
            cfg_path.to_str().unwrap(),
            "--out",
            a_out.to_str().unwrap(),
            "--bridge",
            &ep,
            "--bridge-zenoh-config",
            bridge_cfg.to_str().unwrap(),
        ],
    ));
    finish(stack, "finstack run --bridge tls/…", Duration::from_secs(60));
    finish(record, "finstack record over mTLS", Duration::from_secs(30));
    finish(stranger, "finstack record without a client certificate", Duration::from_secs(30));
    let local = read_run_recording(&a_out);
    let remote = read_recording(&b_out.join("recording.mcap"));
    let counts = compare_recordings(&local, &remote);
    assert!(counts["telemetry"].1 > 0, "the certified client recorded nothing over TLS: {counts:?}");
    let report = json(&b_out.join("remote.json"));
    assert_eq!(report["saw_last"].as_bool(), Some(true), "it saw the run to its end: {report}");
    let refused = read_recording(&s_out.join("recording.mcap"));
    assert!(refused.is_empty(), "a client without a certificate received {} messages", refused.len());
}
