//! Readers and writers of frame streams: Parquet (the recording format) and
//! CSV (header = the column names of [`crate::columns`]).
//!
//! Both check the column contract on read: a missing column, a column in
//! another unit, a wrong type or a broken row is an error naming the file,
//! row and column.

pub mod csv;
pub mod parquet;

use std::path::Path;

use crate::columns::{Column, Record, column_stem};
use crate::error::SchemaError;

/// Reads a frame file, choosing the format by extension (`.parquet`, `.csv`).
pub fn read_frames<R: Record>(path: &Path) -> Result<Vec<R>, SchemaError> {
    match path.extension().and_then(|e| e.to_str()) {
        Some("csv") => csv::read_csv(path),
        Some("parquet") | Some("pq") => parquet::read_parquet(path).map(|(f, _)| f),
        _ => Err(SchemaError::Invalid {
            path: path.to_path_buf(),
            field: "file name".into(),
            message: "unknown format: name the file *.parquet or *.csv".into(),
        }),
    }
}

/// Finds each expected column among `names`; the error names the first one
/// missing, and says so when it is there in another unit.
pub(crate) fn locate_columns<R: Record>(path: &Path, names: &[&str]) -> Result<Vec<usize>, SchemaError> {
    R::columns()
        .iter()
        .map(|col| {
            if let Some(i) = names.iter().position(|n| *n == col.name) {
                return Ok(i);
            }
            Err(missing::<R>(path, col, names))
        })
        .collect()
}

fn missing<R: Record>(path: &Path, col: &Column, names: &[&str]) -> SchemaError {
    if let Some(found) =
        names.iter().find(|n| **n != col.name && column_stem(n) == col.stem() && col.stem() != col.name)
    {
        return SchemaError::WrongUnit {
            path: path.to_path_buf(),
            column: col.name.clone(),
            found: found.to_string(),
            expected_unit: col.unit,
        };
    }
    SchemaError::MissingColumn {
        path: path.to_path_buf(),
        column: col.name.clone(),
        expected: format!("{} in {}", col.kind.expected(), col.unit),
        schema: R::SCHEMA_NAME,
        all: R::columns().iter().map(|c| c.name.as_str()).collect::<Vec<_>>().join(","),
    }
}
