//! The pages without a browser and without JavaScript: plain form posts with a cookie jar, the
//! CSRF rule, idempotent double submits, redirects to sign-in, error pages and headers.

use crate::app::{spawn_seeded, Seed};

/// The value of the first hidden input named `name` in a page.
fn hidden(html: &str, name: &str) -> String {
    let key = format!(r#"name="{name}" value=""#);
    let i = html
        .find(&key)
        .unwrap_or_else(|| panic!("no hidden {name} in page"))
        + key.len();
    html[i..i + html[i..].find('"').unwrap()].to_string()
}

struct Page {
    status: u16,
    url: String,
    html: String,
    headers: reqwest::header::HeaderMap,
}

async fn send(r: reqwest::RequestBuilder) -> Page {
    let resp = r.send().await.unwrap();
    let status = resp.status().as_u16();
    let url = resp.url().to_string();
    let headers = resp.headers().clone();
    Page {
        status,
        url,
        html: resp.text().await.unwrap(),
        headers,
    }
}

#[tokio::test]
async fn the_purchase_flow_works_without_javascript_and_a_double_submit_charges_once() {
    let (state, base, sale) = spawn_seeded(Seed::DriverDay).await;
    let web = reqwest::Client::builder()
        .cookie_store(true)
        .build()
        .unwrap();
    let u = |p: &str| format!("{base}{p}");

    // Signed out: pages redirect to sign-in and come back after it.
    let p = send(web.get(u("/passes"))).await;
    assert!(p.url.ends_with("/login?next=%2Fpasses"), "{}", p.url);
    let p = send(web.get(u("/"))).await;
    assert_eq!(p.status, 200);
    assert!(p.headers["content-security-policy"]
        .to_str()
        .unwrap()
        .contains("script-src 'self'"));
    assert_eq!(
        p.html.matches("<script").count(),
        1,
        "one script, ours, external"
    );
    assert!(p
        .html
        .contains(r#"<script src="/static/app.js" defer></script>"#));

    // Sign up with a form post; a cross-site post is refused.
    let form = [
        ("name", "Nora Nojs"),
        ("email", "nora@example.org"),
        ("password", "correct horse battery"),
    ];
    let p = send(
        web.post(u("/signup"))
            .header("sec-fetch-site", "cross-site")
            .form(&form),
    )
    .await;
    assert_eq!(p.status, 403);
    let p = send(web.post(u("/signup")).form(&form)).await;
    assert!(p.url.ends_with("/vehicles?msg=welcome"), "{}", p.url);
    let csrf = hidden(&p.html, "csrf_token");

    // Without the CSRF token (and no same-origin header) a signed-in post is refused.
    let p = send(web.post(u("/vehicles")).form(&[("plate", "NO-JS 1")])).await;
    assert_eq!(p.status, 403);
    assert!(p.html.contains("Form expired"));
    let p = send(
        web.post(u("/vehicles"))
            .form(&[("csrf_token", "wrong"), ("plate", "NOJS1")]),
    )
    .await;
    assert_eq!(p.status, 403);
    let p = send(
        web.post(u("/vehicles"))
            .form(&[("csrf_token", csrf.as_str()), ("plate", "x")]),
    )
    .await;
    assert_eq!(p.status, 422);
    assert!(
        p.html.contains(r#"role="alert""#) && p.html.contains("aria-invalid"),
        "inline error"
    );
    let p = send(
        web.post(u("/vehicles"))
            .form(&[("csrf_token", csrf.as_str()), ("plate", "NO-JS 1")]),
    )
    .await;
    assert!(p.html.contains("NOJS1"));
    // Browsers that say same-origin need no token.
    let p = send(
        web.post(u("/wallet/top-up"))
            .header("sec-fetch-site", "same-origin")
            .form(&[("preset", "20")]),
    )
    .await;
    assert!(p.url.ends_with("/wallet?msg=topped-up"), "{}", p.url);
    assert!(p.html.contains("$20.00"));
    let p = send(
        web.post(u("/wallet/top-up"))
            .form(&[("csrf_token", csrf.as_str()), ("amount", "abc")]),
    )
    .await;
    assert_eq!(p.status, 422);

    // Quote, then buy twice with the same form (a double submit): one pass, one charge.
    let vehicle: uuid::Uuid = sqlx::query_scalar("SELECT id FROM vehicles WHERE plate = 'NOJS1'")
        .fetch_one(&state.pool)
        .await
        .unwrap();
    let p = send(web.post(u("/quotes")).form(&[
        ("csrf_token", csrf.as_str()),
        ("zone", "C2"),
        ("start", &sale.to_rfc3339()),
        ("vehicle_id", &vehicle.to_string()),
    ]))
    .await;
    assert!(p.url.contains("/quotes/"), "{} {}", p.status, p.url);
    assert!(p.html.contains("Price held for"));
    let key = hidden(&p.html, "idempotency_key");
    let buy_url = format!("{}/buy", p.url);
    let first = send(web.post(&buy_url).form(&[
        ("csrf_token", csrf.as_str()),
        ("idempotency_key", key.as_str()),
    ]))
    .await;
    let second = send(web.post(&buy_url).form(&[
        ("csrf_token", csrf.as_str()),
        ("idempotency_key", key.as_str()),
    ]))
    .await;
    assert!(
        first.url.contains("/passes/") && first.url.ends_with("?msg=bought"),
        "{}",
        first.url
    );
    assert_eq!(
        first.url, second.url,
        "the replay lands on the same receipt"
    );
    assert!(first.html.contains("$3.50"));
    let passes: i64 = sqlx::query_scalar("SELECT count(*) FROM passes")
        .fetch_one(&state.pool)
        .await
        .unwrap();
    assert_eq!(passes, 1);
    let balance: i64 = sqlx::query_scalar("SELECT balance FROM accounts WHERE user_id = (SELECT id FROM users WHERE email = 'nora@example.org')").fetch_one(&state.pool).await.unwrap();
    assert_eq!(balance, 2000 - 350);

    // A sold-out hour shows an inline error on the zone page.
    let p = send(web.post(u("/quotes")).form(&[
        ("csrf_token", csrf.as_str()),
        ("zone", "C5"),
        ("start", &sale.to_rfc3339()),
        ("vehicle_id", &vehicle.to_string()),
    ]))
    .await;
    assert_eq!(p.status, 409);
    assert!(p.html.contains("sold out"), "sold out message");

    // Cancel from My passes; the refund shows.
    let pass_id = first
        .url
        .split("/passes/")
        .nth(1)
        .unwrap()
        .split('?')
        .next()
        .unwrap()
        .to_string();
    let p = send(
        web.post(u(&format!("/passes/{pass_id}/cancel")))
            .form(&[("csrf_token", csrf.as_str())]),
    )
    .await;
    assert!(p.html.contains("$3.50 was refunded"), "{}", p.url);
    let p = send(
        web.post(u(&format!("/passes/{pass_id}/cancel")))
            .form(&[("csrf_token", csrf.as_str())]),
    )
    .await;
    assert_eq!(p.status, 409, "cancelling twice is refused");

    // Friendly HTML errors.
    let p = send(web.get(u("/quotes/not-a-uuid"))).await;
    assert_eq!(p.status, 404);
    assert!(p.headers["content-type"]
        .to_str()
        .unwrap()
        .starts_with("text/html"));
    let p = send(web.get(u("/admin"))).await;
    assert_eq!(p.status, 403);
    assert!(p.html.contains("This page is for city admins"));
    let p = send(web.get(u("/static/app.css"))).await;
    assert_eq!(p.status, 200);
    assert!(p.headers["content-type"]
        .to_str()
        .unwrap()
        .starts_with("text/css"));
    assert_eq!(send(web.get(u("/static/nope.js"))).await.status, 404);

    // Sign out and in again (the next parameter is kept, foreign targets are not).
    let p = send(
        web.post(u("/logout"))
            .form(&[("csrf_token", csrf.as_str())]),
    )
    .await;
    assert!(p.url.ends_with("/login?msg=signed-out"));
    let p = send(web.post(u("/login")).form(&[
        ("email", "nora@example.org"),
        ("password", "wrong password"),
        ("next", "/wallet"),
    ]))
    .await;
    assert_eq!(p.status, 401);
    assert!(p.html.contains("Email or password is wrong"));
    let p = send(web.post(u("/login")).form(&[
        ("email", "nora@example.org"),
        ("password", "correct horse battery"),
        ("next", "//evil.example/"),
    ]))
    .await;
    assert!(p.url.ends_with("/zones"), "{}", p.url);
    let p = send(
        web.post(u("/logout"))
            .header("sec-fetch-site", "same-origin"),
    )
    .await;
    assert!(p.url.ends_with("/login?msg=signed-out"));
    let p = send(web.post(u("/login")).form(&[
        ("email", "nora@example.org"),
        ("password", "correct horse battery"),
        ("next", "/wallet"),
    ]))
    .await;
    assert!(p.url.ends_with("/wallet"), "{}", p.url);
    assert!(p.html.contains("Refund"));
}
