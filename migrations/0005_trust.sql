-- Trust: devices bound to zones, detections that cannot rewrite the past, verified plates,
-- top-ups through a payment provider.

-- A device reads the feed of, and reports detections for, its own zones only. Devices created
-- before this migration keep reaching every zone that exists now (what they could do before);
-- new devices name their zones.
ALTER TABLE devices ADD COLUMN zones text[] NOT NULL DEFAULT '{}';
UPDATE devices SET zones = ARRAY(SELECT code FROM zones ORDER BY code);
ALTER TABLE devices ADD COLUMN revoked_by uuid REFERENCES users(id);

-- The same (zone, hour, plate) is stored once: a plate counts once in its zone-hour whatever
-- the number of cameras or retries.
DELETE FROM detections d USING detections e
 WHERE d.zone = e.zone AND d.slot_start = e.slot_start AND d.plate = e.plate AND d.id > e.id;
DROP INDEX detections_slot_idx;
CREATE UNIQUE INDEX detections_once_uq ON detections(zone, slot_start, plate);

-- Rebates reach verified plates only. A vehicle is unverified when added; an admin verifies it
-- (in production: after a registration-document or DMV check).
ALTER TABLE vehicles ADD COLUMN verified_at timestamptz;
ALTER TABLE vehicles ADD COLUMN verified_by uuid REFERENCES users(id);

-- Top-ups: a pending top-up credits nothing; the provider's signed webhook settles it, once.
CREATE TABLE top_ups (
    id                  uuid PRIMARY KEY,
    user_id             uuid NOT NULL REFERENCES users(id),
    idempotency_key     text NOT NULL,
    amount_cents        bigint NOT NULL CHECK (amount_cents BETWEEN 1 AND 100000),
    status              text NOT NULL CHECK (status IN ('pending', 'succeeded', 'failed')),
    provider            text NOT NULL CHECK (provider IN ('test', 'webhook')),
    ledger_transaction  uuid UNIQUE REFERENCES ledger_transactions(id),
    created_at          timestamptz NOT NULL,
    resolved_at         timestamptz,
    UNIQUE (user_id, idempotency_key),
    -- Money moved if and only if the top-up succeeded.
    CHECK ((status = 'succeeded') = (ledger_transaction IS NOT NULL)),
    CHECK ((status = 'pending') = (resolved_at IS NULL))
);
CREATE INDEX top_ups_user_idx ON top_ups(user_id, created_at DESC);

-- Every provider event is processed once (its id is the key); replays change nothing.
CREATE TABLE payment_events (
    event_id      text PRIMARY KEY,
    type          text NOT NULL,
    top_up_id     uuid NOT NULL REFERENCES top_ups(id),
    amount_cents  bigint NOT NULL,
    outcome       text NOT NULL,
    received_at   timestamptz NOT NULL
);
