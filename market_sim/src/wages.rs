//! Hourly wage laws of the driver population.
//!
//! Two laws ([`Wages`]):
//!
//! * [`Wages::Nyc`] (default): New York metro wages of jobs, built from the BLS Occupational
//!   Employment and Wage Statistics, May 2025, area 35620 "New York-Newark-Jersey City, NY-NJ"
//!   (`data/bls_oews_may2025_nymetro_all_occupations.csv`, public domain), as a jobs-weighted
//!   mixture of one law per occupation ([`WageLaw::nyc`]).
//! * [`Wages::Reference`]: the research's law, the 42 US-national household-income bins of
//!   `salary_distribution.csv` (representative value per bin, optionally spread in the bin), drawn
//!   exactly as before this module existed.
//!
//! ## The law of one occupation ([`WageComponent`])
//!
//! With z = Φ⁻¹(u) the normal score of the quantile level u, the log-wage ln Q(z) is piecewise
//! linear in z through the five published hourly percentiles (P10, P25, median, P75, P90 at
//! z = ∓1.2816, ∓0.6745, 0): between two percentiles the law is a log-normal segment, so an
//! occupation whose wages are log-normal is reproduced exactly. Tails: below P10, the log-normal
//! continuation with the P10–P25 slope; above P90, a log-normal tail whose slope
//! (d ln w / dz) is solved (bisection in [0, 3]) so that the component's mean equals the
//! published hourly mean `h_mean`. When even a flat top (slope 0: nobody above P90) gives a mean
//! above `h_mean` (30 of the 678 own-law occupations, mostly with tied percentiles), the slope is 0 and
//! the component's mean is the smallest this shape allows ([`WageComponent::mean_matched`] is
//! false). Without a published mean, the P75–P90 slope is continued.
//!
//! ## The mixture ([`WageLaw`])
//!
//! * every detailed occupation with a published employment and all five hourly percentiles is one
//!   component, weighted by its jobs (`tot_emp`);
//! * the other jobs of each of the 22 major groups (occupations whose wages are published only
//!   annually, footnote 4, e.g. teachers and pilots; occupations whose wages or employment are not
//!   released, footnote 8, `*`, `**` or `#` markers; and the group's jobs not attributed to a
//!   published detailed occupation) form one component with the major group's own law, weighted by
//!   group jobs − jobs of the group's own-law occupations.
//!
//! The weights add up to the sum of the major groups' jobs (9,492,010 here; the all-occupations
//! row says 9,492,000). Sampling one wage: a component drawn with probability ∝ jobs, then
//! z ~ N(0, 1) and w = Q(z) for that component. [`WageLaw::cdf`], [`WageLaw::quantile`] and
//! [`WageLaw::mean`] are exact for the mixture (closed form per log-normal segment).

use crate::csvutil::Table;
use crate::error::{MarketError, Result};
use rand::distr::weighted::WeightedIndex;
use rand::distr::Distribution;
use rand::Rng;
use serde::Serialize;
use std::fmt;
use std::io::Read;
use std::str::FromStr;
use std::sync::OnceLock;

/// The wage law a population is drawn from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Wages {
    /// New York metro wages of jobs (BLS OEWS May 2025), the default.
    #[default]
    Nyc,
    /// The research's `salary_distribution.csv` law (US household income / 1892 h), unchanged.
    Reference,
}

impl Wages {
    pub const ALL: [Wages; 2] = [Wages::Nyc, Wages::Reference];

    /// `"nyc"` or `"reference"` (the CLI's `--wages` value and the `"wages"` field of JSON outputs).
    pub fn name(self) -> &'static str {
        match self {
            Wages::Nyc => "nyc",
            Wages::Reference => "reference",
        }
    }

    /// Inverse of [`Wages::name`].
    pub fn from_name(s: &str) -> Option<Wages> {
        Wages::ALL.into_iter().find(|w| w.name() == s)
    }
}

impl fmt::Display for Wages {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Wages {
    type Err = MarketError;
    fn from_str(s: &str) -> Result<Wages> {
        Wages::from_name(s).ok_or_else(|| {
            MarketError::InvalidParameter(format!("wages must be nyc or reference, got `{s}`"))
        })
    }
}

impl Serialize for Wages {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.serialize_str(self.name())
    }
}

/// Mean and percentiles of a wage distribution [$/h].
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct WageStats {
    pub mean: f64,
    pub p10: f64,
    pub p25: f64,
    pub median: f64,
    pub p75: f64,
    pub p90: f64,
}

