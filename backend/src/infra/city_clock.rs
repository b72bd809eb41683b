//! The city's own clock: its time zone (`PP_CITY_TZ`, IANA name, default `America/New_York`).
//!
//! Storage and the API's instants are UTC; everything a person reads or picks is local:
//! a pricing day is a local day (23 or 25 hours when daylight saving starts or ends), the demand
//! profile's hour of a slot is its local hour, `?date=` names a local day, and pages, receipts,
//! reports and CSVs show local times with the zone's abbreviation (`EST`, `EDT`).
//!
//! Slots stay whole UTC hours. The slots of a local day are the whole UTC hours whose local date
//! is that day: 24 on an ordinary day, 23 when the clocks go forward, 25 when they go back (in a
//! zone with a fractional offset they start at :30 or :45 local time).

use chrono::{DateTime, Duration, NaiveDate, Offset, TimeZone, Timelike, Utc};
use chrono_tz::Tz;

/// The time zone of a city that sets none.
pub const DEFAULT_TZ: &str = "America/New_York";

/// The city's time zone, parsed once from the configuration.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CityTz(Tz);

/// One slot of a local day: its UTC start and its local clock hour (0..=23), the hour of the
/// demand profile that applies to it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LocalHour {
    pub start: DateTime<Utc>,
    pub hour: u32,
}

impl Default for CityTz {
    fn default() -> CityTz {
        CityTz(chrono_tz::America::New_York)
    }
}

impl CityTz {
    /// Parse an IANA zone name such as `America/New_York` (case-sensitive, as in the database).
    pub fn parse(name: &str) -> Result<CityTz, String> {
        name.trim().parse::<Tz>().map(CityTz).map_err(|_| {
            format!(
                "unknown time zone {name:?}: give an IANA zone name such as {DEFAULT_TZ} or Europe/Paris"
            )
        })
    }

