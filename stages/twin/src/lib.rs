//! The digital twin of the calibration bench and of a survey: simulated raw
//! frames with their ground truth, deterministic for a seed.
//!
//! The twin is the independent truth of every calibration test: it hides the
//! errors of a [`scenario::TruthSpec`] in raw data exactly as an instrument
//! would deliver them (docs/method.md §1: readings in each sensor's own axes after
//! the passport conversion), and writes the truth beside the data in the
//! calibration-file format.
//!
//! Signal chain for sensor `k` (all fields in nT):
//!
//! 1. the lab-frame field at the sensor's true position: Earth
//!    ([`earth::EarthField`]) plus the source (bench dipole or coil, survey
//!    targets);
//! 2. into the sensor's calibrated axes: `C = (R_lab_platform · R_platform_cal,k)ᵀ B`,
//!    where `R_platform_cal,k` is the mounting rotation times the rotation `Q`
//!    that the sensor's true-vs-passport conversion hides from a scalar
//!    calibration (`magpipe_physics::sensor_model`);
//! 3. white noise `N(0, σ²)` per axis, referred to the field;
//! 4. the raw reading `Z = T⁻¹ (C + n + X_o)`, the inverse of the true
//!    pre-calibration of docs/method.md eq. (5); saturation clips at the sensor's
//!    range and sets the flag.

pub mod earth;
pub mod navigation;
pub mod scenario;
#[cfg(feature = "io")]
pub mod session;
pub mod sim;
#[cfg(feature = "stage")]
pub mod stage;
pub mod truth;

use std::path::PathBuf;

pub use scenario::{LoadedScenario, Scenario};
pub use sim::Twin;
pub use truth::TargetError;

#[derive(Debug, thiserror::Error)]
pub enum TwinError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: {source}")]
    Toml { path: PathBuf, source: Box<toml::de::Error> },
    #[error("{path}: {field}: {message}")]
    Invalid { path: PathBuf, field: String, message: String },
    #[error("{scenario}: its instrument file: {source}")]
    Instrument { scenario: PathBuf, source: Box<magpipe_schemas::SchemaError> },
    #[error(transparent)]
    Schema(Box<magpipe_schemas::SchemaError>),
}

impl From<magpipe_schemas::SchemaError> for TwinError {
    fn from(e: magpipe_schemas::SchemaError) -> Self {
        TwinError::Schema(Box::new(e))
    }
}
