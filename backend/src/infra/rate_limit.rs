//! Request limits per client IP (sign-up and login), on `governor`'s GCRA: each IP may make
//! `per_minute` attempts in a burst, and then one more every `60 / per_minute` seconds. (A fixed
//! window would let a client make twice the limit across a window's edge.)

use std::net::IpAddr;
use std::num::NonZeroU32;

use governor::clock::{Clock, DefaultClock};
use governor::state::keyed::DefaultKeyedStateStore;
use governor::{Quota, RateLimiter as Gcra};

/// The limit of attempts per client IP.
pub struct RateLimiter {
    limiter: Gcra<IpAddr, DefaultKeyedStateStore<IpAddr>, DefaultClock>,
}

/// Beyond this many tracked IPs, those whose budget is full again are forgotten.
const MAX_TRACKED: usize = 100_000;

impl RateLimiter {
    pub fn new(per_minute: u32) -> RateLimiter {
        let n = NonZeroU32::new(per_minute.max(1)).expect("at least 1");
        RateLimiter {
            limiter: Gcra::keyed(Quota::per_minute(n)),
        }
    }

    /// Ok, or the whole seconds to wait before the next attempt is allowed (at least 1).
    pub fn check(&self, ip: IpAddr) -> Result<(), u64> {
        if self.limiter.len() > MAX_TRACKED {
            self.limiter.retain_recent();
        }
        self.limiter.check_key(&ip).map_err(|not_until| {
            let wait = not_until.wait_time_from(DefaultClock::default().now());
            (wait.as_secs_f64().ceil() as u64).max(1)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rate_limiter_blocks_after_limit_per_ip() {
        let l = RateLimiter::new(3);
        let ip: IpAddr = "10.0.0.1".parse().unwrap();
        assert!(l.check(ip).is_ok());
        assert!(l.check(ip).is_ok());
        assert!(l.check(ip).is_ok());
        let wait = l.check(ip).unwrap_err();
        // One attempt comes back every 20 s.
        assert!((1..=20).contains(&wait), "{wait}");
        assert!(l.check("10.0.0.2".parse().unwrap()).is_ok());
    }
}
