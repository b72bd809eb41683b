//! The JSON API, the HTTP layer above the domain: it parses requests, calls one domain service
//! per handler and renders the answer or the refusal. Nothing below imports it.
//!
//! - [`error`]: the one error type, rendered as RFC 9457 problem bodies; [`problems`]: the one
//!   place where the domain's error enums become statuses and problem types.
//! - [`extract`]: JSON / path / query extractors whose rejections name the offending field.
//! - [`openapi`]: the OpenAPI document's base and completion.
//! - one module per concept with its handlers and `routes()`.

pub mod clock;
pub mod entitlements;
pub mod error;
pub mod extract;
pub mod grants;
pub mod monitoring;
pub mod openapi;
pub mod policy;
pub mod pricing;
pub mod problems;
pub mod settlement;
pub mod simulate;

use crate::state::AppState;

/// The documented routes of the API, concept by concept; the OpenAPI document is collected from
/// the same declarations (`utoipa_axum`).
pub fn routes() -> utoipa_axum::router::OpenApiRouter<AppState> {
    use crate::domain;
    utoipa_axum::router::OpenApiRouter::with_openapi(openapi::base())
        .merge(domain::auth::routes())
        .merge(domain::vehicles::routes())
        .merge(domain::zones::routes())
        .merge(domain::quotes::routes())
        .merge(domain::passes::routes())
        .merge(domain::route_passes::routes())
        .merge(domain::wallet::routes())
        .merge(domain::payments::routes())
        .merge(entitlements::routes())
        .merge(grants::routes())
        .merge(policy::routes())
        .merge(pricing::routes())
        .merge(settlement::routes())
        .merge(domain::reports::routes())
        .merge(domain::low_income::routes())
        .merge(domain::statements::routes())
        .merge(simulate::routes())
        .merge(domain::audit::routes())
        .merge(clock::routes())
}
