//! The app under test (real router, fresh database, port 0), its seed data, and a browser on it.

use std::path::{Path, PathBuf};

use backend::domain::Role;
use backend::infra::config::Config;
use backend::startup::Application;
use backend::state::AppState;
use chrono::{DateTime, Duration, Timelike, Utc};

use crate::webdriver::{Browser, ChromeDriver};

pub enum Seed {
    /// Six zones (2 x 3 grid) with a day of published slots around the next full hour, and forecasts for C2.
    DriverDay,
}

pub struct BrowserApp {
    // Field order is drop order: the browser session ends before chromedriver stops.
    pub browser: Browser,
    _driver: ChromeDriver,
    pub state: AppState,
    pub base: String,
    /// The hour the driver buys (two full hours after the service clock).
    pub sale_hour: DateTime<Utc>,
    shots: PathBuf,
}

/// `m:ss` -> seconds.
pub fn clock_secs(s: &str) -> i64 {
    let (m, sec) = s.trim().split_once(':').unwrap_or(("0", s));
    m.parse::<i64>().unwrap_or(0) * 60 + sec.parse::<i64>().unwrap_or(0)
}

/// `"12 left"` -> 12.
pub fn left(s: &str) -> i64 {
    s.split_whitespace()
        .next()
        .and_then(|n| n.parse().ok())
        .unwrap_or(-1)
}

/// `<target>/screenshots`: `CARGO_TARGET_DIR`, else the target folder this test binary lives in.
pub fn screenshot_dir() -> PathBuf {
    if let Some(t) = std::env::var_os("CARGO_TARGET_DIR").filter(|t| !t.is_empty()) {
        let t = PathBuf::from(t);
        let t = if t.is_absolute() {
            t
        } else {
            Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(t)
        };
        return t.join("screenshots");
    }
    // target/debug/deps/browser-<hash>
    if let Ok(exe) = std::env::current_exe() {
        if let Some(target) = exe.parent().and_then(Path::parent).and_then(Path::parent) {
            return target.join("screenshots");
        }
    }
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../target/screenshots")
}

/// The real app on a fresh database, seeded: (state, base URL, sale hour).
pub async fn spawn_seeded(seed: Seed) -> (AppState, String, DateTime<Utc>) {
    let url = backend::testing::fresh_database().await;
    let app = Application::build(Config::for_tests(url))
        .await
        .expect("build app");
    let state = app.state().clone();
    backend::domain::ledger::ensure_system_accounts(
        &mut state.pool.acquire().await.unwrap(),
        state.clock.now(),
    )
    .await
    .unwrap();
    let base = format!("http://127.0.0.1:{}", app.port());
    tokio::spawn(app.run_until(std::future::pending()));
    let now = state.clock.now();
    let sale_hour = now
        .with_minute(0)
        .unwrap()
        .with_second(0)
        .unwrap()
        .with_nanosecond(0)
        .unwrap()
        + Duration::hours(2);
    match seed {
        Seed::DriverDay => seed_driver_day(&state, sale_hour).await,
    }
    (state, base, sale_hour)
}

impl BrowserApp {
    pub async fn start((chromium, chromedriver): &(PathBuf, PathBuf), seed: Seed) -> BrowserApp {
        let (state, base, sale_hour) = spawn_seeded(seed).await;
        let driver = ChromeDriver::start(chromedriver).unwrap_or_else(|e| panic!("{e}"));
        let browser = Browser::new(&driver, chromium)
            .await
            .unwrap_or_else(|e| panic!("cannot open a Chromium session: {e}"));
        let shots = screenshot_dir();
        std::fs::create_dir_all(&shots).unwrap();
        BrowserApp {
            browser,
            _driver: driver,
            state,
            base,
            sale_hour,
            shots,
        }
    }

    /// The city's time zone (America/New_York in tests).
    pub fn tz(&self) -> backend::infra::city_clock::CityTz {
        self.state.config.city_tz
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{}", self.base, path)
    }

