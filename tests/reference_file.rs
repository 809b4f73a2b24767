//! References from a file (`[reference] kind = "file"`, docs/references.md): every rule of
//! the file is refused at load with the field, the value and the rule (and `finstack` exits
//! 2); a relative path is the config file's directory's, for the launcher's processes too;
//! each fin gets its column; and the shipped twelve-fin gait runs in lockstep equal to
//! `finstack sim` byte for byte. Every expected value comes from the file or the config.

use std::path::{Path, PathBuf};

use crate::common::*;
use finstack::config::{Config, ConfigError, ReferenceConfig};
use finstack::rt::alloc as rt_alloc;

/// The controller's allocator, so that a thread marked real-time counts its allocations (the
/// other tests' threads go straight to the system allocator).
/// A config in `dir` whose reference is the file `csv_name` holding `csv`, plus `extra` TOML
/// (whole tables after `[reference]`'s keys).
fn file_cfg(dir: &Path, csv_name: &str, csv: &str, reference_keys: &str, extra: &str) -> PathBuf {
    std::fs::write(dir.join(csv_name), csv).unwrap();
    write_cfg(dir, "file", &format!("[reference]\nkind = \"file\"\npath = \"{csv_name}\"\n{reference_keys}\n{extra}"))
}

fn load_errors(cfg: &Path) -> Vec<String> {
    match Config::load(Some(cfg)) {
        Ok(_) => Vec::new(),
        Err(ConfigError::Invalid(errs)) => errs.iter().map(ToString::to_string).collect(),
        Err(other) => panic!("unexpected {other}"),
    }
}

/// `reference.path (<file>, line N, column C)`, as the messages name a cell.
fn cell(csv: &Path, line: u64, column: &str) -> String {
    format!("reference.path ({}, line {line}, column {column})", csv.display())
}

