//! City pages on the pricing core: zone policies, pricing runs (price bar chart, table, publish),
//! the market of one zone-hour (demand curve, gamma x tau benefit heatmap), settlements and the
//! payout report (finance and admins) with its CSV download.

use askama::Template;
use axum::extract::{Path, Query, State};
use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use chrono::{DateTime, Duration, NaiveDate, Utc};
use serde::Deserialize;
use uuid::Uuid;

use super::driver::{day_label, hour_range, stamp};
use super::page::{
    capitalize, money, render, render_status, see_other, AdminPage, CsrfForm, FinancePage,
    FormError, Layout, PageError, PageResult,
};
use super::svg::{self, Bar, BarChart, Heatmap, LineChart, Series};
use crate::api::error::AppError;
use crate::domain::pricing::{self, PricingRun, RunSlot};
use crate::domain::{parse_date, SlotStart, ZoneCode};
use crate::infra::city_clock::CityTz;
use crate::state::AppState;

fn usd(v: f64) -> String {
    format!("${v:.2}")
}

// ---------------------------------------------------------------- charts (pure, unit-tested)

/// Price per hour of one zone of a run: one bar per hour (24 for a full day).
pub fn price_chart(tz: &CityTz, id: &str, title: &str, slots: &[&RunSlot]) -> String {
    let bars = slots
        .iter()
        .map(|s| Bar {
            label: tz.hour_label(s.start),
            value: s.price_cents as f64 / 100.0,
            back: None,
            title: format!(
                "{}: {} (gamma {:.2}, tau {:.2}, capacity {})",
                hour_range(tz, s.start),
                money(s.price_cents),
                s.gamma,
                s.tau,
                s.capacity
            ),
        })
        .collect();
    svg::bar_chart(&BarChart {
        id,
        title,
        y_label: "price per hour (USD)",
        x_label: &local_hours_label(tz),
        bars,
        y_fmt: &usd,
        legend: None,
    })
}

/// Vehicles expected on the road (trips per hour) and passes on sale, over the day.
/// The x axis of the charts over a day: the city's local hours.
pub fn local_hours_label(tz: &CityTz) -> String {
    format!("local hour of day ({})", tz.name())
}

pub fn road_chart(tz: &CityTz, id: &str, title: &str, slots: &[&RunSlot]) -> String {
    // x is the slot's place in the local day (a day has 23, 24 or 25 hours), labelled with
    // its local hour.
    let labels: Vec<String> = slots.iter().map(|s| tz.clock_time(s.start)).collect();
    let index: std::collections::HashMap<_, _> = slots
        .iter()
        .enumerate()
        .map(|(i, s)| (s.start, i as f64))
        .collect();
    let hour = |s: &RunSlot| index[&s.start];
    let series = vec![
        Series {
            name: "vehicles expected (trips/h)".into(),
            color: "#1849a9",
            dashed: false,
            points: slots.iter().map(|s| (hour(s), s.trips_per_h)).collect(),
        },
        Series {
            name: "passes on sale (capacity)".into(),
            color: "#b54708",
            dashed: true,
            points: slots.iter().map(|s| (hour(s), s.capacity as f64)).collect(),
        },
    ];
    let hf = |h: f64| {
        labels
            .get(h.round().max(0.0) as usize)
            .cloned()
            .unwrap_or_default()
    };
    svg::line_chart(&LineChart {
        id,
        title,
        x_label: &local_hours_label(tz),
        y_label: "vehicles per hour",
        series,
        x_fmt: &hf,
        y_fmt: &svg::tick_label,
        marker: None,
        x_range: Some((0.0, (slots.len().max(2) - 1) as f64)),
    })
}

/// Share buying at `price` on a piecewise-linear demand curve (sorted by price).
pub fn share_at(curve: &[(f64, f64)], price: f64) -> f64 {
    match curve.iter().position(|p| p.0 >= price) {
        None => curve.last().map(|p| p.1).unwrap_or(0.0),
        Some(0) => curve[0].1,
        Some(i) => {
            let (a, b) = (curve[i - 1], curve[i]);
            if b.0 > a.0 {
                a.1 + (b.1 - a.1) * (price - a.0) / (b.0 - a.0)
            } else {
                b.1
            }
        }
    }
}

