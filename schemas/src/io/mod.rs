//! Readers and writers of frame streams: Parquet (the recording format) and
//! CSV (header = the column names of [`crate::columns`]).
//!
//! Both check the column contract on read: a missing column, a column in
//! another unit, a wrong type or a broken row is an error naming the file,
//! row and column.

pub mod csv;
pub mod parquet;

use std::path::Path;

use std::sync::Arc;

use arrow_schema::{DataType, Field, Schema, SchemaRef};

use crate::columns::{Column, ColumnKind, FileMeta, Record, column_stem};
use crate::error::SchemaError;

/// The Arrow type a column is stored as.
pub fn arrow_type(kind: ColumnKind) -> DataType {
    match kind {
        ColumnKind::F64 => DataType::Float64,
        ColumnKind::U64 => DataType::UInt64,
        ColumnKind::U32 => DataType::UInt32,
        ColumnKind::Phase | ColumnKind::Name => DataType::Utf8,
    }
}

/// The Arrow schema of record type `R`, with field and file metadata.
pub fn arrow_schema<R: Record>(meta: &FileMeta) -> SchemaRef {
    let fields: Vec<Field> = R::columns()
        .iter()
        .map(|c| {
            let md = [
                ("unit".to_string(), c.unit.to_string()),
                ("frame".to_string(), c.frame.clone()),
                ("description".to_string(), c.description.clone()),
            ];
            Field::new(&c.name, arrow_type(c.kind), c.kind == ColumnKind::F64).with_metadata(md)
        })
        .collect();
    Arc::new(Schema::new_with_metadata(fields, meta.to_schema_metadata(R::SCHEMA_NAME)))
}

impl FileMeta {
    pub fn from_schema_metadata(m: &arrow_schema::Metadata) -> Self {
        let reserved =
            ["schema", "schema_version", "software_version", "instrument_id", "calibration_id", "units", "created_utc"];
        let get = |k: &str| m.get(&format!("magpipe.{k}")).cloned().unwrap_or_default();
        let extra = m
            .iter()
            .filter_map(|(k, v)| k.strip_prefix("magpipe.").map(|k| (k, v)))
            .filter(|(k, _)| !reserved.contains(k))
            .map(|(k, v)| (k.to_string(), v.clone()))
            .collect();
        Self { instrument_id: get("instrument_id"), calibration_id: get("calibration_id"), extra }
    }
}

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
