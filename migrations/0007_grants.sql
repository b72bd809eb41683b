-- Authority grants (the research's section 3.3 allocation variant): the city entitles a plate
-- (a bus, an ambulance, a delivery van, a cyclist's cargo bike, a low-income driver) for some
-- zones and a period, at a priority level. A granted plate is entitled like a pass holder (no
-- rebate) and counts against the zone-hour's share: a slot sells at most capacity - granted.

CREATE TABLE grants (
    id                uuid PRIMARY KEY,
    plate             text NOT NULL CHECK (plate ~ '^[A-Z0-9]{2,10}$'),
    kind              text NOT NULL CHECK (kind IN ('transit', 'emergency', 'delivery', 'cyclist', 'low_income', 'other')),
    -- NULL: every zone (also zones created later).
    zones             text[],
    from_at           timestamptz NOT NULL,
    -- NULL: open-ended.
    to_at             timestamptz,
    level             smallint NOT NULL CHECK (level BETWEEN 1 AND 3),
    note              text NOT NULL DEFAULT '',
    granted_by        uuid REFERENCES users(id),
    granted_by_email  text NOT NULL,
    created_at        timestamptz NOT NULL,
    -- Set when an admin ends the grant (DELETE): it is over from then on.
    ended_at          timestamptz,
    ended_by          uuid REFERENCES users(id),
    -- When the grant stops: the earlier of its end and the moment it was ended (NULL: never).
    active_until      timestamptz GENERATED ALWAYS AS (LEAST(to_at, ended_at)) STORED,
    CHECK (to_at IS NULL OR to_at > from_at),
    CHECK (zones IS NULL OR cardinality(zones) > 0)
);
CREATE INDEX grants_period_idx ON grants(from_at, active_until);
CREATE INDEX grants_plate_idx ON grants(plate);

-- The one definition of "granted in a zone-hour": a grant whose [from_at, active_until) overlaps
-- the hour [s, s + 1 h) and whose zones include z (z NULL: any zone; s NULL: any time).
CREATE FUNCTION grants_in_zone_hour(z text, s timestamptz) RETURNS SETOF grants
LANGUAGE sql STABLE AS $$
    SELECT g.* FROM grants g
    WHERE (s IS NULL OR (g.from_at < s + interval '1 hour' AND (g.active_until IS NULL OR g.active_until > s)))
      AND (z IS NULL OR g.zones IS NULL OR z = ANY (g.zones))
$$;

-- The granted plates of a zone-hour, one row per plate: its highest level (then its oldest grant).
CREATE FUNCTION granted_levels(z text, s timestamptz) RETURNS TABLE (plate text, level smallint, kind text, grant_id uuid)
LANGUAGE sql STABLE AS $$
    SELECT DISTINCT ON (g.plate) g.plate, g.level, g.kind, g.id FROM grants_in_zone_hour(z, s) g
    ORDER BY g.plate, g.level DESC, g.created_at, g.id
$$;

-- The expected granted vehicles of the zone-hour: each granted plate once per hour. Kept by the
-- grants module when a grant is created or ended (under a lock on slots), and set here for new slots.
ALTER TABLE slots ADD COLUMN granted integer NOT NULL DEFAULT 0 CHECK (granted >= 0);

CREATE FUNCTION slots_set_granted() RETURNS trigger LANGUAGE plpgsql AS $$
BEGIN
    NEW.granted := (SELECT count(*) FROM granted_levels(NEW.zone, NEW.start_at));
    RETURN NEW;
END $$;
CREATE TRIGGER slots_granted_on_insert BEFORE INSERT ON slots
    FOR EACH ROW EXECUTE FUNCTION slots_set_granted();

-- Sales never take sold + held past capacity - granted. Grants may arrive after passes are sold:
-- those passes stay valid (sold + held may then exceed capacity - granted), only further holds stop.
CREATE FUNCTION slots_refuse_sale_into_grants() RETURNS trigger LANGUAGE plpgsql AS $$
BEGIN
    RAISE EXCEPTION 'slot %/% would sell into its granted vehicles (sold % + held % > capacity % - granted %)',
        NEW.zone, NEW.start_at, NEW.sold, NEW.held, NEW.capacity, NEW.granted
        USING ERRCODE = 'check_violation', CONSTRAINT = 'slots_not_oversold_granted';
END $$;
CREATE TRIGGER slots_not_oversold_granted BEFORE UPDATE ON slots
    FOR EACH ROW
    WHEN (NEW.sold + NEW.held > OLD.sold + OLD.held AND NEW.sold + NEW.held > NEW.capacity - NEW.granted)
    EXECUTE FUNCTION slots_refuse_sale_into_grants();

-- The granted vehicles a forecast was computed with: the worker re-forecasts a slot whose count changed.
ALTER TABLE slot_forecasts ADD COLUMN granted integer NOT NULL DEFAULT 0;
