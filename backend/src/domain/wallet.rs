//! Wallets: balance and entries (top-ups are in [`crate::domain::payments`]).

use axum::extract::State;
use chrono::{DateTime, Utc};
use serde::Serialize;
use uuid::Uuid;

use crate::api::error::AppResult;
use crate::domain::auth::Driver;
use crate::state::AppState;

#[derive(Debug, Serialize, utoipa::ToSchema, sqlx::FromRow)]
pub struct WalletEntry {
    pub transaction_id: Uuid,
    pub kind: String,
    pub memo: String,
    pub amount_cents: i64,
    pub at: DateTime<Utc>,
}

#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct WalletView {
    pub balance_cents: i64,
    pub entries: Vec<WalletEntry>,
}

pub async fn wallet_view(state: &AppState, user_id: Uuid) -> AppResult<WalletView> {
    let balance: i64 = sqlx::query_scalar("SELECT balance FROM accounts WHERE user_id = $1")
        .bind(user_id)
        .fetch_one(&state.pool)
        .await?;
    let entries = sqlx::query_as::<_, WalletEntry>(
        "SELECT t.id AS transaction_id, t.kind, t.memo, e.amount_cents, t.created_at AS at FROM ledger_entries e JOIN accounts a ON a.id = e.account_id
         JOIN ledger_transactions t ON t.id = e.transaction_id WHERE a.user_id = $1 ORDER BY e.id DESC LIMIT 500",
    )
    .bind(user_id)
    .fetch_all(&state.pool)
    .await?;
    Ok(WalletView {
        balance_cents: balance,
        entries,
    })
}

#[utoipa::path(get, path = "/api/v1/wallet", tag = "wallet", responses((status = 200, body = WalletView)), security(("bearer" = [])))]
pub async fn get_wallet(
    State(state): State<AppState>,
    Driver(user): Driver,
) -> AppResult<axum::Json<WalletView>> {
    Ok(axum::Json(wallet_view(&state, user.id).await?))
}

/// The routes of this concept (each declared once, for the router and the OpenAPI document).
pub fn routes() -> utoipa_axum::router::OpenApiRouter<AppState> {
    use utoipa_axum::routes;
    utoipa_axum::router::OpenApiRouter::new().routes(routes!(get_wallet))
}
