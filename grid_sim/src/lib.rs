//! # grid_sim — microscopic simulator of signalized Manhattan grids
//!
//! A pure, deterministic library (no I/O; [`sweep::write_csv`] takes any `Write`) plus the thin
//! `grid_sim` CLI. It implements the traffic model of the Priority Pass research
//! (`shared/reference/traffic-model.md`): an R x C grid of signals with fixed-cycle, Max-Pressure
//! and Priority Pass control, and reports per-group delay per km for entitled and non-entitled
//! vehicles. One 70-minute 3x3 run takes tens of milliseconds instead of the reference stack's
//! 25-70 CPU-seconds.
//!
//! ## Model
//!
//! * **Network** ([`network`]): signal (r, c) every 100 m, 2-lane edges both ways; inner links
//!   79.2 m, connectors 89.6 m, entry/exit links 200 m, 13.89 m/s. Lane 0 = right + straight,
//!   lane 1 = left only, no U-turns. Internal junction lanes: right 9.03 m at 6.51 m/s, straight
//!   20.80 m at 13.89 m/s, left 19.35 m at 9.26 m/s (the E/W left's internal waiting point is not
//!   modelled; all phases are protected). Boundary nodes are pass-through (their 0.1 m internal
//!   lanes are only added to route distances). Entrances are numbered west rows, north columns,
//!   east rows, south columns; exit j leaves on entrance j's line. The 3x3 uses the 144 routes of
//!   the reference route file (embedded in `data/`); other sizes use generated shortest paths over
//!   (signal, heading) states, ties broken by fewest turns, then fewest lefts, then a fixed
//!   expansion order (right < straight < left). A 1 x C or R x 1 grid has no loop route for some
//!   OD pairs (no U-turns); those pairs are left out and destinations are uniform over the rest.
//! * **Vehicles** ([`engine`]): SUMO's Krauss with the Euler update and SUMO's default passenger
//!   type (accel 2.6, decel 4.5, sigma 0.5, tau 1 s, length 5 m, min gap 2.5 m, speed factor
//!   N(1, 0.1) clipped to [0.2, 2]); SUMO's discrete `maximumSafeStopSpeed`, `brakeGap` and
//!   `freeSpeed` (braking for the slower internal lane ahead), dawdling `sigma*accel*U` (or
//!   `sigma*v*U` below accel). All vehicles are updated synchronously from the previous second's
//!   state, 1 s steps. Strategic lane changes only: a vehicle on an entry link or approach lane
//!   moves to the lane of its next movement as soon as the gaps to the new leader and follower are
//!   safe (neither needs more than comfortable braking), also in the same second it enters a
//!   lane; a vehicle that cannot change stops at the lane end and waits; two nearly stopped
//!   vehicles blocking each other's change swap lanes. No speed-gain or keep-right changes, no
//!   cooperative yielding (tried: it produced more deadlocks), no teleporting.
//! * **Junctions**: green passes; yellow passes only for a vehicle that cannot stop with its
//!   comfortable deceleration; red stops. A vehicle does not enter a junction unless the target
//!   lane minus the gross length of its halting vehicles (and of halting vehicles on the internal
//!   lane) holds one more vehicle (SUMO's junction-blocking avoidance). Conflicts between
//!   movements are not modelled (every phase is protected; only vehicles clearing during yellow
//!   could conflict).
//! * **Demand**: for every second t < warm-up + duration and every entrance in order one uniform
//!   decides a Bernoulli(flow/3600) arrival; an arrival draws its route (uniform over the
//!   entrance's routes), an entitlement uniform and its speed factor. Vehicles join a FIFO
//!   insertion queue and enter lane 0 of the entry link at the link start, speed 0, when there is
//!   room. Dynamics randomness and controller tie-breaks use their own streams, so for one seed
//!   arrivals, routes, speed factors and entitlement uniforms are identical across controllers,
//!   gamma and tau (common random numbers) and entitlement labels are nested in gamma.
//!   [`SimConfig::flow_profile`] gives a flow per hour (e.g. a day); [`SimConfig::od_weights`]
//!   replaces the uniform destination choice by OD weights (entrance x exit).
//! * **Entitlement** ([`Entitlement`]): `Bernoulli` (default, probability gamma); `Exact(v)` makes
//!   vehicle k (spawn order from t = 0) entitled iff `v[k]` (the backend's simulated day: exactly
//!   the buyers' vehicles); `Count(k)` makes exactly k of the vehicles spawned in the recording
//!   window entitled (the k smallest entitlement uniforms: a random k-subset nested in k).
//! * **Controllers**: fixed-cycle p0 t_f1, yellow 3, p1 t_f2, yellow, p2 t_f1, yellow, p3 t_f2,
//!   yellow, with signals (r + c) odd delayed by floor((t_f1 + t_f2)/2) (the reference's
//!   chessboard offset). Max-Pressure bids n_p, Priority Pass (1 - tau) n_p + tau e_p, where n_p /
//!   e_p count (entitled) vehicles whose front is on the phase's two bidder lanes within the
//!   sensor range (100 m) of the stop line. [`Rules::Reference`] is the reference state machine
//!   exactly (spec section 8.2: effective minimum green t_min + 1, auctions every t_auc + 1,
//!   maximum green 60 s checked at auctions, uniform random tie-break including the current and
//!   empty phases, no maximum red). [`Rules::Paper`] (default): minimum green t_min and an auction
//!   every t_auc taken literally; highest bid among occupied phases wins, ties keep the current
//!   phase, then the lowest index; never switch to an empty phase; a phase that is occupied and
//!   would otherwise reach the maximum red (120 s, yellow counted as red) is served first (longest
//!   red first), checked every second once the current green has had t_min and early enough
//!   (3 s yellow + t_min ahead) for a second starving phase to fit; measured
//!   `max_red_occupied_s` stays at about 121-130 s at 250-350 veh/h. Yellow is always 3 s.
//!   Unset timing defaults to the reference total-travel-time optimum of the flow
//!   ([`default_timing`], spec section 9).
//!
//! ## Metrics ([`Metrics`])
//!
//! The recording window is [warm-up, warm-up + duration] (3601 samples for the default 600 +
//! 3600 s); the order inside a second is: hand over spawns, controllers, record, move.
//! `MetricDefs::Auto` (default) uses the reference definitions under `Rules::Reference` and the
//! project definitions under `Rules::Paper`; either can be forced with [`SimConfig::metric_defs`].
//!
//! | metric | reference definitions (spec 10.1) | project definitions (spec 10.3) |
//! |---|---|---|
//! | delay per km | (last recorded second in the network - first recorded second on the entry link - route minimum time) / route km, only for vehicles seen on their exit link with travel time >= minimum time (so >= 0); 3x3: the file's `min_travel_time_s_repo` and `route_distance_m_repo`; other grids: our free-flow time + 1 s and our route length | (exit step - insertion step) - free-flow time of a lone vehicle (speed factor 1, no dawdling, no signals, same clock), over the route's lane length incl. internal lanes; every trip inserted and finished inside the window, negative values kept |
//! | completion rate | completed / (entrances x flow x window hours) | completed / trips spawned inside the window |
//! | passages per hour | distinct vehicles per (signal, exit-lane key) seen on exit lanes, keys as the reference (lane change on an exit edge counts twice) | junction crossings (vehicle, signal) per hour |
//! | mean queue | mean number of vehicles on the approach lanes, moving or not | mean number of halting vehicles (< 0.1 m/s) on approach lanes |
//! | total travel time | sum of reference travel times over all spawned vehicles (partial, -1 per never-started vehicle) | vehicle-seconds in the network plus waiting for insertion during the window |
//!
//! Common to both: `outflow_veh_per_h` (exits per hour in the window);
//! `phase_switches_per_intersection_h` counts signal *state* changes (green->yellow and
//! yellow->green, as the reference's signal-statistics scripts do, so about twice the phase
//! changes); `mean_green_s` / `mean_red_s` / `max_red_s` are run lengths per link pooled over the
//! 12 links of every signal (window-clipped at the start, the run in progress at the end
//! dropped, yellow runs ignored); `max_red_occupied_s` is the longest wait of a continuously
//! occupied phase. A [`Summary`] holds the mean over seeds of each per-run value: its "median"
//! is the mean over seeds of per-run medians (the statistic the market model consumes); the
//! reference's benchmark rows are medians over seeds instead. Known differences from SUMO: the
//! free-flow time without dawdling is 0-9 s shorter than the reference minimum time; at 250-350
//! veh/h some seeds (about 1 in 10 with Max-Pressure / Priority Pass under reference rules) show
//! a local jam from a vehicle stuck in the wrong lane at a stop line while its lane's phase keeps
//! winning on occupancy, which inflates that run's mean delay (medians are robust).
//!
//! ## Performance
//!
//! Flat per-vehicle arrays, one vehicle list per lane (front first), a bitset of non-empty lanes,
//! halting counters per lane for the junction check, no allocation per vehicle and step (lists
//! only grow). `grid_sim bench` prints the 3x3 70-minute run time at 250 veh/h (wall and thread
//! CPU time), vehicle-updates per CPU-second and a 54 x 53 one-hour run with its peak RSS;
//! `cargo bench -p grid_sim` runs the criterion bench of the 3x3 run. Timings are never asserted
//! in tests. Runs are single-threaded; seeds and sweep cells run in parallel.
//!
//! ## No-pass figure and forecasts
//!
//! Because arrivals are common random numbers, "without pass" for one zone-hour is the same seeds
//! run under Max-Pressure (equivalently Priority Pass with gamma = 0). [`forecast`] returns,
//! each as the mean over seeds of per-run medians, the entitled and non-entitled delay per km
//! under Priority Pass (gamma, tau) and the all-vehicle delay per km under Max-Pressure;
//! [`forecast_with`] takes a full base configuration (rules, timing, flow profile, entitlement).
//!
//! ## CLI
//!
//! ```text
//! grid_sim run --grid 3x3 --controller fixed|max-pressure|priority-pass --flow 250 --gamma 0.2 --tau 0.8
//!              [--t-min 5 --t-auc 5 | --t-f1 12 --t-f2 7] [--seeds 10 | --seed 7]
//!              [--warmup 600 --duration 3600] [--rules paper|reference] [--metrics auto|reference|project]
//!              --format json|table
//! grid_sim sweep --flows 50:400:50 --gammas 0.1,0.2 --taus 0.5:1:0.1 --seeds 10 --out delays.csv [--threads N] [--rules ...]
//! grid_sim bench [--reps 10] [--skip-large] [--large-grid 54x53 --large-flow 600 --large-duration 3600]
//! ```
//!
//! `run` prints JSON with `config`, `seeds`, `metrics`, `per_seed`, `wall_s`. `sweep` writes one
//! row per (flow, gamma, tau) plus the Max-Pressure benchmark row (gamma = tau = 0) of every flow
//! (a group without vehicles falls back to the all-vehicles median); cells and seeds run in
//! parallel with rayon and the output does not depend on the thread count. Use `--rules
//! reference` for a table with the research's definitions. Bad parameters print one line on
//! stderr and exit with code 2.

