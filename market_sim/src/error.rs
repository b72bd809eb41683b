//! Error type of the market model.

use thiserror::Error;

/// Everything that can go wrong in `market_sim`.
///
/// [`MarketError::exit_code`] maps errors to process exit codes for the CLI: bad input
/// (malformed files, impossible parameters) is `2`.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum MarketError {
    /// A malformed CSV file: `file:line:column` (1-based line, 1-based column; column 0 when the
    /// error concerns the whole record).
    #[error("{file}:{line}:{column}: {message}")]
    Csv {
        file: String,
        line: u64,
        column: usize,
        message: String,
    },
    /// A file could not be read.
    #[error("{file}: {message}")]
    Io { file: String, message: String },
    /// A parameter outside its domain (e.g. gamma >= 1, negative flow, city share > 1).
    #[error("invalid parameter: {0}")]
    InvalidParameter(String),
    /// The population is empty (after the salary filter).
    #[error("empty population: no person left in the market (after the > 15 $/h salary filter)")]
    EmptyPopulation,
    /// The delay table has no usable data for the request.
    #[error("delay table: {0}")]
    MissingData(String),
}

impl MarketError {
    /// Exit code the CLI uses for this error (all are input errors: 2).
    pub fn exit_code(&self) -> i32 {
        2
    }
}

/// Shorthand result type.
pub type Result<T> = std::result::Result<T, MarketError>;
