//! Server-rendered pages (driver purchase pages, admin dashboard, finance reports).
//! Templates and static files live in the top-level `web/` folder.

use axum::Router;

use crate::startup::AppState;

/// Routes of the pages and static files.
pub fn router() -> Router<AppState> {
    Router::new()
}
