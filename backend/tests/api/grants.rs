//! Authority grants: who may grant, what is refused, the feed's entries, settlement (a granted
//! plate gets no rebate) and capacity (a slot sells at most capacity - granted).
use crate::helpers::*;
use crate::purchases::urlencode;
use backend::domain::Role;
use chrono::{DateTime, Duration, Utc};
use serde_json::{json, Value};

fn rfc(t: DateTime<Utc>) -> String {
    t.to_rfc3339_opts(chrono::SecondsFormat::Secs, true)
}

async fn grant(app: &TestApp, admin: &str, body: Value) -> Value {
    let r = app.post("/api/v1/admin/grants", Some(admin), body).await;
    assert_eq!(r.status, 201, "{}", r.body);
    r.body
}

async fn device(app: &TestApp, admin: &str, zones: &[&str]) -> String {
    let r = app
        .post(
            "/api/v1/admin/devices",
            Some(admin),
            json!({"name": "signals", "zones": zones}),
        )
        .await;
    assert_eq!(r.status, 201, "{}", r.body);
    r.body["token"].as_str().unwrap().to_string()
}

async fn feed(app: &TestApp, device: &str, zone: &str, at: DateTime<Utc>) -> Value {
    let r = app
        .get(
            &format!(
                "/api/v1/controller/entitlements?zone={zone}&at={}",
                urlencode(&rfc(at))
            ),
            Some(device),
        )
        .await;
    assert_eq!(r.status, 200, "{}", r.body);
    r.body
}

async fn slot_of(app: &TestApp, zone: &str, start: DateTime<Utc>) -> Value {
    let r = app
        .get(
            &format!(
                "/api/v1/zones/{zone}/slots?date={}",
                app.state.config.city_tz.date_of(start)
            ),
            None,
        )
        .await;
    assert_eq!(r.status, 200, "{}", r.body);
    r.body
        .as_array()
        .unwrap()
        .iter()
        .find(|s| {
            s["start"]
                .as_str()
                .map(|t| t.parse::<DateTime<Utc>>().unwrap())
                == Some(start)
        })
        .cloned()
        .expect("the slot")
}

