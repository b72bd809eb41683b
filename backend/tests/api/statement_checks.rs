//! The foreign keys that the database checks once per statement (migrations 0016 and 0017:
//! detections -> zones, ledger entries -> transactions and accounts, rebates -> settlements and
//! users; migration 0018: a rebate's user by the user's wallet, accounts never change owner;
//! migration 0019: quotes, passes and
//! Idempotency-Keys -> their vehicles, users, slots, quotes and ledger transactions). Whatever code writes, the database refuses what the per-row foreign keys refused,
//! with their SQLSTATE (23503) and constraint names, and a refused statement leaves nothing.

use crate::helpers::*;
use backend::domain::Role;
use uuid::Uuid;

/// The SQLSTATE and constraint name of a refused statement.
fn refusal(r: Result<sqlx::postgres::PgQueryResult, sqlx::Error>) -> (String, Option<String>) {
    let err = r.expect_err("the statement should be refused");
    let db = err.as_database_error().expect("a database error");
    (
        db.code().unwrap().to_string(),
        db.constraint().map(str::to_string),
    )
}

fn fk(name: &str) -> (String, Option<String>) {
    ("23503".to_string(), Some(name.to_string()))
}

#[tokio::test]
async fn detections_name_existing_zones() {
    let app = spawn_app().await;
    let admin = app.admin().await;
    app.zone(&admin, "Z1").await;
    let insert = "INSERT INTO detections (plate, zone, slot_start, seen_at, received_at)
                  SELECT p, z, date_trunc('hour', now()), now(), now()
                  FROM UNNEST($1::text[], $2::text[]) AS u(p, z)";
    let pool = &app.state.pool;
    // One row of an unknown zone refuses the whole statement.
    let r = sqlx::query(insert)
        .bind(vec!["AAA111", "BBB222"])
        .bind(vec!["Z1", "Z9"])
        .execute(pool)
        .await;
    assert_eq!(refusal(r), fk("detections_zone_fkey"));
    assert_eq!(app.count("SELECT count(*) FROM detections").await, 0);
    sqlx::query(insert)
        .bind(vec!["AAA111", "BBB222"])
        .bind(vec!["Z1", "Z1"])
        .execute(pool)
        .await
        .unwrap();
    assert_eq!(app.count("SELECT count(*) FROM detections").await, 2);
    // A zone with detections can be neither deleted nor renamed.
    for sql in [
        "DELETE FROM zones WHERE code = 'Z1'",
        "UPDATE zones SET code = 'Z7' WHERE code = 'Z1'",
    ] {
        let r = sqlx::query(sql).execute(pool).await;
        assert_eq!(refusal(r), fk("detections_zone_fkey"), "{sql}");
    }
    assert_eq!(
        app.count("SELECT count(*) FROM zones WHERE code = 'Z1'")
            .await,
        1
    );
}

