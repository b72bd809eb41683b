//! Property test: after any mix of top-ups, purchases and cancellations, every ledger transaction
//! sums to zero and each wallet equals its entries (and money is conserved).
use crate::helpers::*;
use backend::domain::Role;
use proptest::prelude::*;

#[derive(Debug, Clone)]
enum Op {
    TopUp { who: usize, cents: i64 },
    Buy { who: usize, slot: usize },
    Cancel { who: usize },
}

fn op() -> impl Strategy<Value = Op> {
    prop_oneof![
        (0..3usize, 1..3000i64).prop_map(|(who, cents)| Op::TopUp { who, cents }),
        (0..3usize, 0..3usize).prop_map(|(who, slot)| Op::Buy { who, slot }),
        (0..3usize).prop_map(|who| Op::Cancel { who }),
    ]
}

#[test]
fn ledger_balances_after_any_mix_of_operations() {
    let rt = tokio::runtime::Runtime::new().unwrap();
    let app = rt.block_on(spawn_app());
    let admin = rt.block_on(app.admin());
    rt.block_on(app.zone(&admin, "LP"));
    let starts: Vec<_> = (0..3).map(|i| hour_from_now(&app, 2 + i)).collect();
    for (i, s) in starts.iter().enumerate() {
        rt.block_on(app.slot(&admin, "LP", *s, 150 + 100 * i as i64, 1000));
    }
    let counter = std::sync::atomic::AtomicUsize::new(0);
    let mut runner = proptest::test_runner::TestRunner::new(ProptestConfig {
        cases: 12,
        ..ProptestConfig::default()
    });
    runner
        .run(&proptest::collection::vec(op(), 1..25), |ops| {
            let case = counter.fetch_add(1, std::sync::atomic::Ordering::SeqCst) + 1;
            rt.block_on(async {
                let mut drivers = Vec::new();
                for w in 0..3 {
                    let (t, _) = app.quick_user(Role::Driver).await;
                    let v = app.vehicle(&t, &format!("LP{case:03}{w}")).await;
                    drivers.push((t, v, Vec::<String>::new()));
                }
                let mut topped = 0i64;
                for (n, op) in ops.iter().enumerate() {
                    match op {
                        Op::TopUp { who, cents } => {
                            app.top_up(&drivers[*who].0, *cents).await;
                            topped += cents;
                        }
                        Op::Buy { who, slot } => {
                            let q = app.quote(&drivers[*who].0, "LP", starts[*slot], &drivers[*who].1).await;
                            if q.status == 201 {
                                let p = app.buy(&drivers[*who].0, q.body["id"].as_str().unwrap(), &format!("c{case}-{n}")).await;
                                assert!([201, 402].contains(&p.status), "{}", p.body);
                                if p.status == 201 {
                                    drivers[*who].2.push(p.body["id"].as_str().unwrap().to_string());
                                }
                            } else {
                                assert_eq!(q.status, 409, "{}", q.body);
                            }
                        }
                        Op::Cancel { who } => {
                            if let Some(pid) = drivers[*who].2.pop() {
                                let r = app.post(&format!("/api/v1/passes/{pid}/cancel"), Some(&drivers[*who].0), serde_json::json!({})).await;
                                assert_eq!(r.status, 200, "{}", r.body);
                            }
                        }
                    }
                }
                assert_eq!(app.ledger_audit().await, (0, 0));
                // Money is conserved: wallets + city revenue = all top-ups ever.
                let wallets = app.count("SELECT COALESCE(SUM(balance), 0)::bigint FROM accounts WHERE kind = 'driver_wallet'").await;
                let city = app.count("SELECT COALESCE(SUM(e.amount_cents), 0)::bigint FROM ledger_entries e JOIN accounts a ON a.id = e.account_id WHERE a.kind = 'city_revenue'").await;
                let clearing = app.count("SELECT COALESCE(SUM(e.amount_cents), 0)::bigint FROM ledger_entries e JOIN accounts a ON a.id = e.account_id WHERE a.kind = 'payments_clearing'").await;
                assert_eq!(wallets + city, -clearing);
                let _ = topped;
                // Sold never exceeds capacity; active passes equal sold.
                let over = app.count("SELECT count(*) FROM slots WHERE sold + held > capacity").await;
                assert_eq!(over, 0);
                let mismatch = app.count("SELECT count(*) FROM slots s WHERE s.sold <> (SELECT count(*) FROM passes p WHERE p.zone = s.zone AND p.start_at = s.start_at AND p.status = 'active')").await;
                assert_eq!(mismatch, 0);
            });
            // Reset holds between cases so slots stay purchasable.
            rt.block_on(async {
                sqlx::query("UPDATE quotes SET status = 'expired' WHERE status = 'open'").execute(&app.state.pool).await.unwrap();
                sqlx::query("UPDATE slots SET held = 0").execute(&app.state.pool).await.unwrap();
            });
            Ok(())
        })
        .unwrap();
}

