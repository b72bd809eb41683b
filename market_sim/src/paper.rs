//! `--paper-compat`: the reference's own procedure, reproduced exactly (spec sections 7-10),
//! including its flaws (mis-scaled C_r, wrap-around in-place smoothing, snapshot "users").
//! Everything here is labelled paper-compatible; use [`crate::optimize`] and [`crate::day`]
//! for the consistent model.

use crate::delay::DelayTable;
use crate::error::{MarketError, Result};
use crate::market;
use crate::population::Population;
use serde::Serialize;

/// Sum of all lane lengths of the 3x3 network including internal junction lanes (km); the
/// reference multiplies c_r by passages/h and by this (flaw P2).
pub const PAPER_LANE_KM: f64 = 19.47768;
/// Manhattan's 2,862 signals as copies of the 9-signal grid.
pub const MANHATTAN_ZONES: f64 = 318.0;
/// The reference caps scaled vehicles on the road at this value when counting "users".
pub const PAPER_USERS_CAP: f64 = 45_000.0;
/// Peak flow of the price/revenue hour mapping (Fig. 6).
pub const PAPER_PEAK_FLOW: f64 = 350.0;

/// The reference's in-place 5-point smoother, one pass, on a row-major `rows x cols` matrix
/// (index -1 wraps to the last row/column; sequential updates use already-updated values).
pub fn smooth_paper(m: &mut [f64], rows: usize, cols: usize) {
    let (r, c) = (rows, cols);
    assert_eq!(m.len(), r * c);
    if r < 2 || c < 2 {
        return;
    }
    let at = |x: usize, y: usize| x * c + y;
    let up = |x: usize| if x == 0 { r - 1 } else { x - 1 };
    let left = |y: usize| if y == 0 { c - 1 } else { y - 1 };
    // 1. interior pass (visits row 0 and column 0 too, with wrap)
    for x in 0..r - 1 {
        for y in 0..c - 1 {
            m[at(x, y)] = (m[at(up(x), y)]
                + m[at(x, left(y))]
                + m[at(x, y)]
                + m[at(x + 1, y)]
                + m[at(x, y + 1)])
                / 5.0;
        }
    }
    // 2. row 0
    for y in 0..c - 1 {
        m[at(0, y)] = (m[at(0, left(y))] + m[at(0, y)] + m[at(1, y)] + m[at(0, y + 1)]) / 4.0;
    }
    // 3. column 0
    for x in 0..r - 1 {
        m[at(x, 0)] = (m[at(up(x), 0)] + m[at(x, 0)] + m[at(x + 1, 0)] + m[at(x, 1)]) / 4.0;
    }
    // 4. corner
    m[at(0, 0)] = (m[at(0, 0)] + m[at(1, 0)] + m[at(0, 1)]) / 3.0;
    // 5. last row
    for y in 0..c - 1 {
        m[at(r - 1, y)] =
            (m[at(r - 1, left(y))] + m[at(r - 1, y)] + m[at(r - 2, y)] + m[at(r - 1, y + 1)]) / 4.0;
    }
    // 6. last column
    for x in 0..r - 1 {
        m[at(x, c - 1)] =
            (m[at(up(x), c - 1)] + m[at(x, c - 1)] + m[at(x + 1, c - 1)] + m[at(x, c - 2)]) / 4.0;
    }
    // 7. corner
    m[at(r - 1, c - 1)] = (m[at(r - 1, c - 1)] + m[at(r - 2, c - 1)] + m[at(r - 1, c - 2)]) / 3.0;
}

/// numpy's `argmax` on a flattened array: the first maximum, or the first NaN if any.
pub fn argmax_first(m: &[f64]) -> usize {
    if let Some(i) = m.iter().position(|v| v.is_nan()) {
        return i;
    }
    let mut best = 0;
    for (i, &v) in m.iter().enumerate() {
        if v > m[best] {
            best = i;
        }
    }
    best
}

/// The three raw matrices of one (scenario, flow): rows = tau ascending, columns = gamma ascending.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PaperMatrices {
    pub flow_veh_h: f64,
    pub taus: Vec<f64>,
    pub gammas: Vec<f64>,
    /// Raw clearing price p* [$ per zone-trip].
    pub price_usd: Vec<f64>,
    /// c_r, reference variant 3 [$ per zone-trip].
    pub c_r_usd_per_trip: Vec<f64>,
    /// C_r = c_r x passages/h x 19.47768, the reference's "$/h" (mis-scaled, flaw P2).
    pub c_r_system_paper_usd_per_h: Vec<f64>,
}

