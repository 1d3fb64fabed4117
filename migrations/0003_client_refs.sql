-- A client names each uploaded segment at most once per experiment, so it can refer to it
-- when queueing pairs and when reading labels back.
CREATE UNIQUE INDEX segments_client_ref ON segments (experiment_id, client_ref)
    WHERE client_ref IS NOT NULL;
