//! Consistent optimizer: per zone-hour, the (gamma, tau) that maximizes the users' benefit
//! `c_r x trips per hour` [$ / h], with gamma = 0 (sell nothing) always available and optional
//! constraints.

use crate::delay::{DelayCell, DelayTable};
use crate::error::{MarketError, Result};
use crate::market::{self, check_share, settle, CellOutcome, Settlement};
use crate::{Population, Scenario};
use serde::Serialize;

/// What the city decides for a zone-hour.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Policy {
    pub scenario: Scenario,
    /// Fixed tau (`None`: optimize over the table's taus).
    pub tau: Option<f64>,
    /// Fixed gamma (`None`: optimize over 0 and the table's gammas; `Some(0.0)`: sell nothing).
    pub target_gamma: Option<f64>,
    /// Share of the revenue the city keeps, in [0, 1]; the rest goes to the non-entitled trips.
    pub city_share: f64,
    /// Constraint: (d_NPP - d_0) / d_0 x 100 <= this cap [%].
    pub max_non_entitled_delay_increase_pct: Option<f64>,
    /// Constraint: every buyer's time gain against the benchmark is at least the price.
    pub buyers_better_off: bool,
    /// Passes of a non-wrapping, not-in-place 5-point mean over the benefit grid used only to
    /// *choose* (gamma, tau) (0 = choose on raw values). Reported values are always raw.
    pub smoothing_passes: u32,
}

impl Default for Policy {
    fn default() -> Self {
        Policy {
            scenario: Scenario::S1,
            tau: None,
            target_gamma: None,
            city_share: 0.0,
            max_non_entitled_delay_increase_pct: None,
            buyers_better_off: false,
            smoothing_passes: 0,
        }
    }
}

impl Policy {
    pub fn for_scenario(scenario: Scenario) -> Self {
        Policy {
            scenario,
            ..Policy::default()
        }
    }

    fn validate(&self) -> Result<()> {
        check_share(self.city_share)?;
        if let Some(g) = self.target_gamma {
            if !(0.0..1.0).contains(&g) {
                return Err(MarketError::InvalidParameter(format!(
                    "gamma must be in [0, 1), got {g}"
                )));
            }
        }
        if let Some(t) = self.tau {
            if !(0.0..=1.0).contains(&t) {
                return Err(MarketError::InvalidParameter(format!(
                    "tau must be in [0, 1], got {t}"
                )));
            }
        }
        if let Some(c) = self.max_non_entitled_delay_increase_pct {
            if c.is_nan() || c < 0.0 {
                return Err(MarketError::InvalidParameter(format!(
                    "delay-increase cap must be >= 0 %, got {c}"
                )));
            }
        }
        Ok(())
    }
}

/// The decision for one zone-hour (units in the names; $ per zone-trip for prices).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Decision {
    pub scenario: u8,
    pub flow_veh_h: f64,
    pub trips_per_h: f64,
    /// Entitled share sold (0 = no Priority Pass this hour).
    pub gamma: f64,
    /// Bid weight (0 when gamma = 0).
    pub tau: f64,
    /// Raw clearing price p* [$ per zone-trip] (0 when nothing is sold).
    pub price_usd: f64,
    /// Users' mean net value, consistent variant 3 [$ per trip].
    pub c_r_usd_per_trip: f64,
    /// Variant 1 (free allocation to the highest WTP) [$ per trip].
    pub c_r_free_usd_per_trip: f64,
    /// Variant 2 (market, no redistribution) [$ per trip].
    pub c_r_market_usd_per_trip: f64,
    /// Users' benefit c_r x trips per hour [$ / h].
    pub benefit_usd_per_h: f64,
    /// Exact rebate per non-entitled trip from the cent settlement [$].
    pub rebate_usd_per_non_buyer: f64,
    /// Revenue of the zone-hour from the cent settlement [$ / h].
    pub revenue_usd_per_h: f64,
    /// City's kept share from the cent settlement [$ / h].
    pub city_usd_per_h: f64,
    pub d_pp_s_per_km: f64,
    pub d_npp_s_per_km: f64,
    pub d_benchmark_s_per_km: f64,
    /// (d_NPP - d_0) / d_0 x 100 [%].
    pub non_entitled_delay_increase_pct: f64,
    /// Smallest buyer surplus against the benchmark [$] (null without buyers).
    pub min_buyer_surplus_usd: Option<f64>,
    /// Whether the decision satisfies the policy's constraints.
    pub feasible: bool,
    /// Whether the flow was interpolated between tabulated flows.
    pub interpolated: bool,
    /// Integer-cent accounting of the zone-hour.
    pub settlement: Settlement,
}

