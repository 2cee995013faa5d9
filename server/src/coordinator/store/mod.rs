//! The coordinator's store: the only place that writes SQL. One schema, run through sqlx's
//! `Any` driver on SQLite (the embedded default: WAL, a busy timeout, foreign keys, one writer
//! at a time) or Postgres, with each backend's migrations from `migrations/` applied at
//! start-up.
//!
//! Where the dialects differ the queries say so through [`Tx::backend`]: on Postgres every
//! transition locks the rows it reads (`FOR NO KEY UPDATE`, claims with `SKIP LOCKED`) and
//! announces what it did with `pg_notify`; on SQLite a write transaction takes the database's
//! one write lock up front (`BEGIN IMMEDIATE`), which serialises transitions the same way.
//! Lease arithmetic uses the database's clock ([`now_sql`]), so coordinators' clocks never
//! matter.

use std::str::FromStr;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use sqlx::AnyConnection;
use sqlx::any::{AnyPoolOptions, AnyRow};
use sqlx::{Any, AnyPool, Executor, Row, Transaction};

pub mod postgres;
pub mod q;
mod repair;
pub mod sqlite;
pub mod states;
pub mod studies;

/// The migration after which the rows older versions stored without checking are repaired.
const REPAIR_VERSION: i64 = 5;

/// Which database is behind the pool.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    /// SQLite, embedded.
    Sqlite,
    /// PostgreSQL.
    Postgres,
}

impl Backend {
    /// The backend a database URL names.
    pub fn of_url(url: &str) -> Result<Backend> {
        if url.starts_with("sqlite:") {
            Ok(Backend::Sqlite)
        } else if url.starts_with("postgres:") || url.starts_with("postgresql:") {
            Ok(Backend::Postgres)
        } else {
            bail!("--database-url must start with sqlite:// or postgres://, got {url:?}")
        }
    }
}

/// The database's clock in Unix milliseconds, as an SQL expression.
pub fn now_sql(backend: Backend) -> &'static str {
    match backend {
        Backend::Postgres => "(EXTRACT(EPOCH FROM clock_timestamp()) * 1000)::BIGINT",
        Backend::Sqlite => "CAST((julianday('now') - 2440587.5) * 86400000.0 AS INTEGER)",
    }
}

/// The row lock a transition takes on what it reads (nothing on SQLite, whose write
/// transactions hold the whole database).
fn row_lock(backend: Backend) -> &'static str {
    match backend {
        Backend::Postgres => " FOR NO KEY UPDATE",
        Backend::Sqlite => "",
    }
}

const SQLITE_MIGRATIONS: &[(i64, &str, &str)] = &[
    (1, "initial", include_str!("../../../../migrations/sqlite/0001_initial.sql")),
    (2, "control_plane", include_str!("../../../../migrations/sqlite/0002_control_plane.sql")),
    (3, "kernel", include_str!("../../../../migrations/sqlite/0003_kernel.sql")),
    (4, "backend", include_str!("../../../../migrations/sqlite/0004_backend.sql")),
    (5, "hardening", include_str!("../../../../migrations/sqlite/0005_hardening.sql")),
    (6, "strata", include_str!("../../../../migrations/sqlite/0006_strata.sql")),
    (7, "labels", include_str!("../../../../migrations/sqlite/0007_labels.sql")),
    (8, "studies", include_str!("../../../../migrations/sqlite/0008_studies.sql")),
    (9, "quarantine", include_str!("../../../../migrations/sqlite/0009_quarantine.sql")),
    (10, "state_chains", include_str!("../../../../migrations/sqlite/0010_state_chains.sql")),
    (
        11,
        "demonstration_episodes",
        include_str!("../../../../migrations/sqlite/0011_demonstration_episodes.sql"),
    ),
    (12, "rollouts", include_str!("../../../../migrations/sqlite/0012_rollouts.sql")),
    (13, "policy_files", include_str!("../../../../migrations/sqlite/0013_policy_files.sql")),
];
const POSTGRES_MIGRATIONS: &[(i64, &str, &str)] = &[
    (1, "initial", include_str!("../../../../migrations/postgres/0001_initial.sql")),
    (2, "control_plane", include_str!("../../../../migrations/postgres/0002_control_plane.sql")),
    (3, "kernel", include_str!("../../../../migrations/postgres/0003_kernel.sql")),
    (4, "backend", include_str!("../../../../migrations/postgres/0004_backend.sql")),
    (5, "hardening", include_str!("../../../../migrations/postgres/0005_hardening.sql")),
    (6, "strata", include_str!("../../../../migrations/postgres/0006_strata.sql")),
    (7, "labels", include_str!("../../../../migrations/postgres/0007_labels.sql")),
    (8, "studies", include_str!("../../../../migrations/postgres/0008_studies.sql")),
    (9, "quarantine", include_str!("../../../../migrations/postgres/0009_quarantine.sql")),
    (10, "state_chains", include_str!("../../../../migrations/postgres/0010_state_chains.sql")),
    (
        11,
        "demonstration_episodes",
        include_str!("../../../../migrations/postgres/0011_demonstration_episodes.sql"),
    ),
    (12, "rollouts", include_str!("../../../../migrations/postgres/0012_rollouts.sql")),
    (13, "policy_files", include_str!("../../../../migrations/postgres/0013_policy_files.sql")),
];

/// The server-side limits every Postgres connection of the store sets (unless its URL's
/// `options` sets them): a statement (the largest learner state is written well within it), a
/// wait for a row lock, a transaction left idle, and the TCP keep-alives and user timeout by
/// which the server drops a connection whose coordinator vanished.
pub const POSTGRES_TIMEOUTS: &[(&str, &str)] = &[
    ("statement_timeout", "'60s'"),
    ("lock_timeout", "'30s'"),
    ("idle_in_transaction_session_timeout", "'60s'"),
    ("tcp_keepalives_idle", "10"),
    ("tcp_keepalives_interval", "5"),
    ("tcp_keepalives_count", "3"),
    ("tcp_user_timeout", "30000"),
];

