//! # grid_sim — microscopic simulator of signalized Manhattan grids
//!
//! A pure, deterministic library (no I/O; [`sweep::write_csv`] takes any `Write`) plus the thin
//! `grid_sim` CLI. It implements the traffic model of the Priority Pass research
//! (`shared/reference/traffic-model.md`): an R x C grid of signals with fixed-cycle, Max-Pressure
//! and Priority Pass control (plus the project's own `pressure-pass` controller), and reports
//! per-group delay per km for entitled and non-entitled vehicles (and per priority level). One 70-minute 3x3 run takes tens of milliseconds instead of the reference stack's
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
//! * **Giving a movement up (issue 14)**: a vehicle halted at the stop line in the wrong lane for
//!   [`SimConfig::wrong_lane_timeout_s`] (default 10 s) takes a movement its lane serves instead
//!   (lane 0: right or straight, lane 1: left), the one with the cheapest path to its exit
//!   ([`Network::cost_to_exit`], same cost as the route generator), and follows shortest paths
//!   from then on. Likewise a front vehicle held that long *on green* at the line because its
//!   target lane has no room takes its lane's other movement if that has room and a path to its
//!   exit (spill-back). **Gridlock breaker** (issue 14 follow-up): a front vehicle held on green
//!   in front of a full lane whose lane has no other movement with room towards its exit, at its
//!   [`engine::GIVE_UP_TIMEOUTS`]-th (= 1st) such time-out in a row, takes a movement of its lane
//!   with room that leaves the grid by another exit (it leaves the zone and finds its way
//!   outside; the trip keeps its route's distance and minimum time; [`Metrics::early_exits`]
//!   counts them, included in `wrong_lane_reroutes`). Before this, one vehicle stuck in the wrong lane blocked its lane for the
//!   rest of the run under the reference rules: the blocked queue kept its lane's phase winning on
//!   occupancy, so the phase of the lane it needed never came (e.g. flow 150, gamma 0.1, tau 0.8,
//!   seed 6: 563 vehicles in the network at the end instead of about 45). The detour counts as
//!   delay (delay per km keeps the original route's distance and minimum time);
//!   [`Metrics::wrong_lane_reroutes`] counts the reroutes (0-0.5 per run at 50-300 veh/h, 5-85
//!   at 400). `wrong_lane_timeout_s: None` (CLI `--wrong-lane-timeout off`) turns the time-out
//!   off (before the queue override below this restored the behaviour before issue 14 exactly). Time-outs of 10, 20 and 30 s give the same delays within 1 % at 100 and
//!   250 veh/h; 10 s leaves fewest gridlocked seeds at 400 veh/h (4 of 30 against 9 and 12).
//! * **Junctions**: green passes; yellow passes only for a vehicle that cannot stop with its
//!   comfortable deceleration; red stops. A vehicle does not enter a junction unless the target
//!   lane minus the gross length of its halting vehicles (and of halting vehicles on the internal
//!   lane) holds one more vehicle (SUMO's junction-blocking avoidance). **Queue override**
//!   (Priority Pass and pressure-pass, issue 14): an approach lane with fewer than 3 free vehicle
//!   places after its halting vehicles has spilled back to the junction upstream; if its front
//!   vehicle's movement has room, the lane adds 1000 to its phase's bid, as an upstream queue
//!   detector overrides the phase choice of a real adaptive controller. Under the paper machinery
//!   a green whose vehicles in sensor range all face a full exit lane (typically a phase served
//!   for its maximum-red deadline) holds an auction at once instead of after the minimum green,
//!   if another phase has a vehicle that can go. Max-Pressure and fixed-cycle are unchanged.
//!   Conflicts between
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
//!   window entitled (the k smallest entitlement uniforms: a random k-subset nested in k);
//!   `Levels(v)` gives vehicle k the priority level `v[k]` (0 = not entitled, 1 = a bought pass,
//!   2, 3, ... e.g. emergency vehicles; level >= 1 counts as entitled in the entitled /
//!   non-entitled split); `Shares(s)` draws levels like `Bernoulli`, nested in the entitlement
//!   uniform (share `s[l - 1]` of level l, the top level on the smallest uniforms; `Shares(vec![g])`
//!   = `Bernoulli` with gamma g).
//! * **Controllers**: fixed-cycle p0 t_f1, yellow 3, p1 t_f2, yellow, p2 t_f1, yellow, p3 t_f2,
//!   yellow, with signals (r + c) odd delayed by floor((t_f1 + t_f2)/2) (the reference's
//!   chessboard offset). Max-Pressure bids n_p, Priority Pass (1 - tau) n_p + tau sum_l w_l e_{p,l},
//!   where n_p / e_{p,l} count the vehicles (of level l) whose front is on the phase's two bidder
//!   lanes within the sensor range (100 m) of the stop line and w_l =
//!   [`SimConfig::level_weights`]`[l - 1]` (default `[1.0]`: the paper's (1 - tau) n_p + tau e_p,
//!   bit for bit). Vehicles of level >= [`SimConfig::preempt_level`] (default none) preempt: their
//!   phase is served as soon as the current minimum green allows (paper rules: at any second once
//!   the green has had t_min; reference rules: at the next auction or during a hold) and held
//!   while it has one, within the hard maximum red. [`Rules::Reference`] is the reference state machine
//!   exactly (spec section 8.2: effective minimum green t_min + 1, auctions every t_auc + 1,
//!   maximum green 60 s checked at auctions, uniform random tie-break including the current and
//!   empty phases, no maximum red). [`Rules::Paper`] (default): minimum green t_min and an auction
//!   every t_auc taken literally; highest bid among occupied phases wins, ties keep the current
//!   phase, then the lowest index; never switch to an empty phase. **Hard maximum red** (120 s,
//!   yellow counted as red; [`SimConfig::max_red_s`]): every phase that is red and occupied has a
//!   deadline (the second it became so + max red) by which it must show green. Every second the
//!   controller checks whether holding the current green one more second (and then finishing its
//!   minimum green) still lets it serve all those phases earliest deadline first, each with one
//!   3-s yellow and one minimum green; if not it switches now to the earliest deadline, cutting
//!   the minimum green short if need be. An auction winner goes first only if the plan with it
//!   first stays feasible (else the earliest deadline goes first). Three starving phases need
//!   9 s + 2 t_min, far below 120 s, so `max_red_occupied_s` <= 120 s always holds (measured:
//!   120 s at every flow 100-550, tests/max_red.rs); before issue 14 it reached 121-131 s at
//!   250-350 veh/h. Yellow is always 3 s.
//!   Unset timing defaults to the reference total-travel-time optimum of the flow
//!   ([`default_timing`], spec section 9).
//! * **Pressure-pass** ([`ControllerKind::PressurePass`], issue 14): the project's controller for
//!   the product, on the paper machinery above (minimum green, auctions every t_auc, hard maximum
//!   red, preemption) under either `rules`. Bid of a phase = (1 - tau) P_p + tau E_p: per movement
//!   of its bidder lanes, P_p adds the vehicles in sensor range taking it minus the *halting*
//!   vehicles on its internal and target lanes (true max-pressure, clipped at 0), and a movement
//!   whose target lane has no room (the junction-blocking test) adds nothing (spill-back
//!   protection); E_p is the level-weighted count of entitled vehicles on movements with room.
//!   Only phases with a vehicle on a movement with room compete at auctions. Shipped timing and
//!   tau per flow ([`config::PRESSURE_PASS_TIMING`]: t_min/t_auc 2/2 up to 249 veh/h, 4/4 at
//!   250-399, 8/9 from 400; tau 0.8, 0.7 at 300-349, 0.5 from 400), tuned on seeds 1-20 at
//!   gamma 0.2 (the CLI's `--tau` defaults to the table for this controller; the library uses
//!   `SimConfig::tau` as given, see [`config::pressure_pass_defaults`]). Tried and dropped: green
//!   extension while vehicles approach the line (+10 % all-vehicle delay at 250 veh/h, +45 % at
//!   350), a bonus for the current phase (+5-30 %), the downstream term over all (moving)
//!   vehicles instead of halting ones (+3-12 %). Most of its gain over Max-Pressure comes from the
//!   short minimum green (2 s; 3 s is worse, 4 s good again at >= 250 veh/h). Measured (paper
//!   rules, gamma 0.2, seeds 1-10, `scripts/controllers.py`), against Max-Pressure at 100-350
//!   veh/h: entitled -45 to -61 %, all vehicles -0.2 to -22 %, non-entitled -10 to +14 %; total
//!   travel time 0.94-1.005 x. **Held out** (seeds 101-110, not used for tuning;
//!   `scripts/controllers.py target/release/grid_sim --first-seed 101 --skip-fidelity`, with the
//!   queue override), entitled / non-entitled / all in s/km against Max-Pressure's all-vehicle
//!   delay, total travel time [s], passages/h:
//!
//!   | flow | Max-Pressure all, TTT, passages/h | Priority Pass (tau 0.8) ent. / non-ent. / all, TTT | pressure-pass ent. / non-ent. / all, TTT |
//!   |---|---|---|---|
//!   | 100 | 15.00, 95,814, 3,926 | 9.10 / 16.92 / 14.81, 95,779 | 7.08 (-53 %) / 13.19 (-12 %) / 11.70 (-22 %), 91,592 |
//!   | 150 | 22.30, 158,268, 5,916 | 12.55 / 26.92 / 22.78, 159,915 | 8.70 (-61 %) / 20.55 (-8 %) / 17.34 (-22 %), 149,099 |
//!   | 200 | 28.92, 229,115, 7,864 | 13.74 / 37.03 / 30.59, 234,452 | 11.40 (-61 %) / 30.05 (+4 %) / 25.02 (-14 %), 218,045 |
//!   | 250 | 38.81, 311,211, 9,834 | 21.60 / 50.14 / 42.92, 324,480 | 18.13 (-53 %) / 42.93 (+11 %) / 36.60 (-6 %), 305,540 |
//!   | 300 | 47.71, 402,538, 11,860 | 29.77 / 61.08 / 53.27, 422,891 | 26.31 (-45 %) / 54.04 (+13 %) / 47.20 (-1.1 %), 401,717 |
//!   | 350 | 65.89, 535,925, 13,862 | 48.27 / 81.91 / 73.75, 566,565 | 36.41 (-45 %) / 74.54 (+13 %) / 65.50 (-0.6 %), 539,978 |
//!
//!   The goal holds at every flow on the held-out seeds; margins are thin at 300-350 veh/h. Not tuned above 350 veh/h (at 400 it gridlocks on some seeds like
//!   the others).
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
//! occupied phase (<= 120 s under the paper rules and pressure-pass);
//! `delay_by_level_s_per_km` splits the delays by entitlement level (0, 1, 2, >= 3);
//! `wrong_lane_reroutes` counts the vehicles that gave a movement up, `early_exits` those of them
//! that left the grid by another exit (the gridlock breaker). A [`Summary`] holds the mean over seeds of each per-run value: its "median"
//! is the mean over seeds of per-run medians (the statistic the market model consumes); the
//! reference's benchmark rows are medians over seeds instead. Known differences from SUMO: the
//! free-flow time without dawdling is 0-9 s shorter than the reference minimum time. The local
//! jams of earlier versions (a vehicle stuck in the wrong lane while its lane's phase kept
//! winning, about 1 seed in 10 at 150-350 veh/h) are gone (tests/no_jams.rs: no seed of a cell
//! above 1.5 x the cell median + 5 s/km at 50-400 veh/h under both rule sets; every vehicle out
//! within 1200 s after one hour of demand). **Gridlock at 400 veh/h.** The mechanism (state dump of
//! Priority Pass, paper rules, gamma 0.2, tau 0.8, seed 16, 600 s after demand stopped, 721
//! vehicles left): a ring of six full lane-0 approach lanes around the blocks next to the centre
//! (right turns and straights: 0 -> 4 -> 10 -> 32 -> 26 -> 14 -> 0 by segment), each front
//! waiting for room in the next, and the controllers kept giving green to those full,
//! blocked queues (their counts are the highest) while movements with room (even into exit
//! connectors) waited for the maximum red. Junction rules do not break it (tried: counting
//! moving vehicles and every internal lane feeding the target in the entry test, gating vehicles
//! at their first signal by reserved places: equal or more gridlocks); the queue override does:
//! drain runs (one hour of demand, then 600 s without) over seeds 1-30 at 400 veh/h, gridlocked
//! (cell, seed) pairs before -> after: Priority Pass at (gamma, tau) (0.2, 0.8), (0.1, 0.8),
//! (0.2, 0.95), (0.05, 0.95) reference rules 2+1+18+5 = 26 of 120 -> 0, paper rules 3+2+14+4 =
//! 23 of 120 -> 5 (seeds 28; 10, 12, 21; 21); pressure-pass (gamma 0.2) with its shipped tau 0.5
//! 1 of 30 -> 0, with tau 0.8 6 -> 1; Max-Pressure (unchanged) 0. **The 5 left** (Priority Pass,
//! paper rules; state dumps of seeds 10 and 21 at (0.2, 0.95)): the same ring, now of the lane-0
//! approach lanes of the eight outer signals (clockwise, right turns at the corners, straights
//! between), each front waiting for room in the next, with full feeder lanes and vehicles halted
//! inside four junctions; the fronts' other movement either led into another full lane or out of
//! the grid by another exit, which the spill-back reroute refused (no path to the vehicle's own
//! exit), so the ring stayed locked for good (seed 10: 294 vehicles still in the network after
//! 9000 s). The gridlock breaker (above) lets such a front leave by that exit, which frees a
//! place in the ring. Drain runs over seeds 1-100 of the four cells at 400 veh/h (400 runs per
//! row, horizon 3600 s after demand stopped; `cargo run --release -p grid_sim --example drain_scan
//! -- paper 400 100 pp 7200`): Priority Pass paper rules 0 gridlocked, slowest
//! drain 961 s (3 runs above 600 s, all at tau 0.95, where this controller is over capacity:
//! up to 150 vehicles still wait to enter when demand stops); reference rules 0, slowest 351 s;
//! pressure-pass with these (gamma, tau) 0, slowest 1093 s (tau 0.95). With the breaker after 2
//! or 3 time-outs instead of 1, 4-5 of 120 runs (seeds 1-30) still had not drained 600 s after
//! demand stopped; raising the queue override's `SPILL_SLOTS` to 4 or 5 did not help. The fidelity table and
//! the auction controllers' rows of the controller table are unchanged to the last digit
//! (`scripts/controllers.py --seeds 10`); fixed-cycle moves by up to 3.3 % at 250-400 veh/h. tests/no_jams.rs covers
//! every auction controller at 50-400 veh/h under both rule sets (bound 1200 s after demand
//! stops; the slowest of its runs left after 268 s) plus the 5 former gridlocks and seeds 1-30 of
//! (0.2, 0.95). The reference gridlocks on some seeds at 400 too (its Max-Pressure optimum there has a completion
//! std of 0.28 over seeds).
//!
//! **Saturated regime (450-550 veh/h).** Every controller gridlocks within the hour, and the delay
//! statistics are over the few vehicles that complete, so they measure *which* vehicles complete.
//! In the reference 8-19 vehicles complete (completion 0.1-0.4 %), with median delays of 230-300
//! s/km. Before issue 14 grid_sim completed 27-74 (Max-Pressure, reference rules, 10 seeds); at
//! 450 its median matched (260 vs 265 s/km), at 550 the few that completed had crept through an
//! already locked grid (1246 vs 301 s/km: the 3-4.5x gap), because a vehicle stuck in the wrong
//! lane never gave up and the lock set in earlier. With the wrong-lane time-out the grid no longer
//! locks solid: 490-620 vehicles complete (completion 7-12 %), throughput is 2400-2800 passages/h
//! against the reference's 440-530, and the median over completed vehicles is 750-1010 s/km,
//! again about 3x the reference's, because now the slow, long-delayed vehicles do finish. The gap
//! is a selection effect of the completed-vehicle statistic in gridlock (how many and which
//! vehicles get out depends on when and how completely the grid locks), not a calibration error
//! of the free-flowing regime: compare total travel time, throughput or vehicles in the network
//! there, not delays.
//!
//! **Fidelity** (`scripts/controllers.py`, `--rules reference`, seeds 1-10): 99.2 % of the 792
//! Priority Pass cell-groups of `delay_table_sample.csv` (flows 100 and 250, every (gamma, tau),
//! entitled / non-entitled / all medians) are within 15 % of the reference (median abs. diff
//! 7.1 %; the misses are gamma 0.01 entitled medians over a handful of vehicles), and 15 of the 16
//! benchmark optima of `controller_optima.csv` at 50-400 veh/h (all but the over-saturated
//! fixed-cycle 400 veh/h cell, whose reference value is a hand-set override). The reference folder
//! holds Priority Pass cells for flows 100 and 250 only; nothing was tuned to them in issue 14.
//!
//! ## Performance
//!
//! Flat per-vehicle arrays, one vehicle list per lane (front first), a bitset of non-empty lanes,
//! halting counters per lane for the junction check, no allocation per vehicle and step (lists
//! only grow). `grid_sim bench` prints the 3x3 70-minute run time at 250 veh/h (wall and thread
//! CPU time), vehicle-updates per CPU-second and a 54 x 53 one-hour run with its peak RSS;
//! `cargo bench -p grid_sim` runs the criterion bench of the 3x3 run. Timings are never asserted
//! in tests. Issue 14 cost (2 shared cores, 1-min load 2-4, `perf stat -e task-clock` over
//! `grid_sim run --flow 250 --seeds 40`, median of 5 alternating runs): +3-4 % CPU for the 3x3
//! (priority-pass 809 vs 775 ms, max-pressure 789 vs 763, fixed 836 vs 809). **The 54 x 53 bench hour** (priority-pass, paper rules, 600
//! veh/h, gridlocked): since issue 14 it is other traffic (the reroutes and the gridlock breaker
//! keep it moving: 79,720 vehicles get in instead of 43,048, 49,023 instead of 85,695 wait at the
//! end, peak RSS 44 instead of 30 MiB with the reroutes' cost-to-go tables), for about the same
//! vehicle-updates (93 M against 94 M), so it is compared by the work of the whole command.
//! Instructions (`valgrind --tool=callgrind grid_sim bench --reps 1`, whole process, the three
//! 3x3 runs included, independent of the load): 324cd64 (before issue 14) 34.28 G; ef2b807 (issue
//! 14 and the gridlock breaker, before this speed work) 43.73 G = 1.28 x; ad827d0 38.27 G =
//! 1.12 x; d691a02 37.92 G = 1.106 x; 9213236 37.55 G = **1.095 x**. What made it cheaper, all with results identical to ef2b807 (run JSON equal on
//! 17 configurations: the 3x3 under every controller and both rule sets, levels, 1x5 to 54 x 53
//! grids, the day mode): phase C (transfers across lane ends) visits only lanes whose front
//! passed the lane end, noted during the position update; sensing reads per-phase counters
//! (vehicles, level-weighted entitled vehicles, preempting vehicles, kept when vehicles enter
//! or leave approach lanes; used when every approach lane is within sensor range and the level
//! weights are integers, so the sums are exact in any order); a lane's update no longer copies
//! its vehicle list; one pass prunes empty lanes and notes lane rears; halting counts are
//! committed by swapping two buffers; recording skips signals whose state did not change; the
//! network build expands shortest routes layer by layer in Dijkstra's pop order without a heap,
//! memoizes free-flow times per distinct lane path (6,179 for the 45,940 routes of the bench's two networks) and seeds the
//! reroutes' cost-to-go tables from the exit's own signal (build 2.56 G -> 1.60 G instructions at d691a02).
//! **Thread CPU time did not follow** at 9213236: three alternated pairs (`grid_sim bench --reps
//! 1`, 1-min load 7.2-8.2 on 2 CPUs shared with other builds) took 324cd64 6.61 / 6.63 / 7.48 s
//! and 9213236 9.47 / 9.77 / 11.35 s, 1.43-1.52 x. **The gap was memory, not instructions**
//! (h-grid3): this VM exposes no hardware counters (`perf stat -e instructions` says "not
//! supported"), but timer sampling (`perf record -e cpu-clock`) put most of the samples of the
//! saturated bench hour on dependent cache misses in the position update: per active lane its
//! deque header, then its vehicle-id buffer, then each vehicle's state (indexed by vehicle id, so
//! scattered), then for the lane's first vehicle the record of its internal or next lane and its
//! signal's `Ctl` (120 bytes per signal for one byte of state); cachegrind with a 1 MiB last
//! level (`valgrind --tool=cachegrind --cache-sim=yes --LL=1048576,16,64 grid_sim bench --reps 1
//! --large-duration 1200`, at bdf3400; it does not model prefetches) put 61 % of the last-level
//! read misses in `Sim::dynamics` and another 15 % in its `VecDeque` accesses. The other traffic since issue 14 (more vehicles moving, over
//! more lanes, more lane-end crossings, each reading half a dozen per-vehicle arrays) makes more
//! of them. What changed, all with the run JSON identical (`scripts/identity.sh <grid_sim> DIR`
//! before and after, `diff -r`: 26 configurations, every controller under both rule sets on the
//! 3x3 at 250 and 400 veh/h, levels with preemption, the time-out off, 12 x 12, 10 x 11 and
//! 24 x 24 grids up to 600 veh/h, the day mode with 1 and 2 threads; wall-time and RSS fields
//! removed): (1) a prefetch pipeline over the active lanes in the prune pass, the position
//! update and phase C (lane header 12 lanes ahead, the vehicle ids 6 ahead, the first 16
//! vehicles' states 3 ahead, and the first vehicle's internal or next lanes and their rears), a
//! hint that changes no result; (2) a vehicle's movement time-out, cached next turn and
//! spill-back count live in its `Hot` state, 32 bytes aligned (one cache line per vehicle
//! instead of up to four); (3) the fields read at a lane-end crossing or lane entry (segment,
//! route with its turns offset and count, cursor, detour, park signal, level, passage keys) in
//! one 32-byte `Trip` record instead of eight arrays and the `Route`; (4) a lane's rear snapshot
//! as one (position, speed) pair, lane occupancy during the update read from the active bitset
//! instead of the lane's deque, the signals' states copied to one byte per signal for the
//! update; (5) every lane's vehicle list allocated up front in lane order with room for a jam.
//! The prefetches are off on networks under 4,096 lanes (1ea00f4): they fit the caches, and on
//! the 3x3 the prefetches cost 10-30 % CPU (`grid_sim bench --reps 20 --skip-large`, three
//! alternated rounds at load 2.1-2.3: main a44dd21 6.3-8.0, 441eccb 4.2-6.3, 1ea00f4 5.0-7.8,
//! 324cd64 5.6-8.5 M vehicle-updates per CPU-second over the three controllers; this clock's
//! 4 ms steps make single 3x3 runs coarse).
//! Peak RSS 46 MiB (vehicle records 64 instead of 52 bytes, lists allocated up front).
//! **Measured at 441eccb** against 324cd64 built in its own worktree, `grid_sim bench --reps 1`
//! under `/usr/bin/time -v`, "CPU total" of the 54 x 53 line (thread CPU, network build
//! included), alternated, three pairs at 1-min load 4.4-5.2 on 2 CPUs shared with other builds:
//! 324cd64 27.75 / 20.48 / 26.33 s, 441eccb 18.94 / 23.38 / 20.40 s (sums 74.6 and 62.7 s:
//! **0.84 x**; pairs 0.68 / 1.14 / 0.77); 3.98-4.92 M vehicle-updates per CPU-second against
//! 3.38-4.58 M; user+sys 19.1-23.6 s against 20.7-28.0 s; max RSS 46.5 against 29.7 MiB. Both
//! at once, each pinned to one CPU (`taskset`, so they share whatever else runs): 441eccb
//! 24.27 / 25.55 s, 324cd64 31.09 / 29.42 s (0.78 / 0.87 x, load 4.8-8.3). Three more
//! alternated pairs (`--reps 5`, load 2.8-7.5): 25.70 / 25.28 / 22.83 s against 30.15 / 29.43 /
//! 29.77 s (0.85 / 0.86 / 0.77 x). 1ea00f4 (the gate below) side by side, pinned, load 1.3-3.1:
//! 24.02 / 23.94 s against 31.03 / 27.12 s (0.77 / 0.88 x). An earlier session
//! (e324260, before (5) and two prefetch refinements, load 2.9-3.2): 21.40 / 22.09 / 22.36 s
//! against 19.52 / 25.74 / 25.84 s (1.10 / 0.86 / 0.87 x). At free flow (`--large-flow 200
//! --large-duration 1800`, 21,382 vehicles, load 5.3-5.7) 441eccb 4.53 / 4.58 s, 324cd64
//! 5.80 / 8.14 s. The swings between runs of one binary (up to 1.4 x in one session) come from the other
//! core's jobs sharing the last-level cache and memory; single pairs range 0.68-1.14 x, their
//! sums stay below 1.0 x. Not done: vehicles stored by lane (struct of arrays per lane, no id
//! indirection) would remove the scattered state reads the prefetches only hide.
//!
//! Normal runs are single-threaded; seeds and sweep cells run in parallel; the day mode also uses
//! threads inside one run (above).
//!
//! ## A whole day ([`day`], issue 17 item 1)
//!
//! `grid_sim run --grid 54x53 --day --controller priority-pass --gamma 0.2 --tau 0.8 --seed 1
//! --format json [--hours 24] [--threads N] [--demand-scale 1] [--mean-trip T]` runs 24 hours
//! (or the first `--hours`) with trips that start at the boundary or at the start of a block
//! inside the grid and end at a boundary exit or on arriving at a signal inside, with departures
//! computed from the research's 24-h on-road curve so that the vehicles on the road follow it
//! (the demand model is described in the [`day`] module). The JSON has `metrics`
//! (`vehicles_spawned`, inside / boundary origins and destinations, completed trips, mean trip
//! time, on-road peak, ...), `fit` (peak and mean absolute relative error against the
//! reference), `on_road_300s` (`t_s`, `vehicles`, `waiting` to enter, `reference`), `wall_s` and
//! `peak_rss_mib` (VmHWM). Vehicles follow shortest paths to their destinations from one
//! cost-to-go table per destination (141 MB for the 54 x 53 grid), with each state's best turn
//! beside it (one byte read at a junction). The dawdling uniforms come from a hash of (seed,
//! vehicle, second) and the demand is drawn up front, so the result does not depend on the
//! number of threads (`tests/day.rs`: 16 x 16, 2 h, 1 / 2 / 3 threads give the same JSON).
//! Threads ([`team`]: helpers that spin between the phases of a second instead of sleeping, as
//! rayon's workers do after a few microseconds; work claimed by chunks, the caller's from the
//! first on and the helpers' from the last back, so each core mostly keeps its part of the lanes
//! from one second to the next; results handed back in chunk order): the signals' controllers are updated in parallel (each reads only lane state
//! and its own controller); the speed and position update runs in parallel over chunks of
//! lanes, each lane planned from the previous second's state and its own vehicles written by
//! the thread that owns the lane (its halting count too), with what crosses lanes
//! (lane-change candidates, reroutes) applied in lane order; the lanes' rear vehicles are read in
//! parallel. The strategic lane changes (phase D) run on the team by bands of signal rows: a
//! change touches only its lane, that lane's sibling, their vehicles and their signal's phase
//! counters, so each band's candidates are taken in their order by one thread and what crosses
//! bands (lanes to mark active, emptied lanes, passages) is applied after, with the sequential
//! loop's result. Transfers across lane ends and insertions stay sequential (their lane order
//! decides ties). Normal runs keep the fused sequential loop and their results.
//!
//! The figures (a whole day took a median 59.8 s on a 2.6-GHz Intel Xeon, 175.7-231.9 s on a 2.0-GHz
//! Skylake-SP, for the same code and the same JSON), where the day's time goes, what the issue's
//! 60-s goal still needs, and the log of every change that made the day faster (with what was
//! tried and dropped) are in `docs/grid-sim-whole-day.md`.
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
//! grid_sim run --grid 3x3 --controller fixed|max-pressure|priority-pass|pressure-pass --flow 250 --gamma 0.2 --tau 0.8
//!              [--t-min 5 --t-auc 5 | --t-f1 12 --t-f2 7] [--seeds 10 | --seed 7]
//!              [--warmup 600 --duration 3600] [--rules paper|reference] [--metrics auto|reference|project]
//!              [--wrong-lane-timeout 10|off] [--level-shares 0.15,0.04,0.01 --level-weights 1,3,10 --preempt-level 3]
//!              --format json|table
//! grid_sim sweep --flows 50:400:50 --gammas 0.1,0.2 --taus 0.5:1:0.1 --seeds 10 --out delays.csv [--threads N] [--rules ...]
//! grid_sim bench [--reps 10] [--skip-large] [--large-grid 54x53 --large-flow 600 --large-duration 3600]
//! grid_sim run --grid 54x53 --day [--hours 24 --threads N --demand-scale 1 --mean-trip T] --format json|table
//! ```
//!
//! `run` prints JSON with `config`, `seeds`, `metrics`, `per_seed`, `wall_s`. `sweep` writes one
//! row per (flow, gamma, tau) plus the Max-Pressure benchmark row (gamma = tau = 0) of every flow
//! (a group without vehicles falls back to the all-vehicles median); cells and seeds run in
//! parallel with rayon and the output does not depend on the thread count. Use `--rules
//! reference` for a table with the research's definitions. Bad parameters print one line on
//! stderr and exit with code 2.

pub mod config;
pub mod day;
pub mod engine;
pub mod krauss;
pub mod lane_queue;
pub mod metrics;
pub mod network;
pub mod rng;
pub mod sweep;
pub mod team;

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

/// Forecast from a base configuration: the pass system (Pressure-Pass when `base.controller` is
/// Pressure-Pass, else Priority Pass) with `base.gamma`/`base.tau` for the two groups, and Max-Pressure (same seeds, hence the same arrivals and routes) for the figure
/// without pass. A group with no completed vehicle falls back to the all-vehicles median.
pub fn forecast_with(base: &SimConfig, seeds: &[u64]) -> Result<Forecast, ConfigError> {
    let mut pp = base.clone();
    if pp.controller != ControllerKind::PressurePass {
        pp.controller = ControllerKind::PriorityPass;
    }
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
