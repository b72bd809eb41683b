//! The simulated day: a digital twin of a day on the service clock.
//!
//! For each hour and zone: grid_sim draws the hour's arrivals; each arriving vehicle is a
//! synthetic driver (a person of market_sim's population: income, urgency, value of time) who
//! buys a pass at the published price when their willingness to pay exceeds it, through the same
//! quote and purchase code as the API. The controller's entitlement feed then says which vehicles
//! are favoured; grid_sim simulates the hour with exactly those vehicles (and, with the same
//! arrivals, without Priority Pass for the baseline); the detections a controller would send are
//! stored; after the hour the slot is settled and rebates are paid. Progress is stored and the run
//! can be cancelled between zone-hours.

use std::collections::{HashMap, HashSet};

use chrono::{DateTime, NaiveDate, Utc};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};
use uuid::Uuid;

use crate::domain::FieldError;
use crate::domain::{SlotStart, ZoneCode};
use crate::state::AppState;

/// Synthetic drivers are users `twin-NNNNNN@twin.priority-pass.invalid` with plates `TWNNNNNN`.
const TWIN_DOMAIN: &str = "twin.priority-pass.invalid";
const TWIN_TOPUP_CENTS: i64 = 100_000;
/// Buyers of a zone-hour per quote / purchase statement.
const BATCH: usize = 250;

/// A simulated day's refusals (a bad request, a clock that is not simulated, a run already going)
/// and its failures. The steps of a day return `anyhow::Result` (any service's error, with `?`);
/// a refusal raised inside them comes back out as itself (see `From<anyhow::Error>`).
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error(transparent)]
    Invalid(#[from] FieldError),
    #[error(
        "a simulated day moves the service clock: start the service with PP_SIMULATED_CLOCK=1"
    )]
    ClockNotSimulated,
    #[error("a simulated day is already running")]
    AlreadyRunning,
    #[error("this simulation is not running")]
    NotRunning,
    #[error("simulation not found")]
    NotFound,
    #[error(transparent)]
    Db(#[from] sqlx::Error),
    #[error(transparent)]
    Failed(anyhow::Error),
}

impl From<anyhow::Error> for SimError {
    fn from(e: anyhow::Error) -> Self {
        match e.downcast::<SimError>() {
            Ok(s) => s,
            Err(e) => match e.downcast::<FieldError>() {
                Ok(f) => SimError::Invalid(f),
                Err(e) => SimError::Failed(e),
            },
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SimRequest {
    /// The city's local day, `YYYY-MM-DD` (hours already past by the service clock are skipped).
    #[schema(pattern = r"^20[2-9][0-9]-(0[1-9]|1[0-2])-(0[1-9]|1[0-9]|2[0-8])$")]
    pub date: String,
    #[serde(default)]
    #[schema(min_items = 1)]
    pub zones: Option<Vec<String>>,
    /// Urgency scenario of the synthetic population (default: each zone's policy scenario).
    #[serde(default)]
    #[schema(minimum = 1, maximum = 3)]
    pub scenario: Option<u8>,
    /// First local hour (inclusive, default 0) and last local hour (exclusive, default 24); on
    /// the day the clocks go back, both slots of the repeated hour are simulated.
    #[serde(default)]
    #[schema(minimum = 0, maximum = 23)]
    pub from_hour: Option<u32>,
    #[serde(default)]
    #[schema(minimum = 1, maximum = 24)]
    pub to_hour: Option<u32>,
    #[serde(default)]
    pub seed: Option<u64>,
    /// A built-in city (`demo`: the demo's 12 zones, `manhattan`: the research's 318 zones,
    /// seeded if missing); `zones` then picks among its zones. Default: every zone of the database.
    #[serde(default)]
    #[schema(pattern = "^(demo|manhattan)$")]
    pub city: Option<String>,
}

/// Five-number summary for a box plot.
#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema)]
pub struct BoxStats {
    pub n: usize,
    pub min: f64,
    pub q1: f64,
    pub median: f64,
    pub q3: f64,
    pub max: f64,
}

pub fn box_stats(v: &mut [f64]) -> Option<BoxStats> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let q = |p: f64| {
        let x = p * (v.len() - 1) as f64;
        let (i, f) = (x.floor() as usize, x - x.floor());
        if i + 1 < v.len() {
            v[i] * (1.0 - f) + v[i + 1] * f
        } else {
            v[i]
        }
    };
    Some(BoxStats {
        n: v.len(),
        min: v[0],
        q1: q(0.25),
        median: q(0.5),
        q3: q(0.75),
        max: v[v.len() - 1],
    })
}

#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema)]
pub struct ZoneHour {
    pub zone: String,
    pub start: DateTime<Utc>,
    pub trips: usize,
    pub capacity: i32,
    pub passes: usize,
    /// Vehicles entitled by an authority grant (not counted in `passes`).
    #[serde(default)]
    pub granted: usize,
    pub realized_gamma: f64,
    pub price_cents: i64,
    pub forecast_entitled_s_per_km: Option<f64>,
    pub forecast_non_entitled_s_per_km: Option<f64>,
    pub sim_entitled_s_per_km: Option<f64>,
    pub sim_non_entitled_s_per_km: Option<f64>,
    pub sim_without_pass_s_per_km: Option<f64>,
    pub revenue_cents: i64,
    pub rebate_pool_cents: i64,
    pub non_entitled_vehicles: i32,
    pub rebate_per_vehicle_cents: i64,
    pub time_value_usd: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema)]
pub struct GroupStats {
    pub group: String,
    /// Delay change per km against the same arrivals without Priority Pass [s/km] (negative = faster).
    pub delay_change_s_per_km: BoxStats,
    pub mean_net_usd: f64,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize, utoipa::ToSchema)]
pub struct SimSummary {
    pub trips: usize,
    pub passes: usize,
    /// Trips of vehicles entitled by an authority grant (not in `passes`; in the entitled means).
    #[serde(default)]
    pub granted: usize,
    pub gamma: f64,
    pub mean_price_usd: f64,
    pub revenue_usd: f64,
    pub rebates_paid_usd: f64,
    pub city_usd: f64,
    pub mean_delay_change_entitled_s_per_km: f64,
    pub mean_delay_change_non_entitled_s_per_km: f64,
    /// Users' time value gained against no Priority Pass, summed over the day [$ per day].
    pub time_value_usd_per_day: f64,
    /// time value - payments + rebates [$ per day].
    pub users_net_usd_per_day: f64,
    /// users' net + city's part [$ per day].
    pub welfare_usd_per_day: f64,
    pub zone_hours: usize,
    pub wall_s: f64,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize, utoipa::ToSchema)]
pub struct SimResult {
    pub summary: SimSummary,
    pub zone_hours: Vec<ZoneHour>,
    pub by_urgency: Vec<GroupStats>,
    pub by_income: Vec<GroupStats>,
    pub skipped_hours: Vec<String>,
    /// Zone-hours simulated per process (`host:pid`): the day's own and each `backend worker`.
    #[serde(default)]
    pub workers: std::collections::BTreeMap<String, i64>,
    /// Where the day's wall time went.
    #[serde(default)]
    pub phases: PhaseTimes,
}

/// Wall time of the day's phases [s]. Hour h's simulations run beside the detections and the
/// settlement of hour h - 1 and the purchases for hour h + 1 (`overlap_s`: the time both ran),
/// so the phases sum to more than the day.
#[derive(Debug, Clone, Default, Serialize, Deserialize, utoipa::ToSchema)]
pub struct PhaseTimes {
    /// Zones, prices (a pricing run when the day has none), synthetic drivers, grants.
    pub plan_s: f64,
    /// Arrivals drawn, drivers' decisions, quotes and purchases.
    pub buy_s: f64,
    /// Entitlement feeds read and the zone-hours queued.
    pub feeds_s: f64,
    /// From queueing an hour's zone-hours to having all their results (grid_sim, here and in
    /// the workers).
    pub simulate_s: f64,
    /// Detections stored.
    pub detections_s: f64,
    /// Settlements (revenue split, rebates, ledger).
    pub settle_s: f64,
    /// Time during which simulations ran beside detections, settling and buying.
    pub overlap_s: f64,
}

/// A synthetic driver: a user and their verified vehicle.
#[derive(Debug, Clone, Copy)]
struct Twin {
    user_id: Uuid,
    vehicle_id: Uuid,
}

