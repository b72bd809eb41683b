//! The settlement route: an admin settles one ended zone-hour (the rules are
//! [`crate::domain::settlement`]).

use axum::extract::State;
use axum::http::StatusCode;
use serde::Deserialize;

use crate::api::auth::Admin;
use crate::api::error::{AppError, AppResult};
use crate::api::extract::ApiJson;
use crate::domain::settlement::{settle_slot, Outcome, Settlement};
use crate::domain::{SlotStart, ZoneCode};
use crate::state::AppState;

#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SettleRequest {
    #[schema(pattern = r"^[A-Za-z0-9][A-Za-z0-9-]{0,15}$")]
    pub zone: String,
    /// The start of the zone-hour to settle, RFC 3339 on the full hour.
    #[schema(
        pattern = r"^20[2-9][0-9]-(0[1-9]|1[0-2])-(0[1-9]|1[0-9]|2[0-8])T([01][0-9]|2[0-3]):00:00Z$"
    )]
    pub start: String,
}

#[utoipa::path(post, path = "/api/v1/admin/settlements", tag = "settlement", request_body = SettleRequest,
    responses((status = 201, body = Settlement), (status = 409, body = crate::api::error::Problem), (status = 404, body = crate::api::error::Problem)), security(("bearer" = [])))]
pub async fn post_settlement(
    State(state): State<AppState>,
    Admin(admin): Admin,
    ApiJson(req): ApiJson<SettleRequest>,
) -> AppResult<(StatusCode, axum::Json<Settlement>)> {
    let zone = ZoneCode::parse(&req.zone).map_err(|e| AppError::invalid("zone", e))?;
    let start = SlotStart::parse(&req.start).map_err(|e| AppError::invalid("start", e))?;
    match settle_slot(&state.pool, state.clock.now(), &zone, start, &admin.email).await? {
        Outcome::Settled(s) => {
            let mut conn = state.pool.acquire().await?;
            crate::domain::audit::record(
                &mut conn,
                &admin,
                "settlement.run",
                &format!("{zone}@{}", start.at().to_rfc3339()),
                serde_json::json!({"revenue_cents": s.revenue_cents, "pool_cents": s.pool_cents}),
                state.clock.now(),
            )
            .await?;
            Ok((StatusCode::CREATED, axum::Json(s)))
        }
        Outcome::AlreadySettled(s) => Err(AppError::conflict(
            "already-settled",
            format!(
                "this zone-hour was settled at {} by {}",
                s.created_at.to_rfc3339(),
                s.settled_by
            ),
        )),
    }
}

/// The routes of this concept (each declared once, for the router and the OpenAPI document).
pub fn routes() -> utoipa_axum::router::OpenApiRouter<AppState> {
    use utoipa_axum::routes;
    utoipa_axum::router::OpenApiRouter::new().routes(routes!(post_settlement))
}
