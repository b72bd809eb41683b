//! Trust defects, each with its test: what the city's rules say must hold, over the real router.
use crate::helpers::*;
use backend::domain::Role;
use chrono::{DateTime, Duration, Utc};
use serde_json::json;

async fn device(app: &TestApp, admin: &str, zones: &[&str]) -> String {
    let r = app
        .post(
            "/api/v1/admin/devices",
            Some(admin),
            json!({"name": "cam", "zones": zones}),
        )
        .await;
    assert_eq!(r.status, 201, "{}", r.body);
    assert_eq!(r.body["zones"], json!(zones));
    r.body["token"].as_str().unwrap().to_string()
}

async fn detect(app: &TestApp, device: &str, items: serde_json::Value) -> Resp {
    app.post(
        "/api/v1/controller/detections",
        Some(device),
        json!({ "detections": items }),
    )
    .await
}

fn rfc(t: DateTime<Utc>) -> String {
    t.to_rfc3339_opts(chrono::SecondsFormat::Secs, true)
}

#[tokio::test]
async fn an_admin_slot_override_settles_with_the_zone_policys_city_share() {
    let app = spawn_app().await;
    let admin = app.admin().await;
    app.zone(&admin, "Z1").await;
    let r = app.put("/api/v1/admin/zones/Z1/policy", Some(&admin), json!({"scenario": 2, "tau": 0.8, "target_gamma": 0.2, "city_share": 0.3, "peak_flow_veh_h": 300})).await;
    assert_eq!(r.status, 200, "{}", r.body);
    let start = hour_from_now(&app, 1);
    app.slot(&admin, "Z1", start, 1000, 5).await;
    let (t, _) = app.quick_user(Role::Driver).await;
    let v = app.vehicle(&t, "BUYER1").await;
    app.top_up(&t, 5000).await;
    let q = app.quote(&t, "Z1", start, &v).await;
    assert_eq!(
        app.buy(&t, q.body["id"].as_str().unwrap(), "k1")
            .await
            .status,
        201
    );
    let dev = device(&app, &admin, &["Z1"]).await;
    app.set_clock(start + Duration::minutes(20));
    let d = detect(
        &app,
        &dev,
        json!([{"plate": "OTHER1", "zone": "Z1", "seen_at": rfc(start + Duration::minutes(10))}]),
    )
    .await;
    assert_eq!(d.body["accepted"], 1, "{}", d.body);
    app.set_clock(start + Duration::minutes(61));
    let s = app
        .post(
            "/api/v1/admin/settlements",
            Some(&admin),
            json!({"zone": "Z1", "start": rfc(start)}),
        )
        .await;
    assert_eq!(s.status, 201, "{}", s.body);
    assert_eq!(s.body["city_share"], 0.3);
    assert_eq!(s.body["city_cents"], 300, "floor(1000 x 0.3)");
    assert_eq!(s.body["pool_cents"], 700);
    assert_eq!(app.ledger_audit().await, (0, 0));
}

#[tokio::test]
async fn a_quote_whose_vehicle_was_removed_cannot_be_bought() {
    let app = spawn_app().await;
    let admin = app.admin().await;
    app.zone(&admin, "Z1").await;
    let start = hour_from_now(&app, 1);
    app.slot(&admin, "Z1", start, 400, 5).await;
    let (t, _) = app.quick_user(Role::Driver).await;
    let v = app.vehicle(&t, "GONE1").await;
    app.top_up(&t, 1000).await;
    let q = app.quote(&t, "Z1", start, &v).await;
    assert_eq!(q.status, 201);
    let del = app
        .req(
            "DELETE",
            &format!("/api/v1/vehicles/{v}"),
            Some(&t),
            None,
            &[],
        )
        .await;
    assert_eq!(del.status, 204);
    let b = app.buy(&t, q.body["id"].as_str().unwrap(), "k1").await;
    assert_problem(&b, 409, Some("quote_id"));
    assert!(b.body["type"]
        .as_str()
        .unwrap()
        .ends_with("vehicle-removed"));
    assert_eq!(app.balance(&t).await, 1000, "nothing was charged");
    assert_eq!(app.count("SELECT count(*) FROM passes").await, 0);
    assert_eq!(app.ledger_audit().await, (0, 0));
}

