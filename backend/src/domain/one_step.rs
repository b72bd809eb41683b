//! One-step purchases: a pass at the slot's published price, without a quote, for API clients
//! (`POST /api/v1/passes` with `zone`, `start`, `vehicle_id` and `max_price_cents`; the quote flow
//! stays for the pages and for clients that want a held price).
//!
//! Concurrent one-step purchases are written together: [`crate::infra::group_commit`] gathers them and
//! [`execute`] runs a batch as **one statement** ([`BUY_SQL`], one transaction, one commit with
//! `synchronous_commit` on, so every 201 is durable before it is sent). A batch holds at most one
//! request per driver, so its requests are independent except for the units of a slot, which go
//! to the requests in queue order. The statement answers every request: the pass it made, the
//! stored response of a replayed Idempotency-Key, or the first check it failed, in this order:
//! key already used, vehicle not the driver's, no slot, slot not on sale, hour over, plate already
//! entitled (a pass or an authority grant), price above `max_price_cents`, wallet short; then the
//! slot's room, in queue order. A refused request changes nothing, as alone.
//!
//! When the statement fails as a whole (a concurrent transaction took the same plate's pass or
//! Idempotency-Key between our snapshot and our insert), each half of the batch runs again (and
//! so on down to single requests), so each gets its own answer. (A request refused for room is retried by the caller once
//! after the slot's expired quotes gave their units back: see `passes::buy`.)
//!
//! This module sits below [`crate::state`] (it needs only a pool and an instant), so the state can
//! own the batcher.

use chrono::{DateTime, Utc};
use sha2::{Digest, Sha256};
use sqlx::PgPool;
use uuid::Uuid;

use crate::domain::{SlotStart, ZoneCode};
use crate::infra::db::is_unique_violation;

/// The batcher of one-step purchases: [`crate::infra::group_commit`] gathering [`Buy`]s into
/// batches that [`execute`] runs (one batch per driver at a time; the state owns it).
pub type Buys = crate::infra::group_commit::GroupCommit<Buy, Result<Outcome, sqlx::Error>, Uuid>;

/// One one-step purchase, parsed.
#[derive(Debug, Clone)]
pub struct Buy {
    pub user_id: Uuid,
    pub key: String,
    pub vehicle_id: Uuid,
    pub zone: ZoneCode,
    pub start: SlotStart,
    pub max_price_cents: i64,
}

impl Buy {
    /// The slot the request buys in, hashed (the batcher's place: see [`crate::infra::group_commit`]).
    pub fn slot_hash(&self) -> u64 {
        use std::hash::{Hash, Hasher};
        let mut h = std::collections::hash_map::DefaultHasher::new();
        self.zone.as_str().hash(&mut h);
        self.start.at().timestamp().hash(&mut h);
        h.finish()
    }

    /// What identifies the request body under its Idempotency-Key (another body with the same
    /// key is refused; a quote purchase hashes its quote id, a different domain).
    pub fn request_hash(&self) -> Vec<u8> {
        let mut h = Sha256::new();
        h.update(b"one-step\0");
        h.update(self.zone.as_str().as_bytes());
        h.update(b"\0");
        h.update(self.start.at().timestamp().to_be_bytes());
        h.update(self.vehicle_id.as_bytes());
        h.update(self.max_price_cents.to_be_bytes());
        h.finalize().to_vec()
    }
}

/// Why a one-step purchase was refused (mapped to problems in [`crate::api::problems`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Refusal {
    UnknownVehicle,
    NoSlot,
    NotOnSale,
    SlotOver,
    /// The plate already holds a pass or an authority grant for the zone-hour.
    AlreadyEntitled(String),
    /// The price the driver would pay now is above their maximum.
    PriceAboveMax {
        price_cents: i64,
    },
    InsufficientFunds,
    SoldOut,
    /// The Idempotency-Key was used with another request body.
    KeyReused,
}

/// The answer to one one-step purchase.
#[derive(Debug, Clone)]
pub enum Outcome {
    /// A new pass: its response body (the stored one).
    Made(serde_json::Value),
    /// The key's stored response (status code and body).
    Replayed(u16, serde_json::Value),
    Refused(Refusal),
}