pub fn demand_chart(id: &str, title: &str, curve: &[(f64, f64)], chosen_price: f64) -> String {
    let s = Series {
        name: "share of trips buying".into(),
        color: "#3538cd",
        dashed: false,
        points: curve.to_vec(),
    };
    let pct = |v: f64| format!("{:.0} %", v * 100.0);
    let marker = (chosen_price > 0.0).then(|| {
        (
            chosen_price,
            share_at(curve, chosen_price),
            format!(
                "chosen {} → {}",
                usd(chosen_price),
                pct(share_at(curve, chosen_price))
            ),
        )
    });
    // Show the part of the curve where anything happens: up to where under 1 % still buy (and
    // at least twice the chosen price).
    let x_max = curve
        .iter()
        .find(|p| p.1 < 0.01)
        .map(|p| p.0)
        .unwrap_or(f64::INFINITY)
        .max(chosen_price * 2.0);
    let x_range = curve
        .first()
        .filter(|_| x_max.is_finite())
        .map(|p| (p.0, x_max));
    let s = Series {
        points: s
            .points
            .into_iter()
            .filter(|p| p.0 <= x_max + 1e-9)
            .collect(),
        ..s
    };
    svg::line_chart(&LineChart {
        id,
        title,
        x_label: "price per hour (USD)",
        y_label: "share buying",
        series: vec![s],
        x_fmt: &usd,
        y_fmt: &pct,
        marker,
        x_range,
    })
}

fn nearest(v: &[f64], x: f64) -> Option<usize> {
    v.iter()
        .enumerate()
        .min_by(|a, b| (a.1 - x).abs().total_cmp(&(b.1 - x).abs()))
        .map(|(i, _)| i)
}

/// The benefit grid as `z[tau][gamma]` (NaN where infeasible or missing).
pub fn benefit_matrix(
    gammas: &[f64],
    taus: &[f64],
    grid: &[market_sim::GridCell],
) -> Vec<Vec<f64>> {
    let mut z = vec![vec![f64::NAN; gammas.len()]; taus.len()];
    for c in grid {
        if let (Some(xi), Some(yi)) = (nearest(gammas, c.gamma), nearest(taus, c.tau)) {
            if (gammas[xi] - c.gamma).abs() < 1e-9 && (taus[yi] - c.tau).abs() < 1e-9 {
                z[yi][xi] = if c.feasible && c.benefit_usd_per_h.is_finite() {
                    c.benefit_usd_per_h
                } else {
                    f64::NAN
                };
            }
        }
    }
    z
}

pub fn benefit_heatmap(
    id: &str,
    title: &str,
    gammas: &[f64],
    taus: &[f64],
    grid: &[market_sim::GridCell],
    chosen: (f64, f64),
) -> String {
    let z = benefit_matrix(gammas, taus, grid);
    let mark = match (nearest(gammas, chosen.0), nearest(taus, chosen.1)) {
        (Some(x), Some(y)) if chosen.0 > 0.0 => Some((x, y)),
        _ => None,
    };
    let f2 = |v: f64| format!("{v:.2}");
    let money_h = |v: f64| format!("${v:.0}/h");
    svg::heatmap(&Heatmap {
        id,
        title,
        x_label: "gamma (share sold)",
        y_label: "tau (bid weight)",
        xs: gammas.to_vec(),
        ys: taus.to_vec(),
        z,
        mark,
        x_fmt: &f2,
        y_fmt: &f2,
        z_fmt: &money_h,
    })
}

// ---------------------------------------------------------------- pricing runs

pub struct RunRow {
    pub id: String,
    pub date: String,
    pub status: String,
    pub zones: String,
    pub created: String,
}

#[derive(Template)]
#[template(path = "admin/pricing.html")]
struct PricingIndex {
    l: Layout,
    date: String,
    runs: Vec<RunRow>,
    error: FormError,
}

async fn render_pricing_index(
    state: &AppState,
    u: &crate::domain::auth::CurrentUser,
    date: String,
    error: FormError,
    status: StatusCode,
) -> PageResult {
    let runs = pricing::list_runs(&state.pool, None)
        .await
        .map_err(AppError::from)?
        .into_iter()
        .map(|r| RunRow {
            id: r.id.to_string(),
            date: r.date.to_string(),
            status: r.status.to_string(),
            zones: r.zones.join(", "),
            created: stamp(&state.config.city_tz, r.created_at),
        })
        .collect();
    render_status(
        status,
        &PricingIndex {
            l: Layout::new(Some(u), "pricing"),
            date,
            runs,
            error,
        },
    )
}

pub async fn pricing_index(State(state): State<AppState>, AdminPage(u): AdminPage) -> PageResult {
    let tomorrow = super::driver::today(&state) + Duration::days(1);
    render_pricing_index(
        &state,
        &u,
        tomorrow.to_string(),
        FormError::default(),
        StatusCode::OK,
    )
    .await
}

#[derive(Deserialize)]
pub struct RunForm {
    #[serde(default)]
    date: String,
}

