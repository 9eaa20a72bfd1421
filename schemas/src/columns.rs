//! The column contract: every frame type's columns, with unit, frame and
//! description, and its Arrow schema.
//!
//! Units are SI with fields in **nT** (never tesla), angles in degrees only
//! where the column name says `_deg`. Each Arrow field carries metadata keys
//! `unit`, `frame` and `description`; the schema carries [`FileMeta`].

use std::collections::BTreeMap;
use std::sync::{Arc, OnceLock};

use arrow_schema::{DataType, Field, Schema, SchemaRef};

use crate::frame::{CorrectedFrame, N_SENSORS, Phase, RawFrame, TargetFrame, TruthFrame, flags};

/// Version of the column contract written to every file.
pub const SCHEMA_VERSION: &str = "1";
/// The software version written to every file.
pub const SOFTWARE_VERSION: &str = concat!("magpipe ", env!("CARGO_PKG_VERSION"));

/// Storage type of a column.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ColumnKind {
    F64,
    U64,
    U32,
    /// A [`Phase`], stored as its name (`precal`, `bench`, …).
    Phase,
}

impl ColumnKind {
    pub fn arrow_type(self) -> DataType {
        match self {
            ColumnKind::F64 => DataType::Float64,
            ColumnKind::U64 => DataType::UInt64,
            ColumnKind::U32 => DataType::UInt32,
            ColumnKind::Phase => DataType::Utf8,
        }
    }

    /// What a reader expects, in words.
    pub fn expected(self) -> &'static str {
        match self {
            ColumnKind::F64 => "a number (empty or NaN for a missing value)",
            ColumnKind::U64 => "a non-negative integer",
            ColumnKind::U32 => "a non-negative 32-bit integer",
            ColumnKind::Phase => "one of precal, bench, survey, idle",
        }
    }
}

/// One column of a frame type.
#[derive(Debug, Clone)]
pub struct Column {
    pub name: String,
    pub kind: ColumnKind,
    /// Unit symbol (`nT`, `s`, `deg`, `A·m²`, `m`, `1` for counts and codes).
    pub unit: &'static str,
    /// Coordinate frame of the value (`sensor1`, `lab-NED`, `none`, …).
    pub frame: String,
    pub description: String,
}

impl Column {
    fn new(
        name: impl Into<String>,
        kind: ColumnKind,
        unit: &'static str,
        frame: impl Into<String>,
        description: impl Into<String>,
    ) -> Self {
        Self { name: name.into(), kind, unit, frame: frame.into(), description: description.into() }
    }

    /// The name without its unit suffix (`s1_x_nt` → `s1_x`), to recognise
    /// a column delivered in another unit.
    pub fn stem(&self) -> &str {
        column_stem(&self.name)
    }
}

/// Unit suffixes that column names may carry.
const UNIT_SUFFIXES: [&str; 12] =
    ["_nt", "_ut", "_t", "_g", "_gauss", "_mg", "_deg", "_rad", "_am2", "_m", "_s", "_ms"];

/// `s1_x_nt` → `s1_x`; a name without a known unit suffix is its own stem.
pub fn column_stem(name: &str) -> &str {
    UNIT_SUFFIXES.iter().find_map(|s| name.strip_suffix(s)).unwrap_or(name)
}

/// A value of one cell.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Value {
    F64(f64),
    U64(u64),
    U32(u32),
    Phase(u8),
}

impl Value {
    pub fn f64(self) -> f64 {
        match self {
            Value::F64(v) => v,
            Value::U64(v) => v as f64,
            Value::U32(v) => v as f64,
            Value::Phase(v) => v as f64,
        }
    }
}

