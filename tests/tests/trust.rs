//! Abuse tests of the trust issue, over HTTP against the real `backend` binary: restarts,
//! rogue and revoked devices, forged and replayed payment webhooks, plate squatting, sign-up
//! floods, and the private cluster's password. After each: the ledger audit is (0, 0) and nothing
//! changed that should not have.

use std::process::Stdio;
use std::time::{Duration, Instant};

use e2e::*;
use serde_json::{json, Value};

fn assert_problem(st: u16, b: &Value, want: u16, what: &str) {
    assert_eq!(st, want, "{what}: {b}");
    assert!(is_problem(want, b), "{what}: not a problem body: {b}");
}

async fn count(s: &Server, sql: &str) -> i64 {
    let pool = s.pool().await;
    let n = sqlx::query_scalar(sql).fetch_one(&pool).await.unwrap();
    pool.close().await;
    n
}

async fn ledger_audit(s: &Server) -> (i64, i64) {
    let pool = s.pool().await;
    let a = backend::domain::ledger::audit(&mut pool.acquire().await.unwrap())
        .await
        .unwrap();
    pool.close().await;
    a
}

async fn balance(s: &Server, token: &str) -> i64 {
    let (_, me) = s.call("GET", "/api/v1/me", Some(token), None, &[]).await;
    me["wallet_balance_cents"].as_i64().unwrap()
}

async fn set_clock(s: &Server, admin: &str, t: chrono::DateTime<chrono::Utc>) {
    let (st, b) = s
        .call(
            "POST",
            "/api/v1/admin/clock",
            Some(admin),
            Some(json!({"now": t.to_rfc3339()})),
            &[],
        )
        .await;
    assert_eq!(st, 200, "{b}");
}

fn instant(t: chrono::DateTime<chrono::Utc>) -> String {
    t.to_rfc3339_opts(chrono::SecondsFormat::Secs, true)
}

fn enc(s: &str) -> String {
    s.replace('+', "%2B").replace(':', "%3A")
}

