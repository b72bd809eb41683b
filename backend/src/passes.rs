//! Passes: purchase from a quote (idempotent, never oversold), listing, and cancellation with refund.
//!
//! A purchase runs in one database transaction:
//! 1. an advisory lock on (user, Idempotency-Key) serializes replays of one key; a stored
//!    response for the key is replayed (same body) or refused with 422 (another body);
//! 2. the quote row is locked; it must be open and unexpired (410 otherwise);
//! 3. the wallet is debited in the ledger (402 when the balance does not cover it: the wallet
//!    balance CHECK fails and the whole transaction rolls back);
//! 4. the slot's held unit becomes a sold unit (`sold + held <= capacity` is a CHECK);
//! 5. the pass is inserted (a unique index forbids two active passes of one plate per zone-hour)
//!    and the response is stored under the key.
//!
//! Only successful responses are stored: a refused purchase changes nothing, so a retry with the
//! same key after, say, a top-up runs again.

use axum::extract::State;
use axum::http::{HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use sqlx::Row;
use uuid::Uuid;

use crate::auth::Driver;
use crate::error::{is_unique_violation, AppError, AppResult};
use crate::extract::{parse_json, ApiPath};
use crate::ledger::{self, Account, SystemAccount, TxKind};
use crate::startup::AppState;
use crate::vehicles::parse_uuid;

#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PurchaseRequest {
    pub quote_id: String,
}

#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema)]
pub struct Pass {
    pub id: Uuid,
    pub vehicle_id: Uuid,
    pub plate: String,
    pub zone: String,
    pub start: DateTime<Utc>,
    pub end: DateTime<Utc>,
    pub price_cents: i64,
    pub status: String,
    pub created_at: DateTime<Utc>,
    pub cancelled_at: Option<DateTime<Utc>>,
}

fn pass_from_row(r: &sqlx::postgres::PgRow) -> Pass {
    Pass {
        id: r.get("id"),
        vehicle_id: r.get("vehicle_id"),
        plate: r.get("plate"),
        zone: r.get("zone"),
        start: r.get("start_at"),
        end: r.get("end_at"),
        price_cents: r.get("price_cents"),
        status: r.get("status"),
        created_at: r.get("created_at"),
        cancelled_at: r.get("cancelled_at"),
    }
}

const PASS_COLS: &str =
    "id, vehicle_id, plate, zone, start_at, end_at, price_cents, status, created_at, cancelled_at";

/// The outcome of a purchase: the pass, and whether it was a replay of an earlier response.
pub struct Purchase {
    pub status: StatusCode,
    pub body: serde_json::Value,
    pub replayed: bool,
}

fn advisory_key(user_id: Uuid, key: &str) -> i64 {
    let mut h = Sha256::new();
    h.update(user_id.as_bytes());
    h.update(key.as_bytes());
    let d = h.finalize();
    i64::from_be_bytes(d[..8].try_into().unwrap())
}

pub fn check_idempotency_key(key: Option<&str>) -> AppResult<String> {
    let Some(k) = key else {
        return Err(AppError::bad_request(
            Some("Idempotency-Key".into()),
            "the Idempotency-Key header is required for purchases",
        ));
    };
    let k = k.trim();
    if k.is_empty() || k.len() > 255 || !k.chars().all(|c| c.is_ascii_graphic()) {
        return Err(AppError::bad_request(
            Some("Idempotency-Key".into()),
            "the Idempotency-Key is 1 to 255 printable ASCII characters",
        ));
    }
    Ok(k.to_string())
}

