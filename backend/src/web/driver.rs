//! Driver pages: sign up / in / out, vehicles, zone map, zone day, quote, buy, passes, wallet, receipt.

use askama::Template;
use axum::extract::{Path, Query, State};
use axum::http::{header, StatusCode};
use chrono::{DateTime, Duration, NaiveDate, Utc};
use serde::Deserialize;
use uuid::Uuid;

use super::page::{
    home_of, money, parse_dollars, render, render_status, safe_next, see_other, CsrfForm,
    DriverPage, FormError, Layout, PageError, PageResult, Viewer,
};
use super::svg::{self, MapCell};
use crate::api::auth::{self as web_auth, ClientIp};
use crate::api::error::AppError;
use crate::domain::auth;
use crate::domain::zones::{self, Slot, Zone};
use crate::domain::{parse_date, PassStatus, QuoteStatus, Role, SlotStatus, ZoneCode};
use crate::infra::city_clock::CityTz;
use crate::state::AppState;

// ---------------------------------------------------------------- formatting helpers

// Every time a page shows is local, with the zone's abbreviation: these call the one formatter,
// `city_clock::CityTz` (the city's zone is `state.config.city_tz`).

/// A slot's local hours: `08:00–09:00 EDT`.
pub fn hour_range(tz: &CityTz, start: DateTime<Utc>) -> String {
    tz.hour_range(start)
}

pub fn day_label(d: NaiveDate) -> String {
    CityTz::day_label(d)
}

/// A slot's local day and hours: `Sun 8 Mar 2026 08:00–09:00 EDT`.
pub fn when(tz: &CityTz, start: DateTime<Utc>) -> String {
    tz.when(start)
}

/// A local instant: `2026-03-08 03:00:00 EDT`.
pub fn stamp(tz: &CityTz, t: DateTime<Utc>) -> String {
    tz.stamp(t)
}

/// The city's today (a local date).
pub fn today(state: &AppState) -> NaiveDate {
    state.config.city_tz.date_of(state.clock.now())
}

fn date_param(state: &AppState, raw: Option<&str>) -> Result<NaiveDate, FormError> {
    match raw.map(str::trim).filter(|s| !s.is_empty()) {
        None => Ok(today(state)),
        Some(d) => parse_date(d).map_err(|e| FormError::msg(e, "date")),
    }
}

fn flash_text(msg: Option<&str>) -> Option<String> {
    let t = match msg? {
        "welcome" => "Welcome! Add the plate of your vehicle to buy passes.",
        "vehicle-added" => "Vehicle added.",
        "vehicle-removed" => "Vehicle removed.",
        "topped-up" => "Your wallet was topped up.",
        "top-up-pending" => "Your top-up is waiting for the payment provider's confirmation.",
        "signed-out" => "You are signed out.",
        _ => return None,
    };
    Some(t.to_string())
}

// ---------------------------------------------------------------- home, sign up, sign in

#[derive(Template)]
#[template(path = "home.html")]
struct HomePage {
    l: Layout,
}

pub async fn home(Viewer(user): Viewer, Query(q): Query<MsgQuery>) -> PageResult {
    if let Some(u) = user {
        return Ok(see_other(home_of(u.role)));
    }
    render(&HomePage {
        l: Layout::new(None, "home").flash(flash_text(q.msg.as_deref())),
    })
}

#[derive(Deserialize, Default)]
pub struct MsgQuery {
    pub msg: Option<String>,
}

#[derive(Template)]
#[template(path = "signup.html")]
struct SignupPage {
    l: Layout,
    error: FormError,
    email: String,
    name: String,
}

#[derive(Deserialize)]
pub struct SignupForm {
    #[serde(default)]
    email: String,
    #[serde(default)]
    name: String,
    #[serde(default)]
    password: String,
}

pub async fn signup_form(Viewer(user): Viewer) -> PageResult {
    if let Some(u) = user {
        return Ok(see_other(home_of(u.role)));
    }
    render(&SignupPage {
        l: Layout::new(None, "signup"),
        error: FormError::default(),
        email: String::new(),
        name: String::new(),
    })
}

pub async fn signup(
    State(state): State<AppState>,
    ClientIp(ip): ClientIp,
    CsrfForm(f): CsrfForm<SignupForm>,
) -> PageResult {
    let again_with = |status: StatusCode, e: FormError| {
        render_status(
            status,
            &SignupPage {
                l: Layout::new(None, "signup"),
                error: e,
                email: f.email.clone(),
                name: f.name.clone(),
            },
        )
    };
    let again = |e: FormError| again_with(StatusCode::UNPROCESSABLE_ENTITY, e);
    if let Err(s) = state.signup_limiter.check(ip) {
        let mut r = again_with(
            StatusCode::TOO_MANY_REQUESTS,
            FormError::msg(
                format!("Too many sign-ups from this address. Try again in {s} seconds."),
                "email",
            ),
        )?;
        r.headers_mut()
            .insert(header::RETRY_AFTER, axum::http::HeaderValue::from(s));
        return Ok(r);
    }
    if f.email.len() > 254 || f.password.len() > 1024 {
        return again(FormError::msg("That is too long.", "email"));
    }
    let made = auth::create_user(
        &state.pool,
        &f.email,
        &f.password,
        &f.name,
        Role::Driver,
        state.clock.now(),
    )
    .await;
    let user = match made.map_err(AppError::from) {
        Ok(u) => u,
        Err(e @ (AppError::Invalid { .. } | AppError::Conflict { .. })) => {
            return again(FormError::from_app(&e))
        }
        Err(AppError::Busy { retry_after_s }) => {
            let mut r = again_with(
                StatusCode::SERVICE_UNAVAILABLE,
                FormError::msg(
                    format!("We are busy right now. Try again in {retry_after_s} seconds."),
                    "email",
                ),
            )?;
            r.headers_mut().insert(
                header::RETRY_AFTER,
                axum::http::HeaderValue::from(retry_after_s),
            );
            return Ok(r);
        }
        Err(e) => return Err(e.into()),
    };
    let (token, _) = web_auth::open_session(&state, user.id).await?;
    let mut resp = see_other("/vehicles?msg=welcome");
    resp.headers_mut()
        .insert(header::SET_COOKIE, web_auth::session_cookie(&state, &token));
    Ok(resp)
}

