//! Drivers' vehicles. Plates are normalized ([`Plate`]); one account per active plate.

use axum::extract::State;
use axum::http::StatusCode;
use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use uuid::Uuid;

use crate::api::error::{AppError, AppResult};
use crate::api::extract::{ApiJson, ApiPath};
use crate::domain::auth::Driver;
use crate::domain::Plate;
use crate::infra::db::is_unique_violation;
use crate::state::AppState;

#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewVehicle {
    /// 2 to 10 letters or digits (spaces and dashes are dropped, letters upper-cased).
    #[schema(pattern = r"^[A-Za-z0-9]{2,10}$")]
    pub plate: String,
    /// At most 60 printable characters.
    #[serde(default)]
    #[schema(max_length = 60, pattern = r"^[^\x00-\x1f\x7f-\x9f]*$")]
    pub label: Option<String>,
}

#[derive(Debug, Clone, Serialize, utoipa::ToSchema, sqlx::FromRow)]
pub struct Vehicle {
    pub id: Uuid,
    pub plate: String,
    pub label: Option<String>,
    pub created_at: DateTime<Utc>,
    /// Whether an admin verified that the plate belongs to this driver. Rebates reach verified
    /// plates only (an unverified plate's rebates are held, and paid at verification within 90
    /// days); buying a pass needs no verification.
    pub verified: bool,
}

pub async fn add_vehicle(
    state: &AppState,
    user_id: Uuid,
    plate: &str,
    label: Option<&str>,
) -> AppResult<Vehicle> {
    let plate = Plate::parse(plate).map_err(|e| AppError::invalid("plate", e))?;
    let label = match label.map(str::trim).filter(|l| !l.is_empty()) {
        Some(l) if l.chars().count() > 60 || l.chars().any(|c| c.is_control()) => {
            return Err(AppError::invalid(
                "label",
                "a label has at most 60 printable characters",
            ))
        }
        l => l.map(str::to_string),
    };
    let now = state.clock.now();
    let id = Uuid::new_v4();
    let mut tx = state.pool.begin().await?;
    let r = sqlx::query(
        "INSERT INTO vehicles (id, user_id, plate, label, created_at) VALUES ($1, $2, $3, $4, $5)",
    )
    .bind(id)
    .bind(user_id)
    .bind(plate.as_str())
    .bind(&label)
    .bind(now)
    .execute(&mut *tx)
    .await;
    match r {
        Err(e) if is_unique_violation(&e, Some("vehicles_active_plate_uq")) => {
            return Err(AppError::Conflict {
                status: StatusCode::CONFLICT,
                kind: "plate-registered",
                detail: format!("plate {plate} is registered to an account"),
                field: Some("plate".into()),
            })
        }
        r => r?,
    };
    // Unclaimed rebates of the plate wait for its verification (see `verify_vehicle`): a plate
    // registered by anyone but its owner collects nothing.
    tx.commit().await?;
    Ok(Vehicle {
        id,
        plate: plate.to_string(),
        label,
        created_at: now,
        verified: false,
    })
}

pub async fn list_vehicles(state: &AppState, user_id: Uuid) -> AppResult<Vec<Vehicle>> {
    Ok(sqlx::query_as::<_, Vehicle>("SELECT id, plate, label, created_at, verified_at IS NOT NULL AS verified FROM vehicles WHERE user_id = $1 AND removed_at IS NULL ORDER BY created_at").bind(user_id).fetch_all(&state.pool).await?)
}

#[utoipa::path(post, path = "/api/v1/vehicles", request_body = NewVehicle, tag = "vehicles",
    responses((status = 201, body = Vehicle), (status = 409, body = crate::api::error::Problem), (status = 422, body = crate::api::error::Problem)), security(("bearer" = [])))]
pub async fn post_vehicle(
    State(state): State<AppState>,
    Driver(user): Driver,
    ApiJson(req): ApiJson<NewVehicle>,
) -> AppResult<(StatusCode, axum::Json<Vehicle>)> {
    Ok((
        StatusCode::CREATED,
        axum::Json(add_vehicle(&state, user.id, &req.plate, req.label.as_deref()).await?),
    ))
}

#[utoipa::path(get, path = "/api/v1/vehicles", tag = "vehicles", responses((status = 200, body = [Vehicle])), security(("bearer" = [])))]
pub async fn get_vehicles(
    State(state): State<AppState>,
    Driver(user): Driver,
) -> AppResult<axum::Json<Vec<Vehicle>>> {
    Ok(axum::Json(list_vehicles(&state, user.id).await?))
}

pub fn parse_uuid(field: &str, raw: &str) -> AppResult<Uuid> {
    Uuid::parse_str(raw.trim()).map_err(|_| AppError::invalid(field, "expected a UUID"))
}

#[utoipa::path(delete, path = "/api/v1/vehicles/{id}", tag = "vehicles", params(("id" = String, Path)),
    responses((status = 204), (status = 404, body = crate::api::error::Problem)), security(("bearer" = [])))]
