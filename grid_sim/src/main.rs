//! `grid_sim` CLI: `run`, `sweep`, `bench`. Bad parameters: one line on stderr, exit code 2.

use clap::{Args, Parser, Subcommand};
use grid_sim::sweep::{run_sweep, write_csv, SweepSpec};
use grid_sim::{ControllerKind, MetricDefs, Rules, SimConfig};
use std::process::ExitCode;
use std::time::Instant;

/// mimalloc, asked in [`use_huge_pages`] to back its memory with the kernel's transparent huge
/// pages (2 MiB). A whole Manhattan day touches its few hundred MB of vehicles, lanes and routing
/// tables all over every second: with 4-KiB pages most of those accesses also miss the TLB, and
/// on a virtual machine each such miss walks two levels of page tables. The results do not
/// depend on the allocator.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Let mimalloc take its memory from the OS in huge pages where the kernel allows them (with the
/// usual `madvise` setting of transparent huge pages; without them it falls back to small pages).
/// `MIMALLOC_ALLOW_LARGE_OS_PAGES` in the environment, if set, decides instead.
fn use_huge_pages() {
    if std::env::var_os("MIMALLOC_ALLOW_LARGE_OS_PAGES").is_none()
        && std::env::var_os("MIMALLOC_LARGE_OS_PAGES").is_none()
    {
        // SAFETY: sets one of mimalloc's integer options; it applies to the memory mimalloc asks
        // the OS for from now on.
        unsafe { libmimalloc_sys::mi_option_set(libmimalloc_sys::mi_option_large_os_pages, 1) };
    }
}

#[derive(Parser, Debug)]
#[command(
    name = "grid_sim",
    version,
    about = "Microscopic simulator of signalized Manhattan grids (fixed-cycle, Max-Pressure, Priority Pass)"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Run one configuration over one or more seeds and print the metrics.
    Run(RunArgs),
    /// Run a (flow, gamma, tau) grid and write the delay table CSV.
    Sweep(SweepArgs),
    /// Print performance figures.
    Bench(BenchArgs),
}

#[derive(Args, Debug, Clone)]
struct Common {
    /// Grid size ROWSxCOLS of signals.
    #[arg(long, default_value = "3x3")]
    grid: String,
    /// Warm-up [s] before the recording window.
    #[arg(long, default_value_t = 600.0)]
    warmup: f64,
    /// Recording window [s].
    #[arg(long, default_value_t = 3600.0)]
    duration: f64,
    /// paper | reference
    #[arg(long, default_value = "paper")]
    rules: String,
    /// Metric definitions: auto (follow --rules) | reference | project
    #[arg(long, default_value = "auto")]
    metrics: String,
    /// Auction minimum green [s] (default: reference optimum for the flow).
    #[arg(long = "t-min")]
    t_min: Option<f64>,
    /// Auction period [s] (default: reference optimum for the flow).
    #[arg(long = "t-auc")]
    t_auc: Option<f64>,
    /// Fixed-cycle through/right green [s].
    #[arg(long = "t-f1")]
    t_f1: Option<f64>,
    /// Fixed-cycle protected-left green [s].
    #[arg(long = "t-f2")]
    t_f2: Option<f64>,
    /// Seconds a vehicle waits at a stop line in the wrong lane before it gives the lane change up
    /// and is rerouted, or "off" (default 30).
    #[arg(long = "wrong-lane-timeout")]
    wrong_lane_timeout: Option<String>,
    /// Priority levels: share of level 1, 2, ... (e.g. 0.15,0.04,0.01), drawn nested like gamma;
    /// replaces --gamma.
    #[arg(long = "level-shares")]
    level_shares: Option<String>,
    /// Bid weight of level 1, 2, ... (default 1).
    #[arg(long = "level-weights")]
    level_weights: Option<String>,
    /// Level from which vehicles preempt (e.g. emergency vehicles).
    #[arg(long = "preempt-level")]
    preempt_level: Option<u8>,
}