#[derive(Template)]
#[template(path = "login.html")]
struct LoginPage {
    l: Layout,
    error: FormError,
    email: String,
    next: String,
}

#[derive(Deserialize, Default)]
pub struct LoginQuery {
    next: Option<String>,
    msg: Option<String>,
}

#[derive(Deserialize)]
pub struct LoginForm {
    #[serde(default)]
    email: String,
    #[serde(default)]
    password: String,
    #[serde(default)]
    next: String,
}

pub async fn login_form(Viewer(user): Viewer, Query(q): Query<LoginQuery>) -> PageResult {
    if let Some(u) = user {
        return Ok(see_other(
            &safe_next(q.next.as_deref()).unwrap_or_else(|| home_of(u.role).to_string()),
        ));
    }
    let l = Layout::new(None, "login").flash(flash_text(q.msg.as_deref()));
    render(&LoginPage {
        l,
        error: FormError::default(),
        email: String::new(),
        next: safe_next(q.next.as_deref()).unwrap_or_default(),
    })
}

pub async fn login(
    State(state): State<AppState>,
    ClientIp(ip): ClientIp,
    CsrfForm(f): CsrfForm<LoginForm>,
) -> PageResult {
    let again = |status: StatusCode, e: FormError| {
        render_status(
            status,
            &LoginPage {
                l: Layout::new(None, "login"),
                error: e,
                email: f.email.clone(),
                next: safe_next(Some(&f.next)).unwrap_or_default(),
            },
        )
    };
    if let Err(s) = state.login_limiter.check(ip) {
        return again(
            StatusCode::TOO_MANY_REQUESTS,
            FormError::msg(
                format!("Too many attempts. Try again in {s} seconds."),
                "email",
            ),
        );
    }
    if f.email.len() > 254 || f.password.len() > 1024 {
        return again(
            StatusCode::UNAUTHORIZED,
            FormError::msg("Email or password is wrong.", "password"),
        );
    }
    let Some(user) = auth::authenticate(&state.pool, &f.email, &f.password)
        .await
        .map_err(AppError::from)?
    else {
        return again(
            StatusCode::UNAUTHORIZED,
            FormError::msg("Email or password is wrong.", "password"),
        );
    };
    let (token, _) = web_auth::open_session(&state, user.id).await?;
    let to = safe_next(Some(&f.next)).unwrap_or_else(|| home_of(user.role).to_string());
    let mut resp = see_other(&to);
    resp.headers_mut()
        .insert(header::SET_COOKIE, web_auth::session_cookie(&state, &token));
    Ok(resp)
}

#[derive(Deserialize)]
pub struct Empty {}

pub async fn logout(
    State(state): State<AppState>,
    Viewer(user): Viewer,
    headers: axum::http::HeaderMap,
    CsrfForm(_): CsrfForm<Empty>,
) -> PageResult {
    if user.is_some() {
        if let Some((token, _)) = web_auth::request_token(&headers) {
            let hash = auth::token_hash(&state.config.session_secret, &token);
            auth::end_session(&state.pool, &state.sessions, &hash)
                .await
                .map_err(AppError::from)?;
        }
    }
    let mut resp = see_other("/login?msg=signed-out");
    resp.headers_mut()
        .insert(header::SET_COOKIE, web_auth::clear_cookie());
    Ok(resp)
}

// ---------------------------------------------------------------- vehicles

#[derive(Template)]
#[template(path = "vehicles.html")]
struct VehiclesPage {
    l: Layout,
    vehicles: Vec<crate::domain::vehicles::Vehicle>,
    error: FormError,
    plate: String,
    label: String,
}

pub async fn vehicles(
    State(state): State<AppState>,
    DriverPage(u): DriverPage,
    Query(q): Query<MsgQuery>,
) -> PageResult {
    let vehicles = crate::domain::vehicles::list_vehicles(&state.pool, u.id)
        .await
        .map_err(AppError::from)?;
    render(&VehiclesPage {
        l: Layout::new(Some(&u), "vehicles").flash(flash_text(q.msg.as_deref())),
        vehicles,
        error: FormError::default(),
        plate: String::new(),
        label: String::new(),
    })
}

#[derive(Deserialize)]
pub struct VehicleForm {
    #[serde(default)]
    plate: String,
    #[serde(default)]
    label: String,
}

pub async fn add_vehicle(
    State(state): State<AppState>,
    DriverPage(u): DriverPage,
    CsrfForm(f): CsrfForm<VehicleForm>,
) -> PageResult {
    let added = crate::domain::vehicles::add_vehicle(
        &state.pool,
        u.id,
        &f.plate,
        Some(&f.label),
        state.clock.now(),
    )
    .await;
    match added.map_err(AppError::from) {
        Ok(_) => Ok(see_other("/vehicles?msg=vehicle-added")),
        Err(e @ (AppError::Invalid { .. } | AppError::Conflict { .. })) => {
            let vehicles = crate::domain::vehicles::list_vehicles(&state.pool, u.id)
                .await
                .map_err(AppError::from)?;
            render_status(
                StatusCode::UNPROCESSABLE_ENTITY,
                &VehiclesPage {
                    l: Layout::new(Some(&u), "vehicles"),
                    vehicles,
                    error: FormError::from_app(&e),
                    plate: f.plate,
                    label: f.label,
                },
            )
        }
        Err(e) => Err(e.into()),
    }
}

