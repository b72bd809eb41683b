//! Typed configuration, read once from `PP_*` environment variables (and `DATABASE_URL`).

use std::net::SocketAddr;
use std::path::PathBuf;

#[derive(Clone)]
pub struct Config {
    /// `DATABASE_URL`: when unset, a private cluster is started under `data_dir`.
    pub database_url: Option<String>,
    /// `PP_BIND` (default 127.0.0.1:8080).
    pub bind: SocketAddr,
    /// `PP_DATA_DIR` (default `.data`).
    pub data_dir: PathBuf,
    /// `PP_SESSION_SECRET`: mixed into token hashes (default: random per data folder).
    pub session_secret: String,
    /// `PP_QUOTE_TTL_S` (default 120).
    pub quote_ttl_s: i64,
    /// `PP_SESSION_TTL_H` (default 72).
    pub session_ttl_h: i64,
    /// `PP_SIMULATED_CLOCK=1` enables `POST /api/v1/admin/clock`.
    pub simulated_clock: bool,
    /// `PP_DB_POOL` (default 8): maximum database connections. On 2 cores, 64 clients buying got a
    /// lower p99 with 6-8 connections than with 16 or 32 (PostgreSQL is CPU-bound there).
    pub db_pool_size: u32,
    /// `PP_LOGIN_RATE_PER_MIN` (default 10): login attempts per IP and minute.
    pub login_rate_per_min: u32,
    /// `PP_WORKER=0` disables the in-process background worker.
    pub worker: bool,
    /// `PP_SWEEP=standard|small`: the grid_sim sweep behind pricing (default standard).
    pub sweep: crate::sweeps::SweepParams,
    /// `PP_SIGNUP_RATE_PER_MIN` (default 10): sign-ups per IP and minute (API and page).
    pub signup_rate_per_min: u32,
    /// `PP_PAYMENTS=test|webhook`: how top-ups are paid. None when unset: the command decides
    /// (`test` for the demo city, `webhook` otherwise).
    pub payments: Option<PaymentMode>,
    /// `PP_PAYMENT_WEBHOOK_SECRET`: the HMAC key the payment provider signs its webhooks with.
    pub payment_webhook_secret: Option<String>,
    /// `PP_PUBLIC_URL`: the address users reach the service at (default `http://<PP_BIND>`);
    /// session cookies are `Secure` when it is https.
    pub public_url: String,
    /// `PP_DETECTION_MAX_AGE_H` (default 2): detections older than this are refused.
    pub detection_max_age_h: i64,
    /// `PP_CITY_TZ` (default `America/New_York`): the city's time zone. Pricing days, the demand
    /// profile's hours, `?date=` and every time shown are local; storage and the API are UTC.
    pub city_tz: crate::city_clock::CityTz,
    /// `PP_METRICS_TOKEN`: the bearer token of `GET /metrics` (unset: the route is absent).
    pub metrics_token: Option<String>,
    /// `PP_ZONE_HOUR_LEASE_S` (default 60): a simulated zone-hour claimed by a process that does
    /// not finish it in this time is retaken by another.
    pub zone_hour_lease_s: i32,
    /// `PP_GROUP_COMMIT_LANES` (default 2): one-step purchases run in at most this many concurrent
    /// batches (transactions); requests arriving while all lanes are busy join the next batch.
    pub group_commit_lanes: usize,
    /// `PP_GROUP_COMMIT_MAX` (default 64): the largest batch of one-step purchases.
    pub group_commit_max: usize,
}

/// How wallet top-ups are paid.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PaymentMode {
    /// The built-in test provider: a top-up is credited at once (demo and tests only).
    Test,
    /// A real provider: a top-up is pending until the provider's signed webhook says it succeeded.
    Webhook,
}

impl PaymentMode {
    pub fn as_str(self) -> &'static str {
        match self {
            PaymentMode::Test => "test",
            PaymentMode::Webhook => "webhook",
        }
    }
}

