//! Quotes: a price locked and one unit of a slot held for `PP_QUOTE_TTL_S` seconds.

use chrono::{DateTime, Duration, Utc};
use serde::{Deserialize, Serialize};
use sqlx::{PgConnection, PgPool};
use uuid::Uuid;

use crate::domain::{FieldError, SlotStart, SlotStatus, ZoneCode};
use crate::infra::db::is_unique_violation;

#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema)]
pub struct Quote {
    pub id: Uuid,
    pub zone: String,
    pub start: DateTime<Utc>,
    pub end: DateTime<Utc>,
    pub vehicle_id: Uuid,
    pub plate: String,
    /// What the driver pays (the slot's price less a low-income discount).
    pub price_cents: i64,
    /// The low-income discount on the slot's price (0 for most drivers; see `low_income`).
    #[serde(default)]
    pub discount_cents: i64,
    pub expires_at: DateTime<Utc>,
    /// 1 = standard, 2 = express.
    pub level: u8,
}

/// Expire open quotes past their time and give their held units back (one slot, or all).
pub async fn release_expired(
    conn: &mut PgConnection,
    slot: Option<(&ZoneCode, SlotStart)>,
    now: DateTime<Utc>,
) -> Result<u64, sqlx::Error> {
    let rows: Vec<(String, DateTime<Utc>, i32, i16)> = match slot {
        Some((z, s)) => {
            sqlx::query_as(
                "WITH e AS (UPDATE quotes SET status = 'expired' WHERE zone = $1 AND start_at = $2 AND status = 'open' AND expires_at <= $3 RETURNING zone, start_at, level)
                 SELECT zone, start_at, count(*)::int AS n, level FROM e GROUP BY zone, start_at, level",
            )
            .bind(z.as_str())
            .bind(s.at())
            .bind(now)
            .fetch_all(&mut *conn)
            .await?
        }
        None => {
            sqlx::query_as(
                "WITH e AS (UPDATE quotes SET status = 'expired' WHERE status = 'open' AND expires_at <= $1 RETURNING zone, start_at, level)
                 SELECT zone, start_at, count(*)::int AS n, level FROM e GROUP BY zone, start_at, level ORDER BY zone, start_at, level",
            )
            .bind(now)
            .fetch_all(&mut *conn)
            .await?
        }
    };
    let mut total = 0;
    for (zone, start_at, n, level) in rows {
        total += n as u64;
        if level > 1 {
            crate::domain::tiers::release_held(conn, &zone, start_at, level, n).await?;
            continue;
        }
        sqlx::query("UPDATE slots SET held = held - $3 WHERE zone = $1 AND start_at = $2")
            .bind(zone)
            .bind(start_at)
            .bind(n)
            .execute(&mut *conn)
            .await?;
    }
    Ok(total)
}

