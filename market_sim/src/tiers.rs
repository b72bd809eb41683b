//! Priority levels for sale: a standard tier (level 1, the zone-hour's share gamma, bid weight 1)
//! and an express tier (level 2, its own share and bid weight), priced together.
//!
//! **Delays.** The express tier's delay saving comes from `grid_sim`: a run with
//! [`grid_sim::Entitlement::Shares`]`([gamma, express_share])` and
//! [`grid_sim::SimConfig::level_weights`]`[1, express_weight]` (the bid
//! `(1 - tau) n_p + tau * sum_l w_l e_{p,l}`) gives the median delay per km of non-entitled,
//! level-1 and level-2 vehicles ([`simulate_tier_rows`], one [`TierRow`] per (flow, gamma, tau)
//! cell, means over seeds of per-run medians; [`TierTable::cell`] interpolates in flow).
//!
//! **Prices.** A driver with value k = dist_km x VOT / 3600 [$ per s/km] saves
//! `s_1 = d_NPP - d_1` with a standard pass and `s_2 = d_NPP - d_2` with an express pass and takes
//! the option with the best surplus: no pass (0), standard (k s_1 - p_1), express (k s_2 - p_2),
//! a tie going to the cheaper option. Both shares clear when, with persons ranked by k descending,
//! n_2 = floor(gamma_2 N) take express and the next n_1 = floor(gamma_1 N) standard
//! ([`price_two_tiers`]):
//!
//! * `p_1 = k_(n_1 + n_2) s_1` (the first person without a pass is indifferent between standard
//!   and none: the one-tier clearing price when gamma_2 = 0);
//! * `p_2 = p_1 + k_(n_2) (s_2 - s_1)` (the first person without express is indifferent between
//!   express and standard).
//!
//! Every person above rank n_2 then strictly prefers express, every person between strictly
//! prefers standard, the rest take no pass (with distinct k; ties at a marginal rank can move the
//! counts by the tied persons: the population's discreteness). When express saves no more than
//! standard (`s_2 <= s_1`) nobody would pay more for it: `p_2 = p_1` and everyone who buys takes
//! standard (ties go to the lower level).

use crate::error::{MarketError, Result};
use crate::market::S_PER_H;
use crate::Population;
use serde::{Deserialize, Serialize};

/// The level numbers and names of the tiers.
pub const STANDARD: u8 = 1;
pub const EXPRESS: u8 = 2;

/// Name of a level (`standard`, `express`).
pub fn level_name(level: u8) -> &'static str {
    match level {
        1 => "standard",
        2 => "express",
        _ => "other",
    }
}

/// One cell of a two-tier delay table [s/km]: medians of the non-entitled, level-1 and level-2
/// vehicles of a grid_sim run with both tiers on the road.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TierRow {
    pub flow_veh_h: f64,
    /// The standard (level-1) share.
    pub gamma: f64,
    pub tau: f64,
    pub express_share: f64,
    pub express_weight: f64,
    pub npp_median_delay_s_per_km: f64,
    pub standard_median_delay_s_per_km: f64,
    pub express_median_delay_s_per_km: f64,
}

/// What a two-tier sweep simulates: every (flow, gamma, tau) of the grid with the express tier's
/// share and weight on top.
#[derive(Debug, Clone, PartialEq)]
pub struct TierSweep {
    pub flows: Vec<f64>,
    pub gammas: Vec<f64>,
    pub taus: Vec<f64>,
    pub seeds: Vec<u64>,
    pub express_share: f64,
    pub express_weight: f64,
    /// grid_sim's base configuration (grid, controller, rules, warm-up, duration).
    pub base: grid_sim::SimConfig,
}

fn check_tier(express_share: f64, express_weight: f64) -> Result<()> {
    if !(express_share.is_finite() && express_share > 0.0 && express_share < 1.0) {
        return Err(MarketError::InvalidParameter(format!(
            "the express share must be in (0, 1), got {express_share}"
        )));
    }
    if !(express_weight.is_finite() && express_weight > 0.0) {
        return Err(MarketError::InvalidParameter(format!(
            "the express weight must be > 0, got {express_weight}"
        )));
    }
    Ok(())
}

