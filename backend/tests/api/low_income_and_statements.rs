//! Issue 15, items 5 and 6: the low-income discount is paid from the city's part (the pool and
//! the other drivers' rebates are those of the full price, the ledger audit stays (0, 0)), and a
//! driver's monthly statement reconciles with the ledger to the cent (JSON, CSV and page).
use crate::helpers::*;
use backend::domain::settlement::{city_part, split_equal};
use backend::domain::Role;
use chrono::{DateTime, Duration, TimeZone, Utc};
use serde_json::{json, Value};

/// A device of `zone` reports `plates` as seen now.
async fn detect(app: &TestApp, admin: &str, zone: &str, plates: &[&str]) {
    let d = app
        .post(
            "/api/v1/admin/devices",
            Some(admin),
            json!({"name": format!("{zone} signals {}", uuid::Uuid::new_v4()), "zones": [zone]}),
        )
        .await;
    assert_eq!(d.status, 201, "{}", d.body);
    let token = d.body["token"].as_str().unwrap().to_string();
    let seen = app.state.clock.now().to_rfc3339();
    let dets: Vec<Value> = plates
        .iter()
        .map(|p| json!({"plate": p, "zone": zone, "seen_at": seen}))
        .collect();
    let r = app
        .post(
            "/api/v1/controller/detections",
            Some(&token),
            json!({"detections": dets}),
        )
        .await;
    assert_eq!(r.body["accepted"], plates.len(), "{}", r.body);
}

async fn settle(app: &TestApp, admin: &str, zone: &str, start: DateTime<Utc>) -> Value {
    let r = app
        .post(
            "/api/v1/admin/settlements",
            Some(admin),
            json!({"zone": zone, "start": start.to_rfc3339()}),
        )
        .await;
    assert_eq!(r.status, 201, "{}", r.body);
    r.body
}

/// Quote and buy; returns the pass.
async fn buy_pass(
    app: &TestApp,
    token: &str,
    zone: &str,
    start: DateTime<Utc>,
    car: &str,
) -> Value {
    let q = app.quote(token, zone, start, car).await;
    assert_eq!(q.status, 201, "{}", q.body);
    let key = uuid::Uuid::new_v4().to_string();
    let p = app.buy(token, q.body["id"].as_str().unwrap(), &key).await;
    assert_eq!(p.status, 201, "{}", p.body);
    p.body
}

async fn set_low_income(app: &TestApp, admin: &str, user: uuid::Uuid, verified: bool) -> Value {
    let r = app
        .post(
            &format!("/api/v1/admin/users/{user}/low-income"),
            Some(admin),
            json!({ "verified": verified }),
        )
        .await;
    assert_eq!(r.status, 200, "{}", r.body);
    r.body
}

async fn system_balance(app: &TestApp, kind: &str) -> i64 {
    sqlx::query_scalar("SELECT COALESCE(SUM(e.amount_cents), 0)::bigint FROM ledger_entries e JOIN accounts a ON a.id = e.account_id WHERE a.kind = $1 AND a.user_id IS NULL")
        .bind(kind)
        .fetch_one(&app.state.pool)
        .await
        .unwrap()
}