#[tokio::test]
async fn bad_grants_are_refused_naming_the_field_and_only_admins_may_grant() {
    let app = spawn_app().await;
    let admin = app.admin().await;
    app.zone(&admin, "Z1").await;
    let now = app.state.clock.now();
    let cases = [
        (json!({"plate": "BUS1", "kind": "taxi"}), "kind"),
        (json!({"plate": "x", "kind": "transit"}), "plate"),
        (json!({"plate": "BUS 1!", "kind": "transit"}), "plate"),
        (
            json!({"plate": "BUS1", "kind": "transit", "from": rfc(now + Duration::hours(2)), "to": rfc(now + Duration::hours(1))}),
            "to",
        ),
        (
            json!({"plate": "BUS1", "kind": "transit", "from": rfc(now + Duration::hours(1)), "to": rfc(now + Duration::hours(1))}),
            "to",
        ),
        (
            json!({"plate": "BUS1", "kind": "transit", "from": "noon"}),
            "from",
        ),
        (
            json!({"plate": "BUS1", "kind": "transit", "zones": ["NOPE"]}),
            "zones[0]",
        ),
        (
            json!({"plate": "BUS1", "kind": "transit", "zones": []}),
            "zones",
        ),
        (
            json!({"plate": "BUS1", "kind": "transit", "level": 4}),
            "level",
        ),
        (
            json!({"plate": "BUS1", "kind": "transit", "level": "high"}),
            "level",
        ),
        (json!({"plate": "BUS1"}), "kind"),
    ];
    for (body, field) in cases {
        let r = app
            .post("/api/v1/admin/grants", Some(&admin), body.clone())
            .await;
        assert_problem(&r, 422, Some(field));
    }
    // Drivers, finance and devices are refused (403); nobody signed in, 401.
    let (driver, _) = app.quick_user(Role::Driver).await;
    let (finance, _) = app.quick_user(Role::Finance).await;
    let dev = device(&app, &admin, &["Z1"]).await;
    let ok = json!({"plate": "BUS1", "kind": "transit"});
    for who in [&driver, &finance, &dev] {
        let r = app
            .post("/api/v1/admin/grants", Some(who), ok.clone())
            .await;
        assert_problem(&r, 403, None);
        let r = app.get("/api/v1/admin/grants", Some(who)).await;
        assert_problem(&r, 403, None);
    }
    let r = app.post("/api/v1/admin/grants", None, ok.clone()).await;
    assert_problem(&r, 401, None);
    assert_eq!(app.count("SELECT count(*) FROM grants").await, 0);
    assert_eq!(
        app.count("SELECT count(*) FROM audit_log WHERE action LIKE 'grant.%'")
            .await,
        0
    );
    // A good one: 201 with the fields, the default level of its kind and who granted it.
    let g = grant(
        &app,
        &admin,
        json!({"plate": "bus-1", "kind": "emergency", "zones": ["Z1"], "note": "ambulance 12"}),
    )
    .await;
    assert_eq!(g["plate"], "BUS1");
    assert_eq!(g["level"], 3);
    assert_eq!(g["zones"], json!(["Z1"]));
    assert_eq!(g["to"], Value::Null);
    assert_eq!(g["note"], "ambulance 12");
    assert!(g["granted_by"].as_str().unwrap().ends_with("@test.example"));
    let id = g["id"].as_str().unwrap().to_string();
    // Ending it: drivers cannot; an admin can (audit-logged), twice changes nothing more.
    let r = app
        .req(
            "DELETE",
            &format!("/api/v1/admin/grants/{id}"),
            Some(&driver),
            None,
            &[],
        )
        .await;
    assert_problem(&r, 403, None);
    let r = app
        .req(
            "DELETE",
            &format!("/api/v1/admin/grants/{id}"),
            Some(&admin),
            None,
            &[],
        )
        .await;
    assert_eq!(r.status, 200, "{}", r.body);
    assert!(r.body["ended_at"].is_string());
    let r = app
        .req(
            "DELETE",
            &format!("/api/v1/admin/grants/{id}"),
            Some(&admin),
            None,
            &[],
        )
        .await;
    assert_eq!(r.status, 200, "{}", r.body);
    let r = app
        .req(
            "DELETE",
            &format!("/api/v1/admin/grants/{}", uuid::Uuid::new_v4()),
            Some(&admin),
            None,
            &[],
        )
        .await;
    assert_problem(&r, 404, None);
    let actions: Vec<String> =
        sqlx::query_scalar("SELECT action FROM audit_log WHERE action LIKE 'grant.%' ORDER BY id")
            .fetch_all(&app.state.pool)
            .await
            .unwrap();
    assert_eq!(actions, ["grant.create", "grant.end"]);
}

