//! Passes: purchase from a quote (idempotent, never oversold), listing, and cancellation with refund.
//!
//! A purchase is one SQL statement ([`PURCHASE_SQL`]), hence one round trip and one transaction:
//! 1. the quote row is locked; it must be open and unexpired;
//! 2. the slot's held unit becomes a sold unit (`sold + held <= capacity` is a CHECK);
//! 3. the quote is marked used, and the ledger transaction is posted: the wallet's cached
//!    balance is debited (402 when the CHECK `wallet_not_negative` fails) and city revenue
//!    credited; the deferred trigger checks at commit that the entries sum to zero;
//! 4. the pass is inserted (a unique index forbids two active passes of one plate per zone-hour);
//! 5. the response is stored under (user, Idempotency-Key), the primary key of `idempotency_keys`.
//!
//! Replays of one key: a concurrent request with the same body waits on the quote's row lock and
//! then finds the quote used and the response stored, which it replays; a request with the same
//! key and another quote fails on the key's primary key and gets 422. When the statement
//! returns nothing, a follow-up read says why (stored key, unknown / used / expired quote,
//! slot off sale). Only successful responses are stored: a refused purchase changes nothing, so
//! a retry with the same key after, say, a top-up runs again.

use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use sqlx::PgPool;
use uuid::Uuid;

use crate::domain::feed_cache::FeedCache;
use crate::domain::ledger;
use crate::domain::one_step::{Buys, Refusal};
use crate::domain::FieldError;
use crate::infra::db::{is_check_violation, is_unique_violation};

/// A one-step purchase at the slot's published price (no quote; see [`crate::domain::one_step`]).
#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct BuyRequest {
    #[schema(pattern = r"^[A-Za-z0-9][A-Za-z0-9-]{0,15}$")]
    pub zone: String,
    /// The start of an hour, RFC 3339 (e.g. 2026-12-16T08:00:00Z).
    #[schema(
        pattern = r"^20[2-9][0-9]-(0[1-9]|1[0-2])-(0[1-9]|1[0-9]|2[0-8])T([01][0-9]|2[0-3]):00:00Z$"
    )]
    pub start: String,
    #[schema(format = Uuid)]
    pub vehicle_id: String,
    /// The most the driver pays (cents); a higher current price is refused with 409 and the
    /// current `price_cents`.
    #[schema(minimum = 0, maximum = 100000000)]
    pub max_price_cents: i64,
}

/// The largest `max_price_cents` accepted (1,000,000 dollars).
const MAX_PRICE_CENTS: i64 = 100_000_000;

#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema, sqlx::FromRow)]
pub struct Pass {
    pub id: Uuid,
    pub vehicle_id: Uuid,
    pub plate: String,
    pub zone: String,
    #[sqlx(rename = "start_at")]
    pub start: DateTime<Utc>,
    #[sqlx(rename = "end_at")]
    pub end: DateTime<Utc>,
    /// What the driver paid (a refund gives back exactly this).
    pub price_cents: i64,
    pub status: crate::domain::PassStatus,
    pub created_at: DateTime<Utc>,
    pub cancelled_at: Option<DateTime<Utc>>,
    /// 1 = standard, 2 = express (a response stored before levels existed reads as 1).
    #[serde(default = "standard_level")]
    pub level: i16,
    /// The low-income discount on the slot's price, funded by the city's part at settlement.
    #[serde(default)]
    pub discount_cents: i64,
    /// The route this pass is one zone of (`GET /api/v1/routes/{id}`; cancelling any of its
    /// passes cancels the route whole); absent for a pass bought alone.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub route_id: Option<Uuid>,
}

fn standard_level() -> i16 {
    1
}

const PASS_COLS: &str =
    "id, vehicle_id, plate, zone, start_at, end_at, price_cents, status, created_at, cancelled_at, level, discount_cents, route_id";

