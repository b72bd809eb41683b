//! Rebate payouts (issue 17, item 2): the zone-hours settled together pay each wallet once, the
//! sum of its shares, and every settlement still reconciles with the ledger on its own.

use crate::helpers::*;
use backend::domain::{Role, SlotStart, ZoneCode};
use chrono::{DateTime, Utc};
use serde_json::{json, Value};

/// Settle `slots` together at the service clock's now.
async fn settle_now(
    app: &TestApp,
    slots: &[(ZoneCode, SlotStart)],
) -> Vec<backend::domain::settlement::Outcome> {
    backend::domain::settlement::settle_slots(&app.state.pool, app.state.clock.now(), slots, "test")
        .await
        .unwrap()
}

/// Zones `zones`, each with a slot an hour from now (300 cents, 10 passes); the admin's token and
/// the slots' start.
async fn two_zone_hours(app: &TestApp, zones: [&str; 2]) -> (String, DateTime<Utc>) {
    let admin = app.admin().await;
    let start = hour_from_now(app, 1);
    for z in zones {
        app.zone(&admin, z).await;
        app.slot(&admin, z, start, 300, 10).await;
    }
    (admin, start)
}

#[tokio::test]
async fn zone_hours_settled_together_pay_each_wallet_once_and_each_reconciles() {
    let app = spawn_app().await;
    let (admin, start) = two_zone_hours(&app, ["PA", "PB"]).await;
    // A buyer in each zone; a verified driver who buys nothing, seen in both; an unregistered
    // plate seen in PB.
    let (buyer, _) = app.quick_user(Role::Driver).await;
    let bv = app.vehicle(&buyer, "PBUY1").await;
    app.top_up(&buyer, 10_000).await;
    for (z, key) in [("PA", "pay-a"), ("PB", "pay-b")] {
        let q = app.quote(&buyer, z, start, &bv).await;
        assert_eq!(q.status, 201, "{}", q.body);
        let b = app.buy(&buyer, q.body["id"].as_str().unwrap(), key).await;
        assert_eq!(b.status, 201, "{}", b.body);
    }
    let (other, _) = app.quick_user(Role::Driver).await;
    let ov = app.vehicle(&other, "POTHER1").await;
    app.verify(&admin, &ov).await;
    let before = app.balance(&other).await;

    app.set_clock(start + chrono::Duration::minutes(30));
    let d = app
        .post(
            "/api/v1/admin/devices",
            Some(&admin),
            json!({"name": "PA and PB signals", "zones": ["PA", "PB"]}),
        )
        .await;
    assert_eq!(d.status, 201, "{}", d.body);
    let dt = d.body["token"].as_str().unwrap().to_string();
    let seen = app.state.clock.now().to_rfc3339();
    let dets: Vec<Value> = [
        ("PA", "PBUY1"),
        ("PA", "POTHER1"),
        ("PB", "PBUY1"),
        ("PB", "POTHER1"),
        ("PB", "PUNREG1"),
    ]
    .iter()
    .map(|(z, p)| json!({"plate": p, "zone": z, "seen_at": seen}))
    .collect();
    let r = app
        .post(
            "/api/v1/controller/detections",
            Some(&dt),
            json!({"detections": dets}),
        )
        .await;
    assert_eq!(r.body["accepted"], 5, "{}", r.body);

    app.set_clock(start + chrono::Duration::minutes(61));
    let slots: Vec<(ZoneCode, SlotStart)> = ["PA", "PB"]
        .iter()
        .map(|z| {
            (
                ZoneCode::parse(z).unwrap(),
                SlotStart::from_datetime(start).unwrap(),
            )
        })
        .collect();
    let txs_before = app.count("SELECT count(*) FROM ledger_transactions").await;
    let out = settle_now(&app, &slots).await;
    let settled: Vec<_> = out
        .into_iter()
        .map(|o| match o {
            backend::domain::settlement::Outcome::Settled(s) => s,
            backend::domain::settlement::Outcome::AlreadySettled(s) => {
                panic!("{} was settled before", s.zone)
            }
        })
        .collect();
    let (a, b) = (&settled[0], &settled[1]);
    assert_eq!((a.zone.as_str(), b.zone.as_str()), ("PA", "PB"));
    assert_eq!((a.non_entitled_vehicles, b.non_entitled_vehicles), (1, 2));
    // PA's whole pool is the verified driver's; PB's is split with the unregistered plate.
    assert_eq!((a.paid_cents, a.unclaimed_cents), (a.pool_cents, 0));
    assert_eq!(b.paid_cents + b.unclaimed_cents, b.pool_cents);
    assert!(a.paid_cents > 0 && b.paid_cents > 0 && b.unclaimed_cents > 0);
    // One payout for both, one wallet entry with both shares.
    assert!(a.payout_transaction.is_some());
    assert_eq!(a.payout_transaction, b.payout_transaction);
    assert_eq!(
        app.balance(&other).await,
        before + a.paid_cents + b.paid_cents
    );
    assert_eq!(
        app.count("SELECT count(*) FROM ledger_entries e JOIN accounts a ON a.id = e.account_id JOIN ledger_transactions t ON t.id = e.transaction_id WHERE t.kind = 'rebate' AND a.kind = 'driver_wallet'")
            .await,
        1
    );
    // Per zone-hour: discount funding (none here), the pool, its shares; and one payout.
    assert_eq!(
        app.count("SELECT count(*) FROM ledger_transactions").await,
        txs_before + 2 + 2 + 1
    );
    assert_eq!(
        app.count("SELECT COALESCE(SUM(e.amount_cents), 0)::bigint FROM ledger_entries e JOIN accounts a ON a.id = e.account_id WHERE a.kind = 'rebates_payable'")
            .await,
        0,
        "what is owed is paid in the same transaction"
    );
    assert_eq!(app.ledger_audit().await, (0, 0));

    // A report of one zone reconciles: its settlement with the ledger, and the payout it shares
    // with the other zone's settlement with both.
    let (fin, _) = app.quick_user(Role::Finance).await;
    let day = app.tz().date_of(start);
    let rep = app
        .get(
            &format!(
                "/api/v1/admin/reports/payouts?from={day}&to={}&zone=PB",
                day + chrono::Duration::days(1)
            ),
            Some(&fin),
        )
        .await;
    assert_eq!(rep.status, 200, "{}", rep.body);
    let l = &rep.body["ledger"];
    assert_eq!(l["reconciles"], true, "{}", rep.body);
    assert_eq!(l["wallet_rebates_cents"], b.paid_cents);
    assert_eq!(l["unclaimed_credits_cents"], b.unclaimed_cents);
    assert_eq!(l["wallet_payouts_cents"], a.paid_cents + b.paid_cents);
    assert_eq!(l["payouts_owed_cents"], a.paid_cents + b.paid_cents);

    // Settling them again changes nothing.
    let txs = app.count("SELECT count(*) FROM ledger_transactions").await;
    let again = settle_now(&app, &slots).await;
    assert!(again
        .iter()
        .all(|o| matches!(o, backend::domain::settlement::Outcome::AlreadySettled(_))));
    assert_eq!(
        app.count("SELECT count(*) FROM ledger_transactions").await,
        txs
    );
    assert_eq!(
        app.balance(&other).await,
        before + a.paid_cents + b.paid_cents
    );
}

