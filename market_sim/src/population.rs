//! The synthetic driver population: hourly income, urgency, value of time and route.

use crate::csvutil::Table;
use crate::data::{self, Route, SalaryBin, HOURS_PER_YEAR};
use crate::error::{MarketError, Result};
use crate::wages::{WageLaw, WageStats, Wages};
use crate::Scenario;
use rand::distr::weighted::WeightedIndex;
use rand::distr::Distribution;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::Serialize;
use std::io::Read;

/// Persons at or below this hourly salary ($/h) are assumed not to drive (strict `>` filter).
pub const MIN_SALARY_USD_H: f64 = 15.0;
/// Urgency levels are truncated to `1..=MAX_URGENCY`.
pub const MAX_URGENCY: u8 = 10;

/// One person of the market population (for one scenario).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Person {
    /// Hourly income ($/h).
    pub salary_usd_h: f64,
    /// Urgency level 1..=10 for the population's scenario.
    pub urgency: u8,
    /// Value of time = urgency x salary ($/h).
    pub vot_usd_h: f64,
    /// Index of the route in the embedded route table (`routes_manhattan3x3.csv` file order).
    pub route: u32,
    /// Length of the trip through the 3x3 block (m).
    pub distance_m: f64,
}

impl Person {
    /// Trip length (km).
    pub fn distance_km(&self) -> f64 {
        self.distance_m / 1000.0
    }
}

/// Options of the population sampler.
#[derive(Debug, Clone, PartialEq)]
pub struct SampleOptions {
    /// Persons drawn *before* the salary filter (the reference draws 10,000 and keeps ~8,028).
    pub n_drawn: usize,
    pub seed: u64,
    /// [`Wages::Reference`] only: spread each salary uniformly inside its bin's inferred income
    /// range (annual edges / 1892 h) instead of using the bin's representative value. The open top
    /// bin keeps its value. Ignored by [`Wages::Nyc`] (a continuous law).
    pub salary_spread: bool,
    /// Strict lower bound on the hourly salary of persons kept ($/h) (default 15).
    pub min_salary_usd_h: f64,
    /// Wage law of the salaries (default [`Wages::Nyc`]).
    pub wages: Wages,
}

impl Default for SampleOptions {
    fn default() -> Self {
        SampleOptions {
            n_drawn: 10_000,
            seed: 42,
            salary_spread: false,
            min_salary_usd_h: MIN_SALARY_USD_H,
            wages: Wages::Nyc,
        }
    }
}

/// A market population for one scenario: the persons kept after the salary filter.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Population {
    pub persons: Vec<Person>,
    pub scenario: Scenario,
    /// Persons drawn or read before the salary filter.
    pub n_drawn: usize,
}

/// Structure-of-arrays view used by the hot loops.
#[derive(Debug, Clone)]
pub(crate) struct PopArrays {
    pub dist_km: Vec<f64>,
    pub vot: Vec<f64>,
    /// dist_km x VOT [km $/h].
    pub k: Vec<f64>,
    /// Person indices by distance x VOT, descending: the WTP order of every cell with
    /// d_NPP > d_PP (reversed when d_NPP < d_PP), up to floating-point near-ties.
    pub order_desc: Vec<u32>,
}

impl Population {
    /// Draw `n` persons (before the > 15 $/h filter) with `seed` for `scenario`, with the
    /// default options: the default wage law [`Wages::Nyc`] (use [`Population::sample_wages`] or
    /// [`SampleOptions::wages`] for the research's law).
    ///
    /// Draw order (one `StdRng` stream): `n` salaries ([`Wages::Reference`]: one categorical draw
    /// over the bins each, plus one uniform with `salary_spread`; [`Wages::Nyc`]: see
    /// [`WageLaw::sample`]), `n` routes
    /// (uniform over the 144 routes), then `n` urgency levels for scenario 1, 2 and 3 in turn; so
    /// for one seed the salary and route of person i are the same in every scenario and the
    /// urgency levels are independent draws (as in the reference). Urgency: `rand_distr::Geometric(p)`
    /// failures + 1, redrawn when > 10 (= the geometric law truncated to 1..10 and renormalised).
    pub fn sample(n: usize, seed: u64, scenario: Scenario) -> Population {
        Self::sample_with(
            &SampleOptions {
                n_drawn: n,
                seed,
                ..SampleOptions::default()
            },
            scenario,
        )
    }

    /// [`Population::sample`] with an explicit wage law.
    pub fn sample_wages(n: usize, seed: u64, scenario: Scenario, wages: Wages) -> Population {
        Self::sample_with(
            &SampleOptions {
                n_drawn: n,
                seed,
                wages,
                ..SampleOptions::default()
            },
            scenario,
        )
    }

