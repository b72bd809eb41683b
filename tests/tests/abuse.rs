//! Abuse against the real binary over HTTP: role escalation, other drivers' ids, session
//! fixation, CSRF, login brute force, proptest fuzzing of every JSON body, and schemathesis.

use e2e::*;
use serde_json::{json, Value};

fn assert_problem(st: u16, b: &Value, want: u16, what: &str) {
    assert_eq!(st, want, "{what}: {b}");
    assert!(is_problem(want, b), "{what}: not a problem body: {b}");
}

async fn count(s: &Server, sql: &str) -> i64 {
    let pool = s.pool().await;
    let n: i64 = sqlx::query_scalar(sql).fetch_one(&pool).await.unwrap();
    pool.close().await;
    n
}

/// Every admin, driver and controller route with a body that would be valid for its owner.
fn routes(start: &str, some_id: &str) -> Vec<(&'static str, String, Option<Value>, &'static str)> {
    let day = &start[..10];
    vec![
        (
            "PUT",
            "/api/v1/admin/zones/EVIL".into(),
            Some(json!({"name": "x", "grid_row": 3, "grid_col": 3})),
            "admin",
        ),
        (
            "PUT",
            format!("/api/v1/admin/zones/AZ/slots/{start}"),
            Some(json!({"price_cents": 1, "capacity": 999, "tau": 0.5, "status": "published"})),
            "admin",
        ),
        (
            "POST",
            "/api/v1/admin/devices".into(),
            Some(json!({"name": "rogue", "zones": ["AZ"]})),
            "admin",
        ),
        (
            "PUT",
            "/api/v1/admin/zones/AZ/policy".into(),
            Some(
                json!({"scenario": 2, "tau": 0.8, "target_gamma": 0.2, "city_share": 0.1, "peak_flow_veh_h": 250}),
            ),
            "admin",
        ),
        ("GET", "/api/v1/admin/zones/AZ/policy".into(), None, "admin"),
        (
            "GET",
            format!("/api/v1/admin/zones/AZ/market?start={start}"),
            None,
            "admin",
        ),
        (
            "POST",
            "/api/v1/admin/pricing-runs".into(),
            Some(json!({"date": day})),
            "admin",
        ),
        ("GET", "/api/v1/admin/pricing-runs".into(), None, "admin"),
        (
            "GET",
            format!("/api/v1/admin/pricing-runs/{some_id}"),
            None,
            "admin",
        ),
        (
            "POST",
            format!("/api/v1/admin/pricing-runs/{some_id}/publish"),
            Some(json!({})),
            "admin",
        ),
        (
            "POST",
            "/api/v1/admin/settlements".into(),
            Some(json!({"zone": "AZ", "start": start})),
            "admin",
        ),
        (
            "GET",
            format!("/api/v1/admin/reports/payouts?from={day}&to={day}"),
            None,
            "finance",
        ),
        (
            "POST",
            "/api/v1/admin/simulations".into(),
            Some(json!({"date": day, "zones": ["AZ"], "from_hour": 8, "to_hour": 9})),
            "admin",
        ),
        (
            "GET",
            format!("/api/v1/admin/simulations/{some_id}"),
            None,
            "admin",
        ),
        (
            "POST",
            format!("/api/v1/admin/simulations/{some_id}/cancel"),
            Some(json!({})),
            "admin",
        ),
        ("GET", "/api/v1/admin/audit".into(), None, "admin"),
        (
            "POST",
            "/api/v1/admin/clock".into(),
            Some(json!({"now": "2099-01-01T00:00:00Z"})),
            "admin",
        ),
        (
            "POST",
            "/api/v1/vehicles".into(),
            Some(json!({"plate": "ROGUE1"})),
            "driver",
        ),
        ("GET", "/api/v1/vehicles".into(), None, "driver"),
        (
            "DELETE",
            format!("/api/v1/vehicles/{some_id}"),
            None,
            "driver",
        ),
        (
            "POST",
            "/api/v1/quotes".into(),
            Some(json!({"zone": "AZ", "start": start, "vehicle_id": some_id})),
            "driver",
        ),
        ("GET", "/api/v1/passes".into(), None, "driver"),
        (
            "POST",
            format!("/api/v1/passes/{some_id}/cancel"),
            Some(json!({})),
            "driver",
        ),
        ("GET", "/api/v1/wallet".into(), None, "driver"),
        (
            "POST",
            "/api/v1/wallet/top-ups".into(),
            Some(json!({"amount_cents": 100})),
            "driver",
        ),
        (
            "GET",
            format!("/api/v1/wallet/top-ups/{some_id}"),
            None,
            "driver",
        ),
        ("GET", "/api/v1/admin/devices".into(), None, "admin"),
        (
            "POST",
            "/api/v1/admin/grants".into(),
            Some(json!({"plate": "EVIL1", "kind": "emergency"})),
            "admin",
        ),
        ("GET", "/api/v1/admin/grants".into(), None, "admin"),
        (
            "DELETE",
            format!("/api/v1/admin/grants/{some_id}"),
            None,
            "admin",
        ),
        (
            "DELETE",
            format!("/api/v1/admin/devices/{some_id}"),
            None,
            "admin",
        ),
        (
            "POST",
            format!("/api/v1/admin/vehicles/{some_id}/verify"),
            Some(json!({})),
            "admin",
        ),
        (
            "GET",
            "/api/v1/controller/entitlements?zone=AZ&at=2026-01-01T00:00:00Z".into(),
            None,
            "device",
        ),
        (
            "POST",
            "/api/v1/controller/detections".into(),
            Some(json!({"detections": [{"plate": "ROGUE1", "zone": "AZ", "seen_at": start}]})),
            "device",
        ),
    ]
}

