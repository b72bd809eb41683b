//! Route passes (issue 16, item 2): one quote for the zones of a trip, held all or none; one
//! purchase in one ledger transaction; one refund for the whole route.

use crate::helpers::*;
use backend::domain::Role;
use chrono::{DateTime, Duration, Utc};
use serde_json::{json, Value};

const ZONES: [&str; 3] = ["UWS", "MTW", "MTC"];

/// Three zones with a slot each at `start` (prices 300, 400, 500 cents; the given capacity).
async fn city(app: &TestApp, start: DateTime<Utc>, capacity: i32) -> String {
    let admin = app.admin().await;
    for (i, z) in ZONES.iter().enumerate() {
        app.zone(&admin, z).await;
        app.slot(&admin, z, start, 300 + 100 * i as i64, capacity)
            .await;
    }
    admin
}

async fn driver(app: &TestApp, plate: &str, money: i64) -> (String, String, uuid::Uuid) {
    let (token, id) = app.quick_user(Role::Driver).await;
    let v = app.vehicle(&token, plate).await;
    if money > 0 {
        app.top_up(&token, money).await;
    }
    (token, v, id)
}

async fn route_quote(
    app: &TestApp,
    token: &str,
    zones: &[&str],
    start: DateTime<Utc>,
    vehicle: &str,
) -> Resp {
    app.post(
        "/api/v1/quotes",
        Some(token),
        json!({"zones": zones, "start": start.to_rfc3339(), "vehicle_id": vehicle}),
    )
    .await
}

/// (sold, held) of each of the three zones at `start`.
async fn counters(app: &TestApp, start: DateTime<Utc>) -> Vec<(i32, i32)> {
    let mut out = Vec::new();
    for z in ZONES {
        let r: (i32, i32) =
            sqlx::query_as("SELECT sold, held FROM slots WHERE zone = $1 AND start_at = $2")
                .bind(z)
                .bind(start)
                .fetch_one(&app.state.pool)
                .await
                .unwrap();
        out.push(r);
    }
    out
}

/// The raw bytes of a purchase's answer (for byte-for-byte replays).
async fn buy_raw(app: &TestApp, token: &str, body: &Value, key: &str) -> (u16, String) {
    let r = app
        .http
        .post(format!("{}/api/v1/passes", app.base))
        .bearer_auth(token)
        .header("Idempotency-Key", key)
        .json(body)
        .send()
        .await
        .unwrap();
    (r.status().as_u16(), r.text().await.unwrap())
}

#[tokio::test]
async fn a_route_with_one_sold_out_zone_holds_and_buys_nothing_and_names_the_zone() {
    let app = spawn_app().await;
    let start = hour_from_now(&app, 2);
    let admin = city(&app, start, 5).await;
    // MTC sold out: capacity 1, bought by someone else.
    app.slot(&admin, "MTC", start, 500, 1).await;
    let (other, ov, _) = driver(&app, "OTHER1", 1000).await;
    let q = app.quote(&other, "MTC", start, &ov).await;
    assert_eq!(q.status, 201, "{}", q.body);
    let p = app
        .buy(&other, q.body["id"].as_str().unwrap(), "other-1")
        .await;
    assert_eq!(p.status, 201, "{}", p.body);

    let (token, v, _) = driver(&app, "ROUTE1", 5000).await;
    let before = counters(&app, start).await;
    let r = route_quote(&app, &token, &ZONES, start, &v).await;
    assert_problem(&r, 409, Some("zones"));
    assert!(r.body["type"].as_str().unwrap().ends_with("/sold-out"));
    assert_eq!(r.body["zones"], json!(["MTC"]), "{}", r.body);
    let detail = r.body["detail"].as_str().unwrap();
    assert!(
        detail.contains("MTC") && !detail.contains("UWS:"),
        "{detail}"
    );
    // Nothing held anywhere, no quote, no money moved.
    assert_eq!(counters(&app, start).await, before);
    assert_eq!(
        app.count("SELECT count(*) FROM route_quotes").await,
        0,
        "no route quote"
    );
    assert_eq!(
        app.count("SELECT count(*) FROM quotes WHERE route_quote_id IS NOT NULL")
            .await,
        0
    );
    assert_eq!(app.balance(&token).await, 5000);

    // Two refusing zones are both named (not on sale and sold out).
    let tomorrow = start + Duration::hours(1);
    for z in ["UWS", "MTW"] {
        app.slot(&admin, z, tomorrow, 300, 5).await;
    }
    let r = app
        .put(
            &format!("/api/v1/admin/zones/MTW/slots/{}", tomorrow.to_rfc3339()),
            Some(&admin),
            json!({"price_cents": 300, "capacity": 5, "tau": 0.8, "status": "draft"}),
        )
        .await;
    assert_eq!(r.status, 200, "{}", r.body);
    let r = route_quote(&app, &token, &["UWS", "MTW"], tomorrow, &v).await;
    assert_problem(&r, 409, Some("zones"));
    assert_eq!(r.body["zones"], json!(["MTW"]), "{}", r.body);
    assert!(r.body["type"].as_str().unwrap().ends_with("/not-on-sale"));
    // A zone without a slot that hour: 404 naming it.
    let later = start + Duration::hours(5);
    app.slot(&admin, "UWS", later, 300, 5).await;
    let r = route_quote(&app, &token, &["UWS", "MTC"], later, &v).await;
    assert_problem(&r, 404, Some("zones"));
    assert_eq!(r.body["zones"], json!(["MTC"]), "{}", r.body);
    assert_eq!(app.count("SELECT count(*) FROM route_quotes").await, 0);
}

