//! `market_sim` CLI: a thin wrapper over the library. Every sub-command takes `--format json|table`.
//! Exit code 2 on bad input (malformed files, impossible parameters).

use clap::{Args, Parser, Subcommand, ValueEnum};
use market_sim::day::{self, MANHATTAN_ZONES};
use market_sim::paper::{self, PAPER_PEAK_FLOW};
use market_sim::{
    data, DelayCell, DelayTable, MarketError, Policy, Population, SampleOptions, Scenario, WageLaw,
    Wages,
};
use serde_json::{json, Value};
use std::path::PathBuf;
use std::time::Instant;

#[derive(Parser)]
#[command(
    name = "market_sim",
    version,
    about = "Priority Pass market model: prices, gamma, rebates, welfare"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Clone, Copy, ValueEnum, PartialEq)]
enum Format {
    Json,
    Table,
}

/// `--wages`: the wage law of a sampled population.
#[derive(Clone, Copy, ValueEnum, PartialEq)]
enum WagesArg {
    /// New York metro wages of jobs (BLS OEWS May 2025)
    Nyc,
    /// The research's salary_distribution.csv (US household income / 1892 h)
    Reference,
}

impl From<WagesArg> for Wages {
    fn from(w: WagesArg) -> Wages {
        match w {
            WagesArg::Nyc => Wages::Nyc,
            WagesArg::Reference => Wages::Reference,
        }
    }
}

#[derive(Args, Clone)]
struct Common {
    /// Delay table CSV (grid_sim sweep format); default: the embedded reference sample (flows 100, 250)
    #[arg(long, value_name = "FILE")]
    delay_table: Option<PathBuf>,
    /// Population CSV (salary_usd_h,route,distance_m,urgency_s1,urgency_s2,urgency_s3) instead of sampling
    #[arg(long, value_name = "FILE")]
    population: Option<PathBuf>,
    /// Persons drawn before the > 15 $/h filter when sampling
    #[arg(long, default_value_t = 10_000)]
    n: usize,
    /// Seed of the population sampler
    #[arg(long, default_value_t = 42)]
    seed: u64,
    /// Wage law of the sampled population [default: nyc; reference with --paper-compat and paper-table]
    #[arg(long, value_enum, conflicts_with = "population")]
    wages: Option<WagesArg>,
    /// --wages reference: spread salaries uniformly inside their income bin
    #[arg(long)]
    salary_spread: bool,
    /// Output format
    #[arg(long, value_enum, default_value_t = Format::Table)]
    format: Format,
    /// Compute the delay table on the fly with grid_sim instead of reading a CSV
    #[arg(long, conflicts_with = "delay_table")]
    grid_sim: bool,
    /// --grid-sim: flows to simulate, comma list [veh/h per entrance] (default: --flow, or 100,250)
    #[arg(long, value_delimiter = ',')]
    sim_flows: Vec<f64>,
    /// --grid-sim: gammas (default: the reference's 12 values)
    #[arg(long, value_delimiter = ',')]
    sim_gammas: Vec<f64>,
    /// --grid-sim: taus (default: the reference's 11 values)
    #[arg(long, value_delimiter = ',')]
    sim_taus: Vec<f64>,
    /// --grid-sim: seeds per cell (1..=N)
    #[arg(long, default_value_t = 3)]
    sim_seeds: u64,
    /// --grid-sim: traffic rules, paper | reference
    #[arg(long, default_value = "paper")]
    sim_rules: String,
    /// --grid-sim: recording window [s] (default: grid_sim's)
    #[arg(long)]
    sim_duration: Option<f64>,
    /// --grid-sim: warm-up [s] (default: grid_sim's)
    #[arg(long)]
    sim_warmup: Option<f64>,
    /// Also write the delay table used to this CSV file
    #[arg(long, value_name = "FILE")]
    save_delay_table: Option<PathBuf>,
}

#[derive(Args, Clone)]
struct PolicyArgs {
    /// Share of the revenue kept by the city, in [0, 1]
    #[arg(long, default_value_t = 0.0)]
    city_share: f64,
    /// Constraint: cap on the non-entitled delay increase over the benchmark [%]
    #[arg(long, value_name = "PCT")]
    max_npp_increase_pct: Option<f64>,
    /// Constraint: every buyer better off than under the benchmark after paying
    #[arg(long)]
    buyers_better_off: bool,
    /// Non-wrapping smoothing passes used only to choose (gamma, tau)
    #[arg(long, default_value_t = 0)]
    smoothing_passes: u32,
}

#[derive(Subcommand)]
enum Cmd {
    /// Price -> share-buying curve, and clearing prices at the table's gammas, for one cell row
    Demand(DemandArgs),
    /// Best (gamma, tau) for one flow; --grid prints the whole gamma x tau benefit grid
    Optimize(OptimizeArgs),
    /// 24-hour schedule for one zone or Manhattan
    Day(DayArgs),
    /// The research's headline table (--paper-compat) beside the consistent accounting
    PaperTable(PaperTableArgs),
    /// Wages of a sampled population before the > 15 $/h filter (mean, percentiles, persons kept)
    Population(PopulationArgs),
    /// Time the full optimization (3 scenarios x 11 flows x 132 cells) on one core
    Bench(BenchArgs),
}

// The options of each sub-command (its help text is the doc comment of its `Cmd` variant).

#[derive(Args)]
struct DemandArgs {
    #[arg(long)]
    flow: f64,
    #[arg(long)]
    tau: f64,
    #[arg(long, default_value_t = 1)]
    scenario: u8,
    /// Highest price of the grid [$]
    #[arg(long, default_value_t = 0.99)]
    price_max: f64,
    /// Step of the price grid [$]
    #[arg(long, default_value_t = 0.01)]
    price_step: f64,
    #[command(flatten)]
    common: Common,
}

