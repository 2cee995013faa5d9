-- The control plane in the database: attempt numbers and failures counted apart, worker
-- affinity for warm starts, the loop's checkpoint, learner states in their own table, the
-- clock by which leases are judged, and workers' capabilities.
ALTER TABLE jobs ADD COLUMN failures BIGINT NOT NULL DEFAULT 0;
ALTER TABLE jobs ADD COLUMN preferred_worker TEXT;
ALTER TABLE jobs ADD COLUMN preferred_until BIGINT;
CREATE INDEX jobs_worker ON jobs(worker_id, state);
-- A transition reads an experiment's active jobs and one iteration's candidates, never all.
CREATE INDEX jobs_experiment_state ON jobs(experiment_id, state);
CREATE INDEX jobs_experiment_iteration ON jobs(experiment_id, iteration);
CREATE INDEX evaluations_experiment ON evaluations(experiment_id);
CREATE INDEX evaluations_comparison ON evaluations(comparison_id);

ALTER TABLE attempts ADD COLUMN number BIGINT NOT NULL DEFAULT 0;

ALTER TABLE experiments ADD COLUMN checkpoint TEXT;
ALTER TABLE experiments ADD COLUMN learner_attempt TEXT;

-- The learner state a training attempt produced, written in its own statement before the
-- completion's transaction; an experiment keeps the one its next iteration warm-starts from.
CREATE TABLE learner_states (
    attempt_id TEXT PRIMARY KEY,
    job_id BIGINT NOT NULL,
    experiment_id BIGINT NOT NULL,
    bytes BIGINT NOT NULL,
    data BYTEA NOT NULL,
    created_at BIGINT NOT NULL
);
CREATE INDEX learner_states_experiment ON learner_states(experiment_id);
-- Policies and learner states are float arrays that barely compress: store them as they are
-- rather than have every write try.
ALTER TABLE learner_states ALTER COLUMN data SET STORAGE EXTERNAL;
ALTER TABLE iterations ALTER COLUMN policy SET STORAGE EXTERNAL;
ALTER TABLE jobs ALTER COLUMN result SET STORAGE EXTERNAL;

-- The last time any coordinator reached the database (Unix ms, the database's clock). A gap
-- means nobody could have heard a heartbeat, so leases are pushed back by it.
CREATE TABLE control_clock (
    id BIGINT PRIMARY KEY,
    last_tick BIGINT NOT NULL
);
INSERT INTO control_clock (id, last_tick) VALUES (1, 0);

ALTER TABLE workers ADD COLUMN capabilities TEXT NOT NULL DEFAULT '{}';
