-- Workers whose attempts fail, or whose results the coordinator refuses, again and again are
-- quarantined: `strikes` counts such attempts since the worker's last success; at three the
-- worker gets no job until `quarantined_until` (the database's clock, ms), for a time that
-- doubles with each quarantine (`quarantines`) since its last success.
ALTER TABLE workers ADD COLUMN strikes BIGINT NOT NULL DEFAULT 0;
ALTER TABLE workers ADD COLUMN quarantines BIGINT NOT NULL DEFAULT 0;
ALTER TABLE workers ADD COLUMN quarantined_until BIGINT;
-- The worker whose attempt at a job failed last: the job goes to another worker first.
ALTER TABLE jobs ADD COLUMN failed_by TEXT;