/// The store: a connection pool and its backend.
#[derive(Debug, Clone)]
pub struct Store {
    pool: AnyPool,
    backend: Backend,
    url: String,
    writes: std::sync::Arc<std::sync::atomic::AtomicU64>,
    /// The directory learner states are kept in (none: in the database), and its `policies/`
    /// folder, where iterations' policies are kept.
    states: Option<Blobs>,
    /// Learner states and policies smaller than this stay in their rows even with a directory.
    inline_below: usize,
}

/// The learner-state directory and its folder of iterations' policies.
#[derive(Debug, Clone)]
struct Blobs {
    states: std::sync::Arc<states::StateDir>,
    policies: std::sync::Arc<states::StateDir>,
}

/// Where a policy trained by `attempt` is kept: a file of `policies` (written now unless
/// [`Store::put_policy`] wrote it before the transaction; its digest returned) or, with no
/// folder (no directory, or a policy under the inline size) or no attempt, the row (`None`).
async fn policy_file(
    policies: Option<std::sync::Arc<states::StateDir>>,
    attempt: Option<&str>,
    bytes: &[u8],
) -> Result<Option<String>> {
    let (Some(policies), Some(attempt)) = (policies, attempt) else { return Ok(None) };
    let digest = states::digest(bytes);
    let (attempt, bytes, wanted) = (attempt.to_owned(), bytes.to_vec(), digest.clone());
    tokio::task::spawn_blocking(move || {
        if policies.holds(&attempt, &wanted) {
            return Ok(());
        }
        policies.write(&attempt, &bytes).map(|_| ())
    })
    .await
    .context("writing a policy")??;
    Ok(Some(digest))
}

/// The policy file of `attempt` whose digest is `digest`, checked against it.
async fn read_policy(
    policies: Option<std::sync::Arc<states::StateDir>>,
    attempt: String,
    digest: String,
) -> Result<Vec<u8>> {
    let Some(policies) = policies else {
        bail!(
            "the policy of attempt {attempt} is a file, and this coordinator has no \
             learner-state directory (--state-dir)"
        )
    };
    tokio::task::spawn_blocking(move || policies.read(&attempt, &digest))
        .await
        .context("reading a policy")?
}

impl Blobs {
    fn open(root: &std::path::Path) -> Result<Blobs> {
        let states = states::StateDir::open(root)?;
        let policies = states::StateDir::open(&root.join(states::POLICIES))?;
        Ok(Blobs { states: std::sync::Arc::new(states), policies: std::sync::Arc::new(policies) })
    }
}

/// Learner states smaller than this many bytes stay in their database rows even where states
/// are kept in a directory: for a state of some tens of kilobytes a file's creation, flushes
/// and rename cost more than its bytes in the row (`abs bench control-plane`; BENCHMARKS.md,
/// "Side by side on an AVX-512 machine, with small states in their rows").
pub const INLINE_STATE_BYTES: usize = 256 << 10;

/// A transaction on the store, knowing its dialect.
pub struct Tx {
    inner: Transaction<'static, Any>,
    backend: Backend,
    /// The learner-state directory, and the files of the rows this transaction deleted or
    /// emptied (learner states, iterations' policies): removed once it commits.
    states: Option<Blobs>,
    inline_below: usize,
    removed_states: Vec<(String, String)>,
    removed_policies: Vec<(String, String)>,
}

impl Tx {
    /// The database behind it.
    pub fn backend(&self) -> Backend {
        self.backend
    }

    /// Commit; then the files of the learner states it deleted go.
    pub async fn commit(self) -> Result<()> {
        self.inner.commit().await?;
        if let Some(blobs) = &self.states {
            if !self.removed_states.is_empty() {
                blobs.states.remove(&self.removed_states);
            }
            if !self.removed_policies.is_empty() {
                blobs.policies.remove(&self.removed_policies);
            }
        }
        Ok(())
    }

    /// Note policy files (attempt and digest) whose rows this transaction deleted or emptied:
    /// they go when it commits.
    fn removed_policies(&mut self, files: impl IntoIterator<Item = (String, String)>) {
        if self.states.is_some() {
            self.removed_policies.extend(files);
        }
    }

    /// Note learner-state rows this transaction deleted (attempt and digest): their files go
    /// when it commits.
    fn removed(&mut self, states: impl IntoIterator<Item = (String, String)>) {
        if self.states.is_some() {
            self.removed_states.extend(states);
        }
    }

    /// The policy folder, when policies of `bytes` bytes are kept as files.
    fn policy_folder(&self, bytes: usize) -> Option<std::sync::Arc<states::StateDir>> {
        (bytes >= self.inline_below).then(|| self.policies()).flatten()
    }

    /// The policy folder, whatever the size: where a row that names a file finds it.
    fn policies(&self) -> Option<std::sync::Arc<states::StateDir>> {
        Some(self.states.as_ref()?.policies.clone())
    }

    fn connection(&mut self) -> &mut AnyConnection {
        &mut self.inner
    }
}

/// Now, in Unix milliseconds, by this process's clock (creation times and the like; leases use
/// the database's, [`now_sql`]).
pub fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64)
}