pub async fn remove_vehicle(
    State(state): State<AppState>,
    DriverPage(u): DriverPage,
    Path(id): Path<String>,
    CsrfForm(_): CsrfForm<Empty>,
) -> PageResult {
    let id = Uuid::parse_str(&id).map_err(|_| PageError::not_found("vehicle").for_user(&u))?;
    let r = sqlx::query(
        "UPDATE vehicles SET removed_at = $3 WHERE id = $1 AND user_id = $2 AND removed_at IS NULL",
    )
    .bind(id)
    .bind(u.id)
    .bind(state.clock.now())
    .execute(&state.pool)
    .await
    .map_err(AppError::from)?;
    if r.rows_affected() == 0 {
        return Err(PageError::not_found("vehicle").for_user(&u));
    }
    Ok(see_other("/vehicles?msg=vehicle-removed"))
}

// ---------------------------------------------------------------- zone map

/// One zone's row on the map page.
pub struct ZoneRow {
    pub code: String,
    pub name: String,
    pub price: String,
    pub state: String,
    pub min_price: String,
}

#[derive(Template)]
#[template(path = "zones.html")]
struct ZonesPage {
    l: Layout,
    date: String,
    day: String,
    hour: u32,
    /// The chosen local hour with the zone's abbreviation (`08:00–09:00 EDT`).
    hour_label: String,
    hours: Vec<u32>,
    map_svg: String,
    rows: Vec<ZoneRow>,
    error: FormError,
    legend: Vec<(String, String)>,
}

#[derive(Deserialize, Default)]
pub struct ZonesQuery {
    date: Option<String>,
    hour: Option<String>,
}

/// Colour of a price on the map (light = cheap, dark = expensive), and whether text goes white.
fn price_fill(price: i64, lo: i64, hi: i64) -> (String, bool) {
    let t = if hi > lo {
        (price - lo) as f64 / (hi - lo) as f64
    } else {
        0.3
    };
    let t = 0.1 + 0.8 * t;
    (svg::ramp(t), svg::ramp_is_dark(t))
}

pub const SOLD_OUT_FILL: &str = "#344054";
pub const OFF_SALE_FILL: &str = "#eaecf0";

/// The map of zones for one hour: each zone coloured by that hour's price, sold out, or not on sale.
pub async fn zone_map_cells(
    state: &AppState,
    zones: &[Zone],
    date: NaiveDate,
    hour: u32,
    link: &(dyn Fn(&Zone) -> String + Sync),
) -> Result<(Vec<MapCell>, Vec<ZoneRow>), AppError> {
    let now = state.clock.now();
    let mut per_zone: Vec<(Zone, Vec<Slot>)> = Vec::new();
    for z in zones {
        let code = ZoneCode::parse(&z.code).map_err(|e| AppError::Internal(anyhow::anyhow!(e)))?;
        let slots =
            zones::slots_for_day(&state.pool, &state.config.city_tz, &code, date, now).await?;
        per_zone.push((z.clone(), slots));
    }
    // The slot at that local hour (none when the clocks skip it; the first of a repeated hour).
    let at = state.config.city_tz.slot_at(date, hour);
    let now = state.clock.now();
    // The colour scale spans the prices of the hour shown (so that the legend's ends match).
    let prices: Vec<i64> = per_zone
        .iter()
        .flat_map(|(_, s)| s.iter())
        .filter(|s| {
            s.status == SlotStatus::Published
                && Some(s.start) == at
                && s.end > now
                && s.available > 0
        })
        .map(|s| s.price_cents)
        .collect();
    let lo = prices.iter().copied().min().unwrap_or(0);
    let hi = prices.iter().copied().max().unwrap_or(0);
    let mut cells = Vec::new();
    let mut rows = Vec::new();
    for (z, slots) in &per_zone {
        let slot = slots.iter().find(|s| Some(s.start) == at);
        let min_price = slots
            .iter()
            .filter(|s| s.status == SlotStatus::Published && s.end > now)
            .map(|s| s.price_cents)
            .min();
        let (label, fill, dark, st) = match slot {
            Some(s) if s.status == SlotStatus::Published && s.end <= now => (
                "Over".to_string(),
                OFF_SALE_FILL.to_string(),
                false,
                "This hour is over".to_string(),
            ),
            Some(s) if s.status == SlotStatus::Published && s.available == 0 => (
                "Sold out".to_string(),
                SOLD_OUT_FILL.to_string(),
                true,
                "Sold out".to_string(),
            ),
            Some(s) if s.status == SlotStatus::Published => {
                let (f, d) = price_fill(s.price_cents, lo, hi);
                (money(s.price_cents), f, d, format!("{} left", s.available))
            }
            _ => (
                "Not on sale".to_string(),
                OFF_SALE_FILL.to_string(),
                false,
                "Not on sale".to_string(),
            ),
        };
        rows.push(ZoneRow {
            code: z.code.clone(),
            name: z.name.clone(),
            price: slot
                .filter(|s| s.status == SlotStatus::Published)
                .map(|s| money(s.price_cents))
                .unwrap_or_else(|| "—".into()),
            state: st,
            min_price: min_price.map(money).unwrap_or_else(|| "—".into()),
        });
        cells.push(MapCell {
            row: z.grid_row,
            col: z.grid_col,
            code: z.code.clone(),
            name: z.name.clone(),
            label,
            fill,
            dark,
            href: Some(link(z)),
        });
    }
    Ok((cells, rows))
}

