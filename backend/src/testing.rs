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
