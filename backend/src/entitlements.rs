//! Traffic controllers: device tokens, the entitlement feed and vehicle detections.

use axum::extract::{FromRequestParts, State};
use axum::http::{request::Parts, StatusCode};
use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use sqlx::Row;
use uuid::Uuid;

use crate::audit;
use crate::auth::{new_token, request_token, token_hash, Admin};
use crate::domain::{parse_instant, Plate, SlotStart, ZoneCode};
use crate::error::{AppError, AppResult};
use crate::extract::{ApiJson, ApiPath, ApiQuery};
use crate::startup::AppState;
use crate::ttl_cache::TtlCache;

/// An authenticated controller device (token `ppd_...`), bound to its zones. Reaches only
/// controller routes; a revoked device's token is refused (401).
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

impl FromRequestParts<AppState> for Device {
    type Rejection = AppError;
    async fn from_request_parts(
        parts: &mut Parts,
        state: &AppState,
    ) -> Result<Self, Self::Rejection> {
        let (token, _) = request_token(&parts.headers).ok_or(AppError::Unauthorized)?;
        if !token.starts_with("ppd_") {
            return Err(AppError::forbidden(
                "controller routes need a controller device token",
            ));
        }
        let row = sqlx::query(
            "SELECT id, name, zones FROM devices WHERE token_hash = $1 AND revoked_at IS NULL",
        )
        .bind(token_hash(&state.config.session_secret, &token))
        .fetch_optional(&state.pool)
        .await?
        .ok_or(AppError::Unauthorized)?;
        Ok(Device {
            id: row.get("id"),
            name: row.get("name"),
            zones: row.get("zones"),
        })
    }
}

#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewDevice {
    #[schema(min_length = 1, max_length = 80)]
    pub name: String,
    /// The zones whose feed the device reads and for which it reports detections (known zone codes, at least one).
    #[schema(min_items = 1)]
    pub zones: Vec<String>,
}

#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct DeviceCreated {
    pub id: Uuid,
    pub name: String,
    pub zones: Vec<String>,
    /// Shown once; only its hash is stored.
    pub token: String,
}

#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct DeviceView {
    pub id: Uuid,
    pub name: String,
    pub zones: Vec<String>,
    pub created_at: DateTime<Utc>,
    pub revoked_at: Option<DateTime<Utc>>,
}

/// Parse and check a device's zones: at least one, each a known zone; sorted, without repeats.
async fn known_zones(state: &AppState, raw: &[String]) -> AppResult<Vec<String>> {
    if raw.is_empty() {
        return Err(AppError::invalid(
            "zones",
            "a device serves at least one zone",
        ));
    }
    if raw.len() > 1000 {
        return Err(AppError::invalid("zones", "at most 1000 zones per device"));
    }
    let mut zones = Vec::new();
    for (i, z) in raw.iter().enumerate() {
        let code = ZoneCode::parse(z).map_err(|e| AppError::invalid(format!("zones[{i}]"), e))?;
        zones.push(code.to_string());
    }
    zones.sort();
    zones.dedup();
    let known: Vec<String> = sqlx::query_scalar("SELECT code FROM zones WHERE code = ANY($1)")
        .bind(&zones)
        .fetch_all(&state.pool)
        .await?;
    if let Some((i, z)) = raw
        .iter()
        .enumerate()
        .find(|(_, z)| ZoneCode::parse(z).is_ok_and(|c| !known.iter().any(|k| k == c.as_str())))
    {
        return Err(AppError::invalid(
            format!("zones[{i}]"),
            format!("unknown zone {z:?}"),
        ));
    }
    Ok(zones)
}

pub async fn create_device(
    state: &AppState,
    actor: &crate::auth::CurrentUser,
    name: &str,
    zones: &[String],
) -> AppResult<DeviceCreated> {
    let name = name.trim();
    if name.is_empty() || name.chars().count() > 80 || name.chars().any(|c| c.is_control()) {
        return Err(AppError::invalid(
            "name",
            "a device name has 1 to 80 printable characters",
        ));
    }
    let zones = known_zones(state, zones).await?;
    let token = new_token("ppd_");
    let id = Uuid::new_v4();
    let now = state.clock.now();
    let mut tx = state.pool.begin().await?;
    sqlx::query("INSERT INTO devices (id, name, token_hash, created_at, zones) VALUES ($1, $2, $3, $4, $5)")
        .bind(id)
        .bind(name)
        .bind(token_hash(&state.config.session_secret, &token))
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
    .await?;
    tx.commit().await?;
    Ok(DeviceCreated {
        id,
        name: name.to_string(),
        zones,
        token,
    })
}

