//! The three calibration stages of docs/method.md run in order on a stream of
//! raw frames in one process: pre-calibration (§4), then the bench reduction
//! and the sweep's sums on the pre-calibrated frames, then the base locator
//! (§5), the relative pose (§6) and the closing check at the end of the
//! stream. The same code as the stage kinds `precal`, `base-locator` and
//! `relative-pose`, so `magpipe calibrate` and the chain agree.

use magpipe_base_locator::geometry::Nominal;
use magpipe_base_locator::reduction::{BenchReducer, ReductionConfig, ReductionCounts, ReductionError, StopData};
use magpipe_base_locator::{BaseLocation, LocatorConfig, LocatorError};
use magpipe_physics::geomagnetic::Site;
use magpipe_physics::sensor_model::TriangularCorrection;
use magpipe_precal::stream::PrecalStream;
use magpipe_precal::{PrecalConfig, PrecalError, Reference, SensorPrecal};
use magpipe_relative_pose::bench_fit::{PoseConfig, Variant};
use magpipe_relative_pose::closing::Closing;
use magpipe_relative_pose::sweep::SweepAccumulator;
use magpipe_relative_pose::{PoseError, SensorPoses};
use magpipe_schemas::calibration::{Calibration, Provenance};
use magpipe_schemas::instrument::Instrument;
use magpipe_schemas::{PrecalibratedFrame, RawFrame};

pub mod compare;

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
    /// The reduced bench stops in the axes of `precal` (pre-calibrated
    /// already), for further analysis (`cargo bench --bench calibration_mc`
    /// uses them).
    pub stops: Vec<magpipe_base_locator::reduction::StopData>,
}

/// The three stages in one process, as the calibration chain runs them
/// (`examples/pipelines/bench.toml`): the pre-calibration holds frames until
/// the sweep's solution exists and passes pre-calibrated frames on; the bench
/// reduction and the sweep's sums accumulate on those; the base locator, the
/// relative pose and the closing check run at the end.
pub struct Calibrator {
    instrument: Instrument,
    opts: CalibrateOptions,
    precal: PrecalStream,
    bench: BenchReducer,
    sweep: SweepAccumulator,
    frames: u64,
    precal_frames: u64,
    out: Vec<PrecalibratedFrame>,
    /// The pre-calibration failed when the sweep ended: reported by `finish`.
    failed: Option<PrecalError>,
}

/// The running pre-calibration is solved and logged every this many sweep
/// frames (a minute at 100 Hz), so it can be watched while the sweep runs.
pub const LIVE_EVERY: u64 = 6000;

impl Calibrator {
    pub fn new(instrument: Instrument, opts: CalibrateOptions) -> Result<Self, CalibrateError> {
        let ids: Vec<String> = instrument.sensors.iter().map(|s| s.id.clone()).collect();
        let reference = match &opts.reference {
            ReferenceChoice::Scalar => Reference::Scalar,
            ReferenceChoice::Fixed(m) => Reference::Fixed { magnitude_nt: *m },
            ReferenceChoice::Wmm(site) => Reference::from_site(site)?,
        };
        Ok(Self {
            precal: PrecalStream::new(PrecalConfig::for_instrument(&instrument, reference), &ids),
            bench: BenchReducer::new(ReductionConfig::for_instrument(&instrument)),
            sweep: SweepAccumulator::new(instrument.base_index()),
            instrument,
            opts,
            frames: 0,
            precal_frames: 0,
            out: Vec::new(),
            failed: None,
        })
    }

    /// Takes a frame; a pre-calibration that fails when the sweep ends is
    /// reported by [`Calibrator::finish`].
    pub fn push(&mut self, f: &RawFrame) {
        self.frames += 1;
        if self.failed.is_some() {
            return;
        }
        self.out.clear();
        if let Err(e) = self.precal.push(f, &mut self.out) {
            self.failed = Some(e);
            return;
        }
        self.take_out();
        if f.phase() == Some(magpipe_schemas::Phase::Precal) {
            self.precal_frames += 1;
            if self.precal_frames.is_multiple_of(LIVE_EVERY) {
                for p in self.precal.snapshot().into_iter().flatten() {
                    tracing::debug!(
                        sensor = %p.id,
                        frames = p.counts.used,
                        residual_rms_nt = p.residual_rms_nt,
                        "pre-calibration so far"
                    );
                }
            }
        }
    }

    fn take_out(&mut self) {
        for p in &self.out {
            self.bench.push(p);
            self.sweep.push(p);
        }
    }

