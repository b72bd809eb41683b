//! The simulation engine: demand, Krauss dynamics, lane changes, junctions, controllers, recording.

use crate::config::{ControllerKind, Entitlement, MetricDefs, Rules, SimConfig};
use crate::lane_queue::LaneQueue;
use crate::metrics::{mean_median, GroupDelays, Metrics, RunResult, TripRecord};
use crate::network::{
    lane_for_turn, CostToGo, Network, Route, Seg, SegKind, COST_INF, LEFT, NONE, RIGHT, STRAIGHT,
};
use crate::rng::Rng;
use crate::team::Team;
use std::collections::VecDeque;

pub const YELLOW_S: i64 = 3;
const HALT_SPEED: f64 = 0.1;
/// Queue override: a bidder lane with fewer free vehicle places than this has spilled back.
const SPILL_SLOTS: f64 = 3.0;
/// Queue override: added to a phase's bid per spilled-back lane whose front can leave.
const SPILL_OVERRIDE: f64 = 1000.0;
/// Gridlock breaker: a front vehicle held at the line on green in front of a full lane, whose
/// lane has no other movement with room towards its destination, leaves the grid by a movement
/// with room that leaves it (another exit) at its this-many-th movement time-out in a row.
pub const GIVE_UP_TIMEOUTS: u8 = 1;

// RNG stream ids
const STREAM_DEMAND: u64 = 1;
const STREAM_DYNAMICS: u64 = 2;
const STREAM_CONTROL: u64 = 3;

use crate::krauss::{brake_gap, follow_speed, free_speed, stop_speed};
pub use crate::krauss::{lone_vehicle_time, ACCEL, DECEL, MIN_GAP, SIGMA, TAU, VEH_LEN};

/// A pre-drawn spawn.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Spawn {
    /// Second in which the vehicle is drawn (handed over at step 1 of that second).
    pub t: u32,
    pub entrance: u16,
    pub route: u32,
    /// Uniform deciding the Bernoulli entitlement (entitled iff u < gamma).
    pub u_entitle: f64,
    pub speed_factor: f64,
}

/// Demand of a run: for every second t < warm-up + duration and every entrance in order, one
/// uniform decides the Bernoulli(flow/3600) arrival; a spawned vehicle then draws its route
/// (uniform over the entrance's routes), its entitlement uniform and its speed factor. The stream
/// depends only on the seed, the network and the flows: identical across controllers, gamma, tau.
pub fn draw_demand(cfg: &SimConfig, net: &Network) -> Vec<Spawn> {
    let mut rng = Rng::new(cfg.seed, STREAM_DEMAND);
    let horizon = (cfg.warmup_s + cfg.duration_s).round() as u32;
    let n_ent = net.entrances.len();
    // cumulative route weights per entrance (OD weights by exit), if given
    let cum: Option<Vec<Vec<f64>>> = cfg.od_weights.as_ref().map(|w| {
        (0..n_ent)
            .map(|e| {
                let mut acc = 0.0;
                net.routes_of[e]
                    .iter()
                    .map(|&r| {
                        acc += w
                            .get(e)
                            .and_then(|row| row.get(net.routes[r as usize].exit as usize))
                            .copied()
                            .unwrap_or(0.0);
                        acc
                    })
                    .collect()
            })
            .collect()
    });
    let mut out = Vec::with_capacity(
        (cfg.flow_veh_h / 3600.0 * n_ent as f64 * horizon as f64 * 1.1) as usize + 16,
    );
    for t in 0..horizon {
        let flow = match &cfg.flow_profile {
            Some(p) => p[((t / 3600) as usize).min(p.len() - 1)],
            None => cfg.flow_veh_h,
        };
        let p = flow / 3600.0;
        for e in 0..n_ent {
            let u = rng.uniform();
            if u < p {
                let rs = &net.routes_of[e];
                let ru = rng.uniform();
                let u_ent = rng.uniform();
                let z = rng.normal();
                if rs.is_empty() {
                    continue;
                }
                let route = match &cum {
                    None => rs[((ru * rs.len() as f64) as usize).min(rs.len() - 1)],
                    Some(c) => {
                        let c = &c[e];
                        let total = *c.last().unwrap();
                        if total <= 0.0 {
                            continue;
                        }
                        let x = ru * total;
                        let k = c.iter().position(|&a| x < a).unwrap_or(c.len() - 1);
                        rs[k]
                    }
                };
                out.push(Spawn {
                    t,
                    entrance: e as u16,
                    route,
                    u_entitle: u_ent,
                    speed_factor: (1.0 + 0.1 * z).clamp(0.2, 2.0),
                });
            }
        }
    }
    out
}

/// Entitlement levels for the spawns (0 = not entitled).
fn entitlement_labels(cfg: &SimConfig, spawns: &[Spawn]) -> Vec<u8> {
    match &cfg.entitlement {
        Entitlement::Bernoulli => spawns
            .iter()
            .map(|s| (s.u_entitle < cfg.gamma) as u8)
            .collect(),
        Entitlement::Exact(v) => (0..spawns.len())
            .map(|i| v.get(i).copied().unwrap_or(false) as u8)
            .collect(),
        Entitlement::Levels(v) => (0..spawns.len())
            .map(|i| v.get(i).copied().unwrap_or(0))
            .collect(),
        Entitlement::Shares(sh) => {
            // thresholds from the top level down: level l iff u < sum of shares l.. (highest such l)
            let n = sh.len().min(255);
            let mut cum = vec![0.0; n + 1];
            for l in (0..n).rev() {
                cum[l] = cum[l + 1] + sh[l];
            }
            spawns
                .iter()
                .map(|s| {
                    (0..n)
                        .rev()
                        .find(|&l| s.u_entitle < cum[l])
                        .map(|l| l as u8 + 1)
                        .unwrap_or(0)
                })
                .collect()
        }
        Entitlement::Count(k) => {
            let w0 = cfg.warmup_s.round() as u32;
            let mut idx: Vec<usize> = (0..spawns.len()).filter(|&i| spawns[i].t >= w0).collect();
            idx.sort_by(|&a, &b| {
                spawns[a]
                    .u_entitle
                    .partial_cmp(&spawns[b].u_entitle)
                    .unwrap()
                    .then(a.cmp(&b))
            });
            let mut lab = vec![0u8; spawns.len()];
            for &i in idx.iter().take(*k) {
                lab[i] = 1;
            }
            lab
        }
    }
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum Light {
    G,
    Y,
    R,
}

/// A vehicle's state read by the position update: front position on its segment, speed, speed
/// factor, the movement time-out counter (seconds held at the stop line in the wrong lane or by a
/// full target lane; reset when that ends), the cached turn at the next signal, and the spill-back
/// time-outs in a row without a movement towards its destination ([`GIVE_UP_TIMEOUTS`]; reset on
/// crossing a stop line). 32 bytes, aligned: one vehicle never straddles two cache lines.
#[derive(Clone, Copy, Debug)]
#[repr(C, align(32))]
struct Hot {
    pos: f64,
    spd: f64,
    sf: f64,
    lc_wait: u32,
    nturn: u8,
    stuck: u8,
}

/// A vehicle's state read when it crosses a lane end, enters a lane or is counted on one, kept
/// together (one cache line per vehicle instead of one per field).
#[derive(Clone, Copy, Debug)]
#[repr(C, align(32))]
struct Trip {
    /// Current segment.
    seg: u32,
    /// Route index, and its turns in `Network::turns` (offset and count, copied from the route).
    route: u32,
    turns_off: u32,
    /// The signal on arriving at which it leaves the road (`NONE` = it leaves by an exit link).
    park: u32,
    /// Reference passages: the signal last counted and its exit-lane keys seen (bits).
    pass_sig: u32,
    turns_n: u16,
    /// Signals passed (index of the next turn on its route).
    cursor: u16,
    /// 0 = follows its route; x + 1 = rerouted towards exit x.
    detour: u16,
    /// Entitlement level (its bid weight is `Sim::lw[level]`).
    level: u8,
    pass_mask: u8,
}

/// One vehicle during the speed update of its lane (phase A), with its previous-second state.
struct Ego<'n> {
    /// Its lane and that lane's index.
    sg: &'n Seg,
    s: usize,
    v: usize,
    /// Speed and speed factor.
    sp: f64,
    sf: f64,
    /// Distance to the end of the lane.
    d: f64,
    /// Desired speed capped by the acceleration.
    cap: f64,
}

impl<'n> Ego<'n> {
    /// Vehicle `v` with state `h` on lane `s` (`sg`).
    #[inline]
    fn new(sg: &'n Seg, s: usize, v: usize, h: Hot) -> Self {
        Ego {
            sg,
            s,
            v,
            sp: h.spd,
            sf: h.sf,
            d: sg.len - h.pos,
            cap: (sg.vlim * h.sf).min(h.spd + ACCEL),
        }
    }
}

/// Phase A result for one vehicle (from the previous second's state only), applied in phase B.
#[derive(Clone, Copy, Debug)]
struct Step {
    v: u32,
    /// Previous position and speed.
    x: f64,
    sp: f64,
    /// Speed bound before dawdling.
    vmax: f64,
    /// New movement time-out counter, next turn and destination (`detour`), whether it was
    /// rerouted in this step, whether it is a lane-change candidate.
    lc_wait: u32,
    turn: u8,
    detour: u16,
    /// On an approach lane (the only lanes whose `lc_wait` phase A reads and writes).
    approach: bool,
    rerouted: bool,
    lc_cand: bool,
    /// Failed spill-back reroutes in a row (see [`GIVE_UP_TIMEOUTS`]) and whether the reroute
    /// leaves the grid by another exit.
    stuck: u8,
    early_exit: bool,
}

/// Per-signal controller state.
#[derive(Clone, Debug)]
struct Ctl {
    p: u8,
    /// Displayed SUMO index: 2p green, 2p+1 yellow.
    s: u8,
    // reference machine
    mode: u8,
    k: i64,
    g: i64,
    // paper machine
    in_yellow: bool,
    yellow_end: i64,
    next_p: u8,
    green_since: i64,
    red_since: [i64; 4],
    /// Paper rules: second since which each phase has been non-green and occupied (-1 = not).
    wait_since: [i64; 4],
    /// Paper rules: the smallest `wait_since` >= 0 (i64::MAX if none) and the next auction.
    min_wait: i64,
    next_auc: i64,
}

const M_READY: u8 = 0;
const M_CHANGING: u8 = 1;
const M_MIN_GREEN: u8 = 2;
const M_HOLD: u8 = 3;

/// Prefetch distances in active lanes (see [`Sim::prune_and_snapshot`]): a lane's deque header
/// `PF_FAR` lanes ahead, its front (or rear) vehicle id `PF_MID` ahead, the state of its first
/// `PF_VEH` vehicles `PF_NEAR` ahead.
const PF_FAR: usize = 12;
const PF_MID: usize = 6;
const PF_NEAR: usize = 3;
const PF_VEH: usize = 16;
/// Networks with fewer lanes fit the caches: no prefetches (they would only cost instructions,
/// e.g. on the 3x3).
const PF_MIN_SEGS: usize = 4096;

/// A hint to load the cache line of `p` (no effect on results; a no-op off x86_64).
#[inline(always)]
fn prefetch<T>(p: &T) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: a prefetch never faults and `sse` is part of the x86_64 baseline.
    unsafe {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        _mm_prefetch::<_MM_HINT_T0>(p as *const T as *const i8);
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = p;
}

/// [`prefetch`] of both ends of a lane's record (48 bytes: it may straddle two cache lines).
#[inline(always)]
fn prefetch_seg(sg: &Seg) {
    prefetch(&sg.len);
    prefetch(&sg.heading);
}

/// Links per phase (for pooling run lengths over the 12 link indices).
const LINKS_PER_PHASE: [f64; 4] = [4.0, 2.0, 4.0, 2.0];

struct Sim<'a> {
    cfg: &'a SimConfig,
    net: &'a Network,
    // per segment vehicle lists, front first
    lanes: Vec<LaneQueue>,
    // per vehicle
    /// Hot per-vehicle state (front position on its segment, speed, speed factor).
    hot: HotCells,
    /// Per-vehicle state read when it crosses a lane end or enters a lane ([`Trip`]).
    trip: Vec<Trip>,
    ent: Vec<bool>,
    /// Bid weight per level (0 for level 0).
    lw: Box<[f64; 256]>,
    /// Level from which vehicles preempt (256 = none) and how many are in the network.
    preempt: u16,
    n_preempt_in_net: usize,
    ins_t: Vec<i32>,
    leave_entry_t: Vec<i32>,
    leave_t: Vec<i32>,
    start_t: Vec<i32>,
    seen_exit: Vec<bool>,
    // insertion queues per entrance
    waiting: Vec<VecDeque<u32>>,
    /// Bitset of the non-empty insertion queues (the only ones [`Sim::insert_waiting`] visits).
    waiting_bits: Vec<u64>,
    n_waiting: usize,
    n_in_net: usize,
    /// Vehicles that left the road.
    ended: u64,
    on_approach: usize,
    // controllers
    ctl: Vec<Ctl>,
    ctl_rng: Rng,
    dyn_rng: Rng,
    t_min: i64,
    t_auc: i64,
    t_f1: i64,
    t_f2: i64,
    /// Paper rules' maximum red [s].
    max_red: i64,
    /// Occupancy of the non-green phases per signal (bit q) as computed by the paper controller
    /// in second `occ_bits_t`.
    occ_bits: Vec<u8>,
    occ_bits_t: i64,
    /// The second whose signal statistics the signals' pass recorded itself (see
    /// [`Sim::control_paper`]).
    sig_recorded_t: i64,
    /// Vehicles on the bidder lanes of each phase (`sig * 4 + p`), kept up to date whenever a
    /// vehicle enters or leaves an approach lane (occupancy without scanning lanes).
    phase_n: Vec<u32>,
    /// Level-weighted entitled vehicles and preempting vehicles on the bidder lanes of each phase,
    /// kept like [`Sim::phase_n`]; [`Sim::sense`] reads them instead of scanning lanes when
    /// `sense_counters` (every approach lane within sensor range and integer level weights, so
    /// the sums are exact in any order and equal the scan's bit for bit).
    phase_e: Vec<f64>,
    phase_pre: Vec<u32>,
    sense_counters: bool,
    /// Every approach lane lies within sensor range: the vehicles in range are all of them.
    all_in_range: bool,
    /// Lanes whose front vehicle ended the position update past the lane end (the only lanes
    /// phase C has work on).
    pending: Vec<u64>,
    /// Movements (internal lane, target lane) of each phase's bidder lanes (`sig * 4 + p`;
    /// unused entries `NONE`): a phase whose movements all have room has a usable green.
    phase_moves: Vec<[(u32, u32); 4]>,
    /// Per lane: the most halting vehicles (on it and on the internal lane feeding it) that still
    /// leave room for one more ([`Sim::room_after`]).
    room_halts: Vec<i32>,
    /// Per lane: the most halting vehicles that still leave [`SPILL_SLOTS`] free places (more
    /// means spilled back; the queue override's test in floating point, once per lane).
    spill_halts: Vec<i32>,
    // recording
    warmup: i64,
    horizon: i64,
    ref_passages: u64,
    proj_passages: u64,
    outflow: u64,
    queue_ref_sum: f64,
    queue_halt_sum: f64,
    veh_sec: f64,
    net_veh_sum: f64,
    /// Per-signal recording state ([`SigRec`]) and the signals' statistics so far.
    sig_rec: Vec<SigRec>,
    sig_tally: SigTally,
    vehicle_updates: u64,
    /// Routing tables per destination (computed on the first reroute towards it).
    detour_tables: Vec<DestTable>,
    /// Every computed destination's best turns side by side (destination x, state st at
    /// `x * states + st`, states = signals x 4 headings): a crossing on a detour reads one byte
    /// without loading its table's header first ([`Sim::set_table`]).
    best: Vec<u8>,
    wrong_lane_timeout: u32,
    reroutes: u64,
    /// How many vehicles left the grid by another exit (the spill-back time-outs in a row are
    /// [`Hot::stuck`]).
    early_exits: u64,
    /// Insertion lane of each waiting queue (the entrances' entry lanes; with a [`TripPlan`]
    /// also lane 0 of approach edges inside the grid).
    origin_lane: Vec<u32>,
    /// Dawdling uniforms from a hash of (seed, vehicle, second) instead of the sequential
    /// dynamics stream, so they do not depend on the order of the lane updates.
    hash_dyn: bool,
    dyn_key: u64,
    /// Update the signals' controllers in parallel (paper rules; same result).
    par_signals: bool,
    /// Plan the vehicles' speeds of all lanes in parallel, then apply them in lane order (needs
    /// `hash_dyn`; the result does not depend on the number of threads).
    par_lanes: bool,
    /// The threads of `par_signals` and `par_lanes` (see [`crate::team`]).
    team: Option<Team>,
    /// The active lanes of this second (after `prune_and_snapshot`), in index order.
    act_ids: Vec<u32>,
    /// Prefetch along the lanes ([`PF_MIN_SEGS`]).
    pf: bool,
    t_now: i64,
    lc_cand: Vec<u32>,
    /// The band of each candidate's lane where it was listed ([`LC_UNKNOWN`] if its vehicle may
    /// still cross a lane end before phase D, which then looks it up).
    lc_cand_band: Vec<u8>,
    /// Phase D on the team: each lane's band ([`lc_band`]), and this second's candidates by band.
    lc_part: Vec<u8>,
    lc_order: Vec<u32>,
    entered: Vec<u32>,
    /// Bitset of segments that may hold vehicles.
    active: Vec<u64>,
    /// Halting vehicles per segment (speeds after the last position update).
    halt: Vec<u16>,
    halt_next: Vec<u16>,
    /// Position and speed of each active lane's rear vehicle as of the previous second (one pair
    /// per lane: a leader across a lane end costs one cache line).
    back: Vec<[f64; 2]>,
    /// The same for the next second, kept as the lanes change: the position update writes each
    /// lane's rear vehicle after it moved, and every later change of a lane's vehicles writes it
    /// again ([`Sim::set_rear`]); [`Sim::prune_and_snapshot`] swaps it with `back`.
    back_next: Vec<[f64; 2]>,
    /// Lanes that lost their last vehicle since the last [`Sim::prune_and_snapshot`] (they may
    /// have gained one again since).
    emptied: Vec<u32>,
    /// Signal states (`Ctl::s`) for the dynamics: one byte per signal for the junction tests of
    /// the position update instead of a `Ctl` each (written by the team's signals' pass, or
    /// copied at the start of the dynamics).
    sig_s: Vec<u8>,
    /// The second whose signal states the team's signals' pass wrote into `sig_s` itself.
    sig_s_t: i64,
}