/// grid_sim configuration of one two-tier run.
pub fn tier_config(
    base: &grid_sim::SimConfig,
    flow: f64,
    gamma: f64,
    tau: f64,
    express_share: f64,
    express_weight: f64,
    seed: u64,
) -> grid_sim::SimConfig {
    grid_sim::SimConfig {
        flow_veh_h: flow,
        gamma: gamma + express_share,
        tau,
        seed,
        record_trips: false,
        entitlement: grid_sim::Entitlement::Shares(vec![gamma, express_share]),
        level_weights: vec![1.0, express_weight],
        ..base.clone()
    }
}

/// One two-tier cell simulated over `seeds` (means of per-run medians; a level without completed
/// vehicles falls back to the all-vehicles median).
pub fn simulate_tier_cell(
    base: &grid_sim::SimConfig,
    flow: f64,
    gamma: f64,
    tau: f64,
    express_share: f64,
    express_weight: f64,
    seeds: &[u64],
) -> Result<TierRow> {
    check_tier(express_share, express_weight)?;
    if !(gamma >= 0.0 && gamma + express_share < 1.0) {
        return Err(MarketError::InvalidParameter(format!(
            "gamma {gamma} + express share {express_share} must be below 1"
        )));
    }
    let mut ms = Vec::new();
    for &s in seeds {
        let cfg = tier_config(base, flow, gamma, tau, express_share, express_weight, s);
        let r = grid_sim::simulate(&cfg)
            .map_err(|e| MarketError::InvalidParameter(format!("grid_sim: {e}")))?;
        ms.push(r.metrics);
    }
    if ms.is_empty() {
        return Err(MarketError::InvalidParameter("no seed to simulate".into()));
    }
    let m = grid_sim::metrics::mean_metrics(&ms);
    let all = m.delay_s_per_km.all.median.unwrap_or(f64::NAN);
    let lv = |l: usize| m.delay_by_level_s_per_km[l].median.unwrap_or(all);
    Ok(TierRow {
        flow_veh_h: flow,
        gamma,
        tau,
        express_share,
        express_weight,
        npp_median_delay_s_per_km: lv(0),
        standard_median_delay_s_per_km: lv(1),
        express_median_delay_s_per_km: lv(2),
    })
}

/// Every cell of a two-tier sweep (cells in parallel on the rayon pool; each run is
/// deterministic, so the rows do not depend on the thread count). Cells whose total share
/// reaches 1 are skipped.
pub fn simulate_tier_rows(sweep: &TierSweep) -> Result<Vec<TierRow>> {
    use rayon::prelude::*;
    check_tier(sweep.express_share, sweep.express_weight)?;
    let mut cells = Vec::new();
    for &f in &sweep.flows {
        for &g in &sweep.gammas {
            if g + sweep.express_share >= 1.0 {
                continue;
            }
            for &t in &sweep.taus {
                cells.push((f, g, t));
            }
        }
    }
    cells
        .par_iter()
        .map(|&(f, g, t)| {
            simulate_tier_cell(
                &sweep.base,
                f,
                g,
                t,
                sweep.express_share,
                sweep.express_weight,
                &sweep.seeds,
            )
        })
        .collect()
}

/// A two-tier delay table: rows over (flow, gamma, tau), linear in flow between tabulated flows.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TierTable {
    pub rows: Vec<TierRow>,
}

/// The delays of one zone-hour with both tiers [s/km].
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TierCell {
    pub d_npp_s_per_km: f64,
    pub d_standard_s_per_km: f64,
    pub d_express_s_per_km: f64,
}

impl TierCell {
    /// Saving of a standard pass against none [s/km].
    pub fn standard_saving(&self) -> f64 {
        self.d_npp_s_per_km - self.d_standard_s_per_km
    }
    /// Saving of an express pass against none [s/km].
    pub fn express_saving(&self) -> f64 {
        self.d_npp_s_per_km - self.d_express_s_per_km
    }
}

