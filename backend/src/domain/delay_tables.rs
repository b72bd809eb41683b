//! Delay tables from `grid_sim` sweeps, computed once per set of grid parameters and cached in
//! PostgreSQL (and in memory), never per request.

use std::sync::Arc;

use uuid::Uuid;

use crate::api::error::{AppError, AppResult};
use crate::state::AppState;

pub use crate::domain::sweeps::{grid_sim_fingerprint, Cache, CachedTable, SweepParams};

/// The delay table for `params`: from memory, else from the database, else computed with
/// grid_sim (on the blocking pool) and stored. Concurrent callers of one key compute it once.
pub async fn get_or_compute(state: &AppState, params: &SweepParams) -> AppResult<CachedTable> {
    let key = params.key();
    state
        .delay_cache
        .try_get_with(key.clone(), load_or_compute(state, params, key))
        .await
        .map_err(|e| e.shared())
}

async fn load_or_compute(
    state: &AppState,
    params: &SweepParams,
    key: String,
) -> AppResult<CachedTable> {
    let row: Option<(Uuid, serde_json::Value, f64)> =
        sqlx::query_as("SELECT id, rows, compute_s FROM delay_tables WHERE params_key = $1")
            .bind(&key)
            .fetch_optional(&state.pool)
            .await?;
    let (id, rows, compute_s) = match row {
        Some((id, rows, compute_s)) => {
            let rows: Vec<grid_sim::sweep::DelayRow> = serde_json::from_value(rows)
                .map_err(|e| AppError::Internal(anyhow::anyhow!("stored delay table: {e}")))?;
            (id, rows, compute_s)
        }
        None => {
            let spec = params.spec();
            let t0 = std::time::Instant::now();
            let rows = tokio::task::spawn_blocking(move || grid_sim::sweep::run_sweep(&spec))
                .await
                .map_err(|e| AppError::Internal(e.into()))?;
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
            .bind(state.clock.now())
            .fetch_one(&state.pool)
            .await?;
            (stored, rows, compute_s)
        }
    };
    let table = market_sim::DelayTable::from_grid_rows(&rows)
        .map_err(|e| AppError::Internal(anyhow::anyhow!("delay table: {e}")))?;
    Ok(CachedTable {
        id,
        table: Arc::new(table),
        rows: Arc::new(rows),
        compute_s,
    })
}
