//! The 24-hour schedule with consistent accounting: one mapping hour -> (flow, gamma, tau) used
//! for price, passes, revenue, rebates and welfare; trips = 12 x flow x zones per hour; daily
//! totals are integrals over the day (sum over hours of hourly rates x 1 h).

use crate::data;
use crate::delay::DelayTable;
use crate::error::{MarketError, Result};
use crate::market::cents_to_usd;
use crate::optimize::{decide, Decision, Policy};
use crate::population::Population;
use serde::Serialize;

/// Entrances of a 3x3 zone: a zone receives 12 x flow trips per hour.
pub const ENTRANCES_PER_ZONE: f64 = 12.0;
/// Zones of Manhattan (2,862 intersections / 9).
pub const MANHATTAN_ZONES: u32 = 318;

/// The research's hourly demand index (hours 00:00..23:00, peak 1500), from the embedded
/// `daily_demand_pattern_hourly.csv`.
pub fn demand_profile() -> [f64; 24] {
    data::parse_demand_pattern(
        data::DEMAND_PATTERN_CSV.as_bytes(),
        "daily_demand_pattern_hourly.csv",
    )
    .expect("embedded demand pattern")
}

/// Flows per entrance [veh/h] for a profile scaled so that its maximum equals `peak_flow`.
pub fn hourly_flows(index: &[f64; 24], peak_flow: f64) -> [f64; 24] {
    let max = index.iter().cloned().fold(f64::MIN, f64::max);
    let mut out = [0.0; 24];
    for h in 0..24 {
        out[h] = index[h] * peak_flow / max;
    }
    out
}

/// One hour of the schedule (all zones together).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct HourPlan {
    pub hour: usize,
    /// Demand of the hour [veh/h per entrance].
    pub flow_veh_h: f64,
    /// Flow used for the delay lookup (clamped into the table's range) [veh/h per entrance].
    pub table_flow_veh_h: f64,
    /// True when the demand was outside the table's flow range and was clamped.
    pub flow_clamped: bool,
    pub zones: u32,
    pub gamma: f64,
    pub tau: f64,
    /// Raw clearing price [$ per zone-trip].
    pub price_usd: f64,
    /// Trips in the hour (all zones).
    pub trips: u64,
    pub passes_sold: u64,
    pub revenue_usd: f64,
    pub city_usd: f64,
    pub rebate_usd_per_non_entitled_trip: f64,
    /// Users' benefit of the hour (c_r x trips) [$], = the hourly rate [$ / h] x 1 h.
    pub welfare_usd: f64,
    /// Variant 1 (free allocation to the highest WTP): c_r,free x trips ($).
    pub welfare_free_usd: f64,
    /// Variant 2 (market, no redistribution): c_r,market x trips ($).
    pub welfare_market_usd: f64,
    pub c_r_usd_per_trip: f64,
    pub d_pp_s_per_km: f64,
    pub d_npp_s_per_km: f64,
    pub d_benchmark_s_per_km: f64,
    /// Integer-cent accounting (revenue = city + rebates exactly).
    pub revenue_cents: i64,
    pub city_cents: i64,
    pub rebates_total_cents: i64,
    /// Part of `city_cents` that is the indivisible remainder of the equal per-trip rebate.
    pub rounding_remainder_cents: i64,
}

/// Daily totals of a schedule.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DaySummary {
    pub zones: u32,
    pub trips_per_day: u64,
    pub passes_sold_per_day: u64,
    /// Passes / trips over the day.
    pub gamma: f64,
    /// Revenue / passes sold (pass-weighted mean price) [$].
    pub mean_price_usd: f64,
    pub revenue_usd_per_day: f64,
    pub city_usd_per_day: f64,
    pub rebates_usd_per_day: f64,
    /// Integral of the hourly users' benefit over the day [$ / day] (negative hours included).
    pub welfare_usd_per_day: f64,
    /// Same integral for allocation variant 1 (free to the highest WTP) ($/day).
    pub welfare_free_usd_per_day: f64,
    /// Same integral for allocation variant 2 (market, no redistribution) ($/day).
    pub welfare_market_usd_per_day: f64,
    pub revenue_cents_per_day: i64,
    pub city_cents_per_day: i64,
    pub rebates_cents_per_day: i64,
    /// Part of the city's cents that is the rebate rounding remainder (< 1 cent per
    /// non-entitled trip); the rest is the city share proper.
    pub rounding_remainder_cents_per_day: i64,
}

