-- A client program that brings its own environment gets a token for its one experiment:
-- it uploads clips, queues and withdraws pairs and reads labels and presses there, and
-- reaches nothing else (the admin token reaches everything). Only the hash is kept.
CREATE TABLE client_tokens (
    id            INTEGER PRIMARY KEY,
    experiment_id INTEGER NOT NULL REFERENCES experiments (id),
    token_hash    TEXT    NOT NULL UNIQUE,
    note          TEXT    NOT NULL DEFAULT '',
    created_at    INTEGER NOT NULL,
    revoked_at    INTEGER
);
CREATE INDEX client_tokens_by_experiment ON client_tokens (experiment_id);