#[derive(Args)]
struct OptimizeArgs {
    #[arg(long)]
    flow: f64,
    #[arg(long, default_value_t = 1)]
    scenario: u8,
    /// Trips per hour through the zone (default 12 x flow)
    #[arg(long)]
    trips_per_h: Option<f64>,
    /// Fix tau
    #[arg(long)]
    tau: Option<f64>,
    /// Fix gamma (0 = sell nothing)
    #[arg(long)]
    gamma: Option<f64>,
    #[arg(long)]
    grid: bool,
    /// The reference's procedure (mis-scaled C_r, wrap-around in-place smoothing, first argmax)
    #[arg(long)]
    paper_compat: bool,
    /// Sell an express tier (level 2) of this share of the trips beside the standard share gamma:
    /// both tiers are priced together from a grid_sim run with both levels (see `tiers`)
    #[arg(long, value_name = "SHARE")]
    express_share: Option<f64>,
    /// Bid weight of the express tier's vehicles (the standard tier's is 1)
    #[arg(long, default_value_t = 2.0, value_name = "W")]
    express_weight: f64,
    /// Seeds 1..=N of the grid_sim runs behind the express tier's delays
    #[arg(long, default_value_t = 3)]
    express_seeds: u64,
    #[command(flatten)]
    policy: PolicyArgs,
    #[command(flatten)]
    common: Common,
}

#[derive(Args)]
struct DayArgs {
    #[arg(long, default_value_t = 1)]
    scenario: u8,
    #[arg(long, default_value_t = 350.0)]
    peak_flow: f64,
    /// Demand pattern CSV (hour,demand_index); default: the research's pattern
    #[arg(long, value_name = "FILE")]
    pattern: Option<PathBuf>,
    /// Number of zones (1 = one 3x3 block)
    #[arg(long, default_value_t = 1)]
    zones: u32,
    /// Manhattan: 318 zones
    #[arg(long)]
    manhattan: bool,
    /// The reference's Fig. 6 price/revenue day (nearest grid flow, smoothed prices, snapshot users)
    #[arg(long)]
    paper_compat: bool,
    /// Vehicles-on-road CSV for --paper-compat (default: the reference's 24-h run)
    #[arg(long, value_name = "FILE")]
    vehicles: Option<PathBuf>,
    #[command(flatten)]
    policy: PolicyArgs,
    #[command(flatten)]
    common: Common,
}

#[derive(Args)]
struct PaperTableArgs {
    #[arg(long, value_name = "FILE")]
    pattern: Option<PathBuf>,
    #[arg(long, value_name = "FILE")]
    vehicles: Option<PathBuf>,
    #[arg(long, default_value_t = PAPER_PEAK_FLOW)]
    peak_flow: f64,
    #[command(flatten)]
    policy: PolicyArgs,
    #[command(flatten)]
    common: Common,
}

#[derive(Args)]
struct PopulationArgs {
    /// Wage law
    #[arg(long, value_enum, default_value_t = WagesArg::Nyc)]
    wages: WagesArg,
    /// Persons drawn
    #[arg(long, default_value_t = 10_000)]
    n: usize,
    /// Seed of the population sampler
    #[arg(long, default_value_t = 42)]
    seed: u64,
    /// --wages reference: spread salaries uniformly inside their income bin
    #[arg(long)]
    salary_spread: bool,
    /// Output format
    #[arg(long, value_enum, default_value_t = Format::Table)]
    format: Format,
}

#[derive(Args)]
struct BenchArgs {
    /// Repetitions (the best is reported)
    #[arg(long, default_value_t = 5)]
    repeat: usize,
    #[command(flatten)]
    common: Common,
}

fn scenario(n: u8) -> Result<Scenario, MarketError> {
    Scenario::from_number(n).ok_or_else(|| {
        MarketError::InvalidParameter(format!("scenario must be 1, 2 or 3, got {n}"))
    })
}

/// The delay table: `--delay-table FILE`, `--grid-sim` (simulated now), or the embedded sample.
/// `default_flows` are simulated when `--sim-flows` is not given.
fn load_table(c: &Common, default_flows: &[f64]) -> Result<DelayTable, MarketError> {
    let t = if c.grid_sim {
        let mut o = market_sim::sim::SimTableOptions::default();
        if !c.sim_flows.is_empty() {
            o.flows = c.sim_flows.clone();
        } else if !default_flows.is_empty() {
            o.flows = default_flows.to_vec();
        }
        if !c.sim_gammas.is_empty() {
            o.gammas = c.sim_gammas.clone();
        }
        if !c.sim_taus.is_empty() {
            o.taus = c.sim_taus.clone();
        }
        o.seeds = c.sim_seeds;
        o.base.rules = match c.sim_rules.as_str() {
            "paper" => grid_sim::Rules::Paper,
            "reference" => grid_sim::Rules::Reference,
            other => {
                return Err(MarketError::InvalidParameter(format!(
                    "--sim-rules must be paper or reference, got {other}"
                )))
            }
        };
        if let Some(d) = c.sim_duration {
            o.base.duration_s = d;
        }
        if let Some(w) = c.sim_warmup {
            o.base.warmup_s = w;
        }
        let t0 = Instant::now();
        let t = market_sim::sim::simulate_table(&o)?;
        eprintln!(
            "market_sim: simulated delay table with grid_sim: {} flows x {} cells x {} seeds in {:.1} s",
            o.flows.len(),
            o.gammas.len() * o.taus.len() + 1,
            o.seeds,
            t0.elapsed().as_secs_f64()
        );
        t
    } else {
        match &c.delay_table {
            Some(p) => DelayTable::from_csv_path(p)?,
            None => DelayTable::sample(),
        }
    };
    if let Some(p) = &c.save_delay_table {
        let f = std::fs::File::create(p).map_err(|e| MarketError::Io {
            file: p.display().to_string(),
            message: e.to_string(),
        })?;
        t.write_csv(std::io::BufWriter::new(f))
            .map_err(|e| MarketError::Io {
                file: p.display().to_string(),
                message: e.to_string(),
            })?;
    }
    Ok(t)
}

