//! Run configuration, validation and the default timing per flow.

use serde::{Deserialize, Serialize};
use std::fmt;

/// Signal controller run at every intersection.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ControllerKind {
    /// Fixed cycle p0, p1, p2, p3 with greens t_f1 / t_f2 and the chessboard offset.
    FixedCycle,
    /// Auction with bid n_p (vehicles on the phase's approach lanes).
    MaxPressure,
    /// Auction with bid (1 - tau) n_p + tau e_p.
    PriorityPass,
    /// The project's own controller (issue 14): max-pressure with the downstream queue per
    /// movement, spill-back protection, entitled weight tau, on the paper rules' machinery (hard
    /// maximum red) whatever `rules`; default timing per flow from [`PRESSURE_PASS_TIMING`]. See
    /// the crate docs.
    PressurePass,
}

impl ControllerKind {
    pub fn name(&self) -> &'static str {
        match self {
            ControllerKind::FixedCycle => "fixed",
            ControllerKind::MaxPressure => "max-pressure",
            ControllerKind::PriorityPass => "priority-pass",
            ControllerKind::PressurePass => "pressure-pass",
        }
    }
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "fixed" | "fixed-cycle" | "fixed_cycle" => Some(ControllerKind::FixedCycle),
            "max-pressure" | "max_pressure" | "mp" => Some(ControllerKind::MaxPressure),
            "priority-pass" | "priority_pass" | "pp" => Some(ControllerKind::PriorityPass),
            "pressure-pass" | "pressure_pass" | "ppp" => Some(ControllerKind::PressurePass),
            _ => None,
        }
    }
}

/// Signal rules (and, unless overridden by [`SimConfig::metric_defs`], metric definitions).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Rules {
    /// The paper's rules: minimum green t_min, auction every t_auc, 3 s yellow, maximum red 120 s,
    /// ties keep the current phase then the lowest index, never switch to an empty phase.
    Paper,
    /// The reference code's behaviour: effective t_min + 1 / t_auc + 1, maximum green 60 s checked at
    /// auctions, no maximum red, uniform random tie-break among the maximal bids.
    Reference,
}

/// Which metric definitions to report.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MetricDefs {
    /// `Reference` under `Rules::Reference`, `Project` under `Rules::Paper`.
    Auto,
    /// Section 10.1 of the model spec (min-time filter, file route distances for the 3x3, ...).
    Reference,
    /// Section 10.3 of the model spec (travel time from insertion to exit minus free-flow time, ...).
    Project,
}

/// How spawned vehicles are labelled entitled.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Entitlement {
    /// Each vehicle independently with probability `gamma` (the reference behaviour). The label is
    /// `u < gamma` for one uniform `u` per vehicle drawn from the demand stream, so labels are nested
    /// across gamma for one seed (every vehicle entitled at gamma = 0.1 is entitled at 0.2).
    Bernoulli,
    /// Vehicle k (spawn order, 0-based, counting from t = 0 including warm-up) is entitled iff
    /// `v[k]`; vehicles past the end of the vector are not entitled. `gamma` is ignored.
    Exact(Vec<bool>),
    /// Exactly `k` of the vehicles spawned inside the recording window are entitled (fewer if fewer
    /// spawn): those with the k smallest entitlement uniforms, i.e. a uniformly random k-subset
    /// that is nested in k and coupled with the Bernoulli labels. No warm-up vehicle is entitled.
    Count(usize),
    /// Priority levels: vehicle k (spawn order as in `Exact`) has level `v[k]` (0 = not
    /// entitled, 1 = a bought pass, 2, 3, ... higher priorities; past the end of the vector 0).
    /// A vehicle of level >= 1 counts as entitled in the entitled / non-entitled split; its bid
    /// weight is [`SimConfig::level_weights`]; levels >= [`SimConfig::preempt_level`] preempt.
    /// `Levels` with only 0 and 1 and weight 1 gives exactly the results of `Exact`.
    Levels(Vec<u8>),
    /// Priority levels drawn like `Bernoulli`: `shares[l - 1]` is the share of level l, nested in
    /// the entitlement uniform u (the highest levels get the smallest u: with shares
    /// `[0.15, 0.04, 0.01]`, u < 0.01 is level 3, u < 0.05 level 2, u < 0.20 level 1). `[gamma]`
    /// gives exactly the `Bernoulli` labels. `gamma` is ignored.
    Shares(Vec<f64>),
}