/// SIGTERM the server and wait: a graceful stop (the private cluster is stopped with it).
fn terminate(s: &mut Server) {
    if let Some(mut c) = s.child.take() {
        let _ = std::process::Command::new("kill")
            .args(["-TERM", &c.id().to_string()])
            .status();
        let t = Instant::now();
        while t.elapsed() < Duration::from_secs(30) {
            if let Ok(Some(_)) = c.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        let _ = c.kill();
        let _ = c.wait();
    }
}

#[tokio::test]
async fn a_restart_keeps_sessions_and_device_tokens_and_the_private_cluster_needs_a_password() {
    // The README's way: no DATABASE_URL, no PP_SESSION_SECRET; the service starts its own cluster.
    if backend::infra::pg_cluster::find_bindir().is_err()
        && std::env::var("CI").as_deref() != Ok("true")
    {
        println!("SKIPPED: no PostgreSQL server binaries");
        return;
    }
    let dir =
        std::env::temp_dir().join(format!("pp-e2e-restart-{}", uuid::Uuid::new_v4().simple()));
    std::fs::create_dir_all(&dir).unwrap();
    let port = free_port();
    let mut s = Server {
        child: None,
        port,
        base: format!("http://127.0.0.1:{port}"),
        database_url: String::new(),
        env: vec![
            ("PP_DATA_DIR".into(), dir.display().to_string()),
            ("PP_BIND".into(), format!("127.0.0.1:{port}")),
            ("PP_SWEEP".into(), "small".into()),
            ("PP_WORKER".into(), "0".into()),
            ("PP_LOG".into(), "warn".into()),
        ],
        http: reqwest::Client::new(),
    };
    s.spawn().await;
    let (st, login) = s
        .call(
            "POST",
            "/api/v1/auth/login",
            None,
            Some(json!({"email": "admin@demo.priority-pass.city", "password": "demo-password"})),
            &[],
        )
        .await;
    assert_eq!(st, 200, "{login}");
    let admin = login["token"].as_str().unwrap().to_string();
    let (st, dev) = s
        .call(
            "POST",
            "/api/v1/admin/devices",
            Some(&admin),
            Some(json!({"name": "MTC signals", "zones": ["MTC"]})),
            &[],
        )
        .await;
    assert_eq!(st, 201, "{dev}");
    let device = dev["token"].as_str().unwrap().to_string();
    let feed = format!(
        "/api/v1/controller/entitlements?zone=MTC&at={}",
        enc(&instant(chrono::Utc::now()))
    );
    assert_eq!(s.call("GET", &feed, Some(&device), None, &[]).await.0, 200);

    // The secret and the cluster's password live in the data folder, readable by this user only.
    use std::os::unix::fs::PermissionsExt;
    let mode = |p: std::path::PathBuf| std::fs::metadata(&p).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode(dir.join("secret")), 0o600);
    let secret_before = std::fs::read_to_string(dir.join("secret")).unwrap();
    let pgdata = dir.join("pg");
    assert_eq!(mode(pgdata.parent().unwrap().join("pg_password")), 0o600);
    let pid_file = std::fs::read_to_string(pgdata.join("postmaster.pid")).unwrap();
    let pg_port = pid_file.lines().nth(3).unwrap().trim().to_string();
    let psql = backend::infra::pg_cluster::find_bindir()
        .unwrap()
        .join("psql");
    let out = std::process::Command::new(&psql)
        .args([
            "-h",
            "127.0.0.1",
            "-p",
            &pg_port,
            "-U",
            "postgres",
            "-w",
            "-d",
            "postgres",
            "-c",
            "SELECT count(*) FROM ledger_entries",
        ])
        .env_remove("PGPASSWORD")
        .env("PGPASSFILE", "/nonexistent")
        .stdin(Stdio::null())
        .output()
        .unwrap();
    assert!(
        !out.status.success(),
        "a password-less psql reached the private cluster: {}",
        String::from_utf8_lossy(&out.stdout)
    );

    // Restart: the same session and device tokens still work.
    terminate(&mut s);
    s.spawn().await;
    let (st, me) = s.call("GET", "/api/v1/me", Some(&admin), None, &[]).await;
    assert_eq!(st, 200, "the admin's session survived the restart: {me}");
    assert_eq!(me["email"], "admin@demo.priority-pass.city");
    let (st, b) = s.call("GET", &feed, Some(&device), None, &[]).await;
    assert_eq!(st, 200, "the device token survived the restart: {b}");
    assert_eq!(
        std::fs::read_to_string(dir.join("secret")).unwrap(),
        secret_before
    );
    terminate(&mut s);
    println!("reliability|trust.restart|a session and a device token answer 200 after a restart without PP_SESSION_SECRET; secret and cluster password files 0600; password-less psql refused");
    let _ = std::fs::remove_dir_all(&dir);
}

