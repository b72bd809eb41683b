//! Metric types, per-run results and seed aggregation.

use serde::{Deserialize, Serialize};

/// Mean and median of a delay sample [s/km]; `None` when the group has no completed vehicle.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct MeanMedian {
    pub mean: Option<f64>,
    pub median: Option<f64>,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct GroupDelays {
    pub all: MeanMedian,
    pub entitled: MeanMedian,
    pub non_entitled: MeanMedian,
}

/// Metrics of one run (or, in a [`Summary`], the mean over seeds of the per-run values: the
/// "median" fields are then means over seeds of per-run medians).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    pub delay_s_per_km: GroupDelays,
    /// Reference defs: keyed exit-lane passages per hour summed over signals. Project defs:
    /// distinct (vehicle, signal) junction crossings per hour.
    pub passages_per_h: f64,
    /// Vehicles leaving the network through exits per hour of the recording window.
    pub outflow_veh_per_h: f64,
    /// Reference defs: completed / (entrances x expected flow over the window). Project defs:
    /// trips inserted and finished inside the window / trips spawned inside the window.
    pub completion_rate: f64,
    /// Reference defs: time-mean number of vehicles on all approach lanes (moving or not).
    /// Project defs: time-mean number of halting vehicles (speed < 0.1 m/s) on approach lanes.
    pub mean_queue_veh: f64,
    /// Reference defs: sum of reference travel-time fields (partial times, -1 per never-started
    /// vehicle). Project defs: vehicle-seconds in the network plus waiting for insertion, over the
    /// recording window.
    pub total_travel_time_s: f64,
    /// Signal state changes (green->yellow and yellow->green) per intersection and hour, as the
    /// reference's signal-statistics scripts count them (a phase change makes two).
    pub phase_switches_per_intersection_h: f64,
    /// Mean green run per link [s] (runs pooled over the 12 links of every signal, window-clipped).
    pub mean_green_s: f64,
    pub mean_red_s: f64,
    /// Longest red run of any link (links without demand included: under the paper rules an unused
    /// phase may stay red indefinitely).
    pub max_red_s: f64,
    /// Longest time a phase continuously occupied (at least one vehicle on its approach lanes)
    /// waited for its green (yellow counted as red; waits ending inside the recording window). The
    /// paper rules bound it by the maximum red (120 s) as a hard guarantee (deadline planning, see
    /// the crate docs); the reference rules do not bound it.
    pub max_red_occupied_s: f64,
    /// Vehicles spawned over the whole run (warm-up included).
    pub vehicles_spawned: f64,
    /// Completed vehicles (those the delay statistics are over).
    pub vehicles_completed: f64,
    pub completed_entitled: f64,
    pub completed_non_entitled: f64,
    /// Vehicles spawned inside the recording window.
    pub vehicles_spawned_in_window: f64,
    pub vehicles_in_network_at_end: f64,
    pub vehicles_waiting_insertion_at_end: f64,
    /// Vehicle-steps simulated (one per vehicle in the network per second).
    pub vehicle_updates: f64,
    /// Time-mean number of vehicles in the network over the recording window.
    pub mean_vehicles_in_network: f64,
    /// Vehicles that gave up a blocked lane change at a stop line and were rerouted (whole run;
    /// see [`crate::SimConfig::wrong_lane_timeout_s`]).
    #[serde(default)]
    pub wrong_lane_reroutes: f64,
    /// Of those, vehicles that left the grid by another exit than their own (held at the line on
    /// green in front of a full lane with no movement towards their destination that has room,
    /// for [`crate::engine::GIVE_UP_TIMEOUTS`] time-outs; the gridlock breaker).
    #[serde(default)]
    pub early_exits: f64,
    /// Delay per km by entitlement level: index 0 = not entitled, 1, 2, and 3 = level 3 or higher
    /// ([`crate::Entitlement::Levels`]; otherwise only 0 and 1 are filled).
    #[serde(default)]
    pub delay_by_level_s_per_km: [MeanMedian; 4],
}

/// One spawned vehicle.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TripRecord {
    /// Spawn order index (the reference's `v_<k>`).
    pub vehicle: u32,
    pub entrance: u16,
    pub route: u32,
    pub entitled: bool,
    /// Entitlement level (0 = not entitled, 1 = pass, higher = higher priority).
    #[serde(default)]
    pub level: u8,
    /// Spawn time [s].
    pub depart_s: f64,
    /// Time the vehicle left the network [s] (`None` if it did not).
    pub arrive_s: Option<f64>,
    /// Route distance used for delay per km [m].
    pub distance_m: f64,
    /// Delay per km if the vehicle counts as completed under the run's metric definitions.
    pub delay_s_per_km: Option<f64>,
    pub signals_passed: u16,
    /// Insertion time [s] (`None` if still waiting at the end).
    pub insert_s: Option<f64>,
}

