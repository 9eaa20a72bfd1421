//! Stage 2 of the calibration, docs/method.md §5: where the base sensor is
//! relative to the dipole at every bench position, and the dipole direction.
//!
//! 1. [`reduction`]: the bench frames of each stop reduced to the source
//!    field (regression on the recorded moment) and the Earth field, with
//!    their covariances, for every sensor.
//! 2. [`per_azimuth`]: the paper's iterated Potter filter, one azimuth at a
//!    time (docs/method.md Table 3), and the direction with `|M|` fixed.
//! 3. [`joint`]: the whole turn at once, with its covariance (**Project**).
//!    Its [`geometry::Geometry`] is what stage 3 builds on.

pub mod geometry;
pub mod joint;
pub mod per_azimuth;
pub mod reduction;
pub mod rows;
#[cfg(feature = "stage")]
pub mod stage;

use magpipe_physics::least_squares::LsqError;
use magpipe_physics::sensor_model::TriangularCorrection;
use magpipe_schemas::calibration::{AzimuthResult, BenchCalibration};

use geometry::Nominal;
use joint::{JointConfig, JointFit, StopInput};
use per_azimuth::{AzimuthFix, PerAzimuthConfig};
use reduction::{CalibratedStop, StopData};

/// Fewest distinct azimuths the whole-turn fit accepts.
pub const MIN_AZIMUTHS: usize = 3;

#[derive(Debug, thiserror::Error)]
pub enum LocatorError {
    #[error(
        "the bench turn has {found} distinct azimuths with a usable base-sensor (`{base}`) source field; at least {MIN_AZIMUTHS} are needed (the paper turns in 30° steps through a full circle)"
    )]
    TooFewAzimuths { found: usize, base: String },
    #[error("whole-turn fit: {0}")]
    Fit(#[from] LsqError),
}

#[derive(Debug, Clone, Default, PartialEq)]
pub struct LocatorConfig {
    pub per_azimuth: PerAzimuthConfig,
    pub joint: JointConfig,
}

impl LocatorConfig {
    /// The priors and Earth-model σ (at most: eq. 13c) of `inst`'s bench,
    /// the latter overridden by `field_model_sigma_nt`.
    pub fn for_instrument(inst: &magpipe_schemas::instrument::Instrument, field_model_sigma_nt: Option<f64>) -> Self {
        let mut joint = JointConfig::from_instrument(inst);
        if let Some(s) = field_model_sigma_nt {
            joint.earth_model_sigma_nt = s;
        }
        Self { joint, ..Default::default() }
    }
}

/// [`BaseLocation::per_azimuth_swing`].
#[derive(Debug, Clone, PartialEq)]
pub struct PerAzimuthSwing {
    /// Largest distance of a per-azimuth position from the whole turn's, m.
    pub worst_m: f64,
    pub at_deg: f64,
    pub words: String,
}

/// The stage-2 result.
#[derive(Debug, Clone)]
pub struct BaseLocation {
    pub per_azimuth: Vec<AzimuthFix>,
    /// Dipole declination and inclination of the per-azimuth method (rad),
    /// and its RMS residual per stop (nT).
    pub per_azimuth_direction: ((f64, f64), f64),
    pub joint: JointFit,
    /// Stops used, in order (index into the reduction's stops).
    pub stop_indices: Vec<usize>,
}

/// The base sensor's calibrated stops (those with usable data).
pub fn base_stops(stops: &[StopData], base: usize, precal: &TriangularCorrection) -> (Vec<usize>, Vec<CalibratedStop>) {
    stops
        .iter()
        .enumerate()
        .filter_map(|(i, s)| s.sensors.get(base).and_then(|o| o.as_ref()).map(|st| (i, st.calibrated(precal))))
        .unzip()
}

