//! Settlement of a zone-hour after it ends, and the rebates it pays.
//!
//! revenue = the prices of the active passes; city part = floor(revenue x city_share); the rest
//! (the rebate pool) is split equally among the distinct non-entitled plates detected in the
//! zone-hour, in integer cents by largest remainder (plates in ascending order get the extra
//! cents), so the parts sum exactly to the revenue. Shares of registered and verified plates are
//! credited to their owners' wallets; shares of other plates (unregistered, or registered but not
//! verified) wait in `unclaimed_rebates` and are paid when an admin verifies the plate's vehicle
//! within 90 days, after which they revert to the city. With no
//! non-entitled detections everything stays with the city, and the settlement says why.
//! One settlement per slot (a unique constraint): settling twice changes nothing.
//!
//! Payouts: each settlement moves its pool to `rebates_payable` (the verified owners' shares)
//! and `unclaimed_rebates` in its own `settlement_rebates` transaction, so it reconciles with the
//! ledger on its own. The zone-hours settled together ([`settle_slots`]: one through the API, a
//! driver group's zones of an hour in the simulated day, the due ones in the worker) pay
//! `rebates_payable` to the wallets in one `rebate` transaction, one entry per wallet with the sum
//! of its shares, in the same database transaction (`rebates_payable` is zero at every commit).
//!
//! Low-income discounts: the revenue is the passes' list price (what was paid + the discounts),
//! so the pool and every rebate are those of the full price; the city's part funds the
//! discounts with one `settlement_discount` transfer (`low_income_discounts` -> `city_revenue`).
//! When the discounts exceed the city's part, the city's net for the zone-hour is negative (it
//! funds the difference from its other revenue) and the note says so; the pool never shrinks.

use std::collections::HashMap;

use chrono::{DateTime, Duration, Utc};
use serde::{Deserialize, Serialize};
use sqlx::{PgConnection, PgPool};
use uuid::Uuid;

use crate::domain::ledger::{self, Account, LedgerError, SystemAccount, TxKind};
use crate::domain::{Plate, SlotStart, ZoneCode};
use crate::infra::db::is_unique_violation;

