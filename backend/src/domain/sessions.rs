//! Who a request is: the authenticated user of a session, and the short-lived session cache.
//! (Authentication itself, passwords and tokens, is in [`crate::domain::auth`]; the extractors
//! are in [`crate::api::auth`].)

use chrono::{DateTime, Utc};
use serde::Serialize;
use uuid::Uuid;

use crate::domain::Role;

#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct UserView {
    pub id: Uuid,
    pub email: String,
    pub name: String,
    pub role: Role,
    pub created_at: DateTime<Utc>,
}

/// The authenticated user of a request.
#[derive(Debug, Clone)]
pub struct CurrentUser {
    pub id: Uuid,
    pub email: String,
    pub name: String,
    pub role: Role,
    pub created_at: DateTime<Utc>,
    pub csrf_token: String,
    pub via_cookie: bool,
    pub(crate) token_hash: Vec<u8>,
}

impl CurrentUser {
    pub fn view(&self) -> UserView {
        UserView {
            id: self.id,
            email: self.email.clone(),
            name: self.name.clone(),
            role: self.role,
            created_at: self.created_at,
        }
    }
}

/// Sessions looked up in the last [`SESSION_TTL`], so that a quote and its purchase do not each
/// read the session table. Signing out through this process forgets the session at once
/// ([`SessionCache::forget`]); a session ended through another instance stays usable there for at
/// most `SESSION_TTL`. A cached session never outlives its `expires_at`.
pub struct SessionCache(moka::sync::Cache<Vec<u8>, (DateTime<Utc>, CurrentUser)>);

pub const SESSION_TTL: std::time::Duration = std::time::Duration::from_secs(2);

impl Default for SessionCache {
    fn default() -> Self {
        SessionCache(
            moka::sync::Cache::builder()
                .max_capacity(50_000)
                .time_to_live(SESSION_TTL)
                .build(),
        )
    }
}

impl SessionCache {
    pub(crate) fn get(&self, hash: &[u8], now: DateTime<Utc>) -> Option<CurrentUser> {
        self.0
            .get(hash)
            .filter(|(expires, _)| *expires > now)
            .map(|(_, u)| u)
    }

    pub(crate) fn put(&self, user: &CurrentUser, expires: DateTime<Utc>) {
        self.0
            .insert(user.token_hash.clone(), (expires, user.clone()));
    }

    /// Forget a session (at sign-out).
    pub fn forget(&self, hash: &[u8]) {
        self.0.invalidate(hash);
    }
}
