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
