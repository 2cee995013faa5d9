//! The coordinator's store: the only module that writes SQL. One schema, run through sqlx's
//! `Any` driver on SQLite (the embedded default: WAL, a busy timeout, foreign keys) or
//! Postgres, with each backend's migrations from `migrations/` applied at start-up.

use std::str::FromStr;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use sqlx::any::{AnyPoolOptions, AnyRow};
use sqlx::{Any, AnyPool, Executor, Row, Transaction};

/// A transaction on the store.
pub type Tx = Transaction<'static, Any>;

/// Which database is behind the pool.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    /// SQLite, embedded.
    Sqlite,
    /// PostgreSQL.
    Postgres,
}

const SQLITE_MIGRATIONS: &[(i64, &str, &str)] =
    &[(1, "initial", include_str!("../../migrations/sqlite/0001_initial.sql"))];
const POSTGRES_MIGRATIONS: &[(i64, &str, &str)] =
    &[(1, "initial", include_str!("../../migrations/postgres/0001_initial.sql"))];

/// The store: a connection pool and its backend.
#[derive(Debug, Clone)]
pub struct Store {
    pool: AnyPool,
    backend: Backend,
}

/// Now, in Unix milliseconds.
pub fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64)
}

impl Store {
    /// Connect to `url` (`sqlite://PATH`, created if missing, or `postgres://...`) and bring
    /// its schema up to date.
    pub async fn connect(url: &str) -> Result<Store> {
        sqlx::any::install_default_drivers();
        let backend = if url.starts_with("sqlite:") {
            Backend::Sqlite
        } else if url.starts_with("postgres:") || url.starts_with("postgresql:") {
            Backend::Postgres
        } else {
            bail!("--database-url must start with sqlite:// or postgres://, got {url:?}");
        };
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
            Backend::Postgres => AnyPoolOptions::new()
                .max_connections(16)
                .acquire_timeout(Duration::from_secs(10))
                .connect(url)
                .await
                .with_context(|| format!("cannot connect to {url}"))?,
        };
        let store = Store { pool, backend };
        store.migrate().await?;
        Ok(store)
    }

    /// Begin a transaction.
    pub async fn begin(&self) -> Result<Tx> {
        Ok(self.pool.begin().await?)
    }

    /// Whether the database answers.
    pub async fn ping(&self) -> bool {
        sqlx::query("SELECT 1").execute(&self.pool).await.is_ok()
    }

    async fn migrate(&self) -> Result<()> {
        let migrations = match self.backend {
            Backend::Sqlite => SQLITE_MIGRATIONS,
            Backend::Postgres => POSTGRES_MIGRATIONS,
        };
        let mut tx = self.begin().await?;
        if self.backend == Backend::Postgres {
            // One coordinator migrates at a time.
            sqlx::query("SELECT pg_advisory_xact_lock(72018001)").execute(&mut *tx).await?;
        }
        tx.execute(
            "CREATE TABLE IF NOT EXISTS abs_schema_migrations (version BIGINT PRIMARY KEY, \
             name TEXT NOT NULL, applied_at BIGINT NOT NULL)",
        )
        .await?;
        let applied: Vec<i64> = sqlx::query("SELECT version FROM abs_schema_migrations")
            .fetch_all(&mut *tx)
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
                .execute(&mut *tx)
                .await
                .with_context(|| format!("migration {version} ({name})"))?;
            sqlx::query(
                "INSERT INTO abs_schema_migrations (version, name, applied_at) VALUES ($1, $2, $3)",
            )
            .bind(*version)
            .bind(*name)
            .bind(now_ms())
            .execute(&mut *tx)
            .await?;
        }
        tx.commit().await?;
        Ok(())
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
        let mut tx = self.begin().await?;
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
        .execute(&mut *tx)
        .await?
        .rows_affected()
            == 1;
        let row = sqlx::query(&format!(
            "SELECT {DEMONSTRATION_COLUMNS} FROM demonstrations WHERE sha256 = $1"
        ))
        .bind(new.sha256)
        .fetch_one(&mut *tx)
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
        let mut tx = self.begin().await?;
        let users: Vec<i64> = sqlx::query(
            "SELECT e.id FROM experiment_demonstrations l JOIN experiments e \
             ON e.id = l.experiment_id WHERE l.demonstration_id = $1 \
             AND e.status IN ('pending', 'running') ORDER BY e.id",
        )
        .bind(id)
        .fetch_all(&mut *tx)
        .await?
        .iter()
        .map(|row| row.get::<i64, _>(0))
        .collect();
        if !users.is_empty() {
            return Ok(DeleteOutcome::InUse(users));
        }
        sqlx::query("DELETE FROM experiment_demonstrations WHERE demonstration_id = $1")
            .bind(id)
            .execute(&mut *tx)
            .await?;
        let deleted = sqlx::query("DELETE FROM demonstrations WHERE id = $1")
            .bind(id)
            .execute(&mut *tx)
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
    /// Cancel asked for.
    pub cancel_requested: bool,
    /// Created, Unix ms.
    pub created_at: i64,
    /// Last changed, Unix ms.
    pub updated_at: i64,
}