/// The light of `phase` under the displayed state `s` (2p green, 2p+1 yellow).
#[inline]
fn light_of(s: u8, phase: u8) -> Light {
    if s == 2 * phase {
        Light::G
    } else if s == 2 * phase + 1 {
        Light::Y
    } else {
        Light::R
    }
}

impl<'a> Sim<'a> {
    /// States of a routing table (signals x 4 headings).
    #[inline(always)]
    fn n_states(&self) -> usize {
        self.net.rows * self.net.cols * 4
    }

    /// Where [`Sim::best`] holds the best turn towards destination `x` from state `st`.
    #[inline(always)]
    fn best_index(&self, x: usize, st: usize) -> usize {
        x * self.n_states() + st
    }

    /// The best turn towards destination `x` from state `st` (its table computed).
    #[inline(always)]
    fn best_turn(&self, x: usize, st: usize) -> u8 {
        self.best[self.best_index(x, st)]
    }

    /// Keep destination `x`'s table, its best turns moved into [`Sim::best`].
    fn set_table(&mut self, x: usize, mut tb: DestTable) {
        let n_state = self.n_states();
        debug_assert_eq!(tb.best.len(), n_state);
        if self.best.is_empty() {
            self.best = vec![0; self.detour_tables.len() * n_state];
        }
        let at = self.best_index(x, 0);
        self.best[at..at + n_state].copy_from_slice(&tb.best);
        tb.best = Vec::new();
        self.detour_tables[x] = tb;
    }

    #[inline]
    fn in_window(&self, t: i64) -> bool {
        t >= self.warmup && t <= self.horizon
    }

    #[inline]
    fn next_turn(&self, v: u32) -> u8 {
        self.hot[v as usize].nturn
    }

    /// Turn at the next signal from the route and cursor (straight once past the last signal).
    #[inline]
    fn turn_at_cursor(&self, v: u32) -> u8 {
        let tr = &self.trip[v as usize];
        let c = tr.cursor as usize;
        if c < tr.turns_n as usize {
            self.net.turns[tr.turns_off as usize + c]
        } else {
            1
        }
    }

    /// The light of `phase` at signal `sig` during the dynamics (from `sig_s`).
    #[inline]
    fn light_dyn(&self, sig: u32, phase: u8) -> Light {
        light_of(self.sig_s[sig as usize], phase)
    }

    /// During the position update (after `prune_and_snapshot`): whether lane `s` holds vehicles
    /// (the active set is then exactly the non-empty lanes; one bit instead of a deque header).
    #[inline]
    fn lane_active(&self, s: u32) -> bool {
        let a = self.active[(s >> 6) as usize] >> (s & 63) & 1 != 0;
        debug_assert_eq!(a, !self.lanes[s as usize].is_empty());
        a
    }

    /// Vehicles (n), the level-weighted count of entitled vehicles (e; with weights 1 the number
    /// of entitled vehicles) and preempting vehicles within sensor range on the bidder lanes of a
    /// phase.
    fn sense(&self, sig: usize, p: usize) -> (u32, f64, u32) {
        if self.cfg.controller == ControllerKind::MaxPressure && self.n_preempt_in_net == 0 {
            return (self.count_in_range(sig, p), 0.0, 0);
        }
        if self.sense_counters {
            let k = sig * 4 + p;
            return (self.phase_n[k], self.phase_e[k], self.phase_pre[k]);
        }
        let (mut n, mut e, mut pre) = (0u32, 0.0f64, 0u32);
        let range = self.cfg.sensor_range_m;
        for &lane in self.net.bidders[sig * 4 + p].iter() {
            if lane == NONE {
                continue;
            }
            let len = self.net.segs[lane as usize].len;
            for &v in self.lanes[lane as usize].iter() {
                if len - self.hot[v as usize].pos > range {
                    break;
                }
                n += 1;
                let l = self.trip[v as usize].level;
                e += self.lw[l as usize];
                pre += (l as u16 >= self.preempt) as u32;
            }
        }
        (n, e, pre)
    }

    /// Vehicles within sensor range on the bidder lanes of a phase (no label lookups).
    fn count_in_range(&self, sig: usize, p: usize) -> u32 {
        if self.all_in_range {
            return self.phase_n[sig * 4 + p];
        }
        let mut n = 0u32;
        let range = self.cfg.sensor_range_m;
        for &lane in self.net.bidders[sig * 4 + p].iter() {
            if lane == NONE {
                continue;
            }
            let len = self.net.segs[lane as usize].len;
            for &v in self.lanes[lane as usize].iter() {
                if len - self.hot[v as usize].pos > range {
                    break;
                }
                n += 1;
            }
        }
        n
    }

    /// Preempting vehicles per phase of signal `sig` (all zero when there is none in the network).
    fn preempting(&self, sig: usize) -> [u32; 4] {
        let mut pre = [0u32; 4];
        if self.n_preempt_in_net > 0 {
            for (q, x) in pre.iter_mut().enumerate() {
                *x = self.sense(sig, q).2;
            }
        }
        pre
    }

    /// The phase to preempt for: the one with the most preempting vehicles (ties: lowest index),
    /// `None` when the current phase `p` has one itself or no phase has any.
    fn preempt_target(pre: &[u32; 4], p: usize) -> Option<usize> {
        if pre[p] > 0 {
            return None;
        }
        let mut best: Option<usize> = None;
        for q in 0..4 {
            if pre[q] > 0 && best.is_none_or(|b| pre[q] > pre[b]) {
                best = Some(q);
            }
        }
        best
    }

    /// Pressure-pass bid of phase `p` at signal `sig`: per movement of its bidder lanes, the
    /// vehicles in sensor range that take it minus the vehicles on its internal and target lanes
    /// (at least 0), and 0 when the target lane has no room (spill-back); the entitled vehicles of
    /// movements with room, level-weighted. Returns ((1 - tau) pressure + tau entitled, vehicles in
    /// range, vehicles in range on movements with room).
    fn pressure_bid(&self, sig: usize, p: usize) -> (f64, u32, u32) {
        let net = self.net;
        let range = self.cfg.sensor_range_m;
        let tau = self.cfg.tau;
        let (mut n, mut movable) = (0u32, 0u32);
        let (mut pres, mut e) = (0.0f64, 0.0f64);
        for &lane in net.bidders[sig * 4 + p].iter() {
            if lane == NONE {
                continue;
            }
            let sg = &net.segs[lane as usize];
            let mut u = [0u32; 3];
            let mut ue = [0.0f64; 3];
            for &v in self.lanes[lane as usize].iter() {
                if sg.len - self.hot[v as usize].pos > range {
                    break;
                }
                n += 1;
                let mut t = self.hot[v as usize].nturn as usize;
                if sg.conn[t] == NONE {
                    // wrong lane: it waits in this lane's through / left movement
                    t = if sg.lane == 1 { LEFT } else { STRAIGHT } as usize;
                }
                u[t] += 1;
                ue[t] += self.lw[self.trip[v as usize].level as usize];
            }
            for t in 0..3 {
                if u[t] == 0 {
                    continue;
                }
                let int = sg.conn[t];
                let tgt = net.segs[int as usize].next;
                if !self.room_after(int, tgt) {
                    continue;
                }
                movable += u[t];
                // downstream queue: halting vehicles on the internal and target lanes
                let d = (self.halt[tgt as usize] + self.halt[int as usize]) as f64;
                pres += (u[t] as f64 - d).max(0.0);
                e += ue[t];
            }
        }
        ((1.0 - tau) * pres + tau * e, n, movable)
    }

    fn bids(&self, sig: usize) -> ([f64; 4], [u32; 4]) {
        let mut b = [0.0; 4];
        let mut ns = [0u32; 4];
        let tau = self.cfg.tau;
        if self.cfg.controller == ControllerKind::PressurePass {
            for p in 0..4 {
                let (x, n, _) = self.pressure_bid(sig, p);
                b[p] = x + SPILL_OVERRIDE * self.spilled_back(sig, p) as f64;
                ns[p] = n;
            }
            return (b, ns);
        }
        for p in 0..4 {
            let (n, e, _) = self.sense(sig, p);
            ns[p] = n;
            b[p] = match self.cfg.controller {
                ControllerKind::PriorityPass => {
                    (1.0 - tau) * n as f64
                        + tau * e
                        + SPILL_OVERRIDE * self.spilled_back(sig, p) as f64
                }
                _ => n as f64,
            };
        }
        (b, ns)
    }

    /// Queue override (Priority Pass and pressure-pass; issue 14): the bidder lanes of phase `p`
    /// at `sig` whose queue has spilled back to the lane start (fewer than [`SPILL_SLOTS`] free
    /// vehicle places after the halting vehicles, so the junction upstream is about to be
    /// blocked) and whose front vehicle can leave (its movement has room). Each adds
    /// [`SPILL_OVERRIDE`] to the phase's bid, as an upstream queue detector overrides the normal
    /// phase choice in real adaptive controllers.
    fn spilled_back(&self, sig: usize, p: usize) -> u32 {
        let net = self.net;
        let mut k = 0;
        for &lane in net.bidders[sig * 4 + p].iter() {
            if lane == NONE {
                continue;
            }
            let sg = &net.segs[lane as usize];
            if self.halt[lane as usize] as i32 <= self.spill_halts[lane as usize] {
                continue;
            }
            let Some(&f) = self.lanes[lane as usize].front() else {
                continue;
            };
            let mut t = self.hot[f as usize].nturn as usize;
            if sg.conn[t] == NONE {
                // wrong lane: it waits in this lane's through / left movement
                t = if sg.lane == 1 { LEFT } else { STRAIGHT } as usize;
            }
            let int = sg.conn[t];
            k += self.room_after(int, net.segs[int as usize].next) as u32;
        }
        k
    }

    fn control(&mut self, t: i64) {
        match self.cfg.controller {
            ControllerKind::FixedCycle => {
                let (f1, f2) = (self.t_f1, self.t_f2);
                let cyc = 2 * f1 + 2 * f2 + 4 * YELLOW_S;
                let d = (f1 + f2) / 2;
                let cols = self.net.cols;
                for (i, c) in self.ctl.iter_mut().enumerate() {
                    let (r, cc) = (i / cols, i % cols);
                    let off = if (r + cc) % 2 == 1 { d } else { 0 };
                    if t < off {
                        c.p = 0;
                        c.s = 0;
                        continue;
                    }
                    let x = (t - off) % cyc;
                    let bounds = [f1, YELLOW_S, f2, YELLOW_S, f1, YELLOW_S, f2, YELLOW_S];
                    let mut acc = 0;
                    for (k, &b) in bounds.iter().enumerate() {
                        if x < acc + b {
                            c.s = k as u8;
                            c.p = (k / 2) as u8;
                            break;
                        }
                        acc += b;
                    }
                }
            }
            _ => match self.cfg.rules {
                Rules::Reference if self.cfg.controller != ControllerKind::PressurePass => {
                    self.control_reference()
                }
                _ => self.control_paper(t),
            },
        }
    }

    fn control_reference(&mut self) {
        let max_g = self.cfg.max_green_ref_s.round() as i64;
        for i in 0..self.ctl.len() {
            let mode = self.ctl[i].mode;
            match mode {
                M_READY => {
                    self.ctl[i].g += 1;
                    let (mut b, _) = self.bids(i);
                    let p = self.ctl[i].p as usize;
                    if self.ctl[i].g > max_g {
                        b[p] = -10000.0;
                    }
                    let mx = b.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                    let mut w = [0u8; 4];
                    let mut nw = 0;
                    for (q, &bq) in b.iter().enumerate() {
                        if bq == mx {
                            w[nw] = q as u8;
                            nw += 1;
                        }
                    }
                    let mut win = if nw == 1 {
                        w[0]
                    } else {
                        w[self.ctl_rng.below(nw)]
                    };
                    if self.n_preempt_in_net > 0 {
                        let pre = self.preempting(i);
                        if pre[p] > 0 && self.ctl[i].g <= max_g {
                            win = p as u8;
                        } else if let Some(q) = Self::preempt_target(&pre, p) {
                            win = q as u8;
                        }
                    }
                    let c = &mut self.ctl[i];
                    if win as usize == p {
                        c.mode = M_HOLD;
                        c.k = self.t_auc - 1;
                    } else {
                        c.s = 2 * c.p + 1;
                        c.p = win;
                        c.mode = M_CHANGING;
                        c.k = YELLOW_S - 1;
                    }
                }
                M_CHANGING => {
                    let c = &mut self.ctl[i];
                    if c.k > 0 {
                        c.k -= 1;
                    } else {
                        c.s = 2 * c.p;
                        c.g = 0;
                        c.mode = M_MIN_GREEN;
                        c.k = self.t_min - 1;
                    }
                }
                _ => {
                    // preemption: during a hold (minimum green over) switch at once
                    if mode == M_HOLD && self.n_preempt_in_net > 0 {
                        let p = self.ctl[i].p as usize;
                        if let Some(q) = Self::preempt_target(&self.preempting(i), p) {
                            let c = &mut self.ctl[i];
                            c.g += 1;
                            c.s = 2 * c.p + 1;
                            c.p = q as u8;
                            c.mode = M_CHANGING;
                            c.k = YELLOW_S - 1;
                            continue;
                        }
                    }
                    let c = &mut self.ctl[i];
                    c.g += 1;
                    if c.k > 0 {
                        c.k -= 1;
                    } else {
                        c.mode = M_READY;
                    }
                }
            }
        }
    }

    /// Whether phase `q` of signal `sig` has a vehicle anywhere on its bidder lanes.
    #[inline]
    fn occupied(&self, sig: usize, q: usize) -> bool {
        self.phase_n[sig * 4 + q] > 0
    }

    /// Vehicle `v` entered (`d` = 1) or left (`d` = -1) lane `s`: keeps [`Sim::phase_n`],
    /// [`Sim::phase_e`] and [`Sim::phase_pre`].
    #[inline]
    fn lane_count(&mut self, s: u32, v: u32, d: i32) {
        let sg = &self.net.segs[s as usize];
        if sg.kind == SegKind::Approach {
            let k = sg.sig as usize * 4 + sg.phase as usize;
            self.phase_n[k] = self.phase_n[k].wrapping_add_signed(d);
            let l = self.trip[v as usize].level;
            if l > 0 {
                self.phase_e[k] += d as f64 * self.lw[l as usize];
                if l as u16 >= self.preempt {
                    self.phase_pre[k] = self.phase_pre[k].wrapping_add_signed(d);
                }
            }
        }
    }

    /// Hard maximum red (paper rules): the red, occupied phases of signal `i` other than `first`
    /// (earliest deadline first), and whether serving `first` at once (its green `YELLOW_S` after
    /// `t`, or at `t` itself when `first` is the current phase held one more second) and then
    /// the others with one yellow and one minimum green each still gives every one its green by
    /// its deadline (wait start + max red).
    fn plan_feasible(&self, c: &Ctl, t: i64, first: usize, now_green: bool) -> bool {
        let max_red = self.max_red;
        let mut dl = [i64::MAX; 4];
        let mut n = 0;
        for q in 0..4 {
            if q == first || c.wait_since[q] < 0 {
                continue;
            }
            dl[n] = c.wait_since[q] + max_red;
            n += 1;
        }
        if first != c.p as usize && c.wait_since[first] >= 0 {
            // `first` itself must make its own deadline
            if t + YELLOW_S > c.wait_since[first] + max_red {
                return false;
            }
        }
        dl[..n].sort_unstable();
        // green of `first` starts at g0; each next phase one yellow + one minimum green later
        let g0 = if now_green { t + 1 } else { t + YELLOW_S };
        // when holding the current phase one more second, its minimum green may already be over
        let first_min = if now_green {
            (self.t_min - (t + 1 - c.green_since)).max(0)
        } else {
            self.t_min
        };
        let mut g = g0 + first_min;
        for &d in dl[..n].iter() {
            g += YELLOW_S;
            if g > d {
                return false;
            }
            g += self.t_min;
        }
        true
    }

    /// The red, occupied phase of signal `i` with the earliest deadline (not `p`).
    fn earliest_deadline(c: &Ctl) -> Option<usize> {
        let p = c.p as usize;
        (0..4)
            .filter(|&q| q != p && c.wait_since[q] >= 0)
            .min_by_key(|&q| (c.wait_since[q], q))
    }

    fn control_paper(&mut self, t: i64) {
        // every signal reads only lane state and its own controller: signals are independent, so
        // large grids update them in parallel (same result as in order)
        let mut ctl = std::mem::take(&mut self.ctl);
        let mut occ = std::mem::take(&mut self.occ_bits);
        // in a recorded second the team's chunks also record their signals' statistics (what
        // `record` would do next from the same state), while the signals are in the cache
        let rec = self.in_window(t);
        let recs = SharedSlice(self.sig_rec.as_mut_ptr());
        let shown = SharedSlice(self.sig_s.as_mut_ptr());
        let me: &Sim = self;
        if let Some(team) = me.team.as_ref().filter(|_| me.par_signals) {
            const CH: usize = 64;
            let parts = team.map_chunks_mut(&mut ctl, CH, |k, cs| {
                let mut bits = [0u8; CH];
                let mut ty = SigTally::default();
                for j in 0..cs.len() {
                    if me.pf {
                        me.prefetch_signal(cs, k * CH, j);
                    }
                    let i = k * CH + j;
                    bits[j] = me.paper_signal(&mut cs[j], i, t);
                    // SAFETY: signal `i` is in this chunk only, and nothing reads `sig_s`
                    // during this pass (the dynamics read it after)
                    unsafe { *shown.at(i) = cs[j].s };
                    if rec {
                        // SAFETY: signal `i` is in this chunk only, and nothing else reads
                        // `sig_rec` during this pass.
                        let r = unsafe { &mut *recs.at(i) };
                        me.record_signal(r, i, cs[j].s, Some(bits[j]), t, &mut ty);
                    }
                }
                (bits, ty)
            });
            for (o, b) in occ.iter_mut().zip(parts.iter().flat_map(|p| p.0.iter())) {
                *o = *b;
            }
            self.sig_s_t = t;
            if rec {
                let tally = parts
                    .into_iter()
                    .fold(SigTally::default(), |a, (_, ty)| a.add(ty));
                self.sig_tally = std::mem::take(&mut self.sig_tally).add(tally);
                self.sig_recorded_t = t;
            }
        } else {
            for (i, (c, o)) in ctl.iter_mut().zip(occ.iter_mut()).enumerate() {
                *o = me.paper_signal(c, i, t);
            }
        }
        self.ctl = ctl;
        self.occ_bits = occ;
        self.occ_bits_t = t;
    }