#[test]
fn each_file_rule_names_field_value_and_rule() {
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("r.csv");
    let file = format!("{:?}", csv.display().to_string());
    let max = Config::default().controller.max_abs_y_mm;
    let fins = 2; // a two-fin stack whose file has fin_0 only, below
                  // the file's text, [reference] keys and other tables, and the message they must give
    let expect = |text: &str, keys: &str, extra: &str, expected: &str| {
        let cfg = file_cfg(dir.path(), "r.csv", text, keys, extra);
        let errs = load_errors(&cfg);
        assert!(errs.iter().any(|e| e == expected), "{text:?}: expected {expected:?}, got {errs:?}");
    };
    let header = |rule: &str| format!("reference.path = {file}: {rule}");
    assert_eq!(load_errors(&file_cfg(dir.path(), "r.csv", "t_s,z_mm\n0,1\n", "", "")), Vec::<String>::new());
    let unknown = |name: &str| format!("column \"{name}\" of the header is none of t_s, z_mm, fin_<id> (e.g. fin_0)");
    expect("t_s,x\n0,1\n", "", "", &header(&unknown("x")));
    expect("t_s,fin_01\n0,1\n", "", "", &header(&unknown("fin_01")));
    expect("z_mm\n1\n", "", "", &header("has no t_s column (the time of each row, s)"));
    expect("t_s\n0\n", "", "", &header("has no value column: z_mm (every fin) or fin_<id> (one per fin), in mm"));
    expect("t_s,z_mm,t_s\n0,1,0\n", "", "", &header("column \"t_s\" appears twice in the header"));
    let both =
        "has both z_mm and fin_<id> columns: z_mm is one reference for every fin, fin_<id> one per fin; use one kind";
    expect("t_s,z_mm,fin_0\n0,1,1\n", "", "", &header(both));
    expect("", "", "", &header("has no header: its first line must name the columns, e.g. t_s,z_mm"));
    expect("t_s,z_mm\n", "", "", &header("has no data rows (a header and at least one row are needed)"));
    // line 3: the comment is line 1, the header line 2
    expect("# lab file\nt_s,z_mm\n0,abc\n", "", "", &format!("{} = \"abc\": must be a number", cell(&csv, 3, "z_mm")));
    expect("t_s,z_mm\n0,1\n,2\n", "", "", &format!("{} = \"\": must be a number", cell(&csv, 3, "t_s")));
    expect("t_s,z_mm\n0,inf\n", "", "", &format!("{} = inf: must be a finite number", cell(&csv, 2, "z_mm")));
    expect("t_s,z_mm\n0,NaN\n", "", "", &format!("{} = NaN: must be a finite number", cell(&csv, 2, "z_mm")));
    let row = format!("reference.path ({}, line 3) = a row: has 3 cells where the header has 2", csv.display());
    expect("t_s,z_mm\n0,1\n1,2,3\n", "", "", &row);
    expect("t_s,z_mm\n0.5,1\n", "", "", &format!("{} = 0.5: the first row must be at t_s = 0", cell(&csv, 2, "t_s")));
    let increasing = |line, value, previous| {
        format!("{} = {value}: times must be strictly increasing (previous is {previous})", cell(&csv, line, "t_s"))
    };
    expect("t_s,z_mm\n0,1\n1.3,2\n1.2,3\n", "", "", &increasing(4, 1.2, 1.3));
    expect("t_s,z_mm\n0,1\n1,1\n1,2\n", "", "", &increasing(4, 1.0, 1.0));
    let beyond = -(max + 1.0);
    let range = |line, value: f64, max: f64| {
        format!("{} = {value}: must satisfy |z| <= controller.max_abs_y_mm = {max}", cell(&csv, line, "z_mm"))
    };
    expect(&format!("t_s,z_mm\n0,1\n1,{beyond}\n"), "", "", &range(3, beyond, max));
    // the range follows the config's own max_abs_y_mm
    expect("t_s,z_mm\n0,1\n1,60\n", "", "[controller]\nmax_abs_y_mm = 50.0\n", &range(3, 60.0, 50.0));
    let no_column = |id: u32, first: u32, end: u32| {
        header(&format!(
            "has no column fin_{id} for fin {id} (the fins are fin.id .. fin.id + fins.count = {first}..{end})"
        ))
    };
    expect("t_s,fin_0\n0,1\n", "", &format!("[fins]\ncount = {fins}\n"), &no_column(1, 0, fins));
    expect("t_s,fin_3,fin_4\n0,1,1\n", "", "[fin]\nid = 3\n[fins]\ncount = 3\n", &no_column(5, 3, 6));
    let one_row = "reference.repeat = true: needs two rows at least: the period is the last row's t_s";
    expect("t_s,z_mm\n0,1\n", "repeat = true", "", one_row);
    let open = "reference.repeat = true: the last row (line 4, t_s = 2) must equal the first, closing the period: column z_mm is 0 at t_s = 0 and 10 at t_s = 2";
    expect("t_s,z_mm\n0,0\n1,5\n2,10\n", "repeat = true", "", open);
    // a missing file, with the OS's reason
    let cfg = write_cfg(dir.path(), "missing", "[reference]\nkind = \"file\"\npath = \"nowhere.csv\"\n");
    let missing = dir.path().join("nowhere.csv");
    let why = std::fs::read(&missing).unwrap_err();
    let want = format!("reference.path = {:?}: cannot be read: {why}", missing.display().to_string());
    assert_eq!(load_errors(&cfg), vec![want]);
    // an unknown interpolation is refused by name, like every enum of the config
    let cfg = file_cfg(dir.path(), "r.csv", "t_s,z_mm\n0,1\n", "interpolation = \"cubic\"", "");
    let err = Config::load(Some(&cfg)).unwrap_err().to_string();
    assert!(err.contains("unknown variant `cubic`"), "{err}");
}

