//! The wage laws: the NYC mixture against the BLS all-occupations row, and the research's law
//! kept unchanged under `Wages::Reference`.

use market_sim::population::MIN_SALARY_USD_H;
use market_sim::wages::{ComponentSource, WageComponent, WageLaw, KNOT_Z};
use market_sim::{
    data, draw_salaries, wage_report, Population, SampleOptions, Scenario, WageStats, Wages,
};

/// The BLS all-occupations row, New York metro, May 2025.
const BLS: WageStats = WageStats {
    mean: 41.50,
    p10: 17.37,
    p25: 20.46,
    median: 29.53,
    p75: 49.76,
    p90: 79.84,
};

/// Mean and median within 3 %, P10/P25/P75/P90 within 5 %.
fn assert_fit(s: &WageStats, what: &str) {
    let r = s.relative_to(&BLS);
    for (k, v) in r.entries() {
        let tol = if k == "mean" || k == "median" {
            0.03
        } else {
            0.05
        };
        assert!(
            v.abs() <= tol,
            "{what}: {k} off by {:+.2} % (got {s:?})",
            100.0 * v
        );
    }
}

#[test]
fn embedded_file_gives_the_published_total_row() {
    let law = WageLaw::nyc();
    assert_eq!(law.published_total, BLS);
    assert_eq!(law.published_total_jobs, 9_492_000.0);
    // weights: the 22 major groups' jobs
    assert_eq!(law.jobs(), 9_492_010.0);
    let own = law
        .components
        .iter()
        .filter(|c| c.source == ComponentSource::Occupation)
        .count();
    let groups = law.components.len() - own;
    // 3 groups (15, 23, 31) have all their jobs in own-law occupations
    assert_eq!(
        (own, groups),
        (678, 19),
        "occupations with own law, group remainders"
    );
    let unmatched: Vec<&str> = law
        .components
        .iter()
        .filter(|c| !c.mean_matched)
        .map(|c| c.occ_code.as_str())
        .collect();
    println!(
        "{} components whose mean is not matched: {unmatched:?}",
        unmatched.len()
    );
    assert_eq!(unmatched.len(), 30);
    // every own-law component with a mean matches it unless a flat top already overshoots
    for c in &law.components {
        if c.mean_matched {
            let m = c.published_mean_usd_h.unwrap();
            assert!((c.mean() - m).abs() < 1e-6 * m, "{c:?}");
        } else if let Some(m) = c.published_mean_usd_h {
            assert_eq!(c.upper_tail_slope, 0.0, "{c:?}");
            assert!(c.mean() > m, "{c:?}");
        }
    }
}

#[test]
fn exact_mixture_matches_the_bls_row() {
    let s = WageLaw::nyc().stats();
    println!(
        "exact NYC law: {s:?}\nrelative to BLS: {:?}",
        s.relative_to(&BLS)
    );
    assert_fit(&s, "exact law");
    // the components pass through their percentiles
    let c = &WageLaw::nyc().components[0];
    for (k, z) in KNOT_Z.iter().enumerate() {
        assert!((c.wage_at(*z) - c.percentiles_usd_h[k]).abs() < 1e-9);
        assert!((c.cdf(c.percentiles_usd_h[k]) - [0.1, 0.25, 0.5, 0.75, 0.9][k]).abs() < 1e-6);
    }
}

#[test]
fn default_population_wages_match_the_bls_row() {
    // the default options: NYC wages, 10,000 persons, seed 42
    let o = SampleOptions::default();
    assert_eq!((o.wages, o.n_drawn, o.seed), (Wages::Nyc, 10_000, 42));
    let r = wage_report(&o);
    println!("sampled NYC wages, n = 10,000, seed 42: {r:?}");
    assert_fit(&r.wage_usd_h, "sample seed 42");
    // a few other seeds too
    for seed in [1, 7, 2026] {
        let r = wage_report(&SampleOptions {
            seed,
            ..SampleOptions::default()
        });
        assert_fit(&r.wage_usd_h, &format!("sample seed {seed}"));
    }
    // the filter keeps the persons above 15 $/h, and the population is those persons
    let s = draw_salaries(&o);
    let p = Population::sample(10_000, 42, Scenario::S1);
    let kept: Vec<f64> = s
        .iter()
        .copied()
        .filter(|&w| w > MIN_SALARY_USD_H)
        .collect();
    assert_eq!(r.kept_above_min_wage, kept.len());
    assert_eq!(p.len(), kept.len());
    assert!(p
        .persons
        .iter()
        .zip(&kept)
        .all(|(a, &b)| a.salary_usd_h == b));
    // exact share above 15 $/h vs the sample
    let share = 1.0 - WageLaw::nyc().cdf(MIN_SALARY_USD_H);
    assert!(
        (kept.len() as f64 / 10_000.0 - share).abs() < 0.005,
        "{share}"
    );
}

