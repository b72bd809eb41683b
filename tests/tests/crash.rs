//! Faults under purchase load against the real binary:
//! 1. the server is SIGKILLed twice while 16 clients buy (half the purchases one-step, written
//!    in group commits: a kill between a batch's commit and its answers loses no 201), and
//!    restarted;
//! 2. PostgreSQL (a dedicated private cluster) is stopped and started again while clients buy:
//!    the service answers 503 problem bodies while it is away and recovers without a restart.
//!
//! After each, every purchase a client saw confirmed exists, none it saw refused exists, no slot
//! is oversold, every ledger transaction balances and every wallet equals its entries.

use e2e::*;
use std::time::{Duration, Instant};

const CLIENTS: usize = 16;

fn summary(name: &str, ops: &[Op], a: &Audit) {
    let purchases = ops.iter().filter(|o| o.kind == OpKind::Purchase).count();
    let quotes = ops.iter().filter(|o| o.kind == OpKind::Quote).count();
    println!(
        "reliability|{name}|clients={CLIENTS} quotes={quotes} purchases={purchases} confirmed={} refused={} in_doubt={} (replay: {} committed before the fault, {} bought on replay) passes={} oversold_slots={} unbalanced_txns={} wallets_off={} sold_mismatch={}",
        a.confirmed, a.refused, a.in_doubt, a.in_doubt_committed, a.in_doubt_resolved_created, a.passes, a.oversold_slots, a.unbalanced_txns, a.wallets_off, a.passes_without_sold
    );
}

