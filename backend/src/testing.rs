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

/// Create a fresh, migrated database and return its URL.
pub async fn fresh_database() -> String {
    let admin = admin_url();
    let name = format!("pp_test_{}", uuid::Uuid::new_v4().simple());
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
