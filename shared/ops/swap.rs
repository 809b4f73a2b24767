//! Operator commands to a running controller over `fin/<id>/control` (not signals), applied at
//! a cycle boundary and acknowledged on `fin/<id>/control_reply` — the exchange itself, and
//! `finstack swap` (`finstack set` is [`crate::set`]).
//!
//! The exchange is a request with an id and a reply carrying it back: the controller answers
//! every request with what it did (switched at cycle k, already following) or why it refused
//! (no valid state of that source, or only stale ones), so the operator learns what happened
//! instead of inferring it from telemetry. A refused swap changes nothing: the controller keeps
//! following its source.

use std::time::{Duration, Instant};

use finstack_config::Config;
use finstack_rt::now_ns;
use finstack_stack::logger::DRAIN_INTERVAL;
use finstack_wire::ipc::{Ipc, IpcError};
use finstack_wire::samples::{control_commands, control_status, ControlReply, ControlSample};

/// Why a swap failed.
#[derive(Debug, thiserror::Error)]
pub enum SwapError {
    /// IPC failed.
    #[error(transparent)]
    Ipc(#[from] IpcError),
    /// No controller answered in time.
    #[error(
        "fin {fin}: no controller answered within {timeout:?} (is the stack running with this --ipc-prefix and fin?)"
    )]
    NoAnswer {
        /// Fin.
        fin: u32,
        /// How long we waited.
        timeout: Duration,
    },
    /// The controller refused: it keeps following its current source.
    #[error("fin {fin}: swap to source {to} refused: {why}; the controller keeps following source {following}")]
    Refused {
        /// Fin.
        fin: u32,
        /// Requested source.
        to: u32,
        /// The source still followed.
        following: u32,
        /// The controller's reason, in words.
        why: String,
    },
}

/// What a swap did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SwapOutcome {
    /// The controller follows the source from cycle `k` on.
    Switched {
        /// The cycle of the switch.
        k: u64,
    },
    /// It already followed that source (at cycle `k`).
    AlreadyFollowing {
        /// The cycle of the answer.
        k: u64,
    },
}

fn refusal_reason(r: &ControlReply, stale_after_ms: f64) -> String {
    match r.status {
        control_status::UNKNOWN_SOURCE => format!("no valid state sample from source {} has reached it", r.source_id),
        control_status::STALE_SOURCE => format!(
            "source {}'s newest valid state is {:.1} ms old (stale after {stale_after_ms:.1} ms)",
            r.source_id,
            r.age_ns as f64 / 1e6
        ),
        control_status::UNKNOWN_COMMAND => format!("command {} is not known to this controller", r.command),
        other => format!("unexpected status {other}"),
    }
}

/// A new request id: unique per request (this process and the time it was made).
pub fn new_request_id() -> u64 {
    (u64::from(std::process::id()) << 32) ^ now_ns()
}

/// How long a tool keeps its `control` publisher after the answer. A live logger drains every
/// [`DRAIN_INTERVAL`] without a listener, and it can read a sample only if the sample's
/// publisher still exists when it next connects: a tool that left as soon as the controller
/// answered (within a cycle) took its request out of the recording, counted lost. It stays for
/// many drains, as a logger on a loaded I/O core drains late.
pub const RECORDING_LINGER: Duration = DRAIN_INTERVAL.saturating_mul(25);

/// Sends `request` to fin `cfg.fin.id`'s controller and waits for its answer (the reply with
/// the request's id), resending it every 100 ms: the controller may connect late, and a
/// request sent again with the same id gets the same answer. After the answer it keeps its
/// publisher for [`RECORDING_LINGER`], so that a live logger records the request.
pub fn exchange(cfg: &Config, request: ControlSample, timeout: Duration) -> Result<ControlReply, SwapError> {
    let fin = cfg.fin.id;
    let ipc = Ipc::open(&cfg.ipc.prefix, finstack_stack::origin::OPERATOR_TOOL, fin)?;
    let replies = ipc.subscriber::<ControlReply>(64)?;
    let control = ipc.publisher::<ControlSample>()?;
    let end = Instant::now() + timeout;
    let mut seq = 0;
    let mut last_sent = None::<Instant>;
    while Instant::now() < end {
        if last_sent.is_none_or(|t| t.elapsed() > Duration::from_millis(100)) {
            control.publish(ControlSample { seq, issued_ns: now_ns(), ..request })?;
            seq += 1;
            last_sent = Some(Instant::now());
        }
        replies.wait(Duration::from_millis(20))?;
        let mut answer = None;
        replies.drain(|r| {
            if r.request_id == request.request_id && answer.is_none() {
                answer = Some(r);
            }
        })?;
        if let Some(r) = answer {
            // `control` lives until the return
            std::thread::sleep(RECORDING_LINGER);
            return Ok(r);
        }
    }
    Err(SwapError::NoAnswer { fin, timeout })
}

/// The request to follow state source `to`.
pub fn follow_request(to: u32) -> ControlSample {
    ControlSample {
        request_id: new_request_id(),
        command: control_commands::FOLLOW_SOURCE,
        source_id: to,
        ..ControlSample::default()
    }
}

/// Asks fin `cfg.fin.id`'s controller to follow state source `to` and waits for its answer.
pub fn swap_source(cfg: &Config, to: u32, timeout: Duration) -> Result<SwapOutcome, SwapError> {
    let r = exchange(cfg, follow_request(to), timeout)?;
    outcome(cfg, cfg.fin.id, to, &r)
}

/// What the controller of `fin` answered to a request to follow `to` (here or through the
/// bridge, `finstack swap --connect`).
pub fn outcome(cfg: &Config, fin: u32, to: u32, r: &ControlReply) -> Result<SwapOutcome, SwapError> {
    match r.status {
        control_status::SWITCHED => Ok(SwapOutcome::Switched { k: r.k }),
        control_status::ALREADY_FOLLOWING => Ok(SwapOutcome::AlreadyFollowing { k: r.k }),
        _ => {
            let stale_after_ms = f64::from(cfg.controller.stale_after_periods) * cfg.loop_.period_s * 1e3;
            Err(SwapError::Refused { fin, to, following: r.following, why: refusal_reason(r, stale_after_ms) })
        }
    }
}
