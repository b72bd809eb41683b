//! Zone policies: scenario, tau / gamma (or "let the optimizer choose"), city share, peak flow,
//! an optional cap on the non-entitled delay increase, and per-hour demand overrides.

use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use sqlx::{PgConnection, PgPool};

use crate::domain::audit;
use crate::domain::zones::zone_exists;
use crate::domain::{FieldError, ZoneCode};

/// Why a zone policy was not read or written.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error(transparent)]
    Invalid(#[from] FieldError),
    #[error("zone not found")]
    UnknownZone,
    #[error(transparent)]
    Db(#[from] sqlx::Error),
    /// The error of another concept's service (the audit log, zones), kept whole for its own
    /// mapping (`crate::api::problems`).
    #[error(transparent)]
    Upstream(anyhow::Error),
}

impl PolicyError {
    pub(crate) fn upstream(e: impl std::error::Error + Send + Sync + 'static) -> Self {
        PolicyError::Upstream(anyhow::Error::new(e))
    }
}

/// Trips per hour through a 3x3 zone are 12 entrances x flow per entrance.
pub const ENTRANCES_PER_ZONE: f64 = market_sim::day::ENTRANCES_PER_ZONE;

#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema)]
pub struct ZonePolicy {
    pub zone: String,
    /// Urgency scenario 1, 2 or 3 (p = 0.6 / 0.5 / 0.4).
    pub scenario: u8,
    /// Bid weight; null lets the optimizer choose.
    pub tau: Option<f64>,
    /// Share of traffic sold; null lets the optimizer choose (0 sells nothing).
    pub target_gamma: Option<f64>,
    /// Share of the revenue the city keeps; the rest is rebated to non-entitled vehicles.
    pub city_share: f64,
    /// Flow per entrance at the daily peak [veh/h].
    pub peak_flow_veh_h: f64,
    pub max_non_entitled_delay_increase_pct: Option<f64>,
    /// Per-hour overrides of the flow per entrance (24 entries, null = follow the profile).
    pub hourly_flow_veh_h: Option<Vec<Option<f64>>>,
    /// The zone's signal controller: `pressure-pass` (default) or `priority-pass`. Delay tables,
    /// forecasts, pricing runs and the simulated day follow it.
    #[schema(pattern = "^(priority-pass|pressure-pass)$")]
    pub controller: String,
    /// Share of the trips sold as the express tier (level 2) beside the standard share; 0 = no
    /// express tier (the default).
    pub express_share: f64,
    /// Bid weight of the express tier's vehicles (the standard tier's is 1).
    pub express_weight: f64,
    pub updated_at: Option<DateTime<Utc>>,
    /// Percent of the price a verified low-income driver pays less (0 to 100, default 50),
    /// funded by the city's part at settlement.
    #[serde(default = "default_low_income_discount_pct")]
    pub low_income_discount_pct: i16,
}

/// The low-income discount of zones without a policy [%].
pub const DEFAULT_LOW_INCOME_DISCOUNT_PCT: i16 = 50;

fn default_low_income_discount_pct() -> i16 {
    DEFAULT_LOW_INCOME_DISCOUNT_PCT
}

/// The express tier's bid weight when a policy does not give one.
pub const DEFAULT_EXPRESS_WEIGHT: f64 = 2.0;

/// The controller of zones without a choice of their own.
pub const DEFAULT_CONTROLLER: &str = "pressure-pass";

pub use crate::domain::sweeps::controller_kind;

impl ZonePolicy {
    pub fn default_for(zone: &str) -> ZonePolicy {
        ZonePolicy {
            zone: zone.to_string(),
            scenario: 1,
            tau: None,
            target_gamma: None,
            city_share: crate::domain::zones::DEFAULT_CITY_SHARE,
            peak_flow_veh_h: 300.0,
            max_non_entitled_delay_increase_pct: None,
            hourly_flow_veh_h: None,
            controller: DEFAULT_CONTROLLER.into(),
            express_share: 0.0,
            express_weight: DEFAULT_EXPRESS_WEIGHT,
            updated_at: None,
            low_income_discount_pct: DEFAULT_LOW_INCOME_DISCOUNT_PCT,
        }
    }

    /// Flow per entrance for each hour of the day.
    pub fn hourly_flows(&self) -> [f64; 24] {
        let mut f =
            market_sim::day::hourly_flows(&market_sim::day::demand_profile(), self.peak_flow_veh_h);
        if let Some(o) = &self.hourly_flow_veh_h {
            for (h, v) in o.iter().enumerate().take(24) {
                if let Some(v) = v {
                    f[h] = *v;
                }
            }
        }
        f
    }

    pub fn market_policy(&self) -> market_sim::Policy {
        market_sim::Policy {
            scenario: market_sim::Scenario::from_number(self.scenario)
                .unwrap_or(market_sim::Scenario::S1),
            tau: self.tau,
            target_gamma: self.target_gamma,
            city_share: self.city_share,
            max_non_entitled_delay_increase_pct: self.max_non_entitled_delay_increase_pct,
            ..market_sim::Policy::default()
        }
    }
}

#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PolicyUpsert {
    /// 1, 2 or 3.
    #[schema(minimum = 1, maximum = 3)]
    pub scenario: u8,
    /// 0 to 1, or null to optimize.
    #[schema(minimum = 0, maximum = 1)]
    pub tau: Option<f64>,
    /// At least 0 and below 1, or null to optimize; with an express tier, `target_gamma +
    /// express_share` stays below 0.95.
    #[schema(minimum = 0, exclusive_maximum = 1)]
    pub target_gamma: Option<f64>,
    #[schema(minimum = 0, maximum = 1)]
    pub city_share: f64,
    /// Above 0, at most 2000 vehicles per hour and entrance.
    #[schema(exclusive_minimum = 0, maximum = 2000)]
    pub peak_flow_veh_h: f64,
    /// 0 to 1000 %.
    #[serde(default)]
    #[schema(minimum = 0, maximum = 1000)]
    pub max_non_entitled_delay_increase_pct: Option<f64>,
    /// 24 hourly flows, each 0 to 2000 (null entries follow the profile).
    #[serde(default)]
    #[schema(min_items = 24, max_items = 24)]
    pub hourly_flow_veh_h: Option<Vec<Option<f64>>>,
    /// `pressure-pass` or `priority-pass`; omitted: unchanged (new policies: pressure-pass).
    #[serde(default)]
    #[schema(pattern = "^(priority-pass|pressure-pass)$")]
    pub controller: Option<String>,
    /// Express tier (level 2) share, 0 to 0.4 (0 = none); omitted: unchanged (new policies: 0).
    #[serde(default)]
    #[schema(minimum = 0, maximum = 0.4)]
    pub express_share: Option<f64>,
    /// Express tier bid weight, 1 to 10; omitted: unchanged (new policies: 2).
    #[serde(default)]
    #[schema(minimum = 1, maximum = 10)]
    pub express_weight: Option<f64>,
    /// 0 to 100; omitted: unchanged (new policies: 50).
    #[serde(default)]
    #[schema(minimum = 0, maximum = 100)]
    pub low_income_discount_pct: Option<i16>,
}