#[tokio::test]
async fn a_slot_with_sales_cannot_go_back_to_draft_and_is_settled_whatever_its_status() {
    let app = spawn_app().await;
    let admin = app.admin().await;
    app.zone(&admin, "Z1").await;
    let start = hour_from_now(&app, 1);
    app.slot(&admin, "Z1", start, 500, 5).await;
    let (t, _) = app.quick_user(Role::Driver).await;
    let v = app.vehicle(&t, "SOLD1").await;
    app.top_up(&t, 1000).await;
    let q = app.quote(&t, "Z1", start, &v).await;
    assert_eq!(
        app.buy(&t, q.body["id"].as_str().unwrap(), "k1")
            .await
            .status,
        201
    );
    let r = app
        .put(
            &format!("/api/v1/admin/zones/Z1/slots/{}", rfc(start)),
            Some(&admin),
            json!({"price_cents": 500, "capacity": 5, "tau": 0.8, "status": "draft"}),
        )
        .await;
    assert_problem(&r, 409, Some("status"));
    assert_eq!(
        app.count("SELECT count(*) FROM slots WHERE status = 'published'")
            .await,
        1
    );
    // A slot that reached draft with sales anyway (data from before this rule) is still settled.
    sqlx::query("UPDATE slots SET status = 'draft'")
        .execute(&app.state.pool)
        .await
        .unwrap();
    app.set_clock(start + Duration::minutes(61));
    assert_eq!(
        backend::domain::settlement::settle_due(&app.state.pool, app.state.clock.now())
            .await
            .unwrap(),
        1
    );
    assert_eq!(app.count("SELECT count(*) FROM settlements").await, 1);
    assert_eq!(app.ledger_audit().await, (0, 0));
}

#[tokio::test]
async fn republishing_a_day_leaves_the_hours_that_are_over_as_they_were() {
    let app = spawn_app().await;
    let admin = app.admin().await;
    app.zone(&admin, "Z1").await;
    let r = app.put("/api/v1/admin/zones/Z1/policy", Some(&admin), json!({"scenario": 2, "tau": 0.8, "target_gamma": 0.2, "city_share": 0.1, "peak_flow_veh_h": 300})).await;
    assert_eq!(r.status, 200);
    let tomorrow = app.today() + Duration::days(1);
    let run = app
        .post(
            "/api/v1/admin/pricing-runs",
            Some(&admin),
            json!({"date": tomorrow.to_string()}),
        )
        .await;
    assert_eq!(run.status, 201, "{}", run.body);
    let id = run.body["id"].as_str().unwrap().to_string();
    let p = app
        .post(
            &format!("/api/v1/admin/pricing-runs/{id}/publish"),
            Some(&admin),
            json!({}),
        )
        .await;
    assert_eq!(p.status, 200, "{}", p.body);
    // A pass for 09:00, bought at 08:50; then the day goes on to 10:30.
    let nine = app.tz().slot_at(tomorrow, 9).unwrap();
    app.set_clock(nine - Duration::minutes(10));
    let (t, _) = app.quick_user(Role::Driver).await;
    let v = app.vehicle(&t, "EARLY1").await;
    app.top_up(&t, 50_000).await;
    let q = app.quote(&t, "Z1", nine, &v).await;
    assert_eq!(q.status, 201, "{}", q.body);
    assert_eq!(
        app.buy(&t, q.body["id"].as_str().unwrap(), "k1")
            .await
            .status,
        201
    );
    app.set_clock(nine + Duration::minutes(90));
    let run2 = app
        .post(
            "/api/v1/admin/pricing-runs",
            Some(&admin),
            json!({"date": tomorrow.to_string()}),
        )
        .await;
    assert_eq!(run2.status, 201, "{}", run2.body);
    let id2 = run2.body["id"].as_str().unwrap().to_string();
    // The new run would give the past 09:00 hour less capacity than it sold.
    sqlx::query(
        "UPDATE pricing_run_slots SET capacity = 0 WHERE run_id = $1::uuid AND start_at = $2",
    )
    .bind(&id2)
    .bind(nine)
    .execute(&app.state.pool)
    .await
    .unwrap();
    let cap_before = app
        .count(&format!(
            "SELECT capacity::bigint FROM slots WHERE zone = 'Z1' AND start_at = '{}'",
            nine.to_rfc3339()
        ))
        .await;
    let p2 = app
        .post(
            &format!("/api/v1/admin/pricing-runs/{id2}/publish"),
            Some(&admin),
            json!({}),
        )
        .await;
    assert_eq!(p2.status, 200, "{}", p2.body);
    assert_eq!(
        app.count(&format!(
            "SELECT capacity::bigint FROM slots WHERE zone = 'Z1' AND start_at = '{}'",
            nine.to_rfc3339()
        ))
        .await,
        cap_before,
        "an hour that is over keeps its capacity"
    );
    assert_eq!(
        app.count("SELECT count(*) FROM passes WHERE status = 'active'")
            .await,
        1
    );
}