#[tokio::test]
async fn role_escalation_and_other_drivers_ids_are_refused_over_http() {
    let s = Server::start(&[("PP_WORKER", "0")]).await;
    let admin = s.user("admin@abuse.example", "admin").await;
    let finance = s.user("finance@abuse.example", "finance").await;
    let slots = s.market(&admin, &["AZ"], 2, 5, 100).await;
    let start = slots[0].1.clone();
    let (_, d) = s
        .call(
            "POST",
            "/api/v1/admin/devices",
            Some(&admin),
            Some(json!({"name": "signal", "zones": ["AZ"]})),
            &[],
        )
        .await;
    let device = d["token"].as_str().unwrap().to_string();
    let alice = s.driver("alice", 1, 1000).await;
    let bob = s.driver("bob", 1, 1000).await;
    let some_id = uuid::Uuid::new_v4().to_string();

    let audit_before = count(&s, "SELECT count(*) FROM audit_log").await;
    let zones_before = count(&s, "SELECT count(*) FROM zones").await;
    let devices_before = count(&s, "SELECT count(*) FROM devices").await;
    let mut refused = 0;
    for (method, path, body, owner) in routes(&start, &some_id) {
        // (credential, its name, whether it may use the route)
        let creds: Vec<(Option<&str>, &str, bool)> = vec![
            (None, "anonymous", false),
            (Some(alice.token.as_str()), "driver", owner == "driver"),
            (Some(finance.as_str()), "finance", owner == "finance"),
            (
                Some(admin.as_str()),
                "admin",
                owner == "admin" || owner == "finance",
            ),
            (Some(device.as_str()), "device", owner == "device"),
            (
                Some("pps_forged_session_token_000000000000000000000"),
                "forged session",
                false,
            ),
            (
                Some("ppd_forged_device_token_0000000000000000000000"),
                "forged device",
                false,
            ),
        ];
        for (tok, who, allowed) in creds {
            if allowed {
                continue;
            }
            let (st, b) = s
                .call(
                    method,
                    &path,
                    tok,
                    body.clone(),
                    &[("Idempotency-Key", "k1")],
                )
                .await;
            let want = match (who, owner == "device") {
                ("anonymous", _) | ("forged session", false) | ("forged device", true) => 401,
                _ => 403,
            };
            assert_problem(st, &b, want, &format!("{who} on {method} {path}"));
            refused += 1;
        }
    }
    // Nothing changed.
    assert_eq!(
        count(&s, "SELECT count(*) FROM audit_log").await,
        audit_before
    );
    assert_eq!(count(&s, "SELECT count(*) FROM zones").await, zones_before);
    assert_eq!(
        count(&s, "SELECT count(*) FROM devices").await,
        devices_before
    );
    assert_eq!(
        count(&s, "SELECT count(*) FROM vehicles WHERE plate = 'ROGUE1'").await,
        0
    );
    assert_eq!(count(&s, "SELECT count(*) FROM grants").await, 0);

    // One driver's ids in another's requests.
    let (st, aq) = s
        .call(
            "POST",
            "/api/v1/quotes",
            Some(&alice.token),
            Some(json!({"zone": "AZ", "start": start, "vehicle_id": alice.vehicles[0]})),
            &[],
        )
        .await;
    assert_eq!(st, 201, "{aq}");
    let aq_id = aq["id"].as_str().unwrap();
    let (st, b) = s
        .call(
            "POST",
            "/api/v1/quotes",
            Some(&bob.token),
            Some(json!({"zone": "AZ", "start": start, "vehicle_id": alice.vehicles[0]})),
            &[],
        )
        .await;
    assert_problem(st, &b, 422, "bob quotes for alice's car");
    let (st, b) = s
        .call(
            "POST",
            "/api/v1/passes",
            Some(&bob.token),
            Some(json!({"quote_id": aq_id})),
            &[("Idempotency-Key", "shared-key")],
        )
        .await;
    assert_problem(st, &b, 404, "bob buys alice's quote");
    let (st, ap) = s
        .call(
            "POST",
            "/api/v1/passes",
            Some(&alice.token),
            Some(json!({"quote_id": aq_id})),
            &[("Idempotency-Key", "shared-key")],
        )
        .await;
    assert_eq!(st, 201, "{ap}");
    let ap_id = ap["id"].as_str().unwrap().to_string();
    // Bob using the same Idempotency-Key as Alice gets his own purchase, never her response.
    let (st, bq) = s
        .call(
            "POST",
            "/api/v1/quotes",
            Some(&bob.token),
            Some(json!({"zone": "AZ", "start": start, "vehicle_id": bob.vehicles[0]})),
            &[],
        )
        .await;
    assert_eq!(st, 201, "{bq}");
    let (st, bp) = s
        .call(
            "POST",
            "/api/v1/passes",
            Some(&bob.token),
            Some(json!({"quote_id": bq["id"]})),
            &[("Idempotency-Key", "shared-key")],
        )
        .await;
    assert_eq!(st, 201, "{bp}");
    assert_ne!(bp["id"], ap["id"]);
    let (st, b) = s
        .call(
            "POST",
            &format!("/api/v1/passes/{ap_id}/cancel"),
            Some(&bob.token),
            Some(json!({})),
            &[],
        )
        .await;
    assert_problem(st, &b, 404, "bob cancels alice's pass");
    let (st, b) = s
        .call(
            "DELETE",
            &format!("/api/v1/vehicles/{}", alice.vehicles[0]),
            Some(&bob.token),
            None,
            &[],
        )
        .await;
    assert_problem(st, &b, 404, "bob removes alice's car");
    let (_, bob_passes) = s
        .call("GET", "/api/v1/passes", Some(&bob.token), None, &[])
        .await;
    assert!(
        bob_passes
            .as_array()
            .unwrap()
            .iter()
            .all(|p| p["id"] != ap["id"]),
        "{bob_passes}"
    );
    // The page of Alice's pass is not Bob's to see.
    let r = s
        .http
        .get(format!("{}/passes/{ap_id}", s.base))
        .header("cookie", format!("pp_session={}", bob.token))
        .send()
        .await
        .unwrap();
    let page_status = r.status().as_u16();
    let page = r.text().await.unwrap();
    assert!(
        !page.contains(ap["plate"].as_str().unwrap()),
        "bob sees alice's receipt ({page_status})"
    );
    let (_, alice_wallet) = s
        .call("GET", "/api/v1/wallet", Some(&alice.token), None, &[])
        .await;
    assert_eq!(
        alice_wallet["balance_cents"], 900,
        "alice paid once and nothing else touched her wallet"
    );
    let (_, alice_passes) = s
        .call("GET", "/api/v1/passes", Some(&alice.token), None, &[])
        .await;
    assert_eq!(alice_passes.as_array().unwrap().len(), 1);
    assert_eq!(alice_passes[0]["status"], "active");
    let nroutes = routes(&start, &some_id).len();
    println!("reliability|abuse.roles|{refused} escalation attempts refused (7 credentials x {nroutes} routes, each 401/403 with a problem body, nothing changed); 6 cross-driver id attempts refused (422/404), idempotency keys isolated per user");
}

