-- A stored label counts on its task and ends its trainer's lease in the same statement, so
-- the group-committing writer spends one statement per label and no path can forget either.
CREATE TRIGGER labels_counted AFTER INSERT ON labels
BEGIN
    UPDATE tasks SET labels_count = labels_count + 1 WHERE id = NEW.task_id;
    DELETE FROM leases WHERE task_id = NEW.task_id AND trainer_id = NEW.trainer_id;
END;

-- The queue in the order trainers are served (in progress first, then priority, then age):
-- leasing walks it and stops at the first open task that fits, instead of sorting them all.
CREATE INDEX tasks_queue ON tasks (experiment_id, labels_count DESC, priority DESC, id)
    WHERE gold_choice IS NULL AND labels_count < redundancy;