#[derive(Args, Debug)]
struct RunArgs {
    #[command(flatten)]
    common: Common,
    /// fixed | max-pressure | priority-pass | pressure-pass
    #[arg(long, default_value = "priority-pass")]
    controller: String,
    /// Demand [veh/h per entrance].
    #[arg(long, default_value_t = 250.0)]
    flow: f64,
    #[arg(long, default_value_t = 0.2, allow_negative_numbers = true)]
    gamma: f64,
    /// Bid weight of entitled vehicles (default 0.8; pressure-pass: its shipped value per flow).
    #[arg(long, allow_negative_numbers = true)]
    tau: Option<f64>,
    /// Number of seeds (runs seeds 1..=N, or K..K+N-1 with --first-seed K).
    #[arg(long, conflicts_with = "seed")]
    seeds: Option<u64>,
    /// First seed of --seeds (default 1; e.g. 101 for held-out seeds 101..).
    #[arg(long = "first-seed", default_value_t = 1)]
    first_seed: u64,
    /// A single seed.
    #[arg(long)]
    seed: Option<u64>,
    /// json | table
    #[arg(long, default_value = "json")]
    format: String,
    /// A whole day (issue 17): trips inside the grid and at its boundary, demand following the
    /// research's 24-h curve of vehicles on the road (see the `day` module docs).
    #[arg(long)]
    day: bool,
    /// With --day: simulated hours from midnight (default 24).
    #[arg(long, default_value_t = 24.0)]
    hours: f64,
    /// With --day: factor on the target curve of vehicles on the road.
    #[arg(long = "demand-scale", default_value_t = 1.0)]
    demand_scale: f64,
    /// With --day: mean trip duration T [s] of the open loop's departure rate (with the feedback,
    /// only its first window).
    #[arg(long = "mean-trip")]
    mean_trip: Option<f64>,
    /// With --day: time constant [s] of the feedback that keeps the vehicles on the road on
    /// the reference curve (0 = open loop: departures from --mean-trip alone).
    #[arg(long, default_value_t = 300.0)]
    feedback: f64,
    /// With --day: worker threads (default: all cores). Results do not depend on it.
    #[arg(long, default_value_t = 0)]
    threads: usize,
}

#[derive(Args, Debug)]
struct SweepArgs {
    #[command(flatten)]
    common: Common,
    /// Flows: START:END:STEP (inclusive) or a comma list.
    #[arg(long, default_value = "50:400:50")]
    flows: String,
    /// Gammas: START:END:STEP or a comma list.
    #[arg(long, default_value = "0.1,0.2,0.3")]
    gammas: String,
    /// Taus: START:END:STEP or a comma list.
    #[arg(long, default_value = "0.5,0.8")]
    taus: String,
    /// Number of seeds per cell (seeds 1..=N).
    #[arg(long, default_value_t = 10)]
    seeds: u64,
    /// Output CSV path ("-" = stdout).
    #[arg(long, default_value = "delays.csv")]
    out: String,
    /// Worker threads (0 = rayon default). Results do not depend on it.
    #[arg(long, default_value_t = 0)]
    threads: usize,
}

#[derive(Args, Debug)]
struct BenchArgs {
    /// Repetitions of the 3x3 run.
    #[arg(long, default_value_t = 10)]
    reps: usize,
    /// Skip the 54x53 run.
    #[arg(long)]
    skip_large: bool,
    /// Large grid ROWSxCOLS.
    #[arg(long, default_value = "54x53")]
    large_grid: String,
    /// Flow per entrance of the large run [veh/h].
    #[arg(long, default_value_t = 600.0)]
    large_flow: f64,
    /// Simulated seconds of the large run (no warm-up).
    #[arg(long, default_value_t = 3600.0)]
    large_duration: f64,
    /// Minimum green of the large run [s] (the table default for flows >= 450 is a gridlock artefact).
    #[arg(long, default_value_t = 5.0)]
    large_t_min: f64,
    /// Auction period of the large run [s].
    #[arg(long, default_value_t = 5.0)]
    large_t_auc: f64,
}

fn fail(msg: impl std::fmt::Display) -> ExitCode {
    eprintln!("error: {}", msg);
    ExitCode::from(2)
}

