//! Checks against the reference values of `market-model.md` (sections 2, 5, 6, 8, 9, 10).

use market_sim::paper::{paper_optimize, paper_users};
use market_sim::{data, DelayTable, Population, Scenario};

fn data_path(f: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("data")
        .join(f)
}

fn pop(s: Scenario) -> Population {
    Population::from_csv_path(&data_path("population_reference_seed42.csv"), s).unwrap()
}

fn table() -> DelayTable {
    DelayTable::from_csv_path(&data_path("delay_table_sample.csv")).unwrap()
}

fn r4(x: f64) -> f64 {
    (x * 1e4).round() / 1e4
}

#[test]
fn reference_population_kept_and_means() {
    let p = pop(Scenario::S1);
    assert_eq!(p.len(), 8028);
    assert_eq!(p.n_drawn, 10_000);
    let s = p.summary();
    assert!((s.mean_salary_usd_h - 67.11).abs() < 0.005, "{s:?}");
    assert!((s.mean_urgency - 1.672).abs() < 0.0005);
    assert!((s.mean_vot_usd_h - 111.84).abs() < 0.005);
    assert!((s.median_vot_usd_h - 68.71).abs() < 0.005);
    assert!((s.mean_distance_km - 0.768).abs() < 0.0005);
    let s2 = pop(Scenario::S2).summary();
    let s3 = pop(Scenario::S3).summary();
    assert!((s2.mean_urgency - 1.983).abs() < 0.0005 && (s3.mean_urgency - 2.451).abs() < 0.0005);
    assert!(
        (s2.mean_vot_usd_h - 132.89).abs() < 0.005 && (s3.mean_vot_usd_h - 164.44).abs() < 0.005
    );
}

#[test]
fn single_cell_clearing_price_and_welfare_flow250_tau05_gamma02_s1() {
    let t = table();
    let p = pop(Scenario::S1);
    let cell = t.cell(250.0, 0.2, 0.5).unwrap();
    let w = market_sim::market::wtps_for_cell(&p, &cell);
    let price = market_sim::clearing_price(&w, 0.2).unwrap();
    assert_eq!(r4(price), 0.5492, "p* = {price}");
    assert_eq!(market_sim::buyers(&w, price), 1605);
    let o = market_sim::market::evaluate(&p, &cell, 0.0).unwrap();
    assert_eq!(o.price_usd, price);
    assert_eq!(r4(o.c_r_free_usd_per_trip), 0.0970);
    assert_eq!(r4(o.c_r_market_usd_per_trip), -0.0129);
    assert_eq!(r4(o.c_r_paper_usd_per_trip), 0.0970);
}

#[test]
fn raw_and_smoothed_price_flow250_gamma02_tau08_s1() {
    let t = table();
    let p = pop(Scenario::S1);
    let o = market_sim::market::evaluate(&p, &t.cell(250.0, 0.2, 0.8).unwrap(), 0.0).unwrap();
    assert_eq!(r4(o.price_usd), 1.0539);
    assert_eq!(r4(o.c_r_market_usd_per_trip), -0.0845);
}

#[test]
fn paper_optimum_table_sample_flows() {
    let t = table();
    // flow, scenario, tau, gamma, price, c_r, C_r
    let expect = [
        (100.0, 1, 0.9, 0.4, 0.1886, 0.0625, 4784.0),
        (100.0, 2, 0.9, 0.4, 0.2196, 0.0774, 5925.0),
        (100.0, 3, 0.9, 0.4, 0.2701, 0.1000, 7654.0),
        (250.0, 1, 0.8, 0.2, 1.0770, 0.1207, 23500.9),
        (250.0, 2, 0.8, 0.2, 1.2827, 0.1529, 29784.3),
        (250.0, 3, 0.9, 0.2, 1.6915, 0.2029, 39425.5),
    ];
    for (flow, s, tau, gamma, price, cr, crs) in expect {
        let p = pop(Scenario::from_number(s).unwrap());
        let o = paper_optimize(&t, &p, flow).unwrap();
        assert_eq!((o.tau, o.gamma), (tau, gamma), "flow {flow} s{s}: {o:?}");
        assert_eq!(r4(o.price_usd), price, "flow {flow} s{s}: {o:?}");
        assert_eq!(r4(o.c_r_usd_per_trip), cr, "flow {flow} s{s}: {o:?}");
        let digits: f64 = 10.0;
        assert_eq!(
            (o.c_r_system_paper_usd_per_h * digits).round() / digits,
            crs,
            "flow {flow} s{s}: {o:?}"
        );
    }
    let o = paper_optimize(&t, &pop(Scenario::S1), 250.0).unwrap();
    assert_eq!(r4(o.raw_price_usd), 1.0539);
}

#[test]
fn paper_users_from_snapshots() {
    let rec = data::parse_vehicles_on_road(data::VEHICLES_ON_ROAD_CSV.as_bytes(), "v").unwrap();
    assert_eq!(rec.len(), 288);
    let u = paper_users(&rec).unwrap();
    assert_eq!(u.hourly_users[0], 79_500.0);
    assert_eq!(u.users_per_day, 5_958_060.0);
}