/// Compute the raw matrices. The flow must be tabulated (the reference never interpolates).
pub fn paper_matrices(table: &DelayTable, pop: &Population, flow: f64) -> Result<PaperMatrices> {
    pop.check_nonempty()?;
    if !table.has_flow(flow) {
        return Err(MarketError::MissingData(format!(
            "--paper-compat needs a tabulated flow; {flow} is not in {:?}",
            table.flows()
        )));
    }
    let arrays = pop.arrays();
    let mut buf = Vec::with_capacity(pop.len());
    let (taus, gammas) = (table.taus().to_vec(), table.gammas().to_vec());
    let n = taus.len() * gammas.len();
    let (mut p, mut c, mut s) = (
        Vec::with_capacity(n),
        Vec::with_capacity(n),
        Vec::with_capacity(n),
    );
    for &tau in &taus {
        for &gamma in &gammas {
            let cell = table.cell_raw(flow, gamma, tau).expect("on grid");
            let o = market::evaluate_cell(&arrays, &cell, 0.0, &mut buf);
            p.push(o.price_usd);
            c.push(o.c_r_paper_usd_per_trip);
            s.push(o.c_r_paper_usd_per_trip * cell.passages_per_h * PAPER_LANE_KM);
        }
    }
    Ok(PaperMatrices {
        flow_veh_h: flow,
        taus,
        gammas,
        price_usd: p,
        c_r_usd_per_trip: c,
        c_r_system_paper_usd_per_h: s,
    })
}

/// The reference optimum of one (scenario, flow).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PaperOptimum {
    pub scenario: u8,
    pub flow_veh_h: f64,
    pub tau: f64,
    pub gamma: f64,
    /// Twice-smoothed price at the optimum (what the reference reports and sells at) ($).
    pub price_usd: f64,
    /// Twice-smoothed c_r [$ per zone-trip].
    pub c_r_usd_per_trip: f64,
    /// Twice-smoothed C_r, the reference's "$/h" (flaw P2).
    pub c_r_system_paper_usd_per_h: f64,
    /// Raw clearing price at that cell ($).
    pub raw_price_usd: f64,
    pub raw_c_r_usd_per_trip: f64,
    pub raw_c_r_system_paper_usd_per_h: f64,
}

/// Exact reference optimizer: smooth each matrix twice with [`smooth_paper`], take
/// [`argmax_first`] of the smoothed C_r.
pub fn paper_optimize(table: &DelayTable, pop: &Population, flow: f64) -> Result<PaperOptimum> {
    let m = paper_matrices(table, pop, flow)?;
    Ok(paper_optimum_from(&m, pop.scenario.number()))
}

pub fn paper_optimum_from(m: &PaperMatrices, scenario: u8) -> PaperOptimum {
    let (r, c) = (m.taus.len(), m.gammas.len());
    let (mut p, mut cr, mut s) = (
        m.price_usd.clone(),
        m.c_r_usd_per_trip.clone(),
        m.c_r_system_paper_usd_per_h.clone(),
    );
    for _ in 0..2 {
        smooth_paper(&mut p, r, c);
        smooth_paper(&mut cr, r, c);
        smooth_paper(&mut s, r, c);
    }
    let k = argmax_first(&s);
    PaperOptimum {
        scenario,
        flow_veh_h: m.flow_veh_h,
        tau: m.taus[k / c],
        gamma: m.gammas[k % c],
        price_usd: p[k],
        c_r_usd_per_trip: cr[k],
        c_r_system_paper_usd_per_h: s[k],
        raw_price_usd: m.price_usd[k],
        raw_c_r_usd_per_trip: m.c_r_usd_per_trip[k],
        raw_c_r_system_paper_usd_per_h: m.c_r_system_paper_usd_per_h[k],
    }
}

/// Hourly "users" of the reference: n_h = 318 x the sum of the 12 five-minute snapshots of
/// vehicles on the road in hour h (after dropping meanSpeed = -1 records and overwriting record 0
/// with record 1), plus the capped daily "trips" sum. Snapshot sums, not trips (flaw P4).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PaperUsers {
    pub hourly_users: [f64; 24],
    /// Sum over all records of min(318 n_t, 45,000).
    pub users_per_day: f64,
}

