//! The demo city: 12 zones of 3x3 intersections in a Manhattan-like 4 x 3 layout, policies,
//! published prices for today and tomorrow from a real pricing run, demo accounts and a
//! controller device. Seeded only into an empty database, and only in private-cluster mode or
//! with `--demo` (never silently into a database named by `DATABASE_URL`).

use crate::domain::Role;
use crate::state::AppState;

pub const ADMIN_EMAIL: &str = "admin@demo.priority-pass.city";
pub const FINANCE_EMAIL: &str = "finance@demo.priority-pass.city";
pub const DEMO_PASSWORD: &str = "demo-password";
pub const DRIVERS: [(&str, &str, &str, i64); 3] = [
    ("ana@demo.priority-pass.city", "Ana Driver", "NY4821", 5_000),
    ("ben@demo.priority-pass.city", "Ben Driver", "NY7315", 3_000),
    (
        "chloe@demo.priority-pass.city",
        "Chloe Driver",
        "NJ2290",
        2_000,
    ),
];

/// The demo city's zones (see [`crate::domain::cities`]).
pub use crate::domain::cities::DEMO_ZONES as ZONES;

pub struct DemoInfo {
    pub device_token: Option<String>,
    pub seeded_now: bool,
}

/// Seed the demo city when the database has no zones and no users.
pub async fn seed_if_empty(state: &AppState) -> anyhow::Result<DemoInfo> {
    let zones: i64 = sqlx::query_scalar("SELECT count(*) FROM zones")
        .fetch_one(&state.pool)
        .await?;
    let users: i64 = sqlx::query_scalar("SELECT count(*) FROM users")
        .fetch_one(&state.pool)
        .await?;
    if zones > 0 || users > 0 {
        return Ok(DemoInfo {
            device_token: None,
            seeded_now: false,
        });
    }
    println!("Seeding the demo city (12 zones, accounts, prices for today and tomorrow)...");
    let now = state.clock.now();
    let admin = crate::domain::auth::create_user(
        &state.pool,
        ADMIN_EMAIL,
        DEMO_PASSWORD,
        "Demo Admin",
        Role::Admin,
        state.clock.now(),
    )
    .await?;
    crate::domain::auth::create_user(
        &state.pool,
        FINANCE_EMAIL,
        DEMO_PASSWORD,
        "Demo Finance",
        Role::Finance,
        state.clock.now(),
    )
    .await?;
    let mut demo_vehicles = Vec::new();
    for (email, name, plate, cents) in DRIVERS {
        let u = crate::domain::auth::create_user(
            &state.pool,
            email,
            DEMO_PASSWORD,
            name,
            Role::Driver,
            state.clock.now(),
        )
        .await?;
        let v = crate::domain::vehicles::add_vehicle(
            &state.pool,
            u.id,
            plate,
            Some("my car"),
            state.clock.now(),
        )
        .await?;
        demo_vehicles.push(v.id);
        crate::domain::payments::test_credit(&state.pool, u.id, cents, state.clock.now()).await?;
    }
    let mut tx = state.pool.begin().await?;
    crate::domain::cities::ensure_zones(&mut tx, &crate::domain::cities::demo_zones(), now).await?;
    crate::domain::audit::record_as(
        &mut tx,
        Some(admin.id),
        ADMIN_EMAIL,
        "demo.seed",
        "demo city",
        serde_json::json!({"zones": ZONES.len()}),
        now,
    )
    .await?;
    tx.commit().await?;
    let admin_user = crate::api::auth::user_for_token(
        state,
        &crate::api::auth::open_session(state, admin.id).await?.0,
    )
    .await?
    .expect("admin session");
    // The demo drivers' plates are verified (as an admin would after checking the papers).
    for v in demo_vehicles {
        crate::domain::vehicles::verify_vehicle(&state.pool, &admin_user, v, state.clock.now())
            .await?;
    }
    let all_zones: Vec<String> = ZONES.iter().map(|z| z.0.to_string()).collect();
    let device = crate::domain::entitlements::create_device(
        &state.pool,
        state.clock.now(),
        &state.config.session_secret,
        &admin_user,
        "demo signal controller",
        &all_zones,
    )
    .await?;
    println!("Computing the delay table with grid_sim (once; cached in the database)...");
    let t0 = std::time::Instant::now();
    for day in 0..2 {
        // The city's today and tomorrow (local days).
        let today = state.config.city_tz.date_of(now);
        let date = (today + chrono::Duration::days(day)).to_string();
        let run = crate::domain::pricing::create_run(
            &state.pool,
            &state.delay_cache,
            state.clock.now(),
            &state.config,
            Some(&admin_user),
            &date,
            None,
        )
        .await?;
        crate::domain::pricing::publish(
            &state.pool,
            &state.feed_cache,
            state.clock.now(),
            Some(&admin_user),
            run.id,
        )
        .await?;
        println!(
            "  published prices for {date} ({} zone-hours, {:.1} s so far)",
            run.slots.len(),
            t0.elapsed().as_secs_f64()
        );
    }
    Ok(DemoInfo {
        device_token: Some(device.token),
        seeded_now: true,
    })
}

pub fn print_credentials(url: &str, info: &DemoInfo) {
    println!();
    println!("  Priority Pass demo city: {url}");
    println!("    admin    {ADMIN_EMAIL} / {DEMO_PASSWORD}   ({url}admin)");
    println!("    finance  {FINANCE_EMAIL} / {DEMO_PASSWORD}");
    for (email, _, plate, cents) in DRIVERS {
        println!(
            "    driver   {email} / {DEMO_PASSWORD}   plate {plate}, wallet ${}.{:02} at seeding",
            cents / 100,
            cents % 100
        );
    }
    if let Some(t) = &info.device_token {
        println!("    controller device token (shown once): {t}");
    }
    println!();
}
