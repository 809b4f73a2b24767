//! The controller's cycle never calls the system allocator (DESIGN.md §2: "no allocation").
//!
//! Method (after taktora's `no_alloc_dispatch`): the global allocator is finstack's
//! `RtAllocator`, which counts every system-allocator call made by a thread marked real-time.
//! The test drives the real `ControllerLoop` over real iceoryx2 ports (a state publisher and
//! command/telemetry subscribers in this process), through normal cycles, a plant outage
//! (hold) and the recovery, and requires the count over 100 cycles after a 10-cycle warm-up
//! to be exactly 0. The negative control first shows that the counter does catch a planted
//! allocation — otherwise a 0 would prove nothing. iceoryx2 0.10 boxes one small refcount per
//! loaned sample; those come from the allocator's fixed pool, and the test bounds them to the
//! two publishes per cycle and checks the pool never ran out.

use std::hint::black_box;

use finstack::rt::alloc::{self as rt_alloc, RtAllocator};
use finstack::rt::now_ns;
use finstack::stack::controller::{ControllerLoop, ControllerPorts};
use finstack::wire::ipc::Ipc;
use finstack::wire::samples::{CommandSample, StateSample, TelemetrySample};
use finstack::{Config, PlantMode};

#[global_allocator]
static ALLOC: RtAllocator = RtAllocator;

#[test]
fn controller_cycles_make_no_system_allocation() {
    // --- negative control: the counter sees a planted allocation on an RT thread
    let before = rt_alloc::rt_system_allocations();
    rt_alloc::enter_rt();
    black_box(vec![0u8; 4096]); // larger than a pool block: must reach the system allocator
    rt_alloc::leave_rt();
    assert_eq!(rt_alloc::rt_system_allocations() - before, 1, "the counter must catch a planted allocation");
    // ... and small ones are served by the pool, not hidden
    let pool_before = rt_alloc::stats().unwrap().pool_allocations;
    rt_alloc::enter_rt();
    black_box(Box::new(7u64));
    rt_alloc::leave_rt();
    assert_eq!(rt_alloc::stats().unwrap().pool_allocations - pool_before, 1);

    // --- the real loop over real ports, 1 ms period, freerun (the test thread is the plant)
    let prefix = format!("na{}_", std::process::id());
    let mut cfg = Config::default();
    cfg.loop_.period_s = 0.001;
    cfg.loop_.duration_s = 10.0;
    cfg.plant.mode = PlantMode::Freerun;
    cfg.ipc.prefix = prefix.clone();
    {
        let ipc = Ipc::open(&prefix, "no-alloc-test", 0).unwrap();
        let plant = ipc.publisher::<StateSample>().unwrap();
        let valve = ipc.subscriber::<CommandSample>(64).unwrap();
        let logger = ipc.subscriber::<TelemetrySample>(64).unwrap();
        let mut control = ControllerLoop::new(&cfg, ControllerPorts::open(&ipc).unwrap());
        let mut seq = 0u64;
        let mut publish_state = |present: bool| {
            if present {
                let s = StateSample {
                    seq,
                    k: seq,
                    sample_time_ns: now_ns(),
                    y_mm: 10.0,
                    source_id: 1,
                    ..Default::default()
                };
                plant.publish(s).unwrap();
                seq += 1;
            }
        };
        publish_state(true);
        assert!(control.wait_for_first_state(std::time::Duration::from_secs(2)).unwrap());
        control.start(now_ns() + 1_000_000);
        let mut cycle = |i: u32, control: &mut ControllerLoop| {
            // cycles 40..60 have no plant: the loop goes to hold and comes back
            publish_state(!(40..60).contains(&i));
            rt_alloc::enter_rt();
            control.run_cycle().unwrap();
            rt_alloc::leave_rt();
            valve.drain(|_| {}).unwrap();
            logger.drain(|_| {}).unwrap();
        };
        for i in 0..10 {
            cycle(i, &mut control);
        }
        let sys_before = rt_alloc::rt_system_allocations();
        let pool_before = rt_alloc::stats().unwrap();
        for i in 10..110 {
            cycle(i, &mut control);
        }
        let sys = rt_alloc::rt_system_allocations() - sys_before;
        let pool = rt_alloc::stats().unwrap();
        let counters = control.counters();
        assert_eq!(sys, 0, "system-allocator calls in 100 controller cycles");
        assert!(counters.held_cycles > 0, "the hold path was exercised: {counters:?}");
        assert_eq!(counters.cycles, 110);
        let per_cycle = (pool.pool_allocations - pool_before.pool_allocations) as f64 / 100.0;
        assert!(per_cycle <= 2.0, "pool blocks per cycle: {per_cycle}");
        assert_eq!(pool.pool_exhausted, 0);
    }
    let _ = finstack::wire::ipc::remove_unused_domain(&prefix);
}
