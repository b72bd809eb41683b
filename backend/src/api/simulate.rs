//! The simulated day's API: start, watch and cancel a run ([`crate::simulate`]).

use axum::extract::State;
use axum::http::StatusCode;

use serde::Serialize;
use uuid::Uuid;

use crate::api::auth::Admin;
use crate::api::error::{AppError, AppResult};
use crate::api::extract::{ApiJson, ApiPath};
use crate::simulate::{load, request_cancel, start, SimRequest, SimRun};
use crate::state::AppState;

#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct Started {
    pub id: Uuid,
}

#[utoipa::path(post, path = "/api/v1/admin/simulations", tag = "simulation", request_body = SimRequest,
    responses((status = 202, body = Started, description = "started; whether the zones exist is checked by the run itself"),
              (status = 409, body = crate::api::error::Problem, description = "the clock is not simulated, or a simulated day is already running"),
              (status = 422, body = crate::api::error::Problem, description = "a field is refused, `field` names it (also `to_hour`: hours satisfy from_hour < to_hour)")), security(("bearer" = [])))]
pub async fn post_simulation(
    State(state): State<AppState>,
    Admin(admin): Admin,
    ApiJson(req): ApiJson<SimRequest>,
) -> AppResult<(StatusCode, axum::Json<Started>)> {
    let id = start(&state, req.clone()).await?;
    let mut conn = state.pool.acquire().await?;
    crate::domain::audit::record(
        &mut conn,
        &admin,
        "simulation.start",
        &id.to_string(),
        serde_json::to_value(&req).unwrap(),
        state.clock.now(),
    )
    .await?;
    Ok((StatusCode::ACCEPTED, axum::Json(Started { id })))
}

fn parse_id(raw: &str) -> AppResult<Uuid> {
    Uuid::parse_str(raw.trim()).map_err(|_| AppError::not_found("simulation"))
}

#[utoipa::path(get, path = "/api/v1/admin/simulations/{id}", tag = "simulation", params(("id" = String, Path)),
    responses((status = 200, body = SimRun), (status = 404, body = crate::api::error::Problem)), security(("bearer" = [])))]
pub async fn get_simulation(
    State(state): State<AppState>,
    Admin(_): Admin,
    ApiPath(id): ApiPath<String>,
) -> AppResult<axum::Json<SimRun>> {
    Ok(axum::Json(load(&state, parse_id(&id)?).await?))
}

#[utoipa::path(post, path = "/api/v1/admin/simulations/{id}/cancel", tag = "simulation", params(("id" = String, Path)),
    responses((status = 202), (status = 404, body = crate::api::error::Problem, description = "no such simulation"), (status = 409, body = crate::api::error::Problem)), security(("bearer" = [])))]
pub async fn post_cancel(
    State(state): State<AppState>,
    Admin(_): Admin,
    ApiPath(id): ApiPath<String>,
) -> AppResult<StatusCode> {
    request_cancel(&state, parse_id(&id)?).await?;
    Ok(StatusCode::ACCEPTED)
}

/// The routes of the simulated day (each declared once, for the router and the OpenAPI document).
pub fn routes() -> utoipa_axum::router::OpenApiRouter<AppState> {
    use utoipa_axum::routes;
    utoipa_axum::router::OpenApiRouter::new()
        .routes(routes!(post_simulation))
        .routes(routes!(get_simulation))
        .routes(routes!(post_cancel))
}
