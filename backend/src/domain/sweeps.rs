//! The grid_sim sweeps behind pricing: their parameters (the cache key), the fingerprint of
//! grid_sim's behaviour in that key, and the cached table type. Computing and storing a table is
//! [`crate::domain::delay_tables`].

use std::sync::Arc;

use serde::{Deserialize, Serialize};
use uuid::Uuid;

/// The grid parameters of a sweep. The cache key is their canonical JSON.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SweepParams {
    pub rows: usize,
    pub cols: usize,
    pub flows: Vec<f64>,
    pub gammas: Vec<f64>,
    pub taus: Vec<f64>,
    pub seeds: Vec<u64>,
    pub warmup_s: f64,
    pub duration_s: f64,
    pub rules: String,
    pub grid_sim_version: String,
    /// The controller of the pass system: `priority-pass` or `pressure-pass` (a zone policy's
    /// `controller`). The rows with gamma = tau = 0 are the same controller without entitled vehicles.
    #[serde(default = "priority_pass")]
    pub controller: String,
}

fn priority_pass() -> String {
    "priority-pass".into()
}

/// The grid_sim controller of a controller name (`priority-pass`, else `pressure-pass`).
pub fn controller_kind(name: &str) -> grid_sim::ControllerKind {
    match name {
        "priority-pass" => grid_sim::ControllerKind::PriorityPass,
        _ => grid_sim::ControllerKind::PressurePass,
    }
}

impl SweepParams {
    /// The production grid: flows 50..400 veh/h, 6 gammas x 5 taus, 3 seeds (744 runs).
    pub fn standard() -> SweepParams {
        SweepParams {
            rows: 3,
            cols: 3,
            flows: (1..=8).map(|i| 50.0 * i as f64).collect(),
            gammas: vec![0.05, 0.1, 0.2, 0.3, 0.4, 0.5],
            taus: vec![0.2, 0.4, 0.6, 0.8, 1.0],
            seeds: vec![1, 2, 3],
            warmup_s: 600.0,
            duration_s: 3600.0,
            rules: "paper".into(),
            grid_sim_version: grid_sim_fingerprint().into(),
            controller: priority_pass(),
        }
    }

    /// The same sweep for another controller (a zone policy's `controller`).
    /// The sweep `PP_SWEEP` chose.
    pub fn chosen(choice: crate::infra::config::SweepChoice) -> SweepParams {
        match choice {
            crate::infra::config::SweepChoice::Standard => SweepParams::standard(),
            crate::infra::config::SweepChoice::Small => SweepParams::small(),
        }
    }

    pub fn for_controller(&self, controller: &str) -> SweepParams {
        SweepParams {
            controller: controller.to_string(),
            ..self.clone()
        }
    }
    /// A small grid for tests and quick demos (3 flows x 3 gammas x 2 taus, 1 seed).
    pub fn small() -> SweepParams {
        SweepParams {
            flows: vec![100.0, 250.0, 400.0],
            gammas: vec![0.1, 0.2, 0.3],
            taus: vec![0.5, 0.8],
            seeds: vec![1],
            ..SweepParams::standard()
        }
    }
    pub fn key(&self) -> String {
        serde_json::to_string(self).expect("serializable")
    }
    pub(crate) fn spec(&self) -> grid_sim::sweep::SweepSpec {
        let base = grid_sim::SimConfig {
            rows: self.rows,
            cols: self.cols,
            warmup_s: self.warmup_s,
            duration_s: self.duration_s,
            controller: controller_kind(&self.controller),
            ..grid_sim::SimConfig::default()
        };
        grid_sim::sweep::SweepSpec {
            flows: self.flows.clone(),
            gammas: self.gammas.clone(),
            taus: self.taus.clone(),
            seeds: self.seeds.clone(),
            base,
        }
    }
}

/// What identifies grid_sim's behaviour in the cache key: its crate version and a hash of the
/// full trip records of a short Priority Pass run and a short Pressure-Pass run (3x3, 250 veh/h, 15 simulated minutes, seed 1,
/// about 10 ms). Any change of the simulator that changes its output changes the key, so a
/// stored table is never served for a different grid_sim, even when its version was not bumped.
pub fn grid_sim_fingerprint() -> &'static str {
    static FP: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    FP.get_or_init(|| {
        use sha2::{Digest, Sha256};
        let cfg = grid_sim::SimConfig {
            flow_veh_h: 250.0,
            gamma: 0.2,
            tau: 0.8,
            warmup_s: 300.0,
            duration_s: 600.0,
            seed: 1,
            record_trips: true,
            controller: grid_sim::ControllerKind::PriorityPass,
            ..grid_sim::SimConfig::default()
        };
        let run = grid_sim::simulate(&cfg).expect("the fingerprint run is a valid configuration");
        let mut bytes = serde_json::to_vec(&run).expect("serializable");
        let ppp = grid_sim::SimConfig {
            controller: grid_sim::ControllerKind::PressurePass,
            ..cfg
        };
        let run = grid_sim::simulate(&ppp).expect("the fingerprint run is a valid configuration");
        bytes.extend(serde_json::to_vec(&run).expect("serializable"));
        let h = Sha256::digest(&bytes);
        format!("fp-{}", crate::infra::hex(&h[..8]))
    })
}

/// A loaded delay table with its cache id.
#[derive(Clone)]
pub struct CachedTable {
    pub id: Uuid,
    pub table: Arc<market_sim::DelayTable>,
    pub rows: Arc<Vec<grid_sim::sweep::DelayRow>>,
    pub compute_s: f64,
}

/// The delay tables loaded by this process, one per sweep key. `moka`'s `try_get_with` is the
/// single flight: callers of one key wait for one computation, callers of other keys do not wait
/// at all, and a failed computation is not cached (the next caller tries again).
pub type Cache = moka::future::Cache<String, CachedTable>;
