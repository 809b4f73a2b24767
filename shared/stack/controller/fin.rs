//! One fin inside the loop: its settings, mode and state, and its step at a release —
//! state in, one ADRC step or a hold, the command out, telemetry.

use super::*;

/// The loop's fixed settings, derived from the config once (never changed by a cycle).
#[derive(Debug, Clone, Copy)]
pub(super) struct LoopSettings {
    pub(super) period_ns: u64,
    pub(super) deadline_ns: u64,
    pub(super) last_k: u64,
    pub(super) lockstep: bool,
    pub(super) stale_after_ns: u64,
    pub(super) stale_after_periods: u64,
    pub(super) max_abs_y_mm: f64,
}

impl LoopSettings {
    /// The highest state index a source may send: the one after the last cycle.
    pub(super) fn max_state_k(&self) -> u64 {
        self.last_k.saturating_add(1)
    }
}

/// One fin inside the control loop: its controller, reference, ports, state sources, mode,
/// counters and histograms. The loop runs every fin's step at each release; the fins never
/// interact, so a dead source on one fin holds that fin only.
#[derive(Debug)]
pub(super) struct FinLoop {
    pub(super) id: u32,
    /// Wall time spent waiting for the lockstep plant's state since the loop last took it.
    pub(super) lockstep_wait_ns: u64,
    pub(super) settings: LoopSettings,
    /// Its controller, reference, mode and live parameters.
    pub(super) control: FinControl,
    /// Every live change applied, published and kept for the report.
    pub(super) params: ParamLog,
    /// The last `finstack set` answered (a resent copy gets the same answer).
    pub(super) last_set: Option<LastSet>,
    pub(super) ports: ControllerPorts,
    /// `compute` (this fin's step start → its command sent), `response` (release → its
    /// command sent), `state_age`; `wake` stays empty (a release is the loop's).
    pub(super) hist: ControllerHistograms,
    pub(super) miss_events: OutlierLog,
    pub(super) counters: ControllerCounters,
    pub(super) newest: Option<StateSample>,
    pub(super) sources: [Option<SourceSlot>; MAX_SOURCES],
    /// Who may send this fin states (its plant emulators, hardware driver, registered nodes).
    pub(super) state_sources: Origins,
    /// Who may acknowledge its commands (its valve driver).
    pub(super) valve_drivers: Origins,
    /// Who may send it operator commands (`finstack swap`, `finstack set`, the bridge).
    pub(super) operators: Origins,
    pub(super) followed: Option<u32>,
    /// Where the followed source is shared with the controller's recorder thread.
    pub(super) followed_share: Option<Arc<RunStateShare>>,
    /// The source to follow first (`--follow`); `None`: the first that delivers.
    pub(super) initial_source: Option<u32>,
    pub(super) last_ack_ns: Option<u64>,
    pub(super) started_ns: u64,
    pub(super) last_used_seq: Option<u64>,
    pub(super) consecutive_stalls: u64,
    /// A switch happened and its SOURCE_SWITCH flag is still to be published on the next
    /// cycle's command (a lockstep stall may lie in between).
    pub(super) switch_unannounced: bool,
    /// A command was sent at this release and its event is still to be notified.
    pub(super) sent: bool,
    pub(super) command_seq: u64,
    pub(super) reply_seq: u64,
    pub(super) k: u64,
    pub(super) done: bool,
}

/// What one fin's step at a release produced.
#[derive(Debug, Clone, Copy)]
pub(super) enum FinStep {
    /// A cycle ran: its command left at `publish_ns`; the telemetry is sent after every fin's
    /// command has been notified.
    Ran { publish_ns: u64, telemetry: TelemetrySample },
    /// Lockstep: the fin's state was late; a hold went out and the cycle runs at the next
    /// release.
    Stalled,
    /// The fin has run its last cycle.
    Done,
}

impl FinLoop {
    pub(super) fn new(cfg: &Config, settings: LoopSettings, id: u32, ports: ControllerPorts) -> Self {
        Self {
            id,
            settings,
            control: FinControl::new(
                &cfg.controller.gains(),
                Reference::from(&cfg.fin_reference(id)),
                cfg.loop_.period_s,
                cfg.ramp_cycles(),
            )
            .with_schedule(cfg.fin_schedule(id)),
            params: ParamLog::new(id),
            last_set: None,
            ports,
            hist: ControllerHistograms::default(),
            miss_events: OutlierLog::with_capacity(OUTLIER_CAPACITY),
            counters: ControllerCounters::default(),
            newest: None,
            sources: [None; MAX_SOURCES],
            state_sources: Origins::new(id, Sender::of::<StateSample>(&cfg.controller)),
            valve_drivers: Origins::new(id, Sender::of::<ValveSample>(&cfg.controller)),
            operators: Origins::new(id, Sender::of::<ControlSample>(&cfg.controller)),
            followed: None,
            followed_share: None,
            initial_source: None,
            last_ack_ns: None,
            started_ns: 0,
            last_used_seq: None,
            consecutive_stalls: 0,
            lockstep_wait_ns: 0,
            switch_unannounced: false,
            sent: false,
            command_seq: 0,
            reply_seq: 0,
            k: 0,
            done: false,
        }
    }