fn parse_grid(s: &str) -> Result<(usize, usize), String> {
    let (a, b) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("invalid --grid '{}': expected ROWSxCOLS, e.g. 3x3", s))?;
    let r = a
        .trim()
        .parse::<usize>()
        .map_err(|_| format!("invalid --grid '{}': expected ROWSxCOLS, e.g. 3x3", s))?;
    let c = b
        .trim()
        .parse::<usize>()
        .map_err(|_| format!("invalid --grid '{}': expected ROWSxCOLS, e.g. 3x3", s))?;
    Ok((r, c))
}

fn parse_list(name: &str, s: &str) -> Result<Vec<f64>, String> {
    let bad = || {
        format!(
            "invalid --{} '{}': expected START:END:STEP or a comma list",
            name, s
        )
    };
    if s.contains(':') {
        let p: Vec<&str> = s.split(':').collect();
        if p.len() != 3 {
            return Err(bad());
        }
        let a: f64 = p[0].trim().parse().map_err(|_| bad())?;
        let b: f64 = p[1].trim().parse().map_err(|_| bad())?;
        let st: f64 = p[2].trim().parse().map_err(|_| bad())?;
        if st.is_nan() || st <= 0.0 || b < a {
            return Err(bad());
        }
        let n = ((b - a) / st + 1e-9).floor() as usize;
        Ok((0..=n)
            .map(|i| ((a + i as f64 * st) * 1e9).round() / 1e9)
            .collect())
    } else {
        s.split(',')
            .map(|x| x.trim().parse::<f64>().map_err(|_| bad()))
            .collect()
    }
}

fn base_config(c: &Common) -> Result<SimConfig, String> {
    let (rows, cols) = parse_grid(&c.grid)?;
    let rules = match c.rules.as_str() {
        "paper" => Rules::Paper,
        "reference" => Rules::Reference,
        o => {
            return Err(format!(
                "invalid --rules '{}': expected paper or reference",
                o
            ))
        }
    };
    let metric_defs = match c.metrics.as_str() {
        "auto" => MetricDefs::Auto,
        "reference" => MetricDefs::Reference,
        "project" => MetricDefs::Project,
        o => {
            return Err(format!(
                "invalid --metrics '{}': expected auto, reference or project",
                o
            ))
        }
    };
    let wrong_lane_timeout_s = match c.wrong_lane_timeout.as_deref() {
        None => Some(grid_sim::config::DEFAULT_WRONG_LANE_TIMEOUT_S),
        Some("off") | Some("none") => None,
        Some(x) => Some(x.parse::<f64>().map_err(|_| {
            format!(
                "invalid --wrong-lane-timeout '{}': expected seconds or off",
                x
            )
        })?),
    };
    let floats = |name: &str, v: &Option<String>| -> Result<Option<Vec<f64>>, String> {
        match v {
            None => Ok(None),
            Some(x) => x
                .split(',')
                .map(|p| p.trim().parse::<f64>())
                .collect::<Result<Vec<f64>, _>>()
                .map(Some)
                .map_err(|_| {
                    format!(
                        "invalid --{} '{}': expected a comma list of numbers",
                        name, x
                    )
                }),
        }
    };
    let shares = floats("level-shares", &c.level_shares)?;
    let weights = floats("level-weights", &c.level_weights)?;
    Ok(SimConfig {
        rows,
        cols,
        wrong_lane_timeout_s,
        entitlement: match shares {
            Some(v) => grid_sim::Entitlement::Shares(v),
            None => grid_sim::Entitlement::Bernoulli,
        },
        level_weights: weights.unwrap_or_else(|| vec![1.0]),
        preempt_level: c.preempt_level,
        warmup_s: c.warmup,
        duration_s: c.duration,
        rules,
        metric_defs,
        t_min_s: c.t_min,
        t_auc_s: c.t_auc,
        t_f1_s: c.t_f1,
        t_f2_s: c.t_f2,
        ..SimConfig::default()
    })
}