/// One cell of the benefit heat map.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GridCell {
    pub gamma: f64,
    pub tau: f64,
    pub price_usd: f64,
    pub c_r_usd_per_trip: f64,
    pub benefit_usd_per_h: f64,
    /// False when the cell is missing from the table or violates a constraint.
    pub feasible: bool,
}

fn increase_pct(c: &DelayCell) -> f64 {
    let d0 = c.d_benchmark_s_per_km;
    if d0 > 0.0 {
        (c.d_npp_s_per_km - d0) / d0 * 100.0
    } else if c.d_npp_s_per_km > d0 {
        f64::INFINITY
    } else {
        0.0
    }
}

fn feasible(policy: &Policy, c: &DelayCell, o: &CellOutcome) -> bool {
    if o.price_usd.is_nan() || o.c_r_usd_per_trip.is_nan() {
        return false;
    }
    if let Some(cap) = policy.max_non_entitled_delay_increase_pct {
        if increase_pct(c) > cap {
            return false;
        }
    }
    if policy.buyers_better_off && o.min_buyer_surplus_usd < 0.0 {
        return false;
    }
    true
}

fn check_inputs(
    table: &DelayTable,
    pop: &Population,
    flow: f64,
    trips_per_h: f64,
    policy: &Policy,
) -> Result<()> {
    policy.validate()?;
    pop.check_nonempty()?;
    if pop.scenario != policy.scenario {
        return Err(MarketError::InvalidParameter(format!(
            "population is for scenario {} but the policy asks for scenario {}",
            pop.scenario.number(),
            policy.scenario.number()
        )));
    }
    if !(flow.is_finite() && flow > 0.0) {
        return Err(MarketError::InvalidParameter(format!(
            "flow must be > 0 veh/h, got {flow}"
        )));
    }
    if !(trips_per_h.is_finite() && trips_per_h >= 0.0) {
        return Err(MarketError::InvalidParameter(format!(
            "trips per hour must be >= 0, got {trips_per_h}"
        )));
    }
    if table.benchmark(flow).is_none() {
        let f = table.flows();
        return Err(MarketError::MissingData(format!(
            "flow {flow} veh/h is outside the table's flows {:.0}..{:.0}",
            f.first().unwrap_or(&f64::NAN),
            f.last().unwrap_or(&f64::NAN)
        )));
    }
    Ok(())
}

/// Evaluated grid: (cell, outcome, feasible) per (tau, gamma), tau-major.
pub(crate) struct Evaluated {
    pub taus: Vec<f64>,
    pub gammas: Vec<f64>,
    pub cells: Vec<Option<(DelayCell, CellOutcome, bool)>>,
}

pub(crate) fn evaluate_grid(
    table: &DelayTable,
    pop: &Population,
    flow: f64,
    policy: &Policy,
    taus: Vec<f64>,
    gammas: Vec<f64>,
) -> Evaluated {
    let arrays = pop.arrays();
    let mut buf = Vec::with_capacity(pop.len());
    let mut cells = Vec::with_capacity(taus.len() * gammas.len());
    for &tau in &taus {
        for &gamma in &gammas {
            cells.push(table.cell(flow, gamma, tau).map(|c| {
                let o = market::evaluate_cell(&arrays, &c, policy.city_share, &mut buf);
                let f = feasible(policy, &c, &o);
                (c, o, f)
            }));
        }
    }
    Evaluated {
        taus,
        gammas,
        cells,
    }
}

