//! Monthly statements of a driver's wallet (JSON, CSV and the page `/wallet/statements/{month}`).
//!
//! A statement covers one calendar month of the city ([`month_bounds`], the only place that says
//! where a month begins and ends: local midnights of `PP_CITY_TZ`). It lists every wallet entry of the month with the
//! running balance, and totals them by kind: top-ups, passes bought (list price, low-income
//! discounts, paid), refunds, rebates, other. It proves itself twice: opening + the month's
//! entries = closing, where opening and closing are sums of the wallet's ledger entries before
//! the month's bounds; and the pass, refund and rebate records of the month (passes, rebates)
//! agree with the ledger entries they justify, to the cent.

use chrono::{DateTime, Datelike, NaiveDate, Utc};
use serde::{Deserialize, Serialize};
use sqlx::{PgConnection, PgPool};
use uuid::Uuid;

use crate::domain::reports::csv_safe_text;
use crate::domain::FieldError;
use crate::infra::city_clock::CityTz;

/// A calendar month, `YYYY-MM`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub struct Month {
    pub year: i32,
    pub month: u32,
}

impl Month {
    pub fn parse(raw: &str) -> Result<Month, String> {
        let err = || format!("a month is YYYY-MM, e.g. 2026-12 (got {raw:?})");
        let b = raw.as_bytes();
        if b.len() != 7 || b[4] != b'-' || !raw[..4].bytes().all(|c| c.is_ascii_digit()) {
            return Err(err());
        }
        let year: i32 = raw[..4].parse().map_err(|_| err())?;
        let month: u32 = raw[5..].parse().map_err(|_| err())?;
        if !(2000..=2999).contains(&year)
            || !(1..=12).contains(&month)
            || !raw[5..].bytes().all(|c| c.is_ascii_digit())
        {
            return Err(err());
        }
        Ok(Month { year, month })
    }

    /// The month whose [`month_bounds`] contain an instant (so that a time zone put into
    /// `month_bounds` is followed here too).
    pub fn of(tz: &CityTz, t: DateTime<Utc>) -> Month {
        let m = Month {
            year: t.year(),
            month: t.month(),
        };
        let (from, to) = month_bounds(tz, m);
        if t < from {
            m.prev()
        } else if t >= to {
            m.next()
        } else {
            m
        }
    }

    pub fn next(self) -> Month {
        if self.month == 12 {
            Month {
                year: self.year + 1,
                month: 1,
            }
        } else {
            Month {
                year: self.year,
                month: self.month + 1,
            }
        }
    }

    pub fn prev(self) -> Month {
        if self.month == 1 {
            Month {
                year: self.year - 1,
                month: 12,
            }
        } else {
            Month {
                year: self.year,
                month: self.month - 1,
            }
        }
    }
}

impl std::fmt::Display for Month {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:04}-{:02}", self.year, self.month)
    }
}

/// Where a month begins (inclusive) and ends (exclusive): the city's local midnights
/// (`PP_CITY_TZ`) of its first day and of the next month's. The one function that decides it.
pub fn month_bounds(tz: &CityTz, m: Month) -> (DateTime<Utc>, DateTime<Utc>) {
    let first = |m: Month| {
        tz.day_start(
            NaiveDate::from_ymd_opt(m.year, m.month, 1).expect("a parsed month has a first day"),
        )
    };
    (first(m), first(m.next()))
}

/// One wallet entry of the month.
#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema, sqlx::FromRow)]
pub struct StatementLine {
    pub at: DateTime<Utc>,
    pub transaction_id: Uuid,
    pub kind: String,
    pub memo: String,
    pub amount_cents: i64,
    /// The wallet's balance after this entry.
    #[sqlx(default)]
    pub balance_cents: i64,
}

/// What the records of the month (passes, refunds, rebates) say, beside the ledger.
#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema)]
pub struct StatementRecords {
    /// Passes bought in the month: their price paid, by the pass records.
    pub passes_paid_cents: i64,
    /// Passes refunded in the month: what was paid for them.
    pub refunded_cents: i64,
    /// Rebates paid or claimed in the month, by the rebate records.
    pub rebates_cents: i64,
    /// Each of the three equals the ledger's entries of its kind, and opening + entries = closing.
    pub reconciles: bool,
}

