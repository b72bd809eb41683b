//! Issue 14, item 2: under `Rules::Paper` no occupied phase waits longer than the maximum red
//! (120 s by default, yellow counted as red), for any flow 50-550, any (gamma, tau) and any seed.

use grid_sim::{simulate, ControllerKind, Rules, SimConfig};

/// Small deterministic generator for the (gamma, tau, seed) samples.
fn lcg(x: &mut u64) -> f64 {
    *x = x
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (*x >> 11) as f64 / (1u64 << 53) as f64
}

#[test]
fn paper_rules_hard_maximum_red() {
    let mut x = 14u64;
    let mut worst: f64 = 0.0;
    for flow in [
        50.0, 100.0, 150.0, 200.0, 250.0, 300.0, 350.0, 400.0, 450.0, 500.0, 550.0,
    ] {
        for k in 0..7 {
            let controller = match k {
                0 => ControllerKind::MaxPressure,
                6 => ControllerKind::PressurePass,
                _ => ControllerKind::PriorityPass,
            };
            let gamma = lcg(&mut x);
            let tau = lcg(&mut x);
            let seed = 1 + (lcg(&mut x) * 1000.0) as u64;
            let c = SimConfig {
                controller,
                flow_veh_h: flow,
                gamma,
                tau,
                seed,
                rules: Rules::Paper,
                ..SimConfig::default()
            };
            let m = simulate(&c).unwrap().metrics;
            assert!(
                m.max_red_occupied_s <= 120.0,
                "{:?} flow {} gamma {:.3} tau {:.3} seed {}: an occupied phase waited {} s",
                controller,
                flow,
                gamma,
                tau,
                seed,
                m.max_red_occupied_s
            );
            worst = worst.max(m.max_red_occupied_s);
        }
    }
    eprintln!("longest wait of an occupied phase: {} s", worst);
}

/// The guarantee holds for other maximum reds and timings too (three starving phases need
/// 3 yellows + 2 minimum greens, so max red >= 3 * 3 + 2 * t_min is always feasible).
#[test]
fn paper_rules_maximum_red_is_a_parameter() {
    for (max_red, t_min, t_auc, flow) in [
        (40.0, 5.0, 5.0, 250.0),
        (60.0, 10.0, 9.0, 400.0),
        (30.0, 3.0, 4.0, 300.0),
        (90.0, 2.0, 40.0, 450.0),
    ] {
        for seed in 1..=3 {
            let c = SimConfig {
                controller: ControllerKind::PriorityPass,
                flow_veh_h: flow,
                t_min_s: Some(t_min),
                t_auc_s: Some(t_auc),
                max_red_s: max_red,
                seed,
                rules: Rules::Paper,
                ..SimConfig::default()
            };
            let m = simulate(&c).unwrap().metrics;
            assert!(
                m.max_red_occupied_s <= max_red,
                "max red {} t_min {} flow {} seed {}: {} s",
                max_red,
                t_min,
                flow,
                seed,
                m.max_red_occupied_s
            );
        }
    }
}
