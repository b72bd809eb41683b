//! Hand-computed cases for every formula, and property tests.

use market_sim::day::{self, hourly_flows};
use market_sim::market::{evaluate, settle};
use market_sim::paper::{argmax_first, paper_day, paper_users, smooth_paper, PaperOptimum};
use market_sim::population::draw_urgency;
use market_sim::*;
use proptest::prelude::*;

fn person(distance_m: f64, vot: f64) -> Person {
    Person {
        salary_usd_h: vot,
        urgency: 1,
        vot_usd_h: vot,
        route: 0,
        distance_m,
    }
}

fn cell(gamma: f64, d_pp: f64, d_npp: f64, d_0: f64) -> DelayCell {
    DelayCell {
        flow_veh_h: 100.0,
        gamma,
        tau: 0.5,
        d_pp_s_per_km: d_pp,
        d_npp_s_per_km: d_npp,
        d_all_s_per_km: d_npp,
        d_benchmark_s_per_km: d_0,
        passages_per_h: 1000.0,
        completed_per_h: 300.0,
        interpolated: false,
    }
}

#[test]
fn wtp_hand_computed() {
    // 0.8 km x (50 - 20) s/km x 100 $/h / 3600 s/h = 0.6667 $
    let w = wtp_usd(&person(800.0, 100.0), 50.0, 20.0);
    assert!((w - 0.8 * 30.0 * 100.0 / 3600.0).abs() < 1e-15);
    assert!((w - 2.0 / 3.0).abs() < 1e-12);
    // no gain -> 0; pass worse than no pass -> negative
    assert_eq!(wtp_usd(&person(800.0, 100.0), 20.0, 20.0), 0.0);
    assert!(wtp_usd(&person(800.0, 100.0), 10.0, 20.0) < 0.0);
}

#[test]
fn clearing_price_hand_computed() {
    let w = [3.0, 1.0, 5.0, 2.0, 4.0];
    // rank floor(0.2 x 5) = 1 -> second highest = 4; buyers: WTP > 4 -> 1
    assert_eq!(clearing_price(&w, 0.2).unwrap(), 4.0);
    assert_eq!(buyers(&w, 4.0), 1);
    // floor(0.5 x 5) = 2 -> 3
    assert_eq!(clearing_price(&w, 0.5).unwrap(), 3.0);
    // gamma = 0 -> highest WTP, nobody buys
    assert_eq!(clearing_price(&w, 0.0).unwrap(), 5.0);
    assert_eq!(buyers(&w, 5.0), 0);
    // truncation of the f64 product: 0.2 x 8028 = 1605.6 -> 1605
    assert_eq!(market::clearing_rank(8028, 0.2), 1605);
    // ties: fewer buyers than floor(gamma N)
    assert_eq!(clearing_price(&[2.0, 2.0, 1.0, 1.0], 0.25).unwrap(), 2.0);
    assert_eq!(buyers(&[2.0, 2.0, 1.0, 1.0], 2.0), 0);
}

#[test]
fn clearing_price_bad_input() {
    assert!(matches!(
        clearing_price(&[1.0], 1.0),
        Err(MarketError::InvalidParameter(_))
    ));
    assert!(matches!(
        clearing_price(&[1.0], 1.5),
        Err(MarketError::InvalidParameter(_))
    ));
    assert!(matches!(
        clearing_price(&[1.0], -0.1),
        Err(MarketError::InvalidParameter(_))
    ));
    assert!(matches!(
        clearing_price(&[1.0], f64::NAN),
        Err(MarketError::InvalidParameter(_))
    ));
    assert_eq!(clearing_price(&[], 0.2), Err(MarketError::EmptyPopulation));
}

#[test]
fn demand_curve_hand_computed() {
    let c = demand_curve(&[1.0, 2.0, 3.0, 4.0], &[0.0, 2.0, 3.5, 4.0]);
    assert_eq!(c, vec![(0.0, 1.0), (2.0, 0.5), (3.5, 0.25), (4.0, 0.0)]);
}

