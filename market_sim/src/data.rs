//! Reference data embedded in the library (copied from `shared/reference/data/`, MIT licence,
//! DerKevinRiehl/urban_priority_pass snapshot `022fcb8`), and their parsers; plus the New York
//! wage file [`NYC_OEWS_CSV`] (copied unchanged from `shared/reference/data/nyc_wages/`; U.S.
//! Bureau of Labor Statistics data, public domain; parsed by [`crate::wages`]).
//!
//! The library never reads `../shared` at run time: every file it needs is compiled in with
//! `include_str!`.

use crate::csvutil::Table;
use crate::error::Result;
use std::io::Read;

/// `salary_distribution.csv`: 42 hourly-income bins.
pub const SALARY_CSV: &str = include_str!("../data/salary_distribution.csv");
/// `urgency_distribution.csv`: truncated geometric urgency law (documentation; the sampler uses
/// `rand_distr::Geometric` and a check test compares with this file).
pub const URGENCY_CSV: &str = include_str!("../data/urgency_distribution.csv");
/// `routes_manhattan3x3.csv`: the 144 routes of the 3x3 grid.
pub const ROUTES_CSV: &str = include_str!("../data/routes_manhattan3x3.csv");
/// `daily_demand_pattern_hourly.csv`: 24-h demand index.
pub const DEMAND_PATTERN_CSV: &str = include_str!("../data/daily_demand_pattern_hourly.csv");
/// `daily_vehicles_on_road_300s.csv`: SUMO summary of the reference's 24-h run (288 records).
pub const VEHICLES_ON_ROAD_CSV: &str = include_str!("../data/daily_vehicles_on_road_300s.csv");
/// `bls_oews_may2025_nymetro_all_occupations.csv`: BLS OEWS May 2025, area 35620 New
/// York-Newark-Jersey City: the all-occupations row, 22 major groups and 769 detailed occupations
/// with jobs and hourly / annual wage percentiles (public domain). Source of [`crate::Wages::Nyc`].
pub const NYC_OEWS_CSV: &str = include_str!("../data/bls_oews_may2025_nymetro_all_occupations.csv");
/// `delay_table_sample.csv`: the Priority Pass delay grid for flows 100 and 250 (reference values).
pub const DELAY_TABLE_SAMPLE_CSV: &str = include_str!("../data/delay_table_sample.csv");

/// One income bin.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SalaryBin {
    /// Population share (probability weight, any scale).
    pub weight: f64,
    /// Representative hourly salary ($/h).
    pub hour_salary_usd: f64,
    /// Inferred annual household-income bin edges ($) (upper is `None` for the open top bin).
    pub annual_lower_usd: f64,
    pub annual_upper_usd: Option<f64>,
}

/// Working hours per year the reference uses to turn annual income into an hourly salary.
pub const HOURS_PER_YEAR: f64 = 1892.0;

/// Parse a salary-distribution CSV (columns `share_population_pct, hour_salary_usd`,
/// optionally `annual_household_income_bin_lower_usd_inferred`, `..._upper_usd_inferred`).
pub fn parse_salary_bins<R: Read>(r: R, name: &str) -> Result<Vec<SalaryBin>> {
    let t = Table::read(r, name)?;
    let c_share = t.col("share_population_pct")?;
    let c_sal = t.col("hour_salary_usd")?;
    let c_lo = t.col("annual_household_income_bin_lower_usd_inferred").ok();
    let c_hi = t.col("annual_household_income_bin_upper_usd_inferred").ok();
    let mut out = Vec::new();
    for (line, rec) in &t.rows {
        let weight = t.f64(*line, rec, c_share)?;
        if weight < 0.0 {
            return Err(t.err(*line, c_share, "negative share"));
        }
        let hour_salary_usd = t.f64(*line, rec, c_sal)?;
        let annual_lower_usd = match c_lo {
            Some(c) => t
                .f64_opt(*line, rec, c, true)?
                .unwrap_or(hour_salary_usd * HOURS_PER_YEAR),
            None => hour_salary_usd * HOURS_PER_YEAR,
        };
        let annual_upper_usd = match c_hi {
            Some(c) => t.f64_opt(*line, rec, c, true)?,
            None => None,
        };
        out.push(SalaryBin {
            weight,
            hour_salary_usd,
            annual_lower_usd,
            annual_upper_usd,
        });
    }
    if out.is_empty() {
        return Err(crate::MarketError::Csv {
            file: name.into(),
            line: 1,
            column: 0,
            message: "no salary bins".into(),
        });
    }
    Ok(out)
}

