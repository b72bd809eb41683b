//! The service's one error type. Every error leaves as an RFC 9457 problem body
//! `{type, title, status, detail, field?, request_id}` with `application/problem+json`.

use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::Serialize;

tokio::task_local! {
    /// The id of the request being served (set by the request-id middleware).
    pub static REQUEST_ID: String;
}

fn current_request_id() -> String {
    REQUEST_ID.try_with(|id| id.clone()).unwrap_or_default()
}

#[derive(Debug, thiserror::Error)]
pub enum AppError {
    /// 400/413/415/422: the client sent something we cannot accept; `field` names it.
    #[error("{detail}")]
    Invalid {
        status: StatusCode,
        kind: &'static str,
        field: Option<String>,
        detail: String,
    },
    #[error("authentication required")]
    Unauthorized,
    #[error("{0}")]
    Forbidden(String),
    #[error("{0} not found")]
    NotFound(String),
    /// 409 and friends raised by business rules: `kind` is the problem type slug.
    #[error("{detail}")]
    Conflict {
        status: StatusCode,
        kind: &'static str,
        detail: String,
        field: Option<String>,
    },
    /// 409: a one-step purchase's current price is above the buyer's maximum; the problem body
    /// carries the current `price_cents` so the client can decide.
    #[error("the price is now {price_cents} cents, above max_price_cents {max_price_cents}")]
    PriceAboveMax {
        price_cents: i64,
        max_price_cents: i64,
    },
    /// 404/409/422 refusing some zones of a route (`route_passes`): like `Conflict`, with
    /// `"field": "zones"` and the zones named in the body's `zones`.
    #[error("{detail}")]
    Zones {
        status: StatusCode,
        kind: &'static str,
        detail: String,
        zones: Vec<String>,
    },
    #[error("too many requests")]
    RateLimited { retry_after_s: u64 },
    #[error("the database is unavailable")]
    Unavailable,
    /// 503: a bounded resource (password hashing) is saturated; retry after the given seconds.
    #[error("the service is busy; retry in {retry_after_s} s")]
    Busy { retry_after_s: u64 },
    #[error(transparent)]
    Internal(#[from] anyhow::Error),
}

pub type AppResult<T> = Result<T, AppError>;

impl AppError {
    /// The error of a computation several callers waited for (a cache's single flight): the
    /// last holder gets it whole; the others an error of the same kind where it matters to the
    /// client (the database down, the service busy), else an internal error with its message.
    pub fn shared(self: std::sync::Arc<Self>) -> AppError {
        match std::sync::Arc::try_unwrap(self) {
            Ok(e) => e,
            Err(e) => match &*e {
                AppError::Unavailable => AppError::Unavailable,
                AppError::Busy { retry_after_s } => AppError::Busy {
                    retry_after_s: *retry_after_s,
                },
                other => AppError::Internal(anyhow::anyhow!("{other}")),
            },
        }
    }

    pub fn invalid(field: impl Into<String>, detail: impl Into<String>) -> Self {
        AppError::Invalid {
            status: StatusCode::UNPROCESSABLE_ENTITY,
            kind: "invalid-field",
            field: Some(field.into()),
            detail: detail.into(),
        }
    }
    pub fn bad_request(field: Option<String>, detail: impl Into<String>) -> Self {
        AppError::Invalid {
            status: StatusCode::BAD_REQUEST,
            kind: "bad-request",
            field,
            detail: detail.into(),
        }
    }
    pub fn conflict(kind: &'static str, detail: impl Into<String>) -> Self {
        AppError::Conflict {
            status: StatusCode::CONFLICT,
            kind,
            detail: detail.into(),
            field: None,
        }
    }
    pub fn with_status(status: StatusCode, kind: &'static str, detail: impl Into<String>) -> Self {
        AppError::Conflict {
            status,
            kind,
            detail: detail.into(),
            field: None,
        }
    }
    pub fn forbidden(detail: impl Into<String>) -> Self {
        AppError::Forbidden(detail.into())
    }
    pub fn not_found(what: impl Into<String>) -> Self {
        AppError::NotFound(what.into())
    }

