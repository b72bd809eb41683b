use crate::helpers::*;
use serde_json::json;

/// Row counts of every table plus the sum of wallet balances: "nothing changed" means equal snapshots.
async fn snapshot(app: &TestApp) -> Vec<i64> {
    let mut out = Vec::new();
    for t in [
        "users",
        "vehicles",
        "zones",
        "slots",
        "quotes",
        "passes",
        "ledger_transactions",
        "ledger_entries",
        "idempotency_keys",
        "devices",
        "detections",
    ] {
        out.push(app.count(&format!("SELECT count(*) FROM {t}")).await);
    }
    out.push(
        app.count("SELECT COALESCE(SUM(balance), 0)::bigint FROM accounts")
            .await,
    );
    out.push(
        app.count(
            "SELECT COALESCE(SUM(sold + held + capacity + price_cents), 0)::bigint FROM slots",
        )
        .await,
    );
    out
}

async fn raw(
    app: &TestApp,
    method: &str,
    path: &str,
    token: Option<&str>,
    body: &str,
    ctype: &str,
    extra: &[(&str, &str)],
) -> Resp {
    let m = reqwest::Method::from_bytes(method.as_bytes()).unwrap();
    let mut r = app
        .http
        .request(m, format!("{}{}", app.base, path))
        .header("content-type", ctype)
        .body(body.to_string());
    if let Some(t) = token {
        r = r.bearer_auth(t);
    }
    for (k, v) in extra {
        r = r.header(*k, *v);
    }
    let resp = r.send().await.unwrap();
    let status = resp.status().as_u16();
    let headers = resp.headers().clone();
    let text = resp.text().await.unwrap();
    Resp {
        status,
        body: serde_json::from_str(&text).unwrap_or(serde_json::Value::String(text)),
        headers,
    }
}

