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
    paths(crate::api::clock::post_clock),
    modifiers(&Security)
)]
pub struct ApiDoc;

/// The frame of the document, before the routes add their paths.
pub fn base() -> utoipa::openapi::OpenApi {
    ApiDoc::openapi()
}

/// The refusals every operation can answer, added to the document where its declaration leaves
/// them out, so that clients (and schemathesis) see every status the service sends: problem bodies
/// are `application/problem+json`; an operation with a security requirement can answer 401 (no or
/// a bad token) and 403 (the wrong role, a device on a user route, a missing CSRF token); one with
/// a body 400 (malformed), 413 (too large), 415 (not JSON) and 422 (a field refused); sign-up and
/// sign-in 429 (the per-IP limit); every operation 503 (the database or the password hashing is
/// saturated, with `Retry-After`).
pub fn complete(doc: &mut serde_json::Value) {
    request_rules(doc);
    const PROBLEM: &str = "#/components/schemas/Problem";
    let refusal = |why: &str| {
        serde_json::json!({
            "description": why,
            "content": {"application/problem+json": {"schema": {"$ref": PROBLEM}}}
        })
    };
    let Some(paths) = doc.get_mut("paths").and_then(|p| p.as_object_mut()) else {
        return;
    };
    for (path, item) in paths.iter_mut() {
        let Some(item) = item.as_object_mut() else {
            continue;
        };
        for (method, op) in item.iter_mut() {
            if !matches!(method.as_str(), "get" | "put" | "post" | "delete" | "patch") {
                continue;
            }
            // The headers' own rules, as the server checks them.
            if let Some(params) = op.get_mut("parameters").and_then(|p| p.as_array_mut()) {
                for p in params.iter_mut() {
                    let rule = match p["name"].as_str() {
                        Some("Idempotency-Key") => Some("^[!-~]{1,255}$"),
                        Some("PP-Signature") => Some("^t=[0-9]{1,12},v1=[0-9a-f]{64}$"),
                        _ => None,
                    };
                    if let Some(rule) = rule {
                        p["required"] = serde_json::json!(true);
                        p["schema"] = serde_json::json!({"type": "string", "pattern": rule});
                    }
                }
            }
            // A path or query parameter the server cannot read (bad percent-encoding, a wrong
            // type, an unknown query parameter) is a 400 problem naming it.
            let has_params = op
                .get("parameters")
                .and_then(|p| p.as_array())
                .is_some_and(|p| p.iter().any(|p| p["in"] == "path" || p["in"] == "query"));
            let secured = op
                .get("security")
                .and_then(|s| s.as_array())
                .is_some_and(|s| !s.is_empty());
            let has_body = op.get("requestBody").is_some();
            let Some(responses) = op.get_mut("responses").and_then(|r| r.as_object_mut()) else {
                continue;
            };
            for resp in responses.values_mut() {
                if let Some(content) = resp.get_mut("content").and_then(|c| c.as_object_mut()) {
                    let is_problem = content
                        .get("application/json")
                        .and_then(|c| c["schema"]["$ref"].as_str())
                        == Some(PROBLEM);
                    if is_problem {
                        if let Some(c) = content.remove("application/json") {
                            content.insert("application/problem+json".into(), c);
                        }
                    }
                }
            }
            let mut add = |code: &str, why: &str| {
                responses
                    .entry(code.to_string())
                    .or_insert_with(|| refusal(why));
            };
            if secured {
                add(
                    "401",
                    "no session or device token, or an unknown, expired or revoked one",
                );
                add("403", "the token's role (or device) may not use this operation, or a cookie request lacks its CSRF token");
            }
            if has_params {
                add(
                    "400",
                    "a path or query parameter is malformed or unknown; `field` names it",
                );
            }
            if has_body {
                add(
                    "400",
                    "the body is not well-formed JSON, or a required header is missing",
                );
                add("413", "the body is larger than this operation accepts");
                add("415", "the body is not application/json");
                add("422", "a field is refused; `field` names it");
            }
            if path == "/api/v1/auth/login" || path == "/api/v1/auth/register" {
                add(
                    "429",
                    "too many attempts from this address; see Retry-After",
                );
            }
            add(
                "503",
                "the service is saturated or its database unavailable; see Retry-After",
            );
        }
    }
}

