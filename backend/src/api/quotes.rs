//! The quote route: one zone's quote, or a route's (the rules are in [`crate::domain::quotes`]
//! and [`crate::domain::route_passes`]).

use axum::extract::State;
use axum::http::StatusCode;
use serde::{Deserialize, Serialize};

use crate::api::auth::Driver;
use crate::api::error::{AppError, AppResult};
use crate::api::extract::ApiJson;
use crate::domain::quotes::{self, Quote, QuoteAsk};
use crate::domain::route_passes::{self, RouteQuote};
use crate::state::AppState;

#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct QuoteRequest {
    /// The zone of a single quote (exactly one of `zone` and `zones`).
    #[serde(default)]
    #[schema(pattern = r"^[A-Za-z0-9][A-Za-z0-9-]{0,15}$")]
    pub zone: Option<String>,
    /// A route: 2 to 12 distinct zones of one hour, held and bought all or none (`route_passes`).
    #[serde(default)]
    #[schema(min_items = 2, max_items = 12)]
    pub zones: Option<Vec<String>>,
    /// The start of an hour, RFC 3339 (e.g. 2026-12-16T08:00:00Z).
    #[schema(
        pattern = r"^20[2-9][0-9]-(0[1-9]|1[0-2])-(0[1-9]|1[0-9]|2[0-8])T([01][0-9]|2[0-3]):00:00Z$"
    )]
    pub start: String,
    #[schema(format = Uuid)]
    pub vehicle_id: String,
    /// 1 = standard (default), 2 = express where the zone-hour sells it (see `tiers`).
    #[serde(default)]
    #[schema(minimum = 1, maximum = 2)]
    pub level: Option<i64>,
}

/// The answer to a quote request: one zone's quote, or a route's (`zones`).
#[derive(Debug, Serialize, utoipa::ToSchema)]
#[serde(untagged)]
pub enum QuoteAnswer {
    Zone(Quote),
    Route(RouteQuote),
}

#[utoipa::path(post, path = "/api/v1/quotes", request_body = QuoteRequest, tag = "passes",
    responses((status = 201, body = QuoteAnswer), (status = 404, body = crate::api::error::Problem, description = "no slot for this zone and hour"), (status = 409, body = crate::api::error::Problem), (status = 422, body = crate::api::error::Problem)), security(("bearer" = [])))]
pub async fn post_quote(
    State(state): State<AppState>,
    Driver(user): Driver,
    ApiJson(req): ApiJson<QuoteRequest>,
) -> AppResult<(StatusCode, axum::Json<QuoteAnswer>)> {
    let (now, ttl_s) = (state.clock.now(), state.config.quote_ttl_s);
    // A route (see route_passes): exactly one of `zone` and `zones`.
    if let Some(zones) = &req.zones {
        if req.zone.is_some() {
            return Err(AppError::invalid(
                "zones",
                "give either zone (one zone) or zones (a route), not both",
            ));
        }
        let ask = route_passes::RouteAsk {
            user_id: user.id,
            zones,
            start: &req.start,
            vehicle_id: &req.vehicle_id,
            level: req.level,
        };
        let q = route_passes::create_route_quote(&state.pool, now, ttl_s, &ask).await?;
        return Ok((StatusCode::CREATED, axum::Json(QuoteAnswer::Route(q))));
    }
    let Some(zone) = req.zone.as_deref() else {
        return Err(AppError::invalid(
            "zone",
            "zone is required (or zones, for a route)",
        ));
    };
    let ask = QuoteAsk {
        user_id: user.id,
        zone,
        start: &req.start,
        vehicle_id: &req.vehicle_id,
        level: req.level,
    };
    let q = quotes::create_quote_at_level(&state.pool, now, ttl_s, &ask).await?;
    Ok((StatusCode::CREATED, axum::Json(QuoteAnswer::Zone(q))))
}

/// The routes of this concept (each declared once, for the router and the OpenAPI document).
pub fn routes() -> utoipa_axum::router::OpenApiRouter<AppState> {
    use utoipa_axum::routes;
    utoipa_axum::router::OpenApiRouter::new().routes(routes!(post_quote))
}