pub async fn post_run(
    State(state): State<AppState>,
    AdminPage(u): AdminPage,
    CsrfForm(f): CsrfForm<RunForm>,
) -> PageResult {
    match crate::domain::pricing::create_run(
        &state.pool,
        &state.delay_cache,
        state.clock.now(),
        &state.config,
        Some(&u),
        &f.date,
        None,
    )
    .await
    .map_err(AppError::from)
    {
        Ok(run) => Ok(see_other(&format!("/admin/pricing/{}", run.id))),
        Err(e @ (AppError::Invalid { .. } | AppError::Conflict { .. } | AppError::NotFound(_))) => {
            let mut fe = FormError::from_app(&e);
            fe.field = "date".into();
            render_pricing_index(
                &state,
                &u,
                f.date.clone(),
                fe,
                StatusCode::UNPROCESSABLE_ENTITY,
            )
            .await
        }
        Err(e) => Err(e.into()),
    }
}

pub struct RunSlotRow {
    pub hours: String,
    pub start: String,
    pub flow: String,
    pub trips: String,
    pub gamma: String,
    pub tau: String,
    pub price: String,
    pub capacity: i32,
    pub revenue: String,
    pub welfare: String,
    pub rebate: String,
    pub delays: String,
    pub feasible: bool,
}

#[derive(Template)]
#[template(path = "admin/run.html")]
struct RunPage {
    l: Layout,
    run_id: String,
    date: String,
    day: String,
    status: String,
    draft: bool,
    zone: String,
    zones: Vec<String>,
    price_svg: String,
    road_svg: String,
    rows: Vec<RunSlotRow>,
    zone_totals: (String, i64, String, String),
    totals: (String, i64, String, String),
    compute_ms: String,
    provenance: String,
    /// The population's wage law, as recorded by the run.
    wages: String,
    /// The signal controller of the shown zone, as recorded by the run.
    controller: String,
    published_at: String,
    error: FormError,
}

#[derive(Deserialize, Default)]
pub struct RunQuery {
    zone: Option<String>,
    msg: Option<String>,
}

fn run_rows(tz: &CityTz, slots: &[&RunSlot]) -> Vec<RunSlotRow> {
    slots
        .iter()
        .map(|s| RunSlotRow {
            hours: hour_range(tz, s.start),
            start: s.start.format("%Y-%m-%dT%H:%M:%SZ").to_string(),
            flow: format!("{:.0}", s.flow_veh_h),
            trips: format!("{:.0}", s.trips_per_h),
            gamma: format!("{:.2}", s.gamma),
            tau: format!("{:.2}", s.tau),
            price: match s
                .tiers
                .iter()
                .find(|t| t.level == crate::domain::tiers::EXPRESS)
            {
                Some(x) => format!(
                    "{} · express {} × {}",
                    money(s.price_cents),
                    money(x.price_cents),
                    x.capacity
                ),
                None => money(s.price_cents),
            },
            capacity: s.capacity,
            revenue: money(s.expected_revenue_cents),
            welfare: usd(s.welfare_usd_per_h),
            rebate: money(s.rebate_cents_per_non_buyer),
            delays: format!(
                "{:.0} / {:.0} / {:.0}; all vehicles {:.0} vs {:.0}",
                s.d_pp_s_per_km,
                s.d_npp_s_per_km,
                s.d_benchmark_s_per_km,
                s.gamma * s.d_pp_s_per_km + (1.0 - s.gamma) * s.d_npp_s_per_km,
                s.d_benchmark_s_per_km
            ),
            feasible: s.feasible,
        })
        .collect()
}

async fn render_run(
    state: &AppState,
    u: &crate::domain::auth::CurrentUser,
    id: Uuid,
    zone: Option<String>,
    flash: Option<String>,
    error: FormError,
    status: StatusCode,
) -> PageResult {
    let run: PricingRun = match pricing::load_run(&state.pool, id)
        .await
        .map_err(AppError::from)
    {
        Ok(r) => r,
        Err(AppError::NotFound(_)) => return Err(PageError::not_found("pricing run").for_user(u)),
        Err(e) => return Err(e.into()),
    };
    let zone = zone
        .map(|z| z.trim().to_ascii_uppercase())
        .filter(|z| run.zones.contains(z))
        .or_else(|| run.zones.first().cloned())
        .unwrap_or_default();
    let slots: Vec<&RunSlot> = run.slots.iter().filter(|s| s.zone == zone).collect();
    let day = day_label(run.date);
    let tz = state.config.city_tz;
    let price_svg = price_chart(
        &tz,
        "price-chart",
        &format!("Price per hour, zone {zone}, {day}"),
        &slots,
    );
    let road_svg = road_chart(
        &tz,
        "road-chart",
        &format!("Vehicles expected on the road and passes on sale, zone {zone}, {day}"),
        &slots,
    );
    let zt = (
        money(slots.iter().map(|s| s.expected_revenue_cents).sum()),
        slots.iter().map(|s| s.capacity as i64).sum(),
        usd(slots.iter().map(|s| s.welfare_usd_per_h).sum()),
        format!("{:.0}", slots.iter().map(|s| s.trips_per_h).sum::<f64>()),
    );
    let t = &run.totals;
    let page = RunPage {
        l: Layout::new(Some(u), "pricing").flash(flash),
        run_id: run.id.to_string(),
        date: run.date.to_string(),
        day,
        status: run.status.to_string(),
        draft: run.status == crate::domain::RunStatus::Draft,
        zones: run.zones.clone(),
        price_svg,
        road_svg,
        rows: run_rows(&tz, &slots),
        zone_totals: zt,
        totals: (
            money(t.expected_revenue_cents),
            t.capacity,
            usd(t.welfare_usd_per_day),
            format!("{:.0}", t.trips),
        ),
        compute_ms: format!("{:.0}", run.compute_ms),
        provenance: serde_json::to_string_pretty(&run.provenance).unwrap_or_default(),
        controller: match run.provenance["controllers"][&zone].as_str() {
            Some("pressure-pass") => "Pressure-Pass".into(),
            Some("priority-pass") | None => "Priority Pass".into(),
            Some(other) => other.to_string(),
        },
        wages: match run.provenance["population"]["wages"].as_str() {
            Some("nyc") => "New York wages (BLS OEWS May 2025)".into(),
            Some("reference") => "the research's US household incomes".into(),
            Some(other) => other.to_string(),
            None => "the research's US household incomes (runs before the NYC wage law)".into(),
        },
        published_at: run
            .published_at
            .map(|t| stamp(&state.config.city_tz, t))
            .unwrap_or_default(),
        zone,
        error,
    };
    render_status(status, &page)
}

