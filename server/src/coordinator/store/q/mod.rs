//! The experiment, job, iteration, evaluation, worker and event queries, each inside the
//! caller's transaction, in one file per table group — `experiments`, `learner_states`,
//! `iterations`, `queue` (jobs and their attempts), `evaluations`, `comparisons`, `workers`,
//! `event_log`, `labels` and `housekeeping` — all under the one `q::` name. Writes that depend
//! on a state read earlier say so in their `WHERE` and report whether they matched, so a
//! caller can tell a lost race from a transition.

use anyhow::Result;
use sqlx::Row;

use super::{
    Backend, EVALUATION_COLUMNS, EXPERIMENT_COLUMNS, EvaluationRow, EventRow, ExperimentRow,
    IterationRow, JOB_COLUMNS, JobRow, NewExperiment, NewJob, Tx, WorkerRow, now_ms, now_sql,
    policy_file, read_policy, row_lock,
};
#[cfg(test)]
use super::{Store, states};

/// Send a notification to every coordinator's listener when the transaction commits
/// (Postgres; nothing on SQLite, where there is one coordinator).
pub async fn notify(tx: &mut Tx, channel: &str, payload: &str) -> Result<()> {
    if tx.backend() == Backend::Postgres {
        sqlx::query("SELECT pg_notify($1, $2)")
            .bind(channel)
            .bind(payload)
            .execute(tx.connection())
            .await?;
    }
    Ok(())
}

mod comparisons;
mod evaluations;
mod event_log;
mod experiments;
mod housekeeping;
mod iterations;
mod labels;
mod learner_states;
mod queue;
mod workers;

pub use comparisons::*;
pub use evaluations::*;
pub use event_log::*;
pub use experiments::*;
pub use housekeeping::*;
pub use iterations::*;
pub use labels::*;
pub use learner_states::*;
pub use queue::*;
pub use workers::*;

#[cfg(test)]
mod tests;