impl Store {
    /// Connect to `url` (`sqlite://PATH`, created if missing, or `postgres://...`). Nothing is
    /// written until [`Store::migrate`].
    pub async fn connect(url: &str) -> Result<Store> {
        sqlx::any::install_default_drivers();
        let backend = Backend::of_url(url)?;
        let pool = match backend {
            Backend::Sqlite => {
                let url =
                    if url.contains('?') { url.to_owned() } else { format!("{url}?mode=rwc") };
                // Check the URL with the SQLite driver's own parser for a clear error.
                sqlx::sqlite::SqliteConnectOptions::from_str(&url)
                    .with_context(|| format!("bad SQLite URL {url:?}"))?;
                AnyPoolOptions::new()
                    .max_connections(8)
                    .after_connect(|connection, _| {
                        Box::pin(async move {
                            connection
                                .execute(
                                    "PRAGMA journal_mode = WAL; PRAGMA busy_timeout = 10000; \
                                     PRAGMA foreign_keys = ON; PRAGMA synchronous = NORMAL;",
                                )
                                .await?;
                            Ok(())
                        })
                    })
                    .connect(&url)
                    .await
                    .with_context(|| format!("cannot open the SQLite database {url}"))?
            }
            Backend::Postgres => {
                // The server cancels what runs too long on any connection: a statement, a wait
                // for a lock, a transaction left idle (a coordinator that hung mid-transaction
                // must not hold its locks forever); and it drops a connection whose client
                // vanished. Settings the URL's `options` gives are left to it.
                let given = url.to_owned();
                let settings: Vec<String> = POSTGRES_TIMEOUTS
                    .iter()
                    .filter(|(name, _)| !given.contains(name))
                    .map(|(name, value)| format!("SET {name} = {value};"))
                    .collect();
                let settings = settings.join(" ");
                AnyPoolOptions::new()
                    .max_connections(24)
                    .min_connections(2)
                    .acquire_timeout(Duration::from_secs(10))
                    .after_connect(move |connection, _| {
                        let settings = settings.clone();
                        Box::pin(async move {
                            if !settings.is_empty() {
                                connection.execute(settings.as_str()).await?;
                            }
                            Ok(())
                        })
                    })
                    .connect(url)
                    .await
                    .with_context(|| format!("cannot connect to {url}"))?
            }
        };
        // An SQLite file keeps its learner states in a directory beside it.
        let states = match sqlite::database_path(url) {
            Some(path) if backend == Backend::Sqlite => {
                let mut name = path.file_name().map(|n| n.to_os_string()).unwrap_or_default();
                name.push("-states");
                Some(Blobs::open(&path.with_file_name(name))?)
            }
            _ => None,
        };
        Ok(Store {
            pool,
            backend,
            url: url.to_owned(),
            writes: Default::default(),
            states,
            inline_below: INLINE_STATE_BYTES,
        })
    }

    /// Keep learner states smaller than `bytes` in their rows even with a directory (0: every
    /// state in the directory).
    pub fn with_inline_below(mut self, bytes: usize) -> Store {
        self.inline_below = bytes;
        self
    }

    /// Keep learner states in the directory `root` (created if missing) rather than where
    /// [`Store::connect`] put them.
    pub fn with_state_dir(mut self, root: &std::path::Path) -> Result<Store> {
        self.states = Some(Blobs::open(root)?);
        Ok(self)
    }

    /// Keep learner states in the database.
    pub fn without_state_dir(mut self) -> Store {
        self.states = None;
        self
    }

    /// The learner-state directory, if states are kept in one.
    pub fn state_dir(&self) -> Option<&std::path::Path> {
        self.states.as_ref().map(|blobs| blobs.states.root())
    }

    fn tx(&self, inner: Transaction<'static, Any>) -> Tx {
        Tx {
            inner,
            backend: self.backend,
            states: self.states.clone(),
            inline_below: self.inline_below,
            removed_states: Vec::new(),
            removed_policies: Vec::new(),
        }
    }

    /// Begin a transaction that only reads.
    pub async fn read(&self) -> Result<Tx> {
        Ok(self.tx(self.pool.begin().await?))
    }

    /// Begin a transaction that writes: on SQLite it takes the database's write lock at once
    /// (`BEGIN IMMEDIATE`), so a read followed by a write never finds the database changed
    /// under it.
    pub async fn write(&self) -> Result<Tx> {
        self.writes.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let inner = match self.backend {
            Backend::Sqlite => self.pool.begin_with("BEGIN IMMEDIATE").await?,
            Backend::Postgres => self.pool.begin().await?,
        };
        Ok(self.tx(inner))
    }

