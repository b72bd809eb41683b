//! Server-rendered pages (driver purchase pages, admin dashboard, finance reports).
//! Templates (askama, checked at compile time) and static files live in the top-level `web/`
//! folder; the static files are embedded in the binary so that `cargo run` from any folder works.
//!
//! Every page works without JavaScript: forms post and redirect (POST-redirect-GET), charts are
//! SVG drawn on the server ([`svg`]). `web/static/app.js` only enhances (quote countdown, live
//! availability refresh).

mod admin;
mod city;
mod devices;
mod driver;
mod grants;
pub mod page;
mod plates;
mod route_passes;
mod simulation;
mod statements;
pub mod svg;

use axum::extract::Path;
use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::Router;

use crate::state::AppState;

/// The embedded static files: (name, content type, bytes).
const STATIC: &[(&str, &str, &[u8])] = &[
    (
        "app.css",
        "text/css; charset=utf-8",
        include_bytes!("../../../web/static/app.css"),
    ),
    (
        "app.js",
        "text/javascript; charset=utf-8",
        include_bytes!("../../../web/static/app.js"),
    ),
    (
        "favicon.svg",
        "image/svg+xml",
        include_bytes!("../../../web/static/favicon.svg"),
    ),
];

async fn static_file(Path(name): Path<String>) -> Response {
    match STATIC.iter().find(|(n, _, _)| *n == name) {
        Some((_, ct, body)) => (
            [
                (header::CONTENT_TYPE, HeaderValue::from_static(ct)),
                (
                    header::CACHE_CONTROL,
                    HeaderValue::from_static("public, max-age=300"),
                ),
                (
                    header::X_CONTENT_TYPE_OPTIONS,
                    HeaderValue::from_static("nosniff"),
                ),
            ],
            *body,
        )
            .into_response(),
        None => (StatusCode::NOT_FOUND, "not found").into_response(),
    }
}

/// Routes of the pages and static files (none under `/api/`).
pub fn router() -> Router<AppState> {
    Router::new()
        .route("/", get(driver::home))
        .route("/static/{name}", get(static_file))
        .route("/signup", get(driver::signup_form).post(driver::signup))
        .route("/login", get(driver::login_form).post(driver::login))
        .route("/logout", post(driver::logout))
        .route("/vehicles", get(driver::vehicles).post(driver::add_vehicle))
        .route("/vehicles/{id}/remove", post(driver::remove_vehicle))
        .route("/zones", get(driver::zone_map))
        .route("/zones/{code}", get(driver::zone_day))
        .route("/quotes", post(driver::post_quote))
        .route("/quotes/{id}", get(driver::quote))
        .route("/quotes/{id}/buy", post(driver::buy))
        .route("/routes", get(route_passes::show))
        .route("/routes/quote", post(route_passes::post_quote))
        .route("/routes/quotes/{id}", get(route_passes::quote))
        .route("/routes/quotes/{id}/buy", post(route_passes::buy))
        .route("/routes/{id}/cancel", post(route_passes::cancel))
        .route("/passes", get(driver::passes))
        .route("/passes/{id}", get(driver::receipt))
        .route("/passes/{id}/cancel", post(driver::cancel))
        .route("/wallet", get(driver::wallet))
        .route("/wallet/top-up", post(driver::top_up))
        .route("/wallet/statements/{month}", get(statements::show))
        .route("/admin", get(admin::dashboard))
        .route("/admin/zones", post(admin::save_zone))
        .route("/admin/zones/{code}", get(admin::zone_day))
        .route("/admin/audit", get(admin::audit))
        .route("/admin/devices", get(devices::show).post(devices::create))
        .route("/admin/devices/{id}/revoke", post(devices::revoke))
        .route("/admin/grants", get(grants::show).post(grants::create))
        .route("/admin/grants/{id}/end", post(grants::end))
        .route("/admin/plates", get(plates::show))
        .route("/admin/plates/{id}/verify", post(plates::verify))
        .route("/admin/users/{id}/low-income", post(plates::low_income))
        .route(
            "/admin/simulation",
            get(simulation::show).post(simulation::start),
        )
        .route("/admin/simulation/{id}/cancel", post(simulation::cancel))
        .route("/admin/zones/{code}/policy", post(city::save_policy))
        .route(
            "/admin/pricing",
            get(city::pricing_index).post(city::post_run),
        )
        .route("/admin/pricing/{id}", get(city::run_page))
        .route("/admin/pricing/{id}/publish", post(city::publish))
        .route("/admin/market/{code}", get(city::market))
        .route("/admin/settlements", post(city::settle))
        .route("/finance", get(city::finance))
        .route("/finance/payouts.csv", get(city::payouts_csv))
}
