//! A private PostgreSQL cluster, started when `DATABASE_URL` is unset.
//!
//! The binaries are found through `pg_config --bindir` or the distribution's versioned folder
//! (`/usr/lib/postgresql/<v>/bin`). The cluster lives in `<data_dir>/pg`, listens on a free
//! loopback port (no Unix socket) and is stopped when [`PrivateCluster`] is dropped.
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
    stopped: bool,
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
        let me = PrivateCluster {
            bindir,
            pgdata: pgdata.clone(),
            run_as,
            port,
            stopped: false,
        };
        let fresh = !pgdata.join("PG_VERSION").exists();
        if fresh {
            std::fs::create_dir_all(&pgdata)?;
            if let Some((uid, gid)) = run_as {
                std::os::unix::fs::chown(&pgdata, Some(uid), Some(gid))?;
            }
            use std::os::unix::fs::PermissionsExt;
            std::fs::set_permissions(&pgdata, std::fs::Permissions::from_mode(0o700))?;
            let mut c = me.cmd("initdb");
            c.arg("-D").arg(&pgdata).args([
                "-U",
                "postgres",
                "--auth=trust",
                "-E",
                "UTF8",
                "--no-locale",
                "--no-sync",
            ]);
            me.run("initdb", c)?;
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
            .arg(format!("-p {port} -c listen_addresses=127.0.0.1 -c unix_socket_directories='' -c max_connections=200 -c fsync=on"))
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
        Ok(me)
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

    /// URL of database `db` in this cluster.
    pub fn url(&self, db: &str) -> String {
        format!("postgres://postgres@127.0.0.1:{}/{}", self.port, db)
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