#[tokio::test]
async fn buying_a_route_buys_every_zone_in_one_ledger_transaction_and_replays_byte_for_byte() {
    let app = spawn_app().await;
    let start = hour_from_now(&app, 2);
    city(&app, start, 5).await;
    let (token, v, user) = driver(&app, "ROUTE2", 2000).await;
    let q = route_quote(&app, &token, &ZONES, start, &v).await;
    assert_eq!(q.status, 201, "{}", q.body);
    let b = &q.body;
    assert_eq!(b["total_cents"], 1200);
    assert_eq!(b["zones"], json!(ZONES));
    assert_eq!(b["plate"], "ROUTE2");
    assert_eq!(b["vehicle_id"], v.as_str());
    let items = b["items"].as_array().unwrap();
    assert_eq!(items.len(), 3);
    for (i, z) in ZONES.iter().enumerate() {
        assert_eq!(items[i]["zone"], *z);
        assert_eq!(items[i]["price_cents"], 300 + 100 * i as i64);
        assert_eq!(items[i]["held"], true);
    }
    assert_eq!(counters(&app, start).await, vec![(0, 1); 3]);
    let qid = b["id"].as_str().unwrap().to_string();

    let txs_before = app.count("SELECT count(*) FROM ledger_transactions").await;
    let body = json!({"quote_id": qid});
    let (st, first) = buy_raw(&app, &token, &body, "route-key").await;
    assert_eq!(st, 201, "{first}");
    let r: Value = serde_json::from_str(&first).unwrap();
    assert_eq!(r["route_id"], qid.as_str());
    assert_eq!(r["total_cents"], 1200);
    let passes = r["passes"].as_array().unwrap();
    assert_eq!(passes.len(), 3);
    for (i, z) in ZONES.iter().enumerate() {
        assert_eq!(passes[i]["zone"], *z);
        assert_eq!(passes[i]["status"], "active");
        assert_eq!(passes[i]["plate"], "ROUTE2");
        assert_eq!(passes[i]["route_id"], qid.as_str());
    }
    // One ledger transaction, balanced, for the whole route; the wallet paid the total.
    assert_eq!(
        app.count("SELECT count(*) FROM ledger_transactions").await,
        txs_before + 1
    );
    assert_eq!(
        app.count("SELECT count(DISTINCT purchase_transaction) FROM passes")
            .await,
        1
    );
    let tx_sum = app
        .count("SELECT COALESCE(SUM(e.amount_cents), 0)::bigint FROM ledger_entries e JOIN passes p ON p.purchase_transaction = e.transaction_id WHERE p.zone = 'MTC'")
        .await;
    assert_eq!(tx_sum, 0);
    assert_eq!(
        app.count("SELECT count(*) FROM ledger_entries e JOIN passes p ON p.purchase_transaction = e.transaction_id WHERE p.zone = 'MTC'")
            .await,
        2
    );
    assert_eq!(app.balance(&token).await, 2000 - 1200);
    assert_eq!(app.ledger_audit().await, (0, 0));
    assert_eq!(counters(&app, start).await, vec![(1, 0); 3]);

    // Replays: the same bytes, nothing more bought.
    let (st, again) = buy_raw(&app, &token, &body, "route-key").await;
    assert_eq!((st, again.as_str()), (201, first.as_str()));
    let h = app.buy(&token, &qid, "route-key").await;
    assert_eq!(h.headers.get("idempotent-replayed").unwrap(), "true");
    // The same key with another body: 422; a new key on a used quote: 409.
    let r = app
        .buy(&token, &uuid::Uuid::new_v4().to_string(), "route-key")
        .await;
    assert_problem(&r, 422, Some("Idempotency-Key"));
    let r = app.buy(&token, &qid, "another-key").await;
    assert_problem(&r, 409, None);
    assert!(r.body["type"].as_str().unwrap().ends_with("/quote-used"));
    assert_eq!(app.count("SELECT count(*) FROM passes").await, 3);
    assert_eq!(app.balance(&token).await, 800);

    // The route is readable; another driver's id is a 404.
    let g = app
        .get(&format!("/api/v1/routes/{qid}"), Some(&token))
        .await;
    assert_eq!(g.status, 200, "{}", g.body);
    assert_eq!(g.body, serde_json::from_str::<Value>(&first).unwrap());
    let (stranger, _, _) = driver(&app, "STRANGE1", 0).await;
    let g = app
        .get(&format!("/api/v1/routes/{qid}"), Some(&stranger))
        .await;
    assert_problem(&g, 404, None);

    // The driver's pass list names the route of each of its passes.
    let list = app.get("/api/v1/passes", Some(&token)).await;
    assert_eq!(list.status, 200, "{}", list.body);
    let listed = list.body.as_array().unwrap();
    assert_eq!(listed.len(), 3);
    assert!(
        listed.iter().all(|p| p["route_id"] == qid.as_str()),
        "{}",
        list.body
    );

    // The entitlement feed's source and the statement see three ordinary passes.
    assert_eq!(
        app.count(&format!("SELECT count(*) FROM passes WHERE user_id = '{user}' AND status = 'active' AND plate = 'ROUTE2'"))
            .await,
        3
    );
    let month = app
        .state
        .config
        .city_tz
        .date_of(app.state.clock.now())
        .format("%Y-%m")
        .to_string();
    let s = app
        .get(&format!("/api/v1/statements/{month}"), Some(&token))
        .await;
    assert_eq!(s.status, 200, "{}", s.body);
    assert_eq!(s.body["passes_bought"], 3, "{}", s.body);
    assert_eq!(s.body["passes_paid_cents"], 1200, "{}", s.body);
    assert_eq!(s.body["records"]["reconciles"], true, "{}", s.body);
}

