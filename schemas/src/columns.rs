//! The column contract: every frame type's columns, with unit, frame and
//! description, declared once per type with [`record!`]: the column list
//! and the `get`/`set` accessors come from the same lines, so they cannot
//! disagree. The Arrow schema is in [`crate::io`] (feature `io`).
//!
//! Units are SI with fields in **nT** (never tesla), angles in degrees only
//! where the column name says `_deg`. Each Arrow field carries metadata keys
//! `unit`, `frame` and `description`; the schema carries [`FileMeta`].

use std::collections::BTreeMap;

pub use crate::frame::Name;
use crate::frame::{
    CorrectedFrame, GeoFrame, GeoLineFrame, GeoTargetFrame, N_SENSORS, NavFrame, Phase, PrecalibratedFrame, RawFrame,
    TargetFrame, TruthFrame, flags, target_quality,
};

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
    /// A short text (a sensor id, a parameter name): a [`Name`] in the
    /// frame, a string in files.
    Name,
}

impl ColumnKind {
    /// What a reader expects, in words.
    pub fn expected(self) -> &'static str {
        match self {
            ColumnKind::F64 => "a number (empty or NaN for a missing value)",
            ColumnKind::U64 => "a non-negative integer",
            ColumnKind::U32 => "a non-negative 32-bit integer",
            ColumnKind::Phase => "one of precal, bench, survey, idle",
            ColumnKind::Name => "a text of at most 31 bytes",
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
    pub fn new(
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
    Name(Name),
}

impl Value {
    pub fn f64(self) -> f64 {
        match self {
            Value::F64(v) => v,
            Value::U64(v) => v as f64,
            Value::U32(v) => v as f64,
            Value::Phase(v) => v as f64,
            Value::Name(_) => f64::NAN,
        }
    }
}

/// A frame type with a column contract, implemented with [`record!`];
/// readers and writers are generic over it.
///
/// # Safety
///
/// The type is `#[repr(C)]` plain data made of its columns only (the
/// agreement test checks that the columns' widths and padding make up the
/// whole struct), each of a [`ColumnKind`]'s type (`f64`, `u64`, `u32`,
/// [`Phase`](crate::Phase), [`Name`](crate::Name)), so all-zero bytes are a
/// value of it. A shared-memory sender relies on that to lend its memory
/// to a stage to be written without setting it first.
pub unsafe trait Record: Copy + Default + Send + Sync + 'static {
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
    /// Column `col`, of kind F64, of every frame appended to `out`: what
    /// [`Record::get`] gives frame by frame, the column found once (readers
    /// and writers move whole columns; a lookup per cell was half their time).
    fn f64_column(frames: &[Self], col: usize, out: &mut Vec<f64>);
    /// Sets column `col`, of kind F64, of `frames[i]` to `values[i]`.
    fn set_f64_column(frames: &mut [Self], col: usize, values: &[f64]);
    fn seq(&self) -> u64;
}

pub(crate) const AXES: [&str; 3] = ["x", "y", "z"];
const NED: [&str; 3] = ["n", "e", "d"];
const GRADIENT: [&str; 5] = ["xx", "xy", "xz", "yy", "yz"];
const GRADIENT_NED: [&str; 5] = ["nn", "ne", "nd", "ee", "ed"];
const GEODETIC: [&str; 3] = ["lat_deg", "lon_deg", "height_m"];
const GEODETIC_UNIT: [&str; 3] = ["deg", "deg", "m"];
const PHASE_DESCRIPTION: &str = "instrument phase: precal | bench | survey | idle";

/// Implements [`Record`] for a frame type from one list of its fields.
///
/// Each line is a field, its array dimensions with an index name each
/// (`b_nt[k: N_SENSORS][a: 3]`), its [`ColumnKind`] (the [`Value`] variant of
/// the same name), and `(name, unit, frame, description)` of each column,
/// which may use the index names. Columns are in field order, arrays
/// row-major, so `get`, `set` and the column list are one declaration.
#[macro_export]
macro_rules! record {
    ($ty:ident = $schema:literal, contiguous_seq = $contiguous:literal {
        $( $field:ident $([$i:ident : $n:expr])* : $kind:ident => ($name:expr, $unit:expr, $frame:expr, $desc:expr $(,)?) ),* $(,)?
    }) => {
        // SAFETY: `get` and `set` below give every field a column kind's
        // type; the agreement test checks there are no other fields.
        unsafe impl $crate::columns::Record for $ty {
            const SCHEMA_NAME: &'static str = $schema;
            const CONTIGUOUS_SEQ: bool = $contiguous;

            fn columns() -> &'static [$crate::columns::Column] {
                static COLS: ::std::sync::OnceLock<Vec<$crate::columns::Column>> = ::std::sync::OnceLock::new();
                COLS.get_or_init(|| {
                    let mut cols = Vec::new();
                    $( $crate::record!(@each [$([$i $n])*] {
                        cols.push($crate::columns::Column::new(
                            $name, $crate::columns::ColumnKind::$kind, $unit, $frame, $desc,
                        ));
                    }); )*
                    cols
                })
            }

            #[allow(unused_assignments)]
            fn get(&self, col: usize) -> $crate::columns::Value {
                let mut c = col;
                $( $crate::record!(@get self, c, $field [$($n),*] $kind); )*
                panic!("{} has {} columns, not column {col}", $schema, col - c)
            }

            #[allow(unused_assignments)]
            fn set(&mut self, col: usize, value: $crate::columns::Value) {
                let mut c = col;
                $( $crate::record!(@set self, c, value, $field [$($n),*] $kind); )*
                panic!("{} has {} columns, not column {col}", $schema, col - c)
            }

            #[allow(unused_assignments)]
            fn f64_column(frames: &[Self], col: usize, out: &mut Vec<f64>) {
                let mut c = col;
                $( $crate::record!(@column frames, c, out, $field [$($n),*] $kind); )*
                panic!("{} has {} columns, not column {col}", $schema, col - c)
            }

            #[allow(unused_assignments)]
            fn set_f64_column(frames: &mut [Self], col: usize, values: &[f64]) {
                let mut c = col;
                $( $crate::record!(@set_column frames, c, values, $field [$($n),*] $kind); )*
                panic!("{} has {} columns, not column {col}", $schema, col - c)
            }

            fn seq(&self) -> u64 {
                self.seq
            }
        }
    };
    (@column $fr:ident, $c:ident, $out:ident, $f:ident [] F64) => {
        if $c == 0 { $out.extend($fr.iter().map(|x| x.$f)); return; }
        $c -= 1;
    };
    (@column $fr:ident, $c:ident, $out:ident, $f:ident [$n:expr] F64) => {
        if $c < $n { let i = $c; $out.extend($fr.iter().map(|x| x.$f[i])); return; }
        $c -= $n;
    };
    (@column $fr:ident, $c:ident, $out:ident, $f:ident [$n:expr, $m:expr] F64) => {
        if $c < $n * $m { let (i, j) = ($c / $m, $c % $m); $out.extend($fr.iter().map(|x| x.$f[i][j])); return; }
        $c -= $n * $m;
    };
    (@column $fr:ident, $c:ident, $out:ident, $f:ident [$($n:expr),*] $kind:ident) => {
        if $c < 1 $(* $n)* { panic!("field {} holds {} values, not F64", stringify!($f), stringify!($kind)) }
        $c -= 1 $(* $n)*;
    };
    (@set_column $fr:ident, $c:ident, $v:ident, $f:ident [] F64) => {
        if $c == 0 { for (x, v) in $fr.iter_mut().zip($v) { x.$f = *v; } return; }
        $c -= 1;
    };
    (@set_column $fr:ident, $c:ident, $v:ident, $f:ident [$n:expr] F64) => {
        if $c < $n { let i = $c; for (x, v) in $fr.iter_mut().zip($v) { x.$f[i] = *v; } return; }
        $c -= $n;
    };
    (@set_column $fr:ident, $c:ident, $v:ident, $f:ident [$n:expr, $m:expr] F64) => {
        if $c < $n * $m {
            let (i, j) = ($c / $m, $c % $m);
            for (x, v) in $fr.iter_mut().zip($v) { x.$f[i][j] = *v; }
            return;
        }
        $c -= $n * $m;
    };
    (@set_column $fr:ident, $c:ident, $v:ident, $f:ident [$($n:expr),*] $kind:ident) => {
        if $c < 1 $(* $n)* { panic!("field {} holds {} values, not F64", stringify!($f), stringify!($kind)) }
        $c -= 1 $(* $n)*;
    };
    (@each [] $body:block) => { $body };
    (@each [[$i:ident $n:expr] $($rest:tt)*] $body:block) => {
        for $i in 0..$n { $crate::record!(@each [$($rest)*] $body); }
    };
    (@get $s:ident, $c:ident, $f:ident [] $kind:ident) => {
        if $c == 0 { return $crate::columns::Value::$kind($s.$f); }
        $c -= 1;
    };
    (@get $s:ident, $c:ident, $f:ident [$n:expr] $kind:ident) => {
        if $c < $n { return $crate::columns::Value::$kind($s.$f[$c]); }
        $c -= $n;
    };
    (@get $s:ident, $c:ident, $f:ident [$n:expr, $m:expr] $kind:ident) => {
        if $c < $n * $m { return $crate::columns::Value::$kind($s.$f[$c / $m][$c % $m]); }
        $c -= $n * $m;
    };
    (@set $s:ident, $c:ident, $v:ident, $f:ident [$($n:expr),*] $kind:ident) => {
        if $c < 1 $(* $n)* {
            let $crate::columns::Value::$kind(x) = $v else {
                panic!("field {} holds {} values, not {:?}", stringify!($f), stringify!($kind), $v)
            };
            $crate::record!(@place $s.$f, $c, [$($n),*]) = x;
            return;
        }
        $c -= 1 $(* $n)*;
    };
    (@place $s:ident . $f:ident, $c:ident, []) => { $s.$f };
    (@place $s:ident . $f:ident, $c:ident, [$n:expr]) => { $s.$f[$c] };
    (@place $s:ident . $f:ident, $c:ident, [$n:expr, $m:expr]) => { $s.$f[$c / $m][$c % $m] };
}

