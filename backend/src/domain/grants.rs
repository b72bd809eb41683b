//! Authority grants (the research's section 3.3 allocation variant): the city entitles a plate
//! without a purchase, for some zones (or every zone) and a period, at a priority level.
//!
//! - A grant is *granted in a zone-hour* when its period `[from, min(to, ended_at))` overlaps the
//!   hour and its zones include the zone (SQL `grants_in_zone_hour`, the one definition). A plate
//!   counts once per zone-hour, at the highest level of its grants (`granted_levels`).
//! - A granted plate is entitled: it is in the controllers' feed (`entries`, source `grant`), it
//!   gets no rebate when detected, and it needs (and can get) no pass for that zone-hour.
//! - It counts against the zone-hour's share: `slots.granted` is the number of granted plates of
//!   the hour (each expected once), and sales stop at `sold + held = capacity - granted` (the
//!   quote statements and a trigger). A grant that arrives after passes were sold leaves those
//!   passes valid; only further sales stop. Creating or ending a grant recomputes `granted` of
//!   the affected slots that have not ended, in one transaction holding `slots` in EXCLUSIVE
//!   mode (reads go on; holds and purchases wait a few milliseconds), so no sale sees a stale
//!   count; slots created later get their count from a trigger.
//! - Ending a grant (DELETE) sets `ended_at` to now: the current hour keeps it (entitlement is per
//!   zone-hour), later hours are freed. Creating and ending are audit-logged.

use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use sqlx::{PgConnection, PgPool};
use uuid::Uuid;

use crate::domain::audit;
use crate::domain::auth::CurrentUser;
use crate::domain::feed_cache::{FeedCache, FeedEntry};
use crate::domain::{parse_instant, FieldError, Plate, SlotStart, ZoneCode};

/// Why a grant was not created, ended or found.
#[derive(Debug, thiserror::Error)]
pub enum GrantError {
    #[error(transparent)]
    Invalid(#[from] FieldError),
    #[error("grant not found")]
    UnknownGrant,
    #[error(transparent)]
    Db(#[from] sqlx::Error),
    /// The error of another concept's service (the audit log, zones), kept whole for its own
    /// mapping (`crate::api::problems`).
    #[error(transparent)]
    Upstream(anyhow::Error),
}

impl GrantError {
    pub(crate) fn upstream(e: impl std::error::Error + Send + Sync + 'static) -> Self {
        GrantError::Upstream(anyhow::Error::new(e))
    }
}

/// The kinds of grant and their default level.
pub const KINDS: [(&str, u8); 6] = [
    ("transit", 2),
    ("emergency", 3),
    ("delivery", 1),
    ("cyclist", 1),
    ("low_income", 1),
    ("other", 1),
];

/// The highest priority level (emergency vehicles).
pub const MAX_LEVEL: u8 = 3;

/// grid_sim's bid weight of levels 1, 2 and 3 (`SimConfig::level_weights`): a transit vehicle
/// weighs twice a pass holder, an emergency vehicle four times.
pub const LEVEL_WEIGHTS: [f64; 3] = [1.0, 2.0, 4.0];

/// Vehicles of this level preempt the auction controllers (`SimConfig::preempt_level`).
pub const PREEMPT_LEVEL: u8 = 3;

/// The default level of a kind (None: unknown kind).
pub fn default_level(kind: &str) -> Option<u8> {
    KINDS.iter().find(|(k, _)| *k == kind).map(|(_, l)| *l)
}

#[derive(Debug, Default, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewGrant {
    /// 2-10 letters or digits (spaces and dashes are ignored, letters upper-cased).
    #[schema(pattern = r"^[A-Za-z0-9]{2,10}$")]
    pub plate: String,
    /// `transit`, `emergency`, `delivery`, `cyclist`, `low_income` or `other`.
    #[schema(pattern = "^(transit|emergency|delivery|cyclist|low_income|other)$")]
    pub kind: String,
    /// Zone codes (omitted or null: every zone, also zones created later).
    #[serde(default)]
    #[schema(min_items = 1, max_items = 1000)]
    pub zones: Option<Vec<String>>,
    /// RFC 3339 instant (omitted: now).
    #[serde(default)]
    #[schema(
        pattern = r"^20[2-9][0-9]-(0[1-9]|1[0-2])-(0[1-9]|1[0-9]|2[0-8])T([01][0-9]|2[0-3]):[0-5][0-9]:[0-5][0-9](\.[0-9]{1,9})?(Z|[+-](0[0-9]|1[0-4]):[0-5][0-9])$"
    )]
    pub from: Option<String>,
    /// RFC 3339 instant after `from` and after now (omitted: open-ended).
    #[serde(default)]
    #[schema(
        pattern = r"^20[2-9][0-9]-(0[1-9]|1[0-2])-(0[1-9]|1[0-9]|2[0-8])T([01][0-9]|2[0-3]):[0-5][0-9]:[0-5][0-9](\.[0-9]{1,9})?(Z|[+-](0[0-9]|1[0-4]):[0-5][0-9])$"
    )]
    pub to: Option<String>,
    /// 1-3 (omitted: by kind, emergency 3, transit 2, others 1).
    #[serde(default)]
    #[schema(minimum = 1, maximum = 3)]
    pub level: Option<i64>,
    /// Up to 500 characters (line breaks allowed, no other control characters).
    #[serde(default)]
    #[schema(max_length = 500, pattern = r"^[^\x00-\x09\x0b-\x1f\x7f-\x9f]*$")]
    pub note: Option<String>,
}

