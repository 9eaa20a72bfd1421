//! The ground truth of a session in the calibration-file format
//! (`truth.toml`), so an estimate compares with truth name by name.

use magpipe_physics::rotation;
use magpipe_schemas::calibration::{
    AzimuthResult, BENCH_PARAMS, BenchCalibration, Calibration, CalibrationKind, POSE_PARAMS, PRECAL_PARAMS, Param,
    PoseResult, PrecalResult, Provenance, SensorCalibration,
};
use magpipe_schemas::provenance::utc_now_rfc3339;
use magpipe_schemas::{TargetFrame, TruthFrame};
use nalgebra::Vector3;

use crate::sim::Twin;

/// A located target against the nearest true one, in the lab frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TargetError {
    pub position_m: f64,
    pub moment_am2: f64,
    /// The true moment's magnitude, A·m².
    pub true_moment_am2: f64,
}

impl Twin {
    /// `target` (positions from the array centre `centre_m`, platform frame
    /// of a calibration, as the `locate` stage reports them) in the lab, at
    /// the attitude and position of `truth` (the frame of its peak), against
    /// the nearest of the twin's targets.
    pub fn target_error(
        &self,
        centre_m: Vector3<f64>,
        target: &TargetFrame,
        truth: &TruthFrame,
    ) -> Option<TargetError> {
        let inst = &self.loaded.instrument;
        let b = inst.base_index();
        let [h, p, r] = truth.attitude_deg.map(f64::to_radians);
        let r_lab_mech = rotation::from_heading_pitch_roll(h, p, r);
        let base = &self.sensors[b];
        let r_lab_cal = r_lab_mech * base.r_platform_cal;
        // The platform frame's origin puts the base sensor at its nominal
        // position (see `truth_calibration`).
        let centre_mech =
            base.position_m + base.r_platform_cal * (centre_m - Vector3::from(inst.sensors[b].position_m));
        let centre_lab = Vector3::from(truth.position_ned_m) + r_lab_mech * centre_mech;
        let position = centre_lab + r_lab_cal * Vector3::from(target.position_m);
        let moment = r_lab_cal * Vector3::from(target.moment_am2);
        let (tp, tm) =
            self.targets.iter().min_by(|a, b| (a.0 - position).norm().total_cmp(&(b.0 - position).norm()))?;
        Some(TargetError {
            position_m: (position - tp).norm(),
            moment_am2: (moment - tm).norm(),
            true_moment_am2: tm.norm(),
        })
    }

