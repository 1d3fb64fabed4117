-- The next clip a trainer watches is the one after the newest they watched: found from
-- their own views, newest first, rather than by scanning every view of the experiment.
CREATE INDEX watch_views_by_trainer ON watch_views (trainer_id, clip_id);
