//! Page plumbing: the signed-in user of a page (redirect to /login when absent), role guards,
//! CSRF-checked form bodies, HTML error pages, and the layout data every template shares.

use askama::Template;
use axum::body::Bytes;
use axum::extract::{FromRequest, FromRequestParts, Request};
use axum::http::{header, request::Parts, HeaderMap, HeaderValue, StatusCode};
use axum::response::{Html, IntoResponse, Redirect, Response};
use serde::de::DeserializeOwned;
use serde::Deserialize;

use crate::api::auth::{request_token, user_for_token};
use crate::api::error::AppError;
use crate::domain::auth::CurrentUser;
use crate::domain::Role;
use crate::state::AppState;

/// What the layout (header, navigation, flash message) needs.
pub struct Layout {
    /// "driver", "admin", "finance", or "" when signed out.
    pub role: &'static str,
    pub name: String,
    pub csrf: String,
    /// The active navigation entry.
    pub nav: &'static str,
    pub flash: Option<String>,
}

impl Layout {
    pub fn new(user: Option<&CurrentUser>, nav: &'static str) -> Layout {
        match user {
            Some(u) => Layout {
                role: u.role.as_str(),
                name: u.name.clone(),
                csrf: u.csrf_token.clone(),
                nav,
                flash: None,
            },
            None => Layout {
                role: "",
                name: String::new(),
                csrf: String::new(),
                nav,
                flash: None,
            },
        }
    }
    pub fn flash(mut self, f: Option<String>) -> Layout {
        self.flash = f;
        self
    }
    /// `aria-current` for a navigation link.
    pub fn current(&self, nav: &str) -> &'static str {
        if self.nav == nav {
            "page"
        } else {
            "false"
        }
    }
}

/// A form error shown inline: the message and the field it concerns.
#[derive(Default, Clone)]
pub struct FormError {
    pub message: String,
    pub field: String,
}

impl FormError {
    pub fn from_app(e: &AppError) -> FormError {
        let field = match e {
            AppError::Invalid { field, .. } | AppError::Conflict { field, .. } => {
                field.clone().unwrap_or_default()
            }
            AppError::Zones { .. } => "zones".to_string(),
            _ => String::new(),
        };
        let message = match e {
            AppError::Internal(_) => {
                "Something went wrong on our side. Please try again.".to_string()
            }
            AppError::Unavailable => {
                "The service is busy. Please try again in a moment.".to_string()
            }
            AppError::RateLimited { retry_after_s } => {
                format!("Too many attempts. Try again in {retry_after_s} seconds.")
            }
            other => capitalize(&other.to_string()),
        };
        FormError { message, field }
    }
    pub fn msg(message: impl Into<String>, field: &str) -> FormError {
        FormError {
            message: message.into(),
            field: field.to_string(),
        }
    }
}

pub fn capitalize(s: &str) -> String {
    let mut c = s.chars();
    match c.next() {
        Some(f) => f.to_uppercase().collect::<String>() + c.as_str(),
        None => String::new(),
    }
}

#[derive(Template)]
#[template(path = "error.html")]
struct ErrorPage {
    l: Layout,
    status: u16,
    heading: String,
    detail: String,
}

/// An error of a page handler: a redirect (e.g. to sign in) or an HTML error page.
pub enum PageError {
    Redirect(String),
    Page {
        status: StatusCode,
        heading: String,
        detail: String,
        user: Option<Box<CurrentUser>>,
    },
}

impl PageError {
    pub fn new(status: StatusCode, heading: &str, detail: impl Into<String>) -> PageError {
        PageError::Page {
            status,
            heading: heading.to_string(),
            detail: detail.into(),
            user: None,
        }
    }
    pub fn not_found(what: &str) -> PageError {
        PageError::new(
            StatusCode::NOT_FOUND,
            "Not found",
            format!("There is no such {what}."),
        )
    }
    pub fn for_user(self, u: &CurrentUser) -> PageError {
        match self {
            PageError::Page {
                status,
                heading,
                detail,
                ..
            } => PageError::Page {
                status,
                heading,
                detail,
                user: Some(Box::new(u.clone())),
            },
            r => r,
        }
    }
}

impl From<crate::simulate::SimError> for PageError {
    fn from(e: crate::simulate::SimError) -> Self {
        AppError::from(e).into()
    }
}

impl From<AppError> for PageError {
    fn from(e: AppError) -> Self {
        if matches!(e, AppError::Unauthorized) {
            return PageError::Redirect("/login".into());
        }
        let status = e.status();
        let heading = match status {
            StatusCode::NOT_FOUND => "Not found",
            StatusCode::FORBIDDEN => "Not allowed",
            StatusCode::INTERNAL_SERVER_ERROR => "Something went wrong",
            StatusCode::SERVICE_UNAVAILABLE => "Service busy",
            s if s.is_client_error() => "That did not work",
            _ => "Error",
        };
        PageError::new(status, heading, FormError::from_app(&e).message)
    }
}