fn cmd_run(a: RunArgs) -> ExitCode {
    let mut cfg = match base_config(&a.common) {
        Ok(c) => c,
        Err(e) => return fail(e),
    };
    cfg.controller = match ControllerKind::parse(&a.controller) {
        Some(k) => k,
        None => {
            return fail(format!(
                "invalid --controller '{}': expected fixed, max-pressure, priority-pass or pressure-pass",
                a.controller
            ))
        }
    };
    cfg.flow_veh_h = a.flow;
    cfg.gamma = a.gamma;
    cfg.tau = match a.tau {
        Some(t) => t,
        None if cfg.controller == ControllerKind::PressurePass => {
            grid_sim::config::pressure_pass_defaults(a.flow).2
        }
        None => 0.8,
    };
    if a.format != "json" && a.format != "table" {
        return fail(format!(
            "invalid --format '{}': expected json or table",
            a.format
        ));
    }
    let seeds: Vec<u64> = match (a.seeds, a.seed) {
        (Some(0), _) => return fail("invalid --seeds 0: at least one seed is needed"),
        (Some(n), _) => (a.first_seed..a.first_seed.saturating_add(n)).collect(),
        (None, Some(s)) => vec![s],
        (None, None) => vec![1],
    };
    cfg.seed = seeds[0];
    if let Err(e) = cfg.validate() {
        return fail(cli_param_error(&e));
    }
    if a.day {
        return cmd_day(&a, cfg);
    }
    let t0 = Instant::now();
    let sum = match grid_sim::simulate_seeds(&cfg, &seeds) {
        Ok(s) => s,
        Err(e) => return fail(cli_param_error(&e)),
    };
    let wall = t0.elapsed().as_secs_f64();
    if a.format == "json" {
        let timing = cfg.timing();
        let config = serde_json::json!({
            "grid": format!("{}x{}", cfg.rows, cfg.cols),
            "controller": cfg.controller.name(),
            "flow_veh_h": cfg.flow_veh_h,
            "gamma": cfg.gamma,
            "tau": cfg.tau,
            "t_min_s": timing.t_min_s,
            "t_auc_s": timing.t_auc_s,
            "t_f1_s": timing.t_f1_s,
            "t_f2_s": timing.t_f2_s,
            "warmup_s": cfg.warmup_s,
            "duration_s": cfg.duration_s,
            "rules": match cfg.rules { Rules::Paper => "paper", Rules::Reference => "reference" },
            "metric_defs": match cfg.effective_metric_defs() { MetricDefs::Reference => "reference", _ => "project" },
            "seed_statistic": "mean over seeds of per-run values (median = mean of per-run medians)",
        });
        let out = serde_json::json!({
            "config": config,
            "seeds": sum.seeds,
            "metrics": sum.metrics,
            "per_seed": sum.per_seed,
            "wall_s": wall,
        });
        println!("{}", serde_json::to_string_pretty(&out).unwrap());
    } else {
        let m = &sum.metrics;
        let f = |x: Option<f64>| {
            x.map(|v| format!("{:9.2}", v))
                .unwrap_or_else(|| "        -".into())
        };
        let t = cfg.timing();
        println!(
            "grid {}x{}  controller {}  flow {}  gamma {}  tau {}  t_min/t_auc {}/{}  t_f1/t_f2 {}/{}  rules {:?}  seeds {}",
            cfg.rows, cfg.cols, cfg.controller.name(), cfg.flow_veh_h, cfg.gamma, cfg.tau, t.t_min_s, t.t_auc_s, t.t_f1_s, t.t_f2_s, cfg.rules, seeds.len()
        );
        println!("delay [s/km]         mean    median");
        println!(
            "  all           {} {}",
            f(m.delay_s_per_km.all.mean),
            f(m.delay_s_per_km.all.median)
        );
        println!(
            "  entitled      {} {}",
            f(m.delay_s_per_km.entitled.mean),
            f(m.delay_s_per_km.entitled.median)
        );
        println!(
            "  non-entitled  {} {}",
            f(m.delay_s_per_km.non_entitled.mean),
            f(m.delay_s_per_km.non_entitled.median)
        );
        println!(
            "passages/h {:.1}  outflow/h {:.1}  completion {:.4}  mean queue {:.2}  TTT {:.0} s",
            m.passages_per_h,
            m.outflow_veh_per_h,
            m.completion_rate,
            m.mean_queue_veh,
            m.total_travel_time_s
        );
        println!(
            "switches/int-h {:.1}  mean green {:.2} s  mean red {:.2} s  max red {:.1} s",
            m.phase_switches_per_intersection_h, m.mean_green_s, m.mean_red_s, m.max_red_s
        );
        if m.delay_by_level_s_per_km[2].median.is_some() {
            for (l, d) in m.delay_by_level_s_per_km.iter().enumerate() {
                println!(
                    "  level {}{}      {} {}",
                    l,
                    if l == 3 { "+" } else { " " },
                    f(d.mean),
                    f(d.median)
                );
            }
        }
        println!(
            "spawned {:.1}  completed {:.1}  wall {:.3} s",
            m.vehicles_spawned, m.vehicles_completed, wall
        );
    }
    ExitCode::SUCCESS
}