#[tokio::test]
async fn ledger_entries_name_existing_transactions_and_accounts_and_accounts_stay() {
    let app = spawn_app().await;
    let (_, user) = app.quick_user(Role::Driver).await;
    let pool = &app.state.pool;
    let wallet: Uuid = sqlx::query_scalar("SELECT id FROM accounts WHERE user_id = $1")
        .bind(user)
        .fetch_one(pool)
        .await
        .unwrap();
    let header = "INSERT INTO ledger_transactions (id, kind, memo, created_at) VALUES ($1, 'top_up', 'test', now())";
    let entries = "INSERT INTO ledger_entries (transaction_id, account_id, amount_cents)
                   SELECT $1, a, x FROM UNNEST($2::uuid[], $3::bigint[]) AS u(a, x)";
    let before = app.count("SELECT count(*) FROM ledger_entries").await;
    // An entry of a transaction that does not exist.
    let r = sqlx::query(entries)
        .bind(Uuid::now_v7())
        .bind(vec![wallet, wallet])
        .bind(vec![5i64, -5])
        .execute(pool)
        .await;
    assert_eq!(refusal(r), fk("ledger_entries_transaction_id_fkey"));
    // An entry of an account that does not exist, beside one that does: nothing is written.
    let mut tx = pool.begin().await.unwrap();
    let t = Uuid::now_v7();
    sqlx::query(header).bind(t).execute(&mut *tx).await.unwrap();
    let r = sqlx::query(entries)
        .bind(t)
        .bind(vec![wallet, Uuid::now_v7()])
        .bind(vec![5i64, -5])
        .execute(&mut *tx)
        .await;
    assert_eq!(refusal(r), fk("ledger_entries_account_id_fkey"));
    drop(tx);
    assert_eq!(
        app.count("SELECT count(*) FROM ledger_entries").await,
        before
    );
    // Accounts never change owner.
    let (_, other) = app.quick_user(Role::Driver).await;
    let r = sqlx::query("UPDATE accounts SET user_id = $2 WHERE id = $1")
        .bind(wallet)
        .bind(other)
        .execute(pool)
        .await;
    assert_eq!(refusal(r), fk("rebates_user_id_fkey"));
    // Accounts are never deleted nor re-keyed, with or without entries.
    for sql in [
        "DELETE FROM accounts WHERE id = $1",
        "UPDATE accounts SET id = gen_random_uuid() WHERE id = $1",
    ] {
        let r = sqlx::query(sql).bind(wallet).execute(pool).await;
        assert_eq!(refusal(r), fk("ledger_entries_account_id_fkey"), "{sql}");
    }
    // Nor truncated (a foreign key refused that too): the wallet is still there.
    let r = sqlx::query("TRUNCATE accounts").execute(pool).await;
    assert_eq!(refusal(r).0, "23503");
    // With the ledger (which passes still reference by a foreign key: 0A000).
    let r = sqlx::query("TRUNCATE ledger_transactions, ledger_entries, accounts")
        .execute(pool)
        .await;
    assert!(r.is_err(), "the ledger should not be truncated");
    assert_eq!(
        app.count(&format!(
            "SELECT count(*) FROM accounts WHERE id = '{wallet}'"
        ))
        .await,
        1
    );
    let (audit_unbalanced, audit_off) = app.ledger_audit().await;
    assert_eq!((audit_unbalanced, audit_off), (0, 0));
}

