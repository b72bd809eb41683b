//! `GET /metrics`: who may scrape it, and that what it says is what happened. A test binary of its
//! own, so that the process-wide counters see only this file's requests (one test, in order).
#[path = "api/helpers.rs"]
#[allow(dead_code)]
mod helpers;

use chrono::{Duration, Utc};
use helpers::*;
use serde_json::json;

const TOKEN: &str = "test-metrics-token";

async fn scrape(app: &TestApp, token: Option<&str>) -> (u16, String) {
    let mut r = app.http.get(format!("{}/metrics", app.base));
    if let Some(t) = token {
        r = r.bearer_auth(t);
    }
    let r = r.send().await.unwrap();
    (r.status().as_u16(), r.text().await.unwrap())
}

/// The value of the sample named exactly `prefix` with its labels in the order they are recorded
/// (e.g. `purchases_total{kind="quote",outcome="purchased"}`), 0 when absent.
fn sample(text: &str, prefix: &str) -> f64 {
    text.lines()
        .filter(|l| !l.starts_with('#'))
        .find_map(|l| l.strip_prefix(prefix)?.strip_prefix(' '))
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or(0.0)
}

#[tokio::test]
async fn metrics_need_the_token_and_count_requests_purchases_detections_jobs_and_settlements() {
    // Without a configured token the route does not exist.
    let off = spawn_app_with(|c| c.metrics_token = None).await;
    assert_eq!(scrape(&off, Some(TOKEN)).await.0, 404);

    let app = spawn_app().await;
    assert_eq!(scrape(&app, None).await.0, 401);
    assert_eq!(scrape(&app, Some("test-metrics-tokeX")).await.0, 401);
    let (st, before) = scrape(&app, Some(TOKEN)).await;
    assert_eq!(st, 200, "{before}");

    // Requests by route template and status.
    let admin = app.admin().await;
    app.zone(&admin, "Z1").await;
    let (rich, _) = app.register("rich@example.com").await;
    for _ in 0..3 {
        let r = app
            .post(
                &format!("/api/v1/passes/{}/cancel", uuid::Uuid::new_v4()),
                Some(&rich),
                json!({}),
            )
            .await;
        assert_eq!(r.status, 404);
    }
    assert_eq!(app.get("/no/such/route", None).await.status, 404);
    // Purchases: one bought, one refused for an empty wallet.
    let start = hour_from_now(&app, 1);
    app.slot(&admin, "Z1", start, 500, 10).await;
    let (poor, _) = app.register("poor@example.com").await;
    app.top_up(&rich, 1_000).await;
    let v1 = app.vehicle(&rich, "AAA111").await;
    let v2 = app.vehicle(&poor, "BBB222").await;
    let q1 = app.quote(&rich, "Z1", start, &v1).await;
    assert_eq!(
        app.buy(&rich, q1.body["id"].as_str().unwrap(), "k-1")
            .await
            .status,
        201
    );
    assert_eq!(
        app.buy(&rich, q1.body["id"].as_str().unwrap(), "k-1")
            .await
            .status,
        201
    );
    let q2 = app.quote(&poor, "Z1", start, &v2).await;
    assert_eq!(
        app.buy(&poor, q2.body["id"].as_str().unwrap(), "k-2")
            .await
            .status,
        402
    );

    // Detections: a device named for this test; two stored, one refused for its plate.
    let d = app
        .post(
            "/api/v1/admin/devices",
            Some(&admin),
            json!({"name": "metrics-cam", "zones": ["Z1"]}),
        )
        .await;
    assert_eq!(d.status, 201, "{}", d.body);
    let dev = d.body["token"].as_str().unwrap().to_string();
    let seen = app.state.clock.now();
    let r = app
        .post(
            "/api/v1/controller/detections",
            Some(&dev),
            json!({"detections": [
                {"plate": "AAA111", "zone": "Z1", "seen_at": seen.to_rfc3339()},
                {"plate": "CCC333", "zone": "Z1", "seen_at": seen.to_rfc3339()},
                {"plate": "!!", "zone": "Z1", "seen_at": seen.to_rfc3339()},
            ]}),
        )
        .await;
    assert_eq!(
        (r.status, r.body["accepted"].as_u64()),
        (202, Some(2)),
        "{}",
        r.body
    );

    // A queued job, and an ended zone-hour waiting for settlement.
    let mut conn = app.state.pool.acquire().await.unwrap();
    backend::domain::jobs::enqueue(
        &mut conn,
        backend::domain::jobs::FORECAST,
        "metrics-test",
        json!({}),
        Utc::now() + Duration::days(30),
        Utc::now(),
    )
    .await
    .unwrap();
    drop(conn);
    app.set_clock(start + Duration::hours(1) + Duration::minutes(5));

    let (_, mid) = scrape(&app, Some(TOKEN)).await;
    let delta = |name: &str| sample(&mid, name) - sample(&before, name);
    assert_eq!(
        delta(
            r#"http_requests_total{method="POST",route="/api/v1/passes/{id}/cancel",status="404"}"#
        ),
        3.0,
        "{mid}"
    );
    // An unknown path is one bounded label, not its raw path.
    assert_eq!(
        delta(r#"http_requests_total{method="GET",route="unmatched",status="404"}"#),
        1.0
    );
    assert!(!mid.contains("/no/such/route"));
    assert_eq!(
        delta(r#"purchases_total{kind="quote",outcome="purchased"}"#),
        1.0,
        "{mid}"
    );
    assert_eq!(
        delta(r#"purchases_total{kind="quote",outcome="replayed"}"#),
        1.0
    );
    assert_eq!(
        delta(r#"purchases_total{kind="quote",outcome="insufficient_funds"}"#),
        1.0
    );
    assert_eq!(
        sample(&mid, r#"detections_total{device="metrics-cam"}"#),
        2.0
    );
    assert_eq!(
        sample(
            &mid,
            r#"detection_rejections_total{device="metrics-cam",reason="plate"}"#
        ),
        1.0
    );
    assert_eq!(
        sample(&mid, r#"jobs_depth{kind="forecast",status="queued"}"#),
        1.0
    );
    assert!(sample(&mid, r#"jobs_oldest_age_seconds{kind="forecast"}"#) >= 0.0);
    assert_eq!(sample(&mid, "settlement_backlog_zone_hours"), 1.0, "{mid}");
    let lag = sample(&mid, "settlement_oldest_lag_seconds");
    assert!((299.0..=301.0).contains(&lag), "lag {lag}");
    assert!(sample(&mid, "db_pool_max_connections") >= 1.0);

    // The worker settles the hour: the backlog empties and the lag histogram has one sample
    // (five minutes after the hour's end).
    backend::worker::tick(&app.state).await.unwrap();
    let (_, after) = scrape(&app, Some(TOKEN)).await;
    assert_eq!(sample(&after, "settlement_backlog_zone_hours"), 0.0);
    assert_eq!(
        sample(&after, "settlement_lag_seconds_count"),
        1.0,
        "{after}"
    );
    let sum = sample(&after, "settlement_lag_seconds_sum");
    assert!((299.0..=301.0).contains(&sum), "sum {sum}");
    assert_eq!(
        sample(&after, r#"settlement_lag_seconds_bucket{le="120"}"#),
        0.0
    );
    assert_eq!(
        sample(&after, r#"settlement_lag_seconds_bucket{le="300"}"#),
        1.0
    );
}
