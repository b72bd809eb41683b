//! The browser tests' WebDriver session on `fantoccini`, and the chromedriver process that
//! serves it. [`Browser`] adds what the tests need on top: waiting for elements and for a new
//! page after a click, keys, scripts, Chrome DevTools commands and full-page screenshots.

use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use base64::Engine;
use fantoccini::actions::{InputSource, KeyAction, KeyActions};
use fantoccini::wd::{TimeoutConfiguration, WebDriverCompatibleCommand};
use fantoccini::{Client, Locator};
use serde_json::{json, Value};

pub use fantoccini::elements::Element;

/// Find an executable on PATH (or at one of `fallbacks`).
pub fn which(name: &str, fallbacks: &[&str]) -> Option<PathBuf> {
    if let Some(path) = std::env::var_os("PATH") {
        for dir in std::env::split_paths(&path) {
            let p = dir.join(name);
            if p.is_file() {
                return Some(p);
            }
        }
    }
    fallbacks.iter().map(PathBuf::from).find(|p| p.is_file())
}

/// A chromedriver child process on a free loopback port; stopped on drop.
pub struct ChromeDriver {
    child: Child,
    pub port: u16,
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

impl ChromeDriver {
    pub fn start(binary: &Path) -> Result<ChromeDriver, String> {
        let port = free_port();
        // A watchdog shell stops chromedriver when this test process dies without running drop.
        let script = format!(
            "\"$0\" --port={port} --allowed-ips=127.0.0.1 >/dev/null 2>&1 & c=$!; trap 'kill $c 2>/dev/null; exit 0' TERM INT; while kill -0 {pid} 2>/dev/null && kill -0 $c 2>/dev/null; do sleep 0.5; done; kill $c 2>/dev/null",
            pid = std::process::id()
        );
        let child = Command::new("sh")
            .arg("-c")
            .arg(script)
            .arg(binary)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .map_err(|e| format!("cannot start chromedriver: {e}"))?;
        let mut d = ChromeDriver { child, port };
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            if let Ok(body) = raw_http(port, "GET", "/status") {
                if body.contains("\"ready\":true") || body.contains("\"ready\": true") {
                    return Ok(d);
                }
            }
            if Instant::now() > deadline {
                d.stop();
                return Err("chromedriver did not become ready within 30 s".into());
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    pub fn url(&self) -> String {
        format!("http://127.0.0.1:{}", self.port)
    }

    fn stop(&mut self) {
        let _ = Command::new("kill")
            .arg("-TERM")
            .arg(self.child.id().to_string())
            .status();
        let deadline = Instant::now() + Duration::from_secs(5);
        while Instant::now() < deadline {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for ChromeDriver {
    fn drop(&mut self) {
        self.stop();
    }
}

/// A tiny blocking HTTP/1.1 request (used where async is not available: readiness and drop).
fn raw_http(port: u16, method: &str, path: &str) -> std::io::Result<String> {
    let mut s = TcpStream::connect(("127.0.0.1", port))?;
    s.set_read_timeout(Some(Duration::from_secs(10)))?;
    write!(s, "{method} {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Length: 0\r\nConnection: close\r\n\r\n")?;
    // Read the head, then exactly Content-Length bytes (chromedriver keeps connections open).
    let mut buf = Vec::new();
    let mut chunk = [0u8; 4096];
    loop {
        let n = s.read(&mut chunk)?;
        if n == 0 {
            break;
        }
        buf.extend_from_slice(&chunk[..n]);
        let text = String::from_utf8_lossy(&buf).to_string();
        if let Some(i) = text.find("\r\n\r\n") {
            let head = text[..i].to_ascii_lowercase();
            let len = head
                .lines()
                .find_map(|l| {
                    l.strip_prefix("content-length:")
                        .map(|v| v.trim().parse::<usize>().unwrap_or(0))
                })
                .unwrap_or(0);
            if buf.len() >= i + 4 + len {
                break;
            }
        }
    }
    Ok(String::from_utf8_lossy(&buf).to_string())
}

/// A browser session. `quit` ends it; drop ends it too (blocking) if a test panicked.
pub struct Browser {
    client: Client,
    port: u16,
    session: String,
    profile: PathBuf,
    open: bool,
}

/// A Chrome DevTools command, sent through chromedriver's `goog/cdp/execute` (not in the W3C
/// protocol, so fantoccini has no method for it).
#[derive(Debug)]
struct Cdp {
    cmd: String,
    params: Value,
}

impl WebDriverCompatibleCommand for Cdp {
    fn endpoint(
        &self,
        base: &url::Url,
        session: Option<&str>,
    ) -> Result<url::Url, url::ParseError> {
        base.join(&format!(
            "session/{}/goog/cdp/execute",
            session.unwrap_or_default()
        ))
    }

    fn method_and_body(&self, _: &url::Url) -> (axum::http::Method, Option<String>) {
        let body = json!({"cmd": self.cmd, "params": self.params});
        (axum::http::Method::POST, Some(body.to_string()))
    }
}

fn css(selector: &str) -> Locator<'_> {
    Locator::Css(selector)
}

impl Browser {
    pub async fn new(driver: &ChromeDriver, chromium: &Path) -> Result<Browser, String> {
        let profile =
            std::env::temp_dir().join(format!("pp-chromium-{}", uuid::Uuid::new_v4().simple()));
        std::fs::create_dir_all(&profile).map_err(|e| e.to_string())?;
        let args = vec![
            "--headless=new".to_string(),
            "--no-sandbox".into(),
            "--disable-gpu".into(),
            "--disable-dev-shm-usage".into(),
            "--disable-quic".into(),
            "--no-first-run".into(),
            "--disable-background-networking".into(),
            "--disable-component-update".into(),
            "--disable-sync".into(),
            "--disable-extensions".into(),
            "--hide-scrollbars".into(),
            "--force-device-scale-factor=1".into(),
            format!("--user-data-dir={}", profile.display()),
            "--window-size=1280,900".into(),
        ];
        let caps = json!({
            "browserName": "chrome",
            "pageLoadStrategy": "normal",
            "goog:chromeOptions": {"binary": chromium.to_string_lossy(), "args": args}
        });
        let Value::Object(caps) = caps else {
            unreachable!()
        };
        let client = fantoccini::ClientBuilder::new(
            hyper_util::client::legacy::connect::HttpConnector::new(),
        )
        .capabilities(caps)
        .connect(&driver.url())
        .await
        .map_err(|e| format!("no session: {e}"))?;
        let session = client
            .session_id()
            .await
            .map_err(|e| e.to_string())?
            .ok_or("no session id")?;
        Ok(Browser {
            client,
            port: driver.port,
            session,
            profile,
            open: true,
        })
    }

    pub async fn goto(&self, url: &str) {
        self.client
            .goto(url)
            .await
            .unwrap_or_else(|e| panic!("goto {url}: {e}"));
    }

    pub async fn current_url(&self) -> String {
        self.client
            .current_url()
            .await
            .map(|u| u.to_string())
            .unwrap_or_default()
    }

    pub async fn source(&self) -> String {
        self.client.source().await.expect("page source")
    }

    /// Find one element by CSS selector, waiting up to 10 s for it to appear.
    pub async fn find(&self, selector: &str) -> Element {
        match self
            .client
            .wait()
            .at_most(Duration::from_secs(10))
            .every(Duration::from_millis(100))
            .for_element(css(selector))
            .await
        {
            Ok(e) => e,
            Err(e) => panic!(
                "no element {selector:?} on {}: {e}",
                self.current_url().await
            ),
        }
    }

    pub async fn find_all(&self, selector: &str) -> Vec<Element> {
        self.client
            .find_all(css(selector))
            .await
            .unwrap_or_else(|e| panic!("find_all {selector:?}: {e}"))
    }

    pub async fn click(&self, e: &Element) {
        e.click().await.unwrap_or_else(|err| panic!("click: {err}"));
    }

    /// Click the element matching `css` and wait until the page it leads to has loaded (the old
    /// document is marked first, so a click that has not navigated yet is not mistaken for done).
    pub async fn click_css(&self, selector: &str) {
        let e = self.find(selector).await;
        self.mark_page().await;
        self.click(&e).await;
        self.wait_new_page(&format!("clicking {selector:?}")).await;
    }

    /// Press one key (a WebDriver key code such as `\u{E004}` Tab or `\u{E007}` Enter) on the focused element.
    pub async fn press(&self, key: &str) {
        let value = key.chars().next().expect("a key");
        let keys = KeyActions::new("keyboard".into())
            .then(KeyAction::Down { value })
            .then(KeyAction::Up { value });
        self.client
            .perform_actions(keys)
            .await
            .unwrap_or_else(|e| panic!("press {key:?}: {e}"));
    }

    /// Mark the current document so that [`Browser::wait_new_page`] can tell when it was replaced.
    pub async fn mark_page(&self) {
        self.execute("window.__ppOldPage = true", vec![]).await;
    }

    /// Wait until a new document (after [`Browser::mark_page`]) has loaded.
    pub async fn wait_new_page(&self, what: &str) {
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            let v = self
                .client
                .execute(
                    "return [window.__ppOldPage === true, document.readyState]",
                    vec![],
                )
                .await;
            if let Ok(v) = v {
                if v[0] == json!(false) && v[1] == json!("complete") {
                    return;
                }
            }
            if Instant::now() > deadline {
                panic!(
                    "{what} did not lead to a new page within 30 s (at {})",
                    self.current_url().await
                );
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    /// Click without waiting for a navigation (radio buttons, JS-only controls).
    pub async fn click_here(&self, selector: &str) {
        let e = self.find(selector).await;
        self.click(&e).await;
    }

    pub async fn clear(&self, e: &Element) {
        e.clear().await.unwrap_or_else(|err| panic!("clear: {err}"));
    }

    pub async fn type_into(&self, selector: &str, text: &str) {
        let e = self.find(selector).await;
        self.clear(&e).await;
        e.send_keys(text)
            .await
            .unwrap_or_else(|err| panic!("type into {selector:?}: {err}"));
    }

    pub async fn text(&self, e: &Element) -> String {
        e.text().await.unwrap_or_else(|err| panic!("text: {err}"))
    }

    pub async fn text_of(&self, selector: &str) -> String {
        let e = self.find(selector).await;
        self.text(&e).await
    }

    pub async fn attribute(&self, e: &Element, name: &str) -> Option<String> {
        e.attr(name)
            .await
            .unwrap_or_else(|err| panic!("attribute {name}: {err}"))
    }

    pub async fn execute(&self, script: &str, args: Vec<Value>) -> Value {
        self.client
            .execute(script, args)
            .await
            .unwrap_or_else(|e| panic!("script failed: {e}"))
    }

    /// Run an asynchronous script (`execute/async`): it gets `args`, then a callback as its last
    /// argument, and the value passed to the callback is returned. `timeout_ms` is the session's
    /// script timeout for it.
    pub async fn execute_async(&self, script: &str, args: Vec<Value>, timeout_ms: u64) -> Value {
        self.client
            .update_timeouts(TimeoutConfiguration::new(
                Some(Duration::from_millis(timeout_ms)),
                None,
                None,
            ))
            .await
            .expect("script timeout");
        self.client
            .execute_async(script, args)
            .await
            .unwrap_or_else(|e| panic!("async script failed: {e}"))
    }

    /// A Chrome DevTools command (chromedriver's `goog/cdp/execute`).
    pub async fn cdp(&self, cmd: &str, params: Value) -> Value {
        self.client
            .issue_cmd(Cdp {
                cmd: cmd.to_string(),
                params,
            })
            .await
            .unwrap_or_else(|e| panic!("cdp {cmd}: {e}"))
    }

    /// A PNG of the whole page laid out `width` CSS pixels wide (phone widths use mobile emulation).
    pub async fn screenshot(&self, path: &Path, width: u32) {
        self.cdp(
            "Emulation.setDeviceMetricsOverride",
            json!({"width": width, "height": 900, "deviceScaleFactor": 1, "mobile": width < 600}),
        )
        .await;
        tokio::time::sleep(Duration::from_millis(200)).await;
        let h = self.execute("return Math.ceil(Math.max(document.documentElement.scrollHeight, document.body.scrollHeight))", vec![]).await.as_u64().unwrap_or(900).clamp(300, 8000);
        let shot = self.cdp("Page.captureScreenshot", json!({"format": "png", "captureBeyondViewport": true, "clip": {"x": 0, "y": 0, "width": width, "height": h, "scale": 1}})).await;
        let png = base64::engine::general_purpose::STANDARD
            .decode(shot["data"].as_str().unwrap_or_default())
            .expect("base64 png");
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).unwrap();
        }
        std::fs::write(path, png).unwrap();
        self.cdp("Emulation.clearDeviceMetricsOverride", json!({}))
            .await;
    }

    pub async fn quit(mut self) {
        self.open = false;
        let _ = self.client.clone().close().await;
        let _ = std::fs::remove_dir_all(&self.profile);
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        if self.open {
            // A test panicked: end the session without the async runtime.
            let _ = raw_http(self.port, "DELETE", &format!("/session/{}", self.session));
            let _ = std::fs::remove_dir_all(&self.profile);
        }
    }
}