/// The worker's batches skip a slot another transaction holds instead of waiting for it (a batch
/// holds many slot locks, so waiting could close a lock cycle with a transaction that writes
/// several slots in another order), and settle it at a later tick.
#[tokio::test]
async fn the_worker_skips_a_slot_another_transaction_holds_and_settles_it_later() {
    let app = spawn_app().await;
    let (_admin, start) = two_zone_hours(&app, ["PC", "PD"]).await;
    app.set_clock(start + chrono::Duration::minutes(61));
    let settled = |zone: &'static str| {
        let pool = app.state.pool.clone();
        async move {
            sqlx::query_scalar::<_, i64>(
                "SELECT count(*) FROM settlements WHERE zone = $1 AND start_at = $2",
            )
            .bind(zone)
            .bind(start)
            .fetch_one(&pool)
            .await
            .unwrap()
        }
    };
    let mut holder = app.state.pool.begin().await.unwrap();
    sqlx::query("SELECT 1 FROM slots WHERE zone = 'PC' AND start_at = $1 FOR UPDATE")
        .bind(start)
        .execute(&mut *holder)
        .await
        .unwrap();
    let now = app.state.clock.now();
    let n = tokio::time::timeout(
        std::time::Duration::from_secs(30),
        backend::domain::settlement::settle_due(&app.state.pool, now),
    )
    .await
    .expect("the worker does not wait for the held slot")
    .unwrap();
    assert_eq!(n, 1);
    assert_eq!((settled("PC").await, settled("PD").await), (0, 1));
    holder.rollback().await.unwrap();
    let n = backend::domain::settlement::settle_due(&app.state.pool, now)
        .await
        .unwrap();
    assert_eq!(n, 1);
    assert_eq!((settled("PC").await, settled("PD").await), (1, 1));
    assert_eq!(app.ledger_audit().await, (0, 0));
}
