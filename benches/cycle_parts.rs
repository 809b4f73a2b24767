//! The controller's `compute` (command published − wake) in its parts, each timed alone over
//! real iceoryx2 ports with the controller's own port settings (`ControllerPorts::open`):
//!
//! - `drain/N`: take every waiting state sample, keeping the newest, with N samples waiting
//!   (the iceoryx2 receives of the cycle's first step; validation is a few compares more);
//! - `step`: one ADRC step with its reference and trajectory row (`control_cycle`);
//! - `loan_write_send`: loan, write and send one command sample to two subscribers (the valve
//!   driver's and the logger's), without the event;
//! - `evidence/thread_clock_read`: one read of the loop thread's own clocks (CPU time,
//!   schedstat run delay, getrusage switches), made twice per cycle; and each of its three
//!   calls alone (`evidence/cpu_time`, `evidence/schedstat_pread`, `evidence/getrusage`);
//! - `notify/no_listener`: the command topic's notify with no listener attached;
//! - `notify/listener_blocked_other_core`: the same notify while a listener in another process
//!   (`finstack ipc-hop-receiver`, the valve driver's wait: core 0, SCHED_FIFO 70) is blocked
//!   on the event; each notify comes after an untimed 1 ms sleep, so that the listener is
//!   asleep again, and its core idle, when it comes — as in the stack, where one notify comes
//!   per 10 ms period;
//! - `publish/listener_blocked_other_core`: loan + write + send + notify to that listener
//!   (the command publish of the real cycle);
//! - `drain/1/after_sleep`, `step/after_sleep`, `loan_write_send/after_sleep`: the first parts
//!   again, each timed right after a 1 ms sleep, as the controller runs them on waking (caches
//!   and branch predictors no longer hot from the previous iteration).
//!
//! Each part is timed per iteration (`iter_custom`); the set-up of each iteration (publishing
//! the states to drain, draining what a send delivered) is not. The values also go into an
//! HdrHistogram per part, whose p50/p99/max are printed on stderr at the end: criterion gives
//! the typical cost, the target is a p99. This process runs pinned to the controller's core at
//! SCHED_OTHER (criterion's loop never sleeps, so it must not run SCHED_FIFO).

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use criterion::{black_box, criterion_group, criterion_main, BenchmarkId, Criterion};
use finstack::rt::evidence::ThreadClock;
use finstack::rt::latency::LatencyHistogram;
use finstack::rt::now_ns;
use finstack::stack::controller::ControllerPorts;
use finstack::wire::ipc::{Ipc, TopicPublisher};
use finstack::wire::samples::{CommandSample, StateSample};
use finstack::{control_cycle, Adrc, Config, PlantMode, Reference};

/// Untimed sleep before each timed part of the `*/after_sleep` and notify benches: the
/// controller runs its cycle on waking from a sleep; and a notified listener has taken the
/// event, drained and blocked again, and its core gone idle, before the next notify comes.
const SLEEP: Duration = Duration::from_millis(1);

fn sleep() {
    std::thread::sleep(SLEEP);
}
/// Waiting state samples in the drain bench (1: the plant's one state per period; 16: the
/// controller's full subscriber buffer).
const DRAIN_DEPTHS: [usize; 3] = [1, 4, 16];

/// Per-part histograms of every timed value, printed at the end.
#[derive(Default)]
struct Tails(Vec<(String, LatencyHistogram)>);

impl Tails {
    fn hist(&mut self, name: &str) -> &mut LatencyHistogram {
        if let Some(i) = self.0.iter().position(|(n, _)| n == name) {
            return &mut self.0[i].1;
        }
        self.0.push((name.to_string(), LatencyHistogram::new()));
        &mut self.0.last_mut().expect("just pushed").1
    }

    fn print(&self) {
        eprintln!("\ncycle_parts: every timed value (criterion's warm-up included), ns");
        eprintln!("{:<42} {:>9} {:>9} {:>9} {:>9}", "part", "count", "p50", "p99", "max");
        for (name, h) in &self.0 {
            let f = h.figures();
            eprintln!("{name:<42} {:>9} {:>9} {:>9} {:>9}", f.count, f.p50, f.p99, f.max);
        }
    }
}

/// Times `part` once per iteration, with `before` untimed ahead of it and `after` behind it.
fn timed<R>(
    iters: u64,
    hist: &mut LatencyHistogram,
    mut before: impl FnMut(),
    mut part: impl FnMut() -> R,
    mut after: impl FnMut(),
) -> Duration {
    let mut total = Duration::ZERO;
    for _ in 0..iters {
        before();
        let start = Instant::now();
        black_box(part());
        let took = start.elapsed();
        after();
        total += took;
        hist.record(took.as_nanos() as u64);
    }
    total
}

