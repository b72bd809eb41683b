//! Wallet top-ups and the payment provider's webhook.
//!
//! A top-up is a row of `top_ups`, unique per (driver, `Idempotency-Key`): the same key returns
//! the same top-up, never a second charge. Money moves only in the transaction that marks the
//! top-up `succeeded` (a CHECK ties `succeeded` to its ledger transaction):
//!
//! * `PP_PAYMENTS=test` (the demo's default): the built-in test provider succeeds at once, so the
//!   top-up is created `succeeded` together with its ledger transaction.
//! * `PP_PAYMENTS=webhook` (the default otherwise): the top-up is created `pending` and credits
//!   nothing. The provider reports the outcome with `POST /api/v1/payments/webhook`, signed
//!   `PP-Signature: t=<unix s>,v1=<hex HMAC-SHA256(PP_PAYMENT_WEBHOOK_SECRET, "<t>.<raw body>")>`.
//!   A missing or wrong signature, or a `t` more than [`SIGNATURE_TOLERANCE_S`] old, is a 400 and
//!   changes nothing; an event id seen before answers 200 and changes nothing (`payment_events`
//!   is keyed by it, inserted in the same transaction); an amount other than the top-up's is a
//!   422; `top_up.succeeded` credits the wallet once, in the transaction that marks the top-up.

use chrono::{DateTime, Utc};
use hmac::{Hmac, Mac};
use serde::{Deserialize, Serialize};
use sha2::Sha256;
use sqlx::{PgConnection, PgPool};
use uuid::Uuid;

use crate::domain::ledger::{self, Account, LedgerError, SystemAccount, TxKind};
use crate::domain::{FieldError, TopUpStatus};
use crate::infra::config::PaymentMode;
use crate::infra::db::is_unique_violation;

/// A webhook signed longer ago than this is refused (replay window).
pub const SIGNATURE_TOLERANCE_S: i64 = 300;