/// Full description of one simulation run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SimConfig {
    /// Signal rows (north to south).
    pub rows: usize,
    /// Signal columns (west to east).
    pub cols: usize,
    pub controller: ControllerKind,
    /// Demand in veh/h per entrance (Bernoulli(flow/3600) trial per entrance per second).
    pub flow_veh_h: f64,
    /// Entitled share (used by `Entitlement::Bernoulli`).
    pub gamma: f64,
    /// Priority Pass bid weight.
    pub tau: f64,
    /// Auction controllers' minimum green; `None` = reference optimum for the flow.
    pub t_min_s: Option<f64>,
    /// Auction period; `None` = reference optimum for the flow.
    pub t_auc_s: Option<f64>,
    /// Fixed-cycle through/right green; `None` = reference optimum for the flow.
    pub t_f1_s: Option<f64>,
    /// Fixed-cycle protected-left green; `None` = reference optimum for the flow.
    pub t_f2_s: Option<f64>,
    /// Warm-up before the recording window [s].
    pub warmup_s: f64,
    /// Recording window length [s]; vehicles spawn during warm-up + duration.
    pub duration_s: f64,
    pub seed: u64,
    pub rules: Rules,
    /// Keep one [`crate::TripRecord`] per spawned vehicle in the result.
    pub record_trips: bool,
    pub entitlement: Entitlement,
    /// Time-varying demand: `flow_profile[h]` veh/h per entrance applies on simulation time
    /// [h*3600, (h+1)*3600) counted from t = 0 (warm-up included); the last value extends. Replaces
    /// `flow_veh_h` for demand; `flow_veh_h` still selects the default timing.
    pub flow_profile: Option<Vec<f64>>,
    /// Optional OD weights: `od_weights[i][j]` is the relative weight of exit j for vehicles from
    /// entrance i (entrances/exits numbered as in [`crate::network`]); `None` = uniform over the
    /// entrance's routes. Rows must have one entry per exit, be >= 0 and not all 0 over the exits
    /// the entrance has routes to.
    pub od_weights: Option<Vec<Vec<f64>>>,
    /// Metric definitions (default: follow `rules`).
    pub metric_defs: MetricDefs,
    /// Guaranteed maximum red under `Rules::Paper` [s].
    pub max_red_s: f64,
    /// Maximum green under `Rules::Reference` [s].
    pub max_green_ref_s: f64,
    /// Sensor range of the bids [m] (front of the vehicle within this distance of the stop line).
    pub sensor_range_m: f64,
    /// A vehicle that has waited this long [s] halted at the stop line in the wrong lane for its
    /// next movement (its lane change blocked) gives the change up: it takes a movement its lane
    /// serves and is rerouted over the shortest path from there to its exit (its delay keeps the
    /// original route's distance and minimum time, so the detour counts as delay). `None` = never
    /// (the behaviour before issue 14, which let one stuck vehicle jam a lane indefinitely).
    pub wrong_lane_timeout_s: Option<f64>,
    /// Priority Pass bid weight per entitlement level: the bid is
    /// `(1 - tau) n_p + tau * sum_l w_l e_{p,l}` with `w_l = level_weights[l - 1]` (levels past the
    /// end use the last weight). Default `[1.0]` (today's bid `(1 - tau) n_p + tau e_p`).
    pub level_weights: Vec<f64>,
    /// Vehicles of this level or higher (e.g. emergency vehicles) preempt under the auction
    /// controllers: once one is sensed on a phase's approach lanes, that phase is served as soon
    /// as the current minimum green allows (and held while it has one), within the hard maximum red
    /// of the paper rules. `None` (default) = no preemption.
    pub preempt_level: Option<u8>,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            rows: 3,
            cols: 3,
            controller: ControllerKind::PriorityPass,
            flow_veh_h: 250.0,
            gamma: 0.2,
            tau: 0.8,
            t_min_s: None,
            t_auc_s: None,
            t_f1_s: None,
            t_f2_s: None,
            warmup_s: 600.0,
            duration_s: 3600.0,
            seed: 1,
            rules: Rules::Paper,
            record_trips: false,
            entitlement: Entitlement::Bernoulli,
            flow_profile: None,
            od_weights: None,
            metric_defs: MetricDefs::Auto,
            max_red_s: 120.0,
            max_green_ref_s: 60.0,
            sensor_range_m: 100.0,
            wrong_lane_timeout_s: Some(DEFAULT_WRONG_LANE_TIMEOUT_S),
            level_weights: vec![1.0],
            preempt_level: None,
        }
    }
}

/// Default of [`SimConfig::wrong_lane_timeout_s`] [s].
pub const DEFAULT_WRONG_LANE_TIMEOUT_S: f64 = 10.0;

/// A configuration error; `Display` names the parameter.
#[derive(Clone, Debug, PartialEq)]
pub struct ConfigError {
    pub param: &'static str,
    pub message: String,
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "invalid {}: {}", self.param, self.message)
    }
}
impl std::error::Error for ConfigError {}

