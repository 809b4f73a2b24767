//! `finstack top` (DESIGN.md §2, §7): the model computes the figures a person reads off the
//! view — cycle count, rate, mode, response percentiles — from telemetry alone, and the view
//! of a live stack shows what was received.
//!
//! Tolerances: percentiles come from hdrhistogram with 3 significant digits, so a reported
//! value is within 0.1 % of the exact one ([`HDR_RESOLUTION`]). Rates are computed from release
//! times, so a synthetic 10 ms grid gives exactly 100 Hz up to float rounding ([`RATE_EPS_HZ`]).
//! The live test asserts no timing: it checks that the frame reports exactly the samples the
//! test fed into the model.

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use finstack::model::live::LiveParam;
use finstack::view::top::{
    render_to_buffer, render_to_string, sparkline_levels, Mode, TopError, TopFeeds, TopState, HEAT_COLUMN_NS,
    HISTORY_STEP_NS, QUIT_HINT, WINDOW_NS,
};
use finstack::wire::ipc::{Ipc, TopicPublisher, MAX_SUBSCRIBER_BUFFER};
use finstack::wire::samples::{command_flags, ParamSample, TelemetrySample};

use crate::common::{serial, shm_left};

/// Relative resolution of a 3-significant-digit hdrhistogram.
const HDR_RESOLUTION: f64 = 1e-3;
/// Float rounding allowed on a rate, Hz.
const RATE_EPS_HZ: f64 = 1e-9;
/// 10 ms period, ns.
const PERIOD_NS: u64 = 10_000_000;
/// Release time of cycle 0 in the synthetic runs, ns.
const T0_NS: u64 = 5_000_000_000;

/// Cycle `k` of a synthetic controller on a 10 ms grid with the given response.
fn cycle(k: u64, response_ns: u64) -> TelemetrySample {
    let release_ns = T0_NS + k * PERIOD_NS;
    TelemetrySample {
        seq: k,
        k,
        release_index: k,
        release_ns,
        wake_ns: release_ns + 1_000,
        publish_ns: release_ns + response_ns,
        t_s: k as f64 * 0.01,
        r_mm: (k as f64 * 0.1).sin(),
        u_v: (k as f64 * 0.1).cos(),
        source_id: 1,
        state_source_id: 2,
        ..Default::default()
    }
}

fn assert_close(what: &str, got: u64, want: u64) {
    let tol = HDR_RESOLUTION * want as f64;
    assert!((got as f64 - want as f64).abs() <= tol, "{what}: got {got} ns, want {want} ns ± {tol}");
}

/// 200 slow cycles (5 ms response) followed by one second of cycles with responses
/// 1, 2, …, 100 µs: the last-second figures see only the fast ones, since-start sees all.
#[test]
fn top_state_computes_cycles_rate_mode_and_percentiles() {
    let mut top = TopState::new(&[3, 7]).unwrap();
    for k in 0..200 {
        assert!(top.observe(3, &cycle(k, 5_000_000)));
    }
    for k in 200..300 {
        top.observe(3, &cycle(k, (k - 199) * 1_000));
    }
    assert!(!top.observe(4, &cycle(0, 1)), "fin 4 is not shown");
    let last_release = T0_NS + 299 * PERIOD_NS;
    top.advance(last_release);

    let fin = top.fin(3).unwrap();
    assert_eq!((fin.cycles(), fin.received(), fin.lost()), (300, 300, 0));
    assert_eq!(fin.mode(), Mode::Run);
    let window = fin.last_second();
    assert_eq!(window.count, 100, "releases in (now − 1 s, now]");
    assert!((window.rate_hz - 100.0).abs() < RATE_EPS_HZ, "rate {}", window.rate_hz);
    assert_eq!(window.response.count, 100);
    assert_close("last-second p50", window.response.p50, 50_000);
    assert_close("last-second p99", window.response.p99, 99_000);
    assert_close("last-second max", window.response.max, 100_000);
    let all = fin.since_start();
    assert_eq!(all.count, 300);
    assert_close("since-start p50", all.p50, 5_000_000);
    assert_close("since-start min", all.min, 1_000);
    assert_close("since-start max", all.max, 5_000_000);
    // One sparkline point per 50 ms of releases (5 cycles), holding the largest |r| of them.
    assert_eq!(fin.r_history_mm().len(), 300 / 5);
    let peak = (295..300).map(|k| (k as f64 * 0.1).sin()).fold(0.0f64, |p, r| if r.abs() > p.abs() { r } else { p });
    assert_eq!(fin.r_history_mm().back(), Some(&peak));
    assert_eq!(top.fin(7).unwrap().mode(), Mode::Waiting);
}

