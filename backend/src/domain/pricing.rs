//! Pricing runs: market_sim decides gamma, tau and price for every zone-hour of a day; the run
//! is stored as a draft with its provenance, shown, then published into purchasable slots.

use std::collections::HashMap;

use chrono::{DateTime, NaiveDate, Utc};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use sqlx::PgPool;
use uuid::Uuid;

use crate::domain::audit;
use crate::domain::auth::CurrentUser;
use crate::domain::delay_tables::{self, CachedTable, DelayTableError};
use crate::domain::feed_cache::FeedCache;
use crate::domain::policy::{self, ZonePolicy, ENTRANCES_PER_ZONE};
use crate::domain::{parse_date, FieldError, SlotStart, ZoneCode};
use crate::infra::city_clock::LocalHour;
use crate::infra::config::Config;

/// Why a pricing run was not made, published or shown, or a market view not computed.
#[derive(Debug, thiserror::Error)]
pub enum PricingError {
    #[error(transparent)]
    Invalid(#[from] FieldError),
    /// A zone's policy that the market cannot price with its delay table (a `target_gamma` no
    /// cell of the table reaches at the hour's flow, say): a conflict between the stored policy
    /// and the table, rather than a refusal of the request's fields or a server error.
    #[error("the zone's policy cannot be priced with its delay table: {0}")]
    Infeasible(String),
    #[error("pricing run not found")]
    UnknownRun,
    #[error("zone not found")]
    UnknownZone,
    #[error("this pricing run is already published")]
    AlreadyPublished,
    /// Publishing would set a slot's capacity below what it has sold and held.
    #[error("zone {zone} at {}: the new capacity {capacity} is below the {taken} passes sold or held", .start.to_rfc3339())]
    CapacityBelowSold {
        zone: String,
        start: DateTime<Utc>,
        capacity: i32,
        taken: i32,
    },
    #[error(transparent)]
    DelayTable(#[from] DelayTableError),
    #[error(transparent)]
    Tier(#[from] crate::domain::tiers::TierError),
    #[error(transparent)]
    Db(#[from] sqlx::Error),
    #[error(transparent)]
    Internal(#[from] anyhow::Error),
    /// The error of another concept's service (the audit log, zones, tiers), kept whole for its
    /// own mapping (`crate::api::problems`).
    #[error(transparent)]
    Upstream(anyhow::Error),
}

impl PricingError {
    pub fn upstream(e: impl std::error::Error + Send + Sync + 'static) -> Self {
        PricingError::Upstream(anyhow::Error::new(e))
    }
}

/// Persons in the synthetic population of a pricing run, and its seed.
pub const POPULATION_N: usize = 10_000;
pub const POPULATION_SEED: u64 = 42;
/// The wage law of the synthetic population: New York's (BLS OEWS May 2025), recorded in every
/// run's provenance.
pub const WAGES: market_sim::Wages = market_sim::Wages::Nyc;

#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema, sqlx::FromRow)]
pub struct RunSlot {
    pub zone: String,
    #[sqlx(rename = "start_at")]
    pub start: DateTime<Utc>,
    pub flow_veh_h: f64,
    pub trips_per_h: f64,
    pub gamma: f64,
    pub tau: f64,
    pub price_cents: i64,
    pub capacity: i32,
    pub expected_revenue_cents: i64,
    pub c_r_usd_per_trip: f64,
    pub welfare_usd_per_h: f64,
    pub rebate_cents_per_non_buyer: i64,
    pub d_pp_s_per_km: f64,
    pub d_npp_s_per_km: f64,
    pub d_benchmark_s_per_km: f64,
    pub feasible: bool,
    pub city_share: f64,
    /// The levels on sale: level 1 (standard, the slot's own price and capacity) and, when the
    /// zone policy has an express tier, level 2 (see `tiers`).
    #[sqlx(skip)]
    #[serde(default)]
    pub tiers: Vec<crate::domain::tiers::RunTier>,
}

#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema)]
pub struct RunTotals {
    pub trips: f64,
    pub capacity: i64,
    pub expected_revenue_cents: i64,
    /// Integral of the hourly welfare rate over the day [$ per day].
    pub welfare_usd_per_day: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema)]
pub struct PricingRun {
    pub id: Uuid,
    pub date: NaiveDate,
    pub zones: Vec<String>,
    pub status: RunStatus,
    #[schema(value_type = Object)]
    pub provenance: serde_json::Value,
    pub compute_ms: f64,
    pub created_at: DateTime<Utc>,
    pub published_at: Option<DateTime<Utc>>,
    pub totals: RunTotals,
    pub slots: Vec<RunSlot>,
}

fn scenario_of(p: &ZonePolicy) -> market_sim::Scenario {
    market_sim::Scenario::from_number(p.scenario).unwrap_or(market_sim::Scenario::S1)
}

/// Decide every (zone, hour) of a day: `hours` are the local day's slots, each priced with the
/// demand profile's flow of its local hour. Pure computation (runs on the blocking pool).
pub fn decide_day(
    tables: &[std::sync::Arc<market_sim::DelayTable>],
    policies: &[ZonePolicy],
    hours: &[LocalHour],
) -> Result<Vec<RunSlot>, String> {
    let mut pops: HashMap<u8, market_sim::Population> = HashMap::new();
    for p in policies {
        pops.entry(p.scenario).or_insert_with(|| {
            market_sim::Population::sample_wages(
                POPULATION_N,
                POPULATION_SEED,
                scenario_of(p),
                WAGES,
            )
        });
    }
    let work: Vec<(usize, usize)> = (0..policies.len())
        .flat_map(|z| (0..hours.len()).map(move |i| (z, i)))
        .collect();
    let flows: Vec<[f64; 24]> = policies.iter().map(|p| p.hourly_flows()).collect();
    work.par_iter()
        .map(|&(z, i)| {
            let p = &policies[z];
            let (start, h) = (hours[i].start, hours[i].hour as usize);
            let flow = flows[z][h];
            let trips = ENTRANCES_PER_ZONE * flow;
            if flow <= 0.0 {
                return Ok(idle_slot(p, start, flow));
            }
            // Each zone's delays come from its own controller's table.
            let table = tables[z].as_ref();
            let table_flow = table.clamp_flow(flow);
            let d = market_sim::decide(
                table,
                &pops[&p.scenario],
                table_flow,
                trips,
                &p.market_policy(),
            )
            .map_err(|e| format!("zone {} hour {h}: {e}", p.zone))?;
            Ok(RunSlot {
                zone: p.zone.clone(),
                start,
                flow_veh_h: flow,
                trips_per_h: trips,
                gamma: d.gamma,
                tau: d.tau,
                price_cents: d.settlement.price_cents,
                capacity: d.settlement.passes_sold.min(i32::MAX as u64) as i32,
                expected_revenue_cents: d.settlement.revenue_cents,
                c_r_usd_per_trip: d.c_r_usd_per_trip,
                welfare_usd_per_h: d.benefit_usd_per_h,
                rebate_cents_per_non_buyer: d.settlement.rebate_cents_per_non_entitled_trip,
                d_pp_s_per_km: d.d_pp_s_per_km,
                d_npp_s_per_km: d.d_npp_s_per_km,
                d_benchmark_s_per_km: d.d_benchmark_s_per_km,
                feasible: d.feasible,
                city_share: p.city_share,
                tiers: Vec::new(),
            })
        })
        .collect()
}

/// A zone-hour without traffic: nothing on sale.
fn idle_slot(p: &ZonePolicy, start: DateTime<Utc>, flow: f64) -> RunSlot {
    RunSlot {
        zone: p.zone.clone(),
        start,
        flow_veh_h: flow,
        trips_per_h: 0.0,
        gamma: 0.0,
        tau: 0.0,
        price_cents: 0,
        capacity: 0,
        expected_revenue_cents: 0,
        c_r_usd_per_trip: 0.0,
        welfare_usd_per_h: 0.0,
        rebate_cents_per_non_buyer: 0,
        d_pp_s_per_km: 0.0,
        d_npp_s_per_km: 0.0,
        d_benchmark_s_per_km: 0.0,
        feasible: true,
        city_share: p.city_share,
        tiers: Vec::new(),
    }
}

pub fn totals(slots: &[RunSlot]) -> RunTotals {
    RunTotals {
        trips: slots.iter().map(|s| s.trips_per_h).sum(),
        capacity: slots.iter().map(|s| s.capacity as i64).sum(),
        expected_revenue_cents: slots.iter().map(|s| s.expected_revenue_cents).sum(),
        welfare_usd_per_day: slots.iter().map(|s| s.welfare_usd_per_h).sum(),
    }
}

/// Zones to price: the given codes (each must exist) or all zones.
async fn resolve_zones(
    pool: &PgPool,
    zones: Option<&[String]>,
) -> Result<Vec<String>, PricingError> {
    let all: Vec<String> =
        sqlx::query_scalar("SELECT code FROM zones ORDER BY grid_row, grid_col, code")
            .fetch_all(pool)
            .await?;
    match zones {
        None => {
            if all.is_empty() {
                return Err(FieldError::new("zones", "there are no zones to price").into());
            }
            Ok(all)
        }
        Some(list) => {
            if list.is_empty() {
                return Err(FieldError::new(
                    "zones",
                    "give at least one zone, or omit the field for all zones",
                )
                .into());
            }
            let mut out = Vec::new();
            for (i, z) in list.iter().enumerate() {
                let code =
                    ZoneCode::parse(z).map_err(|e| FieldError::new(format!("zones[{i}]"), e))?;
                if !all.contains(&code.to_string()) {
                    return Err(FieldError::new(
                        format!("zones[{i}]"),
                        format!("unknown zone {code}"),
                    )
                    .into());
                }
                if !out.contains(&code.to_string()) {
                    out.push(code.to_string());
                }
            }
            Ok(out)
        }
    }
}

/// A zone's policy that the market cannot price with its delay table ([`PricingError::Infeasible`]).
fn infeasible(e: impl std::fmt::Display) -> PricingError {
    PricingError::Infeasible(e.to_string())
}

/// A pricing run decided but not stored yet: what [`prepare_run`] decided, before the express
/// tiers are priced ([`tier_inputs`], [`apply_tiers`]) and the run stored ([`store_run`]).
pub struct PreparedRun {
    pub date: NaiveDate,
    pub zones: Vec<String>,
    pub policies: Vec<ZonePolicy>,
    /// One delay table per controller in use.
    pub by_controller: std::collections::BTreeMap<String, CachedTable>,
    pub slots: Vec<RunSlot>,
    /// When the computation started (the run's `compute_ms` is measured from it).
    pub started: std::time::Instant,
}

/// Create a draft pricing run (the API, the dashboard, the demo seed and the simulated day):
/// decided ([`prepare_run`]), its express tiers priced ([`crate::domain::tiers::price_express`]),
/// stored ([`store_run`]).
pub async fn create_run(
    pool: &PgPool,
    cache: &delay_tables::Cache,
    now: DateTime<Utc>,
    config: &Config,
    actor: Option<&CurrentUser>,
    date: &str,
    zones: Option<&[String]>,
) -> Result<PricingRun, PricingError> {
    let mut run = prepare_run(pool, cache, now, config, date, zones).await?;
    let (tier_zones, hours) = tier_inputs(&run);
    let priced = crate::domain::tiers::price_express(
        pool,
        config.sweep,
        now,
        POPULATION,
        &tier_zones,
        &hours,
    )
    .await?;
    apply_tiers(&mut run, priced);
    store_run(pool, now, config, actor, run).await
}

/// Check the date (today or later by the city's clock at `now`, at most a year ahead) and the
/// zones, load the policies and their delay tables (from `cache`, computed once), and decide
/// every zone-hour of the day. The first step of a pricing run.
pub async fn prepare_run(
    pool: &PgPool,
    cache: &delay_tables::Cache,
    now: DateTime<Utc>,
    config: &Config,
    date: &str,
    zones: Option<&[String]>,
) -> Result<PreparedRun, PricingError> {
    let date = parse_date(date).map_err(|e| FieldError::new("date", e))?;
    let today = config.city_tz.date_of(now);
    if date < today {
        return Err(
            FieldError::new("date", format!("{date} is in the past (today is {today})")).into(),
        );
    }
    if date > today + chrono::Duration::days(366) {
        return Err(FieldError::new("date", "a date at most a year ahead").into());
    }
    let zones = resolve_zones(pool, zones).await?;
    let mut conn = pool.acquire().await?;
    let mut policies = Vec::new();
    for z in &zones {
        policies.push(policy::load(&mut conn, z).await?);
    }
    drop(conn);
    // One delay table per controller in use (computed once, cached).
    let mut by_controller: std::collections::BTreeMap<String, CachedTable> = Default::default();
    for p in &policies {
        if !by_controller.contains_key(&p.controller) {
            let params = crate::domain::sweeps::SweepParams::chosen(config.sweep)
                .for_controller(&p.controller);
            let t = delay_tables::get_or_compute(pool, cache, now, &params).await?;
            by_controller.insert(p.controller.clone(), t);
        }
    }
    if by_controller.is_empty() {
        return Err(FieldError::new("zones", "no zone to price").into());
    }
    let tables: Vec<_> = policies
        .iter()
        .map(|p| by_controller[&p.controller].table.clone())
        .collect();
    let started = std::time::Instant::now();
    let hours = config.city_tz.day_hours(date);
    let pol = policies.clone();
    let slots = tokio::task::spawn_blocking(move || decide_day(&tables, &pol, &hours))
        .await
        .map_err(anyhow::Error::from)?
        .map_err(PricingError::Infeasible)?;
    Ok(PreparedRun {
        date,
        zones,
        policies,
        by_controller,
        slots,
        started,
    })
}

/// The run's provenance: scenarios, policies, population, delay tables, code and time zone.
fn provenance(run: &PreparedRun, config: &Config) -> serde_json::Value {
    let policies = &run.policies;
    let by_controller = &run.by_controller;
    let table = by_controller
        .values()
        .next()
        .expect("a prepared run has a delay table");
    serde_json::json!({
        "scenarios": policies.iter().map(|p| (p.zone.clone(), p.scenario)).collect::<HashMap<_, _>>(),
        "policies": policies,
        "population": {"n": POPULATION_N, "seed": POPULATION_SEED, "source": "market_sim::Population::sample_wages", "wages": WAGES.name()},
        "delay_table_id": table.id,
        "delay_tables": by_controller.iter().map(|(c, t)| (c.clone(), t.id)).collect::<HashMap<_, _>>(),
        "controllers": policies.iter().map(|p| (p.zone.clone(), p.controller.clone())).collect::<HashMap<_, _>>(),
        "delay_table_params": crate::domain::sweeps::SweepParams::chosen(config.sweep).for_controller(&policies[0].controller),
        "code_version": {"backend": env!("CARGO_PKG_VERSION"), "git": option_env!("PP_GIT_SHA").unwrap_or("unknown")},
        "time_zone": config.city_tz.name(),
        "optimizer": "market_sim::decide (consistent accounting: benefit = c_r x trips per hour)",
    })
}

/// Store a prepared run as a draft (at `now`, by `actor` or the system), audit-logged, and read
/// it back. The last step of a pricing run.
pub async fn store_run(
    pool: &PgPool,
    now: DateTime<Utc>,
    config: &Config,
    actor: Option<&CurrentUser>,
    run: PreparedRun,
) -> Result<PricingRun, PricingError> {
    let compute_ms = run.started.elapsed().as_secs_f64() * 1000.0;
    let id = Uuid::new_v4();
    let provenance = provenance(&run, config);
    let (date, zones) = (run.date, &run.zones);
    let mut tx = pool.begin().await?;
    sqlx::query("INSERT INTO pricing_runs (id, run_date, zones, status, provenance, compute_ms, created_by, created_at) VALUES ($1, $2, $3, 'draft', $4, $5, $6, $7)")
        .bind(id)
        .bind(date)
        .bind(zones)
        .bind(&provenance)
        .bind(compute_ms)
        .bind(actor.map(|a| a.id))
        .bind(now)
        .execute(&mut *tx)
        .await?;
    for s in &run.slots {
        insert_run_slot(&mut tx, id, s).await?;
    }
    let details = serde_json::json!({"date": date, "zones": zones, "compute_ms": compute_ms});
    match actor {
        Some(a) => audit::record(&mut tx, a, "pricing.run", &id.to_string(), details, now).await,
        None => {
            audit::record_as(
                &mut tx,
                None,
                "system",
                "pricing.run",
                &id.to_string(),
                details,
                now,
            )
            .await
        }
    }
    .map_err(PricingError::upstream)?;
    tx.commit().await?;
    load_run(pool, id).await
}

/// Store one slot of a run, with its tiers.
async fn insert_run_slot(
    tx: &mut sqlx::PgConnection,
    id: Uuid,
    s: &RunSlot,
) -> Result<(), PricingError> {
    sqlx::query(
        "INSERT INTO pricing_run_slots (run_id, zone, start_at, flow_veh_h, trips_per_h, gamma, tau, price_cents, capacity, expected_revenue_cents, c_r_usd_per_trip,
           welfare_usd_per_h, rebate_cents_per_non_buyer, d_pp_s_per_km, d_npp_s_per_km, d_benchmark_s_per_km, feasible, city_share)
         VALUES ($1,$2,$3,$4,$5,$6,$7,$8,$9,$10,$11,$12,$13,$14,$15,$16,$17,$18)",
    )
    .bind(id)
    .bind(&s.zone)
    .bind(s.start)
    .bind(s.flow_veh_h)
    .bind(s.trips_per_h)
    .bind(s.gamma)
    .bind(s.tau)
    .bind(s.price_cents)
    .bind(s.capacity)
    .bind(s.expected_revenue_cents)
    .bind(finite(s.c_r_usd_per_trip))
    .bind(finite(s.welfare_usd_per_h))
    .bind(s.rebate_cents_per_non_buyer)
    .bind(finite(s.d_pp_s_per_km))
    .bind(finite(s.d_npp_s_per_km))
    .bind(finite(s.d_benchmark_s_per_km))
    .bind(s.feasible)
    .bind(s.city_share)
    .execute(&mut *tx)
    .await?;
    crate::domain::tiers::store_run_tiers(tx, id, &s.zone, s.start, &s.tiers)
        .await
        .map_err(PricingError::upstream)?;
    Ok(())
}

/// The population of every pricing run: (n, seed, wage law).
pub const POPULATION: (usize, u64, market_sim::Wages) = (POPULATION_N, POPULATION_SEED, WAGES);

/// What the express tiers are priced from ([`crate::domain::tiers::price_express`], with
/// [`POPULATION`]): zones with an express tier, and the decided hours.
pub fn tier_inputs(
    run: &PreparedRun,
) -> (
    Vec<Option<crate::domain::tiers::ZoneTier>>,
    Vec<crate::domain::tiers::DecidedHour>,
) {
    let policies = &run.policies;
    let zones: Vec<_> = policies
        .iter()
        .map(|p| {
            (p.express_share > 0.0).then(|| crate::domain::tiers::ZoneTier {
                controller: p.controller.clone(),
                scenario: p.scenario,
                share: p.express_share,
                weight: p.express_weight,
            })
        })
        .collect();
    let index: HashMap<&str, usize> = policies
        .iter()
        .enumerate()
        .map(|(i, p)| (p.zone.as_str(), i))
        .collect();
    let hours: Vec<_> = run
        .slots
        .iter()
        .map(|s| crate::domain::tiers::DecidedHour {
            zone: index[s.zone.as_str()],
            flow_veh_h: s.flow_veh_h,
            trips_per_h: s.trips_per_h,
            gamma: s.gamma,
            tau: s.tau,
            capacity: s.capacity,
            city_share: s.city_share,
        })
        .collect();
    (zones, hours)
}

/// Zones with an express tier: both tiers of each decided hour priced together (the slot keeps
/// level 1's price and capacity; see `tiers`).
pub fn apply_tiers(run: &mut PreparedRun, priced: Vec<Option<crate::domain::tiers::PricedTiers>>) {
    for (s, t) in run.slots.iter_mut().zip(priced) {
        if let Some(t) = t {
            s.price_cents = t.tiers[0].price_cents;
            s.expected_revenue_cents = t.expected_revenue_cents;
            s.rebate_cents_per_non_buyer = t.rebate_cents_per_non_buyer;
            s.tiers = t.tiers;
        }
    }
}

fn finite(v: f64) -> f64 {
    if v.is_finite() {
        v
    } else {
        0.0
    }
}

use crate::domain::RunStatus;

/// A row of `pricing_runs`, as `load_run` reads it.
#[derive(sqlx::FromRow)]
struct PricingRunRow {
    run_date: NaiveDate,
    zones: Vec<String>,
    status: RunStatus,
    provenance: serde_json::Value,
    compute_ms: f64,
    created_at: DateTime<Utc>,
    published_at: Option<DateTime<Utc>>,
}

pub async fn load_run(pool: &PgPool, id: Uuid) -> Result<PricingRun, PricingError> {
    let r = sqlx::query_as::<_, PricingRunRow>("SELECT * FROM pricing_runs WHERE id = $1")
        .bind(id)
        .fetch_optional(pool)
        .await?
        .ok_or(PricingError::UnknownRun)?;
    let mut slots: Vec<RunSlot> = sqlx::query_as::<_, RunSlot>(
        "SELECT * FROM pricing_run_slots WHERE run_id = $1 ORDER BY zone, start_at",
    )
    .bind(id)
    .fetch_all(pool)
    .await?;
    let mut tiers = crate::domain::tiers::load_run_tiers(pool, id)
        .await
        .map_err(PricingError::upstream)?;
    for s in &mut slots {
        s.tiers = tiers.remove(&(s.zone.clone(), s.start)).unwrap_or_else(|| {
            vec![crate::domain::tiers::standard_run_tier(
                s.gamma,
                s.price_cents,
                s.capacity,
                s.d_pp_s_per_km,
            )]
        });
    }
    Ok(PricingRun {
        id,
        date: r.run_date,
        zones: r.zones,
        status: r.status,
        provenance: r.provenance,
        compute_ms: r.compute_ms,
        created_at: r.created_at,
        published_at: r.published_at,
        totals: totals(&slots),
        slots,
    })
}

/// Publish a draft run (at `now`): its slots become purchasable. Slots with sales keep their
/// sold count; a capacity below what is sold and held refuses the whole publish. This
/// process's cached feeds are dropped (`feed_cache`).
pub async fn publish(
    pool: &PgPool,
    feed_cache: &FeedCache,
    now: DateTime<Utc>,
    actor: Option<&CurrentUser>,
    id: Uuid,
) -> Result<PricingRun, PricingError> {
    let run = load_run(pool, id).await?;
    let mut tx = pool.begin().await?;
    let status: RunStatus =
        sqlx::query_scalar("SELECT status FROM pricing_runs WHERE id = $1 FOR UPDATE")
            .bind(id)
            .fetch_one(&mut *tx)
            .await?;
    if status != RunStatus::Draft {
        return Err(PricingError::AlreadyPublished);
    }
    for s in &run.slots {
        publish_slot(&mut tx, id, s, now).await?;
    }
    sqlx::query("UPDATE pricing_runs SET status = 'published', published_at = $2, published_by = $3 WHERE id = $1").bind(id).bind(now).bind(actor.map(|a| a.id)).execute(&mut *tx).await?;
    let details =
        serde_json::json!({"date": run.date, "zones": run.zones, "slots": run.slots.len()});
    match actor {
        Some(a) => {
            audit::record(&mut tx, a, "pricing.publish", &id.to_string(), details, now).await
        }
        None => {
            audit::record_as(
                &mut tx,
                None,
                "system",
                "pricing.publish",
                &id.to_string(),
                details,
                now,
            )
            .await
        }
    }
    .map_err(PricingError::upstream)?;
    tx.commit().await?;
    // Published slots may change tau: no feed of this process may outlive them.
    feed_cache.clear();
    load_run(pool, id).await
}

/// Publish one slot of run `id` inside the publish transaction (a step of [`publish`]).
async fn publish_slot(
    tx: &mut sqlx::PgConnection,
    id: Uuid,
    s: &RunSlot,
    now: DateTime<Utc>,
) -> Result<(), PricingError> {
    let zone = ZoneCode::parse(&s.zone).map_err(|e| anyhow::anyhow!(e))?;
    let start = SlotStart::from_datetime(s.start).map_err(|e| anyhow::anyhow!(e))?;
    crate::domain::quotes::release_expired(&mut *tx, Some((&zone, start)), now).await?;
    let over = s.start + chrono::Duration::hours(1) <= now;
    let existing = sqlx::query_as::<_, (i32, i32)>(
        "SELECT sold, held FROM slots WHERE zone = $1 AND start_at = $2 FOR UPDATE",
    )
    .bind(&s.zone)
    .bind(s.start)
    .fetch_optional(&mut *tx)
    .await?;
    if existing.is_some() && over {
        // An hour that is over keeps what it had (and is not checked against the new run).
        return Ok(());
    }
    if let Some((sold, held)) = existing {
        let taken = sold + held;
        if s.capacity < taken {
            return Err(PricingError::CapacityBelowSold {
                zone: s.zone.clone(),
                start: s.start,
                capacity: s.capacity,
                taken,
            });
        }
    }
    let status = if s.start + chrono::Duration::hours(1) <= now {
        crate::domain::SlotStatus::Closed
    } else {
        crate::domain::SlotStatus::Published
    };
    let req = crate::domain::zones::SlotUpsert {
        price_cents: s.price_cents,
        capacity: s.capacity,
        tau: s.tau,
        status,
    };
    crate::domain::zones::write_slot(&mut *tx, &zone, start, &req, now)
        .await
        .map_err(PricingError::upstream)?;
    sqlx::query("UPDATE slots SET expected_trips = $3, flow_veh_h = $4, city_share = $5, pricing_run = $6 WHERE zone = $1 AND start_at = $2")
        .bind(&s.zone)
        .bind(s.start)
        .bind(s.trips_per_h.floor().max(0.0) as i32)
        .bind(s.flow_veh_h)
        .bind(s.city_share)
        .bind(id)
        .execute(&mut *tx)
        .await?;
    crate::domain::tiers::publish_tiers(&mut *tx, &zone, start, &s.tiers, now)
        .await
        .map_err(PricingError::upstream)?;
    if status == crate::domain::SlotStatus::Published && s.capacity > 0 {
        crate::domain::forecasts::enqueue(&mut *tx, &s.zone, s.start, now).await?;
    }
    Ok(())
}

#[derive(Debug, Serialize, utoipa::ToSchema, sqlx::FromRow)]
pub struct RunSummary {
    pub id: Uuid,
    #[sqlx(rename = "run_date")]
    pub date: NaiveDate,
    pub status: RunStatus,
    pub zones: Vec<String>,
    pub created_at: DateTime<Utc>,
    pub published_at: Option<DateTime<Utc>>,
}

/// The runs of a local day (None: every day), newest first (at most 100).
pub async fn list_runs(
    pool: &PgPool,
    date: Option<NaiveDate>,
) -> Result<Vec<RunSummary>, sqlx::Error> {
    sqlx::query_as::<_, RunSummary>("SELECT id, run_date, status, zones, created_at, published_at FROM pricing_runs WHERE ($1::date IS NULL OR run_date = $1) ORDER BY created_at DESC LIMIT 100")
        .bind(date)
        .fetch_all(pool)
        .await
}

/// The market behind one zone-hour: the demand curve and the gamma x tau benefit grid, with the
/// point the policy chooses (for the admin dashboard).
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct MarketView {
    pub zone: String,
    pub start: DateTime<Utc>,
    pub flow_veh_h: f64,
    pub trips_per_h: f64,
    /// (price_usd, share buying) at the chosen tau: pairs of two numbers.
    #[schema(value_type = Vec<Vec<f64>>)]
    pub demand_curve: Vec<(f64, f64)>,
    #[schema(value_type = Vec<Object>)]
    pub grid: Vec<market_sim::GridCell>,
    pub chosen_gamma: f64,
    pub chosen_tau: f64,
    pub chosen_price_usd: f64,
    pub gammas: Vec<f64>,
    pub taus: Vec<f64>,
}

/// The market view of a zone-hour (its delay table from `cache`, computed at `now` if need be).
pub async fn market_view(
    pool: &PgPool,
    cache: &delay_tables::Cache,
    now: DateTime<Utc>,
    config: &Config,
    zone: &ZoneCode,
    start: SlotStart,
) -> Result<MarketView, PricingError> {
    let mut conn = pool.acquire().await?;
    if !crate::domain::zones::zone_exists(&mut conn, zone)
        .await
        .map_err(PricingError::upstream)?
    {
        return Err(PricingError::UnknownZone);
    }
    let p = policy::load(&mut conn, zone.as_str()).await?;
    drop(conn);
    let table = delay_tables::get_or_compute(
        pool,
        cache,
        now,
        &crate::domain::sweeps::SweepParams::chosen(config.sweep).for_controller(&p.controller),
    )
    .await?;
    let hour = config.city_tz.hour_of(start.at()) as usize;
    let flow = p.hourly_flows()[hour];
    let trips = ENTRANCES_PER_ZONE * flow;
    let tt = table.table.clone();
    let zone_s = zone.to_string();
    tokio::task::spawn_blocking(move || {
        let pop = market_sim::Population::sample_wages(
            POPULATION_N,
            POPULATION_SEED,
            scenario_of(&p),
            WAGES,
        );
        let mp = p.market_policy();
        let tf = tt.clamp_flow(flow.max(1.0));
        let d = market_sim::decide(&tt, &pop, tf, trips.max(1.0), &mp).map_err(infeasible)?;
        let grid =
            market_sim::benefit_grid(&tt, &pop, tf, trips.max(1.0), &mp).map_err(infeasible)?;
        let tau_for_curve = if d.tau > 0.0 {
            d.tau
        } else {
            tt.taus()[tt.taus().len() / 2]
        };
        let gamma_for_cell = if d.gamma > 0.0 {
            d.gamma
        } else {
            tt.gammas()[0]
        };
        let demand_curve = match tt.cell(tf, gamma_for_cell, tau_for_curve) {
            Some(cell) => {
                let wtps = market_sim::market::wtps_for_cell(&pop, &cell);
                let max = wtps.iter().cloned().fold(0.0f64, f64::max).max(0.01);
                let prices: Vec<f64> = (0..=40).map(|i| max * i as f64 / 40.0).collect();
                market_sim::demand_curve(&wtps, &prices)
            }
            None => Vec::new(),
        };
        Ok(MarketView {
            zone: zone_s,
            start: start.at(),
            flow_veh_h: flow,
            trips_per_h: trips,
            demand_curve,
            grid,
            chosen_gamma: d.gamma,
            chosen_tau: d.tau,
            chosen_price_usd: d.price_usd,
            gammas: tt.gammas().to_vec(),
            taus: tt.taus().to_vec(),
        })
    })
    .await
    .map_err(anyhow::Error::from)?
}