    /// Prefetches for the paper rules at the signals of a chunk `cs` (the first is signal
    /// `first`), a few signals ahead of its `j`-th: the movements of every phase of one (read
    /// by the test of an unusable green, the most missed load of the signals' pass), then the
    /// halting counts that test reads for the green phase of a nearer one.
    #[inline(always)]
    fn prefetch_signal(&self, cs: &[Ctl], first: usize, j: usize) {
        let far = (first + j + PF_FAR) * 4;
        if far + 3 < self.phase_moves.len() {
            prefetch(&self.phase_moves[far]);
            prefetch(&self.phase_moves[far + 3]);
        }
        if let Some(c) = cs.get(j + PF_NEAR) {
            let k = (first + j + PF_NEAR) * 4 + c.p as usize;
            for &(int, tgt) in &self.phase_moves[k] {
                if int != NONE {
                    prefetch(&self.halt[int as usize]);
                    prefetch(&self.halt[tgt as usize]);
                    prefetch(&self.room_halts[tgt as usize]);
                }
            }
        }
    }

    /// Paper rules at signal `i` in second `t` (controller `c`, taken out of `self.ctl`): end of
    /// yellow or the decision, then the wait starts of the red (or yellow), occupied phases as
    /// `max_red_occupied_s` measures them. Returns the occupancy bits of the non-green phases
    /// (kept for `record` in the same second).
    fn paper_signal(&self, c: &mut Ctl, i: usize, t: i64) -> u8 {
        if c.in_yellow {
            if t >= c.yellow_end {
                c.in_yellow = false;
                c.p = c.next_p;
                c.s = 2 * c.p;
                c.green_since = t;
                c.next_auc = t + self.t_min;
            }
        } else {
            self.decide_paper(c, i, t);
        }
        let green = if c.in_yellow { 4 } else { c.p as usize };
        let mut bits = 0u8;
        let mut min_wait = i64::MAX;
        for q in 0..4 {
            let occ = q != green && self.occupied(i, q);
            bits |= (occ as u8) << q;
            if !occ {
                c.wait_since[q] = -1;
            } else {
                if c.wait_since[q] < 0 {
                    c.wait_since[q] = t;
                }
                min_wait = min_wait.min(c.wait_since[q]);
            }
        }
        c.min_wait = min_wait;
        bits
    }

    /// Whether the green of phase `p` at signal `i` is of no use: it has vehicles in sensor range
    /// but none whose movement has room after the junction, while another phase has one that can
    /// go.
    fn green_unusable(&self, i: usize, p: usize) -> bool {
        // no vehicle on the phase, or every movement of its lanes has room: usable (or unused)
        if self.phase_n[i * 4 + p] == 0
            || self.phase_moves[i * 4 + p]
                .iter()
                .all(|&(int, tgt)| int == NONE || self.room_after(int, tgt))
        {
            return false;
        }
        // fast path (every second at every signal): a front vehicle whose movement has room makes
        // the green usable (approach lanes are shorter than the sensor range, so this is exact)
        let net = self.net;
        for &lane in net.bidders[i * 4 + p].iter() {
            if lane == NONE {
                continue;
            }
            let Some(&f) = self.lanes[lane as usize].front() else {
                continue;
            };
            let sg = &net.segs[lane as usize];
            let mut t = self.hot[f as usize].nturn as usize;
            if sg.conn[t] == NONE {
                t = if sg.lane == 1 { LEFT } else { STRAIGHT } as usize;
            }
            let int = sg.conn[t];
            if sg.len - self.hot[f as usize].pos <= self.cfg.sensor_range_m
                && self.room_after(int, net.segs[int as usize].next)
            {
                return false;
            }
        }
        let (n, movable) = self.sensed_movable(i, p);
        n && !movable && (0..4).any(|q| q != p && self.sensed_movable(i, q).1)
    }

    /// Whether phase `p` of signal `sig` has a vehicle in sensor range, and whether one of those
    /// is on a movement with room (as `pressure_bid`'s vehicles in range > 0 and movable > 0;
    /// stops at the first movable vehicle).
    fn sensed_movable(&self, sig: usize, p: usize) -> (bool, bool) {
        if self.phase_n[sig * 4 + p] == 0 {
            return (false, false);
        }
        let net = self.net;
        let range = self.cfg.sensor_range_m;
        let mut n = false;
        for &lane in net.bidders[sig * 4 + p].iter() {
            if lane == NONE {
                continue;
            }
            let sg = &net.segs[lane as usize];
            // room per movement of this lane, looked up once
            let mut room: [Option<bool>; 3] = [None; 3];
            for &v in self.lanes[lane as usize].iter() {
                if sg.len - self.hot[v as usize].pos > range {
                    break;
                }
                n = true;
                let mut t = self.hot[v as usize].nturn as usize;
                if sg.conn[t] == NONE {
                    t = if sg.lane == 1 { LEFT } else { STRAIGHT } as usize;
                }
                let r = *room[t].get_or_insert_with(|| {
                    let int = sg.conn[t];
                    self.room_after(int, net.segs[int as usize].next)
                });
                if r {
                    return (true, true);
                }
            }
        }
        (n, false)
    }

    fn decide_paper(&self, c: &mut Ctl, i: usize, t: i64) {
        let el = t - c.green_since;
        let p = c.p as usize;
        let mut target: Option<usize> = None;
        // hard maximum red: switch now (cutting the minimum green short if need be) when holding
        // the current phase one more second would make some deadline unreachable (phases that
        // became occupied this second have a deadline max_red away and cannot bind yet)
        // (when the whole plan -- hold 1 s, finish the minimum green, three yellows and minimum
        // greens -- fits before the earliest deadline there is nothing to check)
        let horizon = t + 1 + self.t_min + 3 * (YELLOW_S + self.t_min);
        if horizon >= c.min_wait.saturating_add(self.max_red) && !self.plan_feasible(c, t, p, true)
        {
            target = Self::earliest_deadline(c);
        }
        let mut hold_for_preempt = false;
        if target.is_none() && el >= self.t_min && self.n_preempt_in_net > 0 {
            let pre = self.preempting(i);
            if pre[p] > 0 {
                hold_for_preempt = true;
            } else if let Some(q) = Self::preempt_target(&pre, p) {
                target = if self.plan_feasible(c, t, q, false) {
                    Some(q)
                } else {
                    Self::earliest_deadline(c)
                };
            }
        }
        let mut auction = t == c.next_auc;
        if auction {
            c.next_auc += self.t_auc;
        } else if target.is_none()
            && !hold_for_preempt
            && el >= 1
            && self.cfg.controller != ControllerKind::MaxPressure
            && self.green_unusable(i, p)
        {
            // a green no vehicle can use (every vehicle of the phase in sensor range faces a full
            // exit lane, e.g. a phase served for its maximum-red deadline): auction now instead
            // of after the minimum green (issue 14)
            auction = true;
        }
        if target.is_none() && !hold_for_preempt && auction {
            let (b, mut ns) = self.bids(i);
            if self.cfg.controller == ControllerKind::PressurePass {
                // spill-back protection: only phases with a vehicle on a movement with room
                // compete (the maximum red still serves blocked ones)
                for (q, nq) in ns.iter_mut().enumerate() {
                    *nq = self.pressure_bid(i, q).2;
                }
            }
            // highest bid among occupied phases; ties keep current, then lowest index
            let mut win: Option<usize> = None;
            for q in 0..4 {
                if ns[q] == 0 {
                    continue;
                }
                match win {
                    None => win = Some(q),
                    Some(w) => {
                        if b[q] > b[w] || (b[q] == b[w] && q == p) {
                            win = Some(q);
                        }
                    }
                }
            }
            if let Some(w) = win {
                if w != p {
                    // the winner goes first only if the deadlines of the others still hold
                    target = if self.plan_feasible(c, t, w, false) {
                        Some(w)
                    } else {
                        Self::earliest_deadline(c)
                    };
                }
            }
        }
        if let Some(q) = target {
            c.red_since[p] = t;
            c.in_yellow = true;
            c.yellow_end = t + YELLOW_S;
            c.next_p = q as u8;
            c.s = 2 * c.p + 1;
        }
    }

    #[inline]
    fn count_passage(&mut self, v: u32, seg: u32) {
        let k = self.net.segs[seg as usize].exit_key;
        if k == NONE {
            return;
        }
        let sig = k / 3;
        let bit = 1u8 << (k % 3);
        let vi = v as usize;
        if self.trip[vi].pass_sig != sig {
            self.trip[vi].pass_sig = sig;
            self.trip[vi].pass_mask = 0;
        }
        if self.trip[vi].pass_mask & bit == 0 {
            self.trip[vi].pass_mask |= bit;
            self.ref_passages += 1;
        }
    }

    fn record(&mut self, t: i64) {
        if t == self.warmup {
            // vehicles already in the network at the first recorded second
            for s in 0..self.lanes.len() {
                let kind = self.net.segs[s].kind;
                for i in 0..self.lanes[s].len() {
                    let v = self.lanes[s][i];
                    match kind {
                        SegKind::Entry if self.start_t[v as usize] < 0 => {
                            self.start_t[v as usize] = t as i32;
                        }
                        SegKind::Exit => self.seen_exit[v as usize] = true,
                        _ => {}
                    }
                    self.count_passage(v, s as u32);
                }
            }
        }
        self.queue_ref_sum += self.on_approach as f64;
        self.veh_sec += (self.n_in_net + self.n_waiting) as f64;
        self.net_veh_sum += self.n_in_net as f64;
        // signal statistics: each signal's own state, then sums that are exact in any order
        // (integer-valued), so the team's chunks give the sequential result (the signals' pass
        // may have recorded them already)
        if self.sig_recorded_t == t {
            return;
        }
        let paper_bits = self.occ_bits_t == t;
        let mut recs = std::mem::take(&mut self.sig_rec);
        let me: &Sim = self;
        let tally = match me.team.as_ref().filter(|_| me.par_signals) {
            Some(team) => {
                const CH: usize = 64;
                team.map_chunks_mut(&mut recs, CH, |k, rs| {
                    let mut ty = SigTally::default();
                    for (j, r) in rs.iter_mut().enumerate() {
                        let i = k * CH + j;
                        let bits = paper_bits.then(|| me.occ_bits[i]);
                        me.record_signal(r, i, me.ctl[i].s, bits, t, &mut ty);
                    }
                    ty
                })
                .into_iter()
                .fold(SigTally::default(), SigTally::add)
            }
            None => {
                let mut ty = SigTally::default();
                for (i, r) in recs.iter_mut().enumerate() {
                    let bits = paper_bits.then(|| me.occ_bits[i]);
                    me.record_signal(r, i, me.ctl[i].s, bits, t, &mut ty);
                }
                ty
            }
        };
        self.sig_rec = recs;
        self.sig_tally = std::mem::take(&mut self.sig_tally).add(tally);
    }

    /// Signal `i`'s statistics in recorded second `t` (its recording state `r`, taken out of
    /// `self.sig_rec`; its displayed state `s`, and the occupancy bits of its non-green phases if
    /// the paper rules' pass computed them this second), added to `ty`.
    fn record_signal(
        &self,
        r: &mut SigRec,
        i: usize,
        s: u8,
        paper_bits: Option<u8>,
        t: i64,
        ty: &mut SigTally,
    ) {
        if t != self.warmup && s == r.prev_s {
            // same signal state as in the last recorded second: no run ends, and the green
            // phase's wait was closed then; only the waits of the other phases move on
            let green = if s & 1 == 0 { (s / 2) as usize } else { 4 };
            for p in 0..4usize {
                if p == green {
                    continue;
                }
                let occ = match paper_bits {
                    Some(b) => b >> p & 1 != 0,
                    None => self.occupied(i, p),
                };
                if !occ {
                    r.occ_since[p] = -1;
                } else if r.occ_since[p] < 0 {
                    r.occ_since[p] = t;
                }
            }
            return;
        }
        ty.state_changes += 1;
        r.prev_s = s;
        for p in 0..4u8 {
            let k = light_of(s, p);
            let j = p as usize;
            // longest wait of an occupied phase for its green (yellow counts as red)
            if k == Light::G {
                if r.occ_since[j] >= 0 {
                    let w = (t - r.occ_since[j]) as f64;
                    if w > ty.red_occ_max {
                        ty.red_occ_max = w;
                    }
                    r.occ_since[j] = -1;
                }
            } else {
                let occ = match paper_bits {
                    Some(b) => b >> p & 1 != 0,
                    None => self.occupied(i, p as usize),
                };
                if !occ {
                    r.occ_since[j] = -1;
                } else if r.occ_since[j] < 0 {
                    r.occ_since[j] = t;
                }
            }
            if t == self.warmup {
                r.run_kind[j] = k;
                r.run_start[j] = t;
            } else if k != r.run_kind[j] {
                let len = (t - r.run_start[j]) as f64;
                let w = LINKS_PER_PHASE[p as usize];
                match r.run_kind[j] {
                    Light::G => {
                        ty.green_sum += w * len;
                        ty.green_n += w;
                    }
                    Light::R => {
                        ty.red_sum += w * len;
                        ty.red_n += w;
                        if len > ty.red_max {
                            ty.red_max = len;
                        }
                    }
                    Light::Y => {}
                }
                r.run_kind[j] = k;
                r.run_start[j] = t;
            }
        }
    }

    /// Junction-blocking avoidance (as SUMO's checkRewindLinkLanes): the space of the target lane
    /// minus the gross length of its halting vehicles and of halting vehicles on the internal lane
    /// must hold one more vehicle; moving vehicles are assumed to keep moving.
    #[inline]
    fn room_after(&self, int: u32, tgt: u32) -> bool {
        self.halt[tgt as usize] as i32 + self.halt[int as usize] as i32
            <= self.room_halts[tgt as usize]
    }

    #[inline]
    fn mark(&mut self, s: u32) {
        self.active[(s >> 6) as usize] |= 1u64 << (s & 63);
    }

    /// Insert `v` into lane `s` keeping the front-to-back order.
    fn push_sorted(&mut self, s: u32, v: u32) {
        self.mark(s);
        self.lane_count(s, v, 1);
        let h = self.hot[v as usize];
        let q = &mut self.lanes[s as usize];
        let n = q.len();
        q.push_back(v);
        // the rear's position is `back_next`'s (one load instead of the rear's id, then its
        // state): behind it or level with it, `v` is the new rear
        debug_assert!(n == 0 || self.back_next[s as usize][0] == self.hot[q[n - 1] as usize].pos);
        if n == 0 || self.back_next[s as usize][0] >= h.pos {
            self.back_next[s as usize] = [h.pos, h.spd];
            return;
        }
        // ahead of the rear (its lane's rear is unchanged)
        let mut i = n;
        while i > 0 && self.hot[q[i - 1] as usize].pos < h.pos {
            q.swap(i - 1, i);
            i -= 1;
        }
    }

    /// Step 5: vehicle dynamics for second t, one method per phase of the synchronous update.
    fn dynamics(&mut self, t: i64, rec: bool) {
        self.lc_cand.clear();
        self.lc_cand_band.clear();
        if self.sig_s_t != t {
            for (d, c) in self.sig_s.iter_mut().zip(self.ctl.iter()) {
                *d = c.s;
            }
        }
        self.prune_and_snapshot();
        // Phase A+B: new speeds from the previous state (synchronous update), then positions.
        let halting = self.move_vehicles();
        if rec {
            self.queue_halt_sum += halting as f64;
        }
        self.commit_halts();
        // Phase C: transfers across segment ends.
        self.transfer_lane_ends(t);
        // Phase D: strategic lane changes, then passages of the vehicles that entered a lane.
        self.strategic_lane_changes(t);
        self.count_entered(t);
        // Phase E: insertions.
        self.insert_waiting(t);
    }

    /// Drop the lanes emptied since the last second from the active set, take the rear vehicles'
    /// states kept since the last position update as this second's (leaders across segment
    /// boundaries read these, so positions can be updated in the same pass), and list the active
    /// lanes in index order.
    fn prune_and_snapshot(&mut self) {
        std::mem::swap(&mut self.back, &mut self.back_next);
        for k in 0..self.emptied.len() {
            let s = self.emptied[k] as usize;
            // (the bit itself: `lane_active` asserts that it matches the lane, which is what
            // this loop restores)
            if self.lanes[s].is_empty() && self.active[s >> 6] >> (s & 63) & 1 != 0 {
                self.active[s >> 6] &= !(1u64 << (s & 63));
                // inactive from now on: both halting buffers hold its count (see
                // `commit_halts`)
                self.halt_next[s] = self.halt[s];
            }
        }
        self.emptied.clear();
        let mut ids = std::mem::take(&mut self.act_ids);
        ids.clear();
        for wi in 0..self.active.len() {
            let mut w = self.active[wi];
            while w != 0 {
                ids.push((wi * 64 + w.trailing_zeros() as usize) as u32);
                w &= w - 1;
            }
        }
        self.act_ids = ids;
    }

    /// Lane `s`'s vehicles changed after the position update: its rear vehicle's state for the
    /// next second, or, if it has none left, a note for [`Sim::prune_and_snapshot`].
    #[inline]
    fn set_rear(&mut self, s: u32) {
        match self.lanes[s as usize].back() {
            Some(&b) => {
                let h = self.hot[b as usize];
                self.back_next[s as usize] = [h.pos, h.spd];
            }
            None => self.emptied.push(s),
        }
    }

    /// Lane `s` lost its front vehicle: its rear is the same unless it has none left.
    #[inline]
    fn note_pop(&mut self, s: u32) {
        if self.lanes[s as usize].is_empty() {
            self.emptied.push(s);
        }
    }

