//! # market_sim — the Priority Pass market model
//!
//! A pure, deterministic (for a seed) library that turns a delay table (from `grid_sim` or a CSV)
//! and a synthetic driver population into pass prices, entitled shares, rebates and welfare, plus
//! a thin CLI (`market_sim`). The model follows `shared/reference/market-model.md`.
//!
//! ## Model
//!
//! 1. **Population** ([`Population`]): N persons drawn (default 10,000) with an hourly wage from
//!    the wage law [`Wages`] (default [`Wages::Nyc`]: New York metro wages of jobs, BLS OEWS
//!    May 2025, see [Wages](#wages-nyc-by-default) below; [`Wages::Reference`]: the research's 42
//!    income bins of `salary_distribution.csv`, representative value, optional uniform spread in
//!    the bin), kept only if the wage is > 15 $/h (about 99 % of NYC draws, about 80 % of the
//!    reference's); an urgency level l in 1..10 from a geometric law truncated to 1..10
//!    (p = 0.6 / 0.5 / 0.4 for scenarios 1 / 2 / 3); value of time VOT = l x wage [$/h]; a route
//!    drawn uniformly from the 144 routes of the 3x3 block (its length, 0.56–0.94 km).
//! 2. **Delays** ([`DelayTable`]): per flow (veh/h per entrance) and (gamma, tau), the median
//!    delay per km of entitled (d_PP) and non-entitled (d_NPP) vehicles, and the Max-Pressure
//!    benchmark d_0 (row gamma = tau = 0). Linear interpolation in flow between tabulated flows.
//! 3. **Willingness to pay** ([`wtp_usd`]): WTP_i = dist_i (km) x (d_NPP - d_PP) (s/km) x VOT_i / 3600
//!    [$ per zone-trip].
//! 4. **Clearing price** ([`clearing_price`]): the WTP at 0-based rank floor(gamma N) in
//!    descending order; buyers have WTP > p*.
//! 5. **Welfare** ([`market::CellOutcome`]): per person, the time value of the delay change
//!    against the benchmark, t_i = -a_i VOT_i / 3600 [$ per trip], a_i = dist_i (d_PP - d_0) for a
//!    buyer, dist_i (d_NPP - d_0) otherwise; three allocations: (1) free to the highest WTP,
//!    (2) market without redistribution (buyers pay p*), (3) market with the revenue, minus a
//!    configurable city share, shared equally by the non-buyers. c_r = mean over all persons.
//! 6. **Optimizer** ([`decide`], [`benefit_grid`]): the (gamma, tau) of the table grid that
//!    maximizes the users' benefit c_r x trips/h, with gamma = 0 (sell nothing) always available,
//!    optional constraints (cap on the non-entitled delay increase; every buyer better off than
//!    under the benchmark after paying).
//! 7. **Day** ([`day::schedule`]): a 24-h demand index scaled to a peak flow; each hour is one
//!    zone-hour decision; one zone or Manhattan (318 zones).
//!
//! ## Units
//!
//! Money in US dollars, prices and c_r in **$ per trip through one 3x3 zone** (not per km, not
//! per hour); salaries and VOT in $/h; delays in s/km; flows in veh/h **per entrance** (a zone
//! receives 12 x flow trips/h); system benefit in $/h; daily quantities in $/day. Settled money
//! (revenue, city share, rebates) is computed in **integer cents** ([`market::settle`],
//! [`usd_to_cents_floor`]) so that revenue = city share + rebates exactly. JSON fields carry
//! their unit in the name (`price_usd`, `revenue_usd_per_day`, `d_pp_s_per_km`).
//!
//! ## Consistent accounting vs `--paper-compat`
//!
//! The [`paper`] module reproduces the reference exactly, flaws included, and is labelled as
//! such everywhere: C_r = c_r x signal passages/h x 19.47768 km ("$/h", about 65x too large at
//! flow 250); the optimum is chosen after two passes of an in-place, wrap-around 5-point smoother
//! and reported with smoothed (not clearing) prices; gamma = 0 is not allowed; hours are mapped
//! to the nearest tabulated flow; "users" are sums of 5-minute snapshots of vehicles on the road
//! x 318; the mean price is an unweighted mean over 24 hours; revenue = sum of price x gamma x
//! snapshot users.
//!
//! The consistent model (default) instead: benefit = c_r x trips/h with trips = 12 x flow per
//! zone; daily welfare = sum over hours of the hourly benefit x 1 h (an integral, negative hours
//! kept); raw clearing prices; passes sold = floor(gamma x trips); revenue = price x passes in
//! cents; one hour -> (flow, gamma, tau) mapping for everything, with the delay table interpolated
//! in flow; gamma = 0 allowed; optional constraints. `market_sim paper-table` prints both side by
//! side.
//!
//! ## Wages (NYC by default)
//!
//! The research draws incomes from US-national *household* income bins divided by 1892 h
//! (`salary_distribution.csv`): not New York, and not wages. [`Wages::Nyc`], the default of
//! [`SampleOptions`] and therefore of [`Population::sample`], draws instead from the New York
//! metro's wages of jobs: the U.S. Bureau of Labor Statistics' Occupational Employment and Wage
//! Statistics, May 2025, area 35620 New York-Newark-Jersey City (public domain; embedded as
//! [`data::NYC_OEWS_CSV`]). The law ([`wages`], [`WageLaw::nyc`]) is a jobs-weighted mixture
//! of one law per occupation:
//!
//! * each of the 678 detailed occupations with published jobs and all five hourly percentiles
//!   (P10, P25, median, P75, P90) is a component weighted by its jobs; its log-wage is piecewise
//!   linear in the normal score z = Φ⁻¹(u) through the five percentiles (a log-normal segment
//!   between two percentiles), continued below P10 with the P10–P25 slope (a log-normal tail) and
//!   above P90 with a log-normal tail whose slope is solved so that the component's mean equals
//!   the published hourly mean (30 occupations, mostly with tied percentiles, overshoot their
//!   mean even with a flat top: their tail is flat, P90);
//! * the remaining jobs of each major group (annual-only occupations, footnote 4: teachers,
//!   pilots, flight attendants, ...; occupations with wages or jobs not released, footnote 8; jobs
//!   not attributed to a published occupation) take the major group's law, weighted by group
//!   jobs − the group's own-law jobs (19 components; the weights add up to the groups' 9,492,010
//!   jobs).
//!
//! Drawing a wage: a component ∝ jobs, then z ~ N(0, 1), w = Q(z). With [`Wages::Reference`] the
//! draws are exactly those of the research's sampler as before (same stream, same values).
//!
//! **Fit** against the BLS all-occupations row, [$/h] (`cargo test -p market_sim --test wages --
//! --nocapture`; `market_sim population --format json [--seed S]`, wages of the N persons drawn,
//! *before* the 15 $/h filter; sample percentiles by linear interpolation):
//!
//! | | BLS row | exact law ([`WageLaw::stats`]) | sample N = 10,000, seed 42 |
//! |---|---|---|---|
//! | mean | 41.50 | 41.26 (−0.58 %) | 40.63 (−2.09 %) |
//! | P10 | 17.37 | 17.37 (−0.02 %) | 17.41 (+0.24 %) |
//! | P25 | 20.46 | 20.36 (−0.47 %) | 20.23 (−1.12 %) |
//! | median | 29.53 | 29.32 (−0.70 %) | 29.04 (−1.66 %) |
//! | P75 | 49.76 | 49.85 (+0.17 %) | 49.12 (−1.28 %) |
//! | P90 | 79.84 | 78.41 (−1.79 %) | 77.87 (−2.47 %) |
//! | kept > 15 $/h | | 98.80 % | 9,886 (reference law: 8,098) |
//!
//! Over seeds 1..200 (N = 10,000) the sample's deviation from the BLS row is, mean ± sd: mean
//! −0.56 ± 0.94 %, median −0.68 ± 0.91 %, P10 +0.00 ± 0.31 %, P25 −0.45 ± 0.59 %, P75
//! +0.10 ± 1.02 %, P90 −1.83 ± 1.28 %; the worst seed is −2.92 % on the mean and −5.28 % on P90
//! (the only one of 200 beyond 5 %). The exact law sits slightly low because the group-law
//! remainders carry the group's average, not the (higher-paid) annual-only occupations' wages.
//!
//! **What it changes**: kept persons earn less (mean 40.94 $/h against 67.34 with the reference
//! law, seed 42), more persons are kept (9,886 against 8,098), so WTPs and clearing prices are
//! about 40 % lower. With the embedded delay sample (flows 100, 250), N = 10,000, seed 42,
//! `market_sim optimize --flow F --scenario S [--wages reference]`, one zone, trips = 12 x flow:
//!
//! | flow, scenario | reference: gamma, tau, price, benefit | nyc: gamma, tau, price, benefit |
//! |---|---|---|
//! | 100, 1 | 0.3, 0.8, 0.2305 $, 82.2 $/h | 0.4, 0.95, 0.1122 $, 45.5 $/h |
//! | 100, 2 | 0.3, 0.8, 0.2745 $, 105.6 $/h | 0.3, 0.8, 0.1698 $, 58.9 $/h |
//! | 100, 3 | 0.3, 0.8, 0.3538 $, 133.4 $/h | 0.4, 0.95, 0.1610 $, 74.0 $/h |
//! | 250, 1 | 0.2, 0.6, 0.7246 $, 432.3 $/h | 0.2, 0.6, 0.4147 $, 235.5 $/h |
//! | 250, 2 | 0.2, 0.6, 0.8728 $, 551.9 $/h | 0.2, 0.6, 0.5012 $, 309.1 $/h |
//! | 250, 3 | 0.4, 0.7, 0.6729 $, 698.8 $/h | 0.2, 0.6, 0.6287 $, 386.7 $/h |
//!
//! `market_sim day --scenario 1 --peak-flow 350` (one zone): price at 03:00 0.2317 → 0.1128 $
//! (gamma 0.3 → 0.4), at 08:00, 12:00, 17:00, 21:00 (flow clamped to the table's 250) 0.7246 →
//! 0.4147 $; with `--manhattan`: mean price 0.6004 → 0.3324 $, gamma 0.2167 → 0.2235, revenue
//! 2,627,898 → 1,500,991 $/day, welfare 2,612,748 → 1,424,342 $/day. `market_sim demand --flow
//! 250 --tau 0.8 --scenario 1`: median WTP (the clearing price at gamma 0.5) 0.3915 → 0.2530 $,
//! p*(0.2) 1.0625 → 0.6081 $, p*(0.1) 1.5763 → 0.9143 $.
//!
//! `--paper-compat` and `paper-table` sample [`Wages::Reference`] unless `--wages` is given, and
//! `--population FILE` (e.g. `population_reference_seed42.csv`) takes the file's salaries as they
//! are, so the published table is reproduced unchanged.
//!
//! ## CLI
//!
//! `market_sim demand | optimize [--grid] [--paper-compat] | day [--manhattan] [--paper-compat] |
//! paper-table | population | bench`, each with `--format json|table`, `--delay-table FILE` or
//! `--grid-sim` (table simulated now by `grid_sim`, see [`sim`]), `--population FILE` or
//! `--n/--seed/--wages nyc|reference`. Every JSON output carries `"wages"`: `"nyc"`,
//! `"reference"` or `"file"` (`--population FILE`). `market_sim population --format json
//! [--wages nyc|reference] [--n N] [--seed S]` prints [`WageReport`]: `{"wages", "n",
//! "wage_usd_h": {"mean", "p10", "p25", "median", "p75", "p90"}, "kept_above_min_wage"}` for the
//! N persons drawn, before the 15 $/h filter.
//! Bad input exits with code 2 and, for CSV files, a `file:line:column: message` error.
//!
//! ## Performance
//!
//! A cell evaluation is O(N): the WTPs are computed once, the clearing price is taken from the
//! person at the target rank of a precomputed distance x VOT order and accepted only after an
//! exact rank check (else an O(N) selection), and the welfare sums are division-free. The full
//! optimization (3 scenarios x 11 flows x 132 cells, N = 10,000 drawn) is timed by
//! `market_sim bench`. The cost is proportional to the persons kept: with the NYC wages 9,886 of
//! 10,000 (seed 42) against 8,098 with the reference law, so `market_sim bench --repeat 3` takes
//! 0.203 s against 0.161 s (`--wages reference`) for the consistent optimization (dev profile,
//! market_sim at opt-level 3, shared 2-core machine). The NYC law itself is built once per
//! process from the embedded file ([`WageLaw::nyc`], about 10 ms in this build) and a draw costs
//! two random numbers.
//!
//! ## Determinism
//!
//! Everything is a pure function of its inputs; sampling uses `StdRng::seed_from_u64(seed)`.
//! The reference's own population (numpy's legacy stream) is reproduced only by loading
//! `population_reference_seed42.csv` ([`Population::from_csv_reader`]).

