//! Connection pool and migrations.

use sqlx::postgres::{PgConnectOptions, PgPoolOptions};
use sqlx::{ConnectOptions, Connection, Executor, PgPool};
use std::str::FromStr;
use std::time::Duration;

/// The migrations of `migrations/`, embedded at compile time.
pub static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("../migrations");

pub fn connect_options(url: &str) -> anyhow::Result<PgConnectOptions> {
    Ok(PgConnectOptions::from_str(url)?
        .log_statements(tracing::log::LevelFilter::Trace)
        .log_slow_statements(tracing::log::LevelFilter::Warn, Duration::from_millis(500)))
}

/// A lazily connecting pool: the service starts (and answers 503) even while the database is away.
pub fn pool(url: &str, max: u32) -> anyhow::Result<PgPool> {
    Ok(PgPoolOptions::new()
        .max_connections(max)
        .min_connections(0)
        .acquire_timeout(Duration::from_secs(3))
        .test_before_acquire(true)
        .connect_lazy_with(connect_options(url)?))
}

/// A pool for rehearsals (the simulated day): `synchronous_commit = off` on its sessions, so that
/// commits do not wait for the disk. Transactions stay atomic and consistent; a crash may lose
/// the last fraction of a second of the rehearsal, never corrupt it.
pub fn rehearsal_pool(url: &str, max: u32) -> anyhow::Result<PgPool> {
    // A rehearsal posts thousands of purchases per statement: a second is normal there.
    let opts = connect_options(url)?
        .options([("synchronous_commit", "off")])
        .log_slow_statements(log::LevelFilter::Warn, Duration::from_secs(10));
    Ok(PgPoolOptions::new()
        .max_connections(max)
        .min_connections(0)
        .acquire_timeout(Duration::from_secs(10))
        .connect_lazy_with(opts))
}

/// The connections of the one-step purchase batches (one per group-commit lane), opened with the
/// options of `pool` and `enable_seqscan = off`. Every table the batch statement reads is reached
/// by a key, and its plan is kept per connection (generic from the sixth execution): made while a
/// table is small, as in a fresh database, a plan with sequential scans would then read the whole
/// grown table (every Idempotency-Key) for each batch, until the connection closes. Without
/// sequential scans the plan probes the indexes whatever the tables' sizes when it was made.
/// Everything else (time-outs, connection tests, session options) is `pool`'s.
pub fn keyed_pool(pool: &PgPool, lanes: usize) -> PgPool {
    let opts = (*pool.connect_options())
        .clone()
        .options([("enable_seqscan", "off")]);
    pool.options()
        .clone()
        .max_connections(lanes.max(1) as u32)
        .min_connections(0)
        .connect_lazy_with(opts)
}

pub async fn migrate(pool: &PgPool) -> anyhow::Result<()> {
    MIGRATOR.run(pool).await?;
    Ok(())
}

/// Create database `name` on the server of `admin_url` unless it exists.
/// Whether `name` may stand unquoted in a `CREATE` or `DROP DATABASE` statement (letters,
/// digits and `_` only).
pub fn is_plain_database_name(name: &str) -> bool {
    !name.is_empty() && name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
}

pub async fn ensure_database(admin_url: &str, name: &str) -> anyhow::Result<()> {
    anyhow::ensure!(is_plain_database_name(name), "bad database name {name:?}");
    let mut conn = sqlx::PgConnection::connect_with(&connect_options(admin_url)?).await?;
    let exists: bool =
        sqlx::query_scalar("SELECT EXISTS (SELECT 1 FROM pg_database WHERE datname = $1)")
            .bind(name)
            .fetch_one(&mut conn)
            .await?;
    if !exists {
        conn.execute(format!("CREATE DATABASE {name}").as_str())
            .await?;
    }
    Ok(())
}

/// Replace the database name of a URL.
pub fn with_database(url: &str, db: &str) -> String {
    let (base, query) = match url.split_once('?') {
        Some((b, q)) => (b, Some(q)),
        None => (url, None),
    };
    let scheme_end = base.find("://").map(|i| i + 3).unwrap_or(0);
    let path_start = base[scheme_end..].find('/').map(|i| i + scheme_end);
    let host = match path_start {
        Some(p) => &base[..p],
        None => base,
    };
    match query {
        Some(q) => format!("{host}/{db}?{q}"),
        None => format!("{host}/{db}"),
    }
}

/// True when a database error is a unique-constraint violation of `constraint` (any, if None).
pub fn is_unique_violation(e: &sqlx::Error, constraint: Option<&str>) -> bool {
    match e {
        sqlx::Error::Database(db) => {
            db.code().as_deref() == Some("23505")
                && constraint.is_none_or(|c| db.constraint() == Some(c))
        }
        _ => false,
    }
}

/// True when PostgreSQL broke a lock cycle by failing this transaction (`40P01`).
pub fn is_deadlock(e: &sqlx::Error) -> bool {
    matches!(e, sqlx::Error::Database(db) if db.code().as_deref() == Some("40P01"))
}

/// True when a database error is a CHECK violation of `constraint`.
pub fn is_check_violation(e: &sqlx::Error, constraint: &str) -> bool {
    match e {
        sqlx::Error::Database(db) => {
            db.code().as_deref() == Some("23514") && db.constraint() == Some(constraint)
        }
        _ => false,
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn replaces_database() {
        assert_eq!(
            super::with_database("postgres://u@h:1/postgres", "x"),
            "postgres://u@h:1/x"
        );
        assert_eq!(
            super::with_database("postgres://u@h:1", "x"),
            "postgres://u@h:1/x"
        );
        assert_eq!(
            super::with_database("postgres://u@h/a?sslmode=disable", "x"),
            "postgres://u@h/x?sslmode=disable"
        );
    }
}
