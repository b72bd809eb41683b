//! A simulated day shared by many processes: `backend simulate-day` queues each zone-hour as a
//! job; `backend worker` processes on the same database claim them (`FOR UPDATE SKIP LOCKED`).
//! One worker is killed mid-way and one claim is abandoned on purpose (a crashed worker): the day
//! still finishes, each zone-hour is done once, and the summary is the one-process day's. The day
//! is a slice of the city-size one (`--city manhattan`): 14 of its zones, more than its 12 driver
//! groups, so that zones share drivers (bought and settled in order), over two hours (the first
//! hour settled while the second is simulated).

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use e2e::backend_binary;

/// The environment of every process of one day (one database).
fn env(database_url: &str, data_dir: &std::path::Path) -> Vec<(String, String)> {
    vec![
        ("DATABASE_URL".into(), database_url.into()),
        ("PP_SWEEP".into(), "small".into()),
        ("PP_SESSION_SECRET".into(), "e2e-secret".into()),
        ("PP_DATA_DIR".into(), data_dir.display().to_string()),
        ("PP_LOG".into(), "warn".into()),
        ("PP_ZONE_HOUR_LEASE_S".into(), "2".into()),
        // A worker's own `/metrics` stays off (PP_METRICS_TOKEN unset), so no port is needed.
    ]
}

fn command(env: &[(String, String)], args: &[&str]) -> Command {
    let mut c = Command::new(backend_binary());
    c.args(args)
        .env_clear()
        .envs(std::env::vars().filter(|(k, _)| k == "PATH" || k == "HOME" || k == "TMPDIR"))
        .envs(env.iter().cloned());
    c
}

const DAY: &[&str] = &[
    "simulate-day",
    "--demo",
    "--city",
    "manhattan",
    "--zones",
    "M08-01,M08-02,M08-03,M08-04,M08-05,M08-06,M08-07,M08-08,M08-09,M08-10,M08-11,M08-12,M08-13,M08-14",
    "--hours",
    "8-10",
    "--seed",
    "5",
];
/// 14 zones x 2 hours.
const ZONE_HOURS: i64 = 28;

/// The summary lines of the day's output, without what depends on who ran it (wall time, the
/// processes' names, the time by phase).
fn summary(stdout: &str) -> Vec<String> {
    stdout
        .lines()
        .filter(|l| {
            l.starts_with("  ")
                && !l.contains("wall time")
                && !l.contains("zone-hours by")
                && !l.contains(" so far)")
                && !l.starts_with("  phase ")
        })
        .map(str::to_string)
        .collect()
}

fn workers_of(stdout: &str) -> Vec<(String, i64)> {
    stdout
        .lines()
        .filter_map(|l| l.trim().strip_prefix("zone-hours by "))
        .map(|l| {
            let mut it = l.split_whitespace();
            (
                it.next().unwrap().to_string(),
                it.next().unwrap().parse().unwrap(),
            )
        })
        .collect()
}

