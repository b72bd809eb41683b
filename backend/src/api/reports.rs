//! The payout report's route (finance, JSON or CSV) and the drivers' rebates
//! ([`crate::domain::reports`]).

use axum::extract::State;
use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use chrono::{DateTime, Utc};
use serde::Deserialize;

use crate::api::auth::{Driver, FinanceOrAdmin};
use crate::api::error::{AppError, AppResult};
use crate::api::extract::ApiQuery;
use crate::domain::reports::{self, to_csv, PayoutReport, RebateLine};
use crate::domain::{parse_date, parse_instant, ZoneCode};
use crate::infra::city_clock::CityTz;
use crate::state::AppState;

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct PayoutQuery {
    /// Start (inclusive): a local date `YYYY-MM-DD` of the city (its first instant) or an
    /// RFC 3339 instant.
    #[param(
        pattern = r"^20[2-9][0-9]-(0[1-9]|1[0-2])-(0[1-9]|1[0-9]|2[0-8])(T([01][0-9]|2[0-3]):[0-5][0-9]:[0-5][0-9](\.[0-9]{1,9})?(Z|[+-](0[0-9]|1[0-4]):[0-5][0-9]))?$"
    )]
    pub from: String,
    /// End (exclusive): a local date or an instant, after `from` and at most 400 days later.
    #[param(
        pattern = r"^20[2-9][0-9]-(0[1-9]|1[0-2])-(0[1-9]|1[0-9]|2[0-8])(T([01][0-9]|2[0-3]):[0-5][0-9]:[0-5][0-9](\.[0-9]{1,9})?(Z|[+-](0[0-9]|1[0-4]):[0-5][0-9]))?$"
    )]
    pub to: String,
    #[param(pattern = r"^[A-Za-z0-9][A-Za-z0-9-]{0,15}$")]
    pub zone: Option<String>,
    /// `json` (default) or `csv`.
    #[param(pattern = "^(json|csv)$")]
    pub format: Option<String>,
}

fn bound(tz: &CityTz, field: &str, raw: &str) -> AppResult<DateTime<Utc>> {
    if let Ok(d) = parse_date(raw) {
        return Ok(tz.day_start(d));
    }
    parse_instant(raw).map_err(|_| AppError::Invalid {
        status: StatusCode::BAD_REQUEST,
        kind: "invalid-query",
        field: Some(field.into()),
        detail: "expected a date YYYY-MM-DD or an RFC 3339 instant".into(),
    })
}

#[utoipa::path(get, path = "/api/v1/admin/reports/payouts", tag = "settlement", params(PayoutQuery),
    responses((status = 200, description = "the report (format=csv: text/csv)", content((PayoutReport = "application/json"), (String = "text/csv"))),
              (status = 400, body = crate::api::error::Problem, description = "a parameter is malformed, `to` is not after `from`, or the span is over 400 days")), security(("bearer" = [])))]
pub async fn get_payouts(
    State(state): State<AppState>,
    FinanceOrAdmin(_): FinanceOrAdmin,
    ApiQuery(q): ApiQuery<PayoutQuery>,
) -> AppResult<Response> {
    let tz = state.config.city_tz;
    let from = bound(&tz, "from", &q.from)?;
    let to = bound(&tz, "to", &q.to)?;
    if to <= from {
        return Err(AppError::Invalid {
            status: StatusCode::BAD_REQUEST,
            kind: "invalid-query",
            field: Some("to".into()),
            detail: "to must be after from".into(),
        });
    }
    if to - from > chrono::Duration::days(400) {
        return Err(AppError::Invalid {
            status: StatusCode::BAD_REQUEST,
            kind: "invalid-query",
            field: Some("to".into()),
            detail: "a report spans at most 400 days".into(),
        });
    }
    let zone = match &q.zone {
        Some(z) => Some(ZoneCode::parse(z).map_err(|e| AppError::Invalid {
            status: StatusCode::BAD_REQUEST,
            kind: "invalid-query",
            field: Some("zone".into()),
            detail: e,
        })?),
        None => None,
    };
    let report =
        reports::payout_report(&state.pool, from, to, zone.as_ref().map(|z| z.as_str())).await?;
    match q.format.as_deref().unwrap_or("json") {
        "json" => Ok(axum::Json(report).into_response()),
        "csv" => {
            let mut resp = to_csv(&report, &tz).into_response();
            resp.headers_mut().insert(
                header::CONTENT_TYPE,
                HeaderValue::from_static("text/csv; charset=utf-8"),
            );
            let name = format!(
                "attachment; filename=\"payouts-{}-{}.csv\"",
                tz.date_of(from).format("%Y%m%d"),
                tz.date_of(to).format("%Y%m%d")
            );
            resp.headers_mut().insert(
                header::CONTENT_DISPOSITION,
                HeaderValue::from_str(&name).unwrap(),
            );
            Ok(resp)
        }
        _ => Err(AppError::Invalid {
            status: StatusCode::BAD_REQUEST,
            kind: "invalid-query",
            field: Some("format".into()),
            detail: "format is json or csv".into(),
        }),
    }
}

#[utoipa::path(get, path = "/api/v1/rebates", tag = "wallet", responses((status = 200, body = [RebateLine])), security(("bearer" = [])))]
pub async fn get_rebates(
    State(state): State<AppState>,
    Driver(user): Driver,
) -> AppResult<axum::Json<Vec<RebateLine>>> {
    Ok(axum::Json(reports::rebates_of(&state.pool, user.id).await?))
}

/// The routes of this concept (each declared once, for the router and the OpenAPI document).
pub fn routes() -> utoipa_axum::router::OpenApiRouter<AppState> {
    use utoipa_axum::routes;
    utoipa_axum::router::OpenApiRouter::new()
        .routes(routes!(get_payouts))
        .routes(routes!(get_rebates))
}