/// Ensure `n` synthetic drivers exist (users, wallets with money, plates).
async fn ensure_twins(state: &AppState, n: usize) -> anyhow::Result<Vec<Twin>> {
    let existing: i64 = sqlx::query_scalar("SELECT count(*) FROM users WHERE email LIKE $1")
        .bind(format!("%@{TWIN_DOMAIN}"))
        .fetch_one(&state.pool)
        .await?;
    let now = state.clock.now();
    if (existing as usize) < n {
        let ids: Vec<Uuid> = (existing as usize..n).map(|_| Uuid::new_v4()).collect();
        let emails: Vec<String> = (existing as usize..n)
            .map(|i| format!("twin-{i:06}@{TWIN_DOMAIN}"))
            .collect();
        let plates: Vec<String> = (existing as usize..n)
            .map(|i| format!("TW{i:06}"))
            .collect();
        let mut tx = state.pool.begin().await?;
        // '!' is not a valid password hash: synthetic drivers cannot sign in.
        sqlx::query("INSERT INTO users (id, email, name, role, password_hash, created_at) SELECT u, e, 'Synthetic driver', 'driver', '!', $3 FROM UNNEST($1::uuid[], $2::text[]) AS t(u, e)")
            .bind(&ids)
            .bind(&emails)
            .bind(now)
            .execute(&mut *tx)
            .await?;
        sqlx::query("INSERT INTO accounts (id, kind, user_id, balance, created_at) SELECT gen_random_uuid(), 'driver_wallet', u, 0, $2 FROM UNNEST($1::uuid[]) AS t(u)").bind(&ids).bind(now).execute(&mut *tx).await?;
        sqlx::query("INSERT INTO vehicles (id, user_id, plate, label, created_at, verified_at) SELECT gen_random_uuid(), u, p, 'synthetic', $3, $3 FROM UNNEST($1::uuid[], $2::text[]) AS t(u, p)")
            .bind(&ids)
            .bind(&plates)
            .bind(now)
            .execute(&mut *tx)
            .await?;
        // Opening balances: one balanced top-up transaction from payments clearing.
        let credits: Vec<(Uuid, i64)> = ids.iter().map(|u| (*u, TWIN_TOPUP_CENTS)).collect();
        crate::domain::ledger::post_wallet_credits(
            &mut tx,
            crate::domain::ledger::TxKind::TopUp,
            "synthetic drivers' opening balances",
            crate::domain::ledger::SystemAccount::PaymentsClearing,
            &credits,
            now,
        )
        .await?;
        tx.commit().await?;
        // Fresh statistics, so that the planner does not take the new tables for empty.
        sqlx::query("ANALYZE users, vehicles, accounts")
            .execute(&state.pool)
            .await?;
    }
    let rows = sqlx::query_as::<_, (Uuid, Uuid)>("SELECT u.id, v.id AS vid FROM users u JOIN vehicles v ON v.user_id = u.id AND v.removed_at IS NULL WHERE u.email LIKE $1 ORDER BY u.email LIMIT $2")
        .bind(format!("%@{TWIN_DOMAIN}"))
        .bind(n as i64)
        .fetch_all(&state.pool)
        .await?;
    Ok(rows
        .into_iter()
        .map(|(user_id, vehicle_id)| Twin {
            user_id,
            vehicle_id,
        })
        .collect())
}

fn twin_plate(i: usize) -> String {
    format!("TW{i:06}")
}

/// The published price, capacity and demand of a slot, and the delays drivers expect.
struct SlotInfo {
    price_cents: i64,
    capacity: i32,
    tau: f64,
    /// Demand [veh/h].
    flow: f64,
    /// The pricing run's delays with and without a pass [s/km].
    d_pp: f64,
    d_npp: f64,
    forecast: Option<Forecast>,
}

/// A slot's published delay forecast [s/km].
#[derive(Debug, Clone, Copy)]
struct Forecast {
    entitled_s_per_km: f64,
    non_entitled_s_per_km: f64,
}

impl SlotInfo {
    /// The delays [s/km] drivers decide on, with and without a pass: the pricing run's, the
    /// basis of the published price. (Not the slot's forecast: workers compute forecasts while
    /// the day runs, so deciding on them would make the day depend on timing and on the
    /// number of workers.)
    fn expected_delays(&self) -> (f64, f64) {
        (self.d_pp, self.d_npp)
    }
}

/// The published slot, its forecast and its pricing-run delays, as `slot_info` reads them.
#[derive(sqlx::FromRow)]
struct SlotInfoRow {
    price_cents: i64,
    capacity: i32,
    tau: f64,
    flow_veh_h: f64,
    status: crate::domain::zones::SlotStatus,
    entitled_s_per_km: Option<f64>,
    non_entitled_s_per_km: Option<f64>,
    d_pp_s_per_km: Option<f64>,
    d_npp_s_per_km: Option<f64>,
}

async fn slot_info(
    state: &AppState,
    zone: &str,
    start: DateTime<Utc>,
) -> anyhow::Result<Option<SlotInfo>> {
    let r = sqlx::query_as::<_, SlotInfoRow>(
        "SELECT s.price_cents, s.capacity, s.tau, s.flow_veh_h, s.status, f.entitled_s_per_km, f.non_entitled_s_per_km, rs.d_pp_s_per_km, rs.d_npp_s_per_km
         FROM slots s LEFT JOIN slot_forecasts f ON f.zone = s.zone AND f.start_at = s.start_at
         LEFT JOIN pricing_run_slots rs ON rs.run_id = s.pricing_run AND rs.zone = s.zone AND rs.start_at = s.start_at
         WHERE s.zone = $1 AND s.start_at = $2",
    )
    .bind(zone)
    .bind(start)
    .fetch_optional(&state.pool)
    .await?;
    let Some(r) = r else { return Ok(None) };
    if r.status != crate::domain::zones::SlotStatus::Published {
        return Ok(None);
    }
    let forecast = match (r.entitled_s_per_km, r.non_entitled_s_per_km) {
        (Some(a), Some(b)) => Some(Forecast {
            entitled_s_per_km: a,
            non_entitled_s_per_km: b,
        }),
        _ => None,
    };
    Ok(Some(SlotInfo {
        price_cents: r.price_cents,
        capacity: r.capacity,
        tau: r.tau,
        flow: r.flow_veh_h,
        d_pp: r.d_pp_s_per_km.unwrap_or(0.0),
        d_npp: r.d_npp_s_per_km.unwrap_or(0.0),
        forecast,
    }))
}

/// A vehicle that enters during the recording window.
#[derive(Debug, Clone, Copy)]
struct WindowVehicle {
    /// Index in grid_sim's spawn list.
    spawn: usize,
    /// Second in the hour [s].
    second: f64,
    /// Route distance [m].
    distance_m: f64,
}

/// What one zone-hour's traffic looks like before anyone buys.
struct Arrivals {
    cfg: grid_sim::SimConfig,
    /// The vehicles in the recording window, in spawn order.
    window: Vec<WindowVehicle>,
    n_spawns: usize,
}

fn arrivals(flow: f64, tau: f64, seed: u64, controller: grid_sim::ControllerKind) -> Arrivals {
    let cfg = grid_sim::SimConfig {
        rows: 3,
        cols: 3,
        controller,
        flow_veh_h: flow.max(1.0),
        gamma: 0.0,
        tau,
        seed,
        record_trips: true,
        ..grid_sim::SimConfig::default()
    };
    let net = grid_sim::build_network(&cfg);
    let spawns = grid_sim::engine::draw_demand(&cfg, &net);
    let w0 = cfg.warmup_s;
    let w1 = cfg.warmup_s + cfg.duration_s;
    let window = spawns
        .iter()
        .enumerate()
        .filter(|(_, s)| (s.t as f64) >= w0 && (s.t as f64) < w1)
        .map(|(k, s)| WindowVehicle {
            spawn: k,
            second: s.t as f64 - w0,
            distance_m: net.routes[s.route as usize].distance_m,
        })
        .collect();
    Arrivals {
        cfg,
        window,
        n_spawns: spawns.len(),
    }
}

/// Per-vehicle outcome of one zone-hour.
struct VehicleOutcome {
    person: usize,
    entitled: bool,
    /// Entitled by an authority grant (no pass).
    granted: bool,
    /// Delay with Priority Pass and without (max-pressure baseline) [s/km].
    delay_pp: Option<f64>,
    delay_mp: Option<f64>,
    distance_km: f64,
    paid_cents: i64,
}

/// A synthetic driver's outcome of the day, for the groups by urgency and income.
#[derive(Debug, Clone, Copy)]
struct DriverOutcome {
    urgency: u8,
    salary_usd_h: f64,
    /// With Priority Pass minus without [s/km] (negative = faster).
    delay_change_s_per_km: f64,
    entitled: bool,
    /// Time value - payment + rebate [$].
    net_usd: f64,
}

fn median(v: &mut [f64]) -> Option<f64> {
    box_stats(v).map(|b| b.median)
}

