//! The driver's route pages (`crate::domain::route_passes`): pick the zones of a trip on the map (a
//! checkbox per zone, laid out as the map's grid, so the keyboard reaches every one), one hour and
//! one vehicle; see one price and the expected time saved over the route; buy it.

use askama::Template;
use axum::extract::{Path, Query, State};
use axum::http::StatusCode;
use chrono::{DateTime, NaiveDate, Utc};
use serde::Deserialize;
use uuid::Uuid;

use super::driver::{day_label, local_hour_label, stamp, today, when, zone_map_cells};
use super::page::{
    money, render_status, see_other, CsrfForm, DriverPage, FormError, Layout, PageError, PageResult,
};
use super::svg;
use crate::api::error::AppError;
use crate::domain::zones;
use crate::domain::{parse_date, ZoneCode};
use crate::state::AppState;

/// How far a trip drives through one zone: three blocks between signals 100 m apart (grid_sim's
/// network), 0.3 km. The time saved in a zone is its forecast saving per km times this.
pub const ZONE_CROSSING_KM: f64 = 0.3;

/// One zone's checkbox on the picker.
pub struct PickCell {
    pub code: String,
    pub name: String,
    pub price: String,
    pub state: String,
    pub checked: bool,
}

/// A row of the picker's grid (`None`: no zone at that place of the map).
pub struct PickRow {
    pub cells: Vec<Option<PickCell>>,
}

#[derive(Template)]
#[template(path = "route.html")]
struct RoutePage {
    l: Layout,
    date: String,
    day: String,
    hour: u32,
    hours: Vec<u32>,
    hour_label: String,
    start: String,
    map_svg: String,
    grid: Vec<PickRow>,
    vehicles: Vec<crate::domain::vehicles::Vehicle>,
    chosen_vehicle: String,
    error: FormError,
}

#[derive(Deserialize, Default)]
pub struct RouteQuery {
    date: Option<String>,
    hour: Option<String>,
}

struct Picked<'a> {
    date: NaiveDate,
    hour: u32,
    zones: &'a [String],
    vehicle: &'a str,
}

async fn render_route(
    state: &AppState,
    u: &crate::domain::auth::CurrentUser,
    p: Picked<'_>,
    error: FormError,
    status: StatusCode,
) -> PageResult {
    let tz = state.config.city_tz;
    let all = zones::list_zones(&state.pool)
        .await
        .map_err(AppError::from)?;
    let date_s = p.date.to_string();
    let (cells, rows) = zone_map_cells(state, &all, p.date, p.hour, &|z| {
        format!("/zones/{}?date={}", z.code, date_s)
    })
    .await?;
    let hour_label = local_hour_label(&tz, p.date, p.hour);
    let map_svg = svg::zone_map(
        "route-map",
        &format!(
            "Zones on {} at {}: price per hour or sold out",
            day_label(p.date),
            hour_label
        ),
        &cells,
    );
    let max_row = all.iter().map(|z| z.grid_row).max().unwrap_or(-1);
    let max_col = all.iter().map(|z| z.grid_col).max().unwrap_or(-1);
    let mut grid = Vec::new();
    for r in 0..=max_row {
        let mut cells = Vec::new();
        for c in 0..=max_col {
            let here: Vec<&zones::Zone> = all
                .iter()
                .filter(|z| z.grid_row == r && z.grid_col == c)
                .collect();
            if here.is_empty() {
                cells.push(None);
            }
            for z in here {
                let row = rows.iter().find(|x| x.code == z.code);
                cells.push(Some(PickCell {
                    code: z.code.clone(),
                    name: z.name.clone(),
                    price: row.map(|x| x.price.clone()).unwrap_or_default(),
                    state: row.map(|x| x.state.clone()).unwrap_or_default(),
                    checked: p.zones.iter().any(|s| s.eq_ignore_ascii_case(&z.code)),
                }));
            }
        }
        if cells.iter().any(Option::is_some) {
            grid.push(PickRow { cells });
        }
    }
    let vehicles = crate::domain::vehicles::list_vehicles(&state.pool, u.id)
        .await
        .map_err(AppError::from)?;
    let chosen_vehicle = if p.vehicle.is_empty() {
        vehicles
            .first()
            .map(|v| v.id.to_string())
            .unwrap_or_default()
    } else {
        p.vehicle.to_string()
    };
    let page = RoutePage {
        l: Layout::new(Some(u), "routes"),
        date: date_s,
        day: day_label(p.date),
        hour: p.hour,
        hours: (0..24).collect(),
        hour_label,
        start: tz
            .slot_at(p.date, p.hour)
            .map(|t| t.to_rfc3339())
            .unwrap_or_default(),
        map_svg,
        grid,
        vehicles,
        chosen_vehicle,
        error,
    };
    render_status(status, &page)
}