impl std::fmt::Debug for Config {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Config")
            .field(
                "database_url",
                &self.database_url.as_deref().map(redact_url),
            )
            .field("bind", &self.bind)
            .field("data_dir", &self.data_dir)
            .field("session_secret", &"<redacted>")
            .field("quote_ttl_s", &self.quote_ttl_s)
            .field("session_ttl_h", &self.session_ttl_h)
            .field("simulated_clock", &self.simulated_clock)
            .field("db_pool_size", &self.db_pool_size)
            .field("login_rate_per_min", &self.login_rate_per_min)
            .field("worker", &self.worker)
            .field("signup_rate_per_min", &self.signup_rate_per_min)
            .field("payments", &self.payments.map(PaymentMode::as_str))
            .field(
                "payment_webhook_secret",
                &self.payment_webhook_secret.as_ref().map(|_| "<redacted>"),
            )
            .field("public_url", &self.public_url)
            .field("detection_max_age_h", &self.detection_max_age_h)
            .field("zone_hour_lease_s", &self.zone_hour_lease_s)
            .field("group_commit_lanes", &self.group_commit_lanes)
            .field("group_commit_max", &self.group_commit_max)
            .field("city_tz", &self.city_tz.name())
            .field(
                "metrics_token",
                &self.metrics_token.as_ref().map(|_| "<redacted>"),
            )
            .field(
                "sweep",
                &format!(
                    "{} flows x {} gammas x {} taus x {} seeds",
                    self.sweep.flows.len(),
                    self.sweep.gammas.len(),
                    self.sweep.taus.len(),
                    self.sweep.seeds.len()
                ),
            )
            .finish()
    }
}

/// Hide the password of a database URL.
pub fn redact_url(url: &str) -> String {
    match (url.find("://"), url.rfind('@')) {
        (Some(s), Some(at)) if at > s => {
            let creds = &url[s + 3..at];
            match creds.find(':') {
                Some(c) => format!("{}{}:<redacted>{}", &url[..s + 3], &creds[..c], &url[at..]),
                None => url.to_string(),
            }
        }
        _ => url.to_string(),
    }
}

#[derive(Debug, thiserror::Error)]
#[error("{name}: {message}")]
pub struct ConfigError {
    pub name: &'static str,
    pub message: String,
}

fn var(name: &str) -> Option<String> {
    std::env::var(name).ok().filter(|v| !v.trim().is_empty())
}

