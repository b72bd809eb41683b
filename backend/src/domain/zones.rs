//! Zones (blocks of signalized intersections) and their hourly slots.

use axum::extract::State;
use axum::http::StatusCode;
use chrono::{DateTime, NaiveDate, Utc};
use serde::{Deserialize, Serialize};
use sqlx::PgConnection;

use crate::api::auth::Admin;
use crate::api::error::{AppError, AppResult};
use crate::api::extract::{ApiJson, ApiPath, ApiQuery};
use crate::domain::audit;
use crate::domain::auth::CurrentUser;
use crate::domain::{parse_date, SlotStart, ZoneCode};
use crate::infra::db::is_check_violation;
use crate::state::AppState;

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

pub async fn list_zones(state: &AppState) -> AppResult<Vec<Zone>> {
    Ok(sqlx::query_as::<_, Zone>("SELECT code, name, grid_row, grid_col, intersections FROM zones ORDER BY grid_row, grid_col, code").fetch_all(&state.pool).await?)
}

#[utoipa::path(get, path = "/api/v1/zones", tag = "zones", responses((status = 200, body = [Zone])))]
pub async fn get_zones(State(state): State<AppState>) -> AppResult<axum::Json<Vec<Zone>>> {
    Ok(axum::Json(list_zones(&state).await?))
}

pub async fn zone_exists(conn: &mut PgConnection, code: &ZoneCode) -> AppResult<bool> {
    Ok(
        sqlx::query_scalar("SELECT EXISTS (SELECT 1 FROM zones WHERE code = $1)")
            .bind(code.as_str())
            .fetch_one(&mut *conn)
            .await?,
    )
}

/// The city's part of a zone-hour's revenue when the zone has no policy of its own.
pub const DEFAULT_CITY_SHARE: f64 = 0.1;

/// Slot rows for a zone and a local day of the city (23, 24 or 25 hours). `held` counts quotes
/// that are open and not yet expired.
pub async fn slots_for_day(
    state: &AppState,
    zone: &ZoneCode,
    date: NaiveDate,
) -> AppResult<Vec<Slot>> {
    let (from, to) = state.config.city_tz.day_range(date);
    let now = state.clock.now();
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
    .fetch_all(&state.pool)
    .await?;
    let mut tiers = crate::domain::tiers::slot_tiers(&state.pool, zone, from, to, now).await?;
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

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct SlotsQuery {
    /// The city's local day, `YYYY-MM-DD` (default: today by the service clock, in the city).
    #[param(pattern = r"^20[2-9][0-9]-(0[1-9]|1[0-2])-(0[1-9]|1[0-9]|2[0-8])$")]
    pub date: Option<String>,
}

pub fn parse_zone_path(raw: &str) -> AppResult<ZoneCode> {
    ZoneCode::parse(raw).map_err(|e| AppError::invalid("code", e))
}

#[utoipa::path(get, path = "/api/v1/zones/{code}/slots", tag = "zones", params(("code" = String, Path), SlotsQuery),
    responses((status = 200, body = [Slot]), (status = 404, body = crate::api::error::Problem)))]
pub async fn get_slots(
    State(state): State<AppState>,
    ApiPath(code): ApiPath<String>,
    ApiQuery(q): ApiQuery<SlotsQuery>,
) -> AppResult<axum::Json<Vec<Slot>>> {
    let zone = ZoneCode::parse(&code).map_err(|_| AppError::not_found("zone"))?;
    let date = match q.date {
        Some(d) => parse_date(&d).map_err(|e| AppError::Invalid {
            status: StatusCode::BAD_REQUEST,
            kind: "invalid-query",
            field: Some("date".into()),
            detail: e,
        })?,
        None => state.config.city_tz.date_of(state.clock.now()),
    };
    let slots = slots_for_day(&state, &zone, date).await?;
    // One round trip in the common case: the zone is looked up only when it has no slots that day.
    if slots.is_empty() {
        let mut conn = state.pool.acquire().await?;
        if !zone_exists(&mut conn, &zone).await? {
            return Err(AppError::not_found("zone"));
        }
    }
    Ok(axum::Json(slots))
}

pub async fn upsert_zone(
    state: &AppState,
    actor: &CurrentUser,
    code: &ZoneCode,
    req: &ZoneUpsert,
) -> AppResult<Zone> {
    let name = req.name.trim();
    // Control characters are refused too (PostgreSQL's text cannot even hold a NUL).
    if name.is_empty() || name.chars().count() > 80 || name.chars().any(char::is_control) {
        return Err(AppError::invalid(
            "name",
            "a zone name has 1 to 80 printable characters",
        ));
    }
    if !(0..=1000).contains(&req.grid_row) {
        return Err(AppError::invalid("grid_row", "grid_row is 0..1000"));
    }
    if !(0..=1000).contains(&req.grid_col) {
        return Err(AppError::invalid("grid_col", "grid_col is 0..1000"));
    }
    if !(1..=10_000).contains(&req.intersections) {
        return Err(AppError::invalid(
            "intersections",
            "intersections is 1..10000",
        ));
    }
    let now = state.clock.now();
    let mut tx = state.pool.begin().await?;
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
    audit::record(&mut tx, actor, "zone.upsert", code.as_str(), serde_json::json!({"name": name, "grid_row": req.grid_row, "grid_col": req.grid_col, "intersections": req.intersections}), now).await?;
    tx.commit().await?;
    Ok(Zone {
        code: code.to_string(),
        name: name.to_string(),
        grid_row: req.grid_row,
        grid_col: req.grid_col,
        intersections: req.intersections,
    })
}