async fn balance(s: &Server, token: &str) -> i64 {
    s.call("GET", "/api/v1/wallet", Some(token), None, &[])
        .await
        .1["balance_cents"]
        .as_i64()
        .unwrap()
}

fn set_cookie_token(h: &reqwest::header::HeaderMap) -> Option<String> {
    h.get_all("set-cookie")
        .iter()
        .filter_map(|v| v.to_str().ok())
        .find_map(|c| {
            c.strip_prefix("pp_session=")
                .map(|r| r.split(';').next().unwrap().to_string())
        })
}

#[tokio::test]
async fn a_planted_session_id_is_replaced_at_login() {
    let s = Server::start(&[("PP_WORKER", "0")]).await;
    let first = s.driver("carol", 0, 0).await;
    let (_, me) = s
        .call("GET", "/api/v1/me", Some(&first.token), None, &[])
        .await;
    let email = me["email"].as_str().unwrap().to_string();
    let planted = "pps_attacker_chosen_value_0000000000000000000000";
    let mut tokens = vec![first.token.clone()];
    // API login with a planted cookie, and the sign-in form with a planted cookie.
    for round in 0..3 {
        let r = s
            .http
            .post(format!("{}/api/v1/auth/login", s.base))
            .header("cookie", format!("pp_session={planted}"))
            .json(&json!({"email": email, "password": "e2e password 1"}))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200, "round {round}");
        let cookie = set_cookie_token(r.headers()).expect("login sets the session cookie");
        let body: Value = r.json().await.unwrap();
        assert_eq!(body["token"].as_str().unwrap(), cookie);
        tokens.push(cookie);
    }
    let no_redirect = reqwest::Client::builder()
        .redirect(reqwest::redirect::Policy::none())
        .build()
        .unwrap();
    let form = no_redirect
        .post(format!("{}/login", s.base))
        .header("cookie", format!("pp_session={planted}"))
        .header("sec-fetch-site", "same-origin")
        .form(&[("email", email.as_str()), ("password", "e2e password 1")])
        .send()
        .await
        .unwrap();
    assert!(
        form.status().is_redirection() || form.status().is_success(),
        "{}",
        form.status()
    );
    tokens.push(
        set_cookie_token(form.headers()).expect("the sign-in form sets a new session cookie"),
    );
    let distinct: std::collections::HashSet<&String> = tokens.iter().collect();
    assert_eq!(
        distinct.len(),
        tokens.len(),
        "every login issues a new session id"
    );
    assert!(!tokens.iter().any(|t| t == planted));
    assert!(
        tokens.iter().all(|t| t.len() >= 40),
        "session ids carry 256 random bits"
    );
    let (st, b) = s.call("GET", "/api/v1/me", Some(planted), None, &[]).await;
    assert_problem(st, &b, 401, "the planted id");
    for t in &tokens {
        assert_eq!(s.call("GET", "/api/v1/me", Some(t), None, &[]).await.0, 200);
    }
    // Logout ends that session only.
    let (st, _) = s
        .call("POST", "/api/v1/auth/logout", Some(&tokens[1]), None, &[])
        .await;
    assert_eq!(st, 204);
    assert_eq!(
        s.call("GET", "/api/v1/me", Some(&tokens[1]), None, &[])
            .await
            .0,
        401
    );
    assert_eq!(
        s.call("GET", "/api/v1/me", Some(&tokens[2]), None, &[])
            .await
            .0,
        200
    );
    println!("reliability|abuse.session_fixation|{} logins (API and form) with a planted pp_session: {} distinct new ids, planted id never accepted", tokens.len() - 1, distinct.len() - 1);
}