#[tokio::test]
async fn a_rogue_or_revoked_device_cannot_report_for_foreign_zones_or_rewrite_settled_hours() {
    let s = Server::start(&[("PP_WORKER", "0")]).await;
    let admin = s.user("admin@devices.example", "admin").await;
    let slots = s.market(&admin, &["RA", "RB"], 1, 10, 200).await;
    let start: chrono::DateTime<chrono::Utc> = slots[0].1.parse().unwrap();
    let mk = |zones: Value| {
        let s = &s;
        let admin = admin.clone();
        async move {
            let (st, d) = s
                .call(
                    "POST",
                    "/api/v1/admin/devices",
                    Some(&admin),
                    Some(json!({"name": "cam", "zones": zones})),
                    &[],
                )
                .await;
            assert_eq!(st, 201, "{d}");
            (
                d["id"].as_str().unwrap().to_string(),
                d["token"].as_str().unwrap().to_string(),
            )
        }
    };
    let (ra_id, ra) = mk(json!(["RA"])).await;
    let (_, rb) = mk(json!(["RB"])).await;
    // A device without zones, or with an unknown one, is refused.
    let (st, b) = s
        .call(
            "POST",
            "/api/v1/admin/devices",
            Some(&admin),
            Some(json!({"name": "x", "zones": ["NOPE"]})),
            &[],
        )
        .await;
    assert_problem(st, &b, 422, "unknown zone");
    assert_eq!(b["field"], "zones[0]");
    // The list never shows tokens.
    let (_, list) = s
        .call("GET", "/api/v1/admin/devices", Some(&admin), None, &[])
        .await;
    assert_eq!(list.as_array().unwrap().len(), 2);
    assert!(list
        .as_array()
        .unwrap()
        .iter()
        .all(|d| d.get("token").is_none()));

    let buyer = s.driver("buyer", 1, 1000).await;
    let (st, q) = s
        .call(
            "POST",
            "/api/v1/quotes",
            Some(&buyer.token),
            Some(json!({"zone": "RA", "start": slots[0].1, "vehicle_id": buyer.vehicles[0]})),
            &[],
        )
        .await;
    assert_eq!(st, 201, "{q}");
    let (st, _) = s
        .call(
            "POST",
            "/api/v1/passes",
            Some(&buyer.token),
            Some(json!({"quote_id": q["id"]})),
            &[("Idempotency-Key", "buy-1")],
        )
        .await;
    assert_eq!(st, 201);
    set_clock(&s, &admin, start + chrono::Duration::minutes(30)).await;
    let at = instant(start + chrono::Duration::minutes(20));

    // The RB camera reads RA's feed: 403; reports an RA plate: refused item naming the zone.
    let feed_ra = format!("/api/v1/controller/entitlements?zone=RA&at={}", enc(&at));
    let (st, b) = s.call("GET", &feed_ra, Some(&rb), None, &[]).await;
    assert_problem(st, &b, 403, "foreign zone feed");
    let before = count(&s, "SELECT count(*) FROM detections").await;
    let (st, r) = s
        .call(
            "POST",
            "/api/v1/controller/detections",
            Some(&rb),
            Some(json!({"detections": [{"plate": "ROGUE1", "zone": "RA", "seen_at": at}]})),
            &[],
        )
        .await;
    assert_eq!(st, 202);
    assert_eq!(r["accepted"], 0);
    assert!(
        r["rejected"][0]["reason"]
            .as_str()
            .unwrap()
            .starts_with("zone:"),
        "{r}"
    );
    assert_eq!(count(&s, "SELECT count(*) FROM detections").await, before);

    // The RA camera reports one plate five times: stored once.
    let five: Vec<Value> = (0..5)
        .map(|_| json!({"plate": "SEEN1", "zone": "RA", "seen_at": at}))
        .collect();
    let (_, r) = s
        .call(
            "POST",
            "/api/v1/controller/detections",
            Some(&ra),
            Some(json!({"detections": five})),
            &[],
        )
        .await;
    assert_eq!(
        (r["accepted"].as_u64(), r["duplicates"].as_u64()),
        (Some(5), Some(4)),
        "{r}"
    );
    assert_eq!(
        count(&s, "SELECT count(*) FROM detections WHERE plate = 'SEEN1'").await,
        1
    );

    // After settlement, the hour's detections are refused: nobody rewrites who gets rebates.
    set_clock(&s, &admin, start + chrono::Duration::minutes(70)).await;
    let (st, settled) = s
        .call(
            "POST",
            "/api/v1/admin/settlements",
            Some(&admin),
            Some(json!({"zone": "RA", "start": slots[0].1})),
            &[],
        )
        .await;
    assert_eq!(st, 201, "{settled}");
    assert_eq!(settled["non_entitled_vehicles"], 1);
    let (_, r) = s
        .call("POST", "/api/v1/controller/detections", Some(&ra), Some(json!({"detections": [
            {"plate": "LATE1", "zone": "RA", "seen_at": at},
            {"plate": "OLD1", "zone": "RA", "seen_at": instant(start - chrono::Duration::hours(3))},
        ]})), &[])
        .await;
    assert_eq!(r["accepted"], 0, "{r}");
    assert!(
        r["rejected"][0]["reason"]
            .as_str()
            .unwrap()
            .contains("settled"),
        "{r}"
    );
    assert!(
        r["rejected"][1]["reason"]
            .as_str()
            .unwrap()
            .contains("older"),
        "{r}"
    );
    assert_eq!(
        count(
            &s,
            "SELECT count(*) FROM detections WHERE plate IN ('LATE1', 'OLD1')"
        )
        .await,
        0
    );

    // Revoked: the token is refused (401) on both controller routes, and the revocation is audited.
    let (st, _) = s
        .call(
            "DELETE",
            &format!("/api/v1/admin/devices/{ra_id}"),
            Some(&admin),
            None,
            &[],
        )
        .await;
    assert_eq!(st, 204);
    let (st, b) = s.call("GET", &feed_ra, Some(&ra), None, &[]).await;
    assert_problem(st, &b, 401, "revoked device reads the feed");
    let (st, b) = s
        .call("POST", "/api/v1/controller/detections", Some(&ra), Some(json!({"detections": [{"plate": "AFTER1", "zone": "RA", "seen_at": instant(start + chrono::Duration::minutes(65))}]})), &[])
        .await;
    assert_problem(st, &b, 401, "revoked device posts");
    assert_eq!(
        count(
            &s,
            "SELECT count(*) FROM audit_log WHERE action = 'device.revoke'"
        )
        .await,
        1
    );
    assert_eq!(ledger_audit(&s).await, (0, 0));
    println!("reliability|trust.devices|foreign-zone feed 403, foreign-zone and settled-hour and too-old detections refused per item, 5 reports of a plate stored once, revoked token 401; ledger audit (0, 0)");
}

