//! Every error a user can meet reads as one sentence: its `Display` shows the operation, the
//! value it was about and its cause's own `Display` — never a `Debug` dump such as
//! `Os { code: 2, kind: NotFound, .. }`. One error of each kind, made the way a user meets it
//! where that is one call, is printed here (`cargo test --test errors -- --nocapture`).

use std::path::PathBuf;

use finstack::config::Config;
use finstack::ops::faults::{check_plan, Fault};
use finstack::ops::launcher::RunError;
use finstack::stack::claim::{ClaimError, FinClaim};
use finstack::stack::device::DeviceError;
use finstack::wire::ipc::{Ipc, IpcError};

/// Marks of a `Debug` rendering that a message meant for a person must not contain.
const DEBUG_MARKS: [&str; 6] = ["Os {", "kind:", "code:", "Some(", " { ", "\\\""];

/// Prints `e` and checks that it is one line without `Debug` marks, that it names every
/// `expected` part, and that its cause (when it has one) is shown by its own `Display`.
fn readable(e: &(dyn std::error::Error + 'static), expected: &[&str]) -> String {
    let text = e.to_string();
    println!("{text}");
    assert!(!text.contains('\n'), "one line: {text:?}");
    for mark in DEBUG_MARKS {
        assert!(!text.contains(mark), "{text:?} shows a Debug rendering ({mark:?})");
    }
    for part in expected {
        assert!(text.contains(part), "{text:?} does not name {part:?}");
    }
    if let Some(cause) = e.source() {
        assert!(text.contains(&cause.to_string()), "{text:?} does not show its cause {:?}", cause.to_string());
    }
    text
}

#[test]
fn each_kind_of_error_prints_one_readable_line_with_its_cause() {
    // config: a file that is not there (the OS error by its Display), a broken rule
    let missing = PathBuf::from("/nonexistent/finstack.toml");
    let e = Config::load(Some(&missing)).unwrap_err();
    readable(&e, &["/nonexistent/finstack.toml", "No such file or directory"]);
    let e = Config::from_toml_str("[controller]\nalpha = 1.5\n").unwrap().validate().unwrap_err();
    readable(&e, &["controller.alpha", "1.5", "0 < alpha < 1"]);
    let e = Config::from_toml_str("[controller]\nalfa = 0.5\n").unwrap_err();
    readable(&e, &["alfa"]);

    // ipc: an invalid prefix, as `--ipc-prefix` would give it; iceoryx2's reason by its Display
    let e = Ipc::open("bad/prefix", "fin-errors", 0).unwrap_err();
    assert!(matches!(e, IpcError::InvalidName { .. } | IpcError::Node { .. }), "{e:?}");
    readable(&e, &["bad/prefix"]);

    // a fin another stack owns
    let prefix = format!("err{}_", std::process::id());
    let _held = FinClaim::acquire(&prefix, 0, "pid 1 finstack run").unwrap();
    let e = FinClaim::acquire(&prefix, 0, "pid 2 finstack run").unwrap_err();
    assert!(matches!(e, ClaimError::Owned { .. }), "{e:?}");
    readable(&e, &["fin 0", &prefix, "pid 1 finstack run"]);

    // a fault plan that does not fit the run
    let cfg = Config::from_toml_str("[loop]\nperiod_s = 0.01\nduration_s = 2.0\n").unwrap();
    let late: Fault = "kill:plant@5".parse().unwrap();
    let e = check_plan(&cfg, &[late], |_| true).unwrap_err();
    readable(&e, &["kill:plant@5", "beyond the run", "loop.duration_s = 2"]);

    // a binary that cannot be started: the OS error by its Display, not `Os { .. }`
    let source = std::io::Error::from_raw_os_error(libc::ENOENT);
    let e = RunError::Spawn { process: "fin-plant".into(), path: "/nonexistent/fin-plant".into(), source };
    readable(&e, &["fin-plant", "/nonexistent/fin-plant", "No such file or directory"]);

    // the views: a report and an export of a run directory that is not there, `top` of no fin
    let e = finstack::view::report::write_report(&missing).unwrap_err();
    readable(&e, &["/nonexistent/finstack.toml"]);
    let e = finstack::view::export::export_csv(&missing).unwrap_err();
    readable(&e, &["/nonexistent/finstack.toml", "No such file or directory"]);
    let e =
        finstack::view::top::run_top("errtop_", &[], std::time::Duration::from_millis(100), 1, 10_000_000).unwrap_err();
    readable(&e, &["no fins"]);

    // a bridge namespace with a wildcard
    let e = finstack::wire::zenoh::Keys::new("lab/*").unwrap_err();
    readable(&e, &["lab/*", "no wildcards"]);

    // a device that fails (the loop's Copy error, by the I/O error's kind)
    let e = DeviceError::Io(std::io::ErrorKind::ConnectionRefused);
    readable(&e, &["I/O error", "refused"]);

    // the live view: an address that is a name, a port another socket holds
    use finstack::stack::foxglove::{LiveAddr, LiveServer};
    let e = "localhost:8765".parse::<LiveAddr>().unwrap_err();
    readable(&e, &["localhost:8765", "<ip>:<port>"]);
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr: LiveAddr = taken.local_addr().unwrap().to_string().parse().unwrap();
    let e = LiveServer::start(&addr).err().expect("the port is taken");
    readable(&e, &[&addr.to_string()]);
}
