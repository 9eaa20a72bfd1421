//! Parquet frames, with the column contract and [`FileMeta`] in the schema.
//!
//! Float columns are written with `BYTE_STREAM_SPLIT` and zstd level 1, no
//! dictionary (measured: the smallest files, 1.4× smaller than plain, at
//! millions of rows/s), their minimum and maximum per row group (`t_s`
//! per page too); row groups are bounded by row count so memory stays
//! bounded however long the stream.

use std::fs::File;
use std::marker::PhantomData;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::{
    Array, ArrayRef, Float32Array, Float64Array, Int32Array, Int64Array, RecordBatch, StringArray, UInt32Array,
    UInt64Array,
};
use arrow_schema::{DataType, SchemaRef};
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::basic::{Compression, Encoding, ZstdLevel};
use parquet::file::properties::{EnabledStatistics, WriterProperties};
use parquet::schema::types::ColumnPath;

use super::arrow_schema;
use crate::columns::{ColumnKind, FileMeta, Name, Record, Value, phase_name};
use crate::error::SchemaError;
use crate::frame::Phase;

/// Rows per row group unless the caller chooses.
pub const DEFAULT_ROW_GROUP_ROWS: usize = 65_536;

fn pq_err(path: &Path) -> impl Fn(parquet::errors::ParquetError) -> SchemaError + '_ {
    move |source| SchemaError::Parquet { path: path.to_path_buf(), source }
}

fn write_err(path: &Path) -> impl Fn(parquet::errors::ParquetError) -> SchemaError + '_ {
    move |source| SchemaError::Write { path: path.to_path_buf(), source }
}

fn writer_properties<R: Record>(row_group_rows: usize) -> Result<WriterProperties, SchemaError> {
    let level = ZstdLevel::try_new(1).map_err(|source| SchemaError::Parquet { path: PathBuf::new(), source })?;
    let mut b = WriterProperties::builder()
        .set_compression(Compression::ZSTD(level))
        .set_max_row_group_row_count(Some(row_group_rows.max(1)));
    for c in R::columns() {
        if c.kind == ColumnKind::F64 {
            let p = ColumnPath::from(c.name.as_str());
            b = b
                .set_column_dictionary_enabled(p.clone(), false)
                .set_column_encoding(p.clone(), Encoding::BYTE_STREAM_SPLIT);
            // Min and max per row group, not per page: a query selects by
            // time and seq (page statistics kept), rarely by a value, and
            // page statistics of every float were 5 % of the writing.
            if c.name != "t_s" {
                b = b.set_column_statistics_enabled(p, EnabledStatistics::Chunk);
            }
        }
    }
    Ok(b.build())
}

/// Frames → an Arrow record batch of `schema` (from [`arrow_schema`]).
pub fn to_record_batch<R: Record>(frames: &[R], schema: &SchemaRef) -> Result<RecordBatch, arrow_schema::ArrowError> {
    let arrays: Vec<ArrayRef> = R::columns()
        .iter()
        .enumerate()
        .map(|(c, col)| -> ArrayRef {
            match col.kind {
                ColumnKind::F64 => {
                    let mut values = Vec::with_capacity(frames.len());
                    R::f64_column(frames, c, &mut values);
                    Arc::new(Float64Array::from(values))
                }
                ColumnKind::U64 => Arc::new(UInt64Array::from_iter_values(frames.iter().map(|f| match f.get(c) {
                    Value::U64(v) => v,
                    other => other.f64() as u64,
                }))),
                ColumnKind::U32 => Arc::new(UInt32Array::from_iter_values(frames.iter().map(|f| match f.get(c) {
                    Value::U32(v) => v,
                    other => other.f64() as u32,
                }))),
                ColumnKind::Phase => Arc::new(StringArray::from_iter_values(frames.iter().map(|f| match f.get(c) {
                    Value::Phase(p) => phase_name(p),
                    _ => "unknown",
                }))),
                ColumnKind::Name => Arc::new(StringArray::from_iter_values(frames.iter().map(|f| match f.get(c) {
                    Value::Name(n) => n.to_string(),
                    _ => String::new(),
                }))),
            }
        })
        .collect();
    RecordBatch::try_new(schema.clone(), arrays)
}

