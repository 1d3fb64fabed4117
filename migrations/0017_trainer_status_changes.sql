-- Every pause and resume of a trainer, who made it and why, kept for good: the trainers
-- table holds only the latest status and forgets the reason on resume, so a study's
-- exclusions could not be audited afterwards. `experiment_id` is where the change was made
-- (the quality rule's experiment, or the dashboard page it was made on); NULL for the
-- admin API, whose pause holds in every experiment. Changes made before this migration
-- are not known.
CREATE TABLE trainer_status_changes (
    id            INTEGER PRIMARY KEY AUTOINCREMENT,
    trainer_id    INTEGER NOT NULL REFERENCES trainers (id),
    status        TEXT    NOT NULL CHECK (status IN ('active', 'paused')),
    reason        TEXT,
    changed_by    TEXT    NOT NULL CHECK (changed_by IN ('admin', 'quality_rule')),
    experiment_id INTEGER REFERENCES experiments (id),
    created_at    INTEGER NOT NULL
);
CREATE INDEX trainer_status_changes_by_trainer ON trainer_status_changes (trainer_id, id);