    /// The zone's IANA name.
    pub fn name(&self) -> &'static str {
        self.0.name()
    }

    /// An instant on the city's clock.
    pub fn local(&self, t: DateTime<Utc>) -> DateTime<Tz> {
        t.with_timezone(&self.0)
    }

    /// The local date of an instant ("today" is `date_of(now)`).
    pub fn date_of(&self, t: DateTime<Utc>) -> NaiveDate {
        self.local(t).date_naive()
    }

    /// The local clock hour (0..=23) of an instant.
    pub fn hour_of(&self, t: DateTime<Utc>) -> u32 {
        self.local(t).hour()
    }

    /// The first instant of a local day (its local midnight, or the end of a gap that swallows
    /// midnight in zones that change their clocks at 00:00).
    pub fn day_start(&self, d: NaiveDate) -> DateTime<Utc> {
        let midnight = d.and_hms_opt(0, 0, 0).expect("midnight exists");
        match self.0.from_local_datetime(&midnight).earliest() {
            Some(t) => t.with_timezone(&Utc),
            None => {
                // In a gap: the clocks jumped over midnight. Read midnight with the offset in
                // force before the jump; that instant is the jump, the day's first instant.
                let before = self
                    .0
                    .offset_from_utc_datetime(&(midnight - Duration::days(1)))
                    .fix();
                (midnight - before).and_utc()
            }
        }
    }

    /// The UTC instants `[start, end)` of a local day.
    pub fn day_range(&self, d: NaiveDate) -> (DateTime<Utc>, DateTime<Utc>) {
        (self.day_start(d), self.day_start(d + Duration::days(1)))
    }

    /// The slots of a local day: each whole UTC hour whose local date is `d`, with its local
    /// hour, in order (23, 24 or 25 of them).
    pub fn day_hours(&self, d: NaiveDate) -> Vec<LocalHour> {
        let (from, to) = self.day_range(d);
        let secs = from.timestamp();
        let first = secs + (3600 - secs.rem_euclid(3600)) % 3600;
        let mut out = Vec::with_capacity(25);
        let mut t = DateTime::from_timestamp(first, 0).expect("in range");
        while t < to {
            out.push(LocalHour {
                start: t,
                hour: self.hour_of(t),
            });
            t += Duration::hours(1);
        }
        out
    }

    /// The first slot of local day `d` at local hour `hour` (none when the clocks skip it).
    pub fn slot_at(&self, d: NaiveDate, hour: u32) -> Option<DateTime<Utc>> {
        self.day_hours(d)
            .into_iter()
            .find(|h| h.hour == hour)
            .map(|h| h.start)
    }

    /// The instant of a local wall-clock time (a form's `datetime-local` value): the earlier one
    /// when the clocks repeat it, none when they skip it.
    pub fn from_local(&self, t: chrono::NaiveDateTime) -> Option<DateTime<Utc>> {
        use chrono::TimeZone;
        self.0
            .from_local_datetime(&t)
            .earliest()
            .map(|l| l.with_timezone(&Utc))
    }

    // ------------------------------------------------------------ the one display formatter

    /// The zone's abbreviation at an instant (`EST` or `EDT`).
    pub fn abbreviation(&self, t: DateTime<Utc>) -> String {
        self.local(t).format("%Z").to_string()
    }

    /// A date as people read it: `Sun 8 Mar 2026`.
    pub fn day_label(d: NaiveDate) -> String {
        d.format("%a %-d %b %Y").to_string()
    }

    /// A slot's hours: `08:00–09:00 EDT` (`01:00 EDT–01:00 EST` across a change of offset).
    pub fn hour_range(&self, start: DateTime<Utc>) -> String {
        let (a, b) = (self.local(start), self.local(start + Duration::hours(1)));
        let (za, zb) = (a.format("%Z").to_string(), b.format("%Z").to_string());
        if za == zb {
            format!("{}–{} {za}", a.format("%H:%M"), b.format("%H:%M"))
        } else {
            format!("{} {za}–{} {zb}", a.format("%H:%M"), b.format("%H:%M"))
        }
    }

    /// A slot's local day and hours: `Sun 8 Mar 2026 08:00–09:00 EDT`.
    pub fn when(&self, start: DateTime<Utc>) -> String {
        format!(
            "{} {}",
            CityTz::day_label(self.date_of(start)),
            self.hour_range(start)
        )
    }

    /// An instant to the second: `2026-03-08 03:00:00 EDT`.
    pub fn stamp(&self, t: DateTime<Utc>) -> String {
        self.local(t).format("%Y-%m-%d %H:%M:%S %Z").to_string()
    }

    /// An instant to the minute: `2026-03-08 03:00 EDT` (report rows, CSV cells).
    pub fn minute(&self, t: DateTime<Utc>) -> String {
        self.local(t).format("%Y-%m-%d %H:%M %Z").to_string()
    }

    /// The local clock time of an instant: `08:00` (chart labels, tables headed by the zone).
    pub fn clock_time(&self, t: DateTime<Utc>) -> String {
        self.local(t).format("%H:%M").to_string()
    }

    /// The local hour of a slot as a chart label: `08`.
    pub fn hour_label(&self, t: DateTime<Utc>) -> String {
        self.local(t).format("%H").to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ny() -> CityTz {
        CityTz::parse("America/New_York").unwrap()
    }
    fn date(s: &str) -> NaiveDate {
        NaiveDate::parse_from_str(s, "%Y-%m-%d").unwrap()
    }
    fn utc(s: &str) -> DateTime<Utc> {
        DateTime::parse_from_rfc3339(s).unwrap().with_timezone(&Utc)
    }

    #[test]
    fn the_default_is_new_york_and_bad_names_are_refused() {
        assert_eq!(CityTz::default(), ny());
        assert_eq!(ny().name(), "America/New_York");
        let e = CityTz::parse("Mars/Olympus_Mons").unwrap_err();
        assert!(e.contains("Mars/Olympus_Mons"), "{e}");
        assert!(CityTz::parse("").is_err());
    }

    #[test]
    fn an_ordinary_day_has_24_slots_in_local_hours() {
        let h = ny().day_hours(date("2026-06-15"));
        assert_eq!(h.len(), 24);
        assert_eq!(h[0].start, utc("2026-06-15T04:00:00Z"));
        assert_eq!(
            h.iter().map(|h| h.hour).collect::<Vec<_>>(),
            (0..24).collect::<Vec<_>>()
        );
        assert_eq!(
            ny().day_range(date("2026-06-15")).1,
            utc("2026-06-16T04:00:00Z")
        );
    }

    #[test]
    fn spring_forward_has_23_slots_and_no_2_am() {
        let h = ny().day_hours(date("2026-03-08"));
        assert_eq!(h.len(), 23);
        assert_eq!(h[0].start, utc("2026-03-08T05:00:00Z"));
        let hours: Vec<u32> = h.iter().map(|h| h.hour).collect();
        assert_eq!(hours[..4], [0, 1, 3, 4]);
        assert!(!hours.contains(&2));
        assert_eq!(ny().slot_at(date("2026-03-08"), 2), None);
        assert_eq!(
            ny().slot_at(date("2026-03-08"), 8),
            Some(utc("2026-03-08T12:00:00Z"))
        );
        assert_eq!(ny().hour_range(h[1].start), "01:00 EST–03:00 EDT");
    }

    #[test]
    fn fall_back_has_25_slots_and_two_1_am() {
        let h = ny().day_hours(date("2026-11-01"));
        assert_eq!(h.len(), 25);
        let hours: Vec<u32> = h.iter().map(|h| h.hour).collect();
        assert_eq!(hours[..4], [0, 1, 1, 2]);
        assert_eq!(hours[24], 23);
        assert_eq!(ny().hour_range(h[1].start), "01:00 EDT–01:00 EST");
        assert_eq!(ny().hour_range(h[2].start), "01:00–02:00 EST");
        assert_eq!(ny().stamp(h[1].start), "2026-11-01 01:00:00 EDT");
        assert_eq!(ny().stamp(h[2].start), "2026-11-01 01:00:00 EST");
    }

    #[test]
    fn local_dates_and_hours_of_instants() {
        let t = utc("2026-01-10T03:30:00Z");
        assert_eq!(ny().date_of(t), date("2026-01-09"));
        assert_eq!(ny().hour_of(t), 22);
        assert_eq!(
            ny().when(utc("2026-07-04T12:00:00Z")),
            "Sat 4 Jul 2026 08:00–09:00 EDT"
        );
        assert_eq!(
            ny().minute(utc("2026-01-10T13:00:00Z")),
            "2026-01-10 08:00 EST"
        );
    }

    #[test]
    fn a_gap_at_midnight_starts_the_day_at_the_jump() {
        // Havana moved its clocks from 00:00 to 01:00 on 8 March 2026.
        let tz = CityTz::parse("America/Havana").unwrap();
        let d = date("2026-03-08");
        let start = tz.day_start(d);
        assert_eq!(tz.date_of(start), d);
        assert_eq!(tz.date_of(start - Duration::seconds(1)), date("2026-03-07"));
        assert_eq!(tz.day_hours(d).len(), 23);
    }

    #[test]
    fn utc_days_are_24_utc_hours() {
        let tz = CityTz::parse("UTC").unwrap();
        let h = tz.day_hours(date("2026-03-08"));
        assert_eq!(h.len(), 24);
        assert_eq!(h[8].start, utc("2026-03-08T08:00:00Z"));
        assert_eq!(tz.hour_range(h[8].start), "08:00–09:00 UTC");
    }
}
