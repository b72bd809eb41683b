//! The service clock: every "now" in the service comes from here.
//!
//! A real clock reads the system time. A simulated clock (`PP_SIMULATED_CLOCK=1`) starts at the
//! real time and only moves when told to (forward only), so tests, demos and simulated days can
//! run through hours in seconds.

use chrono::{DateTime, Utc};
use std::sync::{Arc, Mutex};

#[derive(Clone)]
pub struct Clock {
    inner: Arc<Inner>,
}

enum Inner {
    Real,
    Simulated(Mutex<DateTime<Utc>>),
}

#[derive(Debug, thiserror::Error)]
pub enum ClockError {
    #[error("the clock only moves forward (now {now}, asked {asked})")]
    Backwards {
        now: DateTime<Utc>,
        asked: DateTime<Utc>,
    },
    #[error("the clock is not simulated")]
    NotSimulated,
}

impl Clock {
    pub fn real() -> Clock {
        Clock {
            inner: Arc::new(Inner::Real),
        }
    }
    pub fn simulated(start: DateTime<Utc>) -> Clock {
        Clock {
            inner: Arc::new(Inner::Simulated(Mutex::new(start))),
        }
    }
    pub fn is_simulated(&self) -> bool {
        matches!(*self.inner, Inner::Simulated(_))
    }
    pub fn now(&self) -> DateTime<Utc> {
        match &*self.inner {
            Inner::Real => Utc::now(),
            Inner::Simulated(t) => *t.lock().unwrap(),
        }
    }
    /// Move a simulated clock to `to` (forward only). Setting it to the current time is allowed.
    pub fn set(&self, to: DateTime<Utc>) -> Result<DateTime<Utc>, ClockError> {
        match &*self.inner {
            Inner::Real => Err(ClockError::NotSimulated),
            Inner::Simulated(t) => {
                let mut g = t.lock().unwrap();
                if to < *g {
                    return Err(ClockError::Backwards { now: *g, asked: to });
                }
                *g = to;
                Ok(to)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn simulated_clock_moves_forward_only() {
        let t0 = Utc::now();
        let c = Clock::simulated(t0);
        assert_eq!(c.now(), t0);
        let t1 = t0 + chrono::Duration::hours(2);
        c.set(t1).unwrap();
        assert_eq!(c.now(), t1);
        assert!(matches!(c.set(t0), Err(ClockError::Backwards { .. })));
        assert_eq!(c.now(), t1);
        assert!(Clock::real().set(t1).is_err());
    }
}

/// `POST /api/v1/admin/clock {"now": RFC3339}`: move the simulated clock (routed only when simulated).
pub mod api {
    use axum::extract::State;
    use serde::{Deserialize, Serialize};

    use crate::audit;
    use crate::auth::Admin;
    use crate::error::{AppError, AppResult};
    use crate::extract::ApiJson;
    use crate::startup::AppState;

    #[derive(Debug, Deserialize, utoipa::ToSchema)]
    #[serde(deny_unknown_fields)]
    pub struct SetClock {
        pub now: String,
    }

    #[derive(Debug, Serialize, Deserialize, utoipa::ToSchema)]
    pub struct ClockView {
        pub now: chrono::DateTime<chrono::Utc>,
        pub simulated: bool,
    }

    #[utoipa::path(post, path = "/api/v1/admin/clock", tag = "admin", request_body = SetClock,
        responses((status = 200, body = ClockView), (status = 404, body = crate::error::Problem), (status = 409, body = crate::error::Problem)), security(("bearer" = [])))]
    pub async fn post_clock(
        State(state): State<AppState>,
        Admin(admin): Admin,
        ApiJson(req): ApiJson<SetClock>,
    ) -> AppResult<axum::Json<ClockView>> {
        let to = crate::domain::parse_instant(&req.now).map_err(|e| AppError::invalid("now", e))?;
        let before = state.clock.now();
        state.clock.set(to).map_err(|e| AppError::Conflict {
            status: axum::http::StatusCode::CONFLICT,
            kind: "clock-backwards",
            detail: e.to_string(),
            field: Some("now".into()),
        })?;
        let mut conn = state.pool.acquire().await?;
        audit::record(
            &mut conn,
            &admin,
            "clock.set",
            "clock",
            serde_json::json!({"from": before, "to": to}),
            to,
        )
        .await?;
        Ok(axum::Json(ClockView {
            now: to,
            simulated: true,
        }))
    }

    #[utoipa::path(get, path = "/api/v1/clock", tag = "admin", responses((status = 200, body = ClockView)))]
    pub async fn get_clock(State(state): State<AppState>) -> axum::Json<ClockView> {
        axum::Json(ClockView {
            now: state.clock.now(),
            simulated: state.clock.is_simulated(),
        })
    }
}
