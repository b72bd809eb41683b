//! Users, password hashing, sessions and bearer tokens, role extractors and CSRF (the per-IP
//! limits are in [`crate::infra::rate_limit`], the session types in [`crate::domain::sessions`]).
//!
//! * Passwords: argon2id with OWASP parameters (m = 19456 KiB, t = 2, p = 1), hashed on the
//!   a fixed set of hashing threads (one per core), at most that many at once (a request that
//!   waits more than 3 s for a slot gets 503 with Retry-After), never on the async runtime.
//! * Tokens: 32 random bytes, URL-safe base64, prefixed `pps_` (user sessions) or `ppd_`
//!   (controller devices). Only SHA-256(secret || token) is stored. A new token is issued at every
//!   login (no session fixation). The same token works as `Authorization: Bearer` and as the
//!   `pp_session` cookie.
//! * CSRF: state-changing requests authenticated by the cookie need `X-CSRF-Token` equal to the
//!   session's CSRF token, or `Sec-Fetch-Site: same-origin`. Bearer requests need neither.

use std::net::{IpAddr, SocketAddr};

use argon2::password_hash::{
    rand_core::OsRng, PasswordHash, PasswordHasher, PasswordVerifier, SaltString,
};
use argon2::{Algorithm, Argon2, Params, Version};
use axum::extract::{ConnectInfo, FromRequestParts, State};
use axum::http::{header, request::Parts, HeaderMap, HeaderValue, Method, StatusCode};
use axum::response::{IntoResponse, Response};
use base64::Engine;
use chrono::{DateTime, Duration, Utc};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use uuid::Uuid;

use crate::api::error::{AppError, AppResult};
use crate::api::extract::ApiJson;
pub use crate::domain::sessions::{CurrentUser, SessionCache, UserView, SESSION_TTL};
use crate::domain::Role;
use crate::infra::db::is_unique_violation;
use crate::state::AppState;

pub const SESSION_COOKIE: &str = "pp_session";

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

async fn hash_slot() -> AppResult<tokio::sync::SemaphorePermit<'static>> {
    match tokio::time::timeout(HASH_WAIT, hash_slots().acquire()).await {
        Ok(Ok(p)) => Ok(p),
        _ => Err(AppError::Busy { retry_after_s: 2 }),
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
pub async fn hash_password(password: String) -> AppResult<String> {
    let _slot = hash_slot().await?;
    hash_password_now(password)
        .await
        .map_err(AppError::Internal)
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
pub async fn verify_password(password: String, hash: String) -> AppResult<bool> {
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

/// The token of a request: from `Authorization: Bearer` or the session cookie.
pub fn request_token(headers: &HeaderMap) -> Option<(String, bool)> {
    if let Some(v) = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
    {
        if let Some(t) = v
            .strip_prefix("Bearer ")
            .or_else(|| v.strip_prefix("bearer "))
        {
            return Some((t.trim().to_string(), false));
        }
    }
    for v in headers.get_all(header::COOKIE) {
        let Ok(s) = v.to_str() else { continue };
        for part in s.split(';') {
            if let Some((k, val)) = part.trim().split_once('=') {
                if k == SESSION_COOKIE && !val.is_empty() {
                    return Some((val.to_string(), true));
                }
            }
        }
    }
    None
}

fn is_safe_method(m: &Method) -> bool {
    matches!(*m, Method::GET | Method::HEAD | Method::OPTIONS)
}

/// CSRF rule for cookie-authenticated requests.
pub fn csrf_ok(parts: &Parts, csrf_token: &str) -> bool {
    if is_safe_method(&parts.method) {
        return true;
    }
    if let Some(t) = parts
        .headers
        .get("x-csrf-token")
        .and_then(|v| v.to_str().ok())
    {
        return t == csrf_token;
    }
    matches!(
        parts
            .headers
            .get("sec-fetch-site")
            .and_then(|v| v.to_str().ok()),
        Some("same-origin")
    )
}

/// Resolve a user session token.
pub async fn user_for_token(state: &AppState, token: &str) -> AppResult<Option<CurrentUser>> {
    let hash = token_hash(&state.config.session_secret, token);
    let now = state.clock.now();
    if let Some(user) = state.sessions.get(&hash, now) {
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
    .fetch_optional(&state.pool)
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
        state.sessions.put(&user, r.expires_at);
        user
    }))
}

impl FromRequestParts<AppState> for CurrentUser {
    type Rejection = AppError;

    async fn from_request_parts(
        parts: &mut Parts,
        state: &AppState,
    ) -> Result<Self, Self::Rejection> {
        let (token, via_cookie) = request_token(&parts.headers).ok_or(AppError::Unauthorized)?;
        if token.starts_with("ppd_") {
            return Err(AppError::forbidden(
                "a controller device token reaches only controller routes",
            ));
        }
        let mut user = user_for_token(state, &token)
            .await?
            .ok_or(AppError::Unauthorized)?;
        user.via_cookie = via_cookie;
        if via_cookie && !csrf_ok(parts, &user.csrf_token) {
            return Err(AppError::forbidden("missing or wrong CSRF token (send X-CSRF-Token with cookie-authenticated requests)"));
        }
        Ok(user)
    }
}

macro_rules! role_extractor {
    ($name:ident, $doc:literal, [$($role:path),+]) => {
        #[doc = $doc]
        pub struct $name(pub CurrentUser);
        impl FromRequestParts<AppState> for $name {
            type Rejection = AppError;
            async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, Self::Rejection> {
                let u = CurrentUser::from_request_parts(parts, state).await?;
                if [$($role),+].contains(&u.role) {
                    Ok($name(u))
                } else {
                    Err(AppError::forbidden(format!("this route is not open to the {} role", u.role.as_str())))
                }
            }
        }
    };
}

role_extractor!(Driver, "An authenticated driver.", [Role::Driver]);
role_extractor!(Admin, "An authenticated city admin.", [Role::Admin]);
role_extractor!(
    FinanceOrAdmin,
    "An authenticated finance user or admin.",
    [Role::Finance, Role::Admin]
);

// ---------------------------------------------------------------- handlers

#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RegisterRequest {
    /// An email address with a dotted domain (compared case-insensitively).
    #[schema(
        max_length = 254,
        pattern = r"^[^@\s\x00-\x1f\x7f-\x9f]+@[^@\s.\x00-\x1f\x7f-\x9f]+(\.[^@\s.\x00-\x1f\x7f-\x9f]+)+$"
    )]
    pub email: String,
    #[schema(min_length = 8, max_length = 128)]
    pub password: String,
    /// 1 to 100 printable characters, not only spaces.
    #[schema(
        min_length = 1,
        max_length = 100,
        pattern = r"^[^\x00-\x1f\x7f-\x9f]*[^\s\x00-\x1f\x7f-\x9f][^\x00-\x1f\x7f-\x9f]*$"
    )]
    pub name: String,
}

