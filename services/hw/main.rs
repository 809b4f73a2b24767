//! `fin-hw`: the hardware driver as a process — the same code as `finstack service hardware`.
//! A thin wrapper for the hand-started lab set-up.

use std::process::ExitCode;

use clap::Parser;
use finstack::stack::process::{ProcessArgs, Role};
use finstack::stack::service::RoleArgs;

// The driver's loop allocates nothing; the allocator proves it (see `finstack::rt::alloc`).
#[global_allocator]
static ALLOC: finstack::rt::alloc::RtAllocator = finstack::rt::alloc::RtAllocator;

/// The hardware driver: writes the applied valve voltages to the device (`[hardware]`) and
/// publishes the measured position, read on its own clock just before each release.
#[derive(Parser)]
#[command(name = "fin-hw", version)]
struct Cli {
    #[command(flatten)]
    args: ProcessArgs,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    finstack::stack::service::run(Role::Hardware, &cli.args, RoleArgs::default())
}
