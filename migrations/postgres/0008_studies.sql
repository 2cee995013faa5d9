-- Studies: sweeps over settings and seeds, the figures their grouping reads, and what was done
-- to an experiment after it ended (extended or resumed).
-- A sweep: a base comparison, a grid over its settings and seeds. Each grid point is an
-- ordinary comparison (over the sweep's seeds) that names its sweep and point.
CREATE TABLE sweeps (
    id BIGSERIAL PRIMARY KEY,
    name TEXT NOT NULL,
    request TEXT NOT NULL,
    axes TEXT NOT NULL,
    points BIGINT NOT NULL,
    note TEXT NOT NULL DEFAULT '',
    created_at BIGINT NOT NULL
);
ALTER TABLE comparisons ADD COLUMN sweep_id BIGINT;
ALTER TABLE comparisons ADD COLUMN point BIGINT;
ALTER TABLE comparisons ADD COLUMN point_values TEXT;
CREATE INDEX comparisons_sweep ON comparisons(sweep_id, point);
-- One row of figures per finished evaluation (an experiment's final one, or the demonstrator's
-- of a comparison), written when its results are stored: what a sweep groups in SQL without
-- reading any evaluation's trajectories. distance and radius are over the in-view steps of
-- every case (NULL when none counts); p90 and worst are over the per-case mean distances.
CREATE TABLE figures (
    evaluation_id BIGINT PRIMARY KEY,
    experiment_id BIGINT,
    comparison_id BIGINT,
    task TEXT NOT NULL,
    role TEXT NOT NULL,
    seed BIGINT,
    distance DOUBLE PRECISION,
    radius DOUBLE PRECISION,
    in_view DOUBLE PRECISION NOT NULL,
    lost_share DOUBLE PRECISION NOT NULL,
    p90 DOUBLE PRECISION,
    worst DOUBLE PRECISION,
    cases BIGINT NOT NULL,
    created_at BIGINT NOT NULL
);
CREATE INDEX figures_comparison ON figures(comparison_id);
CREATE INDEX figures_experiment ON figures(experiment_id);
-- Provenance of what was done to an experiment after it ended: a JSON list of
-- {"action": "extend" | "resume", "at", "from_iterations", "to_iterations", "kernel", ...}.
ALTER TABLE experiments ADD COLUMN history TEXT NOT NULL DEFAULT '[]';