impl WageStats {
    /// Of a sample: arithmetic mean and percentiles by linear interpolation between order
    /// statistics (numpy's default: the p-quantile of n sorted values is at position p (n - 1)).
    /// NaN for an empty sample.
    pub fn of_sample(values: &[f64]) -> WageStats {
        let mut v = values.to_vec();
        v.sort_by(f64::total_cmp);
        let q = |p: f64| {
            if v.is_empty() {
                return f64::NAN;
            }
            let x = p * (v.len() - 1) as f64;
            let i = x.floor() as usize;
            let f = x - i as f64;
            if i + 1 < v.len() {
                v[i] + f * (v[i + 1] - v[i])
            } else {
                v[i]
            }
        };
        WageStats {
            mean: if v.is_empty() {
                f64::NAN
            } else {
                v.iter().sum::<f64>() / v.len() as f64
            },
            p10: q(0.10),
            p25: q(0.25),
            median: q(0.50),
            p75: q(0.75),
            p90: q(0.90),
        }
    }

    /// `(name, value)` pairs in the order mean, p10, p25, median, p75, p90.
    pub fn entries(&self) -> [(&'static str, f64); 6] {
        [
            ("mean", self.mean),
            ("p10", self.p10),
            ("p25", self.p25),
            ("median", self.median),
            ("p75", self.p75),
            ("p90", self.p90),
        ]
    }

    /// Relative deviation from `target`, per entry: self / target - 1.
    pub fn relative_to(&self, target: &WageStats) -> WageStats {
        let r = |a: f64, b: f64| a / b - 1.0;
        WageStats {
            mean: r(self.mean, target.mean),
            p10: r(self.p10, target.p10),
            p25: r(self.p25, target.p25),
            median: r(self.median, target.median),
            p75: r(self.p75, target.p75),
            p90: r(self.p90, target.p90),
        }
    }
}

/// Normal scores of the five published percentile levels 0.10, 0.25, 0.50, 0.75, 0.90.
pub const KNOT_Z: [f64; 5] = [
    -1.281_551_565_544_600_5,
    -0.674_489_750_196_081_7,
    0.0,
    0.674_489_750_196_081_7,
    1.281_551_565_544_600_5,
];

/// Largest upper-tail slope d ln w / dz the mean fit may use.
pub const MAX_UPPER_TAIL_SLOPE: f64 = 3.0;

/// Where a mixture component's law comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ComponentSource {
    /// The occupation's own hourly percentiles.
    Occupation,
    /// The major group's law, for the group's jobs without an own-law occupation.
    MajorGroup,
}

/// One occupation (or major-group remainder) of the mixture: a law through five percentiles.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct WageComponent {
    /// SOC code (`11-1011`; `11-0000` for a major-group remainder).
    pub occ_code: String,
    pub title: String,
    /// Jobs (mixture weight).
    pub jobs: f64,
    pub source: ComponentSource,
    /// P10, P25, median, P75, P90 [$/h].
    pub percentiles_usd_h: [f64; 5],
    /// Published hourly mean [$/h], when there is one.
    pub published_mean_usd_h: Option<f64>,
    /// d ln w / dz below P10 (the P10-P25 slope).
    pub lower_tail_slope: f64,
    /// d ln w / dz above P90 (fitted to the published mean, or the P75-P90 slope without one).
    pub upper_tail_slope: f64,
    /// Whether the component's mean equals the published mean (false also without one).
    pub mean_matched: bool,
    #[serde(skip)]
    ln_q: [f64; 5],
}

/// Standard normal CDF Φ(x).
pub fn normal_cdf(x: f64) -> f64 {
    0.5 * erfc(-x / std::f64::consts::SQRT_2)
}

/// Complementary error function, |relative error| < 1.2e-7 (Chebyshev fit, Numerical Recipes
/// `erfcc`).
fn erfc(x: f64) -> f64 {
    let z = x.abs();
    let t = 1.0 / (1.0 + 0.5 * z);
    let poly = -z * z - 1.265_512_23
        + t * (1.000_023_68
            + t * (0.374_091_96
                + t * (0.096_784_18
                    + t * (-0.186_288_06
                        + t * (0.278_868_07
                            + t * (-1.135_203_98
                                + t * (1.488_515_87 + t * (-0.822_152_23 + t * 0.170_872_77))))))));
    let r = t * poly.exp();
    if x >= 0.0 {
        r
    } else {
        2.0 - r
    }
}

/// E[exp(a + b Z); za < Z < zb] for Z ~ N(0, 1).
fn lognormal_piece(a: f64, b: f64, za: f64, zb: f64) -> f64 {
    (a + 0.5 * b * b).exp() * (normal_cdf(zb - b) - normal_cdf(za - b))
}