#[test]
fn top_state_tracks_hold_gaps_source_swaps_staleness_and_the_end() {
    let mut top = TopState::new(&[1]).unwrap();
    top.observe(1, &cycle(0, 40_000));
    let mut held = cycle(1, 40_000);
    held.flags = command_flags::HOLD;
    top.observe(1, &held);
    top.advance(held.release_ns);
    assert_eq!(top.fin(1).unwrap().mode(), Mode::Hold);

    // Cycles 2..=4 never reached top; the state source changes at cycle 5.
    let mut swapped = cycle(5, 40_000);
    swapped.state_source_id = 9;
    top.observe(1, &swapped);
    top.advance(swapped.release_ns);
    let fin = top.fin(1).unwrap();
    assert_eq!((fin.cycles(), fin.received(), fin.lost(), fin.state_source_switches()), (6, 3, 3, 1));
    assert_eq!(fin.mode(), Mode::Run);

    // More than a second without telemetry: stale, and the window is empty.
    top.advance(swapped.release_ns + WINDOW_NS + 1);
    let fin = top.fin(1).unwrap();
    assert_eq!(fin.mode(), Mode::Stale);
    assert_eq!((fin.last_second().count, fin.last_second().rate_hz), (0, 0.0));

    let mut last = cycle(6, 40_000);
    last.flags = command_flags::LAST;
    top.observe(1, &last);
    top.advance(last.release_ns + 10 * WINDOW_NS);
    assert_eq!(top.fin(1).unwrap().mode(), Mode::Ended);
}

#[test]
fn top_state_rejects_empty_and_duplicate_fin_lists() {
    assert!(matches!(TopState::new(&[]), Err(TopError::NoFins)));
    assert!(matches!(TopState::new(&[1, 2, 1]), Err(TopError::DuplicateFin(1))));
}

#[test]
fn sparkline_levels_put_zero_at_mid_height() {
    assert_eq!(sparkline_levels([-2.0, 0.0, 1.0, 2.0, f64::NAN]), vec![0, 500, 750, 1000, 500]);
    assert_eq!(sparkline_levels([0.0, 0.0]), vec![500, 500]);
}

/// The number after `label` in the frame (e.g. `cycles 300`).
fn number_after(frame: &str, label: &str) -> u64 {
    let at = frame.find(label).unwrap_or_else(|| panic!("no {label:?} in\n{frame}")) + label.len();
    let digits: String = frame[at..].chars().take_while(char::is_ascii_digit).collect();
    digits.parse().unwrap_or_else(|_| panic!("no number after {label:?} in\n{frame}"))
}

#[test]
fn render_shows_the_fin_with_its_figures() {
    let mut top = TopState::new(&[3]).unwrap();
    for k in 0..300 {
        top.observe(3, &cycle(k, 40_000));
    }
    top.advance(T0_NS + 299 * PERIOD_NS);
    let frame = render_to_string(&top, 100, 16);
    assert!(frame.contains("fin 3 run"), "{frame}");
    assert_eq!(number_after(&frame, "cycles "), 300);
    assert_eq!(number_after(&frame, "recv "), 300);
    assert!(frame.contains("100.0 Hz"), "{frame}");
    assert!(frame.contains("p50 40.0 µs"), "{frame}");
    assert!(frame.contains("state src 2"), "{frame}");
}