#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema)]
pub struct Statement {
    /// `YYYY-MM`.
    pub month: String,
    pub from: DateTime<Utc>,
    /// Exclusive.
    pub to: DateTime<Utc>,
    pub opening_balance_cents: i64,
    pub top_ups_cents: i64,
    pub top_ups: i64,
    /// Passes bought in the month.
    pub passes_bought: i64,
    /// Their list price (the slots' prices).
    pub passes_list_price_cents: i64,
    /// Low-income discounts on them (funded by the city, never by other drivers' rebates).
    pub discounts_cents: i64,
    /// What was paid for them (list price - discounts), debited from the wallet.
    pub passes_paid_cents: i64,
    pub refunds_cents: i64,
    pub refunds: i64,
    pub rebates_cents: i64,
    pub rebates: i64,
    /// Entries of any other kind (none today; kept so the statement always adds up).
    pub other_cents: i64,
    pub closing_balance_cents: i64,
    pub lines: Vec<StatementLine>,
    pub records: StatementRecords,
}

fn is_rebate(kind: &str) -> bool {
    matches!(kind, "rebate" | "rebate_claimed")
}

/// The sum of the wallet's ledger entries posted before `t`.
async fn balance_before(
    conn: &mut PgConnection,
    user_id: Uuid,
    t: DateTime<Utc>,
) -> Result<i64, sqlx::Error> {
    sqlx::query_scalar(
        "SELECT COALESCE(SUM(e.amount_cents), 0)::bigint FROM ledger_entries e JOIN accounts a ON a.id = e.account_id
         JOIN ledger_transactions t ON t.id = e.transaction_id
         WHERE a.user_id = $1 AND a.kind = 'driver_wallet' AND t.created_at < $2",
    )
    .bind(user_id)
    .bind(t)
    .fetch_one(&mut *conn)
    .await
}

/// Passes bought in the month, from the pass records.
#[derive(sqlx::FromRow)]
struct Bought {
    n: i64,
    list: i64,
    discount: i64,
    paid: i64,
}

/// The month's wallet entries in order, each with the running balance from `opening`.
async fn lines_of(
    conn: &mut PgConnection,
    user_id: Uuid,
    (from, to): (DateTime<Utc>, DateTime<Utc>),
    opening: i64,
) -> Result<Vec<StatementLine>, sqlx::Error> {
    let mut lines = sqlx::query_as::<_, StatementLine>(
        "SELECT t.created_at AS at, t.id AS transaction_id, t.kind, t.memo, e.amount_cents
         FROM ledger_entries e JOIN accounts a ON a.id = e.account_id JOIN ledger_transactions t ON t.id = e.transaction_id
         WHERE a.user_id = $1 AND a.kind = 'driver_wallet' AND t.created_at >= $2 AND t.created_at < $3
         ORDER BY t.created_at, e.id",
    )
    .bind(user_id)
    .bind(from)
    .bind(to)
    .fetch_all(&mut *conn)
    .await?;
    let mut running = opening;
    for l in &mut lines {
        running += l.amount_cents;
        l.balance_cents = running;
    }
    Ok(lines)
}

