//! The calibration's intermediate results as rows (docs/outputs.md): what
//! the pre-calibration, base-locator and relative-pose stages send each
//! other, and what the recorder writes. Each is a fixed-size record like a
//! frame, so it travels over the same streams and is recorded the same way;
//! the stages rebuild their inputs from these rows, so a user's stage can
//! read, replace or filter any of them.

#[cfg(feature = "shm")]
use iceoryx2::prelude::ZeroCopySend;

use crate::calibration::{POSE_PARAMS, PRECAL_PARAMS};
use crate::columns::AXES;
use crate::frame::Name;
use crate::record;

/// One sensor's pre-calibration (docs/method.md §4): `X1..X9` of eq. (5),
/// their covariance, the fit's residual and counts. `seq` is the sensor's
/// index.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "shm", derive(ZeroCopySend))]
#[repr(C)]
pub struct PrecalRow {
    pub seq: u64,
    pub sensor: Name,
    /// `X1..X9`: offsets nT, the rest dimensionless.
    pub x: [f64; 9],
    pub sigma: [f64; 9],
    pub covariance: [[f64; 9]; 9],
    /// The paper's linearised solution, eqs. (6)–(7).
    pub linearised: [f64; 9],
    /// σ of each over its σ were it the only unknown (coverage check).
    pub inflation: [f64; 9],
    pub residual_rms_nt: f64,
    pub linearised_residual_rms_nt: f64,
    pub iterations: u64,
    pub frames_used: u64,
    pub flagged: u64,
    pub no_reference: u64,
    pub gated: u64,
}

/// Unit of `X_j` (offsets first).
const fn precal_unit(j: usize) -> &'static str {
    if j < 3 { "nT" } else { "1" }
}

const fn precal_cov_unit(i: usize, j: usize) -> &'static str {
    match (i < 3, j < 3) {
        (true, true) => "nT²",
        (false, false) => "1",
        _ => "nT",
    }
}

record! {
    PrecalRow = "precal_solution", contiguous_seq = true {
        seq: U64 => ("seq", "1", "none", "row number: the sensor's index in the instrument file, from 0"),
        sensor: Name => ("sensor", "1", "none", "sensor id from the instrument file"),
        x[j: 9]: F64 => (
            PRECAL_PARAMS[j],
            precal_unit(j),
            "sensor",
            format!("pre-calibration parameter X{} of docs/method.md eq. (5)", j + 1),
        ),
        sigma[j: 9]: F64 => (
            format!("sigma_{}", PRECAL_PARAMS[j]),
            precal_unit(j),
            "sensor",
            format!("1-sigma of X{}", j + 1),
        ),
        covariance[i: 9][j: 9]: F64 => (
            format!("cov_{}_{}", i + 1, j + 1),
            precal_cov_unit(i, j),
            "sensor",
            format!("covariance of X{} and X{}", i + 1, j + 1),
        ),
        linearised[j: 9]: F64 => (
            format!("linearised_{}", PRECAL_PARAMS[j]),
            precal_unit(j),
            "sensor",
            format!("X{} of the paper's linearised solution, eqs. (6)-(7)", j + 1),
        ),
        inflation[j: 9]: F64 => (
            format!("inflation_{}", PRECAL_PARAMS[j]),
            "1",
            "none",
            format!("sigma of X{} over its sigma were it the only unknown (coverage check, docs/method.md section 4)", j + 1),
        ),
        residual_rms_nt: F64 => ("residual_rms_nt", "nT", "none", "RMS of |C| - T over the frames used, exact solution"),
        linearised_residual_rms_nt: F64 => (
            "linearised_residual_rms_nt",
            "nT",
            "none",
            "RMS of |C| - T of the paper's linearised solution, eqs. (6)-(7)",
        ),
        iterations: U64 => ("iterations", "1", "none", "Gauss-Newton iterations of the exact solution"),
        frames_used: U64 => ("frames_used", "1", "none", "sweep frames in the solution"),
        flagged: U64 => ("flagged", "1", "none", "sweep frames left out: saturated, dropped out or not finite"),
        no_reference: U64 => ("no_reference", "1", "none", "sweep frames left out: no reference magnitude"),
        gated: U64 => ("gated", "1", "none", "sweep frames left out by the spike gate"),
    }
}

