-- A learner state is stored whole, or as a delta (what one iteration changed) onto the state of
-- the attempt `base_attempt` names, `depth` deltas from the nearest whole one. Its bytes are in
-- `data`, or, where `digest` is set, in the learner-state directory as a file of that checksum
-- (`data` is then empty).
ALTER TABLE learner_states ADD COLUMN base_attempt TEXT;
ALTER TABLE learner_states ADD COLUMN depth BIGINT NOT NULL DEFAULT 0;
ALTER TABLE learner_states ADD COLUMN digest TEXT;
CREATE INDEX learner_states_base ON learner_states(base_attempt);
