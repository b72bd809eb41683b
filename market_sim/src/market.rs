//! Willingness to pay, clearing price, demand curve, welfare of the three allocations, and the
//! integer-cent settlement of a zone-hour.

use crate::delay::DelayCell;
use crate::error::{MarketError, Result};
use crate::population::{Person, PopArrays};
use serde::Serialize;

/// Seconds per hour.
pub const S_PER_H: f64 = 3600.0;

/// Willingness to pay [$ per zone-trip] of `person` for one pass:
/// `distance_km x (d_npp - d_pp) x VOT / 3600` (delays in s/km, VOT in $/h).
pub fn wtp_usd(person: &Person, d_npp_s_per_km: f64, d_pp_s_per_km: f64) -> f64 {
    person.distance_km() * (d_npp_s_per_km - d_pp_s_per_km) * person.vot_usd_h / S_PER_H
}

/// WTP in the reference's evaluation order: D_PP = dist (d_PP - d_0), D_NPP = dist (d_NPP - d_0),
/// then (D_NPP - D_PP) x VOT / 3600 (bit-exact with the reference; equal to [`wtp_usd`] up to rounding).
#[inline]
pub(crate) fn wtp_ref(dist_km: f64, vot: f64, d_pp: f64, d_npp: f64, d_0: f64) -> f64 {
    let dpp = dist_km * (d_pp - d_0);
    let dnpp = dist_km * (d_npp - d_0);
    (dnpp - dpp) * vot / S_PER_H
}

/// 0-based rank of the clearing price: floor(gamma x n) (truncation of the f64 product).
pub fn clearing_rank(n: usize, gamma: f64) -> usize {
    (gamma * n as f64) as usize
}

fn check_gamma(gamma: f64) -> Result<()> {
    if !(0.0..1.0).contains(&gamma) {
        return Err(MarketError::InvalidParameter(format!(
            "gamma must be in [0, 1), got {gamma}"
        )));
    }
    Ok(())
}

/// Clearing price [$] for a target share `gamma`: the WTP at 0-based rank floor(gamma N) in
/// descending order (the (floor(gamma N)+1)-th highest WTP). Buyers are those with WTP > p*.
/// Errors: gamma outside [0, 1), empty or NaN input.
pub fn clearing_price(wtps: &[f64], gamma: f64) -> Result<f64> {
    check_gamma(gamma)?;
    if wtps.is_empty() {
        return Err(MarketError::EmptyPopulation);
    }
    if wtps.iter().any(|w| w.is_nan()) {
        return Err(MarketError::InvalidParameter(
            "NaN willingness to pay".into(),
        ));
    }
    let mut buf = wtps.to_vec();
    Ok(select_desc(&mut buf, clearing_rank(wtps.len(), gamma)))
}

/// k-th largest (0-based) of `buf`, reordering it. NaN sorts first (as "largest"), so a NaN
/// cell yields a NaN price, like the reference.
#[inline]
pub(crate) fn select_desc(buf: &mut [f64], k: usize) -> f64 {
    let k = k.min(buf.len() - 1);
    let (_, v, _) = buf.select_nth_unstable_by(k, |a, b| b.total_cmp(a));
    *v
}

/// Number of persons with WTP > `price`.
pub fn buyers(wtps: &[f64], price: f64) -> usize {
    wtps.iter().filter(|&&w| w > price).count()
}

/// The reference's price grid for the demand curve: 0, 0.01, ..., 0.99 $.
pub fn default_price_grid() -> Vec<f64> {
    (0..100).map(|i| i as f64 / 100.0).collect()
}

/// Demand curve: for each price [$], the share of persons with WTP > price.
pub fn demand_curve(
    wtps: &[f64],
    prices: &[f64],
) -> Vec<(f64 /*price_usd*/, f64 /*share buying*/)> {
    let mut s: Vec<f64> = wtps.iter().copied().filter(|w| !w.is_nan()).collect();
    s.sort_by(f64::total_cmp);
    let n = wtps.len().max(1) as f64;
    prices
        .iter()
        .map(|&p| {
            let at_or_below = s.partition_point(|&w| w <= p);
            (p, (s.len() - at_or_below) as f64 / n)
        })
        .collect()
}