    /// Write transactions begun so far (for /metrics).
    pub fn write_transactions(&self) -> u64 {
        self.writes.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// Whether the database answers.
    pub async fn ping(&self) -> bool {
        // Within 2 s: a database that is down makes the pool wait for its acquire timeout.
        let answer = sqlx::query("SELECT 1").execute(&self.pool);
        matches!(tokio::time::timeout(Duration::from_secs(2), answer).await, Ok(Ok(_)))
    }

    /// Bring the schema up to date.
    pub async fn migrate(&self) -> Result<()> {
        let migrations = match self.backend {
            Backend::Sqlite => SQLITE_MIGRATIONS,
            Backend::Postgres => POSTGRES_MIGRATIONS,
        };
        let mut tx = self.write().await?;
        if self.backend == Backend::Postgres {
            // One coordinator migrates at a time.
            sqlx::query("SELECT pg_advisory_xact_lock(72018001)").execute(tx.connection()).await?;
        }
        tx.connection()
            .execute(
                "CREATE TABLE IF NOT EXISTS abs_schema_migrations (version BIGINT PRIMARY KEY, \
                 name TEXT NOT NULL, applied_at BIGINT NOT NULL)",
            )
            .await?;
        let applied: Vec<i64> = sqlx::query("SELECT version FROM abs_schema_migrations")
            .fetch_all(tx.connection())
            .await?
            .iter()
            .map(|row| row.get::<i64, _>(0))
            .collect();
        if let Some(newest) = applied.iter().max()
            && *newest > migrations.iter().map(|m| m.0).max().unwrap_or(0)
        {
            bail!("the database has schema version {newest}, newer than this coordinator knows");
        }
        for (version, name, sql) in migrations {
            if applied.contains(version) {
                continue;
            }
            sqlx::raw_sql(sql)
                .execute(tx.connection())
                .await
                .with_context(|| format!("migration {version} ({name})"))?;
            if *version == REPAIR_VERSION {
                repair::stored_results(&mut tx)
                    .await
                    .with_context(|| format!("the repair of migration {version} ({name})"))?;
            }
            sqlx::query(
                "INSERT INTO abs_schema_migrations (version, name, applied_at) VALUES ($1, $2, $3)",
            )
            .bind(*version)
            .bind(*name)
            .bind(now_ms())
            .execute(tx.connection())
            .await?;
        }
        tx.commit().await?;
        Ok(())
    }

    /// A listener for the coordinators' notifications (Postgres only).
    pub async fn listener(&self) -> Result<Option<postgres::Listener>> {
        match self.backend {
            Backend::Postgres => Ok(Some(postgres::Listener::connect(&self.url).await?)),
            Backend::Sqlite => Ok(None),
        }
    }
}

/// A stored demonstration set's metadata.
#[derive(Debug, Clone, serde::Serialize)]
pub struct DemonstrationRow {
    /// Id.
    pub id: String,
    /// Name.
    pub name: String,
    /// Task.
    pub task: String,
    /// Source.
    pub source: String,
    /// SHA-256 of the canonical content.
    pub sha256: String,
    /// Episodes.
    pub episodes: i64,
    /// Steps.
    pub steps: i64,
    /// Statistics (as `abs demo stats --json`).
    pub statistics: serde_json::Value,
    /// Creation time, Unix ms.
    pub created_at: i64,
}

impl DemonstrationRow {
    fn from_row(row: &AnyRow) -> Result<DemonstrationRow> {
        Ok(DemonstrationRow {
            id: row.try_get::<i64, _>("id")?.to_string(),
            name: row.try_get("name")?,
            task: row.try_get("task")?,
            source: row.try_get("source")?,
            sha256: row.try_get("sha256")?,
            episodes: row.try_get("episodes")?,
            steps: row.try_get("steps")?,
            statistics: serde_json::from_str(&row.try_get::<String, _>("statistics")?)?,
            created_at: row.try_get("created_at")?,
        })
    }
}

const DEMONSTRATION_COLUMNS: &str =
    "id, name, task, source, sha256, episodes, steps, statistics, created_at";

/// A new demonstration set to store.
pub struct NewDemonstration<'a> {
    /// Name.
    pub name: &'a str,
    /// Task.
    pub task: &'a str,
    /// Source.
    pub source: &'a str,
    /// SHA-256 of `data`.
    pub sha256: &'a str,
    /// Episodes.
    pub episodes: i64,
    /// Steps.
    pub steps: i64,
    /// Statistics JSON.
    pub statistics: &'a serde_json::Value,
    /// The canonical JSON document.
    pub data: &'a [u8],
}

/// Whether an error is a passing database trouble — the database unreachable or restarting,
/// a connection lost or not to be had, a statement, lock or transaction timeout, a
/// serialisation failure or deadlock — rather than something wrong with what is stored.
pub fn passing(error: &anyhow::Error) -> bool {
    error.chain().any(|cause| match cause.downcast_ref::<sqlx::Error>() {
        Some(
            sqlx::Error::Io(_)
            | sqlx::Error::Tls(_)
            | sqlx::Error::Protocol(_)
            | sqlx::Error::PoolTimedOut
            | sqlx::Error::PoolClosed
            | sqlx::Error::WorkerCrashed,
        ) => true,
        Some(sqlx::Error::Database(database)) => database.code().is_some_and(|code| {
            // Connection exceptions, insufficient resources, operator intervention (admin
            // shutdown, statement cancelled on timeout), lock not available, serialisation
            // failure, deadlock; SQLite's busy and locked.
            ["08", "53", "57", "55P03", "40001", "40P01"].iter().any(|p| code.starts_with(p))
                || matches!(code.as_ref(), "5" | "6" | "261" | "262" | "517")
        }),
        _ => false,
    })
}

/// Parse an id from the API.
pub fn parse_id(text: &str) -> Option<i64> {
    text.parse::<i64>().ok().filter(|id| *id > 0)
}

impl Store {
    /// Store a demonstration set; the same content again returns the existing row (`false`).
    pub async fn insert_demonstration(
        &self,
        new: &NewDemonstration<'_>,
    ) -> Result<(DemonstrationRow, bool)> {
        let mut tx = self.write().await?;
        let inserted = sqlx::query(
            "INSERT INTO demonstrations (name, task, source, sha256, episodes, steps, statistics, \
             data, created_at) VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9) \
             ON CONFLICT (sha256) DO NOTHING",
        )
        .bind(new.name)
        .bind(new.task)
        .bind(new.source)
        .bind(new.sha256)
        .bind(new.episodes)
        .bind(new.steps)
        .bind(new.statistics.to_string())
        .bind(new.data.to_vec())
        .bind(now_ms())
        .execute(tx.connection())
        .await?
        .rows_affected()
            == 1;
        let row = sqlx::query(&format!(
            "SELECT {DEMONSTRATION_COLUMNS} FROM demonstrations WHERE sha256 = $1"
        ))
        .bind(new.sha256)
        .fetch_one(tx.connection())
        .await?;
        tx.commit().await?;
        Ok((DemonstrationRow::from_row(&row)?, inserted))
    }