#[tokio::test]
async fn the_low_income_discount_is_paid_from_the_city_part_and_the_ledger_stays_balanced() {
    let app = spawn_app().await;
    let admin = app.admin().await;
    app.zone(&admin, "Z1").await;
    app.zone(&admin, "Z2").await;
    // Z1: the city keeps 20 % and gives 40 % off; Z2: the city keeps nothing, the default 50 % off.
    let bad = app.put("/api/v1/admin/zones/Z1/policy", Some(&admin), json!({"scenario": 1, "tau": null, "target_gamma": null, "city_share": 0.2, "peak_flow_veh_h": 300, "low_income_discount_pct": 101})).await;
    assert_problem(&bad, 422, Some("low_income_discount_pct"));
    assert_eq!(app.count("SELECT count(*) FROM zone_policies").await, 0);
    let r = app.put("/api/v1/admin/zones/Z1/policy", Some(&admin), json!({"scenario": 1, "tau": null, "target_gamma": null, "city_share": 0.2, "peak_flow_veh_h": 300, "low_income_discount_pct": 40})).await;
    assert_eq!(r.status, 200, "{}", r.body);
    assert_eq!(r.body["low_income_discount_pct"], 40);
    let r = app.put("/api/v1/admin/zones/Z2/policy", Some(&admin), json!({"scenario": 1, "tau": null, "target_gamma": null, "city_share": 0.0, "peak_flow_veh_h": 300})).await;
    assert_eq!(r.body["low_income_discount_pct"], 50, "{}", r.body);
    // Re-saving Z1 without the field keeps its 40 %.
    let r = app.put("/api/v1/admin/zones/Z1/policy", Some(&admin), json!({"scenario": 1, "tau": null, "target_gamma": null, "city_share": 0.2, "peak_flow_veh_h": 300})).await;
    assert_eq!(r.body["low_income_discount_pct"], 40, "{}", r.body);

    let start = hour_from_now(&app, 1);
    app.slot(&admin, "Z1", start, 1000, 10).await;
    app.slot(&admin, "Z2", start, 1000, 10).await;

    let (full, _) = app.quick_user(Role::Driver).await;
    let (low, low_id) = app.quick_user(Role::Driver).await;
    let (low2, low2_id) = app.quick_user(Role::Driver).await;
    let (other, _) = app.quick_user(Role::Driver).await;
    let (other2, _) = app.quick_user(Role::Driver).await;
    for t in [&full, &low, &low2] {
        app.top_up(t, 5000).await;
    }
    let full_car = app.vehicle(&full, "FULL1").await;
    let low_car = app.vehicle(&low, "LOW1").await;
    let low2_car = app.vehicle(&low2, "LOW2").await;
    for (t, plate) in [(&other, "NOBUY1"), (&other2, "NOBUY2")] {
        let v = app.vehicle(t, plate).await;
        app.verify(&admin, &v).await;
    }

    // Only admins verify; refusals change nothing.
    let (fin, fin_id) = app.quick_user(Role::Finance).await;
    for t in [&low, &fin] {
        let r = app
            .post(
                &format!("/api/v1/admin/users/{low_id}/low-income"),
                Some(t),
                json!({"verified": true}),
            )
            .await;
        assert_problem(&r, 403, None);
    }
    let r = app
        .post(
            &format!("/api/v1/admin/users/{low_id}/low-income"),
            Some(&admin),
            json!({"verified": "yes"}),
        )
        .await;
    assert_problem(&r, 422, Some("verified"));
    let r = app
        .post(
            &format!("/api/v1/admin/users/{}/low-income", uuid::Uuid::new_v4()),
            Some(&admin),
            json!({"verified": true}),
        )
        .await;
    assert_problem(&r, 404, None);
    let r = app
        .post(
            &format!("/api/v1/admin/users/{fin_id}/low-income"),
            Some(&admin),
            json!({"verified": true}),
        )
        .await;
    assert_problem(&r, 409, Some("id"));
    assert_eq!(
        app.count("SELECT count(*) FROM users WHERE low_income_verified_at IS NOT NULL")
            .await,
        0
    );
    assert_eq!(
        app.count("SELECT count(*) FROM audit_log WHERE action LIKE 'user.low_income%'")
            .await,
        0
    );

    let s = set_low_income(&app, &admin, low_id, true).await;
    assert_eq!(s["low_income"], true);
    assert!(s["verified_at"].is_string());
    // Verifying again changes nothing and logs nothing more.
    set_low_income(&app, &admin, low_id, true).await;
    assert_eq!(app.count(&format!("SELECT count(*) FROM audit_log WHERE action = 'user.low_income.verify' AND subject = '{low_id}'")).await, 1);
    // The admin page control (same origin form post) verifies the second driver.
    let no_redirect = reqwest::Client::builder()
        .redirect(reqwest::redirect::Policy::none())
        .build()
        .unwrap();
    let form = no_redirect
        .post(format!("{}/admin/users/{low2_id}/low-income", app.base))
        .bearer_auth(&admin)
        .header("sec-fetch-site", "same-origin")
        .form(&[("verified", "true")])
        .send()
        .await
        .unwrap();
    assert_eq!(
        form.status().as_u16(),
        303,
        "{}",
        form.text().await.unwrap()
    );
    let page = app.get("/admin/plates", Some(&admin)).await;
    let html = page.body.as_str().unwrap();
    assert!(html.contains("id=\"low-income-table\""), "{html}");
    assert!(html.contains(&format!("action=\"/admin/users/{low2_id}/low-income\"")));
    assert_eq!(
        app.count("SELECT count(*) FROM audit_log WHERE action = 'user.low_income.verify'")
            .await,
        2
    );

    // Quotes: the full price for most, 40 % off in Z1 and 50 % off in Z2 for low-income drivers.
    let q = app.quote(&full, "Z1", start, &full_car).await;
    assert_eq!(
        (
            q.body["price_cents"].as_i64(),
            q.body["discount_cents"].as_i64()
        ),
        (Some(1000), Some(0))
    );
    let p_full = buy_pass(&app, &full, "Z1", start, &full_car).await;
    assert_eq!(p_full["price_cents"], 1000);
    let q = app.quote(&low, "Z1", start, &low_car).await;
    assert_eq!(
        (
            q.body["price_cents"].as_i64(),
            q.body["discount_cents"].as_i64()
        ),
        (Some(600), Some(400)),
        "{}",
        q.body
    );
    let p_low = buy_pass(&app, &low, "Z1", start, &low_car).await;
    assert_eq!(
        (
            p_low["price_cents"].as_i64(),
            p_low["discount_cents"].as_i64()
        ),
        (Some(600), Some(400)),
        "{p_low}"
    );
    assert_eq!(app.balance(&low).await, 5000 - 600);
    // The receipt shows the list price and the discount.
    let receipt = app
        .get(
            &format!("/passes/{}", p_low["id"].as_str().unwrap()),
            Some(&low),
        )
        .await;
    let html = receipt.body.as_str().unwrap();
    assert!(html.contains("id=\"receipt-discount\">−$4.00"), "{html}");
    assert!(html.contains("id=\"receipt-list-price\">$10.00"), "{html}");
    assert!(html.contains("id=\"receipt-amount\">$6.00"), "{html}");
    // A refund of a discounted pass gives back what was paid.
    let p_low2 = buy_pass(&app, &low2, "Z1", start, &low2_car).await;
    assert_eq!(p_low2["price_cents"], 600);
    let c = app
        .post(
            &format!("/api/v1/passes/{}/cancel", p_low2["id"].as_str().unwrap()),
            Some(&low2),
            json!({}),
        )
        .await;
    assert_eq!(c.status, 200, "{}", c.body);
    assert_eq!(app.balance(&low2).await, 5000);
    // Z2 (no city part): the low-income driver pays 500, the full-price driver 1000.
    let q = app.quote(&low, "Z2", start, &low_car).await;
    assert_eq!(
        (
            q.body["price_cents"].as_i64(),
            q.body["discount_cents"].as_i64()
        ),
        (Some(500), Some(500)),
        "{}",
        q.body
    );
    buy_pass(&app, &low, "Z2", start, &low_car).await;
    buy_pass(&app, &full, "Z2", start, &full_car).await;
    // A revoked verification applies to the next quote.
    set_low_income(&app, &admin, low2_id, false).await;
    let q = app.quote(&low2, "Z2", start, &low2_car).await;
    assert_eq!(q.body["discount_cents"], 0, "{}", q.body);
    assert_eq!(
        app.count("SELECT count(*) FROM audit_log WHERE action = 'user.low_income.revoke'")
            .await,
        1
    );

    // The hour: both zones see the buyers and three vehicles without a pass.
    app.set_clock(start + Duration::minutes(30));
    detect(
        &app,
        &admin,
        "Z1",
        &["FULL1", "LOW1", "NOBUY1", "NOBUY2", "UNREG1"],
    )
    .await;
    detect(
        &app,
        &admin,
        "Z2",
        &["FULL1", "LOW1", "NOBUY1", "NOBUY2", "UNREG1"],
    )
    .await;
    app.set_clock(start + Duration::minutes(61));
    let city_before = system_balance(&app, "city_revenue").await;
    let s1 = settle(&app, &admin, "Z1", start).await;
    // The pool is exactly that of the full price: revenue 2 x 1000, city 20 %.
    let revenue = 2000;
    let city = city_part(revenue, 0.2);
    assert_eq!(s1["revenue_cents"], revenue);
    assert_eq!(s1["city_cents"], city);
    assert_eq!(s1["pool_cents"], revenue - city);
    assert_eq!(
        (
            s1["discount_cents"].as_i64(),
            s1["discounted_passes"].as_i64()
        ),
        (Some(400), Some(1))
    );
    let shares = split_equal(revenue - city, 3);
    // After Z1 the city holds its part less the discount it funded: 1000 + 600 paid, 1600 pooled.
    assert_eq!(system_balance(&app, "low_income_discounts").await, -400);
    let s2 = settle(&app, &admin, "Z2", start).await;
    // Z2: the discounts (500) exceed the city part (0): the city funds them from its other
    // revenue, the pool is the whole list price, and the note says so.
    assert_eq!(
        (
            s2["revenue_cents"].as_i64(),
            s2["city_cents"].as_i64(),
            s2["pool_cents"].as_i64()
        ),
        (Some(2000), Some(0), Some(2000))
    );
    assert_eq!(s2["discount_cents"], 500);
    assert!(
        s2["note"]
            .as_str()
            .unwrap()
            .contains("exceed the city's part"),
        "{}",
        s2["note"]
    );
    let shares2 = split_equal(2000, 3);
    // NOBUY1 and NOBUY2 got full-price shares of both zone-hours.
    assert_eq!(app.balance(&other).await, shares[0] + shares2[0]);
    assert_eq!(app.balance(&other2).await, shares[1] + shares2[1]);
    assert_eq!(app.count("SELECT COALESCE(SUM(amount_cents), 0)::bigint FROM rebates WHERE plate = 'UNREG1' AND status = 'unclaimed'").await, shares[2] + shares2[2]);
    // City revenue moved by (city part - discounts) of each zone-hour, i.e. its net; the
    // discount account holds what the city funded.
    assert_eq!(
        system_balance(&app, "city_revenue").await - city_before,
        900 - (revenue - city) - 2000
    );
    // City revenue holds exactly the city parts (Z1's, and Z2's 0), as if the full prices had
    // been paid.
    let z2_city = s2["city_cents"].as_i64().unwrap();
    assert_eq!(system_balance(&app, "city_revenue").await, city + z2_city);
    assert_eq!(system_balance(&app, "low_income_discounts").await, -900);
    assert_eq!(
        system_balance(&app, "city_revenue").await
            + system_balance(&app, "low_income_discounts").await,
        (1000 + 600) + (500 + 1000) - (revenue - city) - 2000,
        "what drivers paid less the pools"
    );
    assert_eq!(app.ledger_audit().await, (0, 0));

    // The payout report: the discount column and total, reconciled with the ledger.
    let day = app.state.config.city_tz.date_of(start);
    let (from, to) = (day.to_string(), (day + Duration::days(1)).to_string());
    let rep = app
        .get(
            &format!("/api/v1/admin/reports/payouts?from={from}&to={to}"),
            Some(&fin),
        )
        .await;
    assert_eq!(rep.status, 200, "{}", rep.body);
    let t = &rep.body["totals"];
    assert_eq!(
        (
            t["discount_cents"].as_i64(),
            t["discounted_passes"].as_i64()
        ),
        (Some(900), Some(2))
    );
    assert_eq!(t["city_net_cents"], city - 400 - 500);
    assert_eq!(rep.body["ledger"]["discount_transfers_cents"], 900);
    assert_eq!(
        rep.body["ledger"]["reconciles"], true,
        "{}",
        rep.body["ledger"]
    );
    let csv = app
        .http
        .get(format!(
            "{}/api/v1/admin/reports/payouts?from={from}&to={to}&format=csv",
            app.base
        ))
        .bearer_auth(&fin)
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    let mut rdr = csv::Reader::from_reader(csv.as_bytes());
    let headers = rdr.headers().unwrap().clone();
    let col = |name: &str| {
        headers
            .iter()
            .position(|h| h == name)
            .unwrap_or_else(|| panic!("{name} in {headers:?}"))
    };
    let rows: Vec<csv::StringRecord> = rdr.records().map(|r| r.unwrap()).collect();
    let total = rows.iter().find(|r| &r[0] == "TOTAL").unwrap();
    assert_eq!(&total[col("low_income_discount_usd")], "9.00");
    assert_eq!(&total[col("city_net_usd")], "-5.00");
    assert_eq!(&total[col("note")], "reconciles with the ledger");
    let z1 = rows.iter().find(|r| &r[0] == "Z1").unwrap();
    assert_eq!(&z1[col("low_income_discount_usd")], "4.00");
    // The finance page shows the column and the total.
    let page = app
        .get(&format!("/finance?from={from}&to={to}"), Some(&fin))
        .await;
    let html = page.body.as_str().unwrap();
    assert!(
        html.contains("Low-income discounts</th>")
            && html.contains("<span>Low-income discounts</span> <strong>$9.00</strong>"),
        "{html}"
    );

    // Rebate lines prove themselves: the zone-hour's revenue, city share, pool, vehicles, rule.
    let lines = app.get("/api/v1/rebates", Some(&other)).await;
    let lines = lines.body.as_array().unwrap().clone();
    assert_eq!(lines.len(), 2);
    let l1 = lines.iter().find(|l| l["zone"] == "Z1").unwrap();
    assert_eq!(l1["amount_cents"], shares[0]);
    assert_eq!(
        (
            l1["revenue_cents"].as_i64(),
            l1["city_cents"].as_i64(),
            l1["pool_cents"].as_i64()
        ),
        (Some(revenue), Some(city), Some(revenue - city))
    );
    assert_eq!(l1["city_share"], 0.2);
    assert_eq!(l1["discount_cents"], 400);
    assert_eq!(l1["non_entitled_vehicles"], 3);
    assert!(
        l1["split_rule"]
            .as_str()
            .unwrap()
            .contains("split equally among 3 non-entitled vehicles"),
        "{l1}"
    );
    // Drivers see only their own rebates.
    assert_eq!(app.get("/api/v1/rebates", Some(&low)).await.body, json!([]));
    let wallet = app.get("/wallet", Some(&other)).await;
    let html = wallet.body.as_str().unwrap();
    assert!(
        html.contains("split equally among 3 non-entitled vehicles"),
        "{html}"
    );
    assert!(
        html.contains(&format!("/wallet/statements/{}", start.format("%Y-%m"))),
        "{html}"
    );
}

