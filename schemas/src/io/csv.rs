//! CSV frames: a header line with the column names, one frame per line.
//! Numbers are written in Rust's shortest round-trip form, so a CSV file is
//! as lossless as Parquet; an empty cell or `NaN` reads as NaN.

use std::path::Path;

use super::{Absent, Defaulted};
use crate::columns::{ColumnKind, Record, Value, phase_name};
use crate::error::SchemaError;
use crate::frame::Phase;

/// Reads every frame of a CSV file.
pub fn read_csv<R: Record>(path: &Path) -> Result<Vec<R>, SchemaError> {
    read_csv_with(path, Absent::Refuse).map(|(f, _)| f)
}

/// Reads every frame of a CSV file, with a policy for absent columns.
pub fn read_csv_with<R: Record>(path: &Path, absent: Absent) -> Result<(Vec<R>, Vec<Defaulted>), SchemaError> {
    read_csv_mapped(path, &Mapping::default(), absent)
}

/// How the columns of a CSV from another tool map onto the contract.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Mapping {
    /// A header name in the file → the contract's column name.
    pub rename: Vec<(String, String)>,
    /// Factors the numbers are multiplied by, applied after renaming.
    pub scale: Vec<(Scaled, f64)>,
}

/// Which columns a factor of [`Mapping::scale`] applies to.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Scaled {
    /// Every field column of the contract in the file (unit nT).
    Fields,
    /// One column of the contract.
    Column(String),
}

/// Reads every frame of a CSV file whose columns `mapping` renames and scales.
pub fn read_csv_mapped<R: Record>(
    path: &Path,
    mapping: &Mapping,
    absent: Absent,
) -> Result<(Vec<R>, Vec<Defaulted>), SchemaError> {
    let file = std::fs::File::open(path).map_err(|source| SchemaError::Io { path: path.to_path_buf(), source })?;
    read_csv_from(path, std::io::BufReader::new(file), mapping, absent)
}

/// Reads CSV frames from any reader; `path` names the source in errors.
pub fn read_csv_from<R: Record, T: std::io::Read>(
    path: &Path,
    input: T,
    mapping: &Mapping,
    absent: Absent,
) -> Result<(Vec<R>, Vec<Defaulted>), SchemaError> {
    let mut rdr = ::csv::ReaderBuilder::new().flexible(true).trim(::csv::Trim::All).from_reader(input);
    let broken =
        |row: u64, line: u64, message: String| SchemaError::BrokenRow { path: path.to_path_buf(), row, line, message };
    let header = rdr.headers().map_err(|e| broken(0, 1, format!("unreadable header: {e}")))?.clone();
    let mut names: Vec<&str> = header.iter().collect();
    let invalid =
        |field: &str, message: String| SchemaError::Invalid { path: path.to_path_buf(), field: field.into(), message };
    for (from, to) in &mapping.rename {
        let i = names.iter().position(|n| n == from).ok_or_else(|| {
            invalid("--map", format!("no column `{from}` to rename to `{to}`; the header is {}", names.join(",")))
        })?;
        names[i] = to;
    }
    let located = super::locate_columns::<R>(path, &names, absent)?;
    let cols = R::columns();
    let mut factor = vec![1.0; cols.len()];
    for (target, f) in &mapping.scale {
        let is_field = |c: usize| cols[c].kind == ColumnKind::F64 && cols[c].unit == "nT";
        match target {
            Scaled::Fields => (0..cols.len()).filter(|&c| is_field(c)).for_each(|c| factor[c] *= f),
            Scaled::Column(name) => {
                let c = cols.iter().position(|c| &c.name == name).filter(|&c| cols[c].kind == ColumnKind::F64);
                let c = c.ok_or_else(|| {
                    invalid("--scale", format!("`{name}` is not a numeric column of a {} file", R::SCHEMA_NAME))
                })?;
                factor[c] *= f;
            }
        }
    }
    let mut out = Vec::new();
    let mut rec = ::csv::StringRecord::new();
    let mut row = 0u64;
    loop {
        let line = rdr.position().line() + 1;
        match rdr.read_record(&mut rec) {
            Ok(false) => break,
            Ok(true) => {}
            Err(e) => return Err(broken(row + 1, line, format!("unreadable: {e}"))),
        }
        row += 1;
        let line = rec.position().map(|p| p.line()).unwrap_or(line);
        if rec.len() != header.len() {
            return Err(broken(
                row,
                line,
                format!(
                    "{} fields, the header has {}; the line is `{}`",
                    rec.len(),
                    header.len(),
                    rec.iter().collect::<Vec<_>>().join(",")
                ),
            ));
        }
        let mut frame = R::default();
        located.fill_absent(&mut frame, row - 1);
        for (c, i) in located.index.iter().enumerate() {
            let Some(&i) = i.as_ref() else { continue };
            let cell = &rec[i];
            let value = parse_cell(cols[c].kind, cell).ok_or_else(|| SchemaError::BadValue {
                path: path.to_path_buf(),
                row,
                column: cols[c].name.clone(),
                value: cell.to_string(),
                expected: cols[c].kind.expected(),
            })?;
            frame.set(c, if let Value::F64(v) = value { Value::F64(v * factor[c]) } else { value });
        }
        out.push(frame);
    }
    Ok((out, located.defaulted))
}

