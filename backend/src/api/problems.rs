//! The one place where the concepts' refusals become HTTP problems: each domain error enum
//! (`PurchaseError`, `LedgerError`, ...) maps here to a status code, a problem type and the field
//! it concerns. Services return their own errors and know nothing of HTTP; handlers turn them into
//! [`AppError`] with `?`. Nothing imports this module: trait impls are visible crate-wide.

use axum::http::StatusCode;

use crate::api::error::AppError;
use crate::domain::ledger::LedgerError;
use crate::domain::FieldError;
use crate::simulate::SimError;

fn problem(
    status: StatusCode,
    kind: &'static str,
    field: Option<&str>,
    detail: String,
) -> AppError {
    AppError::Conflict {
        status,
        kind,
        detail,
        field: field.map(str::to_string),
    }
}

/// Another concept's error carried whole (as `anyhow::Error`) through a service (the
/// `Upstream` / `Internal` variants): it keeps its own mapping (an `AppError` as it is, a
/// database error, a refused field, every concept's error enum); anything else is a 500.
fn carried(e: anyhow::Error) -> AppError {
    macro_rules! try_as {
        ($e:ident, $($t:ty),+) => {{
            $(let $e = match $e.downcast::<$t>() {
                Ok(x) => return x.into(),
                Err(e) => e,
            };)+
            $e
        }};
    }
    let e = match e.downcast::<AppError>() {
        Ok(e) => return e,
        Err(e) => e,
    };
    use crate::domain::*;
    let e = try_as!(
        e,
        sqlx::Error,
        FieldError,
        LedgerError,
        auth::AuthError,
        vehicles::VehicleError,
        low_income::LowIncomeError,
        payments::PaymentError,
        reports::ReportError,
        cities::CityError,
        zones::ZoneError,
        tiers::TierError,
        quotes::QuoteError,
        passes::PurchaseError,
        route_passes::RouteError,
        delay_tables::DelayTableError,
        forecasts::ForecastError,
        zone_hours::ZoneHourError,
        settlement::SettlementError,
        policy::PolicyError,
        grants::GrantError,
        entitlements::EntitlementError,
        pricing::PricingError
    );
    AppError::Internal(e)
}

impl From<LedgerError> for AppError {
    fn from(e: LedgerError) -> Self {
        match e {
            LedgerError::InsufficientFunds => problem(
                StatusCode::PAYMENT_REQUIRED,
                "insufficient-balance",
                None,
                "the wallet balance does not cover this amount; top up first".into(),
            ),
            LedgerError::Unbalanced(s) => {
                AppError::Internal(anyhow::anyhow!("unbalanced ledger transaction (sum {s})"))
            }
            LedgerError::Db(e) => e.into(),
        }
    }
}

impl From<FieldError> for AppError {
    fn from(e: FieldError) -> Self {
        AppError::invalid(e.field, e.detail)
    }
}

