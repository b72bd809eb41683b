//! Determinism, common random numbers, entitlement modes, validation findings.

use grid_sim::engine::draw_demand;
use grid_sim::{simulate, simulate_seeds, ControllerKind, Entitlement, Rules, SimConfig};

fn cfg(controller: ControllerKind, flow: f64, rules: Rules) -> SimConfig {
    SimConfig {
        controller,
        flow_veh_h: flow,
        rules,
        ..SimConfig::default()
    }
}

#[test]
fn same_seed_same_result() {
    let c = SimConfig {
        record_trips: true,
        ..cfg(ControllerKind::PriorityPass, 250.0, Rules::Reference)
    };
    let a = simulate(&c).unwrap();
    let b = simulate(&c).unwrap();
    assert_eq!(a, b);
    let c2 = SimConfig {
        seed: 2,
        ..c.clone()
    };
    assert_ne!(simulate(&c2).unwrap().metrics, a.metrics);
}

#[test]
fn seeds_independent_of_thread_count() {
    let c = cfg(ControllerKind::MaxPressure, 200.0, Rules::Paper);
    let seeds = [1, 2, 3, 4];
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap()
        .install(|| simulate_seeds(&c, &seeds).unwrap());
    let many = rayon::ThreadPoolBuilder::new()
        .num_threads(3)
        .build()
        .unwrap()
        .install(|| simulate_seeds(&c, &seeds).unwrap());
    assert_eq!(one, many);
}

#[test]
fn common_random_numbers_across_controllers_and_gamma() {
    let base = SimConfig::default();
    let net = grid_sim::build_network(&base);
    let d0 = draw_demand(&base, &net);
    for (k, g, tau) in [
        (ControllerKind::MaxPressure, 0.0, 0.0),
        (ControllerKind::FixedCycle, 0.5, 0.3),
        (ControllerKind::PriorityPass, 1.0, 1.0),
    ] {
        let c = SimConfig {
            controller: k,
            gamma: g,
            tau,
            rules: Rules::Reference,
            ..base.clone()
        };
        assert_eq!(draw_demand(&c, &net), d0);
    }
    // the trips (spawn time, entrance, route) of a full run agree too, and labels nest in gamma
    let run = |g: f64, k: ControllerKind| {
        simulate(&SimConfig {
            gamma: g,
            controller: k,
            record_trips: true,
            ..base.clone()
        })
        .unwrap()
        .trips
    };
    let a = run(0.1, ControllerKind::PriorityPass);
    let b = run(0.3, ControllerKind::MaxPressure);
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(
            (x.depart_s, x.entrance, x.route),
            (y.depart_s, y.entrance, y.route)
        );
        assert!(!x.entitled || y.entitled, "labels must be nested in gamma");
    }
    let share = b.iter().filter(|t| t.entitled).count() as f64 / b.len() as f64;
    assert!((share - 0.3).abs() < 0.03, "entitled share {}", share);
}

#[test]
fn demand_is_bernoulli_per_entrance_second() {
    let c = SimConfig {
        flow_veh_h: 250.0,
        ..SimConfig::default()
    };
    let net = grid_sim::build_network(&c);
    let d = draw_demand(&c, &net);
    let expected = 12.0 * 250.0 / 3600.0 * 4200.0;
    assert!(
        ((d.len() as f64) - expected).abs() < 4.0 * expected.sqrt(),
        "{} spawns vs {}",
        d.len(),
        expected
    );
    let mut seen = std::collections::HashSet::new();
    for s in &d {
        assert!(
            seen.insert((s.t, s.entrance)),
            "two spawns at one entrance in one second"
        );
        assert!(net.routes_of[s.entrance as usize].contains(&s.route));
    }
}