fn signed(body: &str, secret: &str, t: i64) -> String {
    format!(
        "t={t},v1={}",
        backend::domain::payments::sign(secret, t, body.as_bytes())
    )
}

async fn webhook(s: &Server, body: &str, signature: Option<&str>) -> (u16, Value) {
    let mut r = s
        .http
        .post(format!("{}/api/v1/payments/webhook", s.base))
        .header("content-type", "application/json")
        .body(body.to_string());
    if let Some(sig) = signature {
        r = r.header("PP-Signature", sig);
    }
    let resp = r.send().await.unwrap();
    let st = resp.status().as_u16();
    (st, resp.json().await.unwrap_or(Value::Null))
}

async fn top_up(s: &Server, token: &str, key: &str, cents: i64) -> (u16, Value, bool) {
    let resp = s
        .http
        .post(format!("{}/api/v1/wallet/top-ups", s.base))
        .bearer_auth(token)
        .header("Idempotency-Key", key)
        .json(&json!({"amount_cents": cents}))
        .send()
        .await
        .unwrap();
    let st = resp.status().as_u16();
    let replayed = resp.headers().get("idempotent-replayed").is_some();
    (st, resp.json().await.unwrap(), replayed)
}

#[tokio::test]
async fn forged_stale_and_replayed_webhooks_change_nothing_and_a_success_credits_once() {
    let s = Server::start(&[("PP_WORKER", "0"), ("PP_PAYMENTS", "webhook")]).await;
    let d = s.driver("payer", 0, 0).await;
    // A top-up in webhook mode is pending and credits nothing; its key replays it.
    let (st, t1, replayed) = top_up(&s, &d.token, "tu-1", 2500).await;
    assert_eq!(
        (st, t1["status"].as_str(), replayed),
        (201, Some("pending"), false),
        "{t1}"
    );
    let (st, again, replayed) = top_up(&s, &d.token, "tu-1", 2500).await;
    assert_eq!((st, replayed), (201, true));
    assert_eq!(again["id"], t1["id"]);
    let (st, b, _) = top_up(&s, &d.token, "tu-1", 9999).await;
    assert_problem(st, &b, 422, "same key, other amount");
    let (st, b) = s
        .call(
            "POST",
            "/api/v1/wallet/top-ups",
            Some(&d.token),
            Some(json!({"amount_cents": 100})),
            &[],
        )
        .await;
    assert_problem(st, &b, 400, "no Idempotency-Key");
    assert_eq!(balance(&s, &d.token).await, 0);
    assert_eq!(count(&s, "SELECT count(*) FROM top_ups").await, 1);

    let id = t1["id"].as_str().unwrap();
    let now = chrono::Utc::now().timestamp();
    let good = json!({"event_id": "evt-1", "type": "top_up.succeeded", "top_up_id": id, "amount_cents": 2500}).to_string();
    let forged: Vec<(&str, String, Option<String>, u16)> = vec![
        ("no signature", good.clone(), None, 400),
        (
            "another secret",
            good.clone(),
            Some(signed(&good, "not-the-secret", now)),
            400,
        ),
        (
            "a body changed after signing",
            good.replace("2500", "250000"),
            Some(signed(&good, WEBHOOK_SECRET, now)),
            400,
        ),
        (
            "a stale timestamp",
            good.clone(),
            Some(signed(&good, WEBHOOK_SECRET, now - 301)),
            400,
        ),
        ("garbage", good.clone(), Some("t=abc,v1=zz".into()), 400),
        (
            "another amount, signed",
            good.replace("2500", "2600"),
            Some(signed(&good.replace("2500", "2600"), WEBHOOK_SECRET, now)),
            422,
        ),
        (
            "an unknown top-up, signed",
            good.replace(id, &uuid::Uuid::new_v4().to_string()),
            None,
            422,
        ),
    ];
    for (what, body, sig, want) in forged {
        let sig = sig.or_else(|| (want == 422).then(|| signed(&body, WEBHOOK_SECRET, now)));
        let (st, b) = webhook(&s, &body, sig.as_deref()).await;
        assert_problem(st, &b, want, what);
        assert_eq!(balance(&s, &d.token).await, 0, "{what} moved money");
        assert_eq!(
            count(&s, "SELECT count(*) FROM payment_events").await,
            0,
            "{what} was recorded"
        );
    }
    // The real event credits once; its replays (and a contradictory late event) change nothing.
    let (st, r) = webhook(&s, &good, Some(&signed(&good, WEBHOOK_SECRET, now))).await;
    assert_eq!((st, r["outcome"].as_str()), (200, Some("credited")), "{r}");
    assert_eq!(balance(&s, &d.token).await, 2500);
    for _ in 0..3 {
        let (st, r) = webhook(
            &s,
            &good,
            Some(&signed(
                &good,
                WEBHOOK_SECRET,
                chrono::Utc::now().timestamp(),
            )),
        )
        .await;
        assert_eq!((st, r["outcome"].as_str()), (200, Some("duplicate")), "{r}");
    }
    let late = json!({"event_id": "evt-2", "type": "top_up.failed", "top_up_id": id, "amount_cents": 2500}).to_string();
    let (st, r) = webhook(&s, &late, Some(&signed(&late, WEBHOOK_SECRET, now))).await;
    assert_eq!(
        (st, r["outcome"].as_str(), r["top_up_status"].as_str()),
        (200, Some("ignored"), Some("succeeded"))
    );
    assert_eq!(balance(&s, &d.token).await, 2500);
    let (_, view) = s
        .call(
            "GET",
            &format!("/api/v1/wallet/top-ups/{id}"),
            Some(&d.token),
            None,
            &[],
        )
        .await;
    assert_eq!(view["status"], "succeeded");
    // Another driver cannot read it.
    let other = s.driver("other", 0, 0).await;
    let (st, b) = s
        .call(
            "GET",
            &format!("/api/v1/wallet/top-ups/{id}"),
            Some(&other.token),
            None,
            &[],
        )
        .await;
    assert_problem(st, &b, 404, "another driver's top-up");

    // Twenty concurrent deliveries of distinct success events for one top-up: one credit.
    let (_, t2, _) = top_up(&s, &d.token, "tu-2", 700).await;
    let id2 = t2["id"].as_str().unwrap().to_string();
    let tasks: Vec<_> = (0..20)
        .map(|i| {
            let (http, base, id2) = (s.http.clone(), s.base.clone(), id2.clone());
            tokio::spawn(async move {
                let body = json!({"event_id": format!("evt-c{i}"), "type": "top_up.succeeded", "top_up_id": id2, "amount_cents": 700}).to_string();
                let sig = signed(&body, WEBHOOK_SECRET, chrono::Utc::now().timestamp());
                let r = http.post(format!("{base}/api/v1/payments/webhook")).header("PP-Signature", sig).header("content-type", "application/json").body(body).send().await.unwrap();
                let st = r.status().as_u16();
                let v: Value = r.json().await.unwrap();
                (st, v["outcome"].as_str().unwrap_or("").to_string())
            })
        })
        .collect();
    let mut credited = 0;
    for t in tasks {
        let (st, outcome) = t.await.unwrap();
        assert_eq!(st, 200);
        credited += (outcome == "credited") as usize;
    }
    assert_eq!(credited, 1);
    assert_eq!(balance(&s, &d.token).await, 3200);
    // A failed payment credits nothing.
    let (_, t3, _) = top_up(&s, &d.token, "tu-3", 400).await;
    let failed = json!({"event_id": "evt-f", "type": "top_up.failed", "top_up_id": t3["id"], "amount_cents": 400}).to_string();
    let (_, r) = webhook(&s, &failed, Some(&signed(&failed, WEBHOOK_SECRET, now))).await;
    assert_eq!(r["outcome"], "failed");
    assert_eq!(balance(&s, &d.token).await, 3200);
    assert_eq!(ledger_audit(&s).await, (0, 0));
    assert_eq!(
        count(
            &s,
            "SELECT count(*) FROM ledger_transactions WHERE kind = 'top_up'"
        )
        .await,
        2
    );
    println!("reliability|trust.webhooks|7 forged, tampered, stale or mismatched webhooks refused (400/422) with nothing recorded; 3 replays and 1 late contradicting event changed nothing; 20 concurrent success events credited once; ledger audit (0, 0)");
}