/// Every device, newest first (never their tokens).
pub async fn list_devices(state: &AppState) -> AppResult<Vec<DeviceView>> {
    let rows = sqlx::query(
        "SELECT id, name, zones, created_at, revoked_at FROM devices ORDER BY created_at DESC, name LIMIT 1000",
    )
    .fetch_all(&state.pool)
    .await?;
    Ok(rows
        .iter()
        .map(|r| DeviceView {
            id: r.get("id"),
            name: r.get("name"),
            zones: r.get("zones"),
            created_at: r.get("created_at"),
            revoked_at: r.get("revoked_at"),
        })
        .collect())
}

/// Revoke a device: its token is refused from now on. Revoking twice changes nothing more.
pub async fn revoke_device(
    state: &AppState,
    actor: &crate::auth::CurrentUser,
    id: Uuid,
) -> AppResult<()> {
    let now = state.clock.now();
    let mut tx = state.pool.begin().await?;
    let r = sqlx::query(
        "UPDATE devices SET revoked_at = $2, revoked_by = $3 WHERE id = $1 AND revoked_at IS NULL RETURNING name",
    )
    .bind(id)
    .bind(now)
    .bind(actor.id)
    .fetch_optional(&mut *tx)
    .await?;
    let Some(r) = r else {
        let exists: bool = sqlx::query_scalar("SELECT EXISTS (SELECT 1 FROM devices WHERE id = $1)")
            .bind(id)
            .fetch_one(&mut *tx)
            .await?;
        return if exists {
            Ok(())
        } else {
            Err(AppError::not_found("device"))
        };
    };
    audit::record(
        &mut tx,
        actor,
        "device.revoke",
        &id.to_string(),
        serde_json::json!({"name": r.get::<String, _>("name")}),
        now,
    )
    .await?;
    tx.commit().await?;
    Ok(())
}

#[utoipa::path(post, path = "/api/v1/admin/devices", tag = "admin", request_body = NewDevice,
    responses((status = 201, body = DeviceCreated), (status = 422, body = crate::error::Problem)), security(("bearer" = [])))]
pub async fn post_device(
    State(state): State<AppState>,
    Admin(admin): Admin,
    ApiJson(req): ApiJson<NewDevice>,
) -> AppResult<(StatusCode, axum::Json<DeviceCreated>)> {
    Ok((
        StatusCode::CREATED,
        axum::Json(create_device(&state, &admin, &req.name, &req.zones).await?),
    ))
}

#[utoipa::path(get, path = "/api/v1/admin/devices", tag = "admin",
    responses((status = 200, body = [DeviceView])), security(("bearer" = [])))]
pub async fn get_devices(
    State(state): State<AppState>,
    Admin(_): Admin,
) -> AppResult<axum::Json<Vec<DeviceView>>> {
    Ok(axum::Json(list_devices(&state).await?))
}

#[utoipa::path(delete, path = "/api/v1/admin/devices/{id}", tag = "admin", params(("id" = String, Path)),
    responses((status = 204), (status = 404, body = crate::error::Problem)), security(("bearer" = [])))]
pub async fn delete_device(
    State(state): State<AppState>,
    Admin(admin): Admin,
    ApiPath(id): ApiPath<String>,
) -> AppResult<StatusCode> {
    let id = Uuid::parse_str(id.trim()).map_err(|_| AppError::not_found("device"))?;
    revoke_device(&state, &admin, id).await?;
    Ok(StatusCode::NO_CONTENT)
}

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[serde(deny_unknown_fields)]
pub struct EntitlementQuery {
    pub zone: String,
    /// An RFC 3339 instant; the feed is for the hour containing it.
    pub at: String,
}

#[derive(Debug, Serialize, Deserialize, utoipa::ToSchema)]
pub struct Entitlements {
    pub zone: String,
    pub at: DateTime<Utc>,
    pub slot_start: DateTime<Utc>,
    pub tau: f64,
    pub plates: Vec<String>,
}