record! {
    RawFrame = "raw_frame", contiguous_seq = true {
        seq: U64 => ("seq", "1", "none", "sequence number, +1 per frame from the source"),
        t_s: F64 => ("t_s", "s", "none", "time since the start of the session"),
        b_nt[k: N_SENSORS][a: 3]: F64 => (
            format!("s{}_{}_nt", k + 1, AXES[a]),
            "nT",
            format!("sensor{}", k + 1),
            format!("fluxgate {} axis {}, own axes, after the nominal (passport) conversion", k + 1, AXES[a]),
        ),
        scalar_nt: F64 => ("scalar_nt", "nT", "none", "scalar (quantum) magnetometer; NaN when absent"),
        azimuth_deg: F64 => ("azimuth_deg", "deg", "bench", "bench encoder azimuth; NaN off the bench"),
        moment_am2: F64 => (
            "moment_am2",
            "A·m²",
            "source",
            "signed instantaneous dipole moment from the measured coil current; 0 when off",
        ),
        phase: Phase => ("phase", "1", "none", PHASE_DESCRIPTION),
        flags: U32 => ("flags", "1", "none", flags::DESCRIPTION),
    }
}

record! {
    PrecalibratedFrame = "precalibrated_frame", contiguous_seq = true {
        seq: U64 => ("seq", "1", "none", "sequence number of the raw frame"),
        t_s: F64 => ("t_s", "s", "none", "time since the start of the session"),
        c_nt[k: N_SENSORS][a: 3]: F64 => (
            format!("s{}_{}_nt", k + 1, AXES[a]),
            "nT",
            format!("sensor{}-calibrated", k + 1),
            format!("sensor {} after its pre-calibration C = T Z - X_o (docs/method.md eq. 5), axis {} of its own calibrated axes; NaN when unusable", k + 1, AXES[a]),
        ),
        misfit_nt[k: N_SENSORS]: F64 => (
            format!("s{}_misfit_nt", k + 1),
            "nT",
            "none",
            format!("|C| - T of sensor {}: its pre-calibrated magnitude minus the reference magnitude; NaN without a reference", k + 1),
        ),
        scalar_nt: F64 => ("scalar_nt", "nT", "none", "scalar (quantum) magnetometer; NaN when absent"),
        azimuth_deg: F64 => ("azimuth_deg", "deg", "bench", "bench encoder azimuth; NaN off the bench"),
        moment_am2: F64 => (
            "moment_am2",
            "A·m²",
            "source",
            "signed instantaneous dipole moment from the measured coil current; 0 when off",
        ),
        phase: Phase => ("phase", "1", "none", PHASE_DESCRIPTION),
        flags: U32 => ("flags", "1", "none", flags::DESCRIPTION),
    }
}