#[tokio::test]
async fn every_bad_input_gets_a_problem_naming_the_field_and_changes_nothing() {
    let app = spawn_app().await;
    let admin = app.admin().await;
    app.zone(&admin, "Z1").await;
    let start = hour_from_now(&app, 1);
    app.slot(&admin, "Z1", start, 100, 5).await;
    let (tok, _) = app.register("eve@example.org").await;
    let car = app.vehicle(&tok, "EVE1").await;
    app.top_up(&tok, 500).await;
    let q = app.quote(&tok, "Z1", start, &car).await;
    let qid = q.body["id"].as_str().unwrap().to_string();
    let s = start.to_rfc3339();
    let big = format!("{{\"plate\": \"{}\"}}", "A".repeat(70_000));
    let slot_path = format!("/api/v1/admin/zones/Z1/slots/{s}");

    // (method, path, token, body, content type, expected status, expected field)
    type Case<'a> = (
        &'a str,
        String,
        &'a str,
        String,
        &'a str,
        u16,
        Option<&'a str>,
    );
    let cases: Vec<Case> = vec![
        ("POST", "/api/v1/auth/register".into(), "", "{\"email\": \"x@y.org\", \"password\": ".into(), "application/json", 400, Some("body")),
        ("POST", "/api/v1/auth/register".into(), "", "not json".into(), "application/json", 400, Some("body")),
        ("POST", "/api/v1/auth/register".into(), "", json!({"email": "x@y.org", "password": "longenough", "name": "X", "admin": true}).to_string(), "application/json", 422, Some("admin")),
        ("POST", "/api/v1/auth/register".into(), "", json!({"email": "x@y.org", "password": 12345678, "name": "X"}).to_string(), "application/json", 422, Some("password")),
        ("POST", "/api/v1/auth/register".into(), "", json!({"email": "x@y.org", "name": "X"}).to_string(), "application/json", 422, Some("password")),
        ("POST", "/api/v1/auth/register".into(), "", json!({"email": "not-an-email", "password": "longenough", "name": "X"}).to_string(), "application/json", 422, Some("email")),
        ("POST", "/api/v1/auth/register".into(), "", json!({"email": "x@y.org", "password": "short", "name": "X"}).to_string(), "application/json", 422, Some("password")),
        ("POST", "/api/v1/auth/register".into(), "", json!({"email": "x@y.org", "password": "longenough", "name": ""}).to_string(), "application/json", 422, Some("name")),
        ("POST", "/api/v1/auth/register".into(), "", json!({"email": "x@y.org", "password": "longenough", "name": "X"}).to_string(), "text/plain", 415, Some("content-type")),
        ("POST", "/api/v1/vehicles".into(), "t", json!({"plate": "A"}).to_string(), "application/json", 422, Some("plate")),
        ("POST", "/api/v1/vehicles".into(), "t", json!({"plate": "AB_12"}).to_string(), "application/json", 422, Some("plate")),
        ("POST", "/api/v1/vehicles".into(), "t", json!({"plate": ["AB12"]}).to_string(), "application/json", 422, Some("plate")),
        // a control character anywhere in the label, even where trimming would have removed it
        // (schemathesis found "\rq\u{e8}" accepted), and more than 60 characters before trimming
        ("POST", "/api/v1/vehicles".into(), "t", json!({"plate": "AB13", "label": "\rq\u{e8}"}).to_string(), "application/json", 422, Some("label")),
        ("POST", "/api/v1/vehicles".into(), "t", json!({"plate": "AB13", "label": format!(" {} ", "x".repeat(60))}).to_string(), "application/json", 422, Some("label")),
        ("POST", "/api/v1/vehicles".into(), "t", big, "application/json", 413, Some("body")),
        ("POST", "/api/v1/wallet/top-ups".into(), "t", json!({"amount_cents": 0}).to_string(), "application/json", 422, Some("amount_cents")),
        ("POST", "/api/v1/wallet/top-ups".into(), "t", json!({"amount_cents": 100001}).to_string(), "application/json", 422, Some("amount_cents")),
        ("POST", "/api/v1/wallet/top-ups".into(), "t", json!({"amount_cents": 1.5}).to_string(), "application/json", 422, Some("amount_cents")),
        ("POST", "/api/v1/wallet/top-ups".into(), "t", json!({"amount_cents": "100"}).to_string(), "application/json", 422, Some("amount_cents")),
        ("POST", "/api/v1/wallet/top-ups".into(), "t", "{\"amount_cents\": 99999999999999999999999}".into(), "application/json", 422, Some("amount_cents")),
        ("POST", "/api/v1/quotes".into(), "t", json!({"zone": "Z1", "start": "tomorrow", "vehicle_id": car}).to_string(), "application/json", 422, Some("start")),
        ("POST", "/api/v1/quotes".into(), "t", json!({"zone": "Z1", "start": start.with_timezone(&chrono::Utc).format("%Y-%m-%dT%H:30:00Z").to_string(), "vehicle_id": car}).to_string(), "application/json", 422, Some("start")),
        ("POST", "/api/v1/quotes".into(), "t", json!({"zone": "Z1", "start": s, "vehicle_id": "nope"}).to_string(), "application/json", 422, Some("vehicle_id")),
        ("POST", "/api/v1/quotes".into(), "t", json!({"zone": "bad zone!", "start": s, "vehicle_id": car}).to_string(), "application/json", 422, Some("zone")),
        ("POST", "/api/v1/passes".into(), "t", json!({"quote_id": 7}).to_string(), "application/json", 422, Some("quote_id")),
        ("POST", "/api/v1/passes".into(), "t", json!({"quote_id": "not-a-uuid"}).to_string(), "application/json", 422, Some("quote_id")),
        ("PUT", slot_path.clone(), "a", json!({"price_cents": -1, "capacity": 5, "tau": 0.5, "status": "published"}).to_string(), "application/json", 422, Some("price_cents")),
        ("PUT", slot_path.clone(), "a", json!({"price_cents": 1, "capacity": 5, "tau": 1.5, "status": "published"}).to_string(), "application/json", 422, Some("tau")),
        ("PUT", slot_path.clone(), "a", json!({"price_cents": 1, "capacity": 5, "tau": 0.5, "status": "open"}).to_string(), "application/json", 422, Some("status")),
        ("PUT", slot_path.clone(), "a", json!({"price_cents": 1, "capacity": 0, "tau": 0.5, "status": "published"}).to_string(), "application/json", 409, Some("capacity")),
        ("PUT", format!("/api/v1/admin/zones/Z1/slots/{}", "2026-01-01T10:15:00Z"), "a", json!({"price_cents": 1, "capacity": 5, "tau": 0.5, "status": "published"}).to_string(), "application/json", 422, Some("start")),
        ("PUT", "/api/v1/admin/zones/Z2".into(), "a", json!({"name": "Z2", "grid_row": -1, "grid_col": 0}).to_string(), "application/json", 422, Some("grid_row")),
        ("PUT", "/api/v1/admin/zones/Z2".into(), "a", json!({"name": "Z2", "grid_row": 0, "grid_col": 0, "intersections": 0}).to_string(), "application/json", 422, Some("intersections")),
        ("PUT", "/api/v1/admin/zones/bad%20code".into(), "a", json!({"name": "Z2", "grid_row": 0, "grid_col": 0}).to_string(), "application/json", 422, Some("code")),
        ("POST", "/api/v1/admin/devices".into(), "a", json!({"name": "", "zones": ["Z1"]}).to_string(), "application/json", 422, Some("name")),
        ("POST", "/api/v1/admin/devices".into(), "a", json!({"name": "cam"}).to_string(), "application/json", 422, Some("zones")),
        ("POST", "/api/v1/admin/devices".into(), "a", json!({"name": "cam", "zones": []}).to_string(), "application/json", 422, Some("zones")),
        ("POST", "/api/v1/admin/devices".into(), "a", json!({"name": "cam", "zones": ["NOPE"]}).to_string(), "application/json", 422, Some("zones[0]")),
        ("POST", "/api/v1/admin/devices".into(), "a", json!({"name": "cam", "zones": ["Z1", "bad zone"]}).to_string(), "application/json", 422, Some("zones[1]")),
        ("POST", "/api/v1/wallet/top-ups".into(), "t", json!({"amount_cents": 100}).to_string(), "application/json", 400, Some("Idempotency-Key")),
    ];
    for (method, path, who, body, ctype, status, field) in cases {
        let token = match who {
            "t" => Some(tok.as_str()),
            "a" => Some(admin.as_str()),
            _ => None,
        };
        let before = snapshot(&app).await;
        let extra: &[(&str, &str)] = if path == "/api/v1/passes" {
            &[("Idempotency-Key", "bad-1")]
        } else {
            &[]
        };
        let r = raw(&app, method, &path, token, &body, ctype, extra).await;
        assert_problem(&r, status, field);
        assert_eq!(
            snapshot(&app).await,
            before,
            "{method} {path} {body:.80} changed something"
        );
    }

    // Query strings.
    let r = app
        .get("/api/v1/zones/Z1/slots?date=2026-13-01", None)
        .await;
    assert_problem(&r, 400, Some("date"));
    let r = app.get("/api/v1/zones/Z1/slots?day=2026-12-01", None).await;
    assert_problem(&r, 400, Some("day"));
    let r = app.get("/api/v1/zones/NOPE/slots", None).await;
    assert_problem(&r, 404, None);
    let r = app.get("/api/v1/admin/audit?limit=0", Some(&admin)).await;
    assert_problem(&r, 400, Some("limit"));
    let r = app.get("/no/such/route", None).await;
    assert_problem(&r, 404, None);
    // The quote is intact after all of this.
    let p = app.buy(&tok, &qid, "good-1").await;
    assert_eq!(p.status, 201, "{}", p.body);
}
