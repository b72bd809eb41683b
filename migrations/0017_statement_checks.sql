-- The foreign keys of the two tables a city fills by the million, checked once per statement
-- instead of once per row (issue 17, item 2). A settlement writes ~2,000 rebates and as many
-- ledger entries in two statements; PostgreSQL's per-row key checks were more than half of
-- each (EXPLAIN ANALYZE of a 1,900-row rebate insert: 24.5 of 40.8 ms in the two checks; of
-- the 1,900 wallet credits: 25.6 of 50.0 ms). The rules are the foreign keys' own, kept by
-- triggers under the same constraint names and SQLSTATE (23503):
--   * the child's statement trigger finds every distinct parent by its key (an index probe
--     each, LATERAL with LIMIT so that no plan turns it into a scan) and refuses the statement
--     if one is missing. Where a parent may go (a settlement, a user), it is locked FOR KEY
--     SHARE as a key check does, and the parent's row trigger refuses to delete or re-key a row
--     that has children (the foreign key's NO ACTION), so a parent found by a statement cannot
--     go before the statement's transaction ends;
--   * parents that never go need no lock: ledger transactions are append-only
--     (ledger_append_only), and accounts are never deleted nor re-keyed (below).

-- ledger_entries -> ledger_transactions (transaction_id), accounts (account_id)
ALTER TABLE ledger_entries
    DROP CONSTRAINT ledger_entries_transaction_id_fkey,
    DROP CONSTRAINT ledger_entries_account_id_fkey;

CREATE FUNCTION ledger_entries_parents_exist() RETURNS trigger LANGUAGE plpgsql AS $$
BEGIN
    IF (SELECT count(*) FROM (SELECT DISTINCT transaction_id AS id FROM new_entries) n
        CROSS JOIN LATERAL (SELECT 1 FROM ledger_transactions t WHERE t.id = n.id LIMIT 1) t)
       <> (SELECT count(DISTINCT transaction_id) FROM new_entries) THEN
        RAISE EXCEPTION 'ledger_entries: an entry names a transaction that does not exist'
            USING ERRCODE = 'foreign_key_violation', CONSTRAINT = 'ledger_entries_transaction_id_fkey';
    END IF;
    IF (SELECT count(*) FROM (SELECT DISTINCT account_id AS id FROM new_entries ORDER BY 1) n
        CROSS JOIN LATERAL (SELECT 1 FROM accounts a WHERE a.id = n.id LIMIT 1) a)
       <> (SELECT count(DISTINCT account_id) FROM new_entries) THEN
        RAISE EXCEPTION 'ledger_entries: an entry names an account that does not exist'
            USING ERRCODE = 'foreign_key_violation', CONSTRAINT = 'ledger_entries_account_id_fkey';
    END IF;
    RETURN NULL;
END $$;

CREATE TRIGGER ledger_entries_parents_exist AFTER INSERT ON ledger_entries
    REFERENCING NEW TABLE AS new_entries
    FOR EACH STATEMENT EXECUTE FUNCTION ledger_entries_parents_exist();

-- An account, once opened, stays (as in TigerBeetle): it is never deleted nor re-keyed, so an
-- account an entry found exists for good, and the check needs no lock.
CREATE FUNCTION accounts_stay() RETURNS trigger LANGUAGE plpgsql AS $$
BEGIN
    IF TG_OP = 'DELETE' OR NEW.id IS DISTINCT FROM OLD.id THEN
        RAISE EXCEPTION 'account %: accounts are never deleted nor re-keyed', OLD.id
            USING ERRCODE = 'foreign_key_violation', CONSTRAINT = 'ledger_entries_account_id_fkey';
    END IF;
    RETURN NEW;
END $$;

CREATE TRIGGER accounts_stay BEFORE DELETE OR UPDATE OF id ON accounts
    FOR EACH ROW EXECUTE FUNCTION accounts_stay();

-- rebates -> settlements (settlement_id), users (user_id, NULL while unclaimed)
ALTER TABLE rebates
    DROP CONSTRAINT rebates_settlement_id_fkey,
    DROP CONSTRAINT rebates_user_id_fkey;

CREATE FUNCTION rebates_parents_exist() RETURNS trigger LANGUAGE plpgsql AS $$
BEGIN
    IF (SELECT count(*) FROM (SELECT DISTINCT settlement_id AS id FROM new_rebates ORDER BY 1) n
        CROSS JOIN LATERAL (SELECT 1 FROM settlements s WHERE s.id = n.id LIMIT 1 FOR KEY SHARE) s)
       <> (SELECT count(DISTINCT settlement_id) FROM new_rebates) THEN
        RAISE EXCEPTION 'rebates: a rebate names a settlement that does not exist'
            USING ERRCODE = 'foreign_key_violation', CONSTRAINT = 'rebates_settlement_id_fkey';
    END IF;
    IF (SELECT count(*) FROM (SELECT DISTINCT user_id AS id FROM new_rebates WHERE user_id IS NOT NULL ORDER BY 1) n
        CROSS JOIN LATERAL (SELECT 1 FROM users u WHERE u.id = n.id LIMIT 1 FOR KEY SHARE) u)
       <> (SELECT count(DISTINCT user_id) FROM new_rebates) THEN
        RAISE EXCEPTION 'rebates: a rebate names a user that does not exist'
            USING ERRCODE = 'foreign_key_violation', CONSTRAINT = 'rebates_user_id_fkey';
    END IF;
    RETURN NULL;
END $$;

CREATE TRIGGER rebates_parents_exist AFTER INSERT ON rebates
    REFERENCING NEW TABLE AS new_rebates
    FOR EACH STATEMENT EXECUTE FUNCTION rebates_parents_exist();

-- A rebate's user is set later too (an unclaimed rebate claimed by the plate's new owner).
CREATE FUNCTION rebates_user_exists() RETURNS trigger LANGUAGE plpgsql AS $$
BEGIN
    IF NEW.user_id IS NOT NULL AND NOT EXISTS (SELECT 1 FROM users u WHERE u.id = NEW.user_id FOR KEY SHARE) THEN
        RAISE EXCEPTION 'rebates: a rebate names a user that does not exist'
            USING ERRCODE = 'foreign_key_violation', CONSTRAINT = 'rebates_user_id_fkey';
    END IF;
    IF NEW.settlement_id IS DISTINCT FROM OLD.settlement_id
       AND NOT EXISTS (SELECT 1 FROM settlements s WHERE s.id = NEW.settlement_id FOR KEY SHARE) THEN
        RAISE EXCEPTION 'rebates: a rebate names a settlement that does not exist'
            USING ERRCODE = 'foreign_key_violation', CONSTRAINT = 'rebates_settlement_id_fkey';
    END IF;
    RETURN NEW;