    /// A full-page desktop screenshot `<target>/screenshots/<name>.png`.
    pub async fn shot(&self, name: &str) {
        let p = self.shots.join(format!("{name}.png"));
        self.browser.screenshot(&p, 1280).await;
        eprintln!("screenshot: {}", p.display());
    }

    /// A full-page phone-width screenshot.
    pub async fn shot_mobile(&self, name: &str) {
        let p = self.shots.join(format!("{name}.png"));
        self.browser.screenshot(&p, 390).await;
        eprintln!("screenshot: {}", p.display());
    }

    /// Every visible form control has a label (explicit, wrapping, or aria), buttons have names,
    /// charts have titles, ids are unique, the page has a language and one heading 1.
    pub async fn check_labels(&self) {
        let bad = self
            .browser
            .execute(
                r#"var bad = [];
                document.querySelectorAll('input, select, textarea').forEach(function (e) {
                  if (e.type === 'hidden') return;
                  var ok = (e.id && document.querySelector('label[for="' + e.id + '"]')) || e.closest('label') || e.getAttribute('aria-label') || e.getAttribute('aria-labelledby');
                  if (!ok) bad.push(e.outerHTML);
                });
                document.querySelectorAll('button').forEach(function (b) { if (!b.textContent.trim() && !b.getAttribute('aria-label')) bad.push(b.outerHTML); });
                document.querySelectorAll('svg[role=img]').forEach(function (s) { if (!s.querySelector('title')) bad.push('svg without title'); });
                var ids = {};
                document.querySelectorAll('[id]').forEach(function (e) { if (ids[e.id]) bad.push('duplicate id ' + e.id); ids[e.id] = true; });
                if (!document.documentElement.lang) bad.push('no lang');
                if (document.querySelectorAll('h1').length !== 1) bad.push('not one h1');
                return bad;"#,
                vec![],
            )
            .await;
        assert_eq!(
            bad.as_array().map(|a| a.len()),
            Some(0),
            "unlabelled controls on {}: {bad}",
            self.browser.current_url().await
        );
    }

    pub async fn count(&self, sql: &str) -> i64 {
        sqlx::query_scalar(sql)
            .fetch_one(&self.state.pool)
            .await
            .unwrap()
    }

    pub async fn create_user(&self, email: &str, role: &str) {
        backend::domain::auth::create_user(
            &self.state.pool,
            email,
            "correct horse battery",
            "Ada Admin",
            Role::parse(role).unwrap(),
            self.state.clock.now(),
        )
        .await
        .unwrap();
    }

    /// Sign in through the login form.
    pub async fn sign_in(&self, email: &str) {
        let b = &self.browser;
        b.goto(&self.url("/login")).await;
        b.type_into("#email", email).await;
        b.type_into("#password", "correct horse battery").await;
        b.click_css("#login-submit").await;
    }

    /// A driver (through the core functions) buys a pass for `zone` at `start`.
    pub async fn driver_buys(&self, zone: &str, start: DateTime<Utc>) {
        let s = &self.state;
        let u = backend::domain::auth::create_user(
            &s.pool,
            "buyer@example.org",
            "correct horse battery",
            "Buyer",
            Role::Driver,
            s.clock.now(),
        )
        .await
        .unwrap();
        let v =
            backend::domain::vehicles::add_vehicle(&s.pool, u.id, "BUY123", None, s.clock.now())
                .await
                .unwrap();
        backend::domain::payments::test_credit(&s.pool, u.id, 5000, s.clock.now())
            .await
            .unwrap();
        let q = backend::domain::quotes::create_quote(
            &s.pool,
            s.clock.now(),
            s.config.quote_ttl_s,
            u.id,
            zone,
            &start.to_rfc3339(),
            &v.id.to_string(),
        )
        .await
        .unwrap();
        let now = s.clock.now();
        backend::domain::passes::purchase(
            &s.pool,
            &s.feed_cache,
            now,
            u.id,
            "seed-buy",
            &q.id.to_string(),
        )
        .await
        .unwrap();
    }