#[tokio::test]
async fn a_password_less_synthetic_driver_cannot_sign_in_and_gets_401() {
    let app = spawn_app().await;
    sqlx::query("INSERT INTO users (id, email, name, role, password_hash, created_at) VALUES (gen_random_uuid(), 'twin@synthetic.example', 'Synthetic driver', 'driver', '!', now())")
        .execute(&app.state.pool)
        .await
        .unwrap();
    for password in ["", "!", "anything at all"] {
        let r = app
            .post(
                "/api/v1/auth/login",
                None,
                json!({"email": "twin@synthetic.example", "password": password}),
            )
            .await;
        assert_problem(&r, 401, None);
    }
}

#[tokio::test]
async fn session_cookies_are_secure_exactly_when_the_public_url_is_https() {
    for (url, secure) in [
        ("https://pass.city.example", true),
        ("http://127.0.0.1:8080", false),
    ] {
        let app = spawn_app_with(|c| c.public_url = url.into()).await;
        let r = app
            .post(
                "/api/v1/auth/register",
                None,
                json!({"email": "c@example.org", "password": "correct horse battery", "name": "C"}),
            )
            .await;
        assert_eq!(r.status, 201);
        let cookie = r.headers.get("set-cookie").unwrap().to_str().unwrap();
        assert_eq!(cookie.contains("; Secure"), secure, "{url}: {cookie}");
        assert!(cookie.contains("HttpOnly"));
    }
}

#[tokio::test]
async fn a_panicking_handler_answers_a_500_problem_body_with_the_request_id() {
    use tower::ServiceExt;
    let app = spawn_app().await;
    let router = backend::startup::with_middleware(axum::Router::new().route(
        "/boom",
        axum::routing::get(|| async {
            if std::hint::black_box(true) {
                panic!("column type drift");
            }
            "unreachable"
        }),
    ))
    .with_state(app.state.clone());
    let resp = router
        .oneshot(
            axum::http::Request::get("/boom")
                .header("x-request-id", "req-panic-1")
                .body(axum::body::Body::empty())
                .unwrap(),
        )
        .await
        .unwrap();
    assert_eq!(resp.status(), 500);
    assert_eq!(
        resp.headers().get("content-type").unwrap(),
        "application/problem+json"
    );
    assert_eq!(resp.headers().get("x-request-id").unwrap(), "req-panic-1");
    let body = axum::body::to_bytes(resp.into_body(), 1 << 16)
        .await
        .unwrap();
    let v: serde_json::Value = serde_json::from_slice(&body).unwrap();
    assert_eq!(v["status"], 500);
    assert_eq!(v["request_id"], "req-panic-1");
    assert!(
        !v["detail"].as_str().unwrap().contains("drift"),
        "no internals leak: {v}"
    );
}

