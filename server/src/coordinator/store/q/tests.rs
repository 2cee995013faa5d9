//! The queries' tests against real databases.

use super::*;

async fn scratch() -> (Store, std::path::PathBuf) {
    let directory = std::env::temp_dir().join(format!(
        "abs-store-{}-{}",
        std::process::id(),
        uuid::Uuid::new_v4().simple()
    ));
    std::fs::create_dir_all(&directory).unwrap();
    let store =
        Store::connect(&format!("sqlite://{}", directory.join("abs.db").display())).await.unwrap();
    store.migrate().await.unwrap();
    (store, directory)
}

async fn leased_job(tx: &mut Tx, attempt: &str) -> i64 {
    let id = insert_job(
        tx,
        &NewJob {
            experiment_id: None,
            comparison_id: None,
            kind: "evaluate",
            iteration: None,
            candidate: None,
            spec: "{}",
            max_attempts: 5,
            preferred: None,
        },
    )
    .await
    .unwrap();
    lease(tx, id, attempt, "w", 60_000, "key").await.unwrap().unwrap();
    id
}

async fn expiry(tx: &mut Tx, job: i64) -> i64 {
    sqlx::query("SELECT lease_expires_at FROM jobs WHERE id = $1")
        .bind(job)
        .fetch_one(tx.connection())
        .await
        .unwrap()
        .get::<i64, _>(0)
}

async fn execute(tx: &mut Tx, sql: &str) {
    sqlx::query(sql).execute(tx.connection()).await.unwrap_or_else(|e| panic!("{sql}: {e}"));
}

/// The files in `directory` (not its folders).
fn files_in(directory: &std::path::Path) -> usize {
    std::fs::read_dir(directory)
        .unwrap()
        .filter(|entry| entry.as_ref().unwrap().path().is_file())
        .count()
}

async fn count(tx: &mut Tx, sql: &str) -> i64 {
    sqlx::query(sql).fetch_one(tx.connection()).await.unwrap().get::<i64, _>(0)
}

/// /metrics reads its gauges from indexes: with 100,000 attempts and as many finished jobs
/// stored, none of its queries reads the attempts, or the jobs beyond those in hand.
#[tokio::test]
async fn metrics_read_indexes_not_the_history() {
    let (store, directory) = scratch().await;
    let mut tx = store.write().await.unwrap();
    execute(
        &mut tx,
        "WITH RECURSIVE n(i) AS (SELECT 1 UNION ALL SELECT i + 1 FROM n WHERE i < 100000) \
         INSERT INTO jobs (kind, spec, state, max_attempts, available_at, created_at, \
         updated_at) SELECT 'evaluate', '{}', 'succeeded', 5, 0, 0, 0 FROM n",
    )
    .await;
    execute(
        &mut tx,
        "INSERT INTO attempts (id, job_id, worker_id, started_at, ended_at, outcome, number) \
         SELECT 'a' || id, id, 'w' || (id % 100), 0, 1, 'succeeded', 1 FROM jobs",
    )
    .await;
    assert_eq!(count(&mut tx, "SELECT COUNT(*) FROM attempts").await, 100_000);
    for sql in METRICS_QUERIES {
        let plan: Vec<String> = sqlx::query(&format!("EXPLAIN QUERY PLAN {sql}"))
            .bind(0i64)
            .fetch_all(tx.connection())
            .await
            .unwrap()
            .iter()
            .map(|row| row.get::<String, _>("detail"))
            .collect();
        let plan = plan.join("; ");
        assert!(!plan.contains("attempts"), "{sql}: {plan}");
        if sql.contains("FROM jobs") || sql.contains("FROM workers") {
            assert!(plan.contains("USING") && !plan.starts_with("SCAN jobs"), "{sql}: {plan}");
            assert!(plan.contains("SEARCH"), "{sql} reads only what it counts: {plan}");
        }
    }
    let (_, online) = counts(&mut tx, 0).await.unwrap();
    assert_eq!(online, 0);
    tx.commit().await.unwrap();
    let _ = std::fs::remove_dir_all(directory);
}

