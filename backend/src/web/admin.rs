//! City admin pages: the dashboard (zones, map, today's sales), one zone's day (sales against
//! capacity, forecast delays, policy, settling), zone editing, and the audit log.

use askama::Template;
use axum::extract::{Path, Query, State};
use axum::http::StatusCode;
use chrono::{Duration, NaiveDate};
use serde::Deserialize;

use super::driver::{
    day_label, hour_range, local_hour_label, stamp, today, zone_map_cells, ZoneRow,
};
use super::page::{
    money, render, render_status, see_other, AdminPage, CsrfForm, FormError, Layout, PageError,
    PageResult,
};
use super::svg::{self, Bar, BarChart, LineChart, Series};
use crate::api::error::AppError;
use crate::domain::zones::{self, Zone};
use crate::domain::{parse_date, ZoneCode};
use crate::infra::city_clock::CityTz;
use crate::state::AppState;

fn date_or_today(state: &AppState, raw: Option<&str>) -> (NaiveDate, FormError) {
    match raw.map(str::trim).filter(|s| !s.is_empty()) {
        None => (today(state), FormError::default()),
        Some(d) => match parse_date(d) {
            Ok(d) => (d, FormError::default()),
            Err(e) => (today(state), FormError::msg(e, "date")),
        },
    }
}

pub struct AdminZoneRow {
    pub zone: ZoneRow,
    pub grid: String,
    pub intersections: i32,
    pub sold: i64,
    pub capacity: i64,
    pub revenue: String,
    pub policy: String,
}

#[derive(Template)]
#[template(path = "admin/dashboard.html")]
struct Dashboard {
    l: Layout,
    date: String,
    day: String,
    hour: u32,
    /// The chosen local hour with the zone's abbreviation.
    hour_label: String,
    map_svg: String,
    zones: Vec<AdminZoneRow>,
    totals: (i64, i64, String),
    error: FormError,
    form: ZoneFormValues,
}

#[derive(Default, Clone)]
pub struct ZoneFormValues {
    pub code: String,
    pub name: String,
    pub grid_row: String,
    pub grid_col: String,
    pub intersections: String,
}

#[derive(Deserialize, Default)]
pub struct DashQuery {
    date: Option<String>,
    hour: Option<String>,
    msg: Option<String>,
}

async fn render_dashboard(
    state: &AppState,
    u: &crate::domain::auth::CurrentUser,
    q: DashQuery,
    error: FormError,
    form: ZoneFormValues,
    status: StatusCode,
) -> PageResult {
    let (date, mut err) = date_or_today(state, q.date.as_deref());
    if !error.message.is_empty() {
        err = error;
    }
    let now = state.clock.now();
    let hour = q
        .hour
        .as_deref()
        .and_then(|h| h.parse::<u32>().ok())
        .filter(|h| *h < 24)
        .unwrap_or(if date == today(state) {
            state.config.city_tz.hour_of(now)
        } else {
            8
        });
    let zones = zones::list_zones(&state.pool)
        .await
        .map_err(AppError::from)?;
    let date_s = date.to_string();
    let (cells, rows) = zone_map_cells(state, &zones, date, hour, &|z| {
        format!("/admin/zones/{}?date={}", z.code, date_s)
    })
    .await?;
    let mut out = Vec::new();
    let (mut ts, mut tc, mut tr) = (0i64, 0i64, 0i64);
    for (z, row) in zones.iter().zip(rows) {
        let zc = ZoneCode::parse(&z.code).map_err(|e| AppError::Internal(anyhow::anyhow!(e)))?;
        let slots = zones::slots_for_day(&state.pool, &state.config.city_tz, &zc, date, now)
            .await
            .map_err(AppError::from)?;
        let sold: i64 = slots.iter().map(|s| s.sold as i64).sum();
        let capacity: i64 = slots
            .iter()
            .filter(|s| s.status == crate::domain::SlotStatus::Published)
            .map(|s| s.capacity as i64)
            .sum();
        let revenue: i64 = slots.iter().map(|s| s.sold as i64 * s.price_cents).sum();
        ts += sold;
        tc += capacity;
        tr += revenue;
        let p = super::city::policy_values(state, &z.code).await?;
        let auto = |v: &str| {
            if v.is_empty() {
                "auto".to_string()
            } else {
                v.to_string()
            }
        };
        let policy = format!(
            "scenario {}, tau {}, gamma {}, city share {}",
            p.0,
            auto(&p.1),
            auto(&p.2),
            p.3
        );
        out.push(AdminZoneRow {
            zone: row,
            grid: format!("{}, {}", z.grid_row, z.grid_col),
            intersections: z.intersections,
            sold,
            capacity,
            revenue: money(revenue),
            policy,
        });
    }
    let hour_label = local_hour_label(&state.config.city_tz, date, hour);
    let title = format!("Zones on {} at {}", day_label(date), hour_label);
    let flash = match q.msg.as_deref() {
        Some("zone-saved") => Some("Zone saved.".to_string()),
        _ => None,
    };
    let page = Dashboard {
        l: Layout::new(Some(u), "admin").flash(flash),
        date: date_s,
        day: day_label(date),
        hour,
        hour_label,
        map_svg: svg::zone_map("zone-map", &title, &cells),
        zones: out,
        totals: (ts, tc, money(tr)),
        error: err,
        form,
    };
    render_status(status, &page)
}

