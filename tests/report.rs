//! `finstack report` (DESIGN.md §6–7): every run directory gets the paper's figures (Figs.
//! 9–12 and u with ±u_max), and a `run` directory also its latency percentile distribution and
//! per-cycle response timeline, each as an SVG and a PNG, plus one self-contained
//! `report.html`.
//!
//! "Renders with readable text on a fresh machine" is checked at the file level: every SVG
//! parses as XML, names its title in its text and carries the text as glyph outlines (so
//! no viewer font is needed); every PNG decodes, is at least 600×400 and has dark
//! (text) pixels in its title band. Whether the plots look right is for a person to judge.

use std::path::Path;

use finstack::rt::latency::LatencyHistogram;
use finstack::view::report::{write_report, FigureFile, ReportError, ReportFiles};
use finstack::RunSummary;

mod common;
use common::{config, finstack, run_ok, shm_left};

/// Smallest figure size a figure must have, px.
const MIN_SIZE_PX: (u32, u32) = (600, 400);
/// Height of the band at the top of a PNG that holds the title, px.
const TITLE_BAND_PX: u32 = 50;
/// Dark pixels the title band must hold: a 30 px title of ≥ 20 characters inks thousands.
const MIN_TITLE_INK_PX: usize = 500;

fn sim(cfg: &Path, out: &Path) {
    run_ok(finstack(&["sim", "--config"]).arg(cfg).arg("--out").arg(out));
}

/// All text an SVG carries: its `<title>` and every `<text>`.
fn svg_text(path: &Path) -> String {
    let doc = std::fs::read_to_string(path).unwrap();
    assert!(doc.starts_with("<svg"), "{}: does not start with <svg", path.display());
    assert!(doc.trim_end().ends_with("</svg>"), "{}: does not end with </svg>", path.display());
    let xml = roxmltree::Document::parse(&doc).unwrap_or_else(|e| panic!("{}: not XML: {e}", path.display()));
    assert_eq!(xml.root_element().tag_name().name(), "svg");
    let glyph_paths = xml.descendants().filter(|n| n.has_tag_name("path") && n.attribute("d").is_some()).count();
    assert!(glyph_paths > 10, "{}: text is not drawn as outlines ({glyph_paths} paths)", path.display());
    xml.descendants()
        .filter(|n| n.has_tag_name("text") || n.has_tag_name("title"))
        .filter_map(|n| n.text())
        .collect::<Vec<_>>()
        .join("\n")
}

/// Decodes a PNG; returns its size and the number of dark pixels in the title band.
fn png_check(path: &Path) -> ((u32, u32), usize) {
    let bytes = std::fs::read(path).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{}: PNG magic", path.display());
    let mut reader = png::Decoder::new(std::io::Cursor::new(bytes)).read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size().expect("the image fits in memory")];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!(info.color_type, png::ColorType::Rgb);
    let row = info.line_size;
    let dark = (0..TITLE_BAND_PX.min(info.height) as usize)
        .flat_map(|y| buf[y * row..(y + 1) * row].chunks(3))
        .filter(|px| px.iter().all(|&c| c < 100))
        .count();
    ((info.width, info.height), dark)
}

fn check_figure(f: &FigureFile) {
    let text = svg_text(&f.svg);
    assert!(text.contains(&f.title), "{}: title {:?} not in its text", f.svg.display(), f.title);
    let ((w, h), dark) = png_check(&f.png);
    assert!(w >= MIN_SIZE_PX.0 && h >= MIN_SIZE_PX.1, "{}: {w}×{h} px", f.png.display());
    assert!(dark >= MIN_TITLE_INK_PX, "{}: only {dark} dark pixels in the title band", f.png.display());
}

/// The page inlines every figure (its SVG, whose `<title>` it then holds) and loads nothing.
fn check_html(files: &ReportFiles) -> String {
    let html = std::fs::read_to_string(&files.html).unwrap();
    assert!(html.starts_with("<!DOCTYPE html>"));
    for f in &files.figures {
        let inlined = format!("<title>{}</title>", f.title.replace('&', "&amp;"));
        assert!(html.contains(&inlined), "report.html does not inline {}", f.svg.display());
        assert!(html.contains(&format!("figures/{}.svg", f.name)), "report.html does not name {}", f.name);
    }
    assert_eq!(html.matches("<svg").count(), files.figures.len(), "one inline SVG per figure");
    for external in ["<script", "src=\"http", "href=\"http", "<img", "<link"] {
        assert!(!html.contains(external), "report.html loads something: {external}");
    }
    html
}

fn names(files: &ReportFiles) -> Vec<&str> {
    files.figures.iter().map(|f| f.name.as_str()).collect()
}