    /// Phase A+B on every active lane; returns the vehicles halting on approach lanes (speeds of
    /// the previous second). With `par_lanes` the speeds of all lanes are planned in parallel
    /// from the previous state (phase A reads nothing phase A writes), then applied in lane
    /// order (dawdling, positions, lane-change candidates), so the result is the same.
    fn move_vehicles(&mut self) -> usize {
        let mut halting = 0usize;
        if self.par_lanes {
            return self.move_vehicles_par();
        }
        // the lanes left active by `prune_and_snapshot`, in index order, with the same
        // prefetch pipeline (lane header, then its front vehicles' ids, then their states)
        let ids = std::mem::take(&mut self.act_ids);
        for k in 0..ids.len() {
            if self.pf {
                self.prefetch_move(&ids, k);
            }
            halting += self.move_lane(ids[k] as usize);
        }
        self.act_ids = ids;
        halting
    }

    /// Prefetches for the update of lanes `ids[k..]`: the deque header and lane of the
    /// `PF_FAR`-th, the front vehicle's id and what it reads beyond its lane of the `PF_MID`-th,
    /// the vehicles' states of the `PF_NEAR`-th.
    #[inline(always)]
    fn prefetch_move(&self, ids: &[u32], k: usize) {
        let n = ids.len();
        if k + PF_FAR < n {
            let s = ids[k + PF_FAR] as usize;
            prefetch(&self.lanes[s]);
            prefetch_seg(&self.net.segs[s]);
        }
        if k + PF_MID < n {
            let s = ids[k + PF_MID] as usize;
            if let Some(f) = self.lanes[s].front() {
                prefetch(f);
            }
            // what the lane's first vehicle reads beyond its lane: the movements' internal
            // lanes (approach lanes) or the next lane, and their rear vehicles
            let sg = &self.net.segs[s];
            if sg.kind == SegKind::Approach {
                for &c in &sg.conn {
                    if c != NONE {
                        prefetch_seg(&self.net.segs[c as usize]);
                        prefetch(&self.back[c as usize]);
                    }
                }
            } else if sg.next != NONE {
                prefetch_seg(&self.net.segs[sg.next as usize]);
                prefetch(&self.back[sg.next as usize]);
            }
        }
        if k + PF_NEAR < n {
            for &v in self.lanes[ids[k + PF_NEAR] as usize].iter().take(PF_VEH) {
                prefetch(&self.hot[v as usize]);
            }
        }
    }

    /// [`Sim::move_vehicles`] with phases A and B in parallel over chunks of active lanes. Each
    /// lane is planned from the previous state (its own vehicles, and the snapshots of other
    /// lanes' rear vehicles, signals and halting counts that no lane writes in this pass), then
    /// its vehicles' speeds and positions are written at once ([`HotCells::write_shared`]: a
    /// vehicle is on one lane, so each is written by one thread). Each lane's halting count
    /// after the update is written by its chunk too (into `halt_next`, which nothing reads until
    /// `commit_halts`); what crosses lanes (pending lanes, lane-change candidates, reroutes)
    /// comes back per chunk and is applied in lane order, so the result is the same whatever the
    /// number of threads.
    fn move_vehicles_par(&mut self) -> usize {
        const CH: usize = 256;
        let lanes = std::mem::take(&mut self.act_ids);
        let rear = SharedSlice(self.back_next.as_mut_ptr());
        let halts = SharedSlice(self.halt_next.as_mut_ptr());
        let me: &Sim = self;
        let team = me.team.as_ref().expect("a team for the parallel dynamics");
        let done = team.map_chunks(&lanes, CH, |_, ch| {
            let mut out = ChunkMoves::default();
            for (k, &s) in ch.iter().enumerate() {
                if me.pf {
                    me.prefetch_move(ch, k);
                }
                out.halting += me.move_lane_shared(s as usize, &mut out, rear, halts);
            }
            out
        });
        let mut halting = 0usize;
        for out in done {
            halting += out.halting;
            self.vehicle_updates += out.updates;
            for &s in &out.pending {
                self.pending[(s >> 6) as usize] |= 1u64 << (s & 63);
            }
            self.lc_cand.extend_from_slice(&out.lc_cand);
            self.lc_cand_band.extend_from_slice(&out.lc_band);
            for &(v, detour, early_exit) in &out.reroutes {
                self.trip[v as usize].detour = detour;
                self.reroutes += 1;
                self.early_exits += early_exit as u64;
                let x = detour as usize - 1;
                if self.detour_tables[x].is_empty() {
                    self.set_table(x, DestTable::new(self.net, x));
                }
            }
        }
        self.act_ids = lanes;
        halting
    }

    /// Phases A and B on lane `s` from a shared borrow (the day mode's parallel pass), vehicle by
    /// vehicle front to back: its speed bound planned from the previous second's state (its own
    /// and its leader's, kept from the step before: a plan never reads what its leader's update
    /// wrote), then the dawdled speed (the hash of (seed, vehicle, second)), the new position and
    /// lane-choice state written to the vehicle; what crosses lanes is noted in `out`. Returns the
    /// vehicles halting on `s` before the update if it is an approach lane.
    fn move_lane_shared(
        &self,
        s: usize,
        out: &mut ChunkMoves,
        rear: SharedSlice<[f64; 2]>,
        halts: SharedSlice<u16>,
    ) -> usize {
        debug_assert!(self.hash_dyn);
        let sg = &self.net.segs[s];
        let approach_lane = sg.kind == SegKind::Approach;
        let mut halting = 0usize;
        let mut h = 0u16;
        let (mut prev_x, mut prev_sp) = (0.0f64, 0.0f64);
        let mut last = [0.0f64; 2];
        let q = &self.lanes[s];
        out.updates += q.len() as u64;
        for (i, &vid) in q.iter().enumerate() {
            let v = vid as usize;
            let st = self.plan_vehicle(sg, s, i, v, prev_x, prev_sp);
            if approach_lane && st.sp < HALT_SPEED {
                halting += 1;
            }
            prev_x = st.x;
            prev_sp = st.sp;
            let u = crate::rng::hash_uniform(self.dyn_key, v as u64, self.t_now as u64);
            let nv = krauss(u, st.sp, st.vmax);
            let mut hv = self.hot[v];
            hv.spd = nv;
            hv.pos = st.x + nv;
            if st.approach {
                hv.lc_wait = st.lc_wait;
                hv.stuck = st.stuck;
            }
            if st.rerouted {
                hv.nturn = st.turn;
                out.reroutes.push((st.v, st.detour, st.early_exit));
            }
            // SAFETY: vehicle `v` is on lane `s` only, and this pass visits each lane once
            // (`act_ids` holds distinct lanes), so no other thread reads or writes it; this
            // thread holds no reference into it (the plan copied the state).
            unsafe { self.hot.write_shared(v, hv) };
            last = [hv.pos, hv.spd];
            h += (nv < HALT_SPEED) as u16;
            if st.lc_cand {
                out.lc_cand.push(st.v);
                // (past the lane end it may cross it in phase C: its band is looked up then)
                out.lc_band.push(if hv.pos > sg.len {
                    LC_UNKNOWN
                } else {
                    self.lc_part[s]
                });
            }
        }
        // SAFETY: as for `rear` below; nothing reads `halt_next` during the pass
        unsafe { *halts.at(s) = h };
        // SAFETY: lane `s` is visited once in this pass (`act_ids` holds distinct lanes), and
        // nothing reads `back_next` during it.
        unsafe { *rear.at(s) = last };
        if let Some(&f) = q.front() {
            if self.hot[f as usize].pos > sg.len {
                out.pending.push(s as u32);
            }
        }
        halting
    }

    /// Phase C will have work on lane `s` if its front vehicle is past the lane end.
    #[inline]
    fn note_pending(&mut self, s: usize) {
        if let Some(&f) = self.lanes[s].front() {
            if self.hot[f as usize].pos > self.net.segs[s].len {
                self.pending[s >> 6] |= 1u64 << (s & 63);
            }
        }
    }

    /// Phase A for vehicle `v`, the `i`-th of lane `s` (`sg`), whose leader on the lane was at
    /// `prev_x` with speed `prev_sp` (previous second): its speed bound before dawdling and its
    /// lane-choice and movement time-out state.
    #[inline(always)]
    fn plan_vehicle(
        &self,
        sg: &Seg,
        s: usize,
        i: usize,
        v: usize,
        prev_x: f64,
        prev_sp: f64,
    ) -> Step {
        let x = self.hot[v].pos;
        let e = Ego::new(sg, s, v, self.hot[v]);
        let (sp, d, cap) = (e.sp, e.d, e.cap);
        // the lane-choice state is read only where it is used (approach and entry lanes)
        let approach = sg.kind == SegKind::Approach;
        let mut st = Step {
            v: v as u32,
            x,
            sp,
            vmax: 0.0,
            lc_wait: if approach { self.hot[v].lc_wait } else { 0 },
            turn: if approach || sg.kind == SegKind::Entry {
                self.hot[v].nturn
            } else {
                1
            },
            detour: 0,
            approach,
            rerouted: false,
            lc_cand: false,
            stuck: if approach { self.hot[v].stuck } else { 0 },
            early_exit: false,
        };
        // beyond this distance no leader or stop point can bind this step
        let reach = cap * (TAU + 1.0) + cap * cap * (0.5 / DECEL) + 1.0;
        let (turn, right_lane) = self.plan_turn_intent(&e, i == 0, &mut st);
        let mut vsafe = f64::INFINITY;
        if !right_lane && d < reach {
            vsafe = stop_speed(d);
        }
        if i > 0 {
            let gap = prev_x - VEH_LEN - MIN_GAP - x;
            if gap < reach {
                vsafe = vsafe.min(follow_speed(gap, prev_sp));
            }
        } else if d < reach {
            vsafe = match sg.kind {
                SegKind::Approach if right_lane => {
                    self.plan_junction_bound(&e, turn, vsafe, &mut st)
                }
                SegKind::Approach | SegKind::Exit => vsafe,
                _ => self.next_lane_bound(&e, vsafe),
            };
        }
        st.vmax = cap.min(vsafe);
        st
    }

    /// Phase A, lane choice: the turn vehicle `e.v` takes at its next junction and whether its
    /// lane serves it (always true off approach lanes). Vehicles in the wrong lane of an approach
    /// or entry lane become lane-change candidates; the first vehicle of an approach lane halted
    /// at the line in the wrong lane is rerouted after the wrong-lane time-out.
    #[inline(always)]
    fn plan_turn_intent(&self, e: &Ego, first: bool, st: &mut Step) -> (u8, bool) {
        let mut turn = 1u8;
        match e.sg.kind {
            SegKind::Approach => {
                turn = st.turn;
                if e.sg.lane != lane_for_turn(turn) {
                    if first && e.sp < HALT_SPEED && e.d < 1.0 {
                        st.lc_wait = st.lc_wait.saturating_add(1);
                        if st.lc_wait >= self.wrong_lane_timeout {
                            turn = self.plan_reroute(e.s as u32, false, st).unwrap();
                        }
                    } else {
                        st.lc_wait = 0;
                    }
                }
                if e.sg.lane != lane_for_turn(turn) {
                    st.lc_cand = true;
                    return (turn, false);
                }
            }
            SegKind::Entry => {
                turn = st.turn;
                if e.sg.lane != lane_for_turn(turn) {
                    st.lc_cand = true;
                }
            }
            _ => {}
        }
        (turn, true)
    }

    /// The bound of an open movement (internal lane `int`, then target lane `tgt`) on a first
    /// vehicle's `vsafe`: the movement's speed limit and the rear vehicle of the internal lane
    /// (or, if that is empty, of the target lane). Shared by the fused loop and the day mode.
    #[inline(always)]
    fn bound_by_movement(&self, e: &Ego, int: u32, tgt: u32, mut vsafe: f64) -> f64 {
        let isg = &self.net.segs[int as usize];
        if isg.vlim * e.sf < e.cap {
            vsafe = vsafe.min(free_speed(e.d, isg.vlim * e.sf));
        }
        if self.lane_active(int) {
            let [bp, bs] = self.back[int as usize];
            let gap = e.d + bp - VEH_LEN - MIN_GAP;
            vsafe = vsafe.min(follow_speed(gap, bs));
        } else if self.lane_active(tgt) {
            let [bp, bs] = self.back[tgt as usize];
            let gap = e.d + isg.len + bp - VEH_LEN - MIN_GAP;
            vsafe = vsafe.min(follow_speed(gap, bs));
        }
        vsafe
    }

    /// Phase A, first vehicle of an approach lane in the right lane for `turn`: `vsafe` bounded by
    /// the stop line if its movement is closed, else by the movement's speed limit and the rear
    /// vehicle of the internal lane (or, if that is empty, of the target lane).
    #[inline(always)]
    fn plan_junction_bound(&self, e: &Ego, turn: u8, vsafe: f64, st: &mut Step) -> f64 {
        let Some((int, tgt)) = self.plan_movement_open(e, turn, st) else {
            return vsafe.min(stop_speed(e.d));
        };
        self.bound_by_movement(e, int, tgt, vsafe)
    }

    /// Phase A, junction entry: the (internal, target) lanes of the movement the first vehicle of
    /// an approach lane may enter, or `None` if it must stop at the line (red, yellow it can stop
    /// for, or no room after the junction). After waiting long enough halted at the line on green
    /// in front of a full target lane it takes another movement of its lane with room.
    #[inline(always)]
    fn plan_movement_open(&self, e: &Ego, turn: u8, st: &mut Step) -> Option<(u32, u32)> {
        let net = self.net;
        let mut int = e.sg.conn[turn as usize];
        let light = self.light_dyn(e.sg.sig, net.segs[int as usize].phase);
        let mut open = match light {
            Light::G => true,
            Light::Y => e.d < brake_gap(e.sp),
            Light::R => false,
        };
        let mut tgt = net.segs[int as usize].next;
        if open && !self.room_after(int, tgt) {
            open = false;
            // spill-back: after waiting long enough on green at the line, take another movement
            // of this lane with room
            if e.sp < HALT_SPEED && e.d < 1.0 {
                st.lc_wait = st.lc_wait.saturating_add(1);
                if st.lc_wait >= self.wrong_lane_timeout {
                    if let Some(t2) = self.plan_reroute(e.s as u32, true, st) {
                        int = e.sg.conn[t2 as usize];
                        tgt = net.segs[int as usize].next;
                        open = true;
                    }
                }
            }
        } else if open {
            st.lc_wait = 0;
        }
        open.then_some((int, tgt))
    }

    /// Phase A+B on lane `s`, front to back: each vehicle's new speed from the previous state of
    /// its leader (the vehicle ahead, read before it moved; for the first vehicle the stop line
    /// or the rear of the next lane), then its position. Fills `halt_next[s]`; returns the
    /// vehicles halting on `s` before the update if it is an approach lane.
    #[inline]
    fn move_lane(&mut self, s: usize) -> usize {
        let net = self.net;
        let sg = &net.segs[s];
        // the lane is taken out for its own update (nothing below reads lane `s` itself)
        let q = std::mem::take(&mut self.lanes[s]);
        self.vehicle_updates += q.len() as u64;
        let mut halting = 0usize;
        let mut h = 0u16;
        let (mut prev_x, mut prev_sp) = (0.0f64, 0.0f64);
        for (i, &vid) in q.iter().enumerate() {
            let v = vid as usize;
            let x = self.hot[v].pos;
            let e = Ego::new(sg, s, v, self.hot[v]);
            let (sp, d, cap) = (e.sp, e.d, e.cap);
            // beyond this distance no leader or stop point can bind this step
            let reach = cap * (TAU + 1.0) + cap * cap * (0.5 / DECEL) + 1.0;
            if sg.kind == SegKind::Approach && sp < HALT_SPEED {
                halting += 1;
            }
            let (turn, right_lane) = self.turn_intent(&e, i == 0);
            let mut vsafe = f64::INFINITY;
            if !right_lane && d < reach {
                vsafe = stop_speed(d);
            }
            if i > 0 {
                let gap = prev_x - VEH_LEN - MIN_GAP - x;
                if gap < reach {
                    vsafe = vsafe.min(follow_speed(gap, prev_sp));
                }
            } else if d < reach {
                vsafe = match sg.kind {
                    SegKind::Approach if right_lane => self.junction_bound(&e, turn, vsafe),
                    SegKind::Approach | SegKind::Exit => vsafe,
                    _ => self.next_lane_bound(&e, vsafe),
                };
            }
            let nv = self.krauss_speed(v, sp, cap.min(vsafe));
            prev_x = x;
            prev_sp = sp;
            self.hot[v].spd = nv;
            self.hot[v].pos = x + nv;
            h += (nv < HALT_SPEED) as u16;
        }
        self.halt_next[s] = h;
        if let Some(&b) = q.back() {
            let r = self.hot[b as usize];
            self.back_next[s] = [r.pos, r.spd];
        }
        if q.front()
            .is_some_and(|&f| self.hot[f as usize].pos > sg.len)
        {
            self.pending[s >> 6] |= 1u64 << (s & 63);
        }
        self.lanes[s] = q;
        halting
    }

    /// Phase A, lane choice: the turn vehicle `e.v` takes at its next junction and whether its
    /// lane serves it (always true off approach lanes). Vehicles in the wrong lane of an approach
    /// or entry lane become lane-change candidates; the first vehicle of an approach lane halted
    /// at the line in the wrong lane is rerouted after the wrong-lane time-out.
    #[inline]
    fn turn_intent(&mut self, e: &Ego, first: bool) -> (u8, bool) {
        let v = e.v;
        let mut turn = 1u8;
        match e.sg.kind {
            SegKind::Approach => {
                turn = self.next_turn(v as u32);
                if e.sg.lane != lane_for_turn(turn) {
                    if first && e.sp < HALT_SPEED && e.d < 1.0 {
                        self.hot[v].lc_wait = self.hot[v].lc_wait.saturating_add(1);
                        if self.hot[v].lc_wait >= self.wrong_lane_timeout {
                            turn = self.reroute(v as u32, e.s as u32, false).unwrap();
                        }
                    } else if self.hot[v].lc_wait != 0 {
                        self.hot[v].lc_wait = 0;
                    }
                }
                if e.sg.lane != lane_for_turn(turn) {
                    self.lc_cand.push(v as u32);
                    self.lc_cand_band.push(LC_UNKNOWN);
                    return (turn, false);
                }
            }
            SegKind::Entry => {
                turn = self.next_turn(v as u32);
                if e.sg.lane != lane_for_turn(turn) {
                    self.lc_cand.push(v as u32);
                    self.lc_cand_band.push(LC_UNKNOWN);
                }
            }
            _ => {}
        }
        (turn, true)
    }

