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
    pub sweep: SweepChoice,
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
    pub city_tz: crate::infra::city_clock::CityTz,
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
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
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
            .field("sweep", &self.sweep)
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
    pub name: String,
    pub message: String,
}

/// The environment as clap reads it (`env` on every argument, no flags: the `backend` command's
/// own flags are in [`crate::cli`]). Secrets never show in clap's messages
/// (`hide_env_values`); an empty or blank variable counts as unset.
#[derive(clap::Parser, Debug)]
#[command(
    name = "backend",
    no_binary_name = true,
    disable_help_flag = true,
    disable_version_flag = true
)]
struct Env {
    #[arg(
        long,
        env = "DATABASE_URL",
        value_name = "DATABASE_URL",
        hide_env_values = true
    )]
    database_url: Option<String>,
    #[arg(
        long,
        env = "PP_BIND",
        value_name = "PP_BIND",
        default_value = "127.0.0.1:8080"
    )]
    bind: SocketAddr,
    #[arg(
        long,
        env = "PP_DATA_DIR",
        value_name = "PP_DATA_DIR",
        default_value = ".data"
    )]
    data_dir: PathBuf,
    #[arg(
        long,
        env = "PP_SESSION_SECRET",
        value_name = "PP_SESSION_SECRET",
        hide_env_values = true
    )]
    session_secret: Option<String>,
    #[arg(long, env = "PP_QUOTE_TTL_S", value_name = "PP_QUOTE_TTL_S", default_value_t = 120,
          value_parser = clap::value_parser!(i64).range(1..=3600))]
    quote_ttl_s: i64,
    #[arg(long, env = "PP_SESSION_TTL_H", value_name = "PP_SESSION_TTL_H", default_value_t = 72,
          value_parser = clap::value_parser!(i64).range(1..=24 * 365))]
    session_ttl_h: i64,
    #[arg(long, env = "PP_SIMULATED_CLOCK", value_name = "PP_SIMULATED_CLOCK", default_value = "0", value_parser = flag, action = clap::ArgAction::Set)]
    simulated_clock: bool,
    #[arg(long, env = "PP_DB_POOL", value_name = "PP_DB_POOL", default_value_t = 8,
          value_parser = clap::value_parser!(u32).range(1..=1000))]
    db_pool: u32,
    #[arg(long, env = "PP_LOGIN_RATE_PER_MIN", value_name = "PP_LOGIN_RATE_PER_MIN", default_value_t = 10,
          value_parser = clap::value_parser!(u32).range(1..))]
    login_rate_per_min: u32,
    #[arg(long, env = "PP_WORKER", value_name = "PP_WORKER", default_value = "1", value_parser = flag, action = clap::ArgAction::Set)]
    worker: bool,
    #[arg(
        long,
        env = "PP_SWEEP",
        value_name = "PP_SWEEP",
        default_value = "standard",
        value_enum
    )]
    sweep: SweepChoice,
    #[arg(long, env = "PP_SIGNUP_RATE_PER_MIN", value_name = "PP_SIGNUP_RATE_PER_MIN", default_value_t = 10,
          value_parser = clap::value_parser!(u32).range(1..))]
    signup_rate_per_min: u32,
    #[arg(long, env = "PP_PAYMENTS", value_name = "PP_PAYMENTS", value_enum)]
    payments: Option<PaymentMode>,
    #[arg(
        long,
        env = "PP_PAYMENT_WEBHOOK_SECRET",
        value_name = "PP_PAYMENT_WEBHOOK_SECRET",
        hide_env_values = true
    )]
    payment_webhook_secret: Option<String>,
    #[arg(long, env = "PP_PUBLIC_URL", value_name = "PP_PUBLIC_URL", value_parser = public_url)]
    public_url: Option<String>,
    #[arg(long, env = "PP_DETECTION_MAX_AGE_H", value_name = "PP_DETECTION_MAX_AGE_H", default_value_t = 2,
          value_parser = clap::value_parser!(i64).range(1..=24 * 30))]
    detection_max_age_h: i64,
    #[arg(long, env = "PP_CITY_TZ", value_name = "PP_CITY_TZ", value_parser = crate::infra::city_clock::CityTz::parse)]
    city_tz: Option<crate::infra::city_clock::CityTz>,
    #[arg(long, env = "PP_METRICS_TOKEN", value_name = "PP_METRICS_TOKEN", hide_env_values = true, value_parser = metrics_token)]
    metrics_token: Option<String>,
    #[arg(long, env = "PP_ZONE_HOUR_LEASE_S", value_name = "PP_ZONE_HOUR_LEASE_S", default_value_t = 60,
          value_parser = clap::value_parser!(i32).range(1..=3600))]
    zone_hour_lease_s: i32,
    #[arg(long, env = "PP_GROUP_COMMIT_LANES", value_name = "PP_GROUP_COMMIT_LANES", default_value_t = 2,
          value_parser = clap::value_parser!(u16).range(1..=64))]
    group_commit_lanes: u16,
    #[arg(long, env = "PP_GROUP_COMMIT_MAX", value_name = "PP_GROUP_COMMIT_MAX", default_value_t = 64,
          value_parser = clap::value_parser!(u16).range(1..=1000))]
    group_commit_max: u16,
}

/// `PP_SWEEP`: the grid_sim sweep behind pricing (`crate::domain::sweeps::SweepParams::chosen` gives its
/// parameters).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum SweepChoice {
    Standard,
    Small,
}

