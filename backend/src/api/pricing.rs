//! The pricing routes: draft runs, publishing them, the market behind a zone-hour (the rules and
//! SQL are [`crate::domain::pricing`]).

use axum::extract::State;
use axum::http::StatusCode;
use serde::Deserialize;
use uuid::Uuid;

use crate::api::auth::Admin;
use crate::api::error::{AppError, AppResult};
use crate::api::extract::{ApiJson, ApiPath, ApiQuery};
use crate::domain::pricing::{self, MarketView, PricingRun, RunSummary};
use crate::domain::{parse_date, SlotStart};
use crate::state::AppState;

#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RunRequest {
    /// The city's local day to price, `YYYY-MM-DD` (today or later by the city's clock; 23 or
    /// 25 hours when daylight saving starts or ends).
    #[schema(pattern = r"^20[2-9][0-9]-(0[1-9]|1[0-2])-(0[1-9]|1[0-9]|2[0-8])$")]
    pub date: String,
    /// Zone codes (default: all zones).
    #[serde(default)]
    #[schema(min_items = 1, max_items = 1000)]
    pub zones: Option<Vec<String>>,
}

#[utoipa::path(post, path = "/api/v1/admin/pricing-runs", tag = "pricing", request_body = RunRequest,
    responses((status = 201, body = PricingRun),
              (status = 409, body = crate::api::error::Problem, description = "`policy-infeasible`: a zone's policy cannot be priced with its delay table"),
              (status = 422, body = crate::api::error::Problem, description = "a field is refused, `field` names it (also a date in the past or more than a year ahead, and unknown zones)")), security(("bearer" = [])))]
pub async fn post_run(
    State(state): State<AppState>,
    Admin(admin): Admin,
    ApiJson(req): ApiJson<RunRequest>,
) -> AppResult<(StatusCode, axum::Json<PricingRun>)> {
    Ok((
        StatusCode::CREATED,
        axum::Json(
            pricing::create_run(
                &state.pool,
                &state.delay_cache,
                state.clock.now(),
                &state.config,
                Some(&admin),
                &req.date,
                req.zones.as_deref(),
            )
            .await?,
        ),
    ))
}

fn parse_run_id(raw: &str) -> AppResult<Uuid> {
    Uuid::parse_str(raw.trim()).map_err(|_| AppError::not_found("pricing run"))
}

#[utoipa::path(get, path = "/api/v1/admin/pricing-runs/{id}", tag = "pricing", params(("id" = String, Path)),
    responses((status = 200, body = PricingRun), (status = 404, body = crate::api::error::Problem)), security(("bearer" = [])))]
pub async fn get_run(
    State(state): State<AppState>,
    Admin(_): Admin,
    ApiPath(id): ApiPath<String>,
) -> AppResult<axum::Json<PricingRun>> {
    Ok(axum::Json(
        pricing::load_run(&state.pool, parse_run_id(&id)?).await?,
    ))
}

#[utoipa::path(post, path = "/api/v1/admin/pricing-runs/{id}/publish", tag = "pricing", params(("id" = String, Path)),
    responses((status = 200, body = PricingRun), (status = 404, body = crate::api::error::Problem), (status = 409, body = crate::api::error::Problem)), security(("bearer" = [])))]
pub async fn post_publish(
    State(state): State<AppState>,
    Admin(admin): Admin,
    ApiPath(id): ApiPath<String>,
) -> AppResult<axum::Json<PricingRun>> {
    Ok(axum::Json(
        pricing::publish(
            &state.pool,
            &state.feed_cache,
            state.clock.now(),
            Some(&admin),
            parse_run_id(&id)?,
        )
        .await?,
    ))
}

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct RunsQuery {
    /// A local day of the city, `YYYY-MM-DD`: the runs pricing it.
    #[param(pattern = r"^20[2-9][0-9]-(0[1-9]|1[0-2])-(0[1-9]|1[0-9]|2[0-8])$")]
    pub date: Option<String>,
}

#[utoipa::path(get, path = "/api/v1/admin/pricing-runs", tag = "pricing", params(RunsQuery), responses((status = 200, body = [RunSummary])), security(("bearer" = [])))]
pub async fn get_runs(
    State(state): State<AppState>,
    Admin(_): Admin,
    ApiQuery(q): ApiQuery<RunsQuery>,
) -> AppResult<axum::Json<Vec<RunSummary>>> {
    let date = match q.date {
        Some(d) => Some(parse_date(&d).map_err(|e| AppError::Invalid {
            status: StatusCode::BAD_REQUEST,
            kind: "invalid-query",
            field: Some("date".into()),
            detail: e,
        })?),
        None => None,
    };
    Ok(axum::Json(pricing::list_runs(&state.pool, date).await?))
}

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct MarketQuery {
    /// The start of the zone-hour, RFC 3339 on the full hour.
    #[param(
        pattern = r"^20[2-9][0-9]-(0[1-9]|1[0-2])-(0[1-9]|1[0-9]|2[0-8])T([01][0-9]|2[0-3]):00:00Z$"
    )]
    pub start: String,
}

#[utoipa::path(get, path = "/api/v1/admin/zones/{code}/market", tag = "pricing", params(("code" = String, Path), MarketQuery),
    responses((status = 200, body = MarketView), (status = 400, body = crate::api::error::Problem, description = "`start` is missing or not the start of an hour"),
              (status = 404, body = crate::api::error::Problem),
              (status = 409, body = crate::api::error::Problem, description = "`policy-infeasible`: the zone's policy cannot be priced with its delay table"),
              (status = 422, body = crate::api::error::Problem, description = "`code` is not a zone code")), security(("bearer" = [])))]
pub async fn get_market(
    State(state): State<AppState>,
    Admin(_): Admin,
    ApiPath(code): ApiPath<String>,
    ApiQuery(q): ApiQuery<MarketQuery>,
) -> AppResult<axum::Json<MarketView>> {
    let zone = crate::domain::zones::parse_zone_path(&code)?;
    let start = SlotStart::parse(&q.start).map_err(|e| AppError::Invalid {
        status: StatusCode::BAD_REQUEST,
        kind: "invalid-query",
        field: Some("start".into()),
        detail: e,
    })?;
    Ok(axum::Json(
        pricing::market_view(
            &state.pool,
            &state.delay_cache,
            state.clock.now(),
            &state.config,
            &zone,
            start,
        )
        .await?,
    ))
}

/// The routes of this concept (each declared once, for the router and the OpenAPI document).
pub fn routes() -> utoipa_axum::router::OpenApiRouter<AppState> {
    use utoipa_axum::routes;
    utoipa_axum::router::OpenApiRouter::new()
        .routes(routes!(post_run, get_runs))
        .routes(routes!(get_run))
        .routes(routes!(post_publish))
        .routes(routes!(get_market))
}
