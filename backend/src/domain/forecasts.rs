//! Delay forecasts per slot from grid_sim: entitled, non-entitled and no-pass delay per km.
//!
//! A forecast job runs grid_sim for the zone-hour at the slot's flow, the slot's tau and the
//! *realized* gamma (passes sold / expected trips, at least one vehicle's worth, 0.01): what a
//! pass buys a driver now. Jobs are queued after publishing, and by the worker's tick whenever
//! sales have moved the realized gamma by more than 0.02 from the last forecast; they run in the
//! worker, never in a purchase. Authority grants of the zone-hour (`crate::domain::grants`) ride in the
//! forecast at their levels: each granted plate is one expected vehicle of the hour, a share
//! `granted_l / expected_trips` of level l (`grid_sim::Entitlement::Shares`, with the grants'
//! level weights and preemption); the entitled figure is then the pass holders' (level 1).

use chrono::{DateTime, Utc};
use serde_json::json;

use sqlx::PgPool;

use crate::domain::jobs;

/// Why a forecast could not be made.
#[derive(Debug, thiserror::Error)]
pub enum ForecastError {
    #[error(transparent)]
    Db(#[from] sqlx::Error),
    /// A malformed job, a failed grid_sim run or a panicked blocking task.
    #[error(transparent)]
    Internal(#[from] anyhow::Error),
}

/// Seeds of a forecast (mean over seeds of per-run medians).
pub const SEEDS: [u64; 3] = [1, 2, 3];
/// Change of realized gamma that triggers a new forecast.
pub const REFORECAST_DELTA: f64 = 0.02;
const MIN_GAMMA: f64 = 0.01;

fn key(zone: &str, start: DateTime<Utc>) -> String {
    format!("{zone}@{}", start.to_rfc3339())
}

/// Queue a forecast for one slot.
pub async fn enqueue(
    conn: &mut sqlx::PgConnection,
    zone: &str,
    start: DateTime<Utc>,
    now: DateTime<Utc>,
) -> Result<bool, sqlx::Error> {
    jobs::enqueue(
        conn,
        jobs::FORECAST,
        &key(zone, start),
        json!({"zone": zone, "start": start}),
        now,
        now,
    )
    .await
}

/// Queue a forecast for every slot on sale whose realized gamma moved by more than 0.02 from its
/// last forecast, or whose granted vehicles changed (the first forecast is queued when the slot is published). Run by the worker each
/// tick, so that purchases and cancellations never wait for it: one query finds the drifted slots,
/// and each is queued by [`enqueue`] (few per tick). Returns how many jobs were queued.
pub async fn enqueue_drifted(pool: &PgPool, now: DateTime<Utc>) -> Result<u64, sqlx::Error> {
    let mut conn = pool.acquire().await?;
    let drifted: Vec<(String, DateTime<Utc>)> = sqlx::query_as(
        "SELECT s.zone, s.start_at
         FROM slots s JOIN slot_forecasts f ON f.zone = s.zone AND f.start_at = s.start_at
         WHERE s.status = 'published' AND s.end_at > $1 AND s.expected_trips > 0
           AND (abs(f.gamma - greatest(s.sold::float8 / s.expected_trips, $2)) > $3 OR f.granted <> s.granted)",
    )
    .bind(now)
    .bind(MIN_GAMMA)
    .bind(REFORECAST_DELTA)
    .fetch_all(&mut *conn)
    .await?;
    let mut queued = 0;
    for (zone, start) in drifted {
        if enqueue(&mut conn, &zone, start, now).await? {
            queued += 1;
        }
    }
    Ok(queued)
}

/// What a forecast job reads of its slot.
#[derive(sqlx::FromRow)]
struct SlotDemand {
    sold: i32,
    granted: i32,
    expected_trips: i32,
    flow_veh_h: f64,
    tau: f64,
    /// Granted plates of the zone-hour at levels 1, 2 and 3.
    granted_1: i32,
    granted_2: i32,
    granted_3: i32,
}

/// Run one forecast job (the forecast is stamped `now`).
pub async fn run_job(
    pool: &PgPool,
    now: DateTime<Utc>,
    payload: &serde_json::Value,
) -> Result<(), ForecastError> {
    let zone = payload["zone"]
        .as_str()
        .ok_or_else(|| anyhow::anyhow!("forecast job without zone"))?
        .to_string();
    let start: DateTime<Utc> =
        serde_json::from_value(payload["start"].clone()).map_err(anyhow::Error::from)?;
    let row = sqlx::query_as::<_, SlotDemand>(
        "SELECT sold, granted, expected_trips, flow_veh_h, tau,
                (SELECT count(*) FILTER (WHERE level = 1) FROM granted_levels($1, $2))::int AS granted_1,
                (SELECT count(*) FILTER (WHERE level = 2) FROM granted_levels($1, $2))::int AS granted_2,
                (SELECT count(*) FILTER (WHERE level >= 3) FROM granted_levels($1, $2))::int AS granted_3
         FROM slots WHERE zone = $1 AND start_at = $2",
    )
    .bind(&zone)
    .bind(start)
    .fetch_optional(pool)
    .await?;
    let Some(row) = row else { return Ok(()) };
    let flow = row.flow_veh_h;
    let trips = row.expected_trips;
    if flow <= 0.0 || trips <= 0 {
        return Ok(());
    }
    let gamma = (row.sold as f64 / trips as f64).clamp(MIN_GAMMA, 0.95);
    let tau = row.tau;
    let controller = {
        let mut conn = pool.acquire().await?;
        crate::domain::policy::load(&mut conn, &zone)
            .await?
            .controller
    };
    let granted =
        [row.granted_1, row.granted_2, row.granted_3].map(|n| n.max(0) as f64 / trips as f64);
    let f = compute(flow, gamma, tau, &controller, granted).await?;
    sqlx::query(
        "INSERT INTO slot_forecasts (zone, start_at, gamma, tau, entitled_s_per_km, non_entitled_s_per_km, without_pass_s_per_km, computed_at, granted) VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9)
         ON CONFLICT (zone, start_at) DO UPDATE SET gamma = EXCLUDED.gamma, granted = EXCLUDED.granted, tau = EXCLUDED.tau, entitled_s_per_km = EXCLUDED.entitled_s_per_km,
           non_entitled_s_per_km = EXCLUDED.non_entitled_s_per_km, without_pass_s_per_km = EXCLUDED.without_pass_s_per_km, computed_at = EXCLUDED.computed_at",
    )
    .bind(&zone)
    .bind(start)
    .bind(gamma)
    .bind(tau)
    .bind(f.entitled_s_per_km)
    .bind(f.non_entitled_s_per_km)
    .bind(f.without_pass_s_per_km)
    .bind(now)
    .bind(row.granted)
    .execute(pool)
    .await?;
    Ok(())
}

/// grid_sim forecast on the blocking pool, under the zone's controller (`priority-pass` or
/// `pressure-pass`); the figure without pass is Max-Pressure's. `granted[l - 1]` is the share of
/// the hour's vehicles granted at level l (all 0: no grants, the plain pass forecast).
pub async fn compute(
    flow: f64,
    gamma: f64,
    tau: f64,
    controller: &str,
    granted: [f64; 3],
) -> Result<grid_sim::Forecast, ForecastError> {
    let base = grid_sim::SimConfig {
        rows: 3,
        cols: 3,
        flow_veh_h: flow,
        gamma,
        tau,
        controller: crate::domain::sweeps::controller_kind(controller),
        ..grid_sim::SimConfig::default()
    };
    if granted.iter().any(|g| *g > 0.0) {
        return tokio::task::spawn_blocking(move || with_grants(base, granted))
            .await
            .map_err(anyhow::Error::from)?
            .map_err(|e| anyhow::anyhow!("grid_sim: {e}").into());
    }
    tokio::task::spawn_blocking(move || grid_sim::forecast_with(&base, &SEEDS))
        .await
        .map_err(anyhow::Error::from)?
        .map_err(|e| anyhow::anyhow!("grid_sim: {e}").into())
}

/// The forecast with granted vehicles at their levels: passes (`base.gamma`) and level-1 grants
/// share level 1; the entitled figure is level 1's, the non-entitled one level 0's, the figure
/// without pass Max-Pressure's over the same arrivals (and the same granted vehicles, which
/// Max-Pressure does not favour).
fn with_grants(
    base: grid_sim::SimConfig,
    granted: [f64; 3],
) -> Result<grid_sim::Forecast, grid_sim::ConfigError> {
    // Keep the shares a distribution (at most 95 % entitled in all).
    let total = base.gamma + granted.iter().sum::<f64>();
    let scale = if total > 0.95 { 0.95 / total } else { 1.0 };
    let shares = vec![
        (base.gamma + granted[0]) * scale,
        granted[1] * scale,
        granted[2] * scale,
    ];
    let mut pp = base.clone();
    if pp.controller != grid_sim::ControllerKind::PressurePass {
        pp.controller = grid_sim::ControllerKind::PriorityPass;
    }
    pp.entitlement = grid_sim::Entitlement::Shares(shares);
    pp.level_weights = crate::domain::grants::LEVEL_WEIGHTS.to_vec();
    pp.preempt_level = Some(crate::domain::grants::PREEMPT_LEVEL);
    let mut mp = base;
    mp.controller = grid_sim::ControllerKind::MaxPressure;
    let a = grid_sim::simulate_seeds(&pp, &SEEDS)?;
    let b = grid_sim::simulate_seeds(&mp, &SEEDS)?;
    let all = a.metrics.delay_s_per_km.all.median.unwrap_or(f64::NAN);
    let by_level = &a.metrics.delay_by_level_s_per_km;
    Ok(grid_sim::Forecast {
        entitled_s_per_km: by_level[1].median.unwrap_or(all),
        non_entitled_s_per_km: by_level[0].median.unwrap_or(all),
        without_pass_s_per_km: b.metrics.delay_s_per_km.all.median.unwrap_or(f64::NAN),
    })
}