    /// Phase A, first vehicle of an approach lane in the right lane for `turn`: `vsafe` bounded by
    /// the stop line if its movement is closed, else by the movement's speed limit and the rear
    /// vehicle of the internal lane (or, if that is empty, of the target lane).
    #[inline]
    fn junction_bound(&mut self, e: &Ego, turn: u8, vsafe: f64) -> f64 {
        let Some((int, tgt)) = self.movement_open(e, turn) else {
            return vsafe.min(stop_speed(e.d));
        };
        self.bound_by_movement(e, int, tgt, vsafe)
    }

    /// Phase A, junction entry: the (internal, target) lanes of the movement the first vehicle of
    /// an approach lane may enter, or `None` if it must stop at the line (red, yellow it can stop
    /// for, or no room after the junction). After waiting long enough halted at the line on green
    /// in front of a full target lane it takes another movement of its lane with room.
    #[inline]
    fn movement_open(&mut self, e: &Ego, turn: u8) -> Option<(u32, u32)> {
        let net = self.net;
        let mut int = e.sg.conn[turn as usize];
        let light = self.light_dyn(e.sg.sig, net.segs[int as usize].phase);
        let mut open = match light {
            Light::G => true,
            Light::Y => e.d < brake_gap(e.sp),
            Light::R => false,
        };
        let mut tgt = net.segs[int as usize].next;
        if open && !self.room_after(int, tgt) {
            open = false;
            // spill-back: after waiting long enough on green at the line, take another movement
            // of this lane with room
            if e.sp < HALT_SPEED && e.d < 1.0 {
                let v = e.v;
                self.hot[v].lc_wait = self.hot[v].lc_wait.saturating_add(1);
                if self.hot[v].lc_wait >= self.wrong_lane_timeout {
                    if let Some(t2) = self.reroute(v as u32, e.s as u32, true) {
                        int = e.sg.conn[t2 as usize];
                        tgt = net.segs[int as usize].next;
                        open = true;
                    }
                }
            }
        } else if open {
            self.hot[e.v].lc_wait = 0;
        }
        open.then_some((int, tgt))
    }

    /// Phase A, first vehicle of a lane other than an approach or exit lane: `vsafe` bounded by a
    /// lower speed limit and the rear vehicle of the next lane.
    #[inline]
    fn next_lane_bound(&self, e: &Ego, mut vsafe: f64) -> f64 {
        let nx = e.sg.next as usize;
        let nsg = &self.net.segs[nx];
        if nsg.vlim < e.sg.vlim {
            vsafe = vsafe.min(free_speed(e.d, nsg.vlim * e.sf));
        }
        if self.lane_active(nx as u32) {
            let [bp, bs] = self.back[nx];
            let gap = e.d + bp - VEH_LEN - MIN_GAP;
            vsafe = vsafe.min(follow_speed(gap, bs));
        }
        vsafe
    }

    /// Phase B, Krauss speed: a random dawdle below `vmax`, no lower than the braking limit from
    /// `sp` (one draw of the dynamics stream per vehicle, or the hash of (seed, vehicle, second)).
    #[inline(always)]
    fn krauss_speed(&mut self, v: usize, sp: f64, vmax: f64) -> f64 {
        let u = if self.hash_dyn {
            crate::rng::hash_uniform(self.dyn_key, v as u64, self.t_now as u64)
        } else {
            self.dyn_rng.uniform()
        };
        krauss(u, sp, vmax)
    }

    /// After phase B: the halting counts of the updated speeds become current. `halt_next` holds
    /// them for every lane updated this second, and for every other (empty, inactive) lane the
    /// same value as `halt` (made equal when the lane left the active set), so swapping the two
    /// buffers commits them all without visiting the lanes.
    fn commit_halts(&mut self) {
        std::mem::swap(&mut self.halt, &mut self.halt_next);
    }

    /// Phase C: transfers across segment ends (segments filled during the pass are visited if
    /// they come later in index order).
    fn transfer_lane_ends(&mut self, t: i64) {
        let net = self.net;
        // only lanes whose front is past the end (`pending`, a subset of the active lanes) have
        // work; lanes that get such a front during the pass are visited if they come later in
        // index order, as before
        // prefetches for the lanes pending at the start, a few lanes ahead (hints only: lanes
        // that become pending during the pass are handled all the same)
        let mut ahead = std::mem::take(&mut self.act_ids);
        ahead.clear();
        for wi in 0..if self.pf { self.pending.len() } else { 0 } {
            let mut w = self.pending[wi];
            while w != 0 {
                ahead.push((wi * 64 + w.trailing_zeros() as usize) as u32);
                w &= w - 1;
            }
        }
        let mut j = 0usize;
        for wi in 0..self.pending.len() {
            let mut wbits = self.pending[wi];
            while wbits != 0 {
                let b = wbits.trailing_zeros();
                let s = wi * 64 + b as usize;
                while j < ahead.len() && ahead[j] as usize <= s {
                    j += 1;
                }
                if self.pf {
                    self.prefetch_transfer(&ahead, j);
                }
                while let Some(&v) = self.lanes[s].front() {
                    let len = net.segs[s].len;
                    if self.hot[v as usize].pos <= len {
                        break;
                    }
                    self.lanes[s].pop_front();
                    self.note_pop(s as u32);
                    self.lane_count(s as u32, v, -1);
                    self.advance(v, s as u32, t);
                }
                wbits = if b == 63 {
                    0
                } else {
                    self.pending[wi] & (!0u64 << (b + 1))
                };
            }
            self.pending[wi] = 0;
        }
        self.act_ids = ahead;
    }

    /// Prefetches for phase C: of the pending lanes `ahead[j..]`, the deque header and lane of
    /// the `PF_FAR`-th, the front vehicle's id of the `PF_MID`-th, that vehicle's state of the
    /// `PF_NEAR`-th, and its next turn and next lane of the one after.
    #[inline(always)]
    fn prefetch_transfer(&self, ahead: &[u32], j: usize) {
        if let Some(&s) = ahead.get(j + PF_FAR) {
            prefetch(&self.lanes[s as usize]);
            prefetch_seg(&self.net.segs[s as usize]);
        }
        // the lane's record holds its first ids: the front vehicle's records come next
        if let Some(&s) = ahead.get(j + PF_MID) {
            if let Some(&v) = self.lanes[s as usize].front() {
                prefetch(&self.hot[v as usize]);
                prefetch(&self.trip[v as usize]);
            }
        }
        if let Some(&s) = ahead.get(j + PF_NEAR) {
            if let Some((_, nx)) = self.front_next(s) {
                prefetch(&self.lanes[nx as usize]);
                prefetch_seg(&self.net.segs[nx as usize]);
                prefetch(&self.back_next[nx as usize]);
            }
        }
        if let Some(&s) = ahead.get(j + 2) {
            if let Some((v, nx)) = self.front_next(s) {
                let tr = &self.trip[v as usize];
                if let Some(t) = self
                    .net
                    .turns
                    .get(tr.turns_off as usize + tr.cursor as usize + 1)
                {
                    prefetch(t);
                }
                // a vehicle crossing a junction on a detour reads its best turn at the next
                // signal (the most missed load of this phase)
                let net = self.net;
                if tr.detour != 0 && net.segs[s as usize].kind == SegKind::Approach {
                    let tg = &net.segs[net.segs[nx as usize].next as usize];
                    if tg.kind == SegKind::Approach {
                        let st = tg.sig as usize * 4 + tg.heading as usize;
                        let x = tr.detour as usize - 1;
                        if let Some(b) = self.best.get(self.best_index(x, st)) {
                            prefetch(b);
                        }
                    }
                }
            }
        }
    }

    /// The front vehicle of lane `s` and the lane it moves to when it crosses the lane end.
    #[inline(always)]
    fn front_next(&self, s: u32) -> Option<(u32, u32)> {
        let &v = self.lanes[s as usize].front()?;
        let sg = &self.net.segs[s as usize];
        let nx = if sg.kind == SegKind::Approach {
            sg.conn[self.hot[v as usize].nturn as usize]
        } else {
            sg.next
        };
        (nx != NONE).then_some((v, nx))
    }

    /// Phase D: strategic lane changes (vehicles that just entered an edge may change in the
    /// same step, as in SUMO), in candidate order per signal.
    ///
    /// A candidate's change (or swap) reads and writes only its lane and that lane's sibling, the
    /// vehicles on them and the phase counters of the signal they lead to ([`LcView`]), so the
    /// candidates of different signals commute: on the team, the grid's signals are split into
    /// bands of rows ([`LC_BANDS`]), each band's candidates are taken in their order by one
    /// thread, and what crosses bands (lanes to mark active, lanes emptied, passages) is applied
    /// after. The result is the sequential loop's whatever the number of threads.
    fn strategic_lane_changes(&mut self, t: i64) {
        let cands = std::mem::take(&mut self.lc_cand);
        let window = self.in_window(t + 1);
        let use_team = self.team.is_some()
            && self.par_lanes
            && cands.len() >= LC_PAR_MIN_NOW.load(std::sync::atomic::Ordering::Relaxed);
        let mut order = std::mem::take(&mut self.lc_order);
        let mut bounds = [0u32; LC_BANDS + 1];
        if use_team {
            // the candidates by band (a stable counting sort: each band keeps their order)
            let mut count = [0u32; LC_BANDS];
            let mut band = std::mem::take(&mut self.lc_cand_band);
            debug_assert_eq!(band.len(), cands.len());
            for (&v, b) in cands.iter().zip(band.iter_mut()) {
                let lane_band = || self.lc_part[self.trip[v as usize].seg as usize];
                if *b == LC_UNKNOWN {
                    *b = lane_band();
                }
                debug_assert_eq!(*b, lane_band());
                count[*b as usize] += 1;
            }
            for b in 0..LC_BANDS {
                bounds[b + 1] = bounds[b] + count[b];
            }
            let mut at = bounds;
            order.clear();
            order.resize(cands.len(), 0);
            for (&v, &b) in cands.iter().zip(&band) {
                order[at[b as usize] as usize] = v;
                at[b as usize] += 1;
            }
            self.lc_cand_band = band;
        }
        let view = LcView {
            lanes: SharedSlice(self.lanes.as_mut_ptr()),
            trip: SharedSlice(self.trip.as_mut_ptr()),
            halt: SharedSlice(self.halt.as_mut_ptr()),
            back_next: SharedSlice(self.back_next.as_mut_ptr()),
            phase_n: SharedSlice(self.phase_n.as_mut_ptr()),
            phase_e: SharedSlice(self.phase_e.as_mut_ptr()),
            phase_pre: SharedSlice(self.phase_pre.as_mut_ptr()),
            window,
            pf: self.pf,
            sim: &*self,
        };
        let outs: Vec<LcOut> = if use_team {
            let team = view.sim.team.as_ref().expect("a team");
            let (order, bounds) = (&order, &bounds);
            team.map_indices(LC_BANDS, |b| {
                let mut out = LcOut::default();
                let list = &order[bounds[b] as usize..bounds[b + 1] as usize];
                // SAFETY: the candidates of band `b` are taken by this thread alone, and each
                // one touches only lanes, vehicles and counters of band `b` (see `LcView`)
                unsafe { view.run(list, &mut out) };
                out
            })
        } else {
            let mut out = LcOut::default();
            // SAFETY: one thread, and `self` is not used otherwise meanwhile
            unsafe { view.run(&cands, &mut out) };
            vec![out]
        };
        for out in outs {
            for &s in &out.marks {
                self.mark(s);
            }
            self.emptied.extend_from_slice(&out.emptied);
            self.ref_passages += out.passages;
        }
        self.lc_order = order;
        self.lc_cand = cands;
    }

    /// Passages of the vehicles that entered a lane this step (counted after their lane changes,
    /// if second t + 1 is recorded); clears the list.
    fn count_entered(&mut self, t: i64) {
        if self.in_window(t + 1) {
            let ent = std::mem::take(&mut self.entered);
            for &v in ent.iter() {
                let s = self.trip[v as usize].seg;
                if s != NONE && self.leave_t[v as usize] < 0 {
                    self.count_passage(v, s);
                }
            }
            self.entered = ent;
        }
        self.entered.clear();
    }

    /// Phase E: the first waiting vehicle of each entrance is inserted, at rest, if its entry
    /// lane has room behind the last vehicle.
    fn insert_waiting(&mut self, t: i64) {
        // the non-empty queues in index order (`waiting_bits`; an empty queue has nothing to do)
        for wi in 0..self.waiting_bits.len() {
            let mut w = self.waiting_bits[wi];
            while w != 0 {
                let e = wi * 64 + w.trailing_zeros() as usize;
                w &= w - 1;
                let Some(&v) = self.waiting[e].front() else {
                    continue;
                };
                let lane = self.origin_lane[e];
                let ok = match self.lanes[lane as usize].back() {
                    Some(&l) => self.hot[l as usize].pos - VEH_LEN - VEH_LEN - MIN_GAP >= 0.0,
                    None => true,
                };
                if ok {
                    self.waiting[e].pop_front();
                    if self.waiting[e].is_empty() {
                        self.waiting_bits[wi] &= !(1u64 << (e & 63));
                    }
                    self.insert(v, lane, t);
                }
            }
        }
    }

    /// Put waiting vehicle `v` (already popped from its entrance queue) on entry lane `lane`.
    fn insert(&mut self, v: u32, lane: u32, t: i64) {
        self.n_waiting -= 1;
        self.n_in_net += 1;
        if self.trip[v as usize].level as u16 >= self.preempt {
            self.n_preempt_in_net += 1;
        }
        let vi = v as usize;
        self.hot[vi].pos = VEH_LEN;
        self.hot[vi].spd = 0.0;
        self.trip[vi].seg = lane;
        self.ins_t[vi] = t as i32;
        self.halt[lane as usize] += 1;
        self.mark(lane);
        if self.net.segs[lane as usize].kind == SegKind::Approach {
            self.on_approach += 1;
        }
        if self.in_window(t + 1) {
            self.start_t[vi] = (t + 1) as i32;
        }
        self.lanes[lane as usize].push_back(v);
        self.lane_count(lane, v, 1);
        let h = self.hot[vi];
        self.back_next[lane as usize] = [h.pos, h.spd];
    }

    /// Move vehicle `v` (already popped from `from`) past the end of `from`.
    fn advance(&mut self, v: u32, from: u32, t: i64) {
        let net = self.net;
        let vi = v as usize;
        let mut cur = from;
        if self.hot[vi].spd < HALT_SPEED {
            self.halt[from as usize] = self.halt[from as usize].saturating_sub(1);
        }
        loop {
            let sg = &net.segs[cur as usize];
            self.hot[vi].pos -= sg.len;
            let next = match sg.kind {
                SegKind::Entry => {
                    self.leave_entry_t[vi] = t as i32;
                    sg.next
                }
                SegKind::Approach => {
                    let turn = self.next_turn(v);
                    let int = sg.conn[turn as usize];
                    if int == NONE {
                        // wrong lane at the stop line (should not happen): hold at the line
                        self.hot[vi].pos = sg.len - 0.01;
                        self.hot[vi].spd = 0.0;
                        self.lanes[cur as usize].push_front(v);
                        self.set_rear(cur);
                        self.lane_count(cur, v, 1);
                        self.halt[cur as usize] += 1;
                        self.mark(cur);
                        return;
                    }
                    self.on_approach -= 1;
                    self.hot[vi].lc_wait = 0;
                    self.hot[vi].stuck = 0;
                    self.trip[vi].cursor += 1;
                    self.hot[vi].nturn = if self.trip[vi].detour == 0 {
                        self.turn_at_cursor(v)
                    } else {
                        let tg = &net.segs[net.segs[int as usize].next as usize];
                        if matches!(tg.kind, SegKind::Approach) {
                            let st = tg.sig as usize * 4 + tg.heading as usize;
                            let x = self.trip[vi].detour as usize - 1;
                            self.best_turn(x, st)
                        } else {
                            1
                        }
                    };
                    if self.in_window(t + 1) {
                        self.proj_passages += 1;
                    }
                    int
                }
                SegKind::Internal | SegKind::OutConnector => sg.next,
                SegKind::Exit => {
                    self.leave(vi, t);
                    return;
                }
            };
            let nsg = &net.segs[next as usize];
            if nsg.kind == SegKind::Approach && nsg.sig == self.trip[vi].park {
                // arrived: leaves the road at the start of the block before its destination
                self.leave(vi, t);
                return;
            }
            self.trip[vi].seg = next;
            match nsg.kind {
                SegKind::Approach => self.on_approach += 1,
                SegKind::Exit if self.in_window(t + 1) => {
                    self.seen_exit[vi] = true;
                }
                _ => {}
            }
            if nsg.exit_key != NONE {
                self.entered.push(v);
            }
            if matches!(nsg.kind, SegKind::Approach) && nsg.lane != lane_for_turn(self.next_turn(v))
            {
                self.lc_cand.push(v);
                self.lc_cand_band.push(if self.hot[vi].pos > nsg.len {
                    LC_UNKNOWN
                } else {
                    self.lc_part[next as usize]
                });
            }
            if self.hot[vi].pos > nsg.len && self.lanes[next as usize].is_empty() {
                cur = next;
                continue;
            }
            if self.hot[vi].spd < HALT_SPEED {
                self.halt[next as usize] += 1;
            }
            self.push_sorted(next, v);
            self.note_pending(next as usize);
            return;
        }
    }

    /// Vehicle `vi` (already off its lane) leaves the network in second `t`.
    fn leave(&mut self, vi: usize, t: i64) {
        self.leave_t[vi] = t as i32;
        self.n_in_net -= 1;
        self.ended += 1;
        if self.trip[vi].level as u16 >= self.preempt {
            self.n_preempt_in_net -= 1;
        }
        if self.in_window(t) {
            self.outflow += 1;
        }
    }

