//! The attribution's rules, case by case.

use super::*;

const MS: u64 = 1_000_000;

fn stall(release_ns: u64, late_ns: u64, prev_wake_ns: u64) -> StallSample {
    StallSample { seq: 0, release_ns, late_ns, prev_wake_ns, core: 1, source_id: 1 }
}

fn measured(f: impl FnOnce(&mut CycleEvidence)) -> CycleEvidence {
    let mut e = CycleEvidence { measured: true, ..Default::default() };
    f(&mut e);
    e
}

#[test]
fn overlapping_stalls_are_summed_and_bounded_by_the_previous_wake() {
    // two stalls inside a 10 ms window: 2 ms and 3 ms certain, each may have begun 0.25 ms earlier
    let stalls = CoreStalls::from_samples([
        stall(101 * MS, 2 * MS, 100 * MS + MS * 3 / 4),
        stall(105 * MS, 3 * MS, 104 * MS + MS * 3 / 4),
    ]);
    let o = stalls.overlap(1, 100 * MS, 110 * MS);
    assert_eq!(o.certain_ns, 5 * MS);
    assert_eq!(o.bound_ns, 5 * MS + MS / 2);
    // a stall ending just inside the window counts only its part inside
    let o = stalls.overlap(1, 102 * MS, 110 * MS);
    assert_eq!(o.certain_ns, MS + 3 * MS);
}

#[test]
fn a_sleep_in_the_cycle_is_blocked_and_a_lockstep_wait_is_waiting() {
    let miss = Outlier::new(3, 0, 15 * MS);
    let sleep = measured(|e| {
        e.cycle_ns = 15 * MS;
        e.cpu_ns = MS / 10;
        e.voluntary_switches = 1;
    });
    let e = attribute(&miss.with_evidence(sleep), 10 * MS, &[1], &CoreStalls::default());
    assert_eq!((e.cause, e.reason), (Cause::Stack, Some(StackReason::Blocked)));
    let wait = CycleEvidence { lockstep_wait_ns: 14 * MS, ..sleep };
    let e = attribute(&miss.with_evidence(wait), 10 * MS, &[1], &CoreStalls::default());
    assert_eq!((e.cause, e.reason), (Cause::Stack, Some(StackReason::Waiting)));
    // the same off-CPU time without a voluntary switch was stolen
    let stolen = CycleEvidence { voluntary_switches: 0, ..sleep };
    let e = attribute(&miss.with_evidence(stolen), 10 * MS, &[1], &CoreStalls::default());
    assert_eq!((e.cause, e.kind), (Cause::Platform, Some(PlatformKind::Stolen)));
}

#[test]
fn a_late_timer_is_the_platform_s_only_as_far_as_a_stall_shows_it() {
    // woken 1.1 ms late at a 1 ms deadline, straight onto the CPU
    let late = measured(|e| {
        e.wake_late_ns = 1_100_000;
        e.cycle_ns = 100_000;
        e.cpu_ns = 100_000;
    });
    let miss = Outlier::new(3, 100 * MS, 1_200_000).with_evidence(late);
    let e = attribute(&miss, MS, &[1], &CoreStalls::default());
    assert_eq!(e.cause, Cause::Unexplained, "{e:?}");
    assert_eq!(e.shares.unexplained_ns, 1_100_000);
    // a sentinel stall over the same time: certain from 100.4 ms, possibly from 100.15 ms
    let stalls = CoreStalls::from_samples([stall(100 * MS + 400_000, 700_000, 100 * MS + 150_000)]);
    let e = attribute(&miss, MS, &[1], &stalls);
    assert_eq!((e.cause, e.kind), (Cause::Platform, Some(PlatformKind::TimerLate)), "{e:?}");
    assert_eq!(e.core_stall_ns, 700_000);
}

#[test]
fn without_evidence_a_stall_covering_the_overrun_is_needed() {
    let miss = Outlier::new(3, 100 * MS, 14 * MS);
    let short = CoreStalls::from_samples([stall(103 * MS, 2 * MS, 102 * MS + 750_000)]);
    assert_eq!(attribute(&miss, 10 * MS, &[1], &short).cause, Cause::Unexplained);
    let long = CoreStalls::from_samples([stall(103 * MS, 5 * MS, 102 * MS + 750_000)]);
    let e = attribute(&miss, 10 * MS, &[0, 1], &long);
    assert_eq!((e.cause, e.kind, e.core), (Cause::Platform, Some(PlatformKind::CoreStalled), Some(1)));
}

#[test]
fn a_trace_showing_a_stack_process_makes_a_preemption_the_stack_s() {
    let evidence = measured(|e| {
        e.wake_late_ns = 3 * MS;
        e.wake_run_delay_ns = 3 * MS;
        e.cycle_ns = 50_000;
        e.cpu_ns = 50_000;
    });
    let miss = Outlier::new(574, 0, 3 * MS + 50_000).with_evidence(evidence);
    let mut e = attribute(&miss, MS, &[1], &CoreStalls::default());
    assert_eq!(e.kind, Some(PlatformKind::Preempted));
    let holder = |own| TraceHolder { comm: "finstack".into(), pid: 42, own, ns: 2_260_000 };
    let verdict = |own| TraceVerdict {
        k: 574,
        core: 1,
        verdict: "…".into(),
        holder: Some(holder(own)),
        interrupts_ns: 0,
        silence_ns: 0,
    };
    let mut foreign = e.clone();
    apply_verdict(&mut foreign, MS, &verdict(false));
    assert_eq!((foreign.cause, foreign.by.as_deref()), (Cause::Platform, Some("finstack (42)")));
    apply_verdict(&mut e, MS, &verdict(true));
    assert_eq!((e.cause, e.reason), (Cause::Stack, Some(StackReason::OwnProcess)));
}

#[test]
fn a_trace_turns_an_unexplained_miss_into_the_platform_s_only_with_evidence() {
    // woken 1.1 ms late at a 1 ms deadline, no sentinel stall: unexplained by the clocks
    let late = measured(|e| {
        e.wake_late_ns = 1_100_000;
        e.cycle_ns = 100_000;
        e.cpu_ns = 100_000;
    });
    let miss = attribute(&Outlier::new(9, 0, 1_200_000).with_evidence(late), MS, &[1], &CoreStalls::default());
    assert_eq!(miss.cause, Cause::Unexplained);
    let verdict =
        |holder, silence_ns| TraceVerdict {
            k: 9, core: 1, verdict: "…".into(), holder, interrupts_ns: 0, silence_ns
        };
    // a silence shorter than the overrun shows nothing
    let mut e = miss.clone();
    apply_verdict(&mut e, MS, &verdict(None, 150_000));
    assert_eq!(e.cause, Cause::Unexplained);
    // no event at all on the core for longer than the overrun: the vCPU was gone
    let mut e = miss.clone();
    apply_verdict(&mut e, MS, &verdict(None, 1_050_000));
    assert_eq!((e.cause, e.kind), (Cause::Platform, Some(PlatformKind::TimerLate)));
    // another task held the core for the overrun
    let kdamond = TraceHolder { comm: "kdamond.0".into(), pid: 344, own: false, ns: 977_000 };
    let mut e = miss.clone();
    apply_verdict(&mut e, MS, &verdict(Some(kdamond), 0));
    assert_eq!(
        (e.cause, e.kind, e.by.as_deref()),
        (Cause::Platform, Some(PlatformKind::Preempted), Some("kdamond.0 (344)"))
    );
}