const EXPERIMENT_COLUMNS: &str = "id, name, method, task, seed, config, status, reason, \
    comparison_id, role, expert, selected, mixture, cancel_requested, created_at, updated_at";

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
            cancel_requested: row.try_get::<i64, _>("cancel_requested")? != 0,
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
    /// Demonstration ids.
    pub demonstrations: &'a [i64],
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
    /// The training curve JSON.
    pub dqn: String,
    /// Seconds.
    pub seconds: f64,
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
    /// Attempts so far.
    pub attempts: i64,
    /// Attempts allowed.
    pub max_attempts: i64,
    /// Lease end, Unix ms.
    pub lease_expires_at: Option<i64>,
    /// The current attempt's id (the fencing token).
    pub current_attempt: Option<String>,
    /// The worker holding it.
    pub worker_id: Option<String>,
    /// The last error.
    pub error: Option<String>,
}

const JOB_COLUMNS: &str = "id, experiment_id, comparison_id, kind, iteration, candidate, spec, \
    state, attempts, max_attempts, lease_expires_at, current_attempt, worker_id, error";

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
            max_attempts: row.try_get("max_attempts")?,
            lease_expires_at: row.try_get("lease_expires_at")?,
            current_attempt: row.try_get("current_attempt")?,
            worker_id: row.try_get("worker_id")?,
            error: row.try_get("error")?,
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
    /// Attempts allowed.
    pub max_attempts: i64,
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
    /// pending, succeeded or failed.
    pub status: String,
    /// Per-case results (JSON).
    pub results: Option<String>,
}

const EVALUATION_COLUMNS: &str =
    "id, experiment_id, comparison_id, task, agent, purpose, cases, status, results";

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
    /// Current job.
    pub current_job: Option<String>,
    /// Last heard from, Unix ms.
    pub last_heartbeat: i64,
    /// Jobs finished.
    pub jobs_done: i64,
    /// Seconds spent on finished jobs.
    pub busy_seconds: f64,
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

/// The experiment, job, iteration, evaluation, worker and event queries, each inside the
/// caller's transaction.
pub mod q {
    use super::*;

    /// Insert an experiment with its demonstration links; returns its id.
    pub async fn insert_experiment(tx: &mut Tx, new: &NewExperiment<'_>) -> Result<i64> {
        let now = now_ms();
        let row = sqlx::query(
            "INSERT INTO experiments (name, method, task, seed, config, status, comparison_id, \
             role, expert, cancel_requested, created_at, updated_at) \
             VALUES ($1, $2, $3, $4, $5, 'pending', $6, $7, $8, 0, $9, $9) RETURNING id",
        )
        .bind(new.name)
        .bind(new.method)
        .bind(new.task)
        .bind(new.seed)
        .bind(new.config)
        .bind(new.comparison.map(|c| c.0))
        .bind(new.comparison.map(|c| c.1.to_owned()))
        .bind(new.expert)
        .bind(now)
        .fetch_one(&mut **tx)
        .await?;
        let id: i64 = row.try_get(0)?;
        for demonstration in new.demonstrations {
            sqlx::query(
                "INSERT INTO experiment_demonstrations (experiment_id, demonstration_id) \
                 VALUES ($1, $2) ON CONFLICT DO NOTHING",
            )
            .bind(id)
            .bind(*demonstration)
            .execute(&mut **tx)
            .await?;
        }
        Ok(id)
    }

    /// An experiment.
    pub async fn experiment(tx: &mut Tx, id: i64) -> Result<Option<ExperimentRow>> {
        let row =
            sqlx::query(&format!("SELECT {EXPERIMENT_COLUMNS} FROM experiments WHERE id = $1"))
                .bind(id)
                .fetch_optional(&mut **tx)
                .await?;
        row.as_ref().map(ExperimentRow::from_row).transpose()
    }