#[tokio::test]
async fn granted_plates_are_in_the_feed_at_their_level_and_get_no_rebate() {
    let app = spawn_app().await;
    let admin = app.admin().await;
    app.zone(&admin, "Z1").await;
    app.zone(&admin, "Z2").await;
    let start = hour_from_now(&app, 1);
    app.slot(&admin, "Z1", start, 1000, 10).await;
    // A pass holder (also granted at level 1 for delivery: one entry, the grant's).
    let (t, _) = app.quick_user(Role::Driver).await;
    let v = app.vehicle(&t, "PASS1").await;
    app.verify(&admin, &v).await;
    app.top_up(&t, 5000).await;
    let q = app.quote(&t, "Z1", start, &v).await;
    assert_eq!(
        app.buy(&t, q.body["id"].as_str().unwrap(), "k1")
            .await
            .status,
        201
    );
    let (t2, _) = app.quick_user(Role::Driver).await;
    let v2 = app.vehicle(&t2, "PASS2").await;
    app.top_up(&t2, 5000).await;
    let q = app.quote(&t2, "Z1", start, &v2).await;
    assert_eq!(
        app.buy(&t2, q.body["id"].as_str().unwrap(), "k2")
            .await
            .status,
        201
    );
    grant(
        &app,
        &admin,
        json!({"plate": "PASS1", "kind": "delivery", "zones": ["Z1"]}),
    )
    .await;
    grant(
        &app,
        &admin,
        json!({"plate": "BUS1", "kind": "transit", "zones": ["Z1", "Z2"]}),
    )
    .await;
    grant(&app, &admin, json!({"plate": "AMB1", "kind": "emergency"})).await;
    // A lower second grant of AMB1 does not lower it.
    grant(
        &app,
        &admin,
        json!({"plate": "AMB1", "kind": "other", "zones": ["Z1"]}),
    )
    .await;
    // Not in Z1's hour: another zone's, and one starting after the hour.
    grant(
        &app,
        &admin,
        json!({"plate": "VAN2", "kind": "delivery", "zones": ["Z2"]}),
    )
    .await;
    grant(
        &app,
        &admin,
        json!({"plate": "LATE1", "kind": "transit", "from": rfc(start + Duration::hours(1))}),
    )
    .await;
    // A granted driver's own vehicle needs no pass for the hour.
    let (t3, _) = app.quick_user(Role::Driver).await;
    let v3 = app.vehicle(&t3, "BUS1").await;
    app.top_up(&t3, 5000).await;
    let q = app.quote(&t3, "Z1", start, &v3).await;
    assert_problem(&q, 409, None);
    assert!(q.body["type"]
        .as_str()
        .unwrap()
        .ends_with("already-entitled"));

    let dev = device(&app, &admin, &["Z1"]).await;
    let f = feed(&app, &dev, "Z1", start + Duration::minutes(30)).await;
    assert_eq!(f["plates"], json!(["AMB1", "BUS1", "PASS1", "PASS2"]));
    assert_eq!(
        f["entries"],
        json!([
            {"plate": "AMB1", "source": "grant", "kind": "emergency", "level": 3},
            {"plate": "BUS1", "source": "grant", "kind": "transit", "level": 2},
            {"plate": "PASS1", "source": "grant", "kind": "delivery", "level": 1},
            {"plate": "PASS2", "source": "pass", "kind": null, "level": 1}
        ])
    );
    // The listing: Z1's grants of that hour (the service clock stands still: same creation time).
    let r = app
        .get(
            &format!("/api/v1/admin/grants?zone=Z1&at={}", urlencode(&rfc(start))),
            Some(&admin),
        )
        .await;
    assert_eq!(r.status, 200, "{}", r.body);
    let mut plates: Vec<&str> = r
        .body
        .as_array()
        .unwrap()
        .iter()
        .map(|g| g["plate"].as_str().unwrap())
        .collect();
    plates.sort();
    assert_eq!(plates, ["AMB1", "AMB1", "BUS1", "PASS1"]);
    let all = app.get("/api/v1/admin/grants", Some(&admin)).await;
    assert_eq!(all.body.as_array().unwrap().len(), 6);
    let r = app.get("/api/v1/admin/grants?at=noon", Some(&admin)).await;
    assert_problem(&r, 400, Some("at"));

    // Detected in the hour: the granted plates and the pass holders are entitled; only OTHER1 and
    // PLAIN1 share the rebate pool.
    app.set_clock(start + Duration::minutes(20));
    let seen = rfc(start + Duration::minutes(10));
    let items: Vec<Value> = ["AMB1", "BUS1", "PASS1", "PASS2", "OTHER1", "PLAIN1"]
        .iter()
        .map(|p| json!({"plate": p, "zone": "Z1", "seen_at": seen}))
        .collect();
    let d = app
        .post(
            "/api/v1/controller/detections",
            Some(&dev),
            json!({ "detections": items }),
        )
        .await;
    assert_eq!(d.body["accepted"], 6, "{}", d.body);
    app.set_clock(start + Duration::minutes(61));
    let s = app
        .post(
            "/api/v1/admin/settlements",
            Some(&admin),
            json!({"zone": "Z1", "start": rfc(start)}),
        )
        .await;
    assert_eq!(s.status, 201, "{}", s.body);
    assert_eq!(s.body["revenue_cents"], 2000);
    assert_eq!(s.body["non_entitled_vehicles"], 2, "{}", s.body);
    let rebated: Vec<String> = sqlx::query_scalar("SELECT plate FROM rebates ORDER BY plate")
        .fetch_all(&app.state.pool)
        .await
        .unwrap();
    assert_eq!(rebated, ["OTHER1", "PLAIN1"]);
    assert_eq!(app.ledger_audit().await, (0, 0));
}

