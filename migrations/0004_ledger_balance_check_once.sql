-- The balance check ran once per entry row at commit, each time summing all the entries of the
-- row's transaction: quadratic for a transaction of many entries (the rebates of a zone-hour,
-- the opening balances of the simulated day's drivers: 63,000 entries took minutes to commit).
-- Deferred events fire in insertion order, and a transaction's entries are inserted together, so
-- a run of rows of one transaction needs one check: the transaction last found balanced is
-- remembered for the rest of the database transaction. Interleaved transactions are simply
-- checked again, so the check stays complete. (Were the trigger made IMMEDIATE with SET CONSTRAINTS
-- and more entries of a checked transaction added later in the same database transaction, they
-- would escape the check: nothing here does that.)
CREATE OR REPLACE FUNCTION ledger_transaction_balances() RETURNS trigger LANGUAGE plpgsql AS $$
DECLARE total bigint;
BEGIN
    IF current_setting('ledger.last_balanced', true) = NEW.transaction_id::text THEN
        RETURN NULL;
    END IF;
    SELECT COALESCE(SUM(amount_cents), 0) INTO total FROM ledger_entries WHERE transaction_id = NEW.transaction_id;
    IF total <> 0 THEN
        RAISE EXCEPTION 'ledger transaction % does not balance (sum %)', NEW.transaction_id, total;
    END IF;
    PERFORM set_config('ledger.last_balanced', NEW.transaction_id::text, true);
    RETURN NULL;
END $$;
