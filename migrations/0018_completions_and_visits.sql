-- How a completion came about: 'quota' (every quota met; NULL on completions recorded
-- before this migration, which were all that) or 'study_closed' (the study filled up or
-- finished while the trainer was in it, after they had done some of its work: they are
-- shown the code, and the researcher can tell them from those who met the quota).
ALTER TABLE enrolments ADD COLUMN completed_by TEXT
    CHECK (completed_by IS NULL OR completed_by IN ('quota', 'study_closed'));

-- The platform ids of every later visit through a join link that differ from the
-- enrolment's (a second device with a new Prolific SESSION_ID, a second MTurk assignment):
-- the enrolment keeps the first visit's, so without these a later submission could not be
-- matched to anyone.
CREATE TABLE enrolment_visits (
    id            INTEGER PRIMARY KEY AUTOINCREMENT,
    trainer_id    INTEGER NOT NULL REFERENCES trainers (id),
    experiment_id INTEGER NOT NULL REFERENCES experiments (id),
    study_id      TEXT,
    session_id    TEXT,
    created_at    INTEGER NOT NULL
);
CREATE INDEX enrolment_visits_by_trainer ON enrolment_visits (trainer_id, experiment_id, id);
