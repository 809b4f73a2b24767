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

use crate::common::{config, finstack, run_ok, shm_left};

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
    assert!(files.figure("tracking").unwrap().title.starts_with("paper-sine: tracking"), "one fin: no fin named");
    let html = check_html(&files);
    assert!(!html.contains("Tracking per fin"), "one fin: no per-fin table");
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
    let text = finstack::view::summary_text::tracking_text(&summary);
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
    for text in
        [finstack::view::summary_text::tracking_text(&summary), String::from_utf8_lossy(&printed.stdout).into_owned()]
    {
        assert!(text.contains("no measured cycle after 1 s"), "{text}");
        assert!(!text.contains("max |r| after 1 s = 0.0000"), "{text}");
    }
    let html = check_html(&write_report(&out).unwrap());
    assert!(html.contains("no data (run shorter than 1 s)"), "the page says so too");
    // a full-length run still prints its figures
    let full = dir.path().join("full");
    sim(&config("paper-sine.toml"), &full);
    let t = finstack::view::summary_text::tracking_text(&RunSummary::read(&full.join("summary.json")).unwrap());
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
    let by = finstack::data::attribution::ByCause::of(&deadline.miss_events);
    let platform = format!("miss, the platform's ({})", by.platform);
    let unexplained = format!("miss, unexplained ({})", by.unexplained);
    assert!(
        timeline.contains(&stack) && timeline.contains(&platform) && timeline.contains(&unexplained),
        "timeline marks the {} response misses of summary.json by cause",
        deadline.response_misses
    );
    let html = check_html(&files);
    for section in ["<h2>Latency</h2>", "<h2>Deadline</h2>", "<h2>Faults</h2>", "<h2>Platform</h2>"] {
        assert!(html.contains(section), "report.html lacks {section}");
    }
}

/// An axis-aligned filled rectangle of an SVG (`<path d="M x0 y0 L x1 y0 L x1 y1 L x0 y1 Z">`,
/// as usvg writes plotters' rectangles): (x0, x1, y0, y1, fill rgb).
type FilledRect = (f64, f64, f64, f64, [u8; 3]);

fn filled_rects(svg: &Path) -> Vec<FilledRect> {
    let doc = std::fs::read_to_string(svg).unwrap();
    let xml = roxmltree::Document::parse(&doc).unwrap();
    let mut out = Vec::new();
    for n in xml.descendants().filter(|n| n.has_tag_name("path")) {
        let (Some(fill), Some(d)) = (n.attribute("fill"), n.attribute("d")) else { continue };
        let Some(hex) = fill.strip_prefix('#').filter(|h| h.len() == 6) else { continue };
        let rgb = [0, 2, 4].map(|i| u8::from_str_radix(&hex[i..i + 2], 16).unwrap());
        let t: Vec<&str> = d.split_whitespace().collect();
        if t.len() != 13 || t[0] != "M" || t[3] != "L" || t[6] != "L" || t[9] != "L" || t[12] != "Z" {
            continue;
        }
        let v: Vec<f64> = [1, 2, 4, 5, 7, 8, 10, 11].iter().map(|&i| t[i].parse().unwrap()).collect();
        let (xs, ys) = ([v[0], v[2], v[4], v[6]], [v[1], v[3], v[5], v[7]]);
        let axis_aligned = v[1] == v[3] && v[2] == v[4] && v[5] == v[7] && v[6] == v[0];
        if axis_aligned {
            let min = |a: [f64; 4]| a.iter().copied().fold(f64::INFINITY, f64::min);
            let max = |a: [f64; 4]| a.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            out.push((min(xs), max(xs), min(ys), max(ys), rgb));
        }
    }
    out
}

/// Cells per heat-map row at least: a row of a 10 s run has far more (up to 250).
const MIN_CELLS_PER_ROW: usize = 20;
/// A cell's colour is checked against the sign of the fin's reference only where
/// |sin| > this: a cell averages 40 ms of z (≤ 0.05 rad of the 0.2 Hz phase), z lags z_d by
/// at most 5 mm of the 70 mm amplitude (≈ 0.07) after 1 s, and pixel rounding moves a cell's
/// time by < 0.02 s; 0.3 leaves room for all three.
const SIGN_MARGIN: f64 = 0.3;

