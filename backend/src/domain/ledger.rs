//! The append-only double-entry ledger (after TigerBeetle's accounts / transfers).
//!
//! * Every transaction is a set of signed entries that sums to zero; the code refuses an
//!   unbalanced one and the database checks it again at commit (a deferred constraint trigger).
//! * Entries and transactions are never updated or deleted (database triggers); a correction is a
//!   new transaction.
//! * A driver wallet's cached `balance` is updated in the same database transaction as its
//!   entries and may never go negative (a CHECK): that is the overdraft guard. System accounts
//!   (city revenue, rebate pool, payments clearing, unclaimed rebates) are not cached, so that
//!   purchases do not queue on one hot row: their balance is the sum of their entries.
//!
//! Sign convention: a positive entry increases what the account holds. A top-up moves money from
//! `payments_clearing` (which goes negative: money that came from outside) into a wallet.

use chrono::{DateTime, Utc};
use sqlx::PgConnection;
use uuid::Uuid;

use crate::infra::db::is_check_violation;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SystemAccount {
    CityRevenue,
    RebatePool,
    PaymentsClearing,
    UnclaimedRebates,
    /// The city's low-income discount expense: it funds the discounts at settlement (negative).
    LowIncomeDiscounts,
    /// Rebates owed to verified owners between a zone-hour's settlement and the payout of its
    /// batch (the same database transaction: zero at every commit).
    RebatesPayable,
}

impl SystemAccount {
    pub fn kind(&self) -> &'static str {
        match self {
            SystemAccount::CityRevenue => "city_revenue",
            SystemAccount::RebatePool => "rebate_pool",
            SystemAccount::PaymentsClearing => "payments_clearing",
            SystemAccount::UnclaimedRebates => "unclaimed_rebates",
            SystemAccount::LowIncomeDiscounts => "low_income_discounts",
            SystemAccount::RebatesPayable => "rebates_payable",
        }
    }
    pub const ALL: [SystemAccount; 6] = [
        SystemAccount::CityRevenue,
        SystemAccount::RebatePool,
        SystemAccount::PaymentsClearing,
        SystemAccount::UnclaimedRebates,
        SystemAccount::LowIncomeDiscounts,
        SystemAccount::RebatesPayable,
    ];
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TxKind {
    TopUp,
    Purchase,
    Refund,
    SettlementCity,
    SettlementPool,
    SettlementDiscount,
    /// A zone-hour's rebate pool to `rebates_payable` (verified owners) and `unclaimed_rebates`.
    SettlementRebates,
    /// A batch's payout: `rebates_payable` to the wallets, one entry per wallet.
    Rebate,
    RebateUnclaimed,
    RebateClaimed,
    RebateExpired,
}

impl TxKind {
    pub fn as_str(&self) -> &'static str {
        match self {
            TxKind::TopUp => "top_up",
            TxKind::Purchase => "purchase",
            TxKind::Refund => "refund",
            TxKind::SettlementCity => "settlement_city",
            TxKind::SettlementPool => "settlement_pool",
            TxKind::SettlementDiscount => "settlement_discount",
            TxKind::SettlementRebates => "settlement_rebates",
            TxKind::Rebate => "rebate",
            TxKind::RebateUnclaimed => "rebate_unclaimed",
            TxKind::RebateClaimed => "rebate_claimed",
            TxKind::RebateExpired => "rebate_expired",
        }
    }
}

/// An account reference inside a posting.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Account {
    Wallet(Uuid),
    System(SystemAccount),
}

