//! The private-cluster mode: with no DATABASE_URL the service starts PostgreSQL itself.

#[tokio::test]
async fn a_private_cluster_starts_serves_and_stops() {
    let dir = std::env::temp_dir().join(format!("pp-private-{}", uuid::Uuid::new_v4().simple()));
    let mut cluster = tokio::task::spawn_blocking({
        let dir = dir.clone();
        move || {
            backend::infra::pg_cluster::PrivateCluster::start(&dir).expect("start private cluster")
        }
    })
    .await
    .unwrap();
    backend::infra::db::ensure_database(&cluster.url("postgres"), "priority_pass")
        .await
        .unwrap();
    let pool = backend::infra::db::pool(&cluster.url("priority_pass"), 2).unwrap();
    backend::infra::db::migrate(&pool).await.unwrap();
    let n: i64 = sqlx::query_scalar("SELECT count(*) FROM users")
        .fetch_one(&pool)
        .await
        .unwrap();
    assert_eq!(n, 0);
    pool.close().await;
    // Without the password nobody gets in, not even as the superuser on loopback; the password
    // sits in the data folder, readable by this user only.
    let psql = cluster.bindir().join("psql");
    let out = std::process::Command::new(&psql)
        .args([
            "-h",
            "127.0.0.1",
            "-p",
            &cluster.port().to_string(),
            "-U",
            "postgres",
            "-w",
            "-d",
            "postgres",
            "-c",
            "SELECT 1",
        ])
        .env_remove("PGPASSWORD")
        .env("PGPASSFILE", "/nonexistent")
        .output()
        .unwrap();
    assert!(!out.status.success(), "a password-less psql got in");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("password"), "{err}");
    use std::os::unix::fs::PermissionsExt;
    let base = cluster.pgdata().parent().unwrap().to_path_buf();
    let mode = std::fs::metadata(base.join("pg_password"))
        .unwrap()
        .permissions()
        .mode()
        & 0o777;
    assert_eq!(mode, 0o600);
    let port = cluster.port();
    tokio::task::spawn_blocking(move || cluster.stop())
        .await
        .unwrap();
    // After stop, nothing listens on the port.
    assert!(std::net::TcpStream::connect(("127.0.0.1", port)).is_err());
    let _ = std::fs::remove_dir_all(&dir);
}