impl From<SimError> for AppError {
    fn from(e: SimError) -> Self {
        let detail = e.to_string();
        match e {
            SimError::Invalid(f) => f.into(),
            SimError::ClockNotSimulated => AppError::conflict("clock-not-simulated", detail),
            SimError::AlreadyRunning => AppError::conflict("simulation-running", detail),
            SimError::NotRunning => AppError::conflict("not-running", detail),
            SimError::NotFound => AppError::not_found("simulation"),
            SimError::Db(e) => e.into(),
            SimError::Failed(e) => AppError::Internal(e),
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Accounts and money: auth, sessions, audit, wallet, vehicles, low income, payments, statements,
// reports.
// ---------------------------------------------------------------------------------------------

use crate::domain::auth::AuthError;
use crate::domain::low_income::LowIncomeError;
use crate::domain::payments::PaymentError;
use crate::domain::reports::ReportError;
use crate::domain::vehicles::VehicleError;

impl From<AuthError> for AppError {
    fn from(e: AuthError) -> Self {
        let detail = e.to_string();
        match e {
            AuthError::Invalid(e) => e.into(),
            AuthError::EmailTaken => {
                problem(StatusCode::CONFLICT, "email-taken", Some("email"), detail)
            }
            AuthError::Busy => AppError::Busy { retry_after_s: 2 },
            AuthError::Db(e) => e.into(),
            AuthError::Internal(e) => AppError::Internal(e),
        }
    }
}

impl From<VehicleError> for AppError {
    fn from(e: VehicleError) -> Self {
        let detail = e.to_string();
        match e {
            VehicleError::Invalid(e) => e.into(),
            VehicleError::PlateRegistered(_) => problem(
                StatusCode::CONFLICT,
                "plate-registered",
                Some("plate"),
                detail,
            ),
            VehicleError::NotFound => AppError::not_found("vehicle"),
            VehicleError::Db(e) => e.into(),
            VehicleError::Internal(e) => carried(e),
        }
    }
}

impl From<LowIncomeError> for AppError {
    fn from(e: LowIncomeError) -> Self {
        let detail = e.to_string();
        match e {
            LowIncomeError::UnknownUser => AppError::not_found("user"),
            LowIncomeError::NotADriver(_) => {
                problem(StatusCode::CONFLICT, "not-a-driver", Some("id"), detail)
            }
            LowIncomeError::Db(e) => e.into(),
        }
    }
}

impl From<PaymentError> for AppError {
    fn from(e: PaymentError) -> Self {
        let detail = e.to_string();
        match e {
            PaymentError::Invalid(e) => e.into(),
            PaymentError::KeyReused => problem(
                StatusCode::UNPROCESSABLE_ENTITY,
                "idempotency-key-reused",
                Some("Idempotency-Key"),
                detail,
            ),
            PaymentError::UnknownTopUp => AppError::not_found("top-up"),
            PaymentError::BadSignature(why) => {
                AppError::bad_request(Some("PP-Signature".into()), why)
            }
            PaymentError::Ledger(e) => e.into(),
            PaymentError::Db(e) => e.into(),
        }
    }
}

impl From<ReportError> for AppError {
    fn from(e: ReportError) -> Self {
        match e {
            ReportError::Db(e) => e.into(),
            ReportError::Internal(e) => carried(e),
        }
    }
}

// (end of accounts and money)

// ---------------------------------------------------------------------------------------------
// Buying: zones, cities, tiers, quotes, passes, one-step purchases, route passes.
// ---------------------------------------------------------------------------------------------

use crate::domain::cities::CityError;
use crate::domain::passes::PurchaseError;
use crate::domain::quotes::QuoteError;
use crate::domain::route_passes::{RouteError, ZoneRefusal};
use crate::domain::tiers::TierError;
use crate::domain::zones::ZoneError;

impl From<ZoneError> for AppError {
    fn from(e: ZoneError) -> Self {
        use ZoneError as Z;
        let detail = e.to_string();
        match e {
            Z::UnknownZone => AppError::not_found("zone"),
            Z::UnknownSlot => AppError::not_found("slot"),
            Z::CapacityBelowSold => problem(
                StatusCode::CONFLICT,
                "capacity-below-sold",
                Some("capacity"),
                detail,
            ),
            Z::SlotHasSales { .. } => problem(
                StatusCode::CONFLICT,
                "slot-has-sales",
                Some("status"),
                detail,
            ),
            Z::Invalid(e) => e.into(),
            Z::Tier(e) => e.into(),
            Z::Db(e) => e.into(),
            Z::Internal(e) => carried(e),
        }
    }
}

impl From<CityError> for AppError {
    fn from(e: CityError) -> Self {
        match e {
            CityError::Invalid(e) => e.into(),
            CityError::Db(e) => e.into(),
        }
    }
}

impl From<TierError> for AppError {
    fn from(e: TierError) -> Self {
        match e {
            TierError::CapacityBelowSold(detail) => problem(
                StatusCode::CONFLICT,
                "capacity-below-sold",
                Some("tiers"),
                detail,
            ),
            TierError::Db(e) => e.into(),
            TierError::Internal(e) => carried(e),
        }
    }
}

impl From<QuoteError> for AppError {
    fn from(e: QuoteError) -> Self {
        use QuoteError as Q;
        let detail = e.to_string();
        match e {
            Q::Invalid(e) => e.into(),
            Q::UnknownVehicle => problem(
                StatusCode::UNPROCESSABLE_ENTITY,
                "unknown-vehicle",
                Some("vehicle_id"),
                detail,
            ),
            Q::AlreadyEntitled(_) => {
                problem(StatusCode::CONFLICT, "already-entitled", None, detail)
            }
            Q::NoSlot => problem(StatusCode::NOT_FOUND, "not-found", Some("start"), detail),
            Q::NotOnSale => problem(StatusCode::CONFLICT, "not-on-sale", Some("start"), detail),
            Q::SlotOver => problem(StatusCode::CONFLICT, "slot-over", Some("start"), detail),
            Q::SoldOut => problem(StatusCode::CONFLICT, "sold-out", None, detail),
            Q::Db(e) => e.into(),
        }
    }
}

impl From<PurchaseError> for AppError {
    fn from(e: PurchaseError) -> Self {
        use PurchaseError as P;
        let detail = e.to_string();
        match e {
            P::BadQuoteId => AppError::invalid("quote_id", "expected a UUID"),
            P::UnknownQuote => {
                problem(StatusCode::NOT_FOUND, "not-found", Some("quote_id"), detail)
            }
            P::QuoteUsed => problem(StatusCode::CONFLICT, "quote-used", None, detail),
            P::QuoteExpired => problem(StatusCode::GONE, "quote-expired", None, detail),
            P::NotOnSale => problem(StatusCode::CONFLICT, "not-on-sale", None, detail),
            P::VehicleRemoved => problem(
                StatusCode::CONFLICT,
                "vehicle-removed",
                Some("quote_id"),
                detail,
            ),
            P::AlreadyEntitled(_) => {
                problem(StatusCode::CONFLICT, "already-entitled", None, detail)
            }
            P::Invalid(e) => e.into(),
            P::BadIdempotencyKey(why) => AppError::bad_request(Some("Idempotency-Key".into()), why),
            P::UnknownVehicle => problem(
                StatusCode::UNPROCESSABLE_ENTITY,
                "unknown-vehicle",
                Some("vehicle_id"),
                detail,
            ),
            P::NoSlot => problem(StatusCode::NOT_FOUND, "not-found", Some("start"), detail),
            P::SlotOver => problem(StatusCode::CONFLICT, "slot-over", Some("start"), detail),
            P::SoldOut => problem(StatusCode::CONFLICT, "sold-out", None, detail),
            P::PriceAboveMax {
                price_cents,
                max_price_cents,
            } => AppError::PriceAboveMax {
                price_cents,
                max_price_cents,
            },
            P::KeyReused => problem(
                StatusCode::UNPROCESSABLE_ENTITY,
                "idempotency-key-reused",
                Some("Idempotency-Key"),
                detail,
            ),
            P::InsufficientFunds => LedgerError::InsufficientFunds.into(),
            P::UnknownPass => AppError::not_found("pass"),
            P::AlreadyCancelled => problem(StatusCode::CONFLICT, "already-cancelled", None, detail),
            P::SlotStarted => problem(StatusCode::CONFLICT, "slot-started", None, detail),
            P::Route(e) => e.into(),
            P::Ledger(e) => e.into(),
            P::Db(e) => e.into(),
            P::Internal(what) => AppError::Internal(anyhow::anyhow!(what)),
        }
    }
}

/// The status and problem type of a route refused for some of its zones.
fn zone_refusal_problem(r: ZoneRefusal) -> (StatusCode, &'static str) {
    match r {
        ZoneRefusal::Unknown => (StatusCode::UNPROCESSABLE_ENTITY, "invalid-field"),
        ZoneRefusal::NoSlot => (StatusCode::NOT_FOUND, "not-found"),
        ZoneRefusal::NotOnSale => (StatusCode::CONFLICT, "not-on-sale"),
        ZoneRefusal::Over => (StatusCode::CONFLICT, "slot-over"),
        ZoneRefusal::Entitled => (StatusCode::CONFLICT, "already-entitled"),
        ZoneRefusal::SoldOut => (StatusCode::CONFLICT, "sold-out"),
    }
}

impl From<RouteError> for AppError {
    fn from(e: RouteError) -> Self {
        use RouteError as R;
        let detail = e.to_string();
        match e {
            R::Invalid(e) => e.into(),
            R::UnknownVehicle => problem(
                StatusCode::UNPROCESSABLE_ENTITY,
                "unknown-vehicle",
                Some("vehicle_id"),
                detail,
            ),
            R::Zones {
                refusal,
                zones,
                detail,
            } => {
                let (status, kind) = zone_refusal_problem(refusal);
                AppError::Zones {
                    status,
                    kind,
                    detail,
                    zones,
                }
            }
            R::UnknownRoute => AppError::not_found("route"),
            R::QuoteUsed => problem(StatusCode::CONFLICT, "quote-used", None, detail),
            R::QuoteExpired => problem(StatusCode::GONE, "quote-expired", None, detail),
            R::VehicleRemoved => problem(
                StatusCode::CONFLICT,
                "vehicle-removed",
                Some("quote_id"),
                detail,
            ),
            R::KeyReused => problem(
                StatusCode::UNPROCESSABLE_ENTITY,
                "idempotency-key-reused",
                Some("Idempotency-Key"),
                detail,
            ),
            R::InsufficientFunds => LedgerError::InsufficientFunds.into(),
            R::AlreadyCancelled => problem(StatusCode::CONFLICT, "already-cancelled", None, detail),
            R::SlotStarted => problem(StatusCode::CONFLICT, "slot-started", None, detail),
            R::Concurrent => problem(StatusCode::CONFLICT, "retry", None, detail),
            R::Ledger(e) => e.into(),
            R::Db(e) => e.into(),
            R::Internal(what) => AppError::Internal(anyhow::anyhow!(what)),
        }
    }
}

// (end of buying)

// ---------------------------------------------------------------------------------------------
// Controllers, pricing and settlement: entitlements, grants, policy, pricing, forecasts, sweeps,
// delay tables, jobs, zone-hours, settlement, monitoring.
// ---------------------------------------------------------------------------------------------

use crate::domain::delay_tables::DelayTableError;
use crate::domain::forecasts::ForecastError;
use crate::domain::settlement::SettlementError;
use crate::domain::zone_hours::ZoneHourError;

impl From<DelayTableError> for AppError {
    fn from(e: DelayTableError) -> Self {
        match e {
            DelayTableError::Db(e) => e.into(),
            DelayTableError::Internal(e) => AppError::Internal(e),
            DelayTableError::Shared(e) => shared_delay_table_error(e),
        }
    }
}

/// The error of a delay table's single flight: the last holder gets it whole; the others the
/// database's unavailability where it is one, else an internal error with its message.
fn shared_delay_table_error(e: std::sync::Arc<DelayTableError>) -> AppError {
    match std::sync::Arc::try_unwrap(e) {
        Ok(e) => e.into(),
        Err(e) => match &*e {
            DelayTableError::Db(db) if db_unavailable(db) => AppError::Unavailable,
            DelayTableError::Shared(inner) => shared_delay_table_error(inner.clone()),
            other => AppError::Internal(anyhow::anyhow!("{other}")),
        },
    }
}

/// Whether a database error means the database is away (as `From<sqlx::Error> for AppError`
/// decides: `AppError::Unavailable`).
fn db_unavailable(e: &sqlx::Error) -> bool {
    match e {
        sqlx::Error::PoolTimedOut
        | sqlx::Error::PoolClosed
        | sqlx::Error::Io(_)
        | sqlx::Error::Tls(_) => true,
        sqlx::Error::Database(db) => matches!(
            db.code().as_deref(),
            Some("57P01" | "57P02" | "57P03" | "08000" | "08003" | "08006")
        ),
        _ => false,
    }
}

impl From<ForecastError> for AppError {
    fn from(e: ForecastError) -> Self {
        match e {
            ForecastError::Db(e) => e.into(),
            ForecastError::Internal(e) => AppError::Internal(e),
        }
    }
}

impl From<ZoneHourError> for AppError {
    fn from(e: ZoneHourError) -> Self {
        match e {
            ZoneHourError::Db(e) => e.into(),
            ZoneHourError::Internal(e) => AppError::Internal(e),
        }
    }
}

impl From<SettlementError> for AppError {
    fn from(e: SettlementError) -> Self {
        let detail = e.to_string();
        match e {
            SettlementError::SlotOpen { .. } => {
                problem(StatusCode::CONFLICT, "slot-open", Some("start"), detail)
            }
            SettlementError::UnknownSlot => AppError::not_found("slot"),
            SettlementError::Ledger(e) => e.into(),
            SettlementError::Db(e) => e.into(),
            SettlementError::Internal(e) => AppError::Internal(e),
        }
    }
}

use crate::domain::policy::PolicyError;

impl From<PolicyError> for AppError {
    fn from(e: PolicyError) -> Self {
        match e {
            PolicyError::Invalid(e) => e.into(),
            PolicyError::UnknownZone => AppError::not_found("zone"),
            PolicyError::Db(e) => e.into(),
            PolicyError::Upstream(e) => carried(e),
        }
    }
}

use crate::domain::grants::GrantError;

impl From<GrantError> for AppError {
    fn from(e: GrantError) -> Self {
        match e {
            GrantError::Invalid(e) => e.into(),
            GrantError::UnknownGrant => AppError::not_found("grant"),
            GrantError::Db(e) => e.into(),
            GrantError::Upstream(e) => carried(e),
        }
    }
}

use crate::domain::entitlements::EntitlementError;

impl From<EntitlementError> for AppError {
    fn from(e: EntitlementError) -> Self {
        match e {
            EntitlementError::Invalid(e) => e.into(),
            EntitlementError::UnknownZone => AppError::not_found("zone"),
            EntitlementError::UnknownDevice => AppError::not_found("device"),
            EntitlementError::Db(e) => e.into(),
            EntitlementError::Upstream(e) => carried(e),
        }
    }
}

use crate::domain::pricing::PricingError;

impl From<PricingError> for AppError {
    fn from(e: PricingError) -> Self {
        use PricingError as P;
        let detail = e.to_string();
        match e {
            P::Invalid(e) => e.into(),
            P::Infeasible(_) => problem(StatusCode::CONFLICT, "policy-infeasible", None, detail),
            P::UnknownRun => AppError::not_found("pricing run"),
            P::UnknownZone => AppError::not_found("zone"),
            P::AlreadyPublished => problem(StatusCode::CONFLICT, "already-published", None, detail),
            P::CapacityBelowSold { .. } => problem(
                StatusCode::CONFLICT,
                "capacity-below-sold",
                Some("capacity"),
                detail,
            ),
            P::DelayTable(e) => e.into(),
            P::Tier(e) => e.into(),
            P::Db(e) => e.into(),
            P::Internal(e) => AppError::Internal(e),
            P::Upstream(e) => carried(e),
        }
    }
}

// (end of controllers, pricing and settlement)
