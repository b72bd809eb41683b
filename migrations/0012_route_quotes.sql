-- Route passes (issue 16, item 2): one quote, one purchase and one refund for the zones a trip
-- crosses in one hour (see backend/src/route_passes.rs).
--
-- A route quote holds one unit in each of its zones, all or none: each held unit is an ordinary
-- open quote row (level 1) pointing at its route quote, so the slots' `held`, the expiry sweep
-- (`release_expired`) and "one open quote per vehicle and zone-hour" count them like any quote.
-- Bought, the route is one ledger transaction (the wallet debited the total, city revenue
-- credited) and one ordinary pass row per zone, each pointing at its route; the entitlement
-- feed, settlement and statements read them as ordinary passes.

CREATE TABLE route_quotes (
    id           uuid PRIMARY KEY,
    user_id      uuid NOT NULL REFERENCES users(id),
    vehicle_id   uuid NOT NULL REFERENCES vehicles(id),
    start_at     timestamptz NOT NULL,
    -- In the order the driver gave them.
    zones        text[] NOT NULL CHECK (cardinality(zones) BETWEEN 2 AND 12),
    -- What the driver pays: the sum of its zones' quotes (each less its low-income discount).
    total_cents  bigint NOT NULL CHECK (total_cents >= 0),
    status       text NOT NULL CHECK (status IN ('open', 'used', 'expired')),
    created_at   timestamptz NOT NULL,
    expires_at   timestamptz NOT NULL
);
CREATE INDEX route_quotes_user_idx ON route_quotes(user_id, created_at DESC);

-- The zone quotes of a route quote (NULL for a quote of one zone).
ALTER TABLE quotes ADD COLUMN route_quote_id uuid REFERENCES route_quotes(id);
CREATE INDEX quotes_route_idx ON quotes(route_quote_id) WHERE route_quote_id IS NOT NULL;

-- The route a pass was bought with (its route quote's id; NULL for a pass of one zone).
ALTER TABLE passes ADD COLUMN route_id uuid REFERENCES route_quotes(id);
CREATE INDEX passes_route_idx ON passes(route_id) WHERE route_id IS NOT NULL;
