//! Traffic controllers: device tokens, the entitlement feed and vehicle detections.

use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use sqlx::PgPool;
use uuid::Uuid;

use crate::domain::audit;
use crate::domain::auth::{new_token, token_hash};
use crate::domain::{parse_instant, FieldError, Plate, SlotStart, ZoneCode};

/// Why a device was not created or revoked, a feed not read or detections not stored.
#[derive(Debug, thiserror::Error)]
pub enum EntitlementError {
    #[error(transparent)]
    Invalid(#[from] FieldError),
    #[error("zone not found")]
    UnknownZone,
    #[error("device not found")]
    UnknownDevice,
    #[error(transparent)]
    Db(#[from] sqlx::Error),
    /// The error of another concept's service (the audit log, zones), kept whole for its own
    /// mapping (`crate::api::problems`).
    #[error(transparent)]
    Upstream(anyhow::Error),
}

impl EntitlementError {
    pub(crate) fn upstream(e: impl std::error::Error + Send + Sync + 'static) -> Self {
        EntitlementError::Upstream(anyhow::Error::new(e))
    }
}

/// An authenticated controller device (token `ppd_...`), bound to its zones. Reaches only
/// controller routes; a revoked device's token is refused (401).
#[derive(sqlx::FromRow)]
pub struct Device {
    pub id: Uuid,
    pub name: String,
    pub zones: Vec<String>,
}

impl Device {
    pub fn serves(&self, zone: &str) -> bool {
        self.zones.iter().any(|z| z == zone)
    }
}

/// The device of a token (`ppd_...`) that is not revoked, by its hash under `secret`.
pub async fn device_of_token(
    pool: &PgPool,
    secret: &str,
    token: &str,
) -> Result<Option<Device>, sqlx::Error> {
    sqlx::query_as::<_, Device>(
        "SELECT id, name, zones FROM devices WHERE token_hash = $1 AND revoked_at IS NULL",
    )
    .bind(token_hash(secret, token))
    .fetch_optional(pool)
    .await
}

#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct DeviceCreated {
    pub id: Uuid,
    pub name: String,
    pub zones: Vec<String>,
    /// Shown once; only its hash is stored.
    pub token: String,
}

#[derive(Debug, Serialize, utoipa::ToSchema, sqlx::FromRow)]
pub struct DeviceView {
    pub id: Uuid,
    pub name: String,
    pub zones: Vec<String>,
    pub created_at: DateTime<Utc>,
    pub revoked_at: Option<DateTime<Utc>>,
}

/// Create a device serving `zones` (at `now`; its token hashed under `secret`), audit-logged.
pub async fn create_device(
    pool: &PgPool,
    now: DateTime<Utc>,
    secret: &str,
    actor: &crate::domain::auth::CurrentUser,
    name: &str,
    zones: &[String],
) -> Result<DeviceCreated, EntitlementError> {
    let name = name.trim();
    if name.is_empty() || name.chars().count() > 80 || name.chars().any(|c| c.is_control()) {
        return Err(
            FieldError::new("name", "a device name has 1 to 80 printable characters").into(),
        );
    }
    let zones = crate::domain::zones::known_codes(
        &mut *pool.acquire().await?,
        zones,
        "a device serves at least one zone",
    )
    .await
    .map_err(EntitlementError::upstream)?;
    let token = new_token("ppd_");
    let id = Uuid::new_v4();
    let mut tx = pool.begin().await?;
    sqlx::query(
        "INSERT INTO devices (id, name, token_hash, created_at, zones) VALUES ($1, $2, $3, $4, $5)",
    )
    .bind(id)
    .bind(name)
    .bind(token_hash(secret, &token))
    .bind(now)
    .bind(&zones)
    .execute(&mut *tx)
    .await?;
    audit::record(
        &mut tx,
        actor,
        "device.create",
        &id.to_string(),
        serde_json::json!({"name": name, "zones": zones}),
        now,
    )
    .await
    .map_err(EntitlementError::upstream)?;
    tx.commit().await?;
    Ok(DeviceCreated {
        id,
        name: name.to_string(),
        zones,
        token,
    })
}

/// Every device, newest first (never their tokens).
pub async fn list_devices(pool: &PgPool) -> Result<Vec<DeviceView>, sqlx::Error> {
    sqlx::query_as::<_, DeviceView>(
        "SELECT id, name, zones, created_at, revoked_at FROM devices ORDER BY created_at DESC, name LIMIT 1000",
    )
    .fetch_all(pool)
    .await
}

/// Revoke a device: its token is refused from now on. Revoking twice changes nothing more.
pub async fn revoke_device(
    pool: &PgPool,
    now: DateTime<Utc>,
    actor: &crate::domain::auth::CurrentUser,
    id: Uuid,
) -> Result<(), EntitlementError> {
    let mut tx = pool.begin().await?;
    let name: Option<String> = sqlx::query_scalar(
        "UPDATE devices SET revoked_at = $2, revoked_by = $3 WHERE id = $1 AND revoked_at IS NULL RETURNING name",
    )
    .bind(id)
    .bind(now)
    .bind(actor.id)
    .fetch_optional(&mut *tx)
    .await?;
    let Some(name) = name else {
        let exists: bool =
            sqlx::query_scalar("SELECT EXISTS (SELECT 1 FROM devices WHERE id = $1)")
                .bind(id)
                .fetch_one(&mut *tx)
                .await?;
        return if exists {
            Ok(())
        } else {
            Err(EntitlementError::UnknownDevice)
        };
    };
    audit::record(
        &mut tx,
        actor,
        "device.revoke",
        &id.to_string(),
        serde_json::json!({ "name": name }),
        now,
    )
    .await
    .map_err(EntitlementError::upstream)?;
    tx.commit().await?;
    Ok(())
}

#[derive(Debug, Serialize, Deserialize, utoipa::ToSchema)]
pub struct Entitlements {
    pub zone: String,
    pub at: DateTime<Utc>,
    pub slot_start: DateTime<Utc>,
    pub tau: f64,
    /// Every entitled plate (passes and authority grants), ascending.
    pub plates: Vec<String>,
    /// One per entitled plate, in the order of `plates`: its source and level.
    #[serde(default)]
    pub entries: Vec<FeedEntry>,
}

/// Plates holding an active pass or an authority grant for the zone and the hour containing `at`.
/// The feed is served from `feed_cache` when this process read it within
/// [`crate::domain::feed_cache::FEED_TTL`].
pub async fn entitlements(
    pool: &PgPool,
    feed_cache: &FeedCache,
    zone: &ZoneCode,
    at: DateTime<Utc>,
) -> Result<Entitlements, EntitlementError> {
    let start = SlotStart::containing(at);
    let (tau, entries) = match feed_cache.get(zone, start) {
        Some(hit) => hit,
        None => {
            // One statement: whether the zone exists, the slot's tau, and the entitled plates.
            let row: Option<(Option<f64>, Vec<String>, Vec<i16>)> = sqlx::query_as(
                "SELECT s.tau,
                        ARRAY(SELECT plate FROM passes WHERE zone = $1 AND start_at = $2 AND status = 'active' ORDER BY plate) AS plates,
                        ARRAY(SELECT level FROM passes WHERE zone = $1 AND start_at = $2 AND status = 'active' ORDER BY plate) AS levels
                 FROM zones z LEFT JOIN slots s ON s.zone = z.code AND s.start_at = $2
                 WHERE z.code = $1",
            )
            .bind(zone.as_str())
            .bind(start.at())
            .fetch_optional(pool)
            .await?;
            let Some((tau, plates, levels)) = row else {
                return Err(EntitlementError::UnknownZone);
            };
            let entries = crate::domain::grants::feed_entries(
                pool,
                zone,
                start,
                plates.into_iter().zip(levels).collect(),
            )
            .await?;
            let feed = (tau.unwrap_or(0.0), std::sync::Arc::new(entries));
            feed_cache.put(zone, start, feed.clone());
            feed
        }
    };
    Ok(Entitlements {
        zone: zone.to_string(),
        at,
        slot_start: start.at(),
        tau,
        plates: entries.iter().map(|e| e.plate.clone()).collect(),
        entries: entries.as_ref().clone(),
    })
}

pub use crate::domain::feed_cache::{Feed, FeedCache, FeedEntry, FEED_TTL};

#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
/// One detection. Its fields are checked one item at a time: an item whose plate or zone does
/// not parse, whose zone is not the device's, or whose `seen_at` is out of range is rejected in
/// the receipt (`rejected`, with its index and a reason), and the batch is still accepted.
pub struct Detection {
    /// 2-10 letters or digits once spaces and dashes are dropped.
    pub plate: String,
    /// One of the device's zones.
    pub zone: String,
    /// An RFC 3339 instant, at most 5 min ahead of the service clock and at most
    /// `PP_DETECTION_MAX_AGE_H` old.
    pub seen_at: String,
}

#[derive(Debug, Serialize, Deserialize, utoipa::ToSchema)]
pub struct Rejected {
    pub index: usize,
    pub reason: String,
}

#[derive(Debug, Serialize, Deserialize, utoipa::ToSchema)]
pub struct DetectionReceipt {
    /// Items that passed every check (including those already stored for their zone-hour).
    pub accepted: usize,
    /// Accepted items whose (zone, hour, plate) was already stored: a plate counts once per zone-hour.
    #[serde(default)]
    pub duplicates: usize,
    pub rejected: Vec<Rejected>,
}

pub const MAX_DETECTIONS: usize = 5000;

/// The body limit of the detections route: room for [`MAX_DETECTIONS`] items of the largest
/// valid size (a 10-character plate, a 16-character zone, an RFC 3339 instant with offset and
/// fraction, about 110 bytes as JSON) with room to spare.
pub const DETECTIONS_BODY_BYTES: usize = 1024 * 1024;

/// Store detections; each bad item is rejected with its index and a reason that starts with the
/// field (`plate:`, `zone:`, `seen_at:`), the rest are stored. An item is accepted when its plate
/// and zone parse, the zone exists and is one of the device's (`device` None: the service's own
/// simulated day), `seen_at` is at most 5 min ahead of the service clock and at most
/// `PP_DETECTION_MAX_AGE_H` old, and its zone-hour is not settled yet. The settlement check holds:
/// the batch takes a key-share lock on its slots, which the settlement's `FOR UPDATE` waits for
/// (and vice versa), so a detection is either counted by its hour's settlement or refused.
/// `now` is the service clock, `max_age_h` the configured `PP_DETECTION_MAX_AGE_H`.
pub async fn store_detections(
    pool: &PgPool,
    now: DateTime<Utc>,
    max_age_h: i64,
    device: Option<&Device>,
    items: &[Detection],
) -> Result<DetectionReceipt, EntitlementError> {
    if items.len() > MAX_DETECTIONS {
        return Err(FieldError::new(
            "detections",
            format!("at most {MAX_DETECTIONS} detections per request"),
        )
        .into());
    }
    let zones: std::collections::HashSet<String> = sqlx::query_scalar("SELECT code FROM zones")
        .fetch_all(pool)
        .await?
        .into_iter()
        .collect();
    let (valid, mut rejected) = check_items(items, &zones, device, now, max_age_h);
    let (accepted, duplicates) = if valid.is_empty() {
        (0, 0)
    } else {
        insert_unsettled(pool, device, valid, now, &mut rejected).await?
    };
    rejected.sort_by_key(|r| r.index);
    Ok(DetectionReceipt {
        accepted,
        duplicates,
        rejected,
    })
}

/// A detection that passed the per-item checks.
struct Checked {
    index: usize,
    plate: String,
    zone: String,
    slot: DateTime<Utc>,
    seen: DateTime<Utc>,
}

/// The per-item checks (plate, zone, the device's zones, the time window); no database access.
fn check_items(
    items: &[Detection],
    zones: &std::collections::HashSet<String>,
    device: Option<&Device>,
    now: DateTime<Utc>,
    max_age_h: i64,
) -> (Vec<Checked>, Vec<Rejected>) {
    let latest = now + chrono::Duration::minutes(5);
    let oldest = now - chrono::Duration::hours(max_age_h);
    let mut valid = Vec::new();
    let mut rejected = Vec::new();
    for (index, d) in items.iter().enumerate() {
        let checked = (|| {
            let plate = Plate::parse(&d.plate).map_err(|e| format!("plate: {e}"))?;
            let zone = ZoneCode::parse(&d.zone).map_err(|e| format!("zone: {e}"))?;
            if !zones.contains(zone.as_str()) {
                return Err("zone: unknown zone".to_string());
            }
            if device.is_some_and(|dev| !dev.serves(zone.as_str())) {
                return Err(format!("zone: {zone} is not one of this device's zones"));
            }
            let seen = parse_instant(&d.seen_at).map_err(|e| format!("seen_at: {e}"))?;
            if seen > latest {
                return Err("seen_at: in the future".to_string());
            }
            if seen < oldest {
                return Err(format!("seen_at: older than {max_age_h} h"));
            }
            Ok(Checked {
                index,
                plate: plate.to_string(),
                zone: zone.to_string(),
                slot: SlotStart::containing(seen).at(),
                seen,
            })
        })();
        match checked {
            Ok(c) => valid.push(c),
            Err(reason) => rejected.push(Rejected { index, reason }),
        }
    }
    (valid, rejected)
}

/// Store checked detections whose zone-hour is not settled, once per (zone, hour, plate):
/// (accepted, duplicates). Items of settled hours are added to `rejected`.
async fn insert_unsettled(
    pool: &PgPool,
    device: Option<&Device>,
    valid: Vec<Checked>,
    now: DateTime<Utc>,
    rejected: &mut Vec<Rejected>,
) -> Result<(usize, usize), sqlx::Error> {
    let zs: Vec<&str> = valid.iter().map(|c| c.zone.as_str()).collect();
    let slots: Vec<DateTime<Utc>> = valid.iter().map(|c| c.slot).collect();
    let mut tx = pool.begin().await?;
    // Lock the batch's slots against a concurrent settlement, then refuse settled hours.
    sqlx::query(
        "SELECT 1 FROM slots sl JOIN (SELECT DISTINCT z, s FROM UNNEST($1::text[], $2::timestamptz[]) AS u(z, s)) k
           ON sl.zone = k.z AND sl.start_at = k.s
         ORDER BY sl.zone, sl.start_at FOR KEY SHARE OF sl",
    )
    .bind(&zs)
    .bind(&slots)
    .execute(&mut *tx)
    .await?;
    let settled: std::collections::HashSet<(String, DateTime<Utc>)> = sqlx::query_as(
        "SELECT x.zone, x.start_at FROM settlements x
           JOIN (SELECT DISTINCT z, s FROM UNNEST($1::text[], $2::timestamptz[]) AS u(z, s)) k
           ON x.zone = k.z AND x.start_at = k.s",
    )
    .bind(&zs)
    .bind(&slots)
    .fetch_all(&mut *tx)
    .await?
    .into_iter()
    .collect();
    let (keep, late): (Vec<Checked>, Vec<Checked>) = valid
        .into_iter()
        .partition(|c| !settled.contains(&(c.zone.clone(), c.slot)));
    rejected.extend(late.iter().map(|c| Rejected {
        index: c.index,
        reason: "seen_at: its zone-hour is already settled".into(),
    }));
    if keep.is_empty() {
        return Ok((0, 0));
    }
    let stored = sqlx::query(
        "INSERT INTO detections (device_id, plate, zone, slot_start, seen_at, received_at)
         SELECT $1, p, z, s, t, $6 FROM UNNEST($2::text[], $3::text[], $4::timestamptz[], $5::timestamptz[]) AS u(p, z, s, t)
         ON CONFLICT (zone, slot_start, plate) DO NOTHING",
    )
    .bind(device.map(|d| d.id))
    .bind(keep.iter().map(|c| c.plate.as_str()).collect::<Vec<_>>())
    .bind(keep.iter().map(|c| c.zone.as_str()).collect::<Vec<_>>())
    .bind(keep.iter().map(|c| c.slot).collect::<Vec<_>>())
    .bind(keep.iter().map(|c| c.seen).collect::<Vec<_>>())
    .bind(now)
    .execute(&mut *tx)
    .await?
    .rows_affected() as usize;
    tx.commit().await?;
    Ok((keep.len(), keep.len() - stored))
}
