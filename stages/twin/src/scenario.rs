//! The scenario file (`SCENARIO.toml`): what the twin simulates, and the true
//! errors it hides in the data. See `examples/scenarios/paper-bench.toml` for
//! a commented example.

use std::path::{Path, PathBuf};

use magpipe_schemas::instrument::Instrument;
use serde::{Deserialize, Serialize};

use crate::TwinError;

pub const FORMAT: &str = "magpipe-scenario";
pub const VERSION: u32 = 1;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    pub format: String,
    pub version: u32,
    pub name: String,
    #[serde(default)]
    pub description: String,
    /// Seed of every random draw: the same seed gives the same files.
    pub seed: u64,
    /// The instrument file, relative to this scenario file.
    pub instrument: PathBuf,
    /// Sample rate, Hz.
    pub rate_hz: f64,
    pub earth: EarthSpec,
    #[serde(rename = "truth")]
    pub truth: TruthSpec,
    #[serde(default)]
    pub precal: Option<PrecalSpec>,
    #[serde(default)]
    pub bench: Option<BenchRun>,
    #[serde(default)]
    pub survey: Option<SurveySpec>,
    #[serde(default)]
    pub faults: FaultSpec,
}

/// The Earth's field: a constant vector or the World Magnetic Model, with an
/// optional uniform gradient and a slow diurnal variation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EarthSpec {
    /// `constant` (uses `field_ned_nt`) or `wmm` (uses the site and date).
    pub model: EarthModel,
    #[serde(default)]
    pub field_ned_nt: Option<[f64; 3]>,
    #[serde(default)]
    pub latitude_deg: Option<f64>,
    #[serde(default)]
    pub longitude_deg: Option<f64>,
    #[serde(default)]
    pub altitude_m: Option<f64>,
    /// `YYYY-MM-DD`.
    #[serde(default)]
    pub date: Option<String>,
    /// `∂B_i/∂x_j` in the lab frame, nT/m (symmetric and traceless in a
    /// source-free region). Zero when absent.
    #[serde(default)]
    pub gradient_nt_per_m: Option<[[f64; 3]; 3]>,
    /// Amplitude of a sinusoidal variation of the field magnitude, nT.
    #[serde(default)]
    pub diurnal_amplitude_nt: f64,
    #[serde(default = "default_diurnal_period")]
    pub diurnal_period_s: f64,
}

