//! Wallets: balance, entries, and top-ups through a [`PaymentProvider`].

use axum::extract::State;
use axum::http::StatusCode;
use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use sqlx::Row;
use uuid::Uuid;

use crate::auth::Driver;
use crate::error::{AppError, AppResult};
use crate::extract::ApiJson;
use crate::ledger::{self, Account, SystemAccount, TxKind};
use crate::startup::AppState;

/// A payment provider charges the driver's card (or similar) for a top-up.
pub trait PaymentProvider: Send + Sync {
    /// Charge `amount_cents`; Ok(provider reference) or a refusal reason.
    fn charge(&self, user_id: Uuid, amount_cents: i64) -> Result<String, String>;
}

/// The shipped provider: a local test provider that succeeds at once for 1..=100000 cents.
pub struct LocalTestProvider;

impl PaymentProvider for LocalTestProvider {
    fn charge(&self, _user_id: Uuid, amount_cents: i64) -> Result<String, String> {
        if !(1..=100_000).contains(&amount_cents) {
            return Err("the test provider accepts 1 to 100000 cents".into());
        }
        Ok(format!("test-{}", Uuid::new_v4()))
    }
}

#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct TopUpRequest {
    pub amount_cents: i64,
}

#[derive(Debug, Serialize, utoipa::ToSchema)]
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
    let rows = sqlx::query(
        "SELECT t.id, t.kind, t.memo, e.amount_cents, t.created_at FROM ledger_entries e JOIN accounts a ON a.id = e.account_id
         JOIN ledger_transactions t ON t.id = e.transaction_id WHERE a.user_id = $1 ORDER BY e.id DESC LIMIT 500",
    )
    .bind(user_id)
    .fetch_all(&state.pool)
    .await?;
    let entries = rows
        .into_iter()
        .map(|r| WalletEntry {
            transaction_id: r.get("id"),
            kind: r.get("kind"),
            memo: r.get("memo"),
            amount_cents: r.get("amount_cents"),
            at: r.get("created_at"),
        })
        .collect();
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

/// Top up a wallet (shared by the API, the pages and the demo seed).
pub async fn top_up(state: &AppState, user_id: Uuid, amount_cents: i64) -> AppResult<i64> {
    if !(1..=100_000).contains(&amount_cents) {
        return Err(AppError::invalid(
            "amount_cents",
            "a top-up is 1 to 100000 cents",
        ));
    }
    let reference = state
        .payments
        .charge(user_id, amount_cents)
        .map_err(|e| AppError::with_status(StatusCode::PAYMENT_REQUIRED, "payment-refused", e))?;
    let now = state.clock.now();
    let mut tx = state.pool.begin().await?;
    ledger::post(
        &mut tx,
        TxKind::TopUp,
        "wallet top-up",
        Some(&reference),
        now,
        &[
            (
                Account::System(SystemAccount::PaymentsClearing),
                -amount_cents,
            ),
            (Account::Wallet(user_id), amount_cents),
        ],
    )
    .await?;
    let balance = ledger::balance(&mut tx, Account::Wallet(user_id)).await?;
    tx.commit().await?;
    Ok(balance)
}

#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct TopUpResponse {
    pub balance_cents: i64,
    pub amount_cents: i64,
}

#[utoipa::path(post, path = "/api/v1/wallet/top-ups", request_body = TopUpRequest, tag = "wallet",
    responses((status = 201, body = TopUpResponse), (status = 422, body = crate::error::Problem)), security(("bearer" = [])))]
pub async fn post_top_up(
    State(state): State<AppState>,
    Driver(user): Driver,
    ApiJson(req): ApiJson<TopUpRequest>,
) -> AppResult<(StatusCode, axum::Json<TopUpResponse>)> {
    let balance = top_up(&state, user.id, req.amount_cents).await?;
    Ok((
        StatusCode::CREATED,
        axum::Json(TopUpResponse {
            balance_cents: balance,
            amount_cents: req.amount_cents,
        }),
    ))
}
