//! Building the application: state, router, middleware, and serving (port 0 in tests).

use std::future::Future;
use std::net::SocketAddr;

use axum::extract::{DefaultBodyLimit, Request};
use axum::http::StatusCode;
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::Router;
use tokio::net::TcpListener;
use tower_http::request_id::{
    MakeRequestUuid, PropagateRequestIdLayer, RequestId, SetRequestIdLayer,
};
use tower_http::trace::TraceLayer;

static X_REQUEST_ID: axum::http::HeaderName = axum::http::HeaderName::from_static("x-request-id");

use crate::api::error::{AppError, REQUEST_ID};
use crate::api::extract::MAX_BODY_BYTES;
use crate::infra::config::Config;
use crate::state::AppState;

/// A client's `x-request-id` is kept only when sane (1-64 letters, digits or dashes); otherwise
/// it is dropped here and [`SetRequestIdLayer`] gives the request a new UUID.
async fn drop_insane_request_id(mut req: Request, next: Next) -> Response {
    let sane = req
        .headers()
        .get(&X_REQUEST_ID)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|s| {
            !s.is_empty()
                && s.len() <= 64
                && s.chars().all(|c| c.is_ascii_alphanumeric() || c == '-')
        });
    if !sane {
        req.headers_mut().remove(&X_REQUEST_ID);
    }
    next.run(req).await
}

/// Run the request inside its id's scope (task-local, read by error bodies) and span.
async fn scope_request_id(req: Request, next: Next) -> Response {
    let id = req
        .extensions()
        .get::<RequestId>()
        .and_then(|r| r.header_value().to_str().ok())
        .unwrap_or_default()
        .to_string();
    let span = tracing::info_span!("request", request_id = %id, method = %req.method(), path = %req.uri().path());
    REQUEST_ID
        .scope(id, async move {
            tracing::Instrument::instrument(next.run(req), span).await
        })
        .await
}

async fn not_found() -> AppError {
    AppError::not_found("route")
}

async fn healthz(axum::extract::State(state): axum::extract::State<AppState>) -> Response {
    match sqlx::query_scalar::<_, i32>("SELECT 1")
        .fetch_one(&state.pool)
        .await
    {
        Ok(_) => (
            StatusCode::OK,
            axum::Json(serde_json::json!({"status": "ok", "database": "up"})),
        )
            .into_response(),
        Err(e) => AppError::from(e).into_response(),
    }
}

/// The JSON API: every concept's routes, merged; the OpenAPI document is collected from the same
/// declarations (`utoipa_axum`), so a route cannot be served undocumented or documented unserved.
/// The simulated clock's `POST /api/v1/admin/clock` is documented and routed always (on a real
/// clock it answers an admin 404, and others 401/403 as every admin route does).
pub fn api_router() -> Router<AppState> {
    let (router, api) = api_routes().split_for_parts();
    let mut api = serde_json::to_value(&api).expect("the OpenAPI document serializes");
    crate::api::openapi::complete(&mut api);
    let api = std::sync::Arc::new(api);
    router
        .route(
            "/api/openapi.json",
            get(move || {
                let api = api.clone();
                async move { axum::Json(api.as_ref().clone()) }
            }),
        )
        .route("/healthz", get(healthz))
        .route("/metrics", get(crate::api::monitoring::get_metrics))
        .route("/api/v1/admin/clock", post(crate::api::clock::post_clock))
}

/// The whole OpenAPI document, as served at `GET /api/openapi.json`.
pub fn openapi_document() -> serde_json::Value {
    let mut api = serde_json::to_value(api_routes().split_for_parts().1)
        .expect("the OpenAPI document serializes");
    crate::api::openapi::complete(&mut api);
    api
}

/// The documented routes of the API (see [`crate::api::routes`]).
pub fn api_routes() -> utoipa_axum::router::OpenApiRouter<AppState> {
    crate::api::routes()
}

/// A panicking handler answers a 500 problem body with the request id (and is logged), instead
/// of dropping the connection.
fn panic_response(err: Box<dyn std::any::Any + Send + 'static>) -> Response {
    let what = err
        .downcast_ref::<String>()
        .map(String::as_str)
        .or_else(|| err.downcast_ref::<&str>().copied())
        .unwrap_or("(no message)");
    AppError::Internal(anyhow::anyhow!("handler panicked: {what}")).into_response()
}

/// The middleware every route gets: body limit, panic catching, tracing and request ids
/// (outermost, tower-http's set and propagate layers, so that error bodies, including a panic's,
/// carry the id and every response names it).
pub fn with_middleware(r: Router<AppState>) -> Router<AppState> {
    r.layer(DefaultBodyLimit::max(MAX_BODY_BYTES))
        .layer(tower_http::catch_panic::CatchPanicLayer::custom(
            panic_response,
        ))
        .layer(TraceLayer::new_for_http())
        .layer(middleware::from_fn(crate::infra::telemetry::track))
        .layer(middleware::from_fn(scope_request_id))
        .layer(PropagateRequestIdLayer::new(X_REQUEST_ID.clone()))
        .layer(SetRequestIdLayer::new(
            X_REQUEST_ID.clone(),
            MakeRequestUuid,
        ))
        .layer(middleware::from_fn(drop_insane_request_id))
}

/// The whole application with its middleware.
pub fn router(state: AppState) -> Router {
    with_middleware(api_router().merge(crate::web::router()).fallback(not_found)).with_state(state)
}

pub struct Application {
    listener: TcpListener,
    state: AppState,
}

impl Application {
    /// Migrate the database and bind the listener (port 0 picks a free port).
    pub async fn build(config: Config) -> anyhow::Result<Application> {
        let url = config
            .database_url
            .clone()
            .ok_or_else(|| anyhow::anyhow!("no database URL"))?;
        let pool = crate::infra::db::pool(&url, config.db_pool_size)?;
        crate::infra::db::migrate(&pool).await?;
        let listener = TcpListener::bind(config.bind).await?;
        let state = AppState::new(pool, config);
        Ok(Application { listener, state })
    }

    pub fn port(&self) -> u16 {
        self.listener.local_addr().map(|a| a.port()).unwrap_or(0)
    }
    pub fn state(&self) -> &AppState {
        &self.state
    }

    /// Serve until `shutdown` resolves, then finish in-flight requests.
    pub async fn run_until(
        self,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> std::io::Result<()> {
        let app = router(self.state.clone());
        axum::serve(
            self.listener,
            app.into_make_service_with_connect_info::<SocketAddr>(),
        )
        .with_graceful_shutdown(shutdown)
        .await
    }
}
