//! Pricing runs: market_sim decides gamma, tau and price for every zone-hour of a day; the run
//! is stored as a draft with its provenance, shown, then published into purchasable slots.

use std::collections::HashMap;

use axum::extract::State;
use axum::http::StatusCode;
use chrono::{DateTime, NaiveDate, Utc};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use uuid::Uuid;

use crate::api::error::{AppError, AppResult};
use crate::api::extract::{ApiJson, ApiPath, ApiQuery};
use crate::domain::audit;
use crate::domain::auth::{Admin, CurrentUser};
use crate::domain::delay_tables::{self, CachedTable};
use crate::domain::policy::{self, ZonePolicy, ENTRANCES_PER_ZONE};
use crate::domain::{parse_date, SlotStart, ZoneCode};
use crate::infra::city_clock::LocalHour;
use crate::state::AppState;

/// Persons in the synthetic population of a pricing run, and its seed.
pub const POPULATION_N: usize = 10_000;
pub const POPULATION_SEED: u64 = 42;
/// The wage law of the synthetic population: New York's (BLS OEWS May 2025), recorded in every
/// run's provenance.
pub const WAGES: market_sim::Wages = market_sim::Wages::Nyc;

#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RunRequest {
    /// The city's local day to price, `YYYY-MM-DD` (today or later by the city's clock; 23 or
    /// 25 hours when daylight saving starts or ends).
    #[schema(pattern = r"^20[2-9][0-9]-(0[1-9]|1[0-2])-(0[1-9]|1[0-9]|2[0-8])$")]
    pub date: String,
    /// Zone codes (default: all zones).
    #[serde(default)]
    #[schema(min_items = 1, max_items = 1000)]
    pub zones: Option<Vec<String>>,
}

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
                return Ok(RunSlot {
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
                });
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

pub fn totals(slots: &[RunSlot]) -> RunTotals {
    RunTotals {
        trips: slots.iter().map(|s| s.trips_per_h).sum(),
        capacity: slots.iter().map(|s| s.capacity as i64).sum(),
        expected_revenue_cents: slots.iter().map(|s| s.expected_revenue_cents).sum(),
        welfare_usd_per_day: slots.iter().map(|s| s.welfare_usd_per_h).sum(),
    }
}

/// Zones to price: the given codes (each must exist) or all zones.
async fn resolve_zones(state: &AppState, zones: Option<&[String]>) -> AppResult<Vec<String>> {
    let all: Vec<String> =
        sqlx::query_scalar("SELECT code FROM zones ORDER BY grid_row, grid_col, code")
            .fetch_all(&state.pool)
            .await?;
    match zones {
        None => {
            if all.is_empty() {
                return Err(AppError::invalid("zones", "there are no zones to price"));
            }
            Ok(all)
        }
        Some(list) => {
            if list.is_empty() {
                return Err(AppError::invalid(
                    "zones",
                    "give at least one zone, or omit the field for all zones",
                ));
            }
            let mut out = Vec::new();
            for (i, z) in list.iter().enumerate() {
                let code =
                    ZoneCode::parse(z).map_err(|e| AppError::invalid(format!("zones[{i}]"), e))?;
                if !all.contains(&code.to_string()) {
                    return Err(AppError::invalid(
                        format!("zones[{i}]"),
                        format!("unknown zone {code}"),
                    ));
                }
                if !out.contains(&code.to_string()) {
                    out.push(code.to_string());
                }
            }
            Ok(out)
        }
    }
}

/// A zone's policy that the market cannot price with its delay table (a `target_gamma` no cell of
/// the table reaches at the hour's flow, say): a conflict between the stored policy and the
/// table, 409 rather than a refusal of the request's fields or a server error.
fn infeasible(e: impl std::fmt::Display) -> AppError {
    AppError::conflict(
        "policy-infeasible",
        format!("the zone's policy cannot be priced with its delay table: {e}"),
    )
}

