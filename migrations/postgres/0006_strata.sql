-- The worst-kind selection: μ of an iteration's policy on each kind of combined sequence (a
-- JSON list of lists; empty for iterations that did not fly stratified rollouts, including
-- every one stored before this migration).
ALTER TABLE iterations ADD COLUMN mu_by_kind TEXT NOT NULL DEFAULT '[]';