/// `run --day`: one seed of a whole day, JSON with the on-road curve beside the reference's.
fn cmd_day(a: &RunArgs, cfg: SimConfig) -> ExitCode {
    let mut dc = grid_sim::day::DayConfig {
        hours: a.hours,
        demand_scale: a.demand_scale,
        ..Default::default()
    };
    dc.mean_trip_s = a.mean_trip;
    dc.feedback_s = a.feedback;
    let threads = if a.threads > 0 {
        a.threads
    } else {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
    };
    let pool = match rayon::ThreadPoolBuilder::new().num_threads(threads).build() {
        Ok(p) => p,
        Err(e) => return fail(format!("cannot start {} threads: {}", threads, e)),
    };
    let t0 = Instant::now();
    let res = match pool.install(|| grid_sim::day::simulate_day(&cfg, &dc)) {
        Ok(r) => r,
        Err(e) => return fail(cli_param_error(&e)),
    };
    let wall = t0.elapsed().as_secs_f64();
    let rss = peak_rss_mib();
    if a.format == "json" {
        let timing = cfg.timing();
        let out = serde_json::json!({
            "config": {
                "grid": format!("{}x{}", cfg.rows, cfg.cols),
                "controller": cfg.controller.name(),
                "gamma": cfg.gamma,
                "tau": cfg.tau,
                "t_min_s": timing.t_min_s,
                "t_auc_s": timing.t_auc_s,
                "rules": match cfg.rules { Rules::Paper => "paper", Rules::Reference => "reference" },
                "day": dc,
            },
            "seed": cfg.seed,
            "threads": threads,
            "mean_trip_model_s": res.mean_trip_model_s,
            "metrics": res.metrics,
            "fit": res.fit,
            "on_road_300s": res.on_road_300s,
            "wall_s": wall,
            "peak_rss_mib": rss,
        });
        println!("{}", serde_json::to_string_pretty(&out).unwrap());
    } else {
        let m = &res.metrics;
        let f = &res.fit;
        println!(
            "day {}x{} {} h, {} threads: {:.0} vehicles spawned ({:.0} inside, {:.0} at the boundary), {:.0} completed (mean trip {:.0} s); on-road peak {:.0} at {:.1} h (reference {:.0} at {:.1} h), mean abs. rel. error {:.3}; wall {:.2} s, peak RSS {:.0} MiB",
            cfg.rows, cfg.cols, dc.hours, threads, m.vehicles_spawned, m.spawned_inside, m.spawned_at_boundary,
            m.vehicles_completed, m.mean_trip_s, f.peak, f.peak_t_s as f64 / 3600.0, f.reference_peak,
            f.reference_peak_t_s as f64 / 3600.0, f.mean_abs_rel_error, wall, rss.unwrap_or(f64::NAN)
        );
    }
    ExitCode::SUCCESS
}

/// Map a library parameter name to its CLI flag.
fn cli_param_error(e: &grid_sim::ConfigError) -> String {
    let flag = match e.param {
        "t_min" => "--t-min",
        "t_auc" => "--t-auc",
        "t_f1" => "--t-f1",
        "t_f2" => "--t-f2",
        "grid" => "--grid",
        "flow" => "--flow",
        "gamma" => "--gamma",
        "tau" => "--tau",
        "warmup" => "--warmup",
        "duration" => "--duration",
        "wrong_lane_timeout" => "--wrong-lane-timeout",
        "level_shares" => "--level-shares",
        "level_weights" => "--level-weights",
        "preempt_level" => "--preempt-level",
        "hours" => "--hours",
        "feedback" => "--feedback",
        "demand_scale" => "--demand-scale",
        "mean_trip" => "--mean-trip",
        other => other,
    };
    format!("invalid {}: {}", flag, e.message)
}

