//! Route passes: one quote, one purchase and one refund for the zones a trip crosses in one hour
//! (issue 16, item 2). A trip through Manhattan crosses several zones; a driver who bought each
//! zone-hour on its own could end up holding half a route.
//!
//! The API (the quote and purchase routes are the single-zone ones, dispatched here):
//!
//! * `POST /api/v1/quotes` with `{"zones": ["UWS", "MTW", "MTC"], "start", "vehicle_id"}`
//!   (instead of `"zone"`; exactly one of the two; 2 to [`MAX_ZONES`] distinct known zones, else
//!   a 422 naming `zones`; `level` may only be 1) holds one unit in every zone at once, or none:
//!   201 [`RouteQuote`] `{id, zones, start, end, vehicle_id, plate, items: [{zone, price_cents,
//!   discount_cents, held}], total_cents, discount_cents, expires_at}`. When a zone has no slot
//!   for the hour (404 `not-found`), is not on sale (409 `not-on-sale`), is over (409
//!   `slot-over`), already entitles the plate (409 `already-entitled`) or is sold out (409
//!   `sold-out`), nothing is held and the problem body names every such zone: `"field":
//!   "zones"`, `"zones": ["MTC"]`, and the detail text. A vehicle's open quotes for those
//!   zone-hours are replaced (a route quote as a whole), as a single quote replaces its own.
//! * `POST /api/v1/passes` with `{"quote_id": <route quote id>}` and an `Idempotency-Key` buys
//!   every zone or none, in one database transaction and one ledger transaction (kind
//!   `purchase`: the wallet debited the total, city revenue credited; the reference is the route
//!   id): 201 [`RouteReceipt`] `{route_id, start, end, vehicle_id, plate, total_cents,
//!   discount_cents, passes: [RoutePass]}`. A replay with the same key returns the stored body
//!   byte for byte (header `idempotent-replayed`); the same key with another body is 422; a
//!   short wallet 402; another driver's route quote 404; an expired one 410; a used one 409.
//! * `POST /api/v1/passes/{id}/cancel` on any pass of a route, or `POST
//!   /api/v1/routes/{id}/cancel`, cancels every pass of the route before its hour and refunds
//!   the total in one ledger transaction (kind `refund`); the first answers the pass asked for,
//!   the second the route's [`RouteReceipt`]. After the start: 409 `slot-started`.
//!
//! Each zone of a route is an ordinary quote row (`quotes.route_quote_id`) and, bought, an
//! ordinary pass row (`passes.route_id`): the slots' counters, the expiry sweep
//! (`release_expired`), the entitlement feed, settlement and statements treat them as any other.
//! Slot rows are locked in zone order (`ORDER BY zone FOR NO KEY UPDATE`, which does not block
//! the foreign-key checks of quote and pass inserts), so that overlapping routes bought at once
//! never deadlock on each other; a slot's room is checked under its lock, so no zone is ever
//! oversold. The locks are held briefly: a route quote holds every unit in one statement, and a
//! purchase turns the held units into sold ones in its last statement, after the ledger
//! transaction and the passes.

use std::collections::HashSet;

use chrono::{DateTime, Duration, Utc};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use sqlx::{PgConnection, PgPool};
use uuid::Uuid;

use crate::domain::feed_cache::FeedCache;
use crate::domain::ledger::{self, Account, LedgerError, SystemAccount, TxKind};
use crate::domain::{FieldError, PassStatus, QuoteStatus, SlotStart, ZoneCode};
use crate::infra::db::is_unique_violation;

/// The most zones one route quote may name.
pub const MAX_ZONES: usize = 12;

/// One zone of a route quote: its unit is held at this price until the quote expires.
#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema)]
pub struct RouteQuoteItem {
    pub zone: String,
    /// What the driver pays for this zone (its slot's price less a low-income discount).
    pub price_cents: i64,
    /// The low-income discount on the slot's price (0 for most drivers).
    pub discount_cents: i64,
    /// One unit of the zone-hour is held for this quote (always true in a quote that was made).
    pub held: bool,
}

/// A route quote: one unit held in each zone of the route for one hour and one vehicle.
#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema)]
pub struct RouteQuote {
    /// The quote id to buy with (`POST /api/v1/passes {"quote_id"}`); it becomes the route id.
    pub id: Uuid,
    pub zones: Vec<String>,
    pub start: DateTime<Utc>,
    pub end: DateTime<Utc>,
    pub vehicle_id: Uuid,
    pub plate: String,
    pub items: Vec<RouteQuoteItem>,
    /// The sum of the items' prices: what the purchase debits.
    pub total_cents: i64,
    /// The sum of the items' low-income discounts.
    pub discount_cents: i64,
    pub expires_at: DateTime<Utc>,
}

/// A pass of a route: an ordinary pass of one zone-hour, with its route.
#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema, sqlx::FromRow)]
pub struct RoutePass {
    pub id: Uuid,
    pub vehicle_id: Uuid,
    pub plate: String,
    pub zone: String,
    #[sqlx(rename = "start_at")]
    pub start: DateTime<Utc>,
    #[sqlx(rename = "end_at")]
    pub end: DateTime<Utc>,
    pub price_cents: i64,
    pub status: crate::domain::PassStatus,
    pub created_at: DateTime<Utc>,
    pub cancelled_at: Option<DateTime<Utc>>,
    pub level: i16,
    pub discount_cents: i64,
    pub route_id: Uuid,
}

const ROUTE_PASS_COLS: &str = "id, vehicle_id, plate, zone, start_at, end_at, price_cents, status, created_at, cancelled_at, level, discount_cents, route_id";

/// A bought route: its passes, one per zone, bought (and refunded) as one.
#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema)]
pub struct RouteReceipt {
    pub route_id: Uuid,
    pub start: DateTime<Utc>,
    pub end: DateTime<Utc>,
    pub vehicle_id: Uuid,
    pub plate: String,
    /// What was debited (the sum of the passes' prices) in one ledger transaction.
    pub total_cents: i64,
    pub discount_cents: i64,
    /// In the order of the route's zones.
    pub passes: Vec<RoutePass>,
}

