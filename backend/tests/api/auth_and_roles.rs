use crate::helpers::*;
use backend::domain::Role;
use serde_json::json;

#[tokio::test]
async fn roles_tokens_and_ownership_are_enforced() {
    let app = spawn_app().await;
    let admin = app.admin().await;
    app.zone(&admin, "Z1").await;
    let start = hour_from_now(&app, 1);
    app.slot(&admin, "Z1", start, 100, 5).await;
    let (alice, _) = app.register("alice@example.org").await;
    let (bob, _) = app.register("bob@example.org").await;
    let alice_car = app.vehicle(&alice, "ALICE1").await;

    // A plate belongs to one account at a time.
    let dup = app
        .post("/api/v1/vehicles", Some(&bob), json!({"plate": "alice-1"}))
        .await;
    assert_problem(&dup, 409, Some("plate"));

    // Bob cannot quote for Alice's car, nor delete it.
    let q = app.quote(&bob, "Z1", start, &alice_car).await;
    assert_problem(&q, 422, Some("vehicle_id"));
    let del = app
        .req(
            "DELETE",
            &format!("/api/v1/vehicles/{alice_car}"),
            Some(&bob),
            None,
            &[],
        )
        .await;
    assert_problem(&del, 404, None);
    // Bob cannot buy with Alice's quote, nor cancel Alice's pass.
    app.top_up(&alice, 1000).await;
    app.top_up(&bob, 1000).await;
    let aq = app.quote(&alice, "Z1", start, &alice_car).await;
    let stolen = app.buy(&bob, aq.body["id"].as_str().unwrap(), "b1").await;
    assert_problem(&stolen, 404, Some("quote_id"));
    let ap = app.buy(&alice, aq.body["id"].as_str().unwrap(), "a1").await;
    assert_eq!(ap.status, 201);
    let c = app
        .post(
            &format!("/api/v1/passes/{}/cancel", ap.body["id"].as_str().unwrap()),
            Some(&bob),
            json!({}),
        )
        .await;
    assert_problem(&c, 404, None);
    assert_eq!(app.get("/api/v1/passes", Some(&bob)).await.body, json!([]));

    // Drivers get 403 on admin and controller routes.
    let r = app
        .put(
            "/api/v1/admin/zones/Z9",
            Some(&alice),
            json!({"name": "x", "grid_row": 0, "grid_col": 0}),
        )
        .await;
    assert_problem(&r, 403, None);
    let r = app.get("/api/v1/admin/audit", Some(&alice)).await;
    assert_problem(&r, 403, None);
    let r = app
        .get(
            "/api/v1/controller/entitlements?zone=Z1&at=2026-01-01T00:00:00Z",
            Some(&alice),
        )
        .await;
    assert_problem(&r, 403, None);
    // Finance users are not admins.
    let (fin, _) = app.quick_user(Role::Finance).await;
    let r = app
        .post("/api/v1/admin/devices", Some(&fin), json!({"name": "d"}))
        .await;
    assert_problem(&r, 403, None);

    // A controller token reaches only controller routes.
    let d = app
        .post(
            "/api/v1/admin/devices",
            Some(&admin),
            json!({"name": "signal", "zones": ["Z1"]}),
        )
        .await;
    let dt = d.body["token"].as_str().unwrap();
    assert_problem(&app.get("/api/v1/me", Some(dt)).await, 403, None);
    assert_problem(&app.get("/api/v1/vehicles", Some(dt)).await, 403, None);
    assert_problem(&app.get("/api/v1/admin/audit", Some(dt)).await, 403, None);
    assert_eq!(
        app.get(
            "/api/v1/controller/entitlements?zone=Z1&at=2026-01-01T00:00:00Z",
            Some(dt)
        )
        .await
        .status,
        200
    );
    // No token at all: 401.
    assert_problem(&app.get("/api/v1/me", None).await, 401, None);
    assert_problem(&app.get("/api/v1/me", Some("pps_forged")).await, 401, None);

    // Admin actions are audited with who did them.
    let audit = app.get("/api/v1/admin/audit", Some(&admin)).await;
    let actions: Vec<&str> = audit
        .body
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["action"].as_str().unwrap())
        .collect();
    assert!(
        actions.contains(&"zone.upsert")
            && actions.contains(&"slot.set")
            && actions.contains(&"device.create"),
        "{actions:?}"
    );
}