/// Check every field of a policy; the first bad one (in the order of the fields) is refused.
pub fn validate(req: &PolicyUpsert) -> Result<(), FieldError> {
    validate_market(req)?;
    validate_tiers(req)?;
    validate_hourly(req)
}

/// The market's fields: scenario, tau, target gamma, city share, peak flow and the delay cap.
fn validate_market(req: &PolicyUpsert) -> Result<(), FieldError> {
    let unit = |v: f64| v.is_finite() && (0.0..=1.0).contains(&v);
    if !(1..=3).contains(&req.scenario) {
        return Err(FieldError::new("scenario", "scenario is 1, 2 or 3"));
    }
    if let Some(t) = req.tau {
        if !unit(t) {
            return Err(FieldError::new(
                "tau",
                "tau is between 0 and 1 (or null to optimize)",
            ));
        }
    }
    if let Some(g) = req.target_gamma {
        if !(g.is_finite() && (0.0..1.0).contains(&g)) {
            return Err(FieldError::new(
                "target_gamma",
                "target_gamma is at least 0 and below 1 (or null to optimize)",
            ));
        }
    }
    if !unit(req.city_share) {
        return Err(FieldError::new(
            "city_share",
            "city_share is between 0 and 1",
        ));
    }
    if !(req.peak_flow_veh_h.is_finite()
        && req.peak_flow_veh_h > 0.0
        && req.peak_flow_veh_h <= 2000.0)
    {
        return Err(FieldError::new(
            "peak_flow_veh_h",
            "peak_flow_veh_h is above 0 and at most 2000 vehicles per hour and entrance",
        ));
    }
    if let Some(c) = req.max_non_entitled_delay_increase_pct {
        if !(c.is_finite() && (0.0..=1000.0).contains(&c)) {
            return Err(FieldError::new(
                "max_non_entitled_delay_increase_pct",
                "the cap is 0 to 1000 %",
            ));
        }
    }
    Ok(())
}