#[tokio::test]
async fn cross_site_cookie_only_posts_are_refused_and_change_nothing() {
    let s = Server::start(&[("PP_WORKER", "0")]).await;
    let d = s.driver("dan", 0, 0).await;
    let (_, login) = s.call("GET", "/api/v1/me", Some(&d.token), None, &[]).await;
    let email = login["email"].as_str().unwrap().to_string();
    let (_, l) = s
        .call(
            "POST",
            "/api/v1/auth/login",
            None,
            Some(json!({"email": email, "password": "e2e password 1"})),
            &[],
        )
        .await;
    let (token, csrf) = (
        l["token"].as_str().unwrap().to_string(),
        l["csrf_token"].as_str().unwrap().to_string(),
    );
    let cookie = format!("pp_session={token}");
    let mut attempts = 0;
    // API, JSON, cookie only: cross-site, no fetch metadata, a wrong token, same-site.
    for hdrs in [
        vec![
            ("sec-fetch-site", "cross-site"),
            ("origin", "https://evil.example"),
        ],
        vec![],
        vec![("x-csrf-token", "wrong")],
        vec![("sec-fetch-site", "same-site")],
    ] {
        let mut r = s
            .http
            .post(format!("{}/api/v1/wallet/top-ups", s.base))
            .header("cookie", &cookie)
            .json(&json!({"amount_cents": 5000}));
        for (k, v) in &hdrs {
            r = r.header(*k, *v);
        }
        let r = r.send().await.unwrap();
        let st = r.status().as_u16();
        let b: Value = r.json().await.unwrap();
        assert_problem(st, &b, 403, &format!("cookie-only JSON post with {hdrs:?}"));
        attempts += 1;
    }
    // A classic HTML form post to the API (urlencoded) and to the wallet page.
    let r = s
        .http
        .post(format!("{}/api/v1/wallet/top-ups", s.base))
        .header("cookie", &cookie)
        .header("sec-fetch-site", "cross-site")
        .form(&[("amount_cents", "5000")])
        .send()
        .await
        .unwrap();
    assert!(r.status() == 403 || r.status() == 415, "{}", r.status());
    attempts += 1;
    for hdrs in [
        vec![
            ("sec-fetch-site", "cross-site"),
            ("origin", "https://evil.example"),
        ],
        vec![],
    ] {
        let mut r = s
            .http
            .post(format!("{}/wallet/top-up", s.base))
            .header("cookie", &cookie)
            .form(&[("amount", "50")]);
        for (k, v) in &hdrs {
            r = r.header(*k, *v);
        }
        let r = r.send().await.unwrap();
        assert_eq!(
            r.status(),
            403,
            "cross-site form post to /wallet/top-up with {hdrs:?}"
        );
        attempts += 1;
    }
    let r = s
        .http
        .post(format!("{}/vehicles", s.base))
        .header("cookie", &cookie)
        .header("sec-fetch-site", "cross-site")
        .form(&[("plate", "CSRF9")])
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 403);
    attempts += 1;
    assert_eq!(balance(&s, &token).await, 0, "no top-up went through");
    assert_eq!(
        count(&s, "SELECT count(*) FROM vehicles WHERE plate = 'CSRF9'").await,
        0
    );
    // Controls: the session's CSRF token (API) and the form's hidden field work.
    let r = s
        .http
        .post(format!("{}/api/v1/wallet/top-ups", s.base))
        .header("cookie", &cookie)
        .header("x-csrf-token", &csrf)
        .header("idempotency-key", "csrf-control-1")
        .json(&json!({"amount_cents": 5000}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 201);
    let r = s
        .http
        .post(format!("{}/wallet/top-up", s.base))
        .header("cookie", &cookie)
        .form(&[("amount", "50"), ("csrf_token", csrf.as_str())])
        .send()
        .await
        .unwrap();
    assert!(
        r.status().is_redirection() || r.status().is_success(),
        "{}",
        r.status()
    );
    assert_eq!(balance(&s, &token).await, 10_000);
    println!("reliability|abuse.csrf|{attempts} cross-site cookie-only posts (API JSON, API form, page forms) refused with 403, balance unchanged; same requests with the CSRF token accepted");
}

