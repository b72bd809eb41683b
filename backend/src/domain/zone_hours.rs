//! A simulated day's zone-hours as jobs of the queue, so that any number of processes share the
//! work: the day's own process and every `backend worker` pointed at the same database claim them
//! (`FOR UPDATE SKIP LOCKED`, [`crate::domain::jobs`]). A job holds everything grid_sim needs (both
//! configurations, with the entitled vehicles flagged), so a worker needs nothing else; its result
//! is written once per (run, zone, hour) (`ON CONFLICT DO NOTHING`): a worker that died holding a
//! claim has its job retaken after the lease, and a rerun of a finished one changes nothing.
//!
//! Every result goes through the database, including those the day's process computed itself, so
//! the day reads the same numbers whoever ran each zone-hour: the summary does not depend on the
//! number of workers.

use std::collections::{BTreeMap, HashMap};
use std::time::Duration;

use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use sqlx::PgPool;
use uuid::Uuid;

use crate::domain::jobs::{self, Job};
use crate::infra::clock::Clock;

/// Why the zone-hours of a simulated day could not be queued, run or read.
#[derive(Debug, thiserror::Error)]
pub enum ZoneHourError {
    #[error(transparent)]
    Db(#[from] sqlx::Error),
    /// A result that does not parse, or a panicked task.
    #[error(transparent)]
    Internal(#[from] anyhow::Error),
}

/// The job kind.
pub const ZONE_HOUR: &str = "zone_hour";

/// What one zone-hour job simulates.
#[derive(Serialize, Deserialize)]
pub struct ZoneHourJob {
    pub run: Uuid,
    pub zone: String,
    pub start: DateTime<Utc>,
    /// With the pass system (the zone's controller, its entitled vehicles flagged).
    pub pp: grid_sim::SimConfig,
    /// The baseline: Max-Pressure, nobody entitled.
    pub mp: grid_sim::SimConfig,
}

/// What the day needs of one simulated vehicle: `(spawn index, entitled, delay per km if the
/// trip counts, inserted in the network)`, stored as a JSON array.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub struct Trip(pub u32, pub bool, pub Option<f64>, pub bool);

impl Trip {
    fn of(t: &grid_sim::TripRecord) -> Trip {
        Trip(
            t.vehicle,
            t.entitled,
            t.delay_s_per_km,
            t.insert_s.is_some(),
        )
    }
}

/// Both simulations of a zone-hour.
pub struct ZoneHourTrips {
    pub pp: Vec<Trip>,
    pub mp: Vec<Trip>,
}

/// Queue the zone-hours of one hour (one transaction). `lease_s`: a claim not finished in that
/// time is retaken by another process.
pub async fn submit(
    pool: &PgPool,
    jobs_: &[ZoneHourJob],
    lease_s: i32,
) -> Result<(), ZoneHourError> {
    let now = Utc::now();
    let mut tx = pool.begin().await?;
    for j in jobs_ {
        let key = format!("{}/{}/{}", j.run, j.zone, j.start.to_rfc3339());
        let payload = serde_json::to_value(j).map_err(|e| anyhow::anyhow!(e))?;
        jobs::enqueue_leased(&mut tx, ZONE_HOUR, &key, payload, now, now, lease_s).await?;
    }
    tx.commit().await?;
    Ok(())
}

/// Run a claimed zone-hour job (on the blocking pool) and store its result once.
pub async fn run_job(pool: &PgPool, payload: &serde_json::Value) -> Result<(), String> {
    let ZoneHourJob {
        run,
        zone,
        start,
        pp,
        mp,
    } = ZoneHourJob::deserialize(payload).map_err(|e| e.to_string())?;
    let (pp, mp) = tokio::task::spawn_blocking(move || {
        let _busy = crate::infra::telemetry::zone_hour_started();
        (grid_sim::simulate(&pp), grid_sim::simulate(&mp))
    })
    .await
    .map_err(|e| e.to_string())?;
    let brief = |r: Result<grid_sim::RunResult, grid_sim::ConfigError>| {
        r.map(|r| r.trips.iter().map(Trip::of).collect::<Vec<_>>())
            .map_err(|e| format!("grid_sim: {e}"))
    };
    let (pp, mp) = (brief(pp)?, brief(mp)?);
    let json = |v: &Vec<Trip>| serde_json::to_value(v).map_err(|e| e.to_string());
    sqlx::query(
        "INSERT INTO zone_hour_results (run_id, zone, start_at, worker, pp, mp, created_at)
         VALUES ($1, $2, $3, $4, $5, $6, $7) ON CONFLICT DO NOTHING",
    )
    .bind(run)
    .bind(&zone)
    .bind(start)
    .bind(crate::infra::telemetry::worker_name())
    .bind(json(&pp)?)
    .bind(json(&mp)?)
    .bind(Utc::now())
    .execute(pool)
    .await
    .map_err(|e| e.to_string())?;
    Ok(())
}

async fn run_claimed(pool: PgPool, clock: Clock, job: Job) -> Result<(), sqlx::Error> {
    let r = run_job(&pool, &job.payload).await;
    jobs::finish(&pool, clock.now(), &job, r).await
}

/// Claim and run zone-hour jobs until none is ready; at most `parallel` at a time. Returns how
/// many ran. Used by `backend worker` and by the day's own process.
pub async fn run_ready(
    pool: &PgPool,
    clock: &Clock,
    parallel: usize,
) -> Result<usize, ZoneHourError> {
    let mut n = 0;
    let mut running = tokio::task::JoinSet::new();
    loop {
        while running.len() < parallel.max(1) {
            match jobs::claim_of(pool, clock.now(), Some(ZONE_HOUR)).await? {
                Some(job) => {
                    running.spawn(run_claimed(pool.clone(), clock.clone(), job));
                    n += 1;
                }
                None => break,
            }
        }
        match running.join_next().await {
            Some(r) => r.map_err(anyhow::Error::from)??,
            None => return Ok(n),
        }
    }
}

/// Work on the queue until every zone-hour of `keys` (zone, hour start) of `run` has a result,
/// then read them (and clear their bulk: the rows stay as the record of who did each).
pub async fn collect(
    pool: &PgPool,
    clock: &Clock,
    run: Uuid,
    keys: &[(String, DateTime<Utc>)],
) -> Result<HashMap<(String, DateTime<Utc>), ZoneHourTrips>, ZoneHourError> {
    let parallel = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    let zones: Vec<String> = keys.iter().map(|k| k.0.clone()).collect();
    let starts: Vec<DateTime<Utc>> = keys.iter().map(|k| k.1).collect();
    loop {
        let done: i64 = sqlx::query_scalar(
            "SELECT count(*) FROM zone_hour_results r JOIN UNNEST($2::text[], $3::timestamptz[]) AS k(zone, start_at)
               ON r.zone = k.zone AND r.start_at = k.start_at WHERE r.run_id = $1 AND r.pp IS NOT NULL",
        )
        .bind(run)
        .bind(&zones)
        .bind(&starts)
        .fetch_one(pool)
        .await?;
        if done as usize >= keys.len() {
            break;
        }
        // Help with the queue; when nothing is claimable, other processes hold the rest.
        if run_ready(pool, clock, parallel).await? == 0 {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }
    #[derive(sqlx::FromRow)]
    struct Row {
        zone: String,
        start_at: DateTime<Utc>,
        pp: serde_json::Value,
        mp: serde_json::Value,
    }
    let mut tx = pool.begin().await?;
    let rows = sqlx::query_as::<_, Row>(
        "SELECT r.zone, r.start_at, r.pp, r.mp FROM zone_hour_results r
           JOIN UNNEST($2::text[], $3::timestamptz[]) AS k(zone, start_at) ON r.zone = k.zone AND r.start_at = k.start_at
          WHERE r.run_id = $1 AND r.pp IS NOT NULL FOR UPDATE OF r",
    )
    .bind(run)
    .bind(&zones)
    .bind(&starts)
    .fetch_all(&mut *tx)
    .await?;
    sqlx::query(
        "UPDATE zone_hour_results r SET pp = NULL, mp = NULL FROM UNNEST($2::text[], $3::timestamptz[]) AS k(zone, start_at)
          WHERE r.run_id = $1 AND r.zone = k.zone AND r.start_at = k.start_at",
    )
    .bind(run)
    .bind(&zones)
    .bind(&starts)
    .execute(&mut *tx)
    .await?;
    tx.commit().await?;
    let parse = |v: serde_json::Value| {
        serde_json::from_value::<Vec<Trip>>(v).map_err(|e| ZoneHourError::from(anyhow::anyhow!(e)))
    };
    let mut out = HashMap::new();
    for r in rows {
        out.insert(
            (r.zone, r.start_at),
            ZoneHourTrips {
                pp: parse(r.pp)?,
                mp: parse(r.mp)?,
            },
        );
    }
    Ok(out)
}

/// Zone-hours done per worker (`host:pid`) in `run`.
pub async fn by_worker(pool: &PgPool, run: Uuid) -> Result<BTreeMap<String, i64>, sqlx::Error> {
    let rows = sqlx::query_as::<_, (String, i64)>(
        "SELECT worker, count(*) FROM zone_hour_results WHERE run_id = $1 GROUP BY worker ORDER BY worker",
    )
    .bind(run)
    .fetch_all(pool)
    .await?;
    Ok(rows.into_iter().collect())
}

/// A simulated day's zone-hours: done and in progress per worker (`host:pid`), and queued.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Progress {
    /// (worker, done, in progress), by worker.
    pub workers: Vec<(String, i64, i64)>,
    pub queued: i64,
}

/// The zone-hours of `run`: done per worker (their results), in progress per worker (claimed
/// jobs whose lease runs), queued.
pub async fn progress(pool: &PgPool, run: Uuid) -> Result<Progress, sqlx::Error> {
    let done = by_worker(pool, run).await?;
    let prefix = format!("{run}/%");
    let pending = sqlx::query_as::<_, (crate::domain::JobStatus, Option<String>, i64)>(
        "SELECT status, claimed_by, count(*) FROM jobs
          WHERE kind = $1 AND status IN ('queued', 'running') AND dedup_key LIKE $2
          GROUP BY status, claimed_by",
    )
    .bind(ZONE_HOUR)
    .bind(&prefix)
    .fetch_all(pool)
    .await?;
    let mut running: BTreeMap<String, i64> = BTreeMap::new();
    let mut queued = 0;
    for (status, worker, n) in pending {
        if status == crate::domain::JobStatus::Queued {
            queued += n;
        } else {
            *running
                .entry(worker.unwrap_or_else(|| "?".into()))
                .or_default() += n;
        }
    }
    let mut names: Vec<String> = done.keys().chain(running.keys()).cloned().collect();
    names.sort();
    names.dedup();
    let workers = names
        .into_iter()
        .map(|w| {
            let d = done.get(&w).copied().unwrap_or(0);
            let r = running.get(&w).copied().unwrap_or(0);
            (w, d, r)
        })
        .collect();
    Ok(Progress { workers, queued })
}