/// Why a route quote, purchase or cancellation was refused (HTTP mapping in `problems`).
#[derive(Debug, thiserror::Error)]
pub enum RouteError {
    /// A field of the request does not parse (names the field).
    #[error(transparent)]
    Invalid(#[from] FieldError),
    #[error("no such vehicle on your account")]
    UnknownVehicle,
    /// Some zones of the route refuse it (the problem body names them); `refusal` is the first
    /// kind of refusal found, which names the problem.
    #[error("{detail}")]
    Zones {
        refusal: ZoneRefusal,
        zones: Vec<String>,
        detail: String,
    },
    #[error("no such route")]
    UnknownRoute,
    #[error("this quote was already used for a purchase")]
    QuoteUsed,
    #[error("this quote has expired; ask for a new one")]
    QuoteExpired,
    #[error(
        "the quote's vehicle was removed from your account; add it again and ask for a new quote"
    )]
    VehicleRemoved,
    #[error("this Idempotency-Key was used with another request body")]
    KeyReused,
    #[error("the wallet balance does not cover this amount; top up first")]
    InsufficientFunds,
    #[error("this route is already cancelled")]
    AlreadyCancelled,
    #[error("a route can be cancelled only before its hour starts")]
    SlotStarted,
    #[error("a concurrent quote of this vehicle interfered; retry the request")]
    Concurrent,
    #[error(transparent)]
    Ledger(LedgerError),
    #[error(transparent)]
    Db(#[from] sqlx::Error),
    #[error("{0}")]
    Internal(String),
}

impl RouteError {
    /// A short fixed name of the refusal (the metrics' `reason` label).
    pub fn reason(&self) -> &'static str {
        use RouteError as R;
        match self {
            R::Invalid(..) => "invalid",
            R::UnknownVehicle => "unknown_vehicle",
            R::Zones { .. } => "route_zones",
            R::UnknownRoute => "unknown_route",
            R::QuoteUsed => "quote_used",
            R::QuoteExpired => "quote_expired",
            R::VehicleRemoved => "vehicle_removed",
            R::KeyReused => "key_reused",
            R::InsufficientFunds => "insufficient_funds",
            R::AlreadyCancelled => "already_cancelled",
            R::SlotStarted => "slot_started",
            R::Concurrent => "concurrent",
            R::Ledger(_) | R::Db(_) | R::Internal(_) => "error",
        }
    }
}

impl From<LedgerError> for RouteError {
    fn from(e: LedgerError) -> Self {
        match e {
            LedgerError::InsufficientFunds => RouteError::InsufficientFunds,
            e => RouteError::Ledger(e),
        }
    }
}

/// The route's zones: 2 to [`MAX_ZONES`] valid, distinct codes, in the driver's order.
pub fn parse_zones(raw: &[String]) -> Result<Vec<ZoneCode>, RouteError> {
    if raw.len() < 2 || raw.len() > MAX_ZONES {
        return Err(FieldError::new(
            "zones",
            format!(
                "a route names 2 to {MAX_ZONES} distinct zones (got {})",
                raw.len()
            ),
        )
        .into());
    }
    let mut seen = HashSet::new();
    let mut out = Vec::with_capacity(raw.len());
    for z in raw {
        let code = ZoneCode::parse(z).map_err(|e| FieldError::new("zones", e))?;
        if !seen.insert(code.to_string()) {
            return Err(FieldError::new("zones", format!("zone {code} is named twice")).into());
        }
        out.push(code);
    }
    Ok(out)
}

fn list(zones: &[String]) -> String {
    zones.join(", ")
}

/// Why one zone of a route cannot be held, in order of precedence (the first kind found names
/// the problem; every refused zone is named). `Unknown` (no such zone) is never mixed with the
/// others: it is checked first, alone.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum ZoneRefusal {
    Unknown,
    NoSlot,
    NotOnSale,
    Over,
    Entitled,
    SoldOut,
}

impl ZoneRefusal {
    fn says(self) -> &'static str {
        match self {
            ZoneRefusal::Unknown => "no such zone",
            ZoneRefusal::NoSlot => "no slot for this hour",
            ZoneRefusal::NotOnSale => "not on sale",
            ZoneRefusal::Over => "this hour is over",
            ZoneRefusal::Entitled => "the plate is already entitled (a pass or an authority grant)",
            ZoneRefusal::SoldOut => "sold out",
        }
    }
}

/// The refusal of a route naming its zones: `(zone, why)` in the route's order.
fn zones_refusal(what: &str, refused: &[(String, ZoneRefusal)]) -> RouteError {
    let first = refused
        .iter()
        .map(|r| r.1)
        .min()
        .unwrap_or(ZoneRefusal::SoldOut);
    let zones: Vec<String> = refused.iter().map(|r| r.0.clone()).collect();
    let reasons: Vec<String> = refused
        .iter()
        .map(|(z, r)| format!("{z}: {}", r.says()))
        .collect();
    RouteError::Zones {
        refusal: first,
        detail: format!(
            "{what} in zone(s) {} ({}); nothing was held or bought",
            list(&zones),
            reasons.join("; ")
        ),
        zones,
    }
}

/// Give back the units of expired open quotes in the route's zone-hours (their rows are locked
/// by the caller), as `quotes::release_expired` does for one slot.
async fn release_expired_in(
    conn: &mut PgConnection,
    zones: &[String],
    start: DateTime<Utc>,
    now: DateTime<Utc>,
) -> Result<(), sqlx::Error> {
    let rows: Vec<(String, i16, i32)> = sqlx::query_as(
        "WITH e AS (UPDATE quotes SET status = 'expired' WHERE zone = ANY($1) AND start_at = $2 AND status = 'open' AND expires_at <= $3 RETURNING zone, level)
         SELECT zone, level, count(*)::int FROM e GROUP BY zone, level ORDER BY zone, level",
    )
    .bind(zones)
    .bind(start)
    .bind(now)
    .fetch_all(&mut *conn)
    .await?;
    release_units(conn, start, &rows).await
}

/// Give back held units: (zone, level, n) of one hour.
async fn release_units(
    conn: &mut PgConnection,
    start: DateTime<Utc>,
    rows: &[(String, i16, i32)],
) -> Result<(), sqlx::Error> {
    for (zone, level, n) in rows {
        if *level > 1 {
            crate::domain::tiers::release_held(conn, zone, start, *level, *n).await?;
        } else {
            sqlx::query("UPDATE slots SET held = held - $3 WHERE zone = $1 AND start_at = $2")
                .bind(zone)
                .bind(start)
                .bind(n)
                .execute(&mut *conn)
                .await?;
        }
    }
    Ok(())
}

