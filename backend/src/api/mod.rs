//! The JSON API, the HTTP layer above the domain: it parses requests, calls one domain service
//! per handler and renders the answer or the refusal. Nothing below imports it.
//!
//! - [`error`]: the one error type, rendered as RFC 9457 problem bodies; [`problems`]: the one
//!   place where the domain's error enums become statuses and problem types.
//! - [`extract`]: JSON / path / query extractors whose rejections name the offending field.
//! - [`openapi`]: the OpenAPI document's base and completion.
//! - one module per concept with its handlers and `routes()`.

pub mod audit;
pub mod auth;
pub mod clock;
pub mod entitlements;
pub mod error;
pub mod extract;
pub mod grants;
pub mod low_income;
pub mod monitoring;
pub mod openapi;
pub mod passes;
pub mod payments;
pub mod policy;
pub mod pricing;
pub mod problems;
pub mod quotes;
pub mod reports;
pub mod route_passes;
pub mod settlement;
pub mod simulate;
pub mod statements;
pub mod vehicles;
pub mod wallet;
pub mod zones;

use crate::state::AppState;

/// The documented routes of the API, concept by concept; the OpenAPI document is collected from
/// the same declarations (`utoipa_axum`).
pub fn routes() -> utoipa_axum::router::OpenApiRouter<AppState> {
    utoipa_axum::router::OpenApiRouter::with_openapi(openapi::base())
        .merge(auth::routes())
        .merge(vehicles::routes())
        .merge(zones::routes())
        .merge(quotes::routes())
        .merge(passes::routes())
        .merge(route_passes::routes())
        .merge(wallet::routes())
        .merge(payments::routes())
        .merge(entitlements::routes())
        .merge(grants::routes())
        .merge(policy::routes())
        .merge(pricing::routes())
        .merge(settlement::routes())
        .merge(reports::routes())
        .merge(low_income::routes())
        .merge(statements::routes())
        .merge(simulate::routes())
        .merge(audit::routes())
        .merge(clock::routes())
}