/// One sensor at one bench stop (docs/method.md §5, first step): every field
/// component regressed on the recorded moment, `Z = a + s·m`, on the
/// pre-calibrated readings. `seq` counts rows: stop by stop, every sensor.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "shm", derive(ZeroCopySend))]
#[repr(C)]
pub struct StopRow {
    pub seq: u64,
    pub sensor: Name,
    /// Stop number in turn order, from 0.
    pub stop: u32,
    pub sensor_index: u32,
    pub azimuth_deg: f64,
    pub t_start_s: f64,
    pub t_mean_s: f64,
    /// Frames of the stop.
    pub stop_frames: u64,
    /// This sensor's frames in the regression; 0 when it had too few
    /// usable ones (the values are then NaN).
    pub frames_used: u64,
    pub moment_mean_am2: f64,
    /// `Σ (m − m̄)²`, (A·m²)².
    pub moment_sxx_am2sq: f64,
    /// Slope `s`: the source field per unit moment, nT/(A·m²).
    pub source_nt_per_am2: [f64; 3],
    /// Intercept `a`: the field at zero moment (the Earth field), nT.
    pub earth_nt: [f64; 3],
    /// Covariance of one residual of the regression (the scatter), nT².
    pub scatter_cov_nt2: [[f64; 3]; 3],
}

impl Default for StopRow {
    fn default() -> Self {
        Self {
            seq: 0,
            sensor: Name::default(),
            stop: 0,
            sensor_index: 0,
            azimuth_deg: f64::NAN,
            t_start_s: f64::NAN,
            t_mean_s: f64::NAN,
            stop_frames: 0,
            frames_used: 0,
            moment_mean_am2: f64::NAN,
            moment_sxx_am2sq: f64::NAN,
            source_nt_per_am2: [f64::NAN; 3],
            earth_nt: [f64::NAN; 3],
            scatter_cov_nt2: [[f64::NAN; 3]; 3],
        }
    }
}

record! {
    StopRow = "bench_stop", contiguous_seq = true {
        seq: U64 => ("seq", "1", "none", "row number: stop by stop, every sensor"),
        sensor: Name => ("sensor", "1", "none", "sensor id from the instrument file"),
        stop: U32 => ("stop", "1", "none", "stop number in turn order, from 0"),
        sensor_index: U32 => ("sensor_index", "1", "none", "the sensor's index in the instrument file, from 0"),
        azimuth_deg: F64 => ("azimuth_deg", "deg", "bench", "encoder azimuth of the stop"),
        t_start_s: F64 => ("t_start_s", "s", "none", "time of the stop's first frame"),
        t_mean_s: F64 => ("t_mean_s", "s", "none", "mean time of the stop's frames"),
        stop_frames: U64 => ("stop_frames", "1", "none", "frames of the stop"),
        frames_used: U64 => (
            "frames_used",
            "1",
            "none",
            "this sensor's frames in the regression; 0 when too few were usable (values NaN)",
        ),
        moment_mean_am2: F64 => ("moment_mean_am2", "A·m²", "source", "mean recorded moment over the frames used"),
        moment_sxx_am2sq: F64 => ("moment_sxx_am2sq", "(A·m²)²", "source", "sum of (m - mean m)^2 over the frames used"),
        source_nt_per_am2[a: 3]: F64 => (
            format!("source_{}_nt_per_am2", AXES[a]),
            "nT/(A·m²)",
            "sensor-calibrated",
            format!("slope of the field on the moment (source field per unit moment), calibrated axis {}", AXES[a]),
        ),
        earth_nt[a: 3]: F64 => (
            format!("earth_{}_nt", AXES[a]),
            "nT",
            "sensor-calibrated",
            format!("intercept at zero moment (the Earth field), calibrated axis {}", AXES[a]),
        ),
        scatter_cov_nt2[a: 3][b: 3]: F64 => (
            format!("scatter_cov_{}{}_nt2", AXES[a], AXES[b]),
            "nT²",
            "sensor-calibrated",
            format!("covariance of one regression residual, axes {} and {} (the scatter)", AXES[a], AXES[b]),
        ),
    }
}

/// What a [`BaseRow`] holds (its `kind` column).
pub mod base_kind {
    /// A per-azimuth filter result, docs/method.md Table 3.
    pub const AZIMUTH: &str = "azimuth";
    /// A parameter of the whole-turn fit.
    pub const PARAM: &str = "param";
    /// One entry of the whole-turn fit's covariance.
    pub const COVARIANCE: &str = "covariance";
    /// One whitened measurement residual of the whole-turn fit.
    pub const RESIDUAL: &str = "residual";
    /// The whole-turn fit's summary and the direction with `|M|` fixed.
    pub const FIT: &str = "fit";
}