fn two_person_pop() -> Population {
    // A: 1 km, VOT 3600 $/h (1 $/s); B: 1 km, VOT 1800 $/h (0.5 $/s)
    Population {
        persons: vec![person(1000.0, 3600.0), person(1000.0, 1800.0)],
        scenario: Scenario::S1,
        n_drawn: 2,
    }
}

#[test]
fn welfare_three_variants_hand_computed() {
    // d_0 = 10, d_PP = 4, d_NPP = 12 s/km, gamma = 0.5 (N = 2, rank 1)
    // WTP_A = 8 $, WTP_B = 4 $ -> p* = 4, A buys.
    // t_A = -(4 - 10) x 1 = 6 $, t_B = -(12 - 10) x 0.5 = -1 $
    let o = evaluate(&two_person_pop(), &cell(0.5, 4.0, 12.0, 10.0), 0.25).unwrap();
    assert_eq!(o.price_usd, 4.0);
    assert_eq!(o.n_buyers, 1);
    assert!((o.c_r_free_usd_per_trip - 2.5).abs() < 1e-12); // (6 - 1) / 2
    assert!((o.c_r_market_usd_per_trip - 0.5).abs() < 1e-12); // (6 - 4 - 1) / 2
                                                              // reference variant 3: R = 0.5 x 4 / 0.5 = 4 -> (2 + 3) / 2
    assert!((o.c_r_paper_usd_per_trip - 2.5).abs() < 1e-12);
    // consistent variant 3 with a 25 % city share: city 1 $, rebate 3 $ -> (2 + 2) / 2
    assert!((o.rebate_usd_per_non_buyer - 3.0).abs() < 1e-12);
    assert!((o.c_r_usd_per_trip - 2.0).abs() < 1e-12);
    assert!((o.city_usd_per_trip - 0.5).abs() < 1e-12);
    assert!((o.min_buyer_surplus_usd - 2.0).abs() < 1e-12); // 6 - 4
}

#[test]
fn cents_helpers() {
    assert_eq!(usd_to_cents_floor(0.29), 29);
    assert_eq!(usd_to_cents_floor(0.718733), 71);
    assert_eq!(usd_to_cents_floor(1.999), 199);
    assert_eq!(usd_to_cents_floor(0.0), 0);
    assert_eq!(usd_to_cents_floor(-0.005), -1);
    assert_eq!(usd_to_cents_floor(f64::NAN), 0);
}

#[test]
fn settlement_hand_computed() {
    let s = settle(0.718733, 3000, 0.2, 0.0).unwrap();
    assert_eq!(
        (
            s.passes_sold,
            s.non_entitled_trips,
            s.price_cents,
            s.revenue_cents
        ),
        (600, 2400, 71, 42600)
    );
    assert_eq!(
        (
            s.rebate_cents_per_non_entitled_trip,
            s.rebates_total_cents,
            s.city_cents,
            s.rounding_remainder_cents
        ),
        (17, 40800, 1800, 1800)
    );
    let s = settle(0.71, 3000, 0.2, 0.1).unwrap();
    // target 4260, pool 38340 / 2400 = 15.975 -> 15 each = 36000, city 6600
    assert_eq!(
        (
            s.rebate_cents_per_non_entitled_trip,
            s.rebates_total_cents,
            s.city_cents
        ),
        (15, 36000, 6600)
    );
    // no trips left to rebate: the city keeps everything
    let s = settle(1.0, 0, 0.5, 0.0).unwrap();
    assert_eq!((s.passes_sold, s.revenue_cents, s.city_cents), (0, 0, 0));
    assert!(settle(1.0, 10, 1.0, 0.0).is_err());
    assert!(settle(1.0, 10, 0.2, 1.5).is_err());
}

