//! The one-step purchase (`POST /api/v1/passes` with zone, start, vehicle_id, max_price_cents)
//! and its group commit: each request gets the answer it would have had alone.

use crate::helpers::*;
use backend::domain::Role;
use chrono::{DateTime, Utc};
use serde_json::{json, Value};
use std::sync::Arc;

fn body(zone: &str, start: DateTime<Utc>, vehicle: &str, max: i64) -> Value {
    json!({"zone": zone, "start": start.to_rfc3339(), "vehicle_id": vehicle, "max_price_cents": max})
}

async fn buy_now(app: &TestApp, token: &str, b: Value, key: &str) -> Resp {
    app.req(
        "POST",
        "/api/v1/passes",
        Some(token),
        Some(b),
        &[("Idempotency-Key", key)],
    )
    .await
}

async fn driver(app: &TestApp, plate: &str, money: i64) -> (String, String) {
    let (token, _) = app.quick_user(Role::Driver).await;
    let v = app.vehicle(&token, plate).await;
    if money > 0 {
        app.top_up(&token, money).await;
    }
    (token, v)
}

#[tokio::test]
async fn a_one_step_purchase_buys_at_the_published_price_and_replays_its_answer() {
    let app = spawn_app().await;
    let admin = app.admin().await;
    app.zone(&admin, "Z1").await;
    let start = hour_from_now(&app, 1);
    app.slot(&admin, "Z1", start, 300, 10).await;
    let (token, v) = driver(&app, "ONE1", 1000).await;

    let r = buy_now(&app, &token, body("Z1", start, &v, 300), "k1").await;
    assert_eq!(r.status, 201, "{}", r.body);
    assert_eq!(r.body["price_cents"], 300);
    assert_eq!(r.body["plate"], "ONE1");
    assert_eq!(r.body["zone"], "Z1");
    assert_eq!(r.body["status"], "active");
    assert_eq!(app.balance(&token).await, 700);
    assert_eq!(
        app.count("SELECT count(*) FROM passes WHERE quote_id IS NULL")
            .await,
        1,
        "no quote behind a one-step pass"
    );
    assert_eq!(app.count("SELECT sold::bigint FROM slots").await, 1);

    // The same key and body: the first answer, byte for byte, and nothing more is bought.
    let again = buy_now(&app, &token, body("Z1", start, &v, 300), "k1").await;
    assert_eq!(again.status, 201);
    assert_eq!(again.body, r.body);
    assert_eq!(again.headers.get("idempotent-replayed").unwrap(), "true");
    // The same key with another body: 422 naming the key.
    let other = buy_now(&app, &token, body("Z1", start, &v, 999), "k1").await;
    assert_problem(&other, 422, Some("Idempotency-Key"));
    // Another key for the same plate and hour: already entitled.
    let twice = buy_now(&app, &token, body("Z1", start, &v, 300), "k2").await;
    assert_problem(&twice, 409, None);
    assert!(twice.body["type"]
        .as_str()
        .unwrap()
        .ends_with("/already-entitled"));
    assert_eq!(app.count("SELECT count(*) FROM passes").await, 1);
    assert_eq!(app.balance(&token).await, 700);
    assert_eq!(app.ledger_audit().await, (0, 0));

    // A pass bought in one step is cancelled and refunded like any other.
    let id = r.body["id"].as_str().unwrap();
    let c = app
        .post(
            &format!("/api/v1/passes/{id}/cancel"),
            Some(&token),
            json!({}),
        )
        .await;
    assert_eq!(c.status, 200, "{}", c.body);
    assert_eq!(app.balance(&token).await, 1000);
    assert_eq!(app.count("SELECT sold::bigint FROM slots").await, 0);
}

