//! Zones (blocks of signalized intersections) and their hourly slots.

use chrono::{DateTime, NaiveDate, Utc};
use serde::{Deserialize, Serialize};
use sqlx::{PgConnection, PgPool};

use crate::domain::audit;
use crate::domain::feed_cache::FeedCache;
use crate::domain::sessions::CurrentUser;
use crate::domain::tiers::TierError;
use crate::domain::{FieldError, SlotStart, ZoneCode};
use crate::infra::city_clock::CityTz;
use crate::infra::db::is_check_violation;

/// Why a zone or slot request was refused (the HTTP mapping is in [`crate::api::problems`]).
#[derive(Debug, thiserror::Error)]
pub enum ZoneError {
    #[error("zone not found")]
    UnknownZone,
    #[error("slot not found")]
    UnknownSlot,
    /// A slot's new capacity is below what it sold and holds (names `capacity`).
    #[error("the capacity is below the passes sold and held for this slot")]
    CapacityBelowSold,
    /// A slot with passes sold or held cannot go back to draft (names `status`).
    #[error("this hour has {sold} passes sold and {held} held: it cannot go back to draft (set status closed to stop sales)")]
    SlotHasSales { sold: i32, held: i32 },
    #[error(transparent)]
    Invalid(#[from] FieldError),
    #[error(transparent)]
    Tier(#[from] TierError),
    #[error(transparent)]
    Db(#[from] sqlx::Error),
    /// The audit record failed (its own error, carried whole).
    #[error(transparent)]
    Internal(#[from] anyhow::Error),
}

#[derive(Debug, Clone, Serialize, utoipa::ToSchema, sqlx::FromRow)]
pub struct Zone {
    pub code: String,
    pub name: String,
    pub grid_row: i32,
    pub grid_col: i32,
    pub intersections: i32,
}

#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ZoneUpsert {
    /// 1 to 80 printable characters, not only spaces (trimmed).
    #[schema(
        min_length = 1,
        max_length = 80,
        pattern = r"^[^\x00-\x1f\x7f-\x9f]*[^\s\x00-\x1f\x7f-\x9f][^\x00-\x1f\x7f-\x9f]*$"
    )]
    pub name: String,
    #[schema(minimum = 0, maximum = 1000)]
    pub grid_row: i32,
    #[schema(minimum = 0, maximum = 1000)]
    pub grid_col: i32,
    /// Default 9.
    #[serde(default = "default_intersections")]
    #[schema(minimum = 1, maximum = 10000)]
    pub intersections: i32,
}

fn default_intersections() -> i32 {
    9
}

/// Delay forecast of a slot (filled by the forecast worker).
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct Forecast {
    pub entitled_s_per_km: f64,
    pub non_entitled_s_per_km: f64,
    pub without_pass_s_per_km: f64,
    pub computed_at: DateTime<Utc>,
}

#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct Slot {
    pub zone: String,
    pub start: DateTime<Utc>,
    pub end: DateTime<Utc>,
    pub price_cents: i64,
    pub capacity: i32,
    /// The expected granted vehicles of the hour (authority grants, `crate::domain::grants`): the slot
    /// sells at most `capacity - granted`.
    pub granted: i32,
    pub sold: i32,
    pub held: i32,
    pub available: i32,
    pub tau: f64,
    pub status: SlotStatus,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub forecast: Option<Forecast>,
    /// The levels on sale: level 1 (standard: the slot's own price and capacity) and, where the
    /// zone policy adds one, level 2 (express). A quote names its level.
    pub tiers: Vec<crate::domain::tiers::Tier>,
}

pub async fn list_zones(pool: &PgPool) -> Result<Vec<Zone>, ZoneError> {
    Ok(sqlx::query_as::<_, Zone>("SELECT code, name, grid_row, grid_col, intersections FROM zones ORDER BY grid_row, grid_col, code").fetch_all(pool).await?)
}

pub async fn zone_exists(conn: &mut PgConnection, code: &ZoneCode) -> Result<bool, sqlx::Error> {
    sqlx::query_scalar("SELECT EXISTS (SELECT 1 FROM zones WHERE code = $1)")
        .bind(code.as_str())
        .fetch_one(&mut *conn)
        .await
}

/// The city's part of a zone-hour's revenue when the zone has no policy of its own.
pub const DEFAULT_CITY_SHARE: f64 = 0.1;