    /// Phase A: give up the next movement of vehicle `stp.v`, halted at the stop line of approach
    /// lane `s` (its state in `stp`, applied in phase B): take
    /// the movement of this lane (other than the current one when `blocked`, i.e. when the current
    /// one has had no room downstream) with the cheapest path to the vehicle's exit, and follow
    /// shortest paths from then on. When `blocked`, only movements with room downstream and a path
    /// to the exit qualify and `None` is returned if there is none; otherwise (wrong lane) some
    /// movement is always taken. Returns the new next turn.
    #[cold]
    #[inline(never)]
    fn plan_reroute(&self, s: u32, blocked: bool, stp: &mut Step) -> Option<u8> {
        let net = self.net;
        let sg = &net.segs[s as usize];
        let detour = if stp.rerouted {
            stp.detour
        } else {
            self.trip[stp.v as usize].detour
        };
        let x = if detour != 0 {
            detour as usize - 1
        } else {
            net.routes[self.trip[stp.v as usize].route as usize].exit as usize
        };
        // the table is computed here if no vehicle needed it before (rare; kept in phase B)
        let own;
        let table: &CostToGo = if self.detour_tables[x].is_empty() {
            own = dest_table(net, x);
            &own
        } else {
            &self.detour_tables[x].cost
        };
        let st = sg.sig as usize * 4 + sg.heading as usize;
        let cur = stp.turn;
        let mut best: Option<(u32, u8)> = None;
        for t in [RIGHT, STRAIGHT, LEFT] {
            let int = sg.conn[t as usize];
            if int == NONE {
                continue;
            }
            if blocked && (t == cur || !self.room_after(int, net.segs[int as usize].next)) {
                continue;
            }
            let c = net.cost_via(table, st, t, x);
            if blocked && c == COST_INF {
                continue;
            }
            if best.is_none_or(|b| c < b.0) {
                best = Some((c, t));
            }
        }
        let (t, x) = match best {
            Some(b) => (b.1, x),
            None if blocked => {
                stp.stuck = stp.stuck.saturating_add(1);
                match self.exit_move(sg, st, cur, stp.stuck) {
                    Some(tx) => {
                        stp.early_exit = true;
                        tx
                    }
                    None => {
                        // nothing better now: try again after another time-out
                        stp.lc_wait = 0;
                        return None;
                    }
                }
            }
            None => (STRAIGHT, x),
        };
        stp.turn = t;
        stp.detour = x as u16 + 1;
        stp.lc_wait = 0;
        stp.rerouted = true;
        Some(t)
    }

    /// Give up the next movement of `v`, halted at the stop line of approach lane `s`: take
    /// the movement of this lane (other than the current one when `blocked`, i.e. when the current
    /// one has had no room downstream) with the cheapest path to the vehicle's exit, and follow
    /// shortest paths from then on. When `blocked`, only movements with room downstream and a path
    /// to the exit qualify and `None` is returned if there is none; otherwise (wrong lane) some
    /// movement is always taken. Returns the new next turn.
    #[cold]
    #[inline(never)]
    fn reroute(&mut self, v: u32, s: u32, blocked: bool) -> Option<u8> {
        let net = self.net;
        let vi = v as usize;
        let sg = &net.segs[s as usize];
        let x = if self.trip[vi].detour != 0 {
            self.trip[vi].detour as usize - 1
        } else {
            net.routes[self.trip[vi].route as usize].exit as usize
        };
        if self.detour_tables[x].is_empty() {
            self.set_table(x, DestTable::new(net, x));
        }
        let st = sg.sig as usize * 4 + sg.heading as usize;
        let cur = self.hot[vi].nturn;
        let mut best: Option<(u32, u8)> = None;
        for t in [RIGHT, STRAIGHT, LEFT] {
            let int = sg.conn[t as usize];
            if int == NONE {
                continue;
            }
            if blocked && (t == cur || !self.room_after(int, net.segs[int as usize].next)) {
                continue;
            }
            let c = net.cost_via(&self.detour_tables[x].cost, st, t, x);
            if blocked && c == COST_INF {
                continue;
            }
            if best.is_none_or(|b| c < b.0) {
                best = Some((c, t));
            }
        }
        let (t, x) = match best {
            Some(b) => (b.1, x),
            None if blocked => {
                self.hot[vi].stuck = self.hot[vi].stuck.saturating_add(1);
                match self.exit_move(sg, st, cur, self.hot[vi].stuck) {
                    Some(tx) => {
                        self.early_exits += 1;
                        tx
                    }
                    None => {
                        // nothing better now: try again after another time-out
                        self.hot[vi].lc_wait = 0;
                        return None;
                    }
                }
            }
            None => (STRAIGHT, x),
        };
        self.hot[vi].nturn = t;
        self.trip[vi].detour = x as u16 + 1;
        self.hot[vi].lc_wait = 0;
        self.reroutes += 1;
        Some(t)
    }

    /// Gridlock breaker: for a vehicle held on green at the line of lane `sg` (state `st`, next
    /// turn `cur`) whose lane has no movement with room towards its destination, at its
    /// [`GIVE_UP_TIMEOUTS`]-th time-out in a row (`stuck`): a movement of the lane with room that
    /// leaves the grid (turn, exit), if any. In a ring of full lanes every front waits for the
    /// next; a vehicle leaving it by another exit frees a place (traffic model: it leaves the zone
    /// and finds its way outside).
    fn exit_move(&self, sg: &Seg, st: usize, cur: u8, stuck: u8) -> Option<(u8, usize)> {
        if stuck < GIVE_UP_TIMEOUTS {
            return None;
        }
        let net = self.net;
        [RIGHT, STRAIGHT, LEFT].into_iter().find_map(|t| {
            let int = sg.conn[t as usize];
            if int == NONE || t == cur || !self.room_after(int, net.segs[int as usize].next) {
                return None;
            }
            net.exit_via(st, t).map(|x| (t, x))
        })
    }
}

/// Bands of signal rows for phase D on the team ([`Sim::strategic_lane_changes`]): enough for the
/// two ends of the claims to meet near the middle whatever the congestion's shape.
const LC_BANDS: usize = 16;
/// A candidate's band not known when it was listed ([`Sim::lc_cand_band`]).
const LC_UNKNOWN: u8 = u8::MAX;
/// Fewer candidates than this in a second are changed in order on the calling thread.
const LC_PAR_MIN: usize = 256;
static LC_PAR_MIN_NOW: std::sync::atomic::AtomicUsize =
    std::sync::atomic::AtomicUsize::new(LC_PAR_MIN);

/// Let the team take phase D from `n` candidates in a second on (256 unless changed), for tests
/// that make small grids take the team's way; results do not depend on it.
#[doc(hidden)]
pub fn set_lane_change_team_min(n: usize) {
    LC_PAR_MIN_NOW.store(n, std::sync::atomic::Ordering::Relaxed);
}

/// Phase D's band of lane `s` (`rows` signal rows): the band of the signal its lanes lead to
/// (an approach lane's own signal, an entry lane's first), so that a lane and its sibling, and
/// every approach lane of one signal (they share its phase counters), are in one band.
fn lc_band(net: &Network, s: usize) -> u8 {
    let sg = &net.segs[s];
    let sig = match sg.kind {
        SegKind::Approach => sg.sig,
        SegKind::Entry => net.segs[sg.next as usize].sig,
        _ => NONE,
    };
    if sig == NONE {
        return 0;
    }
    let row = sig as usize / net.cols;
    (row * LC_BANDS / net.rows.max(1)).min(LC_BANDS - 1) as u8
}

/// What a band of phase D changes outside its own lanes, applied after the bands in their order
/// (the same as in candidate order: marks and emptied lanes are sets, passages a count).
#[derive(Default)]
struct LcOut {
    /// Lanes a vehicle changed into (to mark active).
    marks: Vec<u32>,
    /// Lanes left without a vehicle ([`Sim::emptied`]).
    emptied: Vec<u32>,
    /// Reference passages counted.
    passages: u64,
}

/// Phase D's access to the state it changes, through raw pointers taken from `&mut Sim`, so that
/// each of the team's threads can change the lanes of its own band while sharing the rest
/// (`sim`: the network, the vehicles' [`HotCells`], level weights and the like, only read here
/// except through [`HotCells::write_shared`]).
///
/// A lane change or swap of candidate `v` on lane `s` reads and writes: lanes `s` and its
/// sibling, the vehicles on them (their `hot` and `trip` records), the two lanes' halting counts
/// and rear states, and the phase counters (`phase_n`, `phase_e`, `phase_pre`) of the signal the
/// two lanes lead to. All of these belong to `s`'s band ([`lc_band`]), and the vehicles stay on
/// the two lanes, so a band's candidates never touch another band's.
struct LcView<'s, 'a> {
    sim: &'s Sim<'a>,
    lanes: SharedSlice<LaneQueue>,
    trip: SharedSlice<Trip>,
    halt: SharedSlice<u16>,
    back_next: SharedSlice<[f64; 2]>,
    phase_n: SharedSlice<u32>,
    phase_e: SharedSlice<f64>,
    phase_pre: SharedSlice<u32>,
    /// Second t + 1 is recorded (passages are counted).
    window: bool,
    pf: bool,
}

impl LcView<'_, '_> {
    /// Lane `s`.
    ///
    /// # Safety (of this and every method below)
    /// The lanes, vehicles and counters reached belong to the calling thread's band (see
    /// [`LcView`]), and no reference into them obtained otherwise is alive.
    // (a `&mut` from `&self` is this view's purpose: the pointee is reached through a raw pointer
    // taken from `&mut Sim`, and the contract above keeps it unaliased)
    #[allow(clippy::mut_from_ref)]
    #[inline(always)]
    unsafe fn lane(&self, s: u32) -> &mut LaneQueue {
        &mut *self.lanes.at(s as usize)
    }

    #[allow(clippy::mut_from_ref)]
    #[inline(always)]
    unsafe fn trip(&self, v: usize) -> &mut Trip {
        &mut *self.trip.at(v)
    }

    #[inline(always)]
    fn hot(&self, v: usize) -> Hot {
        self.sim.hot[v]
    }

    #[inline(always)]
    fn next_turn(&self, v: u32) -> u8 {
        self.sim.hot[v as usize].nturn
    }

    /// The candidates `list` in their order.
    unsafe fn run(&self, list: &[u32], out: &mut LcOut) {
        for (k, &v) in list.iter().enumerate() {
            if self.pf {
                self.prefetch(list, k);
            }
            self.change(v, out);
        }
    }

    /// Prefetches for the candidate `k + ...` of `list` (hints only, no effect on results): its
    /// state and trip record, then its lane pair, then the other lane's vehicles.
    unsafe fn prefetch(&self, list: &[u32], k: usize) {
        let net = self.sim.net;
        if let Some(&v) = list.get(k + PF_FAR) {
            prefetch(&self.sim.hot[v as usize]);
            prefetch(&*self.trip.at(v as usize));
        }
        if let Some(&v) = list.get(k + PF_MID) {
            let s = (*self.trip.at(v as usize)).seg;
            if let Some(sg) = net.segs.get(s as usize) {
                prefetch_seg(sg);
                prefetch(&*self.lanes.at(s as usize));
            }
        }
        if let Some(&v) = list.get(k + PF_NEAR) {
            let s = (*self.trip.at(v as usize)).seg;
            if let Some(sg) = net.segs.get(s as usize) {
                if sg.sibling != NONE {
                    prefetch(&*self.lanes.at(sg.sibling as usize));
                }
            }
        }
        if let Some(&v) = list.get(k + 1) {
            let s = (*self.trip.at(v as usize)).seg;
            if let Some(sg) = net.segs.get(s as usize) {
                if sg.sibling != NONE {
                    for &w in (*self.lanes.at(sg.sibling as usize)).iter().take(PF_VEH) {
                        prefetch(&self.sim.hot[w as usize]);
                    }
                }
            }
        }
    }

    /// [`Sim::count_passage`], counted in `out`.
    #[inline]
    unsafe fn count_passage(&self, v: u32, seg: u32, out: &mut LcOut) {
        let k = self.sim.net.segs[seg as usize].exit_key;
        if k == NONE {
            return;
        }
        let sig = k / 3;
        let bit = 1u8 << (k % 3);
        let tr = self.trip(v as usize);
        if tr.pass_sig != sig {
            tr.pass_sig = sig;
            tr.pass_mask = 0;
        }
        if tr.pass_mask & bit == 0 {
            tr.pass_mask |= bit;
            out.passages += 1;
        }
    }

    /// [`Sim::lane_count`].
    #[inline]
    unsafe fn lane_count(&self, s: u32, v: u32, d: i32) {
        let sg = &self.sim.net.segs[s as usize];
        if sg.kind == SegKind::Approach {
            let k = sg.sig as usize * 4 + sg.phase as usize;
            let n = &mut *self.phase_n.at(k);
            *n = n.wrapping_add_signed(d);
            let l = self.trip(v as usize).level;
            if l > 0 {
                *self.phase_e.at(k) += d as f64 * self.sim.lw[l as usize];
                if l as u16 >= self.sim.preempt {
                    let p = &mut *self.phase_pre.at(k);
                    *p = p.wrapping_add_signed(d);
                }
            }
        }
    }

    /// [`Sim::set_rear`], an emptied lane noted in `out`.
    #[inline]
    unsafe fn set_rear(&self, s: u32, out: &mut LcOut) {
        match self.lane(s).back().copied() {
            Some(b) => {
                let h = self.hot(b as usize);
                *self.back_next.at(s as usize) = [h.pos, h.spd];
            }
            None => out.emptied.push(s),
        }
    }

    /// Candidate `v` changes to the sibling lane if the gaps to its new leader and follower are
    /// safe, or swaps with a nearly stopped neighbour there that wants `v`'s lane (SUMO's lane
    /// changer swaps two vehicles blocking each other); otherwise it stays.
    unsafe fn change(&self, v: u32, out: &mut LcOut) {
        let net = self.sim.net;
        let vi = v as usize;
        let s = self.trip(vi).seg;
        let sg = &net.segs[s as usize];
        if !matches!(sg.kind, SegKind::Entry | SegKind::Approach) || sg.sibling == NONE {
            return;
        }
        let need = lane_for_turn(self.next_turn(v));
        if sg.lane == need {
            return;
        }
        let tgt = sg.sibling;
        let me = self.hot(vi);
        let (x, sp) = (me.pos, me.spd);
        let q = self.lane(tgt);
        let mut i = 0;
        while i < q.len() && self.hot(q[i] as usize).pos >= x {
            i += 1;
        }
        let mut blocker: Option<usize> = None;
        if i > 0 {
            let l = self.hot(q[i - 1] as usize);
            let gap = l.pos - VEH_LEN - MIN_GAP - x;
            if gap < 0.0 || follow_speed(gap, l.spd) < sp - DECEL {
                blocker = Some(i - 1);
            }
        }
        if blocker.is_none() && i < q.len() {
            let f = self.hot(q[i] as usize);
            let gap = x - VEH_LEN - MIN_GAP - f.pos;
            if gap < 0.0 || follow_speed(gap, sp) < f.spd - DECEL {
                blocker = Some(i);
            }
        }
        if let Some(bi) = blocker {
            let w = q[bi];
            let wi = w as usize;
            let b = self.hot(wi);
            if sp < 1.0
                && b.spd < 1.0
                && (b.pos - x).abs() < VEH_LEN + MIN_GAP
                && lane_for_turn(self.next_turn(w)) == sg.lane
            {
                let cq = self.lane(s);
                if let Some(j) = cq.iter().position(|&u| u == v) {
                    cq[j] = w;
                    self.lane(tgt)[bi] = v;
                    let (mut ha, mut hb) = (me, b);
                    ha.pos = b.pos;
                    ha.spd = b.spd;
                    hb.pos = me.pos;
                    hb.spd = me.spd;
                    self.sim.hot.write_shared(vi, ha);
                    self.sim.hot.write_shared(wi, hb);
                    self.trip(vi).seg = tgt;
                    self.trip(wi).seg = s;
                    self.lane_count(s, v, -1);
                    self.lane_count(tgt, v, 1);
                    self.lane_count(tgt, w, -1);
                    self.lane_count(s, w, 1);
                    // (`back_next` needs no update: the two swapped places and states, so each
                    // lane's rear state is the same values)
                    if self.window {
                        self.count_passage(v, tgt, out);
                        self.count_passage(w, s, out);
                    }
                }
            }
            return;
        }
        // perform the change
        let cq = self.lane(s);
        if let Some(j) = cq.iter().position(|&w| w == v) {
            cq.remove(j);
        } else {
            return;
        }
        self.lane(tgt).insert(i, v);
        self.set_rear(s, out);
        self.set_rear(tgt, out);
        self.lane_count(s, v, -1);
        self.lane_count(tgt, v, 1);
        out.marks.push(tgt);
        if sp < HALT_SPEED {
            let h = &mut *self.halt.at(s as usize);
            *h = h.saturating_sub(1);
            *self.halt.at(tgt as usize) += 1;
        }
        self.trip(vi).seg = tgt;
        if self.window {
            self.count_passage(v, tgt, out);
        }
    }
}

/// Krauss speed for the dawdling uniform `u`: below `vmax`, no lower than the braking limit from
/// `sp`.
#[inline(always)]
fn krauss(u: f64, sp: f64, vmax: f64) -> f64 {
    let vmin = (sp - DECEL).max(0.0).min(vmax);
    let vd = if vmax < ACCEL {
        vmax - SIGMA * vmax * u
    } else {
        vmax - SIGMA * ACCEL * u
    };
    vmin.max(vd.max(0.0))
}

/// A signal's recording state: its displayed state in the last recorded second, and per phase the
/// kind and start of the current run of one light and since when the phase has been occupied
/// without green (-1: not).
#[derive(Clone)]
struct SigRec {
    prev_s: u8,
    run_kind: [Light; 4],
    run_start: [i64; 4],
    occ_since: [i64; 4],
}

/// Sums and maxima of the signals' statistics, over some signals in one second or over the run so
/// far (the sums are of integers: link weights times whole seconds).
#[derive(Default)]
struct SigTally {
    state_changes: u64,
    green_sum: f64,
    green_n: f64,
    red_sum: f64,
    red_n: f64,
    red_max: f64,
    red_occ_max: f64,
}

