-- Each experiment counts its labels as they are stored (in the label's own statement, as
-- tasks do), so handing out a task can stop at the experiment's total_labels without
-- counting every label of a large study on each lease.
ALTER TABLE experiments ADD COLUMN labels_count INTEGER NOT NULL DEFAULT 0;
UPDATE experiments
   SET labels_count = (SELECT COUNT(*) FROM labels l WHERE l.experiment_id = experiments.id);
CREATE TRIGGER labels_counted_in_experiment AFTER INSERT ON labels
BEGIN
    UPDATE experiments SET labels_count = labels_count + 1 WHERE id = NEW.experiment_id;
END;