/// Slot rows for a zone and a local day of the city (23, 24 or 25 hours). `held` counts quotes
/// that are open and not yet expired at `now`.
pub async fn slots_for_day(
    pool: &PgPool,
    tz: &CityTz,
    zone: &ZoneCode,
    date: NaiveDate,
    now: DateTime<Utc>,
) -> Result<Vec<Slot>, ZoneError> {
    let (from, to) = tz.day_range(date);
    let rows = sqlx::query_as::<_, SlotRow>(
        "SELECT s.zone, s.start_at, s.end_at, s.price_cents, s.capacity, s.granted, s.sold, s.tau, s.status,
                (SELECT count(*) FROM quotes q WHERE q.zone = s.zone AND q.start_at = s.start_at AND q.level = 1 AND q.status = 'open' AND q.expires_at > $4)::int AS live_held,
                f.entitled_s_per_km, f.non_entitled_s_per_km, f.without_pass_s_per_km, f.computed_at
         FROM slots s LEFT JOIN slot_forecasts f ON f.zone = s.zone AND f.start_at = s.start_at
         WHERE s.zone = $1 AND s.start_at >= $2 AND s.start_at < $3 ORDER BY s.start_at",
    )
    .bind(zone.as_str())
    .bind(from)
    .bind(to)
    .bind(now)
    .fetch_all(pool)
    .await?;
    let mut tiers = crate::domain::tiers::slot_tiers(pool, zone, from, to, now).await?;
    let mut slots: Vec<Slot> = rows.into_iter().map(slot_from_row).collect();
    for s in &mut slots {
        s.tiers.extend(tiers.remove(&s.start).unwrap_or_default());
    }
    Ok(slots)
}

pub use crate::domain::SlotStatus;

/// A slot joined with its forecast, as `slots_for_day` reads it. The forecast columns are all
/// NULL when the slot has no forecast row (they are NOT NULL in `slot_forecasts`).
#[derive(sqlx::FromRow)]
struct SlotRow {
    zone: String,
    start_at: DateTime<Utc>,
    end_at: DateTime<Utc>,
    price_cents: i64,
    capacity: i32,
    granted: i32,
    sold: i32,
    tau: f64,
    status: SlotStatus,
    live_held: i32,
    entitled_s_per_km: Option<f64>,
    non_entitled_s_per_km: Option<f64>,
    without_pass_s_per_km: Option<f64>,
    computed_at: Option<DateTime<Utc>>,
}

fn slot_from_row(r: SlotRow) -> Slot {
    let capacity = r.capacity;
    let sold = r.sold;
    let held = r.live_held;
    let forecast = match (
        r.computed_at,
        r.entitled_s_per_km,
        r.non_entitled_s_per_km,
        r.without_pass_s_per_km,
    ) {
        (Some(computed_at), Some(entitled), Some(non_entitled), Some(without_pass)) => {
            Some(Forecast {
                entitled_s_per_km: entitled,
                non_entitled_s_per_km: non_entitled,
                without_pass_s_per_km: without_pass,
                computed_at,
            })
        }
        _ => None,
    };
    let available = if r.status == SlotStatus::Published {
        (capacity - r.granted - sold - held).max(0)
    } else {
        0
    };
    Slot {
        zone: r.zone,
        start: r.start_at,
        end: r.end_at,
        price_cents: r.price_cents,
        capacity,
        granted: r.granted,
        sold,
        held,
        available,
        tau: r.tau,
        status: r.status,
        forecast,
        tiers: vec![crate::domain::tiers::standard_tier(
            r.price_cents,
            capacity,
            sold,
            available,
        )],
    }
}

/// A zone code in a path (`code`): a malformed one is refused naming `code`.
pub fn parse_zone_path(raw: &str) -> Result<ZoneCode, FieldError> {
    ZoneCode::parse(raw).map_err(|e| FieldError::new("code", e))
}

/// A zone's slots of a local day (see [`slots_for_day`]); an unknown zone is refused.
pub async fn zone_slots(
    pool: &PgPool,
    tz: &CityTz,
    zone: &ZoneCode,
    date: NaiveDate,
    now: DateTime<Utc>,
) -> Result<Vec<Slot>, ZoneError> {
    let slots = slots_for_day(pool, tz, zone, date, now).await?;
    // One round trip in the common case: the zone is looked up only when it has no slots that day.
    if slots.is_empty() {
        let mut conn = pool.acquire().await?;
        if !zone_exists(&mut conn, zone).await? {
            return Err(ZoneError::UnknownZone);
        }
    }
    Ok(slots)
}