/// Buy the pass of a quote (shared by the API, the pages and the simulated day).
pub async fn purchase(
    state: &AppState,
    user_id: Uuid,
    key: &str,
    quote_id: &str,
) -> AppResult<Purchase> {
    let quote_uuid = parse_uuid("quote_id", quote_id)?;
    let request_hash = Sha256::digest(quote_uuid.as_bytes()).to_vec();
    let now = state.clock.now();
    let mut tx = state.pool.begin().await?;
    sqlx::query("SELECT pg_advisory_xact_lock($1)")
        .bind(advisory_key(user_id, key))
        .execute(&mut *tx)
        .await?;
    if let Some(r) = sqlx::query("SELECT request_hash, status_code, response_body FROM idempotency_keys WHERE user_id = $1 AND key = $2").bind(user_id).bind(key).fetch_optional(&mut *tx).await? {
        let stored: Vec<u8> = r.get("request_hash");
        if stored != request_hash {
            return Err(AppError::Conflict { status: StatusCode::UNPROCESSABLE_ENTITY, kind: "idempotency-key-reused", detail: "this Idempotency-Key was used with another request body".into(), field: Some("Idempotency-Key".into()) });
        }
        let code: i16 = r.get("status_code");
        return Ok(Purchase { status: StatusCode::from_u16(code as u16).unwrap_or(StatusCode::CREATED), body: r.get("response_body"), replayed: true });
    }
    let q = sqlx::query("SELECT q.vehicle_id, q.zone, q.start_at, q.price_cents, q.status, q.expires_at, v.plate FROM quotes q JOIN vehicles v ON v.id = q.vehicle_id WHERE q.id = $1 AND q.user_id = $2 FOR UPDATE OF q")
        .bind(quote_uuid)
        .bind(user_id)
        .fetch_optional(&mut *tx)
        .await?;
    let Some(q) = q else {
        return Err(AppError::Conflict {
            status: StatusCode::NOT_FOUND,
            kind: "not-found",
            detail: "no such quote".into(),
            field: Some("quote_id".into()),
        });
    };
    let status: String = q.get("status");
    let expires_at: DateTime<Utc> = q.get("expires_at");
    match status.as_str() {
        "used" => {
            return Err(AppError::conflict(
                "quote-used",
                "this quote was already used for a purchase",
            ))
        }
        "expired" => {
            return Err(AppError::with_status(
                StatusCode::GONE,
                "quote-expired",
                "this quote has expired; ask for a new one",
            ))
        }
        _ if expires_at <= now => {
            return Err(AppError::with_status(
                StatusCode::GONE,
                "quote-expired",
                "this quote has expired; ask for a new one",
            ))
        }
        _ => {}
    }
    let zone: String = q.get("zone");
    let start: DateTime<Utc> = q.get("start_at");
    let price: i64 = q.get("price_cents");
    let plate: String = q.get("plate");
    let vehicle_id: Uuid = q.get("vehicle_id");
    let end: DateTime<Utc> = start + chrono::Duration::hours(1);
    sqlx::query("UPDATE quotes SET status = 'used' WHERE id = $1")
        .bind(quote_uuid)
        .execute(&mut *tx)
        .await?;
    let pass_id = Uuid::new_v4();
    let memo = format!(
        "pass {zone} {} plate {plate}",
        start.format("%Y-%m-%d %H:00")
    );
    let txn = if price > 0 {
        Some(
            ledger::post(
                &mut tx,
                TxKind::Purchase,
                &memo,
                Some(&pass_id.to_string()),
                now,
                &[
                    (Account::Wallet(user_id), -price),
                    (Account::System(SystemAccount::CityRevenue), price),
                ],
            )
            .await?,
        )
    } else {
        None
    };
    let txn = match txn {
        Some(t) => t,
        None => {
            // A free pass still records a (zero-sum) ledger transaction header for traceability.
            let id = Uuid::new_v4();
            sqlx::query("INSERT INTO ledger_transactions (id, kind, memo, reference, created_at) VALUES ($1, 'purchase', $2, $3, $4)").bind(id).bind(&memo).bind(pass_id.to_string()).bind(now).execute(&mut *tx).await?;
            id
        }
    };
    let r = sqlx::query(&format!(
        "INSERT INTO passes (id, user_id, vehicle_id, plate, zone, start_at, end_at, price_cents, status, quote_id, purchase_transaction, created_at)
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8, 'active', $9, $10, $11) RETURNING {PASS_COLS}"
    ))
    .bind(pass_id)
    .bind(user_id)
    .bind(vehicle_id)
    .bind(&plate)
    .bind(&zone)
    .bind(start)
    .bind(end)
    .bind(price)
    .bind(quote_uuid)
    .bind(txn)
    .bind(now)
    .fetch_one(&mut *tx)
    .await;
    let row = match r {
        Err(e) if is_unique_violation(&e, Some("passes_one_active_per_plate_uq")) => {
            return Err(AppError::conflict(
                "already-entitled",
                format!("plate {plate} already holds a pass for this zone and hour"),
            ))
        }
        r => r?,
    };
    // The held unit becomes a sold unit. Done last, so that the slot row stays locked only briefly.
    let moved = sqlx::query("UPDATE slots SET sold = sold + 1, held = held - 1 WHERE zone = $1 AND start_at = $2 AND status = 'published' AND end_at > $3")
        .bind(&zone)
        .bind(start)
        .bind(now)
        .execute(&mut *tx)
        .await?;
    if moved.rows_affected() != 1 {
        return Err(AppError::conflict(
            "not-on-sale",
            "this slot is no longer on sale",
        ));
    }
    let pass = pass_from_row(&row);
    let body = serde_json::to_value(&pass).map_err(anyhow::Error::from)?;
    sqlx::query("INSERT INTO idempotency_keys (user_id, key, request_hash, status_code, response_body, created_at) VALUES ($1, $2, $3, 201, $4, $5)")
        .bind(user_id)
        .bind(key)
        .bind(&request_hash)
        .bind(&body)
        .bind(now)
        .execute(&mut *tx)
        .await?;
    tx.commit().await?;
    crate::forecasts::after_sales_change(state, &zone, start).await;
    Ok(Purchase {
        status: StatusCode::CREATED,
        body,
        replayed: false,
    })
}