    /// A page of demonstration sets after id `after`, oldest first.
    pub async fn list_demonstrations(
        &self,
        after: i64,
        limit: i64,
    ) -> Result<Vec<DemonstrationRow>> {
        let rows = sqlx::query(&format!(
            "SELECT {DEMONSTRATION_COLUMNS} FROM demonstrations WHERE id > $1 ORDER BY id LIMIT $2"
        ))
        .bind(after)
        .bind(limit)
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(DemonstrationRow::from_row).collect()
    }

    /// One demonstration set's metadata.
    pub async fn demonstration(&self, id: i64) -> Result<Option<DemonstrationRow>> {
        let row = sqlx::query(&format!(
            "SELECT {DEMONSTRATION_COLUMNS} FROM demonstrations WHERE id = $1"
        ))
        .bind(id)
        .fetch_optional(&self.pool)
        .await?;
        row.as_ref().map(DemonstrationRow::from_row).transpose()
    }

    /// One demonstration set's canonical JSON document.
    pub async fn demonstration_data(&self, id: i64) -> Result<Option<Vec<u8>>> {
        let row = sqlx::query("SELECT data FROM demonstrations WHERE id = $1")
            .bind(id)
            .fetch_optional(&self.pool)
            .await?;
        Ok(row.map(|row| row.get::<Vec<u8>, _>(0)))
    }

    /// Delete a demonstration set: `Ok(false)` if there is none, an error naming the
    /// experiments if unfinished experiments use it. Finished experiments keep their stored
    /// target and lose only the link.
    pub async fn delete_demonstration(&self, id: i64) -> Result<DeleteOutcome> {
        let mut tx = self.write().await?;
        let users: Vec<i64> = sqlx::query(
            "SELECT e.id FROM experiment_demonstrations l JOIN experiments e \
             ON e.id = l.experiment_id WHERE l.demonstration_id = $1 \
             AND e.status IN ('pending', 'running') ORDER BY e.id",
        )
        .bind(id)
        .fetch_all(tx.connection())
        .await?
        .iter()
        .map(|row| row.get::<i64, _>(0))
        .collect();
        if !users.is_empty() {
            return Ok(DeleteOutcome::InUse(users));
        }
        sqlx::query("DELETE FROM experiment_demonstrations WHERE demonstration_id = $1")
            .bind(id)
            .execute(tx.connection())
            .await?;
        let deleted = sqlx::query("DELETE FROM demonstrations WHERE id = $1")
            .bind(id)
            .execute(tx.connection())
            .await?
            .rows_affected();
        tx.commit().await?;
        Ok(if deleted == 1 { DeleteOutcome::Deleted } else { DeleteOutcome::NotFound })
    }
}

/// What deleting a demonstration set did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DeleteOutcome {
    /// Gone.
    Deleted,
    /// There was none.
    NotFound,
    /// Unfinished experiments use it.
    InUse(Vec<i64>),
}

/// A stored experiment.
#[derive(Debug, Clone)]
pub struct ExperimentRow {
    /// Id.
    pub id: i64,
    /// Name.
    pub name: String,
    /// abs, irl or bc.
    pub method: String,
    /// Task name.
    pub task: String,
    /// Seed.
    pub seed: i64,
    /// The resolved config (JSON).
    pub config: String,
    /// pending, running, succeeded, failed or cancelled.
    pub status: String,
    /// Why it failed.
    pub reason: Option<String>,
    /// Its comparison, if any.
    pub comparison_id: Option<i64>,
    /// Its role in the comparison.
    pub role: Option<String>,
    /// μ_E (JSON list).
    pub expert: String,
    /// Selected iteration.
    pub selected: Option<i64>,
    /// Mixture weights (JSON).
    pub mixture: Option<String>,
    /// The loop's checkpoint after the last recorded iteration (JSON), where stored.
    pub checkpoint: Option<String>,
    /// The attempt whose learner state the next iteration warm-starts from.
    pub learner_attempt: Option<String>,
    /// The kernel its training runs on, once a training job is leased.
    pub kernel: Option<String>,
    /// The learner backend it asks for (`native` or `tch`; none for experiments stored before
    /// backends could be asked for, which train natively).
    pub backend: Option<String>,
    /// The device it asks of the tch backend, if any.
    pub device: Option<String>,
    /// Created, Unix ms.
    pub created_at: i64,
    /// Last changed, Unix ms.
    pub updated_at: i64,
}

const EXPERIMENT_COLUMNS: &str = "id, name, method, task, seed, config, status, reason, \
    comparison_id, role, expert, selected, mixture, cancel_requested, checkpoint, learner_attempt, \
    kernel, backend, device, created_at, updated_at";

impl ExperimentRow {
    fn from_row(row: &AnyRow) -> Result<ExperimentRow> {
        Ok(ExperimentRow {
            id: row.try_get("id")?,
            name: row.try_get("name")?,
            method: row.try_get("method")?,
            task: row.try_get("task")?,
            seed: row.try_get("seed")?,
            config: row.try_get("config")?,
            status: row.try_get("status")?,
            reason: row.try_get("reason")?,
            comparison_id: row.try_get("comparison_id")?,
            role: row.try_get("role")?,
            expert: row.try_get("expert")?,
            selected: row.try_get("selected")?,
            mixture: row.try_get("mixture")?,
            checkpoint: row.try_get("checkpoint")?,
            learner_attempt: row.try_get("learner_attempt")?,
            kernel: row.try_get("kernel")?,
            backend: row.try_get("backend")?,
            device: row.try_get("device")?,
            created_at: row.try_get("created_at")?,
            updated_at: row.try_get("updated_at")?,
        })
    }
}

