-- The Monte-Carlo rollouts an iteration's μ averages (with `monte_carlo_precision` it grows as
-- t falls); NULL for iterations stored before it was kept.
ALTER TABLE iterations ADD COLUMN rollouts BIGINT;