fn legend(zones_lo_hi: Option<(i64, i64)>) -> Vec<(String, String)> {
    let mut v = Vec::new();
    if let Some((lo, hi)) = zones_lo_hi {
        v.push((svg::ramp(0.1), format!("cheapest ({})", money(lo))));
        v.push((svg::ramp(0.9), format!("most expensive ({})", money(hi))));
    }
    v.push((SOLD_OUT_FILL.to_string(), "sold out".into()));
    v.push((OFF_SALE_FILL.to_string(), "not on sale".into()));
    v
}

pub async fn zone_map(
    State(state): State<AppState>,
    DriverPage(u): DriverPage,
    Query(q): Query<ZonesQuery>,
) -> PageResult {
    let now = state.clock.now();
    let mut error = FormError::default();
    let tz = state.config.city_tz;
    let date = date_param(&state, q.date.as_deref()).unwrap_or_else(|e| {
        error = e;
        tz.date_of(now)
    });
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
    let zones = zones::list_zones(&state.pool)
        .await
        .map_err(AppError::from)?;
    let date_s = date.to_string();
    let (cells, rows) = zone_map_cells(&state, &zones, date, hour, &|z| {
        format!("/zones/{}?date={}", z.code, date_s)
    })
    .await?;
    let prices: Vec<i64> = rows
        .iter()
        .filter(|r| r.state.ends_with(" left"))
        .filter_map(|r| parse_dollars(&r.price))
        .collect();
    let lohi = if prices.is_empty() {
        None
    } else {
        Some((*prices.iter().min().unwrap(), *prices.iter().max().unwrap()))
    };
    let hour_label = local_hour_label(&tz, date, hour);
    let title = format!(
        "Zones on {} at {}: price per hour or sold out",
        day_label(date),
        hour_label
    );
    let map_svg = svg::zone_map("zone-map", &title, &cells);
    render(&ZonesPage {
        l: Layout::new(Some(&u), "zones"),
        date: date_s,
        day: day_label(date),
        hour,
        hour_label,
        hours: (0..24).collect(),
        map_svg,
        rows,
        error,
        legend: legend(lohi),
    })
}

// ---------------------------------------------------------------- one zone, one day

pub struct SlotRow {
    pub start: String,
    pub hours: String,
    pub price: String,
    pub available: i32,
    pub state: String,
    pub buyable: bool,
    pub with_pass: String,
    pub without_pass: String,
}

#[derive(Template)]
#[template(path = "zone_day.html")]
struct ZoneDayPage {
    l: Layout,
    zone: Zone,
    date: String,
    day: String,
    prev: String,
    next: String,
    slots: Vec<SlotRow>,
    vehicles: Vec<crate::domain::vehicles::Vehicle>,
    error: FormError,
    chosen_start: String,
    chosen_vehicle: String,
}

#[derive(Deserialize, Default)]
pub struct DayQuery {
    date: Option<String>,
}

fn delay(v: f64) -> String {
    format!("{v:.0} s/km")
}

/// A local hour of a day as the hour pickers show it: `08:00–09:00 EDT`, or a note when the
/// clocks skip it.
pub fn local_hour_label(tz: &CityTz, date: NaiveDate, hour: u32) -> String {
    match tz.slot_at(date, hour) {
        Some(at) => tz.hour_range(at),
        None => format!("{hour:02}:00 (skipped: the clocks go forward)"),
    }
}

pub fn slot_rows(tz: &CityTz, slots: &[Slot], now: DateTime<Utc>) -> Vec<SlotRow> {
    slots
        .iter()
        .map(|s| {
            let (state, buyable) = if s.status != SlotStatus::Published {
                ("Not on sale".to_string(), false)
            } else if s.end <= now {
                ("Over".to_string(), false)
            } else if s.available == 0 {
                ("Sold out".to_string(), false)
            } else {
                (format!("{} left", s.available), true)
            };
            SlotRow {
                start: s.start.to_rfc3339(),
                hours: hour_range(tz, s.start),
                price: money(s.price_cents),
                available: s.available,
                state,
                buyable,
                with_pass: s
                    .forecast
                    .as_ref()
                    .map(|f| delay(f.entitled_s_per_km))
                    .unwrap_or_else(|| "—".into()),
                without_pass: s
                    .forecast
                    .as_ref()
                    .map(|f| delay(f.without_pass_s_per_km))
                    .unwrap_or_else(|| "—".into()),
            }
        })
        .collect()
}

async fn find_zone(state: &AppState, code: &str) -> Result<Option<Zone>, AppError> {
    let code = code.trim().to_ascii_uppercase();
    Ok(zones::list_zones(&state.pool)
        .await?
        .into_iter()
        .find(|z| z.code == code))
}

async fn render_zone_day(
    state: &AppState,
    u: &crate::domain::auth::CurrentUser,
    code: &str,
    date: NaiveDate,
    error: FormError,
    status: StatusCode,
    chosen: (String, String),
) -> PageResult {
    let Some(zone) = find_zone(state, code).await? else {
        return Err(PageError::not_found("zone").for_user(u));
    };
    let zc = ZoneCode::parse(&zone.code).map_err(|e| AppError::Internal(anyhow::anyhow!(e)))?;
    let slots = zones::slots_for_day(
        &state.pool,
        &state.config.city_tz,
        &zc,
        date,
        state.clock.now(),
    )
    .await
    .map_err(AppError::from)?;
    let vehicles = crate::domain::vehicles::list_vehicles(&state.pool, u.id)
        .await
        .map_err(AppError::from)?;
    let rows = slot_rows(&state.config.city_tz, &slots, state.clock.now());
    let chosen_vehicle = if chosen.1.is_empty() {
        vehicles
            .first()
            .map(|v| v.id.to_string())
            .unwrap_or_default()
    } else {
        chosen.1
    };
    let page = ZoneDayPage {
        l: Layout::new(Some(u), "zones"),
        zone,
        date: date.to_string(),
        day: day_label(date),
        prev: (date - Duration::days(1)).to_string(),
        next: (date + Duration::days(1)).to_string(),
        slots: rows,
        vehicles,
        error,
        chosen_start: chosen.0,
        chosen_vehicle,
    };
    render_status(status, &page)
}

