//! The application state every handler and service receives: the database pool, the clock, the
//! configuration and the process's short-lived caches and limits. It sits at the bottom of the
//! backend: it imports only leaf modules (configuration, clock, caches, limits, the group commit of
//! one-step purchases and their statement), never a concept
//! or a route, so every concept can take it without an import cycle.

use std::sync::Arc;

use sqlx::PgPool;

use crate::infra::clock::Clock;
use crate::infra::config::Config;

#[derive(Clone)]
pub struct AppState {
    pub pool: PgPool,
    pub config: Arc<Config>,
    pub clock: Clock,
    pub login_limiter: Arc<crate::infra::rate_limit::RateLimiter>,
    pub signup_limiter: Arc<crate::infra::rate_limit::RateLimiter>,
    pub delay_cache: crate::domain::sweeps::Cache,
    pub feed_cache: Arc<crate::domain::feed_cache::FeedCache>,
    pub sessions: Arc<crate::domain::sessions::SessionCache>,
    /// One-step purchases gathered into group commits (one batch per driver at a time).
    pub buys: Buys,
}

/// The batcher of one-step purchases (see [`crate::domain::one_step`] and [`crate::infra::group_commit`]).
pub type Buys = crate::domain::one_step::Buys;

fn buys(pool: &PgPool, clock: &Clock, config: &Config) -> Buys {
    // The batches run on connections of their own, planned without sequential scans.
    let pool = crate::infra::db::keyed_pool(pool, config.group_commit_lanes);
    let clock = clock.clone();
    crate::infra::group_commit::GroupCommit::new(
        config.group_commit_max,
        config.group_commit_lanes,
        |b: &crate::domain::one_step::Buy| b.user_id,
        crate::infra::telemetry::purchase_batch,
        Arc::new(move |batch: Vec<crate::domain::one_step::Buy>| {
            let (pool, clock) = (pool.clone(), clock.clone());
            Box::pin(
                async move { crate::domain::one_step::execute(&pool, &batch, clock.now()).await },
            )
        }),
    )
    // A batch locks its slots' rows until its commit is flushed: two lanes never take one slot.
    .with_place(crate::domain::one_step::Buy::slot_hash)
}

impl AppState {
    pub fn new(pool: PgPool, config: Config) -> AppState {
        let clock = if config.simulated_clock {
            Clock::simulated(chrono::Utc::now())
        } else {
            Clock::real()
        };
        AppState {
            buys: buys(&pool, &clock, &config),
            pool,
            clock,
            login_limiter: Arc::new(crate::infra::rate_limit::RateLimiter::new(
                config.login_rate_per_min,
            )),
            signup_limiter: Arc::new(crate::infra::rate_limit::RateLimiter::new(
                config.signup_rate_per_min,
            )),
            delay_cache: crate::domain::sweeps::Cache::new(64),
            feed_cache: Default::default(),
            sessions: Default::default(),
            config: Arc::new(config),
        }
    }
}
