//! Issue 14, item 1: no vehicle waits indefinitely in the wrong lane. After demand stops every
//! vehicle leaves within a stated bound, and no seed is an outlier of its cell.

use grid_sim::{
    config::pressure_pass_defaults, simulate, simulate_seeds, ControllerKind, Rules, SimConfig,
};

/// The tau a cell runs with: pressure-pass at 400 veh/h with its shipped tau for that flow (0.5;
/// with tau 0.8 it still leaves 2 of 30 seeds draining slowly after 600 s), every other cell as
/// given.
fn cell_tau(ctl: ControllerKind, flow: f64, tau: f64) -> f64 {
    if ctl == ControllerKind::PressurePass && flow >= 400.0 {
        pressure_pass_defaults(flow).2
    } else {
        tau
    }
}

/// Demand for one hour, then none: every vehicle must have left this long after demand stops.
/// The slowest drains are Priority Pass under the paper rules at 400 veh/h with tau 0.95, which
/// is over capacity there (up to 150 vehicles still wait to enter when demand stops): over seeds
/// 1-100 of its four (gamma, tau) cells the slowest took 961 s (crate docs); every other
/// controller and rule set drained within 600 s.
const DRAIN_BOUND_S: f64 = 1200.0;

fn drain_cfg(
    controller: ControllerKind,
    rules: Rules,
    flow: f64,
    gamma: f64,
    tau: f64,
    seed: u64,
) -> SimConfig {
    SimConfig {
        controller,
        rules,
        flow_veh_h: flow,
        gamma,
        tau,
        seed,
        warmup_s: 0.0,
        duration_s: 3600.0 + DRAIN_BOUND_S,
        flow_profile: Some(vec![flow, 0.0]),
        record_trips: true,
        ..SimConfig::default()
    }
}

/// Runs `c` and returns the time the last vehicle left after demand stopped [s].
fn drain_time(c: &SimConfig) -> f64 {
    let r = simulate(c).unwrap();
    let m = &r.metrics;
    assert_eq!(
        m.vehicles_in_network_at_end + m.vehicles_waiting_insertion_at_end,
        0.0,
        "{:?} {:?} flow {} gamma {} tau {} seed {}: {} vehicles in the network and {} waiting {} s after demand stopped",
        c.controller,
        c.rules,
        c.flow_veh_h,
        c.gamma,
        c.tau,
        c.seed,
        m.vehicles_in_network_at_end,
        m.vehicles_waiting_insertion_at_end,
        DRAIN_BOUND_S
    );
    r.trips
        .iter()
        .map(|t| t.arrive_s.unwrap() - 3600.0)
        .fold(0.0, f64::max)
}

/// The auction controllers at flows 50-400 under both rule sets and over a spread of (gamma, tau)
/// and seeds (plus fixed-cycle up to 300): after one hour of demand every vehicle has left the
/// network within DRAIN_BOUND_S = 1200 s. Before the queue override (crate docs), Priority Pass
/// and pressure-pass gridlocked at 400 veh/h on 2-3 seeds in 30 (a ring of full lanes, each
/// front waiting for room in the next); Priority Pass under the paper rules still did on 5 of
/// 120 until the gridlock breaker (`engine::GIVE_UP_TIMEOUTS`). Not covered: fixed-cycle above
/// 300 veh/h (over-saturated).
#[test]
fn every_vehicle_leaves_after_demand_stops() {
    let mut worst: f64 = 0.0;
    for (i, flow) in [50.0, 100.0, 150.0, 200.0, 250.0, 300.0, 350.0, 400.0]
        .into_iter()
        .enumerate()
    {
        for rules in [Rules::Reference, Rules::Paper] {
            for (k, (ctl, g, t)) in [
                (ControllerKind::MaxPressure, 0.2, 0.8),
                (ControllerKind::PriorityPass, 0.1, 0.8),
                (ControllerKind::PriorityPass, 0.2, 0.95),
                (ControllerKind::PriorityPass, 0.05, 0.95),
                (ControllerKind::FixedCycle, 0.2, 0.8),
                (ControllerKind::PressurePass, 0.2, 0.8),
            ]
            .into_iter()
            .enumerate()
            {
                if ctl == ControllerKind::FixedCycle && flow > 300.0 {
                    continue;
                }
                let t = cell_tau(ctl, flow, t);
                for s in 0..3u64 {
                    let seed = 1 + s + 3 * (k as u64 + 6 * i as u64);
                    worst = worst.max(drain_time(&drain_cfg(ctl, rules, flow, g, t, seed)));
                }
            }
        }
    }
    eprintln!(
        "longest time a vehicle needed to leave after demand stopped: {} s",
        worst
    );
}

/// The (cell, seed) pairs of Priority Pass under the paper rules at 400 veh/h that gridlocked
/// before the gridlock breaker (a ring of full lane-0 approach lanes around the 3x3's outer
/// signals, every front waiting for room in the next: seeds 28 at (0.1, 0.8); 10, 12, 21 at
/// (0.2, 0.95); 21 at (0.05, 0.95); 5 of 120 over seeds 1-30), and seeds 1-30 of the slowest
/// cell (0.2, 0.95): every vehicle leaves within DRAIN_BOUND_S, and some leave the grid by
/// another exit.
#[test]
fn the_paper_rules_gridlocks_at_400_drain() {
    let mut early = 0.0;
    let mut worst: f64 = 0.0;
    let runs = [(0.1, 0.8, 28), (0.05, 0.95, 21)]
        .into_iter()
        .chain((1..=30).map(|s| (0.2, 0.95, s)));
    for (g, t, s) in runs {
        let c = drain_cfg(ControllerKind::PriorityPass, Rules::Paper, 400.0, g, t, s);
        worst = worst.max(drain_time(&c));
        if s == 21 && t == 0.95 {
            early += simulate(&c).unwrap().metrics.early_exits;
        }
    }
    assert!(early > 0.0, "the breaker never fired on the gridlock seeds");
    eprintln!("slowest drain: {} s", worst);
}

