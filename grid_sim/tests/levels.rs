//! Issue 14, item 3: several priority levels in the bid, a preempting top level, per-level delay.

use grid_sim::engine::draw_demand;
use grid_sim::{build_network, simulate, ControllerKind, Entitlement, Rules, SimConfig};

fn base(rules: Rules, flow: f64, seed: u64) -> SimConfig {
    SimConfig {
        controller: ControllerKind::PriorityPass,
        rules,
        flow_veh_h: flow,
        gamma: 0.2,
        tau: 0.8,
        seed,
        record_trips: true,
        ..SimConfig::default()
    }
}

/// The Bernoulli labels of a configuration as levels 0 / 1.
fn bernoulli_levels(c: &SimConfig) -> Vec<u8> {
    let net = build_network(c);
    draw_demand(c, &net)
        .iter()
        .map(|s| (s.u_entitle < c.gamma) as u8)
        .collect()
}

#[test]
fn unit_weights_and_level_one_only_give_todays_results() {
    for rules in [Rules::Paper, Rules::Reference] {
        for (flow, seed) in [(100.0, 1), (250.0, 2), (350.0, 3)] {
            let c = base(rules, flow, seed);
            let today = simulate(&c).unwrap();
            let lv = bernoulli_levels(&c);
            for weights in [vec![1.0], vec![1.0, 7.0, 20.0]] {
                let l = simulate(&SimConfig {
                    entitlement: Entitlement::Levels(lv.clone()),
                    level_weights: weights.clone(),
                    preempt_level: Some(2),
                    ..c.clone()
                })
                .unwrap();
                assert_eq!(l, today, "{:?} flow {} weights {:?}", rules, flow, weights);
            }
            let m = &today.metrics;
            assert_eq!(m.delay_by_level_s_per_km[0], m.delay_s_per_km.non_entitled);
            assert_eq!(m.delay_by_level_s_per_km[1], m.delay_s_per_km.entitled);
            assert_eq!(m.delay_by_level_s_per_km[2].median, None);
        }
    }
}

#[test]
fn higher_weight_lowers_the_delay_of_its_level() {
    // levels 1 and 2 half-half among the entitled; level 2 weighs 4 and should be faster
    let mut d1 = 0.0;
    let mut d2 = 0.0;
    for seed in 1..=6 {
        let c = base(Rules::Paper, 250.0, seed);
        let net = build_network(&c);
        let lv: Vec<u8> = draw_demand(&c, &net)
            .iter()
            .map(|s| {
                if s.u_entitle < 0.1 {
                    2
                } else {
                    (s.u_entitle < 0.2) as u8
                }
            })
            .collect();
        let m = simulate(&SimConfig {
            entitlement: Entitlement::Levels(lv),
            level_weights: vec![1.0, 4.0],
            ..c
        })
        .unwrap()
        .metrics;
        d1 += m.delay_by_level_s_per_km[1].median.unwrap();
        d2 += m.delay_by_level_s_per_km[2].median.unwrap();
    }
    assert!(
        d2 < d1,
        "level 2 {} vs level 1 {} (sums of medians)",
        d2,
        d1
    );
}

/// One emergency vehicle (top level, preempting) per run, a level-1 vehicle picked in the middle
/// of the hour: over seeds it waits less than the average ordinary entitled vehicle, and less
/// than itself with an ordinary pass.
#[test]
fn one_emergency_vehicle_waits_less_than_an_entitled_one() {
    for rules in [Rules::Paper, Rules::Reference] {
        let (mut em, mut same_as_pass, mut entitled) = (0.0, 0.0, 0.0);
        let seeds = 1..=12u64;
        let n = seeds.clone().count() as f64;
        for seed in seeds {
            let c = base(rules, 250.0, seed);
            let net = build_network(&c);
            let spawns = draw_demand(&c, &net);
            let mut lv = bernoulli_levels(&c);
            let k = (0..spawns.len())
                .find(|&k| {
                    spawns[k].t >= 2400 && lv[k] == 1 && net.routes[spawns[k].route as usize].n >= 3
                })
                .unwrap();
            lv[k] = 3;
            let today = simulate(&c).unwrap();
            let r = simulate(&SimConfig {
                entitlement: Entitlement::Levels(lv),
                level_weights: vec![1.0, 2.0, 4.0],
                preempt_level: Some(3),
                ..c
            })
            .unwrap();
            em += r.trips[k].delay_s_per_km.unwrap();
            same_as_pass += today.trips[k].delay_s_per_km.unwrap();
            entitled += r.metrics.delay_by_level_s_per_km[1].mean.unwrap();
            assert_eq!(r.trips[k].level, 3);
            assert!(r.metrics.delay_by_level_s_per_km[3].mean.is_some());
        }
        let (em, same_as_pass, entitled) = (em / n, same_as_pass / n, entitled / n);
        eprintln!(
            "{:?}: emergency vehicle {:.2} s/km, the same vehicle with a pass {:.2}, mean entitled {:.2}",
            rules, em, same_as_pass, entitled
        );
        assert!(em < entitled, "{:?}: {} vs {}", rules, em, entitled);
        assert!(em < same_as_pass, "{:?}: {} vs {}", rules, em, same_as_pass);
    }
}

#[test]
fn level_shares_are_nested_and_one_share_is_bernoulli() {
    let c = base(Rules::Paper, 200.0, 4);
    let today = simulate(&c).unwrap();
    let one = simulate(&SimConfig {
        entitlement: Entitlement::Shares(vec![0.2]),
        gamma: 0.7, // ignored
        ..c.clone()
    })
    .unwrap();
    assert_eq!(one, today);
    let three = simulate(&SimConfig {
        entitlement: Entitlement::Shares(vec![0.15, 0.04, 0.01]),
        ..c.clone()
    })
    .unwrap();
    let net = build_network(&c);
    let spawns = draw_demand(&c, &net);
    let mut n = [0usize; 4];
    for (t, s) in three.trips.iter().zip(&spawns) {
        let want = if s.u_entitle < 0.01 {
            3
        } else if s.u_entitle < 0.05 {
            2
        } else {
            (s.u_entitle < 0.2) as u8
        };
        assert_eq!(t.level, want);
        n[t.level as usize] += 1;
    }
    let tot = spawns.len() as f64;
    assert!((n[1] as f64 / tot - 0.15).abs() < 0.03, "{:?}", n);
    assert!(n[3] > 0 && n[2] > n[3]);
    assert!(simulate(&SimConfig {
        entitlement: Entitlement::Shares(vec![0.7, 0.5]),
        ..c
    })
    .is_err());
}
