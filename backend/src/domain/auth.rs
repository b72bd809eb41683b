//! Users, password hashing, sessions and bearer tokens (the HTTP side, extractors, cookies and
//! CSRF, is in [`crate::api::auth`]; the per-IP limits are in [`crate::infra::rate_limit`], the
//! session types in [`crate::domain::sessions`]).
//!
//! * Passwords: argon2id with OWASP parameters (m = 19456 KiB, t = 2, p = 1), hashed on the
//!   a fixed set of hashing threads (one per core), at most that many at once (a request that
//!   waits more than 3 s for a slot gets 503 with Retry-After), never on the async runtime.
//! * Tokens: 32 random bytes, URL-safe base64, prefixed `pps_` (user sessions) or `ppd_`
//!   (controller devices). Only SHA-256(secret || token) is stored. A new token is issued at every
//!   login (no session fixation). The same token works as `Authorization: Bearer` and as the
//!   `pp_session` cookie.
//! * CSRF: each session has a CSRF token (the rule that checks it is in [`crate::api::auth`]).

use argon2::password_hash::{
    rand_core::OsRng, PasswordHash, PasswordHasher, PasswordVerifier, SaltString,
};
use argon2::{Algorithm, Argon2, Params, Version};
use base64::Engine;
use chrono::{DateTime, Duration, Utc};
use sha2::{Digest, Sha256};
use sqlx::PgPool;
use uuid::Uuid;

pub use crate::domain::sessions::{CurrentUser, SessionCache, UserView, SESSION_TTL};
use crate::domain::{FieldError, Role};
use crate::infra::db::is_unique_violation;

/// The refusals of accounts and sessions.
#[derive(Debug, thiserror::Error)]
pub enum AuthError {
    #[error(transparent)]
    Invalid(#[from] FieldError),
    /// Sign-up with an email an account already has.
    #[error("an account with this email exists")]
    EmailTaken,
    /// Every hashing slot stayed taken for [`HASH_WAIT`]: come back later.
    #[error("the service is busy")]
    Busy,
    #[error(transparent)]
    Db(#[from] sqlx::Error),
    #[error(transparent)]
    Internal(#[from] anyhow::Error),
}

fn argon2() -> Argon2<'static> {
    Argon2::new(
        Algorithm::Argon2id,
        Version::V0x13,
        Params::new(19456, 2, 1, None).expect("valid params"),
    )
}

/// At most this many password hashes run at once (one per core): each takes argon2's 19 MiB and a
/// core for tens of milliseconds, so a flood of sign-ups or logins cannot exhaust memory or queue
/// without bound.
fn hash_slot_count() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(2)
        .clamp(1, 8)
}

fn hash_slots() -> &'static tokio::sync::Semaphore {
    static SLOTS: std::sync::OnceLock<tokio::sync::Semaphore> = std::sync::OnceLock::new();
    SLOTS.get_or_init(|| tokio::sync::Semaphore::new(hash_slot_count()))
}

/// How long a request waits for a hashing slot before it is told to come back (503).
pub const HASH_WAIT: std::time::Duration = std::time::Duration::from_secs(3);

async fn hash_slot() -> Result<tokio::sync::SemaphorePermit<'static>, AuthError> {
    match tokio::time::timeout(HASH_WAIT, hash_slots().acquire()).await {
        Ok(Ok(p)) => Ok(p),
        _ => Err(AuthError::Busy),
    }
}

/// The threads that run argon2: as many as there are hashing slots, kept for the process's
/// life. A fixed set matters for memory, not only for CPU: each hash allocates 19 MiB, and the
/// allocator keeps a freed block for reuse by the thread (arena) that freed it; spread over the
/// blocking pool's hundreds of short-lived threads, that was hundreds of MiB held after a flood.
fn hash_pool() -> &'static rayon::ThreadPool {
    static POOL: std::sync::OnceLock<rayon::ThreadPool> = std::sync::OnceLock::new();
    POOL.get_or_init(|| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(hash_slot_count())
            .thread_name(|i| format!("argon2-{i}"))
            .build()
            .expect("the hashing threads start")
    })
}

/// Run `f` on the hashing threads and wait for it without blocking the async runtime.
async fn on_hash_thread<T: Send + 'static>(f: impl FnOnce() -> T + Send + 'static) -> T {
    let (tx, rx) = tokio::sync::oneshot::channel();
    hash_pool().spawn(move || {
        let _ = tx.send(f());
    });
    rx.await.expect("the hashing thread answers")
}

/// Hash a password off the async runtime, in one of the bounded hashing slots.
pub async fn hash_password(password: String) -> Result<String, AuthError> {
    let _slot = hash_slot().await?;
    Ok(hash_password_now(password).await?)
}

