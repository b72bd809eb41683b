//! The day mode (issue 17 item 1): trips inside the grid, the on-road curve's shape, and results
//! that do not depend on the number of threads.

use grid_sim::day::{simulate_day, DayConfig, DayResult};
use grid_sim::SimConfig;

fn day(rows: usize, cols: usize, hours: f64, scale: f64, threads: usize) -> DayResult {
    let cfg = SimConfig {
        rows,
        cols,
        seed: 3,
        ..SimConfig::default()
    };
    let dc = DayConfig {
        hours,
        demand_scale: scale,
        ..DayConfig::default()
    };
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
        .install(|| simulate_day(&cfg, &dc).unwrap())
}

#[test]
fn day_results_do_not_depend_on_threads() {
    // 16x16, the first 2 hours
    let runs: Vec<String> = [1, 2, 3]
        .iter()
        .map(|&n| {
            let r = day(16, 16, 2.0, 1.0, n);
            assert!(r.metrics.vehicles_spawned > 1000.0);
            serde_json::to_string(&(&r.metrics, &r.on_road_300s)).unwrap()
        })
        .collect();
    assert_eq!(runs[0], runs[1], "1 vs 2 threads");
    assert_eq!(runs[0], runs[2], "1 vs 3 threads");
}

#[test]
fn trips_start_and_end_inside_and_follow_the_daily_profile() {
    let r = day(6, 6, 10.0, 1.0, 2);
    let m = &r.metrics;
    assert!(m.spawned_inside > 0.5 * m.vehicles_spawned, "{:?}", m);
    assert!(m.spawned_at_boundary > 0.0, "{:?}", m);
    assert!(m.destined_inside > 0.3 * m.vehicles_spawned, "{:?}", m);
    assert!(m.completed_inside_to_inside > 0.0, "{:?}", m);
    let mean = |a: i64, b: i64| {
        let p: Vec<f64> = r
            .on_road_300s
            .iter()
            .filter(|p| p.t_s >= a * 3600 && p.t_s < b * 3600)
            .map(|p| p.vehicles as f64)
            .collect();
        p.iter().sum::<f64>() / p.len() as f64
    };
    let (night, morning_peak) = (mean(1, 5), mean(8, 10));
    assert!(
        morning_peak > 2.5 * night,
        "on road 08-10 h {} vs 01-05 h {}",
        morning_peak,
        night
    );
    // every 300 s from 0 to 10 h
    assert_eq!(r.on_road_300s.len(), 121);
    assert!(r.on_road_300s.iter().all(|p| p.t_s % 300 == 0));
}