#[test]
fn entitlement_exact_and_count() {
    let base = SimConfig {
        record_trips: true,
        ..SimConfig::default()
    };
    let n = simulate(&base).unwrap().trips.len();
    let mut v = vec![false; n];
    for i in (0..n).step_by(7) {
        v[i] = true;
    }
    let r = simulate(&SimConfig {
        entitlement: Entitlement::Exact(v.clone()),
        ..base.clone()
    })
    .unwrap();
    for t in &r.trips {
        assert_eq!(t.entitled, v[t.vehicle as usize]);
    }
    let r = simulate(&SimConfig {
        entitlement: Entitlement::Count(100),
        ..base.clone()
    })
    .unwrap();
    assert_eq!(r.trips.iter().filter(|t| t.entitled).count(), 100);
    assert!(r
        .trips
        .iter()
        .filter(|t| t.entitled)
        .all(|t| t.depart_s >= base.warmup_s));
}

#[test]
fn flow_profile_changes_demand_per_hour() {
    let c = SimConfig {
        flow_profile: Some(vec![100.0, 300.0]),
        warmup_s: 0.0,
        duration_s: 7200.0,
        ..SimConfig::default()
    };
    let net = grid_sim::build_network(&c);
    let d = draw_demand(&c, &net);
    let h0 = d.iter().filter(|s| s.t < 3600).count() as f64;
    let h1 = d.iter().filter(|s| s.t >= 3600).count() as f64;
    assert!(
        (h0 - 1200.0).abs() < 150.0 && (h1 - 3600.0).abs() < 250.0,
        "{} {}",
        h0,
        h1
    );
    let r = simulate(&c).unwrap();
    assert!(r.metrics.vehicles_completed > 3000.0);
}

#[test]
fn paper_rules_bound_the_red_of_occupied_phases() {
    let c = cfg(ControllerKind::MaxPressure, 250.0, Rules::Paper);
    let m = simulate(&c).unwrap().metrics;
    assert!(
        m.max_red_occupied_s <= 120.0,
        "max occupied red {}",
        m.max_red_occupied_s
    );
    let r = simulate(&SimConfig {
        rules: Rules::Reference,
        ..c
    })
    .unwrap()
    .metrics;
    assert!(
        r.max_red_occupied_s > 150.0,
        "reference rules should show long reds, got {}",
        r.max_red_occupied_s
    );
}

/// Mean over seeds of per-run medians for (all, entitled, non-entitled).
fn medians(c: &SimConfig, seeds: &[u64]) -> (f64, f64, f64, f64) {
    let s = simulate_seeds(c, seeds).unwrap();
    let d = s.metrics.delay_s_per_km;
    (
        d.all.median.unwrap(),
        d.entitled.median.unwrap(),
        d.non_entitled.median.unwrap(),
        d.all.mean.unwrap(),
    )
}

fn findings(flow: f64, rules: Rules) {
    let seeds = [1, 2, 3, 4];
    let (fc_all, _, _, fc_mean) = medians(&cfg(ControllerKind::FixedCycle, flow, rules), &seeds);
    let (mp_all, _, _, mp_mean) = medians(&cfg(ControllerKind::MaxPressure, flow, rules), &seeds);
    let pp = SimConfig {
        gamma: 0.2,
        tau: 0.8,
        ..cfg(ControllerKind::PriorityPass, flow, rules)
    };
    let (_, pp_ent, pp_non, _) = medians(&pp, &seeds);
    assert!(
        pp_ent <= 0.75 * mp_all,
        "flow {}: PP entitled {} vs MP {}",
        flow,
        pp_ent,
        mp_all
    );
    assert!(
        pp_non > mp_all,
        "flow {}: PP non-entitled {} vs MP {}",
        flow,
        pp_non,
        mp_all
    );
    assert!(
        mp_all < fc_all && mp_mean < fc_mean,
        "flow {}: MP {} / {} vs FC {} / {}",
        flow,
        mp_all,
        mp_mean,
        fc_all,
        fc_mean
    );
}

#[test]
fn research_findings_flow_100_reference_rules() {
    findings(100.0, Rules::Reference);
}