    /// A page of experiments after id `after`; `comparison` limits it to one group.
    pub async fn experiments(
        tx: &mut Tx,
        after: i64,
        limit: i64,
        comparison: Option<i64>,
    ) -> Result<Vec<ExperimentRow>> {
        let rows = match comparison {
            Some(group) => {
                sqlx::query(&format!(
                    "SELECT {EXPERIMENT_COLUMNS} FROM experiments WHERE comparison_id = $1 \
                     AND id > $2 ORDER BY id LIMIT $3"
                ))
                .bind(group)
                .bind(after)
                .bind(limit)
                .fetch_all(&mut **tx)
                .await?
            }
            None => {
                sqlx::query(&format!(
                    "SELECT {EXPERIMENT_COLUMNS} FROM experiments WHERE id > $1 ORDER BY id \
                     LIMIT $2"
                ))
                .bind(after)
                .bind(limit)
                .fetch_all(&mut **tx)
                .await?
            }
        };
        rows.iter().map(ExperimentRow::from_row).collect()
    }

    /// The newest `limit` experiments older than id `before`, newest first.
    pub async fn latest_experiments(
        tx: &mut Tx,
        before: i64,
        limit: i64,
    ) -> Result<Vec<ExperimentRow>> {
        let rows = sqlx::query(&format!(
            "SELECT {EXPERIMENT_COLUMNS} FROM experiments WHERE id < $1 ORDER BY id DESC LIMIT $2"
        ))
        .bind(before)
        .bind(limit)
        .fetch_all(&mut **tx)
        .await?;
        rows.iter().map(ExperimentRow::from_row).collect()
    }

    /// Ids of experiments not yet finished.
    pub async fn unfinished_experiments(tx: &mut Tx) -> Result<Vec<i64>> {
        let rows = sqlx::query(
            "SELECT id FROM experiments WHERE status IN ('pending', 'running') ORDER BY id",
        )
        .fetch_all(&mut **tx)
        .await?;
        Ok(rows.iter().map(|row| row.get::<i64, _>(0)).collect())
    }

    /// The demonstration ids an experiment learns from.
    pub async fn experiment_demonstrations(tx: &mut Tx, id: i64) -> Result<Vec<i64>> {
        let rows = sqlx::query(
            "SELECT demonstration_id FROM experiment_demonstrations WHERE experiment_id = $1 \
             ORDER BY demonstration_id",
        )
        .bind(id)
        .fetch_all(&mut **tx)
        .await?;
        Ok(rows.iter().map(|row| row.get::<i64, _>(0)).collect())
    }

    /// A demonstration set's data.
    pub async fn demonstration_data(tx: &mut Tx, id: i64) -> Result<Option<Vec<u8>>> {
        let row = sqlx::query("SELECT data FROM demonstrations WHERE id = $1")
            .bind(id)
            .fetch_optional(&mut **tx)
            .await?;
        Ok(row.map(|row| row.get::<Vec<u8>, _>(0)))
    }

    /// Set an experiment's status (and reason).
    pub async fn set_status(
        tx: &mut Tx,
        id: i64,
        status: &str,
        reason: Option<&str>,
    ) -> Result<()> {
        sqlx::query(
            "UPDATE experiments SET status = $1, reason = $2, updated_at = $3 WHERE id = $4",
        )
        .bind(status)
        .bind(reason)
        .bind(now_ms())
        .bind(id)
        .execute(&mut **tx)
        .await?;
        Ok(())
    }

    /// Mark an experiment running if it is pending.
    pub async fn mark_running(tx: &mut Tx, id: i64) -> Result<bool> {
        Ok(sqlx::query(
            "UPDATE experiments SET status = 'running', updated_at = $1 WHERE id = $2 \
             AND status = 'pending'",
        )
        .bind(now_ms())
        .bind(id)
        .execute(&mut **tx)
        .await?
        .rows_affected()
            == 1)
    }

    /// Ask for an experiment to be cancelled.
    pub async fn request_cancel(tx: &mut Tx, id: i64) -> Result<()> {
        sqlx::query("UPDATE experiments SET cancel_requested = 1, updated_at = $1 WHERE id = $2")
            .bind(now_ms())
            .bind(id)
            .execute(&mut **tx)
            .await?;
        Ok(())
    }

    /// An experiment's learner state (the last iteration's).
    pub async fn learner_state(tx: &mut Tx, id: i64) -> Result<Option<Vec<u8>>> {
        let row = sqlx::query("SELECT learner_state FROM experiments WHERE id = $1")
            .bind(id)
            .fetch_optional(&mut **tx)
            .await?;
        Ok(row.and_then(|row| row.get::<Option<Vec<u8>>, _>(0)))
    }

