-- Tags and notes: labels people give experiments and comparisons to find and explain them.
-- Nothing that runs reads them. A tag row belongs to one owner (`kind` experiment or
-- comparison, `owner_id` its id) and goes when its owner is deleted.
ALTER TABLE experiments ADD COLUMN note TEXT NOT NULL DEFAULT '';
ALTER TABLE comparisons ADD COLUMN note TEXT NOT NULL DEFAULT '';
CREATE TABLE tags (
    kind TEXT NOT NULL,
    owner_id BIGINT NOT NULL,
    tag TEXT NOT NULL,
    PRIMARY KEY (kind, owner_id, tag)
);
CREATE INDEX tags_by_tag ON tags (kind, tag, owner_id);
