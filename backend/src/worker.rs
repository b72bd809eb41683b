//! The background worker: `backend serve` runs one in-process (unless `PP_WORKER=0`); `backend
//! worker` runs the same loop alone, on any machine that reaches the database. Each tick it
//! settles the slots that have ended, expires unclaimed rebates past 90 days, releases expired
//! quotes, queues forecasts for slots whose sales moved, and runs ready jobs of the queue
//! ([`crate::domain::jobs`]), dispatching each by its kind.

use std::time::Duration;

use crate::domain::jobs::{self, Job, FORECAST};
use crate::state::AppState;

async fn execute(state: &AppState, job: &Job) -> Result<(), String> {
    match job.kind.as_str() {
        FORECAST => crate::domain::forecasts::run_job(&state.pool, state.clock.now(), &job.payload)
            .await
            .map_err(|e| e.to_string()),
        crate::domain::zone_hours::ZONE_HOUR => {
            crate::domain::zone_hours::run_job(&state.pool, &job.payload).await
        }
        other => Err(format!("unknown job kind {other}")),
    }
}

/// Run ready jobs until none is left (or `max` ran). Returns how many ran.
pub async fn run_ready(state: &AppState, max: usize) -> anyhow::Result<usize> {
    let mut n = 0;
    while n < max {
        let Some(job) = jobs::claim(&state.pool, state.clock.now()).await? else {
            break;
        };
        let r = execute(state, &job).await;
        jobs::finish(&state.pool, state.clock.now(), &job, r).await?;
        n += 1;
    }
    Ok(n)
}

/// One worker tick: settle ended slots, expire old unclaimed rebates, run ready jobs.
pub async fn tick(state: &AppState) -> anyhow::Result<()> {
    crate::domain::settlement::settle_due(&state.pool, state.clock.now()).await?;
    crate::domain::settlement::expire_unclaimed(&state.pool, state.clock.now()).await?;
    let mut conn = state.pool.acquire().await?;
    crate::domain::quotes::release_expired(&mut conn, None, state.clock.now()).await?;
    drop(conn);
    crate::domain::forecasts::enqueue_drifted(&state.pool, state.clock.now()).await?;
    run_ready(state, 50).await?;
    Ok(())
}

/// The worker loop (stops when `stop` resolves): a tick every second and, beside it, the
/// simulated days' zone-hours ([`crate::domain::zone_hours`]), polled every 100 ms and run as many at a
/// time as the machine has cores (a tick busy with forecasts does not hold them up).
pub async fn run_worker(state: AppState, stop: impl std::future::Future<Output = ()>) {
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let ticks = {
        let state = state.clone();
        let mut stop_rx = stop_rx.clone();
        async move {
            loop {
                if let Err(e) = tick(&state).await {
                    tracing::warn!(error = %e, "worker tick failed");
                }
                tokio::select! {
                    _ = stop_rx.changed() => break,
                    _ = tokio::time::sleep(Duration::from_millis(1000)) => {}
                }
            }
        }
    };
    let zone_hours = {
        let mut stop_rx = stop_rx;
        async move {
            let parallel = std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1);
            loop {
                let ran =
                    match crate::domain::zone_hours::run_ready(&state.pool, &state.clock, parallel)
                        .await
                    {
                        Ok(n) => n,
                        Err(e) => {
                            tracing::warn!(error = %e, "zone-hour jobs failed");
                            0
                        }
                    };
                let pause = if ran > 0 { 0 } else { 100 };
                tokio::select! {
                    _ = stop_rx.changed() => break,
                    _ = tokio::time::sleep(Duration::from_millis(pause)) => {}
                }
            }
        }
    };
    let stopper = async move {
        stop.await;
        let _ = stop_tx.send(true);
    };
    tokio::join!(ticks, zone_hours, stopper);
}
