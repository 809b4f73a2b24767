//! `finstack run`: the real-time stack as separate processes. Checks the fault plan and the
//! bridge and Foxglove options, then `finstack::ops::launcher::run_stack` starts and
//! supervises the processes (this executable again, as `finstack service <role>`) and merges
//! their results; prints the run table, writes the report unless `--no-report`.

use std::path::PathBuf;
use std::process::ExitCode;

use finstack::config::Config;
use finstack::data::summary::RunSummary;
use finstack::ops::faults::Fault;
use finstack::ops::launcher::{PlantSource, RunError, RunOptions};

use super::{default_out, exe, failure, load_fins, prepare_out_dir, report, usage_error, ConfigArg};

/// Run the real-time stack (controller, valve driver, plant emulator, logger) as separate
/// processes and write a run directory with latency histograms.
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    cfg: ConfigArg,
    /// Run directory (default: runs/<name>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Number of fins (overrides `[fins] count`): one controller process for all of them
    /// (one release, N steps), one valve driver with a watchdog per fin, a plant emulator
    /// per fin and one logger; results per fin in `fins/<id>/`.
    #[arg(long)]
    fins: Option<u32>,
    /// With several fins: one process set per fin instead (controller, valve driver, plant
    /// emulator and logger each for one fin, results in `fins/<id>/`), as a lab starts them
    /// by hand with `--fin <id>`; the bench's reference layout.
    #[arg(long)]
    per_fin_processes: bool,
    /// No progress output.
    #[arg(long)]
    quiet: bool,
    /// Do not write figures and report.html.
    #[arg(long)]
    no_report: bool,
    /// Inject a fault: `<kill|term|restart>:<plant|valve|controller|logger|hardware>@<seconds>`
    /// after start, e.g. `--fault kill:plant@3 --fault restart:plant@4`; with the hardware
    /// driver also `unplug:hardware@S` / `replug:hardware@S` (the link to the device is
    /// dropped, then mended); `plant/<fin>` and `hardware/<fin>` act on one fin's process
    /// (for the hardware driver: the `fin-hw` of that fin's device, and so on every fin it
    /// serves); or a stall of known cause: `hog:core<N>@<s>+<ms>ms` (a
    /// SCHED_FIFO spinner takes core N: the platform's) or `stall:controller@<s>+<ms>ms`
    /// (the controller burns inside one cycle: the stack's own). Repeatable.
    #[arg(long = "fault", value_parser = parse_fault)]
    faults: Vec<Fault>,
    /// Keep running when a process other than the controller exits (reported in the
    /// summary); implied by --fault.
    #[arg(long)]
    keep_going: bool,
    /// What provides the fins' states: the plant emulator, the hardware drivers (one
    /// `fin-hw` per device of `[hardware]`'s per-fin map), or both (the controller follows the emulator until
    /// `finstack swap --to <hardware.source_id>`). `hardware` and `both` run freerun.
    #[arg(long, value_enum, default_value_t = PlantSource::Emulator)]
    plant: PlantSource,
    /// Record the kernel's trace of every miss (`[trace] enabled`; root and tracefs):
    /// `fin-tracer` writes `misses/k<k>.txt` with a verdict, and the verdicts feed each
    /// miss's cause. Without tracefs it says so and the run goes on.
    #[arg(long)]
    trace: bool,
    #[command(flatten)]
    bridge: finstack::stack::bridge::RunBridgeArgs,
    #[command(flatten)]
    foxglove: finstack::stack::foxglove::RunFoxgloveArgs,
}

fn parse_fault(s: &str) -> Result<Fault, String> {
    s.parse()
}

pub fn run(args: Args) -> Result<(), ExitCode> {
    let mut cfg = load_fins(&args.cfg, args.fins)?;
    let no_report = args.no_report;
    let opts = options(&mut cfg, args)?;
    finstack::rt::install_termination_handler();
    let summary = finstack::ops::launcher::run_stack(&cfg, &opts).map_err(|e| match e {
        RunError::RtRequired(_) | RunError::Config { .. } => usage_error(&e.to_string()),
        other => failure(other),
    })?;
    print!("{}", finstack::view::summary_text::run_table(&summary));
    check_recording(&summary, &opts)?;
    if !no_report {
        report::write(&opts.out)?;
    }
    println!("wrote {}", opts.out.display());
    Ok(())
}

/// The launcher's options from the flags, every flag checked against the config (exit 2)
/// and the run directory created, before any process starts.
fn options(cfg: &mut Config, args: Args) -> Result<RunOptions, ExitCode> {
    let Args { out, per_fin_processes, quiet, faults, keep_going, plant, trace, bridge, foxglove, .. } = args;
    cfg.trace.enabled |= trace;
    let runs = |process: &str| match process {
        "fin-hw" => plant.has_hardware(),
        "fin-plant" => plant.has_emulator(),
        _ => true,
    };
    finstack::ops::faults::check_plan(cfg, &faults, runs).map_err(|e| usage_error(&e.to_string()))?;
    let bridge = bridge.bridge_args().map_err(|e| usage_error(&e.to_string()))?;
    let foxglove = foxglove.address().map_err(|e| usage_error(&format!("--foxglove: {e}")))?;
    if foxglove.is_some() && cfg.rt.io_core == cfg.rt.controller_core {
        let e = finstack::stack::foxglove::FoxgloveError::ControllerCore { core: cfg.rt.io_core };
        return Err(usage_error(&format!("--foxglove: {e}")));
    }
    if let Some(f) = faults.iter().find(|f| f.process == "fin-bridge" && bridge.is_none()) {
        return Err(usage_error(&format!("--fault {f}: this run has no fin-bridge (see --bridge)")));
    }
    let out = default_out(out, &cfg.name);
    prepare_out_dir(&out)?;
    Ok(RunOptions {
        out,
        exe: exe(),
        progress: !quiet,
        keep_going: keep_going || !faults.is_empty(),
        faults,
        plant,
        per_fin_processes,
        bridge,
        foxglove,
        launcher_unpinned: false,
    })
}

/// Not all of the run reached the disk: the whole summary goes to stdout (unless
/// summary.json was written), and the run fails with the one line that names the file and
/// the disk.
fn check_recording(summary: &RunSummary, opts: &RunOptions) -> Result<(), ExitCode> {
    let errors = summary.recording_errors();
    let Some(first) = errors.first() else {
        return Ok(());
    };
    if !opts.out.join("summary.json").exists() {
        println!("{}", serde_json::to_string_pretty(summary).expect("summary serialises"));
    }
    let more = if errors.len() > 1 { format!(" (and {} more)", errors.len() - 1) } else { String::new() };
    Err(failure(format!("the run directory is incomplete: {first}{more}")))
}
