//! The dashboard's simulation page: the city choice, and a run's zone-hours per worker (done, in
//! progress) and queued, read from the queue and the results.

use crate::helpers::*;
use chrono::{Duration, Utc};
use uuid::Uuid;

#[tokio::test]
async fn the_simulation_page_offers_the_cities_and_shows_each_workers_zone_hours() {
    let app = spawn_app().await;
    let admin = app.admin().await;
    let pool = &app.state.pool;
    let run = Uuid::new_v4();
    let now = Utc::now();
    sqlx::query("INSERT INTO sim_runs (id, run_date, request, status, started_at) VALUES ($1, $2, '{}', 'running', $3)")
        .bind(run)
        .bind(app.today())
        .bind(now)
        .execute(pool)
        .await
        .unwrap();
    // Three zone-hours done (two by host-a:1, one by host-b:2), one in progress by host-b:2, two
    // queued; and a job of another run, which does not count.
    for (zone, worker) in [("Z1", "host-a:1"), ("Z2", "host-a:1"), ("Z3", "host-b:2")] {
        sqlx::query("INSERT INTO zone_hour_results (run_id, zone, start_at, worker, created_at) VALUES ($1, $2, $3, $4, $3)")
            .bind(run)
            .bind(zone)
            .bind(now)
            .bind(worker)
            .execute(pool)
            .await
            .unwrap();
    }
    let later = now + Duration::days(1);
    for (key_run, zone, status, by) in [
        (run, "Z4", "running", Some("host-b:2")),
        (run, "Z5", "queued", None),
        (run, "Z6", "queued", None),
        (Uuid::new_v4(), "Z7", "queued", None),
    ] {
        sqlx::query("INSERT INTO jobs (kind, dedup_key, payload, status, run_after, locked_until, created_at, claimed_by) VALUES ('zone_hour', $1, '{}', $2, $3, $3, $4, $5)")
            .bind(format!("{key_run}/{zone}/{}", now.to_rfc3339()))
            .bind(status)
            .bind(later)
            .bind(now)
            .bind(by)
            .execute(pool)
            .await
            .unwrap();
    }
    let p = backend::domain::zone_hours::progress(&app.state.pool, run)
        .await
        .unwrap();
    assert_eq!(
        p.workers,
        vec![
            ("host-a:1".to_string(), 2, 0),
            ("host-b:2".to_string(), 1, 1)
        ]
    );
    assert_eq!(p.queued, 2);
    let (st, html) = page(&app, &admin, "GET", "/admin/simulation", &[]).await;
    assert_eq!(st, 200, "{html}");
    assert!(
        html.contains(r#"<option value="manhattan">manhattan (318 zones)</option>"#),
        "{html}"
    );
    assert!(html.contains(r#"<option value="demo">demo (12 zones)</option>"#));
    assert!(html.contains(r#"<span id="sim-queued">2</span>"#), "{html}");
    assert!(
        html.contains(r#"<tr><td>host-b:2</td><td class="num">1</td><td class="num">1</td></tr>"#),
        "{html}"
    );
    assert!(
        html.contains(r#"<tr><td>host-a:1</td><td class="num">2</td><td class="num">0</td></tr>"#)
    );
    // An unknown city is refused, naming it, and starts nothing.
    sqlx::query("UPDATE sim_runs SET status = 'done'")
        .execute(pool)
        .await
        .unwrap();
    let tomorrow = (app.today() + Duration::days(1)).to_string();
    let (st, html) = page(
        &app,
        &admin,
        "POST",
        "/admin/simulation",
        &[("date", tomorrow.as_str()), ("city", "paris")],
    )
    .await;
    // The page comes back with the error (the form's convention).
    assert_eq!(st, 200, "{html}");
    assert!(html.contains("Unknown city &#34;paris&#34;"), "{html}");
    assert_eq!(app.count("SELECT count(*) FROM sim_runs").await, 1);
}
