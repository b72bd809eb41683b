//! grid_sim (docs written below)

pub mod config;
pub mod engine;
pub mod metrics;
pub mod network;
pub mod rng;
pub mod sweep;

pub use config::{default_timing, ConfigError, ControllerKind, Entitlement, MetricDefs, Rules, SimConfig, Timing};
pub use metrics::{GroupDelays, MeanMedian, Metrics, RunResult, SeedMetrics, Summary, TripRecord};
pub use network::Network;

use rayon::prelude::*;

/// Build the network a configuration runs on (3x3: the reference routes; other sizes: generated
/// shortest paths).
pub fn build_network(cfg: &SimConfig) -> Network {
    Network::build(cfg.rows, cfg.cols, true)
}

/// Run one simulation.
pub fn simulate(cfg: &SimConfig) -> Result<RunResult, ConfigError> {
    cfg.validate()?;
    let net = build_network(cfg);
    Ok(engine::run(cfg, &net))
}

/// Run one simulation on a prebuilt network (saves the network build when running many seeds).
pub fn simulate_on(cfg: &SimConfig, net: &Network) -> Result<RunResult, ConfigError> {
    cfg.validate()?;
    if net.rows != cfg.rows || net.cols != cfg.cols {
        return Err(ConfigError { param: "grid", message: format!("network is {}x{} but the config asks for {}x{}", net.rows, net.cols, cfg.rows, cfg.cols) });
    }
    Ok(engine::run(cfg, net))
}

/// Run `cfg` once per seed (in parallel with rayon) and average the metrics over seeds.
pub fn simulate_seeds(cfg: &SimConfig, seeds: &[u64]) -> Result<Summary, ConfigError> {
    cfg.validate()?;
    if seeds.is_empty() {
        return Err(ConfigError { param: "seeds", message: "at least one seed is needed".into() });
    }
    let net = build_network(cfg);
    let per: Vec<SeedMetrics> = seeds
        .par_iter()
        .map(|&s| {
            let mut c = cfg.clone();
            c.seed = s;
            SeedMetrics { seed: s, metrics: engine::run(&c, &net).metrics }
        })
        .collect();
    let ms: Vec<Metrics> = per.iter().map(|p| p.metrics).collect();
    Ok(Summary { seeds: seeds.to_vec(), metrics: metrics::mean_metrics(&ms), per_seed: per })
}

/// Delay forecast for one zone-hour [s/km], each the mean over seeds of per-run medians.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Forecast {
    /// Entitled vehicles under Priority Pass (gamma, tau).
    pub entitled_s_per_km: f64,
    /// Non-entitled vehicles under Priority Pass (gamma, tau).
    pub non_entitled_s_per_km: f64,
    /// All vehicles under Max-Pressure with the same seeds (same arrivals): the "no pass" figure.
    pub without_pass_s_per_km: f64,
}

/// Forecast with the default configuration (paper rules, project metrics, default timing for the
/// flow). See [`forecast_with`].
pub fn forecast(rows: usize, cols: usize, flow: f64, gamma: f64, tau: f64, seeds: &[u64]) -> Result<Forecast, ConfigError> {
    let base = SimConfig { rows, cols, flow_veh_h: flow, gamma, tau, ..SimConfig::default() };
    forecast_with(&base, seeds)
}

/// Forecast from a base configuration: Priority Pass with `base.gamma`/`base.tau` for the two
/// groups, and Max-Pressure (same seeds, hence the same arrivals and routes) for the figure
/// without pass. A group with no completed vehicle falls back to the all-vehicles median.
pub fn forecast_with(base: &SimConfig, seeds: &[u64]) -> Result<Forecast, ConfigError> {
    let mut pp = base.clone();
    pp.controller = ControllerKind::PriorityPass;
    let mut mp = base.clone();
    mp.controller = ControllerKind::MaxPressure;
    let a = simulate_seeds(&pp, seeds)?;
    let b = simulate_seeds(&mp, seeds)?;
    let all = a.metrics.delay_s_per_km.all.median.unwrap_or(f64::NAN);
    Ok(Forecast {
        entitled_s_per_km: a.metrics.delay_s_per_km.entitled.median.unwrap_or(all),
        non_entitled_s_per_km: a.metrics.delay_s_per_km.non_entitled.median.unwrap_or(all),
        without_pass_s_per_km: b.metrics.delay_s_per_km.all.median.unwrap_or(f64::NAN),
    })
}
