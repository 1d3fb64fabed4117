-- Every configuration an experiment ran under, and the Clicker version that set it: its
-- creation, then each settings change (PATCH, the dashboard's settings box). The
-- experiment row holds only the current one, so a study changed while it ran could not be
-- reported as run. Experiments made before this migration have their history from its
-- first change on.
CREATE TABLE experiment_config_changes (
    id               INTEGER PRIMARY KEY AUTOINCREMENT,
    experiment_id    INTEGER NOT NULL REFERENCES experiments (id),
    config           TEXT    NOT NULL,
    software_version TEXT    NOT NULL,
    created_at       INTEGER NOT NULL
);
CREATE INDEX experiment_config_changes_by_experiment
    ON experiment_config_changes (experiment_id, id);