async fn hash_password_now(password: String) -> anyhow::Result<String> {
    on_hash_thread(move || {
        let salt = SaltString::generate(&mut OsRng);
        argon2()
            .hash_password(password.as_bytes(), &salt)
            .map(|h| h.to_string())
            .map_err(|e| anyhow::anyhow!("hashing failed: {e}"))
    })
    .await
}

/// Verify a password off the async runtime, in one of the bounded hashing slots. An account
/// without a usable hash (the simulated day's synthetic drivers have none) never matches.
pub async fn verify_password(password: String, hash: String) -> Result<bool, AuthError> {
    let _slot = hash_slot().await?;
    Ok(on_hash_thread(move || {
        let Ok(parsed) = PasswordHash::new(&hash) else {
            // Spend the same time as a real check.
            let salt = SaltString::generate(&mut OsRng);
            let _ = argon2().hash_password(password.as_bytes(), &salt);
            return false;
        };
        argon2()
            .verify_password(password.as_bytes(), &parsed)
            .is_ok()
    })
    .await)
}

/// A fresh random token with a prefix.
pub fn new_token(prefix: &str) -> String {
    let bytes: [u8; 32] = rand::random();
    format!(
        "{prefix}{}",
        base64::engine::general_purpose::URL_SAFE_NO_PAD.encode(bytes)
    )
}

pub fn token_hash(secret: &str, token: &str) -> Vec<u8> {
    let mut h = Sha256::new();
    h.update(secret.as_bytes());
    h.update([0u8]);
    h.update(token.as_bytes());
    h.finalize().to_vec()
}

/// Resolve a user session token (`secret` is the configured session secret; the cache spares a
/// read of the session table for [`SESSION_TTL`]).
pub async fn user_for_token(
    pool: &PgPool,
    sessions: &SessionCache,
    secret: &str,
    token: &str,
    now: DateTime<Utc>,
) -> Result<Option<CurrentUser>, AuthError> {
    let hash = token_hash(secret, token);
    if let Some(user) = sessions.get(&hash, now) {
        return Ok(Some(user));
    }
    #[derive(sqlx::FromRow)]
    struct SessionRow {
        id: Uuid,
        email: String,
        name: String,
        role: String,
        created_at: DateTime<Utc>,
        csrf_token: String,
        expires_at: DateTime<Utc>,
    }
    let row = sqlx::query_as::<_, SessionRow>(
        "SELECT u.id, u.email, u.name, u.role, u.created_at, s.csrf_token, s.expires_at FROM sessions s JOIN users u ON u.id = s.user_id WHERE s.token_hash = $1 AND s.expires_at > $2",
    )
    .bind(&hash)
    .bind(now)
    .fetch_optional(pool)
    .await?;
    Ok(row.map(|r| {
        let user = CurrentUser {
            id: r.id,
            email: r.email,
            name: r.name,
            role: Role::parse(&r.role).unwrap_or(Role::Driver),
            created_at: r.created_at,
            csrf_token: r.csrf_token,
            via_cookie: false,
            token_hash: hash,
        };
        sessions.put(&user, r.expires_at);
        user
    }))
}

pub fn parse_email(raw: &str) -> Result<String, FieldError> {
    let e = raw.trim().to_ascii_lowercase();
    let valid = e.len() <= 254
        && e.split_once('@').is_some_and(|(l, d)| {
            !l.is_empty() && d.contains('.') && !d.starts_with('.') && !d.ends_with('.')
        })
        && !e.chars().any(|c| c.is_whitespace() || c.is_control());
    if valid {
        Ok(e)
    } else {
        Err(FieldError::new(
            "email",
            "expected an email address like name@example.org",
        ))
    }
}

pub fn check_password(p: &str) -> Result<(), FieldError> {
    let n = p.chars().count();
    if !(8..=128).contains(&n) {
        return Err(FieldError::new(
            "password",
            "a password has 8 to 128 characters",
        ));
    }
    Ok(())
}

pub fn check_name(n: &str) -> Result<String, FieldError> {
    let t = n.trim();
    if t.is_empty() || t.chars().count() > 100 || t.chars().any(|c| c.is_control()) {
        return Err(FieldError::new(
            "name",
            "a name has 1 to 100 printable characters",
        ));
    }
    Ok(t.to_string())
}

