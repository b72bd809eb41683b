//! Helpers for the end-to-end suite: run the real `backend` binary as a child process against a
//! fresh PostgreSQL database, talk to it over loopback, kill and restart it.

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

/// Path of the `backend` binary of this build (built by `cargo test --workspace`; built here if missing).
pub fn backend_binary() -> PathBuf {
    let exe = std::env::current_exe().expect("current exe");
    // target/<profile>/deps/<test> (tests) or target/<profile>/<bin> (binaries) -> target/<profile>/backend
    let mut profile_dir = exe.parent().expect("target dir").to_path_buf();
    if profile_dir.file_name().is_some_and(|n| n == "deps") {
        profile_dir = profile_dir.parent().expect("target dir").to_path_buf();
    }
    let bin = profile_dir.join("backend");
    if !bin.exists() {
        let release = profile_dir
            .file_name()
            .map(|n| n == "release")
            .unwrap_or(false);
        let mut c = Command::new(env!("CARGO"));
        c.args(["build", "-p", "backend", "--bin", "backend"]);
        if release {
            c.arg("--release");
        }
        let st = c.status().expect("cargo build");
        assert!(st.success(), "could not build the backend binary");
    }
    bin
}

pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

pub struct Server {
    pub child: Option<Child>,
    pub port: u16,
    pub base: String,
    pub database_url: String,
    pub env: Vec<(String, String)>,
    pub http: reqwest::Client,
}

impl Server {
    /// Start the server on a fresh database with a simulated clock and the small sweep.
    pub async fn start(extra_env: &[(&str, &str)]) -> Server {
        Server::start_on(backend::testing::fresh_database().await, extra_env).await
    }

    /// The backend binary with `args` and this server's environment only (plus PATH, HOME, TMPDIR).
    fn command(&self, args: &[&str]) -> Command {
        let mut c = Command::new(backend_binary());
        c.args(args)
            .env_clear()
            .envs(std::env::vars().filter(|(k, _)| k == "PATH" || k == "HOME" || k == "TMPDIR"))
            .envs(self.env.iter().cloned());
        c
    }

    /// (Re)start the process on the same database and port, and wait until it answers.
    pub async fn spawn(&mut self) {
        let mut c = self.command(&["serve"]);
        c.stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::inherit());
        self.child = Some(c.spawn().expect("spawn backend"));
        let t0 = Instant::now();
        loop {
            if let Ok(r) = self.http.get(format!("{}/healthz", self.base)).send().await {
                if r.status().is_success() {
                    return;
                }
            }
            assert!(
                t0.elapsed() < Duration::from_secs(60),
                "the server did not come up"
            );
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }

    /// SIGKILL the process (no graceful shutdown).
    pub fn kill(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// Run a `backend` subcommand against the same database, with `stdin` piped in.
    pub fn cli(&self, args: &[&str], stdin: &str) -> std::process::Output {
        use std::io::Write;
        let mut c = self.command(args);
        c.stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        let mut child = c.spawn().expect("spawn backend cli");
        child
            .stdin
            .take()
            .unwrap()
            .write_all(stdin.as_bytes())
            .unwrap();
        child.wait_with_output().unwrap()
    }

    /// Create a user with the real CLI and sign in through the API: the bearer token.
    pub async fn user(&self, email: &str, role: &str) -> String {
        let out = self.cli(
            &[
                "create-user",
                "--email",
                email,
                "--role",
                role,
                "--password-stdin",
            ],
            "e2e password 1\n",
        );
        assert!(
            out.status.success(),
            "create-user: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let r = self
            .call(
                "POST",
                "/api/v1/auth/login",
                None,
                Some(serde_json::json!({"email": email, "password": "e2e password 1"})),
                &[],
            )
            .await;
        assert_eq!(r.0, 200, "{}", r.1);
        r.1["token"].as_str().unwrap().to_string()
    }

    pub async fn call(
        &self,
        method: &str,
        path: &str,
        token: Option<&str>,
        body: Option<Value>,
        headers: &[(&str, &str)],
    ) -> (u16, Value) {
        let mut r = self.http.request(
            reqwest::Method::from_bytes(method.as_bytes()).unwrap(),
            format!("{}{}", self.base, path),
        );
        if let Some(t) = token {
            r = r.bearer_auth(t);
        }
        for (k, v) in headers {
            r = r.header(*k, *v);
        }
        if let Some(b) = body {
            r = r.json(&b);
        }
        match r.send().await {
            Ok(resp) => {
                let status = resp.status().as_u16();
                let text = resp.text().await.unwrap_or_default();
                (
                    status,
                    serde_json::from_str(&text).unwrap_or(Value::String(text)),
                )
            }
            Err(e) => (0, Value::String(e.to_string())),
        }
    }

    pub async fn pool(&self) -> sqlx::PgPool {
        backend::infra::db::pool(&self.database_url, 4).unwrap()
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        self.kill();
    }
}

// ------------------------------------------------------------------ shared by the fault, abuse and load suites

pub use load::*;

impl Server {
    /// Start the server on a given (migrated or empty) database, with a simulated clock and the
    /// small sweep; `extra_env` adds or overrides variables.
    pub async fn start_on(database_url: String, extra_env: &[(&str, &str)]) -> Server {
        let port = free_port();
        let mut env: Vec<(String, String)> = vec![
            ("DATABASE_URL".into(), database_url.clone()),
            ("PP_BIND".into(), format!("127.0.0.1:{port}")),
            ("PP_SIMULATED_CLOCK".into(), "1".into()),
            ("PP_SWEEP".into(), "small".into()),
            ("PP_SESSION_SECRET".into(), "e2e-secret".into()),
            ("PP_LOGIN_RATE_PER_MIN".into(), "1000".into()),
            ("PP_SIGNUP_RATE_PER_MIN".into(), "100000".into()),
            ("PP_PAYMENTS".into(), "test".into()),
            ("PP_PAYMENT_WEBHOOK_SECRET".into(), WEBHOOK_SECRET.into()),
            ("PP_LOG".into(), "warn".into()),
        ];
        for (k, v) in extra_env {
            env.retain(|(ek, _)| ek != k);
            env.push((k.to_string(), v.to_string()));
        }
        let mut s = Server {
            child: None,
            port,
            base: format!("http://127.0.0.1:{port}"),
            database_url,
            env,
            http: reqwest::Client::new(),
        };
        s.spawn().await;
        s
    }

    /// Create zones and published hourly slots from the second next full hour on:
    /// `(zone, slot start RFC 3339)` for each slot.
    pub async fn market(
        &self,
        admin: &str,
        zones: &[&str],
        hours: usize,
        capacity: i32,
        price_cents: i64,
    ) -> Vec<(String, String)> {
        let first = next_full_hour() + chrono::Duration::hours(2);
        let mut slots = Vec::new();
        for (i, code) in zones.iter().enumerate() {
            let (st, b) = self
                .call(
                    "PUT",
                    &format!("/api/v1/admin/zones/{code}"),
                    Some(admin),
                    Some(serde_json::json!({"name": code, "grid_row": i / 4, "grid_col": i % 4})),
                    &[],
                )
                .await;
            assert_eq!(st, 200, "{b}");
            for h in 0..hours {
                let start = (first + chrono::Duration::hours(h as i64))
                    .to_rfc3339_opts(chrono::SecondsFormat::Secs, true);
                let (st, b) = self
                    .call("PUT", &format!("/api/v1/admin/zones/{code}/slots/{start}"), Some(admin), Some(serde_json::json!({"price_cents": price_cents, "capacity": capacity, "tau": 0.5, "status": "published"})), &[])
                    .await;
                assert_eq!(st, 200, "{b}");
                slots.push((code.to_string(), start));
            }
        }
        slots
    }

    /// Register a driver through the API with `vehicles` cars and a topped-up wallet.
    pub async fn driver(&self, tag: &str, vehicles: usize, top_up_cents: i64) -> Buyer {
        let email = format!("{tag}-{}@e2e.example", uuid::Uuid::new_v4().simple());
        // Password hashing is bounded: a busy server says 503 with Retry-After; come back.
        let (st, b) = loop {
            let (st, b) = self
                .call(
                    "POST",
                    "/api/v1/auth/register",
                    None,
                    Some(
                        serde_json::json!({"email": email, "password": "e2e password 1", "name": tag}),
                    ),
                    &[],
                )
                .await;
            if st != 503 {
                break (st, b);
            }
            tokio::time::sleep(Duration::from_millis(200)).await;
        };
        assert_eq!(st, 201, "{b}");
        let token = b["token"].as_str().unwrap().to_string();
        let user_id = b["user"]["id"].as_str().unwrap().to_string();
        let mut ids = Vec::new();
        for _ in 0..vehicles {
            let plate: String = uuid::Uuid::new_v4().simple().to_string()[..8].to_ascii_uppercase();
            let (st, b) = self
                .call(
                    "POST",
                    "/api/v1/vehicles",
                    Some(&token),
                    Some(serde_json::json!({"plate": plate})),
                    &[],
                )
                .await;
            assert_eq!(st, 201, "{b}");
            ids.push(b["id"].as_str().unwrap().to_string());
        }
        let mut left = top_up_cents;
        while left > 0 {
            let amount = left.min(100_000);
            let key = uuid::Uuid::new_v4().to_string();
            let (st, b) = self
                .call(
                    "POST",
                    "/api/v1/wallet/top-ups",
                    Some(&token),
                    Some(serde_json::json!({"amount_cents": amount})),
                    &[("Idempotency-Key", key.as_str())],
                )
                .await;
            assert_eq!(st, 201, "{b}");
            left -= amount;
        }
        Buyer {
            token,
            user_id,
            vehicles: ids,
        }
    }
}

/// The webhook secret of the test servers.
pub const WEBHOOK_SECRET: &str = "e2e-webhook-secret";

/// The next full hour after the wall clock (the simulated clock starts at the real time).
pub fn next_full_hour() -> chrono::DateTime<chrono::Utc> {
    let now = chrono::Utc::now().timestamp();
    chrono::DateTime::from_timestamp((now.div_euclid(3600) + 1) * 3600, 0).unwrap()
}

/// Whether `body` is an RFC 9457 problem body for `status`.
pub fn is_problem(status: u16, body: &Value) -> bool {
    body["type"].is_string()
        && body["title"].is_string()
        && body["detail"].is_string()
        && body["request_id"].is_string()
        && body["status"].as_u64() == Some(status as u64)
}

mod load {
    use super::*;
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::{Arc, Mutex};

    /// A driver of a load run.
    #[derive(Clone, Debug)]
    pub struct Buyer {
        pub token: String,
        pub user_id: String,
        pub vehicles: Vec<String>,
    }

    #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
    pub enum OpKind {
        Quote,
        Purchase,
        TopUp,
    }

    /// One request of a load run and what the client saw.
    #[derive(Clone, Debug)]
    pub struct Op {
        pub client: usize,
        pub kind: OpKind,
        /// HTTP status; 0 when the client saw no answer (connection refused or reset).
        pub status: u16,
        pub latency: Duration,
        /// Started at, since the start of the run.
        pub at: Duration,
        pub quote_id: String,
        pub key: String,
        /// The pass id of a 201 purchase.
        pub pass_id: Option<String>,
        /// The request body of a purchase (a quote id, or a one-step purchase), for replays.
        pub body: Value,
        /// The problem type of an error answer, or "not-a-problem" when the body is not one.
        pub problem: Option<String>,
    }

    /// What a load client tops up when a purchase is refused for its balance.
    pub const TOP_UP_ON_402: i64 = 450;

    pub struct Load {
        pub ops: Arc<Mutex<Vec<Op>>>,
        pub stop: Arc<AtomicBool>,
        pub t0: Instant,
        tasks: Vec<tokio::task::JoinHandle<()>>,
    }

    pub fn http_client(max_idle: usize) -> reqwest::Client {
        reqwest::Client::builder()
            .pool_max_idle_per_host(max_idle)
            .timeout(Duration::from_secs(20))
            .build()
            .unwrap()
    }

    async fn send(
        http: &reqwest::Client,
        m: reqwest::Method,
        url: String,
        token: &str,
        body: Value,
        key: Option<&str>,
    ) -> (u16, Value, Duration) {
        let t = Instant::now();
        let mut r = http.request(m, url).bearer_auth(token).json(&body);
        if let Some(k) = key {
            r = r.header("Idempotency-Key", k);
        }
        match r.send().await {
            Ok(resp) => {
                let st = resp.status().as_u16();
                let text = resp.text().await.unwrap_or_default();
                (
                    st,
                    serde_json::from_str(&text).unwrap_or(Value::String(text)),
                    t.elapsed(),
                )
            }
            Err(_) => (0, Value::Null, t.elapsed()),
        }
    }

    fn problem_of(status: u16, body: &Value) -> Option<String> {
        if (200..300).contains(&status) || status == 0 {
            None
        } else if is_problem(status, body) {
            Some(
                body["type"]
                    .as_str()
                    .unwrap()
                    .rsplit('/')
                    .next()
                    .unwrap()
                    .to_string(),
            )
        } else {
            Some("not-a-problem".into())
        }
    }

    impl Load {
        /// Start one task per buyer: each walks the slots (from its own offset) with each of its
        /// vehicles, quotes and buys, and tops up on 402, until `stop` or all combinations are tried.
        pub fn start(base: &str, buyers: Vec<Buyer>, slots: Vec<(String, String)>) -> Load {
            Load::start_with(base, buyers, slots, 0.0)
        }

        /// [`Load::start`] where a share `one_step` (0 to 1) of the purchases are one-step
        /// (`zone`, `start`, `vehicle_id`, `max_price_cents`, no quote), chosen by a fixed rule.
        pub fn start_with(
            base: &str,
            buyers: Vec<Buyer>,
            slots: Vec<(String, String)>,
            one_step: f64,
        ) -> Load {
            let ops = Arc::new(Mutex::new(Vec::new()));
            let stop = Arc::new(AtomicBool::new(false));
            let t0 = Instant::now();
            let slots = Arc::new(slots);
            let http = http_client(buyers.len() + 8);
            let n = buyers.len();
            let tasks = buyers
                .into_iter()
                .enumerate()
                .map(|(client, b)| {
                    let (ops, stop, slots, http, base) = (ops.clone(), stop.clone(), slots.clone(), http.clone(), base.to_string());
                    tokio::spawn(async move {
                        let ns = slots.len();
                        let offset = client * ns / n.max(1);
                        let log = |op: Op| ops.lock().unwrap().push(op);
                        'outer: for i in 0..ns {
                            let (zone, start) = &slots[(offset + i) % ns];
                            for (vi, v) in b.vehicles.iter().enumerate() {
                                if stop.load(Ordering::Relaxed) {
                                    break 'outer;
                                }
                                let at = t0.elapsed();
                                // A fixed spread of one-step purchases over clients and slots.
                                if (((client * 7919 + i * 31 + vi * 17) % 1000) as f64) < one_step * 1000.0 {
                                    let body = serde_json::json!({"zone": zone, "start": start, "vehicle_id": v, "max_price_cents": 1_000_000});
                                    for _attempt in 0..2 {
                                        let key = uuid::Uuid::new_v4().to_string();
                                        let at = t0.elapsed();
                                        let (st, p, lat) = send(&http, reqwest::Method::POST, format!("{base}/api/v1/passes"), &b.token, body.clone(), Some(&key)).await;
                                        log(Op { client, kind: OpKind::Purchase, status: st, latency: lat, at, quote_id: String::new(), key, pass_id: p["id"].as_str().map(str::to_string), problem: problem_of(st, &p), body: body.clone() });
                                        if st == 402 {
                                            let at = t0.elapsed();
                                            let top_up_key = uuid::Uuid::new_v4().to_string();
                                            let (st, t, lat) = send(&http, reqwest::Method::POST, format!("{base}/api/v1/wallet/top-ups"), &b.token, serde_json::json!({"amount_cents": TOP_UP_ON_402}), Some(&top_up_key)).await;
                                            log(Op { client, kind: OpKind::TopUp, status: st, latency: lat, at, quote_id: String::new(), key: String::new(), pass_id: None, problem: problem_of(st, &t), body: Value::Null });
                                            continue;
                                        }
                                        if st == 0 || st >= 500 {
                                            tokio::time::sleep(Duration::from_millis(50)).await;
                                        }
                                        break;
                                    }
                                    continue;
                                }
                                let (st, q, lat) = send(&http, reqwest::Method::POST, format!("{base}/api/v1/quotes"), &b.token, serde_json::json!({"zone": zone, "start": start, "vehicle_id": v}), None).await;
                                let quote_id = q["id"].as_str().unwrap_or("").to_string();
                                log(Op { client, kind: OpKind::Quote, status: st, latency: lat, at, quote_id: quote_id.clone(), key: String::new(), pass_id: None, problem: problem_of(st, &q), body: Value::Null });
                                if st != 201 {
                                    if st == 0 || st >= 500 {
                                        tokio::time::sleep(Duration::from_millis(50)).await;
                                    }
                                    continue;
                                }
                                for _attempt in 0..2 {
                                    let key = uuid::Uuid::new_v4().to_string();
                                    let at = t0.elapsed();
                                    let body = serde_json::json!({"quote_id": quote_id});
                                    let (st, p, lat) = send(&http, reqwest::Method::POST, format!("{base}/api/v1/passes"), &b.token, body.clone(), Some(&key)).await;
                                    log(Op { client, kind: OpKind::Purchase, status: st, latency: lat, at, quote_id: quote_id.clone(), key, pass_id: p["id"].as_str().map(str::to_string), problem: problem_of(st, &p), body });
                                    if st == 402 {
                                        let at = t0.elapsed();
                                        let top_up_key = uuid::Uuid::new_v4().to_string();
                                        let (st, t, lat) = send(&http, reqwest::Method::POST, format!("{base}/api/v1/wallet/top-ups"), &b.token, serde_json::json!({"amount_cents": TOP_UP_ON_402}), Some(&top_up_key)).await;
                                        log(Op { client, kind: OpKind::TopUp, status: st, latency: lat, at, quote_id: String::new(), key: String::new(), pass_id: None, problem: problem_of(st, &t), body: Value::Null });
                                        continue;
                                    }
                                    if st == 0 || st >= 500 {
                                        tokio::time::sleep(Duration::from_millis(50)).await;
                                    }
                                    break;
                                }
                            }
                        }
                    })
                })
                .collect();
            Load {
                ops,
                stop,
                t0,
                tasks,
            }
        }

        /// Stop the clients and wait for them: every op they logged.
        pub async fn finish(self) -> Vec<Op> {
            self.stop.store(true, Ordering::Relaxed);
            for t in self.tasks {
                let _ = t.await;
            }
            std::mem::take(&mut *self.ops.lock().unwrap())
        }

        /// Every client has ended (it bought through all the slots).
        pub fn all_done(&self) -> bool {
            self.tasks.iter().all(|t| t.is_finished())
        }

        pub fn count(&self, f: impl Fn(&Op) -> bool) -> usize {
            self.ops.lock().unwrap().iter().filter(|o| f(o)).count()
        }
    }

    /// What the database holds after a fault, checked against what the clients saw.
    #[derive(Debug, Default)]
    pub struct Audit {
        pub confirmed: usize,
        pub refused: usize,
        pub in_doubt: usize,
        /// In-doubt purchases whose replay returned the stored response: committed before the fault.
        pub in_doubt_committed: usize,
        /// In-doubt purchases that had not reached the database: the replay bought them now.
        pub in_doubt_resolved_created: usize,
        pub passes: i64,
        pub oversold_slots: i64,
        pub unbalanced_txns: i64,
        pub wallets_off: i64,
        pub missing_confirmed: Vec<String>,
        pub refused_but_present: Vec<String>,
        pub passes_without_sold: i64,
    }

    /// Replay every in-doubt purchase (no answer, or 5xx) with its own Idempotency-Key, then check:
    /// each purchase answered 201 (first or on replay) exists with the answered id; none answered
    /// 4xx exists; no slot holds more than its capacity and `sold` equals its active passes; every
    /// ledger transaction balances and every wallet equals its entries.
    pub async fn audit_after_fault(s: &Server, ops: &[Op], buyers: &[Buyer]) -> Audit {
        let mut a = Audit::default();
        let pool = s.pool().await;
        let token_of = |c: usize| buyers[c].token.clone();
        let mut confirmed: Vec<(String, String)> = Vec::new(); // (quote id, pass id)
        let mut refused: Vec<(String, String)> = Vec::new(); // (quote id, key)
        for o in ops.iter().filter(|o| o.kind == OpKind::Purchase) {
            match o.status {
                201 => confirmed.push((
                    o.quote_id.clone(),
                    o.pass_id.clone().expect("a 201 carries the pass"),
                )),
                0 | 500..=599 => {
                    a.in_doubt += 1;
                    let r = s
                        .http
                        .post(format!("{}/api/v1/passes", s.base))
                        .bearer_auth(token_of(o.client))
                        .header("Idempotency-Key", &o.key)
                        .json(&o.body)
                        .send()
                        .await
                        .expect("replay");
                    let st = r.status().as_u16();
                    let replayed = r.headers().get("idempotent-replayed").is_some();
                    let b: Value = r.json().await.unwrap_or_default();
                    match st {
                        201 => {
                            if replayed {
                                a.in_doubt_committed += 1;
                            } else {
                                a.in_doubt_resolved_created += 1;
                            }
                            confirmed
                                .push((o.quote_id.clone(), b["id"].as_str().unwrap().to_string()))
                        }
                        400..=499 => refused.push((o.quote_id.clone(), o.key.clone())),
                        _ => panic!("replay of an in-doubt purchase answered {st}: {b}"),
                    }
                }
                _ => refused.push((o.quote_id.clone(), o.key.clone())),
            }
        }
        a.confirmed = confirmed.len();
        a.refused = refused.len();
        for (q, p) in &confirmed {
            // The answered pass exists and is active (and is its quote's, for a quote purchase).
            let found: Option<String> = sqlx::query_scalar(
                "SELECT id::text FROM passes WHERE id = $1::uuid AND status = 'active' AND ($2 = '' OR quote_id::text = $2)",
            )
            .bind(p)
            .bind(q)
            .fetch_optional(&pool)
            .await
            .unwrap();
            if found.as_deref() != Some(p.as_str()) {
                a.missing_confirmed.push(p.clone());
            }
        }
        // A refused purchase left no stored response under its key, and no pass unless a later
        // purchase of the same quote (after a top-up) was confirmed.
        for (q, k) in &refused {
            let stored: i64 =
                sqlx::query_scalar("SELECT count(*) FROM idempotency_keys WHERE key = $1")
                    .bind(k)
                    .fetch_one(&pool)
                    .await
                    .unwrap();
            // (A refused one-step purchase has no quote: its stored key is the whole check.)
            let n: i64 = if q.is_empty() {
                0
            } else {
                sqlx::query_scalar("SELECT count(*) FROM passes WHERE quote_id = $1::uuid")
                    .bind(q)
                    .fetch_one(&pool)
                    .await
                    .unwrap()
            };
            if stored > 0 || (n > 0 && !confirmed.iter().any(|(cq, _)| cq == q)) {
                a.refused_but_present.push(k.clone());
            }
        }
        a.passes = sqlx::query_scalar("SELECT count(*) FROM passes WHERE status = 'active'")
            .fetch_one(&pool)
            .await
            .unwrap();
        a.oversold_slots = sqlx::query_scalar(
            "SELECT count(*) FROM slots WHERE sold + held > capacity OR sold > capacity",
        )
        .fetch_one(&pool)
        .await
        .unwrap();
        a.passes_without_sold = sqlx::query_scalar(
            "SELECT count(*) FROM slots s WHERE s.sold <> (SELECT count(*) FROM passes p WHERE p.zone = s.zone AND p.start_at = s.start_at AND p.status = 'active')",
        )
        .fetch_one(&pool)
        .await
        .unwrap();
        let (u, w) = backend::domain::ledger::audit(&mut pool.acquire().await.unwrap())
            .await
            .unwrap();
        a.unbalanced_txns = u;
        a.wallets_off = w;
        pool.close().await;
        a
    }

    /// p-quantile of latencies in milliseconds.
    pub fn quantile_ms(lat: &mut [Duration], q: f64) -> f64 {
        if lat.is_empty() {
            return f64::NAN;
        }
        lat.sort();
        let i = ((lat.len() as f64 - 1.0) * q).round() as usize;
        lat[i].as_secs_f64() * 1000.0
    }
}
