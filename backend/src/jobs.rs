//! A job queue in PostgreSQL (`FOR UPDATE SKIP LOCKED`) and the background worker.
//!
//! `backend serve` runs one worker in-process (unless `PP_WORKER=0`); `backend worker` runs the
//! same loop alone, on any machine that reaches the database. Each tick the worker settles the
//! slots that have ended, expires unclaimed rebates past 90 days, releases expired quotes, queues
//! forecasts for slots whose sales moved, and runs ready jobs. Failed
//! jobs are retried with exponential back-off up to `max_attempts`.

use std::time::Duration;

use chrono::{DateTime, Utc};
use serde_json::Value;
use sqlx::PgConnection;

use crate::error::AppResult;
use crate::startup::AppState;

pub const FORECAST: &str = "forecast";

/// Queue a job unless one with the same kind and key is already pending.
pub async fn enqueue(
    conn: &mut PgConnection,
    kind: &str,
    dedup_key: &str,
    payload: Value,
    run_after: DateTime<Utc>,
    now: DateTime<Utc>,
) -> AppResult<bool> {
    let r = sqlx::query(
        "INSERT INTO jobs (kind, dedup_key, payload, status, run_after, created_at) VALUES ($1, $2, $3, 'queued', $4, $5)
         ON CONFLICT (kind, dedup_key) WHERE status IN ('queued', 'running') DO NOTHING",
    )
    .bind(kind)
    .bind(dedup_key)
    .bind(payload)
    .bind(run_after)
    .bind(now)
    .execute(&mut *conn)
    .await?;
    Ok(r.rows_affected() == 1)
}

#[derive(sqlx::FromRow)]
pub struct Job {
    pub id: i64,
    pub kind: String,
    pub payload: Value,
    pub attempts: i32,
    pub max_attempts: i32,
}

/// Claim the next ready job (skipping rows other workers hold). Jobs whose worker died are retaken
/// after their lease.
pub async fn claim(state: &AppState) -> AppResult<Option<Job>> {
    let now = Utc::now();
    sqlx::query("UPDATE jobs SET status = 'queued', locked_until = NULL WHERE status = 'running' AND locked_until < $1").bind(now).execute(&state.pool).await?;
    Ok(sqlx::query_as::<_, Job>(
        "UPDATE jobs SET status = 'running', attempts = attempts + 1, locked_until = $1
         WHERE id = (SELECT id FROM jobs WHERE status = 'queued' AND run_after <= $2 ORDER BY run_after, id FOR UPDATE SKIP LOCKED LIMIT 1)
         RETURNING id, kind, payload, attempts, max_attempts",
    )
    .bind(now + chrono::Duration::minutes(10))
    .bind(state.clock.now().max(now))
    .fetch_optional(&state.pool)
    .await?)
}

async fn finish(state: &AppState, job: &Job, result: Result<(), String>) -> AppResult<()> {
    let now = Utc::now();
    match result {
        Ok(()) => {
            sqlx::query("UPDATE jobs SET status = 'done', finished_at = $2, locked_until = NULL WHERE id = $1").bind(job.id).bind(now).execute(&state.pool).await?;
        }
        Err(e) if job.attempts >= job.max_attempts => {
            tracing::error!(job = job.id, kind = %job.kind, error = %e, "job failed for good");
            sqlx::query("UPDATE jobs SET status = 'failed', finished_at = $2, last_error = $3, locked_until = NULL WHERE id = $1").bind(job.id).bind(now).bind(e).execute(&state.pool).await?;
        }
        Err(e) => {
            let backoff = chrono::Duration::seconds(1i64 << job.attempts.clamp(0, 10));
            tracing::warn!(job = job.id, kind = %job.kind, error = %e, "job failed; retrying");
            sqlx::query("UPDATE jobs SET status = 'queued', run_after = $2, last_error = $3, locked_until = NULL WHERE id = $1")
                .bind(job.id)
                .bind(state.clock.now().max(now) + backoff)
                .bind(e)
                .execute(&state.pool)
                .await?;
        }
    }
    Ok(())
}

async fn execute(state: &AppState, job: &Job) -> Result<(), String> {
    match job.kind.as_str() {
        FORECAST => crate::forecasts::run_job(state, &job.payload)
            .await
            .map_err(|e| e.to_string()),
        other => Err(format!("unknown job kind {other}")),
    }
}

/// Run ready jobs until none is left (or `max` ran). Returns how many ran.
pub async fn run_ready(state: &AppState, max: usize) -> AppResult<usize> {
    let mut n = 0;
    while n < max {
        let Some(job) = claim(state).await? else {
            break;
        };
        let r = execute(state, &job).await;
        finish(state, &job, r).await?;
        n += 1;
    }
    Ok(n)
}

/// One worker tick: settle ended slots, expire old unclaimed rebates, run ready jobs.
pub async fn tick(state: &AppState) -> AppResult<()> {
    crate::settlement::settle_due(state).await?;
    crate::settlement::expire_unclaimed(state).await?;
    let mut conn = state.pool.acquire().await?;
    crate::quotes::release_expired(&mut conn, None, state.clock.now()).await?;
    drop(conn);
    crate::forecasts::enqueue_drifted(state).await?;
    run_ready(state, 50).await?;
    Ok(())
}

/// The worker loop (stops when `stop` resolves).
pub async fn run_worker(state: AppState, stop: impl std::future::Future<Output = ()>) {
    tokio::pin!(stop);
    loop {
        if let Err(e) = tick(&state).await {
            tracing::warn!(error = %e, "worker tick failed");
        }
        tokio::select! {
            _ = &mut stop => break,
            _ = tokio::time::sleep(Duration::from_millis(1000)) => {}
        }
    }
}
