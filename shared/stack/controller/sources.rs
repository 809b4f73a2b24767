//! A fin's state sources and the swap rules: which states are accepted and kept per source,
//! which source is followed, and what `finstack swap` may change; the operator's requests
//! (swap and `finstack set`) are answered here at each cycle boundary.

use super::*;

/// The newest accepted state of one source.
#[derive(Debug, Clone, Copy)]
pub(super) struct SourceSlot {
    pub(super) source_id: u32,
    pub(super) publisher: PublisherId,
    pub(super) last_seq: u64,
    pub(super) latest: StateSample,
}

impl FinLoop {
    /// Takes every pending state sample: validates it, keeps the newest per source, and
    /// makes the followed source's newest the state of this cycle. Never allocates.
    pub(super) fn drain_states(&mut self) -> Result<(), IpcError> {
        let now = now_ns();
        let (settings, sources, rejected, origins, port) = (
            &self.settings,
            &mut self.sources,
            &mut self.counters.rejected_states,
            &mut self.state_sources,
            &self.ports.state,
        );
        let n = port.drain_with_origin(|publisher, s| {
            if origins.admits(publisher, port) {
                accept_state(sources, rejected, settings, now, publisher, s);
            } else {
                rejected.foreign_publisher += 1;
            }
        })?;
        self.counters.states_received += n as u64;
        if self.followed.is_none() {
            // Follow the initial source once it delivers, else the first that delivered.
            let initial = self.initial_source;
            if let Some(id) = self
                .sources
                .iter()
                .flatten()
                .find(|slot| initial.is_none_or(|id| slot.source_id == id))
                .map(|slot| slot.source_id)
            {
                self.follow(id);
            }
        }
        if let Some(id) = self.followed {
            if let Some(slot) = self.sources.iter().flatten().find(|slot| slot.source_id == id) {
                self.newest = Some(slot.latest);
            }
        }
        Ok(())
    }

    /// Answers the pending operator commands at the cycle boundary of cycle `k`: a switch to
    /// a source that is delivering valid, fresh states happens now; any other request is
    /// refused and the loop keeps following its source. Every request gets a reply. A receive
    /// error is counted and the loop goes on.
    pub(super) fn apply_control(&mut self, k: u64, release_ns: u64) {
        let mut requests = [ControlSample::default(); 4];
        let mut n = 0;
        let (port, origins, foreign) = (&self.ports.control, &mut self.operators, &mut self.counters.foreign_controls);
        let drained = port.drain_with_origin(|publisher, c| {
            if origins.admits(publisher, port) {
                requests[n % requests.len()] = c;
                n += 1;
            } else {
                *foreign += 1;
            }
        });
        self.counters.receive_errors += u64::from(drained.is_err());
        for c in requests.iter().take(n.min(requests.len())) {
            let (reply_k, status, age_ns, param) = if c.command == control_commands::SET_PARAMS {
                let (at, status, param) = self.set_request(c, k);
                (at, status, u64::MAX, param)
            } else {
                let (status, age_ns) = self.follow_request(c, k, release_ns);
                (k, status, age_ns, 0)
            };
            self.counters.refused_controls += u64::from(!matches!(
                status,
                control_status::SWITCHED | control_status::ALREADY_FOLLOWING | control_status::APPLIED
            ));
            let reply = ControlReply {
                seq: self.reply_seq,
                request_id: c.request_id,
                k: reply_k,
                age_ns,
                answered_ns: finstack_rt::now_ns(),
                command: c.command,
                source_id: c.source_id,
                status,
                following: self.followed.unwrap_or(0),
                param,
                reserved: 0,
            };
            self.reply_seq += 1;
            let sent = counting_allocations(&mut self.counters.allocations_in_sends, || {
                self.ports.control_reply.publish(reply)
            });
            self.counters.publish_errors += u64::from(sent.is_err());
        }
    }

    /// Decides one request: its status and the requested source's state age.
    pub(super) fn follow_request(&mut self, c: &ControlSample, k: u64, release_ns: u64) -> (u32, u64) {
        if c.command != control_commands::FOLLOW_SOURCE {
            return (control_status::UNKNOWN_COMMAND, u64::MAX);
        }
        let Some(slot) = self.sources.iter().flatten().find(|slot| slot.source_id == c.source_id) else {
            return (control_status::UNKNOWN_SOURCE, u64::MAX);
        };
        let latest = slot.latest;
        let age_ns = release_ns.saturating_sub(latest.sample_time_ns);
        if Some(c.source_id) == self.followed {
            return (control_status::ALREADY_FOLLOWING, age_ns);
        }
        // Lockstep time is emulated: a source is live when its newest state is for one of
        // the last stale_after_periods cycles. In freerun it is the measurement's age.
        let fresh = if self.settings.lockstep {
            latest.k.saturating_add(self.settings.stale_after_periods) >= k
        } else {
            age_ns <= self.settings.stale_after_ns
        };
        if !fresh {
            return (control_status::STALE_SOURCE, age_ns);
        }
        self.follow(c.source_id);
        self.newest = Some(latest);
        self.counters.source_switches += 1;
        self.control.set_mode(Mode::Reseed);
        self.switch_unannounced = true;
        (control_status::SWITCHED, age_ns)
    }

    /// Follows source `id` from now on, and shares it with the recorder thread (one atomic
    /// store).
    pub(super) fn follow(&mut self, id: u32) {
        self.followed = Some(id);
        if let Some(share) = &self.followed_share {
            share.set(self.id, id);
        }
    }
}

/// Validates one state sample and, when good, stores it as its source's newest.
pub(super) fn accept_state(
    sources: &mut [Option<SourceSlot>; MAX_SOURCES],
    rejected: &mut RejectedStates,
    settings: &LoopSettings,
    now_ns: u64,
    publisher: PublisherId,
    s: StateSample,
) {
    if !s.y_mm.is_finite() {
        rejected.non_finite += 1;
        return;
    }
    if settings.lockstep && s.k > settings.max_state_k() {
        // Lockstep: k is the cycle the state is for, and a k past the run (near u64::MAX,
        // say) would end a resumed loop at once. In freerun it is the source's own read
        // count (a hardware driver's runs ahead of the releases) and nothing uses it.
        rejected.invalid_index += 1;
        return;
    }
    if s.y_mm.abs() > settings.max_abs_y_mm {
        rejected.out_of_range += 1;
        return;
    }
    // `now_ns` was read before the drain, and a drain that connects a publisher which just
    // joined (a second emulator) can take longer than the tolerance: a state published
    // meanwhile is not from the future. The clock is read again before refusing one.
    let future = |now: u64| s.sample_time_ns > now.saturating_add(FUTURE_TOLERANCE_NS);
    if future(now_ns) && future(finstack_rt::now_ns()) {
        rejected.from_future += 1;
        return;
    }
    let fresh = SourceSlot { source_id: s.source_id, publisher, last_seq: s.seq, latest: s };
    if let Some(slot) = sources.iter_mut().flatten().find(|slot| slot.source_id == s.source_id) {
        // The same producer must count up; a new producer (a restarted driver) starts afresh.
        if slot.publisher == publisher && s.seq <= slot.last_seq {
            rejected.sequence_backwards += 1;
            return;
        }
        *slot = fresh;
    } else if let Some(free) = sources.iter_mut().find(|slot| slot.is_none()) {
        *free = Some(fresh);
    } else {
        rejected.too_many_sources += 1;
    }
}
