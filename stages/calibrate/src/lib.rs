//! The three calibration stages of docs/method.md run in order on a stream of
//! raw frames: pre-calibration (§4) and the bench reduction accumulate as
//! frames arrive (constant memory), then the base locator (§5), the relative
//! pose (§6) and the closing check run at the end of the stream.

use magpipe_base_locator::geometry::Nominal;
use magpipe_base_locator::reduction::{BenchReducer, ReductionConfig, ReductionCounts, ReductionError};
use magpipe_base_locator::{BaseLocation, LocatorConfig, LocatorError};
use magpipe_physics::geomagnetic::Site;
use magpipe_physics::pose::RelativePose;
use magpipe_physics::spike_gate::GateConfig;
use magpipe_precal::{PrecalConfig, PrecalError, Precalibrator, Reference, SensorPrecal};
use magpipe_relative_pose::bench_fit::{PoseConfig, Variant};
use magpipe_relative_pose::closing::{CalibratedSensor, Closing, closing_check};
use magpipe_relative_pose::sweep::SweepAccumulator;
use magpipe_relative_pose::{PoseError, SensorPoses, sweep_pose_result, to_pose_result};
use magpipe_schemas::RawFrame;
use magpipe_schemas::calibration::{Calibration, CalibrationKind, Provenance, SensorCalibration};
use magpipe_schemas::instrument::Instrument;
use nalgebra::Vector3;

pub mod compare;
#[cfg(feature = "stage")]
pub mod stage;

/// Where the reference magnitude of the pre-calibration comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum ReferenceChoice {
    Scalar,
    Fixed(f64),
    Wmm(Site),
}

#[derive(Debug, Clone, PartialEq)]
pub struct CalibrateOptions {
    pub reference: ReferenceChoice,
    /// The pose variant to apply (default: `6+sweep` with a sweep, else `12`).
    pub pose_variant: Option<Variant>,
    pub estimability_threshold: f64,
    /// Overrides the instrument's `bench.field_model_sigma_nt`.
    pub field_model_sigma_nt: Option<f64>,
}