#[tokio::test]
async fn a_slot_with_grants_sells_at_most_capacity_minus_granted() {
    let app = spawn_app().await;
    let admin = app.admin().await;
    app.zone(&admin, "Z1").await;
    let start = hour_from_now(&app, 1);
    let later = hour_from_now(&app, 2);
    app.slot(&admin, "Z1", start, 300, 3).await;
    // Two grants before any sale: the slot shows them and sells one unit.
    let bus = grant(
        &app,
        &admin,
        json!({"plate": "BUS1", "kind": "transit", "zones": ["Z1"]}),
    )
    .await;
    grant(&app, &admin, json!({"plate": "AMB1", "kind": "emergency"})).await;
    // Two grants of one plate count once.
    grant(&app, &admin, json!({"plate": "AMB1", "kind": "other"})).await;
    let s = slot_of(&app, "Z1", start).await;
    assert_eq!(
        (
            s["capacity"].as_i64(),
            s["granted"].as_i64(),
            s["available"].as_i64()
        ),
        (Some(3), Some(2), Some(1)),
        "{s}"
    );
    // A slot created later counts the grants already there.
    app.slot(&admin, "Z1", later, 300, 3).await;
    assert_eq!(slot_of(&app, "Z1", later).await["granted"], 2);

    let mut buyers = Vec::new();
    for i in 0..3 {
        let (t, _) = app.quick_user(Role::Driver).await;
        let v = app.vehicle(&t, &format!("CAR{i}")).await;
        app.top_up(&t, 5000).await;
        buyers.push((t, v));
    }
    let q = app.quote(&buyers[0].0, "Z1", start, &buyers[0].1).await;
    assert_eq!(q.status, 201, "{}", q.body);
    assert_eq!(
        app.buy(&buyers[0].0, q.body["id"].as_str().unwrap(), "k0")
            .await
            .status,
        201
    );
    let q = app.quote(&buyers[1].0, "Z1", start, &buyers[1].1).await;
    assert_problem(&q, 409, None);
    assert!(
        q.body["type"].as_str().unwrap().ends_with("sold-out"),
        "{}",
        q.body
    );
    // The database refuses a hold past capacity - granted whatever the statement.
    let direct =
        sqlx::query("UPDATE slots SET held = held + 1 WHERE zone = 'Z1' AND start_at = $1")
            .bind(start)
            .execute(&app.state.pool)
            .await;
    assert!(backend::infra::db::is_check_violation(
        &direct.unwrap_err(),
        "slots_not_oversold_granted"
    ));

    // Ending the bus's grant frees a unit of the later hours at once.
    let r = app
        .req(
            "DELETE",
            &format!("/api/v1/admin/grants/{}", bus["id"].as_str().unwrap()),
            Some(&admin),
            None,
            &[],
        )
        .await;
    assert_eq!(r.status, 200, "{}", r.body);
    let s = slot_of(&app, "Z1", start).await;
    assert_eq!(
        (
            s["granted"].as_i64(),
            s["sold"].as_i64(),
            s["available"].as_i64()
        ),
        (Some(1), Some(1), Some(1)),
        "{s}"
    );
    let q = app.quote(&buyers[1].0, "Z1", start, &buyers[1].1).await;
    assert_eq!(q.status, 201, "{}", q.body);
    assert_eq!(
        app.buy(&buyers[1].0, q.body["id"].as_str().unwrap(), "k1")
            .await
            .status,
        201
    );

    // A grant after the passes were sold: they stay valid (in the feed), only further sales stop.
    grant(
        &app,
        &admin,
        json!({"plate": "VAN1", "kind": "delivery", "zones": ["Z1"]}),
    )
    .await;
    let s = slot_of(&app, "Z1", start).await;
    assert_eq!(
        (
            s["granted"].as_i64(),
            s["sold"].as_i64(),
            s["available"].as_i64()
        ),
        (Some(2), Some(2), Some(0)),
        "{s}"
    );
    let q = app.quote(&buyers[2].0, "Z1", start, &buyers[2].1).await;
    assert_problem(&q, 409, None);
    assert_eq!(
        app.count("SELECT count(*) FROM passes WHERE status = 'active'")
            .await,
        2
    );
    let dev = device(&app, &admin, &["Z1"]).await;
    let f = feed(&app, &dev, "Z1", start).await;
    assert_eq!(f["plates"], json!(["AMB1", "CAR0", "CAR1", "VAN1"]));
}