pub async fn delete_vehicle(
    State(state): State<AppState>,
    Driver(user): Driver,
    ApiPath(id): ApiPath<String>,
) -> AppResult<StatusCode> {
    let id = parse_uuid("id", &id).map_err(|_| AppError::not_found("vehicle"))?;
    let r = sqlx::query(
        "UPDATE vehicles SET removed_at = $3 WHERE id = $1 AND user_id = $2 AND removed_at IS NULL",
    )
    .bind(id)
    .bind(user.id)
    .bind(state.clock.now())
    .execute(&state.pool)
    .await?;
    if r.rows_affected() == 0 {
        return Err(AppError::not_found("vehicle"));
    }
    Ok(StatusCode::NO_CONTENT)
}

#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct VerifiedVehicle {
    #[serde(flatten)]
    pub vehicle: Vehicle,
    pub user_id: Uuid,
    /// Held rebates of the plate (last 90 days) paid to the owner's wallet by this verification.
    pub rebates_paid_cents: i64,
}

/// Verify a vehicle (an admin checked the registration document; in production a DMV lookup
/// plugs in here), audit-logged, and pay the plate's held rebates of the last 90 days to its
/// owner, in one transaction. Verifying a verified vehicle changes nothing.
pub async fn verify_vehicle(
    state: &AppState,
    actor: &crate::domain::auth::CurrentUser,
    id: Uuid,
) -> AppResult<VerifiedVehicle> {
    let now = state.clock.now();
    let mut tx = state.pool.begin().await?;
    #[derive(sqlx::FromRow)]
    struct Row {
        user_id: Uuid,
        #[sqlx(flatten)]
        vehicle: Vehicle,
    }
    let Row {
        user_id,
        mut vehicle,
    } = sqlx::query_as::<_, Row>(
        "SELECT id, user_id, plate, label, created_at, verified_at IS NOT NULL AS verified FROM vehicles WHERE id = $1 AND removed_at IS NULL FOR UPDATE",
    )
    .bind(id)
    .fetch_optional(&mut *tx)
    .await?
    .ok_or_else(|| AppError::not_found("vehicle"))?;
    let plate_s = vehicle.plate.clone();
    let mut paid = 0;
    if !vehicle.verified {
        sqlx::query("UPDATE vehicles SET verified_at = $2, verified_by = $3 WHERE id = $1")
            .bind(id)
            .bind(now)
            .bind(actor.id)
            .execute(&mut *tx)
            .await?;
        let plate = Plate::parse(&plate_s).map_err(|e| AppError::Internal(anyhow::anyhow!(e)))?;
        paid = crate::domain::settlement::claim_unclaimed(&mut tx, user_id, &plate, now).await?;
        crate::domain::audit::record(
            &mut tx,
            actor,
            "vehicle.verify",
            &id.to_string(),
            serde_json::json!({"plate": plate_s, "user_id": user_id, "rebates_paid_cents": paid}),
            now,
        )
        .await?;
    }
    tx.commit().await?;
    vehicle.verified = true;
    Ok(VerifiedVehicle {
        vehicle,
        user_id,
        rebates_paid_cents: paid,
    })
}

#[utoipa::path(post, path = "/api/v1/admin/vehicles/{id}/verify", tag = "admin", params(("id" = String, Path)),
    responses((status = 200, body = VerifiedVehicle), (status = 404, body = crate::api::error::Problem)), security(("bearer" = [])))]
pub async fn post_verify(
    State(state): State<AppState>,
    crate::domain::auth::Admin(admin): crate::domain::auth::Admin,
    ApiPath(id): ApiPath<String>,
) -> AppResult<axum::Json<VerifiedVehicle>> {
    let id = parse_uuid("id", &id).map_err(|_| AppError::not_found("vehicle"))?;
    Ok(axum::Json(verify_vehicle(&state, &admin, id).await?))
}

/// A vehicle waiting for (or past) verification, for the admin page.
#[derive(sqlx::FromRow)]
pub struct VehicleForReview {
    pub id: Uuid,
    pub plate: String,
    pub owner_email: String,
    pub created_at: DateTime<Utc>,
    pub verified_at: Option<DateTime<Utc>>,
    /// Rebates held for the plate (unclaimed, last 90 days) [cents].
    pub held_cents: i64,
}

/// Registered vehicles, unverified first, then the most recently verified.
pub async fn list_for_review(state: &AppState, limit: i64) -> AppResult<Vec<VehicleForReview>> {
    Ok(sqlx::query_as::<_, VehicleForReview>(
        "SELECT v.id, v.plate, u.email AS owner_email, v.created_at, v.verified_at,
                COALESCE((SELECT SUM(r.amount_cents) FROM rebates r WHERE r.plate = v.plate AND r.status = 'unclaimed' AND r.created_at > $2), 0)::bigint AS held_cents
         FROM vehicles v JOIN users u ON u.id = v.user_id
         WHERE v.removed_at IS NULL AND v.label IS DISTINCT FROM 'synthetic'
         ORDER BY v.verified_at IS NOT NULL, v.verified_at DESC, v.created_at LIMIT $1",
    )
    .bind(limit)
    .bind(state.clock.now() - chrono::Duration::days(crate::domain::settlement::UNCLAIMED_DAYS))
    .fetch_all(&state.pool)
    .await?)
}

/// The routes of this concept (each declared once, for the router and the OpenAPI document).
pub fn routes() -> utoipa_axum::router::OpenApiRouter<AppState> {
    use utoipa_axum::routes;
    utoipa_axum::router::OpenApiRouter::new()
        .routes(routes!(post_vehicle, get_vehicles))
        .routes(routes!(delete_vehicle))
        .routes(routes!(post_verify))
}
