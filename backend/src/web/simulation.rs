//! The simulated day on the admin dashboard: start one, watch its progress (a `<progress>` bar
//! that refreshes itself without JavaScript), cancel it, and read the day it produced: passes,
//! realized gamma, forecast vs simulated delays, revenue, rebates and who gained (box plots).

use askama::Template;
use axum::extract::{Path, State};
use serde::Deserialize;
use uuid::Uuid;

use super::page::{
    render, see_other, AdminPage, CsrfForm, FormError, Layout, PageError, PageResult,
};
use super::svg::esc;
use crate::simulate::{self, GroupStats, SimRequest};
use crate::state::AppState;

#[derive(Template)]
#[template(path = "admin/simulation.html")]
struct SimPage {
    l: Layout,
    error: FormError,
    simulated_clock: bool,
    default_date: String,
    zones: Vec<String>,
    /// The built-in cities a day can run on.
    cities: Vec<(&'static str, String)>,
    run: Option<RunView>,
}

struct RunView {
    id: String,
    date: String,
    status: String,
    running: bool,
    percent: String,
    progress: String,
    /// Zone-hours per process so far: (process, done, in progress).
    workers: Vec<(String, i64, i64)>,
    /// Zone-hours queued, not claimed yet.
    queued: i64,
    error: String,
    summary: Vec<(String, String)>,
    rows: Vec<Vec<String>>,
    urgency_svg: String,
    income_svg: String,
    urgency_rows: Vec<Vec<String>>,
    income_rows: Vec<Vec<String>>,
}

fn opt(v: Option<f64>) -> String {
    v.map(|x| format!("{x:.1}")).unwrap_or_else(|| "—".into())
}

fn money(cents: i64) -> String {
    format!("${}.{:02}", cents / 100, cents % 100)
}

/// Horizontal box plots of delay change per km, one row per group.
pub fn box_plot(id: &str, title: &str, groups: &[GroupStats]) -> String {
    if groups.is_empty() {
        return String::new();
    }
    let (w, row_h, left, right, top) = (720.0, 30.0, 120.0, 20.0, 30.0);
    let h = top + row_h * groups.len() as f64 + 40.0;
    let lo = groups
        .iter()
        .map(|g| {
            g.delay_change_s_per_km
                .q1
                .min(g.delay_change_s_per_km.median)
        })
        .fold(0.0f64, f64::min);
    let hi = groups
        .iter()
        .map(|g| {
            g.delay_change_s_per_km
                .q3
                .max(g.delay_change_s_per_km.median)
        })
        .fold(0.0f64, f64::max);
    // Whiskers are clipped to 1.5 IQR beyond the box so one jam does not flatten the plot.
    let whisk = |g: &GroupStats| {
        let b = &g.delay_change_s_per_km;
        let iqr = (b.q3 - b.q1).max(1.0);
        (b.min.max(b.q1 - 1.5 * iqr), b.max.min(b.q3 + 1.5 * iqr))
    };
    let lo = groups.iter().map(|g| whisk(g).0).fold(lo, f64::min);
    let hi = groups.iter().map(|g| whisk(g).1).fold(hi, f64::max);
    let span = (hi - lo).max(1.0);
    let x = |v: f64| left + (v - lo) / span * (w - left - right);
    let mut s = format!(
        r#"<svg id="{id}" role="img" aria-labelledby="{id}-t" viewBox="0 0 {w} {h}" width="100%" xmlns="http://www.w3.org/2000/svg"><title id="{id}-t">{}</title>"#,
        esc(title)
    );
    // zero line
    s += &format!(
        r##"<line x1="{z:.1}" x2="{z:.1}" y1="{top}" y2="{b:.1}" stroke="#98a2b3" stroke-dasharray="4 3"/>"##,
        z = x(0.0),
        b = h - 40.0
    );
    for (i, g) in groups.iter().enumerate() {
        let b = &g.delay_change_s_per_km;
        let (wl, wh) = whisk(g);
        let cy = top + row_h * i as f64 + row_h / 2.0;
        let colour = if b.median < 0.0 { "#1570ef" } else { "#d92d20" };
        s += &format!(
            r##"<text x="{tx}" y="{ty:.1}" text-anchor="end" font-size="12" fill="#344054">{label}</text>"##,
            tx = left - 8.0,
            ty = cy + 4.0,
            label = esc(&g.group)
        );
        s += &format!(
            r##"<line x1="{:.1}" x2="{:.1}" y1="{cy:.1}" y2="{cy:.1}" stroke="#475467"/>"##,
            x(wl),
            x(wh)
        );
        s += &format!(
            r##"<rect x="{:.1}" y="{:.1}" width="{:.1}" height="{:.1}" fill="{colour}" fill-opacity="0.25" stroke="{colour}"/>"##,
            x(b.q1),
            cy - 9.0,
            (x(b.q3) - x(b.q1)).max(1.0),
            18.0
        );
        s += &format!(
            r##"<line x1="{m:.1}" x2="{m:.1}" y1="{:.1}" y2="{:.1}" stroke="{colour}" stroke-width="3"/>"##,
            cy - 9.0,
            cy + 9.0,
            m = x(b.median)
        );
    }
    let ticks = 6;
    for k in 0..=ticks {
        let v = lo + span * k as f64 / ticks as f64;
        s += &format!(
            r##"<text x="{:.1}" y="{:.1}" text-anchor="middle" font-size="11" fill="#475467">{v:.0}</text>"##,
            x(v),
            h - 24.0
        );
    }
    s += &format!(
        r##"<text x="{:.1}" y="{:.1}" text-anchor="middle" font-size="12" fill="#344054">delay change per km against no Priority Pass (s/km; negative = faster)</text>"##,
        left + (w - left - right) / 2.0,
        h - 6.0
    );
    s += "</svg>";
    s
}

fn group_rows(groups: &[GroupStats]) -> Vec<Vec<String>> {
    groups
        .iter()
        .map(|g| {
            let b = &g.delay_change_s_per_km;
            vec![
                g.group.clone(),
                b.n.to_string(),
                format!("{:.1}", b.q1),
                format!("{:.1}", b.median),
                format!("{:.1}", b.q3),
                format!("{:.3}", g.mean_net_usd),
            ]
        })
        .collect()
}

async fn page(
    state: &AppState,
    u: &crate::domain::auth::CurrentUser,
    run: Option<simulate::SimRun>,
    error: FormError,
) -> PageResult {
    let zones: Vec<String> =
        sqlx::query_scalar("SELECT code FROM zones ORDER BY grid_row, grid_col, code")
            .fetch_all(&state.pool)
            .await
            .map_err(crate::api::error::AppError::from)?;
    let progress = match &run {
        Some(r) => crate::domain::zone_hours::progress(&state.pool, r.id)
            .await
            .map_err(crate::api::error::AppError::from)?,
        None => crate::domain::zone_hours::Progress::default(),
    };
    let run = run.map(|r| {
        let mut v = RunView {
            workers: progress.workers,
            queued: progress.queued,
            id: r.id.to_string(),
            date: r.date.to_string(),
            status: r.status.to_string(),
            running: r.status == crate::domain::SimRunStatus::Running,
            percent: format!("{:.0}", r.progress * 100.0),
            progress: format!("{:.3}", r.progress),
            error: r.error.clone().unwrap_or_default(),
            summary: Vec::new(),
            rows: Vec::new(),
            urgency_svg: String::new(),
            income_svg: String::new(),
            urgency_rows: Vec::new(),
            income_rows: Vec::new(),
        };
        if let Some(res) = &r.result {
            let s = &res.summary;
            v.summary = vec![
                ("Zone-hours".into(), s.zone_hours.to_string()),
                ("Trips".into(), s.trips.to_string()),
                ("Passes sold".into(), s.passes.to_string()),
                ("Realized gamma".into(), format!("{:.3}", s.gamma)),
                ("Mean price".into(), format!("${:.2}", s.mean_price_usd)),
                ("Revenue".into(), format!("${:.2}", s.revenue_usd)),
                ("Rebates paid".into(), format!("${:.2}", s.rebates_paid_usd)),
                ("City part".into(), format!("${:.2}", s.city_usd)),
                (
                    "Mean delay change, entitled".into(),
                    format!("{:.2} s/km", s.mean_delay_change_entitled_s_per_km),
                ),
                (
                    "Mean delay change, non-entitled".into(),
                    format!("{:.2} s/km", s.mean_delay_change_non_entitled_s_per_km),
                ),
                (
                    "Time value gained".into(),
                    format!("${:.2} per day", s.time_value_usd_per_day),
                ),
                (
                    "Users' net (time − paid + rebates)".into(),
                    format!("${:.2} per day", s.users_net_usd_per_day),
                ),
                (
                    "Welfare (users' net + city)".into(),
                    format!("${:.2} per day", s.welfare_usd_per_day),
                ),
                ("Wall time".into(), format!("{:.1} s", s.wall_s)),
            ];
            v.rows = res
                .zone_hours
                .iter()
                .map(|z| {
                    vec![
                        z.zone.clone(),
                        state.config.city_tz.hour_range(z.start),
                        z.trips.to_string(),
                        format!("{} / {}", z.passes, z.capacity),
                        format!("{:.3}", z.realized_gamma),
                        money(z.price_cents),
                        format!(
                            "{} / {}",
                            opt(z.forecast_entitled_s_per_km),
                            opt(z.sim_entitled_s_per_km)
                        ),
                        format!(
                            "{} / {}",
                            opt(z.forecast_non_entitled_s_per_km),
                            opt(z.sim_non_entitled_s_per_km)
                        ),
                        opt(z.sim_without_pass_s_per_km),
                        money(z.revenue_cents),
                        money(z.rebate_per_vehicle_cents),
                    ]
                })
                .collect();
            v.urgency_svg = box_plot(
                "box-urgency",
                "Delay change per km by urgency level",
                &res.by_urgency,
            );
            v.income_svg = box_plot(
                "box-income",
                "Delay change per km by income group",
                &res.by_income,
            );
            v.urgency_rows = group_rows(&res.by_urgency);
            v.income_rows = group_rows(&res.by_income);
        }
        v
    });
    let tomorrow = (super::driver::today(state) + chrono::Duration::days(1)).to_string();
    render(&SimPage {
        l: Layout::new(Some(u), "simulation"),
        error,
        simulated_clock: state.clock.is_simulated(),
        default_date: tomorrow,
        zones,
        cities: crate::domain::cities::CITIES
            .iter()
            .map(|c| {
                let n = crate::domain::cities::zones_of(c)
                    .map(|z| z.len())
                    .unwrap_or(0);
                (*c, format!("{c} ({n} zones)"))
            })
            .collect(),
        run,
    })
}

pub async fn show(State(state): State<AppState>, AdminPage(u): AdminPage) -> PageResult {
    let run = simulate::latest(&state)
        .await
        .map_err(|e| PageError::from(e).for_user(&u))?;
    page(&state, &u, run, FormError::default()).await
}

#[derive(Deserialize)]
pub struct StartForm {
    #[serde(default)]
    date: String,
    #[serde(default)]
    zones: String,
    #[serde(default)]
    from_hour: String,
    #[serde(default)]
    to_hour: String,
    #[serde(default)]
    scenario: String,
    #[serde(default)]
    city: String,
}

pub async fn start(
    State(state): State<AppState>,
    AdminPage(u): AdminPage,
    CsrfForm(f): CsrfForm<StartForm>,
) -> PageResult {
    let num = |s: &str| s.trim().parse::<u32>().ok();
    let zones: Vec<String> = f
        .zones
        .split([',', ' '])
        .map(str::trim)
        .filter(|z| !z.is_empty())
        .map(str::to_string)
        .collect();
    let req = SimRequest {
        date: f.date.trim().to_string(),
        zones: if zones.is_empty() { None } else { Some(zones) },
        scenario: f.scenario.trim().parse().ok(),
        from_hour: num(&f.from_hour),
        to_hour: num(&f.to_hour),
        seed: None,
        city: match f.city.trim() {
            "" => None,
            c => Some(c.to_string()),
        },
    };
    match simulate::start(&state, req)
        .await
        .map_err(crate::api::error::AppError::from)
    {
        Ok(_) => Ok(see_other("/admin/simulation")),
        Err(e) => {
            let run = simulate::latest(&state).await.ok().flatten();
            page(&state, &u, run, FormError::from_app(&e)).await
        }
    }
}

#[derive(Deserialize)]
pub struct Empty {}

pub async fn cancel(
    State(state): State<AppState>,
    AdminPage(u): AdminPage,
    Path(id): Path<String>,
    CsrfForm(_): CsrfForm<Empty>,
) -> PageResult {
    let id = Uuid::parse_str(&id).map_err(|_| PageError::not_found("simulation").for_user(&u))?;
    match simulate::request_cancel(&state, id)
        .await
        .map_err(crate::api::error::AppError::from)
    {
        Ok(()) => Ok(see_other("/admin/simulation")),
        Err(e) => {
            let run = simulate::latest(&state).await.ok().flatten();
            page(&state, &u, run, FormError::from_app(&e)).await
        }
    }
}
