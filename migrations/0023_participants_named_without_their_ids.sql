-- Participants who joined through a platform before 24 Dec were named after their platform
-- id ("prolific 5f3a…"); later ones are "prolific participant", the id kept in external_id
-- alone, so that a trainers file shared without that column names nobody. The earlier ones
-- are renamed so the promise holds for a study that ran across the upgrade.
UPDATE trainers SET display_name = platform || ' participant'
WHERE platform IS NOT NULL AND external_id IS NOT NULL
  AND display_name = platform || ' ' || external_id;