/// Runs stage 2 on reduced stops with the base sensor's pre-calibration.
pub fn locate(
    stops: &[StopData],
    base: usize,
    base_id: &str,
    precal: &TriangularCorrection,
    nominal: &Nominal,
    cfg: &LocatorConfig,
) -> Result<BaseLocation, LocatorError> {
    let (indices, cal) = base_stops(stops, base, precal);
    let mut distinct: Vec<i64> =
        indices.iter().map(|&i| (stops[i].azimuth_deg.rem_euclid(360.0) * 10.0).round() as i64 % 3600).collect();
    distinct.sort_unstable();
    distinct.dedup();
    if distinct.len() < MIN_AZIMUTHS {
        return Err(LocatorError::TooFewAzimuths { found: distinct.len(), base: base_id.into() });
    }
    let _span = tracing::info_span!("base_locator", stops = indices.len()).entered();
    let per_azimuth: Vec<AzimuthFix> = indices
        .iter()
        .zip(&cal)
        .map(|(&i, c)| per_azimuth::locate(stops[i].azimuth_deg, c, nominal, &cfg.per_azimuth))
        .collect();
    for f in per_azimuth.iter().filter(|f| f.diverged) {
        tracing::warn!(
            azimuth_deg = f.azimuth_deg,
            residual_nt = f.residual_nt,
            "per-azimuth filter diverged (residual grew); kept the last good position"
        );
    }
    let inputs: Vec<StopInput> = indices
        .iter()
        .zip(cal)
        .map(|(&i, base)| StopInput { azimuth_deg: stops[i].azimuth_deg, t_mean_s: stops[i].t_mean_s, base })
        .collect();
    let joint = joint::fit(nominal, &inputs, &cfg.joint)?;
    tracing::info!(
        chi2_per_measurement = joint.fit.chi2_per_measurement(),
        iterations = joint.fit.iterations,
        "whole-turn fit"
    );
    if joint.fit.misfit_scale > 3.0 {
        tracing::warn!(
            chi2_per_dof = joint.fit.misfit_scale,
            "the whole-turn model leaves residuals well above the noise: a source coil whose radius the instrument file does not state (bench.coil_radius_m), or a lab field less uniform than bench.field_model_sigma_nt says (a site gradient); σ scaled up"
        );
    }
    let g = joint.geometry();
    let known = |k: usize| {
        let psi = joint.psi_rad(&joint.fit.x, k);
        (g.r_lab_platform(psi), g.lab_position(psi, &nominal.base_position_m) - g.dipole_m)
    };
    let refs: Vec<&CalibratedStop> = inputs.iter().map(|s| &s.base).collect();
    let per_azimuth_direction = per_azimuth::direction_with_fixed_moment(&refs, &known, nominal, &cfg.per_azimuth);
    Ok(BaseLocation { per_azimuth, per_azimuth_direction, joint, stop_indices: indices })
}

impl BaseLocation {
    /// The whole turn fitted again to `stops` (the same stops, reduced
    /// from frames pre-calibrated anew) under `cfg`: the site gradient in
    /// the state once the sweep has measured it (docs/method.md eq. 13a).
    /// The per-azimuth rows stay the first fit's.
    pub fn refit(&self, stops: &[StopData], base: usize, cfg: &JointConfig) -> Result<BaseLocation, LocatorError> {
        let inputs = self.stop_inputs(stops, base, &TriangularCorrection::identity());
        let joint = joint::fit(&self.joint.nominal, &inputs, cfg)?;
        Ok(BaseLocation { joint, ..self.clone() })
    }

    /// The whole turn's inputs from the base sensor's stops among `stops`
    /// with `through` applied.
    fn stop_inputs(&self, stops: &[StopData], base: usize, through: &TriangularCorrection) -> Vec<StopInput> {
        self.sensor_stops(stops, base, through)
            .into_iter()
            .map(|(j, base)| {
                let s = &stops[self.stop_indices[j]];
                StopInput { azimuth_deg: s.azimuth_deg, t_mean_s: s.t_mean_s, base }
            })
            .collect()
    }

    /// The whole turn's covariance with what the base sensor's
    /// pre-calibration does to it (eq. 13d): `stops` are in the axes of
    /// `precal`, whose parameters have covariance `covariance`. A common
    /// error of every stop's intercept, the vertical offset's above all,
    /// goes into the Earth field; the intercepts' scatter cannot show it.
    pub fn consider_precal(
        &mut self,
        stops: &[StopData],
        base: usize,
        precal: &TriangularCorrection,
        covariance: &nalgebra::SMatrix<f64, 9, 9>,
    ) {
        let mut perturbed = Vec::with_capacity(9);
        for j in 0..9 {
            let step = 1e-3 * covariance[(j, j)].max(0.0).sqrt();
            let mut to = *precal;
            to.x[j] += step;
            match TriangularCorrection::between(precal, &to) {
                Some(m) if step > 0.0 => perturbed.push((self.stop_inputs(stops, base, &m), step)),
                _ => perturbed.push((Vec::new(), 0.0)),
            }
        }
        self.joint.consider(&perturbed, covariance);
    }

