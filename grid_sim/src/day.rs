//! A whole day on one grid (issue 17 item 1): trips that start and end inside the grid as well
//! as at its boundary, with a demand that makes the vehicles on the road follow the research's
//! 24-hour curve.
//!
//! ## Demand model
//!
//! * **Target curve.** The reference's 24-hour Priority Pass run counts the vehicles on the road
//!   of its 3x3 every 300 s (`data/daily_vehicles_on_road_300s.csv`, column `running`). Per
//!   signal that is `running / 9`; for an R x C grid the target is `running * R * C / 9`, capped
//!   at the research's Manhattan peak scaled the same way (`45,000 * R * C / 2,862`; for the
//!   54 x 53 grid exactly the column `running_scaled_capped_45000`), times
//!   [`DayConfig::demand_scale`]. Between samples the curve is linear.
//! * **Departures.** Vehicles on the road N(t) obey dN/dt = lambda(t) - out(t), with out(t)
//!   the rate of trips leaving the road. The target N*(t) is the curve smoothed over
//!   [`DayConfig::smooth_s`] (the 300-s counts of a 3x3 scaled by 318 jump by hundreds of
//!   vehicles). The departure rate is decided every [`FEEDBACK_WINDOW_S`] seconds while the day
//!   runs ([`Feedback::rate`]): lambda = out~ + dN*/dt + (N* - N) / tau, at least 0, with out~
//!   the trips that left the road averaged over five minutes, N the vehicles on the road now
//!   and tau = [`DayConfig::feedback_s`]. The error N - N* then decays with time constant tau
//!   whatever the trips' durations: they grow tenfold from night to the congested peak, which
//!   no fixed estimate follows. Within a window the departures are Poisson(lambda) per second.
//!   * With `feedback_s = 0` the day is open loop, drawn up front: lambda(t) = N*(t) / T +
//!     dN*/dt with T = [`DayConfig::mean_trip_s`] (Little's law in its dynamic form). T is a
//!     free-flow estimate, so once the morning ramp slows the trips the open loop keeps
//!     drawing departures the grid cannot carry and locks it (18 x 18, seed 1: 1.27 M vehicles
//!     waiting to enter at midnight, 390 k of 1.69 M trips ended).
//!   * Vehicles waiting at their origin to enter a full lane are not on the road; the curve
//!     reports them beside it (`waiting`).
//! * **Jams.** A vehicle halted at the front of the same lane at [`JAM_CHECKS`] decisions in a
//!   row (over five minutes) leaves the road there (`jam_removals`; SUMO's time-to-teleport
//!   does the same after 300 s): it breaks the rings of full lanes, each waiting for room on
//!   the next, that otherwise lock part of a grid for the rest of the day.
//! * **Origins.** A departure enters at a boundary entrance with probability
//!   [`DayConfig::boundary_share`] (uniform over the entrances); otherwise it leaves the curb at
//!   the start of a block: lane 0 of an approach edge drawn uniformly over all approach edges
//!   of the grid (four per signal). Each origin has its own insertion queue.
//! * **Destinations.** From the signal the origin leads to (for an entrance its first signal),
//!   a block offset (dr, dc) uniform over [-R, R]^2 without (0, 0), R =
//!   [`DayConfig::radius_blocks`] (for an entrance the offset along its heading is taken
//!   inwards). Inside the grid the trip ends on arriving at that signal: the vehicle leaves the
//!   road when it enters one of the signal's approach lanes (it parks at the start of the
//!   block). Outside the grid it ends at the exit where the straight line leaves the grid (the
//!   row side first), so trips near the boundary also leave the grid.
//! * **Routes.** Shortest paths to the destination over (signal, heading) states, the cost of
//!   the route generator (signals passed, then turns, then lefts), taken movement by movement
//!   from a cost-to-go table per destination (the tables of the rerouting); a vehicle that gives
//!   a movement up (wrong lane, spill-back) continues on the shortest path from where it is.
//! * **Randomness.** The demand (departure times, origins, destinations, speed factors,
//!   entitlement uniforms) is drawn from the seed's demand stream, window by window from the
//!   state at the window's start, which does not depend on the number of threads; the dawdling
//!   of the Krauss model uses a hash of (seed, vehicle, second) instead of a sequential stream.
//!   Nothing random depends on the order in which lanes are updated or on the number of threads.
//!
//! The signals run the configured controller and rules; timing defaults follow
//! `SimConfig::flow_veh_h` as for every run.

