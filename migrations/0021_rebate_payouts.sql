-- Rebates are paid to wallets once per settlement batch (issue 17, item 2).
--
-- A zone-hour's settlement moves its rebate pool to `rebates_payable` (the shares of verified
-- owners) and `unclaimed_rebates` (the others) in its own `settlement_rebates` transaction, so
-- every settlement still reconciles with the ledger on its own. The zone-hours settled together
-- (one, through the API; a driver group's zones of one hour, in the simulated day; the due
-- zone-hours, in the worker) then pay `rebates_payable` out in one `rebate` transaction: one
-- entry per wallet with the sum of its shares, in the same database transaction, so
-- `rebates_payable` is back to zero at every commit. A driver seen in seven zones of an hour
-- gets one wallet entry instead of seven (in the 318-zone day, 1.6 M wallet entries a day
-- instead of 11.3 M).
ALTER TABLE accounts DROP CONSTRAINT accounts_kind_check,
    ADD CONSTRAINT accounts_kind_check CHECK (kind IN ('driver_wallet', 'city_revenue', 'rebate_pool',
        'payments_clearing', 'unclaimed_rebates', 'low_income_discounts', 'rebates_payable'));
ALTER TABLE ledger_transactions DROP CONSTRAINT ledger_transactions_kind_check,
    ADD CONSTRAINT ledger_transactions_kind_check CHECK (kind IN ('top_up', 'purchase', 'refund',
        'settlement_city', 'settlement_pool', 'settlement_discount', 'settlement_rebates', 'rebate',
        'rebate_unclaimed', 'rebate_claimed', 'rebate_expired'));
INSERT INTO accounts (id, kind, user_id, balance, created_at)
VALUES (gen_random_uuid(), 'rebates_payable', NULL, 0, now())
ON CONFLICT DO NOTHING;
-- The wallet payout that paid a settlement's rebates (NULL when it paid no wallet).
ALTER TABLE settlements ADD COLUMN payout_transaction uuid REFERENCES ledger_transactions(id);
-- The settlements a payout paid (the payout report's check).
CREATE INDEX settlements_payout_idx ON settlements(payout_transaction) WHERE payout_transaction IS NOT NULL;
