//! # market_sim — the Priority Pass market model
//!
//! A pure, deterministic (for a seed) library that turns a delay table (from `grid_sim` or a CSV)
//! and a synthetic driver population into pass prices, entitled shares, rebates and welfare, plus
//! a thin CLI (`market_sim`). The model follows `shared/reference/market-model.md`.
//!
//! ## Model
//!
//! 1. **Population** ([`Population`]): N persons drawn (default 10,000) with an hourly income
//!    from the 42 income bins of `salary_distribution.csv` (representative value; optional
//!    uniform spread in the bin), kept only if income > 15 $/h (about 80 % are kept); an urgency
//!    level l in 1..10 from a geometric law truncated to 1..10 (p = 0.6 / 0.5 / 0.4 for
//!    scenarios 1 / 2 / 3); value of time VOT = l x income [$/h]; a route drawn uniformly from
//!    the 144 routes of the 3x3 block (its length, 0.56–0.94 km).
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
//! ## CLI
//!
//! `market_sim demand | optimize [--grid] [--paper-compat] | day [--manhattan] [--paper-compat] |
//! paper-table | bench`, each with `--format json|table`, `--delay-table FILE` or `--grid-sim`
//! (table simulated now by `grid_sim`, see [`sim`]), `--population FILE` or `--n/--seed`.
//! Bad input exits with code 2 and, for CSV files, a `file:line:column: message` error.
//!
//! ## Performance
//!
//! A cell evaluation is O(N): the WTPs are computed once, the clearing price is taken from the
//! person at the target rank of a precomputed distance x VOT order and accepted only after an
//! exact rank check (else an O(N) selection), and the welfare sums are division-free. The full
//! optimization (3 scenarios x 11 flows x 132 cells, N = 10,000 drawn) is timed by
//! `market_sim bench`.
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
