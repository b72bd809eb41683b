//! Delay tables: per flow and (gamma, tau), the median delay per km of entitled (PP) and
//! non-entitled (NPP) vehicles, and the Max-Pressure benchmark row (gamma = tau = 0).
//!
//! Format (the one `grid_sim sweep` writes, see `data/delay_table_sample.csv`):
//! `flow_veh_h,gamma,tau,pp_median_delay_s_per_km,npp_median_delay_s_per_km,all_median_delay_s_per_km,passages_per_h,completed_per_h`.
//! Empty cells (or `nan`) mark missing values (gridlocked cells).
//!
//! **Interpolation.** [`DelayTable::cell`] interpolates *linearly in flow* between the two
//! neighbouring tabulated flows (every column, including the benchmark), and returns `None` for a
//! flow outside `[min flow, max flow]`, a (gamma, tau) that is not on the table's grid, or a cell
//! whose delays are missing at either neighbouring flow. It does not interpolate in gamma or tau.
//! At a tabulated flow the stored values are returned unchanged.

use crate::csvutil::Table;
use crate::error::{MarketError, Result};
use serde::Serialize;
use std::io::Read;

const EPS: f64 = 1e-9;

/// The values of one table row.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct DelayValues {
    pub pp_s_per_km: f64,
    pub npp_s_per_km: f64,
    pub all_s_per_km: f64,
    pub passages_per_h: f64,
    pub completed_per_h: f64,
}

impl DelayValues {
    const MISSING: DelayValues = DelayValues {
        pp_s_per_km: f64::NAN,
        npp_s_per_km: f64::NAN,
        all_s_per_km: f64::NAN,
        passages_per_h: f64::NAN,
        completed_per_h: f64::NAN,
    };
    fn lerp(a: &DelayValues, b: &DelayValues, w: f64) -> DelayValues {
        let l = |x: f64, y: f64| (1.0 - w) * x + w * y;
        DelayValues {
            pp_s_per_km: l(a.pp_s_per_km, b.pp_s_per_km),
            npp_s_per_km: l(a.npp_s_per_km, b.npp_s_per_km),
            all_s_per_km: l(a.all_s_per_km, b.all_s_per_km),
            passages_per_h: l(a.passages_per_h, b.passages_per_h),
            completed_per_h: l(a.completed_per_h, b.completed_per_h),
        }
    }
}

/// One looked-up (possibly flow-interpolated) cell with its benchmark.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct DelayCell {
    pub flow_veh_h: f64,
    pub gamma: f64,
    pub tau: f64,
    /// Median delay per km of entitled vehicles, d_PP [s/km].
    pub d_pp_s_per_km: f64,
    /// Median delay per km of non-entitled vehicles, d_NPP [s/km].
    pub d_npp_s_per_km: f64,
    /// Median delay per km of all vehicles [s/km].
    pub d_all_s_per_km: f64,
    /// Max-Pressure benchmark d_0 at this flow (gamma = tau = 0 row) [s/km].
    pub d_benchmark_s_per_km: f64,
    /// Signal passages per hour summed over the 9 signals (used only by `--paper-compat`).
    pub passages_per_h: f64,
    /// Completed vehicles per hour in the simulation.
    pub completed_per_h: f64,
    /// True when the flow lies strictly between two tabulated flows.
    pub interpolated: bool,
}

/// Per-flow block of the table.
#[derive(Debug, Clone, PartialEq)]
struct FlowBlock {
    flow: f64,
    benchmark: DelayValues,
    /// `cells[tau_idx * n_gamma + gamma_idx]`
    cells: Vec<DelayValues>,
}

/// A delay table (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct DelayTable {
    name: String,
    gammas: Vec<f64>,
    taus: Vec<f64>,
    blocks: Vec<FlowBlock>,
}

/// One row as read from a CSV or produced by a sweep.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RawRow {
    pub flow_veh_h: f64,
    pub gamma: f64,
    pub tau: f64,
    pub values: DelayValues,
}

