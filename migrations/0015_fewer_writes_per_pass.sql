-- Fewer index entries and foreign-key checks per purchase (issue 16, item 1: one-step purchases
-- at the database's limit). Every rule stays; each is now kept by fewer structures.

-- A pass names its quote when bought from one, and one quote buys at most one pass. A one-step
-- pass has no quote: a partial unique index keeps the rule without an index entry for its NULL
-- (a UNIQUE constraint indexes NULLs too).
ALTER TABLE passes DROP CONSTRAINT passes_quote_id_key;
CREATE UNIQUE INDEX passes_quote_uq ON passes (quote_id) WHERE quote_id IS NOT NULL;

-- A pass's driver is its vehicle's owner (every purchase path checks it). One foreign key
-- (vehicle_id, user_id) -> vehicles (id, user_id) says so, and replaces the two that checked the
-- vehicle and the user apart (the vehicle's own foreign key reaches the user): one check per pass
-- fewer, and a rule more.
ALTER TABLE vehicles ADD CONSTRAINT vehicles_id_user_uq UNIQUE (id, user_id);
ALTER TABLE passes
    DROP CONSTRAINT passes_user_id_fkey,
    DROP CONSTRAINT passes_vehicle_id_fkey,
    ADD CONSTRAINT passes_vehicle_owner_fkey FOREIGN KEY (vehicle_id, user_id) REFERENCES vehicles (id, user_id);

-- A ledger entry is found by its transaction (the balance check, refunds, statements) or by its
-- account; its id only orders entries. The primary key (transaction_id, id) serves the lookups
-- by transaction, so the separate index on transaction_id goes: one index entry per entry fewer.
ALTER TABLE ledger_entries
    DROP CONSTRAINT ledger_entries_pkey,
    ADD CONSTRAINT ledger_entries_pkey PRIMARY KEY (transaction_id, id);
DROP INDEX ledger_entries_txn_idx;