#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct LoginRequest {
    pub email: String,
    pub password: String,
}

#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct AuthResponse {
    pub user: UserView,
    pub token: String,
    pub csrf_token: String,
}

#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct MeResponse {
    #[serde(flatten)]
    pub user: UserView,
    pub wallet_balance_cents: i64,
}

pub fn parse_email(raw: &str) -> AppResult<String> {
    let e = raw.trim().to_ascii_lowercase();
    let valid = e.len() <= 254
        && e.split_once('@').is_some_and(|(l, d)| {
            !l.is_empty() && d.contains('.') && !d.starts_with('.') && !d.ends_with('.')
        })
        && !e.chars().any(|c| c.is_whitespace() || c.is_control());
    if valid {
        Ok(e)
    } else {
        Err(AppError::invalid(
            "email",
            "expected an email address like name@example.org",
        ))
    }
}

pub fn check_password(p: &str) -> AppResult<()> {
    let n = p.chars().count();
    if !(8..=128).contains(&n) {
        return Err(AppError::invalid(
            "password",
            "a password has 8 to 128 characters",
        ));
    }
    Ok(())
}

pub fn check_name(n: &str) -> AppResult<String> {
    let t = n.trim();
    if t.is_empty() || t.chars().count() > 100 || t.chars().any(|c| c.is_control()) {
        return Err(AppError::invalid(
            "name",
            "a name has 1 to 100 printable characters",
        ));
    }
    Ok(t.to_string())
}

/// Create a user with a wallet (used by registration, the CLI and the demo seed).
pub async fn create_user(
    state: &AppState,
    email: &str,
    password: &str,
    name: &str,
    role: Role,
) -> AppResult<UserView> {
    let email = parse_email(email)?;
    check_password(password)?;
    let name = check_name(name)?;
    let hash = hash_password(password.to_string()).await?;
    let now = state.clock.now();
    let id = Uuid::new_v4();
    let mut tx = state.pool.begin().await?;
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
            return Err(AppError::Conflict {
                status: StatusCode::CONFLICT,
                kind: "email-taken",
                detail: "an account with this email exists".into(),
                field: Some("email".into()),
            })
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

/// Open a session for a user: (token, csrf token).
pub async fn open_session(state: &AppState, user_id: Uuid) -> AppResult<(String, String)> {
    let token = new_token("pps_");
    let csrf = new_token("");
    let now = state.clock.now();
    sqlx::query("INSERT INTO sessions (token_hash, user_id, csrf_token, created_at, expires_at) VALUES ($1, $2, $3, $4, $5)")
        .bind(token_hash(&state.config.session_secret, &token))
        .bind(user_id)
        .bind(&csrf)
        .bind(now)
        .bind(now + Duration::hours(state.config.session_ttl_h))
        .execute(&state.pool)
        .await?;
    Ok((token, csrf))
}

pub fn session_cookie(state: &AppState, token: &str) -> HeaderValue {
    let secure = if state.config.secure_cookies() {
        "; Secure"
    } else {
        ""
    };
    let max_age = state.config.session_ttl_h * 3600;
    HeaderValue::from_str(&format!(
        "{SESSION_COOKIE}={token}; HttpOnly; SameSite=Lax; Path=/; Max-Age={max_age}{secure}"
    ))
    .expect("valid cookie")
}

pub fn clear_cookie() -> HeaderValue {
    HeaderValue::from_static("pp_session=; HttpOnly; SameSite=Lax; Path=/; Max-Age=0")
}

#[utoipa::path(post, path = "/api/v1/auth/register", request_body = RegisterRequest, tag = "auth",
    responses((status = 201, body = AuthResponse), (status = 409, body = crate::api::error::Problem), (status = 422, body = crate::api::error::Problem),
              (status = 429, body = crate::api::error::Problem), (status = 503, body = crate::api::error::Problem)))]