#[test]
fn a_file_with_many_bad_cells_lists_ten_and_counts_the_rest() {
    let dir = tempfile::tempdir().unwrap();
    let bad = 25;
    let rows: String = (0..bad).map(|i| format!("{i},x\n")).collect();
    let cfg = file_cfg(dir.path(), "r.csv", &format!("t_s,z_mm\n{rows}"), "", "");
    let errs = load_errors(&cfg);
    let cells = errs.iter().filter(|e| e.ends_with("= \"x\": must be a number")).count();
    assert_eq!(cells, 10, "{errs:?}");
    let rest = bad - cells;
    assert!(errs.iter().any(|e| e.contains(&format!(": {rest} more cells are not finite numbers"))), "{errs:?}");
}

#[test]
fn a_file_and_other_broken_rules_are_reported_together() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = file_cfg(dir.path(), "r.csv", "t_s,z_mm\n0,abc\n", "", "[controller]\nalpha = 1.5\n");
    let errs = load_errors(&cfg);
    assert!(errs.iter().any(|e| e.starts_with("controller.alpha = 1.5")), "{errs:?}");
    assert!(errs.iter().any(|e| e.contains("must be a number")), "{errs:?}");
    // and a config parsed from a string says its file was never read
    let text = "[reference]\nkind = \"file\"\npath = \"r.csv\"\n";
    let e = Config::from_toml_str(text).unwrap().validate().unwrap_err().to_string();
    assert!(e.starts_with("reference.path = \"r.csv\": was not read"), "{e}");
}

#[test]
fn the_cli_refuses_a_bad_file_with_one_line_and_exit_2() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = file_cfg(dir.path(), "r.csv", "t_s,z_mm\n0,1\n0.5,oops\n", "", "");
    let csv = dir.path().join("r.csv");
    let out_dir = dir.path().join("out");
    let want = format!("{} = \"oops\": must be a number", cell(&csv, 3, "z_mm"));
    // `check` lists the problems one a line under a heading; `sim` and `run` say it in one line
    for (args, lines) in [
        (vec!["check"], 2),
        (vec!["sim", "--no-report", "--out", out_dir.to_str().unwrap()], 1),
        (vec!["run", "--no-report", "--out", out_dir.to_str().unwrap()], 1),
    ] {
        let out = finstack(&args).arg("--config").arg(&cfg).output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {stderr}");
        assert_eq!(stderr.trim().lines().count(), lines, "{args:?}: {stderr}");
        assert!(stderr.contains(&want), "{args:?}: {want:?} not in {stderr}");
    }
    assert!(!out_dir.join("summary.json").exists(), "nothing ran");
}

#[test]
fn a_relative_path_is_the_config_files_directory_for_every_process() {
    let dir = tempfile::tempdir().unwrap();
    let sub = dir.path().join("lab");
    std::fs::create_dir(&sub).unwrap();
    let cfg_path = file_cfg(&sub, "wave.csv", "t_s,z_mm\n0,0\n1,20\n", "", "");
    // loaded from elsewhere: the file beside the config is read, and its path made absolute
    let cfg = Config::load(Some(&cfg_path)).unwrap();
    let ReferenceConfig::File { path, .. } = &cfg.reference else { panic!("a file reference") };
    assert_eq!(path, &std::path::absolute(sub.join("wave.csv")).unwrap());
    // the launcher hands its processes `config.toml` in the run directory: written there, it
    // still names the same file, and loads to the same config, table and all
    let run = dir.path().join("run");
    std::fs::create_dir(&run).unwrap();
    std::fs::write(run.join("config.toml"), cfg.to_toml_string()).unwrap();
    let child = Config::load(Some(&run.join("config.toml"))).unwrap();
    assert_eq!(child, cfg);
    // a real run's config.toml names it absolutely too (`finstack sim` writes the same file)
    let sim_out = dir.path().join("sim");
    run_ok(finstack(&["sim", "--no-report", "--config"]).arg(&cfg_path).arg("--out").arg(&sim_out));
    assert_eq!(Config::load(Some(&sim_out.join("config.toml"))).unwrap().reference, cfg.reference);
}