/// The embedded salary bins.
pub fn salary_bins() -> Vec<SalaryBin> {
    parse_salary_bins(SALARY_CSV.as_bytes(), "salary_distribution.csv")
        .expect("embedded salary table")
}

/// One route of the 3x3 grid.
#[derive(Debug, Clone, PartialEq)]
pub struct Route {
    /// `entrance_exit`, e.g. `5_9`.
    pub id: String,
    /// Route distance (m) as the reference computes it (`route_distance_m_repo`).
    pub distance_m: f64,
    /// Minimum (free-flow) travel time (s) (`min_travel_time_s_repo`).
    pub min_travel_time_s: f64,
}

pub fn parse_routes<R: Read>(r: R, name: &str) -> Result<Vec<Route>> {
    let t = Table::read(r, name)?;
    let c_id = t.col("route_id")?;
    let c_d = t.col("route_distance_m_repo")?;
    let c_t = t.col("min_travel_time_s_repo")?;
    let mut out = Vec::new();
    for (line, rec) in &t.rows {
        let distance_m = t.f64(*line, rec, c_d)?;
        if distance_m <= 0.0 {
            return Err(t.err(*line, c_d, "route distance must be > 0"));
        }
        out.push(Route {
            id: t.str(rec, c_id).to_string(),
            distance_m,
            min_travel_time_s: t.f64(*line, rec, c_t)?,
        });
    }
    Ok(out)
}

/// The embedded 144 routes, in file order.
pub fn routes() -> Vec<Route> {
    parse_routes(ROUTES_CSV.as_bytes(), "routes_manhattan3x3.csv").expect("embedded route table")
}

/// Parse a demand-pattern CSV: 24 rows with `hour, demand_index` (hours 0..23 in any order).
pub fn parse_demand_pattern<R: Read>(r: R, name: &str) -> Result<[f64; 24]> {
    let t = Table::read(r, name)?;
    let c_h = t.col("hour")?;
    let c_i = t.col("demand_index")?;
    let mut out = [f64::NAN; 24];
    for (line, rec) in &t.rows {
        let h = t.f64(*line, rec, c_h)?;
        if h.fract() != 0.0 || !(0.0..24.0).contains(&h) {
            return Err(t.err(
                *line,
                c_h,
                format!("hour must be an integer 0..23, got {h}"),
            ));
        }
        let v = t.f64(*line, rec, c_i)?;
        if v < 0.0 {
            return Err(t.err(*line, c_i, "negative demand index"));
        }
        if !out[h as usize].is_nan() {
            return Err(t.err(*line, c_h, format!("hour {h} given twice")));
        }
        out[h as usize] = v;
    }
    if let Some(h) = out.iter().position(|v| v.is_nan()) {
        return Err(crate::MarketError::Csv {
            file: name.into(),
            line: 0,
            column: c_h + 1,
            message: format!("hour {h} missing"),
        });
    }
    Ok(out)
}

/// Parse the SUMO summary (`time_s, running`, and `meanSpeed` when present) into
/// `(time_s, running, mean_speed_m_s)` records in file order.
pub fn parse_vehicles_on_road<R: Read>(r: R, name: &str) -> Result<Vec<(f64, f64, f64)>> {
    let t = Table::read(r, name)?;
    let c_t = t.col("time_s")?;
    let c_r = t.col("running")?;
    let c_s = t.col("meanSpeed").ok();
    let mut out = Vec::new();
    for (line, rec) in &t.rows {
        let speed = match c_s {
            Some(c) => t.f64(*line, rec, c)?,
            None => 0.0,
        };
        out.push((t.f64(*line, rec, c_t)?, t.f64(*line, rec, c_r)?, speed));
    }
    Ok(out)
}
