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
use crate::extract::{ApiJson, ApiQuery};
use crate::startup::AppState;
use crate::ttl_cache::TtlCache;

/// An authenticated controller device (token `ppd_...`). Reaches only controller routes.
pub struct Device {
    pub id: Uuid,
    pub name: String,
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
            "SELECT id, name FROM devices WHERE token_hash = $1 AND revoked_at IS NULL",
        )
        .bind(token_hash(&state.config.session_secret, &token))
        .fetch_optional(&state.pool)
        .await?
        .ok_or(AppError::Unauthorized)?;
        Ok(Device {
            id: row.get("id"),
            name: row.get("name"),
        })
    }
}

#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewDevice {
    pub name: String,
}

#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct DeviceCreated {
    pub id: Uuid,
    pub name: String,
    /// Shown once; only its hash is stored.
    pub token: String,
}

pub async fn create_device(
    state: &AppState,
    actor: &crate::auth::CurrentUser,
    name: &str,
) -> AppResult<DeviceCreated> {
    let name = name.trim();
    if name.is_empty() || name.chars().count() > 80 {
        return Err(AppError::invalid(
            "name",
            "a device name has 1 to 80 characters",
        ));
    }
    let token = new_token("ppd_");
    let id = Uuid::new_v4();
    let now = state.clock.now();
    let mut tx = state.pool.begin().await?;
    sqlx::query("INSERT INTO devices (id, name, token_hash, created_at) VALUES ($1, $2, $3, $4)")
        .bind(id)
        .bind(name)
        .bind(token_hash(&state.config.session_secret, &token))
        .bind(now)
        .execute(&mut *tx)
        .await?;
    audit::record(
        &mut tx,
        actor,
        "device.create",
        &id.to_string(),
        serde_json::json!({"name": name}),
        now,
    )
    .await?;
    tx.commit().await?;
    Ok(DeviceCreated {
        id,
        name: name.to_string(),
        token,
    })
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
        axum::Json(create_device(&state, &admin, &req.name).await?),
    ))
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
    responses((status = 200, body = Entitlements), (status = 400, body = crate::error::Problem), (status = 404, body = crate::error::Problem)), security(("device" = [])))]
pub async fn get_entitlements(
    State(state): State<AppState>,
    _device: Device,
    ApiQuery(q): ApiQuery<EntitlementQuery>,
) -> AppResult<axum::Json<Entitlements>> {
    let zone = ZoneCode::parse(&q.zone).map_err(|e| query_err("zone", e))?;
    let at = parse_instant(&q.at).map_err(|e| query_err("at", e))?;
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
    pub accepted: usize,
    pub rejected: Vec<Rejected>,
}

pub const MAX_DETECTIONS: usize = 5000;

/// Store detections; each bad item is rejected with its index and reason, the rest are stored.
pub async fn store_detections(
    state: &AppState,
    device_id: Option<Uuid>,
    items: &[Detection],
) -> AppResult<DetectionReceipt> {
    if items.len() > MAX_DETECTIONS {
        return Err(AppError::invalid(
            "detections",
            format!("at most {MAX_DETECTIONS} detections per request"),
        ));
    }
    let now = state.clock.now();
    let zones: std::collections::HashSet<String> = sqlx::query_scalar("SELECT code FROM zones")
        .fetch_all(&state.pool)
        .await?
        .into_iter()
        .collect();
    let mut rejected = Vec::new();
    let (mut plates, mut zs, mut slots, mut seens) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for (index, d) in items.iter().enumerate() {
        let plate = match Plate::parse(&d.plate) {
            Ok(p) => p,
            Err(e) => {
                rejected.push(Rejected {
                    index,
                    reason: format!("plate: {e}"),
                });
                continue;
            }
        };
        let zone = match ZoneCode::parse(&d.zone) {
            Ok(z) if zones.contains(z.as_str()) => z,
            Ok(_) => {
                rejected.push(Rejected {
                    index,
                    reason: "zone: unknown zone".into(),
                });
                continue;
            }
            Err(e) => {
                rejected.push(Rejected {
                    index,
                    reason: format!("zone: {e}"),
                });
                continue;
            }
        };
        let seen = match parse_instant(&d.seen_at) {
            Ok(t) if t <= now + chrono::Duration::minutes(5) => t,
            Ok(_) => {
                rejected.push(Rejected {
                    index,
                    reason: "seen_at: in the future".into(),
                });
                continue;
            }
            Err(e) => {
                rejected.push(Rejected {
                    index,
                    reason: format!("seen_at: {e}"),
                });
                continue;
            }
        };
        plates.push(plate.to_string());
        zs.push(zone.to_string());
        slots.push(SlotStart::containing(seen).at());
        seens.push(seen);
    }
    if !plates.is_empty() {
        sqlx::query(
            "INSERT INTO detections (device_id, plate, zone, slot_start, seen_at, received_at)
             SELECT $1, p, z, s, t, $6 FROM UNNEST($2::text[], $3::text[], $4::timestamptz[], $5::timestamptz[]) AS u(p, z, s, t)",
        )
        .bind(device_id)
        .bind(&plates)
        .bind(&zs)
        .bind(&slots)
        .bind(&seens)
        .bind(now)
        .execute(&state.pool)
        .await?;
    }
    Ok(DetectionReceipt {
        accepted: plates.len(),
        rejected,
    })
}

#[utoipa::path(post, path = "/api/v1/controller/detections", tag = "controller", request_body = DetectionBatch,
    responses((status = 202, body = DetectionReceipt), (status = 422, body = crate::error::Problem)), security(("device" = [])))]
pub async fn post_detections(
    State(state): State<AppState>,
    device: Device,
    ApiJson(req): ApiJson<DetectionBatch>,
) -> AppResult<(StatusCode, axum::Json<DetectionReceipt>)> {
    Ok((
        StatusCode::ACCEPTED,
        axum::Json(store_detections(&state, Some(device.id), &req.detections).await?),
    ))
}