fn err(param: &'static str, message: String) -> ConfigError {
    ConfigError { param, message }
}

/// Reference total-travel-time optima (spec section 9): (flow, t_f1, t_f2, t_min, t_auc).
pub const TIMING_TABLE: [(f64, f64, f64, f64, f64); 11] = [
    (50.0, 8.0, 3.0, 3.0, 3.0),
    (100.0, 8.0, 4.0, 3.0, 5.0),
    (150.0, 9.0, 5.0, 4.0, 6.0),
    (200.0, 10.0, 6.0, 3.0, 4.0),
    (250.0, 12.0, 7.0, 5.0, 5.0),
    (300.0, 17.0, 9.0, 6.0, 5.0),
    (350.0, 13.0, 6.0, 8.0, 9.0),
    (400.0, 9.0, 4.0, 10.0, 9.0),
    (450.0, 37.0, 22.0, 2.0, 40.0),
    (500.0, 36.0, 26.0, 1.0, 39.0),
    (550.0, 36.0, 26.0, 2.0, 38.0),
];

/// Shipped defaults of [`ControllerKind::PressurePass`] per flow: (flow, t_min, t_auc, tau); the
/// row of the largest grid flow <= flow applies (flows below 100 use the 50 row).
pub const PRESSURE_PASS_TIMING: [(f64, f64, f64, f64); 11] = [
    (50.0, 2.0, 2.0, 0.8),
    (100.0, 2.0, 2.0, 0.8),
    (150.0, 2.0, 2.0, 0.8),
    (200.0, 2.0, 2.0, 0.8),
    (250.0, 4.0, 4.0, 0.8),
    (300.0, 4.0, 4.0, 0.7),
    (350.0, 4.0, 4.0, 0.8),
    (400.0, 8.0, 9.0, 0.5),
    (450.0, 8.0, 9.0, 0.5),
    (500.0, 8.0, 9.0, 0.5),
    (550.0, 8.0, 9.0, 0.5),
];

/// Shipped (t_min, t_auc, tau) of [`ControllerKind::PressurePass`] for a flow.
pub fn pressure_pass_defaults(flow: f64) -> (f64, f64, f64) {
    let mut row = PRESSURE_PASS_TIMING[0];
    for r in PRESSURE_PASS_TIMING.iter() {
        if flow >= r.0 {
            row = *r;
        }
    }
    (row.1, row.2, row.3)
}

/// Default timing (t_f1, t_f2, t_min, t_auc) for a flow: the row of the largest grid flow <= flow
/// (flows below 100 use the 50 row), as the reference scripts do.
pub fn default_timing(flow: f64) -> (f64, f64, f64, f64) {
    let mut row = TIMING_TABLE[0];
    for r in TIMING_TABLE.iter() {
        if flow >= r.0 {
            row = *r;
        }
    }
    (row.1, row.2, row.3, row.4)
}

/// Timing with defaults resolved.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Timing {
    pub t_f1_s: f64,
    pub t_f2_s: f64,
    pub t_min_s: f64,
    pub t_auc_s: f64,
}

impl SimConfig {
    /// Bid weight of entitlement level `l` (0 for level 0).
    pub fn level_weight(&self, l: u8) -> f64 {
        if l == 0 {
            return 0.0;
        }
        let k = (l as usize - 1).min(self.level_weights.len().saturating_sub(1));
        self.level_weights.get(k).copied().unwrap_or(1.0)
    }

    /// Timing parameters with unset values replaced by the reference optimum for `flow_veh_h`.
    pub fn timing(&self) -> Timing {
        let (f1, f2, mut mn, mut au) = default_timing(self.flow_veh_h);
        if self.controller == ControllerKind::PressurePass {
            (mn, au, _) = pressure_pass_defaults(self.flow_veh_h);
        }
        Timing {
            t_f1_s: self.t_f1_s.unwrap_or(f1),
            t_f2_s: self.t_f2_s.unwrap_or(f2),
            t_min_s: self.t_min_s.unwrap_or(mn),
            t_auc_s: self.t_auc_s.unwrap_or(au),
        }
    }

