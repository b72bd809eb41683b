//! A job queue in PostgreSQL (`FOR UPDATE SKIP LOCKED`): enqueue (one pending job per kind and
//! key), claim (a lease; a dead worker's job is retaken after it), finish (failed jobs are retried
//! with exponential back-off up to `max_attempts`). What runs the jobs is [`crate::worker`].
//! A plain queue: its only failures are the database's (`sqlx::Error`).

use chrono::{DateTime, Utc};
use serde_json::Value;
use sqlx::PgConnection;

use sqlx::PgPool;

pub const FORECAST: &str = "forecast";

/// The lease of a claimed job unless its kind says otherwise [s].
pub const DEFAULT_LEASE_S: i32 = 600;

/// Queue a job unless one with the same kind and key is already pending.
pub async fn enqueue(
    conn: &mut PgConnection,
    kind: &str,
    dedup_key: &str,
    payload: Value,
    run_after: DateTime<Utc>,
    now: DateTime<Utc>,
) -> Result<bool, sqlx::Error> {
    enqueue_leased(
        conn,
        kind,
        dedup_key,
        payload,
        run_after,
        now,
        DEFAULT_LEASE_S,
    )
    .await
}

/// [`enqueue`] with the job's lease: a claim not finished within `lease_s` seconds is retaken.
pub async fn enqueue_leased(
    conn: &mut PgConnection,
    kind: &str,
    dedup_key: &str,
    payload: Value,
    run_after: DateTime<Utc>,
    now: DateTime<Utc>,
    lease_s: i32,
) -> Result<bool, sqlx::Error> {
    let r = sqlx::query(
        "INSERT INTO jobs (kind, dedup_key, payload, status, run_after, created_at, lease_s) VALUES ($1, $2, $3, 'queued', $4, $5, $6)
         ON CONFLICT (kind, dedup_key) WHERE status IN ('queued', 'running') DO NOTHING",
    )
    .bind(kind)
    .bind(dedup_key)
    .bind(payload)
    .bind(run_after)
    .bind(now)
    .bind(lease_s.max(1))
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

/// Claim the next ready job of any kind (skipping rows other workers hold). Jobs whose worker
/// died are retaken after their lease (the job's `lease_s`, real time). The claim records the
/// process (`claimed_by`, `host:pid`). `clock_now` is the service clock (a job is ready when its
/// `run_after` is past by it or by real time).
pub async fn claim(pool: &PgPool, clock_now: DateTime<Utc>) -> Result<Option<Job>, sqlx::Error> {
    claim_of(pool, clock_now, None).await
}

/// Claim the next ready job, of the given kind only when `kind` is set.
pub async fn claim_of(
    pool: &PgPool,
    clock_now: DateTime<Utc>,
    kind: Option<&str>,
) -> Result<Option<Job>, sqlx::Error> {
    let now = Utc::now();
    sqlx::query("UPDATE jobs SET status = 'queued', locked_until = NULL WHERE status = 'running' AND locked_until < $1").bind(now).execute(pool).await?;
    sqlx::query_as::<_, Job>(
        "UPDATE jobs SET status = 'running', attempts = attempts + 1, locked_until = $1 + make_interval(secs => lease_s), claimed_by = $4
         WHERE id = (SELECT id FROM jobs WHERE status = 'queued' AND run_after <= $2 AND ($3::text IS NULL OR kind = $3)
                     ORDER BY run_after, id FOR UPDATE SKIP LOCKED LIMIT 1)
         RETURNING id, kind, payload, attempts, max_attempts",
    )
    .bind(now)
    .bind(clock_now.max(now))
    .bind(kind)
    .bind(crate::infra::telemetry::worker_name())
    .fetch_optional(pool)
    .await
}

/// Record a job's outcome: done, retried with exponential back-off, or failed for good.
/// `clock_now` is the service clock (a retry waits from the later of it and real time).
pub async fn finish(
    pool: &PgPool,
    clock_now: DateTime<Utc>,
    job: &Job,
    result: Result<(), String>,
) -> Result<(), sqlx::Error> {
    let now = Utc::now();
    match result {
        Ok(()) => {
            sqlx::query("UPDATE jobs SET status = 'done', finished_at = $2, locked_until = NULL WHERE id = $1").bind(job.id).bind(now).execute(pool).await?;
        }
        Err(e) if job.attempts >= job.max_attempts => {
            tracing::error!(job = job.id, kind = %job.kind, error = %e, "job failed for good");
            sqlx::query("UPDATE jobs SET status = 'failed', finished_at = $2, last_error = $3, locked_until = NULL WHERE id = $1").bind(job.id).bind(now).bind(e).execute(pool).await?;
        }
        Err(e) => {
            let backoff = chrono::Duration::seconds(1i64 << job.attempts.clamp(0, 10));
            tracing::warn!(job = job.id, kind = %job.kind, error = %e, "job failed; retrying");
            sqlx::query("UPDATE jobs SET status = 'queued', run_after = $2, last_error = $3, locked_until = NULL WHERE id = $1")
                .bind(job.id)
                .bind(clock_now.max(now) + backoff)
                .bind(e)
                .execute(pool)
                .await?;
        }
    }
    Ok(())
}