#[tokio::test]
async fn a_squatted_plate_collects_nothing_until_its_vehicle_is_verified() {
    let s = Server::start(&[("PP_WORKER", "0")]).await;
    let admin = s.user("admin@squat.example", "admin").await;
    let slots = s.market(&admin, &["SQ"], 2, 10, 1000).await;
    let (_, dev) = s
        .call(
            "POST",
            "/api/v1/admin/devices",
            Some(&admin),
            Some(json!({"name": "cam", "zones": ["SQ"]})),
            &[],
        )
        .await;
    let device = dev["token"].as_str().unwrap().to_string();
    let buyer = s.driver("buyer", 1, 5000).await;
    // The squatter registers somebody else's plate; it is seen in two zone-hours with passes sold.
    let squatter = s.driver("squatter", 0, 0).await;
    let (st, v) = s
        .call(
            "POST",
            "/api/v1/vehicles",
            Some(&squatter.token),
            Some(json!({"plate": "VICTIM1"})),
            &[],
        )
        .await;
    assert_eq!(st, 201);
    assert_eq!(v["verified"], false);
    let vehicle = v["id"].as_str().unwrap().to_string();
    for (i, (zone, start)) in slots.iter().enumerate() {
        let (_, q) = s
            .call(
                "POST",
                "/api/v1/quotes",
                Some(&buyer.token),
                Some(json!({"zone": zone, "start": start, "vehicle_id": buyer.vehicles[0]})),
                &[],
            )
            .await;
        let (st, _) = s
            .call(
                "POST",
                "/api/v1/passes",
                Some(&buyer.token),
                Some(json!({"quote_id": q["id"]})),
                &[("Idempotency-Key", &format!("b{i}"))],
            )
            .await;
        assert_eq!(st, 201);
        let t: chrono::DateTime<chrono::Utc> = start.parse().unwrap();
        set_clock(&s, &admin, t + chrono::Duration::minutes(30)).await;
        let (_, r) = s
            .call("POST", "/api/v1/controller/detections", Some(&device), Some(json!({"detections": [{"plate": "VICTIM1", "zone": zone, "seen_at": instant(t + chrono::Duration::minutes(5))}]})), &[])
            .await;
        assert_eq!(r["accepted"], 1, "{r}");
        set_clock(&s, &admin, t + chrono::Duration::minutes(61)).await;
        let (st, st_b) = s
            .call(
                "POST",
                "/api/v1/admin/settlements",
                Some(&admin),
                Some(json!({"zone": zone, "start": start})),
                &[],
            )
            .await;
        assert_eq!(st, 201, "{st_b}");
        assert_eq!(
            st_b["paid_cents"], 0,
            "nothing paid to an unverified plate: {st_b}"
        );
        assert_eq!(st_b["unclaimed_cents"], 900, "the pool is held: {st_b}");
    }
    assert_eq!(
        balance(&s, &squatter.token).await,
        0,
        "the squatter collected nothing"
    );
    assert_eq!(
        count(
            &s,
            "SELECT count(*) FROM rebates WHERE plate = 'VICTIM1' AND status = 'unclaimed'"
        )
        .await,
        2
    );
    // Drivers cannot verify their own plates.
    let (st, b) = s
        .call(
            "POST",
            &format!("/api/v1/admin/vehicles/{vehicle}/verify"),
            Some(&squatter.token),
            Some(json!({})),
            &[],
        )
        .await;
    assert_problem(st, &b, 403, "a driver verifying a plate");
    assert_eq!(balance(&s, &squatter.token).await, 0);
    // The admin verifies the owner's papers: the held rebates are paid, once, audited.
    let (st, r) = s
        .call(
            "POST",
            &format!("/api/v1/admin/vehicles/{vehicle}/verify"),
            Some(&admin),
            Some(json!({})),
            &[],
        )
        .await;
    assert_eq!(st, 200, "{r}");
    assert_eq!(r["rebates_paid_cents"], 1800);
    let (st, r) = s
        .call(
            "POST",
            &format!("/api/v1/admin/vehicles/{vehicle}/verify"),
            Some(&admin),
            Some(json!({})),
            &[],
        )
        .await;
    assert_eq!((st, r["rebates_paid_cents"].as_i64()), (200, Some(0)));
    assert_eq!(balance(&s, &squatter.token).await, 1800);
    assert_eq!(
        count(
            &s,
            "SELECT count(*) FROM audit_log WHERE action = 'vehicle.verify'"
        )
        .await,
        1
    );
    assert_eq!(ledger_audit(&s).await, (0, 0));
    println!("reliability|trust.squatting|an unverified plate seen in 2 settled zone-hours got 0 cents (1800 held); paid once at verification; ledger audit (0, 0)");
}

