//! `finstack tune`: `finstack::ops::tune::tune_config` searches the gains on a config's
//! plant; this shows the search on stderr and prints the result and the `finstack set` line.

use std::path::PathBuf;
use std::process::ExitCode;

use finstack::ident::tune::{Objective, DEFAULT_BUDGET};
use finstack::ops::tune::{tune_config, TuneRequest, TuneRunError};

use super::{failure, report_config_error};

/// Search the controller's gains (xi1, xi2, k, alpha, delta, b0) on the config's plant with
/// the in-process sim on every core; no process is started. The score is the worst tracking
/// error after the first second over a set of plants around the config's (each fitted
/// constant moved by 2 of its standard errors from the fit.json beside the config, the lag
/// ×0.5 and ×2, the delay plus one period). Writes the config with the tuned [controller]
/// (default <config>-tuned.toml beside it), tune.json and a figure, and prints the
/// `finstack set` line that applies the gains to a running stack (docs/identify.md).
#[derive(clap::Args)]
pub struct Args {
    /// The config whose reference and plant the gains are tuned on.
    #[arg(long)]
    config: PathBuf,
    /// Take the plant from this config instead (e.g. `finstack fit`'s fitted.toml), so the
    /// twin is tuned on the reference the lab runs, not on the identification sweep.
    #[arg(long)]
    plant: Option<PathBuf>,
    /// The tuned config to write (tune.json and the figure go beside it).
    #[arg(long)]
    out: Option<PathBuf>,
    /// What is minimised over the set of plants: the rms or the max of |r| after the first second.
    #[arg(long, default_value_t = Objective::Rms)]
    objective: Objective,
    /// The search's budget: closed-loop evaluations of the whole set of plants.
    #[arg(long, default_value_t = DEFAULT_BUDGET)]
    budget: usize,
    /// The fin whose reference and plant are used (default: the config's `[fin] id`).
    #[arg(long)]
    fin: Option<u32>,
    /// The fit whose standard errors spread the set of plants (default: fit.json beside the
    /// plant's config, when there is one).
    #[arg(long)]
    fit: Option<PathBuf>,
}

pub fn run(args: Args) -> Result<(), ExitCode> {
    let req = TuneRequest {
        config: args.config,
        plant: args.plant,
        out: args.out,
        objective: args.objective,
        budget: Some(args.budget),
        fin: args.fin,
        fit_json: args.fit,
    };
    let mut last = std::time::Instant::now();
    let outcome = tune_config(&req, |p| {
        if last.elapsed().as_millis() >= 500 {
            last = std::time::Instant::now();
            eprintln!(
                "tune: {} evaluations of {}, best {:.4} mm, {:.1} s (restart {})",
                p.evaluations,
                req.budget.unwrap_or(DEFAULT_BUDGET),
                p.best,
                p.elapsed_s,
                p.restart
            );
        }
    })
    .map_err(|e| match e {
        TuneRunError::Config(source) => report_config_error(source),
        other => failure(other),
    })?;
    let r = &outcome.report;
    eprintln!("tune: done, {} evaluations in {:.1} s", r.evaluations, r.elapsed_s);
    println!(
        "tuned on {} plants ({}): worst {:.3} → {:.3} mm, nominal {:.3} → {:.3} mm rms",
        r.plants.len(),
        r.objective,
        r.before.worst,
        r.after.worst,
        r.nominal_before_rms_mm,
        r.nominal_after_rms_mm
    );
    if !r.improved {
        println!("  {}", r.note);
    }
    if let Some(p) = &outcome.spread_from {
        println!("  the plants' spread: the standard errors of {}", p.display());
    }
    println!("wrote {} and {}", outcome.config.display(), outcome.json.display());
    for f in &outcome.figures {
        println!("wrote {}", f.display());
    }
    println!("apply to a running stack (add its --config or --ipc-prefix):\n  {}", outcome.set_line);
    Ok(())
}