    /// Replace an experiment's learner state.
    pub async fn set_learner_state(tx: &mut Tx, id: i64, state: &[u8]) -> Result<()> {
        sqlx::query("UPDATE experiments SET learner_state = $1, updated_at = $2 WHERE id = $3")
            .bind(state.to_vec())
            .bind(now_ms())
            .bind(id)
            .execute(&mut **tx)
            .await?;
        Ok(())
    }

    /// Record the selection.
    pub async fn set_selection(
        tx: &mut Tx,
        id: i64,
        selected: i64,
        mixture: Option<&str>,
    ) -> Result<()> {
        sqlx::query(
            "UPDATE experiments SET selected = $1, mixture = $2, learner_state = NULL, \
             updated_at = $3 WHERE id = $4",
        )
        .bind(selected)
        .bind(mixture)
        .bind(now_ms())
        .bind(id)
        .execute(&mut **tx)
        .await?;
        Ok(())
    }

    /// Insert an iteration; `Ok(false)` if it was already recorded.
    pub async fn insert_iteration(
        tx: &mut Tx,
        experiment: i64,
        row: &IterationRow,
        policy: Option<&[u8]>,
        job: i64,
    ) -> Result<bool> {
        Ok(sqlx::query(
            "INSERT INTO iterations (experiment_id, idx, t, w, mu, mu_std, dqn, seconds, policy, \
             job_id, created_at) VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11) \
             ON CONFLICT (experiment_id, idx) DO NOTHING",
        )
        .bind(experiment)
        .bind(row.index)
        .bind(row.t)
        .bind(&row.w)
        .bind(&row.mu)
        .bind(&row.mu_std)
        .bind(&row.dqn)
        .bind(row.seconds)
        .bind(policy.map(<[u8]>::to_vec))
        .bind(job)
        .bind(now_ms())
        .execute(&mut **tx)
        .await?
        .rows_affected()
            == 1)
    }

    /// An experiment's iterations, in order.
    pub async fn iterations(tx: &mut Tx, experiment: i64) -> Result<Vec<IterationRow>> {
        let rows = sqlx::query(
            "SELECT idx, t, w, mu, mu_std, dqn, seconds FROM iterations WHERE experiment_id = $1 \
             ORDER BY idx",
        )
        .bind(experiment)
        .fetch_all(&mut **tx)
        .await?;
        rows.iter()
            .map(|row| {
                Ok(IterationRow {
                    index: row.try_get("idx")?,
                    t: row.try_get("t")?,
                    w: row.try_get("w")?,
                    mu: row.try_get("mu")?,
                    mu_std: row.try_get("mu_std")?,
                    dqn: row.try_get("dqn")?,
                    seconds: row.try_get("seconds")?,
                })
            })
            .collect()
    }

    /// An experiment's iterations so far, the latest t, and the seconds the trained ones (all
    /// but π⁽⁰⁾) took in all.
    pub async fn iteration_count(tx: &mut Tx, experiment: i64) -> Result<(i64, Option<f64>, f64)> {
        let row = sqlx::query(
            "SELECT COUNT(*), (SELECT t FROM iterations WHERE experiment_id = $1 \
             ORDER BY idx DESC LIMIT 1), SUM(CASE WHEN idx > 0 THEN seconds ELSE 0.0 END) \
             FROM iterations WHERE experiment_id = $1",
        )
        .bind(experiment)
        .fetch_one(&mut **tx)
        .await?;
        Ok((row.try_get(0)?, row.try_get(1)?, row.try_get::<Option<f64>, _>(2)?.unwrap_or(0.0)))
    }

    /// The newest `limit` comparisons (id, name, creation time), newest first.
    pub async fn latest_comparisons(tx: &mut Tx, limit: i64) -> Result<Vec<(i64, String, i64)>> {
        let rows =
            sqlx::query("SELECT id, name, created_at FROM comparisons ORDER BY id DESC LIMIT $1")
                .bind(limit)
                .fetch_all(&mut **tx)
                .await?;
        rows.iter().map(|row| Ok((row.try_get(0)?, row.try_get(1)?, row.try_get(2)?))).collect()
    }

    /// An iteration's policy.
    pub async fn iteration_policy(
        tx: &mut Tx,
        experiment: i64,
        index: i64,
    ) -> Result<Option<Vec<u8>>> {
        let row =
            sqlx::query("SELECT policy FROM iterations WHERE experiment_id = $1 AND idx = $2")
                .bind(experiment)
                .bind(index)
                .fetch_optional(&mut **tx)
                .await?;
        Ok(row.and_then(|row| row.get::<Option<Vec<u8>>, _>(0)))
    }

