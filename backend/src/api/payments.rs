//! The top-up routes and the payment provider's webhook ([`crate::domain::payments`]).

use axum::body::Bytes;
use axum::extract::State;
use axum::http::{HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use chrono::Utc;
use serde::Deserialize;
use uuid::Uuid;

use crate::api::auth::Driver;
use crate::api::error::{AppError, AppResult};
use crate::api::extract::{parse_json, ApiJson, ApiPath};
use crate::domain::payments::{self, TopUp, WebhookEvent, WebhookReceipt};
use crate::state::AppState;

#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct TopUpRequest {
    /// 1 to 100000 cents.
    #[schema(minimum = 1, maximum = 100000)]
    pub amount_cents: i64,
}

fn idempotency_key(headers: &HeaderMap) -> AppResult<String> {
    crate::domain::passes::check_idempotency_key(
        headers
            .get("idempotency-key")
            .map(|v| v.to_str().unwrap_or("\u{0}")),
    )
    .map_err(|_| {
        AppError::bad_request(
            Some("Idempotency-Key".into()),
            "a top-up needs an Idempotency-Key header of 1 to 255 printable ASCII characters",
        )
    })
}

#[utoipa::path(post, path = "/api/v1/wallet/top-ups", request_body = TopUpRequest, tag = "wallet",
    params(("Idempotency-Key" = String, Header, description = "required; the same key returns the same top-up")),
    responses((status = 201, body = TopUp, description = "created (succeeded at once in test mode, pending in webhook mode); a replay of the key answers the same top-up with header idempotent-replayed"),
              (status = 400, body = crate::api::error::Problem),
              (status = 422, body = crate::api::error::Problem, description = "a field is refused, `field` names it; `idempotency-key-reused`: the key was used for a top-up of another amount")), security(("bearer" = [])))]
pub async fn post_top_up(
    State(state): State<AppState>,
    Driver(user): Driver,
    headers: HeaderMap,
    ApiJson(req): ApiJson<TopUpRequest>,
) -> AppResult<Response> {
    payments::check_amount(req.amount_cents)?;
    let key = idempotency_key(&headers)?;
    let out = payments::request_top_up(
        &state.pool,
        state.config.payment_mode(),
        user.id,
        &key,
        req.amount_cents,
        state.clock.now(),
    )
    .await?;
    let mut resp = (StatusCode::CREATED, axum::Json(out.top_up)).into_response();
    if out.replayed {
        resp.headers_mut()
            .insert("idempotent-replayed", HeaderValue::from_static("true"));
    }
    Ok(resp)
}

#[utoipa::path(get, path = "/api/v1/wallet/top-ups/{id}", tag = "wallet", params(("id" = String, Path)),
    responses((status = 200, body = TopUp), (status = 404, body = crate::api::error::Problem)), security(("bearer" = [])))]
pub async fn get_top_up(
    State(state): State<AppState>,
    Driver(user): Driver,
    ApiPath(id): ApiPath<String>,
) -> AppResult<axum::Json<TopUp>> {
    let id = Uuid::parse_str(id.trim()).map_err(|_| AppError::not_found("top-up"))?;
    Ok(axum::Json(
        payments::top_up(&state.pool, user.id, id).await?,
    ))
}

#[utoipa::path(post, path = "/api/v1/payments/webhook", tag = "wallet", request_body = WebhookEvent,
    params(("PP-Signature" = String, Header, description = "t=<unix seconds>,v1=<hex HMAC-SHA256(secret, \"<t>.<raw body>\")>")),
    responses((status = 200, body = WebhookReceipt),
              (status = 400, body = crate::api::error::Problem, description = "`PP-Signature` is missing, stale or does not sign the body with the provider's secret (always so while `PP_PAYMENT_WEBHOOK_SECRET` is unset)"),
              (status = 422, body = crate::api::error::Problem, description = "a field is refused, `field` names it (also an unknown `top_up_id` or an `amount_cents` other than the top-up's)")))]
pub async fn post_webhook(
    State(state): State<AppState>,
    headers: HeaderMap,
    body: Bytes,
) -> AppResult<axum::Json<WebhookReceipt>> {
    // The signature's freshness is judged by the real clock (the provider's), not the simulated one.
    payments::verify_signature(
        state.config.payment_webhook_secret.as_deref(),
        headers.get("pp-signature").and_then(|v| v.to_str().ok()),
        &body,
        Utc::now(),
    )?;
    let ev: WebhookEvent = parse_json(&body)?;
    Ok(axum::Json(
        payments::apply_event(&state.pool, &ev, state.clock.now()).await?,
    ))
}

/// The routes of this concept (each declared once, for the router and the OpenAPI document).
pub fn routes() -> utoipa_axum::router::OpenApiRouter<AppState> {
    use utoipa_axum::routes;
    utoipa_axum::router::OpenApiRouter::new()
        .routes(routes!(post_top_up))
        .routes(routes!(get_top_up))
        .routes(routes!(post_webhook))
}