    pub fn status(&self) -> StatusCode {
        match self {
            AppError::Invalid { status, .. }
            | AppError::Conflict { status, .. }
            | AppError::Zones { status, .. } => *status,
            AppError::PriceAboveMax { .. } => StatusCode::CONFLICT,
            AppError::Unauthorized => StatusCode::UNAUTHORIZED,
            AppError::Forbidden(_) => StatusCode::FORBIDDEN,
            AppError::NotFound(_) => StatusCode::NOT_FOUND,
            AppError::RateLimited { .. } => StatusCode::TOO_MANY_REQUESTS,
            AppError::Unavailable | AppError::Busy { .. } => StatusCode::SERVICE_UNAVAILABLE,
            AppError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    fn kind(&self) -> &'static str {
        match self {
            AppError::Invalid { kind, .. }
            | AppError::Conflict { kind, .. }
            | AppError::Zones { kind, .. } => kind,
            AppError::PriceAboveMax { .. } => "price-above-max",
            AppError::Unauthorized => "unauthorized",
            AppError::Forbidden(_) => "forbidden",
            AppError::NotFound(_) => "not-found",
            AppError::RateLimited { .. } => "rate-limited",
            AppError::Unavailable => "unavailable",
            AppError::Busy { .. } => "busy",
            AppError::Internal(_) => "internal",
        }
    }

    fn field(&self) -> Option<&str> {
        match self {
            AppError::Invalid { field, .. } | AppError::Conflict { field, .. } => field.as_deref(),
            AppError::PriceAboveMax { .. } => Some("max_price_cents"),
            AppError::Zones { .. } => Some("zones"),
            _ => None,
        }
    }
}

/// The problem body. Public so that tests and the OpenAPI document share it.
#[derive(Debug, Serialize, serde::Deserialize, utoipa::ToSchema)]
pub struct Problem {
    #[serde(rename = "type")]
    pub type_: String,
    pub title: String,
    pub status: u16,
    pub detail: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub field: Option<String>,
    /// The current price, when a one-step purchase was refused for its `max_price_cents`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub price_cents: Option<i64>,
    /// The zones of a route that refused it (a route quote or purchase, see `route_passes`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub zones: Option<Vec<String>>,
    pub request_id: String,
}

impl From<sqlx::Error> for AppError {
    fn from(e: sqlx::Error) -> Self {
        match &e {
            sqlx::Error::PoolTimedOut
            | sqlx::Error::PoolClosed
            | sqlx::Error::Io(_)
            | sqlx::Error::Tls(_) => AppError::Unavailable,
            sqlx::Error::Database(db) => {
                // Connection-level failures (admin shutdown, cannot connect now) mean the database is away.
                match db.code().as_deref() {
                    Some("57P01") | Some("57P02") | Some("57P03") | Some("08000")
                    | Some("08003") | Some("08006") => AppError::Unavailable,
                    Some("40001") | Some("40P01") => AppError::with_status(
                        StatusCode::CONFLICT,
                        "retry",
                        "a concurrent update interfered; retry the request",
                    ),
                    _ => AppError::Internal(e.into()),
                }
            }
            _ => AppError::Internal(e.into()),
        }
    }
}

impl IntoResponse for AppError {
    fn into_response(self) -> Response {
        let status = self.status();
        let request_id = current_request_id();
        let detail = match &self {
            AppError::Internal(e) => {
                tracing::error!(request_id = %request_id, error = ?e, "internal error");
                "an internal error occurred; quote the request id when reporting it".to_string()
            }
            AppError::Unavailable => {
                tracing::warn!(request_id = %request_id, "database unavailable");
                "the database is unavailable; retry shortly".to_string()
            }
            other => other.to_string(),
        };
        let body = Problem {
            type_: format!("https://prioritypass.example/problems/{}", self.kind()),
            title: status.canonical_reason().unwrap_or("error").to_string(),
            status: status.as_u16(),
            detail,
            field: self.field().map(str::to_string),
            price_cents: match &self {
                AppError::PriceAboveMax { price_cents, .. } => Some(*price_cents),
                _ => None,
            },
            zones: match &self {
                AppError::Zones { zones, .. } => Some(zones.clone()),
                _ => None,
            },
            request_id,
        };
        let mut resp = (status, axum::Json(body)).into_response();
        resp.headers_mut().insert(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/problem+json"),
        );
        if let AppError::RateLimited { retry_after_s } | AppError::Busy { retry_after_s } = self {
            resp.headers_mut()
                .insert(header::RETRY_AFTER, HeaderValue::from(retry_after_s));
        } else if status == StatusCode::SERVICE_UNAVAILABLE {
            resp.headers_mut()
                .insert(header::RETRY_AFTER, HeaderValue::from_static("1"));
        }
        resp
    }
}
