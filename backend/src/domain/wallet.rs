//! Wallets: balance and entries (top-ups are in [`crate::domain::payments`]).

use chrono::{DateTime, Utc};
use serde::Serialize;
use sqlx::PgPool;
use uuid::Uuid;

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

/// A driver's balance and latest 500 entries (its only failure is the database's).
pub async fn wallet_view(pool: &PgPool, user_id: Uuid) -> Result<WalletView, sqlx::Error> {
    let balance: i64 = sqlx::query_scalar("SELECT balance FROM accounts WHERE user_id = $1")
        .bind(user_id)
        .fetch_one(pool)
        .await?;
    let entries = sqlx::query_as::<_, WalletEntry>(
        "SELECT t.id AS transaction_id, t.kind, t.memo, e.amount_cents, t.created_at AS at FROM ledger_entries e JOIN accounts a ON a.id = e.account_id
         JOIN ledger_transactions t ON t.id = e.transaction_id WHERE a.user_id = $1 ORDER BY e.id DESC LIMIT 500",
    )
    .bind(user_id)
    .fetch_all(pool)
    .await?;
    Ok(WalletView {
        balance_cents: balance,
        entries,
    })
}