/// A new experiment.
pub struct NewExperiment<'a> {
    /// Name.
    pub name: &'a str,
    /// Method.
    pub method: &'a str,
    /// Task.
    pub task: &'a str,
    /// Seed.
    pub seed: i64,
    /// Resolved config JSON.
    pub config: &'a str,
    /// μ_E JSON.
    pub expert: &'a str,
    /// Comparison and role.
    pub comparison: Option<(i64, &'a str)>,
    /// Demonstration ids, each with the episodes of it the experiment learns from (a JSON list
    /// of indices; `None`: all of them).
    pub demonstrations: &'a [(i64, Option<String>)],
    /// The learner backend it asks for.
    pub backend: &'a str,
    /// The device it asks of the tch backend, if any.
    pub device: Option<&'a str>,
}

/// A stored iteration.
#[derive(Debug, Clone)]
pub struct IterationRow {
    /// Index.
    pub index: i64,
    /// t.
    pub t: f64,
    /// w JSON.
    pub w: String,
    /// μ JSON.
    pub mu: String,
    /// μ spread JSON.
    pub mu_std: String,
    /// μ on each kind of combined sequence, JSON (`[]` when the iteration has none).
    pub mu_by_kind: String,
    /// The training curve JSON.
    pub dqn: String,
    /// Seconds.
    pub seconds: f64,
    /// The learner backend that computed it (empty for iterations stored before it was kept).
    pub backend: String,
    /// The kernel that computed it (likewise).
    pub kernel: String,
    /// The rollouts its μ averages (0 for iterations stored before they were kept).
    pub rollouts: i64,
}

/// A stored job.
#[derive(Debug, Clone)]
pub struct JobRow {
    /// Id.
    pub id: i64,
    /// Its experiment.
    pub experiment_id: Option<i64>,
    /// Its comparison (demonstrator evaluations).
    pub comparison_id: Option<i64>,
    /// train_iteration, evaluate or clone_behaviour.
    pub kind: String,
    /// Iteration (train jobs).
    pub iteration: Option<i64>,
    /// Candidate (train jobs).
    pub candidate: Option<i64>,
    /// The job's spec JSON.
    pub spec: String,
    /// queued, leased, succeeded, failed or cancelled.
    pub state: String,
    /// Attempts so far (leases granted; the number of the latest attempt).
    pub attempts: i64,
    /// Attempts that failed or whose lease ran out (released ones do not count).
    pub failures: i64,
    /// Failed attempts allowed.
    pub max_attempts: i64,
    /// Lease end, Unix ms.
    pub lease_expires_at: Option<i64>,
    /// The current attempt's id (the fencing token).
    pub current_attempt: Option<String>,
    /// The worker holding it.
    pub worker_id: Option<String>,
    /// The last error.
    pub error: Option<String>,
    /// The SHA-256 of the current attempt's lease key (none for leases granted before keys).
    pub lease_key: Option<String>,
    /// Whether the current attempt's worker has acknowledged its lease.
    pub acknowledged: bool,
}

impl JobRow {
    /// Whether `key_hash` is the current attempt's (any is, for leases granted before keys).
    pub fn key_matches(&self, key_hash: &str) -> bool {
        self.lease_key.as_deref().is_none_or(|stored| stored == key_hash)
    }
}

const JOB_COLUMNS: &str = "id, experiment_id, comparison_id, kind, iteration, candidate, spec, \
    state, attempts, failures, max_attempts, lease_expires_at, current_attempt, worker_id, error, \
    lease_key, acknowledged";

impl JobRow {
    fn from_row(row: &AnyRow) -> Result<JobRow> {
        Ok(JobRow {
            id: row.try_get("id")?,
            experiment_id: row.try_get("experiment_id")?,
            comparison_id: row.try_get("comparison_id")?,
            kind: row.try_get("kind")?,
            iteration: row.try_get("iteration")?,
            candidate: row.try_get("candidate")?,
            spec: row.try_get("spec")?,
            state: row.try_get("state")?,
            attempts: row.try_get("attempts")?,
            failures: row.try_get("failures")?,
            max_attempts: row.try_get("max_attempts")?,
            lease_expires_at: row.try_get("lease_expires_at")?,
            current_attempt: row.try_get("current_attempt")?,
            worker_id: row.try_get("worker_id")?,
            error: row.try_get("error")?,
            lease_key: row.try_get("lease_key")?,
            acknowledged: row.try_get::<i64, _>("acknowledged")? != 0,
        })
    }
}

/// A new job.
pub struct NewJob<'a> {
    /// Experiment.
    pub experiment_id: Option<i64>,
    /// Comparison.
    pub comparison_id: Option<i64>,
    /// Kind.
    pub kind: &'a str,
    /// Iteration.
    pub iteration: Option<i64>,
    /// Candidate.
    pub candidate: Option<i64>,
    /// Spec JSON.
    pub spec: &'a str,
    /// Failed attempts allowed.
    pub max_attempts: i64,
    /// A worker offered the job first (the one holding the learner state it warm-starts from),
    /// and for how many milliseconds.
    pub preferred: Option<(&'a str, i64)>,
}

/// A stored evaluation.
#[derive(Debug, Clone)]
pub struct EvaluationRow {
    /// Id.
    pub id: i64,
    /// Experiment (policy evaluations).
    pub experiment_id: Option<i64>,
    /// Comparison (demonstrator evaluations).
    pub comparison_id: Option<i64>,
    /// Task.
    pub task: String,
    /// policy or demonstrator.
    pub agent: String,
    /// final, request or demonstrator.
    pub purpose: String,
    /// The cases (JSON).
    pub cases: String,
    /// pending, succeeded, failed or cancelled.
    pub status: String,
    /// Per-case results (JSON).
    pub results: Option<String>,
    /// Its job.
    pub job_id: Option<i64>,
    /// Why its stored results were set aside, if they were.
    pub problem: Option<String>,
}