/// Pruning removes offline workers holding no job, old events of deleted experiments or of
/// none, and learner states nothing can use, and nothing else.
#[tokio::test]
async fn pruning_removes_only_what_nothing_needs() {
    let (store, directory) = scratch().await;
    let mut tx = store.write().await.unwrap();
    for sql in [
        "INSERT INTO experiments (id, name, method, task, seed, config, status, expert, \
         cancel_requested, created_at, updated_at, learner_attempt) VALUES \
         (1, 'live', 'irl', 'climb', 1, '{}', 'running', '[]', 0, 0, 0, 'warm'), \
         (2, 'done', 'irl', 'climb', 1, '{}', 'succeeded', '[]', 0, 0, 0, NULL)",
        "INSERT INTO jobs (id, experiment_id, kind, spec, state, max_attempts, available_at, \
         created_at, updated_at, worker_id, current_attempt) VALUES \
         (10, 1, 'train_iteration', '{}', 'leased', 5, 0, 0, 0, 'old-busy', 'busy')",
        "INSERT INTO workers (id, host, version, slots, last_seen) VALUES \
         ('old-idle', 'h', '0', 1, 10), ('old-busy', 'h', '0', 1, 10), ('recent', 'h', '0', 1, 5000)",
        "INSERT INTO events (experiment_id, kind, data, created_at) VALUES \
         (99, 'created', '{}', 10), (NULL, 'evaluated', '{}', 10), (NULL, 'evaluated', '{}', 5000), \
         (1, 'created', '{}', 10)",
        "INSERT INTO attempts (id, job_id, worker_id, started_at, number) VALUES \
         ('busy', 10, 'old-busy', 0, 1)",
        "INSERT INTO learner_states (attempt_id, job_id, experiment_id, bytes, data, created_at) \
         VALUES ('warm', 9, 1, 1, x'00', 0), ('busy', 10, 1, 1, x'00', 0), \
         ('stale', 8, 1, 1, x'00', 0), ('ended', 7, 2, 1, x'00', 0), ('lost', 6, 42, 1, x'00', 0)",
    ] {
        execute(&mut tx, sql).await;
    }
    let removed = prune(&mut tx, 1000, 1000).await.unwrap();
    assert_eq!(removed, 1 + 2 + 3);
    assert_eq!(prune(&mut tx, 1000, 1000).await.unwrap(), 0, "nothing left to prune");
    let names = |rows: Vec<sqlx::any::AnyRow>| -> Vec<String> {
        rows.iter().map(|row| row.get::<String, _>(0)).collect()
    };
    let workers = names(
        sqlx::query("SELECT id FROM workers ORDER BY id").fetch_all(tx.connection()).await.unwrap(),
    );
    assert_eq!(workers, ["old-busy", "recent"]);
    let states = names(
        sqlx::query("SELECT attempt_id FROM learner_states ORDER BY attempt_id")
            .fetch_all(tx.connection())
            .await
            .unwrap(),
    );
    assert_eq!(states, ["busy", "warm"]);
    assert_eq!(count(&mut tx, "SELECT COUNT(*) FROM events").await, 2);
    assert_eq!(count(&mut tx, "SELECT COUNT(*) FROM attempts").await, 1);
    tx.commit().await.unwrap();
    let _ = std::fs::remove_dir_all(directory);
}

/// After a silence, a lease from before it is pushed back by all of it, and one granted
/// after the outage (before the first tick) only by the moments since it was granted.
#[tokio::test]
async fn after_an_outage_a_lease_is_pushed_only_by_the_silence_it_lived_through() {
    let (store, directory) = scratch().await;
    let mut tx = store.write().await.unwrap();
    let before = leased_job(&mut tx, "before").await;
    let after = leased_job(&mut tx, "after").await;
    let now: i64 = sqlx::query(&format!("SELECT {}", now_sql(tx.backend())))
        .fetch_one(tx.connection())
        .await
        .unwrap()
        .get(0);
    for (job, renewed) in [(before, now - 20_000), (after, now - 500)] {
        sqlx::query("UPDATE jobs SET lease_renewed_at = $1 WHERE id = $2")
            .bind(renewed)
            .bind(job)
            .execute(tx.connection())
            .await
            .unwrap();
    }
    sqlx::query("UPDATE control_clock SET last_tick = $1")
        .bind(now - 10_000)
        .execute(tx.connection())
        .await
        .unwrap();
    let (old_before, old_after) = (expiry(&mut tx, before).await, expiry(&mut tx, after).await);
    let pushed = tick(&mut tx, 1_000).await.unwrap();
    assert!((10_000..11_000).contains(&pushed), "a silence of about 10 s, got {pushed} ms");
    let moved_before = expiry(&mut tx, before).await - old_before;
    let moved_after = expiry(&mut tx, after).await - old_after;
    assert_eq!(moved_before, pushed, "a lease from before the outage lived through it all");
    assert!((400..1_500).contains(&moved_after), "pushed by {moved_after} ms, not the outage");
    tx.commit().await.unwrap();
    let _ = std::fs::remove_dir_all(directory);
}

