//! Infrastructure, at the bottom of the backend: what every concept runs on and none of them is
//! about. It imports nothing of the service above it.
//!
//! - [`config`]: typed configuration from `PP_*` environment variables (clap's `env`).
//! - [`db`]: the connection pool and migrations; [`pg_cluster`]: the private PostgreSQL cluster
//!   started when `DATABASE_URL` is unset.
//! - [`clock`]: the service clock (real or simulated); [`city_clock`]: the city's time zone (local
//!   days and hours, the one display formatter of times).
//! - [`telemetry`]: the process's metrics recorder (counters and histograms).
//! - [`group_commit`]: concurrent requests written in one transaction, each its own answer.
//! - [`rate_limit`]: request limits per client IP.

pub mod city_clock;
pub mod clock;
pub mod config;
pub mod db;
pub mod group_commit;
pub mod pg_cluster;
pub mod rate_limit;
pub mod telemetry;

/// Lower-case hexadecimal of bytes (secrets, signatures, fingerprints).
pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}
