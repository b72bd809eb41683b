//! `GET /metrics`: the Prometheus scrape endpoint of the service and of every `backend worker`.
//!
//! Not public: it answers only with `Authorization: Bearer <PP_METRICS_TOKEN>` (401 otherwise)
//! and is absent (404) when no token is configured. The gauges read from the database at each
//! scrape are [`crate::domain::monitoring`]'s.

use axum::extract::State;
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use sha2::{Digest, Sha256};

use crate::api::error::AppError;
use crate::domain::monitoring::record_gauges;
use crate::state::AppState;

/// Compare the presented token with the configured one through their digests (the comparison's
/// time says nothing about the token).
fn authorized(headers: &HeaderMap, token: &str) -> bool {
    let presented = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "))
        .unwrap_or("");
    Sha256::digest(presented.as_bytes()) == Sha256::digest(token.as_bytes())
}

/// The scrape endpoint.
pub async fn get_metrics(State(state): State<AppState>, headers: HeaderMap) -> Response {
    let Some(token) = state.config.metrics_token.as_deref() else {
        return AppError::not_found("route").into_response();
    };
    if !authorized(&headers, token) {
        let mut r = AppError::Unauthorized.into_response();
        r.headers_mut().insert(
            header::WWW_AUTHENTICATE,
            axum::http::HeaderValue::from_static("Bearer realm=\"metrics\""),
        );
        return r;
    }
    if let Err(e) = record_gauges(&state.pool, state.clock.now()).await {
        return AppError::from(e).into_response();
    }
    (
        StatusCode::OK,
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        crate::infra::telemetry::render(),
    )
        .into_response()
}

/// The router of a process that serves only its metrics (a `backend worker`).
pub fn router(state: AppState) -> axum::Router {
    axum::Router::new()
        .route("/metrics", axum::routing::get(get_metrics))
        .with_state(state)
}