struct Killed(Vec<Child>);
impl Drop for Killed {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

#[tokio::test]
async fn a_day_on_two_workers_with_one_killed_and_one_claim_abandoned_equals_the_one_process_day() {
    // The day in one process.
    let tmp = std::env::temp_dir().join(format!("pp-workers-{}", std::process::id()));
    let alone_env = env(&backend::testing::fresh_database().await, &tmp.join("a"));
    let out = command(&alone_env, DAY).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let alone = String::from_utf8(out.stdout).unwrap();
    let alone_workers = workers_of(&alone);
    assert_eq!(alone_workers.len(), 1, "{alone}");
    assert_eq!(
        alone_workers[0].1, ZONE_HOURS,
        "14 zones x 2 hours: {alone}"
    );

    // The same day with two workers beside it.
    let url = backend::testing::fresh_database().await;
    let shared_env = env(&url, &tmp.join("b"));
    let mut workers = Killed(Vec::new());
    for _ in 0..2 {
        workers.0.push(
            command(&shared_env, &["worker"])
                .stdout(Stdio::null())
                .stderr(Stdio::inherit())
                .spawn()
                .unwrap(),
        );
    }
    let victim = workers.0[0].id();
    let day = command(&shared_env, DAY)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let pool = backend::infra::db::pool(&url, 2).unwrap();
    // A crashed worker: claim the first queued zone-hour and never finish it.
    let t0 = Instant::now();
    let abandoned: i64 = loop {
        let id: Option<i64> = sqlx::query_scalar(
            "UPDATE jobs SET status = 'running', attempts = attempts + 1, locked_until = now() + make_interval(secs => lease_s)
             WHERE id = (SELECT id FROM jobs WHERE kind = 'zone_hour' AND status = 'queued' ORDER BY id FOR UPDATE SKIP LOCKED LIMIT 1)
             RETURNING id",
        )
        .fetch_optional(&pool)
        .await
        .unwrap_or(None);
        if let Some(id) = id {
            break id;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(600),
            "no zone-hour was queued"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    };
    // Kill the first worker once it has simulated a zone-hour (SIGKILL, mid-day).
    let victim_name = format!("%:{victim}");
    loop {
        let n: i64 =
            sqlx::query_scalar("SELECT count(*) FROM zone_hour_results WHERE worker LIKE $1")
                .bind(&victim_name)
                .fetch_one(&pool)
                .await
                .unwrap();
        let total: i64 = sqlx::query_scalar("SELECT count(*) FROM zone_hour_results")
            .fetch_one(&pool)
            .await
            .unwrap();
        if n > 0 || total >= ZONE_HOURS / 2 {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(600),
            "the day did not progress"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let _ = workers.0[0].kill();
    let _ = workers.0[0].wait();
    let out = tokio::task::spawn_blocking(move || day.wait_with_output())
        .await
        .unwrap()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let shared = String::from_utf8(out.stdout).unwrap();

    // Same day, whoever ran its zone-hours.
    assert_eq!(summary(&shared), summary(&alone), "{shared}\n---\n{alone}");
    assert!(summary(&alone).len() >= 10, "{alone}");
    // Each zone-hour once; more than one process took part.
    let by: Vec<(String, i64)> = workers_of(&shared);
    assert_eq!(by.iter().map(|w| w.1).sum::<i64>(), ZONE_HOURS, "{shared}");
    assert!(by.len() >= 2, "only one process simulated: {shared}");
    let results: i64 = sqlx::query_scalar("SELECT count(*) FROM zone_hour_results")
        .fetch_one(&pool)
        .await
        .unwrap();
    assert_eq!(results, ZONE_HOURS);
    // Each zone-hour settled once, and the ledger balances.
    let settled: i64 =
        sqlx::query_scalar("SELECT count(*) FROM settlements WHERE zone LIKE 'M08-%'")
            .fetch_one(&pool)
            .await
            .unwrap();
    assert_eq!(settled, ZONE_HOURS);
    let (unbalanced, off) = backend::domain::ledger::audit(&mut pool.acquire().await.unwrap())
        .await
        .unwrap();
    assert_eq!((unbalanced, off), (0, 0));
    // The abandoned claim was retaken after its lease and finished.
    let (status, attempts): (String, i32) =
        sqlx::query_as("SELECT status, attempts FROM jobs WHERE id = $1")
            .bind(abandoned)
            .fetch_one(&pool)
            .await
            .unwrap();
    assert_eq!(status, "done");
    assert!(attempts >= 2, "attempts {attempts}");
    let pending: i64 = sqlx::query_scalar(
        "SELECT count(*) FROM jobs WHERE kind = 'zone_hour' AND status <> 'done'",
    )
    .fetch_one(&pool)
    .await
    .unwrap();
    assert_eq!(pending, 0);
    let _ = std::fs::remove_dir_all(&tmp);
}
