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
/// trip counts, inserted in the network)`, stored in [`Trip::BYTES`] bytes (see [`encode`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Trip(pub u32, pub bool, pub Option<f64>, pub bool);

impl Trip {
    /// Bytes per trip: the spawn index (u32, little-endian), a flags byte (1: entitled, 2: has a
    /// delay, 4: inserted) and the delay (f64, little-endian; 0 without one).
    pub const BYTES: usize = 13;

    fn of(t: &grid_sim::TripRecord) -> Trip {
        Trip(
            t.vehicle,
            t.entitled,
            t.delay_s_per_km,
            t.insert_s.is_some(),
        )
    }
}

/// A zone-hour's trips as stored (`zone_hour_results.pp` / `.mp`, bytea): [`Trip::BYTES`] per
/// trip, exact (the delays keep every bit), with nothing to parse. (As jsonb, the server's
/// parsing of some 3,000 trips per zone-hour alone took 2.6 % of the machine's CPU in the
/// 318-zone day, and the day's process built and read them as JSON values.)
pub fn encode(trips: &[Trip]) -> Vec<u8> {
    let mut out = Vec::with_capacity(trips.len() * Trip::BYTES);
    for t in trips {
        out.extend_from_slice(&t.0.to_le_bytes());
        let flags = u8::from(t.1) | (u8::from(t.2.is_some()) << 1) | (u8::from(t.3) << 2);
        out.push(flags);
        out.extend_from_slice(&t.2.unwrap_or(0.0).to_le_bytes());
    }
    out
}

/// The trips of [`encode`]; an error for bytes that are not whole trips or carry unknown flags.
pub fn decode(bytes: &[u8]) -> Result<Vec<Trip>, String> {
    if !bytes.len().is_multiple_of(Trip::BYTES) {
        return Err(format!(
            "{} bytes are not whole trips of {} bytes",
            bytes.len(),
            Trip::BYTES
        ));
    }
    bytes
        .chunks_exact(Trip::BYTES)
        .map(|c| {
            let vehicle = u32::from_le_bytes(c[0..4].try_into().unwrap());
            let flags = c[4];
            if flags & !7 != 0 {
                return Err(format!("unknown trip flags {flags:#x}"));
            }
            let delay = f64::from_le_bytes(c[5..13].try_into().unwrap());
            Ok(Trip(
                vehicle,
                flags & 1 != 0,
                (flags & 2 != 0).then_some(delay),
                flags & 4 != 0,
            ))
        })
        .collect()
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
    sqlx::query(
        "INSERT INTO zone_hour_results (run_id, zone, start_at, worker, pp, mp, created_at)
         VALUES ($1, $2, $3, $4, $5, $6, $7) ON CONFLICT DO NOTHING",
    )
    .bind(run)
    .bind(&zone)
    .bind(start)
    .bind(crate::infra::telemetry::worker_name())
    .bind(encode(&pp))
    .bind(encode(&mp))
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
        pp: Vec<u8>,
        mp: Vec<u8>,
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
    let parse = |v: Vec<u8>| decode(&v).map_err(|e| ZoneHourError::from(anyhow::anyhow!(e)));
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

#[cfg(test)]
mod tests {
    use super::{decode, encode, Trip};

    #[test]
    fn trips_round_trip_exactly_and_bad_bytes_are_refused() {
        let trips = vec![
            Trip(0, false, None, false),
            Trip(7, true, Some(-0.1 + 0.2), true),
            Trip(u32::MAX, false, Some(f64::MIN_POSITIVE), true),
            Trip(3, true, Some(0.0), false),
        ];
        let bytes = encode(&trips);
        assert_eq!(bytes.len(), trips.len() * Trip::BYTES);
        let back = decode(&bytes).unwrap();
        assert_eq!(back, trips);
        assert_eq!(back[1].2.unwrap().to_bits(), (-0.1f64 + 0.2).to_bits());
        assert!(decode(&bytes[..bytes.len() - 1]).is_err());
        let mut bad = bytes.clone();
        bad[4] = 8;
        assert!(decode(&bad).is_err());
        assert_eq!(decode(&[]).unwrap(), vec![]);
    }
}
