//! The zones' routes: the zones, a zone's slots of a day, and the admin's zone and slot writes
//! (the records and rules are in [`crate::domain::zones`]).

use axum::extract::State;
use axum::http::StatusCode;
use serde::Deserialize;

use crate::api::auth::Admin;
use crate::api::error::{AppError, AppResult};
use crate::api::extract::{ApiJson, ApiPath, ApiQuery};
use crate::domain::zones::{self, parse_zone_path, Slot, SlotUpsert, Zone, ZoneUpsert};
use crate::domain::{parse_date, SlotStart, ZoneCode};
use crate::state::AppState;

#[utoipa::path(get, path = "/api/v1/zones", tag = "zones", responses((status = 200, body = [Zone])))]
pub async fn get_zones(State(state): State<AppState>) -> AppResult<axum::Json<Vec<Zone>>> {
    Ok(axum::Json(zones::list_zones(&state.pool).await?))
}

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct SlotsQuery {
    /// The city's local day, `YYYY-MM-DD` (default: today by the service clock, in the city).
    #[param(pattern = r"^20[2-9][0-9]-(0[1-9]|1[0-2])-(0[1-9]|1[0-9]|2[0-8])$")]
    pub date: Option<String>,
}

#[utoipa::path(get, path = "/api/v1/zones/{code}/slots", tag = "zones", params(("code" = String, Path), SlotsQuery),
    responses((status = 200, body = [Slot]), (status = 404, body = crate::api::error::Problem)))]
pub async fn get_slots(
    State(state): State<AppState>,
    ApiPath(code): ApiPath<String>,
    ApiQuery(q): ApiQuery<SlotsQuery>,
) -> AppResult<axum::Json<Vec<Slot>>> {
    let zone = ZoneCode::parse(&code).map_err(|_| AppError::not_found("zone"))?;
    let now = state.clock.now();
    let date = match q.date {
        Some(d) => parse_date(&d).map_err(|e| AppError::Invalid {
            status: StatusCode::BAD_REQUEST,
            kind: "invalid-query",
            field: Some("date".into()),
            detail: e,
        })?,
        None => state.config.city_tz.date_of(now),
    };
    let slots = zones::zone_slots(&state.pool, &state.config.city_tz, &zone, date, now).await?;
    Ok(axum::Json(slots))
}

#[utoipa::path(put, path = "/api/v1/admin/zones/{code}", tag = "admin", params(("code" = String, Path)), request_body = ZoneUpsert,
    responses((status = 200, body = Zone), (status = 422, body = crate::api::error::Problem)), security(("bearer" = [])))]
pub async fn put_zone(
    State(state): State<AppState>,
    Admin(admin): Admin,
    ApiPath(code): ApiPath<String>,
    ApiJson(req): ApiJson<ZoneUpsert>,
) -> AppResult<axum::Json<Zone>> {
    let code = parse_zone_path(&code)?;
    let zone = zones::upsert_zone(&state.pool, &admin, &code, &req, state.clock.now()).await?;
    Ok(axum::Json(zone))
}

#[utoipa::path(put, path = "/api/v1/admin/zones/{code}/slots/{start}", tag = "admin", params(("code" = String, Path), ("start" = String, Path)), request_body = SlotUpsert,
    responses((status = 200, body = Slot), (status = 404, body = crate::api::error::Problem), (status = 409, body = crate::api::error::Problem), (status = 422, body = crate::api::error::Problem)), security(("bearer" = [])))]
pub async fn put_slot(
    State(state): State<AppState>,
    Admin(admin): Admin,
    ApiPath((code, start)): ApiPath<(String, String)>,
    ApiJson(req): ApiJson<SlotUpsert>,
) -> AppResult<axum::Json<Slot>> {
    let zone = parse_zone_path(&code)?;
    let start = SlotStart::parse(&start).map_err(|e| AppError::invalid("start", e))?;
    let slot = zones::set_slot(
        &state.pool,
        &state.feed_cache,
        &state.config.city_tz,
        &admin,
        &zone,
        start,
        &req,
        state.clock.now(),
    )
    .await?;
    Ok(axum::Json(slot))
}

/// The routes of this concept (each declared once, for the router and the OpenAPI document).
pub fn routes() -> utoipa_axum::router::OpenApiRouter<AppState> {
    use utoipa_axum::routes;
    utoipa_axum::router::OpenApiRouter::new()
        .routes(routes!(get_zones))
        .routes(routes!(get_slots))
        .routes(routes!(put_zone))
        .routes(routes!(put_slot))
}
