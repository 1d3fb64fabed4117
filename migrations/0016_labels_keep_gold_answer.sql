-- A label keeps the gold answer its pair had when it was given (NULL: not gold then), so an
-- export tells attention checks from ordinary labels even after a pair's gold is changed.
-- Labels stored before this migration take their pair's gold answer as it is now.
ALTER TABLE labels ADD COLUMN gold_choice TEXT;
UPDATE labels SET gold_choice = (SELECT t.gold_choice FROM tasks t WHERE t.id = labels.task_id);
