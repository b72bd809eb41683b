//! Priority levels for sale (issue 15, item 4): a zone policy with an express tier; the pricing
//! run publishes slots with two tiers; a quote with `"level": 2` buys an express pass at the
//! express price against the express capacity only; the level shows on the receipt, in the
//! entitlement feed and in the payout report.
use crate::helpers::*;
use crate::purchases::urlencode;
use backend::domain::Role;
use chrono::{DateTime, Utc};
use serde_json::{json, Value};

fn slot_at(slots: &Value, start: DateTime<Utc>) -> Value {
    slots
        .as_array()
        .unwrap()
        .iter()
        .find(|s| {
            s["start"]
                .as_str()
                .unwrap()
                .parse::<DateTime<Utc>>()
                .unwrap()
                == start
        })
        .unwrap()
        .clone()
}

#[tokio::test]
async fn an_express_tier_is_priced_published_sold_fed_and_reported_by_level() {
    let app = spawn_app().await;
    let admin = app.admin().await;
    app.zone(&admin, "Z1").await;
    app.zone(&admin, "Z2").await;
    let policy = |share: Value, weight: Value| {
        json!({"scenario": 1, "tau": 0.8, "target_gamma": 0.2, "city_share": 0.1, "peak_flow_veh_h": 300,
               "express_share": share, "express_weight": weight})
    };
    // Bad tiers are refused naming the field, and change nothing.
    for (body, field) in [
        (policy(json!(0.5), json!(3.0)), "express_share"),
        (policy(json!(-0.1), json!(3.0)), "express_share"),
        (policy(json!(0.05), json!(0.5)), "express_weight"),
        (policy(json!(0.05), json!(11)), "express_weight"),
    ] {
        let r = app
            .put("/api/v1/admin/zones/Z1/policy", Some(&admin), body)
            .await;
        assert_problem(&r, 422, Some(field));
    }
    assert_eq!(app.count("SELECT count(*) FROM zone_policies").await, 0);
    let r = app
        .put(
            "/api/v1/admin/zones/Z1/policy",
            Some(&admin),
            policy(json!(0.05), json!(3.0)),
        )
        .await;
    assert_eq!(r.status, 200, "{}", r.body);
    assert_eq!(r.body["express_share"], 0.05);
    assert_eq!(r.body["express_weight"], 3.0);

    // The pricing run: every selling hour of Z1 has two tiers, priced together.
    let tz = app.state.config.city_tz;
    let tomorrow = tz.date_of(app.state.clock.now()) + chrono::Duration::days(1);
    let run = app
        .post(
            "/api/v1/admin/pricing-runs",
            Some(&admin),
            json!({"date": tomorrow.to_string(), "zones": ["Z1"]}),
        )
        .await;
    assert_eq!(run.status, 201, "{}", run.body);
    let mut two_tier_hours = 0;
    for s in run.body["slots"].as_array().unwrap() {
        let tiers = s["tiers"].as_array().unwrap();
        if s["capacity"].as_i64().unwrap() == 0 {
            continue;
        }
        assert_eq!(tiers.len(), 2, "{s}");
        two_tier_hours += 1;
        let (std, exp) = (&tiers[0], &tiers[1]);
        assert_eq!(
            (std["level"].as_i64(), exp["level"].as_i64()),
            (Some(1), Some(2))
        );
        assert_eq!(exp["name"], "express");
        assert_eq!(
            std["price_cents"], s["price_cents"],
            "the slot's price is level 1's"
        );
        assert_eq!(
            std["capacity"], s["capacity"],
            "the slot's capacity is level 1's"
        );
        let trips = s["trips_per_h"].as_f64().unwrap();
        assert_eq!(
            exp["capacity"].as_i64().unwrap(),
            (0.05 * trips + 1e-9).floor() as i64
        );
        assert!(
            exp["price_cents"].as_i64().unwrap() > std["price_cents"].as_i64().unwrap(),
            "{s}"
        );
        assert!(
            exp["d_s_per_km"].as_f64().unwrap() < std["d_s_per_km"].as_f64().unwrap(),
            "{s}"
        );
        assert_eq!(
            s["expected_revenue_cents"].as_i64().unwrap(),
            std["expected_revenue_cents"].as_i64().unwrap()
                + exp["expected_revenue_cents"].as_i64().unwrap()
        );
    }
    assert!(two_tier_hours >= 20, "{two_tier_hours}");
    // The express delays were simulated by grid_sim once and cached beside the one-tier table.
    assert_eq!(
        app.count("SELECT count(*) FROM delay_tables WHERE params->>'kind' = 'tiers'")
            .await,
        1
    );
    let run_id = run.body["id"].as_str().unwrap();
    let p = app
        .post(
            &format!("/api/v1/admin/pricing-runs/{run_id}/publish"),
            Some(&admin),
            json!({}),
        )
        .await;
    assert_eq!(p.status, 200, "{}", p.body);

    // 08:00 in the city's local time (its hourly flows are local hours).
    let start = tz.slot_at(tomorrow, 8).unwrap();
    let slots_path = format!("/api/v1/zones/Z1/slots?date={tomorrow}");
    let slot = slot_at(&app.get(&slots_path, None).await.body, start);
    let tiers = slot["tiers"].as_array().unwrap().clone();
    assert_eq!(tiers.len(), 2, "{slot}");
    for t in &tiers {
        let keys: Vec<&str> = t.as_object().unwrap().keys().map(|k| k.as_str()).collect();
        for k in [
            "level",
            "name",
            "price_cents",
            "capacity",
            "sold",
            "available",
        ] {
            assert!(keys.contains(&k), "{t}");
        }
    }
    assert_eq!(tiers[0]["price_cents"], slot["price_cents"]);
    assert_eq!(tiers[0]["capacity"], slot["capacity"]);
    let express_price = tiers[1]["price_cents"].as_i64().unwrap();
    let express_cap = tiers[1]["capacity"].as_i64().unwrap();
    let standard_price = slot["price_cents"].as_i64().unwrap();
    assert!(express_cap >= 2, "{slot}");
    assert_eq!(tiers[1]["available"].as_i64().unwrap(), express_cap);

    // Bad levels: 3, and 2 where the zone-hour does not sell it: 422 naming `level`, nothing held.
    let (driver, _) = app.quick_user(Role::Driver).await;
    let v = app.vehicle(&driver, "EXP1").await;
    app.top_up(&driver, 50_000).await;
    let quote = |zone: &str, level: Value| json!({"zone": zone, "start": start.to_rfc3339(), "vehicle_id": v, "level": level});
    let r = app
        .post("/api/v1/quotes", Some(&driver), quote("Z1", json!(3)))
        .await;
    assert_problem(&r, 422, Some("level"));
    app.slot(&admin, "Z2", start, 120, 10).await;
    let r = app
        .post("/api/v1/quotes", Some(&driver), quote("Z2", json!(2)))
        .await;
    assert_problem(&r, 422, Some("level"));
    assert_eq!(app.count("SELECT count(*) FROM quotes").await, 0);

    // An express quote and purchase: the express price, the express capacity only.
    let q = app
        .post("/api/v1/quotes", Some(&driver), quote("Z1", json!(2)))
        .await;
    assert_eq!(q.status, 201, "{}", q.body);
    assert_eq!(q.body["level"], 2);
    assert_eq!(q.body["price_cents"].as_i64().unwrap(), express_price);
    let b = app
        .buy(&driver, q.body["id"].as_str().unwrap(), "express-1")
        .await;
    assert_eq!(b.status, 201, "{}", b.body);
    assert_eq!(b.body["level"], 2);
    assert_eq!(b.body["price_cents"].as_i64().unwrap(), express_price);
    assert_eq!(app.balance(&driver).await, 50_000 - express_price);
    let slot_after = slot_at(&app.get(&slots_path, None).await.body, start);
    assert_eq!(slot_after["sold"], 0, "level 1 is untouched: {slot_after}");
    assert_eq!(slot_after["available"], slot["available"]);
    assert_eq!(slot_after["tiers"][1]["sold"], 1);
    assert_eq!(
        slot_after["tiers"][1]["available"].as_i64().unwrap(),
        express_cap - 1
    );
    // The receipt carries the level.
    let pass_id = b.body["id"].as_str().unwrap();
    let passes = app.get("/api/v1/passes", Some(&driver)).await;
    let mine = passes
        .body
        .as_array()
        .unwrap()
        .iter()
        .find(|p| p["id"] == pass_id)
        .unwrap()
        .clone();
    assert_eq!(mine["level"], 2);
    // A pass bought alone names no route.
    assert!(mine.get("route_id").is_none(), "{mine}");

    // A standard buyer beside it, and an express pass bought then cancelled (its unit returns).
    let (std_driver, _) = app.quick_user(Role::Driver).await;
    let sv = app.vehicle(&std_driver, "STD1").await;
    app.top_up(&std_driver, 50_000).await;
    let q = app.quote(&std_driver, "Z1", start, &sv).await;
    assert_eq!(
        (q.status, q.body["level"].as_i64()),
        (201, Some(1)),
        "{}",
        q.body
    );
    assert_eq!(q.body["price_cents"].as_i64().unwrap(), standard_price);
    let b = app
        .buy(&std_driver, q.body["id"].as_str().unwrap(), "std-1")
        .await;
    assert_eq!(b.status, 201, "{}", b.body);
    let (c_driver, _) = app.quick_user(Role::Driver).await;
    let cv = app.vehicle(&c_driver, "EXP2").await;
    app.top_up(&c_driver, 50_000).await;
    let q = app
        .post(
            "/api/v1/quotes",
            Some(&c_driver),
            json!({"zone": "Z1", "start": start.to_rfc3339(), "vehicle_id": cv, "level": 2}),
        )
        .await;
    let b = app
        .buy(&c_driver, q.body["id"].as_str().unwrap(), "exp-2")
        .await;
    assert_eq!(b.status, 201, "{}", b.body);
    let r = app
        .post(
            &format!("/api/v1/passes/{}/cancel", b.body["id"].as_str().unwrap()),
            Some(&c_driver),
            json!({}),
        )
        .await;
    assert_eq!(r.status, 200, "{}", r.body);
    let slot_after = slot_at(&app.get(&slots_path, None).await.body, start);
    assert_eq!(slot_after["sold"], 1);
    assert_eq!(slot_after["tiers"][1]["sold"], 1);
    assert_eq!(app.balance(&c_driver).await, 50_000);

    // The entitlement feed: each plate with its level.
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
    assert_eq!(feed.status, 200, "{}", feed.body);
    assert_eq!(feed.body["plates"], json!(["EXP1", "STD1"]));
    let levels: Vec<(String, String, u64)> = feed.body["entries"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| {
            (
                e["plate"].as_str().unwrap().to_string(),
                e["source"].as_str().unwrap().to_string(),
                e["level"].as_u64().unwrap(),
            )
        })
        .collect();
    assert_eq!(
        levels,
        vec![
            ("EXP1".to_string(), "pass".to_string(), 2),
            ("STD1".to_string(), "pass".to_string(), 1)
        ],
        "{}",
        feed.body
    );

    // Settled: the payout report's levels.
    app.set_clock(start + chrono::Duration::minutes(61));
    let s = app
        .post(
            "/api/v1/admin/settlements",
            Some(&admin),
            json!({"zone": "Z1", "start": start.to_rfc3339()}),
        )
        .await;
    assert_eq!(s.status, 201, "{}", s.body);
    assert_eq!(
        s.body["revenue_cents"].as_i64().unwrap(),
        express_price + standard_price
    );
    let rep = app
        .get(
            &format!(
                "/api/v1/admin/reports/payouts?from={tomorrow}&to={}&zone=Z1",
                tomorrow + chrono::Duration::days(1)
            ),
            Some(&admin),
        )
        .await;
    assert_eq!(rep.status, 200, "{}", rep.body);
    let levels: Vec<(i64, i64, i64)> = rep.body["levels"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|l| {
            l["start"]
                .as_str()
                .unwrap()
                .parse::<DateTime<Utc>>()
                .unwrap()
                == start
        })
        .map(|l| {
            (
                l["level"].as_i64().unwrap(),
                l["passes"].as_i64().unwrap(),
                l["revenue_cents"].as_i64().unwrap(),
            )
        })
        .collect();
    assert_eq!(levels, vec![(1, 1, standard_price), (2, 1, express_price)]);
    assert_eq!(rep.body["ledger"]["reconciles"], true);
    // The CSV carries the express passes and revenue of each zone-hour (two last columns).
    let csv = app
        .http
        .get(format!(
            "{}/api/v1/admin/reports/payouts?from={tomorrow}&to={}&zone=Z1&format=csv",
            app.base,
            tomorrow + chrono::Duration::days(1)
        ))
        .bearer_auth(&admin)
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |name: &str| {
        header
            .iter()
            .position(|h| *h == name)
            .unwrap_or_else(|| panic!("no column {name}: {header:?}"))
    };
    let dollars = |c: i64| format!("{}.{:02}", c / 100, c % 100);
    let row: Vec<&str> = lines
        .find(|l| l.contains(&start.to_rfc3339()))
        .unwrap_or_else(|| panic!("{csv}"))
        .split(',')
        .collect();
    assert_eq!(row[col("express_passes")], "1", "{row:?}");
    assert_eq!(
        row[col("express_revenue_usd")],
        dollars(express_price),
        "{row:?}"
    );
    assert_eq!(app.ledger_audit().await, (0, 0));
}

