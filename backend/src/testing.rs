//! Test support shared by the backend's integration tests and the end-to-end suite: a database
//! server (`DATABASE_URL`, or one private cluster per test process) and a fresh database per test.

use std::sync::OnceLock;

use crate::infra::pg_cluster::PrivateCluster;

static CLUSTER: OnceLock<Result<PrivateCluster, String>> = OnceLock::new();

/// URL of a maintenance database on the test server: `DATABASE_URL` when set, else a private
/// cluster started once per test process (and stopped when the process exits).
pub fn admin_url() -> String {
    if let Ok(u) = std::env::var("DATABASE_URL") {
        if !u.trim().is_empty() {
            return u;
        }
    }
    let c = CLUSTER.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("pp-test-cluster-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let c = PrivateCluster::start(&dir).map_err(|e| e.to_string())?;
        c.stop_when_process_exits(std::process::id())
            .map_err(|e| e.to_string())?;
        Ok(c)
    });
    match c {
        Ok(c) => c.url("postgres"),
        Err(e) => panic!("no DATABASE_URL and the private PostgreSQL cluster could not start: {e}"),
    }
}

/// Test databases older than this are dropped by the next test process that starts (unless a
/// connection still uses one). No test runs for an hour; every suite run leaves its databases
/// behind (a session's runs once left 347 of them, 4.1 GB), and on a shared server they fill the disk.
pub const STALE_TEST_DATABASE_SECS: i64 = 3600;

static SWEPT: tokio::sync::OnceCell<()> = tokio::sync::OnceCell::const_new();

/// The name of a fresh test database created at `unix_secs`: `pp_test_<secs>_<uuid>`.
fn test_database_name(unix_secs: i64) -> String {
    format!("pp_test_{unix_secs}_{}", uuid::Uuid::new_v4().simple())
}

/// Whether the test database `name` is stale at `now_secs`: created more than
/// [`STALE_TEST_DATABASE_SECS`] before, or named without its creation time (the names before
/// `pp_test_<secs>_<uuid>`). Databases not named `pp_test_...` never are.
pub fn is_stale_test_database(name: &str, now_secs: i64) -> bool {
    let Some(rest) = name.strip_prefix("pp_test_") else {
        return false;
    };
    match rest.split_once('_').map(|(t, _)| t.parse::<i64>()) {
        Some(Ok(created)) => now_secs - created > STALE_TEST_DATABASE_SECS,
        _ => true,
    }
}

/// Drop the stale test databases of the server at `admin` (see [`is_stale_test_database`]);
/// returns how many were dropped. A database with a connection is left alone (`DROP DATABASE`
/// without `FORCE` refuses it), so another test process's databases are safe.
pub async fn drop_stale_test_databases(admin: &str) -> anyhow::Result<usize> {
    use sqlx::{Connection, Executor};
    let mut conn =
        sqlx::PgConnection::connect_with(&crate::infra::db::connect_options(admin)?).await?;
    let now: i64 = sqlx::query_scalar("SELECT extract(epoch FROM now())::bigint")
        .fetch_one(&mut conn)
        .await?;
    let names: Vec<String> =
        sqlx::query_scalar("SELECT datname FROM pg_database WHERE datname LIKE 'pp\\_test\\_%'")
            .fetch_all(&mut conn)
            .await?;
    let mut dropped = 0;
    for name in names.iter().filter(|n| is_stale_test_database(n, now)) {
        if !crate::infra::db::is_plain_database_name(name) {
            continue;
        }
        if conn
            .execute(format!("DROP DATABASE IF EXISTS {name}").as_str())
            .await
            .is_ok()
        {
            dropped += 1;
        }
    }
    conn.close().await?;
    Ok(dropped)
}

/// Create a fresh, migrated database and return its URL. The first call of a test process
/// drops the server's stale test databases first.
pub async fn fresh_database() -> String {
    let admin = admin_url();
    SWEPT
        .get_or_init(|| async {
            if let Err(e) = drop_stale_test_databases(&admin).await {
                eprintln!("stale test databases not dropped: {e}");
            }
        })
        .await;
    let name = test_database_name(chrono::Utc::now().timestamp());
    crate::infra::db::ensure_database(&admin, &name)
        .await
        .expect("create test database");
    let url = crate::infra::db::with_database(&admin, &name);
    let pool = crate::infra::db::pool(&url, 2).expect("pool");
    crate::infra::db::migrate(&pool).await.expect("migrate");
    pool.close().await;
    url
}

