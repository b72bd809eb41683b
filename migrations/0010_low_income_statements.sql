-- Low-income discount (issue 15, item 5) and what rebate lines and monthly statements show
-- (item 6).
--
-- A driver verified as low-income by an admin pays `low_income_discount_pct` of the zone
-- policy's price less. The quote locks the discounted price (`price_cents`, what the driver
-- pays) and the discount (`discount_cents`); the pass keeps both. At settlement the zone-hour's
-- revenue is the list price (paid + discount) and the pool is computed on it, so the other
-- drivers' rebates are those of the full price; the city funds the discounts with one
-- `settlement_discount` transfer from `low_income_discounts` (the city's discount expense, a
-- system account that goes negative) to `city_revenue`.

ALTER TABLE users
    ADD COLUMN low_income_verified_at timestamptz,
    ADD COLUMN low_income_verified_by uuid REFERENCES users(id);

ALTER TABLE zone_policies
    ADD COLUMN low_income_discount_pct smallint NOT NULL DEFAULT 50
        CHECK (low_income_discount_pct BETWEEN 0 AND 100);

ALTER TABLE quotes
    ADD COLUMN discount_cents bigint NOT NULL DEFAULT 0 CHECK (discount_cents >= 0);

ALTER TABLE passes
    ADD COLUMN discount_cents bigint NOT NULL DEFAULT 0 CHECK (discount_cents >= 0);

ALTER TABLE settlements
    ADD COLUMN discount_cents bigint NOT NULL DEFAULT 0 CHECK (discount_cents >= 0),
    ADD COLUMN discounted_passes integer NOT NULL DEFAULT 0 CHECK (discounted_passes >= 0);

-- The city's discount expense account, and the transfer that funds the discounts.
ALTER TABLE accounts DROP CONSTRAINT accounts_kind_check,
    ADD CONSTRAINT accounts_kind_check CHECK (kind IN ('driver_wallet', 'city_revenue', 'rebate_pool',
        'payments_clearing', 'unclaimed_rebates', 'low_income_discounts'));
ALTER TABLE ledger_transactions DROP CONSTRAINT ledger_transactions_kind_check,
    ADD CONSTRAINT ledger_transactions_kind_check CHECK (kind IN ('top_up', 'purchase', 'refund',
        'settlement_city', 'settlement_pool', 'settlement_discount', 'rebate', 'rebate_unclaimed',
        'rebate_claimed', 'rebate_expired'));
INSERT INTO accounts (id, kind, user_id, balance, created_at)
    VALUES (gen_random_uuid(), 'low_income_discounts', NULL, 0, now()) ON CONFLICT DO NOTHING;

-- The one rule of the discount: floor(price x pct / 100) of the zone's policy (50 % without a
-- policy) when the driver is verified low-income, else 0. Used by the quote statements.
CREATE FUNCTION low_income_discount_cents(p_user uuid, p_zone text, p_price bigint) RETURNS bigint
LANGUAGE sql STABLE AS $$
    SELECT CASE WHEN EXISTS (SELECT 1 FROM users WHERE id = p_user AND low_income_verified_at IS NOT NULL)
                THEN (p_price * COALESCE((SELECT low_income_discount_pct FROM zone_policies WHERE zone = p_zone), 50)) / 100
                ELSE 0 END
$$;

-- Statements read a wallet's entries by month.
CREATE INDEX ledger_transactions_created_idx ON ledger_transactions(created_at);
