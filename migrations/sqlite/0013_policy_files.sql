-- An iteration's policy is kept in its row (`policy`) or, where `policy_digest` is set, as a
-- file of the learner-state directory's `policies/` folder named by the attempt that trained it
-- (`policy_attempt`) and that checksum (`policy` is then NULL).
ALTER TABLE iterations ADD COLUMN policy_attempt TEXT;
ALTER TABLE iterations ADD COLUMN policy_digest TEXT;
CREATE INDEX iterations_policy_attempt ON iterations(policy_attempt);
