//! The in-memory cache of the controllers' entitlement feed (see [`crate::domain::entitlements`]).

use chrono::{DateTime, Utc};

use crate::domain::{SlotStart, ZoneCode};

/// The entitlement feed of recent zone-hours, kept in memory for at most [`FEED_TTL`]: every
/// signal controller of a zone polls it every few seconds. A purchase, cancellation or slot change
/// made through this process drops the zone-hour at once (see the callers of
/// [`FeedCache::invalidate`]), so this process never serves a feed older than its own writes;
/// another instance's writes show within `FEED_TTL`.
pub struct FeedCache(moka::sync::Cache<(String, DateTime<Utc>), Feed>);

/// (tau, one entry per entitled plate in ascending plate order)
pub type Feed = (f64, std::sync::Arc<Vec<FeedEntry>>);

/// An entitled plate of a zone-hour and why: a bought pass (level 1) or an authority grant (its
/// kind and level, `crate::domain::grants`). One per plate: the highest level wins.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize, utoipa::ToSchema)]
pub struct FeedEntry {
    pub plate: String,
    /// `pass` or `grant`.
    pub source: String,
    /// The grant's kind (`transit`, `emergency`, `delivery`, `cyclist`, `low_income`, `other`);
    /// null for a pass.
    pub kind: Option<String>,
    /// Priority level: a pass's tier (1 standard, 2 express), or the grant's level (1-3).
    pub level: u8,
}

pub const FEED_TTL: std::time::Duration = std::time::Duration::from_secs(1);

impl Default for FeedCache {
    fn default() -> Self {
        FeedCache(
            moka::sync::Cache::builder()
                .max_capacity(10_000)
                .time_to_live(FEED_TTL)
                .build(),
        )
    }
}

impl FeedCache {
    pub(crate) fn get(&self, zone: &ZoneCode, start: SlotStart) -> Option<Feed> {
        self.0.get(&(zone.to_string(), start.at()))
    }

    pub(crate) fn put(&self, zone: &ZoneCode, start: SlotStart, feed: Feed) {
        self.0.insert((zone.to_string(), start.at()), feed);
    }

    /// Drop every cached feed (after publishing a pricing run).
    pub fn clear(&self) {
        self.0.invalidate_all();
    }

    /// Drop the feed of one zone-hour (after a purchase, a cancellation or a slot change).
    pub fn invalidate(&self, zone: &str, start: DateTime<Utc>) {
        self.0.invalidate(&(zone.to_string(), start));
    }
}
