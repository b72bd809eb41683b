-- Core schema of the Priority Pass service: accounts, vehicles, zones and hourly slots,
-- quotes, passes, the double-entry ledger, idempotency keys, controller devices, audit.

CREATE TABLE users (
    id            uuid PRIMARY KEY,
    email         text NOT NULL UNIQUE,
    name          text NOT NULL,
    role          text NOT NULL CHECK (role IN ('driver', 'admin', 'finance')),
    password_hash text NOT NULL,
    created_at    timestamptz NOT NULL
);

-- Bearer tokens and session cookies: only the SHA-256 of the token is stored.
CREATE TABLE sessions (
    token_hash  bytea PRIMARY KEY,
    user_id     uuid NOT NULL REFERENCES users(id) ON DELETE CASCADE,
    csrf_token  text NOT NULL,
    created_at  timestamptz NOT NULL,
    expires_at  timestamptz NOT NULL
);
CREATE INDEX sessions_user_idx ON sessions(user_id);

CREATE TABLE vehicles (
    id          uuid PRIMARY KEY,
    user_id     uuid NOT NULL REFERENCES users(id),
    plate       text NOT NULL CHECK (plate ~ '^[A-Z0-9]{2,10}$'),
    label       text,
    created_at  timestamptz NOT NULL,
    removed_at  timestamptz
);
-- One account per active plate.
CREATE UNIQUE INDEX vehicles_active_plate_uq ON vehicles(plate) WHERE removed_at IS NULL;
CREATE INDEX vehicles_user_idx ON vehicles(user_id);

CREATE TABLE zones (
    code           text PRIMARY KEY CHECK (code ~ '^[A-Z0-9][A-Z0-9-]{0,15}$'),
    name           text NOT NULL,
    grid_row       integer NOT NULL CHECK (grid_row >= 0),
    grid_col       integer NOT NULL CHECK (grid_col >= 0),
    intersections  integer NOT NULL CHECK (intersections > 0),
    created_at     timestamptz NOT NULL,
    updated_at     timestamptz NOT NULL
);

-- One slot per zone and hour. `held` counts open quotes; sold + held never exceeds capacity.
CREATE TABLE slots (
    zone         text NOT NULL REFERENCES zones(code),
    start_at     timestamptz NOT NULL,
    end_at       timestamptz NOT NULL,
    price_cents  bigint NOT NULL CHECK (price_cents >= 0),
    capacity     integer NOT NULL CHECK (capacity >= 0),
    sold         integer NOT NULL DEFAULT 0 CHECK (sold >= 0),
    held         integer NOT NULL DEFAULT 0 CHECK (held >= 0),
    tau          double precision NOT NULL CHECK (tau >= 0 AND tau <= 1),
    status       text NOT NULL CHECK (status IN ('draft', 'published', 'closed')),
    updated_at   timestamptz NOT NULL,
    PRIMARY KEY (zone, start_at),
    CHECK (end_at > start_at),
    CONSTRAINT slots_not_oversold CHECK (sold + held <= capacity)
);

CREATE TABLE quotes (
    id           uuid PRIMARY KEY,
    user_id      uuid NOT NULL REFERENCES users(id),
    vehicle_id   uuid NOT NULL REFERENCES vehicles(id),
    zone         text NOT NULL,
    start_at     timestamptz NOT NULL,
    price_cents  bigint NOT NULL CHECK (price_cents >= 0),
    status       text NOT NULL CHECK (status IN ('open', 'used', 'expired')),
    created_at   timestamptz NOT NULL,
    expires_at   timestamptz NOT NULL,
    FOREIGN KEY (zone, start_at) REFERENCES slots(zone, start_at)
);
CREATE INDEX quotes_open_idx ON quotes(zone, start_at, expires_at) WHERE status = 'open';
CREATE UNIQUE INDEX quotes_one_open_per_vehicle_uq ON quotes(vehicle_id, zone, start_at) WHERE status = 'open';

-- Double-entry ledger (accounts / transfers). Entries are signed; each transaction sums to zero.
CREATE TABLE accounts (
    id          uuid PRIMARY KEY,
    kind        text NOT NULL CHECK (kind IN ('driver_wallet', 'city_revenue', 'rebate_pool', 'payments_clearing', 'unclaimed_rebates')),
    user_id     uuid UNIQUE REFERENCES users(id),
    balance     bigint NOT NULL DEFAULT 0,
    created_at  timestamptz NOT NULL,
    CHECK ((kind = 'driver_wallet') = (user_id IS NOT NULL)),
    CONSTRAINT wallet_not_negative CHECK (kind <> 'driver_wallet' OR balance >= 0)
);
CREATE UNIQUE INDEX accounts_system_kind_uq ON accounts(kind) WHERE user_id IS NULL;

CREATE TABLE ledger_transactions (
    id          uuid PRIMARY KEY,
    kind        text NOT NULL CHECK (kind IN ('top_up', 'purchase', 'refund', 'settlement_city', 'settlement_pool', 'rebate', 'rebate_unclaimed', 'rebate_claimed', 'rebate_expired')),
    memo        text NOT NULL,
    reference   text,
    created_at  timestamptz NOT NULL
);