#[test]
fn render_shows_the_newest_live_change_and_how_many_came_before() {
    let mut top = TopState::new(&[0]).unwrap();
    for k in 0..50 {
        top.observe(0, &cycle(k, 40_000));
    }
    let change = |seq, k, param: LiveParam, from, to| ParamSample {
        seq,
        k,
        from,
        to,
        param: param.code(),
        ramp_cycles: 20,
        ..ParamSample::default()
    };
    assert!(top.observe_params(0, &change(0, 20, LiveParam::B0, 8000.0, 9000.0)));
    assert!(top.observe_params(0, &change(1, 41, LiveParam::K, 50.0, 60.0)));
    assert!(!top.observe_params(5, &change(2, 41, LiveParam::K, 50.0, 60.0)), "fin 5 is not shown");
    top.advance(T0_NS + 49 * PERIOD_NS);
    let frame = render_to_string(&top, 160, 16);
    assert!(frame.contains("set controller.k 50→60 @k 41 (+1)"), "{frame}");
}

/// The row of fin `id` in a several-fin frame: the line whose table cell starts with the id.
fn fin_row(frame: &str, id: u32) -> Option<(usize, &str)> {
    let start = format!("│{id:>3} ");
    frame.lines().enumerate().find(|(_, l)| l.starts_with(&start))
}

/// Several fins: a row each (mode, r) and, below, the detail panel of the fin that is not
/// running.
#[test]
fn render_shows_a_row_per_fin_and_the_panel_of_the_fin_not_running() {
    let mut top = TopState::new(&[3, 11]).unwrap();
    for k in 0..300 {
        top.observe(3, &cycle(k, 40_000));
    }
    top.advance(T0_NS + 299 * PERIOD_NS);
    let frame = render_to_string(&top, 100, 16);
    let (_, row3) = fin_row(&frame, 3).unwrap_or_else(|| panic!("no row of fin 3:\n{frame}"));
    assert!(row3.contains("run") && row3.contains(&format!("{:.2}", cycle(299, 0).r_mm)), "{row3}");
    let (_, row11) = fin_row(&frame, 11).unwrap_or_else(|| panic!("no row of fin 11:\n{frame}"));
    assert!(row11.contains("waiting"), "{row11}");
    assert!(frame.contains("fin 11 waiting"), "the panel of the fin not running:\n{frame}");
}

/// At 80 columns (and narrower) the header still ends in the whole quit hint, with the title
/// `finstack top` really uses.
#[test]
fn the_quit_hint_survives_an_80_column_terminal() {
    let top = TopState::new(&[0]).unwrap().with_title("finstack top  ·  prefix finstack_lab_bench_a_");
    for width in [200u16, 100, 80, 60, 40] {
        let frame = render_to_string(&top, width, 10);
        let header = frame.lines().next().unwrap();
        assert!(header.contains(QUIT_HINT), "{width} columns: {header:?}");
        assert!(header.chars().count() <= usize::from(width));
    }
    let wide = render_to_string(&top, 200, 10);
    assert!(wide.lines().next().unwrap().contains("response = publish − release"), "the full header when it fits");
}

/// A command held at the bottom of the scale (u = −u_max every cycle) draws the lowest bar,
/// not blanks that read as missing data.
#[test]
fn a_sparkline_at_the_bottom_of_its_scale_is_drawn_not_blank() {
    let mut top = TopState::new(&[0]).unwrap();
    for k in 0..200 {
        top.observe(0, &TelemetrySample { u_v: -10.0, ..cycle(k, 40_000) });
    }
    top.advance(T0_NS + 199 * PERIOD_NS);
    let points = top.fins()[0].u_history_v().len();
    assert!(points > 10, "{points} history points");
    let frame = render_to_string(&top, 120, 10);
    let u_row =
        frame.lines().find(|l| l.contains("u ") && l.contains("-10.000 V")).unwrap_or_else(|| panic!("{frame}"));
    let bars = u_row.chars().filter(|c| ('▁'..='█').contains(c)).count();
    assert_eq!(bars, points, "one visible bar per point:\n{u_row}");
}

