//! The device simulator of the hardware tests (`tests/device_sim.py`: PyPI pymodbus serving
//! `[hardware]`'s register map, the fin model of DESIGN.md §4 behind it), its log, and the
//! configs that point the hardware driver at it.

use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use super::{config, python, signal, wait_exit, write_cfg, Guard};

/// The request time-out the tests give the driver: the Python simulator on a shared 2-core
/// machine answers in ~1 ms, with a p99 of ~5 ms under load (a real module is faster).
pub const TIMEOUT_MS: u64 = 8;
/// A free TCP port on loopback (bound and released).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// The device simulator, stopped (SIGTERM) when dropped.
pub struct Sim {
    pub child: Guard,
    pub log: PathBuf,
    pub control: PathBuf,
}

impl Sim {
    /// The simulator of `cfg`'s map for `fins` fins (the config's count when `None`).
    pub fn start(cfg: &Path, fins: Option<u32>, log: &Path) -> Sim {
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests").join("device_sim.py");
        let control = log.with_extension("sock");
        let mut cmd = Command::new(python());
        cmd.arg(&script).arg("--config").arg(cfg).arg("--log").arg(log).arg("--control").arg(&control);
        if let Some(n) = fins {
            cmd.arg("--fins").arg(n.to_string());
        }
        let hint = "It needs PyPI pymodbus: .ci/venv/bin/pip install pymodbus==3.16.1, then \
                    FINSTACK_PYTHON=.ci/venv/bin/python (bash .ci/run does this)";
        let child = spawn_ready(&mut cmd, "device simulator", hint);
        Sim { child, log: log.to_path_buf(), control }
    }

    pub fn signal(&self, sig: i32) {
        signal(&self.child.0, sig);
    }

    /// A planned stall: the device of `fin` goes silent (`true`) or answers again, once the
    /// simulator confirms it.
    pub fn set_silent(&self, fin: u32, silent: bool) {
        let mut s = std::os::unix::net::UnixStream::connect(&self.control).expect("the simulator's control socket");
        writeln!(s, "{} {fin}", if silent { "silent" } else { "back" }).unwrap();
        let mut answer = String::new();
        std::io::BufReader::new(&s).read_line(&mut answer).unwrap();
        assert_eq!(answer.trim(), "ok", "the simulator took the command");
    }

    pub fn stop(mut self) -> Vec<Event> {
        signal(&self.child.0, libc::SIGTERM);
        wait_exit(&mut self.child.0, Duration::from_secs(10));
        read_log(&self.log)
    }
}

/// One line of the simulator's log.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    Read { t_ns: u64, counts: i64, fin: u32 },
    Write { t_ns: u64, lower: u64, upper: u64, fin: u32 },
    Silent { t_ns: u64, fins: Vec<u32> },
    Back { t_ns: u64, fins: Vec<u32> },
}

pub fn read_log(path: &Path) -> Vec<Event> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            let t_ns = f[1].parse().unwrap();
            let fins = |s: &str| s.split('+').map(|x| x.parse().unwrap()).collect();
            match f[0] {
                "read" => Event::Read { t_ns, counts: f[2].parse().unwrap(), fin: f[3].parse().unwrap() },
                "write" => Event::Write {
                    t_ns,
                    lower: f[2].parse().unwrap(),
                    upper: f[3].parse().unwrap(),
                    fin: f[4].parse().unwrap(),
                },
                "silent" => Event::Silent { t_ns, fins: fins(f[2]) },
                "back" => Event::Back { t_ns, fins: fins(f[2]) },
                other => panic!("unknown simulator event {other}"),
            }
        })
        .collect()
}

/// The paper's sine for `duration_s`, on the device at `port`, with `extra` TOML after the
/// `[hardware]` table's keys (more keys, or `[[hardware.fins]]` tables).
pub fn hw_config(dir: &Path, name: &str, port: u16, duration_s: f64, extra: &str) -> PathBuf {
    let base = std::fs::read_to_string(config("paper-sine.toml"))
        .unwrap()
        .replace("name = \"paper-sine\"", "")
        .replace("duration_s = 10.0", &format!("duration_s = {duration_s}"));
    write_cfg(
        dir,
        name,
        &format!("{base}\n[hardware]\naddress = \"127.0.0.1:{port}\"\ntimeout_ms = {TIMEOUT_MS}\n{extra}"),
    )
}

/// Starts a Python simulator and waits for its first line, `READY…`; panics with its stderr
/// and `hint` when it says anything else (a missing module, a port in use).
pub fn spawn_ready(cmd: &mut Command, what: &str, hint: &str) -> Guard {
    cmd.stdout(Stdio::piped()).stderr(Stdio::piped());
    let mut child = Guard(
        finstack::ops::child::spawn(cmd, finstack::ops::child::Signal::KILL)
            .unwrap_or_else(|e| panic!("cannot run {} (set FINSTACK_PYTHON): {e}", python())),
    );
    let mut line = String::new();
    let _ = std::io::BufReader::new(child.0.stdout.take().unwrap()).read_line(&mut line);
    if !line.starts_with("READY") {
        let _ = child.0.kill();
        let mut err = String::new();
        let _ = std::io::Read::read_to_string(&mut child.0.stderr.take().unwrap(), &mut err);
        panic!("{what} did not start ({line:?}): {err}\n{hint}");
    }
    child
}
