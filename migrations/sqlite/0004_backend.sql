-- The learner backend an experiment asks for (native or tch) and the device it asks of tch:
-- its training jobs are leased only to workers that have them.
ALTER TABLE experiments ADD COLUMN backend TEXT;
ALTER TABLE experiments ADD COLUMN device TEXT;