/// Check one row; the error carries the 0-based index of the offending column in the standard
/// column order (flow, gamma, tau, pp, npp, all, passages, completed).
fn validate_row(r: &RawRow) -> std::result::Result<(), (usize, String)> {
    let (flow, gamma, tau) = (r.flow_veh_h, r.gamma, r.tau);
    if !(flow.is_finite() && flow > 0.0) {
        return Err((0, format!("flow must be > 0, got {flow}")));
    }
    if !(0.0..1.0).contains(&gamma) {
        return Err((1, format!("gamma must be in [0, 1), got {gamma}")));
    }
    if !(0.0..=1.0).contains(&tau) {
        return Err((2, format!("tau must be in [0, 1], got {tau}")));
    }
    if gamma == 0.0 && tau != 0.0 {
        return Err((
            2,
            "a gamma = 0 row is the benchmark and must have tau = 0".into(),
        ));
    }
    let v = &r.values;
    if v.passages_per_h < 0.0 {
        return Err((6, "negative count".into()));
    }
    if v.completed_per_h < 0.0 {
        return Err((7, "negative count".into()));
    }
    if gamma == 0.0 && (v.pp_s_per_km.is_nan() || v.npp_s_per_km.is_nan()) {
        return Err((3, "benchmark row (gamma = tau = 0) needs its delay".into()));
    }
    Ok(())
}

fn find(v: &[f64], x: f64) -> Option<usize> {
    v.iter().position(|&a| (a - x).abs() < EPS)
}

fn insert_sorted(v: &mut Vec<f64>, x: f64) {
    if find(v, x).is_none() {
        v.push(x);
        v.sort_by(f64::total_cmp);
    }
}

impl DelayTable {
    /// Parse a delay-table CSV. `name` (usually the file path) is used in error messages, which
    /// give the file, the 1-based line and the 1-based column.
    pub fn from_csv_reader<R: Read>(r: R, name: &str) -> Result<Self> {
        let t = Table::read(r, name)?;
        let cols = [
            "flow_veh_h",
            "gamma",
            "tau",
            "pp_median_delay_s_per_km",
            "npp_median_delay_s_per_km",
            "all_median_delay_s_per_km",
            "passages_per_h",
            "completed_per_h",
        ];
        let mut idx = [0usize; 8];
        for (k, c) in cols.iter().enumerate() {
            idx[k] = t.col(c)?;
        }
        let mut rows = Vec::with_capacity(t.rows.len());
        let mut lines = Vec::with_capacity(t.rows.len());
        for (line, rec) in &t.rows {
            let line = *line;
            let mut v = [0.0f64; 8];
            for k in 0..3 {
                v[k] = t.f64(line, rec, idx[k])?;
            }
            for k in 3..8 {
                v[k] = t.f64_opt(line, rec, idx[k], true)?.unwrap_or(f64::NAN);
            }
            let row = RawRow {
                flow_veh_h: v[0],
                gamma: v[1],
                tau: v[2],
                values: DelayValues {
                    pp_s_per_km: v[3],
                    npp_s_per_km: v[4],
                    all_s_per_km: v[5],
                    passages_per_h: v[6],
                    completed_per_h: v[7],
                },
            };
            validate_row(&row).map_err(|(k, msg)| t.err(line, idx[k], msg))?;
            rows.push(row);
            lines.push(line);
        }
        Self::from_rows(&rows, name).map_err(|(i, msg)| MarketError::Csv {
            file: name.to_string(),
            line: i.map(|i| lines[i]).unwrap_or(0),
            column: 0,
            message: msg,
        })
    }

    /// Parse a delay-table file.
    pub fn from_csv_path(path: &std::path::Path) -> Result<Self> {
        let f = crate::csvutil::open_file(path)?;
        Self::from_csv_reader(std::io::BufReader::new(f), &path.display().to_string())
    }

    /// The reference sample table (flows 100 and 250) embedded in the library.
    pub fn sample() -> Self {
        Self::from_csv_reader(
            crate::data::DELAY_TABLE_SAMPLE_CSV.as_bytes(),
            "delay_table_sample.csv",
        )
        .expect("embedded sample delay table")
    }