#[test]
fn research_findings_flow_250_reference_rules() {
    findings(250.0, Rules::Reference);
}

#[test]
fn research_findings_hold_under_paper_rules() {
    findings(100.0, Rules::Paper);
    findings(250.0, Rules::Paper);
}

/// Reference values (spec section 11.1, 10-seed statistics) at flows 100 and 250 under the
/// reference rules: our 10-seed means of per-run statistics stay within 15 %.
#[test]
fn within_15_percent_of_reference_delays() {
    let seeds: Vec<u64> = (1..=10).collect();
    // (controller, flow, all mean, all median, ent median, non-ent median)
    let cases = [
        (ControllerKind::FixedCycle, 100.0, 55.09, 54.89, None, None),
        (ControllerKind::MaxPressure, 100.0, 17.97, 14.96, None, None),
        (
            ControllerKind::PriorityPass,
            100.0,
            19.03,
            15.20,
            Some(8.77),
            Some(17.55),
        ),
        (ControllerKind::FixedCycle, 250.0, 82.15, 79.53, None, None),
        (ControllerKind::MaxPressure, 250.0, 48.45, 41.11, None, None),
        (
            ControllerKind::PriorityPass,
            250.0,
            54.84,
            44.94,
            Some(21.80),
            Some(53.07),
        ),
    ];
    let close = |ours: f64, r: f64, what: &str| {
        assert!(
            (ours / r - 1.0).abs() <= 0.15,
            "{}: ours {:.2} vs reference {:.2}",
            what,
            ours,
            r
        )
    };
    for (k, f, am, amed, em, nm) in cases {
        let c = cfg(k, f, Rules::Reference);
        let s = simulate_seeds(&c, &seeds).unwrap();
        let d = s.metrics.delay_s_per_km;
        let tag = format!("{:?} {}", k, f);
        close(d.all.mean.unwrap(), am, &format!("{} all mean", tag));
        close(d.all.median.unwrap(), amed, &format!("{} all median", tag));
        if let Some(e) = em {
            close(
                d.entitled.median.unwrap(),
                e,
                &format!("{} entitled median", tag),
            );
        }
        if let Some(n) = nm {
            close(
                d.non_entitled.median.unwrap(),
                n,
                &format!("{} non-entitled median", tag),
            );
        }
    }
}

#[test]
fn od_weights_select_exits() {
    let mut w = vec![vec![0.0; 12]; 12];
    for (i, row) in w.iter_mut().enumerate() {
        row[(i + 6) % 12] = 1.0;
        row[(i + 3) % 12] = 3.0;
    }
    let c = SimConfig {
        od_weights: Some(w),
        ..SimConfig::default()
    };
    let net = grid_sim::build_network(&c);
    let d = draw_demand(&c, &net);
    let mut n3 = 0;
    for s in &d {
        let x = net.routes[s.route as usize].exit as usize;
        let e = s.entrance as usize;
        assert!(x == (e + 6) % 12 || x == (e + 3) % 12);
        n3 += (x == (e + 3) % 12) as usize;
    }
    let share = n3 as f64 / d.len() as f64;
    assert!((share - 0.75).abs() < 0.03, "{}", share);
    assert!(SimConfig {
        od_weights: Some(vec![vec![1.0; 3]; 12]),
        ..SimConfig::default()
    }
    .validate()
    .is_err());
}

#[test]
fn forecast_orders_the_groups() {
    let f = grid_sim::forecast(3, 3, 250.0, 0.2, 0.8, &[1, 2, 3]).unwrap();
    assert!(f.entitled_s_per_km < f.without_pass_s_per_km, "{:?}", f);
    assert!(f.without_pass_s_per_km < f.non_entitled_s_per_km, "{:?}", f);
    assert!(grid_sim::forecast(3, 3, 250.0, 1.5, 0.8, &[1]).is_err());
}
