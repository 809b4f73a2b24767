//! One controller step plus one fin-model evaluation: the compute the real-time loop does
//! each cycle, without IPC. Inputs vary per iteration so nothing is constant-folded.

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use finstack::{Adrc, Config, FinModel};

fn controller_and_model(c: &mut Criterion) {
    let cfg = Config::default();
    let model = FinModel::new(&cfg.plant.params());
    let mut ctl = Adrc::new(&cfg.controller.gains(), cfg.loop_.period_s);
    let mut group = c.benchmark_group("cycle_compute");
    let mut k = 0u64;
    group.bench_function("adrc_step+fin_model_z", |b| {
        b.iter(|| {
            k = k.wrapping_add(1);
            let t = (k % 1000) as f64 * 0.01;
            let y = model.z_mm(black_box(0.5 + 0.001 * (k % 7) as f64), t);
            black_box(ctl.step(black_box(y), black_box(40.0)))
        })
    });
    let mut zoh = Adrc::new(
        &finstack::AdrcGains { discretization: finstack::Discretization::Zoh, ..cfg.controller.gains() },
        cfg.loop_.period_s,
    );
    group.bench_function("adrc_step_zoh", |b| b.iter(|| black_box(zoh.step(black_box(10.0), black_box(40.0)))));
    group.finish();
}

criterion_group!(benches, controller_and_model);
criterion_main!(benches);