/// The wage law of the sampled population: `--wages`, else `reference` in the reference's own
/// procedures (`paper`: --paper-compat, paper-table) and `nyc` otherwise.
fn wages_of(c: &Common, paper: bool) -> Wages {
    match c.wages {
        Some(w) => w.into(),
        None if paper => Wages::Reference,
        None => Wages::default(),
    }
}

/// The `"wages"` field of the JSON outputs: the law's name, or `"file"` for `--population FILE`.
fn wages_label(c: &Common, w: Wages) -> &'static str {
    if c.population.is_some() {
        "file"
    } else {
        w.name()
    }
}

fn check_spread(salary_spread: bool, w: Wages) -> Result<(), MarketError> {
    if salary_spread && w != Wages::Reference {
        return Err(MarketError::InvalidParameter(
            "--salary-spread spreads the research's income bins: it needs --wages reference".into(),
        ));
    }
    Ok(())
}

fn load_pop(c: &Common, s: Scenario, wages: Wages) -> Result<Population, MarketError> {
    let p = match &c.population {
        Some(path) => Population::from_csv_path(path, s)?,
        None => {
            check_spread(c.salary_spread, wages)?;
            Population::sample_with(
                &SampleOptions {
                    n_drawn: c.n,
                    seed: c.seed,
                    salary_spread: c.salary_spread,
                    wages,
                    ..SampleOptions::default()
                },
                s,
            )
        }
    };
    p.check_nonempty()?;
    Ok(p)
}

fn load_pattern(p: &Option<PathBuf>) -> Result<[f64; 24], MarketError> {
    match p {
        Some(path) => {
            let f = market_sim::csvutil::open_file(path)?;
            data::parse_demand_pattern(std::io::BufReader::new(f), &path.display().to_string())
        }
        None => Ok(day::demand_profile()),
    }
}

fn load_vehicles(p: &Option<PathBuf>) -> Result<Vec<(f64, f64, f64)>, MarketError> {
    match p {
        Some(path) => {
            let f = market_sim::csvutil::open_file(path)?;
            data::parse_vehicles_on_road(std::io::BufReader::new(f), &path.display().to_string())
        }
        None => data::parse_vehicles_on_road(
            data::VEHICLES_ON_ROAD_CSV.as_bytes(),
            "daily_vehicles_on_road_300s.csv",
        ),
    }
}

fn policy(s: Scenario, a: &PolicyArgs) -> Policy {
    Policy {
        scenario: s,
        city_share: a.city_share,
        max_non_entitled_delay_increase_pct: a.max_npp_increase_pct,
        buyers_better_off: a.buyers_better_off,
        smoothing_passes: a.smoothing_passes,
        ..Policy::default()
    }
}

fn check_flow(flow: f64) -> Result<(), MarketError> {
    if !(flow.is_finite() && flow > 0.0) {
        return Err(MarketError::InvalidParameter(format!(
            "flow must be > 0 veh/h, got {flow}"
        )));
    }
    Ok(())
}

/// Render rows of JSON objects as an aligned text table with the given columns.
fn table(rows: &[Value], cols: &[&str]) -> String {
    let cell = |v: &Value| match v {
        Value::Number(n) => {
            let f = n.as_f64().unwrap_or(0.0);
            if n.is_i64() || n.is_u64() {
                format!("{n}")
            } else if f.abs() >= 1000.0 {
                format!("{f:.1}")
            } else {
                format!("{f:.4}")
            }
        }
        Value::Null => "-".into(),
        Value::Bool(b) => b.to_string(),
        Value::String(s) => s.clone(),
        other => other.to_string(),
    };
    let body: Vec<Vec<String>> = rows
        .iter()
        .map(|r| cols.iter().map(|c| cell(&r[*c])).collect())
        .collect();
    let mut w: Vec<usize> = cols.iter().map(|c| c.len()).collect();
    for r in &body {
        for (i, s) in r.iter().enumerate() {
            w[i] = w[i].max(s.len());
        }
    }
    let mut out = String::new();
    let line = |cells: Vec<String>, out: &mut String| {
        let s: Vec<String> = cells
            .iter()
            .enumerate()
            .map(|(i, c)| format!("{:>w$}", c, w = w[i]))
            .collect();
        out.push_str(s.join("  ").trim_end());
        out.push('\n');
    };
    line(cols.iter().map(|s| s.to_string()).collect(), &mut out);
    for r in body {
        line(r, &mut out);
    }
    out
}

fn kv(v: &Value) -> String {
    let mut out = String::new();
    if let Value::Object(m) = v {
        let w = m.keys().map(|k| k.len()).max().unwrap_or(0);
        for (k, val) in m {
            if val.is_object() || val.is_array() {
                continue;
            }
            let s = match val {
                Value::Number(n) if !(n.is_i64() || n.is_u64()) => {
                    format!("{:.6}", n.as_f64().unwrap())
                }
                Value::Null => "-".into(),
                Value::String(s) => s.clone(),
                other => other.to_string(),
            };
            out.push_str(&format!("{k:<w$}  {s}\n"));
        }
    }
    out
}

fn emit(format: Format, v: &Value, text: impl FnOnce() -> String) {
    match format {
        Format::Json => println!("{}", serde_json::to_string_pretty(v).expect("json")),
        Format::Table => print!("{}", text()),
    }
}