#[derive(Debug, thiserror::Error)]
pub enum LedgerError {
    #[error("insufficient wallet balance")]
    InsufficientFunds,
    #[error("transaction does not balance (sum {0})")]
    Unbalanced(i64),
    #[error(transparent)]
    Db(#[from] sqlx::Error),
}

/// Create the system accounts if missing (idempotent).
pub async fn ensure_system_accounts(
    conn: &mut PgConnection,
    now: DateTime<Utc>,
) -> Result<(), sqlx::Error> {
    for a in SystemAccount::ALL {
        sqlx::query("INSERT INTO accounts (id, kind, user_id, balance, created_at) VALUES ($1, $2, NULL, 0, $3) ON CONFLICT DO NOTHING")
            .bind(Uuid::new_v4())
            .bind(a.kind())
            .bind(now)
            .execute(&mut *conn)
            .await?;
    }
    Ok(())
}

/// Open the wallet of a new user.
pub async fn open_wallet(
    conn: &mut PgConnection,
    user_id: Uuid,
    now: DateTime<Utc>,
) -> Result<Uuid, sqlx::Error> {
    let id = Uuid::new_v4();
    sqlx::query("INSERT INTO accounts (id, kind, user_id, balance, created_at) VALUES ($1, 'driver_wallet', $2, 0, $3)")
        .bind(id)
        .bind(user_id)
        .bind(now)
        .execute(&mut *conn)
        .await?;
    Ok(id)
}

/// The header row of a new ledger transaction; its entries follow in the same database transaction.
async fn insert_header(
    conn: &mut PgConnection,
    kind: TxKind,
    memo: &str,
    reference: Option<&str>,
    now: DateTime<Utc>,
) -> Result<Uuid, sqlx::Error> {
    let tx_id = Uuid::now_v7();
    sqlx::query("INSERT INTO ledger_transactions (id, kind, memo, reference, created_at) VALUES ($1, $2, $3, $4, $5)")
        .bind(tx_id)
        .bind(kind.as_str())
        .bind(memo)
        .bind(reference)
        .bind(now)
        .execute(&mut *conn)
        .await?;
    Ok(tx_id)
}

/// Post one balanced transaction inside the caller's database transaction. Returns its id.
pub async fn post(
    conn: &mut PgConnection,
    kind: TxKind,
    memo: &str,
    reference: Option<&str>,
    now: DateTime<Utc>,
    postings: &[(Account, i64)],
) -> Result<Uuid, LedgerError> {
    let sum: i64 = postings.iter().map(|(_, a)| *a).sum();
    if sum != 0 || postings.is_empty() {
        return Err(LedgerError::Unbalanced(sum));
    }
    let tx_id = insert_header(conn, kind, memo, reference, now).await?;
    // Wallets first, in a stable order, so concurrent transactions lock rows in the same order.
    let mut ordered: Vec<(Account, i64)> =
        postings.iter().filter(|(_, a)| *a != 0).copied().collect();
    ordered.sort_by_key(|(a, _)| match a {
        Account::Wallet(u) => (0u8, *u, ""),
        Account::System(s) => (1u8, Uuid::nil(), s.kind()),
    });
    for (acct, amount) in ordered {
        match acct {
            Account::Wallet(user) => {
                // One statement: move the cached balance (CHECK: never negative) and record the entry.
                let r = sqlx::query(
                    "WITH a AS (UPDATE accounts SET balance = balance + $3 WHERE user_id = $2 AND kind = 'driver_wallet' RETURNING id)
                     INSERT INTO ledger_entries (transaction_id, account_id, amount_cents) SELECT $1, a.id, $3 FROM a",
                )
                .bind(tx_id)
                .bind(user)
                .bind(amount)
                .execute(&mut *conn)
                .await;
                match r {
                    Ok(r) if r.rows_affected() == 1 => {}
                    Ok(_) => return Err(LedgerError::Db(sqlx::Error::RowNotFound)),
                    Err(e) if is_check_violation(&e, "wallet_not_negative") => {
                        return Err(LedgerError::InsufficientFunds)
                    }
                    Err(e) => return Err(e.into()),
                }
            }
            Account::System(sys) => {
                let insert = "INSERT INTO ledger_entries (transaction_id, account_id, amount_cents) SELECT $1, id, $3 FROM accounts WHERE kind = $2 AND user_id IS NULL";
                let r = sqlx::query(insert)
                    .bind(tx_id)
                    .bind(sys.kind())
                    .bind(amount)
                    .execute(&mut *conn)
                    .await?;
                if r.rows_affected() == 0 {
                    ensure_system_accounts(conn, now).await?;
                    sqlx::query(insert)
                        .bind(tx_id)
                        .bind(sys.kind())
                        .bind(amount)
                        .execute(&mut *conn)
                        .await?;
                }
            }
        }
    }
    Ok(tx_id)
}

/// One balanced transaction crediting many wallets and moving system accounts, set-based (one
/// statement for all the wallets, whatever their number): the synthetic drivers' opening
/// balances, the rebates of a settlement. Credits must be positive; a wallet credited twice gets
/// one entry with the sum.
pub async fn post_bulk(
    conn: &mut PgConnection,
    kind: TxKind,
    memo: &str,
    reference: Option<&str>,
    now: DateTime<Utc>,
    credits: &[(Uuid, i64)],
    system: &[(SystemAccount, i64)],
) -> Result<Uuid, LedgerError> {
    let total: i64 =
        credits.iter().map(|c| c.1).sum::<i64>() + system.iter().map(|s| s.1).sum::<i64>();
    if total != 0 || credits.iter().any(|c| c.1 <= 0) {
        return Err(LedgerError::Unbalanced(total));
    }
    let tx_id = insert_header(conn, kind, memo, reference, now).await?;
    // One entry per wallet (a driver with two detected plates gets both shares in one entry).
    let mut per_wallet: std::collections::BTreeMap<Uuid, i64> = std::collections::BTreeMap::new();
    for (u, amount) in credits {
        *per_wallet.entry(*u).or_default() += amount;
    }
    let users: Vec<Uuid> = per_wallet.keys().copied().collect();
    let amounts: Vec<i64> = per_wallet.values().copied().collect();
    let r = sqlx::query(
        "WITH c AS (SELECT * FROM UNNEST($2::uuid[], $3::bigint[]) AS t(u, amt)),
              a AS (UPDATE accounts SET balance = balance + c.amt FROM c WHERE accounts.user_id = c.u AND accounts.kind = 'driver_wallet' RETURNING accounts.id, c.amt)
         INSERT INTO ledger_entries (transaction_id, account_id, amount_cents) SELECT $1, a.id, a.amt FROM a",
    )
    .bind(tx_id)
    .bind(&users)
    .bind(&amounts)
    .execute(&mut *conn)
    .await?;
    if r.rows_affected() != users.len() as u64 {
        return Err(LedgerError::Db(sqlx::Error::RowNotFound));
    }
    for (acct, amount) in system.iter().filter(|s| s.1 != 0) {
        let r = sqlx::query("INSERT INTO ledger_entries (transaction_id, account_id, amount_cents) SELECT $1, id, $3 FROM accounts WHERE kind = $2 AND user_id IS NULL")
            .bind(tx_id)
            .bind(acct.kind())
            .bind(amount)
            .execute(&mut *conn)
            .await?;
        if r.rows_affected() != 1 {
            return Err(LedgerError::Db(sqlx::Error::RowNotFound));
        }
    }
    Ok(tx_id)
}

/// Give a purchase's price back: city revenue to the driver's wallet, one `refund` transaction
/// (none for a free pass). Returns the transaction's id, if one was posted.
pub async fn refund_purchase(
    conn: &mut PgConnection,
    user_id: Uuid,
    cents: i64,
    memo: &str,
    reference: &str,
    now: DateTime<Utc>,
) -> Result<Option<Uuid>, LedgerError> {
    if cents <= 0 {
        return Ok(None);
    }
    let postings = [
        (Account::System(SystemAccount::CityRevenue), -cents),
        (Account::Wallet(user_id), cents),
    ];
    post(conn, TxKind::Refund, memo, Some(reference), now, &postings)
        .await
        .map(Some)
}

/// Credit many wallets from one system account in one balanced transaction (see [`post_bulk`]).
pub async fn post_wallet_credits(
    conn: &mut PgConnection,
    kind: TxKind,
    memo: &str,
    from: SystemAccount,
    credits: &[(Uuid, i64)],
    now: DateTime<Utc>,
) -> Result<Uuid, LedgerError> {
    let total: i64 = credits.iter().map(|c| c.1).sum();
    post_bulk(conn, kind, memo, None, now, credits, &[(from, -total)]).await
}

/// Balance of an account: the cached wallet balance, or the sum of a system account's entries.
pub async fn balance(conn: &mut PgConnection, a: Account) -> Result<i64, sqlx::Error> {
    match a {
        Account::Wallet(user) => sqlx::query_scalar("SELECT balance FROM accounts WHERE user_id = $1").bind(user).fetch_one(&mut *conn).await,
        Account::System(s) => {
            sqlx::query_scalar("SELECT COALESCE(SUM(e.amount_cents), 0)::bigint FROM ledger_entries e JOIN accounts a ON a.id = e.account_id WHERE a.kind = $1 AND a.user_id IS NULL")
                .bind(s.kind())
                .fetch_one(&mut *conn)
                .await
        }
    }
}

/// Audit the whole ledger: (unbalanced transactions, wallets whose cached balance differs from their entries).
pub async fn audit(conn: &mut PgConnection) -> Result<(i64, i64), sqlx::Error> {
    let unbalanced: i64 = sqlx::query_scalar("SELECT count(*) FROM (SELECT transaction_id FROM ledger_entries GROUP BY transaction_id HAVING SUM(amount_cents) <> 0) t")
        .fetch_one(&mut *conn)
        .await?;
    let off: i64 = sqlx::query_scalar(
        "SELECT count(*) AS n FROM accounts a WHERE a.kind = 'driver_wallet' AND a.balance <> COALESCE((SELECT SUM(amount_cents) FROM ledger_entries e WHERE e.account_id = a.id), 0)",
    )
    .fetch_one(&mut *conn)
    .await?;
    Ok((unbalanced, off))
}