#[test]
fn paper_smoother_keeps_constants_and_argmax_rules() {
    let mut m = vec![2.5; 11 * 12];
    smooth_paper(&mut m, 11, 12);
    assert!(m.iter().all(|&v| (v - 2.5).abs() < 1e-12));
    // first maximum, first NaN
    assert_eq!(argmax_first(&[1.0, 3.0, 3.0, 2.0]), 1);
    assert_eq!(argmax_first(&[1.0, 3.0, f64::NAN, f64::NAN]), 2);
    // hand-computed 2 x 2 (interior pass touches (0,0) only, with wrap):
    // m = [[1, 2], [3, 4]]
    // 1. (0,0) <- (m[1][0] + m[0][1] + m[0][0] + m[1][0] + m[0][1]) / 5 = (3 + 2 + 1 + 3 + 2) / 5 = 2.2
    // 2. row 0, y=0: (m[0][1] + m[0][0] + m[1][0] + m[0][1]) / 4 = (2 + 2.2 + 3 + 2) / 4 = 2.3
    // 3. col 0, x=0: (m[1][0] + m[0][0] + m[1][0] + m[0][1]) / 4 = (3 + 2.3 + 3 + 2) / 4 = 2.575
    // 4. corner: (2.575 + 3 + 2) / 3 = 2.525
    // 5. last row, y=0: (m[1][1] + m[1][0] + m[0][0] + m[1][1]) / 4 = (4 + 3 + 2.525 + 4) / 4 = 3.38125
    // 6. last col, x=0: (m[1][1] + m[0][1] + m[1][1] + m[0][0]) / 4 = (4 + 2 + 4 + 2.525) / 4 = 3.13125
    // 7. corner: (4 + 3.13125 + 3.38125) / 3 = 3.504166...
    let mut m = vec![1.0, 2.0, 3.0, 4.0];
    smooth_paper(&mut m, 2, 2);
    let e = [2.525, 3.13125, 3.38125, (4.0 + 3.13125 + 3.38125) / 3.0];
    for (a, b) in m.iter().zip(e) {
        assert!((a - b).abs() < 1e-12, "{m:?}");
    }
}

#[test]
fn delay_table_interpolates_in_flow() {
    let t = DelayTable::sample();
    assert_eq!(t.flows(), vec![100.0, 250.0]);
    assert_eq!(t.gammas().len(), 12);
    assert_eq!(t.taus().len(), 11);
    let a = t.cell(100.0, 0.2, 0.5).unwrap();
    let b = t.cell(250.0, 0.2, 0.5).unwrap();
    let m = t.cell(175.0, 0.2, 0.5).unwrap();
    assert!(m.interpolated && !a.interpolated);
    assert!((m.d_pp_s_per_km - (a.d_pp_s_per_km + b.d_pp_s_per_km) / 2.0).abs() < 1e-9);
    assert!((m.d_benchmark_s_per_km - (14.958999 + 41.109102) / 2.0).abs() < 1e-9);
    let q = t.cell(137.5, 0.2, 0.5).unwrap();
    assert!((q.d_npp_s_per_km - (0.75 * a.d_npp_s_per_km + 0.25 * b.d_npp_s_per_km)).abs() < 1e-9);
    assert_eq!(b.d_benchmark_s_per_km, 41.109102);
    assert!(t.cell(99.0, 0.2, 0.5).is_none());
    assert!(t.cell(251.0, 0.2, 0.5).is_none());
    assert!(t.cell(100.0, 0.25, 0.5).is_none());
    assert_eq!(t.nearest_flow(175.0), 100.0); // tie -> lower
    assert_eq!(t.nearest_flow(176.0), 250.0);
}

fn err_of(csv: &str) -> String {
    DelayTable::from_csv_reader(csv.as_bytes(), "bad.csv")
        .unwrap_err()
        .to_string()
}