const EVALUATION_COLUMNS: &str = "id, experiment_id, comparison_id, task, agent, purpose, cases, \
    status, results, job_id, problem";

impl EvaluationRow {
    fn from_row(row: &AnyRow) -> Result<EvaluationRow> {
        Ok(EvaluationRow {
            id: row.try_get("id")?,
            experiment_id: row.try_get("experiment_id")?,
            comparison_id: row.try_get("comparison_id")?,
            task: row.try_get("task")?,
            agent: row.try_get("agent")?,
            purpose: row.try_get("purpose")?,
            cases: row.try_get("cases")?,
            status: row.try_get("status")?,
            results: row.try_get("results")?,
            job_id: row.try_get("job_id")?,
            problem: row.try_get("problem")?,
        })
    }
}

/// A registered worker.
#[derive(Debug, Clone, serde::Serialize)]
pub struct WorkerRow {
    /// Id.
    pub id: String,
    /// Host.
    pub host: String,
    /// Version.
    pub version: String,
    /// Slots.
    pub slots: i64,
    /// What it said it can run (JSON: job kinds, learner).
    pub capabilities: serde_json::Value,
    /// A job it holds (the oldest, when it holds several).
    pub current_job: Option<String>,
    /// Every job it holds.
    pub current_jobs: Vec<String>,
    /// Last heard from, Unix ms.
    pub last_heartbeat: i64,
    /// Jobs finished.
    pub jobs_done: i64,
    /// Seconds spent on finished jobs.
    pub busy_seconds: f64,
    /// Attempts failed or refused in a row since its last success or quarantine.
    pub strikes: i64,
    /// Quarantines since its last success (each twice as long as the one before).
    pub quarantines: i64,
    /// Quarantined until then (Unix ms, the database's clock); `None` when it is not.
    pub quarantined_until: Option<i64>,
}

/// A stored event.
#[derive(Debug, Clone)]
pub struct EventRow {
    /// Id (increasing).
    pub id: i64,
    /// Experiment.
    pub experiment_id: Option<i64>,
    /// Kind.
    pub kind: String,
    /// Data JSON.
    pub data: String,
}

impl Store {
    /// A job, read in one statement outside any transaction (a first look before one).
    pub async fn job(&self, id: i64) -> Result<Option<JobRow>> {
        let sql = format!("SELECT {JOB_COLUMNS} FROM jobs WHERE id = $1");
        let row = sqlx::query(&sql).bind(id).fetch_optional(&self.pool).await?;
        row.as_ref().map(JobRow::from_row).transpose()
    }

    /// Whether any job is ready for `worker`: one plain read, so an idle claimer's poll
    /// writes nothing.
    pub async fn any_claimable(
        &self,
        worker: &str,
        offer: q::Offer<'_>,
        kinds: &[String],
    ) -> Result<bool> {
        let sql = q::claimable(self.backend, kinds.len(), 0);
        Ok(q::bind_claim(&sql, worker, offer, kinds, &[])
            .fetch_optional(&self.pool)
            .await?
            .is_some())
    }

    /// Store the learner state a training attempt produced — whole, or (`base`) a delta onto
    /// the state of that attempt, which must be the one the experiment's iterations warm-start
    /// from now (its `learner_attempt`, the state the job was sent) — in a statement of its own
    /// before the completion's transaction, so the megabytes it weighs are written while no lock
    /// is held: as a file of the learner-state directory first when there is one, else in the
    /// row. Storing it twice (a retried completion) keeps the first. Returns the stored state's
    /// depth (deltas from the nearest whole state), or `None` for a delta onto any other state
    /// (another experiment's, an older link of the chain, another candidate's: nothing is
    /// stored).
    pub async fn insert_learner_state(
        &self,
        attempt: &str,
        job: i64,
        experiment: i64,
        data: Vec<u8>,
        base: Option<&str>,
    ) -> Result<Option<i64>> {
        let bytes = data.len() as i64;
        let (digest, inline) = self.put_state(attempt, data).await?;
        let sql = match base {
            None => {
                "INSERT INTO learner_states (attempt_id, job_id, experiment_id, bytes, data, \
                 digest, base_attempt, depth, created_at) VALUES ($1, $2, $3, $4, $5, $6, $7, 0, \
                 $8) ON CONFLICT (attempt_id) DO NOTHING RETURNING depth"
            }
            Some(_) => {
                "INSERT INTO learner_states (attempt_id, job_id, experiment_id, bytes, data, \
                 digest, base_attempt, depth, created_at) SELECT $1, $2, $3, $4, $5, $6, $7, \
                 b.depth + 1, $8 FROM learner_states b JOIN experiments e \
                 ON e.id = b.experiment_id AND e.learner_attempt = b.attempt_id \
                 WHERE b.attempt_id = $7 AND b.experiment_id = $3 \
                 ON CONFLICT (attempt_id) DO NOTHING RETURNING depth"
            }
        };
        let inserted: Option<i64> = sqlx::query_scalar(sql)
            .bind(attempt)
            .bind(job)
            .bind(experiment)
            .bind(bytes)
            .bind(inline)
            .bind(digest.as_deref())
            .bind(base)
            .bind(now_ms())
            .fetch_optional(&self.pool)
            .await?;
        if inserted.is_some() {
            return Ok(inserted);
        }
        // Stored before (a retried completion), or a delta onto nothing stored.
        let stored: Option<(i64, Option<String>)> =
            sqlx::query_as("SELECT depth, digest FROM learner_states WHERE attempt_id = $1")
                .bind(attempt)
                .fetch_optional(&self.pool)
                .await?;
        if let (Some(blobs), Some(written)) = (&self.states, digest)
            && stored.as_ref().is_none_or(|(_, kept)| kept.as_ref() != Some(&written))
        {
            blobs.states.remove(&[(attempt.to_owned(), written)]);
        }
        Ok(stored.map(|(depth, _)| depth))
    }