    /// [`Population::sample`] with all options.
    pub fn sample_with(opts: &SampleOptions, scenario: Scenario) -> Population {
        let bins = data::salary_bins();
        let routes = data::routes();
        sample_from(opts, scenario, &bins, &routes)
    }

    /// Load persons from a CSV with columns
    /// `salary_usd_h,route,distance_m,urgency_s1,urgency_s2,urgency_s3` (the format of
    /// `population_reference_seed42.csv`), keep the scenario's urgency column and apply the
    /// salary filter (> 15 $/h). `route` is a route id (`5_9`) of the embedded route table or its
    /// 0-based index. Errors name the file, line and column; an empty result is [`MarketError::EmptyPopulation`].
    pub fn from_csv_reader<R: Read>(r: R, name: &str, scenario: Scenario) -> Result<Population> {
        let routes = data::routes();
        let t = Table::read(r, name)?;
        let c_sal = t.col("salary_usd_h")?;
        let c_route = t.col("route")?;
        let c_dist = t.col("distance_m")?;
        let c_urg = t.col(&format!("urgency_s{}", scenario.number()))?;
        let mut persons = Vec::new();
        for (line, rec) in &t.rows {
            let salary = t.f64(*line, rec, c_sal)?;
            if salary < 0.0 {
                return Err(t.err(*line, c_sal, "negative salary"));
            }
            let rid = t.str(rec, c_route);
            let route = match routes.iter().position(|r| r.id == rid) {
                Some(i) => i as u32,
                None => match rid.parse::<u32>() {
                    Ok(i) if (i as usize) < routes.len() => i,
                    _ => return Err(t.err(*line, c_route, format!("unknown route `{rid}`"))),
                },
            };
            let distance_m = t.f64(*line, rec, c_dist)?;
            if distance_m <= 0.0 {
                return Err(t.err(*line, c_dist, "distance must be > 0"));
            }
            let u = t.f64(*line, rec, c_urg)?;
            if u.fract() != 0.0 || !(1.0..=MAX_URGENCY as f64).contains(&u) {
                return Err(t.err(
                    *line,
                    c_urg,
                    format!("urgency must be an integer 1..10, got {u}"),
                ));
            }
            if salary > MIN_SALARY_USD_H {
                let urgency = u as u8;
                persons.push(Person {
                    salary_usd_h: salary,
                    urgency,
                    vot_usd_h: urgency as f64 * salary,
                    route,
                    distance_m,
                });
            }
        }
        if persons.is_empty() {
            return Err(MarketError::EmptyPopulation);
        }
        Ok(Population {
            persons,
            scenario,
            n_drawn: t.rows.len(),
        })
    }

    /// Load from a file path (see [`Population::from_csv_reader`]).
    pub fn from_csv_path(path: &std::path::Path, scenario: Scenario) -> Result<Population> {
        let f = crate::csvutil::open_file(path)?;
        Self::from_csv_reader(
            std::io::BufReader::new(f),
            &path.display().to_string(),
            scenario,
        )
    }

    /// Number of persons in the market (after the filter).
    pub fn len(&self) -> usize {
        self.persons.len()
    }

    pub fn is_empty(&self) -> bool {
        self.persons.is_empty()
    }

    /// `Err(EmptyPopulation)` when empty.
    pub fn check_nonempty(&self) -> Result<()> {
        if self.persons.is_empty() {
            Err(MarketError::EmptyPopulation)
        } else {
            Ok(())
        }
    }

    pub(crate) fn arrays(&self) -> PopArrays {
        let dist_km: Vec<f64> = self.persons.iter().map(|p| p.distance_m / 1000.0).collect();
        let vot: Vec<f64> = self.persons.iter().map(|p| p.vot_usd_h).collect();
        let k: Vec<f64> = dist_km.iter().zip(&vot).map(|(d, v)| d * v).collect();
        let mut order_desc: Vec<u32> = (0..self.persons.len() as u32).collect();
        order_desc.sort_by(|&i, &j| k[j as usize].total_cmp(&k[i as usize]));
        PopArrays {
            dist_km,
            vot,
            k,
            order_desc,
        }
    }

    /// Summary statistics (means over the kept persons).
    pub fn summary(&self) -> PopulationSummary {
        let n = self.persons.len().max(1) as f64;
        let mut vots: Vec<f64> = self.persons.iter().map(|p| p.vot_usd_h).collect();
        vots.sort_by(f64::total_cmp);
        let median = if vots.is_empty() {
            f64::NAN
        } else if vots.len() % 2 == 1 {
            vots[vots.len() / 2]
        } else {
            (vots[vots.len() / 2 - 1] + vots[vots.len() / 2]) / 2.0
        };
        PopulationSummary {
            scenario: self.scenario.number(),
            n_drawn: self.n_drawn,
            n_kept: self.persons.len(),
            mean_salary_usd_h: self.persons.iter().map(|p| p.salary_usd_h).sum::<f64>() / n,
            mean_urgency: self.persons.iter().map(|p| p.urgency as f64).sum::<f64>() / n,
            mean_vot_usd_h: self.persons.iter().map(|p| p.vot_usd_h).sum::<f64>() / n,
            median_vot_usd_h: median,
            mean_distance_km: self.persons.iter().map(|p| p.distance_m).sum::<f64>() / n / 1000.0,
        }
    }
}

