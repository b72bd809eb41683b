//! Load benchmark: the real `backend` binary over loopback on a real PostgreSQL.
//!
//!   cargo run --release -p e2e --bin bench_load -- --clients 64 --seconds 30
//!
//! N clients each register, top up, and quote and buy passes across many zone-hours for the
//! given time; then the read paths (zone slots, entitlement feed) are driven by the same number
//! of clients; then `pgbench` (TPC-B, `-c 16 -T 20`) runs in a scratch database on the same
//! PostgreSQL server. It prints purchases/s, p50/p95/p99 latencies, errors by kind, read
//! throughput and the ratio purchases/s over pgbench tps. `DATABASE_URL` selects the server
//! (without it, a private cluster is started). Other options: --pgbench-clients 16
//! --pgbench-seconds 20 --read-seconds 5 --pool 8 (the server's PP_DB_POOL) --zones 10 --hours 168
//! --one-step 1.0 (the share of purchases made in one step, without a quote; the rest quote
//! first). The group commits' batch sizes (mean, p99) are read from the server's `/metrics`.
//! `PP_GROUP_COMMIT_LANES` and `PP_GROUP_COMMIT_MAX`, when set, are passed on to the server.

use e2e::*;
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

struct Args {
    clients: usize,
    seconds: u64,
    read_seconds: u64,
    pgbench_clients: u32,
    pgbench_seconds: u32,
    pool: u32,
    zones: usize,
    hours: usize,
    one_step: f64,
}

fn args() -> Args {
    let mut a = Args {
        clients: 64,
        seconds: 30,
        read_seconds: 5,
        pgbench_clients: 16,
        pgbench_seconds: 20,
        pool: 8,
        zones: 10,
        hours: 168,
        one_step: 1.0,
    };
    let v: Vec<String> = std::env::args().skip(1).collect();
    let mut i = 0;
    while i < v.len() {
        let val = v.get(i + 1).cloned().unwrap_or_default();
        let num = || {
            val.parse::<u64>()
                .unwrap_or_else(|_| panic!("{} needs a number", v[i]))
        };
        match v[i].as_str() {
            "--clients" => a.clients = num() as usize,
            "--seconds" => a.seconds = num(),
            "--read-seconds" => a.read_seconds = num(),
            "--pgbench-clients" => a.pgbench_clients = num() as u32,
            "--pgbench-seconds" => a.pgbench_seconds = num() as u32,
            "--pool" => a.pool = num() as u32,
            "--zones" => a.zones = num() as usize,
            "--hours" => a.hours = num() as usize,
            "--one-step" => {
                a.one_step = val
                    .parse::<f64>()
                    .ok()
                    .filter(|x| (0.0..=1.0).contains(x))
                    .unwrap_or_else(|| panic!("--one-step needs a share from 0 to 1"))
            }
            "-h" | "--help" => {
                println!("bench_load [--clients 64] [--seconds 30] [--read-seconds 5] [--pgbench-clients 16] [--pgbench-seconds 20] [--pool 8] [--zones 10] [--hours 168] [--one-step 1.0]");
                std::process::exit(0);
            }
            other => panic!("unknown option {other}"),
        }
        i += 2;
    }
    a
}

fn loadavg() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .unwrap_or_default()
        .split_whitespace()
        .take(3)
        .collect::<Vec<_>>()
        .join(" ")
}

/// Drive GET `paths` (round robin) from `clients` tasks for `secs`: (requests/s, p50 ms, p99 ms, non-200).
async fn read_phase(
    base: &str,
    token: Option<String>,
    paths: Vec<String>,
    clients: usize,
    secs: u64,
) -> (f64, f64, f64, u64) {
    let http = http_client(clients + 4);
    let stop = Arc::new(AtomicBool::new(false));
    let bad = Arc::new(AtomicU64::new(0));
    let paths = Arc::new(paths);
    let t0 = Instant::now();
    let tasks: Vec<_> = (0..clients)
        .map(|c| {
            let (http, stop, bad, paths, base, token) = (
                http.clone(),
                stop.clone(),
                bad.clone(),
                paths.clone(),
                base.to_string(),
                token.clone(),
            );
            tokio::spawn(async move {
                let mut lat = Vec::new();
                let mut i = c;
                while !stop.load(Ordering::Relaxed) {
                    let t = Instant::now();
                    let mut r = http.get(format!("{base}{}", paths[i % paths.len()]));
                    if let Some(tok) = &token {
                        r = r.bearer_auth(tok);
                    }
                    match r.send().await {
                        Ok(resp) if resp.status() == 200 => {
                            let _ = resp.bytes().await;
                        }
                        _ => {
                            bad.fetch_add(1, Ordering::Relaxed);
                        }
                    }
                    lat.push(t.elapsed());
                    i += 1;
                }
                lat
            })
        })
        .collect();
    tokio::time::sleep(Duration::from_secs(secs)).await;
    stop.store(true, Ordering::Relaxed);
    let mut all = Vec::new();
    for t in tasks {
        all.extend(t.await.unwrap());
    }
    let el = t0.elapsed().as_secs_f64();
    let n = all.len() as f64;
    (
        n / el,
        quantile_ms(&mut all, 0.5),
        quantile_ms(&mut all, 0.99),
        bad.load(Ordering::Relaxed),
    )
}