impl From<askama::Error> for PageError {
    fn from(e: askama::Error) -> Self {
        tracing::error!(error = %e, "template rendering failed");
        PageError::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            "Something went wrong",
            "The page could not be rendered.",
        )
    }
}

impl IntoResponse for PageError {
    fn into_response(self) -> Response {
        match self {
            PageError::Redirect(to) => see_other(&to),
            PageError::Page {
                status,
                heading,
                detail,
                user,
            } => {
                let page = ErrorPage {
                    l: Layout::new(user.as_deref(), ""),
                    status: status.as_u16(),
                    heading,
                    detail,
                };
                match page.render() {
                    Ok(html) => (status, html_headers(), Html(html)).into_response(),
                    Err(_) => (status, "error").into_response(),
                }
            }
        }
    }
}

pub type PageResult<T = Response> = Result<T, PageError>;

/// Security headers of every page (the pages use no inline script or style).
pub fn html_headers() -> [(header::HeaderName, HeaderValue); 4] {
    [
        (header::CONTENT_SECURITY_POLICY, HeaderValue::from_static("default-src 'self'; img-src 'self' data:; style-src 'self'; script-src 'self'; connect-src 'self'; form-action 'self'; frame-ancestors 'none'; base-uri 'none'")),
        (header::X_CONTENT_TYPE_OPTIONS, HeaderValue::from_static("nosniff")),
        (header::REFERRER_POLICY, HeaderValue::from_static("same-origin")),
        (header::CACHE_CONTROL, HeaderValue::from_static("no-store")),
    ]
}

/// Render a template as a 200 page.
pub fn render<T: Template>(t: &T) -> PageResult {
    render_status(StatusCode::OK, t)
}

pub fn render_status<T: Template>(status: StatusCode, t: &T) -> PageResult {
    Ok((status, html_headers(), Html(t.render()?)).into_response())
}

/// POST-redirect-GET: 303 See Other.
pub fn see_other(to: &str) -> Response {
    Redirect::to(to).into_response()
}

// ---------------------------------------------------------------- users of a page

async fn page_user(parts: &mut Parts, state: &AppState) -> Result<Option<CurrentUser>, PageError> {
    if let Some(u) = parts.extensions.get::<CurrentUser>() {
        return Ok(Some(u.clone()));
    }
    let Some((token, via_cookie)) = request_token(&parts.headers) else {
        return Ok(None);
    };
    if token.starts_with("ppd_") {
        return Ok(None);
    }
    let user = user_for_token(state, &token)
        .await
        .map_err(PageError::from)?;
    Ok(user.map(|mut u| {
        u.via_cookie = via_cookie;
        parts.extensions.insert(u.clone());
        u
    }))
}

fn login_redirect(parts: &Parts) -> PageError {
    let next = parts
        .uri
        .path_and_query()
        .map(|p| p.as_str())
        .unwrap_or("/");
    if parts.method == axum::http::Method::GET && next != "/" {
        PageError::Redirect(format!(
            "/login?next={}",
            form_urlencoded::byte_serialize(next.as_bytes()).collect::<String>()
        ))
    } else {
        PageError::Redirect("/login".into())
    }
}

/// The user of a page, if signed in.
pub struct Viewer(pub Option<CurrentUser>);

impl FromRequestParts<AppState> for Viewer {
    type Rejection = PageError;
    async fn from_request_parts(
        parts: &mut Parts,
        state: &AppState,
    ) -> Result<Self, Self::Rejection> {
        Ok(Viewer(page_user(parts, state).await?))
    }
}

/// A signed-in user of any role (else: redirect to /login?next=...).
pub struct SignedIn(pub CurrentUser);

impl FromRequestParts<AppState> for SignedIn {
    type Rejection = PageError;
    async fn from_request_parts(
        parts: &mut Parts,
        state: &AppState,
    ) -> Result<Self, Self::Rejection> {
        page_user(parts, state)
            .await?
            .map(SignedIn)
            .ok_or_else(|| login_redirect(parts))
    }
}

macro_rules! page_role {
    ($name:ident, $doc:literal, $who:literal, [$($role:path),+]) => {
        #[doc = $doc]
        pub struct $name(pub CurrentUser);
        impl FromRequestParts<AppState> for $name {
            type Rejection = PageError;
            async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, Self::Rejection> {
                let SignedIn(u) = SignedIn::from_request_parts(parts, state).await?;
                if [$($role),+].contains(&u.role) {
                    Ok($name(u))
                } else {
                    Err(PageError::new(StatusCode::FORBIDDEN, "Not allowed", concat!("This page is for ", $who, ". You are signed in as another role.")).for_user(&u))
                }
            }
        }
    };
}

page_role!(DriverPage, "A signed-in driver.", "drivers", [Role::Driver]);
page_role!(
    AdminPage,
    "A signed-in city admin.",
    "city admins",
    [Role::Admin]
);
page_role!(
    FinancePage,
    "A signed-in finance user or admin.",
    "finance and city admins",
    [Role::Finance, Role::Admin]
);

// ---------------------------------------------------------------- forms