#[test]
fn delay_table_errors_name_file_line_column() {
    let h = "flow_veh_h,gamma,tau,pp_median_delay_s_per_km,npp_median_delay_s_per_km,all_median_delay_s_per_km,passages_per_h,completed_per_h\n";
    let ok0 = "100,0,0,15,15,15,3879,1029\n";
    let e = err_of(&format!("{h}{ok0}100,0.2,0.5,abc,20,19,3900,1000\n"));
    assert!(e.starts_with("bad.csv:3:4:"), "{e}");
    assert!(e.contains("pp_median_delay_s_per_km"), "{e}");
    let e = err_of(&format!("{h}{ok0}100,0.2,0.5,10,20\n"));
    assert!(e.starts_with("bad.csv:3:"), "{e}");
    let e = err_of(&format!("{h}{ok0}100,1.2,0.5,10,20,19,3900,1000\n"));
    assert!(e.starts_with("bad.csv:3:2:"), "{e}");
    let e = err_of("flow_veh_h,gamma\n100,0\n");
    assert!(
        e.starts_with("bad.csv:1:") && e.contains("missing column `tau`"),
        "{e}"
    );
    let e = err_of(&format!("{h}100,0.2,0.5,10,20,19,3900,1000\n"));
    assert!(e.contains("no benchmark row"), "{e}");
    let e = err_of(&format!("{h}{ok0}{ok0}"));
    assert!(
        e.starts_with("bad.csv:3:") && e.contains("duplicate"),
        "{e}"
    );
    // empty cells are missing values, not errors
    let t =
        DelayTable::from_csv_reader(format!("{h}{ok0}100,0.2,0.5,,,,,\n").as_bytes(), "x").unwrap();
    assert!(t.cell(100.0, 0.2, 0.5).is_none());
    assert!(t.cell_raw(100.0, 0.2, 0.5).unwrap().d_pp_s_per_km.is_nan());
}

#[test]
fn population_csv_errors() {
    let h = "salary_usd_h,route,distance_m,urgency_s1,urgency_s2,urgency_s3\n";
    let e = Population::from_csv_reader(
        format!("{h}20,0_1,600,1,1,x\n").as_bytes(),
        "p.csv",
        Scenario::S3,
    )
    .unwrap_err()
    .to_string();
    assert!(e.starts_with("p.csv:2:6:"), "{e}");
    let e = Population::from_csv_reader(
        format!("{h}20,9_99,600,1,1,1\n").as_bytes(),
        "p.csv",
        Scenario::S1,
    )
    .unwrap_err()
    .to_string();
    assert!(e.starts_with("p.csv:2:2:"), "{e}");
    let e = Population::from_csv_reader(
        format!("{h}20,0_1,600,11,1,1\n").as_bytes(),
        "p.csv",
        Scenario::S1,
    )
    .unwrap_err()
    .to_string();
    assert!(e.starts_with("p.csv:2:4:"), "{e}");
    // everyone at or below 15 $/h: empty population
    let e = Population::from_csv_reader(
        format!("{h}15,0_1,600,1,1,1\n10,0_1,600,1,1,1\n").as_bytes(),
        "p.csv",
        Scenario::S1,
    )
    .unwrap_err();
    assert_eq!(e, MarketError::EmptyPopulation);
    let p = Population::from_csv_reader(
        format!("{h}15.01,0_1,600,1,2,3\n").as_bytes(),
        "p.csv",
        Scenario::S3,
    )
    .unwrap();
    assert_eq!(
        (
            p.persons[0].urgency,
            p.persons[0].vot_usd_h,
            p.persons[0].route
        ),
        (3, 3.0 * 15.01, 1)
    );
}

#[test]
fn sampler_is_deterministic_and_matches_the_laws() {
    // the research's wage law (the default is now NYC wages, checked in tests/wages.rs)
    let reference = market_sim::Wages::Reference;
    let a = Population::sample_wages(20_000, 7, Scenario::S2, reference);
    let b = Population::sample_wages(20_000, 7, Scenario::S2, reference);
    assert_eq!(a, b);
    let c = Population::sample_wages(20_000, 7, Scenario::S3, reference);
    // salary and route shared across scenarios, urgency independent
    assert_eq!(a.len(), c.len());
    assert!(a
        .persons
        .iter()
        .zip(&c.persons)
        .all(|(x, y)| x.salary_usd_h == y.salary_usd_h && x.route == y.route));
    assert!(a
        .persons
        .iter()
        .zip(&c.persons)
        .any(|(x, y)| x.urgency != y.urgency));
    // kept share: 80.65 % of the mass is above 15 $/h
    let kept = a.len() as f64 / 20_000.0;
    assert!((kept - 0.8065).abs() < 0.01, "{kept}");
    assert!(a
        .persons
        .iter()
        .all(|p| p.salary_usd_h > 15.0 && (1..=10).contains(&p.urgency)));
    assert!(a
        .persons
        .iter()
        .all(|p| p.vot_usd_h == p.urgency as f64 * p.salary_usd_h));
    let routes = data::routes();
    assert!(a
        .persons
        .iter()
        .all(|p| p.distance_m == routes[p.route as usize].distance_m));
    // salary spread stays inside the bins and keeps the filter
    let s = Population::sample_with(
        &SampleOptions {
            n_drawn: 5000,
            seed: 1,
            salary_spread: true,
            wages: reference,
            ..Default::default()
        },
        Scenario::S1,
    );
    assert!(s.persons.iter().all(|p| p.salary_usd_h > 15.0));
    assert!(s.persons.iter().any(|p| data::salary_bins()
        .iter()
        .all(|b| b.hour_salary_usd != p.salary_usd_h)));
}