/// `GET /routes?date=&hour=`: the picker.
pub async fn show(
    State(state): State<AppState>,
    DriverPage(u): DriverPage,
    Query(q): Query<RouteQuery>,
) -> PageResult {
    let tz = state.config.city_tz;
    let now = state.clock.now();
    let mut error = FormError::default();
    let date = match q.date.as_deref().map(str::trim).filter(|s| !s.is_empty()) {
        None => today(&state),
        Some(d) => parse_date(d).unwrap_or_else(|e| {
            error = FormError::msg(e, "date");
            today(&state)
        }),
    };
    let default_hour = if date == tz.date_of(now) {
        tz.hour_of(now)
    } else {
        8
    };
    let hour = q
        .hour
        .as_deref()
        .and_then(|h| h.trim().parse::<u32>().ok())
        .filter(|h| *h < 24)
        .unwrap_or(default_hour);
    let p = Picked {
        date,
        hour,
        zones: &[],
        vehicle: "",
    };
    render_route(&state, &u, p, error, StatusCode::OK).await
}

/// `POST /routes/quote`: hold the route (every zone or none) and show its quote.
pub async fn post_quote(
    State(state): State<AppState>,
    DriverPage(u): DriverPage,
    CsrfForm(form): CsrfForm<Vec<(String, String)>>,
) -> PageResult {
    let field = |k: &str| {
        form.iter()
            .find(|(n, _)| n == k)
            .map(|(_, v)| v.trim().to_string())
            .unwrap_or_default()
    };
    let picked: Vec<String> = form
        .iter()
        .filter(|(n, _)| n == "zones")
        .map(|(_, v)| v.clone())
        .collect();
    let (start, vehicle) = (field("start"), field("vehicle_id"));
    let tz = state.config.city_tz;
    let at = crate::domain::parse_instant(&start).ok();
    let date = at.map(|t| tz.date_of(t)).unwrap_or_else(|| today(&state));
    let hour = at.map(|t| tz.hour_of(t)).unwrap_or(8);
    let again = |e: FormError, status: StatusCode| {
        let p = Picked {
            date,
            hour,
            zones: &picked,
            vehicle: &vehicle,
        };
        render_route(&state, &u, p, e, status)
    };
    if picked.len() < 2 {
        return again(
            FormError::msg(
                "Choose at least two zones for a route (for one zone, buy on the zone's page).",
                "zones",
            ),
            StatusCode::UNPROCESSABLE_ENTITY,
        )
        .await;
    }
    if start.is_empty() {
        return again(
            FormError::msg(
                "This hour is not on the clock (the clocks skip it).",
                "start",
            ),
            StatusCode::UNPROCESSABLE_ENTITY,
        )
        .await;
    }
    if vehicle.is_empty() {
        return again(
            FormError::msg(
                "Choose a vehicle (add one on the Vehicles page first).",
                "vehicle_id",
            ),
            StatusCode::UNPROCESSABLE_ENTITY,
        )
        .await;
    }
    let ask = crate::domain::route_passes::RouteAsk {
        user_id: u.id,
        zones: &picked,
        start: &start,
        vehicle_id: &vehicle,
        level: None,
    };
    let (now, ttl_s) = (state.clock.now(), state.config.quote_ttl_s);
    match crate::domain::route_passes::create_route_quote(&state.pool, now, ttl_s, &ask)
        .await
        .map_err(AppError::from)
    {
        Ok(q) => Ok(see_other(&format!("/routes/quotes/{}", q.id))),
        Err(
            e @ (AppError::Invalid { .. }
            | AppError::Conflict { .. }
            | AppError::Zones { .. }
            | AppError::NotFound(_)),
        ) => {
            let status = e.status();
            again(FormError::from_app(&e), status).await
        }
        Err(e) => Err(PageError::from(e).for_user(&u)),
    }
}

/// One zone of the route on its quote page.
pub struct ItemRow {
    pub zone: String,
    pub name: String,
    pub price: String,
    pub saving: String,
}