#[tokio::test]
async fn a_price_above_max_price_cents_is_409_with_the_current_price_and_changes_nothing() {
    let app = spawn_app().await;
    let admin = app.admin().await;
    app.zone(&admin, "Z1").await;
    let start = hour_from_now(&app, 1);
    app.slot(&admin, "Z1", start, 450, 10).await;
    let (token, v) = driver(&app, "MAX1", 1000).await;

    let r = buy_now(&app, &token, body("Z1", start, &v, 449), "k1").await;
    assert_problem(&r, 409, Some("max_price_cents"));
    assert!(r.body["type"]
        .as_str()
        .unwrap()
        .ends_with("/price-above-max"));
    assert_eq!(r.body["price_cents"], 450, "the current price: {}", r.body);
    assert_eq!(app.balance(&token).await, 1000);
    assert_eq!(app.count("SELECT count(*) FROM passes").await, 0);
    assert_eq!(
        app.count("SELECT (sold + held)::bigint FROM slots").await,
        0
    );
    assert_eq!(app.count("SELECT count(*) FROM idempotency_keys").await, 0);
    // A refusal is not stored: the same key with the current price then buys.
    let ok = buy_now(&app, &token, body("Z1", start, &v, 450), "k1").await;
    assert_eq!(ok.status, 201, "{}", ok.body);
    assert_eq!(app.balance(&token).await, 550);
}

#[tokio::test]
async fn bad_one_step_bodies_are_422_naming_the_field_and_change_nothing() {
    let app = spawn_app().await;
    let admin = app.admin().await;
    app.zone(&admin, "Z1").await;
    let start = hour_from_now(&app, 1);
    app.slot(&admin, "Z1", start, 100, 10).await;
    let (token, v) = driver(&app, "BAD1", 1000).await;
    let (other_token, other_v) = driver(&app, "BAD2", 1000).await;
    let s = start.to_rfc3339();
    let cases: Vec<(Value, u16, &str)> = vec![
        (
            json!({"start": s, "vehicle_id": v, "max_price_cents": 100}),
            422,
            "zone",
        ),
        (
            json!({"zone": "Z1", "vehicle_id": v, "max_price_cents": 100}),
            422,
            "start",
        ),
        (
            json!({"zone": "Z1", "start": s, "max_price_cents": 100}),
            422,
            "vehicle_id",
        ),
        (
            json!({"zone": "Z1", "start": s, "vehicle_id": v}),
            422,
            "max_price_cents",
        ),
        (
            json!({"zone": "Z1", "start": s, "vehicle_id": v, "max_price_cents": -1}),
            422,
            "max_price_cents",
        ),
        (
            json!({"zone": "Z1", "start": s, "vehicle_id": v, "max_price_cents": "100"}),
            422,
            "max_price_cents",
        ),
        (
            json!({"zone": "Z1", "start": s, "vehicle_id": v, "max_price_cents": 100, "level": 2}),
            422,
            "level",
        ),
        (
            json!({"zone": "z 1!", "start": s, "vehicle_id": v, "max_price_cents": 100}),
            422,
            "zone",
        ),
        (
            json!({"zone": "Z1", "start": "2026-13-01T00:00:00Z", "vehicle_id": v, "max_price_cents": 100}),
            422,
            "start",
        ),
        (
            json!({"zone": "Z1", "start": s, "vehicle_id": "nope", "max_price_cents": 100}),
            422,
            "vehicle_id",
        ),
        // Another driver's vehicle is not yours.
        (
            json!({"zone": "Z1", "start": s, "vehicle_id": other_v, "max_price_cents": 100}),
            422,
            "vehicle_id",
        ),
        // Both forms at once: the quote form refuses the extra field.
        (
            json!({"quote_id": uuid::Uuid::new_v4(), "zone": "Z1"}),
            422,
            "zone",
        ),
        // No slot for this hour.
        (
            json!({"zone": "Z1", "start": (start + chrono::Duration::hours(5)).to_rfc3339(), "vehicle_id": v, "max_price_cents": 100}),
            404,
            "start",
        ),
    ];
    for (i, (b, status, field)) in cases.into_iter().enumerate() {
        let r = buy_now(&app, &token, b.clone(), &format!("bad{i}")).await;
        assert_problem(&r, status, Some(field));
        assert_ne!(r.status, 500, "{b}");
    }
    assert_eq!(app.count("SELECT count(*) FROM passes").await, 0);
    assert_eq!(app.count("SELECT count(*) FROM idempotency_keys").await, 0);
    assert_eq!(app.balance(&token).await, 1000);
    assert_eq!(app.balance(&other_token).await, 1000);
}