/// Streams frames into one Parquet file. Call [`ParquetWriter::finish`]: a
/// file dropped without it has no footer and cannot be read.
pub struct ParquetWriter<R: Record> {
    writer: ArrowWriter<File>,
    schema: SchemaRef,
    path: PathBuf,
    rows: u64,
    _record: PhantomData<R>,
}

impl<R: Record> ParquetWriter<R> {
    pub fn create(path: &Path, meta: &FileMeta) -> Result<Self, SchemaError> {
        Self::with_row_group_rows(path, meta, DEFAULT_ROW_GROUP_ROWS)
    }

    pub fn with_row_group_rows(path: &Path, meta: &FileMeta, row_group_rows: usize) -> Result<Self, SchemaError> {
        let file = File::create(path).map_err(|source| SchemaError::Io { path: path.to_path_buf(), source })?;
        let schema = arrow_schema::<R>(meta);
        let writer = ArrowWriter::try_new(file, schema.clone(), Some(writer_properties::<R>(row_group_rows)?))
            .map_err(write_err(path))?;
        Ok(Self { writer, schema, path: path.to_path_buf(), rows: 0, _record: PhantomData })
    }

    pub fn write(&mut self, frames: &[R]) -> Result<(), SchemaError> {
        if frames.is_empty() {
            return Ok(());
        }
        let batch = to_record_batch(frames, &self.schema)
            .map_err(|source| SchemaError::Arrow { path: self.path.clone(), source })?;
        self.writer.write(&batch).map_err(write_err(&self.path))?;
        self.rows += frames.len() as u64;
        Ok(())
    }

    /// Ends the current row group, so everything written so far is durable
    /// once the file is closed.
    pub fn flush(&mut self) -> Result<(), SchemaError> {
        self.writer.flush().map_err(write_err(&self.path))
    }

    pub fn rows(&self) -> u64 {
        self.rows
    }

    /// Writes the footer and syncs the file to the disk (a file that a
    /// power cut could still take is not finished); returns the number of rows.
    pub fn finish(self) -> Result<u64, SchemaError> {
        let path = self.path;
        let file = self.writer.into_inner().map_err(write_err(&path))?;
        file.sync_all().map_err(|source| SchemaError::Io { path: path.clone(), source })?;
        Ok(self.rows)
    }
}

/// Writes all `frames` to `path`.
pub fn write_parquet<R: Record>(path: &Path, frames: &[R], meta: &FileMeta) -> Result<u64, SchemaError> {
    let mut w = ParquetWriter::<R>::create(path, meta)?;
    for chunk in frames.chunks(DEFAULT_ROW_GROUP_ROWS) {
        w.write(chunk)?;
    }
    w.finish()
}

/// Reads every frame of a Parquet file and its metadata.
///
/// Files written by other tools are accepted when the column names match:
/// integer columns of any signed or unsigned width, `float` or `double`
/// fields; a field whose `unit` metadata differs from the contract is an error.
pub fn read_parquet<R: Record>(path: &Path) -> Result<(Vec<R>, FileMeta), SchemaError> {
    let mut reader = ParquetFrames::<R>::open(path)?;
    let mut out = Vec::new();
    while reader.next_chunk(&mut out)? {}
    Ok((out, reader.meta))
}

/// Frames of a Parquet file read a record batch at a time, so memory stays
/// bounded however long the file (what [`read_parquet`] accepts).
pub struct ParquetFrames<R: Record> {
    path: PathBuf,
    reader: parquet::arrow::arrow_reader::ParquetRecordBatchReader,
    located: super::Located,
    /// Rows read so far (for error messages).
    rows: u64,
    pub meta: FileMeta,
    /// Rows in the file, from its footer.
    pub total_rows: u64,
    _record: PhantomData<R>,
}