#[tokio::test]
async fn forged_late_and_short_route_purchases_change_nothing() {
    let app = spawn_app().await;
    let start = hour_from_now(&app, 2);
    city(&app, start, 5).await;
    let (token, v, _) = driver(&app, "SHORT1", 1000).await;
    let q = route_quote(&app, &token, &ZONES, start, &v).await;
    assert_eq!(q.status, 201, "{}", q.body);
    let qid = q.body["id"].as_str().unwrap().to_string();
    let txs = app.count("SELECT count(*) FROM ledger_transactions").await;

    // A short wallet: 402, nothing bought, the units stay held for the quote.
    let r = app.buy(&token, &qid, "short-1").await;
    assert_problem(&r, 402, None);
    assert_eq!(app.count("SELECT count(*) FROM passes").await, 0);
    assert_eq!(counters(&app, start).await, vec![(0, 1); 3]);
    assert_eq!(app.balance(&token).await, 1000);
    assert_eq!(
        app.count("SELECT count(*) FROM ledger_transactions").await,
        txs
    );
    assert_eq!(app.count("SELECT count(*) FROM idempotency_keys").await, 0);

    // Another driver's route quote id: 404, nothing changes.
    let (thief, _, _) = driver(&app, "THIEF1", 5000).await;
    let r = app.buy(&thief, &qid, "thief-1").await;
    assert_problem(&r, 404, Some("quote_id"));
    assert_eq!(app.balance(&thief).await, 5000);
    assert_eq!(app.count("SELECT count(*) FROM passes").await, 0);

    // After a top-up the same key buys it.
    app.top_up(&token, 500).await;
    let r = app.buy(&token, &qid, "short-1").await;
    assert_eq!(r.status, 201, "{}", r.body);
    assert_eq!(app.balance(&token).await, 300);

    // An expired route quote: 410, nothing held or bought; the expiry sweep frees its units.
    let (late, lv, _) = driver(&app, "LATE1", 5000).await;
    let q = route_quote(&app, &late, &["UWS", "MTC"], start, &lv).await;
    assert_eq!(q.status, 201, "{}", q.body);
    assert_eq!(counters(&app, start).await, vec![(1, 1), (1, 0), (1, 1)]);
    app.set_clock(app.state.clock.now() + Duration::seconds(app.state.config.quote_ttl_s + 1));
    let r = app
        .buy(&late, q.body["id"].as_str().unwrap(), "late-1")
        .await;
    assert_problem(&r, 410, None);
    assert_eq!(app.balance(&late).await, 5000);
    let mut conn = app.state.pool.acquire().await.unwrap();
    backend::domain::quotes::release_expired(&mut conn, None, app.state.clock.now())
        .await
        .unwrap();
    assert_eq!(counters(&app, start).await, vec![(1, 0); 3]);
    assert_eq!(app.ledger_audit().await, (0, 0));
}