/// The generic plan (the one a connection caches from a statement's sixth execution) that a
/// connection of `pool` makes for `sql`, whose parameters have the types `types` (as in
/// `PREPARE`), explained with the arguments `args` (as in `EXECUTE`).
pub async fn generic_plan(pool: &sqlx::PgPool, types: &str, sql: &str, args: &str) -> String {
    use sqlx::Executor;
    let mut c = pool.acquire().await.expect("a connection");
    c.execute("SET plan_cache_mode = force_generic_plan")
        .await
        .expect("plan_cache_mode");
    c.execute(format!("PREPARE planned({types}) AS {sql}").as_str())
        .await
        .expect("PREPARE");
    let plan: Vec<String> = sqlx::query_scalar(&format!("EXPLAIN EXECUTE planned({args})"))
        .fetch_all(&mut *c)
        .await
        .expect("EXPLAIN EXECUTE");
    c.execute("DEALLOCATE planned; RESET plan_cache_mode")
        .await
        .expect("DEALLOCATE");
    plan.join("\n")
}

/// Quotes as the planner sees them at a zone-hour's late sales (zone `PLAN`, an hour two hours
/// from now): 200,000 used quotes of one driver (a primary key of two levels) and none open when
/// `quotes` is vacuumed and analyzed; then one open quote each of four other drivers. The partial
/// indexes of open quotes look empty, so a generic plan that may scan one of them will.
pub async fn quotes_that_look_closed(pool: &sqlx::PgPool) {
    for sql in [
        "INSERT INTO zones (code, name, grid_row, grid_col, intersections, created_at, updated_at)
         VALUES ('PLAN', 'plan', 0, 0, 9, now(), now())",
        "INSERT INTO slots (zone, start_at, end_at, price_cents, capacity, sold, held, tau, status, updated_at)
         VALUES ('PLAN', date_trunc('hour', now()) + interval '2 hours', date_trunc('hour', now()) + interval '3 hours',
                 100, 300000, 200000, 4, 0.8, 'published', now())",
        // One driver's 200,000 used quotes, and one quote each of four other drivers.
        "WITH u AS (INSERT INTO users (id, email, name, role, password_hash, created_at)
                    SELECT gen_random_uuid(), 'q' || i || '@plan.example', 'q', 'driver', 'x', now()
                    FROM generate_series(1, 5) i RETURNING id),
              v AS (INSERT INTO vehicles (id, user_id, plate, created_at)
                    SELECT gen_random_uuid(), u.id, upper('Q' || substr(md5(u.id::text), 1, 8)), now()
                    FROM u RETURNING id, user_id),
              n AS (SELECT v.*, row_number() OVER (ORDER BY v.id) AS k FROM v)
         INSERT INTO quotes (id, user_id, vehicle_id, zone, start_at, price_cents, status, created_at, expires_at)
         SELECT gen_random_uuid(), n.user_id, n.id, 'PLAN', date_trunc('hour', now()) + interval '2 hours', 100,
                'used', now(), now() + interval '5 minutes'
         FROM n CROSS JOIN generate_series(1, 200000) i WHERE n.k = 1 OR i = 1",
        "VACUUM ANALYZE quotes",
        "UPDATE quotes SET status = 'open' WHERE vehicle_id IN
             (SELECT vehicle_id FROM quotes GROUP BY vehicle_id HAVING count(*) = 1)",
    ] {
        sqlx::query(sql).execute(pool).await.expect("quotes that look closed");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_test_databases_past_the_hour_or_without_a_time_are_stale() {
        let now = 1_800_000_000;
        let fresh = test_database_name(now - 10);
        assert!(fresh.len() <= 63, "{fresh}: longer than PostgreSQL's names");
        assert!(!is_stale_test_database(&fresh, now));
        assert!(!is_stale_test_database(
            &test_database_name(now - STALE_TEST_DATABASE_SECS),
            now
        ));
        assert!(is_stale_test_database(
            &test_database_name(now - STALE_TEST_DATABASE_SECS - 1),
            now
        ));
        assert!(is_stale_test_database(
            "pp_test_0f3a9c2e6b1d4e7f8a9b0c1d2e3f4a5b",
            now
        ));
        for kept in ["postgres", "priority_pass", "pp_testing", "pp_demo_1"] {
            assert!(!is_stale_test_database(kept, now), "{kept}");
        }
    }
}
