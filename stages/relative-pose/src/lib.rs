//! Stage 3 of the calibration, docs/method.md §6: the pose of every other sensor
//! relative to the base sensor, from the same bench stops as stage 2
//! ([`bench_fit`]), from the pre-calibration sweep ([`sweep`]), and both
//! combined; then the closing check ([`closing`]).
//!
//! Cross-angle convention (see `magpipe_physics::pose`): `C_i = B_i + Σ_j
//! E_ij B_j`, `β_ij = E_ij`; a field with no vertical component cannot show
//! `β13`, `β23` (they multiply `B_z`) — the paper's `β31, β32` in its own
//! index order.

pub mod bench_fit;
pub mod calibration;
pub mod closing;
pub mod site_gradient;
#[cfg(feature = "stage")]
pub mod stage;
pub mod sweep;

use magpipe_base_locator::BaseLocation;
use magpipe_base_locator::joint::JointConfig;
use magpipe_base_locator::reduction::StopData;
use magpipe_physics::least_squares::LsqError;
use magpipe_physics::pose::CROSS_ANGLE_INDEX;
use magpipe_physics::sensor_model::TriangularCorrection;
use magpipe_schemas::calibration::{POSE_PARAMS, Param, ParamStatus, PoseResult};
use magpipe_schemas::instrument::Instrument;
use nalgebra::Vector3;

use bench_fit::{Dropped, PoseConfig, PoseFit, SensorProblem, SensorStop, Variant};
use sweep::{SweepAccumulator, SweepRotation};

