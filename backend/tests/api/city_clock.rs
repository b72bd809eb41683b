//! The city's own clock (`PP_CITY_TZ`, America/New_York here): pricing days are local days (23
//! or 25 hours when daylight saving starts or ends), each slot's demand-profile hour is its local
//! hour, `?date=` selects local days, reports and CSVs show local times with the zone's
//! abbreviation, the API's instants stay UTC, and the demo's busiest hours are local rush hours.
use crate::helpers::*;
use backend::domain::{Role, SlotStart, ZoneCode};
use backend::infra::city_clock::CityTz;
use chrono::{DateTime, Duration, NaiveDate, Utc};
use serde_json::{json, Value};

/// The first local day from `from` on (within a year) that has `hours` hours.
fn next_day_with(tz: &CityTz, from: NaiveDate, hours: usize) -> NaiveDate {
    (0..370)
        .map(|i| from + Duration::days(i))
        .find(|d| tz.day_hours(*d).len() == hours)
        .expect("New York changes its clocks twice a year")
}

fn instant(v: &Value) -> DateTime<Utc> {
    v.as_str().unwrap().parse().unwrap()
}

async fn price_and_publish(app: &TestApp, admin: &str, date: NaiveDate) -> Value {
    let run = app
        .post(
            "/api/v1/admin/pricing-runs",
            Some(admin),
            json!({"date": date.to_string(), "zones": ["Z1"]}),
        )
        .await;
    assert_eq!(run.status, 201, "{}", run.body);
    let id = run.body["id"].as_str().unwrap();
    let p = app
        .post(
            &format!("/api/v1/admin/pricing-runs/{id}/publish"),
            Some(admin),
            json!({}),
        )
        .await;
    assert_eq!(p.status, 200, "{}", p.body);
    run.body
}

