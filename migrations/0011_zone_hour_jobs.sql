-- A simulated day's zone-hours are jobs of the queue (kind 'zone_hour'), claimed with
-- FOR UPDATE SKIP LOCKED by the day's own process and by any `backend worker` on the same
-- database. Each job kind has its lease: a claim whose worker died is retaken after it.
ALTER TABLE jobs ADD COLUMN lease_s integer NOT NULL DEFAULT 600 CHECK (lease_s > 0);
CREATE INDEX jobs_ready_kind_idx ON jobs(kind, run_after) WHERE status = 'queued';
CREATE INDEX jobs_running_lease_idx ON jobs(locked_until) WHERE status = 'running';

-- The result of one zone-hour's two simulations (with the pass system and the baseline), written
-- once (the first finisher wins; a rerun after a lost lease changes nothing). `pp`/`mp` are
-- cleared once the day has read them; the row stays as the record of which worker did it.
CREATE TABLE zone_hour_results (
    run_id      uuid NOT NULL,
    zone        text NOT NULL,
    start_at    timestamptz NOT NULL,
    worker      text NOT NULL,
    pp          jsonb,
    mp          jsonb,
    created_at  timestamptz NOT NULL,
    PRIMARY KEY (run_id, zone, start_at)
);