fn hour_plan(h: usize, flow: f64, used: f64, zones: u32, d: &Decision) -> HourPlan {
    let s = &d.settlement;
    HourPlan {
        hour: h,
        flow_veh_h: flow,
        table_flow_veh_h: used,
        flow_clamped: used != flow,
        zones,
        gamma: d.gamma,
        tau: d.tau,
        price_usd: d.price_usd,
        trips: s.trips,
        passes_sold: s.passes_sold,
        revenue_usd: cents_to_usd(s.revenue_cents),
        city_usd: cents_to_usd(s.city_cents),
        rebate_usd_per_non_entitled_trip: cents_to_usd(s.rebate_cents_per_non_entitled_trip),
        welfare_usd: d.benefit_usd_per_h,
        welfare_free_usd: d.c_r_free_usd_per_trip * d.trips_per_h,
        welfare_market_usd: d.c_r_market_usd_per_trip * d.trips_per_h,
        c_r_usd_per_trip: d.c_r_usd_per_trip,
        d_pp_s_per_km: d.d_pp_s_per_km,
        d_npp_s_per_km: d.d_npp_s_per_km,
        d_benchmark_s_per_km: d.d_benchmark_s_per_km,
        revenue_cents: s.revenue_cents,
        city_cents: s.city_cents,
        rebates_total_cents: s.rebates_total_cents,
        rounding_remainder_cents: s.rounding_remainder_cents,
    }
}

/// Plan a day: for each hour, flow = index x peak / max(index), clamped into the table's flow
/// range for the delay lookup (flagged), trips = 12 x flow x zones, and [`decide`] with `policy`.
pub fn schedule(
    table: &DelayTable,
    pop: &Population,
    index: &[f64; 24],
    peak_flow_veh_h: f64,
    zones: u32,
    policy: &Policy,
) -> Result<Vec<HourPlan>> {
    if !(peak_flow_veh_h.is_finite() && peak_flow_veh_h > 0.0) {
        return Err(MarketError::InvalidParameter(format!(
            "peak flow must be > 0 veh/h, got {peak_flow_veh_h}"
        )));
    }
    if zones == 0 {
        return Err(MarketError::InvalidParameter("zones must be >= 1".into()));
    }
    let flows = hourly_flows(index, peak_flow_veh_h);
    let mut out = Vec::with_capacity(24);
    for (h, &flow) in flows.iter().enumerate() {
        if flow <= 0.0 {
            return Err(MarketError::InvalidParameter(format!(
                "hour {h} has no demand"
            )));
        }
        let used = table.clamp_flow(flow);
        let trips = ENTRANCES_PER_ZONE * flow * zones as f64;
        let d = decide(table, pop, used, trips, policy)?;
        out.push(hour_plan(h, flow, used, zones, &d));
    }
    Ok(out)
}

/// Totals of a schedule.
pub fn summarize(plan: &[HourPlan]) -> DaySummary {
    let trips: u64 = plan.iter().map(|h| h.trips).sum();
    let passes: u64 = plan.iter().map(|h| h.passes_sold).sum();
    let rev: i64 = plan.iter().map(|h| h.revenue_cents).sum();
    let city: i64 = plan.iter().map(|h| h.city_cents).sum();
    let reb: i64 = plan.iter().map(|h| h.rebates_total_cents).sum();
    DaySummary {
        zones: plan.first().map(|h| h.zones).unwrap_or(1),
        trips_per_day: trips,
        passes_sold_per_day: passes,
        gamma: if trips > 0 {
            passes as f64 / trips as f64
        } else {
            0.0
        },
        mean_price_usd: if passes > 0 {
            cents_to_usd(rev) / passes as f64
        } else {
            0.0
        },
        revenue_usd_per_day: cents_to_usd(rev),
        city_usd_per_day: cents_to_usd(city),
        rebates_usd_per_day: cents_to_usd(reb),
        welfare_usd_per_day: plan.iter().map(|h| h.welfare_usd).sum(),
        welfare_free_usd_per_day: plan.iter().map(|h| h.welfare_free_usd).sum(),
        welfare_market_usd_per_day: plan.iter().map(|h| h.welfare_market_usd).sum(),
        revenue_cents_per_day: rev,
        city_cents_per_day: city,
        rebates_cents_per_day: reb,
        rounding_remainder_cents_per_day: plan.iter().map(|h| h.rounding_remainder_cents).sum(),
    }
}