use crate::config::{ConfigError, SimConfig};
use crate::engine::{
    run_online, run_plan, PlanOutcome, RoadSample, RoadState, Spawn, TripChunk, TripPlan,
};
use crate::network::{Network, SegKind};
use crate::rng::Rng;
use serde::Serialize;

/// Research's Manhattan peak of vehicles on the road and the signals of the 54 x 53 grid.
pub const MANHATTAN_PEAK: f64 = 45_000.0;
pub const MANHATTAN_SIGNALS: f64 = 2_862.0;
/// Sampling period of the reference curve [s].
pub const SAMPLE_S: i64 = 300;

const STREAM_DAY_DEMAND: u64 = 11;

/// Day-mode parameters.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct DayConfig {
    /// Simulated hours from midnight (at most 24).
    pub hours: f64,
    /// Factor on the target curve (1 = the research's curve).
    pub demand_scale: f64,
    /// Mean trip duration T [s] of the open loop's departure rate lambda = N/T + dN/dt (with
    /// the feedback, only the first window's estimate of the trips leaving); `None` = from the
    /// trip lengths: [`DayConfig::trip_base_s`] + [`DayConfig::s_per_block`] x the mean number
    /// of blocks of the OD model on this grid.
    pub mean_trip_s: Option<f64>,
    /// Fixed part of the estimated trip duration [s] (insertion, last block).
    pub trip_base_s: f64,
    /// Seconds per block of the estimated trip duration (100 m at free speed is 7 s; signals
    /// and queues add the rest).
    pub s_per_block: f64,
    /// Smoothing window of the target curve before the derivative [s].
    pub smooth_s: f64,
    /// Share of departures at boundary entrances.
    pub boundary_share: f64,
    /// Destination offset range R [blocks]; `None` = half the longer grid side, within [2, 30].
    pub radius_blocks: Option<i64>,
    /// Time constant [s] of the feedback that keeps the vehicles on the road on the target
    /// (see the module docs); 0 = open loop, departures from the estimated trip duration alone.
    pub feedback_s: f64,
}

impl Default for DayConfig {
    fn default() -> Self {
        DayConfig {
            hours: 24.0,
            demand_scale: 1.0,
            mean_trip_s: None,
            trip_base_s: 5.0,
            s_per_block: 14.0,
            smooth_s: 1800.0,
            boundary_share: 0.2,
            radius_blocks: None,
            feedback_s: 300.0,
        }
    }
}

/// The reference's vehicles on the road of its 3x3 every 300 s (`running`), 288 values.
pub fn reference_running_3x3() -> Vec<f64> {
    const CSV: &str = include_str!("../data/daily_vehicles_on_road_300s.csv");
    let mut lines = CSV.lines();
    let head: Vec<&str> = lines.next().unwrap_or("").split(',').collect();
    let col = head.iter().position(|h| *h == "running").unwrap_or(4);
    lines
        .filter_map(|l| l.split(',').nth(col).and_then(|x| x.parse::<f64>().ok()))
        .collect()
}

/// Target vehicles on the road of an R x C grid every 300 s (before `demand_scale`).
pub fn reference_curve(rows: usize, cols: usize) -> Vec<f64> {
    let n = (rows * cols) as f64;
    let cap = MANHATTAN_PEAK * n / MANHATTAN_SIGNALS;
    reference_running_3x3()
        .iter()
        .map(|r| (r * n / 9.0).min(cap))
        .collect()
}

/// Linear interpolation of a 300-s curve at second `t` (the last value extends).
fn at(curve: &[f64], t: f64) -> f64 {
    let x = t / SAMPLE_S as f64;
    let i = x.floor().max(0.0) as usize;
    if i + 1 >= curve.len() {
        return *curve.last().unwrap_or(&0.0);
    }
    let f = x - i as f64;
    curve[i] * (1.0 - f) + curve[i + 1] * f
}