#[tokio::test]
async fn local_days_across_daylight_saving_changes_price_23_and_25_local_hours() {
    let app = spawn_app().await;
    let tz = app.tz();
    assert_eq!(tz.name(), "America/New_York");
    let admin = app.admin().await;
    app.zone(&admin, "Z1").await;
    // Each local hour h has its own flow 100 + h: a slot's flow names the profile hour it got.
    let flows: Vec<f64> = (0..24).map(|h| 100.0 + h as f64).collect();
    let r = app.put("/api/v1/admin/zones/Z1/policy", Some(&admin), json!({"scenario": 1, "tau": 0.8, "target_gamma": 0.2, "city_share": 0.1, "peak_flow_veh_h": 300, "hourly_flow_veh_h": flows})).await;
    assert_eq!(r.status, 200, "{}", r.body);

    let today = app.today();
    let spring = next_day_with(&tz, today + Duration::days(1), 23);
    let fall = next_day_with(&tz, today + Duration::days(1), 25);
    for (date, n, hours) in [(spring, 23, [0, 1, 3, 4]), (fall, 25, [0, 1, 1, 2])] {
        let run = price_and_publish(&app, &admin, date).await;
        let slots = run["slots"].as_array().unwrap();
        assert_eq!(slots.len(), n, "{date}: one slot per local hour");
        let (from, to) = tz.day_range(date);
        assert_eq!(
            instant(&slots[0]["start"]),
            from,
            "{date} starts at local midnight"
        );
        assert_eq!(
            instant(&slots[n - 1]["start"]) + Duration::hours(1),
            to,
            "{date} ends at the next local midnight"
        );
        // Each slot's flow is the profile's flow of its local hour.
        let local: Vec<u32> = slots
            .iter()
            .map(|s| tz.hour_of(instant(&s["start"])))
            .collect();
        assert_eq!(local[..4], hours, "{date}: local hours of the first slots");
        assert_eq!(local[n - 1], 23);
        for (s, h) in slots.iter().zip(&local) {
            assert_eq!(s["flow_veh_h"].as_f64().unwrap(), 100.0 + *h as f64, "{s}");
        }
        // The API's instants stay UTC (RFC 3339 with Z).
        assert!(slots
            .iter()
            .all(|s| s["start"].as_str().unwrap().ends_with('Z')));

        // `?date=` is the local day: exactly these slots, none of the neighbouring days'.
        let day = app
            .get(&format!("/api/v1/zones/Z1/slots?date={date}"), None)
            .await;
        assert_eq!(day.status, 200, "{}", day.body);
        let starts: Vec<DateTime<Utc>> = day
            .body
            .as_array()
            .unwrap()
            .iter()
            .map(|s| instant(&s["start"]))
            .collect();
        let want: Vec<DateTime<Utc>> = tz.day_hours(date).iter().map(|h| h.start).collect();
        assert_eq!(starts, want, "{date}");
        let next = app
            .get(
                &format!("/api/v1/zones/Z1/slots?date={}", date + Duration::days(1)),
                None,
            )
            .await;
        assert_eq!(next.body, json!([]), "the next local day has no prices");
    }

    // The fall-back day's two 1 AM hours, settled: the report's dates are local days, and the
    // CSV shows each hour in local time with its abbreviation (EDT, then EST).
    let ones: Vec<DateTime<Utc>> = tz
        .day_hours(fall)
        .iter()
        .filter(|h| h.hour == 1)
        .map(|h| h.start)
        .collect();
    assert_eq!(ones.len(), 2);
    app.set_clock(tz.day_range(fall).1 + Duration::hours(1));
    let z1 = ZoneCode::parse("Z1").unwrap();
    for s in &ones {
        backend::domain::settlement::settle_slot(
            &app.state.pool,
            app.state.clock.now(),
            &z1,
            SlotStart::from_datetime(*s).unwrap(),
            "test",
        )
        .await
        .unwrap();
    }
    let (fin, _) = app.quick_user(Role::Finance).await;
    let path = format!(
        "/api/v1/admin/reports/payouts?from={fall}&to={}",
        fall + Duration::days(1)
    );
    let rep = app.get(&path, Some(&fin)).await;
    assert_eq!(rep.status, 200, "{}", rep.body);
    assert_eq!(
        instant(&rep.body["from"]),
        tz.day_start(fall),
        "from is local midnight"
    );
    let rows: Vec<DateTime<Utc>> = rep.body["rows"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| instant(&r["start"]))
        .collect();
    assert_eq!(rows, ones);
    let csv = app.get(&format!("{path}&format=csv"), Some(&fin)).await;
    assert_eq!(csv.status, 200);
    let text = csv.body.as_str().unwrap().to_string();
    let lines: Vec<&str> = text.lines().collect();
    assert!(lines[0].starts_with("zone,hour_start_utc,"), "{text}");
    assert!(lines[0].ends_with(",hour_start_local"), "{text}");
    for (line, (start, abbr)) in lines[1..3].iter().zip(ones.iter().zip(["EDT", "EST"])) {
        assert!(
            line.starts_with(&format!("Z1,{},", start.to_rfc3339())),
            "{text}"
        );
        assert!(line.ends_with(&format!(",{fall} 01:00 {abbr}")), "{text}");
    }
    let disposition = csv.headers["content-disposition"].to_str().unwrap();
    assert!(
        disposition.contains(&format!("payouts-{}-", fall.format("%Y%m%d"))),
        "{disposition}"
    );
}

#[tokio::test]
async fn pages_show_local_times_with_the_zones_abbreviation() {
    let app = spawn_app().await;
    let tz = app.tz();
    let admin = app.admin().await;
    app.zone(&admin, "Z1").await;
    // A winter (EST) and a summer (EDT) slot at 08:00 local time.
    let today = app.today();
    let winter = (1..370)
        .map(|i| today + Duration::days(i))
        .find(|d| tz.abbreviation(tz.day_start(*d)) == "EST")
        .unwrap();
    let summer = (1..370)
        .map(|i| today + Duration::days(i))
        .find(|d| tz.abbreviation(tz.day_start(*d)) == "EDT")
        .unwrap();
    for d in [winter, summer] {
        app.slot(&admin, "Z1", tz.slot_at(d, 8).unwrap(), 300, 10)
            .await;
    }
    let (driver, _) = app.quick_user(Role::Driver).await;
    for (d, abbr) in [(winter, "EST"), (summer, "EDT")] {
        let page = app.get(&format!("/zones/Z1?date={d}"), Some(&driver)).await;
        assert_eq!(page.status, 200);
        let html = page.body.as_str().unwrap();
        assert!(
            html.contains(&format!("08:00–09:00 {abbr}")),
            "the {d} page shows 08:00 local ({abbr})"
        );
        assert!(!html.contains(" UTC"), "no UTC times on the page");
    }
}

