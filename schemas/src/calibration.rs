//! The calibration file (`calibration.toml`, versioned): everything the three
//! calibration stages of docs/method.md produce, each parameter with its standard
//! deviation and estimability, and provenance. The twin writes its ground
//! truth in the same format (`kind = "truth"`), so an estimate compares with
//! truth name by name.
//!
//! Parameter groups and their names (radians, metres, nT; dimensionless where
//! no unit is named):
//!
//! * `sensor.precal` — docs/method.md eq. (5), `X1..X9`: [`PRECAL_PARAMS`].
//!   Corrected field `C = (I − U) Z − X_o`.
//! * `sensor.pose` — docs/method.md eq. (15), relative to the base sensor, in
//!   the platform frame (= the base sensor's calibrated axes):
//!   [`POSE_PARAMS`]. `position_m` is the calibrated position, platform
//!   frame, origin where the instrument file puts it (the base sensor sits at
//!   its nominal position by definition).
//! * `bench.joint` — the whole-turn fit of docs/method.md §5 (Project):
//!   [`BENCH_PARAMS`]; `bench.azimuth` — the per-azimuth filter results
//!   (docs/method.md Table 3).

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::SchemaError;

pub const FORMAT: &str = "magpipe-calibration";
pub const VERSION: u32 = 1;

/// Method.md eq. (5) `X1..X9`, in order.
pub const PRECAL_PARAMS: [&str; 9] = [
    "offset_x_nt",
    "offset_y_nt",
    "offset_z_nt",
    "scale_x",
    "scale_y",
    "scale_z",
    "nonorth_xy",
    "nonorth_xz",
    "nonorth_yz",
];

/// Method.md eq. (15), in order.
pub const POSE_PARAMS: [&str; 12] = [
    "rotation_x_rad",
    "rotation_y_rad",
    "rotation_z_rad",
    "displacement_x_m",
    "displacement_y_m",
    "displacement_z_m",
    "beta12_rad",
    "beta13_rad",
    "beta21_rad",
    "beta23_rad",
    "beta31_rad",
    "beta32_rad",
];

/// Whole-turn bench fit, in the *bench frame*: z down along the rotation
/// axis, x the turntable's x axis at encoder 0, origin on the axis level with
/// the base sensor's nominal height. Dipole position: from that origin.
/// Lever arm: base sensor from the rotation axis, turntable frame (platform
/// at azimuth 0). Dipole direction: declination from north towards
/// east, inclination positive down. Moment: the true magnitude when the
/// current reads the instrument file's nominal moment. Azimuth zero, base
/// tilt: heading, roll (`x`) and pitch (`y`) of the base sensor's calibrated
/// axes in the turntable frame. Axis tilt: of the rotation axis from the lab
/// vertical, about north and east (magnetic data cannot see gravity: an
/// estimate holds it at 0). Earth: the field on the rotation axis, bench
/// frame, with a linear drift over the turn from the first stop's mean time.
/// Gradient: the site's uniform gradient of the Earth field, bench frame,
/// symmetric and traceless (`dd = −nn − ee`), nT/m (docs/method.md eq. 13a).
/// Moment drift: the source's relative change per second from the first
/// stop's mean time, which its current reading does not show (eq. 13b).
pub const BENCH_PARAMS: [&str; 26] = [
    "dipole_n_m",
    "dipole_e_m",
    "dipole_d_m",
    "lever_x_m",
    "lever_y_m",
    "lever_z_m",
    "dipole_declination_rad",
    "dipole_inclination_rad",
    "moment_am2",
    "azimuth_zero_rad",
    "base_tilt_x_rad",
    "base_tilt_y_rad",
    "axis_tilt_n_rad",
    "axis_tilt_e_rad",
    "earth_n_nt",
    "earth_e_nt",
    "earth_d_nt",
    "earth_drift_n_nt_per_s",
    "earth_drift_e_nt_per_s",
    "earth_drift_d_nt_per_s",
    "gradient_nn_nt_per_m",
    "gradient_ne_nt_per_m",
    "gradient_nd_nt_per_m",
    "gradient_ee_nt_per_m",
    "gradient_ed_nt_per_m",
    "moment_drift_rel_per_s",
];

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum CalibrationKind {
    /// Ground truth of a simulation.
    Truth,
    /// Produced by the calibration stages.
    #[default]
    Estimate,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum ParamStatus {
    #[default]
    Estimated,
    /// Held at its a-priori value (not in the state vector).
    Fixed,
    /// Removed by the estimability analysis (docs/method.md eq. 16).
    Dropped,
    /// A simulator's true value.
    Truth,
}

/// One parameter: value, 1σ, estimability `η = 1 − σ⁺/σ⁻` (docs/method.md §6).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Param {
    pub value: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sigma: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub estimability: Option<f64>,
    #[serde(default)]
    pub status: ParamStatus,
}

