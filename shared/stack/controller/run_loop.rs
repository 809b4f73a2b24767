//! The control loop: one absolute-time clock and, at each release, every fin's step.

use super::*;

/// The control loop: one absolute-time clock and, at each release, one step per fin — the
/// fins of `[fins]` (one for a per-fin process). Every fin's command is sent before any is
/// notified, so the valve driver wakes once per release for all of them.
#[derive(Debug)]
pub struct ControllerLoop {
    pub(super) settings: LoopSettings,
    pub(super) fins: Vec<FinLoop>,
    /// The loop's own measures: `wake`, `compute` (wake → the last fin's command sent),
    /// `response` (release → the last fin's command sent), `state_age` (every fin's).
    pub(super) hist: ControllerHistograms,
    pub(super) miss_events: OutlierLog,
    pub(super) skip_events: OutlierLog,
    /// Releases run (`cycles`), misses of the last command, skipped periods, resume point.
    pub(super) counters: ControllerCounters,
    /// Each fin's step result at the current release (allocated once).
    pub(super) steps: Vec<FinStep>,
    pub(super) clock: Option<PeriodicClock>,
    pub(super) done: bool,
    /// A resumed run: what each fin followed at the start.
    pub(super) resumed: Vec<FinResume>,
    /// A resumed run: each fin's live values to take over (`live-params.json`).
    pub(super) resumed_live: Vec<Vec<ParamChange>>,
    /// The loop thread's own clocks (opened by `start`, on the thread that runs the loop).
    pub(super) thread_clock: Option<ThreadClock>,
    /// Those clocks when the last cycle's commands were out.
    pub(super) last_times: Option<ThreadTimes>,
    /// Where the last cycle's time went.
    pub(super) last_evidence: CycleEvidence,
}

impl ControllerLoop {
    /// A loop for the one fin of `ports` (`cfg`'s `[fin] id`); allocates everything it will
    /// ever need.
    pub fn new(cfg: &Config, ports: ControllerPorts) -> Self {
        Self::for_fins(cfg, vec![(cfg.fin.id, ports)])
    }

    /// A loop for every fin of `cfg` (`Config::fin_ids`), opening their ports on `ipc`.
    pub fn open(cfg: &Config, ipc: &Ipc) -> Result<Self, IpcError> {
        let ports = cfg
            .fin_ids()
            .into_iter()
            .map(|id| Ok((id, ControllerPorts::open_fin(ipc, id)?)))
            .collect::<Result<Vec<_>, IpcError>>()?;
        Ok(Self::for_fins(cfg, ports))
    }

    /// A loop for the fins `(id, ports)`, in that order.
    pub fn for_fins(cfg: &Config, fins: Vec<(u32, ControllerPorts)>) -> Self {
        let period_ns = cfg.loop_.period_ns();
        let settings = LoopSettings {
            period_ns,
            deadline_ns: cfg.loop_.deadline_ns(),
            last_k: cfg.loop_.last_k(),
            lockstep: cfg.plant.mode == PlantMode::Lockstep,
            stale_after_ns: u64::from(cfg.controller.stale_after_periods) * period_ns,
            stale_after_periods: u64::from(cfg.controller.stale_after_periods),
            max_abs_y_mm: cfg.controller.max_abs_y_mm,
        };
        let fins: Vec<FinLoop> = fins.into_iter().map(|(id, ports)| FinLoop::new(cfg, settings, id, ports)).collect();
        Self {
            settings,
            steps: vec![FinStep::Done; fins.len()],
            fins,
            hist: ControllerHistograms::default(),
            miss_events: OutlierLog::with_capacity(OUTLIER_CAPACITY),
            skip_events: OutlierLog::with_capacity(OUTLIER_CAPACITY),
            counters: ControllerCounters::default(),
            clock: None,
            done: false,
            resumed: Vec::new(),
            resumed_live: Vec::new(),
            thread_clock: None,
            last_times: None,
            last_evidence: CycleEvidence::default(),
        }
    }

    /// The fins this loop drives, in step order.
    pub fn fin_ids(&self) -> Vec<u32> {
        self.fins.iter().map(|f| f.id).collect()
    }

    /// Follow `source` from the start (and wait for it) on every fin, instead of the first
    /// source that delivers a valid state; `None` restores that default.
    pub fn set_initial_source(&mut self, source: Option<u32>) {
        self.fins.iter_mut().for_each(|f| f.initial_source = source);
    }

