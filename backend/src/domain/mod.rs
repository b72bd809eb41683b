//! The domain: each concept's records, rules and SQL, below HTTP. A service takes a pool or a
//! connection and `now`, and returns its concept's error enum (mapped to problem bodies only in
//! [`crate::api::problems`]). It imports [`crate::infra`] and nothing above.
//!
//! [`types`] holds the parse-once newtypes (`Plate`, `Cents`, `ZoneCode`, `SlotStart`) and the
//! status enums, re-exported here.

pub mod types;
pub use types::*;

pub mod audit;
pub mod auth;
pub mod cities;
pub mod delay_tables;
pub mod entitlements;
pub mod feed_cache;
pub mod forecasts;
pub mod grants;
pub mod jobs;
pub mod ledger;
pub mod low_income;
pub mod monitoring;
pub mod one_step;
pub mod passes;
pub mod payments;
pub mod policy;
pub mod pricing;
pub mod quotes;
pub mod reports;
pub mod route_passes;
pub mod sessions;
pub mod settlement;
pub mod statements;
pub mod sweeps;
pub mod tiers;
pub mod vehicles;
pub mod wallet;
pub mod zone_hours;
pub mod zones;