/// The file's rows as (t_s, one value per value column) and the header, read independently
/// of the config crate.
fn read_rows(csv: &Path) -> (Vec<String>, Vec<(f64, Vec<f64>)>) {
    let text = std::fs::read_to_string(csv).unwrap();
    let mut lines = text.lines().filter(|l| !l.starts_with('#'));
    let header: Vec<String> = lines.next().unwrap().split(',').map(|s| s.trim().to_string()).collect();
    assert_eq!(header[0], "t_s");
    let rows = lines
        .map(|l| {
            let v: Vec<f64> = l.split(',').map(|c| c.trim().parse().unwrap()).collect();
            (v[0], v[1..].to_vec())
        })
        .collect();
    (header[1..].to_vec(), rows)
}

/// Linear interpolation of column `c` at t, the last value after the last row.
fn linear(rows: &[(f64, Vec<f64>)], c: usize, t: f64) -> f64 {
    let i = rows.iter().rposition(|r| r.0 <= t + 1e-9).unwrap();
    match rows.get(i + 1) {
        Some(next) => rows[i].1[c] + (t - rows[i].0) / (next.0 - rows[i].0) * (next.1[c] - rows[i].1[c]),
        None => rows[i].1[c],
    }
}

#[test]
fn each_fin_gets_its_column_and_a_z_mm_file_is_every_fins() {
    let dir = tempfile::tempdir().unwrap();
    let per_fin = "t_s,fin_1,fin_0,fin_2\n0,1,-1,5\n0.5,11,-21,5\n1,31,-1,5\n";
    let cfg_path = file_cfg(dir.path(), "fins.csv", per_fin, "", "[fins]\ncount = 3\nphase_step_rad = 0.7\n");
    let cfg = Config::load(Some(&cfg_path)).unwrap();
    let (names, rows) = read_rows(&dir.path().join("fins.csv"));
    let h = cfg.loop_.period_s;
    for id in cfg.fin_ids() {
        let c = names.iter().position(|n| *n == format!("fin_{id}")).unwrap();
        let reference = cfg.sim_setup(id).reference;
        for k in 0..=cfg.loop_.last_k() {
            let t = finstack::sample_time_s(k, h);
            let (got, want) = (reference.at_sample(k, h), linear(&rows, c, t));
            assert!((got - want).abs() < 1e-9, "fin {id} at k = {k}: {got} vs the file's {want}");
        }
        // at each row's own sample, exactly the row's value
        for (t, z) in &rows {
            assert_eq!(reference.at_sample((t / h).round() as u64, h), z[c], "fin {id} at t = {t}");
        }
    }
    // the same file drives --fins 2 (fins 0 and 1), its third column unused
    let two = Config::load_with(Some(&cfg_path), |c| c.fins.count = 2).unwrap();
    assert_eq!(two.sim_setup(1).reference, cfg.sim_setup(1).reference);
    // a z_mm file: every fin tracks it, with no phase step
    let common = "t_s,z_mm\n0,0\n0.5,40\n1,0\n";
    let cfg_path = file_cfg(dir.path(), "one.csv", common, "interpolation = \"hold\"", "[fins]\ncount = 3\n");
    let cfg = Config::load(Some(&cfg_path)).unwrap();
    assert!(cfg.fins.phase_step_rad != 0.0);
    let fin0 = cfg.sim_setup(cfg.fin.id).reference;
    for id in cfg.fin_ids() {
        assert_eq!(cfg.sim_setup(id).reference, fin0, "fin {id}");
    }
}