/// Everything a simulated day needs before its first hour: the validated request, the day's
/// prices published, the synthetic population and drivers.
struct DayPlan {
    day_start: DateTime<Utc>,
    zones: Vec<String>,
    /// The slots of the city's local day (23, 24 or 25), and the indices of those to simulate
    /// (local hours from `from_hour` to `to_hour`), in order.
    hours: Vec<DateTime<Utc>>,
    run: Vec<u32>,
    seed: u64,
    /// Urgency scenario of each zone.
    scenarios: HashMap<String, u8>,
    /// Signal controller of each zone (its policy's `controller`).
    controllers: HashMap<String, grid_sim::ControllerKind>,
    /// Synthetic population of each scenario.
    pops: HashMap<u8, market_sim::Population>,
    twins: Vec<Twin>,
    /// The synthetic drivers holding an authority grant in each zone's hours (`[h]`): they drive
    /// in their zone every hour they are granted.
    granted_twins: HashMap<String, Vec<Vec<usize>>>,
    /// Driver groups: zone `zi` draws its drivers from group `zi % groups` (see [`driver_groups`]).
    groups: usize,
}

/// The most driver groups a day uses. Zones of one group share its synthetic drivers (a driver
/// may drive in several zones in one hour) and are bought and settled one after the other, in
/// zone order; groups share no wallet and run concurrently. So a wallet's history (purchases,
/// top-ups, rebates) follows one fixed order whatever runs concurrently: the day's outcome does
/// not depend on timing, nor on the number of workers.
const MAX_DRIVER_GROUPS: usize = 12;

/// The number of driver groups of a day of `zones` zones: one per zone up to
/// [`MAX_DRIVER_GROUPS`] (the 12-zone demo: every zone its own drivers).
fn driver_groups(zones: usize) -> usize {
    zones.clamp(1, MAX_DRIVER_GROUPS)
}

impl DayPlan {
    fn hour_start(&self, h: u32) -> DateTime<Utc> {
        self.hours[h as usize]
    }

    fn population(&self, zone: &str) -> &market_sim::Population {
        &self.pops[&self.scenarios[zone]]
    }

    /// The synthetic drivers of zone `zi`'s group.
    fn drivers_of(&self, zi: usize) -> std::ops::Range<usize> {
        let per = self.twins.len() / self.groups;
        let g = zi % self.groups;
        g * per..(g + 1) * per
    }

    /// The zones (indices) of each driver group, in zone order.
    fn chains(&self) -> Vec<Vec<usize>> {
        (0..self.groups)
            .map(|g| (g..self.zones.len()).step_by(self.groups).collect())
            .collect()
    }
}

/// One zone's hour after its drivers decided and bought.
struct ZoneBuys {
    zi: usize,
    zone: String,
    info: SlotInfo,
    arr: Arrivals,
    /// Synthetic driver of the window's `j`-th vehicle: `order[j % order.len()]`.
    order: Vec<usize>,
    /// Price paid [cents] by window vehicle index, for the vehicles that bought a pass.
    paid: HashMap<usize, i64>,
}

/// A would-be buyer: the window's `vehicle`-th vehicle, driven by synthetic driver `driver`.
#[derive(Debug, Clone, Copy)]
struct Buyer {
    vehicle: usize,
    driver: usize,
}

fn set_clock(state: &AppState, t: DateTime<Utc>) -> anyhow::Result<()> {
    state
        .clock
        .set(t)
        .map(|_| ())
        .map_err(|e| anyhow::anyhow!(e))
}

/// The drivers of hour `h` in every zone decide and buy: the driver groups concurrently, the
/// zones of one group in zone order. Returns the zones' buys in zone order.
async fn buy_hour(state: &AppState, plan: &DayPlan, h: u32) -> anyhow::Result<Vec<ZoneBuys>> {
    let chains = plan.chains().into_iter().map(|chain| async move {
        let mut out = Vec::new();
        for zi in chain {
            out.extend(buy_zone_hour(state, plan, h, zi, &plan.zones[zi]).await?);
        }
        anyhow::Ok(out)
    });
    let mut all: Vec<ZoneBuys> = futures::future::try_join_all(chains)
        .await?
        .into_iter()
        .flatten()
        .collect();
    all.sort_by_key(|b| b.zi);
    Ok(all)
}

/// The drivers of hour `h` in zone `zone` (the `zi`-th) decide and buy.
async fn buy_zone_hour(
    state: &AppState,
    plan: &DayPlan,
    h: u32,
    zi: usize,
    zone: &str,
) -> anyhow::Result<Option<ZoneBuys>> {
    let (day_start, seed) = (plan.day_start, plan.seed);
    let start = plan.hour_start(h);
    let Some(info) = slot_info(state, zone, start).await? else {
        return Ok(None);
    };
    let zseed = seed
        ^ (day_start.timestamp() as u64).wrapping_mul(31)
        ^ ((zi as u64) << 40)
        ^ ((h as u64) << 32);
    let (flow, tau) = (info.flow, info.tau);
    let controller = plan.controllers[zone];
    let arr = tokio::task::spawn_blocking(move || arrivals(flow, tau, zseed, controller))
        .await
        .map_err(anyhow::Error::from)?;
    // Assign synthetic drivers to the hour's vehicles: the zone's group's drivers (groups run
    // concurrently and never touch the same wallets; a group's zones run in order).
    let mut order: Vec<usize> = plan.drivers_of(zi).collect();
    order.shuffle(&mut rand::rngs::StdRng::seed_from_u64(zseed));
    // The zone's granted drivers (its buses, its ambulance) drive every hour they are granted.
    let granted = &plan.granted_twins[zone][h as usize];
    order.retain(|d| !granted.contains(d));
    for (k, d) in granted.iter().enumerate() {
        order.insert(k.min(order.len()), *d);
    }
    let buyers = choose_buyers(&info, &arr, &order, plan.population(zone));
    let paid = purchase(state, plan, zone, start, info.price_cents, &buyers).await?;
    Ok(Some(ZoneBuys {
        zi,
        zone: zone.to_string(),
        info,
        arr,
        order,
        paid,
    }))
}

/// The window's vehicles whose driver's willingness to pay exceeds the price (pure).
fn choose_buyers(
    info: &SlotInfo,
    arr: &Arrivals,
    order: &[usize],
    pop: &market_sim::Population,
) -> Vec<Buyer> {
    let (d_pp, d_npp) = info.expected_delays();
    let price_usd = info.price_cents as f64 / 100.0;
    let mut buyers = Vec::new();
    for (j, v) in arr.window.iter().enumerate() {
        let driver = order[j % order.len()];
        let person = &pop.persons[driver % pop.persons.len()];
        let wtp = v.distance_m / 1000.0 * (d_npp - d_pp) * person.vot_usd_h / 3600.0;
        if info.capacity > 0 && info.price_cents >= 0 && wtp > price_usd {
            buyers.push(Buyer { vehicle: j, driver });
        }
    }
    buyers
}

/// Purchases through the service's quote and purchase code, first come first served: the
/// zone-hour's buyers in order, in batches (one statement per batch and step). Returns the price
/// paid [cents] by window vehicle index.
async fn purchase(
    state: &AppState,
    plan: &DayPlan,
    zone: &str,
    start: DateTime<Utc>,
    price_cents: i64,
    buyers: &[Buyer],
) -> anyhow::Result<HashMap<usize, i64>> {
    let zc = ZoneCode::parse(zone).map_err(|e| anyhow::anyhow!(e))?;
    let st = SlotStart::from_datetime(start).map_err(|e| anyhow::anyhow!(e))?;
    let start_s = start.to_rfc3339();
    let mut paid = HashMap::new();
    for batch in buyers.chunks(BATCH) {
        let requests: Vec<(Uuid, Uuid)> = batch
            .iter()
            .map(|b| {
                (
                    plan.twins[b.driver].user_id,
                    plan.twins[b.driver].vehicle_id,
                )
            })
            .collect();
        let (now, ttl_s) = (state.clock.now(), state.config.quote_ttl_s);
        let held =
            crate::domain::quotes::hold_many(&state.pool, &zc, st, &requests, now, ttl_s).await?;
        let mut orders = Vec::new();
        let mut order_of = Vec::new();
        for (i, q) in held.iter().enumerate() {
            if let Some(q) = q {
                orders.push(crate::domain::passes::Order {
                    user_id: requests[i].0,
                    key: format!("twin-{zone}-{start_s}-{}", batch[i].driver),
                    quote_id: q.id,
                });
                order_of.push((batch[i].vehicle, q.price_cents));
            }
        }
        let users: Vec<Uuid> = orders.iter().map(|o| o.user_id).collect();
        top_up_short(state, &users, price_cents).await?;
        let (pool, feed_cache) = (&state.pool, &state.feed_cache);
        let bought =
            crate::domain::passes::purchase_many(pool, feed_cache, state.clock.now(), &orders)
                .await;
        for ((j, price), r) in order_of.into_iter().zip(bought) {
            if r.is_ok() {
                paid.insert(j, price);
            }
        }
    }
    Ok(paid)
}