/// The delay table and population a model command works on (see `load_inputs`).
struct Inputs {
    table: DelayTable,
    pop: Population,
    /// The `"wages"` label of the outputs (see `wages_label`).
    wages: &'static str,
}

/// What `demand`, `optimize` and `day` load first, in this order (so the first error reported
/// is the same for all): scenario number `sn`, the delay table (`default_flows` as in
/// `load_table`), the population, whose wage law is the reference's by default when `paper`.
fn load_inputs(
    c: &Common,
    sn: u8,
    default_flows: &[f64],
    paper: bool,
) -> Result<(Scenario, Inputs), MarketError> {
    let s = scenario(sn)?;
    let table = load_table(c, default_flows)?;
    let wages = wages_of(c, paper);
    let pop = load_pop(c, s, wages)?;
    let wages = wages_label(c, wages);
    Ok((s, Inputs { table, pop, wages }))
}

/// The rows of a JSON array field of `v` as an aligned text table.
fn table_of(v: &Value, field: &str, cols: &[&str]) -> String {
    table(v[field].as_array().unwrap(), cols)
}

fn run(cli: Cli) -> Result<(), MarketError> {
    match cli.cmd {
        Cmd::Demand(a) => demand(&a),
        Cmd::Optimize(a) => optimize(&a),
        Cmd::Day(a) => day_cmd(&a),
        Cmd::PaperTable(a) => paper_table(&a),
        Cmd::Population(a) => population(&a),
        Cmd::Bench(a) => bench(&a),
    }
}

/// The `--price-max` / `--price-step` grid of `demand`: 0, step, 2 step, ... up to max.
fn price_grid(price_max: f64, price_step: f64) -> Result<Vec<f64>, MarketError> {
    if !(price_step > 0.0 && price_max >= 0.0) {
        return Err(MarketError::InvalidParameter(
            "price grid needs --price-step > 0 and --price-max >= 0".into(),
        ));
    }
    let n_steps = (price_max / price_step + 1e-9).floor() as usize;
    Ok((0..=n_steps).map(|i| i as f64 * price_step).collect())
}

/// `demand` at one gamma of the table: the clearing-price row, the demand curve, the cell.
fn demand_at(
    inp: &Inputs,
    flow: f64,
    tau: f64,
    g: f64,
    prices: &[f64],
) -> Result<(Value, Value, DelayCell), MarketError> {
    let t = &inp.table;
    let c = t.cell(flow, g, tau).ok_or_else(|| {
        MarketError::MissingData(format!(
            "no delay data at flow {flow}, gamma {g}, tau {tau} (tau must be one of {:?})",
            t.taus()
        ))
    })?;
    let w = market_sim::market::wtps_for_cell(&inp.pop, &c);
    let p = market_sim::clearing_price(&w, g)?;
    let row = json!({"gamma": g, "price_usd": p, "buyers": market_sim::buyers(&w, p), "share_buying": market_sim::buyers(&w, p) as f64 / w.len() as f64,
        "d_pp_s_per_km": c.d_pp_s_per_km, "d_npp_s_per_km": c.d_npp_s_per_km});
    // the demand curve depends on gamma through the delays: give one per gamma
    let pts: Vec<Value> = market_sim::demand_curve(&w, prices)
        .into_iter()
        .map(|(p, sh)| json!({"price_usd": p, "share_buying": sh}))
        .collect();
    Ok((row, json!({"gamma": g, "points": pts}), c))
}

/// `market_sim demand`.
fn demand(a: &DemandArgs) -> Result<(), MarketError> {
    check_flow(a.flow)?;
    let prices = price_grid(a.price_max, a.price_step)?;
    let (_, inp) = load_inputs(&a.common, a.scenario, &[a.flow], false)?;
    let (mut clearing, mut curves) = (Vec::new(), Vec::new());
    let mut delays = Value::Null;
    for &g in inp.table.gammas() {
        let (row, curve, c) = demand_at(&inp, a.flow, a.tau, g, &prices)?;
        if curves.is_empty() {
            delays = json!({"d_benchmark_s_per_km": c.d_benchmark_s_per_km});
        }
        clearing.push(row);
        curves.push(curve);
    }
    let curves = if curves.is_empty() {
        Value::Null
    } else {
        Value::Array(curves)
    };
    let v = json!({"scenario": a.scenario, "flow_veh_h": a.flow, "tau": a.tau, "wages": inp.wages, "persons": inp.pop.len(), "benchmark": delays,
        "clearing_prices": clearing, "demand_curves": curves});
    emit(a.common.format, &v, || demand_text(a, &inp, &v, &prices));
    Ok(())
}

fn demand_text(a: &DemandArgs, inp: &Inputs, v: &Value, prices: &[f64]) -> String {
    let (sn, flow, tau, wl) = (a.scenario, a.flow, a.tau, inp.wages);
    let mut s = format!("scenario {sn}, flow {flow} veh/h, tau {tau}, wages {wl}, {} persons\n\nclearing price per gamma:\n", inp.pop.len());
    s += &table_of(
        v,
        "clearing_prices",
        &[
            "gamma",
            "price_usd",
            "buyers",
            "share_buying",
            "d_pp_s_per_km",
            "d_npp_s_per_km",
        ],
    );
    s += "\nshare buying at each price (columns: gamma of the delay cell):\n";
    let curves = v["demand_curves"].as_array().unwrap();
    let col = |c: &Value| format!("g={}", c["gamma"]);
    let rows: Vec<Value> = (0..prices.len())
        .map(|i| {
            let mut r = serde_json::Map::new();
            r.insert("price_usd".into(), json!(prices[i]));
            for c in curves {
                r.insert(col(c), c["points"][i]["share_buying"].clone());
            }
            Value::Object(r)
        })
        .collect();
    let cols: Vec<String> = std::iter::once("price_usd".to_string())
        .chain(curves.iter().map(col))
        .collect();
    let cols: Vec<&str> = cols.iter().map(String::as_str).collect();
    s += &table(&rows, &cols);
    s
}