/// Result of one run.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RunResult {
    pub seed: u64,
    pub metrics: Metrics,
    /// One record per spawned vehicle, only when `record_trips`.
    pub trips: Vec<TripRecord>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SeedMetrics {
    pub seed: u64,
    pub metrics: Metrics,
}

/// Mean over seeds plus the per-seed metrics.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub seeds: Vec<u64>,
    pub metrics: Metrics,
    pub per_seed: Vec<SeedMetrics>,
}

fn mean_opt(v: impl Iterator<Item = Option<f64>>) -> Option<f64> {
    let (mut s, mut n) = (0.0, 0usize);
    for x in v.flatten() {
        s += x;
        n += 1;
    }
    if n == 0 {
        None
    } else {
        Some(s / n as f64)
    }
}

fn mean_mm(ms: &[&MeanMedian]) -> MeanMedian {
    MeanMedian {
        mean: mean_opt(ms.iter().map(|m| m.mean)),
        median: mean_opt(ms.iter().map(|m| m.median)),
    }
}

/// Mean over runs of every metric (delay means/medians over the runs that have the group).
pub fn mean_metrics(ms: &[Metrics]) -> Metrics {
    if ms.is_empty() {
        return Metrics::default();
    }
    let n = ms.len() as f64;
    let avg = |f: &dyn Fn(&Metrics) -> f64| ms.iter().map(f).sum::<f64>() / n;
    Metrics {
        delay_s_per_km: GroupDelays {
            all: mean_mm(&ms.iter().map(|m| &m.delay_s_per_km.all).collect::<Vec<_>>()),
            entitled: mean_mm(
                &ms.iter()
                    .map(|m| &m.delay_s_per_km.entitled)
                    .collect::<Vec<_>>(),
            ),
            non_entitled: mean_mm(
                &ms.iter()
                    .map(|m| &m.delay_s_per_km.non_entitled)
                    .collect::<Vec<_>>(),
            ),
        },
        passages_per_h: avg(&|m| m.passages_per_h),
        outflow_veh_per_h: avg(&|m| m.outflow_veh_per_h),
        completion_rate: avg(&|m| m.completion_rate),
        mean_queue_veh: avg(&|m| m.mean_queue_veh),
        total_travel_time_s: avg(&|m| m.total_travel_time_s),
        phase_switches_per_intersection_h: avg(&|m| m.phase_switches_per_intersection_h),
        mean_green_s: avg(&|m| m.mean_green_s),
        mean_red_s: avg(&|m| m.mean_red_s),
        max_red_s: avg(&|m| m.max_red_s),
        max_red_occupied_s: avg(&|m| m.max_red_occupied_s),
        vehicles_spawned: avg(&|m| m.vehicles_spawned),
        vehicles_completed: avg(&|m| m.vehicles_completed),
        completed_entitled: avg(&|m| m.completed_entitled),
        completed_non_entitled: avg(&|m| m.completed_non_entitled),
        vehicles_spawned_in_window: avg(&|m| m.vehicles_spawned_in_window),
        vehicles_in_network_at_end: avg(&|m| m.vehicles_in_network_at_end),
        vehicles_waiting_insertion_at_end: avg(&|m| m.vehicles_waiting_insertion_at_end),
        vehicle_updates: avg(&|m| m.vehicle_updates),
        mean_vehicles_in_network: avg(&|m| m.mean_vehicles_in_network),
        wrong_lane_reroutes: avg(&|m| m.wrong_lane_reroutes),
        early_exits: avg(&|m| m.early_exits),
        delay_by_level_s_per_km: std::array::from_fn(|l| {
            mean_mm(
                &ms.iter()
                    .map(|m| &m.delay_by_level_s_per_km[l])
                    .collect::<Vec<_>>(),
            )
        }),
    }
}

/// Mean and median of a sample (population statistics); `None` for an empty sample.
pub fn mean_median(v: &mut [f64]) -> MeanMedian {
    if v.is_empty() {
        return MeanMedian::default();
    }
    let mean = v.iter().sum::<f64>() / v.len() as f64;
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let n = v.len();
    let median = if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    };
    MeanMedian {
        mean: Some(mean),
        median: Some(median),
    }
}
