-- With a `demonstration_episodes` budget an experiment learns from some episodes of a set: the
-- indices it kept, as a JSON list in increasing order, recorded at launch; NULL: every episode.
ALTER TABLE experiment_demonstrations ADD COLUMN episodes TEXT;