/// Create a draft pricing run (shared by the API, the dashboard and the demo seed).
pub async fn create_run(
    state: &AppState,
    actor: Option<&CurrentUser>,
    date: &str,
    zones: Option<&[String]>,
) -> AppResult<PricingRun> {
    let date = parse_date(date).map_err(|e| AppError::invalid("date", e))?;
    let today = state.config.city_tz.date_of(state.clock.now());
    if date < today {
        return Err(AppError::invalid(
            "date",
            format!("{date} is in the past (today is {today})"),
        ));
    }
    if date > today + chrono::Duration::days(366) {
        return Err(AppError::invalid("date", "a date at most a year ahead"));
    }
    let zones = resolve_zones(state, zones).await?;
    let mut conn = state.pool.acquire().await?;
    let mut policies = Vec::new();
    for z in &zones {
        policies.push(policy::load(&mut conn, z).await?);
    }
    drop(conn);
    // One delay table per controller in use (computed once, cached).
    let mut by_controller: std::collections::BTreeMap<String, CachedTable> = Default::default();
    for p in &policies {
        if !by_controller.contains_key(&p.controller) {
            let params = crate::domain::sweeps::SweepParams::chosen(state.config.sweep)
                .for_controller(&p.controller);
            let t = delay_tables::get_or_compute(
                &state.pool,
                &state.delay_cache,
                state.clock.now(),
                &params,
            )
            .await?;
            by_controller.insert(p.controller.clone(), t);
        }
    }
    let table = by_controller
        .values()
        .next()
        .cloned()
        .ok_or_else(|| AppError::invalid("zones", "no zone to price"))?;
    let tables: Vec<_> = policies
        .iter()
        .map(|p| by_controller[&p.controller].table.clone())
        .collect();
    let t0 = std::time::Instant::now();
    let hours = state.config.city_tz.day_hours(date);
    let pol = policies.clone();
    let mut slots = tokio::task::spawn_blocking(move || decide_day(&tables, &pol, &hours))
        .await
        .map_err(|e| AppError::Internal(e.into()))?
        .map_err(infeasible)?;
    price_tiers(state, &policies, &mut slots).await?;
    let compute_ms = t0.elapsed().as_secs_f64() * 1000.0;
    let now = state.clock.now();
    let id = Uuid::new_v4();
    let provenance = serde_json::json!({
        "scenarios": policies.iter().map(|p| (p.zone.clone(), p.scenario)).collect::<HashMap<_, _>>(),
        "policies": policies,
        "population": {"n": POPULATION_N, "seed": POPULATION_SEED, "source": "market_sim::Population::sample_wages", "wages": WAGES.name()},
        "delay_table_id": table.id,
        "delay_tables": by_controller.iter().map(|(c, t)| (c.clone(), t.id)).collect::<HashMap<_, _>>(),
        "controllers": policies.iter().map(|p| (p.zone.clone(), p.controller.clone())).collect::<HashMap<_, _>>(),
        "delay_table_params": crate::domain::sweeps::SweepParams::chosen(state.config.sweep).for_controller(&policies[0].controller),
        "code_version": {"backend": env!("CARGO_PKG_VERSION"), "git": option_env!("PP_GIT_SHA").unwrap_or("unknown")},
        "time_zone": state.config.city_tz.name(),
        "optimizer": "market_sim::decide (consistent accounting: benefit = c_r x trips per hour)",
    });
    let mut tx = state.pool.begin().await?;
    sqlx::query("INSERT INTO pricing_runs (id, run_date, zones, status, provenance, compute_ms, created_by, created_at) VALUES ($1, $2, $3, 'draft', $4, $5, $6, $7)")
        .bind(id)
        .bind(date)
        .bind(&zones)
        .bind(&provenance)
        .bind(compute_ms)
        .bind(actor.map(|a| a.id))
        .bind(now)
        .execute(&mut *tx)
        .await?;
    for s in &slots {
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
        crate::domain::tiers::store_run_tiers(&mut tx, id, &s.zone, s.start, &s.tiers).await?;
    }
    match actor {
        Some(a) => {
            audit::record(
                &mut tx,
                a,
                "pricing.run",
                &id.to_string(),
                serde_json::json!({"date": date, "zones": zones, "compute_ms": compute_ms}),
                now,
            )
            .await?
        }
        None => {
            audit::record_as(
                &mut tx,
                None,
                "system",
                "pricing.run",
                &id.to_string(),
                serde_json::json!({"date": date, "zones": zones, "compute_ms": compute_ms}),
                now,
            )
            .await?
        }
    }
    tx.commit().await?;
    load_run(state, id).await
}