#[tokio::test]
async fn cancelling_a_route_before_its_hour_refunds_it_whole_and_frees_every_zone() {
    let app = spawn_app().await;
    let start = hour_from_now(&app, 2);
    city(&app, start, 5).await;
    let (token, v, _) = driver(&app, "CANCEL1", 3000).await;
    let q = route_quote(&app, &token, &ZONES, start, &v).await;
    let qid = q.body["id"].as_str().unwrap().to_string();
    let r = app.buy(&token, &qid, "c-1").await;
    assert_eq!(r.status, 201, "{}", r.body);
    assert_eq!(app.balance(&token).await, 1800);
    let one_pass = r.body["passes"][1]["id"].as_str().unwrap().to_string();
    let txs = app.count("SELECT count(*) FROM ledger_transactions").await;

    // Cancelling any one pass of the route cancels the route: one refund of the total.
    let c = app
        .post(
            &format!("/api/v1/passes/{one_pass}/cancel"),
            Some(&token),
            json!({}),
        )
        .await;
    assert_eq!(c.status, 200, "{}", c.body);
    assert_eq!(c.body["id"], one_pass.as_str());
    assert_eq!(c.body["status"], "cancelled");
    assert_eq!(
        app.count("SELECT count(*) FROM passes WHERE status = 'cancelled'")
            .await,
        3
    );
    assert_eq!(
        app.count("SELECT count(DISTINCT refund_transaction) FROM passes")
            .await,
        1
    );
    assert_eq!(
        app.count("SELECT count(*) FROM ledger_transactions").await,
        txs + 1
    );
    assert_eq!(app.balance(&token).await, 3000);
    assert_eq!(counters(&app, start).await, vec![(0, 0); 3]);
    assert_eq!(app.ledger_audit().await, (0, 0));
    // Again: already cancelled, nothing refunded twice.
    let again = app
        .post(
            &format!("/api/v1/routes/{qid}/cancel"),
            Some(&token),
            json!({}),
        )
        .await;
    assert_problem(&again, 409, None);
    assert_eq!(app.balance(&token).await, 3000);

    // A second route, cancelled after its start: refused, nothing changes.
    let q = route_quote(&app, &token, &["MTW", "MTC"], start, &v).await;
    assert_eq!(q.status, 201, "{}", q.body);
    let qid2 = q.body["id"].as_str().unwrap().to_string();
    let r = app.buy(&token, &qid2, "c-2").await;
    assert_eq!(r.status, 201, "{}", r.body);
    assert_eq!(app.balance(&token).await, 2100);
    // Another driver cannot cancel it.
    let (stranger, _, _) = driver(&app, "STRANGE2", 0).await;
    let s = app
        .post(
            &format!("/api/v1/routes/{qid2}/cancel"),
            Some(&stranger),
            json!({}),
        )
        .await;
    assert_problem(&s, 404, None);
    app.set_clock(start + Duration::minutes(5));
    let late = app
        .post(
            &format!("/api/v1/routes/{qid2}/cancel"),
            Some(&token),
            json!({}),
        )
        .await;
    assert_problem(&late, 409, None);
    assert!(late.body["type"]
        .as_str()
        .unwrap()
        .ends_with("/slot-started"));
    let p = r.body["passes"][0]["id"].as_str().unwrap();
    let late = app
        .post(
            &format!("/api/v1/passes/{p}/cancel"),
            Some(&token),
            json!({}),
        )
        .await;
    assert_problem(&late, 409, None);
    assert_eq!(app.balance(&token).await, 2100);
    assert_eq!(counters(&app, start).await, vec![(0, 0), (1, 0), (1, 0)]);
    assert_eq!(app.ledger_audit().await, (0, 0));
}

#[tokio::test]
async fn bad_route_bodies_are_422_naming_zones_and_change_nothing() {
    let app = spawn_app().await;
    let start = hour_from_now(&app, 2);
    city(&app, start, 5).await;
    let (token, v, _) = driver(&app, "BAD1", 1000).await;
    let s = start.to_rfc3339();
    let many: Vec<String> = (0..13).map(|i| format!("Z{i}")).collect();
    let cases = [
        json!({"zone": "UWS", "zones": ["UWS", "MTC"], "start": s, "vehicle_id": v}),
        json!({"zones": [], "start": s, "vehicle_id": v}),
        json!({"zones": ["UWS"], "start": s, "vehicle_id": v}),
        json!({"zones": ["UWS", "NOPE"], "start": s, "vehicle_id": v}),
        json!({"zones": ["UWS", "MTC", "uws"], "start": s, "vehicle_id": v}),
        json!({"zones": many, "start": s, "vehicle_id": v}),
        json!({"zones": ["UWS", "bad code!"], "start": s, "vehicle_id": v}),
        json!({"zones": "UWS", "start": s, "vehicle_id": v}),
    ];
    for body in cases {
        let r = app.post("/api/v1/quotes", Some(&token), body.clone()).await;
        assert_problem(&r, 422, Some("zones"));
        assert!(!r.body["detail"].as_str().unwrap().is_empty(), "{body}");
    }
    let r = route_quote(&app, &token, &["UWS", "NOPE"], start, &v).await;
    assert_eq!(r.body["zones"], json!(["NOPE"]), "{}", r.body);
    let r = app
        .post(
            "/api/v1/quotes",
            Some(&token),
            json!({"zones": ["UWS", 7], "start": s, "vehicle_id": v}),
        )
        .await;
    assert_eq!(r.status, 422, "{}", r.body);
    assert!(
        r.body["field"].as_str().unwrap().starts_with("zones"),
        "{}",
        r.body
    );
    // Neither zone nor zones: 422 naming zone. A level above 1: 422 naming level.
    let r = app
        .post(
            "/api/v1/quotes",
            Some(&token),
            json!({"start": s, "vehicle_id": v}),
        )
        .await;
    assert_problem(&r, 422, Some("zone"));
    let r = app
        .post(
            "/api/v1/quotes",
            Some(&token),
            json!({"zones": ["UWS", "MTC"], "start": s, "vehicle_id": v, "level": 2}),
        )
        .await;
    assert_problem(&r, 422, Some("level"));
    // Another driver's vehicle: 422 naming vehicle_id.
    let (other, ov, _) = driver(&app, "BAD2", 0).await;
    let _ = other;
    let r = route_quote(&app, &token, &["UWS", "MTC"], start, &ov).await;
    assert_problem(&r, 422, Some("vehicle_id"));
    assert_eq!(counters(&app, start).await, vec![(0, 0); 3]);
    assert_eq!(app.count("SELECT count(*) FROM quotes").await, 0);

    // A new route quote replaces the vehicle's open one (its units go back).
    let a = route_quote(&app, &token, &ZONES, start, &v).await;
    assert_eq!(a.status, 201, "{}", a.body);
    let b = route_quote(&app, &token, &["UWS", "MTW"], start, &v).await;
    assert_eq!(b.status, 201, "{}", b.body);
    assert_eq!(counters(&app, start).await, vec![(0, 1), (0, 1), (0, 0)]);
    let r = app.buy(&token, a.body["id"].as_str().unwrap(), "k-a").await;
    assert_problem(&r, 410, None);
    // A single quote of one of the route's zones is refused no more than before: it replaces
    // that zone's unit, and the route can no longer be bought whole.
    let single = app.quote(&token, "MTW", start, &v).await;
    assert_eq!(single.status, 201, "{}", single.body);
    let r = app.buy(&token, b.body["id"].as_str().unwrap(), "k-b").await;
    assert_problem(&r, 410, None);
    assert_eq!(app.count("SELECT count(*) FROM passes").await, 0);
    assert_eq!(app.balance(&token).await, 1000);
}

