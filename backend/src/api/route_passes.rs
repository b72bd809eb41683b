//! A route's own routes: read and cancel a bought route (its quote and purchase go through the
//! quote and pass routes; the rules are in [`crate::domain::route_passes`]).

use axum::extract::State;
use uuid::Uuid;

use crate::api::auth::Driver;
use crate::api::error::{AppError, AppResult};
use crate::api::extract::ApiPath;
use crate::domain::route_passes::{self, RouteReceipt};
use crate::state::AppState;

#[utoipa::path(get, path = "/api/v1/routes/{id}", tag = "passes", params(("id" = String, Path, description = "the route id (its quote's id)")),
    responses((status = 200, body = RouteReceipt), (status = 404, body = crate::api::error::Problem)), security(("bearer" = [])))]
pub async fn get_route_api(
    State(state): State<AppState>,
    Driver(user): Driver,
    ApiPath(id): ApiPath<String>,
) -> AppResult<axum::Json<RouteReceipt>> {
    let id = Uuid::parse_str(id.trim()).map_err(|_| AppError::not_found("route"))?;
    Ok(axum::Json(
        route_passes::get_route(&state.pool, user.id, id).await?,
    ))
}

#[utoipa::path(post, path = "/api/v1/routes/{id}/cancel", tag = "passes", params(("id" = String, Path, description = "the route id (its quote's id)")),
    responses((status = 200, body = RouteReceipt), (status = 404, body = crate::api::error::Problem), (status = 409, body = crate::api::error::Problem)), security(("bearer" = [])))]
pub async fn post_cancel_route(
    State(state): State<AppState>,
    Driver(user): Driver,
    ApiPath(id): ApiPath<String>,
) -> AppResult<axum::Json<RouteReceipt>> {
    let id = Uuid::parse_str(id.trim()).map_err(|_| AppError::not_found("route"))?;
    let now = state.clock.now();
    let receipt =
        route_passes::cancel_route(&state.pool, &state.feed_cache, now, user.id, id).await?;
    Ok(axum::Json(receipt))
}

/// The routes of this concept (the quote and the purchase are `quotes`' and `passes`' routes).
pub fn routes() -> utoipa_axum::router::OpenApiRouter<AppState> {
    use utoipa_axum::routes;
    utoipa_axum::router::OpenApiRouter::new()
        .routes(routes!(get_route_api))
        .routes(routes!(post_cancel_route))
}
