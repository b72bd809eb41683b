-- Fewer trigger calls for the rows a city writes by the million (issue 17, item 2). Every rule
-- stays; two get stricter.
--
-- 1. A ledger transaction balances at commit: checked once per transaction instead of once per
--    entry. The deferred check (0001, 0004) was a row trigger on ledger_entries: one call per
--    entry at commit, 1,615,642 calls (14.6 s) in a 2-hour window of the 318-zone day, where a
--    settlement's rebate transfer has ~1,900 entries. It is now a row trigger on
--    ledger_transactions (one call per transaction at commit, summing the transaction's entries
--    through the primary key (transaction_id, id)), and entries may only be added to a
--    transaction created in the same database transaction (checked once per statement, beside
--    the transaction's existence; outside savepoints, which the service does not use): so no
--    entry can be added to a transaction after the check that covered it, and a committed
--    transaction is closed for good, as TigerBeetle's transfers are (corrections are new
--    transfers). Like the check it replaces, it is deferred to the commit; were it made IMMEDIATE
--    with SET CONSTRAINTS it would run before the entries (nothing here does that).
--
-- 2. A rebate paid or claimed to a user is paid to that user's wallet: the statement check now
--    finds the user's wallet (and so the user) instead of locking the user's row FOR KEY SHARE.
--    The lock was there so the user could not be deleted before the rebate committed; a wallet
--    pins its user for good instead (accounts are never deleted, and now never change owner;
--    accounts_user_id_fkey refuses to delete or re-key a user with an account). The locks were
--    17.5 s of the same 2-hour window (a multixact wherever a purchase's key checks held the same
--    users). A user without a wallet is refused as a rebate's user.

DROP TRIGGER ledger_entries_balance ON ledger_entries;
DROP FUNCTION ledger_transaction_balances();

CREATE FUNCTION ledger_transaction_balances() RETURNS trigger LANGUAGE plpgsql AS $$
DECLARE total bigint;
BEGIN
    SELECT COALESCE(SUM(amount_cents), 0) INTO total FROM ledger_entries WHERE transaction_id = NEW.id;
    IF total <> 0 THEN
        RAISE EXCEPTION 'ledger transaction % does not balance (sum %)', NEW.id, total
            USING ERRCODE = 'check_violation', CONSTRAINT = 'ledger_transactions_balance';
    END IF;
    RETURN NULL;
END $$;

CREATE CONSTRAINT TRIGGER ledger_transactions_balance AFTER INSERT ON ledger_transactions
    DEFERRABLE INITIALLY DEFERRED
    FOR EACH ROW EXECUTE FUNCTION ledger_transaction_balances();

-- Each check is one pass over the statement's distinct keys (an index probe each, LATERAL with
-- LIMIT 1), counting the keys and the parents found together.
CREATE OR REPLACE FUNCTION ledger_entries_parents_exist() RETURNS trigger LANGUAGE plpgsql AS $$
DECLARE keys bigint; found bigint; closed bigint;
BEGIN
    -- Each entry's transaction exists and was created by this database transaction (its row's
    -- xmin is this transaction's id), so that its balance check at commit covers the entry.
    SELECT count(*), count(t.xmin), count(*) FILTER (WHERE t.xmin <> pg_current_xact_id()::xid)
      INTO keys, found, closed
      FROM (SELECT DISTINCT transaction_id AS id FROM new_entries) n
      LEFT JOIN LATERAL (SELECT t.xmin FROM ledger_transactions t WHERE t.id = n.id LIMIT 1) t ON true;
    IF found <> keys THEN
        RAISE EXCEPTION 'ledger_entries: an entry names a transaction that does not exist'
            USING ERRCODE = 'foreign_key_violation', CONSTRAINT = 'ledger_entries_transaction_id_fkey';
    END IF;
    IF closed > 0 THEN
        RAISE EXCEPTION 'ledger_entries: a committed ledger transaction is closed; corrections are new transactions'
            USING ERRCODE = 'check_violation', CONSTRAINT = 'ledger_transactions_closed';
    END IF;
    SELECT count(*), count(a.found) INTO keys, found
      FROM (SELECT DISTINCT account_id AS id FROM new_entries ORDER BY 1) n
      LEFT JOIN LATERAL (SELECT true AS found FROM accounts a WHERE a.id = n.id LIMIT 1) a ON true;
    IF found <> keys THEN
        RAISE EXCEPTION 'ledger_entries: an entry names an account that does not exist'
            USING ERRCODE = 'foreign_key_violation', CONSTRAINT = 'ledger_entries_account_id_fkey';
    END IF;
    RETURN NULL;
