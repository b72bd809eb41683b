//! Payout reports for finance (JSON and spreadsheet-safe CSV) and drivers' rebate statements.

use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use sqlx::PgPool;

use crate::domain::settlement::{self, Settlement};
use crate::infra::city_clock::CityTz;

/// The failures of a report: no refusal of its own, only the database's or a step of another
/// concept's (carried whole).
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error(transparent)]
    Db(#[from] sqlx::Error),
    #[error(transparent)]
    Internal(#[from] anyhow::Error),
}

#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema)]
pub struct PayoutTotals {
    pub revenue_cents: i64,
    pub passes: i64,
    pub city_cents: i64,
    pub pool_cents: i64,
    pub non_entitled_vehicles: i64,
    pub paid_cents: i64,
    pub unclaimed_cents: i64,
    /// Low-income discounts funded by the city's part.
    pub discount_cents: i64,
    pub discounted_passes: i64,
    /// The city's part less the discounts it funded (negative when the discounts exceed it).
    pub city_net_cents: i64,
}

/// What the ledger says about the same settlements, for reconciliation.
#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema)]
pub struct LedgerCheck {
    /// Sum of the rebate-pool transfers of these settlements.
    pub pool_transfers_cents: i64,
    /// What these settlements' rebate transactions owe the verified owners' wallets (their
    /// credits to `rebates_payable`; wallet credits, for settlements made before payouts).
    pub wallet_rebates_cents: i64,
    /// Sum of unclaimed-rebate credits of these settlements.
    pub unclaimed_credits_cents: i64,
    /// Sum of the city's discount-funding transfers of these settlements.
    pub discount_transfers_cents: i64,
    /// What the wallet payouts of these settlements credited to wallets, and what all the
    /// settlements they paid (these, and any settled in the same batch) owed: equal when the
    /// payouts paid exactly what was owed.
    pub wallet_payouts_cents: i64,
    pub payouts_owed_cents: i64,
    pub reconciles: bool,
}

#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema)]
pub struct PayoutReport {
    pub from: DateTime<Utc>,
    pub to: DateTime<Utc>,
    pub zone: Option<String>,
    pub rows: Vec<Settlement>,
    pub totals: PayoutTotals,
    pub ledger: LedgerCheck,
    /// Passes and revenue of the rows' zone-hours per level (1 = standard, 2 = express).
    pub levels: Vec<crate::domain::tiers::LevelLine>,
}

/// The settlements of `[from, to)` (of one zone, if given) with their totals, the ledger's view of
/// them, and their passes per level.
pub async fn payout_report(
    db: &PgPool,
    from: DateTime<Utc>,
    to: DateTime<Utc>,
    zone: Option<&str>,
) -> Result<PayoutReport, ReportError> {
    let rows = settlement::list(db, from, to, zone).await?;
    let totals = PayoutTotals {
        revenue_cents: rows.iter().map(|r| r.revenue_cents).sum(),
        passes: rows.iter().map(|r| r.passes as i64).sum(),
        city_cents: rows.iter().map(|r| r.city_cents).sum(),
        pool_cents: rows.iter().map(|r| r.pool_cents).sum(),
        non_entitled_vehicles: rows.iter().map(|r| r.non_entitled_vehicles as i64).sum(),
        paid_cents: rows.iter().map(|r| r.paid_cents).sum(),
        unclaimed_cents: rows.iter().map(|r| r.unclaimed_cents).sum(),
        discount_cents: rows.iter().map(|r| r.discount_cents).sum(),
        discounted_passes: rows.iter().map(|r| r.discounted_passes as i64).sum(),
        city_net_cents: rows.iter().map(|r| r.city_cents - r.discount_cents).sum(),
    };
    let ids: Vec<String> = rows.iter().map(|r| r.id.to_string()).collect();
    let (pool, wallets, unclaimed, discounts) = sqlx::query_as::<_, (i64, i64, i64, i64)>(
        "SELECT
           COALESCE(SUM(e.amount_cents) FILTER (WHERE t.kind = 'settlement_pool' AND a.kind = 'rebate_pool'), 0)::bigint AS pool,
           COALESCE(SUM(e.amount_cents) FILTER (WHERE (t.kind = 'settlement_rebates' AND a.kind = 'rebates_payable')
                                                  OR (t.kind = 'rebate' AND a.kind = 'driver_wallet')), 0)::bigint AS wallets,
           COALESCE(SUM(e.amount_cents) FILTER (WHERE t.kind IN ('settlement_rebates', 'rebate') AND a.kind = 'unclaimed_rebates'), 0)::bigint AS unclaimed,
           COALESCE(SUM(e.amount_cents) FILTER (WHERE t.kind = 'settlement_discount' AND a.kind = 'city_revenue'), 0)::bigint AS discounts
         FROM ledger_transactions t JOIN ledger_entries e ON e.transaction_id = t.id JOIN accounts a ON a.id = e.account_id
         WHERE t.reference = ANY($1)",
    )
    .bind(&ids)
    .fetch_one(db)
    .await?;
    // The payouts (a settlement made before payouts names none: its wallet credits are above).
    let payouts: Vec<uuid::Uuid> = rows.iter().filter_map(|r| r.payout_transaction).collect();
    let (wallet_payouts, payouts_owed) = sqlx::query_as::<_, (i64, i64)>(
        "SELECT
           (SELECT COALESCE(SUM(e.amount_cents), 0)::bigint FROM ledger_entries e JOIN accounts a ON a.id = e.account_id
             WHERE e.transaction_id = ANY($1) AND a.kind = 'driver_wallet'),
           (SELECT COALESCE(SUM(s.paid_cents), 0)::bigint FROM settlements s WHERE s.payout_transaction = ANY($1))",
    )
    .bind(&payouts)
    .fetch_one(db)
    .await?;
    let levels = crate::domain::tiers::passes_by_level(db, &ids)
        .await
        .map_err(anyhow::Error::from)?;
    let reconciles = pool == totals.pool_cents
        && wallets == totals.paid_cents
        && unclaimed == totals.unclaimed_cents
        && discounts == totals.discount_cents
        && wallet_payouts == payouts_owed
        && totals.city_cents + totals.pool_cents == totals.revenue_cents;
    Ok(PayoutReport {
        from,
        to,
        zone: zone.map(str::to_string),
        rows,
        totals,
        ledger: LedgerCheck {
            pool_transfers_cents: pool,
            wallet_rebates_cents: wallets,
            unclaimed_credits_cents: unclaimed,
            discount_transfers_cents: discounts,
            wallet_payouts_cents: wallet_payouts,
            payouts_owed_cents: payouts_owed,
            reconciles,
        },
        levels,
    })
}

/// Neutralize a text cell a spreadsheet would evaluate (= + - @ tab CR at the start).
pub fn csv_safe_text(s: &str) -> String {
    match s.chars().next() {
        Some('=' | '+' | '-' | '@' | '\t' | '\r') => format!("'{s}"),
        _ => s.to_string(),
    }
}

fn cents(c: i64) -> String {
    let sign = if c < 0 { "-" } else { "" };
    format!(
        "{sign}{}.{:02}",
        c.unsigned_abs() / 100,
        c.unsigned_abs() % 100
    )
}

/// The payout CSV's columns (see [`to_csv`]).
const PAYOUT_COLUMNS: [&str; 19] = [
    "zone",
    "hour_start_utc",
    "revenue_usd",
    "passes",
    "city_share",
    "city_part_usd",
    "rebate_pool_usd",
    "non_entitled_vehicles",
    "rebate_per_vehicle_min_usd",
    "rebate_per_vehicle_max_usd",
    "paid_usd",
    "unclaimed_usd",
    "note",
    "express_passes",
    "express_revenue_usd",
    "low_income_discount_usd",
    "discounted_passes",
    "city_net_usd",
    // Added last, so that the columns before keep their places.
    "hour_start_local",
];

/// The report as CSV: one row per zone-hour and a TOTAL row. Text cells are neutralized;
/// numbers are written as plain numbers (dollars with two decimals, counts as integers). The
/// express, low-income and local-time columns come after the note, so that the earlier columns
/// keep their positions. Each hour is given as its UTC instant and as the city's local time with
/// the zone's abbreviation.
pub fn to_csv(r: &PayoutReport, tz: &CityTz) -> String {
    let mut w = csv::Writer::from_writer(Vec::new());
    let _ = w.write_record(PAYOUT_COLUMNS);
    // The express tier (level 2) of each zone-hour, from the report's `levels`.
    let express = |zone: &str, start: DateTime<Utc>| {
        r.levels
            .iter()
            .filter(|l| l.level == 2 && l.zone == zone && l.start == start)
            .fold((0, 0), |(n, c), l| (n + l.passes, c + l.revenue_cents))
    };
    let (mut express_passes, mut express_cents) = (0, 0);
    for s in &r.rows {
        let (xp, xc) = express(&s.zone, s.start);
        express_passes += xp;
        express_cents += xc;
        let _ = w.write_record([
            csv_safe_text(&s.zone),
            s.start.to_rfc3339(),
            cents(s.revenue_cents),
            s.passes.to_string(),
            format!("{}", s.city_share),
            cents(s.city_cents),
            cents(s.pool_cents),
            s.non_entitled_vehicles.to_string(),
            cents(s.rebate_min_cents),
            cents(s.rebate_max_cents),
            cents(s.paid_cents),
            cents(s.unclaimed_cents),
            csv_safe_text(&s.note),
            xp.to_string(),
            cents(xc),
            cents(s.discount_cents),
            s.discounted_passes.to_string(),
            cents(s.city_cents - s.discount_cents),
            tz.minute(s.start),
        ]);
    }
    let _ = w.write_record(total_row(r, express_passes, express_cents));
    String::from_utf8(w.into_inner().unwrap_or_default()).unwrap_or_default()
}

/// The CSV's TOTAL row, with the express passes and revenue [cents] summed over the rows.
fn total_row(r: &PayoutReport, express_passes: i64, express_cents: i64) -> [String; 19] {
    let t = &r.totals;
    [
        "TOTAL".to_string(),
        String::new(),
        cents(t.revenue_cents),
        t.passes.to_string(),
        String::new(),
        cents(t.city_cents),
        cents(t.pool_cents),
        t.non_entitled_vehicles.to_string(),
        String::new(),
        String::new(),
        cents(t.paid_cents),
        cents(t.unclaimed_cents),
        if r.ledger.reconciles {
            "reconciles with the ledger".into()
        } else {
            "DOES NOT reconcile with the ledger".into()
        },
        express_passes.to_string(),
        cents(express_cents),
        cents(t.discount_cents),
        t.discounted_passes.to_string(),
        cents(t.city_net_cents),
        String::new(),
    ]
}

/// One rebate of a driver, with the figures of its zone-hour that prove it: revenue x (1 -
/// city share) = pool, split by the rule among the non-entitled vehicles.
#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema, sqlx::FromRow)]
pub struct RebateLine {
    pub zone: String,
    #[sqlx(rename = "start_at")]
    pub start: DateTime<Utc>,
    pub plate: String,
    pub amount_cents: i64,
    pub status: crate::domain::RebateStatus,
    pub settlement_id: uuid::Uuid,
    /// The zone-hour's revenue at list price [cents].
    pub revenue_cents: i64,
    pub city_share: f64,
    pub city_cents: i64,
    /// Low-income discounts of the zone-hour, funded by the city's part (not by the pool).
    pub discount_cents: i64,
    pub pool_cents: i64,
    pub non_entitled_vehicles: i32,
    /// How the pool was split (the settlement's note).
    pub split_rule: String,
}

/// A driver's rebates, newest first (its only failure is the database's).
pub async fn rebates_of(
    pool: &PgPool,
    user_id: uuid::Uuid,
) -> Result<Vec<RebateLine>, sqlx::Error> {
    sqlx::query_as::<_, RebateLine>("SELECT s.zone, s.start_at, r.plate, r.amount_cents, r.status, s.id AS settlement_id, s.revenue_cents, s.city_share, s.city_cents,
              s.discount_cents, s.pool_cents, s.non_entitled_vehicles, s.note AS split_rule
         FROM rebates r JOIN settlements s ON s.id = r.settlement_id WHERE r.user_id = $1 ORDER BY s.start_at DESC, r.plate LIMIT 1000")
        .bind(user_id)
        .fetch_all(pool)
        .await
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn formula_cells_are_neutralized_and_numbers_stay_numbers() {
        assert_eq!(csv_safe_text("=HYPERLINK(\"x\")"), "'=HYPERLINK(\"x\")");
        assert_eq!(csv_safe_text("+1"), "'+1");
        assert_eq!(csv_safe_text("@SUM"), "'@SUM");
        assert_eq!(csv_safe_text("\tx"), "'\tx");
        assert_eq!(csv_safe_text("Z1"), "Z1");
        assert_eq!(cents(-5), "-0.05");
        assert_eq!(cents(123456), "1234.56");
    }

    proptest! {
        #[test]
        fn csv_text_cells_never_start_with_a_formula_character(s in ".{0,30}") {
            let out = csv_safe_text(&s);
            prop_assert!(!matches!(out.chars().next(), Some('=' | '+' | '-' | '@' | '\t' | '\r')));
        }
    }
}
