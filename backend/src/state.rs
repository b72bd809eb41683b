//! The application state every handler and service receives: the database pool, the clock, the
//! configuration and the process's short-lived caches and limits. It sits at the bottom of the
//! backend: it imports only leaf modules (configuration, clock, caches, limits), never a concept
//! or a route, so every concept can take it without an import cycle.

use std::sync::Arc;

use sqlx::PgPool;

use crate::clock::Clock;
use crate::config::Config;

#[derive(Clone)]
pub struct AppState {
    pub pool: PgPool,
    pub config: Arc<Config>,
    pub clock: Clock,
    pub login_limiter: Arc<crate::rate_limit::RateLimiter>,
    pub signup_limiter: Arc<crate::rate_limit::RateLimiter>,
    pub delay_cache: crate::sweeps::Cache,
    pub feed_cache: Arc<crate::feed_cache::FeedCache>,
    pub sessions: Arc<crate::sessions::SessionCache>,
}

impl AppState {
    pub fn new(pool: PgPool, config: Config) -> AppState {
        let clock = if config.simulated_clock {
            Clock::simulated(chrono::Utc::now())
        } else {
            Clock::real()
        };
        AppState {
            pool,
            clock,
            login_limiter: Arc::new(crate::rate_limit::RateLimiter::new(
                config.login_rate_per_min,
            )),
            signup_limiter: Arc::new(crate::rate_limit::RateLimiter::new(
                config.signup_rate_per_min,
            )),
            delay_cache: Default::default(),
            feed_cache: Default::default(),
            sessions: Default::default(),
            config: Arc::new(config),
        }
    }
}