/// A frame type with a column contract. Implemented by [`RawFrame`] and
/// [`TruthFrame`]; readers and writers are generic over it.
pub trait Record: Copy + Default + Send + Sync + 'static {
    /// Schema name written to files (`raw_frame`, `truth_frame`).
    const SCHEMA_NAME: &'static str;
    /// Whether a stream of these frames carries every `seq` (a frame per
    /// sample), so a jump is a loss; `false` for sparse streams (one target
    /// per pass, `seq` of its strongest frame).
    const CONTIGUOUS_SEQ: bool = true;
    fn columns() -> &'static [Column];
    /// The value of column `col` (an index into [`Record::columns`]).
    fn get(&self, col: usize) -> Value;
    /// Set column `col`; `value` has the column's kind.
    fn set(&mut self, col: usize, value: Value);
    fn seq(&self) -> u64;
}

const AXES: [&str; 3] = ["x", "y", "z"];
const NED: [&str; 3] = ["n", "e", "d"];

fn phase_column() -> Column {
    Column::new("phase", ColumnKind::Phase, "1", "none", "instrument phase: precal | bench | survey | idle")
}

fn raw_columns() -> &'static [Column] {
    static COLS: OnceLock<Vec<Column>> = OnceLock::new();
    COLS.get_or_init(|| {
        let mut c = vec![
            Column::new("seq", ColumnKind::U64, "1", "none", "sequence number, +1 per frame from the source"),
            Column::new("t_s", ColumnKind::F64, "s", "none", "time since the start of the session"),
        ];
        for k in 0..N_SENSORS {
            for a in AXES {
                c.push(Column::new(
                    format!("s{}_{a}_nt", k + 1),
                    ColumnKind::F64,
                    "nT",
                    format!("sensor{}", k + 1),
                    format!("fluxgate {} axis {a}, own axes, after the nominal (passport) conversion", k + 1),
                ));
            }
        }
        c.push(Column::new(
            "scalar_nt",
            ColumnKind::F64,
            "nT",
            "none",
            "scalar (quantum) magnetometer; NaN when absent",
        ));
        c.push(Column::new("azimuth_deg", ColumnKind::F64, "deg", "bench", "bench encoder azimuth; NaN off the bench"));
        c.push(Column::new(
            "moment_am2",
            ColumnKind::F64,
            "A·m²",
            "source",
            "signed instantaneous dipole moment from the measured coil current; 0 when off",
        ));
        c.push(phase_column());
        c.push(Column::new("flags", ColumnKind::U32, "1", "none", flags::DESCRIPTION));
        c
    })
}

impl Record for RawFrame {
    const SCHEMA_NAME: &'static str = "raw_frame";

    fn columns() -> &'static [Column] {
        raw_columns()
    }

    fn get(&self, col: usize) -> Value {
        match col {
            0 => Value::U64(self.seq),
            1 => Value::F64(self.t_s),
            2..=13 => Value::F64(self.b_nt[(col - 2) / 3][(col - 2) % 3]),
            14 => Value::F64(self.scalar_nt),
            15 => Value::F64(self.azimuth_deg),
            16 => Value::F64(self.moment_am2),
            17 => Value::Phase(self.phase),
            18 => Value::U32(self.flags),
            _ => unreachable!("RawFrame has 19 columns"),
        }
    }

    fn set(&mut self, col: usize, value: Value) {
        match (col, value) {
            (0, Value::U64(v)) => self.seq = v,
            (1, Value::F64(v)) => self.t_s = v,
            (2..=13, Value::F64(v)) => self.b_nt[(col - 2) / 3][(col - 2) % 3] = v,
            (14, Value::F64(v)) => self.scalar_nt = v,
            (15, Value::F64(v)) => self.azimuth_deg = v,
            (16, Value::F64(v)) => self.moment_am2 = v,
            (17, Value::Phase(v)) => self.phase = v,
            (18, Value::U32(v)) => self.flags = v,
            _ => unreachable!("column {col} of RawFrame cannot hold {value:?}"),
        }
    }

    fn seq(&self) -> u64 {
        self.seq
    }
}