#[tokio::test]
async fn rebates_name_existing_settlements_and_users() {
    let app = spawn_app().await;
    let admin = app.admin().await;
    app.zone(&admin, "Z1").await;
    let start = hour_from_now(&app, 1);
    app.slot(&admin, "Z1", start, 100, 10).await;
    let (_, user) = app.quick_user(Role::Driver).await;
    let pool = &app.state.pool;
    let settlement = Uuid::now_v7();
    sqlx::query(
        "INSERT INTO settlements (id, zone, start_at, revenue_cents, passes, city_share, city_cents, pool_cents,
             non_entitled_vehicles, rebate_min_cents, rebate_max_cents, paid_cents, unclaimed_cents, note, settled_by, created_at)
         VALUES ($1, 'Z1', $2, 0, 0, 0.1, 0, 0, 0, 0, 0, 0, 0, '', 'test', now())",
    )
    .bind(settlement)
    .bind(start)
    .execute(pool)
    .await
    .unwrap();
    let insert =
        "INSERT INTO rebates (settlement_id, plate, user_id, amount_cents, status, created_at)
                  SELECT s, p, u, 1, CASE WHEN u IS NULL THEN 'unclaimed' ELSE 'paid' END, now()
                  FROM UNNEST($1::uuid[], $2::text[], $3::uuid[]) AS t(s, p, u)";
    // A settlement that does not exist; a user that does not exist; both beside good rows.
    let r = sqlx::query(insert)
        .bind(vec![settlement, Uuid::now_v7()])
        .bind(vec!["AAA111", "BBB222"])
        .bind(vec![Some(user), None])
        .execute(pool)
        .await;
    assert_eq!(refusal(r), fk("rebates_settlement_id_fkey"));
    let r = sqlx::query(insert)
        .bind(vec![settlement, settlement])
        .bind(vec!["AAA111", "BBB222"])
        .bind(vec![Some(user), Some(Uuid::now_v7())])
        .execute(pool)
        .await;
    assert_eq!(refusal(r), fk("rebates_user_id_fkey"));
    // A user without a wallet cannot be paid a rebate.
    let walletless = Uuid::now_v7();
    sqlx::query("INSERT INTO users (id, email, name, role, password_hash, created_at) VALUES ($1, $2, 'No wallet', 'admin', 'x', now())")
        .bind(walletless)
        .bind(format!("{}@test.example", walletless.simple()))
        .execute(pool)
        .await
        .unwrap();
    let r = sqlx::query(insert)
        .bind(vec![settlement])
        .bind(vec!["AAA111"])
        .bind(vec![Some(walletless)])
        .execute(pool)
        .await;
    assert_eq!(refusal(r), fk("rebates_user_id_fkey"));
    assert_eq!(app.count("SELECT count(*) FROM rebates").await, 0);
    // Good rows go in, an unclaimed one (no user) among them.
    sqlx::query(insert)
        .bind(vec![settlement, settlement])
        .bind(vec!["AAA111", "BBB222"])
        .bind(vec![Some(user), None])
        .execute(pool)
        .await
        .unwrap();
    assert_eq!(app.count("SELECT count(*) FROM rebates").await, 2);
    // Claimed later: by a user who exists, never by one who does not.
    let claim = "UPDATE rebates SET user_id = $1, status = 'claimed' WHERE plate = 'BBB222'";
    for who in [Uuid::now_v7(), walletless] {
        let r = sqlx::query(claim).bind(who).execute(pool).await;
        assert_eq!(refusal(r), fk("rebates_user_id_fkey"));
    }
    sqlx::query(claim).bind(user).execute(pool).await.unwrap();
    // Parents with rebates can be neither deleted nor re-keyed.
    for (sql, name) in [
        (
            "DELETE FROM settlements WHERE id = $1",
            "rebates_settlement_id_fkey",
        ),
        (
            "UPDATE settlements SET id = gen_random_uuid() WHERE id = $1",
            "rebates_settlement_id_fkey",
        ),
    ] {
        let r = sqlx::query(sql).bind(settlement).execute(pool).await;
        assert_eq!(refusal(r), fk(name), "{sql}");
    }
    for sql in [
        "DELETE FROM users WHERE id = $1",
        "UPDATE users SET id = gen_random_uuid() WHERE id = $1",
    ] {
        let r = sqlx::query(sql).bind(user).execute(pool).await;
        assert_eq!(refusal(r), fk("rebates_user_id_fkey"), "{sql}");
    }
    let r = sqlx::query("TRUNCATE settlements").execute(pool).await;
    assert_eq!(refusal(r).0, "23503");
    assert_eq!(
        app.count("SELECT count(*) FROM rebates WHERE user_id IS NOT NULL")
            .await,
        2
    );
}