/// Sends `n` state samples (no event: nothing waits on it here).
fn publish_states(plant: &TopicPublisher<StateSample>, seq: &mut u64, n: usize) {
    for _ in 0..n {
        let s = StateSample {
            seq: *seq,
            k: *seq,
            sample_time_ns: now_ns(),
            y_mm: 10.0,
            source_id: 1,
            ..Default::default()
        };
        plant.send(s).expect("send state");
        *seq += 1;
    }
}

/// Takes every waiting state, keeping the newest (the receives of the cycle's first step).
fn drain(ports: &ControllerPorts, waiting: usize) -> Option<StateSample> {
    let mut newest = None;
    let n = ports.state.drain_with_origin(|_, s| newest = Some(s)).expect("drain");
    assert_eq!(n, waiting);
    newest
}

fn command(seq: u64) -> CommandSample {
    CommandSample {
        seq,
        k: seq,
        release_ns: now_ns(),
        written_ns: now_ns(),
        u_v: 1.0,
        source_id: 1,
        ..Default::default()
    }
}

/// `finstack ipc-hop-receiver` blocked on the command topic's event under `prefix`: the valve
/// driver's wait, on the I/O core at the valve driver's priority. Returns once it is ready.
fn blocked_listener(prefix: &str, dir: &std::path::Path) -> Child {
    let mut child = Command::new(env!("CARGO_BIN_EXE_finstack"))
        .args(["ipc-hop-receiver", "--ipc-prefix", prefix, "--transport", "iceoryx2-event"])
        .args(["--samples", &u64::MAX.to_string(), "--socket"])
        .arg(dir.join("unused.sock"))
        .arg("--out")
        .arg(dir)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .spawn()
        .expect("start finstack ipc-hop-receiver");
    let mut line = String::new();
    std::io::BufRead::read_line(&mut std::io::BufReader::new(child.stdout.take().expect("piped")), &mut line)
        .expect("read READY");
    assert!(line.starts_with("READY"), "the listener did not start: {line:?}");
    std::thread::sleep(Duration::from_millis(100)); // let it block
    child
}