fn truth_columns() -> &'static [Column] {
    static COLS: OnceLock<Vec<Column>> = OnceLock::new();
    COLS.get_or_init(|| {
        let mut c = vec![
            Column::new("seq", ColumnKind::U64, "1", "none", "sequence number of the raw frame this truth belongs to"),
            Column::new("t_s", ColumnKind::F64, "s", "none", "time since the start of the session"),
        ];
        for (part, what) in
            [("true", "true total field"), ("source", "field of the source (bench dipole or survey targets)")]
        {
            for k in 0..N_SENSORS {
                for a in AXES {
                    c.push(Column::new(
                        format!("s{}_{a}_{part}_nt", k + 1),
                        ColumnKind::F64,
                        "nT",
                        format!("sensor{}-calibrated", k + 1),
                        format!("{what} at sensor {}, axis {a} of its calibrated axes, before noise", k + 1),
                    ));
                }
            }
        }
        for a in NED {
            c.push(Column::new(
                format!("earth_{a}_nt"),
                ColumnKind::F64,
                "nT",
                "lab-NED",
                "Earth field at the platform origin",
            ));
        }
        c.push(Column::new(
            "scalar_true_nt",
            ColumnKind::F64,
            "nT",
            "none",
            "true field magnitude at the scalar sensor, before noise",
        ));
        for a in ["heading", "pitch", "roll"] {
            c.push(Column::new(
                format!("{a}_deg"),
                ColumnKind::F64,
                "deg",
                "lab-NED",
                format!("platform attitude: {a} (R = Rz(heading)·Ry(pitch)·Rx(roll))"),
            ));
        }
        for a in NED {
            c.push(Column::new(format!("pos_{a}_m"), ColumnKind::F64, "m", "lab-NED", "platform origin position"));
        }
        c.push(Column::new(
            "azimuth_true_deg",
            ColumnKind::F64,
            "deg",
            "bench",
            "true turntable angle; NaN off the bench",
        ));
        c.push(Column::new("moment_true_am2", ColumnKind::F64, "A·m²", "source", "true signed dipole moment"));
        c.push(phase_column());
        c
    })
}

impl Record for TruthFrame {
    const SCHEMA_NAME: &'static str = "truth_frame";

    fn columns() -> &'static [Column] {
        truth_columns()
    }

    fn get(&self, col: usize) -> Value {
        match col {
            0 => Value::U64(self.seq),
            1 => Value::F64(self.t_s),
            2..=13 => Value::F64(self.b_true_nt[(col - 2) / 3][(col - 2) % 3]),
            14..=25 => Value::F64(self.b_source_nt[(col - 14) / 3][(col - 14) % 3]),
            26..=28 => Value::F64(self.earth_ned_nt[col - 26]),
            29 => Value::F64(self.scalar_true_nt),
            30..=32 => Value::F64(self.attitude_deg[col - 30]),
            33..=35 => Value::F64(self.position_ned_m[col - 33]),
            36 => Value::F64(self.azimuth_true_deg),
            37 => Value::F64(self.moment_true_am2),
            38 => Value::Phase(self.phase),
            _ => unreachable!("TruthFrame has 39 columns"),
        }
    }

    fn set(&mut self, col: usize, value: Value) {
        match (col, value) {
            (0, Value::U64(v)) => self.seq = v,
            (1, Value::F64(v)) => self.t_s = v,
            (2..=13, Value::F64(v)) => self.b_true_nt[(col - 2) / 3][(col - 2) % 3] = v,
            (14..=25, Value::F64(v)) => self.b_source_nt[(col - 14) / 3][(col - 14) % 3] = v,
            (26..=28, Value::F64(v)) => self.earth_ned_nt[col - 26] = v,
            (29, Value::F64(v)) => self.scalar_true_nt = v,
            (30..=32, Value::F64(v)) => self.attitude_deg[col - 30] = v,
            (33..=35, Value::F64(v)) => self.position_ned_m[col - 33] = v,
            (36, Value::F64(v)) => self.azimuth_true_deg = v,
            (37, Value::F64(v)) => self.moment_true_am2 = v,
            (38, Value::Phase(v)) => self.phase = v,
            _ => unreachable!("column {col} of TruthFrame cannot hold {value:?}"),
        }
    }

    fn seq(&self) -> u64 {
        self.seq
    }
}