#[derive(Template)]
#[template(path = "route_quote.html")]
struct RouteQuotePage {
    l: Layout,
    id: String,
    when: String,
    plate: String,
    items: Vec<ItemRow>,
    total: String,
    discount: String,
    saved: String,
    has_forecast: bool,
    balance: String,
    short_by: String,
    remaining_s: i64,
    remaining: String,
    expires_at: String,
    open: bool,
    used: bool,
    cancelled: bool,
    cancellable: bool,
    /// The route's passes once bought: (id, zone).
    passes: Vec<(String, String)>,
    idempotency_key: String,
    date: String,
    error: FormError,
}

#[derive(sqlx::FromRow)]
struct RouteRow {
    zones: Vec<String>,
    start_at: DateTime<Utc>,
    status: crate::domain::QuoteStatus,
    expires_at: DateTime<Utc>,
    total_cents: i64,
    plate: String,
}

/// A forecast saving in seconds: `about 42 s` or `about 2 min 5 s`.
fn seconds(s: f64) -> String {
    let s = s.round() as i64;
    if s >= 60 {
        format!("about {} min {} s", s / 60, s % 60)
    } else {
        format!("about {s} s")
    }
}

async fn render_quote(
    state: &AppState,
    u: &crate::domain::auth::CurrentUser,
    id: Uuid,
    error: FormError,
    status: StatusCode,
) -> PageResult {
    let row: Option<RouteRow> = sqlx::query_as(
        "SELECT r.zones, r.start_at, r.status, r.expires_at, r.total_cents, v.plate
         FROM route_quotes r JOIN vehicles v ON v.id = r.vehicle_id WHERE r.id = $1 AND r.user_id = $2",
    )
    .bind(id)
    .bind(u.id)
    .fetch_optional(&state.pool)
    .await
    .map_err(AppError::from)?;
    let Some(r) = row else {
        return Err(PageError::not_found("route quote").for_user(u));
    };
    let tz = state.config.city_tz;
    let prices: Vec<(String, i64, i64)> = sqlx::query_as(
        "SELECT zone, price_cents, discount_cents FROM quotes WHERE route_quote_id = $1",
    )
    .bind(id)
    .fetch_all(&state.pool)
    .await
    .map_err(AppError::from)?;
    let names = zones::list_zones(&state.pool)
        .await
        .map_err(AppError::from)?;
    let date = tz.date_of(r.start_at);
    let mut items = Vec::new();
    let mut saved = 0.0;
    let mut has_forecast = false;
    for z in &r.zones {
        let code = ZoneCode::parse(z).map_err(|e| AppError::Internal(anyhow::anyhow!(e)))?;
        let forecast = zones::slots_for_day(&state.pool, &tz, &code, date, state.clock.now())
            .await
            .map_err(AppError::from)?
            .into_iter()
            .find(|s| s.start == r.start_at)
            .and_then(|s| s.forecast);
        let saving = forecast
            .as_ref()
            .map(|f| (f.non_entitled_s_per_km - f.entitled_s_per_km).max(0.0) * ZONE_CROSSING_KM);
        if let Some(s) = saving {
            saved += s;
            has_forecast = true;
        }
        let price = prices
            .iter()
            .find(|p| &p.0 == z)
            .map(|p| money(p.1))
            .unwrap_or_else(|| "—".into());
        items.push(ItemRow {
            zone: z.clone(),
            name: names
                .iter()
                .find(|n| &n.code == z)
                .map(|n| n.name.clone())
                .unwrap_or_default(),
            price,
            saving: saving
                .map(seconds)
                .unwrap_or_else(|| "no forecast yet".into()),
        });
    }
    let discount: i64 = prices.iter().map(|p| p.2).sum();
    let balance: i64 = sqlx::query_scalar("SELECT balance FROM accounts WHERE user_id = $1")
        .bind(u.id)
        .fetch_optional(&state.pool)
        .await
        .map_err(AppError::from)?
        .unwrap_or(0);
    let passes: Vec<(Uuid, String, crate::domain::PassStatus)> = sqlx::query_as(
        "SELECT id, zone, status FROM passes WHERE route_id = $1 AND user_id = $2 ORDER BY array_position($3::text[], zone)",
    )
    .bind(id)
    .bind(u.id)
    .bind(&r.zones)
    .fetch_all(&state.pool)
    .await
    .map_err(AppError::from)?;
    let cancelled = passes
        .iter()
        .any(|p| p.2 == crate::domain::PassStatus::Cancelled);
    let now = state.clock.now();
    let remaining_s = (r.expires_at - now).num_seconds().max(0);
    let page = RouteQuotePage {
        l: Layout::new(Some(u), "routes"),
        id: id.to_string(),
        when: when(&tz, r.start_at),
        plate: r.plate,
        items,
        total: money(r.total_cents),
        discount: if discount > 0 {
            money(discount)
        } else {
            String::new()
        },
        saved: seconds(saved),
        has_forecast,
        balance: money(balance),
        short_by: if balance < r.total_cents {
            money(r.total_cents - balance)
        } else {
            String::new()
        },
        remaining_s,
        remaining: format!("{}:{:02}", remaining_s / 60, remaining_s % 60),
        expires_at: stamp(&tz, r.expires_at),
        open: r.status == crate::domain::QuoteStatus::Open && remaining_s > 0,
        used: r.status == crate::domain::QuoteStatus::Used,
        cancelled,
        cancellable: !passes.is_empty() && !cancelled && r.start_at > now,
        passes: passes.into_iter().map(|p| (p.0.to_string(), p.1)).collect(),
        idempotency_key: Uuid::new_v4().to_string(),
        date: date.to_string(),
        error,
    };
    render_status(status, &page)
}