/// Experiments `ids` (running, nothing else that matters here), whose learner states the
/// tests store.
async fn experiments(store: &Store, ids: &[i64]) {
    let mut tx = store.write().await.unwrap();
    for id in ids {
        sqlx::query(
            "INSERT INTO experiments (id, name, method, task, seed, config, status, expert, \
             cancel_requested, created_at, updated_at) VALUES \
             ($1, 'e', 'irl', 'climb', 1, '{}', 'running', '[]', 0, 0, 0)",
        )
        .bind(id)
        .execute(tx.connection())
        .await
        .unwrap();
    }
    tx.commit().await.unwrap();
}

/// The next iteration of experiment `id` warm-starts from `attempt`'s learner state.
async fn warm_from(store: &Store, id: i64, attempt: &str) {
    let mut tx = store.write().await.unwrap();
    set_progress(&mut tx, id, "{}", Some(attempt)).await.unwrap();
    tx.commit().await.unwrap();
}

/// Learner states stored whole and as deltas, in a directory and in the database: a chain
/// reads back whole state first; a delta onto any state but the one the experiment
/// warm-starts from (another experiment's, an older link, another candidate's) is refused;
/// the state an experiment keeps keeps its chain, and whatever a committed transaction deleted
/// loses its file; a delta made whole ends its chain; the sweep removes only files no row
/// names.
#[tokio::test]
async fn learner_state_chains_keep_what_they_compose_from_and_nothing_else() {
    for in_directory in [true, false] {
        let (store, directory) = scratch().await;
        let store =
            if in_directory { store.with_inline_below(0) } else { store.without_state_dir() };
        assert_eq!(store.state_dir().is_some(), in_directory);
        let files = || -> usize { store.state_dir().map_or(0, files_in) };
        let id = |n: u8| format!("00000000-0000-0000-0000-00000000000{n}");
        experiments(&store, &[7, 8]).await;
        assert_eq!(
            store.insert_learner_state(&id(1), 1, 7, b"whole".to_vec(), None).await.unwrap(),
            Some(0)
        );
        // Before any iteration warm-starts from attempt 1, no delta applies to it.
        assert_eq!(
            store
                .insert_learner_state(&id(2), 2, 7, b"delta 2".to_vec(), Some(&id(1)))
                .await
                .unwrap(),
            None
        );
        warm_from(&store, 7, &id(1)).await;
        assert_eq!(
            store
                .insert_learner_state(&id(2), 2, 7, b"delta 2".to_vec(), Some(&id(1)))
                .await
                .unwrap(),
            Some(1)
        );
        warm_from(&store, 7, &id(2)).await;
        assert_eq!(
            store
                .insert_learner_state(&id(3), 3, 7, b"delta 3".to_vec(), Some(&id(2)))
                .await
                .unwrap(),
            Some(2)
        );
        // Attempt 1 is still stored (a link of 2's chain), but the iteration warm-started from
        // attempt 2: a delta onto 1 is not this iteration's, and nothing of it stays.
        assert_eq!(
            store
                .insert_learner_state(&id(6), 6, 7, b"delta 6".to_vec(), Some(&id(1)))
                .await
                .unwrap(),
            None
        );
        // A retried completion keeps what was stored first.
        assert_eq!(
            store
                .insert_learner_state(&id(3), 3, 7, b"delta 3".to_vec(), Some(&id(2)))
                .await
                .unwrap(),
            Some(2)
        );
        // A delta onto a state of another experiment is not stored, nor its file kept.
        assert_eq!(
            store
                .insert_learner_state(&id(4), 4, 8, b"delta 4".to_vec(), Some(&id(1)))
                .await
                .unwrap(),
            None
        );
        store.insert_learner_state(&id(5), 5, 7, b"other candidate".to_vec(), None).await.unwrap();
        assert_eq!(
            store
                .insert_learner_state(&id(6), 6, 7, b"delta 6".to_vec(), Some(&id(5)))
                .await
                .unwrap(),
            None,
            "a delta onto another candidate's state"
        );
        assert_eq!(files(), if in_directory { 4 } else { 0 });

        let mut tx = store.read().await.unwrap();
        let chain = learner_chain(&mut tx, &id(3)).await.unwrap();
        tx.commit().await.unwrap();
        let attempts: Vec<&str> = chain.iter().map(|l| l.attempt.as_str()).collect();
        assert_eq!(attempts, [id(1), id(2), id(3)]);
        let bytes = store.chain_bytes(chain).await.unwrap();
        assert_eq!(bytes, [b"whole".to_vec(), b"delta 2".to_vec(), b"delta 3".to_vec()]);

        // The next iteration warm-starts from attempt 3: its chain stays, the other goes.
        let mut tx = store.write().await.unwrap();
        set_progress(&mut tx, 7, "{}", Some(&id(3))).await.unwrap();
        tx.commit().await.unwrap();
        assert_eq!(files(), if in_directory { 3 } else { 0 });
        let left = |store: Store| async move {
            let mut tx = store.read().await.unwrap();
            let rows = sqlx::query("SELECT attempt_id FROM learner_states ORDER BY attempt_id")
                .fetch_all(tx.connection())
                .await
                .unwrap();
            tx.commit().await.unwrap();
            rows.iter().map(|row| row.get::<String, _>(0)).collect::<Vec<_>>()
        };
        assert_eq!(left(store.clone()).await, [id(1), id(2), id(3)]);

        // Made whole, attempt 3 needs nothing else; its chain goes at the next progress.
        store.make_whole(&id(3), b"whole 3".to_vec()).await.unwrap();
        let mut tx = store.write().await.unwrap();
        let chain = learner_chain(&mut tx, &id(3)).await.unwrap();
        assert_eq!(chain.len(), 1);
        set_progress(&mut tx, 7, "{}", Some(&id(3))).await.unwrap();
        // Rolled back: nothing deleted, so no file goes.
        drop(tx);
        assert_eq!(left(store.clone()).await, [id(1), id(2), id(3)]);
        assert_eq!(files(), if in_directory { 3 } else { 0 });
        let mut tx = store.write().await.unwrap();
        set_progress(&mut tx, 7, "{}", Some(&id(3))).await.unwrap();
        tx.commit().await.unwrap();
        assert_eq!(left(store.clone()).await, [id(3)]);
        assert_eq!(files(), usize::from(in_directory));
        let mut tx = store.read().await.unwrap();
        let chain = learner_chain(&mut tx, &id(3)).await.unwrap();
        tx.commit().await.unwrap();
        assert_eq!(store.chain_bytes(chain).await.unwrap(), [b"whole 3".to_vec()]);

        if let Some(states) = &store.states {
            // A file no row names (a crash between the file and its row) is swept; the kept
            // one is not.
            states.states.write(&id(9), b"orphan").unwrap();
            assert_eq!(files(), 2);
            assert_eq!(store.sweep_state_files(std::time::Duration::ZERO).await.unwrap(), 1);
            assert_eq!(files(), 1);
        }
        let mut tx = store.write().await.unwrap();
        drop_learner_states(&mut tx, 7).await.unwrap();
        tx.commit().await.unwrap();
        assert!(left(store.clone()).await.is_empty());
        assert_eq!(files(), 0);
        let _ = std::fs::remove_dir_all(directory);
    }
}