record! {
    TruthFrame = "truth_frame", contiguous_seq = true {
        seq: U64 => ("seq", "1", "none", "sequence number of the raw frame this truth belongs to"),
        t_s: F64 => ("t_s", "s", "none", "time since the start of the session"),
        b_true_nt[k: N_SENSORS][a: 3]: F64 => (
            format!("s{}_{}_true_nt", k + 1, AXES[a]),
            "nT",
            format!("sensor{}-calibrated", k + 1),
            format!("true total field at sensor {}, axis {} of its calibrated axes, before noise", k + 1, AXES[a]),
        ),
        b_source_nt[k: N_SENSORS][a: 3]: F64 => (
            format!("s{}_{}_source_nt", k + 1, AXES[a]),
            "nT",
            format!("sensor{}-calibrated", k + 1),
            format!(
                "field of the source (bench dipole or survey targets) at sensor {}, axis {} of its calibrated axes, before noise",
                k + 1,
                AXES[a]
            ),
        ),
        earth_ned_nt[a: 3]: F64 => (format!("earth_{}_nt", NED[a]), "nT", "lab-NED", "Earth field at the platform origin"),
        scalar_true_nt: F64 => (
            "scalar_true_nt",
            "nT",
            "none",
            "true field magnitude at the scalar sensor, before noise",
        ),
        attitude_deg[a: 3]: F64 => (
            format!("{}_deg", ["heading", "pitch", "roll"][a]),
            "deg",
            "lab-NED",
            format!("platform attitude: {} (R = Rz(heading)·Ry(pitch)·Rx(roll))", ["heading", "pitch", "roll"][a]),
        ),
        position_ned_m[a: 3]: F64 => (format!("pos_{}_m", NED[a]), "m", "lab-NED", "platform origin position"),
        azimuth_true_deg: F64 => ("azimuth_true_deg", "deg", "bench", "true turntable angle; NaN off the bench"),
        moment_true_am2: F64 => ("moment_true_am2", "A·m²", "source", "true signed dipole moment"),
        phase: Phase => ("phase", "1", "none", PHASE_DESCRIPTION),
    }
}

