//! Priority Pass backend: the web service drivers, city admins, finance and traffic controllers use.
//!
//! Module map (each concept lives in one place):
//! - [`infra`] (at the bottom): configuration, the database pool and private cluster, the
//!   clocks, the metrics recorder, group commit, rate limits.
//! - [`startup`]: builds the router and serves it (binds port 0 in tests).
//! - [`error`]: the one error type, rendered as RFC 9457 problem bodies.
//! - [`extract`]: JSON / query extractors whose rejections name the offending field.
//! - [`domain`]: newtypes that parse once (`Plate`, `Cents`, `ZoneCode`, `SlotStart`).
//! - [`auth`]: users, password hashing, sessions, roles, CSRF, login rate limit.
//! - [`ledger`]: the append-only double-entry ledger.
//! - [`wallet`]: wallet balance and entries.
//! - [`payments`]: idempotent top-ups (test provider or a signed provider webhook).
//! - [`vehicles`], [`zones`] (zones and hourly slots), [`quotes`], [`passes`] (purchase, cancel).
//! - [`one_step`]: the one-step purchase at the published price (no quote), written in group
//!   commits by [`infra::group_commit`] (concurrent requests in one transaction, each its own answer).
//! - [`vehicles`], [`zones`] (zones and hourly slots), [`quotes`], [`passes`] (purchase, cancel),
//!   [`route_passes`] (one quote, purchase and refund for the zones of a trip).
//! - [`entitlements`]: controller devices, the entitlement feed and detections.
//! - [`grants`]: authority grants (plates the city entitles without a pass, at a priority level).
//! - [`policy`] (zone policies), [`delay_tables`] (grid_sim sweeps cached in PostgreSQL),
//!   [`pricing`] (pricing runs from market_sim, publishing), [`forecasts`] (grid_sim per slot),
//!   [`jobs`] (the PostgreSQL job queue and worker), [`settlement`] (rebates), [`reports`] (payouts).
//! - [`simulate`]: the simulated day (digital twin); [`zone_hours`]: its zone-hours as queue jobs
//!   that any `backend worker` runs; [`demo`]: the demo city seed.
//! - [`low_income`]: low-income verification (the discount), [`statements`]: monthly wallet statements.
//! - [`audit`]: the admin audit log.
//! - [`infra::telemetry`] (counters and histograms, one recorder per process), [`monitoring`]
//!   (`GET /metrics` for Prometheus, with the database's gauges).
//! - [`openapi`]: the OpenAPI document.
//! - [`web`]: the server-rendered pages.
//! - [`cli`]: the `backend` command line.

pub mod audit;
pub mod auth;
pub mod cities;
pub mod cli;
pub mod clock_api;
pub mod delay_tables;
pub mod demo;
pub mod domain;
pub mod entitlements;
pub mod error;
pub mod extract;
pub mod feed_cache;
pub mod forecasts;
pub mod grants;
pub mod infra;
pub mod jobs;
pub mod ledger;
pub mod low_income;
pub mod monitoring;
pub mod one_step;
pub mod openapi;
pub mod passes;
pub mod payments;
pub mod policy;
pub mod pricing;
pub mod problems;
pub mod quotes;
pub mod reports;
pub mod route_passes;
pub mod sessions;
pub mod settlement;
pub mod simulate;
pub mod startup;
pub mod state;
pub mod statements;
pub mod sweeps;
#[cfg(feature = "testing")]
pub mod testing;
pub mod tiers;
pub mod vehicles;
pub mod wallet;
pub mod web;
pub mod worker;
pub mod zone_hours;
pub mod zones;

pub use startup::Application;
pub use state::AppState;