/// Why a purchase or a cancellation was refused (the HTTP mapping is in [`crate::api::problems`]).
#[derive(Debug, thiserror::Error)]
pub enum PurchaseError {
    #[error("quote_id: expected a UUID")]
    BadQuoteId,
    #[error("no such quote")]
    UnknownQuote,
    #[error("this quote was already used for a purchase")]
    QuoteUsed,
    #[error("this quote has expired; ask for a new one")]
    QuoteExpired,
    #[error("this slot is no longer on sale")]
    NotOnSale,
    #[error(
        "the quote's vehicle was removed from your account; add it again and ask for a new quote"
    )]
    VehicleRemoved,
    #[error("plate {0} already holds a pass for this zone and hour")]
    AlreadyEntitled(String),
    /// A field of a one-step purchase does not parse (names the field).
    #[error(transparent)]
    Invalid(#[from] FieldError),
    /// The Idempotency-Key header is missing or malformed (a 400 naming `Idempotency-Key`).
    #[error("{0}")]
    BadIdempotencyKey(&'static str),
    #[error("no such vehicle on your account")]
    UnknownVehicle,
    #[error("no slot for this zone and hour")]
    NoSlot,
    #[error("this hour is over")]
    SlotOver,
    #[error("this zone-hour is sold out")]
    SoldOut,
    #[error("the price is now {price_cents} cents, above max_price_cents {max_price_cents}")]
    PriceAboveMax {
        price_cents: i64,
        max_price_cents: i64,
    },
    #[error("this Idempotency-Key was used with another request body")]
    KeyReused,
    #[error("the wallet balance does not cover this amount; top up first")]
    InsufficientFunds,
    #[error("no such pass")]
    UnknownPass,
    #[error("this pass is already cancelled")]
    AlreadyCancelled,
    #[error("a pass can be cancelled only before its hour starts")]
    SlotStarted,
    /// A route's purchase or cancellation refused (see `route_passes`).
    #[error(transparent)]
    Route(crate::domain::route_passes::RouteError),
    #[error(transparent)]
    Ledger(ledger::LedgerError),
    #[error(transparent)]
    Db(#[from] sqlx::Error),
    #[error("{0}")]
    Internal(String),
}

impl PurchaseError {
    /// A short fixed name of the refusal (the metrics' `reason` label).
    pub fn reason(&self) -> &'static str {
        use PurchaseError as P;
        match self {
            P::BadQuoteId => "bad_quote_id",
            P::UnknownQuote => "unknown_quote",
            P::QuoteUsed => "quote_used",
            P::QuoteExpired => "quote_expired",
            P::NotOnSale => "not_on_sale",
            P::VehicleRemoved => "vehicle_removed",
            P::AlreadyEntitled(_) => "already_entitled",
            P::Invalid(..) => "invalid",
            P::BadIdempotencyKey(_) => "bad_idempotency_key",
            P::UnknownVehicle => "unknown_vehicle",
            P::NoSlot => "no_slot",
            P::SlotOver => "slot_over",
            P::SoldOut => "sold_out",
            P::PriceAboveMax { .. } => "price_above_max",
            P::KeyReused => "key_reused",
            P::InsufficientFunds => "insufficient_funds",
            P::UnknownPass => "unknown_pass",
            P::AlreadyCancelled => "already_cancelled",
            P::SlotStarted => "slot_started",
            P::Route(e) => e.reason(),
            P::Ledger(_) | P::Db(_) | P::Internal(_) => "error",
        }
    }
}

impl From<crate::domain::route_passes::RouteError> for PurchaseError {
    fn from(e: crate::domain::route_passes::RouteError) -> Self {
        PurchaseError::Route(e)
    }
}

impl From<ledger::LedgerError> for PurchaseError {
    fn from(e: ledger::LedgerError) -> Self {
        match e {
            ledger::LedgerError::InsufficientFunds => PurchaseError::InsufficientFunds,
            e => PurchaseError::Ledger(e),
        }
    }
}

/// The outcome of a purchase: the pass, and whether it was a replay of an earlier response.
pub struct Purchase {
    /// The HTTP status of the response (201, or a replayed response's stored one).
    pub status: u16,
    pub body: serde_json::Value,
    pub replayed: bool,
}

/// 201 Created: a new pass (and a stored status that is not one).
const CREATED: u16 = 201;

/// A stored status code, 201 unless it is a valid one.
fn stored_status(code: u16) -> u16 {
    if (100..1000).contains(&code) {
        code
    } else {
        CREATED
    }
}

impl Purchase {
    /// A new pass: its zone-hour's entitlement feed changed.
    fn made(feed_cache: &FeedCache, body: serde_json::Value) -> Purchase {
        if let (Some(zone), Some(start)) = (
            body["zone"].as_str(),
            body["start"]
                .as_str()
                .and_then(|s| s.parse::<DateTime<Utc>>().ok()),
        ) {
            feed_cache.invalidate(zone, start);
        }
        Purchase {
            status: CREATED,
            body,
            replayed: false,
        }
    }
}

/// The Idempotency-Key of a purchase: required, 1 to 255 printable ASCII characters (trimmed).
pub fn check_idempotency_key(key: Option<&str>) -> Result<String, PurchaseError> {
    let Some(k) = key else {
        return Err(PurchaseError::BadIdempotencyKey(
            "the Idempotency-Key header is required for purchases",
        ));
    };
    let k = k.trim();
    if k.is_empty() || k.len() > 255 || !k.chars().all(|c| c.is_ascii_graphic()) {
        return Err(PurchaseError::BadIdempotencyKey(
            "the Idempotency-Key is 1 to 255 printable ASCII characters",
        ));
    }
    Ok(k.to_string())
}

/// Purchases as one statement (one round trip, its own transaction), for one quote or many.
/// Every step hangs off the one before it, so a purchase whose quote is not open and unexpired,
/// or whose slot is no longer on sale, changes nothing and returns no row; a CHECK or unique
/// violation aborts the whole statement.
///
/// `$1` quotes, `$2` users, `$3` Idempotency-Keys, `$4` ledger transaction ids, `$5` pass ids,
/// `$6` request hashes, `$7` now. Returns the pass id and the response body of each purchase made.
const PURCHASE_SQL: &str = concat!("
WITH r AS MATERIALIZED (
    SELECT * FROM unnest($1::uuid[], $2::uuid[], $3::text[], $4::uuid[], $5::uuid[], $6::bytea[])
        AS r(quote_id, user_id, key, tx_id, pass_id, request_hash)
), q AS (
    -- Each order's quote by its key, locked, then its vehicle: LATERAL lookups with LIMIT 1,
    -- which the planner cannot turn into joins (as a join, a cached plan read every open quote
    -- and unpacked the order arrays again for each of them: 0.5 s for a batch of 178).
    -- The quote's state is tested outside the lookup, on the locked row: with `status = 'open'`
    -- inside, the partial index of open quotes qualified, and once autovacuum had analyzed
    -- `quotes` the cached plan scanned every open unexpired quote of the city for each order
    -- (`expires_at > $7` as its index condition) instead of probing the primary key.
    SELECT r.*, q.vehicle_id, q.zone, q.start_at, q.price_cents, q.level, q.discount_cents, v.plate
    FROM r
    CROSS JOIN LATERAL (
        SELECT q.vehicle_id, q.zone, q.start_at, q.price_cents, q.level, q.discount_cents,
               q.status, q.expires_at, q.route_quote_id
        FROM quotes q WHERE q.id = r.quote_id AND q.user_id = r.user_id
        LIMIT 1 FOR UPDATE
    ) q
    CROSS JOIN LATERAL (SELECT v.plate FROM vehicles v WHERE v.id = q.vehicle_id AND v.removed_at IS NULL LIMIT 1) v
    -- A zone of a route is bought only with its route (see route_passes).
    WHERE q.status = 'open' AND q.expires_at > $7 AND q.route_quote_id IS NULL
), n AS (
    -- Level-1 units are the slot's own; other levels' units are their tier's (lv below).
    SELECT zone, start_at, (count(*) FILTER (WHERE level = 1))::int AS n FROM q GROUP BY zone, start_at
), s AS (
    -- The held units become sold units (CHECK: sold + held <= capacity).
    UPDATE slots SET sold = sold + n.n, held = held - n.n
    FROM n WHERE slots.zone = n.zone AND slots.start_at = n.start_at
      AND slots.status = 'published' AND slots.end_at > $7
    RETURNING slots.zone, slots.start_at
), ok AS (
    SELECT q.* FROM q JOIN s ON s.zone = q.zone AND s.start_at = q.start_at
), lv AS (
    -- CHECK slot_tiers_not_oversold, like the slot's own.
    UPDATE slot_tiers t SET sold = t.sold + m.n, held = t.held - m.n
    FROM (SELECT zone, start_at, level, count(*)::int AS n FROM ok WHERE level > 1 GROUP BY zone, start_at, level) m
    WHERE t.zone = m.zone AND t.start_at = m.start_at AND t.level = m.level
), used AS (
    UPDATE quotes SET status = 'used' FROM ok WHERE quotes.id = ok.quote_id
), t AS (
    INSERT INTO ledger_transactions (id, kind, memo, reference, created_at)
    SELECT ok.tx_id, 'purchase',
           'pass ' || ok.zone || ' ' || to_char(ok.start_at AT TIME ZONE 'UTC', 'YYYY-MM-DD HH24:00') || ' plate ' || ok.plate
             || CASE WHEN ok.discount_cents > 0 THEN ' (low-income discount ' || ok.discount_cents || ' cents)' ELSE '' END,
           ok.pass_id::text, $7
    FROM ok
), debit AS (
    SELECT user_id, sum(price_cents) AS amount FROM ok WHERE price_cents > 0 GROUP BY user_id
), w AS (
    -- The wallets' cached balances (CHECK wallet_not_negative is the overdraft guard).
    UPDATE accounts SET balance = balance - debit.amount
    FROM debit WHERE accounts.user_id = debit.user_id AND accounts.kind = 'driver_wallet'
), e AS (
    -- Two entries per purchase, summing to zero, side by side (the deferred balance check then
    -- sums each transaction once). Each wallet found by its key (not by joining `w`: a join of
    -- two CTEs is planned as a nested loop, quadratic in the batch). Were a wallet missing, its
    -- entry's account would be NULL and the statement refused (NOT NULL).
    INSERT INTO ledger_entries (transaction_id, account_id, amount_cents)
    SELECT ok.tx_id, x.account_id, x.amount FROM ok
    CROSS JOIN LATERAL (VALUES (1, (SELECT a.id FROM accounts a WHERE a.user_id = ok.user_id AND a.kind = 'driver_wallet'), -ok.price_cents),
                               (2, (SELECT a.id FROM accounts a WHERE a.kind = 'city_revenue' AND a.user_id IS NULL), ok.price_cents)) x(n, account_id, amount)
    WHERE ok.price_cents > 0
    ORDER BY ok.tx_id, x.n
), p AS (
    INSERT INTO passes (id, user_id, vehicle_id, plate, zone, start_at, end_at, price_cents, discount_cents, status, quote_id, purchase_transaction, created_at, level)
    SELECT ok.pass_id, ok.user_id, ok.vehicle_id, ok.plate, ok.zone, ok.start_at, ok.start_at + interval '1 hour',
           ok.price_cents, ok.discount_cents, 'active', ok.quote_id, ok.tx_id, $7, ok.level
    FROM ok
), made AS MATERIALIZED (
    -- Each new pass's response body (see pass_body!), for the key and for the answer.
    SELECT ok.user_id, ok.key, ok.request_hash, ok.pass_id, ", crate::domain::one_step::pass_body!("$7", "ok.level"), " AS b FROM ok
), k AS (
    INSERT INTO idempotency_keys (user_id, key, request_hash, status_code, response_body, created_at)
    SELECT user_id, key, request_hash, 201, b, $7 FROM made
)
SELECT pass_id, b FROM made");

/// One purchase request: the driver, the Idempotency-Key and the quote.
#[derive(Debug, Clone)]
pub struct Order {
    pub user_id: Uuid,
    pub key: String,
    pub quote_id: Uuid,
}

/// Buy the pass of a quote at `now` (shared by the API, the pages and the simulated day).
pub async fn purchase(
    pool: &PgPool,
    feed_cache: &FeedCache,
    now: DateTime<Utc>,
    user_id: Uuid,
    key: &str,
    quote_id: &str,
) -> Result<Purchase, PurchaseError> {
    let quote_id = Uuid::parse_str(quote_id.trim()).map_err(|_| PurchaseError::BadQuoteId)?;
    let order = Order {
        user_id,
        key: key.to_string(),
        quote_id,
    };
    purchase_one(pool, feed_cache, &order, now).await
}

async fn purchase_one(
    pool: &PgPool,
    feed_cache: &FeedCache,
    order: &Order,
    now: DateTime<Utc>,
) -> Result<Purchase, PurchaseError> {
    match run_purchases(pool, std::slice::from_ref(order), now).await {
        Ok(mut made) => match made.pop().flatten() {
            Some(body) => Ok(Purchase::made(feed_cache, body)),
            // Nothing happened: a replay of a stored response, or a refusal.
            None => refused(pool, feed_cache, order, now).await,
        },
        Err(e) if is_check_violation(&e, "wallet_not_negative") => {
            Err(PurchaseError::InsufficientFunds)
        }
        Err(e) if is_unique_violation(&e, Some("passes_one_active_per_plate_uq")) => {
            let plate: Option<String> = sqlx::query_scalar(
                "SELECT v.plate FROM quotes q JOIN vehicles v ON v.id = q.vehicle_id WHERE q.id = $1",
            )
            .bind(order.quote_id)
            .fetch_optional(pool)
            .await?;
            Err(PurchaseError::AlreadyEntitled(plate.unwrap_or_default()))
        }
        // A concurrent request stored this key meanwhile (with another quote: 422).
        Err(e) if is_unique_violation(&e, Some("idempotency_keys_pkey")) => {
            refused(pool, feed_cache, order, now).await
        }
        Err(e) => Err(e.into()),
    }
}

/// Buy many passes in one statement (the simulated day's buyers of a zone-hour). The answers
/// are those [`purchase`] would give one by one: when the statement as a whole is refused (one
/// wallet short, one plate already entitled, a repeated key or quote), every order is retried
/// on its own, so each gets its own answer and the others still go through.
pub async fn purchase_many(
    pool: &PgPool,
    feed_cache: &FeedCache,
    now: DateTime<Utc>,
    orders: &[Order],
) -> Vec<Result<Purchase, PurchaseError>> {
    let mut quotes = std::collections::HashSet::new();
    let mut keys = std::collections::HashSet::new();
    let distinct = orders
        .iter()
        .all(|o| quotes.insert(o.quote_id) && keys.insert((o.user_id, o.key.as_str())));
    let made = if distinct && orders.len() > 1 {
        run_purchases(pool, orders, now).await.ok()
    } else {
        None
    };
    let mut out = Vec::with_capacity(orders.len());
    match made {
        Some(made) => {
            for (o, m) in orders.iter().zip(made) {
                out.push(match m {
                    Some(body) => Ok(Purchase::made(feed_cache, body)),
                    None => refused(pool, feed_cache, o, now).await,
                });
            }
        }
        None => {
            for o in orders {
                out.push(purchase_one(pool, feed_cache, o, now).await);
            }
        }
    }
    out
}

/// Run [`PURCHASE_SQL`]; for each order, the canonical body of its new pass (or `None`).
async fn run_purchases(
    pool: &PgPool,
    orders: &[Order],
    now: DateTime<Utc>,
) -> Result<Vec<Option<serde_json::Value>>, sqlx::Error> {
    let quotes: Vec<Uuid> = orders.iter().map(|o| o.quote_id).collect();
    let users: Vec<Uuid> = orders.iter().map(|o| o.user_id).collect();
    let keys: Vec<&str> = orders.iter().map(|o| o.key.as_str()).collect();
    let txs: Vec<Uuid> = orders.iter().map(|_| Uuid::now_v7()).collect();
    let passes: Vec<Uuid> = orders.iter().map(|_| Uuid::now_v7()).collect();
    let hashes: Vec<Vec<u8>> = orders.iter().map(|o| request_hash(o.quote_id)).collect();
    let rows: Vec<(Uuid, serde_json::Value)> = sqlx::query_as(PURCHASE_SQL)
        .bind(&quotes)
        .bind(&users)
        .bind(&keys)
        .bind(&txs)
        .bind(&passes)
        .bind(&hashes)
        .bind(now)
        .fetch_all(pool)
        .await?;
    let mut by_pass: std::collections::HashMap<Uuid, serde_json::Value> =
        rows.into_iter().collect();
    passes
        .iter()
        .map(|p| match by_pass.remove(p) {
            Some(b) => canonical_pass_body(b)
                .map(Some)
                .map_err(|e| sqlx::Error::Decode(e.to_string().into())),
            None => Ok(None),
        })
        .collect()
}

fn request_hash(quote_id: Uuid) -> Vec<u8> {
    Sha256::digest(quote_id.as_bytes()).to_vec()
}

/// A stored or fresh pass body, always serialized by [`Pass`], so that a replay returns the same
/// bytes as the first response.
fn canonical_pass_body(body: serde_json::Value) -> Result<serde_json::Value, PurchaseError> {
    let internal = |e: serde_json::Error| PurchaseError::Internal(format!("stored pass body: {e}"));
    let pass: Pass = serde_json::from_value(body).map_err(internal)?;
    serde_json::to_value(&pass).map_err(internal)
}

/// The purchase statement changed nothing: a replay of a stored response, or a refusal.
async fn refused(
    pool: &PgPool,
    feed_cache: &FeedCache,
    order: &Order,
    now: DateTime<Utc>,
) -> Result<Purchase, PurchaseError> {
    let (user_id, key, quote_id) = (order.user_id, order.key.as_str(), order.quote_id);
    let stored: Option<(Vec<u8>, i16, serde_json::Value)> = sqlx::query_as("SELECT request_hash, status_code, response_body FROM idempotency_keys WHERE user_id = $1 AND key = $2")
        .bind(user_id)
        .bind(key)
        .fetch_optional(pool)
        .await?;
    if let Some((stored, code, response_body)) = stored {
        if stored != request_hash(quote_id) {
            return Err(PurchaseError::KeyReused);
        }
        // A route's stored receipt (see route_passes) or a pass.
        let body = if crate::domain::route_passes::is_receipt(&response_body) {
            crate::domain::route_passes::canonical_receipt(response_body)?
        } else {
            canonical_pass_body(response_body)?
        };
        return Ok(Purchase {
            status: stored_status(code as u16),
            body,
            replayed: true,
        });
    }
    let q: Option<(String, DateTime<Utc>, bool)> = sqlx::query_as("SELECT q.status, q.expires_at, v.removed_at IS NOT NULL AS vehicle_removed FROM quotes q JOIN vehicles v ON v.id = q.vehicle_id WHERE q.id = $1 AND q.user_id = $2")
        .bind(quote_id)
        .bind(user_id)
        .fetch_optional(pool)
        .await?;
    let Some((status, expires_at, vehicle_removed)) = q else {
        // Not a quote of one zone: maybe a route's, bought whole (see route_passes).
        let route =
            crate::domain::route_passes::purchase(pool, feed_cache, now, user_id, key, quote_id);
        return match route.await? {
            Some((body, replayed)) => Ok(Purchase {
                status: CREATED,
                body,
                replayed,
            }),
            None => Err(PurchaseError::UnknownQuote),
        };
    };
    Err(match status.as_str() {
        "open" if vehicle_removed => PurchaseError::VehicleRemoved,
        "used" => PurchaseError::QuoteUsed,
        "expired" => PurchaseError::QuoteExpired,
        _ if expires_at <= now => PurchaseError::QuoteExpired,
        _ => PurchaseError::NotOnSale,
    })
}

/// Buy a pass in one step at the slot's current price, if it is at most `max_price_cents` (the
/// API's one-step purchase). Concurrent calls are written together in group commits
/// ([`crate::domain::one_step`], through the batcher `buys`); the answer is the one this request
/// would get alone.
pub async fn buy(
    pool: &PgPool,
    buys: &Buys,
    feed_cache: &FeedCache,
    now: DateTime<Utc>,
    user_id: Uuid,
    key: &str,
    req: &BuyRequest,
) -> Result<Purchase, PurchaseError> {
    use crate::domain::one_step::{Buy, Outcome};
    let zone = crate::domain::ZoneCode::parse(&req.zone).map_err(|e| FieldError::new("zone", e))?;
    let start =
        crate::domain::SlotStart::parse(&req.start).map_err(|e| FieldError::new("start", e))?;
    let vehicle_id = Uuid::parse_str(req.vehicle_id.trim())
        .map_err(|_| FieldError::new("vehicle_id", "expected a UUID"))?;
    if !(0..=MAX_PRICE_CENTS).contains(&req.max_price_cents) {
        return Err(FieldError::new(
            "max_price_cents",
            format!("expected 0 to {MAX_PRICE_CENTS} cents"),
        )
        .into());
    }
    let order = Buy {
        user_id,
        key: key.to_string(),
        vehicle_id,
        zone,
        start,
        max_price_cents: req.max_price_cents,
    };
    let lost = |_| PurchaseError::Internal("the purchase batch failed".into());
    let mut outcome = buys.submit(order.clone()).await.map_err(lost)??;
    if matches!(outcome, Outcome::Refused(Refusal::SoldOut)) {
        // Full: give back the units of the slot's expired quotes (in one transaction, so a
        // crash cannot leave expired quotes whose units stay held) and try once more.
        let mut tx = pool.begin().await?;
        let released =
            crate::domain::quotes::release_expired(&mut tx, Some((&order.zone, order.start)), now)
                .await?;
        tx.commit().await?;
        if released > 0 {
            outcome = buys.submit(order).await.map_err(lost)??;
        }
    }
    match outcome {
        Outcome::Made(body) => Ok(Purchase::made(feed_cache, canonical_pass_body(body)?)),
        Outcome::Replayed(code, body) => Ok(Purchase {
            status: stored_status(code),
            body: canonical_pass_body(body)?,
            replayed: true,
        }),
        Outcome::Refused(r) => Err(refusal_error(r, req.max_price_cents)),
    }
}

/// The error of a one-step purchase's refusal (`max_price_cents` is the buyer's maximum).
fn refusal_error(r: Refusal, max_price_cents: i64) -> PurchaseError {
    match r {
        Refusal::UnknownVehicle => PurchaseError::UnknownVehicle,
        Refusal::NoSlot => PurchaseError::NoSlot,
        Refusal::NotOnSale => PurchaseError::NotOnSale,
        Refusal::SlotOver => PurchaseError::SlotOver,
        Refusal::AlreadyEntitled(plate) => PurchaseError::AlreadyEntitled(plate),
        Refusal::PriceAboveMax { price_cents } => PurchaseError::PriceAboveMax {
            price_cents,
            max_price_cents,
        },
        Refusal::InsufficientFunds => PurchaseError::InsufficientFunds,
        Refusal::SoldOut => PurchaseError::SoldOut,
        Refusal::KeyReused => PurchaseError::KeyReused,
    }
}

/// The driver's passes, newest hour first (at most 500).
pub async fn list_passes(pool: &PgPool, user_id: Uuid) -> Result<Vec<Pass>, PurchaseError> {
    Ok(sqlx::query_as::<_, Pass>(&format!("SELECT {PASS_COLS} FROM passes WHERE user_id = $1 ORDER BY start_at DESC, created_at DESC LIMIT 500")).bind(user_id).fetch_all(pool).await?)
}

/// One of the driver's passes.
pub async fn get_pass(pool: &PgPool, user_id: Uuid, id: Uuid) -> Result<Pass, PurchaseError> {
    sqlx::query_as::<_, Pass>(&format!(
        "SELECT {PASS_COLS} FROM passes WHERE id = $1 AND user_id = $2"
    ))
    .bind(id)
    .bind(user_id)
    .fetch_optional(pool)
    .await?
    .ok_or(PurchaseError::UnknownPass)
}

/// Cancel a pass before its slot starts (`now`) and refund the price to the wallet.
pub async fn cancel(
    pool: &PgPool,
    feed_cache: &FeedCache,
    now: DateTime<Utc>,
    user_id: Uuid,
    pass_id: Uuid,
) -> Result<Pass, PurchaseError> {
    // A pass of a route: the whole route is cancelled and refunded (see route_passes).
    let route =
        crate::domain::route_passes::cancel_route_of_pass(pool, feed_cache, now, user_id, pass_id);
    if route.await? {
        return Ok(sqlx::query_as::<_, Pass>(&format!(
            "SELECT {PASS_COLS} FROM passes WHERE id = $1"
        ))
        .bind(pass_id)
        .fetch_one(pool)
        .await?);
    }
    let mut tx = pool.begin().await?;
    let row: Option<(crate::domain::PassStatus, DateTime<Utc>, String, i64, String, i16)> = sqlx::query_as("SELECT status, start_at, zone, price_cents, plate, level FROM passes WHERE id = $1 AND user_id = $2 FOR UPDATE").bind(pass_id).bind(user_id).fetch_optional(&mut *tx).await?;
    let Some((status, start, zone, price, plate, level)) = row else {
        return Err(PurchaseError::UnknownPass);
    };
    if status != crate::domain::PassStatus::Active {
        return Err(PurchaseError::AlreadyCancelled);
    }
    if start <= now {
        return Err(PurchaseError::SlotStarted);
    }
    let memo = format!(
        "refund pass {zone} {} plate {}",
        start.format("%Y-%m-%d %H:00"),
        plate
    );
    let refund =
        ledger::refund_purchase(&mut tx, user_id, price, &memo, &pass_id.to_string(), now).await?;
    if level > 1 {
        crate::domain::tiers::unsell(&mut tx, &zone, start, level).await?;
    } else {
        sqlx::query("UPDATE slots SET sold = sold - 1 WHERE zone = $1 AND start_at = $2")
            .bind(&zone)
            .bind(start)
            .execute(&mut *tx)
            .await?;
    }
    let pass = sqlx::query_as::<_, Pass>(&format!("UPDATE passes SET status = 'cancelled', cancelled_at = $2, refund_transaction = $3 WHERE id = $1 RETURNING {PASS_COLS}"))
        .bind(pass_id)
        .bind(now)
        .bind(refund)
        .fetch_one(&mut *tx)
        .await?;
    tx.commit().await?;
    feed_cache.invalidate(&zone, start);
    Ok(pass)
}

#[cfg(test)]
mod tests {

    /// Quotes as autovacuum may find them between two batches of a city's sales: 200,000 used
    /// (a primary key of two levels) and none open when `quotes` is vacuumed and analyzed, then
    /// four opened. The purchase statement's cached (generic) plan must find each order's quote
    /// by its primary key. With the quote's state tested in the lookup, the partial indexes of
    /// open quotes qualified, looked empty, and the plan scanned one of them whole for every
    /// order (in the simulated Manhattan day, every open quote of the city: the day took
    /// 1,039.8 s instead of 747.8 s, see docs/reliability.md).
    #[tokio::test]
    async fn the_cached_purchase_plan_finds_each_quote_by_its_key() {
        let url = crate::testing::fresh_database().await;
        let pool = crate::infra::db::pool(&url, 2).unwrap();
        crate::testing::quotes_that_look_closed(&pool).await;
        let plan = crate::testing::generic_plan(
            &pool,
            "uuid[], uuid[], text[], uuid[], uuid[], bytea[], timestamptz",
            super::PURCHASE_SQL,
            "'{}', '{}', '{}', '{}', '{}', '{}', now()",
        )
        .await;
        assert!(!plan.contains("quotes_open_idx"), "{plan}");
        assert!(!plan.contains("quotes_one_open_per_vehicle_uq"), "{plan}");
        assert!(
            plan.contains("Index Scan using quotes_pkey on quotes q"),
            "{plan}"
        );
    }
}