record! {
    CorrectedFrame = "corrected_frame", contiguous_seq = true {
        seq: U64 => ("seq", "1", "none", "sequence number of the raw frame"),
        t_s: F64 => ("t_s", "s", "none", "time since the start of the session"),
        b_nt[k: N_SENSORS][a: 3]: F64 => (
            format!("s{}_{}_nt", k + 1, AXES[a]),
            "nT",
            "platform",
            format!("calibrated field at sensor {}, platform axis {}; NaN when unusable", k + 1, AXES[a]),
        ),
        centre_nt[a: 3]: F64 => (
            format!("centre_{}_nt", AXES[a]),
            "nT",
            "platform",
            "field at the array centre from the linear-field fit",
        ),
        gradient_nt_per_m[g: 5]: F64 => (
            format!("g_{}_nt_per_m", GRADIENT[g]),
            "nT/m",
            "platform",
            format!(
                "gradient tensor component G_{} = dB_{}/dx_{} (G_zz = -G_xx - G_yy)",
                GRADIENT[g],
                &GRADIENT[g][..1],
                &GRADIENT[g][1..]
            ),
        ),
        tensor_norm_nt_per_m: F64 => ("tensor_norm_nt_per_m", "nT/m", "none", "Frobenius norm of the tensor"),
        nss_nt_per_m: F64 => (
            "nss_nt_per_m",
            "nT/m",
            "none",
            "normalised source strength sqrt(-l2^2 - l1*l3) of the tensor's eigenvalues l1 >= l2 >= l3",
        ),
        fit_residual_nt: F64 => (
            "fit_residual_nt",
            "nT",
            "none",
            "RMS misfit of the linear-field model over the sensors",
        ),
        phase: Phase => ("phase", "1", "none", PHASE_DESCRIPTION),
        flags: U32 => ("flags", "1", "none", flags::DESCRIPTION),
    }
}