/// Why a zone-hour was not settled.
#[derive(Debug, thiserror::Error)]
pub enum SettlementError {
    /// The hour has not ended by the service clock; `end` is when it does.
    #[error("this hour ends at {}; settle it after", .end.to_rfc3339())]
    SlotOpen { end: DateTime<Utc> },
    /// No such slot.
    #[error("slot not found")]
    UnknownSlot,
    #[error(transparent)]
    Ledger(#[from] LedgerError),
    #[error(transparent)]
    Db(#[from] sqlx::Error),
    /// A stored zone or hour that does not parse.
    #[error(transparent)]
    Internal(#[from] anyhow::Error),
}

impl SettlementError {
    /// A unique violation or a deadlock: the batch's transaction rolled back, and running it
    /// again settles what is left.
    fn is_retryable(&self) -> bool {
        let db = match self {
            SettlementError::Db(e) | SettlementError::Ledger(LedgerError::Db(e)) => e,
            _ => return false,
        };
        is_unique_violation(db, None) || crate::infra::db::is_deadlock(db)
    }
}

/// Days an unclaimed rebate waits for its plate to be registered.
pub const UNCLAIMED_DAYS: i64 = 90;

/// Split `pool` cents equally among `n` parties by largest remainder: the first `pool % n`
/// parties (in the caller's deterministic order) get one cent more. Sums exactly to `pool`.
pub fn split_equal(pool: i64, n: usize) -> Vec<i64> {
    if n == 0 {
        return Vec::new();
    }
    let base = pool / n as i64;
    let extra = (pool % n as i64) as usize;
    (0..n)
        .map(|i| base + if i < extra { 1 } else { 0 })
        .collect()
}

/// City part: floor(revenue x share), computed exactly on the share's decimal value.
pub fn city_part(revenue: i64, share: f64) -> i64 {
    // Shares are stored as doubles; express them in millionths to keep the product exact.
    let ppm = (share.clamp(0.0, 1.0) * 1_000_000.0).round() as i128;
    ((revenue as i128 * ppm) / 1_000_000) as i64
}

#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema, sqlx::FromRow)]
pub struct Settlement {
    pub id: Uuid,
    pub zone: String,
    #[sqlx(rename = "start_at")]
    pub start: DateTime<Utc>,
    pub revenue_cents: i64,
    pub passes: i32,
    pub city_share: f64,
    pub city_cents: i64,
    pub pool_cents: i64,
    pub non_entitled_vehicles: i32,
    pub rebate_min_cents: i64,
    pub rebate_max_cents: i64,
    pub paid_cents: i64,
    pub unclaimed_cents: i64,
    pub note: String,
    pub settled_by: String,
    pub created_at: DateTime<Utc>,
    /// Low-income discounts of the zone-hour's passes, funded by the city's part [cents].
    pub discount_cents: i64,
    /// Passes bought at a low-income discount.
    pub discounted_passes: i32,
    /// The `rebate` ledger transaction that paid its verified owners' shares to their wallets,
    /// with those of the zone-hours settled together (none when it paid no wallet).
    pub payout_transaction: Option<Uuid>,
}

pub enum Outcome {
    Settled(Settlement),
    AlreadySettled(Settlement),
}

/// Settle one slot (it must have ended by the service clock, `now`); its rebates are paid to
/// the wallets in the same database transaction.
pub async fn settle_slot(
    pool: &PgPool,
    now: DateTime<Utc>,
    zone: &ZoneCode,
    start: SlotStart,
    by: &str,
) -> Result<Outcome, SettlementError> {
    let mut out = settle_slots(pool, now, &[(zone.clone(), start)], by).await?;
    Ok(out.pop().expect("one outcome per slot"))
}

/// Settle slots that have ended (by the service clock, `now`) in one database transaction, in
/// the given order, and pay their rebates to the wallets in one payout: one `rebate`
/// transaction with one entry per wallet (the sum of its shares in all these slots). Callers
/// give the slots in one fixed order (start, then zone), so that concurrent settlers lock them in
/// that order. One outcome per slot, in order; a slot settled before (or by a concurrent
/// settler) is `AlreadySettled`.
pub async fn settle_slots(
    pool: &PgPool,
    now: DateTime<Utc>,
    slots: &[(ZoneCode, SlotStart)],
    by: &str,
) -> Result<Vec<Outcome>, SettlementError> {
    for (_, start) in slots {
        ensure_ended(*start, now)?;
    }
    let out = settle_retrying(pool, now, slots, by, SlotLock::Wait).await?;
    Ok(out
        .into_iter()
        .map(|o| o.expect("a slot whose lock is waited for is never skipped"))
        .collect())
}

/// [`settle_together`], once more after a retryable failure (at most 3 attempts).
async fn settle_retrying(
    pool: &PgPool,
    now: DateTime<Utc>,
    slots: &[(ZoneCode, SlotStart)],
    by: &str,
    lock: SlotLock,
) -> Result<Vec<Option<Outcome>>, SettlementError> {
    let mut attempt = 1;
    loop {
        match settle_together(pool, now, slots, by, lock).await {
            // Nothing of ours stays: another settler inserted one of these settlements first
            // (once more finds it settled), or PostgreSQL broke a lock cycle with a concurrent
            // transaction (a worker's batch and another over shared wallets).
            Err(e) if attempt < 3 && e.is_retryable() => attempt += 1,
            r => return r,
        }
    }
}

/// [`settle_slots`], once; a slot skipped (locked elsewhere, with `SlotLock::SkipLocked`) has no
/// outcome.
async fn settle_together(
    pool: &PgPool,
    now: DateTime<Utc>,
    slots: &[(ZoneCode, SlotStart)],
    by: &str,
    lock: SlotLock,
) -> Result<Vec<Option<Outcome>>, SettlementError> {
    let mut tx = pool.begin().await?;
    let mut done: Vec<Done> = Vec::with_capacity(slots.len());
    let mut payout = Payout::default();
    for (zone, start) in slots {
        let sales = match load_zone_hour(&mut tx, zone, *start, lock).await? {
            ZoneHourState::Open(sales) => sales,
            ZoneHourState::Settled(existing) => {
                done.push(Done::Before(existing));
                continue;
            }
            ZoneHourState::Busy => {
                done.push(Done::Skipped);
                continue;
            }
        };
        let id = settle_in(&mut tx, now, zone, *start, by, &sales, &mut payout).await?;
        done.push(Done::Now(id));
    }
    pay_out(&mut tx, now, slots, &payout).await?;
    let ids: Vec<Uuid> = done
        .iter()
        .filter_map(|d| match d {
            Done::Now(id) => Some(*id),
            Done::Before(_) | Done::Skipped => None,
        })
        .collect();
    let mut made: HashMap<Uuid, Settlement> =
        sqlx::query_as::<_, Settlement>("SELECT * FROM settlements WHERE id = ANY($1)")
            .bind(&ids)
            .fetch_all(&mut *tx)
            .await?
            .into_iter()
            .map(|s| (s.id, s))
            .collect();
    tx.commit().await?;
    let mut out = Vec::with_capacity(done.len());
    for d in done {
        match d {
            Done::Skipped => out.push(None),
            Done::Before(existing) => out.push(Some(Outcome::AlreadySettled(existing))),
            Done::Now(id) => {
                let s = made
                    .remove(&id)
                    .ok_or_else(|| anyhow::anyhow!("settlement {id} not read back"))?;
                let end = s.start + Duration::hours(1);
                crate::infra::telemetry::settled((now - end).num_milliseconds() as f64 / 1000.0);
                out.push(Some(Outcome::Settled(s)));
            }
        }
    }
    Ok(out)
}

/// A slot of a batch: settled before (its settlement), settled now (its id), or skipped.
enum Done {
    Before(Settlement),
    Now(Uuid),
    Skipped,
}

/// What the wallets are owed by the settlements of one batch.
#[derive(Default)]
struct Payout {
    /// Per wallet's user, the sum of its shares [cents].
    credits: std::collections::BTreeMap<Uuid, i64>,
    /// The settlements that owe any wallet anything.
    settlements: Vec<Uuid>,
}

/// Settle one open slot inside the batch's transaction: the settlement, its rebates, its ledger
/// transactions (the pool moves to `rebates_payable` and `unclaimed_rebates`); what it owes the
/// wallets is added to `payout`. Returns the settlement's id.
async fn settle_in(
    tx: &mut PgConnection,
    now: DateTime<Utc>,
    zone: &ZoneCode,
    start: SlotStart,
    by: &str,
    sales: &ZoneHourSales,
    payout: &mut Payout,
) -> Result<Uuid, SettlementError> {
    let mut split = split_revenue(sales.revenue, sales.share, sales.plates.len());
    if let Some(n) = discount_note(split.city, sales.discount) {
        split.note = format!("{}; {n}", split.note);
    }
    let owners = verified_owners(&mut *tx, &sales.plates).await?;
    let rebates = assign_rebates(&sales.plates, &split.shares, &owners);
    let id = Uuid::now_v7();
    let row = SettlementRow {
        id,
        zone,
        start,
        sales,
        split: &split,
        rebates: &rebates,
        by,
        now,
    };
    insert_settlement(&mut *tx, &row).await?;
    let memo = format!("settlement {zone} {}", start.at().format("%Y-%m-%d %H:00"));
    post_discount_funding(&mut *tx, id, &memo, now, sales.discount).await?;
    post_settlement_ledger(&mut *tx, id, &memo, now, split.pool, &rebates).await?;
    insert_rebates(&mut *tx, id, &rebates.rows, now).await?;
    sqlx::query("UPDATE slots SET status = 'closed' WHERE zone = $1 AND start_at = $2")
        .bind(zone.as_str())
        .bind(start.at())
        .execute(&mut *tx)
        .await?;
    if !rebates.credits.is_empty() {
        payout.settlements.push(id);
        for (u, amount) in &rebates.credits {
            *payout.credits.entry(*u).or_default() += amount;
        }
    }
    Ok(id)
}

/// Pay the batch's `rebates_payable` to the wallets: one `rebate` transaction, one entry per
/// wallet; the settlements it pays name it.
async fn pay_out(
    tx: &mut PgConnection,
    now: DateTime<Utc>,
    slots: &[(ZoneCode, SlotStart)],
    payout: &Payout,
) -> Result<(), SettlementError> {
    if payout.credits.is_empty() {
        return Ok(());
    }
    let memo = match slots {
        [(zone, start)] => format!(
            "settlement {zone} {}: rebates",
            start.at().format("%Y-%m-%d %H:00")
        ),
        _ => format!("rebates of {} settled zone-hours", payout.settlements.len()),
    };
    let credits: Vec<(Uuid, i64)> = payout.credits.iter().map(|(u, a)| (*u, *a)).collect();
    let tx_id = ledger::post_wallet_credits(
        &mut *tx,
        TxKind::Rebate,
        &memo,
        SystemAccount::RebatesPayable,
        &credits,
        now,
    )
    .await?;
    sqlx::query("UPDATE settlements SET payout_transaction = $1 WHERE id = ANY($2)")
        .bind(tx_id)
        .bind(&payout.settlements)
        .execute(&mut *tx)
        .await?;
    Ok(())
}

/// A slot is settled only after it ends by the service clock.
fn ensure_ended(start: SlotStart, now: DateTime<Utc>) -> Result<(), SettlementError> {
    if start.end() > now {
        return Err(SettlementError::SlotOpen { end: start.end() });
    }
    Ok(())
}

/// What settling a zone-hour starts from: the slot's city share, its sales and the plates that
/// share the rebate pool.
struct ZoneHourSales {
    /// The slot's city share, a fraction in [0, 1].
    share: f64,
    /// Sum of the list prices of the active passes (paid + low-income discount) [cents].
    revenue: i64,
    /// Active passes.
    passes: i32,
    /// Low-income discounts of the active passes [cents], and how many passes had one.
    discount: i64,
    discounted: i32,
    /// Distinct plates seen in the zone-hour that held no pass and no grant, in ascending order.
    plates: Vec<String>,
}

enum ZoneHourState {
    Open(ZoneHourSales),
    Settled(Settlement),
    /// Locked by another transaction (only when skipping locked slots).
    Busy,
}

/// How a batch takes each slot's lock: waiting for it (the API, the simulated day), or skipping
/// a slot another transaction holds (the worker, which settles it at a later tick). A worker's
/// batch holds many slot locks, so it never waits for one: it can then be in no lock cycle over
/// slots with a transaction that writes several slots in another order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum SlotLock {
    Wait,
    SkipLocked,
}

/// Lock the slot and read what its settlement needs (or the settlement it already has).
async fn load_zone_hour(
    tx: &mut PgConnection,
    zone: &ZoneCode,
    start: SlotStart,
    lock: SlotLock,
) -> Result<ZoneHourState, SettlementError> {
    let sql = match lock {
        SlotLock::Wait => {
            "SELECT city_share FROM slots WHERE zone = $1 AND start_at = $2 FOR UPDATE"
        }
        SlotLock::SkipLocked => {
            "SELECT city_share FROM slots WHERE zone = $1 AND start_at = $2 FOR UPDATE SKIP LOCKED"
        }
    };
    let share = sqlx::query_scalar::<_, f64>(sql)
        .bind(zone.as_str())
        .bind(start.at())
        .fetch_optional(&mut *tx)
        .await?;
    let Some(share) = share else {
        if lock == SlotLock::SkipLocked {
            return Ok(ZoneHourState::Busy);
        }
        return Err(SettlementError::UnknownSlot);
    };
    if let Some(existing) = sqlx::query_as::<_, Settlement>(
        "SELECT * FROM settlements WHERE zone = $1 AND start_at = $2",
    )
    .bind(zone.as_str())
    .bind(start.at())
    .fetch_optional(&mut *tx)
    .await?
    {
        return Ok(ZoneHourState::Settled(existing));
    }
    let (revenue, passes, discount, discounted) = sqlx::query_as::<_, (i64, i32, i64, i32)>("SELECT COALESCE(SUM(price_cents + discount_cents), 0)::bigint AS revenue, count(*)::int AS passes,
           COALESCE(SUM(discount_cents), 0)::bigint AS discount, count(*) FILTER (WHERE discount_cents > 0)::int AS discounted
         FROM passes WHERE zone = $1 AND start_at = $2 AND status = 'active'")
        .bind(zone.as_str())
        .bind(start.at())
        .fetch_one(&mut *tx)
        .await?;
    // Distinct plates seen in the zone-hour that held no pass and no authority grant (both are
    // entitled, `crate::domain::grants`), in ascending order. (A set
    // difference of two index ranges: linear whatever the planner's statistics say.)
    let plates: Vec<String> = sqlx::query_scalar(
        "SELECT plate FROM detections WHERE zone = $1 AND slot_start = $2
         EXCEPT
         SELECT plate FROM passes WHERE zone = $1 AND start_at = $2 AND status = 'active'
         EXCEPT
         SELECT plate FROM granted_levels($1, $2)
         ORDER BY plate",
    )
    .bind(zone.as_str())
    .bind(start.at())
    .fetch_all(&mut *tx)
    .await?;
    Ok(ZoneHourState::Open(ZoneHourSales {
        share,
        revenue,
        passes,
        discount,
        discounted,
        plates,
    }))
}

/// How a zone-hour's revenue is divided [cents]: city + pool = revenue, and the shares (one per
/// non-entitled plate, in the plates' order) sum to the pool.
#[derive(Debug, Clone, PartialEq)]
struct RevenueSplit {
    city: i64,
    pool: i64,
    note: String,
    shares: Vec<i64>,
}

/// Divide `revenue` cents between the city (`share` of it) and `n_plates` non-entitled plates
/// (pure).
fn split_revenue(revenue: i64, share: f64, n_plates: usize) -> RevenueSplit {
    let mut city = city_part(revenue, share);
    let mut pool = revenue - city;
    let note;
    if n_plates == 0 && pool > 0 {
        note = "no non-entitled vehicles were detected in this zone-hour: the whole revenue stays with the city".to_string();
        city = revenue;
        pool = 0;
    } else if revenue == 0 {
        note = "no passes were sold for this zone-hour".to_string();
    } else {
        note = format!("rebate pool split equally among {} non-entitled vehicles (largest remainder, plates in ascending order)", n_plates);
    }
    let shares = if pool > 0 {
        split_equal(pool, n_plates)
    } else {
        vec![0; n_plates]
    };
    RevenueSplit {
        city,
        pool,
        note,
        shares,
    }
}

/// What the note adds when the low-income discounts exceed the city's part (pure).
fn discount_note(city: i64, discount: i64) -> Option<String> {
    (discount > city).then(|| format!(
        "the low-income discounts ({discount} cents) exceed the city's part ({city} cents): the city funds the difference from its other revenue, the rebate pool is that of the full price"
    ))
}

/// The city funds the zone-hour's low-income discounts: `low_income_discounts` (the city's
/// discount expense) -> `city_revenue`, so that city revenue holds the full price of the passes
/// before the pool is transferred out of it.
async fn post_discount_funding(
    tx: &mut PgConnection,
    id: Uuid,
    memo: &str,
    now: DateTime<Utc>,
    discount: i64,
) -> Result<(), LedgerError> {
    if discount <= 0 {
        return Ok(());
    }
    ledger::post(
        &mut *tx,
        TxKind::SettlementDiscount,
        &format!("{memo}: low-income discounts funded by the city"),
        Some(&id.to_string()),
        now,
        &[
            (
                Account::System(SystemAccount::LowIncomeDiscounts),
                -discount,
            ),
            (Account::System(SystemAccount::CityRevenue), discount),
        ],
    )
    .await?;
    Ok(())
}

/// The owners of the registered and verified plates among `plates`.
async fn verified_owners(
    tx: &mut PgConnection,
    plates: &[String],
) -> Result<HashMap<String, Uuid>, sqlx::Error> {
    Ok(sqlx::query_as::<_, (String, Uuid)>(
        "SELECT plate, user_id FROM vehicles WHERE plate = ANY($1) AND removed_at IS NULL AND verified_at IS NOT NULL",
    )
    .bind(plates)
    .fetch_all(&mut *tx)
    .await?
    .into_iter()
    .collect())
}

/// One row of `rebates`.
#[derive(Debug, Clone, PartialEq)]
struct RebateRow {
    plate: String,
    user_id: Option<Uuid>,
    amount_cents: i64,
    /// `Paid` (credited to the owner's wallet) or `Unclaimed` (waits for the plate).
    status: crate::domain::RebateStatus,
}

/// Where the rebate pool goes [cents]: paid + unclaimed = pool.
#[derive(Debug, Clone, PartialEq)]
struct Rebates {
    paid: i64,
    unclaimed: i64,
    /// Wallet credits of the verified owners (non-zero amounts only).
    credits: Vec<(Uuid, i64)>,
    rows: Vec<RebateRow>,
}

/// Shares of verified plates are paid to their owners; the others wait unclaimed (pure).
fn assign_rebates(plates: &[String], shares: &[i64], owners: &HashMap<String, Uuid>) -> Rebates {
    let mut r = Rebates {
        paid: 0,
        unclaimed: 0,
        credits: Vec::new(),
        rows: Vec::new(),
    };
    for (plate, amount) in plates.iter().zip(shares.iter()) {
        match owners.get(plate) {
            Some(&u) => {
                r.paid += amount;
                if *amount > 0 {
                    r.credits.push((u, *amount));
                }
                r.rows.push(RebateRow {
                    plate: plate.clone(),
                    user_id: Some(u),
                    amount_cents: *amount,
                    status: crate::domain::RebateStatus::Paid,
                });
            }
            None => {
                r.unclaimed += amount;
                r.rows.push(RebateRow {
                    plate: plate.clone(),
                    user_id: None,
                    amount_cents: *amount,
                    status: crate::domain::RebateStatus::Unclaimed,
                });
            }
        }
    }
    r
}

/// Everything the `settlements` row is made of.
struct SettlementRow<'a> {
    id: Uuid,
    zone: &'a ZoneCode,
    start: SlotStart,
    sales: &'a ZoneHourSales,
    split: &'a RevenueSplit,
    rebates: &'a Rebates,
    by: &'a str,
    now: DateTime<Utc>,
}

/// Insert the settlement (a unique violation means another settler came first).
async fn insert_settlement(
    tx: &mut PgConnection,
    s: &SettlementRow<'_>,
) -> Result<(), sqlx::Error> {
    let shares = &s.split.shares;
    sqlx::query(
        "INSERT INTO settlements (id, zone, start_at, revenue_cents, passes, city_share, city_cents, pool_cents, non_entitled_vehicles, rebate_min_cents, rebate_max_cents,
           paid_cents, unclaimed_cents, note, settled_by, created_at, discount_cents, discounted_passes) VALUES ($1,$2,$3,$4,$5,$6,$7,$8,$9,$10,$11,$12,$13,$14,$15,$16,$17,$18)",
    )
    .bind(s.id)
    .bind(s.zone.as_str())
    .bind(s.start.at())
    .bind(s.sales.revenue)
    .bind(s.sales.passes)
    .bind(s.sales.share)
    .bind(s.split.city)
    .bind(s.split.pool)
    .bind(s.sales.plates.len() as i32)
    .bind(shares.iter().copied().min().unwrap_or(0))
    .bind(shares.iter().copied().max().unwrap_or(0))
    .bind(s.rebates.paid)
    .bind(s.rebates.unclaimed)
    .bind(&s.split.note)
    .bind(s.by)
    .bind(s.now)
    .bind(s.sales.discount)
    .bind(s.sales.discounted)
    .execute(&mut *tx)
    .await?;
    Ok(())
}

/// Post the pool (city revenue -> rebate pool) and its shares (pool -> rebates payable and
/// unclaimed).
async fn post_settlement_ledger(
    tx: &mut PgConnection,
    id: Uuid,
    memo: &str,
    now: DateTime<Utc>,
    pool: i64,
    rebates: &Rebates,
) -> Result<(), LedgerError> {
    if pool <= 0 {
        return Ok(());
    }
    ledger::post(
        &mut *tx,
        TxKind::SettlementPool,
        &format!("{memo}: rebate pool"),
        Some(&id.to_string()),
        now,
        &[
            (Account::System(SystemAccount::CityRevenue), -pool),
            (Account::System(SystemAccount::RebatePool), pool),
        ],
    )
    .await?;
    // Its shares: the verified owners' to `rebates_payable` (paid out to their wallets with the
    // batch's, see `pay_out`), the others' to `unclaimed_rebates`.
    ledger::post(
        &mut *tx,
        TxKind::SettlementRebates,
        &format!("{memo}: rebates"),
        Some(&id.to_string()),
        now,
        &[
            (Account::System(SystemAccount::RebatePool), -pool),
            (Account::System(SystemAccount::RebatesPayable), rebates.paid),
            (
                Account::System(SystemAccount::UnclaimedRebates),
                rebates.unclaimed,
            ),
        ],
    )
    .await?;
    Ok(())
}

/// Insert the settlement's rebate rows (one set-based statement).
async fn insert_rebates(
    tx: &mut PgConnection,
    settlement_id: Uuid,
    rows: &[RebateRow],
    now: DateTime<Utc>,
) -> Result<(), sqlx::Error> {
    let r_plates: Vec<&str> = rows.iter().map(|r| r.plate.as_str()).collect();
    let r_users: Vec<Option<Uuid>> = rows.iter().map(|r| r.user_id).collect();
    let r_amounts: Vec<i64> = rows.iter().map(|r| r.amount_cents).collect();
    let r_status: Vec<&str> = rows.iter().map(|r| r.status.as_str()).collect();
    sqlx::query(
        "INSERT INTO rebates (settlement_id, plate, user_id, amount_cents, status, created_at, resolved_at)
         SELECT $1, t.plate, t.user_id, t.amount, t.status, $6, CASE WHEN t.status = 'paid' THEN $6 END
         FROM UNNEST($2::text[], $3::uuid[], $4::bigint[], $5::text[]) AS t(plate, user_id, amount, status)",
    )
    .bind(settlement_id)
    .bind(&r_plates)
    .bind(&r_users)
    .bind(&r_amounts)
    .bind(&r_status)
    .bind(now)
    .execute(&mut *tx)
    .await?;
    Ok(())
}

/// The zone-hours due for settlement at `$1` (slots `s`): ended, on sale or with sales, and not
/// settled yet. The worker settles them; `/metrics` reports how many wait and for how long.
pub const DUE_SQL: &str = "s.end_at <= $1 AND (s.status <> 'draft' OR s.sold > 0) AND NOT EXISTS (SELECT 1 FROM settlements x WHERE x.zone = s.zone AND x.start_at = s.start_at)";

/// Zone-hours the worker settles in one transaction (and pays out in one payout).
const SETTLE_BATCH: usize = 50;

/// Settle every slot that has ended and is not settled yet (the worker's job).
pub async fn settle_due(pool: &PgPool, now: DateTime<Utc>) -> Result<usize, SettlementError> {
    let due = sqlx::query_as::<_, (String, DateTime<Utc>)>(&format!(
        "SELECT s.zone, s.start_at FROM slots s WHERE {DUE_SQL} ORDER BY s.start_at, s.zone LIMIT 500"
    ))
    .bind(now)
    .fetch_all(pool)
    .await?;
    let slots = due
        .into_iter()
        .map(|(zone, start_at)| {
            let zone = ZoneCode::parse(&zone).map_err(|e| anyhow::anyhow!(e))?;
            let start = SlotStart::from_datetime(start_at).map_err(|e| anyhow::anyhow!(e))?;
            Ok((zone, start))
        })
        .collect::<Result<Vec<_>, anyhow::Error>>()?;
    let mut n = 0;
    // The due zone-hours in batches: one transaction and one wallet payout per batch; a slot
    // another transaction holds is left for a later tick.
    for batch in slots.chunks(SETTLE_BATCH) {
        for o in settle_retrying(pool, now, batch, "worker", SlotLock::SkipLocked).await? {
            if let Some(Outcome::Settled(_)) = o {
                n += 1;
            }
        }
    }
    Ok(n)
}

/// The keys (settlement, plate) of locked rebate rows `(settlement_id, plate, amount)`, as two
/// arrays for `UNNEST`.
fn rebate_keys(rows: &[(Uuid, String, i64)]) -> (Vec<Uuid>, Vec<&str>) {
    rows.iter().map(|r| (r.0, r.1.as_str())).unzip()
}

/// Pay a newly verified plate's held rebates of the last 90 days (inside the verification's
/// transaction).
pub async fn claim_unclaimed(
    conn: &mut PgConnection,
    user_id: Uuid,
    plate: &Plate,
    now: DateTime<Utc>,
) -> Result<i64, LedgerError> {
    let rows = sqlx::query_as::<_, (Uuid, String, i64)>("SELECT settlement_id, plate, amount_cents FROM rebates WHERE plate = $1 AND status = 'unclaimed' AND created_at > $2 FOR UPDATE")
        .bind(plate.as_str())
        .bind(now - Duration::days(UNCLAIMED_DAYS))
        .fetch_all(&mut *conn)
        .await?;
    let total: i64 = rows.iter().map(|r| r.2).sum();
    if rows.is_empty() {
        return Ok(0);
    }
    if total > 0 {
        ledger::post(
            &mut *conn,
            TxKind::RebateClaimed,
            &format!("unclaimed rebates of plate {plate}"),
            Some(plate.as_str()),
            now,
            &[
                (Account::System(SystemAccount::UnclaimedRebates), -total),
                (Account::Wallet(user_id), total),
            ],
        )
        .await?;
    }
    let (settlements, plates) = rebate_keys(&rows);
    sqlx::query(
        "UPDATE rebates SET status = 'claimed', user_id = $3, resolved_at = $4
         FROM UNNEST($1::uuid[], $2::text[]) AS k(s, p) WHERE rebates.settlement_id = k.s AND rebates.plate = k.p",
    )
    .bind(&settlements)
    .bind(&plates)
    .bind(user_id)
    .bind(now)
    .execute(&mut *conn)
    .await?;
    Ok(total)
}

/// Unclaimed rebates older than 90 days (at `now`) revert to the city.
pub async fn expire_unclaimed(pool: &PgPool, now: DateTime<Utc>) -> Result<i64, LedgerError> {
    let mut tx = pool.begin().await?;
    let rows = sqlx::query_as::<_, (Uuid, String, i64)>("SELECT settlement_id, plate, amount_cents FROM rebates WHERE status = 'unclaimed' AND created_at <= $1 FOR UPDATE SKIP LOCKED").bind(now - Duration::days(UNCLAIMED_DAYS)).fetch_all(&mut *tx).await?;
    if rows.is_empty() {
        return Ok(0);
    }
    let total: i64 = rows.iter().map(|r| r.2).sum();
    if total > 0 {
        ledger::post(
            &mut tx,
            TxKind::RebateExpired,
            "unclaimed rebates past 90 days revert to the city",
            None,
            now,
            &[
                (Account::System(SystemAccount::UnclaimedRebates), -total),
                (Account::System(SystemAccount::CityRevenue), total),
            ],
        )
        .await?;
    }
    let (settlements, plates) = rebate_keys(&rows);
    sqlx::query(
        "UPDATE rebates SET status = 'expired', resolved_at = $3
         FROM UNNEST($1::uuid[], $2::text[]) AS k(s, p) WHERE rebates.settlement_id = k.s AND rebates.plate = k.p",
    )
    .bind(&settlements)
    .bind(&plates)
    .bind(now)
        .execute(&mut *tx)
        .await?;
    tx.commit().await?;
    Ok(total)
}

/// The settlements of the zone-hours starting in `[from, to)`, of `zone` (None: every zone).
pub async fn list(
    pool: &PgPool,
    from: DateTime<Utc>,
    to: DateTime<Utc>,
    zone: Option<&str>,
) -> Result<Vec<Settlement>, sqlx::Error> {
    sqlx::query_as::<_, Settlement>("SELECT * FROM settlements WHERE start_at >= $1 AND start_at < $2 AND ($3::text IS NULL OR zone = $3) ORDER BY start_at, zone").bind(from).bind(to).bind(zone).fetch_all(pool).await
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::RebateStatus;
    use proptest::prelude::*;

    #[test]
    fn split_by_largest_remainder() {
        assert_eq!(split_equal(10, 3), vec![4, 3, 3]);
        assert_eq!(split_equal(2, 5), vec![1, 1, 0, 0, 0]);
        assert_eq!(split_equal(0, 2), vec![0, 0]);
        assert!(split_equal(7, 0).is_empty());
        assert_eq!(city_part(1000, 0.1), 100);
        assert_eq!(city_part(999, 0.1), 99);
        assert_eq!(city_part(12345, 0.0), 0);
        assert_eq!(city_part(12345, 1.0), 12345);
    }

    #[test]
    fn revenue_split_notes_and_shares() {
        let s = split_revenue(1000, 0.1, 3);
        assert_eq!((s.city, s.pool, s.shares), (100, 900, vec![300, 300, 300]));
        let s = split_revenue(1000, 0.1, 0);
        assert_eq!((s.city, s.pool, s.shares.len()), (1000, 0, 0));
        assert!(s.note.starts_with("no non-entitled vehicles"));
        let s = split_revenue(0, 0.1, 2);
        assert_eq!((s.city, s.pool, s.shares), (0, 0, vec![0, 0]));
        assert_eq!(s.note, "no passes were sold for this zone-hour");
    }

    #[test]
    fn a_note_says_when_the_discounts_exceed_the_city_part() {
        assert_eq!(discount_note(100, 100), None);
        assert_eq!(discount_note(100, 0), None);
        let n = discount_note(0, 250).unwrap();
        assert!(
            n.contains("(250 cents) exceed the city's part (0 cents)"),
            "{n}"
        );
    }

    #[test]
    fn rebates_of_verified_plates_are_paid_others_wait() {
        let u = Uuid::new_v4();
        let plates = vec!["AAA1".to_string(), "BBB2".to_string(), "CCC3".to_string()];
        let owners = HashMap::from([("BBB2".to_string(), u), ("CCC3".to_string(), u)]);
        let r = assign_rebates(&plates, &[2, 1, 0], &owners);
        assert_eq!((r.paid, r.unclaimed), (1, 2));
        assert_eq!(r.credits, vec![(u, 1)]);
        let status: Vec<_> = r.rows.iter().map(|r| (r.user_id, r.status)).collect();
        assert_eq!(
            status,
            vec![
                (None, RebateStatus::Unclaimed),
                (Some(u), RebateStatus::Paid),
                (Some(u), RebateStatus::Paid)
            ]
        );
    }

    proptest! {
        #[test]
        fn split_sums_exactly_and_shares_differ_by_at_most_one_cent(revenue in 0i64..10_000_000_000, share in 0.0f64..=1.0, n in 1usize..5000) {
            let city = city_part(revenue, share);
            prop_assert!(city >= 0 && city <= revenue);
            let pool = revenue - city;
            let parts = split_equal(pool, n);
            prop_assert_eq!(parts.len(), n);
            prop_assert_eq!(parts.iter().sum::<i64>() + city, revenue);
            let (mn, mx) = (parts.iter().min().unwrap(), parts.iter().max().unwrap());
            prop_assert!(mx - mn <= 1);
            prop_assert!(*mn >= 0);
        }
    }
}
