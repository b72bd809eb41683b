//! The zone policy routes (the policy and its rules are [`crate::domain::policy`]).

use axum::extract::State;

use crate::api::auth::Admin;
use crate::api::error::AppResult;
use crate::api::extract::{ApiJson, ApiPath};
use crate::domain::policy::{self, PolicyUpsert, ZonePolicy};
use crate::domain::zones::parse_zone_path;
use crate::state::AppState;

#[utoipa::path(put, path = "/api/v1/admin/zones/{code}/policy", tag = "admin", params(("code" = String, Path)), request_body = PolicyUpsert,
    responses((status = 200, body = ZonePolicy), (status = 404, body = crate::api::error::Problem), (status = 422, body = crate::api::error::Problem)), security(("bearer" = [])))]
pub async fn put_policy(
    State(state): State<AppState>,
    Admin(admin): Admin,
    ApiPath(code): ApiPath<String>,
    ApiJson(req): ApiJson<PolicyUpsert>,
) -> AppResult<axum::Json<ZonePolicy>> {
    let zone = parse_zone_path(&code)?;
    Ok(axum::Json(
        policy::save(&state.pool, state.clock.now(), &admin, &zone, &req).await?,
    ))
}

#[utoipa::path(get, path = "/api/v1/admin/zones/{code}/policy", tag = "admin", params(("code" = String, Path)),
    responses((status = 200, body = ZonePolicy), (status = 404, body = crate::api::error::Problem), (status = 422, body = crate::api::error::Problem, description = "`code` is not a zone code")), security(("bearer" = [])))]
pub async fn get_policy(
    State(state): State<AppState>,
    Admin(_): Admin,
    ApiPath(code): ApiPath<String>,
) -> AppResult<axum::Json<ZonePolicy>> {
    let zone = parse_zone_path(&code)?;
    Ok(axum::Json(policy::get(&state.pool, &zone).await?))
}

/// The routes of this concept (each declared once, for the router and the OpenAPI document).
pub fn routes() -> utoipa_axum::router::OpenApiRouter<AppState> {
    use utoipa_axum::routes;
    utoipa_axum::router::OpenApiRouter::new().routes(routes!(put_policy, get_policy))
}
