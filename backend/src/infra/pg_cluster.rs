//! A private PostgreSQL cluster, started when `DATABASE_URL` is unset.
//!
//! The binaries are found through `pg_config --bindir` or the distribution's versioned folder
//! (`/usr/lib/postgresql/<v>/bin`). The cluster lives in `<data_dir>/pg`, listens on a free
//! loopback port (no Unix socket) and is stopped when [`PrivateCluster`] is dropped.
//! The cluster needs a password: `initdb` sets a random one for the `postgres` role (kept in
//! `<data_dir>/pg/../pg_password`, mode 0600, readable only by this service's user) and
//! `pg_hba.conf` asks for scram-sha-256 on every TCP connection, so other local users cannot
//! reach the ledger. A cluster made by an older version (trust authentication) gets a password at
//! its next start.
//! PostgreSQL refuses to run as root: as root, the cluster runs as the `postgres` system user,
//! which owns the cluster folder; when that user cannot reach the requested folder (for example
//! under `/root`), the cluster is placed under `/var/tmp/priority-pass-<hash>` instead.

use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

#[derive(Debug, thiserror::Error)]
pub enum ClusterError {
    #[error("PostgreSQL server binaries (initdb, pg_ctl) were not found. Install them, e.g. `apt-get install postgresql`, or set DATABASE_URL to an existing database.")]
    NoBinaries,
    #[error("running as root, but there is no unprivileged `postgres` system user to run PostgreSQL as. Create one (`useradd --system postgres`) or set DATABASE_URL.")]
    NoPostgresUser,
    #[error("{step} failed: {detail}")]
    Step { step: String, detail: String },
    #[error(transparent)]
    Io(#[from] std::io::Error),
}

/// Where the PostgreSQL server binaries are.
pub fn find_bindir() -> Result<PathBuf, ClusterError> {
    let has = |d: &Path| d.join("initdb").is_file() && d.join("pg_ctl").is_file();
    if let Ok(out) = Command::new("pg_config").arg("--bindir").output() {
        if out.status.success() {
            let d = PathBuf::from(String::from_utf8_lossy(&out.stdout).trim());
            if has(&d) {
                return Ok(d);
            }
        }
    }
    let mut versions: Vec<(u32, PathBuf)> = std::fs::read_dir("/usr/lib/postgresql")
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let v: u32 = e.file_name().to_str()?.parse().ok()?;
            let bin = e.path().join("bin");
            has(&bin).then_some((v, bin))
        })
        .collect();
    versions.sort();
    versions
        .pop()
        .map(|(_, b)| b)
        .ok_or(ClusterError::NoBinaries)
}

/// The cluster's memory and WAL settings (`-c` options), for a service that writes all day.
/// With PostgreSQL's defaults, the 318-zone simulated day forced a checkpoint about every 500 MB
/// of WAL (49 in all, with 1.59 M full-page images: half of its 25 GB of WAL), its backends wrote
/// 10.5 M evicted buffers themselves (128 MB of shared buffers against a day's 8.5 GB database)
/// and filled the WAL buffers 410,560 times.
/// - `shared_buffers`: an eighth of the machine's memory, between 128 MB and 4 GB;
/// - `wal_buffers` 64 MB; `max_wal_size` 8 GB and `checkpoint_timeout` 30 min: a few
///   checkpoints in that day; a crash replays at most that much WAL.
pub fn server_settings(memory_bytes: Option<u64>) -> String {
    const MB: u64 = 1 << 20;
    let shared = memory_bytes
        .map(|m| (m / 8).clamp(128 * MB, 4096 * MB))
        .unwrap_or(128 * MB);
    format!(
        "-c shared_buffers={}MB -c wal_buffers=64MB -c max_wal_size=8GB -c min_wal_size=1GB -c checkpoint_timeout=30min",
        shared / MB
    )
}