pub async fn run_page(
    State(state): State<AppState>,
    AdminPage(u): AdminPage,
    Path(id): Path<String>,
    Query(q): Query<RunQuery>,
) -> PageResult {
    let id = Uuid::parse_str(&id).map_err(|_| PageError::not_found("pricing run").for_user(&u))?;
    let flash = (q.msg.as_deref() == Some("published"))
        .then(|| "Published: these prices are on sale now.".to_string());
    render_run(
        &state,
        &u,
        id,
        q.zone,
        flash,
        FormError::default(),
        StatusCode::OK,
    )
    .await
}

#[derive(Deserialize)]
pub struct PublishForm {
    #[serde(default)]
    zone: String,
}

pub async fn publish(
    State(state): State<AppState>,
    AdminPage(u): AdminPage,
    Path(id): Path<String>,
    CsrfForm(f): CsrfForm<PublishForm>,
) -> PageResult {
    let id = Uuid::parse_str(&id).map_err(|_| PageError::not_found("pricing run").for_user(&u))?;
    match crate::domain::pricing::publish(
        &state.pool,
        &state.feed_cache,
        state.clock.now(),
        Some(&u),
        id,
    )
    .await
    .map_err(AppError::from)
    {
        Ok(_) => Ok(see_other(&format!(
            "/admin/pricing/{id}?zone={}&msg=published",
            f.zone
        ))),
        Err(e @ (AppError::Invalid { .. } | AppError::Conflict { .. })) => {
            render_run(
                &state,
                &u,
                id,
                Some(f.zone),
                None,
                FormError::from_app(&e),
                e.status(),
            )
            .await
        }
        Err(e) => Err(e.into()),
    }
}

// ---------------------------------------------------------------- market of a zone-hour

#[derive(Template)]
#[template(path = "admin/market.html")]
struct MarketPage {
    l: Layout,
    zone: String,
    when: String,
    demand_svg: String,
    heatmap_svg: String,
    chosen: (String, String, String, String),
    flow: String,
    trips: String,
    curve: Vec<(String, String)>,
    gammas: Vec<String>,
    matrix: Vec<(String, Vec<String>)>,
    back: String,
}

#[derive(Deserialize, Default)]
pub struct MarketQuery {
    start: Option<String>,
    run: Option<String>,
}

