//! Network generation: R x C signals, 2-lane edges, internal junction lanes, entrances, routes.
//!
//! Headings: 0 = N (row - 1), 1 = E (col + 1), 2 = S (row + 1), 3 = W (col - 1). A vehicle with
//! heading h arrives on the approach named after side (h + 2) % 4.

pub const BLOCK_M: f64 = 100.0;
pub const SETBACK_M: f64 = 10.4;
pub const BOUNDARY_OFFSET_M: f64 = 100.0;
pub const ENTRY_M: f64 = 200.0;
pub const LANE_SPEED: f64 = 13.89;
/// Internal junction lane length by turn (right, straight, left).
pub const INT_LEN: [f64; 3] = [9.03, 20.80, 19.35];
/// Internal junction lane speed limit by turn (right, straight, left).
pub const INT_SPEED: [f64; 3] = [6.51, 13.89, 9.26];
/// Boundary node internal lane length (added to route distances, not simulated).
pub const BOUNDARY_INTERNAL_M: f64 = 0.1;
pub const NONE: u32 = u32::MAX;

/// Per state `sig * 4 + heading`: packed cost to an exit; see [`Network::cost_to_exit`].
pub type CostToGo = Vec<u32>;
/// Unreachable in a [`CostToGo`].
pub const COST_INF: u32 = u32::MAX;

pub const RIGHT: u8 = 0;
pub const STRAIGHT: u8 = 1;
pub const LEFT: u8 = 2;

#[inline]
pub fn turn_heading(h: u8, t: u8) -> u8 {
    match t {
        RIGHT => (h + 1) % 4,
        STRAIGHT => h,
        _ => (h + 3) % 4,
    }
}

/// Phase serving heading `h` with turn `t`: 0 NS through, 1 NS left, 2 EW through, 3 EW left.
#[inline]
pub fn phase_of(h: u8, t: u8) -> u8 {
    let ns = h == 0 || h == 2;
    match (ns, t == LEFT) {
        (true, false) => 0,
        (true, true) => 1,
        (false, false) => 2,
        (false, true) => 3,
    }
}

