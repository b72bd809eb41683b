//! The controller routes (devices, the entitlement feed, detections) and the device token
//! extractor; the records and rules are [`crate::domain::entitlements`].

use axum::extract::{FromRequestParts, State};
use axum::http::{request::Parts, StatusCode};
use serde::Deserialize;
use uuid::Uuid;

use crate::api::auth::{request_token, Admin};
use crate::api::error::{AppError, AppResult};
use crate::api::extract::{ApiJson, ApiPath, ApiQuery};
use crate::domain::entitlements::{
    create_device, device_of_token, entitlements, list_devices, revoke_device, store_detections,
    Detection, DetectionReceipt, Device, DeviceCreated, DeviceView, Entitlements,
    DETECTIONS_BODY_BYTES,
};
use crate::domain::{parse_instant, ZoneCode};
use crate::state::AppState;

impl FromRequestParts<AppState> for Device {
    type Rejection = AppError;
    async fn from_request_parts(
        parts: &mut Parts,
        state: &AppState,
    ) -> Result<Self, Self::Rejection> {
        let (token, _) = request_token(&parts.headers).ok_or(AppError::Unauthorized)?;
        if !token.starts_with("ppd_") {
            return Err(AppError::forbidden(
                "controller routes need a controller device token",
            ));
        }
        device_of_token(&state.pool, &state.config.session_secret, &token)
            .await?
            .ok_or(AppError::Unauthorized)
    }
}

#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewDevice {
    /// 1 to 80 printable characters, not only spaces.
    #[schema(
        min_length = 1,
        max_length = 80,
        pattern = r"^[^\x00-\x1f\x7f-\x9f]*[^\s\x00-\x1f\x7f-\x9f][^\x00-\x1f\x7f-\x9f]*$"
    )]
    pub name: String,
    /// The zones whose feed the device reads and for which it reports detections (known zone codes, at least one).
    #[schema(min_items = 1, max_items = 1000)]
    pub zones: Vec<String>,
}

#[utoipa::path(post, path = "/api/v1/admin/devices", tag = "admin", request_body = NewDevice,
    responses((status = 201, body = DeviceCreated), (status = 422, body = crate::api::error::Problem)), security(("bearer" = [])))]
pub async fn post_device(
    State(state): State<AppState>,
    Admin(admin): Admin,
    ApiJson(req): ApiJson<NewDevice>,
) -> AppResult<(StatusCode, axum::Json<DeviceCreated>)> {
    Ok((
        StatusCode::CREATED,
        axum::Json(
            create_device(
                &state.pool,
                state.clock.now(),
                &state.config.session_secret,
                &admin,
                &req.name,
                &req.zones,
            )
            .await?,
        ),
    ))
}

#[utoipa::path(get, path = "/api/v1/admin/devices", tag = "admin",
    responses((status = 200, body = [DeviceView])), security(("bearer" = [])))]
pub async fn get_devices(
    State(state): State<AppState>,
    Admin(_): Admin,
) -> AppResult<axum::Json<Vec<DeviceView>>> {
    Ok(axum::Json(list_devices(&state.pool).await?))
}

#[utoipa::path(delete, path = "/api/v1/admin/devices/{id}", tag = "admin", params(("id" = String, Path)),
    responses((status = 204), (status = 404, body = crate::api::error::Problem)), security(("bearer" = [])))]
pub async fn delete_device(
    State(state): State<AppState>,
    Admin(admin): Admin,
    ApiPath(id): ApiPath<String>,
) -> AppResult<StatusCode> {
    let id = Uuid::parse_str(id.trim()).map_err(|_| AppError::not_found("device"))?;
    revoke_device(&state.pool, state.clock.now(), &admin, id).await?;
    Ok(StatusCode::NO_CONTENT)
}

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct EntitlementQuery {
    #[param(pattern = r"^[A-Za-z0-9][A-Za-z0-9-]{0,15}$")]
    pub zone: String,
    /// An RFC 3339 instant; the feed is for the hour containing it.
    #[param(
        pattern = r"^20[2-9][0-9]-(0[1-9]|1[0-2])-(0[1-9]|1[0-9]|2[0-8])T([01][0-9]|2[0-3]):[0-5][0-9]:[0-5][0-9](\.[0-9]{1,9})?(Z|[+-](0[0-9]|1[0-4]):[0-5][0-9])$"
    )]
    pub at: String,
}

fn query_err(field: &str, detail: String) -> AppError {
    AppError::Invalid {
        status: StatusCode::BAD_REQUEST,
        kind: "invalid-query",
        field: Some(field.into()),
        detail,
    }
}

#[utoipa::path(get, path = "/api/v1/controller/entitlements", tag = "controller", params(EntitlementQuery),
    responses((status = 200, body = Entitlements), (status = 400, body = crate::api::error::Problem), (status = 401, body = crate::api::error::Problem), (status = 403, body = crate::api::error::Problem), (status = 404, body = crate::api::error::Problem)), security(("device" = [])))]
pub async fn get_entitlements(
    State(state): State<AppState>,
    device: Device,
    ApiQuery(q): ApiQuery<EntitlementQuery>,
) -> AppResult<axum::Json<Entitlements>> {
    let zone = ZoneCode::parse(&q.zone).map_err(|e| query_err("zone", e))?;
    let at = parse_instant(&q.at).map_err(|e| query_err("at", e))?;
    if !device.serves(zone.as_str()) {
        return Err(AppError::forbidden(format!(
            "zone {zone} is not one of this device's zones"
        )));
    }
    Ok(axum::Json(
        entitlements(&state.pool, &state.feed_cache, &zone, at).await?,
    ))
}

#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct DetectionBatch {
    pub detections: Vec<Detection>,
}

#[utoipa::path(post, path = "/api/v1/controller/detections", tag = "controller", request_body = DetectionBatch,
    responses((status = 202, body = DetectionReceipt), (status = 401, body = crate::api::error::Problem), (status = 403, body = crate::api::error::Problem), (status = 413, body = crate::api::error::Problem), (status = 422, body = crate::api::error::Problem)), security(("device" = [])))]
pub async fn post_detections(
    State(state): State<AppState>,
    device: Device,
    ApiJson(req): ApiJson<DetectionBatch>,
) -> AppResult<(StatusCode, axum::Json<DetectionReceipt>)> {
    let receipt = store_detections(
        &state.pool,
        state.clock.now(),
        state.config.detection_max_age_h,
        Some(&device),
        &req.detections,
    )
    .await?;
    crate::infra::telemetry::detections(
        &device.name,
        receipt.accepted,
        receipt.rejected.iter().map(|r| r.reason.as_str()),
    );
    Ok((StatusCode::ACCEPTED, axum::Json(receipt)))
}

/// The routes of devices and controllers (each declared once, for the router and the OpenAPI
/// document). The detections route accepts bodies up to [`DETECTIONS_BODY_BYTES`].
pub fn routes() -> utoipa_axum::router::OpenApiRouter<AppState> {
    use utoipa_axum::routes;
    let detections = utoipa_axum::router::OpenApiRouter::new()
        .routes(routes!(post_detections))
        .layer(axum::extract::DefaultBodyLimit::max(DETECTIONS_BODY_BYTES));
    utoipa_axum::router::OpenApiRouter::new()
        .routes(routes!(post_device, get_devices))
        .routes(routes!(delete_device))
        .routes(routes!(get_entitlements))
        .merge(detections)
}