#[tokio::test]
async fn a_request_without_a_sane_id_gets_a_new_uuid_in_its_header_and_problem_body() {
    use tower::ServiceExt;
    let app = spawn_app().await;
    let router = backend::startup::router(app.state.clone());
    for sent in [None, Some("not sane!"), Some(&*"x".repeat(65))] {
        let mut req = axum::http::Request::get("/api/v1/no-such-route");
        if let Some(id) = sent {
            req = req.header("x-request-id", id);
        }
        let resp = router
            .clone()
            .oneshot(req.body(axum::body::Body::empty()).unwrap())
            .await
            .unwrap();
        assert_eq!(resp.status(), 404);
        let id = resp
            .headers()
            .get("x-request-id")
            .unwrap()
            .to_str()
            .unwrap()
            .to_string();
        assert!(uuid::Uuid::parse_str(&id).is_ok(), "{sent:?} -> {id}");
        let body = axum::body::to_bytes(resp.into_body(), 1 << 16)
            .await
            .unwrap();
        let v: serde_json::Value = serde_json::from_slice(&body).unwrap();
        assert_eq!(v["request_id"], id.as_str(), "{sent:?}");
    }
}

#[tokio::test]
async fn delay_tables_are_keyed_by_grid_sims_behaviour_and_computed_once_per_key() {
    let app = spawn_app().await;
    let fp = backend::domain::delay_tables::grid_sim_fingerprint();
    assert!(fp.starts_with("fp-") && fp.len() == 19, "{fp}");
    assert_eq!(fp, backend::domain::delay_tables::grid_sim_fingerprint());
    let small = backend::domain::delay_tables::SweepParams::small();
    assert!(small.key().contains(fp), "{}", small.key());
    // One tiny sweep requested four times at once: one computation, one stored table.
    let tiny = backend::domain::delay_tables::SweepParams {
        flows: vec![100.0],
        gammas: vec![0.2],
        taus: vec![0.8],
        duration_s: 600.0,
        warmup_s: 60.0,
        ..backend::domain::delay_tables::SweepParams::small()
    };
    let state = std::sync::Arc::new(app.state.clone());
    let tasks: Vec<_> = (0..4)
        .map(|_| {
            let (s, p) = (state.clone(), tiny.clone());
            tokio::spawn(async move {
                backend::domain::delay_tables::get_or_compute(
                    &s.pool,
                    &s.delay_cache,
                    s.clock.now(),
                    &p,
                )
                .await
                .unwrap()
                .id
            })
        })
        .collect();
    let mut ids = Vec::new();
    for t in tasks {
        ids.push(t.await.unwrap());
    }
    assert!(ids.iter().all(|i| *i == ids[0]));
    assert_eq!(app.count("SELECT count(*) FROM delay_tables").await, 1);
    // A long computation of one key does not hold up another key: the tiny table is served
    // (from memory) while a larger one is still being computed.
    let big = backend::domain::delay_tables::SweepParams {
        flows: vec![100.0, 200.0, 300.0],
        seeds: vec![1, 2],
        ..backend::domain::delay_tables::SweepParams::small()
    };
    let (s2, b2) = (state.clone(), big.clone());
    let long = tokio::spawn(async move {
        backend::domain::delay_tables::get_or_compute(
            &s2.pool,
            &s2.delay_cache,
            s2.clock.now(),
            &b2,
        )
        .await
    });
    tokio::time::sleep(std::time::Duration::from_millis(100)).await;
    let again = backend::domain::delay_tables::get_or_compute(
        &state.pool,
        &state.delay_cache,
        state.clock.now(),
        &tiny,
    )
    .await
    .unwrap();
    assert_eq!(again.id, ids[0]);
    assert!(
        !long.is_finished(),
        "the other key's computation is still running"
    );
    long.await.unwrap().unwrap();
    assert_eq!(app.count("SELECT count(*) FROM delay_tables").await, 2);
}