#[tokio::test]
async fn login_brute_force_is_slowed_by_the_rate_limit() {
    let s = Server::start(&[("PP_WORKER", "0"), ("PP_LOGIN_RATE_PER_MIN", "5")]).await;
    let d = s.driver("erin", 0, 0).await;
    let (_, me) = s.call("GET", "/api/v1/me", Some(&d.token), None, &[]).await;
    let email = me["email"].as_str().unwrap().to_string();
    let mut statuses = std::collections::BTreeMap::<u16, usize>::new();
    let mut retry_after = 0;
    let guesses = 40;
    for i in 0..guesses {
        let r = s
            .http
            .post(format!("{}/api/v1/auth/login", s.base))
            .json(&json!({"email": email, "password": format!("guess number {i}")}))
            .send()
            .await
            .unwrap();
        let st = r.status().as_u16();
        if st == 429 {
            assert!(r.headers().get("retry-after").is_some());
            retry_after += 1;
        }
        let b: Value = r.json().await.unwrap();
        assert!(is_problem(st, &b), "{b}");
        *statuses.entry(st).or_default() += 1;
    }
    assert_eq!(statuses.get(&401), Some(&5), "{statuses:?}");
    assert_eq!(statuses.get(&429), Some(&(guesses - 5)), "{statuses:?}");
    // Even the right password is refused within the window, and the sign-in form shares the limit.
    let (st, b) = s
        .call(
            "POST",
            "/api/v1/auth/login",
            None,
            Some(json!({"email": email, "password": "e2e password 1"})),
            &[],
        )
        .await;
    assert_problem(st, &b, 429, "right password inside the window");
    let r = s
        .http
        .post(format!("{}/login", s.base))
        .header("sec-fetch-site", "same-origin")
        .form(&[("email", email.as_str()), ("password", "e2e password 1")])
        .send()
        .await
        .unwrap();
    let form_status = r.status().as_u16();
    println!("reliability|abuse.brute_force|{guesses} password guesses in a burst: {} checked, {} refused 429 with Retry-After; limit 5/min/IP; the right password inside the window: 429; sign-in form: {form_status}", statuses[&401], retry_after);
    assert!(
        form_status == 429 || !(200..400).contains(&form_status),
        "the sign-in form does not bypass the limit ({form_status})"
    );
}

// ------------------------------------------------------------------ fuzzing

mod fuzz {
    use super::*;
    use proptest::prelude::*;
    use proptest::test_runner::{Config, TestCaseError, TestRunner};

    fn interesting_string() -> impl Strategy<Value = String> {
        prop_oneof![
            Just(String::new()),
            Just("FZ".to_string()),
            Just("2026-12-14T08:00:00Z".to_string()),
            Just("2020-12-14".to_string()),
            Just("9999-99-99T99:99:99Z".to_string()),
            Just("-1".to_string()),
            Just("00000000-0000-0000-0000-000000000000".to_string()),
            Just("published".to_string()),
            Just("'; DROP TABLE passes; --".to_string()),
            Just("\u{0}\u{202e}\u{fffd}".to_string()),
            Just("a".repeat(70_000)),
            ".{0,24}",
            "[A-Z0-9 -]{0,12}",
        ]
    }