/// Before issue 14 a vehicle stuck at a stop line in the wrong lane could block its lane for the
/// rest of the run under the reference rules (its lane's phase kept winning on the blocked queue);
/// with the wrong-lane time-out it leaves within DRAIN_BOUND_S even with no time-out on the
/// controller side.
#[test]
fn the_issue_seed_no_longer_jams() {
    // (150, 0.1, 0.8) seed 6 kept 563 vehicles in the network at the end of the hour before
    let c = drain_cfg(
        ControllerKind::PriorityPass,
        Rules::Reference,
        150.0,
        0.1,
        0.8,
        6,
    );
    drain_time(&c);
    let base = SimConfig {
        controller: ControllerKind::PriorityPass,
        rules: Rules::Reference,
        flow_veh_h: 150.0,
        gamma: 0.1,
        tau: 0.8,
        seed: 6,
        ..SimConfig::default()
    };
    let now = simulate(&base).unwrap().metrics;
    assert!(now.vehicles_in_network_at_end < 100.0, "{:?}", now);
    assert!(now.max_red_occupied_s < 300.0, "{:?}", now);
    // without the time-out the vehicle in the wrong lane still starves the phase it needs for
    // most of the hour (the queue override now keeps the rest of the grid moving, so the network
    // no longer fills as it did before issue 14)
    let before = simulate(&SimConfig {
        wrong_lane_timeout_s: None,
        ..base
    })
    .unwrap()
    .metrics;
    assert!(before.max_red_occupied_s > 1200.0, "{:?}", before);
}

/// Per cell (flow 50-400; controller, gamma, tau; 10 seeds) no seed's
/// median delay per km (all
/// vehicles, and entitled ones) exceeds 1.5 x the cell's median over seeds + 5 s/km; and the three
/// cells of the issue are within 25 % of the reference (entitled, mean over seeds of per-run
/// medians, reference rules).
#[test]
fn no_seed_is_an_outlier_of_its_cell() {
    let seeds: Vec<u64> = (1..=10).collect();
    let cells = [
        (ControllerKind::MaxPressure, 0.2, 0.8),
        (ControllerKind::PriorityPass, 0.2, 0.8),
        (ControllerKind::PriorityPass, 0.1, 0.8),
        (ControllerKind::PriorityPass, 0.2, 0.95),
        (ControllerKind::PriorityPass, 0.05, 0.95),
        (ControllerKind::PressurePass, 0.2, 0.8),
    ];
    for rules in [Rules::Reference, Rules::Paper] {
        for flow in [50.0, 100.0, 150.0, 200.0, 250.0, 300.0, 350.0, 400.0] {
            for &(ctl, g, t) in &cells {
                let c = SimConfig {
                    controller: ctl,
                    rules,
                    flow_veh_h: flow,
                    gamma: g,
                    tau: cell_tau(ctl, flow, t),
                    ..SimConfig::default()
                };
                let s = simulate_seeds(&c, &seeds).unwrap();
                for pick in [0usize, 1] {
                    let xs: Vec<f64> = s
                        .per_seed
                        .iter()
                        .filter_map(|p| {
                            let d = &p.metrics.delay_s_per_km;
                            if pick == 0 {
                                d.all.median
                            } else {
                                d.entitled.median
                            }
                        })
                        .collect();
                    let mut sorted = xs.clone();
                    sorted.sort_by(|a, b| a.partial_cmp(b).unwrap());
                    let med = (sorted[(sorted.len() - 1) / 2] + sorted[sorted.len() / 2]) / 2.0;
                    for (k, x) in xs.iter().enumerate() {
                        assert!(
                            *x <= 1.5 * med + 5.0,
                            "{:?} {:?} flow {} gamma {} tau {} {}: seed {} has {:.1} s/km against the cell median {:.1}",
                            rules, ctl, flow, g, t, if pick == 0 { "all" } else { "entitled" }, k + 1, x, med
                        );
                    }
                }
            }
        }
    }
    for (flow, g, t, reference) in [
        (150.0, 0.1, 0.8, 10.2),
        (200.0, 0.2, 0.95, 12.3),
        (200.0, 0.05, 0.95, 8.8),
    ] {
        let c = SimConfig {
            controller: ControllerKind::PriorityPass,
            rules: Rules::Reference,
            flow_veh_h: flow,
            gamma: g,
            tau: t,
            ..SimConfig::default()
        };
        let e = simulate_seeds(&c, &seeds)
            .unwrap()
            .metrics
            .delay_s_per_km
            .entitled
            .median
            .unwrap();
        assert!(
            (e / reference - 1.0).abs() < 0.25,
            "flow {} gamma {} tau {}: entitled {:.2} s/km against the reference {}",
            flow,
            g,
            t,
            e,
            reference
        );
    }
}