pub async fn market(
    State(state): State<AppState>,
    AdminPage(u): AdminPage,
    Path(code): Path<String>,
    Query(q): Query<MarketQuery>,
) -> PageResult {
    let zone = ZoneCode::parse(&code).map_err(|_| PageError::not_found("zone").for_user(&u))?;
    let Some(start) = q.start.as_deref().and_then(|s| SlotStart::parse(s).ok()) else {
        return Err(PageError::new(
            StatusCode::BAD_REQUEST,
            "Which hour?",
            "Open this page from a pricing run's table (it needs a zone and an hour).",
        )
        .for_user(&u));
    };
    let m = match pricing::market_view(
        &state.pool,
        &state.delay_cache,
        state.clock.now(),
        &state.config,
        &zone,
        start,
    )
    .await
    .map_err(AppError::from)
    {
        Ok(m) => m,
        Err(AppError::NotFound(_)) => return Err(PageError::not_found("zone").for_user(&u)),
        Err(e) => return Err(PageError::from(e).for_user(&u)),
    };
    let when = state.config.city_tz.when(start.at());
    let demand_svg = demand_chart(
        "demand-chart",
        &format!("Demand curve, zone {} {}", m.zone, when),
        &m.demand_curve,
        m.chosen_price_usd,
    );
    let heatmap_svg = benefit_heatmap(
        "benefit-heatmap",
        &format!(
            "Benefit per hour over gamma and tau, zone {} {}",
            m.zone, when
        ),
        &m.gammas,
        &m.taus,
        &m.grid,
        (m.chosen_gamma, m.chosen_tau),
    );
    let z = benefit_matrix(&m.gammas, &m.taus, &m.grid);
    let matrix = m
        .taus
        .iter()
        .zip(z.iter())
        .map(|(t, row)| {
            (
                format!("{t:.2}"),
                row.iter()
                    .map(|v| {
                        if v.is_finite() {
                            format!("{v:.0}")
                        } else {
                            "—".into()
                        }
                    })
                    .collect(),
            )
        })
        .collect();
    let pct = |v: f64| format!("{:.1} %", v * 100.0);
    let back = match q.run.as_deref().and_then(|r| Uuid::parse_str(r).ok()) {
        Some(r) => format!("/admin/pricing/{r}?zone={}", m.zone),
        None => "/admin/pricing".into(),
    };
    let page = MarketPage {
        l: Layout::new(Some(&u), "pricing"),
        zone: m.zone.clone(),
        when,
        demand_svg,
        heatmap_svg,
        chosen: (
            format!("{:.2}", m.chosen_gamma),
            format!("{:.2}", m.chosen_tau),
            usd(m.chosen_price_usd),
            pct(share_at(&m.demand_curve, m.chosen_price_usd)),
        ),
        flow: format!("{:.0}", m.flow_veh_h),
        trips: format!("{:.0}", m.trips_per_h),
        curve: m
            .demand_curve
            .iter()
            .step_by(4)
            .map(|(p, s)| (usd(*p), pct(*s)))
            .collect(),
        gammas: m.gammas.iter().map(|g| format!("{g:.2}")).collect(),
        matrix,
        back,
    };
    render(&page)
}

// ---------------------------------------------------------------- zone policy

#[derive(Deserialize)]
pub struct PolicyForm {
    #[serde(default)]
    scenario: String,
    #[serde(default)]
    tau: String,
    #[serde(default)]
    target_gamma: String,
    #[serde(default)]
    city_share: String,
    #[serde(default)]
    peak_flow_veh_h: String,
    #[serde(default)]
    max_increase: String,
    #[serde(default)]
    controller: String,
    #[serde(default)]
    express_share: String,
    #[serde(default)]
    express_weight: String,
    #[serde(default)]
    low_income_discount_pct: String,
}

fn opt_num(raw: &str, field: &str) -> Result<Option<f64>, FormError> {
    let t = raw.trim();
    if t.is_empty() || t.eq_ignore_ascii_case("auto") {
        return Ok(None);
    }
    t.parse::<f64>().map(Some).map_err(|_| {
        FormError::msg(
            format!(
                "{} is a number (or empty for automatic).",
                field.replace('_', " ")
            ),
            field,
        )
    })
}

fn num(raw: &str, field: &str) -> Result<f64, FormError> {
    raw.trim()
        .parse::<f64>()
        .map_err(|_| FormError::msg(format!("{} is a number.", field.replace('_', " ")), field))
}

pub async fn save_policy(
    State(state): State<AppState>,
    AdminPage(u): AdminPage,
    Path(code): Path<String>,
    CsrfForm(f): CsrfForm<PolicyForm>,
) -> PageResult {
    let zone = ZoneCode::parse(&code).map_err(|_| PageError::not_found("zone").for_user(&u))?;
    let parsed = (|| -> Result<crate::domain::policy::PolicyUpsert, FormError> {
        Ok(crate::domain::policy::PolicyUpsert {
            scenario: f
                .scenario
                .trim()
                .parse::<u8>()
                .map_err(|_| FormError::msg("Choose a scenario.", "scenario"))?,
            tau: opt_num(&f.tau, "tau")?,
            target_gamma: opt_num(&f.target_gamma, "target_gamma")?,
            city_share: num(&f.city_share, "city_share")?,
            peak_flow_veh_h: num(&f.peak_flow_veh_h, "peak_flow_veh_h")?,
            max_non_entitled_delay_increase_pct: opt_num(
                &f.max_increase,
                "max_non_entitled_delay_increase_pct",
            )?,
            hourly_flow_veh_h: None,
            controller: Some(f.controller.trim())
                .filter(|c| !c.is_empty())
                .map(str::to_string),
            express_share: opt_num(&f.express_share, "express_share")?,
            express_weight: opt_num(&f.express_weight, "express_weight")?,
            low_income_discount_pct: match f.low_income_discount_pct.trim() {
                "" => None,
                t => Some(t.parse::<i16>().map_err(|_| {
                    FormError::msg(
                        "The low-income discount is a whole percent, 0 to 100.",
                        "low_income_discount_pct",
                    )
                })?),
            },
        })
    })();
    let result = match parsed {
        Ok(req) => crate::domain::policy::save(&state.pool, state.clock.now(), &u, &zone, &req)
            .await
            .map_err(AppError::from)
            .map_err(|e| match e {
                e @ (AppError::Invalid { .. } | AppError::Conflict { .. }) => {
                    Ok(FormError::from_app(&e))
                }
                e => Err(e),
            }),
        Err(fe) => Err(Ok(fe)),
    };
    match result {
        Ok(_) => Ok(see_other(&format!("/admin/zones/{zone}?msg=policy-saved"))),
        Err(Ok(fe)) => {
            let msg = format!(
                "The policy was not saved: {}",
                fe.message.trim_end_matches('.')
            );
            Ok(see_other(&format!(
                "/admin/zones/{zone}?policy_error={}&field={}",
                form_urlencoded::byte_serialize(msg.as_bytes()).collect::<String>(),
                fe.field
            )))
        }
        Err(Err(e)) => Err(e.into()),
    }
}