fn cmd_sweep(a: SweepArgs) -> ExitCode {
    let base = match base_config(&a.common) {
        Ok(c) => c,
        Err(e) => return fail(e),
    };
    let flows = match parse_list("flows", &a.flows) {
        Ok(v) => v,
        Err(e) => return fail(e),
    };
    let gammas = match parse_list("gammas", &a.gammas) {
        Ok(v) => v,
        Err(e) => return fail(e),
    };
    let taus = match parse_list("taus", &a.taus) {
        Ok(v) => v,
        Err(e) => return fail(e),
    };
    if a.seeds == 0 {
        return fail("invalid --seeds 0: at least one seed is needed");
    }
    // validate every cell up front
    for &f in &flows {
        for &g in &gammas {
            for &t in &taus {
                let c = SimConfig {
                    flow_veh_h: f,
                    gamma: g,
                    tau: t,
                    ..base.clone()
                };
                if let Err(e) = c.validate() {
                    return fail(cli_param_error(&e));
                }
            }
        }
    }
    let spec = SweepSpec {
        flows,
        gammas,
        taus,
        seeds: (1..=a.seeds).collect(),
        base,
    };
    let t0 = Instant::now();
    let rows = if a.threads > 0 {
        match rayon::ThreadPoolBuilder::new()
            .num_threads(a.threads)
            .build()
        {
            Ok(pool) => pool.install(|| run_sweep(&spec)),
            Err(e) => return fail(format!("cannot start {} threads: {}", a.threads, e)),
        }
    } else {
        run_sweep(&spec)
    };
    let res = if a.out == "-" {
        write_csv(&rows, std::io::stdout().lock())
    } else {
        match std::fs::File::create(&a.out) {
            Ok(f) => write_csv(&rows, std::io::BufWriter::new(f)),
            Err(e) => return fail(format!("cannot create --out '{}': {}", a.out, e)),
        }
    };
    if let Err(e) = res {
        return fail(format!("writing --out '{}': {}", a.out, e));
    }
    eprintln!(
        "{} rows, {} runs, {:.2} s",
        rows.len(),
        rows.len() * spec.seeds.len(),
        t0.elapsed().as_secs_f64()
    );
    ExitCode::SUCCESS
}

/// CPU time of the calling thread [s] (Linux), falling back to None.
fn thread_cpu_s() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    let ns: f64 = s.split_whitespace().next()?.parse().ok()?;
    Some(ns * 1e-9)
}

fn peak_rss_mib() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    for l in s.lines() {
        if let Some(r) = l.strip_prefix("VmHWM:") {
            let kb: f64 = r.trim().trim_end_matches("kB").trim().parse().ok()?;
            return Some(kb / 1024.0);
        }
    }
    None
}