    /// Whether the valve driver acknowledged a command within `stale_after_periods`. A
    /// receive error is counted and the loop goes on; another publisher's valve samples are
    /// counted and never taken as an acknowledgement.
    pub(super) fn actuation_missing(&mut self, release_ns: u64) -> bool {
        let mut ack = self.last_ack_ns;
        let (port, origins, foreign) =
            (&self.ports.valve, &mut self.valve_drivers, &mut self.counters.foreign_valve_samples);
        let drained = port.drain_with_origin(|publisher, v| {
            if !origins.admits(publisher, port) {
                *foreign += 1;
            } else if v.flags & valve_flags::FROM_COMMAND != 0 {
                ack = Some(v.applied_ns);
            }
        });
        self.counters.receive_errors += u64::from(drained.is_err());
        self.last_ack_ns = ack;
        let since = ack.unwrap_or(self.started_ns);
        release_ns.saturating_sub(since) > self.settings.stale_after_ns + self.settings.period_ns
    }

    /// In lockstep, waits for the state of cycle `k` until `limit_ns`; returns whether it
    /// arrived.
    pub(super) fn wait_for_lockstep_state(&mut self, k: u64, limit_ns: u64) -> Result<bool, IpcError> {
        let mut waited = None;
        while self.newest.is_none_or(|s| s.k < k) {
            let now = now_ns();
            if now >= limit_ns || termination_requested() {
                break;
            }
            waited.get_or_insert(now);
            self.ports.state.wait(Duration::from_nanos(limit_ns - now))?;
            self.drain_states()?;
        }
        if let Some(from) = waited {
            self.counters.lockstep_waits += 1;
            self.lockstep_wait_ns += now_ns() - from;
        }
        Ok(self.newest.is_some_and(|s| s.k >= k))
    }

    /// The control decision of cycle k: a normal ADRC step on a fresh state, or hold.
    pub(super) fn compute(
        &mut self,
        k: u64,
        rel: &Release,
        lockstep_arrived: Option<bool>,
    ) -> (TrajectoryRow, u32, Option<StateSample>) {
        let mut flags = if rel.skipped_before > 0 { command_flags::AFTER_SKIP } else { 0 };
        let state = self.newest;
        let reused = state.is_some() && state.map(|s| s.seq) == self.last_used_seq;
        if reused {
            self.counters.stale_states += 1;
            flags |= command_flags::STALE_STATE;
        }
        // Lockstep time is emulated: the state is fresh when the one for cycle k arrived.
        // In freerun it is the wall-clock age of the measurement.
        let fresh = state.filter(|s| match lockstep_arrived {
            Some(arrived) => arrived,
            None => rel.release_ns.saturating_sub(s.sample_time_ns) <= self.settings.stale_after_ns,
        });
        let (control, log, port) = (&mut self.control, &mut self.params, &self.ports.params);
        control.begin_cycle(k, |c| log.publish(port, &c, 0));
        match fresh {
            Some(s) => {
                self.last_used_seq = Some(s.seq);
                (self.control.track(k, s.y_mm), flags, Some(s))
            }
            None => {
                self.counters.held_cycles += 1;
                let row = self.control.hold(k, state.map_or(f64::NAN, |s| s.y_mm));
                (row, flags | command_flags::HOLD, state)
            }
        }
    }