pub async fn dashboard(
    State(state): State<AppState>,
    AdminPage(u): AdminPage,
    Query(q): Query<DashQuery>,
) -> PageResult {
    render_dashboard(
        &state,
        &u,
        q,
        FormError::default(),
        ZoneFormValues {
            intersections: "9".into(),
            ..Default::default()
        },
        StatusCode::OK,
    )
    .await
}

#[derive(Deserialize)]
pub struct ZoneForm {
    #[serde(default)]
    code: String,
    #[serde(default)]
    name: String,
    #[serde(default)]
    grid_row: String,
    #[serde(default)]
    grid_col: String,
    #[serde(default)]
    intersections: String,
}

pub async fn save_zone(
    State(state): State<AppState>,
    AdminPage(u): AdminPage,
    CsrfForm(f): CsrfForm<ZoneForm>,
) -> PageResult {
    let values = ZoneFormValues {
        code: f.code.clone(),
        name: f.name.clone(),
        grid_row: f.grid_row.clone(),
        grid_col: f.grid_col.clone(),
        intersections: f.intersections.clone(),
    };
    let fail = |e: FormError| {
        render_dashboard(
            &state,
            &u,
            DashQuery::default(),
            e,
            values.clone(),
            StatusCode::UNPROCESSABLE_ENTITY,
        )
    };
    let code = match ZoneCode::parse(&f.code) {
        Ok(c) => c,
        Err(e) => return fail(FormError::msg(super::page::capitalize(&e), "code")).await,
    };
    let int = |s: &str, field: &str| {
        s.trim().parse::<i32>().map_err(|_| {
            FormError::msg(
                format!("{} is a whole number.", field.replace('_', " ")),
                field,
            )
        })
    };
    let (row, col, n) = match (
        int(&f.grid_row, "grid_row"),
        int(&f.grid_col, "grid_col"),
        int(
            if f.intersections.trim().is_empty() {
                "9"
            } else {
                &f.intersections
            },
            "intersections",
        ),
    ) {
        (Ok(r), Ok(c), Ok(n)) => (r, c, n),
        (Err(e), _, _) | (_, Err(e), _) | (_, _, Err(e)) => return fail(e).await,
    };
    let req = zones::ZoneUpsert {
        name: f.name.clone(),
        grid_row: row,
        grid_col: col,
        intersections: n,
    };
    match zones::upsert_zone(&state.pool, &u, &code, &req, state.clock.now())
        .await
        .map_err(AppError::from)
    {
        Ok(_) => Ok(see_other("/admin?msg=zone-saved")),
        Err(e @ (AppError::Invalid { .. } | AppError::Conflict { .. })) => {
            fail(FormError::from_app(&e)).await
        }
        Err(e) => Err(e.into()),
    }
}

// ---------------------------------------------------------------- one zone's day

