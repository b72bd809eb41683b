//! The database gauges of `GET /metrics` (the endpoint is [`crate::api::monitoring`]).
//!
//! Besides the counters and histograms the concepts record ([`crate::infra::telemetry`]), each
//! scrape reads gauges from the database, so that any process gives the same view of the shared
//! state: the job queue's depth and oldest job age per kind, the oldest unsettled ended
//! zone-hour, and this process's connection pool.

use chrono::{DateTime, Utc};
use metrics::gauge;
use sqlx::PgPool;

#[derive(sqlx::FromRow)]
struct QueueRow {
    kind: String,
    status: crate::domain::JobStatus,
    n: i64,
    oldest: Option<DateTime<Utc>>,
}

/// Read the shared state's gauges (queue, settlement backlog, pool) at `now` into the recorder.
pub async fn record_gauges(pool: &PgPool, now: DateTime<Utc>) -> Result<(), sqlx::Error> {
    let rows = sqlx::query_as::<_, QueueRow>(
        "SELECT kind, status, count(*) AS n, min(created_at) AS oldest FROM jobs
         WHERE status IN ('queued', 'running') GROUP BY kind, status",
    )
    .fetch_all(pool)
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
    .fetch_one(pool)
    .await?;
    gauge!("settlement_backlog_zone_hours").set(unsettled as f64);
    gauge!("settlement_oldest_lag_seconds").set(
        oldest_end
            .map(|t| (now - t).num_milliseconds().max(0) as f64 / 1000.0)
            .unwrap_or(0.0),
    );
    let size = pool.size() as f64;
    let idle = pool.num_idle() as f64;
    gauge!("db_pool_connections", "state" => "in_use").set(size - idle);
    gauge!("db_pool_connections", "state" => "idle").set(idle);
    gauge!("db_pool_max_connections").set(pool.options().get_max_connections() as f64);
    Ok(())
}
