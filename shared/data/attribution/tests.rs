//! The attribution's rules, case by case.

use super::*;
use finstack_wire::samples::StallSample;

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

#[test]
fn a_valve_driver_s_miss_is_split_over_its_hop_from_the_command_s_write() {
    // released at 100 ms, the command written 9 ms later (the controller on time at a 10 ms
    // deadline), applied at 100 + 12 ms: the 2 ms overrun lies wholly in the 3 ms hop
    let hop = |f: &dyn Fn(&mut CycleEvidence)| {
        let mut e = CycleEvidence { measured: true, woken_by_ns: 109 * MS, ..Default::default() };
        f(&mut e);
        Outlier::new(4, 100 * MS, 12 * MS).with_evidence(e)
    };
    // woken at once, then 2.9 ms runnable behind another task: preempted
    let preempted = hop(&|e| {
        e.wake_late_ns = 2_950_000;
        e.wake_run_delay_ns = 2_900_000;
        e.cycle_ns = 50_000;
        e.cpu_ns = 50_000;
    });
    let e = attribute(&preempted, 10 * MS, &[0, 1], &CoreStalls::default());
    assert_eq!((e.cause, e.kind), (Cause::Platform, Some(PlatformKind::Preempted)), "{e:?}");
    assert_eq!((e.release_ns, e.value_ns, e.k), (100 * MS, 12 * MS, 4), "the event keeps the miss's own window");
    // the sender's 9 ms are not charged: only the hop's 3 ms are
    assert_eq!(e.shares.platform_ns + e.shares.stack_ns + e.shares.unexplained_ns, 3 * MS, "{e:?}");
    // computing through the hop: the stack's
    let compute = hop(&|e| {
        e.wake_late_ns = 20_000;
        e.cycle_ns = 2_980_000;
        e.cpu_ns = 2_970_000;
    });
    let e = attribute(&compute, 10 * MS, &[0, 1], &CoreStalls::default());
    assert_eq!((e.cause, e.reason), (Cause::Stack, Some(StackReason::Compute)), "{e:?}");
    // the event reached it 2.9 ms late, not runnable meanwhile: unexplained, unless a sentinel
    // on its core saw the core stalled then
    let late = hop(&|e| {
        e.wake_late_ns = 2_900_000;
        e.cycle_ns = 100_000;
        e.cpu_ns = 100_000;
    });
    assert_eq!(attribute(&late, 10 * MS, &[0, 1], &CoreStalls::default()).cause, Cause::Unexplained);
    let on_core0 = StallSample { core: 0, ..stall(109 * MS + 250_000, 2_600_000, 109 * MS) };
    let e = attribute(&late, 10 * MS, &[0, 1], &CoreStalls::from_samples([on_core0]));
    assert_eq!((e.cause, e.kind, e.core), (Cause::Platform, Some(PlatformKind::WokenLate), Some(0)), "{e:?}");
    // a command written after the deadline: the sender's lateness, which the hop cannot explain
    let late_sender = Outlier::new(4, 100 * MS, 12 * MS).with_evidence(CycleEvidence {
        measured: true,
        woken_by_ns: 111_900_000,
        wake_late_ns: 50_000,
        cycle_ns: 50_000,
        cpu_ns: 50_000,
        ..Default::default()
    });
    let e = attribute(&late_sender, 10 * MS, &[0, 1], &CoreStalls::default());
    assert_eq!(e.cause, Cause::Unexplained, "{e:?}");
}

#[test]
fn a_woken_thread_s_run_delay_counts_only_from_its_own_event() {
    // blocked at 0; woken by an older command at 1 ms, runnable until 9 ms; the newest
    // command, written at 8 ms, found it runnable: 1 ms of its wake-up, not 8
    let t = |wall_ns, run_delay_ns| finstack_rt::evidence::ThreadTimes { wall_ns, run_delay_ns, ..Default::default() };
    let e = CycleEvidence::woken(8 * MS, &t(0, 0), &t(9 * MS, 8 * MS), &t(9 * MS + 50_000, 8 * MS));
    assert_eq!((e.wake_late_ns, e.wake_run_delay_ns, e.woken_by_ns), (MS, MS, 8 * MS));
    assert!(e.measured);
}

#[test]
fn a_release_that_finds_the_thread_still_current_is_split_by_its_cpu_time_since_the_publish() {
    // published 9 ms before the release, never slept since (no voluntary switch), woken
    // 3 ms late at a 1 ms deadline
    let overran = |cpu_ns: u64| {
        Outlier::new(5, 100 * MS, 3 * MS + 50_000).with_evidence(measured(|e| {
            e.wake_late_ns = 3 * MS;
            e.cycle_ns = 50_000;
            e.cpu_ns = 50_000;
            e.since_publish_measured = true;
            e.since_publish_ns = 12 * MS;
            e.since_publish_cpu_ns = cpu_ns;
        }))
    };
    // 100 µs of CPU in 12 ms: at least 2.9 ms after the release were neither CPU nor runnable
    let e = attribute(&overran(100_000), MS, &[1], &CoreStalls::default());
    assert_eq!((e.cause, e.kind), (Cause::Platform, Some(PlatformKind::Stolen)), "{e:?}");
    // 11.5 ms of CPU: at least 2.5 ms of it after the release, the overrun the stack's own
    let e = attribute(&overran(11_500_000), MS, &[1], &CoreStalls::default());
    assert_eq!((e.cause, e.reason), (Cause::Stack, Some(StackReason::Compute)), "{e:?}");
    // 6 ms of CPU: could all lie before the release, and covers the lateness: unexplained
    let e = attribute(&overran(6 * MS), MS, &[1], &CoreStalls::default());
    assert_eq!(e.cause, Cause::Unexplained, "{e:?}");
    // the same lateness after a sleep (a voluntary switch) is a late timer, as before
    let slept = Outlier {
        evidence: CycleEvidence { since_publish_voluntary: 1, ..overran(100_000).evidence },
        ..overran(100_000)
    };
    assert_eq!(attribute(&slept, MS, &[1], &CoreStalls::default()).cause, Cause::Unexplained);
}