/// Zones with an express tier: both tiers of each decided hour priced together (the slot keeps
/// level 1's price and capacity; see `tiers`).
async fn price_tiers(
    state: &AppState,
    policies: &[ZonePolicy],
    slots: &mut [RunSlot],
) -> AppResult<()> {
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
    let hours: Vec<_> = slots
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
    let population = (POPULATION_N, POPULATION_SEED, WAGES);
    let priced = crate::domain::tiers::price_express(state, population, &zones, &hours).await?;
    for (s, t) in slots.iter_mut().zip(priced) {
        if let Some(t) = t {
            s.price_cents = t.tiers[0].price_cents;
            s.expected_revenue_cents = t.expected_revenue_cents;
            s.rebate_cents_per_non_buyer = t.rebate_cents_per_non_buyer;
            s.tiers = t.tiers;
        }
    }
    Ok(())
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

pub async fn load_run(state: &AppState, id: Uuid) -> AppResult<PricingRun> {
    let r = sqlx::query_as::<_, PricingRunRow>("SELECT * FROM pricing_runs WHERE id = $1")
        .bind(id)
        .fetch_optional(&state.pool)
        .await?
        .ok_or_else(|| AppError::not_found("pricing run"))?;
    let mut slots: Vec<RunSlot> = sqlx::query_as::<_, RunSlot>(
        "SELECT * FROM pricing_run_slots WHERE run_id = $1 ORDER BY zone, start_at",
    )
    .bind(id)
    .fetch_all(&state.pool)
    .await?;
    let mut tiers = crate::domain::tiers::load_run_tiers(&state.pool, id).await?;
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

/// Publish a draft run: its slots become purchasable. Slots with sales keep their sold count; a
/// capacity below what is sold and held refuses the whole publish.
pub async fn publish(
    state: &AppState,
    actor: Option<&CurrentUser>,
    id: Uuid,
) -> AppResult<PricingRun> {
    let now = state.clock.now();
    let run = load_run(state, id).await?;
    let mut tx = state.pool.begin().await?;
    let status: RunStatus =
        sqlx::query_scalar("SELECT status FROM pricing_runs WHERE id = $1 FOR UPDATE")
            .bind(id)
            .fetch_one(&mut *tx)
            .await?;
    if status != RunStatus::Draft {
        return Err(AppError::conflict(
            "already-published",
            "this pricing run is already published",
        ));
    }
    for s in &run.slots {
        let zone = ZoneCode::parse(&s.zone).map_err(|e| AppError::Internal(anyhow::anyhow!(e)))?;
        let start = SlotStart::from_datetime(s.start)
            .map_err(|e| AppError::Internal(anyhow::anyhow!(e)))?;
        crate::domain::quotes::release_expired(&mut tx, Some((&zone, start)), now).await?;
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
            continue;
        }
        if let Some((sold, held)) = existing {
            let taken = sold + held;
            if s.capacity < taken {
                return Err(AppError::Conflict {
                    status: StatusCode::CONFLICT,
                    kind: "capacity-below-sold",
                    detail: format!(
                        "zone {} at {}: the new capacity {} is below the {} passes sold or held",
                        s.zone,
                        s.start.to_rfc3339(),
                        s.capacity,
                        taken
                    ),
                    field: Some("capacity".into()),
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
        crate::domain::zones::write_slot(&mut tx, &zone, start, &req, now).await?;
        sqlx::query("UPDATE slots SET expected_trips = $3, flow_veh_h = $4, city_share = $5, pricing_run = $6 WHERE zone = $1 AND start_at = $2")
            .bind(&s.zone)
            .bind(s.start)
            .bind(s.trips_per_h.floor().max(0.0) as i32)
            .bind(s.flow_veh_h)
            .bind(s.city_share)
            .bind(id)
            .execute(&mut *tx)
            .await?;
        crate::domain::tiers::publish_tiers(&mut tx, &zone, start, &s.tiers, now).await?;
        if status == crate::domain::SlotStatus::Published && s.capacity > 0 {
            crate::domain::forecasts::enqueue(&mut tx, &s.zone, s.start, now).await?;
        }
    }
    sqlx::query("UPDATE pricing_runs SET status = 'published', published_at = $2, published_by = $3 WHERE id = $1").bind(id).bind(now).bind(actor.map(|a| a.id)).execute(&mut *tx).await?;
    let details =
        serde_json::json!({"date": run.date, "zones": run.zones, "slots": run.slots.len()});
    match actor {
        Some(a) => {
            audit::record(&mut tx, a, "pricing.publish", &id.to_string(), details, now).await?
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
            .await?
        }
    }
    tx.commit().await?;
    // Published slots may change tau: no feed of this process may outlive them.
    state.feed_cache.clear();
    load_run(state, id).await
}

#[utoipa::path(post, path = "/api/v1/admin/pricing-runs", tag = "pricing", request_body = RunRequest,
    responses((status = 201, body = PricingRun),
              (status = 409, body = crate::api::error::Problem, description = "`policy-infeasible`: a zone's policy cannot be priced with its delay table"),
              (status = 422, body = crate::api::error::Problem, description = "a field is refused, `field` names it (also a date in the past or more than a year ahead, and unknown zones)")), security(("bearer" = [])))]
pub async fn post_run(
    State(state): State<AppState>,
    Admin(admin): Admin,
    ApiJson(req): ApiJson<RunRequest>,
) -> AppResult<(StatusCode, axum::Json<PricingRun>)> {
    Ok((
        StatusCode::CREATED,
        axum::Json(create_run(&state, Some(&admin), &req.date, req.zones.as_deref()).await?),
    ))
}

fn parse_run_id(raw: &str) -> AppResult<Uuid> {
    Uuid::parse_str(raw.trim()).map_err(|_| AppError::not_found("pricing run"))
}

#[utoipa::path(get, path = "/api/v1/admin/pricing-runs/{id}", tag = "pricing", params(("id" = String, Path)),
    responses((status = 200, body = PricingRun), (status = 404, body = crate::api::error::Problem)), security(("bearer" = [])))]
pub async fn get_run(
    State(state): State<AppState>,
    Admin(_): Admin,
    ApiPath(id): ApiPath<String>,
) -> AppResult<axum::Json<PricingRun>> {
    Ok(axum::Json(load_run(&state, parse_run_id(&id)?).await?))
}

#[utoipa::path(post, path = "/api/v1/admin/pricing-runs/{id}/publish", tag = "pricing", params(("id" = String, Path)),
    responses((status = 200, body = PricingRun), (status = 404, body = crate::api::error::Problem), (status = 409, body = crate::api::error::Problem)), security(("bearer" = [])))]