/// `market_sim optimize`.
fn optimize(a: &OptimizeArgs) -> Result<(), MarketError> {
    check_flow(a.flow)?;
    let (s, inp) = load_inputs(&a.common, a.scenario, &[a.flow], a.paper_compat)?;
    if a.paper_compat {
        optimize_paper(a, &inp)
    } else {
        optimize_consistent(a, s, &inp)
    }
}

/// `optimize --paper-compat`.
fn optimize_paper(a: &OptimizeArgs, inp: &Inputs) -> Result<(), MarketError> {
    let m = paper::paper_matrices(&inp.table, &inp.pop, a.flow)?;
    let o = paper::paper_optimum_from(&m, a.scenario);
    let wl = inp.wages;
    let mut v = json!({"mode": "paper_compat", "wages": wl, "optimum": o});
    if a.grid {
        v["grid"] = json!(m);
    }
    emit(a.common.format, &v, || {
        let mut s = format!("PAPER-COMPAT optimum (C_r = c_r x passages/h x 19.47768, reference \"$/h\"; smoothed values), wages {wl}\n");
        s += &kv(&v["optimum"]);
        if a.grid {
            s += "\nraw grid (tau rows x gamma columns):\n";
            s += &paper_grid_text(&m);
        }
        s
    });
    Ok(())
}

/// The raw tau x gamma matrices of `optimize --paper-compat --grid` as a text table.
fn paper_grid_text(m: &paper::PaperMatrices) -> String {
    let rows: Vec<Value> = (0..m.taus.len() * m.gammas.len())
        .map(|k| json!({"tau": m.taus[k / m.gammas.len()], "gamma": m.gammas[k % m.gammas.len()], "price_usd": m.price_usd[k],
            "c_r_usd_per_trip": m.c_r_usd_per_trip[k], "c_r_system_paper_usd_per_h": m.c_r_system_paper_usd_per_h[k]}))
        .collect();
    table(
        &rows,
        &[
            "tau",
            "gamma",
            "price_usd",
            "c_r_usd_per_trip",
            "c_r_system_paper_usd_per_h",
        ],
    )
}

/// `optimize` without --paper-compat.
fn optimize_consistent(a: &OptimizeArgs, s: Scenario, inp: &Inputs) -> Result<(), MarketError> {
    let (t, pop, flow, wl) = (&inp.table, &inp.pop, a.flow, inp.wages);
    let trips = a.trips_per_h.unwrap_or(day::ENTRANCES_PER_ZONE * flow);
    let mut p = policy(s, &a.policy);
    p.tau = a.tau;
    p.target_gamma = a.gamma;
    let d = market_sim::decide(t, pop, flow, trips, &p)?;
    let mut v = json!({"mode": "consistent", "wages": wl, "decision": d});
    if a.grid {
        v["grid"] = json!(market_sim::benefit_grid(t, pop, flow, trips, &p)?);
    }
    if let Some(share) = a.express_share {
        v["tiers"] = express_tiers(a, share, pop, flow, trips, d.gamma, d.tau)?;
    }
    emit(a.common.format, &v, || {
        let mut s = format!("consistent optimum (benefit = c_r x trips/h), wages {wl}\n");
        s += &kv(&v["decision"]);
        s += &kv(&v["decision"]["settlement"]);
        if v.get("tiers").is_some() {
            s += "\ntiers (priced together; delays from grid_sim with both levels):\n";
            s += &table_of(
                &v,
                "tiers",
                &[
                    "level",
                    "name",
                    "share",
                    "weight",
                    "delay_s_per_km",
                    "saving_s_per_km",
                    "price_usd",
                    "price_cents",
                    "capacity",
                    "simulated_buyers",
                    "target_buyers",
                ],
            );
        }
        if a.grid {
            s += "\nbenefit grid:\n";
            s += &table_of(
                &v,
                "grid",
                &[
                    "tau",
                    "gamma",
                    "price_usd",
                    "c_r_usd_per_trip",
                    "benefit_usd_per_h",
                    "feasible",
                ],
            );
        }
        s
    });
    Ok(())
}

/// The two tiers of `optimize --express-share`: grid_sim simulates the chosen (flow, gamma, tau)
/// with the express share and weight on top (seeds 1..=express_seeds), and both tiers are priced
/// together ([`market_sim::tiers::price_two_tiers`]).
fn express_tiers(
    a: &OptimizeArgs,
    share: f64,
    pop: &market_sim::Population,
    flow: f64,
    trips: f64,
    gamma: f64,
    tau: f64,
) -> Result<Value, MarketError> {
    use market_sim::tiers;
    if a.paper_compat {
        return Err(MarketError::InvalidParameter(
            "--express-share is not part of --paper-compat".into(),
        ));
    }
    if gamma <= 0.0 {
        return Err(MarketError::InvalidParameter(
            "the optimum sells nothing (gamma 0): no tier to add express to".into(),
        ));
    }
    let seeds: Vec<u64> = (1..=a.express_seeds.max(1)).collect();
    let base = grid_sim::SimConfig::default();
    let row = tiers::simulate_tier_cell(&base, flow, gamma, tau, share, a.express_weight, &seeds)?;
    let cell = tiers::TierCell {
        d_npp_s_per_km: row.npp_median_delay_s_per_km,
        d_standard_s_per_km: row.standard_median_delay_s_per_km,
        d_express_s_per_km: row.express_median_delay_s_per_km,
    };
    let k = tiers::values_per_s_per_km(pop);
    let t = tiers::price_two_tiers(&k, &cell, gamma, share)?;
    let cap = |g: f64| ((g * trips) + 1e-9).floor() as u64;
    Ok(json!([
        {"level": 1, "name": "standard", "share": gamma, "weight": 1.0, "delay_s_per_km": cell.d_standard_s_per_km,
         "saving_s_per_km": t.standard_saving_s_per_km, "price_usd": t.standard_price_usd,
         "price_cents": market_sim::usd_to_cents_floor(t.standard_price_usd), "capacity": cap(gamma),
         "simulated_buyers": t.standard_buyers, "target_buyers": t.standard_target},
        {"level": 2, "name": "express", "share": share, "weight": a.express_weight, "delay_s_per_km": cell.d_express_s_per_km,
         "saving_s_per_km": t.express_saving_s_per_km, "price_usd": t.express_price_usd,
         "price_cents": market_sim::usd_to_cents_floor(t.express_price_usd), "capacity": cap(share),
         "simulated_buyers": t.express_buyers, "target_buyers": t.express_target,
         "non_entitled_delay_s_per_km": cell.d_npp_s_per_km},
    ]))
}