    /// Controller detections of `plates` in a zone-hour.
    pub async fn detect(&self, zone: &str, start: DateTime<Utc>, plates: &[&str]) {
        for p in plates {
            sqlx::query("INSERT INTO detections (plate, zone, slot_start, seen_at, received_at) VALUES ($1, $2, $3, $4, $4)")
                .bind(p)
                .bind(zone)
                .bind(start)
                .bind(start + Duration::minutes(10))
                .execute(&self.state.pool)
                .await
                .unwrap();
        }
    }

    pub async fn finish(self) {
        let BrowserApp {
            browser, _driver, ..
        } = self;
        browser.quit().await;
        drop(_driver);
    }
}

/// Zones C1..C6 on a 2 x 3 grid; every hour of the sale day published (C5 sold out at the sale hour).
async fn seed_driver_day(state: &AppState, sale_hour: DateTime<Utc>) {
    let now = state.clock.now();
    let names = [
        "Harbour",
        "Old Town",
        "Market",
        "University",
        "Stadium",
        "Riverside",
    ];
    // Every slot of the sale hour's local day (the city's clock, America/New_York).
    let tz = state.config.city_tz;
    let day = tz.day_hours(tz.date_of(sale_hour));
    for (i, name) in names.iter().enumerate() {
        let code = format!("C{}", i + 1);
        sqlx::query("INSERT INTO zones (code, name, grid_row, grid_col, intersections, created_at, updated_at) VALUES ($1, $2, $3, $4, 9, $5, $5)")
            .bind(&code)
            .bind(name)
            .bind((i / 3) as i32)
            .bind((i % 3) as i32)
            .bind(now)
            .execute(&state.pool)
            .await
            .unwrap();
        for lh in &day {
            let (start, h) = (lh.start, lh.hour);
            // A daily profile: peaks at 8 and 17 (local).
            let peak = (-(((h as f64) - 8.0).powi(2)) / 6.0).exp()
                + (-(((h as f64) - 17.0).powi(2)) / 6.0).exp();
            let mut price = 100 + (i as i64) * 60 + (peak * 250.0).round() as i64;
            if code == "C2" && start == sale_hour {
                price = 350;
            }
            let capacity = if code == "C5" && start == sale_hour {
                0
            } else {
                20 + (peak * 30.0) as i32
            };
            sqlx::query("INSERT INTO slots (zone, start_at, end_at, price_cents, capacity, tau, status, updated_at) VALUES ($1, $2, $3, $4, $5, 0.8, 'published', $6)")
                .bind(&code)
                .bind(start)
                .bind(start + Duration::hours(1))
                .bind(price)
                .bind(capacity)
                .bind(now)
                .execute(&state.pool)
                .await
                .unwrap();
            if code == "C2" {
                let (e, n, w) = if start == sale_hour {
                    (42.0, 95.0, 80.0)
                } else {
                    (30.0 + peak * 20.0, 60.0 + peak * 50.0, 55.0 + peak * 40.0)
                };
                sqlx::query("INSERT INTO slot_forecasts (zone, start_at, gamma, tau, entitled_s_per_km, non_entitled_s_per_km, without_pass_s_per_km, computed_at) VALUES ($1, $2, 0.2, 0.8, $3, $4, $5, $6)")
                    .bind(&code)
                    .bind(start)
                    .bind(e)
                    .bind(n)
                    .bind(w)
                    .bind(now)
                    .execute(&state.pool)
                    .await
                    .unwrap();
            }
        }
    }
    // A few sales so the admin charts have something to show.
    sqlx::query("UPDATE slots SET sold = LEAST(capacity, 5 + (EXTRACT(HOUR FROM start_at)::int % 7)) WHERE zone = 'C2' AND start_at <> $1").bind(sale_hour).execute(&state.pool).await.unwrap();
}