    /// Store an experiment's deployed policy.
    pub async fn insert_policy(
        tx: &mut Tx,
        experiment: i64,
        iteration: i64,
        data: &[u8],
    ) -> Result<()> {
        sqlx::query(
            "INSERT INTO policies (experiment_id, iteration, data, created_at) \
             VALUES ($1, $2, $3, $4) ON CONFLICT (experiment_id) DO NOTHING",
        )
        .bind(experiment)
        .bind(iteration)
        .bind(data.to_vec())
        .bind(now_ms())
        .execute(&mut **tx)
        .await?;
        Ok(())
    }

    /// An experiment's deployed policy and its iteration.
    pub async fn policy(tx: &mut Tx, experiment: i64) -> Result<Option<(i64, Vec<u8>)>> {
        let row = sqlx::query("SELECT iteration, data FROM policies WHERE experiment_id = $1")
            .bind(experiment)
            .fetch_optional(&mut **tx)
            .await?;
        row.map(|row| Ok((row.try_get(0)?, row.try_get(1)?))).transpose()
    }

    /// Queue a job; returns its id.
    pub async fn insert_job(tx: &mut Tx, new: &NewJob<'_>) -> Result<i64> {
        let now = now_ms();
        let row = sqlx::query(
            "INSERT INTO jobs (experiment_id, comparison_id, kind, iteration, candidate, spec, \
             state, attempts, max_attempts, available_at, created_at, updated_at) \
             VALUES ($1, $2, $3, $4, $5, $6, 'queued', 0, $7, $8, $8, $8) RETURNING id",
        )
        .bind(new.experiment_id)
        .bind(new.comparison_id)
        .bind(new.kind)
        .bind(new.iteration)
        .bind(new.candidate)
        .bind(new.spec)
        .bind(new.max_attempts)
        .bind(now)
        .fetch_one(&mut **tx)
        .await?;
        Ok(row.try_get(0)?)
    }

    /// A job.
    pub async fn job(tx: &mut Tx, id: i64) -> Result<Option<JobRow>> {
        let row = sqlx::query(&format!("SELECT {JOB_COLUMNS} FROM jobs WHERE id = $1"))
            .bind(id)
            .fetch_optional(&mut **tx)
            .await?;
        row.as_ref().map(JobRow::from_row).transpose()
    }

    /// An experiment's jobs.
    pub async fn experiment_jobs(tx: &mut Tx, experiment: i64) -> Result<Vec<JobRow>> {
        let rows = sqlx::query(&format!(
            "SELECT {JOB_COLUMNS} FROM jobs WHERE experiment_id = $1 ORDER BY id"
        ))
        .bind(experiment)
        .fetch_all(&mut **tx)
        .await?;
        rows.iter().map(JobRow::from_row).collect()
    }

    /// The oldest job ready to run whose kind is in `kinds`.
    pub async fn next_queued(tx: &mut Tx, kinds: &[String]) -> Result<Option<JobRow>> {
        let rows = sqlx::query(&format!(
            "SELECT {JOB_COLUMNS} FROM jobs WHERE state = 'queued' AND available_at <= $1 \
             ORDER BY available_at, id LIMIT 64"
        ))
        .bind(now_ms())
        .fetch_all(&mut **tx)
        .await?;
        for row in &rows {
            let job = JobRow::from_row(row)?;
            if kinds.is_empty() || kinds.contains(&job.kind) {
                return Ok(Some(job));
            }
        }
        Ok(None)
    }

    /// Lease a queued job to a worker under a new attempt.
    pub async fn lease(
        tx: &mut Tx,
        job: i64,
        attempt: &str,
        worker: &str,
        lease_until: i64,
    ) -> Result<bool> {
        let now = now_ms();
        let leased = sqlx::query(
            "UPDATE jobs SET state = 'leased', attempts = attempts + 1, current_attempt = $1, \
             worker_id = $2, lease_expires_at = $3, updated_at = $4 \
             WHERE id = $5 AND state = 'queued'",
        )
        .bind(attempt)
        .bind(worker)
        .bind(lease_until)
        .bind(now)
        .bind(job)
        .execute(&mut **tx)
        .await?
        .rows_affected()
            == 1;
        if leased {
            sqlx::query(
                "INSERT INTO attempts (id, job_id, worker_id, started_at) VALUES ($1, $2, $3, $4)",
            )
            .bind(attempt)
            .bind(job)
            .bind(worker)
            .bind(now)
            .execute(&mut **tx)
            .await?;
        }
        Ok(leased)
    }