/// The policy form's current values: (scenario, tau, gamma, city share, peak flow, max increase,
/// updated, controller, express share, express weight).
pub type PolicyValues = (
    u8,
    String,
    String,
    String,
    String,
    String,
    String,
    String,
    String,
    String,
    String,
);

/// The policy form's current values (see [`PolicyValues`]).
pub async fn policy_values(state: &AppState, zone: &str) -> Result<PolicyValues, AppError> {
    let mut conn = state.pool.acquire().await?;
    let p = crate::domain::policy::load(&mut conn, zone).await?;
    let o = |v: Option<f64>| v.map(|x| format!("{x}")).unwrap_or_default();
    Ok((
        p.scenario,
        o(p.tau),
        o(p.target_gamma),
        format!("{}", p.city_share),
        format!("{}", p.peak_flow_veh_h),
        o(p.max_non_entitled_delay_increase_pct),
        p.updated_at
            .map(|t| stamp(&state.config.city_tz, t))
            .unwrap_or_else(|| "never (defaults)".into()),
        p.controller,
        format!("{}", p.express_share),
        format!("{}", p.express_weight),
        format!("{}", p.low_income_discount_pct),
    ))
}

// ---------------------------------------------------------------- settlements and payouts

#[derive(Deserialize)]
pub struct SettleForm {
    #[serde(default)]
    zone: String,
    #[serde(default)]
    start: String,
}

pub async fn settle(
    State(state): State<AppState>,
    AdminPage(u): AdminPage,
    CsrfForm(f): CsrfForm<SettleForm>,
) -> PageResult {
    let zone = ZoneCode::parse(&f.zone).map_err(|_| PageError::not_found("zone").for_user(&u))?;
    let back_err = |msg: String| {
        see_other(&format!(
            "/admin/zones/{zone}?date={}&settle_error={}",
            f.start.get(..10).unwrap_or(""),
            form_urlencoded::byte_serialize(msg.as_bytes()).collect::<String>()
        ))
    };
    let Ok(start) = SlotStart::parse(&f.start) else {
        return Ok(back_err("Choose an hour that has ended.".into()));
    };
    match crate::domain::settlement::settle_slot(
        &state.pool,
        state.clock.now(),
        &zone,
        start,
        &u.email,
    )
    .await
    .map_err(AppError::from)
    {
        Ok(_) => {
            let d = state.config.city_tz.date_of(start.at());
            Ok(see_other(&format!(
                "/finance?from={d}&to={}&zone={zone}&msg=settled",
                d + Duration::days(1)
            )))
        }
        Err(e @ (AppError::Invalid { .. } | AppError::Conflict { .. } | AppError::NotFound(_))) => {
            Ok(back_err(capitalize(&FormError::from_app(&e).message)))
        }
        Err(e) => Err(e.into()),
    }
}

pub struct PayoutRow {
    pub zone: String,
    pub hours: String,
    pub revenue: String,
    pub passes: i32,
    pub city: String,
    pub pool: String,
    pub vehicles: i32,
    pub per_vehicle: String,
    pub paid: String,
    pub unclaimed: String,
    pub note: String,
    /// Low-income discounts funded by the city's part.
    pub discount: String,
}

#[derive(Template)]
#[template(path = "finance/index.html")]
struct FinanceIndex {
    l: Layout,
    from: String,
    to: String,
    zone: String,
    rows: Vec<PayoutRow>,
    totals: Vec<(String, String)>,
    reconciles: bool,
    ledger: String,
    csv_href: String,
    error: FormError,
}

#[derive(Deserialize, Default)]
pub struct PayoutQuery {
    from: Option<String>,
    to: Option<String>,
    zone: Option<String>,
    msg: Option<String>,
}

