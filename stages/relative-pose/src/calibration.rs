//! The calibration file from the three stages' results, with the closing
//! check (docs/method.md §6), and the `pose` stream's rows.

use magpipe_physics::sensor_model::TriangularCorrection;
use magpipe_precal::SensorPrecal;
use magpipe_schemas::Name;
use magpipe_schemas::calibration::{
    Calibration, CalibrationKind, POSE_PARAMS, ParamStatus, PoseResult, Provenance, SensorCalibration,
};
use magpipe_schemas::instrument::Instrument;
use magpipe_schemas::solution::{PoseRow, pose_status};
use nalgebra::{Matrix3, Vector3};

use crate::bench_fit::PoseConfig;
use crate::closing::{CalibratedSensor, Closing, closing_check, held_out, sweep_agreement};
use crate::{PoseEstimate, SensorPoses, sweep_pose_result, to_pose_result};

/// The calibration of `inst` from stage 3's estimate (its pre-calibrations
/// and poses, the bench geometry and stops they rest on), and the closing
/// check with the poses applied.
pub fn assemble(
    inst: &Instrument,
    estimate: &PoseEstimate,
    pose_cfg: &PoseConfig,
    provenance: Provenance,
) -> (Calibration, Option<Closing>) {
    let (precal, poses) = (&estimate.precal, &estimate.poses);
    let (location, stops) = (&estimate.location, &estimate.stops);
    let identity = TriangularCorrection::identity();
    let cal_stops: Vec<_> = (0..inst.sensors.len()).map(|k| location.sensor_stops(stops, k, &identity)).collect();
    let sensors: Vec<CalibratedSensor> = (0..inst.sensors.len())
        .map(|k| {
            let (reading, position_m) = match poses.iter().find(|p| p.index == k) {
                Some(p) => (p.selected().reading_matrix(), p.selected().position_m()),
                None => (Matrix3::identity(), Vector3::from(inst.sensors[k].position_m)),
            };
            CalibratedSensor { reading, position_m, stops: cal_stops[k].iter().map(|(j, s)| (*j, s)).collect() }
        })
        .collect();
    let mut closing = closing_check(&location.joint, &sensors, inst.bench.moment_sigma_rel);
    if let Some(c) = &mut closing {
        let applied: Vec<_> = poses.iter().map(|p| (p.index, p.id.clone(), p.selected().reading_matrix())).collect();
        let (sums, corrections) = &estimate.sweep;
        sweep_agreement(&mut c.check, (sums, corrections), inst.base_index(), &applied, inst.noise.fluxgate_nt);
        c.check.held_out = held_out(&location.joint, &sensors, inst.base_index());
        c.check.passed &= c.check.held_out.as_ref().is_none_or(|h| h.passed);
        let level = if c.check.passed { "passed" } else { "FAILED" };
        tracing::info!(
            position_error_m = c.check.position_error_m,
            position_tolerance_m = c.check.position_tolerance_m,
            moment_error_am2 = c.check.moment_error_am2,
            moment_tolerance_am2 = c.check.moment_tolerance_am2,
            sweep_excess_nt = c.check.sweep_excess_nt,
            sweep_tolerance_nt = c.check.sweep_tolerance_nt,
            held_out_chi2_per_dof = c.check.held_out.as_ref().map(|h| h.chi2_per_dof),
            "closing check {level}"
        );
    }
    let mut calibration = Calibration::new(CalibrationKind::Estimate, &inst.id, &inst.base_sensor, provenance);
    for (k, spec) in inst.sensors.iter().enumerate() {
        let (pose, pose_variants) = match poses.iter().find(|p| p.index == k) {
            Some(p) => {
                let (applied, others) = pose_results(p, spec.position_m, pose_cfg);
                (Some(applied), others)
            }
            None => (None, Vec::new()),
        };
        calibration.sensors.push(SensorCalibration {
            id: spec.id.clone(),
            precal: precal.get(k).map(SensorPrecal::to_result),
            pose,
            pose_variants,
        });
    }
    calibration.bench = Some(location.to_calibration());
    calibration.site_gradient = estimate.site_gradient.as_ref().map(|(g, applied)| g.to_calibration(*applied));
    calibration.closing_check = closing.as_ref().map(|c| c.check.clone());
    (calibration, closing)
}

/// The applied variant's result, and the others (the sweep's rotation last).
fn pose_results(p: &SensorPoses, nominal_position_m: [f64; 3], cfg: &PoseConfig) -> (PoseResult, Vec<PoseResult>) {
    let mut others: Vec<_> =
        p.fits.iter().enumerate().filter(|(i, _)| *i != p.selected).map(|(_, f)| to_pose_result(f)).collect();
    if let Some(s) = &p.sweep {
        others.push(sweep_pose_result(s, nominal_position_m, cfg.angle_sigma_rad));
    }
    (to_pose_result(p.selected()), others)
}

/// The `pose` stream: sensor by sensor, every variant (the sweep's rotation
/// last), as the calibration file has them.
pub fn pose_rows(inst: &Instrument, poses: &[SensorPoses], cfg: &PoseConfig) -> Vec<PoseRow> {
    let mut rows = Vec::new();
    for p in poses {
        let nominal = inst.sensors.get(p.index).map_or([0.0; 3], |s| s.position_m);
        let (applied, others) = pose_results(p, nominal, cfg);
        let sweep = p.sweep.as_ref();
        for (i, r) in std::iter::once(&applied).chain(&others).enumerate() {
            let mut row = PoseRow {
                seq: rows.len() as u64,
                sensor: Name::truncated(&p.id),
                variant: Name::truncated(&r.variant),
                position_m: r.position_m,
                chi2_per_measurement: r.chi2_per_measurement.unwrap_or(f64::NAN),
                sensor_index: p.index as u32,
                applied: u32::from(i == 0),
                ..Default::default()
            };
            for (j, name) in POSE_PARAMS.iter().enumerate() {
                let Some(param) = r.params.get(*name) else { continue };
                row.value[j] = param.value;
                row.sigma[j] = param.sigma.unwrap_or(f64::NAN);
                row.estimability[j] = param.estimability.unwrap_or(f64::NAN);
                row.status[j] = match param.status {
                    ParamStatus::Dropped => pose_status::DROPPED,
                    ParamStatus::Fixed => pose_status::FIXED,
                    _ => pose_status::ESTIMATED,
                };
                row.dropped_order[j] = r.dropped.iter().position(|d| d == name).map_or(0, |o| o as u32 + 1);
            }
            if r.variant == "sweep"
                && let Some(s) = sweep
            {
                row.residual_rms_nt = s.residual_rms_nt;
                row.samples = s.samples;
            }
            rows.push(row);
        }
    }
    rows
}