    /// Write a state's bytes where states are kept: a file (its digest returned, nothing for
    /// the row) or, without a directory or for a state under the inline size, the row itself
    /// (the bytes handed back, never copied).
    async fn put_state(&self, attempt: &str, data: Vec<u8>) -> Result<(Option<String>, Vec<u8>)> {
        match &self.states {
            Some(blobs) if data.len() >= self.inline_below => {
                let states = blobs.states.clone();
                let attempt = attempt.to_owned();
                let digest = tokio::task::spawn_blocking(move || states.write(&attempt, &data))
                    .await
                    .context("writing a learner state")??;
                Ok((Some(digest), Vec::new()))
            }
            _ => Ok((None, data)),
        }
    }

    /// Replace a stored delta by the whole state it composes to (`data`), so that its chain
    /// can go.
    pub async fn make_whole(&self, attempt: &str, data: Vec<u8>) -> Result<()> {
        let old: Option<Option<String>> =
            sqlx::query_scalar("SELECT digest FROM learner_states WHERE attempt_id = $1")
                .bind(attempt)
                .fetch_optional(&self.pool)
                .await?;
        let bytes = data.len() as i64;
        let (digest, inline) = self.put_state(attempt, data).await?;
        sqlx::query(
            "UPDATE learner_states SET base_attempt = NULL, depth = 0, bytes = $2, data = $3, \
             digest = $4 WHERE attempt_id = $1",
        )
        .bind(attempt)
        .bind(bytes)
        .bind(inline)
        .bind(digest.as_deref())
        .execute(&self.pool)
        .await?;
        if let (Some(blobs), Some(Some(old))) = (&self.states, old)
            && Some(&old) != digest.as_ref()
        {
            blobs.states.remove(&[(attempt.to_owned(), old)]);
        }
        Ok(())
    }

    /// The bytes of each link of a learner state's chain, read from the directory (checked
    /// against their digests) or the rows.
    pub async fn chain_bytes(&self, links: Vec<q::StateLink>) -> Result<Vec<Vec<u8>>> {
        let states = self.states.as_ref().map(|blobs| blobs.states.clone());
        tokio::task::spawn_blocking(move || {
            links
                .into_iter()
                .map(|link| match (&link.digest, &states) {
                    (Some(digest), Some(states)) => states.read(&link.attempt, digest),
                    (Some(_), None) => bail!(
                        "the learner state of attempt {} is a file, and this coordinator has \
                         no learner-state directory (--state-dir)",
                        link.attempt
                    ),
                    (None, _) => Ok(link.data),
                })
                .collect()
        })
        .await
        .context("reading a learner state")?
    }

    /// Remove the learner-state and policy files older than `grace` that no row names (a
    /// crash between a file and its row, or between a commit and its removals, a candidate's
    /// policy written before its completion was refused); returns how many went.
    pub async fn sweep_state_files(&self, grace: Duration) -> Result<usize> {
        let Some(blobs) = self.states.clone() else { return Ok(0) };
        let mut swept = 0;
        for (dir, policies) in [(blobs.states, false), (blobs.policies, true)] {
            let files = {
                let dir = dir.clone();
                tokio::task::spawn_blocking(move || dir.older_than(grace))
                    .await
                    .context("listing the learner states")??
            };
            if files.is_empty() {
                continue;
            }
            let mut tx = self.read().await?;
            let unnamed = if policies {
                q::unnamed_policy_files(&mut tx, &files).await?
            } else {
                q::unnamed_state_files(&mut tx, &files).await?
            };
            tx.commit().await?;
            dir.remove(&unnamed);
            swept += unnamed.len();
        }
        Ok(swept)
    }

    /// Write a trained policy as a file of the policy folder before the transaction that
    /// records its iteration, so its flushes happen with no lock held (the recording names the
    /// file); nothing without a directory or for a policy under the inline size. Hands the
    /// bytes back.
    pub async fn put_policy(&self, attempt: &str, policy: Vec<u8>) -> Result<Vec<u8>> {
        match &self.states {
            Some(blobs) if policy.len() >= self.inline_below => {
                let policies = blobs.policies.clone();
                let attempt = attempt.to_owned();
                tokio::task::spawn_blocking(move || {
                    policies.write(&attempt, &policy)?;
                    Ok::<_, anyhow::Error>(policy)
                })
                .await
                .context("writing a policy")?
            }
            _ => Ok(policy),
        }
    }

    /// Drop a learner state whose completion was refused (unless something keeps it).
    pub async fn delete_learner_state(&self, attempt: &str) -> Result<()> {
        let rows = sqlx::query(
            "DELETE FROM learner_states WHERE attempt_id = $1 AND attempt_id NOT IN \
             (SELECT learner_attempt FROM experiments WHERE learner_attempt IS NOT NULL) \
             AND NOT EXISTS (SELECT 1 FROM learner_states c WHERE c.base_attempt = $1) \
             RETURNING attempt_id, digest",
        )
        .bind(attempt)
        .fetch_all(&self.pool)
        .await?;
        if let Some(blobs) = &self.states {
            blobs.states.remove(&q::state_files(&rows));
        }
        Ok(())
    }
}