fn nearest(vals: impl Iterator<Item = f64>, x: f64) -> Option<f64> {
    vals.min_by(|a, b| (a - x).abs().total_cmp(&(b - x).abs()))
}

impl TierTable {
    /// The delays at `flow` (clamped to the tabulated range, linear in between) for the tabulated
    /// gamma and tau nearest to the given ones. `None` for an empty table.
    pub fn cell(&self, flow: f64, gamma: f64, tau: f64) -> Option<TierCell> {
        let g = nearest(self.rows.iter().map(|r| r.gamma), gamma)?;
        let t = nearest(self.rows.iter().map(|r| r.tau), tau)?;
        let mut rs: Vec<&TierRow> = self
            .rows
            .iter()
            .filter(|r| r.gamma == g && r.tau == t)
            .collect();
        rs.sort_by(|a, b| a.flow_veh_h.total_cmp(&b.flow_veh_h));
        let first = rs.first()?;
        let last = rs.last()?;
        let of = |r: &TierRow| TierCell {
            d_npp_s_per_km: r.npp_median_delay_s_per_km,
            d_standard_s_per_km: r.standard_median_delay_s_per_km,
            d_express_s_per_km: r.express_median_delay_s_per_km,
        };
        if flow <= first.flow_veh_h {
            return Some(of(first));
        }
        if flow >= last.flow_veh_h {
            return Some(of(last));
        }
        let i = rs.partition_point(|r| r.flow_veh_h <= flow);
        let (a, b) = (rs[i - 1], rs[i]);
        let w = (flow - a.flow_veh_h) / (b.flow_veh_h - a.flow_veh_h);
        let lerp = |x: f64, y: f64| x + w * (y - x);
        Some(TierCell {
            d_npp_s_per_km: lerp(a.npp_median_delay_s_per_km, b.npp_median_delay_s_per_km),
            d_standard_s_per_km: lerp(
                a.standard_median_delay_s_per_km,
                b.standard_median_delay_s_per_km,
            ),
            d_express_s_per_km: lerp(
                a.express_median_delay_s_per_km,
                b.express_median_delay_s_per_km,
            ),
        })
    }
}

/// Joint prices of the two tiers and who buys what.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TwoTierPrices {
    pub standard_price_usd: f64,
    pub express_price_usd: f64,
    /// Target counts floor(gamma_1 N) and floor(gamma_2 N).
    pub standard_target: usize,
    pub express_target: usize,
    /// Persons whose best-surplus option is standard / express at these prices.
    pub standard_buyers: usize,
    pub express_buyers: usize,
    pub n_persons: usize,
    pub standard_saving_s_per_km: f64,
    pub express_saving_s_per_km: f64,
}

/// Each person's value of one s/km saved on their trip [$]: dist_km x VOT / 3600.
pub fn values_per_s_per_km(pop: &Population) -> Vec<f64> {
    pop.persons
        .iter()
        .map(|p| p.distance_km() * p.vot_usd_h / S_PER_H)
        .collect()
}

/// The best-surplus option of a person with value `k` (0 none, 1 standard, 2 express); a tie goes
/// to the lower option (surpluses within 1e-12 of the express price count as tied: the marginal
/// person's two surpluses are equal up to rounding), a pass is bought only with a positive surplus.
pub fn best_option(k: f64, s1: f64, s2: f64, p1: f64, p2: f64) -> u8 {
    let u1 = k * s1 - p1;
    let u2 = k * s2 - p2;
    if u2 > u1 + 1e-12 * p2.abs() && u2 > 0.0 {
        EXPRESS
    } else if u1 > 0.0 {
        STANDARD
    } else {
        0
    }
}

