-- Hardening: what one bad worker, client or lost reply can do to others.
-- Why an evaluation's stored results were set aside (results stored by an older version that
-- did not check what workers sent; the repair that runs with this migration sets them aside).
ALTER TABLE evaluations ADD COLUMN problem TEXT;
-- A lease is acknowledged by its worker's first heartbeat; one that runs out unacknowledged
-- (its claim's reply was lost) is queued again without counting as a failure. Leases granted
-- before this migration count as acknowledged.
ALTER TABLE jobs ADD COLUMN acknowledged BIGINT NOT NULL DEFAULT 1;
-- The SHA-256 of the lease key the claim's reply carried: only the worker that claimed the
-- attempt knows it, and its Heartbeat, Complete and Fail must show it.
ALTER TABLE jobs ADD COLUMN lease_key TEXT;
-- When the lease was last granted or extended (the database's clock): after an outage only
-- the leases granted before it are pushed back.
ALTER TABLE jobs ADD COLUMN lease_renewed_at BIGINT;
-- What the workers page, /metrics and the retention sweep look up.
CREATE INDEX attempts_worker ON attempts(worker_id);
CREATE INDEX workers_last_seen ON workers(last_seen);
CREATE INDEX events_created ON events(created_at);