#[test]
fn urgency_law_matches_the_reference_file() {
    let t = data::URGENCY_CSV
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(str::to_string).collect::<Vec<_>>())
        .collect::<Vec<_>>();
    assert_eq!(t.len(), 30);
    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(3);
    for s in Scenario::ALL {
        let p = s.p();
        let norm = 1.0 - (1.0f64 - p).powi(10);
        let mut counts = [0usize; 11];
        let n = 200_000;
        for _ in 0..n {
            counts[draw_urgency(&mut rng, p) as usize] += 1;
        }
        for row in t.iter().filter(|r| r[0] == s.number().to_string()) {
            let l: i32 = row[2].parse().unwrap();
            let prob: f64 = row[4].parse().unwrap();
            assert!((prob - p * (1.0 - p).powi(l - 1) / norm).abs() < 1e-12);
            let emp = counts[l as usize] as f64 / n as f64;
            assert!(
                (emp - prob).abs() < 4.0 * (prob * (1.0 - prob) / n as f64).sqrt() + 1e-4,
                "s{} l{l}: {emp} vs {prob}",
                s.number()
            );
        }
    }
}

#[test]
fn demand_profile_and_flows() {
    let idx = day::demand_profile();
    assert_eq!(idx[0], 400.0);
    assert_eq!(idx[17], 1500.0);
    let f = hourly_flows(&idx, 300.0);
    let expected300 = [
        80., 84., 88., 86., 92., 106., 130., 184., 280., 250., 240., 224., 220., 200., 210., 240.,
        290., 300., 280., 264., 250., 220., 120., 100.,
    ];
    for h in 0..24 {
        assert!((f[h] - expected300[h]).abs() < 1e-9);
    }
    let f = hourly_flows(&idx, 350.0);
    assert!((f[8] - 326.6666666).abs() < 1e-6 && (f[23] - 116.6666666).abs() < 1e-6);
}

#[test]
fn paper_headline_aggregation_with_reference_gammas() {
    // gamma* per grid flow from the spec's optimum table (scenario 1); prices set to 1 $ so that
    // revenue = sum of gamma_h n_h.
    let gam = [
        (100.0, 0.4),
        (150.0, 0.3),
        (200.0, 0.3),
        (250.0, 0.2),
        (300.0, 0.1),
        (350.0, 0.1),
    ];
    let optima: Vec<PaperOptimum> = gam
        .iter()
        .map(|&(f, g)| PaperOptimum {
            scenario: 1,
            flow_veh_h: f,
            tau: 0.5,
            gamma: g,
            price_usd: 1.0,
            c_r_usd_per_trip: 0.0,
            c_r_system_paper_usd_per_h: 0.0,
            raw_price_usd: 1.0,
            raw_c_r_usd_per_trip: 0.0,
            raw_c_r_system_paper_usd_per_h: 0.0,
        })
        .collect();
    let rec = data::parse_vehicles_on_road(data::VEHICLES_ON_ROAD_CSV.as_bytes(), "v").unwrap();
    let users = paper_users(&rec).unwrap();
    let (hours, head) = paper_day(&optima, &day::demand_profile(), 350.0, &users).unwrap();
    let count = |f: f64| hours.iter().filter(|h| h.grid_flow_veh_h == f).count();
    assert_eq!(
        [
            count(100.0),
            count(150.0),
            count(200.0),
            count(250.0),
            count(300.0),
            count(350.0)
        ],
        [7, 2, 1, 5, 5, 4]
    );
    assert_eq!((head.gamma * 1e4).round() / 1e4, 0.2333);
    assert_eq!((head.prioritized_users * 10.0).round() / 10.0, 42_586.8);
    assert_eq!(head.users, 5_958_060.0);
    assert!((head.revenue_usd_per_day - 24.0 * head.prioritized_users).abs() < 1e-6);
}