pub async fn zone_day(
    State(state): State<AppState>,
    DriverPage(u): DriverPage,
    Path(code): Path<String>,
    Query(q): Query<DayQuery>,
) -> PageResult {
    let (date, error) = match date_param(&state, q.date.as_deref()) {
        Ok(d) => (d, FormError::default()),
        Err(e) => (today(&state), e),
    };
    render_zone_day(
        &state,
        &u,
        &code,
        date,
        error,
        StatusCode::OK,
        (String::new(), String::new()),
    )
    .await
}

// ---------------------------------------------------------------- quotes and buying

#[derive(Deserialize)]
pub struct QuoteForm {
    #[serde(default)]
    zone: String,
    #[serde(default)]
    start: String,
    #[serde(default)]
    vehicle_id: String,
}

pub async fn post_quote(
    State(state): State<AppState>,
    DriverPage(u): DriverPage,
    CsrfForm(f): CsrfForm<QuoteForm>,
) -> PageResult {
    let missing = if f.start.trim().is_empty() {
        Some(FormError::msg("Choose an hour.", "start"))
    } else if f.vehicle_id.trim().is_empty() {
        Some(FormError::msg(
            "Choose a vehicle (add one on the Vehicles page first).",
            "vehicle_id",
        ))
    } else {
        None
    };
    let date = crate::domain::parse_instant(&f.start)
        .map(|t| state.config.city_tz.date_of(t))
        .unwrap_or_else(|_| today(&state));
    if let Some(e) = missing {
        return render_zone_day(
            &state,
            &u,
            &f.zone,
            date,
            e,
            StatusCode::UNPROCESSABLE_ENTITY,
            (f.start.clone(), f.vehicle_id.clone()),
        )
        .await;
    }
    let (now, ttl_s) = (state.clock.now(), state.config.quote_ttl_s);
    match crate::domain::quotes::create_quote(
        &state.pool,
        now,
        ttl_s,
        u.id,
        &f.zone,
        &f.start,
        &f.vehicle_id,
    )
    .await
    .map_err(AppError::from)
    {
        Ok(q) => Ok(see_other(&format!("/quotes/{}", q.id))),
        Err(e @ (AppError::Invalid { .. } | AppError::Conflict { .. } | AppError::NotFound(_))) => {
            let status = if e.status().is_client_error() {
                e.status()
            } else {
                StatusCode::UNPROCESSABLE_ENTITY
            };
            render_zone_day(
                &state,
                &u,
                &f.zone,
                date,
                FormError::from_app(&e),
                status,
                (f.start.clone(), f.vehicle_id.clone()),
            )
            .await
        }
        Err(e) => Err(e.into()),
    }
}

#[derive(sqlx::FromRow)]
struct QuoteRow {
    id: Uuid,
    zone: String,
    #[sqlx(rename = "start_at")]
    start: DateTime<Utc>,
    price_cents: i64,
    status: crate::domain::QuoteStatus,
    expires_at: DateTime<Utc>,
    vehicle_id: Uuid,
    plate: String,
}

async fn load_quote(
    state: &AppState,
    user_id: Uuid,
    id: Uuid,
) -> Result<Option<QuoteRow>, AppError> {
    Ok(sqlx::query_as::<_, QuoteRow>("SELECT q.id, q.zone, q.start_at, q.price_cents, q.status, q.expires_at, q.vehicle_id, v.plate FROM quotes q JOIN vehicles v ON v.id = q.vehicle_id WHERE q.id = $1 AND q.user_id = $2")
        .bind(id)
        .bind(user_id)
        .fetch_optional(&state.pool)
        .await?)
}

#[derive(Template)]
#[template(path = "quote.html")]
struct QuotePage {
    l: Layout,
    id: String,
    zone: String,
    zone_name: String,
    when: String,
    start: String,
    date: String,
    plate: String,
    vehicle_id: String,
    price: String,
    balance: String,
    short_by: String,
    expires_at: String,
    remaining_s: i64,
    remaining: String,
    open: bool,
    used: bool,
    idempotency_key: String,
    with_pass: String,
    without_pass: String,
    non_entitled: String,
    saving: String,
    has_forecast: bool,
    error: FormError,
}