/// `finstack sim --fins N` (the stingray's twelve): the report adds the tracking error r of
/// every fin as small multiples (a panel per fin, captioned with its id, one r curve each)
/// and the travelling wave as a fin × time heat map of z with a colour bar: N rows of cells,
/// fin 0 on top, each cell red where z > 0 and blue where z < 0 — and those signs follow each
/// fin's sine phase, `phase_rad − id · phase_step_rad` of the config. The page has a tracking
/// row per fin of summary.json's `fins`.
#[test]
fn a_twelve_fin_sim_report_has_r_per_fin_and_the_travelling_wave_as_a_heat_map() {
    let dir = tempfile::tempdir().unwrap();
    run_ok(finstack(&["sim", "--fins", "12", "--config"]).arg(config("paper-sine.toml")).arg("--out").arg(dir.path()));
    let cfg =
        finstack::Config::from_toml_str(&std::fs::read_to_string(dir.path().join("config.toml")).unwrap()).unwrap();
    let ids = cfg.fin_ids();
    assert!(cfg.is_multi_fin() && ids.len() == 12, "the config of the run drives {} fins", ids.len());
    let summary = RunSummary::read(&dir.path().join("summary.json")).unwrap();
    assert_eq!(summary.fins.iter().map(|f| f.id).collect::<Vec<_>>(), ids);
    let files = write_report(dir.path()).unwrap();
    assert_eq!(names(&files), ["tracking", "observer", "command", "fin_errors", "wave"]);
    files.figures.iter().for_each(check_figure);
    let worst =
        summary.fins.iter().find(|f| f.tracking == summary.tracking).expect("the top-level tracking is one fin's");
    assert!(files.figure("tracking").unwrap().title.contains(&format!("fin {} ", worst.id)), "the worst fin's");

    // small multiples: one caption per fin, and one r curve per panel (+ its legend swatch)
    let fig = files.figure("fin_errors").unwrap();
    let text = svg_text(&fig.svg);
    let captions: Vec<&str> = text.lines().filter(|l| l.starts_with("fin ")).collect();
    let want: Vec<String> = ids.iter().map(|id| format!("fin {id}")).collect();
    assert_eq!(captions, want, "a panel per fin, in order");
    assert!(text.contains("±5 mm (paper's bound after 1 s)"));
    let doc = std::fs::read_to_string(&fig.svg).unwrap();
    let xml = roxmltree::Document::parse(&doc).unwrap();
    let curve_colour = "#1f77b4";
    let curves = xml.descendants().filter(|n| n.has_tag_name("path") && n.attribute("stroke") == Some(curve_colour));
    assert_eq!(curves.count(), ids.len() + 1, "one r curve per panel and the legend's swatch");

    // heat map: N rows of cells (grouped by their vertical extent), fin 0 on top
    let fig = files.figure("wave").unwrap();
    assert!(svg_text(&fig.svg).lines().any(|l| l == "z (mm)"), "the colour bar names z and its unit");
    let mut rows: std::collections::BTreeMap<(i64, i64), Vec<FilledRect>> = Default::default();
    for r in filled_rects(&fig.svg) {
        rows.entry(((r.2 * 100.0) as i64, (r.3 * 100.0) as i64)).or_default().push(r);
    }
    rows.retain(|_, cells| cells.len() >= MIN_CELLS_PER_ROW);
    assert_eq!(rows.len(), ids.len(), "one row of cells per fin");
    let finstack::ReferenceConfig::Sine { amplitude_mm, frequency_hz, phase_rad, offset_mm } = cfg.reference else {
        panic!("paper-sine is a sine")
    };
    assert!(offset_mm == 0.0 && amplitude_mm > 0.0, "the colour scale is centred on z = 0");
    for (cells, (&id, fin)) in rows.values_mut().zip(ids.iter().zip(&summary.fins)) {
        cells.sort_by(|a, b| a.0.total_cmp(&b.0));
        let (x0, x1) = (cells[0].0, cells.last().unwrap().1);
        let span_s = fin.cycles as f64 * cfg.loop_.period_s;
        let (mut checked, mut agree) = (0, 0);
        for c in cells.iter() {
            let t = ((c.0 + c.1) / 2.0 - x0) / (x1 - x0) * span_s;
            let phase =
                2.0 * std::f64::consts::PI * frequency_hz * t + phase_rad - f64::from(id) * cfg.fins.phase_step_rad;
            if t < 1.0 || phase.sin().abs() < SIGN_MARGIN {
                continue;
            }
            let [r, _, b] = c.4;
            checked += 1;
            agree += usize::from((r > b) == (phase.sin() > 0.0));
        }
        assert!(checked > cells.len() / 2, "fin {id}: only {checked} of {} cells checked", cells.len());
        assert_eq!(agree, checked, "fin {id}: cells whose colour's sign follows the fin's phase");
    }

    let html = check_html(&files);
    assert!(html.contains("Tracking per fin"));
    for f in &summary.fins {
        let row = format!(
            "<tr><td>{}</td><td>{}</td><td>{:.4}</td><td>{:.4}</td>",
            f.id, f.cycles, f.tracking.max_abs_error_after_1s_mm, f.tracking.rms_error_after_1s_mm
        );
        assert!(html.contains(&row), "per-fin row {row}");
    }
}