/// The stored response body of a pass a purchase statement makes, built from the values its
/// `INSERT INTO passes` writes (the CTE row `ok`: `pass_id`, `vehicle_id`, `plate`, `zone`,
/// `start_at`, `price_cents`, `discount_cents`; `$now` the statement's time, `$level` the pass's
/// level), with the
/// fields [`crate::domain::passes::Pass`] serializes. One text for the one-step statement here and
/// the quote purchase's (`passes`), so both store the same receipt. Built from the row being
/// inserted, not joined back from the insert's `RETURNING`: a join of two CTEs is planned for one
/// row each, as a nested loop, which made every batch quadratic (47,000 comparisons for a batch
/// of 217 purchases).
macro_rules! pass_body {
    ($now:literal, $level:literal) => {
        concat!(
            "jsonb_build_object('id', ok.pass_id, 'vehicle_id', ok.vehicle_id, 'plate', ok.plate, 'zone', ok.zone,
                   'start', ok.start_at, 'end', ok.start_at + interval '1 hour', 'price_cents', ok.price_cents,
                   'status', 'active'::text, 'created_at', ",
            $now,
            "::timestamptz, 'cancelled_at', NULL::timestamptz,
                   'level', ",
            $level,
            "::smallint, 'discount_cents', ok.discount_cents)"
        )
    };
}
pub(crate) use pass_body;