/// With a directory, a learner state under the inline size stays in its row (no file), one of
/// that size or more goes to the directory, and a chain of both reads back.
#[tokio::test]
async fn learner_states_under_the_inline_size_stay_in_their_rows() {
    let (store, directory) = scratch().await;
    let store = store.with_inline_below(8);
    let root = store.state_dir().expect("an SQLite file keeps its states beside it").to_owned();
    let files = || files_in(&root);
    let id = |n: u8| format!("00000000-0000-0000-0000-00000000000{n}");
    experiments(&store, &[7]).await;
    store.insert_learner_state(&id(1), 1, 7, b"8 bytes!".to_vec(), None).await.unwrap();
    assert_eq!(files(), 1);
    warm_from(&store, 7, &id(1)).await;
    store.insert_learner_state(&id(2), 2, 7, b"7 bytes".to_vec(), Some(&id(1))).await.unwrap();
    assert_eq!(files(), 1);
    let mut tx = store.read().await.unwrap();
    let chain = learner_chain(&mut tx, &id(2)).await.unwrap();
    tx.commit().await.unwrap();
    assert_eq!(chain.iter().map(|l| l.digest.is_some()).collect::<Vec<_>>(), [true, false]);
    assert_eq!(
        store.chain_bytes(chain).await.unwrap(),
        [b"8 bytes!".to_vec(), b"7 bytes".to_vec()]
    );
    let _ = std::fs::remove_dir_all(directory);
}

