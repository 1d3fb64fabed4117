-- The first cut of the data model (DESIGN.md, "Data model").
-- Timestamps are Unix milliseconds: portable, sortable, cheap to compare.

CREATE TABLE experiments (
    id                   INTEGER PRIMARY KEY,
    name                 TEXT    NOT NULL UNIQUE,
    env_id               TEXT    NOT NULL,
    feedback_kinds       TEXT    NOT NULL DEFAULT 'pair',
    config               TEXT    NOT NULL,
    status               TEXT    NOT NULL DEFAULT 'running'
                                 CHECK (status IN ('running', 'paused', 'finished', 'failed')),
    error                TEXT,
    env_steps            INTEGER NOT NULL DEFAULT 0,
    policy_version       INTEGER NOT NULL DEFAULT 0,
    reward_model_version INTEGER NOT NULL DEFAULT 0,
    created_at           INTEGER NOT NULL,
    updated_at           INTEGER NOT NULL
);

CREATE TABLE trainers (
    id           INTEGER PRIMARY KEY,
    display_name TEXT    NOT NULL,
    role         TEXT    NOT NULL CHECK (role IN ('trainer', 'admin')),
    token_hash   TEXT    NOT NULL UNIQUE,
    created_at   INTEGER NOT NULL
);

CREATE TABLE segments (
    id             INTEGER PRIMARY KEY,
    experiment_id  INTEGER NOT NULL REFERENCES experiments (id),
    policy_version INTEGER NOT NULL,
    env_seed       INTEGER NOT NULL,
    start_step     INTEGER NOT NULL,
    length         INTEGER NOT NULL,
    -- JSON: observations, actions, true rewards and render states per step.
    data           TEXT    NOT NULL,
    true_return    REAL    NOT NULL,
    clip_key       TEXT    NOT NULL,
    -- JSON: frames, fps, width, height, columns, rows of the filmstrip.
    clip_meta      TEXT    NOT NULL,
    created_at     INTEGER NOT NULL
);
CREATE INDEX segments_by_clip ON segments (clip_key);

CREATE TABLE tasks (
    id               INTEGER PRIMARY KEY,
    experiment_id    INTEGER NOT NULL REFERENCES experiments (id),
    kind             TEXT    NOT NULL DEFAULT 'pair' CHECK (kind IN ('pair')),
    left_segment_id  INTEGER NOT NULL REFERENCES segments (id),
    right_segment_id INTEGER NOT NULL REFERENCES segments (id),
    priority         REAL    NOT NULL DEFAULT 0,
    redundancy       INTEGER NOT NULL DEFAULT 1,
    labels_count     INTEGER NOT NULL DEFAULT 0,
    created_at       INTEGER NOT NULL
);
CREATE INDEX tasks_open ON tasks (experiment_id, labels_count, redundancy);

CREATE TABLE leases (
    task_id    INTEGER NOT NULL REFERENCES tasks (id),
    trainer_id INTEGER NOT NULL REFERENCES trainers (id),
    expires_at INTEGER NOT NULL,
    PRIMARY KEY (task_id, trainer_id)
);

CREATE TABLE labels (
    id              INTEGER PRIMARY KEY,
    task_id         INTEGER NOT NULL REFERENCES tasks (id),
    experiment_id   INTEGER NOT NULL REFERENCES experiments (id),
    trainer_id      INTEGER NOT NULL REFERENCES trainers (id),
    choice          TEXT    NOT NULL CHECK (choice IN ('left', 'right', 'equal', 'cant_tell')),
    response_ms     INTEGER,
    idempotency_key TEXT,
    created_at      INTEGER NOT NULL,
    UNIQUE (task_id, trainer_id)
);
CREATE INDEX labels_by_experiment ON labels (experiment_id, id);
CREATE UNIQUE INDEX labels_idempotency ON labels (trainer_id, idempotency_key)
    WHERE idempotency_key IS NOT NULL;

CREATE TABLE models (
    id            INTEGER PRIMARY KEY,
    experiment_id INTEGER NOT NULL REFERENCES experiments (id),
    kind          TEXT    NOT NULL CHECK (kind IN ('reward', 'checkpoint')),
    version       INTEGER NOT NULL,
    weights       BLOB    NOT NULL,
    metrics       TEXT    NOT NULL DEFAULT '{}',
    created_at    INTEGER NOT NULL,
    UNIQUE (experiment_id, kind, version)
);

CREATE TABLE metrics (
    id            INTEGER PRIMARY KEY,
    experiment_id INTEGER NOT NULL REFERENCES experiments (id),
    env_steps     INTEGER NOT NULL,
    name          TEXT    NOT NULL,
    value         REAL    NOT NULL,
    created_at    INTEGER NOT NULL
);
CREATE INDEX metrics_by_name ON metrics (experiment_id, name, id);