#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema, sqlx::FromRow)]
pub struct Grant {
    pub id: Uuid,
    pub plate: String,
    pub kind: String,
    /// Null: every zone.
    pub zones: Option<Vec<String>>,
    #[sqlx(rename = "from_at")]
    pub from: DateTime<Utc>,
    /// Null: open-ended.
    #[sqlx(rename = "to_at")]
    pub to: Option<DateTime<Utc>>,
    pub level: i16,
    pub note: String,
    /// The email of the admin who granted it (`system` for the simulated day's grants).
    #[sqlx(rename = "granted_by_email")]
    pub granted_by: String,
    #[sqlx(rename = "granted_by")]
    pub granted_by_id: Option<Uuid>,
    pub created_at: DateTime<Utc>,
    /// When an admin ended it (null: not ended).
    pub ended_at: Option<DateTime<Utc>>,
    /// When it stops entitling: the earlier of `to` and `ended_at` (null: never).
    pub active_until: Option<DateTime<Utc>>,
}

const GRANT_COLUMNS: &str = "id, plate, kind, zones, from_at, to_at, level, note, granted_by_email, granted_by, created_at, ended_at, active_until";

/// A checked request.
struct Checked {
    plate: String,
    kind: String,
    zones: Option<Vec<String>>,
    from: DateTime<Utc>,
    to: Option<DateTime<Utc>>,
    level: i16,
    note: String,
}

