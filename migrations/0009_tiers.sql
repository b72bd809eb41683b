-- Priority levels for sale (issue 15, item 4): a zone policy may add an express tier (level 2,
-- its own share of the trips and its own bid weight) beside the standard pass (level 1). The
-- slot row keeps level 1's price, capacity, sold and held; each further level has a row of
-- slot_tiers with its own. Quotes and passes say their level.
ALTER TABLE zone_policies
    ADD COLUMN express_share double precision NOT NULL DEFAULT 0
        CHECK (express_share >= 0 AND express_share <= 0.4),
    ADD COLUMN express_weight double precision NOT NULL DEFAULT 2
        CHECK (express_weight >= 1 AND express_weight <= 10);

ALTER TABLE quotes ADD COLUMN level smallint NOT NULL DEFAULT 1 CHECK (level IN (1, 2));
ALTER TABLE passes ADD COLUMN level smallint NOT NULL DEFAULT 1 CHECK (level IN (1, 2));

-- What a pricing run decided for each level of a zone-hour with an express tier (both levels:
-- level 1 repeats the slot's price and capacity with its delay under both tiers).
CREATE TABLE pricing_run_tiers (
    run_id                 uuid NOT NULL,
    zone                   text NOT NULL,
    start_at               timestamptz NOT NULL,
    level                  smallint NOT NULL CHECK (level IN (1, 2)),
    share                  double precision NOT NULL,
    weight                 double precision NOT NULL,
    price_cents            bigint NOT NULL CHECK (price_cents >= 0),
    capacity               integer NOT NULL CHECK (capacity >= 0),
    expected_revenue_cents bigint NOT NULL,
    d_s_per_km             double precision NOT NULL,
    PRIMARY KEY (run_id, zone, start_at, level),
    FOREIGN KEY (run_id, zone, start_at) REFERENCES pricing_run_slots(run_id, zone, start_at)
);

-- The levels above 1 on sale in a slot: never oversold, like the slot itself.
CREATE TABLE slot_tiers (
    zone        text NOT NULL,
    start_at    timestamptz NOT NULL,
    level       smallint NOT NULL CHECK (level = 2),
    price_cents bigint NOT NULL CHECK (price_cents >= 0),
    capacity    integer NOT NULL CHECK (capacity >= 0),
    sold        integer NOT NULL DEFAULT 0 CHECK (sold >= 0),
    held        integer NOT NULL DEFAULT 0 CHECK (held >= 0),
    weight      double precision NOT NULL,
    updated_at  timestamptz NOT NULL,
    PRIMARY KEY (zone, start_at, level),
    FOREIGN KEY (zone, start_at) REFERENCES slots(zone, start_at),
    CONSTRAINT slot_tiers_not_oversold CHECK (sold + held <= capacity)
);
