//! Driver pages: the monthly wallet statement (`/wallet/statements/{month}`), and the rows the
//! wallet page shows for rebates (with the figures that prove them) and statement links.

use askama::Template;
use axum::extract::{Path, State};

use super::driver::{stamp, when};
use super::page::{money, render, DriverPage, Layout, PageError, PageResult};
use crate::api::error::AppError;
use crate::domain::reports::RebateLine;
use crate::domain::statements::{self, Month};
use crate::state::AppState;

/// A rebate line of the wallet page: the share and the zone-hour's figures behind it.
pub struct RebateRow {
    pub zone_hour: String,
    pub plate: String,
    pub amount: String,
    pub status: String,
    pub revenue: String,
    pub city: String,
    pub discount: String,
    pub pool: String,
    pub vehicles: i32,
    pub rule: String,
}

pub fn rebate_rows(
    tz: &crate::infra::city_clock::CityTz,
    lines: Vec<RebateLine>,
) -> Vec<RebateRow> {
    lines
        .into_iter()
        .map(|r| RebateRow {
            zone_hour: format!("{} {}", r.zone, when(tz, r.start)),
            plate: r.plate,
            amount: money(r.amount_cents),
            status: r.status.to_string(),
            revenue: money(r.revenue_cents),
            city: format!("{} ({:.0} %)", money(r.city_cents), r.city_share * 100.0),
            discount: money(r.discount_cents),
            pool: money(r.pool_cents),
            vehicles: r.non_entitled_vehicles,
            rule: r.split_rule,
        })
        .collect()
}

/// Statement links of the wallet page: this month and the months of the given entries, newest
/// first, as (month, label).
pub fn statement_months(
    tz: &crate::infra::city_clock::CityTz,
    now: chrono::DateTime<chrono::Utc>,
    entries: impl Iterator<Item = chrono::DateTime<chrono::Utc>>,
) -> Vec<String> {
    let mut months: Vec<Month> = entries.map(|t| Month::of(tz, t)).collect();
    months.push(Month::of(tz, now));
    months.sort();
    months.dedup();
    months.reverse();
    months.into_iter().map(|m| m.to_string()).collect()
}

pub struct LineRow {
    pub at: String,
    pub kind: String,
    pub memo: String,
    pub amount: String,
    pub balance: String,
    pub credit: bool,
}

#[derive(Template)]
#[template(path = "statement.html")]
struct StatementPage {
    l: Layout,
    month: String,
    prev: String,
    next: String,
    totals: Vec<(String, String, String)>,
    lines: Vec<LineRow>,
    reconciles: bool,
    records: String,
}

pub async fn show(
    State(state): State<AppState>,
    DriverPage(u): DriverPage,
    Path(month): Path<String>,
) -> PageResult {
    let m =
        Month::parse(month.trim()).map_err(|_| PageError::not_found("statement").for_user(&u))?;
    let s = statements::statement(&state.pool, &state.config.city_tz, u.id, m)
        .await
        .map_err(AppError::from)?;
    let n = |k: i64| format!("{k}");
    let totals = vec![
        (
            "Opening balance".into(),
            money(s.opening_balance_cents),
            String::new(),
        ),
        ("Top-ups".into(), money(s.top_ups_cents), n(s.top_ups)),
        (
            "Passes at list price".into(),
            money(s.passes_list_price_cents),
            n(s.passes_bought),
        ),
        (
            "Low-income discounts".into(),
            money(s.discounts_cents),
            String::new(),
        ),
        (
            "Passes paid".into(),
            money(-s.passes_paid_cents),
            n(s.passes_bought),
        ),
        ("Refunds".into(), money(s.refunds_cents), n(s.refunds)),
        ("Rebates".into(), money(s.rebates_cents), n(s.rebates)),
        (
            "Closing balance".into(),
            money(s.closing_balance_cents),
            String::new(),
        ),
    ];
    let lines = s
        .lines
        .iter()
        .map(|l| LineRow {
            at: stamp(&state.config.city_tz, l.at),
            kind: l.kind.replace('_', " "),
            memo: l.memo.clone(),
            amount: if l.amount_cents > 0 {
                format!("+{}", money(l.amount_cents))
            } else {
                money(l.amount_cents)
            },
            balance: money(l.balance_cents),
            credit: l.amount_cents > 0,
        })
        .collect();
    render(&StatementPage {
        l: Layout::new(Some(&u), "wallet"),
        month: s.month.clone(),
        prev: m.prev().to_string(),
        next: m.next().to_string(),
        totals,
        lines,
        reconciles: s.records.reconciles,
        records: format!(
            "pass records {}, refund records {}, rebate records {}",
            money(s.records.passes_paid_cents),
            money(s.records.refunded_cents),
            money(s.records.rebates_cents)
        ),
    })
}