#[tokio::test]
async fn after_the_demo_seed_the_highest_capacity_hours_are_local_rush_hours() {
    // The demo's own sweep (PP_SWEEP's default), not the tests' small one: computing its delay
    // table takes most of this test's time.
    let app = spawn_app_with(|c| c.sweep = backend::infra::config::SweepChoice::Standard).await;
    let tz = app.tz();
    backend::demo::seed_if_empty(&app.state).await.unwrap();
    // The research's morning and evening peaks (demand index 920..1500 at 07:00-09:00 and
    // 16:00-19:00 local time).
    let rush = [7, 8, 9, 16, 17, 18, 19];
    let tomorrow = app.today() + Duration::days(1);
    let zones = app.get("/api/v1/zones", None).await;
    let zones = zones.body.as_array().unwrap();
    assert_eq!(zones.len(), 12);
    for z in zones {
        let code = z["code"].as_str().unwrap();
        let slots = app
            .get(&format!("/api/v1/zones/{code}/slots?date={tomorrow}"), None)
            .await;
        let slots = slots.body.as_array().unwrap();
        assert_eq!(slots.len(), tz.day_hours(tomorrow).len(), "{code}");
        let best = slots
            .iter()
            .max_by_key(|s| s["capacity"].as_i64().unwrap())
            .unwrap();
        let hour = tz.hour_of(instant(&best["start"]));
        assert!(
            rush.contains(&hour),
            "{code}: the highest capacity ({}) is at {hour:02}:00 local time, not in a rush hour",
            best["capacity"]
        );
        // And the night is quieter than the rush.
        let at = |h: u32| {
            slots
                .iter()
                .find(|s| tz.hour_of(instant(&s["start"])) == h)
                .map(|s| s["capacity"].as_i64().unwrap())
                .unwrap()
        };
        assert!(at(3) < best["capacity"].as_i64().unwrap(), "{code}");
    }
}

#[tokio::test]
async fn the_simulated_day_is_a_local_day_and_its_hours_are_local_hours() {
    let app = spawn_app().await;
    let tz = app.tz();
    let admin = app.admin().await;
    app.zone(&admin, "Z1").await;
    let r = app.put("/api/v1/admin/zones/Z1/policy", Some(&admin), json!({"scenario": 2, "tau": 0.8, "target_gamma": 0.2, "city_share": 0.1, "peak_flow_veh_h": 250})).await;
    assert_eq!(r.status, 200, "{}", r.body);
    // The day the clocks go back: local 01:00 comes twice (EDT, then EST).
    let fall = next_day_with(&tz, app.today() + Duration::days(1), 25);
    let req = backend::simulate::SimRequest {
        date: fall.to_string(),
        zones: Some(vec!["Z1".into()]),
        scenario: None,
        from_hour: Some(1),
        to_hour: Some(2),
        seed: None,
        city: None,
    };
    let res = backend::simulate::run_day(&app.state, &req, &|_, _| {}, &|| false)
        .await
        .unwrap();
    let starts: Vec<DateTime<Utc>> = res.zone_hours.iter().map(|z| z.start).collect();
    let ones: Vec<DateTime<Utc>> = tz
        .day_hours(fall)
        .iter()
        .filter(|h| h.hour == 1)
        .map(|h| h.start)
        .collect();
    assert_eq!(starts, ones, "both local 01:00 hours, nothing else");
    assert!(res.skipped_hours.is_empty(), "{:?}", res.skipped_hours);
    // The day it priced first is the local day: 25 slots.
    let day = app
        .get(&format!("/api/v1/zones/Z1/slots?date={fall}"), None)
        .await;
    assert_eq!(day.body.as_array().unwrap().len(), 25);
}