fn parse<T: std::str::FromStr>(name: &'static str, default: T) -> Result<T, ConfigError>
where
    T::Err: std::fmt::Display,
{
    match var(name) {
        None => Ok(default),
        Some(v) => v.trim().parse().map_err(|e: T::Err| ConfigError {
            name,
            message: format!("cannot parse {v:?}: {e}"),
        }),
    }
}

fn flag(name: &'static str, default: bool) -> Result<bool, ConfigError> {
    match var(name).as_deref().map(str::trim) {
        None => Ok(default),
        Some("1" | "true" | "yes" | "on") => Ok(true),
        Some("0" | "false" | "no" | "off") => Ok(false),
        Some(v) => Err(ConfigError {
            name,
            message: format!("expected 1 or 0, got {v:?}"),
        }),
    }
}

/// `PP_CITY_TZ`: an IANA zone name (unset: America/New_York).
fn city_tz(raw: Option<&str>) -> Result<crate::city_clock::CityTz, ConfigError> {
    match raw {
        None => Ok(crate::city_clock::CityTz::default()),
        Some(v) => crate::city_clock::CityTz::parse(v).map_err(|message| ConfigError {
            name: "PP_CITY_TZ",
            message,
        }),
    }
}

impl Config {
    /// The payment mode in force (webhook unless test was chosen).
    pub fn payment_mode(&self) -> PaymentMode {
        self.payments.unwrap_or(PaymentMode::Webhook)
    }

    /// Whether session cookies carry `Secure` (the public URL is https).
    pub fn secure_cookies(&self) -> bool {
        self.public_url.starts_with("https://")
    }

    pub fn from_env() -> Result<Config, ConfigError> {
        let quote_ttl_s: i64 = parse("PP_QUOTE_TTL_S", 120)?;
        if !(1..=3600).contains(&quote_ttl_s) {
            return Err(ConfigError {
                name: "PP_QUOTE_TTL_S",
                message: "must be 1..3600 seconds".into(),
            });
        }
        let db_pool_size: u32 = parse("PP_DB_POOL", 8)?;
        if db_pool_size == 0 {
            return Err(ConfigError {
                name: "PP_DB_POOL",
                message: "must be at least 1".into(),
            });
        }
        let bind: SocketAddr = parse("PP_BIND", "127.0.0.1:8080".parse().unwrap())?;
        let public_url = var("PP_PUBLIC_URL")
            .map(|u| u.trim().trim_end_matches('/').to_string())
            .unwrap_or_else(|| format!("http://{bind}"));
        if !(public_url.starts_with("http://") || public_url.starts_with("https://")) {
            return Err(ConfigError {
                name: "PP_PUBLIC_URL",
                message: format!("expected an http:// or https:// URL, got {public_url:?}"),
            });
        }
        let detection_max_age_h: i64 = parse("PP_DETECTION_MAX_AGE_H", 2)?;
        if !(1..=24 * 30).contains(&detection_max_age_h) {
            return Err(ConfigError {
                name: "PP_DETECTION_MAX_AGE_H",
                message: "must be 1..720 hours".into(),
            });
        }
        let payments = match var("PP_PAYMENTS").as_deref().map(str::trim) {
            None => None,
            Some("test") => Some(PaymentMode::Test),
            Some("webhook") => Some(PaymentMode::Webhook),
            Some(v) => {
                return Err(ConfigError {
                    name: "PP_PAYMENTS",
                    message: format!("expected test or webhook, got {v:?}"),
                })
            }
        };
        let city_tz = city_tz(var("PP_CITY_TZ").as_deref())?;
        let metrics_token = var("PP_METRICS_TOKEN").map(|t| t.trim().to_string());
        if metrics_token.as_ref().is_some_and(|t| t.len() < 16) {
            return Err(ConfigError {
                name: "PP_METRICS_TOKEN",
                message: "must be at least 16 characters".into(),
            });
        }
        let zone_hour_lease_s: i32 = parse("PP_ZONE_HOUR_LEASE_S", 60)?;
        if !(1..=3600).contains(&zone_hour_lease_s) {
            return Err(ConfigError {
                name: "PP_ZONE_HOUR_LEASE_S",
                message: "must be 1..3600 seconds".into(),
            });
        }
        let group_commit_lanes: usize = parse("PP_GROUP_COMMIT_LANES", 2)?;
        if !(1..=64).contains(&group_commit_lanes) {
            return Err(ConfigError {
                name: "PP_GROUP_COMMIT_LANES",
                message: "must be 1..64".into(),
            });
        }
        let group_commit_max: usize = parse("PP_GROUP_COMMIT_MAX", 64)?;
        if !(1..=1000).contains(&group_commit_max) {
            return Err(ConfigError {
                name: "PP_GROUP_COMMIT_MAX",
                message: "must be 1..1000".into(),
            });
        }
        Ok(Config {
            zone_hour_lease_s,
            group_commit_lanes,
            group_commit_max,
            city_tz,
            metrics_token,
            database_url: var("DATABASE_URL"),
            bind,
            signup_rate_per_min: parse("PP_SIGNUP_RATE_PER_MIN", 10)?,
            payments,
            payment_webhook_secret: var("PP_PAYMENT_WEBHOOK_SECRET"),
            public_url,
            detection_max_age_h,
            data_dir: PathBuf::from(var("PP_DATA_DIR").unwrap_or_else(|| ".data".into())),
            session_secret: var("PP_SESSION_SECRET").unwrap_or_default(),
            quote_ttl_s,
            session_ttl_h: parse("PP_SESSION_TTL_H", 72)?,
            simulated_clock: flag("PP_SIMULATED_CLOCK", false)?,
            db_pool_size,
            login_rate_per_min: parse("PP_LOGIN_RATE_PER_MIN", 10)?,
            worker: flag("PP_WORKER", true)?,
            sweep: match var("PP_SWEEP").as_deref() {
                None | Some("standard") => crate::sweeps::SweepParams::standard(),
                Some("small") => crate::sweeps::SweepParams::small(),
                Some(v) => {
                    return Err(ConfigError {
                        name: "PP_SWEEP",
                        message: format!("expected standard or small, got {v:?}"),
                    })
                }
            },
        })
    }

    /// A configuration for tests: loopback port 0, simulated clock.
    pub fn for_tests(database_url: String) -> Config {
        Config {
            database_url: Some(database_url),
            bind: "127.0.0.1:0".parse().unwrap(),
            data_dir: std::env::temp_dir().join("pp-test-data"),
            session_secret: "test-secret".into(),
            quote_ttl_s: 120,
            session_ttl_h: 72,
            simulated_clock: true,
            db_pool_size: 10,
            login_rate_per_min: 1000,
            worker: false,
            sweep: crate::sweeps::SweepParams::small(),
            signup_rate_per_min: 1000,
            payments: Some(PaymentMode::Test),
            payment_webhook_secret: Some("test-webhook-secret".into()),
            public_url: "http://127.0.0.1".into(),
            detection_max_age_h: 2,
            city_tz: crate::city_clock::CityTz::default(),
            metrics_token: Some("test-metrics-token".into()),
            zone_hour_lease_s: 60,
            group_commit_lanes: 2,
            group_commit_max: 64,
        }
    }
}

/// The session secret kept in `<data_dir>/secret` (mode 0600): read it, or create it on first start.
/// Sessions and device tokens are hashed with it, so they survive restarts.
pub fn load_or_create_secret(data_dir: &std::path::Path) -> std::io::Result<String> {
    use std::io::Write;
    use std::os::unix::fs::{OpenOptionsExt, PermissionsExt};
    let path = data_dir.join("secret");
    match std::fs::read_to_string(&path) {
        Ok(s) if s.trim().len() >= 32 => {
            let mode = std::fs::metadata(&path)?.permissions().mode() & 0o777;
            if mode & 0o077 != 0 {
                std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600))?;
            }
            return Ok(s.trim().to_string());
        }
        Ok(_) => {
            return Err(std::io::Error::other(format!(
                "{} is shorter than 32 characters; remove it to have a new one generated",
                path.display()
            )))
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => return Err(e),
    }
    std::fs::create_dir_all(data_dir)?;
    let secret: String = {
        let bytes: [u8; 32] = rand::random();
        crate::domain::hex(&bytes)
    };
    // create_new: two processes starting at once never overwrite each other's secret.
    match std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o600)
        .open(&path)
    {
        Ok(mut f) => {
            f.write_all(secret.as_bytes())?;
            f.sync_all()?;
            Ok(secret)
        }
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => load_or_create_secret(data_dir),
        Err(e) => Err(e),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_secret_is_created_once_with_mode_0600_and_reused() {
        use std::os::unix::fs::PermissionsExt;
        let dir = std::env::temp_dir().join(format!("pp-secret-{}", uuid::Uuid::new_v4()));
        let a = load_or_create_secret(&dir).unwrap();
        let b = load_or_create_secret(&dir).unwrap();
        assert_eq!(a, b);
        assert!(a.len() >= 32);
        let mode = std::fs::metadata(dir.join("secret"))
            .unwrap()
            .permissions()
            .mode()
            & 0o777;
        assert_eq!(mode, 0o600);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_city_time_zone_defaults_to_new_york_and_a_bad_one_is_refused_by_name() {
        assert_eq!(city_tz(None).unwrap().name(), "America/New_York");
        assert_eq!(
            city_tz(Some(" Europe/Paris ")).unwrap().name(),
            "Europe/Paris"
        );
        let e = city_tz(Some("New York")).unwrap_err();
        assert_eq!(e.name, "PP_CITY_TZ");
        assert_eq!(
            e.to_string(),
            "PP_CITY_TZ: unknown time zone \"New York\": give an IANA zone name such as America/New_York or Europe/Paris"
        );
    }

    #[test]
    fn redacts_passwords() {
        assert_eq!(
            redact_url("postgres://u:secret@h:5432/db"),
            "postgres://u:<redacted>@h:5432/db"
        );
        assert_eq!(redact_url("postgres://u@h/db"), "postgres://u@h/db");
    }
}