/// The statement of a batch. `$1` users, `$2` vehicles, `$3` zones, `$4` starts, `$5` maximum
/// prices, `$6` Idempotency-Keys, `$7` ledger transaction ids, `$8` pass ids, `$9` request hashes,
/// `$10` now. One row per request: its position, outcome, plate, price, the new pass's body, and
/// the stored response of a used key.
///
/// The wallets and then the slots of the batch are locked first (`FOR NO KEY UPDATE`, which
/// foreign-key checks do not wait for), each in one order (so concurrent batches, cancellations
/// and route purchases cannot deadlock with them), and read at their latest committed state; the checks run against
/// those rows; the passing requests take the slot's room in queue order. Every request's key,
/// vehicle, slot, wallet and discount is looked up once (`j`), so the statement's work grows with
/// the batch, not with its square (a generic plan once evaluated the discount for every pair of
/// a batch's requests and slots). Each ledger transaction's two entries are inserted side by side,
/// so the deferred balance check sums each transaction once. The balance CHECK
/// (`wallet_not_negative`), the oversell CHECK (`slots_not_oversold`), the deferred balanced-ledger
/// trigger and the one-active-pass-per-plate index stay the last word.
const BUY_SQL: &str = concat!("
WITH r AS (
    SELECT * FROM unnest($1::uuid[], $2::uuid[], $3::text[], $4::timestamptz[], $5::bigint[], $6::text[], $7::uuid[], $8::uuid[], $9::bytea[])
        WITH ORDINALITY AS r(user_id, vehicle_id, zone, start_at, max_price, key, tx_id, pass_id, request_hash, ord)
), wl AS (
    -- The batch's users as an array (`= ANY`: probes of the unique index on user_id in a large
    -- table, never a hash of the request rows).
    SELECT a.id, a.user_id, a.balance FROM accounts a
    WHERE a.kind = 'driver_wallet' AND a.user_id = ANY($1::uuid[])
    ORDER BY a.id
    FOR NO KEY UPDATE OF a
), sl AS (
    -- Locked after the wallets (the condition on wl makes it so): wallets before slots, as a
    -- cancellation and a route purchase lock them; one slot after the other in (zone, start)
    -- order (the nested loop over the sorted keys), each found by its primary key.
    SELECT s.zone, s.start_at, s.status, s.end_at, s.price_cents,
           greatest(s.capacity - s.granted - s.sold - s.held, 0) AS room
    FROM (SELECT DISTINCT zone, start_at FROM r WHERE (SELECT count(*) FROM wl) >= 0 ORDER BY zone, start_at) want
    CROSS JOIN LATERAL (SELECT s.* FROM slots s WHERE s.zone = want.zone AND s.start_at = want.start_at
                        LIMIT 1 FOR NO KEY UPDATE) s
), j AS (
    -- One row per request, each looked up by its key (linear in the batch). Each lookup is a
    -- LATERAL subquery with LIMIT 1 (at most one row matches), which the planner cannot turn
    -- into a join: an index probe per request whatever the plan. (As plain joins, a connection's
    -- generic plan made while a table was small hashed the whole table for every batch: all the
    -- Idempotency-Keys, all the active vehicles, all the users.)
    SELECT r.*, v.id AS v_id, v.plate, sl.zone AS sl_zone, sl.status, sl.end_at, sl.price_cents AS list_price, sl.room,
           wl.id AS wallet_id, wl.balance,
           k.user_id AS k_user, k.request_hash AS stored_hash, k.status_code AS stored_status, k.response_body AS stored_body,
           -- The discount's rule is the function's; a driver not verified low-income has none
           -- (the function's own first test), so most requests skip the call.
           CASE WHEN sl.zone IS NULL THEN NULL
                WHEN u.low_income_verified_at IS NULL THEN 0
                ELSE low_income_discount_cents(r.user_id, r.zone, sl.price_cents) END AS d_cents
    FROM r
    LEFT JOIN LATERAL (SELECT u.low_income_verified_at FROM users u WHERE u.id = r.user_id LIMIT 1) u ON true
    LEFT JOIN LATERAL (SELECT k.user_id, k.request_hash, k.status_code, k.response_body FROM idempotency_keys k
                       WHERE k.user_id = r.user_id AND k.key = r.key LIMIT 1) k ON true
    LEFT JOIN LATERAL (SELECT v.id, v.plate FROM vehicles v
                       WHERE v.id = r.vehicle_id AND v.user_id = r.user_id AND v.removed_at IS NULL LIMIT 1) v ON true
    LEFT JOIN sl ON sl.zone = r.zone AND sl.start_at = r.start_at
    LEFT JOIN wl ON wl.user_id = r.user_id
), c AS (
    SELECT j.user_id, j.vehicle_id, j.zone, j.start_at, j.max_price, j.key, j.tx_id, j.pass_id, j.request_hash, j.ord,
           j.plate, j.room, j.wallet_id,
           coalesce(j.d_cents, 0) AS discount_cents, j.list_price - coalesce(j.d_cents, 0) AS price_cents,
           j.stored_hash, j.stored_status, j.stored_body,
           CASE
             WHEN j.k_user IS NOT NULL THEN 'replay'
             WHEN j.v_id IS NULL THEN 'unknown_vehicle'
             WHEN j.sl_zone IS NULL THEN 'no_slot'
             WHEN j.status <> 'published' THEN 'not_on_sale'
             WHEN j.end_at <= $10 THEN 'slot_over'
             WHEN ent.plate IS NOT NULL THEN 'already_entitled'
             WHEN j.list_price - j.d_cents > j.max_price THEN 'price_above_max'
             WHEN j.list_price - j.d_cents > 0 AND coalesce(j.balance, 0) < j.list_price - j.d_cents THEN 'insufficient_funds'
           END AS refusal
    FROM j
    -- The plate's active pass or grant for the zone-hour, looked up per request (as EXISTS in
    -- the CASE, a generic plan could hash every active pass of the table for each batch).
    LEFT JOIN LATERAL (
        SELECT p.plate FROM passes p
        WHERE p.zone = j.zone AND p.start_at = j.start_at AND p.plate = j.plate AND p.status = 'active'
        UNION ALL
        SELECT g.plate FROM granted_levels(j.zone, j.start_at) g WHERE g.plate = j.plate
        LIMIT 1
    ) ent ON true
), ranked AS (
    -- Each request marked made or not (the first `room` requests of a slot without a refusal),
    -- and each new pass's response body, built once.
    SELECT ok.*, CASE WHEN ok.made THEN ", pass_body!("$10", "1"), " END AS b FROM (
        SELECT c.*, (c.refusal IS NULL AND c.rank <= c.room) AS made FROM (
            SELECT c.*, row_number() OVER (PARTITION BY c.zone, c.start_at, c.refusal IS NULL ORDER BY c.ord) AS rank
            FROM c
        ) c
    ) ok
), ok AS (
    SELECT * FROM ranked WHERE made
), n AS (
    SELECT zone, start_at, count(*)::int AS n FROM ok GROUP BY zone, start_at
), s AS (
    UPDATE slots SET sold = sold + n.n FROM n WHERE slots.zone = n.zone AND slots.start_at = n.start_at
), t AS (
    INSERT INTO ledger_transactions (id, kind, memo, reference, created_at)
    SELECT ok.tx_id, 'purchase',
           'pass ' || ok.zone || ' ' || to_char(ok.start_at AT TIME ZONE 'UTC', 'YYYY-MM-DD HH24:00') || ' plate ' || ok.plate
             || CASE WHEN ok.discount_cents > 0 THEN ' (low-income discount ' || ok.discount_cents || ' cents)' ELSE '' END,
           ok.pass_id::text, $10
    FROM ok
), debit AS (
    SELECT wallet_id, sum(price_cents) AS amount FROM ok WHERE price_cents > 0 GROUP BY wallet_id
), w AS (
    UPDATE accounts SET balance = balance - debit.amount FROM debit WHERE accounts.id = debit.wallet_id
), e AS (
    -- Each transaction's two entries side by side (the deferred balance check then sums each
    -- transaction once).
    INSERT INTO ledger_entries (transaction_id, account_id, amount_cents)
    SELECT ok.tx_id, x.account_id, x.amount FROM ok
    CROSS JOIN LATERAL (VALUES (1, ok.wallet_id, -ok.price_cents), (2, (SELECT a.id FROM accounts a WHERE a.kind = 'city_revenue' AND a.user_id IS NULL), ok.price_cents)) x(n, account_id, amount)
    WHERE ok.price_cents > 0
    ORDER BY ok.ord, x.n
), p AS (
    INSERT INTO passes (id, user_id, vehicle_id, plate, zone, start_at, end_at, price_cents, discount_cents, status, quote_id, purchase_transaction, created_at, level)
    SELECT ok.pass_id, ok.user_id, ok.vehicle_id, ok.plate, ok.zone, ok.start_at, ok.start_at + interval '1 hour',
           ok.price_cents, ok.discount_cents, 'active', NULL, ok.tx_id, $10, 1
    FROM ok
), k AS (
    INSERT INTO idempotency_keys (user_id, key, request_hash, status_code, response_body, created_at)
    SELECT ok.user_id, ok.key, ok.request_hash, 201, ok.b, $10 FROM ok
)
-- Every request's answer from `ranked` itself (no join back to the inserts, see pass_body!).
SELECT ok.ord, coalesce(CASE WHEN ok.made THEN 'made' END, ok.refusal, 'sold_out') AS outcome,
       ok.plate, ok.price_cents, ok.b,
       ok.stored_hash, ok.stored_status, ok.stored_body
