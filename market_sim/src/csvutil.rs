//! Small CSV helpers that report `file:line:column` on every error.

use crate::error::{MarketError, Result};
use std::io::Read;

/// A parsed CSV file: header names and records with their 1-based line numbers.
pub(crate) struct Table {
    pub name: String,
    pub headers: Vec<String>,
    pub rows: Vec<(u64, csv::StringRecord)>,
}

impl Table {
    pub fn read<R: Read>(r: R, name: &str) -> Result<Table> {
        let mut rdr = csv::ReaderBuilder::new()
            .has_headers(true)
            .flexible(false)
            .trim(csv::Trim::All)
            .from_reader(r);
        let headers = rdr
            .headers()
            .map_err(|e| csv_err(name, &e))?
            .iter()
            .map(|s| s.trim_start_matches('\u{feff}').to_string())
            .collect::<Vec<_>>();
        let mut rows = Vec::new();
        for rec in rdr.records() {
            let rec = rec.map_err(|e| csv_err(name, &e))?;
            let line = rec.position().map(|p| p.line()).unwrap_or(0);
            // skip fully blank lines
            if rec.iter().all(|f| f.is_empty()) {
                continue;
            }
            rows.push((line, rec));
        }
        Ok(Table {
            name: name.to_string(),
            headers,
            rows,
        })
    }

    /// 0-based index of a required column (error at line 1 if missing).
    pub fn col(&self, column: &str) -> Result<usize> {
        self.headers
            .iter()
            .position(|h| h == column)
            .ok_or_else(|| MarketError::Csv {
                file: self.name.clone(),
                line: 1,
                column: 0,
                message: format!(
                    "missing column `{column}` (header has: {})",
                    self.headers.join(",")
                ),
            })
    }

    /// Error located at a record's line and a 0-based column index.
    pub fn err(&self, line: u64, col: usize, message: impl Into<String>) -> MarketError {
        MarketError::Csv {
            file: self.name.clone(),
            line,
            column: col + 1,
            message: format!(
                "column `{}`: {}",
                self.headers.get(col).map(String::as_str).unwrap_or("?"),
                message.into()
            ),
        }
    }

    /// A field parsed as f64; empty cells give `None` when `allow_empty`.
    pub fn f64_opt(
        &self,
        line: u64,
        rec: &csv::StringRecord,
        col: usize,
        allow_empty: bool,
    ) -> Result<Option<f64>> {
        let s = rec.get(col).unwrap_or("");
        if s.is_empty() || s.eq_ignore_ascii_case("nan") {
            if allow_empty {
                return Ok(None);
            }
            return Err(self.err(line, col, "empty value"));
        }
        match s.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(Some(v)),
            Ok(_) => Err(self.err(line, col, format!("non-finite number `{s}`"))),
            Err(_) => Err(self.err(line, col, format!("not a number: `{s}`"))),
        }
    }

    pub fn f64(&self, line: u64, rec: &csv::StringRecord, col: usize) -> Result<f64> {
        Ok(self.f64_opt(line, rec, col, false)?.expect("non-empty"))
    }

    pub fn str<'a>(&self, rec: &'a csv::StringRecord, col: usize) -> &'a str {
        rec.get(col).unwrap_or("")
    }
}

fn csv_err(name: &str, e: &csv::Error) -> MarketError {
    let (line, column) = match e.position() {
        Some(p) => (p.line(), 0),
        None => (0, 0),
    };
    let message = match e.kind() {
        csv::ErrorKind::UnequalLengths {
            expected_len, len, ..
        } => {
            format!("record has {len} fields, expected {expected_len}")
        }
        csv::ErrorKind::Io(io) => format!("I/O error: {io}"),
        csv::ErrorKind::Utf8 { err, .. } => format!("invalid UTF-8 in field {}", err.field() + 1),
        _ => e.to_string(),
    };
    let column = match e.kind() {
        csv::ErrorKind::Utf8 { err, .. } => err.field() + 1,
        _ => column,
    };
    MarketError::Csv {
        file: name.to_string(),
        line,
        column,
        message,
    }
}

/// Open a file for one of the `from_csv_reader` functions, naming it in errors.
pub fn open_file(path: &std::path::Path) -> Result<std::fs::File> {
    std::fs::File::open(path).map_err(|e| MarketError::Io {
        file: path.display().to_string(),
        message: e.to_string(),
    })
}
