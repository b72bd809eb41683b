//! The monthly statement's route, JSON or CSV ([`crate::domain::statements`]).

use axum::extract::State;
use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::Deserialize;

use crate::api::auth::Driver;
use crate::api::error::{AppError, AppResult};
use crate::api::extract::{ApiPath, ApiQuery};
use crate::domain::statements::{self, parse_month_path, to_csv, Statement};
use crate::state::AppState;

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct StatementQuery {
    /// `json` (default) or `csv`.
    #[param(pattern = "^(json|csv)$")]
    pub format: Option<String>,
}

#[utoipa::path(get, path = "/api/v1/statements/{month}", tag = "wallet",
    params(("month" = String, Path, description = "a calendar month, YYYY-MM"), StatementQuery),
    responses((status = 200, description = "the caller's statement (format=csv: text/csv)", content((Statement = "application/json"), (String = "text/csv"))), (status = 400, body = crate::api::error::Problem), (status = 422, body = crate::api::error::Problem)),
    security(("bearer" = [])))]
pub async fn get_statement(
    State(state): State<AppState>,
    Driver(user): Driver,
    ApiPath(month): ApiPath<String>,
    ApiQuery(q): ApiQuery<StatementQuery>,
) -> AppResult<Response> {
    let month = parse_month_path(&month)?;
    let format = q.format.as_deref().unwrap_or("json");
    if !matches!(format, "json" | "csv") {
        return Err(AppError::Invalid {
            status: StatusCode::BAD_REQUEST,
            kind: "invalid-query",
            field: Some("format".into()),
            detail: "format is json or csv".into(),
        });
    }
    let s = statements::statement(&state.pool, &state.config.city_tz, user.id, month).await?;
    if format == "json" {
        return Ok(axum::Json(s).into_response());
    }
    let mut resp = to_csv(&s).into_response();
    resp.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("text/csv; charset=utf-8"),
    );
    let name = format!("attachment; filename=\"statement-{month}.csv\"");
    if let Ok(v) = HeaderValue::from_str(&name) {
        resp.headers_mut().insert(header::CONTENT_DISPOSITION, v);
    }
    Ok(resp)
}

/// The routes of this concept (each declared once, for the router and the OpenAPI document).
pub fn routes() -> utoipa_axum::router::OpenApiRouter<AppState> {
    use utoipa_axum::routes;
    utoipa_axum::router::OpenApiRouter::new().routes(routes!(get_statement))
}