pub async fn post_publish(
    State(state): State<AppState>,
    Admin(admin): Admin,
    ApiPath(id): ApiPath<String>,
) -> AppResult<axum::Json<PricingRun>> {
    Ok(axum::Json(
        publish(&state, Some(&admin), parse_run_id(&id)?).await?,
    ))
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

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct RunsQuery {
    /// A local day of the city, `YYYY-MM-DD`: the runs pricing it.
    #[param(pattern = r"^20[2-9][0-9]-(0[1-9]|1[0-2])-(0[1-9]|1[0-9]|2[0-8])$")]
    pub date: Option<String>,
}

pub async fn list_runs(state: &AppState, date: Option<NaiveDate>) -> AppResult<Vec<RunSummary>> {
    Ok(sqlx::query_as::<_, RunSummary>("SELECT id, run_date, status, zones, created_at, published_at FROM pricing_runs WHERE ($1::date IS NULL OR run_date = $1) ORDER BY created_at DESC LIMIT 100")
        .bind(date)
        .fetch_all(&state.pool)
        .await?)
}

#[utoipa::path(get, path = "/api/v1/admin/pricing-runs", tag = "pricing", params(RunsQuery), responses((status = 200, body = [RunSummary])), security(("bearer" = [])))]
pub async fn get_runs(
    State(state): State<AppState>,
    Admin(_): Admin,
    ApiQuery(q): ApiQuery<RunsQuery>,
) -> AppResult<axum::Json<Vec<RunSummary>>> {
    let date = match q.date {
        Some(d) => Some(parse_date(&d).map_err(|e| AppError::Invalid {
            status: StatusCode::BAD_REQUEST,
            kind: "invalid-query",
            field: Some("date".into()),
            detail: e,
        })?),
        None => None,
    };
    Ok(axum::Json(list_runs(&state, date).await?))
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

pub async fn market_view(
    state: &AppState,
    zone: &ZoneCode,
    start: SlotStart,
) -> AppResult<MarketView> {
    let mut conn = state.pool.acquire().await?;
    if !crate::domain::zones::zone_exists(&mut conn, zone).await? {
        return Err(AppError::not_found("zone"));
    }
    let p = policy::load(&mut conn, zone.as_str()).await?;
    drop(conn);
    let table = delay_tables::get_or_compute(
        &state.pool,
        &state.delay_cache,
        state.clock.now(),
        &crate::domain::sweeps::SweepParams::chosen(state.config.sweep)
            .for_controller(&p.controller),
    )
    .await?;
    let hour = state.config.city_tz.hour_of(start.at()) as usize;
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
    .map_err(|e| AppError::Internal(e.into()))?
}

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct MarketQuery {
    /// The start of the zone-hour, RFC 3339 on the full hour.
    #[param(
        pattern = r"^20[2-9][0-9]-(0[1-9]|1[0-2])-(0[1-9]|1[0-9]|2[0-8])T([01][0-9]|2[0-3]):00:00Z$"
    )]
    pub start: String,
}