    /// The metric definitions actually used.
    pub fn effective_metric_defs(&self) -> MetricDefs {
        match (self.metric_defs, self.rules) {
            (MetricDefs::Auto, Rules::Reference) => MetricDefs::Reference,
            (MetricDefs::Auto, Rules::Paper) => MetricDefs::Project,
            (m, _) => m,
        }
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.rows == 0 || self.cols == 0 {
            return Err(err(
                "grid",
                format!(
                    "{}x{} has no intersections; rows and cols must be >= 1",
                    self.rows, self.cols
                ),
            ));
        }
        if self.rows > 200 || self.cols > 200 {
            return Err(err(
                "grid",
                format!("{}x{} is too large (at most 200x200)", self.rows, self.cols),
            ));
        }
        let flow_ok = |f: f64| f.is_finite() && (0.0..=3600.0).contains(&f);
        if !flow_ok(self.flow_veh_h) {
            return Err(err(
                "flow",
                format!(
                    "must be in [0, 3600] veh/h per entrance, got {}",
                    self.flow_veh_h
                ),
            ));
        }
        if let Some(p) = &self.flow_profile {
            if p.is_empty() {
                return Err(err("flow_profile", "must not be empty".into()));
            }
            if let Some(f) = p.iter().find(|f| !flow_ok(**f)) {
                return Err(err(
                    "flow_profile",
                    format!("every flow must be in [0, 3600] veh/h, got {}", f),
                ));
            }
        }
        if let Some(w) = &self.od_weights {
            let n = 2 * (self.rows + self.cols);
            if w.len() != n || w.iter().any(|r| r.len() != n) {
                return Err(err(
                    "od_weights",
                    format!("must be a {}x{} matrix (entrances x exits)", n, n),
                ));
            }
            if w.iter().flatten().any(|x| !x.is_finite() || *x < 0.0) {
                return Err(err("od_weights", "weights must be finite and >= 0".into()));
            }
            if w.iter().any(|r| r.iter().sum::<f64>() <= 0.0) {
                return Err(err(
                    "od_weights",
                    "every entrance needs a positive weight".into(),
                ));
            }
        }
        if !(self.gamma.is_finite() && (0.0..=1.0).contains(&self.gamma)) {
            return Err(err(
                "gamma",
                format!("must be in [0, 1], got {}", self.gamma),
            ));
        }
        if !(self.tau.is_finite() && (0.0..=1.0).contains(&self.tau)) {
            return Err(err("tau", format!("must be in [0, 1], got {}", self.tau)));
        }
        let t = self.timing();
        for (name, v) in [
            ("t_min", t.t_min_s),
            ("t_auc", t.t_auc_s),
            ("t_f1", t.t_f1_s),
            ("t_f2", t.t_f2_s),
        ] {
            if !(v.is_finite() && (1.0..=3600.0).contains(&v)) {
                return Err(err(name, format!("must be in [1, 3600] s, got {}", v)));
            }
        }
        if !(self.warmup_s.is_finite() && (0.0..=1.0e7).contains(&self.warmup_s)) {
            return Err(err(
                "warmup",
                format!("must be >= 0 s, got {}", self.warmup_s),
            ));
        }
        if !(self.duration_s.is_finite() && self.duration_s >= 1.0 && self.duration_s <= 1.0e7) {
            return Err(err(
                "duration",
                format!("must be >= 1 s, got {}", self.duration_s),
            ));
        }
        if !(self.max_red_s.is_finite() && self.max_red_s >= 4.0) {
            return Err(err(
                "max_red",
                format!("must be >= 4 s, got {}", self.max_red_s),
            ));
        }
        if !(self.max_green_ref_s.is_finite() && self.max_green_ref_s >= 1.0) {
            return Err(err(
                "max_green",
                format!("must be >= 1 s, got {}", self.max_green_ref_s),
            ));
        }
        if self.level_weights.is_empty()
            || self
                .level_weights
                .iter()
                .any(|w| !(w.is_finite() && *w >= 0.0))
        {
            return Err(err(
                "level_weights",
                "needs at least one weight, all finite and >= 0".into(),
            ));
        }
        if let Entitlement::Shares(v) = &self.entitlement {
            if v.iter().any(|x| !(x.is_finite() && *x >= 0.0)) || v.iter().sum::<f64>() > 1.0 {
                return Err(err(
                    "level_shares",
                    "shares must be >= 0 and sum to at most 1".into(),
                ));
            }
        }
        if self.preempt_level == Some(0) {
            return Err(err(
                "preempt_level",
                "must be >= 1 (level 0 is not entitled)".into(),
            ));
        }
        if let Some(w) = self.wrong_lane_timeout_s {
            if !(w.is_finite() && w >= 1.0) {
                return Err(err(
                    "wrong_lane_timeout",
                    format!("must be >= 1 s, got {}", w),
                ));
            }
        }
        if !(self.sensor_range_m.is_finite() && self.sensor_range_m > 0.0) {
            return Err(err(
                "sensor_range",
                format!("must be > 0 m, got {}", self.sensor_range_m),
            ));
        }
        Ok(())
    }
}