/// The refusals of top-ups and of the provider's events.
#[derive(Debug, thiserror::Error)]
pub enum PaymentError {
    #[error(transparent)]
    Invalid(#[from] FieldError),
    /// The driver's `Idempotency-Key` already made a top-up of another amount.
    #[error("this Idempotency-Key was used for a top-up of another amount")]
    KeyReused,
    #[error("top-up not found")]
    UnknownTopUp,
    /// The webhook's `PP-Signature` is missing, stale or wrong (or no secret is configured).
    #[error("{0}")]
    BadSignature(String),
    #[error(transparent)]
    Ledger(#[from] LedgerError),
    #[error(transparent)]
    Db(#[from] sqlx::Error),
}

#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema, sqlx::FromRow)]
pub struct TopUp {
    pub id: Uuid,
    pub status: crate::domain::TopUpStatus,
    pub amount_cents: i64,
    /// The wallet's balance when this answer was made.
    #[sqlx(rename = "balance")]
    pub balance_cents: i64,
    pub created_at: DateTime<Utc>,
    pub resolved_at: Option<DateTime<Utc>>,
}

pub fn check_amount(amount_cents: i64) -> Result<(), FieldError> {
    if !(1..=100_000).contains(&amount_cents) {
        return Err(FieldError::new(
            "amount_cents",
            "a top-up is 1 to 100000 cents",
        ));
    }
    Ok(())
}

/// A top-up with its driver's balance (`WHERE` and `ORDER BY` are the caller's).
const TOP_UP_VIEW: &str =
    "SELECT t.id, t.status, t.amount_cents, t.created_at, t.resolved_at, a.balance
     FROM top_ups t JOIN accounts a ON a.user_id = t.user_id";

async fn load(
    conn: &mut PgConnection,
    user_id: Uuid,
    id: Uuid,
) -> Result<Option<TopUp>, sqlx::Error> {
    sqlx::query_as::<_, TopUp>(&format!("{TOP_UP_VIEW} WHERE t.id = $1 AND t.user_id = $2"))
        .bind(id)
        .bind(user_id)
        .fetch_optional(&mut *conn)
        .await
}

/// One of the driver's top-ups.
pub async fn top_up(pool: &PgPool, user_id: Uuid, id: Uuid) -> Result<TopUp, PaymentError> {
    let mut conn = pool.acquire().await?;
    load(&mut conn, user_id, id)
        .await?
        .ok_or(PaymentError::UnknownTopUp)
}

/// The ledger transaction of a successful top-up: money from outside (payments clearing) into
/// the wallet.
async fn credit(
    conn: &mut PgConnection,
    user_id: Uuid,
    top_up_id: Uuid,
    amount_cents: i64,
    now: DateTime<Utc>,
) -> Result<Uuid, LedgerError> {
    ledger::post(
        conn,
        TxKind::TopUp,
        "wallet top-up",
        Some(&top_up_id.to_string()),
        now,
        &[
            (
                Account::System(SystemAccount::PaymentsClearing),
                -amount_cents,
            ),
            (Account::Wallet(user_id), amount_cents),
        ],
    )
    .await
}

/// A pending top-up succeeds: the wallet is credited and the top-up marked, in the caller's
/// transaction (the CHECK on `top_ups` ties `succeeded` to its ledger transaction).
async fn succeed(
    conn: &mut PgConnection,
    user_id: Uuid,
    top_up_id: Uuid,
    amount_cents: i64,
    now: DateTime<Utc>,
) -> Result<(), PaymentError> {
    let txn = credit(conn, user_id, top_up_id, amount_cents, now).await?;
    sqlx::query("UPDATE top_ups SET status = 'succeeded', ledger_transaction = $2, resolved_at = $3 WHERE id = $1")
        .bind(top_up_id)
        .bind(txn)
        .bind(now)
        .execute(&mut *conn)
        .await?;
    Ok(())
}

/// The answer to a top-up request, and whether it replays an earlier one.
pub struct TopUpOutcome {
    pub top_up: TopUp,
    pub replayed: bool,
}

/// Create a top-up under (driver, key), or return the one the key already made. In test mode it
/// succeeds at once (credited in the same transaction); in webhook mode it waits for the provider.
pub async fn request_top_up(
    pool: &PgPool,
    mode: PaymentMode,
    user_id: Uuid,
    key: &str,
    amount_cents: i64,
    now: DateTime<Utc>,
) -> Result<TopUpOutcome, PaymentError> {
    check_amount(amount_cents)?;
    let mut tx = pool.begin().await?;
    let id = Uuid::new_v4();
    let inserted = sqlx::query(
        "INSERT INTO top_ups (id, user_id, idempotency_key, amount_cents, status, provider, created_at)
         VALUES ($1, $2, $3, $4, 'pending', $5, $6) ON CONFLICT (user_id, idempotency_key) DO NOTHING",
    )
    .bind(id)
    .bind(user_id)
    .bind(key)
    .bind(amount_cents)
    .bind(mode.as_str())
    .bind(now)
    .execute(&mut *tx)
    .await?
    .rows_affected()
        == 1;
    if !inserted {
        let (existing, stored_amount): (Uuid, i64) = sqlx::query_as(
            "SELECT id, amount_cents FROM top_ups WHERE user_id = $1 AND idempotency_key = $2",
        )
        .bind(user_id)
        .bind(key)
        .fetch_one(&mut *tx)
        .await?;
        if stored_amount != amount_cents {
            return Err(PaymentError::KeyReused);
        }
        let top_up = load(&mut tx, user_id, existing)
            .await?
            .ok_or(PaymentError::UnknownTopUp)?;
        return Ok(TopUpOutcome {
            top_up,
            replayed: true,
        });
    }
    if mode == PaymentMode::Test {
        succeed(&mut tx, user_id, id, amount_cents, now).await?;
    }
    let top_up = load(&mut tx, user_id, id)
        .await?
        .ok_or(PaymentError::UnknownTopUp)?;
    tx.commit().await?;
    Ok(TopUpOutcome {
        top_up,
        replayed: false,
    })
}

/// Credit a wallet at once, as the test provider does (the demo seed and tests), under a fresh
/// key. Returns the new balance.
pub async fn test_credit(
    pool: &PgPool,
    user_id: Uuid,
    amount_cents: i64,
    now: DateTime<Utc>,
) -> Result<i64, PaymentError> {
    check_amount(amount_cents)?;
    let id = Uuid::new_v4();
    let mut tx = pool.begin().await?;
    sqlx::query(
        "INSERT INTO top_ups (id, user_id, idempotency_key, amount_cents, status, provider, created_at)
         VALUES ($1, $2, $3, $4, 'pending', 'test', $5)",
    )
    .bind(id)
    .bind(user_id)
    .bind(format!("internal-{id}"))
    .bind(amount_cents)
    .bind(now)
    .execute(&mut *tx)
    .await?;
    succeed(&mut tx, user_id, id, amount_cents, now).await?;
    let balance = ledger::balance(&mut tx, Account::Wallet(user_id)).await?;
    tx.commit().await?;
    Ok(balance)
}

/// The driver's pending top-ups, newest first.
pub async fn pending(pool: &PgPool, user_id: Uuid) -> Result<Vec<TopUp>, PaymentError> {
    Ok(sqlx::query_as::<_, TopUp>(&format!(
        "{TOP_UP_VIEW} WHERE t.user_id = $1 AND t.status = 'pending' ORDER BY t.created_at DESC LIMIT 50"
    ))
    .bind(user_id)
    .fetch_all(pool)
    .await?)
}

// ---------------------------------------------------------------- the provider's webhook

/// An event of the payment provider (the webhook's body).
#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct WebhookEvent {
    /// The provider's event id: 1 to 255 characters, not only spaces.
    #[schema(min_length = 1, max_length = 255, pattern = r"^[ -~]*[!-~][ -~]*$")]
    pub event_id: String,
    /// `top_up.succeeded` or `top_up.failed`.
    #[serde(rename = "type")]
    #[schema(pattern = "^top_up\\.(succeeded|failed)$")]
    pub type_: String,
    #[schema(format = Uuid)]
    pub top_up_id: String,
    pub amount_cents: i64,
}

#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct WebhookReceipt {
    pub event_id: String,
    /// `credited`, `failed`, `duplicate` (event id seen before) or `ignored` (top-up already resolved).
    pub outcome: String,
    pub top_up_status: crate::domain::TopUpStatus,
}
/// `hex(HMAC-SHA256(secret, "<t>.<body>"))`.
pub fn sign(secret: &str, t: i64, body: &[u8]) -> String {
    let mut mac = Hmac::<Sha256>::new_from_slice(secret.as_bytes()).expect("any key length");
    mac.update(t.to_string().as_bytes());
    mac.update(b".");
    mac.update(body);
    crate::infra::hex(&mac.finalize().into_bytes())
}

fn unhex(s: &str) -> Option<Vec<u8>> {
    if !s.len().is_multiple_of(2) {
        return None;
    }
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(s.get(i..i + 2)?, 16).ok())
        .collect()
}