    fn leaf() -> impl Strategy<Value = Value> {
        prop_oneof![
            Just(Value::Null),
            any::<bool>().prop_map(Value::from),
            any::<i64>().prop_map(Value::from),
            prop_oneof![
                Just(0i64),
                Just(-1),
                Just(1),
                Just(100_000),
                Just(100_001),
                Just(i32::MAX as i64 + 1),
                Just(i64::MIN)
            ]
            .prop_map(Value::from),
            any::<f64>()
                .prop_filter("finite", |f| f.is_finite())
                .prop_map(Value::from),
            Just(json!(1e308)),
            Just(json!(u64::MAX)),
            interesting_string().prop_map(Value::from),
        ]
    }

    pub fn arb_json() -> impl Strategy<Value = Value> {
        leaf().prop_recursive(3, 24, 5, |inner| {
            prop_oneof![
                prop::collection::vec(inner.clone(), 0..5).prop_map(Value::Array),
                prop::collection::btree_map("[a-z_]{1,10}", inner, 0..5)
                    .prop_map(|m| Value::Object(m.into_iter().collect())),
            ]
        })
    }

    /// A body: wholly arbitrary, or the endpoint's fields each kept valid, replaced by an
    /// arbitrary value or dropped, plus maybe an unknown field.
    fn body(valid: Value) -> impl Strategy<Value = Value> {
        let fields: Vec<(String, Value)> = valid
            .as_object()
            .unwrap()
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        let n = fields.len();
        prop_oneof![
            1 => arb_json(),
            3 => (prop::collection::vec((0u8..4, arb_json()), n), prop::option::of(("[a-z_]{1,10}", arb_json()))).prop_map(move |(choices, extra)| {
                let mut m = serde_json::Map::new();
                for ((k, v), (c, arb)) in fields.iter().zip(choices) {
                    match c {
                        0 => {}
                        1 => {
                            m.insert(k.clone(), v.clone());
                        }
                        _ => {
                            m.insert(k.clone(), arb);
                        }
                    }
                }
                if let Some((k, v)) = extra {
                    m.insert(k, v);
                }
                Value::Object(m)
            }),
        ]
    }

    pub struct Target {
        pub method: &'static str,
        pub path: String,
        pub token: Option<String>,
        pub valid: Value,
    }

    pub fn check(status: u16, ct: &str, body: &Value) -> Result<(), TestCaseError> {
        prop_assert!(status < 500 && status != 0, "server error {status}: {body}");
        if status >= 400 {
            prop_assert!(
                is_problem(status, body),
                "not a problem body for {status}: {body}"
            );
            prop_assert!(
                ct.starts_with("application/problem+json"),
                "content type {ct}"
            );
        }
        Ok(())
    }

    pub fn run(
        rt: &tokio::runtime::Runtime,
        s: &Server,
        t: &Target,
        cases: u32,
    ) -> (u32, std::collections::BTreeMap<u16, u32>) {
        let mut runner = TestRunner::new(Config {
            cases,
            failure_persistence: None,
            max_shrink_iters: 64,
            ..Config::default()
        });
        let counts = std::cell::RefCell::new(std::collections::BTreeMap::<u16, u32>::new());
        let send = |raw: Vec<u8>| -> Result<(), TestCaseError> {
            let (st, ct, b) = rt.block_on(async {
                // One retry on a transport error: the server closes a connection after answering
                // 413 without reading the rest of an oversize body, and a request racing onto that
                // pooled connection sees IncompleteMessage. Twice in a row is a failure (status 0).
                let mut resp = None;
                for _ in 0..2 {
                    let mut r = s
                        .http
                        .request(
                            reqwest::Method::from_bytes(t.method.as_bytes()).unwrap(),
                            format!("{}{}", s.base, t.path),
                        )
                        .header("content-type", "application/json")
                        .header("Idempotency-Key", uuid::Uuid::new_v4().to_string())
                        .body(raw.clone());
                    if let Some(tok) = &t.token {
                        r = r.bearer_auth(tok);
                    }
                    match r.send().await {
                        Ok(x) => {
                            resp = Some(x);
                            break;
                        }
                        Err(e) => {
                            eprintln!("fuzz: transport error on {} {}: {e}", t.method, t.path);
                            tokio::time::sleep(std::time::Duration::from_millis(50)).await;
                        }
                    }
                }
                let Some(resp) = resp else {
                    return (0, String::new(), Value::Null);
                };
                let st = resp.status().as_u16();
                let ct = resp
                    .headers()
                    .get("content-type")
                    .and_then(|v| v.to_str().ok())
                    .unwrap_or("")
                    .to_string();
                let text = resp.text().await.unwrap_or_default();
                (
                    st,
                    ct,
                    serde_json::from_str(&text).unwrap_or(Value::String(text)),
                )
            });
            *counts.borrow_mut().entry(st).or_default() += 1;
            check(st, &ct, &b)
        };
        let r = runner.run(&body(t.valid.clone()), |v| {
            send(serde_json::to_vec(&v).unwrap())
        });
        if let Err(e) = r {
            panic!("{} {}: {e}", t.method, t.path);
        }
        // Raw bytes: not JSON at all, truncated JSON, deep nesting.
        let r = runner.run(
            &prop_oneof![
                prop::collection::vec(any::<u8>(), 0..64),
                Just(b"{\"a\":".to_vec()),
                Just("[".repeat(10_000).into_bytes())
            ],
            send,
        );
        if let Err(e) = r {
            panic!("{} {} (raw bytes): {e}", t.method, t.path);
        }
        let c = counts.into_inner();
        (c.values().sum(), c)
    }
}