async fn render_quote(
    state: &AppState,
    u: &crate::domain::auth::CurrentUser,
    id: Uuid,
    error: FormError,
    status: StatusCode,
) -> PageResult {
    let Some(q) = load_quote(state, u.id, id).await? else {
        return Err(PageError::not_found("quote").for_user(u));
    };
    let now = state.clock.now();
    let remaining_s = (q.expires_at - now).num_seconds().max(0);
    let open = q.status == QuoteStatus::Open && remaining_s > 0;
    let zone = find_zone(state, &q.zone).await?;
    let zc = ZoneCode::parse(&q.zone).map_err(|e| AppError::Internal(anyhow::anyhow!(e)))?;
    let tz = &state.config.city_tz;
    let forecast = zones::slots_for_day(&state.pool, tz, &zc, tz.date_of(q.start), now)
        .await
        .map_err(AppError::from)?
        .into_iter()
        .find(|s| s.start == q.start)
        .and_then(|s| s.forecast);
    let balance: i64 = sqlx::query_scalar("SELECT balance FROM accounts WHERE user_id = $1")
        .bind(u.id)
        .fetch_optional(&state.pool)
        .await
        .map_err(AppError::from)?
        .unwrap_or(0);
    let page = QuotePage {
        l: Layout::new(Some(u), "zones"),
        id: q.id.to_string(),
        zone: q.zone.clone(),
        zone_name: zone.map(|z| z.name).unwrap_or_default(),
        when: when(&state.config.city_tz, q.start),
        start: q.start.to_rfc3339(),
        date: state.config.city_tz.date_of(q.start).to_string(),
        plate: q.plate,
        vehicle_id: q.vehicle_id.to_string(),
        price: money(q.price_cents),
        balance: money(balance),
        short_by: if balance < q.price_cents {
            money(q.price_cents - balance)
        } else {
            String::new()
        },
        expires_at: stamp(&state.config.city_tz, q.expires_at),
        remaining_s,
        remaining: format!("{}:{:02}", remaining_s / 60, remaining_s % 60),
        open,
        used: q.status == QuoteStatus::Used,
        idempotency_key: Uuid::new_v4().to_string(),
        with_pass: forecast
            .as_ref()
            .map(|f| delay(f.entitled_s_per_km))
            .unwrap_or_default(),
        without_pass: forecast
            .as_ref()
            .map(|f| delay(f.without_pass_s_per_km))
            .unwrap_or_default(),
        non_entitled: forecast
            .as_ref()
            .map(|f| delay(f.non_entitled_s_per_km))
            .unwrap_or_default(),
        saving: forecast
            .as_ref()
            .map(|f| delay((f.non_entitled_s_per_km - f.entitled_s_per_km).max(0.0)))
            .unwrap_or_default(),
        has_forecast: forecast.is_some(),
        error,
    };
    render_status(status, &page)
}

pub async fn quote(
    State(state): State<AppState>,
    DriverPage(u): DriverPage,
    Path(id): Path<String>,
) -> PageResult {
    let id = Uuid::parse_str(&id).map_err(|_| PageError::not_found("quote").for_user(&u))?;
    render_quote(&state, &u, id, FormError::default(), StatusCode::OK).await
}

#[derive(Deserialize)]
pub struct BuyForm {
    #[serde(default)]
    idempotency_key: String,
}

pub async fn buy(
    State(state): State<AppState>,
    DriverPage(u): DriverPage,
    Path(id): Path<String>,
    CsrfForm(f): CsrfForm<BuyForm>,
) -> PageResult {
    let quote_id = Uuid::parse_str(&id).map_err(|_| PageError::not_found("quote").for_user(&u))?;
    let key = match crate::domain::passes::check_idempotency_key(Some(&f.idempotency_key)) {
        Ok(k) => format!("web-{k}"),
        Err(_) => {
            return render_quote(
                &state,
                &u,
                quote_id,
                FormError::msg("The form was incomplete; please try again.", ""),
                StatusCode::BAD_REQUEST,
            )
            .await
        }
    };
    let now = state.clock.now();
    match crate::domain::passes::purchase(
        &state.pool,
        &state.feed_cache,
        now,
        u.id,
        &key,
        &quote_id.to_string(),
    )
    .await
    .map_err(AppError::from)
    {
        Ok(p) => {
            let pass_id = p
                .body
                .get("id")
                .and_then(|v| v.as_str())
                .unwrap_or_default()
                .to_string();
            Ok(see_other(&format!("/passes/{pass_id}?msg=bought")))
        }
        Err(e @ (AppError::Invalid { .. } | AppError::Conflict { .. } | AppError::NotFound(_))) => {
            let status = e.status();
            let mut fe = FormError::from_app(&e);
            if status == StatusCode::PAYMENT_REQUIRED {
                fe.message =
                    "Your wallet balance does not cover this pass. Top up below, then buy.".into();
            }
            render_quote(&state, &u, quote_id, fe, status).await
        }
        Err(e) => Err(e.into()),
    }
}

// ---------------------------------------------------------------- passes and receipts

pub struct PassRow {
    pub id: String,
    pub zone: String,
    pub when: String,
    pub plate: String,
    pub price: String,
    pub status: String,
    pub cancellable: bool,
    pub upcoming: bool,
}

#[derive(Template)]
#[template(path = "passes.html")]
struct PassesPage {
    l: Layout,
    passes: Vec<PassRow>,
    error: FormError,
}

#[derive(Deserialize, Default)]
pub struct PassesQuery {
    cancelled: Option<String>,
}

async fn render_passes(
    state: &AppState,
    u: &crate::domain::auth::CurrentUser,
    flash: Option<String>,
    error: FormError,
    status: StatusCode,
) -> PageResult {
    let now = state.clock.now();
    let passes = crate::domain::passes::list_passes(&state.pool, u.id)
        .await
        .map_err(AppError::from)?
        .into_iter()
        .map(|p| PassRow {
            id: p.id.to_string(),
            zone: p.zone.clone(),
            when: when(&state.config.city_tz, p.start),
            plate: p.plate.clone(),
            price: money(p.price_cents),
            cancellable: p.status == PassStatus::Active && p.start > now,
            upcoming: p.end > now,
            status: match p.status {
                PassStatus::Active if p.end <= now => "Used".to_string(),
                PassStatus::Active if p.start <= now => "Active now".to_string(),
                PassStatus::Active => "Upcoming".to_string(),
                PassStatus::Cancelled => "Cancelled, refunded".to_string(),
            },
        })
        .collect();
    render_status(
        status,
        &PassesPage {
            l: Layout::new(Some(u), "passes").flash(flash),
            passes,
            error,
        },
    )
}