fn cycle_parts(c: &mut Criterion) {
    let mut cfg = Config::default();
    cfg.plant.mode = PlantMode::Freerun;
    // The bench's node stands in for the plant: registered, so that its states are used.
    cfg.controller.state_nodes = vec!["cycle-parts-bench".into()];
    assert!(
        core_affinity::set_for_current(core_affinity::CoreId { id: cfg.rt.controller_core }),
        "cannot pin to core {}",
        cfg.rt.controller_core
    );
    let prefix = format!("cp{}_", std::process::id());
    let notify_prefix = format!("cpn{}_", std::process::id());
    let mut tails = Tails::default();
    {
        let ipc = Ipc::open(&prefix, "cycle-parts-bench", 0).expect("ipc");
        let plant = ipc.publisher::<StateSample>().expect("state publisher");
        let ports = ControllerPorts::open(&ipc).expect("controller ports");
        let valve = ipc.subscriber::<CommandSample>(64).expect("valve's command subscriber");
        let logger = ipc.subscriber::<CommandSample>(64).expect("logger's command subscriber");
        let mut group = c.benchmark_group("compute_parts");

        let mut seq = 0u64;
        for depth in DRAIN_DEPTHS {
            let hist = tails.hist(&format!("drain/{depth}"));
            group.bench_with_input(BenchmarkId::new("drain", depth), &depth, |b, &depth| {
                b.iter_custom(|iters| {
                    timed(iters, hist, || publish_states(&plant, &mut seq, depth), || drain(&ports, depth), || {})
                })
            });
        }

        let mut ctl = Adrc::new(&cfg.controller.gains(), cfg.loop_.period_s);
        let reference = Reference::from(&cfg.reference);
        let mut k = 0u64;
        let mut step = || {
            k += 1;
            let y = 10.0 + 0.001 * (k % 17) as f64;
            control_cycle(&mut ctl, &reference, k % 100_000, cfg.loop_.period_s, black_box(y))
        };
        let hist = tails.hist("step");
        group.bench_function("step", |b| b.iter_custom(|iters| timed(iters, hist, || {}, &mut step, || {})));

        let mut seq_c = 0u64;
        let mut send = || {
            seq_c += 1;
            ports.command.send(command(seq_c)).expect("send")
        };
        let take = || {
            valve.drain(|_| {}).expect("drain");
            logger.drain(|_| {}).expect("drain");
        };
        let hist = tails.hist("loan_write_send (2 subscribers)");
        group.bench_function("loan_write_send", |b| b.iter_custom(|iters| timed(iters, hist, || {}, &mut send, take)));

        // The cycle's evidence (`finstack_rt::evidence`): one read of the thread's clocks, as
        // the loop makes at the wake-up and again with every command out.
        let clock = ThreadClock::for_current_thread();
        let hist = tails.hist("evidence/thread_clock_read");
        group.bench_function("evidence/thread_clock_read", |b| {
            b.iter_custom(|iters| timed(iters, hist, || {}, || clock.read(), || {}))
        });
        // … and its three system calls apart: which of them pays for itself
        let hist = tails.hist("evidence/cpu_time");
        group.bench_function("evidence/cpu_time", |b| {
            b.iter_custom(|iters| timed(iters, hist, || {}, || clock.cpu_ns(), || {}))
        });
        let hist = tails.hist("evidence/schedstat_pread");
        group.bench_function("evidence/schedstat_pread", |b| {
            b.iter_custom(|iters| timed(iters, hist, || {}, || clock.run_delay_ns(), || {}))
        });
        let hist = tails.hist("evidence/getrusage");
        group.bench_function("evidence/getrusage", |b| {
            b.iter_custom(|iters| timed(iters, hist, || {}, || clock.switches(), || {}))
        });
        group.finish();

        // The same parts on waking from a sleep, as the controller runs them.
        let mut group = c.benchmark_group("compute_parts");
        // criterion plans these by wall time (the sleeps included): a few seconds each
        group.sample_size(30).warm_up_time(Duration::from_millis(500)).measurement_time(Duration::from_secs(3));
        let hist = tails.hist("drain/1/after_sleep");
        group.bench_function("drain/1/after_sleep", |b| {
            b.iter_custom(|iters| {
                let before = || {
                    publish_states(&plant, &mut seq, 1);
                    sleep();
                };
                timed(iters, hist, before, || drain(&ports, 1), || {})
            })
        });
        let hist = tails.hist("step/after_sleep");
        group
            .bench_function("step/after_sleep", |b| b.iter_custom(|iters| timed(iters, hist, sleep, &mut step, || {})));
        let hist = tails.hist("loan_write_send/after_sleep");
        group.bench_function("loan_write_send/after_sleep", |b| {
            b.iter_custom(|iters| timed(iters, hist, sleep, &mut send, take))
        });
        group.finish();
    }
    let _ = finstack::wire::ipc::remove_unused_domain(&prefix);

    // The notify alone, on a prefix of its own, where the only listener is the other process's.
    {
        let ipc = Ipc::open(&notify_prefix, "cycle-parts-notifier", 0).expect("ipc");
        let publisher: TopicPublisher<CommandSample> = ipc.publisher().expect("command publisher");
        let mut group = c.benchmark_group("compute_parts");
        let hist = tails.hist("notify/no_listener");
        group.bench_function("notify/no_listener", |b| {
            b.iter_custom(|iters| timed(iters, hist, || {}, || publisher.notify().expect("notify"), || {}))
        });
        group.finish();

        let dir = tempfile::tempdir().expect("tempdir");
        let mut listener = blocked_listener(&notify_prefix, dir.path());
        publisher.update_connections().expect("connect");
        let mut group = c.benchmark_group("compute_parts");
        // criterion plans these by wall time (the sleeps included): a few seconds each
        group.sample_size(30).warm_up_time(Duration::from_millis(500)).measurement_time(Duration::from_secs(3));
        let hist = tails.hist("notify/listener_blocked_other_core");
        group.bench_function("notify/listener_blocked_other_core", |b| {
            b.iter_custom(|iters| timed(iters, hist, sleep, || publisher.notify().expect("notify"), || {}))
        });
        let mut seq = 0u64;
        let hist = tails.hist("publish/listener_blocked_other_core");
        group.bench_function("publish/listener_blocked_other_core", |b| {
            b.iter_custom(|iters| {
                let publish = || {
                    seq += 1;
                    publisher.publish(command(seq)).expect("publish")
                };
                timed(iters, hist, sleep, publish, || {})
            })
        });
        group.finish();
        assert!(
            listener.try_wait().expect("try_wait").is_none(),
            "the listener process exited before the notify benches ended: the figures are not of a blocked listener"
        );
        let _ = listener.kill();
        let _ = listener.wait();
    }
    let _ = finstack::wire::ipc::remove_unused_domain(&notify_prefix);
    tails.print();
}

criterion_group!(benches, cycle_parts);
criterion_main!(benches);