impl Default for CalibrateOptions {
    fn default() -> Self {
        Self {
            reference: ReferenceChoice::Scalar,
            pose_variant: None,
            estimability_threshold: PoseConfig::default().estimability_threshold,
            field_model_sigma_nt: None,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum CalibrateError {
    #[error("pre-calibration (docs/method.md §4): {0}")]
    Precal(#[from] PrecalError),
    #[error("bench reduction (docs/method.md §5): {0}")]
    Reduction(#[from] ReductionError),
    #[error("base locator (docs/method.md §5): {0}")]
    Locator(#[from] LocatorError),
    #[error("relative pose (docs/method.md §6): {0}")]
    Pose(#[from] PoseError),
    #[error(transparent)]
    Schema(#[from] magpipe_schemas::SchemaError),
}

/// Everything the stages found, beside the calibration file.
#[derive(Debug, Clone)]
pub struct Report {
    pub calibration: Calibration,
    pub precal: Vec<SensorPrecal>,
    pub location: BaseLocation,
    pub poses: Vec<SensorPoses>,
    pub closing: Option<Closing>,
    pub bench_counts: ReductionCounts,
    pub frames: u64,
    /// The reduced bench stops and each sensor's pre-calibration, for
    /// further analysis (`cargo bench --bench calibration_mc` uses them).
    pub stops: Vec<magpipe_base_locator::reduction::StopData>,
}

/// The streaming front of the three stages.
pub struct Calibrator {
    instrument: Instrument,
    opts: CalibrateOptions,
    precal: Precalibrator,
    bench: BenchReducer,
    sweep: SweepAccumulator,
    frames: u64,
    precal_frames: u64,
}

/// The running pre-calibration is solved and logged every this many sweep
/// frames (a minute at 100 Hz), so it can be watched while the sweep runs.
pub const LIVE_EVERY: u64 = 6000;

impl Calibrator {
    pub fn new(instrument: Instrument, opts: CalibrateOptions) -> Result<Self, CalibrateError> {
        let ids: Vec<String> = instrument.sensors.iter().map(|s| s.id.clone()).collect();
        let noise = instrument.noise.fluxgate_nt;
        let reference = match &opts.reference {
            ReferenceChoice::Scalar => Reference::Scalar,
            ReferenceChoice::Fixed(m) => Reference::Fixed { magnitude_nt: *m },
            ReferenceChoice::Wmm(site) => Reference::from_site(site)?,
        };
        let precal_noise = match reference {
            Reference::Scalar => noise.hypot(instrument.noise.scalar_nt),
            Reference::Fixed { .. } => noise,
        };
        let floor = 8.0 * noise.max(1e-3);
        let bench = BenchReducer::new(ReductionConfig {
            stop_tolerance_deg: 0.05,
            min_stop_frames: 20,
            min_moment_rms_am2: 1e-3 * instrument.bench.moment_am2,
            // The moment channel's floor: 1 % of the nominal moment.
            gate: Some(GateConfig {
                half_window: 5,
                k: 6.0,
                floor: [floor, floor, floor, 0.01 * instrument.bench.moment_am2],
            }),
        });
        Ok(Self {
            precal: Precalibrator::new(PrecalConfig::new(reference, precal_noise), &ids),
            sweep: SweepAccumulator::new(instrument.base_index()),
            instrument,
            opts,
            bench,
            frames: 0,
            precal_frames: 0,
        })
    }

    pub fn push(&mut self, f: &RawFrame) {
        self.frames += 1;
        self.precal.push(f);
        self.bench.push(f);
        self.sweep.push(f);
        if f.phase() == Some(magpipe_schemas::Phase::Precal) {
            self.precal_frames += 1;
            if self.precal_frames.is_multiple_of(LIVE_EVERY) {
                for p in self.precal.snapshot().into_iter().flatten() {
                    tracing::info!(
                        sensor = %p.id,
                        frames = p.counts.used,
                        residual_rms_nt = p.residual_rms_nt,
                        "pre-calibration so far"
                    );
                }
            }
        }
    }

    /// Runs stages 2 and 3 and writes nothing: the caller saves
    /// `report.calibration`.
    pub fn finish(self, provenance: Provenance) -> Result<Report, CalibrateError> {
        let inst = &self.instrument;
        let precal = self.precal.finish()?;
        for p in &precal {
            tracing::info!(
                sensor = %p.id,
                residual_rms_nt = p.residual_rms_nt,
                linearised_residual_rms_nt = p.linearised_residual_rms_nt,
                frames = p.counts.used,
                flagged = p.counts.flagged,
                gated = p.counts.gated,
                "pre-calibration"
            );
        }
        let corrections: Vec<_> = precal.iter().map(|p| p.correction).collect();
        let with_cov: Vec<_> = precal.iter().map(|p| (p.correction, p.covariance)).collect();
        let (stops, bench_counts) = self.bench.finish()?;
        let base = inst.base_index();
        let nominal = Nominal::from_instrument(inst);
        let mut joint_cfg = magpipe_base_locator::joint::JointConfig::from_instrument(inst);
        if let Some(s) = self.opts.field_model_sigma_nt {
            joint_cfg.earth_model_sigma_nt = s;
        }
        let loc_cfg = LocatorConfig { joint: joint_cfg, ..Default::default() };
        let location =
            magpipe_base_locator::locate(&stops, base, &inst.base_sensor, &corrections[base], &nominal, &loc_cfg)?;
        let pose_cfg = PoseConfig { estimability_threshold: self.opts.estimability_threshold, ..Default::default() };
        let sweep = Some(&self.sweep);
        let poses = magpipe_relative_pose::estimate(
            inst,
            &stops,
            &location,
            &with_cov,
            sweep,
            &pose_cfg,
            self.opts.pose_variant,
        )?;
        // Closing check with the poses applied.
        let cal_stops: Vec<_> =
            (0..inst.sensors.len()).map(|k| location.sensor_stops(&stops, k, &corrections[k])).collect();
        let sensors: Vec<CalibratedSensor> = (0..inst.sensors.len())
            .map(|k| {
                let (pose, position_m) = match poses.iter().find(|p| p.index == k) {
                    Some(p) => (p.selected().pose(), p.selected().position_m()),
                    None => (RelativePose::default(), Vector3::from(inst.sensors[k].position_m)),
                };
                CalibratedSensor { pose, position_m, stops: cal_stops[k].iter().map(|(j, s)| (*j, s)).collect() }
            })
            .collect();
        let closing = closing_check(&location.joint, &sensors, inst.bench.moment_sigma_rel);
        if let Some(c) = &closing {
            let level = if c.check.passed { "passed" } else { "FAILED" };
            tracing::info!(
                position_error_m = c.check.position_error_m,
                position_tolerance_m = c.check.position_tolerance_m,
                moment_error_am2 = c.check.moment_error_am2,
                moment_tolerance_am2 = c.check.moment_tolerance_am2,
                "closing check {level}"
            );
        }
        let mut calibration = Calibration::new(CalibrationKind::Estimate, &inst.id, &inst.base_sensor, provenance);
        for (k, spec) in inst.sensors.iter().enumerate() {
            let p = poses.iter().find(|p| p.index == k);
            let (pose, pose_variants) = match p {
                Some(p) => {
                    let mut others: Vec<_> = p
                        .fits
                        .iter()
                        .enumerate()
                        .filter(|(i, _)| *i != p.selected)
                        .map(|(_, f)| to_pose_result(f))
                        .collect();
                    if let Some(s) = &p.sweep {
                        others.push(sweep_pose_result(s, spec.position_m, pose_cfg.angle_sigma_rad));
                    }
                    (Some(to_pose_result(p.selected())), others)
                }
                None => (None, Vec::new()),
            };
            calibration.sensors.push(SensorCalibration {
                id: spec.id.clone(),
                precal: Some(precal[k].to_result()),
                pose,
                pose_variants,
            });
        }
        calibration.bench = Some(location.to_calibration());
        calibration.closing_check = closing.as_ref().map(|c| c.check.clone());
        Ok(Report { calibration, precal, location, poses, closing, bench_counts, frames: self.frames, stops })
    }
}

/// A human-readable summary of a calibration run.
pub fn summary(r: &Report) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(s, "pre-calibration (docs/method.md §4): |C| − T residual RMS, nT");
    for p in &r.precal {
        let _ = writeln!(
            s,
            "  {:<4} exact {:>8.3}  paper's linearised (6)-(7) {:>8.3}  frames {} (flagged {}, no reference {}, spikes {})",
            p.id,
            p.residual_rms_nt,
            p.linearised_residual_rms_nt,
            p.counts.used,
            p.counts.flagged,
            p.counts.no_reference,
            p.counts.gated
        );
    }
    let _ =
        writeln!(s, "base locator (docs/method.md §5), per azimuth (Table 3): correction to the a-priori position, m");
    for f in &r.location.per_azimuth {
        let _ = writeln!(
            s,
            "  {:>6.1}°  {:>+9.4} {:>+9.4} {:>+9.4}  residual {:.3} nT{}",
            f.azimuth_deg,
            f.correction_m.x,
            f.correction_m.y,
            f.correction_m.z,
            f.residual_nt,
            if f.diverged { "  DIVERGED (last good estimate)" } else { "" }
        );
    }
    let g = r.location.joint.to_group();
    let v = |n: &str| g.get(n).map_or((f64::NAN, f64::NAN), |p| (p.value, p.sigma.unwrap_or(f64::NAN)));
    let (dn, sdn) = v("dipole_n_m");
    let (de, sde) = v("dipole_e_m");
    let (dd, sdd) = v("dipole_d_m");
    let (dec, sdec) = v("dipole_declination_rad");
    let (inc, sinc) = v("dipole_inclination_rad");
    let _ = writeln!(
        s,
        "  whole turn: dipole at ({dn:.5} ± {sdn:.1e}, {de:.5} ± {sde:.1e}, {dd:.5} ± {sdd:.1e}) m, declination {:.4}° ± {:.4}°, inclination {:.4}° ± {:.4}°, χ²/n {:.2}",
        dec.to_degrees(),
        sdec.to_degrees(),
        inc.to_degrees(),
        sinc.to_degrees(),
        r.location.joint.fit.chi2_per_measurement()
    );
    let ((pdec, pinc), pres) = r.location.per_azimuth_direction;
    let _ = writeln!(
        s,
        "  direction with |M| fixed (end of §5): declination {:.4}°, inclination {:.4}°, residual {pres:.3} nT",
        pdec.to_degrees(),
        pinc.to_degrees()
    );
    let _ = writeln!(s, "relative pose (docs/method.md §6), applied variant per sensor:");
    for p in &r.poses {
        let f = p.selected();
        let pose = f.pose();
        let a = pose.rotation_rad.map(f64::to_degrees);
        let d = pose.displacement_m;
        let _ = writeln!(
            s,
            "  {:<4} {:<8} rotation ({:+.4}, {:+.4}, {:+.4})°  displacement ({:+.5}, {:+.5}, {:+.5}) m  χ²/n {:.2}",
            p.id,
            f.variant.name(),
            a.x,
            a.y,
            a.z,
            d.x,
            d.y,
            d.z,
            f.fit.chi2_per_measurement()
        );
        for other in &p.fits {
            if !other.dropped.is_empty() {
                let names: Vec<&str> =
                    other.dropped.iter().map(|(i, _)| magpipe_schemas::calibration::POSE_PARAMS[*i]).collect();
                let _ = writeln!(s, "       variant {:<8} dropped {}", other.variant.name(), names.join(", "));
            }
        }
        if let Some(sw) = &p.sweep {
            let _ = writeln!(
                s,
                "       sweep: rotation ({:+.4}, {:+.4}, {:+.4})°, residual {:.3} nT per component over {} samples",
                sw.alpha_rad.x.to_degrees(),
                sw.alpha_rad.y.to_degrees(),
                sw.alpha_rad.z.to_degrees(),
                sw.residual_rms_nt,
                sw.samples
            );
        }
    }
    if let Some(c) = &r.closing {
        let _ = writeln!(
            s,
            "closing check: {} — dipole located {:.2} mm from the whole-turn position (tolerance {:.2} mm), |M| error {:+.4} A·m² (tolerance {:.4}) over {} stops",
            if c.check.passed { "PASSED" } else { "FAILED: repeat the calibration" },
            c.check.position_error_m * 1e3,
            c.check.position_tolerance_m * 1e3,
            c.check.moment_error_am2,
            c.check.moment_tolerance_am2,
            c.check.stops
        );
    }
    s
}