#[tokio::test]
async fn the_admin_grants_on_the_grants_page_and_ends_the_grant_there() {
    let app = spawn_app().await;
    let admin = app.admin().await;
    app.zone(&admin, "Z1").await;
    app.zone(&admin, "Z2").await;
    let now = app.state.clock.now();
    let to = (now + Duration::days(2))
        .format("%Y-%m-%dT%H:%M")
        .to_string();
    let (st, html) = page(
        &app,
        &admin,
        "POST",
        "/admin/grants",
        &[
            ("plate", "m15-bus"),
            ("kind", "transit"),
            ("zones", "Z2"),
            ("from", ""),
            ("to", &to),
            ("level", ""),
            ("note", "M15 line"),
        ],
    )
    .await;
    assert_eq!(st, 201, "{html}");
    assert!(html.contains("M15BUS granted (transit, level 2)"), "{html}");
    assert!(
        html.contains("M15 line")
            && html.contains("Z2")
            && html.contains("End the grant of M15BUS")
    );
    let g: (String, Option<Vec<String>>, i16, Option<DateTime<Utc>>) =
        sqlx::query_as("SELECT plate, zones, level, to_at FROM grants")
            .fetch_one(&app.state.pool)
            .await
            .unwrap();
    assert_eq!(
        (g.0.as_str(), g.1, g.2),
        ("M15BUS", Some(vec!["Z2".to_string()]), 2)
    );
    let tz = app.state.config.city_tz;
    assert_eq!(
        g.3,
        tz.from_local(chrono::NaiveDateTime::parse_from_str(&to, "%Y-%m-%dT%H:%M").unwrap()),
        "a datetime-local value is the city's local time"
    );
    // Refused forms say which field and create nothing.
    for (form, field) in [
        (vec![("plate", "AMB1"), ("kind", "taxi")], "kind"),
        (vec![("plate", "A"), ("kind", "emergency")], "plate"),
        (
            vec![
                ("plate", "AMB1"),
                ("kind", "emergency"),
                ("from", "2030-01-02T10:00"),
                ("to", "2030-01-02T09:00"),
            ],
            "to",
        ),
    ] {
        let (st, html) = page(&app, &admin, "POST", "/admin/grants", &form).await;
        assert_eq!(st, 422, "{field}: {html}");
        let tag = html
            .split(&format!("id=\"grant-{field}\""))
            .nth(1)
            .and_then(|rest| rest.split('>').next())
            .unwrap_or_default();
        assert!(tag.contains("aria-invalid=\"true\""), "{field}: {tag}");
    }
    // A cookie post without the CSRF token is refused.
    let r = reqwest::Client::new()
        .post(format!("{}/admin/grants", app.base))
        .header("cookie", format!("pp_session={admin}"))
        .form(&[("plate", "EVIL1"), ("kind", "emergency")])
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 403);
    assert_eq!(app.count("SELECT count(*) FROM grants").await, 1);
    let id: uuid::Uuid = sqlx::query_scalar("SELECT id FROM grants")
        .fetch_one(&app.state.pool)
        .await
        .unwrap();
    let (st, loc) = page(
        &app,
        &admin,
        "POST",
        &format!("/admin/grants/{id}/end"),
        &[],
    )
    .await;
    assert_eq!((st, loc.starts_with("/admin/grants")), (303, true), "{loc}");
    let (_, html) = page(&app, &admin, "GET", "/admin/grants", &[]).await;
    assert!(
        html.contains("ended ") && !html.contains("End the grant of M15BUS"),
        "{html}"
    );
    assert_eq!(
        app.count("SELECT count(*) FROM audit_log WHERE action = 'grant.end'")
            .await,
        1
    );
    // Drivers cannot reach the page.
    let (t, _) = app.quick_user(Role::Driver).await;
    let (st, _) = page(&app, &t, "GET", "/admin/grants", &[]).await;
    assert_eq!(st, 403);
}