FROM ranked ok
ORDER BY ok.ord");

type Row = (
    i64,
    String,
    Option<String>,
    Option<i64>,
    Option<serde_json::Value>,
    Option<Vec<u8>>,
    Option<i16>,
    Option<serde_json::Value>,
);

/// Run a batch (at most one request per driver): one outcome per request, in order. See the
/// module documentation for what happens when the statement fails as a whole.
pub async fn execute(
    pool: &PgPool,
    batch: &[Buy],
    now: DateTime<Utc>,
) -> Vec<Result<Outcome, sqlx::Error>> {
    let mut users = std::collections::HashSet::new();
    if batch.iter().all(|b| users.insert(b.user_id)) {
        split_on_failure(pool, batch, now).await
    } else {
        // Never the case through the batcher; alone, each request is its own batch.
        let mut out = Vec::with_capacity(batch.len());
        for b in batch {
            out.extend(split_on_failure(pool, std::slice::from_ref(b), now).await);
        }
        out
    }
}

type Answers<'a> = std::pin::Pin<
    Box<dyn std::future::Future<Output = Vec<Result<Outcome, sqlx::Error>>> + Send + 'a>,
>;

/// Run the batch; when the statement fails as a whole, run each half (and so on), so one
/// request that collides with a concurrent transaction costs a few statements, not one per
/// request of its batch.
fn split_on_failure<'a>(pool: &'a PgPool, batch: &'a [Buy], now: DateTime<Utc>) -> Answers<'a> {
    Box::pin(async move {
        match run(pool, batch, now).await {
            Ok(out) => out.into_iter().map(Ok).collect(),
            // A concurrent quote purchase took the key or the plate's pass meanwhile: once
            // more, to answer with the replay or the refusal.
            Err(e) if batch.len() == 1 && is_unique_violation(&e, None) => {
                vec![run(pool, batch, now)
                    .await
                    .map(|mut o| o.pop().expect("one row"))]
            }
            Err(e) if batch.len() == 1 => vec![Err(e)],
            Err(_) => {
                let (a, b) = batch.split_at(batch.len() / 2);
                let mut out = split_on_failure(pool, a, now).await;
                out.extend(split_on_failure(pool, b, now).await);
                out
            }
        }
    })
}

