-- The foreign keys of a purchase's rows, checked once per statement instead of once per row
-- (issue 17, item 2), as 0016-0017 did for detections, ledger entries and rebates. A purchase
-- batch of ~160 orders wrote quotes, passes and Idempotency-Keys whose eight per-row key checks
-- each started an executor for one index probe: in a steady-state profile of the 318-zone day
-- (perf, 50 s of the 8-10 am window) PostgreSQL's key checks (SPI_execute_snapshot) were 11.3 %
-- of the machine's CPU. The rules are the foreign keys' own, under their constraint names and
-- SQLSTATE (23503):
--   * a child's statement trigger finds every distinct parent by its key (an index probe each,
--     LATERAL with LIMIT 1) and locks it FOR KEY SHARE, as a key check does, in key order;
--     a statement naming a missing parent is refused whole;
--   * a child row whose referencing columns are updated is checked by a row trigger;
--   * a parent row with children can be neither deleted nor re-keyed (keep_referenced, now for
--     keys of several columns), nor its table truncated.
-- The foreign keys a purchase does not write by the batch stay (a pass's refund transaction and
-- route, a quote's route: NULL when written, so their checks cost nothing then).

ALTER TABLE quotes
    DROP CONSTRAINT quotes_vehicle_id_fkey,
    DROP CONSTRAINT quotes_user_id_fkey,
    DROP CONSTRAINT quotes_zone_start_at_fkey;
ALTER TABLE passes
    DROP CONSTRAINT passes_vehicle_owner_fkey,
    DROP CONSTRAINT passes_quote_id_fkey,
    DROP CONSTRAINT passes_purchase_transaction_fkey,
    DROP CONSTRAINT passes_zone_start_at_fkey;
ALTER TABLE idempotency_keys
    DROP CONSTRAINT idempotency_keys_user_id_fkey;

CREATE FUNCTION quotes_parents_exist() RETURNS trigger LANGUAGE plpgsql AS $$
DECLARE keys bigint; found bigint;
BEGIN
    SELECT count(*), count(p.found) INTO keys, found
      FROM (SELECT DISTINCT vehicle_id AS id FROM new_quotes WHERE vehicle_id IS NOT NULL ORDER BY 1) n
      LEFT JOIN LATERAL (SELECT true AS found FROM vehicles v WHERE v.id = n.id LIMIT 1 FOR KEY SHARE) p ON true;
    IF found <> keys THEN
        RAISE EXCEPTION 'quotes: a quote names a vehicle that does not exist'
            USING ERRCODE = 'foreign_key_violation', CONSTRAINT = 'quotes_vehicle_id_fkey';
    END IF;
    SELECT count(*), count(p.found) INTO keys, found
      FROM (SELECT DISTINCT user_id AS id FROM new_quotes WHERE user_id IS NOT NULL ORDER BY 1) n
      LEFT JOIN LATERAL (SELECT true AS found FROM users u WHERE u.id = n.id LIMIT 1 FOR KEY SHARE) p ON true;
    IF found <> keys THEN
        RAISE EXCEPTION 'quotes: a quote names a user that does not exist'
            USING ERRCODE = 'foreign_key_violation', CONSTRAINT = 'quotes_user_id_fkey';
    END IF;
    SELECT count(*), count(p.found) INTO keys, found
      FROM (SELECT DISTINCT zone, start_at FROM new_quotes WHERE zone IS NOT NULL AND start_at IS NOT NULL ORDER BY 1, 2) n
      LEFT JOIN LATERAL (SELECT true AS found FROM slots s WHERE s.zone = n.zone AND s.start_at = n.start_at LIMIT 1 FOR KEY SHARE) p ON true;
    IF found <> keys THEN
        RAISE EXCEPTION 'quotes: a quote names a slot that does not exist'
            USING ERRCODE = 'foreign_key_violation', CONSTRAINT = 'quotes_zone_start_at_fkey';
    END IF;
    RETURN NULL;
END $$;

CREATE TRIGGER quotes_parents_exist AFTER INSERT ON quotes
    REFERENCING NEW TABLE AS new_quotes
    FOR EACH STATEMENT EXECUTE FUNCTION quotes_parents_exist();

CREATE FUNCTION passes_parents_exist() RETURNS trigger LANGUAGE plpgsql AS $$
DECLARE keys bigint; found bigint;
BEGIN
    -- The pass's vehicle is its driver's.
    SELECT count(*), count(p.found) INTO keys, found
      FROM (SELECT DISTINCT vehicle_id, user_id FROM new_passes WHERE vehicle_id IS NOT NULL AND user_id IS NOT NULL ORDER BY 1, 2) n
      LEFT JOIN LATERAL (SELECT true AS found FROM vehicles v WHERE v.id = n.vehicle_id AND v.user_id = n.user_id LIMIT 1 FOR KEY SHARE) p ON true;
    IF found <> keys THEN
        RAISE EXCEPTION 'passes: a pass names a vehicle that is not its driver''s'
            USING ERRCODE = 'foreign_key_violation', CONSTRAINT = 'passes_vehicle_owner_fkey';
    END IF;
    SELECT count(*), count(p.found) INTO keys, found
      FROM (SELECT DISTINCT quote_id AS id FROM new_passes WHERE quote_id IS NOT NULL ORDER BY 1) n
      LEFT JOIN LATERAL (SELECT true AS found FROM quotes q WHERE q.id = n.id LIMIT 1 FOR KEY SHARE) p ON true;
    IF found <> keys THEN
        RAISE EXCEPTION 'passes: a pass names a quote that does not exist'
            USING ERRCODE = 'foreign_key_violation', CONSTRAINT = 'passes_quote_id_fkey';
    END IF;
    -- Ledger transactions are append-only (never deleted nor re-keyed): no lock.
    SELECT count(*), count(p.found) INTO keys, found
      FROM (SELECT DISTINCT purchase_transaction AS id FROM new_passes WHERE purchase_transaction IS NOT NULL) n
      LEFT JOIN LATERAL (SELECT true AS found FROM ledger_transactions t WHERE t.id = n.id LIMIT 1) p ON true;
    IF found <> keys THEN
        RAISE EXCEPTION 'passes: a pass names a purchase transaction that does not exist'
            USING ERRCODE = 'foreign_key_violation', CONSTRAINT = 'passes_purchase_transaction_fkey';
    END IF;
    SELECT count(*), count(p.found) INTO keys, found
      FROM (SELECT DISTINCT zone, start_at FROM new_passes WHERE zone IS NOT NULL AND start_at IS NOT NULL ORDER BY 1, 2) n
      LEFT JOIN LATERAL (SELECT true AS found FROM slots s WHERE s.zone = n.zone AND s.start_at = n.start_at LIMIT 1 FOR KEY SHARE) p ON true;
    IF found <> keys THEN
        RAISE EXCEPTION 'passes: a pass names a slot that does not exist'
            USING ERRCODE = 'foreign_key_violation', CONSTRAINT = 'passes_zone_start_at_fkey';
    END IF;
    RETURN NULL;
END $$;

CREATE TRIGGER passes_parents_exist AFTER INSERT ON passes
    REFERENCING NEW TABLE AS new_passes
    FOR EACH STATEMENT EXECUTE FUNCTION passes_parents_exist();

CREATE FUNCTION idempotency_keys_parents_exist() RETURNS trigger LANGUAGE plpgsql AS $$
DECLARE keys bigint; found bigint;
BEGIN
    SELECT count(*), count(p.found) INTO keys, found
      FROM (SELECT DISTINCT user_id AS id FROM new_keys WHERE user_id IS NOT NULL ORDER BY 1) n
      LEFT JOIN LATERAL (SELECT true AS found FROM users u WHERE u.id = n.id LIMIT 1 FOR KEY SHARE) p ON true;
    IF found <> keys THEN
        RAISE EXCEPTION 'idempotency_keys: a key names a user that does not exist'
            USING ERRCODE = 'foreign_key_violation', CONSTRAINT = 'idempotency_keys_user_id_fkey';
    END IF;
    RETURN NULL;
END $$;

CREATE TRIGGER idempotency_keys_parents_exist AFTER INSERT ON idempotency_keys
    REFERENCING NEW TABLE AS new_keys
    FOR EACH STATEMENT EXECUTE FUNCTION idempotency_keys_parents_exist();

-- A child row whose referencing columns change names a parent that exists (locked FOR KEY
-- SHARE); NULL in any of them references nothing (MATCH SIMPLE). Arguments: the child's
-- columns, the parent table, its key columns (comma-separated, in the same order), the
-- constraint's name. Such updates are rare (the service makes none): the query is planned each time.
CREATE FUNCTION reference_exists() RETURNS trigger LANGUAGE plpgsql AS $$
DECLARE
    cols text[] := string_to_array(TG_ARGV[0], ',');
    keys text[] := string_to_array(TG_ARGV[2], ',');
    changed boolean;
    missing boolean;
    found boolean;
BEGIN
    EXECUTE 'SELECT ' || (SELECT string_agg(format('($1).%1$I IS DISTINCT FROM ($2).%1$I', c), ' OR ') FROM unnest(cols) c)
        || ', ' || (SELECT string_agg(format('($1).%I IS NULL', c), ' OR ') FROM unnest(cols) c)
        INTO changed, missing USING NEW, OLD;
    IF changed AND NOT missing THEN
        EXECUTE format('SELECT EXISTS (SELECT 1 FROM %I p WHERE %s FOR KEY SHARE)', TG_ARGV[1],
                       (SELECT string_agg(format('p.%I = ($1).%I', k, c), ' AND ') FROM unnest(keys, cols) AS u(k, c)))
            INTO found USING NEW;
        IF NOT found THEN
            RAISE EXCEPTION '%: a row names a % that does not exist', TG_TABLE_NAME, TG_ARGV[1]
                USING ERRCODE = 'foreign_key_violation', CONSTRAINT = TG_ARGV[3];
        END IF;
    END IF;
    RETURN NEW;
END $$;

CREATE TRIGGER quotes_vehicle_exists BEFORE UPDATE OF vehicle_id ON quotes
    FOR EACH ROW EXECUTE FUNCTION reference_exists('vehicle_id', 'vehicles', 'id', 'quotes_vehicle_id_fkey');
CREATE TRIGGER quotes_user_exists BEFORE UPDATE OF user_id ON quotes
    FOR EACH ROW EXECUTE FUNCTION reference_exists('user_id', 'users', 'id', 'quotes_user_id_fkey');
CREATE TRIGGER quotes_slot_exists BEFORE UPDATE OF zone, start_at ON quotes
    FOR EACH ROW EXECUTE FUNCTION reference_exists('zone,start_at', 'slots', 'zone,start_at', 'quotes_zone_start_at_fkey');
CREATE TRIGGER passes_vehicle_owner_exists BEFORE UPDATE OF vehicle_id, user_id ON passes
    FOR EACH ROW EXECUTE FUNCTION reference_exists('vehicle_id,user_id', 'vehicles', 'id,user_id', 'passes_vehicle_owner_fkey');
CREATE TRIGGER passes_quote_exists BEFORE UPDATE OF quote_id ON passes
    FOR EACH ROW EXECUTE FUNCTION reference_exists('quote_id', 'quotes', 'id', 'passes_quote_id_fkey');
CREATE TRIGGER passes_purchase_transaction_exists BEFORE UPDATE OF purchase_transaction ON passes
    FOR EACH ROW EXECUTE FUNCTION reference_exists('purchase_transaction', 'ledger_transactions', 'id', 'passes_purchase_transaction_fkey');
CREATE TRIGGER passes_slot_exists BEFORE UPDATE OF zone, start_at ON passes
    FOR EACH ROW EXECUTE FUNCTION reference_exists('zone,start_at', 'slots', 'zone,start_at', 'passes_zone_start_at_fkey');
CREATE TRIGGER idempotency_keys_user_exists BEFORE UPDATE OF user_id ON idempotency_keys
    FOR EACH ROW EXECUTE FUNCTION reference_exists('user_id', 'users', 'id', 'idempotency_keys_user_id_fkey');

-- keep_referenced (0016) for keys of several columns: arguments are the parent's key columns and
-- the child's referencing columns, comma-separated, in the same order. A parent goes only in a
-- READ COMMITTED transaction: the search for children sees what is committed when it runs, and a
-- child being written holds its parent FOR KEY SHARE, so the delete waits for it (and the child's
-- check, run after a delete that committed, finds no parent). Under REPEATABLE READ or
-- SERIALIZABLE the search would see the transaction's snapshot and miss children committed
-- since, where a foreign key's check looks past it: such a delete is refused (the service deletes
-- none of these parents).
CREATE OR REPLACE FUNCTION keep_referenced() RETURNS trigger LANGUAGE plpgsql AS $$
DECLARE
    keys text[] := string_to_array(TG_ARGV[0], ',');
    cols text[] := string_to_array(TG_ARGV[2], ',');
    gone boolean := TG_OP = 'DELETE';
    referenced boolean;
