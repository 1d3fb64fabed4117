-- A client's segment has a true return only if the client sent its per-step rewards
-- (`true_rewards` in the upload's meta); until this migration every client segment stored 0
-- for one it did not know. Readers answer null where it is not known.
ALTER TABLE segments ADD COLUMN true_return_known INTEGER NOT NULL DEFAULT 1
    CHECK (true_return_known IN (0, 1));
UPDATE segments SET true_return_known = 0 WHERE source = 'client';

-- A client queueing a pair finds the task it queued before for the same two segments.
CREATE INDEX tasks_by_segments ON tasks (left_segment_id, right_segment_id);