impl Param {
    pub fn truth(value: f64) -> Self {
        Self { value, sigma: None, estimability: None, status: ParamStatus::Truth }
    }

    pub fn estimate(value: f64, sigma: f64, estimability: Option<f64>) -> Self {
        Self { value, sigma: Some(sigma), estimability, status: ParamStatus::Estimated }
    }
}

pub type ParamGroup = BTreeMap<String, Param>;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Calibration {
    pub format: String,
    pub version: u32,
    /// `cal-` and the first 12 hex digits of the content hash.
    pub id: String,
    pub kind: CalibrationKind,
    pub instrument_id: String,
    pub base_sensor: String,
    pub provenance: Provenance,
    #[serde(rename = "sensor")]
    pub sensors: Vec<SensorCalibration>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bench: Option<BenchCalibration>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub closing_check: Option<ClosingCheck>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub site_gradient: Option<SiteGradientResult>,
}

/// The lab's gradient, measured in the pre-calibration sweep and taken out
/// of the pre-calibration and the sweep's rotations (docs/method.md §6,
/// eqs. 17b–17c).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SiteGradientResult {
    /// How fast the field's magnitude changes along the field, nT/m.
    pub along_field_nt_per_m: Param,
    /// How fast it changes across the field, nT/m.
    pub across_field_nt_per_m: Param,
    /// The gradient tensor, nT/m, in a lab frame whose z is the field's
    /// direction (x set by one of the sweep's attitudes).
    pub tensor_field_frame_nt_per_m: [[f64; 3]; 3],
    /// Of the fit to the sweep's windows of still attitude (1 for noise alone).
    pub chi2_per_dof: f64,
    pub windows: u32,
    /// How much the gradient lowers the fit's χ², and how much it must to
    /// be taken out (ten times the parameters it brings: one angle per
    /// window lets it fit noise where there is no gradient).
    pub chi2_improvement: f64,
    pub chi2_improvement_needed: f64,
    /// Taken out of the calibration (`chi2_improvement` above the need);
    /// when not, `across_field_nt_per_m` is mostly what the free angles
    /// made of the noise.
    pub applied: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct Provenance {
    pub software_version: String,
    pub created_utc: String,
    /// What produced it, in words (`magpipe simulate paper-bench.toml seed 1`).
    pub source: String,
    /// Input files by name → SHA-256.
    #[serde(default)]
    pub inputs_sha256: BTreeMap<String, String>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorCalibration {
    pub id: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub precal: Option<PrecalResult>,
    /// Absent for the base sensor, which defines the platform frame.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pose: Option<PoseResult>,
    /// The other variants that were fitted (docs/method.md §6), for comparison;
    /// `pose` is the one applied.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub pose_variants: Vec<PoseResult>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PrecalResult {
    /// RMS of `|C| − T` over the frames used, nT (0 for truth).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub residual_rms_nt: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frames_used: Option<u64>,
    pub params: ParamGroup,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PoseResult {
    /// Which variant of docs/method.md §6 (`3`, `6`, `9`, `12`), `sweep` (vector
    /// matching in the pre-calibration sweep), `6+sweep` (both combined) or
    /// `truth`.
    pub variant: String,
    /// Calibrated position, platform frame, m.
    pub position_m: [f64; 3],
    pub params: ParamGroup,
    /// Parameters removed by the estimability analysis (eq. 16).
    #[serde(default)]
    pub dropped: Vec<String>,
    /// What the dropped parameters restrict, in words; empty when none.
    #[serde(default)]
    pub restriction: String,
    /// `χ²` per measurement of the fit (about 1 when model and noise agree).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub chi2_per_measurement: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct BenchCalibration {
    pub joint: ParamGroup,
    #[serde(default, rename = "azimuth")]
    pub azimuths: Vec<AzimuthResult>,
    /// Dipole declination and inclination of the paper's per-azimuth method
    /// (`|M|` fixed, end of docs/method.md §5), deg.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub per_azimuth_direction_deg: Option<[f64; 2]>,
    /// Why the per-azimuth positions swing around the turn, in words
    /// (empty when they do not).
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub per_azimuth_swing: String,
}

/// One stop of the turn (docs/method.md Table 3).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AzimuthResult {
    pub azimuth_deg: f64,
    /// Base sensor from the dipole, lab frame (NED), m.
    pub position_m: [f64; 3],
    /// Correction to the a-priori position, m (zero in truth).
    pub correction_m: [f64; 3],
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub residual_nt: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sigma_m: Option<[f64; 3]>,
    /// Setting error of this stop, true minus encoder, deg (whole-turn fit).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub azimuth_error_deg: Option<f64>,
    /// The filter stopped because the residual grew (docs/method.md eq. 13); the
    /// position is the last good estimate.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub diverged: bool,
}

/// End of docs/method.md §6: the calibrated system locates the dipole.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClosingCheck {
    pub passed: bool,
    /// Stops used.
    pub stops: u32,
    pub position_error_m: f64,
    pub position_tolerance_m: f64,
    pub moment_error_am2: f64,
    pub moment_tolerance_am2: f64,
    /// In the pre-calibration sweep (a uniform field): the worst sensor's
    /// disagreement with the base sensor beyond what the best rotation
    /// leaves, RMS per component, nT — the field error the applied pose
    /// puts into every survey frame.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sweep_excess_nt: Option<f64>,
    /// Its sensor.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sweep_sensor: Option<String>,
    /// What the stated noise allows: 4 × the fluxgate noise, nT.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sweep_tolerance_nt: Option<f64>,
    /// Each bench stop predicted from the others (leave-one-azimuth-out).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub held_out: Option<HeldOutCheck>,
}