BEGIN
    IF NOT gone THEN
        EXECUTE 'SELECT ' || (SELECT string_agg(format('($1).%1$I IS DISTINCT FROM ($2).%1$I', k), ' OR ') FROM unnest(keys) k)
            INTO gone USING NEW, OLD;
    END IF;
    IF gone AND current_setting('transaction_isolation') <> 'read committed' THEN
        RAISE EXCEPTION '% %: rows that % references are deleted or re-keyed only under READ COMMITTED', TG_TABLE_NAME,
            (SELECT string_agg(to_jsonb(OLD) ->> k, ' ') FROM unnest(keys) k), TG_ARGV[1]
            USING ERRCODE = 'foreign_key_violation', CONSTRAINT = TG_ARGV[3];
    END IF;
    IF gone THEN
        EXECUTE format('SELECT EXISTS (SELECT 1 FROM %I c WHERE %s)', TG_ARGV[1],
                       (SELECT string_agg(format('c.%I = ($1).%I', c, k), ' AND ') FROM unnest(cols, keys) AS u(c, k)))
            INTO referenced USING OLD;
        IF referenced THEN
            RAISE EXCEPTION '% %: it has %', TG_TABLE_NAME,
                (SELECT string_agg(to_jsonb(OLD) ->> k, ' ') FROM unnest(keys) k), TG_ARGV[1]
                USING ERRCODE = 'foreign_key_violation', CONSTRAINT = TG_ARGV[3];
        END IF;
    END IF;
    RETURN CASE WHEN TG_OP = 'DELETE' THEN OLD ELSE NEW END;
