//! The vehicles' routes: a driver's vehicles, and their verification by an admin
//! ([`crate::domain::vehicles`]).

use axum::extract::State;
use axum::http::StatusCode;
use serde::Deserialize;

use crate::api::auth::{Admin, Driver};
use crate::api::error::{AppError, AppResult};
use crate::api::extract::{ApiJson, ApiPath};
use crate::domain::vehicles::{self, parse_uuid, Vehicle, VerifiedVehicle};
use crate::state::AppState;

#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewVehicle {
    /// 2 to 10 letters or digits (spaces and dashes are dropped, letters upper-cased).
    #[schema(pattern = r"^[A-Za-z0-9]{2,10}$")]
    pub plate: String,
    /// At most 60 printable characters.
    #[serde(default)]
    #[schema(max_length = 60, pattern = r"^[^\x00-\x1f\x7f-\x9f]*$")]
    pub label: Option<String>,
}

#[utoipa::path(post, path = "/api/v1/vehicles", request_body = NewVehicle, tag = "vehicles",
    responses((status = 201, body = Vehicle), (status = 409, body = crate::api::error::Problem), (status = 422, body = crate::api::error::Problem)), security(("bearer" = [])))]
pub async fn post_vehicle(
    State(state): State<AppState>,
    Driver(user): Driver,
    ApiJson(req): ApiJson<NewVehicle>,
) -> AppResult<(StatusCode, axum::Json<Vehicle>)> {
    let v = vehicles::add_vehicle(
        &state.pool,
        user.id,
        &req.plate,
        req.label.as_deref(),
        state.clock.now(),
    )
    .await?;
    Ok((StatusCode::CREATED, axum::Json(v)))
}

#[utoipa::path(get, path = "/api/v1/vehicles", tag = "vehicles", responses((status = 200, body = [Vehicle])), security(("bearer" = [])))]
pub async fn get_vehicles(
    State(state): State<AppState>,
    Driver(user): Driver,
) -> AppResult<axum::Json<Vec<Vehicle>>> {
    Ok(axum::Json(
        vehicles::list_vehicles(&state.pool, user.id).await?,
    ))
}

#[utoipa::path(delete, path = "/api/v1/vehicles/{id}", tag = "vehicles", params(("id" = String, Path)),
    responses((status = 204), (status = 404, body = crate::api::error::Problem)), security(("bearer" = [])))]
pub async fn delete_vehicle(
    State(state): State<AppState>,
    Driver(user): Driver,
    ApiPath(id): ApiPath<String>,
) -> AppResult<StatusCode> {
    let id = parse_uuid("id", &id).map_err(|_| AppError::not_found("vehicle"))?;
    vehicles::remove_vehicle(&state.pool, user.id, id, state.clock.now()).await?;
    Ok(StatusCode::NO_CONTENT)
}

#[utoipa::path(post, path = "/api/v1/admin/vehicles/{id}/verify", tag = "admin", params(("id" = String, Path)),
    responses((status = 200, body = VerifiedVehicle), (status = 404, body = crate::api::error::Problem)), security(("bearer" = [])))]
pub async fn post_verify(
    State(state): State<AppState>,
    Admin(admin): Admin,
    ApiPath(id): ApiPath<String>,
) -> AppResult<axum::Json<VerifiedVehicle>> {
    let id = parse_uuid("id", &id).map_err(|_| AppError::not_found("vehicle"))?;
    Ok(axum::Json(
        vehicles::verify_vehicle(&state.pool, &admin, id, state.clock.now()).await?,
    ))
}

/// The routes of this concept (each declared once, for the router and the OpenAPI document).
pub fn routes() -> utoipa_axum::router::OpenApiRouter<AppState> {
    use utoipa_axum::routes;
    utoipa_axum::router::OpenApiRouter::new()
        .routes(routes!(post_vehicle, get_vehicles))
        .routes(routes!(delete_vehicle))
        .routes(routes!(post_verify))
}