CREATE TABLE ledger_entries (
    id              bigserial PRIMARY KEY,
    transaction_id  uuid NOT NULL REFERENCES ledger_transactions(id),
    account_id      uuid NOT NULL REFERENCES accounts(id),
    amount_cents    bigint NOT NULL CHECK (amount_cents <> 0)
);
CREATE INDEX ledger_entries_account_idx ON ledger_entries(account_id);
CREATE INDEX ledger_entries_txn_idx ON ledger_entries(transaction_id);

-- Append-only: the ledger is never updated or deleted; corrections are new transactions.
CREATE FUNCTION ledger_append_only() RETURNS trigger LANGUAGE plpgsql AS $$
BEGIN
    RAISE EXCEPTION 'the ledger is append-only (% on %)', TG_OP, TG_TABLE_NAME;
END $$;
CREATE TRIGGER ledger_transactions_append_only BEFORE UPDATE OR DELETE ON ledger_transactions
    FOR EACH ROW EXECUTE FUNCTION ledger_append_only();
CREATE TRIGGER ledger_entries_append_only BEFORE UPDATE OR DELETE ON ledger_entries
    FOR EACH ROW EXECUTE FUNCTION ledger_append_only();

-- Every transaction balances, checked by the database at commit.
CREATE FUNCTION ledger_transaction_balances() RETURNS trigger LANGUAGE plpgsql AS $$
DECLARE total bigint;
BEGIN
    SELECT COALESCE(SUM(amount_cents), 0) INTO total FROM ledger_entries WHERE transaction_id = NEW.transaction_id;
    IF total <> 0 THEN
        RAISE EXCEPTION 'ledger transaction % does not balance (sum %)', NEW.transaction_id, total;
    END IF;
    RETURN NULL;
END $$;
CREATE CONSTRAINT TRIGGER ledger_entries_balance AFTER INSERT ON ledger_entries
    DEFERRABLE INITIALLY DEFERRED FOR EACH ROW EXECUTE FUNCTION ledger_transaction_balances();

CREATE TABLE passes (
    id                    uuid PRIMARY KEY,
    user_id               uuid NOT NULL REFERENCES users(id),
    vehicle_id            uuid NOT NULL REFERENCES vehicles(id),
    plate                 text NOT NULL,
    zone                  text NOT NULL,
    start_at              timestamptz NOT NULL,
    end_at                timestamptz NOT NULL,
    price_cents           bigint NOT NULL CHECK (price_cents >= 0),
    status                text NOT NULL CHECK (status IN ('active', 'cancelled')),
    quote_id              uuid NOT NULL UNIQUE REFERENCES quotes(id),
    purchase_transaction  uuid NOT NULL REFERENCES ledger_transactions(id),
    refund_transaction    uuid REFERENCES ledger_transactions(id),
    created_at            timestamptz NOT NULL,
    cancelled_at          timestamptz,
    FOREIGN KEY (zone, start_at) REFERENCES slots(zone, start_at)
);
-- A plate cannot hold two passes for one zone-hour.
CREATE UNIQUE INDEX passes_one_active_per_plate_uq ON passes(plate, zone, start_at) WHERE status = 'active';
CREATE INDEX passes_slot_idx ON passes(zone, start_at) WHERE status = 'active';
CREATE INDEX passes_user_idx ON passes(user_id, created_at DESC);

-- Idempotency keys of purchases: the first successful response is stored and replayed.
CREATE TABLE idempotency_keys (
    user_id        uuid NOT NULL REFERENCES users(id),
    key            text NOT NULL,
    request_hash   bytea NOT NULL,
    status_code    smallint NOT NULL,
    response_body  jsonb NOT NULL,
    created_at     timestamptz NOT NULL,
    PRIMARY KEY (user_id, key)
);

CREATE TABLE devices (
    id          uuid PRIMARY KEY,
    name        text NOT NULL,
    token_hash  bytea NOT NULL UNIQUE,
    created_at  timestamptz NOT NULL,
    revoked_at  timestamptz
);

CREATE TABLE detections (
    id          bigserial PRIMARY KEY,
    device_id   uuid REFERENCES devices(id),
    plate       text NOT NULL,
    zone        text NOT NULL REFERENCES zones(code),
    slot_start  timestamptz NOT NULL,
    seen_at     timestamptz NOT NULL,
    received_at timestamptz NOT NULL
);
CREATE INDEX detections_slot_idx ON detections(zone, slot_start);

CREATE TABLE audit_log (
    id          bigserial PRIMARY KEY,
    actor_id    uuid REFERENCES users(id),
    actor_email text NOT NULL,
    action      text NOT NULL,
    subject     text NOT NULL,
    details     jsonb NOT NULL,
    at          timestamptz NOT NULL
);

-- Delay forecasts per slot (written by the forecast worker).
CREATE TABLE slot_forecasts (
    zone                   text NOT NULL,
    start_at               timestamptz NOT NULL,
    gamma                  double precision NOT NULL,
    tau                    double precision NOT NULL,
    entitled_s_per_km      double precision NOT NULL,
    non_entitled_s_per_km  double precision NOT NULL,
    without_pass_s_per_km  double precision NOT NULL,
    computed_at            timestamptz NOT NULL,
    PRIMARY KEY (zone, start_at),
    FOREIGN KEY (zone, start_at) REFERENCES slots(zone, start_at)
);
