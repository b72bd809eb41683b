//! The admin audit log: every admin action, who and when.
//!
//! Its only failure is the database's, so its functions return `sqlx::Error` (which every
//! concept's error enum wraps as `Db`).

use chrono::{DateTime, Utc};
use serde::Serialize;
use sqlx::{PgConnection, PgPool};

use crate::domain::auth::CurrentUser;

/// Record one admin action inside the caller's transaction (so it commits with the action).
pub async fn record(
    conn: &mut PgConnection,
    actor: &CurrentUser,
    action: &str,
    subject: &str,
    details: serde_json::Value,
    now: DateTime<Utc>,
) -> Result<(), sqlx::Error> {
    record_as(
        conn,
        Some(actor.id),
        &actor.email,
        action,
        subject,
        details,
        now,
    )
    .await
}

pub async fn record_as(
    conn: &mut PgConnection,
    actor_id: Option<uuid::Uuid>,
    actor_email: &str,
    action: &str,
    subject: &str,
    details: serde_json::Value,
    now: DateTime<Utc>,
) -> Result<(), sqlx::Error> {
    sqlx::query("INSERT INTO audit_log (actor_id, actor_email, action, subject, details, at) VALUES ($1, $2, $3, $4, $5, $6)")
        .bind(actor_id)
        .bind(actor_email)
        .bind(action)
        .bind(subject)
        .bind(details)
        .bind(now)
        .execute(&mut *conn)
        .await?;
    Ok(())
}

#[derive(Debug, Serialize, utoipa::ToSchema, sqlx::FromRow)]
pub struct AuditEntry {
    pub id: i64,
    #[sqlx(rename = "actor_email")]
    pub actor: String,
    pub action: String,
    pub subject: String,
    pub details: serde_json::Value,
    pub at: DateTime<Utc>,
}

/// The newest `limit` entries, newest first.
pub async fn list(pool: &PgPool, limit: i64) -> Result<Vec<AuditEntry>, sqlx::Error> {
    sqlx::query_as::<_, AuditEntry>("SELECT id, actor_email, action, subject, details, at FROM audit_log ORDER BY id DESC LIMIT $1").bind(limit).fetch_all(pool).await
}
