-- The coordinator's store (SQLite). Times are Unix milliseconds; JSON is stored as TEXT.
CREATE TABLE demonstrations (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    name TEXT NOT NULL,
    task TEXT NOT NULL,
    source TEXT NOT NULL,
    sha256 TEXT NOT NULL UNIQUE,
    episodes BIGINT NOT NULL,
    steps BIGINT NOT NULL,
    statistics TEXT NOT NULL,
    data BLOB NOT NULL,
    created_at BIGINT NOT NULL
);

CREATE TABLE comparisons (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    name TEXT NOT NULL,
    request TEXT NOT NULL,
    created_at BIGINT NOT NULL
);

CREATE TABLE experiments (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    name TEXT NOT NULL,
    method TEXT NOT NULL,
    task TEXT NOT NULL,
    seed BIGINT NOT NULL,
    config TEXT NOT NULL,
    status TEXT NOT NULL,
    reason TEXT,
    comparison_id BIGINT REFERENCES comparisons(id),
    role TEXT,
    expert TEXT NOT NULL,
    learner_state BLOB,
    selected BIGINT,
    mixture TEXT,
    cancel_requested BIGINT NOT NULL DEFAULT 0,
    created_at BIGINT NOT NULL,
    updated_at BIGINT NOT NULL
);
CREATE INDEX experiments_status ON experiments(status);

CREATE TABLE experiment_demonstrations (
    experiment_id BIGINT NOT NULL REFERENCES experiments(id),
    demonstration_id BIGINT NOT NULL REFERENCES demonstrations(id),
    PRIMARY KEY (experiment_id, demonstration_id)
);
CREATE INDEX experiment_demonstrations_demonstration ON experiment_demonstrations(demonstration_id);

CREATE TABLE iterations (
    experiment_id BIGINT NOT NULL REFERENCES experiments(id),
    idx BIGINT NOT NULL,
    t DOUBLE PRECISION NOT NULL,
    w TEXT NOT NULL,
    mu TEXT NOT NULL,
    mu_std TEXT NOT NULL,
    dqn TEXT NOT NULL,
    seconds DOUBLE PRECISION NOT NULL,
    policy BLOB,
    job_id BIGINT NOT NULL,
    created_at BIGINT NOT NULL,
    PRIMARY KEY (experiment_id, idx)
);

CREATE TABLE jobs (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    experiment_id BIGINT REFERENCES experiments(id),
    comparison_id BIGINT REFERENCES comparisons(id),
    kind TEXT NOT NULL,
    iteration BIGINT,
    candidate BIGINT,
    spec TEXT NOT NULL,
    state TEXT NOT NULL,
    attempts BIGINT NOT NULL DEFAULT 0,
    max_attempts BIGINT NOT NULL,
    available_at BIGINT NOT NULL,
    lease_expires_at BIGINT,
    current_attempt TEXT,
    worker_id TEXT,
    result BLOB,
    error TEXT,
    created_at BIGINT NOT NULL,
    updated_at BIGINT NOT NULL
);
CREATE INDEX jobs_queue ON jobs(state, available_at);
CREATE INDEX jobs_experiment ON jobs(experiment_id);

CREATE TABLE attempts (
    id TEXT PRIMARY KEY,
    job_id BIGINT NOT NULL REFERENCES jobs(id),
    worker_id TEXT NOT NULL,
    started_at BIGINT NOT NULL,
    ended_at BIGINT,
    outcome TEXT
);
CREATE INDEX attempts_job ON attempts(job_id);

CREATE TABLE policies (
    experiment_id BIGINT PRIMARY KEY REFERENCES experiments(id),
    iteration BIGINT NOT NULL,
    data BLOB NOT NULL,
    created_at BIGINT NOT NULL
);

CREATE TABLE evaluations (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    experiment_id BIGINT REFERENCES experiments(id),
    comparison_id BIGINT REFERENCES comparisons(id),
    task TEXT NOT NULL,
    agent TEXT NOT NULL,
    purpose TEXT NOT NULL,
    cases TEXT NOT NULL,
    status TEXT NOT NULL,
    results TEXT,
    job_id BIGINT,
    created_at BIGINT NOT NULL
);

CREATE TABLE workers (
    id TEXT PRIMARY KEY,
    host TEXT NOT NULL,
    version TEXT NOT NULL,
    slots BIGINT NOT NULL,
    current_job BIGINT,
    last_seen BIGINT NOT NULL,
    jobs_done BIGINT NOT NULL DEFAULT 0,
    busy_seconds DOUBLE PRECISION NOT NULL DEFAULT 0
);

CREATE TABLE events (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    experiment_id BIGINT,
    kind TEXT NOT NULL,
    data TEXT NOT NULL,
    created_at BIGINT NOT NULL
);
CREATE INDEX events_experiment ON events(experiment_id, id);
