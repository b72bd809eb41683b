-- Pricing runs from market_sim, delay tables from grid_sim, the job queue, settlements and rebates.

CREATE TABLE zone_policies (
    zone                                text PRIMARY KEY REFERENCES zones(code),
    scenario                            smallint NOT NULL CHECK (scenario BETWEEN 1 AND 3),
    tau                                 double precision CHECK (tau >= 0 AND tau <= 1),
    target_gamma                        double precision CHECK (target_gamma >= 0 AND target_gamma < 1),
    city_share                          double precision NOT NULL CHECK (city_share >= 0 AND city_share <= 1),
    peak_flow_veh_h                     double precision NOT NULL CHECK (peak_flow_veh_h > 0),
    max_non_entitled_delay_increase_pct double precision CHECK (max_non_entitled_delay_increase_pct >= 0),
    -- Per-hour flow overrides [veh/h per entrance]; NULL entries follow the daily profile.
    hourly_flow_veh_h                   double precision[],
    updated_at                          timestamptz NOT NULL
);

-- Delay tables computed by grid_sim sweeps, once per set of grid parameters.
CREATE TABLE delay_tables (
    id          uuid PRIMARY KEY,
    params_key  text NOT NULL UNIQUE,
    params      jsonb NOT NULL,
    rows        jsonb NOT NULL,
    compute_s   double precision NOT NULL,
    created_at  timestamptz NOT NULL
);

CREATE TABLE pricing_runs (
    id            uuid PRIMARY KEY,
    run_date      date NOT NULL,
    zones         text[] NOT NULL,
    status        text NOT NULL CHECK (status IN ('draft', 'published')),
    provenance    jsonb NOT NULL,
    compute_ms    double precision NOT NULL,
    created_by    uuid REFERENCES users(id),
    created_at    timestamptz NOT NULL,
    published_at  timestamptz,
    published_by  uuid REFERENCES users(id)
);

CREATE TABLE pricing_run_slots (
    run_id                     uuid NOT NULL REFERENCES pricing_runs(id),
    zone                       text NOT NULL REFERENCES zones(code),
    start_at                   timestamptz NOT NULL,
    flow_veh_h                 double precision NOT NULL,
    trips_per_h                double precision NOT NULL,
    gamma                      double precision NOT NULL,
    tau                        double precision NOT NULL,
    price_cents                bigint NOT NULL CHECK (price_cents >= 0),
    capacity                   integer NOT NULL CHECK (capacity >= 0),
    expected_revenue_cents     bigint NOT NULL,
    c_r_usd_per_trip           double precision NOT NULL,
    welfare_usd_per_h          double precision NOT NULL,
    rebate_cents_per_non_buyer bigint NOT NULL,
    d_pp_s_per_km              double precision NOT NULL,
    d_npp_s_per_km             double precision NOT NULL,
    d_benchmark_s_per_km       double precision NOT NULL,
    feasible                   boolean NOT NULL,
    city_share                 double precision NOT NULL,
    PRIMARY KEY (run_id, zone, start_at)
);

-- What the published run set for the slot, used by forecasts and settlement.
ALTER TABLE slots ADD COLUMN expected_trips integer NOT NULL DEFAULT 0 CHECK (expected_trips >= 0);
ALTER TABLE slots ADD COLUMN flow_veh_h double precision NOT NULL DEFAULT 0;
ALTER TABLE slots ADD COLUMN city_share double precision NOT NULL DEFAULT 0 CHECK (city_share >= 0 AND city_share <= 1);
ALTER TABLE slots ADD COLUMN pricing_run uuid REFERENCES pricing_runs(id);

-- The job queue (FOR UPDATE SKIP LOCKED). One pending job per (kind, dedup key).
CREATE TABLE jobs (
    id            bigserial PRIMARY KEY,
    kind          text NOT NULL,
    dedup_key     text NOT NULL,
    payload       jsonb NOT NULL,
    status        text NOT NULL CHECK (status IN ('queued', 'running', 'done', 'failed')),
    attempts      integer NOT NULL DEFAULT 0,
    max_attempts  integer NOT NULL DEFAULT 5,
    run_after     timestamptz NOT NULL,
    locked_until  timestamptz,
    last_error    text,
    created_at    timestamptz NOT NULL,
    finished_at   timestamptz
);
CREATE UNIQUE INDEX jobs_one_pending_uq ON jobs(kind, dedup_key) WHERE status IN ('queued', 'running');
CREATE INDEX jobs_ready_idx ON jobs(run_after) WHERE status = 'queued';

CREATE TABLE settlements (
    id                     uuid PRIMARY KEY,
    zone                   text NOT NULL,
    start_at               timestamptz NOT NULL,
    revenue_cents          bigint NOT NULL CHECK (revenue_cents >= 0),
    passes                 integer NOT NULL,
    city_share             double precision NOT NULL,
    city_cents             bigint NOT NULL CHECK (city_cents >= 0),
    pool_cents             bigint NOT NULL CHECK (pool_cents >= 0),
    non_entitled_vehicles  integer NOT NULL,
    rebate_min_cents       bigint NOT NULL,
    rebate_max_cents       bigint NOT NULL,
    paid_cents             bigint NOT NULL,
    unclaimed_cents        bigint NOT NULL,
    note                   text NOT NULL,
    settled_by             text NOT NULL,
    created_at             timestamptz NOT NULL,
    -- One settlement per slot: settling twice changes nothing.
    UNIQUE (zone, start_at),
    FOREIGN KEY (zone, start_at) REFERENCES slots(zone, start_at),
    CHECK (city_cents + pool_cents = revenue_cents),
    CHECK (paid_cents + unclaimed_cents = pool_cents OR non_entitled_vehicles = 0)
);

CREATE TABLE rebates (
    id             uuid PRIMARY KEY,
    settlement_id  uuid NOT NULL REFERENCES settlements(id),
    plate          text NOT NULL,
    user_id        uuid REFERENCES users(id),
    amount_cents   bigint NOT NULL CHECK (amount_cents >= 0),
    status         text NOT NULL CHECK (status IN ('paid', 'unclaimed', 'claimed', 'expired')),
    created_at     timestamptz NOT NULL,
    resolved_at    timestamptz,
    UNIQUE (settlement_id, plate)
);
CREATE INDEX rebates_unclaimed_plate_idx ON rebates(plate) WHERE status = 'unclaimed';
CREATE INDEX rebates_user_idx ON rebates(user_id);

-- Simulated days (digital twin runs).
CREATE TABLE sim_runs (
    id                uuid PRIMARY KEY,
    run_date          date NOT NULL,
    request           jsonb NOT NULL,
    status            text NOT NULL CHECK (status IN ('running', 'done', 'cancelled', 'failed')),
    progress          double precision NOT NULL DEFAULT 0,
    cancel_requested  boolean NOT NULL DEFAULT false,
    result            jsonb,
    error             text,
    started_at        timestamptz NOT NULL,
    finished_at       timestamptz
);