#[tokio::test]
async fn detections_are_refused_for_foreign_zones_settled_hours_and_old_times_and_stored_once() {
    let app = spawn_app().await;
    let admin = app.admin().await;
    app.zone(&admin, "Z1").await;
    app.zone(&admin, "Z2").await;
    let start = hour_from_now(&app, 1);
    app.slot(&admin, "Z1", start, 300, 5).await;
    let dev = device(&app, &admin, &["Z1"]).await;
    app.set_clock(start + Duration::minutes(30));
    let at = rfc(start + Duration::minutes(10));
    // The feed of a zone outside the device's list: 403.
    let f = app
        .get(
            &format!(
                "/api/v1/controller/entitlements?zone=Z2&at={}",
                crate::purchases::urlencode(&at)
            ),
            Some(&dev),
        )
        .await;
    assert_problem(&f, 403, None);
    let d = detect(
        &app,
        &dev,
        json!([
            {"plate": "AAA111", "zone": "Z1", "seen_at": at},
            {"plate": "AAA111", "zone": "Z1", "seen_at": rfc(start + Duration::minutes(20))},
            {"plate": "BBB222", "zone": "Z2", "seen_at": at},
            {"plate": "CCC333", "zone": "Z1", "seen_at": rfc(start - Duration::hours(3))},
            {"plate": "DDD444", "zone": "Z1", "seen_at": rfc(start + Duration::hours(2))},
        ]),
    )
    .await;
    assert_eq!(d.status, 202, "{}", d.body);
    assert_eq!(d.body["accepted"], 2);
    assert_eq!(d.body["duplicates"], 1);
    let reasons: Vec<(u64, String)> = d.body["rejected"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| {
            (
                r["index"].as_u64().unwrap(),
                r["reason"].as_str().unwrap().to_string(),
            )
        })
        .collect();
    assert_eq!(reasons.len(), 3, "{reasons:?}");
    assert!(
        reasons[0].0 == 2 && reasons[0].1.starts_with("zone:"),
        "{reasons:?}"
    );
    assert!(
        reasons[1].0 == 3 && reasons[1].1.starts_with("seen_at: older"),
        "{reasons:?}"
    );
    assert!(
        reasons[2].0 == 4 && reasons[2].1.starts_with("seen_at: in the future"),
        "{reasons:?}"
    );
    assert_eq!(app.count("SELECT count(*) FROM detections").await, 1);
    // After the hour is settled, its detections are refused.
    app.set_clock(start + Duration::minutes(61));
    assert_eq!(
        backend::domain::settlement::settle_due(&app.state.pool, app.state.clock.now())
            .await
            .unwrap(),
        1
    );
    let late = detect(
        &app,
        &dev,
        json!([{"plate": "EEE555", "zone": "Z1", "seen_at": at}]),
    )
    .await;
    assert_eq!(late.body["accepted"], 0, "{}", late.body);
    assert!(late.body["rejected"][0]["reason"]
        .as_str()
        .unwrap()
        .contains("settled"));
    assert_eq!(app.count("SELECT count(*) FROM detections").await, 1);
    // MAX_DETECTIONS items fit in one request.
    let now = app.state.clock.now();
    let many: Vec<serde_json::Value> = (0..backend::domain::entitlements::MAX_DETECTIONS)
        .map(|i| json!({"plate": format!("P{i:07}"), "zone": "Z1", "seen_at": now.to_rfc3339_opts(chrono::SecondsFormat::Nanos, false)}))
        .collect();
    let big = detect(&app, &dev, json!(many)).await;
    assert_eq!(big.status, 202, "{}", big.body);
    assert_eq!(
        big.body["accepted"].as_u64().unwrap() as usize,
        backend::domain::entitlements::MAX_DETECTIONS
    );
}