#[derive(Deserialize)]
struct CsrfField {
    #[serde(default)]
    csrf_token: Option<String>,
}

fn fetch_site(headers: &HeaderMap) -> Option<&str> {
    headers.get("sec-fetch-site").and_then(|v| v.to_str().ok())
}

/// A url-encoded form body, CSRF-checked.
///
/// With a signed-in user (put a user extractor before it in the handler): the form's hidden
/// `csrf_token` must equal the session's, or the browser must say `Sec-Fetch-Site: same-origin`.
/// Without one (sign-in, sign-up): a browser's cross-site post is refused.
pub struct CsrfForm<T>(pub T);

impl<T: DeserializeOwned> FromRequest<AppState> for CsrfForm<T> {
    type Rejection = PageError;
    async fn from_request(req: Request, state: &AppState) -> Result<Self, Self::Rejection> {
        let (mut parts, body) = req.into_parts();
        let user = page_user(&mut parts, state).await?;
        let site = fetch_site(&parts.headers).map(str::to_string);
        let bytes = Bytes::from_request(Request::from_parts(parts, body), state)
            .await
            .map_err(|_| {
                PageError::new(
                    StatusCode::PAYLOAD_TOO_LARGE,
                    "Form too large",
                    "The form could not be read.",
                )
            })?;
        let field: CsrfField =
            serde_urlencoded::from_bytes(&bytes).unwrap_or(CsrfField { csrf_token: None });
        let forbidden = || {
            PageError::new(StatusCode::FORBIDDEN, "Form expired", "This form came from another page or expired. Go back, reload the page and try again.")
        };
        match &user {
            Some(u) => {
                let token_ok = field
                    .csrf_token
                    .as_deref()
                    .is_some_and(|t| !t.is_empty() && t == u.csrf_token);
                if !token_ok && site.as_deref() != Some("same-origin") {
                    return Err(forbidden().for_user(u));
                }
            }
            None => {
                if matches!(site.as_deref(), Some("cross-site") | Some("same-site")) {
                    return Err(forbidden());
                }
            }
        }
        let value = serde_urlencoded::from_bytes::<T>(&bytes).map_err(|e| {
            PageError::new(
                StatusCode::BAD_REQUEST,
                "Bad form",
                format!("The form could not be read ({e})."),
            )
        })?;
        Ok(CsrfForm(value))
    }
}

/// Where a user lands after signing in.
pub fn home_of(role: Role) -> &'static str {
    match role {
        Role::Driver => "/zones",
        Role::Admin => "/admin",
        Role::Finance => "/finance",
    }
}

/// A safe local redirect target (`/path`, never `//host` or a URL).
pub fn safe_next(next: Option<&str>) -> Option<String> {
    let n = next?.trim();
    if n.starts_with('/')
        && !n.starts_with("//")
        && !n.contains('\\')
        && !n.chars().any(|c| c.is_control())
        && n.len() <= 512
    {
        Some(n.to_string())
    } else {
        None
    }
}

/// Money for people: `$4.50`.
pub fn money(cents: i64) -> String {
    crate::domain::Cents(cents).to_string()
}

/// Parse a dollar amount typed by a person (`20`, `20.5`, `$20.50`) into cents.
pub fn parse_dollars(raw: &str) -> Option<i64> {
    let s = raw.trim().trim_start_matches('$').trim().replace(',', "");
    if s.is_empty() || s.len() > 12 {
        return None;
    }
    let (whole, frac) = match s.split_once('.') {
        Some((w, f)) => (w, f),
        None => (s.as_str(), ""),
    };
    if whole.is_empty() && frac.is_empty()
        || frac.len() > 2
        || !whole.chars().all(|c| c.is_ascii_digit())
        || !frac.chars().all(|c| c.is_ascii_digit())
    {
        return None;
    }
    let w: i64 = if whole.is_empty() {
        0
    } else {
        whole.parse().ok()?
    };
    let f: i64 = if frac.is_empty() {
        0
    } else {
        format!("{frac:0<2}").parse().ok()?
    };
    w.checked_mul(100)?.checked_add(f)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dollars_parse() {
        assert_eq!(parse_dollars("20"), Some(2000));
        assert_eq!(parse_dollars("$20.5"), Some(2050));
        assert_eq!(parse_dollars(" 0.07 "), Some(7));
        assert_eq!(parse_dollars("1,000.00"), Some(100000));
        assert_eq!(parse_dollars(".5"), Some(50));
        assert_eq!(parse_dollars("1.234"), None);
        assert_eq!(parse_dollars("-3"), None);
        assert_eq!(parse_dollars("abc"), None);
        assert_eq!(parse_dollars(""), None);
        assert_eq!(parse_dollars("."), None);
    }

    #[test]
    fn next_must_be_local() {
        assert_eq!(safe_next(Some("/passes")), Some("/passes".into()));
        assert_eq!(safe_next(Some("//evil.example")), None);
        assert_eq!(safe_next(Some("https://evil.example")), None);
        assert_eq!(safe_next(Some("/\\evil")), None);
        assert_eq!(safe_next(None), None);
    }
}