/// The target curve (times `demand_scale`) for every second from 0 to `horizon + 1`, smoothed
/// by a centred moving average over [`DayConfig::smooth_s`].
pub fn smoothed_target(dc: &DayConfig, curve: &[f64], horizon: usize) -> Vec<f64> {
    let raw: Vec<f64> = (0..=horizon + 1)
        .map(|t| at(curve, t as f64) * dc.demand_scale)
        .collect();
    let w = (dc.smooth_s / 2.0).round().max(0.0) as i64;
    let mut pre = vec![0.0; raw.len() + 1];
    for (i, x) in raw.iter().enumerate() {
        pre[i + 1] = pre[i] + x;
    }
    let n = raw.len() as i64;
    (0..n)
        .map(|i| {
            let a = (i - w).max(0);
            let b = (i + w).min(n - 1);
            (pre[b as usize + 1] - pre[a as usize]) / (b - a + 1) as f64
        })
        .collect()
}

/// Open-loop departure rate [veh/s] for every second of the day with mean trip duration
/// `mean_trip_s` (see the module docs).
pub fn departure_rates(
    dc: &DayConfig,
    curve: &[f64],
    horizon: usize,
    mean_trip_s: f64,
) -> Vec<f64> {
    let smooth = smoothed_target(dc, curve, horizon);
    (0..horizon)
        .map(|t| (smooth[t] / mean_trip_s + (smooth[t + 1] - smooth[t])).max(0.0))
        .collect()
}

/// Seconds between two decisions of the feedback demand.
pub const FEEDBACK_WINDOW_S: i64 = 60;

/// The feedback demand's departure rate for one window (see the module docs).
#[derive(Clone, Debug)]
pub struct Feedback {
    /// Smoothed target per second.
    target: Vec<f64>,
    tau_s: f64,
    /// Estimated rate of trips leaving the road [veh/s] (moving average) and the trips ended
    /// at the last decision.
    out_rate: f64,
    ended: u64,
}

impl Feedback {
    pub fn new(target: Vec<f64>, tau_s: f64, mean_trip_s: f64) -> Self {
        let out_rate = target.first().copied().unwrap_or(0.0) / mean_trip_s.max(1.0);
        Feedback {
            target,
            tau_s,
            out_rate,
            ended: 0,
        }
    }

    /// Departure rate [veh/s] for the window `[st.t_s, st.t_s + window_s)`: the trips leaving
    /// the road, plus the target's slope, plus the gap to the target over the time constant.
    pub fn rate(&mut self, st: &RoadState, window_s: i64) -> f64 {
        let w = window_s.max(1) as f64;
        if st.t_s > 0 {
            let out_w = (st.ended - self.ended) as f64 / w;
            let alpha = (w / OUT_AVERAGE_S).min(1.0);
            self.out_rate += alpha * (out_w - self.out_rate);
        }
        self.ended = st.ended;
        let at = |t: i64| {
            let i = (t.max(0) as usize).min(self.target.len().saturating_sub(1));
            self.target.get(i).copied().unwrap_or(0.0)
        };
        let (t0, t1) = (st.t_s, st.t_s + window_s);
        let slope = (at(t1) - at(t0)) / w;
        let n = st.on_road as f64;
        let gap = at(t0 + window_s / 2) - n;
        (self.out_rate + slope + gap / self.tau_s).max(0.0)
    }
}

/// A vehicle halted at the front of its lane at this many feedback decisions in a row (over
/// five minutes) is taken off the road: the jam time-out of [`run_online`].
pub const JAM_CHECKS: u32 = 6;

/// Averaging time [s] of the rate of trips leaving the road.
const OUT_AVERAGE_S: f64 = 300.0;

/// Poisson(m) draw by inversion (m is at most a few hundred per second; for large m the
/// normal approximation, rounded).
fn poisson(rng: &mut Rng, m: f64) -> usize {
    if m <= 0.0 {
        return 0;
    }
    if m > 60.0 {
        return (m + m.sqrt() * rng.normal()).round().max(0.0) as usize;
    }
    let u = rng.uniform();
    let mut p = (-m).exp();
    let mut cdf = p;
    let mut k = 0usize;
    while u > cdf && k < 1000 {
        k += 1;
        p *= m / k as f64;
        cdf += p;
    }
    k
}