fn assert_audit(a: &Audit) {
    assert!(
        a.missing_confirmed.is_empty(),
        "confirmed purchases missing after the fault: {:?}",
        a.missing_confirmed
    );
    assert!(
        a.refused_but_present.is_empty(),
        "refused purchases present after the fault: {:?}",
        a.refused_but_present
    );
    assert_eq!(a.oversold_slots, 0, "oversold slots");
    assert_eq!(
        a.passes_without_sold, 0,
        "slots whose sold count differs from their active passes"
    );
    assert_eq!((a.unbalanced_txns, a.wallets_off), (0, 0), "ledger audit");
    assert_eq!(
        a.passes as usize, a.confirmed,
        "every active pass is one a client saw confirmed (first answer or replay)"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn sigkill_under_purchase_load_loses_no_confirmed_purchase_and_oversells_nothing() {
    let mut s = Server::start(&[("PP_WORKER", "0")]).await;
    let admin = s.user("admin@crash.example", "admin").await;
    // 2 zones x 12 hours, capacity 6: 16 clients x 2 vehicles want far more than there is.
    let slots = s.market(&admin, &["CA", "CB"], 12, 6, 150).await;
    let mut buyers = Vec::new();
    for i in 0..CLIENTS {
        buyers.push(s.driver(&format!("crash{i}"), 2, 450).await);
    }
    let load = Load::start_with(&s.base, buyers.clone(), slots.clone(), 0.5);
    let mut kills = 0;
    for _round in 0..2 {
        // Let purchases flow, then kill while they do.
        let t = Instant::now();
        let before = load.count(|o| o.kind == OpKind::Purchase && o.status == 201);
        while load.count(|o| o.kind == OpKind::Purchase && o.status == 201) < before + 20
            && t.elapsed() < Duration::from_secs(20)
        {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        s.kill();
        kills += 1;
        tokio::time::sleep(Duration::from_millis(300)).await;
        s.spawn().await;
    }
    tokio::time::sleep(Duration::from_millis(700)).await;
    let ops = load.finish().await;
    let unanswered = ops.iter().filter(|o| o.status == 0).count();
    assert!(
        unanswered > 0,
        "the kills happened while clients were sending"
    );
    let a = audit_after_fault(&s, &ops, &buyers).await;
    summary(
        &format!("crash.sigkill kills={kills} unanswered_requests={unanswered}"),
        &ops,
        &a,
    );
    assert!(a.confirmed > 40, "purchases went through around the kills");
    let one_step_confirmed = ops
        .iter()
        .filter(|o| o.kind == OpKind::Purchase && o.status == 201 && o.quote_id.is_empty())
        .count();
    assert!(
        one_step_confirmed > 0,
        "one-step purchases went through around the kills"
    );
    assert!(
        a.refused > 0,
        "some purchases were refused (402: clients top up 3 passes at a time)"
    );
    assert_audit(&a);
    // Every answer the clients got was a problem body when it was an error.
    let bad: Vec<_> = ops
        .iter()
        .filter(|o| o.problem.as_deref() == Some("not-a-problem"))
        .collect();
    assert!(
        bad.is_empty(),
        "error answers without a problem body: {bad:?}"
    );
    // Nothing answered 500.
    assert!(ops.iter().all(|o| o.status != 500), "500 answers");
}

fn run_as_cluster_owner(c: &mut std::process::Command, pgdata: &std::path::Path) {
    use std::os::unix::fs::MetadataExt;
    use std::os::unix::process::CommandExt;
    let md = std::fs::metadata(pgdata).unwrap();
    if unsafe_is_root() {
        c.uid(md.uid()).gid(md.gid());
    }
}

fn unsafe_is_root() -> bool {
    std::process::Command::new("id")
        .arg("-u")
        .output()
        .map(|o| String::from_utf8_lossy(&o.stdout).trim() == "0")
        .unwrap_or(false)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn postgres_restart_under_load_answers_503_problems_and_recovers_without_a_server_restart() {
    let dir = std::env::temp_dir().join(format!(
        "pp-e2e-pgrestart-{}",
        uuid::Uuid::new_v4().simple()
    ));
    let mut cluster = match backend::infra::pg_cluster::PrivateCluster::start(&dir) {
        Ok(c) => c,
        Err(e) if std::env::var("CI").as_deref() != Ok("true") => {
            println!("SKIPPED postgres restart test: no private PostgreSQL cluster ({e})");
            return;
        }
        Err(e) => panic!("private cluster: {e}"),
    };
    cluster.stop_when_process_exits(std::process::id()).unwrap();
    let mut s = Server::start_on(cluster.url("postgres"), &[("PP_WORKER", "0")]).await;
    let admin = s.user("admin@pgrestart.example", "admin").await;
    let slots = s.market(&admin, &["PA", "PB"], 12, 6, 150).await;
    let mut buyers = Vec::new();
    for i in 0..CLIENTS {
        buyers.push(s.driver(&format!("pg{i}"), 2, 450).await);
    }
    let load = Load::start(&s.base, buyers.clone(), slots.clone());
    let t = Instant::now();
    while load.count(|o| o.kind == OpKind::Purchase && o.status == 201) < 20
        && t.elapsed() < Duration::from_secs(20)
    {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    // Take the database away (fast shutdown: open transactions are rolled back, connections cut).
    let mut stop = std::process::Command::new(cluster.bindir().join("pg_ctl"));
    stop.arg("-D")
        .arg(cluster.pgdata())
        .args(["-m", "fast", "-w", "stop"])
        .stdout(std::process::Stdio::null());
    run_as_cluster_owner(&mut stop, cluster.pgdata());
    assert!(stop.status().unwrap().success(), "pg_ctl stop");
    let down_at = load.t0.elapsed();
    // While it is away, probe the read path, the health check and a purchase.
    let mut probes = Vec::new();
    let probe_until = Instant::now() + Duration::from_secs(4);
    let http = http_client(4);
    while Instant::now() < probe_until {
        let mut handles = Vec::new();
        for (path, method) in [
            ("/healthz", "GET"),
            ("/api/v1/zones/PA/slots", "GET"),
            ("/api/v1/me", "GET"),
            ("/api/v1/passes", "POST"),
        ] {
            let (http, base, token) = (http.clone(), s.base.clone(), buyers[0].token.clone());
            handles.push(tokio::spawn(async move {
                let mut r = http
                    .request(
                        reqwest::Method::from_bytes(method.as_bytes()).unwrap(),
                        format!("{base}{path}"),
                    )
                    .bearer_auth(&token)
                    .header("Idempotency-Key", uuid::Uuid::new_v4().to_string());
                if method == "POST" {
                    r = r.json(&serde_json::json!({"quote_id": uuid::Uuid::new_v4().to_string()}));
                }
                let resp = r
                    .send()
                    .await
                    .expect("the server answers while the database is away");
                let st = resp.status().as_u16();
                let retry_after = resp.headers().get("retry-after").is_some();
                let ct = resp
                    .headers()
                    .get("content-type")
                    .and_then(|v| v.to_str().ok())
                    .unwrap_or("")
                    .to_string();
                let body: serde_json::Value = resp.json().await.unwrap_or_default();
                (path, st, retry_after, ct, body)
            }));
        }
        for h in handles {
            probes.push(h.await.unwrap());
        }
    }
    let up_at = load.t0.elapsed();
    cluster.restart().expect("start PostgreSQL again");
    let restarted = Instant::now();
    loop {
        if let Ok(r) = http.get(format!("{}/healthz", s.base)).send().await {
            if r.status().is_success() {
                break;
            }
        }
        assert!(
            restarted.elapsed() < Duration::from_secs(60),
            "the service did not recover after PostgreSQL came back"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let recovery = restarted.elapsed();
    let recovered_at = load.t0.elapsed();
    // Purchases flow again on the same server process.
    let t = Instant::now();
    while load.count(|o| o.kind == OpKind::Purchase && o.status == 201 && o.at > recovered_at) < 10
        && t.elapsed() < Duration::from_secs(30)
    {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let ops = load.finish().await;
    assert!(
        s.child.as_mut().unwrap().try_wait().unwrap().is_none(),
        "the server process was never restarted"
    );
    let after = ops
        .iter()
        .filter(|o| o.kind == OpKind::Purchase && o.status == 201 && o.at > recovered_at)
        .count();
    assert!(
        after >= 10,
        "purchases succeed again after recovery ({after})"
    );

    for (path, st, retry_after, ct, body) in &probes {
        assert_eq!(*st, 503, "{path} while the database is away: {body}");
        assert!(
            is_problem(503, body) && body["type"].as_str().unwrap().ends_with("/unavailable"),
            "{path}: {body}"
        );
        assert!(
            *retry_after && ct.starts_with("application/problem+json"),
            "{path}: retry-after {retry_after}, content-type {ct}"
        );
    }
    // Load requests sent while the database was away got 503 problems (never 500, never no answer).
    let during: Vec<&Op> = ops
        .iter()
        .filter(|o| o.at > down_at && o.at + o.latency < up_at)
        .collect();
    assert!(!during.is_empty());
    for o in &during {
        assert_eq!(o.status, 503, "{o:?}");
        assert_eq!(o.problem.as_deref(), Some("unavailable"), "{o:?}");
    }
    let a = audit_after_fault(&s, &ops, &buyers).await;
    summary(
        &format!(
            "crash.pg_restart outage_s={:.1} probes_503={} load_503={} recovery_ms={}",
            (up_at - down_at).as_secs_f64(),
            probes.len(),
            ops.iter().filter(|o| o.status == 503).count(),
            recovery.as_millis()
        ),
        &ops,
        &a,
    );
    assert_audit(&a);
    assert!(
        ops.iter().all(|o| o.status != 500 && o.status != 0),
        "no 500 and no unanswered request"
    );
    s.kill();
    drop(cluster);
    let _ = std::fs::remove_dir_all(&dir);
}
