//! The suite cleans up after itself: every test process drops the stale test databases of its
//! server first (a suite run leaves about 3 GB of them), but never one that is in use or new.

use sqlx::Connection;

async fn exists(admin: &str, name: &str) -> bool {
    let mut c = sqlx::PgConnection::connect(admin).await.unwrap();
    let e: bool =
        sqlx::query_scalar("SELECT EXISTS (SELECT 1 FROM pg_database WHERE datname = $1)")
            .bind(name)
            .fetch_one(&mut c)
            .await
            .unwrap();
    c.close().await.unwrap();
    e
}

#[tokio::test]
async fn stale_test_databases_are_dropped_unless_in_use_or_new() {
    use backend::infra::db::{ensure_database, with_database};
    use backend::testing::{drop_stale_test_databases, STALE_TEST_DATABASE_SECS};
    let admin = backend::testing::admin_url();
    let now = chrono::Utc::now().timestamp();
    let id = || uuid::Uuid::new_v4().simple().to_string();
    let stale = format!("pp_test_{}_{}", now - STALE_TEST_DATABASE_SECS - 60, id());
    let busy = format!("pp_test_{}_{}", now - STALE_TEST_DATABASE_SECS - 60, id());
    let recent = format!("pp_test_{}_{}", now - 60, id());
    let untimed = format!("pp_test_{}", id());
    let other = format!("pp_kept_{}", id());
    for name in [&stale, &busy, &recent, &untimed, &other] {
        ensure_database(&admin, name).await.unwrap();
    }
    let busy_conn = sqlx::PgConnection::connect(&with_database(&admin, &busy))
        .await
        .unwrap();

    let dropped = drop_stale_test_databases(&admin).await.unwrap();

    assert!(dropped >= 2, "dropped {dropped}");
    assert!(!exists(&admin, &stale).await, "a stale database stays");
    assert!(
        !exists(&admin, &untimed).await,
        "a database named without its time stays"
    );
    assert!(exists(&admin, &busy).await, "a database in use was dropped");
    assert!(exists(&admin, &recent).await, "a new database was dropped");
    assert!(
        exists(&admin, &other).await,
        "a database not named pp_test_ was dropped"
    );

    busy_conn.close().await.unwrap();
    let mut c = sqlx::PgConnection::connect(&admin).await.unwrap();
    for name in [&busy, &recent, &other] {
        sqlx::query(&format!("DROP DATABASE {name}"))
            .execute(&mut c)
            .await
            .unwrap();
    }
    c.close().await.unwrap();
}
