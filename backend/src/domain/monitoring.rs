//! `GET /metrics`: the Prometheus scrape endpoint of the service and of every `backend worker`.
//!
//! Not public: it answers only with `Authorization: Bearer <PP_METRICS_TOKEN>` (401 otherwise)
//! and is absent (404) when no token is configured. Besides the counters and histograms the
//! concepts record ([`crate::infra::telemetry`]), each scrape reads gauges from the database, so that any
//! process gives the same view of the shared state: the job queue's depth and oldest job age per
//! kind, the oldest unsettled ended zone-hour, and this process's connection pool.

use axum::extract::State;
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use chrono::{DateTime, Utc};
use metrics::gauge;
use sha2::{Digest, Sha256};

use crate::api::error::AppError;
use crate::state::AppState;

/// Compare the presented token with the configured one through their digests (the comparison's
/// time says nothing about the token).
fn authorized(headers: &HeaderMap, token: &str) -> bool {
    let presented = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "))
        .unwrap_or("");
    Sha256::digest(presented.as_bytes()) == Sha256::digest(token.as_bytes())
}

#[derive(sqlx::FromRow)]
struct QueueRow {
    kind: String,
    status: crate::domain::JobStatus,
    n: i64,
    oldest: Option<DateTime<Utc>>,
}

/// Read the shared state's gauges (queue, settlement backlog, pool) into the recorder.
async fn record_gauges(state: &AppState) -> Result<(), sqlx::Error> {
    let now = state.clock.now();
    let rows = sqlx::query_as::<_, QueueRow>(
        "SELECT kind, status, count(*) AS n, min(created_at) AS oldest FROM jobs
         WHERE status IN ('queued', 'running') GROUP BY kind, status",
    )
    .fetch_all(&state.pool)
    .await?;
    // A kind whose queue emptied must read 0, not its last value: reset the known kinds first.
    for kind in [crate::domain::jobs::FORECAST] {
        for status in ["queued", "running"] {
            gauge!("jobs_depth", "kind" => kind, "status" => status).set(0.0);
        }
        gauge!("jobs_oldest_age_seconds", "kind" => kind).set(0.0);
    }
    let mut oldest: std::collections::HashMap<String, DateTime<Utc>> = Default::default();
    for r in rows {
        gauge!("jobs_depth", "kind" => r.kind.clone(), "status" => r.status.as_str())
            .set(r.n as f64);
        if let Some(t) = r.oldest {
            let e = oldest.entry(r.kind).or_insert(t);
            *e = (*e).min(t);
        }
    }
    for (kind, t) in oldest {
        gauge!("jobs_oldest_age_seconds", "kind" => kind)
            .set((now - t).num_milliseconds().max(0) as f64 / 1000.0);
    }
    let (unsettled, oldest_end) = sqlx::query_as::<_, (i64, Option<DateTime<Utc>>)>(&format!(
        "SELECT count(*), min(s.end_at) FROM slots s WHERE {}",
        crate::domain::settlement::DUE_SQL
    ))
    .bind(now)
    .fetch_one(&state.pool)
    .await?;
    gauge!("settlement_backlog_zone_hours").set(unsettled as f64);
    gauge!("settlement_oldest_lag_seconds").set(
        oldest_end
            .map(|t| (now - t).num_milliseconds().max(0) as f64 / 1000.0)
            .unwrap_or(0.0),
    );
    let size = state.pool.size() as f64;
    let idle = state.pool.num_idle() as f64;
    gauge!("db_pool_connections", "state" => "in_use").set(size - idle);
    gauge!("db_pool_connections", "state" => "idle").set(idle);
    gauge!("db_pool_max_connections").set(state.pool.options().get_max_connections() as f64);
    Ok(())
}

/// The scrape endpoint.
pub async fn get_metrics(State(state): State<AppState>, headers: HeaderMap) -> Response {
    let Some(token) = state.config.metrics_token.as_deref() else {
        return AppError::not_found("route").into_response();
    };
    if !authorized(&headers, token) {
        let mut r = AppError::Unauthorized.into_response();
        r.headers_mut().insert(
            header::WWW_AUTHENTICATE,
            axum::http::HeaderValue::from_static("Bearer realm=\"metrics\""),
        );
        return r;
    }
    if let Err(e) = record_gauges(&state).await {
        return AppError::from(e).into_response();
    }
    (
        StatusCode::OK,
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        crate::infra::telemetry::render(),
    )
        .into_response()
}

/// The router of a process that serves only its metrics (a `backend worker`).
pub fn router(state: AppState) -> axum::Router {
    axum::Router::new()
        .route("/metrics", axum::routing::get(get_metrics))
        .with_state(state)
}
