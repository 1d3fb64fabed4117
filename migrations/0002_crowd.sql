-- The crowd (issue 4): sessions, invites, platform arrivals, enrolments, skips, gold tasks,
-- paused trainers, and segments uploaded by clients that bring their own environment.
-- Additive only: every earlier row stays valid.

-- A trainer may be signed in on several devices, and the admin through the dashboard:
-- each sign-in is one session, found by the hash of its token.
CREATE TABLE sessions (
    token_hash TEXT    PRIMARY KEY,
    trainer_id INTEGER NOT NULL REFERENCES trainers (id),
    -- NULL: until revoked.
    expires_at INTEGER,
    created_at INTEGER NOT NULL
);
CREATE INDEX sessions_by_trainer ON sessions (trainer_id);

-- Where a trainer came from: 'prolific', 'mturk', 'invite', 'api', or NULL (an anonymous visit).
ALTER TABLE trainers ADD COLUMN platform TEXT;
-- PROLIFIC_PID or MTurk workerId: one trainer per person per platform.
ALTER TABLE trainers ADD COLUMN external_id TEXT;
ALTER TABLE trainers ADD COLUMN status TEXT NOT NULL DEFAULT 'active'
    CHECK (status IN ('active', 'paused'));
ALTER TABLE trainers ADD COLUMN status_reason TEXT;
CREATE UNIQUE INDEX trainers_external ON trainers (platform, external_id)
    WHERE external_id IS NOT NULL;

-- Invite links: /join/{code}. The code is a secret, so only its hash is kept, with a short
-- prefix to tell invites apart in the dashboard.
CREATE TABLE invites (
    id            INTEGER PRIMARY KEY,
    experiment_id INTEGER NOT NULL REFERENCES experiments (id),
    code_hash     TEXT    NOT NULL UNIQUE,
    code_prefix   TEXT    NOT NULL,
    note          TEXT    NOT NULL DEFAULT '',
    -- NULL: any number of uses (a study link); 1: single-use.
    max_uses      INTEGER CHECK (max_uses IS NULL OR max_uses >= 1),
    uses          INTEGER NOT NULL DEFAULT 0,
    expires_at    INTEGER,
    revoked       INTEGER NOT NULL DEFAULT 0,
    created_at    INTEGER NOT NULL
);

-- A trainer's membership of an experiment, with the platform's ids for that study visit.
CREATE TABLE enrolments (
    trainer_id    INTEGER NOT NULL REFERENCES trainers (id),
    experiment_id INTEGER NOT NULL REFERENCES experiments (id),
    invite_id     INTEGER REFERENCES invites (id),
    -- Prolific STUDY_ID / MTurk hitId.
    study_id      TEXT,
    -- Prolific SESSION_ID / MTurk assignmentId.
    session_id    TEXT,
    instructions_seen_at INTEGER,
    completed_at  INTEGER,
    created_at    INTEGER NOT NULL,
    PRIMARY KEY (trainer_id, experiment_id)
);

-- A skipped task goes back to the pool and comes back to the same trainer only after the rest.
CREATE TABLE skips (
    task_id    INTEGER NOT NULL REFERENCES tasks (id),
    trainer_id INTEGER NOT NULL REFERENCES trainers (id),
    created_at INTEGER NOT NULL,
    PRIMARY KEY (task_id, trainer_id)
);

-- Gold tasks have a known answer and are shown to every trainer once, to score them.
ALTER TABLE tasks ADD COLUMN gold_choice TEXT CHECK (gold_choice IN ('left', 'right', 'equal'));
CREATE INDEX tasks_gold ON tasks (experiment_id) WHERE gold_choice IS NOT NULL;
CREATE INDEX leases_by_trainer ON leases (trainer_id);
CREATE INDEX labels_by_trainer ON labels (trainer_id, experiment_id);

-- 'sim': rendered by Clicker from a built-in environment; 'client': uploaded by a client
-- that runs its own environment, with the client's own reference for it.
ALTER TABLE segments ADD COLUMN source TEXT NOT NULL DEFAULT 'sim'
    CHECK (source IN ('sim', 'client'));
ALTER TABLE segments ADD COLUMN client_ref TEXT;
CREATE INDEX segments_by_experiment ON segments (experiment_id, id);