/// Create or update a zone (admin), audited.
pub async fn upsert_zone(
    pool: &PgPool,
    actor: &CurrentUser,
    code: &ZoneCode,
    req: &ZoneUpsert,
    now: DateTime<Utc>,
) -> Result<Zone, ZoneError> {
    let name = req.name.trim();
    // Control characters are refused too (PostgreSQL's text cannot even hold a NUL).
    if name.is_empty() || name.chars().count() > 80 || name.chars().any(char::is_control) {
        return Err(FieldError::new("name", "a zone name has 1 to 80 printable characters").into());
    }
    if !(0..=1000).contains(&req.grid_row) {
        return Err(FieldError::new("grid_row", "grid_row is 0..1000").into());
    }
    if !(0..=1000).contains(&req.grid_col) {
        return Err(FieldError::new("grid_col", "grid_col is 0..1000").into());
    }
    if !(1..=10_000).contains(&req.intersections) {
        return Err(FieldError::new("intersections", "intersections is 1..10000").into());
    }
    let mut tx = pool.begin().await?;
    sqlx::query(
        "INSERT INTO zones (code, name, grid_row, grid_col, intersections, created_at, updated_at) VALUES ($1, $2, $3, $4, $5, $6, $6)
         ON CONFLICT (code) DO UPDATE SET name = EXCLUDED.name, grid_row = EXCLUDED.grid_row, grid_col = EXCLUDED.grid_col, intersections = EXCLUDED.intersections, updated_at = EXCLUDED.updated_at",
    )
    .bind(code.as_str())
    .bind(name)
    .bind(req.grid_row)
    .bind(req.grid_col)
    .bind(req.intersections)
    .bind(now)
    .execute(&mut *tx)
    .await?;
    audit::record(&mut tx, actor, "zone.upsert", code.as_str(), serde_json::json!({"name": name, "grid_row": req.grid_row, "grid_col": req.grid_col, "intersections": req.intersections}), now).await.map_err(anyhow::Error::from)?;
    tx.commit().await?;
    Ok(Zone {
        code: code.to_string(),
        name: name.to_string(),
        grid_row: req.grid_row,
        grid_col: req.grid_col,
        intersections: req.intersections,
    })
}

#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SlotUpsert {
    #[schema(minimum = 0, maximum = 100000000)]
    pub price_cents: i64,
    #[schema(minimum = 0, maximum = 1000000)]
    pub capacity: i32,
    #[schema(minimum = 0, maximum = 1)]
    pub tau: f64,
    pub status: SlotStatus,
}

/// Validate and write one slot (admin override or a publish). Capacity below sold + held is refused.
pub async fn write_slot(
    conn: &mut PgConnection,
    zone: &ZoneCode,
    start: SlotStart,
    req: &SlotUpsert,
    now: DateTime<Utc>,
) -> Result<(), ZoneError> {
    if !(0..=100_000_000).contains(&req.price_cents) {
        return Err(FieldError::new("price_cents", "price_cents is 0..100000000").into());
    }
    if !(0..=1_000_000).contains(&req.capacity) {
        return Err(FieldError::new("capacity", "capacity is 0..1000000").into());
    }
    if !(0.0..=1.0).contains(&req.tau) || !req.tau.is_finite() {
        return Err(FieldError::new("tau", "tau is between 0 and 1").into());
    }
    let r = sqlx::query(
        "INSERT INTO slots (zone, start_at, end_at, price_cents, capacity, tau, status, updated_at) VALUES ($1, $2, $3, $4, $5, $6, $7, $8)
         ON CONFLICT (zone, start_at) DO UPDATE SET price_cents = EXCLUDED.price_cents, capacity = EXCLUDED.capacity, tau = EXCLUDED.tau, status = EXCLUDED.status, updated_at = EXCLUDED.updated_at",
    )
    .bind(zone.as_str())
    .bind(start.at())
    .bind(start.end())
    .bind(req.price_cents)
    .bind(req.capacity)
    .bind(req.tau)
    .bind(req.status)
    .bind(now)
    .execute(&mut *conn)
    .await;
    match r {
        Err(e) if is_check_violation(&e, "slots_not_oversold") => Err(ZoneError::CapacityBelowSold),
        r => {
            r?;
            Ok(())
        }
    }
}