struct Range {
    from: NaiveDate,
    to: NaiveDate,
    zone: Option<String>,
}

fn range(state: &AppState, q: &PayoutQuery) -> Result<Range, (Range, FormError)> {
    let today = super::driver::today(state);
    let default = Range {
        from: today - Duration::days(7),
        to: today + Duration::days(1),
        zone: None,
    };
    let pick = |raw: &Option<String>, d: NaiveDate, field: &str| -> Result<NaiveDate, FormError> {
        match raw.as_deref().map(str::trim).filter(|s| !s.is_empty()) {
            None => Ok(d),
            Some(s) => parse_date(s).map_err(|e| FormError::msg(capitalize(&e), field)),
        }
    };
    let zone = q
        .zone
        .as_deref()
        .map(str::trim)
        .filter(|z| !z.is_empty())
        .map(|z| z.to_ascii_uppercase());
    let from = pick(&q.from, default.from, "from").map_err(|e| {
        (
            Range {
                zone: zone.clone(),
                ..default
            },
            e,
        )
    })?;
    let to = pick(&q.to, default.to, "to").map_err(|e| {
        (
            Range {
                from,
                to: default.to,
                zone: zone.clone(),
            },
            e,
        )
    })?;
    if to <= from {
        return Err((
            Range {
                from,
                to: from + Duration::days(1),
                zone,
            },
            FormError::msg("The end date must be after the start date.", "to"),
        ));
    }
    if to - from > Duration::days(400) {
        return Err((
            Range {
                from,
                to: from + Duration::days(1),
                zone,
            },
            FormError::msg("A report spans at most 400 days.", "to"),
        ));
    }
    if let Some(z) = &zone {
        if ZoneCode::parse(z).is_err() {
            return Err((
                Range {
                    from,
                    to,
                    zone: None,
                },
                FormError::msg("Unknown zone code.", "zone"),
            ));
        }
    }
    Ok(Range { from, to, zone })
}

/// The first instant of the city's local day `d`.
fn day_start(state: &AppState, d: NaiveDate) -> DateTime<Utc> {
    state.config.city_tz.day_start(d)
}

pub async fn finance(
    State(state): State<AppState>,
    FinancePage(u): FinancePage,
    Query(q): Query<PayoutQuery>,
) -> PageResult {
    let (r, error) = match range(&state, &q) {
        Ok(r) => (r, FormError::default()),
        Err((r, e)) => (r, e),
    };
    let report = crate::domain::reports::payout_report(
        &state.pool,
        day_start(&state, r.from),
        day_start(&state, r.to),
        r.zone.as_deref(),
    )
    .await
    .map_err(AppError::from)?;
    let rows = report
        .rows
        .iter()
        .map(|s| PayoutRow {
            zone: s.zone.clone(),
            hours: format!(
                "{} {}",
                state.config.city_tz.date_of(s.start),
                hour_range(&state.config.city_tz, s.start)
            ),
            revenue: money(s.revenue_cents),
            passes: s.passes,
            city: money(s.city_cents),
            pool: money(s.pool_cents),
            vehicles: s.non_entitled_vehicles,
            per_vehicle: if s.rebate_min_cents == s.rebate_max_cents {
                money(s.rebate_min_cents)
            } else {
                format!(
                    "{}–{}",
                    money(s.rebate_min_cents),
                    money(s.rebate_max_cents)
                )
            },
            paid: money(s.paid_cents),
            unclaimed: money(s.unclaimed_cents),
            note: s.note.clone(),
            discount: money(s.discount_cents),
        })
        .collect();
    let t = &report.totals;
    let totals = vec![
        ("Revenue".to_string(), money(t.revenue_cents)),
        ("Passes".to_string(), t.passes.to_string()),
        ("City part".to_string(), money(t.city_cents)),
        ("Low-income discounts".to_string(), money(t.discount_cents)),
        ("City net".to_string(), money(t.city_net_cents)),
        ("Rebate pool".to_string(), money(t.pool_cents)),
        ("Rebates paid".to_string(), money(t.paid_cents)),
        ("Unclaimed".to_string(), money(t.unclaimed_cents)),
    ];
    let l = &report.ledger;
    let zone_s = r.zone.clone().unwrap_or_default();
    let mut csv_href = format!("/finance/payouts.csv?from={}&to={}", r.from, r.to);
    if !zone_s.is_empty() {
        csv_href.push_str(&format!("&zone={zone_s}"));
    }
    let flash = (q.msg.as_deref() == Some("settled"))
        .then(|| "Settled. The zone-hour is in the report below.".to_string());
    let page = FinanceIndex {
        l: Layout::new(Some(&u), "finance").flash(flash),
        from: r.from.to_string(),
        to: r.to.to_string(),
        zone: zone_s,
        rows,
        totals,
        reconciles: l.reconciles,
        ledger: format!(
            "pool transfers {}, wallet rebates {}, unclaimed credits {}, discount funding {}",
            money(l.pool_transfers_cents),
            money(l.wallet_rebates_cents),
            money(l.unclaimed_credits_cents),
            money(l.discount_transfers_cents)
        ),
        csv_href,
        error,
    };
    render(&page)
}

