-- How long a trainer held a pair by the server's clock: `leases.handed_at` is when the
-- pair was handed to them (kept while the lease lives, so a reload that hands the same pair
-- back does not restart it), and `labels.held_ms` the time from then to the label's
-- arrival. A label's `response_ms` is the trainer's page's own figure, which a script can
-- send as anything; this one it cannot. NULL: a label given without a lease (a script
-- naming task ids), or on a lease handed out before this migration.
ALTER TABLE leases ADD COLUMN handed_at INTEGER;
ALTER TABLE labels ADD COLUMN held_ms INTEGER;