#[tokio::test]
async fn two_hundred_concurrent_route_buyers_never_oversell_any_zone() {
    let app = spawn_app().await;
    let start = hour_from_now(&app, 2);
    let admin = city(&app, start, 50).await;
    // One granted plate in MTW: that slot sells at most 49.
    let g = app
        .post(
            "/api/v1/admin/grants",
            Some(&admin),
            json!({"plate": "BUS1", "kind": "transit", "zones": ["MTW"], "from": start.to_rfc3339(), "to": (start + Duration::hours(1)).to_rfc3339(), "level": 1}),
        )
        .await;
    assert_eq!(g.status, 201, "{}", g.body);
    let routes: [&[&str]; 4] = [
        &["UWS", "MTW", "MTC"],
        &["UWS", "MTW"],
        &["MTW", "MTC"],
        &["MTC", "UWS"],
    ];
    let mut buyers = Vec::new();
    for i in 0..200 {
        let (token, _) = app.quick_user(Role::Driver).await;
        let vehicle = app.vehicle(&token, &format!("RT{i:04}")).await;
        app.top_up(&token, 5000).await;
        buyers.push((token, vehicle, routes[i % routes.len()]));
    }
    let app = std::sync::Arc::new(app);
    let mut tasks = Vec::new();
    for (i, (token, vehicle, zones)) in buyers.into_iter().enumerate() {
        let app = app.clone();
        tasks.push(tokio::spawn(async move {
            // A 503 (the pool saturated on a loaded machine; it changes nothing and says
            // `Retry-After: 1`) is retried as a client does: the purchase with the same key.
            let mut q = route_quote(&app, &token, zones, start, &vehicle).await;
            for _ in 0..30 {
                if q.status != 503 {
                    break;
                }
                tokio::time::sleep(std::time::Duration::from_secs(1)).await;
                q = route_quote(&app, &token, zones, start, &vehicle).await;
            }
            if q.status != 201 {
                return (q.status, q.body, zones);
            }
            let qid = q.body["id"].as_str().unwrap().to_string();
            let mut p = app.buy(&token, &qid, &format!("rk{i}")).await;
            for _ in 0..30 {
                if p.status != 503 {
                    break;
                }
                tokio::time::sleep(std::time::Duration::from_secs(1)).await;
                p = app.buy(&token, &qid, &format!("rk{i}")).await;
            }
            (p.status, p.body, zones)
        }));
    }
    let mut bought = std::collections::HashMap::<&str, i64>::new();
    let mut created = 0;
    let mut refused = 0;
    for t in tasks {
        let (status, body, zones) = t.await.unwrap();
        match status {
            201 => {
                created += 1;
                let passes = body["passes"].as_array().unwrap();
                assert_eq!(passes.len(), zones.len(), "{body}");
                for (p, z) in passes.iter().zip(zones) {
                    assert_eq!(p["zone"], *z);
                    *bought.entry(z).or_default() += 1;
                }
            }
            409 => {
                refused += 1;
                assert!(
                    body["type"].as_str().unwrap().ends_with("/sold-out"),
                    "{body}"
                );
                assert!(!body["zones"].as_array().unwrap().is_empty(), "{body}");
            }
            other => panic!("unexpected answer {other} {body}"),
        }
    }
    assert!(
        created > 0 && refused > 0,
        "{created} bought, {refused} refused"
    );
    let mut full = 0;
    let rows: Vec<(String, i32, i32, i32, i32)> =
        sqlx::query_as("SELECT zone, capacity, granted, sold, held FROM slots WHERE start_at = $1")
            .bind(start)
            .fetch_all(&app.state.pool)
            .await
            .unwrap();
    for (zone, capacity, granted, sold, held) in rows {
        assert!(
            sold + held <= capacity - granted,
            "{zone}: sold {sold} + held {held} > {capacity} - {granted}"
        );
        assert_eq!(held, 0, "{zone}");
        if sold == capacity - granted {
            full += 1;
        }
        assert_eq!(
            sold as i64,
            *bought.get(zone.as_str()).unwrap_or(&0),
            "{zone}"
        );
        let active = app
            .count(&format!(
                "SELECT count(*) FROM passes WHERE zone = '{zone}' AND status = 'active'"
            ))
            .await;
        assert_eq!(active, sold as i64, "{zone}");
    }
    assert!(full > 0, "some zone sells out");
    // Every route bought is whole.
    assert_eq!(
        app.count("SELECT count(*) FROM (SELECT route_id FROM passes GROUP BY route_id HAVING count(*) <> (SELECT cardinality(zones) FROM route_quotes r WHERE r.id = route_id)) t")
            .await,
        0
    );
    assert_eq!(
        app.count("SELECT count(*) FROM ledger_transactions WHERE kind = 'purchase'")
            .await,
        created
    );
    assert_eq!(app.ledger_audit().await, (0, 0));
}

