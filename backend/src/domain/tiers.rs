//! Priority levels for sale (issue 15, item 4): a zone policy may add an express tier (level 2,
//! its own share of the trips and its own bid weight) beside the standard pass (level 1).
//!
//! * **Delays**: a two-tier delay table simulated by grid_sim over the sweep's (flow, gamma, tau)
//!   cells with the express share and weight on top ([`market_sim::tiers::simulate_tier_rows`]),
//!   computed once per (sweep, controller, share, weight) and cached in `delay_tables` under its
//!   own key (and in memory).
//! * **Prices**: both tiers are priced together ([`market_sim::tiers::price_two_tiers`]): the
//!   slot's own price and capacity are the standard tier's, the express tier has its own row in
//!   `slot_tiers` (price, capacity, sold, held) and `pricing_run_tiers`.
//! * **Sales**: a quote names `"level": 2`; its unit is held and sold against the express capacity
//!   only (the statements are in `quotes` and `passes`; the per-level counter updates are here).
//!
//! This module sits under `quotes`, `passes`, `zones` and `pricing` (it imports none of them).

use std::collections::HashMap;
use std::sync::Arc;

use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use sqlx::PgConnection;
use uuid::Uuid;

use sqlx::PgPool;

use crate::domain::sweeps::SweepParams;
use crate::domain::{SlotStart, ZoneCode};
use crate::infra::config::SweepChoice;
use market_sim::tiers::{TierRow, TierTable};

/// Why a level's table, prices or publication failed (the HTTP mapping is in
/// [`crate::api::problems`]).
#[derive(Debug, thiserror::Error)]
pub enum TierError {
    /// A publish would set the express capacity below the express passes sold or held (names
    /// `tiers`).
    #[error("{0}")]
    CapacityBelowSold(String),
    #[error(transparent)]
    Db(#[from] sqlx::Error),
    #[error(transparent)]
    Internal(#[from] anyhow::Error),
}

/// The express tier's level.
pub const EXPRESS: u8 = market_sim::tiers::EXPRESS;

/// A level on sale in a slot (`GET /api/v1/zones/{code}/slots`, field `tiers`).
#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema)]
pub struct Tier {
    /// 1 = standard (the slot's own price and capacity), 2 = express.
    pub level: u8,
    /// `standard` or `express`.
    pub name: String,
    pub price_cents: i64,
    pub capacity: i32,
    pub sold: i32,
    pub available: i32,
}

/// What a pricing run decided for one level of a zone-hour.
#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema, sqlx::FromRow)]
pub struct RunTier {
    #[sqlx(try_from = "i16")]
    pub level: u8,
    #[sqlx(skip)]
    pub name: String,
    /// Share of the zone-hour's trips sold at this level.
    pub share: f64,
    /// Bid weight of the level's vehicles.
    pub weight: f64,
    pub price_cents: i64,
    pub capacity: i32,
    pub expected_revenue_cents: i64,
    /// Median delay per km of the level's vehicles (grid_sim with both levels on the road).
    pub d_s_per_km: f64,
}

/// The express tier of a zone policy, as pricing passes it here.
#[derive(Debug, Clone)]
pub struct ZoneTier {
    pub controller: String,
    pub scenario: u8,
    pub share: f64,
    pub weight: f64,
}

/// One decided zone-hour, as pricing passes it here.
#[derive(Debug, Clone, Copy)]
pub struct DecidedHour {
    /// Index into the zones given beside it.
    pub zone: usize,
    pub flow_veh_h: f64,
    pub trips_per_h: f64,
    pub gamma: f64,
    pub tau: f64,
    pub capacity: i32,
    pub city_share: f64,
}

/// Both tiers of a zone-hour priced together.
#[derive(Debug, Clone)]
pub struct PricedTiers {
    /// Level 1 then level 2.
    pub tiers: Vec<RunTier>,
    pub expected_revenue_cents: i64,
    pub rebate_cents_per_non_buyer: i64,
}

type TierCache = std::sync::Mutex<HashMap<String, Arc<tokio::sync::OnceCell<Arc<TierTable>>>>>;

fn tier_cache() -> &'static TierCache {
    static C: std::sync::OnceLock<TierCache> = std::sync::OnceLock::new();
    C.get_or_init(Default::default)
}

#[derive(Serialize)]
struct TierParams<'a> {
    kind: &'static str,
    sweep: &'a SweepParams,
    express_share: f64,
    express_weight: f64,
}