#[test]
fn evaluating_a_file_reference_makes_no_allocation_on_a_real_time_thread() {
    // the gait's twelve tables, and a repeating held one, each over twice its run
    let dir = tempfile::tempdir().unwrap();
    let gait = Config::load(Some(&config("gait-12.toml"))).unwrap();
    let looped = file_cfg(
        dir.path(),
        "loop.csv",
        "t_s,z_mm\n0,0\n0.3,20\n0.6,0\n",
        "interpolation = \"hold\"\nrepeat = true",
        "",
    );
    let looped = Config::load(Some(&looped)).unwrap();
    let references: Vec<_> =
        gait.fin_ids().iter().map(|&id| gait.sim_setup(id).reference).chain([looped.sim_setup(0).reference]).collect();
    let (h, cycles) = (gait.loop_.period_s, 2 * gait.loop_.cycles());
    let pool_allocations = || rt_alloc::stats().expect("the RT allocator is installed").pool_allocations;
    let pool_before = pool_allocations();
    rt_alloc::enter_rt();
    let (sum, calls) = rt_alloc::count_system_calls(|| {
        let mut sum = 0.0;
        for reference in &references {
            for k in 0..cycles {
                sum += std::hint::black_box(reference.at_sample(k, h));
            }
        }
        sum
    });
    rt_alloc::leave_rt();
    assert!(sum.is_finite());
    assert!(calls.is_zero(), "system-allocator calls: {calls:?}");
    assert_eq!(pool_allocations(), pool_before, "pool blocks taken");
    // the counter does see an allocation on a real-time thread: the 0 above is a measurement
    rt_alloc::enter_rt();
    let ((), planted) = rt_alloc::count_system_calls(|| drop(std::hint::black_box(vec![0u8; 4096])));
    rt_alloc::leave_rt();
    assert_eq!((planted.allocations, planted.frees), (1, 1));
}

fn trajectory(dir: &Path, fin: u32) -> Vec<u8> {
    let path = dir.join(finstack::data::summary::fin_trajectory_path(fin));
    std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn rows_of(csv: &[u8]) -> Vec<finstack::model::cycle::TrajectoryRow> {
    finstack::read_trajectory(csv).unwrap()
}

#[test]
fn the_twelve_fin_gait_runs_in_lockstep_equal_to_sim_byte_for_byte() {
    let _g = serial();
    let cfg_path = config("gait-12.toml");
    let cfg = Config::load(Some(&cfg_path)).unwrap();
    let ReferenceConfig::File { path: csv, .. } = &cfg.reference else { panic!("gait-12 reads a file") };
    let (names, rows) = read_rows(csv);
    assert_eq!(cfg.fin_ids().len(), 12);
    assert!(rows.last().unwrap().0 >= cfg.loop_.duration_s, "the file covers the run");
    let dir = tempfile::tempdir().unwrap();
    let pfx = prefix("gait");
    let (run, sim) = (dir.path().join("run"), dir.path().join("sim"));
    run_ok(&mut run_cmd(&cfg_path, &run, &pfx));
    run_ok(finstack(&["sim", "--no-report", "--config"]).arg(&cfg_path).arg("--out").arg(&sim));
    for fin in cfg.fin_ids() {
        let from_run = trajectory(&run, fin);
        assert_eq!(from_run, trajectory(&sim, fin), "fin {fin}: run and sim differ");
        // and what both tracked is the file's column, row by row
        let c = names.iter().position(|n| *n == format!("fin_{fin}")).unwrap();
        let traj = rows_of(&from_run);
        assert_eq!(traj.len() as u64, cfg.loop_.cycles(), "fin {fin}: one row per cycle");
        for r in &traj {
            let want = linear(&rows, c, r.t_s);
            assert!(
                (r.z_d_mm - want).abs() < 1e-9,
                "fin {fin} at t = {}: z_d = {}, the file says {want}",
                r.t_s,
                r.z_d_mm
            );
        }
    }
    // Twelve fins, one recording: the replay reproduces every fin's every command.
    let replay = assert_replays_exactly(&run);
    assert_eq!(replay["fins"].as_array().unwrap().len(), 12, "{replay}");
    finstack::wire::ipc::clean_up_domain(&pfx).unwrap();
    assert_eq!(shm_left(&pfx), Vec::<String>::new());
}
