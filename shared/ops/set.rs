//! `finstack set`: live parameters of a running controller (`finstack_model::live`), through
//! the same acknowledged exchange as `finstack swap` ([`crate::swap::exchange`]). The values
//! are checked by the config's rules before anything is sent; the controller applies them
//! all at once at a cycle boundary and answers with that cycle.

use std::time::Duration;

use finstack_config::Config;
use finstack_model::live::{LiveParam, ParamChange};
use finstack_wire::samples::MAX_PARAMS_PER_REQUEST;
use finstack_wire::samples::{control_commands, control_status, ControlReply, ControlSample, ParamValue};

use crate::swap::{new_request_id, SwapError};

/// Why a `finstack set` failed.
#[derive(Debug, thiserror::Error)]
pub enum SetError {
    /// The exchange failed (IPC, or no controller answered).
    #[error(transparent)]
    Exchange(#[from] SwapError),
    /// Through the bridge: it failed or refused.
    #[error(transparent)]
    Remote(#[from] crate::remote::RemoteError),
    /// More changes than one request holds.
    #[error("at most {MAX_PARAMS_PER_REQUEST} parameters per finstack set ({0} given)")]
    TooMany(usize),
    /// The controller refused: nothing of the request was applied.
    #[error("fin {fin}: set refused: {why}; nothing was changed")]
    Refused {
        /// Fin.
        fin: u32,
        /// The controller's reason, in words.
        why: String,
    },
}

/// The request that sets `changes`.
pub fn set_request(changes: &[ParamChange]) -> Result<ControlSample, SetError> {
    if changes.len() > MAX_PARAMS_PER_REQUEST {
        return Err(SetError::TooMany(changes.len()));
    }
    let mut params = [ParamValue::default(); MAX_PARAMS_PER_REQUEST];
    for (slot, c) in params.iter_mut().zip(changes) {
        *slot = ParamValue { param: c.param.code(), reserved: 0, value: c.value };
    }
    Ok(ControlSample {
        request_id: new_request_id(),
        command: control_commands::SET_PARAMS,
        n_params: changes.len() as u32,
        params,
        ..ControlSample::default()
    })
}

/// What the controller of `fin` answered to a set: the cycle from which the changes apply.
pub fn outcome(fin: u32, r: &ControlReply) -> Result<u64, SetError> {
    let param = LiveParam::from_code(r.param).map_or_else(|| format!("parameter code {}", r.param), |p| p.to_string());
    let why = match r.status {
        control_status::APPLIED => return Ok(r.k),
        control_status::INVALID_PARAM => format!("{param} is not a live parameter here, or its value breaks its rule"),
        control_status::NOT_A_SINE => format!("{param} is live only for a sine reference"),
        control_status::BAD_REQUEST => "the request held no parameter".to_string(),
        control_status::UNKNOWN_COMMAND => "this controller does not know the set command".to_string(),
        other => format!("unexpected status {other}"),
    };
    Err(SetError::Refused { fin, why })
}

/// Sets `changes` on fin `cfg.fin.id`'s controller (already checked with
/// [`Config::with_live_changes`]) and returns the cycle from which they apply.
pub fn set_params(cfg: &Config, changes: &[ParamChange], timeout: Duration) -> Result<u64, SetError> {
    let r = crate::swap::exchange(cfg, set_request(changes)?, timeout)?;
    outcome(cfg.fin.id, &r)
}

/// [`set_params`] through a remote stack's bridge (`finstack set --connect`).
pub fn set_params_remote(
    remote: &crate::remote::RemoteArgs,
    fin: u32,
    changes: &[ParamChange],
    timeout: Duration,
) -> Result<u64, SetError> {
    let r = crate::remote::exchange(remote, fin, set_request(changes)?, timeout)?;
    outcome(fin, &r)
}