/// WTPs of every person for a cell.
pub fn wtps_for_cell(pop: &crate::Population, cell: &DelayCell) -> Vec<f64> {
    pop.persons
        .iter()
        .map(|p| {
            wtp_ref(
                p.distance_km(),
                p.vot_usd_h,
                cell.d_pp_s_per_km,
                cell.d_npp_s_per_km,
                cell.d_benchmark_s_per_km,
            )
        })
        .collect()
}

/// Market outcome of one (flow, gamma, tau) cell for a population.
///
/// All c_r values are means over **all** persons of the per-person value v_i [$ per zone-trip,
/// positive = gain], relative to the Max-Pressure benchmark: t_i = -a_i VOT_i / 3600 with a_i the
/// buyer's or non-buyer's delay change [s per trip].
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CellOutcome {
    pub gamma: f64,
    pub tau: f64,
    /// Raw clearing price p* [$ per zone-trip].
    pub price_usd: f64,
    pub n_persons: usize,
    /// Persons with WTP > p* (floor(gamma N) unless ties).
    pub n_buyers: usize,
    /// Variant 1, free allocation to the highest WTP: mean t_i.
    pub c_r_free_usd_per_trip: f64,
    /// Variant 2, market without redistribution: mean (t_i - p* for a buyer, t_i otherwise).
    pub c_r_market_usd_per_trip: f64,
    /// Variant 3 as the reference computes it: transfer R = gamma p* / (1 - gamma) to every
    /// non-buyer (uses gamma N, not the number of buyers; ignores the city share).
    pub c_r_paper_usd_per_trip: f64,
    /// Variant 3, consistent: the revenue p* x buyers, minus the city share, is shared equally by
    /// the non-buyers. Users' net value (the city's share is not counted as users' benefit).
    pub c_r_usd_per_trip: f64,
    /// Rebate per non-buyer [$] in the consistent variant 3.
    pub rebate_usd_per_non_buyer: f64,
    /// City share per person [$ per trip].
    pub city_usd_per_trip: f64,
    /// Smallest buyer surplus against the benchmark, gain_i - p* [$] (+inf without buyers).
    /// `>= 0` means every buyer is individually better off after paying.
    pub min_buyer_surplus_usd: f64,
    pub d_pp_s_per_km: f64,
    pub d_npp_s_per_km: f64,
    pub d_benchmark_s_per_km: f64,
}

struct Acc {
    /// Sum of dist x VOT over buyers and over non-buyers.
    k_buyers: f64,
    k_others: f64,
    n_gt: usize,
    n_ge: usize,
    /// Smallest and largest dist x VOT among buyers.
    k_min_b: f64,
    k_max_b: f64,
}

/// One pass over the persons for a given price: buyers (WTP > price), persons with WTP >= price,
/// and the dist x VOT sums and extremes the welfare needs (t_i = -dist_i (d - d_0) VOT_i / 3600 is
/// linear in dist_i x VOT_i within a group). Division-free and branch-free.
#[inline]
fn accumulate(a: &PopArrays, w: &[f64], price: f64) -> Acc {
    // four independent lanes so that the loop vectorizes (k is finite, so plain compares give
    // min/max without NaN handling)
    const L: usize = 4;
    let mut kb = [0.0f64; L];
    let mut ko = [0.0f64; L];
    let mut gt = [0u64; L];
    let mut ge = [0u64; L];
    let mut kmin = [f64::INFINITY; L];
    let mut kmax = [f64::NEG_INFINITY; L];
    let n = a.k.len().min(w.len());
    let (k, w) = (&a.k[..n], &w[..n]);
    let mut lane = |j: usize, k: f64, wi: f64| {
        let buyer = wi > price;
        kb[j] += if buyer { k } else { 0.0 };
        ko[j] += if buyer { 0.0 } else { k };
        gt[j] += buyer as u64;
        ge[j] += (wi >= price) as u64;
        let lo = if buyer { k } else { f64::INFINITY };
        kmin[j] = if lo < kmin[j] { lo } else { kmin[j] };
        let hi = if buyer { k } else { f64::NEG_INFINITY };
        kmax[j] = if hi > kmax[j] { hi } else { kmax[j] };
    };
    let mut kc = k.chunks_exact(L);
    let mut wc = w.chunks_exact(L);
    for (kk, ww) in (&mut kc).zip(&mut wc) {
        for j in 0..L {
            lane(j, kk[j], ww[j]);
        }
    }
    for (j, (&kk, &ww)) in kc.remainder().iter().zip(wc.remainder()).enumerate() {
        lane(j, kk, ww);
    }
    Acc {
        k_buyers: (kb[0] + kb[1]) + (kb[2] + kb[3]),
        k_others: (ko[0] + ko[1]) + (ko[2] + ko[3]),
        n_gt: gt.iter().sum::<u64>() as usize,
        n_ge: ge.iter().sum::<u64>() as usize,
        k_min_b: kmin.iter().cloned().fold(f64::INFINITY, f64::min),
        k_max_b: kmax.iter().cloned().fold(f64::NEG_INFINITY, f64::max),
    }
}