/// File-level metadata: written into every Parquet file's schema metadata
/// (keys `magpipe.*`), read back by [`FileMeta::from_schema_metadata`].
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FileMeta {
    pub instrument_id: String,
    /// Id of the calibration applied to the data (`none` for raw data).
    pub calibration_id: String,
    /// Free-form provenance (`scenario_sha256`, `seed`, `stage`, …).
    pub extra: BTreeMap<String, String>,
}

impl FileMeta {
    pub fn new(instrument_id: impl Into<String>) -> Self {
        Self { instrument_id: instrument_id.into(), calibration_id: "none".into(), extra: BTreeMap::new() }
    }

    pub fn with(mut self, key: impl Into<String>, value: impl Into<String>) -> Self {
        self.extra.insert(key.into(), value.into());
        self
    }

    /// The key-value pairs stored in a file of schema `schema_name`.
    pub fn to_schema_metadata(&self, schema_name: &str) -> std::collections::HashMap<String, String> {
        let mut m = std::collections::HashMap::new();
        m.insert("magpipe.schema".into(), schema_name.into());
        m.insert("magpipe.schema_version".into(), SCHEMA_VERSION.into());
        m.insert("magpipe.software_version".into(), SOFTWARE_VERSION.into());
        m.insert("magpipe.instrument_id".into(), self.instrument_id.clone());
        m.insert("magpipe.calibration_id".into(), self.calibration_id.clone());
        m.insert("magpipe.units".into(), "field nT; length m; time s; angle deg in *_deg columns; moment A·m²".into());
        m.insert("magpipe.created_utc".into(), crate::provenance::utc_now_rfc3339());
        for (k, v) in &self.extra {
            m.insert(format!("magpipe.{k}"), v.clone());
        }
        m
    }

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
            Field::new(&c.name, c.kind.arrow_type(), c.kind == ColumnKind::F64).with_metadata(md)
        })
        .collect();
    Arc::new(Schema::new_with_metadata(fields, meta.to_schema_metadata(R::SCHEMA_NAME)))
}

/// The name of a phase code as written to files (`unknown` never occurs for
/// frames built through [`Phase`]).
pub(crate) fn phase_name(code: u8) -> &'static str {
    Phase::from_code(code).map(Phase::as_str).unwrap_or("unknown")
}

const GRADIENT: [&str; 5] = ["xx", "xy", "xz", "yy", "yz"];

fn corrected_columns() -> &'static [Column] {
    static COLS: OnceLock<Vec<Column>> = OnceLock::new();
    COLS.get_or_init(|| {
        let mut c = vec![
            Column::new("seq", ColumnKind::U64, "1", "none", "sequence number of the raw frame"),
            Column::new("t_s", ColumnKind::F64, "s", "none", "time since the start of the session"),
        ];
        for k in 0..N_SENSORS {
            for a in AXES {
                c.push(Column::new(
                    format!("s{}_{a}_nt", k + 1),
                    ColumnKind::F64,
                    "nT",
                    "platform",
                    format!("calibrated field at sensor {}, platform axis {a}; NaN when unusable", k + 1),
                ));
            }
        }
        for a in AXES {
            c.push(Column::new(
                format!("centre_{a}_nt"),
                ColumnKind::F64,
                "nT",
                "platform",
                "field at the array centre from the linear-field fit",
            ));
        }
        for g in GRADIENT {
            c.push(Column::new(
                format!("g_{g}_nt_per_m"),
                ColumnKind::F64,
                "nT/m",
                "platform",
                format!("gradient tensor component G_{g} = dB_{}/dx_{} (G_zz = -G_xx - G_yy)", &g[..1], &g[1..]),
            ));
        }
        c.push(Column::new("tensor_norm_nt_per_m", ColumnKind::F64, "nT/m", "none", "Frobenius norm of the tensor"));
        c.push(Column::new(
            "nss_nt_per_m",
            ColumnKind::F64,
            "nT/m",
            "none",
            "normalised source strength sqrt(-l2^2 - l1*l3) of the tensor's eigenvalues l1 >= l2 >= l3",
        ));
        c.push(Column::new(
            "fit_residual_nt",
            ColumnKind::F64,
            "nT",
            "none",
            "RMS misfit of the linear-field model over the sensors",
        ));
        c.push(phase_column());
        c.push(Column::new("flags", ColumnKind::U32, "1", "none", flags::DESCRIPTION));
        c
    })
}