/// Drivers short of money for this pass top up first (one balanced transaction).
async fn top_up_short(state: &AppState, users: &[Uuid], price_cents: i64) -> anyhow::Result<()> {
    let short: Vec<Uuid> = sqlx::query_scalar("SELECT user_id FROM accounts WHERE user_id = ANY($1) AND kind = 'driver_wallet' AND balance < $2")
        .bind(users)
        .bind(price_cents)
        .fetch_all(&state.pool)
        .await?;
    if short.is_empty() {
        return Ok(());
    }
    let credits: Vec<(Uuid, i64)> = short.iter().map(|u| (*u, TWIN_TOPUP_CENTS)).collect();
    let mut tx = state.pool.begin().await?;
    crate::domain::ledger::post_wallet_credits(
        &mut tx,
        crate::domain::ledger::TxKind::TopUp,
        "synthetic drivers' top-ups",
        crate::domain::ledger::SystemAccount::PaymentsClearing,
        &credits,
        state.clock.now(),
    )
    .await?;
    tx.commit().await?;
    Ok(())
}

/// Run a simulated day. `progress(done, total)` is called after every zone-hour; the run stops
/// early when `cancelled()` returns true.
pub async fn run_day(
    state: &AppState,
    req: &SimRequest,
    progress: &(dyn Fn(usize, usize) + Send + Sync),
    cancelled: &(dyn Fn() -> bool + Send + Sync),
) -> Result<SimResult, SimError> {
    run_day_as(state, Uuid::new_v4(), req, progress, cancelled).await
}

/// [`run_day`] as run `run` (its zone-hours' jobs and results carry the id; the dashboard's runs
/// use their `sim_runs` id).
pub async fn run_day_as(
    state: &AppState,
    run: Uuid,
    req: &SimRequest,
    progress: &(dyn Fn(usize, usize) + Send + Sync),
    cancelled: &(dyn Fn() -> bool + Send + Sync),
) -> Result<SimResult, SimError> {
    Ok(day(state, run, req, progress, cancelled).await?)
}

async fn day(
    state: &AppState,
    run: Uuid,
    req: &SimRequest,
    progress: &(dyn Fn(usize, usize) + Send + Sync),
    cancelled: &(dyn Fn() -> bool + Send + Sync),
) -> anyhow::Result<SimResult> {
    let t0 = std::time::Instant::now();
    let plan = plan_day(state, req).await?;
    let mut phases = PhaseTimes {
        plan_s: t0.elapsed().as_secs_f64(),
        ..PhaseTimes::default()
    };
    let mut tally = DayTally {
        total: plan.zones.len() * plan.run.len(),
        ..DayTally::default()
    };
    // The pipeline of hour h: its zone-hours are simulated (by this process and any worker)
    // while the previous hour's detections are stored, it is settled and the next hour's
    // drivers buy. A wallet sees, as in a day done hour by hour: the purchases of h + 1, then
    // the rebates of h - 1 ... in one fixed order (see [`MAX_DRIVER_GROUPS`]).
    let mut pending: Option<Vec<ZoneBuys>> = None;
    let mut unsettled: Option<SimulatedHour> = None;
    for (k, &h) in plan.run.iter().enumerate() {
        if cancelled() {
            break;
        }
        let start = plan.hour_start(h);
        let hour_data = match pending.take() {
            Some(p) => p,
            None => match buy_before(state, &plan, h, &mut phases).await? {
                Some(b) => b,
                None => {
                    tally.result.skipped_hours.push(format!(
                        "{} (already started by the service clock)",
                        start.to_rfc3339()
                    ));
                    tally.advance(plan.zones.len(), progress);
                    continue;
                }
            },
        };
        if hour_data.len() < plan.zones.len() {
            tally.advance(plan.zones.len() - hour_data.len(), progress);
        }
        let next = plan.run.get(k + 1).copied().filter(|_| !cancelled());
        let step = HourStep {
            run,
            start,
            hour_data,
            prev: unsettled.take(),
            next,
        };
        let done = run_hour(state, &plan, step, &mut phases).await?;
        if let Some(settled) = done.settled {
            tally.add(&plan, settled, progress);
        }
        pending = done.bought;
        unsettled = Some(done.hour);
    }
    if let Some(last) = unsettled.take() {
        set_clock(
            state,
            last.start + chrono::Duration::hours(1) + chrono::Duration::seconds(1),
        )?;
        let t = std::time::Instant::now();
        let start = last.start;
        let (hour, detections_s) = finish_hour(state, last).await?;
        phases.detections_s += detections_s;
        let settled = settle_hour(state, &plan, start, hour).await?;
        phases.settle_s += t.elapsed().as_secs_f64() - detections_s;
        tally.add(&plan, settled, progress);
    }
    let mut result = summarize(tally, t0.elapsed().as_secs_f64());
    result.workers = crate::domain::zone_hours::by_worker(&state.pool, run).await?;
    result.phases = phases;
    Ok(result)
}

/// Before hour `h`: its drivers decide and buy, five minutes before it starts; `None` when the
/// service clock is already past that (the hour is skipped).
async fn buy_before(
    state: &AppState,
    plan: &DayPlan,
    h: u32,
    phases: &mut PhaseTimes,
) -> anyhow::Result<Option<Vec<ZoneBuys>>> {
    let start = plan.hour_start(h);
    if state.clock.now() > start - chrono::Duration::minutes(5) {
        return Ok(None);
    }
    set_clock(state, start - chrono::Duration::minutes(5))?;
    let t = std::time::Instant::now();
    let b = buy_hour(state, plan, h).await?;
    phases.buy_s += t.elapsed().as_secs_f64();
    Ok(Some(b))
}

/// One hour of the pipeline: what it starts with.
struct HourStep {
    run: Uuid,
    start: DateTime<Utc>,
    /// This hour's buys (made during the previous hour, or just before this one).
    hour_data: Vec<ZoneBuys>,
    /// The previous hour, simulated, its detections not stored yet.
    prev: Option<SimulatedHour>,
    /// The next hour to buy for, if any.
    next: Option<u32>,
}

/// One hour of the pipeline: what it hands on.
struct HourDone {
    settled: Option<Vec<(SimulatedZoneHour, crate::domain::settlement::Settlement)>>,
    bought: Option<Vec<ZoneBuys>>,
    hour: SimulatedHour,
}

/// An hour whose zone-hours grid_sim has run: its vehicles and their trips, before its
/// detections are stored and it is settled.
struct SimulatedHour {
    start: DateTime<Utc>,
    vehicles: Vec<ZoneVehicles>,
    trips: HashMap<(String, DateTime<Utc>), crate::domain::zone_hours::ZoneHourTrips>,
}

/// Run one hour: queue its zone-hours (the controllers read the feed); while grid_sim runs them
/// (here and in any worker), store the previous hour's detections, settle it and let the next
/// hour's drivers buy. (The detections of an hour are sent during the next one, within the
/// service's detection age: none of the next hour's work reads them before its settlement.)
async fn run_hour(
    state: &AppState,
    plan: &DayPlan,
    step: HourStep,
    phases: &mut PhaseTimes,
) -> anyhow::Result<HourDone> {
    let HourStep {
        run,
        start,
        hour_data,
        prev,
        next,
    } = step;
    // During the hour: the controllers read the feed; the zone-hours are queued.
    set_clock(state, start + chrono::Duration::minutes(1))?;
    let t = std::time::Instant::now();
    let (jobs, vehicles) = prepare_hour(state, run, start, hour_data).await?;
    let keys: Vec<(String, DateTime<Utc>)> = jobs.iter().map(|j| (j.zone.clone(), start)).collect();
    crate::domain::zone_hours::submit(&state.pool, &jobs, state.config.zone_hour_lease_s).await?;
    drop(jobs);
    phases.feeds_s += t.elapsed().as_secs_f64();
    // Five minutes before the next hour: while grid_sim runs, finish the previous hour (its
    // detections, its settlement) and let the next hour's drivers decide and buy.
    set_clock(state, start + chrono::Duration::minutes(55))?;
    let t = std::time::Instant::now();
    let simulate = async {
        let r = crate::domain::zone_hours::collect(&state.pool, &state.clock, run, &keys).await;
        (r, t.elapsed().as_secs_f64())
    };
    let beside = async {
        let t = std::time::Instant::now();
        let (settled, detections_s) = match prev {
            Some(p) => {
                let start = p.start;
                let (hour, detections_s) = finish_hour(state, p).await?;
                (
                    Some(settle_hour(state, plan, start, hour).await?),
                    detections_s,
                )
            }
            None => (None, 0.0),
        };
        let settle_s = t.elapsed().as_secs_f64() - detections_s;
        let t = std::time::Instant::now();
        let bought = match next {
            Some(n) => Some(buy_hour(state, plan, n).await?),
            None => None,
        };
        anyhow::Ok((
            settled,
            bought,
            detections_s,
            settle_s,
            t.elapsed().as_secs_f64(),
        ))
    };
    let ((trips, simulate_s), beside) = tokio::join!(simulate, beside);
    let (settled, bought, detections_s, settle_s, buy_s) = beside?;
    let trips = trips?;
    phases.simulate_s += simulate_s;
    phases.detections_s += detections_s;
    phases.settle_s += settle_s;
    phases.buy_s += buy_s;
    phases.overlap_s += simulate_s.min(detections_s + settle_s + buy_s);
    Ok(HourDone {
        settled,
        bought,
        hour: SimulatedHour {
            start,
            vehicles,
            trips,
        },
    })
}