/// The machine's memory, from `/proc/meminfo` (Linux); `None` elsewhere.
fn total_memory_bytes() -> Option<u64> {
    let info = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = info.lines().find(|l| l.starts_with("MemTotal:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

fn is_root() -> bool {
    Command::new("id")
        .arg("-u")
        .output()
        .map(|o| String::from_utf8_lossy(&o.stdout).trim() == "0")
        .unwrap_or(false)
}

/// (uid, gid) of the `postgres` system user.
fn postgres_user() -> Option<(u32, u32)> {
    let passwd = std::fs::read_to_string("/etc/passwd").ok()?;
    passwd.lines().find_map(|l| {
        let f: Vec<&str> = l.split(':').collect();
        (f.len() > 3 && f[0] == "postgres")
            .then(|| Some((f[2].parse().ok()?, f[3].parse().ok()?)))?
    })
}

fn free_port() -> std::io::Result<u16> {
    let l = std::net::TcpListener::bind("127.0.0.1:0")?;
    Ok(l.local_addr()?.port())
}

pub struct PrivateCluster {
    bindir: PathBuf,
    pgdata: PathBuf,
    run_as: Option<(u32, u32)>,
    port: u16,
    password: String,
    stopped: bool,
}

/// The authentication rules of the private cluster: a password (scram-sha-256) for every
/// connection; there is no Unix socket.
const PG_HBA: &str = "# Written by Priority Pass: every connection needs the password.\n\
local all all scram-sha-256\n\
host all all 127.0.0.1/32 scram-sha-256\n\
host all all ::1/128 scram-sha-256\n";

fn random_password() -> String {
    let bytes: [u8; 24] = rand::random();
    crate::infra::hex(&bytes)
}

/// Write `content` to `path` with mode 0600 (replacing it).
fn write_private(path: &Path, content: &str) -> std::io::Result<()> {
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
    let tmp = path.with_extension("tmp");
    let _ = std::fs::remove_file(&tmp);
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o600)
        .open(&tmp)?;
    f.write_all(content.as_bytes())?;
    f.sync_all()?;
    std::fs::rename(&tmp, path)
}

impl PrivateCluster {
    fn cmd(&self, prog: &str) -> Command {
        let mut c = Command::new(self.bindir.join(prog));
        if let Some((uid, gid)) = self.run_as {
            c.uid(uid).gid(gid);
        }
        c.env_remove("PGDATA").stdin(Stdio::null());
        c
    }

    fn run(&self, step: &str, mut c: Command) -> Result<(), ClusterError> {
        let out = c.output()?;
        if out.status.success() {
            Ok(())
        } else {
            Err(ClusterError::Step {
                step: step.into(),
                detail: format!(
                    "{}{}",
                    String::from_utf8_lossy(&out.stdout),
                    String::from_utf8_lossy(&out.stderr)
                )
                .trim()
                .to_string(),
            })
        }
    }

    /// Initialize (first time) and start a cluster under `data_dir`.
    pub fn start(data_dir: &Path) -> Result<PrivateCluster, ClusterError> {
        let bindir = find_bindir()?;
        let run_as = if is_root() {
            Some(postgres_user().ok_or(ClusterError::NoPostgresUser)?)
        } else {
            None
        };
        std::fs::create_dir_all(data_dir)?;
        let mut base = std::fs::canonicalize(data_dir)?;
        if let Some((uid, gid)) = run_as {
            // Can the postgres user reach this folder?
            let reach = Command::new("test")
                .arg("-x")
                .arg(&base)
                .uid(uid)
                .gid(gid)
                .status()
                .map(|s| s.success())
                .unwrap_or(false);
            if !reach {
                use std::hash::{Hash, Hasher};
                let mut h = std::collections::hash_map::DefaultHasher::new();
                base.hash(&mut h);
                let alt = PathBuf::from(format!("/var/tmp/priority-pass-{:016x}", h.finish()));
                tracing::warn!(requested = %base.display(), using = %alt.display(), "the postgres user cannot reach the data folder; using another");
                std::fs::create_dir_all(&alt)?;
                base = alt;
            }
        }
        let pgdata = base.join("pg");
        let port = free_port()?;
        let password_file = base.join("pg_password");
        let stored_password = std::fs::read_to_string(&password_file)
            .ok()
            .map(|p| p.trim().to_string())
            .filter(|p| !p.is_empty());
        let mut me = PrivateCluster {
            bindir,
            pgdata: pgdata.clone(),
            run_as,
            port,
            password: stored_password.clone().unwrap_or_else(random_password),
            stopped: false,
        };
        let fresh = !pgdata.join("PG_VERSION").exists();
        // An older cluster without a password: it gets one once it runs (below).
        let legacy = !fresh && stored_password.is_none();
        if fresh {
            std::fs::create_dir_all(&pgdata)?;
            if let Some((uid, gid)) = run_as {
                std::os::unix::fs::chown(&pgdata, Some(uid), Some(gid))?;
            }
            use std::os::unix::fs::PermissionsExt;
            std::fs::set_permissions(&pgdata, std::fs::Permissions::from_mode(0o700))?;
            // The password file of initdb must be readable by the cluster's user (it owns the
            // file, mode 0600) and exists only while initdb runs.
            let pwfile = base.join("initdb_password");
            write_private(&pwfile, &me.password)?;
            if let Some((uid, gid)) = run_as {
                std::os::unix::fs::chown(&pwfile, Some(uid), Some(gid))?;
            }
            let mut c = me.cmd("initdb");
            c.arg("-D")
                .arg(&pgdata)
                .arg(format!("--pwfile={}", pwfile.display()))
                .args([
                    "-U",
                    "postgres",
                    "--auth=scram-sha-256",
                    "-E",
                    "UTF8",
                    "--no-locale",
                    "--no-sync",
                ]);
            let r = me.run("initdb", c);
            let _ = std::fs::remove_file(&pwfile);
            r?;
            write_private(&password_file, &me.password)?;
        } else if pgdata.join("postmaster.pid").exists() {
            // A previous run did not stop it (crash): stop it before starting anew.
            let mut c = me.cmd("pg_ctl");
            c.arg("-D").arg(&pgdata).args(["-m", "fast", "-w", "stop"]);
            let _ = c.output();
        }
        let log = pgdata.join("server.log");
        let mut c = me.cmd("pg_ctl");
        c.arg("-D")
            .arg(&pgdata)
            .arg("-l")
            .arg(&log)
            .arg("-o")
            .arg(format!(
                "-p {port} -c listen_addresses=127.0.0.1 -c unix_socket_directories='' -c max_connections=200 -c fsync=on {}",
                server_settings(total_memory_bytes())
            ))
            .args(["-w", "-t", "60", "start"]);
        me.run("pg_ctl start", c).map_err(|e| match e {
            ClusterError::Step { step, detail } => {
                let tail = std::fs::read_to_string(&log).unwrap_or_default();
                let tail: String = tail
                    .lines()
                    .rev()
                    .take(10)
                    .collect::<Vec<_>>()
                    .into_iter()
                    .rev()
                    .collect::<Vec<_>>()
                    .join("\n");
                ClusterError::Step {
                    step,
                    detail: format!("{detail}\n{tail}"),
                }
            }
            e => e,
        })?;
        if legacy {
            me.set_password_on_legacy_cluster(&password_file)?;
        }
        Ok(me)
    }

    /// A cluster made with trust authentication: set a password, keep it, require it.
    fn set_password_on_legacy_cluster(&mut self, password_file: &Path) -> Result<(), ClusterError> {
        let password = random_password();
        let mut c = self.cmd("psql");
        c.args([
            "-h",
            "127.0.0.1",
            "-p",
            &self.port.to_string(),
            "-U",
            "postgres",
            "-d",
            "postgres",
            "-w",
            "-v",
            "ON_ERROR_STOP=1",
            "-c",
        ])
        .arg(format!("ALTER ROLE postgres PASSWORD '{password}'"));
        self.run("setting the cluster's password", c)?;
        write_private(password_file, &password)?;
        self.password = password;
        let hba = self.pgdata.join("pg_hba.conf");
        std::fs::write(&hba, PG_HBA)?;
        let mut c = self.cmd("pg_ctl");
        c.arg("-D").arg(&self.pgdata).arg("reload");
        self.run("pg_ctl reload", c)?;
        tracing::info!("the private cluster now requires a password (kept in the data folder)");
        Ok(())
    }

    pub fn port(&self) -> u16 {
        self.port
    }
    pub fn pgdata(&self) -> &Path {
        &self.pgdata
    }
    pub fn bindir(&self) -> &Path {
        &self.bindir
    }

    /// URL of database `db` in this cluster (with the password).
    pub fn url(&self, db: &str) -> String {
        format!(
            "postgres://postgres:{}@127.0.0.1:{}/{}",
            self.password, self.port, db
        )
    }

    /// Stop the cluster when process `pid` has gone (for test processes that never run destructors).
    pub fn stop_when_process_exits(&self, pid: u32) -> std::io::Result<()> {
        let script = format!(
            "while [ -d /proc/{pid} ]; do sleep 1; done; '{}' -D '{}' -m immediate stop >/dev/null 2>&1",
            self.bindir.join("pg_ctl").display(),
            self.pgdata.display()
        );
        let mut c = Command::new("sh");
        c.arg("-c")
            .arg(script)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null());
        if let Some((uid, gid)) = self.run_as {
            c.uid(uid).gid(gid);
        }
        c.spawn().map(|_| ())
    }

    /// Stop the server (fast shutdown). Also done on drop.
    pub fn stop(&mut self) {
        if self.stopped {
            return;
        }
        self.stopped = true;
        let mut c = self.cmd("pg_ctl");
        c.arg("-D")
            .arg(&self.pgdata)
            .args(["-m", "fast", "-w", "stop"]);
        let _ = c.output();
    }

    /// Restart the server on the same port (used by the fault tests).
    pub fn restart(&mut self) -> Result<(), ClusterError> {
        let mut c = self.cmd("pg_ctl");
        c.arg("-D")
            .arg(&self.pgdata)
            .arg("-l")
            .arg(self.pgdata.join("server.log"))
            .arg("-o")
            .arg(format!("-p {} -c listen_addresses=127.0.0.1 -c unix_socket_directories='' -c max_connections=200", self.port))
            .args(["-m", "fast", "-w", "restart"]);
        self.run("pg_ctl restart", c)
    }
}

impl Drop for PrivateCluster {
    fn drop(&mut self) {
        self.stop();
    }
}

#[cfg(test)]
mod tests {
    use super::server_settings;

    #[test]
    fn shared_buffers_are_an_eighth_of_memory_within_bounds() {
        const GB: u64 = 1 << 30;
        assert!(server_settings(Some(24 * GB)).contains("shared_buffers=3072MB"));
        assert!(server_settings(Some(GB / 2)).contains("shared_buffers=128MB"));
        assert!(server_settings(Some(256 * GB)).contains("shared_buffers=4096MB"));
        assert!(server_settings(None).contains("shared_buffers=128MB"));
        assert!(server_settings(None).contains("max_wal_size=8GB"));
    }
}
