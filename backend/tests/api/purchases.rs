use crate::helpers::*;
use backend::domain::Role;
use serde_json::json;

#[tokio::test]
async fn two_hundred_concurrent_buyers_never_oversell_a_slot_of_fifty() {
    let app = spawn_app().await;
    let admin = app.admin().await;
    app.zone(&admin, "Z1").await;
    let start = hour_from_now(&app, 2);
    app.slot(&admin, "Z1", start, 250, 50).await;

    // 200 drivers, each with a vehicle and enough money.
    let mut buyers = Vec::new();
    for i in 0..200 {
        let (token, _) = app.quick_user(Role::Driver).await;
        let vehicle = app.vehicle(&token, &format!("OS{i:04}")).await;
        app.top_up(&token, 1000).await;
        buyers.push((token, vehicle));
    }
    let app = std::sync::Arc::new(app);
    let mut tasks = Vec::new();
    for (i, (token, vehicle)) in buyers.into_iter().enumerate() {
        let app = app.clone();
        tasks.push(tokio::spawn(async move {
            let q = app.quote(&token, "Z1", start, &vehicle).await;
            if q.status != 201 {
                return (q.status, q.body["type"].as_str().unwrap_or("").to_string());
            }
            let p = app
                .buy(&token, q.body["id"].as_str().unwrap(), &format!("k{i}"))
                .await;
            (p.status, p.body["type"].as_str().unwrap_or("").to_string())
        }));
    }
    let mut created = 0;
    let mut sold_out = 0;
    for t in tasks {
        let (status, kind) = t.await.unwrap();
        match status {
            201 => created += 1,
            409 if kind.ends_with("/sold-out") => sold_out += 1,
            other => panic!("unexpected answer {other} {kind}"),
        }
    }
    assert_eq!(created, 50);
    assert_eq!(sold_out, 150);
    assert_eq!(
        app.count("SELECT count(*) FROM passes WHERE status = 'active'")
            .await,
        50
    );
    assert_eq!(
        app.count("SELECT (sold + held)::bigint FROM slots").await,
        50
    );
    assert_eq!(
        app.count("SELECT count(*) FROM ledger_transactions WHERE kind = 'purchase'")
            .await,
        50
    );
    assert_eq!(app.ledger_audit().await, (0, 0));
    // The database refuses an oversold slot even if the code did not.
    let r = sqlx::query("UPDATE slots SET sold = capacity + 1")
        .execute(&app.state.pool)
        .await;
    assert!(
        r.is_err(),
        "the CHECK constraint must refuse sold > capacity"
    );
}

async fn buyer(app: &TestApp, plate: &str, money: i64) -> (String, String) {
    let (token, _) = app.quick_user(Role::Driver).await;
    let v = app.vehicle(&token, plate).await;
    if money > 0 {
        app.top_up(&token, money).await;
    }
    (token, v)
}

#[tokio::test]
async fn idempotency_key_replays_create_one_pass_and_one_charge() {
    let app = std::sync::Arc::new(spawn_app().await);
    let admin = app.admin().await;
    app.zone(&admin, "Z1").await;
    let start = hour_from_now(&app, 1);
    app.slot(&admin, "Z1", start, 300, 10).await;
    let (token, v) = buyer(&app, "ID1", 1000).await;
    let q = app.quote(&token, "Z1", start, &v).await;
    assert_eq!(q.status, 201);
    let qid = q.body["id"].as_str().unwrap().to_string();

    // Concurrent replays of one key.
    let mut tasks = Vec::new();
    for _ in 0..12 {
        let (app, token, qid) = (app.clone(), token.clone(), qid.clone());
        tasks.push(tokio::spawn(async move {
            app.buy(&token, &qid, "same-key").await
        }));
    }
    let mut ids = std::collections::HashSet::new();
    for t in tasks {
        let r = t.await.unwrap();
        assert_eq!(r.status, 201, "{}", r.body);
        ids.insert(r.body["id"].as_str().unwrap().to_string());
    }
    assert_eq!(ids.len(), 1, "all replays return the same pass");
    // Sequential replay: the first response again.
    let again = app.buy(&token, &qid, "same-key").await;
    assert_eq!(again.status, 201);
    assert_eq!(again.headers.get("idempotent-replayed").unwrap(), "true");
    assert!(ids.contains(again.body["id"].as_str().unwrap()));
    assert_eq!(app.count("SELECT count(*) FROM passes").await, 1);
    assert_eq!(
        app.count("SELECT count(*) FROM ledger_transactions WHERE kind = 'purchase'")
            .await,
        1
    );
    assert_eq!(app.balance(&token).await, 700);

    // The same key with another body is refused; a missing key is a 400.
    let other = app
        .buy(&token, &uuid::Uuid::new_v4().to_string(), "same-key")
        .await;
    assert_problem(&other, 422, Some("Idempotency-Key"));
    let missing = app
        .req(
            "POST",
            "/api/v1/passes",
            Some(&token),
            Some(json!({"quote_id": qid})),
            &[],
        )
        .await;
    assert_problem(&missing, 400, Some("Idempotency-Key"));
    // Using the quote again under a new key: it is spent.
    let reuse = app.buy(&token, &qid, "another-key").await;
    assert_problem(&reuse, 409, None);
    assert_eq!(app.balance(&token).await, 700);
}