#[test]
fn decide_sells_nothing_when_prioritisation_does_not_pay() {
    let pop = Population::sample(2000, 1, Scenario::S1);
    let h = "flow_veh_h,gamma,tau,pp_median_delay_s_per_km,npp_median_delay_s_per_km,all_median_delay_s_per_km,passages_per_h,completed_per_h\n";
    // everyone is worse off than the benchmark with Priority Pass
    let csv =
        format!("{h}100,0,0,10,10,10,1,1\n100,0.2,0.5,12,20,18,1,1\n100,0.4,0.5,12,20,18,1,1\n");
    let t = DelayTable::from_csv_reader(csv.as_bytes(), "t").unwrap();
    let d = decide(&t, &pop, 100.0, 1200.0, &Policy::default()).unwrap();
    assert_eq!(
        (
            d.gamma,
            d.price_usd,
            d.benefit_usd_per_h,
            d.settlement.passes_sold
        ),
        (0.0, 0.0, 0.0, 0)
    );
    // fixed cell is returned even when it loses
    let p = Policy {
        tau: Some(0.5),
        target_gamma: Some(0.2),
        ..Policy::default()
    };
    let d = decide(&t, &pop, 100.0, 1200.0, &p).unwrap();
    assert!(d.gamma == 0.2 && d.benefit_usd_per_h < 0.0 && d.settlement.passes_sold == 240);
}

#[test]
fn decide_constraints() {
    let t = DelayTable::sample();
    let pop = Population::sample(10_000, 42, Scenario::S1);
    let free = decide(&t, &pop, 250.0, 3000.0, &Policy::default()).unwrap();
    assert!(free.gamma > 0.0 && free.benefit_usd_per_h > 0.0);
    // cap at 5 %: the chosen cell respects it
    let p = Policy {
        max_non_entitled_delay_increase_pct: Some(5.0),
        ..Policy::default()
    };
    let d = decide(&t, &pop, 250.0, 3000.0, &p).unwrap();
    assert!(d.non_entitled_delay_increase_pct <= 5.0 && d.feasible);
    assert!(d.benefit_usd_per_h <= free.benefit_usd_per_h);
    // buyers better off
    let p = Policy {
        buyers_better_off: true,
        ..Policy::default()
    };
    let d = decide(&t, &pop, 250.0, 3000.0, &p).unwrap();
    assert!(d.min_buyer_surplus_usd.is_none_or(|s| s >= 0.0));
    // grid: every feasible cell is no better than the optimum
    let g = benefit_grid(&t, &pop, 250.0, 3000.0, &Policy::default()).unwrap();
    assert_eq!(g.len(), 132);
    assert!(g
        .iter()
        .filter(|c| c.feasible)
        .all(|c| c.benefit_usd_per_h <= free.benefit_usd_per_h));
    // bad parameters
    let bad = Policy {
        target_gamma: Some(1.0),
        ..Policy::default()
    };
    assert!(matches!(
        decide(&t, &pop, 250.0, 3000.0, &bad),
        Err(MarketError::InvalidParameter(_))
    ));
    let bad = Policy {
        scenario: Scenario::S2,
        ..Policy::default()
    };
    assert!(matches!(
        decide(&t, &pop, 250.0, 3000.0, &bad),
        Err(MarketError::InvalidParameter(_))
    ));
    let empty = Population {
        persons: vec![],
        scenario: Scenario::S1,
        n_drawn: 0,
    };
    assert_eq!(
        decide(&t, &empty, 250.0, 3000.0, &Policy::default()),
        Err(MarketError::EmptyPopulation)
    );
    assert!(matches!(
        decide(&t, &pop, 600.0, 3000.0, &Policy::default()),
        Err(MarketError::MissingData(_))
    ));
}