fn default_diurnal_period() -> f64 {
    86_400.0
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EarthModel {
    Constant,
    Wmm,
}

/// The true errors of the instrument, which calibration must find.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TruthSpec {
    #[serde(rename = "sensor")]
    pub sensors: Vec<SensorTruth>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorTruth {
    pub id: String,
    /// True conversion `B = K (u − Δ)` (docs/method.md §7 "calibrated" columns).
    pub offset_nt: [f64; 3],
    pub k: [[f64; 3]; 3],
    /// Mounting rotation of the sensor's axes relative to the platform
    /// (rotation vector, degrees).
    #[serde(default)]
    pub rotation_deg: [f64; 3],
    /// True position minus nominal position, platform frame, m.
    #[serde(default)]
    pub displacement_m: [f64; 3],
}

/// The pre-calibration sweep (docs/method.md §4).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PrecalSpec {
    pub coverage: Coverage,
    /// Sphere: number of random attitudes.
    #[serde(default)]
    pub attitudes: Option<usize>,
    /// Two-axis: heading steps of the outer axis, deg.
    #[serde(default)]
    pub heading_step_deg: Option<f64>,
    /// Two-axis: pitch angles of the inner axis, deg.
    #[serde(default)]
    pub pitch_deg: Option<Vec<f64>>,
    /// Time held at each attitude, s.
    pub dwell_s: f64,
    /// Where the sweep is done, lab frame, m.
    #[serde(default)]
    pub location_ned_m: [f64; 3],
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Coverage {
    /// Uniformly random attitudes over the whole rotation group.
    Sphere,
    /// A two-axis schedule: headings × pitches.
    TwoAxis,
}

/// The rotating-bench experiment (docs/method.md §5–§6).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BenchRun {
    #[serde(default)]
    pub start_azimuth_deg: f64,
    /// Step between stops; the turn is a full circle and back to the start.
    pub azimuth_step_deg: f64,
    /// Time at each stop, s.
    pub dwell_s: f64,
    pub source: SourceMode,
    /// DC: seconds on, then seconds off, repeated.
    #[serde(default)]
    pub dc_on_s: Option<f64>,
    #[serde(default)]
    pub dc_off_s: Option<f64>,
    /// AC: frequency of the sinusoidal moment, Hz.
    #[serde(default)]
    pub ac_frequency_hz: Option<f64>,
    /// True dipole position minus the instrument file's nominal one, lab, m.
    #[serde(default)]
    pub dipole_position_error_m: [f64; 3],
    /// True moment direction minus nominal: declination, inclination, deg.
    #[serde(default)]
    pub dipole_direction_error_deg: [f64; 2],
    /// Relative error of the current measurement: a bias drawn once, 1σ.
    #[serde(default)]
    pub moment_scale_error_rel: f64,
    /// Relative noise of the current measurement per sample, 1σ.
    #[serde(default)]
    pub moment_noise_rel: f64,
    /// Drift of the true moment that the current does not show (coil
    /// geometry, temperature), relative per hour.
    #[serde(default)]
    pub moment_drift_rel_per_hour: f64,
    /// Setting error of each stop's azimuth, RMS, deg (the encoder shows the
    /// commanded value).
    #[serde(default)]
    pub azimuth_error_deg_rms: f64,
    /// Tilt of the rotation axis from the lab vertical, rotation about north
    /// and east, deg.
    #[serde(default)]
    pub axis_tilt_deg: [f64; 2],
    /// A finite coil instead of a point dipole.
    #[serde(default)]
    pub coil: Option<CoilSpec>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SourceMode {
    Dc,
    Ac,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CoilSpec {
    pub radius_m: f64,
    #[serde(default = "default_segments")]
    pub segments: usize,
}

fn default_segments() -> usize {
    64
}

/// A survey: parallel lines at constant heading and height over targets.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SurveySpec {
    /// Start of the first line, lab frame, m (z is down: height is −z).
    pub origin_ned_m: [f64; 3],
    pub heading_deg: f64,
    pub lines: usize,
    pub line_length_m: f64,
    /// Offset between lines, to the right of the heading, m.
    pub line_spacing_m: f64,
    pub speed_m_s: f64,
    /// Random attitude wobble, 1σ per angle, deg.
    #[serde(default)]
    pub attitude_noise_deg: f64,
    /// The platform turns from each line's end onto the next line in a half
    /// circle (radius half the spacing), recorded like the lines; without,
    /// it jumps from line to line.
    #[serde(default)]
    pub turns: bool,
    /// Sway of the platform: roll and pitch amplitudes, deg…
    #[serde(default)]
    pub sway_deg: [f64; 2],
    /// …and their periods, s.
    #[serde(default = "default_sway_period")]
    pub sway_period_s: [f64; 2],
    #[serde(default, rename = "target")]
    pub targets: Vec<TargetSpec>,
    /// Buried pipes and cables: line sources a dipole does not describe.
    #[serde(default, rename = "pipe")]
    pub pipes: Vec<PipeSpec>,
    /// The navigation the platform records (GNSS/INS), for the `nav` output.
    #[serde(default)]
    pub navigation: Option<NavigationSim>,
}

fn default_sway_period() -> [f64; 2] {
    [4.0, 6.0]
}

/// A buried pipe or cable: a polyline (a bend at each inner point; ends
/// far beyond the survey for one that runs through it) carrying a current
/// from its first point towards its last, and magnetised along its length
/// (a steel pipe: the induced and remanent moment per metre together).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PipeSpec {
    /// Its points, lab frame, m: two or more.
    pub points_ned_m: Vec<[f64; 3]>,
    #[serde(default)]
    pub current_a: f64,
    /// Magnetic moment per metre, lab frame (NED), A·m²/m.
    #[serde(default)]
    pub moment_per_length_am: [f64; 3],
}

