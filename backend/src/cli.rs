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

fn init_tracing() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("PP_LOG")
                .unwrap_or_else(|_| "info,sqlx=warn,tower_http=warn".into()),
        )
        .init();
}

/// A start-up failure: its message and exit code (2: the operator's configuration, 1: other).
struct Fatal(u8, String);

pub fn main() -> ExitCode {
    init_tracing();
    let cli = Cli::parse();
    let (config, mut db) = match prepare(cli.demo) {
        Ok(p) => p,
        Err(Fatal(code, msg)) => {
            eprintln!("{msg}");
            return ExitCode::from(code);
        }
    };
    let demo = cli.demo || db.cluster.is_some();
    let rt = tokio::runtime::Runtime::new().expect("runtime");
    let code = rt.block_on(run(
        cli.command.unwrap_or(Command::Serve),
        config,
        demo,
        &db.url,
    ));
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

/// The configuration (environment, database, session secret, payment mode) and the database,
/// started as a private cluster when `DATABASE_URL` is unset.
fn prepare(demo_flag: bool) -> Result<(Config, Database), Fatal> {
    let mut config =
        Config::from_env().map_err(|e| Fatal(2, format!("configuration error: {e}")))?;
    let db = match open_database(&config) {
        Ok(d) => d,
        Err(e @ (ClusterError::NoBinaries | ClusterError::NoPostgresUser)) => {
            return Err(Fatal(2, format!("error: {e}")))
        }
        Err(e) => {
            return Err(Fatal(
                1,
                format!("error: could not start the private PostgreSQL cluster: {e}"),
            ))
        }
    };
    if let Some(cluster) = &db.cluster {
        // The private cluster's database is created on first start.
        let admin = cluster.url("postgres");
        let rt = tokio::runtime::Runtime::new().expect("runtime");
        rt.block_on(crate::infra::db::ensure_database(&admin, "priority_pass"))
            .map_err(|e| Fatal(1, format!("error: {e:#}")))?;
    }
    config.database_url = Some(db.url.clone());
    resolve_session_secret(&mut config)?;
    choose_payments(&mut config, demo_flag || db.cluster.is_some());
    Ok((config, db))
}

/// `PP_SESSION_SECRET`, else the data folder's secret file (created on first start).
fn resolve_session_secret(config: &mut Config) -> Result<(), Fatal> {
    if !config.session_secret.is_empty() {
        tracing::info!(
            source = "PP_SESSION_SECRET",
            "session secret: from the environment"
        );
        return Ok(());
    }
    match crate::infra::config::load_or_create_secret(&config.data_dir) {
        Ok(s) => {
            config.session_secret = s;
            tracing::info!(
                source = %config.data_dir.join("secret").display(),
                "session secret: from the data folder (PP_SESSION_SECRET is unset; several instances on one database must share PP_SESSION_SECRET)"
            );
            Ok(())
        }
        Err(e) => Err(Fatal(
            2,
            format!(
                "error: PP_SESSION_SECRET is unset and the secret file under {} cannot be used: {e}",
                config.data_dir.display()
            ),
        )),
    }
}

/// The payment mode: `PP_PAYMENTS`, else the test provider for a demo and the webhook otherwise;
/// the log says which, and warns about the test provider and a webhook without its secret.
fn choose_payments(config: &mut Config, demo: bool) {
    use crate::infra::config::PaymentMode;
    if config.payments.is_none() {
        config.payments = Some(if demo {
            PaymentMode::Test
        } else {
            PaymentMode::Webhook
        });
    }
    match config.payment_mode() {
        PaymentMode::Test => tracing::warn!(
            "payments: the built-in TEST provider credits every top-up at once (demo only; set PP_PAYMENTS=webhook for real money)"
        ),
        PaymentMode::Webhook if config.payment_webhook_secret.is_none() => {
            tracing::warn!("payments: webhook mode, but PP_PAYMENT_WEBHOOK_SECRET is unset: every webhook is refused and top-ups stay pending")
        }
        PaymentMode::Webhook => {
            tracing::info!("payments: webhook mode (top-ups are credited by the provider's signed webhook)")
        }
    }
}

/// Run one command against the database at `url`.
async fn run(
    command: Command,
    mut config: Config,
    demo: bool,
    url: &str,
) -> anyhow::Result<ExitCode> {
    match command {
        Command::Serve => serve(config, demo).await,
        Command::SimulateDay(day) => {
            config.simulated_clock = true;
            config.worker = false;
            simulate_day(config, demo, day).await
        }
        Command::Worker => worker(config, url).await,
        Command::Migrate => {
            let pool = crate::infra::db::pool(url, 2)?;
            crate::infra::db::migrate(&pool).await?;
            println!("migrations applied");
            Ok(ExitCode::SUCCESS)
        }
        Command::CreateUser {
            email,
            role,
            name,
            password_stdin: _,
        } => create_user(config, url, email, role, name).await,
    }
}

/// `backend worker`: the job worker alone; with `PP_METRICS_TOKEN` set it serves its own
/// `GET /metrics` on `PP_BIND`.
async fn worker(config: Config, url: &str) -> anyhow::Result<ExitCode> {
    let pool = crate::infra::db::pool(url, 4)?;
    crate::infra::db::migrate(&pool).await?;
    let state = AppState::new(pool, config);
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

/// `backend create-user`: the password is read from standard input.
async fn create_user(
    config: Config,
    url: &str,
    email: String,
    role: String,
    name: String,
) -> anyhow::Result<ExitCode> {
    let mut password = String::new();
    std::io::stdin().read_to_string(&mut password)?;
    let password = password.trim_end_matches(['\n', '\r']).to_string();
    let pool = crate::infra::db::pool(url, 2)?;
    crate::infra::db::migrate(&pool).await?;
    let state = AppState::new(pool, config);
    let role = Role::parse(&role).map_err(anyhow::Error::msg)?;
    let name = if name.is_empty() {
        email.split('@').next().unwrap_or("user").to_string()
    } else {
        name
    };
    let made = crate::domain::auth::create_user(
        &state.pool,
        &email,
        &password,
        &name,
        role,
        state.clock.now(),
    )
    .await;
    match made.map_err(crate::api::error::AppError::from) {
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

/// `--hours FROM-TO` as (from, to) local hours.
fn parse_hours(hours: Option<&str>) -> anyhow::Result<(Option<u32>, Option<u32>)> {
    let Some(h) = hours else {
        return Ok((None, None));
    };
    let (a, b) = h
        .split_once('-')
        .ok_or_else(|| anyhow::anyhow!("--hours is FROM-TO, e.g. 7-10"))?;
    Ok((
        Some(a.trim().parse::<u32>()?),
        Some(b.trim().parse::<u32>()?),
    ))
}

/// The state of a rehearsal: migrated database, a pool without synchronous commits, the system
/// accounts, and the demo city when asked.
async fn rehearsal_state(config: Config, demo: bool) -> anyhow::Result<AppState> {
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
    Ok(state)
}

/// A progress bar of zone-hours on standard error.
fn progress_bar() -> impl Fn(usize, usize) + Send + Sync {
    use std::io::Write;
    let t0 = std::time::Instant::now();
    move |done: usize, total: usize| {
        let width = 40;
        let filled = done * width / total.max(1);
        eprint!(
            "\r[{}{}] {done}/{total} zone-hours  {:.1} s",
            "#".repeat(filled),
            "-".repeat(width - filled),
            t0.elapsed().as_secs_f64()
        );
        let _ = std::io::stderr().flush();
    }
}

async fn simulate_day(config: Config, demo: bool, day: DayArgs) -> anyhow::Result<ExitCode> {
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::Arc;
    let (from_hour, to_hour) = parse_hours(day.hours.as_deref())?;
    let state = rehearsal_state(config, demo).await?;
    // Tomorrow in the city (a local day).
    let date = day.date.unwrap_or_else(|| {
        (state.config.city_tz.date_of(state.clock.now()) + chrono::Duration::days(1)).to_string()
    });
    let req = crate::simulate::SimRequest {
        date: date.clone(),
        zones: day.zones,
        scenario: day.scenario,
        from_hour,
        to_hour,
        seed: day.seed,
        city: day.city,
    };
    let cancel = Arc::new(AtomicBool::new(false));
    let c2 = cancel.clone();
    tokio::spawn(async move {
        let _ = tokio::signal::ctrl_c().await;
        eprintln!("\ncancelling after the current zone-hour...");
        c2.store(true, Ordering::SeqCst);
    });
    let c3 = cancel.clone();
    let res = crate::simulate::run_day(&state, &req, &progress_bar(), &move || {
        c3.load(Ordering::SeqCst)
    })
    .await
    .map_err(|e| anyhow::anyhow!("{e}"))?;
    eprintln!();
    println!(
        "Simulated day {date} ({}){}",
        state.config.city_tz.name(),
        if cancel.load(Ordering::SeqCst) {
            " (cancelled: partial)"
        } else {
            ""
        }
    );
    print_summary(&res);
    Ok(ExitCode::SUCCESS)
}

/// The simulated day's summary, phases and groups, as `simulate-day` prints them.
fn print_summary(res: &crate::simulate::SimResult) {
    let s = &res.summary;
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
    println!("Time by phase [s] (detections, settling and buying run beside the simulations):");
    for (name, v) in [
        ("plan (zones, prices, drivers, grants)", p.plan_s),
        ("buy (arrivals, decisions, quotes, purchases)", p.buy_s),
        ("feeds and queueing", p.feeds_s),
        ("simulate (grid_sim, all processes)", p.simulate_s),
        ("detections", p.detections_s),
        ("settle", p.settle_s),
        (
            "simulating beside detections, settling, buying",
            p.overlap_s,
        ),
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
}