/// What a request says without the database: its zone codes (if given: at least one, each a
/// zone code), its scenario (1-3, if given) and its local hours `[from_hour, to_hour)`.
fn check_request(req: &SimRequest) -> Result<(u32, u32), FieldError> {
    if let Some(zones) = &req.zones {
        if zones.is_empty() {
            return Err(FieldError::new("zones", "no zones to simulate"));
        }
        for (i, code) in zones.iter().enumerate() {
            ZoneCode::parse(code).map_err(|e| FieldError::new(format!("zones[{i}]"), e))?;
        }
    }
    if let Some(s) = req.scenario {
        if !(1..=3).contains(&s) {
            return Err(FieldError::new("scenario", "scenario is 1, 2 or 3"));
        }
    }
    let (h0, h1) = (req.from_hour.unwrap_or(0), req.to_hour.unwrap_or(24));
    if h0 >= h1 || h1 > 24 {
        return Err(FieldError::new(
            "to_hour",
            "hours satisfy 0 <= from_hour < to_hour <= 24",
        ));
    }
    Ok((h0, h1))
}

/// Validate the request and prepare the day: zones, published prices, populations, drivers.
async fn plan_day(state: &AppState, req: &SimRequest) -> anyhow::Result<DayPlan> {
    if !state.clock.is_simulated() {
        return Err(SimError::ClockNotSimulated.into());
    }
    let date: NaiveDate =
        crate::domain::parse_date(&req.date).map_err(|e| FieldError::new("date", e))?;
    let (h0, h1) = check_request(req)?;
    let zones = resolve_zones(state, req.city.as_deref(), req.zones.as_deref()).await?;
    // The city's local day: its slots, and those whose local hour is in [h0, h1).
    let tz = state.config.city_tz;
    let (day_start, day_end) = tz.day_range(date);
    let day = tz.day_hours(date);
    let hours: Vec<DateTime<Utc>> = day.iter().map(|l| l.start).collect();
    let run: Vec<u32> = (0..day.len() as u32)
        .filter(|&i| (h0..h1).contains(&day[i as usize].hour))
        .collect();
    ensure_published(state, &req.date, &zones, (day_start, day_end)).await?;
    let mut conn = state.pool.acquire().await?;
    let mut scenarios = HashMap::new();
    let mut controllers = HashMap::new();
    for z in &zones {
        let p = crate::domain::policy::load(&mut conn, z).await?;
        scenarios.insert(z.clone(), req.scenario.unwrap_or(p.scenario));
        controllers.insert(
            z.clone(),
            crate::domain::policy::controller_kind(&p.controller),
        );
    }
    drop(conn);
    let seed = req.seed.unwrap_or(7);
    let pops = populations(&scenarios, seed);
    let groups = driver_groups(zones.len());
    let twins = day_twins(state, &zones, groups, (day_start, day_end)).await?;
    let granted_twins = day_grants(state, &zones, twins.len(), groups, &hours, &run).await?;
    Ok(DayPlan {
        day_start,
        zones,
        hours,
        run,
        seed,
        scenarios,
        controllers,
        pops,
        granted_twins,
        twins,
        groups,
    })
}

/// The requested zones, validated (default: every zone of the city, in grid order; without a
/// city, every zone of the database). A built-in city's missing zones are seeded first.
async fn resolve_zones(
    state: &AppState,
    city: Option<&str>,
    requested: Option<&[String]>,
) -> anyhow::Result<Vec<String>> {
    let all: Vec<String> = match city {
        Some(c) => {
            let seeds = crate::domain::cities::zones_of(c)?;
            let mut conn = state.pool.acquire().await?;
            crate::domain::cities::ensure_zones(&mut conn, &seeds, state.clock.now()).await?;
            seeds.into_iter().map(|z| z.code).collect()
        }
        None => {
            sqlx::query_scalar("SELECT code FROM zones ORDER BY grid_row, grid_col, code")
                .fetch_all(&state.pool)
                .await?
        }
    };
    let zones: Vec<String> = match requested {
        None => all.clone(),
        Some(z) => {
            let mut out = Vec::new();
            for (i, code) in z.iter().enumerate() {
                let c =
                    ZoneCode::parse(code).map_err(|e| FieldError::new(format!("zones[{i}]"), e))?;
                if !all.contains(&c.to_string()) {
                    return Err(FieldError::new(
                        format!("zones[{i}]"),
                        format!("unknown zone {c}"),
                    )
                    .into());
                }
                out.push(c.to_string());
            }
            out
        }
    };
    if zones.is_empty() {
        return Err(FieldError::new("zones", "no zones to simulate").into());
    }
    Ok(zones)
}

/// Prices must be published for the day: price it now if they are not.
async fn ensure_published(
    state: &AppState,
    date: &str,
    zones: &[String],
    (day_start, day_end): (DateTime<Utc>, DateTime<Utc>),
) -> anyhow::Result<()> {
    let published: i64 = sqlx::query_scalar("SELECT count(*) FROM slots WHERE zone = ANY($1) AND start_at >= $2 AND start_at < $3 AND status = 'published'")
        .bind(zones)
        .bind(day_start)
        .bind(day_end)
        .fetch_one(&state.pool)
        .await?;
    if published == 0 {
        let run = crate::domain::pricing::create_run(
            &state.pool,
            &state.delay_cache,
            state.clock.now(),
            &state.config,
            None,
            date,
            Some(zones),
        )
        .await?;
        crate::domain::pricing::publish(
            &state.pool,
            &state.feed_cache,
            state.clock.now(),
            None,
            run.id,
        )
        .await?;
    }
    Ok(())
}

/// One synthetic population per urgency scenario in use.
fn populations(scenarios: &HashMap<String, u8>, seed: u64) -> HashMap<u8, market_sim::Population> {
    let mut pops: HashMap<u8, market_sim::Population> = HashMap::new();
    for s in scenarios.values() {
        pops.entry(*s).or_insert_with(|| {
            market_sim::Population::sample_wages(
                crate::domain::pricing::POPULATION_N,
                seed,
                market_sim::Scenario::from_number(*s).unwrap(),
                crate::domain::pricing::WAGES,
            )
        });
    }
    pops
}

/// The simulated day's authority grants: in every zone a synthetic driver of its group drives a
/// bus (transit, level 2) and, in every third zone (the first, the fourth, ...), another an
/// ambulance (emergency, level 3), for the simulated hours (the `k`-th zone of a group: the
/// group's drivers `2k` and `2k + 1`; with one zone per group, its first two). Created once (a rerun of the day finds
/// them), through the same service as the admins' grants. Returns each zone's granted drivers per
/// hour (any grant of a synthetic driver of the zone counts, also an admin's).
async fn day_grants(
    state: &AppState,
    zones: &[String],
    n_twins: usize,
    groups: usize,
    hours: &[DateTime<Utc>],
    run: &[u32],
) -> anyhow::Result<HashMap<String, Vec<Vec<usize>>>> {
    let per_group = n_twins / groups;
    let day_start = hours[0];
    // The grants cover the simulated hours (slot indices `run` of the local day).
    let (Some(&first_h), Some(&last_h)) = (run.first(), run.last()) else {
        return Ok(zones
            .iter()
            .map(|z| (z.clone(), vec![Vec::new(); hours.len()]))
            .collect());
    };
    let from = hours[first_h as usize];
    let to = hours[last_h as usize] + chrono::Duration::hours(1);
    let mut out = HashMap::new();
    for (zi, zone) in zones.iter().enumerate() {
        let first = (zi % groups) * per_group;
        let own = first + 2 * (zi / groups);
        let mut wanted = vec![(own, "transit")];
        if zi % 3 == 0 && per_group > own - first + 1 {
            wanted.push((own + 1, "emergency"));
        }
        for (twin, kind) in wanted {
            let plate = twin_plate(twin);
            if to > state.clock.now()
                && !crate::domain::grants::exists(&state.pool, &plate, zone, from, to).await?
            {
                let req = crate::domain::grants::NewGrant {
                    plate,
                    kind: kind.into(),
                    zones: Some(vec![zone.clone()]),
                    from: Some(from.to_rfc3339()),
                    to: Some(to.to_rfc3339()),
                    level: None,
                    note: Some("simulated day".into()),
                };
                crate::domain::grants::create_grant(
                    &state.pool,
                    &state.feed_cache,
                    state.clock.now(),
                    crate::domain::grants::Actor::System("simulated day"),
                    &req,
                )
                .await?;
            }
        }
        let by_hour =
            crate::domain::grants::granted_by_hour(&state.pool, zone, day_start, hours.len())
                .await?;
        let twins_of = |h: &Vec<(String, u8)>| -> Vec<usize> {
            h.iter()
                .filter_map(|(p, _)| {
                    let i = p.strip_prefix("TW")?.parse::<usize>().ok()?;
                    (twin_plate(i) == *p).then_some(i)
                })
                .filter(|i| (first..first + per_group).contains(i))
                .collect()
        };
        out.insert(zone.clone(), by_hour.iter().map(twins_of).collect());
    }
    Ok(out)
}