impl Record for CorrectedFrame {
    const SCHEMA_NAME: &'static str = "corrected_frame";

    fn columns() -> &'static [Column] {
        corrected_columns()
    }

    fn get(&self, col: usize) -> Value {
        match col {
            0 => Value::U64(self.seq),
            1 => Value::F64(self.t_s),
            2..=13 => Value::F64(self.b_nt[(col - 2) / 3][(col - 2) % 3]),
            14..=16 => Value::F64(self.centre_nt[col - 14]),
            17..=21 => Value::F64(self.gradient_nt_per_m[col - 17]),
            22 => Value::F64(self.tensor_norm_nt_per_m),
            23 => Value::F64(self.nss_nt_per_m),
            24 => Value::F64(self.fit_residual_nt),
            25 => Value::Phase(self.phase),
            26 => Value::U32(self.flags),
            _ => unreachable!("CorrectedFrame has 27 columns"),
        }
    }

    fn set(&mut self, col: usize, value: Value) {
        match (col, value) {
            (0, Value::U64(v)) => self.seq = v,
            (1, Value::F64(v)) => self.t_s = v,
            (2..=13, Value::F64(v)) => self.b_nt[(col - 2) / 3][(col - 2) % 3] = v,
            (14..=16, Value::F64(v)) => self.centre_nt[col - 14] = v,
            (17..=21, Value::F64(v)) => self.gradient_nt_per_m[col - 17] = v,
            (22, Value::F64(v)) => self.tensor_norm_nt_per_m = v,
            (23, Value::F64(v)) => self.nss_nt_per_m = v,
            (24, Value::F64(v)) => self.fit_residual_nt = v,
            (25, Value::Phase(v)) => self.phase = v,
            (26, Value::U32(v)) => self.flags = v,
            _ => unreachable!("column {col} of CorrectedFrame cannot hold {value:?}"),
        }
    }

    fn seq(&self) -> u64 {
        self.seq
    }
}

fn target_columns() -> &'static [Column] {
    static COLS: OnceLock<Vec<Column>> = OnceLock::new();
    COLS.get_or_init(|| {
        let mut c = vec![
            Column::new("seq", ColumnKind::U64, "1", "none", "seq of the pass's strongest frame"),
            Column::new("t_s", ColumnKind::F64, "s", "none", "time of that frame"),
        ];
        for (stem, unit, what) in [
            ("pos", "m", "target position from the array centre (platform frame at seq)"),
            ("pos_sigma", "m", "1-sigma of the target position"),
            ("moment", "A·m²", "target moment"),
            ("moment_sigma", "A·m²", "1-sigma of the target moment"),
        ] {
            for a in AXES {
                let suffix = if unit == "m" { "m" } else { "am2" };
                c.push(Column::new(
                    format!("{stem}_{a}_{suffix}"),
                    ColumnKind::F64,
                    unit,
                    "platform",
                    format!("{what}, axis {a}"),
                ));
            }
        }
        c.push(Column::new(
            "nss_peak_nt_per_m",
            ColumnKind::F64,
            "nT/m",
            "none",
            "peak normalised source strength of the pass",
        ));
        c.push(Column::new("frames", ColumnKind::U32, "1", "none", "frames in the pass"));
        c.push(Column::new(
            "frames_used",
            ColumnKind::U32,
            "1",
            "none",
            "frames around the peak used for the estimate",
        ));
        c
    })
}

