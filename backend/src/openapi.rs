//! The OpenAPI 3.1 document of the JSON API, served at `GET /api/openapi.json`: its frame here,
//! its paths from the routes' own declarations.

use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::{Modify, OpenApi};

struct Security;

impl Modify for Security {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        let c = openapi.components.get_or_insert_with(Default::default);
        c.add_security_scheme(
            "bearer",
            SecurityScheme::Http(
                HttpBuilder::new()
                    .scheme(HttpAuthScheme::Bearer)
                    .description(Some("user session token (pps_...)"))
                    .build(),
            ),
        );
        c.add_security_scheme(
            "device",
            SecurityScheme::Http(
                HttpBuilder::new()
                    .scheme(HttpAuthScheme::Bearer)
                    .description(Some("controller device token (ppd_...)"))
                    .build(),
            ),
        );
    }
}

/// The document's frame: info, security schemes and the one route that is routed only with a
/// simulated clock. Every other path comes from the routes themselves (`startup::api_routes`; the whole
/// document is `startup::openapi_document`).
#[derive(OpenApi)]
#[openapi(
    info(title = "Priority Pass API", version = "1", description = "Drivers buy hourly zone passes; controllers read entitlements; admins set prices."),
    paths(crate::clock_api::post_clock),
    modifiers(&Security)
)]
pub struct ApiDoc;

/// The frame of the document, before the routes add their paths.
pub fn base() -> utoipa::openapi::OpenApi {
    ApiDoc::openapi()
}