/// Enough synthetic drivers for the busiest zone-hour, in every driver group.
async fn day_twins(
    state: &AppState,
    zones: &[String],
    groups: usize,
    (day_start, day_end): (DateTime<Utc>, DateTime<Utc>),
) -> anyhow::Result<Vec<Twin>> {
    let max_flow = sqlx::query_scalar::<_, f64>("SELECT COALESCE(max(flow_veh_h), 0) FROM slots WHERE zone = ANY($1) AND start_at >= $2 AND start_at < $3")
        .bind(zones)
        .bind(day_start)
        .bind(day_end)
        .fetch_one(&state.pool)
        .await?;
    let pool_n = ((max_flow * 12.0 * 1.25) as usize).max(100);
    // Each driver group has its own synthetic drivers.
    ensure_twins(state, pool_n * groups).await
}

/// A zone-hour's vehicles and their drivers, as simulated.
struct ZoneVehicles {
    zi: usize,
    zone: String,
    info: SlotInfo,
    arr: Arrivals,
    /// Synthetic driver of each window vehicle.
    persons: Vec<usize>,
    /// Price paid [cents] by window vehicle index.
    paid: HashMap<usize, i64>,
    /// Window vehicles entitled by an authority grant.
    granted: HashSet<usize>,
}

/// A zone-hour simulated: its vehicles' outcomes, to settle and tally.
struct SimulatedZoneHour {
    zi: usize,
    zone: String,
    info: SlotInfo,
    outcomes: Vec<VehicleOutcome>,
}

/// Zones whose database work (feeds, detections) runs at a time.
const ZONES_AT_ONCE: usize = 8;

/// During the hour: each zone's controller reads the entitlement feed (zones concurrently), and
/// grid_sim's runs of each zone-hour are prepared with exactly those vehicles entitled (and
/// without Priority Pass for the baseline): the jobs of the queue ([`crate::domain::zone_hours`]) that
/// this process and any `backend worker` on the same database run.
async fn prepare_hour(
    state: &AppState,
    run: Uuid,
    start: DateTime<Utc>,
    hour_data: Vec<ZoneBuys>,
) -> anyhow::Result<(
    Vec<crate::domain::zone_hours::ZoneHourJob>,
    Vec<ZoneVehicles>,
)> {
    use futures::{StreamExt, TryStreamExt};
    let prepared: Vec<_> = futures::stream::iter(hour_data)
        .map(|zb| prepare_zone_sim(state, run, start, zb))
        .buffered(ZONES_AT_ONCE)
        .try_collect()
        .await?;
    Ok(prepared.into_iter().unzip())
}

/// The hour's simulations done: store each zone's detections (zones concurrently) and return the
/// vehicles' outcomes, in zone order, with the time it took [s].
async fn finish_hour(
    state: &AppState,
    hour: SimulatedHour,
) -> anyhow::Result<(Vec<SimulatedZoneHour>, f64)> {
    use futures::{StreamExt, TryStreamExt};
    let t = std::time::Instant::now();
    let SimulatedHour {
        start,
        vehicles,
        mut trips,
    } = hour;
    let mut with_trips = Vec::with_capacity(vehicles.len());
    for v in vehicles {
        let t = trips
            .remove(&(v.zone.clone(), start))
            .ok_or_else(|| anyhow::anyhow!("no simulation result for {} {start}", v.zone))?;
        with_trips.push((v, t));
    }
    let done: Vec<SimulatedZoneHour> = futures::stream::iter(with_trips)
        .map(|(v, t)| finish_zone_sim(state, start, v, t))
        .buffered(ZONES_AT_ONCE)
        .try_collect()
        .await?;
    Ok((done, t.elapsed().as_secs_f64()))
}

/// Read the zone's entitlement feed and prepare grid_sim's runs with and without Priority Pass.
async fn prepare_zone_sim(
    state: &AppState,
    run: Uuid,
    start: DateTime<Utc>,
    zb: ZoneBuys,
) -> anyhow::Result<(crate::domain::zone_hours::ZoneHourJob, ZoneVehicles)> {
    let ZoneBuys {
        zi,
        zone,
        info,
        arr,
        order,
        paid,
    } = zb;
    let zc = ZoneCode::parse(&zone).unwrap();
    let feed = crate::domain::entitlements::entitlements(
        &state.pool,
        &state.feed_cache,
        &zc,
        state.clock.now(),
    )
    .await?;
    // Each entitled plate at its level: 1 for a pass, a grant's level (transit 2, emergency 3).
    let entitled: HashMap<String, (u8, bool)> = feed
        .entries
        .into_iter()
        .map(|e| (e.plate, (e.level, e.source == "grant")))
        .collect();
    let mut levels = vec![0u8; arr.n_spawns];
    let mut persons = Vec::with_capacity(arr.window.len());
    let mut granted = HashSet::new();
    for (j, v) in arr.window.iter().enumerate() {
        let driver = order[j % order.len()];
        if let Some(&(level, by_grant)) = entitled.get(&twin_plate(driver)) {
            levels[v.spawn] = level;
            if by_grant {
                granted.insert(j);
            }
        }
        persons.push(driver);
    }
    let mut cfg = arr.cfg.clone();
    cfg.entitlement = grid_sim::Entitlement::Levels(levels);
    cfg.level_weights = crate::domain::grants::LEVEL_WEIGHTS.to_vec();
    cfg.preempt_level = Some(crate::domain::grants::PREEMPT_LEVEL);
    let mut base = arr.cfg.clone();
    base.controller = grid_sim::ControllerKind::MaxPressure;
    base.entitlement = grid_sim::Entitlement::Exact(vec![]);
    let job = crate::domain::zone_hours::ZoneHourJob {
        run,
        zone: zone.clone(),
        start,
        pp: cfg,
        mp: base,
    };
    Ok((
        job,
        ZoneVehicles {
            zi,
            zone,
            info,
            arr,
            persons,
            paid,
            granted,
        },
    ))
}

/// A zone's simulations done: store the detections; return the vehicles' outcomes.
async fn finish_zone_sim(
    state: &AppState,
    start: DateTime<Utc>,
    sim: ZoneVehicles,
    trips: crate::domain::zone_hours::ZoneHourTrips,
) -> anyhow::Result<SimulatedZoneHour> {
    let (dets, outcomes) = vehicle_outcomes(&sim, start, &trips.pp, &trips.mp);
    for chunk in dets.chunks(crate::domain::entitlements::MAX_DETECTIONS) {
        crate::domain::entitlements::store_detections(
            &state.pool,
            state.clock.now(),
            state.config.detection_max_age_h,
            None,
            chunk,
        )
        .await?;
    }
    Ok(SimulatedZoneHour {
        zi: sim.zi,
        zone: sim.zone,
        info: sim.info,
        outcomes,
    })
}

/// The detections a controller would send (every vehicle that entered the zone during the hour)
/// and the outcome of every window vehicle that made its trip in both simulations (pure).
fn vehicle_outcomes(
    sim: &ZoneVehicles,
    start: DateTime<Utc>,
    pp: &[crate::domain::zone_hours::Trip],
    mp: &[crate::domain::zone_hours::Trip],
) -> (
    Vec<crate::domain::entitlements::Detection>,
    Vec<VehicleOutcome>,
) {
    let arr = &sim.arr;
    let mut dets = Vec::new();
    let mut outcomes = Vec::new();
    let by_id = |trips: &[crate::domain::zone_hours::Trip]| {
        let mut v = vec![usize::MAX; arr.n_spawns];
        for (i, t) in trips.iter().enumerate() {
            if (t.0 as usize) < v.len() {
                v[t.0 as usize] = i;
            }
        }
        v
    };
    let (ipp, imp) = (by_id(pp), by_id(mp));
    for (j, v) in arr.window.iter().enumerate() {
        let k = v.spawn;
        if ipp[k] == usize::MAX || imp[k] == usize::MAX {
            continue;
        }
        let t = &pp[ipp[k]];
        let b = &mp[imp[k]];
        if t.3 {
            let seen = start
                + chrono::Duration::milliseconds((v.second.clamp(0.0, 3599.0) * 1000.0) as i64);
            dets.push(crate::domain::entitlements::Detection {
                plate: twin_plate(sim.persons[j]),
                zone: sim.zone.clone(),
                seen_at: seen.to_rfc3339(),
            });
        }
        outcomes.push(VehicleOutcome {
            person: sim.persons[j],
            entitled: t.1,
            granted: sim.granted.contains(&j),
            delay_pp: t.2,
            delay_mp: b.2,
            distance_km: v.distance_m / 1000.0,
            paid_cents: sim.paid.get(&j).copied().unwrap_or(0),
        });
    }
    (dets, outcomes)
}