#[tokio::test]
async fn purchase_rules_balance_expiry_entitlement_and_cancellation() {
    let app = spawn_app().await;
    let admin = app.admin().await;
    app.zone(&admin, "Z1").await;
    let start = hour_from_now(&app, 3);
    app.slot(&admin, "Z1", start, 500, 5).await;

    // Insufficient balance: 402, nothing changes, the hold stays until the quote expires.
    let (poor, pv) = buyer(&app, "POOR1", 100).await;
    let q = app.quote(&poor, "Z1", start, &pv).await;
    let r = app.buy(&poor, q.body["id"].as_str().unwrap(), "p1").await;
    assert_problem(&r, 402, None);
    assert_eq!(app.balance(&poor).await, 100);
    assert_eq!(app.count("SELECT count(*) FROM passes").await, 0);

    // Expired quote: 410, and its unit is released for others.
    let (rich, rv) = buyer(&app, "RICH1", 5000).await;
    let q = app.quote(&rich, "Z1", start, &rv).await;
    assert_eq!(q.status, 201);
    assert_eq!(q.body["price_cents"], 500);
    let slots = app
        .get(
            &format!("/api/v1/zones/Z1/slots?date={}", app.tz().date_of(start)),
            None,
        )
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
    assert_eq!(slot["held"], 2);
    assert_eq!(slot["available"], 3);
    app.set_clock(app.state.clock.now() + chrono::Duration::seconds(121));
    let r = app.buy(&rich, q.body["id"].as_str().unwrap(), "r1").await;
    assert_problem(&r, 410, None);
    assert_eq!(app.balance(&rich).await, 5000);

    // A fresh quote buys; the same plate cannot be entitled twice for the hour.
    let q = app.quote(&rich, "Z1", start, &rv).await;
    let p = app.buy(&rich, q.body["id"].as_str().unwrap(), "r2").await;
    assert_eq!(p.status, 201, "{}", p.body);
    assert_eq!(app.balance(&rich).await, 4500);
    let again = app.quote(&rich, "Z1", start, &rv).await;
    assert_problem(&again, 409, None);
    assert!(again.body["type"]
        .as_str()
        .unwrap()
        .ends_with("already-entitled"));

    // Controllers see the plate for any instant of that hour, and not the hour after.
    let device = app
        .post(
            "/api/v1/admin/devices",
            Some(&admin),
            json!({"name": "signal 1", "zones": ["Z1"]}),
        )
        .await;
    assert_eq!(device.status, 201);
    let dtoken = device.body["token"].as_str().unwrap().to_string();
    let at = (start + chrono::Duration::minutes(59)).to_rfc3339();
    let feed = app
        .get(
            &format!(
                "/api/v1/controller/entitlements?zone=Z1&at={}",
                urlencode(&at)
            ),
            Some(&dtoken),
        )
        .await;
    assert_eq!(feed.status, 200, "{}", feed.body);
    assert_eq!(feed.body["plates"], json!(["RICH1"]));
    assert_eq!(feed.body["tau"], 0.8);
    let later = (start + chrono::Duration::minutes(61)).to_rfc3339();
    let feed = app
        .get(
            &format!(
                "/api/v1/controller/entitlements?zone=Z1&at={}",
                urlencode(&later)
            ),
            Some(&dtoken),
        )
        .await;
    assert_eq!(feed.body["plates"], json!([]));

    // Detections: good ones stored, bad ones (and future ones) rejected by index.
    let seen = app.state.clock.now().to_rfc3339();
    let future = (app.state.clock.now() + chrono::Duration::hours(1)).to_rfc3339();
    let d = app
        .post(
            "/api/v1/controller/detections",
            Some(&dtoken),
            json!({"detections": [
                {"plate": "rich-1", "zone": "z1", "seen_at": seen},
                {"plate": "x", "zone": "Z1", "seen_at": seen},
                {"plate": "AB12", "zone": "NOPE", "seen_at": seen},
                {"plate": "AB12", "zone": "Z1", "seen_at": "noon"},
                {"plate": "AB12", "zone": "Z1", "seen_at": future}
            ]}),
        )
        .await;
    assert_eq!(d.status, 202, "{}", d.body);
    assert_eq!(d.body["accepted"], 1);
    let idx: Vec<u64> = d.body["rejected"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["index"].as_u64().unwrap())
        .collect();
    assert_eq!(idx, vec![1, 2, 3, 4]);
    assert_eq!(
        app.count("SELECT count(*) FROM detections WHERE plate = 'RICH1' AND zone = 'Z1'")
            .await,
        1
    );
    assert_eq!(app.count("SELECT count(*) FROM detections").await, 1);

    // Cancel before the start: refunded; cancelling again is a conflict.
    let pid = p.body["id"].as_str().unwrap();
    let c = app
        .post(
            &format!("/api/v1/passes/{pid}/cancel"),
            Some(&rich),
            json!({}),
        )
        .await;
    assert_eq!(c.status, 200, "{}", c.body);
    assert_eq!(c.body["status"], "cancelled");
    assert_eq!(app.balance(&rich).await, 5000);
    let c2 = app
        .post(
            &format!("/api/v1/passes/{pid}/cancel"),
            Some(&rich),
            json!({}),
        )
        .await;
    assert_problem(&c2, 409, None);

    // After the start a pass can no longer be cancelled.
    let q = app.quote(&rich, "Z1", start, &rv).await;
    let p = app.buy(&rich, q.body["id"].as_str().unwrap(), "r3").await;
    assert_eq!(p.status, 201);
    app.set_clock(start + chrono::Duration::minutes(1));
    let c = app
        .post(
            &format!("/api/v1/passes/{}/cancel", p.body["id"].as_str().unwrap()),
            Some(&rich),
            json!({}),
        )
        .await;
    assert_problem(&c, 409, None);
    assert_eq!(app.balance(&rich).await, 4500);
    assert_eq!(app.ledger_audit().await, (0, 0));
}

