-- The clip that played to its end on the trainer's screen right before the pass of the clip
-- in which the press came (the same clip when it replayed): a press early in a clip reacts
-- to what that clip showed last, so its credit reaches back into it. NULL: none (the first
-- clip, a replay started by hand, or a client that does not say).
ALTER TABLE presses ADD COLUMN after_clip_id INTEGER REFERENCES watch_clips (id);