impl Record for TargetFrame {
    const SCHEMA_NAME: &'static str = "target_frame";
    const CONTIGUOUS_SEQ: bool = false;

    fn columns() -> &'static [Column] {
        target_columns()
    }

    fn get(&self, col: usize) -> Value {
        match col {
            0 => Value::U64(self.seq),
            1 => Value::F64(self.t_s),
            2..=4 => Value::F64(self.position_m[col - 2]),
            5..=7 => Value::F64(self.position_sigma_m[col - 5]),
            8..=10 => Value::F64(self.moment_am2[col - 8]),
            11..=13 => Value::F64(self.moment_sigma_am2[col - 11]),
            14 => Value::F64(self.nss_peak_nt_per_m),
            15 => Value::U32(self.frames),
            16 => Value::U32(self.frames_used),
            _ => unreachable!("TargetFrame has 17 columns"),
        }
    }

    fn set(&mut self, col: usize, value: Value) {
        match (col, value) {
            (0, Value::U64(v)) => self.seq = v,
            (1, Value::F64(v)) => self.t_s = v,
            (2..=4, Value::F64(v)) => self.position_m[col - 2] = v,
            (5..=7, Value::F64(v)) => self.position_sigma_m[col - 5] = v,
            (8..=10, Value::F64(v)) => self.moment_am2[col - 8] = v,
            (11..=13, Value::F64(v)) => self.moment_sigma_am2[col - 11] = v,
            (14, Value::F64(v)) => self.nss_peak_nt_per_m = v,
            (15, Value::U32(v)) => self.frames = v,
            (16, Value::U32(v)) => self.frames_used = v,
            _ => unreachable!("column {col} of TargetFrame cannot hold {value:?}"),
        }
    }

    fn seq(&self) -> u64 {
        self.seq
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names_are_unique<R: Record>() {
        let mut names: Vec<_> = R::columns().iter().map(|c| c.name.as_str()).collect();
        let n = names.len();
        names.sort_unstable();
        names.dedup();
        assert_eq!(names.len(), n, "{}", R::SCHEMA_NAME);
    }

    #[test]
    fn column_names_are_unique_and_carry_their_unit() {
        names_are_unique::<RawFrame>();
        names_are_unique::<TruthFrame>();
        for c in RawFrame::columns() {
            if c.unit == "nT" {
                assert!(c.name.ends_with("_nt"), "{}", c.name);
            }
        }
        assert_eq!(RawFrame::columns()[2].name, "s1_x_nt");
        assert_eq!(RawFrame::columns()[13].name, "s4_z_nt");
    }

    #[test]
    fn get_and_set_agree_on_every_column() {
        fn check<R: Record>() {
            let mut r = R::default();
            for (i, c) in R::columns().iter().enumerate() {
                let v = match c.kind {
                    ColumnKind::F64 => Value::F64(i as f64 + 0.25),
                    ColumnKind::U64 => Value::U64(i as u64 + 7),
                    ColumnKind::U32 => Value::U32(i as u32 + 3),
                    ColumnKind::Phase => Value::Phase(Phase::Bench as u8),
                };
                r.set(i, v);
                assert_eq!(r.get(i), v, "{}", c.name);
            }
            // Every column writes its own field: nothing was overwritten.
            for (i, c) in R::columns().iter().enumerate() {
                if c.kind == ColumnKind::F64 {
                    assert_eq!(r.get(i), Value::F64(i as f64 + 0.25), "{}", c.name);
                }
            }
        }
        check::<RawFrame>();
        check::<TruthFrame>();
    }
}