/// Set one slot (admin): refused for an unknown zone, and back to draft once it has sales; the
/// city's share follows the zone policy; audited. Returns the slot as listed.
#[allow(clippy::too_many_arguments)]
pub async fn set_slot(
    pool: &PgPool,
    feed_cache: &FeedCache,
    tz: &CityTz,
    admin: &CurrentUser,
    zone: &ZoneCode,
    start: SlotStart,
    req: &SlotUpsert,
    now: DateTime<Utc>,
) -> Result<Slot, ZoneError> {
    let zone = zone.clone();
    let mut tx = pool.begin().await?;
    if !zone_exists(&mut tx, &zone).await? {
        return Err(ZoneError::UnknownZone);
    }
    // Expired holds no longer count against a lowered capacity.
    crate::domain::quotes::release_expired(&mut tx, Some((&zone, start)), now).await?;
    if req.status == SlotStatus::Draft {
        // A slot with passes stays on the books: settled after its hour, its passes in the feed.
        let taken: Option<(i32, i32)> = sqlx::query_as(
            "SELECT sold, held FROM slots WHERE zone = $1 AND start_at = $2 FOR UPDATE",
        )
        .bind(zone.as_str())
        .bind(start.at())
        .fetch_optional(&mut *tx)
        .await?;
        if let Some((sold, held)) = taken.filter(|(s, h)| s + h > 0) {
            return Err(ZoneError::SlotHasSales { sold, held });
        }
    }
    write_slot(&mut tx, &zone, start, req, now).await?;
    // The city's part of this hour's revenue follows the zone policy, as for a pricing run.
    sqlx::query("UPDATE slots SET city_share = COALESCE((SELECT city_share FROM zone_policies WHERE zone = $1), $3) WHERE zone = $1 AND start_at = $2")
        .bind(zone.as_str())
        .bind(start.at())
        .bind(DEFAULT_CITY_SHARE)
        .execute(&mut *tx)
        .await?;
    audit::record(&mut tx, admin, "slot.set", &format!("{}@{}", zone, start.at().to_rfc3339()), serde_json::json!({"price_cents": req.price_cents, "capacity": req.capacity, "tau": req.tau, "status": req.status}), now).await.map_err(anyhow::Error::from)?;
    tx.commit().await?;
    feed_cache.invalidate(zone.as_str(), start.at());
    let slots = slots_for_day(pool, tz, &zone, tz.date_of(start.at()), now).await?;
    slots
        .into_iter()
        .find(|s| s.start == start.at())
        .ok_or(ZoneError::UnknownSlot)
}

/// A request's list of zones (`zones`): at least one (`empty` says what to do otherwise), at most
/// 1000, each a valid and known zone code (`zones[i]` names a bad one); sorted, without repeats.
/// Devices and grants take their zones through it.
pub async fn known_codes(
    conn: &mut sqlx::PgConnection,
    raw: &[String],
    empty: &str,
) -> Result<Vec<String>, ZoneError> {
    if raw.is_empty() {
        return Err(FieldError::new("zones", empty).into());
    }
    if raw.len() > 1000 {
        return Err(FieldError::new("zones", "at most 1000 zones").into());
    }
    let codes = raw
        .iter()
        .enumerate()
        .map(|(i, z)| {
            ZoneCode::parse(z)
                .map(|c| c.to_string())
                .map_err(|e| FieldError::new(format!("zones[{i}]"), e))
        })
        .collect::<Result<Vec<String>, FieldError>>()?;
    let known: Vec<String> = sqlx::query_scalar("SELECT code FROM zones WHERE code = ANY($1)")
        .bind(&codes)
        .fetch_all(&mut *conn)
        .await?;
    if let Some(i) = codes.iter().position(|c| !known.contains(c)) {
        return Err(
            FieldError::new(format!("zones[{i}]"), format!("unknown zone {:?}", raw[i])).into(),
        );
    }
    let mut zones = codes;
    zones.sort();
    zones.dedup();
    Ok(zones)
}