/// A simulated GNSS/INS: the platform's true pose at its own rate, with
/// white noise, on WGS84 around the survey's origin (the lab frame's zero).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NavigationSim {
    pub rate_hz: f64,
    /// 1σ per axis, m.
    #[serde(default)]
    pub position_noise_m: f64,
    /// 1σ per angle, deg.
    #[serde(default)]
    pub attitude_noise_deg: f64,
    /// Latitude, longitude (deg) and ellipsoidal height (m) of the lab
    /// frame's zero; default: the `[earth]` site at height 0.
    #[serde(default)]
    pub origin_deg: Option<[f64; 3]>,
}

/// A buried magnetic dipole.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TargetSpec {
    pub position_ned_m: [f64; 3],
    pub moment_am2: f64,
    pub declination_deg: f64,
    pub inclination_deg: f64,
}

/// Faults injected into the raw data, so every stage meets bad input.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct FaultSpec {
    /// Probability per frame and sensor of a dropout (NaN values, flag set).
    #[serde(default)]
    pub sensor_dropout_rate: f64,
    /// Probability per frame of a scalar dropout (NaN, flag set).
    #[serde(default)]
    pub scalar_dropout_rate: f64,
    /// Probability per frame and sensor of a spike on one axis.
    #[serde(default)]
    pub spike_rate: f64,
    #[serde(default)]
    pub spike_nt: f64,
}

/// A scenario with its instrument, loaded and checked.
#[derive(Debug, Clone)]
pub struct LoadedScenario {
    pub scenario: Scenario,
    pub instrument: Instrument,
    pub scenario_path: PathBuf,
    pub instrument_path: PathBuf,
    /// SHA-256 of the scenario and instrument files.
    pub scenario_sha256: String,
    pub instrument_sha256: String,
}

impl Scenario {
    pub fn load(path: &Path) -> Result<LoadedScenario, TwinError> {
        let text =
            std::fs::read_to_string(path).map_err(|source| TwinError::Io { path: path.to_path_buf(), source })?;
        // A scenario may start from another (`base = "FILE.toml"`), as an
        // instrument file may; the whole is what the twin runs. Its
        // `instrument` is found from this file's folder, so a scenario in
        // another folder names it again.
        let own: toml::Table = toml::from_str(&text)
            .map_err(|source| TwinError::Toml { path: path.to_path_buf(), source: Box::new(source) })?;
        let text = if own.contains_key("base") {
            toml::to_string(&magpipe_schemas::instrument::with_base(path, &text)?).unwrap_or(text)
        } else {
            text
        };
        let scenario: Scenario = toml::from_str(&text)
            .map_err(|source| TwinError::Toml { path: path.to_path_buf(), source: Box::new(source) })?;
        let instrument_path = path.parent().unwrap_or(Path::new(".")).join(&scenario.instrument);
        let instrument = Instrument::load(&instrument_path)
            .map_err(|source| TwinError::Instrument { scenario: path.to_path_buf(), source: Box::new(source) })?;
        scenario.validate(path, &instrument)?;
        Ok(LoadedScenario {
            scenario_sha256: magpipe_schemas::provenance::sha256_hex(text.as_bytes()),
            instrument_sha256: magpipe_schemas::provenance::sha256_file(&instrument_path)?,
            scenario,
            instrument,
            scenario_path: path.to_path_buf(),
            instrument_path,
        })
    }