impl SigTally {
    fn add(self, o: SigTally) -> SigTally {
        SigTally {
            state_changes: self.state_changes + o.state_changes,
            green_sum: self.green_sum + o.green_sum,
            green_n: self.green_n + o.green_n,
            red_sum: self.red_sum + o.red_sum,
            red_n: self.red_n + o.red_n,
            red_max: self.red_max.max(o.red_max),
            red_occ_max: self.red_occ_max.max(o.red_occ_max),
        }
    }
}

/// A pointer into a vector whose elements the team's threads write disjointly (each the
/// elements of its own chunk).
#[derive(Clone, Copy)]
struct SharedSlice<T>(*mut T);
// SAFETY: used only where every element is written by one thread and read by none meanwhile.
unsafe impl<T> Send for SharedSlice<T> {}
unsafe impl<T> Sync for SharedSlice<T> {}

impl<T> SharedSlice<T> {
    /// The element `i` (a method, so closures capture the whole `SharedSlice`).
    #[inline(always)]
    fn at(&self, i: usize) -> *mut T {
        self.0.wrapping_add(i)
    }
}

/// What one chunk of [`Sim::move_vehicles_par`] hands back, in lane order.
#[derive(Default)]
struct ChunkMoves {
    halting: usize,
    updates: u64,
    /// Lanes whose front vehicle ended past the lane end.
    pending: Vec<u32>,
    lc_cand: Vec<u32>,
    /// Their bands (see [`Sim::lc_cand_band`]).
    lc_band: Vec<u8>,
    /// (vehicle, detour, early exit) of the vehicles rerouted.
    reroutes: Vec<(u32, u16, bool)>,
}

/// The vehicles' [`Hot`] states, indexed by vehicle. Reads and writes through `&mut` are plain;
/// [`HotCells::write_shared`] lets the parallel pass of the dynamics write the vehicles of the
/// lanes it owns through a shared borrow.
struct HotCells(Vec<std::cell::UnsafeCell<Hot>>);

// SAFETY: shared access only reads, except `write_shared`, whose callers write disjoint vehicles
// no other thread reads meanwhile (see its contract).
unsafe impl Sync for HotCells {}

impl HotCells {
    fn with_capacity(n: usize) -> Self {
        HotCells(Vec::with_capacity(n))
    }

    fn push(&mut self, h: Hot) {
        self.0.push(std::cell::UnsafeCell::new(h));
    }

    /// Write vehicle `v`'s state through a shared borrow.
    ///
    /// # Safety
    /// While any thread may call this, no other thread may read or write vehicle `v`, and the
    /// calling thread may hold no reference into it.
    #[inline(always)]
    unsafe fn write_shared(&self, v: usize, h: Hot) {
        *self.0[v].get() = h;
    }
}

impl std::ops::Index<usize> for HotCells {
    type Output = Hot;
    #[inline(always)]
    fn index(&self, v: usize) -> &Hot {
        // SAFETY: writes through a shared borrow follow `write_shared`'s contract, so none
        // happens to `v` while this reference may be used.
        unsafe { &*self.0[v].get() }
    }
}

impl std::ops::IndexMut<usize> for HotCells {
    #[inline(always)]
    fn index_mut(&mut self, v: usize) -> &mut Hot {
        self.0[v].get_mut()
    }
}

/// Junction-blocking avoidance (as SUMO's checkRewindLinkLanes) for a target lane of length `len`:
/// the largest number h of halting vehicles (on the target and the internal lane before it) with
/// `len - h * (VEH_LEN + MIN_GAP) >= VEH_LEN + MIN_GAP`, i.e. room for one more vehicle; moving
/// vehicles are assumed to keep moving. (The test in floating point, once per lane.)
fn room_halts(len: f64) -> i32 {
    let brutto = VEH_LEN + MIN_GAP;
    let fits = |h: i32| len - h as f64 * brutto >= brutto;
    let mut h = -1;
    while fits(h + 1) {
        h += 1;
    }
    h
}

/// Queue override: the largest number h of halting vehicles on a lane of length `len` with
/// `len - h * (VEH_LEN + MIN_GAP) >= (VEH_LEN + MIN_GAP) * SPILL_SLOTS` (-1 if none), so a lane
/// has spilled back iff its halting count exceeds it (the test in floating point, once per lane).
fn spill_halts(len: f64) -> i32 {
    let brutto = VEH_LEN + MIN_GAP;
    let free = |h: i32| len - h as f64 * brutto >= brutto * SPILL_SLOTS;
    let mut h = -1;
    while free(h + 1) {
        h += 1;
    }
    h
}

/// Movements (internal lane, target lane) of the bidder lanes of every phase (`sig * 4 + p`).
fn phase_moves(net: &Network) -> Vec<[(u32, u32); 4]> {
    net.bidders
        .iter()
        .map(|b| {
            let mut m = [(NONE, NONE); 4];
            let mut k = 0;
            for &lane in b.iter().filter(|&&l| l != NONE) {
                for &int in net.segs[lane as usize].conn.iter().filter(|&&i| i != NONE) {
                    m[k] = (int, net.segs[int as usize].next);
                    k += 1;
                }
            }
            m
        })
        .collect()
}

/// Run one simulation on a prebuilt network (which must match `cfg.rows` x `cfg.cols`).
pub fn run(cfg: &SimConfig, net: &Network) -> RunResult {
    let spawns = draw_demand(cfg, net);
    let labels = entitlement_labels(cfg, &spawns);
    let mut sim = new_sim(cfg, net, &spawns, labels);
    let queue: Vec<u32> = spawns.iter().map(|s| s.entrance as u32).collect();
    sim.run_loop(&spawns, &queue, 0, &mut Vec::new());
    finish(cfg, net, &spawns, sim)
}

/// Trips with explicit origins and destinations (the day mode, see `crate::day`).
#[derive(Clone, Debug, Default)]
pub struct TripPlan {
    /// Spawns in time order (`entrance` and `route` are not used: see `origin` and `dest`).
    pub spawns: Vec<Spawn>,
    /// Insertion queue of each spawn, an index into `origin_lanes`.
    pub origin: Vec<u32>,
    /// Destination of each spawn: exit x (x < number of entrances) or number of entrances +
    /// signal (the trip ends on arriving at that signal).
    pub dest: Vec<u32>,
    /// Insertion lane of each queue: an entry lane or lane 0 of an approach edge.
    pub origin_lanes: Vec<u32>,
    /// Sample the vehicles on the road every this many seconds (0 = never).
    pub sample_every_s: i64,
}

/// One sample of a [`TripPlan`] run: second, vehicles on the road, vehicles waiting to enter.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct RoadSample {
    pub t_s: i64,
    pub vehicles: u32,
    pub waiting: u32,
}

/// Outcome of a [`TripPlan`] run.
#[derive(Clone, Debug)]
pub struct PlanOutcome {
    /// The usual metrics (route-based figures such as delay per km are not meaningful here).
    pub result: RunResult,
    /// Per vehicle: second of insertion and of leaving the road (-1 = not yet).
    pub insert_s: Vec<i32>,
    pub leave_s: Vec<i32>,
    pub on_road: Vec<RoadSample>,
    /// Vehicles taken off the road at the front of a locked lane ([`run_online`]), in order.
    pub jam_removed: Vec<u32>,
}

/// Cost-to-go table towards destination `x` (an exit, or number of entrances + signal).
pub fn dest_table(net: &Network, x: usize) -> CostToGo {
    let n_ent = net.entrances.len();
    if x < n_ent {
        net.cost_to_exit(x)
    } else {
        net.cost_to_node(x - n_ent)
    }
}

/// The routing towards one destination: its cost-to-go table and, per state (`sig * 4 +
/// heading`), the turn [`Network::best_turn`] chooses from it. A vehicle crossing a junction reads
/// one byte of `best` instead of the costs of three neighbouring states (three cache lines of a
/// table of 46 KB on Manhattan's grid, one table per destination); a [`Sim`] keeps the bytes of
/// all destinations in one array ([`Sim::set_table`]).
#[derive(Clone, Default)]
struct DestTable {
    cost: CostToGo,
    /// The best turn per state, computed with the table (in parallel in [`Sim::add_tables`])
    /// and moved into [`Sim::best`] by [`Sim::set_table`] (empty after).
    best: Vec<u8>,
}

impl DestTable {
    fn new(net: &Network, x: usize) -> Self {
        let cost = dest_table(net, x);
        let best = (0..cost.len())
            .map(|st| net.best_turn(&cost, st, x))
            .collect();
        DestTable { cost, best }
    }

    fn is_empty(&self) -> bool {
        self.cost.is_empty()
    }
}

/// State (signal * 4 + heading) of a vehicle on lane `lane` about to choose its next movement.
fn lane_state(net: &Network, lane: u32) -> usize {
    let mut sg = &net.segs[lane as usize];
    if sg.kind == SegKind::Entry {
        sg = &net.segs[sg.next as usize];
    }
    sg.sig as usize * 4 + sg.heading as usize
}

/// Run a [`TripPlan`]: vehicles follow shortest paths to their destinations (the cost-to-go
/// tables of the rerouting), dawdling uniforms come from a hash of (seed, vehicle, second).
pub fn run_plan(cfg: &SimConfig, net: &Network, plan: &TripPlan) -> PlanOutcome {
    let spawns = &plan.spawns;
    let labels = entitlement_labels(cfg, spawns);
    let mut sim = plan_sim(cfg, net, spawns, labels, &plan.origin_lanes);
    sim.add_tables(&plan.dest);
    for v in 0..spawns.len() {
        sim.aim(
            v,
            plan.dest[v] as usize,
            plan.origin_lanes[plan.origin[v] as usize],
        );
    }
    let mut on_road = Vec::new();
    sim.run_loop(spawns, &plan.origin, plan.sample_every_s, &mut on_road);
    plan_outcome(cfg, net, spawns, sim, on_road)
}

/// What a demand sees of the road at the start of a window of [`run_online`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RoadState {
    /// First second of the window.
    pub t_s: i64,
    /// Vehicles on the road and waiting at their origin to enter it.
    pub on_road: usize,
    pub waiting: usize,
    /// Trips ended so far (left the road).
    pub ended: u64,
}

/// The trips of one window of [`run_online`], in time order within the window, with the same
/// meaning as the fields of a [`TripPlan`].
#[derive(Clone, Debug, Default)]
pub struct TripChunk {
    pub spawns: Vec<Spawn>,
    pub origin: Vec<u32>,
    pub dest: Vec<u32>,
    /// How many vehicles the whole run is expected to have (0: no idea): room for them is
    /// reserved at once, so the per-vehicle arrays are not copied as they grow (address space
    /// only: the pages are touched when vehicles are added). A hint, with no effect on results.
    pub reserve: usize,
}

/// A [`TripPlan`] run whose trips are drawn while it runs: every `window_s` seconds `demand`
/// sees the [`RoadState`] and returns the trips departing in the next window (seconds in
/// `[t_s, t_s + window_s)`). The state at a window's start does not depend on the number of
/// threads, so neither does the run when `demand` is deterministic. Entitlements are drawn per
/// vehicle from its uniform (Bernoulli or level shares).
///
/// **Jams.** A grid can lock: a ring of full lanes whose front vehicles each wait for room on
/// the next. With `jam_checks > 0`, at every window's start a vehicle found halted at the front
/// of the same lane at `jam_checks` window starts in a row leaves the road there (as SUMO's
/// time-to-teleport removes a vehicle stuck for 300 s), freeing the ring; these are counted in
/// [`PlanOutcome::jam_removed`].
///
/// Returns the plan of every trip drawn (`origin_lanes` and `sample_every_s` as given) and the
/// outcome.
pub fn run_online(
    cfg: &SimConfig,
    net: &Network,
    origin_lanes: Vec<u32>,
    sample_every_s: i64,
    (window_s, jam_checks): (i64, u32),
    mut demand: impl FnMut(&RoadState) -> TripChunk,
) -> (TripPlan, PlanOutcome) {
    let mut plan = TripPlan {
        origin_lanes,
        sample_every_s,
        ..Default::default()
    };
    let mut sim = plan_sim(cfg, net, &[], Vec::new(), &plan.origin_lanes);
    let window = window_s.max(1);
    let mut on_road = Vec::new();
    let mut next_spawn = 0usize;
    // per lane: the halted front vehicle seen at the last checks and in how many in a row
    let mut front_seen: Vec<(u32, u32)> = vec![(NONE, 0); net.segs.len()];
    let mut jam_removed: Vec<u32> = Vec::new();
    for t in 0..=sim.horizon {
        if t % window == 0 {
            if jam_checks > 0 {
                sim.clear_jams(t, &mut front_seen, jam_checks, &mut jam_removed);
            }
            let chunk = demand(&RoadState {
                t_s: t,
                on_road: sim.n_in_net,
                waiting: sim.n_waiting,
                ended: sim.ended,
            });
            let v0 = plan.spawns.len();
            debug_assert!(chunk.spawns.iter().all(|s| {
                let st = s.t as i64;
                st >= t && st < t + window
            }));
            if chunk.reserve > plan.spawns.len() {
                let more = chunk.reserve - plan.spawns.len();
                sim.reserve_vehicles(more);
                plan.spawns.reserve(more);
                plan.origin.reserve(more);
                plan.dest.reserve(more);
            }
            let labels = entitlement_labels(cfg, &chunk.spawns);
            sim.push_vehicles(&chunk.spawns, &labels);
            sim.add_tables(&chunk.dest);
            for (k, &x) in chunk.dest.iter().enumerate() {
                let o = plan.origin_lanes[chunk.origin[k] as usize];
                sim.aim(v0 + k, x as usize, o);
            }
            plan.spawns.extend_from_slice(&chunk.spawns);
            plan.origin.extend_from_slice(&chunk.origin);
            plan.dest.extend_from_slice(&chunk.dest);
        }
        sim.second(
            t,
            &plan.spawns,
            &plan.origin,
            &mut next_spawn,
            sample_every_s,
            &mut on_road,
        );
    }
    let mut out = plan_outcome(cfg, net, &plan.spawns, sim, on_road);
    out.jam_removed = jam_removed;
    (plan, out)
}

/// A simulation state for trips to destinations (a [`TripPlan`]'s way of running).
fn plan_sim<'a>(
    cfg: &'a SimConfig,
    net: &'a Network,
    spawns: &[Spawn],
    labels: Vec<u8>,
    origin_lanes: &[u32],
) -> Sim<'a> {
    let mut sim = new_sim(cfg, net, spawns, labels);
    let n_dest = net.entrances.len() + net.n_signals();
    sim.detour_tables = vec![DestTable::default(); n_dest];
    sim.origin_lane = origin_lanes.to_vec();
    sim.waiting = vec![VecDeque::new(); origin_lanes.len()];
    sim.waiting_bits = vec![0; origin_lanes.len().div_ceil(64)];
    sim.hash_dyn = true;
    // the same code path whatever the number of threads (a team of one runs it in order)
    sim.par_signals = true;
    sim.par_lanes = true;
    sim.team = Some(Team::new(rayon::current_num_threads()));
    sim
}

fn plan_outcome(
    cfg: &SimConfig,
    net: &Network,
    spawns: &[Spawn],
    sim: Sim,
    on_road: Vec<RoadSample>,
) -> PlanOutcome {
    let insert_s = sim.ins_t.clone();
    let leave_s = sim.leave_t.clone();
    let result = finish(cfg, net, spawns, sim);
    PlanOutcome {
        result,
        insert_s,
        leave_s,
        on_road,
        jam_removed: Vec::new(),
    }
}