/// Joint clearing prices of the standard share `gamma_1` and the express share `gamma_2` for
/// persons of values `k` (see the module docs), with the counts of each best-surplus choice.
/// Errors: empty or non-finite values, shares outside [0, 1) or adding up to 1 or more, a
/// standard saving that is not positive.
pub fn price_two_tiers(
    k: &[f64],
    cell: &TierCell,
    gamma_1: f64,
    gamma_2: f64,
) -> Result<TwoTierPrices> {
    if k.is_empty() {
        return Err(MarketError::EmptyPopulation);
    }
    if k.iter().any(|v| !v.is_finite()) {
        return Err(MarketError::InvalidParameter(
            "non-finite value of time".into(),
        ));
    }
    let unit = |g: f64| g.is_finite() && (0.0..1.0).contains(&g);
    if !(unit(gamma_1) && unit(gamma_2) && gamma_1 + gamma_2 < 1.0) {
        return Err(MarketError::InvalidParameter(format!(
            "the shares must be in [0, 1) and add up to less than 1, got {gamma_1} and {gamma_2}"
        )));
    }
    let (s1, s2) = (cell.standard_saving(), cell.express_saving());
    if !(s1.is_finite() && s2.is_finite() && s1 > 0.0) {
        return Err(MarketError::InvalidParameter(format!(
            "a standard pass must save delay (saving {s1} s/km, express {s2} s/km)"
        )));
    }
    let n = k.len();
    let n2 = crate::market::clearing_rank(n, gamma_2);
    let n1 = crate::market::clearing_rank(n, gamma_1);
    let mut sorted = k.to_vec();
    sorted.sort_by(|a, b| b.total_cmp(a));
    let at = |r: usize| sorted[r.min(n - 1)];
    let p1 = at(n1 + n2) * s1;
    let p2 = if s2 > s1 { p1 + at(n2) * (s2 - s1) } else { p1 };
    let (mut b1, mut b2) = (0, 0);
    for &v in k {
        match best_option(v, s1, s2, p1, p2) {
            STANDARD => b1 += 1,
            EXPRESS => b2 += 1,
            _ => {}
        }
    }
    Ok(TwoTierPrices {
        standard_price_usd: p1,
        express_price_usd: p2,
        standard_target: n1,
        express_target: n2,
        standard_buyers: b1,
        express_buyers: b2,
        n_persons: n,
        standard_saving_s_per_km: s1,
        express_saving_s_per_km: s2,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Population, Scenario, Wages};

    fn cell(npp: f64, d1: f64, d2: f64) -> TierCell {
        TierCell {
            d_npp_s_per_km: npp,
            d_standard_s_per_km: d1,
            d_express_s_per_km: d2,
        }
    }

    /// A two-tier pricing run whose shares clear: for a drawn population and given savings, the
    /// joint prices sell the standard and the express share to exactly their targets, every
    /// person's count is its own best-surplus option, and express costs more than standard.
    #[test]
    fn two_tier_prices_clear_both_shares() {
        let pop = Population::sample_wages(10_000, 42, Scenario::S1, Wages::Nyc);
        let k = values_per_s_per_km(&pop);
        for (g1, g2) in [(0.2, 0.05), (0.1, 0.1), (0.3, 0.02), (0.05, 0.0)] {
            let c = cell(40.0, 22.0, 9.0);
            let t = price_two_tiers(&k, &c, g1, g2).unwrap();
            let n = k.len() as f64;
            assert_eq!(t.standard_target, (g1 * n) as usize);
            assert_eq!(t.express_target, (g2 * n) as usize);
            // Within the population's discreteness: ties at a marginal rank only.
            let tie = |r: usize| {
                let mut s = k.clone();
                s.sort_by(|a, b| b.total_cmp(a));
                s.iter().filter(|&&v| v == s[r]).count()
            };
            let slack = tie(t.standard_target + t.express_target).max(tie(t.express_target));
            assert!(
                t.express_buyers.abs_diff(t.express_target) < slack.max(1),
                "{t:?}"
            );
            assert!(
                t.standard_buyers.abs_diff(t.standard_target) < slack.max(1),
                "{t:?}"
            );
            assert!(t.express_price_usd >= t.standard_price_usd);
            // Each simulated driver takes the option with the best surplus.
            let (s1, s2) = (c.standard_saving(), c.express_saving());
            for &v in &k {
                let surplus = [
                    0.0,
                    v * s1 - t.standard_price_usd,
                    v * s2 - t.express_price_usd,
                ];
                let chosen = best_option(v, s1, s2, t.standard_price_usd, t.express_price_usd);
                let best = surplus.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                assert!(surplus[chosen as usize] >= best - 1e-12 * t.express_price_usd);
            }
        }
    }

    /// Without an express share the standard price is the one-tier clearing price.
    #[test]
    fn no_express_share_is_the_one_tier_price() {
        let pop = Population::sample_wages(2_000, 7, Scenario::S2, Wages::Nyc);
        let k = values_per_s_per_km(&pop);
        let c = cell(35.0, 20.0, 10.0);
        let t = price_two_tiers(&k, &c, 0.2, 0.0).unwrap();
        let wtps: Vec<f64> = k.iter().map(|v| v * c.standard_saving()).collect();
        let p = crate::clearing_price(&wtps, 0.2).unwrap();
        assert_eq!(t.standard_price_usd, p);
        assert_eq!(t.express_buyers, 0);
    }

    /// A hand-made population: values 10, 9, ..., 1; 2 express and 3 standard.
    #[test]
    fn small_population_by_hand() {
        let k: Vec<f64> = (1..=10).rev().map(|v| v as f64).collect();
        let c = cell(3.0, 2.0, 0.0); // s1 = 1, s2 = 3
        let t = price_two_tiers(&k, &c, 0.3, 0.2).unwrap();
        // p1 = k_(5) s1 = 5; p2 = 5 + k_(2) (3 - 1) = 5 + 16 = 21
        assert_eq!(t.standard_price_usd, 5.0);
        assert_eq!(t.express_price_usd, 21.0);
        assert_eq!((t.express_buyers, t.standard_buyers), (2, 3));
    }

    #[test]
    fn express_no_better_sells_no_express() {
        let k: Vec<f64> = (1..=10).map(|v| v as f64).collect();
        let t = price_two_tiers(&k, &cell(3.0, 2.0, 2.5), 0.3, 0.2).unwrap();
        assert_eq!(t.express_price_usd, t.standard_price_usd);
        assert_eq!(t.express_buyers, 0);
        assert!(price_two_tiers(&k, &cell(3.0, 3.0, 1.0), 0.3, 0.2).is_err());
        assert!(price_two_tiers(&k, &cell(3.0, 2.0, 1.0), 0.6, 0.5).is_err());
    }

    #[test]
    fn tier_table_interpolates_in_flow() {
        let row = |f: f64, d: f64| TierRow {
            flow_veh_h: f,
            gamma: 0.2,
            tau: 0.8,
            express_share: 0.05,
            express_weight: 2.0,
            npp_median_delay_s_per_km: d,
            standard_median_delay_s_per_km: d / 2.0,
            express_median_delay_s_per_km: d / 4.0,
        };
        let t = TierTable {
            rows: vec![row(100.0, 20.0), row(200.0, 40.0)],
        };
        let c = t.cell(150.0, 0.21, 0.79).unwrap();
        assert_eq!(c.d_npp_s_per_km, 30.0);
        assert_eq!(c.d_express_s_per_km, 7.5);
        assert_eq!(t.cell(50.0, 0.2, 0.8).unwrap().d_npp_s_per_km, 20.0);
    }

    /// The express tier's delays come from grid_sim: with weight 3 the level-2 vehicles are
    /// delayed less than the level-1 vehicles, who are delayed less than the others.
    #[test]
    fn simulated_express_vehicles_gain_more() {
        let base = grid_sim::SimConfig {
            controller: grid_sim::ControllerKind::PressurePass,
            ..grid_sim::SimConfig::default()
        };
        let r = simulate_tier_cell(&base, 250.0, 0.2, 0.8, 0.1, 3.0, &[1, 2]).unwrap();
        assert!(
            r.express_median_delay_s_per_km < r.standard_median_delay_s_per_km,
            "{r:?}"
        );
        assert!(
            r.standard_median_delay_s_per_km < r.npp_median_delay_s_per_km,
            "{r:?}"
        );
    }
}
