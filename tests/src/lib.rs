//! Helpers for the end-to-end suite: run the real `backend` binary as a child process against a
//! fresh PostgreSQL database, talk to it over loopback, kill and restart it.

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

/// Path of the `backend` binary of this build (built by `cargo test --workspace`; built here if missing).
pub fn backend_binary() -> PathBuf {
    let exe = std::env::current_exe().expect("current exe");
    // target/<profile>/deps/<test> -> target/<profile>/backend
    let profile_dir = exe.parent().and_then(|p| p.parent()).expect("target dir").to_path_buf();
    let bin = profile_dir.join("backend");
    if !bin.exists() {
        let release = profile_dir.file_name().map(|n| n == "release").unwrap_or(false);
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
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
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
        let database_url = backend::testing::fresh_database().await;
        let port = free_port();
        let mut env: Vec<(String, String)> = vec![
            ("DATABASE_URL".into(), database_url.clone()),
            ("PP_BIND".into(), format!("127.0.0.1:{port}")),
            ("PP_SIMULATED_CLOCK".into(), "1".into()),
            ("PP_SWEEP".into(), "small".into()),
            ("PP_SESSION_SECRET".into(), "e2e-secret".into()),
            ("PP_LOGIN_RATE_PER_MIN".into(), "1000".into()),
            ("PP_LOG".into(), "warn".into()),
        ];
        for (k, v) in extra_env {
            env.retain(|(ek, _)| ek != k);
            env.push((k.to_string(), v.to_string()));
        }
        let mut s = Server { child: None, port, base: format!("http://127.0.0.1:{port}"), database_url, env, http: reqwest::Client::new() };
        s.spawn().await;
        s
    }

    /// (Re)start the process on the same database and port, and wait until it answers.
    pub async fn spawn(&mut self) {
        let mut c = Command::new(backend_binary());
        c.arg("serve").env_clear().envs(std::env::vars().filter(|(k, _)| k == "PATH" || k == "HOME" || k == "TMPDIR")).envs(self.env.iter().cloned()).stdin(Stdio::null()).stdout(Stdio::null()).stderr(Stdio::inherit());
        self.child = Some(c.spawn().expect("spawn backend"));
        let t0 = Instant::now();
        loop {
            if let Ok(r) = self.http.get(format!("{}/healthz", self.base)).send().await {
                if r.status().is_success() {
                    return;
                }
            }
            assert!(t0.elapsed() < Duration::from_secs(60), "the server did not come up");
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
        let mut c = Command::new(backend_binary());
        c.args(args).env_clear().envs(std::env::vars().filter(|(k, _)| k == "PATH" || k == "HOME")).envs(self.env.iter().cloned()).stdin(Stdio::piped()).stdout(Stdio::piped()).stderr(Stdio::piped());
        let mut child = c.spawn().expect("spawn backend cli");
        child.stdin.take().unwrap().write_all(stdin.as_bytes()).unwrap();
        child.wait_with_output().unwrap()
    }

    /// Create a user with the real CLI and sign in through the API: the bearer token.
    pub async fn user(&self, email: &str, role: &str) -> String {
        let out = self.cli(&["create-user", "--email", email, "--role", role, "--password-stdin"], "e2e password 1\n");
        assert!(out.status.success(), "create-user: {}", String::from_utf8_lossy(&out.stderr));
        let r = self.call("POST", "/api/v1/auth/login", None, Some(serde_json::json!({"email": email, "password": "e2e password 1"})), &[]).await;
        assert_eq!(r.0, 200, "{}", r.1);
        r.1["token"].as_str().unwrap().to_string()
    }

    pub async fn call(&self, method: &str, path: &str, token: Option<&str>, body: Option<Value>, headers: &[(&str, &str)]) -> (u16, Value) {
        let mut r = self.http.request(reqwest::Method::from_bytes(method.as_bytes()).unwrap(), format!("{}{}", self.base, path));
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
                (status, serde_json::from_str(&text).unwrap_or(Value::String(text)))
            }
            Err(e) => (0, Value::String(e.to_string())),
        }
    }

    pub async fn pool(&self) -> sqlx::PgPool {
        backend::db::pool(&self.database_url, 4).unwrap()
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        self.kill();
    }
}