/// `market_sim day`.
fn day_cmd(a: &DayArgs) -> Result<(), MarketError> {
    let (s, inp) = load_inputs(&a.common, a.scenario, &[], a.paper_compat)?;
    let index = load_pattern(&a.pattern)?;
    if a.paper_compat {
        day_paper(a, &inp, &index)
    } else {
        day_consistent(a, s, &inp, &index)
    }
}

/// `day --paper-compat`.
fn day_paper(a: &DayArgs, inp: &Inputs, index: &[f64; 24]) -> Result<(), MarketError> {
    let optima = paper::paper_optima(&inp.table, &inp.pop)?;
    let users = paper::paper_users(&load_vehicles(&a.vehicles)?)?;
    let (hours, head) = paper::paper_day(&optima, index, a.peak_flow, &users)?;
    let wl = inp.wages;
    let v = json!({"mode": "paper_compat", "scenario": a.scenario, "wages": wl, "hours": hours, "summary": head});
    emit(a.common.format, &v, || {
        let mut s = format!("PAPER-COMPAT day (Manhattan, snapshot users, smoothed prices, nearest grid flow), wages {wl}\n");
        s += &table_of(
            &v,
            "hours",
            &[
                "hour",
                "flow_veh_h",
                "grid_flow_veh_h",
                "tau",
                "gamma",
                "price_usd",
                "users",
                "prioritized_users",
                "revenue_usd",
            ],
        );
        s += "\n";
        s += &kv(&v["summary"]);
        s
    });
    Ok(())
}

/// `day` without --paper-compat.
fn day_consistent(
    a: &DayArgs,
    s: Scenario,
    inp: &Inputs,
    index: &[f64; 24],
) -> Result<(), MarketError> {
    let zones = if a.manhattan {
        MANHATTAN_ZONES
    } else {
        a.zones
    };
    let pol = policy(s, &a.policy);
    let plan_for = |z: u32| day::schedule(&inp.table, &inp.pop, index, a.peak_flow, z, &pol);
    let plan = plan_for(zones)?;
    let sum = day::summarize(&plan);
    // daily totals for one zone and for Manhattan, whatever --zones says
    let sum_for = |z: u32| -> Result<day::DaySummary, MarketError> {
        if z == zones {
            Ok(sum.clone())
        } else {
            Ok(day::summarize(&plan_for(z)?))
        }
    };
    let zone_sum = sum_for(1)?;
    let man_sum = sum_for(MANHATTAN_ZONES)?;
    let v = json!({"mode": "consistent", "scenario": a.scenario, "wages": inp.wages, "zones": zones, "peak_flow_veh_h": a.peak_flow, "hours": plan, "summary": sum,
        "summary_one_zone": zone_sum, "summary_manhattan": man_sum});
    emit(a.common.format, &v, || {
        day_consistent_text(a, zones, inp.wages, &v)
    });
    Ok(())
}

fn day_consistent_text(a: &DayArgs, zones: u32, wl: &str, v: &Value) -> String {
    let (sn, peak_flow) = (a.scenario, a.peak_flow);
    let mut s = format!("consistent day, scenario {sn}, {zones} zone(s), peak {peak_flow} veh/h per entrance, wages {wl}\n");
    s += &table_of(
        v,
        "hours",
        &[
            "hour",
            "flow_veh_h",
            "table_flow_veh_h",
            "gamma",
            "tau",
            "price_usd",
            "trips",
            "passes_sold",
            "revenue_usd",
            "rebate_usd_per_non_entitled_trip",
            "welfare_usd",
        ],
    );
    s += "\ndaily totals (one zone | Manhattan, 318 zones):\n";
    let keys = [
        "trips_per_day",
        "passes_sold_per_day",
        "gamma",
        "mean_price_usd",
        "revenue_usd_per_day",
        "city_usd_per_day",
        "rebates_usd_per_day",
        "rounding_remainder_cents_per_day",
        "welfare_usd_per_day",
        "welfare_free_usd_per_day",
        "welfare_market_usd_per_day",
    ];
    let rows: Vec<Value> = keys.iter().map(|k| json!({"quantity": k, "one_zone": v["summary_one_zone"][k], "manhattan": v["summary_manhattan"][k]})).collect();
    s += &table(&rows, &["quantity", "one_zone", "manhattan"]);
    s
}

