//! The day mode (issue 17 item 1): trips inside the grid, the on-road curve's shape, and results
//! that do not depend on the number of threads.

use grid_sim::day::{simulate_day, DayConfig, DayResult};
use grid_sim::SimConfig;

fn day(rows: usize, cols: usize, hours: f64, scale: f64, threads: usize) -> DayResult {
    let cfg = SimConfig {
        rows,
        cols,
        seed: 3,
        ..SimConfig::default()
    };
    let dc = DayConfig {
        hours,
        demand_scale: scale,
        ..DayConfig::default()
    };
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
        .install(|| simulate_day(&cfg, &dc).unwrap())
}

#[test]
fn day_results_do_not_depend_on_threads() {
    // 16x16, the first 2 hours
    let runs: Vec<String> = [1, 2, 3]
        .iter()
        .map(|&n| {
            let r = day(16, 16, 2.0, 1.0, n);
            assert!(r.metrics.vehicles_spawned > 1000.0);
            serde_json::to_string(&(&r.metrics, &r.on_road_300s)).unwrap()
        })
        .collect();
    assert_eq!(runs[0], runs[1], "1 vs 2 threads");
    assert_eq!(runs[0], runs[2], "1 vs 3 threads");
}

#[test]
fn trips_start_and_end_inside_and_follow_the_daily_profile() {
    let r = day(6, 6, 10.0, 1.0, 2);
    let m = &r.metrics;
    assert!(m.spawned_inside > 0.5 * m.vehicles_spawned, "{:?}", m);
    assert!(m.spawned_at_boundary > 0.0, "{:?}", m);
    assert!(m.destined_inside > 0.3 * m.vehicles_spawned, "{:?}", m);
    assert!(m.completed_inside_to_inside > 0.0, "{:?}", m);
    let mean = |a: i64, b: i64| {
        let p: Vec<f64> = r
            .on_road_300s
            .iter()
            .filter(|p| p.t_s >= a * 3600 && p.t_s < b * 3600)
            .map(|p| p.vehicles as f64)
            .collect();
        p.iter().sum::<f64>() / p.len() as f64
    };
    let (night, morning_peak) = (mean(1, 5), mean(8, 10));
    assert!(
        morning_peak > 2.5 * night,
        "on road 08-10 h {} vs 01-05 h {}",
        morning_peak,
        night
    );
    // every 300 s from 0 to 10 h
    assert_eq!(r.on_road_300s.len(), 121);
    assert!(r.on_road_300s.iter().all(|p| p.t_s % 300 == 0));
}

fn day_fb(rows: usize, cols: usize, hours: f64, feedback_s: f64) -> DayResult {
    let cfg = SimConfig {
        rows,
        cols,
        seed: 3,
        ..SimConfig::default()
    };
    let dc = DayConfig {
        hours,
        feedback_s,
        ..DayConfig::default()
    };
    rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap()
        .install(|| simulate_day(&cfg, &dc).unwrap())
}

#[test]
fn the_feedback_demand_keeps_the_road_on_the_reference_curve_where_the_open_loop_locks() {
    // the open loop's trip duration estimate holds only in free flow: past the morning ramp the
    // grid fills, trips slow down, and the departures it keeps drawing lock the grid
    let open = day_fb(10, 10, 10.0, 0.0);
    assert!(
        open.fit.mean_abs_rel_error > 1.0,
        "open loop {:?}",
        open.fit
    );
    let fb = day_fb(10, 10, 10.0, 300.0);
    let (f, m) = (&fb.fit, &fb.metrics);
    assert!(f.mean_abs_rel_error < 0.25, "{:?}", f);
    assert!(
        (f.mean_vehicles / f.reference_mean_vehicles - 1.0).abs() < 0.1,
        "{:?}",
        f
    );
    assert!(f.peak < 1.2 * f.reference_peak, "{:?}", f);
    // the trips flow: nearly all of them end, few wait at their origin at the end
    assert!(
        m.vehicles_completed
            + m.jam_removals
            + m.vehicles_in_network_at_end
            + m.vehicles_waiting_insertion_at_end
            == m.vehicles_spawned,
        "{:?}",
        m
    );
    assert!(m.vehicles_completed > 0.97 * m.vehicles_spawned, "{:?}", m);
    assert!(m.jam_removals < 0.01 * m.vehicles_spawned, "{:?}", m);
}