    /// The truth of everything the three calibration stages estimate.
    ///
    /// The platform frame of a calibration is the base sensor's calibrated
    /// axes; its origin is placed so that the base sensor sits at its nominal
    /// position. Sensor positions and displacements are in that frame.
    ///
    /// After its own scalar calibration each sensor's axes are orthonormal,
    /// so its true pose relative to the base is a rotation and a
    /// displacement: the cross-angles are zero (an estimate that describes
    /// the rotation by cross-angles instead is compared through
    /// `magpipe_physics::pose::equivalent`).
    pub fn truth_calibration(&self) -> Calibration {
        let inst = &self.loaded.instrument;
        let sc = &self.loaded.scenario;
        let provenance = Provenance {
            software_version: magpipe_schemas::columns::SOFTWARE_VERSION.into(),
            created_utc: utc_now_rfc3339(),
            source: format!("magpipe simulate {} (seed {})", self.loaded.scenario_path.display(), sc.seed),
            inputs_sha256: [
                ("scenario".to_string(), self.loaded.scenario_sha256.clone()),
                ("instrument".to_string(), self.loaded.instrument_sha256.clone()),
            ]
            .into_iter()
            .collect(),
        };
        let mut cal = Calibration::new(CalibrationKind::Truth, &inst.id, &inst.base_sensor, provenance);
        let b = inst.base_index();
        let base = &self.sensors[b];
        let base_nominal = Vector3::from(inst.sensors[b].position_m);
        let r_base_inv = base.r_platform_cal.inverse();
        for (k, (spec, s)) in inst.sensors.iter().zip(&self.sensors).enumerate() {
            let params = PRECAL_PARAMS.iter().zip(s.precal.x).map(|(n, v)| (n.to_string(), Param::truth(v))).collect();
            let precal = Some(PrecalResult { residual_rms_nt: None, frames_used: None, params });
            let pose = (k != b).then(|| {
                let r_rel = r_base_inv * s.r_platform_cal;
                let alpha = rotation::rotation_vector(&r_rel);
                let position = r_base_inv * (s.position_m - base.position_m) + base_nominal;
                let displacement = position - Vector3::from(spec.position_m);
                let values = alpha.iter().chain(displacement.iter()).chain([0.0; 6].iter());
                PoseResult {
                    variant: "truth".into(),
                    position_m: position.into(),
                    params: POSE_PARAMS.iter().zip(values).map(|(n, v)| (n.to_string(), Param::truth(*v))).collect(),
                    dropped: Vec::new(),
                    restriction: String::new(),
                    chi2_per_measurement: None,
                }
            });
            cal.sensors.push(SensorCalibration { id: spec.id.clone(), precal, pose, pose_variants: Vec::new() });
        }
        if let Some(bench) = &self.bench {
            // The bench frame has z along the rotation axis: lab vectors
            // are turned back by the axis tilt.
            let to_bench = bench.r_tilt.inverse();
            let centre = Vector3::from(inst.bench.rotation_centre_m);
            let lever = base.position_m - centre;
            let d = to_bench * bench.moment_direction;
            let dipole = to_bench * bench.dipole_ned_m;
            // The fit's Earth field: on the axis (the lab origin of the
            // bench's frames) at its drift's reference time.
            let t_ref_s = self.first_stop_mean_time_s();
            let earth = to_bench * self.earth.field_nt(t_ref_s, &Vector3::zeros());
            let drift_per_s = bench.run.moment_drift_rel_per_hour / 3600.0;
            let drift_factor = 1.0 + drift_per_s * (t_ref_s - self.first_stop_start_s());
            let g = to_bench * self.earth.gradient_nt_per_m * to_bench.inverse();
            let (heading, pitch, roll) = rotation::heading_pitch_roll(&base.r_platform_cal);
            let tilt = rotation::rotation_vector(&bench.r_tilt);
            let values = [
                dipole.x,
                dipole.y,
                dipole.z,
                lever.x,
                lever.y,
                lever.z,
                d.y.atan2(d.x),
                d.z.clamp(-1.0, 1.0).asin(),
                // The slope of the field on the measured moment is what the
                // data show: the true moment per nominal reading, at the
                // first stop.
                bench.moment_am2 * drift_factor / (1.0 + bench.moment_bias_rel),
                heading,
                roll,
                pitch,
                tilt.x,
                tilt.y,
                earth.x,
                earth.y,
                earth.z,
            ];
            // The Earth drift has no single true value (a diurnal sine).
            let more = [
                ("gradient_nn_nt_per_m", g[(0, 0)]),
                ("gradient_ne_nt_per_m", g[(0, 1)]),
                ("gradient_nd_nt_per_m", g[(0, 2)]),
                ("gradient_ee_nt_per_m", g[(1, 1)]),
                ("gradient_ed_nt_per_m", g[(1, 2)]),
                ("moment_drift_rel_per_s", drift_per_s / drift_factor),
            ];
            let joint = BENCH_PARAMS
                .iter()
                .copied()
                .zip(values)
                .chain(more)
                .map(|(n, v)| (n.to_string(), Param::truth(v)))
                .collect();
            let azimuths = bench
                .stops
                .iter()
                .map(|s| AzimuthResult {
                    azimuth_deg: s.azimuth_cmd_deg,
                    position_m: (to_bench * (s.r_lab_platform * lever) - dipole).into(),
                    correction_m: [0.0; 3],
                    residual_nt: None,
                    sigma_m: None,
                    azimuth_error_deg: Some((s.azimuth_true_deg - s.azimuth_cmd_deg + 180.0).rem_euclid(360.0) - 180.0),
                    diverged: false,
                })
                .collect();
            cal.bench = Some(BenchCalibration {
                joint,
                azimuths,
                per_azimuth_direction_deg: None,
                per_azimuth_swing: String::new(),
            });
        }
        cal
    }
}
