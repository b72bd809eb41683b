//! Test application: the real router on a loopback port 0, over a fresh PostgreSQL database.

use backend::domain::Role;
use backend::infra::config::Config;
use backend::startup::Application;
use backend::state::AppState;
use chrono::{DateTime, Duration, Timelike, Utc};
use serde_json::{json, Value};
use uuid::Uuid;

pub struct TestApp {
    pub base: String,
    pub state: AppState,
    pub http: reqwest::Client,
}

pub struct Resp {
    pub status: u16,
    pub body: Value,
    pub headers: reqwest::header::HeaderMap,
}

pub async fn spawn_app() -> TestApp {
    spawn_app_with(|_| {}).await
}

pub async fn spawn_app_with(f: impl FnOnce(&mut Config)) -> TestApp {
    let url = backend::testing::fresh_database().await;
    let mut config = Config::for_tests(url);
    f(&mut config);
    let app = Application::build(config).await.expect("build app");
    let state = app.state().clone();
    backend::domain::ledger::ensure_system_accounts(
        &mut state.pool.acquire().await.unwrap(),
        state.clock.now(),
    )
    .await
    .unwrap();
    let base = format!("http://127.0.0.1:{}", app.port());
    tokio::spawn(app.run_until(std::future::pending()));
    TestApp {
        base,
        state,
        http: reqwest::Client::builder()
            .pool_max_idle_per_host(64)
            .build()
            .unwrap(),
    }
}

/// The next full hour after the service clock, plus `hours`.
pub fn hour_from_now(app: &TestApp, hours: i64) -> DateTime<Utc> {
    let now = app.state.clock.now();
    let h = now
        .with_minute(0)
        .unwrap()
        .with_second(0)
        .unwrap()
        .with_nanosecond(0)
        .unwrap();
    h + Duration::hours(1 + hours)
}

impl TestApp {
    /// The city's time zone (`PP_CITY_TZ`; America/New_York in tests unless set).
    pub fn tz(&self) -> backend::infra::city_clock::CityTz {
        self.state.config.city_tz
    }

    /// The city's today by the service clock (a local date).
    pub fn today(&self) -> chrono::NaiveDate {
        self.tz().date_of(self.state.clock.now())
    }

    pub async fn req(
        &self,
        method: &str,
        path: &str,
        token: Option<&str>,
        body: Option<Value>,
        headers: &[(&str, &str)],
    ) -> Resp {
        let m = reqwest::Method::from_bytes(method.as_bytes()).unwrap();
        let mut r = self.http.request(m, format!("{}{}", self.base, path));
        if let Some(t) = token {
            r = r.bearer_auth(t);
        }
        for (k, v) in headers {
            r = r.header(*k, *v);
        }
        if let Some(b) = body {
            r = r.json(&b);
        }
        let resp = r.send().await.expect("request");
        let status = resp.status().as_u16();
        let headers = resp.headers().clone();
        let text = resp.text().await.unwrap();
        let body = serde_json::from_str(&text).unwrap_or(Value::String(text));
        Resp {
            status,
            body,
            headers,
        }
    }
    pub async fn get(&self, path: &str, token: Option<&str>) -> Resp {
        self.req("GET", path, token, None, &[]).await
    }
    pub async fn post(&self, path: &str, token: Option<&str>, body: Value) -> Resp {
        self.req("POST", path, token, Some(body), &[]).await
    }
    pub async fn put(&self, path: &str, token: Option<&str>, body: Value) -> Resp {
        self.req("PUT", path, token, Some(body), &[]).await
    }

    /// A driver through the public API: (token, user id).
    pub async fn register(&self, email: &str) -> (String, Uuid) {
        let r = self
            .post(
                "/api/v1/auth/register",
                None,
                json!({"email": email, "password": "correct horse battery", "name": "Test Driver"}),
            )
            .await;
        assert_eq!(r.status, 201, "{:?}", r.body);
        (
            r.body["token"].as_str().unwrap().to_string(),
            r.body["user"]["id"].as_str().unwrap().parse().unwrap(),
        )
    }

    /// A user of any role created directly (skips argon2 for speed in load-style tests).
    pub async fn quick_user(&self, role: Role) -> (String, Uuid) {
        let id = Uuid::new_v4();
        let now = self.state.clock.now();
        let mut tx = self.state.pool.begin().await.unwrap();
        sqlx::query("INSERT INTO users (id, email, name, role, password_hash, created_at) VALUES ($1, $2, 'Quick', $3, 'x', $4)")
            .bind(id)
            .bind(format!("{}@test.example", id.simple()))
            .bind(role.as_str())
            .bind(now)
            .execute(&mut *tx)
            .await
            .unwrap();
        backend::domain::ledger::open_wallet(&mut tx, id, now)
            .await
            .unwrap();
        tx.commit().await.unwrap();
        let (token, _) = backend::api::auth::open_session(&self.state, id)
            .await
            .unwrap();
        (token, id)
    }

    pub async fn admin(&self) -> String {
        self.quick_user(Role::Admin).await.0
    }

