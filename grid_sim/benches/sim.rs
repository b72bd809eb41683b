//! Criterion bench: one 70-minute 3x3 run at 250 veh/h per entrance, per controller.

use criterion::{criterion_group, criterion_main, Criterion};
use grid_sim::{build_network, simulate_on, ControllerKind, SimConfig};

fn bench_3x3(c: &mut Criterion) {
    let base = SimConfig {
        flow_veh_h: 250.0,
        ..SimConfig::default()
    };
    let net = build_network(&base);
    let mut g = c.benchmark_group("3x3_70min_250vph");
    g.sample_size(20);
    for k in [
        ControllerKind::PriorityPass,
        ControllerKind::MaxPressure,
        ControllerKind::FixedCycle,
    ] {
        let cfg = SimConfig {
            controller: k,
            ..base.clone()
        };
        g.bench_function(k.name(), |b| {
            b.iter(|| simulate_on(&cfg, &net).unwrap().metrics.vehicles_completed)
        });
    }
    g.finish();
}

criterion_group!(benches, bench_3x3);
criterion_main!(benches);
