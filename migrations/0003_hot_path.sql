-- The system accounts exist from the start, so that the purchase statement (which posts its
-- ledger entries set-based, in one statement) always finds the city revenue account.
INSERT INTO accounts (id, kind, user_id, balance, created_at)
SELECT gen_random_uuid(), k, NULL, 0, now()
FROM unnest(ARRAY['city_revenue', 'rebate_pool', 'payments_clearing', 'unclaimed_rebates']) AS k
ON CONFLICT DO NOTHING;

-- One index serves both the uniqueness of a plate's active pass per zone-hour and the
-- entitlement feed of a zone-hour (ordered by plate): one index fewer to update per purchase.
DROP INDEX passes_one_active_per_plate_uq;
DROP INDEX passes_slot_idx;
CREATE UNIQUE INDEX passes_one_active_per_plate_uq ON passes(zone, start_at, plate) WHERE status = 'active';