/// `finstack run` for the test; stopped with SIGTERM (then killed) if the test panics.
struct Stack(Option<Child>);

impl Stack {
    fn start(dir: &Path, prefix: &str) -> Self {
        let config = dir.join("short.toml");
        std::fs::write(&config, "name = \"short\"\n[fin]\nid = 3\n[loop]\nduration_s = 4.0\n").unwrap();
        let child = Command::new(env!("CARGO_BIN_EXE_finstack"))
            .args(["run", "--quiet", "--config", config.to_str().unwrap(), "--ipc-prefix", prefix, "--out"])
            .arg(dir.join("run"))
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("finstack starts");
        Self(Some(child))
    }

    fn wait_success(mut self) {
        let out = self.0.take().unwrap().wait_with_output().unwrap();
        assert!(out.status.success(), "finstack run failed: {}", String::from_utf8_lossy(&out.stderr));
    }
}

impl Drop for Stack {
    fn drop(&mut self) {
        let Some(child) = self.0.as_mut() else { return };
        // SAFETY: kill(2) on our own child.
        unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGTERM) };
        let end = Instant::now() + Duration::from_secs(5);
        while Instant::now() < end && child.try_wait().ok().flatten().is_none() {
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = child.kill();
        let _ = child.wait();
    }
}

/// Subscribes to fin 3 of a live stack like `finstack top` does, feeds a second of telemetry
/// into the model and renders it headless.
#[test]
fn live_stack_frame_shows_the_cycles_received() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    let prefix = format!("tp{}_", std::process::id());
    let stack = Stack::start(dir.path(), &prefix);
    let mut top = TopState::new(&[3]).unwrap();
    let mut fed = 0u64;
    {
        let ipc = Ipc::open(&prefix, "top-test", 3).unwrap();
        let sub = ipc.subscriber::<TelemetrySample>(MAX_SUBSCRIBER_BUFFER).unwrap();
        let feed = |top: &mut TopState| {
            sub.wait(Duration::from_millis(50)).unwrap();
            sub.drain(|s| assert!(top.observe(3, &s))).unwrap() as u64
        };
        let start_deadline = Instant::now() + Duration::from_secs(20);
        while fed == 0 {
            assert!(Instant::now() < start_deadline, "no telemetry from the stack within 20 s");
            fed += feed(&mut top);
        }
        let collect_until = Instant::now() + Duration::from_secs(1);
        while Instant::now() < collect_until {
            fed += feed(&mut top);
        }
    } // top's node is gone before the stack stops, so the launcher can clean the prefix
    top.advance(finstack::rt::now_ns());
    let frame = render_to_string(&top, 120, 12);
    let fin = top.fin(3).unwrap();

    assert!(frame.contains("fin 3 "), "{frame}");
    assert_eq!(number_after(&frame, "recv "), fed, "{frame}");
    assert_eq!(fin.received(), fed);
    assert!(fed > 50, "received only {fed} samples in a second at 100 Hz:\n{frame}");
    assert_eq!(number_after(&frame, "cycles "), fin.cycles(), "{frame}");
    assert!(fin.cycles() >= fed + fin.lost(), "cycles include those before top subscribed");
    assert_eq!(fin.since_start().count, fed);
    assert!(frame.contains(&format!("{:.1} Hz", fin.last_second().rate_hz)), "{frame}");

    stack.wait_success();
    // Joining made the loop allocate only inside its sends: iceoryx2 0.10 connects a new
    // subscriber in the publisher's next send, and the summary says so.
    let summary = finstack::RunSummary::read(&dir.path().join("run/summary.json")).unwrap();
    let platform = summary.platform.expect("a run has a platform section");
    let total = platform.loop_allocations.expect("the controller counts its allocations").rt_system_allocations;
    assert_eq!(total, platform.loop_allocations_in_sends, "every loop allocation was made connecting the monitor");
    finstack::wire::ipc::remove_unused_domain(&prefix).unwrap();
    assert_eq!(shm_left(&prefix), Vec::<String>::new());
}