#[utoipa::path(put, path = "/api/v1/admin/zones/{code}", tag = "admin", params(("code" = String, Path)), request_body = ZoneUpsert,
    responses((status = 200, body = Zone), (status = 422, body = crate::api::error::Problem)), security(("bearer" = [])))]
pub async fn put_zone(
    State(state): State<AppState>,
    Admin(admin): Admin,
    ApiPath(code): ApiPath<String>,
    ApiJson(req): ApiJson<ZoneUpsert>,
) -> AppResult<axum::Json<Zone>> {
    let code = parse_zone_path(&code)?;
    Ok(axum::Json(upsert_zone(&state, &admin, &code, &req).await?))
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
) -> AppResult<()> {
    if !(0..=100_000_000).contains(&req.price_cents) {
        return Err(AppError::invalid(
            "price_cents",
            "price_cents is 0..100000000",
        ));
    }
    if !(0..=1_000_000).contains(&req.capacity) {
        return Err(AppError::invalid("capacity", "capacity is 0..1000000"));
    }
    if !(0.0..=1.0).contains(&req.tau) || !req.tau.is_finite() {
        return Err(AppError::invalid("tau", "tau is between 0 and 1"));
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
        Err(e) if is_check_violation(&e, "slots_not_oversold") => Err(AppError::Conflict {
            status: StatusCode::CONFLICT,
            kind: "capacity-below-sold",
            detail: "the capacity is below the passes sold and held for this slot".into(),
            field: Some("capacity".into()),
        }),
        r => {
            r?;
            Ok(())
        }
    }
}

#[utoipa::path(put, path = "/api/v1/admin/zones/{code}/slots/{start}", tag = "admin", params(("code" = String, Path), ("start" = String, Path)), request_body = SlotUpsert,
    responses((status = 200, body = Slot), (status = 404, body = crate::api::error::Problem), (status = 409, body = crate::api::error::Problem), (status = 422, body = crate::api::error::Problem)), security(("bearer" = [])))]
pub async fn put_slot(
    State(state): State<AppState>,
    Admin(admin): Admin,
    ApiPath((code, start)): ApiPath<(String, String)>,
    ApiJson(req): ApiJson<SlotUpsert>,
) -> AppResult<axum::Json<Slot>> {
    let zone = parse_zone_path(&code)?;
    let start = SlotStart::parse(&start).map_err(|e| AppError::invalid("start", e))?;
    let now = state.clock.now();
    let mut tx = state.pool.begin().await?;
    if !zone_exists(&mut tx, &zone).await? {
        return Err(AppError::not_found("zone"));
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
            return Err(AppError::Conflict {
                status: StatusCode::CONFLICT,
                kind: "slot-has-sales",
                detail: format!("this hour has {sold} passes sold and {held} held: it cannot go back to draft (set status closed to stop sales)"),
                field: Some("status".into()),
            });
        }
    }
    write_slot(&mut tx, &zone, start, &req, now).await?;
    // The city's part of this hour's revenue follows the zone policy, as for a pricing run.
    sqlx::query("UPDATE slots SET city_share = COALESCE((SELECT city_share FROM zone_policies WHERE zone = $1), $3) WHERE zone = $1 AND start_at = $2")
        .bind(zone.as_str())
        .bind(start.at())
        .bind(DEFAULT_CITY_SHARE)
        .execute(&mut *tx)
        .await?;
    audit::record(&mut tx, &admin, "slot.set", &format!("{}@{}", zone, start.at().to_rfc3339()), serde_json::json!({"price_cents": req.price_cents, "capacity": req.capacity, "tau": req.tau, "status": req.status}), now).await?;
    tx.commit().await?;
    state.feed_cache.invalidate(zone.as_str(), start.at());
    let slots = slots_for_day(&state, &zone, state.config.city_tz.date_of(start.at())).await?;
    let slot = slots
        .into_iter()
        .find(|s| s.start == start.at())
        .ok_or_else(|| AppError::not_found("slot"))?;
    Ok(axum::Json(slot))
}

/// The routes of this concept (each declared once, for the router and the OpenAPI document).
pub fn routes() -> utoipa_axum::router::OpenApiRouter<AppState> {
    use utoipa_axum::routes;
    utoipa_axum::router::OpenApiRouter::new()
        .routes(routes!(get_zones))
        .routes(routes!(get_slots))
        .routes(routes!(put_zone))
        .routes(routes!(put_slot))
}

/// A request's list of zones (`zones`): at least one (`empty` says what to do otherwise), at most
/// 1000, each a valid and known zone code (`zones[i]` names a bad one); sorted, without repeats.
/// Devices and grants take their zones through it.
pub async fn known_codes(
    conn: &mut sqlx::PgConnection,
    raw: &[String],
    empty: &str,
) -> AppResult<Vec<String>> {
    if raw.is_empty() {
        return Err(AppError::invalid("zones", empty));
    }
    if raw.len() > 1000 {
        return Err(AppError::invalid("zones", "at most 1000 zones"));
    }
    let codes = raw
        .iter()
        .enumerate()
        .map(|(i, z)| {
            ZoneCode::parse(z)
                .map(|c| c.to_string())
                .map_err(|e| AppError::invalid(format!("zones[{i}]"), e))
        })
        .collect::<AppResult<Vec<String>>>()?;
    let known: Vec<String> = sqlx::query_scalar("SELECT code FROM zones WHERE code = ANY($1)")
        .bind(&codes)
        .fetch_all(&mut *conn)
        .await?;
    if let Some(i) = codes.iter().position(|c| !known.contains(c)) {
        return Err(AppError::invalid(
            format!("zones[{i}]"),
            format!("unknown zone {:?}", raw[i]),
        ));
    }
    let mut zones = codes;
    zones.sort();
    zones.dedup();
    Ok(zones)
}