/// The other zones' quotes of the route quote that `$1` (a zone quote) belongs to expire, and the
/// route quote with them; returns the units to give back per (zone, level).
///
/// Every quote is found by a key, and its state is tested on the locked row, outside the lookup
/// (as in [`crate::domain::passes`]'s purchase): a lookup that tests `status = 'open'` lets the
/// partial indexes of open quotes qualify, and a cached generic plan made while they look empty
/// scans one of them whole (every open quote of the city) instead of probing the key.
const EXPIRE_REST_OF_ROUTE_SQL: &str = "WITH q AS (
         SELECT route_quote_id FROM quotes WHERE id = $1
     ), r AS (
         UPDATE route_quotes SET status = 'expired'
         WHERE id = (SELECT route_quote_id FROM q) AND status = 'open'
     ), c AS (
         SELECT x.id, x.status FROM quotes x
         WHERE x.route_quote_id = (SELECT route_quote_id FROM q) AND x.id <> $1
         FOR UPDATE
     ), e AS (
         UPDATE quotes SET status = 'expired' FROM c
         WHERE quotes.id = c.id AND c.status = 'open'
         RETURNING quotes.zone, quotes.level
     )
     SELECT zone, level, count(*)::int FROM e GROUP BY zone, level ORDER BY zone, level";

/// The vehicle's open quotes of the zone-hours `$2` at `$3` expire, single quotes and route
/// quotes as a whole (with all their zones' quotes); returns the units to give back per (zone,
/// level). The route quotes' zone quotes are found by their route and their state tested on the
/// locked rows (see [`EXPIRE_REST_OF_ROUTE_SQL`]).
const REPLACE_OPEN_QUOTES_SQL: &str = "WITH hit AS (
         SELECT id, status, route_quote_id FROM quotes
         WHERE vehicle_id = $1 AND zone = ANY($2) AND start_at = $3 AND status = 'open'
         FOR UPDATE
     ), r AS (
         UPDATE route_quotes SET status = 'expired'
         WHERE id IN (SELECT route_quote_id FROM hit) AND status = 'open'
     ), rq AS (
         SELECT x.id, x.status FROM quotes x
         WHERE x.route_quote_id IN (SELECT route_quote_id FROM hit)
         FOR UPDATE
     ), c AS (
         SELECT id, status FROM hit UNION SELECT id, status FROM rq
     ), e AS (
         UPDATE quotes SET status = 'expired' FROM c
         WHERE quotes.id = c.id AND c.status = 'open'
         RETURNING quotes.zone, quotes.level
     )
     SELECT zone, level, count(*)::int FROM e GROUP BY zone, level ORDER BY zone, level";

/// A single quote replaced `quote_id`, one zone of a route quote: the route can no longer be
/// bought whole, so it expires and its other zones' units go back at once (not at its expiry).
pub async fn expire_rest_of_route(
    conn: &mut PgConnection,
    quote_id: Uuid,
    start: DateTime<Utc>,
) -> Result<(), sqlx::Error> {
    let rows: Vec<(String, i16, i32)> = sqlx::query_as(EXPIRE_REST_OF_ROUTE_SQL)
        .bind(quote_id)
        .fetch_all(&mut *conn)
        .await?;
    release_units(conn, start, &rows).await
}

/// A new quote replaces the vehicle's open quotes for the route's zone-hours: single quotes,
/// and route quotes as a whole (all their zones' units go back).
async fn replace_open_quotes(
    conn: &mut PgConnection,
    vehicle_id: Uuid,
    zones: &[String],
    start: DateTime<Utc>,
) -> Result<(), sqlx::Error> {
    let rows: Vec<(String, i16, i32)> = sqlx::query_as(REPLACE_OPEN_QUOTES_SQL)
        .bind(vehicle_id)
        .bind(zones)
        .bind(start)
        .fetch_all(&mut *conn)
        .await?;
    release_units(conn, start, &rows).await
}

/// What one zone of the route offers, read under the slot's lock.
#[derive(sqlx::FromRow)]
struct ZoneOffer {
    zone: String,
    status: Option<crate::domain::SlotStatus>,
    end_at: Option<DateTime<Utc>>,
    room: Option<i32>,
    price_cents: Option<i64>,
    discount_cents: Option<i64>,
    entitled: bool,
}

async fn offers(
    conn: &mut PgConnection,
    zones: &[String],
    start: DateTime<Utc>,
    plate: &str,
    user_id: Uuid,
) -> Result<Vec<ZoneOffer>, sqlx::Error> {
    sqlx::query_as::<_, ZoneOffer>(
        "SELECT z.zone, s.status, s.end_at, (s.capacity - s.granted - s.sold - s.held) AS room, s.price_cents,
                low_income_discount_cents($4, z.zone, s.price_cents) AS discount_cents,
                (EXISTS (SELECT 1 FROM passes p WHERE p.zone = z.zone AND p.start_at = $2 AND p.plate = $3 AND p.status = 'active')
                 OR EXISTS (SELECT 1 FROM granted_levels(z.zone, $2) g WHERE g.plate = $3)) AS entitled
         FROM unnest($1::text[]) WITH ORDINALITY AS z(zone, ord)
         LEFT JOIN slots s ON s.zone = z.zone AND s.start_at = $2
         ORDER BY z.ord",
    )
    .bind(zones)
    .bind(start)
    .bind(plate)
    .bind(user_id)
    .fetch_all(&mut *conn)
    .await
}

fn refusal_of(o: &ZoneOffer, now: DateTime<Utc>) -> Option<ZoneRefusal> {
    match (&o.status, o.end_at, o.room) {
        (None, _, _) => Some(ZoneRefusal::NoSlot),
        (Some(s), _, _) if *s != crate::domain::SlotStatus::Published => {
            Some(ZoneRefusal::NotOnSale)
        }
        (_, Some(end), _) if end <= now => Some(ZoneRefusal::Over),
        _ if o.entitled => Some(ZoneRefusal::Entitled),
        (_, _, Some(room)) if room < 1 => Some(ZoneRefusal::SoldOut),
        _ => None,
    }
}