/// The two-tier delay table of a controller's sweep with this express share and weight: from
/// memory, else from `delay_tables`, else simulated with grid_sim (on the blocking pool) and stored.
/// `now` stamps a stored table.
pub async fn tier_table(
    pool: &PgPool,
    sweep: SweepChoice,
    now: DateTime<Utc>,
    controller: &str,
    share: f64,
    weight: f64,
) -> Result<Arc<TierTable>, TierError> {
    let sweep = crate::domain::sweeps::SweepParams::chosen(sweep).for_controller(controller);
    let params = TierParams {
        kind: "tiers",
        sweep: &sweep,
        express_share: share,
        express_weight: weight,
    };
    let key = serde_json::to_string(&params).expect("serializable");
    let cell = tier_cache()
        .lock()
        .expect("tier cache lock")
        .entry(key.clone())
        .or_default()
        .clone();
    cell.get_or_try_init(|| async {
        let stored: Option<serde_json::Value> =
            sqlx::query_scalar("SELECT rows FROM delay_tables WHERE params_key = $1")
                .bind(&key)
                .fetch_optional(pool)
                .await?;
        if let Some(rows) = stored {
            let rows: Vec<TierRow> = serde_json::from_value(rows)
                .map_err(|e| TierError::Internal(anyhow::anyhow!("stored tier table: {e}")))?;
            return Ok(Arc::new(TierTable { rows }));
        }
        let spec = sweep.spec();
        let tsweep = market_sim::tiers::TierSweep {
            flows: spec.flows,
            gammas: spec.gammas,
            taus: spec.taus,
            seeds: spec.seeds,
            express_share: share,
            express_weight: weight,
            base: spec.base,
        };
        let t0 = std::time::Instant::now();
        let rows =
            tokio::task::spawn_blocking(move || market_sim::tiers::simulate_tier_rows(&tsweep))
                .await
                .map_err(|e| TierError::Internal(e.into()))?
                .map_err(|e| TierError::Internal(anyhow::anyhow!("tier table: {e}")))?;
        let compute_s = t0.elapsed().as_secs_f64();
        tracing::info!(
            rows = rows.len(),
            compute_s,
            share,
            weight,
            "computed a two-tier delay table with grid_sim"
        );
        sqlx::query("INSERT INTO delay_tables (id, params_key, params, rows, compute_s, created_at) VALUES ($1, $2, $3, $4, $5, $6) ON CONFLICT (params_key) DO NOTHING")
            .bind(Uuid::new_v4())
            .bind(&key)
            .bind(serde_json::to_value(&params).expect("serializable"))
            .bind(serde_json::to_value(&rows).expect("serializable"))
            .bind(compute_s)
            .bind(now)
            .execute(pool)
            .await?;
        Ok(Arc::new(TierTable { rows }))
    })
    .await
    .cloned()
}

/// Price both tiers of every decided hour of a zone with an express tier (`None` where the zone
/// has none, the hour sells nothing, or a standard pass saves no delay at these settings).
/// `sweep` and `now` are [`tier_table`]'s.
pub async fn price_express(
    pool: &PgPool,
    sweep: SweepChoice,
    now: DateTime<Utc>,
    population: (usize, u64, market_sim::Wages),
    zones: &[Option<ZoneTier>],
    hours: &[DecidedHour],
) -> Result<Vec<Option<PricedTiers>>, TierError> {
    let mut tables: Vec<Option<Arc<TierTable>>> = Vec::new();
    for z in zones {
        tables.push(match z {
            Some(z) if z.share > 0.0 => {
                Some(tier_table(pool, sweep, now, &z.controller, z.share, z.weight).await?)
            }
            _ => None,
        });
    }
    if tables.iter().all(Option::is_none) {
        return Ok(vec![None; hours.len()]);
    }
    let zones = zones.to_vec();
    let hours = hours.to_vec();
    tokio::task::spawn_blocking(move || {
        let mut pops: HashMap<u8, Vec<f64>> = HashMap::new();
        hours
            .iter()
            .map(|h| {
                let (Some(z), Some(t)) = (&zones[h.zone], &tables[h.zone]) else {
                    return None;
                };
                if h.gamma <= 0.0 || h.capacity <= 0 || h.trips_per_h <= 0.0 {
                    return None;
                }
                let k = pops.entry(z.scenario).or_insert_with(|| {
                    let pop = market_sim::Population::sample_wages(
                        population.0,
                        population.1,
                        market_sim::Scenario::from_number(z.scenario)
                            .unwrap_or(market_sim::Scenario::S1),
                        population.2,
                    );
                    market_sim::tiers::values_per_s_per_km(&pop)
                });
                price_hour(h, z, t, k)
            })
            .collect()
    })
    .await
    .map_err(|e| TierError::Internal(e.into()))
}

