-- The housekeeping's search for idle anonymous visitors asks, per visitor, whether they
-- skipped anything: an index by trainer keeps that from scanning every skip each minute.
CREATE INDEX skips_by_trainer ON skips (trainer_id);
