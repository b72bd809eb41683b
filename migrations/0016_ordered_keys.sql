-- Fewer and cheaper index writes for the rows a city writes by the million (issue 17, item 2:
-- a 318-zone day writes about 10,000 rows per zone-hour). Every rule stays.

-- A detection is one (zone, hour, plate): that unique key is now its primary key, and the
-- surrogate `id` (a sequence and one more index entry per detection, read by nothing) goes.
ALTER TABLE detections DROP CONSTRAINT detections_pkey;
ALTER TABLE detections DROP COLUMN id;
ALTER TABLE detections ADD CONSTRAINT detections_pkey PRIMARY KEY USING INDEX detections_once_uq;

-- A rebate is one (settlement, plate): that unique key is now its primary key, and the random
-- `id` (one more index entry per rebate, on a random page of an index that grows by millions a
-- day; read only to mark claimed and expired rebates, which now name their key) goes.
ALTER TABLE rebates
    DROP CONSTRAINT rebates_pkey,
    DROP COLUMN id,
    DROP CONSTRAINT rebates_settlement_id_plate_key,
    ADD CONSTRAINT rebates_pkey PRIMARY KEY (settlement_id, plate);

-- A detection's zone exists: checked once per statement instead of once per row. The per-row
-- foreign key ran PostgreSQL's key check for each of the ~2,000 detections of a zone-hour, with
-- a plan kept per connection; for a table as small as `zones` (a few pages) that plan is a
-- sequential scan comparing every zone's code, whatever the statistics. Measured on a 318-zone
-- day (pg_stat_user_tables, pg_stat_statements): in its first 2,544 zone-hours, `zones` was
-- scanned sequentially 1,756,912 times (292,516,391 rows read) for 2,171,062 detections, and in
-- the 8-10 am hours the checks took 71.9 of the detections' 134.0 s of insert time. The
-- statement trigger locks each distinct zone of the statement (KEY SHARE, as the foreign key
-- did, so a zone cannot go while its detections come in) and refuses the statement if one is
-- missing; a zone with detections cannot be deleted or renamed (the foreign key's other half).
-- The same constraint name and SQLSTATE (23503) as the foreign key's.
ALTER TABLE detections DROP CONSTRAINT detections_zone_fkey;

CREATE FUNCTION detections_zones_exist() RETURNS trigger LANGUAGE plpgsql AS $$
BEGIN
    IF (SELECT count(*) FROM (SELECT DISTINCT zone AS code FROM new_detections ORDER BY 1) n
        CROSS JOIN LATERAL (SELECT 1 FROM zones z WHERE z.code = n.code LIMIT 1 FOR KEY SHARE) z)
       <> (SELECT count(DISTINCT zone) FROM new_detections) THEN
        RAISE EXCEPTION 'detections: a detection names a zone that does not exist'
            USING ERRCODE = 'foreign_key_violation', CONSTRAINT = 'detections_zone_fkey';
    END IF;
    RETURN NULL;
END $$;

CREATE TRIGGER detections_zone_fkey AFTER INSERT ON detections
    REFERENCING NEW TABLE AS new_detections
    FOR EACH STATEMENT EXECUTE FUNCTION detections_zones_exist();

-- A parent row that has children can be neither deleted nor re-keyed (a foreign key's NO
-- ACTION), for the references that statement triggers check (here and in 0017). Arguments: the
-- parent's key column, the child table, its referencing column, the constraint's name. Parents
-- are deleted or re-keyed rarely (the service never does), so the query is planned each time.
CREATE FUNCTION keep_referenced() RETURNS trigger LANGUAGE plpgsql AS $$
DECLARE
    gone boolean := TG_OP = 'DELETE';
    referenced boolean;
BEGIN
    IF NOT gone THEN
        EXECUTE format('SELECT ($1).%1$I IS DISTINCT FROM ($2).%1$I', TG_ARGV[0])
            INTO gone USING NEW, OLD;
    END IF;
    IF gone THEN
        EXECUTE format('SELECT EXISTS (SELECT 1 FROM %I c WHERE c.%I = ($1).%I)',
                       TG_ARGV[1], TG_ARGV[2], TG_ARGV[0])
            INTO referenced USING OLD;
        IF referenced THEN
            RAISE EXCEPTION '% %: it has %', TG_TABLE_NAME, to_jsonb(OLD) ->> TG_ARGV[0], TG_ARGV[1]
                USING ERRCODE = 'foreign_key_violation', CONSTRAINT = TG_ARGV[3];
        END IF;
    END IF;
    RETURN CASE WHEN TG_OP = 'DELETE' THEN OLD ELSE NEW END;
END $$;

CREATE TRIGGER zones_keep_detected BEFORE DELETE OR UPDATE OF code ON zones
    FOR EACH ROW EXECUTE FUNCTION keep_referenced('code', 'detections', 'zone', 'detections_zone_fkey');

-- From this migration on, the ids of ledger transactions, passes, quotes and settlements are
-- UUIDv7 (time-ordered, made by the service), so a new row's key goes to the right
-- edge of its primary key's index instead of a random leaf: the part of each index that is
-- written stays in memory however large the index grows. Ids made before stay valid: an id
-- is still only an id, never a secret (sessions, device and payment tokens are random, and are
-- untouched).

-- A zone-hour's simulated trips (`zone_hour_results.pp`, `.mp`, hundreds of kB of JSON each)
-- and its job's configuration are compressed with lz4 where the server has it (PostgreSQL
-- built --with-lz4, as the distributions' are): pglz took 1.5 % of the server's CPU in a
-- 636-zone-hour day. Without lz4 the columns keep the server's default.
DO $$
BEGIN
    ALTER TABLE zone_hour_results ALTER COLUMN pp SET COMPRESSION lz4,
                                  ALTER COLUMN mp SET COMPRESSION lz4;
    ALTER TABLE jobs ALTER COLUMN payload SET COMPRESSION lz4;
EXCEPTION WHEN feature_not_supported THEN
    RAISE NOTICE 'lz4 is not available: zone-hour results keep the default compression';
END $$;