END $$;

CREATE TRIGGER users_keep_quotes BEFORE DELETE OR UPDATE OF id ON users
    FOR EACH ROW EXECUTE FUNCTION keep_referenced('id', 'quotes', 'user_id', 'quotes_user_id_fkey');
CREATE TRIGGER users_keep_idempotency_keys BEFORE DELETE OR UPDATE OF id ON users
    FOR EACH ROW EXECUTE FUNCTION keep_referenced('id', 'idempotency_keys', 'user_id', 'idempotency_keys_user_id_fkey');
CREATE TRIGGER vehicles_keep_quotes BEFORE DELETE OR UPDATE OF id ON vehicles
    FOR EACH ROW EXECUTE FUNCTION keep_referenced('id', 'quotes', 'vehicle_id', 'quotes_vehicle_id_fkey');
CREATE TRIGGER vehicles_keep_passes BEFORE DELETE OR UPDATE OF id, user_id ON vehicles
    FOR EACH ROW EXECUTE FUNCTION keep_referenced('id,user_id', 'passes', 'vehicle_id,user_id', 'passes_vehicle_owner_fkey');
CREATE TRIGGER slots_keep_quotes BEFORE DELETE OR UPDATE OF zone, start_at ON slots
    FOR EACH ROW EXECUTE FUNCTION keep_referenced('zone,start_at', 'quotes', 'zone,start_at', 'quotes_zone_start_at_fkey');
