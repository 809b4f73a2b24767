//! Live parameters in the loop: an operator's `finstack set` answered at a cycle boundary,
//! and every applied change (the schedule's too) published on `fin/<id>/params` and kept for
//! `controller.json`. Nothing here allocates in the cycle: the log is reserved up front.

use super::*;

/// Live changes kept for the report; more are only counted (the recording has them all).
pub const PARAM_LOG_CAPACITY: usize = 1024;

/// Where one fin's applied changes go: `fin/<id>/params` and the report's log.
#[derive(Debug)]
pub(super) struct ParamLog {
    pub(super) fin: u32,
    /// Where every change's target is shared with the controller's recorder thread (for a
    /// restarted controller to take over).
    pub(super) share: Option<Arc<RunStateShare>>,
    pub(super) seq: u64,
    pub(super) kept: Vec<LiveChange>,
    pub(super) dropped: u64,
    pub(super) publish_errors: u64,
    pub(super) allocations_in_sends: u64,
}

impl ParamLog {
    pub(super) fn new(fin: u32) -> Self {
        Self {
            fin,
            share: None,
            seq: 0,
            kept: Vec::with_capacity(PARAM_LOG_CAPACITY),
            dropped: 0,
            publish_errors: 0,
            allocations_in_sends: 0,
        }
    }

    /// Publishes on `port` and keeps one applied change (`request_id` 0: the schedule's).
    pub(super) fn publish(&mut self, port: &TopicPublisher<ParamSample>, c: &AppliedChange, request_id: u64) {
        let sample = ParamSample {
            seq: self.seq,
            k: c.k,
            request_id,
            applied_ns: now_ns(),
            from: c.from,
            to: c.to,
            ramp_cycles: c.ramp_cycles,
            param: c.param.code(),
            origin: param_origin::of(c.origin),
            source_id: CONTROLLER_SOURCE_ID,
            reserved: 0,
        };
        self.seq += 1;
        if let Some(share) = &self.share {
            share.set_live(self.fin, c.param, c.to);
        }
        let sent = counting_allocations(&mut self.allocations_in_sends, || port.send(sample));
        self.publish_errors += u64::from(sent.is_err());
        if self.kept.len() < self.kept.capacity() {
            self.kept.push(LiveChange::applied(self.fin, c, request_id));
        } else {
            self.dropped += 1;
        }
    }
}

/// The last `SET_PARAMS` request answered, so that a resent copy gets the same answer and is
/// not applied twice.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct LastSet {
    pub(super) request_id: u64,
    pub(super) k: u64,
    pub(super) status: u32,
    pub(super) param: u32,
}

impl FinLoop {
    /// Decides one `SET_PARAMS` request at cycle `k`: all of its changes applied at once from
    /// this cycle on, or none. Returns (status, refused parameter's code).
    pub(super) fn set_request(&mut self, c: &ControlSample, k: u64) -> (u64, u32, u32) {
        if let Some(last) = self.last_set.filter(|l| l.request_id == c.request_id) {
            return (last.k, last.status, last.param);
        }
        let (status, param) = self.decide_set(c, k);
        self.last_set = Some(LastSet { request_id: c.request_id, k, status, param });
        (k, status, param)
    }

    fn decide_set(&mut self, c: &ControlSample, k: u64) -> (u32, u32) {
        let n = c.n_params as usize;
        if n == 0 || n > c.params.len() {
            return (control_status::BAD_REQUEST, 0);
        }
        let mut changes = [ParamChange { param: LiveParam::K, value: 0.0 }; MAX_PARAMS_PER_REQUEST];
        for (slot, p) in changes.iter_mut().zip(&c.params[..n]) {
            let Some(param) = LiveParam::from_code(p.param) else {
                return (control_status::INVALID_PARAM, p.param);
            };
            *slot = ParamChange { param, value: p.value };
        }
        let (control, log, port) = (&mut self.control, &mut self.params, &self.ports.params);
        match control.apply(k, &changes[..n], |applied| log.publish(port, &applied, c.request_id)) {
            Ok(()) => (control_status::APPLIED, 0),
            Err(e @ LiveError::NotASine { .. }) => (control_status::NOT_A_SINE, e.param().code()),
            Err(e) => (control_status::INVALID_PARAM, e.param().code()),
        }
    }
}