fn pgbench(admin_url: &str, clients: u32, secs: u32) -> Result<(f64, String), String> {
    let name = format!("pp_bench_pgbench_{}", std::process::id());
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(backend::infra::db::ensure_database(admin_url, &name))
        .map_err(|e| e.to_string())?;
    let url = backend::infra::db::with_database(admin_url, &name);
    let run = |args: &[&str]| -> Result<String, String> {
        let out = std::process::Command::new("pgbench")
            .args(args)
            .arg(&url)
            .output()
            .map_err(|e| format!("pgbench: {e} (install postgresql-contrib)"))?;
        let text = format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        if out.status.success() {
            Ok(text)
        } else {
            Err(text)
        }
    };
    let result = (|| {
        run(&["-i", "-q", "-s", "10"])?;
        let (c, t) = (clients.to_string(), secs.to_string());
        let text = run(&["-c", &c, "-j", "2", "-T", &t])?;
        let tps = text
            .lines()
            .find(|l| l.starts_with("tps = "))
            .and_then(|l| l.trim_start_matches("tps = ").split_whitespace().next())
            .and_then(|v| v.parse::<f64>().ok())
            .ok_or_else(|| format!("no tps in pgbench output:\n{text}"))?;
        let lat = text
            .lines()
            .find(|l| l.starts_with("latency average"))
            .unwrap_or("")
            .to_string();
        Ok((tps, lat))
    })();
    let _ = rt.block_on(async {
        use sqlx::{Connection, Executor};
        let mut c = sqlx::PgConnection::connect_with(
            &backend::infra::db::connect_options(admin_url).unwrap(),
        )
        .await?;
        c.execute(format!("DROP DATABASE IF EXISTS {name} WITH (FORCE)").as_str())
            .await
    });
    result
}

