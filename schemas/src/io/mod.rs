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

use crate::columns::{Column, ColumnKind, FileMeta, Record, Value, column_stem};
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

/// What a reader does with a column of the contract that a file lacks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Absent {
    /// The file is refused, naming the column (recordings, streams).
    #[default]
    Refuse,
    /// Every row gets the column's default ([`Defaulted`]): for files from
    /// other tools, which carry only what they measured. A column there in
    /// another unit is still refused, and so is a file with none of the
    /// columns.
    Default,
}

/// A column a file lacked, and what each row got instead.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Defaulted {
    pub column: String,
    /// In words: `the row number from 0`, `NaN (missing)`, `0`, `idle`.
    pub value: String,
}

impl std::fmt::Display for Defaulted {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "`{}` = {}", self.column, self.value)
    }
}

/// Where each column of `R` is in a file, `None` for one to default.
pub(crate) struct Located {
    pub index: Vec<Option<usize>>,
    pub defaulted: Vec<Defaulted>,
    /// What each absent column gets, decided once for the whole file.
    fill: Vec<(usize, Fill)>,
}

/// The value an absent column takes: `seq` counts rows, a number is
/// missing (NaN), anything else is the frame type's default.
#[derive(Debug, Clone, Copy)]
enum Fill {
    RowNumber,
    Value(Value),
}

impl Fill {
    fn of<R: Record>(c: usize) -> Self {
        let col = &R::columns()[c];
        match col.kind {
            ColumnKind::U64 if col.name == "seq" => Fill::RowNumber,
            ColumnKind::F64 => Fill::Value(Value::F64(f64::NAN)),
            _ => Fill::Value(R::default().get(c)),
        }
    }

    fn words(self) -> String {
        match self {
            Fill::RowNumber => "the row number from 0".into(),
            Fill::Value(Value::F64(v)) if v.is_nan() => "NaN (missing)".into(),
            Fill::Value(v) => csv::format_cell(v),
        }
    }
}

impl Located {
    /// Sets every absent column of `frame`, row `row` (from 0) of the file.
    pub fn fill_absent<R: Record>(&self, frame: &mut R, row: u64) {
        for &(c, fill) in &self.fill {
            frame.set(
                c,
                match fill {
                    Fill::RowNumber => Value::U64(row),
                    Fill::Value(v) => v,
                },
            );
        }
    }
}

/// Reads a frame file, choosing the format by extension (`.parquet`, `.csv`).
pub fn read_frames<R: Record>(path: &Path) -> Result<Vec<R>, SchemaError> {
    read_frames_with(path, Absent::Refuse).map(|(f, _)| f)
}

/// [`read_frames`] with a policy for absent columns; also says which
/// columns were defaulted.
pub fn read_frames_with<R: Record>(path: &Path, absent: Absent) -> Result<(Vec<R>, Vec<Defaulted>), SchemaError> {
    match path.extension().and_then(|e| e.to_str()) {
        Some("csv") => csv::read_csv_with(path, absent),
        Some("parquet") | Some("pq") => {
            let mut reader = parquet::ParquetFrames::<R>::open_with(path, absent)?;
            let mut out = Vec::new();
            while reader.next_chunk(&mut out)? {}
            Ok((out, reader.defaulted().to_vec()))
        }
        _ => Err(SchemaError::Invalid {
            path: path.to_path_buf(),
            field: "file name".into(),
            message: "unknown format: name the file *.parquet or *.csv".into(),
        }),
    }
}

/// Finds each expected column among `names`; the error names the first one
/// missing (unless `absent` defaults it), and says so when it is there in
/// another unit.
pub(crate) fn locate_columns<R: Record>(path: &Path, names: &[&str], absent: Absent) -> Result<Located, SchemaError> {
    let mut located = Located { index: Vec::new(), defaulted: Vec::new(), fill: Vec::new() };
    let mut first_missing = None;
    for (c, col) in R::columns().iter().enumerate() {
        if let Some(i) = names.iter().position(|n| *n == col.name) {
            located.index.push(Some(i));
            continue;
        }
        let e = missing::<R>(path, col, names);
        if absent == Absent::Refuse || matches!(e, SchemaError::WrongUnit { .. }) {
            return Err(e);
        }
        first_missing.get_or_insert(e);
        let fill = Fill::of::<R>(c);
        located.index.push(None);
        located.fill.push((c, fill));
        located.defaulted.push(Defaulted { column: col.name.clone(), value: fill.words() });
    }
    // Defaults stand in for what a file does not measure, never for the
    // measurement itself.
    let fields: Vec<usize> = (0..R::columns().len()).filter(|&c| R::columns()[c].unit == "nT").collect();
    if !fields.is_empty() && fields.iter().all(|&c| located.index[c].is_none()) {
        return Err(SchemaError::NoFieldColumns {
            path: path.to_path_buf(),
            schema: R::SCHEMA_NAME,
            expected: fields.iter().map(|&c| R::columns()[c].name.as_str()).collect::<Vec<_>>().join(", "),
            found: names.join(","),
        });
    }
    match first_missing {
        Some(e) if located.index.iter().all(Option::is_none) => Err(e),
        _ => Ok(located),
    }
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