pub fn urlencode(s: &str) -> String {
    s.replace('+', "%2B").replace(':', "%3A")
}

/// The batch paths of the simulated day: holds stop at the room left (first come first served),
/// and a batch with one short wallet still sells to everyone else and refuses only that one.
#[tokio::test]
async fn batch_holds_stop_at_capacity_and_a_short_wallet_fails_alone() {
    use backend::domain::{SlotStart, ZoneCode};
    let app = spawn_app().await;
    let admin = app.admin().await;
    app.zone(&admin, "Z1").await;
    let start = hour_from_now(&app, 2);
    app.slot(&admin, "Z1", start, 300, 6).await;
    let mut drivers = Vec::new();
    for i in 0..10 {
        let (token, id) = app.quick_user(Role::Driver).await;
        let vehicle: uuid::Uuid = app
            .vehicle(&token, &format!("BT{i:04}"))
            .await
            .parse()
            .unwrap();
        // Driver 2 cannot pay.
        app.top_up(&token, if i == 2 { 100 } else { 1000 }).await;
        drivers.push((id, vehicle));
    }
    let zone = ZoneCode::parse("Z1").unwrap();
    let slot = SlotStart::parse(&start.to_rfc3339()).unwrap();
    let held = backend::domain::quotes::hold_many(
        &app.state.pool,
        &zone,
        slot,
        &drivers,
        app.state.clock.now(),
        app.state.config.quote_ttl_s,
    )
    .await
    .unwrap();
    let got: Vec<bool> = held.iter().map(|q| q.is_some()).collect();
    assert_eq!(
        got,
        [true, true, true, true, true, true, false, false, false, false]
    );
    assert_eq!(
        app.count(&format!(
            "SELECT held::bigint FROM slots WHERE start_at = '{}'",
            start.to_rfc3339()
        ))
        .await,
        6
    );
    // The same vehicles again get nothing: each already holds an open quote (and a vehicle
    // named twice in one batch is one request).
    let mut twice = drivers[..3].to_vec();
    twice.push(drivers[0]);
    let again = backend::domain::quotes::hold_many(
        &app.state.pool,
        &zone,
        slot,
        &twice,
        app.state.clock.now(),
        app.state.config.quote_ttl_s,
    )
    .await
    .unwrap();
    assert!(again.iter().all(|q| q.is_none()));
    // In another hour, a vehicle named twice in one batch gets one quote (its first request).
    let start2 = start + chrono::Duration::hours(1);
    app.slot(&admin, "Z1", start2, 300, 6).await;
    let slot2 = SlotStart::parse(&start2.to_rfc3339()).unwrap();
    let dup = backend::domain::quotes::hold_many(
        &app.state.pool,
        &zone,
        slot2,
        &[drivers[7], drivers[7], drivers[8]],
        app.state.clock.now(),
        app.state.config.quote_ttl_s,
    )
    .await
    .unwrap();
    let got: Vec<bool> = dup.iter().map(|q| q.is_some()).collect();
    assert_eq!(got, [true, false, true]);
    assert_eq!(
        app.count(&format!(
            "SELECT held::bigint FROM slots WHERE start_at = '{}'",
            start2.to_rfc3339()
        ))
        .await,
        2
    );

    let orders: Vec<backend::domain::passes::Order> = held
        .iter()
        .flatten()
        .zip(&drivers)
        .map(|(q, (user, _))| backend::domain::passes::Order {
            user_id: *user,
            key: format!("batch-{}", q.id),
            quote_id: q.id,
        })
        .collect();
    let results = backend::domain::passes::purchase_many(
        &app.state.pool,
        &app.state.feed_cache,
        app.state.clock.now(),
        &orders,
    )
    .await;
    let results: Vec<Result<_, backend::api::error::AppError>> = results
        .into_iter()
        .map(|r| r.map_err(backend::api::error::AppError::from))
        .collect();
    let statuses: Vec<u16> = results
        .iter()
        .map(|r| match r {
            Ok(p) => p.status,
            Err(e) => e.status().as_u16(),
        })
        .collect();
    assert_eq!(statuses, [201, 201, 402, 201, 201, 201]);
    assert_eq!(app.count("SELECT count(*) FROM passes").await, 5);
    let first = |col: &str| {
        format!(
            "SELECT {col}::bigint FROM slots WHERE start_at = '{}'",
            start.to_rfc3339()
        )
    };
    assert_eq!(app.count(&first("sold")).await, 5);
    assert_eq!(app.count(&first("held")).await, 1);
    // Replaying the whole batch creates nothing new and replays the five passes.
    let replay = backend::domain::passes::purchase_many(
        &app.state.pool,
        &app.state.feed_cache,
        app.state.clock.now(),
        &orders,
    )
    .await;
    assert_eq!(
        replay
            .iter()
            .filter(|r| matches!(r, Ok(p) if p.replayed))
            .count(),
        5
    );
    for (a, b) in results.iter().zip(&replay) {
        if let (Ok(a), Ok(b)) = (a, b) {
            assert_eq!(a.body, b.body);
        }
    }
    assert_eq!(app.count("SELECT count(*) FROM passes").await, 5);
    assert_eq!(
        app.count("SELECT COALESCE(sum(price_cents), 0)::bigint FROM passes")
            .await,
        1500
    );
    assert_eq!(app.ledger_audit().await, (0, 0));
}