pub async fn payouts_csv(
    State(state): State<AppState>,
    FinancePage(u): FinancePage,
    Query(q): Query<PayoutQuery>,
) -> Result<Response, PageError> {
    let r = range(&state, &q).map_err(|(_, e)| {
        PageError::new(StatusCode::BAD_REQUEST, "Bad report range", e.message).for_user(&u)
    })?;
    let report = crate::domain::reports::payout_report(
        &state.pool,
        day_start(&state, r.from),
        day_start(&state, r.to),
        r.zone.as_deref(),
    )
    .await
    .map_err(AppError::from)?;
    let body = crate::domain::reports::to_csv(&report, &state.config.city_tz);
    let name = format!(
        "attachment; filename=\"payouts-{}-{}.csv\"",
        r.from.format("%Y%m%d"),
        r.to.format("%Y%m%d")
    );
    Ok((
        [
            (
                header::CONTENT_TYPE,
                HeaderValue::from_static("text/csv; charset=utf-8"),
            ),
            (
                header::CONTENT_DISPOSITION,
                HeaderValue::from_str(&name).unwrap_or(HeaderValue::from_static("attachment")),
            ),
            (header::CACHE_CONTROL, HeaderValue::from_static("no-store")),
        ],
        body,
    )
        .into_response())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn slot(h: i64, price: i64) -> RunSlot {
        RunSlot {
            zone: "Z1".into(),
            start: chrono::DateTime::from_timestamp(1_800_000_000 / 86_400 * 86_400 + h * 3600, 0)
                .unwrap(),
            flow_veh_h: 100.0,
            trips_per_h: 1200.0,
            gamma: 0.2,
            tau: 0.8,
            price_cents: price,
            capacity: 240,
            expected_revenue_cents: price * 240,
            c_r_usd_per_trip: 0.0,
            welfare_usd_per_h: 10.0,
            rebate_cents_per_non_buyer: 5,
            d_pp_s_per_km: 30.0,
            d_npp_s_per_km: 60.0,
            d_benchmark_s_per_km: 50.0,
            feasible: true,
            city_share: 0.1,
            tiers: Vec::new(),
        }
    }

    #[test]
    fn a_day_of_prices_has_24_bars() {
        let slots: Vec<RunSlot> = (0..24).map(|h| slot(h, 100 + h * 10)).collect();
        let refs: Vec<&RunSlot> = slots.iter().collect();
        let svg = price_chart(&CityTz::default(), "p", "Price", &refs);
        assert_eq!(svg.matches(r#"<rect class="bar" "#).count(), 24);
        assert!(svg.contains(r#"data-label="23""#));
        let road = road_chart(&CityTz::default(), "r", "Road", &refs);
        assert_eq!(road.matches(r#"<polyline class="line""#).count(), 2);
    }

    #[test]
    fn demand_share_interpolates() {
        let c = vec![(0.0, 1.0), (2.0, 0.5), (4.0, 0.0)];
        assert_eq!(share_at(&c, 1.0), 0.75);
        assert_eq!(share_at(&c, 5.0), 0.0);
        assert_eq!(share_at(&c, -1.0), 1.0);
        assert_eq!(share_at(&[], 1.0), 0.0);
        let svg = demand_chart("d", "Demand", &c, 2.0);
        assert!(svg.contains("chosen $2.00 → 50 %"));
    }

    #[test]
    fn benefit_grid_is_placed_and_marked() {
        let cell = |g: f64, t: f64, b: f64, f: bool| market_sim::GridCell {
            gamma: g,
            tau: t,
            price_usd: 1.0,
            c_r_usd_per_trip: 0.0,
            benefit_usd_per_h: b,
            feasible: f,
        };
        let gammas = [0.1, 0.2];
        let taus = [0.5, 1.0];
        let grid = vec![
            cell(0.1, 0.5, 1.0, true),
            cell(0.2, 0.5, 2.0, true),
            cell(0.1, 1.0, 3.0, false),
            cell(0.2, 1.0, 4.0, true),
        ];
        let z = benefit_matrix(&gammas, &taus, &grid);
        assert_eq!(z[0], vec![1.0, 2.0]);
        assert!(z[1][0].is_nan());
        assert_eq!(z[1][1], 4.0);
        let svg = benefit_heatmap("h", "Benefit", &gammas, &taus, &grid, (0.2, 1.0));
        assert_eq!(svg.matches(r#"class="cell chosen""#).count(), 1);
        assert_eq!(svg.matches(r#"<rect class="cell"#).count(), 4);
    }
}
