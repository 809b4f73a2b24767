//! `finstack service <role>` (hidden): one process of the stack, as `finstack run` starts
//! it; `finstack::stack::service` runs the role (the `fin-*` binaries call the same code).

use std::process::ExitCode;

use finstack::stack::process::Role;
use finstack::stack::service::RoleArgs;

/// One process of the stack (started by `finstack run`; the `fin-*` binaries run the same
/// code): `controller`, `valve`, `plant`, `logger`, `hardware`, or `sentinel --core N`.
#[derive(clap::Args)]
pub struct Args {
    /// Which process.
    #[arg(value_enum)]
    role: Role,
    #[command(flatten)]
    args: finstack::stack::process::ProcessArgs,
    /// Plant only: override `[plant] source_id` (run a second emulator beside the first).
    #[arg(long)]
    source_id: Option<u32>,
    /// Sentinel only: the core to watch (required).
    #[arg(long)]
    core: Option<usize>,
    #[command(flatten)]
    bridge: finstack::stack::bridge::BridgeArgs,
    #[command(flatten)]
    foxglove: finstack::stack::foxglove::FoxgloveArgs,
}

/// Runs the role; the process exits with the code it gives.
pub fn run(a: Args) -> ExitCode {
    match a.role {
        Role::Bridge => finstack::stack::service::run_bridge(&a.args, &a.bridge),
        Role::Foxglove => finstack::stack::service::run_foxglove(&a.args, &a.foxglove),
        role => finstack::stack::service::run(role, &a.args, RoleArgs { source_id: a.source_id, core: a.core }),
    }
}
