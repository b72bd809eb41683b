//! Issue 14, item 4: the project's controller `pressure-pass` against `max-pressure` (paper
//! rules, gamma 0.2, shipped timing and tau, 10 seeds, means over seeds of per-run medians).

use grid_sim::config::pressure_pass_defaults;
use grid_sim::{simulate_seeds, ControllerKind, Rules, SimConfig};

fn medians(controller: ControllerKind, flow: f64, tau: f64) -> (f64, f64, f64) {
    let c = SimConfig {
        controller,
        flow_veh_h: flow,
        gamma: 0.2,
        tau,
        rules: Rules::Paper,
        ..SimConfig::default()
    };
    let seeds: Vec<u64> = (1..=10).collect();
    let d = simulate_seeds(&c, &seeds).unwrap().metrics.delay_s_per_km;
    (
        d.all.median.unwrap(),
        d.entitled.median.unwrap(),
        d.non_entitled.median.unwrap(),
    )
}

/// Entitled at least 40 % below max-pressure's delay, all vehicles not above it, non-entitled at
/// most 15 % above it.
#[test]
fn pressure_pass_meets_the_product_goals() {
    for flow in [100.0, 200.0, 300.0] {
        let (mp, _, _) = medians(ControllerKind::MaxPressure, flow, 0.8);
        let tau = pressure_pass_defaults(flow).2;
        let (all, ent, non) = medians(ControllerKind::PressurePass, flow, tau);
        eprintln!(
            "flow {}: max-pressure {:.2}; pressure-pass all {:.2} entitled {:.2} non-entitled {:.2}",
            flow, mp, all, ent, non
        );
        assert!(ent <= 0.6 * mp, "flow {}: entitled {} vs {}", flow, ent, mp);
        assert!(all <= mp, "flow {}: all {} vs {}", flow, all, mp);
        assert!(
            non <= 1.15 * mp,
            "flow {}: non-entitled {} vs {}",
            flow,
            non,
            mp
        );
    }
}

#[test]
fn pressure_pass_timing_defaults_per_flow() {
    let c = SimConfig {
        controller: ControllerKind::PressurePass,
        flow_veh_h: 300.0,
        ..SimConfig::default()
    };
    let t = c.timing();
    assert_eq!((t.t_min_s, t.t_auc_s), (4.0, 4.0));
    assert_eq!(pressure_pass_defaults(120.0), pressure_pass_defaults(100.0));
    // explicit timing wins
    let t = SimConfig {
        t_min_s: Some(7.0),
        ..c
    }
    .timing();
    assert_eq!(t.t_min_s, 7.0);
}