    /// Extend the lease of `attempt` on `job`; `false` when the attempt is not current.
    pub async fn extend_lease(
        tx: &mut Tx,
        job: i64,
        attempt: &str,
        lease_until: i64,
    ) -> Result<bool> {
        Ok(sqlx::query(
            "UPDATE jobs SET lease_expires_at = $1, updated_at = $2 WHERE id = $3 \
             AND current_attempt = $4 AND state = 'leased'",
        )
        .bind(lease_until)
        .bind(now_ms())
        .bind(job)
        .bind(attempt)
        .execute(&mut **tx)
        .await?
        .rows_affected()
            == 1)
    }

    /// End an attempt.
    pub async fn end_attempt(tx: &mut Tx, attempt: &str, outcome: &str) -> Result<()> {
        sqlx::query("UPDATE attempts SET ended_at = $1, outcome = $2 WHERE id = $3")
            .bind(now_ms())
            .bind(outcome)
            .bind(attempt)
            .execute(&mut **tx)
            .await?;
        Ok(())
    }

    /// Finish a job: succeeded (with its result kept for the engine), failed or cancelled.
    pub async fn finish_job(
        tx: &mut Tx,
        job: i64,
        state: &str,
        result: Option<&[u8]>,
        error: Option<&str>,
    ) -> Result<()> {
        sqlx::query(
            "UPDATE jobs SET state = $1, result = $2, error = $3, lease_expires_at = NULL, \
             updated_at = $4 WHERE id = $5",
        )
        .bind(state)
        .bind(result.map(<[u8]>::to_vec))
        .bind(error)
        .bind(now_ms())
        .bind(job)
        .execute(&mut **tx)
        .await?;
        Ok(())
    }

    /// Put a job back in the queue, available again at `available_at`.
    pub async fn requeue(tx: &mut Tx, job: i64, available_at: i64, error: &str) -> Result<()> {
        sqlx::query(
            "UPDATE jobs SET state = 'queued', current_attempt = NULL, worker_id = NULL, \
             lease_expires_at = NULL, available_at = $1, error = $2, updated_at = $3 \
             WHERE id = $4",
        )
        .bind(available_at)
        .bind(error)
        .bind(now_ms())
        .bind(job)
        .execute(&mut **tx)
        .await?;
        Ok(())
    }

    /// A finished job's result.
    pub async fn job_result(tx: &mut Tx, job: i64) -> Result<Option<Vec<u8>>> {
        let row = sqlx::query("SELECT result FROM jobs WHERE id = $1")
            .bind(job)
            .fetch_optional(&mut **tx)
            .await?;
        Ok(row.and_then(|row| row.get::<Option<Vec<u8>>, _>(0)))
    }

    /// Drop the results of an experiment's train jobs (their iteration is recorded).
    pub async fn clear_results(tx: &mut Tx, experiment: i64, iteration: i64) -> Result<()> {
        sqlx::query(
            "UPDATE jobs SET result = NULL WHERE experiment_id = $1 AND iteration = $2 \
             AND kind = 'train_iteration'",
        )
        .bind(experiment)
        .bind(iteration)
        .execute(&mut **tx)
        .await?;
        Ok(())
    }

    /// Cancel an experiment's queued and leased jobs (leased ones hear of it on their next
    /// heartbeat).
    pub async fn cancel_jobs(tx: &mut Tx, experiment: i64) -> Result<()> {
        sqlx::query(
            "UPDATE jobs SET state = 'cancelled', updated_at = $1 WHERE experiment_id = $2 \
             AND state IN ('queued', 'leased')",
        )
        .bind(now_ms())
        .bind(experiment)
        .execute(&mut **tx)
        .await?;
        Ok(())
    }

    /// Leased jobs whose lease ran out before `now`.
    pub async fn expired_leases(tx: &mut Tx, now: i64) -> Result<Vec<JobRow>> {
        let rows = sqlx::query(&format!(
            "SELECT {JOB_COLUMNS} FROM jobs WHERE state = 'leased' AND lease_expires_at < $1 \
             ORDER BY id"
        ))
        .bind(now)
        .fetch_all(&mut **tx)
        .await?;
        rows.iter().map(JobRow::from_row).collect()
    }

    /// Give every leased job a fresh lease (after a coordinator restart, so live workers can
    /// reconnect before their leases are judged).
    pub async fn renew_all_leases(tx: &mut Tx, until: i64) -> Result<()> {
        sqlx::query("UPDATE jobs SET lease_expires_at = $1 WHERE state = 'leased'")
            .bind(until)
            .execute(&mut **tx)
            .await?;
        Ok(())
    }