fn peak_rss_kib(pid: u32) -> u64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .unwrap_or_default()
        .lines()
        .find(|l| l.starts_with("VmHWM:"))
        .and_then(|l| l.split_whitespace().nth(1)?.parse().ok())
        .unwrap_or(0)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_sign_up_burst_meets_429_and_a_sign_up_flood_keeps_memory_bounded() {
    // The per-IP limit: 10 sign-ups a minute (API and page), then 429 with Retry-After.
    let s = Server::start(&[("PP_WORKER", "0"), ("PP_SIGNUP_RATE_PER_MIN", "10")]).await;
    let mut statuses = Vec::new();
    for i in 0..12 {
        let r = s
            .http
            .post(format!("{}/api/v1/auth/register", s.base))
            .json(&json!({"email": format!("burst{i}@e2e.example"), "password": "e2e password 1", "name": "B"}))
            .send()
            .await
            .unwrap();
        let st = r.status().as_u16();
        if st == 429 {
            assert!(r.headers().get("retry-after").is_some());
        }
        statuses.push(st);
    }
    assert_eq!(
        statuses.iter().filter(|s| **s == 201).count(),
        10,
        "{statuses:?}"
    );
    assert_eq!(
        statuses.iter().filter(|s| **s == 429).count(),
        2,
        "{statuses:?}"
    );
    let page = s
        .http
        .post(format!("{}/signup", s.base))
        .header("sec-fetch-site", "same-origin")
        .form(&[
            ("email", "page@e2e.example"),
            ("password", "e2e password 1"),
            ("name", "P"),
        ])
        .send()
        .await
        .unwrap();
    assert_eq!(page.status().as_u16(), 429);
    assert!(page.headers().get("retry-after").is_some());
    assert_eq!(count(&s, "SELECT count(*) FROM users").await, 10);
    drop(s);

    // The flood: 400 sign-ups from 200 concurrent clients (per-IP limit raised, as if from as many
    // addresses). Hashing runs a few at a time; the others are told to come back.
    let s = Server::start(&[("PP_WORKER", "0")]).await;
    let pid = s.child.as_ref().unwrap().id();
    let rss_before = peak_rss_kib(pid);
    let http = http_client(256);
    let t0 = Instant::now();
    let tasks: Vec<_> = (0..200)
        .map(|c| {
            let (http, base) = (http.clone(), s.base.clone());
            tokio::spawn(async move {
                let mut out = Vec::new();
                for k in 0..2 {
                    let r = http
                        .post(format!("{base}/api/v1/auth/register"))
                        .json(&json!({"email": format!("flood{c}-{k}@e2e.example"), "password": "e2e password 1", "name": "F"}))
                        .send()
                        .await;
                    match r {
                        Ok(r) => {
                            let st = r.status().as_u16();
                            let retry = r.headers().get("retry-after").is_some();
                            out.push((st, retry));
                        }
                        Err(_) => out.push((0, false)),
                    }
                }
                out
            })
        })
        .collect();
    let mut all = Vec::new();
    for t in tasks {
        all.extend(t.await.unwrap());
    }
    let secs = t0.elapsed().as_secs_f64();
    let peak = peak_rss_kib(pid);
    let by = |code: u16| all.iter().filter(|(s, _)| *s == code).count();
    let (ok, limited, busy) = (by(201), by(429), by(503));
    assert_eq!(all.len(), 400);
    assert_eq!(
        ok + limited + busy,
        400,
        "every answer is 201, 429 or 503: {:?}",
        all.iter()
            .filter(|(s, _)| ![201, 429, 503].contains(s))
            .collect::<Vec<_>>()
    );
    assert!(
        all.iter()
            .filter(|(s, _)| *s != 201)
            .all(|(_, retry)| *retry),
        "every refusal says Retry-After"
    );
    assert!(ok > 0);
    assert!(peak < 512 * 1024, "peak RSS {} MiB", peak / 1024);
    assert_eq!(count(&s, "SELECT count(*) FROM users").await as usize, ok);
    println!("reliability|trust.signup_flood|400 sign-ups from 200 concurrent clients in {secs:.1} s: {ok} 201, {limited} 429, {busy} 503 (all with Retry-After); server peak RSS {} MiB (before the flood {} MiB)", peak / 1024, rss_before / 1024);
}