pub struct AdminSlotRow {
    pub hours: String,
    pub status: String,
    pub price: String,
    pub tau: String,
    pub sold: i32,
    pub held: i32,
    pub capacity: i32,
    pub revenue: String,
}

#[derive(Template)]
#[template(path = "admin/zone.html")]
struct ZonePage {
    l: Layout,
    zone: Zone,
    date: String,
    day: String,
    prev: String,
    next: String,
    slots: Vec<AdminSlotRow>,
    sales_svg: String,
    forecast_svg: String,
    forecast_rows: Vec<(String, String, String, String)>,
    error: FormError,
    policy: crate::web::city::PolicyValues,
    policy_error: FormError,
    settle_error: String,
    ended: Vec<(String, String)>,
}

#[derive(Deserialize, Default)]
pub struct DayQuery {
    date: Option<String>,
    msg: Option<String>,
    policy_error: Option<String>,
    field: Option<String>,
    settle_error: Option<String>,
}

fn secs_per_km(v: f64) -> String {
    format!("{v:.0} s/km")
}

/// Forecast delay per km over the day for entitled, non-entitled and no-pass traffic.
pub fn forecast_chart(id: &str, title: &str, points: &[(f64, f64, f64, f64)]) -> String {
    let hour_fmt = |h: f64| format!("{:02}:00", h.round() as i64);
    let y_fmt = |v: f64| svg::tick_label(v);
    let series = vec![
        Series {
            name: "entitled (with pass)".into(),
            color: "#1849a9",
            dashed: false,
            points: points.iter().map(|p| (p.0, p.1)).collect(),
        },
        Series {
            name: "non-entitled".into(),
            color: "#b54708",
            dashed: true,
            points: points.iter().map(|p| (p.0, p.2)).collect(),
        },
        Series {
            name: "no pass system".into(),
            color: "#475467",
            dashed: true,
            points: points.iter().map(|p| (p.0, p.3)).collect(),
        },
    ];
    svg::line_chart(&LineChart {
        id,
        title,
        x_label: "local hour of day",
        y_label: "delay, seconds per km",
        series,
        x_fmt: &hour_fmt,
        y_fmt: &y_fmt,
        marker: None,
        x_range: Some((0.0, 23.0)),
    })
}

/// Sold (and held) against capacity for each hour of a day.
pub fn sales_chart(tz: &CityTz, id: &str, title: &str, slots: &[zones::Slot]) -> String {
    let bars = slots
        .iter()
        .map(|s| Bar {
            label: tz.hour_label(s.start),
            value: s.sold as f64,
            back: Some(s.capacity as f64),
            title: format!(
                "{}: {} sold of {}",
                hour_range(tz, s.start),
                s.sold,
                s.capacity
            ),
        })
        .collect();
    svg::bar_chart(&BarChart {
        id,
        title,
        y_label: "passes",
        x_label: &super::city::local_hours_label(tz),
        bars,
        y_fmt: &svg::tick_label,
        legend: Some(("sold", "capacity")),
    })
}