#[test]
fn reference_wages_are_the_old_law_unchanged() {
    // The research's sampler, written out as it was before the wage choice existed.
    fn old_salaries(n: usize, seed: u64, spread: bool) -> Vec<f64> {
        use rand::distr::weighted::WeightedIndex;
        use rand::distr::Distribution;
        use rand::{Rng, SeedableRng};
        let bins = data::salary_bins();
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let widx = WeightedIndex::new(bins.iter().map(|b| b.weight)).unwrap();
        (0..n)
            .map(|_| {
                let b = &bins[widx.sample(&mut rng)];
                match (spread, b.annual_upper_usd) {
                    (true, Some(hi)) if hi > b.annual_lower_usd => {
                        rng.random_range(b.annual_lower_usd..hi) / data::HOURS_PER_YEAR
                    }
                    _ => b.hour_salary_usd,
                }
            })
            .collect()
    }
    for spread in [false, true] {
        let o = SampleOptions {
            n_drawn: 10_000,
            seed: 42,
            salary_spread: spread,
            wages: Wages::Reference,
            ..SampleOptions::default()
        };
        assert_eq!(draw_salaries(&o), old_salaries(10_000, 42, spread));
    }
    // whole populations: identical to the explicit reference sampler, different from NYC
    let a = Population::sample_wages(10_000, 42, Scenario::S2, Wages::Reference);
    let b = Population::sample_with(
        &SampleOptions {
            wages: Wages::Reference,
            ..SampleOptions::default()
        },
        Scenario::S2,
    );
    assert_eq!(a, b);
    let old: Vec<f64> = old_salaries(10_000, 42, false)
        .into_iter()
        .filter(|&w| w > 15.0)
        .collect();
    assert_eq!(a.len(), old.len());
    assert!(a
        .persons
        .iter()
        .zip(&old)
        .all(|(p, &w)| p.salary_usd_h == w));
    // the research's kept share (80.65 % of the bins' mass is above 15 $/h)
    let r = wage_report(&SampleOptions {
        wages: Wages::Reference,
        ..SampleOptions::default()
    });
    assert!(
        (r.kept_above_min_wage as f64 / 1e4 - 0.8065).abs() < 0.01,
        "{r:?}"
    );
    // routes and urgencies do not depend on the wage law's draws' values, but NYC draws two
    // numbers per salary, so the streams differ after the salaries
    let n = Population::sample_wages(10_000, 42, Scenario::S2, Wages::Nyc);
    assert_ne!(n.persons[0].salary_usd_h, a.persons[0].salary_usd_h);
}

#[test]
fn names_and_parsing() {
    assert_eq!(Wages::default(), Wages::Nyc);
    for w in Wages::ALL {
        assert_eq!(w.name().parse::<Wages>().unwrap(), w);
        assert_eq!(serde_json::to_value(w).unwrap(), w.name());
    }
    assert!("paris".parse::<Wages>().is_err());
}

#[test]
fn oews_parser_group_fallback_and_errors() {
    let h = "occ_code,occ_title,o_group,tot_emp,h_mean,h_pct10,h_pct25,h_median,h_pct75,h_pct90\n";
    let total = "00-0000,All,total,300,30,12,15,20,30,50\n";
    let group = "11-0000,Group,major,300,30,12,15,20,30,50\n";
    // one own-law occupation (100 jobs), one annual-only (`*`: takes the group law), one
    // without employment (left to the group remainder)
    let csv = format!(
        "{h}{total}{group}11-1011,A,detailed,100,25,10,12,20,30,40\n11-1021,B,detailed,150,*,*,*,*,*,*\n11-1031,C,detailed,**,40,20,30,40,50,60\n"
    );
    let law = WageLaw::from_oews_reader(csv.as_bytes(), "t.csv").unwrap();
    assert_eq!(law.components.len(), 2);
    assert_eq!(law.components[0].source, ComponentSource::Occupation);
    assert_eq!(law.components[1].source, ComponentSource::MajorGroup);
    assert_eq!(
        (law.components[0].jobs, law.components[1].jobs),
        (100.0, 200.0)
    );
    assert!((law.components[0].mean() - 25.0).abs() < 1e-6);
    // decreasing percentiles are an error naming the file and line
    let bad = format!("{h}{total}{group}11-1011,A,detailed,100,25,10,12,20,18,40\n");
    let e = WageLaw::from_oews_reader(bad.as_bytes(), "t.csv").unwrap_err();
    assert!(e.to_string().starts_with("t.csv:4:"), "{e}");
    let bad = format!("{h}{group}");
    assert!(WageLaw::from_oews_reader(bad.as_bytes(), "t.csv").is_err());
    // a lone component through log-normal percentiles is that log-normal
    let (mu, sigma) = (3.0_f64, 0.5_f64);
    let p = KNOT_Z.map(|z| (mu + sigma * z).exp());
    let c = WageComponent::new("x", "x", 1.0, ComponentSource::Occupation, p, None).unwrap();
    assert!((c.mean() - (mu + sigma * sigma / 2.0).exp()).abs() < 1e-5);
    assert!(
        (c.upper_tail_slope - sigma).abs() < 1e-12 && (c.lower_tail_slope - sigma).abs() < 1e-12
    );
}

#[test]
fn reference_wages_reproduce_the_pre_nyc_optimum() {
    // Figures printed by `market_sim optimize --flow 250 --scenario 1` (and --flow 100) built from
    // the commit before the wage choice (264f9eb), when the research's law was the only one.
    let t = market_sim::DelayTable::sample();
    let pop = Population::sample_wages(10_000, 42, Scenario::S1, Wages::Reference);
    assert_eq!(pop.len(), 8098);
    let pol = market_sim::Policy::default();
    let d = market_sim::decide(&t, &pop, 250.0, 3000.0, &pol).unwrap();
    assert_eq!((d.gamma, d.tau), (0.2, 0.6));
    assert_eq!(d.price_usd, 0.7245712118485031);
    let d = market_sim::decide(&t, &pop, 100.0, 1200.0, &pol).unwrap();
    assert_eq!((d.gamma, d.tau), (0.3, 0.8));
    assert_eq!(d.price_usd, 0.23053267538091385);
    // the NYC default prices lower (lower wages of the persons kept)
    let nyc = Population::sample(10_000, 42, Scenario::S1);
    let d = market_sim::decide(&t, &nyc, 250.0, 3000.0, &pol).unwrap();
    assert!(d.price_usd < 0.7245712118485031, "{d:?}");
}