pub mod config;
pub mod engine;
pub mod metrics;
pub mod network;
pub mod rng;
pub mod sweep;

pub use config::{
    default_timing, ConfigError, ControllerKind, Entitlement, MetricDefs, Rules, SimConfig, Timing,
};
pub use metrics::{GroupDelays, MeanMedian, Metrics, RunResult, SeedMetrics, Summary, TripRecord};
pub use network::Network;

use rayon::prelude::*;

/// Build the network a configuration runs on (3x3: the reference routes; other sizes: generated
/// shortest paths).
pub fn build_network(cfg: &SimConfig) -> Network {
    Network::build(cfg.rows, cfg.cols, true)
}

/// Run one simulation.
pub fn simulate(cfg: &SimConfig) -> Result<RunResult, ConfigError> {
    cfg.validate()?;
    let net = build_network(cfg);
    Ok(engine::run(cfg, &net))
}

/// Run one simulation on a prebuilt network (saves the network build when running many seeds).
pub fn simulate_on(cfg: &SimConfig, net: &Network) -> Result<RunResult, ConfigError> {
    cfg.validate()?;
    if net.rows != cfg.rows || net.cols != cfg.cols {
        return Err(ConfigError {
            param: "grid",
            message: format!(
                "network is {}x{} but the config asks for {}x{}",
                net.rows, net.cols, cfg.rows, cfg.cols
            ),
        });
    }
    Ok(engine::run(cfg, net))
}