record! {
    NavFrame = "nav_frame", contiguous_seq = true {
        seq: U64 => ("seq", "1", "none", "sequence number, +1 per navigation sample"),
        t_s: F64 => ("t_s", "s", "none", "time on the magnetic frames' clock"),
        geodetic[a: 3]: F64 => (
            ["lat_deg", "lon_deg", "height_m"][a],
            ["deg", "deg", "m"][a],
            "WGS84",
            ["latitude of the navigation reference point", "longitude of the navigation reference point", "ellipsoidal height of the navigation reference point"][a],
        ),
        enu_m[a: 3]: F64 => (
            format!("{}_m", ["east", "north", "up"][a]),
            "m",
            "local-ENU",
            format!("{} of the navigation reference point from the survey's origin; NaN when geodetic", ["east", "north", "up"][a]),
        ),
        attitude_deg[a: 3]: F64 => (
            format!("{}_deg", ["roll", "pitch", "heading"][a]),
            "deg",
            "NED",
            format!("{} of the platform axes in north-east-down; NaN when a quaternion is given", ["roll", "pitch", "heading"][a]),
        ),
        quaternion[a: 4]: F64 => (
            format!("q_{}", ["w", "x", "y", "z"][a]),
            "1",
            "NED",
            format!("attitude quaternion platform to north-east-down, component {}; NaN when angles are given", ["w", "x", "y", "z"][a]),
        ),
        velocity_ned_m_s[a: 3]: F64 => (
            format!("vel_{}_m_s", NED[a]),
            "m/s",
            "NED",
            format!("velocity, {} component; NaN when absent", NED[a]),
        ),
    }
}

record! {
    GeoFrame = "geo_frame", contiguous_seq = true {
        seq: U64 => ("seq", "1", "none", "sequence number of the corrected frame"),
        t_s: F64 => ("t_s", "s", "none", "time since the start of the session"),
        position_ned_m[a: 3]: F64 => (
            format!("pos_{}_m", NED[a]),
            "m",
            "local-NED",
            format!("array centre from the survey origin, {} component; NaN without navigation", NED[a]),
        ),
        geodetic[a: 3]: F64 => (
            GEODETIC[a],
            GEODETIC_UNIT[a],
            "WGS84",
            format!("array centre, {}; NaN without a geodetic origin", ["latitude", "longitude", "ellipsoidal height"][a]),
        ),
        quaternion[a: 4]: F64 => (
            format!("q_{}", ["w", "x", "y", "z"][a]),
            "1",
            "NED",
            format!("attitude quaternion, the array's axes into north-east-down, component {}", ["w", "x", "y", "z"][a]),
        ),
        b_ned_nt[k: N_SENSORS][a: 3]: F64 => (
            format!("s{}_{}_nt", k + 1, NED[a]),
            "nT",
            "NED",
            format!("calibrated field at sensor {}, {} component; NaN when unusable", k + 1, NED[a]),
        ),
        centre_ned_nt[a: 3]: F64 => (
            format!("centre_{}_nt", NED[a]),
            "nT",
            "NED",
            "field at the array centre from the linear-field fit",
        ),
        gradient_ned_nt_per_m[g: 5]: F64 => (
            format!("g_{}_nt_per_m", GRADIENT_NED[g]),
            "nT/m",
            "NED",
            format!(
                "gradient tensor component G_{} = dB_{}/dx_{} in north-east-down (G_dd = -G_nn - G_ee)",
                GRADIENT_NED[g],
                &GRADIENT_NED[g][..1],
                &GRADIENT_NED[g][1..]
            ),
        ),
        nss_nt_per_m: F64 => ("nss_nt_per_m", "nT/m", "none", "normalised source strength of the tensor"),
        main_field_ned_nt[a: 3]: F64 => (
            format!("main_{}_nt", NED[a]),
            "nT",
            "NED",
            "World Magnetic Model main field at the array centre; NaN without a survey date and geodetic position",
        ),
        anomaly_total_nt: F64 => (
            "anomaly_total_nt",
            "nT",
            "none",
            "total-field anomaly |B_centre| - |B_main|",
        ),
        flags: U32 => ("flags", "1", "none", flags::DESCRIPTION),
        line: U32 => (
            "line",
            "1",
            "none",
            "survey line, 1, 2, ... in the order flown; 0 in a turn or without navigation",
        ),
        phase: Phase => ("phase", "1", "none", PHASE_DESCRIPTION),
    }
}