pub async fn register(
    State(state): State<AppState>,
    ClientIp(ip): ClientIp,
    ApiJson(req): ApiJson<RegisterRequest>,
) -> AppResult<Response> {
    state
        .signup_limiter
        .check(ip)
        .map_err(|s| AppError::RateLimited { retry_after_s: s })?;
    let user = create_user(&state, &req.email, &req.password, &req.name, Role::Driver).await?;
    let (token, csrf_token) = open_session(&state, user.id).await?;
    let mut resp = (
        StatusCode::CREATED,
        axum::Json(AuthResponse {
            user,
            token: token.clone(),
            csrf_token,
        }),
    )
        .into_response();
    resp.headers_mut()
        .insert(header::SET_COOKIE, session_cookie(&state, &token));
    Ok(resp)
}

/// Check email and password; None when they do not match.
pub async fn authenticate(
    state: &AppState,
    email: &str,
    password: &str,
) -> AppResult<Option<UserView>> {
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
    .fetch_optional(&state.pool)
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

/// The client's IP address (loopback when the server runs without connect info, as in router tests).
pub struct ClientIp(pub IpAddr);

impl<S: Send + Sync> FromRequestParts<S> for ClientIp {
    type Rejection = std::convert::Infallible;
    async fn from_request_parts(parts: &mut Parts, _state: &S) -> Result<Self, Self::Rejection> {
        Ok(ClientIp(
            parts
                .extensions
                .get::<ConnectInfo<SocketAddr>>()
                .map(|c| c.0.ip())
                .unwrap_or(IpAddr::from([127, 0, 0, 1])),
        ))
    }
}

#[utoipa::path(post, path = "/api/v1/auth/login", request_body = LoginRequest, tag = "auth",
    responses((status = 200, body = AuthResponse), (status = 401, body = crate::api::error::Problem), (status = 429, body = crate::api::error::Problem), (status = 503, body = crate::api::error::Problem)))]
pub async fn login(
    State(state): State<AppState>,
    ClientIp(ip): ClientIp,
    ApiJson(req): ApiJson<LoginRequest>,
) -> AppResult<Response> {
    state
        .login_limiter
        .check(ip)
        .map_err(|s| AppError::RateLimited { retry_after_s: s })?;
    if req.email.len() > 254 || req.password.len() > 1024 {
        return Err(AppError::Unauthorized);
    }
    let user = authenticate(&state, &req.email, &req.password)
        .await?
        .ok_or(AppError::Unauthorized)?;
    let (token, csrf_token) = open_session(&state, user.id).await?;
    let mut resp = axum::Json(AuthResponse {
        user,
        token: token.clone(),
        csrf_token,
    })
    .into_response();
    resp.headers_mut()
        .insert(header::SET_COOKIE, session_cookie(&state, &token));
    Ok(resp)
}

#[utoipa::path(post, path = "/api/v1/auth/logout", tag = "auth", responses((status = 204)), security(("bearer" = [])))]
pub async fn logout(State(state): State<AppState>, user: CurrentUser) -> AppResult<Response> {
    sqlx::query("DELETE FROM sessions WHERE token_hash = $1")
        .bind(&user.token_hash)
        .execute(&state.pool)
        .await?;
    state.sessions.forget(&user.token_hash);
    let mut resp = StatusCode::NO_CONTENT.into_response();
    resp.headers_mut()
        .insert(header::SET_COOKIE, clear_cookie());
    Ok(resp)
}

#[utoipa::path(get, path = "/api/v1/me", tag = "auth", responses((status = 200, body = MeResponse), (status = 401, body = crate::api::error::Problem)), security(("bearer" = [])))]
pub async fn me(
    State(state): State<AppState>,
    user: CurrentUser,
) -> AppResult<axum::Json<MeResponse>> {
    let balance: i64 = sqlx::query_scalar("SELECT balance FROM accounts WHERE user_id = $1")
        .bind(user.id)
        .fetch_optional(&state.pool)
        .await?
        .unwrap_or(0);
    Ok(axum::Json(MeResponse {
        user: user.view(),
        wallet_balance_cents: balance,
    }))
}

/// The routes of this concept (each declared once, for the router and the OpenAPI document).
pub fn routes() -> utoipa_axum::router::OpenApiRouter<AppState> {
    use utoipa_axum::routes;
    utoipa_axum::router::OpenApiRouter::new()
        .routes(routes!(register))
        .routes(routes!(login))
        .routes(routes!(logout))
        .routes(routes!(me))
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