/// `market_sim paper-table`.
fn paper_table(a: &PaperTableArgs) -> Result<(), MarketError> {
    let t = load_table(&a.common, &[])?;
    let index = load_pattern(&a.pattern)?;
    let users = paper::paper_users(&load_vehicles(&a.vehicles)?)?;
    let wages = wages_of(&a.common, true);
    let wl = wages_label(&a.common, wages);
    let mut out = Vec::new();
    for s in Scenario::ALL {
        let pop = load_pop(&a.common, s, wages)?;
        out.push(paper_table_scenario(a, s, &t, &pop, &index, &users)?);
    }
    let peak_flow = a.peak_flow;
    let v = json!({"delay_table": t.name(), "flows_veh_h": t.flows(), "peak_flow_veh_h": peak_flow, "zones": MANHATTAN_ZONES, "wages": wl, "scenarios": out});
    emit(a.common.format, &v, || {
        paper_table_text(&v, &t, peak_flow, wl)
    });
    Ok(())
}

/// One scenario of `paper-table`: the reference's headline, the consistent day, their ratios.
fn paper_table_scenario(
    a: &PaperTableArgs,
    s: Scenario,
    t: &DelayTable,
    pop: &Population,
    index: &[f64; 24],
    users: &paper::PaperUsers,
) -> Result<Value, MarketError> {
    let optima = paper::paper_optima(t, pop)?;
    let (_, head) = paper::paper_day(&optima, index, a.peak_flow, users)?;
    let pol = policy(s, &a.policy);
    let plan = day::schedule(t, pop, index, a.peak_flow, MANHATTAN_ZONES, &pol)?;
    let sum = day::summarize(&plan);
    let cons = json!({
        "mean_price_usd": sum.mean_price_usd,
        "gamma": sum.gamma,
        "prioritized_users": sum.passes_sold_per_day,
        "revenue_usd_per_day": sum.revenue_usd_per_day,
        "users": sum.trips_per_day,
        "trips_per_day": sum.trips_per_day,
        "welfare_usd_per_day": sum.welfare_usd_per_day,
        "welfare_free_usd_per_day": sum.welfare_free_usd_per_day,
        "welfare_market_usd_per_day": sum.welfare_market_usd_per_day,
        "city_usd_per_day": sum.city_usd_per_day,
        "rebates_usd_per_day": sum.rebates_usd_per_day,
    });
    let ratio = |a: f64, b: f64| if b != 0.0 { json!(a / b) } else { Value::Null };
    let r = json!({
        "mean_price_usd": ratio(sum.mean_price_usd, head.mean_price_usd),
        "gamma": ratio(sum.gamma, head.gamma),
        "prioritized_users": ratio(sum.passes_sold_per_day as f64, head.prioritized_users),
        "revenue_usd_per_day": ratio(sum.revenue_usd_per_day, head.revenue_usd_per_day),
        "users": ratio(sum.trips_per_day as f64, head.users),
    });
    Ok(
        json!({"scenario": s.number(), "paper_compat": head, "consistent": cons, "ratio_consistent_over_paper": r}),
    )
}

fn paper_table_text(v: &Value, t: &DelayTable, peak_flow: f64, wl: &str) -> String {
    let mut s = format!(
        "Headline table, Manhattan (318 zones), peak {peak_flow} veh/h, delay table {} (flows {:?}), wages {wl}\n",
        t.name(),
        t.flows()
    );
    let qs = [
        ("mean_price_usd", "mean price [$]"),
        ("gamma", "gamma"),
        ("prioritized_users", "prioritized users"),
        ("revenue_usd_per_day", "revenue [$/day]"),
        ("users", "users"),
    ];
    for sc in v["scenarios"].as_array().unwrap() {
        s += &format!("\nscenario {}\n", sc["scenario"]);
        let rows: Vec<Value> = qs
            .iter()
            .map(|(k, label)| json!({"quantity": label, "paper_compat": sc["paper_compat"][k], "consistent": sc["consistent"][k], "ratio": sc["ratio_consistent_over_paper"][k]}))
            .chain([
                json!({"quantity": "welfare [$/day]", "paper_compat": "n/a", "consistent": sc["consistent"]["welfare_usd_per_day"], "ratio": null}),
                json!({"quantity": "  free allocation", "paper_compat": "n/a", "consistent": sc["consistent"]["welfare_free_usd_per_day"], "ratio": null}),
                json!({"quantity": "  no redistribution", "paper_compat": "n/a", "consistent": sc["consistent"]["welfare_market_usd_per_day"], "ratio": null}),
                json!({"quantity": "trips/day", "paper_compat": "n/a", "consistent": sc["consistent"]["trips_per_day"], "ratio": null}),
            ])
            .collect();
        s += &table(&rows, &["quantity", "paper_compat", "consistent", "ratio"]);
    }
    let full = [100.0, 150.0, 200.0, 250.0, 300.0, 350.0]
        .iter()
        .all(|&f| t.has_flow(f));
    if !full {
        s += "\nnote: the research's headline values (0.8398 / 0.9982 / 1.2859 $, gamma 0.2333, 42,586.8, 875,960.7 / 1,041,162.8 /\n";
        s += "1,343,780.4 $/day) need the full delay grid (flows 50..550); this table lacks some of the flows 100..350 the day maps to.\n";
    }
    s += "\npaper_compat: the reference's procedure (smoothed optimum prices, unweighted hourly means, snapshot users x 318).\n";
    s += "consistent: trips = 12 x flow x 318 per hour, passes = floor(gamma x trips), raw clearing prices in cents,\n";
    s += "mean price = revenue / passes, gamma = passes / trips, welfare = sum over hours of c_r x trips.\n";
    s
}

/// A synthetic 11-flow table (50..550) made from the sample's flow-250 block, scaled in delay
/// with the flow; it only serves to time the optimizer on a full-size grid.
fn synthetic_table() -> DelayTable {
    let s = DelayTable::sample();
    let mut rows = Vec::new();
    for k in 1..=11 {
        let f = 50.0 * k as f64;
        for r in s.rows().into_iter().filter(|r| r.flow_veh_h == 250.0) {
            let mut r = r;
            let scale = f / 250.0;
            r.flow_veh_h = f;
            r.values.pp_s_per_km *= scale;
            r.values.npp_s_per_km *= scale;
            r.values.all_s_per_km *= scale;
            rows.push(r);
        }
    }
    DelayTable::from_raw_rows(&rows, "synthetic 11-flow table").expect("synthetic table")
}

