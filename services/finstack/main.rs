//! `finstack`: the one command a lab user runs — check a config, simulate, run the stack,
//! benchmark it, report — and, as `finstack service <role>`, each process of the stack.
//! The command line is [`cli`].

// The controller role runs in this executable too: its real-time thread's allocations are
// served from the fixed pool and counted (see `finstack::rt::alloc`).
#[global_allocator]
static ALLOC: finstack::rt::alloc::RtAllocator = finstack::rt::alloc::RtAllocator;

mod cli;

fn main() -> std::process::ExitCode {
    cli::main()
}