/// Compute [`PaperUsers`] from `(time_s, running, mean_speed)` records.
pub fn paper_users(records: &[(f64, f64, f64)]) -> Result<PaperUsers> {
    let mut rec: Vec<(f64, f64)> = records
        .iter()
        .filter(|r| r.2 != -1.0)
        .map(|r| (r.0, r.1))
        .collect();
    if rec.len() < 2 {
        return Err(MarketError::MissingData(
            "vehicles-on-road file needs at least 2 records".into(),
        ));
    }
    rec[0].1 = rec[1].1;
    let mut hourly = [0.0; 24];
    let mut users = 0.0;
    for &(t, n) in &rec {
        let h = (t / 3600.0).floor();
        if (0.0..24.0).contains(&h) {
            hourly[h as usize] += MANHATTAN_ZONES * n;
        }
        users += (MANHATTAN_ZONES * n).min(PAPER_USERS_CAP);
    }
    Ok(PaperUsers {
        hourly_users: hourly,
        users_per_day: users,
    })
}

/// One hour of the reference's Fig. 6 price/revenue day.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PaperHour {
    pub hour: usize,
    /// index x peak / max(index) [veh/h per entrance].
    pub flow_veh_h: f64,
    /// Nearest tabulated flow (ties to the lower) whose optimum is used.
    pub grid_flow_veh_h: f64,
    pub tau: f64,
    pub gamma: f64,
    /// Smoothed optimum price ($) (the reference's "$/h/block").
    pub price_usd: f64,
    /// n_h, snapshot users of the hour.
    pub users: f64,
    /// gamma_h x n_h.
    pub prioritized_users: f64,
    /// price_h x gamma_h x n_h ($).
    pub revenue_usd: f64,
}

/// The headline table of one scenario (paper-compatible).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PaperHeadline {
    /// Unweighted mean over the 24 hours of the smoothed optimum price ($).
    pub mean_price_usd: f64,
    /// Mean over the 24 hours of gamma_h.
    pub gamma: f64,
    /// Mean over the 24 hours of gamma_h x n_h (the reference's "prioritized users per day").
    pub prioritized_users: f64,
    /// Sum over hours of price_h x gamma_h x n_h [$ / day].
    pub revenue_usd_per_day: f64,
    /// Sum of capped scaled snapshots (the reference's "vehicle trips/day").
    pub users: f64,
}

/// Build the Fig. 6 day from per-flow optima (must cover the table's flows).
pub fn paper_day(
    optima: &[PaperOptimum],
    index: &[f64; 24],
    peak_flow: f64,
    users: &PaperUsers,
) -> Result<(Vec<PaperHour>, PaperHeadline)> {
    if optima.is_empty() {
        return Err(MarketError::MissingData("no per-flow optimum".into()));
    }
    let max = index.iter().cloned().fold(f64::MIN, f64::max);
    if max.is_nan() || max <= 0.0 {
        return Err(MarketError::InvalidParameter(
            "demand index must have a positive maximum".into(),
        ));
    }
    let mut hours = Vec::with_capacity(24);
    for (h, &ix) in index.iter().enumerate() {
        // the reference: index / 12 / (max / 12 / peak)
        let flow = ix / 12.0 / (max / 12.0 / peak_flow);
        let mut best = &optima[0];
        for o in optima {
            if (o.flow_veh_h - flow).abs() < (best.flow_veh_h - flow).abs() {
                best = o;
            }
        }
        let n = users.hourly_users[h];
        hours.push(PaperHour {
            hour: h,
            flow_veh_h: flow,
            grid_flow_veh_h: best.flow_veh_h,
            tau: best.tau,
            gamma: best.gamma,
            price_usd: best.price_usd,
            users: n,
            prioritized_users: best.gamma * n,
            revenue_usd: best.price_usd * best.gamma * n,
        });
    }
    let headline = PaperHeadline {
        mean_price_usd: hours.iter().map(|h| h.price_usd).sum::<f64>() / 24.0,
        gamma: hours.iter().map(|h| h.gamma).sum::<f64>() / 24.0,
        prioritized_users: hours.iter().map(|h| h.prioritized_users).sum::<f64>() / 24.0,
        revenue_usd_per_day: hours.iter().map(|h| h.revenue_usd).sum::<f64>(),
        users: users.users_per_day,
    };
    Ok((hours, headline))
}

/// Optima of every tabulated flow, ascending.
pub fn paper_optima(table: &DelayTable, pop: &Population) -> Result<Vec<PaperOptimum>> {
    table
        .flows()
        .into_iter()
        .map(|f| paper_optimize(table, pop, f))
        .collect()
}