pub mod csvutil;
pub mod data;
pub mod day;
pub mod delay;
pub mod error;
pub mod market;
pub mod optimize;
pub mod paper;
pub mod population;
pub mod sim;
pub mod tiers;
pub mod wages;

pub use delay::{DelayCell, DelayTable, DelayValues, RawRow};
pub use error::{MarketError, Result};
pub use market::{
    buyers, clearing_price, demand_curve, settle, usd_to_cents_floor, wtp_usd, CellOutcome,
    Settlement,
};
pub use optimize::{benefit_grid, decide, Decision, GridCell, Policy};
pub use population::{draw_salaries, wage_report, Person, Population, SampleOptions, WageReport};
pub use wages::{WageLaw, WageStats, Wages};

use serde::Serialize;

/// Urgency scenario: geometric parameter p = 0.6 / 0.5 / 0.4 (scenario 1 is the least urgent).
/// Serialized as its number (1, 2, 3).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Scenario {
    S1,
    S2,
    S3,
}

impl Serialize for Scenario {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.serialize_u8(self.number())
    }
}

impl Scenario {
    pub const ALL: [Scenario; 3] = [Scenario::S1, Scenario::S2, Scenario::S3];

    /// 1..=3 -> scenario.
    pub fn from_number(n: u8) -> Option<Scenario> {
        match n {
            1 => Some(Scenario::S1),
            2 => Some(Scenario::S2),
            3 => Some(Scenario::S3),
            _ => None,
        }
    }

    pub fn number(self) -> u8 {
        match self {
            Scenario::S1 => 1,
            Scenario::S2 => 2,
            Scenario::S3 => 3,
        }
    }

    /// Geometric parameter p of the urgency law.
    pub fn p(self) -> f64 {
        match self {
            Scenario::S1 => 0.6,
            Scenario::S2 => 0.5,
            Scenario::S3 => 0.4,
        }
    }
}
