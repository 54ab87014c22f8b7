//! REST routes of the downstream stages: `/verify`, `/prompt`, `/drive`.

use axum::Router;

use super::AppState;

/// Routes merged into the main router.
pub fn routes() -> Router<AppState> {
    Router::new()
}