    /// Shares every fin's followed source and live-parameter changes (from now on, and
    /// those made so far) with a [`RunStateShare`], for the controller's recorder thread to
    /// persist.
    pub fn share_run_state(&mut self) -> Arc<RunStateShare> {
        let share = RunStateShare::new(&self.fin_ids());
        for f in &mut self.fins {
            if let Some(id) = f.followed {
                share.set(f.id, id);
            }
            for c in &f.params.kept {
                share.set_live(f.id, c.param, c.to);
            }
            f.followed_share = Some(Arc::clone(&share));
            f.params.share = Some(Arc::clone(&share));
        }
        share
    }

    /// A restarted controller: every fin takes over the live values its predecessor ran
    /// with (`live-params.json`), at once, at the cycle it resumes at
    /// ([`ControllerLoop::start_in`]); the schedule's changes due before it are taken at once
    /// too. Each is published on `fin/<id>/params` as resumed.
    pub fn resume_live(&mut self, persisted: &LiveValues) {
        self.resumed_live = self.fins.iter().map(|f| persisted.of_fin(f.id)).collect();
    }

    /// A restarted controller: every fin in `persisted` follows what its predecessor
    /// followed, whatever `--follow` said. Call before
    /// [`ControllerLoop::wait_for_first_states`]; [`ControllerLoop::resumed_following`] then
    /// tells whether each source delivered. A fin whose source is gone holds: nothing else is
    /// followed unless a swap asks for it.
    pub fn resume_following(&mut self, persisted: &FollowedSources) {
        for f in &mut self.fins {
            if let Some(&id) = persisted.fins.get(&f.id) {
                f.initial_source = Some(id);
                f.follow(id);
            }
        }
        self.resumed =
            self.fins.iter().map(|f| FinResume { fin: f.id, following: f.followed, delivering: false }).collect();
    }

    /// After [`ControllerLoop::resume_following`] and the wait for the first states: what each
    /// fin follows and whether that source has delivered (kept for the report).
    pub fn resumed_following(&mut self) -> &[FinResume] {
        for (r, f) in self.resumed.iter_mut().zip(&self.fins) {
            r.following = f.followed;
            r.delivering = f.newest.is_some();
        }
        &self.resumed
    }

    /// Looks up the publishers of every fin's valve topic that are there now, before the
    /// first release, so that the loop finds its valve driver known (the state topics' were
    /// looked up as their first states arrived).
    pub fn identify_peers(&mut self) {
        for f in &mut self.fins {
            f.valve_drivers.prime(&f.ports.valve);
            f.state_sources.prime(&f.ports.state);
            f.operators.prime(&f.ports.control);
        }
    }

    /// What identifying publishers has cost the loop so far (iceoryx2's registry reads,
    /// counted on a real-time thread only).
    pub fn peer_lookups(&self) -> SystemCalls {
        let mut c = SystemCalls::default();
        for f in &self.fins {
            c.add(f.state_sources.lookup_cost());
            c.add(f.valve_drivers.lookup_cost());
            c.add(f.operators.lookup_cost());
        }
        c
    }

    /// Waits (up to `timeout` in all) for the first state sample of every fin; returns the
    /// fins that had none.
    pub fn wait_for_first_states(&mut self, timeout: Duration) -> Result<Vec<u32>, IpcError> {
        let end = now_ns() + timeout.as_nanos() as u64;
        for fin in &mut self.fins {
            loop {
                fin.drain_states()?;
                let now = now_ns();
                if fin.newest.is_some() || now >= end || termination_requested() {
                    break;
                }
                fin.ports.state.wait(Duration::from_nanos((end - now).min(50_000_000)))?;
            }
        }
        Ok(self.fins.iter().filter(|f| f.newest.is_none()).map(|f| f.id).collect())
    }

    /// Waits (up to `timeout`) for the first state sample of every fin; returns whether each
    /// had one.
    pub fn wait_for_first_state(&mut self, timeout: Duration) -> Result<bool, IpcError> {
        Ok(self.wait_for_first_states(timeout)?.is_empty())
    }

    /// Sets the first release t_0.
    pub fn start(&mut self, t0_ns: u64) {
        self.thread_clock = Some(ThreadClock::for_current_thread());
        self.fins.iter_mut().for_each(|f| f.started_ns = t0_ns);
        self.clock = Some(PeriodicClock::new(t0_ns, self.settings.period_ns));
    }