/// The value of a hidden form field in a page.
fn hidden(html: &str, name: &str) -> String {
    let at = html
        .find(&format!("name=\"{name}\" value=\""))
        .unwrap_or_else(|| panic!("{name} in {html}"));
    let rest = &html[at + name.len() + 15..];
    rest[..rest.find('"').unwrap()].to_string()
}

#[tokio::test]
async fn a_driver_buys_a_three_zone_route_from_the_page_and_sees_one_total() {
    let app = spawn_app().await;
    let start = hour_from_now(&app, 2);
    let admin = city(&app, start, 5).await;
    // Forecast savings of 100, 50 and 20 s/km: over 0.3 km each, 30 + 15 + 6 = 51 s.
    for (z, saving) in [("UWS", 100.0), ("MTW", 50.0), ("MTC", 20.0)] {
        sqlx::query("INSERT INTO slot_forecasts (zone, start_at, gamma, tau, entitled_s_per_km, non_entitled_s_per_km, without_pass_s_per_km, computed_at) VALUES ($1, $2, 0.1, 0.8, 60, 60 + $3, 80, now())")
            .bind(z)
            .bind(start)
            .bind(saving)
            .execute(&app.state.pool)
            .await
            .unwrap();
    }
    let (token, v, _) = driver(&app, "PAGE1", 2000).await;
    let tz = app.tz();
    let (date, hour) = (tz.date_of(start), tz.hour_of(start));

    // The picker: a labelled checkbox per zone, keyboard-reachable.
    let (st, html) = page(
        &app,
        &token,
        "GET",
        &format!("/routes?date={date}&hour={hour}"),
        &[],
    )
    .await;
    assert_eq!(st, 200, "{html}");
    for z in ZONES {
        assert!(
            html.contains(&format!(
                "<input type=\"checkbox\" name=\"zones\" value=\"{z}\" id=\"zone-{z}\""
            )),
            "{z}: {html}"
        );
        assert!(
            html.contains(&format!("<label class=\"route-cell\" for=\"zone-{z}\">")),
            "{html}"
        );
    }
    let start_s = hidden(&html, "start");
    assert_eq!(start_s.parse::<DateTime<Utc>>().unwrap(), start);

    let form = [
        ("zones", "UWS"),
        ("zones", "MTW"),
        ("zones", "MTC"),
        ("start", start_s.as_str()),
        ("vehicle_id", v.as_str()),
    ];
    let (st, loc) = page(&app, &token, "POST", "/routes/quote", &form).await;
    assert_eq!(st, 303, "{loc}");
    assert!(loc.starts_with("/routes/quotes/"), "{loc}");
    let quote_path = loc.split_whitespace().next().unwrap().to_string();
    let quote_path = &quote_path[..quote_path.find('<').unwrap_or(quote_path.len())];
    let (st, html) = page(&app, &token, "GET", quote_path, &[]).await;
    assert_eq!(st, 200, "{html}");
    assert!(html.contains("id=\"route-total\">$12.00<"), "{html}");
    assert!(html.contains("id=\"route-saved\">about 51 s<"), "{html}");
    assert!(html.contains("Buy the route for $12.00"), "{html}");
    let key = hidden(&html, "idempotency_key");

    let (st, loc) = page(
        &app,
        &token,
        "POST",
        &format!("{quote_path}/buy"),
        &[("idempotency_key", key.as_str())],
    )
    .await;
    assert_eq!(st, 303, "{loc}");
    let (st, html) = page(&app, &token, "GET", quote_path, &[]).await;
    assert_eq!(st, 200, "{html}");
    assert!(html.contains("Bought: 3 passes for $12.00."), "{html}");
    assert_eq!(app.balance(&token).await, 800);
    assert_eq!(
        app.count("SELECT count(*) FROM passes WHERE status = 'active'")
            .await,
        3
    );
    assert_eq!(
        app.count("SELECT count(*) FROM ledger_transactions WHERE kind = 'purchase'")
            .await,
        1
    );
    // A double submit of the same form buys once.
    let (st, _) = page(
        &app,
        &token,
        "POST",
        &format!("{quote_path}/buy"),
        &[("idempotency_key", key.as_str())],
    )
    .await;
    assert_eq!(st, 303);
    assert_eq!(app.balance(&token).await, 800);

    // A sold-out zone is named in the refusal on the page, and nothing is held.
    app.slot(&admin, "MTW", start, 400, 1).await;
    let (other, ov, _) = driver(&app, "PAGE2", 2000).await;
    let form = [
        ("zones", "UWS"),
        ("zones", "MTW"),
        ("start", start_s.as_str()),
        ("vehicle_id", ov.as_str()),
    ];
    let (st, html) = page(&app, &other, "POST", "/routes/quote", &form).await;
    assert_eq!(st, 409, "{html}");
    assert!(html.contains("role=\"alert\" id=\"form-error\""), "{html}");
    assert!(html.contains("zone(s) MTW"), "{html}");
    // The picked zones stay picked.
    assert!(
        html.contains("value=\"UWS\" id=\"zone-UWS\" checked"),
        "{html}"
    );
    assert_eq!(counters(&app, start).await, vec![(1, 0); 3]);

    // Cancelling from the page refunds the whole route.
    let route_id = quote_path.trim_start_matches("/routes/quotes/");
    let (st, _) = page(
        &app,
        &token,
        "POST",
        &format!("/routes/{route_id}/cancel"),
        &[],
    )
    .await;
    assert_eq!(st, 303);
    let (_, html) = page(&app, &token, "GET", quote_path, &[]).await;
    assert!(
        html.contains("This route was cancelled and $12.00 refunded"),
        "{html}"
    );
    assert_eq!(app.balance(&token).await, 2000);
    assert_eq!(app.ledger_audit().await, (0, 0));
    // The passes page names the whole route when one of its passes was cancelled.
    let pass_id = app.get("/api/v1/passes", Some(&token)).await.body[0]["id"]
        .as_str()
        .unwrap()
        .to_string();
    let (st, html) = page(
        &app,
        &token,
        "GET",
        &format!("/passes?cancelled={pass_id}"),
        &[],
    )
    .await;
    assert_eq!(st, 200);
    assert!(
        html.contains("Route through UWS, MTW, MTC on") && html.contains("$12.00 was refunded"),
        "{html}"
    );
}