/// Lock the route's slot rows in zone order and, when every one is on sale, not over, has room
/// and does not already entitle the plate, hold one unit in each (one statement). True when held.
async fn hold_all(
    conn: &mut PgConnection,
    zones: &[String],
    start: DateTime<Utc>,
    now: DateTime<Utc>,
    plate: &str,
) -> Result<bool, sqlx::Error> {
    // FOR NO KEY UPDATE: it queues overlapping routes (and the single-zone statements, which
    // lock with FOR UPDATE) on the slot rows, but not the foreign-key checks of the quote and
    // pass inserts (FOR KEY SHARE), which lock in no particular order.
    let r = sqlx::query(
        "WITH l AS (
             SELECT zone, start_at,
                    (status = 'published' AND end_at > $3 AND sold + held < capacity - granted
                     AND NOT EXISTS (SELECT 1 FROM passes p WHERE p.zone = slots.zone AND p.start_at = $2 AND p.plate = $4 AND p.status = 'active')
                     AND NOT EXISTS (SELECT 1 FROM granted_levels(slots.zone, $2) g WHERE g.plate = $4)) AS ok
             FROM slots WHERE zone = ANY($1) AND start_at = $2 ORDER BY zone FOR NO KEY UPDATE
         ), go AS (
             SELECT count(*) FILTER (WHERE ok) = $5 AS all_ok FROM l
         )
         UPDATE slots s SET held = s.held + 1 FROM l, go
         WHERE go.all_ok AND s.zone = l.zone AND s.start_at = l.start_at",
    )
    .bind(zones)
    .bind(start)
    .bind(now)
    .bind(plate)
    .bind(zones.len() as i64)
    .execute(&mut *conn)
    .await?;
    Ok(r.rows_affected() == zones.len() as u64)
}

/// A driver's route quote request, as sent (parsed by [`create_route_quote`]).
#[derive(Debug, Clone, Copy)]
pub struct RouteAsk<'a> {
    pub user_id: Uuid,
    pub zones: &'a [String],
    pub start: &'a str,
    pub vehicle_id: &'a str,
    /// Only `None` or 1: a route is sold at level 1.
    pub level: Option<i64>,
}

/// Hold one unit in every zone of a route for one of the driver's vehicles, or none, at `now`;
/// the quote expires `ttl_s` seconds later.
pub async fn create_route_quote(
    pool: &PgPool,
    now: DateTime<Utc>,
    ttl_s: i64,
    ask: &RouteAsk<'_>,
) -> Result<RouteQuote, RouteError> {
    let user_id = ask.user_id;
    let zones = parse_zones(ask.zones)?;
    let start = SlotStart::parse(ask.start).map_err(|e| FieldError::new("start", e))?;
    let vehicle_id = Uuid::parse_str(ask.vehicle_id.trim())
        .map_err(|_| FieldError::new("vehicle_id", "expected a UUID"))?;
    if ask.level.is_some_and(|l| l != 1) {
        return Err(FieldError::new("level", "a route is sold at level 1 (standard) only").into());
    }
    let codes: Vec<String> = zones.iter().map(|z| z.to_string()).collect();
    let mut sorted = codes.clone();
    sorted.sort();
    let expires_at = now + Duration::seconds(ttl_s);
    let mut tx = pool.begin().await?;
    let plate = route_vehicle_plate(&mut tx, user_id, vehicle_id).await?;
    check_known_zones(&mut tx, &codes).await?;
    replace_open_quotes(&mut tx, vehicle_id, &sorted, start.at()).await?;
    let route = HeldRoute {
        codes: &codes,
        sorted: &sorted,
        start: start.at(),
        now,
        plate: &plate,
        user_id,
    };
    let offered = hold_route(&mut tx, &route).await?;
    let items = quote_items(&offered);
    let total: i64 = items.iter().map(|i| i.price_cents).sum();
    let discount: i64 = items.iter().map(|i| i.discount_cents).sum();
    let id = Uuid::new_v4();
    insert_route_quote(&mut tx, &route, id, vehicle_id, expires_at, &items, total).await?;
    tx.commit().await?;
    Ok(RouteQuote {
        id,
        zones: codes,
        start: start.at(),
        end: start.end(),
        vehicle_id,
        plate,
        items,
        total_cents: total,
        discount_cents: discount,
        expires_at,
    })
}

/// The plate of the driver's vehicle (else `UnknownVehicle`).
async fn route_vehicle_plate(
    tx: &mut PgConnection,
    user_id: Uuid,
    vehicle_id: Uuid,
) -> Result<String, RouteError> {
    // A hold commits without waiting for the WAL flush, as single quotes do (`QUOTE_SQL`): a hold
    // lost in a crash is a quote that never existed, its units gone with it.
    let plate: Option<(String, String)> = sqlx::query_as(
        "SELECT plate, set_config('synchronous_commit', 'off', true) FROM vehicles WHERE id = $1 AND user_id = $2 AND removed_at IS NULL",
    )
    .bind(vehicle_id)
    .bind(user_id)
    .fetch_optional(&mut *tx)
    .await?;
    let Some((plate, _)) = plate else {
        return Err(RouteError::UnknownVehicle);
    };
    Ok(plate)
}

/// Every zone of the route exists (else a refusal naming the unknown ones).
async fn check_known_zones(tx: &mut PgConnection, codes: &[String]) -> Result<(), RouteError> {
    let known: Vec<String> = sqlx::query_scalar("SELECT code FROM zones WHERE code = ANY($1)")
        .bind(codes)
        .fetch_all(&mut *tx)
        .await?;
    let unknown: Vec<String> = codes
        .iter()
        .filter(|c| !known.contains(c))
        .cloned()
        .collect();
    if !unknown.is_empty() {
        return Err(RouteError::Zones {
            refusal: ZoneRefusal::Unknown,
            detail: format!("zones: no such zone(s): {}", list(&unknown)),
            zones: unknown,
        });
    }
    Ok(())
}

/// The route being held: its zones in the driver's order and sorted, its hour, the instant, the
/// plate and the driver.
struct HeldRoute<'a> {
    codes: &'a [String],
    sorted: &'a [String],
    start: DateTime<Utc>,
    now: DateTime<Utc>,
    plate: &'a str,
    user_id: Uuid,
}