/// Check every field; the first bad one is a 422 naming it.
async fn check(
    conn: &mut PgConnection,
    req: &NewGrant,
    now: DateTime<Utc>,
) -> Result<Checked, GrantError> {
    let plate = Plate::parse(&req.plate).map_err(|e| FieldError::new("plate", e))?;
    let kind = req.kind.trim();
    let Some(default) = default_level(kind) else {
        return Err(FieldError::new(
            "kind",
            "kind is transit, emergency, delivery, cyclist, low_income or other",
        )
        .into());
    };
    let zones = match &req.zones {
        None => None,
        Some(z) => Some(
            crate::domain::zones::known_codes(
                conn,
                z,
                "give at least one zone, or omit the field for every zone",
            )
            .await
            .map_err(GrantError::upstream)?,
        ),
    };
    let from = match &req.from {
        None => now,
        Some(f) => parse_instant(f).map_err(|e| FieldError::new("from", e))?,
    };
    let to = match &req.to {
        None => None,
        Some(t) => Some(parse_instant(t).map_err(|e| FieldError::new("to", e))?),
    };
    if let Some(t) = to {
        if t <= from {
            return Err(FieldError::new("to", "to is after from").into());
        }
        if t <= now {
            return Err(FieldError::new(
                "to",
                "to is in the past: the grant would already be over",
            )
            .into());
        }
    }
    let level = match req.level {
        None => default,
        Some(l) if (1..=MAX_LEVEL as i64).contains(&l) => l as u8,
        Some(_) => return Err(FieldError::new("level", "level is 1, 2 or 3").into()),
    };
    let note = req.note.as_deref().unwrap_or("").trim().to_string();
    if note.chars().count() > 500 || note.chars().any(|c| c.is_control() && c != '\n') {
        return Err(FieldError::new("note", "a note has at most 500 printable characters").into());
    }
    Ok(Checked {
        plate: plate.to_string(),
        kind: kind.to_string(),
        zones,
        from,
        to,
        level: level as i16,
        note,
    })
}

/// Who acts: an admin, or the service itself (the simulated day).
pub enum Actor<'a> {
    Admin(&'a CurrentUser),
    System(&'a str),
}

impl Actor<'_> {
    fn id(&self) -> Option<Uuid> {
        match self {
            Actor::Admin(u) => Some(u.id),
            Actor::System(_) => None,
        }
    }
    fn email(&self) -> &str {
        match self {
            Actor::Admin(u) => &u.email,
            Actor::System(who) => who,
        }
    }
}

/// Take the lock under which `slots.granted` is recomputed: holds and purchases of every slot
/// wait until the grant's transaction commits (reads do not). Taken first, so it cannot deadlock.
async fn lock_slots(conn: &mut PgConnection) -> Result<(), sqlx::Error> {
    sqlx::query("LOCK TABLE slots IN EXCLUSIVE MODE")
        .execute(&mut *conn)
        .await?;
    Ok(())
}

/// Recompute `granted` of the slots that have not ended, in `zones` (None: every zone) and
/// overlapping `[from, until)`. (The worker's next tick re-forecasts the published ones whose
/// count changed, `crate::domain::forecasts::enqueue_drifted`.)
async fn recount(
    conn: &mut PgConnection,
    zones: Option<&[String]>,
    from: DateTime<Utc>,
    until: Option<DateTime<Utc>>,
    now: DateTime<Utc>,
) -> Result<u64, sqlx::Error> {
    let changed = sqlx::query(
        "WITH n AS (
             SELECT s.zone, s.start_at, (SELECT count(*) FROM granted_levels(s.zone, s.start_at))::int AS granted
             FROM slots s
             WHERE ($1::text[] IS NULL OR s.zone = ANY ($1)) AND s.end_at > $2 AND s.end_at > $4
               AND ($3::timestamptz IS NULL OR s.start_at < $3)
         )
         UPDATE slots s SET granted = n.granted FROM n
         WHERE s.zone = n.zone AND s.start_at = n.start_at AND s.granted <> n.granted",
    )
    .bind(zones)
    .bind(from)
    .bind(until)
    .bind(now)
    .execute(&mut *conn)
    .await?;
    Ok(changed.rows_affected())
}