/// An iteration of experiment `experiment` at `index` with `policy`, trained by `attempt`.
async fn iteration_with(store: &Store, experiment: i64, index: i64, policy: &[u8], attempt: &str) {
    let row = IterationRow {
        index,
        t: 1.0,
        w: "[]".into(),
        mu: "[]".into(),
        mu_std: "[]".into(),
        mu_by_kind: "[]".into(),
        dqn: "{}".into(),
        seconds: 0.0,
        backend: String::new(),
        kernel: String::new(),
        rollouts: 1,
    };
    let mut tx = store.write().await.unwrap();
    assert!(
        insert_iteration(&mut tx, experiment, &row, Some(policy), Some(attempt), 1).await.unwrap()
    );
    tx.commit().await.unwrap();
}

async fn policy_of(store: &Store, experiment: i64, index: i64) -> Result<Option<Vec<u8>>> {
    let mut tx = store.read().await.unwrap();
    let policy = iteration_policy(&mut tx, experiment, index).await;
    tx.commit().await.unwrap();
    policy
}

/// With a directory, an iteration's policy of the inline size or more is a file of the
/// policy folder that its row names (written before the transaction or in it), one under it
/// stays in the row; a file reads back checked; the retention's drop and an experiment's
/// deletion remove the files of the rows they empty once they commit; the sweep removes only
/// the policy files no iteration names.
#[tokio::test]
async fn iteration_policies_of_the_inline_size_are_files_that_go_with_their_rows() {
    let (store, directory) = scratch().await;
    let store = store.with_inline_below(8);
    let root = store.state_dir().unwrap().join(states::POLICIES);
    let files = || files_in(&root);
    let id = |n: u8| format!("00000000-0000-0000-0000-00000000000{n}");
    experiments(&store, &[7, 8]).await;
    iteration_with(&store, 7, 1, b"8 bytes!", &id(1)).await;
    assert_eq!(files(), 1, "written in the transaction");
    assert_eq!(store.put_policy(&id(2), b"9 bytes!!".to_vec()).await.unwrap(), b"9 bytes!!");
    assert_eq!(files(), 2, "written before it");
    iteration_with(&store, 7, 2, b"9 bytes!!", &id(2)).await;
    assert_eq!(files(), 2, "the file written before is the one named");
    iteration_with(&store, 7, 3, b"7 bytes", &id(3)).await;
    iteration_with(&store, 8, 1, b"8 bytes?", &id(4)).await;
    assert_eq!(files(), 3);
    let mut tx = store.read().await.unwrap();
    let inline = count(&mut tx, "SELECT COUNT(*) FROM iterations WHERE policy IS NOT NULL").await;
    tx.commit().await.unwrap();
    assert_eq!(inline, 1, "only the small policy is in its row");
    for (experiment, index, bytes) in
        [(7, 1, &b"8 bytes!"[..]), (7, 2, b"9 bytes!!"), (7, 3, b"7 bytes"), (8, 1, b"8 bytes?")]
    {
        assert_eq!(policy_of(&store, experiment, index).await.unwrap().unwrap(), bytes);
    }
    // A damaged file is refused, not handed on.
    let digest = states::digest(b"8 bytes?");
    std::fs::write(root.join(format!("{}.{digest}", id(4))), b"8 bytez?").unwrap();
    let damaged = policy_of(&store, 8, 1).await.unwrap_err().to_string();
    assert!(damaged.contains("is damaged"), "{damaged}");
    // A policy written for a completion that never recorded it is swept; the named ones stay.
    store.put_policy(&id(5), b"orphaned".to_vec()).await.unwrap();
    assert_eq!(files(), 4);
    assert_eq!(store.sweep_state_files(std::time::Duration::ZERO).await.unwrap(), 1);
    assert_eq!(files(), 3);
    // The retention drops experiment 7's policies, rows and files alike.
    let mut tx = store.write().await.unwrap();
    drop_iteration_policies(&mut tx, 7).await.unwrap();
    assert_eq!(files(), 3, "nothing goes before the commit");
    tx.commit().await.unwrap();
    assert_eq!(files(), 1);
    assert_eq!(policy_of(&store, 7, 1).await.unwrap(), None);
    assert_eq!(policy_of(&store, 7, 3).await.unwrap(), None);
    let mut tx = store.write().await.unwrap();
    delete_experiment(&mut tx, 8).await.unwrap();
    tx.commit().await.unwrap();
    assert_eq!(files(), 0);
    let _ = std::fs::remove_dir_all(directory);
}