/// The day so far: zone-hours done, their results, and every driver's outcome.
#[derive(Default)]
struct DayTally {
    done: usize,
    total: usize,
    result: SimResult,
    drivers: Vec<DriverOutcome>,
    /// Sum of the prices paid [cents].
    sum_price: i64,
}

impl DayTally {
    fn advance(&mut self, n: usize, progress: &(dyn Fn(usize, usize) + Send + Sync)) {
        self.done += n;
        progress(self.done, self.total);
    }
}

impl DayTally {
    /// Tally an hour's settled zone-hours (in zone order).
    fn add(
        &mut self,
        plan: &DayPlan,
        settled: Vec<(SimulatedZoneHour, crate::domain::settlement::Settlement)>,
        progress: &(dyn Fn(usize, usize) + Send + Sync),
    ) {
        for (zh, s) in settled {
            let pop = plan.population(&zh.zone);
            self.sum_price += zh.outcomes.iter().map(|o| o.paid_cents).sum::<i64>();
            let row = zone_hour_result(&zh, s.start, &s, pop, &mut self.drivers);
            self.result.zone_hours.push(row);
            self.advance(1, progress);
        }
    }
}

/// After the hour: settle each zone-hour (the driver groups concurrently, the zones of a group in
/// zone order: a group's settlements credit its drivers' wallets). Returns them in zone order.
async fn settle_hour(
    state: &AppState,
    plan: &DayPlan,
    start: DateTime<Utc>,
    hour: Vec<SimulatedZoneHour>,
) -> anyhow::Result<Vec<(SimulatedZoneHour, crate::domain::settlement::Settlement)>> {
    let st = SlotStart::from_datetime(start).map_err(|e| anyhow::anyhow!(e))?;
    let mut chains: Vec<Vec<SimulatedZoneHour>> = (0..plan.groups).map(|_| Vec::new()).collect();
    for zh in hour {
        chains[zh.zi % plan.groups].push(zh);
    }
    // Each group's zones in one transaction and one wallet payout, in zone-code order (the
    // worker's order too, so concurrent settlers lock the slots in one order).
    let chains = chains.into_iter().map(|mut chain| async move {
        chain.sort_by(|a, b| a.zone.cmp(&b.zone));
        let slots = chain
            .iter()
            .map(|zh| {
                Ok((
                    ZoneCode::parse(&zh.zone).map_err(|e| anyhow::anyhow!(e))?,
                    st,
                ))
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        let settled = crate::domain::settlement::settle_slots(
            &state.pool,
            state.clock.now(),
            &slots,
            "simulated day",
        )
        .await?;
        let out: Vec<_> = chain
            .into_iter()
            .zip(settled)
            .map(|(zh, o)| match o {
                crate::domain::settlement::Outcome::Settled(s)
                | crate::domain::settlement::Outcome::AlreadySettled(s) => (zh, s),
            })
            .collect();
        anyhow::Ok(out)
    });
    let mut all: Vec<_> = futures::future::try_join_all(chains)
        .await?
        .into_iter()
        .flatten()
        .collect();
    all.sort_by_key(|(zh, _)| zh.zi);
    Ok(all)
}

/// A settled zone-hour's figures; its drivers' outcomes are appended to `drivers` (pure).
fn zone_hour_result(
    zh: &SimulatedZoneHour,
    start: DateTime<Utc>,
    s: &crate::domain::settlement::Settlement,
    pop: &market_sim::Population,
    drivers: &mut Vec<DriverOutcome>,
) -> ZoneHour {
    let (info, outcomes) = (&zh.info, &zh.outcomes);
    let rebate_each = if s.non_entitled_vehicles > 0 {
        s.pool_cents as f64 / s.non_entitled_vehicles as f64
    } else {
        0.0
    };
    let mut ent = Vec::new();
    let mut non = Vec::new();
    let mut base = Vec::new();
    let mut time_value = 0.0;
    let passes = outcomes.iter().filter(|o| o.entitled && !o.granted).count();
    let granted = outcomes.iter().filter(|o| o.granted).count();
    for o in outcomes {
        if let Some(d) = o.delay_pp {
            if o.entitled {
                ent.push(d)
            } else {
                non.push(d)
            }
        }
        if let Some(d) = o.delay_mp {
            base.push(d);
        }
        let person = &pop.persons[o.person % pop.persons.len()];
        if let (Some(a), Some(b)) = (o.delay_pp, o.delay_mp) {
            let change = a - b;
            let value = -change * o.distance_km * person.vot_usd_h / 3600.0;
            time_value += value;
            let net = value - o.paid_cents as f64 / 100.0
                + if o.entitled { 0.0 } else { rebate_each / 100.0 };
            drivers.push(DriverOutcome {
                urgency: person.urgency,
                salary_usd_h: person.salary_usd_h,
                delay_change_s_per_km: change,
                entitled: o.entitled,
                net_usd: net,
            });
        }
    }
    ZoneHour {
        zone: zh.zone.clone(),
        start,
        trips: outcomes.len(),
        capacity: info.capacity,
        passes,
        granted,
        realized_gamma: if outcomes.is_empty() {
            0.0
        } else {
            passes as f64 / outcomes.len() as f64
        },
        price_cents: info.price_cents,
        forecast_entitled_s_per_km: info
            .forecast
            .map(|f| f.entitled_s_per_km)
            .or(Some(info.d_pp)),
        forecast_non_entitled_s_per_km: info
            .forecast
            .map(|f| f.non_entitled_s_per_km)
            .or(Some(info.d_npp)),
        sim_entitled_s_per_km: median(&mut ent),
        sim_non_entitled_s_per_km: median(&mut non),
        sim_without_pass_s_per_km: median(&mut base),
        revenue_cents: s.revenue_cents,
        rebate_pool_cents: s.pool_cents,
        non_entitled_vehicles: s.non_entitled_vehicles,
        rebate_per_vehicle_cents: s.rebate_min_cents,
        time_value_usd: time_value,
    }
}

fn mean(v: Vec<f64>) -> f64 {
    if v.is_empty() {
        0.0
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}

/// The day's summary and its groups by urgency and by income.
fn summarize(tally: DayTally, wall_s: f64) -> SimResult {
    let DayTally {
        mut result,
        drivers,
        sum_price,
        ..
    } = tally;
    result.summary = day_summary(&result.zone_hours, &drivers, sum_price, wall_s);
    result.by_urgency = by_urgency(&drivers);
    result.by_income = by_income(&drivers);
    result
}

fn day_summary(
    zh: &[ZoneHour],
    drivers: &[DriverOutcome],
    sum_price: i64,
    wall_s: f64,
) -> SimSummary {
    let trips: usize = zh.iter().map(|z| z.trips).sum();
    let passes: usize = zh.iter().map(|z| z.passes).sum();
    let revenue: i64 = zh.iter().map(|z| z.revenue_cents).sum();
    let pool: i64 = zh.iter().map(|z| z.rebate_pool_cents).sum();
    let time_value: f64 = zh.iter().map(|z| z.time_value_usd).sum();
    let city = (revenue - pool) as f64 / 100.0;
    let mean_change = |entitled: bool| {
        mean(
            drivers
                .iter()
                .filter(|o| o.entitled == entitled)
                .map(|o| o.delay_change_s_per_km)
                .collect(),
        )
    };
    SimSummary {
        trips,
        passes,
        granted: zh.iter().map(|z| z.granted).sum(),
        gamma: if trips > 0 {
            passes as f64 / trips as f64
        } else {
            0.0
        },
        mean_price_usd: if passes > 0 {
            sum_price as f64 / passes as f64 / 100.0
        } else {
            0.0
        },
        revenue_usd: revenue as f64 / 100.0,
        rebates_paid_usd: pool as f64 / 100.0,
        city_usd: city,
        mean_delay_change_entitled_s_per_km: mean_change(true),
        mean_delay_change_non_entitled_s_per_km: mean_change(false),
        time_value_usd_per_day: time_value,
        users_net_usd_per_day: time_value - revenue as f64 / 100.0 + pool as f64 / 100.0,
        welfare_usd_per_day: time_value - revenue as f64 / 100.0 + pool as f64 / 100.0 + city,
        zone_hours: zh.len(),
        wall_s,
    }
}

/// The delay changes and mean net of the drivers `member` selects (None when there are none).
fn group_stats(
    drivers: &[DriverOutcome],
    group: String,
    member: impl Fn(&DriverOutcome) -> bool,
) -> Option<GroupStats> {
    let mut v: Vec<f64> = drivers
        .iter()
        .filter(|o| member(o))
        .map(|o| o.delay_change_s_per_km)
        .collect();
    let net = mean(
        drivers
            .iter()
            .filter(|o| member(o))
            .map(|o| o.net_usd)
            .collect(),
    );
    box_stats(&mut v).map(|b| GroupStats {
        group,
        delay_change_s_per_km: b,
        mean_net_usd: net,
    })
}

fn by_urgency(drivers: &[DriverOutcome]) -> Vec<GroupStats> {
    (1..=10u8)
        .filter_map(|u| group_stats(drivers, format!("urgency {u}"), |o| o.urgency == u))
        .collect()
}

fn by_income(drivers: &[DriverOutcome]) -> Vec<GroupStats> {
    let bands = [
        (0.0, 25.0, "15-25 $/h"),
        (25.0, 40.0, "25-40 $/h"),
        (40.0, 60.0, "40-60 $/h"),
        (60.0, 100.0, "60-100 $/h"),
        (100.0, f64::INFINITY, "100+ $/h"),
    ];
    bands
        .into_iter()
        .filter_map(|(lo, hi, label)| {
            group_stats(drivers, label.to_string(), |o| {
                o.salary_usd_h >= lo && o.salary_usd_h < hi
            })
        })
        .collect()
}

/// Start a simulated day in the background of the server (the dashboard's button).
pub async fn start(state: &AppState, req: SimRequest) -> Result<Uuid, SimError> {
    // Validate the cheap parts now so that a bad request is a 4xx, not a failed run.
    crate::domain::parse_date(&req.date).map_err(|e| FieldError::new("date", e))?;
    if let Some(c) = &req.city {
        crate::domain::cities::zones_of(c).map_err(|e| FieldError::new("city", e.to_string()))?;
    }
    check_request(&req)?;
    if !state.clock.is_simulated() {
        return Err(SimError::ClockNotSimulated);
    }
    let running: i64 = sqlx::query_scalar("SELECT count(*) FROM sim_runs WHERE status = 'running'")
        .fetch_one(&state.pool)
        .await?;
    if running > 0 {
        return Err(SimError::AlreadyRunning);
    }
    let id = Uuid::new_v4();
    sqlx::query("INSERT INTO sim_runs (id, run_date, request, status, started_at) VALUES ($1, $2, $3, 'running', $4)")
        .bind(id)
        .bind(crate::domain::parse_date(&req.date).unwrap())
        .bind(serde_json::to_value(&req).unwrap())
        .bind(Utc::now())
        .execute(&state.pool)
        .await?;
    // The rehearsal runs on its own pool without synchronous commits (see db::rehearsal_pool),
    // but on the service's clock, code and database.
    let mut st = state.clone();
    if let Some(url) = &state.config.database_url {
        st.pool = crate::infra::db::rehearsal_pool(url, state.config.db_pool_size)
            .map_err(SimError::Failed)?;
    }
    tokio::spawn(run_recorded(st, id, req));
    Ok(id)
}

/// Run the day, recording its progress, cancellation and result in `sim_runs` row `id`.
async fn run_recorded(st: AppState, id: Uuid, req: SimRequest) {
    let pool = st.pool.clone();
    let cancel_flag = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let watcher = watch_cancel(pool.clone(), id, cancel_flag.clone());
    let progress = record_progress(pool.clone(), id);
    let cflag = cancel_flag.clone();
    let r = run_day_as(&st, id, &req, &progress, &move || {
        cflag.load(std::sync::atomic::Ordering::SeqCst)
    })
    .await;
    watcher.abort();
    let cancelled = cancel_flag.load(std::sync::atomic::Ordering::SeqCst);
    let _ = match r {
        Ok(res) => {
            sqlx::query("UPDATE sim_runs SET status = $2, result = $3, progress = CASE WHEN $2 = 'done' THEN 1 ELSE progress END, finished_at = $4 WHERE id = $1")
                .bind(id)
                .bind(if cancelled { "cancelled" } else { "done" })
                .bind(serde_json::to_value(&res).unwrap())
                .bind(Utc::now())
                .execute(&pool)
                .await
        }
        Err(e) => sqlx::query("UPDATE sim_runs SET status = 'failed', error = $2, finished_at = $3 WHERE id = $1").bind(id).bind(e.to_string()).bind(Utc::now()).execute(&pool).await,
    };
}

/// Poll `sim_runs` row `id` every 500 ms and raise `flag` once a cancel is requested.
fn watch_cancel(
    pool: sqlx::PgPool,
    id: Uuid,
    flag: std::sync::Arc<std::sync::atomic::AtomicBool>,
) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        loop {
            tokio::time::sleep(std::time::Duration::from_millis(500)).await;
            let c: Option<bool> =
                sqlx::query_scalar("SELECT cancel_requested FROM sim_runs WHERE id = $1")
                    .bind(id)
                    .fetch_optional(&pool)
                    .await
                    .ok()
                    .flatten();
            if c == Some(true) {
                flag.store(true, std::sync::atomic::Ordering::SeqCst);
                break;
            }
        }
    })
}