/// Create a grant: checked, stored, the affected slots' `granted` recomputed, audit-logged, in
/// one transaction; then this process's cached feeds are dropped.
pub async fn create_grant(
    pool: &PgPool,
    feed_cache: &FeedCache,
    now: DateTime<Utc>,
    actor: Actor<'_>,
    req: &NewGrant,
) -> Result<Grant, GrantError> {
    let mut tx = pool.begin().await?;
    let c = check(&mut tx, req, now).await?;
    lock_slots(&mut tx).await?;
    let id = Uuid::new_v4();
    let grant = sqlx::query_as::<_, Grant>(&format!(
        "INSERT INTO grants (id, plate, kind, zones, from_at, to_at, level, note, granted_by, granted_by_email, created_at)
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11) RETURNING {GRANT_COLUMNS}"
    ))
    .bind(id)
    .bind(&c.plate)
    .bind(&c.kind)
    .bind(&c.zones)
    .bind(c.from)
    .bind(c.to)
    .bind(c.level)
    .bind(&c.note)
    .bind(actor.id())
    .bind(actor.email())
    .bind(now)
    .fetch_one(&mut *tx)
    .await?;
    let slots = recount(&mut tx, c.zones.as_deref(), c.from, c.to, now).await?;
    audit::record_as(
        &mut tx,
        actor.id(),
        actor.email(),
        "grant.create",
        &id.to_string(),
        serde_json::json!({"plate": c.plate, "kind": c.kind, "zones": c.zones, "from": c.from, "to": c.to, "level": c.level, "note": c.note, "slots_recounted": slots}),
        now,
    )
    .await
    .map_err(GrantError::upstream)?;
    tx.commit().await?;
    feed_cache.clear();
    Ok(grant)
}

/// End a grant now. Ending an ended grant changes nothing and answers it as it is.
pub async fn end_grant(
    pool: &PgPool,
    feed_cache: &FeedCache,
    now: DateTime<Utc>,
    actor: &CurrentUser,
    id: Uuid,
) -> Result<Grant, GrantError> {
    let mut tx = pool.begin().await?;
    let before =
        sqlx::query_as::<_, Grant>(&format!("SELECT {GRANT_COLUMNS} FROM grants WHERE id = $1"))
            .bind(id)
            .fetch_optional(&mut *tx)
            .await?
            .ok_or(GrantError::UnknownGrant)?;
    if before.ended_at.is_some() {
        return Ok(before);
    }
    lock_slots(&mut tx).await?;
    let after = sqlx::query_as::<_, Grant>(&format!(
        "UPDATE grants SET ended_at = $2, ended_by = $3 WHERE id = $1 AND ended_at IS NULL RETURNING {GRANT_COLUMNS}"
    ))
    .bind(id)
    .bind(now)
    .bind(actor.id)
    .fetch_optional(&mut *tx)
    .await?;
    let Some(after) = after else {
        // Ended concurrently.
        drop(tx);
        return get_grant(pool, id).await;
    };
    let slots = recount(
        &mut tx,
        before.zones.as_deref(),
        before.from,
        before.active_until,
        now,
    )
    .await?;
    audit::record(
        &mut tx,
        actor,
        "grant.end",
        &id.to_string(),
        serde_json::json!({"plate": after.plate, "kind": after.kind, "ended_at": now, "slots_recounted": slots}),
        now,
    )
    .await
    .map_err(GrantError::upstream)?;
    tx.commit().await?;
    feed_cache.clear();
    Ok(after)
}

pub async fn get_grant(pool: &PgPool, id: Uuid) -> Result<Grant, GrantError> {
    sqlx::query_as::<_, Grant>(&format!("SELECT {GRANT_COLUMNS} FROM grants WHERE id = $1"))
        .bind(id)
        .fetch_optional(pool)
        .await?
        .ok_or(GrantError::UnknownGrant)
}

/// Grants, newest first (at most 1000): those covering `zone` (None: any) and granted in the
/// hour containing `at` (None: any time, ended ones included).
pub async fn list_grants(
    pool: &PgPool,
    zone: Option<&ZoneCode>,
    at: Option<DateTime<Utc>>,
) -> Result<Vec<Grant>, sqlx::Error> {
    sqlx::query_as::<_, Grant>(&format!(
        "SELECT {GRANT_COLUMNS} FROM grants_in_zone_hour($1, $2) ORDER BY created_at DESC, plate, id LIMIT 1000"
    ))
    .bind(zone.map(|z| z.as_str()))
    .bind(at.map(|t| SlotStart::containing(t).at()))
    .fetch_all(pool)
    .await
}

