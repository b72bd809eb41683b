//! The accessibility audit: axe-core (vendored, `axe.min.js`, see `axe-core.md`) run in the page
//! for WCAG 2.0 / 2.1 A and AA and axe's best practices, on every page of the app, signed out, as
//! a driver and as an admin.

use serde_json::{json, Value};

use crate::app::{BrowserApp, Seed};
use crate::webdriver::Browser;

/// axe-core 4.14.1, unchanged (MPL-2.0).
const AXE: &str = include_str!("axe.min.js");

/// The rule tags the audit runs.
pub const TAGS: [&str; 5] = ["wcag2a", "wcag2aa", "wcag21a", "wcag21aa", "best-practice"];

/// One rule that failed on a page, with the elements that fail it.
#[derive(Debug, Clone)]
pub struct Violation {
    pub page: String,
    pub id: String,
    pub impact: String,
    pub help: String,
    pub help_url: String,
    /// Each failing node: its CSS target (selectors joined by ` >> ` across frames / shadow roots)
    /// and axe's failure summary.
    pub nodes: Vec<(String, String)>,
}

impl std::fmt::Display for Violation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "{} [{}] {}: {} ({})",
            self.page, self.impact, self.id, self.help, self.help_url
        )?;
        for (target, summary) in &self.nodes {
            writeln!(f, "    at {target}")?;
            for line in summary.lines() {
                writeln!(f, "        {line}")?;
            }
        }
        Ok(())
    }
}

fn target_text(t: &Value) -> String {
    match t {
        Value::String(s) => s.clone(),
        Value::Array(a) => a.iter().map(target_text).collect::<Vec<_>>().join(" >> "),
        other => other.to_string(),
    }
}

/// Inject axe into the current page (once per document) and run it; the violations found,
/// labelled with `page` (a name for the report).
pub async fn audit(b: &Browser, page: &str) -> Vec<Violation> {
    let loaded = b
        .execute(
            &format!("if (!window.axe) {{ {AXE}\n}} return typeof window.axe === 'object' && window.axe.version;"),
            vec![],
        )
        .await;
    assert!(loaded.is_string(), "axe did not load on {page}: {loaded}");
    let r = b
        .execute_async(
            r#"var done = arguments[arguments.length - 1];
            window.axe.run(document, {runOnly: {type: 'tag', values: arguments[0]}, resultTypes: ['violations']})
              .then(function (r) {
                done({violations: r.violations.map(function (v) {
                  return {id: v.id, impact: v.impact, help: v.help, helpUrl: v.helpUrl,
                          nodes: v.nodes.map(function (n) { return {target: n.target, summary: n.failureSummary || ''}; })};
                })});
              })
              .catch(function (e) { done({error: String(e && e.stack || e)}); });"#,
            vec![json!(TAGS)],
            60_000,
        )
        .await;
    if let Some(e) = r.get("error") {
        panic!("axe.run failed on {page}: {e}");
    }
    r["violations"]
        .as_array()
        .unwrap_or_else(|| panic!("no violations array from axe on {page}: {r}"))
        .iter()
        .map(|v| Violation {
            page: page.to_string(),
            id: v["id"].as_str().unwrap_or("?").to_string(),
            impact: v["impact"].as_str().unwrap_or("?").to_string(),
            help: v["help"].as_str().unwrap_or("").to_string(),
            help_url: v["helpUrl"].as_str().unwrap_or("").to_string(),
            nodes: v["nodes"]
                .as_array()
                .map(|ns| {
                    ns.iter()
                        .map(|n| {
                            (
                                target_text(&n["target"]),
                                n["summary"].as_str().unwrap_or("").to_string(),
                            )
                        })
                        .collect()
                })
                .unwrap_or_default(),
        })
        .collect()
}

/// Audits pages one after another and keeps every violation for one report at the end.
struct Auditor<'a> {
    app: &'a BrowserApp,
    found: Vec<Violation>,
    pages: Vec<String>,
}