fn flag(v: &str) -> Result<bool, String> {
    match v.trim() {
        "1" | "true" | "yes" | "on" => Ok(true),
        "0" | "false" | "no" | "off" => Ok(false),
        v => Err(format!("expected 1 or 0, got {v:?}")),
    }
}

fn public_url(v: &str) -> Result<String, String> {
    let u = v.trim().trim_end_matches('/');
    if u.starts_with("http://") || u.starts_with("https://") {
        Ok(u.to_string())
    } else {
        Err(format!("expected an http:// or https:// URL, got {u:?}"))
    }
}

fn metrics_token(v: &str) -> Result<String, String> {
    match v.trim() {
        t if t.len() >= 16 => Ok(t.to_string()),
        _ => Err("must be at least 16 characters".into()),
    }
}

/// A clap error as `NAME: what is wrong` (the variable's name, never its value when secret).
fn config_error(e: clap::Error) -> ConfigError {
    use clap::error::{ContextKind, ContextValue};
    let arg = match e.get(ContextKind::InvalidArg) {
        Some(ContextValue::String(a)) => a.clone(),
        _ => String::new(),
    };
    // clap names the argument `--flag <VALUE_NAME>`, and every value name is its variable's.
    let name = arg
        .split_once('<')
        .and_then(|(_, rest)| rest.strip_suffix('>'))
        .unwrap_or("environment")
        .to_string();
    let message = match std::error::Error::source(&e) {
        Some(cause) => cause.to_string(),
        None => e
            .to_string()
            .lines()
            .next()
            .unwrap_or_default()
            .trim_start_matches("error: ")
            .to_string(),
    };
    ConfigError { name, message }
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

    /// Read the configuration from the environment (`DATABASE_URL` and `PP_*`).
    pub fn from_env() -> Result<Config, ConfigError> {
        // A blank variable counts as unset: clap reads each variable when the command is built,
        // so an argument whose variable is blank forgets it (and takes its default).
        let cmd = <Env as clap::CommandFactory>::command().mut_args(|a| {
            let blank = a
                .get_env()
                .and_then(std::env::var_os)
                .is_some_and(|v| v.to_string_lossy().trim().is_empty());
            if blank {
                a.env(None::<&'static str>)
            } else {
                a
            }
        });
        let parsed = cmd
            .try_get_matches_from(Vec::<String>::new())
            .and_then(|m| <Env as clap::FromArgMatches>::from_arg_matches(&m));
        let env = parsed.map_err(config_error)?;
        Ok(Config {
            database_url: env.database_url,
            bind: env.bind,
            data_dir: env.data_dir,
            session_secret: env.session_secret.unwrap_or_default(),
            quote_ttl_s: env.quote_ttl_s,
            session_ttl_h: env.session_ttl_h,
            simulated_clock: env.simulated_clock,
            db_pool_size: env.db_pool,
            login_rate_per_min: env.login_rate_per_min,
            worker: env.worker,
            sweep: env.sweep,
            signup_rate_per_min: env.signup_rate_per_min,
            payments: env.payments,
            payment_webhook_secret: env.payment_webhook_secret,
            public_url: env
                .public_url
                .unwrap_or_else(|| format!("http://{}", env.bind)),
            detection_max_age_h: env.detection_max_age_h,
            city_tz: env.city_tz.unwrap_or_default(),
            metrics_token: env.metrics_token,
            zone_hour_lease_s: env.zone_hour_lease_s,
            group_commit_lanes: usize::from(env.group_commit_lanes),
            group_commit_max: usize::from(env.group_commit_max),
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
            sweep: SweepChoice::Small,
            signup_rate_per_min: 1000,
            payments: Some(PaymentMode::Test),
            payment_webhook_secret: Some("test-webhook-secret".into()),
            public_url: "http://127.0.0.1".into(),
            detection_max_age_h: 2,
            city_tz: crate::infra::city_clock::CityTz::default(),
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
        crate::infra::hex(&bytes)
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

    /// Parse as from the environment, with the arguments given as flags instead (the
    /// environment of a test process is shared by its threads).
    fn parse(args: &[&str]) -> Result<Env, ConfigError> {
        <Env as clap::Parser>::try_parse_from(args).map_err(config_error)
    }

    #[test]
    fn a_bad_value_is_refused_by_its_variables_name() {
        let e = parse(&["--city-tz", "New York"]).unwrap_err();
        assert_eq!(
            e.to_string(),
            "PP_CITY_TZ: unknown time zone \"New York\": give an IANA zone name such as America/New_York or Europe/Paris"
        );
        assert_eq!(
            parse(&["--city-tz", " Europe/Paris "])
                .unwrap()
                .city_tz
                .unwrap()
                .name(),
            "Europe/Paris"
        );
        let e = parse(&["--quote-ttl-s", "3601"]).unwrap_err();
        assert_eq!(e.name, "PP_QUOTE_TTL_S", "{e}");
        assert!(e.message.contains("1..=3600"), "{e}");
        let e = parse(&["--metrics-token", "short"]).unwrap_err();
        assert_eq!(
            e.to_string(),
            "PP_METRICS_TOKEN: must be at least 16 characters"
        );
        let e = parse(&["--payments", "cash"]).unwrap_err();
        assert_eq!(e.name, "PP_PAYMENTS", "{e}");
        let e = parse(&["--worker", "maybe"]).unwrap_err();
        assert_eq!(e.to_string(), "PP_WORKER: expected 1 or 0, got \"maybe\"");
    }

    #[test]
    fn secrets_never_show_in_a_refusal() {
        let e = parse(&["--metrics-token", "s3cr"]).unwrap_err();
        assert!(!e.to_string().contains("s3cr"), "{e}");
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