END $$;

CREATE TRIGGER rebates_user_exists BEFORE UPDATE OF user_id, settlement_id ON rebates
    FOR EACH ROW EXECUTE FUNCTION rebates_user_exists();

-- Settlements and users with rebates stay (keep_referenced: migration 0016).
CREATE TRIGGER settlements_keep_rebates BEFORE DELETE OR UPDATE OF id ON settlements
    FOR EACH ROW EXECUTE FUNCTION keep_referenced('id', 'rebates', 'settlement_id', 'rebates_settlement_id_fkey');
CREATE TRIGGER users_keep_rebates BEFORE DELETE OR UPDATE OF id ON users
    FOR EACH ROW EXECUTE FUNCTION keep_referenced('id', 'rebates', 'user_id', 'rebates_user_id_fkey');

-- A foreign key also refuses TRUNCATE of the table it references, and row triggers do not see a
-- TRUNCATE: so the parents these checks replaced refuse it themselves (truncating a child is not
-- affected). Nothing in the service truncates.
CREATE FUNCTION parents_not_truncated() RETURNS trigger LANGUAGE plpgsql AS $$
BEGIN
    RAISE EXCEPTION '%: its rows are referenced (ledger entries, rebates or detections); it is never truncated', TG_TABLE_NAME
        USING ERRCODE = 'foreign_key_violation';
END $$;

CREATE TRIGGER accounts_not_truncated BEFORE TRUNCATE ON accounts
    FOR EACH STATEMENT EXECUTE FUNCTION parents_not_truncated();
CREATE TRIGGER ledger_transactions_not_truncated BEFORE TRUNCATE ON ledger_transactions
    FOR EACH STATEMENT EXECUTE FUNCTION parents_not_truncated();
CREATE TRIGGER settlements_not_truncated BEFORE TRUNCATE ON settlements
    FOR EACH STATEMENT EXECUTE FUNCTION parents_not_truncated();
CREATE TRIGGER users_not_truncated BEFORE TRUNCATE ON users
    FOR EACH STATEMENT EXECUTE FUNCTION parents_not_truncated();
CREATE TRIGGER zones_not_truncated BEFORE TRUNCATE ON zones
    FOR EACH STATEMENT EXECUTE FUNCTION parents_not_truncated();