/// Hold one unit in every zone (after giving back expired quotes' units when only room is
/// missing), and read the offers of the held units; else the refusal naming the zones.
async fn hold_route(
    tx: &mut PgConnection,
    r: &HeldRoute<'_>,
) -> Result<Vec<ZoneOffer>, RouteError> {
    let (start, now) = (r.start, r.now);
    // The common case in one statement: every slot locked (in zone order) and, when all have
    // room, one unit held in each. Otherwise say why, after giving back expired quotes' units.
    let mut held = hold_all(tx, r.sorted, start, now, r.plate).await?;
    if !held {
        let offered = offers(tx, r.codes, start, r.plate, r.user_id).await?;
        let only_full = offered
            .iter()
            .all(|o| matches!(refusal_of(o, now), None | Some(ZoneRefusal::SoldOut)));
        if only_full {
            release_expired_in(tx, r.sorted, start, now).await?;
            held = hold_all(tx, r.sorted, start, now, r.plate).await?;
        }
    }
    // The prices (and discounts) of the held units: the slot rows are locked by this transaction.
    let offered = offers(tx, r.codes, start, r.plate, r.user_id).await?;
    if !held {
        let refused: Vec<(String, ZoneRefusal)> = offered
            .iter()
            .filter_map(|o| refusal_of(o, now).map(|z| (o.zone.clone(), z)))
            .collect();
        if refused.is_empty() {
            return Err(RouteError::Concurrent);
        }
        // Dropping the transaction rolls back the replaced quotes too: a refusal changes nothing.
        return Err(zones_refusal("the route cannot be held", &refused));
    }
    Ok(offered)
}

/// The items of a held route, from its offers.
fn quote_items(offered: &[ZoneOffer]) -> Vec<RouteQuoteItem> {
    offered
        .iter()
        .map(|o| {
            let list = o.price_cents.unwrap_or(0);
            let discount = o.discount_cents.unwrap_or(0);
            RouteQuoteItem {
                zone: o.zone.clone(),
                price_cents: list - discount,
                discount_cents: discount,
                held: true,
            }
        })
        .collect()
}

/// Store the route quote and its zones' quotes (a concurrent quote of the vehicle: `Concurrent`).
async fn insert_route_quote(
    tx: &mut PgConnection,
    route: &HeldRoute<'_>,
    id: Uuid,
    vehicle_id: Uuid,
    expires_at: DateTime<Utc>,
    items: &[RouteQuoteItem],
    total: i64,
) -> Result<(), RouteError> {
    let ids: Vec<Uuid> = items.iter().map(|_| Uuid::new_v4()).collect();
    let prices: Vec<i64> = items.iter().map(|i| i.price_cents).collect();
    let discounts: Vec<i64> = items.iter().map(|i| i.discount_cents).collect();
    let r = sqlx::query(
        "WITH rq AS (
             INSERT INTO route_quotes (id, user_id, vehicle_id, start_at, zones, total_cents, status, created_at, expires_at)
             VALUES ($6, $1, $2, $3, $8, $11, 'open', $4, $5) RETURNING id
         )
         INSERT INTO quotes (id, user_id, vehicle_id, zone, start_at, price_cents, discount_cents, status, created_at, expires_at, level, route_quote_id)
         SELECT i.id, $1, $2, i.zone, $3, i.price, i.discount, 'open', $4, $5, 1, rq.id
         FROM unnest($7::uuid[], $8::text[], $9::bigint[], $10::bigint[]) AS i(id, zone, price, discount), rq",
    )
    .bind(route.user_id)
    .bind(vehicle_id)
    .bind(route.start)
    .bind(route.now)
    .bind(expires_at)
    .bind(id)
    .bind(&ids)
    .bind(route.codes)
    .bind(&prices)
    .bind(&discounts)
    .bind(total)
    .execute(&mut *tx)
    .await;
    match r {
        Ok(_) => Ok(()),
        Err(e) if is_unique_violation(&e, Some("quotes_one_open_per_vehicle_uq")) => {
            Err(RouteError::Concurrent)
        }
        Err(e) => Err(e.into()),
    }
}

/// The Idempotency-Key's request hash of a purchase (the same as a single purchase's: the quote id).
fn request_hash(quote_id: Uuid) -> Vec<u8> {
    Sha256::digest(quote_id.as_bytes()).to_vec()
}

/// A stored response body is a route's (a single pass's has no `route_id` at its top).
pub fn is_receipt(body: &serde_json::Value) -> bool {
    body.get("route_id").is_some() && body.get("passes").is_some()
}

/// A stored or fresh receipt, always serialized by [`RouteReceipt`], so that a replay returns the
/// same bytes as the first response.
pub fn canonical_receipt(body: serde_json::Value) -> Result<serde_json::Value, RouteError> {
    let internal = |e: serde_json::Error| RouteError::Internal(format!("stored route body: {e}"));
    let r: RouteReceipt = serde_json::from_value(body).map_err(internal)?;
    serde_json::to_value(&r).map_err(internal)
}

/// The route quote's row, read under its lock.
#[derive(sqlx::FromRow)]
struct RouteQuoteRow {
    vehicle_id: Uuid,
    start_at: DateTime<Utc>,
    zones: Vec<String>,
    total_cents: i64,
    status: crate::domain::QuoteStatus,
    expires_at: DateTime<Utc>,
    plate: String,
    vehicle_removed: bool,
}

/// Buy a route quote of the driver's: every zone's pass or none, one ledger transaction, the
/// response stored under the Idempotency-Key. `Ok(None)`: no route quote of this driver has
/// this id (the caller answers 404). `Ok(Some((body, replayed)))`: the receipt.
pub async fn purchase(
    pool: &PgPool,
    feed_cache: &FeedCache,
    now: DateTime<Utc>,
    user_id: Uuid,
    key: &str,
    quote_id: Uuid,
) -> Result<Option<(serde_json::Value, bool)>, RouteError> {
    let mut tx = pool.begin().await?;
    let Some(rq) = lock_route_quote(&mut tx, user_id, quote_id).await? else {
        return Ok(None);
    };
    if let Some(body) = stored_receipt(&mut tx, user_id, key, quote_id).await? {
        return Ok(Some((body, true)));
    }
    check_buyable(&rq, now)?;
    let quote_ids = use_zone_quotes(&mut tx, quote_id, &rq).await?;
    let tx_id = post_route_payment(&mut tx, user_id, quote_id, &rq, now).await?;
    let bought = RouteBuy {
        user_id,
        quote_id,
        tx_id,
        now,
    };
    let Some(passes) = insert_route_passes(&mut tx, &bought, &rq, &quote_ids).await? else {
        drop(tx);
        return Err(entitled_refusal(pool, &rq).await?);
    };
    let receipt = receipt_of(quote_id, &rq.zones, passes)?;
    let body = serde_json::to_value(&receipt)
        .map_err(|e| RouteError::Internal(format!("route body: {e}")))?;
    store_receipt(&mut tx, user_id, key, quote_id, &body, now).await?;
    sell_held_units(&mut tx, &rq, now).await?;
    tx.commit().await?;
    for z in &rq.zones {
        feed_cache.invalidate(z, rq.start_at);
    }
    Ok(Some((canonical_receipt(body)?, false)))
}