/// The feed's entries of a zone-hour: the granted plates at their level and kind, and the pass
/// holders (`pass_plates`: plate and the pass's tier level); one per plate, in ascending plate
/// order. The highest level wins; on a tie the grant is shown.
pub async fn feed_entries(
    pool: &sqlx::PgPool,
    zone: &ZoneCode,
    start: SlotStart,
    pass_plates: Vec<(String, i16)>,
) -> Result<Vec<FeedEntry>, sqlx::Error> {
    let granted: Vec<(String, i16, String)> =
        sqlx::query_as("SELECT plate, level, kind FROM granted_levels($1, $2)")
            .bind(zone.as_str())
            .bind(start.at())
            .fetch_all(pool)
            .await?;
    let mut by_plate: std::collections::BTreeMap<String, FeedEntry> = pass_plates
        .into_iter()
        .map(|(p, level)| {
            let e = FeedEntry {
                plate: p.clone(),
                source: "pass".into(),
                kind: None,
                level: level.clamp(1, MAX_LEVEL as i16) as u8,
            };
            (p, e)
        })
        .collect();
    for (plate, level, kind) in granted {
        let level = level.clamp(1, MAX_LEVEL as i16) as u8;
        let e = FeedEntry {
            plate: plate.clone(),
            source: "grant".into(),
            kind: Some(kind),
            level,
        };
        match by_plate.get(&plate) {
            Some(old) if old.level > level => {}
            _ => {
                by_plate.insert(plate, e);
            }
        }
    }
    Ok(by_plate.into_values().collect())
}

/// Whether a grant of `plate` for exactly `zone` and `[from, to)` exists and is not ended.
pub async fn exists(
    pool: &PgPool,
    plate: &str,
    zone: &str,
    from: DateTime<Utc>,
    to: DateTime<Utc>,
) -> Result<bool, sqlx::Error> {
    sqlx::query_scalar(
        "SELECT EXISTS (SELECT 1 FROM grants WHERE plate = $1 AND zones = ARRAY[$2] AND from_at = $3 AND to_at = $4 AND ended_at IS NULL)",
    )
    .bind(plate)
    .bind(zone)
    .bind(from)
    .bind(to)
    .fetch_one(pool)
    .await
}

/// The granted plates of each hour of a zone's day with their level (`hours[h]` for the hour
/// starting `day_start + h`, `n_hours` of them: 23 to 25 in a local day), for the simulated day.
pub async fn granted_by_hour(
    pool: &PgPool,
    zone: &str,
    day_start: DateTime<Utc>,
    n_hours: usize,
) -> Result<Vec<Vec<(String, u8)>>, sqlx::Error> {
    let rows: Vec<(i32, String, i16)> = sqlx::query_as(
        "SELECT h, g.plate, g.level FROM generate_series(0, $3 - 1) AS h,
                LATERAL granted_levels($1, $2 + h * interval '1 hour') g ORDER BY h, g.plate",
    )
    .bind(zone)
    .bind(day_start)
    .bind(n_hours as i32)
    .fetch_all(pool)
    .await?;
    let mut hours = vec![Vec::new(); n_hours];
    for (h, plate, level) in rows {
        hours[h as usize].push((plate, level.clamp(1, MAX_LEVEL as i16) as u8));
    }
    Ok(hours)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_levels_by_kind() {
        assert_eq!(default_level("emergency"), Some(3));
        assert_eq!(default_level("transit"), Some(2));
        for k in ["delivery", "cyclist", "low_income", "other"] {
            assert_eq!(default_level(k), Some(1), "{k}");
        }
        assert_eq!(default_level("taxi"), None);
    }
}
