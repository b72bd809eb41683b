//! Delay tables computed on the fly with `grid_sim` (instead of reading a CSV).

use crate::delay::DelayTable;
use crate::error::{MarketError, Result};
use grid_sim::sweep::{run_sweep, SweepSpec};

/// The reference's gamma grid (12 values).
pub const REFERENCE_GAMMAS: [f64; 12] = [
    0.01, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95,
];
/// The reference's tau grid (11 values).
pub const REFERENCE_TAUS: [f64; 11] = [0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95];

/// What to simulate.
#[derive(Debug, Clone, PartialEq)]
pub struct SimTableOptions {
    /// Flows [veh/h per entrance].
    pub flows: Vec<f64>,
    pub gammas: Vec<f64>,
    pub taus: Vec<f64>,
    /// Seeds 1..=seeds per cell (delays are means over seeds of per-run medians).
    pub seeds: u64,
    /// `grid_sim` base configuration (3x3 grid, rules, warm-up, duration, ...).
    pub base: grid_sim::SimConfig,
}

impl Default for SimTableOptions {
    fn default() -> Self {
        SimTableOptions {
            flows: vec![100.0, 250.0],
            gammas: REFERENCE_GAMMAS.to_vec(),
            taus: REFERENCE_TAUS.to_vec(),
            seeds: 3,
            base: grid_sim::SimConfig::default(),
        }
    }
}

/// Run a `grid_sim` sweep (in parallel on the rayon pool; results do not depend on the thread
/// count) and build a [`DelayTable`] with [`DelayTable::from_grid_rows`].
pub fn simulate_table(opts: &SimTableOptions) -> Result<DelayTable> {
    if opts.flows.is_empty() || opts.gammas.is_empty() || opts.taus.is_empty() || opts.seeds == 0 {
        return Err(MarketError::InvalidParameter(
            "the simulated table needs flows, gammas, taus and >= 1 seed".into(),
        ));
    }
    if let Some(g) = opts.gammas.iter().find(|g| !(**g > 0.0 && **g < 1.0)) {
        return Err(MarketError::InvalidParameter(format!(
            "simulated gammas must be in (0, 1), got {g}"
        )));
    }
    if let Some(t) = opts.taus.iter().find(|t| !(0.0..=1.0).contains(*t)) {
        return Err(MarketError::InvalidParameter(format!(
            "simulated taus must be in [0, 1], got {t}"
        )));
    }
    if let Some(f) = opts.flows.iter().find(|f| !(f.is_finite() && **f > 0.0)) {
        return Err(MarketError::InvalidParameter(format!(
            "simulated flows must be > 0, got {f}"
        )));
    }
    let spec = SweepSpec {
        flows: opts.flows.clone(),
        gammas: opts.gammas.clone(),
        taus: opts.taus.clone(),
        seeds: (1..=opts.seeds).collect(),
        base: opts.base.clone(),
    };
    let rows = run_sweep(&spec);
    DelayTable::from_grid_rows(&rows)
}