/// 200 concurrent one-step buyers, of whom every tenth cannot pay, for a slot of 50: exactly 50
/// passes, every short wallet refused alone (402, unchanged), the others sold out; the passes
/// were written in fewer transactions than passes (group commit happened).
#[tokio::test]
async fn grouped_purchases_give_each_request_its_own_answer_and_never_oversell() {
    let app = spawn_app().await;
    let admin = app.admin().await;
    app.zone(&admin, "Z1").await;
    let start = hour_from_now(&app, 2);
    app.slot(&admin, "Z1", start, 250, 50).await;
    let mut buyers = Vec::new();
    for i in 0..200 {
        let short = i % 10 == 3;
        let (token, v) = driver(&app, &format!("GC{i:04}"), if short { 100 } else { 1000 }).await;
        buyers.push((token, v, short));
    }
    let app = Arc::new(app);
    let mut tasks = Vec::new();
    for (i, (token, v, short)) in buyers.into_iter().enumerate() {
        let app = app.clone();
        tasks.push(tokio::spawn(async move {
            let r = buy_now(&app, &token, body("Z1", start, &v, 250), &format!("k{i}")).await;
            let kind = r.body["type"]
                .as_str()
                .unwrap_or("")
                .rsplit('/')
                .next()
                .unwrap_or("")
                .to_string();
            (r.status, kind, short, token)
        }));
    }
    let (mut created, mut sold_out, mut short_refused) = (0, 0, 0);
    for t in tasks {
        let (status, kind, short, token) = t.await.unwrap();
        if short {
            assert_eq!(
                (status, kind.as_str()),
                (402, "insufficient-balance"),
                "a short wallet fails alone"
            );
            assert_eq!(app.balance(&token).await, 100);
            short_refused += 1;
            continue;
        }
        match (status, kind.as_str()) {
            (201, _) => {
                created += 1;
                assert_eq!(app.balance(&token).await, 750);
            }
            (409, "sold-out") => {
                sold_out += 1;
                assert_eq!(app.balance(&token).await, 1000);
            }
            other => panic!("unexpected answer {other:?}"),
        }
    }
    assert_eq!((created, sold_out, short_refused), (50, 130, 20));
    assert_eq!(
        app.count("SELECT count(*) FROM passes WHERE status = 'active'")
            .await,
        50
    );
    assert_eq!(
        app.count("SELECT (sold + held)::bigint FROM slots").await,
        50
    );
    assert_eq!(app.count("SELECT count(*) FROM idempotency_keys").await, 50);
    assert_eq!(app.ledger_audit().await, (0, 0));
    let commits = app
        .count("SELECT count(DISTINCT xmin::text) FROM passes")
        .await;
    assert!(
        commits < 50,
        "50 passes in {commits} transactions: no group commit"
    );
}

/// One driver's concurrent purchases never share a batch: five cars, money for three, five at
/// once: three passes, two refused for the balance, the wallet at zero, never below.
#[tokio::test]
async fn one_drivers_concurrent_purchases_are_charged_one_after_another() {
    let app = spawn_app().await;
    let admin = app.admin().await;
    app.zone(&admin, "Z1").await;
    let start = hour_from_now(&app, 1);
    app.slot(&admin, "Z1", start, 200, 50).await;
    let (token, _) = app.quick_user(Role::Driver).await;
    app.top_up(&token, 600).await;
    let mut vehicles = Vec::new();
    for i in 0..5 {
        vehicles.push(app.vehicle(&token, &format!("FIVE{i}")).await);
    }
    let app = Arc::new(app);
    let tasks: Vec<_> = vehicles
        .into_iter()
        .enumerate()
        .map(|(i, v)| {
            let (app, token) = (app.clone(), token.clone());
            tokio::spawn(async move {
                buy_now(&app, &token, body("Z1", start, &v, 200), &format!("f{i}"))
                    .await
                    .status
            })
        })
        .collect();
    let mut statuses = Vec::new();
    for t in tasks {
        statuses.push(t.await.unwrap());
    }
    statuses.sort();
    assert_eq!(statuses, vec![201, 201, 201, 402, 402]);
    assert_eq!(app.balance(&token).await, 0);
    assert_eq!(app.ledger_audit().await, (0, 0));
}