/// Quotes for many vehicles of one slot in one statement (one round trip). `$1` vehicles,
/// `$2` their drivers, `$3` the new quote ids, `$4` zone, `$5` start, `$6` now, `$7` expiry.
///
/// A request is eligible when the vehicle is its driver's and has no active pass, no authority
/// grant and no open quote for the slot; the room is `capacity - granted - sold - held`. The slot row is locked, and the first eligible requests (in the order
/// given) up to the room left are held: one unit each, one quote each, at the slot's price.
/// Returns the position (1-based) and plate of each request that got a quote.
///
/// The statement commits without waiting for the WAL flush (`synchronous_commit = off` for this
/// transaction only): a crash can lose at most the last fraction of a second of holds, and a lost
/// hold is a quote that never existed, its held unit gone with it (same transaction). A quote that
/// is bought is always durable: the purchase commits synchronously, which flushes the WAL up to
/// and past the quote's commit record.
const QUOTE_SQL: &str = "
WITH r AS (
    SELECT * FROM unnest($1::uuid[], $2::uuid[], $3::uuid[]) WITH ORDINALITY AS r(vehicle_id, user_id, quote_id, ord)
), ok AS (
    -- A vehicle named twice counts once (its first request).
    SELECT DISTINCT ON (r.vehicle_id) r.ord, r.vehicle_id, r.user_id, r.quote_id, v.plate
    FROM r JOIN vehicles v ON v.id = r.vehicle_id AND v.user_id = r.user_id AND v.removed_at IS NULL
    WHERE NOT EXISTS (SELECT 1 FROM passes p WHERE p.zone = $4 AND p.start_at = $5 AND p.plate = v.plate AND p.status = 'active')
      AND NOT EXISTS (SELECT 1 FROM quotes q WHERE q.vehicle_id = v.id AND q.zone = $4 AND q.start_at = $5 AND q.status = 'open')
      -- A granted plate is already entitled (an authority grant, see the grants module).
      AND NOT EXISTS (SELECT 1 FROM granted_levels($4, $5) g WHERE g.plate = v.plate)
    ORDER BY r.vehicle_id, r.ord
), room AS (
    SELECT greatest(capacity - granted - sold - held, 0) AS room FROM slots
    WHERE zone = $4 AND start_at = $5 AND status = 'published' AND end_at > $6
    FOR UPDATE
), pick AS (
    SELECT ok.* FROM ok ORDER BY ok.ord LIMIT COALESCE((SELECT room FROM room), 0)
), s AS (
    UPDATE slots SET held = held + (SELECT count(*) FROM pick)
    WHERE zone = $4 AND start_at = $5 AND status = 'published' AND end_at > $6
      AND EXISTS (SELECT 1 FROM pick) AND sold + held + (SELECT count(*) FROM pick) <= capacity - granted
    RETURNING price_cents
), priced AS MATERIALIZED (
    -- The discount once per quote. Most drivers are not verified low-income: that test (the
    -- rule's own first one) is an index probe here, so they skip the call.
    SELECT pick.*, s.price_cents AS list_cents,
           CASE WHEN u.low_income_verified_at IS NULL THEN 0
                ELSE low_income_discount_cents(pick.user_id, $4, s.price_cents) END AS discount_cents
    FROM pick CROSS JOIN s
    LEFT JOIN LATERAL (SELECT u.low_income_verified_at FROM users u WHERE u.id = pick.user_id LIMIT 1) u ON true
), i AS (
    INSERT INTO quotes (id, user_id, vehicle_id, zone, start_at, price_cents, discount_cents, status, created_at, expires_at)
    SELECT quote_id, user_id, vehicle_id, $4, $5, list_cents - discount_cents, discount_cents, 'open', $6, $7
    FROM priced
)
SELECT ord, plate, list_cents AS price_cents, discount_cents,
       set_config('synchronous_commit', 'off', true) AS async_commit
FROM priced";

/// Hold one unit of a slot for each of many (driver, vehicle) requests, first come first served,
/// in one statement (the simulated day's drivers of a zone-hour, or one driver through
/// [`create_quote`]). Returns, for each request, its quote, or `None` when the request was not
/// eligible (see [`QUOTE_SQL`]) or the slot had no room left for it. The quotes expire
/// `ttl_s` seconds after `now` (`PP_QUOTE_TTL_S`).
pub async fn hold_many(
    pool: &PgPool,
    zone: &ZoneCode,
    start: SlotStart,
    requests: &[(Uuid, Uuid)],
    now: DateTime<Utc>,
    ttl_s: i64,
) -> Result<Vec<Option<Quote>>, sqlx::Error> {
    let expires_at = now + Duration::seconds(ttl_s);
    let vehicles: Vec<Uuid> = requests.iter().map(|r| r.1).collect();
    let users: Vec<Uuid> = requests.iter().map(|r| r.0).collect();
    let ids: Vec<Uuid> = requests.iter().map(|_| Uuid::now_v7()).collect();
    let rows: Vec<(i64, String, i64, i64, String)> = sqlx::query_as(QUOTE_SQL)
        .bind(&vehicles)
        .bind(&users)
        .bind(&ids)
        .bind(zone.as_str())
        .bind(start.at())
        .bind(now)
        .bind(expires_at)
        .fetch_all(pool)
        .await?;
    let mut out: Vec<Option<Quote>> = vec![None; requests.len()];
    for (ord, plate, list_price, discount_cents, _async_commit) in rows {
        let i = ord as usize - 1;
        out[i] = Some(Quote {
            id: ids[i],
            zone: zone.to_string(),
            start: start.at(),
            end: start.end(),
            vehicle_id: vehicles[i],
            plate,
            price_cents: list_price - discount_cents,
            discount_cents,
            expires_at,
            level: 1,
        });
    }
    Ok(out)
}

/// Why a quote was refused (the HTTP mapping is in [`crate::api::problems`]).
#[derive(Debug, thiserror::Error)]
pub enum QuoteError {
    /// A field of the request does not parse, or a level not sold (names the field).
    #[error(transparent)]
    Invalid(#[from] FieldError),
    #[error("no such vehicle on your account")]
    UnknownVehicle,
    #[error("plate {0} is already entitled for this zone and hour (a pass or an authority grant)")]
    AlreadyEntitled(String),
    #[error("no slot for this zone and hour")]
    NoSlot,
    #[error("this slot is not on sale")]
    NotOnSale,
    #[error("this hour is over")]
    SlotOver,
    #[error("this zone-hour is sold out")]
    SoldOut,
    #[error(transparent)]
    Db(#[from] sqlx::Error),
}

/// Create a quote for one of the driver's vehicles (shared by the API, the pages and the simulated
/// day), at `now`, expiring `ttl_s` seconds later.
pub async fn create_quote(
    pool: &PgPool,
    now: DateTime<Utc>,
    ttl_s: i64,
    user_id: Uuid,
    zone: &str,
    start: &str,
    vehicle_id: &str,
) -> Result<Quote, QuoteError> {
    let ask = QuoteAsk {
        user_id,
        zone,
        start,
        vehicle_id,
        level: None,
    };
    create_quote_at_level(pool, now, ttl_s, &ask).await
}

/// A driver's quote request, as sent (parsed by [`create_quote_at_level`]).
#[derive(Debug, Clone, Copy)]
pub struct QuoteAsk<'a> {
    pub user_id: Uuid,
    pub zone: &'a str,
    pub start: &'a str,
    pub vehicle_id: &'a str,
    /// `None` or 1 standard, 2 express.
    pub level: Option<i64>,
}

/// [`create_quote`] for a level: `None` or 1 standard, 2 express (see `tiers`); any other level,
/// or one the zone-hour does not sell, is refused naming `level`.
pub async fn create_quote_at_level(
    pool: &PgPool,
    now: DateTime<Utc>,
    ttl_s: i64,
    ask: &QuoteAsk<'_>,
) -> Result<Quote, QuoteError> {
    let user_id = ask.user_id;
    let zone = ZoneCode::parse(ask.zone).map_err(|e| FieldError::new("zone", e))?;
    let start = SlotStart::parse(ask.start).map_err(|e| FieldError::new("start", e))?;
    let vehicle_id = Uuid::parse_str(ask.vehicle_id.trim())
        .map_err(|_| FieldError::new("vehicle_id", "expected a UUID"))?;
    let level =
        crate::domain::tiers::parse_level(ask.level).map_err(|e| FieldError::new("level", e))?;
    let expires_at = now + Duration::seconds(ttl_s);
    if level > 1 {
        let held = Held {
            user_id,
            vehicle_id,
            zone,
            start,
            now,
            expires_at,
        };
        return create_level_quote(pool, held, level).await;
    }
    // The common case in one statement: the vehicle is the driver's, holds no pass and no open
    // quote for the slot, and the slot has room. Anything else takes the careful path below,
    // which says why, replaces an open quote, and gives back the units of expired ones.
    match hold_many(pool, &zone, start, &[(user_id, vehicle_id)], now, ttl_s).await {
        Ok(mut q) => {
            if let Some(q) = q.pop().flatten() {
                return Ok(q);
            }
        }
        // A concurrent quote of the same vehicle for the same slot: the careful path replaces it.
        Err(e) if is_unique_violation(&e, Some("quotes_one_open_per_vehicle_uq")) => {}
        Err(e) => return Err(e.into()),
    }
    let held = Held {
        user_id,
        vehicle_id,
        zone,
        start,
        now,
        expires_at,
    };
    create_standard_quote(pool, held).await
}

/// A quote being made: whose, for what slot, when and until when.
struct Held {
    user_id: Uuid,
    vehicle_id: Uuid,
    zone: ZoneCode,
    start: SlotStart,
    now: DateTime<Utc>,
    expires_at: DateTime<Utc>,
}

/// The careful path of a level-1 quote: replace the vehicle's open quote, hold one unit (after
/// giving back expired quotes' units when full), or say why not.
async fn create_standard_quote(pool: &PgPool, h: Held) -> Result<Quote, QuoteError> {
    let Held {
        user_id,
        vehicle_id,
        zone,
        start,
        now,
        expires_at,
    } = h;
    let id = Uuid::now_v7();
    let mut tx = pool.begin().await?;
    // The vehicle, whether its plate already holds a pass for the slot, and its open quote.
    let (plate, released) =
        vehicle_and_replaced_quote(&mut tx, user_id, vehicle_id, &zone, start).await?;
    // Hold one unit with one conditional update (the slot row is locked only from here to commit).
    let hold = "UPDATE slots SET held = held + 1 - $4 WHERE zone = $1 AND start_at = $2 AND status = 'published' AND end_at > $3 AND sold + held - $4 < capacity - granted RETURNING price_cents";
    let mut held: Option<i64> = sqlx::query_scalar(hold)
        .bind(zone.as_str())
        .bind(start.at())
        .bind(now)
        .bind(released)
        .fetch_optional(&mut *tx)
        .await?;
    if held.is_none() {
        let slot: Option<(SlotStatus, DateTime<Utc>)> =
            sqlx::query_as("SELECT status, end_at FROM slots WHERE zone = $1 AND start_at = $2")
                .bind(zone.as_str())
                .bind(start.at())
                .fetch_optional(&mut *tx)
                .await?;
        let Some((slot_status, slot_end)) = slot else {
            return Err(QuoteError::NoSlot);
        };
        if slot_status != SlotStatus::Published {
            return Err(QuoteError::NotOnSale);
        }
        if slot_end <= now {
            return Err(QuoteError::SlotOver);
        }
        // Full: give back the units of expired quotes and try once more.
        if release_expired(&mut tx, Some((&zone, start)), now).await? > 0 {
            held = sqlx::query_scalar(hold)
                .bind(zone.as_str())
                .bind(start.at())
                .bind(now)
                .bind(released)
                .fetch_optional(&mut *tx)
                .await?;
        }
    }
    let Some(list_price) = held else {
        return Err(QuoteError::SoldOut);
    };
    let q = NewQuote {
        id,
        user_id,
        vehicle_id,
        zone: &zone,
        start,
        plate,
        list_price,
        now,
        expires_at,
        level: 1,
    };
    let quote = insert_quote(&mut tx, q).await?;
    tx.commit().await?;
    Ok(quote)
}

/// The vehicle's plate (it must be the driver's and hold no pass for the slot), after replacing
/// its open quote for the slot (a vehicle holds at most one unit): the number of level-1 units
/// that replacement released (0 or 1; a unit of another level goes back to its tier at once).
async fn vehicle_and_replaced_quote(
    tx: &mut PgConnection,
    user_id: Uuid,
    vehicle_id: Uuid,
    zone: &ZoneCode,
    start: SlotStart,
) -> Result<(String, i32), QuoteError> {
    let vehicle: Option<(String, bool, Option<Uuid>, Option<i16>)> = sqlx::query_as(
        "SELECT v.plate,
                (EXISTS (SELECT 1 FROM passes p WHERE p.plate = v.plate AND p.zone = $3 AND p.start_at = $4 AND p.status = 'active')
                 OR EXISTS (SELECT 1 FROM granted_levels($3, $4) g WHERE g.plate = v.plate)) AS entitled,
                (SELECT q.id FROM quotes q WHERE q.vehicle_id = v.id AND q.zone = $3 AND q.start_at = $4 AND q.status = 'open') AS open_quote,
                (SELECT q.level FROM quotes q WHERE q.vehicle_id = v.id AND q.zone = $3 AND q.start_at = $4 AND q.status = 'open') AS open_level
         FROM vehicles v WHERE v.id = $1 AND v.user_id = $2 AND v.removed_at IS NULL",
    )
    .bind(vehicle_id)
    .bind(user_id)
    .bind(zone.as_str())
    .bind(start.at())
    .fetch_optional(&mut *tx)
    .await?;
    let Some((plate, entitled, open_quote, open_level)) = vehicle else {
        return Err(QuoteError::UnknownVehicle);
    };
    if entitled {
        return Err(QuoteError::AlreadyEntitled(plate));
    }
    let mut released = 0i32;
    if let Some(old) = open_quote {
        let r =
            sqlx::query("UPDATE quotes SET status = 'expired' WHERE id = $1 AND status = 'open'")
                .bind(old)
                .execute(&mut *tx)
                .await?;
        released = r.rows_affected() as i32;
        if released > 0 {
            // Were it one zone of a route quote, the rest of the route goes too.
            crate::domain::route_passes::expire_rest_of_route(tx, old, start.at()).await?;
        }
        let level = open_level.unwrap_or(1);
        if released > 0 && level > 1 {
            crate::domain::tiers::release_held(tx, zone.as_str(), start.at(), level, released)
                .await?;
            released = 0;
        }
    }
    Ok((plate, released))
}

/// A quote of a level above 1 (express): held against that level's capacity only, at its price.
/// A zone-hour that does not sell the level is a 422 naming `level`.
async fn create_level_quote(pool: &PgPool, h: Held, level: u8) -> Result<Quote, QuoteError> {
    let Held {
        user_id,
        vehicle_id,
        zone,
        start,
        now,
        expires_at,
    } = h;
    let id = Uuid::now_v7();
    let mut tx = pool.begin().await?;
    let (plate, released) =
        vehicle_and_replaced_quote(&mut tx, user_id, vehicle_id, &zone, start).await?;
    if released > 0 {
        sqlx::query("UPDATE slots SET held = held - $3 WHERE zone = $1 AND start_at = $2")
            .bind(zone.as_str())
            .bind(start.at())
            .bind(released)
            .execute(&mut *tx)
            .await?;
    }
    let mut held = crate::domain::tiers::hold_unit(&mut tx, &zone, start, level, now).await?;
    if held.is_none() {
        let slot: Option<(SlotStatus, DateTime<Utc>)> =
            sqlx::query_as("SELECT status, end_at FROM slots WHERE zone = $1 AND start_at = $2")
                .bind(zone.as_str())
                .bind(start.at())
                .fetch_optional(&mut *tx)
                .await?;
        let Some((slot_status, slot_end)) = slot else {
            return Err(QuoteError::NoSlot);
        };
        if !crate::domain::tiers::sells_level(&mut tx, &zone, start, level).await? {
            return Err(FieldError::new(
                "level",
                format!("this zone-hour does not sell level {level} (express)"),
            )
            .into());
        }
        if slot_status != SlotStatus::Published {
            return Err(QuoteError::NotOnSale);
        }
        if slot_end <= now {
            return Err(QuoteError::SlotOver);
        }
        if release_expired(&mut tx, Some((&zone, start)), now).await? > 0 {
            held = crate::domain::tiers::hold_unit(&mut tx, &zone, start, level, now).await?;
        }
    }
    let Some(list_price) = held else {
        return Err(QuoteError::SoldOut);
    };
    let q = NewQuote {
        id,
        user_id,
        vehicle_id,
        zone: &zone,
        start,
        plate,
        list_price,
        now,
        expires_at,
        level,
    };
    let quote = insert_quote(&mut tx, q).await?;
    tx.commit().await?;
    Ok(quote)
}

/// A quote to store: its unit is held; the price paid is the list price less the driver's
/// low-income discount (the one rule, `low_income_discount_cents`, for every level).
struct NewQuote<'a> {
    id: Uuid,
    user_id: Uuid,
    vehicle_id: Uuid,
    zone: &'a ZoneCode,
    start: SlotStart,
    plate: String,
    list_price: i64,
    now: DateTime<Utc>,
    expires_at: DateTime<Utc>,
    level: u8,
}

async fn insert_quote(tx: &mut PgConnection, q: NewQuote<'_>) -> Result<Quote, QuoteError> {
    let (price, discount): (i64, i64) = sqlx::query_as("INSERT INTO quotes (id, user_id, vehicle_id, zone, start_at, price_cents, discount_cents, status, created_at, expires_at, level)
         SELECT $1, $2, $3, $4, $5, $6 - d, d, 'open', $7, $8, $9 FROM low_income_discount_cents($2, $4, $6) AS d RETURNING price_cents, discount_cents")
        .bind(q.id)
        .bind(q.user_id)
        .bind(q.vehicle_id)
        .bind(q.zone.as_str())
        .bind(q.start.at())
        .bind(q.list_price)
        .bind(q.now)
        .bind(q.expires_at)
        .bind(q.level as i16)
        .fetch_one(&mut *tx)
        .await?;
    Ok(Quote {
        id: q.id,
        zone: q.zone.to_string(),
        start: q.start.at(),
        end: q.start.end(),
        vehicle_id: q.vehicle_id,
        plate: q.plate,
        price_cents: price,
        discount_cents: discount,
        expires_at: q.expires_at,
        level: q.level,
    })
}
