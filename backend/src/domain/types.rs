//! Domain newtypes that parse once at the edge: `Plate`, `Cents`, `ZoneCode`, `SlotStart`, `Role`;
//! and the status enums of the tables' `status` columns (`SlotStatus`, `PassStatus`, ...).

use chrono::{DateTime, Duration, Timelike, Utc};
use serde::{Deserialize, Serialize};
use std::fmt;

/// A licence plate, normalized: upper case, spaces and dashes removed, 2-10 of `A-Z0-9`.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize)]
pub struct Plate(String);

impl Plate {
    pub fn parse(raw: &str) -> Result<Plate, String> {
        if raw.len() > 64 {
            return Err("a plate has at most 10 characters".into());
        }
        let norm: String = raw
            .chars()
            .filter(|c| !matches!(c, ' ' | '-'))
            .flat_map(|c| c.to_uppercase())
            .collect();
        if norm.len() < 2 || norm.len() > 10 {
            return Err(format!(
                "a plate has 2 to 10 letters or digits (got {})",
                norm.chars().count()
            ));
        }
        if !norm
            .chars()
            .all(|c| c.is_ascii_uppercase() || c.is_ascii_digit())
        {
            return Err(
                "a plate holds only letters A-Z and digits 0-9 (spaces and dashes are ignored)"
                    .into(),
            );
        }
        Ok(Plate(norm))
    }
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl fmt::Display for Plate {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

/// An amount of money in integer US cents.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize, Default,
)]
pub struct Cents(pub i64);

impl fmt::Display for Cents {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let sign = if self.0 < 0 { "-" } else { "" };
        let a = self.0.unsigned_abs();
        write!(f, "{sign}${}.{:02}", a / 100, a % 100)
    }
}

/// A zone code: 1-16 of `A-Z0-9-`, starting with a letter or digit (stored upper case).
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize)]
pub struct ZoneCode(String);

impl ZoneCode {
    pub fn parse(raw: &str) -> Result<ZoneCode, String> {
        let up = raw.trim().to_ascii_uppercase();
        let ok = !up.is_empty()
            && up.len() <= 16
            && up
                .chars()
                .all(|c| c.is_ascii_uppercase() || c.is_ascii_digit() || c == '-')
            && !up.starts_with('-');
        if ok {
            Ok(ZoneCode(up))
        } else {
            Err("a zone code has 1 to 16 letters, digits or dashes".into())
        }
    }
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl fmt::Display for ZoneCode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

/// The start of an hourly slot: a UTC instant on the full hour.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
pub struct SlotStart(DateTime<Utc>);

impl SlotStart {
    pub fn parse(raw: &str) -> Result<SlotStart, String> {
        let t = DateTime::parse_from_rfc3339(raw.trim())
            .map_err(|e| format!("not an RFC 3339 timestamp ({e})"))?;
        Self::from_datetime(t.with_timezone(&Utc))
    }
    pub fn from_datetime(t: DateTime<Utc>) -> Result<SlotStart, String> {
        if t.minute() != 0 || t.second() != 0 || t.nanosecond() != 0 {
            return Err("a slot starts on the full hour (e.g. 2026-12-14T08:00:00Z)".into());
        }
        Ok(SlotStart(t))
    }
    /// The slot containing instant `t`.
    pub fn containing(t: DateTime<Utc>) -> SlotStart {
        let secs = t.timestamp().div_euclid(3600) * 3600;
        SlotStart(DateTime::from_timestamp(secs, 0).expect("in range"))
    }
    pub fn at(&self) -> DateTime<Utc> {
        self.0
    }
    pub fn end(&self) -> DateTime<Utc> {
        self.0 + Duration::hours(1)
    }
}

/// Parse an RFC 3339 timestamp (for query and body fields).
pub fn parse_instant(raw: &str) -> Result<DateTime<Utc>, String> {
    DateTime::parse_from_rfc3339(raw.trim())
        .map(|t| t.with_timezone(&Utc))
        .map_err(|e| format!("not an RFC 3339 timestamp ({e})"))
}

/// Parse a calendar date `YYYY-MM-DD`.
pub fn parse_date(raw: &str) -> Result<chrono::NaiveDate, String> {
    chrono::NaiveDate::parse_from_str(raw.trim(), "%Y-%m-%d")
        .map_err(|_| "expected a date YYYY-MM-DD".to_string())
}

/// A user's role.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    Driver,
    Admin,
    Finance,
}