impl Auditor<'_> {
    /// Audit the page the browser is on, named `name` (with its path in the report).
    async fn here(&mut self, name: &str) {
        let url = self.app.browser.current_url().await;
        let path = url.strip_prefix(&self.app.base).unwrap_or(&url).to_string();
        let page = format!("{name} ({path})");
        let v = audit(&self.app.browser, &page).await;
        eprintln!("axe: {page}: {} violation(s)", v.len());
        self.found.extend(v);
        self.pages.push(page);
    }

    /// Go to `path`, then audit it.
    async fn visit(&mut self, name: &str, path: &str) {
        self.app.browser.goto(&self.app.url(path)).await;
        self.here(name).await;
    }

    fn assert_clean(&self) {
        if !self.found.is_empty() {
            let mut report = format!(
                "axe-core ({}) found {} violation(s) on {} audited page(s):\n\n",
                TAGS.join(", "),
                self.found.len(),
                self.pages.len()
            );
            for v in &self.found {
                report.push_str(&v.to_string());
                report.push('\n');
            }
            panic!("{report}");
        }
        eprintln!(
            "axe: no violation on {} pages: {}",
            self.pages.len(),
            self.pages.join(", ")
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn axe_finds_no_violation_on_any_page() {
    let Some(bins) = crate::browser_binaries() else {
        return;
    };
    let app = BrowserApp::start(&bins, Seed::DriverDay).await;
    let b = &app.browser;
    let sale = app.sale_hour;
    let day = app.tz().date_of(sale);
    let start = sale.to_rfc3339();
    let mut a = Auditor {
        app: &app,
        found: vec![],
        pages: vec![],
    };
    // Detections of unregistered plates in the sale hour (for the admin's plate and zone pages).
    app.detect("C2", sale, &["AAA111"]).await;

    // Signed out (the driver's pages send to sign-in, with `next`).
    a.visit("home, signed out", "/").await;
    a.visit("sign in", "/login").await;
    a.visit("sign up", "/signup").await;
    a.visit("zone map, signed out", "/zones").await;
    a.visit("zone day, signed out", &format!("/zones/C2?date={day}"))
        .await;
    // A form with an inline error.
    b.goto(&app.url("/signup")).await;
    b.type_into("#name", "Dana Driver").await;
    b.type_into("#email", "dana@example.org").await;
    b.type_into("#password", "short").await;
    b.click_css("#signup-submit").await;
    a.here("sign up with an error").await;

    // As a driver: sign up, a plate, a top-up, a quote and a pass.
    b.type_into("#password", "correct horse battery").await;
    b.click_css("#signup-submit").await;
    assert!(b.current_url().await.contains("/vehicles"));
    a.here("vehicles, empty").await;
    b.type_into("#plate", "NY12AB").await;
    b.click_css("#add-vehicle").await;
    a.here("vehicles").await;
    a.visit("wallet, empty", "/wallet").await;
    b.click_css("button[name=preset][value='20']").await;
    a.here("wallet, topped up").await;
    a.visit("zone map", "/zones").await;
    a.visit(
        "zone map of the sale hour",
        &format!("/zones?date={day}&hour={}", app.tz().hour_of(sale)),
    )
    .await;
    zone_map_works_with_the_keyboard(b).await;
    a.visit("zone day", &format!("/zones/C2?date={day}")).await;
    b.click_here(&format!("input[name=start][value='{start}']"))
        .await;
    b.click_css("#get-quote").await;
    assert!(b.current_url().await.contains("/quotes/"));
    a.here("quote").await;
    b.click_css("#buy").await;
    assert!(b.current_url().await.contains("/passes/"));
    a.here("receipt").await;
    a.visit("passes", "/passes").await;
    a.visit("wallet", "/wallet").await;
    a.visit(
        "statement",
        &format!("/wallet/statements/{}", day.format("%Y-%m")),
    )
    .await;
    // A route: zones picked with the checkboxes of the map's grid; a refusal naming the sold-out
    // zone (C5), then a quote of two zones, bought.
    let hour = app.tz().hour_of(sale);
    a.visit("route picker", &format!("/routes?date={day}&hour={hour}"))
        .await;
    b.click_here("#zone-C1").await;
    b.click_here("#zone-C5").await;
    b.click_css("#get-route-quote").await;
    assert!(b.text_of("#form-error").await.contains("C5"));
    a.here("route picker, a zone sold out").await;
    b.click_here("#zone-C5").await;
    b.click_here("#zone-C3").await;
    b.click_css("#get-route-quote").await;
    assert!(b.current_url().await.contains("/routes/quotes/"));
    a.here("route quote").await;
    b.click_css("#buy").await;
    assert!(b
        .text_of("#route-status")
        .await
        .starts_with("Bought: 2 passes"));
    a.here("route, bought").await;
    a.visit("not found", "/quotes/not-a-uuid").await;
    a.visit("a page for admins, as a driver", "/admin").await;
    b.click_css("form.signout button").await;

    // As an admin.
    app.create_user("ada@city.example", "admin").await;
    app.sign_in("ada@city.example").await;
    a.visit("admin dashboard", &format!("/admin?date={day}"))
        .await;
    a.visit("admin zone", &format!("/admin/zones/C2?date={day}"))
        .await;
    a.visit("pricing", "/admin/pricing").await;
    b.execute(
        "document.getElementById('run-date').value = arguments[0]",
        vec![json!((day + chrono::Duration::days(1)).to_string())],
    )
    .await;
    b.click_css("#run-pricing").await;
    assert!(b.current_url().await.contains("/admin/pricing/"));
    a.here("pricing run").await;
    b.click_css("#run-table tbody tr:nth-child(9) a.market-link")
        .await;
    assert!(b.current_url().await.contains("/admin/market/"));
    a.here("market").await;
    a.visit("pricing, with a run", "/admin/pricing").await;
    a.visit("simulation", "/admin/simulation").await;
    b.execute(
        "document.getElementById('sim-date').value = arguments[0]",
        vec![json!((day + chrono::Duration::days(2)).to_string())],
    )
    .await;
    b.type_into("#sim-zones", "C1").await;
    b.type_into("#sim-from", "8").await;
    b.type_into("#sim-to", "9").await;
    b.click_css("#sim-form button[type=submit]").await;
    let mut status = String::new();
    for _ in 0..120 {
        status = b.text_of("#sim-run h2").await;
        if !status.ends_with("running") {
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(500)).await;
        b.goto(&b.current_url().await).await;
    }
    assert!(status.ends_with("done"), "simulation: {status}");
    a.here("simulation, done").await;
    a.visit("audit log", "/admin/audit").await;
    a.visit("devices", "/admin/devices").await;
    b.type_into("#device-name", "Signal 7").await;
    b.click_here("#device-zones input[value='C2']").await;
    b.click_css("#create-device").await;
    a.here("devices, one created").await;
    app.shot("admin-devices").await;
    a.visit("grants", "/admin/grants").await;
    b.type_into("#grant-plate", "M15BUS").await;
    b.click_css("#create-grant").await;
    a.here("grants, a form with an error").await;
    b.execute(
        "document.getElementById('grant-kind').value = 'transit'",
        vec![],
    )
    .await;
    b.click_here("#grant-zones input[value='C2']").await;
    b.click_css("#create-grant").await;
    assert!(b.text_of("#grant-created").await.contains("M15BUS"));
    a.here("grants, one created").await;
    app.shot("admin-grants").await;
    a.visit("plates", "/admin/plates").await;
    a.visit("finance", "/finance").await;
    a.visit("a page for drivers, as an admin", "/wallet").await;

    a.assert_clean();
    app.finish().await;
}

/// The accessibility tree's (role, name) of the element matching `css` (Chromium's own computation).
async fn ax_role_and_name(b: &Browser, css: &str) -> (String, String) {
    let doc = b.cdp("DOM.getDocument", json!({"depth": 0})).await;
    let node = b
        .cdp(
            "DOM.querySelector",
            json!({"nodeId": doc["root"]["nodeId"], "selector": css}),
        )
        .await;
    let ax = b
        .cdp(
            "Accessibility.getPartialAXTree",
            json!({"nodeId": node["nodeId"], "fetchRelatives": false}),
        )
        .await;
    let n = &ax["nodes"][0];
    (
        n["role"]["value"].as_str().unwrap_or_default().to_string(),
        n["name"]["value"].as_str().unwrap_or_default().to_string(),
    )
}

/// On the zone map (the current page): the map is a named group, each zone a named link that Tab
/// reaches in order, and Enter follows the focused one.
async fn zone_map_works_with_the_keyboard(b: &Browser) {
    let (role, name) = ax_role_and_name(b, "svg.zone-map").await;
    assert_eq!(role, "group", "the map: {role} {name:?}");
    assert!(
        name.starts_with("Zones on "),
        "the map is named by its title: {name:?}"
    );
    let (role, name) = ax_role_and_name(b, "a.zone-link[href^='/zones/C2']").await;
    assert_eq!(role, "link");
    assert!(
        name.starts_with("C2 Old Town: $"),
        "the link's name: {name:?}"
    );
    b.execute(
        "document.activeElement && document.activeElement.blur(); window.scrollTo(0, 0)",
        vec![],
    )
    .await;
    let focused = || async {
        b.execute(
            "var e = document.activeElement; return e && e.matches('a.zone-link') ? e.getAttribute('href') : null",
            vec![],
        )
        .await
    };
    let mut tabs = 0;
    while focused().await.is_null() {
        b.press("\u{E004}").await;
        tabs += 1;
        assert!(tabs < 60, "Tab reaches the zone map's links");
    }
    let mut seen = vec![];
    for i in 1..=6 {
        let href = focused().await;
        let href = href.as_str().unwrap_or_default();
        assert!(
            href.starts_with(&format!("/zones/C{i}")),
            "Tab {i} on the map: {href}"
        );
        seen.push(href.to_string());
        if i < 6 {
            b.press("\u{E004}").await;
        }
    }
    b.mark_page().await;
    b.press("\u{E007}").await;
    b.wait_new_page("Enter on a zone link").await;
    assert!(
        b.current_url().await.contains(&seen[5]),
        "Enter follows the focused link: {} (focused {})",
        b.current_url().await,
        seen[5]
    );
}
