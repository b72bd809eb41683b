//! Priority Pass backend: the web service drivers, city admins, finance and traffic controllers use.
//!
//! The layers, bottom to top (each imports only the ones below it; `.ci/module-graph.py` checks
//! that no module cycle exists, a folder counting as one module):
//! - [`infra`]: configuration, the database pool and private cluster, the clocks, the metrics
//!   recorder, group commit, rate limits.
//! - [`domain`]: the concepts (accounts, ledger, wallet, payments, vehicles, zones, quotes,
//!   passes, route passes, entitlements, grants, policy, pricing, forecasts, settlement, reports,
//!   statements, low income, jobs) with their records, rules, SQL and error enums.
//! - [`state`]: the application state (pool, clock, configuration, caches, limits).
//! - [`simulate`] (the simulated day), [`demo`] (the demo city seed), [`worker`] (job dispatch).
//! - [`api`]: the JSON API (handlers, extractors, the error type, problem mapping, OpenAPI);
//!   [`web`]: the server-rendered pages.
//! - [`startup`]: builds the router and serves it (binds port 0 in tests); [`cli`]: the `backend`
//!   command line.
//!
//! See `docs/architecture.md`.

pub mod api;
pub mod cli;
pub mod demo;
pub mod domain;
pub mod infra;
pub mod simulate;
pub mod startup;
pub mod state;
#[cfg(feature = "testing")]
pub mod testing;
pub mod web;
pub mod worker;

pub use startup::Application;
pub use state::AppState;
