-- Cheaper statement checks for the rows a city writes by the million (issue 17, item 2). Every
-- rule stays; one gets stricter.
--
-- 1. Each statement check (0016-0017) is one pass over the statement's distinct keys, counting
--    the keys and the parents found together (it was two: the probes, then a count of the keys).
--    (The ledger's deferred balance check stays once per entry, with 0004's shortcut. Moving it to
--    one check per transaction, deferred on ledger_transactions, was tried and dropped: were it
--    made IMMEDIATE with SET CONSTRAINTS, it would run at the header's insert, before any entry,
--    and an unbalanced transaction would commit. Per entry, it fails closed.)
--
-- 2. A rebate paid or claimed to a user is paid to that user's wallet: the statement check now
--    finds the user's wallet (and so the user) instead of locking the user's row FOR KEY SHARE.
--    The lock was there so the user could not be deleted before the rebate committed; a wallet
--    pins its user for good instead (accounts are never deleted, and now never change owner;
--    accounts_user_id_fkey refuses to delete or re-key a user with an account). The locks were
--    17.5 s of the same 2-hour window (a multixact wherever a purchase's key checks held the same
--    users). A user without a wallet is refused as a rebate's user.

-- Each check is one pass over the statement's distinct keys (an index probe each, LATERAL with
-- LIMIT 1), counting the keys and the parents found together.
CREATE OR REPLACE FUNCTION ledger_entries_parents_exist() RETURNS trigger LANGUAGE plpgsql AS $$
DECLARE keys bigint; found bigint;
BEGIN
    SELECT count(*), count(t.found) INTO keys, found
      FROM (SELECT DISTINCT transaction_id AS id FROM new_entries) n
      LEFT JOIN LATERAL (SELECT true AS found FROM ledger_transactions t WHERE t.id = n.id LIMIT 1) t ON true;
    IF found <> keys THEN
        RAISE EXCEPTION 'ledger_entries: an entry names a transaction that does not exist'
            USING ERRCODE = 'foreign_key_violation', CONSTRAINT = 'ledger_entries_transaction_id_fkey';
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
