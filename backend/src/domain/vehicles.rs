//! Drivers' vehicles. Plates are normalized ([`Plate`]); one account per active plate.

use chrono::{DateTime, Utc};
use serde::Serialize;
use sqlx::PgPool;
use uuid::Uuid;

use crate::domain::auth::CurrentUser;
use crate::domain::{FieldError, Plate};
use crate::infra::db::is_unique_violation;

/// The refusals of vehicles.
#[derive(Debug, thiserror::Error)]
pub enum VehicleError {
    #[error(transparent)]
    Invalid(#[from] FieldError),
    /// The plate is active on an account (this one or another).
    #[error("plate {0} is registered to an account")]
    PlateRegistered(Plate),
    /// No such vehicle (of this driver, for a driver's request), or it was removed.
    #[error("vehicle not found")]
    NotFound,
    #[error(transparent)]
    Db(#[from] sqlx::Error),
    /// A failure of another concept's step (the claim of held rebates), carried whole.
    #[error(transparent)]
    Internal(#[from] anyhow::Error),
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

/// A vehicle's label: at most 60 printable characters as sent (the API schema's `maxLength`
/// and `pattern`), stored without its surrounding spaces; blank is none.
fn check_label(label: Option<&str>) -> Result<Option<String>, FieldError> {
    let Some(raw) = label else {
        return Ok(None);
    };
    if raw.chars().count() > 60 || raw.chars().any(char::is_control) {
        return Err(FieldError::new(
            "label",
            "a label has at most 60 printable characters",
        ));
    }
    let l = raw.trim();
    Ok((!l.is_empty()).then(|| l.to_string()))
}

pub async fn add_vehicle(
    pool: &PgPool,
    user_id: Uuid,
    plate: &str,
    label: Option<&str>,
    now: DateTime<Utc>,
) -> Result<Vehicle, VehicleError> {
    let plate = Plate::parse(plate).map_err(|e| FieldError::new("plate", e))?;
    let label = check_label(label)?;
    let id = Uuid::new_v4();
    let mut tx = pool.begin().await?;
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
            return Err(VehicleError::PlateRegistered(plate))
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

pub async fn list_vehicles(pool: &PgPool, user_id: Uuid) -> Result<Vec<Vehicle>, VehicleError> {
    Ok(sqlx::query_as::<_, Vehicle>("SELECT id, plate, label, created_at, verified_at IS NOT NULL AS verified FROM vehicles WHERE user_id = $1 AND removed_at IS NULL ORDER BY created_at").bind(user_id).fetch_all(pool).await?)
}

pub fn parse_uuid(field: &str, raw: &str) -> Result<Uuid, FieldError> {
    Uuid::parse_str(raw.trim()).map_err(|_| FieldError::new(field, "expected a UUID"))
}

/// Remove one of a driver's vehicles (its plate can be registered again).
pub async fn remove_vehicle(
    pool: &PgPool,
    user_id: Uuid,
    id: Uuid,
    now: DateTime<Utc>,
) -> Result<(), VehicleError> {
    let r = sqlx::query(
        "UPDATE vehicles SET removed_at = $3 WHERE id = $1 AND user_id = $2 AND removed_at IS NULL",
    )
    .bind(id)
    .bind(user_id)
    .bind(now)
    .execute(pool)
    .await?;
    if r.rows_affected() == 0 {
        return Err(VehicleError::NotFound);
    }
    Ok(())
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
    pool: &PgPool,
    actor: &CurrentUser,
    id: Uuid,
    now: DateTime<Utc>,
) -> Result<VerifiedVehicle, VehicleError> {
    let mut tx = pool.begin().await?;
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
    .ok_or(VehicleError::NotFound)?;
    let plate_s = vehicle.plate.clone();
    let mut paid = 0;
    if !vehicle.verified {
        sqlx::query("UPDATE vehicles SET verified_at = $2, verified_by = $3 WHERE id = $1")
            .bind(id)
            .bind(now)
            .bind(actor.id)
            .execute(&mut *tx)
            .await?;
        let plate = Plate::parse(&plate_s).map_err(|e| anyhow::anyhow!(e))?;
        paid = crate::domain::settlement::claim_unclaimed(&mut tx, user_id, &plate, now)
            .await
            .map_err(anyhow::Error::from)?;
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
pub async fn list_for_review(
    pool: &PgPool,
    limit: i64,
    now: DateTime<Utc>,
) -> Result<Vec<VehicleForReview>, VehicleError> {
    Ok(sqlx::query_as::<_, VehicleForReview>(
        "SELECT v.id, v.plate, u.email AS owner_email, v.created_at, v.verified_at,
                COALESCE((SELECT SUM(r.amount_cents) FROM rebates r WHERE r.plate = v.plate AND r.status = 'unclaimed' AND r.created_at > $2), 0)::bigint AS held_cents
         FROM vehicles v JOIN users u ON u.id = v.user_id
         WHERE v.removed_at IS NULL AND v.label IS DISTINCT FROM 'synthetic'
         ORDER BY v.verified_at IS NOT NULL, v.verified_at DESC, v.created_at LIMIT $1",
    )
    .bind(limit)
    .bind(now - chrono::Duration::days(crate::domain::settlement::UNCLAIMED_DAYS))
    .fetch_all(pool)
    .await?)
}