    /// Insert an evaluation; returns its id.
    #[allow(clippy::too_many_arguments)]
    pub async fn insert_evaluation(
        tx: &mut Tx,
        experiment: Option<i64>,
        comparison: Option<i64>,
        task: &str,
        agent: &str,
        purpose: &str,
        cases: &str,
    ) -> Result<i64> {
        let row = sqlx::query(
            "INSERT INTO evaluations (experiment_id, comparison_id, task, agent, purpose, cases, \
             status, created_at) VALUES ($1, $2, $3, $4, $5, $6, 'pending', $7) RETURNING id",
        )
        .bind(experiment)
        .bind(comparison)
        .bind(task)
        .bind(agent)
        .bind(purpose)
        .bind(cases)
        .bind(now_ms())
        .fetch_one(&mut **tx)
        .await?;
        Ok(row.try_get(0)?)
    }

    /// Attach an evaluation's job.
    pub async fn set_evaluation_job(tx: &mut Tx, evaluation: i64, job: i64) -> Result<()> {
        sqlx::query("UPDATE evaluations SET job_id = $1 WHERE id = $2")
            .bind(job)
            .bind(evaluation)
            .execute(&mut **tx)
            .await?;
        Ok(())
    }

    /// Finish an evaluation.
    pub async fn finish_evaluation(
        tx: &mut Tx,
        evaluation: i64,
        status: &str,
        results: Option<&str>,
    ) -> Result<()> {
        sqlx::query("UPDATE evaluations SET status = $1, results = $2 WHERE id = $3")
            .bind(status)
            .bind(results)
            .bind(evaluation)
            .execute(&mut **tx)
            .await?;
        Ok(())
    }

    /// An evaluation.
    pub async fn evaluation(tx: &mut Tx, id: i64) -> Result<Option<EvaluationRow>> {
        let row =
            sqlx::query(&format!("SELECT {EVALUATION_COLUMNS} FROM evaluations WHERE id = $1"))
                .bind(id)
                .fetch_optional(&mut **tx)
                .await?;
        row.as_ref().map(EvaluationRow::from_row).transpose()
    }

    /// The evaluations of an experiment or a comparison.
    pub async fn evaluations_of(
        tx: &mut Tx,
        experiment: Option<i64>,
        comparison: Option<i64>,
    ) -> Result<Vec<EvaluationRow>> {
        let rows = sqlx::query(&format!(
            "SELECT {EVALUATION_COLUMNS} FROM evaluations WHERE (experiment_id = $1 OR \
             comparison_id = $2) ORDER BY id"
        ))
        .bind(experiment.unwrap_or(-1))
        .bind(comparison.unwrap_or(-1))
        .fetch_all(&mut **tx)
        .await?;
        rows.iter().map(EvaluationRow::from_row).collect()
    }

    /// Insert a comparison; returns its id.
    pub async fn insert_comparison(tx: &mut Tx, name: &str, request: &str) -> Result<i64> {
        let row = sqlx::query(
            "INSERT INTO comparisons (name, request, created_at) VALUES ($1, $2, $3) RETURNING id",
        )
        .bind(name)
        .bind(request)
        .bind(now_ms())
        .fetch_one(&mut **tx)
        .await?;
        Ok(row.try_get(0)?)
    }

    /// A comparison's name, request and creation time.
    pub async fn comparison(tx: &mut Tx, id: i64) -> Result<Option<(String, String, i64)>> {
        let row = sqlx::query("SELECT name, request, created_at FROM comparisons WHERE id = $1")
            .bind(id)
            .fetch_optional(&mut **tx)
            .await?;
        row.map(|row| Ok((row.try_get(0)?, row.try_get(1)?, row.try_get(2)?))).transpose()
    }

    /// Record that a worker was heard from, and the job it holds.
    pub async fn touch_worker(
        tx: &mut Tx,
        id: &str,
        host: &str,
        version: &str,
        slots: i64,
    ) -> Result<()> {
        sqlx::query(
            "INSERT INTO workers (id, host, version, slots, last_seen) VALUES ($1, $2, $3, $4, $5) \
             ON CONFLICT (id) DO UPDATE SET host = $2, version = $3, slots = $4, last_seen = $5",
        )
        .bind(id)
        .bind(host)
        .bind(version)
        .bind(slots)
        .bind(now_ms())
        .execute(&mut **tx)
        .await?;
        Ok(())
    }

    /// Set or clear a worker's current job.
    pub async fn set_worker_job(tx: &mut Tx, id: &str, job: Option<i64>) -> Result<()> {
        sqlx::query("UPDATE workers SET current_job = $1, last_seen = $2 WHERE id = $3")
            .bind(job)
            .bind(now_ms())
            .bind(id)
            .execute(&mut **tx)
            .await?;
        Ok(())
    }