    /// Starts in the run `epoch`: at its first release when it has not begun yet, otherwise
    /// (a restarted controller) at the next release to come, with the same reference time
    /// and end. A resumed lockstep fin continues at the cycle of its plant's newest state.
    pub fn start_in(&mut self, epoch: &RunEpoch) {
        let now = now_ns();
        if epoch.t0_ns > now {
            return self.start(epoch.t0_ns);
        }
        self.thread_clock = Some(ThreadClock::for_current_thread());
        let next = epoch.next_index_after(now);
        let started_ns = epoch.t0_ns + next * epoch.period_ns;
        self.clock = Some(PeriodicClock::starting_at(epoch.t0_ns, epoch.period_ns, next));
        self.counters.resumed_at_k = Some(next);
        let lockstep = self.settings.lockstep;
        for f in &mut self.fins {
            f.started_ns = started_ns;
            f.k = if lockstep { f.newest.map_or(next, |s| s.k) } else { next };
            f.counters.resumed_at_k = Some(f.k);
            f.control.set_mode(Mode::Reseed);
        }
        let values = std::mem::take(&mut self.resumed_live);
        for (i, f) in self.fins.iter_mut().enumerate() {
            let (control, log, port) = (&mut f.control, &mut f.params, &f.ports.params);
            control.resume(f.k, values.get(i).map_or(&[], Vec::as_slice), |c| log.publish(port, &c, 0));
        }
    }

    /// Whether every fin has run its last cycle (k = round(duration/period)).
    pub fn is_done(&self) -> bool {
        self.done
    }

    /// The counters so far: the loop's releases, misses and skips, and the sum of its fins'
    /// other counters.
    pub fn counters(&self) -> ControllerCounters {
        let mut c = ControllerCounters::default();
        for f in &self.fins {
            let x = &f.counters;
            c.states_received += x.states_received;
            c.stale_states += x.stale_states;
            c.held_cycles += x.held_cycles;
            c.lockstep_waits += x.lockstep_waits;
            c.lockstep_stalls += x.lockstep_stalls;
            c.publish_errors += x.publish_errors + f.params.publish_errors;
            c.commands_published += x.commands_published;
            c.allocations_in_sends += x.allocations_in_sends + f.params.allocations_in_sends;
            c.rejected_states.add(&x.rejected_states);
            c.source_switches += x.source_switches;
            c.missing_actuation_cycles += x.missing_actuation_cycles;
            c.receive_errors += x.receive_errors;
            c.foreign_valve_samples += x.foreign_valve_samples;
            c.refused_controls += x.refused_controls;
            c.foreign_controls += x.foreign_controls;
        }
        c.cycles = self.counters.cycles;
        c.misses = self.counters.misses;
        c.skipped_periods = self.counters.skipped_periods;
        c.resumed_at_k = match self.fins.as_slice() {
            [one] => one.counters.resumed_at_k,
            _ => self.counters.resumed_at_k,
        };
        c
    }

    /// The loop's histograms so far.
    pub fn histograms(&self) -> &ControllerHistograms {
        &self.hist
    }

    /// Runs cycles until the last one, or until SIGINT/SIGTERM.
    pub fn run(&mut self) -> Result<(), IpcError> {
        while !self.done && !termination_requested() {
            self.run_cycle()?;
        }
        Ok(())
    }

    /// Sleeps until the next release and runs one cycle.
    pub fn run_cycle(&mut self) -> Result<(), IpcError> {
        let rel = self.clock.as_mut().expect("start() before run_cycle()").wait();
        if termination_requested() {
            return Ok(());
        }
        self.run_released(rel)
    }