/// The driver's route quote, locked (`None`: no route quote of this driver has this id).
async fn lock_route_quote(
    tx: &mut PgConnection,
    user_id: Uuid,
    quote_id: Uuid,
) -> Result<Option<RouteQuoteRow>, sqlx::Error> {
    sqlx::query_as(
        "SELECT r.vehicle_id, r.start_at, r.zones, r.total_cents, r.status, r.expires_at, v.plate, v.removed_at IS NOT NULL AS vehicle_removed
         FROM route_quotes r JOIN vehicles v ON v.id = r.vehicle_id
         WHERE r.id = $1 AND r.user_id = $2 FOR UPDATE OF r",
    )
    .bind(quote_id)
    .bind(user_id)
    .fetch_optional(&mut *tx)
    .await
}

/// The receipt stored under the key, to replay (another request's under this key: `KeyReused`).
async fn stored_receipt(
    tx: &mut PgConnection,
    user_id: Uuid,
    key: &str,
    quote_id: Uuid,
) -> Result<Option<serde_json::Value>, RouteError> {
    // A concurrent request with this key may have bought it while this one waited on the lock.
    let stored: Option<(Vec<u8>, serde_json::Value)> = sqlx::query_as(
        "SELECT request_hash, response_body FROM idempotency_keys WHERE user_id = $1 AND key = $2",
    )
    .bind(user_id)
    .bind(key)
    .fetch_optional(&mut *tx)
    .await?;
    match stored {
        Some((hash, body)) => {
            if hash != request_hash(quote_id) || !is_receipt(&body) {
                return Err(RouteError::KeyReused);
            }
            Ok(Some(canonical_receipt(body)?))
        }
        None => Ok(None),
    }
}

/// The route quote is open, unexpired, and its vehicle still the driver's.
fn check_buyable(rq: &RouteQuoteRow, now: DateTime<Utc>) -> Result<(), RouteError> {
    match rq.status {
        QuoteStatus::Used => Err(RouteError::QuoteUsed),
        QuoteStatus::Expired => Err(RouteError::QuoteExpired),
        _ if rq.expires_at <= now => Err(RouteError::QuoteExpired),
        _ if rq.vehicle_removed => Err(RouteError::VehicleRemoved),
        _ => Ok(()),
    }
}

/// Lock the route's zone quotes (all still open, else the route is gone) and mark them and the
/// route quote used: the zone quotes' ids, in zone order.
async fn use_zone_quotes(
    tx: &mut PgConnection,
    quote_id: Uuid,
    rq: &RouteQuoteRow,
) -> Result<Vec<Uuid>, RouteError> {
    let items: Vec<(Uuid, String, QuoteStatus)> = sqlx::query_as(
        "SELECT id, zone, status FROM quotes WHERE route_quote_id = $1 ORDER BY zone FOR UPDATE",
    )
    .bind(quote_id)
    .fetch_all(&mut *tx)
    .await?;
    // A zone's quote replaced by a newer quote of the vehicle (or swept): the route is gone.
    if items.len() != rq.zones.len() || items.iter().any(|i| i.2 != QuoteStatus::Open) {
        return Err(RouteError::QuoteExpired);
    }
    sqlx::query(
        "WITH q AS (UPDATE quotes SET status = 'used' WHERE route_quote_id = $1)
         UPDATE route_quotes SET status = 'used' WHERE id = $1",
    )
    .bind(quote_id)
    .execute(&mut *tx)
    .await?;
    Ok(items.into_iter().map(|i| i.0).collect())
}

/// The route's one ledger transaction (kind `purchase`, the reference the route id): the wallet
/// debited the total and city revenue credited, or no entries for free passes.
async fn post_route_payment(
    tx: &mut PgConnection,
    user_id: Uuid,
    quote_id: Uuid,
    rq: &RouteQuoteRow,
    now: DateTime<Utc>,
) -> Result<Uuid, RouteError> {
    let memo = format!(
        "route {} {} plate {}",
        rq.zones.join("+"),
        rq.start_at.format("%Y-%m-%d %H:00"),
        rq.plate
    );
    let reference = quote_id.to_string();
    if rq.total_cents > 0 {
        return Ok(ledger::post(
            tx,
            TxKind::Purchase,
            &memo,
            Some(&reference),
            now,
            &[
                (Account::Wallet(user_id), -rq.total_cents),
                (Account::System(SystemAccount::CityRevenue), rq.total_cents),
            ],
        )
        .await?);
    }
    // Free passes: a transaction without entries, as a single free purchase records.
    let id = Uuid::new_v4();
    sqlx::query("INSERT INTO ledger_transactions (id, kind, memo, reference, created_at) VALUES ($1, 'purchase', $2, $3, $4)")
        .bind(id)
        .bind(&memo)
        .bind(&reference)
        .bind(now)
        .execute(&mut *tx)
        .await?;
    Ok(id)
}

/// A route purchase in progress: the driver, the route (its quote's id), its ledger transaction
/// and the instant.
struct RouteBuy {
    user_id: Uuid,
    quote_id: Uuid,
    tx_id: Uuid,
    now: DateTime<Utc>,
}

