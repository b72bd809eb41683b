//! Criterion bench of the optimizers on the reference sample table (flows 100 and 250) and the
//! reference population. `market_sim bench` times the full 3 x 11 x 132 optimization.

use criterion::{criterion_group, criterion_main, Criterion};
use market_sim::{decide, paper, DelayTable, Policy, Population, Scenario};

fn bench(c: &mut Criterion) {
    let t = DelayTable::sample();
    let pop = Population::sample(10_000, 42, Scenario::S1);
    c.bench_function(
        "paper_optimize flow 250 (132 cells, smoothing, argmax)",
        |b| b.iter(|| paper::paper_optimize(&t, &pop, 250.0).unwrap()),
    );
    let pol = Policy::for_scenario(Scenario::S1);
    c.bench_function("decide flow 250 (132 cells)", |b| {
        b.iter(|| decide(&t, &pop, 250.0, 3000.0, &pol).unwrap())
    });
    c.bench_function("decide flow 175 interpolated (132 cells)", |b| {
        b.iter(|| decide(&t, &pop, 175.0, 2100.0, &pol).unwrap())
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
