//! `finstack set`: checks `key=value` live parameters by the config's rules
//! (`Config::with_live_changes`), then sends them to a fin's controller
//! (`finstack::ops::set::set_params`, or `set_params_remote` through a bridge).

use std::process::ExitCode;

use super::{failure, load, parse_assignments, report_config_error, ConfigArg};

/// Change live parameters of a running controller at a cycle boundary, all at once, e.g.
/// `finstack set controller.k=60 reference.amplitude_mm=50`. Live: controller.k, b0, xi1,
/// xi2, alpha, delta, u_max_v and, for a sine reference, reference.amplitude_mm,
/// frequency_hz, offset_mm. Each value is checked by the config's rules (exit 2 when one
/// is broken); k, b0, alpha, delta, u_max_v, amplitude and offset ramp over
/// `controller.ramp_s`. Prints the cycle k from which the change applies.
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    cfg: ConfigArg,
    /// The fin (default: the config's `[fin] id`).
    #[arg(long)]
    fin: Option<u32>,
    /// `key=value` assignments (config keys), at most 8.
    #[arg(required = true, value_name = "KEY=VALUE")]
    assignments: Vec<String>,
    /// How long to wait for the controller's answer, ms.
    #[arg(long, default_value_t = 2000)]
    timeout_ms: u64,
    /// Set on a remote stack through its bridge (started with --bridge-allow-control).
    #[command(flatten)]
    remote: finstack::ops::remote::RemoteArgs,
}

pub fn run(args: Args) -> Result<(), ExitCode> {
    let Args { cfg, fin, assignments, timeout_ms, remote } = args;
    let mut cfg = load(&cfg)?;
    cfg.fin.id = fin.unwrap_or(cfg.fin.id);
    let changes = parse_assignments(&assignments)?;
    cfg.with_live_changes(&changes).map_err(report_config_error)?;
    let timeout = std::time::Duration::from_millis(timeout_ms);
    let k = if remote.connect.is_some() {
        finstack::ops::set::set_params_remote(&remote, cfg.fin.id, &changes, timeout).map_err(failure)?
    } else {
        finstack::ops::set::set_params(&cfg, &changes, timeout).map_err(failure)?
    };
    let what: Vec<String> = changes.iter().map(|c| format!("{} = {}", c.param, c.value)).collect();
    println!("fin {}: {} (from cycle k = {k})", cfg.fin.id, what.join(", "));
    Ok(())
}