/// Insert the route's passes, one per zone quote; `None` when the plate already holds a pass
/// of one of the zone-hours (the one-active-pass-per-plate index).
async fn insert_route_passes(
    tx: &mut PgConnection,
    b: &RouteBuy,
    rq: &RouteQuoteRow,
    quote_ids: &[Uuid],
) -> Result<Option<Vec<RoutePass>>, sqlx::Error> {
    let pass_ids: Vec<Uuid> = quote_ids.iter().map(|_| Uuid::new_v4()).collect();
    let inserted = sqlx::query_as::<_, RoutePass>(&format!(
        "INSERT INTO passes (id, user_id, vehicle_id, plate, zone, start_at, end_at, price_cents, discount_cents, status, quote_id, purchase_transaction, created_at, level, route_id)
         SELECT i.pass_id, $1, $2, $3, q.zone, q.start_at, q.start_at + interval '1 hour', q.price_cents, q.discount_cents, 'active', q.id, $4, $5, 1, $6
         FROM unnest($7::uuid[], $8::uuid[]) AS i(pass_id, quote_id) JOIN quotes q ON q.id = i.quote_id
         RETURNING {ROUTE_PASS_COLS}"
    ))
    .bind(b.user_id)
    .bind(rq.vehicle_id)
    .bind(&rq.plate)
    .bind(b.tx_id)
    .bind(b.now)
    .bind(b.quote_id)
    .bind(&pass_ids)
    .bind(quote_ids)
    .fetch_all(&mut *tx)
    .await;
    match inserted {
        Ok(p) => Ok(Some(p)),
        Err(e) if is_unique_violation(&e, Some("passes_one_active_per_plate_uq")) => Ok(None),
        Err(e) => Err(e),
    }
}

/// The refusal of a route whose plate already holds passes of some of its zone-hours (read
/// after the purchase's transaction was rolled back), naming those zones.
async fn entitled_refusal(pool: &PgPool, rq: &RouteQuoteRow) -> Result<RouteError, sqlx::Error> {
    let zones: Vec<String> = sqlx::query_scalar(
        "SELECT zone FROM passes WHERE plate = $1 AND start_at = $2 AND zone = ANY($3) AND status = 'active' ORDER BY zone",
    )
    .bind(&rq.plate)
    .bind(rq.start_at)
    .bind(&rq.zones)
    .fetch_all(pool)
    .await?;
    let refused: Vec<(String, ZoneRefusal)> = zones
        .into_iter()
        .map(|z| (z, ZoneRefusal::Entitled))
        .collect();
    Ok(zones_refusal("the route cannot be bought", &refused))
}

/// Store the receipt under the Idempotency-Key.
async fn store_receipt(
    tx: &mut PgConnection,
    user_id: Uuid,
    key: &str,
    quote_id: Uuid,
    body: &serde_json::Value,
    now: DateTime<Utc>,
) -> Result<(), RouteError> {
    let r = sqlx::query("INSERT INTO idempotency_keys (user_id, key, request_hash, status_code, response_body, created_at) VALUES ($1, $2, $3, 201, $4, $5)")
        .bind(user_id)
        .bind(key)
        .bind(request_hash(quote_id))
        .bind(body)
        .bind(now)
        .execute(&mut *tx)
        .await;
    match r {
        Ok(_) => Ok(()),
        // The key was stored meanwhile with another request (with this one, the lock above
        // would have made this request wait and replay).
        Err(e) if is_unique_violation(&e, Some("idempotency_keys_pkey")) => {
            Err(RouteError::KeyReused)
        }
        Err(e) => Err(e.into()),
    }
}

/// Last, so that the slot rows stay locked for one statement and the commit: the held units
/// become sold units in every zone still on sale, in zone order, or in none (a refusal naming
/// the zones no longer on sale).
async fn sell_held_units(
    tx: &mut PgConnection,
    rq: &RouteQuoteRow,
    now: DateTime<Utc>,
) -> Result<(), RouteError> {
    let mut sorted = rq.zones.clone();
    sorted.sort();
    let sold = sqlx::query(
        "WITH l AS (
             SELECT zone, start_at, (status = 'published' AND end_at > $3) AS ok
             FROM slots WHERE zone = ANY($1) AND start_at = $2 ORDER BY zone FOR NO KEY UPDATE
         ), go AS (
             SELECT count(*) FILTER (WHERE ok) = $4 AS all_ok FROM l
         )
         UPDATE slots s SET sold = s.sold + 1, held = s.held - 1 FROM l, go
         WHERE go.all_ok AND s.zone = l.zone AND s.start_at = l.start_at",
    )
    .bind(&sorted)
    .bind(rq.start_at)
    .bind(now)
    .bind(sorted.len() as i64)
    .execute(&mut *tx)
    .await?;
    if sold.rows_affected() == sorted.len() as u64 {
        return Ok(());
    }
    let on_sale: Vec<String> = sqlx::query_scalar(
        "SELECT zone FROM slots WHERE zone = ANY($1) AND start_at = $2 AND status = 'published' AND end_at > $3",
    )
    .bind(&sorted)
    .bind(rq.start_at)
    .bind(now)
    .fetch_all(&mut *tx)
    .await?;
    let off: Vec<(String, ZoneRefusal)> = rq
        .zones
        .iter()
        .filter(|z| !on_sale.contains(z))
        .map(|z| (z.clone(), ZoneRefusal::NotOnSale))
        .collect();
    Err(zones_refusal("the route is no longer on sale", &off))
}

/// The receipt of a route from its pass rows, in the route's zone order.
fn receipt_of(
    route_id: Uuid,
    zones: &[String],
    mut passes: Vec<RoutePass>,
) -> Result<RouteReceipt, RouteError> {
    passes.sort_by_key(|p| {
        zones
            .iter()
            .position(|z| z == &p.zone)
            .unwrap_or(usize::MAX)
    });
    let first = passes
        .first()
        .ok_or_else(|| RouteError::Internal("a route without passes".into()))?;
    Ok(RouteReceipt {
        route_id,
        start: first.start,
        end: first.end,
        vehicle_id: first.vehicle_id,
        plate: first.plate.clone(),
        total_cents: passes.iter().map(|p| p.price_cents).sum(),
        discount_cents: passes.iter().map(|p| p.discount_cents).sum(),
        passes,
    })
}

