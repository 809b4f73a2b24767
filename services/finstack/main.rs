//! `finstack`: the one command a lab user runs — check a config, simulate, run the stack,
//! benchmark it, report. The command line lives in `finstack::cli`.

fn main() -> std::process::ExitCode {
    finstack::cli::main()
}
