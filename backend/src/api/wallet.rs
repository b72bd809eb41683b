//! The wallet's route (balance and entries, [`crate::domain::wallet`]).

use axum::extract::State;

use crate::api::auth::Driver;
use crate::api::error::AppResult;
use crate::domain::wallet::{self, WalletView};
use crate::state::AppState;

#[utoipa::path(get, path = "/api/v1/wallet", tag = "wallet", responses((status = 200, body = WalletView)), security(("bearer" = [])))]
pub async fn get_wallet(
    State(state): State<AppState>,
    Driver(user): Driver,
) -> AppResult<axum::Json<WalletView>> {
    Ok(axum::Json(wallet::wallet_view(&state.pool, user.id).await?))
}

/// The routes of this concept (each declared once, for the router and the OpenAPI document).
pub fn routes() -> utoipa_axum::router::OpenApiRouter<AppState> {
    use utoipa_axum::routes;
    utoipa_axum::router::OpenApiRouter::new().routes(routes!(get_wallet))
}