/// A progress callback that stores the fraction done in `sim_runs` row `id` (in the background).
fn record_progress(pool: sqlx::PgPool, id: Uuid) -> impl Fn(usize, usize) + Send + Sync {
    move |done: usize, total: usize| {
        let pool = pool.clone();
        let frac = done as f64 / total.max(1) as f64;
        tokio::spawn(async move {
            let _ = sqlx::query("UPDATE sim_runs SET progress = $2 WHERE id = $1")
                .bind(id)
                .bind(frac)
                .execute(&pool)
                .await;
        });
    }
}

#[derive(Debug, Serialize, Deserialize, utoipa::ToSchema)]
pub struct SimRun {
    pub id: Uuid,
    pub date: NaiveDate,
    pub status: crate::domain::SimRunStatus,
    pub progress: f64,
    pub error: Option<String>,
    #[schema(value_type = Object)]
    pub request: serde_json::Value,
    pub result: Option<SimResult>,
    pub started_at: DateTime<Utc>,
    pub finished_at: Option<DateTime<Utc>>,
}

/// A row of `sim_runs`, as `load` reads it.
#[derive(sqlx::FromRow)]
struct SimRunRow {
    run_date: NaiveDate,
    status: crate::domain::SimRunStatus,
    progress: f64,
    error: Option<String>,
    request: serde_json::Value,
    result: Option<serde_json::Value>,
    started_at: DateTime<Utc>,
    finished_at: Option<DateTime<Utc>>,
}

pub async fn load(state: &AppState, id: Uuid) -> Result<SimRun, SimError> {
    let r = sqlx::query_as::<_, SimRunRow>("SELECT * FROM sim_runs WHERE id = $1")
        .bind(id)
        .fetch_optional(&state.pool)
        .await?
        .ok_or(SimError::NotFound)?;
    Ok(SimRun {
        id,
        date: r.run_date,
        status: r.status,
        progress: r.progress,
        error: r.error,
        request: r.request,
        result: r.result.and_then(|v| serde_json::from_value(v).ok()),
        started_at: r.started_at,
        finished_at: r.finished_at,
    })
}

pub async fn latest(state: &AppState) -> Result<Option<SimRun>, SimError> {
    let id: Option<Uuid> =
        sqlx::query_scalar("SELECT id FROM sim_runs ORDER BY started_at DESC LIMIT 1")
            .fetch_optional(&state.pool)
            .await?;
    match id {
        Some(id) => Ok(Some(load(state, id).await?)),
        None => Ok(None),
    }
}

pub async fn request_cancel(state: &AppState, id: Uuid) -> Result<(), SimError> {
    let r = sqlx::query(
        "UPDATE sim_runs SET cancel_requested = true WHERE id = $1 AND status = 'running'",
    )
    .bind(id)
    .execute(&state.pool)
    .await?;
    if r.rows_affected() == 0 {
        return Err(SimError::NotRunning);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn box_stats_of_known_values() {
        let b = box_stats(&mut [5.0, 1.0, 3.0, 2.0, 4.0]).unwrap();
        assert_eq!(
            (b.n, b.min, b.q1, b.median, b.q3, b.max),
            (5, 1.0, 2.0, 3.0, 4.0, 5.0)
        );
        assert!(box_stats(&mut []).is_none());
    }
}