/// A zone code as `ZoneCode::parse` reads it (letters are upper-cased).
const ZONE: &str = "^[A-Za-z0-9][A-Za-z0-9-]{0,15}$";
/// The start of an hour, as `SlotStart::parse` reads it (days 1-28 keep every value a real date).
const HOUR: &str =
    "^20[2-9][0-9]-(0[1-9]|1[0-2])-(0[1-9]|1[0-9]|2[0-8])T([01][0-9]|2[0-3]):00:00Z$";
/// A month, as `statements::Month::parse` reads it.
const MONTH: &str = "^2[0-9]{3}-(0[1-9]|1[0-2])$";

/// The server's rules that the types' annotations cannot say, put into the document: path
/// parameters by name (`code` a zone code, `id` a UUID, `start` an hour, `month` a month), query
/// parameters are never null, the items of every `zones` list are zone codes, the hourly flows of
/// a policy, the size of a detection batch, a simulation's u64 seed, and a quote request's two forms (one zone, or a route
/// of distinct zones at level 1).
fn request_rules(doc: &mut serde_json::Value) {
    use serde_json::json;
    if let Some(paths) = doc.get_mut("paths").and_then(|p| p.as_object_mut()) {
        for op in paths
            .values_mut()
            .filter_map(|i| i.as_object_mut())
            .flat_map(|i| i.values_mut())
        {
            let Some(params) = op.get_mut("parameters").and_then(|p| p.as_array_mut()) else {
                continue;
            };
            for p in params.iter_mut() {
                match (p["in"].as_str(), p["name"].as_str()) {
                    (Some("path"), Some("code")) => {
                        p["schema"] = json!({"type": "string", "pattern": ZONE})
                    }
                    (Some("path"), Some("id")) => {
                        p["schema"] = json!({"type": "string", "format": "uuid"})
                    }
                    (Some("path"), Some("start")) => {
                        p["schema"] = json!({"type": "string", "pattern": HOUR})
                    }
                    (Some("path"), Some("month")) => {
                        p["schema"] = json!({"type": "string", "pattern": MONTH})
                    }
                    (Some("query"), _) => {
                        // `Option` fields are nullable in a body; a query parameter is absent instead.
                        if let Some(t) = p["schema"]["type"].as_array().cloned() {
                            let t: Vec<_> = t.into_iter().filter(|t| t != "null").collect();
                            p["schema"]["type"] =
                                if t.len() == 1 { t[0].clone() } else { json!(t) };
                        }
                    }
                    _ => {}
                }
            }
        }
    }
    let Some(schemas) = doc
        .pointer_mut("/components/schemas")
        .and_then(|s| s.as_object_mut())
    else {
        return;
    };
    for schema in schemas.values_mut() {
        if let Some(zones) = schema.pointer_mut("/properties/zones") {
            zones["items"] = json!({"type": "string", "pattern": ZONE});
        }
    }
    if let Some(h) = schemas
        .get_mut("PolicyUpsert")
        .and_then(|s| s.pointer_mut("/properties/hourly_flow_veh_h"))
    {
        h["items"] = json!({"type": ["number", "null"], "minimum": 0, "maximum": 2000});
    }
    if let Some(d) = schemas
        .get_mut("DetectionBatch")
        .and_then(|s| s.pointer_mut("/properties/detections"))
    {
        d["maxItems"] = json!(crate::domain::entitlements::MAX_DETECTIONS);
    }
    // A u64: utoipa says int64, whose range stops at 2^63 - 1.
    if let Some(seed) = schemas
        .get_mut("SimRequest")
        .and_then(|s| s.pointer_mut("/properties/seed"))
    {
        *seed = json!({"type": ["integer", "null"], "format": "uint64", "minimum": 0, "maximum": u64::MAX});
    }
    if let Some(q) = schemas.get_mut("QuoteRequest") {
        q["properties"]["zones"]["uniqueItems"] = json!(true);
        q["oneOf"] = json!([
            {"description": "one zone", "required": ["zone"],
             "properties": {"zone": {"type": "string"}, "zones": {"type": "null"}}},
            {"description": "a route: 2 to 12 distinct zones, at level 1", "required": ["zones"],
             "properties": {"zones": {"type": "array"}, "zone": {"type": "null"}, "level": {"enum": [1, null]}}}
        ]);
    }
}