/// The bench stops predicted one at a time by the calibration under test:
/// the whole-turn geometry fitted without the stop, the applied poses, the
/// stop's setting from the base sensor there (docs/method.md eq. 17a).
/// Figures are at the nominal moment, in the platform frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HeldOutCheck {
    pub passed: bool,
    pub stops: u32,
    /// `χ²` of the predicted source fields over its degrees of freedom,
    /// against the measurement and geometry covariances.
    pub chi2_per_dof: f64,
    /// The largest `χ²/dof` allowed: 1 + 4σ of one stop's spread (the
    /// stops share the geometry, so their χ² are not independent).
    pub chi2_per_dof_limit: f64,
    /// RMS per component of measured minus predicted source field over
    /// every sensor and stop, nT, and what the covariances make of it.
    pub field_rms_nt: f64,
    pub field_expected_nt: f64,
    /// RMS per component of that error's difference from the base
    /// sensor's, over their distance, nT/m, and its expected value.
    pub gradient_rms_nt_per_m: f64,
    pub gradient_expected_nt_per_m: f64,
    /// The stop predicted worst: its azimuth, deg, and `χ²/dof`.
    pub worst_azimuth_deg: f64,
    pub worst_chi2_per_dof: f64,
}

impl Calibration {
    pub fn new(kind: CalibrationKind, instrument_id: &str, base_sensor: &str, provenance: Provenance) -> Self {
        Self {
            format: FORMAT.into(),
            version: VERSION,
            id: String::new(),
            kind,
            instrument_id: instrument_id.into(),
            base_sensor: base_sensor.into(),
            provenance,
            sensors: Vec::new(),
            bench: None,
            closing_check: None,
            site_gradient: None,
        }
    }

    pub fn sensor(&self, id: &str) -> Option<&SensorCalibration> {
        self.sensors.iter().find(|s| s.id == id)
    }

    /// Serialises with a fresh id derived from the content.
    pub fn to_toml(&mut self) -> String {
        self.id.clear();
        let body = render(self);
        self.id = format!("cal-{}", &crate::provenance::sha256_hex(body.as_bytes())[..12]);
        render(self)
    }

    pub fn save(&mut self, path: &Path) -> Result<(), SchemaError> {
        let text = self.to_toml();
        std::fs::write(path, text).map_err(|source| SchemaError::Io { path: path.to_path_buf(), source })
    }

    pub fn load(path: &Path) -> Result<Self, SchemaError> {
        let text =
            std::fs::read_to_string(path).map_err(|source| SchemaError::Io { path: path.to_path_buf(), source })?;
        Self::parse(path, &text)
    }

    pub fn parse(path: &Path, text: &str) -> Result<Self, SchemaError> {
        let cal: Self =
            toml::from_str(text).map_err(|source| SchemaError::Toml { path: path.to_path_buf(), source })?;
        cal.validate(path)?;
        Ok(cal)
    }

    /// Checks format, version, parameter names and finiteness.
    pub fn validate(&self, path: &Path) -> Result<(), SchemaError> {
        let bad =
            |field: String, message: String| Err(SchemaError::Invalid { path: path.to_path_buf(), field, message });
        if self.format != FORMAT {
            return bad("format".into(), format!("is `{}`, expected `{FORMAT}`", self.format));
        }
        if self.version != VERSION {
            return bad(
                "version".into(),
                format!("{} is not supported; this magpipe reads version {VERSION}", self.version),
            );
        }
        if !self.sensors.iter().any(|s| s.id == self.base_sensor) {
            return bad("base_sensor".into(), format!("`{}` has no [[sensor]] entry", self.base_sensor));
        }
        for s in &self.sensors {
            if let Some(p) = &s.precal {
                check_group(path, &format!("sensor `{}`.precal", s.id), &p.params, &PRECAL_PARAMS)?;
            }
            if let Some(p) = &s.pose {
                check_group(path, &format!("sensor `{}`.pose", s.id), &p.params, &POSE_PARAMS)?;
                if let Some(d) = p.dropped.iter().find(|d| !POSE_PARAMS.contains(&d.as_str())) {
                    return bad(format!("sensor `{}`.pose.dropped", s.id), format!("`{d}` is not a pose parameter"));
                }
            }
        }
        if let Some(b) = &self.bench {
            check_group(path, "bench.joint", &b.joint, &BENCH_PARAMS)?;
        }
        Ok(())
    }
}