#[tokio::test]
async fn the_openapi_document_declares_route_quotes_purchases_and_refusals() {
    let app = spawn_app().await;
    let doc = app.get("/api/openapi.json", None).await.body;
    if let Ok(dir) = std::env::var("PP_DUMP_OPENAPI") {
        // The document and one answer of each kind, for checking them against it by hand.
        std::fs::write(format!("{dir}/openapi.json"), doc.to_string()).unwrap();
        let start = hour_from_now(&app, 2);
        let admin = city(&app, start, 1).await;
        let (token, v, _) = driver(&app, "DOC1", 5000).await;
        let q = route_quote(&app, &token, &ZONES, start, &v).await;
        let p = app
            .buy(&token, q.body["id"].as_str().unwrap(), "doc-1")
            .await;
        let (t2, v2, _) = driver(&app, "DOC2", 5000).await;
        let refused = route_quote(&app, &t2, &ZONES, start, &v2).await;
        let single = app.quote(&t2, "UWS", start + Duration::hours(1), &v2).await;
        app.slot(&admin, "UWS", start + Duration::hours(1), 100, 3)
            .await;
        let single2 = app.quote(&t2, "UWS", start + Duration::hours(1), &v2).await;
        let bought = app
            .buy(&t2, single2.body["id"].as_str().unwrap(), "doc-2")
            .await;
        let c = app
            .post(
                &format!("/api/v1/routes/{}/cancel", q.body["id"].as_str().unwrap()),
                Some(&token),
                json!({}),
            )
            .await;
        let all = json!({"QuoteAnswer": [q.body, single2.body], "PurchaseAnswer": [p.body, bought.body],
                         "Problem": [refused.body, single.body], "RouteReceipt": [c.body]});
        std::fs::write(format!("{dir}/answers.json"), all.to_string()).unwrap();
    }
    let schemas = &doc["components"]["schemas"];
    let one_of = |name: &str| -> Vec<String> {
        schemas[name]["oneOf"]
            .as_array()
            .unwrap_or_else(|| panic!("{name}: {}", schemas[name]))
            .iter()
            .map(|s| s["$ref"].as_str().unwrap_or("").to_string())
            .collect()
    };
    assert_eq!(
        one_of("QuoteAnswer"),
        [
            "#/components/schemas/Quote",
            "#/components/schemas/RouteQuote"
        ]
    );
    assert_eq!(
        one_of("PurchaseAnswer"),
        [
            "#/components/schemas/Pass",
            "#/components/schemas/RouteReceipt"
        ]
    );
    let quote_201 = &doc["paths"]["/api/v1/quotes"]["post"]["responses"]["201"];
    assert_eq!(
        quote_201["content"]["application/json"]["schema"]["$ref"],
        "#/components/schemas/QuoteAnswer"
    );
    let req = &schemas["QuoteRequest"];
    assert!(req["properties"]["zones"].is_object(), "{req}");
    assert!(
        !req["required"]
            .as_array()
            .unwrap()
            .iter()
            .any(|f| f == "zone"),
        "{req}"
    );
    assert!(schemas["Problem"]["properties"]["zones"].is_object());
    for p in ["/api/v1/routes/{id}", "/api/v1/routes/{id}/cancel"] {
        assert!(doc["paths"][p].is_object(), "{p}");
    }
}

