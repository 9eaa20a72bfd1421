//! Errors of the schemas crate. Every variant names the file and, where
//! there is one, the row and column, and says what was expected.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum SchemaError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },

    #[cfg(feature = "io")]
    #[error(
        "{path}: not a readable Parquet file ({source}); a file whose writer was killed has no footer: recover it from its part files"
    )]
    Parquet { path: PathBuf, source: parquet::errors::ParquetError },

    #[cfg(feature = "io")]
    #[error("{path}: cannot write: {source}")]
    Write { path: PathBuf, source: parquet::errors::ParquetError },

    #[cfg(feature = "io")]
    #[error("{path}: {source}")]
    Arrow { path: PathBuf, source: arrow_schema::ArrowError },

    #[error(
        "{path}: missing column `{column}` ({expected}); a {schema} file needs the columns {all}. A file with other column names or units converts with `magpipe convert IN OUT --map SRC=DST,… --scale UNIT`"
    )]
    MissingColumn { path: PathBuf, column: String, expected: String, schema: &'static str, all: String },

    #[error(
        "{path}: none of the field columns of a {schema} file ({expected}) is there; the file has {found}. Rename and scale them: `magpipe convert IN OUT --map SRC=DST,… --scale UNIT`"
    )]
    NoFieldColumns { path: PathBuf, schema: &'static str, expected: String, found: String },

    #[error(
        "{path}: column `{found}` is in the wrong unit: expected `{column}` in {expected_unit}; convert it (1 µT = 1000 nT, 1 G = 100000 nT) and rename the column: `magpipe convert IN OUT --map {found}={column} --scale UNIT`"
    )]
    WrongUnit { path: PathBuf, column: String, found: String, expected_unit: &'static str },

    #[error("{path}: column `{column}` has type {found}, expected {expected}")]
    WrongType { path: PathBuf, column: String, found: String, expected: String },

    #[error("{path}: row {row}, column `{column}`: `{value}` is not {expected}")]
    BadValue { path: PathBuf, row: u64, column: String, value: String, expected: &'static str },

    #[error("{path}: row {row} (line {line}): {message}")]
    BrokenRow { path: PathBuf, row: u64, line: u64, message: String },

    #[error("{path}: {source}")]
    Toml { path: PathBuf, source: toml::de::Error },

    #[error("{path}: {field}: {message}")]
    Invalid { path: PathBuf, field: String, message: String },
}

pub type Result<T, E = SchemaError> = std::result::Result<T, E>;
