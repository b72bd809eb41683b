//! The HTTP side of authentication: the request's token (bearer header or session cookie), the
//! CSRF rule, the `CurrentUser` and role extractors, the client's IP, the session cookie, and the
//! sign-up / sign-in / sign-out / me routes. Users, passwords and sessions are in
//! [`crate::domain::auth`].
//!
//! * CSRF: state-changing requests authenticated by the cookie need `X-CSRF-Token` equal to the
//!   session's CSRF token, or `Sec-Fetch-Site: same-origin`. Bearer requests need neither.

use std::net::{IpAddr, SocketAddr};

use axum::extract::{ConnectInfo, FromRequestParts, State};
use axum::http::{header, request::Parts, HeaderMap, HeaderValue, Method, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};

use crate::api::error::{AppError, AppResult};
use crate::api::extract::ApiJson;
use crate::domain::auth::{self as accounts, CurrentUser, UserView};
use crate::domain::Role;
use crate::state::AppState;

pub const SESSION_COOKIE: &str = "pp_session";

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

/// Resolve a user session token with the state's pool, session cache, secret and clock.
pub async fn user_for_token(state: &AppState, token: &str) -> AppResult<Option<CurrentUser>> {
    Ok(accounts::user_for_token(
        &state.pool,
        &state.sessions,
        &state.config.session_secret,
        token,
        state.clock.now(),
    )
    .await?)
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

/// Open a session for a user with the state's secret, session lifetime and clock: (token, csrf
/// token).
pub async fn open_session(state: &AppState, user_id: uuid::Uuid) -> AppResult<(String, String)> {
    Ok(accounts::open_session(
        &state.pool,
        &state.config.session_secret,
        state.config.session_ttl_h,
        user_id,
        state.clock.now(),
    )
    .await?)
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

/// The answer of a sign-up or sign-in: the user, the session's token in the body and its cookie.
fn signed_in(
    state: &AppState,
    status: StatusCode,
    user: UserView,
    session: (String, String),
) -> Response {
    let (token, csrf_token) = session;
    let mut resp = (
        status,
        axum::Json(AuthResponse {
            user,
            token: token.clone(),
            csrf_token,
        }),
    )
        .into_response();
    resp.headers_mut()
        .insert(header::SET_COOKIE, session_cookie(state, &token));
    resp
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
    let user = accounts::create_user(
        &state.pool,
        &req.email,
        &req.password,
        &req.name,
        Role::Driver,
        state.clock.now(),
    )
    .await?;
    let session = open_session(&state, user.id).await?;
    Ok(signed_in(&state, StatusCode::CREATED, user, session))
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
    let user = accounts::authenticate(&state.pool, &req.email, &req.password)
        .await?
        .ok_or(AppError::Unauthorized)?;
    let session = open_session(&state, user.id).await?;
    Ok(signed_in(&state, StatusCode::OK, user, session))
}

#[utoipa::path(post, path = "/api/v1/auth/logout", tag = "auth", responses((status = 204)), security(("bearer" = [])))]
pub async fn logout(State(state): State<AppState>, user: CurrentUser) -> AppResult<Response> {
    accounts::end_session(&state.pool, &state.sessions, &user.token_hash).await?;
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
    let balance = accounts::wallet_balance(&state.pool, user.id).await?;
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