fn main() {
    let a = args();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let admin_url = backend::testing::admin_url();
    println!("bench_load: {} clients, {} s purchases, {} s per read path, server PP_DB_POOL={}, {} zones x {} hours; cores {}; load average {}", a.clients, a.seconds, a.read_seconds, a.pool, a.zones, a.hours, std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0), loadavg());
    let summary = rt.block_on(async {
        let pool = a.pool.to_string();
        let mut env = vec![("PP_WORKER", "0".to_string()), ("PP_LOG", "error".to_string()), ("PP_DB_POOL", pool.clone()), ("PP_QUOTE_TTL_S", "600".to_string()), ("PP_METRICS_TOKEN", METRICS_TOKEN.to_string())];
        // The group commit's settings reach the server from this command's environment.
        for k in ["PP_GROUP_COMMIT_LANES", "PP_GROUP_COMMIT_MAX"] {
            if let Ok(v) = std::env::var(k) {
                env.push((k, v));
            }
        }
        let env: Vec<(&str, &str)> = env.iter().map(|(k, v)| (*k, v.as_str())).collect();
        let s = Server::start(&env).await;
        let admin = s.user("admin@bench.example", "admin").await;
        let zones: Vec<String> = (0..a.zones).map(|i| format!("B{i:02}")).collect();
        let zrefs: Vec<&str> = zones.iter().map(String::as_str).collect();
        let slots = s.market(&admin, &zrefs, a.hours, 1_000_000, 50).await;
        let (_, d) = s.call("POST", "/api/v1/admin/devices", Some(&admin), Some(serde_json::json!({"name": "bench", "zones": zones_of(&slots)})), &[]).await;
        let device = d["token"].as_str().unwrap().to_string();
        // Registration (argon2id) of all clients, concurrently.
        let t = Instant::now();
        let s = Arc::new(s);
        let regs: Vec<_> = (0..a.clients).map(|i| {
            let s = s.clone();
            tokio::spawn(async move { s.driver(&format!("bench{i}"), 3, 200_000).await })
        }).collect();
        let mut buyers = Vec::new();
        for r in regs {
            buyers.push(r.await.unwrap());
        }
        let reg_s = t.elapsed().as_secs_f64();
        println!("setup: {} slots, {} drivers registered with 3 vehicles and 2 top-ups each in {:.1} s ({:.1} registrations/s, argon2id on the login path)", slots.len(), a.clients, reg_s, a.clients as f64 / reg_s);

        let batches_before = batch_histogram(&s.base).await;
        let load = Load::start_with(&s.base, buyers.clone(), slots.clone(), a.one_step);
        // The run lasts --seconds, or until every client has bought every slot for each of its
        // vehicles (then the rate is over the time the purchases took, and the supply is named).
        let exhausted = loop {
            tokio::time::sleep(Duration::from_millis(20)).await;
            if load.t0.elapsed() >= Duration::from_secs(a.seconds) {
                break false;
            }
            if load.all_done() {
                break true;
            }
        };
        let el = load.t0.elapsed().as_secs_f64();
        if exhausted {
            println!("supply exhausted: every client bought every slot for each of its vehicles after {el:.1} s (raise --hours or --zones)");
        }
        let ops = load.finish().await;
        let mut q: Vec<Duration> = ops.iter().filter(|o| o.kind == OpKind::Quote && o.status == 201).map(|o| o.latency).collect();
        let mut p: Vec<Duration> = ops.iter().filter(|o| o.kind == OpKind::Purchase && o.status == 201).map(|o| o.latency).collect();
        let purchases = p.len();
        let pps = purchases as f64 / el;
        let one_step_share = ops.iter().filter(|o| o.kind == OpKind::Purchase && o.status == 201 && o.quote_id.is_empty()).count() as f64 / purchases.max(1) as f64;
        let batches = batch_histogram(&s.base).await.minus(&batches_before);
        let (batch_mean, batch_p99) = (batches.mean(), batches.quantile(0.99));
        let mut errors: BTreeMap<String, usize> = BTreeMap::new();
        for o in ops.iter().filter(|o| !(200..300).contains(&o.status)) {
            *errors.entry(format!("{:?} {} {}", o.kind, o.status, o.problem.as_deref().unwrap_or("no answer"))).or_default() += 1;
        }
        println!("purchases: {purchases} in {el:.1} s = {pps:.1} purchases/s ({} quotes)", q.len());
        println!("quote latency    p50 {:.1} ms  p95 {:.1} ms  p99 {:.1} ms", quantile_ms(&mut q, 0.5), quantile_ms(&mut q, 0.95), quantile_ms(&mut q, 0.99));
        println!("purchase latency p50 {:.1} ms  p95 {:.1} ms  p99 {:.1} ms", quantile_ms(&mut p, 0.5), quantile_ms(&mut p, 0.95), quantile_ms(&mut p, 0.99));
        let p99_purchase = quantile_ms(&mut p, 0.99);
        let p99_quote = quantile_ms(&mut q, 0.99);
        println!("one-step purchases: {:.0} % of the confirmed; group commits: {} batches, size mean {batch_mean:.1}, p99 {batch_p99}", one_step_share * 100.0, batches.count);
        println!("errors by kind: {}", if errors.is_empty() { "none".to_string() } else { format!("{errors:?}") });
        let total_passes: i64 = {
            let pool = s.pool().await;
            let n = sqlx::query_scalar("SELECT count(*) FROM passes WHERE status = 'active'").fetch_one(&pool).await.unwrap();
            let (u, w) = backend::domain::ledger::audit(&mut pool.acquire().await.unwrap()).await.unwrap();
            println!("after the run: {n} active passes in the database, ledger audit: {u} unbalanced transactions, {w} wallets off");
            n
        };
        assert_eq!(total_passes as usize, purchases, "every confirmed purchase is in the database");

        let day = &slots[0].1[..10];
        let slot_paths: Vec<String> = zones.iter().map(|z| format!("/api/v1/zones/{z}/slots?date={day}")).collect();
        let (slots_rps, s50, s99, sbad) = read_phase(&s.base, None, slot_paths, a.clients, a.read_seconds).await;
        println!("read GET /zones/{{code}}/slots: {slots_rps:.1} req/s (p50 {s50:.1} ms, p99 {s99:.1} ms, {sbad} non-200) = {:.1}x the purchase rate", slots_rps / pps);
        let feed_paths: Vec<String> = slots.iter().take(200).map(|(z, st)| format!("/api/v1/controller/entitlements?zone={z}&at={}", st.replace('+', "%2B"))).collect();
        let (feed_rps, f50, f99, fbad) = read_phase(&s.base, Some(device), feed_paths, a.clients, a.read_seconds).await;
        println!("read GET /controller/entitlements: {feed_rps:.1} req/s (p50 {f50:.1} ms, p99 {f99:.1} ms, {fbad} non-200) = {:.1}x the purchase rate", feed_rps / pps);
        drop(s);
        (pps, p99_quote, p99_purchase, slots_rps, feed_rps, purchases, errors.values().sum::<usize>(), (one_step_share, batch_mean, batch_p99, exhausted))
    });
    let (
        pps,
        p99q,
        p99p,
        slots_rps,
        feed_rps,
        purchases,
        nerr,
        (one_step_share, batch_mean, batch_p99, exhausted),
    ) = summary;
    println!("pgbench: -i -s 10, then -c {} -j 2 -T {} (TPC-B) in a scratch database on the same server ...", a.pgbench_clients, a.pgbench_seconds);
    match pgbench(&admin_url, a.pgbench_clients, a.pgbench_seconds) {
        Ok((tps, lat)) => {
            println!("pgbench tps: {tps:.1} ({lat})");
            println!("ratio purchases/s over pgbench tps: {:.2}", pps / tps);
            println!(
                "reliability|bench|clients={} purchases={purchases} purchases_per_s={pps:.1} p99_quote_ms={p99q:.1} p99_purchase_ms={p99p:.1} errors={nerr} slots_rps={slots_rps:.0} feed_rps={feed_rps:.0} pgbench_tps={tps:.1} ratio={:.2} one_step_share={one_step_share:.2} batch_mean={batch_mean:.1} batch_p99={batch_p99} supply_exhausted={exhausted} load_avg={}",
                a.clients,
                pps / tps,
                loadavg().replace(' ', "/")
            );
        }
        Err(e) => println!("pgbench failed: {e}"),
    }
}

