//! Admin pages for the city's traffic controllers: create a device for some zones (its token is
//! shown once), list devices, revoke one.

use askama::Template;
use axum::extract::{Path, State};
use axum::http::StatusCode;

use super::driver::stamp;
use super::page::{render_status, see_other, AdminPage, CsrfForm, FormError, Layout, PageResult};
use crate::api::error::AppError;
use crate::state::AppState;

pub struct DeviceRow {
    pub id: String,
    pub name: String,
    pub zones: String,
    pub created: String,
    pub revoked: Option<String>,
}

#[derive(Template)]
#[template(path = "admin/devices.html")]
struct DevicesPage {
    l: Layout,
    devices: Vec<DeviceRow>,
    zones: Vec<(String, String, bool)>,
    error: FormError,
    name: String,
    /// (name, token) of the device just created: shown once.
    created: Option<(String, String)>,
}

async fn page(
    state: &AppState,
    u: &crate::domain::auth::CurrentUser,
    status: StatusCode,
    error: FormError,
    name: String,
    picked: &[String],
    created: Option<(String, String)>,
) -> PageResult {
    let devices = crate::domain::entitlements::list_devices(&state.pool)
        .await
        .map_err(AppError::from)?
        .into_iter()
        .map(|d| DeviceRow {
            id: d.id.to_string(),
            name: d.name,
            zones: d.zones.join(", "),
            created: stamp(&state.config.city_tz, d.created_at),
            revoked: d.revoked_at.map(|t| stamp(&state.config.city_tz, t)),
        })
        .collect();
    let zones = crate::domain::zones::list_zones(&state.pool)
        .await
        .map_err(AppError::from)?
        .into_iter()
        .map(|z| {
            let on = picked.iter().any(|p| p == &z.code);
            (z.code, z.name, on)
        })
        .collect();
    render_status(
        status,
        &DevicesPage {
            l: Layout::new(Some(u), "devices"),
            devices,
            zones,
            error,
            name,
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
        String::new(),
        &[],
        None,
    )
    .await
}

/// The form: `name` and one `zones` field per checked zone.
pub async fn create(
    State(state): State<AppState>,
    AdminPage(u): AdminPage,
    CsrfForm(fields): CsrfForm<Vec<(String, String)>>,
) -> PageResult {
    let name = fields
        .iter()
        .find(|(k, _)| k == "name")
        .map(|(_, v)| v.clone())
        .unwrap_or_default();
    let zones: Vec<String> = fields
        .iter()
        .filter(|(k, _)| k == "zones")
        .map(|(_, v)| v.clone())
        .collect();
    match crate::domain::entitlements::create_device(
        &state.pool,
        state.clock.now(),
        &state.config.session_secret,
        &u,
        &name,
        &zones,
    )
    .await
    .map_err(AppError::from)
    {
        Ok(d) => {
            page(
                &state,
                &u,
                StatusCode::CREATED,
                FormError::default(),
                String::new(),
                &[],
                Some((d.name, d.token)),
            )
            .await
        }
        Err(e @ AppError::Invalid { .. }) => {
            let mut fe = FormError::from_app(&e);
            if fe.field.starts_with("zones") {
                fe.field = "zones".into();
            }
            page(&state, &u, e.status(), fe, name, &zones, None).await
        }
        Err(e) => Err(e.into()),
    }
}

pub async fn revoke(
    State(state): State<AppState>,
    AdminPage(u): AdminPage,
    Path(id): Path<String>,
    CsrfForm(_): CsrfForm<Vec<(String, String)>>,
) -> PageResult {
    let id = uuid::Uuid::parse_str(id.trim()).map_err(|_| AppError::not_found("device"))?;
    crate::domain::entitlements::revoke_device(&state.pool, state.clock.now(), &u, id)
        .await
        .map_err(AppError::from)?;
    Ok(see_other("/admin/devices"))
}