record! {
    GeoTargetFrame = "geo_target", contiguous_seq = true {
        seq: U64 => ("seq", "1", "none", "target number, from 0 in the order found"),
        t_s: F64 => ("t_s", "s", "none", "time of the peak of the target's first pass"),
        position_ned_m[a: 3]: F64 => (
            format!("pos_{}_m", NED[a]),
            "m",
            "local-NED",
            format!("target position from the survey origin, {} component", NED[a]),
        ),
        position_sigma_m[a: 3]: F64 => (
            format!("pos_sigma_{}_m", NED[a]),
            "m",
            "local-NED",
            format!("1-sigma of the target position, {} component", NED[a]),
        ),
        geodetic[a: 3]: F64 => (
            GEODETIC[a],
            GEODETIC_UNIT[a],
            "WGS84",
            format!("target {}; NaN without a geodetic origin", ["latitude", "longitude", "ellipsoidal height"][a]),
        ),
        moment_ned_am2[a: 3]: F64 => (
            format!("moment_{}_am2", NED[a]),
            "A·m²",
            "NED",
            format!("target moment, {} component", NED[a]),
        ),
        moment_sigma_am2[a: 3]: F64 => (
            format!("moment_sigma_{}_am2", NED[a]),
            "A·m²",
            "NED",
            format!("1-sigma of the moment, {} component", NED[a]),
        ),
        nss_peak_nt_per_m: F64 => ("nss_peak_nt_per_m", "nT/m", "none", "strongest normalised source strength over its passes"),
        chi2_per_dof: F64 => (
            "chi2_per_dof",
            "1",
            "none",
            "chi-square per degree of freedom of the passes' positions about the merged one; NaN for one pass",
        ),
        misfit_rel: F64 => (
            "misfit_rel",
            "1",
            "none",
            "what the dipole fit leaves of the sensors' differences beyond their noise over what it explains, RMS, best pass; large when the source is not a dipole",
        ),
        middle_eigenvalue_ratio: F64 => (
            "middle_eigenvalue_ratio",
            "1",
            "none",
            "the tensor's middle eigenvalue over its largest, in magnitude, largest over the passes: near 0 for a line source, 0.3-0.5 for a dipole",
        ),
        passes: U32 => ("passes", "1", "none", "passes merged into the target"),
        quality: U32 => ("quality", "1", "none", target_quality::DESCRIPTION),
    }
}

record! {
    GeoLineFrame = "geo_line", contiguous_seq = true {
        seq: U64 => ("seq", "1", "none", "segment number, from 0 in the order found"),
        t_s: F64 => ("t_s", "s", "none", "time of the peak of the segment's first pass"),
        a_ned_m[a: 3]: F64 => (
            format!("a_{}_m", NED[a]),
            "m",
            "local-NED",
            format!("first end of the segment from the survey origin, {} component", NED[a]),
        ),
        b_ned_m[a: 3]: F64 => (
            format!("b_{}_m", NED[a]),
            "m",
            "local-NED",
            format!("second end of the segment from the survey origin, {} component", NED[a]),
        ),
        a_geodetic[a: 3]: F64 => (
            format!("a_{}", GEODETIC[a]),
            GEODETIC_UNIT[a],
            "WGS84",
            format!("first end's {}; NaN without a geodetic origin", ["latitude", "longitude", "ellipsoidal height"][a]),
        ),
        b_geodetic[a: 3]: F64 => (
            format!("b_{}", GEODETIC[a]),
            GEODETIC_UNIT[a],
            "WGS84",
            format!("second end's {}; NaN without a geodetic origin", ["latitude", "longitude", "ellipsoidal height"][a]),
        ),
        azimuth_deg: F64 => ("azimuth_deg", "deg", "local-NED", "direction from north towards east, 0-180"),
        azimuth_sigma_deg: F64 => ("azimuth_sigma_deg", "deg", "none", "1-sigma of the azimuth"),
        dip_deg: F64 => ("dip_deg", "deg", "local-NED", "below the horizontal towards the second end; 0 when held level"),
        dip_sigma_deg: F64 => ("dip_sigma_deg", "deg", "none", "1-sigma of the dip; 0 when held level"),
        across_sigma_m: F64 => (
            "across_sigma_m",
            "m",
            "none",
            "1-sigma of the position across the line, horizontal, at the middle of its crossings",
        ),
        down_sigma_m: F64 => ("down_sigma_m", "m", "none", "1-sigma of the depth at the middle of its crossings"),
        current_a: F64 => ("current_a", "A", "none", "current along the azimuth; NaN for a line without one"),
        current_sigma_a: F64 => ("current_sigma_a", "A", "none", "1-sigma of the current"),
        moment_across_am: F64 => (
            "moment_across_am",
            "A·m²/m",
            "line",
            "magnetic moment per length across the line, horizontal, to the right of the azimuth; NaN for a line without one",
        ),
        moment_normal_am: F64 => (
            "moment_normal_am",
            "A·m²/m",
            "line",
            "magnetic moment per length normal to the line and the across direction, down for a level line; NaN for a line without one",
        ),
        moment_sigma_across_am: F64 => ("moment_sigma_across_am", "A·m²/m", "line", "1-sigma of moment_across_am"),
        moment_sigma_normal_am: F64 => ("moment_sigma_normal_am", "A·m²/m", "line", "1-sigma of moment_normal_am"),
        nss_peak_nt_per_m: F64 => ("nss_peak_nt_per_m", "nT/m", "none", "strongest normalised source strength over its passes"),
        chi2_per_dof: F64 => ("chi2_per_dof", "1", "none", "chi-square per degree of freedom of the joint fit to its passes' frames"),
        misfit_rel: F64 => (
            "misfit_rel",
            "1",
            "none",
            "what the line fit leaves of the sensors' differences beyond their noise over what it explains, RMS",
        ),
        passes: U32 => ("passes", "1", "none", "passes fitted together"),
        source: U32 => ("source", "1", "none", "line source number, shared by the segments of one pipe joined at bends"),
        joined: U32 => ("joined", "1", "none", "bit 0: the first end is joined to another segment at a bend; bit 1: the second"),
    }
}