/// Non-wrapping, not-in-place 5-point mean (cell and its existing 4-neighbours; missing and
/// infeasible cells are left out).
pub fn smooth_no_wrap(m: &[Option<f64>], rows: usize, cols: usize) -> Vec<Option<f64>> {
    let mut out = vec![None; m.len()];
    for x in 0..rows {
        for y in 0..cols {
            if m[x * cols + y].is_none() {
                continue;
            }
            let mut s = 0.0;
            let mut k = 0.0;
            let nb = [(0i64, 0i64), (-1, 0), (1, 0), (0, -1), (0, 1)];
            for (dx, dy) in nb {
                let (xx, yy) = (x as i64 + dx, y as i64 + dy);
                if xx < 0 || yy < 0 || xx >= rows as i64 || yy >= cols as i64 {
                    continue;
                }
                if let Some(v) = m[xx as usize * cols + yy as usize] {
                    s += v;
                    k += 1.0;
                }
            }
            out[x * cols + y] = Some(s / k);
        }
    }
    out
}

fn no_sale(table: &DelayTable, flow: f64, trips_per_h: f64, policy: &Policy) -> Result<Decision> {
    let b = table
        .benchmark(flow)
        .ok_or_else(|| MarketError::MissingData(format!("no benchmark at flow {flow}")))?;
    let s = settle(0.0, trips_u64(trips_per_h), 0.0, policy.city_share)?;
    Ok(Decision {
        scenario: policy.scenario.number(),
        flow_veh_h: flow,
        trips_per_h,
        gamma: 0.0,
        tau: 0.0,
        price_usd: 0.0,
        c_r_usd_per_trip: 0.0,
        c_r_free_usd_per_trip: 0.0,
        c_r_market_usd_per_trip: 0.0,
        benefit_usd_per_h: 0.0,
        rebate_usd_per_non_buyer: 0.0,
        revenue_usd_per_h: 0.0,
        city_usd_per_h: 0.0,
        d_pp_s_per_km: b.pp_s_per_km,
        d_npp_s_per_km: b.pp_s_per_km,
        d_benchmark_s_per_km: b.pp_s_per_km,
        non_entitled_delay_increase_pct: 0.0,
        min_buyer_surplus_usd: None,
        feasible: true,
        interpolated: !table.has_flow(flow),
        settlement: s,
    })
}

/// Integer trip count of an hour (rounded to the nearest trip).
pub fn trips_u64(trips_per_h: f64) -> u64 {
    trips_per_h.round().max(0.0) as u64
}

fn make_decision(
    c: &DelayCell,
    o: &CellOutcome,
    f: bool,
    trips_per_h: f64,
    policy: &Policy,
) -> Result<Decision> {
    let s = settle(
        o.price_usd,
        trips_u64(trips_per_h),
        o.gamma,
        policy.city_share,
    )?;
    Ok(Decision {
        scenario: policy.scenario.number(),
        flow_veh_h: c.flow_veh_h,
        trips_per_h,
        gamma: o.gamma,
        tau: o.tau,
        price_usd: o.price_usd,
        c_r_usd_per_trip: o.c_r_usd_per_trip,
        c_r_free_usd_per_trip: o.c_r_free_usd_per_trip,
        c_r_market_usd_per_trip: o.c_r_market_usd_per_trip,
        benefit_usd_per_h: o.c_r_usd_per_trip * trips_per_h,
        rebate_usd_per_non_buyer: market::cents_to_usd(s.rebate_cents_per_non_entitled_trip),
        revenue_usd_per_h: market::cents_to_usd(s.revenue_cents),
        city_usd_per_h: market::cents_to_usd(s.city_cents),
        d_pp_s_per_km: c.d_pp_s_per_km,
        d_npp_s_per_km: c.d_npp_s_per_km,
        d_benchmark_s_per_km: c.d_benchmark_s_per_km,
        non_entitled_delay_increase_pct: increase_pct(c),
        min_buyer_surplus_usd: if o.n_buyers > 0 {
            Some(o.min_buyer_surplus_usd)
        } else {
            None
        },
        feasible: f,
        interpolated: c.interpolated,
        settlement: s,
    })
}

