//! The built-in cities a simulated day runs on: `demo`, the demo's 12 zones, and `manhattan`, the
//! research's city at its scale: 2,862 signals (a 54 x 53 grid) cut into 318 zones of 3 x 3
//! signals. Manhattan's zones are generated deterministically: codes `MRR-CC` (block row and
//! column, from 01), 18 rows of 17 blocks and a last column of 12, and a peak demand that is
//! heaviest in midtown (a spatial weight around row 7, column 9) with a fixed per-zone jitter, so
//! zones differ instead of repeating one block 318 times. Seeding is idempotent (zones and
//! policies that exist are left alone).

use chrono::{DateTime, Utc};
use sqlx::PgConnection;

use crate::domain::FieldError;

pub const DEMO: &str = "demo";
pub const MANHATTAN: &str = "manhattan";
/// The cities a simulated day can be asked for.
pub const CITIES: [&str; 2] = [DEMO, MANHATTAN];

/// One zone of a built-in city and its policy.
#[derive(Debug, Clone, PartialEq)]
pub struct ZoneSeed {
    pub code: String,
    pub name: String,
    pub row: i32,
    pub col: i32,
    /// Urgency scenario 1-3.
    pub scenario: u8,
    /// Peak demand [veh/h].
    pub peak_flow_veh_h: f64,
    pub city_share: f64,
}

/// (code, name, row, col, scenario, peak flow, city share)
pub const DEMO_ZONES: [(&str, &str, i32, i32, u8, f64, f64); 12] = [
    ("UWS", "Upper West Side", 0, 0, 1, 250.0, 0.1),
    ("UES", "Upper East Side", 0, 2, 1, 260.0, 0.1),
    ("CPK", "Central Park South", 0, 1, 2, 220.0, 0.1),
    ("MTW", "Midtown West", 1, 0, 2, 320.0, 0.1),
    ("MTC", "Midtown Center", 1, 1, 3, 350.0, 0.1),
    ("MTE", "Midtown East", 1, 2, 2, 330.0, 0.1),
    ("CHE", "Chelsea", 2, 0, 1, 280.0, 0.1),
    ("FLA", "Flatiron", 2, 1, 2, 300.0, 0.1),
    ("GRM", "Gramercy", 2, 2, 1, 260.0, 0.1),
    ("SOH", "SoHo", 3, 0, 1, 240.0, 0.1),
    ("CHI", "Chinatown", 3, 1, 2, 270.0, 0.1),
    ("FID", "Financial District", 3, 2, 3, 310.0, 0.1),
];

/// Manhattan's signals and zones (the research's figures).
pub const MANHATTAN_SIGNALS: usize = 2_862;
pub const MANHATTAN_ZONES: usize = MANHATTAN_SIGNALS / 9;
/// Block rows, full block columns, and the blocks of the last, partial column.
const ROWS: i32 = 18;
const COLS: i32 = 17;
const LAST_COL_ROWS: i32 = MANHATTAN_ZONES as i32 - ROWS * COLS;

pub fn demo_zones() -> Vec<ZoneSeed> {
    DEMO_ZONES
        .iter()
        .map(|&(code, name, row, col, scenario, peak, share)| ZoneSeed {
            code: code.into(),
            name: name.into(),
            row,
            col,
            scenario,
            peak_flow_veh_h: peak,
            city_share: share,
        })
        .collect()
}

/// A fixed pseudo-random number in [0, 1) of a block (splitmix64 of its position).
fn jitter(row: i32, col: i32) -> f64 {
    let mut z = ((row as u64) << 32 | col as u64).wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    (z >> 11) as f64 / (1u64 << 53) as f64
}

/// Manhattan's 318 zones, in grid order (pure, deterministic).
pub fn manhattan_zones() -> Vec<ZoneSeed> {
    let mut out = Vec::with_capacity(MANHATTAN_ZONES);
    for row in 0..ROWS {
        let cols = if row < LAST_COL_ROWS { COLS + 1 } else { COLS };
        for col in 0..cols {
            // Midtown-heavy: a Gaussian weight around block (7, 9), the rest of the island at
            // 40 % of its peak, and +-8 % per zone.
            let (dr, dc) = ((row as f64 - 7.0) / 4.5, (col as f64 - 9.0) / 6.0);
            let weight = (-(dr * dr + dc * dc)).exp();
            let peak = (150.0 + 200.0 * weight) * (0.92 + 0.16 * jitter(row, col));
            let scenario = if weight > 0.6 {
                3
            } else if weight > 0.25 {
                2
            } else {
                1
            };
            out.push(ZoneSeed {
                code: format!("M{:02}-{:02}", row + 1, col + 1),
                name: format!("Manhattan block {}, {}", row + 1, col + 1),
                row,
                col,
                scenario,
                peak_flow_veh_h: (peak * 10.0).round() / 10.0,
                city_share: crate::domain::zones::DEFAULT_CITY_SHARE,
            });
        }
    }
    out
}