    pub async fn vehicle(&self, token: &str, plate: &str) -> String {
        let r = self
            .post("/api/v1/vehicles", Some(token), json!({"plate": plate}))
            .await;
        assert_eq!(r.status, 201, "{:?}", r.body);
        r.body["id"].as_str().unwrap().to_string()
    }

    pub async fn top_up(&self, token: &str, cents: i64) {
        let key = Uuid::new_v4().to_string();
        let r = self
            .req(
                "POST",
                "/api/v1/wallet/top-ups",
                Some(token),
                Some(json!({"amount_cents": cents})),
                &[("Idempotency-Key", key.as_str())],
            )
            .await;
        assert_eq!(r.status, 201, "{:?}", r.body);
        assert_eq!(r.body["status"], "succeeded", "{:?}", r.body);
    }

    /// Verify a vehicle as an admin (rebates reach verified plates only).
    pub async fn verify(&self, admin: &str, vehicle_id: &str) {
        let r = self
            .post(
                &format!("/api/v1/admin/vehicles/{vehicle_id}/verify"),
                Some(admin),
                json!({}),
            )
            .await;
        assert_eq!(r.status, 200, "{:?}", r.body);
    }

    pub async fn zone(&self, admin: &str, code: &str) {
        let r = self
            .put(
                &format!("/api/v1/admin/zones/{code}"),
                Some(admin),
                json!({"name": format!("Zone {code}"), "grid_row": 0, "grid_col": 0}),
            )
            .await;
        assert_eq!(r.status, 200, "{:?}", r.body);
    }

    pub async fn slot(
        &self,
        admin: &str,
        code: &str,
        start: DateTime<Utc>,
        price: i64,
        capacity: i32,
    ) {
        let r = self
            .put(&format!("/api/v1/admin/zones/{code}/slots/{}", start.to_rfc3339()), Some(admin), json!({"price_cents": price, "capacity": capacity, "tau": 0.8, "status": "published"}))
            .await;
        assert_eq!(r.status, 200, "{:?}", r.body);
    }

    pub async fn quote(
        &self,
        token: &str,
        zone: &str,
        start: DateTime<Utc>,
        vehicle: &str,
    ) -> Resp {
        self.post(
            "/api/v1/quotes",
            Some(token),
            json!({"zone": zone, "start": start.to_rfc3339(), "vehicle_id": vehicle}),
        )
        .await
    }

    pub async fn buy(&self, token: &str, quote_id: &str, key: &str) -> Resp {
        self.req(
            "POST",
            "/api/v1/passes",
            Some(token),
            Some(json!({"quote_id": quote_id})),
            &[("Idempotency-Key", key)],
        )
        .await
    }

    pub async fn balance(&self, token: &str) -> i64 {
        self.get("/api/v1/me", Some(token)).await.body["wallet_balance_cents"]
            .as_i64()
            .unwrap()
    }

    /// Ledger invariants: (unbalanced transactions, wallets differing from their entries).
    pub async fn ledger_audit(&self) -> (i64, i64) {
        backend::domain::ledger::audit(&mut self.state.pool.acquire().await.unwrap())
            .await
            .unwrap()
    }

    pub async fn count(&self, sql: &str) -> i64 {
        sqlx::query_scalar(sql)
            .fetch_one(&self.state.pool)
            .await
            .unwrap()
    }

    pub fn set_clock(&self, t: DateTime<Utc>) {
        self.state.clock.set(t).unwrap();
    }
}

pub fn assert_problem(r: &Resp, status: u16, field: Option<&str>) {
    assert_eq!(r.status, status, "body: {}", r.body);
    assert_eq!(
        r.headers.get("content-type").map(|v| v.to_str().unwrap()),
        Some("application/problem+json"),
        "{}",
        r.body
    );
    assert_eq!(r.body["status"].as_u64(), Some(status as u64));
    assert!(r.body["type"].as_str().is_some_and(|t| !t.is_empty()));
    assert!(r.body["title"].as_str().is_some());
    assert!(
        r.body["request_id"].as_str().is_some_and(|t| !t.is_empty()),
        "request id missing: {}",
        r.body
    );
    if let Some(f) = field {
        assert_eq!(r.body["field"].as_str(), Some(f), "field: {}", r.body);
    }
}

/// A page request as a signed-in user (bearer token; same-origin, as a browser's form post is),
/// redirects not followed: (status, location + body).
pub async fn page(
    app: &TestApp,
    token: &str,
    method: &str,
    path: &str,
    form: &[(&str, &str)],
) -> (u16, String) {
    let http = reqwest::Client::builder()
        .redirect(reqwest::redirect::Policy::none())
        .build()
        .unwrap();
    let url = format!("{}{}", app.base, path);
    let r = if method == "POST" {
        http.post(url).form(form)
    } else {
        http.get(url)
    };
    let r = r
        .bearer_auth(token)
        .header("sec-fetch-site", "same-origin")
        .send()
        .await
        .unwrap();
    let st = r.status().as_u16();
    let loc = r
        .headers()
        .get("location")
        .map(|l| l.to_str().unwrap().to_string());
    (st, loc.unwrap_or_default() + &r.text().await.unwrap())
}
