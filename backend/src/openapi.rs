//! The OpenAPI 3.1 document of the JSON API, served at `GET /api/openapi.json`.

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

#[derive(OpenApi)]
#[openapi(
    info(title = "Priority Pass API", version = "1", description = "Drivers buy hourly zone passes; controllers read entitlements; admins set prices."),
    paths(
        crate::auth::register, crate::auth::login, crate::auth::logout, crate::auth::me,
        crate::vehicles::post_vehicle, crate::vehicles::get_vehicles, crate::vehicles::delete_vehicle,
        crate::zones::get_zones, crate::zones::get_slots, crate::zones::put_zone, crate::zones::put_slot,
        crate::quotes::post_quote,
        crate::passes::post_pass, crate::passes::get_passes, crate::passes::post_cancel,
        crate::wallet::get_wallet, crate::payments::post_top_up, crate::payments::get_top_up, crate::payments::post_webhook,
        crate::entitlements::post_device, crate::entitlements::get_devices, crate::entitlements::delete_device, crate::vehicles::post_verify, crate::entitlements::get_entitlements, crate::entitlements::post_detections,
        crate::audit::get_audit,
        crate::policy::put_policy, crate::policy::get_policy,
        crate::pricing::post_run, crate::pricing::get_runs, crate::pricing::get_run, crate::pricing::post_publish, crate::pricing::get_market,
        crate::simulate::api::post_simulation, crate::simulate::api::get_simulation, crate::simulate::api::post_cancel,
        crate::settlement::post_settlement, crate::reports::get_payouts, crate::reports::get_rebates,
        crate::clock_api::post_clock, crate::clock_api::get_clock,
    ),
    modifiers(&Security)
)]
pub struct ApiDoc;

pub async fn openapi_json() -> axum::Json<utoipa::openapi::OpenApi> {
    axum::Json(ApiDoc::openapi())
}
