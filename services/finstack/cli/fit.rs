//! `finstack fit`: `finstack::ops::fit::fit_run` identifies a run's fin from its recording;
//! this shows the stages on stderr and prints the fitted plant, its standard errors and what
//! was written.

use std::path::PathBuf;
use std::process::ExitCode;

use finstack::ops::fit::{fit_run, FitOutcome, FitRequest, FitRunError};

use super::{failure, report_config_error};

/// Identify the fin of a run (DESIGN.md §4's model: the five functions as constants, the
/// actuator lag, the measurement dead time `[plant] delay_s` and the noise) from the voltages
/// its valve driver applied and the positions its state source measured — the hardware
/// driver's when the run had one, else the emulator's. Writes the run's config with the fitted
/// `[plant]` (default RUN_DIR/fit/fitted.toml), fit.json (every value with its standard
/// error, the correlations, the starts) and figures. Refused (exit 1, nothing written) when
/// the data cannot identify the model; run config/identify.toml on the rig for data that can
/// (docs/identify.md).
#[derive(clap::Args)]
pub struct Args {
    /// A `finstack run` directory.
    run_dir: PathBuf,
    /// The fin to identify (default: the run's `[fin] id`).
    #[arg(long)]
    fin: Option<u32>,
    /// The fitted config to write (fit.json and the figures go beside it).
    #[arg(long)]
    out: Option<PathBuf>,
    /// The share of the measurements, from the end, held out to validate the prediction.
    #[arg(long, default_value_t = 0.3, value_parser = parse_holdout)]
    holdout: f64,
}

fn parse_holdout(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(h) if h > 0.0 && h < 1.0 => Ok(h),
        Ok(h) => Err(format!("{h}: must satisfy 0 < holdout < 1")),
        Err(e) => Err(e.to_string()),
    }
}

pub fn run(args: Args) -> Result<(), ExitCode> {
    let req = FitRequest { run_dir: args.run_dir, fin: args.fin, out: args.out, holdout: args.holdout };
    let outcome = fit_run(&req, |stage| eprintln!("fit: {stage}")).map_err(|e| match e {
        FitRunError::Config { source, .. } if !req.run_dir.join("config.toml").exists() => {
            failure(format!("{} is not a run directory: it has no config.toml ({source})", req.run_dir.display()))
        }
        FitRunError::Config { source, .. } => report_config_error(source),
        other => failure(other),
    })?;
    print_outcome(&outcome);
    Ok(())
}

/// The fitted plant with its standard errors, the validation and the files.
fn print_outcome(o: &FitOutcome) {
    let (p, se, r) = (&o.report.plant, &o.report.std_errors, &o.report);
    let pm = |v: f64, e: Option<f64>, unit: &str| match e {
        Some(e) => format!("{v:.4} ± {e:.4} {unit}"),
        None => format!("{v:.4} {unit} (not determined)"),
    };
    println!(
        "fin {} of {} ({:?} states, {} measured, {} applied; {} held out):",
        o.fin,
        o.run_dir.display(),
        o.data.source,
        o.data.input.measured.len(),
        o.data.input.applied.len(),
        r.n_holdout
    );
    println!("  f        {}", pm(p.f_mm, se.f_mm, "mm"));
    println!("  f_theta  {}", pm(p.f_theta_deg, se.f_theta_deg, "deg/V"));
    println!("  f_psi    {}", pm(p.f_psi_deg, se.f_psi_deg, "deg/V"));
    println!("  f_s1     {}", pm(p.f_s1_mm, se.f_s1_mm, "mm/V"));
    println!("  f_s2     {}", pm(p.f_s2_mm, se.f_s2_mm, "mm/V"));
    println!("  lag      {}", pm(p.actuator_lag_s, se.actuator_lag_s, "s"));
    println!("  delay    {}", pm(p.delay_s, se.delay_s, "s"));
    println!("  noise    {:.4} mm", p.noise_std_mm);
    let band = r.map_std_mm.map_or_else(|| "not determined".into(), |s| format!("within ± {s:.3} mm (1σ)"));
    println!("  static map z(u) over |u| {:.2}–{:.2} V: {band}", r.applied_u_range_v.0, r.applied_u_range_v.1);
    println!(
        "  prediction rms: {:.3} mm fitted, {:.3} mm held out; start {} of {} won, {} reached the same optimum",
        r.rms_fit_mm,
        r.rms_holdout_mm,
        r.winning_start,
        r.starts.len(),
        r.same_optimum
    );
    for line in &r.poorly_determined {
        println!("  poorly determined: {line}");
    }
    println!("wrote {} and {}", o.config.display(), o.json.display());
    for f in &o.figures {
        println!("wrote {}", f.display());
    }
}
