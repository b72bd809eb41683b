//! Delay tables from `grid_sim` sweeps, computed once per set of grid parameters and cached in
//! PostgreSQL (and in memory), never per request.

use std::sync::Arc;

use chrono::{DateTime, Utc};
use sqlx::PgPool;
use uuid::Uuid;

pub use crate::domain::sweeps::{grid_sim_fingerprint, Cache, CachedTable, SweepParams};

/// Why a delay table could not be had.
#[derive(Debug, thiserror::Error)]
pub enum DelayTableError {
    #[error(transparent)]
    Db(#[from] sqlx::Error),
    #[error(transparent)]
    Internal(#[from] anyhow::Error),
    /// The error of a computation several callers waited for (the cache's single flight), as
    /// seen by a caller that is not its last holder.
    #[error("{0}")]
    Shared(Arc<DelayTableError>),
}

impl DelayTableError {
    /// The error of a single flight: the last holder gets it whole, the others [`Self::Shared`].
    pub fn shared(e: Arc<Self>) -> Self {
        match Arc::try_unwrap(e) {
            Ok(e) => e,
            Err(e) => DelayTableError::Shared(e),
        }
    }
}

/// The delay table for `params`: from memory (`cache`), else from the database, else computed
/// with grid_sim (on the blocking pool) and stored (created at `now`). Concurrent callers of one
/// key compute it once.
pub async fn get_or_compute(
    pool: &PgPool,
    cache: &Cache,
    now: DateTime<Utc>,
    params: &SweepParams,
) -> Result<CachedTable, DelayTableError> {
    let key = params.key();
    cache
        .try_get_with(key.clone(), load_or_compute(pool, now, params, key))
        .await
        .map_err(DelayTableError::shared)
}

async fn load_or_compute(
    pool: &PgPool,
    now: DateTime<Utc>,
    params: &SweepParams,
    key: String,
) -> Result<CachedTable, DelayTableError> {
    let row: Option<(Uuid, serde_json::Value, f64)> =
        sqlx::query_as("SELECT id, rows, compute_s FROM delay_tables WHERE params_key = $1")
            .bind(&key)
            .fetch_optional(pool)
            .await?;
    let (id, rows, compute_s) = match row {
        Some((id, rows, compute_s)) => {
            let rows: Vec<grid_sim::sweep::DelayRow> = serde_json::from_value(rows)
                .map_err(|e| anyhow::anyhow!("stored delay table: {e}"))?;
            (id, rows, compute_s)
        }
        None => {
            let spec = params.spec();
            let t0 = std::time::Instant::now();
            let rows = tokio::task::spawn_blocking(move || grid_sim::sweep::run_sweep(&spec))
                .await
                .map_err(anyhow::Error::from)?;
            let compute_s = t0.elapsed().as_secs_f64();
            tracing::info!(
                runs = params.flows.len()
                    * (1 + params.gammas.len() * params.taus.len())
                    * params.seeds.len(),
                compute_s,
                "computed a delay table with grid_sim"
            );
            let id = Uuid::new_v4();
            let stored: Uuid = sqlx::query_scalar(
                "INSERT INTO delay_tables (id, params_key, params, rows, compute_s, created_at) VALUES ($1, $2, $3, $4, $5, $6)
                 ON CONFLICT (params_key) DO UPDATE SET params_key = EXCLUDED.params_key RETURNING id",
            )
            .bind(id)
            .bind(&key)
            .bind(serde_json::to_value(params).unwrap())
            .bind(serde_json::to_value(&rows).unwrap())
            .bind(compute_s)
            .bind(now)
            .fetch_one(pool)
            .await?;
            (stored, rows, compute_s)
        }
    };
    let table = market_sim::DelayTable::from_grid_rows(&rows)
        .map_err(|e| anyhow::anyhow!("delay table: {e}"))?;
    Ok(CachedTable {
        id,
        table: Arc::new(table),
        rows: Arc::new(rows),
        compute_s,
    })
}