/// Summary of a population.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PopulationSummary {
    pub scenario: u8,
    pub n_drawn: usize,
    pub n_kept: usize,
    pub mean_salary_usd_h: f64,
    pub mean_urgency: f64,
    pub mean_vot_usd_h: f64,
    pub median_vot_usd_h: f64,
    pub mean_distance_km: f64,
}

/// Draw one truncated-geometric urgency level in 1..=10.
pub fn draw_urgency<R: Rng + ?Sized>(rng: &mut R, p: f64) -> u8 {
    let g = rand_distr::Geometric::new(p).expect("0 < p <= 1");
    loop {
        let k = g.sample(rng);
        if k < MAX_URGENCY as u64 {
            return (k + 1) as u8;
        }
    }
}

pub(crate) fn sample_from(
    opts: &SampleOptions,
    scenario: Scenario,
    bins: &[SalaryBin],
    routes: &[Route],
) -> Population {
    let mut rng = StdRng::seed_from_u64(opts.seed);
    let n = opts.n_drawn;
    let salaries = draw_salaries_rng(opts, bins, &mut rng);
    let route_idx: Vec<u32> = (0..n)
        .map(|_| rng.random_range(0..routes.len() as u32))
        .collect();
    let mut urg = Vec::new();
    for s in Scenario::ALL {
        let levels: Vec<u8> = (0..n).map(|_| draw_urgency(&mut rng, s.p())).collect();
        if s == scenario {
            urg = levels;
        }
    }
    let persons = (0..n)
        .filter(|&i| salaries[i] > opts.min_salary_usd_h)
        .map(|i| {
            let r = &routes[route_idx[i] as usize];
            Person {
                salary_usd_h: salaries[i],
                urgency: urg[i],
                vot_usd_h: urg[i] as f64 * salaries[i],
                route: route_idx[i],
                distance_m: r.distance_m,
            }
        })
        .collect();
    Population {
        persons,
        scenario,
        n_drawn: n,
    }
}

/// The `opts.n_drawn` salaries, first part of the sampler's stream.
fn draw_salaries_rng(opts: &SampleOptions, bins: &[SalaryBin], rng: &mut StdRng) -> Vec<f64> {
    let n = opts.n_drawn;
    match opts.wages {
        Wages::Reference => {
            let widx = WeightedIndex::new(bins.iter().map(|b| b.weight)).expect("salary weights");
            (0..n)
                .map(|_| {
                    let b = &bins[widx.sample(rng)];
                    match (opts.salary_spread, b.annual_upper_usd) {
                        (true, Some(hi)) if hi > b.annual_lower_usd => {
                            rng.random_range(b.annual_lower_usd..hi) / HOURS_PER_YEAR
                        }
                        _ => b.hour_salary_usd,
                    }
                })
                .collect()
        }
        Wages::Nyc => {
            let law = WageLaw::nyc();
            (0..n).map(|_| law.sample(rng)).collect()
        }
    }
}

/// The hourly salaries of the `opts.n_drawn` persons [`Population::sample_with`] draws with
/// `opts`, in draw order and *before* the salary filter (the kept persons' salaries are exactly
/// the values above `opts.min_salary_usd_h`).
pub fn draw_salaries(opts: &SampleOptions) -> Vec<f64> {
    let mut rng = StdRng::seed_from_u64(opts.seed);
    draw_salaries_rng(opts, &data::salary_bins(), &mut rng)
}

/// The wages of a sampled population before the salary filter (`market_sim population`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct WageReport {
    /// Wage law ([`Wages::name`]).
    pub wages: Wages,
    /// Persons drawn.
    pub n: usize,
    /// Mean and percentiles of the drawn salaries [$/h] ([`WageStats::of_sample`]).
    pub wage_usd_h: WageStats,
    /// Persons the salary filter keeps (salary > `min_salary_usd_h`, 15 $/h by default).
    pub kept_above_min_wage: usize,
}

/// [`WageReport`] of the population drawn with `opts`.
pub fn wage_report(opts: &SampleOptions) -> WageReport {
    let s = draw_salaries(opts);
    WageReport {
        wages: opts.wages,
        n: s.len(),
        wage_usd_h: WageStats::of_sample(&s),
        kept_above_min_wage: s.iter().filter(|&&w| w > opts.min_salary_usd_h).count(),
    }
}
