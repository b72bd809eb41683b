//! Admin pages for authority grants: the grants (newest first, each with an End button while it
//! entitles), and a form to grant a plate for some zones (none checked: every zone) and a period.

use askama::Template;
use axum::extract::{Path, State};
use axum::http::StatusCode;

use super::driver::stamp;
use super::page::{render_status, see_other, AdminPage, CsrfForm, FormError, Layout, PageResult};
use crate::api::error::AppError;
use crate::domain::grants::{NewGrant, KINDS};
use crate::state::AppState;

pub struct GrantRow {
    pub id: String,
    pub plate: String,
    pub kind: String,
    pub level: i16,
    pub zones: String,
    pub from: String,
    pub to: String,
    pub granted_by: String,
    pub note: String,
    /// "active", "upcoming", "ended <when>" or "over".
    pub status: String,
    pub can_end: bool,
}

/// What the form was filled with (kept when it is refused).
#[derive(Default)]
pub struct Filled {
    pub plate: String,
    pub kind: String,
    pub from: String,
    pub to: String,
    pub level: String,
    pub note: String,
    pub zones: Vec<String>,
}

#[derive(Template)]
#[template(path = "admin/grants.html")]
struct GrantsPage {
    l: Layout,
    grants: Vec<GrantRow>,
    /// (code, name, checked)
    zones: Vec<(String, String, bool)>,
    /// (kind, default level, selected)
    kinds: Vec<(String, u8, bool)>,
    error: FormError,
    f: Filled,
    created: Option<String>,
}

fn row(
    tz: &crate::infra::city_clock::CityTz,
    g: crate::domain::grants::Grant,
    now: chrono::DateTime<chrono::Utc>,
) -> GrantRow {
    let status = match (g.ended_at, g.active_until) {
        (Some(at), _) => format!("ended {}", stamp(tz, at)),
        (None, Some(until)) if until <= now => "over".to_string(),
        _ if g.from > now => "upcoming".to_string(),
        _ => "active".to_string(),
    };
    GrantRow {
        id: g.id.to_string(),
        plate: g.plate,
        kind: g.kind,
        level: g.level,
        zones: g
            .zones
            .map(|z| z.join(", "))
            .unwrap_or_else(|| "every zone".into()),
        from: stamp(tz, g.from),
        to: g
            .to
            .map(|t| stamp(tz, t))
            .unwrap_or_else(|| "open-ended".into()),
        granted_by: g.granted_by,
        note: g.note,
        can_end: g.ended_at.is_none() && g.active_until.is_none_or(|u| u > now),
        status,
    }
}

async fn page(
    state: &AppState,
    u: &crate::domain::auth::CurrentUser,
    status: StatusCode,
    error: FormError,
    f: Filled,
    created: Option<String>,
) -> PageResult {
    let now = state.clock.now();
    let grants = crate::domain::grants::list_grants(&state.pool, None, None)
        .await
        .map_err(AppError::from)?
        .into_iter()
        .map(|g| row(&state.config.city_tz, g, now))
        .collect();
    let zones = crate::domain::zones::list_zones(&state.pool)
        .await
        .map_err(AppError::from)?
        .into_iter()
        .map(|z| {
            let on = f.zones.iter().any(|p| p == &z.code);
            (z.code, z.name, on)
        })
        .collect();
    let kinds = KINDS
        .iter()
        .map(|(k, l)| (k.to_string(), *l, f.kind == *k))
        .collect();
    render_status(
        status,
        &GrantsPage {
            l: Layout::new(Some(u), "grants"),
            grants,
            zones,
            kinds,
            error,
            f,
            created,
        },
    )
}

pub async fn show(State(state): State<AppState>, AdminPage(u): AdminPage) -> PageResult {
    page(
        &state,
        &u,
        StatusCode::OK,
        FormError::default(),
        Filled::default(),
        None,
    )
    .await
}

/// A form instant: RFC 3339, or a browser's `datetime-local` value (`YYYY-MM-DDTHH:MM`, the
/// city's local time); empty: None.
fn instant(tz: &crate::infra::city_clock::CityTz, raw: &str) -> Option<String> {
    let raw = raw.trim();
    if raw.is_empty() {
        return None;
    }
    if raw.len() == 16 {
        if let Ok(t) = chrono::NaiveDateTime::parse_from_str(raw, "%Y-%m-%dT%H:%M") {
            if let Some(at) = tz.from_local(t) {
                return Some(at.to_rfc3339());
            }
        }
    }
    Some(raw.to_string())
}

/// The form: `plate`, `kind`, one `zones` field per checked zone, `from`, `to`, `level`, `note`.
pub async fn create(
    State(state): State<AppState>,
    AdminPage(u): AdminPage,
    CsrfForm(fields): CsrfForm<Vec<(String, String)>>,
) -> PageResult {
    let get = |name: &str| {
        fields
            .iter()
            .find(|(k, _)| k == name)
            .map(|(_, v)| v.clone())
            .unwrap_or_default()
    };
    let f = Filled {
        plate: get("plate"),
        kind: get("kind"),
        from: get("from"),
        to: get("to"),
        level: get("level"),
        note: get("note"),
        zones: fields
            .iter()
            .filter(|(k, _)| k == "zones")
            .map(|(_, v)| v.clone())
            .collect(),
    };
    let level = match f.level.trim() {
        "" => None,
        l => match l.parse::<i64>() {
            Ok(n) => Some(n),
            Err(_) => {
                let e = FormError::msg("Level is 1, 2 or 3", "level");
                return page(&state, &u, StatusCode::UNPROCESSABLE_ENTITY, e, f, None).await;
            }
        },
    };
    let req = NewGrant {
        plate: f.plate.clone(),
        kind: f.kind.clone(),
        zones: (!f.zones.is_empty()).then(|| f.zones.clone()),
        from: instant(&state.config.city_tz, &f.from),
        to: instant(&state.config.city_tz, &f.to),
        level,
        note: Some(f.note.clone()),
    };
    match crate::domain::grants::create_grant(
        &state.pool,
        &state.feed_cache,
        state.clock.now(),
        crate::domain::grants::Actor::Admin(&u),
        &req,
    )
    .await
    .map_err(AppError::from)
    {
        Ok(g) => {
            let msg = format!("{} granted ({}, level {})", g.plate, g.kind, g.level);
            page(
                &state,
                &u,
                StatusCode::CREATED,
                FormError::default(),
                Filled::default(),
                Some(msg),
            )
            .await
        }
        Err(e @ AppError::Invalid { .. }) => {
            let mut fe = FormError::from_app(&e);
            if fe.field.starts_with("zones") {
                fe.field = "zones".into();
            }
            page(&state, &u, e.status(), fe, f, None).await
        }
        Err(e) => Err(e.into()),
    }
}

pub async fn end(
    State(state): State<AppState>,
    AdminPage(u): AdminPage,
    Path(id): Path<String>,
    CsrfForm(_): CsrfForm<Vec<(String, String)>>,
) -> PageResult {
    let id = uuid::Uuid::parse_str(id.trim()).map_err(|_| AppError::not_found("grant"))?;
    crate::domain::grants::end_grant(&state.pool, &state.feed_cache, state.clock.now(), &u, id)
        .await
        .map_err(AppError::from)?;
    Ok(see_other("/admin/grants"))
}