#[derive(Debug, thiserror::Error)]
pub enum PoseError {
    #[error("sensor `{sensor}`: {found} bench stops with usable data; at least 3 are needed")]
    TooFewStops { sensor: String, found: usize },
    #[error("sensor `{sensor}`, variant {variant}: {source}")]
    Fit { sensor: String, variant: &'static str, source: LsqError },
    #[error("variant `{0}` needs the pre-calibration sweep of the whole array, and the session has none")]
    NoSweep(&'static str),
    #[error("the bench turn with the site gradient the sweep measured: {0}")]
    Bench(#[from] magpipe_base_locator::LocatorError),
}

/// Every variant fitted for one sensor.
#[derive(Debug, Clone)]
pub struct SensorPoses {
    pub id: String,
    pub index: usize,
    pub fits: Vec<PoseFit>,
    pub sweep: Option<SweepRotation>,
    /// Index into `fits` of the one applied.
    pub selected: usize,
}

impl SensorPoses {
    pub fn selected(&self) -> &PoseFit {
        &self.fits[self.selected]
    }
}

/// Fits every variant (each with the decomposition) for every non-base
/// sensor. `stops` are reduced from pre-calibrated frames (each sensor's
/// calibrated axes); `precal` is each sensor's pre-calibration and its
/// covariance, which the sweep (sums of raw readings) needs; `selected`
/// picks the variant to apply, by default `6+sweep` when the session has a
/// sweep of the whole array and `12` otherwise. Warns of nothing: a misfit
/// is worth a warning on the poses the calibration applies
/// ([`warn_on_misfits`]), not on a pass it does again.
pub fn estimate(
    instrument: &Instrument,
    stops: &[StopData],
    loc: &BaseLocation,
    precal: &[(TriangularCorrection, nalgebra::SMatrix<f64, 9, 9>)],
    sweep: Option<&SweepAccumulator>,
    cfg: &PoseConfig,
    selected: Option<Variant>,
) -> Result<Vec<SensorPoses>, PoseError> {
    let base = instrument.base_index();
    let mut out = Vec::new();
    for (k, spec) in instrument.sensors.iter().enumerate() {
        if k == base {
            continue;
        }
        let cal = loc.sensor_stops(stops, k, &TriangularCorrection::identity());
        if cal.len() < 3 {
            return Err(PoseError::TooFewStops { sensor: spec.id.clone(), found: cal.len() });
        }
        let sw = sweep.and_then(|a| a.solve(k, &precal[k].0, &precal[base].0, &precal[k].1, &precal[base].1));
        let problem = SensorProblem {
            joint: &loc.joint,
            stops: cal.iter().map(|(j, s)| SensorStop { joint_stop: *j, stop: s }).collect(),
            nominal_position_m: Vector3::from(spec.position_m),
            sweep: sw.as_ref(),
            cfg: cfg.clone(),
        };
        let want = selected.unwrap_or(if sw.is_some() { Variant::V6Sweep } else { Variant::V12 });
        if want == Variant::V6Sweep && sw.is_none() {
            return Err(PoseError::NoSweep(want.name()));
        }
        let mut fits = Vec::new();
        for v in Variant::ALL {
            if v == Variant::V6Sweep && sw.is_none() {
                continue;
            }
            let _span = tracing::info_span!("relative_pose", sensor = %spec.id, variant = v.name()).entered();
            let f = problem.fit_decomposed(v).map_err(|source| PoseError::Fit {
                sensor: spec.id.clone(),
                variant: v.name(),
                source,
            })?;
            fits.push(f);
        }
        let selected = fits.iter().position(|f| f.variant == want).unwrap_or(0);
        out.push(SensorPoses { id: spec.id.clone(), index: k, fits, sweep: sw, selected });
    }
    Ok(out)
}

/// Warns of each applied variant whose residuals the noise and the bench
/// do not explain.
pub fn warn_on_misfits(poses: &[SensorPoses]) {
    for p in poses {
        warn_on_misfit(&p.id, p.selected(), &p.fits);
    }
}

/// Residuals well above what the noise and the bench's uncertainty explain
/// in the variant applied (the others are
/// for comparison: a variant without displacement misfits by design) are
/// worth a warning, naming a variant that fits where one does.
fn warn_on_misfit(sensor: &str, applied: &PoseFit, fits: &[PoseFit]) {
    let chi2 = applied.unexplained_misfit;
    if chi2 <= 3.0 {
        return;
    }
    let better = fits
        .iter()
        .filter(|f| f.unexplained_misfit < chi2 / 3.0)
        .min_by(|a, b| a.unexplained_misfit.total_cmp(&b.unexplained_misfit));
    match better {
        Some(b) => tracing::warn!(
            sensor,
            variant = applied.variant.name(),
            chi2_over_expected = chi2,
            "the applied pose variant leaves residuals well above the noise and the bench's uncertainty: {}; variant {} fits them (χ² {:.2}× what is expected, --variant {}); σ scaled up",
            misfit_cause(applied, b),
            b.variant.name(),
            b.unexplained_misfit,
            b.variant.name()
        ),
        None => tracing::warn!(
            sensor,
            variant = applied.variant.name(),
            chi2_over_expected = chi2,
            "the applied pose variant leaves residuals well above the noise and the bench's uncertainty, and no variant fits better: a field the source model lacks (a site gradient across the array, or a coil whose radius bench.coil_radius_m does not state); σ scaled up"
        ),
    }
}

/// What `better` models that `applied` lacks, in words.
fn misfit_cause(applied: &PoseFit, better: &PoseFit) -> String {
    let has_displacement = |f: &PoseFit| f.specs[3..6].iter().any(|p| p.free);
    let first_order = |f: &PoseFit| matches!(f.variant, Variant::V9 | Variant::V12);
    if has_displacement(better) && !has_displacement(applied) {
        let d = better.pose().displacement_m;
        return format!(
            "the sensor sits {:.1} mm from its nominal position and variant {} fits no displacement",
            d.norm() * 1e3,
            applied.variant.name()
        );
    }
    if first_order(applied) && !first_order(better) {
        let deg = better.pose().rotation_rad.norm().to_degrees();
        return format!(
            "its mounting is rotated by {deg:.2}°, more than the first-order model of variant {} holds",
            applied.variant.name()
        );
    }
    format!("variant {} lacks parameters these data need", applied.variant.name())
}

/// What stage 3 makes of the calibration chain's inputs.
#[derive(Debug, Clone)]
pub struct PoseEstimate {
    pub poses: Vec<SensorPoses>,
    /// Each sensor's pre-calibration as the calibration applies it: the
    /// sweep's, with its reference moved to the sensor when the site
    /// gradient was measured (eq. 17c).
    pub precal: Vec<magpipe_precal::SensorPrecal>,
    /// The sweep's sums and the pre-calibrations to apply to them (raw sums
    /// and `precal`, the gradient's part taken out; or the pre-calibrated
    /// sums as they came and identities).
    pub sweep: (SweepAccumulator, Vec<TriangularCorrection>),
    /// The gradient measured, and whether it was taken out.
    pub site_gradient: Option<(site_gradient::SiteGradient, bool)>,
    /// The bench stops in the axes of `precal`, and the whole turn fitted
    /// to them (with the gradient when it was taken out, eq. 13a).
    pub stops: Vec<StopData>,
    pub location: BaseLocation,
}

/// What the calibration chain brings to stage 3.
#[derive(Debug, Clone, Copy)]
pub struct ChainInputs<'a> {
    pub instrument: &'a Instrument,
    /// Each sensor's pre-calibration.
    pub precal: &'a [magpipe_precal::SensorPrecal],
    /// The bench stops, reduced from pre-calibrated frames.
    pub stops: &'a [StopData],
    pub location: &'a BaseLocation,
    /// The sweep's sums of pre-calibrated frames.
    pub sweep: &'a SweepAccumulator,
    pub cfg: &'a PoseConfig,
    /// The variant to apply; `None`: the default ([`estimate`]).
    pub selected: Option<Variant>,
    /// Where the pre-calibration's reference magnitude was read (the scalar
    /// sensor), `None` for a constant one.
    pub reference_m: Option<Vector3<f64>>,
}

/// [`estimate`] from the calibration chain's inputs, with the site gradient
/// measured in the sweep and taken out of both (docs/method.md eqs.
/// 17b–17c).
pub fn estimate_precalibrated(inputs: &ChainInputs<'_>) -> Result<PoseEstimate, PoseError> {
    let nominal: Vec<Vector3<f64>> = inputs.instrument.sensors.iter().map(|s| Vector3::from(s.position_m)).collect();
    let first = gradient_pass(inputs, &nominal)?;
    if !first.site_gradient.as_ref().is_some_and(|(_, applied)| *applied) {
        return Ok(finish(inputs, first));
    }
    // The gradient's difference between sensors goes with where they are:
    // at 2 nT/m a sensor 2 cm from its nominal place sees 0.04 nT that the
    // nominal positions put into its pre-calibration and rotation (100
    // harsh runs: rotations about y biased 4–6 SE). Once more with the
    // positions the first pass found.
    let mut positions = nominal;
    for p in &first.poses {
        positions[p.index] += p.selected().pose().displacement_m;
    }
    let second = gradient_pass(inputs, &positions)?;
    if let Some((s, true)) = &second.site_gradient {
        tracing::info!(
            along_field_nt_per_m = s.along_field_nt_per_m.0,
            across_field_nt_per_m = s.across_field_nt_per_m.0,
            chi2_per_dof = s.chi2_per_dof,
            windows = s.windows,
            "site gradient measured in the sweep, taken out of the pre-calibration and the rotations"
        );
    }
    Ok(finish(inputs, second))
}

/// The pass applied: its warnings, and the bench's σ as the calibration
/// states them with the base sensor's pre-calibration (eq. 13d) — only
/// after the poses, whose sweep carries the pre-calibrations already.
fn finish(inputs: &ChainInputs<'_>, mut estimate: PoseEstimate) -> PoseEstimate {
    warn_on_misfits(&estimate.poses);
    let b = inputs.instrument.base_index();
    let base = &estimate.precal[b];
    estimate.location.consider_precal(&estimate.stops, b, &base.correction, &base.covariance);
    estimate
}

/// [`estimate_precalibrated`] with the sensors at `positions_m`.
fn gradient_pass(inputs: &ChainInputs<'_>, positions_m: &[Vector3<f64>]) -> Result<PoseEstimate, PoseError> {
    let ChainInputs { instrument, precal, stops, location: loc, sweep, cfg, selected, reference_m } = *inputs;
    let corrections: Vec<_> = precal.iter().map(|p| p.correction).collect();
    let raw_sweep = sweep.uncalibrated(&corrections);
    let site = raw_sweep
        .as_ref()
        .and_then(|raw| site_gradient::correct(raw, &corrections, instrument.base_index(), positions_m, reference_m));
    let mut precal = precal.to_vec();
    // The rotations carry the pre-calibrations' own σ, not the gradient's
    // part of it (`site_gradient::correct` says why).
    let mut propagated = Vec::new();
    let raw_sums = match (&site, raw_sweep) {
        (Some(site), _) if site.applied => {
            for (p, (moved, added)) in precal.iter_mut().zip(site.precal.iter().zip(&site.precal_covariance)) {
                propagated.push((*moved, p.covariance));
                p.correction = *moved;
                p.covariance += added;
                p.sigma = std::array::from_fn(|j| p.covariance[(j, j)].max(0.0).sqrt());
            }
            Some(site.sweep.clone())
        }
        (_, raw) => raw,
    };
    if propagated.is_empty() {
        propagated = precal.iter().map(|p| (p.correction, p.covariance)).collect();
    }
    // The bench stops were reduced from frames of the first pre-calibration:
    // moved to the one applied, and the whole turn fitted again with the
    // gradient, its magnitude along the field tied to the sweep's.
    let (stops, location) = match site.as_ref().filter(|s| s.applied) {
        Some(s) => {
            let moves: Vec<_> =
                corrections.iter().zip(&s.precal).map(|(from, to)| TriangularCorrection::between(from, to)).collect();
            let moved: Vec<StopData> = stops.iter().map(|st| st.through(&moves)).collect();
            let cfg =
                JointConfig { gradient_along_field: Some(s.fit.along_field_nt_per_m), ..loc.joint.config().clone() };
            let location = loc.refit(&moved, instrument.base_index(), &cfg)?;
            (moved, location)
        }
        None => (stops.to_vec(), loc.clone()),
    };
    let poses = estimate(instrument, &stops, &location, &propagated, raw_sums.as_ref(), cfg, selected)?;
    let sweep = match raw_sums {
        Some(raw) => (raw, precal.iter().map(|p| p.correction).collect()),
        None => (sweep.clone(), vec![TriangularCorrection::identity(); precal.len()]),
    };
    Ok(PoseEstimate { poses, precal, sweep, site_gradient: site.map(|s| (s.fit, s.applied)), stops, location })
}

/// What the dropped parameters restrict, in words.
pub fn restriction(dropped: &[Dropped]) -> String {
    let mut parts = Vec::new();
    let (by_sigma, by_eta): (Vec<&Dropped>, Vec<&Dropped>) = dropped.iter().partition(|d| d.above_tolerance.is_some());
    let vertical: Vec<&str> = by_eta
        .iter()
        .filter(|d| d.index >= 6 && CROSS_ANGLE_INDEX[d.index - 6].1 == 2)
        .map(|d| POSE_PARAMS[d.index])
        .collect();
    if !vertical.is_empty() {
        parts.push(format!(
            "{} not estimable: the bench field at the sensor had almost no vertical component, so the leakage of B_z into the other axes is not corrected; use the gradiometer where the vertical field is small or uniform across the array, or calibrate with the dipole out of the sensor plane or with the sweep (variant 6+sweep)",
            vertical.join(", ")
        ));
    }
    let other: Vec<String> = by_eta
        .iter()
        .filter(|d| !vertical.contains(&POSE_PARAMS[d.index]))
        .map(|d| format!("{} (η {:.2})", POSE_PARAMS[d.index], d.eta))
        .collect();
    if !other.is_empty() {
        parts.push(format!(
            "{} dropped: redundant with the rotation angles or not seen by the bench; held at their a-priori values",
            other.join(", ")
        ));
    }
    let loose: Vec<String> = by_sigma
        .iter()
        .filter_map(|d| {
            d.above_tolerance.map(|(s, t)| format!("{} (σ {s:.2e}, tolerance {t:.0e})", POSE_PARAMS[d.index]))
        })
        .collect();
    if !loose.is_empty() {
        parts.push(format!(
            "{} known worse than the instrument's [tolerance]: not applied, held at their nominal values; the bench does not determine them well enough for the gradiometer (use the sweep, variant 6+sweep, or a bench geometry that sees them)",
            loose.join(", ")
        ));
    }
    parts.join("; ")
}

/// The calibration-file form of a bench fit.
pub fn to_pose_result(f: &PoseFit) -> PoseResult {
    let params = POSE_PARAMS
        .iter()
        .enumerate()
        .map(|(i, name)| {
            let dropped = f.dropped.iter().find(|d| d.index == i);
            let p = if let Some(d) = dropped {
                Param { value: f.fit.x[i], sigma: None, estimability: Some(d.eta), status: ParamStatus::Dropped }
            } else if f.specs[i].free {
                let s = f.sigma(i);
                Param::estimate(f.fit.x[i], s, Some(1.0 - s / f.specs[i].prior_sigma))
            } else {
                Param { value: f.fit.x[i], sigma: None, estimability: None, status: ParamStatus::Fixed }
            };
            (name.to_string(), p)
        })
        .collect();
    PoseResult {
        variant: f.variant.name().into(),
        position_m: f.position_m().into(),
        params,
        dropped: f.dropped.iter().map(|d| POSE_PARAMS[d.index].to_string()).collect(),
        restriction: restriction(&f.dropped),
        chi2_per_measurement: Some(f.fit.chi2_per_measurement()),
    }
}

/// The calibration-file form of the sweep's rotation alone (the
/// displacement is not seen by a uniform field).
pub fn sweep_pose_result(s: &SweepRotation, nominal_position_m: [f64; 3], angle_sigma_rad: f64) -> PoseResult {
    let params = POSE_PARAMS
        .iter()
        .enumerate()
        .map(|(i, name)| {
            let p = if i < 3 {
                let sd = s.covariance[(i, i)].sqrt();
                Param::estimate(s.alpha_rad[i], sd, Some(1.0 - sd / angle_sigma_rad))
            } else {
                Param { value: 0.0, sigma: None, estimability: None, status: ParamStatus::Fixed }
            };
            (name.to_string(), p)
        })
        .collect();
    PoseResult {
        variant: "sweep".into(),
        position_m: nominal_position_m,
        params,
        dropped: Vec::new(),
        restriction: "rotation only: a uniform field does not show the sensor's position".into(),
        chi2_per_measurement: None,
    }
}
