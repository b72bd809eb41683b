-- Which process (host:pid) holds a running job, so that the dashboard shows each worker's
-- zone-hours in progress (the finished ones are in zone_hour_results.worker).
ALTER TABLE jobs ADD COLUMN claimed_by text;