/// Decide one zone-hour. With both `tau` and `target_gamma` fixed, that cell is returned (with
/// `feasible` saying whether it meets the constraints). Otherwise the free parameters are
/// optimized over the table grid: the feasible cell with the largest `benefit_usd_per_h`
/// (first maximum in tau-major order, optionally chosen on a smoothed grid), and gamma = 0 when
/// no feasible cell has a strictly positive benefit (unless gamma is fixed).
///
/// `flow_veh_h` is per entrance; `trips_per_h` is the number of trips through the zone(s) in the
/// hour (12 x flow for one 3x3 zone).
pub fn decide(
    table: &DelayTable,
    pop: &Population,
    flow_veh_h: f64,
    trips_per_h: f64,
    policy: &Policy,
) -> Result<Decision> {
    check_inputs(table, pop, flow_veh_h, trips_per_h, policy)?;
    if policy.target_gamma == Some(0.0) {
        return no_sale(table, flow_veh_h, trips_per_h, policy);
    }
    let taus = match policy.tau {
        Some(t) => vec![t],
        None => table.taus().to_vec(),
    };
    let gammas = match policy.target_gamma {
        Some(g) => vec![g],
        None => table.gammas().to_vec(),
    };
    let ev = evaluate_grid(table, pop, flow_veh_h, policy, taus, gammas);
    if let (Some(tau), Some(gamma)) = (policy.tau, policy.target_gamma) {
        return match &ev.cells[0] {
            Some((c, o, f)) => make_decision(c, o, *f, trips_per_h, policy),
            None => Err(MarketError::MissingData(format!(
                "no delay data for flow {flow_veh_h}, gamma {gamma}, tau {tau} (gamma and tau must be on the table grid)"
            ))),
        };
    }
    let score: Vec<Option<f64>> = ev
        .cells
        .iter()
        .map(|e| match e {
            Some((_, o, true)) => Some(o.c_r_usd_per_trip * trips_per_h),
            _ => None,
        })
        .collect();
    let score = if policy.smoothing_passes > 0 {
        let mut s = score;
        for _ in 0..policy.smoothing_passes {
            s = smooth_no_wrap(&s, ev.taus.len(), ev.gammas.len());
        }
        s
    } else {
        score
    };
    let mut best: Option<(usize, f64)> = None;
    for (i, s) in score.iter().enumerate() {
        if let Some(v) = s {
            if best.is_none_or(|(_, b)| *v > b) {
                best = Some((i, *v));
            }
        }
    }
    match best {
        Some((i, v)) if v > 0.0 || policy.target_gamma.is_some() => {
            let (c, o, f) = ev.cells[i].as_ref().expect("scored cell");
            make_decision(c, o, *f, trips_per_h, policy)
        }
        _ if policy.target_gamma.is_none() => no_sale(table, flow_veh_h, trips_per_h, policy),
        _ => Err(MarketError::MissingData(format!(
            "no feasible cell at flow {flow_veh_h} for gamma {}",
            policy.target_gamma.unwrap()
        ))),
    }
}

/// The whole (tau, gamma) benefit grid of a zone-hour (tau-major), for the admin heat map.
/// `policy.tau` / `policy.target_gamma` are ignored here.
pub fn benefit_grid(
    table: &DelayTable,
    pop: &Population,
    flow_veh_h: f64,
    trips_per_h: f64,
    policy: &Policy,
) -> Result<Vec<GridCell>> {
    let p = Policy {
        tau: None,
        target_gamma: None,
        ..policy.clone()
    };
    check_inputs(table, pop, flow_veh_h, trips_per_h, &p)?;
    let ev = evaluate_grid(
        table,
        pop,
        flow_veh_h,
        &p,
        table.taus().to_vec(),
        table.gammas().to_vec(),
    );
    let mut out = Vec::with_capacity(ev.cells.len());
    for (k, e) in ev.cells.iter().enumerate() {
        let tau = ev.taus[k / ev.gammas.len()];
        let gamma = ev.gammas[k % ev.gammas.len()];
        out.push(match e {
            Some((_, o, f)) => GridCell {
                gamma,
                tau,
                price_usd: o.price_usd,
                c_r_usd_per_trip: o.c_r_usd_per_trip,
                benefit_usd_per_h: o.c_r_usd_per_trip * trips_per_h,
                feasible: *f,
            },
            None => GridCell {
                gamma,
                tau,
                price_usd: f64::NAN,
                c_r_usd_per_trip: f64::NAN,
                benefit_usd_per_h: f64::NAN,
                feasible: false,
            },
        });
    }
    Ok(out)
}
