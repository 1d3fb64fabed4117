-- Evaluative ("good dog / bad dog") feedback: clips of the current policy to watch, the
-- presses trainers give while watching, and how far each trainer watched each clip.
-- Additive only: every earlier row stays valid.

-- A watch clip: consecutive segments of one episode, played back to back as one clip.
CREATE TABLE watch_clips (
    id              INTEGER PRIMARY KEY,
    experiment_id   INTEGER NOT NULL REFERENCES experiments (id),
    policy_version  INTEGER NOT NULL,
    -- Version of the Ĥ model (the trainer's reinforcement) when the clip was made.
    h_version       INTEGER NOT NULL DEFAULT 0,
    -- Playback frames per second of the whole clip.
    fps             REAL    NOT NULL CHECK (fps > 0),
    -- Total frames over all its segments.
    frames          INTEGER NOT NULL CHECK (frames > 0),
    steps_per_frame INTEGER NOT NULL DEFAULT 1 CHECK (steps_per_frame >= 1),
    -- JSON array of segment ids: consecutive steps of one episode, in playing order.
    segment_ids     TEXT    NOT NULL,
    created_at      INTEGER NOT NULL
);
CREATE INDEX watch_clips_by_experiment ON watch_clips (experiment_id, id);

-- One press of a word (good, bad, …) while a clip played.
CREATE TABLE presses (
    id              INTEGER PRIMARY KEY,
    experiment_id   INTEGER NOT NULL REFERENCES experiments (id),
    clip_id         INTEGER NOT NULL REFERENCES watch_clips (id),
    trainer_id      INTEGER NOT NULL REFERENCES trainers (id),
    -- Global frame index within the clip (0-based, across its segments) on screen at the key event.
    frame           INTEGER NOT NULL CHECK (frame >= 0),
    word            TEXT    NOT NULL,
    -- The word's value in the experiment's vocabulary at insert time.
    value           REAL    NOT NULL,
    -- Frames per second actually shown (clip fps × the trainer's speed) at the press.
    display_fps     REAL    NOT NULL CHECK (display_fps > 0),
    -- The browser's wall clock at the key event, Unix ms.
    client_at_ms    INTEGER,
    -- The browser's id for the press: a retried batch never makes a second row.
    client_event_id TEXT    NOT NULL,
    created_at      INTEGER NOT NULL,
    UNIQUE (trainer_id, client_event_id)
);
CREATE INDEX presses_by_experiment ON presses (experiment_id, id);
CREATE INDEX presses_by_clip ON presses (clip_id);

-- How far each trainer watched each clip; its presence means "this trainer saw this clip".
CREATE TABLE watch_views (
    clip_id        INTEGER NOT NULL REFERENCES watch_clips (id),
    trainer_id     INTEGER NOT NULL REFERENCES trainers (id),
    -- Highest frame reached + 1.
    frames_watched INTEGER NOT NULL CHECK (frames_watched >= 0),
    updated_at     INTEGER NOT NULL,
    PRIMARY KEY (clip_id, trainer_id)
);
