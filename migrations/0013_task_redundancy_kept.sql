-- A task's own redundancy, kept while it is gold (a gold task takes every trainer's label),
-- so making it plain again restores it instead of giving it up to 10 labels; and when it
-- was withdrawn, so queueing the same pair again reopens it instead of answering "queued"
-- for a pair nobody is handed.
ALTER TABLE tasks ADD COLUMN plain_redundancy INTEGER;
ALTER TABLE tasks ADD COLUMN withdrawn_at INTEGER;