END $$;

-- An account never changes owner (as it is never deleted nor re-keyed).
CREATE OR REPLACE FUNCTION accounts_stay() RETURNS trigger LANGUAGE plpgsql AS $$
BEGIN
    IF TG_OP = 'DELETE' OR NEW.id IS DISTINCT FROM OLD.id THEN
        RAISE EXCEPTION 'account %: accounts are never deleted nor re-keyed', OLD.id
            USING ERRCODE = 'foreign_key_violation', CONSTRAINT = 'ledger_entries_account_id_fkey';
    END IF;
    IF NEW.user_id IS DISTINCT FROM OLD.user_id THEN
        RAISE EXCEPTION 'account %: an account never changes owner', OLD.id
            USING ERRCODE = 'foreign_key_violation', CONSTRAINT = 'rebates_user_id_fkey';
    END IF;
    RETURN NEW;
END $$;

DROP TRIGGER accounts_stay ON accounts;
CREATE TRIGGER accounts_stay BEFORE DELETE OR UPDATE OF id, user_id ON accounts
    FOR EACH ROW EXECUTE FUNCTION accounts_stay();

CREATE OR REPLACE FUNCTION rebates_parents_exist() RETURNS trigger LANGUAGE plpgsql AS $$
DECLARE keys bigint; found bigint;
BEGIN
    SELECT count(*), count(s.found) INTO keys, found
      FROM (SELECT DISTINCT settlement_id AS id FROM new_rebates ORDER BY 1) n
      LEFT JOIN LATERAL (SELECT true AS found FROM settlements s WHERE s.id = n.id LIMIT 1 FOR KEY SHARE) s ON true;
    IF found <> keys THEN
        RAISE EXCEPTION 'rebates: a rebate names a settlement that does not exist'
            USING ERRCODE = 'foreign_key_violation', CONSTRAINT = 'rebates_settlement_id_fkey';
    END IF;
    -- Each user's wallet, which pins the user (see above): no lock.
    SELECT count(*), count(a.found) INTO keys, found
      FROM (SELECT DISTINCT user_id AS id FROM new_rebates WHERE user_id IS NOT NULL) n
      LEFT JOIN LATERAL (SELECT true AS found FROM accounts a WHERE a.user_id = n.id AND a.kind = 'driver_wallet' LIMIT 1) a ON true;
    IF found <> keys THEN
        RAISE EXCEPTION 'rebates: a rebate names a user that does not exist or has no wallet'
            USING ERRCODE = 'foreign_key_violation', CONSTRAINT = 'rebates_user_id_fkey';
    END IF;
    RETURN NULL;
END $$;

CREATE OR REPLACE FUNCTION rebates_user_exists() RETURNS trigger LANGUAGE plpgsql AS $$
BEGIN
    IF NEW.user_id IS NOT NULL
       AND NOT EXISTS (SELECT 1 FROM accounts a WHERE a.user_id = NEW.user_id AND a.kind = 'driver_wallet') THEN
        RAISE EXCEPTION 'rebates: a rebate names a user that does not exist or has no wallet'
            USING ERRCODE = 'foreign_key_violation', CONSTRAINT = 'rebates_user_id_fkey';
    END IF;
    IF NEW.settlement_id IS DISTINCT FROM OLD.settlement_id
       AND NOT EXISTS (SELECT 1 FROM settlements s WHERE s.id = NEW.settlement_id FOR KEY SHARE) THEN
        RAISE EXCEPTION 'rebates: a rebate names a settlement that does not exist'
            USING ERRCODE = 'foreign_key_violation', CONSTRAINT = 'rebates_settlement_id_fkey';
    END IF;
    RETURN NEW;
END $$;
