-- A stored label counts on its task and ends its trainer's lease in the same statement, so
-- the group-committing writer spends one statement per label and no path can forget either.
CREATE TRIGGER labels_counted AFTER INSERT ON labels
BEGIN
    UPDATE tasks SET labels_count = labels_count + 1 WHERE id = NEW.task_id;
    DELETE FROM leases WHERE task_id = NEW.task_id AND trainer_id = NEW.trainer_id;
END;

-- The latest expiry among a task's leases (0 when it has none): among tasks of equal
-- progress and priority, one nobody holds goes first, so a freshly leased task steps back
-- and leasing does not walk past every task other trainers hold. A lease given back (a
-- skip, a label, housekeeping) restores the task's place.
ALTER TABLE tasks ADD COLUMN leased_at INTEGER NOT NULL DEFAULT 0;

CREATE TRIGGER leases_stamp_task AFTER INSERT ON leases
BEGIN
    UPDATE tasks SET leased_at = MAX(leased_at, NEW.expires_at) WHERE id = NEW.task_id;
END;

CREATE TRIGGER leases_restamp_task AFTER UPDATE OF expires_at ON leases
BEGIN
    UPDATE tasks SET leased_at = MAX(leased_at, NEW.expires_at) WHERE id = NEW.task_id;
END;

CREATE TRIGGER leases_unstamp_task AFTER DELETE ON leases
BEGIN
    UPDATE tasks SET leased_at =
        COALESCE((SELECT MAX(expires_at) FROM leases WHERE task_id = OLD.task_id), 0)
    WHERE id = OLD.task_id;
END;

-- The queue in the order trainers are served (in progress first, then priority, then least
-- recently handed out, then age): leasing walks it and stops at the first task that fits.
CREATE INDEX tasks_queue ON tasks (experiment_id, labels_count DESC, priority DESC, leased_at, id)
    WHERE gold_choice IS NULL AND labels_count < redundancy;
