//! The city's cycle: policy -> pricing run -> publish -> purchases -> detections -> clock past
//! the slot -> settlement -> report, reconciled to the cent with the ledger.
use crate::helpers::*;
use crate::purchases::urlencode;
use backend::domain::Role;
use serde_json::{json, Value};

#[tokio::test]
async fn policy_pricing_publish_buy_detect_settle_report_reconciles_to_the_cent() {
    let app = std::sync::Arc::new(spawn_app().await);
    let admin = app.admin().await;
    app.zone(&admin, "Z1").await;
    app.zone(&admin, "Z2").await;

    // Policies: bad values are refused and change nothing.
    for (body, field) in [
        (
            json!({"scenario": 1, "tau": 1.5, "target_gamma": null, "city_share": 0.1, "peak_flow_veh_h": 300}),
            "tau",
        ),
        (
            json!({"scenario": 4, "tau": null, "target_gamma": null, "city_share": 0.1, "peak_flow_veh_h": 300}),
            "scenario",
        ),
        (
            json!({"scenario": 1, "tau": null, "target_gamma": 1.0, "city_share": 0.1, "peak_flow_veh_h": 300}),
            "target_gamma",
        ),
        (
            json!({"scenario": 1, "tau": null, "target_gamma": null, "city_share": -0.1, "peak_flow_veh_h": 300}),
            "city_share",
        ),
        (
            json!({"scenario": 1, "tau": null, "target_gamma": null, "city_share": 0.1, "peak_flow_veh_h": -5}),
            "peak_flow_veh_h",
        ),
    ] {
        let r = app
            .put("/api/v1/admin/zones/Z1/policy", Some(&admin), body)
            .await;
        assert_problem(&r, 422, Some(field));
    }
    assert_eq!(app.count("SELECT count(*) FROM zone_policies").await, 0);
    let r = app.put("/api/v1/admin/zones/Z1/policy", Some(&admin), json!({"scenario": 2, "tau": 0.8, "target_gamma": 0.2, "city_share": 0.25, "peak_flow_veh_h": 300})).await;
    assert_eq!(r.status, 200, "{}", r.body);
    let r = app.put("/api/v1/admin/zones/Z2/policy", Some(&admin), json!({"scenario": 1, "tau": null, "target_gamma": null, "city_share": 0.1, "peak_flow_veh_h": 250})).await;
    assert_eq!(r.status, 200, "{}", r.body);

    // Pricing runs: a past date is refused; tomorrow gives one slot per hour of the city's local
    // day in each zone (24, or 23 / 25 when daylight saving starts / ends).
    let today = app.today();
    let r = app
        .post(
            "/api/v1/admin/pricing-runs",
            Some(&admin),
            json!({"date": (today - chrono::Duration::days(1)).to_string()}),
        )
        .await;
    assert_problem(&r, 422, Some("date"));
    let r = app
        .post(
            "/api/v1/admin/pricing-runs",
            Some(&admin),
            json!({"date": today.to_string(), "zones": ["Z1", "NOPE"]}),
        )
        .await;
    assert_problem(&r, 422, Some("zones[1]"));
    let tomorrow = today + chrono::Duration::days(1);
    let run = app
        .post(
            "/api/v1/admin/pricing-runs",
            Some(&admin),
            json!({"date": tomorrow.to_string()}),
        )
        .await;
    assert_eq!(run.status, 201, "{}", run.body);
    let slots = run.body["slots"].as_array().unwrap();
    assert_eq!(slots.len(), 2 * app.tz().day_hours(tomorrow).len());
    for s in slots {
        let cap = s["capacity"].as_i64().unwrap();
        let expected = (s["gamma"].as_f64().unwrap() * s["trips_per_h"].as_f64().unwrap() + 1e-9)
            .floor() as i64;
        assert_eq!(cap, expected, "capacity = floor(gamma x trips): {s}");
        assert!(s["price_cents"].as_i64().unwrap() >= 0);
        if s["zone"] == "Z1" {
            assert_eq!(s["gamma"], 0.2);
            assert_eq!(s["tau"], 0.8);
            assert!(
                s["price_cents"].as_i64().unwrap() > 0,
                "a fixed 20 % share has a positive price: {s}"
            );
        }
    }
    assert!(run.body["provenance"]["delay_table_id"].is_string());
    assert_eq!(run.body["provenance"]["population"]["seed"], 42);
    let run_id = run.body["id"].as_str().unwrap().to_string();
    // Not purchasable before publishing.
    let before = app
        .get(&format!("/api/v1/zones/Z1/slots?date={tomorrow}"), None)
        .await;
    assert_eq!(before.body, json!([]));

    // A second run reuses the cached delay table (same id).
    let run2 = app
        .post(
            "/api/v1/admin/pricing-runs",
            Some(&admin),
            json!({"date": tomorrow.to_string(), "zones": ["Z2"]}),
        )
        .await;
    assert_eq!(
        run2.body["provenance"]["delay_table_id"],
        run.body["provenance"]["delay_table_id"]
    );
    assert_eq!(app.count("SELECT count(*) FROM delay_tables").await, 1);

    let p = app
        .post(
            &format!("/api/v1/admin/pricing-runs/{run_id}/publish"),
            Some(&admin),
            json!({}),
        )
        .await;
    assert_eq!(p.status, 200, "{}", p.body);
    let p2 = app
        .post(
            &format!("/api/v1/admin/pricing-runs/{run_id}/publish"),
            Some(&admin),
            json!({}),
        )
        .await;
    assert_problem(&p2, 409, None);
    let audit = app.get("/api/v1/admin/audit", Some(&admin)).await;
    let actions: Vec<&str> = audit
        .body
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["action"].as_str().unwrap())
        .collect();
    assert!(
        actions.contains(&"pricing.run")
            && actions.contains(&"pricing.publish")
            && actions.contains(&"policy.set")
    );

    // The 08:00 (local) slot of Z1.
    let start = app.tz().slot_at(tomorrow, 8).unwrap();
    let slots = app
        .get(&format!("/api/v1/zones/Z1/slots?date={tomorrow}"), None)
        .await;
    let slot = slots
        .body
        .as_array()
        .unwrap()
        .iter()
        .find(|s| {
            s["start"]
                .as_str()
                .unwrap()
                .parse::<chrono::DateTime<chrono::Utc>>()
                .unwrap()
                == start
        })
        .unwrap()
        .clone();
    assert_eq!(slot["status"], "published");
    let price = slot["price_cents"].as_i64().unwrap();
    assert!(slot["capacity"].as_i64().unwrap() >= 3, "{slot}");

    // Three buyers.
    let mut buyers = Vec::new();
    for i in 0..3 {
        let (t, _) = app.quick_user(Role::Driver).await;
        let v = app.vehicle(&t, &format!("BUY{i}")).await;
        app.top_up(&t, 50_000).await;
        let q = app.quote(&t, "Z1", start, &v).await;
        assert_eq!(q.status, 201, "{}", q.body);
        let b = app.buy(&t, q.body["id"].as_str().unwrap(), "k").await;
        assert_eq!(b.status, 201, "{}", b.body);
        buyers.push(t);
    }
    // A registered driver who does not buy, and two unregistered plates.
    let (other, _) = app.quick_user(Role::Driver).await;
    let nobuy1 = app.vehicle(&other, "NOBUY1").await;
    // The same driver's second car: both shares go to one wallet.
    let nobuy2 = app.vehicle(&other, "NOBUY2").await;
    // Rebates reach verified plates only: an admin verifies both.
    app.verify(&admin, &nobuy1).await;
    app.verify(&admin, &nobuy2).await;

    // Forecasts: the worker runs the queued jobs; the slot then shows its forecast.
    let n = backend::worker::run_ready(&app.state, 500).await.unwrap();
    assert!(n >= 1);
    let slots = app
        .get(&format!("/api/v1/zones/Z1/slots?date={tomorrow}"), None)
        .await;
    let slot = slots
        .body
        .as_array()
        .unwrap()
        .iter()
        .find(|s| {
            s["start"]
                .as_str()
                .unwrap()
                .parse::<chrono::DateTime<chrono::Utc>>()
                .unwrap()
                == start
        })
        .unwrap()
        .clone();
    let f = &slot["forecast"];
    assert!(
        f["entitled_s_per_km"].as_f64().unwrap() < f["non_entitled_s_per_km"].as_f64().unwrap(),
        "{f}"
    );
    assert!(f["without_pass_s_per_km"].as_f64().unwrap() > 0.0);

    // Settling an open slot is refused.
    let r = app
        .post(
            "/api/v1/admin/settlements",
            Some(&admin),
            json!({"zone": "Z1", "start": start.to_rfc3339()}),
        )
        .await;
    assert_problem(&r, 409, Some("start"));

    // During the hour, the controller detects everyone.
    app.set_clock(start + chrono::Duration::minutes(30));
    let d = app
        .post(
            "/api/v1/admin/devices",
            Some(&admin),
            json!({"name": "Z1 signals", "zones": ["Z1"]}),
        )
        .await;
    let dt = d.body["token"].as_str().unwrap().to_string();
    let feed = app
        .get(
            &format!(
                "/api/v1/controller/entitlements?zone=Z1&at={}",
                urlencode(&app.state.clock.now().to_rfc3339())
            ),
            Some(&dt),
        )
        .await;
    assert_eq!(feed.body["plates"], json!(["BUY0", "BUY1", "BUY2"]));
    let seen = app.state.clock.now().to_rfc3339();
    let dets: Vec<Value> = [
        "BUY0", "BUY1", "BUY2", "NOBUY1", "UNREG1", "UNREG2", "NOBUY1", "NOBUY2",
    ]
    .iter()
    .map(|p| json!({"plate": p, "zone": "Z1", "seen_at": seen}))
    .collect();
    let r = app
        .post(
            "/api/v1/controller/detections",
            Some(&dt),
            json!({"detections": dets}),
        )
        .await;
    assert_eq!(r.body["accepted"], 8);

    // After the hour: concurrent settlement attempts settle once.
    app.set_clock(start + chrono::Duration::minutes(61));
    let mut tasks = Vec::new();
    for _ in 0..6 {
        let (app, admin) = (app.clone(), admin.clone());
        tasks.push(tokio::spawn(async move {
            app.post(
                "/api/v1/admin/settlements",
                Some(&admin),
                json!({"zone": "Z1", "start": start.to_rfc3339()}),
            )
            .await
        }));
    }
    let mut created = Vec::new();
    let mut conflicts = 0;
    for t in tasks {
        let r = t.await.unwrap();
        match r.status {
            201 => created.push(r.body),
            409 => conflicts += 1,
            s => panic!("unexpected {s}: {}", r.body),
        }
    }
    assert_eq!((created.len(), conflicts), (1, 5));
    let s = &created[0];
    let revenue = 3 * price;
    assert_eq!(s["revenue_cents"].as_i64().unwrap(), revenue);
    let city = revenue / 4; // floor(revenue x 0.25)
    assert_eq!(s["city_cents"].as_i64().unwrap(), city);
    assert_eq!(s["pool_cents"].as_i64().unwrap(), revenue - city);
    assert_eq!(
        s["non_entitled_vehicles"], 4,
        "NOBUY1, NOBUY2, UNREG1, UNREG2 (distinct)"
    );
    assert_eq!(
        s["paid_cents"].as_i64().unwrap() + s["unclaimed_cents"].as_i64().unwrap(),
        revenue - city
    );
    // The worker does not settle it again.
    assert!(
        backend::domain::settlement::settle_due(&app.state.pool, app.state.clock.now())
            .await
            .unwrap()
            >= 1,
        "the other ended slots of the day get settled"
    );
    assert_eq!(app.count("SELECT count(*) FROM settlements WHERE zone = 'Z1' AND start_at = (SELECT min(start_at) + interval '8 hours' FROM slots WHERE zone = 'Z1')").await, 1);

    // NOBUY1 and NOBUY2's owner got exactly their two shares, once, in one ledger entry. Plates
    // in ascending order get the extra cents: NOBUY1 < NOBUY2 < UNREG1 < UNREG2.
    let pool = revenue - city;
    let shares = backend::domain::settlement::split_equal(pool, 4);
    assert_eq!(app.balance(&other).await, shares[0] + shares[1]);
    let statement = app.get("/api/v1/rebates", Some(&other)).await;
    let mut got: Vec<i64> = statement
        .body
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["amount_cents"].as_i64().unwrap())
        .collect();
    got.sort();
    let mut want = vec![shares[0], shares[1]];
    want.sort();
    assert_eq!(got, want);
    assert_eq!(
        app.count("SELECT count(*) FROM ledger_entries e JOIN accounts a ON a.id = e.account_id JOIN ledger_transactions t ON t.id = e.transaction_id WHERE t.kind = 'rebate' AND a.kind = 'driver_wallet'")
            .await,
        1
    );

    // The report reconciles: JSON totals, the ledger, and the CSV.
    let from = tomorrow.to_string();
    let to = (tomorrow + chrono::Duration::days(1)).to_string();
    let (fin, _) = app.quick_user(Role::Finance).await;
    let rep = app
        .get(
            &format!("/api/v1/admin/reports/payouts?from={from}&to={to}&zone=Z1"),
            Some(&fin),
        )
        .await;
    assert_eq!(rep.status, 200, "{}", rep.body);
    let t = &rep.body["totals"];
    assert_eq!(t["revenue_cents"].as_i64().unwrap(), revenue);
    assert_eq!(
        t["city_cents"].as_i64().unwrap() + t["pool_cents"].as_i64().unwrap(),
        revenue
    );
    assert_eq!(
        t["paid_cents"].as_i64().unwrap() + t["unclaimed_cents"].as_i64().unwrap(),
        t["pool_cents"].as_i64().unwrap()
    );
    assert_eq!(
        rep.body["ledger"]["reconciles"], true,
        "{}",
        rep.body["ledger"]
    );
    let csv = app
        .http
        .get(format!(
            "{}/api/v1/admin/reports/payouts?from={from}&to={to}&zone=Z1&format=csv",
            app.base
        ))
        .bearer_auth(&fin)
        .send()
        .await
        .unwrap();
    assert_eq!(
        csv.headers().get("content-type").unwrap(),
        "text/csv; charset=utf-8"
    );
    let text = csv.text().await.unwrap();
    let mut rdr = csv_reader(&text);
    let total = rdr.iter().find(|r| r[0] == "TOTAL").unwrap().clone();
    let dollars = |c: i64| format!("{}.{:02}", c / 100, c % 100);
    assert_eq!(total[2], dollars(revenue));
    assert_eq!(total[5], dollars(t["city_cents"].as_i64().unwrap()));
    assert_eq!(total[6], dollars(t["pool_cents"].as_i64().unwrap()));
    assert_eq!(total[12], "reconciles with the ledger");
    rdr.retain(|r| r[0] != "TOTAL" && r[0] != "zone");
    assert_eq!(rdr.len(), rep.body["rows"].as_array().unwrap().len());
    // Drivers cannot read reports.
    assert_problem(
        &app.get(
            &format!("/api/v1/admin/reports/payouts?from={from}&to={to}"),
            Some(&other),
        )
        .await,
        403,
        None,
    );
    assert_problem(
        &app.get(
            &format!("/api/v1/admin/reports/payouts?from={from}&to=nope"),
            Some(&fin),
        )
        .await,
        400,
        Some("to"),
    );

    // UNREG1 registers within 90 days: registering alone pays nothing (anyone could register
    // any plate); once an admin verifies the vehicle, its held share is paid to the owner.
    let (late, _) = app.quick_user(Role::Driver).await;
    let late_car = app.vehicle(&late, "unreg-1").await;
    assert_eq!(app.balance(&late).await, 0);
    app.verify(&admin, &late_car).await;
    assert_eq!(app.balance(&late).await, shares[2]);
    // Verifying again pays nothing more.
    app.verify(&admin, &late_car).await;
    assert_eq!(app.balance(&late).await, shares[2]);
    let st = app.get("/api/v1/rebates", Some(&late)).await;
    assert_eq!(st.body[0]["status"], "claimed");
    for b in &buyers {
        assert_eq!(app.balance(b).await, 50_000 - price);
    }
    // After 90 days, UNREG2's share reverts to the city.
    app.set_clock(start + chrono::Duration::days(91));
    let expired =
        backend::domain::settlement::expire_unclaimed(&app.state.pool, app.state.clock.now())
            .await
            .unwrap();
    assert_eq!(expired, shares[3]);
    assert_eq!(
        app.count("SELECT count(*) FROM rebates WHERE status = 'unclaimed'")
            .await,
        0
    );

    assert_eq!(app.ledger_audit().await, (0, 0));
}

fn csv_reader(text: &str) -> Vec<Vec<String>> {
    text.lines()
        .map(|l| {
            // The report's cells hold no commas except inside the quoted note column.
            let mut out = Vec::new();
            let mut cur = String::new();
            let mut quoted = false;
            for ch in l.chars() {
                match ch {
                    '"' => quoted = !quoted,
                    ',' if !quoted => out.push(std::mem::take(&mut cur)),
                    c => cur.push(c),
                }
            }
            out.push(cur);
            out
        })
        .collect()
}
