//! Operational metrics: what an operator's Prometheus scrapes from `GET /metrics` (the route and
//! its database gauges are in [`crate::domain::monitoring`]). One process-wide recorder (the `metrics`
//! facade with the Prometheus exporter's recorder); the concepts call the small functions below,
//! so every metric's name and labels are written in one place.
//!
//! Label values are bounded: routes are the router's templates (`/api/v1/passes/{id}`, never the
//! raw path), reasons are fixed strings, devices are registered controllers (a city has tens).

use std::sync::OnceLock;
use std::time::Instant;

use axum::extract::{MatchedPath, Request};
use axum::middleware::Next;
use axum::response::Response;
use metrics::{counter, gauge, histogram};
use metrics_exporter_prometheus::{PrometheusBuilder, PrometheusHandle};

static HANDLE: OnceLock<PrometheusHandle> = OnceLock::new();

/// Latency buckets in seconds (histograms are rendered as Prometheus histograms, not summaries).
const SECONDS_BUCKETS: &[f64] = &[
    0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0,
];
/// Settlement lag buckets in seconds (end of the hour to settled): 10 s .. 1 day.
const LAG_BUCKETS: &[f64] = &[
    10.0, 30.0, 60.0, 120.0, 300.0, 600.0, 1800.0, 3600.0, 7200.0, 21600.0, 86400.0,
];

/// Group-commit batch sizes: every size from 1 to 64 (so a p99 read off the buckets is exact
/// there), then coarser up to the largest allowed batch.
const BATCH_BUCKETS: [f64; 68] = {
    let mut b = [0.0; 68];
    let mut i = 0;
    while i < 64 {
        b[i] = (i + 1) as f64;
        i += 1;
    }
    b[64] = 128.0;
    b[65] = 256.0;
    b[66] = 512.0;
    b[67] = 1000.0;
    b
};

/// The process's recorder, installed on first use (also by tests, which build many apps in one
/// process: they share it).
pub fn handle() -> &'static PrometheusHandle {
    HANDLE.get_or_init(|| {
        let recorder = PrometheusBuilder::new()
            .set_buckets(SECONDS_BUCKETS)
            .and_then(|b| {
                b.set_buckets_for_metric(
                    metrics_exporter_prometheus::Matcher::Full("settlement_lag_seconds".into()),
                    LAG_BUCKETS,
                )
            })
            .and_then(|b| {
                b.set_buckets_for_metric(
                    metrics_exporter_prometheus::Matcher::Full("purchase_batch_size".into()),
                    &BATCH_BUCKETS,
                )
            })
            .expect("the buckets are not empty")
            .build_recorder();
        let handle = recorder.handle();
        // Another recorder may already be installed (never in this crate): then ours only renders.
        let _ = metrics::set_global_recorder(recorder);
        describe();
        handle
    })
}

fn describe() {
    use metrics::{describe_counter, describe_gauge, describe_histogram, Unit};
    describe_counter!(
        "http_requests_total",
        "HTTP requests by method, route and status"
    );
    describe_histogram!(
        "purchase_batch_size",
        "One-step purchases written per group commit (one transaction)"
    );
    describe_histogram!(
        "http_request_duration_seconds",
        Unit::Seconds,
        "HTTP request latency by method and route"
    );
    describe_counter!(
        "purchases_total",
        "pass purchase requests by outcome: purchased, replayed, or the refusal's reason"
    );
    describe_counter!("detections_total", "detections accepted, per device");
    describe_counter!(
        "detection_rejections_total",
        "detections refused, per device and reason (the item's field, settled, duplicate)"
    );
    describe_histogram!(
        "settlement_lag_seconds",
        Unit::Seconds,
        "end of the zone-hour to its settlement"
    );
    describe_gauge!(
        "simulation_zone_hours_in_progress",
        "zone-hours being simulated now, per worker (host:pid)"
    );
    describe_counter!(
        "simulation_zone_hours_total",
        "zone-hours simulated, per worker (host:pid)"
    );
}