/// Rows decoded at a time by [`ParquetFrames`].
const READ_BATCH_ROWS: usize = 8192;

impl<R: Record> ParquetFrames<R> {
    pub fn open(path: &Path) -> Result<Self, SchemaError> {
        Self::open_with(path, super::Absent::Refuse)
    }

    /// The columns the file lacked and what their rows get.
    pub fn defaulted(&self) -> &[super::Defaulted] {
        &self.located.defaulted
    }

    /// [`Self::open`] with a policy for absent columns.
    pub fn open_with(path: &Path, absent: super::Absent) -> Result<Self, SchemaError> {
        let file = File::open(path).map_err(|source| SchemaError::Io { path: path.to_path_buf(), source })?;
        let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(pq_err(path))?;
        let schema = builder.schema().clone();
        let meta = FileMeta::from_schema_metadata(schema.metadata());
        let total_rows = builder.metadata().file_metadata().num_rows().max(0) as u64;
        let names: Vec<&str> = schema.fields().iter().map(|f| f.name().as_str()).collect();
        let located = super::locate_columns::<R>(path, &names, absent)?;
        for (col, i) in R::columns().iter().zip(&located.index) {
            let Some(&i) = i.as_ref() else { continue };
            let field = schema.field(i);
            if let Some(unit) = field.metadata().get("unit")
                && unit != col.unit
            {
                return Err(SchemaError::WrongUnit {
                    path: path.to_path_buf(),
                    column: col.name.clone(),
                    found: format!("{} [{unit}]", field.name()),
                    expected_unit: col.unit,
                });
            }
        }
        let reader = builder.with_batch_size(READ_BATCH_ROWS).build().map_err(pq_err(path))?;
        Ok(Self { path: path.to_path_buf(), reader, located, rows: 0, meta, total_rows, _record: PhantomData })
    }

    /// Appends the next rows to `out`; `false` once the file is exhausted.
    pub fn next_chunk(&mut self, out: &mut Vec<R>) -> Result<bool, SchemaError> {
        let Some(batch) = self.reader.next() else { return Ok(false) };
        let batch = batch.map_err(|source| SchemaError::Arrow { path: self.path.clone(), source })?;
        let start = out.len();
        out.resize(start + batch.num_rows(), R::default());
        if !self.located.defaulted.is_empty() {
            for (k, frame) in out[start..].iter_mut().enumerate() {
                self.located.fill_absent(frame, self.rows + k as u64);
            }
        }
        for (c, i) in self.located.index.iter().enumerate() {
            let Some(&i) = i.as_ref() else { continue };
            fill_column(&self.path, c, batch.column(i).as_ref(), self.rows, &mut out[start..])?;
        }
        self.rows += batch.num_rows() as u64;
        Ok(true)
    }
}

/// The `seq` column of a frame file alone (cheap: one column is decoded).
pub fn read_seqs(path: &Path) -> Result<Vec<u64>, SchemaError> {
    let file = File::open(path).map_err(|source| SchemaError::Io { path: path.to_path_buf(), source })?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(pq_err(path))?;
    let Some(i) = builder.schema().fields().iter().position(|f| f.name() == "seq") else {
        return Err(SchemaError::MissingColumn {
            path: path.to_path_buf(),
            column: "seq".into(),
            expected: "u64".into(),
            schema: "frame",
            all: "seq, …".into(),
        });
    };
    let mask = parquet::arrow::ProjectionMask::roots(builder.parquet_schema(), [i]);
    let reader = builder.with_projection(mask).build().map_err(pq_err(path))?;
    let mut out = Vec::new();
    for batch in reader {
        let batch = batch.map_err(|source| SchemaError::Arrow { path: path.to_path_buf(), source })?;
        let col = batch.column(0);
        let a = col.as_any().downcast_ref::<UInt64Array>().ok_or_else(|| SchemaError::WrongType {
            path: path.to_path_buf(),
            column: "seq".into(),
            found: col.data_type().to_string(),
            expected: "UInt64".into(),
        })?;
        out.extend(a.values().iter().copied());
    }
    Ok(out)
}

