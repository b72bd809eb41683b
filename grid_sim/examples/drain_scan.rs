//! Drain runs at 3x3 (one hour of demand, then none until the horizon) over seeds 1..=N of the
//! four Priority Pass (gamma, tau) cells of tests/no_jams.rs: prints the runs that do not empty,
//! the slowest drains and the slowest drain of the others.
//!
//! `cargo run --release -p grid_sim --example drain_scan -- [paper|reference] [flow 400]
//! [seeds 30] [pp|mp|ppp] [horizon s 4200]`
use grid_sim::{simulate, ControllerKind, Rules, SimConfig};
use rayon::prelude::*;

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let rules = if a.get(1).map(|s| s.as_str()) == Some("reference") {
        Rules::Reference
    } else {
        Rules::Paper
    };
    let flow: f64 = a.get(2).and_then(|s| s.parse().ok()).unwrap_or(400.0);
    let n: u64 = a.get(3).and_then(|s| s.parse().ok()).unwrap_or(30);
    let ctl = match a.get(4).map(|s| s.as_str()) {
        Some("mp") => ControllerKind::MaxPressure,
        Some("ppp") => ControllerKind::PressurePass,
        _ => ControllerKind::PriorityPass,
    };
    let horizon: f64 = a.get(5).and_then(|s| s.parse().ok()).unwrap_or(4200.0);
    let cells = [(0.2, 0.8), (0.1, 0.8), (0.2, 0.95), (0.05, 0.95)];
    let jobs: Vec<(f64, f64, u64)> = cells
        .iter()
        .flat_map(|&(g, t)| (1..=n).map(move |s| (g, t, s)))
        .collect();
    // (gamma, tau, seed, vehicles left, last arrival after demand stopped, early exits)
    let res: Vec<(f64, f64, u64, f64, f64, f64)> = jobs
        .par_iter()
        .map(|&(g, t, s)| {
            let c = SimConfig {
                controller: ctl,
                rules,
                flow_veh_h: flow,
                gamma: g,
                tau: t,
                seed: s,
                warmup_s: 0.0,
                duration_s: horizon,
                flow_profile: Some(vec![flow, 0.0]),
                record_trips: true,
                ..SimConfig::default()
            };
            let r = simulate(&c).unwrap();
            let m = &r.metrics;
            let last = r
                .trips
                .iter()
                .filter_map(|t| t.arrive_s)
                .fold(0.0, f64::max)
                - 3600.0;
            let left = m.vehicles_in_network_at_end + m.vehicles_waiting_insertion_at_end;
            (g, t, s, left, last, m.early_exits)
        })
        .collect();
    let mut bad = 0;
    for &(g, t, s, left, _, ee) in &res {
        if left > 0.0 {
            bad += 1;
            println!(
                "gridlock: gamma {g} tau {t} seed {s}: {left} vehicles left, {ee} early exits"
            );
        }
    }
    let mut done: Vec<(f64, f64, f64, u64)> = res
        .iter()
        .filter(|r| r.3 == 0.0)
        .map(|r| (r.4, r.0, r.1, r.2))
        .collect();
    done.sort_by(|a, b| b.0.partial_cmp(&a.0).unwrap());
    println!(
        "slowest (drain s, gamma, tau, seed): {:?}",
        &done[..done.len().min(8)]
    );
    println!(
        "{:?} {:?} flow {}: {} of {} runs not empty {} s after demand stopped; slowest drain of the others {} s",
        ctl,
        rules,
        flow,
        bad,
        res.len(),
        horizon - 3600.0,
        done.first().map(|d| d.0).unwrap_or(f64::NAN)
    );
}