/// Plates holding an active pass for the zone and the hour containing `at`.
pub async fn entitlements(
    state: &AppState,
    zone: &ZoneCode,
    at: DateTime<Utc>,
) -> AppResult<Entitlements> {
    let start = SlotStart::containing(at);
    let (tau, plates) = match state.feed_cache.get(zone, start) {
        Some(hit) => hit,
        None => {
            // One statement: whether the zone exists, the slot's tau, and the entitled plates.
            let row = sqlx::query(
                "SELECT s.tau,
                        ARRAY(SELECT plate FROM passes WHERE zone = $1 AND start_at = $2 AND status = 'active' ORDER BY plate) AS plates
                 FROM zones z LEFT JOIN slots s ON s.zone = z.code AND s.start_at = $2
                 WHERE z.code = $1",
            )
            .bind(zone.as_str())
            .bind(start.at())
            .fetch_optional(&state.pool)
            .await?;
            let Some(row) = row else {
                return Err(AppError::not_found("zone"));
            };
            let feed = (
                row.get::<Option<f64>, _>("tau").unwrap_or(0.0),
                std::sync::Arc::new(row.get::<Vec<String>, _>("plates")),
            );
            state.feed_cache.put(zone, start, feed.clone());
            feed
        }
    };
    Ok(Entitlements {
        zone: zone.to_string(),
        at,
        slot_start: start.at(),
        tau,
        plates: plates.as_ref().clone(),
    })
}

/// The entitlement feed of recent zone-hours, kept in memory for at most [`FEED_TTL`]: every
/// signal controller of a zone polls it every few seconds. A purchase, cancellation or slot change
/// made through this process drops the zone-hour at once (see the callers of
/// [`FeedCache::invalidate`]), so this process never serves a feed older than its own writes;
/// another instance's writes show within `FEED_TTL`.
pub struct FeedCache(TtlCache<(String, DateTime<Utc>), Feed>);

/// (tau, entitled plates in ascending order)
pub type Feed = (f64, std::sync::Arc<Vec<String>>);

pub const FEED_TTL: std::time::Duration = std::time::Duration::from_secs(1);

impl Default for FeedCache {
    fn default() -> Self {
        FeedCache(TtlCache::new(FEED_TTL, 10_000))
    }
}

impl FeedCache {
    fn get(&self, zone: &ZoneCode, start: SlotStart) -> Option<Feed> {
        self.0.get(&(zone.to_string(), start.at()))
    }

    fn put(&self, zone: &ZoneCode, start: SlotStart, feed: Feed) {
        self.0.put((zone.to_string(), start.at()), feed);
    }

    /// Drop every cached feed (after publishing a pricing run).
    pub fn clear(&self) {
        self.0.clear();
    }

    /// Drop the feed of one zone-hour (after a purchase, a cancellation or a slot change).
    pub fn invalidate(&self, zone: &str, start: DateTime<Utc>) {
        self.0.remove(&(zone.to_string(), start));
    }
}

fn query_err(field: &str, detail: String) -> AppError {
    AppError::Invalid {
        status: StatusCode::BAD_REQUEST,
        kind: "invalid-query",
        field: Some(field.into()),
        detail,
    }
}

#[utoipa::path(get, path = "/api/v1/controller/entitlements", tag = "controller", params(EntitlementQuery),
    responses((status = 200, body = Entitlements), (status = 400, body = crate::error::Problem), (status = 401, body = crate::error::Problem), (status = 403, body = crate::error::Problem), (status = 404, body = crate::error::Problem)), security(("device" = [])))]
pub async fn get_entitlements(
    State(state): State<AppState>,
    device: Device,
    ApiQuery(q): ApiQuery<EntitlementQuery>,
) -> AppResult<axum::Json<Entitlements>> {
    let zone = ZoneCode::parse(&q.zone).map_err(|e| query_err("zone", e))?;
    let at = parse_instant(&q.at).map_err(|e| query_err("at", e))?;
    if !device.serves(zone.as_str()) {
        return Err(AppError::forbidden(format!(
            "zone {zone} is not one of this device's zones"
        )));
    }
    Ok(axum::Json(entitlements(&state, &zone, at).await?))
}

#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Detection {
    pub plate: String,
    pub zone: String,
    pub seen_at: String,
}

