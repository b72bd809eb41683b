//! A short simulated day through the real server: prices, purchases by synthetic drivers,
//! Priority Pass signals, detections, settlement and the payout report.

use e2e::Server;
use serde_json::json;
use std::time::{Duration, Instant};

#[tokio::test]
async fn a_short_simulated_day_sells_within_capacity_entitles_buyers_and_reconciles() {
    let s = Server::start(&[]).await;
    let admin = s.user("admin@e2e.example", "admin").await;
    for (code, row, col) in [("Z1", 0, 0), ("Z2", 0, 1)] {
        let (st, b) = s
            .call(
                "PUT",
                &format!("/api/v1/admin/zones/{code}"),
                Some(&admin),
                Some(json!({"name": code, "grid_row": row, "grid_col": col})),
                &[],
            )
            .await;
        assert_eq!(st, 200, "{b}");
        let (st, b) = s
            .call("PUT", &format!("/api/v1/admin/zones/{code}/policy"), Some(&admin), Some(json!({"scenario": 2, "tau": 0.8, "target_gamma": 0.2, "city_share": 0.1, "peak_flow_veh_h": 250})), &[])
            .await;
        assert_eq!(st, 200, "{b}");
    }
    // Tomorrow in the city (the server's PP_CITY_TZ is the default, America/New_York): the
    // simulated day and its hours are local.
    let tz = backend::infra::city_clock::CityTz::default();
    let tomorrow = tz.date_of(chrono::Utc::now()) + chrono::Duration::days(1);
    let (st, b) = s.call("POST", "/api/v1/admin/simulations", Some(&admin), Some(json!({"date": tomorrow.to_string(), "zones": ["Z1", "Z2"], "from_hour": 8, "to_hour": 10})), &[]).await;
    assert_eq!(st, 202, "{b}");
    let id = b["id"].as_str().unwrap().to_string();
    let t0 = Instant::now();
    let run = loop {
        let (_, r) = s
            .call(
                "GET",
                &format!("/api/v1/admin/simulations/{id}"),
                Some(&admin),
                None,
                &[],
            )
            .await;
        if r["status"] != "running" {
            break r;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(600),
            "the simulated day did not finish"
        );
        tokio::time::sleep(Duration::from_millis(500)).await;
    };
    assert_eq!(run["status"], "done", "{run}");
    let zh = run["result"]["zone_hours"].as_array().unwrap();
    assert_eq!(zh.len(), 4, "2 zones x 2 hours");
    for z in zh {
        let start: chrono::DateTime<chrono::Utc> = z["start"].as_str().unwrap().parse().unwrap();
        assert!(
            [8, 9].contains(&tz.hour_of(start)) && tz.date_of(start) == tomorrow,
            "simulated at local hours 8 and 9 of {tomorrow}: {z}"
        );
    }
    // Every hour of the local day up to 10:00 (10 on most days, 9 when the clocks go forward).
    let ended = tz
        .day_hours(tomorrow)
        .iter()
        .filter(|h| h.hour < 10)
        .count()
        * 2;

    // Passes sold never exceed capacity.
    for zone in ["Z1", "Z2"] {
        let (_, slots) = s
            .call(
                "GET",
                &format!("/api/v1/zones/{zone}/slots?date={tomorrow}"),
                None,
                None,
                &[],
            )
            .await;
        for slot in slots.as_array().unwrap() {
            assert!(
                slot["sold"].as_i64().unwrap() <= slot["capacity"].as_i64().unwrap(),
                "{slot}"
            );
        }
    }
    let pool = s.pool().await;
    let over: i64 = sqlx::query_scalar("SELECT count(*) FROM slots WHERE sold + held > capacity")
        .fetch_one(&pool)
        .await
        .unwrap();
    assert_eq!(over, 0);

    // Every pass's plate is in the entitlement feed of its hour.
    let all_zones: Vec<String> = sqlx::query_scalar("SELECT code FROM zones ORDER BY code")
        .fetch_all(&pool)
        .await
        .unwrap();
    let (_, dev) = s
        .call(
            "POST",
            "/api/v1/admin/devices",
            Some(&admin),
            Some(json!({"name": "e2e controller", "zones": all_zones})),
            &[],
        )
        .await;
    let device = dev["token"].as_str().unwrap().to_string();
    let passes: Vec<(String, String, chrono::DateTime<chrono::Utc>)> =
        sqlx::query_as("SELECT plate, zone, start_at FROM passes WHERE status = 'active'")
            .fetch_all(&pool)
            .await
            .unwrap();
    assert!(
        passes.len() > 10,
        "synthetic drivers bought passes ({})",
        passes.len()
    );
    let mut feeds = std::collections::HashMap::new();
    for (plate, zone, start) in &passes {
        let key = (zone.clone(), *start);
        if !feeds.contains_key(&key) {
            let at = (*start + chrono::Duration::minutes(30))
                .to_rfc3339()
                .replace('+', "%2B");
            let (st, f) = s
                .call(
                    "GET",
                    &format!("/api/v1/controller/entitlements?zone={zone}&at={at}"),
                    Some(&device),
                    None,
                    &[],
                )
                .await;
            assert_eq!(st, 200, "{f}");
            let set: std::collections::HashSet<String> = f["plates"]
                .as_array()
                .unwrap()
                .iter()
                .map(|p| p.as_str().unwrap().to_string())
                .collect();
            feeds.insert(key.clone(), set);
        }
        assert!(
            feeds[&key].contains(plate),
            "{plate} missing from the feed of {zone} {start}"
        );
    }
    // Passes per zone-hour match the simulation's count.
    for z in zh {
        let n = passes
            .iter()
            .filter(|p| {
                p.1 == z["zone"].as_str().unwrap()
                    && p.2.to_rfc3339() == z["start"].as_str().unwrap().replace('Z', "+00:00")
            })
            .count();
        assert_eq!(n as u64, z["passes"].as_u64().unwrap(), "{z}");
    }

    // The simulated day's authority grants: a bus (transit, level 2) in each zone and an
    // ambulance (emergency, level 3) in Z1. They are in the feed at their levels, drive in
    // grid_sim, count against the hour's share and get no rebate.
    for (zone, want) in [
        ("Z1", vec![("emergency", 3), ("transit", 2)]),
        ("Z2", vec![("transit", 2)]),
    ] {
        for h in [8, 9] {
            let start = tz.slot_at(tomorrow, h).unwrap();
            let at = (start + chrono::Duration::minutes(30))
                .to_rfc3339()
                .replace('+', "%2B");
            let (st, f) = s
                .call(
                    "GET",
                    &format!("/api/v1/controller/entitlements?zone={zone}&at={at}"),
                    Some(&device),
                    None,
                    &[],
                )
                .await;
            assert_eq!(st, 200, "{f}");
            let granted: Vec<&serde_json::Value> = f["entries"]
                .as_array()
                .unwrap()
                .iter()
                .filter(|e| e["source"] == "grant")
                .collect();
            let mut got: Vec<(String, u64)> = granted
                .iter()
                .map(|e| {
                    (
                        e["kind"].as_str().unwrap().to_string(),
                        e["level"].as_u64().unwrap(),
                    )
                })
                .collect();
            got.sort();
            let want_owned: Vec<(String, u64)> =
                want.iter().map(|(k, l)| (k.to_string(), *l)).collect();
            assert_eq!(got, want_owned, "{zone} {start}: {f}");
            let (capacity, n_granted, sold): (i32, i32, i32) = sqlx::query_as(
                "SELECT capacity, granted, sold FROM slots WHERE zone = $1 AND start_at = $2",
            )
            .bind(zone)
            .bind(start)
            .fetch_one(&pool)
            .await
            .unwrap();
            assert_eq!(n_granted as usize, want.len());
            assert!(
                sold <= capacity - n_granted,
                "{zone} {start}: sold {sold}, capacity {capacity}, granted {n_granted}"
            );
            let z = zh
                .iter()
                .find(|z| {
                    z["zone"] == zone
                        && z["start"].as_str().unwrap().replace('Z', "+00:00") == start.to_rfc3339()
                })
                .unwrap();
            assert_eq!(
                z["granted"].as_u64().unwrap() as usize,
                want.len(),
                "granted vehicles drove in grid_sim: {z}"
            );
            let plates: Vec<String> = granted
                .iter()
                .map(|e| e["plate"].as_str().unwrap().to_string())
                .collect();
            let rebated: i64 = sqlx::query_scalar("SELECT count(*) FROM rebates r JOIN settlements x ON x.id = r.settlement_id WHERE r.plate = ANY($1)")
                .bind(&plates)
                .fetch_one(&pool)
                .await
                .unwrap();
            assert_eq!(rebated, 0, "granted plates get no rebate");
        }
    }

    // Settlement reconciles to the cent with the ledger. The worker settles every ended hour of
    // the day (00:00-09:00, two zones) on its own ticks, once a second: wait for it.
    let report_path = format!(
        "/api/v1/admin/reports/payouts?from={tomorrow}&to={}",
        tomorrow + chrono::Duration::days(1)
    );
    let mut rep = serde_json::Value::Null;
    for _ in 0..60 {
        let (st, r) = s.call("GET", &report_path, Some(&admin), None, &[]).await;
        assert_eq!(st, 200, "{r}");
        rep = r;
        if rep["rows"].as_array().is_some_and(|r| r.len() >= ended) {
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(500)).await;
    }
    // The simulated zone-hours are among them, each with its own revenue.
    let rows = rep["rows"].as_array().unwrap();
    assert_eq!(rows.len(), ended, "{rep}");
    for z in zh {
        let row = rows
            .iter()
            .find(|r| r["zone"] == z["zone"] && r["start"] == z["start"])
            .expect("settled");
        assert_eq!(row["revenue_cents"], z["revenue_cents"]);
    }
    let t = &rep["totals"];
    let revenue: i64 = sqlx::query_scalar(
        "SELECT COALESCE(SUM(price_cents), 0)::bigint FROM passes WHERE status = 'active'",
    )
    .fetch_one(&pool)
    .await
    .unwrap();
    assert_eq!(t["revenue_cents"].as_i64().unwrap(), revenue);
    assert_eq!(
        t["city_cents"].as_i64().unwrap() + t["pool_cents"].as_i64().unwrap(),
        revenue
    );
    assert_eq!(rep["ledger"]["reconciles"], true, "{}", rep["ledger"]);
    let (unbalanced, wallets) = backend::domain::ledger::audit(&mut pool.acquire().await.unwrap())
        .await
        .unwrap();
    assert_eq!((unbalanced, wallets), (0, 0));

    // Entitled vehicles were faster per km than non-entitled ones in the simulation.
    for z in zh {
        if z["passes"].as_u64().unwrap() > 0 {
            let e = z["sim_entitled_s_per_km"].as_f64().unwrap();
            let n = z["sim_non_entitled_s_per_km"].as_f64().unwrap();
            assert!(e < n, "entitled {e} s/km vs non-entitled {n} s/km in {z}");
        }
    }
    // The dashboard shows the day: summary, every zone-hour, and who gained as box plots.
    let page = s
        .http
        .get(format!("{}/admin/simulation", s.base))
        .header("cookie", format!("pp_session={admin}"))
        .send()
        .await
        .unwrap();
    assert_eq!(page.status(), 200);
    let html = page.text().await.unwrap();
    let abbr = tz.abbreviation(tz.day_start(tomorrow));
    assert!(
        html.contains(&format!("08:00–09:00 {abbr}")),
        "the zone-hours are shown in local time"
    );
    for id in ["sim-summary", "sim-zone-hours", "box-urgency", "box-income"] {
        assert!(
            html.contains(&format!("id=\"{id}\"")),
            "the simulation page lacks #{id}"
        );
    }
    let summary = &run["result"]["summary"];
    assert!(
        summary["mean_delay_change_entitled_s_per_km"]
            .as_f64()
            .unwrap()
            < summary["mean_delay_change_non_entitled_s_per_km"]
                .as_f64()
                .unwrap()
    );
}