pub async fn zone_day(
    State(state): State<AppState>,
    AdminPage(u): AdminPage,
    Path(code): Path<String>,
    Query(q): Query<DayQuery>,
) -> PageResult {
    let (date, error) = date_or_today(&state, q.date.as_deref());
    let code_up = code.trim().to_ascii_uppercase();
    let Some(zone) = zones::list_zones(&state.pool)
        .await
        .map_err(AppError::from)?
        .into_iter()
        .find(|z| z.code == code_up)
    else {
        return Err(PageError::not_found("zone").for_user(&u));
    };
    let zc = ZoneCode::parse(&zone.code).map_err(|e| AppError::Internal(anyhow::anyhow!(e)))?;
    let now = state.clock.now();
    let slots = zones::slots_for_day(&state.pool, &state.config.city_tz, &zc, date, now)
        .await
        .map_err(AppError::from)?;
    let rows = slots
        .iter()
        .map(|s| AdminSlotRow {
            hours: hour_range(&state.config.city_tz, s.start),
            status: s.status.to_string(),
            price: money(s.price_cents),
            tau: format!("{:.2}", s.tau),
            sold: s.sold,
            held: s.held,
            capacity: s.capacity,
            revenue: money(s.sold as i64 * s.price_cents),
        })
        .collect();
    let fpoints: Vec<(f64, f64, f64, f64)> = slots
        .iter()
        .filter_map(|s| {
            s.forecast.as_ref().map(|f| {
                (
                    state.config.city_tz.hour_of(s.start) as f64,
                    f.entitled_s_per_km,
                    f.non_entitled_s_per_km,
                    f.without_pass_s_per_km,
                )
            })
        })
        .collect();
    let forecast_rows = slots
        .iter()
        .filter_map(|s| {
            s.forecast.as_ref().map(|f| {
                (
                    hour_range(&state.config.city_tz, s.start),
                    secs_per_km(f.entitled_s_per_km),
                    secs_per_km(f.non_entitled_s_per_km),
                    secs_per_km(f.without_pass_s_per_km),
                )
            })
        })
        .collect();
    let sales_svg = if slots.is_empty() {
        String::new()
    } else {
        sales_chart(
            &state.config.city_tz,
            "sales-chart",
            &format!(
                "Passes sold against capacity per hour, zone {} on {}",
                zone.code,
                day_label(date)
            ),
            &slots,
        )
    };
    let forecast_svg = if fpoints.is_empty() {
        String::new()
    } else {
        forecast_chart(
            "forecast-chart",
            &format!(
                "Forecast delay per km, zone {} on {}",
                zone.code,
                day_label(date)
            ),
            &fpoints,
        )
    };
    let now = state.clock.now();
    let (day0, day1) = state.config.city_tz.day_range(date);
    let settled: Vec<_> =
        crate::domain::settlement::list(&state.pool, day0, day1, Some(&zone.code))
            .await
            .map_err(crate::api::error::AppError::from)?
            .into_iter()
            .map(|s| s.start)
            .collect();
    let ended = slots
        .iter()
        .filter(|s| s.end <= now)
        .map(|s| {
            (
                s.start.to_rfc3339(),
                format!(
                    "{} ({} sold{})",
                    hour_range(&state.config.city_tz, s.start),
                    s.sold,
                    if settled.contains(&s.start) {
                        ", settled"
                    } else {
                        ""
                    }
                ),
            )
        })
        .collect();
    let policy = super::city::policy_values(&state, &zone.code).await?;
    let flash = match q.msg.as_deref() {
        Some("policy-saved") => {
            Some("Policy saved. It applies to the next pricing run.".to_string())
        }
        _ => None,
    };
    let policy_error = q
        .policy_error
        .clone()
        .map(|m| FormError {
            message: m,
            field: q.field.clone().unwrap_or_default(),
        })
        .unwrap_or_default();
    let page = ZonePage {
        l: Layout::new(Some(&u), "admin").flash(flash),
        policy,
        policy_error,
        settle_error: q.settle_error.clone().unwrap_or_default(),
        ended,
        date: date.to_string(),
        day: day_label(date),
        prev: (date - Duration::days(1)).to_string(),
        next: (date + Duration::days(1)).to_string(),
        zone,
        slots: rows,
        sales_svg,
        forecast_svg,
        forecast_rows,
        error,
    };
    render(&page)
}

// ---------------------------------------------------------------- audit log

pub struct AuditRow {
    pub at: String,
    pub actor: String,
    pub action: String,
    pub subject: String,
    pub details: String,
}

#[derive(Template)]
#[template(path = "admin/audit.html")]
struct AuditPage {
    l: Layout,
    entries: Vec<AuditRow>,
}

pub async fn audit(State(state): State<AppState>, AdminPage(u): AdminPage) -> PageResult {
    let entries = crate::domain::audit::list(&state.pool, 500)
        .await
        .map_err(AppError::from)?
        .into_iter()
        .map(|e| AuditRow {
            at: stamp(&state.config.city_tz, e.at),
            actor: e.actor,
            action: e.action,
            subject: e.subject,
            details: serde_json::to_string(&e.details).unwrap_or_default(),
        })
        .collect();
    render(&AuditPage {
        l: Layout::new(Some(&u), "audit"),
        entries,
    })
}