    /// Count a finished job for a worker.
    pub async fn worker_done(tx: &mut Tx, id: &str, seconds: f64) -> Result<()> {
        sqlx::query(
            "UPDATE workers SET jobs_done = jobs_done + 1, busy_seconds = busy_seconds + $1, \
             current_job = NULL, last_seen = $2 WHERE id = $3",
        )
        .bind(seconds)
        .bind(now_ms())
        .bind(id)
        .execute(&mut **tx)
        .await?;
        Ok(())
    }

    /// Workers heard from since `since`.
    pub async fn workers(tx: &mut Tx, since: i64) -> Result<Vec<WorkerRow>> {
        let rows = sqlx::query(
            "SELECT id, host, version, slots, current_job, last_seen, jobs_done, busy_seconds \
             FROM workers WHERE last_seen >= $1 ORDER BY id",
        )
        .bind(since)
        .fetch_all(&mut **tx)
        .await?;
        rows.iter()
            .map(|row| {
                Ok(WorkerRow {
                    id: row.try_get(0)?,
                    host: row.try_get(1)?,
                    version: row.try_get(2)?,
                    slots: row.try_get(3)?,
                    current_job: row.try_get::<Option<i64>, _>(4)?.map(|j| j.to_string()),
                    last_heartbeat: row.try_get(5)?,
                    jobs_done: row.try_get(6)?,
                    busy_seconds: row.try_get(7)?,
                })
            })
            .collect()
    }

    /// Append an event; returns its id.
    pub async fn insert_event(
        tx: &mut Tx,
        experiment: Option<i64>,
        kind: &str,
        data: &str,
    ) -> Result<i64> {
        let row = sqlx::query(
            "INSERT INTO events (experiment_id, kind, data, created_at) VALUES ($1, $2, $3, $4) \
             RETURNING id",
        )
        .bind(experiment)
        .bind(kind)
        .bind(data)
        .bind(now_ms())
        .fetch_one(&mut **tx)
        .await?;
        Ok(row.try_get(0)?)
    }

    /// An experiment's events (or everyone's) after id `after`.
    pub async fn events(tx: &mut Tx, experiment: Option<i64>, after: i64) -> Result<Vec<EventRow>> {
        let rows =
            match experiment {
                Some(experiment) => {
                    sqlx::query(
                        "SELECT id, experiment_id, kind, data FROM events WHERE experiment_id = $1 \
                     AND id > $2 ORDER BY id",
                    )
                    .bind(experiment)
                    .bind(after)
                    .fetch_all(&mut **tx)
                    .await?
                }
                None => sqlx::query(
                    "SELECT id, experiment_id, kind, data FROM events WHERE id > $1 ORDER BY id \
                     LIMIT 10000",
                )
                .bind(after)
                .fetch_all(&mut **tx)
                .await?,
            };
        rows.iter()
            .map(|row| {
                Ok(EventRow {
                    id: row.try_get(0)?,
                    experiment_id: row.try_get(1)?,
                    kind: row.try_get(2)?,
                    data: row.try_get(3)?,
                })
            })
            .collect()
    }

    /// Counts of experiments by status and jobs by state, for /metrics.
    pub async fn counts(tx: &mut Tx) -> Result<Vec<(String, String, i64)>> {
        let mut out = Vec::new();
        for (table, column) in [("experiments", "status"), ("jobs", "state")] {
            let rows =
                sqlx::query(&format!("SELECT {column}, COUNT(*) FROM {table} GROUP BY {column}"))
                    .fetch_all(&mut **tx)
                    .await?;
            for row in rows {
                out.push((table.to_owned(), row.try_get(0)?, row.try_get(1)?));
            }
        }
        Ok(out)
    }

    /// A job's attempts: id, worker, outcome, start and end.
    pub async fn job_attempts(tx: &mut Tx, job: i64) -> Result<Vec<serde_json::Value>> {
        let rows = sqlx::query(
            "SELECT id, worker_id, outcome, started_at, ended_at FROM attempts WHERE job_id = $1 \
             ORDER BY started_at, id",
        )
        .bind(job)
        .fetch_all(&mut **tx)
        .await?;
        rows.iter()
            .map(|row| {
                Ok(serde_json::json!({
                    "id": row.try_get::<String, _>(0)?,
                    "worker": row.try_get::<String, _>(1)?,
                    "outcome": row.try_get::<Option<String>, _>(2)?,
                    "started_at": row.try_get::<i64, _>(3)?,
                    "ended_at": row.try_get::<Option<i64>, _>(4)?,
                }))
            })
            .collect()
    }
}