/// The database itself refuses an unbalanced ledger transaction at commit (also when its entries
/// are interleaved with a balanced one's), and any edit of a ledger row.
#[tokio::test]
async fn the_database_refuses_unbalanced_transactions_and_edits() {
    let app = spawn_app().await;
    let pool = &app.state.pool;
    let (_, user) = app.quick_user(backend::domain::Role::Driver).await;
    let wallet: uuid::Uuid = sqlx::query_scalar("SELECT id FROM accounts WHERE user_id = $1")
        .bind(user)
        .fetch_one(pool)
        .await
        .unwrap();
    let clearing: uuid::Uuid =
        sqlx::query_scalar("SELECT id FROM accounts WHERE kind = 'payments_clearing'")
            .fetch_one(pool)
            .await
            .unwrap();
    // Entries as (transaction, account, amount), inserted in this order in one transaction.
    async fn post(
        pool: &sqlx::PgPool,
        entries: &[(uuid::Uuid, uuid::Uuid, i64)],
    ) -> Result<(), sqlx::Error> {
        let mut tx = pool.begin().await?;
        let mut ids: Vec<uuid::Uuid> = entries.iter().map(|e| e.0).collect();
        ids.dedup();
        for id in &ids {
            sqlx::query("INSERT INTO ledger_transactions (id, kind, memo, created_at) VALUES ($1, 'top_up', 'test', now()) ON CONFLICT DO NOTHING")
                .bind(id)
                .execute(&mut *tx)
                .await?;
        }
        for (t, a, amt) in entries {
            sqlx::query("INSERT INTO ledger_entries (transaction_id, account_id, amount_cents) VALUES ($1, $2, $3)")
                .bind(t)
                .bind(a)
                .bind(amt)
                .execute(&mut *tx)
                .await?;
        }
        tx.commit().await
    }
    let (a, b) = (uuid::Uuid::new_v4(), uuid::Uuid::new_v4());
    let count = || async {
        sqlx::query_scalar::<_, i64>("SELECT count(*) FROM ledger_entries")
            .fetch_one(pool)
            .await
            .unwrap()
    };
    let before = count().await;
    // Unbalanced.
    assert!(post(pool, &[(a, clearing, -500), (a, wallet, 400)])
        .await
        .is_err());
    // Balanced a, then b unbalanced, then a again (interleaved): refused as a whole.
    assert!(post(
        pool,
        &[(a, clearing, -500), (b, wallet, 7), (a, wallet, 500)]
    )
    .await
    .is_err());
    // b unbalanced after a balanced run of a.
    assert!(post(
        pool,
        &[(a, clearing, -500), (a, wallet, 500), (b, wallet, 7)]
    )
    .await
    .is_err());
    assert_eq!(count().await, before);
    // Balanced runs commit.
    post(
        pool,
        &[
            (a, clearing, -500),
            (a, wallet, 500),
            (b, clearing, -1),
            (b, wallet, 1),
        ],
    )
    .await
    .unwrap();
    assert_eq!(count().await, before + 4);
    // Append-only.
    assert!(
        sqlx::query("UPDATE ledger_entries SET amount_cents = 1 WHERE transaction_id = $1")
            .bind(a)
            .execute(pool)
            .await
            .is_err()
    );
    assert!(sqlx::query("DELETE FROM ledger_transactions WHERE id = $1")
        .bind(b)
        .execute(pool)
        .await
        .is_err());
}