fn parse_cell(kind: ColumnKind, cell: &str) -> Option<Value> {
    match kind {
        ColumnKind::F64 if cell.is_empty() => Some(Value::F64(f64::NAN)),
        ColumnKind::F64 => cell.parse().ok().map(Value::F64),
        ColumnKind::U64 => cell.parse().ok().map(Value::U64),
        ColumnKind::U32 => cell.parse().ok().map(Value::U32),
        ColumnKind::Phase => Phase::from_name(cell).map(|p| Value::Phase(p as u8)),
        ColumnKind::Name => crate::columns::Name::new(cell).map(Value::Name),
    }
}

/// Formats one cell as the writer does.
pub fn format_cell(v: Value) -> String {
    match v {
        Value::F64(x) => format!("{x}"),
        Value::U64(x) => x.to_string(),
        Value::U32(x) => x.to_string(),
        Value::Phase(p) => phase_name(p).to_string(),
        Value::Name(n) => n.to_string(),
    }
}

/// The header line (no newline).
pub fn header_line<R: Record>() -> String {
    R::columns().iter().map(|c| c.name.as_str()).collect::<Vec<_>>().join(",")
}

/// One frame as a CSV line (no newline).
pub fn frame_line<R: Record>(frame: &R) -> String {
    (0..R::columns().len()).map(|c| format_cell(frame.get(c))).collect::<Vec<_>>().join(",")
}

/// Writes frames to a CSV file with a header.
pub fn write_csv<R: Record>(path: &Path, frames: &[R]) -> Result<(), SchemaError> {
    use std::io::Write;
    let io = |source| SchemaError::Io { path: path.to_path_buf(), source };
    let mut w = std::io::BufWriter::new(std::fs::File::create(path).map_err(io)?);
    writeln!(w, "{}", header_line::<R>()).map_err(io)?;
    for f in frames {
        writeln!(w, "{}", frame_line(f)).map_err(io)?;
    }
    w.flush().map_err(io)
}

/// Parses one line of values in the column order of `R` (no header), as a
/// live instrument sends them. The error says which column and why.
pub fn parse_line<R: Record>(line: &str) -> Result<R, String> {
    let cols = R::columns();
    let cells: Vec<&str> = line.trim_end_matches(['\r', '\n']).split(',').map(str::trim).collect();
    if cells.len() != cols.len() {
        return Err(format!("{} fields, expected {} ({})", cells.len(), cols.len(), header_line::<R>()));
    }
    let mut frame = R::default();
    for (c, (col, cell)) in cols.iter().zip(&cells).enumerate() {
        let v = parse_cell(col.kind, cell)
            .ok_or_else(|| format!("column `{}`: `{cell}` is not {}", col.name, col.kind.expected()))?;
        frame.set(c, v);
    }
    Ok(frame)
}