#[tokio::test]
async fn the_openapi_document_names_every_refusal_with_the_problem_content_type() {
    let app = spawn_app().await;
    let doc = app.get("/api/openapi.json", None).await.body;
    let mut ops = 0;
    for (path, item) in doc["paths"].as_object().unwrap() {
        for (method, op) in item.as_object().unwrap() {
            ops += 1;
            let responses = op["responses"].as_object().unwrap();
            let secured = op["security"].as_array().is_some_and(|s| !s.is_empty());
            if secured {
                for code in ["401", "403"] {
                    assert!(responses.contains_key(code), "{method} {path} {code}");
                }
            }
            if op.get("requestBody").is_some() {
                for code in ["400", "413", "415", "422"] {
                    assert!(responses.contains_key(code), "{method} {path} {code}");
                }
            }
            assert!(responses.contains_key("503"), "{method} {path}");
            for (code, r) in responses {
                if let Some(c) = r["content"].as_object() {
                    assert!(
                        c.get("application/json").is_none_or(|j| {
                            j["schema"]["$ref"] != "#/components/schemas/Problem"
                        }),
                        "{method} {path} {code}: a problem documented as application/json"
                    );
                }
            }
        }
    }
    assert!(ops >= 41, "{ops} operations");
    // The server answers what the document says: a driver route without a token.
    let r = app.get("/api/v1/vehicles", None).await;
    assert_problem(&r, 401, None);
}

#[tokio::test]
async fn the_openapi_document_puts_each_parameter_where_it_goes_and_bodies_keep_to_it() {
    let app = spawn_app().await;
    let doc = app.get("/api/openapi.json", None).await.body;
    for (path, item) in doc["paths"].as_object().unwrap() {
        for (method, op) in item.as_object().unwrap() {
            for p in op["parameters"].as_array().into_iter().flatten() {
                let name = p["name"].as_str().unwrap();
                let ty = &p["schema"]["type"];
                match p["in"].as_str().unwrap() {
                    "path" => assert!(
                        path.contains(&format!("{{{name}}}")),
                        "{method} {path}: {name} is documented in the path"
                    ),
                    "query" => assert!(
                        ty != "null" && !ty.as_array().is_some_and(|t| t.contains(&json!("null"))),
                        "{method} {path}: query parameter {name} is nullable"
                    ),
                    _ => {}
                }
            }
        }
    }
    let admin = app.admin().await;
    // JSON Schema's integer admits 46.0: so does the server.
    let r = app
        .put(
            "/api/v1/admin/zones/WF",
            Some(&admin),
            json!({"name": "Whole", "grid_row": 2.0, "grid_col": 3, "intersections": 9.0}),
        )
        .await;
    assert_eq!(r.status, 200, "{}", r.body);
    assert_eq!(r.body["grid_row"], 2);
    let r = app
        .put(
            "/api/v1/admin/zones/WF",
            Some(&admin),
            json!({"name": "Whole", "grid_row": 2.5, "grid_col": 3}),
        )
        .await;
    assert_problem(&r, 422, Some("grid_row"));
    // A NUL that PostgreSQL's text cannot hold is refused before it gets there.
    let r = app
        .put(
            "/api/v1/admin/zones/WF",
            Some(&admin),
            json!({"name": "a\u{0}b", "grid_row": 2, "grid_col": 3}),
        )
        .await;
    assert_problem(&r, 422, Some("name"));
    let r = app
        .post(
            "/api/v1/auth/login",
            None,
            json!({"email": "a\u{0}@example.org", "password": "long enough"}),
        )
        .await;
    assert_problem(&r, 401, None);
}