/// A single quote for one zone of a held route ends the route: its other zones' units go back
/// at once, and the route can no longer be bought.
#[tokio::test]
async fn a_single_quote_on_one_zone_of_a_route_releases_the_whole_route() {
    let app = spawn_app().await;
    let start = hour_from_now(&app, 1);
    city(&app, start, 10).await;
    let (token, v, _) = driver(&app, "RQ1", 10_000).await;
    let q = route_quote(&app, &token, &[ZONES[0], ZONES[1]], start, &v).await;
    assert_eq!(q.status, 201, "{}", q.body);
    assert_eq!(app.count("SELECT sum(held)::bigint FROM slots").await, 2);
    let single = app.quote(&token, ZONES[0], start, &v).await;
    assert_eq!(single.status, 201, "{}", single.body);
    // Only the single quote's unit is held now.
    assert_eq!(app.count("SELECT sum(held)::bigint FROM slots").await, 1);
    let held_other: i64 = sqlx::query_scalar("SELECT held::bigint FROM slots WHERE zone = $1")
        .bind(ZONES[1])
        .fetch_one(&app.state.pool)
        .await
        .unwrap();
    assert_eq!(held_other, 0, "the route's other zone is given back");
    let buy = app
        .buy(&token, q.body["id"].as_str().unwrap(), "rq-1")
        .await;
    assert!(matches!(buy.status, 409 | 410), "{}", buy.body);
    assert_eq!(app.count("SELECT count(*) FROM passes").await, 0);
    assert_eq!(app.balance(&token).await, 10_000);
}

/// A new route quote replaces the vehicle's open quotes of its zone-hours: a single quote, and
/// an older route quote as a whole (its zones outside the new route are given back too). The
/// replaced quotes cannot be bought; the new route can.
#[tokio::test]
async fn a_route_quote_replaces_a_single_quote_and_an_older_route_whole() {
    let app = spawn_app().await;
    let start = hour_from_now(&app, 1);
    city(&app, start, 10).await;
    let (token, v, _) = driver(&app, "RQ2", 10_000).await;
    let single = app.quote(&token, ZONES[0], start, &v).await;
    assert_eq!(single.status, 201, "{}", single.body);
    assert_eq!(counters(&app, start).await, vec![(0, 1), (0, 0), (0, 0)]);
    // The route over the single quote's zone replaces it: one unit held per zone of the route.
    let first = route_quote(&app, &token, &ZONES[..2], start, &v).await;
    assert_eq!(first.status, 201, "{}", first.body);
    assert_eq!(counters(&app, start).await, vec![(0, 1), (0, 1), (0, 0)]);
    // A route sharing one zone with it replaces it whole: its first zone is given back.
    let second = route_quote(&app, &token, &ZONES[1..], start, &v).await;
    assert_eq!(second.status, 201, "{}", second.body);
    assert_eq!(counters(&app, start).await, vec![(0, 0), (0, 1), (0, 1)]);
    for (q, key) in [(&single, "rq2-single"), (&first, "rq2-first")] {
        let buy = app.buy(&token, q.body["id"].as_str().unwrap(), key).await;
        assert!(matches!(buy.status, 409 | 410), "{}", buy.body);
    }
    assert_eq!(app.count("SELECT count(*) FROM passes").await, 0);
    assert_eq!(app.balance(&token).await, 10_000);
    let buy = app
        .buy(&token, second.body["id"].as_str().unwrap(), "rq2-second")
        .await;
    assert_eq!(buy.status, 201, "{}", buy.body);
    assert_eq!(counters(&app, start).await, vec![(0, 0), (1, 0), (1, 0)]);
    assert_eq!(app.balance(&token).await, 10_000 - 400 - 500);
    assert_eq!(app.ledger_audit().await, (0, 0));
}