    /// Runs stages 2 and 3 and writes nothing: the caller saves
    /// `report.calibration`.
    pub fn finish(mut self, provenance: Provenance) -> Result<Report, CalibrateError> {
        if let Some(e) = self.failed.take() {
            return Err(e.into());
        }
        self.out.clear();
        self.precal.finish(&mut self.out)?;
        self.take_out();
        let inst = &self.instrument;
        let precal = self.precal.solution().map(<[_]>::to_vec).unwrap_or_default();
        log_precal(&precal);
        let (stops, bench_counts) = self.bench.finish()?;
        let loc_cfg = LocatorConfig::for_instrument(inst, self.opts.field_model_sigma_nt);
        let location = locate_base(inst, &stops, &loc_cfg)?;
        let pose_cfg =
            PoseConfig { estimability_threshold: self.opts.estimability_threshold, ..PoseConfig::for_instrument(inst) };
        let reference_m = match self.opts.reference {
            ReferenceChoice::Scalar => Some(nalgebra::Vector3::from(inst.scalar.position_m)),
            ReferenceChoice::Fixed(_) | ReferenceChoice::Wmm(_) => None,
        };
        let estimate = magpipe_relative_pose::estimate_precalibrated(&magpipe_relative_pose::ChainInputs {
            instrument: inst,
            precal: &precal,
            stops: &stops,
            location: &location,
            sweep: &self.sweep,
            cfg: &pose_cfg,
            selected: self.opts.pose_variant,
            reference_m,
        })?;
        let (calibration, closing) =
            magpipe_relative_pose::calibration::assemble(inst, &estimate, &pose_cfg, provenance);
        let magpipe_relative_pose::PoseEstimate { precal, poses, location, stops, .. } = estimate;
        Ok(Report { calibration, precal, location, poses, closing, bench_counts, frames: self.frames, stops })
    }
}

/// Logs each sensor's pre-calibration.
pub fn log_precal(precal: &[SensorPrecal]) {
    for p in precal {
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
}

/// Stage 2 on stops reduced from pre-calibrated frames.
pub fn locate_base(inst: &Instrument, stops: &[StopData], cfg: &LocatorConfig) -> Result<BaseLocation, CalibrateError> {
    let nominal = Nominal::from_instrument(inst);
    let identity = TriangularCorrection::identity();
    Ok(magpipe_base_locator::locate(stops, inst.base_index(), &inst.base_sensor, &identity, &nominal, cfg)?)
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
    if let Some(swing) = r.location.per_azimuth_swing() {
        let _ = writeln!(s, "  why they swing: {}", swing.words);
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
    if let Some(g) = &r.calibration.site_gradient {
        let (a, c) = (&g.along_field_nt_per_m, &g.across_field_nt_per_m);
        let _ = writeln!(
            s,
            "site gradient in the sweep (docs/method.md eq. 17b): magnitude along the field {:+.3} ± {:.3} nT/m, across it {:.3} ± {:.3} nT/m, χ²/dof {:.2} over {} windows; {}",
            a.value,
            a.sigma.unwrap_or(f64::NAN),
            c.value,
            c.sigma.unwrap_or(f64::NAN),
            g.chi2_per_dof,
            g.windows,
            if g.applied {
                "taken out of the pre-calibration and the rotations (eq. 17c)"
            } else {
                "not told from none, nothing taken out"
            }
        );
    }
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
                    other.dropped.iter().map(|d| magpipe_schemas::calibration::POSE_PARAMS[d.index]).collect();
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
        if let (Some(e), Some(t), Some(id)) =
            (c.check.sweep_excess_nt, c.check.sweep_tolerance_nt, &c.check.sweep_sensor)
        {
            let _ = writeln!(
                s,
                "  sweep: the applied poses leave {e:.2} nT per component of disagreement with the base sensor in a uniform field (worst: {id}; tolerance {t:.2} nT){}",
                if e > t { ": the pose is wrong for survey use" } else { "" }
            );
        }
        if let Some(h) = &c.check.held_out {
            let _ = writeln!(
                s,
                "  each stop predicted without it: χ²/dof {:.2} (limit {:.2}; worst {:.2} at {:.0}°), field error {:.3} nT, gradient error {:.3} nT/m per component (the covariances say {:.3} nT, {:.3} nT/m){}",
                h.chi2_per_dof,
                h.chi2_per_dof_limit,
                h.worst_chi2_per_dof,
                h.worst_azimuth_deg,
                h.field_rms_nt,
                h.gradient_rms_nt_per_m,
                h.field_expected_nt,
                h.gradient_expected_nt_per_m,
                if h.passed { "" } else { ": the calibration does not predict its own bench" }
            );
        }
    }
    s
}
