//! The admin audit log's route (the log itself is [`crate::domain::audit`]).

use axum::extract::State;
use serde::Deserialize;

use crate::api::auth::Admin;
use crate::api::error::{AppError, AppResult};
use crate::api::extract::ApiQuery;
use crate::domain::audit::{self, AuditEntry};
use crate::state::AppState;

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct AuditQuery {
    /// At most this many entries, newest first (1..1000, default 200).
    #[param(minimum = 1, maximum = 1000)]
    pub limit: Option<i64>,
}

#[utoipa::path(get, path = "/api/v1/admin/audit", tag = "admin", params(AuditQuery), responses((status = 200, body = [AuditEntry])), security(("bearer" = [])))]
pub async fn get_audit(
    State(state): State<AppState>,
    Admin(_): Admin,
    ApiQuery(q): ApiQuery<AuditQuery>,
) -> AppResult<axum::Json<Vec<AuditEntry>>> {
    let limit = q.limit.unwrap_or(200);
    if !(1..=1000).contains(&limit) {
        return Err(AppError::Invalid {
            status: axum::http::StatusCode::BAD_REQUEST,
            kind: "invalid-query",
            field: Some("limit".into()),
            detail: "limit is 1..1000".into(),
        });
    }
    Ok(axum::Json(audit::list(&state.pool, limit).await?))
}

/// The routes of this concept (each declared once, for the router and the OpenAPI document).
pub fn routes() -> utoipa_axum::router::OpenApiRouter<AppState> {
    use utoipa_axum::routes;
    utoipa_axum::router::OpenApiRouter::new().routes(routes!(get_audit))
}