/// Evaluate one cell. `buf` is scratch space (resized as needed).
///
/// The clearing price is the WTP at descending rank r = floor(gamma N), i.e. the unique value v
/// with #{WTP > v} <= r < #{WTP >= v}. Fast path: the candidate is the WTP of the person at rank r
/// of the precomputed distance x VOT order (WTP is proportional to it within a cell); it is
/// accepted only if it passes that exact test, otherwise an O(N) selection is used. Either way
/// the price is bit-identical to sorting the WTPs.
pub(crate) fn evaluate_cell(
    a: &PopArrays,
    cell: &DelayCell,
    city_share: f64,
    buf: &mut Vec<f64>,
) -> CellOutcome {
    let n = a.dist_km.len();
    let (d_pp, d_npp, d_0) = (
        cell.d_pp_s_per_km,
        cell.d_npp_s_per_km,
        cell.d_benchmark_s_per_km,
    );
    let gamma = cell.gamma;
    buf.clear();
    buf.extend(
        a.dist_km
            .iter()
            .zip(&a.vot)
            .map(|(&d, &v)| wtp_ref(d, v, d_pp, d_npp, d_0)),
    );
    let r = clearing_rank(n, gamma).min(n.saturating_sub(1));
    let delta = d_npp - d_pp;
    let cand = if n == 0 {
        f64::NAN
    } else if delta > 0.0 {
        buf[a.order_desc[r] as usize]
    } else if delta < 0.0 {
        buf[a.order_desc[n - 1 - r] as usize]
    } else {
        f64::NAN
    };
    let mut price = cand;
    let mut acc = accumulate(a, buf, price);
    if n > 0 && !(acc.n_gt <= r && r < acc.n_ge) {
        let mut tmp = buf.clone();
        price = select_desc(&mut tmp, r);
        acc = accumulate(a, buf, price);
    }
    let nb = acc.n_gt;
    // time values [$]: buyers gain -(d_PP - d_0) per km, others -(d_NPP - d_0)
    let g_b = -(d_pp - d_0) / S_PER_H;
    let g_n = -(d_npp - d_0) / S_PER_H;
    let sum_t = g_b * acc.k_buyers + g_n * acc.k_others;
    let min_surplus = if nb == 0 {
        f64::INFINITY
    } else if g_b >= 0.0 {
        g_b * acc.k_min_b - price
    } else {
        g_b * acc.k_max_b - price
    };
    let nf = n as f64;
    let nbf = nb as f64;
    let r_paper = gamma * price / (1.0 - gamma);
    let revenue = nbf * price;
    let non = nf - nbf;
    let rebate = if non > 0.0 {
        (1.0 - city_share) * revenue / non
    } else {
        0.0
    };
    let city = if non > 0.0 {
        city_share * revenue
    } else {
        revenue
    };
    CellOutcome {
        gamma,
        tau: cell.tau,
        price_usd: price,
        n_persons: n,
        n_buyers: nb,
        c_r_free_usd_per_trip: sum_t / nf,
        c_r_market_usd_per_trip: (sum_t - revenue) / nf,
        c_r_paper_usd_per_trip: (sum_t - revenue + non * r_paper) / nf,
        c_r_usd_per_trip: (sum_t - revenue + non * rebate) / nf,
        rebate_usd_per_non_buyer: rebate,
        city_usd_per_trip: city / nf,
        min_buyer_surplus_usd: min_surplus,
        d_pp_s_per_km: d_pp,
        d_npp_s_per_km: d_npp,
        d_benchmark_s_per_km: d_0,
    }
}