/// The driver's route: its passes (404 for another driver's or an unknown id).
pub async fn get_route(
    pool: &PgPool,
    user_id: Uuid,
    route_id: Uuid,
) -> Result<RouteReceipt, RouteError> {
    let zones: Option<Vec<String>> =
        sqlx::query_scalar("SELECT zones FROM route_quotes WHERE id = $1 AND user_id = $2")
            .bind(route_id)
            .bind(user_id)
            .fetch_optional(pool)
            .await?;
    let zones = zones.ok_or(RouteError::UnknownRoute)?;
    let passes = sqlx::query_as::<_, RoutePass>(&format!(
        "SELECT {ROUTE_PASS_COLS} FROM passes WHERE route_id = $1 AND user_id = $2"
    ))
    .bind(route_id)
    .bind(user_id)
    .fetch_all(pool)
    .await?;
    if passes.is_empty() {
        return Err(RouteError::UnknownRoute);
    }
    receipt_of(route_id, &zones, passes)
}

/// Cancel every pass of a route before its hour (`now`) and refund the total in one ledger
/// transaction.
pub async fn cancel_route(
    pool: &PgPool,
    feed_cache: &FeedCache,
    now: DateTime<Utc>,
    user_id: Uuid,
    route_id: Uuid,
) -> Result<RouteReceipt, RouteError> {
    let mut tx = pool.begin().await?;
    let passes: Vec<(String, DateTime<Utc>, PassStatus, i64, String)> = sqlx::query_as(
        "SELECT zone, start_at, status, price_cents, plate FROM passes WHERE route_id = $1 AND user_id = $2 ORDER BY zone FOR UPDATE",
    )
    .bind(route_id)
    .bind(user_id)
    .fetch_all(&mut *tx)
    .await?;
    let active: Vec<&(String, DateTime<Utc>, PassStatus, i64, String)> = passes
        .iter()
        .filter(|p| p.2 == PassStatus::Active)
        .collect();
    let Some(first) = passes.first() else {
        return Err(RouteError::UnknownRoute);
    };
    if active.is_empty() {
        return Err(RouteError::AlreadyCancelled);
    }
    let start = first.1;
    if start <= now {
        return Err(RouteError::SlotStarted);
    }
    let zones: Vec<String> = active.iter().map(|p| p.0.clone()).collect();
    let total: i64 = active.iter().map(|p| p.3).sum();
    let memo = format!(
        "refund route {} {} plate {}",
        zones.join("+"),
        start.format("%Y-%m-%d %H:00"),
        first.4
    );
    let refund =
        ledger::refund_purchase(&mut tx, user_id, total, &memo, &route_id.to_string(), now).await?;
    sqlx::query(
        "SELECT 1 FROM slots WHERE zone = ANY($1) AND start_at = $2 ORDER BY zone FOR NO KEY UPDATE",
    )
    .bind(&zones)
    .bind(start)
    .execute(&mut *tx)
    .await?;
    sqlx::query("UPDATE slots SET sold = sold - 1 WHERE zone = ANY($1) AND start_at = $2")
        .bind(&zones)
        .bind(start)
        .execute(&mut *tx)
        .await?;
    sqlx::query("UPDATE passes SET status = 'cancelled', cancelled_at = $2, refund_transaction = $3 WHERE route_id = $1 AND status = 'active'")
        .bind(route_id)
        .bind(now)
        .bind(refund)
        .execute(&mut *tx)
        .await?;
    tx.commit().await?;
    for z in &zones {
        feed_cache.invalidate(z, start);
    }
    get_route(pool, user_id, route_id).await
}

/// When a pass belongs to a route, cancel the whole route (`passes::cancel` calls this first):
/// `Ok(false)` for a pass of one zone (or no pass of this driver), which the caller cancels.
pub async fn cancel_route_of_pass(
    pool: &PgPool,
    feed_cache: &FeedCache,
    now: DateTime<Utc>,
    user_id: Uuid,
    pass_id: Uuid,
) -> Result<bool, RouteError> {
    let route: Option<Option<Uuid>> =
        sqlx::query_scalar("SELECT route_id FROM passes WHERE id = $1 AND user_id = $2")
            .bind(pass_id)
            .bind(user_id)
            .fetch_optional(pool)
            .await?;
    match route.flatten() {
        Some(route_id) => {
            cancel_route(pool, feed_cache, now, user_id, route_id).await?;
            Ok(true)
        }
        None => Ok(false),
    }
}

#[cfg(test)]
mod tests {
    /// Index scans of `quotes` in `plan` that have no index condition (they read the whole
    /// index), and sequential scans of it.
    fn whole_scans_of_quotes(plan: &str) -> Vec<String> {
        let lines: Vec<&str> = plan.lines().collect();
        let mut whole = Vec::new();
        for (i, l) in lines.iter().enumerate() {
            let scan = l.contains("Index Scan using") || l.contains("Index Only Scan using");
            let of_quotes = l.contains(" on quotes ");
            let cond = lines
                .get(i + 1)
                .is_some_and(|n| n.trim_start().starts_with("Index Cond:"));
            if of_quotes && ((scan && !cond) || l.contains("Seq Scan on quotes")) {
                whole.push(l.trim().to_string());
            }
        }
        whole
    }

    /// The cached generic plans of the statements that expire a route's quotes find every quote
    /// by a key: the route's other quotes by their route, the rest by their primary key, and
    /// never a whole scan of a partial index of open quotes. (With the quotes' state tested in
    /// the lookups, the plans made while open quotes look empty scanned
    /// `quotes_one_open_per_vehicle_uq` whole, and found the replaced quote's route by scanning
    /// `quotes_route_idx` whole.)
    #[tokio::test]
    async fn the_cached_route_expiry_plans_find_each_quote_by_a_key() {
        let url = crate::testing::fresh_database().await;
        let pool = crate::infra::db::pool(&url, 2).unwrap();
        crate::testing::quotes_that_look_closed(&pool).await;
        for (sql, types, args) in [
            (super::EXPIRE_REST_OF_ROUTE_SQL, "uuid", "gen_random_uuid()"),
            (
                super::REPLACE_OPEN_QUOTES_SQL,
                "uuid, text[], timestamptz",
                "gen_random_uuid(), '{PLAN}', now()",
            ),
        ] {
            let plan = crate::testing::generic_plan(&pool, types, sql, args).await;
            assert_eq!(whole_scans_of_quotes(&plan), Vec::<String>::new(), "{plan}");
            assert!(!plan.contains("quotes_open_idx"), "{plan}");
            assert!(
                plan.contains("Index Scan using quotes_pkey on quotes"),
                "{plan}"
            );
        }
    }
}