#[tokio::test]
async fn login_issues_a_new_session_and_cookie_requests_need_csrf() {
    let app = spawn_app().await;
    let (first, _) = app.register("carol@example.org").await;
    let login = app
        .post(
            "/api/v1/auth/login",
            None,
            json!({"email": "Carol@Example.org", "password": "correct horse battery"}),
        )
        .await;
    assert_eq!(login.status, 200, "{}", login.body);
    let token = login.body["token"].as_str().unwrap().to_string();
    assert_ne!(token, first, "a login issues a fresh session id");
    let cookie = login
        .headers
        .get("set-cookie")
        .unwrap()
        .to_str()
        .unwrap()
        .to_string();
    assert!(
        cookie.contains("HttpOnly") && cookie.contains("SameSite=Lax"),
        "{cookie}"
    );
    let csrf = login.body["csrf_token"].as_str().unwrap().to_string();
    let cookie_hdr = format!("pp_session={token}");

    // A cross-site form post with only the cookie is refused and changes nothing.
    let r = app
        .req(
            "POST",
            "/api/v1/vehicles",
            None,
            Some(json!({"plate": "CSRF1"})),
            &[("cookie", &cookie_hdr), ("sec-fetch-site", "cross-site")],
        )
        .await;
    assert_problem(&r, 403, None);
    assert_eq!(app.count("SELECT count(*) FROM vehicles").await, 0);
    // With the CSRF token (or from the same origin) it works; safe methods need neither.
    let r = app
        .req(
            "POST",
            "/api/v1/vehicles",
            None,
            Some(json!({"plate": "CSRF1"})),
            &[("cookie", &cookie_hdr), ("x-csrf-token", &csrf)],
        )
        .await;
    assert_eq!(r.status, 201, "{}", r.body);
    let r = app
        .req(
            "POST",
            "/api/v1/vehicles",
            None,
            Some(json!({"plate": "CSRF2"})),
            &[("cookie", &cookie_hdr), ("sec-fetch-site", "same-origin")],
        )
        .await;
    assert_eq!(r.status, 201, "{}", r.body);
    let r = app
        .req(
            "GET",
            "/api/v1/vehicles",
            None,
            None,
            &[("cookie", &cookie_hdr)],
        )
        .await;
    assert_eq!(r.body.as_array().unwrap().len(), 2);

    // Wrong password: 401. Logout ends the session.
    let bad = app
        .post(
            "/api/v1/auth/login",
            None,
            json!({"email": "carol@example.org", "password": "wrong password"}),
        )
        .await;
    assert_problem(&bad, 401, None);
    let out = app
        .req("POST", "/api/v1/auth/logout", Some(&token), None, &[])
        .await;
    assert_eq!(out.status, 204);
    assert_problem(&app.get("/api/v1/me", Some(&token)).await, 401, None);
    assert_eq!(app.get("/api/v1/me", Some(&first)).await.status, 200);
}

#[tokio::test]
async fn login_is_rate_limited_per_ip() {
    let app = spawn_app_with(|c| c.login_rate_per_min = 5).await;
    app.register("dave@example.org").await;
    let mut statuses = Vec::new();
    for _ in 0..8 {
        statuses.push(
            app.post(
                "/api/v1/auth/login",
                None,
                json!({"email": "dave@example.org", "password": "wrong password"}),
            )
            .await
            .status,
        );
    }
    assert_eq!(&statuses[..5], &[401; 5]);
    assert_eq!(&statuses[5..], &[429; 3]);
    let r = app
        .post(
            "/api/v1/auth/login",
            None,
            json!({"email": "dave@example.org", "password": "correct horse battery"}),
        )
        .await;
    assert_problem(&r, 429, None);
    assert!(r.headers.get("retry-after").is_some());
}

#[tokio::test]
async fn the_simulated_clock_moves_forward_only_and_is_absent_otherwise() {
    let app = spawn_app().await;
    let admin = app.admin().await;
    let later = app.state.clock.now() + chrono::Duration::hours(5);
    let r = app
        .post(
            "/api/v1/admin/clock",
            Some(&admin),
            json!({"now": later.to_rfc3339()}),
        )
        .await;
    assert_eq!(r.status, 200, "{}", r.body);
    assert_eq!(app.state.clock.now(), later);
    let r = app
        .post(
            "/api/v1/admin/clock",
            Some(&admin),
            json!({"now": (later - chrono::Duration::hours(1)).to_rfc3339()}),
        )
        .await;
    assert_problem(&r, 409, Some("now"));

    let real = spawn_app_with(|c| c.simulated_clock = false).await;
    let admin = real.admin().await;
    let r = real
        .post(
            "/api/v1/admin/clock",
            Some(&admin),
            json!({"now": later.to_rfc3339()}),
        )
        .await;
    assert_problem(&r, 404, None);
    // The route exists for everyone, as documented: no token 401, a driver 403.
    let body = json!({"now": later.to_rfc3339()});
    let r = real.post("/api/v1/admin/clock", None, body.clone()).await;
    assert_problem(&r, 401, None);
    let (driver, _) = real.quick_user(Role::Driver).await;
    let r = real.post("/api/v1/admin/clock", Some(&driver), body).await;
    assert_problem(&r, 403, None);
}
