//! The repair that runs once, with migration 5, over rows that older versions stored without
//! checking what workers sent:
//!
//! - an evaluation whose results do not read, or fail the checks a result must now pass (finite
//!   numbers, a flight within the horizon, the figures its own trajectory gives), is set
//!   aside: its results cleared, its status `failed`, its `problem` saying why;
//! - an iteration whose training curve holds a number that was not finite (stored as JSON
//!   `null`) keeps an empty curve and a `problem` saying why.
//!
//! Both are read one row at a time, so the repair's memory does not grow with the history.

use abs_core::Task;
use abs_core::evaluation::CaseResult;
use anyhow::Result;
use sqlx::Row;

use super::Tx;

/// Repair what older versions stored; returns how many rows were set aside or emptied.
pub(super) async fn stored_results(tx: &mut Tx) -> Result<usize> {
    let mut repaired = 0;
    let ids: Vec<i64> = sqlx::query("SELECT id FROM evaluations WHERE results IS NOT NULL")
        .fetch_all(tx.connection())
        .await?
        .iter()
        .map(|row| row.get::<i64, _>(0))
        .collect();
    for id in ids {
        let row = sqlx::query("SELECT task, results FROM evaluations WHERE id = $1")
            .bind(id)
            .fetch_one(tx.connection())
            .await?;
        let task: String = row.try_get(0)?;
        let results: String = row.try_get(1)?;
        if let Some(problem) = evaluation_problem(&task, &results) {
            tracing::warn!(evaluation = id, %problem, "an evaluation's stored results set aside");
            sqlx::query(
                "UPDATE evaluations SET results = NULL, status = 'failed', problem = $1 \
                 WHERE id = $2",
            )
            .bind(format!("{problem}; set aside by the repair of migration 5"))
            .bind(id)
            .execute(tx.connection())
            .await?;
            repaired += 1;
        }
    }
    let keys: Vec<(i64, i64)> = sqlx::query("SELECT experiment_id, idx FROM iterations")
        .fetch_all(tx.connection())
        .await?
        .iter()
        .map(|row| Ok((row.try_get(0)?, row.try_get(1)?)))
        .collect::<Result<_>>()?;
    for (experiment, index) in keys {
        let dqn: String =
            sqlx::query("SELECT dqn FROM iterations WHERE experiment_id = $1 AND idx = $2")
                .bind(experiment)
                .bind(index)
                .fetch_one(tx.connection())
                .await?
                .try_get(0)?;
        if let Some(repaired_curve) = curve_repair(&dqn) {
            tracing::warn!(experiment, iteration = index, "an iteration's training curve emptied");
            sqlx::query("UPDATE iterations SET dqn = $1 WHERE experiment_id = $2 AND idx = $3")
                .bind(repaired_curve)
                .bind(experiment)
                .bind(index)
                .execute(tx.connection())
                .await?;
            repaired += 1;
        }
    }
    Ok(repaired)
}

/// What is wrong with an evaluation's stored results, if anything.
fn evaluation_problem(task: &str, results: &str) -> Option<String> {
    let task: Task = match task.parse() {
        Ok(task) => task,
        Err(error) => return Some(format!("its task does not read: {error}")),
    };
    let results: Vec<CaseResult> = match serde_json::from_str(results) {
        Ok(results) => results,
        Err(error) => return Some(format!("its stored results do not read ({error})")),
    };
    results.iter().enumerate().find_map(|(index, result)| {
        result.check(task, &result.case).err().map(|error| format!("case {index}: {error}"))
    })
}

/// The curve that replaces a training curve holding a `null` (a number that was not finite
/// when it was stored), or `None` when it is fine.
fn curve_repair(dqn: &str) -> Option<String> {
    let curve: serde_json::Value = serde_json::from_str(dqn).ok()?;
    let bad = ["returns", "losses", "epsilons"].iter().any(|series| {
        curve[series].as_array().is_some_and(|values| values.iter().any(|v| !v.is_number()))
    });
    bad.then(|| {
        serde_json::json!({
            "returns": [], "losses": [], "epsilons": [],
            "problem": "the curve held numbers that were not finite; emptied by the repair of \
                        migration 5",
        })
        .to_string()
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_results_and_curves_are_named_and_good_ones_left_alone() {
        assert!(
            evaluation_problem(
                "climb",
                "[{\"case\": {\"seed\": 1}, \"distance_error\": {\"mean\": null, \"std\": 0}}]"
            )
            .unwrap()
            .contains("do not read")
        );
        assert!(evaluation_problem("climb", "[]").is_none());
        assert!(
            curve_repair("{\"returns\": [1.0, null], \"losses\": [0, 0], \"epsilons\": [1, 1]}")
                .is_some()
        );
        assert!(curve_repair("{\"returns\": [1.0], \"losses\": [0], \"epsilons\": [1]}").is_none());
        let repaired: abs_core::training::TrainingCurve =
            serde_json::from_str(&curve_repair("{\"returns\": [null]}").unwrap()).unwrap();
        assert!(repaired.returns.is_empty(), "the emptied curve still reads as a curve");
    }
}