pub async fn passes(
    State(state): State<AppState>,
    DriverPage(u): DriverPage,
    Query(q): Query<PassesQuery>,
) -> PageResult {
    let mut flash = None;
    if let Some(id) = q.cancelled.as_deref().and_then(|s| Uuid::parse_str(s).ok()) {
        if let Ok(p) = crate::domain::passes::get_pass(&state.pool, u.id, id).await {
            let route = match p.route_id {
                Some(r) => crate::domain::route_passes::get_route(&state.pool, u.id, r)
                    .await
                    .ok(),
                None => None,
            };
            if p.status == PassStatus::Cancelled {
                let when = when(&state.config.city_tz, p.start);
                flash =
                    Some(match route {
                        // Cancelling one pass of a route cancels the route whole.
                        Some(r) => {
                            format!(
                        "Route through {} on {when} cancelled. {} was refunded to your wallet.",
                        r.passes.iter().map(|p| p.zone.as_str()).collect::<Vec<_>>().join(", "),
                        money(r.total_cents)
                    )
                        }
                        None => format!(
                            "Pass for zone {} on {when} cancelled. {} was refunded to your wallet.",
                            p.zone,
                            money(p.price_cents)
                        ),
                    });
            }
        }
    }
    render_passes(&state, &u, flash, FormError::default(), StatusCode::OK).await
}

pub async fn cancel(
    State(state): State<AppState>,
    DriverPage(u): DriverPage,
    Path(id): Path<String>,
    CsrfForm(_): CsrfForm<Empty>,
) -> PageResult {
    let id = Uuid::parse_str(&id).map_err(|_| PageError::not_found("pass").for_user(&u))?;
    let now = state.clock.now();
    match crate::domain::passes::cancel(&state.pool, &state.feed_cache, now, u.id, id)
        .await
        .map_err(AppError::from)
    {
        Ok(p) => Ok(see_other(&format!("/passes?cancelled={}", p.id))),
        Err(e @ AppError::Conflict { .. }) => {
            render_passes(&state, &u, None, FormError::from_app(&e), e.status()).await
        }
        Err(e) => Err(PageError::from(e).for_user(&u)),
    }
}

#[derive(Template)]
#[template(path = "receipt.html")]
struct ReceiptPage {
    l: Layout,
    pass: crate::domain::passes::Pass,
    zone_name: String,
    when: String,
    price: String,
    /// The low-income discount and the list price ("" without a discount).
    discount: String,
    list_price: String,
    bought_at: String,
    purchase_ref: String,
    refund_ref: String,
    cancelled_at: String,
    status: String,
}

pub async fn receipt(
    State(state): State<AppState>,
    DriverPage(u): DriverPage,
    Path(id): Path<String>,
    Query(q): Query<MsgQuery>,
) -> PageResult {
    let id = Uuid::parse_str(&id).map_err(|_| PageError::not_found("pass").for_user(&u))?;
    let pass = match crate::domain::passes::get_pass(&state.pool, u.id, id).await {
        Ok(p) => p,
        Err(crate::domain::passes::PurchaseError::UnknownPass) => {
            return Err(PageError::not_found("pass").for_user(&u))
        }
        Err(e) => return Err(AppError::from(e).into()),
    };
    let (purchase_ref, refund_ref): (Uuid, Option<Uuid>) =
        sqlx::query_as("SELECT purchase_transaction, refund_transaction FROM passes WHERE id = $1")
            .bind(id)
            .fetch_one(&state.pool)
            .await
            .map_err(AppError::from)?;
    let zone_name = find_zone(&state, &pass.zone)
        .await?
        .map(|z| z.name)
        .unwrap_or_default();
    let flash =
        (q.msg.as_deref() == Some("bought")).then(|| "Thank you! Your pass is booked.".to_string());
    let page = ReceiptPage {
        l: Layout::new(Some(&u), "passes").flash(flash),
        zone_name,
        when: when(&state.config.city_tz, pass.start),
        price: money(pass.price_cents),
        discount: if pass.discount_cents > 0 {
            money(pass.discount_cents)
        } else {
            String::new()
        },
        list_price: money(pass.price_cents + pass.discount_cents),
        bought_at: stamp(&state.config.city_tz, pass.created_at),
        purchase_ref: purchase_ref.to_string(),
        refund_ref: refund_ref.map(|r| r.to_string()).unwrap_or_default(),
        cancelled_at: pass
            .cancelled_at
            .map(|t| stamp(&state.config.city_tz, t))
            .unwrap_or_default(),
        status: if pass.status == PassStatus::Cancelled {
            "Cancelled and refunded".into()
        } else {
            "Paid".into()
        },
        pass,
    };
    render(&page)
}

// ---------------------------------------------------------------- wallet

pub struct EntryRow {
    pub at: String,
    pub kind: String,
    pub memo: String,
    pub amount: String,
    pub credit: bool,
}

#[derive(Template)]
#[template(path = "wallet.html")]
struct WalletPage {
    l: Layout,
    balance: String,
    entries: Vec<EntryRow>,
    totals: Vec<(String, String, usize)>,
    error: FormError,
    amount: String,
    next: String,
    rebates: Vec<super::statements::RebateRow>,
    /// Months with a statement (newest first).
    statements: Vec<String>,
    /// A fresh Idempotency-Key per rendered form: submitting it twice tops up once.
    top_up_key: String,
    /// (when, amount) of top-ups waiting for the payment provider.
    pending: Vec<(String, String)>,
    test_payments: bool,
}