fn fill_column<R: Record>(
    path: &Path,
    c: usize,
    array: &dyn Array,
    row0: u64,
    rows: &mut [R],
) -> Result<(), SchemaError> {
    let col = &R::columns()[c];
    let wrong_type = || SchemaError::WrongType {
        path: path.to_path_buf(),
        column: col.name.clone(),
        found: array.data_type().to_string(),
        expected: super::arrow_type(col.kind).to_string(),
    };
    let bad = |k: usize, value: String| SchemaError::BadValue {
        path: path.to_path_buf(),
        row: row0 + k as u64 + 1,
        column: col.name.clone(),
        value,
        expected: col.kind.expected(),
    };
    match col.kind {
        ColumnKind::F64 => match array.data_type() {
            // A null is a value not measured: NaN, as the frames say it.
            DataType::Float64 => {
                let a = array.as_any().downcast_ref::<Float64Array>().ok_or_else(wrong_type)?;
                if a.null_count() == 0 {
                    R::set_f64_column(rows, c, a.values());
                } else {
                    let v: Vec<f64> = a.iter().map(|x| x.unwrap_or(f64::NAN)).collect();
                    R::set_f64_column(rows, c, &v);
                }
            }
            DataType::Float32 => {
                let a = array.as_any().downcast_ref::<Float32Array>().ok_or_else(wrong_type)?;
                let v: Vec<f64> = a.iter().map(|x| x.map_or(f64::NAN, f64::from)).collect();
                R::set_f64_column(rows, c, &v);
            }
            _ => return Err(wrong_type()),
        },
        ColumnKind::U64 | ColumnKind::U32 => {
            let get: Box<dyn Fn(usize) -> i128> = match array.data_type() {
                DataType::UInt64 => {
                    let a = array.as_any().downcast_ref::<UInt64Array>().ok_or_else(wrong_type)?;
                    Box::new(move |k| i128::from(a.value(k)))
                }
                DataType::UInt32 => {
                    let a = array.as_any().downcast_ref::<UInt32Array>().ok_or_else(wrong_type)?;
                    Box::new(move |k| i128::from(a.value(k)))
                }
                DataType::Int64 => {
                    let a = array.as_any().downcast_ref::<Int64Array>().ok_or_else(wrong_type)?;
                    Box::new(move |k| i128::from(a.value(k)))
                }
                DataType::Int32 => {
                    let a = array.as_any().downcast_ref::<Int32Array>().ok_or_else(wrong_type)?;
                    Box::new(move |k| i128::from(a.value(k)))
                }
                _ => return Err(wrong_type()),
            };
            for (k, r) in rows.iter_mut().enumerate() {
                if array.is_null(k) {
                    return Err(bad(k, "null".into()));
                }
                let v = get(k);
                let value = match col.kind {
                    ColumnKind::U64 => u64::try_from(v).ok().map(Value::U64),
                    _ => u32::try_from(v).ok().map(Value::U32),
                };
                r.set(c, value.ok_or_else(|| bad(k, v.to_string()))?);
            }
        }
        ColumnKind::Phase => {
            let a = array.as_any().downcast_ref::<StringArray>().ok_or_else(wrong_type)?;
            for (k, r) in rows.iter_mut().enumerate() {
                let name = if a.is_null(k) { "" } else { a.value(k) };
                let p = Phase::from_name(name).ok_or_else(|| bad(k, name.to_string()))?;
                r.set(c, Value::Phase(p as u8));
            }
        }
        ColumnKind::Name => {
            let a = array.as_any().downcast_ref::<StringArray>().ok_or_else(wrong_type)?;
            for (k, r) in rows.iter_mut().enumerate() {
                let text = if a.is_null(k) { "" } else { a.value(k) };
                r.set(c, Value::Name(Name::new(text).ok_or_else(|| bad(k, text.to_string()))?));
            }
        }
    }
    Ok(())
}