/// Both tiers of one decided hour of a zone with an express tier, from its two-tier delay table
/// and its population's values of time `k` (`None` when a standard pass saves no delay here).
fn price_hour(h: &DecidedHour, z: &ZoneTier, t: &TierTable, k: &[f64]) -> Option<PricedTiers> {
    let cell = t.cell(h.flow_veh_h, h.gamma, h.tau)?;
    let p = market_sim::tiers::price_two_tiers(k, &cell, h.gamma, z.share).ok()?;
    let p1 = market_sim::usd_to_cents_floor(p.standard_price_usd).max(0);
    let p2 = market_sim::usd_to_cents_floor(p.express_price_usd).max(p1);
    let cap2 = ((z.share * h.trips_per_h) + 1e-9).floor() as i32;
    let (r1, r2) = (p1 * h.capacity as i64, p2 * cap2 as i64);
    let revenue = r1 + r2;
    let non = (h.trips_per_h.floor() as i64 - h.capacity as i64 - cap2 as i64).max(0);
    let city = (revenue as f64 * h.city_share).floor() as i64;
    let rebate = if non > 0 { (revenue - city) / non } else { 0 };
    Some(PricedTiers {
        tiers: vec![
            RunTier {
                level: 1,
                name: "standard".into(),
                share: h.gamma,
                weight: 1.0,
                price_cents: p1,
                capacity: h.capacity,
                expected_revenue_cents: r1,
                d_s_per_km: cell.d_standard_s_per_km,
            },
            RunTier {
                level: EXPRESS,
                name: "express".into(),
                share: z.share,
                weight: z.weight,
                price_cents: p2,
                capacity: cap2,
                expected_revenue_cents: r2,
                d_s_per_km: cell.d_express_s_per_km,
            },
        ],
        expected_revenue_cents: revenue,
        rebate_cents_per_non_buyer: rebate,
    })
}

/// Store a run slot's tiers.
pub async fn store_run_tiers(
    conn: &mut PgConnection,
    run_id: Uuid,
    zone: &str,
    start: DateTime<Utc>,
    tiers: &[RunTier],
) -> Result<(), TierError> {
    if !tiers.iter().any(|t| t.level > 1) {
        return Ok(());
    }
    for t in tiers {
        sqlx::query("INSERT INTO pricing_run_tiers (run_id, zone, start_at, level, share, weight, price_cents, capacity, expected_revenue_cents, d_s_per_km) VALUES ($1,$2,$3,$4,$5,$6,$7,$8,$9,$10)")
            .bind(run_id)
            .bind(zone)
            .bind(start)
            .bind(t.level as i16)
            .bind(t.share)
            .bind(t.weight)
            .bind(t.price_cents)
            .bind(t.capacity)
            .bind(t.expected_revenue_cents)
            .bind(t.d_s_per_km)
            .execute(&mut *conn)
            .await?;
    }
    Ok(())
}

#[derive(sqlx::FromRow)]
struct RunTierRow {
    zone: String,
    start_at: DateTime<Utc>,
    #[sqlx(flatten)]
    tier: RunTier,
}

/// The stored tiers of a run (zone-hours with an express tier), by (zone, start).
pub async fn load_run_tiers(
    pool: &sqlx::PgPool,
    run_id: Uuid,
) -> Result<HashMap<(String, DateTime<Utc>), Vec<RunTier>>, TierError> {
    let rows = sqlx::query_as::<_, RunTierRow>("SELECT zone, start_at, level, share, weight, price_cents, capacity, expected_revenue_cents, d_s_per_km FROM pricing_run_tiers WHERE run_id = $1 ORDER BY zone, start_at, level")
        .bind(run_id)
        .fetch_all(pool)
        .await?;
    let mut out: HashMap<_, Vec<RunTier>> = HashMap::new();
    for mut r in rows {
        r.tier.name = market_sim::tiers::level_name(r.tier.level).into();
        out.entry((r.zone, r.start_at)).or_default().push(r.tier);
    }
    Ok(out)
}