/// Destination offset range R of a grid (see [`DayConfig::radius_blocks`]).
pub fn radius(dc: &DayConfig, net: &Network) -> i64 {
    dc.radius_blocks
        .unwrap_or_else(|| {
            (net.rows.max(net.cols) as f64 / 2.0)
                .round()
                .clamp(2.0, 30.0) as i64
        })
        .max(1)
}

/// Origins of a grid: the entrances' entry lanes, then lane 0 of every approach edge.
pub fn origin_lanes(net: &Network) -> Vec<u32> {
    let mut o: Vec<u32> = net.entrances.iter().map(|e| e.entry_lane).collect();
    for (i, sg) in net.segs.iter().enumerate() {
        if sg.kind == SegKind::Approach && sg.lane == 0 {
            o.push(i as u32);
        }
    }
    o
}

/// One trip of the OD model: (origin queue, destination, blocks to drive), or `None` when the
/// draw gives the origin's own signal.
fn draw_trip(
    rng: &mut Rng,
    net: &Network,
    origins: &[u32],
    boundary_share: f64,
    r: i64,
) -> Option<(usize, usize, i64)> {
    let (rows, cols) = (net.rows as i64, net.cols as i64);
    let n_ent = net.entrances.len();
    let n_int = origins.len() - n_ent;
    let boundary = n_int == 0 || rng.uniform() < boundary_share;
    let o = if boundary {
        rng.below(n_ent)
    } else {
        n_ent + rng.below(n_int)
    };
    let lane = &net.segs[origins[o] as usize];
    let sg = if lane.kind == SegKind::Entry {
        &net.segs[lane.next as usize]
    } else {
        lane
    };
    let (r0, c0) = net.sig_rc(sg.sig);
    let (r0, c0) = (r0 as i64, c0 as i64);
    let (mut dr, mut dc) = (0i64, 0i64);
    while dr == 0 && dc == 0 {
        dr = rng.below((2 * r + 1) as usize) as i64 - r;
        dc = rng.below((2 * r + 1) as usize) as i64 - r;
    }
    if boundary {
        // inwards along the entrance's heading (0 N, 1 E, 2 S, 3 W)
        match sg.heading {
            0 => dr = -dr.abs(),
            1 => dc = dc.abs(),
            2 => dr = dr.abs(),
            _ => dc = -dc.abs(),
        }
    }
    let (tr, tc) = (r0 + dr, c0 + dc);
    let cl = |x: i64, n: i64| x.clamp(0, n - 1);
    let (dest, blocks) = if tr < 0 {
        let c = cl(tc, cols);
        (net.exit_index(0, c as usize, 0), r0 + 1 + (c - c0).abs())
    } else if tr >= rows {
        let c = cl(tc, cols);
        (
            net.exit_index(rows as usize - 1, c as usize, 2),
            rows - r0 + (c - c0).abs(),
        )
    } else if tc < 0 {
        (net.exit_index(tr as usize, 0, 3), c0 + 1 + dr.abs())
    } else if tc >= cols {
        (
            net.exit_index(tr as usize, cols as usize - 1, 1),
            cols - c0 + dr.abs(),
        )
    } else {
        let d = (tr * cols + tc) as usize;
        if d == sg.sig as usize {
            return None;
        }
        (n_ent + d, dr.abs() + dc.abs())
    };
    Some((o, dest, blocks))
}

/// Mean trip duration T used for the departure rate (see [`DayConfig::mean_trip_s`]).
pub fn mean_trip_s(dc: &DayConfig, net: &Network, seed: u64) -> f64 {
    if let Some(t) = dc.mean_trip_s {
        return t;
    }
    let origins = origin_lanes(net);
    let r = radius(dc, net);
    let mut rng = Rng::new(seed, STREAM_DAY_DEMAND + 1);
    let (mut b, mut n) = (0.0, 0usize);
    for _ in 0..20_000 {
        if let Some((_, _, k)) = draw_trip(&mut rng, net, &origins, dc.boundary_share, r) {
            b += k as f64;
            n += 1;
        }
    }
    dc.trip_base_s + dc.s_per_block * b / n.max(1) as f64
}