    pub fn validate(&self, path: &Path, inst: &Instrument) -> Result<(), TwinError> {
        let bad = |field: &str, message: String| {
            Err(TwinError::Invalid { path: path.to_path_buf(), field: field.into(), message })
        };
        if self.format != FORMAT || self.version != VERSION {
            return bad("format", format!("expected format = \"{FORMAT}\", version = {VERSION}"));
        }
        if !(self.rate_hz > 0.0 && self.rate_hz.is_finite()) {
            return bad("rate_hz", "must be positive".into());
        }
        for s in &inst.sensors {
            if !self.truth.sensors.iter().any(|t| t.id == s.id) {
                return bad("truth.sensor", format!("no true errors for sensor `{}` of the instrument", s.id));
            }
        }
        if let Some(t) = self.truth.sensors.iter().find(|t| !inst.sensors.iter().any(|s| s.id == t.id)) {
            return bad("truth.sensor", format!("`{}` is not a sensor of instrument `{}`", t.id, inst.id));
        }
        match self.earth.model {
            EarthModel::Constant if self.earth.field_ned_nt.is_none() => {
                return bad("earth.field_ned_nt", "needed for model = \"constant\"".into());
            }
            EarthModel::Wmm
                if self.earth.latitude_deg.is_none()
                    || self.earth.longitude_deg.is_none()
                    || self.earth.date.is_none() =>
            {
                return bad("earth", "model = \"wmm\" needs latitude_deg, longitude_deg and date".into());
            }
            _ => {}
        }
        if let Some(p) = &self.precal {
            if p.dwell_s * self.rate_hz < 1.0 {
                return bad("precal.dwell_s", "shorter than one sample".into());
            }
            match p.coverage {
                Coverage::Sphere if p.attitudes.unwrap_or(0) < 1 => {
                    return bad("precal.attitudes", "coverage = \"sphere\" needs attitudes ≥ 1".into());
                }
                Coverage::TwoAxis
                    if p.heading_step_deg.is_none_or(|s| s <= 0.0)
                        || p.pitch_deg.as_ref().is_none_or(Vec::is_empty) =>
                {
                    return bad(
                        "precal",
                        "coverage = \"two_axis\" needs heading_step_deg > 0 and a list pitch_deg".into(),
                    );
                }
                _ => {}
            }
        }
        if let Some(b) = &self.bench {
            if !(b.azimuth_step_deg > 0.0 && b.azimuth_step_deg <= 360.0) {
                return bad("bench.azimuth_step_deg", "must be in (0, 360]".into());
            }
            if b.dwell_s * self.rate_hz < 1.0 {
                return bad("bench.dwell_s", "shorter than one sample".into());
            }
            match b.source {
                SourceMode::Dc if b.dc_on_s.is_none_or(|v| v <= 0.0) || b.dc_off_s.is_none_or(|v| v < 0.0) => {
                    return bad("bench", "source = \"dc\" needs dc_on_s > 0 and dc_off_s ≥ 0".into());
                }
                SourceMode::Ac if b.ac_frequency_hz.is_none_or(|f| f <= 0.0 || f >= self.rate_hz / 2.0) => {
                    return bad(
                        "bench.ac_frequency_hz",
                        format!("must be positive and below the Nyquist rate {} Hz", self.rate_hz / 2.0),
                    );
                }
                _ => {}
            }
        }
        if let Some(s) = &self.survey {
            if s.lines == 0 || s.speed_m_s <= 0.0 || s.line_length_m <= 0.0 {
                return bad("survey", "needs lines ≥ 1, speed_m_s > 0 and line_length_m > 0".into());
            }
            if s.turns && s.line_spacing_m <= 0.0 {
                return bad("survey.turns", "turns need line_spacing_m > 0 (the half circle's diameter)".into());
            }
            if s.sway_period_s.iter().any(|p| p.is_nan() || *p <= 0.0) {
                return bad("survey.sway_period_s", "periods must be positive".into());
            }
            for (i, p) in s.pipes.iter().enumerate() {
                let apart = p.points_ned_m.windows(2).all(|w| w[0] != w[1]);
                if p.points_ned_m.len() < 2 || !apart || p.points_ned_m.iter().flatten().any(|v| !v.is_finite()) {
                    return bad(
                        &format!("survey.pipe[{i}].points_ned_m"),
                        "needs two or more distinct, finite points".into(),
                    );
                }
            }
            if let Some(n) = &s.navigation {
                if !(n.rate_hz > 0.0 && n.rate_hz <= self.rate_hz) {
                    return bad(
                        "survey.navigation.rate_hz",
                        format!("must be positive and at most the sample rate {} Hz", self.rate_hz),
                    );
                }
                if n.origin_deg.is_none() && (self.earth.latitude_deg.is_none() || self.earth.longitude_deg.is_none()) {
                    return bad(
                        "survey.navigation.origin_deg",
                        "needed when [earth] gives no latitude_deg and longitude_deg".into(),
                    );
                }
            }
        }
        if self.precal.is_none() && self.bench.is_none() && self.survey.is_none() {
            return bad("scenario", "has no [precal], [bench] or [survey]: nothing to simulate".into());
        }
        Ok(())
    }
}
