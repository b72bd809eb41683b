//! Delay-table sweeps over (flow, gamma, tau), the table `market_sim` consumes.

use crate::config::{ControllerKind, SimConfig};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// A sweep: every (flow, gamma, tau) cell, each over `seeds`, plus the Max-Pressure benchmark row
/// (gamma = 0, tau = 0) of every flow. Timing not set in `base` defaults to the flow's optimum.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SweepSpec {
    pub flows: Vec<f64>,
    pub gammas: Vec<f64>,
    pub taus: Vec<f64>,
    pub seeds: Vec<u64>,
    pub base: SimConfig,
}

/// One row of the delay table. Medians are means over seeds of per-run medians; a group without
/// vehicles (gamma = 0) falls back to the all-vehicles median.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DelayRow {
    pub flow_veh_h: f64,
    pub gamma: f64,
    pub tau: f64,
    pub pp_median_delay_s_per_km: f64,
    pub npp_median_delay_s_per_km: f64,
    pub all_median_delay_s_per_km: f64,
    pub passages_per_h: f64,
    pub completed_per_h: f64,
}

/// The cells of a sweep in output order: per flow, the (0, 0) benchmark first (unless listed), then
/// gammas x taus in the given order.
pub fn cells(spec: &SweepSpec) -> Vec<(f64, f64, f64)> {
    let mut out = Vec::new();
    for &f in &spec.flows {
        let listed = spec.gammas.contains(&0.0) && spec.taus.contains(&0.0);
        if !listed {
            out.push((f, 0.0, 0.0));
        }
        for &g in &spec.gammas {
            for &t in &spec.taus {
                out.push((f, g, t));
            }
        }
    }
    out
}

/// Run every cell (cells x seeds in parallel with rayon). Each run is deterministic, so the rows do
/// not depend on the number of threads. Cells whose configuration is invalid are skipped.
pub fn run_sweep(spec: &SweepSpec) -> Vec<DelayRow> {
    let cells = cells(spec);
    let jobs: Vec<(usize, u64)> = (0..cells.len())
        .flat_map(|c| spec.seeds.iter().map(move |&s| (c, s)))
        .collect();
    let results: Vec<Option<crate::Metrics>> = jobs
        .par_iter()
        .map(|&(c, seed)| {
            let (f, g, t) = cells[c];
            let mut cfg = spec.base.clone();
            cfg.flow_veh_h = f;
            cfg.gamma = g;
            cfg.tau = t;
            cfg.seed = seed;
            // The pass system's controller: Pressure-Pass when the base asks for it, else the
            // research's Priority Pass.
            cfg.controller = match spec.base.controller {
                ControllerKind::PressurePass => ControllerKind::PressurePass,
                _ => ControllerKind::PriorityPass,
            };
            cfg.record_trips = false;
            crate::simulate(&cfg).ok().map(|r| r.metrics)
        })
        .collect();
    let ns = spec.seeds.len();
    let mut rows = Vec::new();
    for (c, &(f, g, t)) in cells.iter().enumerate() {
        let ms: Vec<crate::Metrics> = results[c * ns..(c + 1) * ns]
            .iter()
            .flatten()
            .copied()
            .collect();
        if ms.is_empty() {
            continue;
        }
        let m = crate::metrics::mean_metrics(&ms);
        let all = m.delay_s_per_km.all.median.unwrap_or(f64::NAN);
        let hours = spec.base.duration_s / 3600.0;
        rows.push(DelayRow {
            flow_veh_h: f,
            gamma: g,
            tau: t,
            pp_median_delay_s_per_km: m.delay_s_per_km.entitled.median.unwrap_or(all),
            npp_median_delay_s_per_km: m.delay_s_per_km.non_entitled.median.unwrap_or(all),
            all_median_delay_s_per_km: all,
            passages_per_h: m.passages_per_h,
            completed_per_h: m.vehicles_completed / hours,
        });
    }
    rows
}

/// Write the delay table as CSV (header + one line per row).
pub fn write_csv<W: std::io::Write>(rows: &[DelayRow], mut w: W) -> std::io::Result<()> {
    writeln!(w, "flow_veh_h,gamma,tau,pp_median_delay_s_per_km,npp_median_delay_s_per_km,all_median_delay_s_per_km,passages_per_h,completed_per_h")?;
    for r in rows {
        writeln!(
            w,
            "{},{},{},{:.6},{:.6},{:.6},{:.6},{:.6}",
            r.flow_veh_h,
            r.gamma,
            r.tau,
            r.pp_median_delay_s_per_km,
            r.npp_median_delay_s_per_km,
            r.all_median_delay_s_per_km,
            r.passages_per_h,
            r.completed_per_h
        )?;
    }
    Ok(())
}
