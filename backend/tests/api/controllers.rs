//! A zone's signal controller: its policy names it, and pricing, forecasts and the simulated day
//! follow it (each controller has its own delay table).
use crate::helpers::*;
use serde_json::json;

#[tokio::test]
async fn a_zone_policy_names_its_controller_and_pricing_uses_that_controllers_delay_table() {
    let app = spawn_app().await;
    let admin = app.admin().await;
    app.zone(&admin, "Z1").await;
    app.zone(&admin, "Z2").await;
    // Default: Pressure-Pass; a bad name is refused naming the field and changes nothing.
    let p = app.get("/api/v1/admin/zones/Z2/policy", Some(&admin)).await;
    assert_eq!(p.body["controller"], "pressure-pass", "{}", p.body);
    let body = |c: Option<&str>| {
        let mut b = json!({"scenario": 1, "tau": null, "target_gamma": 0.2, "city_share": 0.1, "peak_flow_veh_h": 250});
        if let Some(c) = c {
            b["controller"] = json!(c);
        }
        b
    };
    let r = app
        .put(
            "/api/v1/admin/zones/Z1/policy",
            Some(&admin),
            body(Some("max-pressure")),
        )
        .await;
    assert_problem(&r, 422, Some("controller"));
    assert_eq!(app.count("SELECT count(*) FROM zone_policies").await, 0);
    let r = app
        .put(
            "/api/v1/admin/zones/Z1/policy",
            Some(&admin),
            body(Some("priority-pass")),
        )
        .await;
    assert_eq!(
        (r.status, r.body["controller"].as_str()),
        (200, Some("priority-pass"))
    );
    // A later PUT without the field keeps the zone's controller.
    let r = app
        .put("/api/v1/admin/zones/Z1/policy", Some(&admin), body(None))
        .await;
    assert_eq!(r.body["controller"], "priority-pass");

    let tomorrow = app.today() + chrono::Duration::days(1);
    let run = app
        .post(
            "/api/v1/admin/pricing-runs",
            Some(&admin),
            json!({"date": tomorrow.to_string()}),
        )
        .await;
    assert_eq!(run.status, 201, "{}", run.body);
    let prov = &run.body["provenance"];
    assert_eq!(prov["controllers"]["Z1"], "priority-pass");
    assert_eq!(prov["controllers"]["Z2"], "pressure-pass");
    let tables = prov["delay_tables"].as_object().unwrap();
    assert_eq!(tables.len(), 2, "{prov}");
    assert_ne!(tables["priority-pass"], tables["pressure-pass"]);
    assert_eq!(app.count("SELECT count(*) FROM delay_tables").await, 2);
    let stored: Vec<String> =
        sqlx::query_scalar("SELECT params->>'controller' FROM delay_tables ORDER BY 1")
            .fetch_all(&app.state.pool)
            .await
            .unwrap();
    assert_eq!(stored, ["pressure-pass", "priority-pass"]);
    // Each zone's slots are priced (a positive price for the fixed 20 % share) under its controller.
    for z in ["Z1", "Z2"] {
        assert!(run.body["slots"]
            .as_array()
            .unwrap()
            .iter()
            .any(|s| s["zone"] == z && s["price_cents"].as_i64().unwrap() > 0));
    }
}