/// Draw the departures of seconds `t0..t1` at rate `rate(t)` into `chunk`.
#[allow(clippy::too_many_arguments)]
fn draw_window(
    rng: &mut Rng,
    net: &Network,
    dc: &DayConfig,
    origins: &[u32],
    r: i64,
    (t0, t1): (usize, usize),
    rate: impl Fn(usize) -> f64,
    chunk: &mut TripChunk,
) {
    for t in t0..t1 {
        for _ in 0..poisson(rng, rate(t)) {
            let Some((o, dest, _)) = draw_trip(rng, net, origins, dc.boundary_share, r) else {
                continue;
            };
            let u_ent = rng.uniform();
            let z = rng.normal();
            chunk.spawns.push(Spawn {
                t: t as u32,
                entrance: 0,
                route: 0,
                u_entitle: u_ent,
                speed_factor: (1.0 + 0.1 * z).clamp(0.2, 2.0),
            });
            chunk.origin.push(o as u32);
            chunk.dest.push(dest as u32);
        }
    }
}

/// The day's trips drawn up front, open loop (deterministic for the seed).
pub fn day_plan(cfg: &SimConfig, dc: &DayConfig, net: &Network) -> TripPlan {
    let horizon = (dc.hours * 3600.0).round() as usize;
    let curve = reference_curve(net.rows, net.cols);
    let rates = departure_rates(dc, &curve, horizon, mean_trip_s(dc, net, cfg.seed));
    let mut rng = Rng::new(cfg.seed, STREAM_DAY_DEMAND);
    let origin_lanes = origin_lanes(net);
    let mut chunk = TripChunk::default();
    let r = radius(dc, net);
    draw_window(
        &mut rng,
        net,
        dc,
        &origin_lanes,
        r,
        (0, horizon),
        |t| rates[t],
        &mut chunk,
    );
    TripPlan {
        spawns: chunk.spawns,
        origin: chunk.origin,
        dest: chunk.dest,
        origin_lanes,
        sample_every_s: SAMPLE_S,
    }
}

/// Run the day with the feedback demand: every [`FEEDBACK_WINDOW_S`] the departures of the
/// next window are drawn at [`Feedback::rate`].
fn run_feedback(cfg: &SimConfig, dc: &DayConfig, net: &Network) -> (TripPlan, PlanOutcome) {
    let horizon = (dc.hours * 3600.0).round() as usize;
    let curve = reference_curve(net.rows, net.cols);
    let target = smoothed_target(dc, &curve, horizon);
    let mean_trip = mean_trip_s(dc, net, cfg.seed);
    // trips of the day if the road follows the target (vehicle-seconds over the mean trip), with
    // a margin: the per-vehicle arrays are reserved for them once (no effect on results)
    let expected = (target.iter().sum::<f64>() / mean_trip.max(1.0) * 1.5).min(2e7) as usize;
    let mut fb = Feedback::new(target, dc.feedback_s, mean_trip);
    let mut rng = Rng::new(cfg.seed, STREAM_DAY_DEMAND);
    let origins = origin_lanes(net);
    let r = radius(dc, net);
    run_online(
        cfg,
        net,
        origins.clone(),
        SAMPLE_S,
        (FEEDBACK_WINDOW_S, JAM_CHECKS),
        |st: &RoadState| {
            let mut chunk = TripChunk::default();
            let t0 = st.t_s as usize;
            if t0 == 0 {
                chunk.reserve = expected;
            }
            let t1 = (t0 + FEEDBACK_WINDOW_S as usize).min(horizon);
            if t0 < t1 {
                let m = fb.rate(st, FEEDBACK_WINDOW_S);
                draw_window(&mut rng, net, dc, &origins, r, (t0, t1), |_| m, &mut chunk);
            }
            chunk
        },
    )
}

