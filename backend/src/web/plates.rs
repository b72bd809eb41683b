//! Admin page: verify drivers' plates (after checking the registration document), which lets
//! their rebates, and the rebates held for the plate in the last 90 days, reach them.

use askama::Template;
use axum::extract::{Path, State};

use super::driver::stamp;
use super::page::{money, render, see_other, AdminPage, CsrfForm, Layout, PageResult};
use crate::api::error::AppError;
use crate::state::AppState;

pub struct PlateRow {
    pub id: String,
    pub plate: String,
    pub owner: String,
    pub added: String,
    pub verified: Option<String>,
    pub held: String,
}

/// A driver and their low-income verification.
pub struct DriverRow {
    pub id: String,
    pub email: String,
    pub name: String,
    pub verified: Option<String>,
}

#[derive(Template)]
#[template(path = "admin/plates.html")]
struct PlatesPage {
    l: Layout,
    rows: Vec<PlateRow>,
    drivers: Vec<DriverRow>,
}

pub async fn show(State(state): State<AppState>, AdminPage(u): AdminPage) -> PageResult {
    let rows = crate::domain::vehicles::list_for_review(&state.pool, 500, state.clock.now())
        .await
        .map_err(AppError::from)?
        .into_iter()
        .map(|v| PlateRow {
            id: v.id.to_string(),
            plate: v.plate,
            owner: v.owner_email,
            added: stamp(&state.config.city_tz, v.created_at),
            verified: v.verified_at.map(|t| stamp(&state.config.city_tz, t)),
            held: money(v.held_cents),
        })
        .collect();
    let drivers = crate::domain::low_income::list_drivers(&state.pool, 500)
        .await
        .map_err(AppError::from)?
        .into_iter()
        .map(|d| DriverRow {
            id: d.user_id.to_string(),
            email: d.email,
            name: d.name,
            verified: d.verified_at.map(|t| stamp(&state.config.city_tz, t)),
        })
        .collect();
    render(&PlatesPage {
        l: Layout::new(Some(&u), "plates"),
        rows,
        drivers,
    })
}

pub async fn verify(
    State(state): State<AppState>,
    AdminPage(u): AdminPage,
    Path(id): Path<String>,
    CsrfForm(_): CsrfForm<Vec<(String, String)>>,
) -> PageResult {
    let id = uuid::Uuid::parse_str(id.trim()).map_err(|_| AppError::not_found("vehicle"))?;
    crate::domain::vehicles::verify_vehicle(&state.pool, &u, id, state.clock.now())
        .await
        .map_err(AppError::from)?;
    Ok(see_other("/admin/plates"))
}

/// Verify (`verified=true`) or revoke (`verified=false`) a driver's low-income status.
pub async fn low_income(
    State(state): State<AppState>,
    AdminPage(u): AdminPage,
    Path(id): Path<String>,
    CsrfForm(f): CsrfForm<Vec<(String, String)>>,
) -> PageResult {
    let id = uuid::Uuid::parse_str(id.trim()).map_err(|_| AppError::not_found("user"))?;
    let verified = f.iter().any(|(k, v)| k == "verified" && v == "true");
    crate::domain::low_income::set_low_income(&state.pool, &u, id, verified, state.clock.now())
        .await
        .map_err(AppError::from)?;
    Ok(see_other("/admin/plates#low-income"))
}
