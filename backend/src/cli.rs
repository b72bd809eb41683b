//! The `backend` command line: `serve` (default), `migrate`, `create-user`.

use std::io::Read;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

use crate::domain::Role;
use crate::infra::config::Config;
use crate::infra::pg_cluster::{ClusterError, PrivateCluster};
use crate::startup::Application;
use crate::state::AppState;

#[derive(Parser)]
#[command(name = "backend", about = "Priority Pass service", version)]
struct Cli {
    /// Seed the demo city into an empty database even when DATABASE_URL names it.
    #[arg(long, global = true)]
    demo: bool,
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand)]
enum Command {
    /// Serve the API and pages (default).
    Serve,
    /// Apply the migrations and exit.
    Migrate,
    /// Run a digital twin of a day on a simulated clock and print its summary.
    SimulateDay(DayArgs),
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
        return Ok(Database {
            url: url.clone(),
            cluster: None,
        });
    }
    let cluster = PrivateCluster::start(&config.data_dir)?;
    tracing::info!(pgdata = %cluster.pgdata().display(), port = cluster.port(), "started the private PostgreSQL cluster");
    Ok(Database {
        url: cluster.url("priority_pass"),
        cluster: Some(cluster),
    })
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
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("PP_LOG")
                .unwrap_or_else(|_| "info,sqlx=warn,tower_http=warn".into()),
        )
        .init();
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
        if let Err(e) = rt.block_on(crate::infra::db::ensure_database(&admin, "priority_pass")) {
            eprintln!("error: {e:#}");
            return ExitCode::from(1);
        }
    }
    config.database_url = Some(db.url.clone());
    if config.session_secret.is_empty() {
        match crate::infra::config::load_or_create_secret(&config.data_dir) {
            Ok(s) => {
                config.session_secret = s;
                tracing::info!(
                    source = %config.data_dir.join("secret").display(),
                    "session secret: from the data folder (PP_SESSION_SECRET is unset; several instances on one database must share PP_SESSION_SECRET)"
                );
            }
            Err(e) => {
                eprintln!(
                    "error: PP_SESSION_SECRET is unset and the secret file under {} cannot be used: {e}",
                    config.data_dir.display()
                );
                return ExitCode::from(2);
            }
        }
    } else {
        tracing::info!(
            source = "PP_SESSION_SECRET",
            "session secret: from the environment"
        );
    }
    let demo = cli.demo || private;
    if config.payments.is_none() {
        config.payments = Some(if demo {
            crate::infra::config::PaymentMode::Test
        } else {
            crate::infra::config::PaymentMode::Webhook
        });
    }
    match config.payment_mode() {
        crate::infra::config::PaymentMode::Test => tracing::warn!(
            "payments: the built-in TEST provider credits every top-up at once (demo only; set PP_PAYMENTS=webhook for real money)"
        ),
        crate::infra::config::PaymentMode::Webhook if config.payment_webhook_secret.is_none() => {
            tracing::warn!("payments: webhook mode, but PP_PAYMENT_WEBHOOK_SECRET is unset: every webhook is refused and top-ups stay pending")
        }
        crate::infra::config::PaymentMode::Webhook => {
            tracing::info!("payments: webhook mode (top-ups are credited by the provider's signed webhook)")
        }
    }
    let rt = tokio::runtime::Runtime::new().expect("runtime");
    let code = rt.block_on(async move {
        match cli.command.unwrap_or(Command::Serve) {
            Command::Serve => serve(config, demo).await,
            Command::SimulateDay(day) => {
                config.simulated_clock = true;
                config.worker = false;
                simulate_day(config, demo, day).await
            }
            Command::Worker => {
                let pool = crate::infra::db::pool(&db.url, 4)?;
                crate::infra::db::migrate(&pool).await?;
                let state = AppState::new(pool, config);
                // With PP_METRICS_TOKEN set, a worker serves its own `GET /metrics` on PP_BIND.
                let metrics = if state.config.metrics_token.is_some() {
                    let listener = tokio::net::TcpListener::bind(state.config.bind).await?;
                    println!(
                        "worker metrics on http://{}/metrics",
                        listener.local_addr()?
                    );
                    let app = crate::api::monitoring::router(state.clone());
                    Some(tokio::spawn(async move {
                        let _ = axum::serve(listener, app).await;
                    }))
                } else {
                    None
                };
                println!("Priority Pass worker running (Ctrl-C or SIGTERM stops it)");
                crate::worker::run_worker(state, shutdown_signal()).await;
                if let Some(m) = metrics {
                    m.abort();
                }
                Ok(ExitCode::SUCCESS)
            }
            Command::Migrate => {
                let pool = crate::infra::db::pool(&db.url, 2)?;
                crate::infra::db::migrate(&pool).await?;
                println!("migrations applied");
                Ok(ExitCode::SUCCESS)
            }
            Command::CreateUser {
                email,
                role,
                name,
                password_stdin: _,
            } => {
                let mut password = String::new();
                std::io::stdin().read_to_string(&mut password)?;
                let password = password.trim_end_matches(['\n', '\r']).to_string();
                let pool = crate::infra::db::pool(&db.url, 2)?;
                crate::infra::db::migrate(&pool).await?;
                let state = AppState::new(pool, config);
                let role = Role::parse(&role).map_err(anyhow::Error::msg)?;
                let name = if name.is_empty() {
                    email.split('@').next().unwrap_or("user").to_string()
                } else {
                    name
                };
                match crate::domain::auth::create_user(&state, &email, &password, &name, role).await
                {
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

async fn serve(config: Config, demo: bool) -> anyhow::Result<ExitCode> {
    println!("Priority Pass configuration: {config:#?}");
    let app = Application::build(config).await?;
    let state = app.state().clone();
    let port = app.port();
    crate::domain::ledger::ensure_system_accounts(
        &mut *state.pool.acquire().await?,
        state.clock.now(),
    )
    .await?;
    let host = state.config.bind.ip();
    let url = format!("http://{host}:{port}/");
    if demo {
        let info = crate::demo::seed_if_empty(&state)
            .await
            .map_err(|e| anyhow::anyhow!("demo seed: {e}"))?;
        let has_demo: bool =
            sqlx::query_scalar("SELECT EXISTS (SELECT 1 FROM users WHERE email = $1)")
                .bind(crate::demo::ADMIN_EMAIL)
                .fetch_one(&state.pool)
                .await?;
        if has_demo {
            crate::demo::print_credentials(&url, &info);
        }
    }
    println!("Priority Pass is serving on {url}");
    let (stop_tx, mut stop_rx) = tokio::sync::watch::channel(false);
    let worker = if state.config.worker {
        let s = state.clone();
        Some(tokio::spawn(async move {
            crate::worker::run_worker(s, async move {
                let _ = stop_rx.changed().await;
            })
            .await
        }))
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

/// The options of `backend simulate-day`.
#[derive(clap::Args)]
struct DayArgs {
    /// The city's local day, YYYY-MM-DD (default: tomorrow in the city, PP_CITY_TZ).
    #[arg(long)]
    date: Option<String>,
    /// Comma-separated zone codes (default: all).
    #[arg(long, value_delimiter = ',')]
    zones: Option<Vec<String>>,
    /// Urgency scenario 1-3 of the synthetic population (default: each zone's policy).
    #[arg(long)]
    scenario: Option<u8>,
    /// Local hours to simulate, e.g. 7-10 (from inclusive, to exclusive; default 0-24).
    #[arg(long)]
    hours: Option<String>,
    #[arg(long)]
    seed: Option<u64>,
    /// A built-in city: `demo` (the demo's 12 zones) or `manhattan` (318 zones, seeded if
    /// missing); --zones then picks among its zones (default: every zone of the database).
    #[arg(long)]
    city: Option<String>,
}

async fn simulate_day(config: Config, demo: bool, day: DayArgs) -> anyhow::Result<ExitCode> {
    let DayArgs {
        date,
        zones,
        scenario,
        hours,
        seed,
        city,
    } = day;
    use std::io::Write;
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::Arc;
    let (from_hour, to_hour) = match hours.as_deref() {
        None => (None, None),
        Some(h) => {
            let (a, b) = h
                .split_once('-')
                .ok_or_else(|| anyhow::anyhow!("--hours is FROM-TO, e.g. 7-10"))?;
            (
                Some(a.trim().parse::<u32>()?),
                Some(b.trim().parse::<u32>()?),
            )
        }
    };
    let url = config.database_url.clone().unwrap();
    crate::infra::db::migrate(&crate::infra::db::pool(&url, 2)?).await?;
    let pool = crate::infra::db::rehearsal_pool(&url, config.db_pool_size)?;
    let state = AppState::new(pool, config);
    crate::domain::ledger::ensure_system_accounts(
        &mut *state.pool.acquire().await?,
        state.clock.now(),
    )
    .await?;
    if demo {
        crate::demo::seed_if_empty(&state)
            .await
            .map_err(|e| anyhow::anyhow!("demo seed: {e}"))?;
    }
    // Tomorrow in the city (a local day).
    let date = date.unwrap_or_else(|| {
        (state.config.city_tz.date_of(state.clock.now()) + chrono::Duration::days(1)).to_string()
    });
    let req = crate::simulate::SimRequest {
        date: date.clone(),
        zones,
        scenario,
        from_hour,
        to_hour,
        seed,
        city,
    };
    let cancel = Arc::new(AtomicBool::new(false));
    let c2 = cancel.clone();
    tokio::spawn(async move {
        let _ = tokio::signal::ctrl_c().await;
        eprintln!("\ncancelling after the current zone-hour...");
        c2.store(true, Ordering::SeqCst);
    });
    let t0 = std::time::Instant::now();
    let progress = move |done: usize, total: usize| {
        let width = 40;
        let filled = done * width / total.max(1);
        eprint!(
            "\r[{}{}] {done}/{total} zone-hours  {:.1} s",
            "#".repeat(filled),
            "-".repeat(width - filled),
            t0.elapsed().as_secs_f64()
        );
        let _ = std::io::stderr().flush();
    };
    let c3 = cancel.clone();
    let res = crate::simulate::run_day(&state, &req, &progress, &move || c3.load(Ordering::SeqCst))
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    eprintln!();
    let s = &res.summary;
    println!(
        "Simulated day {date} ({}){}",
        state.config.city_tz.name(),
        if cancel.load(Ordering::SeqCst) {
            " (cancelled: partial)"
        } else {
            ""
        }
    );
    println!("  zone-hours                      {:>12}", s.zone_hours);
    println!("  trips                           {:>12}", s.trips);
    println!("  passes sold                     {:>12}", s.passes);
    println!("  granted vehicles' trips         {:>12}", s.granted);
    println!("  realized gamma                  {:>12.4}", s.gamma);
    println!(
        "  mean price                      {:>12.2} $",
        s.mean_price_usd
    );
    println!(
        "  revenue                         {:>12.2} $",
        s.revenue_usd
    );
    println!(
        "  rebates paid                    {:>12.2} $",
        s.rebates_paid_usd
    );
    println!("  city part                       {:>12.2} $", s.city_usd);
    println!(
        "  mean delay change, entitled     {:>12.2} s/km",
        s.mean_delay_change_entitled_s_per_km
    );
    println!(
        "  mean delay change, non-entitled {:>12.2} s/km",
        s.mean_delay_change_non_entitled_s_per_km
    );
    println!(
        "  time value gained               {:>12.2} $/day",
        s.time_value_usd_per_day
    );
    println!(
        "  users' net (time - paid + rebates) {:>9.2} $/day",
        s.users_net_usd_per_day
    );
    println!(
        "  welfare (users' net + city)     {:>12.2} $/day",
        s.welfare_usd_per_day
    );
    println!("  wall time                       {:>12.1} s", s.wall_s);
    for (worker, n) in &res.workers {
        println!("  zone-hours by {worker:<20} {n:>9}");
    }
    let p = &res.phases;
    println!("Time by phase [s] (settling and buying run beside the simulations):");
    for (name, v) in [
        ("plan (zones, prices, drivers, grants)", p.plan_s),
        ("buy (arrivals, decisions, quotes, purchases)", p.buy_s),
        ("feeds and queueing", p.feeds_s),
        ("simulate (grid_sim, all processes)", p.simulate_s),
        ("detections", p.detections_s),
        ("settle", p.settle_s),
        ("simulating beside settling and buying", p.overlap_s),
    ] {
        println!("  phase {name:<46} {v:>8.1}");
    }
    if !res.skipped_hours.is_empty() {
        println!("  skipped hours: {}", res.skipped_hours.len());
    }
    println!("Delay change [s/km] by urgency (median, mean net $):");
    for g in &res.by_urgency {
        println!(
            "  {:<12} n={:>6}  median {:>7.2}  net {:>7.3}",
            g.group, g.delay_change_s_per_km.n, g.delay_change_s_per_km.median, g.mean_net_usd
        );
    }
    println!("Delay change [s/km] by income (median, mean net $):");
    for g in &res.by_income {
        println!(
            "  {:<12} n={:>6}  median {:>7.2}  net {:>7.3}",
            g.group, g.delay_change_s_per_km.n, g.delay_change_s_per_km.median, g.mean_net_usd
        );
    }
    Ok(ExitCode::SUCCESS)
}