/// Number of rows in a complete Parquet file, from its footer.
pub fn row_count(path: &Path) -> Result<u64, SchemaError> {
    let file = File::open(path).map_err(|source| SchemaError::Io { path: path.to_path_buf(), source })?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(pq_err(path))?;
    Ok(builder.metadata().file_metadata().num_rows().max(0) as u64)
}

/// The `magpipe.schema` name a file was written with (`raw_frame`, …), or
/// `unknown` for a file from another tool.
pub fn schema_name(path: &Path) -> Result<String, SchemaError> {
    let file = File::open(path).map_err(|source| SchemaError::Io { path: path.to_path_buf(), source })?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(pq_err(path))?;
    Ok(builder.schema().metadata().get("magpipe.schema").cloned().unwrap_or_else(|| "unknown".into()))
}

/// The provenance in a Parquet file's footer, without reading its rows.
pub fn file_meta(path: &Path) -> Result<FileMeta, SchemaError> {
    let file = File::open(path).map_err(|source| SchemaError::Io { path: path.to_path_buf(), source })?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(pq_err(path))?;
    Ok(FileMeta::from_schema_metadata(builder.schema().metadata()))
}

/// What a Parquet file of any frame type holds, without decoding its rows
/// into frames (`magpipe inspect`).
#[derive(Debug, Clone)]
pub struct Described {
    /// `magpipe.schema` (`raw_frame`, …), or `unknown`.
    pub schema: String,
    /// Each field's name, Arrow type and `unit` metadata (empty when none).
    pub fields: Vec<(String, String, String)>,
    pub rows: u64,
    pub meta: FileMeta,
    /// The `seq` column, when there is one.
    pub seqs: Option<Vec<u64>>,
    /// Smallest and largest finite `t_s`, when there is such a column.
    pub t_span_s: Option<(f64, f64)>,
}

pub fn describe(path: &Path) -> Result<Described, SchemaError> {
    let file = File::open(path).map_err(|source| SchemaError::Io { path: path.to_path_buf(), source })?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(pq_err(path))?;
    let schema = builder.schema().clone();
    let rows = builder.metadata().file_metadata().num_rows().max(0) as u64;
    let fields = schema
        .fields()
        .iter()
        .map(|f| {
            let unit = f.metadata().get("unit").cloned().unwrap_or_default();
            (f.name().clone(), f.data_type().to_string(), unit)
        })
        .collect();
    let has = |name: &str| schema.fields().iter().any(|f| f.name() == name);
    let seqs = if has("seq") { Some(read_seqs(path)?) } else { None };
    let t_span_s = match schema.fields().iter().position(|f| f.name() == "t_s") {
        None => None,
        Some(i) => {
            let file = File::open(path).map_err(|source| SchemaError::Io { path: path.to_path_buf(), source })?;
            let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(pq_err(path))?;
            let mask = parquet::arrow::ProjectionMask::roots(builder.parquet_schema(), [i]);
            let mut span: Option<(f64, f64)> = None;
            for batch in builder.with_projection(mask).build().map_err(pq_err(path))? {
                let batch = batch.map_err(|source| SchemaError::Arrow { path: path.to_path_buf(), source })?;
                if let Some(a) = batch.column(0).as_any().downcast_ref::<Float64Array>() {
                    for t in a.iter().flatten().filter(|t| t.is_finite()) {
                        span = Some(span.map_or((t, t), |(lo, hi)| (lo.min(t), hi.max(t))));
                    }
                }
            }
            span
        }
    };
    Ok(Described {
        schema: schema.metadata().get("magpipe.schema").cloned().unwrap_or_else(|| "unknown".into()),
        fields,
        rows,
        meta: FileMeta::from_schema_metadata(schema.metadata()),
        seqs,
        t_span_s,
    })
}