impl WageComponent {
    /// A component through five percentiles [$/h] (positive, non-decreasing). With `mean`, the
    /// upper tail is fitted to it (see the module docs).
    pub fn new(
        occ_code: &str,
        title: &str,
        jobs: f64,
        source: ComponentSource,
        percentiles_usd_h: [f64; 5],
        mean: Option<f64>,
    ) -> Result<WageComponent> {
        if !percentiles_usd_h.iter().all(|&p| p.is_finite() && p > 0.0)
            || percentiles_usd_h.windows(2).any(|w| w[1] < w[0])
        {
            return Err(MarketError::InvalidParameter(format!(
                "{occ_code}: wage percentiles must be positive and non-decreasing, got {percentiles_usd_h:?}"
            )));
        }
        let ln_q = percentiles_usd_h.map(f64::ln);
        let slope = |i: usize| (ln_q[i + 1] - ln_q[i]) / (KNOT_Z[i + 1] - KNOT_Z[i]);
        let mut c = WageComponent {
            occ_code: occ_code.to_string(),
            title: title.to_string(),
            jobs,
            source,
            percentiles_usd_h,
            published_mean_usd_h: mean,
            lower_tail_slope: slope(0),
            upper_tail_slope: slope(3),
            mean_matched: false,
            ln_q,
        };
        if let Some(m) = mean {
            if !(m.is_finite() && m > 0.0) {
                return Err(MarketError::InvalidParameter(format!(
                    "{occ_code}: mean wage must be > 0, got {m}"
                )));
            }
            if c.mean_with_upper_slope(0.0) >= m {
                c.upper_tail_slope = 0.0;
                c.mean_matched = c.mean_with_upper_slope(0.0) == m;
            } else if c.mean_with_upper_slope(MAX_UPPER_TAIL_SLOPE) <= m {
                c.upper_tail_slope = MAX_UPPER_TAIL_SLOPE;
            } else {
                let (mut lo, mut hi) = (0.0, MAX_UPPER_TAIL_SLOPE);
                for _ in 0..60 {
                    let mid = 0.5 * (lo + hi);
                    if c.mean_with_upper_slope(mid) > m {
                        hi = mid;
                    } else {
                        lo = mid;
                    }
                }
                c.upper_tail_slope = 0.5 * (lo + hi);
                c.mean_matched = true;
            }
        }
        Ok(c)
    }

    fn mean_with_upper_slope(&self, s_hi: f64) -> f64 {
        let (l, z) = (&self.ln_q, &KNOT_Z);
        let s_lo = self.lower_tail_slope;
        let mut m = lognormal_piece(l[0] - s_lo * z[0], s_lo, f64::NEG_INFINITY, z[0]);
        for i in 0..4 {
            let b = (l[i + 1] - l[i]) / (z[i + 1] - z[i]);
            m += lognormal_piece(l[i] - b * z[i], b, z[i], z[i + 1]);
        }
        m + lognormal_piece(l[4] - s_hi * z[4], s_hi, z[4], f64::INFINITY)
    }

    /// Mean of the component's law [$/h].
    pub fn mean(&self) -> f64 {
        self.mean_with_upper_slope(self.upper_tail_slope)
    }

    /// ln Q at normal score `z`.
    pub fn ln_wage_at(&self, z: f64) -> f64 {
        let (l, k) = (&self.ln_q, &KNOT_Z);
        if z <= k[0] {
            return l[0] + self.lower_tail_slope * (z - k[0]);
        }
        if z >= k[4] {
            return l[4] + self.upper_tail_slope * (z - k[4]);
        }
        let i = (0..4).find(|&i| z <= k[i + 1]).unwrap_or(3);
        l[i] + (l[i + 1] - l[i]) / (k[i + 1] - k[i]) * (z - k[i])
    }

    /// Wage at normal score `z` [$/h] (the quantile at level Φ(z)).
    pub fn wage_at(&self, z: f64) -> f64 {
        self.ln_wage_at(z).exp()
    }

    /// P(wage <= w).
    pub fn cdf(&self, w: f64) -> f64 {
        if w <= 0.0 {
            return 0.0;
        }
        let lw = w.ln();
        let (l, k) = (&self.ln_q, &KNOT_Z);
        let z = if lw < l[0] {
            if self.lower_tail_slope > 0.0 {
                k[0] + (lw - l[0]) / self.lower_tail_slope
            } else {
                f64::NEG_INFINITY
            }
        } else if lw >= l[4] {
            if self.upper_tail_slope > 0.0 {
                k[4] + (lw - l[4]) / self.upper_tail_slope
            } else {
                f64::INFINITY
            }
        } else {
            // l[i] <= lw < l[i+1] for the first such i: that segment has a positive slope
            let i = (0..4).find(|&i| lw < l[i + 1]).expect("lw < l[4]");
            k[i] + (lw - l[i]) / (l[i + 1] - l[i]) * (k[i + 1] - k[i])
        };
        normal_cdf(z)
    }
}