#[tokio::test]
async fn a_monthly_statement_equals_the_ledger_to_the_cent_and_its_csv_has_the_same_totals() {
    let app = spawn_app_with(|c| c.session_ttl_h = 24 * 200).await;
    let jan = Utc.with_ymd_and_hms(2031, 1, 20, 9, 0, 0).unwrap();
    app.set_clock(jan);
    let admin = app.admin().await;
    app.zone(&admin, "Z1").await;
    let r = app.put("/api/v1/admin/zones/Z1/policy", Some(&admin), json!({"scenario": 1, "tau": null, "target_gamma": null, "city_share": 0.1, "peak_flow_veh_h": 300})).await;
    assert_eq!(r.status, 200, "{}", r.body);
    let (me, me_id) = app.quick_user(Role::Driver).await;
    let (buyer, _) = app.quick_user(Role::Driver).await;
    let (nosy, _) = app.quick_user(Role::Driver).await;
    let car = app.vehicle(&me, "MINE1").await;
    app.verify(&admin, &car).await;
    let buyer_car = app.vehicle(&buyer, "BUYER1").await;
    set_low_income(&app, &admin, me_id, true).await;
    app.top_up(&me, 5000).await; // January: the February opening balance
    app.top_up(&buyer, 9000).await;

    // February: a discounted pass, a second one bought and refunded, a top-up, a rebate.
    let feb = Utc.with_ymd_and_hms(2031, 2, 3, 8, 0, 0).unwrap();
    app.set_clock(feb);
    let h1 = Utc.with_ymd_and_hms(2031, 2, 3, 10, 0, 0).unwrap();
    let h2 = Utc.with_ymd_and_hms(2031, 2, 10, 10, 0, 0).unwrap();
    let h3 = Utc.with_ymd_and_hms(2031, 2, 3, 12, 0, 0).unwrap();
    for h in [h1, h2, h3] {
        app.slot(&admin, "Z1", h, 1000, 10).await;
    }
    let p1 = buy_pass(&app, &me, "Z1", h1, &car).await;
    assert_eq!(
        (p1["price_cents"].as_i64(), p1["discount_cents"].as_i64()),
        (Some(500), Some(500))
    );
    let p2 = buy_pass(&app, &me, "Z1", h2, &car).await;
    let c = app
        .post(
            &format!("/api/v1/passes/{}/cancel", p2["id"].as_str().unwrap()),
            Some(&me),
            json!({}),
        )
        .await;
    assert_eq!(c.status, 200, "{}", c.body);
    app.top_up(&me, 2000).await;
    buy_pass(&app, &buyer, "Z1", h3, &buyer_car).await;
    app.set_clock(h3 + Duration::minutes(20));
    detect(&app, &admin, "Z1", &["BUYER1", "MINE1"]).await;
    app.set_clock(h3 + Duration::minutes(70));
    let s = settle(&app, &admin, "Z1", h3).await;
    let rebate = s["pool_cents"].as_i64().unwrap();
    assert_eq!(rebate, 1000 - city_part(1000, 0.1));
    // March: a top-up that is not February's.
    // (1 March 00:00 in New York, EST, the city's time zone in the tests.)
    app.set_clock(Utc.with_ymd_and_hms(2031, 3, 1, 5, 0, 0).unwrap());
    app.top_up(&me, 700).await;

    let st = app.get("/api/v1/statements/2031-02", Some(&me)).await;
    assert_eq!(st.status, 200, "{}", st.body);
    let b = &st.body;
    let ledger_sum = |from: &str, to: &str| {
        let q = format!("SELECT COALESCE(SUM(e.amount_cents), 0)::bigint FROM ledger_entries e JOIN accounts a ON a.id = e.account_id JOIN ledger_transactions t ON t.id = e.transaction_id WHERE a.user_id = '{me_id}' AND t.created_at >= '{from}' AND t.created_at < '{to}'");
        let app = &app;
        async move { app.count(&q).await }
    };
    let month = ledger_sum("2031-02-01T05:00:00Z", "2031-03-01T05:00:00Z").await;
    let before = ledger_sum("1970-01-01T00:00:00Z", "2031-02-01T05:00:00Z").await;
    let cents = |k: &str| b[k].as_i64().unwrap_or_else(|| panic!("{k} in {b}"));
    assert_eq!(cents("opening_balance_cents"), 5000);
    assert_eq!(cents("opening_balance_cents"), before);
    assert_eq!(
        cents("closing_balance_cents") - cents("opening_balance_cents"),
        month
    );
    assert_eq!((cents("top_ups_cents"), cents("top_ups")), (2000, 1));
    assert_eq!(cents("passes_bought"), 2);
    assert_eq!(cents("passes_list_price_cents"), 2000);
    assert_eq!(cents("discounts_cents"), 1000);
    assert_eq!(cents("passes_paid_cents"), 1000);
    assert_eq!((cents("refunds_cents"), cents("refunds")), (500, 1));
    assert_eq!((cents("rebates_cents"), cents("rebates")), (rebate, 1));
    assert_eq!(cents("other_cents"), 0);
    assert_eq!(
        cents("closing_balance_cents"),
        5000 + 2000 - 1000 + 500 + rebate
    );
    assert_eq!(
        cents("opening_balance_cents") + cents("top_ups_cents") - cents("passes_paid_cents")
            + cents("refunds_cents")
            + cents("rebates_cents")
            + cents("other_cents"),
        cents("closing_balance_cents")
    );
    assert_eq!(b["records"]["reconciles"], true, "{}", b["records"]);
    let lines = b["lines"].as_array().unwrap();
    assert_eq!(lines.len(), 5);
    assert_eq!(
        lines
            .iter()
            .map(|l| l["amount_cents"].as_i64().unwrap())
            .sum::<i64>(),
        month
    );
    assert_eq!(
        lines.last().unwrap()["balance_cents"],
        b["closing_balance_cents"]
    );
    // January closes where February opens; March starts with its own top-up.
    let jan_st = app.get("/api/v1/statements/2031-01", Some(&me)).await;
    assert_eq!(
        jan_st.body["closing_balance_cents"],
        b["opening_balance_cents"]
    );
    let mar_st = app.get("/api/v1/statements/2031-03", Some(&me)).await;
    assert_eq!(mar_st.body["top_ups_cents"], 700);
    assert_eq!(
        mar_st.body["closing_balance_cents"].as_i64().unwrap(),
        app.balance(&me).await
    );

    // The CSV has the same totals.
    let csv = app
        .http
        .get(format!("{}/api/v1/statements/2031-02?format=csv", app.base))
        .bearer_auth(&me)
        .send()
        .await
        .unwrap();
    assert_eq!(
        csv.headers().get("content-type").unwrap(),
        "text/csv; charset=utf-8"
    );
    let text = csv.text().await.unwrap();
    let mut rdr = csv::Reader::from_reader(text.as_bytes());
    let rows: Vec<csv::StringRecord> = rdr.records().map(|r| r.unwrap()).collect();
    let total = |k: &str| {
        rows.iter()
            .find(|r| &r[0] == "total" && &r[2] == k)
            .unwrap_or_else(|| panic!("{k}: {text}"))[4]
            .to_string()
    };
    let usd = |c: i64| {
        format!(
            "{}{}.{:02}",
            if c < 0 { "-" } else { "" },
            c.abs() / 100,
            c.abs() % 100
        )
    };
    assert_eq!(total("opening_balance"), usd(5000));
    assert_eq!(total("top_ups"), usd(2000));
    assert_eq!(total("passes_list_price"), usd(2000));
    assert_eq!(total("low_income_discounts"), usd(1000));
    assert_eq!(total("passes_paid"), usd(-1000));
    assert_eq!(total("refunds"), usd(500));
    assert_eq!(total("rebates"), usd(rebate));
    assert_eq!(
        total("closing_balance"),
        usd(cents("closing_balance_cents"))
    );
    assert_eq!(total("reconciles"), "yes");
    let entries: Vec<&csv::StringRecord> = rows.iter().filter(|r| &r[0] == "entry").collect();
    assert_eq!(entries.len(), 5);
    let entry_sum: i64 = entries
        .iter()
        .map(|r| (r[4].parse::<f64>().unwrap() * 100.0).round() as i64)
        .sum();
    assert_eq!(entry_sum, month);

    // The page, linked from the wallet.
    let page = app.get("/wallet/statements/2031-02", Some(&me)).await;
    assert_eq!(page.status, 200);
    let html = page.body.as_str().unwrap();
    assert!(html.contains("✔ Reconciles with the ledger"), "{html}");
    assert!(
        html.contains("<span>Low-income discounts</span> <strong>$10.00</strong>"),
        "{html}"
    );
    assert!(html.contains("href=\"/api/v1/statements/2031-02?format=csv\""));
    let wallet = app.get("/wallet", Some(&me)).await;
    assert!(wallet
        .body
        .as_str()
        .unwrap()
        .contains("href=\"/wallet/statements/2031-02\""));

    // Drivers see only their own statement; other roles have none; bad input names the field.
    let theirs = app.get("/api/v1/statements/2031-02", Some(&nosy)).await;
    assert_eq!(theirs.status, 200);
    assert_eq!(
        (
            theirs.body["closing_balance_cents"].as_i64(),
            theirs.body["lines"].as_array().map(Vec::len)
        ),
        (Some(0), Some(0))
    );
    assert_problem(
        &app.get("/api/v1/statements/2031-02", Some(&admin)).await,
        403,
        None,
    );
    assert_problem(
        &app.get("/api/v1/statements/2031-02", None).await,
        401,
        None,
    );
    assert_problem(
        &app.get("/api/v1/statements/2031-13", Some(&me)).await,
        422,
        Some("month"),
    );
    assert_problem(
        &app.get("/api/v1/statements/2031-02?format=xml", Some(&me))
            .await,
        400,
        Some("format"),
    );
    assert_eq!(app.ledger_audit().await, (0, 0));
}

