-- The compute kernel: an experiment's training iterations all run on the kernel its first
-- leased training job ran on, and each iteration records its backend and kernel.
ALTER TABLE experiments ADD COLUMN kernel TEXT;
ALTER TABLE iterations ADD COLUMN backend TEXT;
ALTER TABLE iterations ADD COLUMN kernel TEXT;
