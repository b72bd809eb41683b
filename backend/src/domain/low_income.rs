//! Low-income verification: an admin verifies (or revokes) that a driver is low-income, after
//! checking the city's eligibility proof; audit-logged. A verified driver's quotes carry the
//! zone policy's `low_income_discount_pct` off the slot's price (the one rule is the SQL
//! function `low_income_discount_cents`, migration 0010, used by the quote statements); the
//! city's part funds the discounts at settlement (see `settlement`). A change applies to quotes
//! made after it: an open quote keeps the price it locked.

use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use sqlx::PgPool;
use uuid::Uuid;

use crate::domain::auth::CurrentUser;

/// The refusals of a low-income verification.
#[derive(Debug, thiserror::Error)]
pub enum LowIncomeError {
    #[error("user not found")]
    UnknownUser,
    /// Only drivers get the discount; the user has this role.
    #[error("only drivers get the low-income discount (this user is {0})")]
    NotADriver(String),
    #[error(transparent)]
    Db(#[from] sqlx::Error),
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
    pool: &PgPool,
    actor: &CurrentUser,
    user_id: Uuid,
    verified: bool,
    now: DateTime<Utc>,
) -> Result<LowIncomeStatus, LowIncomeError> {
    let mut tx = pool.begin().await?;
    let row: Option<(String, bool)> = sqlx::query_as(
        "SELECT role, low_income_verified_at IS NOT NULL FROM users WHERE id = $1 FOR UPDATE",
    )
    .bind(user_id)
    .fetch_optional(&mut *tx)
    .await?;
    let Some((role, was)) = row else {
        return Err(LowIncomeError::UnknownUser);
    };
    if role != "driver" {
        return Err(LowIncomeError::NotADriver(role));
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
pub async fn list_drivers(
    pool: &PgPool,
    limit: i64,
) -> Result<Vec<LowIncomeStatus>, LowIncomeError> {
    Ok(sqlx::query_as::<_, LowIncomeStatus>(&format!(
        "SELECT {STATUS_COLS} FROM users u WHERE role = 'driver'
           AND NOT EXISTS (SELECT 1 FROM vehicles v WHERE v.user_id = u.id AND v.label = 'synthetic')
         ORDER BY low_income_verified_at IS NULL, email LIMIT $1"
    ))
    .bind(limit)
    .fetch_all(pool)
    .await?)
}