/// Why a city's zones cannot be given or seeded (the HTTP mapping is in [`crate::api::problems`]).
#[derive(Debug, thiserror::Error)]
pub enum CityError {
    /// An unknown city name (names `city`).
    #[error(transparent)]
    Invalid(#[from] FieldError),
    #[error(transparent)]
    Db(#[from] sqlx::Error),
}

/// The zones of a built-in city (an unknown name is a 422 naming `city`).
pub fn zones_of(city: &str) -> Result<Vec<ZoneSeed>, CityError> {
    match city {
        DEMO => Ok(demo_zones()),
        MANHATTAN => Ok(manhattan_zones()),
        other => Err(FieldError::new(
            "city",
            format!("unknown city {other:?} (one of: {})", CITIES.join(", ")),
        )
        .into()),
    }
}

/// Insert the zones and their policies that do not exist yet (the optimizer chooses gamma and
/// tau, with the non-entitled delay increase capped at 20 %). Returns how many zones were new.
pub async fn ensure_zones(
    conn: &mut PgConnection,
    zones: &[ZoneSeed],
    now: DateTime<Utc>,
) -> Result<u64, CityError> {
    let codes: Vec<&str> = zones.iter().map(|z| z.code.as_str()).collect();
    let names: Vec<&str> = zones.iter().map(|z| z.name.as_str()).collect();
    let rows: Vec<i32> = zones.iter().map(|z| z.row).collect();
    let cols: Vec<i32> = zones.iter().map(|z| z.col).collect();
    let scenarios: Vec<i16> = zones.iter().map(|z| z.scenario as i16).collect();
    let peaks: Vec<f64> = zones.iter().map(|z| z.peak_flow_veh_h).collect();
    let shares: Vec<f64> = zones.iter().map(|z| z.city_share).collect();
    let new = sqlx::query(
        "INSERT INTO zones (code, name, grid_row, grid_col, intersections, created_at, updated_at)
         SELECT c, n, r, k, 9, $5, $5 FROM UNNEST($1::text[], $2::text[], $3::int[], $4::int[]) AS t(c, n, r, k)
         ON CONFLICT (code) DO NOTHING",
    )
    .bind(&codes)
    .bind(&names)
    .bind(&rows)
    .bind(&cols)
    .bind(now)
    .execute(&mut *conn)
    .await?
    .rows_affected();
    sqlx::query(
        "INSERT INTO zone_policies (zone, scenario, tau, target_gamma, city_share, peak_flow_veh_h, max_non_entitled_delay_increase_pct, updated_at)
         SELECT c, s, NULL, NULL, sh, p, 20, $5 FROM UNNEST($1::text[], $2::smallint[], $3::float8[], $4::float8[]) AS t(c, s, sh, p)
         ON CONFLICT (zone) DO NOTHING",
    )
    .bind(&codes)
    .bind(&scenarios)
    .bind(&shares)
    .bind(&peaks)
    .bind(now)
    .execute(&mut *conn)
    .await?;
    Ok(new)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn manhattan_has_318_distinct_valid_zones_heaviest_in_midtown() {
        let z = manhattan_zones();
        assert_eq!(z.len(), 318);
        let codes: std::collections::HashSet<&str> = z.iter().map(|z| z.code.as_str()).collect();
        assert_eq!(codes.len(), 318);
        for s in &z {
            crate::domain::ZoneCode::parse(&s.code).unwrap();
            // Within the delay tables' flows (50-400 veh/h).
            assert!((100.0..=400.0).contains(&s.peak_flow_veh_h), "{s:?}");
        }
        let peak = |code: &str| z.iter().find(|s| s.code == code).unwrap().peak_flow_veh_h;
        assert!(peak("M08-10") > peak("M01-01") + 100.0);
        assert_eq!(z[0].code, "M01-01");
        assert_eq!(z.last().unwrap().code, "M18-17");
        assert_eq!(z.iter().filter(|s| s.col == 17).count(), 12);
        // Deterministic: the same city every time.
        assert_eq!(z, manhattan_zones());
    }

    #[test]
    fn an_unknown_city_is_refused() {
        assert!(zones_of("paris").is_err());
        assert_eq!(zones_of(DEMO).unwrap().len(), 12);
    }
}
