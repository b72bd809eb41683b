//! Browser tests: the real app (fresh PostgreSQL database, port 0) driven by headless Chromium
//! through chromedriver. Screenshots of every page go to `<target>/screenshots/<name>.png`.
//! `a11y.rs` runs axe-core (vendored, no network) on every page and fails on any violation.
//!
//! Needs the Debian packages `chromium` and `chromium-driver` (`.ci/run` installs them). Without
//! them the tests fail, unless `PP_SKIP_BROWSER=1` is set. `PP_CHROMIUM` and `PP_CHROMEDRIVER`
//! choose other binaries.

mod a11y;
mod app;
mod nojs;
mod webdriver;

use std::path::PathBuf;
use std::time::Duration;

use app::{BrowserApp, Seed};

/// `Some((chromium, chromedriver))`, `None` when skipping; panics when missing and not skipping.
pub fn browser_binaries() -> Option<(PathBuf, PathBuf)> {
    // PP_CHROMIUM / PP_CHROMEDRIVER point at other binaries (an empty or wrong path counts as missing).
    let pick = |var: &str, name: &str, fallbacks: &[&str]| match std::env::var_os(var) {
        Some(p) => Some(PathBuf::from(p)).filter(|p| p.is_file()),
        None => webdriver::which(name, fallbacks),
    };
    let chromium = pick(
        "PP_CHROMIUM",
        "chromium",
        &["/usr/bin/chromium", "/usr/lib/chromium/chromium"],
    );
    let driver = pick(
        "PP_CHROMEDRIVER",
        "chromedriver",
        &["/usr/bin/chromedriver", "/usr/lib/chromium/chromedriver"],
    );
    match (chromium, driver) {
        (Some(c), Some(d)) => Some((c, d)),
        _ if std::env::var("PP_SKIP_BROWSER").is_ok_and(|v| v == "1") => {
            eprintln!("note: skipping the browser test: Chromium or chromedriver is missing and PP_SKIP_BROWSER=1");
            None
        }
        _ => panic!("the browser tests need headless Chromium and chromedriver: run `apt-get install chromium chromium-driver` (or set PP_SKIP_BROWSER=1 to skip them)"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn driver_signs_up_buys_a_pass_and_cancels_it() {
    let Some(bins) = browser_binaries() else {
        return;
    };
    let app = BrowserApp::start(&bins, Seed::DriverDay).await;
    let b = &app.browser;
    let hour = app.sale_hour;
    let start = hour.to_rfc3339();

    // Landing page and sign up.
    b.goto(&app.url("/")).await;
    app.shot("home").await;
    b.click_css("a.button[href='/signup']").await;
    assert!(b.current_url().await.ends_with("/signup"));
    app.check_labels().await;
    // A wrong password shows an inline error.
    b.type_into("#name", "Dana Driver").await;
    b.type_into("#email", "dana@example.org").await;
    b.type_into("#password", "short").await;
    b.click_css("#signup-submit").await;
    assert!(
        b.text_of("#form-error").await.contains("8 to 128"),
        "inline password error"
    );
    assert_eq!(
        b.attribute(&b.find("#password").await, "aria-invalid")
            .await
            .as_deref(),
        Some("true")
    );
    app.shot("signup-error").await;
    b.type_into("#password", "correct horse battery").await;
    b.click_css("#signup-submit").await;
    assert!(
        b.current_url().await.contains("/vehicles"),
        "after sign-up: {}",
        b.current_url().await
    );

    // Add a plate.
    app.check_labels().await;
    b.type_into("#plate", "ny-12 ab").await;
    b.type_into("#label", "Blue hatchback").await;
    b.click_css("#add-vehicle").await;
    assert!(b.text_of("#vehicle-list").await.contains("NY12AB"));
    app.shot("vehicles").await;

    // Top up $20.
    b.click_css("nav a[href='/wallet']").await;
    app.check_labels().await;
    b.click_css("button[name=preset][value='20']").await;
    assert_eq!(b.text_of("#wallet-balance").await, "$20.00");
    assert!(b.text_of(".flash").await.contains("topped up"));

    // The zone map, then a zone's day.
    b.click_css("nav a[href='/zones']").await;
    app.check_labels().await;
    assert_eq!(
        b.find_all("svg.zone-map rect.zone").await.len(),
        6,
        "six zones on the map"
    );
    app.shot("zones-map").await;
    app.shot_mobile("zones-map-mobile").await;
    // The map of the sale hour (the next day when the test runs just before midnight).
    b.goto(&app.url(&format!(
        "/zones?date={}&hour={}",
        app.tz().date_of(hour),
        app.tz().hour_of(hour)
    )))
    .await;
    assert!(
        b.text_of("details table").await.is_empty(),
        "the table is folded in <details>"
    );
    b.click_css("a.zone-link[href^='/zones/C2']").await;
    assert!(b.current_url().await.contains("/zones/C2"));
    app.check_labels().await;
    app.shot("zone-day").await;
    // Live availability: someone else buys this hour; the page refreshes the count in place.
    let cell = format!("tr[data-start='{start}'] .avail");
    let before = b.text_of(&cell).await;
    app.driver_buys("C2", hour).await;
    b.execute("return window.PriorityPass.refreshSlots()", vec![])
        .await;
    let after = b.text_of(&cell).await;
    assert_eq!(
        app::left(&after),
        app::left(&before) - 1,
        "live refresh: {before} then {after}"
    );
    b.click_here(&format!("input[name=start][value='{start}']"))
        .await;
    b.click_css("#get-quote").await;

    // The quote with its countdown.
    assert!(
        b.current_url().await.contains("/quotes/"),
        "quote page: {}",
        b.current_url().await
    );
    assert_eq!(b.text_of("#quote-price").await, "$3.50");
    assert!(b.text_of("#delay-with").await.contains("42 s/km"));
    assert!(b.text_of("#delay-without").await.contains("95 s/km"));
    let t0 = b.text_of("#countdown-value").await;
    tokio::time::sleep(Duration::from_millis(2200)).await;
    let t1 = b.text_of("#countdown-value").await;
    assert!(
        app::clock_secs(&t1) < app::clock_secs(&t0),
        "the countdown runs: {t0} then {t1}"
    );
    assert!(app::clock_secs(&t1) > 100, "about two minutes left: {t1}");
    app.shot("quote").await;
    app.shot_mobile("quote-mobile").await;
    // Buy with the keyboard only: the first Tab reaches the skip link, more Tabs reach Buy, Enter buys.
    b.execute(
        "document.activeElement && document.activeElement.blur(); window.scrollTo(0, 0)",
        vec![],
    )
    .await;
    b.press("\u{E004}").await;
    assert_eq!(
        b.execute("return document.activeElement.className", vec![])
            .await,
        serde_json::json!("skip"),
        "the skip link comes first"
    );
    let mut tabs = 1;
    while b.execute("return document.activeElement.id", vec![]).await != serde_json::json!("buy") {
        b.press("\u{E004}").await;
        tabs += 1;
        assert!(tabs < 40, "Buy is reachable with Tab");
    }
    b.mark_page().await;
    b.press("\u{E007}").await;
    b.wait_new_page("Enter on Buy").await;

    // The receipt.
    assert!(
        b.current_url().await.contains("/passes/"),
        "receipt: {}",
        b.current_url().await
    );
    assert_eq!(b.text_of("#receipt-amount").await, "$3.50");
    assert_eq!(b.text_of("#receipt-status").await, "Paid");
    app.shot("receipt").await;

    // My passes, cancel, refund.
    b.click_css("nav a[href='/passes']").await;
    let list = b.text_of("#pass-list").await;
    assert!(
        list.contains("C2") && list.contains("Upcoming") && list.contains("NY12AB"),
        "{list}"
    );
    app.shot("passes").await;
    b.click_css("button.cancel").await;
    let flash = b.text_of(".flash").await;
    assert!(flash.contains("$3.50 was refunded"), "{flash}");
    assert!(b
        .text_of("#pass-list")
        .await
        .contains("Cancelled, refunded"));
    app.shot("passes-cancelled").await;

    b.click_css("nav a[href='/wallet']").await;
    assert_eq!(b.text_of("#wallet-balance").await, "$20.00");
    let entries = b.text_of("#wallet-entries").await;
    assert!(
        entries.contains("Refund") && entries.contains("Purchase") && entries.contains("Top-up"),
        "{entries}"
    );
    app.shot("wallet").await;

    // The ledger agrees (one cancelled pass; the other buyer's pass stays).
    assert_eq!(
        app.count("SELECT count(*) FROM passes WHERE status = 'cancelled'")
            .await,
        1
    );
    assert_eq!(app.count("SELECT count(*) FROM passes").await, 2);

    // A quote that runs out: the countdown reaches zero, buying is disabled, a new quote is offered.
    b.goto(&app.url(&format!("/zones/C2?date={}", app.tz().date_of(hour))))
        .await;
    b.click_here(&format!("input[name=start][value='{start}']"))
        .await;
    b.click_css("#get-quote").await;
    let quote_url = b.current_url().await;
    app.state
        .clock
        .set(app.state.clock.now() + chrono::Duration::seconds(117))
        .unwrap();
    let t = std::time::Instant::now();
    b.goto(&quote_url).await;
    assert!(app::clock_secs(&b.text_of("#countdown-value").await) <= 3);
    while b
        .execute("return document.getElementById('buy').disabled", vec![])
        .await
        != serde_json::json!(true)
    {
        assert!(
            t.elapsed() < Duration::from_secs(15),
            "the countdown disables buying at zero"
        );
        tokio::time::sleep(Duration::from_millis(250)).await;
    }
    // The page said at most 3 s were left; buying is not disabled at once.
    assert!(
        t.elapsed() >= Duration::from_millis(1500),
        "not before the time is up: {:?}",
        t.elapsed()
    );
    assert!(b.text_of("#expired").await.contains("expired"));
    app.shot("quote-expired").await;
    app.state
        .clock
        .set(app.state.clock.now() + chrono::Duration::seconds(5))
        .unwrap();
    b.click_css("#requote").await;
    assert_ne!(b.current_url().await, quote_url, "a new quote");
    assert!(app::clock_secs(&b.text_of("#countdown-value").await) >= 110);

    // Sign out.
    b.click_css("form.signout button").await;
    assert!(b.current_url().await.contains("/login"));
    assert!(b.text_of(".flash").await.contains("signed out"));
    app.shot("login").await;
    app.finish().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn admin_sees_zones_sales_and_the_audit_log() {
    let Some(bins) = browser_binaries() else {
        return;
    };
    let app = BrowserApp::start(&bins, Seed::DriverDay).await;
    let b = &app.browser;
    app.create_user("ada@city.example", "admin").await;
    let day = app.tz().date_of(app.sale_hour);
    b.goto(&app.url(&format!("/admin?date={day}"))).await;
    assert!(
        b.current_url().await.contains("/login?next="),
        "admin pages need sign-in"
    );
    b.type_into("#email", "ada@city.example").await;
    b.type_into("#password", "correct horse battery").await;
    b.click_css("#login-submit").await;
    assert!(
        b.current_url().await.contains("/admin?date="),
        "{}",
        b.current_url().await
    );
    app.check_labels().await;
    assert_eq!(b.find_all("svg.zone-map rect.zone").await.len(), 6);
    assert!(b.text_of("#zones-table").await.contains("C2"));
    app.shot("admin-dashboard").await;

    // One zone's day: sales against capacity, one bar per slot.
    b.click_css("#zones-table a[href^='/admin/zones/C2']").await;
    let bars = b.find_all("#sales-chart rect.bar").await.len();
    assert_eq!(bars, app.tz().day_hours(day).len(), "one bar per hour");
    assert!(
        b.find_all("#forecast-chart polyline.line").await.len() == 3,
        "three forecast lines"
    );
    app.shot("admin-zone").await;

    // Add a zone with a bad grid row, then correctly.
    b.click_css("nav a[href='/admin']").await;
    b.type_into("#code", "D1").await;
    b.type_into("#name", "Docks").await;
    b.type_into("#grid_row", "x").await;
    b.type_into("#grid_col", "3").await;
    b.click_css("form.grid-form button[type=submit]").await;
    assert!(b.text_of("#form-error").await.contains("grid row"));
    b.type_into("#grid_row", "0").await;
    b.click_css("form.grid-form button[type=submit]").await;
    assert!(b.text_of(".flash").await.contains("Zone saved"));
    assert_eq!(b.find_all("svg.zone-map rect.zone").await.len(), 7);

    b.click_css("nav a[href='/admin/audit']").await;
    assert!(b.text_of("#audit-table").await.contains("zone.upsert"));
    app.shot("admin-audit").await;

    // A driver page refuses the admin; the finance page is open to admins.
    b.goto(&app.url("/wallet")).await;
    assert!(b.source().await.contains("This page is for drivers"));
    app.shot("error-403").await;
    b.goto(&app.url("/finance")).await;
    app.shot("finance").await;
    app.finish().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn admin_prices_a_day_publishes_opens_the_heatmap_and_downloads_payouts() {
    let Some(bins) = browser_binaries() else {
        return;
    };
    let app = BrowserApp::start(&bins, Seed::DriverDay).await;
    let b = &app.browser;
    let sale = app.sale_hour;
    // A real purchase in C2 at the sale hour, and two unregistered plates seen there.
    app.driver_buys("C2", sale).await;
    app.detect("C2", sale, &["AAA111", "BBB222"]).await;

    app.create_user("ada@city.example", "admin").await;
    app.sign_in("ada@city.example").await;

    // A policy for C1 (a wrong value first).
    b.goto(&app.url("/admin/zones/C1")).await;
    app.check_labels().await;
    b.type_into("#city_share", "1.5").await;
    b.click_css("#save-policy").await;
    assert!(
        b.text_of("#policy-error")
            .await
            .to_lowercase()
            .contains("city_share is between 0 and 1"),
        "policy error shown"
    );
    b.type_into("#city_share", "0.2").await;
    b.type_into("#target_gamma", "0.2").await;
    b.type_into("#tau", "0.8").await;
    // An express tier for C1: 5 % of the trips at bid weight 3.
    b.type_into("#express_share", "0.05").await;
    b.type_into("#express_weight", "3").await;
    b.click_css("#save-policy").await;
    assert!(b.text_of(".flash").await.contains("Policy saved"));
    assert_eq!(
        app.count("SELECT count(*) FROM zone_policies WHERE zone = 'C1' AND express_share = 0.05 AND express_weight = 3").await,
        1
    );

    // Price the day after the sale day (its slots are untouched by the seed).
    let day = app.tz().date_of(sale) + chrono::Duration::days(1);
    b.click_css("nav a[href='/admin/pricing']").await;
    app.check_labels().await;
    app.shot("admin-pricing").await;
    let t = std::time::Instant::now();
    b.execute(
        "document.getElementById('run-date').value = arguments[0]",
        vec![serde_json::json!(day.to_string())],
    )
    .await;
    b.click_css("#run-pricing").await;
    eprintln!("pricing run page after {:?}", t.elapsed());
    assert!(
        b.current_url().await.contains("/admin/pricing/"),
        "run page: {}",
        b.current_url().await
    );
    assert_eq!(b.text_of("#run-status").await, "draft");
    // One per hour of the local day (24, or 23 / 25 when the clocks change).
    let n = app.tz().day_hours(day).len();
    assert_eq!(
        b.find_all("#price-chart rect.bar").await.len(),
        n,
        "a price bar per hour"
    );
    assert_eq!(b.find_all("#run-table tbody tr").await.len(), n);
    let at8 = b.text_of("#run-table tbody tr:nth-child(9)").await;
    assert!(
        at8.contains("express"),
        "C1's 08:00 sells an express tier: {at8}"
    );
    assert_eq!(b.find_all("#road-chart polyline.line").await.len(), 2);
    app.check_labels().await;
    app.shot("admin-pricing-run").await;
    b.click_css("#publish").await;
    assert_eq!(b.text_of("#run-status").await, "published");
    assert!(b.text_of(".flash").await.contains("Published"));
    let (from, to) = app.tz().day_range(day);
    assert_eq!(
        app.count(&format!(
            "SELECT count(*) FROM slots WHERE status = 'published' AND start_at >= '{}' AND start_at < '{}'",
            from.to_rfc3339(),
            to.to_rfc3339()
        ))
        .await,
        n as i64 * 6
    );

    // The market of C1 at 08:00: demand curve and heatmap with the chosen point.
    b.click_css("#run-table tbody tr:nth-child(9) a.market-link")
        .await;
    assert!(
        b.current_url().await.contains("/admin/market/C1"),
        "{}",
        b.current_url().await
    );
    assert_eq!(b.find_all("#demand-chart polyline.line").await.len(), 1);
    assert_eq!(b.find_all("#demand-chart g.marker").await.len(), 1);
    assert!(b.find_all("#benefit-heatmap rect.cell").await.len() >= 4);
    assert_eq!(
        b.find_all("#benefit-heatmap rect.cell.chosen").await.len(),
        1,
        "the chosen point is marked"
    );
    assert_eq!(b.text_of("#chosen-point").await, "0.20 / 0.80");
    app.shot("admin-market").await;

    // Settle the sale hour after it ended, then the payout report and its CSV.
    app.state
        .clock
        .set(sale + chrono::Duration::hours(1) + chrono::Duration::minutes(5))
        .unwrap();
    b.goto(&app.url(&format!("/admin/zones/C2?date={}", app.tz().date_of(sale))))
        .await;
    b.execute(
        "var s = document.getElementById('settle-start'); s.value = arguments[0];",
        vec![serde_json::json!(sale.to_rfc3339())],
    )
    .await;
    b.click_css("#settle button[type=submit]").await;
    assert!(
        b.current_url().await.contains("/finance"),
        "{}",
        b.current_url().await
    );
    assert!(
        b.text_of("#payout-table").await.contains("$3.50"),
        "revenue of the settled hour"
    );
    assert!(b.text_of("#reconcile").await.contains("Reconciles"));
    app.check_labels().await;
    app.shot("finance-payouts").await;
    let csv = b
        .execute("var x = new XMLHttpRequest(); x.open('GET', document.getElementById('csv-download').getAttribute('href'), false); x.send(); return [x.status, x.getResponseHeader('content-type'), x.getResponseHeader('content-disposition'), x.responseText];", vec![])
        .await;
    assert_eq!(csv[0], 200);
    assert!(csv[1].as_str().unwrap().starts_with("text/csv"));
    assert!(csv[2].as_str().unwrap().contains("attachment"));
    let text = csv[3].as_str().unwrap();
    assert!(
        text.starts_with("zone,hour_start_utc,revenue_usd"),
        "{text}"
    );
    assert!(
        text.contains("C2,") && text.contains("3.50") && text.contains("TOTAL"),
        "{text}"
    );
    std::fs::write(app::screenshot_dir().join("payouts.csv"), text).unwrap();

    // The audit log has the run, the publish, the policy and the settlement.
    b.click_css("nav a[href='/admin/audit']").await;
    let audit = b.text_of("#audit-table").await;
    assert!(
        audit.contains("pricing.run")
            && audit.contains("pricing.publish")
            && audit.contains("policy.set"),
        "{audit}"
    );

    // Finance sees the payout pages only.
    b.click_css("form.signout button").await;
    app.create_user("fin@city.example", "finance").await;
    app.sign_in("fin@city.example").await;
    assert!(b.current_url().await.contains("/finance"));
    assert_eq!(b.find_all("nav a").await.len(), 1, "finance has one page");
    b.goto(&app.url("/admin/pricing")).await;
    assert!(b.source().await.contains("This page is for city admins"));
    app.finish().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn admin_simulates_two_zone_hours_and_sees_progress_results_and_box_plots() {
    let Some(bins) = browser_binaries() else {
        return;
    };
    let app = BrowserApp::start(&bins, Seed::DriverDay).await;
    let b = &app.browser;
    app.create_user("ada@city.example", "admin").await;
    app.sign_in("ada@city.example").await;
    b.goto(&app.url("/admin/simulation")).await;
    app.check_labels().await;
    // The day after the seeded one: the simulation prices it first.
    let day = app.tz().date_of(app.sale_hour) + chrono::Duration::days(1);
    b.execute(
        "document.getElementById('sim-date').value = arguments[0]",
        vec![serde_json::json!(day.to_string())],
    )
    .await;
    b.type_into("#sim-zones", "C1 C2").await;
    b.type_into("#sim-from", "8").await;
    b.type_into("#sim-to", "9").await;
    b.click_css("#sim-form button[type=submit]").await;
    assert!(
        b.text_of("#sim-run h2").await.contains(&day.to_string()),
        "the run is shown"
    );
    // The page refreshes itself while the run goes on; wait for the end.
    let mut status = String::new();
    for _ in 0..120 {
        status = b.text_of("#sim-run h2").await;
        if !status.ends_with("running") {
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(500)).await;
        b.goto(&b.current_url().await).await;
    }
    assert!(status.ends_with("done"), "{status}: {}", b.source().await);
    let summary = b.text_of("#sim-summary").await;
    assert!(summary.contains("Passes sold"), "{summary}");
    assert_eq!(
        b.find_all("#sim-zone-hours tbody tr").await.len(),
        2,
        "one row per zone-hour"
    );
    assert!(
        b.find_all("figure svg").await.len() >= 2,
        "box plots by urgency and by income"
    );
    let sold = app
        .count("SELECT count(*) FROM passes WHERE zone IN ('C1', 'C2')")
        .await;
    assert!(sold > 0, "the simulated drivers bought passes");
    app.check_labels().await;
    app.shot("admin-simulation").await;
    app.finish().await;
}