#[test]
fn the_jam_time_out_frees_a_locked_grid() {
    use grid_sim::engine::{run_online, TripChunk};
    // an overloaded open-loop morning on 8x8 locks rings of lanes; replayed through run_online
    // without and with the time-out, then four quiet hours to drain
    let cfg = SimConfig {
        rows: 8,
        cols: 8,
        seed: 5,
        warmup_s: 0.0,
        duration_s: 10.0 * 3600.0,
        ..SimConfig::default()
    };
    let dc = DayConfig {
        hours: 10.0,
        feedback_s: 0.0,
        demand_scale: 2.0,
        ..DayConfig::default()
    };
    let net = grid_sim::build_network(&cfg);
    let mut plan = grid_sim::day::day_plan(&cfg, &dc, &net);
    let keep = plan.spawns.iter().take_while(|s| s.t < 6 * 3600).count();
    plan.spawns.truncate(keep);
    plan.origin.truncate(keep);
    plan.dest.truncate(keep);
    let run = |checks: u32| {
        let mut k = 0usize;
        run_online(
            &cfg,
            &net,
            plan.origin_lanes.clone(),
            300,
            (60, checks),
            |st| {
                let mut c = TripChunk::default();
                while k < plan.spawns.len() && (plan.spawns[k].t as i64) < st.t_s + 60 {
                    c.spawns.push(plan.spawns[k]);
                    c.origin.push(plan.origin[k]);
                    c.dest.push(plan.dest[k]);
                    k += 1;
                }
                c
            },
        )
        .1
    };
    let locked = run(0);
    let freed = run(6);
    let end = |o: &grid_sim::engine::PlanOutcome| o.on_road.last().unwrap().vehicles;
    assert!(locked.jam_removed.is_empty());
    assert!(
        end(&locked) > 100,
        "still on the road without the time-out: {}",
        end(&locked)
    );
    assert!(
        end(&freed) < 20,
        "still on the road with it: {}",
        end(&freed)
    );
    assert!(!freed.jam_removed.is_empty());
    let done = |o: &grid_sim::engine::PlanOutcome| o.leave_s.iter().filter(|&&l| l >= 0).count();
    assert!(done(&freed) > done(&locked));
}

/// A busy day's figures (16 x 16, 8 h at 3 times the demand: 13,630 reroutes, 6 jam removals)
/// as the engine of 1e4b91e gave them. A change meant only for speed (the team's two-ended chunk
/// claims, say) must keep them; the thread-count test above cannot see a change that every
/// thread count makes alike.
#[test]
fn a_busy_day_gives_the_figures_of_the_code_before_its_speed_ups() {
    assert_eq!(busy_day_figures(2), BUSY_DAY);
}

/// The same busy day with phase D (lane changes) taken by the team's bands in every second with
/// a candidate (a 16 x 16 grid rarely has the 256 a second from which a run takes that way), on
/// two and three threads.
#[test]
fn lane_changes_taken_by_bands_give_the_same_figures() {
    grid_sim::engine::set_lane_change_team_min(1);
    for threads in [2, 3] {
        assert_eq!(busy_day_figures(threads), BUSY_DAY, "{threads} threads");
    }
}

const BUSY_DAY: &str = "updates 71426447 spawned 320075 completed 312271 reroutes 13630 jams 6 \
     mean_trip 218.70749765428107 passages 294713.75 on_road 239838";

fn busy_day_figures(threads: usize) -> String {
    let r = day(16, 16, 8.0, 3.0, threads);
    let m = &r.metrics;
    let on_road: u64 = r.on_road_300s.iter().map(|p| p.vehicles as u64).sum();
    let got = format!(
        "updates {} spawned {} completed {} reroutes {} jams {} mean_trip {:?} passages {:?} on_road {}",
        m.vehicle_updates,
        m.vehicles_spawned,
        m.vehicles_completed,
        m.wrong_lane_reroutes,
        m.jam_removals,
        m.mean_trip_s,
        m.passages_per_h,
        on_road
    );
    println!("{got}");
    got
}