/// The base locator's result (docs/method.md §5), in long form: one row per
/// azimuth fix, whole-turn parameter, covariance entry, residual, and one
/// summary row; `kind` says which ([`base_kind`]), columns that do not apply
/// are NaN or 0.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "shm", derive(ZeroCopySend))]
#[repr(C)]
pub struct BaseRow {
    pub seq: u64,
    pub kind: Name,
    /// Parameter name (`param`, `covariance`: of `index`).
    pub name: Name,
    /// Azimuth number, parameter index, residual index.
    pub index: u32,
    /// `covariance`: the second parameter; `azimuth`: the stop number.
    pub index2: u32,
    /// `param`: value; `covariance`: the entry; `residual`: the residual;
    /// `fit`: χ².
    pub value: f64,
    /// `param`: its σ; `fit`: the field model's σ the intercepts were
    /// weighted with, nT.
    pub sigma: f64,
    pub estimability: f64,
    pub prior: f64,
    pub prior_sigma: f64,
    pub step: f64,
    pub azimuth_deg: f64,
    pub position_m: [f64; 3],
    pub correction_m: [f64; 3],
    pub sigma_m: [f64; 3],
    /// `azimuth`: `Δ` of eq. (13); `fit`: RMS residual of the direction with `|M|` fixed.
    pub residual_nt: f64,
    pub dof: f64,
    pub misfit_scale: f64,
    pub t_ref_s: f64,
    pub declination_rad: f64,
    pub inclination_rad: f64,
    pub iterations: u32,
    /// `param`: 1 when fitted, 0 when held.
    pub free: u32,
    pub diverged: u32,
    pub converged: u32,
}

impl Default for BaseRow {
    fn default() -> Self {
        Self {
            seq: 0,
            kind: Name::default(),
            name: Name::default(),
            index: 0,
            index2: 0,
            value: f64::NAN,
            sigma: f64::NAN,
            estimability: f64::NAN,
            prior: f64::NAN,
            prior_sigma: f64::NAN,
            step: f64::NAN,
            azimuth_deg: f64::NAN,
            position_m: [f64::NAN; 3],
            correction_m: [f64::NAN; 3],
            sigma_m: [f64::NAN; 3],
            residual_nt: f64::NAN,
            dof: f64::NAN,
            misfit_scale: f64::NAN,
            t_ref_s: f64::NAN,
            declination_rad: f64::NAN,
            inclination_rad: f64::NAN,
            iterations: 0,
            free: 0,
            diverged: 0,
            converged: 0,
        }
    }
}

record! {
    BaseRow = "base_solution", contiguous_seq = true {
        seq: U64 => ("seq", "1", "none", "row number"),
        kind: Name => ("kind", "1", "none", "azimuth | param | covariance | residual | fit"),
        name: Name => ("name", "1", "none", "param, covariance: the parameter's name (see docs/outputs.md)"),
        index: U32 => ("index", "1", "none", "azimuth: its number; param, covariance: the parameter's index; residual: its index"),
        index2: U32 => ("index2", "1", "none", "covariance: the second parameter's index; azimuth: the stop number"),
        value: F64 => ("value", "varies", "bench", "param: the value (unit in its name); covariance: the entry; residual: whitened residual; fit: chi^2"),
        sigma: F64 => ("sigma", "varies", "bench", "param: 1-sigma"),
        estimability: F64 => ("estimability", "1", "none", "param: eta = 1 - sigma+/sigma- (NaN: fixed or no prior)"),
        prior: F64 => ("prior", "varies", "bench", "param: prior mean and start value"),
        prior_sigma: F64 => ("prior_sigma", "varies", "bench", "param: prior 1-sigma (inf: none)"),
        step: F64 => ("step", "varies", "bench", "param: step of the numerical Jacobian"),
        azimuth_deg: F64 => ("azimuth_deg", "deg", "bench", "azimuth: encoder azimuth"),
        position_m[a: 3]: F64 => (
            format!("position_{}_m", AXES[a]),
            "m",
            "lab",
            format!("azimuth: base sensor from the dipole, lab axis {} (Table 3)", AXES[a]),
        ),
        correction_m[a: 3]: F64 => (
            format!("correction_{}_m", AXES[a]),
            "m",
            "lab",
            format!("azimuth: correction to the a-priori position, lab axis {}", AXES[a]),
        ),
        sigma_m[a: 3]: F64 => (
            format!("sigma_{}_m", AXES[a]),
            "m",
            "lab",
            format!("azimuth: 1-sigma of the position, lab axis {}", AXES[a]),
        ),
        residual_nt: F64 => ("residual_nt", "nT", "none", "azimuth: residual of eq. (13); fit: RMS residual of the direction with |M| fixed"),
        dof: F64 => ("dof", "1", "none", "fit: measurements minus free parameters"),
        misfit_scale: F64 => ("misfit_scale", "1", "none", "fit: factor the covariance was scaled by (1 unless the misfit inflated it)"),
        t_ref_s: F64 => ("t_ref_s", "s", "none", "fit: reference time of the Earth field's drift"),
        declination_rad: F64 => ("declination_rad", "rad", "lab", "fit: dipole declination with |M| fixed (end of docs/method.md §5)"),
        inclination_rad: F64 => ("inclination_rad", "rad", "lab", "fit: dipole inclination with |M| fixed"),
        iterations: U32 => ("iterations", "1", "none", "azimuth, fit: iterations"),
        free: U32 => ("free", "1", "none", "param: 1 when fitted, 0 when held at its prior"),
        diverged: U32 => ("diverged", "1", "none", "azimuth: 1 when the filter diverged (last good position kept)"),
        converged: U32 => ("converged", "1", "none", "fit: 1 when the whole-turn fit converged"),
    }
}