/// The standard tier of a run slot (level 1: the slot's own price and capacity).
pub fn standard_run_tier(
    gamma: f64,
    price_cents: i64,
    capacity: i32,
    d_pp_s_per_km: f64,
) -> RunTier {
    RunTier {
        level: 1,
        name: "standard".into(),
        share: gamma,
        weight: 1.0,
        price_cents,
        capacity,
        expected_revenue_cents: price_cents * capacity as i64,
        d_s_per_km: d_pp_s_per_km,
    }
}

/// Publish a slot's levels above 1 (inside the publish transaction). A level the new run does not
/// sell keeps its row with capacity 0; a capacity below what is sold and held refuses the publish.
pub async fn publish_tiers(
    conn: &mut PgConnection,
    zone: &ZoneCode,
    start: SlotStart,
    tiers: &[RunTier],
    now: DateTime<Utc>,
) -> Result<(), TierError> {
    let express = tiers.iter().find(|t| t.level == EXPRESS);
    let r = match express {
        Some(t) => {
            sqlx::query("INSERT INTO slot_tiers (zone, start_at, level, price_cents, capacity, weight, updated_at) VALUES ($1, $2, $3, $4, $5, $6, $7)
                 ON CONFLICT (zone, start_at, level) DO UPDATE SET price_cents = EXCLUDED.price_cents, capacity = EXCLUDED.capacity, weight = EXCLUDED.weight, updated_at = EXCLUDED.updated_at")
                .bind(zone.as_str())
                .bind(start.at())
                .bind(EXPRESS as i16)
                .bind(t.price_cents)
                .bind(t.capacity)
                .bind(t.weight)
                .bind(now)
                .execute(&mut *conn)
                .await
        }
        None => {
            sqlx::query("UPDATE slot_tiers SET capacity = 0, updated_at = $4 WHERE zone = $1 AND start_at = $2 AND level = $3")
                .bind(zone.as_str())
                .bind(start.at())
                .bind(EXPRESS as i16)
                .bind(now)
                .execute(&mut *conn)
                .await
        }
    };
    match r {
        Ok(_) => Ok(()),
        Err(e) if crate::infra::db::is_check_violation(&e, "slot_tiers_not_oversold") => {
            Err(TierError::CapacityBelowSold(format!(
                "zone {zone} at {}: the new express capacity is below the express passes sold or held",
                start.at().to_rfc3339()
            )))
        }
        Err(e) => Err(e.into()),
    }
}

#[derive(sqlx::FromRow)]
struct SlotTierRow {
    start_at: DateTime<Utc>,
    level: i16,
    price_cents: i64,
    capacity: i32,
    sold: i32,
    live_held: i32,
    published: bool,
}

/// The levels above 1 of a zone's slots in [from, to), by slot start (`held` counts open,
/// unexpired quotes of the level, like the slot's own).
pub async fn slot_tiers(
    pool: &sqlx::PgPool,
    zone: &ZoneCode,
    from: DateTime<Utc>,
    to: DateTime<Utc>,
    now: DateTime<Utc>,
) -> Result<HashMap<DateTime<Utc>, Vec<Tier>>, TierError> {
    let rows = sqlx::query_as::<_, SlotTierRow>(
        "SELECT t.start_at, t.level, t.price_cents, t.capacity, t.sold,
                (SELECT count(*) FROM quotes q WHERE q.zone = t.zone AND q.start_at = t.start_at AND q.level = t.level AND q.status = 'open' AND q.expires_at > $4)::int AS live_held,
                s.status = 'published' AS published
         FROM slot_tiers t JOIN slots s ON s.zone = t.zone AND s.start_at = t.start_at
         WHERE t.zone = $1 AND t.start_at >= $2 AND t.start_at < $3 AND (t.capacity > 0 OR t.sold > 0)
         ORDER BY t.start_at, t.level",
    )
    .bind(zone.as_str())
    .bind(from)
    .bind(to)
    .bind(now)
    .fetch_all(pool)
    .await?;
    let mut out: HashMap<DateTime<Utc>, Vec<Tier>> = HashMap::new();
    for r in rows {
        let level = r.level as u8;
        out.entry(r.start_at).or_default().push(Tier {
            level,
            name: market_sim::tiers::level_name(level).into(),
            price_cents: r.price_cents,
            capacity: r.capacity,
            sold: r.sold,
            available: if r.published {
                (r.capacity - r.sold - r.live_held).max(0)
            } else {
                0
            },
        });
    }
    Ok(out)
}

/// The standard tier of a slot (level 1: the slot's own figures).
pub fn standard_tier(price_cents: i64, capacity: i32, sold: i32, available: i32) -> Tier {
    Tier {
        level: 1,
        name: "standard".into(),
        price_cents,
        capacity,
        sold,
        available,
    }
}

/// Check a quote's level: 1 or 2 (`None` is 1).
pub fn parse_level(level: Option<i64>) -> Result<u8, String> {
    match level {
        None | Some(1) => Ok(1),
        Some(2) => Ok(EXPRESS),
        Some(l) => Err(format!("level is 1 (standard) or 2 (express), got {l}")),
    }
}

/// Hold one unit of a level above 1 of a published slot that is not over; its price, or `None`.
pub async fn hold_unit(
    conn: &mut PgConnection,
    zone: &ZoneCode,
    start: SlotStart,
    level: u8,
    now: DateTime<Utc>,
) -> Result<Option<i64>, sqlx::Error> {
    sqlx::query_scalar(
        "UPDATE slot_tiers t SET held = t.held + 1 FROM slots s
         WHERE t.zone = $1 AND t.start_at = $2 AND t.level = $3 AND s.zone = t.zone AND s.start_at = t.start_at
           AND s.status = 'published' AND s.end_at > $4 AND t.sold + t.held < t.capacity
         RETURNING t.price_cents",
    )
    .bind(zone.as_str())
    .bind(start.at())
    .bind(level as i16)
    .bind(now)
    .fetch_optional(&mut *conn)
    .await
}

/// Whether the slot sells this level at all (a row with capacity).
pub async fn sells_level(
    conn: &mut PgConnection,
    zone: &ZoneCode,
    start: SlotStart,
    level: u8,
) -> Result<bool, sqlx::Error> {
    sqlx::query_scalar("SELECT EXISTS (SELECT 1 FROM slot_tiers WHERE zone = $1 AND start_at = $2 AND level = $3 AND capacity > 0)")
        .bind(zone.as_str())
        .bind(start.at())
        .bind(level as i16)
        .fetch_one(&mut *conn)
        .await
}

/// Give back `n` held units of a level above 1 (expired or replaced quotes).
pub async fn release_held(
    conn: &mut PgConnection,
    zone: &str,
    start: DateTime<Utc>,
    level: i16,
    n: i32,
) -> Result<(), sqlx::Error> {
    sqlx::query(
        "UPDATE slot_tiers SET held = held - $4 WHERE zone = $1 AND start_at = $2 AND level = $3",
    )
    .bind(zone)
    .bind(start)
    .bind(level)
    .bind(n)
    .execute(&mut *conn)
    .await?;
    Ok(())
}

/// A cancelled pass of a level above 1 gives its sold unit back.
pub async fn unsell(
    conn: &mut PgConnection,
    zone: &str,
    start: DateTime<Utc>,
    level: i16,
) -> Result<(), sqlx::Error> {
    sqlx::query(
        "UPDATE slot_tiers SET sold = sold - 1 WHERE zone = $1 AND start_at = $2 AND level = $3",
    )
    .bind(zone)
    .bind(start)
    .bind(level)
    .execute(&mut *conn)
    .await?;
    Ok(())
}

/// Passes and revenue per level of settled zone-hours (the payout report's `levels`).
#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema, sqlx::FromRow)]
pub struct LevelLine {
    pub zone: String,
    #[sqlx(rename = "start_at")]
    pub start: DateTime<Utc>,
    pub level: i16,
    pub passes: i64,
    pub revenue_cents: i64,
}

/// The active passes of the given settlements' zone-hours, per level.
pub async fn passes_by_level(
    pool: &sqlx::PgPool,
    settlement_ids: &[String],
) -> Result<Vec<LevelLine>, TierError> {
    Ok(sqlx::query_as::<_, LevelLine>(
        "SELECT p.zone, p.start_at, p.level, count(*)::bigint AS passes, COALESCE(SUM(p.price_cents), 0)::bigint AS revenue_cents
         FROM passes p JOIN settlements s ON s.zone = p.zone AND s.start_at = p.start_at
         WHERE s.id::text = ANY($1) AND p.status = 'active'
         GROUP BY p.zone, p.start_at, p.level ORDER BY p.zone, p.start_at, p.level",
    )
    .bind(settlement_ids)
    .fetch_all(pool)
    .await?)
}