/// Check `PP-Signature: t=<unix s>,v1=<hex>` against the raw body (constant-time comparison).
pub fn verify_signature(
    secret: Option<&str>,
    header: Option<&str>,
    body: &[u8],
    now: DateTime<Utc>,
) -> Result<(), PaymentError> {
    let bad = |d: &str| PaymentError::BadSignature(d.to_string());
    let Some(secret) = secret else {
        return Err(bad(
            "webhooks are not accepted: PP_PAYMENT_WEBHOOK_SECRET is not configured",
        ));
    };
    let header = header.ok_or_else(|| bad("the PP-Signature header is missing"))?;
    let (mut t, mut sigs) = (None, Vec::new());
    for part in header.split(',') {
        match part.trim().split_once('=') {
            Some(("t", v)) => t = v.trim().parse::<i64>().ok(),
            Some(("v1", v)) => sigs.push(v.trim().to_string()),
            _ => {}
        }
    }
    let t = t.ok_or_else(|| bad("PP-Signature has no valid t=<unix seconds>"))?;
    if (now.timestamp() - t).abs() > SIGNATURE_TOLERANCE_S {
        return Err(bad(
            "the signature's timestamp is more than 300 s away from now (replayed or delayed)",
        ));
    }
    for sig in sigs {
        let Some(raw) = unhex(&sig) else { continue };
        let mut mac = Hmac::<Sha256>::new_from_slice(secret.as_bytes()).expect("any key length");
        mac.update(t.to_string().as_bytes());
        mac.update(b".");
        mac.update(body);
        if mac.verify_slice(&raw).is_ok() {
            return Ok(());
        }
    }
    Err(bad("the signature does not match the body"))
}

/// The fields of an event, checked: whether it reports a success, and its top-up's id.
fn check_event(ev: &WebhookEvent) -> Result<(bool, Uuid), FieldError> {
    let succeeded = match ev.type_.as_str() {
        "top_up.succeeded" => true,
        "top_up.failed" => false,
        _ => {
            return Err(FieldError::new(
                "type",
                "type is top_up.succeeded or top_up.failed",
            ))
        }
    };
    if ev.event_id.trim().is_empty()
        || ev.event_id.len() > 255
        || ev.event_id.chars().any(char::is_control)
    {
        return Err(FieldError::new(
            "event_id",
            "event_id has 1 to 255 printable characters",
        ));
    }
    let top_up_id = Uuid::parse_str(ev.top_up_id.trim())
        .map_err(|_| FieldError::new("top_up_id", "expected a UUID"))?;
    Ok((succeeded, top_up_id))
}

fn receipt(ev: &WebhookEvent, outcome: &str, top_up_status: TopUpStatus) -> WebhookReceipt {
    WebhookReceipt {
        event_id: ev.event_id.clone(),
        outcome: outcome.into(),
        top_up_status,
    }
}