/// Lane needed before a turn.
#[inline]
pub fn lane_for_turn(t: u8) -> u8 {
    if t == LEFT {
        1
    } else {
        0
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SegKind {
    /// Lane of an entry edge (source -> boundary node).
    Entry,
    /// Lane of an edge ending at a signal (inbound connector or inner link).
    Approach,
    /// Lane of an outbound connector (outer signal -> boundary node).
    OutConnector,
    /// Lane of an exit edge (boundary node -> sink).
    Exit,
    /// Internal junction lane of a movement at a signal.
    Internal,
}

#[derive(Clone, Debug)]
pub struct Seg {
    pub len: f64,
    pub vlim: f64,
    pub kind: SegKind,
    /// Lane index on its edge (0 right, 1 left); for internal lanes the target lane index.
    pub lane: u8,
    /// Other lane of the same edge (NONE for internal lanes).
    pub sibling: u32,
    /// For Entry / OutConnector: the continuing lane (same index). For Internal: the target lane.
    pub next: u32,
    /// For Approach lanes: internal lane per turn (NONE where the lane does not serve the turn).
    pub conn: [u32; 3],
    /// Signal this lane approaches (Approach) or belongs to (Internal); NONE otherwise.
    pub sig: u32,
    /// Phase of an Approach lane (bidder lanes) or of an Internal movement.
    pub phase: u8,
    /// For lanes of edges leaving a signal: signal * 3 + key (reference throughput keys:
    /// 0 = lane 0, 1 = lane 1 of E/W-bound edges, 2 = lane 1 of N/S-bound edges); NONE otherwise.
    pub exit_key: u32,
    /// Heading of travel (0 N, 1 E, 2 S, 3 W): for Approach lanes the heading arriving at `sig`,
    /// for Internal lanes the heading after the movement; 0 for other kinds.
    pub heading: u8,
}

#[derive(Clone, Debug)]
pub struct Entrance {
    /// Lane 0 of the entry edge (insertion lane).
    pub entry_lane: u32,
    pub first_sig: u32,
    pub heading: u8,
}

#[derive(Clone, Debug)]
pub struct Route {
    pub entrance: u16,
    pub exit: u16,
    /// Offset and length into `Network::turns`.
    pub off: u32,
    pub n: u16,
    /// Route distance used for delay per km under the project definitions: the sum of lane lengths
    /// along the route, internal junction lanes and boundary internal lanes included [m].
    pub distance_m: f64,
    /// Sum of edge lengths (no internal lanes) [m].
    pub edge_length_m: f64,
    /// Free-flow time of a lone vehicle (speed factor 1, no dawdling, no signals), measured with the
    /// project clock (exit step - insertion step) [s].
    pub free_flow_s: f64,
    /// Reference route distance and minimum time (3x3 file values), when known.
    pub ref_distance_m: Option<f64>,
    pub ref_min_time_s: Option<f64>,
}

#[derive(Clone, Debug)]
pub struct Network {
    pub rows: usize,
    pub cols: usize,
    pub segs: Vec<Seg>,
    pub entrances: Vec<Entrance>,
    pub routes: Vec<Route>,
    pub turns: Vec<u8>,
    /// Routes of each entrance (indices into `routes`).
    pub routes_of: Vec<Vec<u32>>,
    /// Bidder lanes per signal and phase: `bidders[sig * 4 + p]`.
    pub bidders: Vec<[u32; 2]>,
    /// Whether the 3x3 routes come from the reference file.
    pub reference_routes: bool,
}

impl Network {
    pub fn n_signals(&self) -> usize {
        self.rows * self.cols
    }
    pub fn route_turns(&self, r: u32) -> &[u8] {
        let ro = &self.routes[r as usize];
        &self.turns[ro.off as usize..ro.off as usize + ro.n as usize]
    }
    pub fn sig_rc(&self, sig: u32) -> (usize, usize) {
        (sig as usize / self.cols, sig as usize % self.cols)
    }
    /// Entrance index of the boundary line entered with heading `h` at signal (r, c) from outside.
    pub fn exit_index(&self, r: usize, c: usize, h: u8) -> usize {
        let (rr, cc) = (self.rows, self.cols);
        match h {
            3 => r,
            0 => rr + c,
            1 => rr + cc + r,
            _ => 2 * rr + cc + c,
        }
    }
    fn neighbor(&self, r: usize, c: usize, h: u8) -> Option<(usize, usize)> {
        match h {
            0 if r > 0 => Some((r - 1, c)),
            1 if c + 1 < self.cols => Some((r, c + 1)),
            2 if r + 1 < self.rows => Some((r + 1, c)),
            3 if c > 0 => Some((r, c - 1)),
            _ => None,
        }
    }

    /// Walk a turn sequence from an entrance; returns (exit index, signals visited) or None if the
    /// sequence is not a valid route.
    pub fn walk(&self, entrance: usize, turns: &[u8]) -> Option<(usize, Vec<u32>)> {
        let e = &self.entrances[entrance];
        let (mut r, mut c) = self.sig_rc(e.first_sig);
        let mut h = e.heading;
        let mut sigs = Vec::new();
        for (i, &t) in turns.iter().enumerate() {
            sigs.push((r * self.cols + c) as u32);
            let h2 = turn_heading(h, t);
            match self.neighbor(r, c, h2) {
                Some((r2, c2)) => {
                    if i + 1 == turns.len() {
                        return None;
                    }
                    r = r2;
                    c = c2;
                    h = h2;
                }
                None => {
                    if i + 1 != turns.len() {
                        return None;
                    }
                    return Some((self.exit_index(r, c, h2), sigs));
                }
            }
        }
        None
    }

    /// Build the R x C network. For the 3x3 the 144 routes of the reference file are used
    /// (`use_reference_routes`), otherwise shortest paths are generated.
    pub fn build(rows: usize, cols: usize, use_reference_routes: bool) -> Network {
        let n_sig = rows * cols;
        let mut segs: Vec<Seg> = Vec::new();
        let blank = |len: f64, kind: SegKind, lane: u8| Seg {
            len,
            vlim: LANE_SPEED,
            kind,
            lane,
            sibling: NONE,
            next: NONE,
            conn: [NONE; 3],
            sig: NONE,
            phase: 0,
            exit_key: NONE,
            heading: 0,
        };
        // Adds a 2-lane edge, returns the id of its lane 0 (lane 1 = +1).
        let add_edge = |segs: &mut Vec<Seg>, len: f64, kind: SegKind| -> u32 {
            let id = segs.len() as u32;
            let mut a = blank(len, kind, 0);
            let mut b = blank(len, kind, 1);
            a.sibling = id + 1;
            b.sibling = id;
            segs.push(a);
            segs.push(b);
            id
        };
        let inner_len = BLOCK_M - 2.0 * SETBACK_M;
        let conn_len = BOUNDARY_OFFSET_M - SETBACK_M;
        // in_edge[sig][h]: edge arriving at sig with heading h; out_edge[sig][h]: leaving with heading h.
        let mut in_edge = vec![[NONE; 4]; n_sig];
        let mut out_edge = vec![[NONE; 4]; n_sig];
        let proto = Network {
            rows,
            cols,
            segs: vec![],
            entrances: vec![],
            routes: vec![],
            turns: vec![],
            routes_of: vec![],
            bidders: vec![],
            reference_routes: false,
        };
        for r in 0..rows {
            for c in 0..cols {
                let s = r * cols + c;
                for h in 0..4u8 {
                    if let Some((r2, c2)) = proto.neighbor(r, c, h) {
                        let e = add_edge(&mut segs, inner_len, SegKind::Approach);
                        out_edge[s][h as usize] = e;
                        in_edge[r2 * cols + c2][h as usize] = e;
                    }
                }
            }
        }
        // Boundary lines: entrance index order (west rows, north cols, east rows, south cols).
        let n_ent = 2 * (rows + cols);
        let mut entrances = Vec::with_capacity(n_ent);
        for j in 0..n_ent {
            // (signal, inbound heading)
            let (r, c, h_in) = if j < rows {
                (j, 0, 1u8)
            } else if j < rows + cols {
                (0, j - rows, 2u8)
            } else if j < 2 * rows + cols {
                (j - rows - cols, cols - 1, 3u8)
            } else {
                (rows - 1, j - 2 * rows - cols, 0u8)
            };
            let s = r * cols + c;
            let entry = add_edge(&mut segs, ENTRY_M, SegKind::Entry);
            let inc = add_edge(&mut segs, conn_len, SegKind::Approach);
            for l in 0..2 {
                segs[(entry + l) as usize].next = inc + l;
            }
            in_edge[s][h_in as usize] = inc;
            let h_out = (h_in + 2) % 4;
            let outc = add_edge(&mut segs, conn_len, SegKind::OutConnector);
            let exit = add_edge(&mut segs, ENTRY_M, SegKind::Exit);
            for l in 0..2 {
                segs[(outc + l) as usize].next = exit + l;
            }
            out_edge[s][h_out as usize] = outc;
            entrances.push(Entrance {
                entry_lane: entry,
                first_sig: s as u32,
                heading: h_in,
            });
        }
        // Internal lanes, approach wiring, exit keys, bidders.
        let mut bidders = vec![[NONE; 2]; n_sig * 4];
        for s in 0..n_sig {
            for h in 0..4u8 {
                let ie = in_edge[s][h as usize];
                for t in 0..3u8 {
                    let h2 = turn_heading(h, t);
                    let oe = out_edge[s][h2 as usize];
                    let lane = lane_for_turn(t);
                    let id = segs.len() as u32;
                    let mut sg = blank(INT_LEN[t as usize], SegKind::Internal, lane);
                    sg.vlim = INT_SPEED[t as usize];
                    sg.next = oe + lane as u32;
                    sg.sig = s as u32;
                    sg.phase = phase_of(h, t);
                    sg.heading = h2;
                    segs.push(sg);
                    segs[(ie + lane as u32) as usize].conn[t as usize] = id;
                }
                for l in 0..2u8 {
                    let sg = &mut segs[(ie + l as u32) as usize];
                    sg.sig = s as u32;
                    sg.heading = h;
                    sg.phase = phase_of(h, if l == 1 { LEFT } else { STRAIGHT });
                    let p = sg.phase as usize;
                    let k = (h as usize == 0 || h as usize == 2) as usize; // N/S approach (S approach first)
                    let _ = k;
                    let slot = &mut bidders[s * 4 + p];
                    if slot[0] == NONE {
                        slot[0] = ie + l as u32;
                    } else {
                        slot[1] = ie + l as u32;
                    }
                }
                let oe = out_edge[s][h as usize];
                for l in 0..2u32 {
                    let key = if l == 0 {
                        0
                    } else if h == 1 || h == 3 {
                        1
                    } else {
                        2
                    };
                    segs[(oe + l) as usize].exit_key = (s * 3 + key) as u32;
                }
            }
        }
        let mut net = Network {
            rows,
            cols,
            segs,
            entrances,
            routes: vec![],
            turns: vec![],
            routes_of: vec![vec![]; n_ent],
            bidders,
            reference_routes: false,
        };
        if rows == 3 && cols == 3 && use_reference_routes {
            net.load_reference_routes();
            net.reference_routes = true;
        } else {
            net.generate_routes();
        }
        net.compute_route_lengths();
        net
    }

    fn push_route(
        &mut self,
        entrance: usize,
        exit: usize,
        turns: &[u8],
        rd: Option<f64>,
        rt: Option<f64>,
    ) {
        let id = self.routes.len() as u32;
        self.routes.push(Route {
            entrance: entrance as u16,
            exit: exit as u16,
            off: self.turns.len() as u32,
            n: turns.len() as u16,
            distance_m: 0.0,
            edge_length_m: 0.0,
            free_flow_s: 0.0,
            ref_distance_m: rd,
            ref_min_time_s: rt,
        });
        self.turns.extend_from_slice(turns);
        self.routes_of[entrance].push(id);
    }

    fn load_reference_routes(&mut self) {
        for rec in reference_routes_3x3() {
            self.push_route(
                rec.entrance,
                rec.exit,
                &rec.turns,
                Some(rec.route_distance_m),
                Some(rec.min_travel_time_s),
            );
        }
    }

    /// Shortest paths from every entrance to every exit over states (signal, heading), no U-turns.
    /// Cost (lexicographic): signals passed (= edge length, all blocks equal), number of turns,
    /// number of left turns; remaining ties go to the path whose turn sequence is lexicographically
    /// smallest with right < straight < left at the earliest difference (deterministic).
    pub fn shortest_routes(&self) -> Vec<(usize, usize, Vec<u8>)> {
        let (rows, cols) = (self.rows, self.cols);
        let n_state = rows * cols * 4;
        let n_ent = self.entrances.len();
        let mut out = Vec::new();
        type Cost = (u32, u32, u32);
        let mut best: Vec<Cost> = vec![(u32::MAX, 0, 0); n_state];
        let mut pred: Vec<(u32, u8)> = vec![(NONE, 0); n_state];
        for e in 0..n_ent {
            best.iter_mut().for_each(|b| *b = (u32::MAX, 0, 0));
            pred.iter_mut().for_each(|p| *p = (NONE, 0));
            let ent = &self.entrances[e];
            let s0 = ent.first_sig as usize * 4 + ent.heading as usize;
            best[s0] = (1, 0, 0);
            // best exit per exit index: (cost, state, turn)
            let mut exit_best: Vec<(Cost, u32, u8)> = vec![((u32::MAX, 0, 0), NONE, 0); n_ent];
            // Every move passes one more signal, so the states settle layer by layer; inside a
            // layer they are expanded in (cost, state) order, the order in which Dijkstra's
            // heap pops them, so ties resolve as a heap-based Dijkstra resolves them.
            let mut layer: Vec<u32> = vec![s0 as u32];
            let mut next: Vec<u32> = Vec::new();
            let mut keyed: Vec<u128> = Vec::new();
            while !layer.is_empty() {
                // a layer's states share the signals passed: order by (turns, lefts, state)
                keyed.clear();
                keyed.extend(layer.iter().map(|&st| {
                    let c = best[st as usize];
                    ((c.1 as u128) << 64) | ((c.2 as u128) << 32) | st as u128
                }));
                keyed.sort_unstable();
                next.clear();
                for &k in keyed.iter() {
                    let st = k as u32;
                    let cost = best[st as usize];
                    let sig = st as usize / 4;
                    let h = (st % 4) as u8;
                    let (r, c) = (sig / cols, sig % cols);
                    for t in [RIGHT, STRAIGHT, LEFT] {
                        let h2 = turn_heading(h, t);
                        let nc = (
                            cost.0 + 1,
                            cost.1 + (t != STRAIGHT) as u32,
                            cost.2 + (t == LEFT) as u32,
                        );
                        match self.neighbor(r, c, h2) {
                            Some((r2, c2)) => {
                                let s2 = (r2 * cols + c2) * 4 + h2 as usize;
                                if nc < best[s2] {
                                    if best[s2].0 == u32::MAX {
                                        next.push(s2 as u32);
                                    }
                                    best[s2] = nc;
                                    pred[s2] = (st, t);
                                }
                            }
                            None => {
                                let x = self.exit_index(r, c, h2);
                                let ec = (nc.0 - 1, nc.1, nc.2);
                                if ec < exit_best[x].0 {
                                    exit_best[x] = (ec, st, t);
                                }
                            }
                        }
                    }
                }
                std::mem::swap(&mut layer, &mut next);
            }
            for (x, &(_, st, t)) in exit_best.iter().enumerate() {
                if st == NONE {
                    continue;
                }
                let mut turns = vec![t];
                let mut cur = st;
                while pred[cur as usize].0 != NONE {
                    let (p, tt) = pred[cur as usize];
                    turns.push(tt);
                    cur = p;
                }
                turns.reverse();
                out.push((e, x, turns));
            }
        }
        out
    }

    /// Packed cost (signals passed, turns, left turns) of moving on with turn `t` from a state:
    /// 12 / 10 / 10 bits, so packed costs add and compare lexicographically (paths are far shorter
    /// than the field limits; [`COST_INF`] = unreachable).
    #[inline]
    pub fn turn_step(t: u8) -> u32 {
        (1 << 20) | (((t != STRAIGHT) as u32) << 10) | (t == LEFT) as u32
    }

    /// Cost-to-go to exit `x` from every state `sig * 4 + heading` (a vehicle at signal `sig`
    /// arriving with `heading`, about to choose its movement), with the cost of
    /// [`Network::shortest_routes`] (signals passed, turns, left turns) packed as in
    /// [`Network::turn_step`]; [`COST_INF`] where the exit cannot be reached (no U-turns). A
    /// reverse breadth-first search from the exit. Used to reroute a vehicle that gave a movement up (see
    /// `SimConfig::wrong_lane_timeout_s`).
    pub fn cost_to_exit(&self, x: usize) -> CostToGo {
        let (rows, cols) = (self.rows, self.cols);
        let n_state = rows * cols * 4;
        let mut j: CostToGo = vec![COST_INF; n_state];
        // Every move adds exactly one signal, so the states settle layer by layer (breadth
        // first); inside a layer the packed (turns, lefts) part picks the best.
        let mut layer: Vec<u32> = Vec::new();
        // only the states of the one boundary signal exit x leaves from can leave by it
        let (xr, xc) = self.exit_signal(x);
        let first = (xr * cols + xc) * 4;
        for (st, jst) in j.iter_mut().enumerate().skip(first).take(4) {
            let sig = st / 4;
            let h = (st % 4) as u8;
            let (r, c) = (sig / cols, sig % cols);
            for t in [RIGHT, STRAIGHT, LEFT] {
                let h2 = turn_heading(h, t);
                if self.neighbor(r, c, h2).is_none() && self.exit_index(r, c, h2) == x {
                    *jst = (*jst).min(Self::turn_step(t));
                }
            }
            if *jst != COST_INF {
                layer.push(st as u32);
            }
        }
        self.settle_costs(&mut j, layer, 1);
        j
    }

    /// The boundary signal (row, column) exit `x` leaves the grid from (inverse of
    /// [`Network::exit_index`] up to the heading).
    fn exit_signal(&self, x: usize) -> (usize, usize) {
        let (rr, cc) = (self.rows, self.cols);
        if x < rr {
            (x, 0)
        } else if x < rr + cc {
            (0, x - rr)
        } else if x < 2 * rr + cc {
            (x - rr - cc, cc - 1)
        } else {
            (rr - 1, x - 2 * rr - cc)
        }
    }

    /// Cost-to-go to signal `d` from every state `sig * 4 + heading` (as [`Network::cost_to_exit`]):
    /// the trip ends on arriving at `d` (entering one of its approach lanes), so the four states
    /// of `d` cost 0 and a state one movement away costs that movement's [`Network::turn_step`].
    pub fn cost_to_node(&self, d: usize) -> CostToGo {
        let mut j: CostToGo = vec![COST_INF; self.rows * self.cols * 4];
        let layer: Vec<u32> = (0..4).map(|h| (d * 4 + h) as u32).collect();
        for &st in layer.iter() {
            j[st as usize] = 0;
        }
        self.settle_costs(&mut j, layer, 0);
        j
    }

    /// Backward breadth-first search of [`Network::cost_to_exit`] / [`Network::cost_to_node`]
    /// from the states of `layer` (costs set in `j`, `depth` signals from the target).
    fn settle_costs(&self, j: &mut CostToGo, mut layer: Vec<u32>, mut depth: u32) {
        let cols = self.cols;
        let mut next: Vec<u32> = Vec::new();
        while !layer.is_empty() && depth < 4095 {
            next.clear();
            for &s2 in layer.iter() {
                let cost = j[s2 as usize];
                let sig2 = s2 as usize / 4;
                let h2 = (s2 % 4) as u8;
                // the signal the vehicle came from, travelling with heading h2
                let Some((r, c)) = self.neighbor(sig2 / cols, sig2 % cols, (h2 + 2) % 4) else {
                    continue;
                };
                for t in [RIGHT, STRAIGHT, LEFT] {
                    // arrival heading h at (r, c) such that turning t gives h2
                    let h = match t {
                        RIGHT => (h2 + 3) % 4,
                        STRAIGHT => h2,
                        _ => (h2 + 1) % 4,
                    };
                    let st = (r * cols + c) * 4 + h as usize;
                    let nc = cost + Self::turn_step(t);
                    let old = j[st];
                    if old == COST_INF {
                        j[st] = nc;
                        next.push(st as u32);
                    } else if old >> 20 == depth + 1 && nc < old {
                        j[st] = nc;
                    }
                }
            }
            std::mem::swap(&mut layer, &mut next);
            depth += 1;
        }
    }

    /// Packed cost of taking turn `t` in state `st` and then the best path to exit `x`, given its
    /// cost-to-go table `j` ([`COST_INF`] if that leads out through another exit or nowhere).
    pub fn cost_via(&self, j: &[u32], st: usize, t: u8, x: usize) -> u32 {
        let sig = st / 4;
        let h = (st % 4) as u8;
        let (r, c) = (sig / self.cols, sig % self.cols);
        let h2 = turn_heading(h, t);
        match self.neighbor(r, c, h2) {
            Some((r2, c2)) => {
                let nx = j[(r2 * self.cols + c2) * 4 + h2 as usize];
                if nx == COST_INF {
                    COST_INF
                } else {
                    nx + Self::turn_step(t)
                }
            }
            None => {
                if self.exit_index(r, c, h2) == x {
                    Self::turn_step(t)
                } else {
                    COST_INF
                }
            }
        }
    }

    /// The exit reached by taking turn `t` in state `st` (`sig * 4 + heading`) if that movement
    /// leaves the grid, else `None`.
    pub fn exit_via(&self, st: usize, t: u8) -> Option<usize> {
        let sig = st / 4;
        let (r, c) = (sig / self.cols, sig % self.cols);
        let h2 = turn_heading((st % 4) as u8, t);
        match self.neighbor(r, c, h2) {
            Some(_) => None,
            None => Some(self.exit_index(r, c, h2)),
        }
    }

    /// Best turn in state `st` towards exit `x` (ties: right < straight < left; straight when
    /// the exit is unreachable).
    pub fn best_turn(&self, j: &[u32], st: usize, x: usize) -> u8 {
        let mut best = (COST_INF, STRAIGHT);
        for t in [RIGHT, STRAIGHT, LEFT] {
            let c = self.cost_via(j, st, t, x);
            if c < best.0 {
                best = (c, t);
            }
        }
        best.1
    }

    fn generate_routes(&mut self) {
        for (e, x, turns) in self.shortest_routes() {
            self.push_route(e, x, &turns, None, None);
        }
    }

    /// Lane-level path of a route: sequence of segment ids from the entry lane to the exit lane,
    /// choosing the lane each movement needs.
    pub fn route_segments(&self, r: u32) -> Vec<u32> {
        let ro = &self.routes[r as usize];
        let turns = self.route_turns(r);
        let mut v = Vec::with_capacity(2 * turns.len() + 3);
        let first_lane = lane_for_turn(turns[0]) as u32;
        let entry = self.entrances[ro.entrance as usize].entry_lane + first_lane;
        v.push(entry);
        let mut seg = self.segs[entry as usize].next;
        for (i, &t) in turns.iter().enumerate() {
            // seg is an approach lane in the right lane for t
            v.push(seg);
            let int = self.segs[seg as usize].conn[t as usize];
            v.push(int);
            let target = self.segs[int as usize].next;
            let need = if i + 1 < turns.len() {
                lane_for_turn(turns[i + 1]) as u32
            } else {
                self.segs[target as usize].lane as u32
            };
            let tgt_edge0 = target - self.segs[target as usize].lane as u32;
            seg = tgt_edge0 + need;
        }
        // seg is now an out-connector lane
        v.push(seg);
        v.push(self.segs[seg as usize].next);
        v
    }

    fn compute_route_lengths(&mut self) {
        // many routes share a lane path's (length, speed limit) sequence: the free-flow time is a
        // pure function of it, computed once per distinct sequence (bit-exact keys)
        let mut ff_memo: std::collections::HashMap<
            Vec<u64>,
            f64,
            std::hash::BuildHasherDefault<FxHasher>,
        > = Default::default();
        for r in 0..self.routes.len() as u32 {
            let segs = self.route_segments(r);
            let mut d = 2.0 * BOUNDARY_INTERNAL_M;
            let mut e = 0.0;
            for &s in &segs {
                d += self.segs[s as usize].len;
                if self.segs[s as usize].kind != SegKind::Internal {
                    e += self.segs[s as usize].len;
                }
            }
            let lanes: Vec<(f64, f64)> = segs
                .iter()
                .map(|&s| (self.segs[s as usize].len, self.segs[s as usize].vlim))
                .collect();
            let key: Vec<u64> = lanes
                .iter()
                .flat_map(|&(l, v)| [l.to_bits(), v.to_bits()])
                .collect();
            let ff = *ff_memo
                .entry(key)
                .or_insert_with(|| crate::krauss::lone_vehicle_time(&lanes));
            let ro = &mut self.routes[r as usize];
            ro.distance_m = d;
            ro.edge_length_m = e;
            ro.free_flow_s = ff;
        }
    }
}

/// A small fast hasher (FxHash's multiply-rotate) for the network build's memo keys.
#[derive(Default)]
struct FxHasher(u64);

impl std::hash::Hasher for FxHasher {
    #[inline]
    fn write(&mut self, bytes: &[u8]) {
        let mut it = bytes.chunks_exact(8);
        for c in &mut it {
            self.write_u64(u64::from_le_bytes(c.try_into().unwrap()));
        }
        let r = it.remainder();
        if !r.is_empty() {
            let mut b = [0u8; 8];
            b[..r.len()].copy_from_slice(r);
            self.write_u64(u64::from_le_bytes(b));
        }
    }
    #[inline]
    fn write_u64(&mut self, x: u64) {
        self.0 = (self.0.rotate_left(5) ^ x).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
    }
    #[inline]
    fn write_usize(&mut self, x: usize) {
        self.write_u64(x as u64);
    }
    fn finish(&self) -> u64 {
        self.0
    }
}

/// One row of the reference 3x3 route file.
#[derive(Clone, Debug)]
pub struct RefRoute {
    pub route_id: String,
    pub entrance: usize,
    pub exit: usize,
    pub n_signals: usize,
    pub turns: Vec<u8>,
    /// Reference signal IDs at each turn (e.g. "J25").
    pub signals: Vec<String>,
    pub sum_edge_length_m: f64,
    pub route_distance_m: f64,
    pub min_travel_time_s: f64,
}

/// The 144 routes of `data/routes_manhattan3x3.csv` (embedded copy of the reference file).
pub fn reference_routes_3x3() -> Vec<RefRoute> {
    const CSV: &str = include_str!("../data/routes_manhattan3x3.csv");
    let mut out = Vec::new();
    for line in CSV.lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        if f.len() < 9 {
            continue;
        }
        let mut turns = Vec::new();
        let mut signals = Vec::new();
        for tok in f[5].split_whitespace() {
            let (j, t) = tok.split_once(':').expect("turn token");
            signals.push(j.to_string());
            turns.push(match t {
                "r" => RIGHT,
                "s" => STRAIGHT,
                _ => LEFT,
            });
        }
        out.push(RefRoute {
            route_id: f[0].to_string(),
            entrance: f[1].parse().unwrap(),
            exit: f[2].parse().unwrap(),
            n_signals: f[4].parse().unwrap(),
            turns,
            signals,
            sum_edge_length_m: f[6].parse().unwrap(),
            route_distance_m: f[7].parse().unwrap(),
            min_travel_time_s: f[8].parse().unwrap(),
        });
    }
    out
}

/// Reference signal ID of signal (r, c) in the 3x3.
pub fn reference_signal_id(r: usize, c: usize) -> &'static str {
    [
        "J25", "J26", "J27", "J28", "J30", "J31", "J29", "J32", "J33",
    ][r * 3 + c]
}