/// Quotes, passes and Idempotency-Keys (migration 0019): a statement naming a missing parent is
/// refused whole under the foreign key's name; an update of a referencing column is checked; a
/// parent with such children can be neither deleted, re-keyed nor truncated.
#[tokio::test]
async fn purchase_rows_name_existing_parents() {
    let app = spawn_app().await;
    let admin = app.admin().await;
    app.zone(&admin, "Z1").await;
    let start = hour_from_now(&app, 1);
    app.slot(&admin, "Z1", start, 100, 10).await;
    let (token, user) = app.quick_user(Role::Driver).await;
    let (_, other) = app.quick_user(Role::Driver).await;
    let vehicle: Uuid = app.vehicle(&token, "AAA111").await.parse().unwrap();
    let pool = &app.state.pool;
    let missing = Uuid::now_v7();

    // Quotes: (user, vehicle, zone) per row, the second of each pair wrong.
    let quote = "INSERT INTO quotes (id, user_id, vehicle_id, zone, start_at, price_cents, status, created_at, expires_at)
                 SELECT gen_random_uuid(), u, v, z, $4, 100, 'expired', now(), now()
                 FROM UNNEST($1::uuid[], $2::uuid[], $3::text[]) AS t(u, v, z)";
    for (users, vehicles, zones, name) in [
        (
            vec![user, user],
            vec![vehicle, missing],
            vec!["Z1", "Z1"],
            "quotes_vehicle_id_fkey",
        ),
        (
            vec![user, missing],
            vec![vehicle, vehicle],
            vec!["Z1", "Z1"],
            "quotes_user_id_fkey",
        ),
        (
            vec![user, user],
            vec![vehicle, vehicle],
            vec!["Z1", "Z9"],
            "quotes_zone_start_at_fkey",
        ),
    ] {
        let r = sqlx::query(quote)
            .bind(users)
            .bind(vehicles)
            .bind(zones)
            .bind(start)
            .execute(pool)
            .await;
        assert_eq!(refusal(r), fk(name), "{name}");
    }
    assert_eq!(app.count("SELECT count(*) FROM quotes").await, 0);

    // A real purchase: quote, pass, ledger transaction and key all go in.
    app.top_up(&token, 1_000).await;
    let q = app.quote(&token, "Z1", start, &vehicle.to_string()).await;
    assert_eq!(q.status, 201, "{:?}", q.body);
    let quote_id: Uuid = q.body["id"].as_str().unwrap().parse().unwrap();
    let bought = app.buy(&token, &quote_id.to_string(), "k1").await;
    assert_eq!(bought.status, 201, "{:?}", bought.body);
    let pass: Uuid = bought.body["id"].as_str().unwrap().parse().unwrap();
    let tx: Uuid = sqlx::query_scalar("SELECT purchase_transaction FROM passes WHERE id = $1")
        .bind(pass)
        .fetch_one(pool)
        .await
        .unwrap();

    // Passes: each reference wrong in turn (the copy is of the real pass, cancelled so that the
    // one-active-pass rule does not refuse it first, without a quote unless the quote is wrong:
    // a quote buys one pass).
    let copy = "INSERT INTO passes (id, user_id, vehicle_id, plate, zone, start_at, end_at, price_cents, status, quote_id, purchase_transaction, created_at, cancelled_at)
                SELECT gen_random_uuid(), $1, $2, plate, $3, $4, $4 + interval '1 hour', price_cents, 'cancelled', $5, $6, now(), now()
                FROM passes WHERE id = $7";
    for (u, v, z, q, t, name) in [
        (other, vehicle, "Z1", None, tx, "passes_vehicle_owner_fkey"),
        (
            user,
            vehicle,
            "Z1",
            Some(missing),
            tx,
            "passes_quote_id_fkey",
        ),
        (
            user,
            vehicle,
            "Z1",
            None,
            missing,
            "passes_purchase_transaction_fkey",
        ),
        (user, vehicle, "Z9", None, tx, "passes_zone_start_at_fkey"),
    ] {
        let r = sqlx::query(copy)
            .bind(u)
            .bind(v)
            .bind(z)
            .bind(start)
            .bind(q)
            .bind(t)
            .bind(pass)
            .execute(pool)
            .await;
        assert_eq!(refusal(r), fk(name), "{name}");
    }
    assert_eq!(app.count("SELECT count(*) FROM passes").await, 1);

    // Idempotency-Keys of a user who does not exist.
    let r = sqlx::query(
        "INSERT INTO idempotency_keys (user_id, key, request_hash, status_code, response_body, created_at)
         VALUES ($1, 'k2', '\\x00', 201, '{}', now())",
    )
    .bind(missing)
    .execute(pool)
    .await;
    assert_eq!(refusal(r), fk("idempotency_keys_user_id_fkey"));

    // Updates of referencing columns.
    for (sql, name) in [
        (
            "UPDATE quotes SET vehicle_id = $1",
            "quotes_vehicle_id_fkey",
        ),
        ("UPDATE quotes SET user_id = $1", "quotes_user_id_fkey"),
        ("UPDATE passes SET quote_id = $1", "passes_quote_id_fkey"),
        (
            "UPDATE passes SET user_id = $1",
            "passes_vehicle_owner_fkey",
        ),
        (
            "UPDATE passes SET purchase_transaction = $1",
            "passes_purchase_transaction_fkey",
        ),
        (
            "UPDATE idempotency_keys SET user_id = $1",
            "idempotency_keys_user_id_fkey",
        ),
    ] {
        let r = sqlx::query(sql).bind(missing).execute(pool).await;
        assert_eq!(refusal(r), fk(name), "{sql}");
    }
    let r = sqlx::query("UPDATE passes SET zone = 'Z9'")
        .execute(pool)
        .await;
    assert_eq!(refusal(r), fk("passes_zone_start_at_fkey"));
    // An update that keeps the references passes (a cancellation's columns).
    sqlx::query("UPDATE quotes SET expires_at = expires_at WHERE id = $1")
        .bind(quote_id)
        .execute(pool)
        .await
        .unwrap();

    // Parents with children stay.
    for (sql, id, name) in [
        (
            "DELETE FROM quotes WHERE id = $1",
            quote_id,
            "passes_quote_id_fkey",
        ),
        (
            "UPDATE quotes SET id = gen_random_uuid() WHERE id = $1",
            quote_id,
            "passes_quote_id_fkey",
        ),
        (
            "DELETE FROM vehicles WHERE id = $1",
            vehicle,
            "passes_vehicle_owner_fkey",
        ),
        (
            "UPDATE vehicles SET user_id = $2 WHERE id = $1",
            vehicle,
            "passes_vehicle_owner_fkey",
        ),
        (
            "DELETE FROM users WHERE id = $1",
            user,
            "idempotency_keys_user_id_fkey",
        ),
    ] {
        // Bind exactly the statement's parameters: a prepared statement is cached per
        // connection by its text, with the parameter count of its first use.
        let mut q = sqlx::query(sql).bind(id);
        if sql.contains("$2") {
            q = q.bind(other);
        }
        let r = q.execute(pool).await;
        assert_eq!(refusal(r), fk(name), "{sql}");
    }
    let r = sqlx::query("DELETE FROM slots WHERE zone = 'Z1'")
        .execute(pool)
        .await;
    assert_eq!(refusal(r), fk("passes_zone_start_at_fkey"));
    // A parent goes only under READ COMMITTED (in a snapshot, the search for its children could
    // miss those committed since): refused under REPEATABLE READ even without children.
    let (_, lone) = app.quick_user(Role::Driver).await;
    let lone_vehicle: Uuid = sqlx::query_scalar(
        "INSERT INTO vehicles (id, user_id, plate, label, created_at) VALUES (gen_random_uuid(), $1, 'ZZZ999', '', now()) RETURNING id",
    )
    .bind(lone)
    .fetch_one(pool)
    .await
    .unwrap();
    let mut tx = pool.begin().await.unwrap();
    sqlx::query("SET TRANSACTION ISOLATION LEVEL REPEATABLE READ")
        .execute(&mut *tx)
        .await
        .unwrap();
    let r = sqlx::query("DELETE FROM vehicles WHERE id = $1")
        .bind(lone_vehicle)
        .execute(&mut *tx)
        .await;
    assert_eq!(refusal(r).0, "23503");
    drop(tx);
    // Under READ COMMITTED a vehicle without passes or quotes can go.
    sqlx::query("DELETE FROM vehicles WHERE id = $1")
        .bind(lone_vehicle)
        .execute(pool)
        .await
        .unwrap();
    for t in ["quotes", "vehicles", "slots"] {
        // Refused by the trigger (23503), or first by a foreign key still on the table (0A000).
        let r = sqlx::query(&format!("TRUNCATE {t}")).execute(pool).await;
        let code = refusal(r).0;
        assert!(code == "23503" || code == "0A000", "{t}: {code}");
    }
    // Nothing moved: the pass, its quote, vehicle, slot and key are as bought.
    assert_eq!(
        app.count(&format!(
            "SELECT count(*) FROM passes p JOIN quotes q ON q.id = p.quote_id JOIN vehicles v ON v.id = p.vehicle_id AND v.user_id = p.user_id
              JOIN slots s ON s.zone = p.zone AND s.start_at = p.start_at JOIN idempotency_keys k ON k.user_id = p.user_id AND k.key = 'k1'
              WHERE p.id = '{pass}' AND p.status = 'active'"
        ))
        .await,
        1
    );
    let (audit_unbalanced, audit_off) = app.ledger_audit().await;
    assert_eq!((audit_unbalanced, audit_off), (0, 0));
}