/// How a pose parameter came out (the `status_*` columns of [`PoseRow`]).
pub mod pose_status {
    pub const ESTIMATED: u32 = 0;
    /// Not in the variant: held at its a-priori value.
    pub const FIXED: u32 = 1;
    /// Dropped by the estimability analysis (docs/method.md eq. 16).
    pub const DROPPED: u32 = 2;
}

/// One sensor's pose for one variant (docs/method.md §6): the 12 parameters
/// of eq. (15), their σ and η, and what the decomposition dropped; `applied`
/// marks the variant the calibration file applies. The variant `sweep` is
/// the rotation from the pre-calibration sweep alone.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "shm", derive(ZeroCopySend))]
#[repr(C)]
pub struct PoseRow {
    pub seq: u64,
    pub sensor: Name,
    pub variant: Name,
    pub value: [f64; 12],
    pub sigma: [f64; 12],
    pub estimability: [f64; 12],
    pub position_m: [f64; 3],
    pub chi2_per_measurement: f64,
    /// Sweep: RMS of `C_i − R_relᵀ C_b` per component, nT.
    pub residual_rms_nt: f64,
    /// Sweep: frames used.
    pub samples: u64,
    pub status: [u32; 12],
    /// 0, or `k` when the parameter was the `k`-th dropped.
    pub dropped_order: [u32; 12],
    pub sensor_index: u32,
    pub applied: u32,
}

impl Default for PoseRow {
    fn default() -> Self {
        Self {
            seq: 0,
            sensor: Name::default(),
            variant: Name::default(),
            value: [0.0; 12],
            sigma: [f64::NAN; 12],
            estimability: [f64::NAN; 12],
            position_m: [f64::NAN; 3],
            chi2_per_measurement: f64::NAN,
            residual_rms_nt: f64::NAN,
            samples: 0,
            status: [pose_status::FIXED; 12],
            dropped_order: [0; 12],
            sensor_index: 0,
            applied: 0,
        }
    }
}

/// Unit of pose parameter `i` (rotations and cross-angles in rad).
const fn pose_unit(i: usize) -> &'static str {
    if i >= 3 && i < 6 { "m" } else { "rad" }
}

record! {
    PoseRow = "pose_solution", contiguous_seq = true {
        seq: U64 => ("seq", "1", "none", "row number: sensor by sensor, every variant"),
        sensor: Name => ("sensor", "1", "none", "sensor id from the instrument file"),
        variant: Name => ("variant", "1", "none", "3 | 6 | 9 | 12 | 6+sweep | sweep (docs/method.md §6)"),
        value[i: 12]: F64 => (POSE_PARAMS[i], pose_unit(i), "platform", format!("pose parameter {} of eq. (15)", POSE_PARAMS[i])),
        sigma[i: 12]: F64 => (
            format!("sigma_{}", POSE_PARAMS[i]),
            pose_unit(i),
            "platform",
            "1-sigma, the bench geometry's uncertainty included; NaN when not estimated",
        ),
        estimability[i: 12]: F64 => (
            format!("eta_{}", POSE_PARAMS[i]),
            "1",
            "none",
            "estimability eta = 1 - sigma+/sigma- (eq. 16); for a dropped parameter, when it was dropped",
        ),
        position_m[a: 3]: F64 => (
            format!("position_{}_m", AXES[a]),
            "m",
            "platform",
            format!("calibrated sensor position, platform axis {}", AXES[a]),
        ),
        chi2_per_measurement: F64 => ("chi2_per_measurement", "1", "none", "chi^2 per measurement of the fit; NaN for sweep"),
        residual_rms_nt: F64 => ("residual_rms_nt", "nT", "none", "sweep: RMS of C_i - R^T C_base per component"),
        samples: U64 => ("samples", "1", "none", "sweep: frames used"),
        status[i: 12]: U32 => (
            format!("status_{}", POSE_PARAMS[i]),
            "1",
            "none",
            "0 estimated, 1 held at its a-priori value, 2 dropped by the estimability analysis",
        ),
        dropped_order[i: 12]: U32 => (
            format!("dropped_order_{}", POSE_PARAMS[i]),
            "1",
            "none",
            "0, or k when the parameter was the k-th dropped",
        ),
        sensor_index: U32 => ("sensor_index", "1", "none", "the sensor's index in the instrument file, from 0"),
        applied: U32 => ("applied", "1", "none", "1 for the variant the calibration file applies"),
    }
}