/// The controller, the express tier and the low-income discount.
fn validate_tiers(req: &PolicyUpsert) -> Result<(), FieldError> {
    if let Some(c) = &req.controller {
        if !matches!(c.as_str(), "priority-pass" | "pressure-pass") {
            return Err(FieldError::new(
                "controller",
                "controller is pressure-pass or priority-pass",
            ));
        }
    }
    if let Some(x) = req.express_share {
        if !(x.is_finite() && (0.0..=0.4).contains(&x)) {
            return Err(FieldError::new(
                "express_share",
                "express_share is 0 (no express tier) to 0.4",
            ));
        }
        if x > 0.0 && req.target_gamma.is_some_and(|g| g + x >= 0.95) {
            return Err(FieldError::new(
                "express_share",
                "target_gamma + express_share must stay below 0.95",
            ));
        }
    }
    if let Some(w) = req.express_weight {
        if !(w.is_finite() && (1.0..=10.0).contains(&w)) {
            return Err(FieldError::new(
                "express_weight",
                "express_weight is 1 to 10 (the standard tier's is 1)",
            ));
        }
    }
    if let Some(p) = req.low_income_discount_pct {
        if !(0..=100).contains(&p) {
            return Err(FieldError::new(
                "low_income_discount_pct",
                "low_income_discount_pct is 0 to 100",
            ));
        }
    }
    Ok(())
}

/// The 24 hourly flow overrides.
fn validate_hourly(req: &PolicyUpsert) -> Result<(), FieldError> {
    if let Some(h) = &req.hourly_flow_veh_h {
        if h.len() != 24 {
            return Err(FieldError::new(
                "hourly_flow_veh_h",
                "give 24 hourly flows (null entries follow the profile)",
            ));
        }
        for (i, v) in h.iter().enumerate() {
            if let Some(v) = v {
                if !(v.is_finite() && *v >= 0.0 && *v <= 2000.0) {
                    return Err(FieldError::new(
                        format!("hourly_flow_veh_h[{i}]"),
                        "a flow is 0 to 2000 vehicles per hour and entrance",
                    ));
                }
            }
        }
    }
    Ok(())
}

/// A row of `zone_policies`, as `load` reads it.
#[derive(sqlx::FromRow)]
struct PolicyRow {
    scenario: i16,
    tau: Option<f64>,
    target_gamma: Option<f64>,
    city_share: f64,
    peak_flow_veh_h: f64,
    max_non_entitled_delay_increase_pct: Option<f64>,
    hourly_flow_veh_h: Option<Vec<Option<f64>>>,
    controller: String,
    express_share: f64,
    express_weight: f64,
    updated_at: DateTime<Utc>,
    low_income_discount_pct: i16,
}