#[test]
fn fuzzed_json_bodies_never_get_a_server_error_and_every_refusal_is_a_problem() {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let cases: u32 = std::env::var("PP_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(48);
    let (s, targets) = rt.block_on(async {
        let s = Server::start(&[("PP_WORKER", "0")]).await;
        let admin = s.user("admin@fuzz.example", "admin").await;
        let slots = s.market(&admin, &["FZ"], 3, 50, 100).await;
        let (_, d) = s.call("POST", "/api/v1/admin/devices", Some(&admin), Some(json!({"name": "fuzz", "zones": ["FZ"]})), &[]).await;
        let device = d["token"].as_str().unwrap().to_string();
        let drv = s.driver("fuzz", 1, 100_000).await;
        let (st, q) = s.call("POST", "/api/v1/quotes", Some(&drv.token), Some(json!({"zone": "FZ", "start": slots[0].1, "vehicle_id": drv.vehicles[0]})), &[]).await;
        assert_eq!(st, 201, "{q}");
        let start = slots[1].1.clone();
        let a = Some(admin.clone());
        let dr = Some(drv.token.clone());
        use fuzz::Target as T;
        let t = vec![
            T { method: "POST", path: "/api/v1/auth/register".into(), token: None, valid: json!({"email": "fz@e2e.example", "password": "long enough pw", "name": "F"}) },
            T { method: "POST", path: "/api/v1/auth/login".into(), token: None, valid: json!({"email": "fz@e2e.example", "password": "long enough pw"}) },
            T { method: "POST", path: "/api/v1/vehicles".into(), token: dr.clone(), valid: json!({"plate": "FZ 123", "label": "car"}) },
            T { method: "POST", path: "/api/v1/quotes".into(), token: dr.clone(), valid: json!({"zone": "FZ", "start": start, "vehicle_id": drv.vehicles[0]}) },
            T { method: "POST", path: "/api/v1/passes".into(), token: dr.clone(), valid: json!({"quote_id": q["id"]}) },
            T { method: "POST", path: "/api/v1/wallet/top-ups".into(), token: dr.clone(), valid: json!({"amount_cents": 100}) },
            T { method: "PUT", path: "/api/v1/admin/zones/FZ2".into(), token: a.clone(), valid: json!({"name": "Fuzz two", "grid_row": 1, "grid_col": 1, "intersections": 9}) },
            T { method: "PUT", path: format!("/api/v1/admin/zones/FZ/slots/{}", slots[2].1), token: a.clone(), valid: json!({"price_cents": 100, "capacity": 50, "tau": 0.5, "status": "published"}) },
            T { method: "POST", path: "/api/v1/admin/devices".into(), token: a.clone(), valid: json!({"name": "fuzzed", "zones": ["FZ"]}) },
            T {
                method: "PUT",
                path: "/api/v1/admin/zones/FZ/policy".into(),
                token: a.clone(),
                valid: json!({"scenario": 2, "tau": 0.8, "target_gamma": 0.2, "city_share": 0.1, "peak_flow_veh_h": 250, "max_non_entitled_delay_increase_pct": 5.0, "hourly_flow_veh_h": [null, 200.0]}),
            },
            // Past dates so that a valid body is refused rather than starting heavy work.
            T { method: "POST", path: "/api/v1/admin/pricing-runs".into(), token: a.clone(), valid: json!({"date": "2020-01-01", "zones": ["FZ"]}) },
            T { method: "POST", path: "/api/v1/admin/settlements".into(), token: a.clone(), valid: json!({"zone": "FZ", "start": "2020-01-01T08:00:00Z"}) },
            T { method: "POST", path: "/api/v1/admin/simulations".into(), token: a.clone(), valid: json!({"date": "2020-01-01", "zones": ["FZ"], "scenario": 2, "from_hour": 8, "to_hour": 9}) },
            T { method: "POST", path: "/api/v1/admin/clock".into(), token: a.clone(), valid: json!({"now": "2020-01-01T00:00:00Z"}) },
            T { method: "POST", path: "/api/v1/controller/detections".into(), token: Some(device), valid: json!({"detections": [{"plate": "FZ123", "zone": "FZ", "seen_at": start}]}) },
        ];
        (s, t)
    });
    let mut total = 0;
    let mut all = std::collections::BTreeMap::<u16, u32>::new();
    for t in &targets {
        let (n, c) = fuzz::run(&rt, &s, t, cases);
        total += n;
        for (k, v) in c {
            *all.entry(k).or_default() += v;
        }
    }
    rt.block_on(async {
        let pool = s.pool().await;
        let (u, w) = backend::domain::ledger::audit(&mut pool.acquire().await.unwrap())
            .await
            .unwrap();
        assert_eq!((u, w), (0, 0));
        let over: i64 =
            sqlx::query_scalar("SELECT count(*) FROM slots WHERE sold + held > capacity")
                .fetch_one(&pool)
                .await
                .unwrap();
        assert_eq!(over, 0);
    });
    println!("reliability|abuse.fuzz|{total} fuzzed requests over {} JSON endpoints ({cases} JSON + {cases} raw-byte cases each): status counts {all:?}, 0 server errors, every 4xx a problem body", targets.len());
    drop(s);
}

#[test]
fn plate_parser_fuzz_never_panics_and_normalizes_to_a_fixed_point() {
    use proptest::prelude::*;
    let mut runner = proptest::test_runner::TestRunner::new(proptest::test_runner::Config {
        cases: 2000,
        failure_persistence: None,
        ..Default::default()
    });
    runner
        .run(&prop_oneof![".{0,80}", "[a-zA-Z0-9 -]{0,14}"], |raw| {
            if let Ok(p) = backend::domain::Plate::parse(&raw) {
                let s = p.as_str().to_string();
                prop_assert!(
                    (2..=10).contains(&s.len())
                        && s.chars()
                            .all(|c| c.is_ascii_uppercase() || c.is_ascii_digit()),
                    "{s}"
                );
                let again = backend::domain::Plate::parse(&s).unwrap();
                prop_assert_eq!(again.as_str(), s.as_str());
            }
            Ok(())
        })
        .unwrap();
    println!("reliability|abuse.plate_fuzz|2000 arbitrary plate strings: no panic, accepted plates are 2-10 of A-Z0-9 and re-parse to themselves");
}

/// schemathesis with every check over every phase, as each credential (and anonymous); the two
/// operations that end a session (logout, and moving the simulated clock) last, with spare tokens.
/// Bounded for CI by PP_ST_MAX_EXAMPLES (default 5) and PP_ST_MAX_TIME (default 40 s per credential).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn schemathesis_finds_no_failure_with_every_check() {
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("abuse/schemathesis.sh");
    let have = std::process::Command::new("schemathesis")
        .arg("--version")
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    if !have {
        assert_ne!(
            std::env::var("CI").as_deref(),
            Ok("true"),
            "schemathesis must be installed in CI (pip install schemathesis)"
        );
        println!("SKIPPED schemathesis: not installed (pip install schemathesis)");
        return;
    }
    let s = Server::start(&[("PP_WORKER", "0")]).await;
    let admin = s.user("admin@st.example", "admin").await;
    let spare_admin = s.user("admin2@st.example", "admin").await;
    s.market(&admin, &["ST"], 2, 50, 100).await;
    let (_, d) = s
        .call(
            "POST",
            "/api/v1/admin/devices",
            Some(&admin),
            Some(json!({"name": "st", "zones": ["ST"]})),
            &[],
        )
        .await;
    let drv = s.driver("st", 1, 10_000).await;
    let spare_driver = s.driver("st-logout", 0, 0).await;
    let t0 = std::time::Instant::now();
    let out = tokio::process::Command::new("bash")
        .arg(&script)
        .arg(&s.base)
        .env("PP_ST_ADMIN", &admin)
        .env("PP_ST_DRIVER", &drv.token)
        .env("PP_ST_DEVICE", d["token"].as_str().unwrap())
        .env("PP_ST_SPARE_ADMIN", &spare_admin)
        .env("PP_ST_SPARE_DRIVER", &spare_driver.token)
        .env(
            "PP_ST_MAX_EXAMPLES",
            std::env::var("PP_ST_MAX_EXAMPLES").unwrap_or_else(|_| "5".into()),
        )
        // Bounded for CI: at most 40 s per credential (4 credentials, plus two short runs).
        .env(
            "PP_ST_MAX_TIME",
            std::env::var("PP_ST_MAX_TIME").unwrap_or_else(|_| "40".into()),
        )
        .output()
        .await
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let tail: String = stdout
        .lines()
        .filter(|l| l.starts_with("schemathesis-summary"))
        .collect::<Vec<_>>()
        .join("\n");
    println!("{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "schemathesis found failures:\n{tail}");
    println!(
        "reliability|abuse.schemathesis|{} ({} s)",
        tail.replace('\n', "; "),
        t0.elapsed().as_secs()
    );
}
