-- How the trainer played the pair before answering, as their page reports it: the time it
-- stood paused (or stepped frame by frame) while on screen, and the slowest speed it was
-- played at. A response time alone could not say whether the trainer watched at 1× or
-- studied the pair frame by frame. NULL: not reported (API clients, labels before this).
ALTER TABLE labels ADD COLUMN paused_ms INTEGER;
ALTER TABLE labels ADD COLUMN slowest_speed REAL;