fn kind_label(kind: &str) -> &'static str {
    match kind {
        "top_up" => "Top-up",
        "purchase" => "Purchase",
        "refund" => "Refund",
        "rebate" | "rebate_claimed" => "Rebate",
        _ => "Other",
    }
}

#[derive(Deserialize, Default)]
pub struct WalletQuery {
    msg: Option<String>,
    next: Option<String>,
}

async fn render_wallet(
    state: &AppState,
    u: &crate::domain::auth::CurrentUser,
    flash: Option<String>,
    error: FormError,
    amount: String,
    next: String,
    status: StatusCode,
) -> PageResult {
    let w = crate::domain::wallet::wallet_view(&state.pool, u.id)
        .await
        .map_err(AppError::from)?;
    let mut totals: Vec<(String, String, usize)> = Vec::new();
    for label in ["Top-up", "Purchase", "Refund", "Rebate"] {
        let es: Vec<_> = w
            .entries
            .iter()
            .filter(|e| kind_label(&e.kind) == label)
            .collect();
        let sum: i64 = es.iter().map(|e| e.amount_cents).sum();
        let name = match label {
            "Top-up" => "Top-ups",
            "Purchase" => "Purchases",
            "Refund" => "Refunds",
            _ => "Rebates",
        };
        totals.push((name.to_string(), money(sum.abs()), es.len()));
    }
    let entries = w
        .entries
        .iter()
        .map(|e| EntryRow {
            at: stamp(&state.config.city_tz, e.at),
            kind: kind_label(&e.kind).to_string(),
            memo: e.memo.clone(),
            amount: if e.amount_cents > 0 {
                format!("+{}", money(e.amount_cents))
            } else {
                money(e.amount_cents)
            },
            credit: e.amount_cents > 0,
        })
        .collect();
    let rebates = super::statements::rebate_rows(
        &state.config.city_tz,
        crate::domain::reports::rebates_of(&state.pool, u.id)
            .await
            .map_err(AppError::from)?,
    );
    let statements = super::statements::statement_months(
        &state.config.city_tz,
        state.clock.now(),
        w.entries.iter().map(|e| e.at),
    );
    render_status(
        status,
        &WalletPage {
            l: Layout::new(Some(u), "wallet").flash(flash),
            balance: money(w.balance_cents),
            entries,
            totals,
            error,
            amount,
            next,
            rebates,
            statements,
            top_up_key: Uuid::new_v4().to_string(),
            pending: crate::domain::payments::pending(&state.pool, u.id)
                .await
                .map_err(AppError::from)?
                .into_iter()
                .map(|t| {
                    (
                        stamp(&state.config.city_tz, t.created_at),
                        money(t.amount_cents),
                    )
                })
                .collect(),
            test_payments: state.config.payment_mode() == crate::infra::config::PaymentMode::Test,
        },
    )
}

pub async fn wallet(
    State(state): State<AppState>,
    DriverPage(u): DriverPage,
    Query(q): Query<WalletQuery>,
) -> PageResult {
    render_wallet(
        &state,
        &u,
        flash_text(q.msg.as_deref()),
        FormError::default(),
        String::new(),
        safe_next(q.next.as_deref()).unwrap_or_default(),
        StatusCode::OK,
    )
    .await
}

#[derive(Deserialize)]
pub struct TopUpForm {
    #[serde(default)]
    amount: String,
    #[serde(default)]
    preset: String,
    #[serde(default)]
    next: String,
    #[serde(default)]
    key: String,
}

pub async fn top_up(
    State(state): State<AppState>,
    DriverPage(u): DriverPage,
    CsrfForm(f): CsrfForm<TopUpForm>,
) -> PageResult {
    let raw = if f.preset.trim().is_empty() {
        f.amount.clone()
    } else {
        f.preset.clone()
    };
    let next = safe_next(Some(&f.next)).unwrap_or_default();
    let Some(cents) = parse_dollars(&raw) else {
        return render_wallet(
            &state,
            &u,
            None,
            FormError::msg("Enter an amount in dollars, like 20 or 12.50.", "amount"),
            raw,
            next,
            StatusCode::UNPROCESSABLE_ENTITY,
        )
        .await;
    };
    // A form without its key (an old page) gets one now: it cannot be replayed anyway.
    let key = match f.key.trim() {
        k if !k.is_empty() && k.len() <= 255 && k.chars().all(|c| c.is_ascii_graphic()) => {
            format!("page-{k}")
        }
        _ => format!("page-{}", Uuid::new_v4()),
    };
    let requested = crate::domain::payments::request_top_up(
        &state.pool,
        state.config.payment_mode(),
        u.id,
        &key,
        cents,
        state.clock.now(),
    )
    .await;
    match requested.map_err(AppError::from) {
        Ok(out) if out.top_up.status == crate::domain::TopUpStatus::Pending => {
            Ok(see_other("/wallet?msg=top-up-pending"))
        }
        Ok(_) => Ok(see_other(if next.is_empty() {
            "/wallet?msg=topped-up"
        } else {
            &next
        })),
        Err(e @ (AppError::Invalid { .. } | AppError::Conflict { .. })) => {
            let mut fe = FormError::from_app(&e);
            fe.field = "amount".into();
            if matches!(e, AppError::Invalid { .. }) {
                fe.message = "A top-up is between $0.01 and $1,000.00.".into();
            }
            render_wallet(&state, &u, None, fe, raw, next, e.status()).await
        }
        Err(e) => Err(e.into()),
    }
}