    /// Build from rows; errors carry the index of the offending row.
    fn from_rows(
        rows: &[RawRow],
        name: &str,
    ) -> std::result::Result<Self, (Option<usize>, String)> {
        if rows.is_empty() {
            return Err((None, "delay table has no rows".into()));
        }
        let mut flows = Vec::new();
        let mut gammas = Vec::new();
        let mut taus = Vec::new();
        for r in rows {
            insert_sorted(&mut flows, r.flow_veh_h);
            if r.gamma != 0.0 {
                insert_sorted(&mut gammas, r.gamma);
                insert_sorted(&mut taus, r.tau);
            }
        }
        let ng = gammas.len();
        let mut blocks: Vec<FlowBlock> = flows
            .iter()
            .map(|&flow| FlowBlock {
                flow,
                benchmark: DelayValues::MISSING,
                cells: vec![DelayValues::MISSING; ng * taus.len()],
            })
            .collect();
        let mut seen = vec![false; flows.len() * (1 + ng * taus.len())];
        for (i, r) in rows.iter().enumerate() {
            let fi = find(&flows, r.flow_veh_h).expect("flow");
            let slot = if r.gamma == 0.0 {
                0
            } else {
                1 + find(&taus, r.tau).expect("tau") * ng + find(&gammas, r.gamma).expect("gamma")
            };
            let k = fi * (1 + ng * taus.len()) + slot;
            if seen[k] {
                return Err((
                    Some(i),
                    format!(
                        "duplicate row for flow {}, gamma {}, tau {}",
                        r.flow_veh_h, r.gamma, r.tau
                    ),
                ));
            }
            seen[k] = true;
            if slot == 0 {
                blocks[fi].benchmark = r.values;
            } else {
                blocks[fi].cells[slot - 1] = r.values;
            }
        }
        for b in &blocks {
            if b.benchmark.pp_s_per_km.is_nan() {
                return Err((
                    None,
                    format!("flow {} has no benchmark row (gamma = tau = 0)", b.flow),
                ));
            }
        }
        Ok(DelayTable {
            name: name.to_string(),
            gammas,
            taus,
            blocks,
        })
    }

    /// Build from rows in memory (e.g. computed by a simulator). Rows are validated like CSV rows.
    pub fn from_raw_rows(rows: &[RawRow], name: &str) -> Result<Self> {
        for (i, r) in rows.iter().enumerate() {
            validate_row(r)
                .map_err(|(_, msg)| MarketError::MissingData(format!("{name}: row {i}: {msg}")))?;
        }
        Self::from_rows(rows, name).map_err(|(i, msg)| {
            MarketError::MissingData(match i {
                Some(i) => format!("{name}: row {i}: {msg}"),
                None => format!("{name}: {msg}"),
            })
        })
    }

    /// Build from the rows of a `grid_sim` sweep ([`grid_sim::sweep::run_sweep`]). Non-finite
    /// delays are treated as missing cells; the benchmark row (gamma = tau = 0) of every flow is
    /// required.
    pub fn from_grid_rows(rows: &[grid_sim::sweep::DelayRow]) -> Result<Self> {
        let nan_if = |x: f64| if x.is_finite() { x } else { f64::NAN };
        let raw: Vec<RawRow> = rows
            .iter()
            .map(|r| RawRow {
                flow_veh_h: r.flow_veh_h,
                gamma: r.gamma,
                tau: r.tau,
                values: DelayValues {
                    pp_s_per_km: nan_if(r.pp_median_delay_s_per_km),
                    npp_s_per_km: nan_if(r.npp_median_delay_s_per_km),
                    all_s_per_km: nan_if(r.all_median_delay_s_per_km),
                    passages_per_h: nan_if(r.passages_per_h),
                    completed_per_h: nan_if(r.completed_per_h),
                },
            })
            .collect();
        Self::from_raw_rows(&raw, "grid_sim sweep")
    }

    /// Write the table as CSV in the `grid_sim sweep` format (missing values as empty cells).
    pub fn write_csv<W: std::io::Write>(&self, mut w: W) -> std::io::Result<()> {
        writeln!(w, "flow_veh_h,gamma,tau,pp_median_delay_s_per_km,npp_median_delay_s_per_km,all_median_delay_s_per_km,passages_per_h,completed_per_h")?;
        let f = |x: f64| {
            if x.is_nan() {
                String::new()
            } else {
                format!("{x:.6}")
            }
        };
        for r in self.rows() {
            let v = r.values;
            writeln!(
                w,
                "{},{},{},{},{},{},{},{}",
                r.flow_veh_h,
                r.gamma,
                r.tau,
                f(v.pp_s_per_km),
                f(v.npp_s_per_km),
                f(v.all_s_per_km),
                f(v.passages_per_h),
                f(v.completed_per_h)
            )?;
        }
        Ok(())
    }

    /// Name given at construction (file path or label).
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Tabulated flows [veh/h per entrance], ascending.
    pub fn flows(&self) -> Vec<f64> {
        self.blocks.iter().map(|b| b.flow).collect()
    }

    /// Priority Pass gamma values of the grid (benchmark 0 excluded), ascending.
    pub fn gammas(&self) -> &[f64] {
        &self.gammas
    }

    /// tau values of the grid, ascending.
    pub fn taus(&self) -> &[f64] {
        &self.taus
    }

