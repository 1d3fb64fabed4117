-- How long a trainer has watched an experiment's clips (the watch quota) is read from their
-- views: an index by trainer keeps that from scanning every view of every trainer.
CREATE INDEX watch_views_by_trainer ON watch_views (trainer_id, clip_id);