    /// Sensor `k`'s calibrated stops among those the whole turn used, each
    /// with its whole-turn stop index.
    pub fn sensor_stops(
        &self,
        stops: &[StopData],
        k: usize,
        precal: &TriangularCorrection,
    ) -> Vec<(usize, CalibratedStop)> {
        self.stop_indices
            .iter()
            .enumerate()
            .filter_map(|(j, &i)| stops[i].sensors.get(k).and_then(|o| o.as_ref()).map(|s| (j, s.calibrated(precal))))
            .collect()
    }

    /// The calibration-file form (docs/method.md Table 3 rows, and the joint fit).
    pub fn to_calibration(&self) -> BenchCalibration {
        let x = &self.joint.fit.x;
        let azimuths = self
            .per_azimuth
            .iter()
            .enumerate()
            .map(|(k, f)| AzimuthResult {
                azimuth_deg: f.azimuth_deg,
                position_m: f.position_m.into(),
                correction_m: f.correction_m.into(),
                residual_nt: Some(f.residual_nt),
                sigma_m: Some(f.sigma_m.into()),
                azimuth_error_deg: Some(x[geometry::index::GLOBAL + k].to_degrees()),
                diverged: f.diverged,
            })
            .collect();
        let ((dec, inc), _) = self.per_azimuth_direction;
        BenchCalibration {
            joint: self.joint.to_group(),
            azimuths,
            per_azimuth_direction_deg: Some([dec.to_degrees(), inc.to_degrees()]),
            per_azimuth_swing: self.per_azimuth_swing().map(|s| s.words).unwrap_or_default(),
        }
    }

    /// How far the per-azimuth positions stray from the whole turn's, and
    /// why; `None` when within 3 σ of it (or 1 mm).
    ///
    /// Each stop gives three field components for three position unknowns,
    /// so each row fits its stop exactly whatever the geometry: the row's
    /// residual says nothing. What the per-azimuth model holds at nominal —
    /// the base sensor's axes (tilt, azimuth zero) and the moment's
    /// direction — the whole turn estimates, and a field direction that is
    /// off reads as a displaced position.
    pub fn per_azimuth_swing(&self) -> Option<PerAzimuthSwing> {
        let g = self.joint.geometry();
        let x = &self.joint.fit.x;
        let base = &self.joint.nominal.base_position_m;
        let (mut worst_m, mut at_deg, mut sigma_m) = (0.0, f64::NAN, 0.0f64);
        for (k, f) in self.per_azimuth.iter().enumerate() {
            let whole = g.lab_position(self.joint.psi_rad(x, k), base) - g.dipole_m;
            let off = (f.position_m - whole).norm();
            sigma_m = sigma_m.max(f.sigma_m.norm());
            if off > worst_m {
                (worst_m, at_deg) = (off, f.azimuth_deg);
            }
        }
        if worst_m <= (3.0 * sigma_m).max(1e-3) {
            return None;
        }
        use geometry::index::*;
        let nominal = &self.joint.nominal;
        let mrad = |v: f64| v * 1e3;
        let words = format!(
            "the per-azimuth positions stray up to {:.1} mm from the whole turn's (at {at_deg:.0}°) although each fits its stop exactly: \
             that model holds the base sensor's axes and the moment's direction at their nominal values, and the whole turn finds \
             the base tilted by ({:+.2}, {:+.2}) mrad, its azimuth zero at {:+.2} mrad and the moment's declination {:+.2} mrad, \
             inclination {:+.2} mrad from nominal; a field direction that is off reads as a displaced position. \
             The whole-turn solution is the bench's answer",
            worst_m * 1e3,
            mrad(x[BASE_TILT_X]),
            mrad(x[BASE_TILT_Y]),
            mrad(x[AZIMUTH_ZERO]),
            mrad(x[DECLINATION] - nominal.declination_rad),
            mrad(x[INCLINATION] - nominal.inclination_rad),
        );
        Some(PerAzimuthSwing { worst_m, at_deg, words })
    }
}
