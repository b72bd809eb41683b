//! Delay tables from grid_sim sweeps.

use grid_sim::sweep::DelayRow;
use market_sim::sim::{simulate_table, SimTableOptions};
use market_sim::DelayTable;

fn row(flow: f64, gamma: f64, tau: f64, pp: f64, npp: f64) -> DelayRow {
    DelayRow {
        flow_veh_h: flow,
        gamma,
        tau,
        pp_median_delay_s_per_km: pp,
        npp_median_delay_s_per_km: npp,
        all_median_delay_s_per_km: (pp + npp) / 2.0,
        passages_per_h: 1000.0,
        completed_per_h: 300.0,
    }
}

#[test]
fn from_grid_rows_and_csv_round_trip() {
    let rows = vec![
        row(100.0, 0.0, 0.0, 15.0, 15.0),
        row(100.0, 0.2, 0.5, 10.0, 17.0),
        row(100.0, 0.4, 0.5, 11.0, f64::NAN),
    ];
    let t = DelayTable::from_grid_rows(&rows).unwrap();
    let c = t.cell(100.0, 0.2, 0.5).unwrap();
    assert_eq!(
        (c.d_pp_s_per_km, c.d_npp_s_per_km, c.d_benchmark_s_per_km),
        (10.0, 17.0, 15.0)
    );
    assert!(
        t.cell(100.0, 0.4, 0.5).is_none(),
        "NaN delay = missing cell"
    );
    let mut buf = Vec::new();
    t.write_csv(&mut buf).unwrap();
    let back = DelayTable::from_csv_reader(buf.as_slice(), "round-trip").unwrap();
    assert_eq!(back.cell(100.0, 0.2, 0.5), t.cell(100.0, 0.2, 0.5));
    assert!(back.cell(100.0, 0.4, 0.5).is_none());
    // no benchmark row, bad gamma
    assert!(DelayTable::from_grid_rows(&rows[1..]).is_err());
    assert!(DelayTable::from_grid_rows(&[
        row(100.0, 0.0, 0.0, 15.0, 15.0),
        row(100.0, 1.0, 0.5, 1.0, 1.0)
    ])
    .is_err());
}

#[test]
fn simulated_table_feeds_the_market() {
    let mut o = SimTableOptions {
        flows: vec![150.0],
        gammas: vec![0.2],
        taus: vec![0.8],
        seeds: 1,
        ..Default::default()
    };
    o.base.warmup_s = 300.0;
    o.base.duration_s = 900.0;
    let t = simulate_table(&o).unwrap();
    assert_eq!(t.flows(), vec![150.0]);
    let c = t.cell(150.0, 0.2, 0.8).expect("simulated cell");
    assert!(c.d_pp_s_per_km.is_finite() && c.d_benchmark_s_per_km.is_finite());
    let pop = market_sim::Population::sample(2000, 1, market_sim::Scenario::S1);
    let d = market_sim::decide(&t, &pop, 150.0, 1800.0, &market_sim::Policy::default()).unwrap();
    assert!(d.gamma == 0.0 || d.gamma == 0.2);
    // same inputs, same table
    assert_eq!(simulate_table(&o).unwrap(), t);
    assert!(simulate_table(&SimTableOptions {
        seeds: 0,
        ..Default::default()
    })
    .is_err());
}