#[test]
fn sim_sine_report_draws_paper_figs_9_and_10_and_u_with_limits() {
    let dir = tempfile::tempdir().unwrap();
    sim(&config("paper-sine.toml"), dir.path());
    let files = write_report(dir.path()).unwrap();
    assert_eq!(names(&files), ["tracking", "observer", "command"], "a sim has no latency figures");
    files.figures.iter().for_each(check_figure);
    assert!(files.figure("tracking").unwrap().title.contains("Fig. 9"));
    assert!(files.figure("observer").unwrap().title.contains("Fig. 10"));
    let command = svg_text(&files.figure("command").unwrap().svg);
    assert!(command.contains("±u_max = 10 V"), "the saturation limits are drawn and named");
    let html = check_html(&files);
    let summary = RunSummary::read(&dir.path().join("summary.json")).unwrap();
    let max_r = format!("{:.4} mm", summary.tracking.max_abs_error_after_1s_mm);
    assert!(html.contains(&max_r), "the tracking table shows max |r| = {max_r}");
    for p in files.paths() {
        assert!(p.starts_with(dir.path()) && p.is_file(), "{} listed but not written", p.display());
    }
}

#[test]
fn sim_step_report_draws_paper_figs_11_and_12_and_the_step_table() {
    let dir = tempfile::tempdir().unwrap();
    sim(&config("paper-step.toml"), dir.path());
    let files = write_report(dir.path()).unwrap();
    assert_eq!(names(&files), ["tracking", "observer", "command"]);
    files.figures.iter().for_each(check_figure);
    assert!(files.figure("tracking").unwrap().title.contains("Fig. 11"));
    assert!(files.figure("observer").unwrap().title.contains("Fig. 12"));
    let html = check_html(&files);
    let summary = RunSummary::read(&dir.path().join("summary.json")).unwrap();
    assert_eq!(summary.tracking.steps.len(), 3);
    for st in &summary.tracking.steps {
        let response = st.response_time_s.map_or("not settled".to_string(), |v| format!("{v:.3}"));
        let row = format!("<td>{:.2}</td><td>{:.2}</td><td>{response}</td>", st.t_s, st.target_mm);
        assert!(html.contains(&row), "step table row {row}");
    }
}

#[test]
fn a_step_report_leads_with_the_step_table_not_max_r() {
    let dir = tempfile::tempdir().unwrap();
    sim(&config("paper-step.toml"), dir.path());
    let summary = RunSummary::read(&dir.path().join("summary.json")).unwrap();
    let text = summary.tracking_text();
    let first_step = text.find("step at").expect("the steps are printed");
    let max_r = text.find("max |r|").expect("max |r| still there, after the steps");
    assert!(first_step < max_r, "the steps lead:\n{text}");
    let html = check_html(&write_report(dir.path()).unwrap());
    assert!(html.find("<h3>Steps</h3>").unwrap() < html.find("max |r| after 1 s").unwrap(), "steps first in the page");
}

#[test]
fn a_run_shorter_than_1_s_says_there_is_no_data_after_1_s() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg =
        finstack::Config::from_toml_str(&std::fs::read_to_string(config("paper-sine.toml")).unwrap()).unwrap();
    cfg.loop_.duration_s = 0.5;
    let cfg_path = dir.path().join("short.toml");
    std::fs::write(&cfg_path, cfg.to_toml_string()).unwrap();
    let out = dir.path().join("sim");
    let printed = run_ok(finstack(&["sim", "--config"]).arg(&cfg_path).arg("--out").arg(&out));
    let summary = RunSummary::read(&out.join("summary.json")).unwrap();
    assert_eq!(summary.tracking.cycles_after_1s, Some(0));
    for text in [summary.tracking_text(), String::from_utf8_lossy(&printed.stdout).into_owned()] {
        assert!(text.contains("no measured cycle after 1 s"), "{text}");
        assert!(!text.contains("max |r| after 1 s = 0.0000"), "{text}");
    }
    let html = check_html(&write_report(&out).unwrap());
    assert!(html.contains("no data (run shorter than 1 s)"), "the page says so too");
    // a full-length run still prints its figures
    let full = dir.path().join("full");
    sim(&config("paper-sine.toml"), &full);
    let t = RunSummary::read(&full.join("summary.json")).unwrap().tracking_text();
    assert!(t.contains("max |r| after 1 s = ") && !t.contains("no data"), "{t}");
}

#[test]
fn bench_dir_with_only_hgrm_files_gets_the_percentile_plot() {
    let dir = tempfile::tempdir().unwrap();
    let mut wake = LatencyHistogram::new();
    let mut response = LatencyHistogram::new();
    for i in 0..20_000u64 {
        wake.record(20_000 + (i * 7919) % 30_000); // 20–50 µs
        response.record(60_000 + (i * 104_729) % 90_000 + if i % 5000 == 0 { 12_000_000 } else { 0 });
    }
    wake.write_hgrm_file(&dir.path().join("wake.hgrm")).unwrap();
    response.write_hgrm_file(&dir.path().join("response.hgrm")).unwrap();
    std::fs::write(dir.path().join("bench.json"), "{\"config\": \"bench-test\", \"deadline_ns\": 10000000}\n").unwrap();
    let files = write_report(dir.path()).unwrap();
    assert_eq!(names(&files), ["latency"]);
    let fig = &files.figures[0];
    check_figure(fig);
    let text = svg_text(&fig.svg);
    for label in ["wake", "response", "deadline 10 ms", "50%", "90%", "99%", "99.9%", "99.99%", "latency (µs, log)"] {
        assert!(text.lines().any(|l| l == label), "percentile plot lacks the text {label:?}");
    }
    let html = check_html(&files);
    assert!(html.contains("from the .hgrm files"), "latency table built from the histograms");
    assert!(html.contains("bench.json"));
}

