//! The private-cluster mode: with no DATABASE_URL the service starts PostgreSQL itself.

#[tokio::test]
async fn a_private_cluster_starts_serves_and_stops() {
    let dir = std::env::temp_dir().join(format!("pp-private-{}", uuid::Uuid::new_v4().simple()));
    let mut cluster = tokio::task::spawn_blocking({
        let dir = dir.clone();
        move || backend::pg_cluster::PrivateCluster::start(&dir).expect("start private cluster")
    })
    .await
    .unwrap();
    backend::db::ensure_database(&cluster.url("postgres"), "priority_pass")
        .await
        .unwrap();
    let pool = backend::db::pool(&cluster.url("priority_pass"), 2).unwrap();
    backend::db::migrate(&pool).await.unwrap();
    let n: i64 = sqlx::query_scalar("SELECT count(*) FROM users")
        .fetch_one(&pool)
        .await
        .unwrap();
    assert_eq!(n, 0);
    pool.close().await;
    let port = cluster.port();
    tokio::task::spawn_blocking(move || cluster.stop())
        .await
        .unwrap();
    // After stop, nothing listens on the port.
    assert!(std::net::TcpStream::connect(("127.0.0.1", port)).is_err());
    let _ = std::fs::remove_dir_all(&dir);
}
