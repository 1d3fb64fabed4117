-- A visitor of a trainer page without a session becomes an anonymous trainer. One who did no
-- work within a day is forgotten by the housekeeping, so crawlers and drive-by visits do not
-- grow the trainers table without bound; this marks the trainers that may be forgotten
-- (admin-made trainers with a token, and platform or invite arrivals, never are).
ALTER TABLE trainers ADD COLUMN anonymous INTEGER NOT NULL DEFAULT 0 CHECK (anonymous IN (0, 1));
UPDATE trainers SET anonymous = 1
 WHERE role = 'trainer' AND platform IS NULL AND display_name = 'anonymous trainer';