/// Figures of a day run.
#[derive(Clone, Debug, Serialize)]
pub struct DayMetrics {
    pub vehicles_spawned: f64,
    /// Spawned at a boundary entrance / at the start of a block inside the grid.
    pub spawned_at_boundary: f64,
    pub spawned_inside: f64,
    /// Trips ending at a boundary exit / on arriving at a signal inside the grid (planned).
    pub destined_to_boundary: f64,
    pub destined_inside: f64,
    /// Trips that ended during the day (left the road at their destination).
    pub vehicles_completed: f64,
    /// Vehicles taken off the road by the jam time-out (see [`JAM_CHECKS`]); not completed.
    pub jam_removals: f64,
    /// Of those, trips that started and ended inside the grid.
    pub completed_inside_to_inside: f64,
    /// Mean time on the road of the completed trips [s].
    pub mean_trip_s: f64,
    pub vehicles_on_road_peak: f64,
    pub vehicles_on_road_peak_t_s: f64,
    pub vehicles_in_network_at_end: f64,
    pub vehicles_waiting_insertion_at_end: f64,
    pub vehicle_updates: f64,
    pub wrong_lane_reroutes: f64,
    pub passages_per_h: f64,
    pub mean_green_s: f64,
    pub max_red_occupied_s: f64,
}

/// One 300-s point of the on-road curve with the reference's value.
#[derive(Clone, Debug, Serialize)]
pub struct OnRoadPoint {
    pub t_s: i64,
    pub vehicles: u32,
    pub waiting: u32,
    pub reference: f64,
}

/// Closeness of the simulated on-road curve to the reference.
#[derive(Clone, Debug, Serialize)]
pub struct CurveFit {
    pub peak: f64,
    pub peak_t_s: i64,
    pub reference_peak: f64,
    pub reference_peak_t_s: i64,
    /// Mean over the points with a reference of at least 5 % of its peak of
    /// |sim - ref| / ref.
    pub mean_abs_rel_error: f64,
    /// Mean of sim and of ref over the points.
    pub mean_vehicles: f64,
    pub reference_mean_vehicles: f64,
}

/// Result of [`simulate_day`].
#[derive(Clone, Debug, Serialize)]
pub struct DayResult {
    /// Mean trip duration T the departure rate used [s].
    pub mean_trip_model_s: f64,
    pub metrics: DayMetrics,
    pub fit: CurveFit,
    pub on_road_300s: Vec<OnRoadPoint>,
}

/// Run a day (or its first `dc.hours`) on `cfg`'s grid with `cfg`'s controller; `cfg.warmup_s`
/// and `cfg.duration_s` are replaced by 0 and the day's length.
pub fn simulate_day(cfg: &SimConfig, dc: &DayConfig) -> Result<DayResult, ConfigError> {
    if !(dc.hours.is_finite() && dc.hours > 0.0 && dc.hours <= 24.0) {
        return Err(ConfigError {
            param: "hours",
            message: format!("must be in (0, 24], got {}", dc.hours),
        });
    }
    let bad = |p: &'static str, m: &str| {
        Err(ConfigError {
            param: p,
            message: m.into(),
        })
    };
    if !(dc.demand_scale.is_finite() && dc.demand_scale >= 0.0) {
        return bad("demand_scale", "must be >= 0");
    }
    if dc.mean_trip_s.is_some_and(|t| !(t.is_finite() && t >= 1.0)) {
        return bad("mean_trip", "must be >= 1 s");
    }
    if !(0.0..=1.0).contains(&dc.boundary_share) {
        return bad("boundary_share", "must be in [0, 1]");
    }
    let mut c = cfg.clone();
    c.warmup_s = 0.0;
    c.duration_s = (dc.hours * 3600.0).round().max(1.0);
    c.flow_profile = None;
    c.od_weights = None;
    c.validate()?;
    if !(dc.feedback_s.is_finite() && dc.feedback_s >= 0.0) {
        return bad("feedback", "must be >= 0 s (0 = open loop)");
    }
    if dc.feedback_s > 0.0
        && !matches!(
            c.entitlement,
            crate::config::Entitlement::Bernoulli | crate::config::Entitlement::Shares(_)
        )
    {
        return bad(
            "feedback",
            "the feedback demand draws entitlements per vehicle (gamma or level shares)",
        );
    }
    let net = crate::build_network(&c);
    let (plan, out) = if dc.feedback_s > 0.0 {
        run_feedback(&c, dc, &net)
    } else {
        let plan = day_plan(&c, dc, &net);
        let out = run_plan(&c, &net, &plan);
        (plan, out)
    };
    let mut res = summarize(&net, dc, &plan, &out);
    res.mean_trip_model_s = mean_trip_s(dc, &net, c.seed);
    Ok(res)
}

