//! Low-income verification: an admin verifies (or revokes) that a driver is low-income, after
//! checking the city's eligibility proof; audit-logged. A verified driver's quotes carry the
//! zone policy's `low_income_discount_pct` off the slot's price (the one rule is the SQL
//! function `low_income_discount_cents`, migration 0010, used by the quote statements); the
//! city's part funds the discounts at settlement (see `settlement`). A change applies to quotes
//! made after it: an open quote keeps the price it locked.

use axum::extract::State;
use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use uuid::Uuid;

use crate::api::error::{AppError, AppResult};
use crate::api::extract::{ApiJson, ApiPath};
use crate::domain::auth::{Admin, CurrentUser};
use crate::state::AppState;

#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct LowIncomeRequest {
    /// true: verified low-income; false: the verification is revoked.
    pub verified: bool,
}

#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema, sqlx::FromRow)]
pub struct LowIncomeStatus {
    pub user_id: Uuid,
    pub email: String,
    pub name: String,
    pub low_income: bool,
    pub verified_at: Option<DateTime<Utc>>,
    /// The admin who verified.
    pub verified_by: Option<Uuid>,
}

const STATUS_COLS: &str = "id AS user_id, email, name, low_income_verified_at IS NOT NULL AS low_income, low_income_verified_at AS verified_at, low_income_verified_by AS verified_by";

/// Set a driver's low-income verification, audit-logged in the same transaction. Setting the
/// status it already has changes nothing (and logs nothing).
pub async fn set_low_income(
    state: &AppState,
    actor: &CurrentUser,
    user_id: Uuid,
    verified: bool,
) -> AppResult<LowIncomeStatus> {
    let now = state.clock.now();
    let mut tx = state.pool.begin().await?;
    let row: Option<(String, bool)> = sqlx::query_as(
        "SELECT role, low_income_verified_at IS NOT NULL FROM users WHERE id = $1 FOR UPDATE",
    )
    .bind(user_id)
    .fetch_optional(&mut *tx)
    .await?;
    let Some((role, was)) = row else {
        return Err(AppError::not_found("user"));
    };
    if role != "driver" {
        return Err(AppError::Conflict {
            status: axum::http::StatusCode::CONFLICT,
            kind: "not-a-driver",
            detail: format!("only drivers get the low-income discount (this user is {role})"),
            field: Some("id".into()),
        });
    }
    if was != verified {
        sqlx::query("UPDATE users SET low_income_verified_at = $2, low_income_verified_by = $3 WHERE id = $1")
            .bind(user_id)
            .bind(verified.then_some(now))
            .bind(verified.then_some(actor.id))
            .execute(&mut *tx)
            .await?;
        crate::domain::audit::record(
            &mut tx,
            actor,
            if verified {
                "user.low_income.verify"
            } else {
                "user.low_income.revoke"
            },
            &user_id.to_string(),
            serde_json::json!({"low_income": verified}),
            now,
        )
        .await?;
    }
    let s = sqlx::query_as::<_, LowIncomeStatus>(&format!(
        "SELECT {STATUS_COLS} FROM users WHERE id = $1"
    ))
    .bind(user_id)
    .fetch_one(&mut *tx)
    .await?;
    tx.commit().await?;
    Ok(s)
}

/// The drivers (not the simulated day's synthetic ones), verified low-income first, for the
/// admin page.
pub async fn list_drivers(state: &AppState, limit: i64) -> AppResult<Vec<LowIncomeStatus>> {
    Ok(sqlx::query_as::<_, LowIncomeStatus>(&format!(
        "SELECT {STATUS_COLS} FROM users u WHERE role = 'driver'
           AND NOT EXISTS (SELECT 1 FROM vehicles v WHERE v.user_id = u.id AND v.label = 'synthetic')
         ORDER BY low_income_verified_at IS NULL, email LIMIT $1"
    ))
    .bind(limit)
    .fetch_all(&state.pool)
    .await?)
}

#[utoipa::path(post, path = "/api/v1/admin/users/{id}/low-income", tag = "admin", params(("id" = String, Path)),
    request_body = LowIncomeRequest,
    responses((status = 200, body = LowIncomeStatus), (status = 404, body = crate::api::error::Problem), (status = 409, body = crate::api::error::Problem)),
    security(("bearer" = [])))]
pub async fn post_low_income(
    State(state): State<AppState>,
    Admin(admin): Admin,
    ApiPath(id): ApiPath<String>,
    ApiJson(req): ApiJson<LowIncomeRequest>,
) -> AppResult<axum::Json<LowIncomeStatus>> {
    let id = Uuid::parse_str(id.trim()).map_err(|_| AppError::not_found("user"))?;
    Ok(axum::Json(
        set_low_income(&state, &admin, id, req.verified).await?,
    ))
}

/// The routes of this concept (each declared once, for the router and the OpenAPI document).
pub fn routes() -> utoipa_axum::router::OpenApiRouter<AppState> {
    use utoipa_axum::routes;
    utoipa_axum::router::OpenApiRouter::new().routes(routes!(post_low_income))
}
