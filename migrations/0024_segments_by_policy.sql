-- The dashboard's newest clips and GET .../clips read an experiment's segments by policy
-- version, newest first: without an index in that order SQLite read and sorted every
-- segment row of the experiment at each refresh (46 ms at 21,000 rows, growing with the study).
CREATE INDEX segments_by_policy ON segments (experiment_id, policy_version, id);