/// `GET /routes/quotes/{id}`: the route's quote (or, once bought, its passes).
pub async fn quote(
    State(state): State<AppState>,
    DriverPage(u): DriverPage,
    Path(id): Path<String>,
) -> PageResult {
    let id = Uuid::parse_str(&id).map_err(|_| PageError::not_found("route quote").for_user(&u))?;
    render_quote(&state, &u, id, FormError::default(), StatusCode::OK).await
}

#[derive(Deserialize)]
pub struct BuyForm {
    #[serde(default)]
    idempotency_key: String,
}

/// `POST /routes/quotes/{id}/buy`: buy every zone of the route from the wallet, or none.
pub async fn buy(
    State(state): State<AppState>,
    DriverPage(u): DriverPage,
    Path(id): Path<String>,
    CsrfForm(f): CsrfForm<BuyForm>,
) -> PageResult {
    let id = Uuid::parse_str(&id).map_err(|_| PageError::not_found("route quote").for_user(&u))?;
    let Ok(key) = crate::domain::passes::check_idempotency_key(Some(&f.idempotency_key)) else {
        return render_quote(
            &state,
            &u,
            id,
            FormError::msg("The form was incomplete; please try again.", ""),
            StatusCode::BAD_REQUEST,
        )
        .await;
    };
    let (pool, feed_cache, now) = (&state.pool, &state.feed_cache, state.clock.now());
    let key = format!("web-{key}");
    match crate::domain::passes::purchase(pool, feed_cache, now, u.id, &key, &id.to_string())
        .await
        .map_err(AppError::from)
    {
        Ok(_) => Ok(see_other(&format!("/routes/quotes/{id}?msg=bought"))),
        Err(
            e @ (AppError::Invalid { .. }
            | AppError::Conflict { .. }
            | AppError::Zones { .. }
            | AppError::NotFound(_)),
        ) => {
            let status = e.status();
            let mut fe = FormError::from_app(&e);
            if status == StatusCode::PAYMENT_REQUIRED {
                fe.message =
                    "Your wallet balance does not cover this route. Top up, then buy.".into();
            }
            render_quote(&state, &u, id, fe, status).await
        }
        Err(e) => Err(PageError::from(e).for_user(&u)),
    }
}

/// `POST /routes/{id}/cancel`: cancel the whole route before its hour (one refund of the total).
pub async fn cancel(
    State(state): State<AppState>,
    DriverPage(u): DriverPage,
    Path(id): Path<String>,
    CsrfForm(_): CsrfForm<Vec<(String, String)>>,
) -> PageResult {
    let id = Uuid::parse_str(&id).map_err(|_| PageError::not_found("route").for_user(&u))?;
    let now = state.clock.now();
    match crate::domain::route_passes::cancel_route(&state.pool, &state.feed_cache, now, u.id, id)
        .await
        .map_err(AppError::from)
    {
        Ok(_) => Ok(see_other(&format!("/routes/quotes/{id}"))),
        Err(e @ AppError::Conflict { .. }) => {
            let status = e.status();
            render_quote(&state, &u, id, FormError::from_app(&e), status).await
        }
        Err(e) => Err(PageError::from(e).for_user(&u)),
    }
}