/// The zone page sets the policy's low-income discount; a bad percent is refused naming the field
/// and changes nothing.
#[tokio::test]
async fn the_zone_page_sets_the_low_income_discount_and_refuses_a_bad_percent() {
    let app = spawn_app().await;
    let admin = app.admin().await;
    app.zone(&admin, "Z1").await;
    let post = |pct: &'static str| {
        let app = &app;
        let admin = admin.clone();
        async move {
            reqwest::Client::builder()
                .redirect(reqwest::redirect::Policy::none())
                .build()
                .unwrap()
                .post(format!("{}/admin/zones/Z1/policy", app.base))
                .bearer_auth(&admin)
                .header("sec-fetch-site", "same-origin")
                .form(&[
                    ("scenario", "1"),
                    ("tau", ""),
                    ("target_gamma", "0.2"),
                    ("city_share", "0.1"),
                    ("peak_flow_veh_h", "250"),
                    ("max_increase", ""),
                    ("controller", "pressure-pass"),
                    ("express_share", "0"),
                    ("express_weight", "2"),
                    ("low_income_discount_pct", pct),
                ])
                .send()
                .await
                .unwrap()
        }
    };
    let pct = || async {
        sqlx::query_scalar::<_, i16>(
            "SELECT low_income_discount_pct FROM zone_policies WHERE zone = 'Z1'",
        )
        .fetch_optional(&app.state.pool)
        .await
        .unwrap()
    };
    let r = post("30").await;
    assert_eq!(r.status().as_u16(), 303, "{}", r.text().await.unwrap());
    assert_eq!(pct().await, Some(30));
    let page = app.get("/admin/zones/Z1", Some(&admin)).await;
    let html = page.body.as_str().unwrap();
    assert!(html.contains("id=\"low_income_discount_pct\""), "{html}");
    assert!(
        html.contains(
            "name=\"low_income_discount_pct\" type=\"text\" inputmode=\"numeric\" value=\"30\""
        ),
        "{html}"
    );
    // A refusal goes back to the zone page (the page's convention) with the message and the
    // field marked invalid.
    for bad in ["120", "half"] {
        let r = post(bad).await;
        assert_eq!(r.status().as_u16(), 303, "{bad}");
        let to = r.headers()["location"].to_str().unwrap().to_string();
        assert!(
            to.contains("policy_error=") && to.contains("field=low_income_discount_pct"),
            "{bad}: {to}"
        );
        let html = app
            .get(&to, Some(&admin))
            .await
            .body
            .as_str()
            .unwrap()
            .to_string();
        assert!(
            html.contains("id=\"low_income_discount_pct\" name=\"low_income_discount_pct\" type=\"text\" inputmode=\"numeric\" value=\"30\" aria-invalid=\"true\""),
            "{html}"
        );
        assert_eq!(pct().await, Some(30), "{bad} changed nothing");
    }
    // Empty keeps the stored percent.
    let r = post("").await;
    assert_eq!(r.status().as_u16(), 303);
    assert_eq!(pct().await, Some(30));
}