#[test]
fn day_schedule_conserves_money_and_scales_with_zones() {
    let t = DelayTable::sample();
    let pop = Population::sample(5000, 42, Scenario::S2);
    let idx = day::demand_profile();
    let p = Policy {
        scenario: Scenario::S2,
        city_share: 0.1,
        ..Policy::default()
    };
    let one = day::schedule(&t, &pop, &idx, 300.0, 1, &p).unwrap();
    let man = day::schedule(&t, &pop, &idx, 300.0, day::MANHATTAN_ZONES, &p).unwrap();
    assert_eq!(one.len(), 24);
    for (a, b) in one.iter().zip(&man) {
        assert_eq!(a.revenue_cents, a.city_cents + a.rebates_total_cents);
        assert_eq!(b.revenue_cents, b.city_cents + b.rebates_total_cents);
        assert_eq!(b.trips, (12.0 * a.flow_veh_h * 318.0).round() as u64);
        assert_eq!((a.gamma, a.tau, a.price_usd), (b.gamma, b.tau, b.price_usd));
        assert!(
            (b.welfare_usd - 318.0 * a.welfare_usd).abs() < 1e-6 * b.welfare_usd.abs().max(1.0)
        );
        assert!(a.table_flow_veh_h >= 100.0 && a.table_flow_veh_h <= 250.0);
    }
    let s = day::summarize(&man);
    assert_eq!(
        s.revenue_cents_per_day,
        s.city_cents_per_day + s.rebates_cents_per_day
    );
    assert!((s.welfare_usd_per_day - man.iter().map(|h| h.welfare_usd).sum::<f64>()).abs() < 1e-6);
}

proptest! {
    #[test]
    fn prices_fall_as_gamma_rises(w in prop::collection::vec(-5.0f64..50.0, 1..300), g1 in 0.0f64..0.999, g2 in 0.0f64..0.999) {
        let (lo, hi) = if g1 <= g2 { (g1, g2) } else { (g2, g1) };
        let p_lo = clearing_price(&w, lo).unwrap();
        let p_hi = clearing_price(&w, hi).unwrap();
        prop_assert!(p_hi <= p_lo);
        prop_assert!(buyers(&w, p_hi) >= buyers(&w, p_lo));
        prop_assert!(buyers(&w, p_lo) <= market::clearing_rank(w.len(), lo));
    }

    #[test]
    fn redistribution_conserves_money_to_the_cent(price in 0.0f64..20.0, trips in 0u64..2_000_000, gamma in 0.0f64..0.999, share in 0.0f64..=1.0) {
        let s = settle(price, trips, gamma, share).unwrap();
        prop_assert_eq!(s.revenue_cents, s.city_cents + s.rebates_total_cents);
        prop_assert_eq!(s.rebates_total_cents, s.rebate_cents_per_non_entitled_trip * s.non_entitled_trips as i64);
        prop_assert_eq!(s.passes_sold + s.non_entitled_trips, trips);
        prop_assert_eq!(s.revenue_cents, s.price_cents * s.passes_sold as i64);
        prop_assert!(s.rounding_remainder_cents >= 0);
        prop_assert!(s.non_entitled_trips == 0 || s.rounding_remainder_cents < s.non_entitled_trips as i64);
        prop_assert!(s.city_cents >= (s.revenue_cents as f64 * share).floor() as i64);
    }

    #[test]
    fn cell_welfare_identities(seed in 0u64..1000, gi in 0usize..12, ti in 0usize..11, share in 0.0f64..=1.0) {
        let t = DelayTable::sample();
        let pop = Population::sample(500, seed, Scenario::S1);
        let c = t.cell(250.0, t.gammas()[gi], t.taus()[ti]).unwrap();
        let o = evaluate(&pop, &c, share).unwrap();
        let n = o.n_persons as f64;
        let nb = o.n_buyers as f64;
        // users' value + city's share = free allocation (transfers cancel)
        prop_assert!((o.c_r_usd_per_trip + o.city_usd_per_trip - o.c_r_free_usd_per_trip).abs() < 1e-9);
        // variant 2 = variant 1 - revenue per person
        prop_assert!((o.c_r_market_usd_per_trip - (o.c_r_free_usd_per_trip - nb * o.price_usd / n)).abs() < 1e-9);
    }
}