#[utoipa::path(post, path = "/api/v1/passes", request_body = PurchaseRequest, tag = "passes",
    params(("Idempotency-Key" = String, Header, description = "required; replays return the first response")),
    responses((status = 201, body = Pass), (status = 400, body = crate::error::Problem), (status = 402, body = crate::error::Problem),
              (status = 409, body = crate::error::Problem), (status = 410, body = crate::error::Problem), (status = 422, body = crate::error::Problem)),
    security(("bearer" = [])))]
pub async fn post_pass(
    State(state): State<AppState>,
    Driver(user): Driver,
    headers: HeaderMap,
    body: Result<axum::body::Bytes, axum::extract::rejection::BytesRejection>,
) -> AppResult<Response> {
    // An oversize body is a 413 problem like on every other JSON route (not axum's plain-text rejection).
    let body = body.map_err(|e| AppError::Invalid {
        status: e.status(),
        kind: "payload-too-large",
        field: Some("body".into()),
        detail: format!("the body exceeds {} bytes", crate::extract::MAX_BODY_BYTES),
    })?;
    let key = check_idempotency_key(
        headers
            .get("idempotency-key")
            .map(|v| v.to_str().unwrap_or("\u{0}")),
    )?;
    let ct = headers
        .get(axum::http::header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    if !ct.to_ascii_lowercase().starts_with("application/json") {
        return Err(AppError::Invalid {
            status: StatusCode::UNSUPPORTED_MEDIA_TYPE,
            kind: "unsupported-media-type",
            field: Some("content-type".into()),
            detail: "expected Content-Type: application/json".into(),
        });
    }
    let req: PurchaseRequest = parse_json(&body)?;
    let p = purchase(&state, user.id, &key, &req.quote_id).await?;
    let mut resp = (p.status, axum::Json(p.body)).into_response();
    if p.replayed {
        resp.headers_mut()
            .insert("idempotent-replayed", HeaderValue::from_static("true"));
    }
    Ok(resp)
}

pub async fn list_passes(state: &AppState, user_id: Uuid) -> AppResult<Vec<Pass>> {
    let rows = sqlx::query(&format!("SELECT {PASS_COLS} FROM passes WHERE user_id = $1 ORDER BY start_at DESC, created_at DESC LIMIT 500")).bind(user_id).fetch_all(&state.pool).await?;
    Ok(rows.iter().map(pass_from_row).collect())
}

pub async fn get_pass(state: &AppState, user_id: Uuid, id: Uuid) -> AppResult<Pass> {
    let row = sqlx::query(&format!(
        "SELECT {PASS_COLS} FROM passes WHERE id = $1 AND user_id = $2"
    ))
    .bind(id)
    .bind(user_id)
    .fetch_optional(&state.pool)
    .await?;
    row.as_ref()
        .map(pass_from_row)
        .ok_or_else(|| AppError::not_found("pass"))
}

#[utoipa::path(get, path = "/api/v1/passes", tag = "passes", responses((status = 200, body = [Pass])), security(("bearer" = [])))]
pub async fn get_passes(
    State(state): State<AppState>,
    Driver(user): Driver,
) -> AppResult<axum::Json<Vec<Pass>>> {
    Ok(axum::Json(list_passes(&state, user.id).await?))
}

/// Cancel a pass before its slot starts and refund the price to the wallet.
pub async fn cancel(state: &AppState, user_id: Uuid, pass_id: Uuid) -> AppResult<Pass> {
    let now = state.clock.now();
    let mut tx = state.pool.begin().await?;
    let row = sqlx::query("SELECT status, start_at, zone, price_cents, plate FROM passes WHERE id = $1 AND user_id = $2 FOR UPDATE").bind(pass_id).bind(user_id).fetch_optional(&mut *tx).await?;
    let Some(row) = row else {
        return Err(AppError::not_found("pass"));
    };
    if row.get::<&str, _>("status") != "active" {
        return Err(AppError::conflict(
            "already-cancelled",
            "this pass is already cancelled",
        ));
    }
    let start: DateTime<Utc> = row.get("start_at");
    if start <= now {
        return Err(AppError::conflict(
            "slot-started",
            "a pass can be cancelled only before its hour starts",
        ));
    }
    let zone: String = row.get("zone");
    let price: i64 = row.get("price_cents");
    let refund = if price > 0 {
        let memo = format!(
            "refund pass {zone} {} plate {}",
            start.format("%Y-%m-%d %H:00"),
            row.get::<&str, _>("plate")
        );
        Some(
            ledger::post(
                &mut tx,
                TxKind::Refund,
                &memo,
                Some(&pass_id.to_string()),
                now,
                &[
                    (Account::System(SystemAccount::CityRevenue), -price),
                    (Account::Wallet(user_id), price),
                ],
            )
            .await?,
        )
    } else {
        None
    };
    sqlx::query("UPDATE slots SET sold = sold - 1 WHERE zone = $1 AND start_at = $2")
        .bind(&zone)
        .bind(start)
        .execute(&mut *tx)
        .await?;
    let row = sqlx::query(&format!("UPDATE passes SET status = 'cancelled', cancelled_at = $2, refund_transaction = $3 WHERE id = $1 RETURNING {PASS_COLS}"))
        .bind(pass_id)
        .bind(now)
        .bind(refund)
        .fetch_one(&mut *tx)
        .await?;
    tx.commit().await?;
    crate::forecasts::after_sales_change(state, &zone, start).await;
    Ok(pass_from_row(&row))
}

#[utoipa::path(post, path = "/api/v1/passes/{id}/cancel", tag = "passes", params(("id" = String, Path)),
    responses((status = 200, body = Pass), (status = 404, body = crate::error::Problem), (status = 409, body = crate::error::Problem)), security(("bearer" = [])))]
pub async fn post_cancel(
    State(state): State<AppState>,
    Driver(user): Driver,
    ApiPath(id): ApiPath<String>,
) -> AppResult<axum::Json<Pass>> {
    let id = parse_uuid("id", &id).map_err(|_| AppError::not_found("pass"))?;
    Ok(axum::Json(cancel(&state, user.id, id).await?))
}
