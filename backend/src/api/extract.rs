//! Request extractors whose rejections are problem bodies naming the offending field.

use axum::body::Bytes;
use axum::extract::{FromRequest, FromRequestParts, Request};
use axum::http::{header, request::Parts, StatusCode};
use serde::de::DeserializeOwned;

use crate::api::error::AppError;

/// Largest accepted request body.
pub const MAX_BODY_BYTES: usize = 64 * 1024;

/// JSON body extractor: unknown fields, wrong types and missing fields are 400/422 problems naming the field.
pub struct ApiJson<T>(pub T);

/// Turn a serde_path_to_error failure into a problem naming the field.
fn json_error(err: serde_path_to_error::Error<serde_json::Error>) -> AppError {
    let path = err.path().to_string();
    let inner = err.inner();
    let msg = inner.to_string();
    // Strip serde_json's " at line 1 column 12" suffix for a cleaner detail.
    let msg_clean = match msg.find(" at line ") {
        Some(i) => msg[..i].to_string(),
        None => msg.clone(),
    };
    let named = |m: &str, prefix: &str| -> Option<String> {
        let rest = m.strip_prefix(prefix)?;
        let start = rest.find('`')? + 1;
        let end = rest[start..].find('`')? + start;
        Some(rest[start..end].to_string())
    };
    use serde_json::error::Category;
    match inner.classify() {
        Category::Syntax | Category::Eof => {
            AppError::bad_request(Some("body".into()), format!("malformed JSON: {msg}"))
        }
        Category::Io => AppError::bad_request(Some("body".into()), msg),
        Category::Data => {
            let base = if path == "." || path.is_empty() {
                String::new()
            } else {
                path.clone()
            };
            let join = |f: String| {
                if base.is_empty() {
                    f
                } else {
                    format!("{base}.{f}")
                }
            };
            let field = if let Some(f) = named(&msg_clean, "unknown field ") {
                // The path already ends at the unknown key.
                if base == f || base.ends_with(&format!(".{f}")) {
                    base.clone()
                } else {
                    join(f)
                }
            } else if let Some(f) = named(&msg_clean, "missing field ") {
                join(f)
            } else if base.is_empty() {
                "body".to_string()
            } else {
                base
            };
            AppError::Invalid {
                status: StatusCode::UNPROCESSABLE_ENTITY,
                kind: "invalid-field",
                field: Some(field),
                detail: msg_clean,
            }
        }
    }
}

/// Parse a JSON document into `T`, naming the field on failure.
///
/// JSON has one kind of number: `2.0` is the integer 2 (JSON Schema's `integer` admits it), so a
/// document refused only because an integer field holds a whole number written with a fraction
/// is read again with such numbers as integers. `2.5` stays refused.
pub fn parse_json<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, AppError> {
    let de = &mut serde_json::Deserializer::from_slice(bytes);
    match serde_path_to_error::deserialize(de) {
        Ok(value) => Ok(value),
        Err(e)
            if e.inner()
                .to_string()
                .starts_with("invalid type: floating point") =>
        {
            let Ok(mut doc) = serde_json::from_slice::<serde_json::Value>(bytes) else {
                return Err(json_error(e));
            };
            if !whole_floats_as_integers(&mut doc) {
                return Err(json_error(e));
            }
            serde_path_to_error::deserialize(doc).map_err(json_error)
        }
        Err(e) => Err(json_error(e)),
    }
}

/// Rewrite every whole number written as a float (`46.0`, within 2^53) as an integer; whether any was.
fn whole_floats_as_integers(v: &mut serde_json::Value) -> bool {
    use serde_json::Value;
    match v {
        Value::Number(n) => match n.as_f64() {
            Some(f) if n.is_f64() && f.fract() == 0.0 && f.abs() <= 9_007_199_254_740_992.0 => {
                *v = Value::from(f as i64);
                true
            }
            _ => false,
        },
        Value::Array(items) => items
            .iter_mut()
            .fold(false, |any, i| whole_floats_as_integers(i) | any),
        Value::Object(fields) => fields
            .values_mut()
            .fold(false, |any, f| whole_floats_as_integers(f) | any),
        _ => false,
    }
}

impl<S: Send + Sync, T: DeserializeOwned> FromRequest<S> for ApiJson<T> {
    type Rejection = AppError;

    async fn from_request(req: Request, state: &S) -> Result<Self, Self::Rejection> {
        let ct = req
            .headers()
            .get(header::CONTENT_TYPE)
            .and_then(|v| v.to_str().ok())
            .unwrap_or("")
            .to_string();
        let mime = ct
            .split(';')
            .next()
            .unwrap_or("")
            .trim()
            .to_ascii_lowercase();
        if !(mime == "application/json" || mime.ends_with("+json")) {
            return Err(AppError::Invalid {
                status: StatusCode::UNSUPPORTED_MEDIA_TYPE,
                kind: "unsupported-media-type",
                field: Some("content-type".into()),
                detail: "expected a JSON body with Content-Type: application/json".into(),
            });
        }
        let bytes = Bytes::from_request(req, state).await.map_err(|e| {
            let status = e.status();
            if status == StatusCode::PAYLOAD_TOO_LARGE {
                AppError::Invalid {
                    status,
                    kind: "payload-too-large",
                    field: Some("body".into()),
                    detail: "the body is larger than this route accepts".into(),
                }
            } else {
                AppError::bad_request(Some("body".into()), e.body_text())
            }
        })?;
        Ok(ApiJson(parse_json(&bytes)?))
    }
}

/// Query-string extractor naming the offending parameter.
pub struct ApiQuery<T>(pub T);

impl<S: Send + Sync, T: DeserializeOwned> FromRequestParts<S> for ApiQuery<T> {
    type Rejection = AppError;

    async fn from_request_parts(parts: &mut Parts, _state: &S) -> Result<Self, Self::Rejection> {
        let q = parts.uri.query().unwrap_or("");
        let de = serde_urlencoded::Deserializer::new(form_urlencoded::parse(q.as_bytes()));
        match serde_path_to_error::deserialize(de) {
            Ok(v) => Ok(ApiQuery(v)),
            Err(err) => {
                let msg = err.inner().to_string();
                let path = err.path().to_string();
                let field = if let Some(rest) = msg.strip_prefix("missing field `") {
                    rest.split('`').next().unwrap_or("query").to_string()
                } else if let Some(rest) = msg.strip_prefix("unknown field `") {
                    rest.split('`').next().unwrap_or("query").to_string()
                } else if path == "." || path.is_empty() {
                    "query".to_string()
                } else {
                    path
                };
                Err(AppError::Invalid {
                    status: StatusCode::BAD_REQUEST,
                    kind: "invalid-query",
                    field: Some(field),
                    detail: msg,
                })
            }
        }
    }
}

/// Path parameter extractor that turns rejections into problems.
pub struct ApiPath<T>(pub T);

impl<S: Send + Sync, T: DeserializeOwned + Send> FromRequestParts<S> for ApiPath<T> {
    type Rejection = AppError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, Self::Rejection> {
        match axum::extract::Path::<T>::from_request_parts(parts, state).await {
            Ok(axum::extract::Path(v)) => Ok(ApiPath(v)),
            Err(e) => Err(AppError::bad_request(Some("path".into()), e.body_text())),
        }
    }
}
