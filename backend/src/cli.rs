//! The `backend` command line: `serve` (default), `migrate`, `create-user`.

use std::io::Read;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

use crate::config::Config;
use crate::domain::Role;
use crate::pg_cluster::{ClusterError, PrivateCluster};
use crate::startup::{AppState, Application};

#[derive(Parser)]
#[command(name = "backend", about = "Priority Pass service", version)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand)]
enum Command {
    /// Serve the API and pages (default).
    Serve,
    /// Apply the migrations and exit.
    Migrate,
    /// Run the background worker alone (settlements, forecasts, rebate expiry) against DATABASE_URL.
    Worker,
    /// Create a user (the password is read from standard input).
    CreateUser {
        #[arg(long)]
        email: String,
        #[arg(long, value_parser = ["admin", "finance", "driver"])]
        role: String,
        #[arg(long, default_value = "")]
        name: String,
        /// Read the password from standard input (required).
        #[arg(long, required = true)]
        password_stdin: bool,
    },
}

/// The database to use: `DATABASE_URL`, or a private cluster under the data folder.
pub struct Database {
    pub url: String,
    pub cluster: Option<PrivateCluster>,
}

pub fn open_database(config: &Config) -> Result<Database, ClusterError> {
    if let Some(url) = &config.database_url {
        return Ok(Database { url: url.clone(), cluster: None });
    }
    let cluster = PrivateCluster::start(&config.data_dir)?;
    tracing::info!(pgdata = %cluster.pgdata().display(), port = cluster.port(), "started the private PostgreSQL cluster");
    Ok(Database { url: cluster.url("priority_pass"), cluster: Some(cluster) })
}

async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    tokio::select! { _ = ctrl_c => {}, _ = term => {} }
    tracing::info!("shutting down");
}

pub fn main() -> ExitCode {
    tracing_subscriber::fmt().with_env_filter(tracing_subscriber::EnvFilter::try_from_env("PP_LOG").unwrap_or_else(|_| "info,sqlx=warn,tower_http=warn".into())).init();
    let cli = Cli::parse();
    let mut config = match Config::from_env() {
        Ok(c) => c,
        Err(e) => {
            eprintln!("configuration error: {e}");
            return ExitCode::from(2);
        }
    };
    let mut db = match open_database(&config) {
        Ok(d) => d,
        Err(e @ (ClusterError::NoBinaries | ClusterError::NoPostgresUser)) => {
            eprintln!("error: {e}");
            return ExitCode::from(2);
        }
        Err(e) => {
            eprintln!("error: could not start the private PostgreSQL cluster: {e}");
            return ExitCode::from(1);
        }
    };
    let private = db.cluster.is_some();
    if private {
        // The private cluster's database is created on first start.
        let admin = db.cluster.as_ref().unwrap().url("postgres");
        let rt = tokio::runtime::Runtime::new().expect("runtime");
        if let Err(e) = rt.block_on(crate::db::ensure_database(&admin, "priority_pass")) {
            eprintln!("error: {e:#}");
            return ExitCode::from(1);
        }
    }
    config.database_url = Some(db.url.clone());
    if config.session_secret.is_empty() {
        config.session_secret = crate::auth::new_token("");
        tracing::warn!("PP_SESSION_SECRET is unset: using a random secret (sessions end at restart)");
    }
    let rt = tokio::runtime::Runtime::new().expect("runtime");
    let code = rt.block_on(async move {
        match cli.command.unwrap_or(Command::Serve) {
            Command::Serve => serve(config, private).await,
            Command::Worker => {
                let pool = crate::db::pool(&db.url, 4)?;
                crate::db::migrate(&pool).await?;
                let state = AppState::new(pool, config);
                println!("Priority Pass worker running (Ctrl-C or SIGTERM stops it)");
                crate::jobs::run_worker(state, shutdown_signal()).await;
                Ok(ExitCode::SUCCESS)
            }
            Command::Migrate => {
                let pool = crate::db::pool(&db.url, 2)?;
                crate::db::migrate(&pool).await?;
                println!("migrations applied");
                Ok(ExitCode::SUCCESS)
            }
            Command::CreateUser { email, role, name, password_stdin: _ } => {
                let mut password = String::new();
                std::io::stdin().read_to_string(&mut password)?;
                let password = password.trim_end_matches(['\n', '\r']).to_string();
                let pool = crate::db::pool(&db.url, 2)?;
                crate::db::migrate(&pool).await?;
                let state = AppState::new(pool, config);
                let role = Role::parse(&role).map_err(anyhow::Error::msg)?;
                let name = if name.is_empty() { email.split('@').next().unwrap_or("user").to_string() } else { name };
                match crate::auth::create_user(&state, &email, &password, &name, role).await {
                    Ok(u) => {
                        println!("created {} {} ({})", u.role.as_str(), u.email, u.id);
                        Ok(ExitCode::SUCCESS)
                    }
                    Err(e) => {
                        eprintln!("error: {e}");
                        Ok(ExitCode::from(2))
                    }
                }
            }
        }
    });
    if let Some(c) = db.cluster.as_mut() {
        c.stop();
    }
    match code {
        Ok(c) => c,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(1)
        }
    }
}

async fn serve(config: Config, _private: bool) -> anyhow::Result<ExitCode> {
    println!("Priority Pass configuration: {config:#?}");
    let app = Application::build(config).await?;
    let state = app.state().clone();
    let port = app.port();
    crate::ledger::ensure_system_accounts(&mut *state.pool.acquire().await?, state.clock.now()).await?;
    let host = state.config.bind.ip();
    println!("Priority Pass is serving on http://{host}:{port}/");
    let (stop_tx, mut stop_rx) = tokio::sync::watch::channel(false);
    let worker = if state.config.worker {
        let s = state.clone();
        Some(tokio::spawn(async move { crate::jobs::run_worker(s, async move { let _ = stop_rx.changed().await; }).await }))
    } else {
        None
    };
    app.run_until(shutdown_signal()).await?;
    let _ = stop_tx.send(true);
    if let Some(w) = worker {
        let _ = w.await;
    }
    Ok(ExitCode::SUCCESS)
}