/// A simulation state before its first second.
fn new_sim<'a>(cfg: &'a SimConfig, net: &'a Network, spawns: &[Spawn], labels: Vec<u8>) -> Sim<'a> {
    let nv = spawns.len();
    let n_sig = net.n_signals();
    let timing = cfg.timing();
    let warmup = cfg.warmup_s.round() as i64;
    let horizon = (cfg.warmup_s + cfg.duration_s).round() as i64;
    let init_ctl = Ctl {
        p: 0,
        s: 0,
        mode: M_READY,
        k: 0,
        g: 0,
        in_yellow: false,
        yellow_end: 0,
        next_p: 0,
        green_since: 0,
        red_since: [0; 4],
        wait_since: [-1; 4],
        min_wait: i64::MAX,
        next_auc: timing.t_min_s.round().max(1.0) as i64,
    };
    let mut sim = Sim {
        cfg,
        net,
        // every lane's list allocated up front, in lane order, for the vehicles a jam holds: the
        // lists of neighbouring lanes lie side by side (and rarely grow) instead of wherever the
        // first vehicle's arrival found room
        lanes: net
            .segs
            .iter()
            .map(|sg| LaneQueue::with_capacity((sg.len / (VEH_LEN + MIN_GAP)) as usize + 2))
            .collect(),
        // per vehicle: filled by `push_vehicles` below
        hot: HotCells::with_capacity(nv),
        trip: Vec::with_capacity(nv),
        ent: Vec::with_capacity(nv),
        lw: Box::new(std::array::from_fn(|l| cfg.level_weight(l as u8))),
        preempt: cfg.preempt_level.map(|l| l as u16).unwrap_or(256),
        n_preempt_in_net: 0,
        ins_t: Vec::with_capacity(nv),
        leave_entry_t: Vec::with_capacity(nv),
        leave_t: Vec::with_capacity(nv),
        start_t: Vec::with_capacity(nv),
        seen_exit: Vec::with_capacity(nv),
        waiting: vec![VecDeque::new(); net.entrances.len()],
        waiting_bits: vec![0; net.entrances.len().div_ceil(64)],
        n_waiting: 0,
        n_in_net: 0,
        ended: 0,
        on_approach: 0,
        ctl: vec![init_ctl; n_sig],
        ctl_rng: Rng::new(cfg.seed, STREAM_CONTROL),
        dyn_rng: Rng::new(cfg.seed, STREAM_DYNAMICS),
        t_min: timing.t_min_s.round().max(1.0) as i64,
        t_auc: timing.t_auc_s.round().max(1.0) as i64,
        t_f1: timing.t_f1_s.round().max(1.0) as i64,
        t_f2: timing.t_f2_s.round().max(1.0) as i64,
        max_red: cfg.max_red_s.round() as i64,
        occ_bits: vec![0; n_sig],
        occ_bits_t: -1,
        sig_recorded_t: -1,
        phase_n: vec![0; n_sig * 4],
        phase_e: vec![0.0; n_sig * 4],
        phase_pre: vec![0; n_sig * 4],
        sense_counters: false,
        all_in_range: false,
        pending: vec![0; net.segs.len().div_ceil(64)],
        phase_moves: phase_moves(net),
        room_halts: net.segs.iter().map(|sg| room_halts(sg.len)).collect(),
        spill_halts: net.segs.iter().map(|sg| spill_halts(sg.len)).collect(),
        warmup,
        horizon,
        ref_passages: 0,
        proj_passages: 0,
        outflow: 0,
        queue_ref_sum: 0.0,
        queue_halt_sum: 0.0,
        veh_sec: 0.0,
        net_veh_sum: 0.0,
        sig_rec: vec![
            SigRec {
                prev_s: 0,
                run_kind: [Light::R; 4],
                run_start: [0; 4],
                occ_since: [-1; 4],
            };
            n_sig
        ],
        sig_tally: SigTally::default(),
        vehicle_updates: 0,
        detour_tables: vec![DestTable::default(); net.entrances.len()],
        best: Vec::new(),
        wrong_lane_timeout: cfg
            .wrong_lane_timeout_s
            .map(|w| w.round().clamp(1.0, u32::MAX as f64) as u32)
            .unwrap_or(u32::MAX),
        reroutes: 0,
        early_exits: 0,
        origin_lane: net.entrances.iter().map(|e| e.entry_lane).collect(),
        hash_dyn: false,
        par_signals: false,
        par_lanes: false,
        team: None,
        act_ids: Vec::new(),
        pf: net.segs.len() >= PF_MIN_SEGS,
        dyn_key: Rng::new(cfg.seed, STREAM_DYNAMICS).next_u64(),
        t_now: 0,
        lc_cand: Vec::with_capacity(1024),
        lc_cand_band: Vec::with_capacity(1024),
        lc_part: (0..net.segs.len()).map(|s| lc_band(net, s)).collect(),
        lc_order: Vec::new(),
        entered: Vec::with_capacity(1024),
        active: vec![0; net.segs.len().div_ceil(64)],

        halt: vec![0; net.segs.len()],
        halt_next: vec![0; net.segs.len()],
        back: vec![[0.0; 2]; net.segs.len()],
        back_next: vec![[0.0; 2]; net.segs.len()],
        emptied: Vec::new(),
        sig_s: vec![0; net.n_signals()],
        sig_s_t: -1,
    };
    sim.push_vehicles(spawns, &labels);
    // sensing from the per-phase counters: every approach lane within sensor range (positions
    // are >= 0), and integer level weights (exact sums in any order)
    sim.all_in_range = net
        .segs
        .iter()
        .filter(|sg| sg.kind == SegKind::Approach)
        .all(|sg| sg.len <= cfg.sensor_range_m);
    sim.sense_counters = sim.all_in_range
        && sim
            .lw
            .iter()
            .all(|&w| w.is_finite() && w.fract() == 0.0 && w.abs() < 1e12);
    sim
}

impl Sim<'_> {
    /// Every second from 0 to the horizon: hand over the spawns (to waiting queue `queue[k]`),
    /// controllers, record, dynamics; a sample of the vehicles on the road every `every` s.
    fn run_loop(&mut self, spawns: &[Spawn], queue: &[u32], every: i64, out: &mut Vec<RoadSample>) {
        let mut next_spawn = 0usize;
        for t in 0..=self.horizon {
            self.second(t, spawns, queue, &mut next_spawn, every, out);
        }
    }

    /// Second `t` of [`Sim::run_loop`].
    fn second(
        &mut self,
        t: i64,
        spawns: &[Spawn],
        queue: &[u32],
        next_spawn: &mut usize,
        every: i64,
        out: &mut Vec<RoadSample>,
    ) {
        self.t_now = t;
        // (1) hand over the vehicles drawn for t
        while *next_spawn < spawns.len() && spawns[*next_spawn].t as i64 == t {
            let e = queue[*next_spawn] as usize;
            self.waiting[e].push_back(*next_spawn as u32);
            self.waiting_bits[e >> 6] |= 1u64 << (e & 63);
            self.n_waiting += 1;
            *next_spawn += 1;
        }
        // (3) controllers
        self.control(t);
        // (4) record
        let rec = self.in_window(t);
        if rec {
            self.record(t);
        }
        // (5) dynamics
        self.dynamics(t, rec);
        if every > 0 && t % every == 0 {
            out.push(RoadSample {
                t_s: t,
                vehicles: self.n_in_net as u32,
                waiting: self.n_waiting as u32,
            });
        }
    }

    /// Append vehicles (the run's spawns, or a [`TripChunk`]'s before they are handed over) with
    /// their entitlement levels.
    /// Room for `n` more vehicles in the per-vehicle arrays ([`TripChunk::reserve`]).
    fn reserve_vehicles(&mut self, n: usize) {
        self.hot.0.reserve(n);
        self.trip.reserve(n);
        self.ent.reserve(n);
        self.ins_t.reserve(n);
        self.leave_entry_t.reserve(n);
        self.leave_t.reserve(n);
        self.start_t.reserve(n);
        self.seen_exit.reserve(n);
    }

    fn push_vehicles(&mut self, spawns: &[Spawn], labels: &[u8]) {
        let net = self.net;
        for (s, &l) in spawns.iter().zip(labels) {
            self.hot.push(Hot {
                pos: 0.0,
                spd: 0.0,
                sf: s.speed_factor,
                lc_wait: 0,
                nturn: net.route_turns(s.route)[0],
                stuck: 0,
            });
            let r = &net.routes[s.route as usize];
            self.trip.push(Trip {
                seg: NONE,
                route: s.route,
                turns_off: r.off,
                park: NONE,
                pass_sig: NONE,
                turns_n: r.n,
                cursor: 0,
                detour: 0,
                level: l,
                pass_mask: 0,
            });
            self.ent.push(l > 0);
            self.ins_t.push(-1);
            self.leave_entry_t.push(-1);
            self.leave_t.push(-1);
            self.start_t.push(-1);
            self.seen_exit.push(false);
        }
    }

    /// The jam time-out of [`run_online`] at second `t`: every non-empty lane whose front
    /// vehicle is halted is compared with the last check; a vehicle seen there `checks` times
    /// in a row leaves the road and is appended to `removed`. Lanes are visited in index order.
    ///
    /// The checks only read the lanes (a removal changes only its own lane), so the team makes
    /// them by chunks of lanes and the removals follow in lane order.
    fn clear_jams(&mut self, t: i64, seen: &mut [(u32, u32)], checks: u32, removed: &mut Vec<u32>) {
        const CH: usize = 4096;
        let me: &Sim = self;
        let check = |k: usize, seen: &mut [(u32, u32)]| {
            let mut due = Vec::new();
            for (j, seen) in seen.iter_mut().enumerate() {
                let s = k * CH + j;
                let front = match me.lanes[s].front() {
                    Some(&v) if me.hot[v as usize].spd < HALT_SPEED => v,
                    _ => {
                        *seen = (NONE, 0);
                        continue;
                    }
                };
                let n = if seen.0 == front { seen.1 + 1 } else { 1 };
                if n < checks {
                    *seen = (front, n);
                    continue;
                }
                *seen = (NONE, 0);
                due.push(s as u32);
            }
            due
        };
        let due: Vec<Vec<u32>> = match me.team.as_ref() {
            Some(team) => team.map_chunks_mut(seen, CH, check),
            None => seen
                .chunks_mut(CH)
                .enumerate()
                .map(|(k, c)| check(k, c))
                .collect(),
        };
        for s in due.into_iter().flatten() {
            let s = s as usize;
            let front = *self.lanes[s]
                .front()
                .expect("a jammed lane has a front vehicle");
            self.lanes[s].pop_front();
            self.note_pop(s as u32);
            self.lane_count(s as u32, front, -1);
            self.halt[s] = self.halt[s].saturating_sub(1);
            if self.net.segs[s].kind == SegKind::Approach {
                self.on_approach -= 1;
            }
            self.leave(front as usize, t);
            removed.push(front);
        }
    }

    /// Cost-to-go tables of the destinations in `dest` not yet computed (in parallel).
    fn add_tables(&mut self, dest: &[u32]) {
        use rayon::prelude::*;
        let mut new: Vec<usize> = dest
            .iter()
            .map(|&d| d as usize)
            .filter(|&x| self.detour_tables[x].is_empty())
            .collect();
        new.sort_unstable();
        new.dedup();
        let net = self.net;
        let tables: Vec<DestTable> = new.par_iter().map(|&x| DestTable::new(net, x)).collect();
        for (x, tb) in new.into_iter().zip(tables) {
            self.set_table(x, tb);
        }
    }

    /// Vehicle `v` drives to destination `x` from origin lane `origin` (its table computed).
    fn aim(&mut self, v: usize, x: usize, origin: u32) {
        let n_ent = self.net.entrances.len();
        let st = lane_state(self.net, origin);
        self.trip[v].detour = x as u16 + 1;
        self.hot[v].nturn = self.best_turn(x, st);
        if x >= n_ent {
            self.trip[v].park = (x - n_ent) as u32;
        }
    }
}

/// Per-vehicle outcomes gathered by [`finish`]: delay samples [s/km] per group, the reference
/// total travel time, spawns inside the window and the trip records.
#[derive(Default)]
struct Tally {
    all: Vec<f64>,
    ent: Vec<f64>,
    non: Vec<f64>,
    lev: [Vec<f64>; 4],
    /// Any level above 1 (with levels 0 / 1 only, the per-level delays are the non-entitled /
    /// entitled ones).
    multi_level: bool,
    ttt_ref: f64,
    spawned_in_window: usize,
    trips: Vec<TripRecord>,
}

/// Metrics assembly after the last second: per-vehicle delays, then the figures.
fn finish(cfg: &SimConfig, net: &Network, spawns: &[Spawn], sim: Sim) -> RunResult {
    let mut tally = tally_vehicles(cfg, net, spawns, &sim);
    let metrics = assemble_metrics(cfg, net, &sim, spawns.len(), &mut tally);
    RunResult {
        seed: cfg.seed,
        metrics,
        trips: tally.trips,
    }
}

/// Delay sample (and trip record) of every spawned vehicle under the metric definitions.
fn tally_vehicles(cfg: &SimConfig, net: &Network, spawns: &[Spawn], sim: &Sim) -> Tally {
    let defs = cfg.effective_metric_defs();
    let mut ty = Tally {
        multi_level: sim.trip.iter().any(|t| t.level > 1),
        ..Default::default()
    };
    for (v, sp) in spawns.iter().enumerate() {
        if (sp.t as i64) >= sim.warmup {
            ty.spawned_in_window += 1;
        }
        let ro = &net.routes[sp.route as usize];
        let (dist, metric_delay) = match defs {
            MetricDefs::Reference => {
                let (dist, tt, delay) = reference_trip(sim, ro, v);
                ty.ttt_ref += tt;
                (dist, delay)
            }
            _ => project_trip(sim, ro, v),
        };
        let mut delay_pk: Option<f64> = None;
        if let Some(dl) = metric_delay {
            let pk = dl / (dist / 1000.0);
            delay_pk = Some(pk);
            ty.all.push(pk);
            if sim.ent[v] {
                ty.ent.push(pk);
            } else {
                ty.non.push(pk);
            }
            if ty.multi_level {
                ty.lev[(sim.trip[v].level as usize).min(3)].push(pk);
            }
        }
        if cfg.record_trips {
            ty.trips.push(trip_record(sim, sp, v, dist, delay_pk));
        }
    }
    ty
}

/// Reference definitions for vehicle `v`: (distance, travel time or -1 if not started, delay if
/// completed). The trip starts in its first recorded second on the entry edge.
fn reference_trip(sim: &Sim, ro: &Route, v: usize) -> (f64, f64, Option<f64>) {
    let dist = ro.ref_distance_m.unwrap_or(ro.distance_m);
    let min_t = ro.ref_min_time_s.unwrap_or(ro.free_flow_s + 1.0);
    let mut started = sim.start_t[v] >= 0;
    if started {
        let le = sim.leave_entry_t[v];
        if le >= 0 && (le as i64) < sim.start_t[v] as i64 {
            started = false;
        }
    }
    let tt = if started {
        let last = if sim.leave_t[v] >= 0 {
            (sim.leave_t[v] as i64).min(sim.horizon)
        } else {
            sim.horizon
        };
        (last - sim.start_t[v] as i64) as f64
    } else {
        -1.0
    };
    let completed = started && sim.seen_exit[v] && tt >= min_t;
    (dist, tt, if completed { Some(tt - min_t) } else { None })
}

/// Project definitions for vehicle `v`: (distance, delay if inserted in the window and finished).
fn project_trip(sim: &Sim, ro: &Route, v: usize) -> (f64, Option<f64>) {
    let inserted = sim.ins_t[v] >= 0;
    let completed = inserted && (sim.ins_t[v] as i64 + 1) >= sim.warmup && sim.leave_t[v] >= 0;
    let d = if completed {
        Some((sim.leave_t[v] - sim.ins_t[v]) as f64 - ro.free_flow_s)
    } else {
        None
    };
    (ro.distance_m, d)
}

fn trip_record(sim: &Sim, sp: &Spawn, v: usize, dist: f64, delay_pk: Option<f64>) -> TripRecord {
    TripRecord {
        vehicle: v as u32,
        entrance: sp.entrance,
        route: sp.route,
        entitled: sim.ent[v],
        level: sim.trip[v].level,
        depart_s: sp.t as f64,
        arrive_s: if sim.leave_t[v] >= 0 {
            Some(sim.leave_t[v] as f64 + 1.0)
        } else {
            None
        },
        distance_m: dist,
        delay_s_per_km: delay_pk,
        signals_passed: sim.trip[v].cursor,
        insert_s: if sim.ins_t[v] >= 0 {
            Some(sim.ins_t[v] as f64 + 1.0)
        } else {
            None
        },
    }
}

/// `num / den`, 0 when `den` is not positive.
#[inline]
fn ratio(num: f64, den: f64) -> f64 {
    if den > 0.0 {
        num / den
    } else {
        0.0
    }
}

/// Length of the recording window [h] (one second if empty).
fn window_hours(sim: &Sim) -> f64 {
    let t_rec_h = (sim.horizon - sim.warmup) as f64 / 3600.0;
    if t_rec_h > 0.0 {
        t_rec_h
    } else {
        1.0 / 3600.0
    }
}

/// Expected spawns in the recording window (the reference completion rate's denominator).
fn expected_spawns(cfg: &SimConfig, net: &Network, sim: &Sim, t_rec_h: f64) -> f64 {
    let n_ent = net.entrances.len() as f64;
    match &cfg.flow_profile {
        None => n_ent * cfg.flow_veh_h * t_rec_h,
        Some(p) => {
            let mut s = 0.0;
            for t in sim.warmup..sim.horizon {
                s += p[((t / 3600) as usize).min(p.len() - 1)] / 3600.0;
            }
            s * n_ent
        }
    }
}

/// The figures whose definition follows the metric definitions: passages per hour, completion
/// rate, mean queue and total travel time.
fn defined_figures(cfg: &SimConfig, net: &Network, sim: &Sim, ty: &Tally) -> [f64; 4] {
    let t_rec_h = window_hours(sim);
    let samples = (sim.horizon - sim.warmup + 1) as f64;
    let n_done = ty.all.len() as f64;
    match cfg.effective_metric_defs() {
        MetricDefs::Reference => [
            sim.ref_passages as f64 / t_rec_h,
            ratio(n_done, expected_spawns(cfg, net, sim, t_rec_h)),
            sim.queue_ref_sum / samples,
            ty.ttt_ref,
        ],
        _ => [
            sim.proj_passages as f64 / t_rec_h,
            ratio(n_done, ty.spawned_in_window as f64),
            sim.queue_halt_sum / samples,
            sim.veh_sec,
        ],
    }
}

/// All metrics from the recorded sums and the per-vehicle tally (whose samples get sorted).
fn assemble_metrics(
    cfg: &SimConfig,
    net: &Network,
    sim: &Sim,
    nv: usize,
    ty: &mut Tally,
) -> Metrics {
    let t_rec_h = window_hours(sim);
    let samples = (sim.horizon - sim.warmup + 1) as f64;
    let [passages_per_h, completion_rate, mean_queue_veh, total_travel_time_s] =
        defined_figures(cfg, net, sim, ty);
    let (n_done, n_e, n_n) = (ty.all.len(), ty.ent.len(), ty.non.len());
    let delays = GroupDelays {
        all: mean_median(&mut ty.all),
        entitled: mean_median(&mut ty.ent),
        non_entitled: mean_median(&mut ty.non),
    };
    let delay_by_level_s_per_km = if ty.multi_level {
        ty.lev.each_mut().map(|d| mean_median(d))
    } else {
        [
            delays.non_entitled,
            delays.entitled,
            Default::default(),
            Default::default(),
        ]
    };
    Metrics {
        delay_s_per_km: delays,
        passages_per_h,
        outflow_veh_per_h: sim.outflow as f64 / t_rec_h,
        completion_rate,
        mean_queue_veh,
        total_travel_time_s,
        phase_switches_per_intersection_h: sim.sig_tally.state_changes as f64
            / net.n_signals() as f64
            / t_rec_h,
        mean_green_s: ratio(sim.sig_tally.green_sum, sim.sig_tally.green_n),
        mean_red_s: ratio(sim.sig_tally.red_sum, sim.sig_tally.red_n),
        max_red_s: sim.sig_tally.red_max,
        max_red_occupied_s: sim.sig_tally.red_occ_max,
        vehicles_spawned: nv as f64,
        vehicles_completed: n_done as f64,
        completed_entitled: n_e as f64,
        completed_non_entitled: n_n as f64,
        vehicles_spawned_in_window: ty.spawned_in_window as f64,
        vehicles_in_network_at_end: sim.n_in_net as f64,
        vehicles_waiting_insertion_at_end: sim.n_waiting as f64,
        vehicle_updates: sim.vehicle_updates as f64,
        mean_vehicles_in_network: sim.net_veh_sum / samples,
        wrong_lane_reroutes: sim.reroutes as f64,
        early_exits: sim.early_exits as f64,
        delay_by_level_s_per_km,
    }
}