/// Evaluate one cell for a population (public wrapper).
pub fn evaluate(pop: &crate::Population, cell: &DelayCell, city_share: f64) -> Result<CellOutcome> {
    pop.check_nonempty()?;
    check_gamma(cell.gamma)?;
    check_share(city_share)?;
    Ok(evaluate_cell(
        &pop.arrays(),
        cell,
        city_share,
        &mut Vec::new(),
    ))
}

pub(crate) fn check_share(s: f64) -> Result<()> {
    if !(0.0..=1.0).contains(&s) {
        return Err(MarketError::InvalidParameter(format!(
            "city share must be in [0, 1], got {s}"
        )));
    }
    Ok(())
}

/// $ -> integer cents, rounded down. A tolerance of 1e-6 cent absorbs binary representation
/// error (0.29 $ is 28.999999999999996 cents in f64 and gives 29). NaN gives 0; values beyond
/// the i64 range saturate.
pub fn usd_to_cents_floor(usd: f64) -> i64 {
    (usd * 100.0 + 1e-6).floor() as i64
}

/// Cents -> $.
pub fn cents_to_usd(cents: i64) -> f64 {
    cents as f64 / 100.0
}

/// Exact integer-cent settlement of the passes sold in a zone-hour (or a group of zones).
///
/// `passes_sold = floor(gamma x trips)`; `revenue = passes x price_cents`; the city keeps
/// `floor(revenue x city_share)` plus the indivisible remainder; every non-entitled trip gets the
/// same rebate `floor((revenue - city target) / non_entitled_trips)` cents. Invariant:
/// `revenue_cents == city_cents + rebate_cents_per_non_entitled_trip x non_entitled_trips`.
/// Without non-entitled trips the city keeps the whole revenue.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Settlement {
    pub trips: u64,
    pub passes_sold: u64,
    pub non_entitled_trips: u64,
    pub price_cents: i64,
    pub revenue_cents: i64,
    pub city_cents: i64,
    pub rebate_cents_per_non_entitled_trip: i64,
    pub rebates_total_cents: i64,
    /// Cents that cannot be split equally among the non-entitled trips; kept by the city and
    /// included in `city_cents`.
    pub rounding_remainder_cents: i64,
}

/// Settle a zone-hour: see [`Settlement`]. `price_usd` is converted with [`usd_to_cents_floor`]
/// (a negative price is settled as 0).
pub fn settle(price_usd: f64, trips: u64, gamma: f64, city_share: f64) -> Result<Settlement> {
    check_gamma(gamma)?;
    check_share(city_share)?;
    let passes = ((gamma * trips as f64) + 1e-9).floor() as u64;
    let passes = passes.min(trips);
    let price_cents = usd_to_cents_floor(price_usd).max(0);
    let revenue = (passes as i128) * (price_cents as i128);
    let city_target = ((revenue as f64 * city_share).floor() as i128).clamp(0, revenue);
    let non = (trips - passes) as i128;
    let rebate_each = if non > 0 {
        (revenue - city_target) / non
    } else {
        0
    };
    let rebates_total = rebate_each * non;
    let city = revenue - rebates_total;
    let remainder = city - city_target;
    Ok(Settlement {
        trips,
        passes_sold: passes,
        non_entitled_trips: trips - passes,
        price_cents,
        revenue_cents: revenue as i64,
        city_cents: city as i64,
        rebate_cents_per_non_entitled_trip: rebate_each as i64,
        rebates_total_cents: rebates_total as i64,
        rounding_remainder_cents: remainder as i64,
    })
}