/// The policy of `zone` (its defaults when it has none).
pub async fn load(conn: &mut PgConnection, zone: &str) -> Result<ZonePolicy, sqlx::Error> {
    let r = sqlx::query_as::<_, PolicyRow>("SELECT * FROM zone_policies WHERE zone = $1")
        .bind(zone)
        .fetch_optional(&mut *conn)
        .await?;
    Ok(match r {
        None => ZonePolicy::default_for(zone),
        Some(r) => ZonePolicy {
            zone: zone.to_string(),
            scenario: r.scenario as u8,
            tau: r.tau,
            target_gamma: r.target_gamma,
            city_share: r.city_share,
            peak_flow_veh_h: r.peak_flow_veh_h,
            max_non_entitled_delay_increase_pct: r.max_non_entitled_delay_increase_pct,
            hourly_flow_veh_h: r.hourly_flow_veh_h,
            controller: r.controller,
            express_share: r.express_share,
            express_weight: r.express_weight,
            updated_at: Some(r.updated_at),
            low_income_discount_pct: r.low_income_discount_pct,
        },
    })
}

/// The policy of a known zone.
pub async fn get(pool: &PgPool, zone: &ZoneCode) -> Result<ZonePolicy, PolicyError> {
    let mut conn = pool.acquire().await?;
    if !zone_exists(&mut conn, zone)
        .await
        .map_err(PolicyError::upstream)?
    {
        return Err(PolicyError::UnknownZone);
    }
    Ok(load(&mut conn, zone.as_str()).await?)
}

/// Write a policy (validated) and audit it (at `now`).
pub async fn save(
    pool: &PgPool,
    now: DateTime<Utc>,
    actor: &crate::domain::auth::CurrentUser,
    zone: &ZoneCode,
    req: &PolicyUpsert,
) -> Result<ZonePolicy, PolicyError> {
    validate(req)?;
    let mut tx = pool.begin().await?;
    if !zone_exists(&mut tx, zone)
        .await
        .map_err(PolicyError::upstream)?
    {
        return Err(PolicyError::UnknownZone);
    }
    sqlx::query(
        "INSERT INTO zone_policies (zone, scenario, tau, target_gamma, city_share, peak_flow_veh_h, max_non_entitled_delay_increase_pct, hourly_flow_veh_h, updated_at, controller, express_share, express_weight, low_income_discount_pct)
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, COALESCE($10, 'pressure-pass'), COALESCE($11, 0), COALESCE($12, 2), COALESCE($13, 50))
         ON CONFLICT (zone) DO UPDATE SET scenario = EXCLUDED.scenario, tau = EXCLUDED.tau, target_gamma = EXCLUDED.target_gamma, city_share = EXCLUDED.city_share,
           peak_flow_veh_h = EXCLUDED.peak_flow_veh_h, max_non_entitled_delay_increase_pct = EXCLUDED.max_non_entitled_delay_increase_pct,
           hourly_flow_veh_h = EXCLUDED.hourly_flow_veh_h, updated_at = EXCLUDED.updated_at,
           controller = COALESCE($10, zone_policies.controller),
           express_share = COALESCE($11, zone_policies.express_share), express_weight = COALESCE($12, zone_policies.express_weight),
           low_income_discount_pct = COALESCE($13, zone_policies.low_income_discount_pct)",
    )
    .bind(zone.as_str())
    .bind(req.scenario as i16)
    .bind(req.tau)
    .bind(req.target_gamma)
    .bind(req.city_share)
    .bind(req.peak_flow_veh_h)
    .bind(req.max_non_entitled_delay_increase_pct)
    .bind(&req.hourly_flow_veh_h)
    .bind(now)
    .bind(&req.controller)
    .bind(req.express_share)
    .bind(req.express_weight)
    .bind(req.low_income_discount_pct)
    .execute(&mut *tx)
    .await?;
    audit::record(&mut tx, actor, "policy.set", zone.as_str(), serde_json::json!({
        "scenario": req.scenario, "tau": req.tau, "target_gamma": req.target_gamma, "city_share": req.city_share,
        "peak_flow_veh_h": req.peak_flow_veh_h, "max_non_entitled_delay_increase_pct": req.max_non_entitled_delay_increase_pct,
        "hourly_flow_veh_h": req.hourly_flow_veh_h, "controller": req.controller,
        "express_share": req.express_share, "express_weight": req.express_weight,
        "low_income_discount_pct": req.low_income_discount_pct}), now).await.map_err(PolicyError::upstream)?;
    let p = load(&mut tx, zone.as_str()).await?;
    tx.commit().await?;
    Ok(p)
}