/// TOML with one line per parameter (`name = { value = …, sigma = … }`).
fn render(cal: &Calibration) -> String {
    let plain = toml::to_string(cal).unwrap_or_default();
    let Ok(mut doc) = plain.parse::<toml_edit::DocumentMut>() else {
        return plain;
    };
    inline_parameters(doc.as_table_mut());
    doc.to_string()
}

fn inline_parameters(table: &mut toml_edit::Table) {
    for (key, item) in table.iter_mut() {
        let is_group = key.get() == "params" || key.get() == "joint";
        match item {
            toml_edit::Item::Table(t) if is_group => {
                for (mut name, p) in t.iter_mut() {
                    name.leaf_decor_mut().set_suffix(" ");
                    if let toml_edit::Item::Table(pt) = p {
                        *p = toml_edit::Item::Value(toml_edit::Value::InlineTable(
                            std::mem::take(pt).into_inline_table(),
                        ));
                    }
                }
            }
            toml_edit::Item::Table(t) => inline_parameters(t),
            toml_edit::Item::ArrayOfTables(a) => a.iter_mut().for_each(inline_parameters),
            _ => {}
        }
    }
}

fn check_group(path: &Path, group: &str, params: &ParamGroup, known: &[&str]) -> Result<(), SchemaError> {
    for (name, p) in params {
        let bad = |message: String| {
            Err(SchemaError::Invalid { path: path.to_path_buf(), field: format!("{group}.{name}"), message })
        };
        if !known.contains(&name.as_str()) {
            return bad(format!("unknown parameter; known: {}", known.join(", ")));
        }
        if !p.value.is_finite() {
            return bad("value must be finite".into());
        }
        if p.sigma.is_some_and(|s| !(s >= 0.0 && s.is_finite())) {
            return bad("sigma must be finite and non-negative".into());
        }
        if p.estimability.is_some_and(|e| !(e.is_finite() && e <= 1.0)) {
            return bad("estimability must be finite and at most 1".into());
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Calibration {
        let mut c = Calibration::new(
            CalibrationKind::Estimate,
            "tmg",
            "s2",
            Provenance { source: "test".into(), ..Default::default() },
        );
        for id in ["s1", "s2"] {
            let params = PRECAL_PARAMS
                .iter()
                .enumerate()
                .map(|(i, n)| (n.to_string(), Param::estimate(i as f64 * 0.5, 0.1, None)))
                .collect();
            let pose = (id != "s2").then(|| PoseResult {
                variant: "9".into(),
                position_m: [0.25, 0.0, 0.0],
                params: [("beta12_rad".to_string(), Param::estimate(1e-3, 1e-5, Some(0.99)))].into_iter().collect(),
                dropped: vec!["beta13_rad".into()],
                restriction: "no vertical field".into(),
                chi2_per_measurement: Some(1.02),
            });
            c.sensors.push(SensorCalibration {
                id: id.into(),
                precal: Some(PrecalResult { residual_rms_nt: Some(1.0), frames_used: Some(10), params }),
                pose,
                pose_variants: Vec::new(),
            });
        }
        c
    }

    #[test]
    fn round_trips_and_gets_a_content_id() {
        let mut c = sample();
        let text = c.to_toml();
        assert!(c.id.starts_with("cal-") && c.id.len() == 16);
        let back = Calibration::parse(Path::new("c.toml"), &text).expect("valid");
        assert_eq!(back, c);
        let mut changed = sample();
        changed.sensors[0].precal.as_mut().map(|p| p.params.get_mut("scale_x").map(|x| x.value = 9.0));
        changed.to_toml();
        assert_ne!(changed.id, c.id);
    }

    #[test]
    fn unknown_or_non_finite_parameters_are_refused() {
        let mut c = sample();
        let text = c.to_toml().replace("scale_x = {", "scale_q = {");
        let e = Calibration::parse(Path::new("c.toml"), &text).unwrap_err();
        assert!(e.to_string().contains("scale_q"), "{e}");
        let mut c = sample();
        c.sensors[0].precal.as_mut().map(|p| p.params.get_mut("scale_x").map(|x| x.value = f64::NAN));
        assert!(c.validate(Path::new("c.toml")).is_err());
    }
}