proptest! {
    /// The fast clearing-price path and the closed-form welfare sums agree with the naive
    /// definitions (sort all WTPs; sum per-person values), including ties and d_NPP <= d_PP.
    #[test]
    fn evaluate_matches_naive_definitions(
        persons in prop::collection::vec((1u32..4, 1u32..5, 0usize..3), 1..200),
        d_pp in 0.0f64..60.0, d_npp in 0.0f64..60.0, d_0 in 0.0f64..60.0, g in 0usize..12, share in 0.0f64..=1.0,
    ) {
        let dists = [555.1, 751.116835519764, 937.1];
        let pop = Population {
            persons: persons.iter().map(|&(s, u, r)| {
                let sal = 15.0 + 10.0 * s as f64;
                Person { salary_usd_h: sal, urgency: u as u8, vot_usd_h: u as f64 * sal, route: r as u32, distance_m: dists[r] }
            }).collect(),
            scenario: Scenario::S1,
            n_drawn: persons.len(),
        };
        let gamma = [0.01, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95][g];
        let c = cell(gamma, d_pp, d_npp, d_0);
        let o = evaluate(&pop, &c, share).unwrap();
        let w = market::wtps_for_cell(&pop, &c);
        let p = clearing_price(&w, gamma).unwrap();
        prop_assert_eq!(o.price_usd.to_bits(), p.to_bits());
        prop_assert_eq!(o.n_buyers, buyers(&w, p));
        let mut v1 = 0.0;
        let mut min_s = f64::INFINITY;
        for (person, &wi) in pop.persons.iter().zip(&w) {
            let dk = person.distance_m / 1000.0;
            let a = if wi > p { dk * (d_pp - d_0) } else { dk * (d_npp - d_0) };
            let t = -a * person.vot_usd_h / 3600.0;
            v1 += t;
            if wi > p { min_s = min_s.min(t - p); }
        }
        let n = pop.len() as f64;
        let tol = 1e-9 * (1.0 + v1.abs());
        prop_assert!((o.c_r_free_usd_per_trip - v1 / n).abs() < tol);
        if o.n_buyers > 0 {
            prop_assert!((o.min_buyer_surplus_usd - min_s).abs() < 1e-9 * (1.0 + min_s.abs()));
        } else {
            prop_assert!(o.min_buyer_surplus_usd.is_infinite());
        }
    }
}

#[test]
fn no_wrap_smoother_hand_computed_and_used_only_to_choose() {
    use market_sim::optimize::smooth_no_wrap;
    // [[1, 2], [3, 4]]: each cell averages itself and its existing 4-neighbours
    let s = smooth_no_wrap(&[Some(1.0), Some(2.0), Some(3.0), Some(4.0)], 2, 2);
    let e = [2.0, 7.0 / 3.0, 8.0 / 3.0, 3.0];
    for (a, b) in s.iter().zip(e) {
        assert!((a.unwrap() - b).abs() < 1e-12);
    }
    // missing cells stay missing and are left out of their neighbours' means
    let s = smooth_no_wrap(&[Some(1.0), None, Some(3.0), Some(5.0)], 2, 2);
    assert_eq!(s[1], None);
    assert!((s[0].unwrap() - 2.0).abs() < 1e-12 && (s[3].unwrap() - 4.0).abs() < 1e-12);
    // with smoothing the chosen cell is reported with its raw values
    let t = DelayTable::sample();
    let pop = Population::sample(5000, 42, Scenario::S1);
    let p = Policy {
        smoothing_passes: 2,
        ..Policy::default()
    };
    let d = decide(&t, &pop, 250.0, 3000.0, &p).unwrap();
    let raw = decide(
        &t,
        &pop,
        250.0,
        3000.0,
        &Policy {
            tau: Some(d.tau),
            target_gamma: Some(d.gamma),
            ..Policy::default()
        },
    )
    .unwrap();
    assert_eq!(d.price_usd, raw.price_usd);
    assert_eq!(d.benefit_usd_per_h, raw.benefit_usd_per_h);
}