/// Cycles published per fin before `top`'s feeds are drained: well inside the subscriber's
/// buffer, so that nothing is lost.
const BATCH: usize = 100;
/// A heat-map cell is checked against the sign of its fin's reference only where |sin| > this:
/// a cell spans 250 ms (±0.16 rad of the 0.2 Hz phase about its middle) and z lags z_d by at
/// most 5 mm of 70 (≈ 0.07) after 1 s; 0.35 leaves room for both.
const SIGN_MARGIN: f64 = 0.35;

/// Twelve fins (`[fins] count = 12` on the paper's sine) publish a run's telemetry over
/// iceoryx2 — each fin its own trajectory from the model, on the travelling wave — and
/// `finstack top`'s own feeds ([`TopFeeds`]) take it in. The 80 × 24 headless frame has a row
/// per fin id with what it received, and a heat map whose cells are red where the fin's
/// reference (`phase_rad − id · phase_step_rad` of the config) is positive, blue where negative.
#[test]
fn twelve_fins_fit_80x24_with_a_row_each_and_the_wave_as_a_heat_map() {
    let _serial = serial();
    let text = std::fs::read_to_string(crate::common::config("paper-sine.toml")).unwrap();
    let cfg = finstack::Config::from_toml_str(&format!("{text}\n[fins]\ncount = 12\n")).unwrap();
    let ids = cfg.fin_ids();
    let prefix = format!("tw{}_", std::process::id());
    // each fin's trajectory as `finstack sim --fins N` computes it
    let dir = tempfile::tempdir().unwrap();
    let cfg_path = dir.path().join("wave.toml");
    std::fs::write(&cfg_path, cfg.to_toml_string()).unwrap();
    let sim = dir.path().join("sim");
    crate::common::run_ok(
        crate::common::finstack(&["sim", "--no-report", "--config"]).arg(&cfg_path).arg("--out").arg(&sim),
    );
    let trajectories: Vec<Vec<_>> = ids
        .iter()
        .map(|id| {
            let file = std::fs::File::open(sim.join(format!("fins/{id}/trajectory.csv"))).unwrap();
            finstack::read_trajectory(std::io::BufReader::new(file)).unwrap()
        })
        .collect();
    let n = trajectories[0].len();
    let period_ns = cfg.loop_.period_ns();
    let t0_ns = finstack::rt::now_ns();
    let mut top = TopState::new(&ids).unwrap().with_timing(cfg.rt.controller_core, cfg.loop_.deadline_ns());
    {
        let publishers: Vec<(TopicPublisher<TelemetrySample>, Ipc)> = ids
            .iter()
            .map(|&id| {
                let ipc = Ipc::open(&prefix, "top-wave-test", id).unwrap();
                (ipc.publisher::<TelemetrySample>().unwrap(), ipc)
            })
            .collect();
        let feeds = TopFeeds::open(&prefix, &ids, cfg.rt.controller_core as u32).unwrap();
        for from in (0..n).step_by(BATCH) {
            for ((publisher, _), rows) in publishers.iter().zip(&trajectories) {
                for row in &rows[from..(from + BATCH).min(n)] {
                    let release_ns = t0_ns + row.k * period_ns;
                    let sample = TelemetrySample {
                        seq: row.k,
                        k: row.k,
                        release_index: row.k,
                        release_ns,
                        wake_ns: release_ns + 1_000,
                        publish_ns: release_ns + 40_000,
                        t_s: row.t_s,
                        z_d_mm: row.z_d_mm,
                        y_mm: row.y_mm,
                        z1_hat_mm: row.z1_hat_mm,
                        z2_hat: row.z2_hat,
                        u_v: row.u_v,
                        r_mm: row.r_mm,
                        source_id: 1,
                        state_source_id: 2,
                        ..Default::default()
                    };
                    publisher.send(sample).unwrap();
                }
            }
            feeds.drain(&mut top).unwrap();
        }
    } // the nodes are gone before the domain is cleaned
    finstack::wire::ipc::remove_unused_domain(&prefix).unwrap();
    assert_eq!(shm_left(&prefix), Vec::<String>::new());
    let last_release_ns = t0_ns + (n as u64 - 1) * period_ns;
    top.advance(last_release_ns);
    for &id in &ids {
        let fin = top.fin(id).unwrap();
        assert_eq!((fin.received(), fin.lost(), fin.mode()), (n as u64, 0, Mode::Run), "fin {id}");
    }

    let (width, height) = (80u16, 24u16);
    let frame = render_to_string(&top, width, height);
    let buffer = render_to_buffer(&top, width, height);
    let finstack::ReferenceConfig::Sine { frequency_hz, phase_rad, .. } = cfg.reference else { panic!("a sine") };
    let end_step = last_release_ns / HISTORY_STEP_NS + 1;
    let steps_per_column = HEAT_COLUMN_NS / HISTORY_STEP_NS;
    let mut rows_seen = Vec::new();
    for (i, &id) in ids.iter().enumerate() {
        let (y, row) = fin_row(&frame, id).unwrap_or_else(|| panic!("no row of fin {id}:\n{frame}"));
        rows_seen.push(y);
        let r_now = trajectories[i].last().unwrap().r_mm;
        assert!(row.contains("run") && row.contains(&format!("{r_now:.2}")), "fin {id}: {row}");
        // the heat map's cells of this row: those with a colour behind them
        let cells: Vec<(u16, (u8, u8, u8))> = (0..width)
            .filter_map(|x| match buffer[(x, y as u16)].bg {
                ratatui::style::Color::Rgb(r, g, b) => Some((x, (r, g, b))),
                _ => None,
            })
            .collect();
        assert!(cells.len() >= 20, "fin {id}: {} heat-map cells in\n{row}", cells.len());
        let columns = cells.len() as u64;
        let (mut checked, mut agree) = (0, 0);
        for (c, (_, (r, _, b))) in cells.iter().enumerate() {
            // column c spans the steps [end − (columns − c)·m, end − (columns − c − 1)·m)
            let mid_step =
                end_step as f64 - (columns - c as u64) as f64 * steps_per_column as f64 + steps_per_column as f64 / 2.0;
            let t = (mid_step * HISTORY_STEP_NS as f64 - t0_ns as f64) / 1e9;
            let phase =
                2.0 * std::f64::consts::PI * frequency_hz * t + phase_rad - f64::from(id) * cfg.fins.phase_step_rad;
            if t < 1.0 || phase.sin().abs() < SIGN_MARGIN {
                continue;
            }
            checked += 1;
            agree += usize::from((r > b) == (phase.sin() > 0.0));
        }
        assert!(checked > cells.len() / 3, "fin {id}: {checked} of {} cells checked", cells.len());
        assert_eq!(agree, checked, "fin {id}: heat-map colours follow the fin's phase\n{frame}");
    }
    assert!(rows_seen.windows(2).all(|w| w[1] == w[0] + 1), "the fins' rows in order, one under the other");
    assert!(frame.contains("z (mm)") && frame.contains("1 column = 250 ms"), "the heat map and its scale\n{frame}");
    assert_eq!(number_after(&frame, "cycles "), n as u64, "the detail panel of the first fin\n{frame}");
}