#[utoipa::path(get, path = "/api/v1/admin/zones/{code}/market", tag = "pricing", params(("code" = String, Path), MarketQuery),
    responses((status = 200, body = MarketView), (status = 400, body = crate::api::error::Problem, description = "`start` is missing or not the start of an hour"),
              (status = 404, body = crate::api::error::Problem),
              (status = 409, body = crate::api::error::Problem, description = "`policy-infeasible`: the zone's policy cannot be priced with its delay table"),
              (status = 422, body = crate::api::error::Problem, description = "`code` is not a zone code")), security(("bearer" = [])))]
pub async fn get_market(
    State(state): State<AppState>,
    Admin(_): Admin,
    ApiPath(code): ApiPath<String>,
    ApiQuery(q): ApiQuery<MarketQuery>,
) -> AppResult<axum::Json<MarketView>> {
    let zone = crate::domain::zones::parse_zone_path(&code)?;
    let start = SlotStart::parse(&q.start).map_err(|e| AppError::Invalid {
        status: StatusCode::BAD_REQUEST,
        kind: "invalid-query",
        field: Some("start".into()),
        detail: e,
    })?;
    Ok(axum::Json(market_view(&state, &zone, start).await?))
}

/// The routes of this concept (each declared once, for the router and the OpenAPI document).
pub fn routes() -> utoipa_axum::router::OpenApiRouter<AppState> {
    use utoipa_axum::routes;
    utoipa_axum::router::OpenApiRouter::new()
        .routes(routes!(post_run, get_runs))
        .routes(routes!(get_run))
        .routes(routes!(post_publish))
        .routes(routes!(get_market))
}