impl Role {
    pub fn as_str(&self) -> &'static str {
        match self {
            Role::Driver => "driver",
            Role::Admin => "admin",
            Role::Finance => "finance",
        }
    }
    pub fn parse(s: &str) -> Result<Role, String> {
        match s {
            "driver" => Ok(Role::Driver),
            "admin" => Ok(Role::Admin),
            "finance" => Ok(Role::Finance),
            _ => Err(format!("unknown role {s:?} (driver, admin or finance)")),
        }
    }
}

/// A `status` column's values as a Rust enum: stored as the column's text (each table's CHECK
/// constraint allows exactly these values), shown in the API as the same lowercase text.
macro_rules! status_enum {
    ($(#[$doc:meta])* $name:ident { $($variant:ident => $text:literal),+ $(,)? }) => {
        $(#[$doc])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, sqlx::Type, utoipa::ToSchema)]
        #[sqlx(type_name = "text", rename_all = "lowercase")]
        #[serde(rename_all = "lowercase")]
        pub enum $name {
            $($variant),+
        }

        impl $name {
            pub fn as_str(self) -> &'static str {
                match self {
                    $($name::$variant => $text),+
                }
            }
        }

        impl fmt::Display for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(self.as_str())
            }
        }
    };
}

status_enum!(
    /// `slots.status`: priced but not on sale, on sale, or withdrawn.
    SlotStatus { Draft => "draft", Published => "published", Closed => "closed" }
);
status_enum!(
    /// `quotes.status` and `route_quotes.status`: held, bought, or given back.
    QuoteStatus { Open => "open", Used => "used", Expired => "expired" }
);
status_enum!(
    /// `passes.status`.
    PassStatus { Active => "active", Cancelled => "cancelled" }
);
status_enum!(
    /// `pricing_runs.status`.
    RunStatus { Draft => "draft", Published => "published" }
);
status_enum!(
    /// `jobs.status`: the queue's states.
    JobStatus { Queued => "queued", Running => "running", Done => "done", Failed => "failed" }
);
status_enum!(
    /// `rebates.status`: paid to a verified plate's wallet, held for an unverified plate, paid
    /// later on verification, or lapsed.
    RebateStatus { Paid => "paid", Unclaimed => "unclaimed", Claimed => "claimed", Expired => "expired" }
);
status_enum!(
    /// `sim_runs.status`: a simulated day.
    SimRunStatus { Running => "running", Done => "done", Cancelled => "cancelled", Failed => "failed" }
);
status_enum!(
    /// `top_ups.status`.
    TopUpStatus { Pending => "pending", Succeeded => "succeeded", Failed => "failed" }
);

/// A request field the domain refuses, with its rule in words. The API answers 422 naming the
/// field ([`crate::api::problems`]); a concept's error enum wraps it (`Invalid(FieldError)`).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{detail}")]
pub struct FieldError {
    pub field: String,
    pub detail: String,
}

impl FieldError {
    pub fn new(field: impl Into<String>, detail: impl Into<String>) -> Self {
        FieldError {
            field: field.into(),
            detail: detail.into(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn plates_normalize() {
        assert_eq!(Plate::parse("ny-12 ab").unwrap().as_str(), "NY12AB");
        assert!(Plate::parse("A").is_err());
        assert!(Plate::parse("ABCDEFGHIJK").is_err());
        assert!(Plate::parse("AB_12").is_err());
        assert!(Plate::parse("ÄB12").is_err());
        assert!(Plate::parse("--").is_err());
    }

    #[test]
    fn slot_start_must_be_on_the_hour() {
        assert!(SlotStart::parse("2026-12-14T08:00:00Z").is_ok());
        assert!(SlotStart::parse("2026-12-14T08:30:00Z").is_err());
        assert!(SlotStart::parse("2026-12-14T10:00:00+02:00").is_ok());
        assert!(SlotStart::parse("yesterday").is_err());
        let t = parse_instant("2026-12-14T08:59:59Z").unwrap();
        assert_eq!(
            SlotStart::containing(t),
            SlotStart::parse("2026-12-14T08:00:00Z").unwrap()
        );
    }

    #[test]
    fn cents_display() {
        assert_eq!(Cents(12345).to_string(), "$123.45");
        assert_eq!(Cents(-5).to_string(), "-$0.05");
    }

    proptest! {
        #[test]
        fn plate_parser_never_panics_and_output_is_canonical(s in ".{0,40}") {
            if let Ok(p) = Plate::parse(&s) {
                let v = p.as_str();
                prop_assert!(v.len() >= 2 && v.len() <= 10);
                prop_assert!(v.chars().all(|c| c.is_ascii_uppercase() || c.is_ascii_digit()));
                // Parsing is idempotent.
                prop_assert_eq!(Plate::parse(v).unwrap(), p.clone());
            }
        }
    }
}