fn cmd_bench(a: BenchArgs) -> ExitCode {
    let cfg = SimConfig {
        flow_veh_h: 250.0,
        ..SimConfig::default()
    };
    let net = grid_sim::build_network(&cfg);
    let load = std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|s| s.split_whitespace().next().map(|x| x.to_string()))
        .unwrap_or_else(|| "?".into());
    println!("grid_sim bench (single thread; CPU time from /proc/thread-self/schedstat; 1-min load average {} on {} CPUs)", load, std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1));
    for (label, controller) in [
        ("priority-pass", ControllerKind::PriorityPass),
        ("max-pressure", ControllerKind::MaxPressure),
        ("fixed", ControllerKind::FixedCycle),
    ] {
        let mut walls = Vec::new();
        let mut cpus = Vec::new();
        let mut updates = 0.0;
        for rep in 0..a.reps.max(1) {
            let c = SimConfig {
                controller,
                seed: 1 + rep as u64,
                ..cfg.clone()
            };
            let c0 = thread_cpu_s();
            let t0 = Instant::now();
            let r = grid_sim::simulate_on(&c, &net).expect("valid config");
            walls.push(t0.elapsed().as_secs_f64());
            if let (Some(a0), Some(a1)) = (c0, thread_cpu_s()) {
                cpus.push(a1 - a0);
            }
            updates += r.metrics.vehicle_updates;
        }
        walls.sort_by(|x, y| x.partial_cmp(y).unwrap());
        let cpu_total: f64 = if cpus.is_empty() {
            walls.iter().sum()
        } else {
            cpus.iter().sum()
        };
        cpus.sort_by(|x, y| x.partial_cmp(y).unwrap());
        let cpu_med = if cpus.is_empty() {
            f64::NAN
        } else {
            cpus[cpus.len() / 2]
        };
        let cpu_min = if cpus.is_empty() { f64::NAN } else { cpus[0] };
        println!(
            "3x3 70-min run, 250 veh/h/entrance, {:<13}: wall median {:.1} ms / min {:.1} ms; CPU median {:.1} ms / min {:.1} ms over {} runs; {:.0} vehicle-updates/run; {:.2} M vehicle-updates per CPU-second",
            label,
            walls[walls.len() / 2] * 1e3,
            walls[0] * 1e3,
            cpu_med * 1e3,
            cpu_min * 1e3,
            walls.len(),
            updates / walls.len() as f64,
            updates / cpu_total / 1e6
        );
    }
    if !a.skip_large {
        let (rows, cols) = match parse_grid(&a.large_grid) {
            Ok(x) => x,
            Err(e) => return fail(e),
        };
        let c = SimConfig {
            rows,
            cols,
            controller: ControllerKind::PriorityPass,
            flow_veh_h: a.large_flow,
            warmup_s: 0.0,
            duration_s: a.large_duration,
            t_min_s: Some(a.large_t_min),
            t_auc_s: Some(a.large_t_auc),
            ..SimConfig::default()
        };
        if let Err(e) = c.validate() {
            return fail(cli_param_error(&e));
        }
        let t0 = Instant::now();
        let c0 = thread_cpu_s();
        let net = grid_sim::build_network(&c);
        let tb = t0.elapsed().as_secs_f64();
        let t1 = Instant::now();
        let r = grid_sim::simulate_on(&c, &net).expect("valid config");
        let wall = t1.elapsed().as_secs_f64();
        let cpu = match (c0, thread_cpu_s()) {
            (Some(a0), Some(a1)) => a1 - a0,
            _ => tb + wall,
        };
        let m = &r.metrics;
        println!(
            "{}x{} ({} signals, {} routes), {} s at {} veh/h/entrance (priority-pass, paper rules, t_min/t_auc {}/{}): network build {:.2} s, run {:.2} s wall, {:.2} s CPU total; {:.0} vehicles spawned, mean {:.0} / end {:.0} vehicles in network, {:.0} waiting for insertion at end; {:.2} M vehicle-updates per CPU-second; peak RSS {:.0} MiB",
            rows,
            cols,
            net.n_signals(),
            net.routes.len(),
            a.large_duration,
            a.large_flow,
            a.large_t_min,
            a.large_t_auc,
            tb,
            wall,
            cpu,
            m.vehicles_spawned,
            m.mean_vehicles_in_network,
            m.vehicles_in_network_at_end,
            m.vehicles_waiting_insertion_at_end,
            m.vehicle_updates / cpu / 1e6,
            peak_rss_mib().unwrap_or(f64::NAN)
        );
    }
    ExitCode::SUCCESS
}

fn main() -> ExitCode {
    use_huge_pages();
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            use clap::error::ErrorKind;
            match e.kind() {
                ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand
                | ErrorKind::MissingSubcommand => {
                    eprintln!("error: a subcommand is required: run, sweep or bench (see grid_sim --help)");
                    return ExitCode::from(2);
                }
                ErrorKind::DisplayHelp | ErrorKind::DisplayVersion => {
                    let _ = e.print();
                    return ExitCode::SUCCESS;
                }
                _ => {
                    let s = e.to_string();
                    let line = s
                        .lines()
                        .find(|l| !l.trim().is_empty())
                        .unwrap_or("invalid arguments");
                    eprintln!("{}", line.trim());
                    return ExitCode::from(2);
                }
            }
        }
    };
    match cli.cmd {
        Cmd::Run(a) => cmd_run(a),
        Cmd::Sweep(a) => cmd_sweep(a),
        Cmd::Bench(a) => cmd_bench(a),
    }
}