CREATE TRIGGER slots_keep_passes BEFORE DELETE OR UPDATE OF zone, start_at ON slots
    FOR EACH ROW EXECUTE FUNCTION keep_referenced('zone,start_at', 'passes', 'zone,start_at', 'passes_zone_start_at_fkey');
CREATE TRIGGER quotes_keep_passes BEFORE DELETE OR UPDATE OF id ON quotes
    FOR EACH ROW EXECUTE FUNCTION keep_referenced('id', 'passes', 'quote_id', 'passes_quote_id_fkey');
-- (Ledger transactions are append-only: ledger_append_only refuses their deletes and updates.)

CREATE TRIGGER vehicles_not_truncated BEFORE TRUNCATE ON vehicles
    FOR EACH STATEMENT EXECUTE FUNCTION parents_not_truncated();
CREATE TRIGGER quotes_not_truncated BEFORE TRUNCATE ON quotes
    FOR EACH STATEMENT EXECUTE FUNCTION parents_not_truncated();
CREATE TRIGGER slots_not_truncated BEFORE TRUNCATE ON slots
    FOR EACH STATEMENT EXECUTE FUNCTION parents_not_truncated();

CREATE OR REPLACE FUNCTION parents_not_truncated() RETURNS trigger LANGUAGE plpgsql AS $$
BEGIN
    RAISE EXCEPTION '%: its rows are referenced by rows whose keys are checked by triggers; it is never truncated', TG_TABLE_NAME
        USING ERRCODE = 'foreign_key_violation';
END $$;