#[tokio::test]
async fn in_webhook_mode_the_wallet_page_tops_up_pending_and_shows_it() {
    let app =
        spawn_app_with(|c| c.payments = Some(backend::infra::config::PaymentMode::Webhook)).await;
    let (t, _) = app.quick_user(Role::Driver).await;
    let (st, to) = page(
        &app,
        &t,
        "POST",
        "/wallet/top-up",
        &[("amount", "12.50"), ("key", "form-1")],
    )
    .await;
    assert_eq!(st, 303, "{to}");
    assert!(to.starts_with("/wallet?msg=top-up-pending"), "{to}");
    // The same form submitted twice is one top-up.
    page(
        &app,
        &t,
        "POST",
        "/wallet/top-up",
        &[("amount", "12.50"), ("key", "form-1")],
    )
    .await;
    assert_eq!(
        app.count("SELECT count(*) FROM top_ups WHERE status = 'pending'")
            .await,
        1
    );
    assert_eq!(
        app.balance(&t).await,
        0,
        "nothing is credited before the provider confirms"
    );
    let (st, html) = page(&app, &t, "GET", "/wallet?msg=top-up-pending", &[]).await;
    assert_eq!(st, 200);
    assert!(
        html.contains("Pending top-ups") && html.contains("$12.50"),
        "{html}"
    );
    assert!(html.contains("credited when it confirms"));
}

#[tokio::test]
async fn the_admin_creates_a_device_on_its_page_sees_its_token_once_and_revokes_it() {
    let app = spawn_app().await;
    let admin = app.admin().await;
    app.zone(&admin, "Z1").await;
    app.zone(&admin, "Z2").await;
    let (st, html) = page(
        &app,
        &admin,
        "POST",
        "/admin/devices",
        &[("name", "North cams"), ("zones", "Z1"), ("zones", "Z2")],
    )
    .await;
    assert_eq!(st, 201, "{html}");
    let token = html
        .split("<code id=\"device-token\">")
        .nth(1)
        .and_then(|s| s.split('<').next())
        .unwrap()
        .to_string();
    assert!(token.starts_with("ppd_"));
    let at = crate::purchases::urlencode(&rfc(app.state.clock.now()));
    for z in ["Z1", "Z2"] {
        let f = app
            .get(
                &format!("/api/v1/controller/entitlements?zone={z}&at={at}"),
                Some(&token),
            )
            .await;
        assert_eq!(f.status, 200, "{z}: {}", f.body);
    }
    // The list shows it without its token; a form without zones is refused and creates nothing.
    let (_, list) = page(&app, &admin, "GET", "/admin/devices", &[]).await;
    assert!(list.contains("North cams") && list.contains("Z1, Z2") && !list.contains(&token));
    let (st, _) = page(
        &app,
        &admin,
        "POST",
        "/admin/devices",
        &[("name", "No zones")],
    )
    .await;
    assert_eq!(st, 422);
    assert_eq!(app.count("SELECT count(*) FROM devices").await, 1);
    let id: uuid::Uuid = sqlx::query_scalar("SELECT id FROM devices")
        .fetch_one(&app.state.pool)
        .await
        .unwrap();
    let (st, to) = page(
        &app,
        &admin,
        "POST",
        &format!("/admin/devices/{id}/revoke"),
        &[],
    )
    .await;
    assert_eq!((st, to.starts_with("/admin/devices")), (303, true), "{to}");
    let f = app
        .get(
            &format!("/api/v1/controller/entitlements?zone=Z1&at={at}"),
            Some(&token),
        )
        .await;
    assert_problem(&f, 401, None);
    // A driver cannot reach the page.
    let (t, _) = app.quick_user(Role::Driver).await;
    let (st, _) = page(&app, &t, "GET", "/admin/devices", &[]).await;
    assert_eq!(st, 403);
}