/// The distinct zones of a market's slots.
fn zones_of(slots: &[(String, String)]) -> Vec<String> {
    let mut z: Vec<String> = slots.iter().map(|(zone, _)| zone.clone()).collect();
    z.sort();
    z.dedup();
    z
}

const METRICS_TOKEN: &str = "bench-metrics-token-0123456789";

/// The server's `purchase_batch_size` histogram (cumulative buckets by upper bound).
#[derive(Default)]
struct Histogram {
    buckets: Vec<(f64, u64)>,
    sum: f64,
    count: u64,
}

impl Histogram {
    fn minus(&self, before: &Histogram) -> Histogram {
        Histogram {
            buckets: self
                .buckets
                .iter()
                .map(|(le, n)| {
                    let b = before
                        .buckets
                        .iter()
                        .find(|(l, _)| l == le)
                        .map_or(0, |x| x.1);
                    (*le, n - b.min(*n))
                })
                .collect(),
            sum: self.sum - before.sum,
            count: self.count - before.count.min(self.count),
        }
    }
    fn mean(&self) -> f64 {
        if self.count == 0 {
            f64::NAN
        } else {
            self.sum / self.count as f64
        }
    }
    /// The smallest bucket bound holding the q-quantile (exact for sizes 1 to 64).
    fn quantile(&self, q: f64) -> f64 {
        let want = (self.count as f64 * q).ceil() as u64;
        self.buckets
            .iter()
            .find(|(_, n)| *n >= want.max(1))
            .map_or(f64::NAN, |(le, _)| *le)
    }
}

async fn batch_histogram(base: &str) -> Histogram {
    let text = reqwest::Client::new()
        .get(format!("{base}/metrics"))
        .bearer_auth(METRICS_TOKEN)
        .send()
        .await
        .and_then(|r| r.error_for_status())
        .expect("GET /metrics")
        .text()
        .await
        .unwrap_or_default();
    let mut h = Histogram::default();
    for line in text.lines() {
        if let Some(rest) = line.strip_prefix("purchase_batch_size_bucket{le=\"") {
            let (le, n) = rest.split_once("\"} ").unwrap_or(("", ""));
            if let (Ok(le), Ok(n)) = (le.parse::<f64>(), n.trim().parse::<u64>()) {
                h.buckets.push((le, n));
            }
        } else if let Some(v) = line.strip_prefix("purchase_batch_size_sum ") {
            h.sum = v.trim().parse().unwrap_or(0.0);
        } else if let Some(v) = line.strip_prefix("purchase_batch_size_count ") {
            h.count = v.trim().parse().unwrap_or(0);
        }
    }
    h
}
