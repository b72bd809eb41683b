-- One-step purchases (POST /api/v1/passes with zone, start, vehicle_id and max_price_cents) buy
-- at the slot's published price without a quote: a pass's quote is optional. A pass bought from
-- a quote still names it (UNIQUE: one pass per quote).
ALTER TABLE passes ALTER COLUMN quote_id DROP NOT NULL;