/// CPU time of the calling thread [s] from /proc/thread-self/schedstat (Linux; `None` elsewhere).
/// The bench reports it beside wall time because the machine may be shared.
fn thread_cpu_s() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    let ns: f64 = s.split_whitespace().next()?.parse().ok()?;
    Some(ns / 1e9)
}

/// `market_sim population`: the drawn salaries before the > 15 $/h filter.
fn population(a: &PopulationArgs) -> Result<(), MarketError> {
    let (wages, n, seed, salary_spread) = (a.wages.into(), a.n, a.seed, a.salary_spread);
    if n == 0 {
        return Err(MarketError::InvalidParameter("--n must be >= 1".into()));
    }
    check_spread(salary_spread, wages)?;
    let r = market_sim::wage_report(&SampleOptions {
        n_drawn: n,
        seed,
        salary_spread,
        wages,
        ..SampleOptions::default()
    });
    match a.format {
        // exactly the fields of `WageReport`, in its order
        Format::Json => println!("{}", serde_json::to_string_pretty(&r).expect("json")),
        Format::Table => {
            let bls = WageLaw::nyc().published_total;
            let rows: Vec<Value> = r
                .wage_usd_h
                .entries()
                .iter()
                .zip(bls.entries())
                .map(|((k, v), (_, b))| {
                    json!({"wage_usd_h": k, "sample": v, "bls_nyc_all_occupations": b, "sample_vs_bls_pct": 100.0 * (v / b - 1.0)})
                })
                .collect();
            print!(
                "wages {}, {n} persons drawn (seed {seed}), {} kept above {} $/h ({:.2} %)\n{}",
                r.wages,
                r.kept_above_min_wage,
                market_sim::population::MIN_SALARY_USD_H,
                100.0 * r.kept_above_min_wage as f64 / n as f64,
                table(
                    &rows,
                    &[
                        "wage_usd_h",
                        "sample",
                        "bls_nyc_all_occupations",
                        "sample_vs_bls_pct"
                    ]
                )
            );
        }
    }
    Ok(())
}

/// `market_sim bench`.
fn bench(a: &BenchArgs) -> Result<(), MarketError> {
    let (repeat, common) = (a.repeat.max(1), &a.common);
    let t = if common.delay_table.is_some() || common.grid_sim {
        load_table(common, &[])?
    } else {
        synthetic_table()
    };
    let wages = wages_of(common, false);
    let pops: Vec<Population> = Scenario::ALL
        .iter()
        .map(|&s| load_pop(common, s, wages))
        .collect::<Result<_, _>>()?;
    let flows = t.flows();
    let cells = t.taus().len() * t.gammas().len();
    let (mut best_paper, mut best_cons) = (f64::INFINITY, f64::INFINITY);
    let (mut cpu_paper, mut cpu_cons) = (f64::INFINITY, f64::INFINITY);
    let mut check = 0.0;
    for _ in 0..repeat {
        let (t0, c0) = (Instant::now(), thread_cpu_s());
        for p in &pops {
            for &f in &flows {
                check += paper::paper_optimize(&t, p, f)?.price_usd;
            }
        }
        best_paper = best_paper.min(t0.elapsed().as_secs_f64());
        if let (Some(a), Some(b)) = (c0, thread_cpu_s()) {
            cpu_paper = cpu_paper.min(b - a);
        }
        let (t0, c0) = (Instant::now(), thread_cpu_s());
        for p in &pops {
            for &f in &flows {
                let pol = Policy::for_scenario(p.scenario);
                check += market_sim::decide(&t, p, f, 12.0 * f, &pol)?.price_usd;
            }
        }
        best_cons = best_cons.min(t0.elapsed().as_secs_f64());
        if let (Some(a), Some(b)) = (c0, thread_cpu_s()) {
            cpu_cons = cpu_cons.min(b - a);
        }
    }
    let opt = |x: f64| if x.is_finite() { json!(x) } else { Value::Null };
    let v = json!({
        "scenarios": pops.len(), "flows": flows.len(), "cells_per_flow": cells,
        "persons_drawn": pops[0].n_drawn, "persons_kept": pops.iter().map(|p| p.len()).collect::<Vec<_>>(),
        "threads": 1, "repeat": repeat, "delay_table": t.name(), "wages": wages_label(common, wages),
        "paper_compat_full_optimization_s": best_paper,
        "consistent_full_optimization_s": best_cons,
        "paper_compat_full_optimization_cpu_s": opt(cpu_paper),
        "consistent_full_optimization_cpu_s": opt(cpu_cons),
        "checksum": check,
    });
    emit(common.format, &v, || {
        format!(
            "full optimization: {} scenarios x {} flows x {} cells, {} persons drawn ({:?} kept), 1 thread, best of {repeat}\n  paper-compat (smoothing + argmax): {:.3} s wall, {} s CPU\n  consistent (decide):               {:.3} s wall, {} s CPU\n",
            pops.len(),
            flows.len(),
            cells,
            pops[0].n_drawn,
            pops.iter().map(|p| p.len()).collect::<Vec<_>>(),
            best_paper,
            if cpu_paper.is_finite() { format!("{cpu_paper:.3}") } else { "n/a".into() },
            best_cons,
            if cpu_cons.is_finite() { format!("{cpu_cons:.3}") } else { "n/a".into() },
        )
    });
    Ok(())
}

fn main() {
    let cli = Cli::parse();
    if let Err(e) = run(cli) {
        eprintln!("market_sim: error: {e}");
        std::process::exit(e.exit_code());
    }
}
