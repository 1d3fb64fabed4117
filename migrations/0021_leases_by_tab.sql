-- Which of a trainer's browser tabs holds a lease (the label page's own id for itself,
-- kept in sessionStorage, so a reload is the same tab). A task a trainer holds comes back
-- first only to the tab holding it: two tabs of one participant were handed the same
-- pair, and every answer in the second was refused as given already. NULL: a client that
-- names no tab (the API), which is handed back what the trainer holds, as before.
ALTER TABLE leases ADD COLUMN tab TEXT;