#[test]
fn unusable_directories_are_typed_errors_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("nope");
    assert!(matches!(write_report(&missing), Err(ReportError::NotADirectory { path }) if path == missing));
    assert!(matches!(write_report(dir.path()), Err(ReportError::NothingToReport { .. })));
    let csv = dir.path().join("trajectory.csv");
    std::fs::write(&csv, "k,t_s,z_d_mm,z_mm,z1_hat_mm,z2_hat,u_v,r_mm\n0,0,1,2,3,4,x,6\n").unwrap();
    match write_report(dir.path()) {
        Err(e @ ReportError::Parse { .. }) => assert!(e.to_string().contains("trajectory.csv"), "{e}"),
        other => panic!("expected a parse error, got {other:?}"),
    }
}

#[test]
fn a_config_this_version_cannot_load_is_read_field_by_field_with_a_note() {
    // e.g. a run directory written by a newer finstack whose [controller] has a new field
    let dir = tempfile::tempdir().unwrap();
    sim(&config("paper-step.toml"), dir.path());
    let path = dir.path().join("config.toml");
    let text = std::fs::read_to_string(&path).unwrap();
    assert!(text.contains("u_max_v = 10.0\n"), "config.toml layout changed:\n{text}");
    std::fs::write(&path, text.replace("u_max_v = 10.0\n", "u_max_v = 7.5\nfuture_gain = 1.0\n")).unwrap();
    assert!(finstack::Config::from_toml_str(&std::fs::read_to_string(&path).unwrap()).is_err(), "planted fault");
    let files = write_report(dir.path()).unwrap();
    assert!(files.figure("tracking").unwrap().title.contains("Fig. 11"), "still known as a step run");
    assert!(svg_text(&files.figure("command").unwrap().svg).contains("±u_max = 7.5 V"), "the file's own u_max_v");
    let html = check_html(&files);
    assert!(html.contains("does not load in this finstack"), "the page says so");
}

#[test]
fn run_report_adds_latency_percentiles_and_the_response_timeline() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg =
        finstack::Config::from_toml_str(&std::fs::read_to_string(config("paper-sine.toml")).unwrap()).unwrap();
    cfg.loop_.duration_s = 2.0;
    let cfg_path = dir.path().join("short.toml");
    std::fs::write(&cfg_path, cfg.to_toml_string()).unwrap();
    let out = dir.path().join("run");
    let prefix = format!("rp{}_", std::process::id());
    run_ok(finstack(&["run", "--quiet", "--config"]).arg(&cfg_path).args(["--ipc-prefix", &prefix, "--out"]).arg(&out));
    assert_eq!(shm_left(&prefix), Vec::<String>::new(), "shared memory left behind");

    let files = write_report(&out).unwrap();
    assert_eq!(names(&files), ["tracking", "observer", "command", "latency", "response_timeline"]);
    files.figures.iter().for_each(check_figure);
    let summary = RunSummary::read(&out.join("summary.json")).unwrap();
    let deadline = summary.deadline.expect("a run has a deadline section");
    let latency = svg_text(&files.figure("latency").unwrap().svg);
    for curve in ["wake", "compute", "response", "actuation", "state_age", "deadline 10 ms"] {
        assert!(latency.lines().any(|l| l == curve), "latency plot lacks {curve:?}");
    }
    // state_age (one period by design) is not drawn on the deadline's axis: it has its own
    // panel, after the latencies' panel and its one deadline line
    let at = |what: &str| latency.lines().position(|l| l == what).unwrap_or_else(|| panic!("no {what:?}"));
    assert_eq!(latency.lines().filter(|l| l.starts_with("deadline")).count(), 1, "one deadline line");
    assert!(at("deadline 10 ms") < at("state age (µs, log)") && at("state age (µs, log)") < at("state_age"));
    assert!(at("actuation") < at("state age (µs, log)"), "the latencies stay in the deadline's panel");
    let timeline = svg_text(&files.figure("response_timeline").unwrap().svg);
    // each response miss marked by its cause, as summary.json attributes it
    let stack =
        format!("miss, the stack's own ({})", finstack::data::attribution::ByCause::of(&deadline.miss_events).stack);
    let platform = format!(
        "miss, the platform's (its core stalled) ({})",
        finstack::data::attribution::ByCause::of(&deadline.miss_events).platform
    );
    assert!(
        timeline.contains(&stack) && timeline.contains(&platform),
        "timeline marks the {} response misses of summary.json by cause",
        deadline.response_misses
    );
    let html = check_html(&files);
    for section in ["<h2>Latency</h2>", "<h2>Deadline</h2>", "<h2>Faults</h2>", "<h2>Platform</h2>"] {
        assert!(html.contains(section), "report.html lacks {section}");
    }
}