    /// This fin's step at release `rel`: take its state, one ADRC step (or hold), send its
    /// command (not yet notified) and record. `started_ns` is when the step began.
    pub(super) fn step(&mut self, rel: &Release, skipped_periods: u64) -> Result<FinStep, IpcError> {
        if self.done {
            return Ok(FinStep::Done);
        }
        let started_ns = now_ns();
        self.drain_states()?;
        // Lockstep emulation: the cycle index is the emulated sample index, one per cycle run.
        // Freerun (hardware time): it is the release index, so skips leave gaps.
        let k = if self.settings.lockstep { self.k } else { rel.index };
        self.apply_control(k, rel.release_ns);
        let mut lockstep_arrived = None;
        if self.settings.lockstep {
            // While holding, do not wait: the plant is gone until a state shows up by itself.
            let wait_ns = if self.control.mode() == Mode::Holding {
                0
            } else {
                (self.settings.deadline_ns as f64 * LOCKSTEP_WAIT_FRACTION) as u64
            };
            let arrived = self.wait_for_lockstep_state(k, rel.release_ns + wait_ns)?;
            if arrived {
                self.consecutive_stalls = 0;
            } else {
                self.consecutive_stalls += 1;
                if self.consecutive_stalls < self.settings.stale_after_periods {
                    // The emulated plant is late (a host stall): run cycle k at the next
                    // release rather than on an old state, so the trajectory stays exact; the
                    // valves get a hold command meanwhile. From stale_after_periods on it is
                    // a fault: hold.
                    self.counters.lockstep_stalls += 1;
                    self.send_command(k, rel, 0.0, u64::MAX, command_flags::HOLD | command_flags::LOCKSTEP_STALL);
                    return Ok(FinStep::Stalled);
                }
            }
            lockstep_arrived = Some(arrived);
        }
        let (row, flags, state) = self.compute(k, rel, lockstep_arrived);
        let last = k >= self.settings.last_k;
        let no_actuation = self.actuation_missing(rel.release_ns);
        self.counters.missing_actuation_cycles += u64::from(no_actuation);
        let switched = std::mem::take(&mut self.switch_unannounced);
        let flags = flags
            | if last { command_flags::LAST } else { 0 }
            | if switched { command_flags::SOURCE_SWITCH } else { 0 }
            | if no_actuation { command_flags::NO_ACTUATION } else { 0 };
        let seq = self.counters.cycles;
        let state_seq = state.map_or(u64::MAX, |s| s.seq);
        let publish_ns = self.send_command(k, rel, row.u_v, state_seq, flags);

        let response = publish_ns - rel.release_ns;
        let missed = response > self.settings.deadline_ns;
        self.hist.compute.record(publish_ns - started_ns);
        self.hist.response.record(response);
        if let Some(s) = state {
            self.hist.state_age.record(rel.release_ns.saturating_sub(s.sample_time_ns));
        }
        if missed {
            self.counters.misses += 1;
            self.miss_events.push(Outlier::new(k, rel.release_ns, response));
        }
        let telemetry = TelemetrySample {
            seq,
            k,
            release_index: rel.index,
            release_ns: rel.release_ns,
            wake_ns: rel.wake_ns,
            publish_ns,
            state_seq,
            state_sample_ns: state.map_or(0, |s| s.sample_time_ns),
            t_s: row.t_s,
            z_d_mm: row.z_d_mm,
            y_mm: row.y_mm,
            z1_hat_mm: row.z1_hat_mm,
            z2_hat: row.z2_hat,
            u_v: row.u_v,
            r_mm: row.r_mm,
            skipped_periods,
            misses: self.counters.misses,
            source_id: CONTROLLER_SOURCE_ID,
            state_source_id: state.map_or(0, |s| s.source_id),
            flags: flags | if missed { command_flags::DEADLINE_MISS } else { 0 },
            // the cycle's evidence: the loop's, set when every fin has stepped
            ..Default::default()
        };
        self.counters.cycles += 1;
        self.k = k + 1;
        self.done = last;
        Ok(FinStep::Ran { publish_ns, telemetry })
    }

    /// Loans, writes and sends one command (its event is notified once every fin has sent);
    /// returns when the send returned. A failed send is counted, not fatal.
    pub(super) fn send_command(&mut self, k: u64, rel: &Release, u_v: f64, state_seq: u64, flags: u32) -> u64 {
        let command = CommandSample {
            seq: self.command_seq,
            k,
            release_ns: rel.release_ns,
            written_ns: now_ns(),
            state_seq,
            u_v,
            source_id: CONTROLLER_SOURCE_ID,
            flags,
        };
        let sent = counting_allocations(&mut self.counters.allocations_in_sends, || self.ports.command.send(command));
        let publish_ns = now_ns();
        self.command_seq += 1;
        self.sent = true;
        self.counters.commands_published += u64::from(sent.is_ok());
        self.counters.publish_errors += u64::from(sent.is_err());
        publish_ns
    }

    /// Wakes the valve driver for the command sent at this release, if one was.
    pub(super) fn notify_command(&mut self) {
        if std::mem::take(&mut self.sent) {
            let woke = counting_allocations(&mut self.counters.allocations_in_sends, || self.ports.command.notify());
            self.counters.publish_errors += u64::from(woke.is_err());
        }
    }

    /// Sends a cycle's telemetry, without an event: the logger and `finstack top` drain on
    /// timers of their own, and a notification would cost the cycle a cross-core wake-up.
    pub(super) fn send_telemetry(&mut self, telemetry: TelemetrySample) {
        let sent =
            counting_allocations(&mut self.counters.allocations_in_sends, || self.ports.telemetry.send(telemetry));
        self.counters.publish_errors += u64::from(sent.is_err());
    }

    pub(super) fn report(&self) -> FinControllerReport {
        let mut latency_ns = BTreeMap::new();
        for (name, h) in
            [("compute", &self.hist.compute), ("response", &self.hist.response), ("state_age", &self.hist.state_age)]
        {
            latency_ns.insert(name.to_string(), h.figures());
        }
        let mut counters = self.counters;
        counters.publish_errors += self.params.publish_errors;
        counters.allocations_in_sends += self.params.allocations_in_sends;
        FinControllerReport {
            id: self.id,
            counters,
            latency_ns,
            miss_events: self.miss_events.events().to_vec(),
            following: self.followed,
        }
    }
}