record! {
    TargetFrame = "target_frame", contiguous_seq = false {
        seq: U64 => ("seq", "1", "none", "seq of the pass's strongest frame"),
        t_s: F64 => ("t_s", "s", "none", "time of that frame"),
        position_m[a: 3]: F64 => (
            format!("pos_{}_m", AXES[a]),
            "m",
            "platform",
            format!("target position from the array centre (platform frame at seq), axis {}", AXES[a]),
        ),
        position_sigma_m[a: 3]: F64 => (
            format!("pos_sigma_{}_m", AXES[a]),
            "m",
            "platform",
            format!("1-sigma of the target position, axis {}", AXES[a]),
        ),
        moment_am2[a: 3]: F64 => (
            format!("moment_{}_am2", AXES[a]),
            "A·m²",
            "platform",
            format!("target moment, axis {}", AXES[a]),
        ),
        moment_sigma_am2[a: 3]: F64 => (
            format!("moment_sigma_{}_am2", AXES[a]),
            "A·m²",
            "platform",
            format!("1-sigma of the target moment, axis {}", AXES[a]),
        ),
        nss_peak_nt_per_m: F64 => (
            "nss_peak_nt_per_m",
            "nT/m",
            "none",
            "peak normalised source strength of the pass",
        ),
        frames: U32 => ("frames", "1", "none", "frames in the pass"),
        frames_used: U32 => ("frames_used", "1", "none", "frames around the peak used for the estimate"),
    }
}

/// File-level metadata: written into every Parquet file's schema metadata
/// (keys `magpipe.*`), read back by `FileMeta::from_schema_metadata` (feature `io`).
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
}

