//! The passes' routes: buy (from a quote or in one step), list, cancel (the rules are in
//! [`crate::domain::passes`], [`crate::domain::one_step`] and [`crate::domain::route_passes`]).

use axum::extract::State;
use axum::http::{HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use uuid::Uuid;

use crate::api::auth::Driver;
use crate::api::error::{AppError, AppResult};
use crate::api::extract::{parse_json, ApiPath};
use crate::domain::passes::{
    self, check_idempotency_key, BuyRequest, Pass, Purchase, PurchaseError,
};
use crate::state::AppState;

/// A purchase from a held quote.
#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PurchaseRequest {
    #[schema(format = Uuid)]
    pub quote_id: String,
}

/// The body of `POST /api/v1/passes`: a quote to buy, or a one-step purchase.
#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(untagged)]
pub enum PassRequest {
    Quote(PurchaseRequest),
    OneStep(BuyRequest),
}

/// The answer to a purchase, as documented: a pass, or a route's receipt (`route_passes`).
#[derive(Serialize, utoipa::ToSchema)]
#[allow(dead_code)]
#[serde(untagged)]
enum PurchaseAnswer {
    Pass(Pass),
    Route(crate::domain::route_passes::RouteReceipt),
}

#[utoipa::path(post, path = "/api/v1/passes", request_body = PassRequest, tag = "passes",
    params(("Idempotency-Key" = String, Header, description = "required; replays return the first response")),
    responses((status = 201, body = PurchaseAnswer), (status = 400, body = crate::api::error::Problem), (status = 402, body = crate::api::error::Problem),
              (status = 404, body = crate::api::error::Problem, description = "no such quote (`quote_id`), or no slot for the zone and hour (`start`)"),
              (status = 409, body = crate::api::error::Problem), (status = 410, body = crate::api::error::Problem),
              (status = 422, body = crate::api::error::Problem, description = "a field is refused, `field` names it: among others `unknown-vehicle` (`vehicle_id` is not one of the caller's vehicles) and `idempotency-key-reused` (the key was used with another body)")),
    security(("bearer" = [])))]
pub async fn post_pass(
    State(state): State<AppState>,
    Driver(user): Driver,
    headers: HeaderMap,
    body: Result<axum::body::Bytes, axum::extract::rejection::BytesRejection>,
) -> AppResult<Response> {
    // An oversize body is a 413 problem like on every other JSON route (not axum's plain-text rejection).
    let body = body.map_err(|e| AppError::Invalid {
        status: e.status(),
        kind: "payload-too-large",
        field: Some("body".into()),
        detail: format!(
            "the body exceeds {} bytes",
            crate::api::extract::MAX_BODY_BYTES
        ),
    })?;
    let key = check_idempotency_key(
        headers
            .get("idempotency-key")
            .map(|v| v.to_str().unwrap_or("\u{0}")),
    )?;
    check_json_content_type(&headers)?;
    let (p, kind) = buy_either_form(&state, user.id, &key, &body).await?;
    crate::infra::telemetry::purchase(
        kind,
        match &p {
            Ok(p) if p.replayed => "replayed",
            Ok(_) => "purchased",
            Err(e) => e.reason(),
        },
    );
    Ok(render_purchase(p?))
}

/// A purchase body is JSON (else 415 naming `content-type`).
fn check_json_content_type(headers: &HeaderMap) -> AppResult<()> {
    let ct = headers
        .get(axum::http::header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    if !ct.to_ascii_lowercase().starts_with("application/json") {
        return Err(AppError::Invalid {
            status: StatusCode::UNSUPPORTED_MEDIA_TYPE,
            kind: "unsupported-media-type",
            field: Some("content-type".into()),
            detail: "expected Content-Type: application/json".into(),
        });
    }
    Ok(())
}

/// Parse the body as a quote purchase or a one-step purchase and run it: the outcome (the
/// parse error is the outer one) and the form's name (the metrics' `kind`).
async fn buy_either_form(
    state: &AppState,
    user_id: Uuid,
    key: &str,
    body: &[u8],
) -> AppResult<(Result<Purchase, PurchaseError>, &'static str)> {
    // A body naming `quote_id` buys that quote; any other object is a one-step purchase (so a
    // mistake in either form is reported against that form's fields).
    let with_quote = match serde_json::from_slice::<serde_json::Value>(body) {
        Ok(serde_json::Value::Object(m)) => m.contains_key("quote_id"),
        // Not an object: the quote form's parser says what is wrong.
        _ => true,
    };
    let now = state.clock.now();
    if with_quote {
        let req: PurchaseRequest = parse_json(body)?;
        let p = passes::purchase(
            &state.pool,
            &state.feed_cache,
            now,
            user_id,
            key,
            &req.quote_id,
        );
        Ok((p.await, "quote"))
    } else {
        let req: BuyRequest = parse_json(body)?;
        let p = passes::buy(
            &state.pool,
            &state.buys,
            &state.feed_cache,
            now,
            user_id,
            key,
            &req,
        );
        Ok((p.await, "one_step"))
    }
}

/// The purchase's response: its status and body, marked when replayed.
fn render_purchase(p: Purchase) -> Response {
    let status = StatusCode::from_u16(p.status).unwrap_or(StatusCode::CREATED);
    let mut resp = (status, axum::Json(p.body)).into_response();
    if p.replayed {
        resp.headers_mut()
            .insert("idempotent-replayed", HeaderValue::from_static("true"));
    }
    resp
}

#[utoipa::path(get, path = "/api/v1/passes", tag = "passes", responses((status = 200, body = [Pass])), security(("bearer" = [])))]
pub async fn get_passes(
    State(state): State<AppState>,
    Driver(user): Driver,
) -> AppResult<axum::Json<Vec<Pass>>> {
    Ok(axum::Json(passes::list_passes(&state.pool, user.id).await?))
}

#[utoipa::path(post, path = "/api/v1/passes/{id}/cancel", tag = "passes", params(("id" = String, Path)),
    responses((status = 200, body = Pass), (status = 404, body = crate::api::error::Problem), (status = 409, body = crate::api::error::Problem)), security(("bearer" = [])))]
pub async fn post_cancel(
    State(state): State<AppState>,
    Driver(user): Driver,
    ApiPath(id): ApiPath<String>,
) -> AppResult<axum::Json<Pass>> {
    let id = Uuid::parse_str(id.trim()).map_err(|_| AppError::not_found("pass"))?;
    let now = state.clock.now();
    let pass = passes::cancel(&state.pool, &state.feed_cache, now, user.id, id).await?;
    Ok(axum::Json(pass))
}

/// The routes of this concept (each declared once, for the router and the OpenAPI document).
pub fn routes() -> utoipa_axum::router::OpenApiRouter<AppState> {
    use utoipa_axum::routes;
    utoipa_axum::router::OpenApiRouter::new()
        .routes(routes!(post_pass, get_passes))
        .routes(routes!(post_cancel))
}