/// Apply one verified provider event (see the module docs).
pub async fn apply_event(
    pool: &PgPool,
    ev: &WebhookEvent,
    now: DateTime<Utc>,
) -> Result<WebhookReceipt, PaymentError> {
    let (succeeded, top_up_id) = check_event(ev)?;
    let mut tx = pool.begin().await?;
    let row: Option<(Uuid, i64, TopUpStatus)> = sqlx::query_as(
        "SELECT user_id, amount_cents, status FROM top_ups WHERE id = $1 FOR UPDATE",
    )
    .bind(top_up_id)
    .fetch_optional(&mut *tx)
    .await?;
    let Some((user_id, amount, status)) = row else {
        return Err(FieldError::new("top_up_id", "no such top-up").into());
    };
    // The event id is the key: a replay (even concurrent: the top-up row is locked) changes nothing.
    let seen: Option<String> =
        sqlx::query_scalar("SELECT outcome FROM payment_events WHERE event_id = $1")
            .bind(&ev.event_id)
            .fetch_optional(&mut *tx)
            .await?;
    if seen.is_some() {
        return Ok(receipt(ev, "duplicate", status));
    }
    if ev.amount_cents != amount {
        return Err(FieldError::new(
            "amount_cents",
            format!(
                "the top-up is for {amount} cents, the event says {}",
                ev.amount_cents
            ),
        )
        .into());
    }
    let (outcome, new_status) = match (status, succeeded) {
        (TopUpStatus::Pending, true) => {
            succeed(&mut tx, user_id, top_up_id, amount, now).await?;
            ("credited", TopUpStatus::Succeeded)
        }
        (TopUpStatus::Pending, false) => {
            sqlx::query("UPDATE top_ups SET status = 'failed', resolved_at = $2 WHERE id = $1")
                .bind(top_up_id)
                .bind(now)
                .execute(&mut *tx)
                .await?;
            ("failed", TopUpStatus::Failed)
        }
        // A resolved top-up never changes again (a late or contradictory event is recorded only).
        (s, _) => ("ignored", s),
    };
    if !record_event(&mut tx, ev, top_up_id, outcome, now).await? {
        // The same event id for another top-up, processed concurrently: nothing changes.
        return Ok(receipt(ev, "duplicate", status));
    }
    tx.commit().await?;
    if outcome == "credited" {
        tracing::info!(top_up = %top_up_id, amount, "top-up credited by the provider");
    }
    Ok(receipt(ev, outcome, new_status))
}

/// Record an event under its id, in the caller's transaction; false when the id was taken
/// meanwhile (the caller then changes nothing).
async fn record_event(
    conn: &mut PgConnection,
    ev: &WebhookEvent,
    top_up_id: Uuid,
    outcome: &str,
    now: DateTime<Utc>,
) -> Result<bool, sqlx::Error> {
    let r = sqlx::query("INSERT INTO payment_events (event_id, type, top_up_id, amount_cents, outcome, received_at) VALUES ($1, $2, $3, $4, $5, $6)")
        .bind(&ev.event_id)
        .bind(&ev.type_)
        .bind(top_up_id)
        .bind(ev.amount_cents)
        .bind(outcome)
        .bind(now)
        .execute(&mut *conn)
        .await;
    match r {
        Err(e) if is_unique_violation(&e, Some("payment_events_pkey")) => Ok(false),
        r => r.map(|_| true),
    }
}
#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn signatures_verify_only_with_the_secret_the_body_and_a_fresh_timestamp() {
        let now = Utc::now();
        let t = now.timestamp();
        let body = br#"{"event_id":"e1"}"#;
        let sig = sign("s3cret", t, body);
        let h = format!("t={t},v1={sig}");
        assert!(verify_signature(Some("s3cret"), Some(&h), body, now).is_ok());
        assert!(verify_signature(Some("other"), Some(&h), body, now).is_err());
        assert!(verify_signature(Some("s3cret"), Some(&h), b"{}", now).is_err());
        assert!(verify_signature(Some("s3cret"), None, body, now).is_err());
        assert!(verify_signature(None, Some(&h), body, now).is_err());
        let old = t - SIGNATURE_TOLERANCE_S - 1;
        let h_old = format!("t={old},v1={}", sign("s3cret", old, body));
        assert!(verify_signature(Some("s3cret"), Some(&h_old), body, now).is_err());
        assert!(verify_signature(Some("s3cret"), Some("t=abc,v1=00"), body, now).is_err());
    }
}