async fn run(
    pool: &PgPool,
    batch: &[Buy],
    now: DateTime<Utc>,
) -> Result<Vec<Outcome>, sqlx::Error> {
    let users: Vec<Uuid> = batch.iter().map(|b| b.user_id).collect();
    let vehicles: Vec<Uuid> = batch.iter().map(|b| b.vehicle_id).collect();
    let zones: Vec<&str> = batch.iter().map(|b| b.zone.as_str()).collect();
    let starts: Vec<DateTime<Utc>> = batch.iter().map(|b| b.start.at()).collect();
    let maxes: Vec<i64> = batch.iter().map(|b| b.max_price_cents).collect();
    let keys: Vec<&str> = batch.iter().map(|b| b.key.as_str()).collect();
    let txs: Vec<Uuid> = batch.iter().map(|_| Uuid::now_v7()).collect();
    let passes: Vec<Uuid> = batch.iter().map(|_| Uuid::now_v7()).collect();
    let hashes: Vec<Vec<u8>> = batch.iter().map(Buy::request_hash).collect();
    let rows: Vec<Row> = sqlx::query_as(BUY_SQL)
        .bind(&users)
        .bind(&vehicles)
        .bind(&zones)
        .bind(&starts)
        .bind(&maxes)
        .bind(&keys)
        .bind(&txs)
        .bind(&passes)
        .bind(&hashes)
        .bind(now)
        .fetch_all(pool)
        .await?;
    Ok(rows
        .into_iter()
        .zip(hashes)
        .map(
            |(
                (_ord, outcome, plate, price, body, stored_hash, stored_status, stored_body),
                hash,
            )| {
                match outcome.as_str() {
                    "made" => Outcome::Made(body.unwrap_or_default()),
                    "replay" => {
                        if stored_hash.as_deref() != Some(hash.as_slice()) {
                            Outcome::Refused(Refusal::KeyReused)
                        } else {
                            Outcome::Replayed(
                                stored_status.unwrap_or(201) as u16,
                                stored_body.unwrap_or_default(),
                            )
                        }
                    }
                    "unknown_vehicle" => Outcome::Refused(Refusal::UnknownVehicle),
                    "no_slot" => Outcome::Refused(Refusal::NoSlot),
                    "not_on_sale" => Outcome::Refused(Refusal::NotOnSale),
                    "slot_over" => Outcome::Refused(Refusal::SlotOver),
                    "already_entitled" => {
                        Outcome::Refused(Refusal::AlreadyEntitled(plate.unwrap_or_default()))
                    }
                    "price_above_max" => Outcome::Refused(Refusal::PriceAboveMax {
                        price_cents: price.unwrap_or_default(),
                    }),
                    "insufficient_funds" => Outcome::Refused(Refusal::InsufficientFunds),
                    _ => Outcome::Refused(Refusal::SoldOut),
                }
            },
        )
        .collect())
}

#[cfg(test)]
mod tests {

    /// The plan of the batch statement that `pool`'s connection caches (generic), made while the
    /// tables are small: 64 drivers with three vehicles each, analyzed, as early in a bench run.
    async fn generic_plan(pool: &sqlx::PgPool) -> String {
        crate::testing::generic_plan(
            pool,
            "uuid[], uuid[], text[], timestamptz[], bigint[], text[], uuid[], uuid[], bytea[], timestamptz",
            super::BUY_SQL,
            "'{}', '{}', '{}', '{}', '{}', '{}', '{}', '{}', '{}', now()",
        )
        .await
    }

    /// On the batches' own connections the cached plan reads no table whole: each lookup probes
    /// an index, so the plan stays right when the tables have grown. On a plain connection the
    /// same plan, made on small tables, scans the users and vehicles once per request (and earlier
    /// forms of the statement hashed every Idempotency-Key for each batch).
    #[tokio::test]
    async fn the_batch_plan_made_on_small_tables_reads_no_table_whole() {
        let url = crate::testing::fresh_database().await;
        let pool = crate::infra::db::pool(&url, 2).unwrap();
        sqlx::query(
            "WITH u AS (INSERT INTO users (id, email, name, role, password_hash, created_at)
                        SELECT gen_random_uuid(), 'd' || i || '@plan.example', 'd', 'driver', 'x', now()
                        FROM generate_series(1, 64) i RETURNING id)
             INSERT INTO vehicles (id, user_id, plate, created_at)
             SELECT gen_random_uuid(), u.id, upper('P' || n || substr(md5(u.id::text), 1, 6)), now()
             FROM u CROSS JOIN generate_series(1, 3) n",
        )
        .execute(&pool)
        .await
        .unwrap();
        sqlx::query("ANALYZE").execute(&pool).await.unwrap();
        let keyed = generic_plan(&crate::infra::db::keyed_pool(&pool, 1)).await;
        assert!(keyed.contains("idempotency_keys_pkey"), "{keyed}");
        assert!(!keyed.contains("Seq Scan"), "{keyed}");
        let plain = generic_plan(&pool).await;
        assert!(plain.contains("Seq Scan on vehicles"), "{plain}");
    }
}