/// A jobs-weighted mixture of [`WageComponent`]s.
#[derive(Debug, Clone)]
pub struct WageLaw {
    pub components: Vec<WageComponent>,
    /// The published all-occupations figures (mean and percentiles) the mixture should match.
    pub published_total: WageStats,
    /// Jobs of the all-occupations row.
    pub published_total_jobs: f64,
    index: WeightedIndex<f64>,
}

fn missing_marker(s: &str) -> bool {
    s.is_empty() || matches!(s, "*" | "**" | "#" | "~")
}

impl WageLaw {
    /// The NYC law built from the embedded OEWS file (built once, then shared).
    pub fn nyc() -> &'static WageLaw {
        static LAW: OnceLock<WageLaw> = OnceLock::new();
        LAW.get_or_init(|| {
            WageLaw::from_oews_reader(
                crate::data::NYC_OEWS_CSV.as_bytes(),
                "bls_oews_may2025_nymetro_all_occupations.csv",
            )
            .expect("embedded OEWS table")
        })
    }

    /// Build the mixture from an OEWS CSV with columns `occ_code, occ_title, o_group, tot_emp,
    /// h_mean, h_pct10, h_pct25, h_median, h_pct75, h_pct90` (`o_group` = `total`, `major` or
    /// `detailed`; blank, `*`, `**`, `#` or `~` cells are missing values). The `total` row and every
    /// major group with a detailed occupation need all five percentiles, a mean and jobs.
    pub fn from_oews_reader<R: Read>(r: R, name: &str) -> Result<WageLaw> {
        let t = Table::read(r, name)?;
        let c_code = t.col("occ_code")?;
        let c_title = t.col("occ_title")?;
        let c_group = t.col("o_group")?;
        let c_emp = t.col("tot_emp")?;
        let c_mean = t.col("h_mean")?;
        let c_p = [
            t.col("h_pct10")?,
            t.col("h_pct25")?,
            t.col("h_median")?,
            t.col("h_pct75")?,
            t.col("h_pct90")?,
        ];
        let num = |line: u64, rec: &csv::StringRecord, c: usize| -> Result<Option<f64>> {
            let s = t.str(rec, c).replace(',', "");
            if missing_marker(&s) {
                return Ok(None);
            }
            match s.parse::<f64>() {
                Ok(v) if v.is_finite() && v >= 0.0 => Ok(Some(v)),
                _ => Err(t.err(line, c, format!("not a non-negative number: `{s}`"))),
            }
        };
        struct Row {
            line: u64,
            code: String,
            title: String,
            jobs: Option<f64>,
            mean: Option<f64>,
            pct: Option<[f64; 5]>,
        }
        let mut total: Option<Row> = None;
        let mut majors: Vec<Row> = Vec::new();
        let mut detailed: Vec<Row> = Vec::new();
        for (line, rec) in &t.rows {
            let mut p = [0.0; 5];
            let mut all = true;
            for (k, &c) in c_p.iter().enumerate() {
                match num(*line, rec, c)? {
                    Some(v) => p[k] = v,
                    None => all = false,
                }
            }
            let row = Row {
                line: *line,
                code: t.str(rec, c_code).to_string(),
                title: t.str(rec, c_title).to_string(),
                jobs: num(*line, rec, c_emp)?,
                mean: num(*line, rec, c_mean)?,
                pct: all.then_some(p),
            };
            match t.str(rec, c_group) {
                "total" => total = Some(row),
                "major" => majors.push(row),
                "detailed" => detailed.push(row),
                _ => {} // minor / broad groups are not used
            }
        }
        let whole = |r: &Row, what: &str| -> Result<(f64, f64, [f64; 5])> {
            match (r.jobs, r.mean, r.pct) {
                (Some(j), Some(m), Some(p)) => Ok((j, m, p)),
                _ => Err(t.err(
                    r.line,
                    c_emp,
                    format!(
                        "{what} row `{}` needs jobs, h_mean and the five hourly percentiles",
                        r.code
                    ),
                )),
            }
        };
        let total = total.ok_or_else(|| MarketError::Csv {
            file: name.into(),
            line: 1,
            column: 0,
            message: "no all-occupations row (o_group = total)".into(),
        })?;
        let (total_jobs, total_mean, tp) = whole(&total, "all-occupations")?;
        let group_of = |code: &str| code.get(..2).unwrap_or("").to_string();
        let mut components = Vec::new();
        let mut own_jobs = std::collections::HashMap::<String, f64>::new();
        for r in &detailed {
            if let (Some(jobs), Some(p)) = (r.jobs, r.pct) {
                if jobs <= 0.0 {
                    continue;
                }
                let c = WageComponent::new(
                    &r.code,
                    &r.title,
                    jobs,
                    ComponentSource::Occupation,
                    p,
                    r.mean,
                )
                .map_err(|e| t.err(r.line, c_p[0], e.to_string()))?;
                components.push(c);
                *own_jobs.entry(group_of(&r.code)).or_default() += jobs;
            }
        }
        for g in &majors {
            let key = group_of(&g.code);
            let (jobs, mean, p) = whole(g, "major-group")?;
            let rest = jobs - own_jobs.get(&key).copied().unwrap_or(0.0);
            if rest > 0.0 {
                let c = WageComponent::new(
                    &g.code,
                    &g.title,
                    rest,
                    ComponentSource::MajorGroup,
                    p,
                    Some(mean),
                )
                .map_err(|e| t.err(g.line, c_p[0], e.to_string()))?;
                components.push(c);
            }
        }
        // detailed occupations of a group without a major row cannot borrow a group law
        if let Some(r) = detailed.iter().find(|r| {
            r.pct.is_none()
                && r.jobs.is_some()
                && !majors
                    .iter()
                    .any(|g| group_of(&g.code) == group_of(&r.code))
        }) {
            return Err(t.err(
                r.line,
                c_p[0],
                format!(
                    "occupation `{}` has no hourly percentiles and no major-group row",
                    r.code
                ),
            ));
        }
        WageLaw::from_components(
            components,
            WageStats {
                mean: total_mean,
                p10: tp[0],
                p25: tp[1],
                median: tp[2],
                p75: tp[3],
                p90: tp[4],
            },
            total_jobs,
        )
        .map_err(|e| MarketError::Csv {
            file: name.into(),
            line: 1,
            column: 0,
            message: e.to_string(),
        })
    }

    /// A mixture of given components (weights = their `jobs`).
    pub fn from_components(
        components: Vec<WageComponent>,
        published_total: WageStats,
        published_total_jobs: f64,
    ) -> Result<WageLaw> {
        let index = WeightedIndex::new(components.iter().map(|c| c.jobs))
            .map_err(|e| MarketError::InvalidParameter(format!("wage mixture weights: {e}")))?;
        Ok(WageLaw {
            components,
            published_total,
            published_total_jobs,
            index,
        })
    }

    /// Sum of the component weights (jobs).
    pub fn jobs(&self) -> f64 {
        self.components.iter().map(|c| c.jobs).sum()
    }

    /// Mean wage of the mixture [$/h].
    pub fn mean(&self) -> f64 {
        self.components
            .iter()
            .map(|c| c.jobs * c.mean())
            .sum::<f64>()
            / self.jobs()
    }

    /// P(wage <= w) under the mixture.
    pub fn cdf(&self, w: f64) -> f64 {
        self.components
            .iter()
            .map(|c| c.jobs * c.cdf(w))
            .sum::<f64>()
            / self.jobs()
    }

    /// Smallest w with cdf(w) >= p (relative precision 1e-12), for p in (0, 1).
    pub fn quantile(&self, p: f64) -> f64 {
        let (mut lo, mut hi) = (1e-3_f64, 1e5_f64);
        for _ in 0..200 {
            let mid = (lo * hi).sqrt();
            if self.cdf(mid) >= p {
                hi = mid;
            } else {
                lo = mid;
            }
            if hi / lo - 1.0 < 1e-12 {
                break;
            }
        }
        hi
    }

    /// Exact mean and percentiles of the mixture.
    pub fn stats(&self) -> WageStats {
        WageStats {
            mean: self.mean(),
            p10: self.quantile(0.10),
            p25: self.quantile(0.25),
            median: self.quantile(0.50),
            p75: self.quantile(0.75),
            p90: self.quantile(0.90),
        }
    }

    /// Draw one hourly wage: a component ∝ jobs, then z ~ N(0, 1) (two draws from `rng`).
    pub fn sample<R: Rng + ?Sized>(&self, rng: &mut R) -> f64 {
        let c = &self.components[self.index.sample(rng)];
        let z: f64 = rng.sample(rand_distr::StandardNormal);
        c.wage_at(z)
    }
}