    /// Whether `flow` is one of the tabulated flows.
    pub fn has_flow(&self, flow: f64) -> bool {
        self.blocks.iter().any(|b| (b.flow - flow).abs() < EPS)
    }

    /// Clamp a flow into the tabulated range.
    pub fn clamp_flow(&self, flow: f64) -> f64 {
        let lo = self.blocks.first().map(|b| b.flow).unwrap_or(flow);
        let hi = self.blocks.last().map(|b| b.flow).unwrap_or(flow);
        flow.clamp(lo, hi)
    }

    /// The tabulated flow nearest to `flow`, ties to the lower one (the reference's hour mapping).
    pub fn nearest_flow(&self, flow: f64) -> f64 {
        let mut best = self.blocks[0].flow;
        for b in &self.blocks {
            if (b.flow - flow).abs() < (best - flow).abs() {
                best = b.flow;
            }
        }
        best
    }

    /// Bracketing blocks and weight for `flow`.
    fn bracket(&self, flow: f64) -> Option<(usize, usize, f64)> {
        if !flow.is_finite() {
            return None;
        }
        if let Some(i) = self.blocks.iter().position(|b| (b.flow - flow).abs() < EPS) {
            return Some((i, i, 0.0));
        }
        let j = self.blocks.iter().position(|b| b.flow > flow)?;
        if j == 0 {
            return None;
        }
        let (a, b) = (&self.blocks[j - 1], &self.blocks[j]);
        Some((j - 1, j, (flow - a.flow) / (b.flow - a.flow)))
    }

    /// Cell lookup that keeps missing values as NaN (used by `--paper-compat`, which reproduces
    /// the reference's NaN propagation). `None` off the grid or outside the flow range.
    pub fn cell_raw(&self, flow: f64, gamma: f64, tau: f64) -> Option<DelayCell> {
        let (i, j, w) = self.bracket(flow)?;
        let gi = find(&self.gammas, gamma)?;
        let ti = find(&self.taus, tau)?;
        let k = ti * self.gammas.len() + gi;
        let (v, bench) = if i == j {
            (self.blocks[i].cells[k], self.blocks[i].benchmark)
        } else {
            (
                DelayValues::lerp(&self.blocks[i].cells[k], &self.blocks[j].cells[k], w),
                DelayValues::lerp(&self.blocks[i].benchmark, &self.blocks[j].benchmark, w),
            )
        };
        Some(DelayCell {
            flow_veh_h: flow,
            gamma: self.gammas[gi],
            tau: self.taus[ti],
            d_pp_s_per_km: v.pp_s_per_km,
            d_npp_s_per_km: v.npp_s_per_km,
            d_all_s_per_km: v.all_s_per_km,
            d_benchmark_s_per_km: bench.pp_s_per_km,
            passages_per_h: v.passages_per_h,
            completed_per_h: v.completed_per_h,
            interpolated: i != j,
        })
    }

    /// Look up (flow, gamma, tau), interpolating linearly in flow (module docs). `None` when off
    /// the grid, outside the flow range or when the cell's delays are missing.
    pub fn cell(&self, flow: f64, gamma: f64, tau: f64) -> Option<DelayCell> {
        let c = self.cell_raw(flow, gamma, tau)?;
        if c.d_pp_s_per_km.is_nan() || c.d_npp_s_per_km.is_nan() || c.d_benchmark_s_per_km.is_nan()
        {
            None
        } else {
            Some(c)
        }
    }

    /// Benchmark (gamma = tau = 0) values at `flow`, interpolated in flow.
    pub fn benchmark(&self, flow: f64) -> Option<DelayValues> {
        let (i, j, w) = self.bracket(flow)?;
        Some(if i == j {
            self.blocks[i].benchmark
        } else {
            DelayValues::lerp(&self.blocks[i].benchmark, &self.blocks[j].benchmark, w)
        })
    }

    /// All rows (benchmark first per flow), for writing or inspection.
    pub fn rows(&self) -> Vec<RawRow> {
        let mut out = Vec::new();
        for b in &self.blocks {
            out.push(RawRow {
                flow_veh_h: b.flow,
                gamma: 0.0,
                tau: 0.0,
                values: b.benchmark,
            });
            for (ti, &tau) in self.taus.iter().enumerate() {
                for (gi, &gamma) in self.gammas.iter().enumerate() {
                    out.push(RawRow {
                        flow_veh_h: b.flow,
                        gamma,
                        tau,
                        values: b.cells[ti * self.gammas.len() + gi],
                    });
                }
            }
        }
        out
    }
}
