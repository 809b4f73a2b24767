//! Operator commands to a running controller over `fin/<id>/control` (not signals), applied at
//! a cycle boundary — `finstack swap`.

use std::time::{Duration, Instant};

use crate::config::Config;
use crate::ipc::{Ipc, IpcError};
use crate::rt::now_ns;
use crate::samples::{command_flags, control_commands, ControlSample, TelemetrySample};

/// Why a swap failed.
#[derive(Debug, thiserror::Error)]
pub enum SwapError {
    /// IPC failed.
    #[error(transparent)]
    Ipc(#[from] IpcError),
    /// No controller confirmed the switch in time.
    #[error("fin {fin}: no controller confirmed following source {to} within {timeout:?} (is the stack running with this --ipc-prefix, and does source {to} publish states?)")]
    NotConfirmed {
        /// Fin.
        fin: u32,
        /// Requested source.
        to: u32,
        /// How long we waited.
        timeout: Duration,
    },
}

/// Asks fin `cfg.fin.id`'s controller to follow state source `to`, and waits until its
/// telemetry shows a cycle that used that source. Returns that cycle's k.
pub fn swap_source(cfg: &Config, to: u32, timeout: Duration) -> Result<u64, SwapError> {
    let ipc = Ipc::open(&cfg.ipc.prefix, "finstack-swap", cfg.fin.id)?;
    let telemetry = ipc.subscriber::<TelemetrySample>(64)?;
    let control = ipc.publisher::<ControlSample>()?;
    let end = Instant::now() + timeout;
    let mut seq = 0;
    let mut last_sent = None::<Instant>;
    while Instant::now() < end {
        // (Re)send every 100 ms until confirmed: the controller may connect late.
        if last_sent.is_none_or(|t| t.elapsed() > Duration::from_millis(100)) {
            control.publish(ControlSample {
                seq,
                issued_ns: now_ns(),
                command: control_commands::FOLLOW_SOURCE,
                source_id: to,
            })?;
            seq += 1;
            last_sent = Some(Instant::now());
        }
        telemetry.wait(Duration::from_millis(20))?;
        let mut confirmed = None;
        telemetry.drain(|t| {
            if t.state_source_id == to && t.flags & command_flags::HOLD == 0 && confirmed.is_none() {
                confirmed = Some(t.k);
            }
        })?;
        if let Some(k) = confirmed {
            return Ok(k);
        }
    }
    Err(SwapError::NotConfirmed { fin: cfg.fin.id, to, timeout })
}
