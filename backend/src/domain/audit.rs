//! The admin audit log: every admin action, who and when.

use axum::extract::State;
use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use sqlx::PgConnection;

use crate::api::error::AppResult;
use crate::api::extract::ApiQuery;
use crate::domain::auth::{Admin, CurrentUser};
use crate::state::AppState;

/// Record one admin action inside the caller's transaction (so it commits with the action).
pub async fn record(
    conn: &mut PgConnection,
    actor: &CurrentUser,
    action: &str,
    subject: &str,
    details: serde_json::Value,
    now: DateTime<Utc>,
) -> AppResult<()> {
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
) -> AppResult<()> {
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

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct AuditQuery {
    /// At most this many entries, newest first (1..1000, default 200).
    #[param(minimum = 1, maximum = 1000)]
    pub limit: Option<i64>,
}

pub async fn list(state: &AppState, limit: i64) -> AppResult<Vec<AuditEntry>> {
    Ok(sqlx::query_as::<_, AuditEntry>("SELECT id, actor_email, action, subject, details, at FROM audit_log ORDER BY id DESC LIMIT $1").bind(limit).fetch_all(&state.pool).await?)
}

#[utoipa::path(get, path = "/api/v1/admin/audit", tag = "admin", params(AuditQuery), responses((status = 200, body = [AuditEntry])), security(("bearer" = [])))]
pub async fn get_audit(
    State(state): State<AppState>,
    Admin(_): Admin,
    ApiQuery(q): ApiQuery<AuditQuery>,
) -> AppResult<axum::Json<Vec<AuditEntry>>> {
    let limit = q.limit.unwrap_or(200);
    if !(1..=1000).contains(&limit) {
        return Err(crate::api::error::AppError::Invalid {
            status: axum::http::StatusCode::BAD_REQUEST,
            kind: "invalid-query",
            field: Some("limit".into()),
            detail: "limit is 1..1000".into(),
        });
    }
    Ok(axum::Json(list(&state, limit).await?))
}

/// The routes of this concept (each declared once, for the router and the OpenAPI document).
pub fn routes() -> utoipa_axum::router::OpenApiRouter<AppState> {
    use utoipa_axum::routes;
    utoipa_axum::router::OpenApiRouter::new().routes(routes!(get_audit))
}