/// The Prometheus text of every metric recorded in this process.
pub fn render() -> String {
    handle().render()
}

/// Middleware: count every request and time it, by the route template it matched.
pub async fn track(req: Request, next: Next) -> Response {
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map(|p| p.as_str().to_string())
        .unwrap_or_else(|| "unmatched".to_string());
    let method = req.method().as_str().to_string();
    let t0 = Instant::now();
    let resp = next.run(req).await;
    let status = resp.status().as_u16().to_string();
    histogram!("http_request_duration_seconds", "method" => method.clone(), "route" => route.clone())
        .record(t0.elapsed().as_secs_f64());
    counter!("http_requests_total", "method" => method, "route" => route, "status" => status)
        .increment(1);
    resp
}

/// A purchase request's outcome: `purchased`, `replayed` or the refusal's reason.
pub fn purchase(kind: &'static str, outcome: &'static str) {
    counter!("purchases_total", "kind" => kind, "outcome" => outcome).increment(1);
}

/// A group commit of one-step purchases of `n` requests.
pub fn purchase_batch(n: usize) {
    histogram!("purchase_batch_size").record(n as f64);
}

/// A device's detection batch: `accepted` stored, and the refused items by reason.
pub fn detections<'a>(device: &str, accepted: usize, rejected: impl Iterator<Item = &'a str>) {
    if accepted > 0 {
        counter!("detections_total", "device" => device.to_string()).increment(accepted as u64);
    }
    for reason in rejected {
        counter!("detection_rejections_total", "device" => device.to_string(), "reason" => rejection_reason(reason))
            .increment(1);
    }
}

/// The bounded label of a rejection: the field the reason starts with (`plate: ...` -> `plate`),
/// or `other`.
fn rejection_reason(reason: &str) -> &'static str {
    if reason.contains("already settled") {
        return "settled";
    }
    match reason.split(':').next().unwrap_or("").trim() {
        "plate" => "plate",
        "zone" => "zone",
        "seen_at" => "seen_at",
        "settled" => "settled",
        _ => "other",
    }
}

/// A zone-hour was settled `lag_s` seconds after its end.
pub fn settled(lag_s: f64) {
    histogram!("settlement_lag_seconds").record(lag_s.max(0.0));
}

/// This process's name among workers: `host:pid`.
pub fn worker_name() -> &'static str {
    static NAME: OnceLock<String> = OnceLock::new();
    NAME.get_or_init(|| {
        let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
            .ok()
            .map(|h| h.trim().to_string())
            .filter(|h| !h.is_empty())
            .or_else(|| std::env::var("HOSTNAME").ok())
            .unwrap_or_else(|| "localhost".into());
        format!("{host}:{}", std::process::id())
    })
}

/// Held while a zone-hour is being simulated: the in-progress gauge counts it, and its end counts
/// one more zone-hour done.
pub struct ZoneHourGuard;

pub fn zone_hour_started() -> ZoneHourGuard {
    gauge!("simulation_zone_hours_in_progress", "worker" => worker_name()).increment(1.0);
    ZoneHourGuard
}

impl Drop for ZoneHourGuard {
    fn drop(&mut self) {
        gauge!("simulation_zone_hours_in_progress", "worker" => worker_name()).decrement(1.0);
        counter!("simulation_zone_hours_total", "worker" => worker_name()).increment(1);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejection_reasons_are_bounded() {
        assert_eq!(rejection_reason("plate: not a plate"), "plate");
        assert_eq!(rejection_reason("seen_at: too old"), "seen_at");
        assert_eq!(rejection_reason("zone: not served by this device"), "zone");
        assert_eq!(rejection_reason("anything else"), "other");
        assert_eq!(
            rejection_reason("seen_at: its zone-hour is already settled"),
            "settled"
        );
    }
}