/// Run `cfg` once per seed (in parallel with rayon) and average the metrics over seeds.
pub fn simulate_seeds(cfg: &SimConfig, seeds: &[u64]) -> Result<Summary, ConfigError> {
    cfg.validate()?;
    if seeds.is_empty() {
        return Err(ConfigError {
            param: "seeds",
            message: "at least one seed is needed".into(),
        });
    }
    let net = build_network(cfg);
    let per: Vec<SeedMetrics> = seeds
        .par_iter()
        .map(|&s| {
            let mut c = cfg.clone();
            c.seed = s;
            SeedMetrics {
                seed: s,
                metrics: engine::run(&c, &net).metrics,
            }
        })
        .collect();
    let ms: Vec<Metrics> = per.iter().map(|p| p.metrics).collect();
    Ok(Summary {
        seeds: seeds.to_vec(),
        metrics: metrics::mean_metrics(&ms),
        per_seed: per,
    })
}

/// Delay forecast for one zone-hour [s/km], each the mean over seeds of per-run medians.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Forecast {
    /// Entitled vehicles under Priority Pass (gamma, tau).
    pub entitled_s_per_km: f64,
    /// Non-entitled vehicles under Priority Pass (gamma, tau).
    pub non_entitled_s_per_km: f64,
    /// All vehicles under Max-Pressure with the same seeds (same arrivals): the "no pass" figure.
    pub without_pass_s_per_km: f64,
}