#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct DetectionBatch {
    pub detections: Vec<Detection>,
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
pub async fn store_detections(
    state: &AppState,
    device: Option<&Device>,
    items: &[Detection],
) -> AppResult<DetectionReceipt> {
    if items.len() > MAX_DETECTIONS {
        return Err(AppError::invalid(
            "detections",
            format!("at most {MAX_DETECTIONS} detections per request"),
        ));
    }
    let now = state.clock.now();
    let oldest = now - chrono::Duration::hours(state.config.detection_max_age_h);
    let zones: std::collections::HashSet<String> = sqlx::query_scalar("SELECT code FROM zones")
        .fetch_all(&state.pool)
        .await?
        .into_iter()
        .collect();
    let mut rejected = Vec::new();
    let mut index_of = Vec::new();
    let (mut plates, mut zs, mut slots, mut seens) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for (index, d) in items.iter().enumerate() {
        let reject = |reason: String| Rejected { index, reason };
        let plate = match Plate::parse(&d.plate) {
            Ok(p) => p,
            Err(e) => {
                rejected.push(reject(format!("plate: {e}")));
                continue;
            }
        };
        let zone = match ZoneCode::parse(&d.zone) {
            Ok(z) if !zones.contains(z.as_str()) => {
                rejected.push(reject("zone: unknown zone".into()));
                continue;
            }
            Ok(z) if device.is_some_and(|dev| !dev.serves(z.as_str())) => {
                rejected.push(reject(format!(
                    "zone: {z} is not one of this device's zones"
                )));
                continue;
            }
            Ok(z) => z,
            Err(e) => {
                rejected.push(reject(format!("zone: {e}")));
                continue;
            }
        };
        let seen = match parse_instant(&d.seen_at) {
            Ok(t) if t > now + chrono::Duration::minutes(5) => {
                rejected.push(reject("seen_at: in the future".into()));
                continue;
            }
            Ok(t) if t < oldest => {
                rejected.push(reject(format!(
                    "seen_at: older than {} h",
                    state.config.detection_max_age_h
                )));
                continue;
            }
            Ok(t) => t,
            Err(e) => {
                rejected.push(reject(format!("seen_at: {e}")));
                continue;
            }
        };
        index_of.push(index);
        plates.push(plate.to_string());
        zs.push(zone.to_string());
        slots.push(SlotStart::containing(seen).at());
        seens.push(seen);
    }
    let mut duplicates = 0;
    let mut accepted = 0;
    if !plates.is_empty() {
        let mut tx = state.pool.begin().await?;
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
        let settled: Vec<(String, DateTime<Utc>)> = sqlx::query_as(
            "SELECT x.zone, x.start_at FROM settlements x
               JOIN (SELECT DISTINCT z, s FROM UNNEST($1::text[], $2::timestamptz[]) AS u(z, s)) k
               ON x.zone = k.z AND x.start_at = k.s",
        )
        .bind(&zs)
        .bind(&slots)
        .fetch_all(&mut *tx)
        .await?;
        let settled: std::collections::HashSet<(String, DateTime<Utc>)> =
            settled.into_iter().collect();
        let keep: Vec<bool> = zs
            .iter()
            .zip(&slots)
            .map(|(z, s)| !settled.contains(&(z.clone(), *s)))
            .collect();
        let mut k = 0;
        for (i, ok) in keep.iter().enumerate() {
            if !ok {
                rejected.push(Rejected {
                    index: index_of[i],
                    reason: "seen_at: its zone-hour is already settled".into(),
                });
            }
        }
        fn filt<T: Clone>(v: &[T], keep: &[bool]) -> Vec<T> {
            v.iter()
                .zip(keep)
                .filter(|(_, k)| **k)
                .map(|(x, _)| x.clone())
                .collect()
        }
        let (plates, zs, seens): (Vec<String>, Vec<String>, Vec<DateTime<Utc>>) =
            (filt(&plates, &keep), filt(&zs, &keep), filt(&seens, &keep));
        let slots: Vec<DateTime<Utc>> = filt(&slots, &keep);
        k += plates.len();
        if !plates.is_empty() {
            let stored = sqlx::query(
                "INSERT INTO detections (device_id, plate, zone, slot_start, seen_at, received_at)
                 SELECT $1, p, z, s, t, $6 FROM UNNEST($2::text[], $3::text[], $4::timestamptz[], $5::timestamptz[]) AS u(p, z, s, t)
                 ON CONFLICT (zone, slot_start, plate) DO NOTHING",
            )
            .bind(device.map(|d| d.id))
            .bind(&plates)
            .bind(&zs)
            .bind(&slots)
            .bind(&seens)
            .bind(now)
            .execute(&mut *tx)
            .await?
            .rows_affected() as usize;
            duplicates = plates.len() - stored;
        }
        tx.commit().await?;
        accepted = k;
    }
    rejected.sort_by_key(|r| r.index);
    Ok(DetectionReceipt {
        accepted,
        duplicates,
        rejected,
    })
}

#[utoipa::path(post, path = "/api/v1/controller/detections", tag = "controller", request_body = DetectionBatch,
    responses((status = 202, body = DetectionReceipt), (status = 401, body = crate::error::Problem), (status = 403, body = crate::error::Problem), (status = 413, body = crate::error::Problem), (status = 422, body = crate::error::Problem)), security(("device" = [])))]
pub async fn post_detections(
    State(state): State<AppState>,
    device: Device,
    ApiJson(req): ApiJson<DetectionBatch>,
) -> AppResult<(StatusCode, axum::Json<DetectionReceipt>)> {
    Ok((
        StatusCode::ACCEPTED,
        axum::Json(store_detections(&state, Some(&device), &req.detections).await?),
    ))
}