/// The express capacity is its own: once its one unit is sold, a second express quote is sold
/// out (409) while the standard tier still sells; the standard tier's sales leave express alone.
#[tokio::test]
async fn a_sold_out_express_tier_leaves_the_standard_tier_on_sale() {
    let app = spawn_app().await;
    let admin = app.admin().await;
    app.zone(&admin, "Z1").await;
    // 08:00 has 2 veh/h per entrance: 24 trips, 4 standard passes, 1 express pass.
    let mut flows = vec![Value::Null; 24];
    flows[8] = json!(2.0);
    let r = app
        .put(
            "/api/v1/admin/zones/Z1/policy",
            Some(&admin),
            json!({"scenario": 1, "tau": 0.8, "target_gamma": 0.2, "city_share": 0.1, "peak_flow_veh_h": 300,
                   "hourly_flow_veh_h": flows, "express_share": 0.05, "express_weight": 2}),
        )
        .await;
    assert_eq!(r.status, 200, "{}", r.body);
    let tz = app.state.config.city_tz;
    let tomorrow = tz.date_of(app.state.clock.now()) + chrono::Duration::days(1);
    let run = app
        .post(
            "/api/v1/admin/pricing-runs",
            Some(&admin),
            json!({"date": tomorrow.to_string(), "zones": ["Z1"]}),
        )
        .await;
    assert_eq!(run.status, 201, "{}", run.body);
    let run_id = run.body["id"].as_str().unwrap();
    let p = app
        .post(
            &format!("/api/v1/admin/pricing-runs/{run_id}/publish"),
            Some(&admin),
            json!({}),
        )
        .await;
    assert_eq!(p.status, 200, "{}", p.body);
    // 08:00 in the city's local time (its hourly flows are local hours).
    let start = tz.slot_at(tomorrow, 8).unwrap();
    let slots_path = format!("/api/v1/zones/Z1/slots?date={tomorrow}");
    let slot = slot_at(&app.get(&slots_path, None).await.body, start);
    assert_eq!(slot["capacity"], 4, "{slot}");
    assert_eq!(slot["tiers"][1]["capacity"], 1, "{slot}");

    let mut drivers = Vec::new();
    for i in 0..3 {
        let (t, _) = app.quick_user(Role::Driver).await;
        let v = app.vehicle(&t, &format!("CAR{i}")).await;
        app.top_up(&t, 50_000).await;
        drivers.push((t, v));
    }
    let express = |i: usize| json!({"zone": "Z1", "start": start.to_rfc3339(), "vehicle_id": drivers[i].1, "level": 2});
    let q = app
        .post("/api/v1/quotes", Some(&drivers[0].0), express(0))
        .await;
    assert_eq!(q.status, 201, "{}", q.body);
    let b = app
        .buy(&drivers[0].0, q.body["id"].as_str().unwrap(), "x0")
        .await;
    assert_eq!(b.status, 201, "{}", b.body);
    let r = app
        .post("/api/v1/quotes", Some(&drivers[1].0), express(1))
        .await;
    assert_problem(&r, 409, None);
    assert_eq!(
        r.body["type"].as_str().unwrap().rsplit('/').next(),
        Some("sold-out")
    );
    // The standard tier still sells, at its own price.
    for (i, key) in [(1, "s1"), (2, "s2")] {
        let q = app.quote(&drivers[i].0, "Z1", start, &drivers[i].1).await;
        assert_eq!(q.status, 201, "{}", q.body);
        assert_eq!(q.body["price_cents"], slot["price_cents"]);
        let b = app
            .buy(&drivers[i].0, q.body["id"].as_str().unwrap(), key)
            .await;
        assert_eq!(b.status, 201, "{}", b.body);
    }
    let slot = slot_at(&app.get(&slots_path, None).await.body, start);
    assert_eq!(
        (slot["sold"].as_i64(), slot["available"].as_i64()),
        (Some(2), Some(2))
    );
    assert_eq!(
        (
            slot["tiers"][1]["sold"].as_i64(),
            slot["tiers"][1]["available"].as_i64()
        ),
        (Some(1), Some(0))
    );
    assert_eq!(
        app.count("SELECT count(*) FROM passes WHERE level = 2")
            .await,
        1
    );
}