/// What the month's records say: passes bought, refunded [cents], rebates paid or claimed [cents].
async fn records_of(
    conn: &mut PgConnection,
    user_id: Uuid,
    (from, to): (DateTime<Utc>, DateTime<Utc>),
) -> Result<(Bought, i64, i64), sqlx::Error> {
    let bought = sqlx::query_as::<_, Bought>(
        "SELECT count(*)::bigint AS n, COALESCE(SUM(p.price_cents + p.discount_cents), 0)::bigint AS list,
                COALESCE(SUM(p.discount_cents), 0)::bigint AS discount, COALESCE(SUM(p.price_cents), 0)::bigint AS paid
         FROM passes p JOIN ledger_transactions t ON t.id = p.purchase_transaction
         WHERE p.user_id = $1 AND t.created_at >= $2 AND t.created_at < $3",
    )
    .bind(user_id)
    .bind(from)
    .bind(to)
    .fetch_one(&mut *conn)
    .await?;
    let refunded: i64 = sqlx::query_scalar(
        "SELECT COALESCE(SUM(p.price_cents), 0)::bigint FROM passes p JOIN ledger_transactions t ON t.id = p.refund_transaction
         WHERE p.user_id = $1 AND t.created_at >= $2 AND t.created_at < $3",
    )
    .bind(user_id)
    .bind(from)
    .bind(to)
    .fetch_one(&mut *conn)
    .await?;
    let rebated: i64 = sqlx::query_scalar(
        "SELECT COALESCE(SUM(amount_cents), 0)::bigint FROM rebates
         WHERE user_id = $1 AND status IN ('paid', 'claimed') AND resolved_at >= $2 AND resolved_at < $3",
    )
    .bind(user_id)
    .bind(from)
    .bind(to)
    .fetch_one(&mut *conn)
    .await?;
    Ok((bought, refunded, rebated))
}

/// The statement of one driver's month (read in one repeatable-read snapshot), the month's
/// bounds in the city's time zone `tz`. Its only failure is the database's.
pub async fn statement(
    pool: &PgPool,
    tz: &CityTz,
    user_id: Uuid,
    month: Month,
) -> Result<Statement, sqlx::Error> {
    let (from, to) = month_bounds(tz, month);
    let mut tx = pool.begin().await?;
    sqlx::query("SET TRANSACTION ISOLATION LEVEL REPEATABLE READ READ ONLY")
        .execute(&mut *tx)
        .await?;
    let opening = balance_before(&mut tx, user_id, from).await?;
    let closing_ledger = balance_before(&mut tx, user_id, to).await?;
    let lines = lines_of(&mut tx, user_id, (from, to), opening).await?;
    let (bought, refunded, rebated) = records_of(&mut tx, user_id, (from, to)).await?;
    tx.commit().await?;
    let sum_of = |pred: &dyn Fn(&str) -> bool| -> (i64, i64) {
        let ls: Vec<&StatementLine> = lines.iter().filter(|l| pred(&l.kind)).collect();
        (ls.iter().map(|l| l.amount_cents).sum(), ls.len() as i64)
    };
    let (top_ups_cents, top_ups) = sum_of(&|k| k == "top_up");
    let (purchases_cents, _) = sum_of(&|k| k == "purchase");
    let (refunds_cents, refunds) = sum_of(&|k| k == "refund");
    let (rebates_cents, rebates) = sum_of(&|k| is_rebate(k));
    let (other_cents, _) =
        sum_of(&|k| !matches!(k, "top_up" | "purchase" | "refund") && !is_rebate(k));
    let closing = opening + lines.iter().map(|l| l.amount_cents).sum::<i64>();
    let reconciles = closing == closing_ledger
        && bought.paid == -purchases_cents
        && refunded == refunds_cents
        && rebated == rebates_cents;
    Ok(Statement {
        month: month.to_string(),
        from,
        to,
        opening_balance_cents: opening,
        top_ups_cents,
        top_ups,
        passes_bought: bought.n,
        passes_list_price_cents: bought.list,
        discounts_cents: bought.discount,
        passes_paid_cents: -purchases_cents,
        refunds_cents,
        refunds,
        rebates_cents,
        rebates,
        other_cents,
        closing_balance_cents: closing_ledger,
        lines,
        records: StatementRecords {
            passes_paid_cents: bought.paid,
            refunded_cents: refunded,
            rebates_cents: rebated,
            reconciles,
        },
    })
}

fn dollars(c: i64) -> String {
    let sign = if c < 0 { "-" } else { "" };
    format!(
        "{sign}{}.{:02}",
        c.unsigned_abs() / 100,
        c.unsigned_abs() % 100
    )
}