/// Forecast with the default configuration (paper rules, project metrics, default timing for the
/// flow). See [`forecast_with`].
pub fn forecast(
    rows: usize,
    cols: usize,
    flow: f64,
    gamma: f64,
    tau: f64,
    seeds: &[u64],
) -> Result<Forecast, ConfigError> {
    let base = SimConfig {
        rows,
        cols,
        flow_veh_h: flow,
        gamma,
        tau,
        ..SimConfig::default()
    };
    forecast_with(&base, seeds)
}

/// Forecast from a base configuration: Priority Pass with `base.gamma`/`base.tau` for the two
/// groups, and Max-Pressure (same seeds, hence the same arrivals and routes) for the figure
/// without pass. A group with no completed vehicle falls back to the all-vehicles median.
pub fn forecast_with(base: &SimConfig, seeds: &[u64]) -> Result<Forecast, ConfigError> {
    let mut pp = base.clone();
    pp.controller = ControllerKind::PriorityPass;
    let mut mp = base.clone();
    mp.controller = ControllerKind::MaxPressure;
    let a = simulate_seeds(&pp, seeds)?;
    let b = simulate_seeds(&mp, seeds)?;
    let all = a.metrics.delay_s_per_km.all.median.unwrap_or(f64::NAN);
    Ok(Forecast {
        entitled_s_per_km: a.metrics.delay_s_per_km.entitled.median.unwrap_or(all),
        non_entitled_s_per_km: a.metrics.delay_s_per_km.non_entitled.median.unwrap_or(all),
        without_pass_s_per_km: b.metrics.delay_s_per_km.all.median.unwrap_or(f64::NAN),
    })
}
