//! `POST /api/v1/admin/clock {"now": RFC3339}` moves the simulated clock (an admin's request on a
//! real clock is 404: there is no simulated clock to move); `GET /api/v1/clock` reads it.

use axum::extract::State;
use serde::{Deserialize, Serialize};

use crate::api::auth::Admin;
use crate::api::error::{AppError, AppResult};
use crate::api::extract::ApiJson;
use crate::domain::audit;
use crate::state::AppState;

#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SetClock {
    /// An RFC 3339 instant, not before the clock's current time.
    #[schema(
        pattern = r"^20[2-9][0-9]-(0[1-9]|1[0-2])-(0[1-9]|1[0-9]|2[0-8])T([01][0-9]|2[0-3]):[0-5][0-9]:[0-5][0-9](\.[0-9]{1,9})?(Z|[+-](0[0-9]|1[0-4]):[0-5][0-9])$"
    )]
    pub now: String,
}

#[derive(Debug, Serialize, Deserialize, utoipa::ToSchema)]
pub struct ClockView {
    pub now: chrono::DateTime<chrono::Utc>,
    pub simulated: bool,
}

#[utoipa::path(post, path = "/api/v1/admin/clock", tag = "admin", request_body = SetClock,
    responses((status = 200, body = ClockView), (status = 404, body = crate::api::error::Problem, description = "the service clock is real (PP_SIMULATED_CLOCK is not set)"),
              (status = 409, body = crate::api::error::Problem)), security(("bearer" = [])))]
pub async fn post_clock(
    State(state): State<AppState>,
    Admin(admin): Admin,
    ApiJson(req): ApiJson<SetClock>,
) -> AppResult<axum::Json<ClockView>> {
    if !state.clock.is_simulated() {
        return Err(AppError::not_found("simulated clock"));
    }
    let to = crate::domain::parse_instant(&req.now).map_err(|e| AppError::invalid("now", e))?;
    let before = state.clock.now();
    state.clock.set(to).map_err(|e| AppError::Conflict {
        status: axum::http::StatusCode::CONFLICT,
        kind: "clock-backwards",
        detail: e.to_string(),
        field: Some("now".into()),
    })?;
    let mut conn = state.pool.acquire().await?;
    audit::record(
        &mut conn,
        &admin,
        "clock.set",
        "clock",
        serde_json::json!({"from": before, "to": to}),
        to,
    )
    .await?;
    Ok(axum::Json(ClockView {
        now: to,
        simulated: true,
    }))
}

#[utoipa::path(get, path = "/api/v1/clock", tag = "admin", responses((status = 200, body = ClockView)))]
pub async fn get_clock(State(state): State<AppState>) -> axum::Json<ClockView> {
    axum::Json(ClockView {
        now: state.clock.now(),
        simulated: state.clock.is_simulated(),
    })
}

/// The routes of this concept (each declared once, for the router and the OpenAPI document).
pub fn routes() -> utoipa_axum::router::OpenApiRouter<AppState> {
    use utoipa_axum::routes;
    utoipa_axum::router::OpenApiRouter::new().routes(routes!(get_clock))
}