/// The name of a phase code as written to files (`unknown` never occurs for
/// frames built through [`Phase`]).
pub fn phase_name(code: u8) -> &'static str {
    Phase::from_code(code).map(Phase::as_str).unwrap_or("unknown")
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
        names_are_unique::<CorrectedFrame>();
        names_are_unique::<TargetFrame>();
        for c in RawFrame::columns().iter().chain(CorrectedFrame::columns()).chain(TruthFrame::columns()) {
            if c.unit == "nT" {
                assert!(c.name.ends_with("_nt"), "{}", c.name);
            }
            if c.unit == "deg" {
                assert!(c.name.ends_with("_deg"), "{}", c.name);
            }
        }
        // The on-disk order, which files written by earlier versions share.
        let names = |cols: &[Column]| cols.iter().map(|c| c.name.clone()).collect::<Vec<_>>();
        let raw = names(RawFrame::columns());
        assert_eq!(raw.len(), 19);
        assert_eq!((raw[2].as_str(), raw[13].as_str(), raw[17].as_str()), ("s1_x_nt", "s4_z_nt", "phase"));
        let corrected = names(CorrectedFrame::columns());
        assert_eq!(corrected.len(), 27);
        assert_eq!((corrected[25].as_str(), corrected[26].as_str()), ("phase", "flags"));
        assert_eq!(names(TruthFrame::columns()).len(), 39);
        assert_eq!(names(TargetFrame::columns()).len(), 17);
    }

    /// Every column reads back what was written to it, and writes only its
    /// own field: all columns set to distinct values, then all read back.
    #[test]
    fn get_and_set_agree_on_every_column_of_every_frame_type() {
        fn check<R: Record + std::fmt::Debug>() -> usize {
            let value = |i: usize, kind: ColumnKind| match kind {
                ColumnKind::F64 => Value::F64(i as f64 + 0.25),
                ColumnKind::U64 => Value::U64(i as u64 + 7),
                ColumnKind::U32 => Value::U32(i as u32 + 3),
                ColumnKind::Phase => Value::Phase(Phase::Bench as u8),
                ColumnKind::Name => Value::Name(Name::new(&format!("n{i}")).unwrap()),
            };
            let mut r = R::default();
            for (i, c) in R::columns().iter().enumerate() {
                r.set(i, value(i, c.kind));
                assert_eq!(r.get(i), value(i, c.kind), "{} {}", R::SCHEMA_NAME, c.name);
            }
            for (i, c) in R::columns().iter().enumerate() {
                assert_eq!(r.get(i), value(i, c.kind), "{} {} was overwritten", R::SCHEMA_NAME, c.name);
            }
            // The column accessors agree with `get` and `set`, frame by
            // frame, and set only their own column.
            let mut frames = vec![r; 3];
            for (i, c) in R::columns().iter().enumerate().filter(|(_, c)| c.kind == ColumnKind::F64) {
                let mut col = Vec::new();
                R::f64_column(&frames, i, &mut col);
                assert_eq!(col, vec![i as f64 + 0.25; 3], "{} {}", R::SCHEMA_NAME, c.name);
                R::set_f64_column(&mut frames, i, &[-1.0, -2.0, -3.0]);
                for (k, f) in frames.iter().enumerate() {
                    assert_eq!(f.get(i), Value::F64(-1.0 - k as f64), "{} {}", R::SCHEMA_NAME, c.name);
                }
            }
            for (i, c) in R::columns().iter().enumerate() {
                let expected = if c.kind == ColumnKind::F64 { Value::F64(-3.0) } else { value(i, c.kind) };
                assert_eq!(frames[2].get(i), expected, "{} {} set by another column", R::SCHEMA_NAME, c.name);
            }
            if let Some(i) = R::columns().iter().position(|c| c.kind != ColumnKind::F64) {
                assert!(std::panic::catch_unwind(|| R::f64_column(&[R::default()], i, &mut Vec::new())).is_err());
                let mut one = [R::default()];
                let set = std::panic::AssertUnwindSafe(move || R::set_f64_column(&mut one, i, &[0.0]));
                assert!(std::panic::catch_unwind(set).is_err());
            }
            // No field is left out: the columns' widths and the reserved
            // padding make up the whole frame.
            let width = |k: ColumnKind| match k {
                ColumnKind::F64 | ColumnKind::U64 => 8,
                ColumnKind::U32 => 4,
                ColumnKind::Phase => 1,
                ColumnKind::Name => 32,
            };
            let reserved = match R::SCHEMA_NAME {
                "truth_frame" | "geo_frame" => 7,
                "geo_line" => 4,
                "target_frame" | "precal_solution" | "bench_stop" | "base_solution" | "pose_solution" | "nav_frame"
                | "geo_target" => 0,
                _ => 3,
            };
            let bytes: usize = R::columns().iter().map(|c| width(c.kind)).sum();
            assert_eq!(bytes + reserved, std::mem::size_of::<R>(), "{}: a field has no column", R::SCHEMA_NAME);
            // Past the last column there is none.
            let n = R::columns().len();
            assert!(std::panic::catch_unwind(|| R::default().get(n)).is_err(), "{}", R::SCHEMA_NAME);
            n
        }
        assert_eq!(
            check::<RawFrame>() + check::<TruthFrame>() + check::<CorrectedFrame>() + check::<TargetFrame>(),
            102
        );
        use crate::solution::*;
        // Counted by hand from the structs' fields.
        assert_eq!(check::<PrecalibratedFrame>(), 23);
        assert_eq!(check::<PrecalRow>(), 126);
        assert_eq!(check::<StopRow>(), 26);
        assert_eq!(check::<BaseRow>(), 31);
        assert_eq!(check::<PoseRow>(), 71);
        assert_eq!(check::<crate::frame::NavFrame>(), 18);
        assert_eq!(check::<GeoFrame>(), 40);
        assert_eq!(check::<GeoTargetFrame>(), 23);
        assert_eq!(check::<crate::GeoLineFrame>(), 32);
    }
}