    /// The body of one cycle for a release that has already happened: every fin's step
    /// (state, ADRC step, command sent), then every command notified, then every fin's
    /// telemetry, then the loop's measures. `run_cycle` is `wait` + this; the criterion bench
    /// times this alone.
    pub fn run_released(&mut self, rel: Release) -> Result<(), IpcError> {
        let wake_times = self.thread_clock.as_ref().map(ThreadClock::read);
        // Fault rehearsal: a stall of the stack's own, asked for by `--fault stall:…`.
        finstack_rt::take_stall_request().carry_out();
        let skipped = self.counters.skipped_periods;
        // The cycle index of this release: the emulated sample index of the first fin in
        // lockstep, the release index in freerun.
        let cycle_k = match self.fins.first() {
            Some(f) if self.settings.lockstep => f.k,
            _ => rel.index,
        };
        for (fin, step) in self.fins.iter_mut().zip(self.steps.iter_mut()) {
            *step = fin.step(&rel, skipped)?;
        }
        let evidence = self.take_evidence(&rel, wake_times);
        self.fins.iter_mut().for_each(FinLoop::notify_command);
        let mut last_publish_ns = None;
        for (fin, step) in self.fins.iter_mut().zip(self.steps.iter()) {
            if let FinStep::Ran { publish_ns, mut telemetry } = *step {
                telemetry.set_evidence(&evidence);
                fin.send_telemetry(telemetry);
                last_publish_ns = last_publish_ns.max(Some(publish_ns));
                if telemetry.state_sample_ns != 0 {
                    self.hist.state_age.record(rel.release_ns.saturating_sub(telemetry.state_sample_ns));
                }
            }
        }
        if let Some(publish_ns) = last_publish_ns {
            let response = publish_ns - rel.release_ns;
            self.hist.wake.record(rel.wake_ns - rel.release_ns);
            self.hist.compute.record(publish_ns - rel.wake_ns);
            self.hist.response.record(response);
            if response > self.settings.deadline_ns {
                self.counters.misses += 1;
                self.miss_events.push(Outlier::new(cycle_k, rel.release_ns, response).with_evidence(evidence));
            }
            self.counters.cycles += 1;
        }
        self.done = self.fins.iter().all(|f| f.done);
        self.finish_cycle(cycle_k, &rel);
        Ok(())
    }

    /// Where this cycle's time went, from the thread's clocks at the wake-up (`wake`) and
    /// now, with every command out; the lockstep waits of every fin. Unmeasured without a
    /// thread clock (a loop not started: the criterion bench).
    fn take_evidence(&mut self, rel: &Release, wake: Option<ThreadTimes>) -> CycleEvidence {
        let lockstep_wait_ns = self.fins.iter_mut().map(|f| std::mem::take(&mut f.lockstep_wait_ns)).sum();
        let (Some(clock), Some(wake)) = (self.thread_clock.as_ref(), wake) else {
            return CycleEvidence::default();
        };
        let publish = clock.read();
        let mut e = CycleEvidence::between(rel.release_ns, self.last_times.as_ref(), &wake, &publish);
        e.wake_late_ns = rel.wake_ns.saturating_sub(rel.release_ns);
        e.lockstep_wait_ns = lockstep_wait_ns;
        self.last_times = Some(publish);
        self.last_evidence = e;
        e
    }

    /// Ends the cycle `k` released at `rel`: the next release is the first still to come;
    /// the ones in between are skipped, counted and logged.
    pub(super) fn finish_cycle(&mut self, k: u64, rel: &Release) {
        let end_ns = now_ns();
        let skipped = self.clock.as_mut().expect("started").finish(end_ns);
        if skipped > 0 {
            self.counters.skipped_periods += skipped;
            self.skip_events
                .push(Outlier::new(k, rel.release_ns, end_ns - rel.release_ns).with_evidence(self.last_evidence));
        }
    }

    /// The report of the run so far.
    pub fn report(&self, rt: RtReport, loop_allocations: Option<finstack_rt::alloc::RtAllocStats>) -> ControllerReport {
        let mut latency_ns = BTreeMap::new();
        for (name, h) in self.named_histograms() {
            latency_ns.insert(name.to_string(), h.figures());
        }
        let fins = if self.fins.len() > 1 { self.fins.iter().map(FinLoop::report).collect() } else { Vec::new() };
        ControllerReport {
            rt,
            period_ns: self.settings.period_ns,
            deadline_ns: self.settings.deadline_ns,
            counters: self.counters(),
            latency_ns,
            miss_events: self.miss_events.events().to_vec(),
            skip_events: self.skip_events.events().to_vec(),
            outliers_dropped: self.miss_events.dropped() + self.skip_events.dropped(),
            loop_allocations,
            peer_lookups: self.peer_lookups(),
            resumed_following: self.resumed.clone(),
            fins,
            live_changes: self.fins.iter().flat_map(|f| f.params.kept.iter().copied()).collect(),
            live_changes_dropped: self.fins.iter().map(|f| f.params.dropped).sum(),
        }
    }

    /// The measures with their names, plus the coordinated-omission-corrected variants.
    pub fn named_histograms(&self) -> Vec<(&'static str, LatencyHistogram)> {
        let p = self.settings.period_ns;
        vec![
            ("wake", self.hist.wake.clone()),
            ("compute", self.hist.compute.clone()),
            ("response", self.hist.response.clone()),
            ("state_age", self.hist.state_age.clone()),
            ("wake_co", self.hist.wake.corrected(p)),
            ("response_co", self.hist.response.corrected(p)),
        ]
    }
}