/// Create a user with a wallet (used by registration, the CLI and the demo seed).
pub async fn create_user(
    pool: &PgPool,
    email: &str,
    password: &str,
    name: &str,
    role: Role,
    now: DateTime<Utc>,
) -> Result<UserView, AuthError> {
    let email = parse_email(email)?;
    check_password(password)?;
    let name = check_name(name)?;
    let hash = hash_password(password.to_string()).await?;
    let id = Uuid::new_v4();
    let mut tx = pool.begin().await?;
    let r = sqlx::query("INSERT INTO users (id, email, name, role, password_hash, created_at) VALUES ($1, $2, $3, $4, $5, $6)")
        .bind(id)
        .bind(&email)
        .bind(&name)
        .bind(role.as_str())
        .bind(&hash)
        .bind(now)
        .execute(&mut *tx)
        .await;
    match r {
        Err(e) if is_unique_violation(&e, Some("users_email_key")) => {
            return Err(AuthError::EmailTaken)
        }
        r => r?,
    };
    crate::domain::ledger::open_wallet(&mut tx, id, now).await?;
    tx.commit().await?;
    Ok(UserView {
        id,
        email,
        name,
        role,
        created_at: now,
    })
}

/// Open a session for a user, valid `ttl_h` hours: (token, csrf token).
pub async fn open_session(
    pool: &PgPool,
    secret: &str,
    ttl_h: i64,
    user_id: Uuid,
    now: DateTime<Utc>,
) -> Result<(String, String), AuthError> {
    let token = new_token("pps_");
    let csrf = new_token("");
    sqlx::query("INSERT INTO sessions (token_hash, user_id, csrf_token, created_at, expires_at) VALUES ($1, $2, $3, $4, $5)")
        .bind(token_hash(secret, &token))
        .bind(user_id)
        .bind(&csrf)
        .bind(now)
        .bind(now + Duration::hours(ttl_h))
        .execute(pool)
        .await?;
    Ok((token, csrf))
}

/// End a session (sign-out): its row is deleted and this process's cache forgets it.
pub async fn end_session(
    pool: &PgPool,
    sessions: &SessionCache,
    token_hash: &[u8],
) -> Result<(), AuthError> {
    sqlx::query("DELETE FROM sessions WHERE token_hash = $1")
        .bind(token_hash)
        .execute(pool)
        .await?;
    sessions.forget(token_hash);
    Ok(())
}

/// Check email and password; None when they do not match.
pub async fn authenticate(
    pool: &PgPool,
    email: &str,
    password: &str,
) -> Result<Option<UserView>, AuthError> {
    let email = email.trim().to_ascii_lowercase();
    // No account's email holds a NUL (sign-up refuses control characters), and PostgreSQL's text
    // cannot even be asked for one: such an email is unknown, as any other.
    if email.contains('\0') {
        hash_password(password.to_string()).await?;
        return Ok(None);
    }
    #[derive(sqlx::FromRow)]
    struct UserRow {
        id: Uuid,
        email: String,
        name: String,
        role: String,
        password_hash: String,
        created_at: DateTime<Utc>,
    }
    let row = sqlx::query_as::<_, UserRow>(
        "SELECT id, email, name, role, password_hash, created_at FROM users WHERE email = $1",
    )
    .bind(&email)
    .fetch_optional(pool)
    .await?;
    let Some(row) = row else {
        // Spend the same time as a real check so that timing does not reveal accounts.
        hash_password(password.to_string()).await?;
        return Ok(None);
    };
    let ok = verify_password(password.to_string(), row.password_hash).await?;
    Ok(ok.then(|| UserView {
        id: row.id,
        email: row.email,
        name: row.name,
        role: Role::parse(&row.role).unwrap_or(Role::Driver),
        created_at: row.created_at,
    }))
}

/// A user's wallet balance (0 for a user without a wallet) [cents].
pub async fn wallet_balance(pool: &PgPool, user_id: Uuid) -> Result<i64, AuthError> {
    Ok(
        sqlx::query_scalar("SELECT balance FROM accounts WHERE user_id = $1")
            .bind(user_id)
            .fetch_optional(pool)
            .await?
            .unwrap_or(0),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn emails_are_checked() {
        assert_eq!(parse_email(" A@Example.org ").unwrap(), "a@example.org");
        assert!(parse_email("nope").is_err());
        assert!(parse_email("a@b").is_err());
        assert!(parse_email("a b@c.org").is_err());
    }

    #[tokio::test]
    async fn passwords_hash_and_verify() {
        let h = hash_password("correct horse".into()).await.unwrap();
        assert!(h.starts_with("$argon2id$v=19$m=19456,t=2,p=1$"));
        assert!(verify_password("correct horse".into(), h.clone())
            .await
            .unwrap());
        assert!(!verify_password("wrong horse".into(), h).await.unwrap());
    }
}
