-- Ĥ, the model of trainers' evaluative feedback (issue 5), is versioned like the reward model:
-- the models table's kind check gains 'h'. SQLite cannot alter a CHECK, so the table is
-- rebuilt; nothing references models, so its rows move over unchanged.
CREATE TABLE models_new (
    id            INTEGER PRIMARY KEY,
    experiment_id INTEGER NOT NULL REFERENCES experiments (id),
    kind          TEXT    NOT NULL CHECK (kind IN ('reward', 'checkpoint', 'h')),
    version       INTEGER NOT NULL,
    weights       BLOB    NOT NULL,
    metrics       TEXT    NOT NULL DEFAULT '{}',
    created_at    INTEGER NOT NULL,
    UNIQUE (experiment_id, kind, version)
);
INSERT INTO models_new (id, experiment_id, kind, version, weights, metrics, created_at)
    SELECT id, experiment_id, kind, version, weights, metrics, created_at FROM models;
DROP TABLE models;
ALTER TABLE models_new RENAME TO models;
