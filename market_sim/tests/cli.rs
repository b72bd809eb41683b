//! The CLI: output formats, exit codes and error messages.

use std::process::Command;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_market_sim"))
}

fn data(f: &str) -> String {
    format!("{}/data/{f}", env!("CARGO_MANIFEST_DIR"))
}

fn tmp(name: &str, content: &str) -> String {
    let dir = std::env::temp_dir().join(format!("market_sim_cli_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join(name);
    std::fs::write(&p, content).unwrap();
    p.display().to_string()
}

fn run(args: &[&str]) -> (i32, String, String) {
    let o = bin().args(args).output().unwrap();
    (
        o.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&o.stdout).into(),
        String::from_utf8_lossy(&o.stderr).into(),
    )
}

#[test]
fn optimize_json_has_units_in_names() {
    let pop = data("population_reference_seed42.csv");
    let (code, out, err) = run(&[
        "optimize",
        "--flow",
        "250",
        "--scenario",
        "1",
        "--population",
        &pop,
        "--format",
        "json",
        "--grid",
    ]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let d = &v["decision"];
    for k in [
        "gamma",
        "tau",
        "price_usd",
        "c_r_usd_per_trip",
        "benefit_usd_per_h",
        "rebate_usd_per_non_buyer",
        "d_pp_s_per_km",
        "d_npp_s_per_km",
        "d_benchmark_s_per_km",
    ] {
        assert!(d.get(k).is_some(), "missing {k}");
    }
    assert_eq!(v["grid"].as_array().unwrap().len(), 132);
}

#[test]
fn paper_compat_optimize_matches_reference() {
    let pop = data("population_reference_seed42.csv");
    let (code, out, err) = run(&[
        "optimize",
        "--flow",
        "250",
        "--scenario",
        "1",
        "--population",
        &pop,
        "--paper-compat",
        "--format",
        "json",
    ]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let o = &v["optimum"];
    assert_eq!(
        (o["tau"].as_f64().unwrap(), o["gamma"].as_f64().unwrap()),
        (0.8, 0.2)
    );
    assert!((o["price_usd"].as_f64().unwrap() - 1.0770).abs() < 5e-5);
}

#[test]
fn demand_day_paper_table_run() {
    let pop = data("population_reference_seed42.csv");
    let (code, out, err) = run(&[
        "demand",
        "--flow",
        "250",
        "--tau",
        "0.5",
        "--scenario",
        "1",
        "--population",
        &pop,
        "--format",
        "json",
    ]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let c = v["clearing_prices"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["gamma"] == 0.2)
        .unwrap()
        .clone();
    assert!((c["price_usd"].as_f64().unwrap() - 0.5492).abs() < 5e-5);
    let (code, out, err) = run(&[
        "day",
        "--scenario",
        "1",
        "--peak-flow",
        "350",
        "--manhattan",
        "--format",
        "json",
    ]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["hours"].as_array().unwrap().len(), 24);
    assert!(v["summary"]["revenue_usd_per_day"].is_number());
    let (code, out, err) = run(&[
        "paper-table",
        "--population",
        &pop,
        "--pattern",
        &data("daily_demand_pattern_hourly.csv"),
        "--format",
        "json",
    ]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let s = v["scenarios"].as_array().unwrap();
    assert_eq!(s.len(), 3);
    for k in [
        "mean_price_usd",
        "gamma",
        "prioritized_users",
        "revenue_usd_per_day",
        "users",
    ] {
        assert!(s[0]["paper_compat"][k].is_number(), "{k}");
        assert!(s[0]["consistent"][k].is_number(), "{k}");
    }
    assert!(
        s[0]["consistent"]["trips_per_day"].is_number()
            && s[0]["consistent"]["welfare_usd_per_day"].is_number()
    );
    assert_eq!(s[0]["paper_compat"]["users"].as_f64().unwrap(), 5_958_060.0);
    let (code, out, _) = run(&["paper-table", "--population", &pop]);
    assert_eq!(code, 0);
    assert!(out.contains("scenario 3") && out.contains("revenue [$/day]"));
}

#[test]
fn malformed_csv_names_file_line_column_exit_2() {
    let sample = std::fs::read_to_string(data("delay_table_sample.csv")).unwrap();
    let mut lines: Vec<String> = sample.lines().map(String::from).collect();
    // line 7, column 5 (npp) broken
    let mut f: Vec<String> = lines[6].split(',').map(String::from).collect();
    f[4] = "12,5x".replace(',', "");
    lines[6] = f.join(",");
    let p = tmp("broken_table.csv", &(lines.join("\n") + "\n"));
    let (code, _, err) = run(&["optimize", "--flow", "250", "--delay-table", &p]);
    assert_eq!(code, 2);
    assert!(err.contains(&format!("{p}:7:5:")), "{err}");
    let pp = tmp("broken_pop.csv", "salary_usd_h,route,distance_m,urgency_s1,urgency_s2,urgency_s3\n20,0_1,600,1,1,1\n20,0_1,-3,1,1,1\n");
    let (code, _, err) = run(&["optimize", "--flow", "250", "--population", &pp]);
    assert_eq!(code, 2);
    assert!(err.contains(&format!("{pp}:3:3:")), "{err}");
    let (code, _, err) = run(&[
        "optimize",
        "--flow",
        "250",
        "--delay-table",
        "/nonexistent/table.csv",
    ]);
    assert_eq!(code, 2);
    assert!(err.contains("/nonexistent/table.csv"), "{err}");
}

#[test]
fn impossible_parameters_exit_2() {
    let (code, _, err) = run(&[
        "optimize", "--flow", "250", "--gamma", "1.0", "--tau", "0.5",
    ]);
    assert_eq!(code, 2);
    assert!(err.contains("gamma must be in [0, 1)"), "{err}");
    let (code, _, _) = run(&["optimize", "--flow", "250", "--city-share", "1.5"]);
    assert_eq!(code, 2);
    let (code, _, _) = run(&["optimize", "--flow", "-5"]);
    assert_eq!(code, 2);
    let (code, _, _) = run(&["optimize", "--flow", "250", "--scenario", "4"]);
    assert_eq!(code, 2);
    let (code, _, err) = run(&["optimize", "--flow", "250", "--n", "0"]);
    assert_eq!(code, 2);
    assert!(err.contains("empty population"), "{err}");
    let pp = tmp(
        "poor.csv",
        "salary_usd_h,route,distance_m,urgency_s1,urgency_s2,urgency_s3\n15,0_1,600,1,1,1\n",
    );
    let (code, _, err) = run(&["day", "--population", &pp]);
    assert_eq!(code, 2);
    assert!(err.contains("empty population"), "{err}");
    let (code, _, _) = run(&["optimize", "--flow", "250", "--bogus"]);
    assert_eq!(code, 2);
}

#[test]
fn population_json_nyc_default_fits_bls_row() {
    let (code, out, err) = run(&["population", "--format", "json"]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let mut keys: Vec<&str> = v.as_object().unwrap().keys().map(String::as_str).collect();
    keys.sort();
    assert_eq!(keys, ["kept_above_min_wage", "n", "wage_usd_h", "wages"]);
    assert_eq!(v["wages"], "nyc");
    assert_eq!(v["n"], 10_000);
    let w = &v["wage_usd_h"];
    assert_eq!(w.as_object().unwrap().len(), 6);
    // BLS OEWS May 2025, New York metro, all occupations
    for (k, bls, tol) in [
        ("mean", 41.50, 0.03),
        ("median", 29.53, 0.03),
        ("p10", 17.37, 0.05),
        ("p25", 20.46, 0.05),
        ("p75", 49.76, 0.05),
        ("p90", 79.84, 0.05),
    ] {
        let x = w[k].as_f64().unwrap();
        assert!((x / bls - 1.0).abs() <= tol, "{k}: {x} vs BLS {bls}");
    }
    let kept = v["kept_above_min_wage"].as_u64().unwrap();
    assert!(kept > 9_700 && kept <= 10_000, "{kept}");
    // the reference law, other sizes and seeds
    let (code, out, err) = run(&[
        "population",
        "--format",
        "json",
        "--wages",
        "reference",
        "--n",
        "5000",
        "--seed",
        "3",
    ]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(
        (v["wages"].as_str(), v["n"].as_u64()),
        (Some("reference"), Some(5000))
    );
    let kept = v["kept_above_min_wage"].as_f64().unwrap() / 5000.0;
    assert!((kept - 0.8065).abs() < 0.02, "{kept}");
    let (code, out, _) = run(&["population"]);
    assert!(code == 0 && out.contains("wages nyc") && out.contains("p90"));
    let (code, _, _) = run(&["population", "--wages", "paris"]);
    assert_eq!(code, 2);
    let (code, _, err) = run(&["population", "--salary-spread"]);
    assert_eq!(code, 2);
    assert!(err.contains("--wages reference"), "{err}");
}

#[test]
fn outputs_name_their_wage_law() {
    let wages_of = |args: &[&str]| -> String {
        let (code, out, err) = run(args);
        assert_eq!(code, 0, "{args:?}: {err}");
        let v: serde_json::Value = serde_json::from_str(&out).unwrap();
        v["wages"].as_str().unwrap().to_string()
    };
    let opt = ["optimize", "--flow", "250", "--format", "json"];
    assert_eq!(wages_of(&opt), "nyc");
    assert_eq!(
        wages_of(&[&opt[..], &["--wages", "reference"]].concat()),
        "reference"
    );
    // the reference's own procedure samples the reference's law unless told otherwise
    assert_eq!(
        wages_of(&[&opt[..], &["--paper-compat"]].concat()),
        "reference"
    );
    let pop = data("population_reference_seed42.csv");
    assert_eq!(
        wages_of(&[&opt[..], &["--population", &pop]].concat()),
        "file"
    );
    assert_eq!(wages_of(&["day", "--format", "json"]), "nyc");
    assert_eq!(
        wages_of(&["day", "--paper-compat", "--format", "json"]),
        "reference"
    );
    assert_eq!(
        wages_of(&["demand", "--flow", "250", "--tau", "0.8", "--format", "json"]),
        "nyc"
    );
    assert_eq!(wages_of(&["paper-table", "--format", "json"]), "reference");
    // NYC and reference populations give different prices
    let price = |w: &str| {
        let (_, out, _) = run(&[&opt[..], &["--wages", w]].concat());
        let v: serde_json::Value = serde_json::from_str(&out).unwrap();
        v["decision"]["price_usd"].as_f64().unwrap()
    };
    assert_ne!(price("nyc"), price("reference"));
}

/// `optimize --express-share --express-weight`: two tiers priced together whose simulated buyers
/// match both shares; without the flags the output has no `tiers` and the decision is unchanged.
#[test]
fn optimize_with_an_express_tier_prices_two_tiers_that_clear() {
    let base = ["optimize", "--flow", "250", "--format", "json"];
    let (code, out, err) = run(&base);
    assert_eq!(code, 0, "{err}");
    let one: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert!(one.get("tiers").is_none());
    let mut args = base.to_vec();
    args.extend([
        "--express-share",
        "0.05",
        "--express-weight",
        "3",
        "--express-seeds",
        "2",
    ]);
    let (code, out, err) = run(&args);
    assert_eq!(code, 0, "{err}");
    let two: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(two["decision"], one["decision"]);
    let t = two["tiers"].as_array().unwrap();
    assert_eq!(t.len(), 2);
    assert_eq!(
        (t[0]["level"].as_i64(), t[1]["level"].as_i64()),
        (Some(1), Some(2))
    );
    assert_eq!(t[1]["weight"], 3.0);
    for x in t {
        assert_eq!(x["simulated_buyers"], x["target_buyers"], "{x}");
    }
    assert!(t[1]["price_usd"].as_f64().unwrap() > t[0]["price_usd"].as_f64().unwrap());
    assert!(t[1]["delay_s_per_km"].as_f64().unwrap() < t[0]["delay_s_per_km"].as_f64().unwrap());
    // Bad input exits 2.
    let mut bad = base.to_vec();
    bad.extend(["--express-share", "1.5"]);
    assert_eq!(run(&bad).0, 2);
}
