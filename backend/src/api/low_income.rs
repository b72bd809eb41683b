//! The low-income verification's route ([`crate::domain::low_income`]).

use axum::extract::State;
use serde::Deserialize;
use uuid::Uuid;

use crate::api::auth::Admin;
use crate::api::error::{AppError, AppResult};
use crate::api::extract::{ApiJson, ApiPath};
use crate::domain::low_income::{self, LowIncomeStatus};
use crate::state::AppState;

#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct LowIncomeRequest {
    /// true: verified low-income; false: the verification is revoked.
    pub verified: bool,
}

#[utoipa::path(post, path = "/api/v1/admin/users/{id}/low-income", tag = "admin", params(("id" = String, Path)),
    request_body = LowIncomeRequest,
    responses((status = 200, body = LowIncomeStatus), (status = 404, body = crate::api::error::Problem), (status = 409, body = crate::api::error::Problem)),
    security(("bearer" = [])))]
pub async fn post_low_income(
    State(state): State<AppState>,
    Admin(admin): Admin,
    ApiPath(id): ApiPath<String>,
    ApiJson(req): ApiJson<LowIncomeRequest>,
) -> AppResult<axum::Json<LowIncomeStatus>> {
    let id = Uuid::parse_str(id.trim()).map_err(|_| AppError::not_found("user"))?;
    let status =
        low_income::set_low_income(&state.pool, &admin, id, req.verified, state.clock.now())
            .await?;
    Ok(axum::Json(status))
}

/// The routes of this concept (each declared once, for the router and the OpenAPI document).
pub fn routes() -> utoipa_axum::router::OpenApiRouter<AppState> {
    use utoipa_axum::routes;
    utoipa_axum::router::OpenApiRouter::new().routes(routes!(post_low_income))
}
