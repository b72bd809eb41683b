//! The authority grant routes (the rules are [`crate::domain::grants`]).

use axum::extract::State;
use axum::http::StatusCode;
use serde::Deserialize;
use uuid::Uuid;

use crate::api::auth::Admin;
use crate::api::error::{AppError, AppResult};
use crate::api::extract::{ApiJson, ApiPath, ApiQuery};
use crate::domain::grants::{self, Actor, Grant, NewGrant};
use crate::domain::{parse_instant, ZoneCode};
use crate::state::AppState;

#[utoipa::path(post, path = "/api/v1/admin/grants", tag = "admin", request_body = NewGrant,
    responses((status = 201, body = Grant), (status = 422, body = crate::api::error::Problem)), security(("bearer" = [])))]
pub async fn post_grant(
    State(state): State<AppState>,
    Admin(admin): Admin,
    ApiJson(req): ApiJson<NewGrant>,
) -> AppResult<(StatusCode, axum::Json<Grant>)> {
    Ok((
        StatusCode::CREATED,
        axum::Json(
            grants::create_grant(
                &state.pool,
                &state.feed_cache,
                state.clock.now(),
                Actor::Admin(&admin),
                &req,
            )
            .await?,
        ),
    ))
}

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct GrantQuery {
    /// A zone code: the grants covering it (empty: any zone).
    #[param(pattern = r"^([A-Za-z0-9][A-Za-z0-9-]{0,15})?$")]
    pub zone: Option<String>,
    /// An RFC 3339 instant: the grants granted in the hour containing it (empty: any time).
    #[param(
        pattern = r"^(20[2-9][0-9]-(0[1-9]|1[0-2])-(0[1-9]|1[0-9]|2[0-8])T([01][0-9]|2[0-3]):[0-5][0-9]:[0-5][0-9](\.[0-9]{1,9})?(Z|[+-](0[0-9]|1[0-4]):[0-5][0-9]))?$"
    )]
    pub at: Option<String>,
}

fn query_err(field: &str, detail: String) -> AppError {
    AppError::Invalid {
        status: StatusCode::BAD_REQUEST,
        kind: "invalid-query",
        field: Some(field.into()),
        detail,
    }
}

#[utoipa::path(get, path = "/api/v1/admin/grants", tag = "admin", params(GrantQuery),
    responses((status = 200, body = [Grant]), (status = 400, body = crate::api::error::Problem)), security(("bearer" = [])))]
pub async fn get_grants(
    State(state): State<AppState>,
    Admin(_): Admin,
    ApiQuery(q): ApiQuery<GrantQuery>,
) -> AppResult<axum::Json<Vec<Grant>>> {
    let zone = match q.zone.as_deref().filter(|z| !z.is_empty()) {
        None => None,
        Some(z) => Some(ZoneCode::parse(z).map_err(|e| query_err("zone", e))?),
    };
    let at = match q.at.as_deref().filter(|a| !a.is_empty()) {
        None => None,
        Some(a) => Some(parse_instant(a).map_err(|e| query_err("at", e))?),
    };
    Ok(axum::Json(
        grants::list_grants(&state.pool, zone.as_ref(), at).await?,
    ))
}

#[utoipa::path(delete, path = "/api/v1/admin/grants/{id}", tag = "admin", params(("id" = String, Path)),
    responses((status = 200, body = Grant), (status = 404, body = crate::api::error::Problem)), security(("bearer" = [])))]
pub async fn delete_grant(
    State(state): State<AppState>,
    Admin(admin): Admin,
    ApiPath(id): ApiPath<String>,
) -> AppResult<axum::Json<Grant>> {
    let id = Uuid::parse_str(id.trim()).map_err(|_| AppError::not_found("grant"))?;
    Ok(axum::Json(
        grants::end_grant(
            &state.pool,
            &state.feed_cache,
            state.clock.now(),
            &admin,
            id,
        )
        .await?,
    ))
}

/// The routes of this concept (each declared once, for the router and the OpenAPI document).
pub fn routes() -> utoipa_axum::router::OpenApiRouter<AppState> {
    use utoipa_axum::routes;
    utoipa_axum::router::OpenApiRouter::new()
        .routes(routes!(post_grant, get_grants))
        .routes(routes!(delete_grant))
}