/// Replays of one key sent concurrently buy once.
#[tokio::test]
async fn concurrent_replays_of_one_key_buy_one_pass() {
    let app = Arc::new(spawn_app().await);
    let admin = app.admin().await;
    app.zone(&admin, "Z1").await;
    let start = hour_from_now(&app, 1);
    app.slot(&admin, "Z1", start, 300, 10).await;
    let (token, v) = driver(&app, "REP1", 1000).await;
    let tasks: Vec<_> = (0..12)
        .map(|_| {
            let (app, token, v) = (app.clone(), token.clone(), v.clone());
            tokio::spawn(
                async move { buy_now(&app, &token, body("Z1", start, &v, 300), "same").await },
            )
        })
        .collect();
    let mut ids = std::collections::HashSet::new();
    for t in tasks {
        let r = t.await.unwrap();
        assert_eq!(r.status, 201, "{}", r.body);
        ids.insert(r.body["id"].as_str().unwrap().to_string());
    }
    assert_eq!(ids.len(), 1);
    assert_eq!(app.count("SELECT count(*) FROM passes").await, 1);
    assert_eq!(app.balance(&token).await, 700);
}

/// Fewer index entries and foreign-key checks per pass (migration 0015), the same rules: a pass's
/// driver owns its vehicle, one quote buys at most one pass, and passes without a quote coexist.
#[tokio::test]
async fn the_database_keeps_the_rules_of_a_pass_with_fewer_indexes() {
    let app = spawn_app().await;
    let admin = app.admin().await;
    app.zone(&admin, "Z9").await;
    let (h1, h2) = (hour_from_now(&app, 1), hour_from_now(&app, 2));
    app.slot(&admin, "Z9", h1, 100, 10).await;
    app.slot(&admin, "Z9", h2, 100, 10).await;
    let (t1, v1) = driver(&app, "RULE1", 1000).await;
    let (t2, v2) = driver(&app, "RULE2", 1000).await;
    let a = buy_now(&app, &t1, body("Z9", h1, &v1, 100), "r1").await;
    let b = buy_now(&app, &t2, body("Z9", h1, &v2, 100), "r2").await;
    assert_eq!((a.status, b.status), (201, 201), "{} {}", a.body, b.body);
    let id = |r: &Resp| uuid::Uuid::parse_str(r.body["id"].as_str().unwrap()).unwrap();
    let pool = &app.state.pool;
    let code = |e: sqlx::Error| {
        e.as_database_error()
            .and_then(|d| d.code())
            .map(|c| c.to_string())
    };

    // Another driver's vehicle on a pass: refused by the database.
    let e = sqlx::query("UPDATE passes SET vehicle_id = $1 WHERE id = $2")
        .bind(uuid::Uuid::parse_str(&v2).unwrap())
        .bind(id(&a))
        .execute(pool)
        .await
        .unwrap_err();
    assert_eq!(code(e).as_deref(), Some("23503"), "foreign key violation");

    // One quote, two passes: refused by the database.
    let q = app.quote(&t1, "Z9", h2, &v1).await;
    assert_eq!(q.status, 201, "{}", q.body);
    let quote = q.body["id"].as_str().unwrap();
    let p = app.buy(&t1, quote, "r3").await;
    assert_eq!(p.status, 201, "{}", p.body);
    let e = sqlx::query("UPDATE passes SET quote_id = $1 WHERE id = $2")
        .bind(uuid::Uuid::parse_str(quote).unwrap())
        .bind(id(&b))
        .execute(pool)
        .await
        .unwrap_err();
    assert_eq!(code(e).as_deref(), Some("23505"), "unique violation");
    assert_eq!(
        app.count("SELECT count(*) FROM passes WHERE quote_id IS NULL")
            .await,
        2,
        "passes without a quote coexist"
    );
    assert_eq!(app.ledger_audit().await, (0, 0));
}