/// The statement as CSV: one row per wallet entry (`entry`), then one row per total (`total`,
/// named in the `kind` column). Text cells are neutralized for spreadsheets; amounts are dollars
/// with two decimals.
pub fn to_csv(s: &Statement) -> String {
    let mut w = csv::Writer::from_writer(Vec::new());
    let _ = w.write_record([
        "row",
        "at_utc",
        "kind",
        "memo",
        "amount_usd",
        "balance_usd",
        "transaction_id",
    ]);
    for l in &s.lines {
        let _ = w.write_record([
            "entry".to_string(),
            l.at.to_rfc3339(),
            l.kind.clone(),
            csv_safe_text(&l.memo),
            dollars(l.amount_cents),
            dollars(l.balance_cents),
            l.transaction_id.to_string(),
        ]);
    }
    let totals: [(&str, i64, Option<i64>); 11] = [
        ("opening_balance", s.opening_balance_cents, None),
        ("top_ups", s.top_ups_cents, Some(s.top_ups)),
        (
            "passes_list_price",
            s.passes_list_price_cents,
            Some(s.passes_bought),
        ),
        ("low_income_discounts", s.discounts_cents, None),
        ("passes_paid", -s.passes_paid_cents, Some(s.passes_bought)),
        ("refunds", s.refunds_cents, Some(s.refunds)),
        ("rebates", s.rebates_cents, Some(s.rebates)),
        ("other", s.other_cents, None),
        ("closing_balance", s.closing_balance_cents, None),
        ("reconciles", i64::from(s.records.reconciles), None::<i64>),
        ("lines", s.lines.len() as i64, None),
    ];
    for (name, amount, n) in totals {
        let amount = match name {
            "reconciles" => if s.records.reconciles { "yes" } else { "NO" }.to_string(),
            "lines" => amount.to_string(),
            _ => dollars(amount),
        };
        let _ = w.write_record([
            "total".to_string(),
            String::new(),
            name.to_string(),
            n.map(|n| format!("{n} items")).unwrap_or_default(),
            amount,
            String::new(),
            String::new(),
        ]);
    }
    String::from_utf8(w.into_inner().unwrap_or_default()).unwrap_or_default()
}

/// Parse the month of a path (a 404 names what is wrong: there is no such statement).
pub fn parse_month_path(raw: &str) -> Result<Month, FieldError> {
    Month::parse(raw.trim()).map_err(|e| FieldError::new("month", e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn months_parse_strictly_and_bound_calendar_months() {
        for bad in [
            "2026-13",
            "2026-00",
            "26-12",
            "2026-1",
            "2026/12",
            "2026-12-01",
            "",
            "abcd-ef",
            "2026-+1",
        ] {
            assert!(Month::parse(bad).is_err(), "{bad}");
        }
        let m = Month::parse("2026-12").unwrap();
        assert_eq!(m.to_string(), "2026-12");
        let utc = CityTz::parse("UTC").unwrap();
        let (from, to) = month_bounds(&utc, m);
        assert_eq!(from.to_rfc3339(), "2026-12-01T00:00:00+00:00");
        assert_eq!(to.to_rfc3339(), "2027-01-01T00:00:00+00:00");
        let (from, to) = month_bounds(&utc, Month::parse("2028-02").unwrap());
        assert_eq!((to - from).num_days(), 29);
        assert_eq!(
            Month::of(&utc, to - chrono::Duration::seconds(1)).to_string(),
            "2028-02"
        );
        assert_eq!(Month::of(&utc, to).to_string(), "2028-03");
        // New York: local midnights (EST in winter, EDT from March's second Sunday).
        let ny = CityTz::parse("America/New_York").unwrap();
        let (from, to) = month_bounds(&ny, Month::parse("2027-03").unwrap());
        assert_eq!(from.to_rfc3339(), "2027-03-01T05:00:00+00:00");
        assert_eq!(to.to_rfc3339(), "2027-04-01T04:00:00+00:00");
        assert_eq!(
            Month::of(&ny, to - chrono::Duration::seconds(1)).to_string(),
            "2027-03"
        );
        assert_eq!(m.prev().to_string(), "2026-11");
        assert_eq!(Month::parse("2027-01").unwrap().prev(), m);
    }
}