fn summarize(net: &Network, dc: &DayConfig, plan: &TripPlan, out: &PlanOutcome) -> DayResult {
    let n_ent = net.entrances.len();
    let nv = plan.spawns.len();
    let m = &out.result.metrics;
    let (mut ob, mut db) = (0usize, 0usize);
    let (mut done, mut ii, mut tsum) = (0usize, 0usize, 0.0f64);
    let mut removed = vec![false; nv];
    for &v in &out.jam_removed {
        removed[v as usize] = true;
    }
    for (v, &gone) in removed.iter().enumerate() {
        let ob_v = (plan.origin[v] as usize) < n_ent;
        let db_v = (plan.dest[v] as usize) < n_ent;
        ob += ob_v as usize;
        db += db_v as usize;
        if out.leave_s[v] >= 0 && out.insert_s[v] >= 0 && !gone {
            done += 1;
            ii += (!ob_v && !db_v) as usize;
            tsum += (out.leave_s[v] - out.insert_s[v]) as f64;
        }
    }
    let reference: Vec<f64> = reference_curve(net.rows, net.cols)
        .iter()
        .map(|x| x * dc.demand_scale)
        .collect();
    let points: Vec<OnRoadPoint> = out
        .on_road
        .iter()
        .map(|s: &RoadSample| OnRoadPoint {
            t_s: s.t_s,
            vehicles: s.vehicles,
            waiting: s.waiting,
            reference: reference
                .get((s.t_s / SAMPLE_S) as usize)
                .copied()
                .unwrap_or(0.0),
        })
        .collect();
    let fit = curve_fit(&points);
    DayResult {
        mean_trip_model_s: 0.0,
        metrics: DayMetrics {
            vehicles_spawned: nv as f64,
            spawned_at_boundary: ob as f64,
            spawned_inside: (nv - ob) as f64,
            destined_to_boundary: db as f64,
            destined_inside: (nv - db) as f64,
            vehicles_completed: done as f64,
            jam_removals: out.jam_removed.len() as f64,
            completed_inside_to_inside: ii as f64,
            mean_trip_s: if done > 0 { tsum / done as f64 } else { 0.0 },
            vehicles_on_road_peak: fit.peak,
            vehicles_on_road_peak_t_s: fit.peak_t_s as f64,
            vehicles_in_network_at_end: m.vehicles_in_network_at_end,
            vehicles_waiting_insertion_at_end: m.vehicles_waiting_insertion_at_end,
            vehicle_updates: m.vehicle_updates,
            wrong_lane_reroutes: m.wrong_lane_reroutes,
            passages_per_h: m.passages_per_h,
            mean_green_s: m.mean_green_s,
            max_red_occupied_s: m.max_red_occupied_s,
        },
        fit,
        on_road_300s: points,
    }
}

/// Peak and mean absolute relative error of a simulated curve against its reference.
pub fn curve_fit(points: &[OnRoadPoint]) -> CurveFit {
    let mut f = CurveFit {
        peak: 0.0,
        peak_t_s: 0,
        reference_peak: 0.0,
        reference_peak_t_s: 0,
        mean_abs_rel_error: 0.0,
        mean_vehicles: 0.0,
        reference_mean_vehicles: 0.0,
    };
    for p in points {
        if p.vehicles as f64 > f.peak {
            f.peak = p.vehicles as f64;
            f.peak_t_s = p.t_s;
        }
        if p.reference > f.reference_peak {
            f.reference_peak = p.reference;
            f.reference_peak_t_s = p.t_s;
        }
    }
    let (mut e, mut n) = (0.0, 0usize);
    for p in points {
        f.mean_vehicles += p.vehicles as f64;
        f.reference_mean_vehicles += p.reference;
        if p.reference >= 0.05 * f.reference_peak && p.reference > 0.0 {
            e += (p.vehicles as f64 - p.reference).abs() / p.reference;
            n += 1;
        }
    }
    if !points.is_empty() {
        f.mean_vehicles /= points.len() as f64;
        f.reference_mean_vehicles /= points.len() as f64;
    }
    if n > 0 {
        f.mean_abs_rel_error = e / n as f64;
    }
    f
}
